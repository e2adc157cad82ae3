"""Assembled CoVG-MPC QPs from random scenes, for solver tests and benchmarks.

Each problem is the QP of one controller step (eq. 41-42) at a jittered start pose of a random
scene, with a random last input, a random previous plan (the warm start) and random depths, so the
batch covers active rate, box, FOV and corridor rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from covg_jax.control import controller as ctl, mpc
from covg_jax.model import kinematics as kin
from covg_jax.sim import episode as sim
from covg_jax.config import Config
from covg_jax.model.scene import Scene
from covg_jax.sim.scene_sampler import sample_scenes


def random_context(cfg: Config, key, scene: Scene, dtype=jnp.float64):
    """(params, controller state, observation) at a jittered pose of ``scene``."""
    lim = kin.Limits.from_config(cfg.robot, dtype)
    k = jax.random.split(key, 6)
    x = scene.start_state + jnp.array([0.3, 0.3, 0.2, 0.1, 0.05], dtype) * jax.random.normal(k[0], (5,), dtype)
    obs, _ = sim.sense(cfg, scene, x, jnp.zeros((), dtype), k[1])
    params = ctl.init_params(cfg, dtype)
    cs = ctl.init_state(cfg, params, obs, dtype)
    u_last = jax.random.uniform(k[2], (4,), dtype, lim.u_min, lim.u_max)
    plan = jax.random.uniform(k[3], (cfg.controller.horizon, 4), dtype, lim.u_min, lim.u_max)
    Z = jax.random.uniform(k[4], (4,), dtype, 2.0, 9.0)
    cs = cs.replace(u_last=u_last, plan=plan, plan_ok=jnp.asarray(True), depth=cs.depth.replace(Z=Z),
                    delta_filtered=0.3 * jax.random.normal(k[5], (), dtype))
    return params, cs, obs


def random_mpc_problems(cfg: Config, n: int, seed: int = 7, dtype=jnp.float64) -> mpc.QPProblem:
    """``n`` assembled problems (a batch with a leading axis)."""
    scenes = sample_scenes(jax.random.PRNGKey(seed), cfg, n, dtype)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), n)

    @jax.jit
    @jax.vmap
    def build(key, scene):
        params, cs, obs = random_context(cfg, key, scene, dtype)
        return ctl.prepare(cfg, params, cs, obs, scene.s_star, scene.Z_star).problem

    return build(keys, scenes)
