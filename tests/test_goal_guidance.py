"""The default CoVG-MPC's goal estimate (goal.py), guidance (guidance.py) and closed-loop behaviour:
convergence from all around an obstacle-free goal, leaving a wall it stopped at."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from covg_jax.model import camera, kinematics as kin, lidar, numerics
from covg_jax.control import controller as ctl, goal, guidance
from covg_jax.sim import episode as sim, sweep
from covg_jax.config import replace, resolve_config
from covg_jax.model.scene import box_vertices, pad_polygon, point_gimbal, scene_from_config

CFG = resolve_config("paper_sim")
K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
GEOM = kin.Geometry.from_config(CFG.robot, jnp.float64)
EMPTY = scene_from_config(CFG).replace(circle_mask=jnp.zeros(8, bool), polygon_mask=jnp.zeros(8, bool))


def _f64(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


@pytest.fixture(scope="module")
def x64():
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", before)  # restore: the suite runs in float64 (conftest)


def test_base_goal_sees_s_star_for_every_heading(x64):
    # every point of the goal circle, with pan = yaw - theta, has the desired camera pose
    sc = _f64(EMPTY)
    d = sc.desired_state
    q = jnp.asarray([0.0, 0.0, d[2] + d[3], d[4]])
    cam_d = kin.camera_pose(d, GEOM)
    # the virtual state's pan origin coincides with the desired one: solve q's xy from it
    q = q.at[:2].set(d[:2] + (kin.rot_z(d[2])[:2, :2] - kin.rot_z(q[2])[:2, :2]) @ GEOM.pan_offset[:2])
    for theta in np.linspace(-3, 3, 7):
        g = goal.base_goal(q, jnp.asarray(theta), GEOM)
        st_ = jnp.asarray([g[0], g[1], theta, q[2] - theta, q[3]])
        np.testing.assert_allclose(np.asarray(kin.camera_pose(st_, GEOM)), np.asarray(cam_d), atol=1e-12)


def test_goal_estimate_recovers_the_desired_pose_from_random_starts(x64):
    scenes = _f64(sweep.make_scenes(CFG, 24, 5, fixed=False, dtype=jnp.float32))

    def one(sc):
        x = sc.start_state
        proj = camera.project(K, kin.points_in_camera(x, GEOM, sc.target_points))
        est = goal.estimate(jnp.zeros(4), jnp.asarray(False), x, proj.s, proj.visible, K, GEOM, sc.s_star, sc.Z_star,
                            CFG.camera.min_depth)
        true_Z = kin.points_in_camera(x, GEOM, sc.target_points)[2]
        return goal.base_goal(est.q, sc.desired_state[2], GEOM), est.ok, est.Z, true_Z

    g, ok, Z, Zt = jax.jit(jax.vmap(one))(scenes)
    valid = np.asarray(scenes.valid)
    assert np.all(np.asarray(ok)[valid])
    np.testing.assert_allclose(np.asarray(g)[valid], np.asarray(scenes.desired_state[:, :2])[valid], atol=1e-6)
    np.testing.assert_allclose(np.asarray(Z)[valid], np.asarray(Zt)[valid], rtol=1e-6)


def test_free_distances_match_the_corridor_margin():
    # a straight wall 2 m ahead: free distance along the heading = 2 - r_f; 90 degrees off: cap
    pts = jnp.stack([jnp.full(41, 2.0), jnp.linspace(-2, 2, 41)], -1)
    hit = jnp.ones(41, bool)
    dirs = jnp.asarray([[1.0, 0.0], [0.0, 1.0]])
    d = guidance.free_distances(pts, hit, jnp.zeros(2), dirs, 0.45, 3.0)
    np.testing.assert_allclose(np.asarray(d), [2.0 - 0.45, 3.0], atol=0.01)


@settings(max_examples=25, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(1.0, 5.0), st.floats(-1.0, 1.0))
def test_guidance_goes_straight_when_the_way_is_free(bearing, dist, heading_off):
    # no obstacle: the heading reference is the goal's bearing (within one candidate spacing)
    th = bearing + heading_off
    pose = jnp.asarray([0.0, 0.0, th])
    g = dist * jnp.asarray([np.cos(bearing), np.sin(bearing)])
    pts = jnp.zeros((5, 2))
    out = guidance.guide(CFG.controller.guidance, pose, g, pts, jnp.zeros(5, bool), jnp.asarray(bearing), jnp.asarray(0.0),
                         jnp.asarray(False), 0.45, np.pi / 2, 0.8, 2.6)
    spacing = 2 * np.pi / CFG.controller.guidance.num_headings
    err = abs(float(guidance.wrap(out.theta_ref - bearing)))
    assert err <= spacing / 2 + 1e-5
    assert float(out.v_ref) >= 0.0


@settings(max_examples=25, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(0.0, 0.19), st.floats(-3.0, 3.0), st.floats(0.0, 0.5))
def test_heading_is_left_free_near_a_goal_at_rest_only(bearing, dist, heading, goal_speed):
    """D12: within arrive_radius of a goal at rest the heading reference is the current heading
    (weight 0), whichever side the goal is on; the zone shrinks linearly with the goal's speed and
    is gone at arrive_speed (a moving target is followed with the heading)."""
    gc = CFG.controller.guidance
    pose = jnp.asarray([0.0, 0.0, heading])
    g = dist * jnp.asarray([np.cos(bearing), np.sin(bearing)])
    v_g = goal_speed * jnp.asarray([np.cos(bearing + 1.0), np.sin(bearing + 1.0)])
    out = guidance.guide(gc, pose, g, jnp.zeros((5, 2)), jnp.zeros(5, bool), jnp.asarray(bearing), jnp.asarray(0.0),
                         jnp.asarray(False), 0.45, np.pi / 2, 0.8, 2.6, goal_velocity=v_g)
    r_arrive = gc.arrive_radius * max(0.0, 1.0 - goal_speed / gc.arrive_speed)
    if dist <= r_arrive - 1e-6:
        assert float(out.heading_weight) == 0.0
        assert abs(float(guidance.wrap(out.theta_ref - heading))) < 1e-5
    elif dist > r_arrive + 1e-6:
        assert float(out.heading_weight) == 1.0
    assert float(out.v_ref) >= 0.0


def test_guidance_never_picks_a_blocked_heading_and_keeps_its_side():
    # a wall across the way to the goal, open at both ends: a side is chosen, the straight
    # heading is not, and the next call with the same scene keeps the side
    ys = jnp.linspace(-1.5, 1.5, 61)
    pts = jnp.stack([jnp.full(61, 1.0), ys], -1)
    hit = jnp.ones(61, bool)
    pose = jnp.asarray([0.0, 0.0, 0.0])
    g = jnp.asarray([4.0, 0.0])
    gc = CFG.controller.guidance
    a = guidance.guide(gc, pose, g, pts, hit, jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(False), 0.45, np.pi / 2, 0.8, 2.6)
    assert abs(float(a.theta_ref)) > 0.3 and float(a.free) > 0.5
    b = guidance.guide(gc, pose, g, pts, hit, jnp.asarray(0.0), a.choice, jnp.asarray(True), 0.45, np.pi / 2, 0.8, 2.6)
    assert np.sign(float(b.theta_ref)) == np.sign(float(a.theta_ref))
    # the mirrored preference: anchored on the other side, it stays there
    c = guidance.guide(gc, pose, g, pts, hit, jnp.asarray(0.0), -a.choice, jnp.asarray(True), 0.45, np.pi / 2, 0.8, 2.6)
    assert np.sign(float(c.theta_ref)) == -np.sign(float(a.theta_ref))


def _starts(n=24):
    """Start poses around the goal of EMPTY: distances 1-4 m behind it (away from the target),
    lateral offsets up to 1.5 m, headings all round."""
    d = np.asarray(EMPTY.desired_state)
    back = np.array([np.cos(d[2] + np.pi), np.sin(d[2] + np.pi)])
    side = np.array([-back[1], back[0]])
    out = []
    for i in range(n):
        along = [1.0, 2.5, 4.0][i % 3]
        lat = [-1.5, -0.75, 0.0, 0.75, 1.5][i % 5]
        along = max(along, 0.0) if abs(lat) < along else along
        xy = d[:2] + along * back + lat * side
        heading = -np.pi + 2 * np.pi * (i % 8) / 8 + 0.1
        out.append(np.array([xy[0], xy[1], heading, 0.0, 0.0]))
    return np.stack(out)


# the closed loop of the two behaviour tests below: one program (steps, beams, batch of 24 scenes)
# for both, the wall episode run in a batch padded to the 24 scenes
LOOP = replace(CFG, **{"sim.end_on_success": False, "sim.steps": 500, "lidar.num_beams": 91})
LOOP_SCENES = 24


def test_converges_from_all_around_an_obstacle_free_goal():
    cfg = LOOP
    starts = _starts(LOOP_SCENES)

    def scene_at(x0):
        return EMPTY.replace(start_state=point_gimbal(cfg, jnp.asarray(x0, jnp.float32), EMPTY.target_points))

    scenes = jax.vmap(scene_at)(jnp.asarray(starts, jnp.float32))
    params = ctl.init_params(cfg)
    m = sim.run_batch(cfg, params, scenes, jax.random.split(jax.random.PRNGKey(0), len(starts)))
    final = np.asarray(m.final_error_px)
    assert not np.any(np.asarray(m.collision)) and not np.any(np.asarray(m.lost))
    assert np.all(final < 3.0), np.round(final, 2)


def test_leaves_a_wall_it_stopped_at_without_spinning():
    # stopped at r_f in front of a wall across the way to the goal; the wall is open to one side
    d = np.asarray(EMPTY.desired_state)
    back = np.array([np.cos(d[2] + np.pi), np.sin(d[2] + np.pi)])
    side = np.array([-back[1], back[0]])
    start_xy = d[:2] + 3.5 * back
    gap = CFG.robot.safety_radius + 0.02 + 0.1  # clearance r_f to the wall face (box half-thickness 0.1)
    wall_c = start_xy - gap * back + 0.8 * side  # extends 2 m to one side, 0.2 m past the centreline on the other... then open
    poly = pad_polygon(box_vertices(wall_c, (0.2, 3.0), float(np.arctan2(back[1], back[0]))), CFG.scene.max_vertices)
    sc = EMPTY.replace(polygons=EMPTY.polygons.at[0].set(jnp.asarray(poly, jnp.float32)),
                       polygon_mask=EMPTY.polygon_mask.at[0].set(True))
    heading = float(np.arctan2(-back[1], -back[0]))
    sc = sc.replace(start_state=point_gimbal(CFG, jnp.asarray([*start_xy, heading, 0.0, 0.0], jnp.float32), sc.target_points))
    cfg = LOOP  # 500 steps, not ended on success; the checks read the first 10 s
    kept = sweep.FigureEpisodes(first=1, worst=0)
    batch = sim.pad_to(jax.tree_util.tree_map(lambda a: a[None], sc), LOOP_SCENES)
    m = sim.run_batch(cfg, ctl.init_params(cfg), batch, jax.random.split(jax.random.PRNGKey(0), LOOP_SCENES), on_chunk=kept)
    n = int(round(10.0 / cfg.sim.dt))
    X = np.asarray(kept.trajectories[0].states)[: n + 1]
    U = np.asarray(kept.trajectories[0].u_applied)[:n]
    assert not bool(m.collision[0])
    moved = np.linalg.norm(X[:, :2] - X[0, :2], axis=1)
    t_leave = np.argmax(moved > 0.5) * cfg.sim.dt
    assert moved.max() > 0.5 and t_leave <= 5.0, t_leave
    spin = (np.abs(U[:, 0]) < cfg.sim.stall_speed) & (np.abs(U[:, 1]) >= cfg.sim.spin_omega)
    longest, run = 0, 0
    for s_ in spin:
        run = run + 1 if s_ else 0
        longest = max(longest, run)
    assert longest * cfg.sim.dt <= 2.0, longest * cfg.sim.dt


# ---- D6: the admissible goal ----------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(gx=st.floats(-1.0, 1.0), gy=st.floats(-1.0, 1.0))
def test_admissible_goal_single_point(gx, gy):
    """A goal inside a point's rho-disc moves radially to its edge; a goal outside stays put."""
    pts = jnp.asarray([[0.0, 0.0], [5.0, 5.0]], jnp.float64)
    hit = jnp.asarray([True, False])  # the second point is not a hit: ignored
    g = jnp.asarray([gx, gy], jnp.float64)
    rho = 0.65
    out = np.asarray(guidance.admissible_goal(pts, hit, g, rho))
    r = float(np.hypot(gx, gy))
    if r >= rho:
        np.testing.assert_array_equal(out, np.asarray(g))
    elif r > 1e-3:
        np.testing.assert_allclose(np.linalg.norm(out), rho, rtol=1e-9)
        np.testing.assert_allclose(out / rho, np.asarray(g) / r, atol=1e-9)  # same direction


