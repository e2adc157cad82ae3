"""Paper B's constants and the disturbance bound: Lemma 1 (C_f), Lemma 2 (tightening, eq. B13),
Lemma 3 (eq. B14), Lemma 4 (C_F, eq. B15), Assumptions 3-4 (C_E, alpha_eps) and Theorem 1 (eq. B17).

`numerical_cf` estimates the Lipschitz constant of the nominal model f(s, V) = s + dt L(s, z) V
(eq. B6-B7) in s over S_set x V_set (x the depth box for "known z"): the largest spectral norm of
df/ds, by autodiff over a dense uniform sample plus projected gradient ascent from the best
samples.  Because df/ds is affine in s, in V and in 1/z separately, its norm is convex in each
block and the maximum sits at a vertex of the boxes; `vertex_cf` enumerates them (an exact value
for the sampled model, used as a check on the estimate).
"""
from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.nmpc.model import euler_step


# ------------------------------------------------------------------------------------------------
# closed-form constants (as printed)


def lemma1_cf(dt, lam, z_star, T_max, w_max, u_bar, v_bar, case: str) -> dict:
    """Lemma 1's C_f as printed: 5 sqrt(2) max{1, ...} for "constant" or "known" z.

    "max(u_bar v_bar)" is read as the product u_bar * v_bar (reading it as max(u_bar, v_bar) changes
    no result: every term but the 1 is below 0.03 with the paper's numbers)."""
    Tx, Ty, Tz = T_max
    wx, wy, wz = w_max
    uv = u_bar * v_bar
    r2 = math.sqrt(2.0)
    if case == "constant":
        terms = {
            "1": 1.0,
            "dt*Tz/z*": dt * Tz / z_star,
            "2sqrt2*wx*dt*max(u*v)/lam": 2 * r2 * wx * dt * uv / lam,
            "2sqrt2*wy*dt*max(u*v)/lam": 2 * r2 * wy * dt * uv / lam,
            "2*dt*wy*u/lam": 2 * dt * wy * u_bar / lam,
            "2*dt*wx*v/lam": 2 * dt * wx * v_bar / lam,
            "dt*wz": dt * wz,
        }
    elif case == "known":
        terms = {
            "1": 1.0,
            "dt*Tz*u/z*": dt * Tz * u_bar / z_star,
            "2sqrt2*wx*dt*max(u*v)/lam": 2 * r2 * wx * dt * uv / lam,
            "2*dt*wy*u/lam": 2 * dt * wy * u_bar / lam,
            "2sqrt2*wy*dt*max(u*v)/lam": 2 * r2 * wy * dt * uv / lam,
            "2*dt*wx*v/lam": 2 * dt * wx * v_bar / lam,
            "dt*lam*Tx/z*": dt * lam * Tx / z_star,
            "dt*lam*Ty/z*": dt * lam * Ty / z_star,
            "dt*wz": dt * wz,
        }
    else:
        raise ValueError(f"case: unknown {case!r}; expected 'constant' or 'known'")
    m = max(terms.values())
    return {"terms": terms, "max": m, "cf": 5.0 * r2 * m}


def eq_b17(alpha_eps, alpha_eps_f, C_E, C_f, N) -> float:
    """eq. B17: xi_bar <= (alpha_eps - alpha_eps_f) / (C_E C_f^(N-1))."""
    return (alpha_eps - alpha_eps_f) / (C_E * C_f ** (N - 1))


def implied_cf(xi, alpha_eps, alpha_eps_f, C_E, N) -> float:
    """The C_f for which eq. B17 gives xi: ((alpha_eps - alpha_eps_f) / (C_E xi))^(1/(N-1))."""
    return ((alpha_eps - alpha_eps_f) / (C_E * xi)) ** (1.0 / (N - 1))


def lemma2_margins(C_f, xi_bar, N) -> np.ndarray:
    """eq. B13: |s_{k+j} - s_hat(k+j|k)| <= sum_{i<j} C_f^i xi_bar, for j = 1..N-1 (the tightening
    of the visibility boxes, S_j = S_set shrunk by this margin)."""
    return np.array([xi_bar * sum(C_f**i for i in range(j)) for j in range(1, N)])


def lemma4_CF(n, u_bar, v_bar, q_max) -> float:
    """eq. B15: C_F = 2 (n (u_bar^2 + v_bar^2))^(1/2) sigma_max(Q)."""
    return 2.0 * math.sqrt(n * (u_bar**2 + v_bar**2)) * q_max


