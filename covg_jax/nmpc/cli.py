"""Paper B entry points for the ``covg`` command.

    covg iss-bound CONFIG [--json]      the bound of eq. B17 with every intermediate (Lemmas 1-4,
                                        Assumptions 3-4, printed/implied/formula/numerical C_f);
                                        --set KEY=VALUE (repeatable) overrides a config value
    covg reproduce paper-b [--out DIR]  Section IV of paper B and our Monte Carlo (`reproduce`)

Wire into covg_jax/cli.py with ``nmpc_cli.register(sub)`` and ``nmpc_cli.reproduce(out)``.
"""
from __future__ import annotations

import json
from pathlib import Path

from covg_jax.config import add_set_argument, parse_sets
from covg_jax.nmpc.config import load_paper_b, replace


def _cmd_iss_bound(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from covg_jax.nmpc import iss

    cfg = load_paper_b(args.config)
    over = parse_sets(args.set)
    if over:
        cfg = replace(cfg, **over)  # a ConfigError names the key and the value
    rep = iss.bound_report(cfg, numerical=True, vertex=True)
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(iss.format_report(rep))
    return 0


def register(subparsers) -> None:
    """Add the ``iss-bound`` subcommand to an argparse subparsers object."""
    b = subparsers.add_parser("iss-bound", help="paper B: disturbance bound of eq. B17 with every intermediate")
    b.add_argument("config", nargs="?", default="paper_b", help="YAML path or 'paper_b' (configs/paper_b.yaml)")
    b.add_argument("--json", action="store_true", help="print the full report as JSON")
    add_set_argument(b, "a paper B config value", "; e.g. --set bound.cf_samples=64")
    b.set_defaults(func=_cmd_iss_bound)


def reproduce(out: Path, quick: bool = False, runs: int | None = None, config: str | Path | None = None) -> dict:
    """Reproduce paper B (bound, PnP initial pose, IBVS vs NMPC, Figs. 3-6, Monte Carlo) into `out`;
    returns the results dict (also written to out/results.json and out/results.md)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from covg_jax.nmpc import experiment

    return experiment.reproduce(load_paper_b(config), Path(out), quick=quick, runs=runs)
