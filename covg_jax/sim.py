"""Closed-loop simulation: sense -> controller step -> plant step, as ``lax.scan`` over time.

    obs = sense(cfg, scene, state, t, key)
    state' = plant_step(cfg, state, u)
    rollout(cfg, params, scene, key) -> (Trajectory, final controller state)

The plant is the same kinematic model the controller uses (eq. 8 with input saturation), driven
by the saturated input; the target moves as ``scene.target_points_at(t)``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from . import camera, controller as ctl, kinematics as kin, lidar
from .config import Config
from .scene import Scene, target_points_at


@struct.dataclass
class Trajectory:
    states: Array  # (T+1, 5)
    s: Array  # (T+1, 8) true pixels (noise-free)
    visible: Array  # (T+1, 4)
    u: Array  # (T, 4)
    clearance: Array  # (T+1,) true distance from the base centre to the nearest obstacle minus r_rob
    info: ctl.StepInfo  # stacked over T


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


@functools.partial(jax.jit, static_argnums=(0, 4))
def rollout(cfg: Config, params: ctl.ControllerParams, scene: Scene, key: Array, steps: int | None = None):
    """One closed-loop episode of ``steps`` (default ``cfg.sim.steps``) control steps."""
    steps = cfg.sim.steps if steps is None else steps
    dtype = scene.start_state.dtype
    x0 = scene.start_state
    keys = jax.random.split(key, steps + 1)
    obs0, proj0 = sense(cfg, scene, x0, jnp.zeros((), dtype), keys[0])
    c0 = ctl.init_state(cfg, params, obs0, dtype)

    def body(carry, k):
        x, cs, obs = carry
        u, cs, info = ctl.step(cfg, params, cs, obs, scene.s_star, scene.Z_star)
        x1 = plant_step(cfg, x, u)
        t1 = (k + 1).astype(dtype) * cfg.sim.dt
        obs1, proj1 = sense(cfg, scene, x1, t1, keys[k + 1])
        out = (x1, proj1.s, proj1.visible, u, true_clearance(cfg, scene, x1), info)
        return (x1, cs, obs1), out

    (_, cs, _), (xs, ss, vis, us, clr, infos) = jax.lax.scan(body, (x0, c0, obs0), jnp.arange(steps))
    traj = Trajectory(
        states=jnp.concatenate([x0[None], xs]),
        s=jnp.concatenate([proj0.s[None], ss]),
        visible=jnp.concatenate([proj0.visible[None], vis]),
        u=us,
        clearance=jnp.concatenate([true_clearance(cfg, scene, x0)[None], clr]),
        info=infos,
    )
    return traj, cs
