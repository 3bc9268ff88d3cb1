"""The BOF kernels held against slow, obvious per-cell Python loops on small random grids."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.bof_estimator.cluster import cluster
from services.bof_estimator.filter import BofParams, BofState, predict, update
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


def predict_reference(
    state: BofState,
    *,
    geometry: GridGeometry,
    params: BofParams,
    ego_shift_cells: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """PAPER.md section 1 / Coué 2006, one cell and one bin at a time, in float64."""
    nx, ny = geometry.size_cells
    v = geometry.max_velocity_cells_per_step
    side = geometry.velocity_side
    n = geometry.num_velocity_bins
    bins = geometry.velocity_bins()
    occ = state.occupancy.double().numpy()
    vel = state.velocity_pdf.double().numpy()
    eps = params.occupancy_transition
    beta = params.birth_weight
    lam = params.velocity_noise
    sx, sy = ego_shift_cells
    out_occ = np.zeros((nx, ny))
    out_vel = np.zeros((n, nx, ny))
    for i in range(nx):
        for j in range(ny):
            a_occ = np.zeros(n)
            a_emp = np.zeros(n)
            for k in range(n):
                vx, vy = int(bins[k, 0]), int(bins[k, 1])
                ai, aj = i + sx - vx, j + sy - vy
                if 0 <= ai < nx and 0 <= aj < ny:
                    o, w = occ[ai, aj], vel[k, ai, aj]
                else:
                    o, w = 0.5, 1.0 / n
                a_occ[k] = w * (o * (1 - eps) + (1 - o) * eps) + beta * 0.5 / n
                a_emp[k] = w * ((1 - o) * (1 - eps) + o * eps) + beta * 0.5 / n
            out_occ[i, j] = a_occ.sum() / (a_occ.sum() + a_emp.sum())
            pdf = a_occ / a_occ.sum()
            mixed = np.zeros(n)
            for k in range(n):
                a, b = divmod(k, side)
                total = 0.0
                for da in (-1, 0, 1):
                    for db in (-1, 0, 1):
                        na = min(max(a + da, 0), side - 1)
                        nb = min(max(b + db, 0), side - 1)
                        total += pdf[na * side + nb]
                mixed[k] = (1 - lam) * pdf[k] + lam * total / 9.0
            out_vel[:, i, j] = mixed / mixed.sum()
    assert v == (side - 1) // 2
    return out_occ, out_vel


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
    ref = np.zeros((nx, ny))
    occ = state.occupancy.double().numpy()
    obs = observed.double().numpy()
    for i in range(nx):
        for j in range(ny):
            p, o = obs[i, j], occ[i, j]
            post = p * o / (p * o + (1 - p) * (1 - o))
            ref[i, j] = min(max(post, 1e-4), 1 - 1e-4)
    torch.testing.assert_close(got.occupancy, torch.from_numpy(ref).float())
    assert got.velocity_pdf is state.velocity_pdf


# --- observe_scan ----------------------------------------------------------------


def observe_reference(
    ranges: np.ndarray,
    *,
    angle_min_rad: float,
    angle_increment_rad: float,
    range_min_m: float,
    range_max_m: float,
    sensor_position_m: tuple[float, float],
    sensor_yaw_rad: float,
    origin_cell: tuple[int, int],
    geometry: GridGeometry,
    p_hit: float,
    p_free: float,
) -> np.ndarray:
    """The rules of ``sensor_model``'s docstring, one cell at a time."""
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    q = geometry.cell_size_m
    num_beams = len(ranges)
    inc = angle_increment_rad
    full_circle = num_beams * inc >= 2 * math.pi - 0.5 * inc
    out = np.full((nx, ny), 0.5)
    for i in range(nx):
        for j in range(ny):
            wx = (i - cx + origin_cell[0]) * q
            wy = (j - cy + origin_cell[1]) * q
            dx, dy = wx - sensor_position_m[0], wy - sensor_position_m[1]
            d = math.hypot(dx, dy)
            if d > range_max_m:
                continue
            rel = (math.atan2(dy, dx) - sensor_yaw_rad - angle_min_rad + inc / 2) % (2 * math.pi)
            k = math.floor(rel / inc)
            if k >= num_beams:
                if not full_circle:
                    continue
                k %= num_beams
            r = float(ranges[k])
            if math.isnan(r) or r < range_min_m:
                continue
            if r > range_max_m or d < r - q / 2:
                out[i, j] = p_free
            elif d <= r + q / 2:
                out[i, j] = p_hit
    for k in range(num_beams):
        r = float(ranges[k])
        if not (range_min_m <= r <= range_max_m):
            continue
        a = sensor_yaw_rad + angle_min_rad + k * inc
        hx = math.floor((sensor_position_m[0] + r * math.cos(a)) / q + 0.5)
        hy = math.floor((sensor_position_m[1] + r * math.sin(a)) / q + 0.5)
        i, j = hx - origin_cell[0] + cx, hy - origin_cell[1] + cy
        if 0 <= i < nx and 0 <= j < ny:
            out[i, j] = p_hit
    return out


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


def cluster_reference(
    occ: np.ndarray,
    observed: np.ndarray,
    vel: np.ndarray,
    *,
    geometry: GridGeometry,
    threshold: float,
    split: float,
    robot_radius_cells: float,
) -> tuple[np.ndarray, int]:
    """Breadth-first search over 4-neighbours, one cell at a time."""
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    bins = geometry.velocity_bins().astype(np.float64)
    labels = np.zeros((nx, ny), dtype=np.int64)
    robot = np.zeros((nx, ny), dtype=bool)
    objects = np.zeros((nx, ny), dtype=bool)
    mean = np.zeros((nx, ny, 2))
    for i in range(nx):
        for j in range(ny):
            robot[i, j] = (i - cx) ** 2 + (j - cy) ** 2 <= robot_radius_cells**2
            seen = observed[i, j] != 0.5
            labels[i, j] = -1 if seen else 0
            objects[i, j] = seen and occ[i, j] >= threshold and not robot[i, j]
            mean[i, j] = vel[:, i, j] @ bins
    k = 0
    visited = np.zeros((nx, ny), dtype=bool)
    for i in range(nx):
        for j in range(ny):
            if not objects[i, j] or visited[i, j]:
                continue
            k += 1
            queue = [(i, j)]
            visited[i, j] = True
            while queue:
                a, b = queue.pop()
                labels[a, b] = k
                for na, nb in ((a + 1, b), (a - 1, b), (a, b + 1), (a, b - 1)):
                    if (
                        0 <= na < nx
                        and 0 <= nb < ny
                        and objects[na, nb]
                        and not visited[na, nb]
                        and np.linalg.norm(mean[a, b] - mean[na, nb]) <= split
                    ):
                        visited[na, nb] = True
                        queue.append((na, nb))
    labels[robot] = k + 1
    return labels, k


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
