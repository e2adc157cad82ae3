"""`covg reproduce paper-b`: paper B's Section IV and our Monte-Carlo sweep.

1. the bound (eq. B17) with every intermediate, and the C_f table;
2. the initial pose by least-squares PnP from the printed features, with its residual;
3. classical IBVS vs the NMPC from that pose (visibility);
4. the paper's four disturbance levels (Figs. 3-6) in float64 with the reference SCP settings;
5. a Monte Carlo over disturbance sequences for a range of xi / xi_bound (float32, lax.map over
   vmapped batches), reporting the share of runs that end and stay in the terminal set and every
   constraint/solver failure count.
Writes results.json, results.md and figures to the output directory.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.nmpc import closed_loop as cl
from covg_jax.nmpc import ibvs, iss, nmpc
from covg_jax.nmpc.config import PaperBConfig, replace
from covg_jax.nmpc.model import sample_directions


def _np(x):
    return np.asarray(x)


def _tolist(d):
    if isinstance(d, dict):
        return {k: _tolist(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_tolist(v) for v in d]
    if isinstance(d, (np.ndarray, jax.Array)):
        a = np.asarray(d)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(d, (np.floating, np.integer, np.bool_)):
        return d.item()
    return d


def xi_bound_of(rep: dict) -> float:
    """The reference bound of the experiments: eq. B17 with the C_f implied by the paper (0.01646)."""
    return rep["cases"]["constant"]["xi_bound"]["implied"]


# ------------------------------------------------------------------------------------------------
# pieces


def run_ibvs_comparison(cfg: PaperBConfig, state0, p64, dtype=jnp.float64, quick: bool = False) -> dict:
    """Classical IBVS (constant z with L(s, z*), known z, desired L(s*, z*)) vs the nominal NMPC,
    no disturbance, from two scenes: the PnP pose of the printed features, and the printed pose read
    in radians with R = Rz Ry Rx.  Reports the extent of the features and whether any leaves the box."""
    m, e = cfg.model, cfg.experiment
    vmax = jnp.asarray(np.r_[cfg.limits.T_max, cfg.limits.w_max], dtype)
    s_star = jnp.asarray(m.s_star, dtype)
    lo, hi = _np(p64.img_lo), _np(p64.img_hi)
    out, trajs = {}, {}
    scenes = {"pnp_pose": state0}
    if not quick:
        scenes["printed_pose_rad_zyx"] = cl.printed_pose_state(cfg, "rad", "zyx", dtype)
    variants = (("ibvs_constant_z", "constant"), ("ibvs_known_z", "known"), ("ibvs_desired_L", "desired"))
    dirs = jnp.zeros((e.steps, 6), dtype)
    for scene, st in scenes.items():
        for name, kind in variants[:1] if quick else variants:
            r = ibvs.ibvs_rollout_jit(st, e.ibvs_steps, s_star, m.z_star, m.lam, m.dt, e.ibvs_gain, vmax, kind)
            S = _np(r["s"])
            trajs[f"{scene}/{name}"] = S
            out[f"{scene}/{name}"] = _extent(S, lo, hi, _np(s_star))
        for kind in ("constant",) if quick else ("constant", "known"):
            sN, logs = cl.nmpc_closed_loop_jit(p64, st, dirs, 0.0, kind, m.z_star, "twist")
            S = np.concatenate([_np(logs.s), _np(cl.observe(sN, m.lam)[0])[None]])
            trajs[f"{scene}/nmpc_{kind}_z"] = S
            out[f"{scene}/nmpc_{kind}_z"] = _extent(S, lo, hi, _np(s_star))
            out[f"{scene}/nmpc_{kind}_z"]["qp_nonfinite_or_infeasible"] = int(np.sum(_np(logs.info.worst_status) >= 2))
            out[f"{scene}/nmpc_{kind}_z"]["vis_slack_steps"] = int(np.sum(_np(logs.info.vis_slack) > 1e-6))
    return out, trajs


def _extent(S, lo, hi, s_star):
    return {
        "u_min": float(S[:, 0::2].min()), "u_max": float(S[:, 0::2].max()),
        "v_min": float(S[:, 1::2].min()), "v_max": float(S[:, 1::2].max()),
        "left_image": bool(np.any((S < lo) | (S > hi))),
        "final_max_abs_error": float(np.abs(S[-1] - s_star).max()),
    }


def run_levels(cfg: PaperBConfig, state0, p64, disturbance: str, dtype=jnp.float64) -> tuple[dict, dict]:
    """The paper's disturbance levels (Figs. 3-6), same disturbance directions for every level."""
    m, e = cfg.model, cfg.experiment
    dim = 6 if disturbance == "twist" else 8
    dirs = sample_directions(jax.random.PRNGKey(e.seed), e.steps, dim, dtype)
    res, trajs = {}, {}
    for lev in e.levels:
        sN, logs = cl.nmpc_closed_loop_jit(p64, state0, dirs, lev.xi, lev.z_model, m.z_star, disturbance)
        met = cl.run_metrics(logs, sN, p64, m.lam, cfg.nmpc.terminal_circle, cfg.nmpc.eps0, e.stay_window)
        res[lev.name] = {"xi": lev.xi, "z_model": lev.z_model, **_tolist(met)}
        S = np.concatenate([_np(logs.s), _np(cl.observe(sN, m.lam)[0])[None]])
        P = np.concatenate([_np(logs.position), _np(sN.wtc)[None]])
        trajs[lev.name] = {"s": S, "V": _np(logs.V), "position": P, "xi_norm": _np(logs.xi_norm)}
    return res, trajs