def test_admissible_goal_leaves_a_wall_band_on_its_own_side():
    """Goal 0.3 m in front of a wall of scan points: it ends rho in front of the wall, laterally in place."""
    ys = jnp.linspace(-2.0, 2.0, 81, dtype=jnp.float64)
    pts = jnp.stack([jnp.full_like(ys, 1.0), ys], 1)
    hit = jnp.ones(81, bool)
    out = np.asarray(guidance.admissible_goal(pts, hit, jnp.asarray([0.7, 0.12], jnp.float64), 0.65))
    d = np.min(np.linalg.norm(np.asarray(pts) - out[None], axis=1))
    assert d >= 0.65 - 2e-3 and out[0] < 0.7 and abs(out[1] - 0.12) < 0.05


def test_noise_margin_grows_r_f_by_the_lidar_noise_only_in_the_default_controller():
    """D7: r_f + noise_sigmas * lidar.range_noise_std for the guidance and the corridor rows."""
    hw = resolve_config("hardware")
    r_f, sig = hw.robot.safety_radius, hw.lidar.range_noise_std
    assert ctl.planning_radii(hw) == pytest.approx((r_f + 3 * sig, max(hw.lidar.corridor_half_width, r_f + 3 * sig)))
    assert ctl.planning_radii(replace(hw, **{"controller.guidance.mode": "vicg"})) == (r_f, hw.lidar.corridor_half_width)
    assert ctl.planning_radii(CFG)[0] == CFG.robot.safety_radius  # noise-free paper_sim lidar: no margin
    # and the step's clearances are taken with it
    sc = scene_from_config(hw, jnp.float64)

    @jax.jit  # one program (sensing, the controller state and the reference op by op: ~190 compiles)
    def prepared_and_reference(sc):
        obs, _ = sim.sense(hw, sc, sc.start_state, jnp.zeros((), jnp.float64), jax.random.PRNGKey(0))
        params = ctl.init_params(hw, jnp.float64)
        st = ctl.init_state(hw, params, obs, jnp.float64)
        pre = ctl.prepare(hw, params, st, obs, sc.s_star, sc.Z_star)
        ref = lidar.clearances(lidar.sanitize_scan(obs.lidar, hw.lidar.max_range), *ctl.planning_radii(hw), hw.lidar.max_range)
        return pre, ref

    pre, ref = prepared_and_reference(sc)
    assert float(pre.clearance.d_min) == pytest.approx(float(ref.d_min), abs=1e-9)
    assert float(pre.clearance.m_c) == pytest.approx(float(ref.m_c), abs=1e-9)


