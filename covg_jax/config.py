"""Typed, frozen configuration with strict YAML loading.

Every config section is a frozen dataclass (hashable, so a whole :class:`Config` can be a static
argument of ``jax.jit``). :func:`load_config` walks the dataclass tree and raises one
:class:`ConfigError` naming the dotted path and the offending value for

* an unknown key,
* a wrong type (``"0.5"`` where a number is expected, a list of the wrong length, ...),
* a missing required value,
* an out-of-range number (``fx <= 0``, a negative radius, ``horizon < 1``) or ``min > max``.

Range rules live in field metadata (``gt``, ``ge``, ``le``, ``lt``, ``length``, ``choices``) and
cross-field rules in each section's ``_check`` method, so the rule sits next to the field it guards.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A config value is unknown, missing, of the wrong type or out of range.

    ``path`` is the dotted path of the offending entry (``controller.horizon``), ``value`` the
    value found there.
    """

    def __init__(self, path: str, value: Any, reason: str):
        self.path = path
        self.value = value
        self.reason = reason
        super().__init__(f"{path}: {reason} (got {_short_repr(value)})")


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 4, 12, 12, 8, 80, 80


def _short_repr(value: Any) -> str:
    """``repr(value)``, abbreviated when it is long or too deeply nested to print (a fuzzed value
    must not turn an error report into a RecursionError or a megabyte message)."""
    try:
        r = repr(value)
        if len(r) <= 400:
            return r
    except (RecursionError, ValueError):  # ValueError: an int of more than 4300 digits
        pass
    try:
        r = _REPR.repr(value)
    except (RecursionError, ValueError):
        return f"<{type(value).__name__}>"
    return r if len(r) <= 400 else r[:380] + " ...(truncated)"


