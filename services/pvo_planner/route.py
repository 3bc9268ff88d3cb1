"""A global route over the static map, for the local PVO planner to follow.

The PVO control rule steers towards a point; aimed at the goal in a straight
line it walks into dead ends. This module plans a route around what the
robot knows of the static world (a :class:`shared.static_map.StaticMap`) and
hands the planner a :class:`~services.pvo_planner.route_follow.Route`, which
it follows by a look-ahead point (:mod:`services.pvo_planner.route_follow`).

Planning, in three steps, on the map's grid:

1. **Inflation.** A cell is *blocked* if it is occupied, or if the distance
   from its centre to the nearest occupied cell is less than ``inflation_m``
   (the robot's radius plus a margin). The distance is taken to the occupied
   cell's near edge, as ``scipy.ndimage.distance_transform_edt`` (centre to
   centre) minus half a cell: exact along the axes, so a corridor of width
   ``w`` is open iff its centre line clears both walls (``w / 2 >=
   inflation_m``, for an odd number of free cells), and up to
   ``(1/sqrt(2) - 1/2)`` of a cell generous towards an obstacle's corner. A
   cell exactly at the radius is open. Outside the map counts as occupied.
2. **Cost-to-go.** ``scipy.sparse.csgraph.dijkstra`` from the *goal* over
   the 8-connected graph of open cells, edges as long as the move (one cell
   or ``sqrt(2)`` cells); a diagonal move needs both cells beside it open, so
   no route cuts an obstacle's corner. The field (and its shortest-path
   tree) is cached per goal cell and map version, so replanning from a new
   start costs only the extraction.
3. **Extraction.** Follow the tree from the start cell to the goal cell, then
   shorten the cell path by line of sight on the blocked grid (a greedy
   string-pulling: keep a corner only where the straight segment past it
   would touch a blocked cell, touching counted conservatively), giving a
   short polyline from the start to the goal itself.

Where an end point lies inside the inflation:

* **Start** (the robot close to a wall, or a newly seen obstacle on its
  cell): the route first leaves the inflated zone. A small Dijkstra from the
  start over the cells that are not occupied (the start's own cell allowed
  even if occupied), no further than ``snap_m``, finds the open cell
  minimising ``ESCAPE_WEIGHT * escape length + cost-to-go``: it leaves by
  the shortest way out, ties going towards the goal. No open cell within
  reach: no route.
* **Goal** (a goal next to a wall): the open part of the route ends at the
  nearest open cell within ``snap_m`` (by a path that avoids occupied cells,
  so never through a thin wall), and a last leg, usually one straight
  segment, goes on through the inflation to the goal point itself; the
  robot's goal tolerance usually covers it. A goal deeper inside an obstacle
  than that: no route. ``snap_m`` defaults to ``inflation_m + 2 *
  resolution``: where there is room, enough to leave the inflation from any
  cell that is not occupied, or from an occupied cell next to one.

Start or goal outside the map: no route.

Dependencies: only numpy and scipy (``ndimage`` for the distance transform,
``sparse.csgraph`` for Dijkstra), both already dependencies of the project;
no graph or planning library is added for this. The module is pure: no bus,
clock or logging.

Speed, measured on this project's development container (2 shared cores of an
Intel Xeon, numpy 2.4, scipy 1.17; medians of 40 runs): on a 140 x 140 map of
0.1 m cells, a serpentine of six walls with a 0.3 m inflation (a 69 m route
of 26 corners), a plan from scratch takes 9 to 12 ms (inflation 0.6-1 ms,
graph 3-4 ms, Dijkstra 0.7-1 ms, extraction and shortening 4-5 ms; the
spread is the other work on the machine) and a replan from a new start
towards a cached goal 3 to 5 ms; 5 % random clutter with a 0.1 m inflation
plans from scratch in 9 to 10 ms.

One module: the three steps share the layers and cost-to-go fields cached per
map version and goal, and the end-point rules (the escape from the start, the
snap of the goal) are read against them; following a route is
:mod:`services.pvo_planner.route_follow`'s job.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final, TypeAlias

import numpy as np
import numpy.typing as npt
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from services.pvo_planner.route_follow import Point, Route, point_at_m
from shared.static_map import StaticMap

__all__ = ["ESCAPE_WEIGHT", "RoutePlanner"]

BoolArray: TypeAlias = npt.NDArray[np.bool_]
FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.int64]

# A metre walked inside the inflation, leaving it, weighs as much as this many
# metres of route outside: the way out is the shortest one, ties towards the goal.
ESCAPE_WEIGHT: Final = 10.0
_GOAL_CACHE_SIZE: Final = 8
# Segments are tested against cells grown by this much (in cells), so a segment
# that grazes a blocked cell's corner within rounding counts as touching it.
_TOUCH_EPS_CELLS: Final = 1e-9
# A cell whose clearance equals the inflation (within rounding) is open.
_CLEARANCE_EPS_CELLS: Final = 1e-9
_SQRT2: Final = math.sqrt(2.0)
# Route shortening tests sight to this many path points per vectorised call, first
# and at most (doubling while all are in sight): corners come every few tens of cells.
_SIGHT_BATCH: Final = (32, 128)
# Neighbour offsets of one direction each; the graph holds both directions.
_ORTHOGONAL: Final = ((1, 0), (0, 1))
_DIAGONAL: Final = ((1, 1), (1, -1))


# --- the planner --------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class _Layers:
    """What one map version and inflation give, built once."""

    blocked: BoolArray  # [X, Y]
    blocked_rows: npt.NDArray[np.int32]  # [X, Y + 1] cumulative blocked count along y
    graph: csr_matrix  # [X*Y, X*Y] open cells, both directions, lengths in metres


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class _Field:
    """Cost-to-go towards one goal cell."""

    cost_m: FloatArray  # [X*Y], inf where unreachable
    towards_goal: npt.NDArray[np.int32]  # [X*Y] next node on the way to the goal, < 0 at the goal


class RoutePlanner:
    """Routes over one static map, caching what depends only on the map and the goal.

    Not thread-safe: one planner per loop.

    Args:
        static_map: what the robot knows of the static world.
        inflation_m: clearance a route keeps from occupied cells (the robot's
            radius plus a margin), >= 0.
        snap_m: how far an end point inside the inflation may be moved to
            open space (module doc); default ``inflation_m + 2 * resolution``.
    """

    def __init__(
        self, static_map: StaticMap, *, inflation_m: float, snap_m: float | None = None
    ) -> None:
        if not (math.isfinite(inflation_m) and inflation_m >= 0.0):
            raise ValueError(f"inflation_m must be finite and >= 0, got {inflation_m}")
        if snap_m is not None and not (math.isfinite(snap_m) and snap_m >= 0.0):
            raise ValueError(f"snap_m must be finite and >= 0, got {snap_m}")
        self._inflation_m = inflation_m
        self._snap_given_m = snap_m
        self._map = static_map
        self._version = 0
        self._layers: _Layers | None = None
        self._fields: OrderedDict[int, _Field] = OrderedDict()
        self._clearance_cache: tuple[float, int, npt.NDArray[np.int32]] | None = None

    # --- the map ---------------------------------------------------------------

    @property
    def static_map(self) -> StaticMap:
        return self._map

    @property
    def inflation_m(self) -> float:
        return self._inflation_m

    @property
    def snap_m(self) -> float:
        if self._snap_given_m is not None:
            return self._snap_given_m
        return self._inflation_m + 2.0 * self._map.resolution_m

    @property
    def map_version(self) -> int:
        """Bumped whenever the map changes (and the caches are dropped)."""
        return self._version

    @property
    def blocked(self) -> BoolArray:
        """``(ndarray[X, Y], bool)`` the inflated map: cells no route passes through (read-only)."""
        return self._get_layers().blocked

    def update_map(self, static_map: StaticMap) -> bool:
        """Plan over another map from now on; returns whether anything changed."""
        old = self._map
        if static_map is old or (
            static_map.origin_m == old.origin_m
            and static_map.resolution_m == old.resolution_m
            and np.array_equal(static_map.occupied, old.occupied)
        ):
            return False
        self._map = static_map
        self._version += 1
        self._layers = None
        self._fields.clear()
        return True

    def add_occupied_points(self, points_m: npt.ArrayLike) -> bool:
        """Mark the cells holding world points ``[M, 2]`` occupied (points off the map are
        dropped); returns whether any cell was new, so feeding the same cells every cycle
        keeps the caches."""
        return self.update_map(self._map.with_occupied_points(points_m))

    # --- planning ---------------------------------------------------------------

    def plan(self, start_m: Point, goal_m: Point) -> Route | None:
        """A route from ``start_m`` to ``goal_m``, or None when there is none (module doc)."""
        static_map = self._map
        start_cell = static_map.cell_of(start_m)
        goal_cell = static_map.cell_of(goal_m)
        if not (static_map.contains_cell(*start_cell) and static_map.contains_cell(*goal_cell)):
            return None
        layers = self._get_layers()
        blocked = layers.blocked
        ny = static_map.size_cells[1]

        # The goal end: the goal cell, or the nearest open cell within snap_m.
        goal_tail: list[tuple[int, int]] = [goal_cell]
        if blocked[goal_cell]:
            reach = self._local_search(goal_cell)
            if reach is None:
                return None
            cells, cost_m, towards_seed = reach
            candidates = np.flatnonzero(np.isfinite(cost_m) & ~blocked[cells[:, 0], cells[:, 1]])
            if candidates.size == 0:
                return None
            k = int(candidates[np.argmin(cost_m[candidates])])
            goal_tail = _follow_local(cells, towards_seed, k)  # open cell ... goal cell
        target = goal_tail[0]
        field = self._field(target[0] * ny + target[1])

        # The start end: the start cell, or the best way out of the inflation.
        escape: list[tuple[int, int]] = [start_cell]
        if blocked[start_cell]:
            reach = self._local_search(start_cell)
            if reach is None:
                return None
            cells, escape_m, towards_seed = reach
            nodes = cells[:, 0] * ny + cells[:, 1]
            total = ESCAPE_WEIGHT * escape_m + field.cost_m[nodes]
            total[blocked[cells[:, 0], cells[:, 1]]] = np.inf
            k = int(np.argmin(total))
            if not math.isfinite(float(total[k])):
                return None
            escape = _follow_local(cells, towards_seed, k)[::-1]  # start cell ... open cell
        entry = escape[-1]
        node = entry[0] * ny + entry[1]
        if not math.isfinite(float(field.cost_m[node])):
            return None
        main = [entry]
        while field.towards_goal[node] >= 0:
            node = int(field.towards_goal[node])
            main.append((node // ny, node % ny))

        # Points in cell coordinates: the start and the goal keep their exact positions.
        start_cells = self._to_cells(start_m)
        goal_cells = self._to_cells(goal_m)
        escaped, snapped = len(escape) > 1, len(goal_tail) > 1
        points = [start_cells]
        if escaped:
            escape_pts = [start_cells, *(_center(c) for c in escape[1:])]
            points = _shorten(escape_pts, self._passage_rows(escape[0]))
        main_pts = [points[-1], *(_center(c) for c in main[1:-1])]
        main_pts.append(_center(main[-1]) if snapped else goal_cells)
        points += _shorten(main_pts, layers.blocked_rows)[1:]
        if snapped:
            tail_pts = [points[-1], *(_center(c) for c in goal_tail[1:-1]), goal_cells]
            points += _shorten(tail_pts, self._passage_rows(goal_tail[-1]))[1:]
        return Route(points_m=self._to_world(points, start_m=start_m, goal_m=goal_m))

    def cost_to_go_m(self, goal_m: Point) -> FloatArray | None:
        """``(ndarray[X, Y], float64)`` route length from every cell to the goal's cell
        (``inf`` where blocked or cut off; read-only); None if the goal is off the map or
        blocked."""
        goal_cell = self._map.cell_of(goal_m)
        if not self._map.contains_cell(*goal_cell) or self.blocked[goal_cell]:
            return None
        ny = self._map.size_cells[1]
        field = self._field(goal_cell[0] * ny + goal_cell[1])
        out: FloatArray = field.cost_m.reshape(self._map.size_cells)
        return out

    def farthest_visible_m(
        self,
        route: Route,
        position_m: Point,
        *,
        from_m: float,
        to_m: float,
        clearance_m: float,
    ) -> Point:
        """The farthest point of the route between arc lengths ``from_m`` and ``to_m``
        that a disc of radius ``clearance_m`` at ``position_m`` reaches in a straight
        line without touching the map (every point before it reachable too).

        For a robot that must face where it goes (a differential-drive one): a
        look-ahead point round a corner would have it face into the corner. With no
        point in sight (the disc already touches the map), the first one.
        """
        rows = self._clearance_rows(clearance_m)
        q = self._map.resolution_m
        arcs = np.append(np.arange(from_m, to_m, 0.5 * q), to_m)
        points = [point_at_m(route, float(a)) for a in arcs]
        ends = np.array([self._to_cells(p) for p in points], dtype=np.float64)
        clear = _segments_clear(self._to_cells(position_m), ends, rows)
        if not bool(clear[0]):
            return points[0]
        blocked_at = np.flatnonzero(~clear)
        last = int(blocked_at[0]) - 1 if blocked_at.size else len(points) - 1
        return points[last]

    # --- internals --------------------------------------------------------------

    def _clearance_rows(self, clearance_m: float) -> npt.NDArray[np.int32]:
        """Row counts of the map inflated by ``clearance_m`` (cached per value)."""
        cached = self._clearance_cache
        if cached is None or cached[0] != clearance_m or cached[1] != self._version:
            inflated = _inflate(
                self._map.occupied, inflation_cells=clearance_m / self._map.resolution_m
            )
            self._clearance_cache = (clearance_m, self._version, _row_counts(inflated))
            cached = self._clearance_cache
        return cached[2]

    def _get_layers(self) -> _Layers:
        if self._layers is None:
            blocked = _inflate(
                self._map.occupied, inflation_cells=self._inflation_m / self._map.resolution_m
            )
            blocked.setflags(write=False)
            self._layers = _Layers(
                blocked=blocked,
                blocked_rows=_row_counts(blocked),
                graph=_grid_graph(~blocked, resolution_m=self._map.resolution_m),
            )
        return self._layers

    def _field(self, goal_node: int) -> _Field:
        field = self._fields.get(goal_node)
        if field is not None:
            self._fields.move_to_end(goal_node)
            return field
        cost_m, towards_goal = dijkstra(
            self._get_layers().graph, indices=goal_node, return_predecessors=True
        )
        towards_goal = towards_goal.astype(np.int32)
        cost_m.setflags(write=False)  # handed out by cost_to_go_m
        towards_goal.setflags(write=False)
        field = _Field(cost_m=cost_m, towards_goal=towards_goal)
        self._fields[goal_node] = field
        if len(self._fields) > _GOAL_CACHE_SIZE:
            self._fields.popitem(last=False)
        return field

    def _local_search(
        self, seed: tuple[int, int]
    ) -> tuple[IntArray, FloatArray, npt.NDArray[np.int32]] | None:
        """Dijkstra from ``seed`` over unoccupied cells (the seed allowed), within ``snap_m``.

        Returns:
            ``(cells [M, 2], cost_m [M], towards_seed [M])`` over a window
            around the seed (``towards_seed`` < 0 at the seed), or None when
            the snap distance is 0.
        """
        q = self._map.resolution_m
        reach_cells = math.ceil(self.snap_m / q)
        if reach_cells == 0:
            return None
        nx, ny = self._map.size_cells
        i0, i1 = max(seed[0] - reach_cells, 0), min(seed[0] + reach_cells, nx - 1)
        j0, j1 = max(seed[1] - reach_cells, 0), min(seed[1] + reach_cells, ny - 1)
        passable = ~self._map.occupied[i0 : i1 + 1, j0 : j1 + 1]  # [W, H]
        passable[seed[0] - i0, seed[1] - j0] = True
        h = j1 - j0 + 1
        seed_local = (seed[0] - i0) * h + (seed[1] - j0)
        cost_m, towards_seed = dijkstra(
            _grid_graph(passable, resolution_m=q),
            indices=seed_local,
            return_predecessors=True,
            limit=self.snap_m + 1e-9 * q,
        )
        local = np.arange(passable.size, dtype=np.int64)
        cells = np.stack([local // h + i0, local % h + j0], axis=1)
        return cells, cost_m, towards_seed.astype(np.int32)

    def _passage_rows(self, allowed: tuple[int, int]) -> npt.NDArray[np.int32]:
        """Row counts of occupied cells, one cell (the start's or goal's own) allowed."""
        occupied = self._map.occupied.copy()
        occupied[allowed] = False
        return _row_counts(occupied)

    def _to_cells(self, point_m: Point) -> Point:
        q = self._map.resolution_m
        return (point_m[0] - self._map.origin_m[0]) / q, (point_m[1] - self._map.origin_m[1]) / q

    def _to_world(
        self, points_cells: Sequence[Point], *, start_m: Point, goal_m: Point
    ) -> tuple[Point, ...]:
        q = self._map.resolution_m
        ox, oy = self._map.origin_m
        world = [(ox + u * q, oy + v * q) for u, v in points_cells]
        # The ends are the caller's points exactly, not a round trip through cell units.
        world[0], world[-1] = start_m, goal_m
        out = [world[0]]
        for p in world[1:-1]:
            if p != out[-1]:
                out.append(p)
        if len(out) > 1 and out[-1] == goal_m:
            out.pop()
        out.append(goal_m)
        return tuple(out)


# --- grid kernels -------------------------------------------------------------------


def _inflate(occupied: BoolArray, *, inflation_cells: float) -> BoolArray:
    """``[X, Y]`` cells closer than ``inflation_cells`` to an occupied cell's edge, or occupied."""
    # A ring of occupied cells around the map: outside counts as occupied.
    padded = np.pad(~occupied, 1, constant_values=False)
    to_occupied = distance_transform_edt(padded)[1:-1, 1:-1]  # [X, Y] centre to centre, cells
    clearance = to_occupied - 0.5  # to the occupied cell's near edge
    blocked: BoolArray = occupied | (clearance < inflation_cells - _CLEARANCE_EPS_CELLS)
    return blocked


