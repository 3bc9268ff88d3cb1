"""Pure conversions from pvonav messages to Foxglove schema messages (``foxglove.messages``).

Frames: everything world-side is in the odometry frame ``"odom"`` (the
stack's world frame, see :mod:`shared.messages`), so a Foxglove 3D panel
needs no transform tree: the laser scan carries the robot's pose from the
latest odometry as its origin. The collision-probability map lives in
velocity space, frame :data:`VELOCITY_FRAME`, where one metre stands for one
m/s (``x`` = ``vx``, ``y`` = ``vy``).

Channels (:data:`CHANNELS`): one table of every Foxglove topic, its schema
and its encoding, from which the viewer's WebSocket channels and the
recorder's MCAP channels are both made. Protobuf topics carry the SDK's
well-known schemas (``foxglove.Grid``, ``foxglove.LaserScan``, ...: schema
encoding ``protobuf``, a ``FileDescriptorSet``); the flat messages
(supervisor state, proposal, navigation status) are JSON with a JSON Schema.
:class:`Scene` turns a stream of pvonav messages into :class:`Out` messages
for those channels: the viewer and ``pvonav record`` run the same one.

Grid layout (``foxglove.Grid``): pvonav grids are indexed ``[ix, iy]`` (world
x first, see :mod:`shared.geometry`); a Foxglove grid is row-major with
columns along its pose's x and rows along its y, so the data is the
transpose, ``[iy, ix]``, and the pose is the world position of the corner of
cell ``(0, 0)`` (the cell's centre minus half a cell).

:class:`ProtoFields` reads the protobuf wire form of what these functions
build (the SDK's messages expose no getters), for checks and tests without a
protobuf dependency.
"""

from __future__ import annotations

import json
import math
import struct
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CylinderPrimitive,
    FrameTransform,
    Grid,
    LaserScan,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Pose,
    PoseInFrame,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from shared.geometry import GridGeometry
from shared.messages import (
    Goal,
    GridMsg,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
    dequantise_velocity_pdf,
)
from shared.messages import LaserScan as PvoLaserScan

if TYPE_CHECKING:
    from shared.scenario import Scenario

__all__ = [
    "CHANNELS",
    "ODOM_FRAME",
    "TOPICS",
    "VELOCITY_FRAME",
    "Channel",
    "CollisionMap",
    "Out",
    "ProtoFields",
    "Scene",
    "VelocityArrows",
    "VelocityWindow",
    "collision_map",
    "collision_map_grid",
    "frame_transform",
    "goal_marker",
    "grid_cells",
    "json_schema_of",
    "laser_scan",
    "log_line",
    "message_json",
    "occupancy_grid",
    "robot_pose",
    "route",
    "speed_color",
    "timestamp",
    "trajectory",
    "velocity_arrows",
    "velocity_scene",
    "velocity_window",
]

ODOM_FRAME = "odom"
VELOCITY_FRAME = "pvo_velocity"

BASE_FRAME = "base_link"

# One Foxglove grid cell: P(Occ) then the cluster label (-1 free, 0 unknown, 1..K, K+1 robot).
GRID_CELL_DTYPE = np.dtype([("occupancy", "<f4"), ("label", "<i2")])
_F32 = PackedElementFieldNumericType.Float32
_I16 = PackedElementFieldNumericType.Int16
_ARROW_Z_M = 0.05  # above the grid, so arrows are not hidden in it
_SHAFT_FRACTION = 0.7
_SHAFT_DIAMETER_M = 0.02
_HEAD_DIAMETER_M = 0.05


