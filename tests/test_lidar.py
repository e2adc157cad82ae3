"""Lidar ray casting and the clearances of eq. 9-10, against an independent numpy reference."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax import config
from covg_jax.model import lidar, scene

CFG = config.resolve_config("paper_sim")
R_F = CFG.robot.safety_radius  # 0.45
RHO = CFG.lidar.corridor_half_width  # 0.45
MAXR = CFG.lidar.max_range  # 8.0
POSE = np.array([8.0, -2.5, math.pi / 2])  # paper start: heading north


def make_scene(circles=(), polygons=(), M=8, V=8, dtype=jnp.float64):
    """A Scene holding the given circles [cx, cy, r] and convex polygons (lists of vertices)."""
    c = np.zeros((M, 3))
    cm = np.zeros(M, bool)
    p = np.zeros((M, V, 2))
    pm = np.zeros(M, bool)
    for i, ci in enumerate(circles):
        c[i], cm[i] = ci, True
    for i, pv in enumerate(polygons):
        p[i], pm[i] = scene.pad_polygon(pv, V), True
    return _scene_from_arrays(c, cm, p, pm, dtype)


def _scene_from_arrays(c, cm, p, pm, dtype=jnp.float64):
    z = lambda *s: jnp.zeros(s, dtype)  # noqa: E731
    return scene.Scene(
        circles=jnp.asarray(c, dtype), circle_mask=jnp.asarray(cm), polygons=jnp.asarray(p, dtype),
        polygon_mask=jnp.asarray(pm), target_points=z(3, 4), target_velocity=z(3), waypoint_times=z(8),
        waypoint_offsets=z(8, 3), waypoint_mask=jnp.zeros(8, bool), start_state=z(5), desired_state=z(5),
        s_star=z(8), Z_star=z(4), valid=jnp.asarray(True),
    )  # fmt: skip


def box(center, size, yaw=0.0):
    return scene.box_vertices(center, size, yaw)


def base_to_world(pose, p):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return [pose[0] + c * p[0] - s * p[1], pose[1] + s * p[0] + c * p[1]]


scan_jit = jax.jit(lidar.scan, static_argnums=2)


def clear(sc, r_f=R_F, rho=RHO, maxr=MAXR):
    return lidar.clearances(sc, r_f, rho, maxr)


# --------------------------------------------------------------------------------------------
# Independent reference (numpy, plain loops, different algebra)
# --------------------------------------------------------------------------------------------


def _inside_even_odd(poly, p):
    """Even-odd crossing test with a horizontal ray (boundary points count as inside)."""
    n = len(poly)
    inside = False
    for k in range(n):
        (x0, y0), (x1, y1) = poly[k], poly[(k + 1) % n]
        if (x1 - x0) ** 2 + (y1 - y0) ** 2 == 0:
            continue
        # on the edge?
        cross = (x1 - x0) * (p[1] - y0) - (y1 - y0) * (p[0] - x0)
        dot = (p[0] - x0) * (x1 - x0) + (p[1] - y0) * (y1 - y0)
        if abs(cross) < 1e-12 and 0 <= dot <= (x1 - x0) ** 2 + (y1 - y0) ** 2:
            return True
        if (y0 > p[1]) != (y1 > p[1]):
            xi = x0 + (p[1] - y0) * (x1 - x0) / (y1 - y0)
            if xi > p[0]:
                inside = not inside
    return inside


def ref_ray(circles, cmask, polys, pmask, o, d):
    """Nearest hit distance along a unit ray (inf if none), brute force."""
    best = math.inf
    for (cx, cy, r), m in zip(circles, cmask):
        if not m:
            continue
        w = np.array([o[0] - cx, o[1] - cy])
        if w @ w <= r * r:
            best = 0.0
            continue
        a, b, c = d @ d, 2 * (d @ w), w @ w - r * r  # a t^2 + b t + c = 0
        disc = b * b - 4 * a * c
        if disc < 0:
            continue
        for t in ((-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)):
            if t >= 0:
                best = min(best, t)
    for poly, m in zip(polys, pmask):
        if not m:
            continue
        if _inside_even_odd(poly, o):
            best = 0.0
            continue
        n = len(poly)
        for k in range(n):
            a, b = np.asarray(poly[k]), np.asarray(poly[(k + 1) % n])
            e = b - a
            if e @ e == 0:
                continue
            A = np.array([[d[0], -e[0]], [d[1], -e[1]]])
            if abs(np.linalg.det(A)) < 1e-14:
                continue
            t, s = np.linalg.solve(A, a - o)
            if t >= 0 and -1e-12 <= s <= 1 + 1e-12:
                best = min(best, t)
    return best


def ref_scan(circles, cmask, polys, pmask, pose, lcfg):
    B = lcfg.num_beams
    if B == 1:
        angs = [0.0]
    elif lcfg.fov_deg >= 360:
        angs = [-math.pi + 2 * math.pi * i / B for i in range(B)]
    else:
        h = math.radians(lcfg.fov_deg) / 2
        angs = [-h + 2 * h * i / (B - 1) for i in range(B)]
    o = np.array(base_to_world(pose, [lcfg.offset_x, 0.0]))
    out = []
    for a in angs:
        d = np.array([math.cos(pose[2] + a), math.sin(pose[2] + a)])
        out.append(ref_ray(circles, cmask, polys, pmask, o, d))
    return np.array(angs), np.array(out)


def ref_distance(circles, cmask, polys, pmask, p):
    best = math.inf
    for (cx, cy, r), m in zip(circles, cmask):
        if m:
            best = min(best, math.hypot(p[0] - cx, p[1] - cy) - r)
    for poly, m in zip(polys, pmask):
        if not m:
            continue
        dist = math.inf
        n = len(poly)
        for k in range(n):
            a, b = np.asarray(poly[k]), np.asarray(poly[(k + 1) % n])
            e = b - a
            u = 0.0 if e @ e == 0 else min(max((p - a) @ e / (e @ e), 0.0), 1.0)
            dist = min(dist, float(np.linalg.norm(p - (a + u * e))))
        best = min(best, -dist if _inside_even_odd(poly, p) else dist)
    return best


def random_scenes(rng, n, M=5, V=7):
    """n random scenes of circles and convex polygons (padded), and one pose per scene; about one
    pose in six is put inside an obstacle."""
    C = np.zeros((n, M, 3))
    CM = rng.random((n, M)) < 0.7
    P = np.zeros((n, M, V, 2))
    PM = rng.random((n, M)) < 0.7
    poses = np.zeros((n, 3))
    for i in range(n):
        C[i, :, :2] = rng.uniform(-4, 4, (M, 2))
        C[i, :, 2] = rng.uniform(0.1, 1.0, M)
        for j in range(M):
            k = rng.integers(3, V + 1)
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            ax = rng.uniform(0.2, 1.5, 2)
            loc = np.stack([ax[0] * np.cos(ang), ax[1] * np.sin(ang)], 1)
            yaw = rng.uniform(-np.pi, np.pi)
            R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            P[i, j] = scene.pad_polygon(loc @ R.T + rng.uniform(-4, 4, 2), V)
        poses[i] = [*rng.uniform(-4, 4, 2), rng.uniform(-np.pi, np.pi)]
        if i % 6 == 0 and CM[i].any():
            poses[i, :2] = C[i, np.argmax(CM[i]), :2]
        elif i % 6 == 3 and PM[i].any():
            poses[i, :2] = P[i, np.argmax(PM[i])].mean(0)  # a convex combination of vertices: inside
    return C, CM, P, PM, poses


@pytest.mark.parametrize("fov,beams,offset", [(180.0, 37, 0.0), (270.0, 29, 0.15), (360.0, 24, -0.1), (90.0, 1, 0.05)])
def test_scan_matches_brute_force_on_random_scenes(fov, beams, offset):
    rng = np.random.default_rng(int(fov) + beams)
    n = 60
    C, CM, P, PM, poses = random_scenes(rng, n)
    lcfg = config.LidarConfig(fov_deg=fov, num_beams=beams, max_range=6.0, offset_x=offset)
    scenes = jax.vmap(lambda *a: _scene_from_arrays(*a))(jnp.asarray(C), jnp.asarray(CM), jnp.asarray(P), jnp.asarray(PM))
    scans = jax.jit(jax.vmap(lambda s, p: lidar.scan(s, p, lcfg)))(scenes, jnp.asarray(poses))
    n_inside = n_hit = 0
    for i in range(n):
        angs, t = ref_scan(C[i], CM[i], P[i], PM[i], poses[i], lcfg)
        hit = t <= 6.0
        ranges = np.where(hit, t, 6.0)
        np.testing.assert_allclose(scans.angles[i], angs, atol=1e-12)
        np.testing.assert_array_equal(np.asarray(scans.hit[i]), hit)
        np.testing.assert_allclose(scans.ranges[i], ranges, atol=1e-6)
        pts = np.stack([offset + ranges * np.cos(angs), ranges * np.sin(angs)], 1)
        np.testing.assert_allclose(scans.points[i], pts, atol=1e-6)
        n_inside += int(np.all(t == 0))
        n_hit += int(hit.sum())
    assert n_hit > 0.2 * n * beams  # the scenes are not trivially empty
    assert n_inside >= 3  # and the inside-an-obstacle rule is exercised


def test_distance_to_obstacles_matches_brute_force():
    rng = np.random.default_rng(7)
    C, CM, P, PM, _ = random_scenes(rng, 20)
    pts = rng.uniform(-5, 5, (20, 30, 2))
    scenes = jax.vmap(lambda *a: _scene_from_arrays(*a))(jnp.asarray(C), jnp.asarray(CM), jnp.asarray(P), jnp.asarray(PM))
    dist = jax.jit(jax.vmap(jax.vmap(lidar.distance_to_obstacles, (None, 0)), (0, 0)))
    got = dist(scenes, jnp.asarray(pts))
    for i in range(20):
        ref = [ref_distance(C[i], CM[i], P[i], PM[i], p) for p in pts[i]]
        np.testing.assert_allclose(got[i], ref, atol=1e-9)
    # empty scene: large finite
    e = make_scene()
    assert np.isfinite(lidar.distance_to_obstacles(e, jnp.zeros(2))) and lidar.distance_to_obstacles(e, jnp.zeros(2)) >= 1e5


def test_distance_signs_by_hand():
    sc = make_scene(circles=[[0.0, 0.0, 1.0]], polygons=[box((5.0, 0.0), (2.0, 1.0))])
    d = lambda x, y: float(lidar.distance_to_obstacles(sc, jnp.array([x, y])))  # noqa: E731
    assert d(0.0, 0.0) == pytest.approx(-1.0)
    assert d(2.5, 0.0) == pytest.approx(1.5)
    assert d(5.0, 0.0) == pytest.approx(-0.5)  # box centre, half width 0.5
    assert d(5.0, 2.0) == pytest.approx(1.5)
    assert d(7.0, 1.5) == pytest.approx(math.hypot(1.0, 1.0))  # corner region


# --------------------------------------------------------------------------------------------
# Hand-made cases on the paper geometry (181 beams over 180 deg, r_f = rho_v = 0.45, 8 m)
# --------------------------------------------------------------------------------------------


def test_box_dead_ahead():
    # the L-wall's bar of paper_sim.yaml: near face at y = 0.85, 3.35 m ahead of the start
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))])
    s = scan_jit(sc, jnp.asarray(POSE), CFG.lidar)
    assert float(s.ranges[90]) == pytest.approx(3.35, abs=1e-9)  # beam 90 = straight ahead
    c = clear(s)
    assert float(c.d_min) == pytest.approx(3.35 - R_F, abs=1e-9)
    assert float(c.m_c) == pytest.approx(3.35 - RHO, abs=1e-9)  # flat face: min at delta = 0
    assert bool(c.any_hit) and bool(c.in_corridor[90])


def test_circle_dead_ahead():
    # a post 2.5 m ahead, radius 0.35: front point at 2.15; a 0.45 disc touches it after 1.7 m
    sc = make_scene(circles=[[8.0, 0.0, 0.35]])
    c = clear(scan_jit(sc, jnp.asarray(POSE), CFG.lidar))
    assert float(c.d_min) == pytest.approx(2.15 - R_F, abs=1e-9)
    assert float(c.m_c) == pytest.approx(2.5 - (0.35 + RHO), abs=1e-9)
    # every corridor point is at least the disc-contact distance away (eq. 10 with thickening)
    assert np.all(np.asarray(c.d_ray)[np.asarray(c.in_corridor)] >= 1.7 - 1e-9)


def test_obstacle_beside_the_corridor():
    # a post at (1, 1) in the base frame, radius 0.3: seen, but |o_y| >= 0.7 > rho_v
    sc = make_scene(circles=[[*base_to_world(POSE, [1.0, 1.0]), 0.3]])
    s = scan_jit(sc, jnp.asarray(POSE), CFG.lidar)
    c = clear(s)
    assert bool(c.any_hit) and not bool(jnp.any(c.in_corridor))
    assert float(c.d_min) == pytest.approx(math.sqrt(2) - 0.3 - R_F, abs=1e-9)  # the 45 deg beam
    assert float(c.m_c) == MAXR


def test_obstacle_behind():
    sc = make_scene(circles=[[*base_to_world(POSE, [-2.0, 0.0]), 0.35]])
    s = scan_jit(sc, jnp.asarray(POSE), CFG.lidar)
    c = clear(s)
    assert not bool(jnp.any(s.hit)) and np.all(np.asarray(s.ranges) == MAXR)
    assert np.all(np.isfinite(np.asarray(s.points)))
    assert float(c.d_min) == pytest.approx(MAXR - R_F) and float(c.m_c) == MAXR
    assert np.all(np.asarray(c.d) >= 1e5)  # masked beams: large finite
    # a 360 deg lidar does see it, 2 - 0.35 m behind, outside the forward corridor
    full = config.LidarConfig(fov_deg=360.0, num_beams=360)
    s = scan_jit(sc, jnp.asarray(POSE), full)
    assert float(s.ranges[0]) == pytest.approx(1.65, abs=1e-9)  # beam 0 = -180 deg
    assert float(clear(s).m_c) == MAXR


def test_lidar_offset_and_inside_obstacle():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))])
    off = config.LidarConfig(offset_x=0.2)
    s = scan_jit(sc, jnp.asarray(POSE), off)
    assert float(s.ranges[90]) == pytest.approx(3.15, abs=1e-9)  # measured from the lidar
    assert float(s.points[90, 0]) == pytest.approx(3.35, abs=1e-9)  # point in the base frame
    assert float(clear(s).d_min) == pytest.approx(2.9, abs=1e-9)  # eq. 9 uses c_rob
    inside = make_scene(circles=[[8.0, -2.5, 1.0]])
    s = scan_jit(inside, jnp.asarray(POSE), CFG.lidar)
    c = clear(s)
    assert np.all(np.asarray(s.ranges) == 0) and bool(jnp.all(s.hit))
    assert float(c.d_min) == pytest.approx(-R_F) and float(c.m_c) == 0.0


def test_single_beam_points_ahead():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))])
    s = scan_jit(sc, jnp.asarray(POSE), config.LidarConfig(num_beams=1))
    assert s.ranges.shape == (1,) and float(s.angles[0]) == 0.0
    assert float(s.ranges[0]) == pytest.approx(3.35, abs=1e-9)


# --------------------------------------------------------------------------------------------
# Noise, NaN safety, batching, dtypes
# --------------------------------------------------------------------------------------------


def test_noise_is_deterministic_and_only_on_hits():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))])
    pose = jnp.asarray(POSE)
    exact = scan_jit(sc, pose, CFG.lidar)
    noisy_cfg = config.LidarConfig(range_noise_std=0.05)
    k1, k2 = jax.random.key(1), jax.random.key(2)
    a, b, c = scan_jit(sc, pose, noisy_cfg, k1), scan_jit(sc, pose, noisy_cfg, k1), scan_jit(sc, pose, noisy_cfg, k2)
    np.testing.assert_array_equal(a.ranges, b.ranges)
    assert not np.array_equal(a.ranges, c.ranges)
    hit = np.asarray(exact.hit)
    np.testing.assert_array_equal(a.hit, hit)
    np.testing.assert_array_equal(np.asarray(a.ranges)[~hit], MAXR)
    assert np.all(np.asarray(a.ranges)[hit] != np.asarray(exact.ranges)[hit])
    assert np.all((np.asarray(a.ranges) >= 0) & (np.asarray(a.ranges) <= MAXR))
    # zero std (with a key) and no key give exact ranges
    np.testing.assert_array_equal(scan_jit(sc, pose, CFG.lidar, k1).ranges, exact.ranges)
    np.testing.assert_array_equal(scan_jit(sc, pose, noisy_cfg).ranges, exact.ranges)
    # the noise has the configured std
    keys = jax.random.split(jax.random.key(3), 2000)
    r90 = jax.jit(jax.vmap(lambda k: lidar.scan(sc, pose, noisy_cfg, k).ranges[90]))(keys)
    assert abs(float(jnp.mean(r90)) - 3.35) < 0.005
    assert abs(float(jnp.std(r90)) - 0.05) < 0.005


def test_nan_beams_are_masked():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))], circles=[[8.0, 0.0, 0.35]])
    s = scan_jit(sc, jnp.asarray(POSE), CFG.lidar)
    ref = clear(s.replace(hit=s.hit.at[90].set(False).at[100].set(False)))
    bad = s.replace(
        ranges=s.ranges.at[90].set(jnp.nan).at[100].set(jnp.inf),
        points=s.points.at[90].set(jnp.nan).at[100, 1].set(-jnp.inf),
    )
    clean = lidar.sanitize_scan(bad, MAXR)
    assert not bool(clean.hit[90]) and not bool(clean.hit[100])
    for leaf in jax.tree_util.tree_leaves(clean):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    c = clear(bad)
    for leaf in jax.tree_util.tree_leaves(c):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    for name in ("d", "d_min", "m_c", "d_ray", "in_corridor", "any_hit"):
        np.testing.assert_array_equal(getattr(c, name), getattr(ref, name))
    # a whole NaN scan reads as empty
    allnan = s.replace(ranges=jnp.full_like(s.ranges, jnp.nan), points=jnp.full_like(s.points, jnp.nan))
    c = clear(allnan)
    assert not bool(c.any_hit) and float(c.d_min) == pytest.approx(MAXR - R_F) and float(c.m_c) == MAXR


def test_vmap_over_poses_and_jit():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3)), box((6.0, 2.55), (0.25, 0.9))], circles=[[6.3, -0.4, 0.35]])
    rng = np.random.default_rng(0)
    poses = jnp.asarray(np.c_[rng.uniform(5, 10, 16), rng.uniform(-3, 3, 16), rng.uniform(-3, 3, 16)])
    keys = jax.random.split(jax.random.key(0), 16)
    ncfg = config.LidarConfig(range_noise_std=0.02)
    batched = jax.jit(jax.vmap(lambda p, k: lidar.scan(sc, p, ncfg, k)))(poses, keys)
    clear_jit = jax.jit(clear)
    bc = jax.jit(jax.vmap(clear))(batched)
    for i in range(16):
        one = scan_jit(sc, poses[i], ncfg, keys[i])
        np.testing.assert_allclose(batched.ranges[i], one.ranges, atol=1e-12)
        np.testing.assert_array_equal(batched.hit[i], one.hit)
        assert float(bc.d_min[i]) == pytest.approx(float(clear_jit(one).d_min), abs=1e-12)
        assert float(bc.m_c[i]) == pytest.approx(float(clear_jit(one).m_c), abs=1e-12)


def test_float32_scan():
    sc64 = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))], circles=[[8.0, 0.0, 0.35]])
    sc32 = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))], circles=[[8.0, 0.0, 0.35]], dtype=jnp.float32)
    s64 = scan_jit(sc64, jnp.asarray(POSE), CFG.lidar)
    s32 = scan_jit(sc32, jnp.asarray(POSE, jnp.float32), CFG.lidar)
    assert s32.ranges.dtype == jnp.float32
    np.testing.assert_allclose(s32.ranges, s64.ranges, atol=1e-4)
    assert float(clear(s32).m_c) == pytest.approx(1.7, abs=1e-4)


def test_gradient_of_clearance_is_finite():
    sc = make_scene(polygons=[box((7.9, 1.0), (2.2, 0.3))], circles=[[8.0, 0.0, 0.35]])
    f = lambda p: clear(lidar.scan(sc, p, CFG.lidar)).m_c  # noqa: E731
    g = jax.jit(jax.grad(f))(jnp.asarray(POSE))
    assert np.all(np.isfinite(np.asarray(g)))
    # m_c = 2.5 - 0.8 - (y - y0): moving north by dy shortens it by dy
    assert float(g[1]) == pytest.approx(-1.0, abs=1e-6)
