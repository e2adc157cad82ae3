"""The online controller for a robot loop: a loaded, verified bundle behind a guarded, stateful
``step`` (docs/online.md), and the conversions of robot lidar data to the configured beams.

    ctl = OnlineController.load(path)                    # stateful: reset(), step(...) -> u (4,)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.bundle import BundleError, flat_step, load_bundle, load_function, read_manifest
from covg_jax.config import Config
from covg_jax.control import adp, controller as ctl
from covg_jax.deploy import guard
from covg_jax.model import lidar as lidar_mod
from covg_jax.model.system import System


# --------------------------------------------------------------------------------------------
# The online controller
# --------------------------------------------------------------------------------------------


def scan_from_ranges(cfg: Config, ranges, dtype=np.float64, angles=None) -> lidar_mod.LidarScan:
    """A ``LidarScan`` from ranges on the configured beams (``lidar.fov_deg``, ``num_beams``, the
    beam order of ``lidar.beam_angles``: a ROS LaserScan with the same angle_min / increment).
    Ranges >= ``max_range``, NaN or inf are no-hit beams."""
    L = cfg.lidar
    r = np.asarray(ranges, dtype).reshape(-1)
    if r.shape[0] != L.num_beams:
        raise ValueError(f"lidar_ranges: {r.shape[0]} beams, the config has lidar.num_beams = {L.num_beams}")
    if angles is None:  # the simulator's beams, same dtype (``angles``: these, precomputed)
        angles = np.asarray(lidar_mod.beam_angles(L, jnp.dtype(dtype).type), dtype)
    ang = angles
    hit = np.isfinite(r) & (r < L.max_range) & (r >= 0)
    r = np.where(hit, r, L.max_range).astype(dtype)
    pts = np.stack([L.offset_x + r * np.cos(ang), r * np.sin(ang)], axis=-1).astype(dtype)
    return lidar_mod.LidarScan(angles=ang, ranges=r, hit=hit, points=pts)


def ranges_from_points(cfg: Config, points, dtype=np.float64) -> np.ndarray:
    """Per-beam ranges from lidar points ``(P, 2)`` in the lidar frame (x forward): each point goes
    to the nearest configured beam by angle; the nearest point of a beam counts; a beam with none
    reads ``max_range`` (no hit); points outside the field of view are dropped."""
    L = cfg.lidar
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    ang = np.asarray(lidar_mod.beam_angles(L, jnp.dtype(dtype).type), np.float64)
    out = np.full(L.num_beams, L.max_range, np.float64)
    if pts.shape[0] == 0:
        return out
    a = np.arctan2(pts[:, 1], pts[:, 0])
    r = np.hypot(pts[:, 0], pts[:, 1])
    step = (ang[-1] - ang[0]) / max(L.num_beams - 1, 1) if L.num_beams > 1 else 1.0
    idx = np.rint((a - ang[0]) / step).astype(int) if L.num_beams > 1 else np.zeros(len(a), int)
    ok = (idx >= 0) & (idx < L.num_beams) & (r < L.max_range)
    np.minimum.at(out, idx[ok], r[ok])
    return out


class OnlineController:
    """Stateful, guarded CoVG-MPC for a robot loop: ``reset()``, then ``step(...) -> u`` per sample.

    ``step`` never fails open (``covg_jax.guard``, docs/online.md): whatever the observation (NaN
    pixels, a mask, features off the image, an empty, invalid or saturated scan, an obstacle
    inside r_f, repeated / backwards / jumping timestamps, gimbal angles at or past their stops)
    it returns a finite ``u`` inside the box and rate limits around the last applied input, and
    sets ``status`` (:class:`covg_jax.guard.Status`: ok, degraded or safe_stop, with reasons).
    Only ``ok`` samples feed the TD rule (eq. 47), which keeps adapting the critic online
    (``critic`` shows the current ``P_risk, P_safe``). Wrong argument *structure* raises
    :class:`covg_jax.guard.ObservationError` (a ``ValueError``) naming the argument.

    Two interchangeable paths run the same core computation: ``use_function=False`` jits
    ``controller.step`` with the bundle's parameters; ``use_function=True`` calls the bundle's
    serialized ``jax.export`` function instead (its dtype is the bundle's).
    """

    def __init__(self, cfg: Config, params: ctl.ControllerParams, manifest: dict | None = None, dtype=jnp.float64,
                 exported=None, s_star=None, Z_star=None, max_gap_steps: float | None = None,
                 guard_settings: guard.GuardSettings | None = None):
        self.cfg = cfg
        self.manifest = manifest or {}
        self.dtype = jnp.dtype(dtype)
        self.np_dtype = np.dtype(self.dtype.name)
        self.params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, self.dtype), params)
        self.exported = exported
        g = guard_settings or guard.GuardSettings()
        if max_gap_steps is not None:
            g = dataclasses.replace(g, max_gap_steps=float(max_gap_steps))
        self.guard = g
        self.max_gap = g.max_gap_steps * cfg.sim.dt
        # beam angles once (not an eager linspace per step): in the controller dtype for the scan,
        # as float64 for the guard's geometry
        # the robot model once for this controller (model.system), handed to every step
        self.system = System.from_config(cfg, self.dtype)
        self._scan_angles = np.asarray(self.system.beam_angles, self.np_dtype)
        self._beam_angles = self._scan_angles.astype(np.float64)
        a = cfg.controller.adp
        self._learns = bool(a.enabled and a.alpha_td > 0)
        if s_star is None or Z_star is None:
            from covg_jax.model.scene import scene_from_config

            sc = scene_from_config(cfg, self.dtype)
            s_star = sc.s_star if s_star is None else s_star
            Z_star = sc.Z_star if Z_star is None else Z_star
        self.s_star = jnp.asarray(s_star, self.dtype)
        self.Z_star = jnp.asarray(Z_star, self.dtype)
        # the controller state's leaves are committed device arrays throughout, as the step's outputs
        # are: the initial state and the guard's replacements are put there too (_device), so the
        # jitted call's signature (which includes committed-ness) never changes: one compile
        self._dev = jax.devices()[0]
        self._false = self._device(False)
        cfg_, sy = cfg, self.system
        self._init = jax.jit(lambda p, o: ctl.init_state(cfg_, p, o, self.dtype))
        if exported is None:
            def step(p, c, o, ss, zs):  # the same outputs as the serialized function
                u, c1, info = ctl.step(cfg_, p, c, o, ss, zs, sy)
                return u, c1, {"kappa": info.kappa, "td_delta": info.td_delta, "qp_status": info.qp_status, "flags": info.flags}

            # the controller state stays where the step left it (device arrays, no host round trip
            # of its ~40 leaves per sample; see _device)
            self._jit_step = self._step = jax.jit(step)
        else:
            _, avals, (tp, tcs, to, n_p, n_c, n_o) = flat_step(cfg, self.dtype)
            if [(tuple(a.shape), a.dtype) for a in exported.in_avals] != [(tuple(a.shape), a.dtype) for a in avals]:
                # a function serialized for another layout of the controller state (or parameters)
                raise BundleError(f"the bundle's serialized step takes {len(exported.in_avals)} inputs, this library's "
                                  f"step {len(avals)} of other shapes or dtypes (its controller state changed since the bundle was written): "
                                  "re-serialize it with `python -m covg_jax.bundle refresh BUNDLE`")
            self._treedefs = (tcs, n_c)
            call = self._call = jax.jit(exported.call)
            # uniform argument kinds: the jitted exported call keys its cache on them too (numpy vs
            # device arrays), and a mix recompiled it (seconds) the first time the guard replaced a
            # state leaf; the state's leaves are committed device arrays throughout (_device), the
            # observation's and the parameters' host arrays
            self._flat_params = [np.asarray(a) for a in jax.tree_util.tree_leaves(self.params)]

            def step(p, c, o, ss, zs):  # state leaves as the last call left them (device arrays), the observation's from the host
                outs = call(*self._flat_params, *jax.tree_util.tree_leaves(c), *jax.tree_util.tree_leaves(o), ss, zs)
                u = outs[0]
                c1 = jax.tree_util.tree_unflatten(tcs, outs[1:1 + n_c])
                return u, c1, dict(zip(("kappa", "td_delta", "qp_status", "flags"), outs[1 + n_c:]))

            self._step = step
        self.reset()

    def _device(self, tree):
        """``tree``'s leaves as committed arrays on the controller's device (the step's outputs are)."""
        return jax.device_put(tree, self._dev)

    @classmethod
    def load(cls, bundle: str | Path, use_function: bool = False, dtype=None, **kw) -> "OnlineController":
        """Load a verified bundle. ``dtype`` defaults to the bundle's (``manifest["dtype"]``)."""
        man = read_manifest(bundle)
        dt = dtype or man.get("dtype", "float64")
        dt = jnp.dtype(dt)
        if dt == jnp.float64:
            jax.config.update("jax_enable_x64", True)
        man, cfg, params = load_bundle(bundle, dt)
        exported = None
        if use_function:
            exported = load_function(bundle, man, dt.name)
        return cls(cfg, params, man, dt, exported, **kw)

    def reset(self, s_star=None, Z_star=None) -> None:
        """Start a new episode (the next ``step`` initialises the controller state from its
        observation, as the simulator does); optionally set new desired features ``s*`` (8,)."""
        if s_star is not None:
            self.s_star = jnp.asarray(s_star, self.dtype)
        if Z_star is not None:
            self.Z_star = jnp.asarray(Z_star, self.dtype)
        self.state = None
        self.last_time = None
        self.last_info = None
        self.status = guard.Status(guard.OK, ())
        self.steps = 0
        self.learned_steps = 0  # samples whose transition fed the TD update
        self.gaps = 0
        self.reason_counts: dict[str, int] = {}
        self.u_applied = np.zeros(4)
        self._last_gimbal = np.zeros(2)
        self._last_pose = np.zeros(3)
        self._search_target: tuple[float, float] | None = None
        self._last_seen: float | None = None
        self._first_time: float | None = None
        self._clock_stalls = 0

    @property
    def critic(self) -> tuple[np.ndarray, np.ndarray]:
        """Current (online-adapted) ``(P_risk, P_safe)``."""
        c = self.params.critic if self.state is None else self.state.critic
        return np.asarray(adp.p_risk(c)), np.asarray(adp.p_safe(c))

    def _observation(self, clean: guard.CleanObservation) -> ctl.Observation:
        """The core step's observation; numpy leaves (the jitted call transfers them at once)."""
        dt = self.np_dtype
        scan = scan_from_ranges(self.cfg, clean.ranges, dt, self._scan_angles)
        state = np.concatenate([clean.base_pose, clean.gimbal]).astype(dt)
        return ctl.Observation(s=clean.s.astype(dt), visible=clean.visible, lidar=scan, state=state)

    def _finish(self, u: np.ndarray, reasons: list, flags: int, learned: bool, detail: dict) -> np.ndarray:
        reasons = list(dict.fromkeys(reasons))
        for r in reasons:
            self.reason_counts[r] = self.reason_counts.get(r, 0) + 1
        self.status = guard.Status(guard.level_of(reasons), tuple(reasons), flags, learned, detail)
        self.u_applied = u
        self.steps += 1
        self.learned_steps += int(learned)
        return u.copy()

    def step(self, pixels, gimbal, timestamp: float, base_pose=(0.0, 0.0, 0.0), lidar_ranges=None, lidar_points=None,
             visible=None) -> np.ndarray:
        """One guarded control step at ``timestamp`` (s): returns ``u = [v, omega, psi_dot, phi_dot]``
        (float64, always finite and inside the limits); ``status`` says what happened.

        ``pixels`` (8,) or (4, 2) [u, v] (NaN, or ``None`` for no detection = not seen);
        ``visible`` an optional (4,) mask; ``gimbal`` [pan psi, tilt phi] (rad) encoders;
        ``base_pose`` [x, y, theta] odometry; the lidar as ``lidar_ranges`` (B,) on the configured
        beams (REP 117: +inf no return, -inf too close, NaN invalid) or ``lidar_points`` (P, 2) in
        the lidar frame; neither means no scan (``lidar_missing``, the base stops)."""
        g, cfg = self.guard, self.cfg
        if lidar_ranges is not None and lidar_points is not None:
            raise guard.ObservationError("lidar: give one of lidar_ranges (per beam) or lidar_points (P, 2), not both")
        if lidar_points is not None:
            pts = guard.as_floats(lidar_points, "lidar_points", None)
            if pts.shape[0] % 2:
                raise guard.ObservationError(f"lidar_points: expected (P, 2) coordinates, got shape {np.shape(lidar_points)}")
            lidar_ranges = ranges_from_points(cfg, pts.reshape(-1, 2), np.float64)  # max_range = no hit
        clean = guard.check_observation(cfg, g, pixels, gimbal, base_pose, lidar_ranges, visible,
                                        self._last_gimbal, self._last_pose, self._beam_angles)
        reasons, detail = list(clean.reasons), clean.detail
        try:
            t = float(timestamp)
        except (TypeError, ValueError):
            raise guard.ObservationError(f"timestamp: expected a number of seconds, got {timestamp!r}") from None
        # --- time: skip a sample that brings no new time, re-anchor after a backwards jump
        skip = drop_transition = False
        if not np.isfinite(t):
            reasons.append("timestamp_nonfinite")
            skip = True
        elif self.last_time is not None:
            if t == self.last_time:
                reasons.append("timestamp_repeated")
                skip = True
            elif t < self.last_time:
                reasons.append("timestamp_backwards")
                drop_transition = True
                self._last_seen = None if self._last_seen is None else t  # the lost timer restarts on the new clock
                self._first_time = t
            elif t - self.last_time > self.max_gap:
                reasons.append("timestamp_gap")
                drop_transition = True
                self.gaps += 1
        if skip:
            self._clock_stalls += 1
            if self._clock_stalls > g.max_clock_stalls:
                reasons.append("clock_stalled")
            u = guard.shape_command(cfg, g, self.u_applied, reasons, detail, clean.gimbal, clean.base_pose, self._search_target)
            return self._finish(guard.limit_input(u, self.u_applied, cfg), reasons, 0, False, detail)
        self._clock_stalls = 0
        if self._first_time is None:
            self._first_time = t
        seen = "target_lost" not in reasons
        if not seen:
            since = t - (self._last_seen if self._last_seen is not None else self._first_time)
            detail["lost_for_s"] = since
            if since > g.lost_timeout_s:
                reasons.append("target_lost_timeout")
        if self.last_time is not None and "odometry_nonfinite" not in reasons:
            reach = g.max_odometry_jump_m + cfg.robot.v_max * abs(t - self.last_time)
            jump = float(np.hypot(*(clean.base_pose[:2] - self._last_pose[:2])))
            if not jump <= reach:
                reasons.append("odometry_jump")
                detail["odometry_jump_m"] = jump
        if "gimbal_nonfinite" not in reasons:
            self._last_gimbal = clean.gimbal
        if "odometry_nonfinite" not in reasons:
            self._last_pose = clean.base_pose
        # --- the core step; only a clean sample is learned from
        sample_ok = not reasons
        obs = self._observation(clean)
        if self.state is None:
            self.state = self._device(self._init(self.params, obs))
        elif drop_transition or not sample_ok:
            self.state = self.state.replace(has_prev=self._false)
        learned = bool(self._learns and bool(self.state.has_prev))
        prev_critic, prev_eig = self.state.critic, self.state.critic_eig
        u_core, new_state, info = self._step(self.params, self.state, obs, self.s_star, self.Z_star)
        self.last_info = info
        flags = int(info["flags"])
        if flags & ctl.FLAG_QP_FAILED:
            reasons.append("qp_fallback")
        u_core = np.asarray(u_core, np.float64)
        if not np.all(np.isfinite(u_core)):
            reasons.append("controller_output_nonfinite")
        if learned and not guard.critic_ok(np.asarray(new_state.critic.L_risk), np.asarray(new_state.critic.L_safe), g,
                                           np.asarray(new_state.critic_eig.log_eigs)):
            new_state = new_state.replace(critic=prev_critic, critic_eig=prev_eig)
            reasons.append("td_rejected")
            learned = False
        if seen:
            pose = np.concatenate([clean.base_pose, clean.gimbal])
            self._search_target = (guard.target_azimuth(cfg, pose, clean.s, clean.visible), float(clean.gimbal[1]))
            self._last_seen = t
        # --- the mode the reasons imply, then the hard limits around the applied input
        u_cmd = guard.shape_command(cfg, g, u_core, reasons, detail, clean.gimbal, clean.base_pose, self._search_target)
        u = guard.limit_input(u_cmd, self.u_applied, cfg)
        overridden = bool(np.any(np.abs(u - np.where(np.isfinite(u_core), u_core, np.inf)) > 1e-6 * (1.0 + np.abs(u))))
        if overridden:
            new_state = new_state.replace(u_last=self._device(u.astype(self.np_dtype)), plan_ok=self._false)
        if reasons or overridden:  # the transition out of this sample is not learned from either
            new_state = new_state.replace(has_prev=self._false)
        self.state = new_state
        self.last_time = t
        return self._finish(u, reasons, flags, learned, detail)

