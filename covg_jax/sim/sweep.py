"""The main job: closed-loop episodes over many scenes from a config, with a summary and figures.

    summary = run_sweep(cfg, scenes=N, seed=S, out_dir=DIR)

Scenes are drawn by ``scene_sampler.sample_scenes`` (random mode) or are the configured scene with
a jittered start pose (``fixed=True``, docs/simulation.md). Everything random comes from ``seed``:
the same seed gives the same sweep, chunked or sharded.
"""

from __future__ import annotations

import dataclasses

import csv
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax import distributed as dist
from covg_jax.control import controller as ctl
from covg_jax.control import controllers
from covg_jax.sim import episode as sim
from covg_jax.config import Config, ConfigError
from covg_jax.fsutil import atomic_folder
from covg_jax.model.scene import Scene, point_gimbal, scene_from_config
from covg_jax.sim.scene_sampler import sample_scenes

CSV_FIELDS = (
    "scene", "valid", "success", "collision", "stall", "lost", "steps", "fov_violation_steps", "qp_failures",
    "min_clearance_m", "rmse_px", "final_error_px", "time_to_success_s", "goal_distance_m", "reached_goal", "path_length_m",
    "control_effort", "reason", "oracle_solvable", "oracle_length_m", "spl", "final_corridor_m",
)


def fixed_scenes(cfg: Config, n: int, key, dtype=jnp.float32, xy_jitter: float = 0.2, heading_jitter: float = 0.1) -> Scene:
    """``n`` copies of the configured scene, each with its start pose jittered (uniform, +-)."""
    base = scene_from_config(cfg, dtype)
    u = jax.random.uniform(key, (n, 3), dtype, -1.0, 1.0) * jnp.asarray([xy_jitter, xy_jitter, heading_jitter], dtype)

    def one(d):
        st = base.start_state.at[:3].add(d)
        if cfg.scene.point_gimbal_at_target:
            st = point_gimbal(cfg, st, base.target_points)
        return base.replace(start_state=st)

    return jax.jit(jax.vmap(one))(u)


def run_config(cfg: Config) -> Config:
    """What episodes are compiled for: the faults stripped (traced data, ``faults.strip``) and the
    scene generator's settings at their defaults (an episode reads its scene as data, never
    ``scene.random``), so configs that differ only in their generator or fault levels share one
    compiled program. The metrics are those of ``cfg``, bit for bit."""
    from covg_jax.config import RandomSceneConfig
    from covg_jax.sim import faults as flt

    cfg = flt.strip(cfg)
    if cfg.scene.random != RandomSceneConfig():
        cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, random=RandomSceneConfig()))
    return cfg


def make_scenes(cfg: Config, n: int, seed: int, fixed: bool, dtype=jnp.float32) -> Scene:
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    return fixed_scenes(cfg, n, key, dtype) if fixed else sample_scenes(key, cfg, n, dtype)


def summarize(cfg: Config, metrics: sim.EpisodeMetrics, seed: int, timings: dict, devices: int) -> dict:
    m = metrics
    valid = np.asarray(m.valid, bool)
    steps = np.asarray(m.steps, float)
    n = int(valid.sum())
    tot_steps = max(float(steps[valid].sum()), 1.0)
    rate = lambda a: float(np.asarray(a, float)[valid].mean()) if n else float("nan")
    run_s = timings.get("run_s", float("nan"))
    return {
        "controller": cfg.controller.name,
        "scenes": len(valid),
        "valid_scenes": n,
        "steps": int(cfg.sim.steps),
        "dt_s": cfg.sim.dt,
        "seed": int(seed),
        "success_rate": rate(m.success),
        "collision_rate": rate(m.collision),
        "stall_rate": rate(m.stall),
        "lost_rate": rate(m.lost),
        "reached_goal_rate": rate(m.reached_goal),
        "fov_violation_rate": float(np.asarray(m.fov_violation_steps, float)[valid].sum() / tot_steps),
        "qp_failure_rate": float(np.asarray(m.qp_failures, float)[valid].sum() / max(float(np.asarray(m.qp_solves, float)[valid].sum()), 1.0)),
        "min_clearance_m": float(np.min(np.asarray(m.min_clearance_m)[valid])) if n else float("nan"),
        "mean_min_clearance_m": rate(m.min_clearance_m),
        "median_rmse_px": float(np.median(np.asarray(m.rmse_px)[valid])) if n else float("nan"),
        "median_final_error_px": float(np.median(np.asarray(m.final_error_px)[valid])) if n else float("nan"),
        # episode scene-steps (scenes x sim.steps, the steps a chunk skipped once all its episodes
        # ended included) per second of run time, and the steps actually simulated per second
        "scene_steps_per_s": float(len(valid) * cfg.sim.steps / run_s) if run_s > 0 else float("nan"),
        "simulated_scene_steps_per_s": float(timings.get("simulated_scene_steps", 0) / run_s) if run_s > 0 else float("nan"),
        "compile_s": timings.get("compile_s", float("nan")),
        "trace_s": timings.get("trace_s", float("nan")),  # of compile_s: tracing and lowering (the cache cannot skip it)
        "wall_s": timings.get("wall_s", float("nan")),
        "segment_steps": int(sim.segment_steps(cfg)),
        "segments_run": int(timings.get("segments_run", 0)),
        "segments_skipped": int(timings.get("segments_skipped", 0)),
        "devices": int(devices),
    }


