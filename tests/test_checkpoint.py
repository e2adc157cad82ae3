"""Training checkpoints (covg_jax/checkpoint.py): round trip, last-K pruning, and missing, partial
and corrupted checkpoints reported with a clear error, the newest good one used instead."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from covg_jax.learn.checkpoint import CheckpointError, Checkpointer, CheckpointWarning


def _state(v: float):
    p = {"w": jnp.full((3, 2), v), "b": jnp.arange(4.0) * v}
    return {"step": jnp.asarray(int(v), jnp.int32), "key": jax.random.PRNGKey(int(v)), "params": p,
            "opt_state": optax.adam(1e-3).init(p), "flag": jnp.asarray([True, False])}


def _same(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) and np.asarray(x).dtype == np.asarray(y).dtype for x, y in zip(la, lb))


@pytest.fixture
def three(tmp_path):
    ck = Checkpointer(tmp_path / "ck", keep=3)
    for s in (1, 2, 3, 4):
        ck.save(s, _state(float(s)))
    ck.close()
    return Checkpointer(tmp_path / "ck", keep=3)


def test_round_trip_and_keep_last_k(three):
    steps, partial = three.scan()
    assert steps == [4, 3, 2] and partial == []  # step 1 pruned (keep = 3)
    step, st, meta = three.restore_latest(_state(0.0))
    assert step == 4 and _same(st, _state(4.0))
    assert jax.tree_util.tree_structure(st) == jax.tree_util.tree_structure(_state(0.0))
    assert meta["step"] == 4 and len(meta["content_sha256"]) == 64


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint found in"):
        Checkpointer(tmp_path / "nothing").restore_latest(_state(0.0))


def test_partial_write_is_reported_and_ignored(three):
    (three.directory / "5.orbax-checkpoint-tmp-123").mkdir()
    with pytest.warns(CheckpointWarning, match="partial"):
        step, st, _ = three.restore_latest(_state(0.0))
    assert step == 4 and _same(st, _state(4.0))


def test_partial_step_folder_falls_back_to_newest_good(three):
    shutil.rmtree(three.directory / "4" / "state")
    with pytest.warns(CheckpointWarning, match=r"step 4 .* partial"):
        step, st, _ = three.restore_latest(_state(0.0))
    assert step == 3 and _same(st, _state(3.0))


# orbax reads the garbage through tensorstore futures on an event loop of its own; after the read
# fails and that loop is closed, a late future's callback raises "Event loop is closed" inside
# asyncio (an unraisable exception, reported by pytest as a warning in whole-suite runs only, from
# orbax's internals: our manager is closed in a finally). Only that report is ignored, only here.
@pytest.mark.filterwarnings("ignore:Exception ignored in:pytest.PytestUnraisableExceptionWarning")
def test_corrupted_data_files_fall_back(three):
    for f in (three.directory / "4" / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "d" in f.parts[-2:-1]:
            f.write_bytes(b"\x00garbage" * 3)
    with pytest.warns(CheckpointWarning, match="step 4"):
        step, st, _ = three.restore_latest(_state(0.0))
    assert step == 3 and _same(st, _state(3.0))


def test_wrong_content_hash_is_corrupted(three):
    metas = [f for f in (three.directory / "4" / "meta").rglob("*") if f.is_file()]
    for f in metas:
        try:
            d = json.loads(f.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError):
            continue
        if isinstance(d, dict) and "content_sha256" in d:
            d["content_sha256"] = "0" * 64
            f.write_text(json.dumps(d))
    with pytest.raises(CheckpointError, match=r"step 4 .* corrupted: content hash"):
        three.restore(4, _state(0.0))
    with pytest.warns(CheckpointWarning, match="corrupted"):
        assert three.restore_latest(_state(0.0))[0] == 3


def test_all_bad_is_an_error_listing_each(three):
    for s in (2, 3, 4):
        shutil.rmtree(three.directory / str(s) / "meta")
    with pytest.warns(CheckpointWarning):
        with pytest.raises(CheckpointError, match=r"no good checkpoint.*step 4.*step 3.*step 2"):
            three.restore_latest(_state(0.0))


def test_template_mismatch_is_refused(three):
    other = _state(0.0)
    other["params"]["w"] = jnp.zeros((5, 2))
    with pytest.warns(CheckpointWarning):
        with pytest.raises(CheckpointError, match=r"params'\]\['w'\] has shape"):
            three.restore_latest(other)


def test_the_survivors_save_through_a_single_process_child_reads_back_as_any_other(three):
    """``solo`` saves (a survivor of a multi-process run) go through a child process and a
    temporary file; the checkpoint is the same format: verified, pruned, restored whole."""
    from covg_jax.learn.checkpoint import leaves_with_names

    names, arrays = leaves_with_names(_state(5.0))
    three._save_in_child(5, names, arrays, {"stage": "critic"})
    assert three.scan() == ([5, 4, 3], [])  # keep = 3: step 2 pruned
    step, st, meta = three.restore_latest(_state(0.0))
    assert step == 5 and _same(st, _state(5.0)) and meta["extra"] == {"stage": "critic"}
    assert [p.name for p in three.directory.parent.iterdir() if p.name.startswith(".solo-save-")] == []  # temp file removed
