"""Figures. Matplotlib with the non-interactive Agg backend; every function writes a PNG."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from . import camera, kinematics as kin, lidar  # noqa: E402
from .config import Config  # noqa: E402
from .scene import Scene, target_points_at  # noqa: E402


def draw_obstacles(ax, scene: Scene, color="0.35") -> None:
    """Obstacle pieces of ``scene`` on a top-down axis (world frame)."""
    for (cx, cy, r), m in zip(np.asarray(scene.circles), np.asarray(scene.circle_mask)):
        if m:
            ax.add_patch(Circle((cx, cy), r, color=color, alpha=0.8, lw=0))
    for verts, m in zip(np.asarray(scene.polygons), np.asarray(scene.polygon_mask)):
        if m:
            ax.add_patch(Polygon(verts, closed=True, color=color, alpha=0.8, lw=0))


def draw_robot(ax, cfg: Config, state: np.ndarray, color="tab:blue", label=None) -> None:
    """Footprint r_rob, safety radius r_f, heading arrow and camera ray (projected on the floor)."""
    x, y, th, psi, _ = state
    ax.add_patch(Circle((x, y), cfg.robot.radius, fc=color, alpha=0.35, ec=color, label=label))
    ax.add_patch(Circle((x, y), cfg.robot.safety_radius, fill=False, ec=color, ls="--", lw=0.8))
    L = cfg.robot.radius * 1.6
    ax.annotate("", (x + L * np.cos(th), y + L * np.sin(th)), (x, y), arrowprops=dict(arrowstyle="->", color=color, lw=1.5))
    ax.plot([x, x + 1.5 * np.cos(th + psi)], [y, y + 1.5 * np.sin(th + psi)], color="tab:green", lw=1.0)


def draw_lidar(ax, state: np.ndarray, scan: lidar.LidarScan, every: int = 3) -> None:
    """Lidar beams (thin) and hit points (dots), transformed from the base frame to the world."""
    x, y, th = state[:3]
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pts = np.asarray(scan.points) @ R.T + np.array([x, y])
    hit = np.asarray(scan.hit)
    for i in range(0, len(pts), every):
        ax.plot([x, pts[i, 0]], [y, pts[i, 1]], color="tab:orange", lw=0.3, alpha=0.5)
    ax.plot(pts[hit, 0], pts[hit, 1], ".", color="tab:red", ms=2.5, label="lidar hits")


def draw_image(ax, cfg: Config, s: np.ndarray, s_star: np.ndarray, visible=None) -> None:
    """The camera image: borders, FOV box, features s and desired features s*."""
    W, H, b = cfg.camera.width, cfg.camera.height, cfg.camera.border_px
    ax.add_patch(Polygon([[0, 0], [W, 0], [W, H], [0, H]], closed=True, fill=False, ec="k"))
    ax.add_patch(Polygon([[b, b], [W - b, b], [W - b, H - b], [b, H - b]], closed=True, fill=False, ec="0.6", ls=":"))
    uv = np.asarray(s).reshape(-1, 2)
    uv_star = np.asarray(s_star).reshape(-1, 2)
    ax.plot(*uv_star.T, "o", mfc="none", mec="tab:green", ms=9, label="s*")
    vis = np.ones(len(uv), bool) if visible is None else np.asarray(visible)
    ax.plot(*uv[vis].T, "x", color="tab:blue", ms=8, label="s")
    for k, (u, v) in enumerate(uv):
        if vis[k]:
            ax.annotate(str(k + 1), (u, v), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax.set_xlim(-0.05 * W, 1.05 * W)
    ax.set_ylim(1.05 * H, -0.05 * H)  # image y down
    ax.set_aspect("equal")
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")


def show_scene(cfg: Config, scene: Scene, out: str | Path, title: str = "") -> Path:
    """Top-down map (obstacles, robot, lidar, target, goal) beside the camera image at the start."""
    import jax.numpy as jnp

    state = np.asarray(scene.start_state, float)
    scan = lidar.scan(scene, jnp.asarray(state[:3], scene.start_state.dtype), cfg.lidar)
    K = camera.Intrinsics.from_config(cfg.camera, scene.start_state.dtype)
    geom = kin.Geometry.from_config(cfg.robot, scene.start_state.dtype)
    P = target_points_at(scene, jnp.asarray(0.0, scene.start_state.dtype))
    proj = camera.project(K, kin.points_in_camera(scene.start_state, geom, P), cfg.camera.min_depth)

    fig, (ax, axi) = plt.subplots(1, 2, figsize=(13, 6), gridspec_kw=dict(width_ratios=[1.2, 1]))
    draw_obstacles(ax, scene)
    draw_lidar(ax, state, scan)
    draw_robot(ax, cfg, state, label="robot (start)")
    draw_robot(ax, cfg, np.asarray(scene.desired_state, float), color="tab:purple", label="goal (sees s*)")
    Pn = np.asarray(P)
    ax.plot(Pn[0], Pn[1], "s", color="tab:red", ms=6, label="target points")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "scene (top-down)")
    draw_image(axi, cfg, np.asarray(proj.s), np.asarray(scene.s_star), np.asarray(proj.visible))
    axi.legend(loc="lower right", fontsize=8)
    axi.set_title("camera image at the start")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
