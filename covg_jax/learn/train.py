"""Offline pretraining of the learned parts of CoVG-MPC over batched closed-loop rollouts.

Two stages (``train.mode``: ``critic`` = stage 1 only, ``both`` = stage 1 then stage 2):

1. **Critic** (eq. 45-47): batched TD on transitions ``(e_k, kappa_k, c_k, e_{k+1}, kappa_{k+1})``
   of the closed loop, by optax on ``L = logm(P)`` (``CriticParams.L_risk / L_safe``), so every
   iterate ``P = expm(L)`` is SPD (log-Euclidean parameterisation); after each step the eigenvalues
   of ``L`` are clamped (``adp.project_critic``). The TD target uses a Polyak-averaged target critic
   ``L_bar <- (1 - tau) L_bar + tau L`` (an average in log space is the log-Euclidean mean, so the
   target is SPD too); ``tau = 1`` is the plain semi-gradient of ``adp.td_loss``.
2. **Risk map** (eq. 44): the RBF weights, centres and widths by gradient descent on a closed-loop
   objective over short rollout windows, differentiated through the controller step, the
   differentiable QP (``qp.solve``'s custom VJP) and the plant, in float64 (float32 QP gradients
   are unreliable, docs/qp_solvers.md). The objective per step, on the true next state:

       J = w_track |s - s*|^2 / ps^2 + w_clear relu(margin - clearance)^2
           + w_fov sum relu(border - distance to the image edge)^2 / ps^2 + w_effort u^T R u

   The lidar scan enters the window as data (``stop_gradient`` in the episode body): ray casting
   is piecewise smooth in the pose and its derivative jumps where a beam changes edge; the
   clearance term is the true, differentiable footprint distance.

States: a full closed-loop rollout of 600 steps per update is far too slow on a CPU, so each
stage draws its windows from a *start buffer*: ``collect_scenes`` training scenes are rolled out
for ``collect_steps`` steps with the initial parameters (``lax.map`` over scenes, ``lax.scan`` over
time) and the full closed-loop carry of the sweeps' own episode loop (``sim.episode_fns``: plant
state, controller state, observation, events, the actuator delay buffer under faults) is recorded
every ``collect_stride`` steps with the episode's key, faults and step. An update samples
``batch`` carries (one slot each), sets each slot's critic to the current one, and runs ``window``
steps of the episode's scan body from there: the sweep's faults path (the config's ``faults``
section, realised per episode as ``covg sweep`` does: domain randomization), its sensor and
actuator draws and its termination rules (an episode that ended, by success, collision, loss or
stall, is inactive). A validation buffer is collected the same way from validation scenes drawn
from a disjoint seed; validation runs fixed windows from it (objective, TD loss, collision / FOV
rates).

Everything random comes from ``train.seed`` (update keys), ``train.train_seed`` and
``train.val_seed`` (scenes), so a run is reproducible and ``--resume`` reproduces an uninterrupted
run (params, optimizer state, target critic, PRNG key and step come from the checkpoint; the start
buffers are saved once in ``out/buffers`` and reloaded, or collected again deterministically if
that checkpoint is bad).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax import Array

from covg_jax import distributed as dist
from covg_jax.control import adp, controller as ctl
from covg_jax.sim import episode as sim
from covg_jax.learn.checkpoint import Checkpointer, CheckpointError
from covg_jax.config import Config, ConfigError, _key_name, config_to_dict, read_yaml_file, replace as cfg_replace, resolve_config
from covg_jax.model.scene import Scene
from covg_jax.sim.sweep import make_scenes

STAGES = ("critic", "rbf")


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (the ``train:`` section of a ``configs/train_*.yaml``)."""

    mode: str = "both"  # critic | both
    seed: int = 0  # update keys
    train_seed: int = 1  # training scenes
    val_seed: int = 2  # validation scenes (must differ from train_seed)
    collect_scenes: int = 256  # training scenes rolled out to fill the start buffer
    collect_steps: int = 240
    collect_stride: int = 8
    val_scenes: int = 32
    val_batch: int = 64  # validation windows (from the validation buffer)
    val_window: int = 8
    val_every: int = 5
    # stage 1: critic TD (float32 by default)
    critic_dtype: str = "float32"
    critic_updates: int = 20
    critic_batch: int = 4096  # slots (scenes) per update
    critic_window: int = 1  # closed-loop steps per slot per update (transitions = batch * window)
    critic_inner_steps: int = 8  # optax steps per batch of transitions
    critic_lr: float = 0.05
    target_tau: float = 0.2  # Polyak rate of the target critic (1 = no target network)
    # stage 2: risk map through the QP (float64 by default)
    rbf_dtype: str = "float64"
    rbf_updates: int = 30
    rbf_batch: int = 16
    rbf_window: int = 4
    rbf_lr: float = 0.02  # weights and bias
    rbf_shape_lr: float = 0.002  # centres and log-widths (the map is far more sensitive to them)
    learn_centres: bool = True
    learn_widths: bool = True
    grad_clip: float = 1.0
    w_track: float = 1.0
    w_clearance: float = 100.0
    w_fov: float = 10.0
    w_effort: float = 0.1
    clearance_margin: float = 0.15  # m
    # checkpoints
    checkpoint_every: int = 5
    keep: int = 3

    def check(self) -> None:
        def bad(name, why):
            raise ConfigError(f"train.{name}", getattr(self, name), why)

        if self.mode not in ("critic", "both"):
            bad("mode", "must be one of ['critic', 'both']")
        if self.train_seed == self.val_seed:
            bad("val_seed", f"must differ from train.train_seed ({self.train_seed}): validation scenes come from a disjoint seed")
        for n in ("critic_dtype", "rbf_dtype"):
            if getattr(self, n) not in ("float32", "float64"):
                bad(n, "must be 'float32' or 'float64'")
        for n in ("collect_scenes", "collect_steps", "collect_stride", "val_scenes", "val_batch", "val_window", "val_every",
                  "critic_batch", "critic_window", "critic_inner_steps", "rbf_batch", "rbf_window", "checkpoint_every", "keep"):
            if getattr(self, n) < 1:
                bad(n, "must be >= 1")
        for n in ("critic_updates", "rbf_updates"):
            if getattr(self, n) < 0:
                bad(n, "must be >= 0")
        if self.collect_stride > self.collect_steps:
            bad("collect_stride", f"must be <= train.collect_steps ({self.collect_steps})")
        for n in ("critic_lr", "rbf_lr", "rbf_shape_lr", "grad_clip"):
            if not getattr(self, n) > 0:
                bad(n, "must be > 0")
        for n in ("critic_lr", "rbf_lr", "rbf_shape_lr"):
            if not math.isfinite(getattr(self, n)):
                bad(n, "must be finite")
        if not 0 < self.target_tau <= 1:
            bad("target_tau", "must be in (0, 1]")
        for n in ("w_track", "w_clearance", "w_fov", "w_effort", "clearance_margin"):
            if getattr(self, n) < 0 or not math.isfinite(getattr(self, n)):
                bad(n, "must be finite and >= 0")

    def stage_dtype(self, stage: str):
        return jnp.float64 if getattr(self, f"{stage}_dtype") == "float64" else jnp.float32

    def stages(self) -> tuple[str, ...]:
        return ("critic",) if self.mode == "critic" else ("critic", "rbf")


