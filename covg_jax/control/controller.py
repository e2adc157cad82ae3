"""The CoVG-MPC step (paper A section III): sense -> learn -> guide -> plan -> act.

    u, state', info = step(params, state, obs)

* ``params`` (:class:`ControllerParams`) are the learnable parameters: the RBF risk map (eq. 44)
  and the initial critic (eq. 45-46). They are what training, checkpoints and export handle.
* ``state`` (:class:`ControllerState`) is everything that evolves online: the critic adapted by TD
  (initialised from ``params``), the VICG filter state (eq. 35), the depth estimate, the last
  applied input, the previous plan (warm start and fallback), the previous transition for TD.
* ``obs`` (:class:`Observation`) is what the robot senses: pixels with a visibility mask, the
  lidar scan and the odometry/encoder state [x, y, theta, psi, phi].

Order within one call (the paper's sense-plan-act-learn loop; the learning on the transition
k-1 -> k is done as soon as e_k is observed, which is the same sequence):

1. sanitise the observation (non-finite pixels -> not visible, non-finite beams -> no hit);
2. update the depth estimate from (s_{k-1}, s_k) and the last applied input (section II.A);
3. margins m_k (eq. 43) -> kappa_k (eq. 44);
4. TD update of (P_risk, P_safe) on (e_{k-1}, kappa_{k-1}, c_{k-1}, e_k, kappa_k) (eq. 47);
5. VICG heading reference theta_ref (eq. 26-36);
6. assemble and solve the QP (eq. 37-42) with P_track(kappa_k) (eq. 46);
7. apply the first input (saturated), or the fallback when the solve failed.

Fallback (status ``fallback``): when the QP status is not usable (infeasible-looking or
non-finite, or the observation is unusable), the next input of the previous plan is used once if
that plan came from a good solve; otherwise the base stops (v = omega = 0) while the gimbal keeps
tracking with the posture-priority gimbal rate u_g* of eq. 19. Either is saturated to the rate
and box limits. The TD stage cost c_k (eq. 47) is the MPC stage cost on the realised step:
e~^T W e~ + u^T R u + beta wrap(theta - theta_ref)^2 (e~ = e / pixel_scale).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.control import adp, allocation, context, goal, guidance, mpc, vicg
from covg_jax.model import camera, depth, kinematics as kin, lidar, system as system_mod
from covg_jax.solvers import qp
from covg_jax.config import Config

# status bits of info.flags
FLAG_QP_FAILED = 1
FLAG_FALLBACK = 2
FLAG_BAD_PIXELS = 4
FLAG_BAD_LIDAR = 8
FLAG_BAD_STATE = 16
FLAG_NO_FEATURES = 32


@struct.dataclass
class Observation:
    s: Array  # (8,) pixels
    visible: Array  # (4,) bool
    lidar: lidar.LidarScan
    state: Array  # (5,) odometry + gimbal encoders


@struct.dataclass
class ControllerParams:
    rbf: adp.RBFParams
    critic: adp.CriticParams  # initial critic (pretrained or P = p_init I)
    context: context.ContextParams  # the learned context map (D10; zero weights and bias: the hand-tuned default)


@struct.dataclass
class ControllerState:
    critic: adp.CriticParams
    delta_filtered: Array  # VICG filter (eq. 35)
    depth: depth.DepthEstimate
    u_last: Array  # (4,)
    plan: Array  # (H, 4) last plan
    plan_ok: Array  # bool
    s_prev: Array  # (8,)
    visible_prev: Array  # (4,)
    state_prev: Array  # (5,)
    e_prev: Array  # (8,) scaled error at k-1
    kappa_prev: Array
    cost_prev: Array
    has_prev: Array  # bool
    step: Array  # int32
    goal_q: Array  # (4,) vision goal estimate (goal.py), virtual state [gx, gy, yaw, phi]
    goal_have: Array  # bool: goal_q holds an accepted estimate
    guide_choice: Array  # the guidance's last chosen world heading (hysteresis, guidance.py)
    goal_v: Array  # (2,) low-pass world velocity of the virtual goal (moving targets)
    motion_residual: Array  # low-passed odometry-vs-command motion residual (D11, ``motion_residual``)
    critic_eig: adp.CriticEig  # eigendecomposition of ``critic`` (carried: one eigh per step; ``with_critic``)


# StepInfo's fields, in its two packed arrays (issue 29: a jitted call pays about 5 us per output
# buffer, so 21 diagnostics as 21 buffers cost the step ~0.1 ms): the real-valued ones in one array
# of the step's dtype ("H": the horizon), the counts and flags in one int32 array
INFO_REAL = (("qp_violation", ()), ("kappa", ()), ("margins", (4,)), ("theta_ref", ()), ("delta_oa", ()), ("f_net", ()),
             ("d_min", ()), ("m_c", ()), ("td_delta", ()), ("depth", (4,)), ("stage_cost", ()), ("plan", ("H", 4)),
             ("v_ref", ()), ("goal_xy", (2,)), ("goal_v", (2,)), ("schedule", (len(context.SCHEDULES),)),
             ("motion_residual", ()))
INFO_COUNTS = ("qp_status", "qp_iterations", "fallback", "flags")
INFO_FIELDS = tuple(n for n, _ in INFO_REAL) + INFO_COUNTS


_INFO_FIXED = sum(math.prod(s) for _, s in INFO_REAL if "H" not in s)  # real entries that do not grow with H
_INFO_PER_H = sum(math.prod(d for d in s if d != "H") for _, s in INFO_REAL if "H" in s)


@functools.lru_cache(maxsize=None)
def _info_layout(horizon: int) -> dict[str, tuple[int, tuple[int, ...]]]:
    """name -> (offset, shape) in StepInfo.real for a horizon."""
    out, o = {}, 0
    for name, shape in INFO_REAL:
        shp = tuple(horizon if d == "H" else d for d in shape)
        out[name] = (o, shp)
        o += math.prod(shp)
    return out


@struct.dataclass
class StepInfo:
    """The step's diagnostics (fields: :data:`INFO_FIELDS`, read as attributes, e.g. ``info.d_min``,
    ``info.plan`` (..., H, 4), ``info.fallback`` bool) packed in two arrays with any leading axes
    (stacked over steps or scenes). Build one with :meth:`of`.

    qp_status, qp_iterations, qp_violation, fallback, flags: the QP's outcome (``FLAG_*`` bits);
    kappa, margins: eq. 43-44; theta_ref, delta_oa, f_net: the heading reference and VICG's terms;
    d_min, m_c: clearance and corridor margin; td_delta: the TD error; depth: the QP's depths;
    stage_cost: eq. 47's c_k; plan: the QP's plan; v_ref: the guidance's speed (0 for VICG and the
    baselines); goal_xy: the base goal (NaN where there is none); goal_v: the goal's world velocity;
    schedule: the context map's schedules (context.SCHEDULES); motion_residual: D11's r."""

    real: Array  # (..., 28 + 4 H) the real-valued fields (INFO_REAL order)
    counts: Array  # (..., 4) int32: qp_status, qp_iterations, fallback, flags

    @property
    def horizon(self) -> int:
        """H, from the length of ``real``."""
        return (self.real.shape[-1] - _INFO_FIXED) // _INFO_PER_H

    @classmethod
    def of(cls, horizon: int, dtype, **fields) -> "StepInfo":
        """The packed info from every field of :data:`INFO_FIELDS` (unbatched values)."""
        missing = set(INFO_FIELDS) - set(fields)
        extra = set(fields) - set(INFO_FIELDS)
        if missing or extra:
            raise TypeError(f"StepInfo.of: missing {sorted(missing)}, unknown {sorted(extra)}")
        lay = _info_layout(horizon)
        parts = []
        for name, _ in INFO_REAL:
            v = jnp.asarray(fields[name], dtype)
            if v.shape != lay[name][1]:
                raise ValueError(f"StepInfo.{name}: shape {v.shape}, expected {lay[name][1]}")
            parts.append(v.reshape(-1))
        counts = jnp.stack([jnp.asarray(fields[n]).astype(jnp.int32).reshape(()) for n in INFO_COUNTS])
        return cls(real=jnp.concatenate(parts), counts=counts)

    def fields(self) -> dict[str, Array]:
        """Every field by name (:data:`INFO_FIELDS`)."""
        return {n: getattr(self, n) for n in INFO_FIELDS}


def _real_field(name: str):
    def get(self: StepInfo) -> Array:
        o, shp = _info_layout(self.horizon)[name]
        lead = self.real.shape[:-1]
        return self.real[..., o:o + math.prod(shp)].reshape(lead + shp)
    return property(get, doc=f"StepInfo.{name} (a view of ``real``)")


def _count_field(i: int, as_bool: bool):
    def get(self: StepInfo) -> Array:
        v = self.counts[..., i]
        return v != 0 if as_bool else v
    return property(get)


for _name, _ in INFO_REAL:
    setattr(StepInfo, _name, _real_field(_name))
for _i, _name in enumerate(INFO_COUNTS):
    setattr(StepInfo, _name, _count_field(_i, _name == "fallback"))


def init_params(cfg: Config, dtype=jnp.float32) -> ControllerParams:
    a = cfg.controller.adp
    return ControllerParams(
        rbf=adp.default_rbf_params(a.num_centres, dtype=dtype),
        critic=adp.init_critic(8, a.p_init, dtype=dtype),
        context=context.default_params(a.context.num_centres, a.context.width, dtype=dtype),
    )


def init_state(cfg: Config, params: ControllerParams, obs: Observation | None = None, dtype=jnp.float32) -> ControllerState:
    Hh = cfg.controller.horizon
    s0 = obs.s if obs is not None else jnp.zeros(8, dtype)
    vis0 = obs.visible if obs is not None else jnp.zeros(4, bool)
    x0 = obs.state if obs is not None else jnp.zeros(5, dtype)
    return ControllerState(
        critic=params.critic,
        delta_filtered=jnp.zeros((), dtype),
        depth=depth.init_depth(cfg.controller.depth, 4, dtype),
        u_last=jnp.zeros(4, dtype),
        plan=jnp.zeros((Hh, 4), dtype),
        plan_ok=jnp.asarray(False),
        s_prev=jnp.where(jnp.isfinite(s0), s0, 0.0).astype(dtype),
        visible_prev=vis0 & jnp.all(jnp.isfinite(s0.reshape(4, 2)), axis=1),
        state_prev=jnp.where(jnp.isfinite(x0), x0, 0.0).astype(dtype),
        e_prev=jnp.zeros(8, dtype),
        kappa_prev=jnp.ones((), dtype),
        cost_prev=jnp.zeros((), dtype),
        has_prev=jnp.asarray(False),
        step=jnp.zeros((), jnp.int32),
        goal_q=jnp.zeros(4, dtype),
        goal_have=jnp.asarray(False),
        guide_choice=jnp.zeros((), dtype),
        goal_v=jnp.zeros(2, dtype),
        motion_residual=jnp.zeros((), dtype),
        critic_eig=adp.critic_eig(params.critic),
    )


def with_critic(cstate: ControllerState, critic: adp.CriticParams) -> ControllerState:
    """``cstate`` with its critic replaced by ``critic`` and the carried eigendecomposition
    recomputed to match: the one way to swap a state's critic (a bare ``replace(critic=...)``
    would leave the step's ``P`` that of the old critic)."""
    return cstate.replace(critic=critic, critic_eig=adp.critic_eig(critic))


