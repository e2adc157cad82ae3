"""Tests of covg_jax.adp: margins (eq. 43), RBF risk factor (eq. 44), critic (eq. 45-46),
TD error (eq. 47) and the log-Euclidean TD update with its safeguards."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.linalg as sl
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from covg_jax.control.adp import CriticParams, RBFParams, TDSettings, Transition, critic_from_matrices, default_rbf_params, init_critic, log_eig_condition_bound, margins, p_risk, p_safe, p_track, project_critic, risk_factor, td_error, td_loss, td_update, value
from covg_jax.control.spd import condition_number, is_spd

RNG = np.random.default_rng(1)
W, H, B = 640.0, 480.0, 100.0
U_MIN = np.array([-0.5, -1.0, -1.0, -1.0])
U_MAX = np.array([1.0, 1.0, 1.0, 1.0])


def rand_sym(n, scale=1.0, rng=RNG):
    A = rng.normal(size=(n, n)) * scale
    return 0.5 * (A + A.T)


def m_of(s=((320.0, 240.0),), A_g=np.eye(4), u=0.5 * (U_MIN + U_MAX), u_min=U_MIN, u_max=U_MAX, d_min=5.0, d_scale=2.0):
    return np.asarray(margins(np.asarray(s), W, H, B, np.asarray(A_g), u, u_min, u_max, d_min, d_scale))


# --- eq. 43: margins -------------------------------------------------------------------------------
def test_margins_hand_made():
    s = [[50.0, 100.0], [600.0, 400.0]]  # worst: 640 - 600 = 40 px from the right edge
    A_g = np.array([[2.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # sigma = (2, 1)
    u = np.array([1.5, -1.0])
    u_min, u_max = np.array([0.0, -2.0]), np.array([2.0, 0.0])  # mid (1, -1), half (1, 1)
    m = m_of(s, A_g, u, u_min, u_max, d_min=0.3, d_scale=1.2)
    np.testing.assert_allclose(m, [0.4, 0.5, 0.5, 0.25], atol=1e-12)
    # flat interleaved feature vector gives the same m_fov
    m2 = m_of(np.asarray(s).reshape(-1), A_g, u, u_min, u_max, 0.3, 1.2)
    np.testing.assert_allclose(m2, m)


def test_margins_limits():
    np.testing.assert_allclose(m_of(), [1.0, 1.0, 1.0, 1.0])  # centre pixel, I, mid input, far
    assert m_of(s=[[-10.0, 240.0]])[0] == 0.0  # outside the image
    assert m_of(s=[[0.0, 240.0]])[0] == 0.0  # on the edge
    assert m_of(s=[[320.0, 470.0]])[0] == pytest.approx(0.1)  # 10 px from the bottom
    assert m_of(s=[[np.nan, 240.0]])[0] == 0.0  # lost feature
    assert m_of(A_g=np.zeros((4, 4)))[1] == 0.0
    assert m_of(A_g=np.diag([1.0, 1.0, 1.0, 0.0]))[1] == 0.0  # rank deficient
    assert m_of(A_g=np.diag([10.0, 1.0, 5.0, 2.0]))[1] == pytest.approx(0.1)
    assert m_of(u=U_MAX)[2] == 0.0
    assert m_of(u=2 * U_MAX)[2] == 0.0
    assert m_of(u=np.array([0.25, 0.5, 0.0, 0.0]))[2] == pytest.approx(0.5)
    assert m_of(d_min=np.nan)[3] == 1.0  # no lidar return
    assert m_of(d_min=np.inf)[3] == 1.0  # no lidar return
    assert m_of(d_min=-np.inf)[3] == 0.0
    assert m_of(d_min=-1.0)[3] == 0.0
    assert m_of(d_min=0.5)[3] == pytest.approx(0.25)


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(np.float64, (4, 2), elements=st.floats(-1e4, 1e4)),
    hnp.arrays(np.float64, (8, 4), elements=st.floats(-1e6, 1e6)),
    hnp.arrays(np.float64, (4,), elements=st.floats(-1e3, 1e3)),
    st.one_of(st.floats(-1e3, 1e3), st.just(np.nan), st.just(np.inf), st.just(-np.inf)),
    st.floats(1e-3, 1e3),
    st.floats(1e-3, 1e3),
)
def test_margins_in_unit_cube(s, A_g, u, d_min, d_scale, border):
    m = np.asarray(_margins_jit(s, border, A_g, u, d_min, d_scale))
    assert m.shape == (4,)
    assert np.all(np.isfinite(m)) and np.all(m >= 0.0) and np.all(m <= 1.0)


_margins_jit = jax.jit(lambda s, b, A, u, d, ds: margins(s, W, H, b, A, u, U_MIN, U_MAX, d, ds))


def test_margins_vmap_and_grad():
    S = RNG.uniform(50, 400, size=(5, 4, 2))
    A = RNG.normal(size=(5, 8, 4))
    us = RNG.uniform(-0.4, 0.4, size=(5, 4))
    d = RNG.uniform(0.1, 3.0, size=(5,))
    ms = jax.vmap(lambda s, a, u, dd: margins(s, W, H, B, a, u, U_MIN, U_MAX, dd, 2.0))(S, A, us, d)
    assert ms.shape == (5, 4)
    g = jax.grad(lambda s: jnp.sum(margins(s, W, H, B, A[0], us[0], U_MIN, U_MAX, d[0], 2.0)))(jnp.asarray(S[0]))
    assert np.all(np.isfinite(np.asarray(g)))


# --- eq. 44: risk factor ------------------------------------------------------------------------------
def test_risk_factor_formula():
    p = RBFParams(
        centres=jnp.asarray(RNG.uniform(size=(5, 4))),
        log_widths=jnp.asarray(RNG.normal(size=5) * 0.3),
        weights=jnp.asarray(RNG.normal(size=5)),
        bias=jnp.asarray(0.3),
    )
    m = RNG.uniform(size=4)
    beta = np.exp(np.asarray(p.log_widths))
    phi = np.exp(-np.sum((m - np.asarray(p.centres)) ** 2, -1) / (2 * beta**2))
    ref = 1 / (1 + np.exp(-(0.3 + np.asarray(p.weights) @ phi)))
    assert float(risk_factor(p, m)) == pytest.approx(ref, rel=1e-12)
    g = jax.grad(lambda q: risk_factor(q, m))(p)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(g))


@pytest.mark.parametrize("nc", [16, 81, 256])
def test_default_rbf_kappa_to_zero_near_obstacles(nc):
    p = default_rbf_params(nc)
    kap = jax.jit(jax.vmap(lambda m: risk_factor(p, m)))
    assert float(risk_factor(p, jnp.ones(4))) > 0.95  # all margins safe
    mo = np.linspace(1.0, 0.0, 51)
    rng = np.random.default_rng(nc)
    others = np.vstack([np.ones((1, 3)), rng.uniform(size=(50, 3))])
    for o in others:
        k = np.asarray(kap(np.concatenate([np.tile(o, (51, 1)), mo[:, None]], 1)))
        assert np.all((k > 0) & (k < 1))
        assert np.all(np.diff(k) <= 1e-4)  # kappa decreases (to round-off) as m_obs -> 0
        assert k[-1] < 0.01  # at the obstacle
    k_full = np.asarray(kap(np.concatenate([np.ones((51, 3)), mo[:, None]], 1)))
    assert k_full[0] > 0.95 and k_full[-1] < 0.01
    # an image-border violation is high risk too
    assert float(risk_factor(p, jnp.array([0.0, 1.0, 1.0, 1.0]))) < 0.01


def test_default_rbf_rejects_bad_sizes():
    with pytest.raises(ValueError):
        default_rbf_params(20)
    assert default_rbf_params(16).centres.shape == (16, 4)


# --- eq. 45-47: critic ---------------------------------------------------------------------------------
def test_critic_roundtrip_and_blend():
    Pr, Ps = sl.expm(rand_sym(8)), sl.expm(rand_sym(8))
    c = critic_from_matrices(Pr, Ps)
    np.testing.assert_allclose(np.asarray(p_risk(c)), Pr, rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(np.asarray(p_safe(c)), Ps, rtol=1e-10, atol=1e-11)
    for k in (0.0, 0.3, 1.0):
        np.testing.assert_allclose(np.asarray(p_track(c, k)), (1 - k) * Pr + k * Ps, rtol=1e-10, atol=1e-11)
    e = RNG.normal(size=8)
    assert float(value(c, e, 0.3)) == pytest.approx(e @ (0.7 * Pr + 0.3 * Ps) @ e, rel=1e-10)
    en = RNG.normal(size=8)
    ref = 2.0 + 0.9 * en @ (0.4 * Pr + 0.6 * Ps) @ en - e @ (0.7 * Pr + 0.3 * Ps) @ e
    assert float(td_error(c, e, 0.3, 2.0, en, 0.6, 0.9)) == pytest.approx(ref, rel=1e-10)
    c0 = init_critic(8, scale=2.0)
    np.testing.assert_allclose(np.asarray(p_track(c0, 0.5)), 2.0 * np.eye(8), atol=1e-14)


def test_gradients_at_identity_match_fd():
    """(e): at L = 0 (P = I, repeated eigenvalues) gradients are finite and match FD."""
    c = init_critic(8)
    e = RNG.normal(size=8)
    kappa = 0.3
    g = jax.grad(value)(c, e, kappa)
    np.testing.assert_allclose(np.asarray(g.L_risk), (1 - kappa) * np.outer(e, e), atol=1e-14)
    np.testing.assert_allclose(np.asarray(g.L_safe), kappa * np.outer(e, e), atol=1e-14)
    h = 1e-6
    for _ in range(3):
        Hr, Hs = rand_sym(8), rand_sym(8)
        f = lambda t: float(value(CriticParams(t * Hr, t * Hs), e, kappa))
        fd = (f(h) - f(-h)) / (2 * h)
        np.testing.assert_allclose(np.sum(g.L_risk * Hr) + np.sum(g.L_safe * Hs), fd, rtol=1e-7)
        # forward mode through p_track
        dP = jax.jvp(lambda a, b: p_track(CriticParams(a, b), kappa), (c.L_risk, c.L_safe), (jnp.asarray(Hr), jnp.asarray(Hs)))[1]
        fdP = (np.asarray(p_track(CriticParams(h * Hr, h * Hs), kappa)) - np.asarray(p_track(CriticParams(-h * Hr, -h * Hs), kappa))) / (2 * h)
        np.testing.assert_allclose(np.asarray(dP), fdP, atol=1e-8)
        np.testing.assert_allclose(np.asarray(dP), (1 - kappa) * Hr + kappa * Hs, atol=1e-14)
    # also at a repeated-eigenvalue, non-identity point
    Q, _ = np.linalg.qr(RNG.normal(size=(8, 8)))
    Lrep = Q @ np.diag([1.0, 1.0, 1.0, 0.0, 0.0, -1.0, -1.0, 2.0]) @ Q.T
    c2 = CriticParams(jnp.asarray(Lrep), jnp.zeros((8, 8)))
    g2 = jax.grad(value)(c2, e, kappa)
    Hr = rand_sym(8)
    f = lambda t: float(value(CriticParams(Lrep + t * Hr, jnp.zeros((8, 8))), e, kappa))
    np.testing.assert_allclose(np.sum(np.asarray(g2.L_risk) * Hr), (f(h) - f(-h)) / (2 * h), rtol=1e-7)


# --- TD update -------------------------------------------------------------------------------------------
def _random_transition(n=8, rng=RNG, scale=100.0):
    return rng.normal(size=n) * scale, rng.uniform(), rng.uniform(0, 1e5), rng.normal(size=n) * scale, rng.uniform()


def test_td_update_is_semi_gradient_step():
    c = critic_from_matrices(sl.expm(rand_sym(8, 0.5)), sl.expm(rand_sym(8, 0.5)))
    e, k, cost, en, kn = _random_transition()
    s = TDSettings(alpha_td=1e-3, delta_clip=1e30, step_clip=1e30, log_eig_min=-50.0, log_eig_max=50.0, normalise_step=False)
    c2, delta, info = td_update(c, e, k, cost, en, kn, s)
    assert float(delta) == pytest.approx(float(td_error(c, e, k, cost, en, kn, s.gamma)), rel=1e-12)
    assert float(info.delta_normalised) == pytest.approx(float(delta) / s.e_scale**2, rel=1e-10)
    batch = Transition(*(jnp.asarray(x)[None] for x in (e, k, cost, en, kn)))
    g = jax.grad(td_loss)(c, batch, s)
    np.testing.assert_allclose(np.asarray(c2.L_risk - c.L_risk), -s.alpha_td * np.asarray(g.L_risk), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(np.asarray(c2.L_safe - c.L_safe), -s.alpha_td * np.asarray(g.L_safe), rtol=1e-8, atol=1e-14)
    # and the explicit form: alpha * d * (1 - kappa) Dexp[e~ e~^T], checked by FD of V in L
    en_ = e / s.e_scale
    h = 1e-6
    Hd = rand_sym(8)
    fd = (float(value(CriticParams(c.L_risk + h * Hd, c.L_safe), en_, k)) - float(value(CriticParams(c.L_risk - h * Hd, c.L_safe), en_, k))) / (2 * h)
    step = np.asarray(c2.L_risk - c.L_risk) / (s.alpha_td * float(info.delta_normalised))
    np.testing.assert_allclose(np.sum(step * Hd), fd, rtol=1e-6)


def test_kappa_routes_the_update():
    c = init_critic(8)
    e, _, cost, en, _ = _random_transition()
    c0, _, _ = td_update(c, e, 0.0, cost, en, 0.0)
    np.testing.assert_array_equal(np.asarray(c0.L_safe), np.asarray(c.L_safe))
    assert np.abs(np.asarray(c0.L_risk - c.L_risk)).max() > 0
    c1, _, _ = td_update(c, e, 1.0, cost, en, 1.0)
    np.testing.assert_array_equal(np.asarray(c1.L_risk), np.asarray(c.L_risk))
    assert np.abs(np.asarray(c1.L_safe - c.L_safe)).max() > 0


def test_safeguards():
    c = init_critic(8)
    e, k, _, en, kn = _random_transition()
    s = TDSettings(step_clip=0.05, normalise_step=False)
    c2, _, info = td_update(c, e, k, 1e12, en, kn, s)  # huge cost
    assert float(info.delta_used) == s.delta_clip
    assert bool(info.step_clipped) and not bool(info.skipped)
    dn = np.sqrt(np.sum(np.asarray(c2.L_risk - c.L_risk) ** 2) + np.sum(np.asarray(c2.L_safe - c.L_safe) ** 2))
    assert dn == pytest.approx(0.05, rel=1e-9)
    for bad in (np.nan, np.inf):
        c3, _, info = td_update(c, e, k, bad, en, kn, s)
        assert bool(info.skipped)
        np.testing.assert_allclose(np.asarray(c3.L_risk), np.asarray(c.L_risk), atol=1e-15)
    e_bad = e.copy()
    e_bad[2] = np.nan
    c4, _, info = td_update(c, e_bad, k, 1.0, en, kn, s)
    assert bool(info.skipped) and np.all(np.isfinite(np.asarray(c4.L_safe)))


_td_jit = jax.jit(td_update)


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 50),
    st.floats(-8.0, 0.0),
    st.floats(0.0, 8.0),
    st.floats(1e-3, 1e3),
    st.floats(1e-3, 1e3),
    st.floats(1e-3, 1e6),
    st.booleans(),
    st.floats(0.0, 6.0),
    st.floats(0.0, 15.0),
)
def test_spd_and_condition_bound_under_any_updates(seed, n_updates, lo, hi, alpha, step_clip, delta_clip, nlms, log_e, log_c):
    """(a): P_risk, P_safe (and P_track) stay SPD with cond <= exp(hi - lo) under any updates."""
    rng = np.random.default_rng(seed)
    s = TDSettings(alpha_td=alpha, step_clip=step_clip, delta_clip=delta_clip, log_eig_min=lo, log_eig_max=hi, normalise_step=nlms)
    bound = float(log_eig_condition_bound(s))
    c = critic_from_matrices(sl.expm(rand_sym(8, 2.0, rng)), sl.expm(rand_sym(8, 2.0, rng)))
    c = project_critic(c, s)
    for _ in range(n_updates):
        e = rng.normal(size=8) * 10.0 ** rng.uniform(-3, log_e)
        en = rng.normal(size=8) * 10.0 ** rng.uniform(-3, log_e)
        cost = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-3, log_c)
        if rng.uniform() < 0.05:
            cost = rng.choice([np.nan, np.inf, -np.inf])
        k, kn = rng.uniform(-0.2, 1.2, size=2)
        c, _, info = _td_jit(c, e, k, cost, en, kn, s)
        for P in (p_risk(c), p_safe(c), p_track(c, rng.uniform())):
            assert bool(is_spd(P))
            assert float(condition_number(P)) <= bound * (1 + 1e-6)
        assert float(info.cond_risk) <= bound * (1 + 1e-6) and float(info.cond_safe) <= bound * (1 + 1e-6)


# --- (b): convergence to the discounted Lyapunov solution -------------------------------------------------
def _linear_problem(n=8, seed=3, rho=0.85, gamma=0.98):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    F = rho * A / np.max(np.abs(np.linalg.eigvals(A)))
    Q = np.diag(rng.uniform(0.5, 2.0, n))
    # P = Q + gamma F^T P F  <=>  P = Q + (sqrt(gamma) F)^T P (sqrt(gamma) F)
    Pstar = sl.solve_discrete_lyapunov(np.sqrt(gamma) * F.T, Q)
    assert np.allclose(Pstar, Q + gamma * F.T @ Pstar @ F, atol=1e-10)
    return jnp.asarray(F), jnp.asarray(Q), Pstar


def _run_td(F, Q, s, kappas, key, e_std=100.0):
    n = F.shape[0]
    es = jax.random.normal(key, (kappas.shape[0], n)) * e_std

    def body(c, x):
        e, k = x
        c, _, _ = td_update(c, e, k, e @ Q @ e, F @ e, k, s)
        return c, None

    return jax.lax.scan(body, init_critic(n), (es, kappas))[0]


def _rel(P, Pstar):
    return float(np.linalg.norm(np.asarray(P) - Pstar) / np.linalg.norm(Pstar))


@pytest.mark.parametrize("kappa", [0.0, 0.5, 1.0])
def test_td_converges_to_lyapunov_solution(kappa):
    gamma = 0.98
    F, Q, Pstar = _linear_problem(gamma=gamma)
    s = TDSettings(alpha_td=0.5, gamma=gamma)
    err0 = _rel(np.eye(8), Pstar)
    c = jax.jit(_run_td)(F, Q, s, jnp.full((3000,), kappa), jax.random.PRNGKey(0))
    err = _rel(p_track(c, kappa), Pstar)
    assert err < err0 / 10, (err0, err)
    assert err < 1e-2
    if kappa == 0.5:  # P_risk = P_safe initially and identical updates: both -> P*
        assert _rel(p_risk(c), Pstar) < 1e-2 and _rel(p_safe(c), Pstar) < 1e-2


def test_td_converges_plain_gradient_paper_step():
    """normalise_step=False with the paper's alpha_TD = 0.01 and a matching error scale."""
    gamma = 0.98
    F, Q, Pstar = _linear_problem(gamma=gamma)
    s = TDSettings(alpha_td=0.01, gamma=gamma, e_scale=300.0, normalise_step=False)
    c = jax.jit(_run_td)(F, Q, s, jnp.full((4000,), 0.0), jax.random.PRNGKey(1))
    assert _rel(p_risk(c), Pstar) < _rel(np.eye(8), Pstar) / 10


