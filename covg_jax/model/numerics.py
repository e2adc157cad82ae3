"""Small numerical helpers with gradients that stay finite where the textbook formula's do not
(used by the lidar model and the guidance, whose training-time gradients pass through them)."""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def safe_sqrt(x: Array) -> Array:
    """sqrt(max(x, 0)) with a finite gradient at and below 0 (0 there)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_norm(v: Array) -> Array:
    """Euclidean norm over the last axis, with a finite (zero) gradient at v = 0."""
    return safe_sqrt(jnp.sum(v * v, axis=-1))


def solve_spd(A: Array, b: Array) -> Array:
    """x = A^-1 b for a small SPD A (n x n, n static; ``b`` (n,) or (n, k)) by Gauss-Jordan
    elimination without pivoting (stable for SPD matrices), one whole-array update per pivot: no
    LAPACK call (each costs ~10 us on CPU, more than the arithmetic of a 4 x 4 system, and
    ``jnp.linalg.solve`` adds a pivot-permutation loop), and n fused loops where a Cholesky
    unrolled into scalars made ~25 small kernels."""
    n = A.shape[0]
    vec = b.ndim == 1
    M = jnp.concatenate([A, b[:, None] if vec else b], axis=1)  # (n, n + k)
    rows = jnp.arange(n)[:, None]
    for k in range(n):
        pivot_row = M[k] / M[k, k]
        M = jnp.where(rows == k, pivot_row[None], M - M[:, k:k + 1] * pivot_row[None])
    return M[:, n] if vec else M[:, n:]
