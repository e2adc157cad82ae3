"""Trained vs untrained CoVG-MPC parameters on held-out random scenes (full closed-loop episodes).

    python experiments/train_eval.py [--bundle checkpoints/paper_sim] [--scenes 64] [--seed 3003]
                                     [--steps 600] [--out docs/figures/training/eval]

Both arms run the same scenes and keys (paired). Scenes come from ``--seed`` through
``sweep.make_scenes`` (random generator of the bundle's config); the default seed 3003 is disjoint
from the training (1001) and validation (2002) seeds of configs/train_paper_sim.yaml.

Per episode: success, collision, any FOV violation (some feature out of the image), the fraction of
steps with a FOV violation, RMSE (px), and the closed-loop cost = mean over the episode's active
steps of the MPC stage cost c_k of eq. 47 (StepInfo.stage_cost). Reported: each arm's value with a
95% bootstrap interval, and the paired difference (trained - untrained) with its 95% paired
bootstrap interval (2000 resamples of scenes); "significant" when that interval excludes 0.
Writes ``eval.json`` and ``eval.md`` (a Markdown table) to ``--out``; the last stdout line is the
JSON summary.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

METRICS = (
    ("success", "success rate", "higher"),
    ("collision", "collision rate", "lower"),
    ("fov_any", "episodes with a FOV violation", "lower"),
    ("fov_steps", "FOV-violation step fraction", "lower"),
    ("rmse_px", "median RMSE (px)", "lower"),
    ("cost", "mean closed-loop cost (eq. 47 c_k)", "lower"),
)


def episodes(cfg, params, scenes, keys, steps, chunk):
    import jax
    import jax.numpy as jnp

    from covg_jax.sim import episode as sim

    def one(sk):
        traj, m = sim.rollout(cfg, params, sk[0], sk[1], steps)
        act = traj.active.astype(traj.u.dtype)
        cost = jnp.sum(act * traj.info.stage_cost) / jnp.maximum(jnp.sum(act), 1.0)
        return {"success": m.success, "collision": m.collision, "fov_any": m.fov_violation_steps > 0,
                "fov_steps": m.fov_violation_steps / jnp.maximum(m.steps, 1), "rmse_px": m.rmse_px, "cost": cost,
                "steps": m.steps, "valid": m.valid}

    fn = jax.jit(lambda p, sc, ks: jax.lax.map(one, (sc, ks), batch_size=cfg.sim.map_batch))
    n = int(keys.shape[0])
    parts = []
    for s in range(0, n, chunk):
        sl = lambda a: a[s:s + chunk]  # noqa: E731
        sc = sim.pad_to(jax.tree_util.tree_map(sl, scenes), chunk)
        ks = sim.pad_to(sl(keys), chunk)
        out = fn(params, sc, ks)
        parts.append({k: np.asarray(v)[: min(chunk, n - s)] for k, v in out.items()})
        print(f"  {min(s + chunk, n)}/{n} episodes", flush=True)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def stat(name, a):
    a = np.asarray(a, float)
    return float(np.median(a)) if name == "rmse_px" else float(np.mean(a))


def bootstrap(name, a, b=None, n=2000, seed=0):
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n, len(a)))
    if b is None:
        vals = [stat(name, np.asarray(a)[i]) for i in idx]
    else:
        vals = [stat(name, np.asarray(a)[i]) - stat(name, np.asarray(b)[i]) for i in idx]
    return float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default=str(Path(__file__).resolve().parent.parent / "checkpoints" / "paper_sim"))
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--seed", type=int, default=3003)
    ap.add_argument("--steps", type=int, default=None, help="episode steps (default sim.steps of the bundle's config)")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--out", default="docs/figures/training/eval")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp

    from covg_jax.control import controller as ctl
    from covg_jax import export
    from covg_jax.sim.sweep import make_scenes

    t0 = time.perf_counter()
    man, cfg, trained = export.load_bundle(args.bundle, jnp.float32)
    steps = args.steps or cfg.sim.steps
    untrained = ctl.init_params(cfg, jnp.float32)
    scenes = make_scenes(cfg, args.scenes, args.seed, False, jnp.float32)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), 2), args.scenes)
    res = {}
    for arm, p in (("untrained", untrained), ("trained", trained)):
        print(f"{arm}: {args.scenes} episodes x {steps} steps", flush=True)
        res[arm] = episodes(cfg, p, scenes, keys, steps, args.chunk)
    valid = res["trained"]["valid"].astype(bool)
    table = {}
    for key, label, better in METRICS:
        a, b = res["trained"][key][valid], res["untrained"][key][valid]
        d = stat(key, a) - stat(key, b)
        lo, hi = bootstrap(key, a, b)
        sign = "better" if (d > 0) == (better == "higher") else "worse"
        table[key] = {"label": label, "untrained": stat(key, b), "untrained_ci": bootstrap(key, b), "trained": stat(key, a),
                      "trained_ci": bootstrap(key, a), "diff": d, "diff_ci": [lo, hi],
                      "significant": bool(lo > 0 or hi < 0), "direction": "same" if d == 0 else sign}
    summary = {"bundle": args.bundle, "bundle_sha256": man["content_sha256"], "scenes": int(valid.sum()), "seed": args.seed,
               "steps": steps, "wall_s": time.perf_counter() - t0, "metrics": table,
               "trained_better_beyond_ci": [k for k, v in table.items() if v["significant"] and v["direction"] == "better"],
               "trained_worse_beyond_ci": [k for k, v in table.items() if v["significant"] and v["direction"] == "worse"]}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(summary, indent=2) + "\n")
    f = lambda v: f"{v:.3g}"  # noqa: E731
    lines = [f"Held-out random scenes: {int(valid.sum())} (seed {args.seed}), {steps} steps each, float32; "
             f"95% bootstrap intervals; difference = trained - untrained, paired by scene.", "",
             "| metric | untrained | trained | difference [95% CI] | beyond CI? |", "| --- | --- | --- | --- | --- |"]
    for key, v in table.items():
        lines.append(f"| {v['label']} | {f(v['untrained'])} [{f(v['untrained_ci'][0])}, {f(v['untrained_ci'][1])}] | "
                     f"{f(v['trained'])} [{f(v['trained_ci'][0])}, {f(v['trained_ci'][1])}] | "
                     f"{v['diff']:+.3g} [{v['diff_ci'][0]:+.3g}, {v['diff_ci'][1]:+.3g}] | "
                     f"{('yes, ' + v['direction']) if v['significant'] else 'no'} |")
    (out / "eval.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(json.dumps({k: v for k, v in summary.items() if k != "metrics"} | {k: [v["trained"], v["untrained"], v["diff_ci"]] for k, v in table.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
