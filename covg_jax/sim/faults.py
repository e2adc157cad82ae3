"""Fault injection for closed-loop rollouts and sweeps (docs/robustness.md).

A fault set has two layers, both pytrees of *traced* arrays so that one jitted rollout serves
every fault kind and level (only the shapes are static):

* :class:`FaultLevels`: the magnitudes (what a ``faults`` config block says, or one cell of
  ``covg robustness``), e.g. "intrinsics error up to 10%".
* :class:`FaultParams`: one scene's realisation, drawn from an explicit PRNG key by
  :func:`sample`, e.g. "fx is 4.2% too large in this scene". Per-step randomness (which feature
  drops out at step k) is drawn inside the scan from keys folded off the episode key.

What each fault models (and where it acts in ``sim._episode``):

* ``pixel_noise_std``: extra white Gaussian pixel noise (detector jitter, motion blur), added to
  the ``sim.pixel_noise_std`` noise (camera model eq. 3).
* ``feature_dropout_prob``: a feature detector missing a corner: that feature's pixels are NaN and
  it is not visible, independently per feature and step; the controllers' sanitisers treat it as
  not visible (paper A section III, W of eq. 12 for an unreliable feature).
* occlusion: the whole marker hidden (a person walking through) for ``occlusion_duration`` s from
  a start drawn per scene in [``occlusion_start``, ``occlusion_start + occlusion_start_jitter``].
* ``lidar_dropout_prob``: a beam returns nothing (absorbing or specular surfaces): range
  ``max_range``, no hit (eq. 9 sees no obstacle point there).
* ``lidar_spurious_prob``: a beam returns a false short range uniform in ``lidar_spurious_range``
  (dust, rain, mixed pixels at edges): a hit at that range.
* ``actuator_delay_steps``: transport delay of the drive and the pan-tilt: the plant applies the
  command of d steps ago (a fixed buffer of :data:`MAX_DELAY` commands in the scan carry); a
  fractional level d gives floor(d) + 1 steps with probability frac(d) per scene.
* ``actuator_gain_error``: mis-calibrated motor gains (wheel radius, gearing): applied
  u_i = (1 + g_i) u_i with g_i ~ U[-e, e] per scene and input channel (eq. 2 inputs).
* ``wheel_slip``: traction loss: the realised v and omega are the commanded ones times
  (1 - r), r ~ U[0, slip] per step and channel (eq. 8 integrates the realised input). Odometry
  stays the true state (the simulator's state feedback), so slip acts as an input disturbance.
* ``intrinsics_error``: camera calibration error: the simulated camera's true fx, fy, cx, cy are
  (1 + e_i) times those the controller assumes (``camera`` config), e_i ~ U[-e, e] per scene. The
  desired features s* are taught by showing (the true camera's image at the desired pose), as in
  the calibration-error analyses of image-based visual servoing (Espiau 1993), so the error enters
  only the controller's model (interaction matrix eq. 5, normalised coordinates), not the goal.
* ``depth_error``: a biased depth given to the controller: the desired depths Z* (used by IBVS
  and PPC-IBVS as their constant depth, and by the ``desired`` / ``mean`` interaction variants)
  and the initial online depth estimate are (1 + b) times the true ones, b ~ U[-e, e] per scene.

With every magnitude zero, a faulted rollout is bit-identical to the plain one (tests/test_faults.py):
each fault acts through a multiplication by exactly 1, an addition of exactly 0 or a select.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array

from covg_jax.model import camera, lidar
from covg_jax.config import Config, FaultsConfig, scaled_config  # noqa: F401  (scaled_config: re-exported)

MAX_DELAY = 3  # actuator delay buffer length (steps); FaultsConfig.actuator_delay_steps <= this

from covg_jax.names import KINDS, SHAPE_FIELDS, UNITS  # noqa: E402,F401  (registered below the config; re-exported)

FAULT_STREAM = 0x0FA17  # fold_in tag of the per-step fault keys (keeps the plain keys untouched)
SAMPLE_STREAM = 0x5A3E  # fold_in tag of the per-scene realisation key derived from an episode key
ACTUATOR_STREAM = 0x0AC7  # fold_in tag of the per-step wheel-slip keys


@struct.dataclass
class FaultLevels:
    """Fault magnitudes as traced scalars (units as in :class:`~covg_jax.config.FaultsConfig`)."""

    pixel_noise_std: Array
    feature_dropout_prob: Array
    occlusion_duration: Array
    occlusion_start: Array
    occlusion_start_jitter: Array
    lidar_dropout_prob: Array
    lidar_spurious_prob: Array
    lidar_spurious_lo: Array
    lidar_spurious_hi: Array
    actuator_delay_steps: Array
    actuator_gain_error: Array
    wheel_slip: Array
    intrinsics_error: Array
    depth_error: Array

    @classmethod
    def from_config(cls, fc: FaultsConfig, dtype=jnp.float32) -> "FaultLevels":
        a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        names = [f.name for f in dataclasses.fields(cls)]
        vals = {n: getattr(fc, n) for n in names if hasattr(fc, n)}
        vals["lidar_spurious_lo"], vals["lidar_spurious_hi"] = fc.lidar_spurious_range
        return cls(**{n: a(vals[n]) for n in names})


@struct.dataclass
class FaultParams:
    """One scene's fault realisation (see the module docstring)."""

    pixel_noise_std: Array  # () px
    feature_dropout_prob: Array  # ()
    occlusion_start: Array  # () s
    occlusion_end: Array  # () s; no occlusion when end == start
    lidar_dropout_prob: Array  # ()
    lidar_spurious_prob: Array  # ()
    lidar_spurious_lo: Array  # () m
    lidar_spurious_hi: Array  # () m
    delay: Array  # () int32 in [0, MAX_DELAY]
    gain: Array  # (4,) applied / commanded, per input channel
    wheel_slip: Array  # () largest per-step reduction of v and omega
    intrinsics: Array  # (4,) true / assumed for fx, fy, cx, cy
    depth_factor: Array  # () given / true depth


