"""Closed loop of paper B's NMPC on the 3D free-flying camera (eq. B10 with the true features),
the least-squares PnP initial pose, and the per-run metrics.  `lax.scan` over time; the Monte
Carlo maps this over disturbance keys (`jax.lax.map` with a vmapped batch)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from covg_jax.nmpc import nmpc
from covg_jax.nmpc.model import CameraState, model_depths, move_camera, observe, project, rot_to_rpy, rotvec_to_rot, sample_directions, scale_twist_disturbance, sim_step, target_points


# ------------------------------------------------------------------------------------------------
# initial pose


def pnp_initial_pose(cfg, dtype=jnp.float64) -> tuple[CameraState, dict]:
    """Camera pose whose projection of the square target best fits the printed initial features
    (least squares over rotation vector and position, scipy), and the residual.  Paper B's printed
    initial pose does not reproduce its printed features (see `paper_pose_residuals`)."""
    from scipy.optimize import least_squares

    m = cfg.model
    wP = np.asarray(target_points(m.target_edge, jnp.float64))
    s_init = np.asarray(m.s_init)

    def feats(x):
        R = np.asarray(rotvec_to_rot(jnp.asarray(x[:3])))
        cP = (wP - x[3:]) @ R
        return np.asarray(project(jnp.asarray(cP), m.lam)[0])

    best = None
    for guess in ([0, 0, 0, 0, 0, -0.65], [0.3, 0, 0, 0, 0, -0.65], [-0.3, 0, 0, 0, 0, -0.65],
                  [0, 0.3, 0, 0, 0, -0.65], [0, -0.3, 0, 0, 0, -0.65], [0, 0, 0.3, 0, 0, -0.8]):
        r = least_squares(lambda x: feats(x) - s_init, np.asarray(guess, float), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        if best is None or r.cost < best.cost:
            best = r
    x = best.x
    R = np.asarray(rotvec_to_rot(jnp.asarray(x[:3])))
    res = feats(x) - s_init
    state = CameraState(wRc=jnp.asarray(R, dtype), wtc=jnp.asarray(x[3:], dtype), wP=jnp.asarray(wP, dtype))
    # pose of the target in the camera frame (the paper's P_init/Oc convention)
    cRw = R.T
    ctw = -cRw @ x[3:]
    info = {
        "residual_norm": float(np.linalg.norm(res)),
        "residual_max_abs": float(np.max(np.abs(res))),
        "residual": res.tolist(),
        "fitted_features": (s_init + res).tolist(),
        "camera_position_in_target": x[3:].tolist(),
        "camera_rpy_in_target_rad": np.asarray(rot_to_rpy(jnp.asarray(R))).tolist(),
        "target_position_in_camera": ctw.tolist(),
        "target_rpy_in_camera_rad": np.asarray(rot_to_rpy(jnp.asarray(cRw))).tolist(),
        "depths": (wP @ R - x[3:] @ R)[:, 2].tolist(),
    }
    return state, info


def _rpy_matrix(a, order):
    cx, sx = np.cos(a[0]), np.sin(a[0])
    cy, sy = np.cos(a[1]), np.sin(a[1])
    cz, sz = np.cos(a[2]), np.sin(a[2])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx if order == "zyx" else Rx @ Ry @ Rz


def paper_pose_residuals(cfg) -> list[dict]:
    """Features of the printed initial pose P_init/Oc (target in the camera frame) under common
    conventions (radians/degrees, R = Rz Ry Rx or Rx Ry Rz), against the printed features."""
    m = cfg.model
    wP = np.asarray(target_points(m.target_edge, jnp.float64))
    pose = np.asarray(m.paper_initial_pose)
    out = []
    for unit in ("rad", "deg"):
        ang = pose[3:] if unit == "rad" else np.deg2rad(pose[3:])
        for order in ("zyx", "xyz"):
            cP = wP @ _rpy_matrix(ang, order).T + pose[:3]
            s = np.asarray(project(jnp.asarray(cP), m.lam)[0])
            out.append({"angles": unit, "order": order, "features": s.tolist(),
                        "residual_norm": float(np.linalg.norm(s - np.asarray(m.s_init))),
                        "min_depth": float(cP[:, 2].min())})
    return out


def printed_pose_state(cfg, angles: str = "rad", order: str = "zyx", dtype=jnp.float64) -> CameraState:
    """Camera state of the printed P_init/Oc read as target-in-camera pose (position, roll-pitch-yaw
    with R = Rz Ry Rx for order "zyx"); its features differ from the printed ones (see
    `paper_pose_residuals`) but it is a valid scene: every feature starts inside the image box."""
    m = cfg.model
    wP = np.asarray(target_points(m.target_edge, jnp.float64))
    pose = np.asarray(m.paper_initial_pose)
    ang = pose[3:] if angles == "rad" else np.deg2rad(pose[3:])
    cRw = _rpy_matrix(ang, order)
    return CameraState(wRc=jnp.asarray(cRw.T, dtype), wtc=jnp.asarray(-cRw.T @ pose[:3], dtype),
                       wP=jnp.asarray(wP, dtype))


def desired_state(cfg, dtype=jnp.float64) -> CameraState:
    """The desired pose: camera at (0, 0, -z*) facing the target (s = s*)."""
    wP = target_points(cfg.model.target_edge, dtype)
    return CameraState(wRc=jnp.eye(3, dtype=dtype), wtc=jnp.asarray([0.0, 0.0, -cfg.model.z_star], dtype), wP=wP)


# ------------------------------------------------------------------------------------------------
# closed loop


@struct.dataclass
class StepLog:
    s: jax.Array  # (8,) true features before the step
    z: jax.Array  # (4,) true depths
    V: jax.Array  # (6,) applied twist
    position: jax.Array  # (3,) camera position in the target frame
    rpy: jax.Array  # (3,) camera orientation
    xi_norm: jax.Array  # realised |xi_k| of the feature disturbance
    info: nmpc.NMPCInfo


def nmpc_closed_loop(p: nmpc.NMPCParams, state0: CameraState, dirs: jax.Array, xi, z_kind: str,
                     z_star, disturbance: str):
    """Run the NMPC for len(dirs) samples; dirs (steps, 6 or 8) are unit disturbance directions
    scaled to |xi_k| = xi (eq. B10).  Returns (final state, StepLog with a leading time axis)."""
    N = p.horizon
    dtype = state0.wtc.dtype
    lam, dt = p.lam, p.dt

    def step(carry, d):
        state, Vg = carry
        s, z = observe(state, lam)
        Vplan, info = nmpc.solve(p, s, model_depths(z_kind, z, z_star), Vg)
        V = Vplan[0]
        if disturbance == "twist":
            w = scale_twist_disturbance(state, V, d, xi, dt, lam)
        else:
            w = xi * d
        state1, (s1, _) = sim_step(state, V, w, dt, lam, disturbance)
        s_nom, _ = observe(move_camera(state, V, dt), lam)
        log = StepLog(s=s, z=z, V=V, position=state.wtc, rpy=rot_to_rpy(state.wRc),
                      xi_norm=jnp.linalg.norm(s1 - s_nom), info=info)
        return (state1, nmpc.shift(Vplan)), log

    (stateN, _), logs = jax.lax.scan(step, (state0, jnp.zeros((N, 6), dtype)), dirs)
    return stateN, logs


def run_metrics(logs: StepLog, stateN: CameraState, p: nmpc.NMPCParams, lam, circle, eps0, window: int,
                tol: float = 1e-6):
    """Per-run outcome: every feature within `circle` of s* over the last `window` samples
    ("ends and stays in the terminal set"), first entry time, and the NMPC health counters."""
    sN, _ = observe(stateN, lam)
    S = jnp.concatenate([logs.s, sN[None]], 0)
    E = (S - p.s_star).reshape(S.shape[0], 4, 2)
    ferr = jnp.linalg.norm(E, axis=-1)  # (T+1, 4)
    inside = jnp.all(ferr <= circle, axis=-1)
    T1 = S.shape[0]
    stayed = jnp.all(inside[T1 - window:])
    # first index from which the run stays inside until the end
    outside_after = jnp.flip(jnp.cumsum(jnp.flip(~inside)))  # number of outside samples at or after t
    settle = jnp.where(stayed, jnp.argmax(outside_after == 0), T1)
    in_image = jnp.all((S >= p.img_lo) & (S <= p.img_hi), axis=-1)
    info = logs.info
    return {
        "stayed": stayed,
        "settle_step": settle,
        "final_max_feature_error": jnp.max(ferr[-1]),
        "final_error_norm": jnp.linalg.norm(S[-1] - p.s_star),
        "max_window_feature_error": jnp.max(ferr[T1 - window:]),
        "within_eps0_at_end": jnp.linalg.norm(S[-1] - p.s_star) <= eps0,
        "image_exits": jnp.sum(~in_image),
        "qp_not_solved": jnp.sum(info.worst_status != 0),
        "qp_nonfinite_or_infeasible": jnp.sum(info.worst_status >= 2),
        "vis_slack_steps": jnp.sum(info.vis_slack > tol),
        "vis_violation_steps": jnp.sum(info.vis_violation > tol),
        "max_vis_violation": jnp.max(info.vis_violation),
        "term_slack_steps": jnp.sum(info.term_slack > tol),
        "input_violation_max": jnp.max(info.input_violation),
        "max_xi_norm": jnp.max(logs.xi_norm),
    }


def mc_outcomes(p: nmpc.NMPCParams, state0: CameraState, key, runs: int, steps: int, xi, z_kind: str,
                z_star, disturbance: str, circle, eps0, window: int, batch: int):
    """Monte Carlo: `runs` disturbance sequences (keys split from `key`), mapped in vmapped
    batches of `batch` (`jax.lax.map`), each reduced to `run_metrics`."""
    dim = 6 if disturbance == "twist" else 8
    keys = jax.random.split(key, runs)
    dtype = state0.wtc.dtype

    def one(k):
        dirs = sample_directions(k, steps, dim, dtype)
        stateN, logs = nmpc_closed_loop(p, state0, dirs, xi, z_kind, z_star, disturbance)
        return run_metrics(logs, stateN, p, p.lam, circle, eps0, window)

    return jax.lax.map(one, keys, batch_size=batch)


nmpc_closed_loop_jit = jax.jit(nmpc_closed_loop, static_argnames=("z_kind", "disturbance"))
mc_outcomes_jit = jax.jit(mc_outcomes, static_argnames=("runs", "steps", "z_kind", "disturbance", "window", "batch"))