def _f(default: Any = dataclasses.MISSING, **rules: Any) -> Any:
    """A dataclass field with validation rules in its metadata."""
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=rules)


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics (eq. 3) and the image box used for visibility and FOV rows (eq. 40)."""

    fx: float = _f(gt=0.0)
    fy: float = _f(gt=0.0)
    cx: float = _f(ge=0.0)
    cy: float = _f(ge=0.0)
    width: int = _f(gt=0)
    height: int = _f(gt=0)
    border_px: float = _f(20.0, ge=0.0)  # FOV box margin: s_min = border, s_max = size - border
    min_depth: float = _f(0.05, gt=0.0)  # a point closer than this (or behind) is not visible
    interaction: str = _f("current", choices=("current", "desired", "mean"))

    def _check(self, path: str) -> None:
        if self.cx > self.width:
            raise ConfigError(f"{path}.cx", self.cx, f"principal point outside image width {self.width}")
        if self.cy > self.height:
            raise ConfigError(f"{path}.cy", self.cy, f"principal point outside image height {self.height}")
        if 2 * self.border_px >= min(self.width, self.height):
            raise ConfigError(f"{path}.border_px", self.border_px, "border leaves no image inside")


@dataclass(frozen=True)
class RobotConfig:
    """Base + pan-tilt geometry (frames in docs/conventions.md) and limits (eq. 1, 2, 8).

    Offsets: ``pan_offset`` is the pan-axis origin in the base frame b (x forward, y left, z up,
    origin on the ground under the base centre); ``tilt_offset`` the tilt-axis origin in the pan
    frame p; ``camera_offset`` the optical centre in the tilt frame t.
    """

    radius: float = _f(gt=0.0)  # r_rob (eq. 9)
    safety_buffer: float = _f(ge=0.0)  # rho_s, r_f = r_rob + rho_s
    pan_offset: tuple[float, float, float] = _f(length=3)
    tilt_offset: tuple[float, float, float] = _f((0.0, 0.0, 0.0), length=3)
    camera_offset: tuple[float, float, float] = _f((0.0, 0.0, 0.0), length=3)
    v_min: float = _f(0.0)
    v_max: float = _f(0.8)
    omega_max: float = _f(1.0, gt=0.0)
    pan_rate_max: float = _f(1.5, gt=0.0)
    tilt_rate_max: float = _f(1.5, gt=0.0)
    pan_min: float = _f(-2.6)
    pan_max: float = _f(2.6)
    tilt_min: float = _f(-1.2)
    tilt_max: float = _f(0.8)
    # rate limits: largest change of each input per second (|u_k - u_{k-1}| <= accel_max * dt)
    accel_max: tuple[float, float, float, float] = _f((1.5, 3.0, 6.0, 6.0), length=4, gt=0.0)

    @property
    def safety_radius(self) -> float:
        return self.radius + self.safety_buffer

    def _check(self, path: str) -> None:
        for lo, hi in (("v_min", "v_max"), ("pan_min", "pan_max"), ("tilt_min", "tilt_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(f"{path}.{lo}", getattr(self, lo), f"{lo} > {hi} = {getattr(self, hi)}")
        if not (self.tilt_min > -math.pi / 2 and self.tilt_max < math.pi / 2):
            raise ConfigError(f"{path}.tilt_min", (self.tilt_min, self.tilt_max), "tilt range must lie in (-pi/2, pi/2)")


@dataclass(frozen=True)
class LidarConfig:
    """2D forward lidar in the base plane (eq. 9-10)."""

    fov_deg: float = _f(180.0, gt=0.0, le=360.0)
    num_beams: int = _f(181, ge=1)
    max_range: float = _f(8.0, gt=0.0)
    range_noise_std: float = _f(0.0, ge=0.0)
    offset_x: float = _f(0.0)  # lidar origin on the base x axis (m)
    corridor_half_width: float = _f(0.45, gt=0.0)  # rho_v: the forward corridor is 2 rho_v wide


@dataclass(frozen=True)
class ObstacleConfig:
    """One convex obstacle piece. Non-convex obstacles are unions of pieces.

    kind ``circle``: ``center`` and ``radius``. kind ``box``: ``center``, ``size`` (length, width) and
    ``yaw`` (rad). kind ``polygon``: ``vertices`` of a convex polygon (counter-clockwise or not).
    """

    kind: str = _f(choices=("circle", "box", "polygon"))
    center: tuple[float, float] = _f((0.0, 0.0), length=2)
    radius: float = _f(0.0, ge=0.0)
    size: tuple[float, float] = _f((0.0, 0.0), length=2, ge=0.0)
    yaw: float = _f(0.0)
    vertices: tuple[tuple[float, float], ...] = _f(())

    def _check(self, path: str) -> None:
        if self.kind == "circle" and self.radius <= 0:
            raise ConfigError(f"{path}.radius", self.radius, "a circle needs radius > 0")
        if self.kind == "box" and min(self.size) <= 0:
            raise ConfigError(f"{path}.size", self.size, "a box needs positive length and width")
        if self.kind == "polygon":
            if len(self.vertices) < 3:
                raise ConfigError(f"{path}.vertices", self.vertices, "a polygon needs >= 3 vertices")
            for i, v in enumerate(self.vertices):
                if len(v) != 2:
                    raise ConfigError(f"{path}.vertices[{i}]", v, "a vertex is [x, y]")
            if not _is_convex(self.vertices):
                raise ConfigError(f"{path}.vertices", self.vertices, "polygon must be convex (split a non-convex one into pieces)")


def _is_convex(vertices: tuple[tuple[float, float], ...]) -> bool:
    n = len(vertices)
    signs = set()
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = vertices[i], vertices[(i + 1) % n], vertices[(i + 2) % n]
        cross = (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1)
        if abs(cross) > 1e-12:
            signs.add(cross > 0)
    return len(signs) == 1


@dataclass(frozen=True)
class TargetMotionConfig:
    """Target motion: offset(t) = velocity * t + piecewise-linear waypoints (held after the last)."""

    velocity: tuple[float, float, float] = _f((0.0, 0.0, 0.0), length=3)
    waypoint_times: tuple[float, ...] = _f(())
    waypoint_offsets: tuple[tuple[float, float, float], ...] = _f(())

    def _check(self, path: str) -> None:
        if len(self.waypoint_times) != len(self.waypoint_offsets):
            raise ConfigError(f"{path}.waypoint_times", self.waypoint_times, "needs one time per waypoint offset")
        for i, w in enumerate(self.waypoint_offsets):
            if len(w) != 3:
                raise ConfigError(f"{path}.waypoint_offsets[{i}]", w, "an offset is [x, y, z]")
        if any(b <= a for a, b in zip(self.waypoint_times, self.waypoint_times[1:])):
            raise ConfigError(f"{path}.waypoint_times", self.waypoint_times, "times must increase strictly")


@dataclass(frozen=True)
class RandomSceneConfig:
    """Randomized scene generation for sweeps (used by ``scene.sample_scene``)."""

    num_obstacles_min: int = _f(2, ge=0)
    num_obstacles_max: int = _f(5, ge=0)
    box_fraction: float = _f(0.5, ge=0.0, le=1.0)  # share of obstacles that are boxes (rest circles)
    radius_min: float = _f(0.2, gt=0.0)
    radius_max: float = _f(0.5, gt=0.0)
    box_side_min: float = _f(0.3, gt=0.0)
    box_side_max: float = _f(1.2, gt=0.0)
    lateral_spread: float = _f(1.2, ge=0.0)  # obstacle centres within +-spread of the start-goal line
    along_min: float = _f(0.25, ge=0.0, le=1.0)  # obstacles between these fractions of start->goal
    along_max: float = _f(0.75, ge=0.0, le=1.0)
    start_clearance: float = _f(0.3, ge=0.0)  # extra free radius around start and goal
    start_xy_jitter: float = _f(0.5, ge=0.0)
    start_heading_jitter: float = _f(0.4, ge=0.0)
    target_xy_jitter: float = _f(1.0, ge=0.0)
    target_yaw_jitter: float = _f(0.3, ge=0.0)
    pointing_jitter: float = _f(0.05, ge=0.0)  # rad of noise on the initial gimbal pointing
    candidates: int = _f(8, ge=1)  # start poses drawn per scene; the first usable one is kept

    def _check(self, path: str) -> None:
        for lo, hi in (
            ("num_obstacles_min", "num_obstacles_max"),
            ("radius_min", "radius_max"),
            ("box_side_min", "box_side_max"),
            ("along_min", "along_max"),
        ):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(f"{path}.{lo}", getattr(self, lo), f"{lo} > {hi} = {getattr(self, hi)}")


@dataclass(frozen=True)
class SceneConfig:
    """The scene: target points (eq. 48), goal state giving s*, start state, obstacles."""

    target_points: tuple[tuple[float, ...], ...] = _f()  # 3 rows x 4 columns, world frame (eq. 48)
    start_state: tuple[float, float, float, float, float] = _f(length=5)  # [x, y, theta, psi, phi]
    desired_state: tuple[float, float, float, float, float] = _f(length=5)  # s* = project(target | this state)
    point_gimbal_at_target: bool = True  # start/desired pan-tilt replaced by the angles that point at the centroid
    max_obstacles: int = _f(8, ge=1)  # static padding: circles and polygons each up to this count
    max_vertices: int = _f(8, ge=3)  # static padding of polygon vertices
    obstacles: tuple[ObstacleConfig, ...] = _f(())
    motion: TargetMotionConfig = TargetMotionConfig()
    random: RandomSceneConfig = RandomSceneConfig()

    def _check(self, path: str) -> None:
        pts = self.target_points
        if len(pts) != 3 or any(len(r) != 4 for r in pts):
            raise ConfigError(f"{path}.target_points", pts, "must be 3 rows (x, y, z) of 4 points")
        if self.random.num_obstacles_max > self.max_obstacles:
            raise ConfigError(f"{path}.random.num_obstacles_max", self.random.num_obstacles_max, f"exceeds max_obstacles = {self.max_obstacles}")
        kinds = [o.kind for o in self.obstacles]
        for kind in ("circle", "polygon"):
            count = sum(1 for k in kinds if (k == "circle") == (kind == "circle"))
            if count > self.max_obstacles:
                raise ConfigError(f"{path}.obstacles", len(self.obstacles), f"more {kind} pieces than max_obstacles = {self.max_obstacles}")
        for i, o in enumerate(self.obstacles):
            if o.kind == "polygon" and len(o.vertices) > self.max_vertices:
                raise ConfigError(f"{path}.obstacles[{i}].vertices", len(o.vertices), f"more than max_vertices = {self.max_vertices}")


@dataclass(frozen=True)
class DepthConfig:
    """Online Broyden-type depth estimate (paper A section II.A); see ``depth.py``."""

    z_init: float = _f(2.0, gt=0.0)
    z_min: float = _f(0.1, gt=0.0)
    z_max: float = _f(20.0, gt=0.0)
    gain: float = _f(0.5, gt=0.0, le=1.0)
    min_excitation: float = _f(1e-3, ge=0.0)  # pixels of translational flow below which no update

    def _check(self, path: str) -> None:
        if self.z_min > self.z_max:
            raise ConfigError(f"{path}.z_min", self.z_min, f"z_min > z_max = {self.z_max}")
        if not self.z_min <= self.z_init <= self.z_max:
            raise ConfigError(f"{path}.z_init", self.z_init, f"must lie in [z_min, z_max] = [{self.z_min}, {self.z_max}]")


@dataclass(frozen=True)
class VICGConfig:
    """Virtual Imaging Constraint Guidance gains (eq. 26-36)."""

    s_v: float = _f(1.5, gt=0.0)  # look-ahead distance of the virtual plane (m)
    k_a: float = _f(0.5, gt=0.0)  # attraction gain (eq. 31)
    k_vicg: float = _f(1.2, gt=0.0)  # repulsion gain k_vic (eq. 32)
    k_p: float = _f(1.0, gt=0.0)  # intrusion exponent gain (eq. 29)
    eps: float = _f(0.05, gt=0.0)  # (eq. 29)
    sector_deg: float = _f(70.0, gt=0.0, le=180.0)  # half-angle of the forward sector
    sector_ramp_deg: float = _f(15.0, gt=0.0)  # width of the smooth activation ramp (eq. 27)
    kappa_m: float = _f(1.0, gt=0.0)  # filter pull toward the target azimuth (eq. 35), 1/s
    kappa_f: float = _f(4.0, gt=0.0)  # filter gain on the avoidance heading (eq. 35), 1/s
    exp_cap: float = _f(2.0, gt=0.0)  # Psi_j = exp(min(k_p rho/(d^2+eps), exp_cap)) (eq. 29), so Psi <= e^cap
    obstacle_point_radius: float = _f(0.05, ge=0.0)  # r_obs of one lidar point (eq. 28), m
    center_ramp_deg: float = _f(2.0, gt=0.0)  # smooth left/right split around bearing 0
    gate_nominal: bool = True  # scale the target pull of eq. 35 by a smooth step of m_c (vicg.py)

    def _check(self, path: str) -> None:
        if self.sector_ramp_deg >= self.sector_deg:
            raise ConfigError(f"{path}.sector_ramp_deg", self.sector_ramp_deg, f"must be < sector_deg = {self.sector_deg}")


@dataclass(frozen=True)
class ContextConfig:
    """The learned context map of the default controller (control/context.py, docs/controller.md D10):
    an RBF map over eq. 43's margins and three more that schedules the terminal cost's base share,
    the guidance's speed, goal gain and clearance, and the heading weight. Its parameters (the bundle's
    ``ctx.*`` arrays) at zero give the hand-tuned controller exactly."""

    enabled: bool = True  # False: every schedule neutral whatever the parameters
    num_centres: int = _f(32, ge=1)  # RBF centres on a Halton set over the 8 context features
    width: float = _f(0.5, gt=0.0)  # initial RBF width
    goal_scale: float = _f(1.0, gt=0.0)  # m: m_goal = exp(-|g - p| / goal_scale)
    error_scale_px: float = _f(50.0, gt=0.0)  # px: m_err = exp(-rms error / error_scale_px)
    motion_scale: float = _f(0.1, gt=0.0)  # m_motion = exp(-r / motion_scale), r the low-passed motion residual (D11)
    motion_tau_s: float = _f(1.0, gt=0.0)  # s: time constant of the motion residual's low-pass filter


@dataclass(frozen=True)
class ADPConfig:
    """ADP terminal cost (eq. 43-47)."""

    gamma: float = _f(0.98, gt=0.0, lt=1.0)
    alpha_td: float = _f(0.01, ge=0.0)
    num_centres: int = _f(16, ge=1)
    p_init: float = _f(1.0, gt=0.0)  # P_risk = P_safe = p_init * I at start
    obstacle_scale: float = _f(1.0, gt=0.0)  # m_obs = clip(d_min / obstacle_scale, 0, 1)
    enabled: bool = True  # False: fixed terminal matrix (the "without ADP" ablation)
    context: ContextConfig = ContextConfig()

    def _check(self, path: str) -> None:
        g = round(self.num_centres ** 0.25)  # adp.default_rbf_params: a g^4 grid over the 4 risk inputs
        if g < 2 or g**4 != self.num_centres:
            raise ConfigError(f"{path}.num_centres", self.num_centres, "must be g**4 with g >= 2 (16, 81, 256, ...)")


@dataclass(frozen=True)
class QPConfig:
    backend: str = _f("active_set", choices=("ipm", "qpax", "jaxopt_osqp", "active_set", "daqp", "osqp"))  # qp.py; daqp/osqp: C solvers via host callbacks (test extras)
    max_iter: int = _f(30, ge=1)
    tol: float = _f(1e-11, gt=0.0)  # float64; float32 uses max(tol, 1e3 eps) (controller.qp_settings)
    fov_slack_weight: float = _f(10.0, gt=0.0)  # quadratic weight of the soft-row slacks (mpc.py)
    fov_slack_linear: float = _f(500.0, ge=0.0)  # linear (exact-penalty) weight of the slacks
    # float32 runs (sweeps) stop the interior point here instead: closed-loop float32 solves reach
    # their tolerance (1e3 eps) in 8-12 iterations (measured on paper-scene rollouts), and the cost
    # of a solve is proportional to the iteration count of the fixed-count loop
    max_iter_float32: int = _f(15, ge=1)
    # ipm iteration loop: "fori" runs a fixed count (no divergence under vmap); "while" stops when
    # every problem of a batch is solved (measured no faster here under lax.map, docs/qp_solvers.md)
    loop: str = _f("fori", choices=("fori", "while"))


@dataclass(frozen=True)
class IBVSConfig:
    """Classical IBVS baseline (baselines/ibvs.py): v_c = -gain L^+ (s - s*), u = J_C^+ v_c."""

    gain: float = _f(0.5, gt=0.0)  # lambda of e_dot = -lambda e, 1/s
    damping: float = _f(1e-2, ge=0.0)  # mu of the damped pseudo-inverse of L (in normalised units)
    base_damping: float = _f(1e-3, ge=0.0)  # damping of the J_C pseudo-inverse (twist -> 4 inputs)
    depth: str = _f("desired", choices=("desired", "constant", "estimated"))  # Z in L: Z*, z_const, or depth.py
    z_const: float = _f(4.0, gt=0.0)  # used when depth = constant


@dataclass(frozen=True)
class PPCConfig:
    """Vision-centric prescribed-performance IBVS baseline (paper A ref. [21], baselines/ppc.py)."""

    gain: float = _f(0.5, gt=0.0)  # k of the transformed-error law, 1/s
    rho_inf: float = _f(0.05, gt=0.0, lt=1.0)  # funnel floor rho_inf (rho_0 = 1): final error <= rho_inf * M
    decay: float = _f(0.3, gt=0.0)  # l in rho(t) = (rho_0 - rho_inf) exp(-l t) + rho_inf, 1/s
    damping: float = _f(1e-2, ge=0.0)  # damped pseudo-inverse of the robot's feature Jacobian A
    z_hat: float = _f(0.0, ge=0.0)  # constant depth in L; 0: the desired depth Z* (ref. [21] needs no estimate)
    clip: float = _f(0.999, gt=0.0, lt=1.0)  # normalised error xi kept inside (-clip, clip) * M before the log


@dataclass(frozen=True)
class MPCHCConfig:
    """MPC with hard obstacle constraints (paper A section IV.A, baselines/mpc_hc.py)."""

    sqp_iters: int = _f(2, ge=1)  # SQP iterations per control step (one QP each)
    num_points: int = _f(12, ge=1)  # obstacle points kept: the nearest lidar hit in each of this many sectors
    max_point_range: float = _f(3.0, gt=0.0)  # hits farther than this are not constrained (m)
    trust_v: float = _f(0.3, gt=0.0)  # SQP trust region on each v_i (m/s)
    trust_omega: float = _f(0.6, gt=0.0)  # ... and on each omega_i (rad/s)


@dataclass(frozen=True)
class OracleConfig:
    """Privileged reference controller (baselines/oracle.py, planning.py, docs/oracle.md): told the
    obstacle map and the goal base pose; plans a shortest path for the footprint inflated to r_f on
    an eikonal cost-to-go field and follows its descent."""

    grid_resolution: float = _f(0.1, gt=0.0)  # m per cell of the planning grid (coarser if the box does not fit)
    grid_margin: float = _f(2.0, ge=0.0)  # m of free space around the start/goal box
    grid_cells: int = _f(96, ge=8)  # nodes per side (static); the grid is grid_cells x grid_cells
    inflation: float = _f(0.05, ge=0.0)  # extra clearance beyond r_f for planning (m)
    barrier_weight: float = _f(200.0, ge=0.0)  # slowness 1 + w ((r_plan - d) / (r_plan - r_rob))^2 in the band
    source_radius: float = _f(1.0, ge=0.0)  # m: free nodes this near the goal start at their exact distance
    max_iterations: int = _f(1200, ge=4)  # bound on the Jacobi sweeps of the eikonal solver
    tolerance: float = _f(1.0e-5, gt=0.0)  # m: converged when no node decreases by more
    trace_step: float = _f(0.5, gt=0.0, le=1.0)  # descent step, in cells
    lookahead: float = _f(0.6, gt=0.0)  # m along the descent to the carrot point
    gain_heading: float = _f(2.5, gt=0.0)  # omega = gain_heading * heading error (1/s)
    heading_drive: float = _f(0.6, gt=0.0)  # rad: v scales by 1 - |heading error| / this (0 beyond)
    gain_speed: float = _f(1.0, gt=0.0)  # v = min(v_max, gain_speed * distance to goal) (1/s)
    gain_gimbal: float = _f(4.0, gt=0.0)  # pan/tilt rate = feed-forward + gain_gimbal * angle error (1/s)
    goal_tolerance: float = _f(0.03, gt=0.0)  # m: within this the base stops, turns to the goal heading


@dataclass(frozen=True)
class MPPIConfig:
    """Sampling-based MPC peer (Model Predictive Path Integral, baselines/mppi.py, docs/mppi.md).

    Costs are in scaled units: feature errors e / ``controller.pixel_scale``, distances in m,
    inputs in SI units; stage terms are summed over the horizon and multiplied by ``dt``."""

    num_samples: int = _f(256, ge=2)  # K sampled input sequences per step (sample 0: the shifted plan, 1: brake)
    horizon: int = _f(20, ge=1)  # prediction steps
    dt: float = _f(0.15, gt=0.0)  # prediction step (s); horizon * dt seconds of prediction
    temperature: float = _f(0.2, gt=0.0)  # lambda of the exponential weights exp(-(J - J_min) / lambda)
    noise_std: tuple[float, float, float, float] = _f((0.3, 0.5, 0.1, 0.1), length=4, ge=0.0)  # [v, omega, psi_dot, phi_dot]
    noise_knots: int = _f(6, ge=0)  # noise drawn at this many steps, linearly interpolated between (0: white per step)
    seed: int = _f(0, ge=0)  # PRNG key of the sampler, folded with the step count
    gimbal_gain: float = _f(3.0, ge=0.0)  # ancillary pointing law on the gimbal in the rollouts (1/s); 0: pure MPPI
    # target: triangulated from the rays of all views (baselines/mppi.py triangulate_target)
    target_memory: float = _f(5.0, gt=0.0)  # s: time constant of the fading of old views
    target_prior: float = _f(1.0e-3, gt=0.0)  # m^2: weight of the first depth estimate (as a squared baseline)
    # actuators: realised / commanded input per channel, fitted from odometry (baselines/mppi.py actuator_update)
    actuator_memory: float = _f(0.0, ge=0.0)  # s: time constant of the fading fit (2 tried); 0 (default): rollouts assume the commanded input
    actuator_prior: float = _f(0.05, gt=0.0)  # weight of the prior gain 1 (a squared input summed over steps)
    actuator_gain_max: float = _f(0.3, ge=0.0, lt=1.0)  # the identified gain is clipped to 1 +- this
    # obstacles: the nearest lidar hit in each of num_points sectors, fixed in the world
    num_points: int = _f(36, ge=1)
    max_point_range: float = _f(4.0, gt=0.0)  # hits farther than this are ignored (m)
    # cost weights
    w_feature: float = _f(1.0, ge=0.0)  # stage ||e~||^p per second (p = feature_power)
    w_terminal: float = _f(1.0, ge=0.0)  # terminal ||e~_H||^p
    feature_power: float = _f(1.0, gt=0.0)  # the feature terms use ||e~||^feature_power (2: squared error)
    w_fov: float = _f(10.0, ge=0.0)  # stage squared FOV-box overshoot (scaled px) per second
    w_fov_count: float = _f(1.0, ge=0.0)  # per feature outside the FOV box, per second
    w_behind: float = _f(10.0, ge=0.0)  # per feature behind the camera, per second
    w_collision: float = _f(1.0e4, ge=0.0)  # per predicted step with the footprint centre within r_f of a point
    w_obstacle: float = _f(1.0, ge=0.0)  # smooth repulsion relu(margin - (d - r_f))^2 / margin^2 per second
    obstacle_margin: float = _f(0.4, gt=0.0)  # m beyond r_f where the repulsion acts
    r: tuple[float, float, float, float] = _f((0.02, 0.02, 0.01, 0.01), length=4, ge=0.0)  # effort u^T R u per second
    s: tuple[float, float, float, float] = _f((0.01, 0.01, 0.01, 0.01), length=4, ge=0.0)  # smoothness (du/dt)^T S (du/dt) per second


@dataclass(frozen=True)
class GuidanceConfig:
    """Heading and speed references of the default CoVG-MPC (guidance.py, goal.py; docs/controller.md).
    ``mode: vicg`` is paper A's VICG heading (eq. 26-36) with no speed reference (``covg_mpc_paper``)."""

    mode: str = _f("goal", choices=("goal", "vicg"))
    num_headings: int = _f(72, ge=4)  # candidate world headings over the full circle
    margin: float = _f(0.05, ge=0.0)  # m added to r_f for the candidates' free distances
    lookahead: float = _f(3.0, gt=0.0)  # m: free distances are capped here
    unseen_free: float = _f(0.5, ge=0.0)  # m credited to headings outside the lidar's field of view
    w_unseen: float = _f(10.0, ge=0.0)  # m of cost for a heading outside the lidar's field of view (unknown space)
    w_block: float = _f(5.0, ge=0.0)  # m of cost when the way from a candidate's end point to the goal is blocked
    w_impassable: float = _f(10.0, ge=0.0)  # m of cost when the way to or from a candidate's end point passes a gap narrower than 2 (r_f + pass_margin) (D13)
    pass_margin: float = _f(0.05)  # m per side: a gap counts as passable when wider than 2 (r_f + pass_margin) (D13)
    w_turn: float = _f(0.5, ge=0.0)  # m per rad away from the previous choice (hysteresis)
    w_fov: float = _f(5.0, ge=0.0)  # m per rad of target bearing beyond the pan reach
    w_short: float = _f(10.0, ge=0.0)  # m of cost for a candidate freer than min_free
    min_free: float = _f(0.15, ge=0.0)  # m
    stop_margin: float = _f(0.05, ge=0.0)  # m kept before the free distance when setting v_ref
    k_free: float = _f(1.0, gt=0.0)  # v_ref <= k_free (free - stop_margin), 1/s
    k_goal: float = _f(1.5, gt=0.0)  # v_ref <= k_goal |g - p|, 1/s
    near_radius: float = _f(1.0, ge=0.0)  # m: go straight for the goal within this, when the way is free
    arrive_radius: float = _f(0.2, ge=0.0)  # m: the heading is left free within this of a goal at rest (D12; 0.02 before)
    arrive_speed: float = _f(0.2, ge=0.0)  # m/s: the arrive zone shrinks linearly to 0 as the goal's speed reaches this (0: never)
    q_speed: float = _f(2.0, ge=0.0)  # weight of (v_i - v_ref)^2 in the QP
    base_tracking: float = _f(0.0, ge=0.0, le=1.0)  # base columns of the feature-tracking cost (1: eq. 24 as printed)
    terminal_base_tracking: float = _f(0.0, ge=0.0, le=1.0)  # base columns of the terminal (critic) cost, eq. 38 (D9)
    goal_iterations: int = _f(3, ge=1)  # Gauss-Newton iterations per step (warm start)
    goal_init_iterations: int = _f(12, ge=1)  # ... from the cold initial guess
    goal_accept_px: float = _f(5.0, gt=0.0)  # RMS reprojection residual above which the goal estimate is rejected
    use_goal_depth: bool = True  # the QP's depths from the goal estimate (else depth.py's estimate)
    goal_velocity_tau: float = _f(0.5, gt=0.0)  # s: low-pass time constant of the goal's velocity estimate
    feedforward: float = _f(1.0, ge=0.0, le=1.0)  # share of the goal's velocity fed forward into v_ref (moving targets)
    noise_sigmas: float = _f(3.0, ge=0.0)  # r_f grows by this many lidar.range_noise_std for the guidance and corridor (D7)
    admissible_goal: bool = True  # steer to the goal pushed out of the scan points' r_f + margin discs (D6)
    feature_feedforward: float = _f(1.0, ge=0.0, le=1.0)  # share of the goal's velocity carried into the QP's feature prediction (D5)


