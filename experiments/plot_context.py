"""Pictures of what was learned (issue 28 item 5): each schedule of a bundle's context map (D10)
over pairs of context features (the others at a typical value), and the critic's eigenvalues
beside the untrained ones.

    python experiments/plot_context.py --bundle out/train_es/bundle --out docs/figures/training/es
    python experiments/plot_context.py --bundle checkpoints/paper_sim --untrained-too

The last line printed is one JSON object: the range each schedule takes over the plotted planes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax import bundle
from covg_jax.control import adp, context

# feature pairs of the planes, and the value of every other feature there (a robot in the open,
# camera well conditioned, the image error moderate, the plant doing what it is told)
PAIRS = (("m_goal", "m_err"), ("m_obs", "m_free"), ("m_goal", "m_free"), ("m_goal", "m_motion"))
TYPICAL = {"m_fov": 1.0, "m_cond": 0.6, "m_control": 0.5, "m_obs": 1.0, "m_goal": 0.3, "m_free": 1.0, "m_err": 0.5, "m_motion": 1.0}


def planes(ctx: context.ContextParams, n: int = 41) -> dict:
    """{pair: {schedule: (n, n) values}} over [0, 1]^2 of each pair."""
    g = np.linspace(0.0, 1.0, n)
    out = {}
    for a, b in PAIRS:
        base = np.array([TYPICAL[f] for f in context.FEATURES])
        A, B = np.meshgrid(g, g, indexing="xy")
        c = np.repeat(base[None], n * n, 0)
        c[:, context.FEATURES.index(a)] = A.ravel()
        c[:, context.FEATURES.index(b)] = B.ravel()
        sc = jax.vmap(lambda x: context.schedule(context.outputs(ctx, x)))(jnp.asarray(c, ctx.bias.dtype))
        out[(a, b)] = {s: np.asarray(getattr(sc, s)).reshape(n, n) for s in context.SCHEDULES}
    return out


def figure(ctx: context.ContextParams, critic: adp.CriticParams, path: Path, title: str) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pl = planes(ctx)
    fig, axes = plt.subplots(len(PAIRS), len(context.SCHEDULES) + 1, figsize=(3.1 * (len(context.SCHEDULES) + 1), 2.8 * len(PAIRS)))
    ranges = {}
    for i, pair in enumerate(PAIRS):
        for j, s in enumerate(context.SCHEDULES):
            lo, _, hi = context.RANGES[s]
            v = pl[pair][s]
            ranges.setdefault(s, [np.inf, -np.inf])
            ranges[s] = [min(ranges[s][0], float(v.min())), max(ranges[s][1], float(v.max()))]
            im = axes[i, j].imshow(v, origin="lower", extent=(0, 1, 0, 1), vmin=lo, vmax=hi, cmap="viridis", aspect="auto")
            axes[i, j].set_xlabel(pair[0])
            axes[i, j].set_ylabel(pair[1])
            if i == 0:
                axes[i, j].set_title(s)
            fig.colorbar(im, ax=axes[i, j], fraction=0.046)
        axes[i, -1].axis("off")
    ax = axes[0, -1]
    ax.axis("on")
    for name, L, mk in (("P_risk", critic.L_risk, "o"), ("P_safe", critic.L_safe, "s")):
        ev = np.exp(np.linalg.eigvalsh(np.asarray(L, np.float64)))
        ax.semilogy(np.arange(len(ev)), ev, mk + "-", label=name)
    ax.axhline(1.0, color="k", lw=0.8, ls=":", label="untrained (I)")
    ax.set_title("critic eigenvalues")
    ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return ranges


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", required=True, help="a bundle folder (format 2)")
    ap.add_argument("--out", default=None, help="output folder (default: the bundle's folder)")
    args = ap.parse_args(argv)
    _, _, params = bundle.load_bundle(args.bundle, jnp.float64)
    out = Path(args.out or args.bundle)
    out.mkdir(parents=True, exist_ok=True)
    ranges = figure(params.context, params.critic, out / "context_map.png", f"context map and critic of {args.bundle}")
    print(f"wrote {out / 'context_map.png'}", file=sys.stderr)
    print(json.dumps({"bundle": args.bundle, "schedule_ranges": ranges}))
    return 0


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    sys.exit(main())
