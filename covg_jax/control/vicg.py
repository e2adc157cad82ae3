"""Virtual Imaging Constraint Guidance (paper A eq. 26-36), vectorised over lidar points.

Decisions where the paper only names a quantity (docs/controller.md repeats them):

* Projection P_v onto the virtual plane at look-ahead s_v: for a lidar point o_j = (t_j, l_j) in
  the base frame (t forward, l left), the longitudinal coordinate is s_j = t_j and the signed
  lateral displacement is d_perp_j = l_j (orthographic: the lateral offset from the heading ray,
  the quantity that eq. 28 compares with r_f + r_obs).
* Activations (eq. 27): f_1 (left) and f_2 (right) are products of smooth steps of the bearing
  beta_j = atan2(l_j, t_j): a sector window (1 inside |beta| <= sector - ramp, 0 beyond sector), a
  smooth left/right split around beta = 0 (width ``center_ramp_deg``), so a point crossing the
  heading moves continuously from one side to the other, and a longitudinal window (1 up to s_v,
  0 beyond 2 s_v). f_2(beta) = f_1(-beta) exactly, so mirrored scenes give F_net = 0.
* Per-point influence (eq. 29) with its exponent capped: Psi_j = exp(min(k_p rho_j / (d_j^2 + eps),
  exp_cap)). Uncapped, a point near the heading ray reaches exp(9) and more, and any saturating
  aggregate of such numbers is equal on both sides of a wall dead ahead (F_net = 0 exactly: the
  robot drives into the wall). The cap keeps the asymmetric part of the scene visible.
* Aggregation: Psi_side = sum_j f_side,j Psi_j dbeta / (2 sector), with dbeta the beam spacing
  (rad): the mean influence over the forward sector's bearings. It does not scale with the number
  of beams, is dimensionless and bounded by exp(exp_cap) (the paper's "bounded").
* Gated target pull (``gate_nominal``, our addition): in eq. 35 the pull toward the target azimuth
  is multiplied by g = f(m_c; 0, s_v), a smooth step of the corridor margin (eq. 10): 0 when the
  corridor ahead is blocked, 1 when it is free for at least s_v. Without it, a target right behind
  an obstacle balances the bounded avoidance heading (delta_f -> delta_nom + (kappa_f/kappa_m)
  delta_oa = 0) and the robot creeps into the obstacle; with it, delta_f relaxes to
  (kappa_f/kappa_m) delta_oa while the way ahead is blocked. g = 1 recovers eq. 35.
* Sign convention: left = +y of the base = positive bearing. An obstacle on the left gives
  Psi_1 > Psi_2, hence F_net > 0 by eq. 33 as printed; since the robot must turn away (to the
  right, negative yaw), the corrective heading is delta_oa = -atan(F_net / s_v). Eq. 34 as printed
  has no minus sign; with the left-positive lateral axis of eq. 32 the sign is needed for
  "steers the robot away from the more threatened side", so we apply it and test it.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.config import VICGConfig


def g_smooth(x: Array) -> Array:
    """g(x) = exp(-1/x) for x > 0, else 0 (eq. 26); safe gradients at x <= 0."""
    xs = jnp.where(x > 0, x, 1.0)
    return jnp.where(x > 0, jnp.exp(-1.0 / xs), 0.0)


def smooth_step(x: Array, a: Array, b: Array) -> Array:
    """f(x; a, b) = g(x - a) / (g(x - a) + g(b - x + a)) (eq. 27): 0 for x <= a, 1 for x >= a + b."""
    ga = g_smooth(x - a)
    gb = g_smooth(b - x + a)
    return ga / (ga + gb)


def wrap(a: Array) -> Array:
    """Wrap an angle to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


@struct.dataclass
class VICGOutput:
    psi_left: Array  # Psi_1
    psi_right: Array  # Psi_2
    f_net: Array  # eq. 33
    delta_oa: Array  # eq. 34 (with the sign decision above)
    delta_filtered: Array  # eq. 35, the new filter state
    delta_nom: Array
    theta_ref: Array  # eq. 36