def _row_counts(blocked: BoolArray) -> npt.NDArray[np.int32]:
    """``[X, Y + 1]``: ``out[i, j]`` blocked cells in ``[i, 0:j]``, for O(1) column-range tests."""
    out = np.zeros((blocked.shape[0], blocked.shape[1] + 1), dtype=np.int32)
    np.cumsum(blocked, axis=1, out=out[:, 1:])
    return out


def _grid_graph(passable: BoolArray, *, resolution_m: float) -> csr_matrix:
    """The 8-connected graph of passable cells ``[W, H]``, node ``i * H + j``.

    A diagonal move needs both orthogonal cells beside it passable (no
    corner cutting). Edges in both directions, weights in metres.
    """
    w, h = passable.shape
    index = np.arange(w * h, dtype=np.int64).reshape(w, h)
    padded = np.pad(passable, 1, constant_values=False)  # [W + 2, H + 2]
    padded_index = np.pad(index, 1, constant_values=-1)

    def beside(di: int, dj: int) -> BoolArray:
        # [W, H]: whether the cell at offset (di, dj) is passable (False off the grid).
        out: BoolArray = padded[1 + di : 1 + di + w, 1 + dj : 1 + dj + h]
        return out

    heads: list[IntArray] = []
    tails: list[IntArray] = []
    lengths: list[FloatArray] = []
    for di, dj in (*_ORTHOGONAL, *_DIAGONAL):
        ok = passable & beside(di, dj)
        diagonal = di != 0 and dj != 0
        if diagonal:
            ok &= beside(di, 0) & beside(0, dj)
        heads.append(index[ok])
        tails.append(padded_index[1 + di : 1 + di + w, 1 + dj : 1 + dj + h][ok])
        lengths.append(np.full(heads[-1].size, resolution_m * (_SQRT2 if diagonal else 1.0)))
    head, tail, length = np.concatenate(heads), np.concatenate(tails), np.concatenate(lengths)
    return csr_matrix(
        (
            np.concatenate([length, length]),
            (np.concatenate([head, tail]), np.concatenate([tail, head])),
        ),
        shape=(w * h, w * h),
    )


