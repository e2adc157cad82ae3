"""Sweeps in time segments (sim.run_batch): the same metrics and per_scene.csv whatever the segment
length, progress within a chunk, and a chunk stopping once all of its episodes ended."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import controller as ctl, controllers
from covg_jax.sim import episode as sim, sweep
from covg_jax.config import ConfigError, replace, resolve_config

# 60 steps of 0.05 s: segments of 20 steps (1.0 s) divide the episode, 7 steps (0.35 s) leave a
# ragged last segment of 4 steps
BASE = replace(resolve_config("paper_sim"), **{"sim.steps": 60, "sim.chunk_size": 4, "lidar.num_beams": 61})
SEGMENTS = {0.0: (60, 1), 1.0: (20, 3), 0.35: (7, 9)}


def _metrics(cfg, scenes, keys, segment_s, faults=None):
    c = replace(cfg, **{"sim.segment_s": segment_s})
    timings: dict = {}
    seen = []
    m = sim.run_batch(c, ctl.init_params(c), scenes, keys, faults=faults, timings=timings,
                      progress=lambda done, total: seen.append((done, total)))
    return m, timings, seen


def _csv(tmp_path, name, m):
    path = tmp_path / f"{name}.csv"
    sweep.write_csv(path, m)
    return path.read_bytes()


def _assert_same(a, b):
    for f in a.__dataclass_fields__:
        assert np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), equal_nan=True), f


def _ended_early_scenes(cfg):
    """Two scenes starting at the desired pose (success after sim.success_hold = 20 steps) and two
    starting inside an obstacle (collision at the first step): the chunk ends at step 20."""
    base = sweep.make_scenes(cfg, 4, 0, fixed=True)
    inside = jnp.mean(base.polygons[:, 0], axis=1)
    start = base.desired_state.at[2:, :2].set(inside[2:])
    return base.replace(start_state=start)


def test_segment_length_changes_nothing_and_finished_chunks_stop(tmp_path):
    """IBVS (the harness is the controller's: a cheap compile; CoVG-MPC in the slow twin below):
    random scenes whose episodes end at different steps, plus a chunk that ends at step 20."""
    cfg = controllers.configure(BASE, "ibvs")
    scenes = sweep.make_scenes(cfg, 6, 3, fixed=False)  # two chunks, the second one padded
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    ref, t_ref, p_ref = _metrics(cfg, scenes, keys, 0.0)
    assert t_ref["segments_run"] == 2 and t_ref["segments_skipped"] == 0
    assert p_ref == [(240, 360), (360, 360)]
    csv = _csv(tmp_path, "one", ref)
    for s, (seg, n_seg) in SEGMENTS.items():
        assert sim.segment_steps(replace(cfg, **{"sim.segment_s": s})) == seg
        m, t, seen = _metrics(cfg, scenes, keys, s)
        _assert_same(ref, m)
        assert _csv(tmp_path, str(s), m) == csv
        assert t["segments_run"] + t["segments_skipped"] == 2 * n_seg
        done = [d for d, _ in seen]
        assert done == sorted(done) and seen[-1] == (360, 360) and len(seen) == t["segments_run"]
    assert t["segments_skipped"] > 0  # 7-step segments: the first chunk ended before the last segment

    ended = _ended_early_scenes(cfg)
    keys4 = keys[:4]
    one, _, _ = _metrics(cfg, ended, keys4, 0.0)
    assert np.asarray(one.success).tolist() == [True, True, False, False]
    assert np.asarray(one.collision).tolist() == [False, False, True, True]
    assert np.asarray(one.steps).tolist() == [20, 20, 1, 1]
    for s, run in ((1.0, 1), (0.35, 3)):
        m, t, seen = _metrics(cfg, ended, keys4, s)
        assert (t["segments_run"], t["segments_skipped"]) == (run, SEGMENTS[s][1] - run)
        assert [d for d, _ in seen][-1] == 240
        _assert_same(one, m)
        assert _csv(tmp_path, f"e{s}", m) == _csv(tmp_path, "e", one)


# slow (~30-60 s on 2 cores): the faulted program carries one extra buffer through the same segment
# body; the fault-free identity is test_segment_length_changes_nothing_and_finished_chunks_stop
@pytest.mark.slow
def test_segments_with_faults_are_identical():
    """A faulted chunk (delay buffer in the carry, actuator keys by global step, taught s*)."""
    from covg_jax.sim import faults

    cfg = controllers.configure(BASE, "ibvs")
    scenes = sweep.make_scenes(cfg, 4, 3, fixed=False)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    f = replace(cfg, **{"faults.actuator_delay_steps": 1.5, "faults.pixel_noise_std": 2.0, "faults.intrinsics_error": 0.1,
                        "faults.wheel_slip": 0.2})
    fp = faults.for_config(f, keys)
    ref, _, _ = _metrics(cfg, scenes, keys, 0.0, fp)
    m, t, _ = _metrics(cfg, scenes, keys, 0.35, fp)
    assert t["segments_run"] == 9
    _assert_same(ref, m)


# slow: three CoVG-MPC segment programs (~85 s on 2 cores); the IBVS sibling above is fast
@pytest.mark.slow
def test_covg_mpc_segment_length_changes_nothing(tmp_path):
    cfg = controllers.configure(BASE, "covg_mpc")
    scenes = sweep.make_scenes(cfg, 4, 3, fixed=False)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    ref, _, _ = _metrics(cfg, scenes, keys, 0.0)
    for s in (1.0, 0.35):
        m, _, _ = _metrics(cfg, scenes, keys, s)
        _assert_same(ref, m)
        assert _csv(tmp_path, str(s), m) == _csv(tmp_path, "one", ref)


def test_rms_trace_is_held_after_the_end():
    cfg = controllers.configure(BASE, "ibvs")
    ended = _ended_early_scenes(cfg)
    m, _, _ = _metrics(cfg, ended, jax.random.split(jax.random.PRNGKey(1), 4), 0.35)
    r = np.asarray(m.rms_px_t)
    steps = np.asarray(m.steps)
    for i in range(4):
        np.testing.assert_array_equal(r[i, steps[i] - 1:], np.asarray(m.final_error_px)[i])


@pytest.mark.parametrize("value", [-1.0, float("inf"), float("nan")])
def test_segment_s_is_validated(value):
    with pytest.raises(ConfigError, match="sim.segment_s"):
        replace(BASE, **{"sim.segment_s": value})
