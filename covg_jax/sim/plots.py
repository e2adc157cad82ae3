"""Figures. Matplotlib with the non-interactive Agg backend; every function writes a PNG."""

from __future__ import annotations

import functools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from covg_jax.model import camera, kinematics as kin, lidar  # noqa: E402
from covg_jax.config import Config  # noqa: E402
from covg_jax.model.scene import Scene, target_points_at  # noqa: E402


def save(fig, path, dpi: int = 100) -> Path:
    """Lay out, write and close a figure; returns the path (every figure of the package ends here)."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return Path(path)


def panel_grid(k: int, width: float, height: float):
    """``(fig, axes)``: ``k`` panels of ``width`` x ``height`` inches, up to 4 per row, the unused
    cells of the last row switched off."""
    cols = min(4, max(k, 1))
    rows = max(1, int(np.ceil(k / cols)))
    fig, grid = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    axes = list(grid.ravel())
    for j in range(k, len(axes)):
        axes[j].axis("off")
    return fig, axes


@functools.partial(jax.jit, static_argnums=2)
def _scan(scene: Scene, base_pose, lidar_cfg) -> lidar.LidarScan:
    """The noise-free scan as one jitted program (op by op it compiled ~150 tiny programs, ~8 s)."""
    return lidar.scan(scene, base_pose, lidar_cfg, None)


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


@functools.partial(jax.jit, static_argnums=(0,))
def _start_view(cfg: Config, scene: Scene):
    """The start's noise-free scan, target points and projection, as one program."""
    dt = scene.start_state.dtype
    scan = lidar.scan(scene, scene.start_state[:3], cfg.lidar, None)
    K = camera.Intrinsics.from_config(cfg.camera, dt)
    geom = kin.Geometry.from_config(cfg.robot, dt)
    P = target_points_at(scene, jnp.asarray(0.0, dt))
    return scan, P, camera.project(K, kin.points_in_camera(scene.start_state, geom, P), cfg.camera.min_depth)


def show_scene(cfg: Config, scene: Scene, out: str | Path, title: str = "") -> Path:
    """Top-down map (obstacles, robot, lidar, target, goal) beside the camera image at the start."""
    state = np.asarray(scene.start_state, float)
    scan, P, proj = _start_view(cfg, scene)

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


# --------------------------------------------------------------------------------------------
# Sweeps and single runs
# --------------------------------------------------------------------------------------------


def _tree_index(tree, i):
    import jax

    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _active_len(traj) -> int:
    return int(np.sum(np.asarray(traj.active))) + 1


