"""The goal base position from vision alone (no map): where the base must be to see s*.

The desired view fixes the target in the desired camera frame c*: P*_i = Z*_i K^-1 [s*_i; 1]
(eq. 4 with the desired depths). With a pan axis the desired view fixes the camera pose, i.e. the
base *position* and theta + psi, not theta (DESIGN.md): we write the goal as a *virtual* state
q = (gx, gy, yaw, phi) of a base whose heading is the camera's yaw (pan 0) and whose tilt is phi.
The target in that virtual base frame is bP_i(phi) = bMc(0, phi) P*_i, and in the world

    W_i(q) = Rz(yaw) bP_i(phi) + [gx, gy, 0].

Seen from the current (odometry) state x, W_i(q) must project to the current features s_i:
eq. 3 with cMw(x). :func:`estimate` solves these 8 equations for the 4 unknowns by damped
Gauss-Newton (visible features only), started from the previous estimate, or on the first step
from :func:`initial_guess` (depths from the apparent size, planar Procrustes). The goal for the real
base with heading theta is :func:`base_goal`: the pan origin must be where the virtual one is, so
g = [gx, gy] + (Rz(yaw) - Rz(theta)) pan_offset_xy (a circle of radius |pan_offset_xy| as theta
varies, every point of which sees s* with pan = yaw - theta).

The same solution gives the depths of the four points in the current camera (:func:`depths`), a
by-product that is exact where the 3D structure of s* is (no motion needed, unlike depth.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import camera, kinematics as kin
from covg_jax.model.numerics import safe_norm, solve_spd


@struct.dataclass
class GoalEstimate:
    q: Array  # (4,) virtual goal state [gx, gy, yaw, phi]
    residual_px: Array  # RMS reprojection residual over the visible features (px)
    ok: Array  # bool: a solution with residual below the acceptance threshold
    Z: Array  # (4,) depths of the target points in the current camera (m)


def target_in_desired_camera(K: camera.Intrinsics, s_star: Array, Z_star: Array) -> Array:
    """P*_i (3, 4): the target in the desired camera frame (eq. 4 inverted)."""
    x, y = camera.normalized(K, s_star)
    return jnp.stack([x * Z_star, y * Z_star, Z_star])


def virtual_state(q: Array) -> Array:
    return jnp.stack([q[0], q[1], q[2], jnp.zeros_like(q[0]), q[3]])


def world_target(q: Array, geom: kin.Geometry, cP_star: Array) -> Array:
    """W_i(q) (3, 4): the target where it must be for the virtual goal state q to see s*."""
    wMc = kin.camera_pose(virtual_state(q), geom)
    return wMc[:3, :3] @ cP_star + wMc[:3, 3:4]


def target_centroid_xy(q: Array, geom: kin.Geometry, cP_star: Array) -> Array:
    """The xy (2,) of the centroid of W_i(q). Rotating q about the vertical through it leaves it
    fixed, so its noise is the image centroid's and the scale's, not the target yaw's times the
    viewing distance that moves [gx, gy] (what the goal velocity is estimated from, D8)."""
    return jnp.mean(world_target(q, geom, cP_star)[:2], axis=1)


def predicted_pixels(q: Array, x: Array, K: camera.Intrinsics, geom: kin.Geometry, cP_star: Array, min_depth: float) -> Array:
    """Pixels (8,) of W_i(q) seen from the current state x."""
    cP = kin.points_in_camera(x, geom, world_target(q, geom, cP_star))
    return camera.project(K, cP, min_depth).s


def initial_guess(x: Array, s: Array, visible: Array, K: camera.Intrinsics, geom: kin.Geometry, cP_star: Array,
                  s_star: Array) -> Array:
    """A first q without iteration: depths from the apparent size (Z_i ~ Z*_i * size*/size, size =
    RMS spread of the visible features about their centroid), the target back-projected into the
    world, then the virtual goal's yaw and position by 2D Procrustes of the target's horizontal
    layout (tilt taken as the current one)."""
    w = visible.astype(s.dtype)
    nv = jnp.maximum(jnp.sum(w), 1.0)

    def spread(px):
        uv = px.reshape(4, 2)
        c = jnp.sum(uv * w[:, None], 0) / nv
        return jnp.sqrt(jnp.sum(w * jnp.sum((uv - c) ** 2, 1)) / nv + 1e-12)

    ratio = spread(s_star) / jnp.maximum(spread(s), 1e-6)
    Z = cP_star[2] * jnp.clip(ratio, 0.05, 20.0)
    xn, yn = camera.normalized(K, s)
    wMc = kin.camera_pose(x, geom)
    W = wMc[:3, :3] @ jnp.stack([xn * Z, yn * Z, Z]) + wMc[:3, 3:4]
    phi = x[4]
    bP = world_target(jnp.stack([jnp.zeros_like(phi), jnp.zeros_like(phi), jnp.zeros_like(phi), phi]), geom, cP_star)
    a, b = bP[:2], W[:2]  # virtual-base-frame and world xy of the target points
    ca = jnp.sum(a * w, 1, keepdims=True) / nv
    cb = jnp.sum(b * w, 1, keepdims=True) / nv
    a0, b0 = (a - ca) * w, (b - cb) * w
    num = jnp.sum(a0[0] * b0[1] - a0[1] * b0[0])
    den = jnp.sum(a0[0] * b0[0] + a0[1] * b0[1])
    # with the target's horizontal layout degenerate (a vertical panel seen edge-on), fall back to
    # the direction of the target from the camera
    yaw_procrustes = jnp.arctan2(num, den)
    yaw_ray = jnp.arctan2(cb[1, 0] - wMc[1, 3], cb[0, 0] - wMc[0, 3])
    yaw = jnp.where(jnp.abs(num) + jnp.abs(den) > 1e-6, yaw_procrustes, yaw_ray)
    R = kin.rot_z(yaw)[:2, :2]
    t = cb[:, 0] - R @ ca[:, 0]
    return jnp.stack([t[0], t[1], yaw, phi])


def residual_and_jacobian(q: Array, x: Array, s: Array, wv: Array, K: camera.Intrinsics, geom: kin.Geometry,
                          cP_star: Array, min_depth: float) -> tuple[Array, Array]:
    """The weighted reprojection residual r(q) = (predicted_pixels(q) - s) * wv (8,) and its
    analytic Jacobian dr/dq (8, 4) (what ``jax.jacfwd`` of the residual gives, to round-off;
    tests/test_goal_guidance.py). With Q_i = camera_offset + R_opt P*_i and o = pan_offset +
    tilt_offset, the virtual chain at pan 0 is bP_i(phi) = o + Ry(phi) Q_i and
    W_i = Rz(yaw) bP_i + [gx, gy, 0], so dW/dgx = e_x, dW/dgy = e_y, dW/dyaw = Rz'(yaw) bP_i,
    dW/dphi = Rz(yaw) Ry'(phi) Q_i; then cP = cRw (W - p_c) and the pinhole's quotient rule (eq. 3;
    a point behind ``min_depth`` keeps the clamped depth, as :func:`camera.project`). Forward-mode
    autodiff through the 4 x 4 pose chains cost 0.23 ms of the step's goal estimate."""
    dtype = s.dtype
    wMc = kin.camera_pose(x, geom)
    cRw, p_c = wMc[:3, :3].T, wMc[:3, 3]
    Q = geom.camera_offset[:, None] + kin.R_OPT.astype(dtype) @ cP_star  # (3, 4)
    o = geom.pan_offset + geom.tilt_offset
    gx, gy, yaw, phi = q[0], q[1], q[2], q[3]
    cy_, sy_ = jnp.cos(yaw), jnp.sin(yaw)
    cp_, sp_ = jnp.cos(phi), jnp.sin(phi)
    # bP = o + Ry(phi) Q, dbP/dphi = Ry'(phi) Q (rows: x, y, z)
    bx = o[0] + cp_ * Q[0] + sp_ * Q[2]
    by = o[1] + Q[1]
    bz = o[2] - sp_ * Q[0] + cp_ * Q[2]
    dbx = -sp_ * Q[0] + cp_ * Q[2]
    dbz = -cp_ * Q[0] - sp_ * Q[2]
    W = jnp.stack([cy_ * bx - sy_ * by + gx, sy_ * bx + cy_ * by + gy, bz])  # (3, 4)
    zero, one = jnp.zeros_like(bx), jnp.ones_like(bx)
    dW = jnp.stack([  # (4 unknowns, 3, 4 points)
        jnp.stack([one, zero, zero]),
        jnp.stack([zero, one, zero]),
        jnp.stack([-sy_ * bx - cy_ * by, cy_ * bx - sy_ * by, zero]),
        jnp.stack([cy_ * dbx, sy_ * dbx, dbz]),
    ])
    # products as broadcast sums: XLA fuses these, where a dot of a few elements became a library call
    cP = jnp.sum(cRw[:, :, None] * (W - p_c[:, None])[None], axis=1)  # (3, 4)
    dcP = jnp.sum(cRw[None, :, :, None] * dW[:, None], axis=2)  # (4, 3, 4)
    finite = jnp.all(jnp.isfinite(cP), axis=0)
    X = jnp.where(finite, cP[0], 0.0)
    Y = jnp.where(finite, cP[1], 0.0)
    Z = jnp.where(finite, cP[2], 1.0)
    front = (Z > min_depth) & finite
    Zs = jnp.where(front, Z, min_depth)
    iz = 1.0 / Zs
    u = K.fx * X * iz + K.cx
    v = K.fy * Y * iz + K.cy
    dZ = jnp.where(front, dcP[:, 2], 0.0)  # (4, 4)
    du = K.fx * (dcP[:, 0] - X * iz * dZ) * iz
    dv = K.fy * (dcP[:, 1] - Y * iz * dZ) * iz
    du, dv = jnp.where(finite, du, 0.0), jnp.where(finite, dv, 0.0)
    r = (jnp.stack([u, v], -1).reshape(-1) - s) * wv
    J = jnp.stack([du, dv], -1).reshape(4, -1).T * wv[:, None]  # (8, 4)
    return r, J


