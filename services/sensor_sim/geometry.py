"""Plane geometry of the simulated world, vectorised: what the laser, the clearance
and the oracle ask of the obstacles' outlines.

* Rays against segments and circles (:func:`ray_segment_distances_m`,
  :func:`ray_disc_distances_m`): the laser's beams.
* Points against a polygon (:func:`point_in_polygon`,
  :func:`polygon_boundary_distance_m`): clearance, the oracle's rasterisation.
* A point moving along a segment against a polygon
  (:func:`segment_polygon_signed_m`): the swept clearance of one step, exact
  outside, its depth sampled every :data:`SWEEP_SAMPLE_M` once inside.
* Outlines: a box's corners, a polygon's edges and centroid.

Pure numpy; shapes in the docstrings, ``[.., 2]`` points in metres in the world
frame. :mod:`services.sensor_sim.world` states the conventions these serve.
"""

from __future__ import annotations

import math
from typing import Final, TypeAlias

import numpy as np
import numpy.typing as npt

__all__ = [
    "SWEEP_SAMPLE_M",
    "box_vertices",
    "centroid",
    "edges",
    "point_in_polygon",
    "point_segment_distances_m",
    "polygon_boundary_distance_m",
    "ray_disc_distances_m",
    "ray_segment_distances_m",
    "segment_polygon_signed_m",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]

# Denominators below this are parallel rays and edges; the edges next to a
# parallel one catch the beam instead.
_PARALLEL_EPS: Final = 1e-12
SWEEP_SAMPLE_M: Final = 0.01
"""Swept clearance: the relative displacement between two samples of a centre
that has met a box or polygon (the error bound is half of it)."""


# --- rays and polygons ----------------------------------------------------------


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ray_segment_distances_m(
    origin_m: FloatArray, directions: FloatArray, *, segments_m: FloatArray
) -> FloatArray:
    """Distance along each ray to each segment.

    Args:
        origin_m: ``[2]`` common origin of the rays.
        directions: ``[B, 2]`` unit directions.
        segments_m: ``[S, 2, 2]`` segments ``(start, end)``.

    Returns:
        ``[B, S]`` float64: ``t >= 0`` with ``origin + t * direction`` on the
        segment, ``+inf`` where the ray misses it (or runs parallel to it).
    """
    start = segments_m[:, 0, :]  # [S, 2]
    edge = segments_m[:, 1, :] - start  # [S, 2]
    w = start - origin_m  # [S, 2]
    d = directions[:, None, :]  # [B, 1, 2]
    denom = _cross(d, edge[None, :, :])  # [B, S]
    parallel = np.abs(denom) < _PARALLEL_EPS
    safe = np.where(parallel, 1.0, denom)
    t = _cross(w, edge)[None, :] / safe  # [B, S]
    u = _cross(w[None, :, :], d) / safe  # [B, S]
    hit = ~parallel & (t >= 0.0) & (u >= 0.0) & (u <= 1.0)
    return np.where(hit, t, np.inf)


def ray_disc_distances_m(
    origin_m: FloatArray, directions: FloatArray, *, centers_m: FloatArray, radii_m: FloatArray
) -> FloatArray:
    """Distance along each ray to the first crossing of each circle.

    Args:
        origin_m: ``[2]`` common origin of the rays.
        directions: ``[B, 2]`` unit directions.
        centers_m: ``[D, 2]`` disc centres.
        radii_m: ``[D]`` disc radii.

    Returns:
        ``[B, D]`` float64, ``+inf`` where the ray misses (a tangent ray hits).
    """
    f = origin_m[None, :] - centers_m  # [D, 2]
    b = directions @ f.T  # [B, D]
    c = np.sum(f * f, axis=1) - radii_m * radii_m  # [D]
    disc = b * b - c[None, :]
    root = np.sqrt(np.maximum(disc, 0.0))
    near, far = -b - root, -b + root
    t = np.where(near >= 0.0, near, far)
    return np.where((disc >= 0.0) & (t >= 0.0), t, np.inf)


def point_in_polygon(points_m: FloatArray, vertices_m: FloatArray) -> npt.NDArray[np.bool_]:
    """Crossing-number test, ``[M, 2]`` points against a ``[V, 2]`` polygon -> ``[M]`` bool."""
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    px, py = points_m[:, 0:1], points_m[:, 1:2]  # [M, 1]
    straddles = (a[None, :, 1] > py) != (b[None, :, 1] > py)  # [M, V]
    dy = b[:, 1] - a[:, 1]
    safe_dy = np.where(dy == 0.0, 1.0, dy)  # masked by `straddles` where 0
    x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[:, 0] - a[:, 0])[None, :] / safe_dy
    crossings = np.count_nonzero(straddles & (px < x_cross), axis=1)
    return (crossings % 2) == 1  # type: ignore[no-any-return]


