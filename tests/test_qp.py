"""covg_jax.qp: the dense QP wrapper (own interior point + qpax / jaxopt OSQP behind one API).

Reference solver: the osqp C library (1.1.x) at tight tolerances with polishing.  osqp keeps
references to the CSC arrays it is given and writes into them on update, so it always gets copies.
"""
import time

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from hypothesis import given, settings as hyp_settings, strategies as st

from covg_jax import qp

N_MPC, M_MPC = 50, 330
# agreement with osqp on x, relative to 1 + |x_ref|_inf (observed: median ~5e-12, max ~3e-9)
X_TOL = 1e-6
# the interior point at a tight tolerance, for finite differences (the solution map is piecewise
# smooth; directions have unit norm and h = 1e-4, so truncation error is ~1e-8 or zero)
TIGHT = qp.QPSettings(tol=1e-12, dual_tol=1e-10, max_iter=40)


def osqp_solve(H, f, C, d, eps=1e-10):
    H, f, C, d = (np.array(a, dtype=np.float64, copy=True) for a in (H, f, C, d))
    s = osqp.OSQP()
    s.setup(
        sp.csc_matrix(np.triu(H)),
        f.copy(),
        sp.csc_matrix(C.copy()),
        np.full(d.shape, -np.inf),
        d.copy(),
        verbose=False,
        eps_abs=eps,
        eps_rel=eps,
        polishing=True,
        max_iter=50000,
    )
    r = s.solve(raise_error=False)
    return np.array(r.x, copy=True), np.array(r.y, copy=True), r.info.status


@pytest.fixture(scope="module")
def mpc_batch():
    keys = jax.random.split(jax.random.PRNGKey(2024), 1000)
    return jax.jit(jax.vmap(lambda k: qp.random_qp(k, N_MPC, M_MPC)))(keys)


def test_1000_mpc_sized_qps_agree_with_osqp(mpc_batch):
    H, f, C, d = mpc_batch
    t0 = time.perf_counter()
    sols = jax.jit(jax.vmap(lambda *a: qp.solve(*a)))(H, f, C, d)  # default settings
    x = np.asarray(jax.block_until_ready(sols.x))
    t_ipm = time.perf_counter() - t0
    Hn, fn, Cn, dn = (np.asarray(a) for a in (H, f, C, d))
    assert np.all(np.asarray(sols.status) == qp.SOLVED), np.bincount(np.asarray(sols.status))
    assert np.all(np.isfinite(x))
    # constraints hold
    viol = np.einsum("bmn,bn->bm", Cn, x) - dn
    assert viol.max() < 1e-9
    assert np.max(np.asarray(sols.primal_violation)) < 1e-9
    # constraints are active at the optimum (the problems are not trivially unconstrained)
    n_active = np.sum(np.abs(viol) < 1e-7, axis=1)
    assert n_active.min() >= 5, n_active.min()
    # every one of the 1000 against osqp
    t0 = time.perf_counter()
    errs = np.empty(len(x))
    for i in range(len(x)):
        xr, yr, status = osqp_solve(Hn[i], fn[i], Cn[i], dn[i])
        assert status == "solved"
        errs[i] = np.max(np.abs(x[i] - xr)) / (1.0 + np.max(np.abs(xr)))
    t_osqp = time.perf_counter() - t0
    print(f"\nipm (incl. compile) {t_ipm:.1f}s, osqp loop {t_osqp:.1f}s; rel err median "
          f"{np.median(errs):.1e} max {errs.max():.1e}; active rows {n_active.mean():.1f}")
    assert errs.max() < X_TOL, errs.max()
    # duals are non-negative and slacks consistent
    assert np.asarray(sols.z).min() >= 0 and np.asarray(sols.s).min() >= 0


def test_kkt_residuals_reported(mpc_batch):
    H, f, C, d = (a[:64] for a in mpc_batch)
    sols = jax.vmap(qp.solve)(H, f, C, d)
    Hn, fn, Cn, dn = (np.asarray(a) for a in (H, f, C, d))
    x, z = np.asarray(sols.x), np.asarray(sols.z)
    stat = np.einsum("bnk,bk->bn", Hn, x) + fn + np.einsum("bmn,bm->bn", Cn, z)
    assert np.abs(stat).max() < 1e-7 * (1 + np.abs(fn).max())
    assert np.all(np.asarray(sols.iterations) <= qp.QPSettings().max_iter)
    assert np.all(np.asarray(sols.iterations) >= 5)  # an interior point needs several iterations
    obj = 0.5 * np.einsum("bn,bnk,bk->b", x, Hn, x) + np.einsum("bn,bn->b", fn, x)
    np.testing.assert_allclose(np.asarray(sols.objective), obj, rtol=1e-12, atol=1e-12)


