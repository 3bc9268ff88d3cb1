"""The simulated world: a holonomic disc robot among static and moving obstacles.

Pure: numpy only, no clock, no bus, no logging. :class:`World` is a small
mutable simulator (the state of one run) whose every change is explicit:
``apply_command`` sets the robot's velocity for the coming step,
``advance`` moves time on by one step ``tau``. Time is ``step_index * tau``,
never a sum of floats. Given the scenario and the seed, a run is exactly
repeatable: all randomness (start jitter, range noise) comes from one
``np.random.default_rng(seed)``.

Conventions and choices:

* World frame: x right, y up. A holonomic robot does not turn (yaw 0). A
  differential-drive robot (``robot.kind = "diff_drive"``) is a unicycle:
  it moves along its heading at ``v`` and turns at ``omega``, both held over a
  step (an arc, integrated exactly); ``apply_unicycle_command`` clamps them to
  the base's speed and acceleration limits. Its laser turns with it.
* The laser sits on the robot's centre and sees every obstacle (not the
  robot itself, nor the world bounds). Beam ``i`` points at
  ``angle_min_rad + i * angle_increment_rad`` from world +x. A full circle
  (``fov_rad = 2π``) has ``beams`` beams ``2π / beams`` apart, starting at
  ``π/2 - π``; a narrower field of view is centred on +y (the robot's forward
  direction in the shipped scenarios): ``angle_min_rad = π/2 - fov/2`` and
  the last beam at ``π/2 + fov/2`` (a single beam points along +y). A
  differential-drive robot's scan is in its body frame, forward being +x: a
  full circle starts at ``-π``, a narrower field of view at ``-fov/2``, and
  the scan's ``yaw_rad`` is the robot's heading.
* A beam returns the distance to the first obstacle boundary it crosses (a
  sensor inside an obstacle sees that obstacle's far side: that is a
  collision anyway). A true distance beyond ``range_m`` gives ``+inf`` (no
  return); a return gets Gaussian noise of ``range_noise_std_m`` and is
  clipped into ``[0, range_m]`` so that it stays a return.
* Moving obstacles follow their motion regardless of anything else (they
  may overlap each other or walls). Before ``start_time_s`` an obstacle
  waits, velocity zero; a path obstacle waits ``pauses_s[i]`` at
  ``waypoints_m[i]`` and stops at its last waypoint. With ``leave_at_end`` it
  is removed instead: a path obstacle from the instant it has reached its
  last waypoint and waited its last pause, a constant-velocity one from the
  instant its whole shape has left ``world.bounds_m`` for good (one that
  starts outside them and never enters is gone from the start). A removed
  obstacle is in no scan, no ``obstacle_states()`` and no clearance.
* The start jitter ``U(-j, j)`` shifts an obstacle along its motion, as if it
  had started that far ahead (or behind) on its path: a constant-velocity
  obstacle's start moves along its velocity; a path obstacle starts that far
  along its path (or before its start, on the first segment's line), and the
  rest of its path is unchanged. One draw per moving obstacle, in file
  order, even where ``j = 0``, so one obstacle's jitter does not change
  another's.
* The command is clamped per axis (velocity bounds, acceleration), then its
  norm to ``robot.speed_max_mps``.
* ``clearance_m`` is the signed distance from the robot's disc to the
  nearest obstacle (negative when they overlap); ``collision`` is
  ``clearance_m() <= 0``, touching included. Both look at one instant; a
  fast obstacle can pass through the robot between two. ``advance`` also
  records the least clearance over the whole step it covers
  (``last_step_min_clearance_m``, ``collision_during_last_step()``): exact
  for discs and for a centre that stays outside boxes and polygons, sampled
  every 1 cm of relative motion (error <= 5 mm) for the depth once inside.

One module: :class:`World` is one simulator whose dynamics, sensing and
outcome read and write the state of one run. The plane geometry it asks of
outlines (:mod:`services.sensor_sim.geometry`) and how moving obstacles move
(:mod:`services.sensor_sim.motion`) live apart.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from services.sensor_sim.geometry import (
    box_vertices,
    centroid,
    edges,
    point_in_polygon,
    point_segment_distances_m,
    polygon_boundary_distance_m,
    ray_disc_distances_m,
    ray_segment_distances_m,
    segment_polygon_signed_m,
)
from services.sensor_sim.motion import Motion, half_extent_m
from shared.scenario import (
    BoxObstacle,
    PolygonObstacle,
    Scenario,
    SensorSpec,
    StaticObstacle,
)

__all__ = [
    "ObstacleShape",
    "ObstacleState",
    "Scan",
    "World",
    "beam_angles",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]
ObstacleShape: TypeAlias = Literal["disc", "box", "polygon"]

_TWO_PI: Final = 2.0 * math.pi
# A command exactly at the acceleration limit must not be shaved by the float
# rounding of ``accel * tau`` (2.5 m/s^2 * 0.2 s is not exactly 0.5 m/s).
_ACCEL_SLACK: Final = 1e-9


# eq=False: the fields hold arrays, whose ``==`` is element-wise; identity is
# the only equality that does not raise.
@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Scan:
    """One laser scan, in ROS ``LaserScan`` terms.

    Attributes:
        angle_min_rad: angle of beam 0 from world +x (the robot's yaw is 0).
        angle_increment_rad: angle between consecutive beams.
        range_min_m: smallest range reported (0: no blind zone).
        range_max_m: the sensor's range; returns lie in ``[range_min_m, range_max_m]``.
        ranges_m: ``(ndarray[B], float32)`` range per beam, ``+inf`` for no return.
        x_m, y_m, yaw_rad: the sensor's pose in the world when the scan was taken.
    """

    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    ranges_m: npt.NDArray[np.float32]
    x_m: float
    y_m: float
    yaw_rad: float

    def angles_rad(self) -> FloatArray:
        """``(ndarray[B], float64)`` world-frame angle of every beam."""
        return (
            self.yaw_rad
            + self.angle_min_rad
            + self.angle_increment_rad * np.arange(self.ranges_m.shape[0], dtype=np.float64)
        )


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ObstacleState:
    """An obstacle at one instant, in the world frame.

    Attributes:
        name: from the scenario (``static_<i>`` for unnamed static obstacles).
        moving: whether it comes from ``moving_obstacles``.
        shape: ``"disc"`` (``radius_m`` set), ``"box"`` (``size_m`` and
            ``yaw_rad`` set) or ``"polygon"``.
        position_m: ``(ndarray[2], float64)`` centre (a polygon's centroid).
        velocity_mps: ``(ndarray[2], float64)`` current velocity (zero while
            waiting, after the last waypoint, and for static obstacles).
        radius_m: disc radius, else ``None``.
        size_m: box ``(width, height)`` before rotation, else ``None``.
        yaw_rad: box rotation (moving boxes are axis-aligned: 0).
        vertices_m: ``(ndarray[V, 2], float64)`` counter-clockwise outline of a
            box or polygon, ``None`` for a disc.
    """

    name: str
    moving: bool
    shape: ObstacleShape
    position_m: FloatArray
    velocity_mps: FloatArray
    radius_m: float | None = None
    size_m: tuple[float, float] | None = None
    yaw_rad: float = 0.0
    vertices_m: FloatArray | None = None


def beam_angles(sensor: SensorSpec, *, forward_rad: float = math.pi / 2.0) -> tuple[float, float]:
    """``(angle_min_rad, angle_increment_rad)`` of the scan (see the module doc).

    ``forward_rad``: the direction the field of view is centred on, in the scan's
    frame: +y of the world for a holonomic robot, +x of the body (0) for a
    differential-drive one.
    """
    if sensor.fov_rad >= _TWO_PI - 1e-12:
        return forward_rad - math.pi, _TWO_PI / sensor.beams
    if sensor.beams == 1:
        return forward_rad, 0.0
    return forward_rad - sensor.fov_rad / 2.0, sensor.fov_rad / (sensor.beams - 1)


def _frozen(a: FloatArray) -> FloatArray:
    a.setflags(write=False)
    return a


# --- the world -----------------------------------------------------------------


class World:
    """One simulated run of a scenario (see the module doc).

    Attributes:
        scenario: the scenario simulated.
        step_index: steps advanced since the start.
        start_offsets_m: the drawn start jitter of each moving obstacle (file order).
        last_step_min_clearance_m: the least signed clearance over the last
            step, every instant of it (see :meth:`advance`); before the first
            step, the clearance at the start.
    """

    def __init__(self, scenario: Scenario, *, seed: int) -> None:
        self.scenario = scenario
        self.step_index = 0
        self._step_s = scenario.planner.step_s
        self._rng = np.random.default_rng(seed)
        jitter = self._rng.uniform(-1.0, 1.0, size=len(scenario.moving_obstacles))
        self.start_offsets_m: tuple[float, ...] = tuple(
            float(u) * m.start_jitter_m
            for u, m in zip(jitter, scenario.moving_obstacles, strict=True)
        )
        self._motions = tuple(
            Motion.build(m, offset_m=o, bounds_m=scenario.world.bounds_m)
            for m, o in zip(scenario.moving_obstacles, self.start_offsets_m, strict=True)
        )
        self._statics = tuple(_static_state(o) for o in scenario.static_obstacles)
        static_outlines = [s.vertices_m for s in self._statics if s.vertices_m is not None]
        self._static_segments_m = (
            np.concatenate([edges(v) for v in static_outlines])
            if static_outlines
            else np.zeros((0, 2, 2))
        )  # [S, 2, 2]
        r = scenario.robot
        self._diff_drive = r.diff_drive
        angle_min, increment = beam_angles(
            scenario.sensor, forward_rad=0.0 if r.diff_drive is not None else math.pi / 2.0
        )
        self._angle_min_rad = angle_min
        self._angle_increment_rad = increment
        # Beam angles in the scan's frame; rotated by the heading when a scan is taken.
        self._beam_angles_rad = angle_min + increment * np.arange(scenario.sensor.beams)
        self._yaw_rad = r.start_yaw_rad
        self._angular_radps = 0.0
        self._step_start_angular_radps = 0.0
        heading = np.array([math.cos(self._yaw_rad), math.sin(self._yaw_rad)])
        self._speed_mps = float(np.asarray(r.start_velocity_mps) @ heading)
        self._step_start_speed_mps = self._speed_mps
        self._position_m = np.array(r.start_m, dtype=np.float64)
        self._velocity_mps = np.array(r.start_velocity_mps, dtype=np.float64)
        self._step_start_velocity_mps = self._velocity_mps.copy()
        self._velocity_min_mps = np.array(r.velocity_min_mps, dtype=np.float64)
        self._velocity_max_mps = np.array(r.velocity_max_mps, dtype=np.float64)
        self._dv_max_mps = (
            np.array(r.accel_max_mps2, dtype=np.float64) * self._step_s * (1.0 + _ACCEL_SLACK)
        )
        self._speed_max_mps = r.speed_max_mps
        self._goal_m = scenario.goal.position_m
        self.last_step_min_clearance_m = self.clearance_m()

    # --- state ---------------------------------------------------------------

    @property
    def step_s(self) -> float:
        return self._step_s

    @property
    def time_s(self) -> float:
        return self.step_index * self._step_s

    @property
    def robot_position_m(self) -> FloatArray:
        """``(ndarray[2], float64)`` a copy of the robot's centre."""
        return self._position_m.copy()

    @property
    def robot_velocity_mps(self) -> FloatArray:
        """``(ndarray[2], float64)`` a copy of the velocity applied over the current step
        (a differential-drive robot's: ``v`` along its heading now)."""
        if self._diff_drive is not None:
            return self._speed_mps * np.array([math.cos(self._yaw_rad), math.sin(self._yaw_rad)])
        return self._velocity_mps.copy()

    @property
    def robot_yaw_rad(self) -> float:
        """The robot's heading (always 0 for a holonomic robot), in ``(-pi, pi]``."""
        return self._yaw_rad

    @property
    def robot_speed_mps(self) -> float:
        """A differential-drive robot's forward speed ``v`` over the current step."""
        return self._speed_mps

    @property
    def robot_angular_radps(self) -> float:
        """Its turn rate ``omega`` over the current step (0 for a holonomic robot)."""
        return self._angular_radps

    # --- dynamics ------------------------------------------------------------

    def apply_command(self, velocity_mps: tuple[float, float] | Sequence[float]) -> None:
        """Set the velocity for the current step, clamped per axis to the velocity
        bounds and to ``accel_max * tau`` away from the velocity the step began with
        (so several commands in one step cannot add up past the acceleration),
        then scaled down to ``speed_max_mps`` in norm.

        The scaling is towards zero; where that would leave the per-axis window
        (bounds that exclude zero, or the acceleration window far from zero) the
        velocity is pulled back towards the step's starting velocity instead, so
        that neither limit is ever exceeded.
        """
        command = np.asarray(velocity_mps, dtype=np.float64)
        if command.shape != (2,) or not np.all(np.isfinite(command)):
            raise ValueError(f"velocity_mps must be 2 finite numbers, got {velocity_mps!r}")
        if self._diff_drive is not None:
            # A base that takes a world-frame command keeps its part along the heading.
            heading = np.array([math.cos(self._yaw_rad), math.sin(self._yaw_rad)])
            self.apply_unicycle_command(float(command @ heading), 0.0)
            return
        v0 = self._step_start_velocity_mps
        lo = np.maximum(v0 - self._dv_max_mps, self._velocity_min_mps)
        hi = np.minimum(v0 + self._dv_max_mps, self._velocity_max_mps)
        reachable = np.clip(command, v0 - self._dv_max_mps, v0 + self._dv_max_mps)
        velocity = np.clip(reachable, self._velocity_min_mps, self._velocity_max_mps)
        speed = float(np.hypot(*velocity))
        s_max = self._speed_max_mps
        if speed > s_max:
            scaled = velocity * (s_max / speed)
            if np.all((lo <= scaled) & (scaled <= hi)):
                velocity = scaled
            else:
                # v0 is inside both limits: the point of v0 -> velocity at speed s_max.
                d = velocity - v0
                a, b, c = float(d @ d), 2.0 * float(v0 @ d), float(v0 @ v0) - s_max * s_max
                u = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a) if a else 0.0
                velocity = v0 + min(max(u, 0.0), 1.0) * d
        self._velocity_mps = velocity

    def apply_unicycle_command(self, linear_mps: float, angular_radps: float) -> None:
        """Set a differential-drive robot's ``(v, omega)`` for the current step.

        Each is clamped to its bounds and to its acceleration times ``tau`` away
        from the value the step began with.

        Raises:
            ValueError: the robot is holonomic, or a value is not finite.
        """
        d = self._diff_drive
        if d is None:
            raise ValueError("apply_unicycle_command: the robot is holonomic")
        if not (math.isfinite(linear_mps) and math.isfinite(angular_radps)):
            raise ValueError(
                f"linear_mps and angular_radps must be finite, got {linear_mps}, {angular_radps}"
            )
        slack = 1.0 + _ACCEL_SLACK
        dv = d.linear_accel_max_mps2 * self._step_s * slack
        v0 = self._step_start_speed_mps
        v = min(max(linear_mps, v0 - dv), v0 + dv)
        self._speed_mps = min(max(v, d.linear_speed_min_mps), d.linear_speed_max_mps)
        dw = d.angular_accel_max_radps2 * self._step_s * slack
        w0 = self._step_start_angular_radps
        w = min(max(angular_radps, w0 - dw), w0 + dw)
        self._angular_radps = min(max(w, -d.angular_speed_max_radps), d.angular_speed_max_radps)

    def _arc_end(self, duration_s: float) -> tuple[FloatArray, float]:
        """Where the unicycle is after ``duration_s`` of the current step's ``(v, omega)``."""
        v, w, yaw = self._speed_mps, self._angular_radps, self._yaw_rad
        turn = w * duration_s
        if abs(turn) < 1e-9:
            # sin(a + t) - sin(a) over t, as t -> 0: the straight line (to 1e-18 m/s).
            along = v * duration_s
            delta = along * np.array([math.cos(yaw + turn / 2), math.sin(yaw + turn / 2)])
        else:
            radius = v / w
            delta = radius * np.array(
                [math.sin(yaw + turn) - math.sin(yaw), math.cos(yaw) - math.cos(yaw + turn)]
            )
        return self._position_m + delta, yaw + turn

    def _advance_unicycle(self) -> None:
        # Swept clearance over four chords of the arc: each within v omega (tau/4)^2 / 8
        # of it (1.6 mm at 2.5 m/s, 2 rad/s, tau = 0.2 s).
        pieces = 4
        t0 = self.time_s
        start = self._position_m
        gap = math.inf
        for i in range(1, pieces + 1):
            end, _ = self._arc_end(self._step_s * i / pieces)
            dt = self._step_s / pieces
            gap = min(
                gap,
                self._swept_clearance_m(
                    t0_s=t0 + dt * (i - 1),
                    t1_s=t0 + dt * i,
                    start_m=start,
                    velocity_mps=(end - start) / dt,
                ),
            )
            start = end
        self.last_step_min_clearance_m = gap
        position, yaw = self._arc_end(self._step_s)
        self._position_m = position
        self._yaw_rad = math.atan2(math.sin(yaw), math.cos(yaw))
        self.step_index += 1
        self._step_start_speed_mps = self._speed_mps
        self._step_start_angular_radps = self._angular_radps

    def advance(self) -> None:
        """One step ``tau``: the robot moves at its velocity, obstacles follow their motion.

        Also records ``last_step_min_clearance_m``, the least signed clearance
        over the whole step (not only at its two instants): the robot moves
        linearly at its velocity and every obstacle follows its motion, which is
        linear between the instants where it changes (a waypoint, a pause, its
        start, its leaving). Exact for discs and, while the robot's centre
        stays outside a box or polygon, for those too; once the centre meets
        one, its depth is sampled every 1 cm of the relative motion, so the
        value is then within 5 mm of the true one (and below ``-radius``).
        """
        if self._diff_drive is not None:
            self._advance_unicycle()
            return
        self.last_step_min_clearance_m = self.min_clearance_over_step_m()
        self._position_m = self._position_m + self._velocity_mps * self._step_s
        self.step_index += 1
        self._step_start_velocity_mps = self._velocity_mps.copy()

    def min_clearance_over_step_m(
        self,
        *,
        time_s: float | None = None,
        start_m: Sequence[float] | None = None,
        velocity_mps: Sequence[float] | None = None,
    ) -> float:
        """Least signed clearance over one step ``[time_s, time_s + tau]`` (see :meth:`advance`).

        Args:
            time_s: when the step begins; default now.
            start_m: the robot's centre then; default where it is now.
            velocity_mps: its velocity over the step (not clamped); default the
                velocity set for the current step.
        """
        t0_s = self.time_s if time_s is None else time_s
        t1_s = t0_s + self._step_s
        start = self._position_m if start_m is None else np.asarray(start_m, dtype=np.float64)
        velocity = (
            self._velocity_mps
            if velocity_mps is None
            else np.asarray(velocity_mps, dtype=np.float64)
        )
        return self._swept_clearance_m(t0_s=t0_s, t1_s=t1_s, start_m=start, velocity_mps=velocity)

    def _swept_clearance_m(
        self, *, t0_s: float, t1_s: float, start_m: FloatArray, velocity_mps: FloatArray
    ) -> float:
        radius = self.scenario.robot.radius_m
        end_m = start_m + velocity_mps * (t1_s - t0_s)
        gap = math.inf
        for s in self._statics:
            assert s.vertices_m is not None
            gap = min(gap, segment_polygon_signed_m(start_m, end_m, s.vertices_m) - radius)
        for m in self._motions:
            if not m.present(t0_s):
                continue
            t_end = min(t1_s, m.leave_time_s)
            breaks = m.breaks_s()
            times = np.unique(
                np.concatenate([[t0_s, t_end], breaks[(breaks > t0_s) & (breaks < t_end)]])
            )
            half = half_extent_m(m.spec)
            for ta, tb in itertools.pairwise(times.tolist()):
                # The robot's centre relative to the obstacle's, linear over [ta, tb].
                a = start_m + velocity_mps * (ta - t0_s) - m.at(ta)[0]
                b = start_m + velocity_mps * (tb - t0_s) - m.at(tb)[0]
                if m.spec.shape == "disc":
                    d = float(point_segment_distances_m(np.zeros((1, 2)), a, b)[0])
                    gap = min(gap, d - float(half[0]) - radius)
                else:
                    outline = box_vertices(np.zeros(2), (float(half[0]) * 2, float(half[1]) * 2))
                    gap = min(gap, segment_polygon_signed_m(a, b, outline) - radius)
        return gap

    # --- obstacles -----------------------------------------------------------

    def obstacle_states(self, *, time_s: float | None = None) -> list[ObstacleState]:
        """Every obstacle, static ones first (file order), then the moving ones that
        have not left the world (``leave_at_end``), in file order.

        Args:
            time_s: when; default now (``time_s``).
        """
        t = self.time_s if time_s is None else time_s
        return [
            *self._statics,
            *(_moving_state(m, time_s=t) for m in self._motions if m.present(t)),
        ]

    # --- sensing -------------------------------------------------------------

    def scan(self) -> Scan:
        """A laser scan from the robot's centre now (draws the range noise)."""
        sensor = self.scenario.sensor
        origin = self._position_m
        ranges = np.full(sensor.beams, np.inf)
        angles = self._beam_angles_rad + self._yaw_rad
        directions = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # [B, 2] world
        states = [
            _moving_state(m, time_s=self.time_s) for m in self._motions if m.present(self.time_s)
        ]
        segments = [self._static_segments_m]
        segments += [edges(s.vertices_m) for s in states if s.vertices_m is not None]
        all_segments = np.concatenate(segments)
        if all_segments.shape[0]:
            ranges = np.minimum(
                ranges,
                ray_segment_distances_m(origin, directions, segments_m=all_segments).min(axis=1),
            )
        discs = [s for s in states if s.radius_m is not None]
        if discs:
            centers = np.stack([s.position_m for s in discs])
            radii = np.array([s.radius_m for s in discs], dtype=np.float64)
            ranges = np.minimum(
                ranges,
                ray_disc_distances_m(origin, directions, centers_m=centers, radii_m=radii).min(
                    axis=1
                ),
            )
        # Always draw the noise, so the random stream does not depend on what is hit.
        noise = self._rng.normal(0.0, sensor.range_noise_std_m, size=sensor.beams)
        hit = ranges <= sensor.range_m
        noisy = np.clip(np.where(hit, ranges, 0.0) + noise, 0.0, sensor.range_m)
        return Scan(
            angle_min_rad=self._angle_min_rad,
            angle_increment_rad=self._angle_increment_rad,
            range_min_m=0.0,
            range_max_m=sensor.range_m,
            ranges_m=np.where(hit, noisy, np.inf).astype(np.float32),
            x_m=float(origin[0]),
            y_m=float(origin[1]),
            yaw_rad=self._yaw_rad,
        )

    # --- outcome -------------------------------------------------------------

    def clearance_m(self) -> float:
        """Signed gap between the robot's disc and the nearest obstacle (``inf`` if none)."""
        point = self._position_m[None, :]
        gap = math.inf
        for s in self.obstacle_states():
            if s.radius_m is not None:
                d = float(np.hypot(*(self._position_m - s.position_m))) - s.radius_m
            else:
                assert s.vertices_m is not None
                d = float(polygon_boundary_distance_m(point, s.vertices_m)[0])
                if bool(point_in_polygon(point, s.vertices_m)[0]):
                    d = -d
            gap = min(gap, d - self.scenario.robot.radius_m)
        return gap

    def collision(self) -> bool:
        """Whether the robot's disc overlaps or touches any obstacle now."""
        return self.clearance_m() <= 0.0

    def collision_during_last_step(self) -> bool:
        """Whether the robot's disc overlapped or touched any obstacle at any
        instant of the last step (``last_step_min_clearance_m <= 0``)."""
        return self.last_step_min_clearance_m <= 0.0

    @property
    def goal_m(self) -> tuple[float, float]:
        """Where the robot is to go: the scenario's goal until :meth:`set_goal`."""
        return self._goal_m

    def set_goal(self, goal_m: tuple[float, float] | Sequence[float]) -> None:
        """Score the run against another goal from now on (same tolerance)."""
        x, y = (float(v) for v in goal_m)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"goal_m must be finite, got {goal_m!r}")
        self._goal_m = (x, y)

    def reached_goal(self) -> bool:
        dx = self._position_m[0] - self._goal_m[0]
        dy = self._position_m[1] - self._goal_m[1]
        return math.hypot(dx, dy) <= self.scenario.goal.tolerance_m

    def robot_in_bounds(self) -> bool:
        """Whether the robot's centre lies inside ``world.bounds_m``."""
        return self.scenario.world.contains(
            (float(self._position_m[0]), float(self._position_m[1]))
        )


