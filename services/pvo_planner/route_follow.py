"""A route as the control rule follows it: a polyline from the start to the goal, and
where a position stands on it.

:class:`Route` is what :class:`~services.pvo_planner.route.RoutePlanner` plans
(in the map's frame, the world / odometry frame). The control rule asks, every
decision, how far along it the robot is (:func:`progress_along_m`, through
:func:`project_onto_route`: the nearest point within a window of arc length, so
the projection neither slides back nor jumps to a later leg that passes close
by), how far off it (:func:`distance_to_route_m`), and where to aim
(:func:`lookahead_point`, :func:`point_at_m`). Pure numpy, no map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

__all__ = [
    "Point",
    "Route",
    "RouteProjection",
    "distance_to_route_m",
    "lookahead_point",
    "point_at_m",
    "progress_along_m",
    "project_onto_route",
]

Point: TypeAlias = tuple[float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class Route:
    """A polyline from the start to the goal in the map's (world / odometry) frame.

    Attributes:
        points_m: at least two points; the first is the start, the last the
            goal itself.
    """

    points_m: tuple[Point, ...]

    def __post_init__(self) -> None:
        points = tuple((float(x), float(y)) for x, y in self.points_m)
        if len(points) < 2:
            raise ValueError(f"a route needs at least 2 points, got {len(points)}")
        if not all(math.isfinite(x) and math.isfinite(y) for x, y in points):
            raise ValueError("route points must be finite")
        object.__setattr__(self, "points_m", points)

    @property
    def arc_lengths_m(self) -> tuple[float, ...]:
        """Arc length at every point, from 0 at the start to :attr:`length_m`."""
        total = 0.0
        out = [0.0]
        for (x0, y0), (x1, y1) in zip(self.points_m, self.points_m[1:], strict=False):
            total += math.hypot(x1 - x0, y1 - y0)
            out.append(total)
        return tuple(out)

    @property
    def length_m(self) -> float:
        return self.arc_lengths_m[-1]

    @property
    def goal_m(self) -> Point:
        return self.points_m[-1]


@dataclass(frozen=True, slots=True, kw_only=True)
class RouteProjection:
    """The nearest point of a route to a position.

    Attributes:
        arc_length_m: the point's arc length along the route (progress).
        distance_m: from the position to the point.
        point_m: the point itself.
    """

    arc_length_m: float
    distance_m: float
    point_m: Point


def project_onto_route(
    route: Route,
    position_m: Point,
    *,
    progress_m: float = 0.0,
    search_ahead_m: float = math.inf,
) -> RouteProjection:
    """The nearest point of the route with arc length in ``progress_m + [0, search_ahead_m]``.

    Passing the last progress keeps the projection from sliding back (a
    route that comes back near itself); a finite ``search_ahead_m`` keeps it
    from jumping ahead to a later leg that passes close by. Ties go to the
    smallest arc length.
    """
    if not (math.isfinite(progress_m) and search_ahead_m >= 0.0):
        raise ValueError(
            f"progress_m must be finite and search_ahead_m >= 0, got {progress_m}, {search_ahead_m}"
        )
    pts = np.asarray(route.points_m, dtype=np.float64)  # [P, 2]
    s = np.asarray(route.arc_lengths_m, dtype=np.float64)  # [P]
    lo = min(max(progress_m, 0.0), float(s[-1]))
    hi = min(lo + search_ahead_m, float(s[-1]))
    a, b = pts[:-1], pts[1:]  # [S, 2]
    seg = s[1:] - s[:-1]  # [S]
    p = np.asarray(position_m, dtype=np.float64)
    # Each segment's arc range clipped to [lo, hi], as fractions t of the segment.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = np.where(seg > 0.0, (lo - s[:-1]) / seg, 0.0)
        t_hi = np.where(seg > 0.0, (hi - s[:-1]) / seg, 0.0)
        t_near = np.where(seg > 0.0, np.sum((p - a) * (b - a), axis=1) / (seg * seg), 0.0)
    usable = (s[1:] >= lo) & (s[:-1] <= hi)  # [S]
    t = np.clip(t_near, np.clip(t_lo, 0.0, 1.0), np.clip(t_hi, 0.0, 1.0))
    foot = a + t[:, None] * (b - a)  # [S, 2]
    dist = np.where(usable, np.hypot(foot[:, 0] - p[0], foot[:, 1] - p[1]), np.inf)
    k = int(np.argmin(dist))
    return RouteProjection(
        arc_length_m=float(s[k] + t[k] * seg[k]),
        distance_m=float(dist[k]),
        point_m=(float(foot[k, 0]), float(foot[k, 1])),
    )


def progress_along_m(
    route: Route, position_m: Point, *, progress_m: float = 0.0, search_ahead_m: float = math.inf
) -> float:
    """Arc length of the position's projection onto the route (see :func:`project_onto_route`)."""
    return project_onto_route(
        route, position_m, progress_m=progress_m, search_ahead_m=search_ahead_m
    ).arc_length_m


def distance_to_route_m(
    route: Route, position_m: Point, *, progress_m: float = 0.0, search_ahead_m: float = math.inf
) -> float:
    """Distance from the position to its projection onto the route."""
    return project_onto_route(
        route, position_m, progress_m=progress_m, search_ahead_m=search_ahead_m
    ).distance_m


def point_at_m(route: Route, arc_length_m: float) -> Point:
    """The route's point at an arc length, clamped to the start and the goal."""
    s = route.arc_lengths_m
    if arc_length_m <= 0.0:
        return route.points_m[0]
    if arc_length_m >= s[-1]:
        return route.points_m[-1]
    k = int(np.searchsorted(np.asarray(s), arc_length_m, side="right")) - 1
    (x0, y0), (x1, y1) = route.points_m[k], route.points_m[k + 1]
    t = (arc_length_m - s[k]) / (s[k + 1] - s[k])
    return x0 + t * (x1 - x0), y0 + t * (y1 - y0)


def lookahead_point(
    route: Route,
    position_m: Point,
    *,
    lookahead_m: float,
    progress_m: float = 0.0,
    search_ahead_m: float = math.inf,
) -> Point:
    """The point ``lookahead_m`` further along the route than the position's projection.

    The goal itself once that is past the route's end.
    """
    if not (math.isfinite(lookahead_m) and lookahead_m >= 0.0):
        raise ValueError(f"lookahead_m must be finite and >= 0, got {lookahead_m}")
    here = progress_along_m(route, position_m, progress_m=progress_m, search_ahead_m=search_ahead_m)
    return point_at_m(route, here + lookahead_m)
