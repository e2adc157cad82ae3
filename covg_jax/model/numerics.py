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
