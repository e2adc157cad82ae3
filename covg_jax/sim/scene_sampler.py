"""Randomized scenes for sweeps: ``sample_scene(key, cfg)`` builds one :class:`~covg_jax.scene.Scene`
from ``cfg.scene`` and ``cfg.scene.random`` with array ops only (no Python loop over obstacles or
candidates), so ``sample_scenes(key, cfg, 4096)`` is one vmapped call, deterministic for a key.

Design (every random number below is a slice of ONE ``jax.random.uniform(key, ...)`` draw per
scene; normals come from it through the inverse normal CDF. Each separate RNG call site costs
seconds of XLA compile time on CPU, one call keeps ``sample_scenes`` compiling in a few seconds):

1. **Target** (eq. 48 points, and the configured motion). One rigid planar motion T is drawn: a yaw
   ``dpsi ~ U(+-target_yaw_jitter)`` about the vertical axis through the target centroid, then a
   translation ``dxy ~ U(+-target_xy_jitter)^2``. T moves the target points (z unchanged) and
   rotates the xy part of the target's velocity and waypoint offsets.
2. **Desired state**. The fixed scene's desired state (``scene_from_config``: gimbal pointed at the
   centroid when ``point_gimbal_at_target``) is moved by T (base xy by T, heading + dpsi, pan and
   tilt kept). The camera keeps its pose relative to the target, so s* and Z* (recomputed with
   ``scene.desired_features``) equal those of the fixed scene to round-off. The goal is the desired
   state's base xy.
3. **Obstacles**. A count n ~ U{num_obstacles_min..num_obstacles_max}; obstacle i < n is a box
   (probability ``box_fraction``; sides ~ U[box_side_min, box_side_max], yaw ~ U[-pi, pi)) or a
   circle (radius ~ U[radius_min, radius_max]), centred at ``start0 + f (goal - start0) + l n_perp``
   with f ~ U[along_min, along_max], l ~ U(+-lateral_spread), where start0 is the configured start
   moved by T (before jitter) and n_perp the unit normal of start0 -> goal. A drawn obstacle that
   comes within ``safety_radius + start_clearance`` of start0 or of the goal (exact distance, as in
   ``lidar.distance_to_obstacles``) is dropped and redrawn, up to ``OBSTACLE_TRIES`` draws per slot;
   if every draw is too close, the slot stays empty (so the count can fall below the minimum only
   when the configured clearances leave almost no room). Circle i goes to circle slot i and box i to
   polygon slot i (4 corners, padded by repeating the last one); real slots are then moved to the
   front of each array, so masks are prefixes. Everything is padded to ``max_obstacles``.
4. **Start**. ``candidates`` start states are drawn: start0 with its xy jittered by
   U(+-start_xy_jitter)^2 and its heading (configured heading + dpsi) by U(+-start_heading_jitter);
   the gimbal points at the moved target centroid (``scene.point_gimbal``, when
   ``point_gimbal_at_target``; otherwise the configured pan/tilt) plus N(0, pointing_jitter^2) noise
   on pan and tilt, clipped to the gimbal limits. A candidate is *usable* when all four target
   points are in front of the camera and inside the FOV box [border, size - border] of eq. 40, and
   its base keeps the same free radius as start0 and the goal
   (``distance_to_obstacles >= safety_radius + start_clearance``, so in particular it is not in
   collision). The first usable candidate is kept (candidate 0 if none); ``valid`` = at least one
   candidate is usable.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import Array

from covg_jax.model import camera, kinematics as kin, lidar
from covg_jax.config import Config
from covg_jax.model.scene import Scene, desired_features, point_gimbal, scene_from_config

OBSTACLE_TRIES = 4  # draws per obstacle slot before the slot is left empty


def _rot2(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _box_polygon(center: Array, size: Array, yaw: Array, max_vertices: int) -> Array:
    """Corners (max_vertices, 2) of a box, counter-clockwise, padded by repeating the last corner."""
    hl, hw = size[0] / 2, size[1] / 2
    local = jnp.stack([jnp.stack([hl, hw]), jnp.stack([-hl, hw]), jnp.stack([-hl, -hw]), jnp.stack([hl, -hw])])
    corners = local @ _rot2(yaw).T + center
    pad = jnp.broadcast_to(corners[-1:], (max_vertices - 4, 2))
    return jnp.concatenate([corners, pad], axis=0)


def _compact(mask: Array, *arrays: Array) -> tuple[Array, ...]:
    """Move the slots where ``mask`` is True to the front (stable order)."""
    order = jnp.argsort(~mask, stable=True)
    return (mask[order],) + tuple(a[order] for a in arrays)


def _num_obstacle_draws(cfg: Config) -> int:
    return 1 + cfg.scene.max_obstacles * (1 + 6 * OBSTACLE_TRIES)


def _draw_obstacles(u: Array, cfg: Config, start0: Array, goal: Array):
    """Padded circle and polygon arrays and masks (step 3 of the module docstring) from the
    uniforms ``u`` in [0, 1) of shape (``_num_obstacle_draws(cfg)``,)."""
    sc, rc = cfg.scene, cfg.scene.random
    M, V, T = sc.max_obstacles, sc.max_vertices, OBSTACLE_TRIES
    dtype = u.dtype
    lo_n, hi_n = rc.num_obstacles_min, rc.num_obstacles_max
    n = jnp.minimum(lo_n + jnp.floor(u[0] * (hi_n - lo_n + 1)), hi_n)  # uniform on {lo..hi}
    active = jnp.arange(M) < n  # (M,)
    u_slot = u[1:].reshape(M, 1 + 6 * T)
    is_box = u_slot[:, 0] < rc.box_fraction  # per slot a box/circle coin
    u = u_slot[:, 1:].reshape(M, T, 6)  # per proposal: along, lateral, radius, 2 box sides, yaw
    lerp = lambda w, lo, hi: lo + (hi - lo) * w  # noqa: E731
    f = lerp(u[..., 0], rc.along_min, rc.along_max)
    lat = lerp(u[..., 1], -rc.lateral_spread, rc.lateral_spread)
    radius = lerp(u[..., 2], rc.radius_min, rc.radius_max)
    size = lerp(u[..., 3:5], rc.box_side_min, rc.box_side_max)
    yaw = lerp(u[..., 5], -jnp.pi, jnp.pi)
    seg = goal - start0
    n_perp = jnp.stack([-seg[1], seg[0]]) / jnp.maximum(jnp.linalg.norm(seg), jnp.finfo(dtype).tiny)
    centre = start0 + f[..., None] * seg + lat[..., None] * n_perp  # (M, T, 2)
    circles = jnp.concatenate([centre, radius[..., None]], axis=-1)  # (M, T, 3)
    polys = jax.vmap(jax.vmap(lambda c, s, y: _box_polygon(c, s, y, V)))(centre, size, yaw)  # (M, T, V, 2)

    keep_out = cfg.robot.safety_radius + rc.start_clearance
    flat_c, flat_p = circles.reshape(M * T, 3), polys.reshape(M * T, V, 2)

    def dist(xy):
        dc = lidar.circle_distances(flat_c, xy).reshape(M, T)
        dp = lidar.polygon_distances(flat_p, xy).reshape(M, T)
        return jnp.where(is_box[:, None], dp, dc)

    ok = (dist(start0) >= keep_out) & (dist(goal) >= keep_out)  # (M, T)
    first = jnp.argmax(ok, axis=1)  # first acceptable proposal (0 if none)
    real = active & jnp.any(ok, axis=1)
    rows = jnp.arange(M)
    circles, polys = circles[rows, first], polys[rows, first]
    cmask, circles = _compact(real & ~is_box, circles)
    pmask, polys = _compact(real & is_box, polys)
    circles = jnp.where(cmask[:, None], circles, 0.0)
    polys = jnp.where(pmask[:, None, None], polys, 0.0)
    return circles, cmask, polys, pmask


def sample_scene(key: Array, cfg: Config, dtype=jnp.float32) -> Scene:
    """One randomized scene (design in the module docstring). ``cfg`` is static; vmap over keys."""
    sc, rc = cfg.scene, cfg.scene.random
    if sc.max_vertices < 4 and rc.box_fraction > 0 and rc.num_obstacles_max > 0:
        raise ValueError(f"scene.max_vertices = {sc.max_vertices} cannot hold a box (4 corners)")
    fixed = scene_from_config(cfg, dtype)  # key-independent (XLA folds it once, not per scene)
    # all randomness: one uniform draw, sliced (see the module docstring)
    C = rc.candidates
    n_obs = _num_obstacle_draws(cfg)
    u_all = jax.random.uniform(key, (3 + n_obs + 5 * C,), dtype)
    u_t = 2.0 * u_all[:3] - 1.0
    u_obs = u_all[3 : 3 + n_obs]
    u_c = u_all[3 + n_obs :].reshape(C, 5)

    # 1. target: rigid planar motion T about the centroid's vertical axis
    dpsi = rc.target_yaw_jitter * u_t[0]
    dxy = rc.target_xy_jitter * u_t[1:]
    R = _rot2(dpsi)
    c0 = jnp.mean(fixed.target_points[:2], axis=1)

    def move_xy(p):  # (..., 2) world points
        return (p - c0) @ R.T + c0 + dxy

    def rot_xy(v):  # (..., 3) world vectors: rotate xy only
        return jnp.concatenate([v[..., :2] @ R.T, v[..., 2:]], axis=-1)

    P = jnp.concatenate([move_xy(fixed.target_points[:2].T).T, fixed.target_points[2:]], axis=0)

    def move_state(x):
        return jnp.concatenate([move_xy(x[:2]), x[2:3] + dpsi, x[3:]])

    # 2. desired state and s*
    desired = move_state(fixed.desired_state)
    s_star, Z_star = desired_features(cfg, desired, P)
    goal = desired[:2]

    # 3. obstacles along start0 -> goal
    start0 = move_state(jnp.asarray(sc.start_state, dtype))
    circles, cmask, polys, pmask = _draw_obstacles(u_obs, cfg, start0[:2], goal)
    obstacles = Scene(
        circles=circles, circle_mask=cmask, polygons=polys, polygon_mask=pmask,
        target_points=P, target_velocity=rot_xy(fixed.target_velocity), waypoint_times=fixed.waypoint_times,
        waypoint_offsets=rot_xy(fixed.waypoint_offsets), waypoint_mask=fixed.waypoint_mask,
        start_state=start0, desired_state=desired, s_star=s_star, Z_star=Z_star, valid=jnp.asarray(True),
    )  # fmt: skip

    # 4. start candidates
    K = camera.Intrinsics.from_config(cfg.camera, dtype)
    geom = kin.Geometry.from_config(cfg.robot, dtype)
    lo = jnp.asarray([cfg.robot.pan_min, cfg.robot.tilt_min], dtype)
    hi = jnp.asarray([cfg.robot.pan_max, cfg.robot.tilt_max], dtype)
    bord = cfg.camera.border_px

    eps = jnp.finfo(dtype).eps

    def candidate(u):
        jitter = 2.0 * u[:3] - 1.0  # U(-1, 1): dx, dy, dtheta
        noise = jax.scipy.special.ndtri(jnp.clip(u[3:], eps, 1.0 - eps))  # N(0, 1) pan, tilt
        xy = start0[:2] + rc.start_xy_jitter * jitter[:2]
        th = start0[2] + rc.start_heading_jitter * jitter[2]
        x = jnp.concatenate([xy, th[None], start0[3:]])
        if sc.point_gimbal_at_target:
            x = point_gimbal(cfg, x, P)
        ang = jnp.clip(x[3:] + rc.pointing_jitter * noise, lo, hi)
        x = jnp.concatenate([x[:3], ang])
        proj = camera.project(K, kin.points_in_camera(x, geom, P), cfg.camera.min_depth)
        uv = proj.s.reshape(-1, 2)
        in_box = (uv[:, 0] >= bord) & (uv[:, 0] <= cfg.camera.width - bord)
        in_box &= (uv[:, 1] >= bord) & (uv[:, 1] <= cfg.camera.height - bord)
        seen = jnp.all(proj.in_front & in_box)
        free = lidar.distance_to_obstacles(obstacles, xy) >= cfg.robot.safety_radius + rc.start_clearance
        return x, seen & free

    states, usable = jax.vmap(candidate)(u_c)
    start = states[jnp.argmax(usable)]
    return obstacles.replace(start_state=start, valid=jnp.any(usable))


def sample_scenes(key: Array, cfg: Config, n: int, dtype=jnp.float32) -> Scene:
    """``n`` scenes (a Scene with a leading batch axis): vmap of :func:`sample_scene` over
    ``jax.random.split(key, n)``. Jitted with ``cfg``, ``n`` and ``dtype`` static."""
    return _sample_scenes(key, cfg, n, jnp.dtype(dtype))


@partial(jax.jit, static_argnums=(1, 2, 3))
def _sample_scenes(key: Array, cfg: Config, n: int, dtype) -> Scene:
    return jax.vmap(lambda k: sample_scene(k, cfg, dtype))(jax.random.split(key, n))
