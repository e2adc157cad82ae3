"""What training minimises and reports: the closed-loop stage objective J of the risk-map stage,
the masked TD loss of the critic stage (eq. 47) and the validation figures of a batch of windows."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.config import Config
from covg_jax.control import adp
from covg_jax.learn.settings import TrainConfig


@struct.dataclass
class StepOut:
    """What a training window gives per step (leading axes: slots, steps)."""

    active: Array
    transition: adp.Transition
    td_valid: Array
    costs: Array  # (4,) track, clearance, fov, effort
    clearance: Array
    all_visible: Array
    rms_px: Array


def closed_loop_costs(cfg: Config, s: Array, s_star: Array, clearance: Array, u: Array, margin: float) -> Array:
    """The four terms of the stage objective J (module docstring), unweighted."""
    ps = cfg.controller.pixel_scale
    W, H, b = cfg.camera.width, cfg.camera.height, cfg.camera.border_px
    uv = s.reshape(4, 2)
    track = jnp.sum((s - s_star) ** 2) / ps**2
    clear = jax.nn.relu(margin - clearance) ** 2
    lo = jax.nn.relu(b - uv) ** 2
    hi = jax.nn.relu(uv - jnp.asarray([W - b, H - b], s.dtype)) ** 2
    fov = jnp.sum(lo + hi) / ps**2
    effort = u @ (jnp.asarray(cfg.controller.r, s.dtype) * u)
    return jnp.stack([track, clear, fov, effort])


def td_loss_masked(critic: adp.CriticParams, target: adp.CriticParams, tr: adp.Transition, mask: Array, gamma: float) -> Array:
    """Mean over valid transitions of ``1/2 delta^2``, ``delta = c + gamma V_bar(e', k') - V(e, k)``
    (eq. 47) with the target critic ``V_bar`` not differentiated."""
    k = jnp.clip(tr.kappa, 0.0, 1.0)
    kn = jnp.clip(tr.kappa_next, 0.0, 1.0)
    vt = jax.vmap(lambda e, kk: adp.value(target, e, kk))(tr.e_next, kn)
    v = jax.vmap(lambda e, kk: adp.value(critic, e, kk))(tr.e, k)
    d = jax.lax.stop_gradient(tr.cost + gamma * vt) - v
    m = mask.astype(d.dtype)
    d = jnp.where(mask, d, 0.0)
    return jnp.sum(0.5 * d**2 * m) / jnp.maximum(jnp.sum(m), 1.0)


def objective(tc: TrainConfig, outs: StepOut) -> tuple[Array, Array]:
    """Mean weighted stage objective over active steps, and the mean of each unweighted term."""
    w = jnp.asarray([tc.w_track, tc.w_clearance, tc.w_fov, tc.w_effort], outs.costs.dtype)
    m = outs.active.astype(outs.costs.dtype)
    n = jnp.maximum(jnp.sum(m), 1.0)
    terms = jnp.sum(outs.costs * m[..., None], axis=tuple(range(m.ndim))) / n
    return jnp.sum(w * terms), terms


def window_metrics(tc: TrainConfig, critic, outs: StepOut, gamma: float, windows: int | None = None) -> dict:
    """Validation figures of a batch of windows (``outs`` stacked (batch, steps)); ``windows``:
    how many of them are real (the rest are dead padding, :func:`run_windows`)."""
    obj, terms = objective(tc, outs)
    flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), outs)
    td = td_loss_masked(critic, critic, flat.transition, flat.td_valid, gamma)
    act = outs.active
    m = act.astype(obj.dtype)
    coll = jnp.any(act & (outs.clearance < 0), axis=1)
    return {
        "objective": obj, "td_loss": td,
        "collision_rate": jnp.sum(coll.astype(obj.dtype)) / (coll.shape[0] if windows is None else windows),
        "fov_violation_rate": jnp.sum(m * (~outs.all_visible)) / jnp.maximum(jnp.sum(m), 1.0),
        "rms_px": jnp.sum(m * outs.rms_px) / jnp.maximum(jnp.sum(m), 1.0),
        "track": terms[0], "clearance": terms[1], "fov": terms[2], "effort": terms[3],
    }
