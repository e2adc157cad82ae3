"""Where the test suite's time goes, from a compile log (tests/conftest.py, COVG_TEST_COMPILE_LOG).

    COVG_TEST_COMPILE_LOG=/tmp/clog.jsonl python -m pytest -q      # one JSON line per test
    python experiments/test_compile_report.py /tmp/clog.jsonl --top 30

Per test file: tests, summed wall seconds, XLA backend compile seconds and count, of them the small
compiles (< 0.2 s: eager primitives and tiny jits, under the persistent cache's threshold), jaxpr
tracing and lowering; then the slowest tests. The last line is one JSON object with the totals.
"""

from __future__ import annotations

import argparse
import collections
import json

FIELDS = ("wall_s", "backend_compile_duration", "backend_compile_duration_n", "small_compile_s", "small_compile_n",
          "jaxpr_trace_duration", "jaxpr_to_mlir_module_duration")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", help="the JSON-lines file COVG_TEST_COMPILE_LOG wrote")
    ap.add_argument("--top", type=int, default=20, help="slowest tests to list (default 20)")
    a = ap.parse_args(argv)
    rows = [json.loads(line) for line in open(a.log) if line.strip()]
    files: dict = collections.defaultdict(collections.Counter)
    for r in rows:
        c = files[r["test"].split("::")[0]]
        c["tests"] += 1
        for k in FIELDS:
            c[k] += r.get(k, 0)
    print(f"{'file':44s} {'tests':>5s} {'wall s':>8s} {'compile s':>9s} {'(n)':>6s} {'small s':>8s} {'(n)':>6s} {'trace s':>7s} {'lower s':>7s}")
    total: collections.Counter = collections.Counter()
    for name, c in sorted(files.items(), key=lambda kv: -kv[1]["wall_s"]):
        total.update(c)
        print(f"{name:44s} {c['tests']:5d} {c['wall_s']:8.1f} {c['backend_compile_duration']:9.1f} {c['backend_compile_duration_n']:6d} "
              f"{c['small_compile_s']:8.1f} {c['small_compile_n']:6d} {c['jaxpr_trace_duration']:7.1f} {c['jaxpr_to_mlir_module_duration']:7.1f}")
    print(f"\nslowest {a.top} tests (wall s, compile s, compiles):")
    for r in sorted(rows, key=lambda r: -r["wall_s"])[: a.top]:
        print(f"{r['wall_s']:8.1f} {r.get('backend_compile_duration', 0):8.1f} {r.get('backend_compile_duration_n', 0):5d}  {r['test']}")
    print(json.dumps({"tests": int(total["tests"]), "wall_s_summed_over_workers": round(total["wall_s"], 1),
                      "compile_s": round(total["backend_compile_duration"], 1), "compiles": int(total["backend_compile_duration_n"]),
                      "small_compile_s": round(total["small_compile_s"], 1), "small_compiles": int(total["small_compile_n"]),
                      "trace_s": round(total["jaxpr_trace_duration"], 1), "lower_s": round(total["jaxpr_to_mlir_module_duration"], 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
