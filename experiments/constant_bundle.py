"""A bundle with a constant context (kappa fixed, every other parameter untrained): the hand-made
alternative a learned context map is compared with (issue 28; docs/training.md).

    python experiments/constant_bundle.py --set goal_gain=0.5 --out out/bundles/goal_gain_0.5
    python experiments/constant_bundle.py --gated-goal-gain 0.5 --out out/bundles/gated_goal_gain
    python experiments/constant_bundle.py --set goal_gain=0.5 --gate m_motion --out out/bundles/motion_gated

``--gate FEATURE``: the ``--set`` values where FEATURE is 0, neutral where it is 1 (``context.gated``,
D11: e.g. the slower approach only where the plant does not do what it is told).

``--gated-goal-gain G``: instead of a constant, the context map fitted (least squares over random
context samples) to a goal gain of G beyond 0.6 m of the goal and 1 within 0.2 m (a hand-made map).

The last line printed is one JSON object naming the bundle and its schedules.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp

from covg_jax import bundle
from covg_jax.config import resolve_config
from covg_jax.control import context
from covg_jax.control import controller as ctl
import numpy as np


def gated_goal_gain(base: context.ContextParams, far: float, near_m: float = 0.2, far_m: float = 0.6,
                    samples: int = 20000, seed: int = 0) -> context.ContextParams:
    """The map whose goal gain is ``far`` beyond ``far_m`` of the goal and 1 within ``near_m``
    (log2 of the gain linear in between), fitted by ridge least squares over uniform context samples."""
    rng = np.random.default_rng(seed)
    C = rng.random((samples, len(context.FEATURES)))
    d = -np.log(np.maximum(C[:, context.FEATURES.index("m_goal")], 1e-6))  # m_goal = exp(-d / 1 m)
    w = np.clip((d - near_m) / (far_m - near_m), 0.0, 1.0)
    target = np.arctanh(w * np.clip(np.log2(far), -0.995, 0.995))  # 2^tanh(o): tanh o = log2(gain), linear in w
    cen, lw = np.asarray(base.centres, float), np.asarray(base.log_widths, float)
    Phi = np.exp(-((C[:, None, :] - cen[None]) ** 2).sum(-1) / (2 * np.exp(2 * lw)[None]))
    X = np.concatenate([Phi, np.ones((samples, 1))], 1)
    sol = np.linalg.solve(X.T @ X + 1e-3 * np.eye(X.shape[1]), X.T @ target)
    W = np.zeros(np.asarray(base.weights).shape)
    b = np.zeros(len(context.SCHEDULES))
    k = context.SCHEDULES.index("goal_gain")
    W[:, k], b[k] = sol[:-1], sol[-1]
    return base.replace(weights=jnp.asarray(W, base.weights.dtype), bias=jnp.asarray(b, base.bias.dtype))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="paper_sim", help="config name or path the bundle is for")
    ap.add_argument("--set", action="append", default=[], metavar="SCHEDULE=VALUE",
                    help=f"a constant schedule value (repeatable); schedules: {', '.join(context.SCHEDULES)}")
    ap.add_argument("--gated-goal-gain", type=float, default=None, metavar="G",
                    help="fit the map to a goal gain G far from the goal and 1 near it (instead of --set)")
    ap.add_argument("--gate", default=None, metavar="FEATURE", choices=context.FEATURES,
                    help="apply the --set values only where this context feature is 0 (neutral where it is 1)")
    ap.add_argument("--out", required=True, help="bundle folder to write")
    args = ap.parse_args(argv)
    values = {}
    for kv in args.set:
        k, _, v = kv.partition("=")
        values[k] = float(v)
    cfg = resolve_config(args.config)
    base = ctl.init_params(cfg, jnp.float64)
    if args.gated_goal_gain is not None:
        params = base.replace(context=gated_goal_gain(base.context, args.gated_goal_gain))
        values = {"gated_goal_gain": args.gated_goal_gain}
    elif args.gate is not None:
        params = base.replace(context=context.gated(values, base.context, args.gate))
        values = {**values, "gate": args.gate}
    else:
        params = base.replace(context=context.constant(values, base.context))
    bundle.write_bundle(args.out, cfg, params, ("float64", "float32"), source={"context": values})
    print(json.dumps({"bundle": args.out, "schedules": values}))
    return 0


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    sys.exit(main())
