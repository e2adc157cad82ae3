"""What the step's output buffers cost: the jitted CoVG-MPC step returning its diagnostics packed
(``StepInfo``: two arrays, as the library does since issue 29) against the same step returning
every diagnostic as its own buffer (``info.fields()``: 21 buffers, as before), timed interleaved
in one process (``benchtime.time_interleaved``), float64 and float32, on the paper scene.

    python experiments/bench_step_outputs.py [--repeats 400]

Prints one line per (variant, dtype), then as its last line one JSON object with the medians (ms)
and the saving per step.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
from benchtime import time_interleaved  # experiments/benchtime.py (the script folder is on sys.path)

jax.config.update("jax_enable_x64", True)

from covg_jax.config import resolve_config  # noqa: E402
from covg_jax.control import controller as ctl  # noqa: E402
from covg_jax.model.scene import scene_from_config  # noqa: E402
from covg_jax.sim import episode as sim  # noqa: E402


def calls(cfg, dtype) -> dict:
    scene = scene_from_config(cfg, dtype)
    params = ctl.init_params(cfg, dtype)
    obs, _ = sim.sense(cfg, scene, scene.start_state, jnp.zeros((), dtype), jax.random.PRNGKey(0))
    cs = ctl.init_state(cfg, params, obs, dtype)
    packed = jax.jit(lambda p, c, o: ctl.step(cfg, p, c, o, scene.s_star, scene.Z_star))
    _, cs, _ = packed(params, cs, obs)  # a state with a previous transition

    def unpacked(p, c, o):
        u, c2, info = ctl.step(cfg, p, c, o, scene.s_star, scene.Z_star)
        return u, c2, info.fields()

    n = str(jnp.dtype(dtype))
    return {("packed", n): (packed, (params, cs, obs)), ("unpacked", n): (jax.jit(unpacked), (params, cs, obs))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="paper_sim")
    ap.add_argument("--repeats", type=int, default=400)
    args = ap.parse_args()
    cfg = resolve_config(args.config)
    every = {}
    for dtype in (jnp.float64, jnp.float32):
        every.update(calls(cfg, dtype))
    t = time_interleaved(every, repeats=args.repeats, warmup=2)
    out = {}
    for (variant, dt), v in t.items():
        out[f"median_step_ms_{variant}_{dt}"] = round(1e3 * float(np.median(v)), 4)
        print(f"{variant:9s} {dt}: median {out[f'median_step_ms_{variant}_{dt}']:.4f} ms")
    for dt in ("float64", "float32"):
        out[f"saving_ms_{dt}"] = round(out[f"median_step_ms_unpacked_{dt}"] - out[f"median_step_ms_packed_{dt}"], 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
