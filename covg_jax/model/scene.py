"""The Scene pytree: obstacles (padded, masked), the four target points and their motion, the
robot's start state and the desired features s*.

Obstacles are convex pieces; a non-convex obstacle (an L-shaped wall, a U-shaped pocket) is a union
of pieces. Circles live in ``circles`` (M, 3) = [cx, cy, r]; convex polygons in ``polygons``
(M, V, 2), each padded to V vertices by repeating its last vertex (degenerate edges have zero
length and are ignored by the ray caster). ``circle_mask`` / ``polygon_mask`` say which slots are
real. All sizes are static (``scene.max_obstacles``, ``scene.max_vertices``).

Target motion (``target_offset``): offset(t) = velocity * t + piecewise-linear interpolation of the
waypoints (held constant after the last one, zero before the first), applied to all four points.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

from covg_jax.model import camera, kinematics as kin
from covg_jax.config import Config, ObstacleConfig

MAX_WAYPOINTS = 8  # static padding of target waypoints


@struct.dataclass
class Scene:
    circles: Array  # (M, 3) [cx, cy, r]
    circle_mask: Array  # (M,) bool
    polygons: Array  # (M, V, 2)
    polygon_mask: Array  # (M,) bool
    target_points: Array  # (3, 4) world frame at t = 0 (eq. 48)
    target_velocity: Array  # (3,)
    waypoint_times: Array  # (W,)
    waypoint_offsets: Array  # (W, 3)
    waypoint_mask: Array  # (W,) bool
    start_state: Array  # (5,) [x, y, theta, psi, phi]
    desired_state: Array  # (5,) state that sees s*
    s_star: Array  # (8,) desired features (eq. 4)
    Z_star: Array  # (4,) depths at the desired state (for the L* interaction variant)
    valid: Array  # () bool, False for a rejected random draw


def box_vertices(center, size, yaw) -> np.ndarray:
    """Corners (4, 2), counter-clockwise, of a box of ``size`` (length along yaw, width)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[0] / 2, size[1] / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + np.asarray(center)


def pad_polygon(vertices, max_vertices: int) -> np.ndarray:
    v = np.asarray(vertices, dtype=float)
    pad = np.repeat(v[-1:], max_vertices - len(v), axis=0)
    return np.concatenate([v, pad], axis=0)


def obstacle_arrays(obstacles: tuple[ObstacleConfig, ...], max_obstacles: int, max_vertices: int):
    """Pack obstacle configs into the padded arrays of :class:`Scene` (numpy)."""
    circles = np.zeros((max_obstacles, 3))
    cmask = np.zeros(max_obstacles, bool)
    polys = np.zeros((max_obstacles, max_vertices, 2))
    pmask = np.zeros(max_obstacles, bool)
    nc = npoly = 0
    for o in obstacles:
        if o.kind == "circle":
            circles[nc] = [o.center[0], o.center[1], o.radius]
            cmask[nc] = True
            nc += 1
        else:
            verts = box_vertices(o.center, o.size, o.yaw) if o.kind == "box" else np.asarray(o.vertices, float)
            polys[npoly] = pad_polygon(verts, max_vertices)
            pmask[npoly] = True
            npoly += 1
    return circles, cmask, polys, pmask


def _waypoint_segment(scene: Scene, t: Array):
    """``(n, tpad, last, t0, t1, o0, o1)``: the number of valid waypoints, their times (padding
    pushed past any t), the last valid index, and the segment [t0, t1] with offsets o0, o1 that
    holds t (the last one for t beyond it)."""
    times, offs, mask = scene.waypoint_times, scene.waypoint_offsets, scene.waypoint_mask
    n = jnp.sum(mask)
    big = jnp.asarray(jnp.finfo(times.dtype).max / 4, times.dtype)
    tpad = jnp.where(mask, times, big)
    last = jnp.maximum(n - 1, 0)
    idx = jnp.clip(jnp.searchsorted(tpad, t, side="right") - 1, 0, jnp.maximum(last - 1, 0))
    t0, t1 = tpad[idx], tpad[jnp.minimum(idx + 1, tpad.shape[0] - 1)]
    o0, o1 = offs[idx], offs[jnp.minimum(idx + 1, offs.shape[0] - 1)]
    return n, tpad, last, t0, t1, o0, o1