def test_guidance_gradients_are_finite_beside_and_at_the_goal():
    """A scan point beside the disc (|l| >= rho: the sqrt's argument clipped at 0) and a base on
    its goal gave NaN gradients through guide(), which stopped every stage-2 training update of the
    default controller (the RBF map never moved). Forward values are unchanged."""
    pts = jnp.asarray([[1.0, 0.8], [2.0, -0.2], [0.5, 3.0]])
    hit = jnp.asarray([True, True, True])
    dirs = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])

    def total(p):
        return jnp.sum(guidance.free_distances(pts, hit, p, dirs, 0.4, 3.0))

    g = jax.jit(jax.grad(total))(jnp.zeros(2))
    assert bool(jnp.all(jnp.isfinite(g)))
    cfg = CFG.controller.guidance

    def out(pose, g_xy):
        o = guidance.guide(cfg, pose, g_xy, pts, hit, jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(True), 0.4,
                           jnp.pi / 2, 0.8, 2.6, goal_velocity=jnp.zeros(2))
        return o.v_ref + o.theta_ref + o.goal_distance

    pose = jnp.asarray([0.2, -0.1, 0.3])
    grad_out = jax.jit(jax.grad(out, argnums=(0, 1)))
    for g_xy in (jnp.asarray([1.5, 0.5]), pose[:2]):  # away from the goal and exactly on it
        grads = grad_out(pose, g_xy)
        assert all(bool(jnp.all(jnp.isfinite(a))) for a in grads)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(-3.0, 3.0), st.sampled_from([2, 4]), st.sampled_from([0, 1, 8]))