def assumption3_CE(eps0, p_max) -> float:
    """Assumption 3: C_E = 2 eps0 sigma_max(P)."""
    return 2.0 * eps0 * p_max


def assumption4_alpha(eps0, p_max) -> float:
    """Assumption 4: alpha_eps = max(p_i) eps0^2."""
    return p_max * eps0**2


def iss_gain(C_F, C_E, C_f, N) -> float:
    """The disturbance gain of the cost decrease in Section III-B: C_F sum_{i<=N-2} C_f^i + C_E C_f^(N-1)."""
    return C_F * sum(C_f**i for i in range(N - 1)) + C_E * C_f ** (N - 1)


# ------------------------------------------------------------------------------------------------
# numerical C_f


def jac_norm(s, V, z, dt, lam):
    """Spectral norm of df/ds for f(s, V) = s + dt L(s, z) V (eq. B6)."""
    J = jax.jacfwd(euler_step, argnums=0)(s, V, z, dt, lam)
    return jnp.sqrt(jnp.linalg.eigvalsh(J.T @ J)[-1])


def _boxes(cfg, case):
    m, lim = cfg.model, cfg.limits
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    s_lo = jnp.asarray(np.tile([lim.u_box[0], lim.v_box[0]], 4), dtype)
    s_hi = jnp.asarray(np.tile([lim.u_box[1], lim.v_box[1]], 4), dtype)
    vmax = jnp.asarray(np.r_[lim.T_max, lim.w_max], dtype)
    if case == "constant":
        z_lo = z_hi = jnp.full((4,), m.z_star, dtype)
    elif case == "known":
        z_lo = jnp.full((4,), m.depth_range[0], dtype)
        z_hi = jnp.full((4,), m.depth_range[1], dtype)
    else:
        raise ValueError(f"case: unknown {case!r}; expected 'constant' or 'known'")
    return dtype, (s_lo, s_hi), (-vmax, vmax), (z_lo, z_hi)


def numerical_cf(cfg, case: str, key=None, samples: int | None = None, starts: int | None = None,
                 ascent_steps: int | None = None) -> dict:
    """Largest |df/ds|_2 over S_set x V_set (x depth box): dense uniform sample, then projected
    gradient ascent (autodiff) from the `starts` best samples.  Returns the estimate, the best
    sample (a lower bound) and the maximiser."""
    b = cfg.bound
    samples = b.cf_samples if samples is None else samples
    starts = b.cf_ascent_starts if starts is None else starts
    ascent_steps = b.cf_ascent_steps if ascent_steps is None else ascent_steps
    key = jax.random.PRNGKey(b.seed) if key is None else key
    dtype, (s_lo, s_hi), (v_lo, v_hi), (z_lo, z_hi) = _boxes(cfg, case)
    dt, lam = cfg.model.dt, cfg.model.lam
    k1, k2, k3 = jax.random.split(key, 3)
    S = jax.random.uniform(k1, (samples, 8), dtype, s_lo, s_hi)
    Vs = jax.random.uniform(k2, (samples, 6), dtype, v_lo, v_hi)
    Z = jax.random.uniform(k3, (samples, 4), dtype, z_lo, z_hi)
    norms = jax.jit(jax.vmap(lambda s, V, z: jac_norm(s, V, z, dt, lam)))(S, Vs, Z)
    order = jnp.argsort(-norms)[:starts]
    lo = jnp.concatenate([s_lo, v_lo, z_lo])
    hi = jnp.concatenate([s_hi, v_hi, z_hi])
    scale = hi - lo

    def obj(x):
        return jac_norm(x[:8], x[8:14], x[14:], dt, lam)

    g = jax.grad(obj)

    def ascend(x0):
        def body(i, x):
            step = 0.05 * scale * jnp.sign(g(x)) * (0.97**i)
            return jnp.clip(x + step, lo, hi)

        x = jax.lax.fori_loop(0, ascent_steps, body, x0)
        return x, obj(x)

    X0 = jnp.concatenate([S[order], Vs[order], Z[order]], axis=1)
    Xs, vals = jax.jit(jax.vmap(ascend))(X0)
    i = int(jnp.argmax(vals))
    best = float(vals[i])
    return {
        "case": case,
        "samples": samples,
        "sample_max": float(norms[order[0]]),
        "ascent_starts": starts,
        "ascent_steps": ascent_steps,
        "cf": max(best, float(norms[order[0]])),
        "argmax": {"s": np.asarray(Xs[i, :8]).tolist(), "V": np.asarray(Xs[i, 8:14]).tolist(),
                   "z": np.asarray(Xs[i, 14:]).tolist()},
    }


