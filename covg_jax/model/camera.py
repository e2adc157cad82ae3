"""Pinhole camera: projection (eq. 3-4) and the pixel interaction matrix (eq. 5).

Camera frame c: z along the optical axis, x right, y down. Features are stacked as
``s = [u1, v1, u2, v2, u3, v3, u4, v4]`` (eq. 4).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.config import CameraConfig


@struct.dataclass
class Intrinsics:
    """Camera intrinsics as a pytree (so a sweep may vary them, e.g. calibration error)."""

    fx: Array
    fy: Array
    cx: Array
    cy: Array
    width: Array
    height: Array

    @classmethod
    def from_config(cls, cfg: CameraConfig, dtype=jnp.float32) -> "Intrinsics":
        a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        return cls(a(cfg.fx), a(cfg.fy), a(cfg.cx), a(cfg.cy), a(cfg.width), a(cfg.height))


@struct.dataclass
class Projection:
    """Result of :func:`project`: pixels ``s`` (8,), depths ``Z`` (4,), ``visible`` mask (4,).

    A point is visible when it lies in front of the camera (Z > min_depth) and inside the image.
    For a point behind the camera the pixels are computed with the depth clamped to ``min_depth``
    (finite) and ``in_front`` is False; a point with a non-finite coordinate is projected to the
    principal point with both masks False. The pixels are therefore always finite: callers must
    use the masks (``visible``).
    """

    s: Array
    Z: Array
    in_front: Array
    in_image: Array

    @property
    def visible(self) -> Array:
        return self.in_front & self.in_image


def project(K: Intrinsics, cP: Array, min_depth: float = 0.05) -> Projection:
    """Project points ``cP`` (3, N) given in the camera frame to pixels (eq. 3)."""
    finite = jnp.all(jnp.isfinite(cP), axis=0)
    cP = jnp.where(finite[None], cP, jnp.array([0.0, 0.0, 1.0], cP.dtype)[:, None])
    X, Y, Z = cP[0], cP[1], cP[2]
    in_front = (Z > min_depth) & finite
    Zs = jnp.where(in_front, Z, min_depth)
    u = K.fx * X / Zs + K.cx
    v = K.fy * Y / Zs + K.cy
    in_image = (u >= 0) & (u <= K.width) & (v >= 0) & (v <= K.height) & finite
    s = jnp.stack([u, v], axis=-1).reshape(-1)
    return Projection(s=s, Z=Z, in_front=in_front, in_image=in_image)


def normalized(K: Intrinsics, s: Array) -> tuple[Array, Array]:
    """Normalized image coordinates x = (u - cx)/fx, y = (v - cy)/fy of stacked pixels."""
    uv = s.reshape(-1, 2)
    return (uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy


def interaction_matrix_normalized(x: Array, y: Array, Z: Array) -> Array:
    """Standard point interaction matrix in normalized coordinates, stacked (2N, 6) (eq. 5).

    Row pair k: [[-1/Z, 0, x/Z, x*y, -(1+x^2), y], [0, -1/Z, y/Z, 1+y^2, -x*y, -x]], for a twist
    [V_x, V_y, V_z, Omega_x, Omega_y, Omega_z] of the camera expressed in the camera frame.
    """
    iz = 1.0 / Z
    zero = jnp.zeros_like(x)
    row_x = jnp.stack([-iz, zero, x * iz, x * y, -(1 + x * x), y], axis=-1)
    row_y = jnp.stack([zero, -iz, y * iz, 1 + y * y, -x * y, -x], axis=-1)
    return jnp.stack([row_x, row_y], axis=1).reshape(-1, 6)


def interaction_matrix(K: Intrinsics, s: Array, Z: Array) -> Array:
    """Pixel interaction matrix L_pix = diag(fx, fy) L_norm, shape (8, 6) for 4 points (eq. 5)."""
    x, y = normalized(K, s)
    L = interaction_matrix_normalized(x, y, Z)
    scale = jnp.tile(jnp.stack([K.fx, K.fy]), x.shape[0])
    return scale[:, None] * L


def interaction_matrix_variant(
    K: Intrinsics, s: Array, Z: Array, s_star: Array, Z_star: Array, variant: str = "current"
) -> Array:
    """The interaction-matrix variants of ViSP: ``current`` L(s, Z), ``desired`` L(s*, Z*) and
    ``mean`` (L + L*)/2. ``variant`` is static."""
    if variant == "current":
        return interaction_matrix(K, s, Z)
    if variant == "desired":
        return interaction_matrix(K, s_star, Z_star)
    if variant == "mean":
        return 0.5 * (interaction_matrix(K, s, Z) + interaction_matrix(K, s_star, Z_star))
    raise ValueError(f"camera.interaction: unknown variant {variant!r}; use current, desired or mean")


def point_motion_term(K: Intrinsics, s: Array, Z: Array, cV_points: Array) -> Array:
    """Feature velocity caused by the target's own motion (moving target, eq. 7 extra term).

    ``cV_points`` (3, N) is each point's velocity expressed in the camera frame. For a point
    moving with velocity V, d/dt of its normalized coordinates is (1/Z)[[1, 0, -x], [0, 1, -y]] V,
    which is minus the translational block of L applied to V.
    """
    x, y = normalized(K, s)
    iz = 1.0 / Z
    du = K.fx * iz * (cV_points[0] - x * cV_points[2])
    dv = K.fy * iz * (cV_points[1] - y * cV_points[2])
    return jnp.stack([du, dv], axis=-1).reshape(-1)
