"""Paper B's NMPC (eq. B12): the convexified subproblem against Clarabel, the SCP fixed point against
scipy SLSQP on the nonlinear problem, constraint satisfaction in closed loop (vmapped over
disturbance sequences), classical IBVS's exponential decrease, and the reproduce smoke test."""
import json

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import minimize

from covg_jax.solvers import qp
from covg_jax.nmpc import cli, closed_loop as cl, ibvs, model, nmpc
from covg_jax.nmpc.config import load_paper_b, replace


def _clarabel(H, f, C, d):
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(sp.csc_matrix(np.triu(np.array(H))), np.array(f), sp.csc_matrix(np.array(C)),
                                 np.array(d), [clarabel.NonnegativeConeT(len(d))], s).solve()
    return np.asarray(sol.x)


@pytest.fixture(scope="module")
def cfg():
    return load_paper_b()


@pytest.fixture(scope="module")
def params(cfg):
    return nmpc.make_params(cfg, margins=nmpc.tightening_margins(replace(cfg, **{"nmpc.tightening_cf": "implied"})))


def test_convexified_subproblem_matches_clarabel(cfg, params):
    """build_qp's QP (eq. B12 linearised, softened) solved by covg_jax.qp agrees with Clarabel,
    including states where the (implied-C_f) tightened rows and the terminal slack are active."""
    s_init = jnp.asarray(cfg.model.s_init)
    s_star = jnp.asarray(cfg.model.s_star)
    states = [s_init, s_star + 0.03 * jnp.sin(jnp.arange(8.0)), 0.5 * (s_init + s_star)]
    z = jnp.full(4, cfg.model.z_star)
    Vbar = 0.05 * jax.random.normal(jax.random.PRNGKey(0), (cfg.nmpc.horizon, 6), jnp.float64)
    build = jax.jit(nmpc.build_qp)
    solve = jax.jit(lambda H, f, C, d: qp.solve(H, f, C, d, params.qp_settings.replace(max_iter=40, tol=1e-12,
                                                                                        dual_tol=1e-12)))
    active_slack = 0
    for s0 in states:
        H, f, C, d, S, G = build(params, s0, z, Vbar)
        sol = solve(H, f, C, d)
        xr = _clarabel(H, f, C, d)
        assert int(sol.status) in (qp.SOLVED, qp.MAX_ITER)
        # the interior point stalls ~1e-4 from Clarabel's x on one (degenerate) state, with an
        # objective gap below 1e-7 (status MAX_ITER, reported); elsewhere they agree to ~1e-7
        obj = lambda x: 0.5 * x @ np.asarray(H) @ x + np.asarray(f) @ x  # noqa: E731
        gap = obj(np.asarray(sol.x)) - obj(xr)
        assert abs(gap) < 1e-7 * (1 + abs(obj(xr)))
        np.testing.assert_allclose(np.asarray(sol.x), xr, atol=3e-4)
        assert float(jnp.max(C @ sol.x - d)) < 1e-8
        active_slack += int(np.max(xr[6 * cfg.nmpc.horizon:]) > 1e-6)
        # G is the Jacobian of the rollout: a small step is predicted to first order
        dV = 1e-6 * jnp.ones_like(Vbar)
        S2 = model.rollout(s0, Vbar + dV, z, params.dt, params.lam)
        np.testing.assert_allclose(S2 - S, (G @ dV.reshape(-1)), atol=1e-10)
    assert active_slack >= 1


