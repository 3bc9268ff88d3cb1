"""Behaviour of the Bayesian Occupancy Filter core (services/bof_estimator)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bof_estimator.cluster import cluster
from services.bof_estimator.filter import (
    OCCUPANCY_CLAMP,
    BayesianOccupancyFilter,
    BofParams,
    BofState,
    predict,
    prior_state,
    update,
)
from services.bof_estimator.sensor_model import observe_scan
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid


def make_geometry(
    nx: int = 21, ny: int = 21, *, v: int = 2, cell_size_m: float = 0.1
) -> GridGeometry:
    return GridGeometry(
        size_cells=(nx, ny), cell_size_m=cell_size_m, step_s=0.1, max_velocity_cells_per_step=v
    )


def near_zero_mass(velocity_pdf: torch.Tensor, geometry: GridGeometry) -> torch.Tensor:
    """``[X, Y]`` velocity mass within one bin of zero (|vx| <= 1 and |vy| <= 1)."""
    v = geometry.max_velocity_cells_per_step
    side = geometry.velocity_side
    nx, ny = geometry.size_cells
    return velocity_pdf.view(side, side, nx, ny)[v - 1 : v + 2, v - 1 : v + 2].sum((0, 1))


# --- parameters and prior ---------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("occupancy_transition", -0.01),
        ("occupancy_transition", 0.6),
        ("velocity_noise", 1.5),
        ("birth_weight", 0.0),
        ("p_occupied_hit", 0.5),
        ("p_occupied_hit", 1.0),
        ("p_occupied_free", 0.5),
        ("p_occupied_free", 0.0),
        ("occupied_threshold", 1.0),
        ("velocity_split_cells_per_step", -1.0),
        ("velocity_noise", math.nan),
    ],
)
def test_params_refuse_out_of_range_values_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        BofParams(**{field: value})


def test_params_accept_defaults_and_infinite_split() -> None:
    BofParams()
    BofParams(velocity_split_cells_per_step=math.inf, velocity_noise=0.0)


def test_prior_state_is_half_and_uniform() -> None:
    geometry = make_geometry(9, 11)
    state = prior_state(geometry)
    assert state.occupancy.shape == (9, 11)
    assert state.velocity_pdf.shape == (25, 9, 11)
    assert state.occupancy.dtype == torch.float32
    assert torch.all(state.occupancy == 0.5)
    assert torch.all(state.velocity_pdf == 1.0 / 25)


def test_state_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="velocity_pdf"):
        BofState(occupancy=torch.zeros(3, 4), velocity_pdf=torch.zeros(9, 4, 3))


# --- predict / update invariants -----------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(
    nx=st.integers(5, 12),
    ny=st.integers(5, 12),
    v=st.integers(0, 2),
    eps=st.floats(0.0, 0.5),
    lam=st.floats(0.0, 1.0),
    beta=st.floats(1e-6, 1.0),
    ops=st.lists(
        st.tuples(st.booleans(), st.integers(-9, 9), st.integers(-9, 9), st.integers(0, 2**31)),
        min_size=1,
        max_size=12,
    ),
)
def test_random_steps_keep_every_value_a_probability(
    nx: int,
    ny: int,
    v: int,
    eps: float,
    lam: float,
    beta: float,
    ops: list[tuple[bool, int, int, int]],
) -> None:
    v = min(v, (min(nx, ny) - 1) // 2)
    geometry = make_geometry(nx, ny, v=v)
    params = BofParams(occupancy_transition=eps, velocity_noise=lam, birth_weight=beta)
    state = prior_state(geometry)
    for is_predict, sx, sy, seed in ops:
        gen = torch.Generator().manual_seed(seed)
        if is_predict:
            state = predict(state, geometry=geometry, params=params, ego_shift_cells=(sx, sy))
        else:
            observed = torch.rand((nx, ny), generator=gen)
            observed[torch.rand((nx, ny), generator=gen) < 0.3] = 0.5
            observed = observed.clamp(0.01, 0.99)
            state = update(state, observed)
        assert torch.isfinite(state.occupancy).all()
        assert (state.occupancy >= 0).all() and (state.occupancy <= 1).all()
        assert (state.velocity_pdf >= 0).all()
        torch.testing.assert_close(state.velocity_pdf.sum(0), torch.ones(nx, ny), atol=1e-4, rtol=0)


def test_no_wrap_around_an_object_leaving_one_edge_never_enters_the_other() -> None:
    geometry = make_geometry(21, 9, v=2)
    params = BofParams()
    n = geometry.num_velocity_bins

    def run(with_object: bool) -> BofState:
        occ = torch.full((21, 9), 0.01)
        vel = torch.full((n, 21, 9), 1.0 / n)
        if with_object:
            occ[18:21, 3:6] = 0.99
            vel[:, 18:21, 3:6] = 0.0
            vel[geometry.bin_index(2, 0), 18:21, 3:6] = 1.0  # heading off the +x edge
        state = BofState(occupancy=occ, velocity_pdf=vel)
        for shift in [(0, 0), (1, 0), (-1, 1)]:
            state = predict(state, geometry=geometry, params=params, ego_shift_cells=shift)
        return state

    with_object, without = run(True), run(False)
    # Information travels at most V + |shift| = 3 cells a step: 9 in 3 steps, so
    # columns 0..5 cannot have heard of the object, except by wrapping around.
    assert torch.equal(with_object.occupancy[:6], without.occupancy[:6])
    assert torch.equal(with_object.velocity_pdf[:, :6], without.velocity_pdf[:, :6])
    assert with_object.occupancy[:2].max() <= 0.5
    # ...and the object did move: the right edge differs.
    assert not torch.equal(with_object.occupancy[12:], without.occupancy[12:])


def test_unseen_cells_stay_at_the_prior_through_many_predictions() -> None:
    geometry = make_geometry(17, 13, v=3)
    params = BofParams()
    state = prior_state(geometry)
    unseen = torch.full((17, 13), 0.5)
    rng = np.random.default_rng(0)
    for _ in range(40):
        shift = (int(rng.integers(-3, 4)), int(rng.integers(-3, 4)))
        state = update(
            predict(state, geometry=geometry, params=params, ego_shift_cells=shift), unseen
        )
    torch.testing.assert_close(state.occupancy, torch.full((17, 13), 0.5), rtol=0, atol=1e-6)
    torch.testing.assert_close(
        state.velocity_pdf, torch.full((49, 17, 13), 1.0 / 49), rtol=1e-5, atol=0
    )


def test_the_velocity_kernel_keeps_a_uniform_histogram_exactly_uniform() -> None:
    geometry = make_geometry(17, 13, v=3)
    for lam in (0.2, 1.0):
        state = predict(
            prior_state(geometry), geometry=geometry, params=BofParams(velocity_noise=lam)
        )
        pdf = state.velocity_pdf
        assert torch.equal(pdf, pdf[:1].expand_as(pdf))  # all bins bit-for-bit equal
        torch.testing.assert_close(pdf.sum(0), torch.ones(17, 13))


def test_update_leaves_unobserved_cells_untouched_and_never_certain() -> None:
    geometry = make_geometry(9, 9)
    gen = torch.Generator().manual_seed(0)
    state = BofState(
        occupancy=torch.rand((9, 9), generator=gen) * 0.9 + 0.05,
        velocity_pdf=prior_state(geometry).velocity_pdf,
    )
    observed = torch.full((9, 9), 0.5)
    observed[:4] = 0.95
    observed[6:] = 0.05
    after = update(state, observed)
    assert torch.equal(after.occupancy[4:6], state.occupancy[4:6])
    assert (after.occupancy[:4] > state.occupancy[:4]).all()
    assert (after.occupancy[6:] < state.occupancy[6:]).all()
    for _ in range(300):
        after = update(after, observed)
    assert after.occupancy.max() == pytest.approx(1.0 - OCCUPANCY_CLAMP)
    assert after.occupancy.min() == pytest.approx(OCCUPANCY_CLAMP)
    # Still able to change its mind.
    flipped = update(after, 1.0 - observed)
    assert (flipped.occupancy[:4] < after.occupancy[:4]).all()


def test_update_refuses_a_grid_of_another_shape() -> None:
    state = prior_state(make_geometry(9, 9))
    with pytest.raises(ValueError, match="observed_occupancy"):
        update(state, torch.full((9, 8), 0.5))


def test_occluded_cells_drift_monotonically_back_towards_the_prior() -> None:
    geometry = make_geometry(31, 31)
    params = BofParams()
    state = prior_state(geometry)
    # Free space seen around the robot out to 8 cells, as in the paper's Fig. 4.
    i = torch.arange(31) - 15
    seen = i[:, None] ** 2 + i[None, :] ** 2 <= 64
    for _ in range(6):
        state = update(
            predict(state, geometry=geometry, params=params), torch.where(seen, 0.1, 0.5)
        )
    assert state.occupancy[seen].max() < 0.1
    unseen = torch.full((31, 31), 0.5)
    previous = state.occupancy
    for _ in range(30):
        state = update(predict(state, geometry=geometry, params=params), unseen)
        assert (state.occupancy[seen] >= previous[seen]).all()
        assert (state.occupancy <= 0.5).all()
        previous = state.occupancy
    assert state.occupancy[seen].min() > 0.35  # most of the way back to 0.5


def test_a_moving_block_is_estimated_at_its_velocity() -> None:
    geometry = make_geometry(41, 41, v=3)
    params = BofParams()
    velocity = (2, -1)
    true_bin = geometry.bin_index(*velocity)
    state = prior_state(geometry)
    x, y = 8, 30
    found_at = None
    for step in range(7):
        observed = torch.full((41, 41), 0.1)
        observed[x : x + 2, y : y + 2] = 0.9
        state = update(predict(state, geometry=geometry, params=params), observed)
        block = state.velocity_pdf[:, x : x + 2, y : y + 2].reshape(geometry.num_velocity_bins, 4)
        if found_at is None and (block.argmax(0) == true_bin).all() and block[true_bin].min() > 0.5:
            found_at = step
        x, y = x + velocity[0], y + velocity[1]
    assert found_at is not None and found_at <= 5  # within 6 observations
    assert (block.argmax(0) == true_bin).all()
    assert block[true_bin].min() > 0.5
    assert state.occupancy[x - 2 : x, y + 1 : y + 3].min() > 0.6


# --- ray-cast scenario: a wall passed by a moving robot ----------------------------------


def cast_box(
    origin_m: tuple[float, float],
    angles_rad: np.ndarray,
    box_m: tuple[float, float, float, float],
    range_max_m: float,
) -> np.ndarray:
    """Ranges of rays from ``origin_m`` to an axis-aligned box (slab method); inf = miss."""
    xmin, xmax, ymin, ymax = box_m
    px, py = origin_m
    dx, dy = np.cos(angles_rad), np.sin(angles_rad)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx1, tx2 = (xmin - px) / dx, (xmax - px) / dx
        ty1, ty2 = (ymin - py) / dy, (ymax - py) / dy
    t_near = np.maximum(np.minimum(tx1, tx2), np.minimum(ty1, ty2))
    t_far = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
    hit = (t_near <= t_far) & (t_far > 0) & (t_near <= range_max_m)
    return np.where(hit, np.maximum(t_near, 0.0), np.inf).astype(np.float32)


def test_a_wall_passed_by_a_moving_robot_is_estimated_static() -> None:
    geometry = make_geometry(41, 41, v=2)
    bof = BayesianOccupancyFilter(geometry, BofParams(), robot_radius_m=0.15)
    num_beams = 360
    angle_min, inc = -math.pi, 2 * math.pi / num_beams
    angles = angle_min + inc * np.arange(num_beams)
    # 1 m long, 0.8 m beside the robot's path. A short wall: the interior of a long
    # one is ambiguous along its length (the aperture problem), whatever the filter.
    wall = (0.0, 1.0, 0.75, 0.85)
    range_max = 1.8
    origins = set()
    for step in range(11):
        # 1.5 cells a step, so an uncompensated grid would see the wall move at -1.5,
        # outside one bin of zero; the grid shifts by 1 or 2 cells a step.
        x = -0.4 + 0.15 * step
        grid = bof.step(
            ranges_m=cast_box((x, 0.0), angles, wall, range_max),
            angle_min_rad=angle_min,
            angle_increment_rad=inc,
            range_min_m=0.05,
            range_max_m=range_max,
            robot_position_m=(x, 0.0),
            robot_yaw_rad=0.0,
        )
        origins.add(grid.origin_cell)
    assert len(origins) == 11  # the grid moved every step
    row = geometry.center_index[1] + 8  # world y = 0.8 m
    wall_cells = grid.occupancy[:, row] > 0.5
    assert int(wall_cells.sum()) >= 10
    static_mass = near_zero_mass(grid.velocity_pdf, geometry)[:, row][wall_cells]
    assert static_mass.min() > 0.5
    # Free in front of the wall, as seen; the wall is one object.
    assert grid.occupancy[geometry.center_index[0], geometry.center_index[1] + 4] < 0.2
    assert grid.num_objects >= 1


# --- observe_scan semantics ----------------------------------------------------------


def observe(ranges: list[float], **overrides: object) -> torch.Tensor:
    kwargs: dict[str, object] = {
        "angle_min_rad": 0.0,
        "angle_increment_rad": 2 * math.pi / max(len(ranges), 1),
        "range_min_m": 0.05,
        "range_max_m": 0.8,
        "sensor_position_m": (0.0, 0.0),
        "sensor_yaw_rad": 0.0,
        "origin_cell": (0, 0),
        "geometry": make_geometry(21, 21),
    }
    kwargs.update(overrides)
    return observe_scan(np.array(ranges, dtype=np.float32), **kwargs)  # type: ignore[arg-type]


def test_observe_scan_free_before_the_hit_occupied_at_it_unknown_beyond() -> None:
    ranges = [math.inf] * 360
    ranges[0] = 0.5  # along +x
    obs = observe(ranges)
    c = 10
    assert obs[c + 1 : c + 5, c].tolist() == pytest.approx([0.1] * 4)
    assert obs[c + 5, c].item() == pytest.approx(0.9)
    assert obs[c + 6 :, c].tolist() == [0.5] * 5
    # No return: free up to range_max, nothing known beyond.
    assert obs[c, c + 8].item() == pytest.approx(0.1)
    assert obs[c, c + 9].item() == 0.5
    assert obs[c - 8, c].item() == pytest.approx(0.1)
    assert obs[c - 9, c].item() == 0.5


def test_observe_scan_rotates_with_the_sensor_yaw_and_shifts_with_the_origin() -> None:
    ranges = [math.inf] * 360
    ranges[0] = 0.5
    # Sensor facing +y, standing at world (1.0, 0.0); grid anchored on it.
    obs = observe(
        ranges, sensor_yaw_rad=math.pi / 2, sensor_position_m=(1.0, 0.0), origin_cell=(10, 0)
    )
    assert obs[10, 15].item() == pytest.approx(0.9)
    assert obs[10, 13].item() == pytest.approx(0.1)
    assert obs[15, 10].item() == pytest.approx(0.1)  # +x now a no-return direction


def test_observe_scan_outside_the_field_of_view_and_invalid_beams_say_nothing() -> None:
    ranges = [0.6] * 11
    ranges[5] = math.nan
    obs = observe(ranges, angle_min_rad=-0.5, angle_increment_rad=0.1)
    c = 10
    assert obs[c - 3, c].item() == 0.5  # behind the sensor
    assert obs[c, c + 3].item() == 0.5  # at +90°, beyond the last beam (+0.5 rad)
    assert obs[c + 3, c].item() == 0.5  # along the NaN beam
    assert obs[c + 3, c + 1].item() == pytest.approx(0.1)  # bearing 0.32: beam 8
    ranges[5] = 0.01  # below range_min: invalid too
    assert observe(ranges, angle_min_rad=-0.5, angle_increment_rad=0.1)[c + 3, c].item() == 0.5


def test_observe_scan_marks_the_cell_of_each_return_even_between_beam_centres() -> None:
    # Beam 1 hits a thin pole at 0.6 m, 0.08 rad; the pole's cell centre (0.6, 0.0) is
    # nearer to beam 0, which sees nothing.
    obs = observe([math.inf, 0.6], angle_min_rad=0.0, angle_increment_rad=0.08)
    c = 10
    assert obs[c + 6, c].item() == pytest.approx(0.9)
    assert obs[c + 5, c].item() == pytest.approx(0.1)


def test_observe_scan_refuses_bad_scans() -> None:
    with pytest.raises(ValueError, match="angle_increment_rad"):
        observe([1.0, 1.0], angle_increment_rad=0.0)
    with pytest.raises(ValueError, match="range_max_m"):
        observe([1.0], range_max_m=0.01)
    with pytest.raises(ValueError, match="ranges_m"):
        observe([])


# --- cluster ---------------------------------------------------------------------


def cluster_scene(
    geometry: GridGeometry,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Seen-free background, a strip out of view, uniform velocities."""
    nx, ny = geometry.size_cells
    n = geometry.num_velocity_bins
    occ = torch.full((nx, ny), 0.05)
    observed = torch.full((nx, ny), 0.1)
    observed[:, ny - 2 :] = 0.5
    vel = torch.full((n, nx, ny), 1.0 / n)
    return occ, observed, vel


