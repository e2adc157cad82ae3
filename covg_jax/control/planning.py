"""Privileged grid planner: a cost-to-go (navigation) field over the obstacle map, its descent, and
the oracle reference of a scene (solvable?, shortest path length) for SPL (docs/oracle.md).

Told what no real method knows (the obstacle map and the goal base pose), it defines per scene
whether the scene is solvable for the footprint inflated to the safety radius r_f and how long the
shortest such path is. Everything is pure jnp with static shapes from ``cfg.controller.oracle``
(no Python loop over cells or steps), so it jits once and vmaps over scenes.

* **Grid** (:func:`grid_frame`): ``grid_cells`` x ``grid_cells`` nodes, square, centred on the
  bounding box of start and goal grown by ``grid_margin``; the spacing is ``grid_resolution``, or
  coarser when the box does not fit; shifted by < h/2 so that the goal is a node. Node (i, j) sits
  at ``origin + h * (i, j)`` (i along world x, j along world y). Outside the grid counts as blocked.
* **Clearance**: the exact distance ``lidar.distance_to_obstacles`` at every node
  (:func:`grid_clearance`, the same formulas in a layout XLA vectorises).
* **Slowness** (metric of the field, :func:`slowness`): 1 where the clearance d >= r_plan =
  r_f + ``inflation``; inside the *band* r_rob <= d < r_plan a soft barrier
  ``1 + barrier_weight * ((r_plan - d) / (r_plan - r_rob))^2`` (continuous at r_plan, so the
  descent has no kink there, and steep enough that a path only enters the band to leave a start that
  lies in it); +inf where d < r_rob (the footprint collides: not traversable).
* **Cost-to-go** (:func:`nav_field`): the viscosity solution of the eikonal equation
  |grad U| = slowness, U(goal) = 0, by the first-order Godunov upwind scheme (the discretisation of
  fast marching), solved by Jacobi relaxation: every node takes the upwind update of its 4
  neighbours, repeated until no node decreases by more than ``tolerance`` (at most
  ``max_iterations`` sweeps; values only decrease, so an unconverged field is an upper bound). The
  scheme is exact for plane waves; its error comes from the point source, so the nodes within
  min(``source_radius``, d(goal) - r_plan) of the goal (at least 1.5 h; that disc is convex and
  free, so the Euclidean distance is the geodesic there) start at their exact distance.
  U is +inf at nodes no finite-cost path reaches.
* **Descent** (:func:`descend`): steps of length ``trace_step * h`` along the bilinear blend of the
  nodes' upwind descent directions (:func:`upwind_direction`, the characteristics of the eikonal
  solution; the gradient of the bilinear interpolant of U instead stalls where the barrier's steep
  sides meet in a narrow gap); within two cells of the goal straight at it. It works from any
  point outside the footprint-collision region: from inside the band the characteristics lead out
  of the band first (its slowness is high).
* **Length** (:func:`oracle_reference`): the descent from the start is (1) string-pulled
  (:func:`string_pull`, greedy: from each vertex the farthest later trace point in line of sight at
  clearance >= r_f, found by bisection, segment samples checked against the bilinear clearance
  grid with the sampling margin of a 1-Lipschitz distance): a collision-free polyline for the r_f
  disc, an upper bound; then (2) tightened (:func:`rubber_band`, coarse-to-fine midpoint
  relaxation with projection onto clearance r_f) into the locally shortest path of that homotopy
  class, whose length is reported. Accuracy (tests/test_oracle.py): a straight line to round-off,
  the tangent-arc detour round one circle within 0.1 % (the pulled polyline alone: ~1.6 % long;
  the field value U(start): ~1 % long without obstacles and ~5 % (median) on sampled scenes,
  from the first-order scheme and the barrier).
* **Solvable**: the scene is a valid draw, the descent reaches the goal, and once it has reached
  clearance >= r_f (at once unless the start lies in the band) it never drops below r_f - h/4 again.
  A gap the r_f disc cannot pass (but the footprint could) therefore makes a scene unsolvable.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import lidar
from covg_jax.config import Config
from covg_jax.model.scene import Scene, target_offset


@struct.dataclass
class NavField:
    """A cost-to-go field on a square grid (module docstring).

    values: (N, N) cost-to-go (m of slowness-weighted length; +inf where unreachable), node (i, j)
    at ``origin + h * (i, j)``; direction: (N, N, 2) unit descent direction of every node (upwind
    differences, :func:`upwind_direction`; zero where unreachable); clearance: (N, N) exact distance
    to the obstacles at the nodes (m);
    origin: (2,); h: () spacing (m); goal: (2,); cap: () finite stand-in for +inf when interpolating;
    iterations: () relaxation sweeps run; converged: () bool."""

    values: Array
    direction: Array
    clearance: Array
    origin: Array
    h: Array
    goal: Array
    cap: Array
    iterations: Array
    converged: Array


def radii(cfg: Config) -> tuple[float, float, float]:
    """(r_rob, r_f, r_plan): footprint, safety radius and planning radius (r_f + inflation)."""
    r_f = cfg.robot.safety_radius
    return cfg.robot.radius, r_f, r_f + cfg.controller.oracle.inflation


def plan_goal(cfg: Config, scene: Scene) -> Array:
    """The base position the oracle plans to: ``desired_state[:2]`` moved with the target to where
    the target comes to rest (the last waypoint time; the episode end if it has a constant velocity;
    t = 0 for a static target)."""
    dtype = scene.desired_state.dtype
    last = jnp.max(jnp.where(scene.waypoint_mask, scene.waypoint_times, 0.0))
    moving = jnp.any(scene.target_velocity != 0)
    t = jnp.where(moving, jnp.asarray(cfg.sim.steps * cfg.sim.dt, dtype), last).astype(dtype)
    return scene.desired_state[:2] + target_offset(scene, t)[:2]


def grid_frame(cfg: Config, start_xy: Array, goal_xy: Array) -> tuple[Array, Array]:
    """``(origin, h)`` of the square grid over the start/goal box grown by ``grid_margin``, shifted
    (by less than h/2) so that the goal is a node (U = 0 there exactly)."""
    o = cfg.controller.oracle
    N = o.grid_cells
    lo = jnp.minimum(start_xy, goal_xy) - o.grid_margin
    hi = jnp.maximum(start_xy, goal_xy) + o.grid_margin
    h = jnp.maximum(jnp.asarray(o.grid_resolution, lo.dtype), jnp.max(hi - lo) / (N - 1))
    origin = 0.5 * (lo + hi) - 0.5 * h * (N - 1)
    return goal_xy - h * jnp.round((goal_xy - origin) / h), h  # shifted by < h/2: the goal is a node


def node_xy(origin: Array, h: Array, n: int) -> Array:
    """World coordinates (n, n, 2) of the grid nodes."""
    k = jnp.arange(n, dtype=origin.dtype)
    X, Y = jnp.meshgrid(k, k, indexing="ij")
    return origin + h * jnp.stack([X, Y], axis=-1)


def grid_clearance(scene: Scene, pts: Array) -> Array:
    """``lidar.distance_to_obstacles`` at many points ``pts`` (..., 2) at once: the same formulas
    (distance to the nearest circle or polygon edge segment, negative inside a piece, ``lidar.FAR``
    with no obstacle), laid out with the points as the minor axis, which XLA vectorises (vmapping the
    point function over a grid is ~3x slower on CPU). tests/test_oracle.py checks they agree."""
    shape = pts.shape[:-1]
    px, py = pts[..., 0].reshape(-1), pts[..., 1].reshape(-1)  # (n,)
    far = jnp.asarray(lidar.FAR, pts.dtype)
    a = scene.polygons
    e = jnp.roll(a, -1, axis=-2) - a  # edge k: vertex k -> k + 1 (padding edges have zero length)
    ax, ay, ex, ey = a[..., 0, None], a[..., 1, None], e[..., 0, None], e[..., 1, None]  # (M, V, 1)
    ee = ex * ex + ey * ey
    good = ee > 0
    wx, wy = px - ax, py - ay  # (M, V, n)
    u = jnp.where(good, jnp.clip((wx * ex + wy * ey) / jnp.where(good, ee, 1.0), 0.0, 1.0), 0.0)
    rx, ry = wx - u * ex, wy - u * ey
    r2 = jnp.min(rx * rx + ry * ry, axis=1)  # (M, n)
    dist = jnp.where(r2 > 0, jnp.sqrt(jnp.where(r2 > 0, r2, 1.0)), 0.0)
    cr = ex * wy - ey * wx
    inside = (jnp.all((cr >= 0) | ~good, axis=1) | jnp.all((cr <= 0) | ~good, axis=1)) & jnp.any(good, axis=1)
    dp = jnp.where(scene.polygon_mask[:, None], jnp.where(inside, -dist, dist), far)
    c = scene.circles
    q2 = (px - c[:, 0, None]) ** 2 + (py - c[:, 1, None]) ** 2
    dc = jnp.where(q2 > 0, jnp.sqrt(jnp.where(q2 > 0, q2, 1.0)), 0.0) - c[:, 2, None]
    dc = jnp.where(scene.circle_mask[:, None], dc, far)
    d = jnp.minimum(jnp.min(dc, axis=0, initial=far), jnp.min(dp, axis=0, initial=far))
    return d.reshape(shape)


def slowness(cfg: Config, d: Array) -> Array:
    """Local cost per metre of a node at clearance ``d`` (module docstring): 1 in free space, a
    quadratic barrier in the band [r_rob, r_plan), +inf where the footprint collides."""
    r_rob, _, r_plan = radii(cfg)
    w = max(r_plan - r_rob, 1e-6)
    depth = jnp.clip((r_plan - d) / w, 0.0, 1.0)
    f = 1.0 + cfg.controller.oracle.barrier_weight * depth**2
    return jnp.where(d < r_rob, jnp.inf, f)


def eikonal_sweep(U: Array, fh: Array) -> Array:
    """One Jacobi sweep of the first-order Godunov upwind eikonal update on every node:
    with a, b the smaller of the x and y neighbours, U <- min(U, u) where u solves
    (u - a)^2 + (u - b)^2 = (f h)^2 (both upwind) or u = min(a, b) + f h (one side)."""
    inf = jnp.asarray(jnp.inf, U.dtype)
    P = jnp.pad(U, 1, constant_values=inf)
    a = jnp.minimum(P[:-2, 1:-1], P[2:, 1:-1])
    b = jnp.minimum(P[1:-1, :-2], P[1:-1, 2:])
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    gap = jnp.where(jnp.isfinite(hi), hi - lo, inf)
    two = gap < fh
    g = jnp.where(two, gap, 0.0)
    u2 = lo + 0.5 * (g + jnp.sqrt(jnp.maximum(2.0 * fh * fh - g * g, 0.0)))
    return jnp.minimum(U, jnp.where(two, u2, lo + fh))


def _upwind(U: Array):
    inf = jnp.asarray(jnp.inf, U.dtype)
    P = jnp.pad(U, 1, constant_values=inf)
    xm, xp, ym, yp = P[:-2, 1:-1], P[2:, 1:-1], P[1:-1, :-2], P[1:-1, 2:]
    a, b = jnp.minimum(xm, xp), jnp.minimum(ym, yp)
    sx = jnp.where(xp < xm, 1.0, -1.0)
    sy = jnp.where(yp < ym, 1.0, -1.0)
    return a, b, sx.astype(U.dtype), sy.astype(U.dtype)


def upwind_direction(U: Array, fh: Array) -> Array:
    """Unit descent direction (N, N, 2) of every node from the upwind differences of the Godunov
    update that set it (both axes when the update was two-sided, else the smaller one's axis): the
    direction of the characteristic, which, unlike the gradient of the bilinear interpolant, does not
    stall where the barrier's steep sides meet in a narrow gap. Zero where U is +inf."""
    a, b, sx, sy = _upwind(U)
    fin = jnp.isfinite(U)
    Uf = jnp.where(fin, U, 0.0)

    def drop(n):  # U - neighbour, >= 0; zero where either is unreachable
        ok = fin & jnp.isfinite(n)
        return jnp.where(ok, jnp.maximum(Uf - jnp.where(ok, n, 0.0), 0.0), 0.0)

    da, db = drop(a), drop(b)
    lo_is_a = a <= b
    gap = jnp.abs(jnp.where(jnp.isfinite(a) & jnp.isfinite(b), a - b, jnp.inf))
    two = gap < fh
    da = jnp.where(two | lo_is_a, da, 0.0)
    db = jnp.where(two | ~lo_is_a, db, 0.0)
    d = jnp.stack([sx * da, sy * db], axis=-1)
    n = jnp.linalg.norm(d, axis=-1, keepdims=True)
    return jnp.where(n > 0, d / jnp.where(n > 0, n, 1.0), 0.0)


def nav_field(cfg: Config, scene: Scene, goal_xy: Array, start_xy: Array | None = None) -> NavField:
    """The cost-to-go field to ``goal_xy`` on the grid over ``start_xy`` (default: the scene's start)
    and the goal (module docstring)."""
    o = cfg.controller.oracle
    N = o.grid_cells
    dtype = scene.circles.dtype
    goal_xy = jnp.asarray(goal_xy, dtype)
    start_xy = scene.start_state[:2].astype(dtype) if start_xy is None else jnp.asarray(start_xy, dtype)
    origin, h = grid_frame(cfg, start_xy, goal_xy)
    P = node_xy(origin, h, N)
    clr = grid_clearance(scene, P)
    fh = slowness(cfg, clr) * h
    _, _, r_plan = radii(cfg)
    r_goal = lidar.distance_to_obstacles(scene, goal_xy)
    r_src = jnp.maximum(jnp.minimum(o.source_radius, r_goal - r_plan), 1.5 * h)
    dist = jnp.linalg.norm(P - goal_xy, axis=-1)
    inf = jnp.asarray(jnp.inf, dtype)
    U0 = jnp.where((dist <= r_src) & jnp.isfinite(fh), dist, inf)
    inner = 4
    tol = jnp.asarray(o.tolerance, dtype)

    def cond(c):
        return (c[1] < o.max_iterations) & c[2]

    def body(c):
        U, it, _ = c
        U1 = jax.lax.fori_loop(0, inner, lambda _, V: eikonal_sweep(V, fh), U)
        return U1, it + inner, jnp.any(U1 < U - tol)

    U, it, changed = jax.lax.while_loop(cond, body, (U0, jnp.zeros((), jnp.int32), jnp.asarray(True)))
    fin = jnp.isfinite(U)
    cap = jnp.max(jnp.where(fin, U, 0.0)) + (1.0 + o.barrier_weight) * N * h
    D = upwind_direction(U, fh)
    to_goal = goal_xy - P
    exact = (dist <= r_src) & (dist > 0) & fin  # the exact disc: straight at the goal
    D = jnp.where(exact[..., None], to_goal / jnp.where(dist > 0, dist, 1.0)[..., None], D)
    return NavField(values=U, direction=D, clearance=clr, origin=origin, h=h, goal=goal_xy, cap=cap, iterations=it,
                    converged=~changed)


# --------------------------------------------------------------------------------------------
# Interpolation and descent
# --------------------------------------------------------------------------------------------


def _corners(field: NavField, grid: Array, xy: Array):
    n = grid.shape[0]
    q = (xy - field.origin) / field.h
    i0 = jnp.clip(jnp.floor(q), 0, n - 2)
    t = jnp.clip(q - i0, 0.0, 1.0)
    i, j = i0[0].astype(jnp.int32), i0[1].astype(jnp.int32)
    g = jnp.stack([grid[i, j], grid[i + 1, j], grid[i, j + 1], grid[i + 1, j + 1]])
    return g, t


def bilinear(field: NavField, grid: Array, xy: Array) -> tuple[Array, Array]:
    """Value and gradient (2,) of the bilinear interpolation of a node ``grid`` (N, N) of ``field``'s
    frame at ``xy`` (clamped to the grid)."""
    g, (tx, ty) = _corners(field, grid, xy)
    g00, g10, g01, g11 = g
    val = (1 - tx) * (1 - ty) * g00 + tx * (1 - ty) * g10 + (1 - tx) * ty * g01 + tx * ty * g11
    gx = ((1 - ty) * (g10 - g00) + ty * (g11 - g01)) / field.h
    gy = ((1 - tx) * (g01 - g00) + tx * (g11 - g10)) / field.h
    return val, jnp.stack([gx, gy])


def _capped(field: NavField) -> Array:
    return jnp.where(jnp.isfinite(field.values), field.values, field.cap)


def inside_grid(field: NavField, xy: Array) -> Array:
    ext = field.h * (field.values.shape[0] - 1)
    return jnp.all((xy >= field.origin) & (xy <= field.origin + ext))


def cost_to_go(field: NavField, xy: Array) -> Array:
    """Bilinear cost-to-go at ``xy``; >= ``field.cap`` where all corners are unreachable (inside
    obstacles), between where some are; +inf outside the grid."""
    val, _ = bilinear(field, _capped(field), xy)
    return jnp.where(inside_grid(field, xy), val, jnp.inf)


def clearance_at(field: NavField, xy: Array) -> Array:
    """Bilinear interpolation of the node clearances at ``xy`` (m)."""
    return bilinear(field, field.clearance, xy)[0]


def descent_direction(field: NavField, xy: Array) -> Array:
    """Unit descent direction at ``xy``: the bilinear blend of the node directions, normalised; where
    the blend nearly cancels (a ridge where two routes part) the direction of the corner with the
    lowest cost-to-go. Zero where no corner is reachable."""
    g, (tx, ty) = _corners(field, field.values, xy)
    w = jnp.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty])
    n = field.values.shape[0]
    q = (xy - field.origin) / field.h
    i0 = jnp.clip(jnp.floor(q), 0, n - 2).astype(jnp.int32)
    D = field.direction
    Dc = jnp.stack([D[i0[0], i0[1]], D[i0[0] + 1, i0[1]], D[i0[0], i0[1] + 1], D[i0[0] + 1, i0[1] + 1]])
    d = jnp.sum(w[:, None] * Dc, axis=0)
    nd = jnp.linalg.norm(d)
    best = Dc[jnp.argmin(jnp.where(jnp.isfinite(g), g, jnp.inf))]
    d = jnp.where(nd >= 0.3, d / jnp.where(nd > 0, nd, 1.0), best)
    return d