def motion_residual(state_prev: Array, u_last: Array, x: Array, dt: float, limits: kin.Limits) -> Array:
    """D11: how far the plant's last step departed from what its command predicts, in units of
    the input's range: the odometry's [x, y, theta, psi, phi] against ``kin.integrate(state_prev,
    u_last)`` (eq. 8, exact for the commanded constant input), each channel's error divided by
    ``dt`` times its rate limit (the xy error by v_max), the rms over the four channels. 0 (to
    round-off) on a plant that does what it is told; latency, gain errors and slip raise it."""
    pred = kin.integrate(state_prev, u_last, dt, limits)
    d = x - pred
    ang = vicg.wrap(d[2:])
    rate = jnp.maximum(jnp.maximum(jnp.abs(limits.u_min), jnp.abs(limits.u_max)), 1e-9) * dt
    res = jnp.stack([jnp.sqrt(d[0] ** 2 + d[1] ** 2 + 1e-24) / rate[0], ang[0] / rate[1], ang[1] / rate[2], ang[2] / rate[3]])
    return jnp.sqrt(jnp.mean(res ** 2))


def qp_settings(cfg: Config, dtype=jnp.float64) -> qp.QPSettings:
    """QP settings from the config (``qp.max_iter_float32`` iterations in float32, the slack block
    declared uncoupled: ``diagonal_tail``); the tolerance is
    floored at 1e3 eps of ``dtype`` and the
    violation tolerance (rows are in scaled units: pixels / pixel_scale, m, m/s, rad) at 1e-6 in
    float64 and 1e-3 in float32."""
    q = cfg.controller.qp
    eps = float(jnp.finfo(dtype).eps)
    tol = max(q.tol, 1e3 * eps)
    f32 = eps > 1e-10
    return qp.QPSettings(
        backend=q.backend, max_iter=q.max_iter_float32 if f32 else q.max_iter, tol=tol, violation_tol=1e-6 if eps < 1e-10 else 1e-3, loop=q.loop,
        diagonal_tail=cfg.controller.horizon,  # the FOV slacks sigma_i: uncoupled in H (mpc.assemble)
    )