def test_cluster_labels_blobs_unknown_free_and_robot() -> None:
    geometry = make_geometry(15, 15)
    params = BofParams()
    occ, observed, vel = cluster_scene(geometry)
    occ[1:3, 1:3] = 0.9
    observed[1:3, 1:3] = 0.9
    occ[10:13, 9:12] = 0.8
    observed[10:13, 9:12] = 0.9
    occ[6:9, 6:9] = 0.9  # under the robot: never an obstacle
    observed[6:9, 6:9] = 0.9
    occ[0:3, 13:15] = 0.95  # occupied but not seen this scan: unknown
    labels, k = cluster(
        BofState(occupancy=occ, velocity_pdf=vel),
        observed_occupancy=observed,
        geometry=geometry,
        params=params,
        robot_radius_cells=1.5,
    )
    assert k == 2
    assert labels.dtype == torch.int64
    assert torch.all(labels[1:3, 1:3] == 1)
    assert torch.all(labels[10:13, 9:12] == 2)
    assert torch.all(labels[6:9, 6:9] == k + 1)  # sqrt(2) <= 1.5: the 3x3 block
    assert labels[5, 7].item() == LABEL_FREE
    assert torch.all(labels[:, 13:] == LABEL_UNKNOWN)
    assert labels[4, 4].item() == LABEL_FREE


