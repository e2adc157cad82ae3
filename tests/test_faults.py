"""Fault injection (covg_jax/faults.py, sim.py) and ``covg robustness`` (covg_jax/robustness.py).

Every fault kind is checked for its intended effect on the sense / actuate functions or on a
short rollout; zero faults must reproduce the fault-free program bit for bit; config errors name
the field; a tiny robustness run writes consistent tables. Rollouts use IBVS (cheap to compile) at
10 Hz, 12 steps, on the paper scene; all fault realisations share one compiled program (traced).
"""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import compiled_at_xla_defaults

from covg_jax.model import camera
from covg_jax import cli
from covg_jax.control import controllers
from covg_jax.sim import faults, episode as sim, sweep
from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.control.baselines import common, ibvs
from covg_jax.config import ConfigError, FaultsConfig, replace, resolve_config
from covg_jax.studies.reproduce import RANDOM_OVERRIDES
from covg_jax.model.scene import scene_from_config

F64 = jnp.float64
BASE = replace(resolve_config("paper_sim"), **RANDOM_OVERRIDES)
IBVS = controllers.configure(replace(BASE, **{"sim.steps": 12}), "ibvs")
STEPS = 12
SCENE = scene_from_config(IBVS, F64)
KEY = jax.random.PRNGKey(7)
ZERO = faults.none(F64)


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(la, lb))


def with_(**kw) -> faults.FaultParams:
    """The zero realisation with some fields set (same dtypes, so no recompilation)."""
    conv = {k: jnp.asarray(v, jnp.int32 if k == "delay" else F64) for k, v in kw.items()}
    return ZERO.replace(**conv)


def ibvs_rollout(fp):
    return sim.rollout(IBVS, ctl.init_params(IBVS, F64), SCENE, KEY, STEPS, fp)


# --------------------------------------------------------------------------------------------
# zero faults == the fault-free program, bit for bit
# --------------------------------------------------------------------------------------------
def _at_xla_defaults(f, *args):
    """``f(*args)`` jitted at XLA's default backend optimization level, as the library runs it. Two
    different programs (with and without the faults path) agree bit for bit there; at the suite's
    -O0 (tests/conftest.py) XLA:CPU may round one multiply-add of one program differently (1 ulp
    of ``final_corridor_m``, seen after the packed StepInfo changed the program's layout)."""
    return compiled_at_xla_defaults(f, *args)(*args)


def _zero_faults_rollout_is_bit_identical(method):
    cfg = controllers.configure(IBVS, method)
    params = ctl.init_params(cfg, F64)
    plain = _at_xla_defaults(lambda p: sim.rollout(cfg, p, SCENE, KEY, STEPS), params)
    zero = _at_xla_defaults(lambda p, fp: sim.rollout(cfg, p, SCENE, KEY, STEPS, fp), params, ZERO)
    assert leaves_equal(plain, zero)
    assert np.any(np.asarray(plain[0].u) != 0)  # the episode did something


def test_zero_faults_rollout_is_bit_identical():
    """One IBVS rollout: the faults act in the simulator (sense, actuate), not in the controller,
    so the cheapest controller checks the plumbing; CoVG-MPC in the slow twin below."""
    _zero_faults_rollout_is_bit_identical("ibvs")


# slow: two float64 CoVG-MPC rollout compilations (~100 s on 2 cores)
@pytest.mark.slow
def test_zero_faults_covg_rollout_is_bit_identical():
    _zero_faults_rollout_is_bit_identical("covg_mpc")


# slow: the batched twin of test_zero_faults_rollout_is_bit_identical
@pytest.mark.slow
def test_zero_faults_batch_is_bit_identical_and_config_faults_are_applied():
    params = ctl.init_params(IBVS, F64)
    sc = sweep.make_scenes(IBVS, 3, 4, fixed=False, dtype=F64)
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    zero = faults.sample_batch(faults.FaultLevels.from_config(FaultsConfig(), F64), keys)
    plain = sim.run_batch(IBVS, params, sc, keys, STEPS)
    assert leaves_equal(plain, sim.run_batch(IBVS, params, sc, keys, STEPS, faults=zero))
    # a `faults` config block is realised from the episode keys and applied inside the batch
    # (the same compiled program: the faults section is stripped from the static config)
    faulty = replace(IBVS, **{"faults.actuator_delay_steps": 2.0, "faults.pixel_noise_std": 3.0})
    got = sim.run_batch(faulty, params, sc, keys, STEPS)
    drawn = faults.for_config(faulty, keys, F64)
    assert leaves_equal(got, sim.run_batch(IBVS, params, sc, keys, STEPS, faults=drawn))
    assert np.all(np.asarray(drawn.delay) == 2) and np.allclose(np.asarray(drawn.pixel_noise_std), 3.0)
    assert not leaves_equal(got.rms_px_t, plain.rms_px_t)
    # one rollout of the faulty config draws the same realisation for its key
    one = sim._resolve_faults(faulty, None, keys[1], F64)
    assert leaves_equal(one, jax.tree_util.tree_map(lambda a: a[1], drawn))


