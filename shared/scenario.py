"""Scenarios: one TOML file describes a whole experiment, in SI units.

A scenario holds the world (bounds, static and moving obstacles), the robot
(footprint, start, velocity and acceleration limits), the goal, the range
sensor, the grid, the planner's parameters and the default input mode. The
shipped files live in ``deploy/scenarios/<name>.toml``; see
``deploy/scenarios/crossroad.toml`` for the full schema with comments.

Loading is all-or-nothing: :func:`parse_scenario` checks every field (type,
range, array length, enum value, unknown keys at every level, and the
relations between fields such as "the start lies inside the bounds") and
raises one :class:`ScenarioError` listing *all* the problems, one per line,
each naming the file, the dotted field, the value given and what is allowed::

    crossroad.toml: robot.radius_m = -1.0: must be > 0

Choices the schema leaves open, made here:

* ``start_time_s``, ``description``, the ``static_obstacles`` and
  ``moving_obstacles`` arrays, a static obstacle's ``name`` and ``yaw_rad``,
  a moving obstacle's ``start_jitter_m``, ``pauses_s`` and ``leave_at_end``,
  the robot's ``speed_max_mps``, and the planner's ``footprint_margin_m``,
  ``control_rule``, ``stall_timeout_s``, ``lookahead_m``,
  ``route_margin_m``, ``hidden_obstacle_radius_m`` and ``unknown_occupancy``
  are optional; every other field is required.
* A path obstacle moves from ``start_m`` through every point of
  ``waypoints_m`` in turn; ``speeds_mps[i]`` is the speed on the segment that
  ends at ``waypoints_m[i]`` and ``pauses_s[i]`` how long it waits there
  before going on, so the three arrays have the same length. Without
  ``pauses_s`` it never waits (stored as zeros).
* Moving obstacles' start points and waypoints, the robot's start and the goal
  must lie inside ``world.bounds_m``; static obstacles may reach past them.
  The one exception: the last waypoint of a path obstacle with
  ``leave_at_end = true`` may lie outside (that is how a crowd agent exits).
* No ``speed_max_mps`` means no limit on the speed's norm, stored as
  ``math.inf`` (and left out of :func:`scenario_to_dict`'s table).
* The acceleration is planned in whole cells per step squared, rounded down;
  an acceleration below one cell per step squared (``q / tau**2``, 2.5 m/s^2
  at q = 0.1 m, tau = 0.2 s) is refused rather than rounded up to more than
  the robot can do.
* Polygons are stored counter-clockwise whatever order the file gives.
* ``load_scenario("suite/head_on_corridor")``: a name with ``/`` but no
  ``.toml`` that is not an existing path resolves under ``deploy/scenarios/``.

Over 500 lines, knowingly: the scenario's tables, its reader and its writer change
together with every field. The reader (most of the lines) is the hand-written schema that
a declarative schema (one for messages, configs and scenarios) is to replace; the
tables and the writer split from it then.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Final, Literal, TypeAlias, cast

from shared.geometry import GridGeometry
from shared.resources import deploy_dir
from shared.toml_check import UNSET, Problems, Table, Unset, format_value

__all__ = [
    "CONTROL_RULES",
    "INPUT_MODES",
    "ROBOT_KINDS",
    "SCENARIO_DIR",
    "SCHEMA_VERSION",
    "BoxObstacle",
    "ControlRule",
    "DiffDriveSpec",
    "GoalSpec",
    "GridSpec",
    "InputMode",
    "InputSpec",
    "MovingObstacle",
    "PlannerSpec",
    "PolygonObstacle",
    "RobotKind",
    "RobotLimitsCells",
    "RobotSpec",
    "Scenario",
    "ScenarioError",
    "SensorSpec",
    "StaticObstacle",
    "WorldSpec",
    "diff_drive_robot_table",
    "load_scenario",
    "parse_scenario",
    "scenario_to_dict",
    "suite_scenarios",
    "with_overrides",
]

SCHEMA_VERSION: Final = 1
SCENARIO_DIR: Final = deploy_dir("scenarios")

InputMode: TypeAlias = Literal["perfect", "gaussian", "sensor"]
INPUT_MODES: Final[tuple[InputMode, ...]] = ("perfect", "gaussian", "sensor")

ControlRule: TypeAlias = Literal["pvonav", "paper"]
CONTROL_RULES: Final[tuple[ControlRule, ...]] = ("pvonav", "paper")
RobotKind: TypeAlias = Literal["holonomic", "diff_drive"]
ROBOT_KINDS: Final[tuple[RobotKind, ...]] = ("holonomic", "diff_drive")
DEFAULT_ANGULAR_SPEED_MAX_RADPS: Final = 2.0
"""A diff-drive robot made from a holonomic scenario (``with_overrides(robot_kind=...)``)
turns at most this fast."""
DEFAULT_ANGULAR_ACCEL_MAX_RADPS2: Final = 5.0
"""... and changes its turn rate at most this fast."""
# The scene suite: deploy/scenarios/suite/<name>.toml, loaded as "suite/<name>".
_SUITE: Final = "suite"

Vec2: TypeAlias = tuple[float, float]

# Limits from the project's brief: they keep kernels' memory and loops bounded.
_MAX_HORIZON_STEPS: Final = 20
_MAX_BEAMS: Final = 8192
_GRID_CELLS_RANGE: Final = (16, 1024)
_TWO_PI: Final = 2.0 * math.pi
# Unit conversions (m/s -> cells/step) are inexact in binary floating point:
# 2.5 m/s * 0.2 s / 0.1 m is 5.000000000000001 or 4.999999999999999. Snapping
# within this tolerance keeps a bound that is an integer on paper an integer.
_CELLS_TOLERANCE: Final = 1e-9


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message lists every problem, one per line.

    Attributes:
        problems: one line per problem, each ``"<file>: <field> = <value>: <what is allowed>"``.
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        super().__init__("\n".join(self.problems))


# --- the scenario's tables ---------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldSpec:
    """``[world]``: ``bounds_m = (xmin, ymin, xmax, ymax)``."""

    bounds_m: tuple[float, float, float, float]

    def contains(self, point_m: Vec2) -> bool:
        """Whether a point lies inside the bounds (edges included)."""
        xmin, ymin, xmax, ymax = self.bounds_m
        return xmin <= point_m[0] <= xmax and ymin <= point_m[1] <= ymax


@dataclass(frozen=True, slots=True, kw_only=True)
class BoxObstacle:
    """A static rectangle of ``size_m = (width along its x, height along its y)``,
    rotated by ``yaw_rad`` about ``center_m``."""

    name: str
    center_m: Vec2
    size_m: Vec2
    yaw_rad: float = 0.0

    def vertices_m(self) -> tuple[Vec2, ...]:
        """The four corners, counter-clockwise, in the world frame."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hw, hh = self.size_m[0] / 2.0, self.size_m[1] / 2.0
        corners = ((-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh))
        return tuple(
            (self.center_m[0] + c * x - s * y, self.center_m[1] + s * x + c * y) for x, y in corners
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class PolygonObstacle:
    """A static simple polygon; ``vertices_m`` counter-clockwise (normalised on load)."""

    name: str
    vertices_m: tuple[Vec2, ...]


StaticObstacle: TypeAlias = BoxObstacle | PolygonObstacle


@dataclass(frozen=True, slots=True, kw_only=True)
class MovingObstacle:
    """A disc or an axis-aligned box moving at constant velocity or along a path.

    Exactly one of the two motions is set: ``velocity_mps`` (constant velocity
    forever), or ``waypoints_m`` with ``speeds_mps`` and ``pauses_s``
    (``start_m`` then each waypoint in turn, ``speeds_mps[i]`` on the segment
    ending at ``waypoints_m[i]``, then a wait of ``pauses_s[i]`` there; the
    obstacle stops at the last waypoint). Before ``start_time_s`` the obstacle
    waits at its start, still an obstacle. ``start_jitter_m`` is the
    half-width of a seeded uniform shift of the start along the direction of
    motion (the world draws it). With ``leave_at_end`` the obstacle is
    removed from the world: a path obstacle once it has reached its last
    waypoint (after its last pause), a constant-velocity one once its whole
    shape is outside ``world.bounds_m`` for good.
    """

    name: str
    shape: Literal["disc", "box"]
    radius_m: float | None
    size_m: Vec2 | None
    start_time_s: float
    start_m: Vec2
    velocity_mps: Vec2 | None
    waypoints_m: tuple[Vec2, ...] = ()
    speeds_mps: tuple[float, ...] = ()
    pauses_s: tuple[float, ...] = ()
    start_jitter_m: float = 0.0
    leave_at_end: bool = False

    @property
    def follows_path(self) -> bool:
        return self.velocity_mps is None


@dataclass(frozen=True, slots=True, kw_only=True)
class DiffDriveSpec:
    """A differential-drive base's limits (``[robot]`` with ``kind = "diff_drive"``).

    The robot moves along its heading at ``v`` and turns at ``omega``: a unicycle.

    Attributes:
        linear_speed_min_mps: slowest forward speed, <= 0 (negative: it may back up).
        linear_speed_max_mps: fastest forward speed.
        linear_accel_max_mps2: largest change of ``v`` per second, speeding up or braking.
        angular_speed_max_radps: largest ``|omega|``.
        angular_accel_max_radps2: largest change of ``omega`` per second.
    """

    linear_speed_min_mps: float
    linear_speed_max_mps: float
    linear_accel_max_mps2: float
    angular_speed_max_radps: float
    angular_accel_max_radps2: float


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotSpec:
    """``[robot]``: a disc, holonomic (the default) or differential-drive.

    A holonomic robot has per-axis velocity and acceleration limits in the world
    frame and never turns; ``speed_max_mps`` limits the speed's norm beside the
    per-axis bounds (``math.inf``, the file leaving it out, means no such limit).

    A differential-drive robot (``kind = "diff_drive"``, limits in
    ``diff_drive``) starts with heading ``start_yaw_rad``; its start velocity
    must lie along that heading. Its per-axis fields are derived, not given:
    ``+-linear_speed_max_mps`` on each axis, ``linear_accel_max_mps2`` on each axis
    and ``speed_max_mps = linear_speed_max_mps``, which bound what it can do in
    the world frame (the route's margins and the grid's reach use them).
    """

    radius_m: float
    start_m: Vec2
    start_velocity_mps: Vec2
    velocity_min_mps: Vec2
    velocity_max_mps: Vec2
    accel_max_mps2: Vec2
    speed_max_mps: float = math.inf
    kind: RobotKind = "holonomic"
    start_yaw_rad: float = 0.0
    diff_drive: DiffDriveSpec | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class GoalSpec:
    """``[goal]``: reached when the robot's centre is within ``tolerance_m``."""

    position_m: Vec2
    tolerance_m: float


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorSpec:
    """``[sensor]``: a laser range finder on the robot's centre."""

    range_m: float
    fov_rad: float
    beams: int
    range_noise_std_m: float


@dataclass(frozen=True, slots=True, kw_only=True)
class GridSpec:
    """``[grid]``: the robot-centric grid (the time step comes from ``[planner]``)."""

    size_cells: tuple[int, int]
    cell_size_m: float
    max_velocity_cells_per_step: int

    def geometry(self, *, step_s: float) -> GridGeometry:
        return GridGeometry(
            size_cells=self.size_cells,
            cell_size_m=self.cell_size_m,
            step_s=step_s,
            max_velocity_cells_per_step=self.max_velocity_cells_per_step,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class PlannerSpec:
    """``[planner]``: ``step_s`` is tau, ``horizon_steps`` T_pred (the paper's control rule).

    Attributes:
        control_rule: which control rule the planner applies: ``"pvonav"``
            (this project's) or ``"paper"`` (the paper's, as published).
        stall_timeout_s: no progress along the route for this long is a stall.
        lookahead_m: distance along the global route of the point aimed at.
        route_margin_m: extra inflation of static obstacles for the global
            route, beyond the robot's radius.
        hidden_obstacle_radius_m: pvonav's rule: the smallest obstacle that may
            hide in unknown space; unknown cells no such disc could cover (thin
            slivers of shadow) take no part. 0 keeps them all.
        unknown_occupancy: pvonav's rule: the occupancy the PVO gives unknown
            space where the filter holds its prior 0.5 (other values are mapped
            piecewise linearly, 0 and 1 kept). 0.5 keeps the filter's values.
    """

    step_s: float
    horizon_steps: int
    p_safe: float
    footprint_margin_m: float
    control_rule: ControlRule = "pvonav"
    stall_timeout_s: float = 5.0
    lookahead_m: float = 1.0
    route_margin_m: float = 0.1
    hidden_obstacle_radius_m: float = 0.2
    unknown_occupancy: float = 0.3


@dataclass(frozen=True, slots=True, kw_only=True)
class InputSpec:
    """``[inputs]``: parameters of the oracle inputs."""

    gaussian_sigma_cells_per_step: float


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotLimitsCells:
    """The robot's limits on the integer grid, per axis ``(x, y)``.

    Attributes:
        min_cells_per_step: smallest integer velocity inside the bounds.
        max_cells_per_step: largest integer velocity inside the bounds.
        accel_cells_per_step2: largest integer velocity change per step, rounded
            down, never up (at least 1: :func:`parse_scenario` refuses less).
        speed_max_cells_per_step: the limit on the speed's norm (``math.inf``: none).
    """

    min_cells_per_step: tuple[int, int]
    max_cells_per_step: tuple[int, int]
    accel_cells_per_step2: tuple[int, int]
    speed_max_cells_per_step: float = math.inf


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A whole validated experiment. Build it with :func:`load_scenario` or
    :func:`parse_scenario`; ``source`` names where it came from (for messages)."""

    source: str
    schema_version: int
    name: str
    description: str
    input: InputMode
    seed: int
    max_steps: int
    world: WorldSpec
    static_obstacles: tuple[StaticObstacle, ...]
    moving_obstacles: tuple[MovingObstacle, ...]
    robot: RobotSpec
    goal: GoalSpec
    sensor: SensorSpec
    grid: GridSpec
    planner: PlannerSpec
    inputs: InputSpec

    @property
    def geometry(self) -> GridGeometry:
        """The grid geometry, with ``step_s`` from the planner."""
        return self.grid.geometry(step_s=self.planner.step_s)

    def velocity_limits_cells_per_step(self) -> RobotLimitsCells:
        """The robot's velocity window and acceleration in cells/step.

        The bounds become the extreme integers inside them (for bounds around
        zero: ``floor(|v|)`` towards zero), so a grid velocity never breaks a
        limit given in m/s; the acceleration is ``floor(a * tau**2 / q)``,
        rounded down so that nothing is planned past what the robot can do
        (:func:`parse_scenario` refuses an acceleration below one cell per
        step squared, so it is at least 1).
        """
        g = self.geometry
        r = self.robot
        lo = tuple(_ceil_cells(g.mps_to_cells_per_step(v)) for v in r.velocity_min_mps)
        hi = tuple(_floor_cells(g.mps_to_cells_per_step(v)) for v in r.velocity_max_mps)
        acc = tuple(_floor_cells(g.mps2_to_cells_per_step2(a)) for a in r.accel_max_mps2)
        speed = _snap_cells(g.mps_to_cells_per_step(r.speed_max_mps))
        return RobotLimitsCells(
            min_cells_per_step=(lo[0], lo[1]),
            max_cells_per_step=(hi[0], hi[1]),
            accel_cells_per_step2=(acc[0], acc[1]),
            speed_max_cells_per_step=speed,
        )


def _snap_cells(value: float) -> float:
    """A value within the tolerance of a whole number of cells, made that number."""
    if math.isfinite(value) and abs(value - round(value)) <= _CELLS_TOLERANCE:
        return float(round(value))
    return value


def _floor_cells(value: float) -> int:
    return math.floor(value + _CELLS_TOLERANCE)


def _ceil_cells(value: float) -> int:
    return math.ceil(value - _CELLS_TOLERANCE)


# --- sections -----------------------------------------------------------------


def _parse_world(t: Table | None) -> WorldSpec | None:
    if t is None:
        return None
    bounds = t.numbers("bounds_m", length=4)
    t.finish()
    if bounds is None:
        return None
    xmin, ymin, xmax, ymax = bounds
    if not (xmin < xmax and ymin < ymax):
        t.problems.add(
            t.field("bounds_m"),
            "must be [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax",
            list(bounds),
        )
        return None
    return WorldSpec(bounds_m=(xmin, ymin, xmax, ymax))


def _orientation(a: Vec2, b: Vec2, c: Vec2) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _segments_touch(first: tuple[Vec2, Vec2], second: tuple[Vec2, Vec2]) -> bool:
    """Whether two closed segments share a point."""
    (a, b), (c, d) = first, second

    def on_segment(p: Vec2, q: Vec2, r: Vec2) -> bool:
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(
            p[1], q[1]
        )

    o1, o2 = _orientation(a, b, c), _orientation(a, b, d)
    o3, o4 = _orientation(c, d, a), _orientation(c, d, b)
    if ((o1 > 0 > o2) or (o1 < 0 < o2)) and ((o3 > 0 > o4) or (o3 < 0 < o4)):
        return True
    return (
        (o1 == 0 and on_segment(a, b, c))
        or (o2 == 0 and on_segment(a, b, d))
        or (o3 == 0 and on_segment(c, d, a))
        or (o4 == 0 and on_segment(c, d, b))
    )


def _polygon_problem(vertices: Sequence[Vec2]) -> str | None:
    """Why a vertex list is not a simple polygon of positive area, or ``None``."""
    n = len(vertices)
    for i in range(n):
        if vertices[i] == vertices[(i + 1) % n]:
            return f"must not repeat a vertex (vertices {i} and {(i + 1) % n})"
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # adjacent edges share a vertex by construction
            a, b = vertices[i], vertices[(i + 1) % n]
            c, d = vertices[j], vertices[(j + 1) % n]
            if _segments_touch((a, b), (c, d)):
                return f"must be a simple polygon (edges {i} and {j} cross)"
    if abs(_signed_area(vertices)) <= 0.0:
        return "must enclose a positive area"
    return None


def _signed_area(vertices: Sequence[Vec2]) -> float:
    n = len(vertices)
    return 0.5 * sum(
        vertices[i][0] * vertices[(i + 1) % n][1] - vertices[(i + 1) % n][0] * vertices[i][1]
        for i in range(n)
    )


def _parse_static(t: Table, index: int) -> StaticObstacle | None:
    name = t.string("name", default=f"static_{index}")
    shape = t.choice("shape", ("box", "polygon"))
    result: StaticObstacle | None = None
    if shape == "box":
        center = t.vec2("center_m")
        size = t.vec2("size_m", gt=0.0)
        yaw = t.number("yaw_rad", default=0.0)
        if name is not None and center is not None and size is not None and yaw is not None:
            result = BoxObstacle(name=name, center_m=center, size_m=size, yaw_rad=yaw)
    elif shape == "polygon":
        vertices = t.points("vertices_m", min_count=3)
        if vertices is not None:
            problem = _polygon_problem(vertices)
            if problem is not None:
                t.problems.add(t.field("vertices_m"), problem, [list(v) for v in vertices])
                vertices = None
            elif _signed_area(vertices) < 0.0:
                vertices = vertices[::-1]
        if name is not None and vertices is not None:
            result = PolygonObstacle(name=name, vertices_m=vertices)
    t.only_with(
        shape,
        {"center_m": "box", "size_m": "box", "yaw_rad": "box", "vertices_m": "polygon"},
    )
    t.finish(known=("center_m", "size_m", "yaw_rad", "vertices_m"))
    return result


def _parse_moving(t: Table) -> MovingObstacle | None:
    name = t.string("name")
    shape = t.choice("shape", ("disc", "box"))
    radius: float | None = None
    size: Vec2 | None = None
    shape_ok = False
    if shape == "disc":
        radius = t.number("radius_m", gt=0.0)
        shape_ok = radius is not None
    elif shape == "box":
        size = t.vec2("size_m", gt=0.0)
        shape_ok = size is not None
    t.only_with(shape, {"radius_m": "disc", "size_m": "box"})
    start_time = t.number("start_time_s", default=0.0, ge=0.0)
    start = t.vec2("start_m")
    jitter = t.number("start_jitter_m", default=0.0, ge=0.0)
    leave = t.boolean("leave_at_end", default=False)
    velocity: Vec2 | None = None
    waypoints: tuple[Vec2, ...] | None = ()
    speeds: tuple[float, ...] | None = ()
    pauses: tuple[float, ...] | None = ()
    motion_ok = True
    has_velocity = t.has("velocity_mps")
    has_path = t.has("waypoints_m") or t.has("speeds_mps")
    if has_velocity and has_path:
        t.problems.add(
            t.field("velocity_mps"),
            "give either velocity_mps or waypoints_m with speeds_mps, not both",
            t.raw("velocity_mps"),
        )
        t.skip("velocity_mps", "waypoints_m", "speeds_mps", "pauses_s")
        motion_ok = False
    elif has_path:
        waypoints = t.points("waypoints_m", min_count=1)
        speeds = t.numbers("speeds_mps", length=None, gt=0.0)
        pauses = t.numbers("pauses_s", length=None, default=(), ge=0.0)
        if waypoints is not None and speeds is not None:
            if len(speeds) != len(waypoints):
                t.problems.add(
                    t.field("speeds_mps"),
                    f"must hold one speed per segment ({len(waypoints)}, as waypoints_m)",
                    list(speeds),
                )
                motion_ok = False
            elif start is not None:
                path = (start, *waypoints)
                for i in range(len(waypoints)):
                    if path[i] == path[i + 1]:
                        t.problems.add(
                            t.field(f"waypoints_m[{i}]"),
                            "must differ from the point before it (zero-length segment)",
                            list(waypoints[i]),
                        )
                        motion_ok = False
        if waypoints is not None and pauses is not None:
            if not t.has("pauses_s"):
                pauses = (0.0,) * len(waypoints)
            elif len(pauses) != len(waypoints):
                t.problems.add(
                    t.field("pauses_s"),
                    f"must hold one pause per waypoint ({len(waypoints)}, as waypoints_m)",
                    list(pauses),
                )
                motion_ok = False
        motion_ok = motion_ok and None not in (waypoints, speeds, pauses)
    else:
        velocity = t.vec2("velocity_mps")
        motion_ok = velocity is not None
        if t.has("pauses_s"):
            t.skip("pauses_s")
            t.problems.add(
                t.field("pauses_s"),
                "only allowed with waypoints_m (a path), not with velocity_mps",
                t.raw("pauses_s"),
            )
            motion_ok = False
    t.finish(known=("radius_m", "size_m", "velocity_mps", "waypoints_m", "speeds_mps", "pauses_s"))
    if (
        name is None
        or shape is None
        or not shape_ok
        or start_time is None
        or start is None
        or jitter is None
        or leave is None
        or not motion_ok
        or waypoints is None
        or speeds is None
        or pauses is None
    ):
        return None
    return MovingObstacle(
        name=name,
        shape=cast(Literal["disc", "box"], shape),
        radius_m=radius,
        size_m=size,
        start_time_s=start_time,
        start_m=start,
        velocity_mps=velocity,
        waypoints_m=waypoints,
        speeds_mps=speeds,
        pauses_s=pauses,
        start_jitter_m=jitter,
        leave_at_end=leave,
    )


_DIFF_DRIVE_KEYS = (
    "linear_speed_min_mps",
    "linear_speed_max_mps",
    "linear_accel_max_mps2",
    "angular_speed_max_radps",
    "angular_accel_max_radps2",
    "start_yaw_rad",
)
_HOLONOMIC_KEYS = ("velocity_min_mps", "velocity_max_mps", "accel_max_mps2", "speed_max_mps")


def _parse_robot(t: Table | None) -> RobotSpec | None:
    if t is None:
        return None
    kind = t.choice("kind", ROBOT_KINDS, default="holonomic")
    if kind == "diff_drive":
        return _parse_diff_drive_robot(t)
    t.only_with(kind, dict.fromkeys(_DIFF_DRIVE_KEYS, "diff_drive"), selector="kind")
    radius = t.number("radius_m", gt=0.0)
    start = t.vec2("start_m")
    start_velocity = t.vec2("start_velocity_mps")
    vmin = t.vec2("velocity_min_mps")
    vmax = t.vec2("velocity_max_mps")
    accel = t.vec2("accel_max_mps2", gt=0.0)
    speed_max = t.number("speed_max_mps", default=math.inf, gt=0.0)
    t.finish()
    ok = speed_max is not None
    if vmin is not None and vmax is not None:
        for axis in (0, 1):
            if vmin[axis] > vmax[axis]:
                t.problems.add(
                    t.field(f"velocity_min_mps[{axis}]"),
                    f"must be <= velocity_max_mps[{axis}] = {format_value(vmax[axis])}",
                    vmin[axis],
                )
                ok = False
        if ok and start_velocity is not None:
            for axis in (0, 1):
                if not vmin[axis] <= start_velocity[axis] <= vmax[axis]:
                    t.problems.add(
                        t.field(f"start_velocity_mps[{axis}]"),
                        f"must be in [velocity_min_mps[{axis}], velocity_max_mps[{axis}]]"
                        f" = [{format_value(vmin[axis])}, {format_value(vmax[axis])}]",
                        start_velocity[axis],
                    )
                    ok = False
    if (
        ok
        and speed_max is not None
        and start_velocity is not None
        and math.hypot(*start_velocity) > speed_max
    ):
        t.problems.add(
            t.field("start_velocity_mps"),
            f"its norm {format_value(math.hypot(*start_velocity))} must be <= speed_max_mps = "
            f"{format_value(speed_max)}",
            list(start_velocity),
        )
        ok = False
    if (
        not ok
        or speed_max is None
        or radius is None
        or start is None
        or start_velocity is None
        or vmin is None
        or vmax is None
        or accel is None
    ):
        return None
    return RobotSpec(
        radius_m=radius,
        start_m=start,
        start_velocity_mps=start_velocity,
        velocity_min_mps=vmin,
        velocity_max_mps=vmax,
        accel_max_mps2=accel,
        speed_max_mps=speed_max,
    )


def _parse_diff_drive_robot(t: Table) -> RobotSpec | None:
    """``[robot]`` with ``kind = "diff_drive"`` (see :class:`RobotSpec`)."""
    t.only_with("diff_drive", dict.fromkeys(_HOLONOMIC_KEYS, "holonomic"), selector="kind")
    radius = t.number("radius_m", gt=0.0)
    start = t.vec2("start_m")
    start_velocity = t.vec2("start_velocity_mps")
    yaw = t.number("start_yaw_rad", ge=-math.pi, le=math.pi)
    v_min = t.number("linear_speed_min_mps", default=0.0, le=0.0)
    v_max = t.number("linear_speed_max_mps", gt=0.0)
    accel = t.number("linear_accel_max_mps2", gt=0.0)
    w_max = t.number("angular_speed_max_radps", gt=0.0)
    alpha = t.number("angular_accel_max_radps2", gt=0.0)
    t.finish()
    if (
        radius is None
        or start is None
        or start_velocity is None
        or yaw is None
        or v_min is None
        or v_max is None
        or accel is None
        or w_max is None
        or alpha is None
    ):
        return None
    heading = (math.cos(yaw), math.sin(yaw))
    along = start_velocity[0] * heading[0] + start_velocity[1] * heading[1]
    across = start_velocity[1] * heading[0] - start_velocity[0] * heading[1]
    if abs(across) > 1e-6:
        t.problems.add(
            t.field("start_velocity_mps"),
            f"must lie along the heading start_yaw_rad = {format_value(yaw)} (a differential-drive "
            f"robot has no sideways speed; {format_value(across)} m/s across it)",
            list(start_velocity),
        )
        return None
    if not v_min - 1e-9 <= along <= v_max + 1e-9:
        t.problems.add(
            t.field("start_velocity_mps"),
            f"its speed along the heading, {format_value(along)}, must be in "
            f"[linear_speed_min_mps, linear_speed_max_mps] = "
            f"[{format_value(v_min)}, {format_value(v_max)}]",
            list(start_velocity),
        )
        return None
    return RobotSpec(
        radius_m=radius,
        start_m=start,
        start_velocity_mps=start_velocity,
        velocity_min_mps=(-v_max, -v_max),
        velocity_max_mps=(v_max, v_max),
        accel_max_mps2=(accel, accel),
        speed_max_mps=v_max,
        kind="diff_drive",
        start_yaw_rad=yaw,
        diff_drive=DiffDriveSpec(
            linear_speed_min_mps=v_min,
            linear_speed_max_mps=v_max,
            linear_accel_max_mps2=accel,
            angular_speed_max_radps=w_max,
            angular_accel_max_radps2=alpha,
        ),
    )


def _parse_goal(t: Table | None) -> GoalSpec | None:
    if t is None:
        return None
    position = t.vec2("position_m")
    tolerance = t.number("tolerance_m", gt=0.0)
    t.finish()
    if position is None or tolerance is None:
        return None
    return GoalSpec(position_m=position, tolerance_m=tolerance)


def _parse_sensor(t: Table | None) -> SensorSpec | None:
    if t is None:
        return None
    range_m = t.number("range_m", gt=0.0)
    fov = t.number("fov_rad", gt=0.0, le=_TWO_PI)
    beams = t.integer("beams", ge=1, le=_MAX_BEAMS)
    noise = t.number("range_noise_std_m", ge=0.0)
    t.finish()
    if range_m is None or fov is None or beams is None or noise is None:
        return None
    return SensorSpec(range_m=range_m, fov_rad=fov, beams=beams, range_noise_std_m=noise)


def _parse_grid(t: Table | None) -> GridSpec | None:
    if t is None:
        return None
    size = t.int_pair("size_cells", ge=_GRID_CELLS_RANGE[0], le=_GRID_CELLS_RANGE[1])
    cell = t.number("cell_size_m", gt=0.0)
    v = t.integer("max_velocity_cells_per_step", ge=1)
    t.finish()
    if size is None or cell is None or v is None:
        return None
    v_max = (min(size) - 1) // 2
    if v > v_max:
        t.problems.add(
            t.field("max_velocity_cells_per_step"),
            f"must be in [1, {v_max}] (2V + 1 <= the smaller of size_cells = "
            f"{format_value(list(size))})",
            v,
        )
        return None
    return GridSpec(size_cells=size, cell_size_m=cell, max_velocity_cells_per_step=v)


def _parse_planner(t: Table | None, *, cell_size_m: float | None) -> PlannerSpec | None:
    if t is None:
        return None
    step = t.number("step_s", gt=0.0)
    horizon = t.integer("horizon_steps", ge=1, le=_MAX_HORIZON_STEPS)
    p_safe = t.number("p_safe", gt=0.0, lt=1.0)
    # The default half cell covers the rasterisation error of a footprint drawn
    # on cell centres.
    default_margin: float | Unset = UNSET if cell_size_m is None else 0.5 * cell_size_m
    if cell_size_m is None and not t.has("footprint_margin_m"):
        margin: float | None = 0.0  # grid invalid: its own problem is reported already
        t.skip("footprint_margin_m")
    else:
        margin = t.number("footprint_margin_m", default=default_margin, ge=0.0)
    rule = t.choice("control_rule", CONTROL_RULES, default="pvonav")
    stall = t.number("stall_timeout_s", default=5.0, gt=0.0)
    lookahead = t.number("lookahead_m", default=1.0, gt=0.0)
    route_margin = t.number("route_margin_m", default=0.1, ge=0.0)
    hidden = t.number("hidden_obstacle_radius_m", default=0.2, ge=0.0)
    unknown = t.number("unknown_occupancy", default=0.3, gt=0.0, lt=1.0)
    t.finish()
    if (
        step is None
        or horizon is None
        or p_safe is None
        or margin is None
        or rule is None
        or stall is None
        or lookahead is None
        or route_margin is None
        or hidden is None
        or unknown is None
    ):
        return None
    return PlannerSpec(
        step_s=step,
        horizon_steps=horizon,
        p_safe=p_safe,
        footprint_margin_m=margin,
        control_rule=cast(ControlRule, rule),
        stall_timeout_s=stall,
        lookahead_m=lookahead,
        route_margin_m=route_margin,
        hidden_obstacle_radius_m=hidden,
        unknown_occupancy=unknown,
    )


def _parse_inputs(t: Table | None) -> InputSpec | None:
    if t is None:
        return None
    sigma = t.number("gaussian_sigma_cells_per_step", gt=0.0)
    t.finish()
    if sigma is None:
        return None
    return InputSpec(gaussian_sigma_cells_per_step=sigma)


def _check_inside(problems: Problems, world: WorldSpec, *, field: str, point_m: Vec2) -> None:
    if not world.contains(point_m):
        problems.add(
            field,
            f"must lie inside world.bounds_m = {format_value(list(world.bounds_m))}",
            list(point_m),
        )


# --- entry points -------------------------------------------------------------


def parse_scenario(data: Mapping[str, object], *, source: str) -> Scenario:
    """Validate a scenario table (as ``tomllib`` returns it).

    Args:
        data: the parsed TOML document.
        source: where it came from (a file path), the first word of every message.

    Raises:
        ScenarioError: listing every problem found, one per line.
    """
    problems = Problems(source)
    root = Table(data, path="", problems=problems)
    schema_version = root.integer("schema_version", ge=SCHEMA_VERSION, le=SCHEMA_VERSION)
    name = root.string("name")
    description = root.string("description", default="", nonempty=False)
    input_mode = root.choice("input", INPUT_MODES)
    seed = root.integer("seed", ge=0)
    max_steps = root.integer("max_steps", ge=1)
    world = _parse_world(root.table("world"))
    statics = [_parse_static(t, i) for i, t in enumerate(root.tables("static_obstacles"))]
    movers = [_parse_moving(t) for t in root.tables("moving_obstacles")]
    robot = _parse_robot(root.table("robot"))
    goal = _parse_goal(root.table("goal"))
    sensor = _parse_sensor(root.table("sensor"))
    grid = _parse_grid(root.table("grid"))
    planner = _parse_planner(
        root.table("planner"), cell_size_m=None if grid is None else grid.cell_size_m
    )
    inputs = _parse_inputs(root.table("inputs"))
    root.finish()

    # Relations between tables, checked where both sides are valid.
    names: dict[str, int] = {}
    for i, mover in enumerate(movers):
        if mover is None:
            continue
        if mover.name in names:
            problems.add(
                f"moving_obstacles[{i}].name",
                f"must be unique (moving_obstacles[{names[mover.name]}] has it)",
                mover.name,
            )
        names.setdefault(mover.name, i)
    if world is not None:
        if robot is not None:
            _check_inside(problems, world, field="robot.start_m", point_m=robot.start_m)
        if goal is not None:
            _check_inside(problems, world, field="goal.position_m", point_m=goal.position_m)
        for i, mover in enumerate(movers):
            if mover is None:
                continue
            _check_inside(
                problems, world, field=f"moving_obstacles[{i}].start_m", point_m=mover.start_m
            )
            last = len(mover.waypoints_m) - 1
            for j, point in enumerate(mover.waypoints_m):
                if mover.leave_at_end and j == last:
                    continue  # where a leaving obstacle exits: may lie outside
                _check_inside(
                    problems, world, field=f"moving_obstacles[{i}].waypoints_m[{j}]", point_m=point
                )
    if robot is not None and grid is not None and planner is not None:
        # The planner works on integer velocities: each axis needs one inside the bounds.
        geometry = grid.geometry(step_s=planner.step_s)
        for axis in (0, 1):
            lo = _ceil_cells(geometry.mps_to_cells_per_step(robot.velocity_min_mps[axis]))
            hi = _floor_cells(geometry.mps_to_cells_per_step(robot.velocity_max_mps[axis]))
            if lo > hi:
                problems.add(
                    f"robot.velocity_max_mps[{axis}]",
                    f"the range [{format_value(robot.velocity_min_mps[axis])}, "
                    f"{format_value(robot.velocity_max_mps[axis])}] m/s must hold a whole "
                    f"number of cells per step "
                    f"({format_value(geometry.cells_per_step_to_mps(1.0))} m/s)",
                    robot.velocity_max_mps[axis],
                )
        # Rounding an acceleration up would plan more than the robot can do: refuse it.
        one_cell_mps2 = geometry.cell_size_m / geometry.step_s**2
        if robot.diff_drive is not None and (
            _floor_cells(geometry.mps_to_cells_per_step(robot.diff_drive.linear_speed_max_mps)) < 1
        ):
            problems.add(
                "robot.linear_speed_max_mps",
                f"must be >= {format_value(geometry.cells_per_step_to_mps(1.0))} m/s, one cell per "
                "step: the planner's forward speeds are whole cells per step",
                robot.diff_drive.linear_speed_max_mps,
            )
        for axis in (0, 1) if robot.diff_drive is None else (0,):
            if _floor_cells(geometry.mps2_to_cells_per_step2(robot.accel_max_mps2[axis])) < 1:
                problems.add(
                    f"robot.accel_max_mps2[{axis}]"
                    if robot.diff_drive is None
                    else "robot.linear_accel_max_mps2",
                    f"must be >= {one_cell_mps2:.6g} m/s^2, one cell per step^2 "
                    f"(grid.cell_size_m / planner.step_s^2 = "
                    f"{format_value(geometry.cell_size_m)} / {format_value(geometry.step_s)}^2); "
                    "planning a smaller one would round it up to more than the robot can do",
                    robot.accel_max_mps2[axis],
                )

    if problems.lines:
        raise ScenarioError(problems.lines)
    if (
        schema_version is None
        or name is None
        or description is None
        or input_mode is None
        or seed is None
        or max_steps is None
        or world is None
        or robot is None
        or goal is None
        or sensor is None
        or grid is None
        or planner is None
        or inputs is None
    ):
        raise AssertionError("a section failed without reporting a problem")
    static_obstacles = tuple(o for o in statics if o is not None)
    moving_obstacles = tuple(o for o in movers if o is not None)
    if len(static_obstacles) != len(statics) or len(moving_obstacles) != len(movers):
        raise AssertionError("an obstacle failed without reporting a problem")
    return Scenario(
        source=source,
        schema_version=schema_version,
        name=name,
        description=description,
        input=cast(InputMode, input_mode),
        seed=seed,
        max_steps=max_steps,
        world=world,
        static_obstacles=static_obstacles,
        moving_obstacles=moving_obstacles,
        robot=robot,
        goal=goal,
        sensor=sensor,
        grid=grid,
        planner=planner,
        inputs=inputs,
    )


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Load a scenario from a TOML file, or by name from ``deploy/scenarios/``.

    A plain name (no ``/``, no ``.toml``) such as ``"crossroad"`` resolves to
    ``deploy/scenarios/crossroad.toml``; a name with ``/`` but no ``.toml``
    that is not an existing path, such as ``"suite/head_on_corridor"``,
    resolves to ``deploy/scenarios/suite/head_on_corridor.toml``; anything
    else is a path.

    Raises:
        ScenarioError: the file is missing, is not valid TOML, or fails validation.
    """
    text = str(path_or_name)
    if isinstance(path_or_name, Path) or text.endswith(".toml"):
        path = Path(path_or_name)
    elif "/" in text or "\\" in text:
        path = Path(text)
        if not path.exists():
            path = SCENARIO_DIR / f"{text}.toml"
    else:
        path = SCENARIO_DIR / f"{text}.toml"
    source = str(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        known = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml")) + suite_scenarios()
        raise ScenarioError(
            [f"{source}: no such scenario file (shipped scenarios: {', '.join(known)})"]
        ) from None
    except OSError as e:
        raise ScenarioError([f"{source}: cannot be read: {e.strerror or e}"]) from e
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError([f"{source}: not valid TOML: {e}"]) from e
    return parse_scenario(data, source=source)


def suite_scenarios() -> list[str]:
    """The scene suite's names, sorted: ``["suite/corridor_2m", ...]``, one per
    ``deploy/scenarios/suite/*.toml``, each a name :func:`load_scenario` takes."""
    return sorted(f"{_SUITE}/{p.stem}" for p in (SCENARIO_DIR / _SUITE).glob("*.toml"))


def _vec(v: Sequence[float]) -> list[float]:
    return [float(x) for x in v]


def scenario_to_dict(scenario: Scenario) -> dict[str, object]:
    """The scenario as a TOML-shaped table; ``parse_scenario`` of it gives it back.

    Defaults are written out (e.g. the resolved ``footprint_margin_m``),
    except ``speed_max_mps`` when there is no limit (TOML's ``inf`` is refused).
    """
    statics: list[dict[str, object]] = []
    for o in scenario.static_obstacles:
        if isinstance(o, BoxObstacle):
            statics.append(
                {
                    "name": o.name,
                    "shape": "box",
                    "center_m": _vec(o.center_m),
                    "size_m": _vec(o.size_m),
                    "yaw_rad": o.yaw_rad,
                }
            )
        else:
            statics.append(
                {"name": o.name, "shape": "polygon", "vertices_m": [_vec(v) for v in o.vertices_m]}
            )
    movers: list[dict[str, object]] = []
    for m in scenario.moving_obstacles:
        d: dict[str, object] = {"name": m.name, "shape": m.shape}
        if m.radius_m is not None:
            d["radius_m"] = m.radius_m
        if m.size_m is not None:
            d["size_m"] = _vec(m.size_m)
        d["start_time_s"] = m.start_time_s
        d["start_m"] = _vec(m.start_m)
        if m.velocity_mps is not None:
            d["velocity_mps"] = _vec(m.velocity_mps)
        else:
            d["waypoints_m"] = [_vec(p) for p in m.waypoints_m]
            d["speeds_mps"] = list(m.speeds_mps)
            d["pauses_s"] = list(m.pauses_s)
        d["start_jitter_m"] = m.start_jitter_m
        d["leave_at_end"] = m.leave_at_end
        movers.append(d)
    r = scenario.robot
    robot: dict[str, object] = {
        "radius_m": r.radius_m,
        "start_m": _vec(r.start_m),
        "start_velocity_mps": _vec(r.start_velocity_mps),
    }
    if r.diff_drive is not None:
        base = r.diff_drive
        robot.update(
            kind="diff_drive",
            start_yaw_rad=r.start_yaw_rad,
            linear_speed_min_mps=base.linear_speed_min_mps,
            linear_speed_max_mps=base.linear_speed_max_mps,
            linear_accel_max_mps2=base.linear_accel_max_mps2,
            angular_speed_max_radps=base.angular_speed_max_radps,
            angular_accel_max_radps2=base.angular_accel_max_radps2,
        )
    else:
        robot.update(
            velocity_min_mps=_vec(r.velocity_min_mps),
            velocity_max_mps=_vec(r.velocity_max_mps),
            accel_max_mps2=_vec(r.accel_max_mps2),
        )
        if math.isfinite(r.speed_max_mps):
            robot["speed_max_mps"] = r.speed_max_mps
    plan = scenario.planner
    return {
        "schema_version": scenario.schema_version,
        "name": scenario.name,
        "description": scenario.description,
        "input": scenario.input,
        "seed": scenario.seed,
        "max_steps": scenario.max_steps,
        "world": {"bounds_m": _vec(scenario.world.bounds_m)},
        "static_obstacles": statics,
        "moving_obstacles": movers,
        "robot": robot,
        "goal": {
            "position_m": _vec(scenario.goal.position_m),
            "tolerance_m": scenario.goal.tolerance_m,
        },
        "sensor": {
            "range_m": scenario.sensor.range_m,
            "fov_rad": scenario.sensor.fov_rad,
            "beams": scenario.sensor.beams,
            "range_noise_std_m": scenario.sensor.range_noise_std_m,
        },
        "grid": {
            "size_cells": list(scenario.grid.size_cells),
            "cell_size_m": scenario.grid.cell_size_m,
            "max_velocity_cells_per_step": scenario.grid.max_velocity_cells_per_step,
        },
        "planner": {
            "step_s": plan.step_s,
            "horizon_steps": plan.horizon_steps,
            "p_safe": plan.p_safe,
            "footprint_margin_m": plan.footprint_margin_m,
            "control_rule": plan.control_rule,
            "stall_timeout_s": plan.stall_timeout_s,
            "lookahead_m": plan.lookahead_m,
            "route_margin_m": plan.route_margin_m,
            "hidden_obstacle_radius_m": plan.hidden_obstacle_radius_m,
            "unknown_occupancy": plan.unknown_occupancy,
        },
        "inputs": {
            "gaussian_sigma_cells_per_step": scenario.inputs.gaussian_sigma_cells_per_step,
        },
    }


def diff_drive_robot_table(scenario: Scenario) -> dict[str, object]:
    """The ``[robot]`` table of a differential-drive robot standing in for a holonomic one.

    Forward speed up to the holonomic robot's top speed (its norm limit and its
    per-axis maxima, whichever is lower), backwards as fast as it moves backwards
    on both axes (not at all where an axis has no negative speed), the lower
    per-axis acceleration, :data:`DEFAULT_ANGULAR_SPEED_MAX_RADPS` and
    :data:`DEFAULT_ANGULAR_ACCEL_MAX_RADPS2`; it starts facing along its start
    velocity, or towards the goal when it starts at rest.
    """
    r = scenario.robot
    top = max(abs(v) for v in (*r.velocity_min_mps, *r.velocity_max_mps))
    top = min(top, r.speed_max_mps)
    vx, vy = r.start_velocity_mps
    if vx == 0.0 and vy == 0.0:
        gx, gy = scenario.goal.position_m
        yaw = math.atan2(gy - r.start_m[1], gx - r.start_m[0])
    else:
        yaw = math.atan2(vy, vx)
    speed = min(math.hypot(vx, vy), top)
    return {
        "radius_m": r.radius_m,
        "start_m": _vec(r.start_m),
        "start_velocity_mps": [speed * math.cos(yaw), speed * math.sin(yaw)],
        "kind": "diff_drive",
        "start_yaw_rad": yaw,
        # Backwards as fast as the holonomic robot moves backwards on both axes (not at all
        # where an axis has no negative speed, as in the paper's experiments).
        "linear_speed_min_mps": max(min(0.0, max(r.velocity_min_mps)), -top),
        "linear_speed_max_mps": top,
        "linear_accel_max_mps2": min(r.accel_max_mps2),
        "angular_speed_max_radps": DEFAULT_ANGULAR_SPEED_MAX_RADPS,
        "angular_accel_max_radps2": DEFAULT_ANGULAR_ACCEL_MAX_RADPS2,
    }


def with_overrides(
    scenario: Scenario,
    *,
    input: str | None = None,
    sensor_range_m: float | None = None,
    seed: int | None = None,
    control_rule: str | None = None,
    horizon_steps: int | None = None,
    robot_kind: str | None = None,
) -> Scenario:
    """A copy with command-line overrides applied, validated like a file.

    ``None`` leaves a field as it is. Problems name the source with
    ``" (overrides)"`` appended.

    ``robot_kind = "diff_drive"`` makes a holonomic robot differential-drive
    (see :func:`diff_drive_robot_table`); ``"holonomic"`` keeps a holonomic robot
    as it is and refuses to turn a differential-drive one back.

    Raises:
        ScenarioError: an override is out of range or of the wrong type.
    """
    data = scenario_to_dict(scenario)
    if input is not None:
        data["input"] = input
    if seed is not None:
        data["seed"] = seed
    if sensor_range_m is not None:
        sensor = dict(cast(Mapping[str, object], data["sensor"]))
        sensor["range_m"] = sensor_range_m
        data["sensor"] = sensor
    if robot_kind is not None and robot_kind != scenario.robot.kind:
        if robot_kind != "diff_drive":
            raise ScenarioError(
                [
                    f"{scenario.source} (overrides): robot.kind = {robot_kind!r}: a "
                    f"{scenario.robot.kind} robot can only be made diff_drive"
                ]
            )
        data["robot"] = diff_drive_robot_table(scenario)
    if control_rule is not None or horizon_steps is not None:
        planner = dict(cast(Mapping[str, object], data["planner"]))
        if control_rule is not None:
            planner["control_rule"] = control_rule
        if horizon_steps is not None:
            planner["horizon_steps"] = horizon_steps
        data["planner"] = planner
    result = parse_scenario(data, source=f"{scenario.source} (overrides)")
    # Keep the original source: the overrides are validated, the file is the origin.
    return replace(result, source=scenario.source)
