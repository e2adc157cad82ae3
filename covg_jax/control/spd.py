"""Symmetric / SPD matrix helpers: ``sym``, ``expm_sym``, ``logm_spd``, eigenvalue clamping.

The ADP critic (paper A, eq. 45-46) keeps its two SPD matrices in log form, ``P = expm(L)`` with
``L`` symmetric; the log-Euclidean update of Section III-D is then a plain (Euclidean) step on
``L``. This module supplies the matrix functions that parameterisation needs.

All matrix functions here are *spectral* functions ``F(A) = V f(Lambda) V^T`` computed with one
``eigh``. Differentiating ``eigh`` itself is NaN / wrong at repeated eigenvalues, and ``P = I``
(the natural initial critic, ``L = 0``) is exactly that case. So every spectral function carries a
``jax.custom_jvp`` built on the Daleckii-Krein formula

    dF = V (G o (V^T dA V)) V^T,   G_ij = (f(l_i) - f(l_j)) / (l_i - l_j)   (l_i != l_j)
                                   G_ij = f'(l_i)                           (l_i == l_j),

(``o`` = elementwise product), with the divided differences evaluated in a form that is stable
as ``l_i -> l_j``:

    exp: G_ij = exp((l_i + l_j)/2) * sinh(x)/x,       x = (l_i - l_j)/2
    log: G_ij = 2/(l_i + l_j) * atanh(d)/d,          d = (l_i - l_j)/(l_i + l_j)

so gradients are finite and exact at ``L = 0`` (where ``D expm_0 = identity``) and at any
repeated eigenvalue. The rule is linear in the tangent, so reverse mode (``jax.grad``) works by
transposition; ``jit``/``vmap`` work as usual. Second derivatives differentiate through ``eigh``
and are *not* guaranteed finite at repeated eigenvalues.

Inputs are symmetrised (``sym``) first, so the functions see only the symmetric part of ``A``.
Leading batch dimensions are supported (``...``, ``n``, ``n``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "sym",
    "eigh_sym",
    "expm_sym",
    "logm_spd",
    "clamp_log_eigs",
    "clamp_log_eigs_eig",
    "expm_sym_eig",
    "condition_number",
    "is_spd",
]


def _mT(A):
    return jnp.swapaxes(A, -1, -2)


def sym(A: jax.Array) -> jax.Array:
    """Symmetric part ``(A + A^T) / 2`` (over the last two axes)."""
    A = jnp.asarray(A)
    return 0.5 * (A + _mT(A))


def eigh_sym(A: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``eigh`` of ``sym(A)``: eigenvalues ascending ``(..., n)`` and eigenvectors ``(..., n, n)``.

    Not safe to differentiate at repeated eigenvalues; use the spectral functions below for that.
    """
    return jnp.linalg.eigh(sym(A))


def _reconstruct(V, fw):
    """``V diag(fw) V^T``, symmetrised against round-off."""
    return sym(jnp.einsum("...ij,...j,...kj->...ik", V, fw, V))


def _dk_apply(V, G, dA):
    """Daleckii-Krein: ``V (G o (V^T dA V)) V^T`` for a symmetric tangent ``dA``."""
    dA = sym(dA)
    inner = _mT(V) @ dA @ V
    return sym(V @ (G * inner) @ _mT(V))


def _pairs(w):
    a = w[..., :, None]
    b = w[..., None, :]
    return a, b


def _dd_exp(w):
    """Stable divided differences of ``exp``: ``exp((a+b)/2) sinh(x)/x``, ``x=(a-b)/2``."""
    a, b = _pairs(w)
    x = 0.5 * (a - b)
    small = jnp.abs(x) < 1e-4
    xs = jnp.where(small, 1.0, x)
    # sinh via expm1: no cancellation for small |x| (float32 safe)
    sinhc = jnp.where(small, 1.0 + x * x / 6.0, (jnp.expm1(xs) - jnp.expm1(-xs)) / (2.0 * xs))
    return jnp.exp(0.5 * (a + b)) * sinhc


def _dd_log(w):
    """Stable divided differences of ``log`` on ``(0, inf)``: ``2/(a+b) atanh(d)/d``."""
    a, b = _pairs(w)
    s = a + b
    d = (a - b) / s
    small = jnp.abs(d) < 1e-4
    ds = jnp.where(small, 0.5, d)
    # atanh via log1p: no cancellation for small |d| (float32 safe)
    atanhc = jnp.where(small, 1.0 + d * d / 3.0, (jnp.log1p(ds) - jnp.log1p(-ds)) / (2.0 * ds))
    return 2.0 / s * atanhc


