"""Base + pan-tilt kinematics: camera pose, camera Jacobian J_C (eq. 6), A = L J_C (eq. 7),
and one integration step of the unicycle base and the gimbal (eq. 1, 2, 8).

Frames (ViSP-style names, ``aMb`` = pose of frame b in frame a, 4x4 homogeneous):

* w: world, z up.
* b: base, origin on the ground under the base centre, x forward, y left, z up.
  ``wMb = Trans(x, y, 0) Rot_z(theta)``.
* p: pan, ``bMp = Trans(pan_offset) Rot_z(psi)``: pan is a rotation about the base z axis.
* t: tilt, ``pMt = Trans(tilt_offset) Rot_y(phi)``: tilt about the panned y axis (pointing left).
  **Sign**: by the right-hand rule about +y (left), phi > 0 turns the optical axis *down*;
  phi < 0 looks up.
* c: camera optical frame, ``tMc = Trans(camera_offset) R_opt`` with R_opt mapping the optical
  axes to the tilt frame: c_z = t_x (forward), c_x = -t_y (right), c_y = -t_z (down).

At psi = phi = 0 the camera looks along the base x axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import camera
from covg_jax.config import RobotConfig

# c_x = -t_y, c_y = -t_z, c_z = t_x: columns are the camera axes expressed in the tilt frame.
R_OPT = jnp.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@struct.dataclass
class Geometry:
    """Mount offsets (m) of the pan-tilt chain, as a pytree."""

    pan_offset: Array  # (3,) pan origin in b
    tilt_offset: Array  # (3,) tilt origin in p
    camera_offset: Array  # (3,) optical centre in t

    @classmethod
    def from_config(cls, cfg: RobotConfig, dtype=jnp.float32) -> "Geometry":
        a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        return cls(a(cfg.pan_offset), a(cfg.tilt_offset), a(cfg.camera_offset))


@struct.dataclass
class Limits:
    """Box limits on inputs (eq. 2) and gimbal angles, and input rate limits (per second)."""

    u_min: Array  # (4,) [v, omega, psi_dot, phi_dot]
    u_max: Array  # (4,)
    du_max: Array  # (4,) largest |u_k - u_{k-1}| / dt
    angle_min: Array  # (2,) [psi, phi]
    angle_max: Array  # (2,)

    @classmethod
    def from_config(cls, cfg: RobotConfig, dtype=jnp.float32) -> "Limits":
        a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        return cls(
            u_min=a([cfg.v_min, -cfg.omega_max, -cfg.pan_rate_max, -cfg.tilt_rate_max]),
            u_max=a([cfg.v_max, cfg.omega_max, cfg.pan_rate_max, cfg.tilt_rate_max]),
            du_max=a(cfg.accel_max),
            angle_min=a([cfg.pan_min, cfg.tilt_min]),
            angle_max=a([cfg.pan_max, cfg.tilt_max]),
        )


def rot_z(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.array([[c, -s, z], [s, c, z], [z, z, o]])


def rot_y(a: Array) -> Array:
    c, s = jnp.cos(a), jnp.sin(a)
    o, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.array([[c, z, s], [z, o, z], [-s, z, c]])


def homogeneous(R: Array, t: Array) -> Array:
    top = jnp.concatenate([R, t[:, None]], axis=1)
    bottom = jnp.array([[0.0, 0.0, 0.0, 1.0]], dtype=top.dtype)
    return jnp.concatenate([top, bottom], axis=0)


def inverse_pose(aMb: Array) -> Array:
    R, t = aMb[:3, :3], aMb[:3, 3]
    return homogeneous(R.T, -R.T @ t)


@struct.dataclass
class Chain:
    """All frames of the chain for one state: ``wMb``, ``wMp``, ``wMt``, ``wMc``."""

    wMb: Array
    wMp: Array
    wMt: Array
    wMc: Array


def frame_chain(state: Array, geom: Geometry) -> Chain:
    """Compose ``wMc = wMb @ bMp @ pMt @ tMc`` for state [x, y, theta, psi, phi] (eq. 1)."""
    x, y, th, psi, phi = state[0], state[1], state[2], state[3], state[4]
    zero = jnp.zeros_like(x)
    wMb = homogeneous(rot_z(th), jnp.stack([x, y, zero]))
    bMp = homogeneous(rot_z(psi), geom.pan_offset)
    pMt = homogeneous(rot_y(phi), geom.tilt_offset)
    tMc = homogeneous(R_OPT.astype(wMb.dtype), geom.camera_offset)
    wMp = wMb @ bMp
    wMt = wMp @ pMt
    return Chain(wMb=wMb, wMp=wMp, wMt=wMt, wMc=wMt @ tMc)


def camera_pose(state: Array, geom: Geometry) -> Array:
    """``wMc``, the camera pose in the world frame."""
    return frame_chain(state, geom).wMc


def points_in_camera(state: Array, geom: Geometry, wP: Array) -> Array:
    """World points ``wP`` (3, N) expressed in the camera frame: ``cP = cMw wP``."""
    wMc = camera_pose(state, geom)
    R, t = wMc[:3, :3], wMc[:3, 3]
    return R.T @ (wP - t[:, None])


def camera_jacobian(state: Array, geom: Geometry) -> Array:
    """Analytic J_C(x) (6, 4): camera twist [v_c; omega_c] in the camera frame = J_C u (eq. 6).

    With p_c the optical centre and every axis in the world frame, the columns are
      v        -> (wRc^T [cos th, sin th, 0],         0)
      omega    -> (wRc^T (z x (p_c - p_b)),           wRc^T z)
      psi_dot  -> (wRc^T (z x (p_c - p_p)),           wRc^T z)
      phi_dot  -> (wRc^T (y_t x (p_c - p_t)),         wRc^T y_t)
    where z is the world (= base = pan) vertical axis, y_t the tilt axis (the tilt frame's y axis),
    and p_b, p_p, p_t the origins of the base, pan and tilt frames. The offset terms (p_c - p_*)
    are the ones published pan-tilt Jacobians are known to drop.
    """
    ch = frame_chain(state, geom)
    wRc = ch.wMc[:3, :3]
    p_c = ch.wMc[:3, 3]
    th = state[2]
    ez = jnp.array([0.0, 0.0, 1.0], dtype=wRc.dtype)
    y_t = ch.wMt[:3, 1]
    zero3 = jnp.zeros(3, dtype=wRc.dtype)
    lin = jnp.stack(
        [
            jnp.stack([jnp.cos(th), jnp.sin(th), jnp.zeros_like(th)]),
            jnp.cross(ez, p_c - ch.wMb[:3, 3]),
            jnp.cross(ez, p_c - ch.wMp[:3, 3]),
            jnp.cross(y_t, p_c - ch.wMt[:3, 3]),
        ],
        axis=1,
    )
    ang = jnp.stack([zero3, ez, ez, y_t], axis=1)
    return jnp.concatenate([wRc.T @ lin, wRc.T @ ang], axis=0)


def feature_jacobian(K: camera.Intrinsics, state: Array, geom: Geometry, s: Array, Z: Array) -> Array:
    """A(x, s, Z) = L(s, Z) J_C(x), shape (8, 4), so that s_dot = A u (eq. 7, 13)."""
    return camera.interaction_matrix(K, s, Z) @ camera_jacobian(state, geom)


def target_feature_rate(K: camera.Intrinsics, state: Array, geom: Geometry, s: Array, Z: Array, wV: Array) -> Array:
    """Extra feature velocity of a target translating with world velocity ``wV`` (3,)."""
    wRc = camera_pose(state, geom)[:3, :3]
    cV = jnp.broadcast_to((wRc.T @ wV)[:, None], (3, Z.shape[0]))
    return camera.point_motion_term(K, s, Z, cV)


def saturate_input(u: Array, u_prev: Array, limits: Limits, dt: float) -> Array:
    """Clip an input to its rate limits around ``u_prev`` and then to its box (eq. 2)."""
    step = limits.du_max * dt
    u = jnp.clip(u, u_prev - step, u_prev + step)
    return jnp.clip(u, limits.u_min, limits.u_max)


def integrate(state: Array, u: Array, dt: float, limits: Limits) -> Array:
    """One step of the unicycle base (eq. 8, exact for constant v, omega) and the gimbal.

    x += v dt cos(th + w dt/2) sinc(w dt/2), likewise y; theta += w dt (not wrapped, so that
    heading stays continuous); gimbal angles integrate their rates and are clipped to their box.
    The input is assumed already saturated (:func:`saturate_input`).
    """
    v, w = u[0], u[1]
    half = 0.5 * w * dt
    chord = v * dt * jnp.sinc(half / jnp.pi)
    th_mid = state[2] + half
    angles = jnp.clip(state[3:5] + u[2:4] * dt, limits.angle_min, limits.angle_max)
    return jnp.concatenate(
        [jnp.stack([state[0] + chord * jnp.cos(th_mid), state[1] + chord * jnp.sin(th_mid), state[2] + w * dt]), angles]
    )


def pointing_angles(base_pose: Array, wP_target: Array, geom: Geometry, iterations: int = 12) -> Array:
    """Pan and tilt [psi, phi] that put the world point ``wP_target`` (3,) on the optical axis,
    for a base pose [x, y, theta]; Gauss-Newton on the normalized coordinates, offsets included."""
    ang0 = jnp.zeros(2, dtype=base_pose.dtype)

    def residual(ang):
        cp = points_in_camera(jnp.concatenate([base_pose, ang]), geom, wP_target[:, None])[:, 0]
        return cp[:2] / jnp.maximum(cp[2], 1e-3)

    # initial guess ignoring offsets
    d = wP_target - jnp.concatenate([base_pose[:2], geom.pan_offset[2:3]])
    psi0 = jnp.arctan2(d[1], d[0]) - base_pose[2]
    psi0 = jnp.arctan2(jnp.sin(psi0), jnp.cos(psi0))
    phi0 = -jnp.arctan2(d[2], jnp.linalg.norm(d[:2]))
    ang0 = jnp.stack([psi0, phi0]).astype(base_pose.dtype)

    def body(_, ang):
        r = residual(ang)
        J = jax.jacfwd(residual)(ang)
        return ang - jnp.linalg.solve(J + 1e-9 * jnp.eye(2, dtype=J.dtype), r)

    return jax.lax.fori_loop(0, iterations, body, ang0)
