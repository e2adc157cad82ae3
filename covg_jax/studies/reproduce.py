"""``covg reproduce paper-a``: paper A section IV, regenerated side by side with one harness.

Three parts, each written as figures (PNG) and tables (Markdown + JSON) under ``out``:

1. **Simulation** (section IV.A, Fig. 3): the fixed paper scene (``configs/paper_sim.yaml``);
   CoVG-MPC, MPC-HC, the vision-centric PPC-IBVS of ref. [21] and classical IBVS on one map, their
   visual error versus time, and a table of final error, minimum clearance, collision, stall and
   time to reach the target region.
2. **Hardware-style run** (section IV.B, Figs. 4-6): ``configs/hardware.yaml`` at 50 Hz, the
   marker carried through a cluttered passage, pixel and lidar noise; ``hw_reps`` randomized
   repetitions (start pose jitter, noise seeds) averaged, plus the figures of repetition 0.
3. **Randomized comparison**: every method and ablation on the same ``scenes`` random scenes
   (``paper_sim``'s generator): success, collision, stall, FOV-violation and QP-failure rates with
   95% Wilson intervals, median RMSE with a 95% bootstrap interval.

Visual error (the paper prints ~2.0, ~0.3 and ~0.34 without a unit): we report the Euclidean norm
of the 8-vector of feature errors in normalised image coordinates, ||(s - s*) / f||_2
(``normalised_error``), beside the RMS pixel error.

Parameters: the committed trained bundle where its config matches the method's (``trained=True``,
the default, as ``covg sweep`` does: ``sweep.resolve_params``; today the 20 Hz, H = 10 CoVG-MPC
configs, so the simulation part's CoVG-MPC row), the untrained defaults elsewhere and with
``trained=False`` (``covg reproduce paper-a --untrained``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.control import controllers
from covg_jax.sim import episode as sim, sweep
from covg_jax.config import Config, replace, resolve_config
from covg_jax.model.scene import scene_from_config, target_offset

SIM_METHODS = ("covg_mpc", "covg_mpc_paper", "mpc_hc", "ppc_ibvs", "ibvs")
ALL_METHODS = ("oracle", "covg_mpc", "mppi", "covg_mpc_paper", "mpc_hc", "ppc_ibvs", "ibvs", "ibvs_depth_est",
               "covg_no_projection", "covg_no_vicg", "covg_no_adp")
PAPER_SIM = {  # paper A section IV.A, Fig. 3b and text
    "covg_mpc": "converges smoothly, error ~0.34, reaches the target region",
    "covg_mpc_paper": "converges smoothly, error ~0.34, reaches the target region",
    "mpc_hc": "no feasible solution, stalls before the obstacles, error plateaus ~2.0",
    "ppc_ibvs": "collides with the upcoming obstacle, error oscillates ~0.3",
}
# The randomized comparison runs paper_sim at 10 Hz with H = 5 (the same 0.5 s prediction time as
# H = 10 at 20 Hz): a QP of n = 25, m = 195 instead of 50 x 390 costs ~8x less, which is what lets
# 8 methods x 1000 scenes x 30 s fit in the 30-minute budget on 2 cores. On the paper scene this
# variant gives the same outcomes as the full-rate one (docs/paper_a.md). ``--random-full`` keeps
# the full-rate config instead.
REASON_COLUMNS = ("lost", "stall_near_goal", "stall_blocked", "stall_open", "spin", "timeout")
RANDOM_OVERRIDES = {"sim.dt": 0.1, "controller.horizon": 5, "sim.steps": 300}
PAPER_HW = {"min_obstacle_distance_m": 0.51, "safety_threshold_m": 0.3, "rmse_px": 2.17, "fov_violation_rate": 0.0, "qp_failure_rate": 0.0}


def method_params(cfg: Config, dtype, trained: bool):
    """The parameters a method runs with: the committed bundle matching ``cfg`` if ``trained``
    (the untrained defaults where none matches), else the untrained defaults; and their source."""
    return sweep.resolve_params(cfg, None if trained else "untrained", dtype)


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a proportion k/n."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_median(x: np.ndarray, seed: int = 0, reps: int = 2000) -> tuple[float, float, float]:
    """Median and its 95% percentile-bootstrap interval."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (float("nan"),) * 3
    rng = np.random.default_rng(seed)
    meds = np.median(rng.choice(x, size=(reps, len(x)), replace=True), axis=1)
    return float(np.median(x)), float(np.percentile(meds, 2.5)), float(np.percentile(meds, 97.5))


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its normal-approximation 95% interval."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return float("nan"), float("nan")
    return float(np.mean(x)), float(1.96 * np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def normalised_error(cfg: Config, s: np.ndarray, s_star: np.ndarray) -> np.ndarray:
    """||(s - s*) / f||_2 over the 8 coordinates (normalised image units), along the last axis."""
    f = np.tile([cfg.camera.fx, cfg.camera.fy], 4)
    return np.linalg.norm((np.asarray(s) - np.asarray(s_star)) / f, axis=-1)


def _fmt(x, nd=2):
    if isinstance(x, str):
        return x
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{nd}f}"


