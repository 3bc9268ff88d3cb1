"""Global routes over the static map: held against slow references, and following a route."""

from __future__ import annotations

import heapq
import math
import random

import numpy as np
import pytest
from scipy.sparse.csgraph import dijkstra as real_dijkstra

import services.pvo_planner.route as route_module
from services.pvo_planner.route import RoutePlanner
from services.pvo_planner.route_follow import (
    Route,
    distance_to_route_m,
    lookahead_point,
    point_at_m,
    progress_along_m,
    project_onto_route,
)
from shared.static_map import StaticMap

Q = 0.1  # cell size of most maps here


def make_map(occupied: np.ndarray, *, resolution_m: float = Q) -> StaticMap:
    return StaticMap(occupied=occupied, origin_m=(0.0, 0.0), resolution_m=resolution_m)


# --- slow references ----------------------------------------------------------------


def reference_blocked(occupied: np.ndarray, *, inflation_cells: float) -> np.ndarray:
    """Per cell: occupied, or nearer than the inflation to an occupied cell's near edge
    (centre distance minus half a cell), outside the map counting as occupied."""
    nx, ny = occupied.shape
    walls = np.array(
        [
            (i, j)
            for i in range(-1, nx + 1)
            for j in range(-1, ny + 1)
            if not (0 <= i < nx and 0 <= j < ny) or occupied[i, j]
        ],
        dtype=np.float64,
    )
    blocked = np.zeros_like(occupied)
    for i in range(nx):
        for j in range(ny):
            nearest = np.hypot(walls[:, 0] - i, walls[:, 1] - j).min()
            blocked[i, j] = occupied[i, j] or nearest - 0.5 < inflation_cells - 1e-9
    return blocked


def reference_distances(blocked: np.ndarray, source: tuple[int, int]) -> np.ndarray:
    """Textbook Dijkstra (a heap) over open cells, 8-connected, a diagonal step only
    where both cells beside it are open; lengths in cells."""
    nx, ny = blocked.shape

    def is_open(i: int, j: int) -> bool:
        return 0 <= i < nx and 0 <= j < ny and not blocked[i, j]

    dist = np.full(blocked.shape, np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, (i, j) = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if (di, dj) == (0, 0) or not is_open(i + di, j + dj):
                    continue
                if di and dj and not (is_open(i + di, j) and is_open(i, j + dj)):
                    continue
                nd = d + math.hypot(di, dj)
                if nd < dist[i + di, j + dj]:
                    dist[i + di, j + dj] = nd
                    heapq.heappush(heap, (nd, (i + di, j + dj)))
    return dist


def samples_of(route: Route, *, step_m: float) -> np.ndarray:
    """Points every ``step_m`` along the route (and its corners), ``[M, 2]``."""
    out = [np.array(route.points_m[0])]
    for a, b in zip(route.points_m, route.points_m[1:], strict=False):
        a_, b_ = np.array(a), np.array(b)
        n = max(1, math.ceil(np.linalg.norm(b_ - a_) / step_m))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.extend(a_ + t * (b_ - a_))
    return np.array(out)


def blocked_hits(route: Route, static_map: StaticMap, blocked: np.ndarray) -> np.ndarray:
    """Samples of the route (``step`` a twentieth of a cell) lying in blocked or off-map cells."""
    pts = samples_of(route, step_m=static_map.resolution_m / 20.0)
    cells = static_map.cells_of(pts)
    nx, ny = blocked.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < nx) & (cells[:, 1] >= 0) & (cells[:, 1] < ny)
    hit = ~inside
    hit[inside] = blocked[cells[inside, 0], cells[inside, 1]]
    hits: np.ndarray = pts[hit]
    return hits


# --- mazes --------------------------------------------------------------------------

PITCH = 6  # a maze cell: 5 free cells and one wall


def maze(rooms: int, seed: int) -> np.ndarray:
    """A perfect maze (recursive backtracker): rooms of 5 x 5 cells, 1-cell walls."""
    size = rooms * PITCH + 1
    occupied = np.zeros((size, size), dtype=np.bool_)
    occupied[::PITCH, :] = True
    occupied[:, ::PITCH] = True
    rng = random.Random(seed)
    seen = {(0, 0)}
    stack = [(0, 0)]
    while stack:
        r, c = stack[-1]
        nexts = [
            (r + dr, c + dc)
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
            if 0 <= r + dr < rooms and 0 <= c + dc < rooms and (r + dr, c + dc) not in seen
        ]
        if not nexts:
            stack.pop()
            continue
        nr, nc = rng.choice(nexts)
        if nr != r:  # knock down the wall between the rooms, leaving the corner posts
            x = max(r, nr) * PITCH
            occupied[x, c * PITCH + 1 : (c + 1) * PITCH] = False
        else:
            y = max(c, nc) * PITCH
            occupied[r * PITCH + 1 : (r + 1) * PITCH, y] = False
        seen.add((nr, nc))
        stack.append((nr, nc))
    return occupied


