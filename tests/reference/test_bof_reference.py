"""The BOF kernels held against slow, obvious per-cell Python loops on small random grids.

The loops live in ``services.bof_estimator.reference`` so that ``pvonav bench`` can time them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.bof_estimator.cluster import cluster
from services.bof_estimator.filter import BofParams, BofState, predict, update
from services.bof_estimator.reference import (
    cluster_reference,
    observe_reference,
    predict_reference,
    update_reference,
)
from services.bof_estimator.sensor_model import observe_scan
from shared.geometry import GridGeometry

pytestmark = pytest.mark.reference

GEOMETRY = GridGeometry(
    size_cells=(9, 11), cell_size_m=0.25, step_s=0.1, max_velocity_cells_per_step=2
)


def random_state(geometry: GridGeometry, gen: torch.Generator) -> BofState:
    nx, ny = geometry.size_cells
    n = geometry.num_velocity_bins
    occ = torch.rand((nx, ny), generator=gen, dtype=torch.float64) * 0.98 + 0.01
    # Peaked histograms, so that a wrong shift or bin order cannot hide in the average.
    vel = torch.rand((n, nx, ny), generator=gen, dtype=torch.float64) ** 4 + 1e-3
    vel = vel / vel.sum(0)
    return BofState(occupancy=occ.float(), velocity_pdf=vel.float())


# --- predict -------------------------------------------------------------------


@pytest.mark.parametrize(
    "shift", [(0, 0), (1, 0), (0, -1), (2, -3), (-4, 5), (8, -8), (10, 0), (0, -12), (11, 0)]
)
@pytest.mark.parametrize("seed", [0, 1])
def test_predict_matches_reference(shift: tuple[int, int], seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    params = BofParams(occupancy_transition=0.05, velocity_noise=0.3, birth_weight=0.01)
    state = random_state(GEOMETRY, gen)
    got = predict(state, geometry=GEOMETRY, params=params, ego_shift_cells=shift)
    ref_occ, ref_vel = predict_reference(
        state, geometry=GEOMETRY, params=params, ego_shift_cells=shift
    )
    torch.testing.assert_close(got.occupancy, torch.from_numpy(ref_occ).float())
    torch.testing.assert_close(got.velocity_pdf, torch.from_numpy(ref_vel).float())


def test_predict_matches_reference_without_noise_and_other_velocity_range() -> None:
    geometry = GridGeometry(
        size_cells=(10, 7), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=3
    )
    gen = torch.Generator().manual_seed(7)
    params = BofParams(occupancy_transition=0.0, velocity_noise=0.0, birth_weight=1e-3)
    state = random_state(geometry, gen)
    for shift in [(0, 0), (-2, 1)]:
        got = predict(state, geometry=geometry, params=params, ego_shift_cells=shift)
        ref_occ, ref_vel = predict_reference(
            state, geometry=geometry, params=params, ego_shift_cells=shift
        )
        torch.testing.assert_close(got.occupancy, torch.from_numpy(ref_occ).float())
        torch.testing.assert_close(got.velocity_pdf, torch.from_numpy(ref_vel).float())


def test_repeated_predictions_match_reference() -> None:
    """The cached scratch buffers must not leak one call's values into the next."""
    gen = torch.Generator().manual_seed(3)
    params = BofParams()
    state = random_state(GEOMETRY, gen)
    for shift in [(1, 1), (0, 0), (1, 1), (-3, 0), (1, 1)]:
        ref_occ, ref_vel = predict_reference(
            state, geometry=GEOMETRY, params=params, ego_shift_cells=shift
        )
        state = predict(state, geometry=GEOMETRY, params=params, ego_shift_cells=shift)
        torch.testing.assert_close(state.occupancy, torch.from_numpy(ref_occ).float())
        torch.testing.assert_close(state.velocity_pdf, torch.from_numpy(ref_vel).float())


# --- update --------------------------------------------------------------------