def test_scp_reaches_the_nonlinear_optimum_of_slsqp(cfg):
    """Near the target, the SCP fixed point is the optimum of the nonlinear eq. B12 (same softened
    formulation) found by scipy SLSQP."""
    # a terminal box of half-width 0.02 (alpha_eps_f = 0.0032) so that the optimum has no active slack
    c = replace(cfg, **{"nmpc.scp_iters": 8, "nmpc.alpha_eps_f": 0.0032})
    p = nmpc.make_params(c)
    N = c.nmpc.horizon
    st = cl.desired_state(cfg)
    st = st.replace(wtc=st.wtc + jnp.asarray([0.03, -0.02, 0.05]), wRc=model.rotvec_to_rot(jnp.asarray([0.05, 0.04, -0.1])))
    s0 = model.observe(st, cfg.model.lam)[0]
    z = jnp.full(4, cfg.model.z_star)
    V, info = jax.jit(nmpc.solve)(p, s0, z, jnp.zeros((N, 6)))
    ns = (N - 1) + 8
    q, r, pp = c.nmpc.q, c.nmpc.r, c.nmpc.p

    def pred(x):
        return model.rollout(s0, x[:6 * N].reshape(N, 6), z, p.dt, p.lam)

    def obj(x):
        S = pred(x)
        E = S - p.s_star
        Vs = x[:6 * N].reshape(N, 6)
        sl = x[6 * N:]
        return (q * jnp.sum(E[:N - 1] ** 2) + r * jnp.sum(Vs ** 2) + pp * jnp.sum(E[N - 1] ** 2)
                + p.slack_weight * jnp.sum(sl) + 0.5 * p.slack_quad * jnp.sum(sl ** 2))

    def cons(x):  # >= 0
        S = pred(x)
        sl = x[6 * N:]
        mar = p.margins[:, None]
        vis = jnp.concatenate([((p.img_hi - mar) - S[:N - 1] + sl[:N - 1, None]).ravel(),
                               (S[:N - 1] - (p.img_lo + mar) + sl[:N - 1, None]).ravel()])
        eN = S[N - 1] - p.s_star
        term = jnp.concatenate([p.r_f - eN + sl[N - 1:], p.r_f + eN + sl[N - 1:]])
        return jnp.concatenate([vis, term])

    fo, go = jax.jit(obj), jax.jit(jax.grad(obj))
    fc, jc = jax.jit(cons), jax.jit(jax.jacfwd(cons))
    bounds = [(-float(v), float(v)) for v in np.tile(np.asarray(p.v_max), N)] + [(0, None)] * ns
    x0 = np.zeros(6 * N + ns)
    c0 = np.asarray(cons(jnp.asarray(x0)))  # start with slacks that make every row feasible
    x0[6 * N:6 * N + N - 1] = np.maximum(0, -c0[:16 * (N - 1)].reshape(2, N - 1, 8)).max(axis=(0, 2)) + 1e-3
    x0[6 * N + N - 1:] = np.maximum(0, -c0[16 * (N - 1):].reshape(2, 8)).max(axis=0) + 1e-3
    def slsqp(x_start):
        return minimize(lambda x: float(fo(x)), x_start, jac=lambda x: np.asarray(go(x)), method="SLSQP",
                        bounds=bounds, options={"maxiter": 500, "ftol": 1e-15},
                        constraints=[{"type": "ineq", "fun": lambda x: np.asarray(fc(x)),
                                      "jac": lambda x: np.asarray(jc(x))}])

    x_scp = np.concatenate([np.asarray(V).ravel(), np.zeros(ns)])
    f_scp = float(obj(x_scp))
    assert float(np.min(fc(x_scp))) > -1e-9  # feasible for the nonlinear rows
    cold = slsqp(x0)
    assert cold.success, cold.message
    assert f_scp <= cold.fun + 1e-9  # SLSQP from a cold start finds nothing better
    warm = slsqp(x_scp)  # ... and cannot improve the SCP point: it is a (local) optimum of eq. B12
    assert warm.success, warm.message
    assert warm.fun == pytest.approx(f_scp, rel=1e-7, abs=1e-10)
    np.testing.assert_allclose(warm.x[:6 * N], x_scp[:6 * N], atol=1e-4)
    assert float(info.vis_violation) < 1e-9 and float(info.term_violation) < 1e-7
    assert float(info.input_violation) == 0.0


