"""Closed-loop simulation: sense -> controller step -> plant step, as ``lax.scan`` over time,
``vmap`` over scenes, chunked so memory stays bounded, and sharded over devices.

    obs = sense(cfg, scene, state, t, key)
    state' = plant_step(cfg, state, u)
    traj, metrics = rollout(cfg, params, scene, key)          # one episode
    metrics = run_batch(cfg, params, scenes, keys)            # many, chunked and sharded

Episode events (docs/simulation.md) are masks carried in the scan state; an episode that ended
keeps a frozen state (the plant and the controller stop updating, inputs are zero):

* collision: the true distance from the robot footprint (radius r_rob) to the nearest obstacle
  surface is negative;
* lost: some feature has been outside the image (or behind the camera) for ``sim.lost_time``;
* success: the RMS pixel error has stayed <= ``sim.success_px`` for ``sim.success_hold``; ends
  the episode when ``sim.end_on_success`` (else the episode goes on and success is kept);
* stall: the base has been slower than ``sim.stall_speed`` for ``sim.stall_time`` while the RMS
  error is above ``sim.success_px`` (paper A's "gimbal-only" local minimum);
* otherwise the episode runs out of time.

The plant is the same kinematic model the controller uses (eq. 8 with input saturation); the target
moves as ``scene.target_points_at(t)``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

from . import camera, controller as ctl, kinematics as kin, lidar
from .config import Config
from .scene import Scene, target_points_at

OUTCOMES = ("running", "success", "collision", "stall", "lost")


@struct.dataclass
class Trajectory:
    states: Array  # (T+1, 5)
    s: Array  # (T+1, 8) true pixels (noise-free)
    visible: Array  # (T+1, 4)
    u: Array  # (T, 4)
    clearance: Array  # (T+1,) true footprint clearance (m)
    active: Array  # (T,) the episode was still running at this step
    info: ctl.StepInfo  # stacked over T
    target: Array  # (T+1, 3, 4) target points


@struct.dataclass
class Events:
    """Event masks and counters carried through the scan."""

    done: Array
    success: Array
    collision: Array
    stall: Array
    lost: Array
    success_run: Array  # consecutive steps within success_px
    stall_run: Array
    lost_run: Array
    t_success: Array  # first time (s) success was declared, inf if never


@struct.dataclass
class EpisodeMetrics:
    """Per-episode figures (docs/simulation.md)."""

    success: Array
    collision: Array
    stall: Array
    lost: Array
    steps: Array  # steps the episode ran
    fov_violation_steps: Array  # steps with any feature outside the image
    qp_failures: Array  # solves that fell back because the QP failed
    qp_solves: Array
    min_clearance_m: Array
    rmse_px: Array  # RMS over active steps and coordinates
    final_error_px: Array  # RMS at the end
    time_to_success_s: Array  # inf if never
    goal_distance_m: Array  # base distance to the desired pose at the end (moves with a moving target)
    reached_goal: Array  # goal_distance_m <= sim.goal_radius ("target region")
    path_length_m: Array
    control_effort: Array  # sum_k ||u_k||^2 dt
    valid: Array  # scene was a valid draw
    rms_px_t: Array  # (T,) RMS pixel error after each step (held after the episode ended)


def sense(cfg: Config, scene: Scene, state: Array, t: Array, key: Array) -> tuple[ctl.Observation, camera.Projection]:
    """Camera pixels (with Gaussian pixel noise) and the lidar scan at ``state`` and time ``t``."""
    dtype = state.dtype
    k_px, k_lidar = jax.random.split(key)
    K = camera.Intrinsics.from_config(cfg.camera, dtype)
    geom = kin.Geometry.from_config(cfg.robot, dtype)
    P = target_points_at(scene, t)
    proj = camera.project(K, kin.points_in_camera(state, geom, P), cfg.camera.min_depth)
    noise = cfg.sim.pixel_noise_std * jax.random.normal(k_px, (8,), dtype)
    scan = lidar.scan(scene, state[:3], cfg.lidar, k_lidar if cfg.lidar.range_noise_std > 0 else None)
    return ctl.Observation(s=proj.s + noise, visible=proj.visible, lidar=scan, state=state), proj


def plant_step(cfg: Config, state: Array, u: Array) -> Array:
    limits = kin.Limits.from_config(cfg.robot, state.dtype)
    return kin.integrate(state, u, cfg.sim.dt, limits)


def true_clearance(cfg: Config, scene: Scene, state: Array) -> Array:
    """Distance from the robot footprint (radius r_rob) to the nearest obstacle surface (m)."""
    return lidar.distance_to_obstacles(scene, state[:2]) - cfg.robot.radius


def rms_px(s: Array, s_star: Array) -> Array:
    return jnp.sqrt(jnp.mean((s - s_star) ** 2, axis=-1))


def _steps(cfg: Config, seconds: float) -> int:
    return max(1, int(math.ceil(seconds / cfg.sim.dt - 1e-9)))


def update_events(cfg: Config, ev: Events, t: Array, err: Array, speed: Array, all_visible: Array, clearance: Array) -> Events:
    """Advance the event masks by one step (only while the episode runs)."""
    sc = cfg.sim
    run = ~ev.done
    good = err <= sc.success_px
    success_run = jnp.where(good, ev.success_run + 1, 0)
    stall_run = jnp.where((speed < sc.stall_speed) & ~good, ev.stall_run + 1, 0)
    lost_run = jnp.where(all_visible, 0, ev.lost_run + 1)
    succ_now = success_run >= _steps(cfg, sc.success_hold) if sc.success_hold > 0 else good
    collision = clearance < 0
    stall = stall_run >= _steps(cfg, sc.stall_time)
    lost = lost_run >= _steps(cfg, sc.lost_time)
    new_success = ev.success | (run & succ_now)
    t_success = jnp.where(run & succ_now & ~ev.success, t, ev.t_success)
    ended = collision | lost | stall | (succ_now & sc.end_on_success)
    keep = lambda new, old: jnp.where(run, new, old)  # noqa: E731
    return Events(
        done=ev.done | (run & ended),
        success=new_success,
        collision=ev.collision | (run & collision),
        stall=ev.stall | (run & stall & ~collision),
        lost=ev.lost | (run & lost & ~collision),
        success_run=keep(success_run, ev.success_run),
        stall_run=keep(stall_run, ev.stall_run),
        lost_run=keep(lost_run, ev.lost_run),
        t_success=t_success,
    )


def _episode(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int, controller_step=None):
    """The scan of one episode; returns per-step outputs and the final carry. The controller is
    ``cfg.controller.name`` (``controllers.py``; its config overrides are applied here)."""
    from . import controllers

    dtype = scene.start_state.dtype
    cfg = controllers.configure(cfg)
    init_fn, policy_step = controllers.policy(cfg)
    step_fn = controller_step or (lambda p, c, o, sc: policy_step(cfg, p, c, o, sc.s_star, sc.Z_star))
    x0 = scene.start_state
    keys = jax.random.split(key, steps + 1)
    obs0, proj0 = sense(cfg, scene, x0, jnp.zeros((), dtype), keys[0])
    c0 = init_fn(cfg, params, obs0, dtype)
    zero_i = jnp.zeros((), jnp.int32)
    ev0 = Events(
        done=~scene.valid, success=jnp.asarray(False), collision=jnp.asarray(False), stall=jnp.asarray(False),
        lost=jnp.asarray(False), success_run=zero_i, stall_run=zero_i, lost_run=zero_i,
        t_success=jnp.asarray(jnp.inf, dtype),
    )

    def body(carry, k):
        x, cs, obs, ev = carry
        active = ~ev.done
        u, cs_new, info = step_fn(params, cs, obs, scene)
        u = jnp.where(active, u, 0.0)
        x1 = jnp.where(active, plant_step(cfg, x, u), x)
        cs_new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), cs_new, cs)
        t1 = (k + 1).astype(dtype) * cfg.sim.dt
        obs1, proj1 = sense(cfg, scene, x1, t1, keys[k + 1])
        clr = true_clearance(cfg, scene, x1)
        err = rms_px(proj1.s, scene.s_star)
        ev1 = update_events(cfg, ev, t1, err, jnp.abs(u[0]), jnp.all(proj1.visible), clr)
        out = (x1, proj1.s, proj1.visible, u, clr, active, info, target_points_at(scene, t1))
        return (x1, cs_new, obs1, ev1), out

    carry, outs = jax.lax.scan(body, (x0, c0, obs0, ev0), jnp.arange(steps))
    head = (x0, proj0.s, proj0.visible, true_clearance(cfg, scene, x0), target_points_at(scene, jnp.zeros((), dtype)))
    return head, outs, carry


def _metrics(cfg: Config, scene: Scene, head, outs, carry) -> EpisodeMetrics:
    x0, s0, _, clr0, _ = head
    xs, ss, vis, us, clr, active, info, _ = outs
    ev = carry[3]
    dt = cfg.sim.dt
    act = active.astype(xs.dtype)
    n_act = jnp.maximum(jnp.sum(act), 1.0)
    err2 = jnp.mean((ss - scene.s_star) ** 2, axis=-1)
    path = jnp.concatenate([x0[None, :2], xs[:, :2]])
    seg = jnp.linalg.norm(jnp.diff(path, axis=0) + 0.0, axis=-1)
    failed = (info.flags & ctl.FLAG_QP_FAILED) > 0
    last = jnp.maximum(jnp.sum(active.astype(jnp.int32)) - 1, 0)
    t_end = (last + 1).astype(xs.dtype) * dt
    from .scene import target_offset

    goal_xy = scene.desired_state[:2] + target_offset(scene, t_end)[:2]
    goal_dist = jnp.linalg.norm(xs[last, :2] - goal_xy)
    return EpisodeMetrics(
        success=ev.success,
        collision=ev.collision,
        stall=ev.stall,
        lost=ev.lost,
        steps=jnp.sum(active.astype(jnp.int32)),
        fov_violation_steps=jnp.sum((active & ~jnp.all(vis, axis=-1)).astype(jnp.int32)),
        qp_failures=jnp.sum((active & failed).astype(jnp.int32)),
        qp_solves=jnp.sum(active.astype(jnp.int32)),
        min_clearance_m=jnp.minimum(clr0, jnp.min(jnp.where(active, clr, jnp.inf))),
        rmse_px=jnp.sqrt(jnp.sum(act * err2) / n_act),
        final_error_px=jnp.sqrt(err2[last]),
        time_to_success_s=ev.t_success,
        goal_distance_m=goal_dist,
        reached_goal=goal_dist <= cfg.sim.goal_radius,
        path_length_m=jnp.sum(act * seg),
        control_effort=jnp.sum(act * jnp.sum(us**2, axis=-1)) * dt,
        valid=scene.valid,
        rms_px_t=jnp.sqrt(err2),
    )


@functools.partial(jax.jit, static_argnums=(0, 4))
def rollout(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int | None = None):
    """One closed-loop episode of ``steps`` (default ``cfg.sim.steps``) control steps.

    Returns ``(Trajectory, EpisodeMetrics)``.
    """
    steps = cfg.sim.steps if steps is None else steps
    head, outs, carry = _episode(cfg, params, scene, key, steps)
    x0, s0, v0, c0, P0 = head
    xs, ss, vis, us, clr, active, info, Ps = outs
    traj = Trajectory(
        states=jnp.concatenate([x0[None], xs]),
        s=jnp.concatenate([s0[None], ss]),
        visible=jnp.concatenate([v0[None], vis]),
        u=us,
        clearance=jnp.concatenate([c0[None], clr]),
        active=active,
        info=info,
        target=jnp.concatenate([P0[None], Ps]),
    )
    return traj, _metrics(cfg, scene, head, outs, carry)


def episode_metrics(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int | None = None) -> EpisodeMetrics:
    """Metrics of one episode without keeping the trajectory (what sweeps vmap)."""
    steps = cfg.sim.steps if steps is None else steps
    head, outs, carry = _episode(cfg, params, scene, key, steps)
    return _metrics(cfg, scene, head, outs, carry)


def _batched_metrics(cfg: Config, params, scenes: Scene, keys: Array, steps: int):
    f = lambda sk: episode_metrics(cfg, params, sk[0], sk[1], steps)  # noqa: E731
    if cfg.sim.batching == "map":
        return jax.lax.map(f, (scenes, keys), batch_size=cfg.sim.map_batch)
    return jax.vmap(f)((scenes, keys))


def scene_mesh(devices=None):
    """A 1-D device mesh over the scene axis ("scenes")."""
    devices = jax.devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), ("scenes",))


@functools.lru_cache(maxsize=16)
def make_batch_fn(cfg: Config, steps: int, mesh=None):
    """A jitted ``(params, scenes, keys) -> EpisodeMetrics`` for one chunk, sharded over ``mesh``
    along the scene axis (replicated params). The chunk size must divide by the device count."""
    fn = functools.partial(_batched_metrics, cfg, steps=steps)
    if mesh is None or mesh.size == 1:
        return jax.jit(lambda p, s, k: fn(p, s, k))
    P = jax.sharding.PartitionSpec
    shard = jax.sharding.NamedSharding(mesh, P("scenes"))
    repl = jax.sharding.NamedSharding(mesh, P())
    return jax.jit(lambda p, s, k: fn(p, s, k), in_shardings=(repl, shard, shard), out_shardings=shard)


def pad_to(tree, n: int):
    """Pad the leading axis of every leaf to length ``n`` by repeating the last entry."""
    def pad(a):
        extra = n - a.shape[0]
        return a if extra == 0 else jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


_COMPILED: dict = {}  # compiled chunk functions, by (function, shapes): a second sweep does not recompile


def run_batch(cfg: Config, params, scenes: Scene, keys: Array, steps: int | None = None, mesh=None, progress=None, timings=None):
    """Metrics for every scene, in chunks of ``sim.chunk_size`` (rounded up to a multiple of the
    device count), each chunk one jitted, vmapped (and sharded) call. Identical per scene whatever
    the chunking or sharding. ``progress(done, total)`` is called after each chunk; ``timings``
    (a dict), if given, receives ``compile_s`` and ``run_s``."""
    import time

    steps = cfg.sim.steps if steps is None else steps
    n = int(keys.shape[0])
    ndev = 1 if mesh is None else mesh.size
    chunk = int(math.ceil(min(cfg.sim.chunk_size, n) / ndev) * ndev)
    fn = make_batch_fn(cfg, steps, mesh)
    compiled = None
    parts = []
    t_compile = t_run = 0.0
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        sl = lambda a: a[start:stop]  # noqa: E731
        sc = pad_to(jax.tree_util.tree_map(sl, scenes), chunk)
        ks = pad_to(sl(keys), chunk)
        if compiled is None:
            t0 = time.perf_counter()
            sig = (fn, chunk, str(jax.tree_util.tree_structure((params, sc))),
                   tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves((params, sc, ks))))
            compiled = _COMPILED.get(sig)
            if compiled is None:
                compiled = _COMPILED[sig] = fn.lower(params, sc, ks).compile()
            t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = compiled(params, sc, ks)
        parts.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[: stop - start], out))
        t_run += time.perf_counter() - t0
        if progress is not None:
            progress(stop, n)
    if timings is not None:
        timings.update(compile_s=t_compile, run_s=t_run)
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
