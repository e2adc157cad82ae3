"""Sweeps: events, metrics, determinism, chunking, sharding, and the files a sweep writes."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import controller as ctl, controllers
from covg_jax.sim import episode as sim, sweep
from covg_jax.config import replace, resolve_config

CFG = replace(resolve_config("paper_sim"), **{"sim.steps": 30, "sim.chunk_size": 3, "lidar.num_beams": 61})


# chunking and sharding are properties of the harness (sim.run_batch), not of the controller: the
# fast suite checks them with IBVS (a cheap compile), the slow one with CoVG-MPC as well
HARNESS_METHODS = ["ibvs", pytest.param("covg_mpc", marks=pytest.mark.slow)]


@pytest.mark.parametrize("method", HARNESS_METHODS)
def test_chunking_and_seed_determinism(method):
    cfg = controllers.configure(CFG, method)
    params = ctl.init_params(cfg)
    scenes = sweep.make_scenes(cfg, 7, 3, fixed=False)
    keys = jax.random.split(jax.random.PRNGKey(1), 7)
    fe = sweep.FigureEpisodes(first=2, worst=3)
    a = sim.run_batch(cfg, params, scenes, keys, on_chunk=fe)
    b = sim.run_batch(replace(cfg, **{"sim.chunk_size": 7}), params, scenes, keys)
    for f in ("rmse_px", "min_clearance_m", "path_length_m", "steps"):
        np.testing.assert_allclose(np.asarray(getattr(a, f), float), np.asarray(getattr(b, f), float), rtol=1e-5, atol=1e-6)
    again = sim.run_batch(cfg, params, sweep.make_scenes(cfg, 7, 3, fixed=False), keys)
    np.testing.assert_array_equal(np.asarray(a.rmse_px), np.asarray(again.rmse_px))
    assert np.any(np.asarray(a.path_length_m) > 0)  # the episodes moved
    _check_figure_episodes(cfg, params, scenes, keys, a, fe)


def _check_figure_episodes(cfg, params, scenes, keys, m, fe):
    """Sweep figures draw the episodes of the sweep's own program (sweep.FigureEpisodes through
    sim.run_batch's on_chunk): the first scenes and the worst over every chunk (here 7 scenes in
    chunks of 3), each the very episode whose metrics are reported, and sim.rollout's episode."""
    from covg_jax.sim import scoring

    worst = scoring.worst_indices(m, 3)
    assert set(fe.trajectories) == {0, 1} | set(worst.tolist())
    for i, tr in fe.trajectories.items():
        X = np.asarray(tr.states)
        np.testing.assert_array_equal(X[0], np.asarray(scenes.start_state[i]))
        n = int(np.sum(tr.active))
        assert n == int(m.steps[i])
        np.testing.assert_allclose(np.sum(np.linalg.norm(np.diff(X[: n + 1, :2], axis=0), axis=1)), m.path_length_m[i], rtol=1e-5)
        np.testing.assert_allclose(np.asarray(tr.clearance)[: n + 1].min(), m.min_clearance_m[i], rtol=1e-5, atol=1e-6)
    i = int(worst[0])
    traj, _ = sim.rollout(cfg, params, jax.tree_util.tree_map(lambda a: a[i], scenes), keys[i])
    np.testing.assert_allclose(fe.stacked([i]).states[0], np.asarray(traj.states), rtol=1e-5, atol=1e-5)


def test_events_freeze_a_finished_episode():
    # a scene whose start is in collision: the episode ends at the first step and stays frozen
    # (the event logic is the harness's: IBVS, a cheap compile)
    cfg = controllers.configure(CFG, "ibvs")
    base = sweep.make_scenes(cfg, 1, 0, fixed=True)
    sc = jax.tree_util.tree_map(lambda a: a[0], base)
    wall = sc.polygons[0]
    inside = jnp.mean(wall, axis=0)
    sc = sc.replace(start_state=sc.start_state.at[:2].set(inside))
    traj, m = sim.rollout(cfg, ctl.init_params(cfg), sc, jax.random.PRNGKey(0))
    assert bool(m.collision) and int(m.steps) == 1
    X = np.asarray(traj.states)
    np.testing.assert_array_equal(X[2:], np.repeat(X[1:2], len(X) - 2, axis=0))
    assert np.all(np.asarray(traj.u)[1:] == 0)


def test_success_event_and_time_to_success():
    # start at the desired state: success after success_hold, episode ends there
    sc = jax.tree_util.tree_map(lambda a: a[0], sweep.make_scenes(CFG, 1, 0, fixed=True))
    sc = sc.replace(start_state=sc.desired_state)
    _, m = sim.rollout(CFG, ctl.init_params(CFG), sc, jax.random.PRNGKey(0))
    hold = int(np.ceil(CFG.sim.success_hold / CFG.sim.dt))
    assert bool(m.success) and not bool(m.collision)
    np.testing.assert_allclose(float(m.time_to_success_s), hold * CFG.sim.dt, rtol=1e-5)
    assert int(m.steps) == hold