@dataclass(frozen=True)
class ControllerConfig:
    """CoVG-MPC weights (eq. 11-42); names follow the paper."""

    name: str = _f("covg_mpc")
    horizon: int = _f(10, ge=1)  # H
    q_track: tuple[float, ...] = _f((1.2,) * 8, length=8, ge=0.0)  # Q_track diagonal (pixels^-2 after scaling)
    q_theta: float = _f(0.8, ge=0.0)  # beta in eq. 42
    r: tuple[float, float, float, float] = _f((0.1, 0.1, 0.05, 0.05), length=4, gt=0.0)
    s: tuple[float, float, float, float] = _f((0.05, 0.05, 0.05, 0.05), length=4, ge=0.0)
    gain_k: float = _f(1.0, ge=0.0)  # K = gain_k * I (eq. 11), 1/s
    alpha: float = _f(2.0, ge=1.0)  # W_eff = W (alpha I + (1 - alpha) P_g) (eq. 25)
    mu: float = _f(0.0, ge=0.0)  # coupling coefficient (eq. 23)
    lambda_g: float = _f(1e-3, ge=0.0)  # Tikhonov damping (eq. 19)
    lambda_b: float = _f(1e-3, ge=0.0)  # (eq. 21)
    pixel_scale: float = _f(100.0, gt=0.0)  # feature errors enter costs as e / pixel_scale
    border_band_px: float = _f(60.0, gt=0.0)  # W grows for features closer than this to a border (eq. 12)
    border_gain: float = _f(2.0, ge=0.0)  # W block factor at the border is 1 + border_gain
    unreliable_weight: float = _f(0.05, gt=0.0, le=1.0)  # W factor of a feature not visible (eq. 12)
    corridor_speed_limit: bool = True  # soft rows from the corridor margin m_c (eq. 10), see mpc.py
    vicg: VICGConfig = VICGConfig()
    guidance: GuidanceConfig = GuidanceConfig()
    adp: ADPConfig = ADPConfig()
    qp: QPConfig = QPConfig()
    depth: DepthConfig = DepthConfig()
    ibvs: IBVSConfig = IBVSConfig()
    ppc: PPCConfig = PPCConfig()
    mpc_hc: MPCHCConfig = MPCHCConfig()
    oracle: OracleConfig = OracleConfig()
    mppi: MPPIConfig = MPPIConfig()