def test_closed_loop_keeps_the_constraints_and_vmaps(cfg, params):
    """Short closed loops from the PnP pose with |xi_k| = eq. B17's bound: inputs within eq. B9, QPs
    finite and feasible, the nonlinear prediction within the tightened boxes to linearisation error,
    and a vmapped batch equal to the individual runs."""
    c = replace(cfg, **{"nmpc.scp_iters": 1, "nmpc.qp_polish": False})
    p = nmpc.make_params(c)
    st, _ = cl.pnp_initial_pose(cfg)
    steps = 12
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    dirs = jax.vmap(lambda k: model.sample_directions(k, steps, 6, jnp.float64))(keys)
    run = jax.jit(lambda d: cl.nmpc_closed_loop(p, st, d, 0.01646, "constant", cfg.model.z_star, "twist"))
    sN, logs = jax.vmap(run)(dirs)
    info = logs.info
    assert float(jnp.max(jnp.abs(logs.V) - p.v_max)) <= 1e-12
    assert int(jnp.max(info.worst_status)) < qp.INFEASIBLE
    assert float(jnp.max(info.vis_violation)) < 3e-3  # linearisation error of one SCP iteration
    assert float(jnp.max(info.vis_slack)) < 1e-6
    np.testing.assert_allclose(logs.xi_norm, 0.01646, rtol=1e-6)
    s = logs.s.reshape(2, steps, 4, 2)
    assert bool(jnp.all(jnp.abs(s[..., 0]) <= 0.5) & jnp.all(jnp.abs(s[..., 1]) <= 0.38))
    one_N, one = run(dirs[1])
    np.testing.assert_allclose(one.V, logs.V[1], atol=1e-5)  # solver tolerance, amplified by the loop
    # the features move towards s* (the error shrinks over the run)
    e = jnp.linalg.norm(logs.s - p.s_star, axis=-1)
    assert bool(jnp.all(e[:, -1] < 0.8 * e[:, 0]))


def test_classical_ibvs_decreases_exponentially(cfg):
    """With the true interaction matrix and an error in its range, eq. B6 under IBVS gives
    e_{k+1} = (1 - gain dt) e_k exactly; on the 3D camera near the goal, |e| ~ exp(-gain t)."""
    lam, dt, gain = 1.0, 0.04, 1.5
    s_star = jnp.asarray(cfg.model.s_star)
    z = jnp.asarray([0.5, 0.55, 0.6, 0.52])
    big = jnp.full(6, 1e6)
    s = s_star + 0.03 * jnp.cos(jnp.arange(8.0))
    e = model.interaction(s, z, lam) @ jnp.asarray([0.01, -0.02, 0.01, 0.03, -0.01, 0.02])  # in range(L(s, z))
    goal = s - e
    V = ibvs.ibvs_twist(s, z, goal, lam, gain, big)
    s1 = model.euler_step(s, V, z, dt, lam)
    np.testing.assert_allclose(s1 - goal, (1 - gain * dt) * e, atol=1e-13)
    # 3D, known z, small offset, unsaturated
    st = cl.desired_state(cfg)
    st = st.replace(wtc=st.wtc + jnp.asarray([0.01, -0.01, 0.02]), wRc=model.rotvec_to_rot(jnp.asarray([0.02, -0.01, 0.03])))
    r = ibvs.ibvs_rollout_jit(st, 50, s_star, 0.5, lam, dt, gain, big, "known")
    en = jnp.linalg.norm(r["s"] - s_star, axis=-1)
    rate = np.log(np.asarray(en[1:] / en[:-1]))
    assert np.all(np.abs(rate - np.log(1 - gain * dt)) < 0.01)
    assert float(en[-1]) < 0.1 * float(en[0])


# slow: all of paper B's reproduction at reduced size; its parts have their own tests here and in test_nmpc_iss
@pytest.mark.slow
def test_reproduce_quick_smoke(tmp_path):
    r = cli.reproduce(tmp_path, quick=True, runs=4)
    assert (tmp_path / "results.json").exists() and (tmp_path / "results.md").exists()
    for f in r["figures"]:
        assert (tmp_path / f).stat().st_size > 1000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert round(saved["bound"]["cases"]["constant"]["xi_bound"]["implied"], 5) == 0.01646
    assert set(saved["levels"]["twist"]) == {l.name for l in load_paper_b().experiment.levels}
    rows = saved["monte_carlo"]["rows"]
    assert [row["runs"] for row in rows] == [4, 4]
    assert all(row["max_input_violation"] <= 1e-6 for row in rows)
    assert saved["pnp_initial_pose"]["residual_norm"] < 1e-3
    with pytest.raises(Exception, match="runs"):
        cli.reproduce(tmp_path, quick=True, runs=0)