def test_cluster_splits_a_blob_whose_halves_move_differently() -> None:
    geometry = make_geometry(15, 15)
    occ, observed, vel = cluster_scene(geometry)
    occ[2:6, 9:12] = 0.9
    observed[2:6, 9:12] = 0.9
    vel[:, 2:6, 9:12] = 0.0
    vel[geometry.bin_index(2, 0), 2:4, 9:12] = 1.0
    vel[geometry.bin_index(-2, 0), 4:6, 9:12] = 1.0
    state = BofState(occupancy=occ, velocity_pdf=vel)
    labels, k = cluster(
        state,
        observed_occupancy=observed,
        geometry=geometry,
        params=BofParams(),
        robot_radius_cells=1.0,
    )
    assert k == 2
    assert torch.all(labels[2:4, 9:12] == 1) and torch.all(labels[4:6, 9:12] == 2)
    # One object when splitting is off, or when the velocities nearly agree.
    labels, k = cluster(
        state,
        observed_occupancy=observed,
        geometry=geometry,
        params=BofParams(velocity_split_cells_per_step=math.inf),
        robot_radius_cells=1.0,
    )
    assert k == 1 and torch.all(labels[2:6, 9:12] == 1)
    vel[:, 4:6, 9:12] = 0.0
    vel[geometry.bin_index(1, 0), 4:6, 9:12] = 0.5
    vel[geometry.bin_index(2, 0), 4:6, 9:12] = 0.5  # mean (1.5, 0): 0.5 from (2, 0)
    _, k = cluster(
        BofState(occupancy=occ, velocity_pdf=vel),
        observed_occupancy=observed,
        geometry=geometry,
        params=BofParams(),
        robot_radius_cells=1.0,
    )
    assert k == 1


