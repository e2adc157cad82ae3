"""Randomized scenes: one vmapped call, deterministic, valid, collision-free, s* preserved."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.model import camera, kinematics as kin, lidar, scene
from covg_jax import config
from covg_jax.sim.scene_sampler import sample_scenes

CFG = config.resolve_config("paper_sim")
RC = CFG.scene.random
N = 4096


@pytest.fixture(scope="module")
def scenes():
    return sample_scenes(jax.random.key(0), CFG, N, jnp.float64)


@pytest.fixture(scope="module")
def fixed():
    return scene.scene_from_config(CFG, jnp.float64)


def test_shapes_and_all_valid(scenes):
    M, V = CFG.scene.max_obstacles, CFG.scene.max_vertices
    assert scenes.circles.shape == (N, M, 3) and scenes.polygons.shape == (N, M, V, 2)
    assert scenes.start_state.shape == (N, 5) and scenes.s_star.shape == (N, 8)
    assert bool(jnp.all(scenes.valid))
    for leaf in jax.tree_util.tree_leaves(scenes):
        assert np.all(np.isfinite(np.asarray(leaf, float)))


def test_deterministic_for_a_key(scenes):
    again = sample_scenes(jax.random.key(0), CFG, N, jnp.float64)
    for a, b in zip(jax.tree_util.tree_leaves(scenes), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(a, b)
    other = sample_scenes(jax.random.key(1), CFG, N, jnp.float64)
    for name in ("start_state", "desired_state", "target_points", "circles", "polygons"):
        assert not np.array_equal(getattr(scenes, name), getattr(other, name))


def test_start_and_goal_collision_free(scenes):
    dist = jax.jit(jax.vmap(lidar.distance_to_obstacles))
    d_start = dist(scenes, scenes.start_state[:, :2])
    d_goal = dist(scenes, scenes.desired_state[:, :2])
    assert float(jnp.min(d_start)) > CFG.robot.safety_radius
    assert float(jnp.min(d_start)) >= CFG.robot.safety_radius + RC.start_clearance - 1e-9
    assert float(jnp.min(d_goal)) >= CFG.robot.safety_radius + RC.start_clearance - 1e-9


def test_target_in_view_at_start(scenes):
    K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
    geom = kin.Geometry.from_config(CFG.robot, jnp.float64)
    proj = jax.vmap(lambda x, P: camera.project(K, kin.points_in_camera(x, geom, P), CFG.camera.min_depth))(
        scenes.start_state, scenes.target_points
    )
    assert bool(jnp.all(proj.in_front)) and bool(jnp.all(proj.in_image))


def test_s_star_unchanged_and_target_moved_rigidly(scenes, fixed):
    np.testing.assert_allclose(scenes.s_star, np.broadcast_to(fixed.s_star, (N, 8)), atol=1e-8)
    np.testing.assert_allclose(scenes.Z_star, np.broadcast_to(fixed.Z_star, (N, 4)), atol=1e-10)
    P = np.asarray(scenes.target_points)
    P0 = np.asarray(fixed.target_points)
    pair = lambda Q: np.linalg.norm(Q[..., :, :, None] - Q[..., :, None, :], axis=-3)  # noqa: E731
    np.testing.assert_allclose(pair(P), np.broadcast_to(pair(P0), (N, 4, 4)), atol=1e-10)
    np.testing.assert_array_equal(P[:, 2], np.broadcast_to(P0[2], (N, 4)))  # heights unchanged
    shift = P[:, :2].mean(-1) - P0[:2].mean(-1)
    assert np.all(np.abs(shift) <= RC.target_xy_jitter + 1e-12)
    assert np.std(shift[:, 0]) > 0.3 * RC.target_xy_jitter  # actually jittered
    yaw = np.asarray(scenes.desired_state[:, 2] - fixed.desired_state[2])
    assert np.all(np.abs(yaw) <= RC.target_yaw_jitter + 1e-12) and np.std(yaw) > 0.1 * RC.target_yaw_jitter


def test_start_is_jittered_and_gimbal_points_at_target(scenes):
    th = np.asarray(scenes.start_state[:, 2] - scenes.desired_state[:, 2])
    nominal = CFG.scene.start_state[2] - CFG.scene.desired_state[2]
    assert np.all(np.abs(th - nominal) <= RC.start_heading_jitter + 1e-9)
    assert np.std(th) > 0.2 * RC.start_heading_jitter
    # the target centroid projects near the image centre (pointing + pointing_jitter noise)
    K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
    geom = kin.Geometry.from_config(CFG.robot, jnp.float64)
    cen = jax.vmap(lambda x, P: kin.points_in_camera(x, geom, P.mean(1, keepdims=True))[:, 0])(scenes.start_state, scenes.target_points)
    bearing = np.hypot(cen[:, 0], cen[:, 1]) / np.asarray(cen[:, 2])
    assert np.median(bearing) < 2 * RC.pointing_jitter and np.max(bearing) < 10 * RC.pointing_jitter


def test_obstacles(scenes, fixed):
    cm, pm = np.asarray(scenes.circle_mask), np.asarray(scenes.polygon_mask)
    count = cm.sum(1) + pm.sum(1)
    assert count.min() >= RC.num_obstacles_min and count.max() <= RC.num_obstacles_max
    assert set(np.unique(count)) == set(range(RC.num_obstacles_min, RC.num_obstacles_max + 1))
    boxes = pm.sum() / count.sum()
    assert abs(boxes - RC.box_fraction) < 0.03
    # masks are prefixes
    for m in (cm, pm):
        assert np.all(np.diff(m.astype(int), axis=1) <= 0)
    # sizes in range
    r = np.asarray(scenes.circles[..., 2])[cm]
    assert r.min() >= RC.radius_min and r.max() <= RC.radius_max
    polys = np.asarray(scenes.polygons)
    np.testing.assert_array_equal(polys[:, :, 4:], np.broadcast_to(polys[:, :, 3:4], polys[:, :, 4:].shape))
    sides = np.linalg.norm(polys[:, :, [1, 2]] - polys[:, :, [0, 1]], axis=-1)[pm]
    assert sides.min() >= RC.box_side_min - 1e-9 and sides.max() <= RC.box_side_max + 1e-9
    # centres between the start and goal: project on the (un-jittered) start -> goal segment
    seg0 = np.asarray(fixed.desired_state[:2]) - np.asarray(CFG.scene.start_state[:2])
    length = np.linalg.norm(seg0)
    # start0 = goal - R(dyaw) seg0 (the rigid move keeps the segment's length, turns it by dyaw)
    dyaw = np.asarray(scenes.desired_state[:, 2] - fixed.desired_state[2])
    c, s = np.cos(dyaw), np.sin(dyaw)
    seg = np.stack([c * seg0[0] - s * seg0[1], s * seg0[0] + c * seg0[1]], -1)
    start0 = np.asarray(scenes.desired_state[:, :2]) - seg
    u = seg / length
    nrm = np.stack([-u[:, 1], u[:, 0]], -1)
    for centres, mask in ((np.asarray(scenes.circles[..., :2]), cm), (polys[:, :, :4].mean(2), pm)):
        rel = centres - start0[:, None]
        along = np.einsum("nmk,nk->nm", rel, u)[mask] / length
        lat = np.einsum("nmk,nk->nm", rel, nrm)[mask]
        assert along.min() >= RC.along_min - 1e-9 and along.max() <= RC.along_max + 1e-9
        assert np.abs(lat).max() <= RC.lateral_spread + 1e-9


def test_invalid_when_no_candidate_can_see_the_target():
    # pan locked looking backwards: the target is never in view
    bad = config.replace(CFG, **{"robot.pan_min": 2.5, "robot.pan_max": 2.6, "scene.random.candidates": 2})
    out = sample_scenes(jax.random.key(0), bad, 8, jnp.float64)
    assert not bool(jnp.any(out.valid))


def test_float32(fixed):
    out = sample_scenes(jax.random.key(0), CFG, 64, jnp.float32)
    assert out.circles.dtype == jnp.float32 and out.start_state.dtype == jnp.float32
    assert bool(jnp.all(out.valid))
    np.testing.assert_allclose(out.s_star, np.broadcast_to(fixed.s_star, (64, 8)), atol=2e-2)
