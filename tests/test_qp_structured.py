"""The dual active-set QP backend (covg_jax.qp_active_set, ``backend="active_set"``): agreement with
Clarabel in float64 and float32, status codes, implicit-KKT gradients against central differences,
vmap / lax.map, the bulk start, the host-callback peers (daqp, osqp).

The fast tests use QPs with the structure of the assembled CoVG-MPC QP (``mpc_like_qp``: n = 5 H
variables [U; sigma], input box, banded rate rows, dense soft FOV rows with slack, cumulative angle
and corridor rows, sigma >= 0, disabled rows; H block diagonal with uncoupled slacks) built in NumPy,
so that no controller has to compile; the slow ones use QPs recorded in closed-loop episodes
(`covg_jax.qp_collect`, 1000 per dtype).
"""

import functools

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from covg_jax.solvers import qp, qp_active_set

AS = qp.QPSettings(backend="active_set")


def mpc_like_qp(rng, Hh=10, disabled=0.2):
    """A random QP shaped like the CoVG-MPC QP (see module docstring). Returns (H, f, C, d)."""
    nU, n = 4 * Hh, 5 * Hh
    dt = 0.05
    umax = np.tile([0.6, 1.0, 0.8, 0.8], Hh)
    umin = np.tile([0.0, -1.0, -0.8, -0.8], Hh)
    du = np.tile([0.5, 2.0, 2.0, 2.0], Hh) * dt
    u_last = rng.uniform(umin[:4], umax[:4])
    # Hessian of U: tracking G^T W G (G lower block-triangular, the T_s structure), effort, rate
    G = np.zeros((8 * Hh, nU))
    for i in range(Hh):
        G[8 * i:8 * i + 8, :4 * (i + 1)] = rng.normal(size=(8, 4 * (i + 1))) * 0.3
    D = np.eye(nU) - np.eye(nU, k=-4)
    Q = G.T @ G + np.diag(np.tile([0.05, 0.05, 0.02, 0.02], Hh)) + D.T @ (np.tile([0.5, 0.5, 0.2, 0.2], Hh)[:, None] * D)
    wq, wl = 10.0, 500.0
    H = np.zeros((n, n))
    H[:nU, :nU] = 2 * Q
    H[nU:, nU:] = 2 * wq * np.eye(Hh)
    u_goal = rng.normal(size=nU) * np.tile([1.0, 1.5, 1.5, 1.5], Hh)
    f = np.concatenate([-2 * Q @ u_goal, np.full(Hh, 2 * wl)])
    d0 = np.zeros(nU)
    d0[:4] = u_last
    Z = np.zeros((nU, Hh))
    rows = [(np.hstack([np.eye(nU), Z]), umax), (np.hstack([-np.eye(nU), Z]), -umin),
            (np.hstack([D, Z]), du + d0), (np.hstack([-D, Z]), du - d0)]
    # FOV rows: s_i(U) = s_off_i + T_i U within [smin, smax] +- sigma_i, T_i = blocks j < i
    sig8 = np.zeros((8 * Hh, Hh))
    T = np.zeros((8 * Hh, nU))
    for i in range(Hh):
        T[8 * i:8 * i + 8, :4 * i] = rng.normal(size=(8, 4 * i)) * 0.4
        sig8[8 * i:8 * i + 8, i] = 1.0
    s_off = rng.uniform(-1.2, 1.2, size=8 * Hh)
    on = rng.uniform(size=8 * Hh) > disabled
    up = np.where(on[:, None], np.hstack([T, -sig8]), 0.0)
    lo = np.where(on[:, None], np.hstack([-T, -sig8]), 0.0)
    rows += [(up, np.where(on, 1.0 - s_off, 1.0)), (lo, np.where(on, s_off + 1.0, 1.0))]
    # gimbal angles: dt * cumulative rates within +- limit + sigma_i
    low = np.tril(np.ones((Hh, Hh)))
    for c in (2, 3):
        E = np.zeros((Hh, nU))
        E[np.arange(Hh), 4 * np.arange(Hh) + c] = 1.0
        Ta = dt * low @ E
        ang = rng.uniform(-1.0, 1.0)
        rows += [(np.hstack([Ta, -np.eye(Hh)]), np.full(Hh, 1.2 - ang)), (np.hstack([-Ta, -np.eye(Hh)]), np.full(Hh, 1.2 + ang))]
    # corridor: distance and speed below the free distance m_c (+ sigma)
    Ev = np.zeros((Hh, nU))
    Ev[np.arange(Hh), 4 * np.arange(Hh)] = 1.0
    m_c = rng.uniform(0.0, 1.0)
    rows += [(np.hstack([dt * low @ Ev, -np.eye(Hh)]), np.full(Hh, m_c)), (np.hstack([Ev, -np.eye(Hh)]), np.full(Hh, np.sqrt(m_c)))]
    rows.append((np.hstack([np.zeros((Hh, nU)), -np.eye(Hh)]), np.zeros(Hh)))
    C = np.vstack([r[0] for r in rows])
    d = np.concatenate([r[1] for r in rows])
    return H, f, C, d


