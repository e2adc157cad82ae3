"""The QP wrapper (qp.py) on its own: agreement with Clarabel, KKT, gradients, float32, statuses."""

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from hypothesis import given, settings, strategies as st

from covg_jax.solvers import qp

TIGHT = qp.QPSettings(max_iter=45, tol=1e-13)


def reference(H, f, C, d):
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(np.array(H))), np.array(f), sp.csc_matrix(np.array(C)), np.array(d),
                                 [clarabel.NonnegativeConeT(len(d))], s).solve()
    return np.asarray(sol.x)


def test_random_qps_agree_with_clarabel_and_satisfy_rows():
    keys = jax.random.split(jax.random.PRNGKey(0), 200)
    H, f, C, d = jax.vmap(lambda k: qp.random_qp(k, 30, 150))(keys)
    sols = jax.jit(jax.vmap(lambda *a: qp.solve(*a, settings=qp.QPSettings(max_iter=30, tol=1e-11))))(H, f, C, d)
    x = np.asarray(sols.x)
    assert np.all(np.asarray(sols.status) == qp.SOLVED)
    assert np.max(np.einsum("bmn,bn->bm", np.asarray(C), x) - np.asarray(d)) < 1e-8
    active = np.sum(np.abs(np.einsum("bmn,bn->bm", np.asarray(C), x) - np.asarray(d)) < 1e-6, axis=1)
    assert active.mean() > 3  # the problems do have active rows
    for i in range(200):
        xr = reference(H[i], f[i], C[i], d[i])
        np.testing.assert_allclose(x[i], xr, atol=1e-6 * (1 + np.abs(xr).max()))


def test_gradients_match_central_differences():
    H, f, C, d = qp.random_qp(jax.random.PRNGKey(3), 12, 40)
    w = jax.random.normal(jax.random.PRNGKey(4), (12,))
    def loss(H, f, C, d):
        x = qp.solve(H, f, C, d, TIGHT).x
        return w @ x + 0.1 * jnp.sum(x**2)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(H, f, C, d)
    loss = jax.jit(loss)
    rng = np.random.default_rng(0)
    for arg in range(4):
        base = [H, f, C, d]
        direction = jnp.asarray(rng.normal(size=base[arg].shape))
        if arg == 0:
            direction = direction + direction.T
        h = 1e-6
        plus = list(base)
        minus = list(base)
        plus[arg] = base[arg] + h * direction
        minus[arg] = base[arg] - h * direction
        fd = (loss(*plus) - loss(*minus)) / (2 * h)
        an = jnp.sum(grads[arg] * direction)
        np.testing.assert_allclose(an, fd, rtol=1e-4, atol=1e-7)


def test_float32_is_finite_and_close():
    H, f, C, d = qp.random_qp(jax.random.PRNGKey(5), 20, 80)
    x64 = jax.jit(lambda *a: qp.solve(*a, settings=qp.QPSettings(max_iter=30, tol=1e-11)).x)(H, f, C, d)
    s32 = jax.jit(lambda *a: qp.solve(*a, settings=qp.QPSettings(max_iter=30, tol=1e-5)))(*(a.astype(jnp.float32) for a in (H, f, C, d)))
    assert s32.x.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(s32.x)))
    np.testing.assert_allclose(np.asarray(s32.x), np.asarray(x64), atol=2e-3 * (1 + float(jnp.abs(x64).max())))


def test_infeasible_and_nonfinite_are_reported_not_nan():
    # x <= -1 and -x <= -1 (x >= 1): infeasible
    H, f = jnp.eye(2), jnp.zeros(2)
    C = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    d = jnp.array([-1.0, -1.0])
    solve = jax.jit(qp.solve)
    sol = solve(H, f, C, d)
    assert int(sol.status) == qp.INFEASIBLE and bool(jnp.all(jnp.isfinite(sol.x)))
    bad = solve(H, f.at[0].set(jnp.nan), C, jnp.array([1.0, 1.0]))
    assert int(bad.status) == qp.NONFINITE
    assert qp.status_name(qp.INFEASIBLE) == "infeasible"


_KKT_SOLVE = jax.jit(lambda H, f, C, d: qp.solve(H, f, C, d, qp.QPSettings(max_iter=40, tol=1e-12)))
_KKT_DRAW = jax.jit(lambda k, spread: qp.random_qp(k, 8, 24, box=False, spread=spread))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 30.0))
def test_kkt_conditions_hold(seed, spread):
    H, f, C, d = _KKT_DRAW(jax.random.PRNGKey(seed), spread)
    sol = _KKT_SOLVE(H, f, C, d)
    x, z = np.asarray(sol.x), np.asarray(sol.z)
    slack = np.asarray(d) - np.asarray(C) @ x
    scale = 1 + np.abs(np.asarray(f)).max()
    assert slack.min() > -1e-8 and z.min() >= 0
    np.testing.assert_allclose(np.asarray(H) @ x + np.asarray(f) + np.asarray(C).T @ z, 0.0, atol=1e-7 * scale)
    assert np.max(np.abs(slack * z)) < 1e-7 * scale
