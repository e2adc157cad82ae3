"""The QPs a closed loop actually solves: CoVG-MPC episodes on random scenes, QPs recorded on the way.

    H, f, C, d, warm = closed_loop_qps(cfg, scenes=50, steps=200, every=10)

Each recorded problem is the assembled QP (eq. 41-42) of one control step, with the warm start the
controller passes (the shifted previous plan, slacks 0). The loop between records is the ordinary
CoVG-MPC step (`controller.step`) with the configured QP backend (``backend`` overrides it), the
plant (`sim.plant_step`) and the sensors (`sim.sense`); no episode ends early. Used by
`experiments/bench_qp.py`, `experiments/bench_sweep.py` and `tests/test_qp_structured.py`
(`qp_problems.random_mpc_problems` gives single-step problems at random contexts instead).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.control import controller as ctl
from covg_jax.sim import episode as sim
from covg_jax.config import Config, replace
from covg_jax.sim.scene_sampler import sample_scenes


def closed_loop_qps(cfg: Config, scenes: int, steps: int = 200, every: int = 10, seed: int = 0, dtype=jnp.float64,
                    backend: str | None = "active_set", batch_size: int = 8):
    """``scenes * (steps // every)`` problems as NumPy arrays (H, f, C, d, warm), scene-major.

    The QP of steps 0, every, 2 every, ... of each episode is recorded (QP assembled by
    `controller.prepare` from the controller state at that step)."""
    if backend is not None:
        cfg = replace(cfg, **{"controller.qp.backend": backend})
    sc = sample_scenes(jax.random.PRNGKey(seed), cfg, scenes, dtype)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), scenes)
    records = steps // every
    dt = cfg.sim.dt
    Hh = cfg.controller.horizon

    def episode(args):
        scene, key = args
        params = ctl.init_params(cfg, dtype)
        ks = jax.random.split(key, records * every + 1)
        obs0, _ = sim.sense(cfg, scene, scene.start_state, jnp.zeros((), dtype), ks[0])
        cs0 = ctl.init_state(cfg, params, obs0, dtype)

        def inner(carry, k):
            x, cs, obs = carry
            u, cs1, _ = ctl.step(cfg, params, cs, obs, scene.s_star, scene.Z_star)
            x1 = sim.plant_step(cfg, x, u)
            obs1, _ = sim.sense(cfg, scene, x1, (k + 1).astype(dtype) * dt, ks[k + 1])
            return (x1, cs1, obs1), None

        def outer(carry, r):
            x, cs, obs = carry
            pre = ctl.prepare(cfg, params, cs, obs, scene.s_star, scene.Z_star)
            p = pre.problem
            warm = jnp.concatenate([pre.U_bar.reshape(-1), jnp.zeros(Hh, dtype)])
            carry, _ = jax.lax.scan(inner, carry, r * every + jnp.arange(every))
            return carry, (p.H, p.f, p.C, p.d, warm)

        _, out = jax.lax.scan(outer, (scene.start_state, cs0, obs0), jnp.arange(records))
        return out

    run = jax.jit(lambda a: jax.lax.map(episode, a, batch_size=min(batch_size, scenes)))
    out = run((sc, keys))
    return tuple(np.asarray(a).reshape((scenes * records,) + a.shape[2:]) for a in out)