def room_center_m(r: int, c: int) -> tuple[float, float]:
    return (r * PITCH + PITCH / 2) * Q, (c * PITCH + PITCH / 2) * Q


@pytest.mark.reference
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_route_threads_a_maze_near_the_shortest_grid_path(seed: int) -> None:
    occupied = maze(7, seed)
    m = make_map(occupied)
    inflation_m = 0.15
    planner = RoutePlanner(m, inflation_m=inflation_m)
    blocked = reference_blocked(occupied, inflation_cells=inflation_m / Q)
    np.testing.assert_array_equal(planner.blocked, blocked)
    start, goal = room_center_m(0, 0), room_center_m(6, 6)
    route = planner.plan(start, goal)
    assert route is not None
    assert route.points_m[0] == start and route.points_m[-1] == goal
    assert blocked_hits(route, m, blocked).size == 0
    # Start and goal lie on cell centres, so the grid path is the reference exactly;
    # shortening by line of sight only removes the 8-connected zig-zags (at most 8 %).
    reference_m = reference_distances(blocked, m.cell_of(start))[m.cell_of(goal)] * Q
    assert route.length_m <= reference_m + 1e-9
    assert route.length_m >= reference_m / 1.1
    assert len(route.points_m) < reference_m / Q / 3  # a polyline of corners, not of cells


@pytest.mark.reference
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_cost_to_go_matches_a_textbook_dijkstra_on_random_maps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    occupied = rng.random((30, 26)) < 0.2
    m = make_map(occupied)
    planner = RoutePlanner(m, inflation_m=0.1)
    blocked = reference_blocked(occupied, inflation_cells=1.0)
    np.testing.assert_array_equal(planner.blocked, blocked)
    open_cells = np.argwhere(~blocked)
    gx, gy = open_cells[rng.integers(len(open_cells))]
    goal = m.center_m(int(gx), int(gy))
    cost = planner.cost_to_go_m(goal)
    assert cost is not None
    np.testing.assert_allclose(cost, reference_distances(blocked, (gx, gy)) * Q, rtol=1e-12)
    # Every route from a reachable start: clear of blocked cells, no longer than the grid path.
    for sx, sy in open_cells[rng.integers(len(open_cells), size=12)]:
        start = m.center_m(int(sx), int(sy))
        route = planner.plan(start, goal)
        if not math.isfinite(cost[sx, sy]):
            assert route is None
            continue
        assert route is not None
        assert blocked_hits(route, m, blocked).size == 0
        assert route.length_m <= cost[sx, sy] + 1e-9


def test_a_u_shaped_pocket_is_gone_round_not_into() -> None:
    occupied = np.zeros((60, 60), dtype=np.bool_)
    occupied[20:22, 25:46] = True  # left arm
    occupied[38:40, 25:46] = True  # right arm
    occupied[20:40, 44:46] = True  # the closed end, towards the goal
    m = make_map(occupied)
    planner = RoutePlanner(m, inflation_m=0.3)
    start, goal = (3.0, 1.0), (3.0, 5.5)  # the straight line runs up into the pocket
    route = planner.plan(start, goal)
    assert route is not None
    pts = samples_of(route, step_m=0.01)
    in_pocket = (pts[:, 0] > 2.1) & (pts[:, 0] < 3.8) & (pts[:, 1] > 2.4) & (pts[:, 1] < 4.5)
    assert not in_pocket.any()
    assert blocked_hits(route, m, planner.blocked).size == 0
    reference_m = reference_distances(planner.blocked, m.cell_of(start))[m.cell_of(goal)] * Q
    assert reference_m / 1.1 <= route.length_m <= reference_m + 1e-9
    # It goes round the outside of one arm: the route reaches beyond x = 2.0 or x = 4.0.
    assert pts[:, 0].min() < 2.0 or pts[:, 0].max() > 4.0