def td_settings(cfg: Config) -> adp.TDSettings:
    a = cfg.controller.adp
    return adp.TDSettings(alpha_td=a.alpha_td, gamma=a.gamma, e_scale=1.0)


def beam_spacing(cfg: Config) -> float:
    n = cfg.lidar.num_beams
    return math.radians(cfg.lidar.fov_deg) / max(n - 1, 1)


@struct.dataclass
class Prepared:
    """Everything a step computes before the QP solve (sense, learn, guide, assemble)."""

    x: Array
    s: Array
    visible: Array
    any_visible: Array
    state_ok: Array
    finite_px: Array
    lidar_bad: Array
    depth: depth.DepthEstimate
    A0: Array
    clearance: lidar.Clearance
    margins: Array
    kappa: Array
    e: Array
    critic: adp.CriticParams
    td_delta: Array
    guidance: vicg.VICGOutput
    U_bar: Array
    problem: mpc.QPProblem
    goal: goal.GoalEstimate
    guide: guidance.GuidanceOutput
    goal_xy: Array
    goal_v: Array
    schedule: context.Schedule
    motion_residual: Array
    critic_eig: adp.CriticEig


def schedule_array(sc: context.Schedule) -> Array:
    """The schedules as one (5,) array in ``context.SCHEDULES`` order (StepInfo.schedule)."""
    return jnp.stack([getattr(sc, n) for n in context.SCHEDULES])