def histogram(ax, values, bins: int = 30, empty: str = "no finite values", **kwargs) -> None:
    """``ax.hist`` of the finite values, in float64 and with one bin where they (nearly) coincide:
    the scenes of a fixed scene, e.g. the hardware passage, share a clearance to float32 round-off,
    and numpy refuses 30 bins over a range of 1e-7 ("Too many bins for data range")."""
    x = np.asarray(values, np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        ax.text(0.5, 0.5, empty, ha="center", va="center", transform=ax.transAxes)
        return
    lo, hi = float(x.min()), float(x.max())
    if hi - lo <= 1e-6 * max(1.0, abs(hi)):
        w = 1e-3 * max(1.0, abs(hi))
        ax.hist(x, bins=1, range=(lo - w, hi + w), **kwargs)
    else:
        ax.hist(x, bins=bins, **kwargs)


def sweep_figures(cfg: Config, scenes: Scene, trajs, metrics, out_dir: str | Path, shared_obstacles: bool = False) -> list[Path]:
    """trajectories.png (top-down), error_bands.png (RMS error vs time), histograms.png."""
    out_dir = Path(out_dir)
    paths = []
    k = int(np.asarray(scenes.start_state).shape[0])
    if shared_obstacles:
        fig, ax = plt.subplots(figsize=(7, 6))
        axes = [ax] * k
        draw_obstacles(ax, _tree_index(scenes, 0))
    else:
        fig, axes = panel_grid(k, 3.6, 3.4)
    for i in range(k):
        sc, tr = _tree_index(scenes, i), _tree_index(trajs, i)
        ax = axes[i]
        if not shared_obstacles:
            draw_obstacles(ax, sc)
        n = _active_len(tr)
        X = np.asarray(tr.states)[:n]
        ax.plot(X[:, 0], X[:, 1], lw=1.2)
        ax.plot(X[0, 0], X[0, 1], "o", color="k", ms=3)
        P = np.asarray(sc.target_points)
        ax.plot(P[0], P[1], "s", color="tab:red", ms=3)
        g = np.asarray(sc.desired_state)
        ax.plot(g[0], g[1], "*", color="tab:purple", ms=8)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        if not shared_obstacles:
            ax.set_title(f"scene {i}", fontsize=8)
    fig.suptitle(f"{cfg.controller.name}: trajectories (o start, * goal, red target)", fontsize=10)
    paths.append(save(fig, out_dir / "trajectories.png", 100))

    err = np.asarray(metrics.rms_px_t)
    valid = np.asarray(metrics.valid, bool)
    t = cfg.sim.dt * np.arange(1, err.shape[1] + 1)
    fig, ax = plt.subplots(figsize=(7, 4))
    if valid.any():
        e = err[valid]
        q = np.percentile(e, [10, 25, 50, 75, 90], axis=0)
        ax.fill_between(t, q[0], q[4], alpha=0.2, label="10-90%")
        ax.fill_between(t, q[1], q[3], alpha=0.35, label="25-75%")
        ax.plot(t, q[2], lw=1.5, label="median")
    ax.axhline(cfg.sim.success_px, color="tab:green", ls="--", lw=1, label="success threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS feature error (px)")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"{cfg.controller.name}: visual error over {int(valid.sum())} scenes")
    paths.append(save(fig, out_dir / "error_bands.png", 100))

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    clr = np.asarray(metrics.min_clearance_m, np.float64)[valid]
    # lidar.FAR (1e6 m) is the clearance of a scene without obstacles
    histogram(a1, clr[clr < 0.5 * lidar.FAR], color="tab:blue", alpha=0.8, empty="no obstacle in these scenes")
    a1.axvline(0.0, color="tab:red", lw=1)
    a1.axvline(cfg.robot.safety_buffer, color="tab:orange", ls="--", lw=1, label="safety buffer")
    a1.set_xlabel("minimum clearance (m)")
    a1.set_ylabel("scenes")
    a1.legend(fontsize=8)
    r = np.asarray(metrics.rmse_px)[valid]
    histogram(a2, r, color="tab:purple", alpha=0.8)
    a2.set_xlabel("visual RMSE (px)")
    paths.append(save(fig, out_dir / "histograms.png", 100))
    return paths