def test_no_route_to_a_walled_off_goal_or_from_a_walled_in_start() -> None:
    occupied = np.zeros((50, 50), dtype=np.bool_)
    occupied[30:45, 30] = occupied[30:45, 44] = True
    occupied[30, 30:45] = occupied[44, 30:45] = True
    m = make_map(occupied)
    planner = RoutePlanner(m, inflation_m=0.2)
    inside, outside = (3.7, 3.7), (1.0, 1.0)
    assert planner.plan(outside, inside) is None
    assert planner.plan(inside, outside) is None
    assert planner.plan(inside, (3.4, 3.9)) is not None  # inside to inside is fine
    cost = planner.cost_to_go_m(inside)
    assert cost is not None and not np.isfinite(cost[m.cell_of(outside)])
    # A door narrower than the inflation allows does not help.
    occupied[37, 30] = False
    assert RoutePlanner(make_map(occupied), inflation_m=0.2).plan(outside, inside) is None
    occupied[34:41, 30] = False  # a 7-cell door: 0.35 m of clearance on each side
    assert RoutePlanner(make_map(occupied), inflation_m=0.2).plan(outside, inside) is not None


@pytest.mark.parametrize(
    ("gap_cells", "detour", "passes"),
    [(9, True, False), (9, False, False), (10, False, False), (11, False, True), (13, True, True)],
)
def test_a_gap_narrower_than_twice_the_inflation_is_not_passed(
    gap_cells: int, detour: bool, passes: bool
) -> None:
    q = 0.05
    inflation_m = 0.25  # twice: 0.5 m, 10 cells
    occupied = np.zeros((80, 60), dtype=np.bool_)
    occupied[: 60 if detour else 80, 30] = True
    lo = 30 - gap_cells // 2
    occupied[lo : lo + gap_cells, 30] = False
    m = make_map(occupied, resolution_m=q)
    planner = RoutePlanner(m, inflation_m=inflation_m)
    start, goal = (1.5, 0.5), (1.5, 2.5)  # cells (30, 10) and (30, 50), either side of the gap
    route = planner.plan(start, goal)
    if passes:
        assert route is not None
        assert route.length_m == pytest.approx(2.0)  # straight through the gap
        assert blocked_hits(route, m, planner.blocked).size == 0
    elif detour:
        assert route is not None
        assert route.length_m > 3.0
        pts = samples_of(route, step_m=0.01)
        near_wall = np.abs(pts[:, 1] - 1.5) < 0.1
        assert (pts[near_wall, 0] > 3.0).all()  # it crosses the wall's line past its end
    else:
        # Odd gaps: open iff gap / 2 >= inflation; an even gap loses half a cell to the grid.
        assert route is None


def test_a_start_inside_the_inflation_leaves_it_by_the_short_way() -> None:
    occupied = np.zeros((40, 40), dtype=np.bool_)
    occupied[20:22, 5:35] = True  # a wall, x in [1.95, 2.15]
    m = make_map(occupied)
    planner = RoutePlanner(m, inflation_m=0.4)
    goal = (3.5, 3.0)
    for start in [(2.4, 1.0), (2.16, 2.0), (2.1, 2.0)]:  # near the wall, touching it, in it
        route = planner.plan(start, goal)
        assert route is not None, start
        assert route.points_m[0] == start and route.points_m[-1] == goal
        first = route.points_m[1]
        assert not planner.blocked[m.cell_of(first)]
        assert first[0] > start[0]  # away from the wall
        assert math.dist(start, first) <= planner.snap_m + 1e-9
        rest = Route(points_m=route.points_m[1:])
        assert blocked_hits(rest, m, planner.blocked).size == 0
    # Deeper inside an obstacle than the snap distance: no route.
    occupied[5:15, 5:15] = True
    assert RoutePlanner(make_map(occupied), inflation_m=0.4).plan((1.0, 1.0), goal) is None


def test_a_goal_inside_the_inflation_is_reached_from_the_nearest_open_cell() -> None:
    occupied = np.zeros((40, 40), dtype=np.bool_)
    occupied[20:22, 5:35] = True
    occupied[30:40, 0:10] = True  # a thick block in a corner
    m = make_map(occupied)
    planner = RoutePlanner(m, inflation_m=0.4)
    start = (3.5, 2.0)
    goal = (2.3, 2.0)  # 0.15 m from the wall's face, on the start's side
    route = planner.plan(start, goal)
    assert route is not None and route.points_m[-1] == goal
    before = route.points_m[-2]
    assert not planner.blocked[m.cell_of(before)]
    assert math.dist(before, goal) <= planner.snap_m + 1e-9
    assert before[0] > 2.15  # not round the wall to its far side
    assert blocked_hits(Route(points_m=route.points_m[:-1]), m, planner.blocked).size == 0
    assert planner.cost_to_go_m(goal) is None  # the goal's own cell is blocked
    edge = planner.plan(start, (3.0, 3.9))  # on the map's edge: reached from inside
    assert edge is not None and edge.points_m[-1] == (3.0, 3.9)
    assert math.dist(edge.points_m[-2], (3.0, 3.9)) <= planner.snap_m + 1e-9
    assert planner.plan(start, (3.5, 0.5)) is None  # deep inside the thick block