def run_monte_carlo(cfg: PaperBConfig, state0, xi_bound: float, runs: int, margins=None) -> dict:
    """Monte Carlo over `runs` disturbance sequences per ratio xi / xi_bound, every ratio in one
    lax.map over vmapped batches; the controller settings ``experiment.mc_*`` (see docs/paper_b.md)."""
    m, e, nm = cfg.model, cfg.experiment, cfg.nmpc
    dtype = jnp.float32 if e.mc_dtype == "float32" else jnp.float64
    cfg_mc = replace(cfg, **{"nmpc.scp_iters": e.mc_scp_iters, "nmpc.qp_polish": False,
                             "nmpc.qp_max_iter": e.mc_qp_max_iter})
    p = nmpc.make_params(cfg_mc, margins=margins, dtype=dtype)
    count_tol = 1e-3 if dtype == jnp.float32 else 1e-6
    if e.mc_start == "desired":
        state0 = cl.desired_state(cfg)
    st = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), state0)
    ratios = np.asarray(e.mc_ratios, float)
    dim = 6 if e.disturbance == "twist" else 8
    keys = jax.random.split(jax.random.PRNGKey(e.seed + 1), runs)
    xs = jnp.asarray(np.repeat(ratios * xi_bound, runs), dtype)
    ks = jnp.tile(keys, (len(ratios), 1))

    def one(args):
        k, xi = args
        dirs = sample_directions(k, e.mc_steps, dim, dtype)
        sN, logs = cl.nmpc_closed_loop(p, st, dirs, xi, e.mc_z_model, m.z_star, e.disturbance)
        return cl.run_metrics(logs, sN, p, p.lam, nm.terminal_circle, nm.eps0, e.mc_window, tol=count_tol)

    f = jax.jit(lambda ks, xs: jax.lax.map(one, (ks, xs), batch_size=e.mc_batch))
    t0 = time.time()
    out = jax.block_until_ready(f(ks, xs))
    wall = time.time() - t0
    out = {k: _np(v).reshape(len(ratios), runs) for k, v in out.items()}
    rows = []
    for i, r in enumerate(ratios):
        o = {k: v[i] for k, v in out.items()}
        rows.append({
            "ratio": float(r), "xi": float(r * xi_bound), "runs": runs,
            "share_end_and_stay": float(o["stayed"].mean()),
            "share_within_eps0_at_end": float(o["within_eps0_at_end"].mean()),
            "mean_settle_time_s": float(np.mean(o["settle_step"][o["stayed"]]) * m.dt) if o["stayed"].any() else None,
            "median_max_window_feature_error": float(np.median(o["max_window_feature_error"])),
            "runs_with_image_exit": int((o["image_exits"] > 0).sum()),
            "runs_with_qp_not_solved": int((o["qp_not_solved"] > 0).sum()),
            "qp_not_solved_steps": int(o["qp_not_solved"].sum()),
            "qp_nonfinite_or_infeasible_steps": int(o["qp_nonfinite_or_infeasible"].sum()),
            "runs_with_tightened_violation": int((o["vis_violation_steps"] > 0).sum()),
            "tightened_violation_steps": int(o["vis_violation_steps"].sum()),
            "max_tightened_violation": float(o["max_vis_violation"].max()),
            "runs_with_vis_slack": int((o["vis_slack_steps"] > 0).sum()),
            "vis_slack_steps": int(o["vis_slack_steps"].sum()),
            "mean_terminal_slack_steps": float(o["term_slack_steps"].mean()),
            "max_input_violation": float(o["input_violation_max"].max()),
            "max_realised_xi": float(o["max_xi_norm"].max()),
        })
    return {"steps": e.mc_steps, "stay_window": e.mc_window, "start": e.mc_start, "scp_iters": e.mc_scp_iters,
            "qp_max_iter": e.mc_qp_max_iter, "dtype": jnp.dtype(dtype).name, "z_model": e.mc_z_model,
            "disturbance": e.disturbance, "xi_bound": xi_bound, "wall_s": wall, "solves": int(len(ratios) * runs * e.mc_steps),
            "rows": rows}


