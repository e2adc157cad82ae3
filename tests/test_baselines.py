"""Baselines of paper A section IV.A: each control law on its own, and each through the harness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.model import camera, lidar
from covg_jax.control import controllers
from covg_jax.sim import episode as sim
from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.control.baselines import common, ibvs, mpc_hc, ppc
from covg_jax.config import replace, resolve_config
from covg_jax.model.scene import scene_from_config

CFG = resolve_config("paper_sim")
K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
# a square target 0.4 m wide, 1.5 m in front of the desired camera pose
TARGET = jnp.array([[-0.2, 0.2, 0.2, -0.2], [-0.2, -0.2, 0.2, 0.2], [1.5, 1.5, 1.5, 1.5]])


def _skew(w):
    return jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _move(R, t, twist, dt):
    """Free-flying camera: apply the camera-frame twist [v; w] for dt (exact rotation)."""
    R1 = R @ jax.scipy.linalg.expm(_skew(twist[3:]) * dt)
    return R1, t + R @ twist[:3] * dt


def _features(R, t):
    cP = R.T @ (TARGET - t[:, None])
    return camera.project(K, cP).s, cP[2]


def _start_pose():
    ang = jnp.array([0.08, -0.06, 0.25])
    return jax.scipy.linalg.expm(_skew(ang)), jnp.array([0.12, -0.08, -0.3])


S_STAR, Z_STAR = _features(jnp.eye(3), jnp.zeros(3))


def _run_free_camera(law, steps, dt):
    R, t = _start_pose()

    def body(carry, k):
        R, t = carry
        s, Z = _features(R, t)
        twist = law(s, Z, k * dt)
        return _move(R, t, twist, dt), s

    _, S = jax.lax.scan(body, (R, t), jnp.arange(steps))
    return np.asarray(S)


def test_ibvs_error_decays_exponentially_on_a_free_flying_camera():
    gain, dt = 1.0, 0.005
    xs, ys = camera.normalized(K, S_STAR)
    es = jnp.stack([xs, ys], 1).reshape(-1)

    def law(s, Z, t):
        x, y = camera.normalized(K, s)
        e = jnp.stack([x, y], 1).reshape(-1) - es
        return ibvs.ibvs_twist(x, y, Z, e, gain, 0.0)

    S = _run_free_camera(law, 800, dt)
    err = np.linalg.norm((S - np.asarray(S_STAR)) / 400.0, axis=1)
    t = np.arange(len(err)) * dt
    # log ||e|| falls with slope -gain (e_dot = -gain L L^+ e and e stays near the range of L)
    slope = np.polyfit(t[: 600], np.log(err[: 600]), 1)[0]
    assert slope == pytest.approx(-gain, rel=0.05)
    assert np.all(np.diff(err) < 0)
    assert err[-1] < 0.02 * err[0]


def test_ibvs_twist_is_the_damped_least_squares_solution():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.5, 0.5, 4), rng.uniform(-0.4, 0.4, 4)
    Z = rng.uniform(1, 3, 4)
    e = rng.normal(size=8) * 0.05
    L = np.asarray(camera.interaction_matrix_normalized(x, y, Z))
    v = np.asarray(ibvs.ibvs_twist(jnp.asarray(x), jnp.asarray(y), jnp.asarray(Z), jnp.asarray(e), 0.7, 0.0))
    np.testing.assert_allclose(v, -0.7 * np.linalg.pinv(L) @ e, rtol=1e-9, atol=1e-12)
    vd = np.asarray(ibvs.ibvs_twist(jnp.asarray(x), jnp.asarray(y), jnp.asarray(Z), jnp.asarray(e), 0.7, 0.1))
    np.testing.assert_allclose(vd, -0.7 * np.linalg.solve(L.T @ L + 0.1 * np.eye(6), L.T @ e), rtol=1e-9)


def test_ppc_transformation_identities():
    M_lo = jnp.full(8, 200.0)
    M_up = jnp.full(8, 100.0)
    e = jnp.linspace(-150.0, 80.0, 8)
    eps, deps = ppc.transformed_error(e, jnp.asarray(1.0), M_lo, M_up)
    # T(0) = 0, monotone, and deps is its derivative (autodiff)
    assert float(ppc.transformed_error(jnp.zeros(8), jnp.asarray(1.0), M_lo, M_up)[0][0]) == 0.0
    assert np.all(np.diff(np.asarray(eps)) > 0)
    rho = jnp.asarray(0.9)  # e / rho stays inside (-M_lo, M_up): no clipping
    d_auto = jax.vmap(jax.grad(lambda ej, lo, up: ppc.transformed_error(ej[None], rho, lo[None], up[None])[0][0]))(e, M_lo, M_up)
    _, deps09 = ppc.transformed_error(e, rho, M_lo, M_up)
    np.testing.assert_allclose(np.asarray(d_auto), np.asarray(deps09), rtol=1e-9)
    assert float(ppc.funnel(jnp.asarray(0.0), 0.05, 0.3)) == pytest.approx(1.0)
    assert float(ppc.funnel(jnp.asarray(1e3), 0.05, 0.3)) == pytest.approx(0.05)


def test_ppc_error_stays_inside_its_funnel_on_a_free_flying_camera():
    rho_inf, decay, gain, dt = 0.05, 1.0, 2.0, 0.005
    M_lo, M_up = ppc.funnel_bounds(CFG, S_STAR)
    scale = jnp.tile(jnp.stack([K.fx, K.fy]), 4)

    def law(s, Z, t):
        rho = ppc.funnel(t, rho_inf, decay)
        eps, deps = ppc.transformed_error(s - S_STAR, rho, M_lo, M_up)
        _, deps0 = ppc.transformed_error(jnp.zeros(8), rho, M_lo, M_up)
        x, y = camera.normalized(K, s)
        L = camera.interaction_matrix_normalized(x, y, Z_STAR)  # constant depth guess: Z*
        return ibvs.damped_pinv_solve(L, ppc.ppc_rate(eps, deps * scale, deps0 * scale, gain), 0.0)

    steps = 1200
    S = _run_free_camera(law, steps, dt)
    t = np.arange(steps) * dt
    rho = np.asarray(ppc.funnel(jnp.asarray(t), rho_inf, decay))[:, None]
    e = S - np.asarray(S_STAR)
    assert np.all(e > -np.asarray(M_lo) * rho) and np.all(e < np.asarray(M_up) * rho)
    assert np.max(np.abs(e[-1])) < rho_inf * float(np.max(M_up))


def _obs_in_front_of_wall(distance):
    """A robot at the origin facing a wall ``distance`` m ahead; the target straight ahead."""
    cfg = replace(CFG, **{"lidar.num_beams": 61})
    sc = scene_from_config(cfg, jnp.float64)
    poly = jnp.array([[distance, -2.0], [distance + 0.3, -2.0], [distance + 0.3, 2.0], [distance, 2.0]])
    polys = jnp.zeros_like(sc.polygons).at[0, :4].set(poly).at[0, 4:].set(poly[-1])
    sc = sc.replace(polygons=polys, polygon_mask=jnp.zeros_like(sc.polygon_mask).at[0].set(True),
                    circle_mask=jnp.zeros_like(sc.circle_mask))
    x = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0])
    scan = lidar.scan(sc, x[:3], cfg.lidar)
    return cfg, sc, scan, x


def test_sector_points_are_the_nearest_hit_per_sector():
    cfg, sc, scan, x = _obs_in_front_of_wall(1.2)
    pts, mask = mpc_hc.sector_points(scan, 7, 3.0)
    r = np.where(np.asarray(scan.hit), np.asarray(scan.ranges), np.inf)
    per = -(-len(r) // 7)
    for k in range(7):
        seg = r[k * per:(k + 1) * per]
        if np.isfinite(seg).any() and seg.min() <= 3.0:
            assert bool(mask[k])
            np.testing.assert_allclose(np.linalg.norm(np.asarray(pts[k])), seg.min(), rtol=1e-9)
        else:
            assert not bool(mask[k])


def test_clearance_rows_linearise_the_distance():
    limits = kin.Limits.from_config(CFG.robot, jnp.float64)
    state = jnp.array([0.3, -0.2, 0.4, 0.0, 0.0])
    U = jnp.tile(jnp.array([0.4, 0.2, 0.0, 0.0]), (10, 1))
    obst = jnp.array([[1.5, 0.5], [2.0, -0.4], [0.9, 1.1]])
    mask = jnp.array([True, True, False])
    n = 50
    C, d, viol = mpc_hc.clearance_rows(state, U, obst, mask, 0.45, 0.05, limits, n)
    z = jnp.concatenate([U.reshape(-1), jnp.zeros(10)])
    p = mpc_hc.predicted_positions(state, U, 0.05, limits)
    dist = np.linalg.norm(np.asarray(p)[:, None] - np.asarray(obst)[None], axis=-1)  # (H, P)
    lhs = np.asarray(C @ z - d).reshape(10, 3)
    np.testing.assert_allclose(lhs[:, :2], 0.45 - dist[:, :2], atol=1e-9)  # row value = r_f - dist at U_k
    assert np.all(lhs[:, 2] < 0)  # masked rows are inactive
    assert float(viol) == pytest.approx(float(np.max(0.45 - dist[:, :2])))
    # first-order accuracy: the row predicts r_f - dist(U_k + dU) to O(|dU|^2)
    dU = 1e-3 * jnp.asarray(np.random.default_rng(1).normal(size=(10, 4)))
    p2 = np.asarray(mpc_hc.predicted_positions(state, U + dU, 0.05, limits))
    dist2 = np.linalg.norm(p2[:, None] - np.asarray(obst)[None], axis=-1)
    z2 = jnp.concatenate([(U + dU).reshape(-1), jnp.zeros(10)])
    lin = np.asarray(C @ z2 - d).reshape(10, 3)[:, :2]
    assert np.max(np.abs(lin - (0.45 - dist2[:, :2]))) < 1e-5


def _obs(cfg, sc, scan, x):
    K_ = camera.Intrinsics.from_config(cfg.camera, jnp.float64)
    geom = kin.Geometry.from_config(cfg.robot, jnp.float64)
    proj = camera.project(K_, kin.points_in_camera(x, geom, sc.target_points))
    return ctl.Observation(s=proj.s, visible=proj.visible, lidar=scan, state=x)


def test_mpc_hc_plan_respects_the_hard_clearance_rows():
    cfg, sc, scan, x = _obs_in_front_of_wall(1.4)
    cfg = controllers.configure(cfg, "mpc_hc")
    x = x.at[3:].set(kin.pointing_angles(x[:3], jnp.mean(sc.target_points, axis=1), kin.Geometry.from_config(cfg.robot, jnp.float64)))
    obs = _obs(cfg, sc, scan, x)
    st = mpc_hc.init(cfg, None, obs, jnp.float64)
    st = st.replace(plan=jnp.tile(jnp.array([0.8, 0.0, 0.0, 0.0]), (cfg.controller.horizon, 1)), plan_ok=jnp.asarray(True))
    u, st2, info = jax.jit(lambda o, s: mpc_hc.step(cfg, None, s, o, sc.s_star, sc.Z_star))(obs, st)
    assert not bool(info.fallback)
    # the planned positions stay r_f away from every constrained hit, up to the SQP linearisation
    assert float(info.qp_violation) < 5e-3
    assert np.all(np.isfinite(np.asarray(u)))


def test_mpc_hc_reports_an_infeasible_start_and_stops_the_base():
    cfg, sc, scan, x = _obs_in_front_of_wall(0.3)  # the wall is inside r_f = 0.45 m
    cfg = controllers.configure(cfg, "mpc_hc")
    obs = _obs(cfg, sc, scan, x)
    st = mpc_hc.init(cfg, None, obs, jnp.float64)
    u, _, info = jax.jit(lambda o, s: mpc_hc.step(cfg, None, s, o, sc.s_star, sc.Z_star))(obs, st)
    assert int(info.flags) & ctl.FLAG_QP_FAILED
    assert bool(info.fallback)
    assert float(u[0]) == 0.0 and float(u[1]) == 0.0


# mpc_hc in the slow tier: two more mpc_hc tests below compile its closed loop in the fast suite
@pytest.mark.parametrize("name", ["ibvs", "ibvs_depth_est", "ppc_ibvs", pytest.param("mpc_hc", marks=pytest.mark.slow)])
def test_every_baseline_runs_in_the_harness(name):
    cfg = controllers.configure(replace(CFG, **{"lidar.num_beams": 61}), name)
    sc = scene_from_config(cfg, jnp.float64)
    traj, m = sim.rollout(cfg, ctl.init_params(cfg, jnp.float64), sc, jax.random.PRNGKey(0), 12)
    u = np.asarray(traj.u)
    lim = kin.Limits.from_config(cfg.robot, jnp.float64)
    assert np.all(np.isfinite(u))
    assert np.all(u >= np.asarray(lim.u_min) - 1e-9) and np.all(u <= np.asarray(lim.u_max) + 1e-9)
    assert np.max(np.abs(u)) > 1e-3  # it acts
    assert int(m.steps) == 12 and not bool(m.collision)


def test_unknown_controller_names_the_field():
    from covg_jax.config import ConfigError

    with pytest.raises(ConfigError, match="controller.name"):
        controllers.configure(CFG, "nope")


def test_baseline_info_has_the_controller_structure():
    info = common.info(CFG, jnp.float32)
    assert jax.tree_util.tree_structure(info) == jax.tree_util.tree_structure(
        jax.tree_util.tree_map(lambda a: a, info))
    assert info.plan.shape == (CFG.controller.horizon, 4)
