"""The guarded online step (covg_jax/guard.py, OnlineController.step): every bad observation kind
of a real pipeline gives a finite input inside the box and rate limits around the last applied
input, the documented status, and no TD update on invalid data."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import adp, controller as ctl
from covg_jax import export
from covg_jax.deploy import guard
from covg_jax.sim import episode as sim
from covg_jax.config import load_config
from covg_jax.model.scene import scene_from_config

CFG = load_config("configs/paper_sim.yaml")
R = CFG.robot
U_MIN = np.array([R.v_min, -R.omega_max, -R.pan_rate_max, -R.tilt_rate_max])
U_MAX = np.array([R.v_max, R.omega_max, R.pan_rate_max, R.tilt_rate_max])
DU = np.asarray(R.accel_max) * CFG.sim.dt


@pytest.fixture(scope="module")
def rig():
    """One compiled float64 controller and a clean observation of the paper scene."""
    jax.config.update("jax_enable_x64", True)
    oc = export.OnlineController(CFG, ctl.init_params(CFG, jnp.float64), dtype=jnp.float64)
    scene = scene_from_config(CFG, jnp.float64)
    obs, _ = sim.sense(CFG, scene, scene.start_state, jnp.zeros(()), jax.random.PRNGKey(0))
    x = np.asarray(scene.start_state)
    clean = dict(pixels=np.asarray(obs.s), gimbal=x[3:].copy(), base_pose=x[:3].copy(), lidar_ranges=np.asarray(obs.lidar.ranges))
    return oc, clean


class Driver:
    """Steps the controller at 20 Hz and checks the input contract on every step."""

    def __init__(self, rig, warm: int = 12):
        self.oc, self.clean = rig
        self.oc.reset()
        self.t = 0.0
        self.prev = np.zeros(4)
        for _ in range(warm):  # get the base moving so braking is visible
            self.step()
            assert self.oc.status.ok, self.oc.status
        assert self.prev[0] > 0.05

    def step(self, t=None, **bad):
        obs = dict(self.clean)
        obs.update(bad)
        if t is None:
            self.t += CFG.sim.dt
            t = self.t
        u = self.oc.step(timestamp=t, **obs)
        assert u.shape == (4,) and np.all(np.isfinite(u)), u
        assert np.all(u >= U_MIN - 1e-12) and np.all(u <= U_MAX + 1e-12), u
        assert np.all(np.abs(u - self.prev) <= DU + 1e-9), (u, self.prev)
        self.prev = u
        return u


def _critic(oc):
    return [np.asarray(a).copy() for a in (oc.state.critic.L_risk, oc.state.critic.L_safe)]


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b))


def assert_status(oc, level, *reasons):
    st = oc.status
    assert st.level == level, st
    for r in reasons:
        assert r in st.reasons, st
    assert guard.level_of(st.reasons) == st.level


def test_clean_observation_is_ok_and_learns(rig):
    d = Driver(rig)
    before = _critic(d.oc)
    d.step()
    assert d.oc.status.ok and d.oc.status.learned
    assert not _same(before, _critic(d.oc))  # TD adapts on clean data


@pytest.mark.parametrize("kind", ["nan", "inf", "outside", "mask"])
def test_partial_features_degrade_and_skip_td(rig, kind):
    d = Driver(rig)
    px = d.clean["pixels"].copy()
    extra = {}
    if kind == "nan":
        px[2:4] = np.nan
        reason = "pixels_nonfinite"
    elif kind == "inf":
        px[4] = np.inf
        reason = "pixels_nonfinite"
    elif kind == "outside":
        px[0] = CFG.camera.width + 50.0
        reason = "features_outside_image"
    else:
        extra["visible"] = np.array([True, True, False, True])
        reason = "features_masked"
    before = _critic(d.oc)
    d.step(pixels=px, **extra)
    assert_status(d.oc, "degraded", reason)
    assert not d.oc.status.learned and d.oc.status.detail["features_valid"] == 3
    d.step()  # the transition out of the bad sample is not learned from either
    assert d.oc.status.ok and not d.oc.status.learned
    assert _same(before, _critic(d.oc))
    d.step()
    assert d.oc.status.learned


@pytest.mark.parametrize("pixels", [None, np.full(8, np.nan), np.full(8, -1.0)], ids=["none", "all-nan", "all-outside"])
def test_target_lost_brakes_and_searches_toward_last_azimuth(rig, pixels):
    d = Driver(rig)
    oc = d.oc
    az, tilt = oc._search_target
    before = _critic(oc)
    v0 = d.prev[0]
    for k in range(40):
        u = d.step(pixels=pixels)
        assert_status(oc, "degraded", "target_lost")
        assert u[0] <= max(v0 - (k + 1) * DU[0], 0.0) + 1e-9  # the base brakes at its rate limit
    assert u[0] == 0.0 and u[1] == 0.0
    pan_des = guard.wrap(az - d.clean["base_pose"][2])
    err = pan_des - d.clean["gimbal"][0]
    if abs(err) > 1e-3:  # the gimbal searches toward where the target was last seen
        assert np.sign(u[2]) == np.sign(err) and abs(u[2]) <= oc.guard.search_rate + 1e-12
    assert _same(before, _critic(oc))


def test_target_lost_times_out_to_safe_stop(rig):
    d = Driver(rig)
    oc = d.oc
    t_seen = d.t
    while True:
        d.t += 4 * CFG.sim.dt  # under max_gap per sample: no gap, the clock moves on
        d.step(pixels=None)
        if d.t - t_seen <= oc.guard.lost_timeout_s:
            assert_status(oc, "degraded", "target_lost")
        else:
            assert_status(oc, "safe_stop", "target_lost_timeout")
            break
    for _ in range(10):
        u = d.step(pixels=None)
    assert np.all(u == 0.0)  # base at rest, gimbal holds
    d.step()  # the target is back: normal operation
    assert oc.status.ok


@pytest.mark.parametrize(
    "ranges,reason,level",
    [
        (np.array([]), "lidar_empty", "safe_stop"),
        (None, "lidar_missing", "safe_stop"),
        (np.full(CFG.lidar.num_beams, np.nan), "lidar_invalid", "safe_stop"),
        (np.ones(17), "lidar_beam_count", "safe_stop"),
        (np.full(CFG.lidar.num_beams, np.inf), "lidar_no_returns", "degraded"),
        (np.full(CFG.lidar.num_beams, 2 * CFG.lidar.max_range), "lidar_no_returns", "degraded"),
    ],
    ids=["empty", "missing", "all-nan", "beam-count", "all-inf", "all-beyond-max"],
)
def test_bad_scans(rig, ranges, reason, level):
    d = Driver(rig)
    before = _critic(d.oc)
    for _ in range(25):
        u = d.step(lidar_ranges=ranges)
        assert_status(d.oc, level, reason)
    if level == "safe_stop":
        assert u[0] == 0.0 and u[1] == 0.0  # braked to rest within 25 samples
    else:
        assert u[0] <= d.oc.guard.blind_speed + 1e-12
    assert _same(before, _critic(d.oc))


def test_some_invalid_beams_are_masked(rig):
    d = Driver(rig)
    r = d.clean["lidar_ranges"].copy()
    r[::10] = np.nan
    r[5] = -3.0
    d.step(lidar_ranges=r)
    assert_status(d.oc, "degraded", "lidar_invalid_beams")
    assert 0 < d.oc.status.detail["lidar_invalid_fraction"] <= d.oc.guard.max_invalid_beam_fraction


@pytest.mark.parametrize("side", [+1, -1])
@pytest.mark.parametrize("value", ["close", "-inf"])
def test_obstacle_inside_safety_radius_stops_and_turns_away(rig, side, value):
    d = Driver(rig)
    r = d.clean["lidar_ranges"].copy()
    B = CFG.lidar.num_beams
    j = B // 2 + side * (B // 8)  # a beam 22 deg to the left (+) or right (-) of straight ahead
    r[j] = -np.inf if value == "-inf" else 0.5 * R.safety_radius
    for _ in range(30):
        u = d.step(lidar_ranges=r)
        assert_status(d.oc, "safe_stop", "obstacle_inside_safety_radius")
    assert u[0] == 0.0
    assert np.sign(u[1]) == -side  # turns in place away from the intrusion
    assert d.oc.status.detail["nearest_m"] < R.safety_radius


def test_obstacle_behind_allows_moving_away():
    """With a 270 deg lidar a return behind the base inside r_f is degraded, not a stop."""
    cfg = dataclasses.replace(CFG, lidar=dataclasses.replace(CFG.lidar, fov_deg=270.0))
    ang = np.asarray(jnp.linspace(-math.radians(135), math.radians(135), cfg.lidar.num_beams))
    r = np.full(cfg.lidar.num_beams, np.inf)
    r[0] = 0.5 * R.safety_radius  # at -135 deg: behind-right
    c = guard.check_observation(cfg, guard.GuardSettings(), np.full(8, 300.0), [0.0, 0.0], [0, 0, 0], r, None,
                                np.zeros(2), np.zeros(3), ang)
    assert "obstacle_close_behind" in c.reasons and guard.level_of(c.reasons) == "degraded"
    u = guard.shape_command(cfg, guard.GuardSettings(), np.array([0.3, 0.1, 0.0, 0.0]), c.reasons, c.detail, c.gimbal, c.base_pose, None)
    assert u[0] == 0.3


def test_timestamps_repeated_backwards_gap_nonfinite(rig):
    d = Driver(rig)
    oc = d.oc
    u_prev = d.prev.copy()
    steps = oc.steps
    state_before = oc.state
    u = d.step(t=d.t)  # repeated
    assert_status(oc, "degraded", "timestamp_repeated")
    np.testing.assert_array_equal(u, u_prev)
    assert oc.state is state_before  # the sample is skipped
    u = d.step(t=float("nan"))
    assert_status(oc, "degraded", "timestamp_nonfinite")
    for _ in range(oc.guard.max_clock_stalls):
        u = d.step(t=d.t)
    assert_status(oc, "safe_stop", "clock_stalled")
    assert u[0] < u_prev[0]  # braking while the clock stalls
    assert oc.steps == steps + 2 + oc.guard.max_clock_stalls
    # backwards: re-anchored, no TD across it, then normal again
    before = _critic(oc)
    d.t -= 10.0
    d.step()
    assert_status(oc, "degraded", "timestamp_backwards")
    assert not oc.status.learned
    d.step()
    assert oc.status.ok
    assert _same(before, _critic(oc))
    # a jump forward drops the transition
    d.t += 5.0
    d.step()
    assert_status(oc, "degraded", "timestamp_gap")
    assert oc.gaps == 1 and not oc.status.learned


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("where", ["at-max", "beyond-max", "at-min", "beyond-min"])
def test_gimbal_at_or_beyond_limits(rig, axis, where):
    d = Driver(rig)
    lo, hi = [(R.pan_min, R.pan_max), (R.tilt_min, R.tilt_max)][axis]
    g = d.clean["gimbal"].copy()
    g[axis] = {"at-max": hi, "beyond-max": hi + 0.3, "at-min": lo, "beyond-min": lo - 0.3}[where]
    for _ in range(8):
        u = d.step(gimbal=g)
        assert_status(d.oc, "degraded", "gimbal_beyond_limit" if "beyond" in where else "gimbal_at_limit")
    if "max" in where:  # no rate further out once the rate limit lets it reach zero
        assert u[2 + axis] <= 0.0
    else:
        assert u[2 + axis] >= 0.0


@pytest.mark.parametrize("field,reason", [("gimbal", "gimbal_nonfinite"), ("base_pose", "odometry_nonfinite")])
def test_nonfinite_encoders_safe_stop(rig, field, reason):
    d = Driver(rig)
    bad = d.clean[field].copy()
    bad[0] = np.nan
    for _ in range(25):
        u = d.step(**{field: bad})
        assert_status(d.oc, "safe_stop", reason)
    assert u[0] == 0.0 and u[1] == 0.0
    if field == "gimbal":
        assert np.all(u[2:] == 0.0)  # the gimbal holds


def test_structural_errors_name_the_argument(rig):
    oc, clean = rig
    oc.reset()
    cases = [
        (dict(pixels=np.zeros(6)), "pixels"),
        (dict(gimbal=[0.0, 0.0, 0.0]), "gimbal"),
        (dict(base_pose="x"), "base_pose"),
        (dict(visible=[True, False]), "visible"),
        (dict(lidar_ranges=[["a"]]), "lidar_ranges"),
    ]
    for bad, name in cases:
        obs = dict(clean)
        obs.update(bad)
        with pytest.raises(guard.ObservationError, match=name):
            oc.step(timestamp=0.0, **obs)
    with pytest.raises(guard.ObservationError, match="timestamp"):
        oc.step(timestamp="noon", **clean)
    with pytest.raises(guard.ObservationError, match="lidar"):
        oc.step(timestamp=0.0, lidar_points=np.zeros((2, 2)), **clean)
    assert issubclass(guard.ObservationError, ValueError)


def test_failed_or_nonfinite_core_output(rig, monkeypatch):
    d = Driver(rig)
    oc = d.oc
    real, layout = oc._call, oc._layout

    def broken(*args):  # the deployed step's packed carry, unpacked, corrupted and packed again
        u, c1, info = layout.unpack_host(real(*args))
        info = dict(info, flags=np.asarray(ctl.FLAG_QP_FAILED | ctl.FLAG_FALLBACK, np.int32),
                    critic_spread=np.asarray(np.nan, u.dtype))  # what the step reports of a NaN critic
        bad_critic = c1.critic.replace(L_risk=np.full_like(c1.critic.L_risk, np.nan))
        return oc._device(layout.pack_host((np.full_like(u, np.nan), c1.replace(critic=bad_critic), info)))

    before = _critic(oc)
    monkeypatch.setattr(oc, "_call", broken)
    u = d.step()
    assert_status(oc, "safe_stop", "qp_fallback", "controller_output_nonfinite", "td_rejected")
    assert np.all(np.isfinite(u))
    assert _same(before, _critic(oc))  # the corrupt critic is not kept
    monkeypatch.setattr(oc, "_call", real)
    d.step()
    assert np.all(np.isfinite(_critic(oc)[0]))


def test_critic_check():
    g = guard.GuardSettings()
    eye = np.eye(8)
    assert guard.critic_ok(eye, eye, g)
    assert not guard.critic_ok(np.full((8, 8), np.nan), eye, g)
    assert not guard.critic_ok(np.diag(np.r_[np.zeros(7), 13.0]), eye, g)  # cond = e^13 > bound
    asym = eye.copy()
    asym[0, 1] = 1.0
    assert not guard.critic_ok(eye, asym, g)
    # with the eigenvalues the controller state carries: the same verdicts as a fresh eigvalsh
    rng = np.random.default_rng(0)
    for span in (1.0, 0.9 * g.log_eig_span_max, 1.1 * g.log_eig_span_max):
        Q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        w = np.linspace(-span / 2, span / 2, 8)
        L = Q @ np.diag(w) @ Q.T
        L = 0.5 * (L + L.T)
        assert guard.critic_ok(L, eye, g, np.stack([w, np.zeros(8)])) == guard.critic_ok(L, eye, g) == (span <= g.log_eig_span_max)
    assert not guard.critic_ok(eye, eye, g, np.stack([np.full(8, np.nan), np.zeros(8)]))  # a non-finite carried eigenvalue
    assert not guard.critic_ok(np.full((8, 8), np.nan), eye, g, np.zeros((2, 8)))  # the logs themselves still checked


def test_critic_health_on_device_gives_the_guards_verdict():
    """The deployed step's critic_spread / critic_asym (adp.critic_health, jitted) give the verdict
    of the numpy critic_ok on the same critic and carried eigenvalues: spreads on both sides of the
    bound, an asymmetric log, a NaN entry, a NaN eigenvalue."""
    g = guard.GuardSettings()
    health = jax.jit(adp.critic_health)
    rng = np.random.default_rng(1)
    cases = []
    for span in (1.0, 0.99 * g.log_eig_span_max, 1.01 * g.log_eig_span_max):
        Q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        w = np.linspace(-span / 2, span / 2, 8)
        L = 0.5 * (Q @ np.diag(w) @ Q.T + (Q @ np.diag(w) @ Q.T).T)
        cases.append((L, np.eye(8), np.stack([w, np.zeros(8)])))
    asym = np.eye(8)
    asym[0, 1] = 1e-3
    cases.append((np.eye(8), asym, np.zeros((2, 8))))
    nan_L = np.eye(8)
    nan_L[2, 3] = np.nan
    cases.append((nan_L, np.eye(8), np.zeros((2, 8))))
    cases.append((np.eye(8), np.eye(8), np.stack([np.full(8, np.nan), np.zeros(8)])))
    verdicts = []
    for L_r, L_s, w in cases:
        critic = adp.CriticParams(L_risk=jnp.asarray(L_r, jnp.float32), L_safe=jnp.asarray(L_s, jnp.float32))
        eig = adp.CriticEig(log_eigs=jnp.asarray(w, jnp.float32), eigvecs=jnp.zeros((2, 8, 8), jnp.float32))
        spread, asy = health(critic, eig)
        verdicts.append(guard.critic_stats_ok(spread, asy, g))
        assert verdicts[-1] == guard.critic_ok(L_r, L_s, g, w)
    assert verdicts == [True, True, False, False, False, False]


def test_guard_settings_validation():
    with pytest.raises(ValueError, match="guard.search_rate"):
        guard.GuardSettings(search_rate=float("nan"))
    with pytest.raises(ValueError, match="guard.min_features"):
        guard.GuardSettings(min_features=5)
    with pytest.raises(ValueError, match="guard.blind_speed"):
        guard.GuardSettings(blind_speed=-1.0)


def test_odometry_jump_is_flagged_and_not_learned(rig):
    d = Driver(rig)
    bp = d.clean["base_pose"].copy()
    bp[0] += 5.0
    d.step(base_pose=bp)
    assert_status(d.oc, "degraded", "odometry_jump")
    assert not d.oc.status.learned and d.oc.status.detail["odometry_jump_m"] > 4.9


def test_a_jump_across_the_float_range_is_flagged_without_a_warning(rig):
    """Two finite poses whose difference overflows (the online fuzz found numpy's overflow warning
    there): an infinite jump, flagged as any other."""
    import warnings

    d = Driver(rig)
    bp = d.clean["base_pose"].copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d.step(base_pose=np.array([-1e308, -1e308, 0.0]))
        d.step(base_pose=np.array([1e308, 1e308, bp[2]]))
    assert_status(d.oc, "degraded", "odometry_jump")
    assert d.oc.status.detail["odometry_jump_m"] == np.inf


# --------------------------------------------------------------------------------------------
# Fuzzing: random sequences of clean and corrupted samples (hypothesis profile from conftest)
# --------------------------------------------------------------------------------------------

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_any = st.floats(allow_nan=True, allow_infinity=True)
_B = CFG.lidar.num_beams


def _vec(n):
    return st.lists(_any, min_size=n, max_size=n).map(np.asarray)


@st.composite
def corrupted_sample(draw, clean):
    """(observation kwargs, timestamp increment) with each field clean or corrupted."""
    obs = dict(clean)
    px = draw(st.sampled_from(["clean", "noise", "random", "none", "partial"]))
    if px == "noise":
        obs["pixels"] = clean["pixels"] + draw(st.floats(-50, 50))
    elif px == "random":
        obs["pixels"] = draw(_vec(8))
    elif px == "none":
        obs["pixels"] = None
    elif px == "partial":
        p = clean["pixels"].copy()
        p[draw(st.integers(0, 7))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, -10.0, 1e9]))
        obs["pixels"] = p
    if draw(st.booleans()):
        obs["visible"] = np.asarray(draw(st.lists(st.booleans(), min_size=4, max_size=4)))
    gm = draw(st.sampled_from(["clean", "random", "limit"]))
    if gm == "random":
        obs["gimbal"] = draw(_vec(2))
    elif gm == "limit":
        obs["gimbal"] = np.array([R.pan_max, R.tilt_min]) + draw(st.floats(-0.5, 0.5))
    if draw(st.integers(0, 4)) == 0:
        obs["base_pose"] = draw(_vec(3))
    sc = draw(st.sampled_from(["clean", "empty", "length", "inf", "nan", "random", "close", "none"]))
    if sc == "empty":
        obs["lidar_ranges"] = np.array([])
    elif sc == "length":
        obs["lidar_ranges"] = np.ones(draw(st.integers(1, 2 * _B)))
    elif sc in ("inf", "nan"):
        obs["lidar_ranges"] = np.full(_B, np.inf if sc == "inf" else np.nan)
    elif sc == "random":
        obs["lidar_ranges"] = draw(st.lists(_any, min_size=_B, max_size=_B).map(np.asarray))
    elif sc == "close":
        r = clean["lidar_ranges"].copy()
        r[draw(st.integers(0, _B - 1))] = draw(st.sampled_from([0.0, 0.1, -np.inf]))
        obs["lidar_ranges"] = r
    elif sc == "none":
        obs["lidar_ranges"] = None
    dt = draw(st.sampled_from([CFG.sim.dt, CFG.sim.dt, 0.0, -1.0, 3.0, np.nan, np.inf]))
    return obs, dt


@settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], deadline=None)
@given(data=st.data())
def test_fuzz_online_step_never_fails_open(rig, data):
    """Any sequence of clean/corrupted samples: only finite, limited inputs; a consistent status;
    the critic stays finite, SPD and inside its condition bound, and unchanged on non-ok samples."""
    oc, clean = rig
    oc.reset()
    n = data.draw(st.integers(1, 12), label="steps")
    t, prev = 0.0, np.zeros(4)
    for _ in range(n):
        obs, dt = data.draw(corrupted_sample(clean))
        t = t + dt if np.isfinite(t) else 0.0
        before = None if oc.state is None else _critic(oc)
        u = oc.step(timestamp=t, **obs)
        assert u.shape == (4,) and np.all(np.isfinite(u))
        assert np.all(u >= U_MIN - 1e-12) and np.all(u <= U_MAX + 1e-12)
        assert np.all(np.abs(u - prev) <= DU + 1e-9)
        prev = u
        stt = oc.status
        assert stt.level in (guard.OK, guard.DEGRADED, guard.SAFE_STOP)
        assert set(stt.reasons) <= set(guard.REASONS) and guard.level_of(stt.reasons) == stt.level
        if oc.state is not None:
            L = _critic(oc)
            assert guard.critic_ok(L[0], L[1], oc.guard)
            if before is not None and not stt.learned:
                assert _same(before, L)
        if not np.isfinite(t):
            t = 0.0


def test_every_reason_is_documented():
    text = open("docs/online.md").read()
    for r, (level, _) in guard.REASONS.items():
        assert f"| `{r}` | {level} |" in text, r


def test_search_azimuth_matches_the_camera_model():
    """guard.target_azimuth (numpy) equals vicg.target_azimuth on kinematics.camera_pose (eq. 35)."""
    from covg_jax.model import camera, kinematics as kin
    from covg_jax.control import vicg

    rng = np.random.default_rng(0)
    K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
    geom = kin.Geometry.from_config(CFG.robot, jnp.float64)
    for _ in range(20):
        x = rng.uniform([-5, -5, -4, -2.5, -1.1], [5, 5, 4, 2.5, 0.7])
        s = rng.uniform(0, [CFG.camera.width, CFG.camera.height] * 4)
        vis = rng.random(4) < 0.7
        vis[rng.integers(4)] = True
        xn, yn = camera.normalized(K, jnp.asarray(s))
        w = jnp.asarray(vis, jnp.float64)
        c = jnp.stack([jnp.sum(xn * w), jnp.sum(yn * w)]) / jnp.sum(w)
        ref = float(vicg.target_azimuth(kin.camera_pose(jnp.asarray(x), geom)[:3, :3], c))
        assert abs(guard.wrap(guard.target_azimuth(CFG, x, s, vis) - ref)) < 1e-9


# the parameter path in the slow tier: every other test of this module drives it (the rig); the
# serialized function (where the recompile was seen) stays in the fast suite
@pytest.mark.parametrize("use_function", [pytest.param(False, marks=pytest.mark.slow), True], ids=["parameter-path", "serialized-function"])
def test_guard_interventions_do_not_recompile(rig, use_function):
    """Replacing state leaves (has_prev, u_last, plan_ok) on a guard intervention must not change
    the jitted call's signature: one compile, else the first intervention stalls the loop for
    seconds (seen with the serialized function before its arguments were made uniform)."""
    _, clean = rig
    oc = export.OnlineController.load("checkpoints/paper_sim", use_function=use_function, dtype="float64")
    for k in range(8):
        obs = dict(clean)
        if k in (3, 4):
            obs["pixels"] = None
        oc.step(timestamp=0.05 * k, **obs)
    assert oc.status.ok
    jitted = oc._call  # the deployed step on both paths
    assert jitted._cache_size() == 1


def test_serialized_step_of_another_state_layout_is_refused():
    """A bundle's serialized step exported before the controller state's layout changed (it takes
    other leaves) is refused when the controller is built, naming the command that refreshes it."""
    from covg_jax.bundle import BundleError

    jax.config.update("jax_enable_x64", True)
    old = jax.export.export(jax.jit(lambda a, b: (a + b,)))(jax.ShapeDtypeStruct((2,), jnp.float64), jax.ShapeDtypeStruct((2,), jnp.float64))
    with pytest.raises(BundleError, match=r"takes 2 inputs, this library's step \d+ .*covg_jax.bundle refresh"):
        export.OnlineController(CFG, ctl.init_params(CFG, jnp.float64), dtype=jnp.float64, exported=old)