def train_config_from_dict(data: Any) -> TrainConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("train", data, "must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    kw = {}
    for k, v in data.items():
        if k not in fields:
            raise ConfigError(f"train.{_key_name(k)}", v, f"unknown key; known: {sorted(fields)}")
        default = fields[k].default
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"train.{k}", v, "must be true or false")
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"train.{k}", v, "must be an integer")
            if not -(2**63) <= v < 2**63:  # seeds become PRNG keys, counts array sizes
                raise ConfigError(f"train.{k}", v, "integer out of the 64-bit range")
        elif isinstance(default, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"train.{k}", v, "must be a number")
            try:
                v = float(v)
            except OverflowError:  # float(10**400)
                raise ConfigError(f"train.{k}", v, "must be a finite number") from None
        elif isinstance(default, str) and not isinstance(v, str):
            raise ConfigError(f"train.{k}", v, "must be a string")
        kw[k] = v
    tc = TrainConfig(**kw)
    tc.check()
    return tc


def load_train_config(path: str | Path) -> tuple[Config, TrainConfig, dict]:
    """``(cfg, train_cfg, raw)`` from a training YAML: ``base`` (a config name or path, relative to
    the file), optional ``overrides`` (``{"dotted.key": value}``) and ``train`` (:class:`TrainConfig`)."""
    p = Path(path)
    if not p.exists():
        raise ConfigError("CONFIG", str(path), "training config file not found")
    raw = read_yaml_file(p, "CONFIG")
    if not isinstance(raw, dict):
        raise ConfigError("CONFIG", str(path), "must be a mapping with base / overrides / train")
    unknown = set(raw) - {"base", "overrides", "train"}
    if unknown:
        k = sorted(unknown, key=repr)[0]  # keys may be of mixed types (None, 1, "x")
        raise ConfigError(_key_name(k), raw[k], "unknown key in a training config; known: ['base', 'overrides', 'train']")
    base = raw.get("base", "paper_sim")
    if not isinstance(base, str):
        raise ConfigError("base", base, "must be a config name or path")
    base_path = (p.parent / base) if base.endswith((".yaml", ".yml")) and not Path(base).is_absolute() else base
    cfg = resolve_config(base_path)
    ov = raw.get("overrides") or {}
    if not isinstance(ov, dict):
        raise ConfigError("overrides", ov, "must be a mapping of dotted keys to values")
    for k in ov:
        if not isinstance(k, str):
            raise ConfigError(f"overrides.{k!r}", ov[k], "an override key is a dotted config path (a string)")
    if ov:
        cfg = cfg_replace(cfg, **ov)
    tc = train_config_from_dict(raw.get("train"))
    return cfg, tc, {"base": base, "overrides": ov, "train": dataclasses.asdict(tc)}


