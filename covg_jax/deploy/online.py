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

from covg_jax.bundle import STEP_INFO, BundleError, deployed_step, initial_carry, load_bundle, load_function, read_manifest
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
        # The deployed step (bundle.deployed_step): the carry (u, controller state, diagnostics)
        # packed one buffer per dtype, so a call returns 3 buffers instead of ~45 (control/
        # packing.py). The carry stays where the step left it (committed device arrays, no host
        # round trip), as do the parameters; the observation's leaves come from the host. Every
        # argument keeps its kind (committed device array or numpy) from call to call, so the
        # jitted call never recompiles (the guard's replacements are put on the device too).
        self._dev = jax.devices()[0]
        # a host buffer to the device as a committed array: a jitted copy (~13 us; device_put ~80-120 us)
        self._put = jax.jit(lambda buf: buf, out_shardings=jax.sharding.SingleDeviceSharding(self._dev))
        f, avals, self._layout, _ = deployed_step(cfg, self.dtype, None if exported is not None else self.system)
        self._flat_params = [self._device(a) for a in jax.tree_util.tree_leaves(self.params)]
        layout, cfg_, dtype = self._layout, cfg, self.dtype
        self._init = jax.jit(lambda p, o: initial_carry(layout, ctl.init_state(cfg_, p, o, dtype)))
        if exported is None:
            self._call = jax.jit(f)
        else:
            if [(tuple(a.shape), a.dtype) for a in exported.in_avals] != [(tuple(a.shape), a.dtype) for a in avals]:
                # a function serialized for another layout of the controller state (or parameters)
                raise BundleError(f"the bundle's serialized step takes {len(exported.in_avals)} inputs, this library's "
                                  f"step {len(avals)} of other shapes or dtypes (its controller state changed since the bundle was written): "
                                  "re-serialize it with `python -m covg_jax.bundle refresh BUNDLE`")
            self._call = jax.jit(exported.call)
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
        self._set_carry(None)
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
    def state(self) -> ctl.ControllerState | None:
        """The controller state the next step starts from (read-only numpy views of the carry;
        None before the first step)."""
        if self._carry is None:
            return None
        if self._view is None:
            self._view = self._layout.unpack_host(self._host_copy())
        return self._view[1]

    def _host_copy(self) -> list[np.ndarray]:
        """Host copies of the carry's buffers (fetched once per carry)."""
        if self._host is None:
            self._host = self._layout.host(self._carry)
        return self._host

    def _set_carry(self, carry, host=None) -> None:
        """The next step's carry (device buffers) and, where known, their host copies."""
        self._carry, self._host, self._view = carry, host, None

    def _with_state(self, carry, host, **fields) -> None:
        """Make ``carry`` (host copies ``host``) with the controller state's ``fields`` replaced the
        next step's carry (the guard's interventions): only the buffers holding a replaced leaf go
        back to the device (``has_prev``, cleared on every sample with a reason: the 11 booleans)."""
        new_host, touched = self._layout.replace_host(host, {f"1.{k}": v for k, v in fields.items()})
        self._set_carry(tuple(self._put(new_host[b]) if b in touched else a for b, a in enumerate(carry)), new_host)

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
            with np.errstate(over="ignore"):  # poses near the float range: an infinite jump, flagged below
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
        if self._carry is None:
            self._set_carry(self._device(self._init(self.params, obs)))
        L = self._layout
        if drop_transition or not sample_ok:
            self._with_state(self._carry, self._host_copy(), has_prev=np.asarray(False))
        has_prev = bool(L.leaf(self._host_copy(), "1.has_prev"))
        learned = bool(self._learns and has_prev)
        out = self._call(*self._flat_params, *self._carry, *jax.tree_util.tree_leaves(obs), self.s_star, self.Z_star)
        host = L.host(out)  # the hot path reads the few leaves it needs (the whole tree on demand: state)
        u_core = L.leaf(host, "0")
        self.last_info = info = {k: L.leaf(host, f"2.{k}") for k in STEP_INFO}
        flags = int(info["flags"])
        if flags & ctl.FLAG_QP_FAILED:
            reasons.append("qp_fallback")
        u_core = np.asarray(u_core, np.float64)
        if not np.all(np.isfinite(u_core)):
            reasons.append("controller_output_nonfinite")
        fix = {}
        if learned and not guard.critic_stats_ok(info["critic_spread"], info["critic_asym"], g):
            old_state = self.state  # the carry this step started from
            fix.update(critic=old_state.critic, critic_eig=old_state.critic_eig)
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
            fix.update(u_last=u.astype(self.np_dtype), plan_ok=np.asarray(False))
        if reasons or overridden:  # the transition out of this sample is not learned from either
            fix.update(has_prev=np.asarray(False))
        if fix:
            self._with_state(out, host, **fix)
        else:
            self._set_carry(out, host)
        self.last_time = t
        return self._finish(u, reasons, flags, learned, detail)