def timestamp(stamp_ns: int) -> Timestamp:
    """A Foxglove timestamp of a pvonav ``stamp_ns``."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return Timestamp(sec, nsec)


def _yaw_quaternion(yaw_rad: float) -> Quaternion:
    half = 0.5 * yaw_rad
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def _pose(x_m: float, y_m: float, *, z_m: float = 0.0, yaw_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=_yaw_quaternion(yaw_rad))


# --- the occupancy grid ------------------------------------------------------------


def grid_cells(msg: GridMsg) -> npt.NDArray[np.void]:
    """The grid's cells in Foxglove's row-major order: ``[Y, X]`` of :data:`GRID_CELL_DTYPE`.

    ``cells[iy, ix]`` holds ``occupancy[ix, iy]`` and ``labels[ix, iy]``.
    """
    nx, ny = msg.geometry.size_cells
    cells = np.empty((ny, nx), dtype=GRID_CELL_DTYPE)
    cells["occupancy"] = msg.occupancy.T
    cells["label"] = msg.labels.T
    return cells


def grid_corner_m(geometry: GridGeometry, *, origin_cell: tuple[int, int]) -> tuple[float, float]:
    """World position of the outer corner of cell ``(0, 0)``."""
    centre = geometry.index_to_world(np.zeros(2, dtype=np.int64), origin_cell=origin_cell)
    half = 0.5 * geometry.cell_size_m
    return float(centre[0]) - half, float(centre[1]) - half


def occupancy_grid(msg: GridMsg) -> Grid:
    """``foxglove.Grid`` of P(Occ) (float32, offset 0) and the label (int16, offset 4)."""
    geometry = msg.geometry
    nx, _ny = geometry.size_cells
    corner_x, corner_y = grid_corner_m(geometry, origin_cell=msg.origin_cell)
    q = geometry.cell_size_m
    return Grid(
        timestamp=timestamp(msg.stamp_ns),
        frame_id=ODOM_FRAME,
        pose=_pose(corner_x, corner_y),
        column_count=nx,
        cell_size=Vector2(x=q, y=q),
        row_stride=nx * GRID_CELL_DTYPE.itemsize,
        cell_stride=GRID_CELL_DTYPE.itemsize,
        fields=[
            PackedElementField(name="occupancy", offset=0, type=_F32),
            PackedElementField(name="label", offset=4, type=_I16),
        ],
        data=grid_cells(msg).tobytes(),
    )


# --- the velocity field ----------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class VelocityArrows:
    """Mean velocity of the occupied cells shown (a subsample of them).

    Attributes:
        index: ``(ndarray[M, 2], int64)`` grid indices ``(ix, iy)``.
        position_m: ``(ndarray[M, 2], float64)`` cell centres, odometry frame.
        velocity_mps: ``(ndarray[M, 2], float64)`` mean of each cell's velocity
            histogram, odometry frame.
        max_speed_mps: the speed that gets the last colour (``V`` cells per step).
        step_s: the grid's time step (an arrow is one step's displacement).
    """

    index: npt.NDArray[np.int64]
    position_m: npt.NDArray[np.float64]
    velocity_mps: npt.NDArray[np.float64]
    max_speed_mps: float
    step_s: float

    @property
    def speed_mps(self) -> npt.NDArray[np.float64]:
        speed: npt.NDArray[np.float64] = np.hypot(self.velocity_mps[:, 0], self.velocity_mps[:, 1])
        return speed


def velocity_arrows(
    msg: GridMsg,
    *,
    stride_cells: int = 2,
    occupied_threshold: float = 0.5,
    max_arrows: int = 2000,
) -> VelocityArrows:
    """Mean velocity per occupied cell, on every ``stride_cells``-th world cell per axis.

    A cell is shown when ``P(Occ) >= occupied_threshold`` and it is neither
    free nor the robot's (labels ``-1`` and ``K + 1``). The subsample is taken
    on world cell indices, so the arrows stay on the same cells as the grid
    moves with the robot. At most ``max_arrows`` (in grid order).
    """
    if stride_cells < 1:
        raise ValueError(f"stride_cells must be >= 1, got {stride_cells}")
    if max_arrows < 0:
        raise ValueError(f"max_arrows must be >= 0, got {max_arrows}")
    geometry = msg.geometry
    cx, cy = geometry.center_index
    ox, oy = msg.origin_cell
    nx, ny = geometry.size_cells
    world_ix = np.arange(nx, dtype=np.int64) - cx + ox  # [X]
    world_iy = np.arange(ny, dtype=np.int64) - cy + oy  # [Y]
    on_stride = (world_ix % stride_cells == 0)[:, None] & (world_iy % stride_cells == 0)[None, :]
    labels = msg.labels
    shown = (
        on_stride
        & (msg.occupancy >= occupied_threshold)
        & (labels != -1)
        & (labels != msg.num_objects + 1)
    )  # [X, Y]
    ix, iy = np.nonzero(shown)
    ix, iy = ix[:max_arrows], iy[:max_arrows]
    index = np.stack([ix, iy], axis=1).astype(np.int64)  # [M, 2]
    code = msg.velocity_pdf_code[:, ix, iy]  # [N, M]
    pdf = dequantise_velocity_pdf(code[:, :, None])[:, :, 0].astype(np.float64)  # [N, M]
    bins = geometry.velocity_bins().astype(np.float64)  # [N, 2]
    mean_cells_per_step = pdf.T @ bins  # [M, 2]
    scale = geometry.cell_size_m / geometry.step_s
    return VelocityArrows(
        index=index,
        position_m=geometry.index_to_world(index, origin_cell=msg.origin_cell),
        velocity_mps=mean_cells_per_step * scale,
        max_speed_mps=max(geometry.max_velocity_cells_per_step, 1) * scale,
        step_s=geometry.step_s,
    )


def speed_color(speed_mps: float, *, max_speed_mps: float) -> tuple[float, float, float]:
    """``(r, g, b)`` of a speed: blue at rest, green at half ``max_speed_mps``, red at it."""
    t = min(max(speed_mps / max_speed_mps, 0.0), 1.0) if max_speed_mps > 0.0 else 0.0
    return t, 1.0 - abs(2.0 * t - 1.0), 1.0 - t


def velocity_scene(arrows: VelocityArrows, *, stamp_ns: int) -> SceneUpdate:
    """One scene entity ``"velocity_field"`` of arrows, each one step's displacement long.

    Entity id is constant: each update replaces the previous field.
    """
    primitives = []
    for (x_m, y_m), (vx, vy), speed in zip(
        arrows.position_m.tolist(),
        arrows.velocity_mps.tolist(),
        arrows.speed_mps.tolist(),
        strict=True,
    ):
        length_m = speed * arrows.step_s
        r, g, b = speed_color(speed, max_speed_mps=arrows.max_speed_mps)
        primitives.append(
            ArrowPrimitive(
                pose=_pose(x_m, y_m, z_m=_ARROW_Z_M, yaw_rad=math.atan2(vy, vx)),
                shaft_length=_SHAFT_FRACTION * length_m,
                shaft_diameter=_SHAFT_DIAMETER_M,
                head_length=(1.0 - _SHAFT_FRACTION) * length_m,
                head_diameter=_HEAD_DIAMETER_M,
                color=Color(r=r, g=g, b=b, a=1.0),
            )
        )
    entity = SceneEntity(
        timestamp=timestamp(stamp_ns),
        frame_id=ODOM_FRAME,
        id="velocity_field",
        arrows=primitives,
    )
    return SceneUpdate(entities=[entity])


# --- the laser scan, the trajectory and the route ------------------------------------------


def laser_scan(scan: PvoLaserScan, *, robot: Odometry) -> LaserScan:
    """``foxglove.LaserScan`` in the odometry frame, from the robot's pose.

    Ranges ROS would discard (``+inf``, outside ``[range_min_m, range_max_m]``)
    become NaN, which Foxglove does not draw.
    """
    ranges = scan.ranges_m.astype(np.float64)
    valid = np.isfinite(ranges) & (ranges >= scan.range_min_m) & (ranges <= scan.range_max_m)
    ranges = np.where(valid, ranges, np.nan)
    x_m, y_m, _z = robot.position_m
    return LaserScan(
        timestamp=timestamp(scan.stamp_ns),
        frame_id=ODOM_FRAME,
        pose=_pose(x_m, y_m, yaw_rad=robot.yaw_rad),
        start_angle=scan.angle_min_rad,
        end_angle=scan.angle_max_rad,
        ranges=ranges.tolist(),
        intensities=scan.intensities.astype(np.float64).tolist(),
    )


def trajectory(
    positions_m: npt.NDArray[np.float64], *, yaws_rad: npt.NDArray[np.float64], stamp_ns: int
) -> PosesInFrame:
    """The robot's path so far: ``positions_m (ndarray[P, 2])``, ``yaws_rad (ndarray[P])``."""
    poses = [
        _pose(x, y, yaw_rad=yaw)
        for (x, y), yaw in zip(positions_m.tolist(), yaws_rad.tolist(), strict=True)
    ]
    return PosesInFrame(timestamp=timestamp(stamp_ns), frame_id=ODOM_FRAME, poses=poses)


