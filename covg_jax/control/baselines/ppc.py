"""Vision-centric prescribed-performance IBVS (paper A ref. [21]; Bechlioulis, Heshmati-alamdari,
Karras, Kyriakopoulos, "Robust image-based visual servoing with prescribed performance under
field of view constraints"), the second baseline of paper A section IV.A.

Each image-error coordinate e_j = s_j - s*_j (pixels) is kept inside a performance funnel whose
bounds are the image limits, so that staying in the funnel keeps the feature in the FOV:

    -M_lo,j rho(t) < e_j(t) < M_up,j rho(t),   rho(t) = (rho_0 - rho_inf) exp(-l t) + rho_inf,
    M_lo,j = s*_j - s_min,   M_up,j = s_max - s*_j   (s_min, s_max: the FOV box of eq. 40),

with rho_0 = 1 (the funnel starts at the image border). The error transformation

    xi_j = e_j / rho(t),   eps_j = ln((1 + xi_j / M_lo,j) / (1 - xi_j / M_up,j))

maps the funnel onto the real line; the control law drives eps to zero:

    u = -k A_hat^+ diag(d eps_j / d e_j) eps,   d eps_j / d e_j = (1/rho) (1/(M_lo,j + xi_j) + 1/(M_up,j - xi_j)),

evaluated in normalised image units (e / f), where it is scale-free, with a damped pseudo-inverse.

Decision (discretisation): ref. [21]'s law has a linearised gain k J0^2 at e = 0, with
J0 = (1/rho)(1/M_lo + 1/M_up), which grows as 1/rho^2 while the funnel closes (x400 for
rho_inf = 0.05): sampled at 20-50 Hz it diverges (tests/test_baselines.py first showed this). We
use the time-varying gain k / J0^2 instead, i.e. s_dot = -(k / J0^2) J eps: positive and bounded,
so the funnel argument of [21] (J eps -> infinity at the funnel's edge) still holds, and the
linearised gain at e = 0 is k at every rho.

with A_hat = L(s, Z_hat) J_C the robot's feature Jacobian at a *constant* depth guess Z_hat (the
method needs no depth estimate: its robustness covers the depth error). Decision: xi is clipped to
(-clip M_lo, clip M_up) before the log so the input stays finite when a feature leaves its funnel
(the method's guarantee is lost then; tests check the funnel is kept on the unconstrained camera).
No obstacle term. rho and the funnel bounds are in pixels; the law is scale-free in them.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.config import Config
from covg_jax.control.baselines import common
from covg_jax.control.baselines.ibvs import damped_pinv_solve


def funnel(t: Array, rho_inf: float, decay: float, rho_0: float = 1.0) -> Array:
    """rho(t) = (rho_0 - rho_inf) exp(-l t) + rho_inf (ref. [21])."""
    return (rho_0 - rho_inf) * jnp.exp(-decay * t) + rho_inf


def funnel_bounds(cfg: Config, s_star: Array) -> tuple[Array, Array]:
    """(M_lo, M_up) (8,), pixels: the distances from s* to the FOV box (eq. 40)."""
    b = cfg.camera.border_px
    smax = jnp.tile(jnp.asarray([cfg.camera.width - b, cfg.camera.height - b], s_star.dtype), 4)
    smin = jnp.full((8,), b, s_star.dtype)
    return s_star - smin, smax - s_star


def transformed_error(e: Array, rho: Array, M_lo: Array, M_up: Array, clip: float = 0.999) -> tuple[Array, Array]:
    """eps = ln((1 + xi/M_lo)/(1 - xi/M_up)) with xi = e/rho, and d eps / d e (both (8,))."""
    xi = jnp.clip(e / rho, -clip * M_lo, clip * M_up)
    eps = jnp.log1p(xi / M_lo) - jnp.log1p(-xi / M_up)
    deps = (1.0 / rho) * (1.0 / (M_lo + xi) + 1.0 / (M_up - xi))
    return eps, deps


def ppc_rate(eps: Array, deps: Array, deps0: Array, gain: float) -> Array:
    """Desired feature rate s_dot_d = -(k / J0^2) diag(d eps/d e) eps (units of 1/deps, per s).

    ``deps0`` = J0 = d eps / d e at e = 0 = (1/rho)(1/M_lo + 1/M_up). The positive, bounded factor
    1/J0^2 makes the law's linearised gain at e = 0 exactly ``k`` whatever rho(t) (see the module
    docstring), while J eps still grows without bound at the funnel's edge."""
    return -gain * deps * eps / deps0**2


def init(cfg: Config, params, obs=None, dtype=jnp.float32) -> common.BaselineState:
    return common.init_state(cfg, params, obs, dtype)


def step(cfg: Config, params, bstate: common.BaselineState, obs: ctl.Observation, s_star: Array, Z_star: Array | None = None, system=None):
    """One prescribed-performance IBVS step (same interface as ``controller.step``)."""
    del params
    c = cfg.controller.ppc
    dtype = obs.s.dtype
    K, geom, limits = common.models(cfg, dtype, system)
    san = common.sanitise(bstate, obs)
    t = bstate.step.astype(dtype) * cfg.sim.dt
    rho = funnel(t, c.rho_inf, c.decay)
    M_lo, M_up = funnel_bounds(cfg, s_star)
    e = san.s - s_star
    eps, deps = transformed_error(e, rho, M_lo, M_up, c.clip)
    if c.z_hat > 0 or Z_star is None:
        Z_hat = jnp.full((4,), c.z_hat if c.z_hat > 0 else cfg.controller.depth.z_init, dtype)
    else:
        Z_hat = Z_star
    A = kin.feature_jacobian(K, san.x, geom, san.s, Z_hat)
    # the law in normalised image units (pixels / f): eps is scale-free, d eps / d e_n = f d eps / d e
    scale = jnp.tile(jnp.stack([K.fx, K.fy]), 4)
    wts = jnp.repeat(san.visible.astype(dtype), 2)
    _, deps0 = transformed_error(jnp.zeros_like(e), rho, M_lo, M_up, c.clip)
    s_dot_n = ppc_rate(eps, deps * scale, deps0 * scale, c.gain)
    A_n = wts[:, None] * A / scale[:, None]
    u = common.actuate(cfg, bstate, damped_pinv_solve(A_n, wts * s_dot_n, c.damping), limits, san.any_visible)
    fb = ~san.any_visible | ~san.state_ok
    inside = jnp.all((e > -M_lo * rho) & (e < M_up * rho))
    info = common.info(cfg, dtype, fallback=fb, flags=common.flags(san, False, fb), kappa=rho,
                       margins=jnp.stack([inside.astype(dtype), jnp.max(jnp.abs(eps)), rho, t]),
                       stage_cost=jnp.sum(eps**2))
    return u, common.advance(bstate, san, bstate.depth, u), info
