"""The static world as the robot knows it: a boolean occupancy map for global routing.

A :class:`StaticMap` is a world-aligned grid of square cells, indexed
``[ix, iy]`` with world x first like every grid of the project
(``shared.geometry``). ``origin_m`` is the world position of the *centre* of
cell ``[0, 0]``, so cell ``(ix, iy)`` covers the square of side
``resolution_m`` centred on ``origin_m + (ix, iy) * resolution_m``, and a
point's cell is ``floor((p - origin_m) / resolution_m + 0.5)``, the rule
``GridGeometry.world_to_index`` uses. A map holds no notion of "unknown": a
cell is occupied (the route may not use it) or not.

Two sources:

* :func:`static_map_from_scenario` rasterises a scenario's static obstacles
  over ``world.bounds_m``. Its cells sit on the world lattice the robot's grid
  uses (centres at whole multiples of the resolution), so a cell the BOF sees
  maps onto one cell here. A cell is occupied if an obstacle covers part of
  it with positive area (touching an edge does not count), or if part of it
  with positive area lies outside the world's bounds: the robot must not
  leave them.
* :func:`shared.map_server.load_map_server` reads the ROS map_server format
  (a YAML file and an image); :mod:`shared.map_server` states its semantics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final, TypeAlias

import numpy as np
import numpy.typing as npt

from shared.scenario import BoxObstacle, Scenario, StaticObstacle

__all__ = ["StaticMap", "static_map_from_scenario"]

BoolArray: TypeAlias = npt.NDArray[np.bool_]
FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.int64]

# A cell "covers" an obstacle only with positive area: the square is shrunk by
# this much so that an obstacle edge lying on a cell boundary does not mark
# the neighbouring cell. Far below any map's resolution, far above rounding.
_EDGE_EPS_M: Final = 1e-9


# --- the map ------------------------------------------------------------------


# eq=False: the generated __eq__ would compare arrays with `==`, ambiguous for numpy.
@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StaticMap:
    """A world-aligned boolean occupancy map (see the module doc for conventions).

    The array is copied and made read-only on construction, so a map never
    changes: the ``with_*`` methods return new maps.

    Attributes:
        occupied: ``(ndarray[X, Y], bool)`` indexed ``[ix, iy]``; True where a
            route may not go.
        origin_m: world position of the centre of cell ``[0, 0]``.
        resolution_m: side of a square cell.
    """

    occupied: BoolArray
    origin_m: tuple[float, float]
    resolution_m: float

    def __post_init__(self) -> None:
        occupied = self.occupied
        if not isinstance(occupied, np.ndarray) or occupied.dtype != np.bool_:
            raise ValueError(
                f"occupied must be a numpy bool array, got {type(occupied).__name__}"
                + (f" of {occupied.dtype}" if isinstance(occupied, np.ndarray) else "")
            )
        if occupied.ndim != 2 or occupied.shape[0] < 1 or occupied.shape[1] < 1:
            raise ValueError(f"occupied must be [X, Y] with X, Y >= 1, got {occupied.shape}")
        if len(self.origin_m) != 2 or not all(math.isfinite(v) for v in self.origin_m):
            raise ValueError(f"origin_m must be two finite numbers, got {self.origin_m}")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0.0):
            raise ValueError(f"resolution_m must be finite and > 0, got {self.resolution_m}")
        frozen = np.array(occupied, dtype=np.bool_, copy=True)
        frozen.setflags(write=False)
        object.__setattr__(self, "occupied", frozen)
        object.__setattr__(self, "origin_m", (float(self.origin_m[0]), float(self.origin_m[1])))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    @property
    def size_cells(self) -> tuple[int, int]:
        """``(X, Y)``."""
        return int(self.occupied.shape[0]), int(self.occupied.shape[1])

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """Outer edges of the map, ``(xmin, ymin, xmax, ymax)``."""
        h = 0.5 * self.resolution_m
        nx, ny = self.size_cells
        x0, y0 = self.origin_m
        return (
            x0 - h,
            y0 - h,
            x0 + (nx - 1) * self.resolution_m + h,
            y0 + (ny - 1) * self.resolution_m + h,
        )

    def cells_of(self, points_m: npt.ArrayLike) -> IntArray:
        """Cells holding world points, ``[..., 2]`` -> ``[..., 2]`` int64 (may lie outside)."""
        p = np.asarray(points_m, dtype=np.float64)
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(f"points_m must be [..., 2], got shape {p.shape}")
        origin = np.array(self.origin_m, dtype=np.float64)
        cells: IntArray = np.floor((p - origin) / self.resolution_m + 0.5).astype(np.int64)
        return cells

    def cell_of(self, point_m: tuple[float, float]) -> tuple[int, int]:
        """The cell ``(ix, iy)`` holding a world point (may lie outside the map)."""
        c = self.cells_of(np.asarray(point_m, dtype=np.float64))
        return int(c[0]), int(c[1])

    def center_m(self, ix: int, iy: int) -> tuple[float, float]:
        """World position of a cell's centre (any cell, inside the map or not)."""
        q = self.resolution_m
        return self.origin_m[0] + ix * q, self.origin_m[1] + iy * q

    def contains_cell(self, ix: int, iy: int) -> bool:
        nx, ny = self.size_cells
        return 0 <= ix < nx and 0 <= iy < ny

    def is_occupied_at(self, point_m: tuple[float, float]) -> bool:
        """Whether a world point's cell is occupied; outside the map counts as occupied."""
        ix, iy = self.cell_of(point_m)
        return not self.contains_cell(ix, iy) or bool(self.occupied[ix, iy])

    def with_occupied(self, mask_or_cells: npt.ArrayLike) -> StaticMap:
        """This map with more cells occupied (the union).

        Args:
            mask_or_cells: an ``(ndarray[X, Y], bool)`` mask of this map's
                shape, or ``(ndarray[M, 2], int)`` cells ``(ix, iy)``; cells
                outside the map are dropped (outside already counts as
                occupied).

        Returns:
            A new map, or this one when no cell changes (so a caller may
            compare maps by identity to skip work).
        """
        given = np.asarray(mask_or_cells)
        if given.dtype == np.bool_:
            if given.shape != self.occupied.shape:
                raise ValueError(f"mask shape {given.shape} != the map's {self.occupied.shape}")
            added = given & ~self.occupied
        else:
            if given.size == 0:
                return self
            if not np.issubdtype(given.dtype, np.integer) or given.ndim != 2 or given.shape[1] != 2:
                raise ValueError(
                    "mask_or_cells must be a bool mask [X, Y] or integer cells [M, 2], "
                    f"got {given.dtype} of shape {given.shape}"
                )
            nx, ny = self.size_cells
            inside = (
                (given[:, 0] >= 0) & (given[:, 0] < nx) & (given[:, 1] >= 0) & (given[:, 1] < ny)
            )
            cells = given[inside]
            added = np.zeros_like(self.occupied)
            added[cells[:, 0], cells[:, 1]] = True
            added &= ~self.occupied
        if not added.any():
            return self
        return StaticMap(
            occupied=self.occupied | added, origin_m=self.origin_m, resolution_m=self.resolution_m
        )

    def with_occupied_points(self, points_m: npt.ArrayLike) -> StaticMap:
        """This map with the cells holding world points ``[M, 2]`` occupied.

        Points outside the map are dropped; returns this map when no cell
        changes (see :meth:`with_occupied`).
        """
        p = np.asarray(points_m, dtype=np.float64)
        if p.size == 0:
            return self
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points_m must be [M, 2], got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points_m must be finite")
        return self.with_occupied(self.cells_of(p))


