"""Run by tests/test_sweep.py in a subprocess with 2 forced host devices: the same scenes give the
same metrics sharded over 2 devices and unsharded on 1, scene by scene. Prints one JSON line."""

import json
import os
import sys

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from covg_jax.control import controller as ctl, controllers
from covg_jax.sim import episode as sim, sweep  # noqa: E402
from covg_jax.config import replace, resolve_config  # noqa: E402


def main(steps: int, n: int, method: str = "covg_mpc") -> None:
    cfg = replace(resolve_config("paper_sim"), **{"sim.steps": steps, "sim.chunk_size": 4, "lidar.num_beams": 61})
    cfg = controllers.configure(cfg, method)
    # same per-device batch (2 scenes) on one device and on two: bitwise-equal results expected
    cfg1 = replace(cfg, **{"sim.chunk_size": 2})
    assert len(jax.devices()) == 2, jax.devices()
    params = ctl.init_params(cfg)
    scenes = sweep.make_scenes(cfg, n, 0, fixed=False)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    one = sim.run_batch(cfg1, params, scenes, keys, mesh=sim.scene_mesh(jax.devices()[:1]))
    two = sim.run_batch(cfg, params, scenes, keys, mesh=sim.scene_mesh(jax.devices()))
    diffs = {f: float(np.max(np.abs(np.asarray(getattr(one, f), float) - np.asarray(getattr(two, f), float))))
             for f in ("rmse_px", "final_error_px", "min_clearance_m", "path_length_m", "steps", "success", "collision")}
    print(json.dumps({"devices": len(jax.devices()), "max_abs_diff": diffs}))


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), *sys.argv[3:4])
