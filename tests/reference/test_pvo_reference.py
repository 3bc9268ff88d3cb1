"""The vectorised PVO held against a slow, obvious per-cell loop (eqs. (5)-(9)).

The reference re-derives the geometry independently: it measures the distance
between the swept segment ``(t-1) v' -> t v'`` and each cell's square through
the square's four edges (segment-segment distances), not through the slab
test and vertex distances the kernel uses, and it never uses the
``SO_t = SO_1 + (t-1) v'`` translation. It lives in ``services.pvo_planner.reference``
so that ``pvonav bench`` can time it.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.pvo_planner import pvo
from services.pvo_planner.pvo import (
    TOUCH_TOLERANCE_CELLS,
    collision_terms,
    search_stencil,
    segment_square_distance,
)
from services.pvo_planner.reference import (
    reference_collision_terms,
    reference_exclusive_terms,
    reference_segment_square,
)
from shared.geometry import GridGeometry

pytestmark = pytest.mark.reference


@pytest.fixture(params=["rows", "bags"])
def unknown_way(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Force how the kernel takes unknown space's maxima (it chooses by cost otherwise):
    cell by cell per row, or per bag through the range look-ups."""
    way = str(request.param)
    monkeypatch.setattr(pvo, "_NS_PER_ROW_CELL", 0.0 if way == "rows" else 1e9)
    return way


def _random_grid(
    seed: int, *, size: tuple[int, int], max_v: int, num_objects: int
) -> tuple[GridGeometry, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    geometry = GridGeometry(
        size_cells=size, cell_size_m=0.2, step_s=0.5, max_velocity_cells_per_step=max_v
    )
    occupancy = rng.random(size).astype(np.float32)
    hist = rng.random((geometry.num_velocity_bins, *size)) ** 3  # peaky, like real histograms
    hist[rng.random(hist.shape) < 0.3] = 0.0  # exact zeros exercise the sparse path
    hist[0] += 1e-3
    velocity_pdf = (hist / hist.sum(axis=0, keepdims=True)).astype(np.float32)
    labels = rng.integers(-1, num_objects + 2, size=size).astype(np.int64)  # -1 .. K+1
    return geometry, occupancy, velocity_pdf, labels


def _assert_matches_reference(
    geometry: GridGeometry,
    occupancy: np.ndarray,
    velocity_pdf: np.ndarray,
    labels: np.ndarray,
    *,
    num_objects: int,
    robot_velocities: np.ndarray,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets: np.ndarray | None = None,
) -> torch.Tensor:
    """Run the kernel (float32) and the reference (float64); return the kernel's P_{0:t}."""
    terms = collision_terms(
        torch.from_numpy(occupancy),
        torch.from_numpy(velocity_pdf),
        torch.from_numpy(labels),
        num_objects=num_objects,
        geometry=geometry,
        robot_velocities=torch.from_numpy(robot_velocities),
        horizon_steps=horizon_steps,
        robot_radius_cells=robot_radius_cells,
        robot_offsets_cells=None if robot_offsets is None else torch.from_numpy(robot_offsets),
    )
    ref_per_object, ref_cumulative = reference_collision_terms(
        occupancy.astype(np.float64),
        velocity_pdf.astype(np.float64),
        labels,
        num_objects=num_objects,
        geometry=geometry,
        robot_velocities=robot_velocities,
        horizon_steps=horizon_steps,
        robot_radius_cells=robot_radius_cells,
        robot_offsets=robot_offsets,
    )
    # float32 kernel against a float64 loop: sums of up to N terms in float32.
    torch.testing.assert_close(
        terms.per_object, torch.from_numpy(ref_per_object).float(), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(
        terms.cumulative, torch.from_numpy(ref_cumulative).float(), rtol=1e-5, atol=1e-6
    )
    return terms.cumulative


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_collision_terms_match_reference_on_random_grids(seed: int, unknown_way: str) -> None:
    rng = np.random.default_rng(100 + seed)
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        seed, size=(15, 17), max_v=2, num_objects=3
    )
    cumulative = _assert_matches_reference(
        geometry,
        occupancy,
        velocity_pdf,
        labels,
        num_objects=3,
        robot_velocities=rng.integers(-3, 4, size=(4, 2)).astype(np.int64),
        horizon_steps=3,
        robot_radius_cells=float(rng.uniform(0.3, 1.6)),
    )
    assert float(cumulative.max()) > 0.0  # the test must exercise something


@pytest.mark.parametrize("seed", [0, 1])
def test_collision_terms_match_reference_for_motions_that_start_off_centre(seed: int) -> None:
    # The control rule's stopping points: motions that start away from the centre
    # cell, standing ones (v = 0) among them, some reaching off the grid.
    rng = np.random.default_rng(200 + seed)
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        seed + 7, size=(15, 13), max_v=2, num_objects=2
    )
    velocities = rng.integers(-2, 3, size=(5, 2)).astype(np.int64)
    velocities[:2] = 0
    offsets = rng.integers(-6, 7, size=(5, 2)).astype(np.int64)
    cumulative = _assert_matches_reference(
        geometry,
        occupancy,
        velocity_pdf,
        labels,
        num_objects=2,
        robot_velocities=velocities,
        horizon_steps=3,
        robot_radius_cells=float(rng.uniform(0.3, 1.6)),
        robot_offsets=offsets,
    )
    assert float(cumulative.max()) > 0.0


