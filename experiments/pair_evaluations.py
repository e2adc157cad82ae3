"""Pair two `covg evaluate` runs scene by scene: the same families, scenes, keys and fault draws
(same suite, --scenes and --seed-offset) run under two configs, e.g. a `--set` change that
`--methods` cannot express. Per family: the figures `covg evaluate` gives a method against its
reference (``evaluate.method_summary``: success with Newcombe's paired interval, SPL, time to
success, collisions and final error with paired bootstrap intervals, the failure reasons).

    python experiments/pair_evaluations.py A/per_scene.csv B/per_scene.csv [--method CoVG-MPC]

Differences are B - A over the scenes valid and solvable by the oracle in both. Prints one line
per family, then as its last line one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from covg_jax.studies import evaluate as ev


def pair_family(ma: dict, mb: dict) -> dict:
    """``method_summary`` of run B against run A on the scenes both hold as valid and solvable."""
    if len(ma["valid"]) != len(mb["valid"]):
        raise SystemExit("the two runs do not hold the same scenes (same suite, --scenes, --seed-offset?)")
    keep = ma["valid"] & ma["oracle_solvable"] & mb["valid"] & mb["oracle_solvable"]
    return {"a": ev.method_summary(ma, None, keep), "b": ev.method_summary(mb, ma, keep)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="per_scene.csv of the reference run")
    ap.add_argument("b", help="per_scene.csv of the run compared with it")
    ap.add_argument("--method", default="CoVG-MPC", help="the method label to pair (default CoVG-MPC)")
    args = ap.parse_args()
    A, B = ev.read_per_scene(args.a), ev.read_per_scene(args.b)
    out = {}
    for fam, by_method in A.items():
        if args.method not in by_method or args.method not in B.get(fam, {}):
            continue
        f = out[fam] = pair_family(by_method[args.method], B[fam][args.method])
        a, b, d = f["a"], f["b"], f["b"]["vs_reference"]
        ds, dspl, dfe = d["success"], d["spl"], d["final_error_px"]
        print(f"{fam:10s} n={b['scenes']:4d}  success {100 * a['success']['rate']:.1f} -> {100 * b['success']['rate']:.1f}% "
              f"({100 * ds['diff']:+.1f} [{100 * ds['ci95'][0]:+.1f}, {100 * ds['ci95'][1]:+.1f}])  "
              f"SPL {dspl['diff']:+.4f} [{dspl['ci95'][0]:+.4f}, {dspl['ci95'][1]:+.4f}]  "
              f"final error {dfe['diff']:+.2f} px [{dfe['ci95'][0]:+.2f}, {dfe['ci95'][1]:+.2f}]  "
              f"collisions {a['collision']['k']} -> {b['collision']['k']}  reasons {a['reasons']} -> {b['reasons']}")
    if not out:
        raise SystemExit(f"no family with method {args.method!r} in both runs")
    print(json.dumps(out, default=lambda x: x.item() if isinstance(x, np.generic) else str(x)))


if __name__ == "__main__":
    main()
