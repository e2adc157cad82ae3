"""Why MPC-HC's QP fails: its solver statuses, paired across QP backends on the same random scenes.

MPC-HC (control/baselines/mpc_hc.py, paper A section IV.A) keeps the obstacles as hard rows of its
SQP subproblems; once the base is inside r_f of a lidar hit (or boxed in) no plan can satisfy
them, and the step falls back. The randomized comparison reports 6.2% of its solves failing
(2026-12-25; 2.4% on 2026-12-15 with the interior point as the default QP). This splits the
failed solves by the last SQP subproblem's status (qp.SOLVED / MAX_ITER / INFEASIBLE /
NONFINITE) and by whether the step's clearance margin says the hard rows were satisfiable, for
the dual active set (the default) and the interior point on the same scenes and keys, with the
episodes' outcomes beside them.

    PYTHONPATH=. python experiments/mpc_hc_qp_failures.py [--scenes 128] [--seed 1] [--backends active_set,ipm]

Prints a table, then as its LAST line one JSON object with the figures (rates are fractions of
the active steps).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

STATUS = ("solved", "max_iter", "infeasible", "nonfinite")
MARGIN_BINS_M = (0.0, 0.05, 0.2)  # failed solves binned by d_min - r_f: < 0, [0, 0.05), [0.05, 0.2), >= 0.2 m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=128)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--backends", default="active_set,ipm")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    dtype = jnp.dtype(args.dtype)
    from covg_jax.config import apply_sets, replace, resolve_config
    from covg_jax.control import controller as ctl, controllers
    from covg_jax.sim import episode as sim, sweep
    from covg_jax.studies.reproduce import RANDOM_OVERRIDES

    base = replace(resolve_config("paper_sim"), **RANDOM_OVERRIDES)
    base = apply_sets(base, args.set)
    scenes = sweep.make_scenes(base, args.scenes, args.seed, fixed=False, dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(args.seed), 2), args.scenes)
    valid = np.asarray(scenes.valid, bool)
    figures: dict = {"scenes": int(valid.sum()), "seed": args.seed, "dtype": args.dtype, "steps": base.sim.steps, "dt_s": base.sim.dt,
                     "horizon": base.controller.horizon}
    print(f"MPC-HC on {int(valid.sum())} valid random scenes (seed {args.seed}, dt {base.sim.dt} s, H {base.controller.horizon}, "
          f"{base.sim.steps} steps), {args.dtype}")
    print(f"{'backend':<11} {'success':>8} {'stall':>7} {'solves':>7} {'failed':>8} " + " ".join(f"{s:>10}" for s in STATUS)
          + f" {'fail inside r_f':>16} {'wall s':>7}")
    for backend in args.backends.split(","):
        cfg = replace(controllers.configure(base, "mpc_hc"), **{"controller.qp.backend": backend})
        steps = []  # per chunk: (qp status, failed, d_min - r_f) of the active steps of valid scenes

        def on_chunk(start, m, trajectories):
            traj = trajectories(np.arange(len(m.success)))  # the sweep's own episodes (run_batch)
            info = traj.info
            act = np.asarray(traj.active, bool) & np.asarray(m.valid, bool)[:, None]
            fail = (np.asarray(info.flags) & ctl.FLAG_QP_FAILED) > 0
            # the margin to r_f of the nearest constrained hit (info.d_min); < 0: the base is already
            # inside a hard row's keep-out disc
            margin = np.asarray(info.d_min) - cfg.robot.safety_radius
            steps.append((np.asarray(info.qp_status)[act], fail[act], margin[act]))

        t0 = time.perf_counter()
        m = sim.run_batch(cfg, ctl.init_params(cfg, dtype), scenes, keys, on_chunk=on_chunk)
        wall = time.perf_counter() - t0
        status, fail, margin = (np.concatenate(a) for a in zip(*steps))
        counts = np.bincount(status[fail], minlength=len(STATUS))
        bins = np.bincount(np.digitize(margin[fail], MARGIN_BINS_M), minlength=len(MARGIN_BINS_M) + 1)
        n = max(int(valid.sum()), 1)
        row = {"success_rate": int(np.sum(np.asarray(m.success)[valid])) / n, "stall_rate": int(np.sum(np.asarray(m.stall)[valid])) / n,
               "solves": int(status.size), "failed": int(fail.sum()), "failure_rate": float(fail.sum()) / max(status.size, 1),
               "failed_inside_r_f": int(bins[0]), "wall_s": round(wall, 1)}
        row.update({f"failed_{s}": int(c) for s, c in zip(STATUS, counts)})
        row["failed_margin_quantiles_m"] = {f"q{q}": float(np.percentile(margin[fail], q)) if fail.any() else None for q in (5, 25, 50, 75, 95)}
        row["failed_by_margin_m"] = {"<0": int(bins[0]), "0-0.05": int(bins[1]), "0.05-0.2": int(bins[2]), ">=0.2": int(bins[3])}
        figures[backend] = row
        print(f"{backend:<11} {100 * row['success_rate']:7.1f}% {100 * row['stall_rate']:6.1f}% {row['solves']:7d} "
              f"{100 * row['failure_rate']:7.2f}% " + " ".join(f"{int(c):10d}" for c in counts)
              + f" {row['failed_inside_r_f']:16d} {wall:7.1f}")
        print(f"{'':<11} failed solves by d_min - r_f (m): " + ", ".join(f"{k}: {v}" for k, v in row["failed_by_margin_m"].items())
              + "; quantiles 5/25/50/75/95: " + " / ".join("-" if v is None else f"{v:.2e}" for v in row["failed_margin_quantiles_m"].values()))
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
