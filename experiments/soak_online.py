"""Soak test of the guarded online controller (docs/online.md, "Soak").

The equivalent of one hour at 50 Hz (180 000 steps) of ``OnlineController.step`` with TD
adaptation running, in closed loop with the simulator on the paper scene, while

* the target moves all the time (a slow figure-eight of the marker, +-0.6 m, 60 s period);
* faults are injected: 1 px pixel noise, feature dropouts (2% per feature and sample), a marker
  occlusion of 2 s every 100 s, a few NaN lidar beams in 5% of the scans, spurious short returns (0.2%), repeated
  timestamps (0.5%), timestamp jitter (+-2 ms);
* every ``--episode`` seconds (and after a collision) the robot is put back at its start pose
  (the controller sees an odometry jump, flags it and keeps its adapted critic).

It records, every ``--every`` steps: the resident memory (VmRSS), the critic's smallest eigenvalue
and condition number (P_risk, P_safe), and the step latency; and prints, as its last line, one JSON
object: latency percentiles overall and per tenth of the run, the memory growth after warm-up,
the critic bounds, status counts. ``--out DIR`` also writes the samples as CSV and a PNG.

    python experiments/soak_online.py                  # 180 000 steps (about 20 min here)
    python experiments/soak_online.py --steps 5000     # a short check
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="checkpoints/paper_sim")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--steps", type=int, default=180_000)
    ap.add_argument("--rate", type=float, default=50.0, help="control rate (Hz); sets sim.dt")
    ap.add_argument("--episode", type=float, default=120.0, help="seconds before the robot is put back at its start")
    ap.add_argument("--every", type=int, default=1000, help="record a sample every N steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--tracemalloc", action="store_true", help="report the Python allocations that grew after warm-up")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from covg_jax.control import adp
    from covg_jax import export
    from covg_jax.sim import episode as sim
    from covg_jax.config import replace
    from covg_jax.model.scene import scene_from_config

    man = export.read_manifest(args.bundle)
    dt_ = jnp.dtype(args.dtype)
    if dt_ == jnp.float64:
        jax.config.update("jax_enable_x64", True)
    man, cfg, params = export.load_bundle(args.bundle, dt_)
    dt = 1.0 / args.rate
    cfg = replace(cfg, **{"sim.dt": dt})
    oc = export.OnlineController(cfg, params, man, dt_)
    scene = scene_from_config(cfg, jnp.float32)
    P0 = scene.target_points

    @jax.jit
    def world(x, u, t, k):
        """Plant step, then the camera and lidar at the new state with the moving target."""
        key = jax.random.fold_in(key0, k)
        x1 = sim.plant_step(cfg, x, u)
        w = 2 * math.pi * t / 60.0
        off = jnp.stack([0.3 * jnp.sin(2 * w), 0.6 * jnp.sin(w), jnp.zeros_like(w)])
        sc = scene.replace(target_points=P0 + off[:, None])
        obs, proj = sim.sense(cfg, sc, x1, t, key)
        return x1, obs.s, proj.visible, obs.lidar.ranges, obs.lidar.hit, sim.true_clearance(cfg, sc, x1)

    rng = np.random.default_rng(args.seed)
    key0 = jax.random.PRNGKey(args.seed)
    x0 = np.asarray(scene.start_state, np.float32)
    B = cfg.lidar.num_beams
    x = x0
    u = np.zeros(4, np.float32)
    t_sim = 0.0
    ep_start = 0.0
    lat = np.zeros(args.steps)
    samples = []
    collisions = resets = 0
    w0 = time.perf_counter()
    x, s, vis, ranges, hit, clr = world(x, u, jnp.float32(0.0), np.int32(0))
    snap0 = None
    if args.tracemalloc:
        import tracemalloc

        tracemalloc.start()
    for k in range(args.steps):
        if args.tracemalloc and k == args.steps // 5:
            snap0 = tracemalloc.take_snapshot()
        # --- faults on the sensor data
        s_np = np.asarray(s, np.float64) + rng.normal(0.0, 1.0, 8)
        vis_np = np.asarray(vis).copy()
        vis_np &= rng.random(4) >= 0.02
        if (t_sim % 100.0) < 2.0 and t_sim > 10.0:
            vis_np[:] = False
        s_np[np.repeat(~vis_np, 2)] = np.nan
        r = np.where(np.asarray(hit), np.asarray(ranges, np.float64), np.inf)
        if rng.random() < 0.05:  # a scan with a few invalid beams
            r[rng.integers(0, B, rng.integers(1, 6))] = np.nan
        spur = rng.random(B) < 0.002
        r[spur] = rng.uniform(1.0, 6.0, int(spur.sum()))
        stamp = t_sim + rng.uniform(-0.002, 0.002) if rng.random() >= 0.005 else oc.last_time or 0.0
        xn = np.asarray(x, np.float64)
        c0 = time.perf_counter()
        u_np = oc.step(s_np, xn[3:], timestamp=stamp, base_pose=xn[:3], lidar_ranges=r)
        lat[k] = time.perf_counter() - c0
        # --- the world
        t_sim += dt
        x, s, vis, ranges, hit, clr = world(x, u_np.astype(np.float32), np.float32(t_sim), np.int32(k + 1))
        if float(clr) < 0:
            collisions += 1
        if float(clr) < 0 or t_sim - ep_start >= args.episode:
            resets += 1
            ep_start = t_sim
            x = x0
            x, s, vis, ranges, hit, clr = world(x, np.zeros(4, np.float32), np.float32(t_sim), np.int32(k + 1))
        if k % args.every == 0 or k == args.steps - 1:
            c = oc.state.critic
            ev = [np.linalg.eigvalsh(np.asarray(L, np.float64)) for L in (c.L_risk, c.L_safe)]
            samples.append({
                "step": k, "rss_mib": rss_mib(), "wall_s": time.perf_counter() - w0,
                "cond_risk": float(np.exp(ev[0][-1] - ev[0][0])), "cond_safe": float(np.exp(ev[1][-1] - ev[1][0])),
                "min_eig_risk": float(np.exp(ev[0][0])), "min_eig_safe": float(np.exp(ev[1][0])),
                "p99_ms_window": float(np.percentile(lat[max(0, k - args.every + 1):k + 1], 99) * 1e3),
            })
            if k % (args.every * 20) == 0:
                print(f"step {k:>7d}  t={t_sim:8.1f}s  rss={samples[-1]['rss_mib']:.0f} MiB  "
                      f"cond(P_risk)={samples[-1]['cond_risk']:.3g}  p99={samples[-1]['p99_ms_window']:.2f} ms  {oc.status}", flush=True)
    wall = time.perf_counter() - w0
    if snap0 is not None:
        top = tracemalloc.take_snapshot().compare_to(snap0, "lineno")[:8]
        print("Python allocations grown since 20% of the run:")
        for stat in top:
            print("  ", stat)
    P_r, P_s = oc.critic
    spd = bool(np.all(np.linalg.eigvalsh(P_r) > 0) and np.all(np.linalg.eigvalsh(P_s) > 0))
    bound = float(adp.log_eig_condition_bound(adp.TDSettings()))
    warm = [smp for smp in samples if smp["step"] >= args.steps // 10] or samples
    rss = np.array([smp["rss_mib"] for smp in warm])
    steps_w = np.array([smp["step"] for smp in warm], float)
    slope = float(np.polyfit(steps_w, rss, 1)[0] * 1e4) if len(warm) > 2 else 0.0
    first_step_ms = float(lat[0] * 1e3)  # includes the jit compile
    lat = lat[min(50, args.steps - 1):]  # warm-up excluded from the latency figures
    tenths = np.array_split(lat * 1e3, 10)
    res = {
        "steps": args.steps, "rate_hz": args.rate, "dtype": args.dtype, "wall_s": round(wall, 1),
        "median_step_ms": round(float(np.median(lat) * 1e3), 3),
        "p99_step_ms": round(float(np.percentile(lat, 99) * 1e3), 3),
        "p999_step_ms": round(float(np.percentile(lat, 99.9) * 1e3), 3),
        "max_step_ms": round(float(lat.max() * 1e3), 2), "first_step_ms": round(first_step_ms, 1),
        "share_over_20ms": round(float(np.mean(lat > 0.02)), 6),
        "p99_step_ms_per_tenth": [round(float(np.percentile(c, 99)), 2) for c in tenths],
        "median_step_ms_per_tenth": [round(float(np.median(c)), 3) for c in tenths],
        "rss_mib_after_warmup": round(float(rss[0]), 1), "rss_mib_end": round(float(rss[-1]), 1),
        "rss_growth_mib": round(float(rss[-1] - rss[0]), 1), "rss_slope_mib_per_10k_steps": round(slope, 3),
        "critic_spd": spd, "cond_max_risk": max(smp["cond_risk"] for smp in samples),
        "cond_max_safe": max(smp["cond_safe"] for smp in samples), "cond_bound": bound,
        "min_eig_min": min(min(smp["min_eig_risk"], smp["min_eig_safe"]) for smp in samples),
        "td_updates": int(oc.learned_steps), "guarded_steps": int(oc.steps),
        "collisions": collisions, "resets": resets, "status_counts": dict(sorted(oc.reason_counts.items())),
    }
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with open(out / "soak_samples.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(samples[0]))
            w.writeheader()
            w.writerows(samples)
        (out / "soak_summary.json").write_text(json.dumps(res, indent=2))
        try:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(1, 3, figsize=(13, 3.4))
            st_ = np.array([smp["step"] for smp in samples]) / (args.rate * 60)
            ax[0].plot(st_, [smp["rss_mib"] for smp in samples])
            ax[0].set(xlabel="minutes at 50 Hz", ylabel="RSS (MiB)", title="memory")
            ax[1].semilogy(st_, [smp["cond_risk"] for smp in samples], label="P_risk")
            ax[1].semilogy(st_, [smp["cond_safe"] for smp in samples], label="P_safe")
            ax[1].axhline(bound, ls="--", c="k", lw=0.8, label="bound")
            ax[1].set(xlabel="minutes at 50 Hz", ylabel="condition number", title="critic")
            ax[1].legend()
            ax[2].semilogy(st_[1:], [smp["p99_ms_window"] for smp in samples[1:]])  # the first window holds the compile
            ax[2].set(xlabel="minutes at 50 Hz", ylabel="p99 step (ms)", title="latency (per window)")
            fig.tight_layout()
            fig.savefig(out / "soak.png", dpi=110)
        except Exception as e:  # noqa: BLE001 - the figures are optional, the JSON is the result
            print(f"(no figure: {e})")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