@functools.lru_cache(maxsize=None)
def structured_batch(count=64, seed=0):
    rng = np.random.default_rng(seed)
    probs = [mpc_like_qp(rng) for _ in range(count)]
    return tuple(np.stack([p[k] for p in probs]) for k in range(4))


def clarabel_solve(H, f, C, d):
    """Clarabel at tight tolerances (float64, copies of the data)."""
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-11
    H, f, C, d = (np.array(a, np.float64) for a in (H, f, C, d))
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(H)), f, sp.csc_matrix(C), d, [clarabel.NonnegativeConeT(len(d))], st).solve()
    return np.asarray(sol.x), str(sol.status)


def objective(H, f, x):
    return 0.5 * np.einsum("...i,...ij,...j->...", x, H, x) + np.einsum("...i,...i->...", f, x)


def compare_to_clarabel(H, f, C, d, dtype, vsolve):
    """(solutions, max rel. error in x, max rel. objective gap, max normalised violation) of
    ``vsolve`` against Clarabel on the same data (cast to ``dtype`` first; the reference solves
    that data in float64)."""
    Hd, fd, Cd, dd = (np.asarray(a, dtype) for a in (H, f, C, d))
    sol = vsolve(Hd, fd, Cd, dd)
    sol = jax.tree_util.tree_map(lambda a: a[:len(Hd)], sol)
    x = np.asarray(sol.x, np.float64)
    H64, f64, C64, d64 = (np.asarray(a, np.float64) for a in (Hd, fd, Cd, dd))
    errs, gaps = [], []
    for i in range(len(H64)):
        xr, status = clarabel_solve(H64[i], f64[i], C64[i], d64[i])
        assert status in ("Solved", "AlmostSolved"), status
        errs.append(np.max(np.abs(x[i] - xr)) / (1.0 + np.max(np.abs(xr))))
        gaps.append(abs(objective(H64[i], f64[i], x[i]) - objective(H64[i], f64[i], xr)) / (1.0 + abs(objective(H64[i], f64[i], xr))))
    rn = np.linalg.norm(C64, axis=2)
    viol = np.max((np.einsum("bmn,bn->bm", C64, x) - d64) / np.where(rn > 0, rn, 1.0))
    return sol, max(errs), max(gaps), viol


# ----------------------------------------------------------------------------------------------
# fast tests (few distinct compilations: one batch shape, B problems, per dtype)

B = 48
_vsolve = jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=AS)))
_solve = jax.jit(lambda *a: qp.solve(*a, settings=AS))


def test_structured_qps_match_clarabel_float64():
    H, f, C, d = structured_batch(B)
    assert C.shape[1:] == (390, 50)
    sol, err, gap, viol = compare_to_clarabel(H, f, C, d, np.float64, _vsolve)
    assert np.all(np.asarray(sol.status) == qp.SOLVED), np.bincount(np.asarray(sol.status))
    assert err < 1e-6 and gap < 1e-9 and viol < 1e-9, (err, gap, viol)
    x, z, s = (np.asarray(a) for a in (sol.x, sol.z, sol.s))
    active = s == 0
    assert active.sum(axis=1).mean() > 10  # the problems do exercise the working set
    for i in range(B):
        # KKT with the exact active set: stationarity, z = 0 off the working set, rows in it active
        np.testing.assert_allclose(H[i] @ x[i] + f[i] + C[i].T @ z[i], 0.0, atol=1e-9 * (1 + np.abs(f[i]).max()))
        assert np.all(z[i][~active[i]] == 0) and np.all(z[i] >= 0)
        np.testing.assert_allclose((C[i] @ x[i] - d[i])[active[i]], 0.0, atol=1e-10)