def test_degenerate_requests() -> None:
    m = make_map(np.zeros((20, 20), dtype=np.bool_))
    planner = RoutePlanner(m, inflation_m=0.2)
    same = planner.plan((1.0, 1.0), (1.0, 1.0))
    assert same is not None and same.points_m == ((1.0, 1.0), (1.0, 1.0)) and same.length_m == 0.0
    near = planner.plan((1.0, 1.0), (1.02, 0.99))
    assert near is not None and near.points_m == ((1.0, 1.0), (1.02, 0.99))
    assert planner.plan((-1.0, 1.0), (1.0, 1.0)) is None  # off the map
    assert planner.plan((1.0, 1.0), (1.0, 2.5)) is None
    with pytest.raises(ValueError, match="inflation_m"):
        RoutePlanner(m, inflation_m=-0.1)
    with pytest.raises(ValueError, match="snap_m"):
        RoutePlanner(m, inflation_m=0.1, snap_m=math.nan)
    zero = RoutePlanner(make_map(np.zeros((3, 1), dtype=np.bool_)), inflation_m=0.0)
    assert zero.plan((0.0, 0.0), (0.2, 0.0)) is not None


def test_the_field_is_cached_per_goal_and_dropped_when_the_map_changes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[int] = []

    def counting(*args: object, **kwargs: object) -> object:
        calls.append(1)
        return real_dijkstra(*args, **kwargs)

    monkeypatch.setattr(route_module, "dijkstra", counting)
    m = make_map(np.zeros((60, 40), dtype=np.bool_))
    planner = RoutePlanner(m, inflation_m=0.2)
    goal = (5.0, 2.0)
    first = planner.plan((1.0, 2.0), goal)
    assert first is not None and len(first.points_m) == 2
    assert planner.plan((1.0, 1.0), goal) is not None
    assert planner.plan((2.0, 3.0), goal) is not None
    assert len(calls) == 1  # one field for three starts
    # Cells already occupied (or off the map) change nothing.
    assert not planner.add_occupied_points(np.array([[100.0, 100.0]]))
    assert not planner.update_map(make_map(np.zeros((60, 40), dtype=np.bool_)))
    assert planner.map_version == 0
    # A newly seen wall across the straight line: the next plan goes round it.
    wall = np.array([[3.0, y] for y in np.arange(0.0, 3.05, 0.05)])
    assert planner.add_occupied_points(wall)
    assert planner.map_version == 1
    assert not planner.add_occupied_points(wall)  # fed again: no change, caches kept
    around = planner.plan((1.0, 2.0), goal)
    assert len(calls) == 2
    assert around is not None and around.length_m > 4.5
    assert blocked_hits(around, planner.static_map, planner.blocked).size == 0
    assert max(p[1] for p in around.points_m) > 3.0


# --- following a route --------------------------------------------------------------

L_ROUTE = Route(points_m=((0.0, 0.0), (4.0, 0.0), (4.0, 3.0)))


def test_route_lengths_and_points() -> None:
    assert L_ROUTE.length_m == 7.0
    assert L_ROUTE.arc_lengths_m == (0.0, 4.0, 7.0)
    assert L_ROUTE.goal_m == (4.0, 3.0)
    assert point_at_m(L_ROUTE, -1.0) == (0.0, 0.0)
    assert point_at_m(L_ROUTE, 2.5) == (2.5, 0.0)
    assert point_at_m(L_ROUTE, 4.0) == (4.0, 0.0)
    assert point_at_m(L_ROUTE, 5.0) == (4.0, 1.0)
    assert point_at_m(L_ROUTE, 9.0) == (4.0, 3.0)
    with pytest.raises(ValueError, match="at least 2"):
        Route(points_m=((0.0, 0.0),))
    with pytest.raises(ValueError, match="finite"):
        Route(points_m=((0.0, 0.0), (math.nan, 1.0)))