@pytest.mark.slow
def test_zero_faults_bit_identical_all_methods_random_scenes():
    """The four methods of ``covg robustness`` on random scenes, 60 steps, float32 and batched."""
    cfg = replace(BASE, **{"sim.steps": 60, "sim.chunk_size": 4})
    sc = sweep.make_scenes(cfg, 4, 1, fixed=False)
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    zero = faults.sample_batch(faults.FaultLevels.from_config(FaultsConfig()), keys)
    for name in ("covg_mpc", "mpc_hc", "ppc_ibvs", "ibvs"):
        c = controllers.configure(cfg, name)
        p = ctl.init_params(c)
        assert leaves_equal(sim.run_batch(c, p, sc, keys), sim.run_batch(c, p, sc, keys, faults=zero)), name


# --------------------------------------------------------------------------------------------
# sensing faults
# --------------------------------------------------------------------------------------------
X0 = SCENE.start_state
_sense = jax.jit(lambda t, key, fp: sim.sense(IBVS, SCENE, X0, t, key, fp))
_sense_plain = jax.jit(lambda t, key: sim.sense(IBVS, SCENE, X0, t, key))


def test_feature_dropout_and_occlusion():
    t = jnp.asarray(0.5, F64)
    plain, _ = _sense_plain(t, KEY)
    assert bool(jnp.all(plain.visible))
    obs, proj = _sense(t, KEY, with_(feature_dropout_prob=1.0))
    assert not bool(jnp.any(obs.visible)) and bool(jnp.all(jnp.isnan(obs.s)))
    assert bool(jnp.all(proj.visible))  # the events still see the true projection
    some = np.array([np.asarray(_sense(t, k, with_(feature_dropout_prob=0.5))[0].visible) for k in jax.random.split(KEY, 100)])
    assert 0.35 < 1 - some.mean() < 0.65
    occ = with_(occlusion_start=1.0, occlusion_end=2.0)
    for tt, seen in ((0.5, True), (1.0, False), (1.9, False), (2.0, True)):
        obs, _ = _sense(jnp.asarray(tt, F64), KEY, occ)
        assert bool(jnp.all(obs.visible)) is seen and bool(jnp.all(jnp.isfinite(obs.s))) is seen


def test_pixel_noise_has_the_given_std():
    t = jnp.asarray(0.0, F64)
    plain = np.asarray(_sense_plain(t, KEY)[0].s)
    d = np.array([np.asarray(_sense(t, k, with_(pixel_noise_std=3.0))[0].s) - plain for k in jax.random.split(KEY, 300)])
    assert abs(d.std() - 3.0) < 0.2 and abs(d.mean()) < 0.3


def test_intrinsics_error_changes_the_projection_not_the_assumed_camera():
    f = np.array([1.1, 0.92, 1.05, 0.96])
    fp = with_(intrinsics=f)
    obs, proj = _sense(jnp.asarray(0.0, F64), KEY, fp)
    K = camera.Intrinsics.from_config(IBVS.camera, F64)
    Kt = K.replace(fx=K.fx * f[0], fy=K.fy * f[1], cx=K.cx * f[2], cy=K.cy * f[3])
    cP = kin.points_in_camera(X0, kin.Geometry.from_config(IBVS.robot, F64), SCENE.target_points)
    np.testing.assert_allclose(np.asarray(proj.s), np.asarray(camera.project(Kt, cP).s), atol=1e-9)
    np.testing.assert_allclose(np.asarray(obs.s), np.asarray(proj.s), atol=1e-9)  # no pixel noise configured
    plain = np.asarray(_sense_plain(jnp.asarray(0.0, F64), KEY)[0].s)
    assert np.max(np.abs(np.asarray(obs.s) - plain)) > 5.0
    # s* is taught by showing with the true camera
    taught = sim.faulted_scene(IBVS, fp, SCENE).s_star
    cPd = kin.points_in_camera(SCENE.desired_state, kin.Geometry.from_config(IBVS.robot, F64), SCENE.target_points)
    np.testing.assert_allclose(np.asarray(taught), np.asarray(camera.project(Kt, cPd).s), atol=1e-9)
    assert leaves_equal(sim.faulted_scene(IBVS, ZERO, SCENE), SCENE)