def gauss_newton(q: Array, x: Array, s: Array, visible: Array, K: camera.Intrinsics, geom: kin.Geometry, cP_star: Array,
                 min_depth: float, iterations, damping: float = 1e-6, max_iterations: int | None = None) -> Array:
    """``iterations`` damped Gauss-Newton steps on the visible reprojection residuals (pixels),
    with the analytic Jacobian of :func:`residual_and_jacobian`.
    ``q`` may carry leading batch axes (several starts solved in one loop); ``iterations`` is then
    an array of the same leading shape (each start frozen after its own count) and the loop runs
    ``max_iterations`` (static) times."""
    wv = jnp.repeat(visible.astype(s.dtype), 2)
    eye = jnp.eye(4, dtype=s.dtype)

    def gn_step(qq):
        r, J = residual_and_jacobian(qq, x, s, wv, K, geom, cP_star, min_depth)
        JtJ = jnp.sum(J[:, :, None] * J[:, None, :], axis=0)  # J^T J and J^T r as sums (fused, no dot call)
        lam = damping * (jnp.trace(JtJ) / 4.0 + 1.0)
        dq = -solve_spd(JtJ + lam * eye, jnp.sum(J * r[:, None], axis=0))
        # trust region: at most 1 m and 0.3 rad per iteration
        # |dq_xy| with a finite derivative at dq = 0 (a converged iterate: linalg.norm's is 0/0, a
        # NaN through every later step of a differentiated window); the same value
        scale = jnp.minimum(1.0, 1.0 / jnp.maximum(safe_norm(dq[:2]), 1e-9))
        # the larger of the two angle steps, as an elementwise maximum (reduce_max's derivative
        # divides by the number of ties); the same value
        dang = jnp.maximum(jnp.abs(dq[2]), jnp.abs(dq[3]))
        scale = jnp.minimum(scale, 0.3 / jnp.maximum(dang, 1e-9))
        qn = qq + scale * dq
        return jnp.where(jnp.all(jnp.isfinite(qn)), qn, qq)

    if q.ndim == 1:
        return jax.lax.fori_loop(0, iterations, lambda _, qq: gn_step(qq), q)
    step = gn_step
    for _ in range(q.ndim - 1):
        step = jax.vmap(step)
    its = jnp.asarray(iterations)

    def body(i, qq):
        return jnp.where((i < its)[..., None], step(qq), qq)

    return jax.lax.fori_loop(0, max_iterations, body, q)


