"""One thin wrapper over a differentiable, vmappable dense convex QP solver.

    minimize   1/2 x^T H x + f^T x
    subject to C x <= d                      (H symmetric positive definite)

`solve(H, f, C, d, settings, warm_x)` returns a `QPSolution` pytree (primal x, duals z >= 0, slacks
s >= 0, a status code, the iteration count and residuals).  Everything is pure jnp: it jits once per
shape, vmaps, and never branches in Python on array values.

Backends (``QPSettings.backend``, static; the controller takes it from ``controller.qp.backend``,
whose default is ``"active_set"``, docs/qp_solvers.md; a bare ``QPSettings()`` keeps ``"ipm"``):

* ``"ipm"`` (the ``QPSettings`` default): our own dense Mehrotra predictor-corrector primal-dual interior point with a
  *fixed* number of iterations (``lax.fori_loop``), so that ``vmap`` pays no while-loop divergence.
  Iterates freeze once the problem is solved to ``tol``; ``iterations`` reports when that happened.
  The stopping test uses the largest complementarity product ``max(s * z)``, not the mean.
  Rows of C are equilibrated to unit norm internally.  The normal-equation matrix
  ``H + C^T diag(z/s) C`` is factorised by ``linear_solver``: ``"chol_jnp"`` (default: a blocked,
  recursive Cholesky with triangular inverse in plain jnp ops -- no LAPACK custom call, which
  DESIGN.md found to hang inside sharded loops), ``"chol_loop"`` (column fori loop),
  ``"chol_lapack"`` (``cho_factor`` + ``cho_solve``) or ``"lu"`` (``jnp.linalg.solve``).
  In float64 it ends with an active-set polish (`_polish`), kept only if it passes the KKT test.
* ``"qpax"``: ``qpax.solve_qp`` (interior point, while loop).
* ``"jaxopt_osqp"``: ``jaxopt.OSQP`` (ADMM, while loop); imported lazily, its deprecation warning
  silenced on that import only.
* ``"active_set"``: our dual active-set (Goldfarb-Idnani) solver, `covg_jax.qp_active_set`: one
  H^{-1} per solve (plain jnp), then one working-set change per iteration as a rank-1 update of
  the reduced inverse Hessian (no factorisation in the loop), a ``lax.while_loop`` bounded by
  ``active_set_max_iter``, violated bounds on uncoupled variables (the MPC's slacks) activated in
  bulk, and an x-space iterative refinement on the final working set: exact solutions (to
  round-off) in float64 and float32.
* ``"daqp"`` / ``"osqp"``: the daqp (dual active set) and osqp (ADMM + polish) C libraries called
  through ``jax.pure_callback`` (sequential under vmap; test extras): reference peers, e.g. for a
  closed loop driven by a C solver. Not exportable (`jax.export`) and not for sharded sweeps.

Gradients (reverse mode only, ``jax.custom_vjp``): implicit differentiation of the KKT conditions
    H x + f + C^T z = 0,    z_i (C_i x - d_i) = 0
at the returned solution, for every backend (``diff="kkt"``).  The adjoint system reduces to one
n x n solve with ``K = H + C^T diag(w) C`` where ``w = z / s`` (large on active rows, ~0 on inactive
ones), i.e. the same matrix as the interior point's normal equations (in `_kkt_vjp` rows with
z > s are handled as equalities by augmented-Lagrangian passes on capped weights):
    K v = g_x + C^T (w g_z)   (g_x, g_z: cotangents of x and z; a cotangent of s = d - C x is
                               folded into g_x and d)
    u = w (C v - g_z)
    dL/dH = -(v x^T + x v^T)/2,  dL/df = -v,  dL/dC = -(z v^T + u x^T),  dL/dd = u.
The gradient is exact for the solved QP (not an unrolled-iteration gradient); H is symmetrised
internally, so the H-gradient is symmetric.  ``diff="native"`` uses the backend's own VJP instead
(qpax: its relaxed-KKT VJP with ``qpax_target_kappa``; jaxopt: its implicit diff) for comparison.
Forward-mode (jvp/jacfwd) is not supported through a custom_vjp.

Warm start: ``warm_x`` (e.g. the shifted previous MPC plan) is used by the ``"ipm"`` backend only
(and as the primal start of ``"osqp"``; ``"active_set"`` and ``"daqp"`` start cold),
and only when ``settings.warm_start`` is True: it replaces the primal starting point x0 (slacks
and duals are re-centred from it, see `_initial_point`).  Interior points gain little from warm
starts; measure before relying on it.  ``"qpax"`` ignores it; ``"jaxopt_osqp"`` uses it as the
ADMM primal initial guess.

Status codes (``QPSolution.status``, int32): see `SOLVED`, `MAX_ITER`, `INFEASIBLE`, `NONFINITE`
and `status_name`.  The status is computed the same way for every backend from the returned
(x, s, z), see `_assess`.
"""
from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

# ----------------------------------------------------------------------------------------------
# status codes
SOLVED = 0  # KKT residuals (primal, dual, max complementarity) all <= tol
MAX_ITER = 1  # iteration budget spent, or solution inaccurate (residuals above tol)
INFEASIBLE = 2  # constraint violation above violation_tol: the QP looks infeasible
NONFINITE = 3  # a NaN/Inf in the inputs or in the returned x, s, z

