"""Closed-loop simulation: sense -> controller step -> plant step, as ``lax.scan`` over time,
``vmap`` over scenes, chunked so memory stays bounded, and sharded over devices.

    obs = sense(cfg, scene, state, t, key)
    state' = plant_step(cfg, state, u)
    traj, metrics = rollout(cfg, params, scene, key)          # one episode
    metrics = run_batch(cfg, params, scenes, keys)            # many: chunked, sharded, in time segments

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

Every episode ends with exactly one failure reason (:data:`REASONS`, ``EpisodeMetrics.reason``):
``success``; ``collision``; ``lost``; a stall split four ways by the state it ends in: ``spin``
(|omega| >= ``sim.spin_omega`` for at least half of the stall window: turning in place),
``stall_near_goal`` (base within ``sim.goal_radius`` of the goal), ``stall_blocked`` (the
noise-free forward corridor margin m_c of eq. 10 at the final pose is <= ``sim.blocked_distance``:
an obstacle within r_f + that distance ahead of the footprint), ``stall_open`` (any other stall);
``timeout`` (time ran out with none of these). Precedence when two events fall on one step:
collision, lost, success, spin/stall.

The plant is the same kinematic model the controller uses (eq. 8 with input saturation); the target
moves as ``scene.target_points_at(t)``.

Faults (``faults.py``, docs/robustness.md): ``rollout``, ``episode_metrics`` and ``run_batch`` take
one ``faults.FaultParams`` per scene (traced, so one compile serves every fault kind and level), or
realise the config's ``faults`` section; with every magnitude zero the result is bit-identical to
the fault-free program (tests/test_faults.py).
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

from covg_jax import distributed as dist
from covg_jax.model import camera, kinematics as kin, lidar, system as system_mod
from covg_jax.control import controller as ctl
from covg_jax.config import Config
from covg_jax.model.scene import Scene, target_points_at

OUTCOMES = ("running", "success", "collision", "stall", "lost")
REASONS = ("success", "collision", "lost", "stall_near_goal", "stall_blocked", "stall_open", "spin", "timeout")
REASON_CODE = {r: i for i, r in enumerate(REASONS)}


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
    u_applied: Array  # (T, 4) the input the plant realised (== u without actuator faults, faults.actuate)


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
    spin_run: Array  # steps of the current stall run with |omega| >= sim.spin_omega
    spin: Array  # the stall that ended the episode was a spin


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
    reason: Array  # int: index into REASONS, the one reason the episode ended
    final_corridor_m: Array  # noise-free forward corridor margin m_c (eq. 10) at the final pose (m)
    rms_px_t: Array  # (T,) RMS pixel error after each step (held after the episode ended)


def sense(cfg: Config, scene: Scene, state: Array, t: Array, key: Array, faults=None, system=None) -> tuple[ctl.Observation, camera.Projection]:
    """Camera pixels (with Gaussian pixel noise) and the lidar scan at ``state`` and time ``t``.

    ``faults`` (a ``faults.FaultParams``, optional): :func:`sensor_faults` applied to the result.
    ``system``: the robot model (``model.system``; built from ``cfg`` when not given)."""
    dtype = state.dtype
    k_px, k_lidar = jax.random.split(key)
    sy = system_mod.of(cfg, dtype, system)
    K, geom = sy.K, sy.geom
    P = target_points_at(scene, t)
    proj = camera.project(K, kin.points_in_camera(state, geom, P), cfg.camera.min_depth)
    noise = cfg.sim.pixel_noise_std * jax.random.normal(k_px, (8,), dtype)
    scan = lidar.scan(scene, state[:3], cfg.lidar, k_lidar if cfg.lidar.range_noise_std > 0 else None)
    obs = ctl.Observation(s=proj.s + noise, visible=proj.visible, lidar=scan, state=state)
    if faults is None:
        return obs, proj
    return sensor_faults(cfg, scene, state, t, key, faults, obs, proj, sy)


def sensor_faults(cfg: Config, scene: Scene, state: Array, t: Array, key: Array, faults, obs: ctl.Observation,
                  proj: camera.Projection, system=None) -> tuple[ctl.Observation, camera.Projection]:
    """The fault-free ``(obs, proj)`` of :func:`sense` made faulty (``faults.py``): with an
    intrinsics error the camera projects with its true intrinsics (the same pixel-noise draw);
    then extra pixel noise, feature dropouts and the marker occlusion; lidar beam dropouts and
    spurious returns. Per-step randomness from ``fold_in(key, faults.FAULT_STREAM)``, so the
    fault-free noise of ``key`` is unchanged. The returned projection is the true camera's,
    noise-free and without dropouts (what the events judge). Every fault acts by a select, an
    addition of 0 or a factor 1, so zero faults return ``(obs, proj)`` bit for bit."""
    from covg_jax.sim import faults as flt

    dtype = state.dtype
    k_px, _ = jax.random.split(key)
    k_fpx, k_fdrop, k_flidar = jax.random.split(jax.random.fold_in(key, flt.FAULT_STREAM), 3)
    sy = system_mod.of(cfg, dtype, system)
    geom = sy.geom
    K_true = flt.true_intrinsics(faults, sy.K)
    proj_t = camera.project(K_true, kin.points_in_camera(state, geom, target_points_at(scene, t)), cfg.camera.min_depth)
    miscal = jnp.any(faults.intrinsics != 1.0)
    proj = jax.tree_util.tree_map(lambda a, b: jnp.where(miscal, a, b), proj_t, proj)
    noise = cfg.sim.pixel_noise_std * jax.random.normal(k_px, (8,), dtype)
    s = jnp.where(miscal, proj_t.s + noise, obs.s) + flt.pixel_noise(faults, k_fpx, dtype)
    s, visible = flt.corrupt_features(faults, t, s, proj.visible, k_fdrop)
    scan = flt.corrupt_scan(faults, obs.lidar, k_flidar, cfg.lidar.max_range, cfg.lidar.offset_x)
    return ctl.Observation(s=s, visible=visible, lidar=scan, state=obs.state), proj


def plant_step(cfg: Config, state: Array, u: Array, system=None) -> Array:
    """One step of the plant under the realised input ``u`` (eq. 8; actuator faults are applied
    before, by ``faults.actuate``)."""
    sy = system_mod.of(cfg, state.dtype, system)
    return kin.integrate(state, u, cfg.sim.dt, sy.limits)


def true_clearance(cfg: Config, scene: Scene, state: Array) -> Array:
    """Distance from the robot footprint (radius r_rob) to the nearest obstacle surface (m)."""
    return lidar.distance_to_obstacles(scene, state[:2]) - cfg.robot.radius


def rms_px(s: Array, s_star: Array) -> Array:
    return jnp.sqrt(jnp.mean((s - s_star) ** 2, axis=-1))


def _steps(cfg: Config, seconds: float) -> int:
    return max(1, int(math.ceil(seconds / cfg.sim.dt - 1e-9)))


def update_events(cfg: Config, ev: Events, t: Array, err: Array, speed: Array, all_visible: Array, clearance: Array,
                  turn_rate: Array | None = None) -> Events:
    """Advance the event masks by one step (only while the episode runs). ``turn_rate``: |omega|
    applied on the step (for the spin reason; 0 when not given)."""
    sc = cfg.sim
    run = ~ev.done
    good = err <= sc.success_px
    success_run = jnp.where(good, ev.success_run + 1, 0)
    slow = (speed < sc.stall_speed) & ~good
    stall_run = jnp.where(slow, ev.stall_run + 1, 0)
    turning = jnp.zeros((), bool) if turn_rate is None else turn_rate >= sc.spin_omega
    spin_run = jnp.where(slow, ev.spin_run + turning.astype(ev.spin_run.dtype), 0)
    lost_run = jnp.where(all_visible, 0, ev.lost_run + 1)
    succ_now = success_run >= _steps(cfg, sc.success_hold) if sc.success_hold > 0 else good
    collision = clearance < 0
    stall = stall_run >= _steps(cfg, sc.stall_time)
    lost = lost_run >= _steps(cfg, sc.lost_time)
    new_success = ev.success | (run & succ_now)
    t_success = jnp.where(run & succ_now & ~ev.success, t, ev.t_success)
    ended = collision | lost | stall | (succ_now & sc.end_on_success)
    keep = lambda new, old: jnp.where(run, new, old)  # noqa: E731
    new_stall = run & stall & ~collision
    return Events(
        done=ev.done | (run & ended),
        success=new_success,
        collision=ev.collision | (run & collision),
        stall=ev.stall | new_stall,
        lost=ev.lost | (run & lost & ~collision),
        success_run=keep(success_run, ev.success_run),
        stall_run=keep(stall_run, ev.stall_run),
        lost_run=keep(lost_run, ev.lost_run),
        t_success=t_success,
        spin_run=keep(spin_run, ev.spin_run),
        spin=ev.spin | (new_stall & (2 * spin_run >= stall_run)),
    )


def initial_events(valid: Array = True, dtype=jnp.float32) -> Events:
    """The events at t = 0 (an invalid scene starts done)."""
    zero_i = jnp.zeros((), jnp.int32)
    false = jnp.asarray(False)
    return Events(done=~jnp.asarray(valid), success=false, collision=false, stall=false, lost=false, success_run=zero_i,
                  stall_run=zero_i, lost_run=zero_i, t_success=jnp.asarray(jnp.inf, dtype), spin_run=zero_i, spin=false)


def end_reason(ev: Events, near_goal: Array, corridor_margin: Array, blocked_distance: float) -> Array:
    """The one reason (index into :data:`REASONS`) an episode with final events ``ev`` ended
    (precedence: collision, lost, success, then the stall kinds, else timeout)."""
    c = REASON_CODE
    stall_kind = jnp.where(ev.spin, c["spin"], jnp.where(near_goal, c["stall_near_goal"],
                           jnp.where(corridor_margin <= blocked_distance, c["stall_blocked"], c["stall_open"])))
    r = jnp.where(ev.stall, stall_kind, c["timeout"])
    r = jnp.where(ev.success, c["success"], r)
    r = jnp.where(ev.lost, c["lost"], r)
    r = jnp.where(ev.collision, c["collision"], r)
    return r.astype(jnp.int32)


def episode_fns(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int, controller_step=None,
                 faults=None):
    """``(init, body)`` of one episode of ``steps`` steps: ``init() -> (head, carry)`` senses at
    t = 0 and initialises the controller and events; ``body(carry, k) -> (carry, out)`` is the
    scan step at global step ``k`` (a time segment scans ``k0 + arange(seg)``; a step
    ``k >= steps``, padding a ragged last segment, is inactive and leaves the carry's events as
    they are). The controller is ``cfg.controller.name`` (``controllers.py``; its config
    overrides are applied here).

    ``faults`` (a ``faults.FaultParams``, optional; ``scene.s_star`` already the taught one, see
    :func:`faulted_scene`): sensing faults in :func:`sense`; the controller is given the biased
    depths (Z* and its initial estimate); the plant applies ``faults.actuate`` (delay buffer in the
    carry, gain mismatch, wheel slip) to the command, and the stall event sees the realised speed.
    Without ``faults`` the program is exactly the fault-free one.

    The one closed loop of the project: the sweeps scan ``body`` over whole episodes and the
    training windows (``learn/train.py``) over a few steps from a buffered carry, so both see the
    same faults path and termination rules."""
    from covg_jax.control import controllers

    dtype = scene.start_state.dtype
    cfg = controllers.configure(cfg)
    init_fn, policy_step = controllers.policy(cfg)
    # the robot model (model.system), built at the top of each traced piece (init, the scan body) and
    # handed to the sensor, the plant and the controller; built outside the body it would enter the
    # loop as operands instead of constants and change XLA's constant folding (float32 round-off)
    build = lambda: system_mod.System.from_config(cfg, dtype)  # noqa: E731
    if controller_step is None:
        def step_fn(p, c, o, sc, sy):
            return policy_step(cfg, p, c, o, sc.s_star, sc.Z_star, system=sy)
    else:
        def step_fn(p, c, o, sc, sy):
            return controller_step(p, c, o, sc)
    keys = jax.random.split(key, steps + 1)
    ctl_scene = scene
    if faults is not None:
        from covg_jax.sim import faults as flt

        ctl_scene = scene.replace(Z_star=flt.biased_depth(faults, scene.Z_star))
        act_keys = jax.random.split(jax.random.fold_in(key, flt.ACTUATOR_STREAM), steps)

    def init():
        sy = build()
        x0 = scene.start_state
        obs0, proj0 = sense(cfg, scene, x0, jnp.zeros((), dtype), keys[0], faults, sy)
        c0 = init_fn(cfg, params, obs0, dtype, scene=scene) if controllers.privileged(cfg) else init_fn(cfg, params, obs0, dtype)
        extra0 = ()
        if faults is not None:
            c0 = flt.bias_initial_depth(cfg, faults, c0)
            extra0 = (flt.init_buffer(dtype),)
        head = (x0, proj0.s, proj0.visible, true_clearance(cfg, scene, x0), target_points_at(scene, jnp.zeros((), dtype)))
        return head, (x0, c0, obs0, initial_events(scene.valid, dtype)) + extra0

    def body(carry, k):
        sy = build()
        x, cs, obs, ev = carry[:4]
        live = k < steps
        active = ~ev.done & live
        u_c, cs_new, info = step_fn(params, cs, obs, ctl_scene, sy)
        u = jnp.where(active, u_c, 0.0)
        u_applied, extra1 = u, ()
        if faults is not None:
            u_f, buf1 = flt.actuate(faults, carry[4], u_c, act_keys[jnp.minimum(k, steps - 1)])
            extra1 = (jnp.where(active, buf1, carry[4]),)
            # one plant step on the selected input, the same graph as the fault-free one: XLA
            # contracts a*b+c to an FMA depending on the graph around it, so anything else (even
            # a second plant step selected afterwards) does not reproduce the fault-free bits
            u_applied = jnp.where(active, jnp.where(flt.actuator_active(faults), u_f, u_c), 0.0)
        x1 = jnp.where(active, plant_step(cfg, x, u_applied, sy), x)
        cs_new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), cs_new, cs)
        t1 = (k + 1).astype(dtype) * cfg.sim.dt
        obs1, proj1 = sense(cfg, scene, x1, t1, keys[jnp.minimum(k + 1, steps)], faults, sy)
        # the scan enters the next step as data for reverse mode (training windows run this body:
        # ray casting is piecewise smooth in the pose, its derivative jumps where a beam changes
        # edge); the identity in the forward pass, so the sweeps' program is unchanged
        obs1 = obs1.replace(lidar=jax.lax.stop_gradient(obs1.lidar))
        clr = true_clearance(cfg, scene, x1)
        err = rms_px(proj1.s, scene.s_star)
        ev1 = update_events(cfg, ev.replace(done=~active), t1, err, jnp.abs(u_applied[0]), jnp.all(proj1.visible), clr,
                            jnp.abs(u_applied[1]))
        ev1 = ev1.replace(done=jnp.where(live, ev1.done, ev.done))
        out = (x1, proj1.s, proj1.visible, u, clr, active, info, target_points_at(scene, t1), u_applied)
        return (x1, cs_new, obs1, ev1) + extra1, out

    return init, body


def _episode(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int, controller_step=None, faults=None):
    """The scan of one episode (:func:`episode_fns`); returns ``(head, outs, carry)``: the
    sensing at t = 0, the per-step outputs and the final carry."""
    init, body = episode_fns(cfg, params, scene, key, steps, controller_step, faults)
    head, carry0 = init()
    carry, outs = jax.lax.scan(body, carry0, jnp.arange(steps))
    return head, outs, carry


def _metrics(cfg: Config, scene: Scene, head, outs, carry) -> EpisodeMetrics:
    x0, s0, _, clr0, _ = head
    xs, ss, vis, us, clr, active, info = outs[:7]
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
    from covg_jax.model.scene import target_offset

    goal_xy = scene.desired_state[:2] + target_offset(scene, t_end)[:2]
    goal_dist = jnp.linalg.norm(xs[last, :2] - goal_xy)
    x_end = jnp.where(jnp.sum(active.astype(jnp.int32)) > 0, xs[last], x0)
    clr_end = lidar.clearances(lidar.scan(scene, x_end[:3], cfg.lidar, None), cfg.robot.safety_radius,
                               cfg.lidar.corridor_half_width, cfg.lidar.max_range)
    reached = goal_dist <= cfg.sim.goal_radius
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
        reached_goal=reached,
        path_length_m=jnp.sum(act * seg),
        control_effort=jnp.sum(act * jnp.sum(us**2, axis=-1)) * dt,
        valid=scene.valid,
        reason=end_reason(ev, reached, clr_end.m_c, cfg.sim.blocked_distance),
        final_corridor_m=clr_end.m_c,
        rms_px_t=jnp.where(active, jnp.sqrt(err2), jnp.sqrt(err2[last])),
    )


def faulted_scene(cfg: Config, faults, scene: Scene) -> Scene:
    """The scene of a faulted episode: s* taught by showing with the true camera (unchanged
    without intrinsics error, ``faults.taught_s_star``); the events and metrics judge against it."""
    from covg_jax.sim import faults as flt

    taught = flt.taught_s_star(cfg, faults, scene.desired_state, scene.target_points, scene.s_star)
    return scene.replace(s_star=taught)


def _resolve_faults(cfg: Config, faults, key: Array, dtype):
    """``faults`` if given, else the realisation of ``cfg.faults`` for the episode ``key``
    (``faults.for_config`` draws the same for a batch), else None."""
    from covg_jax.sim import faults as flt

    if faults is None and flt.active(cfg.faults):
        faults = flt.sample(flt.FaultLevels.from_config(cfg.faults, dtype), jax.random.fold_in(key, flt.SAMPLE_STREAM))
    return faults


@functools.partial(jax.jit, static_argnums=(0, 4))
def rollout(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int | None = None, faults=None):
    """One closed-loop episode of ``steps`` (default ``cfg.sim.steps``) control steps.

    ``faults``: a ``faults.FaultParams`` (traced), or None for the ``faults`` section of ``cfg``
    (none by default). Returns ``(Trajectory, EpisodeMetrics)``.
    """
    steps = cfg.sim.steps if steps is None else steps
    faults = _resolve_faults(cfg, faults, key, scene.start_state.dtype)
    if faults is not None:
        scene = faulted_scene(cfg, faults, scene)
    head, outs, carry = _episode(cfg, params, scene, key, steps, faults=faults)
    x0, s0, v0, c0, P0 = head
    xs, ss, vis, us, clr, active, info, Ps, u_applied = outs
    traj = Trajectory(
        states=jnp.concatenate([x0[None], xs]),
        s=jnp.concatenate([s0[None], ss]),
        visible=jnp.concatenate([v0[None], vis]),
        u=us,
        clearance=jnp.concatenate([c0[None], clr]),
        active=active,
        info=info,
        target=jnp.concatenate([P0[None], Ps]),
        u_applied=u_applied,
    )
    return traj, _metrics(cfg, scene, head, outs, carry)


@functools.partial(jax.jit, static_argnums=(0,))
def episode_observations(cfg: Config, scene: Scene, key: Array, traj: Trajectory, faults=None) -> ctl.Observation:
    """The observations the controller of :func:`rollout` received at each step k = 0..T-1
    (stacked, leading axis T): :func:`sense` at ``traj.states[k]``, ``t = k dt``, with the
    episode's per-step keys (``jax.random.split(key, T + 1)``, the schedule of
    :func:`episode_fns`) and its faults; what a robot would have recorded (``covg_jax.bag``)."""
    steps = int(traj.u.shape[0])
    dtype = scene.start_state.dtype
    faults = _resolve_faults(cfg, faults, key, dtype)
    if faults is not None:
        scene = faulted_scene(cfg, faults, scene)
    keys = jax.random.split(key, steps + 1)[:steps]
    t = jnp.arange(steps).astype(dtype) * cfg.sim.dt
    return jax.vmap(lambda x, tt, k: sense(cfg, scene, x, tt, k, faults)[0])(traj.states[:steps], t, keys)


def episode_metrics(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int | None = None,
                    faults=None) -> EpisodeMetrics:
    """Metrics of one episode without keeping the trajectory (what sweeps vmap); ``faults`` as
    in :func:`rollout`."""
    steps = cfg.sim.steps if steps is None else steps
    faults = _resolve_faults(cfg, faults, key, scene.start_state.dtype)
    if faults is not None:
        scene = faulted_scene(cfg, faults, scene)
    head, outs, carry = _episode(cfg, params, scene, key, steps, faults=faults)
    return _metrics(cfg, scene, head, outs, carry)


def _over_scenes(cfg: Config, f, *xs):
    """``f`` over the leading (scene) axis of ``xs``: ``vmap``, or ``lax.map`` in batches of
    ``sim.map_batch`` (``sim.batching``)."""
    g = lambda a: f(*a)  # noqa: E731
    if cfg.sim.batching == "map":
        return jax.lax.map(g, xs, batch_size=cfg.sim.map_batch)
    return jax.vmap(g)(xs)


def episode_start(cfg: Config, params, scene: Scene, key: Array, steps: int, faults=None):
    """``(scene, head, carry)`` of one episode at t = 0: the scene with the taught s* of a faulted
    episode (:func:`faulted_scene`) and :func:`episode_fns`'s ``init``; what a sweep's chunk and a
    training slot start from."""
    if faults is not None:
        scene = faulted_scene(cfg, faults, scene)
    head, carry = episode_fns(cfg, params, scene, key, steps, faults=faults)[0]()
    return scene, head, carry


def _chunk_init(cfg: Config, steps: int, params, scenes: Scene, keys: Array, faults=None):
    """``(scenes, head, carry)`` of a chunk at t = 0 (``scenes`` with the taught s* of faulted episodes)."""
    return _over_scenes(cfg, lambda sc, k, fp: episode_start(cfg, params, sc, k, steps, fp), scenes, keys, faults)


def _chunk_segment(cfg: Config, steps: int, seg: int, params, scenes: Scene, keys: Array, faults, carry, k0: Array):
    """``(carry, outs)``: steps ``k0 .. k0 + seg - 1`` of a chunk (the same scan body as one scan over
    the episode; steps past ``steps`` are inactive padding), outputs ``(chunk, seg, ...)``."""
    def one(scene, key, fp, c):
        body = episode_fns(cfg, params, scene, key, steps, faults=fp)[1]
        return jax.lax.scan(body, c, k0 + jnp.arange(seg, dtype=jnp.int32))

    return _over_scenes(cfg, one, scenes, keys, faults, carry)


def _skipped_outputs(outs):
    """The outputs of a segment skipped after every episode of the chunk ended: the last step's
    outputs held, inactive, zero input. Frozen episodes give the same state, clearance and event
    carry; the metrics read nothing else of an inactive step (``rms_px_t`` is held, not re-projected)."""
    x, s, vis, u, clr, active, info, P, u_applied = jax.tree_util.tree_map(lambda a: jnp.repeat(a[:, -1:], a.shape[1], axis=1),
                                                                          outs)
    return (x, s, vis, jnp.zeros_like(u), clr, jnp.zeros_like(active), info, P, jnp.zeros_like(u_applied))


def _chunk_metrics(cfg: Config, steps: int, scenes: Scene, head, carry, outs_list):
    """:class:`EpisodeMetrics` of a chunk from its head, final carry and segment outputs (in order)."""
    outs = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a, axis=1)[:, :steps], *outs_list)
    return _over_scenes(cfg, lambda s, h, o, c: _metrics(cfg, s, h, o, c), scenes, head, outs, carry)


def segment_steps(cfg: Config, steps: int | None = None) -> int:
    """Steps per time segment of a chunk: ``sim.segment_s`` rounded up to whole steps, at most
    the episode (``segment_s`` 0: one segment)."""
    steps = cfg.sim.steps if steps is None else steps
    return steps if cfg.sim.segment_s <= 0 else min(_steps(cfg, cfg.sim.segment_s), steps)


def scene_mesh(devices=None):
    """A 1-D device mesh over the scene axis ("scenes")."""
    devices = jax.devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), ("scenes",))


class BatchFns(NamedTuple):
    """The jitted pieces of one chunk (:func:`make_batch_fn`)."""

    init: Callable  # (params, scenes, keys, faults) -> (scenes, head, carry)
    segment: Callable  # (params, scenes, keys, faults, carry, k0) -> (carry, outs)
    skipped: Callable  # (outs) -> outs of a skipped segment
    metrics: Callable  # (scenes, head, carry, [outs, ...]) -> EpisodeMetrics
    seg: int  # steps per segment
    n_seg: int  # segments per episode (the last one padded when seg does not divide steps)
    key: str | None = None  # what the pieces close over (config, steps, segment), for the lowered-program cache; None: not cached


def _core_config(cfg: Config) -> Config:
    """``cfg`` with ``sim.segment_s`` at its default: what the pieces compile for (the segment
    length is their own static argument), so every segment length shares init and metrics."""
    default = type(cfg.sim)().segment_s
    return cfg if cfg.sim.segment_s == default else replace(cfg, sim=replace(cfg.sim, segment_s=default))


@functools.lru_cache(maxsize=32)
def _jitted_pieces(cfg: Config, steps: int, mesh, faulted: bool, seg: int | None):
    """``(init, skipped, metrics)`` (``seg`` None) or the segment function of ``seg`` steps, jitted
    and sharded over ``mesh`` along the scene axis (replicated params and segment start)."""
    sharded = mesh is not None and mesh.size > 1
    P = jax.sharding.PartitionSpec
    shard = jax.sharding.NamedSharding(mesh, P("scenes")) if sharded else None
    repl = jax.sharding.NamedSharding(mesh, P()) if sharded else None
    fs = shard if faulted else None

    def jit(f, ins):
        return jax.jit(f, in_shardings=ins, out_shardings=shard) if sharded else jax.jit(f)

    if seg is not None:
        return jit(functools.partial(_chunk_segment, cfg, steps, seg), (repl, shard, shard, fs, shard, repl))
    return (jit(functools.partial(_chunk_init, cfg, steps), (repl, shard, shard, fs)),
            jit(_skipped_outputs, (shard,)),
            jit(functools.partial(_chunk_metrics, cfg, steps), (shard, shard, shard, shard)))


def make_batch_fn(cfg: Config, steps: int, mesh=None, faulted: bool = False, seg: int | None = None) -> BatchFns:
    """The jitted pieces of one chunk, sharded over ``mesh`` along the scene axis (replicated
    params; the chunk size must divide by the device count): init at t = 0, a segment of ``seg``
    steps (default :func:`segment_steps`), the outputs of a skipped segment, and the metrics.
    ``faulted``: the pieces take one ``faults.FaultParams`` per scene (traced: one compile serves
    every fault kind and level), else ``None`` in its place."""
    seg = min(segment_steps(cfg, steps) if seg is None else max(int(seg), 1), steps)
    core = _core_config(cfg)
    init, skipped, metrics = _jitted_pieces(core, steps, mesh, faulted, None)
    sharded = mesh is not None and mesh.size > 1
    key = None if sharded else repr(("batch_pieces", core, int(steps), bool(faulted), int(seg)))
    return BatchFns(init, _jitted_pieces(core, steps, mesh, faulted, seg), skipped, metrics, seg, -(-steps // seg), key)


def pad_to(tree, n: int):
    """Pad the leading axis of every leaf to length ``n`` by repeating the last entry."""
    def pad(a):
        extra = n - a.shape[0]
        return a if extra == 0 else jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


_COMPILED: dict = {}  # compiled chunk pieces, by (function, shapes): a second sweep does not recompile


def _compiled(fn, args, cost: dict, key: str | None = None, piece: str = ""):
    """``fn`` compiled for ``args`` (cached in :data:`_COMPILED`); the time added to ``cost``:
    ``compile_s`` (tracing, lowering and XLA's compilation, or their reads from the persistent
    cache) and of it ``trace_s`` (tracing and lowering alone). ``key`` (``BatchFns.key``) names
    everything the pieces close over; with it the lowered program of ``piece`` is cached across
    processes too (``cache.compile_lowered``, docs/compile_cache.md)."""
    import time

    from covg_jax import cache

    sig = (fn, str(jax.tree_util.tree_structure(args)), tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves(args)))
    c = _COMPILED.get(sig)
    if c is None:
        t0 = time.perf_counter()
        c = _COMPILED[sig] = cache.compile_lowered(fn, args, None if key is None else f"{key}:{piece}", cost)
        cost["compile_s"] += time.perf_counter() - t0
    return c


def _chunk_trajectories(head, outs_list, steps: int, rows, host) -> Trajectory:
    """The :class:`Trajectory` (host arrays, leading axis ``len(rows)``) of the chunk-local scenes
    ``rows`` from a chunk's head and segment outputs: what :func:`rollout` returns for them, taken
    from the batch program's own outputs (skipped segments hold the frozen last step)."""
    rows = np.asarray(rows, int)
    pick = lambda a: np.asarray(host(a))[rows]  # noqa: E731
    x0, s0, v0, c0, P0 = (pick(a) for a in head)
    outs = [jax.tree_util.tree_map(pick, o) for o in outs_list]
    xs, ss, vis, us, clr, active, info, Ps, u_applied = jax.tree_util.tree_map(
        lambda *a: np.concatenate(a, axis=1)[:, :steps], *outs)
    cat = lambda a0, a: np.concatenate([a0[:, None], a], axis=1)  # noqa: E731
    return Trajectory(states=cat(x0, xs), s=cat(s0, ss), visible=cat(v0, vis), u=us, clearance=cat(c0, clr), active=active,
                      info=info, target=cat(P0, Ps), u_applied=u_applied)