def _static_state(obstacle: StaticObstacle) -> ObstacleState:
    if isinstance(obstacle, BoxObstacle):
        return ObstacleState(
            name=obstacle.name,
            moving=False,
            shape="box",
            position_m=_frozen(np.array(obstacle.center_m, dtype=np.float64)),
            velocity_mps=_frozen(np.zeros(2)),
            size_m=obstacle.size_m,
            yaw_rad=obstacle.yaw_rad,
            vertices_m=_frozen(np.array(obstacle.vertices_m(), dtype=np.float64)),
        )
    assert isinstance(obstacle, PolygonObstacle)
    vertices = np.array(obstacle.vertices_m, dtype=np.float64)
    return ObstacleState(
        name=obstacle.name,
        moving=False,
        shape="polygon",
        position_m=_frozen(centroid(vertices)),
        velocity_mps=_frozen(np.zeros(2)),
        vertices_m=_frozen(vertices),
    )


def _moving_state(motion: Motion, *, time_s: float) -> ObstacleState:
    position, velocity = motion.at(time_s)
    spec = motion.spec
    if spec.shape == "disc":
        return ObstacleState(
            name=spec.name,
            moving=True,
            shape="disc",
            position_m=_frozen(position),
            velocity_mps=_frozen(velocity),
            radius_m=spec.radius_m,
        )
    assert spec.size_m is not None
    return ObstacleState(
        name=spec.name,
        moving=True,
        shape="box",
        position_m=_frozen(position),
        velocity_mps=_frozen(velocity),
        size_m=spec.size_m,
        vertices_m=_frozen(box_vertices(position, spec.size_m)),
    )