# --------------------------------------------------------------------------------------------
# Closed-loop carries, buffers and windows
# --------------------------------------------------------------------------------------------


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


@struct.dataclass
class StepOut:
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


def _map(f, xs, batch: int):
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    return jax.lax.map(f, xs, batch_size=max(1, min(batch, n)))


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
        if fp is not None:
            sc = sim.faulted_scene(cfg, fp, sc)
        _, carry = sim.episode_fns(cfg, params, sc, k, cfg.sim.steps, faults=fp)[0]()
        return Slot(scene=sc, key=k, faults=fp, carry=carry, k=jnp.zeros((), jnp.int32))

    return jax.vmap(one)(scenes, keys, faults)


# --------------------------------------------------------------------------------------------
# Data parallelism: slots (scenes, windows) split over the devices of every process
# --------------------------------------------------------------------------------------------

AXIS = "scenes"


def _pspec(*names):
    return jax.sharding.PartitionSpec(*names)


def padded(n: int, devices: int) -> int:
    """``n`` rounded up to a multiple of ``devices`` (each device gets the same number of slots)."""
    return -(-n // devices) * devices


def pad_dead(tree, alive: Array, n: int):
    """``tree`` padded to ``n`` entries by repeating the last one, and ``alive`` False on the
    padding: a dead slot is frozen and inactive (no cost, no transition, no gradient)."""
    m = alive.shape[0]
    return sim.pad_to(tree, n), jnp.concatenate([alive, jnp.zeros((n - m,), bool)])


def over_slots(local, mesh):
    """``local(replicated, per_slot)`` run on every device of ``mesh`` with its share of the
    leading axis of ``per_slot`` (``shard_map``; the size must divide by ``mesh.size``); the
    outputs are split the same way. Reverse-mode derivatives with respect to ``replicated`` are
    summed over the devices by the transpose of ``shard_map`` (a ``psum`` over the mesh).
    ``check_vma=False``: the controller's ``lax.cond`` branches mix replicated and per-slot
    values, which the varying-axes check rejects; the gradients are checked against one device
    (tests/test_distributed_train.py)."""
    return jax.shard_map(local, mesh=mesh, in_specs=(_pspec(), _pspec(AXIS)), out_specs=_pspec(AXIS), check_vma=False)


def sharded_map(f, mesh, replicated, per_slot, batch: int):
    """``f(replicated, one_slot)`` over the slots, split over ``mesh`` (:func:`over_slots`), on
    each device a ``lax.map`` of ``batch`` slots at a time."""
    return over_slots(lambda rep, xs: _map(lambda x: f(rep, x), xs, batch), mesh)(replicated, per_slot)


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
            return _map(lambda sl: per_scene(p, sl), _initial_slots(cfg, p, sc, ks, fs), cfg.sim.map_batch)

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


# --------------------------------------------------------------------------------------------
# Updates
# --------------------------------------------------------------------------------------------


def critic_optimizer(tc: TrainConfig):
    return optax.chain(optax.clip_by_global_norm(tc.grad_clip), optax.adam(tc.critic_lr))


def rbf_optimizer(tc: TrainConfig):
    """Adam with a learning rate per group: ``rbf_lr`` for the weights and the bias,
    ``rbf_shape_lr`` for the centres and log-widths."""
    labels = adp.RBFParams(centres="shape", log_widths="shape", weights="out", bias="out")
    return optax.chain(optax.clip_by_global_norm(tc.grad_clip),
                       optax.multi_transform({"out": optax.adam(tc.rbf_lr), "shape": optax.adam(tc.rbf_shape_lr)}, labels))


def polyak(target, new, tau: float):
    """Log-Euclidean running mean: ``L_bar <- (1 - tau) L_bar + tau L`` (SPD by construction)."""
    return jax.tree_util.tree_map(lambda a, b: (1.0 - tau) * a + tau * b, target, new)


@functools.lru_cache(maxsize=8)
def _critic_update_fn(cfg: Config, tc: TrainConfig):
    opt = critic_optimizer(tc)
    tds = ctl.td_settings(cfg)
    gamma = cfg.controller.adp.gamma

    def update(state, buffer):
        key, k_sample, _ = jax.random.split(state["key"], 3)  # (the third key drew window noise before the windows ran the episodes' own)
        params = state["params"]
        slots = with_critic(sample_slots(buffer, k_sample, tc.critic_batch), params.critic)
        _, outs = run_windows(cfg, tc, params, slots, tc.critic_window, cfg.sim.map_batch)
        flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), outs)
        tr, mask = jax.lax.stop_gradient(flat.transition), flat.td_valid
        target = state["target"]

        def inner(carry, _):
            critic, opt_state = carry
            loss, g = jax.value_and_grad(td_loss_masked)(critic, target, tr, mask, gamma)
            upd, opt_state = opt.update(g, opt_state, critic)
            critic = adp.project_critic(optax.apply_updates(critic, upd), tds)
            return (critic, opt_state), loss

        (critic, opt_state), losses = jax.lax.scan(inner, (params.critic, state["opt_state"]), None, length=tc.critic_inner_steps)
        target = polyak(target, critic, tc.target_tau)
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


