"""Pure conversions from pvonav messages to Foxglove schema messages (``foxglove.messages``).

Frames: everything world-side is in the odometry frame ``"odom"`` (the
stack's world frame, see :mod:`shared.messages`), so a Foxglove 3D panel
needs no transform tree: the laser scan carries the robot's pose from the
latest odometry as its origin. Maps over velocities (the viewer's collision
map) live in velocity space, frame :data:`VELOCITY_FRAME`, where one metre
stands for one m/s (``x`` = ``vx``, ``y`` = ``vy``).

Grid layout (``foxglove.Grid``): pvonav grids are indexed ``[ix, iy]`` (world
x first, see :mod:`shared.geometry`); a Foxglove grid is row-major with
columns along its pose's x and rows along its y, so the data is the
transpose, ``[iy, ix]``, and the pose is the world position of the corner of
cell ``(0, 0)`` (the cell's centre minus half a cell).

The channels these messages go out on, and the stateful conversion of a
stream (:class:`shared.viz.channels.Scene`), are in :mod:`shared.viz.channels`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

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
    GridMsg,
    NavStatus,
    Odometry,
    RouteMsg,
    SupervisorState,
    dequantise_velocity_pdf,
)
from shared.messages import LaserScan as PvoLaserScan

__all__ = [
    "BASE_FRAME",
    "GRID_CELL_DTYPE",
    "ODOM_FRAME",
    "VELOCITY_FRAME",
    "VelocityArrows",
    "frame_transform",
    "goal_marker",
    "grid_cells",
    "grid_corner_m",
    "laser_scan",
    "log_line",
    "occupancy_grid",
    "pose",
    "robot_pose",
    "route",
    "speed_color",
    "timestamp",
    "trajectory",
    "velocity_arrows",
    "velocity_scene",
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


def pose(x_m: float, y_m: float, *, z_m: float = 0.0, yaw_rad: float = 0.0) -> Pose:
    """A pose at ``(x_m, y_m, z_m)`` turned ``yaw_rad`` about z."""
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
        pose=pose(corner_x, corner_y),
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
                pose=pose(x_m, y_m, z_m=_ARROW_Z_M, yaw_rad=math.atan2(vy, vx)),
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
        pose=pose(x_m, y_m, yaw_rad=robot.yaw_rad),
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
        pose(x, y, yaw_rad=yaw)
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
        pose(x, y, yaw_rad=yaw)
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
                pose=pose(x_m, y_m, z_m=_ARROW_Z_M, yaw_rad=yaw_rad),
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
                pose=pose(x_m, y_m, z_m=0.01),
                size=Vector3(x=d, y=d, z=0.02),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_GOAL_COLOR,
            )
        ],
        arrows=arrows,
        texts=[
            TextPrimitive(
                pose=pose(x_m, y_m, z_m=0.3),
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