def test_progress_and_lookahead_on_an_l_shaped_route() -> None:
    assert progress_along_m(L_ROUTE, (2.0, 0.5)) == pytest.approx(2.0)
    assert distance_to_route_m(L_ROUTE, (2.0, 0.5)) == pytest.approx(0.5)
    assert lookahead_point(L_ROUTE, (2.0, 0.5), lookahead_m=1.0) == pytest.approx((3.0, 0.0))
    assert lookahead_point(L_ROUTE, (2.0, -0.3), lookahead_m=3.0) == pytest.approx((4.0, 1.0))
    assert lookahead_point(L_ROUTE, (4.5, 1.0), lookahead_m=0.5) == pytest.approx((4.0, 1.5))
    assert lookahead_point(L_ROUTE, (3.0, 0.0), lookahead_m=10.0) == (4.0, 3.0)  # the goal
    assert lookahead_point(L_ROUTE, (9.0, 9.0), lookahead_m=0.0) == (4.0, 3.0)
    assert lookahead_point(L_ROUTE, (-2.0, -1.0), lookahead_m=1.0) == pytest.approx((1.0, 0.0))
    # Inside the corner: nearest to both legs; ties go to the smaller arc length.
    p = project_onto_route(L_ROUTE, (3.5, 0.5))
    assert p.arc_length_m == pytest.approx(3.5) and p.distance_m == pytest.approx(0.5)
    assert p.point_m == pytest.approx((3.5, 0.0))
    with pytest.raises(ValueError, match="lookahead_m"):
        lookahead_point(L_ROUTE, (0.0, 0.0), lookahead_m=-1.0)


def test_progress_does_not_slide_back_or_jump_to_a_later_leg() -> None:
    hairpin = Route(points_m=((0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)))
    here = (1.0, 0.6)  # 0.6 from the first leg, 0.4 from the way back
    assert progress_along_m(hairpin, here) == pytest.approx(8.0)  # plain nearest: way back
    assert progress_along_m(hairpin, here, search_ahead_m=3.0) == pytest.approx(1.0)
    assert progress_along_m(hairpin, here, progress_m=1.0, search_ahead_m=2.0) == pytest.approx(1.0)
    assert distance_to_route_m(hairpin, here, search_ahead_m=3.0) == pytest.approx(0.6)
    # Past progress is not searched: a robot pushed back is projected at the progress.
    assert progress_along_m(hairpin, (0.5, 0.0), progress_m=2.0, search_ahead_m=1.0) == (
        pytest.approx(2.0)
    )
    assert lookahead_point(
        hairpin, (0.5, 0.0), lookahead_m=1.0, progress_m=2.0, search_ahead_m=1.0
    ) == pytest.approx((3.0, 0.0))
    # A progress beyond the end clamps to the goal.
    assert progress_along_m(hairpin, (0.0, 0.0), progress_m=100.0) == pytest.approx(9.0)


def test_the_farthest_visible_point_stops_short_of_a_corner() -> None:
    # A box; the route bends round its corner at (3.0, 2.0): from (1.0, 2.0) east, then north.
    occupied = np.zeros((60, 60), dtype=np.bool_)
    occupied[31:50, 21:40] = True  # x in [3.1, 5.0), y in [2.1, 4.0)
    planner = RoutePlanner(make_map(occupied), inflation_m=0.0)
    route = Route(points_m=((1.0, 2.0), (3.0, 2.0), (3.0, 5.0)))
    clearance_m = 0.25
    seen = planner.farthest_visible_m(
        route, (1.0, 2.0), from_m=0.0, to_m=4.0, clearance_m=clearance_m
    )
    assert seen[1] == pytest.approx(2.0)  # not round the corner: it would cut it
    assert 1.0 < seen[0] <= 3.0
    # Brute force: every point of the sight line keeps the clearance from the box's cells...
    centers = np.argwhere(occupied) * Q  # cell centres, cell (i, j) at (i q, j q)

    def clear(a: tuple[float, float], b: tuple[float, float]) -> bool:
        for u in np.linspace(0.0, 1.0, 400):
            p = np.array(a) + u * (np.array(b) - np.array(a))
            gaps = np.maximum(np.abs(centers - p) - Q / 2, 0.0)  # point to square, per axis
            if np.hypot(gaps[:, 0], gaps[:, 1]).min() < clearance_m - Q:
                return False
        return True

    assert clear((1.0, 2.0), seen)
    # ... and a point round the corner would have the disc cut it.
    assert not clear((1.0, 2.0), point_at_m(route, 3.0))
    # Round no corner, the whole look-ahead is in sight.
    straight = Route(points_m=((1.0, 1.0), (1.0, 5.0)))
    far = planner.farthest_visible_m(straight, (1.0, 1.0), from_m=0.0, to_m=2.0, clearance_m=0.25)
    assert far == pytest.approx((1.0, 3.0))
