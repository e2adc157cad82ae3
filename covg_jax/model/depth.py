"""Online feature-depth estimate (paper A section II.A: "estimated online using an iterative
Broyden method").

For point k the pixel interaction matrix splits into a translational part, which scales with the
inverse depth rho_k = 1/Z_k, and a rotational part, which does not (eq. 5):

    s_dot_k = rho_k * T_k(s) v_c + R_k(s) omega_c,     T_k = diag(fx, fy) [[-1, 0, x], [0, -1, y]].

Over one sample, with the camera twist [v_c, omega_c] = J_C(x) u known from the applied input
(eq. 6), the secant condition is

    y_k := Delta s_k - dt R_k omega_c  =  rho_k a_k,      a_k := dt T_k v_c.

The estimator is Broyden's rank-one secant update of the translational Jacobian restricted to its
one free parameter per point:

    rho_k <- rho_k + g * a_k^T (y_k - rho_k a_k) / (a_k^T a_k + eps),

with gain g in (0, 1]. T_k and R_k are evaluated at the midpoint features (s_prev + s)/2, which
makes the secant second-order accurate in dt. Safeguards:

* no update where the translational flow ||a_k|| is below ``min_excitation`` pixels (pure rotation
  tells nothing about depth);
* no update for a point that is not visible in either sample or whose pixels are not finite
  (the estimate is held);
* rho is clipped to [1/z_max, 1/z_min], so Z stays positive and inside [z_min, z_max].

A moving target adds a feature-rate term that the robot does not know; the estimate is then biased
by it (the paper's hardware run moved the marker by hand, so the same holds there).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import camera
from covg_jax.config import DepthConfig


@struct.dataclass
class DepthEstimate:
    Z: Array  # (4,) current estimate
    updated: Array  # (4,) bool: which points were updated in the last call


def init_depth(cfg: DepthConfig, num_points: int = 4, dtype=jnp.float32) -> DepthEstimate:
    return DepthEstimate(Z=jnp.full((num_points,), cfg.z_init, dtype), updated=jnp.zeros(num_points, bool))


def _translational_rotational(K: camera.Intrinsics, s: Array) -> tuple[Array, Array]:
    """Per-point blocks T_k (N, 2, 3) and R_k (N, 2, 3) of the pixel interaction matrix."""
    x, y = camera.normalized(K, s)
    L = camera.interaction_matrix_normalized(x, y, jnp.ones_like(x))  # rho = 1: T at unit inverse depth
    scale = jnp.tile(jnp.stack([K.fx, K.fy]), x.shape[0])[:, None]
    L = (scale * L).reshape(-1, 2, 6)
    return L[:, :, :3], L[:, :, 3:]


def update_depth(
    est: DepthEstimate,
    cfg: DepthConfig,
    K: camera.Intrinsics,
    s_prev: Array,
    s: Array,
    twist: Array,
    dt: float,
    visible: Array | None = None,
) -> DepthEstimate:
    """One Broyden secant step from features ``s_prev`` -> ``s`` under camera ``twist`` (6,)
    applied for ``dt`` (see the module docstring)."""
    n = est.Z.shape[0]
    if visible is None:
        visible = jnp.ones(n, bool)
    finite = jnp.all(jnp.isfinite(s_prev.reshape(n, 2)), axis=1) & jnp.all(jnp.isfinite(s.reshape(n, 2)), axis=1)
    finite = finite & jnp.all(jnp.isfinite(twist))
    s_prev_safe = jnp.where(jnp.isfinite(s_prev), s_prev, 0.0)
    s_safe = jnp.where(jnp.isfinite(s), s, 0.0)
    twist_safe = jnp.where(jnp.isfinite(twist), twist, 0.0)
    T, R = _translational_rotational(K, 0.5 * (s_prev_safe + s_safe))
    a = dt * jnp.einsum("kij,j->ki", T, twist_safe[:3])
    y = (s_safe - s_prev_safe).reshape(n, 2) - dt * jnp.einsum("kij,j->ki", R, twist_safe[3:])
    rho = 1.0 / est.Z
    aa = jnp.sum(a * a, axis=1)
    step = jnp.sum(a * (y - rho[:, None] * a), axis=1) / (aa + 1e-12)
    excited = jnp.sqrt(aa) > cfg.min_excitation
    ok = excited & visible & finite
    rho_new = jnp.where(ok, rho + cfg.gain * step, rho)
    rho_new = jnp.clip(rho_new, 1.0 / cfg.z_max, 1.0 / cfg.z_min)
    return DepthEstimate(Z=1.0 / rho_new, updated=ok)