@dataclass(frozen=True)
class SimConfig:
    dt: float = _f(0.05, gt=0.0)
    steps: int = _f(600, ge=1)
    pixel_noise_std: float = _f(0.0, ge=0.0)
    seed: int = _f(0, ge=0)
    success_px: float = _f(10.0, gt=0.0)  # RMS pixel error counting as success
    success_hold: float = _f(1.0, ge=0.0)  # ... held this long (s) ends the episode as a success
    stall_time: float = _f(5.0, gt=0.0)  # base slower than stall_speed this long (s), error above success_px
    stall_speed: float = _f(0.02, ge=0.0)  # m/s
    spin_omega: float = _f(0.1, ge=0.0)  # rad/s: a stall with |omega| >= this for most of its window is a "spin"
    blocked_distance: float = _f(0.3, ge=0.0)  # m: a stall with the forward corridor margin m_c <= this is "stall_blocked"
    lost_time: float = _f(1.0, gt=0.0)  # a feature outside the image this long (s): target lost
    goal_radius: float = _f(1.0, gt=0.0)  # "target region": base within this distance (m) of the desired pose at the end
    end_on_success: bool = True  # False: keep tracking after success (moving targets)
    chunk_size: int = _f(256, ge=1)  # scenes per jitted batch in sweeps (bounds memory)
    batching: str = _f("map", choices=("vmap", "map"))  # vmap, or lax.map(batch_size=map_batch) inside a chunk
    map_batch: int = _f(8, ge=1)
    segment_s: float = _f(2.0, ge=0.0)  # s: a chunk's episode scan runs in segments this long (progress, early stop); 0: one

    def _check(self, path: str) -> None:
        if not math.isfinite(self.segment_s):
            raise ConfigError(f"{path}.segment_s", self.segment_s, "must be finite (0: the episode in one segment)")