def route(msg: RouteMsg) -> PosesInFrame:
    """The planner's route as the trajectory is drawn: one pose per point, in the
    route's frame (the odometry frame), each facing the next point (the last one the
    way the last leg goes). No route (``P = 0``): no poses, which clears the drawing.
    """
    points = msg.points_m  # [P, 2]
    legs = np.diff(points, axis=0)  # [P - 1, 2]
    yaws_rad = np.arctan2(legs[:, 1], legs[:, 0])  # [P - 1]
    if yaws_rad.size:
        yaws_rad = np.append(yaws_rad, yaws_rad[-1])  # [P]
    poses = [
        _pose(x, y, yaw_rad=yaw)
        for (x, y), yaw in zip(points.tolist(), yaws_rad.tolist(), strict=True)
    ]
    return PosesInFrame(timestamp=timestamp(msg.stamp_ns), frame_id=msg.frame_id, poses=poses)


# --- the robot's pose, the goal and log lines ------------------------------------------------


def robot_pose(msg: Odometry) -> PoseInFrame:
    """The robot's pose from its odometry, in the odometry frame."""
    x, y, z = msg.position_m
    qx, qy, qz, qw = msg.orientation_xyzw
    return PoseInFrame(
        timestamp=timestamp(msg.stamp_ns),
        frame_id=ODOM_FRAME,
        pose=Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
    )


