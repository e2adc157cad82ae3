"""Paper B model: point features (eq. B1), interaction matrix (eq. B4-B5), Euler model (eq. B6-B7),
a 3D free-flying camera simulator and bounded additive disturbances (eq. B10-B11).

Conventions: camera frame z along the optical axis, twist V = [T_x, T_y, T_z, w_x, w_y, w_z] of the
camera expressed in the camera frame (eq. B2: dP/dt = -Omega x P - T for a fixed point P).
Features are stacked s = [u1, v1, ..., u4, v4] (eq. B5); depths z = [z1, ..., z4].
Every function is pure jnp and dtype-generic (it follows the dtype of its array arguments).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array


# ------------------------------------------------------------------------------------------------
# features and interaction matrix


def project(cP: Array, lam) -> tuple[Array, Array]:
    """eq. B1: s = lambda/z [x, y] for points cP (n, 3) in the camera frame -> (s (2n,), z (n,))."""
    z = cP[:, 2]
    s = lam * cP[:, :2] / z[:, None]
    return s.reshape(-1), z


def interaction_point(u: Array, v: Array, z: Array, lam) -> Array:
    """eq. B4: the 2x6 interaction matrix L_s(u, v, z) of one feature (focal length lambda)."""
    zero = jnp.zeros_like(u)
    row_u = jnp.stack([-lam / z, zero, u / z, u * v / lam, -(lam**2 + u**2) / lam, v], axis=-1)
    row_v = jnp.stack([zero, -lam / z, v / z, (lam**2 + v**2) / lam, -u * v / lam, -u], axis=-1)
    return jnp.stack([row_u, row_v], axis=-2)


def interaction(s: Array, z: Array, lam) -> Array:
    """eq. B5: stacked interaction matrix L_s (2n, 6) for features s (2n,) and depths z (n,)."""
    uv = s.reshape(-1, 2)
    return interaction_point(uv[:, 0], uv[:, 1], z, lam).reshape(-1, 6)


def euler_step(s: Array, V: Array, z: Array, dt, lam) -> Array:
    """eq. B6: s_{k+1} = s_k + dt L(s_k, z) V_k (the nominal model f of eq. B7)."""
    return s + dt * interaction(s, z, lam) @ V


def model_depths(kind: str, z_true: Array, z_star) -> Array:
    """Depths used by the model L-hat of eq. B6: ``"constant"`` z = z* for every feature, ``"known"``
    the measured depths z_k (held over the prediction horizon; see docs/paper_b.md)."""
    if kind == "constant":
        return jnp.full_like(z_true, z_star)
    if kind == "known":
        return z_true
    raise ValueError(f"z_model: unknown variant {kind!r}; expected 'constant' or 'known'")


def rollout(s0: Array, Vs: Array, z: Array, dt, lam) -> Array:
    """Predicted features s(k+j|k), j = 1..N, of the nominal model (eq. B7) under Vs (N, 6)."""

    def step(s, V):
        s1 = euler_step(s, V, z, dt, lam)
        return s1, s1

    return jax.lax.scan(step, s0, Vs)[1]


# ------------------------------------------------------------------------------------------------
# SE(3)


def hat(w: Array) -> Array:
    """Skew-symmetric matrix of w (3,)."""
    z = jnp.zeros_like(w[0])
    return jnp.stack(
        [jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])]
    )


def se3_exp(xi: Array) -> tuple[Array, Array]:
    """Exact exponential of the body twist xi = [rho, phi] (6,): (R (3,3), t (3,)).

    R = I + a W + b W^2, t = (I + b W + c W^2) rho with a = sin(th)/th, b = (1 - cos th)/th^2,
    c = (th - sin th)/th^3; Taylor series below th = 1e-4 (th = |phi|)."""
    rho, phi = xi[:3], xi[3:]
    th2 = jnp.dot(phi, phi)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    c = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2s * th))
    W = hat(phi)
    W2 = W @ W
    eye = jnp.eye(3, dtype=xi.dtype)
    return eye + a * W + b * W2, (eye + b * W + c * W2) @ rho


def rot_to_rpy(R: Array) -> Array:
    """Roll-pitch-yaw (x-y-z fixed axes, R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    roll = jnp.arctan2(R[2, 1], R[2, 2])
    pitch = jnp.arcsin(jnp.clip(-R[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(R[1, 0], R[0, 0])
    return jnp.stack([roll, pitch, yaw])


def rotvec_to_rot(r: Array) -> Array:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    return se3_exp(jnp.concatenate([jnp.zeros_like(r), r]))[0]


# ------------------------------------------------------------------------------------------------
# 3D ground truth: free-flying camera, fixed target


@struct.dataclass
class CameraState:
    """Ground truth: camera pose in the target (world) frame, wRc and wtc, and the target points wP
    (n, 3).  The points move only under the ``"features"`` disturbance (eq. B11)."""

    wRc: Array
    wtc: Array
    wP: Array


def camera_points(state: CameraState) -> Array:
    """Target points in the camera frame, cP = wRc^T (wP - wtc), shape (n, 3)."""
    return (state.wP - state.wtc) @ state.wRc


def observe(state: CameraState, lam) -> tuple[Array, Array]:
    """True features and depths (eq. B1) of the current ground-truth state."""
    return project(camera_points(state), lam)


def move_camera(state: CameraState, V: Array, dt) -> CameraState:
    """Integrate the camera pose under the body twist V held for dt: wMc <- wMc exp(dt V^)."""
    dR, dtr = se3_exp(dt * V)
    return state.replace(wRc=state.wRc @ dR, wtc=state.wtc + state.wRc @ dtr)


def sim_step(state: CameraState, V: Array, w: Array, dt, lam, disturbance: str):
    """One sample of the true system (eq. B10) with the disturbance w.

    ``"twist"`` (ours, default): w (6,) is a disturbance twist acting on the camera over the sample
    (wind/current on a free-flying vehicle); the camera moves by exp(dt (V + w)) and the target stays
    rigid.  ``"features"`` (eq. B10-B11 literally): w (2n,) is added to the features, realised by
    displacing each point in the camera frame by (dx, dy, dz) = (w_u z/lambda, w_v z/lambda, 0), so
    that s_{k+1} = f_true(s_k, V_k) + w exactly.
    Returns (state', (s', z'))."""
    if disturbance == "twist":
        state = move_camera(state, V + w, dt)
    elif disturbance == "features":
        state = move_camera(state, V, dt)
        cP = camera_points(state)
        z = cP[:, 2]
        dP = jnp.stack([w[0::2] * z / lam, w[1::2] * z / lam, jnp.zeros_like(z)], axis=-1)
        state = state.replace(wP=state.wP + dP @ state.wRc.T)
    else:
        raise ValueError(f"disturbance: unknown model {disturbance!r}; expected 'twist' or 'features'")
    return state, observe(state, lam)


def scale_twist_disturbance(state: CameraState, V: Array, w_dir: Array, xi_norm, dt, lam, iters: int = 3):
    """Scale the direction w_dir (6,) so that the feature displacement it causes over one sample,
    s(exp(dt (V + w))) - s(exp(dt V)), has Euclidean norm xi_norm (eq. B10 with |xi_k| = xi_norm).
    First-order guess from L (eq. B5), then `iters` secant-style corrections on the exact map."""
    s_nom, _ = observe(move_camera(state, V, dt), lam)
    s0, z0 = observe(state, lam)
    g = dt * interaction(s0, z0, lam) @ w_dir
    alpha = xi_norm / jnp.maximum(jnp.linalg.norm(g), jnp.finfo(g.dtype).tiny)
    for _ in range(iters):
        s_w, _ = observe(move_camera(state, V + alpha * w_dir, dt), lam)
        got = jnp.linalg.norm(s_w - s_nom)
        alpha = alpha * xi_norm / jnp.maximum(got, jnp.finfo(g.dtype).tiny)
    return alpha * w_dir


def sample_directions(key: Array, steps: int, dim: int, dtype) -> Array:
    """`steps` directions uniform on the unit sphere of R^dim (the disturbances of eq. B10 are drawn
    with |xi_k| equal to the bound: the largest magnitude the bound allows, in a random direction)."""
    g = jax.random.normal(key, (steps, dim), dtype)
    return g / jnp.linalg.norm(g, axis=-1, keepdims=True)


def target_points(edge, dtype=jnp.float64) -> Array:
    """The square target (plane z = 0 of the target frame), ordered like s* of paper B:
    (-,-), (+,-), (-,+), (+,+)."""
    h = 0.5 * edge
    return jnp.asarray([[-h, -h, 0.0], [h, -h, 0.0], [-h, h, 0.0], [h, h, 0.0]], dtype)