def test_update_matches_reference() -> None:
    gen = torch.Generator().manual_seed(11)
    state = random_state(GEOMETRY, gen)
    nx, ny = GEOMETRY.size_cells
    observed = torch.rand((nx, ny), generator=gen)
    observed[::3, ::2] = 0.5
    observed[0, 0] = 0.999999
    got = update(state, observed)
    ref = update_reference(state.occupancy.double().numpy(), observed.double().numpy())
    torch.testing.assert_close(got.occupancy, torch.from_numpy(ref).float())
    assert got.velocity_pdf is state.velocity_pdf


# --- observe_scan ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("num_beams", "angle_min_rad", "full_circle"),
    [(90, -math.pi, True), (37, -1.2, False), (200, 0.3, True), (5, 2.5, False)],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_observe_scan_matches_reference(
    num_beams: int, angle_min_rad: float, full_circle: bool, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    geometry = GridGeometry(
        size_cells=(21, 17), cell_size_m=0.2, step_s=0.1, max_velocity_cells_per_step=2
    )
    inc = 2 * math.pi / num_beams if full_circle else 2.4 / num_beams
    range_max_m = 1.9
    ranges = rng.uniform(0.0, 2.4, num_beams).astype(np.float32)
    ranges[rng.random(num_beams) < 0.1] = np.inf
    ranges[rng.random(num_beams) < 0.05] = np.nan
    ranges[rng.random(num_beams) < 0.05] = 0.01  # below range_min
    sensor_position_m = (float(rng.uniform(-4, 4)), float(rng.uniform(-4, 4)))
    sensor_yaw_rad = float(rng.uniform(-4, 4))
    origin_cell = geometry.origin_cell_for(sensor_position_m)
    got = observe_scan(
        ranges,
        angle_min_rad=angle_min_rad,
        angle_increment_rad=inc,
        range_min_m=0.05,
        range_max_m=range_max_m,
        sensor_position_m=sensor_position_m,
        sensor_yaw_rad=sensor_yaw_rad,
        origin_cell=origin_cell,
        geometry=geometry,
        p_occupied_hit=0.8,
        p_occupied_free=0.3,
    )
    ref = observe_reference(
        ranges.astype(np.float64),
        angle_min_rad=angle_min_rad,
        angle_increment_rad=inc,
        range_min_m=0.05,
        range_max_m=range_max_m,
        sensor_position_m=sensor_position_m,
        sensor_yaw_rad=sensor_yaw_rad,
        origin_cell=origin_cell,
        geometry=geometry,
        p_hit=0.8,
        p_free=0.3,
    )
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, torch.from_numpy(ref).float(), rtol=0, atol=0)
    # The test says something: every kind of cell occurs.
    assert {0.3, 0.5, 0.8} <= set(np.unique(ref).round(6).tolist())


# --- cluster ---------------------------------------------------------------------


@pytest.mark.parametrize("split", [0.5, 1.0, 2.0, math.inf])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cluster_matches_reference(split: float, seed: int) -> None:
    geometry = GridGeometry(
        size_cells=(14, 12), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=2
    )
    gen = torch.Generator().manual_seed(seed)
    state = random_state(geometry, gen)
    # Blobs: smooth the random occupancy so that components have some size.
    occ = torch.nn.functional.avg_pool2d(state.occupancy[None], 3, 1, 1)[0]
    occ = ((occ - occ.min()) / (occ.max() - occ.min())).clamp(0.01, 0.99)
    observed = torch.rand(occ.shape, generator=gen)
    observed[torch.rand(occ.shape, generator=gen) < 0.15] = 0.5
    state = BofState(occupancy=occ, velocity_pdf=state.velocity_pdf)
    params = BofParams(occupied_threshold=0.5, velocity_split_cells_per_step=split)
    labels, k = cluster(
        state, observed_occupancy=observed, geometry=geometry, params=params, robot_radius_cells=1.5
    )
    ref_labels, ref_k = cluster_reference(
        occ.double().numpy(),
        observed.numpy(),
        state.velocity_pdf.double().numpy(),
        geometry=geometry,
        threshold=0.5,
        split=split,
        robot_radius_cells=1.5,
    )
    assert k == ref_k
    torch.testing.assert_close(labels, torch.from_numpy(ref_labels), rtol=0, atol=0)
    assert k >= 2