def _fd_check(H, f, C, d, settings, key, rtol, h=1e-4):
    n, m = f.shape[0], d.shape[0]
    ka, kb, kc = jax.random.split(key, 3)
    a = jax.random.normal(ka, (n,))
    b = jax.random.normal(kb, (m,))
    c = jax.random.normal(kc, (m,))

    def loss(H, f, C, d):
        sol = qp.solve(H, f, C, d, settings)
        return a @ sol.x + 0.2 * jnp.sum(sol.x**2) + b @ sol.z + 0.1 * (c @ sol.s)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(H, f, C, d)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)
    np.testing.assert_allclose(np.asarray(grads[0]), np.asarray(grads[0]).T, atol=1e-12)
    lossj = jax.jit(loss)
    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**30)))
    base = [H, f, C, d]
    for arg in range(4):
        for _ in range(2):
            direction = rng.normal(size=base[arg].shape)
            if arg == 0:
                direction = direction + direction.T
            direction = jnp.asarray(direction / np.linalg.norm(direction))
            plus, minus = list(base), list(base)
            plus[arg] = base[arg] + h * direction
            minus[arg] = base[arg] - h * direction
            fd = float((lossj(*plus) - lossj(*minus)) / (2 * h))
            an = float(jnp.sum(grads[arg] * direction))
            scale = float(jnp.sqrt(jnp.sum(grads[arg] ** 2)))  # |grad|: FD of a unit direction
            assert abs(an - fd) <= rtol * max(abs(fd), 0.1 * scale) + 1e-9, (arg, an, fd)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gradients_match_central_differences_small(seed):
    H, f, C, d = qp.random_qp(jax.random.PRNGKey(seed), 12, 40, spread=1.0)
    sol = qp.solve(H, f, C, d, TIGHT)
    n_act = int(jnp.sum(sol.z > sol.s))
    assert 1 <= n_act < 12  # some, not all, rows active
    _fd_check(H, f, C, d, TIGHT, jax.random.PRNGKey(100 + seed), rtol=1e-5)


def test_gradients_match_central_differences_mpc_size():
    H, f, C, d = qp.random_qp(jax.random.PRNGKey(7), N_MPC, M_MPC)
    _fd_check(H, f, C, d, qp.QPSettings(), jax.random.PRNGKey(8), rtol=1e-5)


def test_gradient_is_not_unrolled_and_vmaps():
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    H, f, C, d = jax.vmap(lambda k: qp.random_qp(k, 10, 30))(keys)
    g = jax.jit(jax.vmap(jax.grad(lambda f, H, C, d: jnp.sum(qp.solve(H, f, C, d).x))))(f, H, C, d)
    g0 = jax.grad(lambda f: jnp.sum(qp.solve(H[0], f, C[0], d[0]).x))(f[0])
    np.testing.assert_allclose(np.asarray(g[0]), np.asarray(g0), rtol=1e-9, atol=1e-12)
    # an unconstrained QP (all rows inactive): dx/df = -H^{-1}
    Hs = jnp.eye(3) * 2.0
    gf = jax.jacrev(lambda f: qp.solve(Hs, f, jnp.eye(3), jnp.full(3, 10.0)).x)(jnp.ones(3))
    np.testing.assert_allclose(np.asarray(gf), -0.5 * np.eye(3), atol=1e-9)
    # an active bound: x = d, dx/dd = 1, dx/df = 0
    gd = jax.grad(lambda d: qp.solve(jnp.eye(1), jnp.array([-5.0]), jnp.eye(1), d).x[0])(jnp.array([1.0]))
    gf1 = jax.grad(lambda f: qp.solve(jnp.eye(1), f, jnp.eye(1), jnp.array([1.0])).x[0])(jnp.array([-5.0]))
    np.testing.assert_allclose(np.asarray(gd), [1.0], atol=1e-9)
    np.testing.assert_allclose(np.asarray(gf1), [0.0], atol=1e-9)


