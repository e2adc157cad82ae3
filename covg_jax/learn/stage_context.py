"""The context map (D10-D11, the schedules' logits ``o = b + W^T phi(c) + A^T c`` of
control/context.py) by gradient descent on the closed-loop objective J over windows of the sweeps'
episode loop, differentiated through the controller step, the guidance, the differentiable QP
(``qp.solve``'s custom VJP) and the plant: the gradient signal beside the evolution strategy
(learn/es.py), on the same parameters.

What is learned (``train.context``): the bias ``b`` (``learn_bias``), the affine part's rows
``features`` and the RBF weights (``learn_weights``), in the columns ``schedules``; every other
entry keeps its start (the neutral map: the hand-tuned default). The entries are selected by an
elementwise mask on the gradient, so Adam's step on a held entry is exactly 0. optax does the rest:
a step with a non-finite gradient skipped by ``apply_if_finite``, the global-norm clip
(``train.grad_clip``), Adam (``context.lr``). float64 by default (float32 QP gradients are
unreliable, docs/qp_solvers.md); the lidar scan enters as data, as in the risk-map stage."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from covg_jax.config import Config
from covg_jax.control import context
from covg_jax.learn.objectives import objective
from covg_jax.learn.rollout import run_windows, sample_slots, with_critic
from covg_jax.learn.settings import TrainConfig
from covg_jax.learn.stage import Stage, grad_norm


def mask(tc: TrainConfig, ctx: context.ContextParams) -> context.ContextParams:
    """1 on the entries of the map the stage learns, 0 elsewhere (the module docstring)."""
    s = tc.context
    cols = np.array([context.SCHEDULES.index(x) for x in s.schedules], int)
    rows = np.array([context.FEATURES.index(x) for x in s.features], int)
    bias = np.zeros(np.shape(ctx.bias))
    linear = np.zeros(np.shape(ctx.linear))
    weights = np.zeros(np.shape(ctx.weights))
    if s.learn_bias:
        bias[cols] = 1.0
    linear[np.ix_(rows, cols)] = 1.0
    if s.learn_weights:
        weights[:, cols] = 1.0
    dt = ctx.bias.dtype
    return ctx.replace(centres=jnp.zeros_like(ctx.centres), log_widths=jnp.zeros_like(ctx.log_widths),
                       bias=jnp.asarray(bias, dt), linear=jnp.asarray(linear, dt), weights=jnp.asarray(weights, dt))


def context_optimizer(tc: TrainConfig):
    return optax.apply_if_finite(optax.chain(optax.clip_by_global_norm(tc.grad_clip), optax.adam(tc.context.lr)),
                                 max_consecutive_errors=2**31 - 1)


def init(cfg: Config, tc: TrainConfig, params, key) -> dict:
    return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params, "opt_state": context_optimizer(tc).init(params.context)}


def window_objective(cfg: Config, tc: TrainConfig, params, ctx: context.ContextParams, slots):
    """J of ``tc.context.window`` closed-loop steps from ``slots`` with the map ``ctx`` (and its terms)."""
    _, outs = run_windows(cfg, tc, params.replace(context=ctx), slots, tc.context.window, cfg.sim.map_batch)
    return objective(tc, outs)


@functools.lru_cache(maxsize=8)
def update_fn(cfg: Config, tc: TrainConfig):
    opt = context_optimizer(tc)

    def update(state, buffer):
        key, k_sample = jax.random.split(state["key"])
        params = state["params"]
        slots = with_critic(sample_slots(buffer, k_sample, tc.context.batch), params.critic)
        m = mask(tc, params.context)
        (loss, terms), g = jax.value_and_grad(lambda c: window_objective(cfg, tc, params, c, slots), has_aux=True)(params.context)
        g = jax.tree_util.tree_map(jnp.multiply, g, m)
        upd, opt_state = opt.update(g, state["opt_state"], params.context)
        finite = opt_state.last_finite
        ctx = optax.apply_updates(params.context, upd)
        o = context.outputs(ctx, jnp.ones(len(context.FEATURES), ctx.bias.dtype))  # the logits at c = 1 (a clean plant, every margin full)
        new = {"step": state["step"] + 1, "key": key, "params": params.replace(context=ctx), "opt_state": opt_state}
        metrics = {"loss": loss, "grad_norm": jnp.where(finite, grad_norm(g), 0.0), "skipped": ~finite,
                   "track": terms[0], "clearance": terms[1], "fov": terms[2], "effort": terms[3],
                   **{f"logit_{n}_at_1": o[i] for i, n in enumerate(context.SCHEDULES) if n in tc.context.schedules}}
        return new, metrics

    return jax.jit(update)


STAGE = Stage(name="context", loss_title="J over windows, gradients", init=init, update_fn=update_fn)