# --- from a scenario ----------------------------------------------------------------


def static_map_from_scenario(scenario: Scenario, *, resolution_m: float | None = None) -> StaticMap:
    """Rasterise a scenario's static obstacles over its world bounds.

    Args:
        scenario: the experiment; only ``world`` and ``static_obstacles`` are read.
        resolution_m: cell side; default the scenario's grid cell size, so
            the map's cells are the robot grid's world cells.

    Returns:
        A map whose cell centres are whole multiples of ``resolution_m`` and
        which covers ``world.bounds_m``; cells an obstacle overlaps with
        positive area, and cells reaching past the bounds, are occupied.
    """
    q = scenario.grid.cell_size_m if resolution_m is None else resolution_m
    if not (math.isfinite(q) and q > 0.0):
        raise ValueError(f"resolution_m must be finite and > 0, got {resolution_m}")
    xmin, ymin, xmax, ymax = scenario.world.bounds_m
    # Every cell with part of its area inside the bounds: centres within half a cell of them.
    i0, j0 = math.floor(xmin / q - 0.5) + 1, math.floor(ymin / q - 0.5) + 1
    i1, j1 = math.ceil(xmax / q + 0.5) - 1, math.ceil(ymax / q + 0.5) - 1
    xs = np.arange(i0, i1 + 1, dtype=np.float64) * q  # [X] cell centres
    ys = np.arange(j0, j1 + 1, dtype=np.float64) * q  # [Y]
    half = 0.5 * q - _EDGE_EPS_M
    occupied = np.zeros((xs.size, ys.size), dtype=np.bool_)
    # Cells with part of their area outside the bounds.
    occupied[(xs - half < xmin) | (xs + half > xmax), :] = True
    occupied[:, (ys - half < ymin) | (ys + half > ymax)] = True
    for obstacle in scenario.static_obstacles:
        occupied |= _obstacle_mask(obstacle, xs_m=xs, ys_m=ys, half_m=half)
    return StaticMap(occupied=occupied, origin_m=(i0 * q, j0 * q), resolution_m=q)