def vertex_cf(cfg, case: str, chunk: int = 4096) -> float:
    """max |df/ds|_2 over all vertices of S_set x V_set (x the 1/z box for "known z"): the exact
    maximum, since df/ds is affine in each of s, V and 1/z (see module docstring)."""
    dtype, (s_lo, s_hi), (v_lo, v_hi), (z_lo, z_hi) = _boxes(cfg, case)
    dt, lam = cfg.model.dt, cfg.model.lam
    sv = np.array(list(itertools.product([0, 1], repeat=8)), dtype=np.float64)
    vv = np.array(list(itertools.product([0, 1], repeat=6)), dtype=np.float64)
    nz = 1 if case == "constant" else 4
    zv = np.array(list(itertools.product([0, 1], repeat=nz)), dtype=np.float64)
    S = np.asarray(s_lo) + sv * np.asarray(s_hi - s_lo)
    Vv = np.asarray(v_lo) + vv * np.asarray(v_hi - v_lo)
    if case == "constant":
        Zv = np.asarray(z_lo)[None]
    else:
        Zv = np.asarray(z_lo) + zv * np.asarray(z_hi - z_lo)
    idx = np.array(list(itertools.product(range(len(S)), range(len(Vv)), range(len(Zv)))))
    f = jax.jit(jax.vmap(lambda s, V, z: jac_norm(s, V, z, dt, lam)))
    best = 0.0
    for a in range(0, len(idx), chunk):
        ii = idx[a:a + chunk]
        n = len(ii)
        pad = chunk - n
        ii = np.concatenate([ii, np.repeat(ii[:1], pad, 0)]) if pad else ii
        v = f(jnp.asarray(S[ii[:, 0]], dtype), jnp.asarray(Vv[ii[:, 1]], dtype), jnp.asarray(Zv[ii[:, 2]], dtype))
        best = max(best, float(jnp.max(v)))
    return best


# ------------------------------------------------------------------------------------------------
# the whole report


def bound_report(cfg, numerical: bool = True, vertex: bool = True) -> dict:
    """Every intermediate of the bound for the config: Lemma 1 (both cases), the printed, implied,
    formula and numerical C_f, C_F, C_E, alpha_eps and eq. B17 for each C_f, Lemma 2's margins."""
    m, lim, nm, b = cfg.model, cfg.limits, cfg.nmpc, cfg.bound
    N = nm.horizon
    u_bar = max(abs(x) for x in lim.u_box)
    v_bar = max(abs(x) for x in lim.v_box)
    n = 4
    C_E = assumption3_CE(nm.eps0, nm.p)
    alpha = assumption4_alpha(nm.eps0, nm.p)
    C_F = lemma4_CF(n, u_bar, v_bar, nm.q)
    num = alpha - nm.alpha_eps_f
    cf_implied = implied_cf(b.xi_printed, alpha, nm.alpha_eps_f, C_E, N)
    # the printed xi has 4 significant digits: the C_f interval it pins down
    half = 0.5 * 10 ** (math.floor(math.log10(b.xi_printed)) - 3)
    cf_implied_range = (implied_cf(b.xi_printed + half, alpha, nm.alpha_eps_f, C_E, N),
                        implied_cf(b.xi_printed - half, alpha, nm.alpha_eps_f, C_E, N))
    out = {
        "inputs": {"dt": m.dt, "lambda": m.lam, "z_star": m.z_star, "N": N, "n_features": n,
                   "T_max": list(lim.T_max), "w_max": list(lim.w_max), "u_bar": u_bar, "v_bar": v_bar,
                   "q": nm.q, "r": nm.r, "p": nm.p, "eps0": nm.eps0, "alpha_eps_f": nm.alpha_eps_f},
        "C_E": C_E,
        "alpha_eps": alpha,
        "C_F": C_F,
        "lemma3_min_weight": min(nm.q, nm.r),
        "cf_printed": b.cf_printed,
        "xi_printed": b.xi_printed,
        "cf_implied": cf_implied,
        "cf_implied_range": list(cf_implied_range),
        "cf_implied_closed_form": 0.8 * math.sqrt(2.0),
        "cases": {},
    }
    for case in ("constant", "known"):
        l1 = lemma1_cf(m.dt, m.lam, m.z_star, lim.T_max, lim.w_max, u_bar, v_bar, case)
        entry = {"lemma1": l1}
        cfs = {"printed": b.cf_printed, "implied": cf_implied, "formula": l1["cf"]}
        if numerical:
            nc = numerical_cf(cfg, case)
            entry["numerical"] = nc
            cfs["numerical"] = nc["cf"]
        if vertex:
            entry["vertex_cf"] = vertex_cf(cfg, case)
        entry["xi_bound"] = {k: eq_b17(alpha, nm.alpha_eps_f, C_E, v, N) for k, v in cfs.items()}
        entry["C_f_pow_N_minus_1"] = {k: v ** (N - 1) for k, v in cfs.items()}
        entry["iss_gain"] = {k: iss_gain(C_F, C_E, v, N) for k, v in cfs.items()}
        entry["lemma2_margins"] = {k: lemma2_margins(v, entry["xi_bound"]["implied"], N).tolist()
                                   for k, v in cfs.items()}
        out["cases"][case] = entry
    out["numerator_alpha_eps_minus_alpha_eps_f"] = num
    return out


