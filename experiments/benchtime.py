"""The one timing helper of the benchmarks (``bench_*.py`` import it; run from any directory)."""

from __future__ import annotations

import time

import numpy as np


def time_calls(fn, *args, repeats: int = 3, warmup: int = 1) -> np.ndarray:
    """Wall seconds of ``repeats`` consecutive calls of ``fn(*args)``, each waited for with
    ``jax.block_until_ready``, after ``warmup`` untimed calls (the first compiles)."""
    return time_interleaved({"fn": (fn, args)}, repeats=repeats, warmup=warmup, block=max(repeats, 1))["fn"]


def time_interleaved(calls: dict, repeats: int = 3, warmup: int = 1, block: int = 10) -> dict:
    """Wall seconds of ``repeats`` calls of each of ``calls`` (name -> ``(fn, args)``), timed in
    rounds: every round makes ``block`` consecutive calls of each, in turn, so that the samples of
    every call are spread over the same stretches of a shared, noisy machine (a paired comparison:
    ratios of the medians are what to read), while the calls of a block find their program in the
    caches (``block`` 1 measures every call cold). After ``warmup`` untimed calls of each (the
    first compiles). Returns name -> array of seconds."""
    import jax

    for fn, args in calls.values():
        for _ in range(warmup):
            jax.block_until_ready(fn(*args))
    out = {name: np.empty(repeats) for name in calls}
    for start in range(0, repeats, block):
        for name, (fn, args) in calls.items():
            for i in range(start, min(start + block, repeats)):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*args))
                out[name][i] = time.perf_counter() - t0
    return out
