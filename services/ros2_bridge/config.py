"""The ROS 2 bridge's configuration (``deploy/services/ros2_bridge.toml``), and its ROS-side keys.

Two key conventions, the two ways a ROS 2 robot reaches Zenoh:

* ``rmw_zenoh`` (ROS 2 nodes on ``RMW_IMPLEMENTATION=rmw_zenoh_cpp``): a topic
  ``/<namespace>/<topic>`` of type ``pkg/msg/Name`` travels on
  ``<domain_id>/<namespace>/<topic>/pkg::msg::dds_::Name_/<type hash>``, the
  hash being REP 2011's ``RIHS01_<sha256>`` (``TypeHashNotSupported`` on
  Humble: ``type_hash_mode = "not_supported"``). The bridge subscribes with
  ``*`` in the hash chunk and refuses (counts) a sample whose hash differs.
* ``ros2dds`` (DDS robots behind ``zenoh-bridge-ros2dds``): the key is the
  topic name without its leading ``/``, ``[<namespace>/]<topic>``; the bridge's
  own ``namespace`` option, if set there, is part of ``namespace`` here.

The ROS side is reached through a Zenoh session of the bridge's own
(:func:`ros_zenoh_options`): ``ros_mode = "client"`` of the router at
``ros_connect`` (rmw_zenohd, or zenoh-bridge-ros2dds, on the robot:
``tcp/127.0.0.1:7447`` by default), or ``"peer"``, which also listens at
``ros_listen``. It is plain Zenoh, without pvonav's credentials: outside the
stack's trust boundary (:mod:`services.ros2_bridge.node`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, Literal

from services.ros2_bridge.ros_codec import (
    LASER_SCAN,
    ODOMETRY,
    POSE_STAMPED,
    ROS_DISTROS,
    TWIST,
    TYPE_HASH_NOT_SUPPORTED,
    RosCodec,
    dds_type_name,
)
from shared.keys import validate_key
from shared.zenoh_config import ZenohOptions

__all__ = [
    "KEY_CONVENTIONS",
    "ROS_MODES",
    "BridgeConfig",
    "RosKeys",
    "ros_keys",
    "ros_zenoh_options",
]

KeyConvention = Literal["rmw_zenoh", "ros2dds"]
KEY_CONVENTIONS: Final[tuple[str, ...]] = ("rmw_zenoh", "ros2dds")
TYPE_HASH_MODES: Final[tuple[str, ...]] = ("rihs01", "not_supported")
ROS_MODES: Final[tuple[str, ...]] = ("client", "peer")
DEFAULT_ROS_CONNECT: Final[tuple[str, ...]] = ("tcp/127.0.0.1:7447",)
"""Where rmw_zenohd (and zenoh-bridge-ros2dds) listens on the robot by default."""
_MAX_DOMAIN_ID = 232  # ROS 2's documented range (DDS ports); rmw_zenoh keeps it


def _check_name(field: str, value: str, *, empty_ok: bool) -> None:
    if not isinstance(value, str):
        raise ValueError(f"{field} must be a string, got {value!r}")
    stripped = value.strip("/")
    if not stripped:
        if empty_ok:
            return
        raise ValueError(f"{field} must be a ROS name such as 'scan', got {value!r}")
    try:
        validate_key(stripped)
    except ValueError as error:
        raise ValueError(f"{field} {value!r} is not a usable ROS name: {error}") from None


@dataclass(frozen=True, slots=True, kw_only=True)
class BridgeConfig:
    """Attributes:
    key_convention: ``rmw_zenoh`` or ``ros2dds`` (module doc).
    domain_id: ROS domain id (rmw_zenoh keys start with it), 0..232.
    namespace: the robot's ROS namespace (``""`` or e.g. ``robot1``).
    scan_topic, odom_topic, cmd_vel_topic: topic names relative to ``namespace``.
    goal_topic: the ``geometry_msgs/msg/PoseStamped`` goals come on (RViz's "2D
        Goal Pose" publishes ``/goal_pose``), relative to ``namespace`` too.
    ros_distro: message definitions and type hashes of this distribution.
    type_hash_mode: ``rihs01`` (Iron and later) or ``not_supported`` (Humble).
    odom_frame_id: an Odometry whose ``header.frame_id`` differs is refused
        (``""``: any).
    base_frame_id: the same for its ``child_frame_id``; also the frame the
        Twist out is expressed in.
    laser_frame_id: a scan whose frame differs is refused (``""``: any).
    max_command_age_s: a stack command stamped earlier (or later) than this
        is stale: refused, not forwarded.
    max_odometry_lag_s: a scan and an odometry further apart than this in
        stamp are not paired (the pair would lie about the pose); a scan with
        no odometry this close waits for the next one.
    ros_mode: the ROS-side Zenoh session's mode: ``client`` (of the router at
        ``ros_connect``) or ``peer`` (connects there and listens at ``ros_listen``).
    ros_connect: the ROS side's Zenoh router: rmw_zenohd, or zenoh-bridge-ros2dds
        (``tcp/127.0.0.1:7447`` by default: the bridge runs on the robot).
    ros_listen: where a ``peer`` ROS-side session listens (none by default); a
        client listens nowhere.
    """

    key_convention: str = "rmw_zenoh"
    domain_id: int = 0
    namespace: str = ""
    scan_topic: str = "scan"
    odom_topic: str = "odom"
    cmd_vel_topic: str = "cmd_vel"
    goal_topic: str = "goal_pose"
    ros_distro: str = "jazzy"
    type_hash_mode: str = "rihs01"
    odom_frame_id: str = "odom"
    base_frame_id: str = "base_link"
    laser_frame_id: str = ""
    max_command_age_s: float = 0.5
    max_odometry_lag_s: float = 0.5
    ros_mode: str = "client"
    ros_connect: tuple[str, ...] = DEFAULT_ROS_CONNECT
    ros_listen: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.key_convention not in KEY_CONVENTIONS:
            raise ValueError(
                f"key_convention must be one of {', '.join(KEY_CONVENTIONS)}, "
                f"got {self.key_convention!r}"
            )
        if not isinstance(self.domain_id, int) or not 0 <= self.domain_id <= _MAX_DOMAIN_ID:
            raise ValueError(f"domain_id must be an integer in [0, 232], got {self.domain_id!r}")
        _check_name("namespace", self.namespace, empty_ok=True)
        for field in ("scan_topic", "odom_topic", "cmd_vel_topic", "goal_topic"):
            _check_name(field, getattr(self, field), empty_ok=False)
        if self.ros_distro not in ROS_DISTROS:
            raise ValueError(
                f"ros_distro must be one of {', '.join(ROS_DISTROS)}, got {self.ros_distro!r}"
            )
        if self.type_hash_mode not in TYPE_HASH_MODES:
            raise ValueError(
                f"type_hash_mode must be one of {', '.join(TYPE_HASH_MODES)}, "
                f"got {self.type_hash_mode!r}"
            )
        if not self.base_frame_id:
            raise ValueError("base_frame_id must name the robot's body frame, e.g. 'base_link'")
        for field in ("max_command_age_s", "max_odometry_lag_s"):
            value = getattr(self, field)
            if not (isinstance(value, int | float) and math.isfinite(value) and 0 < value <= 60):
                raise ValueError(f"{field} must be in (0, 60] s, got {value!r}")
        _check_ros_session(self.ros_mode, self.ros_connect, self.ros_listen)


def _check_ros_session(mode: str, connect: tuple[str, ...], listen: tuple[str, ...]) -> None:
    if mode not in ROS_MODES:
        raise ValueError(f"ros_mode must be one of {', '.join(ROS_MODES)}, got {mode!r}")
    for field, endpoints in (("ros_connect", connect), ("ros_listen", listen)):
        if not isinstance(endpoints, tuple):  # a TOML string instead of a list
            raise ValueError(f"{field} must be a list of endpoints, got {endpoints!r}")
        for endpoint in endpoints:
            try:
                ZenohOptions(connect=(endpoint,))
            except ValueError:
                raise ValueError(
                    f"{field}: {endpoint!r} is not an endpoint like tcp/127.0.0.1:7447"
                ) from None
    if mode == "client" and not connect:
        raise ValueError(
            "ros_connect must name the ROS side's Zenoh router (rmw_zenohd or "
            'zenoh-bridge-ros2dds), e.g. ["tcp/127.0.0.1:7447"]'
        )
    if mode == "client" and listen:
        raise ValueError(
            f'ros_listen {list(listen)}: a client listens nowhere (ros_mode = "peer" does)'
        )
    if not connect and not listen:
        raise ValueError('ros_mode = "peer" needs ros_connect or ros_listen (scouting is off)')


def ros_zenoh_options(config: BridgeConfig) -> ZenohOptions:
    """The ROS-side session of ``config``: plain Zenoh (no pvonav credentials), multicast
    scouting off, the endpoints of ``ros_connect`` and ``ros_listen`` only."""
    return ZenohOptions(mode=config.ros_mode, connect=config.ros_connect, listen=config.ros_listen)


@dataclass(frozen=True, slots=True, kw_only=True)
class RosKeys:
    """The ROS-side key expressions of one configuration.

    Attributes:
        scan, odometry, goal: what the bridge subscribes to (``*`` in the hash
            chunk for rmw_zenoh, so a wrong hash is heard and refused).
        cmd_vel: the concrete key the Twist goes out on.
        scan_hash, odometry_hash, goal_hash: the type hash an rmw_zenoh key must
            carry (``None`` for ros2dds: its keys carry none).
    """

    scan: str
    odometry: str
    cmd_vel: str
    goal: str
    scan_hash: str | None
    odometry_hash: str | None
    goal_hash: str | None


def _topic(config: BridgeConfig, topic: str) -> str:
    parts = [p.strip("/") for p in (config.namespace, topic) if p.strip("/")]
    return "/".join(parts)


def ros_keys(config: BridgeConfig) -> RosKeys:
    """The ROS-side keys of ``config`` (module doc)."""
    scan = _topic(config, config.scan_topic)
    odometry = _topic(config, config.odom_topic)
    cmd_vel = _topic(config, config.cmd_vel_topic)
    goal = _topic(config, config.goal_topic)
    if config.key_convention == "ros2dds":
        return RosKeys(
            scan=scan,
            odometry=odometry,
            cmd_vel=cmd_vel,
            goal=goal,
            scan_hash=None,
            odometry_hash=None,
            goal_hash=None,
        )
    codec = RosCodec(config.ros_distro)

    def hash_of(ros_type: str) -> str:
        if config.type_hash_mode == "not_supported":
            return TYPE_HASH_NOT_SUPPORTED
        return codec.type_hash(ros_type)

    def key(topic: str, ros_type: str, type_hash: str) -> str:
        return f"{config.domain_id}/{topic}/{dds_type_name(ros_type)}/{type_hash}"

    return RosKeys(
        scan=key(scan, LASER_SCAN, "*"),
        odometry=key(odometry, ODOMETRY, "*"),
        cmd_vel=key(cmd_vel, TWIST, hash_of(TWIST)),
        goal=key(goal, POSE_STAMPED, "*"),
        scan_hash=hash_of(LASER_SCAN),
        odometry_hash=hash_of(ODOMETRY),
        goal_hash=hash_of(POSE_STAMPED),
    )