def test_lidar_dropout_and_spurious_returns():
    t = jnp.asarray(0.0, F64)
    plain = _sense_plain(t, KEY)[0].lidar
    assert int(jnp.sum(plain.hit)) > 5
    mr = IBVS.lidar.max_range
    drop = _sense(t, KEY, with_(lidar_dropout_prob=1.0))[0].lidar
    assert not bool(jnp.any(drop.hit)) and np.allclose(np.asarray(drop.ranges), mr)
    spur = _sense(t, KEY, with_(lidar_spurious_prob=1.0, lidar_spurious_lo=0.5, lidar_spurious_hi=1.5))[0].lidar
    r = np.asarray(spur.ranges)
    assert bool(jnp.all(spur.hit)) and r.min() >= 0.5 and r.max() <= 1.5
    np.testing.assert_allclose(np.linalg.norm(np.asarray(spur.points), axis=1), r, atol=1e-9)  # lidar at the base centre
    part = _sense(t, KEY, with_(lidar_dropout_prob=0.3))[0].lidar
    changed = np.asarray(part.ranges) != np.asarray(plain.ranges)
    lost_hits = np.asarray(plain.hit) & ~np.asarray(part.hit)
    assert lost_hits.sum() > 0 and np.all(np.asarray(part.points)[~changed] == np.asarray(plain.points)[~changed])


# --------------------------------------------------------------------------------------------
# actuator faults
# --------------------------------------------------------------------------------------------
def _actuate_sequence(fp, U, key=KEY):
    def body(buf, uk):
        u, k = uk
        a, buf = faults.actuate(fp, buf, u, k)
        return buf, a

    return jax.lax.scan(body, faults.init_buffer(F64), (U, jax.random.split(key, U.shape[0])))[1]


U_SEQ = jax.random.uniform(jax.random.PRNGKey(3), (10, 4), F64, 0.1, 1.0)


@pytest.mark.parametrize("d", [0, 1, 2, 3])
def test_delay_applies_the_command_d_steps_earlier(d):
    a = np.asarray(_actuate_sequence(with_(delay=d), U_SEQ))
    want = np.concatenate([np.zeros((d, 4)), np.asarray(U_SEQ)[: 10 - d]])
    assert np.array_equal(a, want)


def test_gain_mismatch_and_slip():
    g = np.array([1.2, 0.8, 1.1, 0.9])
    a = np.asarray(_actuate_sequence(with_(gain=g), U_SEQ))
    np.testing.assert_allclose(a, np.asarray(U_SEQ) * g, rtol=1e-14)
    s = np.asarray(_actuate_sequence(with_(wheel_slip=0.4), U_SEQ))
    ratio = s[:, :2] / np.asarray(U_SEQ)[:, :2]
    assert np.all(ratio <= 1.0) and np.all(ratio >= 0.6) and ratio.std() > 0.01
    assert np.array_equal(s[:, 2:], np.asarray(U_SEQ)[:, 2:])  # the gimbal does not slip


def test_actuator_faults_in_a_rollout():
    plain, _ = ibvs_rollout(ZERO)
    assert bool(jnp.all(plain.active)) and np.array_equal(plain.u_applied, plain.u)
    tr, _ = ibvs_rollout(with_(delay=2))
    u, ua = np.asarray(tr.u), np.asarray(tr.u_applied)
    assert np.array_equal(ua[2:], u[:-2]) and np.all(ua[:2] == 0)
    g = np.array([1.3, 0.7, 1.0, 1.0])
    tr, _ = ibvs_rollout(with_(gain=g))
    np.testing.assert_allclose(np.asarray(tr.u_applied), np.asarray(tr.u) * g, rtol=1e-14)
    # wheel slip: the base moves less than commanded, and the states follow the realised input
    tr, _ = ibvs_rollout(with_(wheel_slip=0.5))
    X, u, ua = np.asarray(tr.states), np.asarray(tr.u), np.asarray(tr.u_applied)
    step = np.linalg.norm(np.diff(X[:, :2], axis=0), axis=1)
    dt = IBVS.sim.dt
    moving = u[:, 0] > 1e-3
    assert moving.sum() > 3
    ratio = step[moving] / (u[moving, 0] * dt)
    assert np.all(ratio <= 1 + 1e-12) and np.all(ratio >= 0.5 - 1e-12) and ratio.mean() < 0.9
    replay = jax.vmap(lambda x, a: sim.plant_step(IBVS, x, a))(tr.states[:-1], tr.u_applied)
    np.testing.assert_allclose(np.asarray(replay), X[1:], atol=1e-12)
    # D11: the controller's motion residual (odometry against the command's prediction) is 0 on
    # the fault-free plant and not under delay or slip
    lim = kin.Limits.from_config(IBVS.robot, tr.states.dtype)
    resid = jax.jit(jax.vmap(lambda x0, u, x1: ctl.motion_residual(x0, u, x1, IBVS.sim.dt, lim)))
    assert float(jnp.max(resid(plain.states[:-1], plain.u, plain.states[1:]))) < 1e-9
    assert float(jnp.mean(resid(tr.states[:-1], tr.u, tr.states[1:]))) > 1e-3
    tr_d, _ = ibvs_rollout(with_(delay=2))
    assert float(jnp.mean(resid(tr_d.states[:-1], tr_d.u, tr_d.states[1:]))) > 1e-3