def _rbf_mask(tc: TrainConfig, rbf: adp.RBFParams) -> adp.RBFParams:
    one = lambda a: jnp.ones_like(a)  # noqa: E731
    zero = lambda a: jnp.zeros_like(a)  # noqa: E731
    return adp.RBFParams(
        centres=one(rbf.centres) if tc.learn_centres else zero(rbf.centres),
        log_widths=one(rbf.log_widths) if tc.learn_widths else zero(rbf.log_widths),
        weights=one(rbf.weights), bias=one(rbf.bias),
    )


@functools.lru_cache(maxsize=8)
def _rbf_update_fn(cfg: Config, tc: TrainConfig):
    opt = rbf_optimizer(tc)

    def update(state, buffer):
        key, k_sample, _ = jax.random.split(state["key"], 3)  # (the third key drew window noise before the windows ran the episodes' own)
        params = state["params"]
        slots = with_critic(sample_slots(buffer, k_sample, tc.rbf_batch), params.critic)

        def loss_fn(rbf):
            p = params.replace(rbf=rbf)
            _, outs = run_windows(cfg, tc, p, slots, tc.rbf_window, cfg.sim.map_batch)
            obj, terms = objective(tc, outs)
            return obj, terms

        (loss, terms), g = jax.value_and_grad(loss_fn, has_aux=True)(params.rbf)
        g = jax.tree_util.tree_map(lambda a, m: a * m, g, _rbf_mask(tc, params.rbf))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(a)) for a in jax.tree_util.tree_leaves(g)]))
        g = jax.tree_util.tree_map(lambda a: jnp.where(finite, a, 0.0), g)
        gnorm = jnp.sqrt(sum(jnp.sum(a**2) for a in jax.tree_util.tree_leaves(g)))
        upd, opt_state = opt.update(g, state["opt_state"], params.rbf)
        upd = jax.tree_util.tree_map(lambda a: jnp.where(finite, a, 0.0), upd)
        rbf = optax.apply_updates(params.rbf, upd)
        rbf = rbf.replace(centres=jnp.clip(rbf.centres, -0.5, 1.5), log_widths=jnp.clip(rbf.log_widths, -4.0, 1.0))
        opt_state = jax.tree_util.tree_map(lambda new, old: jnp.where(finite, new, old), opt_state, state["opt_state"])
        new = {"step": state["step"] + 1, "key": key, "params": params.replace(rbf=rbf), "opt_state": opt_state}
        metrics = {"loss": loss, "grad_norm": gnorm, "skipped": ~finite, "track": terms[0], "clearance": terms[1], "fov": terms[2], "effort": terms[3]}
        return new, metrics

    return jax.jit(update)