def test_structured_qps_match_clarabel_float32():
    H, f, C, d = structured_batch(B)
    sol, err, gap, viol = compare_to_clarabel(H, f, C, d, np.float32, _vsolve)
    assert sol.x.dtype == jnp.float32
    assert np.all(np.asarray(sol.status) == qp.SOLVED), np.bincount(np.asarray(sol.status))
    assert gap < 1e-4 and err < 1e-3 and viol < 1e-4, (err, gap, viol)


def test_random_dense_qps_match_clarabel():
    # generic dense QPs of the same shape (50 x 390, box rows and random unit rows)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    H, f, C, d = (np.asarray(a) for a in jax.vmap(lambda k: qp.random_qp(k, 50, 390))(keys))
    full = _vsolve(H, f, C, d)
    sol, err, gap, viol = compare_to_clarabel(H[:12], f[:12], C[:12], d[:12], np.float64, lambda *a: full)
    assert np.all(np.asarray(sol.status) == qp.SOLVED)
    assert err < 1e-7 and viol < 1e-10, (err, viol)


def test_status_codes_and_batches_with_failures():
    H, f = jnp.eye(2), jnp.zeros(2)
    C = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    # x0 <= -1 and x0 >= 1: infeasible, detected by the dual step (no blocking row) -> finite x
    sol = _solve(H, f, C, jnp.array([-1.0, -1.0]))
    assert int(sol.status) == qp.INFEASIBLE and bool(jnp.all(jnp.isfinite(sol.x)))
    # a general (non-bound) infeasible pair
    sol = _solve(H, f, jnp.array([[1.0, 1.0], [-1.0, -1.0]]), jnp.array([-1.0, -1.0]))
    assert int(sol.status) == qp.INFEASIBLE and bool(jnp.all(jnp.isfinite(sol.x)))
    for bad in (f.at[0].set(jnp.nan), f.at[1].set(jnp.inf)):
        assert int(_solve(H, bad, C, jnp.array([1.0, 1.0])).status) == qp.NONFINITE
    assert int(_solve(H, f, C.at[0, 1].set(jnp.nan), jnp.array([1.0, 1.0])).status) == qp.NONFINITE
    # rows with d = +inf are absent
    sol = _solve(H, jnp.array([-3.0, 0.0]), C, jnp.array([jnp.inf, 1.0]))
    assert int(sol.status) == qp.SOLVED and np.allclose(sol.x, [3.0, 0.0])
    # in a batch, an infeasible and a non-finite problem leave the others untouched
    Hs, fs, Cs, ds = (np.array(a) for a in structured_batch(B))
    Cs[1] = 0.0
    Cs[1, 0, 0], Cs[1, 1, 0] = 1.0, -1.0
    ds[1, :2] = -1.0
    fs[2, 0] = np.nan
    sb = _vsolve(Hs, fs, Cs, ds)
    ref = _vsolve(*structured_batch(B))
    assert list(np.asarray(sb.status)[:3]) == [qp.SOLVED, qp.INFEASIBLE, qp.NONFINITE]
    np.testing.assert_array_equal(np.asarray(sb.x)[3:], np.asarray(ref.x)[3:])
    # a cap of 3 working-set changes on a QP that needs more: not SOLVED, still finite
    assert int(ref.iterations[0]) > 3
    capped = jax.jit(lambda *a: qp.solve(*a, settings=AS.replace(active_set_max_iter=3)))(*(a[0] for a in structured_batch(B)))
    assert int(capped.status) != qp.SOLVED and int(capped.iterations) == 3 and bool(jnp.all(jnp.isfinite(capped.x)))
    assert qp_active_set.max_iterations(50, 390) == 220