@dataclass(frozen=True)
class FaultsConfig:
    """Faults injected into the closed loop (``faults.py``, docs/robustness.md). Every default is
    "no fault". Probabilities are per step; relative errors are fractions (0.1 = 10%)."""

    pixel_noise_std: float = _f(0.0, ge=0.0)  # px, extra Gaussian pixel noise on top of sim.pixel_noise_std
    feature_dropout_prob: float = _f(0.0, ge=0.0, le=1.0)  # each feature missing (NaN, not visible), per feature per step
    occlusion_duration: float = _f(0.0, ge=0.0)  # s: all four features missing during [start, start + duration)
    occlusion_start: float = _f(2.0, ge=0.0)  # s, earliest occlusion start
    occlusion_start_jitter: float = _f(6.0, ge=0.0)  # s: start drawn per scene uniformly in [start, start + jitter]
    lidar_dropout_prob: float = _f(0.0, ge=0.0, le=1.0)  # each beam reports no hit, per beam per step
    lidar_spurious_prob: float = _f(0.0, ge=0.0, le=1.0)  # each beam reports a spurious hit, per beam per step
    lidar_spurious_range: tuple[float, float] = _f((0.3, 2.0), length=2, gt=0.0)  # m, spurious ranges uniform in [lo, hi]
    actuator_delay_steps: float = _f(0.0, ge=0.0, le=3.0)  # steps; fractional d: floor(d) or floor(d) + 1 per scene
    actuator_gain_error: float = _f(0.0, ge=0.0, lt=1.0)  # applied u_i = (1 + g_i) u_i, g_i ~ U[-e, e] per scene and channel
    wheel_slip: float = _f(0.0, ge=0.0, le=1.0)  # realised v, omega = (1 - U[0, slip]) times commanded, per step
    intrinsics_error: float = _f(0.0, ge=0.0, lt=1.0)  # true fx, fy, cx, cy = (1 + U[-e, e]) x assumed, per scene
    depth_error: float = _f(0.0, ge=0.0, lt=1.0)  # depth given to the controller (Z*, initial estimate) x (1 + U[-e, e]), per scene

    def _check(self, path: str) -> None:
        lo, hi = self.lidar_spurious_range
        if lo > hi:
            raise ConfigError(f"{path}.lidar_spurious_range", self.lidar_spurious_range, "lo > hi")