def test_solve_spd_matches_linalg_solve(seed, log_cond, n, k):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = Q @ np.diag(10.0 ** np.linspace(0.0, log_cond, n)) @ Q.T * 10.0 ** rng.uniform(-3, 3)
    b = rng.normal(size=(n, k) if k else n)  # a vector or k right-hand sides
    x = np.asarray(numerics.solve_spd(jnp.asarray(A), jnp.asarray(b)))
    assert x.shape == b.shape
    np.testing.assert_allclose(A @ x, b, rtol=1e-10, atol=1e-10 * np.abs(A).max() * np.abs(x).max())


def test_goal_residual_jacobian_matches_forward_mode(x64):
    """The analytic reprojection Jacobian of the goal estimate equals jax.jacfwd of the residual,
    over random states, goals, pixels and visibility (points behind the camera included)."""
    cfg = resolve_config("paper_sim")
    scene = scene_from_config(cfg, jnp.float64)
    K = camera.Intrinsics.from_config(cfg.camera, jnp.float64)
    geom = kin.Geometry.from_config(cfg.robot, jnp.float64)
    cP = goal.target_in_desired_camera(K, scene.s_star, scene.Z_star)
    rng = np.random.default_rng(3)
    n = 60
    X = jnp.asarray(rng.normal(size=(n, 5)) * [2, 2, 3, 1, 0.3])
    Q = jnp.asarray(rng.normal(size=(n, 4)) * [3, 3, 3, 0.4])
    S = jnp.asarray(rng.uniform(0, 600, (n, 8)))
    WV = jnp.repeat(jnp.asarray(rng.uniform(size=(n, 4)) < 0.8, jnp.float64), 2, axis=1)

    def both(q, x, s, wv):  # one compiled program for all samples (eager dispatch was most of the time)
        res = lambda qq: (goal.predicted_pixels(qq, x, K, geom, cP, cfg.camera.min_depth) - s) * wv  # noqa: E731
        r, J = goal.residual_and_jacobian(q, x, s, wv, K, geom, cP, cfg.camera.min_depth)
        depth = kin.points_in_camera(x, geom, goal.world_target(q, geom, cP))[2]
        return r, J, res(q), jax.jacfwd(res)(q), jnp.any(depth <= cfg.camera.min_depth)

    r, J, r_ref, J_ref, is_behind = jax.jit(jax.vmap(both))(Q, X, S, WV)
    np.testing.assert_allclose(np.asarray(r), np.asarray(r_ref), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref), rtol=1e-10, atol=1e-9)
    behind = int(np.sum(np.asarray(is_behind)))
    assert behind > 0  # the clamped-depth branch was exercised


