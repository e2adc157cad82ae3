"""Control allocation by geometric decomposition in the feature space (paper A eq. 11-25).

Inputs split as u = [u_b; u_g] = [v, omega; psi_dot, phi_dot] and A = [A_b, A_g] (eq. 14).
The gimbal-achievable subspace S_g = range(A_g) and its W-orthogonal complement (eq. 15) split
the reference feature rate s_dot_ref = -K e (eq. 11) into a gimbal part P_g s_dot_ref and a
base part P_b s_dot_ref (eq. 16-18).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import camera
from covg_jax.model.numerics import solve_spd


def feature_metric(
    K: camera.Intrinsics,
    s: Array,
    visible: Array,
    q_track: Array,
    border_px: float,
    border_band_px: float,
    border_gain: float,
    unreliable_weight: float,
) -> Array:
    """The feature-space metric W = blkdiag(W_1..W_4) (eq. 12), returned as its diagonal (8,).

    Each 2x2 block is diagonal and the product of three documented factors (times Q_track):

    (i) pixel anisotropy: (f_bar / f_x)^2 on u and (f_bar / f_y)^2 on v with f_bar = sqrt(fx fy),
        so a pixel error weighs like the same angular error on both axes (identity if fx = fy);
    (ii) FOV proximity: 1 + border_gain * (1 - clip(dist / border_band_px, 0, 1))^2 per axis, where
        dist is the distance (px) from the feature to the nearer edge of the FOV box
        [border_px, size - border_px] on that axis (negative outside the box, then clipped);
    (iii) reliability: 1 for a visible feature, ``unreliable_weight`` for one that is not.

    Non-finite pixels count as not visible and get the neutral border factor.
    """
    uv = s.reshape(-1, 2)
    finite = jnp.all(jnp.isfinite(uv), axis=1)
    uv = jnp.where(jnp.isfinite(uv), uv, 0.0)
    fbar = jnp.sqrt(K.fx * K.fy)
    aniso = jnp.stack([(fbar / K.fx) ** 2, (fbar / K.fy) ** 2])
    size = jnp.stack([K.width, K.height])
    dist = jnp.minimum(uv - border_px, size - border_px - uv)
    closeness = 1.0 - jnp.clip(dist / border_band_px, 0.0, 1.0)
    border = 1.0 + border_gain * closeness**2
    border = jnp.where(finite[:, None], border, 1.0)
    reliable = jnp.where(visible & finite, 1.0, unreliable_weight)
    w = aniso[None, :] * border * reliable[:, None]
    return q_track * w.reshape(-1)


def damped_weighted_pinv(A: Array, w: Array, damping: float) -> Array:
    """(A^T W A + lambda^2 I)^{-1} A^T W for diagonal W = diag(w) (eq. 17, 19)."""
    AtW = A.T * w[None, :]
    G = AtW @ A + (damping**2) * jnp.eye(A.shape[1], dtype=A.dtype)
    return solve_spd(G, AtW)  # G is SPD (w > 0); a LAPACK LU per horizon step cost more than its arithmetic


def gimbal_projector(A_g: Array, w: Array, damping: float = 0.0) -> Array:
    """P_g = A_g (A_g^T W A_g + lambda_g^2 I)^{-1} A_g^T W (eq. 17); exact W-orthogonal projector
    onto range(A_g) when the damping is 0 and A_g has full column rank."""
    return A_g @ damped_weighted_pinv(A_g, w, damping)


@struct.dataclass
class PPCSolution:
    """Two-stage posture-priority control (eq. 19-21)."""

    u_g: Array  # (2,) eq. 19
    residual: Array  # (8,) r = s_dot_ref - A_g u_g = P_b s_dot_ref (eq. 20)
    u_b: Array  # (2,) eq. 21
    P_g: Array  # (8, 8)


def posture_priority(A: Array, w: Array, s_dot_ref: Array, lambda_g: float, lambda_b: float) -> PPCSolution:
    """Gimbal first by weighted least squares (eq. 19), the base on the residual (eq. 20-21)."""
    A_b, A_g = A[:, :2], A[:, 2:]
    pinv_g = damped_weighted_pinv(A_g, w, lambda_g)
    u_g = pinv_g @ s_dot_ref
    r = s_dot_ref - A_g @ u_g
    u_b = damped_weighted_pinv(A_b, w, lambda_b) @ r
    return PPCSolution(u_g=u_g, residual=r, u_b=u_b, P_g=A_g @ pinv_g)


def split_reference(P_g: Array, s_dot_ref: Array) -> tuple[Array, Array]:
    """(s_dot_g, s_dot_b) = (P_g s_dot_ref, (I - P_g) s_dot_ref) (eq. 18, 22)."""
    g = P_g @ s_dot_ref
    return g, s_dot_ref - g


def effective_weight(w: Array, P_g: Array, alpha: float) -> Array:
    """W_eff = W (alpha I + (1 - alpha) P_g) (eq. 25), symmetrised.

    For an exact projector W P_g = P_g^T W P_g, so W_eff = P_g^T W P_g + alpha P_b^T W P_b: weight
    1 on the gimbal subspace and alpha on the base subspace; alpha = 1 gives W (no projection).
    """
    n = w.shape[0]
    M = w[:, None] * (alpha * jnp.eye(n, dtype=P_g.dtype) + (1.0 - alpha) * P_g)
    return 0.5 * (M + M.T)


def projected_tracking_cost(A: Array, u: Array, w: Array, s_dot_g: Array, s_dot_b: Array, mu: float) -> Array:
    """One step of J_proj (eq. 23): ||A_g u_g - s_g||_W^2 + ||A_b u_b - s_b||_W^2 + mu <A_g u_g, A_b u_b>_W."""
    g = A[:, 2:] @ u[2:]
    b = A[:, :2] @ u[:2]
    return jnp.sum(w * (g - s_dot_g) ** 2) + jnp.sum(w * (b - s_dot_b) ** 2) + mu * jnp.sum(w * g * b)