def markdown_table(header: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_fmt(v) if not isinstance(v, str) else v for v in r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _outcome(m) -> str:
    """The episode's one failure reason (``sim.REASONS``)."""
    return sim.REASONS[int(m.reason)]


# --------------------------------------------------------------------------------------------
# 1. simulation (Fig. 3)
# --------------------------------------------------------------------------------------------
def _time_to_region(cfg: Config, scene, traj) -> float:
    n = int(np.sum(np.asarray(traj.active))) + 1
    X = np.asarray(traj.states)[:n]
    t = cfg.sim.dt * np.arange(n)
    offsets = jax.vmap(lambda tt: target_offset(scene, tt))(jnp.asarray(t, X.dtype))
    goal = np.asarray(scene.desired_state[:2] + offsets[:, :2])
    hit = np.nonzero(np.linalg.norm(X[:, :2] - goal, axis=1) <= cfg.sim.goal_radius)[0]
    return float(t[hit[0]]) if len(hit) else float("inf")


def simulation(out: Path, steps: int | None = None, methods=SIM_METHODS, dtype=jnp.float32, trained: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from covg_jax.sim import plots

    base = resolve_config("paper_sim")
    if steps is not None:
        base = replace(base, **{"sim.steps": steps})
    rows, results, trajs = [], {}, {}
    for name in methods:
        cfg = controllers.configure(base, name)
        scene = scene_from_config(cfg, dtype)
        params, source = method_params(cfg, dtype, trained)
        traj, m = sim.rollout(cfg, params, scene, jax.random.PRNGKey(0))
        n = int(m.steps) + 1
        S = np.asarray(traj.s)[:n]
        err_n = normalised_error(cfg, S, scene.s_star)
        res = {
            "label": controllers.label(name), "outcome": _outcome(m), "steps": int(m.steps),
            "final_error_norm": float(err_n[-1]), "final_error_px": float(m.final_error_px), "rmse_px": float(m.rmse_px),
            "min_clearance_m": float(m.min_clearance_m), "collision": bool(m.collision), "stall": bool(m.stall),
            "time_to_region_s": _time_to_region(cfg, scene, traj), "goal_distance_m": float(m.goal_distance_m),
            "qp_failures": int(m.qp_failures), "fov_violation_steps": int(m.fov_violation_steps),
            "paper": PAPER_SIM.get(name, "not in the paper's Fig. 3"), "params": source,
        }
        results[name] = res
        trajs[name] = (cfg, scene, traj, n, err_n)
        rows.append([res["label"], res["outcome"], res["final_error_norm"], res["final_error_px"], res["min_clearance_m"],
                     "yes" if res["collision"] else "no", "yes" if res["stall"] else "no", res["time_to_region_s"], res["paper"]])
    header = ["method", "outcome", "final error (norm.)", "final error (px RMS)", "min clearance (m)", "collision", "stall",
              "time to region (s)", "paper A (Fig. 3)"]
    table = markdown_table(header, rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table_simulation.md").write_text(table)
    (out / "table_simulation.json").write_text(json.dumps(results, indent=2) + "\n")

    colours = {"covg_mpc": "tab:blue", "covg_mpc_paper": "tab:brown", "mpc_hc": "tab:orange", "ppc_ibvs": "tab:green", "ibvs": "tab:red",
               "mppi": "tab:pink"}
    fig, ax = plt.subplots(figsize=(7, 6))
    scene0 = trajs[methods[0]][1]
    plots.draw_obstacles(ax, scene0)
    for name, (cfg, scene, traj, n, _) in trajs.items():
        X = np.asarray(traj.states)[:n]
        ax.plot(X[:, 0], X[:, 1], lw=1.8, color=colours.get(name), label=f"{controllers.label(name)} ({results[name]['outcome']})")
        ax.plot(X[-1, 0], X[-1, 1], "o", color=colours.get(name))
    P = np.asarray(scene0.target_points)
    ax.plot(P[0], P[1], "s", color="k", ms=5, label="target points (eq. 48)")
    g = np.asarray(scene0.desired_state)
    ax.plot(g[0], g[1], "*", color="tab:purple", ms=12, label="goal (sees s*)")
    x0 = np.asarray(scene0.start_state)
    ax.plot(x0[0], x0[1], "^", color="k", ms=8, label="start")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Paper A Fig. 3a (reproduced): trajectories on the paper scene")
    plots.save(fig, out / "fig3a_trajectories.png", 110)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, (cfg, scene, traj, n, err_n) in trajs.items():
        t = cfg.sim.dt * np.arange(n)
        axes[0].plot(t, err_n, color=colours.get(name), label=controllers.label(name))
        axes[1].plot(t, sim.rms_px(np.asarray(traj.s)[:n], np.asarray(scene.s_star)), color=colours.get(name))
    axes[0].set_ylabel("||(s - s*)/f||  (normalised)")
    axes[1].set_ylabel("RMS pixel error (px)")
    for a in axes:
        a.set_xlabel("t (s)")
        a.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Paper A Fig. 3b (reproduced): visual error versus time")
    plots.save(fig, out / "fig3b_error.png", 110)
    return {"table": results, "markdown": table}


# --------------------------------------------------------------------------------------------
# 2. hardware-style run (Figs. 4-6)
# --------------------------------------------------------------------------------------------
def hardware(out: Path, reps: int = 100, steps: int | None = None, seed: int = 0, dtype=jnp.float32, progress=None,
             trained: bool = True) -> dict:
    from covg_jax.sim import plots

    cfg = controllers.configure(resolve_config("hardware"), "covg_mpc")
    if steps is not None:
        cfg = replace(cfg, **{"sim.steps": steps})
    scenes = sweep.make_scenes(cfg, reps, seed, fixed=True, dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2), reps)
    params, source = method_params(cfg, dtype, trained)
    t0 = time.perf_counter()
    m = sim.run_batch(cfg, params, scenes, keys, mesh=sim.scene_mesh(), progress=progress)
    wall = time.perf_counter() - t0
    valid = np.asarray(m.valid)
    clr = np.asarray(m.min_clearance_m)[valid]
    centre = clr + cfg.robot.radius  # distance from the robot centre to the nearest obstacle surface
    rmse = np.asarray(m.rmse_px)[valid]
    fov_ep = np.asarray(m.fov_violation_steps)[valid] > 0
    fails = int(np.sum(np.asarray(m.qp_failures)[valid]))
    solves = int(np.sum(np.asarray(m.qp_solves)[valid]))
    n = int(valid.sum())
    res = {
        "repetitions": n,
        "min_footprint_clearance_m": mean_ci(clr), "min_footprint_clearance_worst_m": float(np.min(clr)),
        "min_centre_distance_m": mean_ci(centre), "safety_buffer_m": cfg.robot.safety_buffer,
        "rmse_px": mean_ci(rmse), "rmse_px_median": float(np.median(rmse)),
        "fov_violation_episode_rate": float(np.mean(fov_ep)), "fov_violation_episode_rate_ci": wilson(int(fov_ep.sum()), n),
        "fov_violation_step_rate": float(np.sum(np.asarray(m.fov_violation_steps)[valid]) / max(solves, 1)),
        "qp_failure_rate": fails / max(solves, 1), "qp_failures": fails, "qp_solves": solves,
        "collision_rate": float(np.mean(np.asarray(m.collision)[valid])),
        "final_goal_distance_m": mean_ci(np.asarray(m.goal_distance_m)[valid]),
        "wall_s": wall, "paper": PAPER_HW, "params": source,
    }
    rows = [
        ["minimum obstacle distance, footprint (m)", f"{res['min_footprint_clearance_m'][0]:.2f} ± {res['min_footprint_clearance_m'][1]:.2f} (worst {res['min_footprint_clearance_worst_m']:.2f})", f"{PAPER_HW['min_obstacle_distance_m']} (threshold {PAPER_HW['safety_threshold_m']})"],
        ["minimum obstacle distance, robot centre (m)", f"{res['min_centre_distance_m'][0]:.2f} ± {res['min_centre_distance_m'][1]:.2f}", "—"],
        ["visual RMSE (px)", f"{res['rmse_px'][0]:.2f} ± {res['rmse_px'][1]:.2f} (median {res['rmse_px_median']:.2f})", f"{PAPER_HW['rmse_px']}"],
        ["FOV-violation rate (episodes with any)", f"{100 * res['fov_violation_episode_rate']:.1f}%", "0%"],
        ["QP-failure rate (solves)", f"{100 * res['qp_failure_rate']:.3f}% ({fails}/{solves})", "0%"],
        ["collision rate", f"{100 * res['collision_rate']:.1f}%", "—"],
        ["final distance to the viewing pose (m)", f"{res['final_goal_distance_m'][0]:.2f} ± {res['final_goal_distance_m'][1]:.2f}", "—"],
    ]
    table = markdown_table([f"hardware-style run, {n} repetitions (mean ± 95% CI)", "covg-jax", "paper A (IV.B)"], rows)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table_hardware.md").write_text(table)
    (out / "table_hardware.json").write_text(json.dumps(res, indent=2) + "\n")
    sc0 = jax.tree_util.tree_map(lambda a: a[0], scenes)
    traj, _ = sim.rollout(cfg, params, sc0, keys[0])
    figs = plots.run_figures(cfg, sc0, traj, out / "hardware_run0")
    return {"table": res, "markdown": table, "figures": [str(p) for p in figs]}


# --------------------------------------------------------------------------------------------
# 3. randomized comparison
# --------------------------------------------------------------------------------------------
def _write_random_tables(out: Path, rows, results: dict, base, scenes: int, seed: int, solvable, sc) -> str:
    """table_random.md and .json of the methods done so far (written after every method)."""
    header = ["method", "success % [95% CI]", "SPL", "success on oracle-solvable %", "collision %",
              "lost / stall near goal / stall blocked / stall open / spin / timeout %", "FOV violation %",
              "QP failures (% of solves)", "median RMSE px [95% CI]"]
    table = markdown_table(header, rows)
    out.mkdir(parents=True, exist_ok=True)
    results["_config"] = {"dt": base.sim.dt, "horizon": base.controller.horizon, "steps": base.sim.steps, "scenes": scenes, "seed": seed,
                          "oracle_solvable": int(np.sum(np.asarray(solvable) & np.asarray(sc.valid))),
                          "oracle_unsolvable": int(np.sum(~np.asarray(solvable) & np.asarray(sc.valid)))}
    table += (f"\nOracle-solvable scenes: {results['_config']['oracle_solvable']} of {int(np.sum(np.asarray(sc.valid)))} valid "
              f"({results['_config']['oracle_unsolvable']} not solvable; they stay in every rate above).\n")
    (out / "table_random.md").write_text(table)
    (out / "table_random.json").write_text(json.dumps(results, indent=2) + "\n")
    return table


def randomized(out: Path, scenes: int = 1000, steps: int | None = None, seed: int = 1, methods=ALL_METHODS,
               dtype=jnp.float32, progress: bool = True, full_rate: bool = False, trained: bool = True) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = resolve_config("paper_sim")
    if not full_rate:
        base = replace(base, **RANDOM_OVERRIDES)
    if steps is not None:
        base = replace(base, **{"sim.steps": steps})
    sc = sweep.make_scenes(base, scenes, seed, fixed=False, dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2), scenes)
    from covg_jax.sim import plots, scoring

    results, rows = {}, []
    per_scene = {}
    solvable, L_star = scoring.oracle_references(base, sc)
    for name in methods:
        cfg = controllers.configure(base, name)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=scenes * cfg.sim.steps, unit="scene-step", unit_scale=True, desc=f"random {name}")
        t0 = time.perf_counter()
        try:
            m = sim.run_batch(cfg, method_params(cfg, dtype, trained)[0], sc, keys, mesh=sim.scene_mesh(),
                              progress=(lambda d, t, b=bar: b.update(d - b.n)) if bar is not None else None)
        finally:
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - t0
        v = np.asarray(m.valid)
        n = int(v.sum())
        r = {}
        for key, arr in (("success", m.success), ("collision", m.collision), ("stall", m.stall),
                         ("fov_violation", np.asarray(m.fov_violation_steps) > 0)):
            k = int(np.sum(np.asarray(arr)[v]))
            r[key] = {"rate": k / max(n, 1), "ci95": wilson(k, n)}
        fails, solves = int(np.sum(np.asarray(m.qp_failures)[v])), int(np.sum(np.asarray(m.qp_solves)[v]))
        uses_qp = controllers.method(name).policy in ("covg", "mpc_hc")
        r["qp_failure"] = {"rate": fails / max(solves, 1) if uses_qp else None, "failures": fails, "solves": solves}
        med, lo, hi = bootstrap_median(np.asarray(m.rmse_px)[v])
        r["rmse_px_median"] = {"median": med, "ci95": (lo, hi)}
        r["reached_region"] = float(np.mean(np.asarray(m.reached_goal)[v]))
        r["score"] = scoring.score_summary(m, solvable, L_star)
        sv = v & np.asarray(solvable, bool)
        k_sv = int(np.sum(np.asarray(m.success)[sv]))
        r["success_on_solvable"] = {"rate": k_sv / max(int(sv.sum()), 1), "ci95": wilson(k_sv, int(sv.sum()))}
        r["scenes"] = n
        r["wall_s"] = wall
        r["label"] = controllers.label(name)
        results[name] = r
        per_scene[name] = m

        def pct(d):
            return f"{100 * d['rate']:.1f} [{100 * d['ci95'][0]:.1f}, {100 * d['ci95'][1]:.1f}]"

        sc_ = r["score"]
        rows.append([r["label"], pct(r["success"]), f"{sc_['mean_spl']:.3f}", pct(r["success_on_solvable"]), pct(r["collision"]),
                     " / ".join(f"{100 * sc_[f'reason_{k}_rate']:.1f}" for k in REASON_COLUMNS),
                     pct(r["fov_violation"]), f"{100 * r['qp_failure']['rate']:.2f}" if uses_qp else "n/a",
                     f"{med:.1f} [{lo:.1f}, {hi:.1f}]"])
        table = _write_random_tables(out, rows, results, base, scenes, seed, solvable, sc)  # after every method: nothing computed is lost

    fig, ax = plt.subplots(figsize=(10, 4))
    keys_ = ("success", "collision", "stall", "fov_violation")
    w = 0.8 / len(keys_)
    xs = np.arange(len(methods))
    for j, k in enumerate(keys_):
        rate = np.array([results[mn][k]["rate"] for mn in methods]) * 100
        lo = rate - np.array([results[mn][k]["ci95"][0] for mn in methods]) * 100
        hi = np.array([results[mn][k]["ci95"][1] for mn in methods]) * 100 - rate
        ax.bar(xs + (j - 1.5) * w, rate, w, yerr=[lo, hi], capsize=2, label=k.replace("_", " "))
    ax.set_xticks(xs, [controllers.label(mn) for mn in methods], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("% of scenes (95% Wilson CI)")
    ax.set_title(f"Randomized comparison on {scenes} scenes ({1 / base.sim.dt:.0f} Hz, H = {base.controller.horizon}, {base.sim.steps * base.sim.dt:.0f} s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    plots.save(fig, out / "random_rates.png", 110)
    return {"table": results, "markdown": table}


def reproduce_paper_a(out: str | Path = "out/paper_a", scenes: int = 1000, hw_reps: int = 100, sim_steps: int | None = None,
                      hw_steps: int | None = None, random_steps: int | None = None, progress: bool = True,
                      random_full_rate: bool = False, methods=ALL_METHODS, sim_methods=SIM_METHODS, trained: bool = True) -> dict:
    """All of paper A section IV into ``out`` (see the module docstring); returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings = {}
    summary = {}
    t = time.perf_counter()
    summary["simulation"] = simulation(out, sim_steps, methods=sim_methods, trained=trained)["table"]
    timings["simulation_s"] = time.perf_counter() - t
    t = time.perf_counter()
    summary["hardware"] = hardware(out, hw_reps, hw_steps, trained=trained)["table"]
    timings["hardware_s"] = time.perf_counter() - t
    t = time.perf_counter()
    summary["randomized"] = randomized(out, scenes, random_steps, progress=progress, full_rate=random_full_rate, methods=methods, trained=trained)["table"]
    timings["randomized_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    summary["timings"] = timings
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    md = ["# Paper A, reproduced by covg-jax\n", "## Simulation (section IV.A, Fig. 3)\n", (out / "table_simulation.md").read_text(),
          "\n## Hardware-style run (section IV.B)\n", (out / "table_hardware.md").read_text(),
          "\n## Randomized comparison\n", (out / "table_random.md").read_text(),
          f"\nWall time: {timings['total_s']:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items() if k != 'total_s')}).\n"]
    (out / "report.md").write_text("\n".join(md))
    return summary