def descend(field: NavField, xy: Array, steps: int, ds) -> Array:
    """Points (steps + 1, 2) of the descent of the field from ``xy``: normalised gradient steps of
    length ``ds``; within two cells of the goal the steps head straight for it and the last lands on
    it (and stays there)."""
    lo, hi = field.origin, field.origin + field.h * (field.values.shape[0] - 1)

    def body(p, _):
        step = ds * descent_direction(field, p)
        to_goal = field.goal - p
        dg = jnp.linalg.norm(to_goal)
        # within two cells of the goal (inside its free disc) the interpolant's minimum need not be the
        # goal: head straight for it
        direct = to_goal * jnp.minimum(1.0, ds / jnp.where(dg > 0, dg, 1.0))
        p1 = jnp.where(dg <= 2 * field.h, p + direct, jnp.clip(p + step, lo, hi))
        p1 = jnp.where(dg <= ds, field.goal, p1)
        return p1, p1

    _, pts = jax.lax.scan(body, xy, None, length=steps)
    return jnp.concatenate([xy[None], pts])


def segment_clear(field: NavField, a: Array, b: Array, threshold, samples: int) -> Array:
    """Whether the segment a -> b keeps clearance >= ``threshold`` (bilinear clearance grid, checked at
    ``samples`` points with the margin half their spacing, the distance being 1-Lipschitz)."""
    t = jnp.linspace(0.0, 1.0, samples, dtype=a.dtype)
    q = a + t[:, None] * (b - a)
    d = jax.vmap(lambda p: clearance_at(field, p))(q)
    margin = jnp.linalg.norm(b - a) / (2 * (samples - 1))
    return jnp.all(d >= threshold + margin)


