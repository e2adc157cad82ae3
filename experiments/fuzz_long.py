"""The config, bundle and online-step fuzz tests under the hypothesis "long" profile (tests/conftest.py).

    PYTHONPATH=. python experiments/fuzz_long.py [--examples 1000] [--only config|bundle|online|bag] [--seed S]

Runs ``pytest`` on the fuzz tests of FILES (config, bundle, the OnlineController.step fuzz, and the bag fuzz) with ``HYPOTHESIS_PROFILE=long``
and ``FUZZ_EXAMPLES=<examples>`` (examples per property test; the default run uses the "ci" profile),
with hypothesis statistics on, and sums the examples hypothesis ran per file. The pytest output
(the falsifying example of any failure included) goes to stdout; the last line is one JSON object
of figures: examples run per file, property tests, failures, wall time. Exit status: pytest's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FILES = {"config": "tests/test_fuzz_config.py", "bundle": "tests/test_fuzz_bundle.py",
         "online": "tests/test_guard.py::test_fuzz_online_step_never_fails_open",  # OnlineController.step sequences
         "bag": "tests/test_bag.py::test_fuzzed_bags_never_fail_other_than_with_a_bag_error"}  # cut / damaged MCAP bags, replayed
# hypothesis --hypothesis-show-statistics, one line per phase (explicit, reuse, generate, shrink):
# "- 30 passing, 0 failing, and 0 invalid test cases" (older: "30 passing examples, 0 failing examples, ...")
_STAT = re.compile(r"(\d+) passing(?: examples?)?, (\d+) failing(?: examples?)?,(?: and)? (\d+) invalid")
_TEST = re.compile(r"^(tests/test_\w+\.py)::(\S+?):\s*$")
_KEY = {f.split("::")[0]: k for k, f in FILES.items()}


def count_examples(output: str) -> dict:
    """Examples (passing + failing) and property tests per fuzz file, from hypothesis's statistics."""
    counts = {k: {"examples": 0, "property_tests": 0, "invalid": 0} for k in FILES}
    which = None
    seen = set()
    for line in output.splitlines():
        m = _TEST.match(line.strip())
        if m:
            which = _KEY.get(m.group(1))
            if which is None:
                continue
            if m.group(0) not in seen:
                seen.add(m.group(0))
                counts[which]["property_tests"] += 1
            continue
        s = _STAT.search(line)
        if s and which:
            counts[which]["examples"] += int(s.group(1)) + int(s.group(2))
            counts[which]["invalid"] += int(s.group(3))
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--examples", type=int, default=1000, help="max examples per property test (FUZZ_EXAMPLES)")
    ap.add_argument("--only", choices=sorted(FILES), default=None)
    ap.add_argument("--seed", default=None, help="hypothesis seed (default: random)")
    ap.add_argument("-x", "--exitfirst", action="store_true")
    args = ap.parse_args(argv)
    files = [FILES[args.only]] if args.only else list(FILES.values())
    env = dict(os.environ, HYPOTHESIS_PROFILE="long", FUZZ_EXAMPLES=str(args.examples))
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    with tempfile.TemporaryDirectory() as tmp:
        junit = Path(tmp) / "junit.xml"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--hypothesis-profile=long",
               "--hypothesis-show-statistics", f"--junitxml={junit}", *files]
        if args.seed is not None:
            cmd.append(f"--hypothesis-seed={args.seed}")
        if args.exitfirst:
            cmd.append("-x")
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        wall = time.perf_counter() - t0
        sys.stdout.write(proc.stdout)
        tests = failures = errors = skipped = 0
        if junit.exists():
            for suite in ET.parse(junit).getroot().iter("testsuite"):
                tests += int(suite.get("tests", 0))
                failures += int(suite.get("failures", 0))
                errors += int(suite.get("errors", 0))
                skipped += int(suite.get("skipped", 0))
    counts = count_examples(proc.stdout)
    figures = {
        "profile": "long", "examples_per_test": args.examples, "seed": args.seed,
        **{f"examples_{k}": counts[k]["examples"] for k in FILES},
        **{f"property_tests_{k}": counts[k]["property_tests"] for k in FILES},
        "invalid_examples": sum(c["invalid"] for c in counts.values()),
        "tests": tests, "failures": failures + errors, "skipped": skipped, "pytest_rc": proc.returncode,
        "wall_s": round(wall, 1),
    }
    print(json.dumps(figures))
    return proc.returncode


if __name__ == "__main__":
    sys.exit(main())