def polygon_boundary_distance_m(points_m: FloatArray, vertices_m: FloatArray) -> FloatArray:
    """Distance from ``[M, 2]`` points to the outline of a ``[V, 2]`` polygon -> ``[M]``."""
    a = vertices_m[None, :, :]  # [1, V, 2]
    e = np.roll(vertices_m, -1, axis=0)[None, :, :] - a
    w = points_m[:, None, :] - a  # [M, V, 2]
    s = np.clip(np.sum(w * e, axis=2) / np.sum(e * e, axis=2), 0.0, 1.0)  # [M, V]
    gap = w - s[:, :, None] * e
    return np.sqrt(np.min(np.sum(gap * gap, axis=2), axis=1))  # type: ignore[no-any-return]


def edges(vertices_m: FloatArray) -> FloatArray:
    """``[V, 2]`` closed outline -> ``[V, 2, 2]`` segments."""
    return np.stack([vertices_m, np.roll(vertices_m, -1, axis=0)], axis=1)


def centroid(vertices_m: FloatArray) -> FloatArray:
    x, y = vertices_m[:, 0], vertices_m[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    w = x * yn - xn * y
    area = 0.5 * np.sum(w)
    return np.array([np.sum((x + xn) * w), np.sum((y + yn) * w)]) / (6.0 * area)


def box_vertices(center_m: FloatArray, size_m: tuple[float, float]) -> FloatArray:
    hw, hh = size_m[0] / 2.0, size_m[1] / 2.0
    corners: FloatArray = center_m + np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
    return corners


# --- swept clearance -------------------------------------------------------------


def point_segment_distances_m(points_m: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from ``[M, 2]`` points to the segment ``a``-``b`` -> ``[M]``."""
    d = b - a
    dd = float(d @ d)
    s = np.zeros(len(points_m)) if dd == 0.0 else np.clip((points_m - a) @ d / dd, 0.0, 1.0)
    gap = points_m - (a + s[:, None] * d)  # [M, 2]
    return np.hypot(gap[:, 0], gap[:, 1])


def _segment_meets_edges(a: FloatArray, b: FloatArray, vertices_m: FloatArray) -> bool:
    """Whether the closed segment ``a``-``b`` meets any edge of a ``[V, 2]`` outline."""
    c, e = vertices_m, np.roll(vertices_m, -1, axis=0)  # [V, 2]
    d = b - a
    o1 = _cross(d, c - a)  # [V]
    o2 = _cross(d, e - a)
    o3 = _cross(e - c, a - c)
    o4 = _cross(e - c, b - c)
    proper = (o1 * o2 <= 0.0) & (o3 * o4 <= 0.0)
    # Collinear overlaps pass the test above only if the extents overlap too.
    collinear = (o1 == 0.0) & (o2 == 0.0) & (o3 == 0.0) & (o4 == 0.0)
    if np.any(collinear):
        lo = np.minimum(a, b)
        hi = np.maximum(a, b)
        seg_lo, seg_hi = np.minimum(c, e), np.maximum(c, e)
        overlap = np.all((seg_lo <= hi) & (lo <= seg_hi), axis=1)
        proper = np.where(collinear, overlap, proper)
    return bool(np.any(proper))


def segment_polygon_signed_m(a: FloatArray, b: FloatArray, vertices_m: FloatArray) -> float:
    """Least signed distance from a point moving along ``a``-``b`` to a polygon.

    Positive outside (exact: the segment-to-outline distance), negative inside
    (minus the depth below the outline). Where the point meets or enters the
    polygon the depth is sampled every ``SWEEP_SAMPLE_M`` along the segment,
    endpoints included, so it is within half of that of the true least value;
    the result is then ``<= 0`` in any case.
    """
    ends = np.stack([a, b])  # [2, 2]
    inside = point_in_polygon(ends, vertices_m)
    if not inside.any() and not _segment_meets_edges(a, b, vertices_m):
        return min(
            float(polygon_boundary_distance_m(ends, vertices_m).min()),
            float(point_segment_distances_m(vertices_m, a, b).min()),
        )
    n = max(2, math.ceil(float(np.hypot(*(b - a))) / SWEEP_SAMPLE_M) + 1)
    points = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)  # [n, 2]
    depth = polygon_boundary_distance_m(points, vertices_m)
    signed = np.where(point_in_polygon(points, vertices_m), -depth, depth)
    return min(0.0, float(signed.min()))