def frame_transform(msg: Odometry) -> FrameTransform:
    """``odom -> base_link`` (the odometry's child frame): a 3D panel can follow the robot."""
    x, y, z = msg.position_m
    qx, qy, qz, qw = msg.orientation_xyzw
    return FrameTransform(
        timestamp=timestamp(msg.stamp_ns),
        parent_frame_id=ODOM_FRAME,
        child_frame_id=msg.child_frame_id or BASE_FRAME,
        translation=Vector3(x=x, y=y, z=z),
        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
    )


_GOAL_RADIUS_M = 0.25
_GOAL_COLOR = Color(r=0.1, g=0.8, b=0.2, a=0.6)


def goal_marker(
    position_m: tuple[float, float], *, yaw_rad: float | None, stamp_ns: int
) -> SceneUpdate:
    """One scene entity ``"goal"``: a disc at the goal, an arrow along ``yaw_rad`` if given.

    The goal's ``frame_id`` (``odom`` or ``map``) names the odometry frame either way
    (:class:`shared.messages.Goal`), so the marker is drawn there. The entity id is
    constant: a new goal replaces the old one.
    """
    x_m, y_m = position_m
    d = 2.0 * _GOAL_RADIUS_M
    arrows = []
    if yaw_rad is not None:
        arrows.append(
            ArrowPrimitive(
                pose=_pose(x_m, y_m, z_m=_ARROW_Z_M, yaw_rad=yaw_rad),
                shaft_length=_SHAFT_FRACTION * d,
                shaft_diameter=_SHAFT_DIAMETER_M,
                head_length=(1.0 - _SHAFT_FRACTION) * d,
                head_diameter=2 * _HEAD_DIAMETER_M,
                color=Color(r=0.0, g=0.5, b=0.0, a=1.0),
            )
        )
    entity = SceneEntity(
        timestamp=timestamp(stamp_ns),
        frame_id=ODOM_FRAME,
        id="goal",
        cylinders=[
            CylinderPrimitive(
                pose=_pose(x_m, y_m, z_m=0.01),
                size=Vector3(x=d, y=d, z=0.02),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_GOAL_COLOR,
            )
        ],
        arrows=arrows,
        texts=[
            TextPrimitive(
                pose=_pose(x_m, y_m, z_m=0.3),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                text="goal",
            )
        ],
    )
    return SceneUpdate(entities=[entity])


_NAV_LEVELS: Mapping[str, LogLevel] = {
    "idle": LogLevel.Info,
    "moving": LogLevel.Info,
    "arrived": LogLevel.Info,
    "stalled": LogLevel.Warning,
    "blocked": LogLevel.Error,
}
_SUPERVISOR_LEVELS: Mapping[str, LogLevel] = {
    "waiting": LogLevel.Info,
    "running": LogLevel.Info,
    "braking": LogLevel.Warning,
    "stopped": LogLevel.Warning,
    "estop": LogLevel.Error,
}