def write_csv(path: Path, metrics: sim.EpisodeMetrics, extra: dict | None = None) -> None:
    """per_scene.csv: one row per scene; ``reason`` as its name (``sim.REASONS``); ``extra`` holds
    per-scene columns computed outside the episode (oracle reference, SPL); missing ones are blank."""
    from covg_jax.sim.scoring import reason_names

    extra = extra or {}
    reasons = reason_names(metrics.reason)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        n = len(np.asarray(metrics.valid))
        cols = {}
        for f in CSV_FIELDS[1:]:
            if f == "reason":
                continue
            if f in extra:
                cols[f] = np.asarray(extra[f])
            elif hasattr(metrics, f):
                cols[f] = np.asarray(getattr(metrics, f))
        for i in range(n):
            row = [i]
            for f in CSV_FIELDS[1:]:
                if f == "reason":
                    row.append(reasons[i])
                    continue
                if f not in cols:
                    row.append("")
                    continue
                v = cols[f][i]
                row.append(int(v) if v.dtype == bool or np.issubdtype(v.dtype, np.integer) else f"{float(v):.6g}")
            w.writerow(row)


def episode_title(metrics, i: int, extra: dict | None = None) -> str:
    """Panel title of episode ``i``: scene, reason, final error, goal distance (and SPL)."""
    from covg_jax.sim.scoring import reason_names

    r = reason_names(np.asarray(metrics.reason)[i:i + 1])[0]
    t = (f"scene {i}: {r}, {float(np.asarray(metrics.final_error_px)[i]):.0f} px, "
         f"{float(np.asarray(metrics.goal_distance_m)[i]):.2f} m to goal")
    if extra and "spl" in extra and np.isfinite(extra["spl"][i]):
        t += f", SPL {float(extra['spl'][i]):.2f}"
    return t


def resolve_params(cfg: Config, params, dtype=jnp.float32):
    """``(params, source)``: given parameters; ``"untrained"`` for the defaults; or ``None`` for the
    committed trained bundle of ``checkpoints/`` whose config matches (``bundle.default_params``),
    falling back to the untrained defaults when none matches (and for the baselines)."""
    if params is not None and not isinstance(params, str):
        return params, "given"
    if params is None and controllers.method(cfg.controller.name).policy == "covg":
        from covg_jax import bundle

        trained = bundle.default_params(cfg, dtype)
        if trained is not None:
            return trained, "trained bundle (checkpoints/)"
    elif isinstance(params, str) and params != "untrained":
        raise ConfigError("params", params, "expected ControllerParams, None or 'untrained'")
    return ctl.init_params(cfg, dtype), "untrained defaults"


class FigureEpisodes:
    """The episodes a sweep draws, kept from the sweep's own run (``sim.run_batch``'s ``on_chunk``):
    the first ``first`` scenes (trajectories.png) and the ``worst`` worst ones (worst_episodes.png,
    ``scoring.worst_indices``' order). The worst are chosen chunk by chunk: the global worst k are
    among the union of each chunk's worst k (one total order, ties by scene index), so only the
    current k candidates are held, never every trajectory."""

    def __init__(self, first: int, worst: int):
        self.first, self.worst = int(first), int(worst)
        self.trajectories: dict = {}  # scene index -> Trajectory (host arrays)
        self._candidates: list = []  # (severity, -final error, scene index) of the worst so far

    def __call__(self, start: int, metrics, trajectories) -> None:
        from covg_jax.sim import scoring

        n = int(np.asarray(metrics.valid).shape[0])
        worst = scoring.worst_indices(metrics, self.worst) if self.worst > 0 else np.zeros(0, int)
        sev, neg_err = scoring.badness(metrics)
        self._candidates = sorted(self._candidates + [(sev[i], neg_err[i], start + int(i)) for i in worst])[: self.worst]
        keep = {c[2] for c in self._candidates} | set(range(min(self.first, n + start)))
        rows = np.array(sorted(i - start for i in keep if start <= i < start + n), int)
        if len(rows):
            tr = trajectories(rows)
            for j, r in enumerate(rows):
                self.trajectories[start + int(r)] = jax.tree_util.tree_map(lambda a: a[j], tr)
        self.trajectories = {i: t for i, t in self.trajectories.items() if i in keep}

    def stacked(self, indices):
        """The trajectories of ``indices`` stacked (leading axis ``len(indices)``)."""
        return jax.tree_util.tree_map(lambda *a: np.stack(a), *[self.trajectories[int(i)] for i in indices])