def _fd_check(loss, args, rng, value=None, h=1e-6, rtol=1e-4):
    """Reverse-mode gradient of ``loss`` against central differences along random directions
    (symmetric for H, on the nonzero pattern for C); ``value`` evaluates the loss for the
    differences (default: ``jax.jit(loss)``)."""
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
    lj = value or jax.jit(loss)
    for k in range(4):
        direction = rng.normal(size=args[k].shape)
        if k == 0:
            direction = direction + direction.T
        if k == 2:
            direction = direction * (np.asarray(args[2]) != 0)
        plus, minus = list(args), list(args)
        plus[k] = args[k] + h * direction
        minus[k] = args[k] - h * direction
        fd = (float(lj(*plus)) - float(lj(*minus))) / (2 * h)
        an = float(jnp.sum(grads[k] * direction))
        assert abs(an - fd) <= rtol * max(abs(fd), 1e-3), (k, an, fd)


def test_gradients_match_central_differences():
    rng = np.random.default_rng(1)
    H, f, C, d = (jnp.asarray(a) for a in mpc_like_qp(np.random.default_rng(5)))
    sol = _solve(H, f, C, d)
    # a non-degenerate solution (strictly positive duals on W, strictly positive slacks elsewhere),
    # so that the active set does not change within the difference step
    act = np.asarray(sol.s) == 0
    assert np.min(np.asarray(sol.z)[act]) > 1e-6 and np.min(np.asarray(sol.s)[~act]) > 1e-6
    w = jnp.asarray(rng.normal(size=50))

    def of(out):
        return w @ out.x + 0.1 * jnp.sum(out.x ** 2) + 1e-3 * jnp.sum(out.z)

    _fd_check(lambda *a: of(qp.solve(*a, AS)), (H, f, C, d), rng, value=lambda *a: of(_solve(*a)))


def test_vmap_lax_map_single_and_cold_start_agree():
    H, f, C, d = (jnp.asarray(a) for a in structured_batch(B))
    vm = _vsolve(H, f, C, d)
    mp = jax.jit(lambda *a: qp.solve_batched(*a, settings=AS, batch_size=8).x)(H, f, C, d)
    np.testing.assert_allclose(np.asarray(mp), np.asarray(vm.x), rtol=0, atol=1e-12)
    cold = jax.jit(lambda *a: qp_active_set.forward(*a, bulk=False))
    for i in range(3):
        one = _solve(H[i], f[i], C[i], d[i])
        np.testing.assert_allclose(np.asarray(one.x), np.asarray(vm.x[i]), rtol=0, atol=1e-12)
        assert int(one.iterations) == int(vm.iterations[i])
        # without the bulk start (sigma >= 0 rows one by one): same solution, more iterations
        xc, _, zc, itc = cold(H[i], f[i], C[i], d[i])
        np.testing.assert_allclose(np.asarray(xc), np.asarray(vm.x[i]), atol=1e-10)
        np.testing.assert_allclose(np.asarray(zc), np.asarray(vm.z[i]), atol=1e-7)
        assert int(itc) > int(vm.iterations[i])


def test_inverse_variants():
    H = jnp.asarray(structured_batch(B)[0][0])
    for ls in ("chol_jnp", "lu"):
        np.testing.assert_allclose(np.asarray(qp_active_set.inverse(H, ls) @ H), np.eye(50), atol=1e-10)
    Hodd = H[:49, :49]
    np.testing.assert_allclose(np.asarray(qp_active_set.inv_gauss_jordan(Hodd) @ Hodd), np.eye(49), atol=1e-10)
    with pytest.raises(ValueError):
        qp_active_set.inverse(H, "nope")
    # the uncoupled slack tail (QPSettings.diagonal_tail, what the MPC declares): the same inverse,
    # and a broken promise gives NaN (status NONFINITE), never a wrong inverse
    np.testing.assert_allclose(np.asarray(qp_active_set.inverse_with_diagonal_tail(H, "chol_jnp", 10)),
                               np.asarray(qp_active_set.inverse(H, "chol_jnp")), rtol=1e-12, atol=1e-14)
    coupled = H.at[3, 45].set(0.1).at[45, 3].set(0.1)
    assert np.all(np.isnan(np.asarray(qp_active_set.inverse_with_diagonal_tail(coupled, "chol_jnp", 10))))
    with pytest.raises(ValueError, match="diagonal_tail 51"):
        qp_active_set.inverse_with_diagonal_tail(H, "chol_jnp", 51)


