"""Training's closed loop: slots (carries of the sweeps' own episode loop, ``sim.episode_fns``),
windows of steps from them, the start buffers they are drawn from (collected every
``collect_stride`` steps of rollouts) and the sampling of a batch of slots."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax import distributed as dist
from covg_jax.config import Config
from covg_jax.control import adp, controller as ctl
from covg_jax.learn.objectives import StepOut, closed_loop_costs
from covg_jax.learn.settings import TrainConfig
from covg_jax.learn.sharding import map_in_batches, over_slots, pad_dead, padded, sharded_map
from covg_jax.model.scene import Scene
from covg_jax.sim import episode as sim


@struct.dataclass
class Slot:
    """One closed-loop carry of the sweeps' own episode loop (:func:`sim.episode_fns`): everything
    needed to continue an episode from global step ``k`` (a batch has a leading axis). A window
    of training steps from it is the same steps of the sweep's episode of ``(scene, key,
    faults)``: the same sensor and actuator draws, faults path and termination rules."""

    scene: Scene  # the episode's scene (s* the taught one under an intrinsics error: sim.faulted_scene)
    key: Array  # the episode key (its per-step draws, as in the sweep)
    faults: Any  # faults.FaultParams of the episode, or None (the fault-free program)
    carry: tuple  # (x, ControllerState, Observation, Events[, the actuator delay buffer])
    k: Array  # () int32: the global step of the carry

    @property
    def x(self) -> Array:
        return self.carry[0]

    @property
    def cstate(self) -> ctl.ControllerState:
        return self.carry[1]

    @property
    def alive(self) -> Array:
        """The episode still runs (its events not done: no collision, loss, stall or success end)."""
        return ~self.carry[3].done

    def with_cstate(self, cstate: ctl.ControllerState) -> "Slot":
        return self.replace(carry=(self.carry[0], cstate) + tuple(self.carry[2:]))

    def with_alive(self, alive: Array) -> "Slot":
        """The slots where ``alive`` is False made dead: done, so frozen and inactive."""
        ev = self.carry[3]
        return self.replace(carry=tuple(self.carry[:3]) + (ev.replace(done=ev.done | ~alive),) + tuple(self.carry[4:]))


def slot_window(cfg: Config, tc: TrainConfig, params, slot: Slot, steps: int) -> tuple[Slot, StepOut]:
    """``steps`` closed-loop steps of one slot: the scan body of the sweep's episode
    (:func:`sim.episode_fns`, episode length ``sim.steps``) from the slot's carry at its step;
    returns ``(slot', StepOut stacked)``. A step after the episode ended is inactive (frozen)."""
    sc = slot.scene
    body = sim.episode_fns(cfg, params, sc, slot.key, cfg.sim.steps, faults=slot.faults)[1]

    def step(carry, k):
        new, out = body(carry, k)
        _, s1, vis1, u, clr, active, _, _, _ = out
        cs, cs1 = carry[1], new[1]
        tr = adp.Transition(e=cs.e_prev, kappa=cs.kappa_prev, cost=cs.cost_prev, e_next=cs1.e_prev, kappa_next=cs1.kappa_prev)
        return new, StepOut(active=active, transition=tr, td_valid=active & cs.has_prev,
                            costs=closed_loop_costs(cfg, s1, sc.s_star, clr, u, tc.clearance_margin), clearance=clr,
                            all_visible=jnp.all(vis1), rms_px=sim.rms_px(s1, sc.s_star))

    carry, outs = jax.lax.scan(step, slot.carry, slot.k + jnp.arange(steps, dtype=jnp.int32))
    return slot.replace(carry=carry, k=slot.k + steps), outs


def episode_keys_and_faults(cfg: Config, key: Array, n: int, dtype):
    """The episode keys of ``n`` scenes from ``key`` and their faults (``cfg.faults`` realised
    per episode as the sweeps do, ``faults.for_config``; None without a faults section)."""
    from covg_jax.sim import faults as flt

    keys = jax.random.split(key, n)
    return keys, flt.for_config(cfg, keys, dtype)


def initial_slots(cfg: Config, params, scenes: Scene, key: Array) -> Slot:
    """Episode starts of a batch of scenes (step 0), with the episode keys and faults of ``key``
    (:func:`episode_keys_and_faults`)."""
    keys, faults = episode_keys_and_faults(cfg, key, scenes.start_state.shape[0], scenes.start_state.dtype)
    return _initial_slots(cfg, params, scenes, keys, faults)


def _initial_slots(cfg: Config, params, scenes: Scene, keys: Array, faults) -> Slot:
    def one(sc, k, fp):
        sc, _, carry = sim.episode_start(cfg, params, sc, k, cfg.sim.steps, fp)
        return Slot(scene=sc, key=k, faults=fp, carry=carry, k=jnp.zeros((), jnp.int32))

    return jax.vmap(one)(scenes, keys, faults)


@functools.lru_cache(maxsize=8)
def _collect_fn(cfg: Config, tc: TrainConfig, mesh):
    chunks = tc.collect_steps // tc.collect_stride

    def run(params, scenes, key):
        n = scenes.start_state.shape[0]
        m = padded(n, mesh.size)
        keys, faults = episode_keys_and_faults(cfg, key, n, scenes.start_state.dtype)
        (scenes, keys, faults), valid = pad_dead((scenes, keys, faults), scenes.valid, m)
        scenes = scenes.replace(valid=valid)

        def per_scene(p, slot):
            def chunk(s, _):
                s, _ = slot_window(cfg, tc, p, s, tc.collect_stride)
                return s, s

            _, rec = jax.lax.scan(chunk, slot, None, length=chunks)
            return rec  # (chunks, ...)

        def local(p, x):
            sc, ks, fs = x
            return map_in_batches(lambda sl: per_scene(p, sl), _initial_slots(cfg, p, sc, ks, fs), cfg.sim.map_batch)

        return over_slots(local, mesh)(params, (scenes, keys, faults))

    return jax.jit(run)


def collect_buffer(cfg: Config, tc: TrainConfig, params, scenes: Scene, key: Array) -> Slot:
    """The start buffer: carries every ``collect_stride`` steps of closed-loop rollouts of ``scenes``
    (flattened to one leading axis; ``alive`` marks the usable ones), host arrays. The scenes are
    split over the devices of every process; the buffer is gathered to every process."""
    mesh = sim.scene_mesh()
    n = scenes.start_state.shape[0]
    rec = _collect_fn(cfg, tc, mesh)(dist.replicate(params, mesh), dist.replicate(scenes, mesh), dist.replicate(key, mesh))
    rec = jax.tree_util.tree_map(lambda a: dist.to_host(a)[:n], rec)
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), rec)


