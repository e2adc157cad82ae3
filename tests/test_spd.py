"""Tests of covg_jax.spd: matrix functions vs scipy, derivatives vs finite differences
(generic, identity, repeated and nearly repeated eigenvalues), clamping, predicates."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from hypothesis import given, settings, strategies as st

from covg_jax.control.spd import clamp_log_eigs, condition_number, eigh_sym, expm_sym, is_spd, logm_spd, sym

RNG = np.random.default_rng(0)


def rand_sym(n, scale=1.0, rng=RNG):
    A = rng.normal(size=(n, n)) * scale
    return 0.5 * (A + A.T)


def rand_orth(n, rng=RNG):
    q, r = np.linalg.qr(rng.normal(size=(n, n)))
    return q * np.sign(np.diag(r))


def with_eigs(eigs, rng=RNG):
    Q = rand_orth(len(eigs), rng)
    return Q @ np.diag(eigs) @ Q.T


def fd_dir(f, X, H, h=1e-6):
    """Central finite difference of f at X along H."""
    return (np.asarray(f(X + h * H)) - np.asarray(f(X - h * H))) / (2 * h)


def jvp(f, X, H):
    return np.asarray(jax.jvp(f, (jnp.asarray(X),), (jnp.asarray(H),))[1])


# --- values --------------------------------------------------------------------------------
def test_sym():
    A = RNG.normal(size=(5, 5))
    S = np.asarray(sym(A))
    np.testing.assert_allclose(S, S.T)
    np.testing.assert_allclose(S, 0.5 * (A + A.T))
    B = RNG.normal(size=(3, 4, 4))
    np.testing.assert_allclose(np.asarray(sym(B)), 0.5 * (B + B.transpose(0, 2, 1)))


@pytest.mark.parametrize("n", [1, 2, 4, 8])
def test_expm_matches_scipy(n):
    for scale in (0.1, 1.0, 3.0):
        L = rand_sym(n, scale)
        ref = sl.expm(L)
        np.testing.assert_allclose(np.asarray(expm_sym(L)), ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())


@pytest.mark.parametrize("n", [1, 2, 4, 8])
def test_logm_matches_scipy(n):
    P = sl.expm(rand_sym(n, 1.5))
    ref = np.real(sl.logm(P))
    np.testing.assert_allclose(np.asarray(logm_spd(P)), ref, atol=1e-10)
    np.testing.assert_allclose(np.asarray(expm_sym(logm_spd(P))), P, rtol=1e-10, atol=1e-12 * np.abs(P).max())


def test_identity_and_repeated_values():
    np.testing.assert_allclose(np.asarray(expm_sym(jnp.zeros((8, 8)))), np.eye(8), atol=1e-15)
    np.testing.assert_allclose(np.asarray(logm_spd(jnp.eye(8))), np.zeros((8, 8)), atol=1e-15)
    L = with_eigs([1.0, 1.0, 1.0, -2.0, -2.0, 0.5])
    np.testing.assert_allclose(np.asarray(expm_sym(L)), sl.expm(L), rtol=1e-12, atol=1e-13)


def test_symmetrises_input_and_output():
    A = RNG.normal(size=(6, 6))
    np.testing.assert_allclose(np.asarray(expm_sym(A)), sl.expm(0.5 * (A + A.T)), rtol=1e-11, atol=1e-12)
    P = np.asarray(expm_sym(A))
    assert np.array_equal(P, P.T)


def test_jit_and_vmap():
    Ls = np.stack([rand_sym(5) for _ in range(7)])
    out = np.asarray(jax.jit(jax.vmap(expm_sym))(Ls))
    for i in range(7):
        np.testing.assert_allclose(out[i], sl.expm(Ls[i]), rtol=1e-11, atol=1e-12)
    # batched leading dims work directly too
    np.testing.assert_allclose(np.asarray(expm_sym(Ls)), out, rtol=1e-13, atol=1e-13)
    Ps = out
    back = np.asarray(jax.jit(jax.vmap(logm_spd))(Ps))
    np.testing.assert_allclose(back, Ls, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**31 - 1), st.floats(0.01, 4.0))
def test_roundtrip_hypothesis(n, seed, scale):
    rng = np.random.default_rng(seed)
    L = rand_sym(n, scale, rng)
    P = np.asarray(expm_sym(L))
    assert bool(is_spd(P))
    # round-off in the small eigenvalues of P is ~eps * lambda_max: log error ~ eps * cond(P)
    tol = 1e-11 + 1e-14 * np.linalg.cond(P) * max(1.0, np.abs(L).max())
    np.testing.assert_allclose(np.asarray(logm_spd(P)), L, atol=tol)


# --- derivatives ------------------------------------------------------------------------------
CASES = {
    "generic": lambda: rand_sym(6),
    "zero (P = I)": lambda: np.zeros((6, 6)),
    "repeated": lambda: with_eigs([0.7, 0.7, 0.7, -1.0, -1.0, 2.0]),
    "nearly repeated": lambda: with_eigs([0.3, 0.3 + 1e-9, 0.3 + 2e-7, -0.5, -0.5 + 1e-12, 1.0]),
    "scaled identity": lambda: 2.5 * np.eye(6),
}


@pytest.mark.parametrize("case", list(CASES))
def test_expm_jvp_matches_fd_and_pade(case):
    L = CASES[case]()
    for _ in range(3):
        H = rand_sym(6)
        d = jvp(expm_sym, L, H)
        assert np.all(np.isfinite(d))
        np.testing.assert_allclose(d, fd_dir(lambda X: sl.expm(X), L, H), atol=1e-7 * max(1, np.abs(d).max()))
        # independent reference: autodiff of jax.scipy's Pade expm
        ref = jvp(jax.scipy.linalg.expm, L, H)
        np.testing.assert_allclose(d, ref, rtol=1e-9, atol=1e-11 * max(1, np.abs(d).max()))


def test_expm_derivative_at_zero_is_identity():
    H = rand_sym(8)
    np.testing.assert_allclose(jvp(expm_sym, np.zeros((8, 8)), H), H, atol=1e-15)
    # reverse mode: grad of <W, expm(L)> at L = 0 is sym(W)
    W = RNG.normal(size=(8, 8))
    g = np.asarray(jax.grad(lambda L: jnp.sum(W * expm_sym(L)))(jnp.zeros((8, 8))))
    np.testing.assert_allclose(g, 0.5 * (W + W.T), atol=1e-15)


@pytest.mark.parametrize("case", list(CASES))
def test_expm_grad_matches_fd(case):
    L = CASES[case]()
    W = RNG.normal(size=(6, 6))
    f = lambda X: jnp.sum(W * expm_sym(X)) + jnp.sum(expm_sym(X) @ expm_sym(X))
    g = np.asarray(jax.grad(f)(jnp.asarray(L)))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, g.T, atol=1e-12)
    for _ in range(3):
        H = rand_sym(6)
        fd = fd_dir(lambda X: float(f(jnp.asarray(X))), L, H)
        np.testing.assert_allclose(np.sum(g * H), fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("case", list(CASES))
def test_logm_jvp_matches_fd(case):
    P = sl.expm(CASES[case]())
    for _ in range(3):
        H = rand_sym(6)
        d = jvp(logm_spd, P, H)
        assert np.all(np.isfinite(d))
        fd = fd_dir(lambda X: np.real(sl.logm(X)), P, H, h=1e-6)
        np.testing.assert_allclose(d, fd, atol=1e-6 * max(1, np.abs(d).max()))


@pytest.mark.parametrize("case", list(CASES))
def test_dlog_inverts_dexp(case):
    L = CASES[case]()
    H = rand_sym(6)
    dP = jvp(expm_sym, L, H)
    back = np.asarray(jax.jvp(logm_spd, (expm_sym(L),), (jnp.asarray(dP),))[1])
    np.testing.assert_allclose(back, H, atol=1e-9)


def test_logm_grad_at_identity():
    W = RNG.normal(size=(5, 5))
    g = np.asarray(jax.grad(lambda P: jnp.sum(W * logm_spd(P)))(jnp.eye(5)))
    np.testing.assert_allclose(g, 0.5 * (W + W.T), atol=1e-14)


# --- clamping ---------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**31 - 1), st.floats(0.01, 50.0), st.floats(-5, 0), st.floats(0, 5))
def test_clamp_bounds_condition_number(n, seed, scale, lo, hi):
    L = rand_sym(n, scale, np.random.default_rng(seed))
    Lc = np.asarray(clamp_log_eigs(L, lo, hi))
    w = np.linalg.eigvalsh(Lc)
    assert w.min() >= lo - 1e-9 and w.max() <= hi + 1e-9
    P = expm_sym(Lc)
    assert bool(is_spd(P))
    assert float(condition_number(P)) <= np.exp(hi - lo) * (1 + 1e-9)


def test_clamp_is_identity_inside_bounds_and_clips_outside():
    L = with_eigs([-1.0, 0.0, 0.5, 2.0])
    np.testing.assert_allclose(np.asarray(clamp_log_eigs(L, -3.0, 3.0)), L, atol=1e-13)
    Q = rand_orth(4)
    L = Q @ np.diag([-10.0, 0.0, 0.5, 10.0]) @ Q.T
    np.testing.assert_allclose(np.asarray(clamp_log_eigs(L, -2.0, 3.0)), Q @ np.diag([-2.0, 0.0, 0.5, 3.0]) @ Q.T, atol=1e-12)


@pytest.mark.parametrize("eigs", [[-4.0, -1.0, 0.5, 0.5, 3.5], [0.0, 0.0, 0.0, 0.0, 0.0], [-5.0, -5.0, 1.0, 4.0, 4.0]])
def test_clamp_jvp_matches_fd(eigs):
    L = with_eigs(eigs)
    f = lambda X: clamp_log_eigs(X, -3.0, 3.0)
    for _ in range(3):
        H = rand_sym(5)
        d = jvp(f, L, H)
        assert np.all(np.isfinite(d))
        np.testing.assert_allclose(d, fd_dir(lambda X: np.asarray(f(X)), L, H), atol=1e-7)
    g = jax.grad(lambda X: jnp.sum(f(X) ** 2))(jnp.asarray(L))
    assert np.all(np.isfinite(np.asarray(g)))


# --- predicates ---------------------------------------------------------------------------------
def test_condition_number():
    P = sl.expm(rand_sym(6))
    np.testing.assert_allclose(float(condition_number(P)), np.linalg.cond(P), rtol=1e-9)
    assert float(condition_number(np.eye(3))) == pytest.approx(1.0)
    assert float(condition_number(np.diag([1.0, -4.0]))) == pytest.approx(4.0)
    assert np.isinf(float(condition_number(np.diag([1.0, 0.0]))))
    cs = jax.vmap(condition_number)(jnp.stack([jnp.eye(2), jnp.diag(jnp.array([1.0, 10.0]))]))
    np.testing.assert_allclose(np.asarray(cs), [1.0, 10.0])


def test_is_spd():
    P = sl.expm(rand_sym(5))
    assert bool(is_spd(P))
    assert not bool(is_spd(-P))
    assert not bool(is_spd(np.diag([1.0, 0.0])))
    assert not bool(is_spd(P + 1e-3 * np.triu(np.ones((5, 5)), 1)))  # non-symmetric
    Pn = P.copy()
    Pn[0, 0] = np.nan
    assert not bool(is_spd(Pn))
    assert bool(is_spd(np.eye(3), min_eig=0.5)) and not bool(is_spd(np.eye(3), min_eig=1.5))
    assert bool(jax.jit(is_spd)(jnp.eye(4)))


def test_eigh_sym():
    A = RNG.normal(size=(4, 4))
    w, V = eigh_sym(A)
    np.testing.assert_allclose(np.asarray(V @ jnp.diag(w) @ V.T), 0.5 * (A + A.T), atol=1e-13)


def test_float32():
    L = with_eigs([0.3, 0.3 + 3e-4, -1.0, 1.0]).astype(np.float32)
    H = rand_sym(4).astype(np.float32)
    P = expm_sym(L)
    assert P.dtype == jnp.float32
    d = jax.jvp(expm_sym, (jnp.asarray(L),), (jnp.asarray(H),))[1]
    assert d.dtype == jnp.float32
    ref = jvp(expm_sym, L.astype(np.float64), H.astype(np.float64))
    np.testing.assert_allclose(np.asarray(d), ref, rtol=1e-5, atol=1e-5)
    dl = jax.jvp(logm_spd, (P,), (jnp.asarray(H),))[1]
    refl = jvp(logm_spd, np.asarray(P, np.float64), H.astype(np.float64))
    np.testing.assert_allclose(np.asarray(dl), refl, rtol=1e-4, atol=1e-4)


def test_clamp_batched_equals_one_matrix_at_a_time():
    # the TD step clamps L_risk and L_safe in one batched call (one eigendecomposition)
    Ls = np.stack([rand_sym(6, 3.0), rand_sym(6, 0.5), with_eigs([-5.0, -1.0, 0.0, 0.0, 2.0, 6.0])])
    batched = np.asarray(clamp_log_eigs(Ls, -2.0, 3.0))
    for k in range(len(Ls)):
        np.testing.assert_allclose(batched[k], np.asarray(clamp_log_eigs(Ls[k], -2.0, 3.0)), atol=1e-13)
    H = np.stack([rand_sym(6) for _ in Ls])
    d = jvp(lambda X: clamp_log_eigs(X, -2.0, 3.0), Ls, H)
    for k in range(len(Ls)):
        np.testing.assert_allclose(d[k], jvp(lambda X: clamp_log_eigs(X, -2.0, 3.0), Ls[k], H[k]), atol=1e-12)
