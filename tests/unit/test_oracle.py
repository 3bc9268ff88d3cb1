"""Oracle grids: occupancy, velocity histograms and labels from the simulator's truth."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch

from services.sensor_sim.oracle import obstacle_cells, oracle_grid, velocity_histogram
from services.sensor_sim.world import ObstacleState, World
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE
from shared.scenario import load_scenario, parse_scenario, scenario_to_dict

# q = 0.1 m, tau = 0.2 s: 1 cell/step = 0.5 m/s.
GEOMETRY = GridGeometry(
    size_cells=(64, 64), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=4
)


def disc_state(
    center: tuple[float, float], radius: float, velocity_mps: tuple[float, float] = (0.0, 0.0)
) -> ObstacleState:
    return ObstacleState(
        name="d",
        moving=True,
        shape="disc",
        position_m=np.array(center, dtype=np.float64),
        velocity_mps=np.array(velocity_mps, dtype=np.float64),
        radius_m=radius,
    )


def polygon_state(
    vertices: list[tuple[float, float]],
    *,
    moving: bool = False,
    velocity_mps: tuple[float, float] = (0.0, 0.0),
) -> ObstacleState:
    v = np.array(vertices, dtype=np.float64)
    return ObstacleState(
        name="p",
        moving=moving,
        shape="polygon",
        position_m=v.mean(axis=0),
        velocity_mps=np.array(velocity_mps, dtype=np.float64),
        vertices_m=v,
    )


def rect(x0: float, y0: float, x1: float, y1: float, **kw: Any) -> ObstacleState:
    return polygon_state([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], **kw)


def grid_for(obstacles: list[ObstacleState], **kw: Any) -> Any:
    args: dict[str, Any] = {
        "geometry": GEOMETRY,
        "robot_position_m": (0.0, 0.0),
        "mode": "perfect",
        "sigma_cells_per_step": 1.5,
        "robot_radius_m": 0.25,
    }
    args.update(kw)
    return oracle_grid(obstacles, **args)


def cells_of(grid: Any, label: int) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in torch.nonzero(grid.labels == label).tolist()}


def index(x_m: float, y_m: float) -> tuple[int, int]:
    """Grid index of a world point for a grid centred at the origin."""
    ix, iy = GEOMETRY.world_to_index(np.array([x_m, y_m]), origin_cell=(0, 0))
    return int(ix), int(iy)


# --- velocity histograms ----------------------------------------------------------------


@pytest.mark.parametrize("velocity", [(0, 0), (1, -2), (-4, 4), (3, 0)])
def test_perfect_histogram_of_an_integer_velocity_is_one_bin(velocity: tuple[int, int]) -> None:
    h = velocity_histogram(velocity, geometry=GEOMETRY, mode="perfect", sigma_cells_per_step=1.5)
    expected = np.zeros(GEOMETRY.num_velocity_bins)
    expected[GEOMETRY.bin_index(*velocity)] = 1.0
    np.testing.assert_array_equal(h, expected)


def test_perfect_histogram_splits_bilinearly_and_keeps_the_mean() -> None:
    h = velocity_histogram(
        (1.25, -0.5), geometry=GEOMETRY, mode="perfect", sigma_cells_per_step=1.5
    )
    weights = {
        (1, -1): 0.75 * 0.5,
        (1, 0): 0.75 * 0.5,
        (2, -1): 0.25 * 0.5,
        (2, 0): 0.25 * 0.5,
    }
    expected = np.zeros(GEOMETRY.num_velocity_bins)
    for v, w in weights.items():
        expected[GEOMETRY.bin_index(*v)] = w
    np.testing.assert_allclose(h, expected, atol=1e-15)
    bins = GEOMETRY.velocity_bins()
    np.testing.assert_allclose(h @ bins, [1.25, -0.5])


def test_velocities_beyond_the_range_are_clipped_into_it() -> None:
    h = velocity_histogram((6.0, -9.5), geometry=GEOMETRY, mode="perfect", sigma_cells_per_step=1.5)
    assert h[GEOMETRY.bin_index(4, -4)] == 1.0


def test_gaussian_histogram_is_centred_on_the_truth_with_variance_sigma_squared() -> None:
    wide = GridGeometry(
        size_cells=(64, 64), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=12
    )
    bins = wide.velocity_bins().astype(np.float64)
    for truth, sigma in (((0.0, 0.0), 1.5), ((1.3, -2.0), 1.5), ((-0.4, 0.7), 2.0)):
        h = velocity_histogram(truth, geometry=wide, mode="gaussian", sigma_cells_per_step=sigma)
        assert h.sum() == pytest.approx(1.0)
        mean = h @ bins
        np.testing.assert_allclose(mean, truth, atol=1e-6)
        variance = h @ (bins - mean) ** 2
        np.testing.assert_allclose(variance, [sigma**2, sigma**2], rtol=1e-3)
        cross = h @ ((bins[:, 0] - mean[0]) * (bins[:, 1] - mean[1]))
        assert cross == pytest.approx(0.0, abs=1e-9)  # independent axes


def test_gaussian_histogram_is_truncated_at_the_edges() -> None:
    h = velocity_histogram((4.0, 0.0), geometry=GEOMETRY, mode="gaussian", sigma_cells_per_step=1.5)
    assert h.sum() == pytest.approx(1.0)
    mean = h @ GEOMETRY.velocity_bins()
    assert mean[0] < 4.0  # mass cut off beyond +V pulls the mean inwards
    assert int(np.argmax(h)) == GEOMETRY.bin_index(4, 0)


def test_gaussian_needs_a_positive_sigma() -> None:
    with pytest.raises(ValueError, match="sigma"):
        velocity_histogram((0.0, 0.0), geometry=GEOMETRY, mode="gaussian", sigma_cells_per_step=0.0)


# --- occupancy ---------------------------------------------------------------------------


def test_box_on_cell_borders_marks_exactly_its_cells() -> None:
    # Cell centres at multiples of 0.1 m, borders at odd multiples of 0.05 m.
    cells = obstacle_cells(rect(0.05, 0.05, 0.35, 0.25), geometry=GEOMETRY, origin_cell=(0, 0))
    want = {index(x, y) for x in (0.1, 0.2, 0.3) for y in (0.1, 0.2)}
    assert {tuple(ij) for ij in np.argwhere(cells).tolist()} == want


def test_box_through_cell_centres_marks_the_cells_it_covers_partly() -> None:
    cells = obstacle_cells(rect(0.0, 0.0, 0.3, 0.1), geometry=GEOMETRY, origin_cell=(0, 0))
    want = {index(x, y) for x in (0.0, 0.1, 0.2, 0.3) for y in (0.0, 0.1)}
    assert {tuple(ij) for ij in np.argwhere(cells).tolist()} == want


def test_disc_marks_cells_it_reaches_into() -> None:
    # Radius 0.06 at a cell centre reaches 0.01 m into the 4 side neighbours but
    # not the diagonal ones (their corner is 0.05 * sqrt(2) = 0.0707 m away);
    # radius 0.08 reaches those too.
    cells = obstacle_cells(disc_state((0.0, 0.0), 0.06), geometry=GEOMETRY, origin_cell=(0, 0))
    want = {index(0.0, 0.0)} | {
        index(0.1 * dx, 0.1 * dy) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
    }
    assert {tuple(ij) for ij in np.argwhere(cells).tolist()} == want
    cells = obstacle_cells(disc_state((0.0, 0.0), 0.08), geometry=GEOMETRY, origin_cell=(0, 0))
    assert int(cells.sum()) == 9


def test_obstacle_off_the_grid_marks_nothing_and_keeps_its_label() -> None:
    far = disc_state((50.0, 0.0), 0.3)
    near = disc_state((1.0, 0.0), 0.3)
    grid = grid_for([far, near])
    assert grid.num_objects == 2
    assert not cells_of(grid, 1)
    assert cells_of(grid, 2)
    assert grid.robot_label == 3


def ref_square_overlaps(obstacle: ObstacleState, center: np.ndarray, half: float) -> bool:
    """One cell: a disc by its nearest point, a polygon by centre-inside or Liang-Barsky."""
    if obstacle.radius_m is not None:
        nearest = np.clip(obstacle.position_m, center - half, center + half)
        return float(np.sum((nearest - obstacle.position_m) ** 2)) < obstacle.radius_m**2
    assert obstacle.vertices_m is not None
    v = obstacle.vertices_m
    n = len(v)
    inside = False
    for i in range(n):  # ray casting towards +x
        a, b = v[i], v[(i + 1) % n]
        if (a[1] > center[1]) != (b[1] > center[1]):
            x = a[0] + (center[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            inside ^= center[0] < x
    if inside:
        return True
    lo, hi = center - half, center + half
    for i in range(n):
        p0, d = v[i], v[(i + 1) % n] - v[i]
        t0, t1 = 0.0, 1.0
        ok = True
        for p, q in (
            (-d[0], p0[0] - lo[0]),
            (d[0], hi[0] - p0[0]),
            (-d[1], p0[1] - lo[1]),
            (d[1], hi[1] - p0[1]),
        ):
            if p == 0.0:
                ok = ok and q >= 0.0
            elif p < 0.0:
                t0 = max(t0, q / p)
            else:
                t1 = min(t1, q / p)
        if ok and t0 <= t1:
            return True
    return False


@pytest.mark.reference
def test_obstacle_cells_match_a_per_cell_loop() -> None:
    rng = np.random.default_rng(0)
    small = GridGeometry(
        size_cells=(24, 20), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=2
    )
    origin = (3, -2)
    for _ in range(18):
        c = (np.array(origin) + rng.uniform(-8, 8, 2)) * 0.1
        kind = rng.random()
        if kind < 0.3:
            obstacle = disc_state((float(c[0]), float(c[1])), float(rng.uniform(0.03, 0.6)))
        elif kind < 0.6:  # axis-aligned boxes take the interval path of the kernel
            w, h = rng.uniform(0.02, 1.2, 2)
            obstacle = rect(c[0] - w / 2, c[1] - h / 2, c[0] + w / 2, c[1] + h / 2)
        else:
            n = int(rng.integers(3, 8))
            theta = np.sort(rng.uniform(0.0, 2.0 * math.pi, n))
            rad = rng.uniform(0.05, 0.8, n)
            obstacle = polygon_state(
                [
                    (c[0] + r * math.cos(t), c[1] + r * math.sin(t))
                    for r, t in zip(rad, theta, strict=True)
                ]
            )
        got = obstacle_cells(obstacle, geometry=small, origin_cell=origin)
        want = np.zeros(small.size_cells, dtype=bool)
        for i in range(small.size_cells[0]):
            for j in range(small.size_cells[1]):
                center = small.index_to_world(np.array([i, j]), origin_cell=origin)
                want[i, j] = ref_square_overlaps(obstacle, center, 0.05 - 1e-9)
        assert want.any()
        np.testing.assert_array_equal(got, want)


# --- whole grids ---------------------------------------------------------------------------


def test_perfect_grid_has_exact_bins_and_sums_to_one() -> None:
    mover = disc_state((1.0, 0.5), 0.3, velocity_mps=(0.5, -1.0))  # (1, -2) cells/step
    wall = rect(-2.0, -2.0, -1.0, 2.0)
    grid = grid_for([wall, mover])
    assert grid.occupancy.dtype == torch.float32 and grid.velocity_pdf.dtype == torch.float32
    assert grid.labels.dtype == torch.int64
    torch.testing.assert_close(grid.velocity_pdf.sum(dim=0), torch.ones(64, 64))
    moving = grid.labels == 2
    assert moving.any()
    expected = torch.zeros(GEOMETRY.num_velocity_bins)
    expected[GEOMETRY.bin_index(1, -2)] = 1.0
    torch.testing.assert_close(
        grid.velocity_pdf[:, moving], expected[:, None].expand(-1, int(moving.sum()))
    )
    still = torch.zeros(GEOMETRY.num_velocity_bins)
    still[GEOMETRY.bin_index(0, 0)] = 1.0
    walls = grid.labels == 1
    torch.testing.assert_close(
        grid.velocity_pdf[:, walls], still[:, None].expand(-1, int(walls.sum()))
    )
    assert torch.equal(grid.occupancy, ((grid.labels == 1) | (grid.labels == 2)).float())
    free = grid.labels == LABEL_FREE
    torch.testing.assert_close(
        grid.velocity_pdf[:, free],
        torch.full((GEOMETRY.num_velocity_bins, int(free.sum())), 1 / 81),
    )


def test_gaussian_grid_blurs_moving_obstacles_only() -> None:
    mover = disc_state((1.0, 0.5), 0.3, velocity_mps=(0.5, -1.0))
    wall = rect(-2.0, -2.0, -1.0, 2.0)
    grid = grid_for([wall, mover], mode="gaussian", sigma_cells_per_step=1.5)
    h = velocity_histogram(
        (1.0, -2.0), geometry=GEOMETRY, mode="gaussian", sigma_cells_per_step=1.5
    )
    moving = grid.labels == 2
    torch.testing.assert_close(
        grid.velocity_pdf[:, moving],
        torch.from_numpy(h).float()[:, None].expand(-1, int(moving.sum())),
    )
    assert grid.velocity_pdf[GEOMETRY.bin_index(0, 0), grid.labels == 1].eq(1.0).all()


def test_labels_per_obstacle_and_robot_cells() -> None:
    obstacles = [
        rect(-2.0, -2.0, -1.0, 2.0),
        disc_state((1.0, 0.5), 0.3),
        disc_state((0.0, -1.5), 0.2),
    ]
    robot_at = (0.03, -0.02)
    grid = grid_for(obstacles, robot_position_m=robot_at, robot_radius_m=0.25)
    assert grid.num_objects == 3 and grid.robot_label == 4
    assert grid.origin_cell == GEOMETRY.origin_cell_for(robot_at)
    for k, obstacle in enumerate(obstacles, start=1):
        cells = obstacle_cells(obstacle, geometry=GEOMETRY, origin_cell=grid.origin_cell)
        assert cells_of(grid, k) == {tuple(ij) for ij in np.argwhere(cells).tolist()}
    # Robot cells: centre within 0.25 m of the robot's true position (loop reference).
    want = set()
    for i in range(64):
        for j in range(64):
            x, y = GEOMETRY.index_to_world(np.array([i, j]), origin_cell=grid.origin_cell)
            if math.hypot(x - robot_at[0], y - robot_at[1]) <= 0.25:
                want.add((i, j))
    assert cells_of(grid, 4) == want
    assert GEOMETRY.center_index in want
    robot = grid.labels == 4
    assert grid.occupancy[robot].eq(0.0).all()
    labelled = {LABEL_FREE, 1, 2, 3, 4}
    assert set(grid.labels.unique().tolist()) == labelled


def test_an_obstacle_over_the_robot_keeps_its_label() -> None:
    touching = disc_state((0.3, 0.0), 0.2)  # reaches 0.1 m into the robot's disc
    grid = grid_for([touching], robot_radius_m=0.25)
    assert grid.labels[index(0.2, 0.0)] == 1
    assert grid.occupancy[index(0.2, 0.0)] == 1.0
    assert grid.labels[GEOMETRY.center_index] == 2


def test_later_obstacles_win_where_they_overlap() -> None:
    wall = rect(0.5, -1.0, 1.5, 1.0)
    mover = disc_state((0.5, 0.0), 0.3, velocity_mps=(1.0, 0.0))
    grid = grid_for([wall, mover])
    assert grid.labels[index(0.5, 0.0)] == 2
    assert grid.velocity_pdf[GEOMETRY.bin_index(2, 0), *index(0.5, 0.0)] == 1.0
    assert grid.labels[index(1.2, 0.0)] == 1


def test_grid_from_a_world_follows_the_robot_and_the_obstacles() -> None:
    data: dict[str, Any] = scenario_to_dict(load_scenario("crossroad"))
    for m in data["moving_obstacles"]:
        m["start_jitter_m"] = 0.0
    s = parse_scenario(data, source="test")
    world = World(s, seed=0)
    for _ in range(5):
        world.advance()
    position = np.array([0.12, -1.03])
    grid = oracle_grid(
        world,
        geometry=s.geometry,
        robot_position_m=position,
        mode="perfect",
        sigma_cells_per_step=1.5,
        robot_radius_m=s.robot.radius_m,
    )
    assert grid.num_objects == 6
    assert grid.origin_cell == (1, -10)
    # "right" (label 6) started at x = 2.7 moving -1 m/s: at t = 1 s it is at (1.7, 0).
    cells = cells_of(grid, 6)
    centers = [s.geometry.index_to_world(np.array(c), origin_cell=grid.origin_cell) for c in cells]
    np.testing.assert_allclose(np.mean(centers, axis=0), [1.7, 0.0], atol=0.02)
    bin_left = s.geometry.bin_index(-2, 0)
    assert all(grid.velocity_pdf[bin_left, i, j] == 1.0 for i, j in cells)