def test_float32_is_finite_and_close(mpc_batch):
    H, f, C, d = (a[:32] for a in mpc_batch)
    ref = jax.vmap(qp.solve)(H, f, C, d)
    s32 = jax.jit(jax.vmap(qp.solve))(*(a.astype(jnp.float32) for a in (H, f, C, d)))
    assert s32.x.dtype == jnp.float32 and s32.z.dtype == jnp.float32
    for leaf in (s32.x, s32.z, s32.s, s32.dual_residual, s32.complementarity):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    err = np.abs(np.asarray(s32.x, np.float64) - np.asarray(ref.x)).max()
    assert err < 1e-3, err
    assert np.all(np.asarray(s32.status) == qp.SOLVED)  # against the float32-floored tolerances
    assert float(s32.primal_violation.max()) < 1e-4
    # float32 gradients exist and are finite
    g = jax.grad(lambda f: jnp.sum(qp.solve(H[0].astype(jnp.float32), f, C[0].astype(jnp.float32),
                                          d[0].astype(jnp.float32)).x))(f[0].astype(jnp.float32))
    g64 = jax.grad(lambda f: jnp.sum(qp.solve(H[0], f, C[0], d[0]).x))(f[0])
    assert bool(jnp.all(jnp.isfinite(g)))
    assert float(jnp.abs(g - g64).max()) < 1e-2 * (1 + float(jnp.abs(g64).max()))


def test_infeasible_gives_status_2_finite_no_nan():
    # x1 <= -1 and -x1 <= -1 (x1 >= 1): infeasible
    H, f = jnp.eye(2), jnp.zeros(2)
    C = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    d = jnp.array([-1.0, -1.0])
    for s in (qp.QPSettings(), qp.QPSettings(loop="while"), qp.QPSettings(linear_solver="lu")):
        sol = jax.jit(qp.solve, static_argnums=4)(H, f, C, d, s)
        assert int(sol.status) == qp.INFEASIBLE
        for leaf in jax.tree_util.tree_leaves(sol):
            assert bool(jnp.all(jnp.isfinite(leaf)))
        assert float(sol.primal_violation) > 0.5
        g = jax.grad(lambda f: jnp.sum(qp.solve(H, f, C, d, s).x))(f)
        assert bool(jnp.all(jnp.isfinite(g)))
    # an infeasible MPC-sized problem in a vmapped batch: only that one is flagged
    Hb, fb, Cb, db = jax.vmap(lambda k: qp.random_qp(k, 20, 60))(jax.random.split(jax.random.PRNGKey(0), 4))
    Cb = Cb.at[1, 0].set(jnp.zeros(20).at[0].set(1.0)).at[1, 1].set(jnp.zeros(20).at[0].set(-1.0))
    db = db.at[1, 0].set(-1.0).at[1, 1].set(-1.0)
    sols = jax.vmap(qp.solve)(Hb, fb, Cb, db)
    assert list(np.asarray(sols.status)) == [0, 2, 0, 0]
    assert bool(jnp.all(jnp.isfinite(sols.x)))


def test_nonfinite_input_gives_status_3_and_names():
    H, f = jnp.eye(2), jnp.array([jnp.nan, 0.0])
    sol = qp.solve(H, f, jnp.eye(2), jnp.ones(2))
    assert int(sol.status) == qp.NONFINITE
    assert [qp.status_name(c) for c in (0, 1, 2, 3)] == ["solved", "max_iter/inaccurate", "infeasible", "non-finite"]
    assert qp.status_name(jnp.int32(2)) == "infeasible"
    # not enough iterations: status 1
    Hm, fm, Cm, dm = qp.random_qp(jax.random.PRNGKey(0), 20, 60)
    assert int(qp.solve(Hm, fm, Cm, dm, qp.QPSettings(max_iter=3)).status) == qp.MAX_ITER


def test_jit_vmap_shapes_and_batching_strategies():
    B, n, m = 7, 5, 3
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    H, f, C, d = jax.vmap(lambda k: qp.random_qp(k, n, m, box=False))(keys)
    sols = jax.jit(jax.vmap(qp.solve))(H, f, C, d)
    assert sols.x.shape == (B, n) and sols.z.shape == (B, m) and sols.s.shape == (B, m)
    for name in ("status", "iterations", "primal_violation", "dual_residual", "objective"):
        assert getattr(sols, name).shape == (B,)
    assert sols.status.dtype == jnp.int32 and sols.iterations.dtype == jnp.int32
    mapped = jax.jit(lambda *a: qp.solve_batched(*a, batch_size=3))(H, f, C, d)
    np.testing.assert_allclose(np.asarray(mapped.x), np.asarray(sols.x), atol=1e-12)
    warm = qp.solve_batched(H, f, C, d, warm_x=sols.x)
    np.testing.assert_allclose(np.asarray(warm.x), np.asarray(sols.x), atol=1e-9)
    # one row, one variable; no rows at all; +inf rows are ignored
    one = qp.solve(jnp.eye(1), jnp.array([-3.0]), jnp.eye(1), jnp.array([1.0]))
    assert one.x.shape == (1,) and abs(float(one.x[0]) - 1.0) < 1e-9 and int(one.status) == 0
    none = qp.solve(2 * jnp.eye(2), jnp.array([2.0, -4.0]), jnp.zeros((0, 2)), jnp.zeros(0))
    np.testing.assert_allclose(np.asarray(none.x), [-1.0, 2.0], atol=1e-12)
    assert none.z.shape == (0,) and int(none.status) == 0
    inf = qp.solve(jnp.eye(1), jnp.array([-3.0]), jnp.ones((2, 1)), jnp.array([jnp.inf, 1.0]))
    assert abs(float(inf.x[0]) - 1.0) < 1e-9 and int(inf.status) == 0


