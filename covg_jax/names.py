"""Names the config accepts, registered below it so that ``config.py`` validates them without
importing the layers above (docs/architecture.md): the controllers selectable by name (their
policy, config overrides and labels; ``control.controllers`` builds them) and the fault kinds of
``covg robustness`` (the ``FaultsConfig`` magnitudes each one scales; ``sim.faults`` applies them).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    policy: str  # covg | ibvs | ppc | mpc_hc | oracle
    overrides: tuple[tuple[str, object], ...] = ()
    label: str = ""
    privileged: bool = False  # init takes ``scene=`` (the obstacle map and goal pose): a reference, not a method


METHODS: dict[str, Method] = {
    "covg_mpc": Method("covg", (), "CoVG-MPC"),
    "covg_mpc_paper": Method("covg", (("controller.guidance.mode", "vicg"),), "CoVG-MPC (paper A as printed)"),
    "covg_no_projection": Method("covg", (("controller.alpha", 1.0),), "CoVG-MPC w/o projection"),
    "covg_no_vicg": Method("covg", (("controller.q_theta", 0.0),), "CoVG-MPC w/o VICG"),
    "covg_no_adp": Method("covg", (("controller.adp.enabled", False),), "CoVG-MPC w/o ADP"),
    "ibvs": Method("ibvs", (("controller.ibvs.depth", "desired"),), "IBVS (Z*)"),
    "ibvs_depth_est": Method("ibvs", (("controller.ibvs.depth", "estimated"),), "IBVS (estimated Z)"),
    "ppc_ibvs": Method("ppc", (), "Vision-centric PPC-IBVS [21]"),
    "mpc_hc": Method(
        "mpc_hc",
        (("controller.q_theta", 0.0), ("controller.corridor_speed_limit", False), ("controller.adp.enabled", False)),
        "MPC-HC",
    ),
    "mppi": Method("mppi", (), "MPPI (sampling MPC peer)"),
    "oracle": Method("oracle", (), "oracle (privileged)", privileged=True),
}

NAMES = tuple(METHODS)


# fault kinds of ``covg robustness``: the FaultsConfig magnitudes each one scales
KINDS: dict[str, tuple[str, ...]] = {
    "pixel_noise": ("pixel_noise_std",),
    "feature_dropout": ("feature_dropout_prob",),
    "occlusion": ("occlusion_duration",),
    "lidar_dropout": ("lidar_dropout_prob",),
    "lidar_spurious": ("lidar_spurious_prob",),
    "actuator_delay": ("actuator_delay_steps",),
    "actuator_gain": ("actuator_gain_error",),
    "wheel_slip": ("wheel_slip",),
    "intrinsics": ("intrinsics_error",),
    "depth": ("depth_error",),
}
KINDS["combined"] = tuple(f for fields in list(KINDS.values()) for f in fields)
# the shape parameters that are not scaled with the level (taken from the nominal config)
SHAPE_FIELDS = ("occlusion_start", "occlusion_start_jitter", "lidar_spurious_range")
UNITS = {
    "pixel_noise_std": "px", "feature_dropout_prob": "per feature-step", "occlusion_duration": "s",
    "lidar_dropout_prob": "per beam-step", "lidar_spurious_prob": "per beam-step", "actuator_delay_steps": "steps",
    "actuator_gain_error": "relative", "wheel_slip": "relative", "intrinsics_error": "relative", "depth_error": "relative",
}
