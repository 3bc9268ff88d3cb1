"""The simulated robot's side of the wire, pure: what its odometry says, how it takes a command.

The simulator service and the one-process loop (``pvonav run``) both use these,
so that the supervisor reads the same odometry and the world takes the same
command in both.
"""

from __future__ import annotations

import math

import numpy as np

from services.sensor_sim.world import Scan, World
from shared.messages import LaserScan, Odometry, quaternion_from_yaw

__all__ = ["apply_twist", "odometry_message", "scan_message"]


def apply_twist(
    world: World, *, frame_id: str, linear_mps: tuple[float, float], angular_radps: float
) -> None:
    """Drive the simulated robot as a real base would take the command.

    A differential-drive base takes ``linear.x`` and ``angular.z`` of a body-frame
    (``base_link``) command and drops ``linear.y``; an odometry-frame command
    is rotated into the body first. A holonomic base takes ``(x, y)``, rotated
    into the odometry frame by its yaw (0) when it is a body-frame one.
    """
    x, y = linear_mps
    yaw = world.robot_yaw_rad
    c, s = math.cos(yaw), math.sin(yaw)
    if frame_id == "base_link":
        if world.scenario.robot.diff_drive is not None:
            world.apply_unicycle_command(x, angular_radps)
        else:
            world.apply_command((c * x - s * y, s * x + c * y))
    else:
        world.apply_command((x, y))


def odometry_message(world: World, *, seq: int, stamp_ns: int) -> Odometry:
    """The robot's odometry now (``nav_msgs/Odometry``: the twist in the body frame)."""
    x, y = (float(v) for v in world.robot_position_m)
    vx, vy = (float(v) for v in world.robot_velocity_mps)
    yaw = world.robot_yaw_rad
    # The twist in the body frame, as ROS has it (a holonomic robot's yaw is 0).
    c, s = math.cos(yaw), math.sin(yaw)
    return Odometry(
        seq=seq,
        stamp_ns=stamp_ns,
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(x, y, 0.0),
        orientation_xyzw=quaternion_from_yaw(yaw),
        linear_mps=(c * vx + s * vy, -s * vx + c * vy, 0.0),
        angular_radps=(0.0, 0.0, world.robot_angular_radps),
    )


def scan_message(scan: Scan, *, seq: int, stamp_ns: int, scan_time_s: float) -> LaserScan:
    """A simulated scan as ``sensor_msgs/LaserScan``."""
    beams = scan.ranges_m.shape[0]
    return LaserScan(
        seq=seq,
        stamp_ns=stamp_ns,
        frame_id="base_laser",
        angle_min_rad=scan.angle_min_rad,
        angle_max_rad=scan.angle_min_rad + scan.angle_increment_rad * (beams - 1),
        angle_increment_rad=scan.angle_increment_rad if beams > 1 else 0.0,
        time_increment_s=0.0,
        scan_time_s=scan_time_s,
        range_min_m=scan.range_min_m,
        range_max_m=scan.range_max_m,
        ranges_m=scan.ranges_m,
        intensities=np.zeros(0, dtype=np.float32),
    )
