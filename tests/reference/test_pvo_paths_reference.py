"""The path PVO (differential-drive candidates) held against slow per-cell loops.

Two references: the per-cell loop for one step of any path
(``reference_path_bin_maxima``), and, for straight paths, the straight-line
kernel's own reference (``reference_bin_maxima``), so that the two kernels agree
where both apply.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.pvo_planner.pvo_paths import path_bin_maxima
from services.pvo_planner.reference import reference_bin_maxima, reference_path_bin_maxima
from shared.geometry import GridGeometry

pytestmark = pytest.mark.reference


def _random_grid(
    seed: int, *, size: tuple[int, int], max_v: int, num_objects: int
) -> tuple[GridGeometry, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    geometry = GridGeometry(
        size_cells=size, cell_size_m=0.2, step_s=0.5, max_velocity_cells_per_step=max_v
    )
    occupancy = rng.random(size).astype(np.float32)
    hist = rng.random((geometry.num_velocity_bins, *size)) ** 3
    hist[rng.random(hist.shape) < 0.3] = 0.0
    hist[0] += 1e-3
    velocity_pdf = (hist / hist.sum(axis=0, keepdims=True)).astype(np.float32)
    labels = rng.integers(-1, num_objects + 2, size=size).astype(np.int64)  # -1 .. K+1
    return geometry, occupancy, velocity_pdf, labels


def _kernel(
    geometry, occupancy, velocity_pdf, labels, *, num_objects, paths, radius, standing=None
):
    return path_bin_maxima(
        torch.from_numpy(occupancy),
        torch.from_numpy(velocity_pdf),
        torch.from_numpy(labels),
        num_objects=num_objects,
        geometry=geometry,
        positions_cells=torch.from_numpy(paths),
        robot_radius_cells=radius,
        standing=None if standing is None else torch.from_numpy(standing),
    ).numpy()


@pytest.mark.parametrize("seed", range(4))
def test_random_paths_match_the_per_cell_loop(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    num_objects = int(rng.integers(0, 4))
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        seed, size=(11, 9), max_v=1, num_objects=num_objects
    )
    horizon = 3
    steps = rng.integers(-2, 3, size=(4, horizon, 2))
    start = rng.integers(-1, 2, size=(4, 1, 2))
    paths = np.concatenate([start, start + np.cumsum(steps, axis=1)], axis=1).astype(np.int64)
    # Rows shared between paths are evaluated once: repeat a path, and share a prefix.
    paths[1, :2] = paths[0, :2]
    paths[3] = paths[2]
    standing = rng.random((4, horizon)) < 0.4
    standing[3] = ~standing[2]
    radius = float(rng.choice([0.0, 0.7, 1.3]))
    got = _kernel(
        geometry,
        occupancy,
        velocity_pdf,
        labels,
        num_objects=num_objects,
        paths=paths,
        radius=radius,
        standing=standing,
    )
    assert got.shape == (4, horizon, num_objects + 1, geometry.num_velocity_bins)
    for r in range(4):
        for t in range(1, horizon + 1):
            for n in range(geometry.num_velocity_bins):
                expected = reference_path_bin_maxima(
                    occupancy.astype(np.float64),
                    velocity_pdf.astype(np.float64),
                    labels,
                    num_objects=num_objects,
                    geometry=geometry,
                    path=[(int(p[0]), int(p[1])) for p in paths[r]],
                    step=t,
                    bin_index=n,
                    robot_radius_cells=radius,
                    standing=bool(standing[r, t - 1]),
                )
                np.testing.assert_allclose(got[r, t - 1, :, n], expected, rtol=1e-6, atol=1e-7)


def test_straight_paths_match_the_straight_line_reference() -> None:
    num_objects = 2
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        7, size=(13, 13), max_v=1, num_objects=num_objects
    )
    horizon = 3
    velocities = np.array([[0, 0], [1, 0], [2, -1], [-1, 2]], dtype=np.int64)
    offsets = np.array([[0, 0], [1, -1], [0, 1], [-1, 0]], dtype=np.int64)
    t = np.arange(horizon + 1)[None, :, None]
    paths = offsets[:, None, :] + t * velocities[:, None, :]
    got = _kernel(
        geometry, occupancy, velocity_pdf, labels, num_objects=num_objects, paths=paths, radius=1.0
    )
    for r in range(velocities.shape[0]):
        for step in range(1, horizon + 1):
            for n in range(geometry.num_velocity_bins):
                expected = reference_bin_maxima(
                    occupancy.astype(np.float64),
                    velocity_pdf.astype(np.float64),
                    labels,
                    num_objects=num_objects,
                    geometry=geometry,
                    robot_velocity=(int(velocities[r, 0]), int(velocities[r, 1])),
                    step=step,
                    bin_index=n,
                    robot_radius_cells=1.0,
                    robot_offset=(int(offsets[r, 0]), int(offsets[r, 1])),
                )
                np.testing.assert_allclose(got[r, step - 1, :, n], expected, rtol=1e-6, atol=1e-7)


def test_a_path_leaving_the_grid_counts_only_the_cells_on_it() -> None:
    geometry, occupancy, velocity_pdf, labels = _random_grid(3, size=(7, 7), max_v=1, num_objects=1)
    paths = np.array([[[0, 0], [3, 0], [6, 0], [9, 0]]], dtype=np.int64)  # off the grid at step 2
    got = _kernel(geometry, occupancy, velocity_pdf, labels, num_objects=1, paths=paths, radius=0.5)
    for step in (1, 2, 3):
        for n in range(geometry.num_velocity_bins):
            expected = reference_path_bin_maxima(
                occupancy.astype(np.float64),
                velocity_pdf.astype(np.float64),
                labels,
                num_objects=1,
                geometry=geometry,
                path=[(0, 0), (3, 0), (6, 0), (9, 0)],
                step=step,
                bin_index=n,
                robot_radius_cells=0.5,
            )
            np.testing.assert_allclose(got[0, step - 1, :, n], expected, rtol=1e-6, atol=1e-7)


def test_bad_shapes_are_refused() -> None:
    geometry, occupancy, velocity_pdf, labels = _random_grid(0, size=(5, 5), max_v=1, num_objects=0)
    with pytest.raises(ValueError, match="positions_cells"):
        _kernel(
            geometry,
            occupancy,
            velocity_pdf,
            labels,
            num_objects=0,
            paths=np.zeros((2, 1, 2), dtype=np.int64),
            radius=1.0,
        )
    with pytest.raises(ValueError, match="standing"):
        _kernel(
            geometry,
            occupancy,
            velocity_pdf,
            labels,
            num_objects=0,
            paths=np.zeros((2, 3, 2), dtype=np.int64),
            radius=1.0,
            standing=np.zeros((2, 3), dtype=bool),
        )