def _spectral(f, divided_difference):
    """``A -> V f(w) V^T`` for symmetric ``A = V w V^T``, with the Daleckii-Krein derivative
    (the divided differences of ``f`` on the eigenvalues) as its JVP."""

    @jax.custom_jvp
    def core(A):
        w, V = jnp.linalg.eigh(A)
        return _reconstruct(V, f(w))

    @core.defjvp
    def core_jvp(primals, tangents):
        (A,), (dA,) = primals, tangents
        w, V = jnp.linalg.eigh(A)
        return _reconstruct(V, f(w)), _dk_apply(V, divided_difference(w), dA)

    return core


_expm_core = _spectral(jnp.exp, _dd_exp)
_logm_core = _spectral(jnp.log, _dd_log)


def expm_sym(L: jax.Array) -> jax.Array:
    """Matrix exponential of the symmetric matrix ``sym(L)``: ``P = V diag(exp(l)) V^T``.

    ``P`` is SPD for every finite symmetric ``L``; this is the map from the log parameters of the
    critic to ``P_risk``, ``P_safe`` (paper A, eq. 46). Derivatives use the Daleckii-Krein rule
    with stable divided differences (module docstring), so they are finite and exact at ``L = 0``
    (``P = I``) and at repeated eigenvalues.
    """
    return _expm_core(sym(L))


@jax.custom_jvp
def expm_sym_eig(L: jax.Array, w: jax.Array, V: jax.Array) -> jax.Array:
    """:func:`expm_sym` of ``L`` given its eigendecomposition ``sym(L) = V diag(w) V^T`` (e.g. the
    one :func:`clamp_log_eigs_eig` returns): no second ``eigh``. The derivative w.r.t. ``L`` is the
    same Daleckii-Krein rule; ``w`` and ``V`` are taken as constants (they must describe ``L``)."""
    return _reconstruct(V, jnp.exp(w))


@expm_sym_eig.defjvp
def _expm_sym_eig_jvp(primals, tangents):
    (L, w, V), (dL, _, _) = primals, tangents
    return _reconstruct(V, jnp.exp(w)), _dk_apply(V, _dd_exp(w), dL)


def logm_spd(P: jax.Array) -> jax.Array:
    """Principal matrix logarithm of the SPD matrix ``sym(P)``: ``V diag(log(p)) V^T``.

    Inverse of :func:`expm_sym`. Eigenvalues ``<= 0`` give ``nan``/``-inf`` (the input must be SPD;
    check with :func:`is_spd`). Derivatives use the Daleckii-Krein rule with stable divided
    differences of ``log``.
    """
    return _logm_core(sym(P))


def _clip_dd(w, lo, hi):
    """Divided differences of ``clip(., lo, hi)`` (piecewise linear, so exact away from kinks)."""
    a, b = _pairs(w)
    fa = jnp.clip(a, lo, hi)
    fb = jnp.clip(b, lo, hi)
    diff = a - b
    tol = 1e-12 * (1.0 + jnp.abs(a) + jnp.abs(b))
    close = jnp.abs(diff) <= tol
    mid = 0.5 * (a + b)
    fprime = ((mid > lo) & (mid < hi)).astype(w.dtype)
    return jnp.where(close, fprime, (fa - fb) / jnp.where(close, 1.0, diff))


@jax.custom_jvp
def _clamp_core(L, lo, hi):
    # lo, hi: shape L.shape[:-2] (one bound per matrix of a batch)
    w, V = jnp.linalg.eigh(L)
    return _reconstruct(V, jnp.clip(w, lo[..., None], hi[..., None]))


@_clamp_core.defjvp
def _clamp_core_jvp(primals, tangents):
    (L, lo, hi), (dL, dlo, dhi) = primals, tangents
    w, V = jnp.linalg.eigh(L)
    lo1, hi1 = lo[..., None], hi[..., None]
    out = _reconstruct(V, jnp.clip(w, lo1, hi1))
    dout = _dk_apply(V, _clip_dd(w, lo1[..., None], hi1[..., None]), dL)
    # clip(x, lo, hi) moves with lo where x < lo and with hi where x > hi.
    dw = (w < lo1).astype(w.dtype) * jnp.expand_dims(dlo, -1) + (w > hi1).astype(
        w.dtype
    ) * jnp.expand_dims(dhi, -1)
    dout = dout + _reconstruct(V, dw)
    return out, dout


