"""Stage 2, the risk map (eq. 44): the RBF weights, centres and widths by gradient descent on the
closed-loop objective J over short windows of the sweeps' episode loop, differentiated through
the controller step, the differentiable QP (``qp.solve``'s custom VJP) and the plant (float64 by
default: float32 QP gradients are unreliable, docs/qp_solvers.md). optax does the bookkeeping:
frozen groups (``rbf.learn_centres`` / ``rbf.learn_widths`` off) by ``set_to_zero``, a step with a
non-finite gradient skipped by ``apply_if_finite``, the global-norm clip, Adam per group
(``rbf.lr`` for the weights and the bias, ``rbf.shape_lr`` for the centres and log-widths), and
the centres and log-widths kept in their boxes by ``projections.projection_box``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from covg_jax.config import Config
from covg_jax.control import adp
from covg_jax.learn.objectives import objective
from covg_jax.learn.rollout import run_windows, sample_slots, with_critic
from covg_jax.learn.settings import TrainConfig
from covg_jax.learn.stage import Stage, grad_norm

CENTRES_BOX = (-0.5, 1.5)  # the margins' normalised range, and a little beyond
LOG_WIDTHS_BOX = (-4.0, 1.0)


def labels(tc: TrainConfig) -> adp.RBFParams:
    """The optimizer group of each parameter: ``out`` (weights, bias), ``shape`` (centres and
    log-widths where learned) or ``frozen``."""
    return adp.RBFParams(centres="shape" if tc.rbf.learn_centres else "frozen", log_widths="shape" if tc.rbf.learn_widths else "frozen",
                         weights="out", bias="out")


def rbf_optimizer(tc: TrainConfig):
    lab = labels(tc)
    freeze = optax.multi_transform({"out": optax.identity(), "shape": optax.identity(), "frozen": optax.set_to_zero()}, lab)
    per_group = optax.multi_transform({"out": optax.adam(tc.rbf.lr), "shape": optax.adam(tc.rbf.shape_lr), "frozen": optax.set_to_zero()}, lab)
    # never applied anyway after non-finite steps: a run skips every such step
    return optax.apply_if_finite(optax.chain(freeze, optax.clip_by_global_norm(tc.grad_clip), per_group), max_consecutive_errors=2**31 - 1)


def init(cfg: Config, tc: TrainConfig, params, key) -> dict:
    return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params, "opt_state": rbf_optimizer(tc).init(params.rbf)}


def project(rbf: adp.RBFParams) -> adp.RBFParams:
    inf = float("inf")
    lo = adp.RBFParams(centres=CENTRES_BOX[0], log_widths=LOG_WIDTHS_BOX[0], weights=-inf, bias=-inf)
    hi = adp.RBFParams(centres=CENTRES_BOX[1], log_widths=LOG_WIDTHS_BOX[1], weights=inf, bias=inf)
    return optax.projections.projection_box(rbf, lo, hi)


@functools.lru_cache(maxsize=8)
def update_fn(cfg: Config, tc: TrainConfig):
    opt = rbf_optimizer(tc)
    lab = labels(tc)

    def update(state, buffer):
        key, k_sample, _ = jax.random.split(state["key"], 3)  # (the third key drew window noise before the windows ran the episodes' own)
        params = state["params"]
        slots = with_critic(sample_slots(buffer, k_sample, tc.rbf.batch), params.critic)

        def loss_fn(rbf):
            p = params.replace(rbf=rbf)
            _, outs = run_windows(cfg, tc, p, slots, tc.rbf.window, cfg.sim.map_batch)
            obj, terms = objective(tc, outs)
            return obj, terms

        (loss, terms), g = jax.value_and_grad(loss_fn, has_aux=True)(params.rbf)
        upd, opt_state = opt.update(g, state["opt_state"], params.rbf)
        finite = opt_state.last_finite
        learned = jax.tree_util.tree_map(lambda a, group: jnp.zeros_like(a) if group == "frozen" else a, g, lab)
        gnorm = jnp.where(finite, grad_norm(learned), 0.0)
        rbf = project(optax.apply_updates(params.rbf, upd))
        new = {"step": state["step"] + 1, "key": key, "params": params.replace(rbf=rbf), "opt_state": opt_state}
        metrics = {"loss": loss, "grad_norm": gnorm, "skipped": ~finite, "track": terms[0], "clearance": terms[1], "fov": terms[2], "effort": terms[3]}
        return new, metrics

    return jax.jit(update)


STAGE = Stage(name="rbf", loss_title="closed-loop objective J", init=init, update_fn=update_fn)
