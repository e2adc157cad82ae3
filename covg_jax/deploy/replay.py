"""Recorded bags through the online controller (``covg replay``, docs/bags.md): ticks at the
controller rate on the newest sample of each input, as the ROS 2 node does; the commands, statuses,
latency and error figures written out."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from covg_jax.bag import INPUTS, BagData, BagWriter, Messages, Series, stamp_ns, status_message


@dataclasses.dataclass
class ReplayResult:
    t_s: np.ndarray  # (N,) tick times (s, bag clock)
    u: np.ndarray  # (N, 4) commands [v, omega, psi_dot, phi_dot]
    level: list  # guard level per tick
    reasons: list  # guard reasons per tick (tuples)
    latency_s: np.ndarray  # (N,) OnlineController.step wall time
    features: np.ndarray  # (N, 8) the features the tick used (NaN = not seen / stale)
    u_recorded: np.ndarray | None  # (N, 4) the bag's commands at the tick (newest at or before it), if it has them


def _newest(series: Series | None, t_ns: np.ndarray) -> np.ndarray:
    """Index of the newest message at or before each tick (-1: none yet)."""
    if series is None or len(series.t_ns) == 0:
        return np.full(len(t_ns), -1)
    return np.searchsorted(series.t_ns, t_ns, side="right") - 1


def replay(data: BagData, controller, dt: float | None = None, max_feature_age: float | None = None, progress=None) -> ReplayResult:
    """Feed the bag through ``controller`` (an OnlineController) as the ROS 2 node does: a tick
    every ``dt`` (default the controller config's ``sim.dt``) from the first features message to
    the last input message; at each tick the newest sample of every input at or before it
    (:class:`covg_jax.loop.LoopCore`: stale features count as not seen, a missing input as missing,
    the guard decides). The controller is reset first; ``s*`` comes from the bag's metadata when it
    has it."""
    from covg_jax.deploy.loop import LoopCore

    dt = float(dt or controller.cfg.sim.dt)
    sr = data.series
    s_star = data.custom.get("s_star")
    z_star = data.custom.get("Z_star")
    controller.reset(s_star=None if s_star is None else np.asarray(s_star, float),
                     Z_star=None if z_star is None else np.asarray(z_star, float))
    core = LoopCore(controller, max_feature_age)
    t0 = int(sr["features"].t_ns[0])
    t_end = max(int(sr[r].t_ns[-1]) for r in INPUTS if r in sr)
    dt_ns = stamp_ns(dt)
    ticks = t0 + dt_ns * np.arange((t_end - t0) // dt_ns + 1, dtype=np.int64)
    idx = {r: _newest(sr.get(r), ticks) for r in INPUTS}
    n_beams = len(controller._scan_angles)
    has_cmd = "cmd_vel" in sr and "gimbal_cmd" in sr
    rec_v, rec_g = (_newest(sr.get("cmd_vel"), ticks), _newest(sr.get("gimbal_cmd"), ticks)) if has_cmd else (None, None)
    N = len(ticks)
    U = np.zeros((N, 4))
    F = np.full((N, 8), np.nan)
    lat = np.zeros(N)
    levels, reasons = [], []
    U_rec = np.full((N, 4), np.nan) if has_cmd else None
    def feature(i):
        v = np.asarray(sr["features"].values[i], float)
        core.on_features(v if v.shape == (8,) else np.full(8, np.nan), sr["features"].t_ns[i] * 1e-9)

    def scan(i):
        r = sr["scan"].values[i]["ranges"]
        core.on_scan(r if len(r) == n_beams else None)

    feed = {"features": feature, "scan": scan, "joints": lambda i: core.on_joints(*sr["joints"].values[i]),
            "odom": lambda i: core.on_odom(*sr["odom"].values[i])}
    last = {r: -1 for r in INPUTS}
    for k, tk in enumerate(ticks):
        now = tk * 1e-9
        for r in INPUTS:  # each input's newest message, handed over once
            i = idx[r][k]
            if i >= 0 and i != last[r]:
                feed[r](i)
            last[r] = i
        a = time.perf_counter()
        u, status = core.tick(now)
        lat[k] = time.perf_counter() - a
        U[k] = u
        if core.fresh(now) and core.pixels is not None and core.pixels.shape == (8,):
            F[k] = core.pixels
        levels.append(status.level)
        reasons.append(tuple(status.reasons))
        if has_cmd and rec_v[k] >= 0 and rec_g[k] >= 0:
            U_rec[k, :2] = sr["cmd_vel"].values[rec_v[k]]
            g = sr["gimbal_cmd"].values[rec_g[k]]
            if len(g) == 2:
                U_rec[k, 2:] = g
        if progress is not None:
            progress(k + 1, N)
    return ReplayResult(ticks * 1e-9, U, levels, reasons, lat, F, U_rec)


def write_replay(out: str | Path, data: BagData, res: ReplayResult, controller) -> dict:
    """``out/``: ``commands.csv``, ``commands_bag/`` (the commands and statuses as a rosbag2),
    ``replay.json`` (latency percentiles, status counts, the gap to the bag's own commands) and
    the error figures (``error.png``, ``commands.png``). Written into a partial folder and swapped
    into place at the end. Returns the summary."""
    import csv

    from covg_jax.fsutil import atomic_folder
    from covg_jax.deploy.guard import OK

    ok = np.asarray([lv == OK for lv in res.level])
    s_star = np.asarray(controller.s_star, float)
    err = np.sqrt(np.nanmean((res.features - s_star[None]) ** 2, axis=1)) if len(res.t_s) else np.zeros(0)
    ms = 1e3 * res.latency_s
    warm = ms[min(5, len(ms)):] if len(ms) > 5 else ms
    counts: dict = {}
    for rs in res.reasons:
        for r in rs:
            counts[r] = counts.get(r, 0) + 1
    summary = {
        "bag": str(data.path), "ticks": int(len(res.t_s)), "duration_s": float(res.t_s[-1] - res.t_s[0]) if len(res.t_s) else 0.0,
        "ok_ticks": int(ok.sum()), "levels": {lv: int(sum(x == lv for x in res.level)) for lv in sorted(set(res.level))},
        "reasons": counts, "truncated": data.truncated,
        "latency_ms": {"median": float(np.median(warm)), "p90": float(np.percentile(warm, 90)), "p99": float(np.percentile(warm, 99)),
                       "max": float(np.max(warm))} if len(warm) else {},
        "bundle_sha256": controller.manifest.get("content_sha256"),
        "final_error_px": float(err[np.isfinite(err)][-1]) if np.any(np.isfinite(err)) else float("nan"),
        "topics": {k: {"type": v[0], "messages": v[1]} for k, v in data.topics_found.items()},
    }
    if res.u_recorded is not None:
        d = np.abs(res.u - res.u_recorded)
        m = ok & np.all(np.isfinite(d), axis=1)
        summary["max_abs_u_diff_vs_bag_ok_ticks"] = float(d[m].max()) if m.any() else float("nan")
    with atomic_folder(Path(out)) as tmp:
        with open(tmp / "commands.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            head = ["t_s", "v", "omega", "psi_dot", "phi_dot", "level", "reasons", "latency_ms", "rms_error_px"]
            if res.u_recorded is not None:
                head += ["v_bag", "omega_bag", "psi_dot_bag", "phi_dot_bag"]
            w.writerow(head)
            for k in range(len(res.t_s)):
                row = [f"{res.t_s[k]:.9f}", *(f"{x:.9g}" for x in res.u[k]), res.level[k], ";".join(res.reasons[k]), f"{ms[k]:.4f}",
                       f"{err[k]:.6g}"]
                if res.u_recorded is not None:
                    row += [f"{x:.9g}" for x in res.u_recorded[k]]
                w.writerow(row)
        b = Messages()
        with BagWriter(tmp / "commands_bag", custom={"source_bag": str(data.path)}) as bw:
            lv = {"ok": 0, "degraded": 1, "safe_stop": 2}
            for k in range(len(res.t_s)):
                t = stamp_ns(res.t_s[k])
                bw.add("cmd_vel", t, b.twist(res.u[k, 0], res.u[k, 1]))
                bw.add("gimbal_cmd", t, b.array(res.u[k, 2:]))
                bw.add("status", t, status_message(b, lv.get(res.level[k], 2), res.reasons[k], {"latency_ms": f"{ms[k]:.3f}"}))
        _replay_figures(tmp, res, err, ok)
        (tmp / "replay.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _replay_figures(out: Path, res: ReplayResult, err: np.ndarray, ok: np.ndarray) -> None:
    from covg_jax.sim import plots
    from covg_jax.sim.plots import plt

    t = res.t_s - (res.t_s[0] if len(res.t_s) else 0.0)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, err, lw=1.2, label="RMS feature error (px)")
    bad = ~ok
    if bad.any():
        ax.scatter(t[bad], np.where(np.isfinite(err[bad]), err[bad], 0.0), s=6, color="tab:red", label="guard not ok", zorder=3)
    ax.set_xlabel("t (s, from the first features message)")
    ax.set_ylabel("px")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("replayed bag: feature error")
    plots.save(fig, out / "error.png", 100)
    fig, axs = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
    for i, name in enumerate(("v (m/s)", "omega (rad/s)", "psi_dot (rad/s)", "phi_dot (rad/s)")):
        axs[i].plot(t, res.u[:, i], lw=1.2, label="replayed")
        if res.u_recorded is not None:
            axs[i].plot(t, res.u_recorded[:, i], lw=1, ls="--", label="in the bag")
        axs[i].set_ylabel(name, fontsize=8)
        axs[i].grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle("commands")
    plots.save(fig, out / "commands.png", 100)
