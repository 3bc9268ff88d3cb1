"""How a moving obstacle moves: its start, its path and pauses, and when it leaves.

A :class:`Motion` is one moving obstacle of a scenario with its start jitter
applied, built once per run (:meth:`Motion.build`) and asked where the obstacle
is at a time (:meth:`Motion.at`), whether it is still in the world
(:meth:`Motion.present`) and where its motion changes (:meth:`Motion.breaks_s`,
for the swept clearance). The rules (waiting before ``start_time_s``, pauses at
waypoints, ``leave_at_end``, the jitter along the path) are stated with the
world's in :mod:`services.sensor_sim.world`. Pure numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, TypeAlias

import numpy as np
import numpy.typing as npt

from shared.scenario import MovingObstacle

__all__ = ["Motion", "half_extent_m"]

FloatArray: TypeAlias = npt.NDArray[np.float64]

# Time is step_index * tau, which misses a start time on paper by rounding
# (3 * 0.2 = 0.6000000000000001): a start within this is on time.
_TIME_EPS_S: Final = 1e-9
# Golden-section and bisection steps for when a constant-velocity shape leaves
# the bounds: 0.618**100 and 2**-100 of the interval, far below float rounding.
_SEARCH_ITERATIONS: Final = 100


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Motion:
    """A moving obstacle's motion, jitter applied.

    Constant velocity: ``points_m`` is ``[1, 2]`` (the jittered start) and
    ``velocity_mps`` is set. Path: ``points_m`` ``[P, 2]`` with times
    ``times_s`` ``[P]`` (strictly increasing) measured on the path's own
    clock, a pause being a knot repeated at a later time, and the obstacle is
    at path time ``path_start_s`` when it starts moving. Between knots the
    motion is linear in time. ``leave_time_s`` is the world time from which
    the obstacle is gone (``inf``: never).
    """

    spec: MovingObstacle
    points_m: FloatArray
    times_s: FloatArray
    path_start_s: float
    velocity_mps: FloatArray | None
    leave_time_s: float

    @staticmethod
    def build(
        spec: MovingObstacle, *, offset_m: float, bounds_m: tuple[float, float, float, float]
    ) -> Motion:
        start = np.array(spec.start_m, dtype=np.float64)
        if spec.velocity_mps is not None:
            v = np.array(spec.velocity_mps, dtype=np.float64)
            speed = float(np.hypot(v[0], v[1]))
            shift = v / speed * offset_m if speed > 0.0 else np.zeros(2)
            start = start + shift
            leave_s = math.inf
            if spec.leave_at_end:
                leave_s = spec.start_time_s + _exit_elapsed_s(spec, start, v, bounds_m=bounds_m)
            return Motion(
                spec=spec,
                points_m=start[None, :],
                times_s=np.zeros(1),
                path_start_s=0.0,
                velocity_mps=v,
                leave_time_s=leave_s,
            )
        points = np.array([spec.start_m, *spec.waypoints_m], dtype=np.float64)  # [P, 2]
        speeds = np.array(spec.speeds_mps, dtype=np.float64)  # [P-1]
        pauses = np.array(spec.pauses_s or (0.0,) * len(spec.waypoints_m), dtype=np.float64)
        if offset_m < 0.0:
            # Extend the path backwards along its first segment.
            first = points[1] - points[0]
            points = np.concatenate([points[:1] + first / np.hypot(*first) * offset_m, points])
            speeds = np.concatenate([speeds[:1], speeds])
            pauses = np.concatenate([[0.0], pauses])
        knots, times, arcs = [points[0]], [0.0], [0.0]
        for i in range(len(speeds)):
            length = float(np.hypot(*(points[i + 1] - points[i])))
            knots.append(points[i + 1])
            times.append(times[-1] + length / float(speeds[i]))
            arcs.append(arcs[-1] + length)
            if pauses[i] > 0.0:
                knots.append(points[i + 1])
                times.append(times[-1] + float(pauses[i]))
                arcs.append(arcs[-1])
        times_s = np.array(times)
        path_start_s = _time_at_arc(max(offset_m, 0.0), arcs=arcs, times=times)
        leave_s = math.inf
        if spec.leave_at_end:
            leave_s = spec.start_time_s + max(float(times_s[-1]) - path_start_s, 0.0)
        return Motion(
            spec=spec,
            points_m=np.array(knots),
            times_s=times_s,
            path_start_s=path_start_s,
            velocity_mps=None,
            leave_time_s=leave_s,
        )

    def present(self, time_s: float) -> bool:
        """Whether the obstacle is still in the world at ``time_s``."""
        return time_s < self.leave_time_s - _TIME_EPS_S

    def breaks_s(self) -> FloatArray:
        """``[K]`` world times where the motion changes (it is linear between them)."""
        start = self.spec.start_time_s
        knots = start + self.times_s[self.times_s > self.path_start_s] - self.path_start_s
        return np.array([start, *knots.tolist(), self.leave_time_s])

    def at(self, time_s: float) -> tuple[FloatArray, FloatArray]:
        """Position and velocity ``([2], [2])`` at ``time_s``."""
        elapsed_s = time_s - self.spec.start_time_s
        moving = elapsed_s >= -_TIME_EPS_S
        if self.velocity_mps is not None:
            position = self.points_m[0] + self.velocity_mps * max(elapsed_s, 0.0)
            return position, self.velocity_mps.copy() if moving else np.zeros(2)
        t = min(self.path_start_s + max(elapsed_s, 0.0), float(self.times_s[-1]))
        position = np.array(
            [
                np.interp(t, self.times_s, self.points_m[:, 0]),
                np.interp(t, self.times_s, self.points_m[:, 1]),
            ]
        )
        if not moving or t >= self.times_s[-1]:
            return position, np.zeros(2)
        k = int(np.searchsorted(self.times_s, t, side="right")) - 1
        velocity = (self.points_m[k + 1] - self.points_m[k]) / (
            self.times_s[k + 1] - self.times_s[k]
        )
        return position, velocity


def _time_at_arc(arc_m: float, *, arcs: Sequence[float], times: Sequence[float]) -> float:
    """Path time at which the path first reaches arc length ``arc_m``: a start that
    far along skips the pauses before it, and still takes one at the point itself."""
    if arc_m <= 0.0:
        return 0.0
    for k in range(len(arcs) - 1):
        if arcs[k + 1] > arcs[k] and arcs[k + 1] >= arc_m:
            fraction = (arc_m - arcs[k]) / (arcs[k + 1] - arcs[k])
            return times[k] + max(fraction, 0.0) * (times[k + 1] - times[k])
    return times[-1]


def half_extent_m(spec: MovingObstacle) -> FloatArray:
    """``[2]`` half the extent of a moving obstacle's shape along x and y."""
    if spec.shape == "disc":
        assert spec.radius_m is not None
        return np.array([spec.radius_m, spec.radius_m], dtype=np.float64)
    assert spec.size_m is not None
    return np.array(spec.size_m, dtype=np.float64) / 2.0


