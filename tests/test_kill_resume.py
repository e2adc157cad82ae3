"""A training run interrupted mid-way resumes from its last checkpoint and finishes with the same
result as an uninterrupted run: parameters, optimizer state, target critic and the learning curves
(``curves_<stage>.csv``, ``<stage>/history.jsonl``) bit-identical, no duplicated or lost rows.

* in-process (default run): the run is interrupted at the points where a kill can land around a
  checkpoint write (right after the checkpoint, before it, after the last one), then resumed;
* subprocess + SIGKILL (``slow``): ``experiments/kill_resume_train.py`` runs ``covg train`` twice,
  kills one with SIGKILL once its first checkpoint exists, resumes it with ``--resume`` and
  compares (the script's output is in docs/robustness_fuzz.md).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import signal
from pathlib import Path

import jax
import numpy as np
import pytest

from covg_jax.learn import train
from covg_jax.learn.checkpoint import Checkpointer

ROOT = Path(__file__).resolve().parent.parent

# the smallest run that still has a checkpoint mid-way: critic stage, 6 updates, checkpoints at 2, 4, 6
SMALL_YAML = f"""\
base: {ROOT / "configs" / "paper_sim.yaml"}
overrides:
  lidar.num_beams: 31
  controller.horizon: 4
  sim.map_batch: 4
train:
  mode: critic
  seed: 0
  train_seed: 11
  val_seed: 12
  collect_scenes: 2
  collect_steps: 4
  collect_stride: 4
  val_scenes: 2
  val_batch: 2
  val_window: 1
  val_every: 2
  critic:
    updates: 6
    batch: 4
    window: 1
    inner_steps: 1
  checkpoint_every: 2
  keep: 2
"""


def _script():
    spec = importlib.util.spec_from_file_location("kill_resume_train", ROOT / "experiments" / "kill_resume_train.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("kill_resume")
    (d / "small.yaml").write_text(SMALL_YAML)
    cfg, tc, raw = train.load_train_config(d / "small.yaml")
    ref = train.train(cfg, tc, d / "ref", raw=raw, progress=False)
    return d, cfg, tc, raw, ref


class Killed(BaseException):
    """Stands for the kill: not an Exception, so no ``except Exception`` on the way catches it."""


def _interrupting_save(when: str, nth: int):
    """A Checkpointer.save that 'dies' before or after its ``nth`` training-checkpoint write."""
    orig = Checkpointer.save
    count = {"n": 0}

    def save(self, step, state, extra=None):
        if self.directory.name != "ckpt":  # the start buffers (out/buffers) are not counted
            return orig(self, step, state, extra)
        count["n"] += 1
        if count["n"] == nth and when == "before":
            raise Killed(f"before checkpoint {step}")
        out = orig(self, step, state, extra)
        if count["n"] == nth and when == "after":
            raise Killed(f"after checkpoint {step}")
        return out

    return save


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(fh)]


def _history(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(x).items() if k != "wall_s"} for x in path.read_text().splitlines() if x.strip()]


def _same_leaves(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(x, y) for x, y in zip(la, lb))


# slow: each case resumes a training run (its fixture trains one, ~80 s on 2 cores); the resume
# equality itself is also tested by test_train.py::test_resume_equals_uninterrupted
@pytest.mark.slow
@pytest.mark.parametrize("when, nth, resumes_from", [
    ("after", 1, 2),  # killed right after checkpoint 2 was written: its curve rows must survive (they were lost)
    ("before", 2, 2),  # killed while checkpoint 4 was being written: resume from 2, later rows redone, none doubled
    ("after", 3, 6),  # killed right after the last checkpoint: the resume completes the curves (the CSV was left at update 4)
])
def test_interrupted_around_a_checkpoint_resumes_identically(small, monkeypatch, when, nth, resumes_from):
    d, cfg, tc, raw, ref = small
    out = d / f"cut_{when}_{nth}"
    monkeypatch.setattr(Checkpointer, "save", _interrupting_save(when, nth))
    with pytest.raises(Killed):
        train.train(cfg, tc, out, raw=raw, progress=False)
    monkeypatch.undo()
    assert Checkpointer(out / "critic" / "ckpt").scan()[0][0] == resumes_from
    res = train.train(cfg, tc, out, resume=True, raw=raw, progress=False)
    assert _same_leaves(res["params"], ref["params"])
    assert _rows(out / "curves_critic.csv") == _rows(d / "ref" / "curves_critic.csv")
    assert _history(out / "critic" / "history.jsonl") == _history(d / "ref" / "critic" / "history.jsonl")
    ups = [r["update"] for r in _rows(out / "curves_critic.csv")]
    assert ups == [str(i) for i in range(tc.critic.updates + 1)]  # 0 (validation at the start), 1..6 once each
    # the whole newest checkpoint (optimizer state, target critic, key, step) equals the uninterrupted one
    with Checkpointer(d / "ref" / "critic" / "ckpt") as ca, Checkpointer(out / "critic" / "ckpt") as cb:
        sa, na, _ = ca.restore_latest(None)
        sb, nb, _ = cb.restore_latest(None)
    assert sa == sb == tc.critic.updates and sorted(na) == sorted(nb)
    assert all(na[k].dtype == nb[k].dtype and np.array_equal(na[k], nb[k]) for k in na)


def test_compare_rows_flags_differences():
    kr = _script()
    a = [{"update": "1", "loss": "0.5", "wall_s": "1"}, {"update": "2", "loss": "0.25", "wall_s": "2"}]
    assert kr.compare_rows(a, [dict(r, wall_s="9") for r in a]) == {"rows_a": 2, "rows_b": 2, "identical": True, "max_abs_diff": 0.0}
    c = kr.compare_rows(a, [a[0], dict(a[1], loss="0.2500001")])
    assert not c["identical"] and 0 < c["max_abs_diff"] < 1e-6
    assert not kr.compare_rows(a, a[:1])["identical"]


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_equals_uninterrupted(tmp_path):
    """``covg train`` as a subprocess, SIGKILLed once checkpoint 2 exists, resumed with --resume,
    SIGKILLed again while checkpoint 4 is being written (a half-written checkpoint), resumed to the end."""
    kr = _script()
    cfg_path = tmp_path / "small.yaml"
    cfg_path.write_text(SMALL_YAML)
    res = kr.kill_resume(cfg_path, tmp_path / "work", [("critic", 2), ("critic", 4, "write")], parallel=True, timeout=600)
    for kill in res["kills"]:
        assert kill["rc"] == -signal.SIGKILL and kill["killed_by_signal"] == 9 and kill["alive_at_kill"]
        left = kill["left_behind"]["critic"]
        assert 2 in left["checkpoints"] and tc_updates(cfg_path) not in left["checkpoints"]  # killed mid-way
    assert res["uninterrupted"]["rc"] == 0 and res["resume_final"]["rc"] == 0
    c = res["compare"]
    assert c["final_params"]["bit_identical"] and c["final_params"]["max_abs_diff"] == 0.0
    st = c["stages"]["critic"]
    assert st["state_bit_identical"] and st["state_max_abs_diff"] == 0.0
    assert st["csv"]["identical"] and st["csv"]["duplicate_updates_b"] == 0 and st["csv"]["rows_b"] == tc_updates(cfg_path) + 1
    assert st["history"]["identical"]
    assert res["ok"]


def tc_updates(cfg_path: Path) -> int:
    return train.load_train_config(cfg_path)[1].critic.updates