def test_update_events_stall_and_lost():
    ev = sim.initial_events()
    for k in range(int(np.ceil(CFG.sim.stall_time / CFG.sim.dt))):
        ev = sim.update_events(CFG, ev, k * CFG.sim.dt, jnp.asarray(50.0), jnp.asarray(0.0), jnp.asarray(True), jnp.asarray(1.0))
    assert bool(ev.stall) and bool(ev.done) and not bool(ev.lost)
    ev2 = ev.replace(done=jnp.asarray(False), stall=jnp.asarray(False), stall_run=jnp.asarray(0))
    for k in range(int(np.ceil(CFG.sim.lost_time / CFG.sim.dt))):
        ev2 = sim.update_events(CFG, ev2, k * CFG.sim.dt, jnp.asarray(50.0), jnp.asarray(0.5), jnp.asarray(False), jnp.asarray(1.0))
    assert bool(ev2.lost) and bool(ev2.done)


def test_sweep_writes_csv_summary_and_figures(tmp_path):
    summary = sweep.run_sweep(CFG, scenes=3, seed=0, out_dir=tmp_path, fixed=True, progress=False, plot_episodes=2)
    for key in ("controller", "scenes", "steps", "seed", "success_rate", "collision_rate", "stall_rate", "fov_violation_rate",
                "qp_failure_rate", "min_clearance_m", "median_rmse_px", "scene_steps_per_s", "simulated_scene_steps_per_s", "compile_s", "trace_s",
                "wall_s", "devices"):
        assert key in summary, key
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["scenes"] == 3 and on_disk["controller"] == "covg_mpc"
    assert 0 <= summary["trace_s"] <= summary["compile_s"]
    # the early stop skips steps: the simulated rate never exceeds the episode rate
    assert 0 < summary["simulated_scene_steps_per_s"] <= summary["scene_steps_per_s"] * (1 + 1e-9)
    rows = (tmp_path / "per_scene.csv").read_text().strip().splitlines()
    assert len(rows) == 4 and rows[0].startswith("scene,valid,success")
    for name in ("trajectories.png", "error_bands.png", "histograms.png"):
        assert (tmp_path / name).stat().st_size > 5000


@pytest.mark.timeout(600)
@pytest.mark.parametrize("method", HARNESS_METHODS)
def test_sharded_equals_unsharded(method):
    script = Path(__file__).with_name("sharded_check.py")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    out = subprocess.run([sys.executable, str(script), "12", "4", method], capture_output=True, text=True, timeout=540, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 2
    # event outcomes and step counts identical; continuous figures equal to float32 round-off
    # (the sharded program is compiled differently, so XLA does not promise bitwise equality)
    for field, diff in res["max_abs_diff"].items():
        tol = 0.0 if field in ("steps", "success", "collision") else 1e-4
        assert diff <= tol, (field, diff)


# slow: the CLI twice and a third seed; seed determinism of run_batch is in test_chunking_and_seed_determinism
@pytest.mark.slow
def test_same_seed_same_csv_different_seed_different_scenes(tmp_path):
    kw = dict(scenes=3, fixed=False, progress=False, plot_episodes=0)
    sweep.run_sweep(CFG, seed=5, out_dir=tmp_path / "a", **kw)
    sweep.run_sweep(CFG, seed=5, out_dir=tmp_path / "b", **kw)
    assert (tmp_path / "a" / "per_scene.csv").read_text() == (tmp_path / "b" / "per_scene.csv").read_text()
    s5 = sweep.make_scenes(CFG, 3, 5, fixed=False)
    s6 = sweep.make_scenes(CFG, 3, 6, fixed=False)
    assert not np.allclose(np.asarray(s5.start_state), np.asarray(s6.start_state))


# slow: three sweeps, one interrupted in the middle (~85 s on 2 cores)
@pytest.mark.slow
def test_interrupted_sweep_leaves_previous_outputs_or_none(tmp_path, monkeypatch):
    from covg_jax.sim import plots

    out = tmp_path / "sweep"

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "sweep_figures", boom)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(CFG, scenes=2, out_dir=out, progress=False, plot_episodes=1)
    assert not out.exists() and not list(tmp_path.iterdir())  # nothing, not even a partial folder
    monkeypatch.undo()
    sweep.run_sweep(CFG, scenes=2, out_dir=out, progress=False, plot_episodes=0)
    before = (out / "summary.json").read_text()
    monkeypatch.setattr(plots, "sweep_figures", boom)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(CFG, scenes=2, seed=9, out_dir=out, progress=False, plot_episodes=1)
    assert (out / "summary.json").read_text() == before  # the previous complete outputs survive
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["sweep", "paper_sim", "--scenes", "0"], "--scenes: must be >= 1"),
        (["sweep", "paper_sim", "--controller", "pid"], "controller.name: unknown controller"),
        (["sweep", "no_such.yaml"], "cannot read"),
        (["run", "paper_sim", "--controller", "pid"], "controller.name: unknown controller"),
    ],
)
def test_cli_errors_are_one_line_and_nonzero(argv, needle, capsys, tmp_path):
    from covg_jax import cli

    assert cli.main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "o").exists()
