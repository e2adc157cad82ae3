"""Classical IBVS (Chaumette & Hutchinson), the first baseline of paper A section IV.A.

    e = s - s*                                   (normalised image coordinates, eq. 3)
    v_c = -lambda (L^T L + mu I)^{-1} L^T e      (damped pseudo-inverse of L, eq. 5)
    u   = (J_C^T J_C + mu_b I)^{-1} J_C^T v_c    (camera twist -> [v, omega, psi_dot, phi_dot], eq. 6)

then saturated to the rate and box limits (eq. 2). For a free-flying camera (J_C = I) with the
true depth, e_dot = -lambda e: the error decays exponentially (tests/test_baselines.py).

Depth in L (``controller.ibvs.depth``): ``desired`` (Z*, the classical constant-depth choice),
``constant`` (``z_const``) or ``estimated`` (the Broyden estimate of ``depth.py``). Rows of
features that are not visible are dropped (zero weight). No obstacle term: the lidar is ignored.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from covg_jax.model import camera
from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.config import Config
from covg_jax.control.baselines import common


def damped_pinv_solve(M: Array, b: Array, damping: float) -> Array:
    """``(M^T M + damping I)^{-1} M^T b`` (the damped least-squares solution of M x = b)."""
    n = M.shape[1]
    return jnp.linalg.solve(M.T @ M + damping * jnp.eye(n, dtype=M.dtype), M.T @ b)


def ibvs_twist(x: Array, y: Array, Z: Array, e: Array, gain: float, damping: float, weights: Array | None = None) -> Array:
    """Camera twist ``v_c = -gain L^+ e`` from normalised features (x, y), depths Z and the
    normalised error ``e`` (8,). ``weights`` (8,) in [0, 1] mask rows (invisible features)."""
    L = camera.interaction_matrix_normalized(x, y, Z)
    if weights is not None:
        L = weights[:, None] * L
        e = weights * e
    return -gain * damped_pinv_solve(L, e, damping)


def depth_for_law(est_Z: Array, Z_star: Array | None, mode: str, z_const: float) -> Array:
    if mode == "estimated":
        return est_Z
    if mode == "desired" and Z_star is not None:
        return Z_star
    return jnp.full_like(est_Z, z_const)


def init(cfg: Config, params, obs=None, dtype=jnp.float32) -> common.BaselineState:
    return common.init_state(cfg, params, obs, dtype)


def step(cfg: Config, params, bstate: common.BaselineState, obs: ctl.Observation, s_star: Array, Z_star: Array | None = None, system=None):
    """One classical-IBVS step (same interface as ``controller.step``)."""
    del params
    c = cfg.controller.ibvs
    dtype = obs.s.dtype
    K, geom, limits = common.models(cfg, dtype, system)
    san = common.sanitise(bstate, obs)
    est = common.update_depth(cfg, K, geom, bstate, san)
    Z = depth_for_law(est.Z, Z_star, c.depth, c.z_const)
    x, y = camera.normalized(K, san.s)
    xs, ys = camera.normalized(K, s_star)
    e = jnp.stack([x - xs, y - ys], axis=1).reshape(-1)
    wts = jnp.repeat(san.visible.astype(dtype), 2)
    v_c = ibvs_twist(x, y, Z, e, c.gain, c.damping, wts)
    J = kin.camera_jacobian(san.x, geom)
    u = common.actuate(cfg, bstate, damped_pinv_solve(J, v_c, c.base_damping), limits, san.any_visible)
    fb = ~san.any_visible | ~san.state_ok
    info = common.info(cfg, dtype, fallback=fb, flags=common.flags(san, False, fb), depth=est.Z,
                       stage_cost=jnp.sum((san.s - s_star) ** 2) / cfg.controller.pixel_scale**2)
    return u, common.advance(bstate, san, est, u), info