STATUS_NAMES = {
    SOLVED: "solved",
    MAX_ITER: "max_iter/inaccurate",
    INFEASIBLE: "infeasible",
    NONFINITE: "non-finite",
}


def status_name(code) -> str:
    """Human-readable name of a status code (Python int or a concrete 0-d array)."""
    return STATUS_NAMES.get(int(code), f"unknown({int(code)})")


_BACKENDS = ("ipm", "qpax", "jaxopt_osqp", "active_set", "daqp", "osqp")
_LINEAR_SOLVERS = ("chol_jnp", "chol_loop", "chol_lapack", "lu")


@struct.dataclass
class QPSettings:
    """Solver settings; every field is static (part of the jit cache key)."""

    backend: str = struct.field(pytree_node=False, default="ipm")
    max_iter: int = struct.field(pytree_node=False, default=25)
    # solved when the relative primal residual and max(s*z)/cost scale are <= tol and the relative
    # dual residual is <= dual_tol (the dual residual of an interior point stalls near 1e-9 from
    # round-off in the ill-conditioned normal equations while x keeps converging)
    tol: float = struct.field(pytree_node=False, default=1e-11)
    dual_tol: float = struct.field(pytree_node=False, default=1e-8)
    # status INFEASIBLE when max_i (C_i x - d_i)/|C_i| > violation_tol * (1 + max_i |d_i|/|C_i|)
    violation_tol: float = struct.field(pytree_node=False, default=1e-6)
    linear_solver: str = struct.field(pytree_node=False, default="chol_jnp")
    # "fori": fixed iteration count (no while-loop divergence under vmap); "while": early exit
    loop: str = struct.field(pytree_node=False, default="fori")
    warm_start: bool = struct.field(pytree_node=False, default=True)
    # fraction to the boundary in the interior point line search
    step_fraction: float = struct.field(pytree_node=False, default=0.99)
    # ipm: finish with an active-set polish (one extra factorisation), kept only if it passes KKT
    polish: bool = struct.field(pytree_node=False, default=True)
    # "kkt": our implicit KKT VJP for every backend; "native": the backend's own VJP
    diff: str = struct.field(pytree_node=False, default="kkt")
    qpax_target_kappa: float = struct.field(pytree_node=False, default=1e-7)
    osqp_check_infeasibility: bool = struct.field(pytree_node=False, default=False)
    # active_set: cap on the working-set changes (0: 4 n + 20, see qp_active_set.max_iterations);
    # max_iter is the interior point's iteration count and is not used by that backend
    active_set_max_iter: int = struct.field(pytree_node=False, default=0)
    # active_set under vmap: "sequential" solves the batch one problem after another (a loop inside
    # the batched program: each problem stops at its own iteration count and the loop body stays
    # unbatched, measured 2-3x faster per problem than batched on CPU), "vmap" batches the loop
    # (runs to the slowest problem of the batch; for accelerators), "auto": sequential on CPU
    active_set_batching: str = struct.field(pytree_node=False, default="auto")
    # daqp / osqp (host callbacks): primal feasibility tolerance of daqp (its default), eps_abs =
    # eps_rel of osqp (which then polishes: solutions exact to round-off once the active set is found)
    host_tol: float = struct.field(pytree_node=False, default=1e-6)
    # active_set: the last ``diagonal_tail`` variables are uncoupled in H (H diagonal on them, no
    # cross terms with the others: the MPC's slacks), so H^{-1} is the inverse of the leading block
    # and the reciprocals of the tail (a problem that breaks the promise gets a non-finite H^{-1}:
    # status NONFINITE, never a wrong x). 0: a dense inverse
    diagonal_tail: int = struct.field(pytree_node=False, default=0)

    def replace_(self, **kw) -> "QPSettings":  # convenience alias of flax's .replace
        return self.replace(**kw)


@struct.dataclass
class QPSolution:
    x: Array  # (n,) primal solution
    z: Array  # (m,) inequality duals, >= 0
    s: Array  # (m,) slacks d - C x, >= 0 (the solver's own slack for interior points)
    status: Array  # int32, see status codes
    iterations: Array  # int32, iterations used (ipm: to reach tol, max_iter if never)
    primal_violation: Array  # max(C x - d, 0), raw units
    primal_residual: Array  # relative, row-normalised |C x + s - d|
    dual_residual: Array  # relative |H x + f + C^T z|
    complementarity: Array  # max(s * z) / cost scale
    objective: Array  # 1/2 x^T H x + f^T x


# ----------------------------------------------------------------------------------------------
# dense SPD linear algebra in plain jnp (no LAPACK custom calls)

_LEAF = 16


def _chol_inv_loop(A):
    """Column-by-column Cholesky and row-by-row L^{-1} in two fori_loops: compiles in a fraction
    of a second and is the fastest for one problem; 2-3x slower than `_chol_inv` under vmap."""
    n = A.shape[-1]
    tiny = jnp.finfo(A.dtype).tiny ** 0.5
    idx = jnp.arange(n)

    def cbody(j, L):
        v = A[:, j] - L @ L[j, :]
        piv = jnp.sqrt(jnp.maximum(v[j], tiny))
        col = jnp.where(idx > j, v / piv, 0.0)
        return L.at[:, j].set(jnp.where(idx == j, piv, col))

    L = jax.lax.fori_loop(0, n, cbody, jnp.zeros_like(A))
    eye = jnp.eye(n, dtype=A.dtype)

    def ibody(j, X):
        return X.at[j, :].set((eye[j] - L[j, :] @ X) / L[j, j])

    return L, jax.lax.fori_loop(0, n, ibody, jnp.zeros_like(A))