def run_figures(cfg: Config, scene: Scene, traj, out_dir: str | Path) -> list[Path]:
    """Paper A figure kinds for one episode (Figs. 3, 5, 6): trajectory, error, feature tracks,
    position and heading with theta_ref, gimbal angles."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = _active_len(traj)
    X = np.asarray(traj.states)[:n]
    S = np.asarray(traj.s)[:n]
    t = cfg.sim.dt * np.arange(n)
    info = traj.info
    paths = []

    fig, ax = plt.subplots(figsize=(7, 6))
    draw_obstacles(ax, scene)
    ax.plot(X[:, 0], X[:, 1], lw=1.5, label="robot")
    for i in range(0, n, max(n // 12, 1)):
        draw_robot(ax, cfg, X[i], color="tab:blue")
    Pt = np.asarray(traj.target)[:n].mean(axis=2)
    ax.plot(Pt[:, 0], Pt[:, 1], color="tab:red", lw=1, label="target centroid")
    g = np.asarray(scene.desired_state)
    ax.plot(g[0], g[1], "*", color="tab:purple", ms=10, label="goal (sees s*)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top-down trajectory")
    paths.append(save(fig, out_dir / "trajectory.png", 100))

    err = np.sqrt(np.mean((S - np.asarray(scene.s_star)) ** 2, axis=1))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, err)
    ax.axhline(cfg.sim.success_px, color="tab:green", ls="--", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS feature error (px)")
    ax.grid(alpha=0.3)
    ax.set_title("visual servoing error")
    paths.append(save(fig, out_dir / "error.png", 100))

    fig, ax = plt.subplots(figsize=(7, 5.5))
    draw_image(ax, cfg, S[-1], np.asarray(scene.s_star))
    uv = S.reshape(n, 4, 2)
    for k in range(4):
        ax.plot(uv[:, k, 0], uv[:, k, 1], lw=1)
    ax.set_title("feature tracks in the image")
    ax.legend(fontsize=8, loc="lower right")
    paths.append(save(fig, out_dir / "features.png", 100))

    th_ref = np.asarray(info.theta_ref)[: n - 1]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    a1.plot(t, X[:, 0], label="x")
    a1.plot(t, X[:, 1], label="y")
    a1.set_ylabel("position (m)")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    wrap = lambda a: np.arctan2(np.sin(a), np.cos(a))  # noqa: E731
    a2.plot(t, wrap(X[:, 2]), label="heading theta")
    a2.plot(t[:-1], wrap(th_ref), "--", label="theta_ref (VICG)")
    a2.plot(t, wrap(X[:, 2] + X[:, 3]), ":", label="camera azimuth")
    a2.set_ylabel("angle (rad)")
    a2.set_xlabel("time (s)")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    paths.append(save(fig, out_dir / "pose_heading.png", 100))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, X[:, 3], label="pan psi")
    ax.plot(t, X[:, 4], label="tilt phi (> 0 down)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("rad")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title("gimbal angles")
    paths.append(save(fig, out_dir / "gimbal.png", 100))
    return paths


def worst_episodes(cfg: Config, scenes: Scene, trajs, titles: list[str], out: str | Path,
                   header: str = "") -> Path:
    """worst_episodes.png: one top-down panel per episode of ``scenes``/``trajs`` (the worst ones,
    chosen by ``scoring.worst_indices``): obstacles, the path, the final footprint and r_f circle,
    the lidar hits at the last step, the heading reference theta_ref (dashed purple arrow), the
    goal and the target; ``titles[i]`` (reason, errors) above each panel."""
    out = Path(out)
    k = len(titles)
    fig, axes = panel_grid(k, 4.0, 3.8)
    for i in range(k):
        sc, tr = _tree_index(scenes, i), _tree_index(trajs, i)
        ax = axes[i]
        draw_obstacles(ax, sc)
        n = _active_len(tr)
        X = np.asarray(tr.states)[:n]
        ax.plot(X[:, 0], X[:, 1], lw=1.2, color="tab:blue")
        ax.plot(X[0, 0], X[0, 1], "o", color="k", ms=3)
        xe = X[-1]
        draw_robot(ax, cfg, xe)
        draw_lidar(ax, xe, _scan(sc, jnp.asarray(xe[:3], sc.start_state.dtype), cfg.lidar), every=1000)
        last = max(n - 2, 0)
        th_ref = float(np.asarray(tr.info.theta_ref)[last])
        if np.isfinite(th_ref):
            L = 0.9
            ax.annotate("", (xe[0] + L * np.cos(th_ref), xe[1] + L * np.sin(th_ref)), (xe[0], xe[1]),
                        arrowprops=dict(arrowstyle="->", color="tab:purple", lw=1.3, ls="--"))
        P = np.asarray(tr.target)[min(n - 1, len(np.asarray(tr.target)) - 1)]
        ax.plot(P[0], P[1], "s", color="tab:red", ms=3)
        g = np.asarray(sc.desired_state)
        ax.plot(g[0], g[1], "*", color="tab:purple", ms=9)
        pts = np.concatenate([X[:, :2], g[None, :2], np.asarray(sc.target_points)[:2].T])
        lo, hi = pts.min(0) - 1.0, pts.max(0) + 1.0
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(titles[i], fontsize=8)
    fig.suptitle(header or f"{cfg.controller.name}: worst episodes (failures first; purple dashed: heading reference)",
                 fontsize=10)
    save(fig, out, 100)
    return out
