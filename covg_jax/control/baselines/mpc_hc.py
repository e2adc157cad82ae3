"""MPC with hard obstacle constraints (MPC-HC), the third baseline of paper A section IV.A.

"The same horizon (H = 10) and cost weights as our method but encodes obstacles as direct
non-convex inequality constraints, solved using a generic nonlinear solver." Here:

* cost and soft FOV / gimbal rows: exactly CoVG-MPC's QP (``mpc.assemble``, eq. 37-42) without
  the VICG heading term (Q_theta = 0), without our corridor rows, with a fixed terminal matrix
  P = p_init I (no ADP);
* obstacles: the lidar hits (the robot has no map), reduced to the nearest hit in each of
  ``mpc_hc.num_points`` angular sectors and fixed in the world at the current pose, give the hard
  non-convex constraints on the predicted base positions p_i(U) (exact unicycle, eq. 8)

      || p_i(U) - o_j || >= r_f        i = 1..H, j = 1..num_points      (eq. 9 as a constraint);

* solver: sequential quadratic programming over the project's QP solver: ``sqp_iters`` times,
  linearise the features (``mpc.assemble`` along the iterate) and the distances
  (n_ij^T (p_i(U_k) + dp_i/dU (U - U_k) - o_j) >= r_f, n_ij the unit vector from o_j to p_i(U_k)),
  add a trust region |v_i - v_i^k| <= trust_v, |omega_i - omega_i^k| <= trust_omega, solve, take
  the full step. The obstacle rows have no slack: when the linearised constraints cannot be met
  (for example the robot is already inside r_f of a hit, or boxed in) the QP is infeasible.

Failures are reported, not hidden: a step whose last SQP subproblem is infeasible or non-finite
sets FLAG_QP_FAILED (counted as a QP failure in the sweeps) and falls back like CoVG-MPC (the
previous plan's next input once, else stop the base and keep the gimbal on the target).
``info.qp_violation`` holds the largest violation of the *nonlinear* clearance constraints by
the returned plan (m), so SQP non-convergence is visible too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from covg_jax.control import controller as ctl
from covg_jax.model import kinematics as kin
from covg_jax.model import lidar
from covg_jax.control import mpc
from covg_jax.solvers import qp
from covg_jax.config import Config
from covg_jax.control.baselines import common


def sector_points(scan: lidar.LidarScan, num_points: int, max_range: float) -> tuple[Array, Array]:
    """The nearest hit (base frame) in each of ``num_points`` consecutive beam sectors, and a mask
    of sectors that have a hit within ``max_range``. Static shapes: (num_points, 2), (num_points,)."""
    B = scan.ranges.shape[0]
    per = -(-B // num_points)
    pad = per * num_points - B
    r = jnp.where(scan.hit, scan.ranges, jnp.inf)
    r = jnp.concatenate([r, jnp.full((pad,), jnp.inf, r.dtype)]).reshape(num_points, per)
    pts = jnp.concatenate([scan.points, jnp.zeros((pad, 2), scan.points.dtype)]).reshape(num_points, per, 2)
    k = jnp.argmin(r, axis=1)
    best = jnp.take_along_axis(pts, k[:, None, None], axis=1)[:, 0]
    rmin = jnp.min(r, axis=1)
    return best, rmin <= max_range


def to_world(state: Array, pts_b: Array) -> Array:
    c, s = jnp.cos(state[2]), jnp.sin(state[2])
    R = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
    return pts_b @ R.T + state[:2]


def predicted_positions(state: Array, U: Array, dt: float, limits: kin.Limits) -> Array:
    """Base positions p_1..p_H (H, 2) under the plan U (H, 4) (exact unicycle, eq. 8)."""

    def roll(x, u):
        x1 = kin.integrate(x, u, dt, limits)
        return x1, x1[:2]

    return jax.lax.scan(roll, state, U)[1]


def clearance_violation(state, U, obstacles, mask, r_f, dt, limits) -> Array:
    """max_{i, j on} (r_f - ||p_i(U) - o_j||): the largest violation of the nonlinear rows (m)."""
    p = predicted_positions(state, U, dt, limits)
    dist = jnp.linalg.norm(p[:, None, :] - obstacles[None], axis=-1)
    return jnp.max(jnp.where(mask[None], r_f - dist, -jnp.inf))


def clearance_rows(state, U, obstacles, mask, r_f, dt, limits, n_total):
    """Linearised hard rows C_o z <= d_o of || p_i(U) - o_j || >= r_f at the iterate U (H, 4)."""
    Hh = U.shape[0]
    p = predicted_positions(state, U, dt, limits)  # (H, 2)
    Jp = jax.jacfwd(lambda Uf: predicted_positions(state, Uf.reshape(Hh, 4), dt, limits))(U.reshape(-1))  # (H, 2, 4H)
    diff = p[:, None, :] - obstacles[None]  # (H, P, 2)
    dist = jnp.sqrt(jnp.sum(diff**2, -1) + 1e-12)
    n = diff / dist[..., None]
    # n^T (p + Jp (U - U_k) - o) >= r_f   <=>   -n^T Jp U <= dist - n^T Jp U_k - r_f
    nJ = jnp.einsum("hpc,hcn->hpn", n, Jp)  # (H, P, 4H)
    Ub = U.reshape(-1)
    rows = -nJ
    rhs = dist - jnp.einsum("hpn,n->hp", nJ, Ub) - r_f
    on = jnp.broadcast_to(mask[None], dist.shape)
    rows = jnp.where(on[..., None], rows, 0.0).reshape(-1, 4 * Hh)
    rhs = jnp.where(on, rhs, 1.0).reshape(-1)
    rows = jnp.concatenate([rows, jnp.zeros((rows.shape[0], n_total - 4 * Hh), rows.dtype)], axis=1)
    viol = jnp.max(jnp.where(on, r_f - dist, -jnp.inf))
    return rows, rhs, viol


def trust_rows(U: Array, trust_v: float, trust_omega: float, n_total: int):
    Hh = U.shape[0]
    dtype = U.dtype
    sel = jnp.zeros((2 * Hh, n_total), dtype)
    idx = jnp.arange(Hh)
    sel = sel.at[2 * idx, 4 * idx].set(1.0).at[2 * idx + 1, 4 * idx + 1].set(1.0)
    rad = jnp.tile(jnp.asarray([trust_v, trust_omega], dtype), Hh)
    centre = U[:, :2].reshape(-1)
    return jnp.concatenate([sel, -sel]), jnp.concatenate([centre + rad, rad - centre])


def init(cfg: Config, params, obs=None, dtype=jnp.float32) -> common.BaselineState:
    return common.init_state(cfg, params, obs, dtype)


def step(cfg: Config, params, bstate: common.BaselineState, obs: ctl.Observation, s_star: Array, Z_star: Array | None = None, system=None):
    """One MPC-HC step: ``sqp_iters`` SQP iterations (same interface as ``controller.step``)."""
    del params
    c = cfg.controller
    h = c.mpc_hc
    dt = cfg.sim.dt
    Hh = c.horizon
    dtype = obs.s.dtype
    K, geom, limits = common.models(cfg, dtype, system)
    san = common.sanitise(bstate, obs)
    est = common.update_depth(cfg, K, geom, bstate, san)
    x, s, visible = san.x, san.s, san.visible
    scan = lidar.sanitize_scan(obs.lidar, cfg.lidar.max_range)
    pts_b, mask = sector_points(scan, h.num_points, h.max_point_range)
    obstacles = to_world(x, pts_b)
    r_f = cfg.robot.safety_radius
    P_term = c.adp.p_init * jnp.eye(8, dtype=dtype)
    settings = ctl.qp_settings(cfg, dtype)
    n = 5 * Hh

    U0 = jnp.where(bstate.plan_ok, jnp.concatenate([bstate.plan[1:], bstate.plan[-1:]], axis=0), jnp.zeros((Hh, 4), dtype))
    # make the first iterate satisfy the rate and box rows (saturate in sequence from u_last), so
    # the trust region around it never conflicts with them: only the clearance rows can fail
    U0 = jax.lax.scan(lambda up, u: (kin.saturate_input(u, up, limits, dt),) * 2, bstate.u_last, U0)[1]

    def sqp_iter(carry, _):
        U, _status, _it, _viol = carry
        prob = mpc.assemble(cfg, K, geom, limits, x, s, est.Z, visible, s_star, x[2], bstate.u_last, U, P_term, Z_star)
        Co, do, _ = clearance_rows(x, U, obstacles, mask, r_f, dt, limits, n)
        Ct, dtr = trust_rows(U, h.trust_v, h.trust_omega, n)
        C = jnp.concatenate([prob.C, Co, Ct])
        d = jnp.concatenate([prob.d, do, dtr])
        warm = jnp.concatenate([U.reshape(-1), jnp.zeros(Hh, dtype)])
        sol = qp.solve(prob.H, prob.f, C, d, settings, warm_x=warm)
        U_new = sol.x[: 4 * Hh].reshape(Hh, 4)
        ok = (sol.status < qp.INFEASIBLE) & jnp.all(jnp.isfinite(U_new))
        U_next = jnp.where(ok, U_new, U)
        return (U_next, sol.status, sol.iterations, sol.primal_violation), ok

    init_c = (U0, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), jnp.zeros((), dtype))
    (U, status, iters, _), oks = jax.lax.scan(sqp_iter, init_c, None, length=h.sqp_iters)
    qp_failed = ~oks[-1]
    nl_viol = clearance_violation(x, U, obstacles, mask, r_f, dt, limits)
    A0 = kin.feature_jacobian(K, x, geom, s, est.Z)
    fb_u = jnp.where(bstate.plan_ok, U0[0], common.stop_and_track(cfg, K, A0, s, s_star, visible, san.any_visible))
    fallback = qp_failed | ~san.state_ok | ~san.any_visible
    u = common.actuate(cfg, bstate, jnp.where(fallback, fb_u, U[0]), limits)
    e = (s - s_star) / c.pixel_scale
    info = common.info(
        cfg, dtype, qp_status=status, qp_iterations=iters, qp_violation=jnp.maximum(nl_viol, 0.0).astype(dtype),
        fallback=fallback, flags=common.flags(san, qp_failed, fallback), depth=est.Z, stage_cost=e @ e, plan=U,
        d_min=jnp.min(jnp.where(mask, jnp.linalg.norm(pts_b, axis=-1), cfg.lidar.max_range)),
    )
    new = common.advance(bstate, san, est, u, plan=jnp.where(fallback, U0, U), plan_ok=~fallback)
    return u, new, info
