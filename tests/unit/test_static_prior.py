"""The static map folded into the grid, against slow, obvious loops on random inputs."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import torch

from services.pvo_planner.static_prior import (
    geodesic_reach,
    with_static_map,
    with_unknown_occupancy,
    without_thin_unknown,
)
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid

GEOMETRY = GridGeometry(
    size_cells=(21, 19), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=2
)


def reference_reach(barrier: np.ndarray, start: tuple[int, int], steps: int) -> np.ndarray:
    """Breadth-first search, 8-connected, through non-barrier cells; faces of barriers touched."""
    nx, ny = barrier.shape
    dist = np.full((nx, ny), -1)
    dist[start] = 0
    queue = deque([start])
    while queue:
        x, y = queue.popleft()
        if dist[x, y] == steps:
            continue
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                u, v = x + dx, y + dy
                if 0 <= u < nx and 0 <= v < ny and dist[u, v] < 0 and not barrier[u, v]:
                    dist[u, v] = dist[x, y] + 1
                    queue.append((u, v))
    reached = dist >= 0
    out = reached.copy()
    for x in range(nx):
        for y in range(ny):
            if barrier[x, y]:
                near = reached[max(x - 1, 0) : x + 2, max(y - 1, 0) : y + 2]
                out[x, y] = out[x, y] or bool(near.any())
    return out


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_geodesic_reach_matches_a_breadth_first_search(seed: int) -> None:
    rng = np.random.default_rng(seed)
    barrier = rng.random((21, 19)) < 0.3
    start = (10, 9)
    barrier[start] = False
    steps = int(rng.integers(0, 12))
    got = geodesic_reach(torch.from_numpy(barrier), start_index=start, reach_cells=steps)
    np.testing.assert_array_equal(got.numpy(), reference_reach(barrier, start, steps))


def reference_thin(unknown: np.ndarray, radius: float) -> np.ndarray:
    """Unknown cells that some disc of ``radius`` (cells wholly unknown or off the grid) covers."""
    nx, ny = unknown.shape
    reach = math.floor(radius)
    offsets = [
        (dx, dy)
        for dx in range(-reach, reach + 1)
        for dy in range(-reach, reach + 1)
        if dx * dx + dy * dy <= radius * radius + 1e-9
    ]

    def is_unknown(x: int, y: int) -> bool:
        return not (0 <= x < nx and 0 <= y < ny) or bool(unknown[x, y])

    centres = np.array(
        [
            [all(is_unknown(x + dx, y + dy) for dx, dy in offsets) for y in range(ny)]
            for x in range(nx)
        ]
    )
    covered = np.zeros_like(unknown)
    for x in range(nx):
        for y in range(ny):
            if centres[x, y]:
                for dx, dy in offsets:
                    if 0 <= x + dx < nx and 0 <= y + dy < ny:
                        covered[x + dx, y + dy] = True
    return unknown & covered


def grid_with(
    labels: np.ndarray, *, num_objects: int, occupancy: np.ndarray | None = None
) -> DynamicGrid:
    nx, ny = GEOMETRY.size_cells
    n = GEOMETRY.num_velocity_bins
    occ = torch.full((nx, ny), 0.5) if occupancy is None else torch.from_numpy(occupancy)
    return DynamicGrid(
        geometry=GEOMETRY,
        origin_cell=(0, 0),
        occupancy=occ.float(),
        velocity_pdf=torch.full((n, nx, ny), 1.0 / n),
        labels=torch.from_numpy(labels.astype(np.int64)),
        num_objects=num_objects,
    )


@pytest.mark.parametrize(("seed", "radius"), [(0, 1.0), (1, 2.0), (2, 1.5), (3, 2.5)])
def test_thin_unknown_is_dropped_as_the_reference_opening_says(seed: int, radius: float) -> None:
    rng = np.random.default_rng(10 + seed)
    # Blobs of unknown with holes and slivers.
    unknown = rng.random((21, 19)) < 0.75
    labels = np.where(unknown, LABEL_UNKNOWN, LABEL_FREE)
    cx, cy = GEOMETRY.center_index
    labels[cx, cy] = 1  # the robot (K = 0)
    unknown[cx, cy] = False
    out = without_thin_unknown(grid_with(labels, num_objects=0), radius_cells=radius)
    kept = out.labels.numpy() == LABEL_UNKNOWN
    np.testing.assert_array_equal(kept, reference_thin(unknown, radius))
    assert kept.sum() < unknown.sum()  # the case drops something
    assert int(out.labels[cx, cy]) == 1


def test_static_cells_become_a_still_wall_and_unreachable_unknown_is_dropped() -> None:
    nx, ny = GEOMETRY.size_cells
    cx, cy = GEOMETRY.center_index
    labels = np.full((nx, ny), LABEL_FREE)
    labels[:, cy + 5 :] = LABEL_UNKNOWN  # unseen space beyond a wall
    static = np.zeros((nx, ny), dtype=bool)
    static[:, cy + 4] = True  # a wall across the whole grid
    labels[3, cy + 3] = 1  # the BOF's hit on the wall's face: an object beside it
    labels[3, cy - 6] = 1  # the same object's far cell, not beside the wall
    labels[cx, cy] = 2  # the robot
    occupancy = np.full((nx, ny), 0.5, dtype=np.float32)
    out = with_static_map(
        grid_with(labels, num_objects=1, occupancy=occupancy),
        torch.from_numpy(static),
        reach_cells=30,
    )
    assert out.num_objects == 2
    wall = out.labels.numpy() == 2
    assert wall[:, cy + 4].all()
    assert wall[3, cy + 3]  # beside the wall: the wall
    assert int(out.labels[3, cy - 6]) == 1
    assert int(out.labels[cx, cy]) == 3  # the robot's label moves to K + 2
    assert float(out.occupancy[5, cy + 4]) == 1.0
    still = GEOMETRY.bin_index(0, 0)
    assert float(out.velocity_pdf[still, 5, cy + 4]) == 1.0
    assert float(out.velocity_pdf[:, 5, cy + 4].sum()) == pytest.approx(1.0)
    # Behind a wall that spans the grid nothing unknown can reach the robot.
    assert not bool((out.labels == LABEL_UNKNOWN).any())


def test_unknown_behind_a_wall_with_a_gap_stays_within_reach() -> None:
    nx, ny = GEOMETRY.size_cells
    cx, cy = GEOMETRY.center_index
    labels = np.full((nx, ny), LABEL_FREE)
    labels[:, cy + 5 :] = LABEL_UNKNOWN
    labels[cx, cy] = 1
    static = np.zeros((nx, ny), dtype=bool)
    static[:, cy + 4] = True
    static[cx - 1 : cx + 2, cy + 4] = False  # a gap in front of the robot
    near = with_static_map(
        grid_with(labels, num_objects=0), torch.from_numpy(static), reach_cells=30
    )
    assert bool((near.labels == LABEL_UNKNOWN).any())
    # With too little reach to get through the gap, it is dropped again.
    far = with_static_map(grid_with(labels, num_objects=0), torch.from_numpy(static), reach_cells=4)
    assert not bool((far.labels == LABEL_UNKNOWN).any())


def test_unknown_occupancy_maps_the_prior_and_keeps_the_order() -> None:
    nx, ny = GEOMETRY.size_cells
    labels = np.full((nx, ny), LABEL_UNKNOWN)
    labels[0, 0] = LABEL_FREE
    occupancy = np.linspace(0.0, 1.0, nx * ny, dtype=np.float32).reshape(nx, ny)
    occupancy[1, 0] = 0.5
    out = with_unknown_occupancy(grid_with(labels, num_objects=0, occupancy=occupancy), prior=0.3)
    got = out.occupancy.numpy()
    assert got[1, 0] == pytest.approx(0.3)
    assert got[0, 0] == occupancy[0, 0]  # free cells keep theirs
    unknown = labels == LABEL_UNKNOWN
    order = np.argsort(occupancy[unknown])
    assert (np.diff(got[unknown][order]) >= -1e-7).all()
    assert got[unknown].max() == pytest.approx(occupancy[unknown].max())
    with pytest.raises(ValueError, match="prior"):
        with_unknown_occupancy(grid_with(labels, num_objects=0), prior=1.0)
