"""The one timing helper of the benchmarks (``bench_*.py`` import it; run from any directory)."""

from __future__ import annotations

import time

import numpy as np


def time_calls(fn, *args, repeats: int = 3, warmup: int = 1) -> np.ndarray:
    """Wall seconds of ``repeats`` calls of ``fn(*args)``, each waited for with
    ``jax.block_until_ready``, after ``warmup`` untimed calls (the first compiles)."""
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out[i] = time.perf_counter() - t0
    return out
