"""QP backends on the assembled CoVG-MPC problems: accuracy, vmapped speed, latency, gradients.

    python experiments/bench_qp.py [--problems 256] [--config paper_sim]

Backends (covg_jax.qp): our dense interior point ("ipm", fixed iteration count), qpax (interior
point), jaxopt OSQP (ADMM). Reference: Clarabel at tight tolerances. Gradient check: d/d f of a
scalar of the solution (reverse mode through the solver) against central finite differences.
Prints a table, then as its last line one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from covg_jax import qp  # noqa: E402
from covg_jax.config import resolve_config  # noqa: E402
from covg_jax.qp_problems import random_mpc_problems  # noqa: E402

SETTINGS = {
    "ipm": qp.QPSettings(backend="ipm", max_iter=30, tol=1e-11),
    "qpax": qp.QPSettings(backend="qpax", max_iter=50, tol=1e-8),
    "jaxopt_osqp": qp.QPSettings(backend="jaxopt_osqp", max_iter=1000, tol=1e-6),
}


def reference(H, f, C, d):
    import clarabel
    import scipy.sparse as sp

    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), f.copy(), sp.csc_matrix(C), d.copy(), [clarabel.NonnegativeConeT(len(d))], st).solve()
    return np.asarray(sol.x)


def timed(fn, *args, repeats=3):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--problems", type=int, default=256)
    ap.add_argument("--config", default="paper_sim")
    ap.add_argument("--grad-problems", type=int, default=4)
    ap.add_argument("--backends", default="ipm,qpax,jaxopt_osqp", help="comma-separated subset")
    args = ap.parse_args()
    cfg = resolve_config(args.config)
    probs = random_mpc_problems(cfg, args.problems)
    H, f, C, d = (np.asarray(a) for a in (probs.H, probs.f, probs.C, probs.d))
    print(f"{args.problems} assembled problems, n = {H.shape[1]}, m = {C.shape[1]}, float64, devices {jax.devices()}")
    t0 = time.perf_counter()
    refs = np.stack([reference(H[i], f[i], C[i], d[i]) for i in range(args.problems)])
    ref_s = time.perf_counter() - t0
    out = {"problems": args.problems, "n": int(H.shape[1]), "m": int(C.shape[1]),
           "clarabel_python_loop_problems_per_s": round(args.problems / ref_s, 1)}
    print(f"{'backend':12s} {'max err':>9s} {'med err':>9s} {'viol':>8s} {'iters':>6s} {'vmap p/s':>9s} {'map8 p/s':>9s} {'1-prob ms':>9s} {'grad rel err':>12s}")
    rng = np.random.default_rng(0)
    names = args.backends.split(",")
    for name in names:
        st = SETTINGS[name]
        solve1 = jax.jit(lambda H, f, C, d, st=st: qp.solve(H, f, C, d, st))
        vm = jax.jit(jax.vmap(lambda H, f, C, d, st=st: qp.solve(H, f, C, d, st)))
        mp = jax.jit(lambda H, f, C, d, st=st: jax.lax.map(lambda a: qp.solve(*a, settings=st), (H, f, C, d), batch_size=8))
        sol = vm(H, f, C, d)
        x = np.asarray(sol.x)
        err = np.max(np.abs(x - refs), axis=1) / (1 + np.max(np.abs(refs), axis=1))
        viol = float(np.max(np.einsum("bmn,bn->bm", C, x) - d))
        t_vm = timed(vm, H, f, C, d)
        t_mp = timed(mp, H, f, C, d)
        t_1 = timed(solve1, H[0], f[0], C[0], d[0], repeats=50)
        # gradient of a scalar of the solution w.r.t. f, reverse mode vs central differences
        gerrs = []
        for i in range(args.grad_problems):
            w = jnp.asarray(rng.normal(size=H.shape[1]))
            g = jax.jit(jax.grad(lambda ff, i=i, w=w, st=st: w @ qp.solve(H[i], ff, C[i], d[i], st).x))
            direction = rng.normal(size=H.shape[1])
            an = float(np.asarray(g(jnp.asarray(f[i]))) @ direction)
            h = 1e-6
            xp = reference(H[i], f[i] + h * direction, C[i], d[i])
            xm = reference(H[i], f[i] - h * direction, C[i], d[i])
            fd = float(np.asarray(w) @ (xp - xm) / (2 * h))
            gerrs.append(abs(an - fd) / (abs(fd) + 1e-8))
        gerr = float(np.max(gerrs))
        iters = int(np.max(np.asarray(sol.iterations)))
        print(f"{name:12s} {err.max():9.2e} {np.median(err):9.2e} {max(viol, 0):8.1e} {iters:6d} {args.problems / t_vm:9.1f} {args.problems / t_mp:9.1f} {1e3 * t_1:9.3f} {gerr:12.2e}")
        out.update({
            f"{name}_max_rel_err": float(f"{err.max():.3e}"),
            f"{name}_max_violation": float(f"{max(viol, 0.0):.3e}"),
            f"{name}_max_iterations": iters,
            f"{name}_vmap_problems_per_s": round(args.problems / t_vm, 1),
            f"{name}_map8_problems_per_s": round(args.problems / t_mp, 1),
            f"{name}_single_ms": round(1e3 * t_1, 3),
            f"{name}_grad_max_rel_err": float(f"{gerr:.3e}"),
        })
    for other in ("qpax", "jaxopt_osqp"):
        if "ipm" in names and other in names:
            out[f"ratio_ipm_map8_vs_{other}_best"] = round(
                out["ipm_map8_problems_per_s"] / max(out[f"{other}_vmap_problems_per_s"], out[f"{other}_map8_problems_per_s"]), 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
