"""``covg robustness CONFIG [--out DIR]``: success and collision rate versus fault level.

For every method of ``robustness.methods`` and every fault kind of ``robustness.kinds``
(``faults.KINDS``: each fault alone, plus ``combined`` = all of them at once) at every level of
``robustness.levels`` (multiples of the nominal magnitudes ``robustness.nominal``), the same
``robustness.scenes`` scenes are run (paired design: the same scenes, episode keys and fault
draws in every cell and for every method; a higher level scales the same per-scene draws). The
fault-free cell (level 0) is shared by all kinds. Everything of one method is one ``run_batch``
over cells x scenes with one ``faults.FaultParams`` per episode, so each method compiles once.

Outputs (``--out``, default ``out/robustness``), written to a partial folder and moved into place
at the end (``fsutil.atomic_folder``):

* ``per_episode.csv``: one row per method, cell and scene (outcomes and metrics of ``sim``);
* ``results.csv`` / ``results.json``: per method and cell the success, collision, stall, lost and
  target-region rates with 95% Wilson intervals, the median RMSE, and paired changes against the
  fault-free cell;
* ``table_success.md``, ``table_collision.md``, ``table_region.md``, ``table_summary.md``;
* ``success.png``, ``collision.png``, ``target_region.png``: one panel per fault kind, rate versus
  level, one line per method with Wilson 95% intervals;
* ``report.md``: settings, timings, the tables and the figures.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.control import controllers
from covg_jax.sim import episode as sim, sweep
from covg_jax.sim import faults as flt
from covg_jax.config import Config, RobustnessConfig, replace
from covg_jax import distributed as dist
from covg_jax.fsutil import atomic_folder
from covg_jax.studies.reproduce import RANDOM_OVERRIDES, markdown_table, wilson

RATES = ("success", "collision", "stall", "lost", "reached_goal")
EPISODE_FIELDS = ("valid", "success", "collision", "stall", "lost", "reached_goal", "steps", "rmse_px", "final_error_px",
                  "min_clearance_m", "goal_distance_m", "qp_failures", "fov_violation_steps")
NONE = "none"  # the shared fault-free cell
COLOURS = {"covg_mpc": "tab:blue", "mpc_hc": "tab:orange", "ppc_ibvs": "tab:green", "ibvs": "tab:red"}


def cells(kinds, levels) -> list[tuple[str, float]]:
    """The (kind, level) cells: the shared fault-free cell first, then every kind at every
    level > 0."""
    return [(NONE, 0.0)] + [(k, float(m)) for k in kinds for m in levels if m > 0]


def cell_faults(rc: RobustnessConfig, kind: str, level: float):
    """The validated ``FaultsConfig`` of one cell."""
    if kind == NONE:
        return flt.scaled_config(rc.nominal, "combined", 0.0)
    return flt.scaled_config(rc.nominal, kind, level)


def magnitude(rc: RobustnessConfig, kind: str, level: float) -> str:
    """The cell's magnitude in units (for tables and tick labels)."""
    if kind == NONE or level == 0:
        return "none"
    if kind == "combined":
        return f"{level:g} x nominal"
    fc = cell_faults(rc, kind, level)
    (f,) = flt.KINDS[kind]
    v = getattr(fc, f)
    unit = flt.UNITS[f]
    if unit == "relative":
        return f"±{100 * v:.0f}%" if f != "wheel_slip" else f"≤{100 * v:.0f}%"
    if unit == "px":
        return f"{v:g} px"
    if unit == "s":
        return f"{v:g} s"
    if unit == "steps":
        return f"{v:g} steps"
    return f"p = {v:g}"


def experiment_config(cfg: Config, rc: RobustnessConfig) -> Config:
    """The simulation config of the experiment: ``reduced_rate`` (reproduce.RANDOM_OVERRIDES),
    ``steps``, and the ``faults`` / ``robustness`` sections stripped (faults are traced data)."""
    base = flt.strip(cfg)
    if rc.reduced_rate:
        base = replace(base, **RANDOM_OVERRIDES)
    if rc.steps > 0:
        base = replace(base, **{"sim.steps": rc.steps})
    return base


