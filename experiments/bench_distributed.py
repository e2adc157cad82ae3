"""Training across processes on this host: ``covg train`` with 1 process against 2 processes on
the loopback address (gloo collectives), the same config (docs/scaling.md).

    python experiments/bench_distributed.py [--batch 512] [--updates 8] [--out out/bench_distributed]

Throughput is taken from the history's wall clock between the second and the last update (the
first one compiles), as closed-loop slot-steps per second (batch x window per update). Both runs
share this machine's cores: the ratio says what a second process costs or brings *here*; on
several hosts each process brings its own cores. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from covg_jax import distributed as dist

CONFIG = """\
base: paper_sim
train:
  mode: critic
  collect_scenes: 16
  collect_steps: 16
  collect_stride: 8
  val_scenes: 4
  val_batch: 8
  val_window: 2
  val_every: 1000
  critic:
    updates: {updates}
    batch: {batch}
    window: 2
  checkpoint_every: 1000
"""


def _run(cfg: Path, out: Path, processes: int) -> float:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-m", "covg_jax.cli", "train", str(cfg), "--out", str(out), "--no-progress"]
    t0 = time.perf_counter()
    if processes == 1:
        procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]
    else:
        port = dist.free_port()
        procs = [subprocess.Popen(cmd + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for i in range(processes)]
    for p in procs:
        _, err = p.communicate()
        if p.returncode != 0:
            raise SystemExit(f"covg train with {processes} process(es) failed: {err[-1500:]}")
    return time.perf_counter() - t0


def _steady(out: Path) -> tuple[float, float]:
    rows = [json.loads(x) for x in (out / "critic" / "history.jsonl").read_text().splitlines()]
    upd = [r for r in rows if "loss" in r]
    first, last = upd[0], upd[-1]
    return (last["wall_s"] - first["wall_s"]) / (last["update"] - first["update"]), first["wall_s"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=512, help="closed-loop slots per update (default 512)")
    ap.add_argument("--updates", type=int, default=8, help="critic updates per run (default 8; >= 3)")
    ap.add_argument("--out", default="out/bench_distributed", help="scratch folder (replaced)")
    from covg_jax import cache

    cache.add_arguments(ap)
    a = ap.parse_args()
    cache.enable_from_args(a)  # the persistent compilation cache (docs/compile_cache.md)
    if a.updates < 3:
        raise SystemExit("--updates: need >= 3 (the first update compiles)")
    root = Path(a.out)
    if root.exists():
        import shutil

        shutil.rmtree(root)
    root.mkdir(parents=True)
    cfg = root / "bench.yaml"
    cfg.write_text(CONFIG.format(updates=a.updates, batch=a.batch))
    fig = {"batch_slots": a.batch, "window_steps": 2, "updates": a.updates}
    for n in (1, 2):
        wall = _run(cfg, root / f"p{n}", n)
        s_per_update, to_first = _steady(root / f"p{n}")
        fig[f"p{n}_s_per_update"] = round(s_per_update, 4)
        fig[f"p{n}_slot_steps_per_s"] = round(a.batch * 2 / s_per_update, 1)
        fig[f"p{n}_until_first_update_s"] = round(to_first, 1)
        fig[f"p{n}_wall_s"] = round(wall, 1)
        print(f"{n} process(es): {s_per_update:.3f} s/update, {a.batch * 2 / s_per_update:.0f} slot-steps/s, "
              f"{to_first:.1f} s to the first update (buffers + compile), wall {wall:.1f} s")
    fig["two_over_one_throughput"] = round(fig["p2_slot_steps_per_s"] / fig["p1_slot_steps_per_s"], 3)
    fig["cpu_count"] = os.cpu_count()
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