def clamp_log_eigs(L: jax.Array, lo, hi) -> jax.Array:
    """Clamp the eigenvalues of the symmetric ``sym(L)`` to ``[lo, hi]`` (requires ``lo <= hi``).

    ``L' = V diag(clip(l, lo, hi)) V^T``. Then ``P = expm(L')`` has spectrum in
    ``[exp(lo), exp(hi)]``, so ``P`` is SPD with ``condition_number(P) <= exp(hi - lo)``; the same
    bound holds for any convex combination of two such matrices (e.g. ``P_track``, eq. 46).
    ``lo``/``hi`` may be traced scalars. Differentiable (Daleckii-Krein rule for ``clip``).
    """
    L = sym(L)
    lo = jnp.asarray(lo, L.dtype) * jnp.ones(L.shape[:-2], L.dtype)
    hi = jnp.asarray(hi, L.dtype) * jnp.ones(L.shape[:-2], L.dtype)
    return _clamp_core(L, lo, hi)


@jax.custom_jvp
def _clamp_eig_core(L, lo, hi):
    w, V = jnp.linalg.eigh(L)
    wc = jnp.clip(w, lo[..., None], hi[..., None])
    return _reconstruct(V, wc), wc, V


@_clamp_eig_core.defjvp
def _clamp_eig_core_jvp(primals, tangents):
    (L, lo, hi), (dL, dlo, dhi) = primals, tangents
    w, V = jnp.linalg.eigh(L)
    lo1, hi1 = lo[..., None], hi[..., None]
    wc = jnp.clip(w, lo1, hi1)
    dout = _dk_apply(V, _clip_dd(w, lo1[..., None], hi1[..., None]), dL)
    dw = (w < lo1).astype(w.dtype) * jnp.expand_dims(dlo, -1) + (w > hi1).astype(w.dtype) * jnp.expand_dims(dhi, -1)
    dout = dout + _reconstruct(V, dw)
    return (_reconstruct(V, wc), wc, V), (dout, jnp.zeros_like(wc), jnp.zeros_like(V))


def clamp_log_eigs_eig(L: jax.Array, lo, hi) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`clamp_log_eigs` and the eigendecomposition of its result, ``(L', w', V)`` with
    ``L' = V diag(w') V^T`` (from the one ``eigh`` the clamp needs; ``w'`` and ``V`` carry no
    derivative: use them for :func:`expm_sym_eig`, whose derivative goes through ``L'``)."""
    L = sym(L)
    lo = jnp.asarray(lo, L.dtype) * jnp.ones(L.shape[:-2], L.dtype)
    hi = jnp.asarray(hi, L.dtype) * jnp.ones(L.shape[:-2], L.dtype)
    return _clamp_eig_core(L, lo, hi)


def condition_number(P: jax.Array) -> jax.Array:
    """2-norm condition number of the symmetric ``sym(P)``: ``max|l| / min|l|`` (``inf`` if singular)."""
    w = jnp.abs(jnp.linalg.eigvalsh(sym(P)))
    wmax = jnp.max(w, axis=-1)
    wmin = jnp.min(w, axis=-1)
    return jnp.where(wmin > 0, wmax / jnp.where(wmin > 0, wmin, 1.0), jnp.inf)


def is_spd(P: jax.Array, min_eig: float = 0.0, sym_rtol: float = 1e-10) -> jax.Array:
    """Boolean (jittable): ``P`` is finite, symmetric to ``sym_rtol`` (relative Frobenius) and its
    smallest eigenvalue exceeds ``min_eig``."""
    P = jnp.asarray(P)
    finite = jnp.all(jnp.isfinite(P), axis=(-2, -1))
    Pf = jnp.where(jnp.isfinite(P), P, 0.0)
    asym = jnp.linalg.norm(Pf - _mT(Pf), axis=(-2, -1))
    symmetric = asym <= sym_rtol * jnp.linalg.norm(Pf, axis=(-2, -1))
    lmin = jnp.min(jnp.linalg.eigvalsh(sym(Pf)), axis=-1)
    return finite & symmetric & (lmin > min_eig)

