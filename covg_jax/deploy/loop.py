"""The middleware-independent robot loop around :class:`covg_jax.export.OnlineController`.

:class:`LoopCore` keeps the newest sample of every input and runs one guarded control step per
timer tick, as a ROS 2 node does (``experiments/ros2_node_example.py`` wires it to rclpy;
``covg replay`` (``covg_jax/bag.py``) feeds it a recorded bag in timestamp order).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from covg_jax.deploy.online import OnlineController


class LoopCore:
    """Latest-sample buffers + one guarded ``OnlineController.step`` per tick (middleware
    independent). Every tick publishes a command: a missing or stale input is passed to the
    guard as missing (features older than ``max_feature_age`` -> ``target_lost``; no scan ->
    ``lidar_missing``; no encoders/odometry -> NaN -> safe stop), never skipped."""

    def __init__(self, controller: OnlineController, max_feature_age: float | None = None):
        self.ctl = controller
        self.max_feature_age = max_feature_age if max_feature_age is not None else 3 * controller.cfg.sim.dt
        self.pixels = None
        self.stamp = None
        self.ranges = None
        self.gimbal = None
        self.pose = None

    def on_features(self, values, stamp: float):
        self.pixels, self.stamp = np.asarray(values, float), float(stamp)

    def on_scan(self, ranges):
        self.ranges = np.asarray(ranges, float)

    def on_joints(self, pan: float, tilt: float):
        self.gimbal = np.asarray([pan, tilt], float)

    def on_odom(self, x: float, y: float, theta: float):
        self.pose = np.asarray([x, y, theta], float)

    def fresh(self, now: float) -> bool:
        """Whether the newest features are recent enough at ``now`` to count as seen."""
        return self.stamp is not None and 0.0 <= now - self.stamp <= self.max_feature_age

    def tick(self, now: float):
        """Returns ``(u, status)``: ``u = [v, omega, psi_dot, phi_dot]`` for the clock time ``now`` (s)."""
        u = self.ctl.step(
            self.pixels if self.fresh(now) else None,
            self.gimbal if self.gimbal is not None else (np.nan, np.nan),
            timestamp=now,
            base_pose=self.pose if self.pose is not None else (np.nan, np.nan, np.nan),
            lidar_ranges=self.ranges,
        )
        return u, self.ctl.status

