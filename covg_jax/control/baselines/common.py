"""Pieces shared by the baselines: their state, observation sanitising, the StepInfo they fill."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.control import allocation, context
from covg_jax.model import depth
from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.config import Config


@struct.dataclass
class BaselineState:
    """Online state of a baseline (fields a method does not need stay at their initial value)."""

    depth: depth.DepthEstimate
    u_last: Array  # (4,)
    s_prev: Array  # (8,)
    visible_prev: Array  # (4,)
    state_prev: Array  # (5,)
    has_prev: Array  # bool
    plan: Array  # (H, 4) last plan (MPC-HC)
    plan_ok: Array  # bool
    step: Array  # int32; time t = step * dt (prescribed-performance funnels)


def init_state(cfg: Config, params, obs: ctl.Observation | None = None, dtype=jnp.float32) -> BaselineState:
    del params
    s0 = obs.s if obs is not None else jnp.zeros(8, dtype)
    x0 = obs.state if obs is not None else jnp.zeros(5, dtype)
    vis0 = obs.visible if obs is not None else jnp.zeros(4, bool)
    return BaselineState(
        depth=depth.init_depth(cfg.controller.depth, 4, dtype),
        u_last=jnp.zeros(4, dtype),
        s_prev=jnp.where(jnp.isfinite(s0), s0, 0.0).astype(dtype),
        visible_prev=vis0 & jnp.all(jnp.isfinite(s0.reshape(4, 2)), axis=1),
        state_prev=jnp.where(jnp.isfinite(x0), x0, 0.0).astype(dtype),
        has_prev=jnp.asarray(False),
        plan=jnp.zeros((cfg.controller.horizon, 4), dtype),
        plan_ok=jnp.asarray(False),
        step=jnp.zeros((), jnp.int32),
    )


def models(cfg: Config, dtype, system=None):
    """(intrinsics, mount geometry, input limits): of ``system`` (``model.system``, built once at
    the edge) or else of the config, in ``dtype``."""
    from covg_jax.model import system as system_mod

    sy = system_mod.of(cfg, dtype, system)
    return sy.K, sy.geom, sy.limits


def actuate(cfg: Config, bstate: BaselineState, u_cmd: Array, limits: kin.Limits, ok=True) -> Array:
    """The applied input: ``u_cmd`` (zero where not ``ok`` or not finite), saturated to the rate and
    box limits around the last input (eq. 2)."""
    u_cmd = jnp.where(ok & jnp.all(jnp.isfinite(u_cmd)), u_cmd, jnp.zeros_like(u_cmd))
    return kin.saturate_input(u_cmd, bstate.u_last, limits, cfg.sim.dt)


@struct.dataclass
class Sanitised:
    s: Array
    visible: Array
    x: Array
    finite_px: Array
    state_ok: Array
    any_visible: Array


def sanitise(bstate: BaselineState, obs: ctl.Observation) -> Sanitised:
    """Non-finite pixels -> not visible (last value kept); a non-finite state -> the last one."""
    uv = obs.s.reshape(4, 2)
    finite_px = jnp.all(jnp.isfinite(uv), axis=1)
    visible = obs.visible & finite_px
    s = jnp.where(jnp.repeat(finite_px, 2), obs.s, bstate.s_prev)
    state_ok = jnp.all(jnp.isfinite(obs.state))
    x = jnp.where(state_ok, obs.state, bstate.state_prev)
    return Sanitised(s=s, visible=visible, x=x, finite_px=finite_px, state_ok=state_ok, any_visible=jnp.any(visible))


def update_depth(cfg: Config, K, geom: kin.Geometry, bstate: BaselineState, san: Sanitised) -> depth.DepthEstimate:
    """The Broyden depth estimate of ``depth.py`` on (s_{k-1}, s_k) and the last input."""
    import jax

    twist = 0.5 * (kin.camera_jacobian(bstate.state_prev, geom) + kin.camera_jacobian(san.x, geom)) @ bstate.u_last
    return jax.lax.cond(
        bstate.has_prev,
        lambda: depth.update_depth(bstate.depth, cfg.controller.depth, K, bstate.s_prev, san.s, twist, cfg.sim.dt,
                                   san.visible & bstate.visible_prev),
        lambda: bstate.depth,
    )


def stop_and_track(cfg: Config, K, A: Array, s: Array, s_star: Array, visible: Array, any_visible: Array) -> Array:
    """Fallback input: base stopped, gimbal on the posture-priority rate u_g* (eq. 19)."""
    c = cfg.controller
    dtype = s.dtype
    w = allocation.feature_metric(K, s, visible, jnp.asarray(c.q_track, dtype), cfg.camera.border_px, c.border_band_px,
                                  c.border_gain, c.unreliable_weight)
    ppc = allocation.posture_priority(A, w, -c.gain_k * (s - s_star), c.lambda_g, c.lambda_b)
    return jnp.concatenate([jnp.zeros(2, dtype), jnp.where(any_visible, ppc.u_g, 0.0)])


def flags(san: Sanitised, qp_failed, fallback) -> Array:
    return (
        jnp.asarray(qp_failed).astype(jnp.int32) * ctl.FLAG_QP_FAILED
        + jnp.asarray(fallback).astype(jnp.int32) * ctl.FLAG_FALLBACK
        + jnp.any(~san.finite_px).astype(jnp.int32) * ctl.FLAG_BAD_PIXELS
        + (~san.state_ok).astype(jnp.int32) * ctl.FLAG_BAD_STATE
        + (~san.any_visible).astype(jnp.int32) * ctl.FLAG_NO_FEATURES
    )


def info(cfg: Config, dtype, **fields) -> ctl.StepInfo:
    """A StepInfo with the given fields and zeros (or the neutral value) elsewhere."""
    H = cfg.controller.horizon
    z = jnp.zeros((), dtype)
    base = dict(
        qp_status=jnp.zeros((), jnp.int32), qp_iterations=jnp.zeros((), jnp.int32), qp_violation=z,
        fallback=jnp.asarray(False), flags=jnp.zeros((), jnp.int32), kappa=jnp.ones((), dtype),
        margins=jnp.ones(4, dtype), theta_ref=z, delta_oa=z, f_net=z, d_min=jnp.asarray(cfg.lidar.max_range, dtype),
        m_c=jnp.asarray(cfg.lidar.max_range, dtype), td_delta=z, depth=jnp.zeros(4, dtype), stage_cost=z,
        plan=jnp.zeros((H, 4), dtype), v_ref=z, goal_xy=jnp.full((2,), jnp.nan, dtype), goal_v=jnp.zeros(2, dtype),
        schedule=ctl.schedule_array(context.neutral(dtype)), motion_residual=z,
    )
    base.update(fields)
    return ctl.StepInfo.of(H, dtype, **base)


def advance(bstate: BaselineState, san: Sanitised, est: depth.DepthEstimate, u: Array, **extra) -> BaselineState:
    return bstate.replace(
        depth=est, u_last=u, s_prev=san.s, visible_prev=san.visible, state_prev=san.x, has_prev=jnp.asarray(True),
        step=bstate.step + 1, **extra,
    )