def planning_radii(cfg: Config) -> tuple[float, float]:
    """(r_plan, corridor half-width) the controller plans with. D7 (docs/controller.md): the default
    controller keeps a margin of ``guidance.noise_sigmas`` lidar range-noise sigmas on r_f and a
    corridor at least r_plan wide; paper A as printed (VICG mode) uses r_f and the configured width."""
    r_f, half = cfg.robot.safety_radius, cfg.lidar.corridor_half_width
    if cfg.controller.guidance.mode != "goal":
        return r_f, half
    r_plan = r_f + cfg.controller.guidance.noise_sigmas * cfg.lidar.range_noise_std
    return r_plan, max(half, r_plan)


def prepare(
    cfg: Config,
    params: ControllerParams,
    cstate: ControllerState,
    obs: Observation,
    s_star: Array,
    Z_star: Array | None = None,
    system: system_mod.System | None = None,
) -> Prepared:
    """Steps 1-5 of the loop and the QP assembly of step 6 (see the module docstring).
    ``system``: the robot model (``model.system``), built from ``cfg`` when not given."""
    c = cfg.controller
    dt = cfg.sim.dt
    dtype = obs.s.dtype
    sy = system_mod.of(cfg, dtype, system)
    K, geom, limits = sy.K, sy.geom, sy.limits
    ps = c.pixel_scale
    # 1. sanitise
    uv = obs.s.reshape(4, 2)
    finite_px = jnp.all(jnp.isfinite(uv), axis=1)
    visible = obs.visible & finite_px
    s = jnp.where(jnp.repeat(finite_px, 2), obs.s, jnp.where(jnp.isfinite(cstate.s_prev), cstate.s_prev, 0.0))
    state_ok = jnp.all(jnp.isfinite(obs.state))
    x = jnp.where(state_ok, obs.state, cstate.state_prev)
    scan = lidar.sanitize_scan(obs.lidar, cfg.lidar.max_range)
    lidar_bad = jnp.any(~jnp.isfinite(obs.lidar.ranges)) | jnp.any(~jnp.isfinite(obs.lidar.points))
    any_visible = jnp.any(visible)

    # 2. depth (trapezoid twist over the last sample, eq. 6)
    twist = 0.5 * (kin.camera_jacobian(cstate.state_prev, geom) + kin.camera_jacobian(x, geom)) @ cstate.u_last
    est = jax.lax.cond(
        cstate.has_prev,
        lambda: depth.update_depth(cstate.depth, c.depth, K, cstate.s_prev, s, twist, dt, visible & cstate.visible_prev),
        lambda: cstate.depth,
    )
    Z = est.Z

    # D11: the plant's motion against its command, low-passed (the context map's m_motion; only
    # where a context map reads it: the goal-directed guidance with the map enabled)
    if c.guidance.mode == "goal" and c.adp.context.enabled:
        a_mot = min(dt / c.adp.context.motion_tau_s, 1.0)
        r_mot = jax.lax.stop_gradient(motion_residual(cstate.state_prev, cstate.u_last, x, dt, limits))
        mot = jnp.where(cstate.has_prev & state_ok & jnp.isfinite(r_mot), (1.0 - a_mot) * cstate.motion_residual + a_mot * r_mot,
                        cstate.motion_residual)
    else:
        mot = cstate.motion_residual

    # 3. margins and risk factor
    A0 = kin.feature_jacobian(K, x, geom, s, Z)
    r_plan, half_width = planning_radii(cfg)
    clr = lidar.clearances(scan, r_plan, half_width, cfg.lidar.max_range)
    m = adp.margins(s, K.width, K.height, cfg.camera.border_px, A0[:, 2:], cstate.u_last, limits.u_min, limits.u_max, clr.d_min, c.adp.obstacle_scale)
    kappa = adp.risk_factor(params.rbf, m)
    e = (s - s_star) / ps

    # 4. TD on the previous transition
    tds = td_settings(cfg)
    learn = cstate.has_prev & c.adp.enabled & (c.adp.alpha_td > 0)
    # The TD step is a learning rule, not part of the differentiable policy: it runs on
    # stop-gradient inputs and enters as a constant increment (d critic'/d critic = I), so
    # gradients of a step w.r.t. the critic and the RBF map stay finite (eigh derivatives at
    # repeated eigenvalues, e.g. P = I, are NaN).
    sg = jax.lax.stop_gradient
    critic_sg = sg(cstate.critic)
    eig_sg = jax.tree_util.tree_map(sg, cstate.critic_eig)
    critic_new, td_delta, td_info = adp.td_update(critic_sg, sg(cstate.e_prev), sg(cstate.kappa_prev), sg(cstate.cost_prev), sg(e), sg(kappa), tds,
                                                  eig=eig_sg)
    increment = jax.tree_util.tree_map(lambda a, b: jnp.where(learn, a - b, 0.0), critic_new, critic_sg)
    critic = jax.tree_util.tree_map(lambda a, d: a + d, cstate.critic, increment)
    # P_track (eq. 46) of the updated critic from the TD step's own eigendecomposition, the one
    # eigh of the step; without a step, of the critic as it was, from the eigendecomposition the
    # state carries (no eigh at all)
    P_new, P_old = adp.p_pair_from_update(critic, td_info), adp.p_pair_from_eig(cstate.critic, cstate.critic_eig)
    P_r, P_s = (jnp.where(learn, a, b) for a, b in zip(P_new, P_old))
    critic_eig = jax.tree_util.tree_map(lambda a, b: jnp.where(learn, a, b), adp.update_eig(td_info), eig_sg)
    kap = kappa if c.adp.enabled else jnp.ones((), dtype)
    P_track = (1.0 - kap) * P_r + kap * P_s

    # 5. VICG
    wRc = kin.camera_pose(x, geom)[:3, :3]
    xn, yn = camera.normalized(K, s)
    wv = visible.astype(dtype)
    nvis = jnp.maximum(jnp.sum(wv), 1.0)
    centroid = jnp.stack([jnp.sum(xn * wv) / nvis, jnp.sum(yn * wv) / nvis])
    theta_t = vicg.target_azimuth(wRc, centroid)
    theta_t = jnp.where(any_visible, theta_t, x[2] + x[3])  # no feature: keep looking where the camera looks
    g = vicg.vicg_step(
        scan.points, scan.hit, x[2], theta_t, cstate.delta_filtered, dt, cfg.robot.safety_radius, beam_spacing(cfg), c.vicg, clr.m_c
    )
    gc = c.guidance
    if gc.mode == "goal":
        Zs_goal = Z_star if Z_star is not None else jnp.full((4,), c.depth.z_init, dtype)
        gest = goal.estimate(cstate.goal_q, cstate.goal_have, x, s, visible, K, geom, s_star, Zs_goal, cfg.camera.min_depth,
                             gc.goal_iterations, gc.goal_init_iterations, gc.goal_accept_px)
        have_goal = gest.ok | cstate.goal_have
        g_xy = goal.base_goal(gest.q, x[2], geom)
        # D8: the goal moves with the target: its velocity is the target centroid's, low-passed (the
        # goal's own xy carries the target's yaw noise times the viewing distance: 0.21 -> 0.09 m/s
        # rms velocity error on the hardware passage)
        a = min(dt / gc.goal_velocity_tau, 1.0)
        cP_goal = goal.target_in_desired_camera(K, s_star, Zs_goal)
        v_meas = (goal.target_centroid_xy(gest.q, geom, cP_goal) - goal.target_centroid_xy(cstate.goal_q, geom, cP_goal)) / dt
        fresh = gest.ok & cstate.goal_have & jnp.all(jnp.isfinite(v_meas))
        goal_v = jnp.where(fresh, (1.0 - a) * cstate.goal_v + a * v_meas, cstate.goal_v)
        # D10: the context map schedules the guidance and the terminal cost
        sched = context_schedule(cfg, params.context, m, g_xy, have_goal, x, clr.m_c, s, s_star, visible, mot)
        gd = guidance.guide(gc, x[:3], g_xy, scan.points, scan.hit, theta_t, cstate.guide_choice, cstate.has_prev,
                            r_plan, 0.5 * math.radians(cfg.lidar.fov_deg), cfg.robot.v_max, cfg.robot.pan_max,
                            goal_velocity=goal_v, speed_scale=sched.speed, goal_gain_scale=sched.goal_gain,
                            clearance=sched.clearance)
    else:  # paper A as printed: VICG only; the goal fields are carried unchanged
        z0 = jnp.zeros((), dtype)
        gest = goal.GoalEstimate(q=cstate.goal_q, residual_px=z0, ok=jnp.asarray(False), Z=Z)
        have_goal = jnp.asarray(False)
        g_xy = jnp.full((2,), jnp.nan, dtype)
        goal_v = cstate.goal_v
        gd = guidance.GuidanceOutput(theta_ref=g.theta_ref, v_ref=z0, heading_weight=jnp.ones((), dtype), free=clr.m_c,
                                     goal_distance=jnp.asarray(jnp.nan, dtype), direct_free=jnp.asarray(False),
                                     choice=cstate.guide_choice)
        sched = context.neutral(dtype)
    use_goal = (gc.mode == "goal") & have_goal
    theta_ref = jnp.where(use_goal, gd.theta_ref, g.theta_ref)
    Z_qp = jnp.where(use_goal & gest.ok & gc.use_goal_depth, gest.Z, Z) if gc.mode == "goal" else Z

    # 6. QP
    U_bar = jnp.where(cstate.plan_ok, jnp.concatenate([cstate.plan[1:], cstate.plan[-1:]], axis=0), jnp.zeros_like(cstate.plan))
    U_bar = jax.vmap(lambda u: jnp.clip(u, limits.u_min, limits.u_max))(U_bar)
    goal_terms = {}
    if gc.mode == "goal":
        # D5: the target moves with the virtual goal (a translating marker moves its viewing pose alike)
        v_target = jnp.where(use_goal, gc.feature_feedforward, 0.0) * jnp.concatenate([goal_v, jnp.zeros(1, dtype)])
        share = jnp.clip(gc.terminal_base_tracking + jnp.where(use_goal, sched.terminal_share, 0.0), 0.0, 1.0)
        goal_terms = dict(v_ref=gd.v_ref, q_speed=gc.q_speed * use_goal.astype(dtype),
                          heading_scale=jnp.where(use_goal, gd.heading_weight * sched.heading, 1.0),
                          base_tracking=gc.base_tracking,
                          terminal_base_tracking=share if c.adp.context.enabled else gc.terminal_base_tracking,
                          target_velocity=v_target if gc.feature_feedforward > 0 else None)
    prob = mpc.assemble(
        cfg, K, geom, limits, x, s, Z_qp, visible, s_star, theta_ref, cstate.u_last, U_bar, P_track, Z_star, corridor_margin=clr.m_c,
        **goal_terms,
    )
    g = g.replace(theta_ref=theta_ref)
    return Prepared(
        x=x, s=s, visible=visible, any_visible=any_visible, state_ok=state_ok, finite_px=finite_px, lidar_bad=lidar_bad,
        depth=est, A0=A0, clearance=clr, margins=m, kappa=kappa, e=e, critic=critic, td_delta=td_delta, guidance=g,
        U_bar=U_bar, problem=prob, goal=gest, guide=gd, goal_xy=jnp.where(use_goal, g_xy, jnp.nan), goal_v=goal_v,
        schedule=sched, motion_residual=mot, critic_eig=critic_eig,
    )


