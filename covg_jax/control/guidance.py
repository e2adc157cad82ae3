"""Goal-directed guidance from the current lidar scan (no map): the heading and speed references of
the default CoVG-MPC (docs/controller.md, decision D2). Replaces VICG's heading (eq. 26-36), which
stays in ``covg_mpc_paper``.

Inputs: the goal base position g (``goal.py``, from vision), the base pose, the scan points in the
base frame, the target azimuth and the previous choice. For each of ``num_headings`` candidate
world headings beta_k (the full circle), with u_k its unit vector:

* free distance d_k: how far a disc of radius r_f moves along u_k before it touches a scan point
  ahead of its centre (the corridor test of eq. 10 in the candidate's direction), capped at
  ``lookahead``; candidates outside the lidar's field of view get ``unseen_free`` and a cost
  ``w_unseen`` (unknown space: chosen only when every seen heading is worse, e.g. boxed in; without
  the cost, a scan that no longer shows an obstacle behind the robot made its way look free and
  the choice flipped back and forth);
* end point O_k = p + min(d_k, |g - p|) u_k; cost, as in tangent-bug planners,

      J_k = |O_k - p| + |g - O_k| + w_block b_k (b_k in [0, 1]: how deep the segment O_k -> g
            passes into the rho-disc of a scan point, 0 clear)
            + w_impassable max([p -> O_k pinched], [O_k -> g pinched] (1 - b_k)), pinched: the
              way passes between two scan points, one on each side, closer together than
              2 (r_f + pass_margin) (D13: a gap the base's safety disc cannot
              pass is no way at all; a single obstacle beside the way is not a gap)
            + w_turn |wrap(beta_k - beta_prev)| + w_fov max(0, |wrap(theta_t - beta_k)| - pan_reach)
            + w_short [d_k < min_free] + w_unseen [beta_k outside the lidar's view],

  so the direct heading wins whenever the way to the goal is free (J = |g - p|), a blocked heading
  is never chosen while an unblocked one exists, the side chosen once is kept (hysteresis: the
  turn term against the previous choice) and headings that would need more pan than the gimbal
  has (the target out of reach) are avoided.

Outputs: theta_ref = beta_k* and v_ref = min(v_max, k_free (d_k* - stop_margin), k_goal |g - p|),
reduced by cos^2 of the heading error (0 beyond 90 degrees: turn first). Within ``near_radius`` of
the goal with the direct way free, theta_ref is the bearing to g and v_ref = k_goal |g - p| cos(alpha),
the polar go-to-point law of a unicycle; within ``arrive_radius`` the heading is left free. For a
moving target the goal's velocity (estimated by the controller from successive goal estimates) is
fed forward: v_ref += feedforward * max(v_g . heading, 0) cos(err)^+ .
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

from covg_jax.config import GuidanceConfig
from covg_jax.model.numerics import safe_norm, safe_sqrt


def wrap(a: Array) -> Array:
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


def bearing_of(v: Array, default: Array) -> Array:
    """atan2(v_y, v_x), ``default`` for v = 0 (with a finite gradient there, unlike atan2's)."""
    ok = jnp.sum(v * v) > 0
    vv = jnp.where(ok, v, jnp.ones_like(v))
    return jnp.where(ok, jnp.arctan2(vv[1], vv[0]), default)


@struct.dataclass
class GuidanceOutput:
    theta_ref: Array  # world heading reference
    v_ref: Array  # forward speed reference (m/s)
    heading_weight: Array  # 0..1: how much the heading reference counts (0 on arrival)
    free: Array  # free distance along the chosen heading (m)
    goal_distance: Array  # |g - p| (m)
    direct_free: Array  # bool: the straight way to the goal is free
    choice: Array  # chosen world heading, the next step's hysteresis anchor


def free_distances(points_w: Array, hit: Array, p: Array, dirs: Array, rho: float, cap: float) -> Array:
    """d_k (K,): distance a disc of radius rho centred at p moves along dirs[k] (unit, (K, 2))
    before touching a point (points_w (B, 2) world, valid where ``hit``), capped at ``cap``."""
    rel = points_w - p[None]  # (B, 2)
    t = rel @ dirs.T  # (B, K) along
    l = rel[:, 0:1] * dirs[None, :, 1] - rel[:, 1:2] * dirs[None, :, 0]  # (B, K) lateral (sign irrelevant)
    inside = hit[:, None] & (jnp.abs(l) < rho) & (t >= 0)  # a point behind the centre is moved away from
    d = t - safe_sqrt(rho * rho - l * l)  # finite gradient where the point is beside the disc
    d = jnp.where(inside, d, cap)
    return jnp.clip(jnp.min(d, axis=0), 0.0, cap)


def segment_blocked(points_w: Array, hit: Array, a: Array, b: Array, rho: float) -> Array:
    """(K,) in [0, 1]: how deep the segment a_k -> b (a (K, 2), b (2,)) passes into the rho-disc of
    the nearest hit point: 0 clear, 1 through a point (graded, so that among blocked ways the least
    blocked one is preferred)."""
    # coordinates split into (B, K) arrays (a trailing axis of size 2 vectorises badly on CPU: 3x
    # slower); the same arithmetic as with 2-vectors
    abx, aby = b[0] - a[:, 0], b[1] - a[:, 1]  # (K,)
    L2 = jnp.maximum(abx * abx + aby * aby, 1e-12)
    px, py = points_w[:, 0:1], points_w[:, 1:2]  # (B, 1)
    ax, ay = a[None, :, 0], a[None, :, 1]  # (1, K)
    tt = jnp.clip(((px - ax) * abx[None] + (py - ay) * aby[None]) / L2[None], 0.0, 1.0)  # (B, K)
    dx = px - (ax + tt * abx[None])
    dy = py - (ay + tt * aby[None])
    dist2 = dx * dx + dy * dy
    dmin = jnp.sqrt(jnp.min(jnp.where(hit[:, None], dist2, jnp.inf), axis=0) + 1e-12)
    return jnp.clip((rho - dmin) / rho, 0.0, 1.0)


def segment_pinch(points_w: Array, hit: Array, a: Array, b: Array) -> Array:
    """(K,): the width of the narrowest gap the segment a_k -> b_k (a (K, 2), b (K, 2) or one end
    (2,) for all) passes through:
    the distance between the hit point nearest to it on its left and the one nearest on its right,
    among the points beside its interior (inf where one side has none: a single obstacle beside
    the way is gone round, not a gap; D13)."""
    b = jnp.broadcast_to(b, a.shape)
    ux, uy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]  # (K,)
    L = jnp.sqrt(ux * ux + uy * uy + 1e-12)
    ux, uy = ux / L, uy / L
    rx = points_w[:, 0:1] - a[None, :, 0]  # (B, K)
    ry = points_w[:, 1:2] - a[None, :, 1]
    t = rx * ux[None] + ry * uy[None]  # along
    lat = ux[None] * ry - uy[None] * rx  # left of the way > 0
    beside = hit[:, None] & (t > 0) & (t < L[None])
    left = jnp.where(beside & (lat > 0), lat, jnp.inf)
    right = jnp.where(beside & (lat < 0), -lat, jnp.inf)
    dL, dR = jnp.min(left, axis=0), jnp.min(right, axis=0)  # (K,)
    # the along-track position of each nearest point by a masked min, not argmin + gather (XLA:CPU's
    # variadic argmin reduce and the gather made the pinch 1.5-2x slower); among points equally
    # near on one side, the one nearest the segment's start
    tL = jnp.min(jnp.where(left == dL[None], t, jnp.inf), axis=0)
    tR = jnp.min(jnp.where(right == dR[None], t, jnp.inf), axis=0)
    both = jnp.isfinite(dL) & jnp.isfinite(dR)
    dl, dr = jnp.where(both, dL, 0.0), jnp.where(both, dR, 0.0)
    dt = jnp.where(both, tL - tR, 0.0)
    return jnp.where(both, jnp.sqrt((dl + dr) ** 2 + dt * dt), jnp.inf)


