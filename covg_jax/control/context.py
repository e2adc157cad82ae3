"""The learned context map of the default CoVG-MPC (docs/controller.md, D10): paper A's risk factor
kappa (eq. 43-44) grown into a small vector of schedules with authority over the closed loop.

Paper A's kappa blends two critic matrices (eq. 46) of a terminal cost that, in the default
controller, acts on the gimbal only (D3: the base follows the guidance), so neither the RBF map nor
the critic could change success, SPL or time to success (docs/training.md, issue 16). The context
map keeps eq. 44's form, an RBF network over margins, and schedules what the closed loop depends on:

    c   = [m_fov, m_cond, m_control, m_obs, m_goal, m_free, m_err, m_motion]  in [0, 1]^8
          (eq. 43's four margins; m_goal = exp(-|g - p| / goal_scale), 0 without a goal estimate;
           m_free = clip(m_c / lookahead, 0, 1), the corridor margin of eq. 10; m_err =
           exp(-rms(s - s*) / error_scale_px); m_motion = exp(-r / motion_scale), r the low-passed
           residual between the odometry's motion and the motion the last command predicts (D11):
           1 on a plant that does what it is told, lower under latency, gain errors and slip)
    o   = b + W^T phi(c) + A^T c,   phi_i(c) = exp(-||c - c_i||^2 / (2 beta_i^2))   (eq. 44's features)

(``A``, D11: the RBF network's affine complement, so that a schedule that follows one feature
monotonically, e.g. the goal gain falling with m_motion, is 2 parameters rather than a fit over
32 bumps in 8 dimensions.)
    terminal_share = max(0, tanh(o_0))         in [0, 1]: base columns of the critic's terminal cost
                                                (eq. 38): the base helps close the image error
    speed          = 1 + 0.5 tanh(o_1)         in [0.5, 1.5]: scales the guidance's v_ref
    goal_gain      = 2^tanh(o_2)               in [0.5, 2]: scales k_goal (v_ref <= k_goal |g - p|)
    clearance      = 0.1 tanh(o_3)  (m)        in [-0.1, 0.1]: added to the guidance's disc radius
    heading        = 2^tanh(o_4)               in [0.5, 2]: scales the heading weight Q_theta

W = 0, b = 0 (the untrained map) gives share 0 and unit scales: exactly the hand-tuned default.
With ``terminal_share > 0`` the critic P_track(kappa) (eq. 45-46) acts on the base as well, so the
critic gains authority where the map opens it (near the goal, out of the obstacles' way).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import Array

FEATURES = ("m_fov", "m_cond", "m_control", "m_obs", "m_goal", "m_free", "m_err", "m_motion")
SCHEDULES = ("terminal_share", "speed", "goal_gain", "clearance", "heading")
# ranges of each schedule (for plots, the authority sweep and docs): (low, neutral, high)
RANGES = {"terminal_share": (0.0, 0.0, 1.0), "speed": (0.5, 1.0, 1.5), "goal_gain": (0.5, 1.0, 2.0),
          "clearance": (-0.1, 0.0, 0.1), "heading": (0.5, 1.0, 2.0)}


@struct.dataclass
class ContextParams:
    """RBF context map: ``centres (Nc, 8)``, ``log_widths (Nc,)``, ``weights (Nc, 5)``, ``bias (5,)``,
    ``linear (8, 5)`` (the affine part A)."""

    centres: Array
    log_widths: Array
    weights: Array
    bias: Array
    linear: Array


@struct.dataclass
class Schedule:
    terminal_share: Array
    speed: Array
    goal_gain: Array
    clearance: Array
    heading: Array


def _halton(n: int, dim: int) -> np.ndarray:
    """The first ``n`` points (from index 1) of the Halton sequence in [0, 1]^dim (deterministic)."""
    primes = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37][:dim]
    out = np.zeros((n, dim))
    for j, p in enumerate(primes):
        for i in range(n):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= p
                r += f * (k % p)
                k //= p
            out[i, j] = r
    return out


def default_params(num_centres: int = 32, width: float = 0.5, dtype=None) -> ContextParams:
    """The neutral map (weights, bias and linear part 0: the hand-tuned controller) with
    ``num_centres`` centres on a Halton set over [0, 1]^8 (a grid would need g^8 centres) and all
    widths ``width``. The Halton set's first 7 columns are the 7-feature map's (format-2 bundles
    upgrade by adding the 8th)."""
    dt = dtype or jnp.zeros(()).dtype
    c = _halton(num_centres, len(FEATURES))
    return ContextParams(centres=jnp.asarray(c, dt), log_widths=jnp.full((num_centres,), np.log(width), dt),
                         weights=jnp.zeros((num_centres, len(SCHEDULES)), dt), bias=jnp.zeros((len(SCHEDULES),), dt),
                         linear=jnp.zeros((len(FEATURES), len(SCHEDULES)), dt))



def features(margins: Array, goal_distance: Array, have_goal: Array, corridor_margin: Array, rms_error_px: Array,
             motion_residual: Array, lookahead: float, goal_scale: float = 1.0, error_scale_px: float = 50.0,
             motion_scale: float = 0.1) -> Array:
    """The context c in [0, 1]^8 (module docstring) from eq. 43's margins and four more."""
    dtype = margins.dtype
    m_goal = jnp.where(have_goal & jnp.isfinite(goal_distance), jnp.exp(-jnp.where(jnp.isfinite(goal_distance), goal_distance, 0.0) / goal_scale), 0.0)
    m_free = jnp.clip(jnp.where(jnp.isfinite(corridor_margin), corridor_margin, lookahead) / lookahead, 0.0, 1.0)
    m_err = jnp.where(jnp.isfinite(rms_error_px), jnp.exp(-jnp.maximum(rms_error_px, 0.0) / error_scale_px), 0.0)
    r = jnp.where(jnp.isfinite(motion_residual), jnp.maximum(motion_residual, 0.0), jnp.inf)
    m_motion = jnp.exp(-r / motion_scale)
    return jnp.concatenate([margins, jnp.stack([m_goal, m_free, m_err, m_motion]).astype(dtype)])