def test_gauss_newton_batched_starts_equal_separate_loops(x64):
    # goal.estimate runs the cold (12 iterations) and the warm start (3) in one loop
    sc = _f64(sweep.make_scenes(CFG, 1, 9, fixed=False, dtype=jnp.float32))
    sc = jax.tree_util.tree_map(lambda a: a[0], sc)
    x = sc.start_state
    proj = camera.project(K, kin.points_in_camera(x, GEOM, sc.target_points))
    cP = goal.target_in_desired_camera(K, sc.s_star, sc.Z_star)
    q0 = goal.initial_guess(x, proj.s, proj.visible, K, GEOM, cP, sc.s_star)
    q1 = q0 + jnp.asarray([0.4, -0.3, 0.2, 0.05])
    args = (x, proj.s, proj.visible, K, GEOM, cP, CFG.camera.min_depth)
    both = goal.gauss_newton(jnp.stack([q0, q1]), *args, jnp.array([12, 3]), max_iterations=12)
    np.testing.assert_allclose(np.asarray(both[0]), np.asarray(goal.gauss_newton(q0, *args, 12)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(both[1]), np.asarray(goal.gauss_newton(q1, *args, 3)), rtol=1e-12, atol=1e-12)


def test_segment_blocked_matches_a_per_segment_reference():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(40, 2)) * 2.0
    hit = rng.uniform(size=40) < 0.7
    a = rng.normal(size=(9, 2))
    b = np.array([3.0, 1.0])
    rho = 0.6
    got = np.asarray(guidance.segment_blocked(jnp.asarray(pts), jnp.asarray(hit), jnp.asarray(a), jnp.asarray(b), rho))
    for k in range(len(a)):
        ab = b - a[k]
        t = np.clip((pts[hit] - a[k]) @ ab / (ab @ ab), 0.0, 1.0)
        dmin = np.min(np.linalg.norm(pts[hit] - (a[k] + t[:, None] * ab), axis=1))
        assert got[k] == pytest.approx(np.clip((rho - dmin) / rho, 0.0, 1.0), abs=1e-9)


