"""Pair two `covg evaluate` runs scene by scene: the same families, scenes, keys and fault draws
(same suite, --scenes and --seed-offset) run under two configs, e.g. a `--set` change that
`--methods` cannot express. Per family: success (paired difference, Newcombe's interval), mean SPL
and median final error (paired bootstrap), collisions and the failure reasons of each run.

    python experiments/pair_evaluations.py A/per_scene.csv B/per_scene.csv [--spec covg_mpc]

Differences are B - A over the scenes valid and solvable by the oracle in both. Prints one line
per family, then as its last line one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import collections
import csv
import json

import numpy as np

from covg_jax.studies import evaluate as ev


def load(path: str) -> dict:
    rows = collections.defaultdict(list)
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            rows[(r["family"], r["spec"])].append(r)
    return rows


def column(rows: list, key: str, keep: np.ndarray) -> np.ndarray:
    return np.array([float(r[key]) if r[key] != "" else np.nan for r in rows])[keep]


def pair_family(ra: list, rb: list) -> dict:
    if [r["scene"] for r in ra] != [r["scene"] for r in rb]:
        raise SystemExit("the two runs do not hold the same scenes (same suite, --scenes, --seed-offset?)")
    ok = lambda rs: np.array([r["valid"] == "1" and r["oracle_solvable"] == "1" for r in rs])
    keep = ok(ra) & ok(rb)
    sa, sb = column(ra, "success", keep).astype(bool), column(rb, "success", keep).astype(bool)
    reasons = lambda rs: dict(collections.Counter(r["reason"] for r, k in zip(rs, keep) if k and r["reason"] != "success"))
    return {
        "scenes": int(keep.sum()),
        "success_a_pct": 100 * float(sa.mean()), "success_b_pct": 100 * float(sb.mean()),
        "success_diff": ev.paired(sb, sa),
        "spl_diff": ev.paired(column(rb, "spl", keep), column(ra, "spl", keep)),
        "final_error_px_median_diff": ev.paired(column(rb, "final_error_px", keep), column(ra, "final_error_px", keep), stat="median"),
        "collisions_a": int(column(ra, "collision", keep).sum()), "collisions_b": int(column(rb, "collision", keep).sum()),
        "reasons_a": reasons(ra), "reasons_b": reasons(rb),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="per_scene.csv of the reference run")
    ap.add_argument("b", help="per_scene.csv of the run compared with it")
    ap.add_argument("--spec", default="covg_mpc", help="the method spec to pair (default covg_mpc)")
    args = ap.parse_args()
    A, B = load(args.a), load(args.b)
    out = {}
    for (fam, spec), ra in A.items():
        if spec != args.spec or (fam, spec) not in B:
            continue
        f = out[fam] = pair_family(ra, B[(fam, spec)])
        ds, dspl, dfe = f["success_diff"], f["spl_diff"], f["final_error_px_median_diff"]
        print(f"{fam:10s} n={f['scenes']:4d}  success {f['success_a_pct']:.1f} -> {f['success_b_pct']:.1f}% "
              f"({100 * ds['diff']:+.1f} [{100 * ds['ci95'][0]:+.1f}, {100 * ds['ci95'][1]:+.1f}])  "
              f"SPL {dspl['diff']:+.4f} [{dspl['ci95'][0]:+.4f}, {dspl['ci95'][1]:+.4f}]  "
              f"final error {dfe['diff']:+.2f} px [{dfe['ci95'][0]:+.2f}, {dfe['ci95'][1]:+.2f}]  "
              f"collisions {f['collisions_a']} -> {f['collisions_b']}  reasons {f['reasons_a']} -> {f['reasons_b']}")
    if not out:
        raise SystemExit(f"no family with method spec {args.spec!r} in both runs")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