@pytest.mark.parametrize("seed", [0, 1])
def test_terms_exclusive_over_steps_match_reference(seed: int) -> None:
    rng = np.random.default_rng(300 + seed)
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        seed + 11, size=(13, 15), max_v=2, num_objects=2
    )
    velocities = rng.integers(-2, 3, size=(4, 2)).astype(np.int64)
    offsets = rng.integers(-4, 5, size=(4, 2)).astype(np.int64)
    radius = float(rng.uniform(0.3, 1.6))
    terms = collision_terms(
        torch.from_numpy(occupancy),
        torch.from_numpy(velocity_pdf),
        torch.from_numpy(labels),
        num_objects=2,
        geometry=geometry,
        robot_velocities=torch.from_numpy(velocities),
        robot_offsets_cells=torch.from_numpy(offsets),
        horizon_steps=4,
        robot_radius_cells=radius,
        exclusive_over_steps=True,
    )
    prefix, suffix = reference_exclusive_terms(
        occupancy.astype(np.float64),
        velocity_pdf.astype(np.float64),
        labels,
        num_objects=2,
        geometry=geometry,
        robot_velocities=velocities,
        horizon_steps=4,
        robot_radius_cells=radius,
        robot_offsets=offsets,
    )
    assert terms.per_object_prefix is not None and terms.per_object_suffix is not None
    torch.testing.assert_close(
        terms.per_object_prefix, torch.from_numpy(prefix).float(), rtol=1e-5, atol=1e-6
    )
    torch.testing.assert_close(
        terms.per_object_suffix, torch.from_numpy(suffix).float(), rtol=1e-5, atol=1e-6
    )
    assert float(terms.per_object_prefix.max()) > 0.0
    # Both count each hypothesis once over the whole horizon at the ends.
    torch.testing.assert_close(terms.per_object_prefix[:, -1], terms.per_object_suffix[:, 0])


def test_collision_terms_match_reference_when_most_cells_are_out_of_reach() -> None:
    # Slow candidates on a wide grid: most object cells lie outside every search
    # region, which the kernel skips without looking them up.
    rng = np.random.default_rng(42)
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        42, size=(27, 25), max_v=1, num_objects=5
    )
    _assert_matches_reference(
        geometry,
        occupancy,
        velocity_pdf,
        labels,
        num_objects=5,
        robot_velocities=rng.integers(-1, 2, size=(5, 2)).astype(np.int64),
        horizon_steps=2,
        robot_radius_cells=0.8,
    )


@pytest.mark.parametrize("radius", [1.0, 1.5])
def test_collision_terms_match_reference_with_integer_tangencies(radius: float) -> None:
    # rho = 1.5 and rho = 1 put many cells exactly at distance rho of the swept
    # segment: both implementations must agree that touching counts.
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        7, size=(13, 11), max_v=1, num_objects=2
    )
    _assert_matches_reference(
        geometry,
        occupancy,
        velocity_pdf,
        labels,
        num_objects=2,
        robot_velocities=np.array([[0, 0], [2, 0], [1, 1], [-2, 1]], dtype=np.int64),
        horizon_steps=2,
        robot_radius_cells=radius,
    )


def test_collision_terms_match_reference_for_fast_motions_either_way(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Search regions long enough that their intervals need the top look-up level
    # several times (more than 16 cells), along x and along y, and some that
    # leave the grid; mostly unknown space, so the look-ups carry the answer.
    rng = np.random.default_rng(77)
    geometry, occupancy, velocity_pdf, labels = _random_grid(
        77, size=(37, 35), max_v=1, num_objects=2
    )
    labels[rng.random(labels.shape) < 0.6] = 0
    velocities = np.array([[0, 0], [15, 3], [-2, 16], [12, -12], [-17, 0]], dtype=np.int64)
    ref_per_object, _ = reference_collision_terms(
        occupancy.astype(np.float64),
        velocity_pdf.astype(np.float64),
        labels,
        num_objects=2,
        geometry=geometry,
        robot_velocities=velocities,
        horizon_steps=2,
        robot_radius_cells=1.3,
    )
    for cost in (0.0, 1e9):  # cell by cell, then by bag look-ups
        monkeypatch.setattr(pvo, "_NS_PER_ROW_CELL", cost)
        terms = collision_terms(
            torch.from_numpy(occupancy),
            torch.from_numpy(velocity_pdf),
            torch.from_numpy(labels),
            num_objects=2,
            geometry=geometry,
            robot_velocities=torch.from_numpy(velocities),
            horizon_steps=2,
            robot_radius_cells=1.3,
        )
        torch.testing.assert_close(
            terms.per_object, torch.from_numpy(ref_per_object).float(), rtol=1e-5, atol=1e-6
        )
    assert float(ref_per_object[..., 0].max()) > 0.1


def test_segment_square_distance_matches_edge_based_reference() -> None:
    rng = np.random.default_rng(3)
    centers = rng.integers(-6, 7, size=(200, 2)).astype(np.float64)
    for _ in range(40):
        ax, ay, bx, by = (float(x) for x in rng.uniform(-5, 5, size=4))
        if rng.random() < 0.2:
            bx, by = ax, ay  # a point
        fast = segment_square_distance((ax, ay), (bx, by), centers)
        slow = np.array(
            [reference_segment_square((ax, ay), (bx, by), (cx, cy)) for cx, cy in centers.tolist()]
        )
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)


@pytest.mark.parametrize("radius", [0.0, 0.5, 1.0, 1.37, 2.5])
def test_search_stencil_matches_brute_force(radius: float) -> None:
    for v in [(0, 0), (3, 0), (0, -2), (2, 2), (-3, 1), (5, -4)]:
        stencil = {tuple(d) for d in search_stencil(v, robot_radius_cells=radius).tolist()}
        brute = {
            (dx, dy)
            for dx in range(-12, 13)
            for dy in range(-12, 13)
            if reference_segment_square((0.0, 0.0), (float(v[0]), float(v[1])), (dx, dy))
            <= radius + TOUCH_TOLERANCE_CELLS
        }
        assert stencil == brute, v
