"""ROS 2 messages in CDR <-> the stack's messages, through rosbags' type store.

Pure: no Zenoh, no clock. The CDR itself is rosbags' (``serialize_cdr`` /
``deserialize_cdr`` of the distribution's message definitions), never written
by hand here; this module only maps fields and units, and turns every way a
payload can be wrong into one :class:`RosCodecError`.

Mappings (ROS -> stack):

* ``sensor_msgs/msg/LaserScan`` -> :class:`shared.messages.LaserScan`:
  ``header.stamp`` -> ``stamp_ns``; ranges as float32; a range that is NaN,
  +-inf or outside ``[range_min, range_max]`` becomes ``+inf`` ("no return":
  ROS says such values are to be discarded, REP 117's ``-inf`` "too close"
  included); a negative ``time_increment`` (a driver scanning clockwise)
  is kept by magnitude.
* ``nav_msgs/msg/Odometry`` -> :class:`shared.messages.Odometry`, field for
  field (pose in ``header.frame_id``, twist in ``child_frame_id``).
* the stack's velocity ``(vx, vy)`` and yaw rate -> ``geometry_msgs/msg/Twist``.
* ``geometry_msgs/msg/PoseStamped`` (RViz's "2D Goal Pose" on ``/goal_pose``)
  -> :class:`shared.messages.Goal`: ``header.frame_id`` must be ``map`` or
  ``odom`` (one frame in pvonav, which has no localisation); the position's
  ``x, y``; the yaw of the orientation (an all-zero quaternion: any heading;
  any other must be a unit one).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from shared.messages import (
    GOAL_FRAMES,
    CodecError,
    Goal,
    LaserScan,
    Odometry,
    yaw_from_quaternion,
)

__all__ = [
    "LASER_SCAN",
    "MAX_CDR_BYTES",
    "ODOMETRY",
    "POSE_STAMPED",
    "ROS_DISTROS",
    "TWIST",
    "TYPE_HASH_NOT_SUPPORTED",
    "RosCodec",
    "RosCodecError",
    "dds_type_name",
    "rotate_to_body",
    "typestore_for",
]

LASER_SCAN: Final = "sensor_msgs/msg/LaserScan"
ODOMETRY: Final = "nav_msgs/msg/Odometry"
TWIST: Final = "geometry_msgs/msg/Twist"
POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"

# 8192 float32 ranges and intensities plus header: well under 128 KiB.
MAX_CDR_BYTES: Final = 128 * 1024

ROS_DISTROS: Final[dict[str, Stores]] = {
    "humble": Stores.ROS2_HUMBLE,
    "iron": Stores.ROS2_IRON,
    "jazzy": Stores.ROS2_JAZZY,
    "kilted": Stores.ROS2_KILTED,
}

# What rmw_zenoh puts in the hash chunk of its keys on distributions without type
# hashes (Humble).
TYPE_HASH_NOT_SUPPORTED: Final = "TypeHashNotSupported"

_NS_PER_S: Final = 1_000_000_000
# As the stack's Odometry: a unit quaternion to within this.
_QUATERNION_NORM_TOLERANCE: Final = 1e-3

# Everything rosbags' deserialiser or our field checks raise on bad bytes.
_DECODE_ERRORS: Final = (
    SerdeError,
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    OverflowError,
    struct.error,
    UnicodeDecodeError,
    AssertionError,
)


class RosCodecError(CodecError):
    """A ROS CDR payload refused: malformed, of another type, or with invalid fields."""


@lru_cache(maxsize=8)
def typestore_for(distro: str) -> Typestore:
    """rosbags' type store of a ROS 2 distribution (``humble``, ``jazzy``, ...)."""
    try:
        return get_typestore(ROS_DISTROS[distro])
    except KeyError:
        raise ValueError(
            f"unknown ROS 2 distribution {distro!r}; known: {', '.join(ROS_DISTROS)}"
        ) from None


def dds_type_name(ros_type: str) -> str:
    """The DDS-mangled type name: ``sensor_msgs/msg/LaserScan`` ->
    ``sensor_msgs::msg::dds_::LaserScan_`` (what rmw_zenoh puts in its keys)."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def rotate_to_body(velocity_odom: tuple[float, float], *, yaw_rad: float) -> tuple[float, float]:
    """A planar vector in the odometry frame, expressed in the body frame at heading ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    vx, vy = velocity_odom
    return (c * vx + s * vy, -s * vx + c * vy)


def _stamp_ns(header: Any, *, what: str) -> int:
    sec, nanosec = int(header.stamp.sec), int(header.stamp.nanosec)
    if sec < 0 or not 0 <= nanosec < _NS_PER_S:
        raise RosCodecError(f"{what}.header.stamp: {sec} s {nanosec} ns is not a valid time")
    return sec * _NS_PER_S + nanosec


