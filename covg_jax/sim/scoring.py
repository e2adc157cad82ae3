"""Scoring that says why an episode failed: failure reasons, the oracle reference, SPL, the worst
episodes.

* Failure reasons: ``sim.REASONS``, one per episode (``EpisodeMetrics.reason``, defined in
  ``sim.end_reason``); :func:`reason_rates` gives one rate per reason.
* Oracle reference (``planning.oracle_reference``): per scene, whether the privileged planner finds a
  collision-free path for the footprint inflated to r_f, and the shortest path length L*.
* SPL, success weighted by path length (Anderson et al. 2018, the embodied-navigation metric):
  SPL_i = S_i * L*_i / max(p_i, L*_i) with p_i the base path length driven. A scene the oracle
  cannot solve has no L*: its SPL is NaN, it is left out of the mean SPL, and it is counted in
  ``oracle_unsolvable`` (never silently dropped from the other rates).
* Worst episodes (:func:`worst_indices`): failures first (in ``REASONS`` order of severity:
  collision, lost, then stalls and timeouts), then the highest final error.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from covg_jax.config import Config
from covg_jax.sim.episode import REASONS

SEVERITY = {"collision": 0, "lost": 1, "spin": 2, "stall_blocked": 3, "stall_open": 4, "stall_near_goal": 5,
            "timeout": 6, "success": 7}


def reason_names(codes) -> list[str]:
    return [REASONS[int(c)] for c in np.asarray(codes).reshape(-1)]


def reason_rates(codes, valid) -> dict[str, float]:
    """``{"reason_<name>_rate": fraction of valid episodes}`` for every reason (summing to 1)."""
    codes = np.asarray(codes)[np.asarray(valid, bool)]
    n = max(len(codes), 1)
    return {f"reason_{r}_rate": float(np.sum(codes == i) / n) if len(codes) else float("nan") for i, r in enumerate(REASONS)}


def spl(success, path_length_m, oracle_length_m) -> np.ndarray:
    """Per-episode SPL = S * L* / max(p, L*) (NaN where L* is not finite: no oracle path)."""
    S = np.asarray(success, float)
    p = np.asarray(path_length_m, float)
    L = np.asarray(oracle_length_m, float)
    ok = np.isfinite(L) & (L >= 0)
    Ls = np.where(ok, L, 1.0)
    denom = np.maximum(np.maximum(p, Ls), 1e-9)
    out = np.where(Ls <= 1e-9, S, S * Ls / denom)  # start at the goal: SPL = success
    return np.where(ok, out, np.nan)


@functools.lru_cache(maxsize=8)
def _reference_fn(cfg: Config):
    """One jitted, vmapped ``planning.oracle_reference`` per config (compiled once per shape)."""
    from covg_jax.control import planning

    return jax.jit(jax.vmap(lambda sc: planning.oracle_reference(cfg, sc)))


def oracle_references(cfg: Config, scenes, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """``(solvable, length_m)`` per scene from the privileged planner (``planning.oracle_reference``),
    vmapped in chunks; length is +inf where the scene is not solvable."""
    from covg_jax.control import planning

    n = int(np.asarray(scenes.start_state).shape[0])
    fn = _reference_fn(cfg)
    sol, length = [], []
    for a in range(0, n, chunk):
        sub = jax.tree_util.tree_map(lambda x: x[a:a + chunk], scenes)
        s, L = fn(sub)
        sol.append(np.asarray(s, bool))
        length.append(np.asarray(L, float))
    solvable = np.concatenate(sol)
    L = np.where(solvable, np.concatenate(length), np.inf)
    return solvable, L


def score_summary(metrics, solvable, oracle_length_m) -> dict:
    """Reason rates, mean SPL (over oracle-solvable valid scenes), oracle-solvable counts and the
    success rate on the oracle-solvable scenes."""
    valid = np.asarray(metrics.valid, bool)
    sol = np.asarray(solvable, bool)
    s = spl(metrics.success, metrics.path_length_m, oracle_length_m)
    sv = valid & sol
    out = reason_rates(metrics.reason, valid)
    out["mean_spl"] = float(np.mean(s[sv])) if sv.any() else float("nan")
    out["oracle_solvable"] = int(sv.sum())
    out["oracle_unsolvable"] = int((valid & ~sol).sum())
    out["success_rate_on_solvable"] = float(np.mean(np.asarray(metrics.success, float)[sv])) if sv.any() else float("nan")
    return out


def badness(metrics) -> tuple[np.ndarray, np.ndarray]:
    """``(severity, -final error)`` per episode: the sort keys of :func:`worst_indices` (smaller is
    worse; a non-finite error counts as 1e9 px)."""
    sev = np.array([SEVERITY[r] for r in reason_names(metrics.reason)], float)
    err = np.asarray(metrics.final_error_px, float)
    return sev, -np.where(np.isfinite(err), err, 1e9)


def worst_indices(metrics, k: int = 8) -> np.ndarray:
    """Indices of the ``k`` worst valid episodes: failures first (most severe reason first), then the
    highest final error."""
    sev, neg_err = badness(metrics)
    idx = np.flatnonzero(np.asarray(metrics.valid, bool))
    order = np.lexsort((neg_err[idx], sev[idx]))  # primary: severity, secondary: -error
    return idx[order[: min(k, len(idx))]]


__all__ = ["REASONS", "SEVERITY", "reason_names", "reason_rates", "spl", "oracle_references", "score_summary",
           "badness", "worst_indices"]
