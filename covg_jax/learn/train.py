"""Offline pretraining of the learned parts of CoVG-MPC over batched closed-loop rollouts: the run loop.

Modules by concern: ``settings`` (the ``train:`` section), ``rollout`` (slots and windows of the sweeps' own
episode loop, the start buffers' collection), ``sharding`` (slots over devices and processes), ``buffers``
(the saved start buffers), ``objectives`` (J, the TD loss, validation figures), ``stage`` / ``stages`` and one
file per stage (``stage_critic``, ``stage_rbf``, ``stage_context``), ``history`` (history, curves, run.json); this module runs
the stages (resume, checkpoints, progress, data parallelism across processes).

Stages (``train.mode``: ``critic`` = stage 1 only, ``both`` = stage 1 then stage 2, ``context`` = the
context map of D10-D11 by gradients through windows, learn/stage_context.py, alone):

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

import functools
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax import distributed as dist
from covg_jax.config import Config, ConfigError
from covg_jax.control import controller as ctl
from covg_jax.learn import stages
from covg_jax.learn.buffers import build_buffers, cached_buffers, cast_floats, cast_params  # noqa: F401
from covg_jax.learn.checkpoint import Checkpointer, CheckpointError
from covg_jax.learn.history import (check_run_config, history_path, host_floats, load_history, load_run_config,  # noqa: F401
                                    save_history, save_run_config, write_curves)
from covg_jax.learn.objectives import closed_loop_costs, objective, td_loss_masked, window_metrics  # noqa: F401
from covg_jax.learn.rollout import (Slot, StepOut, collect_buffer, episode_keys_and_faults, initial_slots, run_windows,  # noqa: F401
                                    sample_slots, slot_window, with_critic)
from covg_jax.learn.settings import TrainConfig, load_train_config, train_config_from_dict  # noqa: F401
from covg_jax.learn.sharding import over_slots, pad_dead, padded, sharded_map  # noqa: F401
from covg_jax.sim import episode as sim

STAGES = stages.ORDER

# what this module gives from the modules by concern (the names the pipeline, its tests and experiments use)
__all__ = ["STAGES", "Slot", "StepOut", "TrainConfig", "build_buffers", "cached_buffers", "cast_floats", "cast_params",
           "check_run_config", "closed_loop_costs", "collect_buffer", "episode_keys_and_faults", "final_params", "history_path",
           "initial_slots", "initial_state", "load_run_config", "load_train_config", "objective", "over_slots", "pad_dead", "padded",
           "run_windows", "sample_slots", "save_run_config", "sharded_map", "slot_window", "td_loss_masked", "train",
           "train_config_from_dict", "window_metrics", "with_critic"]


@functools.lru_cache(maxsize=8)
def _validate_fn(cfg: Config, tc: TrainConfig):
    gamma = cfg.controller.adp.gamma

    def val(params, slots):
        slots = with_critic(slots, params.critic)
        _, outs = run_windows(cfg, tc, params, slots, tc.val_window, cfg.sim.map_batch)
        return window_metrics(tc, params.critic, outs, gamma, windows=slots.x.shape[0])

    return jax.jit(val)


def initial_state(cfg: Config, tc: TrainConfig, stage: str, params: ctl.ControllerParams) -> dict:
    """The learner state of ``stage`` at update 0 (``learn.stage``): its own init on ``params`` in
    the stage's dtype, with its key folded out of ``train.seed`` by the stage's place."""
    st = stages.get(stage)
    key = jax.random.fold_in(jax.random.PRNGKey(tc.seed), stages.ORDER.index(stage))
    return st.init(cfg, tc, cast_params(params, st.dtype(tc)), key)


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
    out, mesh, writer = _open_run(cfg, tc, Path(out), resume, raw)
    params = ctl.init_params(cfg, jnp.float32)
    summary: dict = {"stages": {}, "out": str(out), "processes": jax.process_count(), "devices": mesh.size}
    budget = [stop_after]  # updates this call may still run (None: no limit), over every stage
    buffers = _Buffers(cfg, tc, out)
    for stage in tc.stages():
        run = _StageRun(cfg, tc, out, stage, params, resume, mesh, writer)
        if not run.complete:
            run.run(buffers, budget, progress, checkpoint_at_stop)
        params, summary["stages"][stage] = run.params(), run.summary
        if run.interrupted:
            summary["interrupted"] = True
            break
    summary["params"] = params
    return summary


def _open_run(cfg: Config, tc: TrainConfig, out: Path, resume: bool, raw: dict | None):
    """Check the settings and the output folder (a fresh run refuses one with checkpoints, a resume
    needs one with the same settings), write ``run.json``; ``(out, mesh, writer)``."""
    tc.check()
    if any(tc.stage_dtype(s) == jnp.float64 for s in tc.stages()):
        jax.config.update("jax_enable_x64", True)
    dist.check_shared_folder(out)  # every process reads and writes the checkpoints through it
    writer = dist.is_writer()
    held = [s for s in tc.stages() if Checkpointer(out / s / "ckpt").scan()[0]]
    if resume:
        check_run_config(out, cfg, tc)
        if not held:
            raise CheckpointError(f"--resume: no checkpoint found under {out} (looked in {[str(out / s / 'ckpt') for s in tc.stages()]})")
    else:
        if held:
            raise CheckpointError(f"{out} already holds checkpoints ({held}): pass --resume to continue, or choose another --out")
        if writer:
            save_run_config(out, cfg, tc, raw or {})
    return out, sim.scene_mesh(), writer


class _Buffers:
    """The start buffers, collected (or read from ``out/buffers``) once, in the first stage's dtype,
    on first use; each stage gets them cast to its own."""

    def __init__(self, cfg: Config, tc: TrainConfig, out: Path):
        self.cfg, self.tc, self.out, self.base, self.seconds = cfg, tc, out, None, 0.0

    def get(self, dtype):
        t0 = time.perf_counter()
        if self.base is None:
            self.base = cached_buffers(self.cfg, self.tc, self.out)
        bufs = tuple(cast_floats(b, dtype) for b in self.base)
        self.seconds = time.perf_counter() - t0
        return bufs


class _StageRun:
    """One stage of a run: its learner state (restored from its newest checkpoint on a resume), its
    history rows, checkpoints, validation and progress bar."""

    def __init__(self, cfg, tc, out: Path, stage: str, params, resume: bool, mesh, writer: bool):
        self.cfg, self.tc, self.out, self.stage, self.mesh, self.writer = cfg, tc, out, stage, mesh, writer
        self.impl = stages.get(stage)
        self.n_updates = self.impl.updates(tc)
        self.ck = Checkpointer(out / stage / "ckpt", keep=tc.keep)
        state = initial_state(cfg, tc, stage, params)
        self.start = 0
        if resume and self.ck.scan()[0]:
            self.start, state, _ = self.ck.restore_latest(state)
        self.state = dist.replicate(jax.tree_util.tree_map(jnp.asarray, state), mesh)
        self.rows = load_history(out, stage, self.start) if self.start else []
        self.saved = self.start  # the newest checkpointed update of this stage
        self.complete = self.start >= self.n_updates
        self.interrupted = False
        self.summary: dict = {"updates": self.start, "resumed_complete": True}
        if self.complete:
            if writer:
                write_curves(out, stage, self.rows, self.impl.loss_title)  # a kill after the last checkpoint may have left the CSV behind
            self.ck.close()

    def params(self):
        return jax.device_get(self.state["params"])

    def checkpoint(self, st, solo: bool = False) -> None:
        # the history first: a run killed after the checkpoint must find that checkpoint's rows (a
        # resume keeps the rows up to its step and drops later ones)
        if self.writer or solo:
            save_history(self.out, self.stage, self.rows)
        c = Checkpointer(self.out / self.stage / "ckpt", keep=self.tc.keep, solo=True) if solo else self.ck
        try:
            c.save(int(st["step"]), st, extra={"stage": self.stage})
        finally:
            if solo:
                c.close()
        if self.writer or solo:
            write_curves(self.out, self.stage, self.rows, self.impl.loss_title)

    def run(self, buffers: _Buffers, budget: list, progress: bool, checkpoint_at_stop: bool) -> None:
        """The stage's updates from where it stands, validated every ``val_every``, checkpointed every
        ``checkpoint_every`` (and at the end, and at a stop with ``checkpoint_at_stop``), while the
        call's ``budget`` of updates lasts; a lost process ends it with :class:`distributed.LostProcess`."""
        cfg, tc, stage, n = self.cfg, self.tc, self.stage, self.n_updates
        t0 = time.perf_counter()
        train_buf, val_buf = buffers.get(self.impl.dtype(tc))
        t_buf = buffers.seconds
        val_slots = dist.replicate(sample_slots(val_buf, jax.random.PRNGKey(tc.val_seed + 7919), tc.val_batch), self.mesh)
        train_buf = dist.replicate(train_buf, self.mesh)
        update, validate = self.impl.update_fn(cfg, tc), _validate_fn(cfg, tc)
        bar = None
        if progress and self.writer:
            from tqdm import tqdm

            bar = tqdm(total=n, initial=self.start, unit="update", desc=f"train {stage}", dynamic_ncols=True)
        t_upd, last_val = 0.0, {}
        can_run = lambda: budget[0] is None or budget[0] > 0  # noqa: E731
        # a stop from the heartbeat thread: reads ``state`` and ``saved`` as they are then
        dist.on_lost(lambda missing: _save_after_loss(missing, stage, self.state, self.saved, self.checkpoint))
        try:
            if self.start == 0 and n > 0 and can_run():  # the starting point of the curves
                last_val = host_floats(validate(self.state["params"], val_slots))
                self.rows.append({"update": 0, **{f"val_{k}": v for k, v in last_val.items()}, "wall_s": time.perf_counter() - t0})
            for i in range(self.start, n):
                if not can_run():
                    break
                tu = time.perf_counter()
                new, m = update(self.state, train_buf)
                m = host_floats(m)  # a collective that failed (a lost process) raises here ...
                self.state = jax.block_until_ready(new)  # ... or here: ``state`` stays the last completed update
                t_upd += time.perf_counter() - tu
                if budget[0] is not None:
                    budget[0] -= 1
                row = {"update": i + 1, **m, "wall_s": time.perf_counter() - t0}
                self.rows.append(row)
                if (i + 1) % tc.val_every == 0 or i + 1 == n:
                    last_val = host_floats(validate(self.state["params"], val_slots))
                    row.update({f"val_{k}": v for k, v in last_val.items()})
                if (i + 1) % tc.checkpoint_every == 0 or i + 1 == n:
                    self.checkpoint(self.state)
                    self.saved = i + 1
                if bar is not None:
                    post = {"loss": f"{m['loss']:.3g}"}
                    if last_val:
                        post.update(val_J=f"{last_val['objective']:.3g}", val_td=f"{last_val['td_loss']:.3g}", val_coll=f"{last_val['collision_rate']:.2f}")
                    bar.set_postfix(post)
                    bar.update(1)
            if checkpoint_at_stop and int(self.state["step"]) > self.saved:
                self.checkpoint(self.state)
                self.saved = int(self.state["step"])
        except Exception as exc:  # noqa: BLE001 - across processes every failure of a collective means a lost peer
            if not dist.enabled() or isinstance(exc, (ConfigError, CheckpointError)):
                raise
            err = exc if isinstance(exc, dist.LostProcess) else dist.lost(exc, outcome="stopping")
            note = _save_after_loss(err.missing, stage, self.state, self.saved, self.checkpoint)
            raise dist.restate(err, "stopping" + note) from None
        finally:
            dist.on_lost(None)
            if bar is not None:
                bar.close()
            self.ck.close()
        step = int(jax.device_get(self.state["step"]))
        self.summary = {
            "updates": step, "buffer_s": t_buf, "update_s": t_upd,
            "updates_run": len([r for r in self.rows if r["update"] > self.start and "loss" in r]),
            "last": self.rows[-1] if self.rows else None,
            "buffer_entries": int(train_buf.alive.shape[0]), "buffer_alive": int(np.sum(jax.device_get(train_buf.alive))),
        }
        self.interrupted = step < n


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
