"""How a ROS 2 node wires ``covg_jax.export.OnlineController`` into a robot loop.

    # on the robot (ROS 2 with rclpy, sensor_msgs, geometry_msgs, std_msgs):
    python experiments/ros2_node_example.py --bundle checkpoints/paper_sim
    # anywhere (no ROS needed): the same callbacks fed by the simulator, as a dry run
    python experiments/ros2_node_example.py --dry-run --steps 100

Topics (change to your robot's):

| direction | topic | type | used as |
| --- | --- | --- | --- |
| in | ``/covg/features`` | ``std_msgs/Float64MultiArray`` (8 values, NaN = not seen) | pixels [u1, v1, ..., u4, v4] |
| in | ``/scan`` | ``sensor_msgs/LaserScan`` (beams as in the config's lidar section) | ``lidar_ranges`` |
| in | ``/joint_states`` | ``sensor_msgs/JointState`` with joints ``pan``, ``tilt`` | gimbal [psi, phi] |
| in | ``/odom`` | ``nav_msgs/Odometry`` | base pose [x, y, theta] |
| out | ``/cmd_vel`` | ``geometry_msgs/Twist`` | v = linear.x, omega = angular.z |
| out | ``/gimbal/rate_cmd`` | ``std_msgs/Float64MultiArray`` | [psi_dot, phi_dot] |

The control step runs on a timer at ``1 / sim.dt`` of the bundle's config, on the newest sample of
every input (a sensor that has not arrived yet skips the tick); the stamp of the features message
is the controller's timestamp (a gap > 5 dt drops the TD transition across it). The ROS-free part
(:class:`LoopCore`) is what the dry run and any other middleware use.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from covg_jax.export import OnlineController  # noqa: E402
from covg_jax.deploy.loop import LoopCore  # noqa: E402  (the ROS-free part, shared with `covg replay`)


def quaternion_yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def run_ros(bundle: str) -> int:  # pragma: no cover - needs ROS 2
    import rclpy
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from sensor_msgs.msg import JointState, LaserScan
    from std_msgs.msg import Float64MultiArray

    core = LoopCore(OnlineController.load(bundle))
    dt = core.ctl.cfg.sim.dt

    class CovgNode(Node):
        def __init__(self):
            super().__init__("covg_mpc")
            self.create_subscription(Float64MultiArray, "/covg/features", self.features, 1)
            self.create_subscription(LaserScan, "/scan", lambda m: core.on_scan(m.ranges), 1)
            self.create_subscription(JointState, "/joint_states", self.joints, 1)
            self.create_subscription(Odometry, "/odom", self.odom, 1)
            self.cmd = self.create_publisher(Twist, "/cmd_vel", 1)
            self.gimbal = self.create_publisher(Float64MultiArray, "/gimbal/rate_cmd", 1)
            self.create_timer(dt, self.tick)

        def features(self, m):
            core.on_features(m.data, self.get_clock().now().nanoseconds * 1e-9)

        def joints(self, m):
            j = dict(zip(m.name, m.position))
            if "pan" in j and "tilt" in j:
                core.on_joints(j["pan"], j["tilt"])

        def odom(self, m):
            p = m.pose.pose
            core.on_odom(p.position.x, p.position.y, quaternion_yaw(p.orientation))

        def tick(self):
            u, status = core.tick(self.get_clock().now().nanoseconds * 1e-9)
            if not status.ok:
                self.get_logger().warn(f"covg: {status}", throttle_duration_sec=1.0)
            t = Twist()
            t.linear.x, t.angular.z = float(u[0]), float(u[1])
            self.cmd.publish(t)
            self.gimbal.publish(Float64MultiArray(data=[float(u[2]), float(u[3])]))

    rclpy.init()
    node = CovgNode()
    try:
        rclpy.spin(node)
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return 0


def dry_run(bundle: str, steps: int) -> int:
    """The same callbacks, fed by the simulator's sensors; the plant integrates the published input."""
    import jax
    import jax.numpy as jnp

    from covg_jax.sim import episode as sim
    from covg_jax.model.scene import scene_from_config

    core = LoopCore(OnlineController.load(bundle, dtype="float32"))
    cfg = core.ctl.cfg
    scene = scene_from_config(cfg, jnp.float32)
    x = scene.start_state
    sense = jax.jit(lambda x, t: sim.sense(cfg, scene, x, t, jax.random.PRNGKey(0))[0])
    plant = jax.jit(lambda x, u: sim.plant_step(cfg, x, u))
    lat = []
    levels = {}
    for k in range(steps):
        t = k * cfg.sim.dt
        obs = sense(x, jnp.asarray(t, jnp.float32))
        s = np.where(np.repeat(np.asarray(obs.visible), 2), np.asarray(obs.s), np.nan)  # a camera reports unseen points as NaN
        core.on_features(s, stamp=t)
        core.on_scan(np.asarray(obs.lidar.ranges))
        xs = np.asarray(x)
        core.on_joints(xs[3], xs[4])
        core.on_odom(*xs[:3])
        t0 = time.perf_counter()
        u, status = core.tick(t)
        lat.append(time.perf_counter() - t0)
        if not status.ok:
            levels[status.level] = levels.get(status.level, 0) + 1
        x = plant(x, jnp.asarray(u, jnp.float32))
    err = float(np.sqrt(np.mean((np.asarray(sense(x, jnp.asarray(steps * cfg.sim.dt, jnp.float32)).s) - np.asarray(scene.s_star)) ** 2)))
    print(f"dry run: {steps} ticks, final pose {np.round(np.asarray(x), 3).tolist()}, RMS feature error {err:.1f} px, "
          f"median tick {1e3 * np.median(lat[5:]):.2f} ms, non-ok ticks {levels or 0}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", default=str(Path(__file__).resolve().parent.parent / "checkpoints" / "paper_sim"))
    ap.add_argument("--dry-run", action="store_true", help="no ROS: feed the callbacks from the simulator")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    return dry_run(args.bundle, args.steps) if args.dry_run else run_ros(args.bundle)


if __name__ == "__main__":
    sys.exit(main())