def target_offset(scene: Scene, t: Array) -> Array:
    """Displacement (3,) of the target at time t (see module docstring)."""
    offs = scene.waypoint_offsets
    n, tpad, _, t0, t1, o0, o1 = _waypoint_segment(scene, t)
    frac = jnp.clip((t - t0) / jnp.maximum(t1 - t0, 1e-9), 0.0, 1.0)
    seg = o0 + frac * (o1 - o0)
    wp = jnp.where(n >= 2, jnp.where(t <= tpad[0], offs[0], seg), jnp.where(n == 1, offs[0], 0.0))
    return scene.target_velocity * t + wp


def target_velocity(scene: Scene, t: Array) -> Array:
    """Velocity (3,) of the target at time t (the derivative of :func:`target_offset`)."""
    n, tpad, last, t0, t1, o0, o1 = _waypoint_segment(scene, t)
    inside = (n >= 2) & (t >= tpad[0]) & (t < tpad[last])
    slope = (o1 - o0) / jnp.maximum(t1 - t0, 1e-9)
    return scene.target_velocity + jnp.where(inside, slope, 0.0)


def target_points_at(scene: Scene, t: Array) -> Array:
    """The four target points (3, 4) in the world at time t."""
    return scene.target_points + target_offset(scene, t)[:, None]


def desired_features(cfg: Config, desired_state: Array, target_points: Array) -> tuple[Array, Array]:
    """s* and Z* as seen from ``desired_state`` (eq. 4)."""
    K = camera.Intrinsics.from_config(cfg.camera, desired_state.dtype)
    geom = kin.Geometry.from_config(cfg.robot, desired_state.dtype)
    cP = kin.points_in_camera(desired_state, geom, target_points)
    proj = camera.project(K, cP, cfg.camera.min_depth)
    return proj.s, proj.Z


def point_gimbal(cfg: Config, state: Array, target_points: Array) -> Array:
    """Replace the pan-tilt angles of ``state`` by those pointing at the target centroid."""
    geom = kin.Geometry.from_config(cfg.robot, state.dtype)
    ang = kin.pointing_angles(state[:3], jnp.mean(target_points, axis=1), geom)
    lo = jnp.asarray([cfg.robot.pan_min, cfg.robot.tilt_min], state.dtype)
    hi = jnp.asarray([cfg.robot.pan_max, cfg.robot.tilt_max], state.dtype)
    return jnp.concatenate([state[:3], jnp.clip(ang, lo, hi)])


def scene_from_config(cfg: Config, dtype=jnp.float32) -> Scene:
    """The fixed scene described by ``cfg.scene`` (for ``paper_sim.yaml``: paper A section IV.A)."""
    sc = cfg.scene
    circles, cmask, polys, pmask = obstacle_arrays(sc.obstacles, sc.max_obstacles, sc.max_vertices)
    W = MAX_WAYPOINTS
    if len(sc.motion.waypoint_times) > W:
        from covg_jax.config import ConfigError

        raise ConfigError("scene.motion.waypoint_times", len(sc.motion.waypoint_times), f"at most {W} waypoints")
    wt = np.zeros(W)
    wo = np.zeros((W, 3))
    wm = np.zeros(W, bool)
    n = len(sc.motion.waypoint_times)
    wt[:n] = sc.motion.waypoint_times
    if n:
        wo[:n] = np.asarray(sc.motion.waypoint_offsets)
    wm[:n] = True
    P = jnp.asarray(sc.target_points, dtype)
    start = jnp.asarray(sc.start_state, dtype)
    desired = jnp.asarray(sc.desired_state, dtype)
    if sc.point_gimbal_at_target:
        start = point_gimbal(cfg, start, P)
        desired = point_gimbal(cfg, desired, P)
    s_star, Z_star = desired_features(cfg, desired, P)
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return Scene(
        circles=a(circles),
        circle_mask=jnp.asarray(cmask),
        polygons=a(polys),
        polygon_mask=jnp.asarray(pmask),
        target_points=P,
        target_velocity=a(sc.motion.velocity),
        waypoint_times=a(wt),
        waypoint_offsets=a(wo),
        waypoint_mask=jnp.asarray(wm),
        start_state=start,
        desired_state=desired,
        s_star=s_star,
        Z_star=Z_star,
        valid=jnp.asarray(True),
    )
