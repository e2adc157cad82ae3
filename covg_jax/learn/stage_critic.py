"""Stage 1, the critic (eq. 45-47): batched TD on transitions of the closed loop, by optax on
``L = logm(P)`` (every iterate ``P = expm(L)`` SPD), eigenvalues of ``L`` clamped after each step
(``adp.project_critic``), a Polyak-averaged target critic (an average in log space is the
log-Euclidean mean, so the target is SPD too; ``critic.target_tau = 1``: the plain semi-gradient)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from covg_jax.config import Config
from covg_jax.control import adp, controller as ctl
from covg_jax.learn.objectives import objective, td_loss_masked
from covg_jax.learn.rollout import run_windows, sample_slots, with_critic
from covg_jax.learn.settings import TrainConfig
from covg_jax.learn.stage import Stage


def critic_optimizer(tc: TrainConfig):
    return optax.chain(optax.clip_by_global_norm(tc.grad_clip), optax.adam(tc.critic.lr))


def init(cfg: Config, tc: TrainConfig, params, key) -> dict:
    return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params,
            "opt_state": critic_optimizer(tc).init(params.critic), "target": params.critic}


@functools.lru_cache(maxsize=8)
def update_fn(cfg: Config, tc: TrainConfig):
    opt = critic_optimizer(tc)
    tds = ctl.td_settings(cfg)
    gamma = cfg.controller.adp.gamma

    def update(state, buffer):
        key, k_sample, _ = jax.random.split(state["key"], 3)  # (the third key drew window noise before the windows ran the episodes' own)
        params = state["params"]
        slots = with_critic(sample_slots(buffer, k_sample, tc.critic.batch), params.critic)
        _, outs = run_windows(cfg, tc, params, slots, tc.critic.window, cfg.sim.map_batch)
        flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), outs)
        tr, mask = jax.lax.stop_gradient(flat.transition), flat.td_valid
        target = state["target"]

        def inner(carry, _):
            critic, opt_state = carry
            loss, g = jax.value_and_grad(td_loss_masked)(critic, target, tr, mask, gamma)
            upd, opt_state = opt.update(g, opt_state, critic)
            critic = adp.project_critic(optax.apply_updates(critic, upd), tds)
            return (critic, opt_state), loss

        (critic, opt_state), losses = jax.lax.scan(inner, (params.critic, state["opt_state"]), None, length=tc.critic.inner_steps)
        target = optax.incremental_update(critic, target, tc.critic.target_tau)  # L_bar <- (1 - tau) L_bar + tau L
        obj, terms = objective(tc, outs)
        new = {"step": state["step"] + 1, "key": key, "params": params.replace(critic=critic), "opt_state": opt_state, "target": target}
        metrics = {
            "loss": losses[0], "loss_after": losses[-1], "transitions": jnp.sum(mask.astype(jnp.int32)),
            "objective": obj,
            "cond_risk": jnp.exp(jnp.ptp(jnp.linalg.eigvalsh(critic.L_risk))),
            "cond_safe": jnp.exp(jnp.ptp(jnp.linalg.eigvalsh(critic.L_safe))),
        }
        return new, metrics

    return jax.jit(update)


STAGE = Stage(name="critic", loss_title="TD, eq. 47", init=init, update_fn=update_fn)