@functools.lru_cache(maxsize=8)
def _validate_fn(cfg: Config, tc: TrainConfig):
    gamma = cfg.controller.adp.gamma

    def val(params, slots):
        slots = with_critic(slots, params.critic)
        _, outs = run_windows(cfg, tc, params, slots, tc.val_window, cfg.sim.map_batch)
        return window_metrics(tc, params.critic, outs, gamma, windows=slots.x.shape[0])

    return jax.jit(val)


# --------------------------------------------------------------------------------------------
# The training run
# --------------------------------------------------------------------------------------------


def cast_floats(tree, dtype):
    """Cast the floating leaves of a pytree to ``dtype`` (integer and bool leaves unchanged)."""
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def cast_params(params, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)


def initial_state(cfg: Config, tc: TrainConfig, stage: str, params: ctl.ControllerParams) -> dict:
    dtype = tc.stage_dtype(stage)
    params = cast_params(params, dtype)
    key = jax.random.fold_in(jax.random.PRNGKey(tc.seed), STAGES.index(stage))
    if stage == "critic":
        return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params,
                "opt_state": critic_optimizer(tc).init(params.critic), "target": params.critic}
    return {"step": jnp.zeros((), jnp.int32), "key": key, "params": params, "opt_state": rbf_optimizer(tc).init(params.rbf)}


def _scenes(cfg: Config, n: int, seed: int, dtype) -> Scene:
    sc = make_scenes(cfg, n, seed, False, dtype)
    valid = np.asarray(sc.valid, bool)
    if not valid.any():
        raise ConfigError("scene.random", seed, "the scene sampler gave no valid scene")
    return jax.tree_util.tree_map(lambda a: a[np.flatnonzero(valid)], sc)


def build_buffers(cfg: Config, tc: TrainConfig, dtype, params0) -> tuple[Slot, Slot]:
    """Training and validation start buffers (disjoint scene seeds), from ``params0`` rollouts."""
    tr_scenes = _scenes(cfg, tc.collect_scenes, tc.train_seed, dtype)
    va_scenes = _scenes(cfg, tc.val_scenes, tc.val_seed, dtype)
    p0 = cast_params(params0, dtype)
    train_buf = collect_buffer(cfg, tc, p0, tr_scenes, jax.random.PRNGKey(tc.train_seed))
    val_buf = collect_buffer(cfg, tc, p0, va_scenes, jax.random.PRNGKey(tc.val_seed))
    return train_buf, val_buf


def _buffer_template(cfg: Config, tc: TrainConfig, dtype) -> Slot:
    """A one-entry buffer with the structure and dtypes of a real one (for restoring it)."""
    from covg_jax.model.scene import scene_from_config

    sc = jax.tree_util.tree_map(lambda a: a[None], scene_from_config(cfg, dtype))
    # shapes only: evaluated abstractly, so a resume does not run the slot setup op by op (300 tiny
    # eager compilations, ~20 s on 2 cores)
    shapes = jax.eval_shape(lambda s, k: initial_slots(cfg, ctl.init_params(cfg, dtype), s, k), sc, jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), shapes)


def cached_buffers(cfg: Config, tc: TrainConfig, out: Path) -> tuple[Slot, Slot]:
    """The start buffers of a run, collected in the first stage's dtype and saved to
    ``out/buffers`` (orbax, hash-checked) so a resume does not collect them again; reused only
    when the config and the collection settings (seeds, scene counts, steps, stride, dtype) match."""
    import hashlib
    import warnings

    dtype = tc.stage_dtype(tc.stages()[0])
    what = {"config": config_to_dict(cfg), "dtype": jnp.dtype(dtype).name, **{k: getattr(tc, k) for k in (
        "train_seed", "val_seed", "collect_scenes", "collect_steps", "collect_stride", "val_scenes")}}
    key = hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()
    ck = Checkpointer(out / "buffers", keep=1)
    try:
        if ck.scan()[0]:
            t = _buffer_template(cfg, tc, dtype)
            try:
                _, b, meta = ck.restore_latest({"train": t, "val": t}, exact_shapes=False)
                if meta.get("extra", {}).get("key") == key:
                    return jax.tree_util.tree_map(jnp.asarray, b["train"]), jax.tree_util.tree_map(jnp.asarray, b["val"])
                warnings.warn(f"{out / 'buffers'}: start buffers of other collection settings; collecting them again", stacklevel=2)
            except CheckpointError as exc:
                warnings.warn(f"{exc}; collecting the start buffers again", stacklevel=2)
        tb, vb = build_buffers(cfg, tc, dtype, ctl.init_params(cfg, dtype))
        ck.save(0, {"train": tb, "val": vb}, extra={"kind": "start buffers", "key": key})
        return tb, vb
    finally:
        ck.close()


