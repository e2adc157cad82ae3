"""Guards of the online controller: what ``OnlineController.step`` does with the observations a
real pipeline produces (docs/online.md, "Guarded step").

A robot loop meets bad data every day: a lost marker corner, NaN from the detector, an empty or
saturated lidar scan, a repeated timestamp, a gimbal at its stop. The CoVG-MPC step
(``controller.step``) already sanitises non-finite values; this module adds what only the host
side can judge (timestamps, shapes, the history of the target) and turns every case into

* an input ``u = [v, omega, psi_dot, phi_dot]`` that is finite and inside the box (eq. 2) and
  rate limits around the previously *applied* input, always;
* a :class:`Status`: ``ok``, ``degraded`` (the controller runs in a reduced mode) or
  ``safe_stop`` (the base brakes to rest at its rate limit), with the reasons (:data:`REASONS`).

Only ``ok`` samples feed the TD update (eq. 47) and the depth update: any reason blocks learning
on the transitions into and out of that sample, so invalid data never reaches the critic; and a
critic that comes back non-finite or outside its condition bound is rejected (reason
``td_rejected``), keeping the previous one.

Everything here is plain numpy on a few dozen numbers (microseconds); the jitted controller step
stays the only heavy call. Structural misuse (``pixels`` not 8 numbers, a 3-vector gimbal, text
where numbers belong) raises :class:`ObservationError` naming the argument; data values never
raise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from covg_jax.config import Config

OK, DEGRADED, SAFE_STOP = "ok", "degraded", "safe_stop"
_RANK = {OK: 0, DEGRADED: 1, SAFE_STOP: 2}

# reason -> (level, what the controller does); the table of docs/online.md
REASONS: dict[str, tuple[str, str]] = {
    "pixels_nonfinite": (DEGRADED, "NaN/inf pixels: those features are treated as not seen"),
    "features_masked": (DEGRADED, "the detector's mask drops some features: the controller runs on the others"),
    "features_outside_image": (DEGRADED, "pixels outside the image: those features are treated as not seen"),
    "target_lost": (DEGRADED, "no usable feature: the base brakes to rest, the gimbal searches toward the last seen target azimuth"),
    "target_lost_timeout": (SAFE_STOP, "target not seen for guard.lost_timeout_s: base at rest, gimbal holds"),
    "lidar_missing": (SAFE_STOP, "no scan given: the base brakes to rest (the gimbal keeps tracking)"),
    "lidar_empty": (SAFE_STOP, "a scan with no beams: the base brakes to rest (the gimbal keeps tracking)"),
    "lidar_beam_count": (SAFE_STOP, "a scan whose beam count is not lidar.num_beams: the base brakes to rest"),
    "lidar_invalid": (SAFE_STOP, "more than guard.max_invalid_beam_fraction of the beams are NaN/negative: the base brakes to rest"),
    "lidar_invalid_beams": (DEGRADED, "some NaN/negative beams: treated as no-hit beams"),
    "lidar_no_returns": (DEGRADED, "no beam returns (all inf or beyond max_range; blind or open space): base speed capped at guard.blind_speed"),
    "obstacle_inside_safety_radius": (SAFE_STOP, "a return in front closer than r_f (or -inf, too close to measure): the base brakes and turns in place away from it"),
    "obstacle_close_behind": (DEGRADED, "a return beside/behind closer than r_f: forward motion (away from it) is allowed"),
    "gimbal_nonfinite": (SAFE_STOP, "NaN/inf gimbal encoders: base brakes, gimbal holds; the last good angles are used"),
    "gimbal_beyond_limit": (DEGRADED, "an encoder beyond its stop: clamped to the limit, no rate further out"),
    "gimbal_at_limit": (DEGRADED, "a gimbal axis at its stop: no rate further out"),
    "odometry_nonfinite": (SAFE_STOP, "NaN/inf base pose: base brakes; the last good pose is used"),
    "odometry_jump": (DEGRADED, "the base pose moved farther than guard.max_odometry_jump_m plus v_max times the elapsed time: used, not learned from"),
    "timestamp_nonfinite": (DEGRADED, "NaN/inf timestamp: the sample is skipped, the last applied input is held"),
    "timestamp_repeated": (DEGRADED, "the same timestamp again: the sample is skipped, the last applied input is held"),
    "clock_stalled": (SAFE_STOP, "more than guard.max_clock_stalls samples without a new timestamp: the base brakes, gimbal holds"),
    "timestamp_backwards": (DEGRADED, "time went backwards: the clock is re-anchored, no TD/depth update across it"),
    "timestamp_gap": (DEGRADED, "a gap over guard.max_gap_steps samples: no TD/depth update across it"),
    "qp_fallback": (DEGRADED, "the QP failed: the controller's fallback input (previous plan or stop-and-track)"),
    "controller_output_nonfinite": (SAFE_STOP, "the step returned a non-finite input: base brakes, gimbal holds"),
    "td_rejected": (DEGRADED, "the TD update gave a non-finite or ill-conditioned critic: the previous critic is kept"),
}

# the range given to a -inf beam (REP 117: an object closer than the sensor's minimum range)
TOO_CLOSE_M = 0.01

# reasons for which the gimbal holds still (rates braked to zero)
_HOLD_GIMBAL = {"gimbal_nonfinite", "clock_stalled", "controller_output_nonfinite", "target_lost_timeout"}


class ObservationError(ValueError):
    """An argument of ``OnlineController.step`` has the wrong structure (names the argument)."""


@dataclass(frozen=True)
class GuardSettings:
    """Thresholds of the guarded step (defaults suit the paper robot at 20-50 Hz)."""

    max_gap_steps: float = 5.0  # a sample later than this many sim.dt drops the transition
    max_clock_stalls: int = 3  # consecutive samples without a new timestamp before clock_stalled
    lost_timeout_s: float = 10.0  # searching longer than this -> target_lost_timeout
    min_features: int = 1  # fewer usable features -> target_lost
    search_gain: float = 2.0  # 1/s, gimbal search toward the last seen target direction
    search_rate: float = 0.8  # rad/s, largest search rate
    blind_speed: float = 0.1  # m/s, speed cap while no beam returns
    max_invalid_beam_fraction: float = 0.25
    turn_rate: float = 0.4  # rad/s, in-place turn away from an intrusion in front
    limit_tol: float = 1e-3  # rad: an axis this close to its stop is "at its limit"
    max_odometry_jump_m: float = 0.5  # pose jumps beyond this (plus v_max * elapsed) are flagged
    log_eig_span_max: float = 12.0 + 1e-6  # critic: largest eig(L) - smallest (adp.TDSettings bound)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ValueError(f"guard.{f.name}: must be a finite number >= 0 (got {v!r})")
        if self.min_features < 1 or self.min_features > 4:
            raise ValueError(f"guard.min_features: must be in 1..4 (got {self.min_features!r})")
        if self.max_invalid_beam_fraction > 1:
            raise ValueError(f"guard.max_invalid_beam_fraction: must be <= 1 (got {self.max_invalid_beam_fraction!r})")


@dataclass(frozen=True)
class Status:
    """What one guarded step did: ``level`` (ok / degraded / safe_stop), the ``reasons`` (keys of
    :data:`REASONS`), ``flags`` (``controller.FLAG_*`` of the core step, 0 when it did not run),
    ``learned`` (the TD update ran on this sample) and ``detail`` (numbers behind the reasons)."""

    level: str
    reasons: tuple[str, ...]
    flags: int = 0
    learned: bool = False
    detail: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.level == OK

    @property
    def safe_stop(self) -> bool:
        return self.level == SAFE_STOP

    def __str__(self) -> str:
        return self.level if not self.reasons else f"{self.level} ({', '.join(self.reasons)})"


def level_of(reasons) -> str:
    lv = OK
    for r in reasons:
        l2 = REASONS[r][0]
        if _RANK[l2] > _RANK[lv]:
            lv = l2
    return lv


def as_floats(value, name: str, n: int | None, allow_none: bool = False) -> np.ndarray | None:
    if value is None:
        if allow_none:
            return None
        raise ObservationError(f"{name}: required (got None)")
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ObservationError(f"{name}: expected numbers, got {type(value).__name__} ({e})") from None
    if n is not None and a.shape[0] != n:
        raise ObservationError(f"{name}: expected {n} values, got shape {np.shape(value)}")
    return a


@dataclass
class CleanObservation:
    """A checked observation: invalid pixels are NaN with ``visible`` False; ranges use inf for
    no-hit (NaN/negative beams become no-hit, -inf a hit at 0 m); angles clamped to the stops."""

    s: np.ndarray  # (8,)
    visible: np.ndarray  # (4,)
    ranges: np.ndarray  # (B,)
    gimbal: np.ndarray  # (2,)
    base_pose: np.ndarray  # (3,)
    reasons: list
    detail: dict
    lidar_ok: bool  # the scan can be used for obstacle avoidance


def check_observation(cfg: Config, g: GuardSettings, pixels, gimbal, base_pose, lidar_ranges, visible,
                      last_gimbal: np.ndarray, last_pose: np.ndarray, beam_angles: np.ndarray) -> CleanObservation:
    """Validate and clean one observation (structure errors raise :class:`ObservationError`);
    ``beam_angles`` are ``lidar.beam_angles`` of the config, ``last_*`` the last good encoders."""
    reasons: list[str] = []
    detail: dict = {}
    # --- pixels and mask
    s = as_floats(pixels, "pixels", 8, allow_none=True)
    s = np.full(8, np.nan) if s is None else s.copy()
    if visible is None:
        vis = np.ones(4, bool)
    else:
        try:
            vis = np.asarray(visible).reshape(-1)
        except (TypeError, ValueError) as e:
            raise ObservationError(f"visible: expected 4 booleans ({e})") from None
        if vis.shape[0] != 4:
            raise ObservationError(f"visible: expected 4 booleans, got shape {np.shape(visible)}")
        try:
            vis = vis.astype(bool)
        except (TypeError, ValueError) as e:
            raise ObservationError(f"visible: expected 4 booleans ({e})") from None
        if not vis.all():
            reasons.append("features_masked")
    uv = s.reshape(4, 2)
    finite = np.all(np.isfinite(uv), axis=1)
    if not finite.all() and not (pixels is None):
        reasons.append("pixels_nonfinite")
    inside = finite & (uv[:, 0] >= 0) & (uv[:, 0] <= cfg.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cfg.camera.height)
    if np.any(finite & ~inside):
        reasons.append("features_outside_image")
    vis = vis & inside
    uv[~vis] = np.nan
    detail["features_valid"] = int(vis.sum())
    if vis.sum() < g.min_features:
        reasons.append("target_lost")
    # --- gimbal and odometry
    gm = as_floats(gimbal, "gimbal", 2)
    bp = as_floats(base_pose, "base_pose", 3)
    R = cfg.robot
    if not np.all(np.isfinite(gm)):
        reasons.append("gimbal_nonfinite")
        gm = np.where(np.isfinite(gm), gm, last_gimbal)
    lo, hi = np.array([R.pan_min, R.tilt_min]), np.array([R.pan_max, R.tilt_max])
    if np.any((gm < lo) | (gm > hi)):
        reasons.append("gimbal_beyond_limit")
    gm = np.clip(gm, lo, hi)
    if "gimbal_beyond_limit" not in reasons and np.any((gm <= lo + g.limit_tol) | (gm >= hi - g.limit_tol)):
        reasons.append("gimbal_at_limit")
    if not np.all(np.isfinite(bp)):
        reasons.append("odometry_nonfinite")
        bp = np.where(np.isfinite(bp), bp, last_pose)
    # --- lidar (REP 117: +inf = no return within range, -inf = too close to measure, NaN = invalid)
    L = cfg.lidar
    lidar_ok = True
    if lidar_ranges is None:
        reasons.append("lidar_missing")
        r = np.full(L.num_beams, np.inf)
        lidar_ok = False
    else:
        r = as_floats(lidar_ranges, "lidar_ranges", None)
        if r.shape[0] == 0:
            reasons.append("lidar_empty")
            lidar_ok = False
            r = np.full(L.num_beams, np.inf)
        elif r.shape[0] != L.num_beams:
            reasons.append("lidar_beam_count")
            detail["lidar_beams"] = int(r.shape[0])
            lidar_ok = False
            r = np.full(L.num_beams, np.inf)
        else:
            r = r.copy()
            too_close = r == -np.inf
            invalid = np.isnan(r) | ((r < 0) & ~too_close)
            r[too_close] = TOO_CLOSE_M
            r[invalid] = np.inf
            frac = float(invalid.mean())
            detail["lidar_invalid_fraction"] = frac
            if frac > g.max_invalid_beam_fraction:
                reasons.append("lidar_invalid")
                lidar_ok = False
            elif frac > 0:
                reasons.append("lidar_invalid_beams")
            hit = r < L.max_range
            if lidar_ok and not hit.any():
                reasons.append("lidar_no_returns")
            if lidar_ok and hit.any():
                ang = beam_angles
                r_hit = np.where(hit, r, 0.0)  # no-return beams (+inf) masked below; inf * sin(0) would warn
                px = L.offset_x + r_hit * np.cos(ang)
                py = r_hit * np.sin(ang)
                d = np.where(hit, np.hypot(px, py), np.inf)
                j = int(np.argmin(d))
                detail["nearest_m"] = float(d[j])
                if d[j] < R.safety_radius:
                    detail["nearest_bearing"] = float(math.atan2(py[j], px[j]))
                    reasons.append("obstacle_inside_safety_radius" if px[j] > 0 else "obstacle_close_behind")
    return CleanObservation(s=uv.reshape(-1), visible=vis, ranges=r, gimbal=gm, base_pose=bp, reasons=reasons, detail=detail, lidar_ok=lidar_ok)


def limit_input(u, u_prev: np.ndarray, cfg: Config) -> np.ndarray:
    """Finite, inside the rate limits around ``u_prev`` and then the box (eq. 2) — the numpy twin
    of ``kinematics.saturate_input`` with a non-finite entry replaced by the previous value."""
    R = cfg.robot
    u = np.where(np.isfinite(u), u, u_prev)
    step = np.asarray(R.accel_max, np.float64) * cfg.sim.dt
    u = np.clip(u, u_prev - step, u_prev + step)
    lo = np.array([R.v_min, -R.omega_max, -R.pan_rate_max, -R.tilt_rate_max])
    hi = np.array([R.v_max, R.omega_max, R.pan_rate_max, R.tilt_rate_max])
    return np.clip(u, lo, hi)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def shape_command(cfg: Config, g: GuardSettings, u_ctrl, reasons, detail, gimbal: np.ndarray, base_pose: np.ndarray,
                  search_target: tuple[float, float] | None) -> np.ndarray:
    """The input the guard asks for in the mode the reasons imply (before :func:`limit_input`)."""
    u = np.array(u_ctrl, np.float64, copy=True)
    lv = level_of(reasons)
    rs = set(reasons)
    if not np.all(np.isfinite(u)):
        u = np.zeros(4)
    if lv == SAFE_STOP:
        u[0] = 0.0
        u[1] = 0.0
        if "obstacle_inside_safety_radius" in rs:  # turn in place away from the intrusion
            u[1] = -math.copysign(g.turn_rate, detail.get("nearest_bearing", 0.0) or 1.0)
    elif "target_lost" in rs:
        u[0] = 0.0
        u[1] = 0.0
    elif "lidar_no_returns" in rs:
        u[0] = min(u[0], g.blind_speed)
    if rs & _HOLD_GIMBAL:
        u[2:] = 0.0
    elif "target_lost" in rs:
        if search_target is None:
            u[2:] = 0.0
        else:
            az, tilt = search_target
            R = cfg.robot
            pan_des = float(np.clip(wrap(az - base_pose[2]), R.pan_min, R.pan_max))
            u[2] = float(np.clip(g.search_gain * (pan_des - gimbal[0]), -g.search_rate, g.search_rate))
            u[3] = float(np.clip(g.search_gain * (tilt - gimbal[1]), -g.search_rate, g.search_rate))
    R = cfg.robot
    for i, (lo, hi) in enumerate(((R.pan_min, R.pan_max), (R.tilt_min, R.tilt_max))):
        if gimbal[i] >= hi - g.limit_tol:
            u[2 + i] = min(u[2 + i], 0.0)
        if gimbal[i] <= lo + g.limit_tol:
            u[2 + i] = max(u[2 + i], 0.0)
    return u


def _r_opt() -> tuple:
    from covg_jax.model.kinematics import R_OPT

    return tuple(tuple(float(v) for v in row) for row in np.asarray(R_OPT, np.float64))


_R_OPT = _r_opt()


def target_azimuth(cfg: Config, state: np.ndarray, s: np.ndarray, visible: np.ndarray) -> float:
    """World azimuth of the camera ray through the centroid of the visible features (eq. 35):
    numpy twin of ``vicg.target_azimuth`` on ``kinematics.camera_pose`` (``wRc = Rz(theta + psi)
    Ry(phi) R_opt``; the offsets do not change a direction)."""
    C = cfg.camera
    uv = np.asarray(s, np.float64).reshape(4, 2)[np.asarray(visible, bool)]
    m = uv.mean(axis=0)
    xn, yn = (float(m[0]) - C.cx) / C.fx, (float(m[1]) - C.cy) / C.fy
    a, phi = float(state[2] + state[3]), float(state[4])
    # ray = Rz(a) Ry(phi) R_OPT [xn, yn, 1] in scalars (a few us where 3 x 3 numpy products took ~30)
    r = _R_OPT
    c0 = r[0][0] * xn + r[0][1] * yn + r[0][2]
    c1 = r[1][0] * xn + r[1][1] * yn + r[1][2]
    c2 = r[2][0] * xn + r[2][1] * yn + r[2][2]
    cp, sp = math.cos(phi), math.sin(phi)
    b0, b1 = cp * c0 + sp * c2, c1
    ca, sa = math.cos(a), math.sin(a)
    return math.atan2(sa * b0 + ca * b1, ca * b0 - sa * b1)


CRITIC_ASYM_MAX = 1e-6  # a log-critic's largest |L - L^T| relative to max(1, max|L|)


def critic_ok(L_risk: np.ndarray, L_safe: np.ndarray, g: GuardSettings, log_eigs: np.ndarray | None = None) -> bool:
    """Both log-critics finite, symmetric, and with eigenvalue spread <= ``log_eig_span_max``
    (so ``P = expm(L)`` is SPD with condition number <= exp(span)). ``log_eigs`` (2, n): the
    eigenvalues the controller state carries for the two logs (``ControllerState.critic_eig``, from
    which the next step builds P): the spread is read from them instead of a fresh ``eigvalsh``
    per log (the online step's guard, ~0.1 ms a sample)."""
    for i, L in enumerate((L_risk, L_safe)):
        L = np.asarray(L, np.float64)
        if not np.all(np.isfinite(L)) or np.max(np.abs(L - L.T)) > CRITIC_ASYM_MAX * max(1.0, np.max(np.abs(L))):
            return False
        w = np.linalg.eigvalsh(0.5 * (L + L.T)) if log_eigs is None else np.asarray(log_eigs[i], np.float64)
        if not np.all(np.isfinite(w)) or np.max(w) - np.min(w) > g.log_eig_span_max:
            return False
    return True


def critic_stats_ok(spread, asym, g: GuardSettings) -> bool:
    """:func:`critic_ok`'s verdict from ``adp.critic_health`` (the deployed step's ``critic_spread``
    and ``critic_asym``, computed on the device: two scalars compared instead of ~15 numpy calls
    per sample; a NaN fails both comparisons)."""
    return bool(float(spread) <= g.log_eig_span_max and float(asym) <= CRITIC_ASYM_MAX)