def build_inputs(base: Config, rc: RobustnessConfig, cell_list, dtype=jnp.float32):
    """Scenes, episode keys and fault realisations for every (cell, scene), cell-major."""
    n, c = rc.scenes, len(cell_list)
    sc = sweep.make_scenes(base, n, rc.seed, fixed=rc.scene_set == "fixed", dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(rc.seed), 2), n)
    fkeys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(rc.seed), 3), n)
    tile = lambda a: jnp.concatenate([a] * c, axis=0)  # noqa: E731
    levels = [flt.FaultLevels.from_config(cell_faults(rc, k, m), dtype) for k, m in cell_list]
    lv = jax.tree_util.tree_map(lambda *a: jnp.repeat(jnp.stack(a), n, axis=0), *levels)
    fp = flt.sample_batch(lv, tile(fkeys))
    return jax.tree_util.tree_map(tile, sc), tile(keys), fp


def _chunk(total: int, map_batch: int, target: int = 64) -> int:
    """A chunk size near ``target`` that splits ``total`` evenly (multiple of ``map_batch``)."""
    parts = max(1, -(-total // target))
    per = -(-total // parts)
    return max(map_batch, -(-per // map_batch) * map_batch)


def _rate(k: int, n: int) -> dict:
    return {"k": int(k), "n": int(n), "rate": k / n if n else float("nan"), "ci95": list(wilson(int(k), int(n)))}


def summarize(rc: RobustnessConfig, cell_list, per_method: dict) -> dict:
    """Per method and cell: rates with Wilson intervals, median RMSE, paired changes vs level 0."""
    n = rc.scenes
    out = {}
    for name, m in per_method.items():
        arr = {f: np.asarray(getattr(m, f)).reshape(len(cell_list), n) for f in EPISODE_FIELDS}
        rows = []
        v0 = arr["valid"][0]
        for ci, (kind, level) in enumerate(cell_list):
            v = arr["valid"][ci]
            nv = int(v.sum())
            row = {"kind": kind, "level": level, "magnitude": magnitude(rc, kind, level), "scenes": nv}
            for r in RATES:
                row[r] = _rate(int(arr[r][ci][v].sum()), nv)
            rm = arr["rmse_px"][ci][v]
            row["median_rmse_px"] = float(np.median(rm)) if nv else float("nan")
            both = v & v0
            s0, s1 = arr["success"][0][both], arr["success"][ci][both]
            c0, c1 = arr["collision"][0][both], arr["collision"][ci][both]
            row["paired_vs_none"] = {
                "success_lost": int(np.sum(s0 & ~s1)), "success_gained": int(np.sum(~s0 & s1)),
                "collision_new": int(np.sum(~c0 & c1)), "collision_avoided": int(np.sum(c0 & ~c1)),
            }
            rows.append(row)
        out[name] = {"label": controllers.label(name), "cells": rows}
    return out


def _pct(d: dict) -> str:
    if not d["n"]:
        return "—"
    return f"{100 * d['rate']:.0f} [{100 * d['ci95'][0]:.0f}, {100 * d['ci95'][1]:.0f}]"


def tables(rc: RobustnessConfig, results: dict) -> dict[str, str]:
    """Markdown tables: one per rate (rows: kind x level; columns: methods) and a summary."""
    methods = list(results)
    first = results[methods[0]]["cells"]
    md = {}
    for key, title, words in (("success", "success", "success"), ("collision", "collision", "collision"),
                              ("reached_goal", "region", "in target region")):
        header = ["fault kind", "level", "magnitude"] + [f"{results[m]['label']} {words} % [95% CI]" for m in methods]
        rows = []
        for i, cell in enumerate(first):
            rows.append([cell["kind"], f"{cell['level']:g}", cell["magnitude"]] + [_pct(results[m]["cells"][i][key]) for m in methods])
        md[f"table_{title}.md"] = markdown_table(header, rows)
    # summary: success / collision at each level of each kind, compact
    header = ["fault kind (nominal)"] + [f"{results[m]['label']}: success / collision % by level" for m in methods]
    rows = []
    kinds = [c["kind"] for c in first]
    order = list(dict.fromkeys(kinds))
    for kind in order:
        idx = [0] + [i for i, c in enumerate(first) if c["kind"] == kind and kind != NONE]
        if kind == NONE:
            label = "none (level 0)"
        else:
            label = f"{kind} ({magnitude(rc, kind, 1.0)})"
        cols = []
        for m in methods:
            cs = results[m]["cells"]
            cols.append(" · ".join(f"{100 * cs[i]['success']['rate']:.0f}/{100 * cs[i]['collision']['rate']:.0f}" for i in idx))
        rows.append([label] + cols)
    md["table_summary.md"] = markdown_table(header, rows)
    return md


def figures(rc: RobustnessConfig, results: dict, out: Path) -> list[Path]:
    """One figure per rate: a panel per fault kind, rate vs level, a line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(results)
    first = results[methods[0]]["cells"]
    kinds = list(dict.fromkeys(c["kind"] for c in first if c["kind"] != NONE))
    paths = []
    for key, fname, title in (("success", "success.png", "success rate"), ("collision", "collision.png", "collision rate"),
                              ("reached_goal", "target_region.png", "in the 1 m target region at the end")):
        ncol = min(4, len(kinds))
        nrow = -(-len(kinds) // ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.4 * ncol, 2.8 * nrow), squeeze=False, sharey=True)
        for j, kind in enumerate(kinds):
            ax = axes[j // ncol][j % ncol]
            idx = [0] + [i for i, c in enumerate(first) if c["kind"] == kind]
            x = np.array([first[i]["level"] for i in idx])
            for mi, m in enumerate(methods):
                cs = results[m]["cells"]
                y = np.array([100 * cs[i][key]["rate"] for i in idx])
                lo = y - np.array([100 * cs[i][key]["ci95"][0] for i in idx])
                hi = np.array([100 * cs[i][key]["ci95"][1] for i in idx]) - y
                off = (mi - (len(methods) - 1) / 2) * 0.02 * max(float(x.max()), 1.0)
                ax.errorbar(x + off, y, yerr=[lo, hi], marker="o", ms=3, lw=1.4, capsize=2,
                            color=COLOURS.get(m), label=results[m]["label"])
            ax.set_xticks(x, [magnitude(rc, kind, lv) if lv > 0 else "0" for lv in x], fontsize=7, rotation=20)
            ax.set_title(kind.replace("_", " "), fontsize=9)
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
            if j % ncol == 0:
                ax.set_ylabel("% of scenes")
        for j in range(len(kinds), nrow * ncol):
            axes[j // ncol][j % ncol].axis("off")
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(methods), fontsize=8)
        fig.suptitle(f"{title} vs fault level ({rc.scenes} paired scenes per point, Wilson 95% CI)", fontsize=10)
        fig.tight_layout(rect=(0, 0.05, 1, 0.96))
        p = out / fname
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths


def write_episodes(path: Path, cell_list, per_method: dict, n: int, rc: RobustnessConfig) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("method", "kind", "level", "magnitude", "scene") + EPISODE_FIELDS)
        for name, m in per_method.items():
            cols = {f: np.asarray(getattr(m, f)) for f in EPISODE_FIELDS}
            for e in range(len(cell_list) * n):
                kind, level = cell_list[e // n]
                row = [name, kind, f"{level:g}", magnitude(rc, kind, level), e % n]
                for f in EPISODE_FIELDS:
                    v = cols[f][e]
                    row.append(int(v) if v.dtype == bool or np.issubdtype(v.dtype, np.integer) else f"{float(v):.6g}")
                w.writerow(row)


def write_results_csv(path: Path, results: dict) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["method", "kind", "level", "magnitude", "scenes"]
        for r in RATES:
            head += [f"{r}_rate", f"{r}_ci_lo", f"{r}_ci_hi"]
        head += ["median_rmse_px", "success_lost", "success_gained", "collision_new", "collision_avoided"]
        w.writerow(head)
        for name, res in results.items():
            for c in res["cells"]:
                row = [name, c["kind"], f"{c['level']:g}", c["magnitude"], c["scenes"]]
                for r in RATES:
                    row += [f"{c[r]['rate']:.6g}", f"{c[r]['ci95'][0]:.6g}", f"{c[r]['ci95'][1]:.6g}"]
                p = c["paired_vs_none"]
                row += [f"{c['median_rmse_px']:.6g}", p["success_lost"], p["success_gained"], p["collision_new"], p["collision_avoided"]]
                w.writerow(row)


def run_robustness(cfg: Config, out_dir: str | Path | None = "out/robustness", rc: RobustnessConfig | None = None,
                   dtype=jnp.float32, progress: bool = True, mesh=None) -> dict:
    """Run the robustness sweep of ``rc`` (default ``cfg.robustness``) and write its outputs."""
    rc = cfg.robustness if rc is None else rc
    t_start = time.perf_counter()
    base = experiment_config(cfg, rc)
    cell_list = cells(rc.kinds, rc.levels)
    total = len(cell_list) * rc.scenes
    base = replace(base, **{"sim.chunk_size": _chunk(total, base.sim.map_batch)})
    scenes, keys, fp = build_inputs(base, rc, cell_list, dtype)
    mesh = sim.scene_mesh() if mesh is None else mesh
    bar = None
    writer = dist.is_writer()  # across processes (covg_jax.distributed) only process 0 reports and writes
    if progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=total * len(rc.methods) * base.sim.steps, unit="scene-step", unit_scale=True, desc="robustness")
    per_method, timing, params_source = {}, {}, {}
    try:
        for name in rc.methods:
            cfg_m = controllers.configure(base, name)
            params, params_source[name] = sweep.resolve_params(cfg_m, "untrained" if rc.params == "untrained" else None, dtype)
            if bar is not None:
                bar.set_description(f"robustness {name}")
            done0 = bar.n if bar is not None else 0
            tm: dict = {}
            t0 = time.perf_counter()
            per_method[name] = sim.run_batch(cfg_m, params, scenes, keys, mesh=mesh, timings=tm, faults=fp,
                                             progress=(lambda d, t, b=bar, o=done0: b.update(o + d - b.n)) if bar is not None else None)
            timing[name] = {"wall_s": time.perf_counter() - t0, "compile_s": tm.get("compile_s"), "run_s": tm.get("run_s")}
    finally:
        if bar is not None:
            bar.close()
    results = summarize(rc, cell_list, per_method)
    wall = time.perf_counter() - t_start
    settings = {
        "methods": list(rc.methods), "kinds": list(rc.kinds), "levels": list(rc.levels), "scenes_per_cell": rc.scenes,
        "cells": len(cell_list), "episodes_per_method": total, "seed": rc.seed, "scene_set": rc.scene_set,
        "dt_s": base.sim.dt, "horizon": base.controller.horizon, "steps": base.sim.steps, "episode_s": base.sim.steps * base.sim.dt,
        "nominal": dataclasses.asdict(rc.nominal), "params": params_source, "dtype": jnp.dtype(dtype).name,
    }
    summary = {"settings": settings, "timing": {"methods": timing, "total_s": wall}, "methods": results}
    if dist.process_count() > 1:
        settings["processes"] = dist.process_count()
    if out_dir is None or not writer:
        return summary
    with atomic_folder(out_dir) as partial:
        write_episodes(partial / "per_episode.csv", cell_list, per_method, rc.scenes, rc)
        write_results_csv(partial / "results.csv", results)
        md = tables(rc, results)
        for fname, text in md.items():
            (partial / fname).write_text(text)
        figs = figures(rc, results, partial)
        summary["timing"]["total_s"] = time.perf_counter() - t_start
        (partial / "results.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
        (partial / "report.md").write_text(report(summary, md, [p.name for p in figs]))
    return summary


def report(summary: dict, md: dict, figs: list[str]) -> str:
    s, t = summary["settings"], summary["timing"]
    scene_words = ("random scenes of the config's generator" if s["scene_set"] == "random"
                   else "the configured scene with jittered start poses")
    lines = [
        "# Robustness: success and collision versus fault level\n",
        f"{s['scenes_per_cell']} {scene_words} (seed {s['seed']}), the same in every cell; {s['dt_s']:g} s steps, "
        f"H = {s['horizon']}, {s['episode_s']:g} s episodes; levels {s['levels']} x the nominal magnitudes; "
        f"{s['cells']} cells x {s['scenes_per_cell']} scenes = {s['episodes_per_method']} episodes per method. "
        f"Parameters: {', '.join(f'{k}: {v}' for k, v in s['params'].items())}.\n",
        "Wall time: " + f"{t['total_s']:.0f} s (" + ", ".join(
            f"{k} {v['wall_s']:.0f} s incl. {v['compile_s'] or 0:.0f} s compile" for k, v in t["methods"].items()) + ").\n",
        "## Summary (success / collision %, levels " + " · ".join(f"{lv:g}" for lv in [0.0] + [x for x in s["levels"] if x > 0]) + ")\n",
        md["table_summary.md"],
        "\n## Success\n", md["table_success.md"], "\n## Collision\n", md["table_collision.md"],
        "\n## In the target region at the end\n", md["table_region.md"], "\n## Figures\n",
    ]
    lines += [f"![{f}]({f})\n" for f in figs]
    return "\n".join(lines)

