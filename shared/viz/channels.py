"""The Foxglove channels of a pvonav view, and the one conversion of a message stream to them.

Channels (:data:`CHANNELS`): one table of every Foxglove topic, its schema
and its encoding, from which the viewer's WebSocket channels and the
recorder's MCAP channels are both made. Protobuf topics carry the SDK's
well-known schemas (``foxglove.Grid``, ``foxglove.LaserScan``, ...: schema
encoding ``protobuf``, a ``FileDescriptorSet``); the flat messages
(supervisor state, proposal, navigation status) are JSON with a JSON Schema.
:class:`Scene` turns a stream of pvonav messages into :class:`Out` messages
for those channels: the viewer and ``pvonav record`` run the same one.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType

import numpy as np
from foxglove.messages import (
    FrameTransform,
    Grid,
    LaserScan,
    Log,
    PoseInFrame,
    PosesInFrame,
    SceneUpdate,
)

from shared.messages import (
    Goal,
    GridMsg,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
)
from shared.messages import LaserScan as PvoLaserScan
from shared.viz.convert import (
    frame_transform,
    goal_marker,
    laser_scan,
    log_line,
    occupancy_grid,
    robot_pose,
    route,
    trajectory,
    velocity_arrows,
    velocity_scene,
)

__all__ = [
    "CHANNELS",
    "JSON",
    "PROTOBUF",
    "TOPICS",
    "Channel",
    "FoxgloveMessage",
    "Out",
    "Scene",
    "json_schema_of",
    "message_json",
]

# --- JSON channels ---------------------------------------------------------------------


_JSON_TYPES = {"int": "integer", "float": "number", "str": "string", "bool": "boolean"}

JsonMessageType = type[SupervisorState] | type[Proposal] | type[NavStatus]


def json_schema_of(message_type: JsonMessageType) -> dict[str, object]:
    """A JSON schema of a flat message type: scalars, tuples as arrays, state names as strings.

    Numbers that are not finite (``NavStatus.remaining_m`` before the first grid)
    travel as ``null``: JSON has no infinity.
    """
    properties: dict[str, object] = {}
    for f in fields(message_type):
        annotation = str(f.type)  # a string: the module has `from __future__ import annotations`
        if annotation.startswith("tuple"):
            properties[f.name] = {"type": "array", "items": {"type": "number"}}
        else:
            properties[f.name] = {"type": _JSON_TYPES.get(annotation, "string")}
    return {"type": "object", "title": f"pvonav.{message_type.type_tag}", "properties": properties}


def _json_value(value: object) -> object:
    if isinstance(value, tuple):
        return [_json_value(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no infinity
    return value


def message_json(msg: SupervisorState | Proposal | NavStatus) -> dict[str, object]:
    """A flat message as a JSON object (tuples as lists, non-finite numbers as null)."""
    return {f.name: _json_value(getattr(msg, f.name)) for f in fields(msg)}


# --- the channels -------------------------------------------------------------------------

FoxgloveMessage = Grid | LaserScan | SceneUpdate | PosesInFrame | PoseInFrame | FrameTransform | Log
PROTOBUF = "protobuf"
JSON = "json"


@dataclass(frozen=True, slots=True, kw_only=True)
class Channel:
    """One Foxglove channel: topic, schema and message encoding (MCAP's and the WebSocket's).

    ``schema_encoding`` is ``"protobuf"`` (``schema_data`` a serialised
    ``FileDescriptorSet``, as the SDK's ``get_schema()`` gives it) or
    ``"jsonschema"``; ``message_encoding`` is ``"protobuf"`` or ``"json"``.
    """

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str


def _protobuf(topic: str, message_type: type[FoxgloveMessage]) -> Channel:
    schema = message_type.get_schema()
    return Channel(
        topic=topic,
        schema_name=schema.name,
        schema_encoding=schema.encoding,
        schema_data=bytes(schema.data),
        message_encoding=PROTOBUF,
    )


def _json(topic: str, message_type: JsonMessageType) -> Channel:
    schema = json_schema_of(message_type)
    return Channel(
        topic=topic,
        schema_name=str(schema["title"]),
        schema_encoding="jsonschema",
        schema_data=json.dumps(schema).encode(),
        message_encoding=JSON,
    )


# Every channel the viewer serves, by what it shows (``pvonav record`` writes all but
# the trajectory and the collision map, which the viewer alone makes).
CHANNELS: Mapping[str, Channel] = MappingProxyType(
    {
        "grid": _protobuf("/pvonav/grid", Grid),
        "velocity_field": _protobuf("/pvonav/velocity_field", SceneUpdate),
        "scan": _protobuf("/pvonav/scan", LaserScan),
        "pose": _protobuf("/pvonav/pose", PoseInFrame),
        "tf": _protobuf("/pvonav/tf", FrameTransform),
        "trajectory": _protobuf("/pvonav/trajectory", PosesInFrame),
        "route": _protobuf("/pvonav/route", PosesInFrame),
        "goal": _protobuf("/pvonav/goal", SceneUpdate),
        "collision_map": _protobuf("/pvonav/collision_map", Grid),
        "log": _protobuf("/pvonav/log", Log),
        "supervisor_state": _json("/pvonav/supervisor_state", SupervisorState),
        "proposal": _json("/pvonav/proposal", Proposal),
        "nav_status": _json("/pvonav/nav_status", NavStatus),
    }
)
# Topic of every channel, by name.
TOPICS: Mapping[str, str] = MappingProxyType({n: c.topic for n, c in CHANNELS.items()})


@dataclass(frozen=True, slots=True)
class Out:
    """One message for the channel ``CHANNELS[channel]``."""

    channel: str
    message: FoxgloveMessage | dict[str, object]

    @property
    def topic(self) -> str:
        return CHANNELS[self.channel].topic

    def payload(self) -> bytes:
        """The message's bytes in its channel's encoding (strict JSON: null, never NaN)."""
        if isinstance(self.message, dict):
            return json.dumps(self.message, allow_nan=False).encode()
        return self.message.encode()


class Scene:
    """A stream of pvonav messages as Foxglove messages: what the viewer serves and what
    ``pvonav record`` writes beside the pvonav channels (one conversion for both).

    Holds what a message alone does not say: the latest odometry (a scan is drawn
    at the robot's pose; none before the first odometry), the path so far, the last
    navigation and supervisor states (a :data:`CHANNELS` ``"log"`` line on each
    change) and the goal drawn (a new ``"goal"`` marker when a :class:`Goal` comes or
    the navigation status follows another goal: the scenario's own goal has no
    :class:`Goal` message).
    """

    def __init__(
        self,
        *,
        arrow_stride_cells: int = 2,
        max_trajectory_poses: int = 5000,
        trajectory_min_step_m: float = 0.01,
    ) -> None:
        if arrow_stride_cells < 1:
            raise ValueError(f"arrow_stride_cells must be >= 1, got {arrow_stride_cells}")
        if max_trajectory_poses < 2:
            raise ValueError(f"max_trajectory_poses must be >= 2, got {max_trajectory_poses}")
        self._arrow_stride_cells = arrow_stride_cells
        self._min_step_m = trajectory_min_step_m
        self._odometry: Odometry | None = None
        self._path: deque[tuple[float, float, float]] = deque(maxlen=max_trajectory_poses)
        self._path_changed = False
        self._nav_state: str | None = None
        self._supervisor_state: str | None = None
        self._goal_m: tuple[float, float] | None = None

    def convert(self, msg: Message) -> list[Out]:
        """The Foxglove messages of ``msg`` (none for types without a view)."""
        if isinstance(msg, Odometry):
            return self.odometry(msg)
        if isinstance(msg, PvoLaserScan):
            return self.scan(msg)
        if isinstance(msg, GridMsg):
            return self.grid(msg)
        if isinstance(msg, RouteMsg):
            return [Out("route", route(msg))]
        if isinstance(msg, Proposal):
            return [Out("proposal", message_json(msg))]
        if isinstance(msg, SupervisorState):
            return self.supervisor_state(msg)
        if isinstance(msg, NavStatus):
            return self.nav_status(msg)
        if isinstance(msg, Goal):
            return self.goal(msg)
        return []

    def odometry(self, msg: Odometry) -> list[Out]:
        """The pose and ``odom -> base_link``; the path grows by poses >= 1 cm apart."""
        self._odometry = msg
        x, y, _z = msg.position_m
        last = self._path[-1] if self._path else None
        if last is None or math.hypot(x - last[0], y - last[1]) >= self._min_step_m:
            self._path.append((x, y, msg.yaw_rad))
            self._path_changed = True
        return [Out("pose", robot_pose(msg)), Out("tf", frame_transform(msg))]

    def trajectory(self, *, stamp_ns: int) -> list[Out]:
        """The path so far, if it grew since the last call (the viewer's, at its rate)."""
        if not self._path_changed:
            return []
        self._path_changed = False
        path = np.asarray(self._path, dtype=np.float64)  # [P, 3]
        return [Out("trajectory", trajectory(path[:, :2], yaws_rad=path[:, 2], stamp_ns=stamp_ns))]

    def scan(self, msg: PvoLaserScan) -> list[Out]:
        if self._odometry is None:
            return []  # no pose to place it at yet
        return [Out("scan", laser_scan(msg, robot=self._odometry))]

    def grid(self, msg: GridMsg) -> list[Out]:
        arrows = velocity_arrows(msg, stride_cells=self._arrow_stride_cells)
        return [
            Out("grid", occupancy_grid(msg)),
            Out("velocity_field", velocity_scene(arrows, stamp_ns=msg.stamp_ns)),
        ]

    def supervisor_state(self, msg: SupervisorState) -> list[Out]:
        out = [Out("supervisor_state", message_json(msg))]
        if msg.state != self._supervisor_state:
            self._supervisor_state = msg.state
            out.append(Out("log", log_line(msg)))
        return out

    def nav_status(self, msg: NavStatus) -> list[Out]:
        out = [Out("nav_status", message_json(msg))]
        if msg.state != self._nav_state:
            self._nav_state = msg.state
            out.append(Out("log", log_line(msg)))
        if msg.goal_m != self._goal_m:
            self._goal_m = msg.goal_m
            out.append(Out("goal", goal_marker(msg.goal_m, yaw_rad=None, stamp_ns=msg.stamp_ns)))
        return out

    def goal(self, msg: Goal) -> list[Out]:
        self._goal_m = msg.position_m
        marker = goal_marker(msg.position_m, yaw_rad=msg.yaw_rad, stamp_ns=msg.stamp_ns)
        return [Out("goal", marker)]