def string_pull(field: NavField, pts: Array, r_clear, samples: int) -> tuple[Array, Array]:
    """Greedy string pulling of the polyline ``pts`` (P, 2): from each vertex i, the farthest later
    point j in line of sight (bisection for the last visible index, assuming i + 1 visible) at
    clearance >= min(r_clear, d(p_i) - h/2). Returns ``(vertices, count)``: the pulled polyline as
    (P, 2) (``vertices[:count]``, then the last point repeated)."""
    P = pts.shape[0]
    bis = int(math.ceil(math.log2(max(P, 2)))) + 1

    def farthest(i):
        a = pts[i]
        thr = jnp.minimum(r_clear, clearance_at(field, a) - 0.5 * field.h)
        vis = lambda j: segment_clear(field, a, pts[j], thr, samples)  # noqa: E731
        last_ok = vis(P - 1)

        def bis_body(_, lohi):
            lo, hi = lohi  # invariant: lo visible (or i + 1), hi not visible (or P - 1)
            mid = (lo + hi) // 2
            ok = vis(mid)
            return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

        lo, _ = jax.lax.fori_loop(0, bis, bis_body, (i + 1, jnp.asarray(P - 1, jnp.int32)))
        return jnp.where(last_ok, P - 1, lo)

    def cond(c):
        return c[0] < P - 1

    def body(c):
        i, verts, k = c
        j = jnp.maximum(farthest(i), i + 1)
        return j, verts.at[k].set(pts[j]), k + 1

    verts0 = jnp.broadcast_to(pts[-1], pts.shape).at[0].set(pts[0])
    _, verts, k = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), verts0, jnp.ones((), jnp.int32)))
    return verts, k