def _triple(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


@dataclass(frozen=True, slots=True)
class RosCodec:
    """The four message types of one ROS 2 distribution.

    Attributes:
        distro: key of :data:`ROS_DISTROS`.
    """

    distro: str = "jazzy"

    def __post_init__(self) -> None:
        typestore_for(self.distro)  # refuses an unknown distribution at once

    @property
    def typestore(self) -> Typestore:
        return typestore_for(self.distro)

    def type_hash(self, ros_type: str) -> str:
        """REP 2011's ``RIHS01_<sha256>`` of ``ros_type`` in this distribution."""
        return self.typestore.hash_rihs01(ros_type)

    def _deserialize(self, payload: bytes, ros_type: str) -> Any:
        if len(payload) > MAX_CDR_BYTES:
            raise RosCodecError(
                f"{ros_type}: {len(payload)} bytes, more than {MAX_CDR_BYTES} accepted"
            )
        try:
            return self.typestore.deserialize_cdr(payload, ros_type)
        except _DECODE_ERRORS as error:
            raise RosCodecError(f"{ros_type}: not valid CDR: {error}") from error

    def decode_laser_scan(self, payload: bytes, *, seq: int) -> LaserScan:
        """A CDR ``sensor_msgs/msg/LaserScan`` as the stack's scan numbered ``seq``."""
        ros = self._deserialize(payload, LASER_SCAN)
        try:
            range_min_m, range_max_m = float(ros.range_min), float(ros.range_max)
            ranges = np.asarray(ros.ranges, dtype=np.float32)
            with np.errstate(invalid="ignore"):
                valid = np.isfinite(ranges) & (ranges >= range_min_m) & (ranges <= range_max_m)
            ranges_m: npt.NDArray[np.float32] = np.where(valid, ranges, np.float32(np.inf)).astype(
                np.float32
            )
            return LaserScan(
                seq=seq,
                stamp_ns=_stamp_ns(ros.header, what="LaserScan"),
                frame_id=str(ros.header.frame_id),
                angle_min_rad=float(ros.angle_min),
                angle_max_rad=float(ros.angle_max),
                angle_increment_rad=float(ros.angle_increment),
                time_increment_s=abs(float(ros.time_increment)),
                scan_time_s=float(ros.scan_time),
                range_min_m=range_min_m,
                range_max_m=range_max_m,
                ranges_m=ranges_m,
                intensities=np.asarray(ros.intensities, dtype=np.float32),
            )
        except RosCodecError:
            raise
        except _DECODE_ERRORS as error:
            raise RosCodecError(f"{LASER_SCAN}: {error}") from error

    def decode_odometry(self, payload: bytes, *, seq: int) -> Odometry:
        """A CDR ``nav_msgs/msg/Odometry`` as the stack's odometry numbered ``seq``."""
        ros = self._deserialize(payload, ODOMETRY)
        try:
            q = ros.pose.pose.orientation
            return Odometry(
                seq=seq,
                stamp_ns=_stamp_ns(ros.header, what="Odometry"),
                frame_id=str(ros.header.frame_id),
                child_frame_id=str(ros.child_frame_id),
                position_m=_triple(ros.pose.pose.position),
                orientation_xyzw=(float(q.x), float(q.y), float(q.z), float(q.w)),
                linear_mps=_triple(ros.twist.twist.linear),
                angular_radps=_triple(ros.twist.twist.angular),
                pose_covariance=np.asarray(ros.pose.covariance, dtype=np.float64),
                twist_covariance=np.asarray(ros.twist.covariance, dtype=np.float64),
            )
        except RosCodecError:
            raise
        except _DECODE_ERRORS as error:
            raise RosCodecError(f"{ODOMETRY}: {error}") from error

    def decode_goal(self, payload: bytes, *, seq: int, source: str) -> Goal:
        """A CDR ``geometry_msgs/msg/PoseStamped`` as the stack's goal numbered ``seq``."""
        ros = self._deserialize(payload, POSE_STAMPED)
        try:
            frame = str(ros.header.frame_id)
            if frame not in GOAL_FRAMES:
                raise RosCodecError(
                    f"{POSE_STAMPED}.header.frame_id: {frame!r}, expected one of "
                    f"{', '.join(GOAL_FRAMES)} (pvonav has no other fixed frame)"
                )
            q = ros.pose.orientation
            q_xyzw = (float(q.x), float(q.y), float(q.z), float(q.w))
            yaw_rad = None
            if any(c != 0.0 for c in q_xyzw):
                norm = math.sqrt(sum(c * c for c in q_xyzw))
                if not abs(norm - 1.0) <= _QUATERNION_NORM_TOLERANCE:
                    raise RosCodecError(
                        f"{POSE_STAMPED}.pose.orientation: norm {norm:.6f}, expected a unit "
                        "quaternion (or all zero: any heading)"
                    )
                yaw_rad = yaw_from_quaternion(q_xyzw)
            position = ros.pose.position
            return Goal(
                seq=seq,
                stamp_ns=_stamp_ns(ros.header, what=POSE_STAMPED),
                frame_id=frame,
                position_m=(float(position.x), float(position.y)),
                yaw_rad=yaw_rad,
                source=source,
            )
        except RosCodecError:
            raise
        except _DECODE_ERRORS as error:
            raise RosCodecError(f"{POSE_STAMPED}: {error}") from error

    def encode_twist(
        self,
        *,
        linear_mps: tuple[float, float, float],
        angular_radps: tuple[float, float, float],
    ) -> bytes:
        """A CDR ``geometry_msgs/msg/Twist`` (little endian, as rmw implementations send)."""
        if not all(math.isfinite(v) for v in (*linear_mps, *angular_radps)):
            raise RosCodecError(f"{TWIST}: non-finite velocity {linear_mps} {angular_radps}")
        types = self.typestore.types
        vector3 = types["geometry_msgs/msg/Vector3"]
        message = types[TWIST](
            linear=vector3(x=linear_mps[0], y=linear_mps[1], z=linear_mps[2]),
            angular=vector3(x=angular_radps[0], y=angular_radps[1], z=angular_radps[2]),
        )
        return bytes(self.typestore.serialize_cdr(message, TWIST, little_endian=True))