# ------------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _image_axes(ax, cfg, s_star, circle):
    lim = cfg.limits
    ax.add_patch(_plt().Rectangle((lim.u_box[0], lim.v_box[0]), lim.u_box[1] - lim.u_box[0],
                                  lim.v_box[1] - lim.v_box[0], fill=False, color="k", lw=1.2))
    for i in range(4):
        ax.add_patch(_plt().Circle((s_star[2 * i], s_star[2 * i + 1]), circle, fill=False, color="g", lw=0.8))
    ax.set_xlim(lim.u_box[0] - 0.1, lim.u_box[1] + 0.1)
    ax.set_ylim(lim.v_box[1] + 0.1, lim.v_box[0] - 0.1)  # v down, like an image
    ax.set_aspect("equal")
    ax.set_xlabel("u")
    ax.set_ylabel("v")


def fig_level(cfg, name, tr, lev_res, path):
    """A figure like paper B's Figs. 3-6: 3D camera path, image plane, errors, velocities."""
    plt = _plt()
    m, nm = cfg.model, cfg.nmpc
    s_star = np.asarray(m.s_star)
    S, V, P = tr["s"], tr["V"], tr["position"]
    t = np.arange(S.shape[0]) * m.dt
    fig = plt.figure(figsize=(11, 8))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.plot(P[:, 0], P[:, 1], P[:, 2], "b-")
    ax.scatter(*P[0], color="r", label="initial camera")
    ax.scatter(0, 0, -m.z_star, color="g", label="desired camera")
    sq = np.asarray(cl.target_points(m.target_edge, jnp.float64))[[0, 1, 3, 2, 0]]
    ax.plot(sq[:, 0], sq[:, 1], sq[:, 2], "k-", label="target")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(fontsize=7)
    ax.set_title("camera path (target frame)")
    ax = fig.add_subplot(2, 2, 2)
    _image_axes(ax, cfg, s_star, nm.terminal_circle)
    for i in range(4):
        ax.plot(S[:, 2 * i], S[:, 2 * i + 1], lw=1)
        ax.plot(S[0, 2 * i], S[0, 2 * i + 1], "bo", ms=4)
    ax.set_title("image plane (box eq. B19, terminal circles r = %.3g)" % nm.terminal_circle, fontsize=9)
    ax = fig.add_subplot(2, 2, 3)
    E = S - s_star
    for i in range(8):
        ax.plot(t, E[:, i], lw=0.8)
    ax.axhline(nm.terminal_circle, color="k", ls="--", lw=0.8)
    ax.axhline(-nm.terminal_circle, color="k", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("image error s - s*")
    ax.set_title("errors; stayed in terminal set: %s" % bool(lev_res["stayed"]), fontsize=9)
    ax = fig.add_subplot(2, 2, 4)
    labels = ["Tx", "Ty", "Tz", "wx", "wy", "wz"]
    for i in range(6):
        ax.plot(t[:-1], V[:, i], lw=0.8, label=labels[i])
    ax.legend(fontsize=7, ncol=3)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V (m/s, rad/s)")
    fig.suptitle(f"{name}: xi_bar = {lev_res['xi']}, {lev_res['z_model']} z")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_ibvs(cfg, trajs, path):
    plt = _plt()
    s_star = np.asarray(cfg.model.s_star)
    scenes = sorted({k.split("/")[0] for k in trajs}, key=lambda x: x != "pnp_pose")
    cols = max(sum(k.startswith(sc + "/") for k in trajs) for sc in scenes)
    fig, axes = plt.subplots(len(scenes), cols, figsize=(3.6 * cols, 3.3 * len(scenes)), squeeze=False)
    for r, sc in enumerate(scenes):
        names = [k for k in trajs if k.startswith(sc + "/")]
        for c in range(cols):
            ax = axes[r, c]
            if c >= len(names):
                ax.axis("off")
                continue
            S = trajs[names[c]]
            _image_axes(ax, cfg, s_star, cfg.nmpc.terminal_circle)
            for i in range(4):
                ax.plot(S[:, 2 * i], S[:, 2 * i + 1], lw=1)
                ax.plot(S[0, 2 * i], S[0, 2 * i + 1], "bo", ms=4)
            ax.set_title(names[c], fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def fig_mc(mc, path):
    plt = _plt()
    r = [row["ratio"] for row in mc["rows"]]
    sh = [row["share_end_and_stay"] for row in mc["rows"]]
    se = [row["share_within_eps0_at_end"] for row in mc["rows"]]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.plot(r, sh, "o-", label="ends and stays in the 0.025 circles")
    ax.plot(r, se, "s--", label="|e| <= eps0 at the end")
    ax.axvline(1.0, color="k", ls="--", lw=0.8, label="eq. B17 bound")
    ax.set_xlabel("xi_bar / xi_bound")
    ax.set_ylabel("share of runs")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Monte Carlo, {mc['rows'][0]['runs']} runs per level, {mc['disturbance']} disturbance, "
                 f"{mc['z_model']} z", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------
# the whole reproduction


def _margins(cfg, rep, case):
    """Lemma 2 margins (eq. B13) for the z model `case`, with the C_f of ``nmpc.tightening_cf`` taken
    from the bound report (numerical: the vertex maximum when computed, else the sampled estimate)."""
    nm = cfg.nmpc
    if nm.tightening_cf == "none":
        return np.zeros(nm.horizon - 1)
    e = rep["cases"][case]
    if nm.tightening_cf == "numerical":
        cf = e.get("vertex_cf", e["numerical"]["cf"])
    elif nm.tightening_cf == "implied":
        cf = rep["cf_implied"]
    elif nm.tightening_cf == "printed":
        cf = rep["cf_printed"]
    else:
        cf = e["lemma1"]["cf"]
    return iss.lemma2_margins(cf, nm.tightening_xi, nm.horizon)


def reproduce(cfg: PaperBConfig, out: Path, quick: bool = False, runs: int | None = None) -> dict:
    """Run everything and write results.json, results.md and figures under `out`."""
    jax.config.update("jax_enable_x64", True)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    timings = {}
    if quick:  # a smoke test of every stage: short runs, one disturbance model, 2 MC levels
        cfg = replace(cfg, **{"experiment.steps": 20, "experiment.stay_window": 5, "experiment.mc_ratios": [0.5, 2.0],
                              "experiment.mc_batch": 4, "experiment.mc_steps": 10, "experiment.mc_window": 5,
                              "experiment.ibvs_steps": 30, "bound.cf_samples": 2000, "nmpc.scp_iters": 1,
                              "nmpc.qp_polish": False, "bound.cf_ascent_starts": 4, "bound.cf_ascent_steps": 20})
    runs = (8 if quick else cfg.experiment.mc_runs) if runs is None else runs
    if runs < 1:
        from covg_jax.config import ConfigError

        raise ConfigError("runs", runs, "must be >= 1")
    t = time.time()
    rep = iss.bound_report(cfg, numerical=True, vertex=not quick)
    timings["bound_s"] = time.time() - t
    xi_b = xi_bound_of(rep)
    state0, pnp = cl.pnp_initial_pose(cfg)
    paper_pose = cl.paper_pose_residuals(cfg)
    margins = {case: _margins(cfg, rep, case) for case in ("constant", "known")}
    # one parameter set per z model (the numerical tightening C_f differs)
    p64 = {case: nmpc.make_params(cfg, margins=margins[case]) for case in ("constant", "known")}
    t = time.time()
    ibvs_res, ibvs_trajs = run_ibvs_comparison(cfg, state0, p64["constant"], quick=quick)
    timings["ibvs_comparison_s"] = time.time() - t
    t = time.time()
    levels, ltrajs = {}, {}
    for dist in (("twist",) if quick else ("twist", "features")):
        res_d, tr_d = {}, {}
        for case in ("constant", "known"):
            sub = replace(cfg, **{"experiment.levels": [
                {"name": l.name, "xi": l.xi, "z_model": l.z_model} for l in cfg.experiment.levels if l.z_model == case]})
            if not sub.experiment.levels:
                continue
            r, tr = run_levels(sub, state0, p64[case], dist)
            res_d.update(r)
            tr_d.update(tr)
        levels[dist], ltrajs[dist] = res_d, tr_d
    timings["levels_s"] = time.time() - t
    t = time.time()
    mc = run_monte_carlo(cfg, state0, xi_b, runs, margins=margins[cfg.experiment.mc_z_model])
    timings["monte_carlo_s"] = time.time() - t
    # figures
    figs = []
    fig_ibvs(cfg, ibvs_trajs, out / "ibvs_vs_nmpc.png")
    figs.append("ibvs_vs_nmpc.png")
    for dist in ltrajs:
        for name, tr in ltrajs[dist].items():
            fn = f"{name}_{dist}.png"
            fig_level(cfg, name, tr, levels[dist][name], out / fn)
            figs.append(fn)
    fig_mc(mc, out / "monte_carlo.png")
    figs.append("monte_carlo.png")
    timings["total_s"] = time.time() - t_all
    result = {
        "quick": quick,
        "bound": rep,
        "xi_bound_reference": xi_b,
        "tightening_margins": {k: v.tolist() for k, v in margins.items()},
        "pnp_initial_pose": pnp,
        "paper_initial_pose_conventions": paper_pose,
        "ibvs_comparison": ibvs_res,
        "levels": levels,
        "monte_carlo": mc,
        "figures": figs,
        "timings": timings,
    }
    result = _tolist(result)
    (out / "results.json").write_text(json.dumps(result, indent=2))
    (out / "results.md").write_text(results_markdown(result))
    return result


def results_markdown(r: dict) -> str:
    """Markdown tables of a `reproduce` result."""
    b = r["bound"]
    L = ["# Paper B reproduction", ""]
    L.append("## C_f and the bound of eq. B17 (N = %d, C_E = %.3g, alpha_eps = %.3g, alpha_eps_f = %.3g)"
             % (b["inputs"]["N"], b["C_E"], b["alpha_eps"], b["inputs"]["alpha_eps_f"]))
    L.append("")
    L.append("| case | printed C_f | implied C_f (from xi = %.5g) | Lemma 1 formula | numerical (sample + ascent) | vertex max |" % b["xi_printed"])
    L.append("|---|---|---|---|---|---|")
    for case, e in b["cases"].items():
        L.append(f"| {case} z | {b['cf_printed']:.8f} | {b['cf_implied']:.8f} | {e['lemma1']['cf']:.8f} | "
                 f"{e['numerical']['cf']:.8f} | {e.get('vertex_cf', float('nan')):.8f} |")
    L.append("")
    L.append("| case | xi_bar (printed C_f) | xi_bar (implied) | xi_bar (formula) | xi_bar (numerical) |")
    L.append("|---|---|---|---|---|")
    for case, e in b["cases"].items():
        x = e["xi_bound"]
        L.append(f"| {case} z | {x['printed']:.6g} | {x['implied']:.6g} | {x['formula']:.6g} | {x['numerical']:.6g} |")
    L.append("")
    L.append(f"C_F (Lemma 4) = {b['C_F']:.6g}.")
    p = r["pnp_initial_pose"]
    L.append("")
    L.append("## Initial pose (least-squares PnP on the printed features)")
    L.append(f"residual |s(pose) - s_init| = {p['residual_norm']:.3g} (max abs {p['residual_max_abs']:.3g}); "
             f"target position in camera {np.round(p['target_position_in_camera'], 4).tolist()}, "
             f"target rpy in camera {np.round(p['target_rpy_in_camera_rad'], 4).tolist()} rad")
    best = min(r["paper_initial_pose_conventions"], key=lambda d: d["residual_norm"])
    L.append(f"printed pose, best of the conventions tried ({best['angles']}, {best['order']}): residual {best['residual_norm']:.3g}")
    L.append("")
    L.append("## Classical IBVS vs NMPC (no disturbance)")
    L.append("| scene/controller | u range | v range | left image | final max abs error |")
    L.append("|---|---|---|---|---|")
    for k, v in r["ibvs_comparison"].items():
        L.append(f"| {k} | [{v['u_min']:.3f}, {v['u_max']:.3f}] | [{v['v_min']:.3f}, {v['v_max']:.3f}] | "
                 f"{v['left_image']} | {v['final_max_abs_error']:.2e} |")
    for dist, levs in r["levels"].items():
        L.append("")
        L.append(f"## Paper disturbance levels ({dist} disturbance)")
        L.append("| level | xi_bar | z | ends and stays | final max feature error | max error in window | "
                 "image exits | QP not solved | tightened-row violations (max) | terminal slack steps |")
        L.append("|---|---|---|---|---|---|---|---|---|---|")
        for name, v in levs.items():
            L.append(f"| {name} | {v['xi']} | {v['z_model']} | {bool(v['stayed'])} | {v['final_max_feature_error']:.4f} | "
                     f"{v['max_window_feature_error']:.4f} | {int(v['image_exits'])} | {int(v['qp_not_solved'])} | "
                     f"{int(v['vis_violation_steps'])} ({v['max_vis_violation']:.1e}) | {int(v['term_slack_steps'])} |")
    mc = r["monte_carlo"]
    L.append("")
    L.append(f"## Monte Carlo ({mc['rows'][0]['runs']} runs per level, {mc['steps']} steps, {mc['disturbance']} disturbance, "
             f"{mc['z_model']} z, {mc['dtype']}, xi_bound = {mc['xi_bound']:.5g}, {mc['wall_s']:.0f} s)")
    L.append("| xi/xi_bound | xi | ends and stays | within eps0 at end | median max window error | image exits | "
             "QP not solved (steps) | tightened violations (runs, max) | vis slack (runs) |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for row in mc["rows"]:
        L.append(f"| {row['ratio']:.2f} | {row['xi']:.5f} | {row['share_end_and_stay']:.3f} | {row['share_within_eps0_at_end']:.3f} | "
                 f"{row['median_max_window_feature_error']:.4f} | {row['runs_with_image_exit']} | "
                 f"{row['qp_not_solved_steps']} | {row['runs_with_tightened_violation']} ({row['max_tightened_violation']:.1e}) | "
                 f"{row['runs_with_vis_slack']} |")
    L.append("")
    L.append("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in r["timings"].items()))
    return "\n".join(L) + "\n"