def test_depth_error_reaches_the_controller():
    fp = with_(depth_factor=1.3)
    tr, _ = ibvs_rollout(fp)
    plain, _ = ibvs_rollout(ZERO)
    z0 = IBVS.controller.depth.z_init
    np.testing.assert_allclose(np.asarray(tr.info.depth[0]), 1.3 * z0)  # the initial estimate is biased
    np.testing.assert_allclose(np.asarray(plain.info.depth[0]), z0)
    # IBVS (Z*) uses the biased Z* in its law: the first input is what ibvs.step gives for it
    @jax.jit
    def first_input(fp):
        obs0, _ = sim.sense(IBVS, SCENE, X0, jnp.zeros((), F64), jax.random.split(KEY, STEPS + 1)[0], fp)
        st = faults.bias_initial_depth(IBVS, fp, common.init_state(IBVS, None, obs0, F64))
        return ibvs.step(IBVS, None, st, obs0, SCENE.s_star, SCENE.Z_star * fp.depth_factor)[0]

    u0 = first_input(fp)
    np.testing.assert_allclose(np.asarray(tr.u[0]), np.asarray(u0), atol=1e-10)
    assert np.max(np.abs(np.asarray(tr.u[0]) - np.asarray(plain.u[0]))) > 1e-4


# --------------------------------------------------------------------------------------------
# realisations and config
# --------------------------------------------------------------------------------------------
def test_sample_realisations_scale_with_the_level():
    keys = jax.random.split(KEY, 400)
    one = faults.sample_batch(faults.FaultLevels.from_config(faults.scaled_config(BASE.robustness.nominal, "combined", 1.0), F64), keys)
    two = faults.sample_batch(faults.FaultLevels.from_config(faults.scaled_config(BASE.robustness.nominal, "combined", 2.0), F64), keys)
    g = np.asarray(one.gain) - 1
    assert np.abs(g).max() <= 0.2 and np.abs(g).max() > 0.18
    np.testing.assert_allclose(np.asarray(two.gain) - 1, 2 * g, atol=1e-12)  # paired: the same draws, scaled
    np.testing.assert_allclose(np.asarray(two.intrinsics) - 1, 2 * (np.asarray(one.intrinsics) - 1), atol=1e-12)
    d1 = np.asarray(one.delay)
    assert set(np.unique(d1)) == {1, 2} and 0.4 < np.mean(d1 == 2) < 0.6  # 1.5 steps: half 1, half 2
    assert set(np.unique(np.asarray(two.delay))) == {3}
    occ = np.asarray(one.occlusion_start)
    assert occ.min() >= 2.0 and occ.max() <= 8.0 and np.allclose(np.asarray(one.occlusion_end) - occ, 2.0)
    assert not faults.active(FaultsConfig()) and faults.active(faults.scaled_config(BASE.robustness.nominal, "depth", 1.0))


@pytest.mark.parametrize("key,value,path", [
    ("faults.feature_dropout_prob", 1.5, "faults.feature_dropout_prob"),
    ("faults.actuator_delay_steps", 4, "faults.actuator_delay_steps"),
    ("faults.pixel_noise_std", -1.0, "faults.pixel_noise_std"),
    ("faults.intrinsics_error", "10%", "faults.intrinsics_error"),
    ("faults.lidar_spurious_range", [2.0, 1.0], "faults.lidar_spurious_range"),
    ("robustness.methods", ["covg_mpc", "nope"], "robustness.methods[1]"),
    ("robustness.kinds", ["rain"], "robustness.kinds[0]"),
    ("robustness.levels", [0.0, 1.0, 3.0], "robustness.levels"),
    ("robustness.levels", [1.0, 0.5], "robustness.levels"),
    ("robustness.nominal.wheel_slip", 1.5, "robustness.nominal.wheel_slip"),
    ("robustness.scenes", 0, "robustness.scenes"),
])
def test_config_errors_name_the_field(key, value, path):
    with pytest.raises(ConfigError) as e:
        replace(BASE, **{key: value})
    assert e.value.path == path


