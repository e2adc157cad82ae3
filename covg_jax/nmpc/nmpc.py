"""Paper B's NMPC (eq. B12a-d) solved by sequential convex programming over `covg_jax.qp.solve`.

    min_V  sum_{j<N} e_j' Q e_j + V_j' R V_j + e_N' P e_N          (eq. B12a, e_j = s_hat(k+j|k) - s*)
    s.t.   s_hat(k+j|k) in S_j,        j = 1..N-1                  (eq. B12b; S_j = image box shrunk
                                                                     by Lemma 2's margin, eq. B13)
           |V_j| <= V_max,             j = 0..N-1                  (eq. B12c, eq. B9)
           s_hat(k+N|k) in E_f                                     (eq. B12d)

with s_hat from the Euler model (eq. B6) at depths z (z* or the measured depths, held over the
horizon).  E_f = {e : e' P e <= alpha_eps_f} is inner-approximated by the box
|e_N,i| <= sqrt(alpha_eps_f / (2n p_max)) (the point e_N = 0 for the paper's alpha_eps_f = 0).

Each SCP iteration linearises the predicted trajectory around the current guess V_bar
(s_j ~ s_bar_j + G_j (V - V_bar), G from `jax.jacfwd` of the rollout), keeps the quadratic cost
exact in the linearised states (Gauss-Newton Hessian), intersects the input box with a trust region
|V - V_bar| <= Delta, and solves the QP.  The state rows (visibility and terminal) are softened with
slacks: one per predicted step for the visibility rows and one per terminal coordinate, with an
L1 + small quadratic penalty, so the QP is always feasible; the slacks and the nonlinear rollout's
constraint violations are reported for every solve.  Everything is jnp: jit once, vmap over runs.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from covg_jax.solvers import qp

from covg_jax.nmpc.model import rollout

Array = jax.Array


@struct.dataclass
class NMPCParams:
    """Weights, bounds and margins (arrays) and the static sizes/settings of the NMPC."""

    s_star: Array  # (8,)
    q: Array  # (8,) diag Q
    r: Array  # (6,) diag R
    p: Array  # (8,) diag P
    v_max: Array  # (6,)
    img_lo: Array  # (8,)
    img_hi: Array  # (8,)
    margins: Array  # (N-1,) Lemma 2 tightening of S_j, j = 1..N-1
    r_f: Array  # terminal box half-width
    dt: Array
    lam: Array
    slack_weight: Array
    slack_quad: Array
    trust_region: Array
    horizon: int = struct.field(pytree_node=False, default=10)
    scp_iters: int = struct.field(pytree_node=False, default=2)
    qp_settings: qp.QPSettings = struct.field(pytree_node=False, default=qp.QPSettings())


@struct.dataclass
class NMPCInfo:
    """Per-solve health: QP status/iterations of the last SCP iteration (worst status over the
    iterations too), the largest slacks, and the violations of the nonlinear prediction."""

    status: Array  # int32, last SCP iteration
    worst_status: Array  # int32, max over SCP iterations
    qp_iterations: Array  # int32, summed over SCP iterations
    vis_slack: Array  # max visibility slack of the QP
    term_slack: Array  # max terminal slack of the QP
    vis_violation: Array  # max violation of S_j (j=1..N-1) by the nonlinear Euler rollout
    term_violation: Array  # max |e_N| beyond r_f of the nonlinear rollout
    input_violation: Array  # max |V| beyond V_max (should be 0 up to round-off)
    cost: Array  # eq. B12a cost of the returned sequence (nonlinear rollout)


def make_params(cfg, margins=None, dtype=jnp.float64) -> NMPCParams:
    """NMPCParams from a PaperBConfig; `margins` (N-1,) defaults to Lemma 2's (eq. B13) with the
    configured tightening C_f and design disturbance bound."""
    from covg_jax.nmpc import iss

    m, lim, nm = cfg.model, cfg.limits, cfg.nmpc
    N = nm.horizon
    if margins is None:
        margins = tightening_margins(cfg)
    margins = np.asarray(margins, dtype=np.float64)
    if margins.shape != (N - 1,):
        raise ValueError(f"margins: expected shape ({N - 1},), got {margins.shape}")
    a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    r_f = np.sqrt(nm.alpha_eps_f / (8 * nm.p))
    del iss
    return NMPCParams(
        s_star=a(m.s_star),
        q=a(np.full(8, nm.q)),
        r=a(np.full(6, nm.r)),
        p=a(np.full(8, nm.p)),
        v_max=a(np.r_[lim.T_max, lim.w_max]),
        img_lo=a(np.tile([lim.u_box[0], lim.v_box[0]], 4)),
        img_hi=a(np.tile([lim.u_box[1], lim.v_box[1]], 4)),
        margins=a(margins),
        r_f=a(r_f),
        dt=a(m.dt),
        lam=a(m.lam),
        slack_weight=a(nm.slack_weight),
        slack_quad=a(nm.slack_quad),
        trust_region=a(nm.trust_region),
        horizon=N,
        scp_iters=nm.scp_iters,
        qp_settings=qp.QPSettings(backend="ipm", max_iter=nm.qp_max_iter, polish=nm.qp_polish,
                                  tol=1e-9, dual_tol=1e-8, violation_tol=1e-6),
    )


def tightening_margins(cfg, case: str | None = None) -> np.ndarray:
    """Lemma 2 margins (eq. B13) with the C_f selected by ``nmpc.tightening_cf`` and the design
    bound ``nmpc.tightening_xi``; "numerical" uses the exact vertex maximum of |df/ds| for the case
    (default: the Monte-Carlo z model)."""
    from covg_jax.nmpc import iss

    nm = cfg.nmpc
    N = nm.horizon
    case = case or cfg.experiment.mc_z_model
    kind = nm.tightening_cf
    if kind == "none":
        return np.zeros(N - 1)
    if kind == "numerical":
        cf = iss.vertex_cf(cfg, case)
    elif kind == "printed":
        cf = cfg.bound.cf_printed
    elif kind == "implied":
        cf = iss.implied_cf(cfg.bound.xi_printed, iss.assumption4_alpha(nm.eps0, nm.p), nm.alpha_eps_f,
                            iss.assumption3_CE(nm.eps0, nm.p), N)
    else:  # formula
        lim, m = cfg.limits, cfg.model
        cf = iss.lemma1_cf(m.dt, m.lam, m.z_star, lim.T_max, lim.w_max, max(map(abs, lim.u_box)),
                           max(map(abs, lim.v_box)), case)["cf"]
    return iss.lemma2_margins(cf, nm.tightening_xi, N)


def _n_slack(N):
    return (N - 1) + 8


def build_qp(p: NMPCParams, s0: Array, z: Array, Vbar: Array):
    """The convexified subproblem of eq. B12 around Vbar (N, 6): returns (H, f, C, d) for
    x = [vec V (6N), visibility slacks (N-1), terminal slacks (8)], the rollout s_bar (N, 8) and G."""
    N = p.horizon
    dtype = s0.dtype
    nv = 6 * N
    ns = _n_slack(N)
    vb = Vbar.reshape(-1)
    F = lambda v: rollout(s0, v.reshape(N, 6), z, p.dt, p.lam)  # noqa: E731
    S = F(vb)  # (N, 8): s_hat(k+j|k), j = 1..N
    G = jax.jacfwd(F)(vb)  # (N, 8, 6N)
    c = S - G @ vb  # s_j ~ c_j + G_j V
    W = jnp.concatenate([jnp.tile(p.q, (N - 1, 1)), p.p[None]], 0)  # (N, 8)
    HV = 2.0 * jnp.einsum("jai,ja,jak->ik", G, W, G) + 2.0 * jnp.diag(jnp.tile(p.r, N))
    fV = 2.0 * jnp.einsum("jai,ja,ja->i", G, W, c - p.s_star)
    H = jnp.zeros((nv + ns, nv + ns), dtype)
    H = H.at[:nv, :nv].set(HV).at[nv:, nv:].set(p.slack_quad * jnp.eye(ns, dtype=dtype))
    f = jnp.concatenate([fV, jnp.full((ns,), p.slack_weight, dtype)])
    vmax = jnp.tile(p.v_max, N)
    hi = jnp.minimum(vmax, vb + p.trust_region)
    lo = jnp.maximum(-vmax, vb - p.trust_region)
    eye_v = jnp.eye(nv, dtype=dtype)
    zv = jnp.zeros((nv, ns), dtype)
    rows = [jnp.concatenate([eye_v, zv], 1), jnp.concatenate([-eye_v, zv], 1)]
    rhs = [hi, -lo]
    # visibility, j = 1..N-1 (eq. B12b with S_j): each step's 16 rows share slack (N-1 of them)
    Gv = G[: N - 1].reshape((N - 1) * 8, nv)
    cv = c[: N - 1].reshape(-1)
    mar = jnp.repeat(p.margins, 8)
    up = jnp.tile(p.img_hi, N - 1) - mar
    dn = jnp.tile(p.img_lo, N - 1) + mar
    Sv = jnp.zeros(((N - 1) * 8, ns), dtype).at[jnp.arange((N - 1) * 8), jnp.arange((N - 1) * 8) // 8].set(1.0)
    rows += [jnp.concatenate([Gv, -Sv], 1), jnp.concatenate([-Gv, -Sv], 1)]
    rhs += [up - cv, cv - dn]
    # terminal, eq. B12d: |s_N - s*| <= r_f + sigma_T,i
    St = jnp.zeros((8, ns), dtype).at[jnp.arange(8), (N - 1) + jnp.arange(8)].set(1.0)
    rows += [jnp.concatenate([G[N - 1], -St], 1), jnp.concatenate([-G[N - 1], -St], 1)]
    rhs += [p.r_f + p.s_star - c[N - 1], p.r_f - p.s_star + c[N - 1]]
    # slacks >= 0
    rows.append(jnp.concatenate([jnp.zeros((ns, nv), dtype), -jnp.eye(ns, dtype=dtype)], 1))
    rhs.append(jnp.zeros((ns,), dtype))
    return H, f, jnp.concatenate(rows, 0), jnp.concatenate(rhs, 0), S, G


def nonlinear_check(p: NMPCParams, s0, z, V):
    """Violations of eq. B12b-d by the nonlinear Euler rollout of V, and its eq. B12a cost."""
    N = p.horizon
    S = rollout(s0, V, z, p.dt, p.lam)
    mar = p.margins[:, None]
    vis = jnp.max(jnp.maximum(S[: N - 1] - (p.img_hi - mar), (p.img_lo + mar) - S[: N - 1]))
    eN = S[N - 1] - p.s_star
    term = jnp.max(jnp.abs(eN)) - p.r_f
    inp = jnp.max(jnp.abs(V) - p.v_max)
    E = jnp.concatenate([(s0 - p.s_star)[None], S[: N - 1] - p.s_star], 0)
    cost = jnp.sum(E * E * p.q) + jnp.sum(V * V * p.r) + jnp.sum(eN * eN * p.p)
    return jnp.maximum(vis, 0.0), jnp.maximum(term, 0.0), jnp.maximum(inp, 0.0), cost


def solve(p: NMPCParams, s0: Array, z: Array, V_guess: Array) -> tuple[Array, NMPCInfo]:
    """Solve eq. B12 from the measured features s0 (8,) with model depths z (4,): `scp_iters`
    convexify-and-solve iterations from V_guess (N, 6).  Returns (V* (N, 6), NMPCInfo)."""
    N = p.horizon
    nv = 6 * N
    vmax = p.v_max
    V0 = jnp.clip(V_guess, -vmax, vmax)

    def it(carry, _):
        V, xw = carry
        H, f, C, d, _, _ = build_qp(p, s0, z, V)
        sol = qp.solve(H, f, C, d, p.qp_settings, warm_x=xw)
        x = sol.x
        ok = jnp.all(jnp.isfinite(x)) & (sol.status != qp.NONFINITE)
        Vn = jnp.where(ok, jnp.clip(x[:nv].reshape(N, 6), -vmax, vmax), V)
        xn = jnp.where(ok, x, xw)
        return (Vn, xn), (sol.status, sol.iterations, jnp.max(x[nv:nv + N - 1]), jnp.max(x[nv + N - 1:]))

    xw0 = jnp.concatenate([V0.reshape(-1), jnp.zeros((_n_slack(N),), s0.dtype)])
    (V, x), (st, its, vs, ts) = jax.lax.scan(it, (V0, xw0), None, length=p.scp_iters)
    vis, term, inp, cost = nonlinear_check(p, s0, z, V)
    info = NMPCInfo(
        status=st[-1], worst_status=jnp.max(st), qp_iterations=jnp.sum(its),
        vis_slack=jnp.maximum(vs[-1], 0.0), term_slack=jnp.maximum(ts[-1], 0.0),
        vis_violation=vis, term_violation=term, input_violation=inp, cost=cost,
    )
    return V, info


def shift(V: Array) -> Array:
    """Warm start for the next sample (eq. B16): drop the applied input, repeat the last one."""
    return jnp.concatenate([V[1:], V[-1:]], 0)