def _vertices(obstacle: StaticObstacle) -> FloatArray:
    raw = obstacle.vertices_m() if isinstance(obstacle, BoxObstacle) else obstacle.vertices_m
    return np.asarray(raw, dtype=np.float64)


def _obstacle_mask(
    obstacle: StaticObstacle, *, xs_m: FloatArray, ys_m: FloatArray, half_m: float
) -> BoolArray:
    """Cells ``[X, Y]`` whose (shrunk) squares meet a polygon's interior."""
    vertices = _vertices(obstacle)  # [V, 2]
    mask = np.zeros((xs_m.size, ys_m.size), dtype=np.bool_)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    # Only cells under the polygon's bounding box can meet it.
    cols = np.flatnonzero((xs_m + half_m > lo[0]) & (xs_m - half_m < hi[0]))
    rows = np.flatnonzero((ys_m + half_m > lo[1]) & (ys_m - half_m < hi[1]))
    if cols.size == 0 or rows.size == 0:
        return mask
    cx, cy = np.meshgrid(xs_m[cols], ys_m[rows], indexing="ij")
    centers = np.stack([cx.ravel(), cy.ravel()], axis=1)  # [M, 2]
    # A square meets the interior iff its centre is inside, or an edge of the
    # polygon crosses it (then interior lies on one side of that edge within it).
    hit = _points_in_polygon(centers, vertices) | _edges_meet_squares(
        centers, vertices, half_m=half_m
    )
    mask[np.ix_(cols, rows)] = hit.reshape(cols.size, rows.size)
    return mask


def _points_in_polygon(points_m: FloatArray, vertices_m: FloatArray) -> BoolArray:
    """Even-odd rule, ``[M, 2]`` points against a ``[V, 2]`` outline -> ``[M]``."""
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    px, py = points_m[:, None, 0], points_m[:, None, 1]  # [M, 1]
    straddles = (a[:, 1] > py) != (b[:, 1] > py)  # [M, V]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    crossings = straddles & (px < x_cross)
    inside: BoolArray = (np.count_nonzero(crossings, axis=1) % 2) == 1
    return inside


def _edges_meet_squares(
    centers_m: FloatArray, vertices_m: FloatArray, *, half_m: float
) -> BoolArray:
    """Whether any edge of a closed outline meets each closed square (separating axes)."""
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    c = centers_m[:, None, :]  # [M, 1, 2]
    meets_x = (np.minimum(a[:, 0], b[:, 0]) <= c[..., 0] + half_m) & (
        np.maximum(a[:, 0], b[:, 0]) >= c[..., 0] - half_m
    )  # [M, V]
    meets_y = (np.minimum(a[:, 1], b[:, 1]) <= c[..., 1] + half_m) & (
        np.maximum(a[:, 1], b[:, 1]) >= c[..., 1] - half_m
    )
    e = b - a  # [V, 2]
    normal = np.stack([-e[:, 1], e[:, 0]], axis=1)  # [V, 2]
    offset = np.sum((c - a[None, :, :]) * normal[None, :, :], axis=2)  # [M, V]
    reach = half_m * (np.abs(normal[:, 0]) + np.abs(normal[:, 1]))  # [V]
    meets: BoolArray = np.any(meets_x & meets_y & (np.abs(offset) <= reach[None, :]), axis=1)
    return meets