def test_unknown_faults_key_is_named():
    from covg_jax.config import config_from_dict, config_to_dict

    d = config_to_dict(BASE)
    d["faults"]["rain_rate"] = 1.0
    with pytest.raises(ConfigError) as e:
        config_from_dict(d)
    assert e.value.path == "faults.rain_rate"


# --------------------------------------------------------------------------------------------
# covg robustness, end to end on a tiny grid
# --------------------------------------------------------------------------------------------
def test_robustness_inputs_are_paired():
    from covg_jax.studies import robustness

    rc = replace(BASE, **{"robustness.scenes": 3, "robustness.kinds": ["intrinsics", "combined"], "robustness.levels": [0.0, 1.0, 2.0]}).robustness
    cl = robustness.cells(rc.kinds, rc.levels)
    assert cl == [("none", 0.0), ("intrinsics", 1.0), ("intrinsics", 2.0), ("combined", 1.0), ("combined", 2.0)]
    scenes, keys, fp = robustness.build_inputs(robustness.experiment_config(BASE, rc), rc, cl, F64)
    n = 3
    want = sweep.make_scenes(robustness.experiment_config(BASE, rc), n, rc.seed, fixed=False, dtype=F64)
    for c in range(len(cl)):
        sl = lambda a: a[c * n:(c + 1) * n]  # noqa: E731
        assert leaves_equal(jax.tree_util.tree_map(sl, scenes), want)
        assert np.array_equal(sl(keys), keys[:n])
    e = np.asarray(fp.intrinsics) - 1
    assert np.all(e[:n] == 0) and np.abs(e[n:2 * n]).max() <= 0.1 + 1e-12
    np.testing.assert_allclose(e[2 * n:3 * n], 2 * e[n:2 * n], atol=1e-12)  # level 2: the same draws, doubled
    np.testing.assert_allclose(e[3 * n:4 * n], e[n:2 * n], atol=1e-12)  # combined: the same intrinsics draws
    assert np.all(np.asarray(fp.gain)[: 3 * n] == 1) and np.any(np.asarray(fp.gain)[3 * n:] != 1)


def test_robustness_pipeline_smoke(tmp_path, capsys):
    out = tmp_path / "rob"
    rc = cli.main(["robustness", "paper_sim", "--out", str(out), "--scenes", "2", "--steps", "10", "--methods", "ibvs",
                   "--kinds", "actuator_delay,combined", "--levels", "0,1", "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out  # the report's summary table and where the files are
    assert printed.startswith("## Summary") and "| combined" in printed and f"wrote {out}: report.md" in printed
    for f in ("report.md", "results.json", "results.csv", "per_episode.csv", "table_success.md", "table_collision.md",
              "table_region.md", "table_summary.md", "success.png", "collision.png", "target_region.png"):
        assert (out / f).stat().st_size > 0, f
    res = json.loads((out / "results.json").read_text())
    assert res["settings"]["cells"] == 3 and res["settings"]["episodes_per_method"] == 6 and res["settings"]["steps"] == 10
    with open(out / "per_episode.csv") as fh:
        eps = list(csv.DictReader(fh))
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(eps) == 6 and len(rows) == 3
    for r in rows:
        mine = [e for e in eps if e["method"] == r["method"] and e["kind"] == r["kind"] and e["level"] == r["level"] and e["valid"] == "1"]
        assert int(r["scenes"]) == len(mine) == 2
        for key in ("success", "collision", "stall", "reached_goal"):
            assert float(r[f"{key}_rate"]) == pytest.approx(np.mean([int(e[key]) for e in mine]))
        cell = next(c for c in res["methods"][r["method"]]["cells"] if c["kind"] == r["kind"] and f"{c['level']:g}" == r["level"])
        assert cell["collision"]["rate"] == pytest.approx(float(r["collision_rate"]))
        lo, hi = cell["success"]["ci95"]
        assert lo <= cell["success"]["rate"] <= hi
    # every cell holds the same scenes (level 0 is the shared fault-free cell)
    cells = {}
    for e in eps:
        cells.setdefault((e["kind"], e["level"]), []).append(e["scene"])
    assert sorted(cells) == [("actuator_delay", "1"), ("combined", "1"), ("none", "0")]
    assert all(v == ["0", "1"] for v in cells.values())
    md = (out / "table_collision.md").read_text()
    assert "actuator_delay" in md and "combined" in md and "none" in md