def outputs(params: ContextParams, c: Array) -> Array:
    """``o = b + W^T phi(c) + A^T c`` (5,), the logits of the schedules."""
    d2 = jnp.sum((c[None, :] - params.centres) ** 2, axis=-1)
    phi = jnp.exp(-d2 / (2.0 * jnp.exp(2.0 * params.log_widths)))
    return params.bias + phi @ params.weights + c @ params.linear


def schedule(o: Array) -> Schedule:
    """The scheduled quantities from the logits (module docstring; o = 0 is the neutral default)."""
    t = jnp.tanh(o)
    return Schedule(terminal_share=jnp.maximum(t[0], 0.0), speed=1.0 + 0.5 * t[1], goal_gain=2.0 ** t[2],
                    clearance=0.1 * t[3], heading=2.0 ** t[4])


def neutral(dtype=jnp.float32) -> Schedule:
    return schedule(jnp.zeros(len(SCHEDULES), dtype))


def bias_for(name: str, value: float) -> float:
    """The constant logit that sets schedule ``name`` to ``value`` (inside its open range): for the
    authority sweep and for constant-parameter baselines (kappa fixed)."""
    lo, mid, hi = RANGES[name]
    if not lo <= value <= hi:
        raise ValueError(f"context schedule {name}: value {value} outside [{lo}, {hi}]")
    v = np.clip(value, lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
    if name == "terminal_share":
        return float(np.arctanh(v)) if v > 0 else 0.0
    if name == "speed":
        return float(np.arctanh((v - 1.0) / 0.5))
    if name == "clearance":
        return float(np.arctanh(v / 0.1))
    return float(np.arctanh(np.log2(v)))  # goal_gain, heading


def constant(values: dict, base: ContextParams) -> ContextParams:
    """``base`` with its weights zeroed and the bias set so that every schedule in ``values`` takes
    that constant value (the others neutral): the controller with a fixed context."""
    b = np.zeros(len(SCHEDULES))
    for k, v in values.items():
        if k not in SCHEDULES:
            raise ValueError(f"unknown context schedule {k!r}; known: {', '.join(SCHEDULES)}")
        b[SCHEDULES.index(k)] = bias_for(k, v)
    return base.replace(weights=jnp.zeros_like(base.weights), linear=jnp.zeros_like(base.linear), bias=jnp.asarray(b, base.bias.dtype))


def gated(values: dict, base: ContextParams, feature: str = "m_motion") -> ContextParams:
    """``base`` with its weights zeroed and every schedule in ``values`` at that value where
    ``feature`` is 0 and neutral where it is 1 (logit ``b (1 - c_feature)``; the others neutral): a
    hand-made map that acts only on what the one feature senses (e.g. ``{"goal_gain": 0.5}`` on
    ``m_motion``: the slower approach only where the plant does not do what it is told, D11)."""
    if feature not in FEATURES:
        raise ValueError(f"unknown context feature {feature!r}; known: {', '.join(FEATURES)}")
    out = constant(values, base)
    lin = np.zeros(np.shape(base.linear))
    lin[FEATURES.index(feature)] = -np.asarray(out.bias, float)
    return out.replace(linear=jnp.asarray(lin, base.linear.dtype))


__all__ = ["FEATURES", "SCHEDULES", "RANGES", "ContextParams", "Schedule", "default_params", "features", "outputs",
           "schedule", "neutral", "bias_for", "constant", "gated"]