def context_schedule(cfg: Config, ctx: context.ContextParams, margins: Array, g_xy: Array, have_goal: Array, x: Array,
                     m_c: Array, s: Array, s_star: Array, visible: Array, motion: Array) -> context.Schedule:
    """D10-D11: the context features (eq. 43's margins, goal proximity, corridor margin, image
    error, motion residual) through the context map; neutral when ``controller.adp.context.enabled``
    is false."""
    cc = cfg.controller.adp.context
    dtype = s.dtype
    if not cc.enabled:
        return context.neutral(dtype)
    dg = jnp.sqrt(jnp.sum((g_xy - x[:2]) ** 2) + 1e-12)
    err = jnp.where(jnp.repeat(visible, 2), s - s_star, 0.0)
    rms = jnp.sqrt(jnp.sum(err * err) / jnp.maximum(2.0 * jnp.sum(visible), 1.0))
    rms = jnp.where(jnp.any(visible), rms, jnp.inf)
    feats = context.features(margins, dg, have_goal, m_c, rms, motion, cfg.controller.guidance.lookahead, cc.goal_scale,
                             cc.error_scale_px, cc.motion_scale)
    return context.schedule(context.outputs(ctx, feats))


def step(
    cfg: Config,
    params: ControllerParams,
    cstate: ControllerState,
    obs: Observation,
    s_star: Array,
    Z_star: Array | None = None,
    system: system_mod.System | None = None,
) -> tuple[Array, ControllerState, StepInfo]:
    """One CoVG-MPC control step. ``cfg`` is static (use ``functools.partial`` or a closure);
    ``system`` the robot model built once at the edge (``model.system``; from ``cfg`` if None)."""
    c = cfg.controller
    dt = cfg.sim.dt
    dtype = obs.s.dtype
    sy = system_mod.of(cfg, dtype, system)
    K, limits = sy.K, sy.limits
    pre = prepare(cfg, params, cstate, obs, s_star, Z_star, sy)
    x, s, visible, any_visible, e, g, U_bar, prob = pre.x, pre.s, pre.visible, pre.any_visible, pre.e, pre.guidance, pre.U_bar, pre.problem
    state_ok = pre.state_ok

    warm = jnp.concatenate([U_bar.reshape(-1), jnp.zeros(c.horizon, dtype)])
    sol = qp.solve(prob.H, prob.f, prob.C, prob.d, qp_settings(cfg, dtype), warm_x=warm)
    plan = sol.x[: 4 * c.horizon].reshape(c.horizon, 4)
    qp_failed = (sol.status >= qp.INFEASIBLE) | ~jnp.all(jnp.isfinite(plan))
    obs_bad = ~state_ok | ~any_visible

    # 7. act, or fall back
    w = allocation.feature_metric(K, s, visible, jnp.asarray(c.q_track, dtype), cfg.camera.border_px, c.border_band_px, c.border_gain, c.unreliable_weight)
    fallback = qp_failed | obs_bad

    def stop_and_track():
        ppc = allocation.posture_priority(pre.A0, w, -c.gain_k * (s - s_star), c.lambda_g, c.lambda_b)
        return jnp.concatenate([jnp.zeros(2, dtype), jnp.where(any_visible, ppc.u_g, 0.0)])

    # the gimbal-only allocation is needed only on a fallback without a previous plan (a branch:
    # skipped in the single-step path, a select under vmap)
    fallback_u = jax.lax.cond(fallback & ~cstate.plan_ok, stop_and_track, lambda: U_bar[0])
    u_cmd = jnp.where(fallback, fallback_u, plan[0])
    u_cmd = jnp.where(jnp.all(jnp.isfinite(u_cmd)), u_cmd, jnp.zeros(4, dtype))
    u = kin.saturate_input(u_cmd, cstate.u_last, limits, dt)

    # stage cost for TD (eq. 47), consistent with the MPC stage cost
    stage = e @ (w * e) + u @ (jnp.asarray(c.r, dtype) * u) + c.q_theta * vicg.wrap(x[2] - g.theta_ref) ** 2

    flags = (
        qp_failed.astype(jnp.int32) * FLAG_QP_FAILED
        + fallback.astype(jnp.int32) * FLAG_FALLBACK
        + jnp.any(~pre.finite_px).astype(jnp.int32) * FLAG_BAD_PIXELS
        + pre.lidar_bad.astype(jnp.int32) * FLAG_BAD_LIDAR
        + (~state_ok).astype(jnp.int32) * FLAG_BAD_STATE
        + (~any_visible).astype(jnp.int32) * FLAG_NO_FEATURES
    )
    new_plan = jnp.where(fallback, U_bar, plan)
    new_state = ControllerState(
        critic=pre.critic,
        delta_filtered=g.delta_filtered,
        depth=pre.depth,
        u_last=u,
        plan=new_plan,
        plan_ok=~fallback,
        s_prev=s,
        visible_prev=visible,
        state_prev=x,
        e_prev=e,
        kappa_prev=pre.kappa,
        cost_prev=stage,
        has_prev=jnp.asarray(True),
        step=cstate.step + 1,
        goal_q=pre.goal.q,
        goal_have=cstate.goal_have | pre.goal.ok,
        guide_choice=pre.guide.choice,
        goal_v=pre.goal_v,
        motion_residual=pre.motion_residual,
        critic_eig=pre.critic_eig,
    )
    info = StepInfo.of(
        c.horizon, dtype,
        qp_status=sol.status,
        qp_iterations=sol.iterations,
        qp_violation=sol.primal_violation,
        fallback=fallback,
        flags=flags,
        kappa=pre.kappa,
        margins=pre.margins,
        theta_ref=g.theta_ref,
        delta_oa=g.delta_oa,
        f_net=g.f_net,
        d_min=pre.clearance.d_min,
        m_c=pre.clearance.m_c,
        td_delta=pre.td_delta,
        depth=pre.depth.Z,
        stage_cost=stage,
        plan=plan,
        v_ref=pre.guide.v_ref if c.guidance.mode == "goal" else jnp.zeros((), dtype),
        goal_xy=pre.goal_xy,
        goal_v=pre.goal_v,
        schedule=schedule_array(pre.schedule),
        motion_residual=pre.motion_residual,
    )
    return u, new_state, info
