"""The robot model as one pytree, built once from the config at the edge (``System.from_config``)
and passed to the step functions: camera intrinsics (eq. 3), mount geometry and input limits
(eq. 6-8), the lidar's beam angles, and the control period. Static choices (horizon, names,
weights) stay in the static ``Config``.

Who builds it: ``sim.episode`` once per episode program, ``deploy.online.OnlineController`` once
per loaded bundle; both hand it to the sensor model, the plant and every controller's ``step``
(``system=``). A step called without one builds it from ``cfg`` (the same values).
"""

from __future__ import annotations

from flax import struct
from jax import Array

from covg_jax.config import Config
from covg_jax.model import camera, kinematics as kin, lidar


@struct.dataclass
class System:
    K: camera.Intrinsics
    geom: kin.Geometry
    limits: kin.Limits
    beam_angles: Array  # (B,) rad, in the base frame (lidar.beam_angles)
    dt: float = struct.field(pytree_node=False, default=0.05)  # s, the control period (static)

    @classmethod
    def from_config(cls, cfg: Config, dtype) -> "System":
        return cls(
            K=camera.Intrinsics.from_config(cfg.camera, dtype),
            geom=kin.Geometry.from_config(cfg.robot, dtype),
            limits=kin.Limits.from_config(cfg.robot, dtype),
            beam_angles=lidar.beam_angles(cfg.lidar, dtype),
            dt=float(cfg.sim.dt),
        )


def of(cfg: Config, dtype, system: System | None = None) -> System:
    """``system`` if given (the edge built it), else built from ``cfg`` in ``dtype``."""
    return system if system is not None else System.from_config(cfg, dtype)