def test_td_random_kappa_identifies_both_matrices():
    """With kappa varying per transition, P_track(kappa) = P* for all kappa forces both to P*."""
    gamma = 0.95
    F, Q, Pstar = _linear_problem(n=4, seed=5, gamma=gamma)
    s = TDSettings(alpha_td=0.5, gamma=gamma)
    kap = jax.random.uniform(jax.random.PRNGKey(2), (6000,))
    c = jax.jit(_run_td)(F, Q, s, kap, jax.random.PRNGKey(3))
    err0 = _rel(np.eye(4), Pstar)
    assert _rel(p_risk(c), Pstar) < err0 / 10 and _rel(p_safe(c), Pstar) < err0 / 10


def test_td_loss_with_optax_pretraining():
    gamma = 0.98
    F, Q, Pstar = _linear_problem(gamma=gamma)
    e = jax.random.normal(jax.random.PRNGKey(4), (256, 8)) * 100.0
    k = jnp.full((256,), 0.5)
    batch = Transition(e=e, kappa=k, cost=jnp.einsum("bi,ij,bj->b", e, Q, e), e_next=e @ F.T, kappa_next=k)
    s = TDSettings(gamma=gamma)
    opt = optax.adam(0.02)
    c = init_critic(8)
    state = opt.init(c)

    @jax.jit
    def step(c, state):
        loss, g = jax.value_and_grad(td_loss)(c, batch, s)
        upd, state = opt.update(g, state)
        return project_critic(optax.apply_updates(c, upd), s), state, loss

    loss0 = None
    for _ in range(1500):
        c, state, loss = step(c, state)
        loss0 = loss if loss0 is None else loss0
    assert float(loss) < 1e-3 * float(loss0)
    assert _rel(p_track(c, 0.5), Pstar) < _rel(np.eye(8), Pstar) / 10


