"""How much can the learned part move the closed loop? The critic set by hand to P = c I.

    python experiments/critic_authority.py [--scenes 256] [--seed 3003] [--scales 0.1,1,10]
                                           [--set controller.guidance.terminal_base_tracking=0.2]

Same held-out random scenes and keys for every scale (paired), float32, whole episodes, SPL
against the oracle (``scoring``). Prints one row per scale; the last line is one JSON object
(success rate, mean SPL, mean time to success in s over successes, collision rate, wall s).
docs/training.md ("Does the learned part have authority...") holds the measured table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="paper_sim")
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=3003)
    ap.add_argument("--scales", default="0.1,1,10")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from covg_jax.control import adp, controller as ctl, controllers
    from covg_jax.sim import scoring, episode as sim
    from covg_jax.config import parse_yaml, replace, resolve_config
    from covg_jax.sim.sweep import make_scenes

    cfg = controllers.configure(resolve_config(args.config), "covg_mpc")
    for kv in args.set:
        key, sep, value = kv.partition("=")
        if not sep:
            ap.error(f"--set {kv!r}: expected KEY=VALUE")
        cfg = replace(cfg, **{key: parse_yaml(value, f"--set {key}")})
    sc = make_scenes(cfg, args.scenes, args.seed, False, jnp.float32)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), 2), args.scenes)
    _, L = scoring.oracle_references(cfg, sc)
    base = ctl.init_params(cfg, jnp.float32)
    rows = {}
    for c in (float(x) for x in args.scales.split(",")):
        t0 = time.perf_counter()
        m = sim.run_batch(cfg, base.replace(critic=adp.init_critic(8, c, jnp.float32)), sc, keys)
        ok = np.asarray(m.success, bool)
        tts = np.asarray(m.time_to_success_s)
        rows[str(c)] = {"success_rate": float(ok.mean()), "mean_spl": float(np.mean(scoring.spl(m.success, m.path_length_m, L))),
                        "mean_time_to_success_s": float(tts[ok].mean()) if ok.any() else float("nan"),
                        "collision_rate": float(np.mean(np.asarray(m.collision))), "wall_s": round(time.perf_counter() - t0, 1)}
        print(f"P = {c:g} I: " + ", ".join(f"{k} {v:.5g}" for k, v in rows[str(c)].items()), flush=True)
    print(json.dumps({"scenes": args.scenes, "seed": args.seed, "overrides": args.set, "by_scale": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
