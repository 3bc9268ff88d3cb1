"""What the example driver publishes each cycle: the odometry and the scan of its robot, a
simulated world (step 3 of :mod:`services.example_driver`). Pure."""

from __future__ import annotations

import math

# The driver's synthetic robot is the simulator's world and its scan message: the one
# service-to-service import outside the launcher, declared in pyproject.toml's
# [tool.importlinter] (what the example demonstrates on a machine without a robot).
from services.sensor_sim.robot_io import scan_message
from services.sensor_sim.world import World
from shared.messages import LaserScan, Odometry, quaternion_from_yaw

__all__ = ["World", "laser_scan", "odometry"]


def odometry(world: World, *, seq: int, stamp_ns: int) -> Odometry:
    """The fake robot's odometry: pose in ``odom``, twist in the body frame (yaw 0 here)."""
    x, y = (float(v) for v in world.robot_position_m)
    vx, vy = (float(v) for v in world.robot_velocity_mps)
    yaw_rad = 0.0  # the simulated robot never turns; a real one rotates the twist into its body
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return Odometry(
        seq=seq,
        stamp_ns=stamp_ns,
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(x, y, 0.0),
        orientation_xyzw=quaternion_from_yaw(yaw_rad),
        linear_mps=(c * vx + s * vy, -s * vx + c * vy, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )


def laser_scan(world: World, *, seq: int, stamp_ns: int) -> LaserScan:
    """The scan the world's laser takes now, one cycle (``step_s``) long."""
    return scan_message(world.scan(), seq=seq, stamp_ns=stamp_ns, scan_time_s=world.step_s)