def sample_slots(buffer: Slot, key: Array, n: int) -> Slot:
    """``n`` carries drawn uniformly (with replacement) from the alive entries of ``buffer``."""
    alive = buffer.alive.astype(jnp.float32)
    p = alive / jnp.maximum(jnp.sum(alive), 1.0)
    idx = jax.random.choice(key, alive.shape[0], (n,), replace=True, p=p)
    return jax.tree_util.tree_map(lambda a: a[idx], buffer)


def with_critic(slots: Slot, critic: adp.CriticParams) -> Slot:
    n = slots.x.shape[0]
    # the carried eigendecomposition with it (ctl.with_critic): the step's P is that of ``critic``
    c, eig = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), (critic, adp.critic_eig(critic)))
    return slots.with_cstate(slots.cstate.replace(critic=c, critic_eig=eig))


def run_windows(cfg: Config, tc: TrainConfig, params, slots: Slot, steps: int, batch: int, mesh=None):
    """``steps`` closed-loop steps of every slot, the slots split over ``mesh`` (default: every
    device of every process) and padded with dead slots to a multiple of its size: the outputs
    have ``padded(n, mesh.size)`` entries, the padding inactive. The draws are the episodes' own
    (the slots' keys and steps), as in the sweep."""
    mesh = sim.scene_mesh() if mesh is None else mesh
    n = slots.x.shape[0]
    (slots,), alive = pad_dead((slots,), slots.alive, padded(n, mesh.size))
    slots = slots.with_alive(alive)
    return sharded_map(lambda p, sl: slot_window(cfg, tc, p, sl, steps), mesh, params, slots, batch)
