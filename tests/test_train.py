"""Offline pretraining (covg_jax/train.py, covg_jax/train_cli.py): settings validation, resume gives
the same parameters as an uninterrupted run, the critic stays SPD, gradients through the QP."""

import argparse
import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import adp, controller as ctl, spd
from covg_jax.learn import train
from covg_jax import train_cli
from covg_jax.learn.checkpoint import CheckpointError
from covg_jax.config import ConfigError

TINY = Path(__file__).resolve().parent.parent / "configs" / "train_tiny.yaml"


@functools.lru_cache(maxsize=1)
def tiny():
    cfg, tc, raw = train.load_train_config(TINY)
    return cfg, dataclasses.replace(tc, mode="critic"), raw


def _leaves_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _write(tmp_path, text):
    p = tmp_path / "t.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, field", [
    ("base: paper_sim\ntrain: {critic: {batch: 0}}\n", "train.critic.batch"),
    ("base: paper_sim\ntrain: {critic_batch: 4}\n", "train.critic_batch"),  # a flat key of older files: where it moved
    ("base: paper_sim\ntrain: {val_seed: 3, train_seed: 3}\n", "train.val_seed"),
    ("base: paper_sim\ntrain: {mode: everything}\n", "train.mode"),
    ("base: paper_sim\ntrain: {learning_rate: 0.1}\n", "train.learning_rate"),
    ("base: paper_sim\ntrain: {critic: {lr: fast}}\n", "train.critic.lr"),
    ("base: paper_sim\ntrain: {rbf: {learn_widths: 1}}\n", "train.rbf.learn_widths"),
    ("base: paper_sim\ntrain: {critic: 3}\n", "train.critic"),
    ("base: paper_sim\ntrain: {critic: {target_tau: 0}}\n", "train.critic.target_tau"),
    ("base: paper_sim\nepochs: 3\n", "epochs"),
    ("base: paper_sim\noverrides: {controller.horizon: 0}\n", "controller.horizon"),
])
def test_bad_training_config_names_the_field(tmp_path, text, field):
    with pytest.raises(ConfigError) as ei:
        train.load_train_config(_write(tmp_path, text))
    assert ei.value.path == field


