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


def solve_spd(A: Array, b: Array) -> Array:
    """x = A^-1 b for a small SPD A (n x n, n static) by a Cholesky unrolled in elementwise ops: no
    LAPACK call (each costs ~10 us on CPU, more than the arithmetic of a 4 x 4 system)."""
    n = A.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        acc = A[j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(acc)
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def gauss_newton(q: Array, x: Array, s: Array, visible: Array, K: camera.Intrinsics, geom: kin.Geometry, cP_star: Array,
                 min_depth: float, iterations, damping: float = 1e-6, max_iterations: int | None = None) -> Array:
    """``iterations`` damped Gauss-Newton steps on the visible reprojection residuals (pixels).
    ``q`` may carry leading batch axes (several starts solved in one loop); ``iterations`` is then
    an array of the same leading shape (each start frozen after its own count) and the loop runs
    ``max_iterations`` (static) times."""
    wv = jnp.repeat(visible.astype(s.dtype), 2)
    eye = jnp.eye(4, dtype=s.dtype)

    def res(qq):
        return (predicted_pixels(qq, x, K, geom, cP_star, min_depth) - s) * wv

    def gn_step(qq):
        r = res(qq)
        J = jax.jacfwd(res)(qq)
        JtJ = J.T @ J
        lam = damping * (jnp.trace(JtJ) / 4.0 + 1.0)
        dq = -solve_spd(JtJ + lam * eye, J.T @ r)
        # trust region: at most 1 m and 0.3 rad per iteration
        scale = jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(dq[:2]), 1e-9))
        scale = jnp.minimum(scale, 0.3 / jnp.maximum(jnp.max(jnp.abs(dq[2:])), 1e-9))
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