def test_diagonal_tail_solves_equal_dense_and_refuse_a_coupled_tail():
    H, f, C, d = (np.asarray(a) for a in structured_batch(8))
    tail = jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=AS.replace(diagonal_tail=10))))
    dense, ours = _vsolve(H, f, C, d), tail(H, f, C, d)
    assert np.all(np.asarray(ours.status) == qp.SOLVED)
    np.testing.assert_allclose(np.asarray(ours.x), np.asarray(dense.x), rtol=1e-10, atol=1e-10)
    Hc = H.copy()
    Hc[:, 2, 47] = Hc[:, 47, 2] = 0.05
    assert np.all(np.asarray(tail(Hc, f, C, d).status) == qp.NONFINITE)


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_host_callback_backends_agree(backend):
    pytest.importorskip(backend)
    H, f, C, d = (np.asarray(a[:4]) for a in structured_batch(B))
    sol = jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=qp.QPSettings(backend=backend))))(H, f, C, d)
    ref = _vsolve(*structured_batch(B))
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x)[:4], atol=1e-6)
    assert np.all(np.asarray(sol.status) <= qp.MAX_ITER)


def test_config_accepts_backend():
    from covg_jax.control import controller as ctl
    from covg_jax.config import replace, resolve_config

    cfg = replace(resolve_config("paper_sim"), **{"controller.qp.backend": "active_set"})
    assert ctl.qp_settings(cfg, jnp.float32).backend == "active_set"


# ----------------------------------------------------------------------------------------------
# slow: QPs recorded in closed-loop episodes


@functools.lru_cache(maxsize=None)
def closed_loop_batch(dtype_name):
    from covg_jax.config import resolve_config
    from covg_jax.studies.qp_collect import closed_loop_qps

    return closed_loop_qps(resolve_config("paper_sim"), scenes=50, steps=200, every=10, seed=11, dtype=getattr(jnp, dtype_name))


@pytest.mark.slow
@pytest.mark.parametrize("dtype_name", ["float64", "float32"])
def test_closed_loop_qps_against_clarabel(dtype_name):
    H, f, C, d, warm = closed_loop_batch(dtype_name)
    assert len(H) == 1000 and H.dtype == np.dtype(dtype_name)
    sol, err, gap, viol = compare_to_clarabel(H, f, C, d, np.dtype(dtype_name), jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=AS))))
    status = np.asarray(sol.status)
    assert np.all(status == qp.SOLVED), np.bincount(status)  # 0 unexpected statuses
    if dtype_name == "float64":
        assert err <= 1e-4 and gap <= 1e-9, (err, gap)
    else:
        assert gap <= 1e-4, gap
    assert viol < (1e-9 if dtype_name == "float64" else 1e-4), viol


@pytest.mark.slow
def test_gradients_on_closed_loop_qps():
    H, f, C, d, _ = closed_loop_batch("float64")
    rng = np.random.default_rng(2)
    checked = 0
    solve = jax.jit(lambda *a: qp.solve(*a, settings=AS))
    for i in rng.permutation(len(H)):
        args = tuple(jnp.asarray(a[i]) for a in (H, f, C, d))
        sol = solve(*args)
        act = np.asarray(sol.s) == 0
        if np.min(np.asarray(sol.z)[act], initial=1.0) < 1e-6 or np.min(np.asarray(sol.s)[~act]) < 1e-5:
            continue  # degenerate: the derivative is one-sided there
        w = jnp.asarray(rng.normal(size=H.shape[1]))
        _fd_check(lambda H, f, C, d, w=w: w @ qp.solve(H, f, C, d, AS).x, args, rng, value=lambda *a, w=w: w @ solve(*a).x)
        checked += 1
        if checked == 4:
            break
    assert checked == 4
