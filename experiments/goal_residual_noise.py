"""How the goal estimate's reprojection residual senses pixel noise (a candidate context feature,
docs/training.md "Which stress faults the trained gate still loses to").

    python experiments/goal_residual_noise.py [--scenes 64] [--noise 0,1,2]

At the start state of random scenes (paper_sim's generator) with all four features visible, the
features get white noise of each level and the goal estimate (control/goal.py, a cold start) is
fitted; prints the RMS residual's median and 90th percentile per level, then one JSON object."""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from covg_jax.config import resolve_config  # noqa: E402
from covg_jax.control import goal  # noqa: E402
from covg_jax.model import system as system_mod  # noqa: E402
from covg_jax.sim import episode as sim  # noqa: E402
from covg_jax.sim.scene_sampler import sample_scenes  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--noise", default="0,1,2", help="comma-separated pixel noise levels (px)")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    cfg = resolve_config("paper_sim")
    dt = jnp.float64
    sy = system_mod.of(cfg, dt)
    gc = cfg.controller.guidance
    scenes = sample_scenes(jax.random.PRNGKey(args.seed), cfg, args.scenes, dt)
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 1), args.scenes)

    def residual(scene, key, sigma):
        obs, _ = sim.sense(cfg, scene, scene.start_state, jnp.zeros((), dt), key)
        s = obs.s + sigma * jax.random.normal(jax.random.fold_in(key, 1), (8,), dt)
        g = goal.estimate(jnp.zeros(4, dt), jnp.asarray(False), obs.state, s, obs.visible, sy.K, sy.geom, scene.s_star,
                          scene.Z_star, cfg.camera.min_depth, gc.goal_iterations, gc.goal_init_iterations, gc.goal_accept_px)
        return jnp.where(jnp.sum(obs.visible) == 4, g.residual_px, jnp.nan)

    f = jax.jit(jax.vmap(residual, in_axes=(0, 0, None)))
    out = {"scenes": args.scenes}
    for level in [float(x) for x in args.noise.split(",")]:
        r = np.asarray(f(scenes, keys, level))
        r = r[np.isfinite(r)]
        print(f"pixel noise {level:g} px: goal residual median {np.median(r):.3f} px, 90th percentile "
              f"{np.percentile(r, 90):.3f} px ({r.size} scenes with 4 features in view)")
        out[f"residual_px_median_at_{level:g}px"] = round(float(np.median(r)), 4)
        out[f"residual_px_p90_at_{level:g}px"] = round(float(np.percentile(r, 90)), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