def _center(cell: tuple[int, int]) -> Point:
    return float(cell[0]), float(cell[1])


def _follow_local(
    cells: IntArray, towards_seed: npt.NDArray[np.int32], k: int
) -> list[tuple[int, int]]:
    """Cells from local node ``k`` back to the local search's seed."""
    out = [(int(cells[k, 0]), int(cells[k, 1]))]
    while towards_seed[k] >= 0:
        k = int(towards_seed[k])
        out.append((int(cells[k, 0]), int(cells[k, 1])))
    return out


def _segments_clear(a: Point, ends: FloatArray, blocked_rows: npt.NDArray[np.int32]) -> BoolArray:
    """Whether each segment from ``a`` to ``ends[k]`` (cell coordinates) touches no blocked cell.

    Cell ``(i, j)`` is the closed square ``[i - 1/2, i + 1/2] x [j - 1/2, j + 1/2]``;
    touching an edge or a corner counts, and so does leaving the map. Column
    by column: each segment's y-range within a column, then one difference
    of row counts per column.

    Args:
        a: the common start.
        ends: ``[K, 2]`` segment ends.
        blocked_rows: ``[X, Y + 1]`` from :func:`_row_counts`.

    Returns:
        ``[K]`` bool.
    """
    nx, ny = blocked_rows.shape[0], blocked_rows.shape[1] - 1
    eps = _TOUCH_EPS_CELLS
    ax, ay = a
    bx, by = ends[:, 0], ends[:, 1]
    x0, x1 = np.minimum(ax, bx), np.maximum(ax, bx)  # [K]
    i_lo = np.ceil(x0 - 0.5 - eps).astype(np.int64)
    i_hi = np.floor(x1 + 0.5 + eps).astype(np.int64)
    width = int((i_hi - i_lo).max()) + 1
    cols = i_lo[:, None] + np.arange(width)[None, :]  # [K, C]
    used = cols <= i_hi[:, None]  # [K, C]
    dx = bx - ax
    steep = np.abs(dx) <= eps  # [K] vertical: the whole y-range in every column
    slope = np.where(steep, 0.0, (by - ay) / np.where(steep, 1.0, dx))  # [K]
    xa = np.clip(cols - 0.5, x0[:, None], x1[:, None])  # [K, C] where each column's part starts
    xb = np.clip(cols + 0.5, x0[:, None], x1[:, None])  # and ends
    ya = np.where(steep[:, None], ay, ay + (xa - ax) * slope[:, None])
    yb = np.where(steep[:, None], by[:, None], ay + (xb - ax) * slope[:, None])
    j_lo = np.ceil(np.minimum(ya, yb) - 0.5 - eps).astype(np.int64)
    j_hi = np.floor(np.maximum(ya, yb) + 0.5 + eps).astype(np.int64)
    on_map = (cols >= 0) & (cols < nx) & (j_lo >= 0) & (j_hi < ny)
    ci = np.clip(cols, 0, nx - 1)
    counts = blocked_rows[ci, np.clip(j_hi + 1, 0, ny)] - blocked_rows[ci, np.clip(j_lo, 0, ny)]
    clear: BoolArray = np.all(~used | (on_map & (counts == 0)), axis=1)
    return clear


def _shorten(points: Sequence[Point], blocked_rows: npt.NDArray[np.int32]) -> list[Point]:
    """Greedy string-pulling: from each kept point, go on while the next point is in sight.

    Consecutive points of a cell path are always in sight of each other; a
    pair that is not (never expected) is kept as it is, so the result still
    visits every corner the path needed. Sight is tested in growing batches
    of points, one vectorised call each.
    """
    if len(points) <= 2:
        return list(points)
    pts = np.asarray(points, dtype=np.float64)  # [P, 2]
    out = [points[0]]
    anchor = 0
    last = len(points) - 1
    while anchor < last:
        seen = anchor + 1  # the next point, in sight by construction
        size = _SIGHT_BATCH[0]
        while seen < last:
            batch = pts[seen + 1 : seen + 1 + size]
            clear = _segments_clear(points[anchor], batch, blocked_rows)
            if clear.all():
                seen += batch.shape[0]
                size = min(2 * size, _SIGHT_BATCH[1])
                continue
            seen += int(np.argmin(clear))  # the point before the first one out of sight
            break
        out.append(points[seen])
        anchor = seen
    return out
