"""Dual active-set QP solver (Goldfarb-Idnani) for the small dense QPs of the MPC, in plain jnp.

    minimize 1/2 x^T H x + f^T x   subject to   C x <= d          (H symmetric positive definite)

The backend ``"active_set"`` of `covg_jax.qp` (``qp.solve(..., QPSettings(backend="active_set"))``);
`forward` returns ``(x, s, z, iterations)`` and `covg_jax.qp` adds the status (`qp._assess`) and
the implicit-KKT gradient (`qp._kkt_vjp`), exactly as for the other backends.

Method (Goldfarb & Idnani, "A numerically stable dual method for solving strictly convex quadratic
programs", Math. Programming 27, 1983; the dual active-set family of daqp and quadprog):

* start at the unconstrained minimiser x0 = -H^{-1} f, which is dual feasible (no multipliers);
* repeat: pick the most violated row j (slack normalised by its H^{-1}-norm sqrt(C_j H^{-1} C_j^T));
  raise its multiplier from 0 along the dual step that keeps the working set W active: the primal
  moves along -z, z = Zc C_j^T, the multipliers of W along -r, r = Pt C_j^T; take the largest
  step t = min(t1, t2) that keeps every multiplier >= 0 (t1, dropping the blocking row from W) or
  makes row j active (t2, adding j to W); stop when no row is violated (optimal: the iterate is
  primal and dual feasible and complementary), or when a violated row admits no step (t = inf:
  the QP is infeasible).
* the working set is kept in a product form that needs no factorisation inside the loop:
  ``Zc = H^{-1} - H^{-1} N A^{-1} N^T H^{-1}`` (the reduced inverse Hessian, n x n) and
  ``Pt = A^{-1} N^T H^{-1}`` (k x n, one row per working-set slot), with N = C_W^T and
  A = N^T H^{-1} N. Adding a row is a rank-1 update of the stacked S = [Zc; Pt] with the right
  vector z; dropping slot q one with the right vector p = Pt[q] (and a product with H). Both are
  one outer product per iteration, so the loop body is a handful of matrix-vector products and
  elementwise updates (no LAPACK call, no Cholesky inside the loop: DESIGN.md found LAPACK calls in
  loops under vmap/sharding to hang). The working set has n slots (at most n independent rows).
* structure: rows that are simple bounds on a variable that H does not couple to any other
  (``H[k, l] = 0`` for l != k: the FOV/angle/corridor slacks sigma of the MPC, whose rows
  ``sigma_i >= 0`` are active in most solves) and that x0 violates are put in the working set in
  bulk before the loop (they are H^{-1}-orthogonal to each other, so the equality-constrained
  minimiser, its multipliers and the product form are closed-form), which saves one iteration each.
* the loop is a ``lax.while_loop`` bounded by `max_iterations` (under vmap it runs until the last
  problem of the batch is done; measured median 26 and max 77 iterations on the assembled MPC QPs
  without the bulk start, as daqp's counts on the same problems).
* finish: the equality-constrained QP on the final working set is solved again in x-space with
  two steps of iterative refinement (residuals of H x + f + C_W^T z_W = 0 and C_W x = d_W, the
  correction through Zc and Pt), which removes the round-off the product form accumulated
  (float32: 1e-3 -> 1e-5 relative error in x on the MPC QPs). Rows in W get slack exactly 0, so
  the KKT VJP sees them as active (weight z/s = inf), the others have z = 0.

The inverse H^{-1} (once per solve) is a Gauss-Jordan sweep in a ``fori_loop`` of n steps (SPD,
no pivoting), or LAPACK (``linear_solver="chol_lapack"``) or ``jnp.linalg.inv`` (``"lu"``).

Tolerances (internal, by dtype, in units of the H^{-1}-normalised slack): a row counts as violated
below ``-ptol * max(1, |d_i|, sum_k |C_ik| max|x|) / |C_i|_{H^-1}`` with ptol = 1e-12 (float64) or
1e-6 (float32); a row is linearly dependent on W when |Zc C_j| <= sing * |C_j|_{H^-1}^2, sing =
1e-11 (float64) / 1e-6 (float32).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array


def _is_f32(dtype) -> bool:
    return jnp.finfo(dtype).bits <= 32


def _tols(dtype):
    """(ptol, sing) by dtype, see the module docstring."""
    return (1e-6, 1e-6) if _is_f32(dtype) else (1e-12, 1e-11)


def max_iterations(n: int, m: int, setting: int = 0) -> int:
    """Cap on the working-set changes: ``setting`` if > 0, else 4 n + 20 (the optimal working set
    has at most n rows; measured <= 77 changes on the MPC QPs, n = 50)."""
    return int(setting) if setting > 0 else 4 * n + 20


# ----------------------------------------------------------------------------------------------
# H^{-1}


def inv_gauss_jordan(H: Array) -> Array:
    """Inverse of SPD H by an in-place Gauss-Jordan sweep with 2 x 2 pivot blocks: n/2 steps of a
    scan, each one fused update of H plus the 2 x 2 pivot inverse (no pivoting: the pivot blocks of
    an SPD matrix are Schur complements, SPD; a singular or indefinite H gives inf/NaN, which the
    solver reports as non-finite), plain jnp ops. The result is symmetric up to round-off."""
    n = H.shape[0]
    dtype = H.dtype
    idx = jnp.arange(n)

    def step1(M, j):
        # one pivot j: rows <- M - (M[:, j] - e_j) M[j] / p; column j <- the inverse's column
        e = (idx == j).astype(dtype)
        c = M[:, j]
        p = c[j]
        Mn = M - jnp.outer(c - e, M[j] / p)
        return jnp.where((idx == j)[None, :], ((e - c) / p + e)[:, None], Mn)

    def step2(M, j):
        # pivot block J = (j, j + 1): M <- M - (M[:, J] - E) P^-1 M[J, :], columns J <- (E - M[:, J]) P^-1 + E
        j1 = j + 1
        c0, c1 = M[:, j], M[:, j1]
        r0, r1 = M[j], M[j1]
        a, b, c, dd = c0[j], c1[j], c0[j1], c1[j1]  # P = [[a, b], [c, dd]]
        i00, i01, i10, i11 = jnp.stack([dd, -b, -c, a]) / (a * dd - b * c)  # P^-1, one small fusion
        e0 = (idx == j).astype(dtype)
        e1 = (idx == j1).astype(dtype)
        w0 = i00 * r0 + i01 * r1  # rows of P^-1 M[J, :]
        w1 = i10 * r0 + i11 * r1
        Mn = M - jnp.outer(c0 - e0, w0) - jnp.outer(c1 - e1, w1)
        g0 = e0 - c0
        g1 = e1 - c1
        Mn = jnp.where((idx == j)[None, :], (g0 * i00 + g1 * i10 + e0)[:, None], Mn)
        return jnp.where((idx == j1)[None, :], (g0 * i01 + g1 * i11 + e1)[:, None], Mn), None

    M, _ = jax.lax.scan(step2, H, jnp.arange(0, n - 1, 2))
    if n % 2:
        M = step1(M, n - 1)
    return M


def inverse(H: Array, linear_solver: str) -> Array:
    if linear_solver in ("chol_jnp", "chol_loop"):
        return inv_gauss_jordan(H)
    if linear_solver == "chol_lapack":
        F = jax.scipy.linalg.cho_factor(H, lower=True)
        return jax.scipy.linalg.cho_solve(F, jnp.eye(H.shape[0], dtype=H.dtype))
    if linear_solver == "lu":
        return jnp.linalg.inv(H)
    raise ValueError(f"unknown linear_solver {linear_solver!r}")


def inverse_with_diagonal_tail(H: Array, linear_solver: str, tail: int) -> Array:
    """H^{-1} for H = blockdiag(H_lead, diag(h_tail)) (the last ``tail`` variables uncoupled): the
    leading block's inverse (a 40 x 40 sweep instead of 50 x 50 for the MPC at H = 10) and the
    tail's reciprocals. If H is not of that form (a nonzero off-diagonal entry in a tail column; H
    is symmetric) the result is NaN, which the solver reports as non-finite: the structure is a promise of the
    caller (``QPSettings.diagonal_tail``), checked, never assumed silently."""
    n = H.shape[0]
    if tail <= 0:
        return inverse(H, linear_solver)
    if tail > n:
        raise ValueError(f"diagonal_tail {tail} exceeds the number of variables {n}")
    k = n - tail
    # the promise, checked on the tail columns (H is symmetric, as the solver assumes throughout):
    # nothing off the diagonal
    off = jnp.sum(jnp.abs(H[:, k:]), axis=0) - jnp.abs(jnp.diag(H)[k:])
    coupled = jnp.max(off) > 0
    lead = inverse(H[:k, :k], linear_solver) if k else jnp.zeros((0, 0), H.dtype)
    tail_inv = jnp.concatenate([jnp.zeros(k, H.dtype), 1.0 / jnp.diag(H)[k:]])
    Hi = jnp.pad(lead, ((0, tail), (0, tail))) + jnp.diag(tail_inv)
    return jnp.where(coupled, jnp.nan, Hi)


# ----------------------------------------------------------------------------------------------
# the solver


def _bulk_bounds(H, Hi, C, d, x0, sl0, bound, var, dec):
    """Working set of the violated bounds on variables that H does not couple (see module doc).

    ``bound``: rows that are bounds on an uncoupled variable, ``var``: that variable, ``dec``:
    the uncoupled variables. Returns (x, lam, idx, S) of the equality-constrained minimiser on that
    set; slot k holds a bound on variable k (the violated bound row of largest index when there are
    several)."""
    n = H.shape[0]
    m = C.shape[0]
    dtype = H.dtype
    var = jnp.clip(var, 0, n - 1)
    cand = bound & (dec[var] > 0) & (sl0 < 0)
    rows = jnp.arange(m, dtype=jnp.int32)
    best = jnp.full(n + 1, -1, jnp.int32).at[jnp.where(cand, var, n)].max(rows)[:n]
    bi = jnp.maximum(best, 0)
    # the nomination above is a floating-point test: verify exactly that the chosen rows have a
    # single nonzero, on variable k (n gathered rows)
    Cb = C[bi]
    ar = jnp.arange(n)
    chosen = (best >= 0) & (jnp.sum(Cb != 0, axis=1) == 1) & (Cb[ar, ar] != 0)
    cb = jnp.where(chosen, Cb[ar, ar], 1.0)
    xb = jnp.where(chosen, d[bi] / cb, x0)
    # multiplier of the bound c x_k <= d: H_kk x_k + f_k + c lam = 0 with f_k = -H_kk x0_k
    lam = jnp.where(chosen, jnp.diag(H) * (x0 - xb) / cb, 0.0)
    keep = (~chosen).astype(dtype)
    Zc = Hi * keep[:, None] * keep[None, :]
    Pt = jnp.diag(jnp.where(chosen, 1.0 / cb, 0.0))
    idx = jnp.where(chosen, best, m).astype(jnp.int32)
    return xb, jnp.maximum(lam, 0.0), idx, jnp.concatenate([Zc, Pt], axis=0)


def _refine(H, f, C, d, S, x, lam, idx, steps: int):
    """Iterative refinement of the equality-constrained QP on the working set, in x-space:
    [H N; N^T 0]^{-1} = [[Zc, Pt^T], [Pt, -A^{-1}]] with A^{-1} = Pt H Pt^T (N = C_W^T)."""
    n, m = H.shape[0], C.shape[0]
    Zc, Pt = S[:n], S[n:]
    occ = idx < m
    idc = jnp.minimum(idx, m - 1)
    Cs = jnp.where(occ[:, None], C[idc], 0.0)
    ds = jnp.where(occ, d[idc], 0.0)
    zs = jnp.where(occ, lam, 0.0)
    for _ in range(steps):
        r1 = H @ x + f + Cs.T @ zs
        r2 = jnp.where(occ, Cs @ x - ds, 0.0)
        u = Pt.T @ r2
        x = x - (Zc @ r1 + u)
        zs = zs - Pt @ r1 + Pt @ (H @ u)
    return x, jnp.where(occ, jnp.maximum(zs, 0.0), 0.0)


def forward(H, f, C, d, warm_x=None, linear_solver: str = "chol_jnp", max_iter: int = 0, bulk: bool = True,
            refine: int = 2, rounds: int = 3, norm: str = "jacobi", diagonal_tail: int = 0):
    """Solve the QP; returns (x, s, z, iterations). ``warm_x`` is not used (see `covg_jax.qp`).
    ``diagonal_tail``: the last variables that H does not couple (:func:`inverse_with_diagonal_tail`).

    ``rounds``: the dual loop runs until it finds no violated row, then x and the multipliers are
    refined on the working set (``refine`` steps) and the rows checked again; a row that the
    refinement leaves violated (the product form drifted, float32) restarts the loop from the
    refined point, at most ``rounds`` times."""
    del warm_x
    dtype = H.dtype
    n = H.shape[0]
    m = C.shape[0]
    cap = max_iterations(n, m, max_iter)
    ptol, sing = _tols(dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    slots = jnp.arange(n)
    rows = jnp.arange(m)

    Hi = inverse_with_diagonal_tail(H, linear_solver, diagonal_tail)
    x0 = -(Hi @ f)
    # row statistics of C from one elementwise pass and one product (separate reductions over the
    # 390 x 50 C cost more on XLA:CPU, which splits them over threads): |C_i|^2 in the metric
    # diag(H^{-1}) (Jacobi scaling, exact for bounds: the normalisation of the slacks and the scale
    # of the dependence test), |C_i|^2, and which rows are bounds on an uncoupled variable k
    # (C_i = c e_k: no weight off the uncoupled variables, and equality in Cauchy-Schwarz for the
    # weights 1, k, k^2 over them)
    offd = jnp.sum(jnp.abs(H), axis=1) - jnp.abs(jnp.diag(H))
    dec = (offd == 0).astype(dtype)  # variables that H does not couple to any other
    kk = jnp.arange(n, dtype=dtype)
    C2 = C * C
    W = jnp.stack([jnp.diag(Hi), jnp.ones(n, dtype), 1.0 - dec, dec, dec * kk, dec * kk * kk], axis=1)
    if norm != "jacobi":
        W = W.at[:, 0].set(0.0)
    st = C2 @ W
    rnH2 = st[:, 0] if norm == "jacobi" else jnp.sum((C @ Hi) * C, axis=1)
    rn2, off, s0, s1, s2 = st[:, 1], st[:, 2], st[:, 3], st[:, 4], st[:, 5]
    rabs = jnp.sqrt(n * rn2)  # >= sum_k |C_ik|: scale of the round-off of C_i x
    bnd = (off == 0) & (s0 > 0) & (jnp.abs(s1 * s1 - s0 * s2) <= 1e-3 * s0 * s2 + jnp.finfo(dtype).tiny)
    var = jnp.where(bnd, jnp.round(s1 / jnp.where(s0 > 0, s0, 1.0)), 0.0).astype(jnp.int32)
    scale2 = jnp.max(rnH2, initial=0.0)
    usable = rnH2 > jnp.finfo(dtype).eps * (1.0 + scale2)  # zero rows (0 x <= d) are never selected
    rnH = jnp.where(usable, jnp.sqrt(jnp.maximum(rnH2, 0.0)), 1.0)
    sl0 = d - C @ x0
    # non-finite data: NaN/inf propagate into x0 (H, f) or the slacks (C, d); skip the loop
    finite = jnp.isfinite(jnp.max(jnp.abs(x0)) + jnp.max(jnp.abs(sl0)) + scale2)
    if bulk:
        x_init, lam0, idx0, S0 = _bulk_bounds(H, Hi, C, d, x0, sl0, usable & bnd, var, dec)
    else:
        x_init, lam0 = x0, jnp.zeros(n, dtype)
        idx0 = jnp.full(n, m, jnp.int32)
        S0 = jnp.concatenate([Hi, jnp.zeros((n, n), dtype)], axis=0)
    xscale = jnp.maximum(1.0, jnp.max(jnp.abs(x_init)))
    tolr = ptol * jnp.maximum(jnp.maximum(1.0, jnp.abs(d)), rabs * xscale) / rnH

    def violation(x, inW):
        """Slacks, and normalised slacks (+ tolerance) of the rows outside W (inf for W, zero rows)."""
        sl = d - C @ x
        return sl, jnp.where(inW | ~usable, inf, sl / rnH + tolr)

    def body(c):
        S, x, lam, idx, inW, pend, lam_pend, it, done, flag = c
        sl, sn = violation(x, inW[:m])
        jb = jnp.argmin(sn).astype(jnp.int32)
        optimal = (pend < 0) & (sn[jb] >= 0)
        j = jnp.where(pend >= 0, pend, jb)
        sj = sl[j]
        nj = C[j]
        zr = S @ nj
        z, r = zr[:n], zr[n:]
        nz = nj @ z
        indep = nz > sing * rnH2[j]
        t2 = jnp.where(indep, -sj / jnp.where(indep, nz, 1.0), inf)
        occ = idx < m
        # r_i = d lam_i / d lam_j: compare in normalised units (|C_i|_{H^-1} r_i / |C_j|_{H^-1})
        posr = occ & (r * rnH[jnp.minimum(idx, m - 1)] > sing * rnH[j])
        ratio = jnp.where(posr, lam / jnp.where(posr, r, 1.0), inf)
        q1 = jnp.argmin(ratio).astype(jnp.int32)
        t1 = ratio[q1]
        t = jnp.minimum(t1, t2)
        infeas = ~optimal & ~(t < inf)
        go = ~optimal & ~infeas
        add = go & (t2 <= t1)
        drop = go & ~add
        t = jnp.where(go, t, 0.0)
        # add j to a free slot q: S -= [z; r - e_q] z^T / (n_j^T z)
        q = jnp.argmin(occ).astype(jnp.int32)  # a free slot (one exists when j is independent of W)
        e_q = (slots == q).astype(dtype)
        # drop slot q1: S += [p; -Pt H p] p^T / (p^T H p), p = Pt[q1]; its two products only on a
        # drop (a conditional: most changes are adds, and unbatched on CPU only one branch runs)
        def drop_vectors():
            p = S[n + q1]
            hp = H @ p
            php = p @ hp
            return -jnp.concatenate([p, -(S[n:] @ hp)]) / jnp.where(php > 0, php, 1.0), p

        def add_vectors():
            return jnp.concatenate([z, r - e_q]) / jnp.where(indep, nz, 1.0), z

        left, right = jax.lax.cond(add, add_vectors, drop_vectors)
        S_n = S - jnp.where(go, 1.0, 0.0) * jnp.outer(left, right)
        kill = drop & (slots == q1)
        S_n = jnp.where(jnp.concatenate([jnp.zeros(n, bool), kill])[:, None], 0.0, S_n)
        put = add & (slots == q)
        lam_n = jnp.where(put, lam_pend + t, jnp.where(kill, 0.0, jnp.maximum(lam - t * r, 0.0)))
        idx_n = jnp.where(put, j, jnp.where(kill, m, idx)).astype(jnp.int32)
        inW_n = inW.at[jnp.where(drop, idx[q1], m)].set(False).at[jnp.where(add, j, m)].set(True)
        pend_n = jnp.where(drop, j, jnp.where(add, -1, pend)).astype(jnp.int32)
        lam_pend_n = jnp.where(drop, lam_pend + t, jnp.where(add, 0.0, lam_pend))
        x_n = x - jnp.where(go & indep, t, 0.0) * z
        it_n = it + go.astype(jnp.int32)
        done_n = optimal | infeas | (it_n >= cap)
        flag_n = jnp.where(infeas, 2, jnp.where(optimal, 0, 1)).astype(jnp.int32)
        return S_n, x_n, lam_n, idx_n, inW_n, pend_n, lam_pend_n, it_n, done_n, flag_n

    def round_(c):
        k, (S, x, lam, idx, inW, pend, lam_pend, it, done, flag), _ = c
        S, x, lam, idx, inW, pend, lam_pend, it, done, flag = jax.lax.while_loop(
            lambda c: ~c[8], body, (S, x, lam, idx, inW, pend, lam_pend, it, jnp.bool_(False), flag))
        x, lam = _refine(H, f, C, d, S, x, lam, idx, refine)
        sl, sn = violation(x, inW[:m])
        again = (flag == 0) & (jnp.min(sn) < 0) & (it < cap)
        return k + 1, (S, x, lam, idx, inW, pend, lam_pend, it, ~again, flag), sl

    inW0 = jnp.zeros(m + 1, bool).at[idx0].set(True).at[m].set(False)  # slot m: "no row"
    c0 = (S0, x_init, lam0, idx0, inW0, jnp.int32(-1), jnp.zeros((), dtype), jnp.int32(0), ~finite, jnp.int32(1))
    _, (S, x, lam, idx, inW, pend, lam_pend, it, done, flag), sl = jax.lax.while_loop(
        lambda c: (c[0] < rounds) & ~c[1][8], round_, (jnp.int32(0), c0, sl0))
    z = jnp.zeros(m + 1, dtype).at[idx].add(jnp.where(idx < m, lam, 0.0))[:m]
    s = jnp.where(inW[:m], 0.0, jnp.maximum(sl, 0.0))  # sl: the slacks d - C x of the final x
    return x, s, z, it
