"""ADP layer of CoVG-MPC (paper A, Section III-D, eq. 43-47).

Pipeline, all pure functions of pytrees (jit / vmap / grad friendly):

    margins(...)            -> m in [0, 1]^4                      eq. 43
    risk_factor(rbf, m)     -> kappa in (0, 1)                    eq. 44
    p_track(critic, kappa)  -> (1-kappa) P_risk + kappa P_safe    eq. 46
    value(critic, e, kappa) -> e^T P_track(kappa) e               eq. 45
    td_error(...)           -> c + gamma V' - V                   eq. 47
    td_update(...)          -> log-Euclidean Riemannian TD step on (L_risk, L_safe)
    td_loss(critic, batch)  -> mean 1/2 delta^2 (semi-gradient), for optax pretraining

The critic stores ``L_risk = logm(P_risk)``, ``L_safe = logm(P_safe)`` (symmetric). The
log-Euclidean metric on SPD matrices is the pull-back of the Euclidean metric through ``logm``,
so its Riemannian gradient step is a Euclidean gradient step on ``L`` followed by ``P = expm(L)``
(paper A, ref. [20]); see :func:`td_update` and ``docs/adp.md``.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from covg_jax.control.spd import clamp_log_eigs, clamp_log_eigs_eig, expm_sym, expm_sym_eig, logm_spd, sym
from covg_jax.model.numerics import safe_sqrt

__all__ = [
    "margins",
    "RBFParams",
    "risk_factor",
    "default_rbf_params",
    "CriticParams",
    "init_critic",
    "critic_from_matrices",
    "p_risk",
    "p_safe",
    "p_track",
    "CriticEig",
    "critic_eig",
    "p_pair_from_eig",
    "update_eig",
    "value",
    "td_error",
    "TDSettings",
    "TDInfo",
    "Transition",
    "td_update",
    "td_loss",
    "project_critic",
    "rbf_features",
    "default_risk_target",
    "log_eig_condition_bound",
]


# --------------------------------------------------------------------------------------------
# eq. 43: margins
# --------------------------------------------------------------------------------------------
def margins(s, image_w, image_h, border_px, A_g, u, u_min, u_max, d_min, d_scale) -> jax.Array:
    """Operational margins ``m = [m_fov, m_cond, m_control, m_obs]`` in ``[0, 1]^4`` (eq. 43).

    1 means safe, 0 means at (or past) the limit. Paper A only names the four margins; the
    formulas below are this library's definition.

    Args:
      s: feature pixels, ``(N, 2)`` or flat interleaved ``(2N,)`` = ``[u1, v1, u2, v2, ...]``;
        pixel coordinates with the origin at the image corner, so the image is
        ``[0, image_w] x [0, image_h]``.
      image_w, image_h: image size in pixels.
      border_px: width (pixels, > 0) of the border band in which ``m_fov`` falls from 1 to 0.
      A_g: the (projected) feature Jacobian ``(2N, n_u)`` whose conditioning is monitored.
      u: control input ``(n_u,)``; ``u_min``, ``u_max``: its box limits (``u_max > u_min``).
      d_min: smallest lidar clearance (m), scalar; ``d_scale``: clearance (m, > 0) counted safe.

    Formulas:
      * ``m_fov = clip( min_j min(u_j, W - u_j, v_j, H - v_j) / border_px, 0, 1 )``:
        distance of the worst feature pixel to the nearest image edge, normalised by the border
        band. A non-finite pixel (lost feature) counts as outside: ``m_fov = 0``.
      * ``m_cond = sigma_min(A_g) / sigma_max(A_g) = sqrt(lambda_min / lambda_max)(A_g^T A_g)``,
        the inverse 2-norm condition number of ``A_g`` (= sqrt of the inverse condition number of
        ``A_g^T A_g``); 0 when ``A_g`` is rank deficient or zero (or non-finite).
      * ``m_control = clip( 1 - max_i |u_i - mid_i| / half_i, 0, 1 )`` with
        ``mid = (u_max + u_min)/2``, ``half = (u_max - u_min)/2``: 1 at the centre of the box,
        0 when any input is at its limit.
      * ``m_obs = clip( d_min / d_scale, 0, 1 )``. ``d_min = nan`` or ``+inf`` means no lidar
        return: ``m_obs = 1``. (``-inf`` is not a "no return" code and clips to 0.)
    """
    s = jnp.asarray(s)
    dtype = jnp.result_type(s.dtype, jnp.float32)
    pts = s.reshape(-1, 2).astype(dtype)
    finite_pts = jnp.all(jnp.isfinite(pts))
    pts_safe = jnp.where(jnp.isfinite(pts), pts, 0.0)
    du = jnp.minimum(pts_safe[:, 0], image_w - pts_safe[:, 0])
    dv = jnp.minimum(pts_safe[:, 1], image_h - pts_safe[:, 1])
    dist = jnp.min(jnp.minimum(du, dv))
    m_fov = jnp.where(finite_pts, jnp.clip(dist / border_px, 0.0, 1.0), 0.0)

    A_g = jnp.asarray(A_g, dtype)
    finite_A = jnp.all(jnp.isfinite(A_g))
    A_safe = jnp.where(jnp.isfinite(A_g), A_g, 0.0)
    G = sym(A_safe.T @ A_safe)
    if G.shape == (2, 2):  # pan + tilt: the 2 x 2 eigenvalues in closed form (no LAPACK call)
        half_tr, half_diff, b = 0.5 * (G[0, 0] + G[1, 1]), 0.5 * (G[0, 0] - G[1, 1]), G[0, 1]
        lmax = half_tr + safe_sqrt(half_diff * half_diff + b * b)
        det = G[0, 0] * G[1, 1] - b * b
        lmin = jnp.maximum(det, 0.0) / jnp.where(lmax > 0, lmax, 1.0)  # det / lmax: no cancellation
    else:
        lam = jnp.linalg.eigvalsh(G)
        lmax = lam[-1]
        lmin = jnp.maximum(lam[0], 0.0)
    ratio = jnp.where(lmax > 0, lmin / jnp.where(lmax > 0, lmax, 1.0), 0.0)
    # sqrt with a safe gradient at 0
    ratio_pos = ratio > 0
    m_cond = jnp.where(ratio_pos & finite_A, jnp.sqrt(jnp.where(ratio_pos, ratio, 1.0)), 0.0)
    m_cond = jnp.clip(m_cond, 0.0, 1.0)

    u = jnp.asarray(u, dtype)
    u_min = jnp.asarray(u_min, dtype)
    u_max = jnp.asarray(u_max, dtype)
    mid = 0.5 * (u_max + u_min)
    half = 0.5 * (u_max - u_min)
    m_control = jnp.clip(1.0 - jnp.max(jnp.abs(u - mid) / half), 0.0, 1.0)
    m_control = jnp.where(jnp.isnan(m_control), 0.0, m_control)

    d_min = jnp.asarray(d_min, dtype)
    no_return = jnp.isnan(d_min) | (d_min == jnp.inf)
    d_safe = jnp.where(no_return, d_scale, d_min)
    m_obs = jnp.where(no_return, 1.0, jnp.clip(d_safe / d_scale, 0.0, 1.0))

    return jnp.stack([m_fov, m_cond, m_control, m_obs]).astype(dtype)


# --------------------------------------------------------------------------------------------
# eq. 44: RBF risk factor
# --------------------------------------------------------------------------------------------
@struct.dataclass
class RBFParams:
    """RBF risk map parameters (eq. 44 plus a bias).

    Fields:
      centres: ``(Nc, 4)`` RBF centres ``c_i`` in margin space.
      log_widths: ``(Nc,)`` ``log beta_i`` (widths ``beta_i = exp(log_widths) > 0``).
      weights: ``(Nc,)`` output weights ``w_i``.
      bias: scalar ``b`` added inside the sigmoid (not in the paper; ``b = 0`` recovers eq. 44).
    """

    centres: jax.Array
    log_widths: jax.Array
    weights: jax.Array
    bias: jax.Array


def rbf_features(params: RBFParams, m) -> jax.Array:
    """``phi_i(m) = exp(-||m - c_i||^2 / (2 beta_i^2))`` (eq. 44), shape ``(Nc,)``."""
    m = jnp.asarray(m)
    d2 = jnp.sum((m[None, :] - params.centres) ** 2, axis=-1)
    beta2 = jnp.exp(2.0 * params.log_widths)
    return jnp.exp(-d2 / (2.0 * beta2))


def risk_factor(params: RBFParams, m) -> jax.Array:
    """Risk factor ``kappa = sigmoid(b + sum_i w_i exp(-||m - c_i||^2 / (2 beta_i^2)))`` (eq. 44).

    ``beta_i = exp(log_widths_i)``; ``b`` is an added bias (``b = 0`` is the paper's form).
    ``kappa -> 0`` in high-risk states, ``-> 1`` in safe ones.
    """
    return jax.nn.sigmoid(params.bias + jnp.dot(params.weights, rbf_features(params, m)))


def default_risk_target(m, importance=(1.0, 0.5, 0.5, 1.0), gain: float = 6.0):
    """Target logit used to fit :func:`default_rbf_params` (numpy, not traced).

    ``r(m) = prod_j (1 - a_j (1 - m_j))`` with importances ``a = (a_fov, a_cond, a_control, a_obs)``
    (an obstacle or the image border at the limit drives ``r`` to 0; a badly conditioned Jacobian
    or saturated inputs alone only halve it), and the target logit is ``gain * (2 r - 1)``, i.e.
    ``kappa ~ sigmoid(-gain)`` at ``r = 0`` and ``sigmoid(gain)`` at ``r = 1``.
    """
    m = np.asarray(m, dtype=np.float64)
    a = np.asarray(importance, dtype=np.float64)
    r = np.prod(1.0 - a * (1.0 - m), axis=-1)
    return gain * (2.0 * r - 1.0)


def default_rbf_params(
    num_centres: int = 81,
    importance=(1.0, 0.5, 0.5, 1.0),
    gain: float = 6.0,
    width_factor: float = 1.5,
    ridge: float = 1e-6,
    dtype=None,
) -> RBFParams:
    """Hand-made RBF risk map: ``kappa -> 0`` near obstacles / image edge, ``-> 1`` when safe.

    Rule (documented in ``docs/adp.md``):
      * centres on a regular grid of ``g`` points per axis over ``[0, 1]^4`` (``g = 2`` are the
        16 corners of the margin cube), so ``num_centres`` must be ``g^4`` (16, 81, 256, ...);
      * all widths ``beta = width_factor / (g - 1)`` (the grid spacing);
      * bias ``b`` = mean target logit, weights = ridge least-squares fit (ridge ``ridge``) of
        ``b + sum_i w_i phi_i(m)`` to :func:`default_risk_target` on a finer grid of
        ``2g`` points per axis.
    Built with numpy at construction time (not traced).
    """
    g = int(round(num_centres ** 0.25))
    if g < 2 or g**4 != num_centres:
        raise ValueError(f"num_centres must be g**4 with g >= 2 (16, 81, 256, ...), got {num_centres}")
    axis = np.linspace(0.0, 1.0, g)
    centres = np.stack(np.meshgrid(axis, axis, axis, axis, indexing="ij"), -1).reshape(-1, 4)
    beta = width_factor / (g - 1)
    fit_axis = np.linspace(0.0, 1.0, max(3 * g - 2, 7))
    X = np.stack(np.meshgrid(fit_axis, fit_axis, fit_axis, fit_axis, indexing="ij"), -1).reshape(-1, 4)
    t = default_risk_target(X, importance, gain)
    bias = float(np.mean(t))
    Phi = np.exp(-np.sum((X[:, None, :] - centres[None]) ** 2, -1) / (2 * beta**2))
    w = np.linalg.solve(Phi.T @ Phi + ridge * len(X) * np.eye(len(centres)), Phi.T @ (t - bias))
    dt = dtype or jnp.zeros(()).dtype
    return RBFParams(
        centres=jnp.asarray(centres, dt),
        log_widths=jnp.full((num_centres,), math.log(beta), dt),
        weights=jnp.asarray(w, dt),
        bias=jnp.asarray(bias, dt),
    )


# --------------------------------------------------------------------------------------------
# eq. 45-47: critic
# --------------------------------------------------------------------------------------------
@struct.dataclass
class CriticParams:
    """Quadratic critic ``Theta = {P_risk, P_safe}`` in log form (eq. 45-46).

    Fields:
      L_risk: ``(n, n)`` symmetric, ``P_risk = expm(L_risk)``.
      L_safe: ``(n, n)`` symmetric, ``P_safe = expm(L_safe)``.
    """

    L_risk: jax.Array
    L_safe: jax.Array


def init_critic(dim: int = 8, scale: float = 1.0, dtype=None) -> CriticParams:
    """Critic with ``P_risk = P_safe = scale * I`` (``L = log(scale) I``)."""
    L = jnp.eye(dim, dtype=dtype or jnp.zeros(()).dtype) * math.log(scale)
    return CriticParams(L_risk=L, L_safe=L)


def critic_from_matrices(P_risk, P_safe) -> CriticParams:
    """Critic from SPD matrices: ``L = logm(sym(P))`` for each (inputs must be SPD)."""
    return CriticParams(L_risk=logm_spd(P_risk), L_safe=logm_spd(P_safe))


def p_risk(critic: CriticParams) -> jax.Array:
    """``P_risk = expm(L_risk)`` (SPD)."""
    return expm_sym(critic.L_risk)


def p_safe(critic: CriticParams) -> jax.Array:
    """``P_safe = expm(L_safe)`` (SPD)."""
    return expm_sym(critic.L_safe)


def p_track(critic: CriticParams, kappa) -> jax.Array:
    """Context-aware terminal matrix ``P_track = (1 - kappa) P_risk + kappa P_safe`` (eq. 46)."""
    kappa = jnp.asarray(kappa)
    P_r, P_s = p_pair(critic)
    return (1.0 - kappa) * P_r + kappa * P_s


def p_pair(critic: CriticParams) -> tuple[jax.Array, jax.Array]:
    """``(P_risk, P_safe)`` from one batched eigendecomposition (one LAPACK call, not two; the
    same values as :func:`p_risk`, :func:`p_safe`)."""
    P = expm_sym(jnp.stack([critic.L_risk, critic.L_safe]))
    return P[0], P[1]


@struct.dataclass
class CriticEig:
    """The eigendecomposition ``sym(L_X) = V_X diag(w_X) V_X^T`` of a critic's two logs, stacked
    ``(risk, safe)``: ``log_eigs`` (2, n) ascending, ``eigvecs`` (2, n, n). It is all that
    ``P = expm(L)`` (eq. 46) and the TD step's gradient need, so the controller state carries it
    beside the critic (:func:`covg_jax.control.controller.with_critic` keeps the two together) and
    a step runs one ``eigh``, the TD step's clamp, instead of recomputing it (docs/controller.md)."""

    log_eigs: jax.Array
    eigvecs: jax.Array


def critic_eig(critic: CriticParams) -> CriticEig:
    """:class:`CriticEig` of ``critic`` (one batched ``eigh`` of both logs). Data, not a function
    to differentiate: the gradient is stopped here (``eigh``'s derivative is NaN at repeated
    eigenvalues, P = I among them); derivatives w.r.t. the critic flow through
    :func:`p_pair_from_eig`'s Daleckii-Krein rule instead."""
    L = jax.lax.stop_gradient(jnp.stack([critic.L_risk, critic.L_safe]))
    w, V = jnp.linalg.eigh(sym(L))
    return CriticEig(log_eigs=w, eigvecs=V)


def p_pair_from_eig(critic: CriticParams, eig: CriticEig) -> tuple[jax.Array, jax.Array]:
    """``(P_risk, P_safe)`` of ``critic`` from its eigendecomposition ``eig`` (which must describe
    ``critic`` to round-off): the values of :func:`p_pair` without an ``eigh``; derivatives w.r.t.
    ``critic`` are :func:`p_pair`'s (the Daleckii-Krein rule on ``eig``)."""
    P = expm_sym_eig(jnp.stack([critic.L_risk, critic.L_safe]), eig.log_eigs, eig.eigvecs)
    return P[0], P[1]


def p_pair_from_update(critic: CriticParams, info: "TDInfo") -> tuple[jax.Array, jax.Array]:
    """``(P_risk, P_safe)`` of ``critic``, the critic :func:`td_update` returned with ``info``
    (or one that equals it to round-off), from the update's eigendecomposition: the same values as
    :func:`p_pair` without a second ``eigh``; derivatives w.r.t. ``critic`` as :func:`p_pair`'s."""
    return p_pair_from_eig(critic, update_eig(info))


def update_eig(info: "TDInfo") -> CriticEig:
    """The eigendecomposition of the critic :func:`td_update` returned with ``info``."""
    return CriticEig(log_eigs=info.log_eigs, eigvecs=info.eigvecs)


def value(critic: CriticParams, e, kappa) -> jax.Array:
    """Quadratic critic ``V(e, kappa) = e^T P_track(kappa) e`` (eq. 45)."""
    e = jnp.asarray(e)
    return e @ p_track(critic, kappa) @ e


def _value_of_pair(P_pair, e, kappa) -> jax.Array:
    """``e^T ((1 - kappa) P_risk + kappa P_safe) e`` for ``P_pair = (P_risk, P_safe)`` (eq. 45-46)."""
    P_r, P_s = P_pair
    return e @ ((1.0 - kappa) * P_r + kappa * P_s) @ e


def td_error(critic: CriticParams, e, kappa, cost, e_next, kappa_next, gamma) -> jax.Array:
    """One-step TD error ``delta = c + gamma V(e', kappa') - V(e, kappa)`` (eq. 47), raw units."""
    return _td_error_of_pair(p_pair(critic), e, kappa, cost, e_next, kappa_next, gamma)


def _td_error_of_pair(P_pair, e, kappa, cost, e_next, kappa_next, gamma) -> jax.Array:
    """:func:`td_error` for the critic's ``(P_risk, P_safe)``."""
    return cost + gamma * _value_of_pair(P_pair, e_next, kappa_next) - _value_of_pair(P_pair, e, kappa)


@struct.dataclass
class TDSettings:
    """Settings of the online TD update (:func:`td_update`) and :func:`td_loss`.

    Fields (defaults):
      alpha_td (0.01): step size on ``L`` (paper A, Sec. IV: alpha_TD = 0.01).
      gamma (0.98): discount (paper A, Sec. IV).
      e_scale (100.0): error scale (pixels); the update uses ``e / e_scale`` and
        ``cost / e_scale^2``, which leaves the TD fixed point unchanged (value is quadratic).
      delta_clip (10.0): ``|delta|`` (normalised units) is clipped to this before the step.
      step_clip (0.5): Frobenius norm bound of the joint step ``(dL_risk, dL_safe)``.
      log_eig_min (-6.0), log_eig_max (6.0): eigenvalues of ``L`` are clamped to this range
        after every step, so ``exp(-6) <= eig(P) <= exp(6)`` and ``cond(P) <= exp(12) ~ 1.6e5``
        for ``P_risk``, ``P_safe`` and every ``P_track(kappa)``.
      normalise_step (True): normalised-LMS scaling of the step by ``1 / (1 + ||g||_F^2)``, with
        ``g = (dV/dL_risk, dV/dL_safe)`` at ``e / e_scale``; makes the step size insensitive to
        the error and value scales (``alpha_td`` in ``(0, 1]`` is then stable). The fixed point
        (``delta = 0`` on every sample) is unchanged. ``False`` gives the plain gradient step,
        which needs ``alpha_td * ||e / e_scale||^4 * ||P|| << 1``.
    """

    alpha_td: float = 0.01
    gamma: float = 0.98
    e_scale: float = 100.0
    delta_clip: float = 10.0
    step_clip: float = 0.5
    log_eig_min: float = -6.0
    log_eig_max: float = 6.0
    normalise_step: bool = True


def log_eig_condition_bound(settings: TDSettings):
    """Condition-number bound ``exp(log_eig_max - log_eig_min)`` guaranteed by :func:`td_update`."""
    return jnp.exp(jnp.asarray(settings.log_eig_max) - jnp.asarray(settings.log_eig_min))


@struct.dataclass
class TDInfo:
    """Diagnostics of one :func:`td_update`.

    Fields: ``delta`` (raw TD error, eq. 47), ``delta_normalised`` (``delta / e_scale^2``),
    ``delta_used`` (after clipping; 0 when skipped), ``step_norm`` (Frobenius norm of the joint
    step before clipping), ``step_clipped`` (bool), ``skipped`` (bool: non-finite delta or
    gradient, no update), ``cond_risk``, ``cond_safe`` (condition numbers after the update),
    ``log_eigs`` (2, n), ``eigvecs`` (2, n, n): the eigendecomposition of the new ``(L_risk,
    L_safe)``, so that ``P = V diag(exp(w)) V^T`` needs no further ``eigh``
    (:func:`p_pair_from_update`).
    """

    delta: jax.Array
    delta_normalised: jax.Array
    delta_used: jax.Array
    step_norm: jax.Array
    step_clipped: jax.Array
    skipped: jax.Array
    cond_risk: jax.Array
    cond_safe: jax.Array
    log_eigs: jax.Array
    eigvecs: jax.Array


@struct.dataclass
class Transition:
    """One transition ``(e_k, kappa_k, c_k, e_{k+1}, kappa_{k+1})``; a batch has a leading axis."""

    e: jax.Array
    kappa: jax.Array
    cost: jax.Array
    e_next: jax.Array
    kappa_next: jax.Array


def _normalised_delta(P_pair, e, kappa, cost, e_next, kappa_next, gamma, e_scale):
    """``delta / e_scale^2`` computed on ``e / e_scale`` and ``cost / e_scale^2`` (target stopped),
    for the critic's ``P_pair = (P_risk, P_safe)``."""
    en = e / e_scale
    en_next = e_next / e_scale
    target = cost / e_scale**2 + gamma * _value_of_pair(P_pair, en_next, kappa_next)
    return jax.lax.stop_gradient(target) - _value_of_pair(P_pair, en, kappa)


def _safe_fro(*mats):
    """Overflow-safe joint Frobenius norm."""
    amax = jnp.max(jnp.stack([jnp.max(jnp.abs(M)) for M in mats]))
    scale = jnp.where(amax > 0, amax, 1.0)
    ss = sum(jnp.sum((M / scale) ** 2) for M in mats)
    return scale * jnp.sqrt(ss)


def td_update(critic: CriticParams, e, kappa, cost, e_next, kappa_next, settings: TDSettings = TDSettings(),
              eig: CriticEig | None = None):
    """Online semi-gradient TD step on the SPD manifold, log-Euclidean metric (Sec. III-D, eq. 47).

    With ``e~ = e / e_scale``, ``c~ = cost / e_scale^2`` and the normalised TD error
    ``d = c~ + gamma V(e~', kappa') - V(e~, kappa)`` (= eq. 47 / e_scale^2), the semi-gradient of
    ``1/2 d^2`` (only ``V(e~_k, kappa_k)`` differentiated) w.r.t. ``L_X`` is ``-d dV/dL_X`` and

        dV/dL_risk = (1 - kappa) Dexp_{L_risk}[e~ e~^T],   dV/dL_safe = kappa Dexp_{L_safe}[e~ e~^T]

    (Daleckii-Krein, self-adjoint), the factors ``(1 - kappa)``, ``kappa`` coming from eq. 46.
    Under the log-Euclidean metric the Riemannian gradient step is this Euclidean step on ``L``:

        S_X = alpha_td * clip(d, +-delta_clip) * dV/dL_X / (1 + ||g||_F^2)   (normalise_step)
        g   = (dV/dL_risk, dV/dL_safe)
        (S_risk, S_safe) <- (S_risk, S_safe) * min(1, step_clip / ||(S_risk, S_safe)||_F)
        L_X' = clamp_log_eigs(sym(L_X + S_X), log_eig_min, log_eig_max),   P_X' = expm(L_X').

    If ``d`` or the gradient is non-finite (nan / inf inputs) no step is taken
    (``info.skipped``). ``kappa`` is clipped to ``[0, 1]``. Returns ``(critic', delta, info)``
    where ``delta`` is the raw eq. 47 TD error at the *old* critic. ``eig``: the old critic's
    eigendecomposition (:class:`CriticEig`) where the caller carries it (the controller state):
    the values, the TD error and the gradient then need no ``eigh``, and the step runs one, the
    clamp's; without it, one more is computed here (the same numbers to round-off).
    """
    s = settings
    kappa = jnp.clip(kappa, 0.0, 1.0)
    kappa_next = jnp.clip(kappa_next, 0.0, 1.0)
    eig = critic_eig(critic) if eig is None else eig
    P_pair = p_pair_from_eig(critic, eig)
    delta_raw = _td_error_of_pair(P_pair, e, kappa, cost, e_next, kappa_next, s.gamma)
    d = _normalised_delta(P_pair, e, kappa, cost, e_next, kappa_next, s.gamma, s.e_scale)
    # dV/dL through P = expm_sym_eig(L; w, V): the Daleckii-Krein rule on the carried eigenpairs,
    # the same gradient as through expm_sym (which would run its own eigh)
    grad_v = jax.grad(lambda c: _value_of_pair(p_pair_from_eig(c, eig), e / s.e_scale, kappa))(critic)
    g_r, g_s = sym(grad_v.L_risk), sym(grad_v.L_safe)
    ok = jnp.isfinite(d) & jnp.all(jnp.isfinite(g_r)) & jnp.all(jnp.isfinite(g_s))
    d_used = jnp.where(ok, jnp.clip(d, -s.delta_clip, s.delta_clip), 0.0)
    g_r = jnp.where(ok, g_r, 0.0)
    g_s = jnp.where(ok, g_s, 0.0)
    gnorm2 = jnp.where(ok, _safe_fro(g_r, g_s), 0.0) ** 2
    nlms = jnp.where(s.normalise_step, 1.0 / (1.0 + gnorm2), 1.0)
    S_r = s.alpha_td * d_used * nlms * g_r
    S_s = s.alpha_td * d_used * nlms * g_s
    norm = _safe_fro(S_r, S_s)
    ok = ok & jnp.isfinite(norm)
    factor = jnp.where(norm > s.step_clip, s.step_clip / jnp.where(norm > 0, norm, 1.0), 1.0)
    factor = jnp.where(ok, factor, 0.0)
    S_r = jnp.where(ok, S_r, 0.0) * factor
    S_s = jnp.where(ok, S_s, 0.0) * factor
    # one batched eigendecomposition for both; it also gives P' (p_pair_from_update) and cond(P')
    L_rs, w_rs, V_rs = clamp_log_eigs_eig(sym(jnp.stack([critic.L_risk + S_r, critic.L_safe + S_s])), s.log_eig_min, s.log_eig_max)
    L_r, L_s = L_rs[0], L_rs[1]
    cond = jnp.exp(jnp.max(w_rs, axis=-1) - jnp.min(w_rs, axis=-1))  # cond(expm(L')) = exp(w_max - w_min)
    new = CriticParams(L_risk=L_r, L_safe=L_s)
    info = TDInfo(
        delta=delta_raw,
        delta_normalised=d,
        delta_used=jnp.where(ok, d_used, 0.0),
        step_norm=norm,
        step_clipped=ok & (norm > s.step_clip),
        skipped=~ok,
        cond_risk=cond[0],
        cond_safe=cond[1],
        log_eigs=w_rs,
        eigvecs=V_rs,
    )
    return new, delta_raw, info


def td_loss(critic: CriticParams, batch: Transition, settings: TDSettings = TDSettings()) -> jax.Array:
    """Batched semi-gradient TD loss ``mean_k 1/2 d_k^2`` for offline pretraining with optax.

    ``d_k`` is the normalised TD error of :func:`td_update` (``e / e_scale``,
    ``cost / e_scale^2``) with ``stop_gradient`` on the target ``c~ + gamma V(e~', kappa')``, so
    ``jax.grad(td_loss)`` w.r.t. the critic's ``L`` is the mean of the per-transition
    semi-gradients ``-d_k dV/dL`` (the step of :func:`td_update` before clipping and NLMS
    scaling, divided by ``-alpha_td``). No clipping is applied here; after an optax step,
    re-project with
    :func:`project_critic` to keep the condition-number bound.
    """
    kappa = jnp.clip(batch.kappa, 0.0, 1.0)
    kappa_next = jnp.clip(batch.kappa_next, 0.0, 1.0)
    P_pair = p_pair(critic)  # once for the batch
    d = jax.vmap(
        lambda e, k, c, en, kn: _normalised_delta(P_pair, e, k, c, en, kn, settings.gamma, settings.e_scale)
    )(batch.e, kappa, batch.cost, batch.e_next, kappa_next)
    return jnp.mean(0.5 * d**2)


def project_critic(critic: CriticParams, settings: TDSettings = TDSettings()) -> CriticParams:
    """Symmetrise ``L`` and clamp its eigenvalues to ``[log_eig_min, log_eig_max]``."""
    return CriticParams(
        L_risk=clamp_log_eigs(critic.L_risk, settings.log_eig_min, settings.log_eig_max),
        L_safe=clamp_log_eigs(critic.L_safe, settings.log_eig_min, settings.log_eig_max),
    )


def critic_health(critic: CriticParams, eig: CriticEig) -> tuple[Array, Array]:
    """``(spread, asymmetry)`` of both log-critics, for the online guard (``guard.critic_stats_ok``,
    the verdict of ``guard.critic_ok``): the largest eigenvalue spread of the carried ``log_eigs``
    (so cond P = exp(spread)) and the largest relative asymmetry max|L - L^T| / max(1, max|L|);
    NaN where any entry is non-finite."""
    L = jnp.stack([critic.L_risk, critic.L_safe])
    finite = jnp.all(jnp.isfinite(L)) & jnp.all(jnp.isfinite(eig.log_eigs))
    asym = jnp.max(jnp.abs(L - jnp.swapaxes(L, 1, 2)), axis=(1, 2)) / jnp.maximum(1.0, jnp.max(jnp.abs(L), axis=(1, 2)))
    spread = jnp.max(eig.log_eigs, axis=1) - jnp.min(eig.log_eigs, axis=1)
    nan = jnp.asarray(jnp.nan, L.dtype)
    return jnp.where(finite, jnp.max(spread), nan), jnp.where(finite, jnp.max(asym), nan)