def format_report(rep: dict) -> str:
    """Plain-text/Markdown rendering of `bound_report` with every intermediate."""
    L = []
    i = rep["inputs"]
    L.append("# Paper B disturbance bound (eq. B17)")
    L.append("")
    L.append(f"inputs: dt={i['dt']} lambda={i['lambda']} z*={i['z_star']} N={i['N']} n={i['n_features']} "
             f"|T|<={i['T_max']} |w|<={i['w_max']} u_bar={i['u_bar']} v_bar={i['v_bar']} "
             f"Q={i['q']} I  R={i['r']} I  P={i['p']} I  eps0={i['eps0']} alpha_eps_f={i['alpha_eps_f']}")
    L.append(f"Assumption 3: C_E = 2 eps0 sigma_max(P) = {rep['C_E']:.8g}")
    L.append(f"Assumption 4: alpha_eps = max(p_i) eps0^2 = {rep['alpha_eps']:.8g}")
    L.append(f"Lemma 4 (eq. B15): C_F = 2 sqrt(n (u^2 + v^2)) sigma_max(Q) = {rep['C_F']:.8g}")
    L.append(f"Lemma 3 (eq. B14): min(q_i, r_i) = {rep['lemma3_min_weight']:.8g}")
    lo, hi = rep["cf_implied_range"]
    L.append(f"paper: C_f printed = {rep['cf_printed']:.8f}, xi printed = {rep['xi_printed']}")
    L.append(f"C_f implied by xi = {rep['xi_printed']} through eq. B17: {rep['cf_implied']:.8f} "
             f"(xi rounding -> [{lo:.6f}, {hi:.6f}]; 0.8 sqrt(2) = {rep['cf_implied_closed_form']:.8f})")
    for case, e in rep["cases"].items():
        L.append("")
        L.append(f"## {case} z")
        l1 = e["lemma1"]
        L.append("Lemma 1 terms: " + ", ".join(f"{k}={v:.6g}" for k, v in l1["terms"].items()))
        L.append(f"Lemma 1 as printed: C_f = 5 sqrt(2) * {l1['max']:.6g} = {l1['cf']:.8f}")
        if "numerical" in e:
            nc = e["numerical"]
            L.append(f"numerical C_f (max |df/ds|_2, {nc['samples']} samples + ascent from {nc['ascent_starts']}): "
                     f"{nc['cf']:.8f} (best sample {nc['sample_max']:.8f})")
        if "vertex_cf" in e:
            L.append(f"vertex enumeration (exact max): {e['vertex_cf']:.8f}")
        L.append("")
        L.append("| C_f source | C_f | C_f^(N-1) | eq. B17 xi_bar | ISS gain C_F sum C_f^i + C_E C_f^(N-1) |")
        L.append("|---|---|---|---|---|")
        for k in e["xi_bound"]:
            cf = {"printed": rep["cf_printed"], "implied": rep["cf_implied"], "formula": l1["cf"],
                  "numerical": e.get("numerical", {}).get("cf")}[k]
            L.append(f"| {k} | {cf:.8f} | {e['C_f_pow_N_minus_1'][k]:.6g} | {e['xi_bound'][k]:.6g} | "
                     f"{e['iss_gain'][k]:.6g} |")
        L.append("")
        L.append("Lemma 2 margins (eq. B13) for xi_bar = eq. B17 (implied C_f), j = 1..N-1:")
        for k, v in e["lemma2_margins"].items():
            L.append(f"  {k}: " + " ".join(f"{x:.4f}" for x in v))
    return "\n".join(L)