def sample(levels: FaultLevels, key: Array) -> FaultParams:
    """Draw one scene's :class:`FaultParams` from ``levels`` with ``key``.

    The uniform draws do not depend on the levels, so the same key at a higher level gives the
    same scene-wise pattern scaled up (paired levels in ``covg robustness``)."""
    dtype = levels.intrinsics_error.dtype
    k_occ, k_delay, k_gain, k_intr, k_depth = jax.random.split(key, 5)
    sym = lambda k, shape: jax.random.uniform(k, shape, dtype, -1.0, 1.0)  # noqa: E731
    start = levels.occlusion_start + levels.occlusion_start_jitter * jax.random.uniform(k_occ, (), dtype)
    d = jnp.clip(levels.actuator_delay_steps, 0.0, MAX_DELAY)
    base = jnp.floor(d)
    delay = base + (jax.random.uniform(k_delay, (), dtype) < d - base).astype(dtype)
    return FaultParams(
        pixel_noise_std=levels.pixel_noise_std,
        feature_dropout_prob=levels.feature_dropout_prob,
        occlusion_start=start,
        occlusion_end=start + levels.occlusion_duration,
        lidar_dropout_prob=levels.lidar_dropout_prob,
        lidar_spurious_prob=levels.lidar_spurious_prob,
        lidar_spurious_lo=levels.lidar_spurious_lo,
        lidar_spurious_hi=levels.lidar_spurious_hi,
        delay=jnp.clip(delay, 0, MAX_DELAY).astype(jnp.int32),
        gain=1.0 + levels.actuator_gain_error * sym(k_gain, (4,)),
        wheel_slip=levels.wheel_slip,
        intrinsics=1.0 + levels.intrinsics_error * sym(k_intr, (4,)),
        depth_factor=1.0 + levels.depth_error * sym(k_depth, ()),
    )


