"""Judge controllers against the oracle and the peer on fresh seeds and harder scene sets.

    python experiments/eval_controller.py [--scenes 200] [--seed 7] [--methods covg_mpc oracle covg_mpc_paper]
                                          [--sets paper random dense] [--steps 600] [--out out/eval]

Scene sets (the generator's settings are never tuned here):
* ``paper``: the fixed paper scene (``paper_sim``) from jittered starts (+-0.2 m, +-0.1 rad);
* ``random``: ``paper_sim``'s random generator (2-5 obstacles);
* ``dense``: the same generator with 5-8 obstacles over a wider lateral spread (2.0 m): harder.

Every method runs on the same scenes (same seed) with the untrained parameters; per set and method
it prints success, SPL, success on the oracle-solvable scenes, collisions and the failure reasons,
and writes ``OUT/<set>/<method>/`` (the sweep outputs, with ``worst_episodes.png``) and
``OUT/results.json``. The last line printed is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from covg_jax.sim import sweep
from covg_jax.config import replace, resolve_config

SETS = {
    "paper": ({}, True),
    "random": ({}, False),
    "dense": ({"scene.random.num_obstacles_min": 5, "scene.random.num_obstacles_max": 8,
               "scene.random.lateral_spread": 2.0}, False),
}
KEYS = ("success_rate", "mean_spl", "success_rate_on_solvable", "oracle_solvable", "oracle_unsolvable", "collision_rate",
        "median_final_error_px", "scene_steps_per_s")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--methods", nargs="+", default=["covg_mpc", "oracle", "covg_mpc_paper", "mppi"])
    ap.add_argument("--sets", nargs="+", default=["paper", "random", "dense"], choices=list(SETS))
    ap.add_argument("--out", default="out/eval")
    args = ap.parse_args(argv)
    base = resolve_config("paper_sim")
    if args.steps:
        base = replace(base, **{"sim.steps": args.steps})
    results: dict = {}
    for set_name in args.sets:
        over, fixed = SETS[set_name]
        cfg = replace(base, **over) if over else base
        results[set_name] = {}
        for m in args.methods:
            t0 = time.perf_counter()
            s = sweep.run_sweep(cfg, scenes=args.scenes, seed=args.seed, fixed=fixed, controller=m, progress=False,
                                params="untrained", out_dir=Path(args.out) / set_name / m)
            row = {k: s.get(k) for k in KEYS}
            row.update({k: v for k, v in s.items() if k.startswith("reason_") and v})
            row["wall_s"] = time.perf_counter() - t0
            results[set_name][m] = row
            print(set_name, m, json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    flat = {f"{st}.{m}.{k}": v for st, rows in results.items() for m, row in rows.items() for k, v in row.items()
            if k in ("success_rate", "mean_spl", "collision_rate", "success_rate_on_solvable")}
    print(json.dumps(flat))
    return results


if __name__ == "__main__":
    main()