def polyline_length(pts: Array) -> Array:
    return jnp.sum(jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1))


def resample(pts: Array, m: int) -> Array:
    """``m`` points evenly spaced in arc length along the polyline ``pts`` (zero-length segments
    allowed), first and last kept."""
    seg = jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1)
    cum = jnp.concatenate([jnp.zeros(1, pts.dtype), jnp.cumsum(seg)])
    s = cum[-1] * jnp.linspace(0.0, 1.0, m, dtype=pts.dtype)
    idx = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, pts.shape[0] - 2)
    frac = jnp.clip((s - cum[idx]) / jnp.maximum(seg[idx], jnp.finfo(pts.dtype).tiny), 0.0, 1.0)
    out = pts[idx] + frac[:, None] * (pts[idx + 1] - pts[idx])
    return out.at[0].set(pts[0]).at[-1].set(pts[-1])


def rubber_band(field: NavField, pts: Array, r_clear, levels: int = 3, points: int = 65, iterations: int = 200) -> Array:
    """Tighten the polyline ``pts`` into the locally shortest path at clearance >= ``r_clear``: it is
    resampled at ``points`` (= 2^k + 1) points, then relaxed coarse to fine on the nested subsets of
    every 2^l-th point (l = levels - 1 .. 0, ``iterations`` half-sweeps each): red-black half-sweeps
    move each active interior point to the midpoint of its active neighbours and push it back out
    along the clearance gradient (bilinear clearance grid) to ``r_clear``; inactive points follow by
    linear interpolation. The coarse levels straighten the long segments (the slow modes of a fine
    band), the fine one fits the arcs. End points stay. One loop body, compiled once."""
    m = points
    p0 = resample(pts, m)
    k = jnp.arange(m)

    def project(q):
        d, g = bilinear(field, field.clearance, q)
        g2 = jnp.maximum(jnp.sum(g * g), 0.25)
        return q + jnp.where(d < r_clear, (r_clear - d) / g2, 0.0) * g

    def body(it, p):
        s = jnp.left_shift(1, levels - 1 - it // iterations)  # stride of the active points
        parity = it % 2
        lo, hi = jnp.clip(k - s, 0, m - 1), jnp.clip(k + s, 0, m - 1)
        new = jax.vmap(project)(0.5 * (p[lo] + p[hi]))
        active = (k % s == 0) & ((k // s) % 2 == parity) & (k > 0) & (k < m - 1)
        p = jnp.where(active[:, None], new, p)
        q = k - k % s
        frac = ((k % s) / s).astype(p.dtype)[:, None]
        interp = p[q] + frac * (p[jnp.minimum(q + s, m - 1)] - p[q])
        return jnp.where((k % s != 0)[:, None], interp, p)

    return jax.lax.fori_loop(0, levels * iterations, body, p0)


@struct.dataclass
class Reference:
    """What :func:`reference` finds: ``solvable``, ``length_m`` (the tightened path, +inf if not
    solvable), ``pulled_length_m`` (the string-pulled polyline, a certified upper bound),
    ``field_length_m`` (U at the start: slowness-weighted, first-order eikonal),
    ``trace_length_m`` (the descent polyline), ``min_clearance_m`` (along the descent after it left
    the band), ``reached`` (the descent reached the goal) and the field."""

    solvable: Array
    length_m: Array
    pulled_length_m: Array
    field_length_m: Array
    trace_length_m: Array
    min_clearance_m: Array
    reached: Array
    field: NavField


def trace_steps(cfg: Config) -> int:
    """Static number of descent steps of the reference trace: 4 grid sides of length."""
    o = cfg.controller.oracle
    return int(math.ceil(4 * (o.grid_cells - 1) / o.trace_step))


def reference(cfg: Config, scene: Scene) -> Reference:
    """Field, descent from the start, string pulling and the solvable test (module docstring)."""
    o = cfg.controller.oracle
    _, r_f, _ = radii(cfg)
    goal = plan_goal(cfg, scene)
    field = nav_field(cfg, scene, goal)
    start = scene.start_state[:2].astype(field.values.dtype)
    pts = descend(field, start, trace_steps(cfg), o.trace_step * field.h)
    reached = jnp.linalg.norm(pts[-1] - field.goal) <= 1e-6 * (1.0 + field.h)
    d = jax.vmap(lambda p: clearance_at(field, p))(pts)
    escaped = jnp.cumsum((d >= r_f).astype(jnp.int32)) > 0
    after = jnp.concatenate([jnp.zeros(1, bool), escaped[:-1]])
    min_clr = jnp.min(jnp.where(after, d, jnp.inf))
    dips = jnp.any(after & (d < r_f - 0.25 * field.h))
    stride = max(1, int(round(1.0 / o.trace_step)))  # pull over points about one cell apart
    sub = jnp.concatenate([pts[::stride], pts[-1:]])
    verts, _ = string_pull(field, sub, r_f, 4 * o.grid_cells)
    L_pull = polyline_length(verts)
    band = rubber_band(field, verts, r_f)
    # the band is trusted where it kept its clearance (less a few mm of chord sag): else the pulled length
    d_band = jax.vmap(lambda p: clearance_at(field, p))(band[1:-1])
    band_ok = jnp.all(d_band >= jnp.minimum(r_f, d[0]) - 0.05 * field.h)
    L = jnp.where(band_ok, jnp.minimum(polyline_length(band), L_pull), L_pull)
    solvable = scene.valid & reached & escaped[-1] & ~dips
    return Reference(
        solvable=solvable,
        length_m=jnp.where(solvable, L, jnp.inf),
        pulled_length_m=L_pull,
        field_length_m=cost_to_go(field, start),
        trace_length_m=jnp.sum(jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1)),
        min_clearance_m=min_clr,
        reached=reached,
        field=field,
    )


def oracle_reference(cfg: Config, scene: Scene) -> tuple[Array, Array]:
    """``(solvable, length_m)`` of one scene (vmap over scenes): whether the privileged planner finds
    a path for the r_f disc, and its string-pulled length (+inf if not solvable)."""
    r = reference(cfg, scene)
    return r.solvable, r.length_m


def path_length(cfg: Config, scene: Scene) -> Array:
    """The oracle's shortest path length (m) of one scene, +inf if not solvable."""
    return oracle_reference(cfg, scene)[1]


__all__ = [
    "NavField", "Reference", "radii", "plan_goal", "grid_frame", "node_xy", "grid_clearance", "slowness",
    "eikonal_sweep", "upwind_direction", "nav_field", "bilinear", "cost_to_go", "clearance_at", "inside_grid",
    "descent_direction", "descend", "segment_clear", "string_pull", "polyline_length", "resample", "rubber_band",
    "trace_steps", "reference", "oracle_reference", "path_length",
]