def activations(t: Array, l: Array, cfg: VICGConfig) -> tuple[Array, Array]:
    """Left and right activations f_1, f_2 of points at (t, l) in the base frame (eq. 27)."""
    beta = jnp.arctan2(l, t)
    sector = jnp.deg2rad(cfg.sector_deg)
    ramp = jnp.deg2rad(cfg.sector_ramp_deg)
    c = jnp.deg2rad(cfg.center_ramp_deg)
    window = 1.0 - smooth_step(jnp.abs(beta), sector - ramp, ramp)
    ahead = 1.0 - smooth_step(t, cfg.s_v, cfg.s_v)
    front = window * ahead * (t >= 0)
    left = smooth_step(beta, -c, 2 * c)
    right = smooth_step(-beta, -c, 2 * c)
    return front * left, front * right


def influences(points: Array, mask: Array, safety_radius: float, beam_spacing: float, cfg: VICGConfig):
    """Per-point repulsive influences Psi_j (eq. 29) and the bounded sides Psi_1, Psi_2."""
    t = jnp.where(mask, points[:, 0], -1.0)
    l = jnp.where(mask, points[:, 1], 0.0)
    f1, f2 = activations(t, l, cfg)
    rho = (safety_radius + cfg.obstacle_point_radius) - jnp.abs(l)  # eq. 28
    expo = jnp.minimum(cfg.k_p * rho / (l * l + cfg.eps), cfg.exp_cap)
    psi = jnp.exp(expo)  # eq. 29 without the activation
    psi = jnp.where(mask, psi, 0.0)
    norm = beam_spacing / (2.0 * jnp.deg2rad(cfg.sector_deg))
    psi_l = jnp.sum(f1 * psi) * norm
    psi_r = jnp.sum(f2 * psi) * norm
    return psi, psi_l, psi_r


def vicg_step(
    points: Array,
    mask: Array,
    theta: Array,
    theta_target: Array,
    delta_filtered: Array,
    dt: float,
    safety_radius: float,
    beam_spacing: float,
    cfg: VICGConfig,
    corridor_margin: Array | None = None,
) -> VICGOutput:
    """One VICG update: influences -> F_net (eq. 33) -> delta_oa (eq. 34) -> filter (eq. 35) ->
    theta_ref (eq. 36). ``points`` (B, 2) are lidar points in the base frame with ``mask`` (B,)."""
    _, psi_l, psi_r = influences(points, mask, safety_radius, beam_spacing, cfg)
    # U(d) = k_a d^2 / 2 - k_vic (Psi_1 - Psi_2) d (eq. 30-32); F_net = -dU/dd at d = 0 (eq. 33)
    f_net = cfg.k_vicg * (psi_l - psi_r)
    delta_oa = -jnp.arctan(f_net / cfg.s_v)
    delta_nom = wrap(theta_target - theta)
    gate = 1.0
    if cfg.gate_nominal and corridor_margin is not None:
        gate = smooth_step(corridor_margin, 0.0, cfg.s_v)
    new = (1.0 - cfg.kappa_m * dt) * delta_filtered + cfg.kappa_f * dt * delta_oa + gate * cfg.kappa_m * dt * delta_nom
    new = wrap(new)
    return VICGOutput(
        psi_left=psi_l,
        psi_right=psi_r,
        f_net=f_net,
        delta_oa=delta_oa,
        delta_filtered=new,
        delta_nom=delta_nom,
        theta_ref=wrap(theta + new),
    )


def target_azimuth(wRc: Array, centroid_normalized: Array) -> Array:
    """theta_t: azimuth in the base plane of the camera ray through the image centroid (eq. 35).

    ``centroid_normalized`` = (x, y) normalized coordinates of the feature centroid.
    """
    ray_c = jnp.array([centroid_normalized[0], centroid_normalized[1], 1.0], dtype=wRc.dtype)
    ray_w = wRc @ ray_c
    return jnp.arctan2(ray_w[1], ray_w[0])