def test_linear_solvers_loops_and_warm_start_agree(mpc_batch):
    H, f, C, d = (a[:16] for a in mpc_batch)
    ref = jax.vmap(qp.solve)(H, f, C, d)
    for s in (
        qp.QPSettings(linear_solver="chol_lapack"),
        qp.QPSettings(linear_solver="lu"),
        qp.QPSettings(loop="while"),
        qp.QPSettings(polish=False),
    ):
        sol = jax.vmap(lambda *a, s=s: qp.solve(*a, settings=s))(H, f, C, d)
        assert np.all(np.asarray(sol.status) == qp.SOLVED), s
        np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x), atol=2e-6)
        np.testing.assert_array_equal(np.asarray(sol.iterations), np.asarray(ref.iterations))
    # warm start from a perturbed solution (like a shifted previous plan): same solution
    warm = ref.x + 0.05 * jax.random.normal(jax.random.PRNGKey(0), ref.x.shape)
    sol = jax.vmap(lambda H, f, C, d, w: qp.solve(H, f, C, d, warm_x=w))(H, f, C, d, warm)
    assert np.all(np.asarray(sol.status) == qp.SOLVED)
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x), atol=1e-9)
    # the cholesky written in jnp matmuls equals LAPACK's
    A = jax.random.normal(jax.random.PRNGKey(4), (37, 37))
    A = A @ A.T + 0.1 * jnp.eye(37)
    L, Li = qp._chol_inv(A)
    np.testing.assert_allclose(np.asarray(L), np.asarray(jnp.linalg.cholesky(A)), atol=1e-10)
    np.testing.assert_allclose(np.asarray(Li @ L), np.eye(37), atol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("backend,extra", [("qpax", dict(tol=1e-10, max_iter=40)), ("jaxopt_osqp", dict(tol=1e-8, max_iter=20000))])
def test_other_backends_same_api(backend, extra):
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    H, f, C, d = jax.vmap(lambda k: qp.random_qp(k, 12, 40, spread=1.0))(keys)
    s = qp.QPSettings(backend=backend, **extra)
    sols = jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=s)))(H, f, C, d)
    for i in range(4):
        xr, _, _ = osqp_solve(H[i], f[i], C[i], d[i])
        np.testing.assert_allclose(np.asarray(sols.x[i]), xr, atol=1e-5)
    assert np.all(np.asarray(sols.status) <= qp.MAX_ITER)
    # our implicit-KKT gradient at that backend's solution matches the interior point's
    g = jax.grad(lambda f: jnp.sum(qp.solve(H[0], f, C[0], d[0], s).x))(f[0])
    g_ipm = jax.grad(lambda f: jnp.sum(qp.solve(H[0], f, C[0], d[0]).x))(f[0])
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ipm), atol=1e-3 * (1 + float(jnp.abs(g_ipm).max())))


_HYP_SOLVE = jax.jit(lambda H, f, C, d: qp.solve(H, f, C, d))
_HYP_DRAW = jax.jit(lambda k, spread, mix: qp.random_qp(k, 8, 24, box=mix > 0.5, spread=spread))


@hyp_settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 20.0), st.floats(0.0, 1.0), st.floats(-3.0, 3.0))
def test_kkt_holds_for_random_spd_problems(seed, spread, mix, log_scale):
    H, f, C, d = _HYP_DRAW(jax.random.PRNGKey(seed), spread, mix)
    scale = 10.0**log_scale  # objective scaling must not matter
    sol = _HYP_SOLVE(scale * H, scale * f, C, d)
    x, z = np.asarray(sol.x), np.asarray(sol.z)
    Hn, fn, Cn, dn = scale * np.asarray(H), scale * np.asarray(f), np.asarray(C), np.asarray(d)
    slack = dn - Cn @ x
    cscale = 1 + max(np.abs(fn).max(), np.abs(Hn @ x).max())
    assert int(sol.status) == qp.SOLVED
    assert slack.min() > -1e-9 * (1 + np.abs(dn).max()) and z.min() >= 0
    np.testing.assert_allclose(Hn @ x + fn + Cn.T @ z, 0.0, atol=1e-7 * cscale)
    assert np.max(np.abs(slack * z)) < 1e-8 * cscale