def test_cluster_of_an_empty_scene_has_no_objects() -> None:
    geometry = make_geometry(9, 9)
    occ, observed, vel = cluster_scene(geometry)
    labels, k = cluster(
        BofState(occupancy=occ, velocity_pdf=vel),
        observed_occupancy=observed,
        geometry=geometry,
        params=BofParams(),
        robot_radius_cells=0.0,
    )
    assert k == 0
    assert labels[4, 4].item() == 1  # the robot is K + 1 = 1
    assert int((labels == 1).sum()) == 1


# --- the wrapper -------------------------------------------------------------------


def test_wrapper_shifts_the_belief_with_the_robot() -> None:
    geometry = make_geometry(21, 21)
    params = BofParams()
    bof = BayesianOccupancyFilter(geometry, params, robot_radius_m=0.1)
    assert bof.origin_cell is None
    occupied = torch.full((21, 21), 0.1)
    occupied[15, 10] = 0.9
    grid = bof.step_observed(observed_occupancy=occupied, origin_cell=(0, 0))
    assert isinstance(grid, DynamicGrid)
    assert grid.labels[15, 10].item() == 1 and grid.num_objects == 1
    assert grid.labels[10, 10].item() == grid.robot_label == 2
    previous = bof.state
    # The robot moves 3 cells along +x: the grid's origin moves with it.
    grid = bof.step_observed(observed_occupancy=torch.full((21, 21), 0.5), origin_cell=(3, 0))
    assert grid.origin_cell == (3, 0)
    expected = predict(previous, geometry=geometry, params=params, ego_shift_cells=(3, 0))
    assert torch.equal(grid.occupancy, expected.occupancy)
    assert torch.equal(grid.velocity_pdf, expected.velocity_pdf)
    # The occupied world cell, old index 15, is now at 12: only cells 12 +- V hear of it.
    row = grid.occupancy[:, 10]
    assert row[10:15].min() > max(row[9], row[15]) + 0.01
    # Nothing seen this step: everything unknown but the robot (K = 0, label 1): the
    # centre and its 4 neighbours, whose centres are 1 cell = 0.1 m away.
    assert grid.num_objects == 0
    robot = grid.labels == 1
    assert int(robot.sum()) == 5 and robot[10, 9:12].all() and robot[9:12, 10].all()
    assert int((grid.labels == LABEL_UNKNOWN).sum()) == 21 * 21 - 5
    bof.reset()
    assert bof.origin_cell is None and torch.all(bof.state.occupancy == 0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_predict_on_cuda_matches_cpu() -> None:
    geometry = make_geometry(33, 29, v=3)
    params = BofParams()
    gen = torch.Generator().manual_seed(0)
    occ = torch.rand((33, 29), generator=gen)
    vel = torch.rand((49, 33, 29), generator=gen)
    state = BofState(occupancy=occ, velocity_pdf=vel / vel.sum(0))
    cuda_state = BofState(occupancy=occ.cuda(), velocity_pdf=state.velocity_pdf.cuda())
    for shift in [(0, 0), (2, -1)]:
        cpu = predict(state, geometry=geometry, params=params, ego_shift_cells=shift)
        gpu = predict(cuda_state, geometry=geometry, params=params, ego_shift_cells=shift)
        torch.testing.assert_close(gpu.occupancy.cpu(), cpu.occupancy)
        torch.testing.assert_close(gpu.velocity_pdf.cpu(), cpu.velocity_pdf)
    observed = torch.full((33, 29), 0.1)
    observed[3:6, 3:6] = 0.9
    labels, k = cluster(
        update(cuda_state, observed.cuda()),
        observed_occupancy=observed.cuda(),
        geometry=geometry,
        params=params,
        robot_radius_cells=1.0,
    )
    assert labels.device.type == "cuda" and k >= 1