def admissible_goal(points_w: Array, hit: Array, g: Array, rho: float, iterations: int = 3) -> Array:
    """The goal pushed out of the rho-discs of the scan points (a few projection steps, each away
    from the nearest hit point to distance rho): where the base may stand. A moving target can
    carry its viewing pose into an obstacle's safety band; standing at the nearest admissible point
    costs little image error (a lateral offset changes only the viewing angle, a fraction of a
    pixel on the hardware passage, experiments/hardware_bound.py), while steering at the inadmissible
    goal kept the base grinding along the band's edge with a short free distance (D6)."""

    def push(gg, _):
        rel = gg[None] - points_w
        dist = jnp.sqrt(jnp.sum(rel * rel, -1) + 1e-12)
        dist = jnp.where(hit, dist, jnp.inf)
        j = jnp.argmin(dist)
        out = points_w[j] + rho * rel[j] / dist[j]
        return jnp.where(dist[j] < rho, out, gg), None

    g_adm, _ = jax.lax.scan(push, g, None, length=iterations)
    return g_adm


def guide(cfg: GuidanceConfig, pose: Array, g: Array, points_b: Array, hit: Array, theta_target: Array, prev_choice: Array,
          have_prev: Array, safety_radius: float, lidar_half_fov: float, v_max: float, pan_max: float,
          goal_velocity: Array | None = None, speed_scale: Array | float = 1.0, goal_gain_scale: Array | float = 1.0,
          clearance: Array | float = 0.0) -> GuidanceOutput:
    """One guidance update (module docstring). ``points_b`` (B, 2) scan points in the base frame.
    ``goal_velocity`` (2,): the goal's estimated world velocity; ``feedforward`` times its
    component along the heading is added to v_ref (a moving target is followed without the lag of
    the proportional law). The context map's schedules (D10, control/context.py): ``speed_scale``
    multiplies v_ref (capped at v_max), ``goal_gain_scale`` multiplies k_goal, ``clearance`` (m) is
    added to the disc radius of the free distances and of the way to the goal (1, 1, 0: as tuned)."""
    dtype = pose.dtype
    p, th = pose[:2], pose[2]
    c, s = jnp.cos(th), jnp.sin(th)
    R = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    pts = points_b @ R.T + p[None]
    safety_radius = safety_radius + clearance
    k_goal = cfg.k_goal * goal_gain_scale
    rho = safety_radius + cfg.margin  # for the way from an end point to the goal
    if cfg.admissible_goal:
        g = admissible_goal(pts, hit, g, rho)
    Kc = cfg.num_headings
    offsets = np.arange(Kc) * (2 * np.pi / Kc)
    beta = wrap(th + jnp.asarray(offsets, dtype))
    # u_k = R(th) (cos a_k, sin a_k) from a constant table: cos/sin of beta itself were fused into
    # the (beams x headings) loops below and recomputed per element (guide 0.34 -> 0.12 ms)
    ca, sa = jnp.asarray(np.cos(offsets), dtype), jnp.asarray(np.sin(offsets), dtype)
    dirs = jnp.stack([c * ca - s * sa, s * ca + c * sa], -1)
    d = free_distances(pts, hit, p, dirs, safety_radius, cfg.lookahead)
    rel = wrap(beta - th)
    seen = jnp.abs(rel) <= lidar_half_fov
    d = jnp.where(seen, d, jnp.minimum(d, cfg.unseen_free))
    to_g = g - p
    dg = safe_norm(to_g)
    travel = jnp.minimum(d, dg)
    O = p[None] + travel[:, None] * dirs
    blocked = segment_blocked(pts, hit, O, g, rho)
    # D13: a way through a gap narrower than the base's safety disc (2 r_f, plus pass_margin on
    # each side) is impassable, not merely a little blocked, on either leg: base -> end point (the
    # free distance's disc may pass a gap by a centimetre the QP's corridor does not) and end
    # point -> goal. A way to the goal that runs into an obstacle (b = 1) is a crossing, not a
    # gap (a wall has scan points on both sides of it, a pinch of a few mm): w_block alone.
    if cfg.w_impassable > 0:  # static: w_impassable = 0 is the program before D13
        legs = segment_pinch(pts, hit, jnp.concatenate([jnp.broadcast_to(p, O.shape), O]),
                             jnp.concatenate([O, jnp.broadcast_to(g, O.shape)]))
        width = 2.0 * (safety_radius + cfg.pass_margin)
        impassable = jnp.maximum((legs[:Kc] < width).astype(dtype), (legs[Kc:] < width) * (1.0 - blocked))
    else:
        impassable = jnp.zeros_like(blocked)
    anchor = jnp.where(have_prev, prev_choice, bearing_of(to_g, th))
    J = (travel + safe_norm(g[None] - O)
         + cfg.w_block * blocked
         + cfg.w_impassable * impassable
         + cfg.w_turn * jnp.abs(wrap(beta - anchor))
         + cfg.w_fov * jnp.maximum(jnp.abs(wrap(theta_target - beta)) - pan_max, 0.0)
         + cfg.w_short * (d < cfg.min_free)
         + cfg.w_unseen * ~seen)
    k = jnp.argmin(J)
    choice = beta[k]
    free = d[k]
    # the direct way: the goal bearing's own free distance
    bearing = bearing_of(to_g, th)
    u_g = jnp.stack([jnp.cos(bearing), jnp.sin(bearing)])
    d_direct = free_distances(pts, hit, p, u_g[None], safety_radius, cfg.lookahead)[0]
    direct_free = (d_direct >= jnp.minimum(dg, cfg.lookahead) - 1e-3) & (jnp.abs(wrap(bearing - th)) <= lidar_half_fov)
    near = (dg <= cfg.near_radius) & direct_free
    theta_ref = jnp.where(near, bearing, choice)
    err = wrap(theta_ref - th)
    align = jnp.maximum(jnp.cos(err), 0.0)
    v_far = jnp.minimum(jnp.minimum(v_max, cfg.k_free * jnp.maximum(free - cfg.stop_margin, 0.0)), k_goal * dg) * align**2
    # D12: the heading is left free near a goal at rest; the zone shrinks to nothing as the goal's
    # estimated speed reaches arrive_speed (a moving target is followed with the heading)
    r_arrive = cfg.arrive_radius
    if goal_velocity is not None and cfg.arrive_speed > 0:
        speed_g = safe_norm(goal_velocity)
        r_arrive = cfg.arrive_radius * jnp.clip(1.0 - speed_g / cfg.arrive_speed, 0.0, 1.0)
    arrive = dg <= r_arrive
    # polar go-to-point: the speed follows the goal's projection on the heading (never backwards)
    v_near = jnp.minimum(v_max, k_goal * dg) * jnp.maximum(jnp.cos(wrap(bearing - th)), 0.0)
    v_ref = jnp.minimum(jnp.where(near | arrive, v_near, v_far) * speed_scale, v_max)
    if goal_velocity is not None:
        ff = cfg.feedforward * jnp.maximum(goal_velocity @ jnp.stack([c, s]), 0.0) * align
        v_ref = jnp.minimum(v_ref + ff, v_max)
    hw = jnp.where(arrive, 0.0, 1.0).astype(dtype)
    theta_ref = jnp.where(arrive, th, theta_ref)
    return GuidanceOutput(theta_ref=wrap(theta_ref), v_ref=v_ref.astype(dtype), heading_weight=hw, free=free,
                          goal_distance=dg, direct_free=direct_free, choice=jnp.where(near, bearing, choice))