@dataclass(frozen=True)
class NominalFaultsConfig(FaultsConfig):
    """The nominal magnitude of each fault kind for ``covg robustness`` (level 1 = these values;
    docs/robustness.md says why each is realistic). Same fields and rules as :class:`FaultsConfig`."""

    pixel_noise_std: float = _f(2.0, ge=0.0)
    feature_dropout_prob: float = _f(0.1, ge=0.0, le=1.0)
    occlusion_duration: float = _f(2.0, ge=0.0)
    lidar_dropout_prob: float = _f(0.1, ge=0.0, le=1.0)
    lidar_spurious_prob: float = _f(0.01, ge=0.0, le=1.0)
    actuator_delay_steps: float = _f(1.5, ge=0.0, le=3.0)
    actuator_gain_error: float = _f(0.2, ge=0.0, lt=1.0)
    wheel_slip: float = _f(0.2, ge=0.0, le=1.0)
    intrinsics_error: float = _f(0.1, ge=0.0, lt=1.0)
    depth_error: float = _f(0.3, ge=0.0, lt=1.0)


@dataclass(frozen=True)
class RobustnessConfig:
    """``covg robustness`` (``robustness.py``): success and collision versus fault level."""

    methods: tuple[str, ...] = _f(("covg_mpc", "mpc_hc", "ppc_ibvs", "ibvs"))
    kinds: tuple[str, ...] = _f((
        "pixel_noise", "feature_dropout", "occlusion", "lidar_dropout", "lidar_spurious", "actuator_delay",
        "actuator_gain", "wheel_slip", "intrinsics", "depth", "combined",
    ))
    levels: tuple[float, ...] = _f((0.0, 0.5, 1.0, 2.0), ge=0.0)  # multiples of the nominal magnitude
    nominal: NominalFaultsConfig = NominalFaultsConfig()
    scenes: int = _f(40, ge=1)  # scenes per (fault kind, level) cell; the same scenes in every cell
    seed: int = _f(1, ge=0)
    scene_set: str = _f("random", choices=("random", "fixed"))  # the config's generator, or the configured scene jittered
    reduced_rate: bool = True  # reproduce.RANDOM_OVERRIDES: dt = 0.1 s, H = 5, 300 steps
    steps: int = _f(0, ge=0)  # 0: the steps of the config (after reduced_rate)
    params: str = _f("untrained", choices=("untrained", "trained"))  # CoVG-MPC parameters

    def _check(self, path: str) -> None:
        from covg_jax import names

        for i, m in enumerate(self.methods):
            if m not in names.NAMES:
                raise ConfigError(f"{path}.methods[{i}]", m, f"unknown controller; choose from {list(names.NAMES)}")
        if not self.methods:
            raise ConfigError(f"{path}.methods", self.methods, "needs at least one method")
        for i, k in enumerate(self.kinds):
            if k not in names.KINDS:
                raise ConfigError(f"{path}.kinds[{i}]", k, f"unknown fault kind; choose from {list(names.KINDS)}")
        if not self.kinds:
            raise ConfigError(f"{path}.kinds", self.kinds, "needs at least one fault kind")
        if any(b <= a for a, b in zip(self.levels, self.levels[1:])) or not self.levels:
            raise ConfigError(f"{path}.levels", self.levels, "levels must be a non-empty, strictly increasing list")
        top = max(self.levels)
        for k in self.kinds:
            try:
                scaled_config(self.nominal, k, top)
            except ConfigError as exc:
                raise ConfigError(f"{path}.levels", self.levels, f"level {top} x nominal {k} is out of range: {exc}") from None