def test_cli_reports_config_error_with_exit_2(tmp_path, capsys):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    train_cli.register(sub)
    args = p.parse_args(["train", str(_write(tmp_path, "base: paper_sim\ntrain: {keep: 0}\n")), "--out", str(tmp_path / "o")])
    assert args.func(args) == 2
    assert "train.keep" in capsys.readouterr().err
    args = p.parse_args(["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b")])
    assert args.func(args) == 2
    assert "not a training output folder" in capsys.readouterr().err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tiny critic run uninterrupted, and interrupted after 3 updates then resumed."""
    cfg, tc, raw = tiny()
    d = tmp_path_factory.mktemp("train")
    full = train.train(cfg, tc, d / "full", raw=raw, progress=False)
    part = train.train(cfg, tc, d / "part", raw=raw, progress=False, stop_after=3)
    resumed = train.train(cfg, tc, d / "part", resume=True, raw=raw, progress=False)
    return d, full, part, resumed


def test_resume_equals_uninterrupted(runs):
    d, full, part, resumed = runs
    cfg, tc, _ = tiny()
    assert part.get("interrupted") and part["stages"]["critic"]["updates"] == 3
    # checkpoints every 2 updates: the resume restarts from update 2 and redoes 3 and 4
    assert resumed["stages"]["critic"]["updates"] == tc.critic.updates == 4
    assert resumed["stages"]["critic"]["updates_run"] == 2
    assert _leaves_equal(full["params"], resumed["params"])
    # and the parameters did move
    assert not _leaves_equal(full["params"].critic, ctl.init_params(cfg, jnp.float32).critic)
    # same learning curve rows
    a = (d / "full" / "curves_critic.csv").read_text().splitlines()
    b = (d / "part" / "curves_critic.csv").read_text().splitlines()
    assert len(a) == len(b) == 6  # header, the validation at update 0, 4 updates
    col = a[0].split(",").index("wall_s")
    drop = lambda r: [v for i, v in enumerate(r.split(",")) if i != col]  # noqa: E731
    assert [drop(r) for r in a[1:]] == [drop(r) for r in b[1:]]
    assert (d / "full" / "curves_critic.png").exists()


def test_critic_stays_spd_after_training(runs):
    _, full, _, _ = runs
    cfg, _, _ = tiny()
    s = ctl.td_settings(cfg)
    bound = float(adp.log_eig_condition_bound(s))
    for L in (full["params"].critic.L_risk, full["params"].critic.L_safe):
        L = np.asarray(L, np.float64)
        np.testing.assert_allclose(L, L.T, atol=1e-6)
        P = np.asarray(spd.expm_sym(jnp.asarray(L)))
        w = np.linalg.eigvalsh(P)
        assert w.min() > 0 and w.max() / w.min() <= bound * (1 + 1e-4)


def test_resume_refuses_other_config_and_fresh_run_refuses_existing(runs):
    d, _, _, _ = runs
    cfg, tc, raw = tiny()
    with pytest.raises(CheckpointError, match="differs"):
        train.train(cfg, dataclasses.replace(tc, critic=dataclasses.replace(tc.critic, lr=0.5)), d / "full", resume=True, raw=raw, progress=False)
    with pytest.raises(CheckpointError, match="already holds checkpoints"):
        train.train(cfg, tc, d / "full", raw=raw, progress=False)
    with pytest.raises(CheckpointError, match="is missing"):
        train.train(cfg, tc, d / "nothing_here", resume=True, raw=raw, progress=False)


def test_final_params_from_checkpoint(runs):
    d, full, _, _ = runs
    cfg, tc, params, info = train.final_params(d / "full")
    assert info == {"stage": "critic", "step": 4}
    assert _leaves_equal(params, full["params"])


@pytest.mark.slow
def test_both_stages_resume_equals_uninterrupted_and_rbf_moves(tmp_path):
    """Stage 2 (gradients through the QP in float64) resumed mid-way equals an uninterrupted run."""
    cfg, tc, raw = train.load_train_config(TINY)
    full = train.train(cfg, tc, tmp_path / "full", raw=raw, progress=False)
    train.train(cfg, tc, tmp_path / "part", raw=raw, progress=False, stop_after=tc.critic.updates + 1)
    res = train.train(cfg, tc, tmp_path / "part", resume=True, raw=raw, progress=False)
    assert _leaves_equal(full["params"], res["params"])
    assert full["params"].rbf.weights.dtype == jnp.float64
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree_util.tree_leaves(full["params"]))
    init = ctl.init_params(cfg, jnp.float64).rbf
    assert not np.allclose(np.asarray(full["params"].rbf.weights), np.asarray(init.weights))  # the gradient through the QP moved the map
    assert full["stages"]["rbf"]["last"]["grad_norm"] > 0 and not full["stages"]["rbf"]["last"]["skipped"]


def test_training_window_is_the_sweeps_episode_with_faults():
    """Training and sweeps run the same step: a window of training steps started from a buffered
    carry is the same steps of the sweep's episode of that scene (`sim.rollout`, the scan body
    `sim.episode_fns` that `covg sweep` runs), with the config's faults realised per episode as
    the sweep realises them (latency, gain error, slip, pixel noise, dropouts, spurious returns,
    intrinsics and depth errors), to round-off in float64."""
    from covg_jax.config import replace
    from covg_jax.sim import episode as sim, faults as flt
    from covg_jax.sim.sweep import make_scenes

    cfg, tc, _ = tiny()
    cfg = replace(cfg, **{
        "faults.pixel_noise_std": 1.0, "faults.feature_dropout_prob": 0.05, "faults.lidar_dropout_prob": 0.02,
        "faults.lidar_spurious_prob": 0.01, "faults.actuator_delay_steps": 1.0, "faults.actuator_gain_error": 0.1,
        "faults.wheel_slip": 0.1, "faults.intrinsics_error": 0.03, "faults.depth_error": 0.1})
    tc = dataclasses.replace(tc, collect_steps=12, collect_stride=4)
    dtype = jnp.float64
    params = ctl.init_params(cfg, dtype)
    scenes = make_scenes(cfg, 2, 5, False, dtype)
    key = jax.random.PRNGKey(3)
    buf = train.collect_buffer(cfg, tc, params, scenes, key)
    chunks = tc.collect_steps // tc.collect_stride
    assert buf.x.shape[0] == 2 * chunks and buf.faults is not None and len(buf.carry) == 5  # the delay buffer rides along
    keys, faults = train.episode_keys_and_faults(cfg, key, 2, dtype)
    i, j, window = 1, 0, 6  # scene 1's carry after the first stride, then 6 training steps
    slot = jax.tree_util.tree_map(lambda a: jnp.asarray(a[i * chunks + j: i * chunks + j + 1]), buf)
    k0 = int(slot.k[0])
    assert k0 == (j + 1) * tc.collect_stride
    one = lambda tree: jax.tree_util.tree_map(lambda a: a[i], tree)  # noqa: E731
    traj, _ = sim.rollout(flt.strip(cfg), params, one(scenes), keys[i], k0 + window, one(faults))
    np.testing.assert_allclose(np.asarray(slot.x[0]), np.asarray(traj.states[k0]), rtol=0, atol=1e-12)
    end, outs = train.run_windows(cfg, tc, params, slot, window, 1)
    sl = slice(k0, k0 + window)
    np.testing.assert_allclose(np.asarray(end.x[0]), np.asarray(traj.states[k0 + window]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(outs.clearance[0]), np.asarray(traj.clearance[k0 + 1: k0 + window + 1]), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(outs.active[0]), np.asarray(traj.active[sl]))
    assert np.all(np.asarray(outs.active[0]))  # the episode runs through the window
    np.testing.assert_array_equal(np.asarray(outs.all_visible[0]), np.all(np.asarray(traj.visible[k0 + 1: k0 + window + 1]), axis=-1))
    rms = np.sqrt(np.mean((np.asarray(traj.s[k0 + 1: k0 + window + 1]) - np.asarray(sim.faulted_scene(cfg, one(faults), one(scenes)).s_star)) ** 2, -1))
    np.testing.assert_allclose(np.asarray(outs.rms_px[0]), rms, rtol=0, atol=1e-9)
    # the effort term is the command the episode logged (its u), not the faulted input it applied
    u = np.asarray(traj.u[sl])
    np.testing.assert_allclose(np.asarray(outs.costs[0, :, 3]), np.sum(np.asarray(cfg.controller.r) * u * u, -1), rtol=1e-9, atol=1e-12)
    assert np.any(np.abs(np.asarray(traj.u_applied[sl]) - u) > 1e-6)  # the faults did act on the plant


def test_a_new_stage_runs_through_the_shared_loop(tmp_path, monkeypatch):
    """The stage protocol (learn/stage.py): a stage defined outside the package, registered beside
    the built-in ones, runs through `train.train` with the shared buffers, validation, history,
    curves, checkpoints and resume, and no built-in stage's module is involved. The probe stage
    is a real (tiny) signal: random search on the critic's two log-scales, keeping a perturbation
    when the closed-loop objective of the same windows improves."""
    from covg_jax.learn import objectives, rollout, stages
    from covg_jax.learn.stage import Stage

    def init(cfg, tc, params, key):
        return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params}

    def update_fn(cfg, tc):
        def J(params, slots):
            _, outs = rollout.run_windows(cfg, tc, params, rollout.with_critic(slots, params.critic), 1, cfg.sim.map_batch)
            return objectives.objective(tc, outs)[0]

        def update(state, buffer):
            key, k_sample, k_step = jax.random.split(state["key"], 3)
            p = state["params"]
            slots = rollout.sample_slots(buffer, k_sample, 2)
            L = p.critic.L_risk
            step = 0.3 * jax.random.normal(k_step, (), L.dtype)  # a log-scale step: P_risk times e^step, SPD
            trial = p.replace(critic=p.critic.replace(L_risk=L + step * jnp.eye(L.shape[0], dtype=L.dtype)))
            j0, j1 = J(p, slots), J(trial, slots)
            keep = j1 < j0
            params = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, b, a), p, trial)
            return {"step": state["step"] + 1, "key": key, "params": params}, {"loss": jnp.minimum(j0, j1), "kept": keep}

        return jax.jit(update)

    monkeypatch.setitem(stages.STAGES, "probe", Stage(name="probe", loss_title="random search on J", init=init, update_fn=update_fn))
    monkeypatch.setattr(stages, "ORDER", stages.ORDER + ("probe",))

    @dataclasses.dataclass(frozen=True)
    class ProbeSettings:  # the new stage's section, as the built-in ones have theirs (learn/settings.py)
        dtype: str = "float32"
        updates: int = 3

    @dataclasses.dataclass(frozen=True)
    class ProbeConfig(train.TrainConfig):
        probe: ProbeSettings = ProbeSettings()

        def stages(self):
            return ("probe",)

    cfg, tc, raw = tiny()
    pc = ProbeConfig(**{**{f.name: getattr(tc, f.name) for f in dataclasses.fields(tc)}, "checkpoint_every": 1})
    out = tmp_path / "probe"
    s = train.train(cfg, pc, out, raw=raw, progress=False, stop_after=2)
    assert s["stages"]["probe"]["updates"] == 2 and s.get("interrupted")
    s = train.train(cfg, pc, out, resume=True, raw=raw, progress=False)
    assert s["stages"]["probe"]["updates"] == 3
    assert (out / "probe" / "history.jsonl").exists() and (out / "curves_probe.csv").exists()
    rows = (out / "curves_probe.csv").read_text().splitlines()
    assert rows[0].startswith("update") and len(rows) == 1 + 4  # update 0 (validation) and 3 updates


def test_an_older_runs_flat_stage_keys_are_read_into_their_sections():
    """run.json of a run from before the stage sections (flat ``critic_batch``, ``target_tau``,
    ``rbf_lr``, ...) still loads (``covg export`` of an older run), into the same settings."""
    from covg_jax.learn.settings import nest_flat_keys

    flat = {"mode": "both", "critic_batch": 3, "target_tau": 0.5, "rbf_lr": 0.1, "learn_widths": False, "val_seed": 9}
    tc = train.train_config_from_dict(nest_flat_keys(flat))
    assert (tc.critic.batch, tc.critic.target_tau, tc.rbf.lr, tc.rbf.learn_widths, tc.val_seed) == (3, 0.5, 0.1, False, 9)
    assert tc.critic.lr == train.TrainConfig().critic.lr  # the rest at its defaults
    with pytest.raises(ConfigError, match=r"train\.critic_batch: moved to train\.critic\.batch"):
        train.train_config_from_dict(flat)  # a training file with the flat keys is told where they went


def test_set_reaches_the_training_settings_and_the_config():
    """``covg train FILE --set KEY=VALUE``: keys under ``train.`` set the training (sections by
    dotted keys), any other key the covg config; the strict loader's one-line errors for both."""
    cfg, tc, raw = train.load_train_config(TINY, ["train.critic.lr=0.5", "train.rbf.batch=3", "train.seed=7", "sim.dt=0.1"])
    assert (tc.critic.lr, tc.rbf.batch, tc.seed, cfg.sim.dt) == (0.5, 3, 7, 0.1)
    assert tc.critic.updates == train.load_train_config(TINY)[1].critic.updates  # the file's other settings kept
    assert raw["set"] == ["train.critic.lr=0.5", "train.rbf.batch=3", "train.seed=7", "sim.dt=0.1"]
    for sets, field in ((["train.critic.lrr=1"], "train.critic.lrr"), (["train.critic.lr=abc"], "train.critic.lr"),
                        (["train.critic=3"], "train.critic"), (["train.seed.x=1"], "train.seed"),
                        (["controller.horizonn=5"], "controller.horizonn")):
        with pytest.raises(ConfigError) as e:
            train.load_train_config(TINY, sets)
        assert e.value.path == field, (sets, str(e.value))