def sample_batch(levels: FaultLevels, keys: Array) -> FaultParams:
    """:func:`sample` vmapped over ``keys`` (N, 2); ``levels`` either scalars or batched (N,)."""
    batched = jnp.ndim(levels.pixel_noise_std) > 0
    return jax.jit(jax.vmap(sample, in_axes=(0 if batched else None, 0)))(levels, keys)


def none(dtype=jnp.float32, key: Array | None = None) -> FaultParams:
    """The all-zero realisation (no fault of any kind)."""
    key = jax.random.PRNGKey(0) if key is None else key
    return sample(FaultLevels.from_config(FaultsConfig(), dtype), key)


def active(fc: FaultsConfig) -> bool:
    """True when the config asks for any fault."""
    return any(getattr(fc, f) > 0 for f in KINDS["combined"])


def strip(cfg: Config) -> Config:
    """``cfg`` with the ``faults`` and ``robustness`` sections at their defaults: what the jitted
    rollout is compiled for (faults are traced data), so fault levels never recompile."""
    default_f, default_r = type(cfg.faults)(), type(cfg.robustness)()
    if cfg.faults == default_f and cfg.robustness == default_r:
        return cfg
    return dataclasses.replace(cfg, faults=default_f, robustness=default_r)


def scene_keys(keys: Array) -> Array:
    """Per-scene realisation keys derived from the episode keys (N, 2)."""
    return jax.vmap(lambda k: jax.random.fold_in(k, SAMPLE_STREAM))(keys)


def for_config(cfg: Config, keys: Array, dtype=jnp.float32) -> FaultParams | None:
    """The realisations of ``cfg.faults`` for episodes with ``keys`` (N, 2), or None without faults."""
    if not active(cfg.faults):
        return None
    return sample_batch(FaultLevels.from_config(cfg.faults, dtype), scene_keys(keys))


# --------------------------------------------------------------------------------------------
# The faults, one function each (pure; used by sim.sense / sim._episode)
# --------------------------------------------------------------------------------------------
def true_intrinsics(fp: FaultParams, K: camera.Intrinsics) -> camera.Intrinsics:
    """The simulated camera's intrinsics: the assumed ones times the per-scene factors."""
    f = fp.intrinsics.astype(K.fx.dtype)
    return K.replace(fx=K.fx * f[0], fy=K.fy * f[1], cx=K.cx * f[2], cy=K.cy * f[3])


def taught_s_star(cfg: Config, fp: FaultParams, desired_state: Array, target_points: Array, s_star: Array) -> Array:
    """s* taught by showing with the true camera (equal to ``s_star`` without intrinsics error)."""
    from covg_jax.model import kinematics as kin

    dtype = desired_state.dtype
    K = true_intrinsics(fp, camera.Intrinsics.from_config(cfg.camera, dtype))
    geom = kin.Geometry.from_config(cfg.robot, dtype)
    taught = camera.project(K, kin.points_in_camera(desired_state, geom, target_points), cfg.camera.min_depth).s
    return jnp.where(jnp.any(fp.intrinsics != 1.0), taught, s_star)


def pixel_noise(fp: FaultParams, key: Array, dtype) -> Array:
    """Extra pixel noise (8,), exactly zero when ``pixel_noise_std`` is 0."""
    return fp.pixel_noise_std.astype(dtype) * jax.random.normal(key, (8,), dtype)


def corrupt_features(fp: FaultParams, t: Array, s: Array, visible: Array, key: Array) -> tuple[Array, Array]:
    """Feature dropouts and the marker occlusion: missing features get NaN pixels, not visible."""
    drop = jax.random.uniform(key, (4,), s.dtype) < fp.feature_dropout_prob
    occluded = (t >= fp.occlusion_start) & (t < fp.occlusion_end)
    gone = drop | occluded
    return jnp.where(jnp.repeat(gone, 2), jnp.nan, s), visible & ~gone