def run_batch(cfg: Config, params, scenes: Scene, keys: Array, steps: int | None = None, mesh=None, progress=None, timings=None,
              faults=None, on_chunk=None):
    """Metrics for every scene, in chunks of ``sim.chunk_size`` (rounded up to a multiple of the
    device count), each chunk vmapped (or ``lax.map``-ped) and sharded, its episode scan run in time
    segments of ``sim.segment_s`` (:func:`make_batch_fn`). A chunk stops once every episode in it
    has ended (checked on the host after each segment); the skipped segments' outputs are the
    frozen ones, so the metrics are those of running every step. Identical per scene whatever the
    chunking, segment length or sharding (a sharded program is compiled differently: float32
    round-off there, docs/simulation.md).

    ``progress(done, total)`` is called after each segment, in scene-steps (``total`` = scenes x
    steps; a chunk's skipped steps count as done when it stops). ``timings`` (a dict), if given,
    receives ``compile_s``, ``run_s``, ``segments_run``, ``segments_skipped`` and
    ``simulated_scene_steps`` (scene-steps actually run, padding scenes of a last chunk included;
    summed over chunks; updated as the chunks run).

    ``faults``: one ``faults.FaultParams`` per scene (leading axis N), or None for the ``faults``
    section of ``cfg`` (realised per scene from ``keys``, as :func:`rollout` does; none by
    default). The compiled program does not depend on the fault magnitudes.

    ``on_chunk(start, metrics, trajectories)``, if given, is called after each chunk with the index
    of its first scene, its metrics (host arrays, the chunk's real scenes only) and a function
    ``trajectories(rows)`` that returns the :class:`Trajectory` of the chunk-local scenes ``rows``
    (host arrays): the episodes a sweep draws come from this very run, with no second program."""
    import time

    from covg_jax.sim import faults as flt

    steps = cfg.sim.steps if steps is None else steps
    if faults is None:
        faults = flt.for_config(cfg, keys, scenes.start_state.dtype)
    cfg = flt.strip(cfg)
    n = int(keys.shape[0])
    ndev = 1 if mesh is None else mesh.size
    chunk = int(math.ceil(min(cfg.sim.chunk_size, n) / ndev) * ndev)
    fns = make_batch_fn(cfg, steps, mesh, faults is not None)
    cost = timings if timings is not None else {}
    cost.update(compile_s=0.0, trace_s=0.0, run_s=0.0, segments_run=0, segments_skipped=0, simulated_scene_steps=0)
    parts = []
    # across processes (covg_jax.distributed): host inputs become global arrays over the mesh of
    # every process's devices, outputs are gathered to every process
    glob = mesh is not None and not all(d.process_index == jax.process_index() for d in mesh.devices.flat)
    Ps = jax.sharding.PartitionSpec
    shard = jax.sharding.NamedSharding(mesh, Ps("scenes")) if glob else None
    repl = jax.sharding.NamedSharding(mesh, Ps()) if glob else None
    host = dist.to_host if glob else np.asarray

    def on(tree, sharding):  # dist.to_global passes a tree through when its sharding is local
        return jax.tree_util.tree_map(lambda a: dist.to_global(a, sharding), tree)
    params_g = on(params, repl)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        t_chunk, c_chunk = time.perf_counter(), cost["compile_s"]
        sl = lambda a: a[start:stop]  # noqa: E731
        sc = on(pad_to(jax.tree_util.tree_map(sl, scenes), chunk), shard)
        ks = on(pad_to(sl(keys), chunk), shard)
        fs = None if faults is None else on(pad_to(jax.tree_util.tree_map(sl, faults), chunk), shard)
        args = (params_g, sc, ks, fs)
        try:
            sc_f, head, carry = _compiled(fns.init, args, cost, fns.key, "init")(*args)
            outs = []
            for j in range(fns.n_seg):
                seg_args = (params_g, sc_f, ks, fs, carry, on(np.int32(j * fns.seg), repl))
                carry, o = _compiled(fns.segment, seg_args, cost, fns.key, "segment")(*seg_args)
                outs.append(o)
                ended = bool(np.all(host(carry[3].done)))  # waits for the segment
                skip = fns.n_seg - 1 - j if ended else 0
                cost["segments_run"] += 1
                cost["segments_skipped"] += skip
                cost["simulated_scene_steps"] += chunk * fns.seg
                if progress is not None:
                    progress(start * steps + (stop - start) * (steps if skip else min((j + 1) * fns.seg, steps)), n * steps)
                if skip:
                    outs += [_compiled(fns.skipped, (o,), cost, fns.key, "skipped")(o)] * skip
                    break
            m_args = (sc_f, head, carry, outs)
            out = _compiled(fns.metrics, m_args, cost, fns.key, "metrics")(*m_args)
            parts.append(jax.tree_util.tree_map(lambda a: host(a)[: stop - start], out))
            if on_chunk is not None:
                on_chunk(start, parts[-1], functools.partial(_chunk_trajectories, head, outs, steps, host=host))
        except dist.DistributedError:
            raise
        except Exception as e:  # noqa: BLE001 - a collective that failed because a process died
            if glob:
                raise dist.lost(e) from None
            raise
        cost["run_s"] += time.perf_counter() - t_chunk - (cost["compile_s"] - c_chunk)
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
