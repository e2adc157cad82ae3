"""QP-MPC assembly (eq. 37-42): agreement with an independent solver on assembled problems,
gradients through the solver, and the jitted controller step on vmapped scenes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import clarabel
import pytest
from conftest import compiled_at_xla_defaults
import scipy.linalg
import scipy.sparse as sp

from covg_jax.control import controller as ctl, mpc
from covg_jax.model import kinematics as kin
from covg_jax.solvers import qp
from covg_jax.studies import qp_problems
from covg_jax.sim import episode as sim
from covg_jax.config import replace, resolve_config
from covg_jax.sim.scene_sampler import sample_scenes

CFG = replace(resolve_config("paper_sim"), **{"lidar.num_beams": 91})
DT = jnp.float64
LIM = kin.Limits.from_config(CFG.robot, DT)


@jax.jit  # one program for every test's context (op by op it was ~150 small compiles per test)
def _random_context(key, scene):
    return qp_problems.random_context(CFG, key, scene, DT)


_ASSEMBLE = """
import sys
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
from covg_jax.config import replace, resolve_config
from covg_jax.studies import qp_problems
cfg = replace(resolve_config("paper_sim"), **{"lidar.num_beams": 91})
p = qp_problems.random_mpc_problems(cfg, int(sys.argv[2]), 7, jax.numpy.float64)
np.savez(sys.argv[1], H=p.H, f=p.f, C=p.C, d=p.d)
"""


@functools.lru_cache(maxsize=1)
def assembled_problems(n=1000):
    """The 1000 problems, assembled in a fresh process. Three times (2026-12-23 twice, the CI run
    of 2026-12-24 once) a worker of the two-worker suite that had run many test modules before
    produced 999 of 1000 non-finite Hessians here, or numpy's eigvalsh failed on them, while the
    same program in a process of its own gave finite ones every time: not the assembly (whose
    only LAPACK call is one unbatched eigh of the initial critic, shared by all 1000) but the
    state a long-lived worker had reached. The agreement with Clarabel is what this test checks;
    the assembly in a long-lived process is exercised by every closed-loop test."""
    import subprocess
    import sys
    import tempfile
    from types import SimpleNamespace

    with tempfile.TemporaryDirectory() as tmp:
        out = f"{tmp}/problems.npz"
        subprocess.run([sys.executable, "-c", _ASSEMBLE, out, str(n)], check=True, timeout=600)
        with np.load(out) as z:
            return SimpleNamespace(**{k: jnp.asarray(z[k]) for k in ("H", "f", "C", "d")})


def _reference(H, f, C, d):
    """Clarabel (an independent interior-point solver), tightened tolerances; copies of the data."""
    P = sp.csc_matrix(np.triu(np.array(H, copy=True)))
    A = sp.csc_matrix(np.array(C, copy=True))
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = st.tol_feas = 1e-11
    sol = clarabel.DefaultSolver(P, np.array(f, copy=True), A, np.array(d, copy=True), [clarabel.NonnegativeConeT(len(d))], st).solve()
    return np.asarray(sol.x), str(sol.status)


def test_assembled_qps_agree_with_reference_solver():
    probs = assembled_problems()
    n = probs.H.shape[0]
    assert n >= 1000
    assert probs.C.shape[1:] == (mpc.num_rows(CFG.controller.horizon), 5 * CFG.controller.horizon)
    # Hessian finite, symmetric positive definite by construction
    H_all = np.asarray(probs.H)
    bad = np.flatnonzero(~np.isfinite(H_all).all(axis=(1, 2)))
    assert bad.size == 0, f"non-finite Hessians in problems {bad[:10]}"
    np.testing.assert_allclose(H_all, np.swapaxes(H_all, 1, 2), rtol=0, atol=1e-9 * np.abs(H_all).max())
    # one matrix at a time through scipy (numpy's batched eigvalsh once raised a spurious
    # 'did not converge' on finite input under the two-worker suite; not reproducible alone)
    eig_min = np.array([scipy.linalg.eigvalsh(h).min() for h in H_all])
    assert eig_min.min() > 0, eig_min.min()
    sols = jax.jit(jax.vmap(lambda H, f, C, d: qp.solve(H, f, C, d, ctl.qp_settings(CFG, DT))))(probs.H, probs.f, probs.C, probs.d)
    x = np.asarray(sols.x)
    assert np.all(np.isfinite(x))
    assert np.all(np.asarray(sols.status) <= qp.MAX_ITER)
    viol = np.max(np.einsum("bmn,bn->bm", np.asarray(probs.C), x) - np.asarray(probs.d), axis=1)
    assert viol.max() < 1e-6, viol.max()
    errs, obj_gap = [], []
    for i in range(n):
        H, f, C, d = (np.asarray(a[i]) for a in (probs.H, probs.f, probs.C, probs.d))
        xr, status = _reference(H, f, C, d)
        assert status in ("Solved", "AlmostSolved"), status
        errs.append(np.max(np.abs(x[i] - xr)) / (1.0 + np.max(np.abs(xr))))
        ob = lambda z: 0.5 * z @ H @ z + f @ z  # noqa: E731
        obj_gap.append(abs(ob(x[i]) - ob(xr)) / (1.0 + abs(ob(xr))))
    # stated tolerance (docs/qp_solvers.md): with the default settings (tol 1e-11, 30 iterations)
    # 1e-4 relative on the solution and 1e-7 on the objective
    assert max(errs) < 1e-4, max(errs)
    assert max(obj_gap) < 1e-7, max(obj_gap)


def test_gradient_through_qp_matches_finite_differences():
    scene = jax.tree_util.tree_map(lambda a: a[3], sample_scenes(jax.random.PRNGKey(1), CFG, 8, DT))
    params, cs, obs = _random_context(jax.random.PRNGKey(2), scene)

    tight = replace(CFG, **{"controller.qp.tol": 1e-14, "controller.qp.max_iter": 45})  # low FD noise

    def first_input(weights, L_safe, s, x):
        p = params.replace(rbf=params.rbf.replace(weights=weights))
        c = ctl.with_critic(cs, cs.critic.replace(L_safe=L_safe))
        _, _, info = ctl.step(tight, p, c, obs.replace(s=s, state=x), scene.s_star, scene.Z_star)
        return info.plan[0, 0] + 0.5 * info.plan[0, 1] + 0.2 * info.plan[1, 2] + jnp.sum(info.plan[-1] ** 2)

    # the features and the odometry state are arguments too: reverse mode then flows through the
    # goal estimate's Gauss-Newton loop and the guidance, as it does in a training window (where
    # the next observation depends on the parameters); a while_loop there (no reverse mode) fails
    # here, where a gradient w.r.t. the parameters alone never reaches it
    a0 = (params.rbf.weights, cs.critic.L_safe, obs.s, obs.state)
    # one program for the gradient and the differences' values (a second one for the plain
    # forward pass compiled the whole step again), compiled at XLA's default optimization level:
    # at the suite's -O0 (tests/conftest.py) XLA:CPU gives NaN for the observation's gradient of
    # this program (finite and equal to an op-by-op evaluation at -O2, which the library and the
    # slow tier's training run with)
    value_and_grad = compiled_at_xla_defaults(jax.value_and_grad(first_input, argnums=(0, 1, 2, 3)), *a0)
    _, g = value_and_grad(*a0)
    assert float(jnp.linalg.norm(g[2])) > 0 and float(jnp.linalg.norm(g[3])) > 0  # the observation moves the plan
    f = lambda *a: value_and_grad(*a)[0]  # noqa: E731
    rng = np.random.default_rng(0)
    for _ in range(3):
        d = [rng.normal(size=a.shape) for a in a0]
        d[1] = d[1] + d[1].T
        d[2], d[3] = 1e-2 * d[2], 1e-3 * d[3]  # px and m, rad: a small move of the view
        h = 1e-4
        fd = (f(*[a + h * b for a, b in zip(a0, d)]) - f(*[a - h * b for a, b in zip(a0, d)])) / (2 * h)
        an = sum(jnp.sum(ga * b) for ga, b in zip(g, d))
        np.testing.assert_allclose(an, fd, rtol=1e-4, atol=1e-7)


# slow: a third float64 rollout compilation of this module; vmapped CoVG rollouts inside the limits
# run in the fast suite in tests/test_goal_guidance.py (24 starts) and tests/test_sweep.py
@pytest.mark.slow
def test_vmapped_jitted_rollout_inputs_finite_and_bounded():
    scenes = sample_scenes(jax.random.PRNGKey(3), CFG, 16, DT)
    params = ctl.init_params(CFG, DT)
    keys = jax.random.split(jax.random.PRNGKey(4), 16)
    traj, _ = jax.vmap(lambda sc, k: sim.rollout(CFG, params, sc, k, 25))(scenes, keys)
    u = np.asarray(traj.u)
    assert np.all(np.isfinite(u))
    lo, hi = np.asarray(LIM.u_min), np.asarray(LIM.u_max)
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    du = np.abs(np.diff(np.concatenate([np.zeros((16, 1, 4)), u], axis=1), axis=1))
    assert np.all(du <= np.asarray(LIM.du_max) * CFG.sim.dt + 1e-12)
    assert np.all(np.asarray(traj.info.qp_status) <= qp.MAX_ITER)


# slow: the ViSP interaction-matrix options (the default "current" runs in every closed-loop test)
@pytest.mark.slow
@pytest.mark.parametrize("variant", ["desired", "mean"])
def test_interaction_variants_run(variant):
    cfg = replace(CFG, **{"camera.interaction": variant})
    scene = jax.tree_util.tree_map(lambda a: a[0], sample_scenes(jax.random.PRNGKey(5), cfg, 2, DT))
    params, cs, obs = _random_context(jax.random.PRNGKey(6), scene)
    u, _, info = jax.jit(lambda c, o: ctl.step(cfg, params, c, o, scene.s_star, scene.Z_star))(cs, obs)
    assert np.all(np.isfinite(np.asarray(u))) and int(info.qp_status) <= qp.MAX_ITER


def test_bad_observations_fall_back_to_safe_inputs():
    scene = jax.tree_util.tree_map(lambda a: a[0], sample_scenes(jax.random.PRNGKey(5), CFG, 8, DT))  # 8: the sampler program of the test above
    params, cs, obs = _random_context(jax.random.PRNGKey(6), scene)
    step = jax.jit(lambda c, o: ctl.step(CFG, params, c, o, scene.s_star, scene.Z_star))
    # NaN odometry: fallback, finite input within bounds
    u, _, info = step(cs, obs.replace(state=obs.state.at[0].set(jnp.nan)))
    assert bool(info.fallback) and int(info.flags) & ctl.FLAG_BAD_STATE
    assert np.all(np.isfinite(np.asarray(u)))
    # every pixel NaN: no features, the base stops (no previous plan)
    u, _, info = step(cs.replace(plan_ok=jnp.asarray(False)), obs.replace(s=jnp.full(8, jnp.nan)))
    assert int(info.flags) & ctl.FLAG_NO_FEATURES and int(info.flags) & ctl.FLAG_BAD_PIXELS
    assert np.all(np.isfinite(np.asarray(u)))
    assert abs(float(u[0])) <= abs(float(cs.u_last[0]))  # decelerating toward v = 0
    # one NaN pixel and NaN lidar beams: still a solved step, those inputs masked
    bad_scan = obs.lidar.replace(ranges=obs.lidar.ranges.at[5].set(jnp.nan), points=obs.lidar.points.at[5].set(jnp.nan))
    u, _, info = step(cs, obs.replace(s=obs.s.at[3].set(jnp.inf), lidar=bad_scan))
    assert not bool(info.fallback)
    assert int(info.flags) & ctl.FLAG_BAD_PIXELS and int(info.flags) & ctl.FLAG_BAD_LIDAR
    assert np.all(np.isfinite(np.asarray(u))) and np.all(np.isfinite(np.asarray(info.plan)))
    # D11, the same program: the low-passed motion residual stays 0 when the odometry is where the
    # last command takes the robot, and rises by dt / tau times the residual when the robot stood still
    dt, tau = CFG.sim.dt, CFG.controller.adp.context.motion_tau_s
    u_last = jnp.asarray([0.3, 0.2, 0.1, -0.1], DT)
    cs_m = cs.replace(has_prev=jnp.asarray(True), u_last=u_last, motion_residual=jnp.asarray(0.0, DT))
    _, cs1, info = step(cs_m, obs.replace(state=kin.integrate(cs.state_prev, u_last, dt, LIM)))
    assert abs(float(info.motion_residual)) < 1e-12 and abs(float(cs1.motion_residual)) < 1e-12
    _, cs1, info = step(cs_m, obs.replace(state=cs.state_prev))
    rate = np.maximum(np.abs(np.asarray(LIM.u_min)), np.abs(np.asarray(LIM.u_max))) * dt
    moved = np.asarray(kin.integrate(cs.state_prev, u_last, dt, LIM)) - np.asarray(cs.state_prev)
    per = np.array([np.hypot(moved[0], moved[1]), moved[2], moved[3], moved[4]]) / rate
    np.testing.assert_allclose(float(cs1.motion_residual), dt / tau * np.sqrt(np.mean(per ** 2)), rtol=1e-9)
    # the carried eigendecomposition of the critic (one eigh per step, the TD clamp's): after
    # learning steps it still describes the state's critic, and a state whose eigenpairs are
    # recomputed from scratch (ctl.with_critic) gives the same step to round-off
    c = cs.replace(has_prev=jnp.asarray(True))
    for _ in range(3):
        _, c, info = step(c, obs)
    L = np.stack([np.asarray(c.critic.L_risk), np.asarray(c.critic.L_safe)])
    w, V = np.asarray(c.critic_eig.log_eigs), np.asarray(c.critic_eig.eigvecs)
    assert np.abs(L - cs.critic.L_risk).max() > 1e-8  # TD moved the critic
    np.testing.assert_allclose(np.einsum("bij,bj,bkj->bik", V, w, V), 0.5 * (L + np.swapaxes(L, 1, 2)), rtol=0, atol=1e-12)
    u_carried, c_carried, _ = step(c, obs)
    u_fresh, c_fresh, _ = step(ctl.with_critic(c, c.critic), obs)
    np.testing.assert_allclose(np.asarray(u_carried), np.asarray(u_fresh), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(c_carried.critic.L_risk), np.asarray(c_fresh.critic.L_risk), rtol=0, atol=1e-12)