def corrupt_scan(fp: FaultParams, scan: lidar.LidarScan, key: Array, max_range: float, offset_x: float) -> lidar.LidarScan:
    """Lidar beam dropouts (no hit, range = max_range) and spurious returns (a hit at a random
    range in [lo, hi], at most max_range); a spurious return wins over a dropout on the same beam.
    Beams that are neither keep their exact range, hit and point."""
    dtype = scan.ranges.dtype
    k_drop, k_spur, k_range = jax.random.split(key, 3)
    B = scan.ranges.shape[0]
    drop = jax.random.uniform(k_drop, (B,), dtype) < fp.lidar_dropout_prob
    spur = jax.random.uniform(k_spur, (B,), dtype) < fp.lidar_spurious_prob
    mr = jnp.asarray(max_range, dtype)
    lo, hi = fp.lidar_spurious_lo.astype(dtype), fp.lidar_spurious_hi.astype(dtype)
    r_spur = jnp.minimum(lo + (hi - lo) * jax.random.uniform(k_range, (B,), dtype), mr)
    ranges = jnp.where(spur, r_spur, jnp.where(drop, mr, scan.ranges))
    hit = jnp.where(spur, True, jnp.where(drop, False, scan.hit))
    new_pts = jnp.stack([offset_x + ranges * jnp.cos(scan.angles), ranges * jnp.sin(scan.angles)], axis=-1)
    points = jnp.where((spur | drop)[:, None], new_pts, scan.points)
    return scan.replace(ranges=ranges, hit=hit, points=points)


def init_buffer(dtype=jnp.float32) -> Array:
    """The actuator delay buffer (MAX_DELAY, 4): row j is the command of j + 1 steps ago (zeros:
    the robot was at rest before the episode)."""
    return jnp.zeros((MAX_DELAY, 4), dtype)


def actuate(fp: FaultParams, buffer: Array, u: Array, key: Array) -> tuple[Array, Array]:
    """``(applied input, buffer')``: delay (the command of ``fp.delay`` steps ago), gain mismatch
    per channel, then wheel slip on v and omega. Exactly ``u`` without actuator faults."""
    hist = jnp.concatenate([u[None], buffer], axis=0)  # hist[d]: the command of d steps ago
    delayed = jax.lax.dynamic_index_in_dim(hist, fp.delay, axis=0, keepdims=False)
    applied = delayed * fp.gain.astype(u.dtype)
    slip = 1.0 - fp.wheel_slip.astype(u.dtype) * jax.random.uniform(key, (2,), u.dtype)
    applied = jnp.concatenate([applied[:2] * slip, applied[2:]])
    return applied, hist[:-1]


def actuator_active(fp: FaultParams) -> Array:
    """True when any actuator fault (delay, gain mismatch, wheel slip) is on in this scene."""
    return (fp.delay > 0) | jnp.any(fp.gain != 1.0) | (fp.wheel_slip > 0)


def biased_depth(fp: FaultParams, Z: Array) -> Array:
    """The depth handed to the controller: ``Z`` times the scene's depth factor."""
    return Z * fp.depth_factor.astype(Z.dtype)


def bias_initial_depth(cfg: Config, fp: FaultParams, cstate):
    """The controller state with its initial depth estimate biased (controllers with a ``depth``
    estimate: CoVG-MPC and the baselines), clipped to [z_min, z_max]."""
    est = getattr(cstate, "depth", None)
    if est is None or not hasattr(est, "Z"):
        return cstate
    d = cfg.controller.depth
    Z = jnp.clip(biased_depth(fp, est.Z), d.z_min, d.z_max)
    return cstate.replace(depth=est.replace(Z=Z))


def describe(fc: FaultsConfig, kind: str) -> str:
    """A short human description of kind's magnitude in ``fc`` (for tables and figures)."""
    parts = []
    for f in KINDS[kind]:
        v = getattr(fc, f)
        parts.append(f"{f} = {v:g} {UNITS[f]}")
    return ", ".join(parts)


__all__ = [
    "KINDS", "MAX_DELAY", "FaultLevels", "FaultParams", "sample", "sample_batch", "none", "active", "strip", "for_config",
    "scaled_config", "true_intrinsics", "taught_s_star", "corrupt_features", "corrupt_scan", "actuate", "init_buffer",
    "biased_depth", "bias_initial_depth",
]