def _pinch_reference(pts, hit, a, b):
    """segment_pinch for one segment, point by point: the nearest point on each side of the
    segment's interior (by lateral distance), and the distance between those two."""
    ab = b - a
    L = np.linalg.norm(ab)
    u = ab / L
    best = {1: (np.inf, None), -1: (np.inf, None)}
    for q, h in zip(pts, hit):
        r = q - a
        t, lat = r @ u, u[0] * r[1] - u[1] * r[0]
        if not h or not (0.0 < t < L) or lat == 0.0:
            continue
        side = 1 if lat > 0 else -1
        if abs(lat) < best[side][0]:
            best[side] = (abs(lat), q)
    if best[1][1] is None or best[-1][1] is None:
        return np.inf
    return float(np.linalg.norm(best[1][1] - best[-1][1]))


def test_segment_pinch_matches_a_per_segment_reference():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(60, 2)) * 2.0
    hit = rng.uniform(size=60) < 0.7
    a = rng.normal(size=(12, 2))
    b = np.array([3.0, 1.0])
    got = np.asarray(guidance.segment_pinch(jnp.asarray(pts), jnp.asarray(hit), jnp.asarray(a), jnp.asarray(b)))
    for k in range(len(a)):
        want = _pinch_reference(pts, hit, a[k], b)
        if np.isinf(want):
            assert np.isinf(got[k])
        else:
            assert got[k] == pytest.approx(want, abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.3, 1.6), st.floats(-0.45, 0.45), st.floats(-0.6, 0.6))
def test_segment_pinch_is_the_gap_width_and_one_sided_points_make_no_gap(width, offset, angle):
    """Two point walls, a gap of ``width`` between them, crossed anywhere inside it: the pinch is
    the gap's width (to the sampling of the walls); with one wall only, there is no gap (inf)."""
    y = np.linspace(0.0, 2.0, 81)
    c, s = np.cos(angle), np.sin(angle)
    top = np.stack([np.full_like(y, 2.0), 0.5 * width + y], -1)  # wall faces at x = 2
    bot = np.stack([np.full_like(y, 2.0), -0.5 * width - y], -1)
    R = np.array([[c, -s], [s, c]])
    pts = np.concatenate([top, bot]) @ R.T
    hit = np.ones(len(pts), bool)
    frac = offset / max(width, 1e-9)  # crossing point within the gap
    cross = R @ np.array([2.0, np.clip(frac, -0.45, 0.45) * width])
    a = cross - R @ np.array([1.5, 0.0])
    b = cross + R @ np.array([1.5, 0.0])
    got = float(guidance.segment_pinch(jnp.asarray(pts), jnp.asarray(hit), jnp.asarray(a[None]), jnp.asarray(b))[0])
    assert got == pytest.approx(width, abs=0.03)
    one = float(guidance.segment_pinch(jnp.asarray(top @ R.T), jnp.ones(len(top), bool), jnp.asarray(a[None]), jnp.asarray(b))[0])
    assert np.isinf(one)


def test_guidance_goes_round_a_gap_narrower_than_the_base_not_into_it():
    """D13: two walls in front of the base, the goal beyond the 0.8 m gap between them (the base's
    safety disc needs 2 r_f = 0.9 m), open round the ends: with w_impassable the guidance goes
    round; with it off (before D13) the gap's heading, a little blocked, was the cheaper."""
    y = np.linspace(0.0, 1.2, 49)
    top = np.stack([np.full_like(y, 1.5), 0.4 + y], -1)
    bot = np.stack([np.full_like(y, 1.5), -0.4 - y], -1)
    pts = jnp.asarray(np.concatenate([top, bot]))
    hit = jnp.ones(len(pts), bool)
    pose = jnp.asarray([0.0, 0.0, 0.0])
    g = jnp.asarray([4.0, 0.0])
    gc = CFG.controller.guidance
    args = (jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(False), 0.45, np.pi / 2, 0.8, 2.6)
    on = guidance.guide(dataclasses.replace(gc, w_impassable=10.0), pose, g, pts, hit, *args)
    off = guidance.guide(dataclasses.replace(gc, w_impassable=0.0), pose, g, pts, hit, *args)
    assert abs(float(off.theta_ref)) < 0.15  # into the gap
    assert abs(float(on.theta_ref)) > 0.5  # round a wall's end
    # a gap wider than 2 (r_f + pass_margin) = 1.0 m is a way: the same walls 1.2 m apart
    wide = jnp.asarray(np.concatenate([top + [0.0, 0.2], bot - [0.0, 0.2]]))
    w = guidance.guide(dataclasses.replace(gc, w_impassable=10.0), pose, g, wide, hit, *args)
    assert abs(float(w.theta_ref)) < 0.15