def residual_px(q, x, s, visible, K, geom, cP_star, min_depth) -> Array:
    wv = jnp.repeat(visible.astype(s.dtype), 2)
    r = (predicted_pixels(q, x, K, geom, cP_star, min_depth) - s) * wv
    return jnp.sqrt(jnp.sum(r * r) / jnp.maximum(jnp.sum(wv), 1.0))


def estimate(q_prev: Array, have_prev: Array, x: Array, s: Array, visible: Array, K: camera.Intrinsics, geom: kin.Geometry,
             s_star: Array, Z_star: Array, min_depth: float, iterations: int = 3, init_iterations: int = 12,
             accept_px: float = 5.0) -> GoalEstimate:
    """The goal estimate at state ``x`` from the features ``s`` (see the module docstring): Gauss-
    Newton from ``q_prev`` when ``have_prev``, else from :func:`initial_guess` with more iterations
    (also taken when the warm start's residual is worse than the fresh one's). Needs >= 2 visible
    features (4 unknowns); ``ok`` is False otherwise or when the residual exceeds ``accept_px``."""
    cP_star = target_in_desired_camera(K, s_star, Z_star)
    q0 = initial_guess(x, s, visible, K, geom, cP_star, s_star)
    # the cold and the warm start in one loop (each frozen after its own count: one loop of
    # max(counts) iterations instead of two; the same iterates)
    starts = jnp.stack([q0, jnp.where(have_prev, q_prev, q0)])
    q_cold, q_warm = gauss_newton(starts, x, s, visible, K, geom, cP_star, min_depth, jnp.array([init_iterations, iterations]),
                                  max_iterations=max(init_iterations, iterations))
    r_cold = residual_px(q_cold, x, s, visible, K, geom, cP_star, min_depth)
    r_warm = residual_px(q_warm, x, s, visible, K, geom, cP_star, min_depth)
    use_warm = have_prev & (r_warm <= r_cold + 1e-3)
    q = jnp.where(use_warm, q_warm, q_cold)
    r = jnp.where(use_warm, r_warm, r_cold)
    enough = jnp.sum(visible) >= 2
    ok = enough & (r <= accept_px) & jnp.all(jnp.isfinite(q))
    q = jnp.where(ok, q, jnp.where(have_prev, q_prev, q0))
    return GoalEstimate(q=q, residual_px=r, ok=ok, Z=depths(q, x, geom, cP_star, min_depth))


def depths(q: Array, x: Array, geom: kin.Geometry, cP_star: Array, min_depth: float) -> Array:
    """Depths (4,) of the target points in the current camera implied by q."""
    cP = kin.points_in_camera(x, geom, world_target(q, geom, cP_star))
    return jnp.maximum(cP[2], min_depth)


def base_goal(q: Array, theta: Array, geom: kin.Geometry) -> Array:
    """The base position (2,) that sees s* with heading ``theta`` (and pan yaw - theta)."""
    off = geom.pan_offset[:2]
    return q[:2] + (kin.rot_z(q[2])[:2, :2] - kin.rot_z(theta)[:2, :2]) @ off