def _chol_inv(A):
    """Blocked recursive Cholesky A = L L^T with the inverse factor L^{-1}: jnp matmuls between
    blocks, `_chol_inv_loop` on blocks of <= 16 (measured: vmaps ~2x faster than the plain loop
    version, compiles in ~1 s instead of ~4 s for fully unrolled leaves)."""
    n = A.shape[-1]
    if n <= _LEAF:
        return _chol_inv_loop(A)
    h = n // 2
    A11, A21, A22 = A[:h, :h], A[h:, :h], A[h:, h:]
    L11, L11i = _chol_inv(A11)
    L21 = A21 @ L11i.T
    L22, L22i = _chol_inv(A22 - L21 @ L21.T)
    z = jnp.zeros((h, n - h), A.dtype)
    L = jnp.concatenate([jnp.concatenate([L11, z], 1), jnp.concatenate([L21, L22], 1)], 0)
    Li = jnp.concatenate(
        [jnp.concatenate([L11i, z], 1), jnp.concatenate([-(L22i @ (L21 @ L11i)), L22i], 1)], 0
    )
    return L, Li


def _factor(K, kind: str, hot: bool = False):
    """Factorise SPD K for `_fsolve`.  hot: the call inside the interior-point loop gets the
    blocked `_chol_inv` (vmaps fastest, compiles slower); one-off factorisations the loop one."""
    if kind == "chol_jnp":
        return (_chol_inv(K) if hot else _chol_inv_loop(K))[1]
    if kind == "chol_loop":
        return _chol_inv_loop(K)[1]
    if kind == "chol_lapack":
        return jax.scipy.linalg.cho_factor(K, lower=True)
    if kind == "lu":
        return K
    raise ValueError(f"unknown linear_solver {kind!r}; expected one of {_LINEAR_SOLVERS}")


def _fsolve(F, b, kind: str):
    if kind in ("chol_jnp", "chol_loop"):
        return F.T @ (F @ b)
    if kind == "chol_lapack":
        return jax.scipy.linalg.cho_solve(F, b)
    return jnp.linalg.solve(F, b)


# ----------------------------------------------------------------------------------------------
# shared residual / status assessment (same yardstick for every backend)


def _row_norms(C):
    r = jnp.sqrt(jnp.sum(C * C, axis=1))
    return jnp.where(r > 0, r, 1.0)


def _measures(H, f, C, d, x, s, z, rn):
    """(primal residual, dual residual, complementarity, normalised violation)."""
    Hx = H @ x
    Cx = C @ x
    dn = d / rn
    pscale = 1.0 + jnp.max(jnp.abs(dn), initial=0.0)
    cscale = 1.0 + jnp.maximum(jnp.max(jnp.abs(f), initial=0.0), jnp.max(jnp.abs(Hx), initial=0.0))
    res_p = jnp.max(jnp.abs(Cx + s - d) / rn, initial=0.0) / pscale
    res_d = jnp.max(jnp.abs(Hx + f + C.T @ z), initial=0.0) / cscale
    comp = jnp.max(s * z, initial=0.0) / cscale
    viol = jnp.maximum(jnp.max((Cx - d) / rn, initial=0.0), 0.0) / pscale
    return res_p, res_d, comp, viol


def _is_f32(dtype) -> bool:
    return jnp.finfo(dtype).bits <= 32


def _tol_floor(dtype) -> float:
    """Smallest tolerance the status (and the polish) can meet: 1e5 eps in float64 (~2e-11, the
    round-off of the active-set polish, see `_wcap`); 10 sqrt(eps) ~ 3.5e-3 in float32, where
    slacks and duals are floored at sqrt(eps), so max(s*z) cannot go below ~sqrt(eps) |z|."""
    eps = float(jnp.finfo(dtype).eps)
    return 10.0 * eps**0.5 if _is_f32(dtype) else 10.0 * eps * min(1e4, eps ** (-1.0 / 3.0))


def _tolerances(dtype, settings: QPSettings):
    """(tol, dual_tol, violation_tol) used for the status: the settings floored at `_tol_floor`
    (violation_tol in float32 at sqrt(eps) ~ 3.5e-4)."""
    fl = _tol_floor(dtype)
    vfl = float(jnp.finfo(dtype).eps) ** 0.5 if _is_f32(dtype) else 0.0
    return max(settings.tol, fl), max(settings.dual_tol, fl), max(settings.violation_tol, vfl)


def _assess(H, f, C, d, x, s, z, iterations, settings: QPSettings) -> QPSolution:
    rn = _row_norms(C)
    res_p, res_d, comp, viol = _measures(H, f, C, d, x, s, z, rn)
    finite = (
        jnp.all(jnp.isfinite(x))
        & jnp.all(jnp.isfinite(s))
        & jnp.all(jnp.isfinite(z))
        & jnp.all(jnp.isfinite(H))
        & jnp.all(jnp.isfinite(f))
        & jnp.all(jnp.isfinite(C))
        & jnp.all(jnp.isfinite(d))
    )
    tol, dual_tol, violation_tol = _tolerances(H.dtype, settings)
    converged = (jnp.maximum(res_p, comp) <= tol) & (res_d <= dual_tol)
    status = jnp.where(
        ~finite,
        NONFINITE,
        jnp.where(viol > violation_tol, INFEASIBLE, jnp.where(converged, SOLVED, MAX_ITER)),
    ).astype(jnp.int32)
    return QPSolution(
        x=x,
        z=z,
        s=s,
        status=status,
        iterations=jnp.asarray(iterations, jnp.int32),
        primal_violation=jnp.maximum(jnp.max(C @ x - d, initial=0.0), 0.0),
        primal_residual=res_p,
        dual_residual=res_d,
        complementarity=comp,
        objective=0.5 * x @ (H @ x) + f @ x,
    )


