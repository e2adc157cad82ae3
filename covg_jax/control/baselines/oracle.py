"""The privileged oracle: a reference controller told the obstacle map and the goal base pose
``scene.desired_state`` from which s* was made (docs/oracle.md). It is a measuring stick, not a
method: it defines per scene whether the scene is solvable and how short its path can be (SPL).

    state = init(cfg, params, obs, dtype, scene=scene)   # plans the cost-to-go field (planning.py)
    u, state', info = step(cfg, params, state, obs, s_star, Z_star)

Each step (``cfg.controller.oracle``):

* **Carrot**: the field's descent from the current base position for ``lookahead`` m
  (``planning.descend``); the carrot is its farthest point in line of sight at clearance
  min(r_f, current clearance) (so the chord does not cut a corner into the band). When the current
  goal is nearer than ``lookahead`` and in line of sight, the carrot is the goal itself.
* **Base** (unicycle, forward only since v_min = 0): omega = gain_heading * heading error to the
  carrot; v = min(v_max, gain_speed * d, sqrt(a_max d)) * max(0, 1 - |error| / heading_drive), with d
  the distance to the goal (it slows down near the goal and drives only when the heading error is
  small). Within ``goal_tolerance`` of the goal (latched until 3x that) the base stops and turns in
  place to the goal heading desired_state[2]. A last guard zeroes v if the next position would come
  within 5 cm of the footprint-collision distance and closer than now (never triggered in the
  sweeps of docs/oracle.md).
* **Gimbal**: pan/tilt rates = feed-forward of the pointing angles along the predicted base motion
  and the target motion + ``gain_gimbal`` x angle error, pointing the optical axis at the target
  centroid (``kinematics.pointing_angles``, time t = step * dt, ``scene.target_points_at``); within
  1 m of the goal the angles blend to desired_state[3:5] (exactly the pointing angles from the goal
  when the scene was made with ``point_gimbal_at_target``), so the features converge to s*.
* **Moving target**: the field is planned once, to where the goal comes to rest
  (``planning.plan_goal``: desired_state moved with the target to its last waypoint; the episode
  end for a constant velocity); the final approach steers at the current goal desired_state +
  target_offset(t). Exact for static targets and targets that stop; a target that never stops is
  pursued with a proportional law, with no success guarantee.

Inputs go through ``common.actuate`` (the box and rate limits of eq. 2). The observation's state is
used as the base pose (the oracle is told the truth; with a faulted odometry it follows the fault).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.model import lidar
from covg_jax.control import planning
from covg_jax.config import Config
from covg_jax.model.scene import Scene, target_offset, target_points_at
from covg_jax.control.baselines import common

CARROT_SAMPLES = 8  # line-of-sight samples per carrot candidate
GIMBAL_BLEND_M = 1.0  # within this distance of the goal the gimbal blends to desired_state[3:5]
GUARD_MARGIN_M = 0.05  # the speed guard keeps this much beyond the footprint radius


@struct.dataclass
class OracleState:
    """The oracle's state: the baselines' common state, the planned field, the scene (map, goal,
    target motion) and whether the base has arrived (latched)."""

    base: common.BaselineState
    field: planning.NavField
    scene: Scene
    gimbal_bias: Array  # (2,) desired_state[3:5] minus the pointing angles from the goal at t = 0
    arrived: Array  # bool


def _wrap(a: Array) -> Array:
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def _clip_angles(cfg: Config, ang: Array) -> Array:
    lo = jnp.asarray([cfg.robot.pan_min, cfg.robot.tilt_min], ang.dtype)
    hi = jnp.asarray([cfg.robot.pan_max, cfg.robot.tilt_max], ang.dtype)
    return jnp.clip(ang, lo, hi)


def _centroid(scene: Scene, t: Array) -> Array:
    return jnp.mean(target_points_at(scene, t), axis=1)


def init(cfg: Config, params, obs=None, dtype=jnp.float32, scene: Scene | None = None) -> OracleState:
    """Plan the field for ``scene`` (required: the oracle is privileged) and set up the state."""
    if scene is None:
        raise ValueError("the oracle is a privileged reference: init needs scene= (sim passes it)")
    base = common.init_state(cfg, params, obs, dtype)
    cast = lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a  # noqa: E731
    scene = jax.tree_util.tree_map(cast, scene)
    field = planning.nav_field(cfg, scene, planning.plan_goal(cfg, scene))
    geom = kin.Geometry.from_config(cfg.robot, dtype)
    d = scene.desired_state
    aim = _clip_angles(cfg, kin.pointing_angles(d[:3], _centroid(scene, jnp.zeros((), dtype)), geom))
    return OracleState(base=base, field=field, scene=scene, gimbal_bias=d[3:5] - aim, arrived=jnp.asarray(False))


def lookahead_steps(cfg: Config) -> int:
    """Static number of descent steps to the carrot (about ``trace_step`` cells each)."""
    o = cfg.controller.oracle
    return max(1, int(math.ceil(o.lookahead / (o.trace_step * o.grid_resolution))))


def carrot(cfg: Config, field: planning.NavField, p: Array) -> Array:
    """The carrot point: the farthest point of the descent from ``p`` (``lookahead`` m of it) that is
    in line of sight from ``p`` at clearance min(r_f, clearance at p) (the first step if none is)."""
    o = cfg.controller.oracle
    n = lookahead_steps(cfg)
    pts = planning.descend(field, p, n, o.lookahead / n)
    _, r_f, _ = planning.radii(cfg)
    thr = jnp.minimum(r_f, planning.clearance_at(field, p)) - 0.25 * field.h
    vis = jax.vmap(lambda q: planning.segment_clear(field, p, q, thr, CARROT_SAMPLES))(pts)
    vis = vis.at[1].set(True)
    k = jnp.max(jnp.where(vis, jnp.arange(n + 1), 1))
    return pts[k]


def step(cfg: Config, params, state: OracleState, obs: ctl.Observation, s_star: Array, Z_star: Array | None = None, system=None):
    """One oracle step (the interface of ``controller.step``; ``s_star`` and ``Z_star`` only score the
    stage cost: the oracle steers by the map and the goal pose)."""
    del params, Z_star
    o = cfg.controller.oracle
    dtype = obs.s.dtype
    _, geom, limits = common.models(cfg, dtype, system)
    bs, sc, field = state.base, state.scene, state.field
    san = common.sanitise(bs, obs)
    x = san.x
    dt = cfg.sim.dt
    t = bs.step.astype(dtype) * dt
    r_rob, r_f, _ = planning.radii(cfg)

    # ---- goal and carrot
    p = x[:2]
    goal = sc.desired_state[:2] + target_offset(sc, t)[:2]
    dg = jnp.linalg.norm(goal - p)
    # exact clearances (one call): the base, then samples of the segment to the goal
    ts = jnp.linspace(0.0, 1.0, CARROT_SAMPLES, dtype=dtype)
    d = planning.grid_clearance(sc, jnp.concatenate([p[None], p + ts[:, None] * (goal - p)]))
    clr = d[0]
    thr = jnp.minimum(r_f, clr) - 0.25 * field.h
    seen = jnp.all(d[1:] >= thr + dg / (2 * (CARROT_SAMPLES - 1)))
    aim = jnp.where((dg <= o.lookahead) & seen, goal, carrot(cfg, field, p))
    arrived = (state.arrived & (dg < 3 * o.goal_tolerance)) | (dg < o.goal_tolerance)

    # ---- base
    err = _wrap(jnp.arctan2(aim[1] - p[1], aim[0] - p[0]) - x[2])
    err = jnp.where(jnp.linalg.norm(aim - p) > 1e-6, err, 0.0)
    a_v = cfg.robot.accel_max[0]
    brake = jnp.sqrt(a_v * jnp.maximum(dg - 0.5 * o.goal_tolerance, 0.0))  # stops at the goal at a_max / 2
    v = jnp.minimum(jnp.minimum(cfg.robot.v_max, o.gain_speed * dg), brake)
    v = v * jnp.clip(1.0 - jnp.abs(err) / o.heading_drive, 0.0, 1.0)
    v = jnp.where(arrived, 0.0, v)
    omega = o.gain_heading * jnp.where(arrived, _wrap(sc.desired_state[2] - x[2]), err)
    # guard: no step that ends within GUARD_MARGIN_M of the footprint-collision distance and nearer
    u_base = kin.saturate_input(jnp.stack([v, omega, 0.0, 0.0]).astype(dtype), bs.u_last, limits, dt)[:2]
    nxt = kin.integrate(x, jnp.concatenate([u_base, jnp.zeros(2, dtype)]), dt, limits)
    clr_next = lidar.distance_to_obstacles(sc, nxt[:2])
    guard = (clr_next < r_rob + GUARD_MARGIN_M) & (clr_next < clr)
    v = jnp.where(guard, 0.0, v)
    v_next = jnp.where(guard, jnp.maximum(bs.u_last[0] - limits.du_max[0] * dt, 0.0), u_base[0])
    heading = x[2] + u_base[1] * dt
    nxt = jnp.concatenate([x[:2] + v_next * dt * jnp.stack([jnp.cos(heading), jnp.sin(heading)]), heading[None]])

    # ---- gimbal: feed-forward along the predicted motion + feedback on the angle error
    w = jnp.clip(1.0 - dg / GIMBAL_BLEND_M, 0.0, 1.0)
    poses = jnp.stack([x[:3], nxt])
    aims = jnp.stack([_centroid(sc, t), _centroid(sc, t + dt)])
    ang = jax.vmap(lambda b, c: kin.pointing_angles(b, c, geom))(poses, aims)
    ang = _clip_angles(cfg, ang + w * state.gimbal_bias)
    ff = jnp.stack([_wrap(ang[1, 0] - ang[0, 0]), ang[1, 1] - ang[0, 1]]) / dt
    rates = ff + o.gain_gimbal * (ang[0] - x[3:5])

    u = common.actuate(cfg, bs, jnp.concatenate([jnp.stack([v, omega]).astype(dtype), rates]), limits, san.state_ok)
    lid = lidar.clearances(obs.lidar, r_f, cfg.lidar.corridor_half_width, cfg.lidar.max_range)
    fb = ~san.state_ok
    info = common.info(cfg, dtype, fallback=fb, flags=common.flags(san, False, fb), d_min=lid.d_min, m_c=lid.m_c,
                       theta_ref=x[2] + err, stage_cost=jnp.sum((san.s - s_star) ** 2) / cfg.controller.pixel_scale**2)
    new = state.replace(base=common.advance(bs, san, bs.depth, u), arrived=arrived)
    return u, new, info