def run_sweep(
    cfg: Config,
    scenes: int,
    seed: int = 0,
    out_dir: str | Path | None = None,
    controller: str | None = None,
    fixed: bool = False,
    dtype=jnp.float32,
    mesh=None,
    progress: bool = True,
    plot_episodes: int = 8,
    params: ctl.ControllerParams | str | None = None,
    oracle: bool = True,
    worst: int = 8,
    bag_episodes: int = 0,
) -> dict:
    """Run the sweep; write ``per_scene.csv``, ``summary.json`` and figures to ``out_dir``.

    ``params``: None (default) uses the committed trained bundle when its config matches
    (``resolve_params``), ``"untrained"`` the defaults, or given ControllerParams.

    ``oracle``: score against the privileged planner (``scoring``): per-scene oracle solvability,
    oracle path length and SPL in ``per_scene.csv``, ``mean_spl`` and the oracle counts in
    ``summary.json``; the reason rates are always there. ``worst``: episodes in
    ``worst_episodes.png`` (failures first, then the highest final error). ``bag_episodes``: the
    first N episodes also as ROS 2 bags in ``out_dir/bags/episode_000`` ... (``covg_jax.bag``).

    Outputs are written to a hidden partial folder beside ``out_dir`` and moved into place in one
    rename at the end: an interrupted sweep (Ctrl-C, a crash) leaves the previous complete outputs
    or none, never a half-written set.
    """
    if scenes < 1:
        raise ConfigError("--scenes", scenes, "must be >= 1")
    t_start = time.perf_counter()
    cfg = controllers.configure(cfg, controller)
    params, params_source = resolve_params(cfg, params, dtype)
    sc = make_scenes(cfg, scenes, seed, fixed, dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2), scenes)
    mesh = sim.scene_mesh() if mesh is None else mesh
    timings: dict = {}
    bar = None
    writer = dist.is_writer()  # across processes (covg_jax.distributed) only process 0 reports and writes
    if progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=scenes * cfg.sim.steps, unit="scene-step", unit_scale=True, desc=f"{cfg.controller.name} sweep")

    def tick(done, total):  # scene-steps, after each time segment (sim.run_batch)
        if bar is not None:
            bar.set_postfix(scenes=f"{done // cfg.sim.steps}/{scenes}", skipped_segments=timings.get("segments_skipped", 0),
                            refresh=False)
            bar.update(done - bar.n)

    # the episodes the figures draw and the bags record, kept from this run (no second program)
    figure_episodes = FigureEpisodes(min(max(plot_episodes, bag_episodes), scenes) if out_dir is not None else 0,
                                     worst if out_dir is not None else 0)
    try:
        metrics = sim.run_batch(cfg, params, sc, keys, mesh=mesh, progress=tick, timings=timings, on_chunk=figure_episodes)
    finally:
        if bar is not None:
            bar.close()
    timings["wall_s"] = time.perf_counter() - t_start
    summary = summarize(cfg, metrics, seed, timings, mesh.size)
    summary["params"] = params_source
    if dist.process_count() > 1:  # (a single-process summary.json is unchanged)
        summary["processes"] = dist.process_count()
    if not writer:
        return summary
    from covg_jax.sim import scoring

    extra: dict = {}
    if oracle:
        solvable, L = scoring.oracle_references(cfg, sc)
        extra = {"oracle_solvable": solvable, "oracle_length_m": L,
                 "spl": scoring.spl(metrics.success, metrics.path_length_m, L)}
        summary.update(scoring.score_summary(metrics, solvable, L))
    else:
        summary.update(scoring.reason_rates(metrics.reason, metrics.valid))
    if out_dir is None:
        return summary
    with atomic_folder(out_dir) as partial:
        write_csv(partial / "per_scene.csv", metrics, extra)
        k = min(plot_episodes, scenes)
        from covg_jax.sim import plots

        idx = scoring.worst_indices(metrics, worst)
        both = np.concatenate([np.arange(k), idx]).astype(int)  # the episodes of both figures, kept from this run
        if len(both):
            sub_all = jax.tree_util.tree_map(lambda a: a[both], sc)
            trajs_all = figure_episodes.stacked(both)
            part = lambda tree, a, b: jax.tree_util.tree_map(lambda x: x[a:b], tree)  # noqa: E731
            if k > 0:
                plots.sweep_figures(cfg, part(sub_all, 0, k), part(trajs_all, 0, k), metrics, partial, shared_obstacles=fixed)
            if len(idx):
                plots.worst_episodes(cfg, part(sub_all, k, len(both)), part(trajs_all, k, len(both)),
                                     [episode_title(metrics, int(i), extra) for i in idx], partial / "worst_episodes.png")
        if bag_episodes > 0:
            from covg_jax.sim import record

            nb = min(bag_episodes, scenes)
            record.record_episodes(partial / "bags", cfg, jax.tree_util.tree_map(lambda a: a[:nb], sc), keys[:nb], params,
                                   trajs=figure_episodes.stacked(range(nb)))
            summary["bag_episodes"] = nb
        summary["wall_s"] = time.perf_counter() - t_start
        (partial / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
