"""Slow, obvious per-cell reference of the PVO (eqs. (5)-(9)), for tests and benchmarks only.

It re-derives the geometry independently of ``pvo``: the distance between the
swept segment ``(t-1) v' -> t v'`` and each cell's square is measured through
the square's four edges (segment-segment distances), not through the slab
test and vertex distances the kernel uses, and it never uses the
``SO_t = SO_1 + (t-1) v'`` translation, the plan cache or the sparse object
path: for every ``(v_r, t, n)`` it visits every cell of the grid.

One ``(v_r, t, n)`` costs a few hundred milliseconds on a 128 x 128 grid, so a
whole map takes hours: ``tests/reference`` runs it on grids of a few hundred
cells, and ``pvonav bench`` times :func:`reference_bin_maxima` on a few
``(v_r, t, n)`` and extrapolates. Never call it on the hot path.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.pvo_planner.pvo import TOUCH_TOLERANCE_CELLS
from shared.geometry import GridGeometry

__all__ = [
    "reference_bin_maxima",
    "reference_collision_terms",
    "reference_exclusive_terms",
    "reference_segment_square",
]

Point = tuple[float, float]
Segment = tuple[Point, Point]

_FloatArray = npt.NDArray[np.float64]
_IntArray = npt.NDArray[np.int64]


def _point_segment(p: Point, a: Point, b: Point) -> float:
    ex, ey = b[0] - a[0], b[1] - a[1]
    length2 = ex * ex + ey * ey
    if length2 == 0.0:
        return math.hypot(p[0] - a[0], p[1] - a[1])
    s = ((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / length2
    s = min(1.0, max(0.0, s))
    return math.hypot(a[0] + s * ex - p[0], a[1] + s * ey - p[1])


def _cross(o: Point, a: Point, b: Point) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _on_segment(p: Point, a: Point, b: Point) -> bool:
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def _segments_intersect(p: Segment, q: Segment) -> bool:
    (p1, p2), (q1, q2) = p, q
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and _on_segment(p1, q1, q2))
        or (d2 == 0 and _on_segment(p2, q1, q2))
        or (d3 == 0 and _on_segment(q1, p1, p2))
        or (d4 == 0 and _on_segment(q2, p1, p2))
    )


def _segment_segment(p: Segment, q: Segment) -> float:
    if _segments_intersect(p, q):
        return 0.0
    (p1, p2), (q1, q2) = p, q
    return min(
        _point_segment(p1, q1, q2),
        _point_segment(p2, q1, q2),
        _point_segment(q1, p1, p2),
        _point_segment(q2, p1, p2),
    )


def reference_segment_square(a: Point, b: Point, center: Point) -> float:
    """Distance from segment a-b to the closed unit square at ``center``, via its edges."""
    cx, cy = center
    # A segment starting inside the square meets no edge when it stays inside.
    if abs(a[0] - cx) <= 0.5 and abs(a[1] - cy) <= 0.5:
        return 0.0
    corners = [
        (cx - 0.5, cy - 0.5),
        (cx + 0.5, cy - 0.5),
        (cx + 0.5, cy + 0.5),
        (cx - 0.5, cy + 0.5),
    ]
    return min(_segment_segment((a, b), (corners[i], corners[(i + 1) % 4])) for i in range(4))


def reference_bin_maxima(
    occupancy: _FloatArray,
    velocity_pdf: _FloatArray,
    labels: _IntArray,
    *,
    num_objects: int,
    geometry: GridGeometry,
    robot_velocity: tuple[int, int],
    step: int,
    bin_index: int,
    robot_radius_cells: float,
    robot_offset: tuple[int, int] = (0, 0),
) -> list[float]:
    """Eqs. (5)-(6) for one ``(v_r, t, n)``: ``max_o J_n(o)`` per object, over every cell.

    Args:
        occupancy: ``[X, Y]`` ``P_o(Occ)``.
        velocity_pdf: ``[N, X, Y]`` ``P_o(v_n)``, bins vx-major.
        labels: ``[X, Y]`` -1 free, 0 unknown, 1..K objects, K+1 robot.
        num_objects: ``K``.
        geometry: the grid.
        robot_velocity: ``v_r`` in cells per step.
        step: ``t >= 1``.
        bin_index: ``n``.
        robot_radius_cells: ``rho``.
        robot_offset: where the robot starts, cells from the centre cell.

    Returns:
        ``K + 1`` maxima, index ``k`` for label ``k`` (0 = unknown space).
    """
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    vbx, vby = (int(c) for c in geometry.velocity_bins()[bin_index])
    vpx = float(robot_velocity[0] - vbx)
    vpy = float(robot_velocity[1] - vby)
    sx, sy = float(robot_offset[0]), float(robot_offset[1])
    a = (sx + (step - 1) * vpx, sy + (step - 1) * vpy)
    b = (sx + step * vpx, sy + step * vpy)
    best = [0.0] * (num_objects + 1)
    for ix in range(nx):
        for iy in range(ny):
            k = int(labels[ix, iy])
            if k < 0 or k > num_objects:
                continue  # free or robot
            d = reference_segment_square(a, b, (float(ix - cx), float(iy - cy)))
            if d <= robot_radius_cells + TOUCH_TOLERANCE_CELLS:
                j = float(occupancy[ix, iy]) * float(velocity_pdf[bin_index, ix, iy])
                best[k] = max(best[k], j)
    return best


def reference_collision_terms(
    occupancy: _FloatArray,
    velocity_pdf: _FloatArray,
    labels: _IntArray,
    *,
    num_objects: int,
    geometry: GridGeometry,
    robot_velocities: _IntArray,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets: _IntArray | None = None,
) -> tuple[_FloatArray, _FloatArray]:
    """Slow PVO: loops over r, t, n and every cell.

    Args:
        occupancy, velocity_pdf, labels, num_objects, geometry, robot_radius_cells:
            as :func:`reference_bin_maxima`.
        robot_velocities: ``[R, 2]`` int64 candidate ``(vx, vy)``.
        horizon_steps: ``T``.
        robot_offsets: ``[R, 2]`` int64 start of each motion (default all 0).

    Returns:
        ``(P_t(k) [R, T, K+1], P_{0:t} [R, T])``, float64.
    """
    num_r = robot_velocities.shape[0]
    num_n = geometry.num_velocity_bins
    per_object = np.zeros((num_r, horizon_steps, num_objects + 1))
    for r in range(num_r):
        v_r = (int(robot_velocities[r, 0]), int(robot_velocities[r, 1]))
        s_r = (
            (0, 0)
            if robot_offsets is None
            else (int(robot_offsets[r, 0]), int(robot_offsets[r, 1]))
        )
        for t in range(1, horizon_steps + 1):
            for n in range(num_n):
                best = reference_bin_maxima(
                    occupancy,
                    velocity_pdf,
                    labels,
                    num_objects=num_objects,
                    geometry=geometry,
                    robot_velocity=v_r,
                    step=t,
                    bin_index=n,
                    robot_radius_cells=robot_radius_cells,
                    robot_offset=s_r,
                )
                for k in range(num_objects + 1):
                    per_object[r, t - 1, k] += best[k]  # eq. (7)
    per_object = np.minimum(per_object, 1.0)
    cumulative = np.zeros((num_r, horizon_steps))
    for r in range(num_r):
        previous = 0.0
        for t in range(horizon_steps):
            p_t = 1.0 - float(np.prod(1.0 - per_object[r, t]))  # eq. (8)
            previous = previous + (1.0 - previous) * p_t  # eq. (9)
            cumulative[r, t] = previous
    return per_object, cumulative


def reference_exclusive_terms(
    occupancy: _FloatArray,
    velocity_pdf: _FloatArray,
    labels: _IntArray,
    *,
    num_objects: int,
    geometry: GridGeometry,
    robot_velocities: _IntArray,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets: _IntArray | None = None,
) -> tuple[_FloatArray, _FloatArray]:
    """Slow ``P_{0:t}(k)`` and ``P_{t:T}(k)`` counting each (object, velocity) once over steps.

    ``prefix[r, t, k] = min(1, sum_n max_{s <= t} max_o J_n(o))`` and ``suffix``
    over ``s >= t``, by loops over every ``(r, n)``, step and cell.
    """
    num_r = robot_velocities.shape[0]
    num_n = geometry.num_velocity_bins
    prefix = np.zeros((num_r, horizon_steps, num_objects + 1))
    suffix = np.zeros((num_r, horizon_steps, num_objects + 1))
    for r in range(num_r):
        v_r = (int(robot_velocities[r, 0]), int(robot_velocities[r, 1]))
        s_r = (
            (0, 0)
            if robot_offsets is None
            else (int(robot_offsets[r, 0]), int(robot_offsets[r, 1]))
        )
        for n in range(num_n):
            best = [
                reference_bin_maxima(
                    occupancy,
                    velocity_pdf,
                    labels,
                    num_objects=num_objects,
                    geometry=geometry,
                    robot_velocity=v_r,
                    step=t,
                    bin_index=n,
                    robot_radius_cells=robot_radius_cells,
                    robot_offset=s_r,
                )
                for t in range(1, horizon_steps + 1)
            ]  # [T][K+1]
            for t in range(horizon_steps):
                for k in range(num_objects + 1):
                    prefix[r, t, k] += max(best[s][k] for s in range(t + 1))
                    suffix[r, t, k] += max(best[s][k] for s in range(t, horizon_steps))
    return np.minimum(prefix, 1.0), np.minimum(suffix, 1.0)


def reference_path_bin_maxima(
    occupancy: _FloatArray,
    velocity_pdf: _FloatArray,
    labels: _IntArray,
    *,
    num_objects: int,
    geometry: GridGeometry,
    path: list[tuple[int, int]],
    step: int,
    bin_index: int,
    robot_radius_cells: float,
    standing: bool = False,
) -> list[float]:
    """Eqs. (5)-(6) for one step of a path, one velocity bin: ``max_o J_n(o)`` per object.

    The robot is at ``path[t]`` (cells from the centre cell) at step ``t`` and moves
    in a straight line between steps; relative to a cell moving at ``v_n`` it
    sweeps ``path[step-1] - (step-1) v_n`` to ``path[step] - step v_n``.
    ``standing``: unknown space (label 0) does not count.
    """
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    vbx, vby = (int(c) for c in geometry.velocity_bins()[bin_index])
    a = (float(path[step - 1][0] - (step - 1) * vbx), float(path[step - 1][1] - (step - 1) * vby))
    b = (float(path[step][0] - step * vbx), float(path[step][1] - step * vby))
    best = [0.0] * (num_objects + 1)
    for ix in range(nx):
        for iy in range(ny):
            k = int(labels[ix, iy])
            if k < 0 or k > num_objects or (standing and k == 0):
                continue
            d = reference_segment_square(a, b, (float(ix - cx), float(iy - cy)))
            if d <= robot_radius_cells + TOUCH_TOLERANCE_CELLS:
                j = float(occupancy[ix, iy]) * float(velocity_pdf[bin_index, ix, iy])
                best[k] = max(best[k], j)
    return best
