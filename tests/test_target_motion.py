"""Moving-target prediction (docs/controller.md D5): with a target velocity the QP's feature
prediction carries the back-projected points along, and the drift term is ds/dt of that motion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.model import camera, kinematics as kin
from covg_jax.control import mpc
from covg_jax.config import resolve_config

CFG = resolve_config("hardware")
DT = jnp.float64
K = camera.Intrinsics.from_config(CFG.camera, DT)
GEOM = kin.Geometry.from_config(CFG.robot, DT)
LIM = kin.Limits.from_config(CFG.robot, DT)
H = CFG.controller.horizon


def _context(seed):
    rng = np.random.default_rng(seed)
    state = jnp.asarray([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.1)], DT)
    # four points 1.5-2.5 m in front of the camera
    cP = np.stack([rng.uniform(-0.2, 0.2, 4), rng.uniform(-0.2, 0.2, 4), rng.uniform(1.5, 2.5, 4)])
    s = camera.project(K, jnp.asarray(cP, DT)).s
    U_bar = jnp.asarray(rng.uniform(-0.3, 0.3, (H, 4)), DT)
    v_t = jnp.asarray(rng.uniform(-0.4, 0.4, 3), DT)
    return state, s, jnp.asarray(cP[2], DT), U_bar, v_t


def test_static_target_has_no_drift_and_the_same_prediction():
    state, s, Z, U_bar, _ = _context(0)
    p0 = mpc.predict(CFG, K, GEOM, LIM, state, s, Z, U_bar)
    p1 = mpc.predict(CFG, K, GEOM, LIM, state, s, Z, U_bar, jnp.zeros(3, DT))
    assert np.all(np.asarray(p0.drift) == 0.0)
    np.testing.assert_allclose(p0.s, p1.s, atol=1e-12)
    np.testing.assert_allclose(p0.A, p1.A, atol=1e-12)


def test_moving_target_prediction_is_the_moved_points_seen_from_the_nominal_poses():
    for seed in range(5):
        state, s, Z, U_bar, v_t = _context(seed)
        pred = mpc.predict(CFG, K, GEOM, LIM, state, s, Z, U_bar, v_t)
        wM = kin.camera_pose(state, GEOM)
        wP = wM[:3, :3] @ mpc.back_project(K, s, Z) + wM[:3, 3:4]
        dt = CFG.sim.dt
        for i in range(1, H + 1):
            cP = kin.points_in_camera(pred.states[i], GEOM, wP + i * dt * v_t[:, None])
            np.testing.assert_allclose(pred.s[i], camera.project(K, cP).s, atol=1e-9)

            def pix(t):
                return camera.project(K, kin.points_in_camera(pred.states[i], GEOM, wP + t * v_t[:, None])).s

            h = 1e-5
            fd = (pix(i * dt + h) - pix(i * dt - h)) / (2 * h)
            np.testing.assert_allclose(pred.drift[i], fd, rtol=1e-6, atol=1e-6)


def test_drift_equals_the_interaction_matrix_of_the_opposite_camera_velocity():
    """A point moving with w (camera frame) in front of a still camera is the camera moving with -w:
    ds/dt = L_v (-w) (eq. 5, translational columns)."""
    state, s, Z, U_bar, v_t = _context(3)
    pred = mpc.predict(CFG, K, GEOM, LIM, state, s, Z, U_bar, v_t)
    wRc = kin.camera_pose(state, GEOM)[:3, :3]
    w = wRc.T @ v_t
    x, y = camera.normalized(K, s)
    L = camera.interaction_matrix_normalized(x, y, Z)  # (8, 6) normalized
    scale = jnp.tile(jnp.stack([K.fx, K.fy]), 4)
    np.testing.assert_allclose(pred.drift[0], scale * (L[:, :3] @ (-w)), rtol=1e-9, atol=1e-9)


def test_assembled_tracking_residual_includes_the_drift():
    """With every input at zero and no error, the first-stage tracking gradient is that of the drift."""
    state, s, Z, _, v_t = _context(1)
    zeros = jnp.zeros((H, 4), DT)
    common = dict(cfg=CFG, K=K, geom=GEOM, limits=LIM, state=state, s=s, Z=Z, visible=jnp.ones(4, bool), s_star=s,
                  theta_ref=state[2], u_last=jnp.zeros(4, DT), U_bar=zeros, P_track=jnp.eye(8, dtype=DT))
    build = jax.jit(lambda v: mpc.assemble(**common, target_velocity=v))  # one program (v = 0: static)
    still, moving = build(jnp.zeros(3, DT)), build(v_t)
    assert float(jnp.linalg.norm(moving.f - still.f)) > 1e-3  # a new linear term: the drift
    # the unconstrained minimiser moves the camera along with the target (gimbal rates follow the drift)
    z_still = jnp.linalg.solve(still.H, -still.f)
    z_moving = jnp.linalg.solve(moving.H, -moving.f)
    assert bool(jnp.all(jnp.isfinite(moving.f)))
    assert float(jnp.linalg.norm(z_still[:4 * H])) < 1e-9  # nothing to do for a still target at s*
    d0 = moving.prediction.drift[0]
    rate = moving.prediction.A[0] @ z_moving[:4]  # the camera's own feature rate at the first step
    assert float(jnp.linalg.norm(rate + d0)) < 0.5 * float(jnp.linalg.norm(d0))


def test_target_centroid_is_fixed_under_rotation_about_it():
    """D8: turning the viewing pose q about the vertical through the target centroid moves the goal
    [gx, gy] by ~ the viewing distance times the angle, the centroid the velocity comes from not at all."""
    from covg_jax.control import goal

    s_star = jnp.asarray([282.0, 142.0, 358.0, 142.0, 358.0, 218.0, 282.0, 218.0], DT)
    cP = goal.target_in_desired_camera(K, s_star, jnp.full((4,), 1.8, DT))
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = jnp.asarray([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(-0.3, 0.3)], DT)
        c = goal.target_centroid_xy(q, GEOM, cP)
        d = rng.uniform(-0.2, 0.2)
        q2 = q.at[:2].set(c + kin.rot_z(jnp.asarray(d, DT))[:2, :2] @ (q[:2] - c)).at[2].add(d)
        np.testing.assert_allclose(goal.target_centroid_xy(q2, GEOM, cP), c, atol=1e-12)
        assert float(jnp.linalg.norm(q2[:2] - q[:2])) > 1.5 * abs(d)  # the goal itself swings on the lever


@pytest.mark.slow  # a 150-step hardware rollout (~25 s of compilation); the fast sibling is the centroid test above
def test_goal_velocity_estimate_follows_a_translating_target():
    """The controller's goal velocity (StepInfo.goal_v) converges to a noise-free marker's velocity."""
    import dataclasses

    from covg_jax.control import controller as ctl
    from covg_jax.sim import episode as sim, sweep
    from covg_jax.config import replace

    cfg = replace(CFG, **{"sim.pixel_noise_std": 0.0, "lidar.range_noise_std": 0.0, "sim.steps": 150})
    sc = jax.tree_util.tree_map(lambda a: a[0], sweep.make_scenes(cfg, 1, 0, fixed=True, dtype=jnp.float32))
    v = jnp.asarray([0.2, -0.1, 0.0], jnp.float32)  # constant marker velocity, no waypoints
    sc = sc.replace(target_velocity=v, waypoint_mask=jnp.zeros_like(sc.waypoint_mask))
    traj, _ = sim.rollout(cfg, ctl.init_params(cfg, jnp.float32), sc, jax.random.PRNGKey(0))
    est = np.asarray(traj.info.goal_v)[-50:]  # the last second, after 5 filter time constants
    np.testing.assert_allclose(est.mean(0), np.asarray(v[:2]), atol=0.02)
    assert dataclasses.is_dataclass(traj.info)


def test_terminal_base_tracking_adds_the_base_columns_to_the_critic_term_only():
    """D9 (docs/training.md): ``terminal_base_tracking`` scales the base columns of the terminal
    (critic) cost alone: equal to ``base_tracking`` it is the problem without it; its effect on the
    Hessian is exactly T_H^T P T_H with the base columns scaled, the tracking stages unchanged."""
    state, s, Z, U_bar, _ = _context(2)
    common = dict(cfg=CFG, K=K, geom=GEOM, limits=LIM, state=state, s=s, Z=Z, visible=jnp.ones(4, bool), s_star=s + 3.0,
                  theta_ref=state[2], u_last=jnp.zeros(4, DT), U_bar=U_bar, P_track=2.0 * jnp.eye(8, dtype=DT),
                  base_tracking=0.0)
    plain = mpc.assemble(**common)
    same = mpc.assemble(**common, terminal_base_tracking=0.0)
    np.testing.assert_array_equal(np.asarray(plain.H), np.asarray(same.H))
    full = mpc.assemble(**common, terminal_base_tracking=1.0)
    pred = mpc.predict(CFG, K, GEOM, LIM, state, s, Z, U_bar)
    T_full = mpc._stack_T(pred.A, CFG.sim.dt) / CFG.controller.pixel_scale
    n = 4 * H
    col0 = jnp.tile(jnp.asarray([0.0, 0.0, 1.0, 1.0], DT), H)
    d = 2.0 * 2.0 * (T_full[H].T @ T_full[H] - (T_full[H] * col0).T @ (T_full[H] * col0))  # 2 (quadratic form) x P
    np.testing.assert_allclose(np.asarray(full.H[:n, :n] - plain.H[:n, :n]), np.asarray(d), rtol=1e-9, atol=1e-9)