def log_line(msg: NavStatus | SupervisorState) -> Log:
    """A ``foxglove.Log`` line for a navigation or supervisor state (shown on each change)."""
    if isinstance(msg, NavStatus):
        gx, gy = msg.goal_m
        left = f"{msg.remaining_m:.1f} m left" if math.isfinite(msg.remaining_m) else "no grid yet"
        text = f"nav {msg.state}: {msg.reason or '-'} (goal ({gx:.2f}, {gy:.2f}), {left})"
        return Log(
            timestamp=timestamp(msg.stamp_ns),
            level=_NAV_LEVELS.get(msg.state, LogLevel.Unknown),
            message=text,
            name="pvo_planner",
        )
    return Log(
        timestamp=timestamp(msg.stamp_ns),
        level=_SUPERVISOR_LEVELS.get(msg.state, LogLevel.Unknown),
        message=f"supervisor {msg.state}: {msg.reason or '-'}",
        name="supervisor",
    )


# --- the collision-probability map over velocities ---------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class VelocityWindow:
    """The box of integer robot velocities (cells per step) a map covers, both ends in."""

    min_cells_per_step: tuple[int, int]
    max_cells_per_step: tuple[int, int]
    horizon_steps: int
    robot_radius_cells: float

    def __post_init__(self) -> None:
        for axis in (0, 1):
            if self.min_cells_per_step[axis] > self.max_cells_per_step[axis]:
                raise ValueError(
                    f"VelocityWindow: min {self.min_cells_per_step} above max "
                    f"{self.max_cells_per_step} on axis {axis}"
                )
        if self.horizon_steps < 1:
            raise ValueError(f"VelocityWindow.horizon_steps must be >= 1, got {self.horizon_steps}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(columns, rows)``: velocities along vx, along vy."""
        return (
            self.max_cells_per_step[0] - self.min_cells_per_step[0] + 1,
            self.max_cells_per_step[1] - self.min_cells_per_step[1] + 1,
        )

    def velocities(self) -> npt.NDArray[np.int64]:
        """``(ndarray[R, 2], int64)`` every velocity, vy major (Foxglove's row order)."""
        vx = np.arange(self.min_cells_per_step[0], self.max_cells_per_step[0] + 1)
        vy = np.arange(self.min_cells_per_step[1], self.max_cells_per_step[1] + 1)
        gy, gx = np.meshgrid(vy, vx, indexing="ij")  # [rows, columns]
        return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.int64)


