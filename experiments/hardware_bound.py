"""A lower bound on the visual RMSE of the hardware-style passage for any controller that keeps the
safety buffer: at every instant, the smallest RMS feature error over every base pose whose
footprint clearance is at least the buffer (centre distance >= r_f), with the gimbal angles chosen
for that pose (paper A section IV.B; docs/paper_a.md).

    PYTHONPATH=. python experiments/hardware_bound.py [--config hardware] [--grid 0.03] [--every 5]

Search, per time t (every ``--every`` control steps): base positions on a square grid of
``--grid`` m within ``--radius`` m of the moving goal (desired_state moved with the target),
``--headings`` base headings, and for each pose the pan/tilt that point the optical axis at the
target centroid (``kinematics.pointing_angles``) refined by a local grid search; poses closer
than r_f to an obstacle are excluded. The bound ignores the unicycle kinematics, the rate limits
and the pixel noise (a real controller has all three), so it is a lower bound: no controller that
keeps the buffer can have a smaller noise-free RMSE over the episode. ``noise_floor_px`` adds the
pixel noise in quadrature (the RMSE of a perfect controller measured on noisy pixels would be
sqrt(bound^2 + sigma^2); the simulator's rmse_px is on the noise-free pixels).

Last line: one JSON object (``rmse_lower_bound_px``, ``blocked_fraction``, ...).
"""

from __future__ import annotations

import argparse
import json
import math

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from covg_jax.model import camera, kinematics as kin, lidar  # noqa: E402
from covg_jax.config import resolve_config  # noqa: E402
from covg_jax.model.scene import desired_features, scene_from_config, target_offset, target_points_at  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="hardware")
    ap.add_argument("--grid", type=float, default=0.03, help="m between candidate base positions")
    ap.add_argument("--radius", type=float, default=0.9, help="m: candidates within this of the moving goal")
    ap.add_argument("--headings", type=int, default=24)
    ap.add_argument("--refine", type=float, default=0.03, help="rad: half-width of the local gimbal search")
    ap.add_argument("--every", type=int, default=5, help="control steps between evaluated instants")
    args = ap.parse_args()

    cfg = resolve_config(args.config)
    dt64 = jnp.float64
    sc = scene_from_config(cfg, dt64)
    K = camera.Intrinsics.from_config(cfg.camera, dt64)
    geom = kin.Geometry.from_config(cfg.robot, dt64)
    s_star, _ = desired_features(cfg, sc.desired_state, sc.target_points)
    r_f = cfg.robot.safety_radius
    lim = kin.Limits.from_config(cfg.robot, dt64)

    n = int(round(args.radius / args.grid))
    g1 = jnp.arange(-n, n + 1, dtype=dt64) * args.grid
    gx, gy = jnp.meshgrid(g1, g1, indexing="ij")
    offs = jnp.stack([gx.ravel(), gy.ravel()], 1)
    offs = offs[jnp.linalg.norm(offs, axis=1) <= args.radius + 1e-9]
    heads = jnp.linspace(-math.pi, math.pi, args.headings, endpoint=False, dtype=dt64)
    r1 = jnp.linspace(-args.refine, args.refine, 5, dtype=dt64)
    dpsi, dphi = [a.ravel() for a in jnp.meshgrid(r1, r1, indexing="ij")]

    def pose_error(xy, th, P):
        base = jnp.concatenate([xy, th[None]])
        ang = kin.pointing_angles(base, jnp.mean(P, axis=1), geom)

        def err(da):
            a = jnp.clip(ang + da, lim.angle_min, lim.angle_max)
            proj = camera.project(K, kin.points_in_camera(jnp.concatenate([base, a]), geom, P), cfg.camera.min_depth)
            return jnp.sqrt(jnp.mean((proj.s - s_star) ** 2))

        return jnp.min(jax.vmap(err)(jnp.stack([dpsi, dphi], 1)))

    @jax.jit
    def at_time(t):
        P = target_points_at(sc, t)
        goal = sc.desired_state[:2] + target_offset(sc, t)[:2]
        xy = goal[None] + offs
        ok = jax.vmap(lambda p: lidar.distance_to_obstacles(sc, p))(xy) >= r_f
        e = jax.vmap(lambda p: jnp.min(jax.vmap(lambda th: pose_error(p, th, P))(heads)))(xy)
        e = jnp.where(ok, e, jnp.inf)
        goal_free = lidar.distance_to_obstacles(sc, goal) >= r_f
        return jnp.min(e), goal_free, jnp.min(jnp.where(ok, jnp.linalg.norm(offs, axis=1), jnp.inf))

    steps = cfg.sim.steps
    ts = np.arange(0, steps + 1, args.every) * cfg.sim.dt
    rows = [at_time(jnp.asarray(t, dt64)) for t in ts]
    e = np.array([float(r[0]) for r in rows])
    free = np.array([bool(r[1]) for r in rows])
    dist = np.array([float(r[2]) for r in rows])
    stride = max(1, len(ts) // 20)
    for t, ei, fi, di in zip(ts[::stride], e[::stride], free[::stride], dist[::stride]):
        print(f"t={t:5.2f} s  min error {ei:6.3f} px  goal free {fi}  nearest admissible base position {di:.3f} m from the goal")
    rmse = float(np.sqrt(np.mean(e ** 2)))
    sigma = cfg.sim.pixel_noise_std
    res = {
        "config": args.config,
        "rmse_lower_bound_px": rmse,
        "rmse_lower_bound_with_noise_px": float(math.sqrt(rmse ** 2 + sigma ** 2)),
        "pixel_noise_std_px": sigma,
        "blocked_fraction": float(np.mean(~free)),
        "blocked_s": float(np.sum(~free) * args.every * cfg.sim.dt),
        "max_instant_error_px": float(np.max(e)),
        "max_goal_offset_m": float(np.max(dist)),
        "grid_m": args.grid,
        "headings": args.headings,
        "instants": int(len(ts)),
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
