"""The privileged planner (planning.py) and the oracle reference controller (baselines/oracle.py)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import controller as ctl
from covg_jax.model import lidar
from covg_jax.control import planning
from covg_jax.sim import episode as sim
from covg_jax.control.baselines import oracle
from covg_jax.config import replace, resolve_config
from covg_jax.model.scene import box_vertices, pad_polygon, point_gimbal, scene_from_config

CFG = resolve_config("paper_sim")
DT = jnp.float32
BASE = scene_from_config(CFG, DT)
M, V = BASE.circles.shape[0], BASE.polygons.shape[1]
START, GOAL = np.asarray(BASE.start_state[:2], float), np.asarray(BASE.desired_state[:2], float)
R_ROB, R_F, R_PLAN = planning.radii(CFG)


def _scene(circles=(), boxes=(), start_xy=None):
    """The paper scene's target, goal and start with the given obstacles (circles (cx, cy, r), boxes
    (cx, cy, length, width, yaw)) instead of its own."""
    c = np.zeros((M, 3))
    cm = np.zeros(M, bool)
    for i, ci in enumerate(circles):
        c[i], cm[i] = ci, True
    p = np.zeros((M, V, 2))
    pm = np.zeros(M, bool)
    for i, (x, y, ln, w, yaw) in enumerate(boxes):
        p[i], pm[i] = pad_polygon(box_vertices((x, y), (ln, w), yaw), V), True
    sc = BASE.replace(circles=jnp.asarray(c, DT), circle_mask=jnp.asarray(cm), polygons=jnp.asarray(p, DT),
                      polygon_mask=jnp.asarray(pm))
    if start_xy is not None:
        st = BASE.start_state.at[:2].set(jnp.asarray(start_xy, DT))
        sc = sc.replace(start_state=point_gimbal(CFG, st, BASE.target_points))
    return sc


def tangent_arc_length(a, b, c, rho):
    """Shortest path from a to b round the disc (c, rho) (both tangents and the arc between)."""
    a, b, c = (np.asarray(v, float) for v in (a, b, c))
    da, db = np.linalg.norm(a - c), np.linalg.norm(b - c)
    ang = math.acos(np.dot(a - c, b - c) / (da * db))
    return math.sqrt(da**2 - rho**2) + math.sqrt(db**2 - rho**2) + rho * (ang - math.acos(rho / da) - math.acos(rho / db))


CIRCLE = (0.5 * (START[0] + GOAL[0]) + 0.05, 0.5 * (START[1] + GOAL[1]) + 0.1, 0.5)
# a wall across the whole grid, perpendicular to the start -> goal line, with a gap of `gap` m at its middle
_MID = 0.5 * (START + GOAL)
_DIR = (GOAL - START) / np.linalg.norm(GOAL - START)
_NRM = np.array([-_DIR[1], _DIR[0]])
_YAW = math.atan2(_NRM[1], _NRM[0])


def _wall(gap):
    half = 10.0
    off = 0.5 * gap + half
    return tuple((*(_MID + s * off * _NRM), 2 * half, 0.3, _YAW) for s in (-1, 1))


SCENES = {
    "empty": _scene(),
    "circle": _scene(circles=[CIRCLE]),
    "walled_goal": _scene(boxes=[(GOAL[0], GOAL[1] + 1.2, 2.7, 0.3, 0.0), (GOAL[0], GOAL[1] - 1.2, 2.7, 0.3, 0.0),
                                 (GOAL[0] - 1.2, GOAL[1], 0.3, 2.7, 0.0), (GOAL[0] + 1.2, GOAL[1], 0.3, 2.7, 0.0)]),
    "narrow_gap": _scene(boxes=_wall(0.75)),  # footprint fits (0.6 m), r_f disc does not (0.9 m)
    "wide_gap": _scene(boxes=_wall(1.3)),
    # start at clearance 0.38 m: inside the band [r_rob, r_f)
    "band_start": _scene(circles=[(START[0] - 0.8, START[1] + 0.3, math.hypot(0.8, 0.3) - 0.38)]),
}


@pytest.fixture(scope="module")
def refs():
    names = list(SCENES)
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[SCENES[n] for n in names])
    out = jax.jit(jax.vmap(lambda s: planning.reference(CFG, s)))(batch)
    return {n: jax.tree_util.tree_map(lambda a, i=i: a[i], out) for i, n in enumerate(names)}


def test_grid_clearance_is_the_exact_distance():
    sc = SCENES["circle"].replace(polygons=BASE.polygons, polygon_mask=BASE.polygon_mask)
    pts = jax.random.uniform(jax.random.PRNGKey(0), (200, 2), DT, 5.0, 14.0)
    want = jax.jit(jax.vmap(lambda p: lidar.distance_to_obstacles(sc, p)))(pts)
    np.testing.assert_allclose(jax.jit(planning.grid_clearance)(sc, pts), want, atol=1e-5)


def test_field_zero_at_goal_increasing_away_and_large_inside_obstacles(refs):
    f = refs["circle"].field
    assert bool(f.converged)
    assert float(planning.cost_to_go(f, f.goal)) < 1e-6
    # along a free ray away from the goal (north-west) the cost-to-go grows like the distance
    dirn = np.array([-1.0, 1.0]) / math.sqrt(2)
    r = np.linspace(0.0, 1.4, 15)
    ray = jnp.asarray(GOAL + r[:, None] * dirn, DT)
    centre = jnp.asarray(CIRCLE[:2], DT)

    @jax.jit
    def probe(f):
        ctg = jax.vmap(lambda p: planning.cost_to_go(f, p))
        pts = planning.descend(f, jnp.asarray(START, DT), 300, 0.05)
        extra = ctg(jnp.stack([f.goal, centre, f.origin - 1.0]))
        return ctg(ray), pts, ctg(pts), extra

    vals, pts, along, (at_goal, at_centre, outside) = jax.tree_util.tree_map(np.asarray, probe(f))
    assert at_goal < 1e-6  # the goal is a node (grid_frame), U = 0 there
    assert np.all(np.diff(vals) > 0)
    np.testing.assert_allclose(vals, r, atol=0.02)
    # the descent from the start decreases it at every step that moves
    moving = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0
    assert np.all(np.diff(along)[moving] < 1e-6)
    # inside the obstacle (footprint collision) it is unreachable: +inf at nodes, >= cap when interpolated
    assert at_centre >= float(f.cap)
    U = np.asarray(f.values)
    assert np.all(np.isinf(U[np.asarray(f.clearance) < R_ROB]))
    assert np.all(np.isfinite(U[np.asarray(f.clearance) >= R_ROB]))
    assert np.isinf(outside)  # outside the grid


def test_straight_line_length_without_obstacles(refs):
    r = refs["empty"]
    euclid = float(np.linalg.norm(START - GOAL))
    assert bool(r.solvable) and bool(r.reached)
    assert abs(float(r.length_m) / euclid - 1) < 0.02
    assert abs(float(r.length_m) / euclid - 1) < 1e-4  # in fact exact
    assert abs(float(r.field_length_m) / euclid - 1) < 0.02  # the first-order field itself: ~1 %


def test_detour_round_one_circle_matches_the_tangent_arc_length(refs):
    r = refs["circle"]
    want = tangent_arc_length(START, GOAL, CIRCLE[:2], CIRCLE[2] + R_F)
    assert bool(r.solvable)
    assert abs(float(r.length_m) / want - 1) < 0.005
    assert float(r.pulled_length_m) >= float(r.length_m) - 1e-6  # the band only tightens the pulled path
    assert abs(float(r.pulled_length_m) / want - 1) < 0.04
    assert float(r.min_clearance_m) >= R_F


def test_unsolvable_scenes_are_reported(refs):
    for name in ("walled_goal", "narrow_gap"):
        r = refs[name]
        assert not bool(r.solvable), name
        assert np.isinf(float(r.length_m)), name
    assert not bool(refs["walled_goal"].reached)  # the start is cut off from the goal
    assert bool(refs["narrow_gap"].reached)  # the footprint fits, the r_f disc does not
    assert float(refs["narrow_gap"].min_clearance_m) < R_F
    r = refs["wide_gap"]
    assert bool(r.solvable) and float(r.length_m) < 1.05 * float(np.linalg.norm(START - GOAL))


def test_a_start_inside_the_band_escapes_and_is_solvable(refs):
    r = refs["band_start"]
    d0 = math.hypot(0.8, 0.3) - SCENES["band_start"].circles[0, 2]  # clearance of the start (by construction)
    assert R_ROB < d0 < R_F
    assert bool(r.solvable) and bool(r.reached)
    assert float(np.linalg.norm(START - GOAL)) <= float(r.length_m) < 1.2 * float(np.linalg.norm(START - GOAL))


def test_init_needs_the_scene():
    with pytest.raises(ValueError, match="privileged"):
        oracle.init(CFG, None, None, DT)


def test_oracle_reaches_the_goal_without_collision_inside_the_limits():
    cfg = replace(CFG, **{"controller.name": "oracle"})
    sc = _scene(circles=[(9.4, 4.55, 0.3)], start_xy=(10.8, 3.9))
    traj, m = sim.rollout(cfg, ctl.init_params(cfg, DT), sc, jax.random.PRNGKey(0), 300)
    assert bool(m.success) and not bool(m.collision) and not bool(m.lost)
    assert float(m.min_clearance_m) > 0.0
    act = np.asarray(traj.active)
    u = np.asarray(traj.u)[act]
    assert np.all(np.isfinite(u))
    lo = np.array([cfg.robot.v_min, -cfg.robot.omega_max, -cfg.robot.pan_rate_max, -cfg.robot.tilt_rate_max])
    hi = np.array([cfg.robot.v_max, cfg.robot.omega_max, cfg.robot.pan_rate_max, cfg.robot.tilt_rate_max])
    assert np.all(u >= lo - 1e-6) and np.all(u <= hi + 1e-6)
    du = np.abs(np.diff(np.concatenate([np.zeros((1, 4)), u]), axis=0))
    assert np.all(du <= np.asarray(cfg.robot.accel_max) * cfg.sim.dt + 1e-5)
    # it drove round the post: the path is longer than the straight line, shorter than 1.3x it
    L = float(m.path_length_m)
    euclid = float(np.linalg.norm(np.asarray(sc.start_state[:2]) - GOAL))
    assert euclid < L < 1.3 * euclid