def velocity_window(scenario: Scenario) -> VelocityWindow:
    """The scenario's whole velocity window, with the planner's horizon and radius.

    The radius is the planner's (``services/pvo_planner/planner.py``): robot
    radius plus footprint margin, in cells.
    """
    limits = scenario.velocity_limits_cells_per_step()
    return VelocityWindow(
        min_cells_per_step=limits.min_cells_per_step,
        max_cells_per_step=limits.max_cells_per_step,
        horizon_steps=scenario.planner.horizon_steps,
        robot_radius_cells=(scenario.robot.radius_m + scenario.planner.footprint_margin_m)
        / scenario.geometry.cell_size_m,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CollisionMap:
    """``P_{0:T}`` over a velocity window, from one grid.

    Attributes:
        window: the velocities.
        p_collision: ``(ndarray[rows, columns], float32)``, ``[j, i]`` for
            ``vx = min_x + i``, ``vy = min_y + j``.
        velocity_unit_mps: one cell per step in m/s.
        stamp_ns: the grid's.
    """

    window: VelocityWindow
    p_collision: npt.NDArray[np.float32]
    velocity_unit_mps: float
    stamp_ns: int


def collision_map(msg: GridMsg, *, window: VelocityWindow) -> CollisionMap:
    """``P_{0:T}`` of every velocity of ``window`` (eqs. (5)-(9)) on the grid of ``msg``."""
    import torch  # noqa: PLC0415  # ~2 s to import: only when a map is asked for

    from services.pvo_planner.pvo import collision_probability  # noqa: PLC0415

    grid = msg.to_grid()
    cumulative = collision_probability(
        grid.occupancy,
        grid.velocity_pdf,
        grid.labels,
        num_objects=grid.num_objects,
        geometry=grid.geometry,
        robot_velocities=torch.from_numpy(window.velocities()),
        horizon_steps=window.horizon_steps,
        robot_radius_cells=window.robot_radius_cells,
    )  # [R, T]
    columns, rows = window.shape
    p = cumulative[:, -1].numpy().astype(np.float32).reshape(rows, columns)
    geometry = msg.geometry
    return CollisionMap(
        window=window,
        p_collision=p,
        velocity_unit_mps=geometry.cell_size_m / geometry.step_s,
        stamp_ns=msg.stamp_ns,
    )


def collision_map_grid(cmap: CollisionMap) -> Grid:
    """``foxglove.Grid`` (one float32 field ``p_collision``) in :data:`VELOCITY_FRAME`."""
    unit = cmap.velocity_unit_mps
    columns, _rows = cmap.window.shape
    lo_x, lo_y = cmap.window.min_cells_per_step
    return Grid(
        timestamp=timestamp(cmap.stamp_ns),
        frame_id=VELOCITY_FRAME,
        pose=_pose((lo_x - 0.5) * unit, (lo_y - 0.5) * unit),
        column_count=columns,
        cell_size=Vector2(x=unit, y=unit),
        row_stride=4 * columns,
        cell_stride=4,
        fields=[PackedElementField(name="p_collision", offset=0, type=_F32)],
        data=np.ascontiguousarray(cmap.p_collision, dtype="<f4").tobytes(),
    )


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
# the trajectory and the collision map: see services.launcher.recorder).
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


# --- reading the wire form back -------------------------------------------------------


class ProtoFields:
    """The fields of one protobuf message, by number, from its wire bytes.

    Values are kept raw (varints as int, everything else as bytes); the
    accessors read them as the schema's types. Absent fields read as proto3
    defaults.
    """

    def __init__(self, data: bytes) -> None:
        self.values: dict[int, list[int | bytes]] = {}
        pos = 0
        view = memoryview(data)
        while pos < len(view):
            key, pos = self._varint(view, pos)
            number, wire_type = key >> 3, key & 7
            value: int | bytes
            if wire_type == 0:
                value, pos = self._varint(view, pos)
            elif wire_type == 1:
                value, pos = bytes(view[pos : pos + 8]), pos + 8
            elif wire_type == 2:
                length, pos = self._varint(view, pos)
                value, pos = bytes(view[pos : pos + length]), pos + length
            elif wire_type == 5:
                value, pos = bytes(view[pos : pos + 4]), pos + 4
            else:
                raise ValueError(f"protobuf: unsupported wire type {wire_type} (field {number})")
            if pos > len(view):
                raise ValueError(f"protobuf: field {number} runs past the end")
            self.values.setdefault(number, []).append(value)

    @staticmethod
    def _varint(view: memoryview, pos: int) -> tuple[int, int]:
        result = shift = 0
        while True:
            if pos >= len(view):
                raise ValueError("protobuf: truncated varint")
            byte = view[pos]
            pos += 1
            result |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return result, pos
            shift += 7

    def _last(self, number: int) -> int | bytes | None:
        found = self.values.get(number)
        return found[-1] if found else None

    def varint(self, number: int) -> int:
        value = self._last(number)
        return value if isinstance(value, int) else 0

    def fixed32(self, number: int) -> int:
        value = self._last(number)
        return int(struct.unpack("<I", value)[0]) if isinstance(value, bytes) else 0

    def double(self, number: int) -> float:
        value = self._last(number)
        return float(struct.unpack("<d", value)[0]) if isinstance(value, bytes) else 0.0

    def string(self, number: int) -> str:
        return self.raw(number).decode("utf-8")

    def raw(self, number: int) -> bytes:
        value = self._last(number)
        return value if isinstance(value, bytes) else b""

    def message(self, number: int) -> ProtoFields:
        return ProtoFields(self.raw(number))

    def messages(self, number: int) -> list[ProtoFields]:
        return [ProtoFields(v) for v in self.values.get(number, []) if isinstance(v, bytes)]

    def packed_doubles(self, number: int) -> npt.NDArray[np.float64]:
        return np.frombuffer(b"".join(self.messages_raw(number)), dtype="<f8").astype(np.float64)

    def messages_raw(self, number: int) -> list[bytes]:
        return [v for v in self.values.get(number, []) if isinstance(v, bytes)]