def _write_curves(out: Path, stage: str, rows: list[dict]) -> None:
    if not rows:
        return
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    path = out / f"curves_{stage}.csv"
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})
    tmp.replace(path)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        tr = [r for r in rows if r.get("loss", "") != ""]
        axes[0].plot([r["update"] for r in tr], [r["loss"] for r in tr], label="train loss (batch before its update)")
        axes[0].set_yscale("log")
        axes[0].set_xlabel("update")
        axes[0].set_title(f"{stage}: training loss ({'TD, eq. 47' if stage == 'critic' else 'closed-loop objective J'})")
        vr = [r for r in rows if r.get("val_objective", "") != ""]
        if vr:
            ax = axes[1]
            ax.plot([r["update"] for r in vr], [r["val_objective"] for r in vr], "o-", label="val objective J")
            ax.plot([r["update"] for r in vr], [r["val_td_loss"] for r in vr], "s-", label="val TD loss")
            ax.set_yscale("log")
            ax.set_xlabel("update")
            ax.set_title("held-out validation windows")
            ax.legend()
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(out / f"curves_{stage}.png", dpi=110)
        plt.close(fig)
    except Exception as exc:  # noqa: BLE001 - a figure must never break a training run
        print(f"warning: could not draw curves_{stage}.png: {exc}")


def _history_path(out: Path, stage: str) -> Path:
    return out / stage / "history.jsonl"


def _load_history(out: Path, stage: str, upto: int) -> list[dict]:
    p = _history_path(out, stage)
    if not p.exists():
        return []
    rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["update"] <= upto]


def _save_history(out: Path, stage: str, rows: list[dict]) -> None:
    p = _history_path(out, stage)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(p)


def _host(d: dict) -> dict:
    return {k: (float(v) if np.ndim(v) == 0 and not isinstance(v, (bool, np.bool_)) and np.asarray(v).dtype != bool else bool(v))
            for k, v in jax.device_get(d).items()}