# ----------------------------------------------------------------------------------------------
# own interior point


def _floor(dtype):
    """Floor for slacks and duals: sqrt(eps) in float32 (keeps K factorisable), ~0 in float64."""
    if jnp.finfo(dtype).bits <= 32:
        return float(jnp.finfo(dtype).eps) ** 0.5
    return float(jnp.finfo(dtype).tiny) ** 0.5


def _max_step(v, dv):
    """Largest alpha in (0, 1] with v + alpha dv >= 0 (before the fraction to the boundary)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def _initial_point(H, f, C, d, warm_x, settings):
    """CVXOPT-style start: x0 = argmin 1/2 x'Hx + f'x + 1/2 |C x - d|^2 (or warm_x), then s0, z0
    from the residual r = d - C x0 shifted to be positive (Vandenberghe's CVXOPT heuristic)."""
    m = C.shape[0]
    dtype = H.dtype
    if warm_x is not None and settings.warm_start:
        x0 = warm_x.astype(dtype)
    else:
        K0 = H + C.T @ C
        x0 = _fsolve(_factor(K0, settings.linear_solver), C.T @ d - f, settings.linear_solver)
    r = d - C @ x0
    if m == 0:
        return x0, r, r
    a_p = -jnp.min(r)  # s0 = r, shifted if any row is violated
    s0 = jnp.where(a_p < 0, r, r + (1.0 + a_p))
    a_d = jnp.max(r)  # z0 = -r, shifted likewise
    z0 = jnp.where(a_d < 0, -r, -r + (1.0 + a_d))
    if warm_x is not None and settings.warm_start:
        # a warm primal point may sit on active rows (s0 ~ 0): keep every pair away from zero,
        # centred on a common complementarity level.
        mu0 = jnp.maximum(jnp.mean(jnp.abs(r)), 1e-2)
        s0 = jnp.maximum(r, jnp.sqrt(mu0))
        z0 = mu0 / s0
    fl = _floor(dtype)
    return x0, jnp.maximum(s0, fl), jnp.maximum(z0, fl)


def _ipm_forward(H, f, C, d, warm_x, settings: QPSettings):
    """Returns (x, s, z, iterations) of the original (un-equilibrated) problem."""
    n, m = H.shape[0], C.shape[0]
    dtype = H.dtype
    ls = settings.linear_solver
    rn = _row_norms(C)
    Cs = C / rn[:, None]
    ds = d / rn
    if m == 0:
        x = _fsolve(_factor(H, ls), -f, ls)
        return x, jnp.zeros((0,), dtype), jnp.zeros((0,), dtype), jnp.int32(0)

    x0, s0, z0 = _initial_point(H, f, Cs, ds, warm_x, settings)
    fl = _floor(dtype)
    tau = settings.step_fraction
    ones = jnp.ones((m,), dtype)
    reg = jnp.asarray(jnp.finfo(dtype).eps, dtype) * (1.0 + jnp.max(jnp.abs(jnp.diag(H))))

    tol_r, dual_tol_r, _ = _tolerances(dtype, settings)

    def converged_at(x, s, z):
        """(reached the status tolerances, reached the freezing tolerances).  They differ only in
        float32, where the iterate keeps improving below the (floored) status tolerance."""
        rp, rd, cp, _ = _measures(H, f, Cs, ds, x, s, z, ones)
        report = (jnp.maximum(rp, cp) <= tol_r) & (rd <= dual_tol_r)
        freeze = (jnp.maximum(rp, cp) <= settings.tol) & (rd <= settings.dual_tol)
        return report, freeze

    def step(x, s, z):
        rd = H @ x + f + Cs.T @ z
        rp = Cs @ x + s - ds
        w = z / s
        K = H + (Cs.T * w) @ Cs + reg * jnp.eye(n, dtype=dtype)
        F = _factor(K, ls, hot=True)

        def newton(r3):  # z ds + s dz = r3
            rhs = -rd - Cs.T @ (r3 / s + w * rp)
            dx = _fsolve(F, rhs, ls)
            Cdx = Cs @ dx
            ds_ = -rp - Cdx
            dz = r3 / s + w * (rp + Cdx)
            return dx, ds_, dz

        mu = jnp.dot(s, z) / m
        dxa, dsa, dza = newton(-s * z)
        aa = jnp.minimum(_max_step(s, dsa), _max_step(z, dza))
        mu_aff = jnp.dot(s + aa * dsa, z + aa * dza) / m
        sigma = jnp.clip(mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
        dx, ds_, dz = newton(-s * z - dsa * dza + sigma * mu)
        alpha = jnp.minimum(1.0, tau * jnp.minimum(_max_step(s, ds_), _max_step(z, dz)))
        xn = x + alpha * dx
        sn = jnp.maximum(s + alpha * ds_, fl)
        zn = jnp.maximum(z + alpha * dz, fl)
        ok = jnp.all(jnp.isfinite(xn)) & jnp.all(jnp.isfinite(sn)) & jnp.all(jnp.isfinite(zn))
        return xn, sn, zn, ok

    def body(i, carry):
        x, s, z, it, done = carry
        report, freeze = converged_at(x, s, z)
        it = jnp.where(report & (it == settings.max_iter), i, it)
        done = done | freeze
        xn, sn, zn, ok = step(x, s, z)
        take = ~done & ok
        # a non-finite step (e.g. an infeasible QP whose duals blow up) keeps the last finite
        # iterate and stops the solver there
        done = done | ~ok
        return (
            jnp.where(take, xn, x),
            jnp.where(take, sn, s),
            jnp.where(take, zn, z),
            it,
            done,
        )

    init = (x0, s0, z0, jnp.int32(settings.max_iter), jnp.bool_(False))
    if settings.loop == "fori":
        x, s, z, it, done = jax.lax.fori_loop(0, settings.max_iter, body, init)
    elif settings.loop == "while":

        def wbody(c):
            i, carry = c
            return i + 1, body(i, carry)

        def wcond(c):
            i, carry = c
            return (i < settings.max_iter) & ~carry[4]

        _, (x, s, z, it, done) = jax.lax.while_loop(wcond, wbody, (jnp.int32(0), init))
    else:
        raise ValueError(f"unknown loop {settings.loop!r}; expected 'fori' or 'while'")
    if settings.polish and not _is_f32(dtype):  # the polish needs float64 round-off
        x, s, z = _polish(H, f, Cs, ds, x, s, z, settings)
    # back to the caller's row scaling: s_raw = s * |C_i|, z_raw = z / |C_i|
    return x, s * rn, z / rn, it


def _wcap(H):
    """Penalty weight that stands in for an active row (rows of unit norm) in the active-set
    solves: large enough that augmented-Lagrangian passes contract fast (~ |H| / (w_cap sigma^2)
    each, sigma the smallest singular value of the active rows), small enough that the round-off of
    K = H + w_cap C_A^T C_A (~ eps w_cap) stays near 1e-12 (f64).  w_cap = |H| min(1e4, eps^-1/3)."""
    hscale = 1.0 + jnp.max(jnp.abs(jnp.diag(H)))
    eps = float(jnp.finfo(H.dtype).eps)
    return hscale * (eps**-0.5 if _is_f32(H.dtype) else min(1e4, eps ** (-1.0 / 3.0))), hscale


_N_AL = 10  # augmented-Lagrangian passes in the polish and in the backward pass


def _al_passes(F, kind, rhs0, Cn, act, wcap, target, n_al):
    """Augmented-Lagrangian passes for  C_A v = target_A  on top of  K v = rhs0 - C_A^T lam
    (K = H + w_cap C_A^T C_A + ..., factorised in F).  Returns the (v, lam) of the pass with the
    smallest active-row residual, so that round-off (float32) cannot make it diverge."""
    lam = jnp.zeros_like(target)
    best_v, best_lam, best_r = None, None, None
    for _ in range(n_al):
        v = _fsolve(F, rhs0 - Cn.T @ lam, kind)
        res = jnp.where(act, Cn @ v - target, 0.0)
        lam_new = jnp.where(act, lam + wcap * res, 0.0)
        r = jnp.max(jnp.abs(res), initial=0.0)
        if best_v is None:
            best_v, best_lam, best_r = v, lam_new, r
        else:
            better = r < best_r
            best_v = jnp.where(better, v, best_v)
            best_lam = jnp.where(better, lam_new, best_lam)
            best_r = jnp.minimum(r, best_r)
        lam = lam_new
    return best_v, best_lam


def _polish(H, f, Cs, ds, x, s, z, settings: QPSettings, n_al: int = _N_AL):
    """Active-set polish of an interior-point iterate (rows equilibrated).

    Guess the active set A = {z_i > s_i}, solve the equality-constrained QP on A by a few
    augmented-Lagrangian passes on one factorisation of H + w_cap C_A^T C_A, and keep the result
    only if its KKT residual (violation of C x <= d, |C_A x - d_A|, negative z_A against tol;
    stationarity against dual_tol) meets the tolerances or is no larger than the interior-point
    iterate's (tolerances floored by `_tol_floor`); otherwise keep the iterate.  Removes the O(mu / z) error of active rows' slacks, so x is
    accurate to round-off once the active set is identified.
    """
    dtype = H.dtype
    n = H.shape[0]
    act = z > s
    wcap, hscale = _wcap(H)
    wa = jnp.where(act, wcap, 0.0)
    reg = jnp.finfo(dtype).eps * hscale
    K = H + (Cs.T * wa) @ Cs + reg * jnp.eye(n, dtype=dtype)
    F = _factor(K, settings.linear_solver)
    rhs0 = -f + Cs.T @ (wa * ds)
    xp, lam = _al_passes(F, settings.linear_solver, rhs0, Cs, act, wcap, ds, n_al)
    r = ds - Cs @ xp
    pscale = 1.0 + jnp.max(jnp.abs(ds), initial=0.0)
    cscale = 1.0 + jnp.maximum(jnp.max(jnp.abs(f), initial=0.0), jnp.max(jnp.abs(H @ xp), initial=0.0))
    tol_p, tol_d, _ = _tolerances(dtype, settings)
    # merits normalised by the tolerances the status uses
    merit_pol = jnp.maximum(
        jnp.maximum(
            jnp.max(jnp.where(act, jnp.abs(r), jnp.maximum(-r, 0.0)), initial=0.0) / pscale,
            jnp.max(jnp.maximum(-lam, 0.0), initial=0.0) / cscale,
        )
        / tol_p,
        jnp.max(jnp.abs(H @ xp + f + Cs.T @ lam)) / cscale / tol_d,
    )
    rp_i, rd_i, cp_i, _ = _measures(H, f, Cs, ds, x, s, z, jnp.ones_like(ds))
    merit_ipm = jnp.maximum(jnp.maximum(rp_i, cp_i) / tol_p, rd_i / tol_d)
    ok = (
        jnp.all(jnp.isfinite(xp))
        & jnp.all(jnp.isfinite(lam))
        & (merit_pol <= jnp.maximum(merit_ipm, 1.0))
    )
    sp = jnp.where(act, 0.0, jnp.maximum(r, 0.0))
    zp = jnp.maximum(lam, 0.0)
    return jnp.where(ok, xp, x), jnp.where(ok, sp, s), jnp.where(ok, zp, z)


# ----------------------------------------------------------------------------------------------
# alternative backends


def _qpax_forward(H, f, C, d, warm_x, settings: QPSettings):
    import qpax

    n = H.shape[0]
    A0 = jnp.zeros((0, n), H.dtype)
    b0 = jnp.zeros((0,), H.dtype)
    x, s, z, _, _, iters = qpax.solve_qp(
        H, f, A0, b0, C, d, solver_tol=settings.tol, max_iter=settings.max_iter
    )
    return x, s, z, jnp.asarray(iters, jnp.int32)


@functools.lru_cache(maxsize=None)
def _jaxopt():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import jaxopt
    return jaxopt


def _jaxopt_run(H, f, C, d, warm_x, settings: QPSettings):
    jaxopt = _jaxopt()
    solver = jaxopt.OSQP(
        tol=settings.tol,
        maxiter=settings.max_iter,
        check_primal_dual_infeasability=settings.osqp_check_infeasibility,
        eq_qp_solve="lu",
    )
    init = None
    if warm_x is not None and settings.warm_start:
        init = solver.init_params(warm_x, (H, f), None, (C, d))
    sol, state = solver.run(init_params=init, params_obj=(H, f), params_ineq=(C, d))
    x = sol.primal
    z = jnp.maximum(sol.dual_ineq, 0.0)
    s = jnp.maximum(d - C @ x, 0.0)
    return x, s, z, jnp.asarray(state.iter_num, jnp.int32)


def _active_set_forward(H, f, C, d, warm_x, settings: QPSettings):
    from covg_jax.solvers import qp_active_set

    def fwd(H, f, C, d):
        return qp_active_set.forward(H, f, C, d, linear_solver=settings.linear_solver, max_iter=settings.active_set_max_iter,
                                     diagonal_tail=settings.diagonal_tail)

    mode = settings.active_set_batching
    if mode not in ("auto", "sequential", "vmap"):
        raise ValueError(f"unknown active_set_batching {mode!r}; expected 'auto', 'sequential' or 'vmap'")
    if mode == "sequential" or (mode == "auto" and jax.default_backend() == "cpu"):
        fwd = jax.custom_batching.sequential_vmap(fwd)
    return fwd(H, f, C, d)


def _host_solution(H, f, C, d, x, z):
    """(x, s, z) of a host solver: rows with a positive dual are active (s = 0, as the KKT VJP
    expects), the other slacks d - C x clipped at 0."""
    z = jnp.maximum(z, 0.0)
    s = jnp.where(z > 0, 0.0, jnp.maximum(d - C @ x, 0.0))
    return x, s, z


def _daqp_host(H, f, C, d, settings: QPSettings):
    import daqp
    import numpy as np

    H64, f64, C64, d64 = (np.array(a, np.float64, order="C") for a in (H, f, C, d))  # writable copies
    m = d64.shape[0]
    x, _, _, info = daqp.solve(H64, f64, C64, d64, np.full(m, -1e30), np.zeros(m, np.int32),
                               primal_tol=settings.host_tol)
    lam = np.asarray(info["lam"], np.float64)
    return np.asarray(x, H.dtype), np.asarray(lam, H.dtype), np.asarray(info["iterations"], np.int32)


def _osqp_host(H, f, C, d, warm_x, settings: QPSettings):
    import numpy as np
    import osqp
    import scipy.sparse as sp

    m = d.shape[0]
    P = sp.csc_matrix(np.triu(np.asarray(H, np.float64)))
    A = sp.csc_matrix(np.asarray(C, np.float64))
    # copies: osqp 1.x keeps references to the CSC data (DESIGN.md)
    solver = osqp.OSQP()
    solver.setup(P, np.array(f, np.float64), A, np.full(m, -np.inf), np.array(d, np.float64), verbose=False,
                 eps_abs=settings.host_tol, eps_rel=settings.host_tol, polishing=True, max_iter=max(settings.max_iter, 20000))
    if warm_x is not None:
        solver.warm_start(x=np.array(warm_x, np.float64))
    res = solver.solve(raise_error=False)
    x = np.nan_to_num(np.asarray(res.x, np.float64), nan=0.0)
    y = np.nan_to_num(np.asarray(res.y, np.float64), nan=0.0)
    return np.asarray(x, H.dtype), np.asarray(y, H.dtype), np.asarray(res.info.iter, np.int32)


def _host_forward(H, f, C, d, warm_x, settings: QPSettings):
    n, m = H.shape[0], d.shape[0]
    shapes = (jax.ShapeDtypeStruct((n,), H.dtype), jax.ShapeDtypeStruct((m,), H.dtype), jax.ShapeDtypeStruct((), jnp.int32))
    if settings.backend == "daqp":
        cb = lambda H, f, C, d: _daqp_host(H, f, C, d, settings)  # noqa: E731
        x, z, it = jax.pure_callback(cb, shapes, H, f, C, d, vmap_method="sequential")
    else:
        w = warm_x if (warm_x is not None and settings.warm_start) else None
        if w is None:
            cb = lambda H, f, C, d: _osqp_host(H, f, C, d, None, settings)  # noqa: E731
            x, z, it = jax.pure_callback(cb, shapes, H, f, C, d, vmap_method="sequential")
        else:
            cb = lambda H, f, C, d, w: _osqp_host(H, f, C, d, w, settings)  # noqa: E731
            x, z, it = jax.pure_callback(cb, shapes, H, f, C, d, w, vmap_method="sequential")
    x, s, z = _host_solution(H, f, C, d, x, z)
    return x, s, z, it


_FORWARD = {"ipm": _ipm_forward, "qpax": _qpax_forward, "jaxopt_osqp": _jaxopt_run, "active_set": _active_set_forward,
            "daqp": _host_forward, "osqp": _host_forward}


# ----------------------------------------------------------------------------------------------
# implicit-KKT reverse mode


def _kkt_vjp(H, C, d, x, s, z, gx, gs, gz, kind, n_al: int = _N_AL):
    """VJP of (x, s, z) by implicit differentiation of the KKT conditions (see module docstring).

    Rows are equilibrated; rows with z_i > s_i (weight w = z/s > 1) are treated as active
    equalities C_i v = g_z,i, solved by a few augmented-Lagrangian passes on the capped matrix
    K = H + C^T diag(min(w, w_cap)) C (see `_wcap`) -- the weights of an interior point solution
    reach 1e14 and more, and K with those is too ill-conditioned for accurate gradients.
    """
    dtype = H.dtype
    n = H.shape[0]
    gx = gx - C.T @ gs  # slack cotangent: s = d - C x at the solution
    tiny = jnp.finfo(dtype).tiny ** 0.5
    rn = _row_norms(C)
    Cn = C / rn[:, None]
    wcap, hscale = _wcap(H)
    w = jnp.maximum(z, 0.0) / jnp.maximum(s, tiny)
    wn = w * rn * rn  # weight of the equilibrated row
    act = wn > 1.0  # z_i > s_i in equilibrated units: the active set of the solution
    we = jnp.minimum(wn, wcap)
    gzn = gz / rn
    reg = jnp.finfo(dtype).eps * hscale
    K = H + (Cn.T * we) @ Cn + reg * jnp.eye(n, dtype=dtype)
    F = _factor(K, kind)
    rhs0 = gx + Cn.T @ (we * gzn)
    v, lam = _al_passes(F, kind, rhs0, Cn, act, wcap, gzn, n_al)
    un = jnp.where(act, lam, we * (Cn @ v - gzn))
    u = un / rn
    dH = -0.5 * (jnp.outer(v, x) + jnp.outer(x, v))
    df = -v
    dC = -(jnp.outer(z, v) + jnp.outer(u, x)) - jnp.outer(gs, x)
    dd = u + gs
    return dH, df, dC, dd


@functools.lru_cache(maxsize=None)
def _make_core(settings: QPSettings, has_warm: bool):
    forward = _FORWARD[settings.backend]

    def run(H, f, C, d, warm_x):
        return forward(H, f, C, d, warm_x if has_warm else None, settings)

    @jax.custom_vjp
    def core(H, f, C, d, warm_x):
        return run(H, f, C, d, warm_x)

    def fwd(H, f, C, d, warm_x):
        x, s, z, it = run(H, f, C, d, warm_x)
        return (x, s, z, it), (H, C, d, x, s, z, warm_x)

    def bwd(res, cts):
        H, C, d, x, s, z, warm_x = res
        gx, gs, gz, _ = cts
        kind = settings.linear_solver if settings.backend == "ipm" else "chol_jnp"
        dH, df, dC, dd = _kkt_vjp(H, C, d, x, s, z, gx, gs, gz, kind)
        return dH, df, dC, dd, jnp.zeros_like(warm_x)

    core.defvjp(fwd, bwd)
    return core


def _native(H, f, C, d, warm_x, settings: QPSettings):
    """The backend's own VJP on x; (s, z) without gradient."""
    if settings.backend == "qpax":
        import qpax

        n = H.shape[0]
        A0 = jnp.zeros((0, n), H.dtype)
        b0 = jnp.zeros((0,), H.dtype)
        x = qpax.solve_qp_primal(
            H,
            f,
            A0,
            b0,
            C,
            d,
            solver_tol=settings.tol,
            target_kappa=settings.qpax_target_kappa,
            max_iter=settings.max_iter,
        )
        _, s, z, it = jax.lax.stop_gradient(_qpax_forward(H, f, C, d, None, settings))
        return x, s, z, it
    if settings.backend == "jaxopt_osqp":
        x, s, z, it = _jaxopt_run(H, f, C, d, warm_x, settings)
        return x, jax.lax.stop_gradient(s), jax.lax.stop_gradient(z), it
    return _make_core(settings, warm_x is not None)(
        H, f, C, d, warm_x if warm_x is not None else jnp.zeros_like(f)
    )


# ----------------------------------------------------------------------------------------------
# public API


def solve(H, f, C, d, settings: QPSettings = QPSettings(), warm_x=None) -> QPSolution:
    """Solve min 1/2 x'Hx + f'x s.t. C x <= d for one problem (vmap/jit it for many).

    H: (n, n) SPD (symmetrised internally), f: (n,), C: (m, n), d: (m,) (+inf rows are dropped).
    warm_x: optional (n,) primal guess (see module docstring for what each backend does with it).
    """
    if settings.backend not in _BACKENDS:
        raise ValueError(f"unknown backend {settings.backend!r}; expected one of {_BACKENDS}")
    if settings.linear_solver not in _LINEAR_SOLVERS:
        raise ValueError(f"unknown linear_solver {settings.linear_solver!r}")
    H = jnp.asarray(H)
    dtype = jnp.result_type(H, f, C, d, jnp.float32)
    H = H.astype(dtype)
    f = jnp.asarray(f, dtype)
    C = jnp.asarray(C, dtype)
    d = jnp.asarray(d, dtype)
    if C.ndim != 2 or H.shape != (f.shape[0], f.shape[0]) or C.shape != (d.shape[0], f.shape[0]):
        raise ValueError(f"bad shapes H{H.shape} f{f.shape} C{C.shape} d{d.shape}")
    H = 0.5 * (H + H.T)
    # rows with d = +inf are absent: make them 0 x <= 1
    absent = jnp.isposinf(d)
    C = jnp.where(absent[:, None], 0.0, C)
    d = jnp.where(absent, 1.0, d)
    if warm_x is not None:
        warm_x = jnp.asarray(warm_x, dtype)
    if settings.diff == "native":
        x, s, z, it = _native(H, f, C, d, warm_x, settings)
    elif settings.diff == "kkt":
        core = _make_core(settings, warm_x is not None)
        x, s, z, it = core(H, f, C, d, warm_x if warm_x is not None else jnp.zeros_like(f))
    else:
        raise ValueError(f"unknown diff {settings.diff!r}; expected 'kkt' or 'native'")
    sol = _assess(
        jax.lax.stop_gradient(H),
        jax.lax.stop_gradient(f),
        jax.lax.stop_gradient(C),
        jax.lax.stop_gradient(d),
        jax.lax.stop_gradient(x),
        jax.lax.stop_gradient(s),
        jax.lax.stop_gradient(z),
        it,
        settings,
    )
    # keep x, s, z (and the derived violation/objective) differentiable
    return sol.replace(
        x=x,
        s=s,
        z=z,
        primal_violation=jnp.maximum(jnp.max(C @ x - d, initial=0.0), 0.0),
        objective=0.5 * x @ (H @ x) + f @ x,
    )


def solve_batched(H, f, C, d, settings: QPSettings = QPSettings(), warm_x=None, batch_size=None):
    """Solve a batch (leading axis on every array).  batch_size=None: jax.vmap over the whole batch;
    an int: jax.lax.map(..., batch_size=batch_size) (vmap over chunks, a loop over the chunks),
    which DESIGN.md found faster on CPU."""
    if warm_x is None:
        fn = lambda a: solve(*a, settings=settings)  # noqa: E731
        args = (H, f, C, d)
    else:
        fn = lambda a: solve(*a[:4], settings=settings, warm_x=a[4])  # noqa: E731
        args = (H, f, C, d, warm_x)
    if batch_size is None:
        return jax.vmap(fn)(args)
    return jax.lax.map(fn, args, batch_size=batch_size)


def random_qp(key, n: int = 50, m: int = 330, dtype=jnp.float64, box: bool = True, spread=3.0):
    """A random feasible QP shaped like our MPC QP, with active constraints at the optimum.

    H = M M^T / n + 0.1 I; if box and m >= 2n the first 2n rows are input boxes |x_i| <= 1, the
    rest random unit-norm rows; d makes x_f (|x_f| <= 0.3) strictly feasible (margins 0.1-0.6);
    f = -H x_u with x_u ~ spread * N(0, 1) outside, so that rows are active at the optimum
    (about 10-25 of 330 at the MPC size with the default spread).  Returns (H, f, C, d).
    """
    k = jax.random.split(key, 5)
    M = jax.random.normal(k[0], (n, n), dtype)
    H = M @ M.T / n + 0.1 * jnp.eye(n, dtype=dtype)
    nb = 2 * n if (box and m >= 2 * n) else 0
    G = jax.random.normal(k[1], (m - nb, n), dtype)
    G = G / jnp.linalg.norm(G, axis=1, keepdims=True)
    x_f = 0.3 * jax.random.uniform(k[2], (n,), dtype, -1.0, 1.0)
    dG = G @ x_f + 0.1 + 0.5 * jax.random.uniform(k[3], (m - nb,), dtype)
    if nb:
        eye = jnp.eye(n, dtype=dtype)
        C = jnp.concatenate([eye, -eye, G], axis=0)
        d = jnp.concatenate([jnp.ones((nb,), dtype), dG])
    else:
        C, d = G, dG
    x_u = spread * jax.random.normal(k[4], (n,), dtype)
    f = -H @ x_u
    return H, f, C, d