def _shape_gap_to_bounds_m(
    spec: MovingObstacle, center_m: FloatArray, *, bounds_m: tuple[float, float, float, float]
) -> float:
    """Distance from a moving obstacle's shape to the bounds' rectangle (0: they meet)."""
    xmin, ymin, xmax, ymax = bounds_m
    half = half_extent_m(spec)
    lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
    if spec.shape == "box":
        gaps = np.maximum(np.maximum(lo - (center_m + half), (center_m - half) - hi), 0.0)
        return float(np.hypot(*gaps))
    outside = np.maximum(np.maximum(lo - center_m, center_m - hi), 0.0)
    return max(float(np.hypot(*outside)) - float(half[0]), 0.0)


def _exit_elapsed_s(
    spec: MovingObstacle,
    start_m: FloatArray,
    velocity_mps: FloatArray,
    *,
    bounds_m: tuple[float, float, float, float],
) -> float:
    """Time after its start at which a constant-velocity shape leaves the bounds for good.

    The shape meets the bounds over one interval of time (the gap is convex in
    time: a convex set moving on a line against a convex set); this is its end,
    ``0`` where the shape never meets them, ``inf`` where it never leaves.
    """
    xmin, ymin, xmax, ymax = bounds_m
    half = half_extent_m(spec)
    # The interval on each axis where the shape's extent overlaps the bounds' (an
    # outer bound of the true interval for a disc, exact for a box).
    t_in, t_out = 0.0, math.inf
    for axis, (lo, hi) in enumerate(((xmin, xmax), (ymin, ymax))):
        c, v, h = float(start_m[axis]), float(velocity_mps[axis]), float(half[axis])
        if v == 0.0:
            if not lo - h <= c <= hi + h:
                return 0.0
            continue
        a, b = sorted(((lo - h - c) / v, (hi + h - c) / v))
        t_in, t_out = max(t_in, a), min(t_out, b)
    if t_in > t_out:
        return 0.0
    if math.isinf(t_out) or spec.shape == "box":
        return t_out

    def gap(t: float) -> float:
        return _shape_gap_to_bounds_m(spec, start_m + velocity_mps * t, bounds_m=bounds_m)

    # Convex gap: golden-section for where it is least, then bisection for its end.
    a, b = t_in, t_out
    for _ in range(_SEARCH_ITERATIONS):
        m1, m2 = a + (b - a) * 0.382, a + (b - a) * 0.618
        a, b = (a, m2) if gap(m1) <= gap(m2) else (m1, b)
    t_min = 0.5 * (a + b)
    if gap(t_min) > 0.0:
        return 0.0
    a, b = t_min, t_out
    for _ in range(_SEARCH_ITERATIONS):
        mid = 0.5 * (a + b)
        a, b = (mid, b) if gap(mid) <= 0.0 else (a, mid)
    return b