@dataclass(frozen=True)
class Config:
    camera: CameraConfig
    robot: RobotConfig
    lidar: LidarConfig
    scene: SceneConfig
    controller: ControllerConfig = ControllerConfig()
    sim: SimConfig = SimConfig()
    faults: FaultsConfig = FaultsConfig()  # docs/robustness.md; applied inside every rollout and sweep
    robustness: RobustnessConfig = RobustnessConfig()

    def _check(self, path: str) -> None:
        if self.lidar.corridor_half_width < self.robot.safety_radius * 0.5:
            raise ConfigError(
                "lidar.corridor_half_width",
                self.lidar.corridor_half_width,
                f"narrower than half the safety radius {self.robot.safety_radius}",
            )


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, path: str, rules: dict) -> Any:
    """Convert a YAML value to the annotated type ``tp``, or raise ConfigError at ``path``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(path, value, f"expected a mapping for section {_type_name(tp)}")
        return _build(tp, value, path)
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unions are not supported in config fields ({path})")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, value, "expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            items = tuple(_convert(args[0], v, f"{path}[{i}]", {}) for i, v in enumerate(value))
        else:
            if len(value) != len(args):
                raise ConfigError(path, value, f"expected a list of {len(args)} items")
            items = tuple(_convert(a, v, f"{path}[{i}]", {}) for i, (a, v) in enumerate(zip(args, value)))
        return items
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, value, "expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, value, "expected an integer")
        if not -(2**63) <= value < 2**63:  # every integer setting ends up in a numpy / JAX int
            raise ConfigError(path, value, "integer out of the 64-bit range")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, value, "expected a number")
        try:
            value = float(value)
        except OverflowError:  # an int beyond the float range: float(10**400)
            raise ConfigError(path, value, "expected a finite number") from None
        if not math.isfinite(value):
            raise ConfigError(path, value, "expected a finite number")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, value, "expected a string")
        return value
    raise TypeError(f"unsupported config field type {tp} at {path}")


def _check_rules(value: Any, path: str, rules: dict) -> None:
    if "length" in rules and len(value) != rules["length"]:
        raise ConfigError(path, value, f"expected {rules['length']} items")
    if "choices" in rules and value not in rules["choices"]:
        raise ConfigError(path, value, f"must be one of {list(rules['choices'])}")
    numbers = value if isinstance(value, tuple) else (value,)
    for i, x in enumerate(numbers):
        if not isinstance(x, (int, float)) or isinstance(x, bool):
            continue
        where = f"{path}[{i}]" if isinstance(value, tuple) else path
        for key, ok, words in (
            ("gt", lambda a, b: a > b, "> "),
            ("ge", lambda a, b: a >= b, ">= "),
            ("lt", lambda a, b: a < b, "< "),
            ("le", lambda a, b: a <= b, "<= "),
        ):
            if key in rules and not ok(x, rules[key]):
                raise ConfigError(where, x, f"must be {words}{rules[key]}")


def _key_name(key: Any) -> str:
    """A mapping key as it appears in an error path: plain names as they are, others quoted
    (``''``, ``'a b'``, ``'x.y'``), so the path names the entry even for an empty or dotted key."""
    s = str(key)
    return s if s and all(c.isalnum() or c in "_-" for c in s) else repr(key)


def _build(cls: type, data: dict, path: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    prefix = f"{path}." if path else ""
    for key in data:
        if key not in fields:
            raise ConfigError(f"{prefix}{_key_name(key)}", data[key], f"unknown key; expected one of {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        fpath = f"{prefix}{name}"
        if name in data:
            value = _convert(hints[name], data[name], fpath, dict(f.metadata))
        elif f.default is not dataclasses.MISSING:
            value = f.default
        else:
            raise ConfigError(fpath, None, "missing required value")
        _check_rules(value, fpath, dict(f.metadata))
        kwargs[name] = value
    obj = cls(**kwargs)
    if hasattr(obj, "_check"):
        obj._check(path or "config")
    return obj


# the loader's pieces, for other frozen-dataclass configs (paper B's, covg_jax/nmpc/config.py)
rule_field = _f
build_dataclass = _build


def config_from_dict(data: dict) -> Config:
    """Build a validated :class:`Config` from a plain dict (as read from YAML)."""
    if not isinstance(data, dict):
        raise ConfigError("<root>", data, "a config file must be a YAML mapping")
    return _build(Config, data, "")


def read_yaml_file(path: str | Path, field: str = "<file>") -> Any:
    """The YAML data of a file, every failure a :class:`ConfigError` naming ``field`` and the path:
    unreadable, not UTF-8, or not loadable YAML (:func:`parse_yaml`). The one reader of the
    covg-jax config, the training configs and the paper B config."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(field, str(path), f"cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(field, str(path), f"not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    try:
        return parse_yaml(text, str(path))
    except ConfigError as exc:
        if field == "<file>":
            raise
        raise ConfigError(field, str(path), exc.reason) from None


def load_config(path: str | Path) -> Config:
    """Load and validate a YAML config file. Raises :class:`ConfigError` on any problem."""
    return config_from_dict(read_yaml_file(path))


def parse_yaml(text: str, where: str = "<text>") -> Any:
    """``yaml.safe_load(text)``, raising :class:`ConfigError` for anything it cannot load: syntax
    errors, and also what PyYAML raises outside ``YAMLError`` (``ValueError`` for ``2020-13-45``
    or ``!!int abc``, ``AttributeError`` for ``!!timestamp x``, ``RecursionError`` for deep nesting)."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("<file>", where, f"invalid YAML: {exc}") from None
    except RecursionError:
        raise ConfigError("<file>", where, "invalid YAML: nested too deeply") from None
    except (ValueError, TypeError, AttributeError, OverflowError) as exc:
        raise ConfigError("<file>", where, f"invalid YAML value: {type(exc).__name__}: {exc}") from None


def config_to_dict(cfg: Any) -> Any:
    """The resolved config as plain data (tuples become lists), suitable for YAML/JSON."""
    if dataclasses.is_dataclass(cfg):
        return {f.name: config_to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, tuple):
        return [config_to_dict(v) for v in cfg]
    return cfg


def _did_you_mean(node: Any, name: str) -> str:
    """``"; did you mean 'horizon'?"`` for the closest key of ``node``, or ``""``."""
    import difflib

    if not isinstance(node, dict):
        return ""
    close = difflib.get_close_matches(name, [str(k) for k in node], n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def replace(cfg: Config, **dotted: Any) -> Config:
    """Return a copy with dotted-path overrides, validated: ``replace(cfg, **{"sim.steps": 10})``."""
    data = config_to_dict(cfg)
    for key, value in dotted.items():
        node = data
        parts = key.split(".")
        where = key or repr(key)  # an empty key still gets a path that names it
        for p in parts[:-1]:
            if not isinstance(node, dict) or p not in node:
                raise ConfigError(where, value, "unknown key" + _did_you_mean(node, p))
            node = node[p]
        if not isinstance(node, dict) or parts[-1] not in node:  # "camera.fx.x": fx is no section
            raise ConfigError(where, value, "unknown key" + _did_you_mean(node, parts[-1]))
        node[parts[-1]] = value
    return config_from_dict(data)


def parse_sets(sets) -> dict:
    """``["a.b=1", "c=[1, 2]"]`` (the ``--set KEY=VALUE`` options of a command) as ``{"a.b": 1,
    "c": [1, 2]}``, each value read as YAML (``5`` an int, ``0.1`` a float, ``true``, ``[a, b]``,
    anything else a string). A malformed option is a :class:`ConfigError` naming it; the keys and
    values are checked where they are applied (:func:`replace`)."""
    out: dict = {}
    for kv in sets or ():
        key, sep, value = str(kv).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("--set", kv, "expected KEY=VALUE with a dotted KEY, e.g. --set controller.horizon=5")
        try:
            out[key] = parse_yaml(value, f"--set {key}") if value.strip() != "" else ""
        except ConfigError as exc:
            raise ConfigError(key, value, " ".join(exc.reason.split())) from None
    return out


def add_set_argument(parser, what: str = "a config value", extra: str = "") -> None:
    """The repeatable ``--set KEY=VALUE`` option of a command (argparse; read by :func:`parse_sets`)."""
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override {what} (repeatable; dotted keys, YAML values){extra}, e.g. --set controller.horizon=5")


def apply_sets(cfg: Config, sets) -> Config:
    """``cfg`` with the ``--set KEY=VALUE`` options applied (:func:`parse_sets`, :func:`replace`):
    an unknown key or a bad value is a :class:`ConfigError` naming the dotted key and the value."""
    over = parse_sets(sets)
    return replace(cfg, **over) if over else cfg


_CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def builtin_config_path(name: str) -> Path:
    """Path of a config shipped inside the package (``paper_sim``, ``hardware``)."""
    p = _CONFIG_DIR / f"{name}.yaml"
    if not p.exists():
        choices = sorted(x.stem for x in _CONFIG_DIR.glob("*.yaml"))
        raise ConfigError("<builtin>", name, f"no such built-in config; choose from {choices}")
    return p


def resolve_config(name_or_path: str | Path) -> Config:
    """Load a config from a file path or a built-in name (``paper_sim``)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return load_config(p)
    return load_config(builtin_config_path(str(name_or_path)))


def scaled_config(nominal: FaultsConfig, kind: str, level: float) -> FaultsConfig:
    """The validated :class:`FaultsConfig` of fault ``kind`` at ``level`` times ``nominal``
    (shape parameters such as the occlusion start from ``nominal``, other kinds off)."""
    from covg_jax.names import KINDS, SHAPE_FIELDS

    if kind not in KINDS:
        raise ConfigError("robustness.kinds", kind, f"unknown fault kind; choose from {list(KINDS)}")
    data = {f: getattr(nominal, f) for f in SHAPE_FIELDS}
    data.update({f: float(level) * float(getattr(nominal, f)) for f in KINDS[kind]})
    return build_dataclass(FaultsConfig, data, "faults")