def test_td_update_vmaps_over_critics():
    cs = jax.vmap(lambda sc: init_critic(8, 1.0))(jnp.arange(4.0))
    cs = CriticParams(cs.L_risk + jnp.asarray(np.stack([rand_sym(8, 0.1) for _ in range(4)])), cs.L_safe)
    e = jnp.asarray(RNG.normal(size=(4, 8)) * 50)
    out, d, info = jax.jit(jax.vmap(lambda c, e: td_update(c, e, 0.4, 10.0, 0.5 * e, 0.4)))(cs, e)
    assert out.L_risk.shape == (4, 8, 8) and d.shape == (4,)
    for i in range(4):
        ci = CriticParams(cs.L_risk[i], cs.L_safe[i])
        ref, _, _ = td_update(ci, e[i], 0.4, 10.0, 0.5 * e[i], 0.4)
        np.testing.assert_allclose(np.asarray(out.L_risk[i]), np.asarray(ref.L_risk), atol=1e-12)


def test_td_update_on_carried_eigenpairs_equals_its_own():
    """td_update given the critic's eigendecomposition (what the controller state carries) takes
    the step it takes with its own eigh, to round-off; its info describes the new critic."""
    from covg_jax.control.adp import critic_eig, p_pair_from_eig, update_eig

    c = CriticParams(jnp.asarray(rand_sym(8, 0.3)), jnp.asarray(rand_sym(8, 0.2)) + 0.5 * jnp.eye(8))
    e = jnp.asarray(RNG.normal(size=8) * 40)
    args = (e, 0.3, 25.0, 0.7 * e, 0.6)
    ref, d_ref, info_ref = td_update(c, *args)
    out, d, info = td_update(c, *args, eig=critic_eig(c))
    np.testing.assert_allclose(float(d), float(d_ref), rtol=1e-12)
    for a, b in ((out.L_risk, ref.L_risk), (out.L_safe, ref.L_safe)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-12)
    P_r, P_s = p_pair_from_eig(out, update_eig(info))
    np.testing.assert_allclose(np.asarray(P_r), np.asarray(p_risk(out)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(P_s), np.asarray(p_safe(out)), rtol=1e-12, atol=1e-12)
    # derivatives through the carried pairs are those through expm (Daleckii-Krein), finite at P = I
    c0 = init_critic(8, 1.0)
    g_eig = jax.grad(lambda L: jnp.sum(p_pair_from_eig(c0.replace(L_safe=L), critic_eig(c0))[1] * jnp.arange(64.0).reshape(8, 8)))(c0.L_safe)
    g_ref = jax.grad(lambda L: jnp.sum(p_safe(c0.replace(L_safe=L)) * jnp.arange(64.0).reshape(8, 8)))(c0.L_safe)
    np.testing.assert_allclose(np.asarray(g_eig), np.asarray(g_ref), rtol=1e-12, atol=1e-12)


def test_float32_td_update_and_margins():
    f32 = jnp.float32
    c = init_critic(8, dtype=f32)
    e = jnp.asarray(RNG.normal(size=8) * 100, f32)
    c2, d, info = jax.jit(td_update)(c, e, f32(0.3), f32(1e4), 0.5 * e, f32(0.3))
    assert c2.L_risk.dtype == f32 and np.all(np.isfinite(np.asarray(c2.L_risk)))
    assert bool(is_spd(p_track(c2, 0.3)))
    m = margins(jnp.asarray([[100.0, 100.0]], f32), W, H, B, jnp.eye(4, dtype=f32), jnp.zeros(4, f32), U_MIN.astype(np.float32), U_MAX.astype(np.float32), f32(1.0), 2.0)
    assert m.dtype == f32
    p = default_rbf_params(16, dtype=f32)
    assert risk_factor(p, m).dtype == f32