def save_run_config(out: Path, cfg: Config, tc: TrainConfig, raw: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    doc = {"config": config_to_dict(cfg), "train": dataclasses.asdict(tc), "source": raw}
    p = out / "run.json"
    tmp = out / "run.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(p)


def check_run_config(out: Path, cfg: Config, tc: TrainConfig) -> None:
    p = out / "run.json"
    if not p.exists():
        raise CheckpointError(f"--resume: {p} is missing: {out} is not a training output folder")
    doc = json.loads(p.read_text())
    if doc["config"] != json.loads(json.dumps(config_to_dict(cfg))) or doc["train"] != json.loads(json.dumps(dataclasses.asdict(tc))):
        raise CheckpointError(f"--resume: the config differs from the one {out} was trained with ({p})")


def load_run_config(out: str | Path) -> tuple[Config, TrainConfig]:
    from covg_jax.config import config_from_dict

    p = Path(out) / "run.json"
    if not p.exists():
        raise CheckpointError(f"{p} is missing: {out} is not a training output folder")
    doc = json.loads(p.read_text())
    return config_from_dict(doc["config"]), train_config_from_dict(doc["train"])


def train(cfg: Config, tc: TrainConfig, out: str | Path, resume: bool = False, raw: dict | None = None,
          progress: bool = True, stop_after: int | None = None, checkpoint_at_stop: bool = False) -> dict:
    """Run (or resume) the training stages; returns a summary dict with the final params.

    ``stop_after`` (tests, time boxes) stops after that many updates in this call, as an
    interruption would (the last checkpoint is what a resume continues from); with
    ``checkpoint_at_stop`` the last update is checkpointed first (``covg train --stop-after``).

    Across processes (``covg_jax.distributed`` joined first, docs/scaling.md): every process holds
    the same replicated learner state and the same start buffers, rolls out its share of each
    batch of windows (:func:`run_windows`), and the jitted update reduces the gradients over the
    mesh, so the processes stay in lockstep; process 0 alone writes ``run.json``, the history, the
    curves and the progress bar, orbax writes each checkpoint once. When a process stops, the
    lowest surviving one checkpoints the last completed update, then a one-line
    :class:`distributed.LostProcess` says who stopped and where a resume continues."""
    tc.check()
    if any(tc.stage_dtype(s) == jnp.float64 for s in tc.stages()):
        jax.config.update("jax_enable_x64", True)
    out = Path(out)
    dist.check_shared_folder(out)  # every process reads and writes the checkpoints through it
    writer = dist.is_writer()
    mesh = sim.scene_mesh()
    if resume:
        check_run_config(out, cfg, tc)
        found = [s for s in tc.stages() if Checkpointer(out / s / "ckpt").scan()[0]]
        if not found:
            raise CheckpointError(f"--resume: no checkpoint found under {out} (looked in {[str(out / s / 'ckpt') for s in tc.stages()]})")
    else:
        existing = [s for s in tc.stages() if Checkpointer(out / s / "ckpt").scan()[0]]
        if existing:
            raise CheckpointError(f"{out} already holds checkpoints ({existing}): pass --resume to continue, or choose another --out")
        if writer:
            save_run_config(out, cfg, tc, raw or {})
    params = ctl.init_params(cfg, jnp.float32)
    summary: dict = {"stages": {}, "out": str(out), "processes": jax.process_count(), "devices": mesh.size}
    done_updates = 0
    buffers: dict = {}
    for stage in tc.stages():
        dtype = tc.stage_dtype(stage)
        n_updates = tc.critic_updates if stage == "critic" else tc.rbf_updates
        ck = Checkpointer(out / stage / "ckpt", keep=tc.keep)
        state = initial_state(cfg, tc, stage, params)
        start = 0
        if resume and ck.scan()[0]:
            start, state, _ = ck.restore_latest(state)
        state = dist.replicate(jax.tree_util.tree_map(jnp.asarray, state), mesh)
        rows = _load_history(out, stage, start) if start else []
        if start >= n_updates:
            params = jax.device_get(state["params"])
            if writer:
                _write_curves(out, stage, rows)  # a kill after the last checkpoint may have left the CSV behind
            summary["stages"][stage] = {"updates": start, "resumed_complete": True}
            ck.close()
            continue
        t0 = time.perf_counter()
        if not buffers:  # collected once (in the first stage's dtype, cached in out/buffers), cast for the others
            buffers["base"] = cached_buffers(cfg, tc, out)
        train_buf, val_buf = (cast_floats(b, dtype) for b in buffers["base"])
        t_buf = time.perf_counter() - t0
        val_slots = dist.replicate(sample_slots(val_buf, jax.random.PRNGKey(tc.val_seed + 7919), tc.val_batch), mesh)
        train_buf = dist.replicate(train_buf, mesh)
        update = (_critic_update_fn if stage == "critic" else _rbf_update_fn)(cfg, tc)
        validate = _validate_fn(cfg, tc)
        bar = None
        if progress and writer:
            from tqdm import tqdm

            bar = tqdm(total=n_updates, initial=start, unit="update", desc=f"train {stage}", dynamic_ncols=True)
        t_upd = 0.0
        last_val: dict = {}
        saved = start  # the newest checkpointed update of this stage

        def checkpoint(st, solo: bool = False) -> None:
            # the history first: a run killed after the checkpoint must find that checkpoint's
            # rows (a resume keeps the rows up to its step and drops later ones)
            if writer or solo:
                _save_history(out, stage, rows)
            c = Checkpointer(out / stage / "ckpt", keep=tc.keep, solo=True) if solo else ck
            try:
                c.save(int(st["step"]), st, extra={"stage": stage})
            finally:
                if solo:
                    c.close()
            if writer or solo:
                _write_curves(out, stage, rows)

        # a stop from the heartbeat thread: the closure reads ``state`` and ``saved`` as they are then
        dist.on_lost(lambda missing: _save_after_loss(missing, stage, state, saved, checkpoint))  # noqa: B023
        try:
            if start == 0 and n_updates > 0 and (stop_after is None or done_updates < stop_after):  # the starting point of the curves
                last_val = _host(validate(state["params"], val_slots))
                rows.append({"update": 0, **{f"val_{k}": v for k, v in last_val.items()}, "wall_s": time.perf_counter() - t0})
            for i in range(start, n_updates):
                if stop_after is not None and done_updates >= stop_after:
                    break
                tu = time.perf_counter()
                new, m = update(state, train_buf)
                m = _host(m)  # a collective that failed (a lost process) raises here ...
                state = jax.block_until_ready(new)  # ... or here: ``state`` stays the last completed update
                t_upd += time.perf_counter() - tu
                done_updates += 1
                row = {"update": i + 1, **m, "wall_s": time.perf_counter() - t0}
                rows.append(row)
                if (i + 1) % tc.val_every == 0 or i + 1 == n_updates:
                    last_val = _host(validate(state["params"], val_slots))
                    row.update({f"val_{k}": v for k, v in last_val.items()})
                if (i + 1) % tc.checkpoint_every == 0 or i + 1 == n_updates:
                    checkpoint(state)
                    saved = i + 1
                if bar is not None:
                    post = {"loss": f"{m['loss']:.3g}"}
                    if last_val:
                        post.update(val_J=f"{last_val['objective']:.3g}", val_td=f"{last_val['td_loss']:.3g}", val_coll=f"{last_val['collision_rate']:.2f}")
                    bar.set_postfix(post)
                    bar.update(1)
            if checkpoint_at_stop and int(state["step"]) > saved:
                checkpoint(state)
                saved = int(state["step"])
        except Exception as exc:  # noqa: BLE001 - across processes every failure of a collective means a lost peer
            if not dist.enabled() or isinstance(exc, (ConfigError, CheckpointError)):
                raise
            err = exc if isinstance(exc, dist.LostProcess) else dist.lost(exc, outcome="stopping")
            note = _save_after_loss(err.missing, stage, state, saved, checkpoint)
            raise dist.LostProcess(str(err) + note, err.missing) from None
        finally:
            dist.on_lost(None)
            if bar is not None:
                bar.close()
            ck.close()
        params = jax.device_get(state["params"])
        step = int(jax.device_get(state["step"]))
        summary["stages"][stage] = {
            "updates": step, "buffer_s": t_buf, "update_s": t_upd,
            "updates_run": len([r for r in rows if r["update"] > start and "loss" in r]),
            "last": rows[-1] if rows else None,
            "buffer_entries": int(train_buf.alive.shape[0]), "buffer_alive": int(np.sum(jax.device_get(train_buf.alive))),
        }
        if step < n_updates:
            summary["interrupted"] = True
            break
    summary["params"] = params
    return summary


def _save_after_loss(missing: tuple[int, ...], stage: str, state, saved: int, checkpoint) -> str:
    """After losing ``missing``, the lowest survivor checkpoints the last completed update
    (``state``, replicated: every survivor holds it whole) when it is newer than the newest
    checkpoint ``saved``, so a resume loses no completed update; returns what to add to the error."""
    step = int(jax.device_get(state["step"]))
    with _LOSS_SAVE:  # the main thread (a failed collective) and the heartbeat thread (silence) may both get here
        if step <= saved or (stage, step) in _LOSS_SAVED:
            return f"; {stage} update {step} is checkpointed: --resume continues there"
        if not dist.writer_after_loss(missing):
            return f"; the lowest surviving process checkpoints {stage} update {step}"
        try:
            checkpoint(state, solo=True)
        except Exception as e:  # noqa: BLE001 - the checkpoint of update `saved` stays the newest
            return f"; could not checkpoint {stage} update {step} ({type(e).__name__}: {str(e)[:120]}): --resume continues from update {saved}"
        _LOSS_SAVED.add((stage, step))
    return f"; checkpointed {stage} update {step}, the last completed one: --resume continues there"


_LOSS_SAVE = threading.Lock()
_LOSS_SAVED: set = set()


def final_params(out: str | Path) -> tuple[Config, TrainConfig, ctl.ControllerParams, dict]:
    """The trained parameters of a training output folder: the newest good checkpoint of its last
    stage that has one (``params`` only; the rest of the state is not needed)."""
    cfg, tc = load_run_config(out)
    out = Path(out)
    for stage in reversed(tc.stages()):
        ck = Checkpointer(out / stage / "ckpt", keep=tc.keep)
        if not ck.scan()[0]:
            continue
        try:
            step, named, meta = ck.restore_latest(None)  # by name: independent of the optimizer state's layout
        finally:
            ck.close()
        template = ctl.init_params(cfg, jnp.float32)
        flat, treedef = jax.tree_util.tree_flatten_with_path(template)
        leaves = []
        for path, t in flat:
            key = "['params']" + jax.tree_util.keystr(path)
            if key not in named or named[key].shape != t.shape:
                raise CheckpointError(f"checkpoint step {step} in {ck.directory} has no parameter {key} of shape {t.shape}")
            leaves.append(named[key])
        params = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
        return cfg, tc, params, {"stage": stage, "step": int(step)}
    raise CheckpointError(f"no checkpoint found under {out} (stages {list(tc.stages())})")
