"""Latency of one jitted CoVG-MPC controller step (one scene), float64 and float32, and the QP's
share of it (paper A: the loop budget is 20 ms at 50 Hz; our goal is a median <= 1 ms).

    python experiments/bench_step.py [--config paper_sim] [--repeats 300] [--backend ipm]
                                     [--methods covg_mpc,covg_mpc_paper] [--set KEY=VALUE]
                                     [--variant no_pinch:controller.guidance.w_impassable=0]

Every method and dtype of a horizon runs in the same process, timed interleaved (blocks of 10
calls of each in turn, ``benchtime.time_interleaved``), so the default controller and paper A's
method as printed see the same noise of a shared machine and their ratio is a paired figure.
Prints a table, then as its last line one JSON object with the figures (keys of methods after
the first carry its name). ``--set`` overrides the config of every method; ``--variant
LABEL:KEY=VALUE[;KEY=VALUE]`` (repeatable) adds a row: the first method with those overrides, timed
interleaved with the others (the cost of one option, paired).
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from benchtime import time_interleaved  # experiments/benchtime.py (the script folder is on sys.path)

jax.config.update("jax_enable_x64", True)

from covg_jax.control import controller as ctl, controllers
from covg_jax.solvers import qp
from covg_jax.sim import episode as sim  # noqa: E402
from covg_jax.config import ConfigError, parse_sets, replace, resolve_config  # noqa: E402
from covg_jax.model.scene import scene_from_config  # noqa: E402
from covg_jax.bundle import deployed_step, initial_carry  # noqa: E402


def calls(cfg, dtype):
    """The jitted calls of one (method, dtype) with their arguments: the whole step (``ctl.step``
    on pytrees), the deployed step (``bundle.deployed_step``: the same step with its carry packed
    one buffer per dtype, as ``OnlineController`` and a bundle's serialized function run it), the
    assembly alone (``prepare``: sense -> learn -> guide -> the QP's data) and the QP solve alone."""
    scene = scene_from_config(cfg, dtype)
    params = ctl.init_params(cfg, dtype)
    obs, _ = sim.sense(cfg, scene, scene.start_state, jnp.zeros((), dtype), jax.random.PRNGKey(0))
    cs = ctl.init_state(cfg, params, obs, dtype)
    # one step first so that the state has a previous transition (TD and depth run)
    step = jax.jit(lambda p, c, o: ctl.step(cfg, p, c, o, scene.s_star, scene.Z_star))
    _, cs, _ = step(params, cs, obs)
    prep = jax.jit(lambda p, c, o: ctl.prepare(cfg, p, c, o, scene.s_star, scene.Z_star).problem)
    prob = prep(params, cs, obs)
    settings = ctl.qp_settings(cfg, dtype)
    solve = jax.jit(lambda H, f, C, d: qp.solve(H, f, C, d, settings).x)
    f, _, layout, _ = deployed_step(cfg, dtype)
    carry = tuple(jax.device_put(initial_carry(layout, cs)))
    dargs = (*jax.tree_util.tree_leaves(params), *carry, *jax.tree_util.tree_leaves(obs), scene.s_star, scene.Z_star)
    return (dict(step=(step, (params, cs, obs)), deployed=(jax.jit(f), dargs), assembly=(prep, (params, cs, obs)),
                 qp=(solve, (prob.H, prob.f, prob.C, prob.d))),
            (int(prob.H.shape[0]), int(prob.C.shape[0])))


def bench(cfgs: dict, repeats: int) -> dict:
    """Median / p99 ms of every (method, dtype) of ``cfgs`` ((method, dtype name) -> config), all
    timed interleaved (``benchtime.time_interleaved``): the methods' ratios are paired."""
    every, shapes = {}, {}
    for key, cfg in cfgs.items():
        cs, shapes[key] = calls(cfg, getattr(jnp, key[1]))
        every.update({(key, part): c for part, c in cs.items()})
    t = time_interleaved(every, repeats=repeats, warmup=2)  # compile + warm
    out = {}
    for key in cfgs:
        med = {part: 1e3 * float(np.median(t[(key, part)])) for part in ("step", "deployed", "assembly", "qp")}
        out[key] = dict(step_ms=med["step"], step_p99_ms=1e3 * float(np.percentile(t[(key, "step")], 99)),
                        deployed_ms=med["deployed"], deployed_p99_ms=1e3 * float(np.percentile(t[(key, "deployed")], 99)),
                        assemble_ms=med["assembly"], qp_ms=med["qp"], n=shapes[key][0], m=shapes[key][1])
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="paper_sim")
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--backend", default=None, help="override controller.qp.backend")
    ap.add_argument("--methods", default="covg_mpc,covg_mpc_paper", help="comma-separated controller names")
    ap.add_argument("--horizons", default=None, metavar="3,5,10",
                    help="comma-separated prediction horizons, each reported beside the others (JSON keys end in _H<h>; "
                         "default: the config's horizon only, keys without suffix)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override of every method (repeatable), e.g. --set controller.guidance.w_impassable=0")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL:KEY=VALUE[;KEY=VALUE]",
                    help="an extra row: the first method with these overrides, timed beside the others (repeatable)")
    from covg_jax import cache

    cache.add_arguments(ap)
    args = ap.parse_args()
    cache.enable_from_args(args)  # the persistent compilation cache (docs/compile_cache.md)
    base = resolve_config(args.config)
    try:
        if args.backend:
            base = replace(base, **{"controller.qp.backend": args.backend})
        if args.set:
            base = replace(base, **parse_sets(args.set))
        methods = [m for m in args.methods.split(",") if m]
        variants = {}
        for v in args.variant:
            label, sep, sets = v.partition(":")
            if not sep or not label or label in methods or label in variants:
                ap.error(f"--variant {v!r}: expected a new LABEL:KEY=VALUE[;KEY=VALUE]")
            variants[label] = parse_sets([kv for kv in sets.split(";") if kv])
            replace(base, **variants[label])  # refused here with the key and value, before any timing
    except ConfigError as exc:
        ap.error(str(exc))
    names = methods + list(variants)

    def configured(cfg, name):
        if name in variants:
            return replace(controllers.configure(cfg, methods[0]), **variants[name])
        return controllers.configure(cfg, name)
    horizons = [int(h) for h in args.horizons.split(",") if h] if args.horizons else [None]
    out = {}
    print(f"config {args.config}, horizon {'/'.join(str(h) for h in horizons) if args.horizons else base.controller.horizon}, "
          f"backend {base.controller.qp.backend}, devices {jax.devices()}")
    print(f"{'method':15s} {'H':>3s} {'dtype':8s} {'step median':>12s} {'step p99':>10s} {'deployed':>10s} {'dep. p99':>10s} "
          f"{'assembly':>10s} {'QP solve':>10s} {'QP share':>9s}  (n, m)")
    for h in horizons:
        hbase = base if h is None else replace(base, **{"controller.horizon": h})
        hs = "" if h is None else f"_H{h}"
        dtypes = ("float64", "float32")
        res = bench({(method, name): configured(hbase, method) for method in names for name in dtypes}, args.repeats)
        for i, method in enumerate(names):
            suffix = ("" if i == 0 else f"_{method}") + hs
            for name in dtypes:
                r = res[(method, name)]
                share = r["qp_ms"] / r["step_ms"]
                print(f"{method:15s} {hbase.controller.horizon:3d} {name:8s} {r['step_ms']:10.3f}ms {r['step_p99_ms']:8.3f}ms "
                      f"{r['deployed_ms']:8.3f}ms {r['deployed_p99_ms']:8.3f}ms {r['assemble_ms']:8.3f}ms {r['qp_ms']:8.3f}ms {100 * share:8.1f}%  ({r['n']}, {r['m']})", flush=True)
                out.update({
                    f"median_step_ms_{name}{suffix}": round(r["step_ms"], 4),
                    f"p99_step_ms_{name}{suffix}": round(r["step_p99_ms"], 4),
                    f"median_deployed_step_ms_{name}{suffix}": round(r["deployed_ms"], 4),
                    f"p99_deployed_step_ms_{name}{suffix}": round(r["deployed_p99_ms"], 4),
                    f"median_qp_ms_{name}{suffix}": round(r["qp_ms"], 4),
                    f"median_assembly_ms_{name}{suffix}": round(r["assemble_ms"], 4),
                    f"qp_share_{name}{suffix}": round(share, 3),
                })
            if i > 0:
                for name in ("float64", "float32"):
                    out[f"ratio_step_{names[0]}_vs_{method}_{name}{hs}"] = round(
                        out[f"median_step_ms_{name}{hs}"] / out[f"median_step_ms_{name}{suffix}"], 3)
                    out[f"ratio_deployed_step_{names[0]}_vs_{method}_{name}{hs}"] = round(
                        out[f"median_deployed_step_ms_{name}{hs}"] / out[f"median_deployed_step_ms_{name}{suffix}"], 3)
        out[f"ratio_step_vs_20ms_budget_float64{hs}"] = round(20.0 / out[f"median_step_ms_float64{hs}"], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
