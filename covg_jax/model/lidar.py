"""2D forward lidar: ray casting against the Scene's obstacle pieces, the clearances d_j (eq. 9)
and the forward corridor margin m_c (eq. 10) of paper A section II.B, and the exact distance from a
world point to the obstacles (collision checks, true clearance metrics).

Frames: the lidar sits in the base plane at ``(offset_x, 0)`` of the base frame b (x forward,
y left, origin = base centre c_rob). Beam angles are measured in b, counter-clockwise from +x.
Returned hit points o_j are expressed in b (not in the lidar frame), so eq. 9 reads
r_j = ||o_j|| directly.

Everything is a pure function of arrays: beams x pieces x edges are broadcast, never looped, so
:func:`scan` jits once per :class:`~covg_jax.config.LidarConfig` (a static, hashable argument) and
vmaps over scenes, poses and keys.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.config import LidarConfig
from covg_jax.model.numerics import safe_norm, safe_sqrt
from covg_jax.model.scene import Scene

FAR = 1.0e6  # "large finite" value for masked beams and empty scenes (finite in float32 too)


# --------------------------------------------------------------------------------------------
# Scan
# --------------------------------------------------------------------------------------------


@struct.dataclass
class LidarScan:
    """One lidar scan (all in the base frame b).

    angles: (B,) beam angles (rad) in b; ranges: (B,) measured from the lidar origin, finite,
    ``max_range`` where no hit; hit: (B,) bool; points: (B, 2) hit points o_j in b. For no-hit
    beams the point lies at ``max_range`` along the beam (finite) and must be ignored (``hit``).
    """

    angles: Array
    ranges: Array
    hit: Array
    points: Array


def beam_angles(cfg: LidarConfig, dtype=jnp.float32) -> Array:
    """Beam angles (B,) evenly spread over [-fov/2, fov/2]; one beam points straight ahead.

    For a full 360 deg lidar the endpoint is dropped (-180 and +180 deg are the same beam), so the
    B beams are spaced 360/B apart starting at -180 deg.
    """
    B = cfg.num_beams
    if B == 1:
        return jnp.zeros((1,), dtype)
    half = math.radians(cfg.fov_deg) / 2
    full = cfg.fov_deg >= 360.0
    return jnp.linspace(-half, half, B, endpoint=not full, dtype=dtype)


def _cross(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _polygon_edges(polygons: Array) -> tuple[Array, Array, Array]:
    """Edge starts a (M, V, 2), edge vectors e (M, V, 2) and a (M, V) mask of non-degenerate edges
    for polygons padded by repeating the last vertex (edge k: vertex k -> vertex k+1 mod V)."""
    a = polygons
    b = jnp.roll(polygons, -1, axis=-2)
    e = b - a
    good = jnp.sum(e * e, axis=-1) > 0
    return a, e, good


def _inside_polygons(polygons: Array, p: Array) -> Array:
    """(M,) whether point p (2,) lies inside (or on) each convex polygon, either orientation.

    Inside iff the cross products cross(e_k, p - a_k) over the non-degenerate edges all have one
    sign; a polygon without any non-degenerate edge contains nothing.
    """
    a, e, good = _polygon_edges(polygons)
    c = _cross(e, p - a)  # (M, V)
    nonneg = jnp.all((c >= 0) | ~good, axis=-1)
    nonpos = jnp.all((c <= 0) | ~good, axis=-1)
    return (nonneg | nonpos) & jnp.any(good, axis=-1)


def ray_cast(scene: Scene, origin: Array, directions: Array) -> Array:
    """Distance (B,) from ``origin`` (2,) along unit ``directions`` (B, 2) (world frame) to the first
    masked obstacle piece; +inf where nothing is hit, 0 where the origin is inside a piece.

    Circles: the smaller root of |o + t d - c|^2 = r^2 when it is >= 0. Polygons: per edge
    a + s e = o + t d solved by cross products, t >= 0, s in [0, 1]; zero-length (padding) edges and
    edges parallel to the ray are ignored. Not jitted itself; jit the caller.
    """
    dtype = directions.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    # ---- circles: (B, M)
    cen, rad = scene.circles[:, :2], scene.circles[:, 2]
    w = cen - origin  # (M, 2)
    c0 = jnp.sum(w * w, axis=-1) - rad**2  # (M,) > 0 outside
    tca = directions @ w.T  # (B, M)
    disc = tca**2 - c0
    t_c = tca - safe_sqrt(disc)
    hit_c = (disc >= 0) & (t_c >= 0)
    t_circ = jnp.where(c0 <= 0, 0.0, jnp.where(hit_c, t_c, inf))
    t_circ = jnp.where(scene.circle_mask, t_circ, inf)
    # ---- polygons: (B, M, V)
    a, e, good = _polygon_edges(scene.polygons)
    ap = a - origin  # (M, V, 2)
    d = directions[:, None, None, :]  # (B, 1, 1, 2)
    den = _cross(d, e)  # (B, M, V)
    ok = (den != 0) & good
    den_s = jnp.where(ok, den, 1.0)
    t_e = _cross(ap, e) / den_s
    s_e = _cross(ap, d) / den_s
    tol = 16 * jnp.finfo(dtype).eps
    hit_e = ok & (t_e >= 0) & (s_e >= -tol) & (s_e <= 1 + tol)
    t_poly = jnp.min(jnp.where(hit_e, t_e, inf), axis=-1)  # (B, M)
    inside = _inside_polygons(scene.polygons, origin)  # (M,)
    t_poly = jnp.where(inside, 0.0, t_poly)
    t_poly = jnp.where(scene.polygon_mask, t_poly, inf)
    return jnp.minimum(jnp.min(t_circ, axis=-1, initial=inf), jnp.min(t_poly, axis=-1, initial=inf))


def scan(scene: Scene, base_pose: Array, cfg: LidarConfig, key: Array | None = None) -> LidarScan:
    """Simulate the 2D lidar of ``cfg`` on a base at ``base_pose`` = [x, y, theta] (world).

    Every beam is cast against every masked circle and convex polygon (:func:`ray_cast`); the
    nearest hit within ``max_range`` counts. With ``key`` and ``range_noise_std > 0``, additive
    Gaussian noise of that std is put on the ranges of hit beams, then ranges are clipped to
    [0, max_range] (a noisy hit stays a hit). ``cfg`` is static (hashable); vmap over ``scene``,
    ``base_pose`` and ``key`` freely. The points o_j feed eq. 9-10 through :func:`clearances`.
    """
    dtype = jnp.result_type(base_pose.dtype, scene.circles.dtype)
    base_pose = base_pose.astype(dtype)
    x, y, th = base_pose[0], base_pose[1], base_pose[2]
    ang = beam_angles(cfg, dtype)
    c, s = jnp.cos(th), jnp.sin(th)
    origin = jnp.stack([x + cfg.offset_x * c, y + cfg.offset_x * s])
    dirs = jnp.stack([jnp.cos(th + ang), jnp.sin(th + ang)], axis=-1)
    t = ray_cast(scene, origin, dirs)
    max_range = jnp.asarray(cfg.max_range, dtype)
    hit = t <= max_range
    ranges = jnp.where(hit, t, max_range)
    if key is not None and cfg.range_noise_std > 0:
        noise = cfg.range_noise_std * jax.random.normal(key, ranges.shape, dtype)
        ranges = jnp.clip(jnp.where(hit, ranges + noise, ranges), 0.0, max_range)
    points = jnp.stack([cfg.offset_x + ranges * jnp.cos(ang), ranges * jnp.sin(ang)], axis=-1)
    return LidarScan(angles=ang, ranges=ranges, hit=hit, points=points)


def sanitize_scan(scan: LidarScan, max_range: float) -> LidarScan:
    """Mask every beam whose range or point is non-finite (NaN / inf) as a no-hit beam.

    Such a beam gets ``range = max_range``, ``hit = False`` and a finite stand-in point
    (``max_range`` along its angle, or the origin if the angle itself is not finite), so a corrupt
    observation never propagates NaN into eq. 9-10. Finite beams are returned unchanged.
    """
    bad = ~jnp.isfinite(scan.ranges) | ~jnp.all(jnp.isfinite(scan.points), axis=-1)
    mr = jnp.asarray(max_range, scan.ranges.dtype)
    ang = jnp.where(jnp.isfinite(scan.angles), scan.angles, 0.0)
    fill_point = jnp.stack([mr * jnp.cos(ang), mr * jnp.sin(ang)], axis=-1)
    return LidarScan(
        angles=ang,
        ranges=jnp.where(bad, mr, scan.ranges),
        hit=scan.hit & ~bad,
        points=jnp.where(bad[:, None], fill_point, scan.points),
    )


# --------------------------------------------------------------------------------------------
# Clearances (eq. 9-10)
# --------------------------------------------------------------------------------------------


@struct.dataclass
class Clearance:
    """Lidar clearances of paper A section II.B (see :func:`clearances` for the definitions).

    d: (B,) d_j = ||o_j|| - r_f (eq. 9), ``FAR`` for no-hit beams; d_min: () min_j d_j (eq. 9);
    m_c: () forward corridor margin (eq. 10); d_ray: (B,) corridor-thickened distance of each beam,
    ``FAR`` outside the corridor; in_corridor: (B,) bool; any_hit: () bool.
    """

    d: Array
    d_min: Array
    m_c: Array
    d_ray: Array
    in_corridor: Array
    any_hit: Array


def clearances(scan: LidarScan, safety_radius: float, corridor_half_width: float, max_range: float) -> Clearance:
    """Clearance d_j (eq. 9), d_min and the forward corridor margin m_c (eq. 10) of a scan.

    The scan is first passed through :func:`sanitize_scan` (non-finite beams count as no-hit).
    With hit points o_j = [o_x, o_y] in the base frame, c_rob = base origin, r_f = ``safety_radius``
    and rho_v = ``corridor_half_width``:

    * eq. 9: r_j = ||o_j - c_rob||, d_j = r_j - r_f; d_min = min over hit beams of d_j, and
      d_min = max_range - r_f when no beam hits (the scan certifies that much free space).
    * eq. 10: t_j = o_x (longitudinal), delta_j = o_y (lateral offset from the heading ray).
      Beam j is *in the corridor* when it hits, t_j >= 0 and |delta_j| <= rho_v. Its
      corridor-thickened distance is d_ray_j = t_j - sqrt(max(rho_v^2 - delta_j^2, 0)): how far a
      disc of radius rho_v centred at c_rob, moving straight along the heading, travels before it
      touches o_j. m_c = max(min_{j in corridor} d_ray_j, 0), and m_c = max_range when the
      corridor holds no hit point.
    """
    scan = sanitize_scan(scan, max_range)
    dtype = scan.ranges.dtype
    far = jnp.asarray(FAR, dtype)
    o = scan.points
    r = safe_norm(o)
    d = jnp.where(scan.hit, r - safety_radius, far)
    any_hit = jnp.any(scan.hit)
    d_min = jnp.where(any_hit, jnp.min(d), jnp.asarray(max_range - safety_radius, dtype))
    t, delta = o[:, 0], o[:, 1]
    in_corr = scan.hit & (t >= 0) & (jnp.abs(delta) <= corridor_half_width)
    d_ray = jnp.where(in_corr, t - safe_sqrt(corridor_half_width**2 - delta**2), far)
    m_c = jnp.where(jnp.any(in_corr), jnp.maximum(jnp.min(d_ray), 0.0), jnp.asarray(max_range, dtype))
    return Clearance(d=d, d_min=d_min, m_c=m_c, d_ray=d_ray, in_corridor=in_corr, any_hit=any_hit)


# --------------------------------------------------------------------------------------------
# Exact distances (collision checks, metrics)
# --------------------------------------------------------------------------------------------


def circle_distances(circles: Array, xy: Array) -> Array:
    """Signed distance (M,) from world point ``xy`` (2,) to each circle [cx, cy, r] (< 0 inside)."""
    return safe_norm(xy - circles[:, :2]) - circles[:, 2]


def polygon_distances(polygons: Array, xy: Array) -> Array:
    """Signed distance (M,) from ``xy`` (2,) to each convex polygon (M, V, 2) padded by repeating
    vertices: the distance to the nearest edge segment, negated inside (0 on the boundary)."""
    a, e, good = _polygon_edges(polygons)
    ee = jnp.sum(e * e, axis=-1)
    u = jnp.clip(jnp.sum((xy - a) * e, axis=-1) / jnp.where(good, ee, 1.0), 0.0, 1.0)
    u = jnp.where(good, u, 0.0)  # a zero-length edge is its vertex
    dist = jnp.min(safe_norm(xy - (a + u[..., None] * e)), axis=-1)
    return jnp.where(_inside_polygons(polygons, xy), -dist, dist)


def piece_distances(scene: Scene, xy: Array) -> tuple[Array, Array]:
    """Signed distances (M,), (M,) from ``xy`` to every circle and polygon slot; ``FAR`` where a
    slot is masked off."""
    far = jnp.asarray(FAR, scene.circles.dtype)
    dc = jnp.where(scene.circle_mask, circle_distances(scene.circles, xy), far)
    dp = jnp.where(scene.polygon_mask, polygon_distances(scene.polygons, xy), far)
    return dc, dp


def distance_to_obstacles(scene: Scene, xy: Array) -> Array:
    """Euclidean distance () from world point ``xy`` (2,) to the nearest obstacle piece surface.

    Positive outside every piece; inside a piece it is minus the distance to that piece's boundary
    (<= 0), and the minimum over pieces is returned (so any overlap reads <= 0). ``FAR`` when the
    scene has no obstacle. A disc robot of radius r_f at ``xy`` collides iff this is < r_f.
    """
    dc, dp = piece_distances(scene, jnp.asarray(xy, scene.circles.dtype))
    return jnp.minimum(jnp.min(dc), jnp.min(dp))
