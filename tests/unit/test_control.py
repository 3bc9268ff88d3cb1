"""The control rule (the paper's control rule): window, safety test, utility, braking."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from services.pvo_planner.control import (
    VelocityLimits,
    braking_steps,
    choose_velocity,
    collision_time_steps,
    dynamic_window,
    emergency_brake,
    preference_order,
    utility,
)
from services.pvo_planner.pvo import collision_probability
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid


def _limits(lo: tuple[int, int], hi: tuple[int, int], accel: tuple[int, int]) -> VelocityLimits:
    return VelocityLimits(min_cells_per_step=lo, max_cells_per_step=hi, accel_cells_per_step2=accel)


def _free_grid(*, size: int = 41, max_v: int = 2) -> DynamicGrid:
    geometry = GridGeometry(
        size_cells=(size, size), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=max_v
    )
    n = geometry.num_velocity_bins
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=torch.full((size, size), 0.01),
        velocity_pdf=torch.full((n, size, size), 1.0 / n),
        labels=torch.full((size, size), LABEL_FREE, dtype=torch.int64),
        num_objects=0,
    )


def _with_cells(
    grid: DynamicGrid, cells: dict[tuple[int, int], int], *, occupancy: float
) -> DynamicGrid:
    """Static cells (offsets from the robot) with the given labels."""
    occ = grid.occupancy.clone()
    pdf = grid.velocity_pdf.clone()
    labels = grid.labels.clone()
    cx, cy = grid.geometry.center_index
    still = grid.geometry.bin_index(0, 0)
    for (dx, dy), label in cells.items():
        occ[cx + dx, cy + dy] = occupancy
        labels[cx + dx, cy + dy] = label
        pdf[:, cx + dx, cy + dy] = 0.0
        pdf[still, cx + dx, cy + dy] = 1.0
    return DynamicGrid(
        geometry=grid.geometry,
        origin_cell=grid.origin_cell,
        occupancy=occ,
        velocity_pdf=pdf,
        labels=labels,
        num_objects=max([grid.num_objects, *cells.values()]),
    )


# --- limits and window -----------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        dict(min_cells_per_step=(1, 0), max_cells_per_step=(0, 0), accel_cells_per_step2=(1, 1)),
        dict(min_cells_per_step=(0, 0), max_cells_per_step=(1, 1), accel_cells_per_step2=(0, 1)),
        dict(min_cells_per_step=(0.0, 0), max_cells_per_step=(1, 1), accel_cells_per_step2=(1, 1)),
        dict(min_cells_per_step=(0, 0), max_cells_per_step=(True, 1), accel_cells_per_step2=(1, 1)),
        dict(min_cells_per_step=(0, 0, 0), max_cells_per_step=(1, 1), accel_cells_per_step2=(1, 1)),
    ],
)
def test_bad_limits_are_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        VelocityLimits(**bad)  # type: ignore[arg-type]


def test_window_is_exactly_the_reachable_admissible_velocities() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        lo = rng.integers(-6, 3, size=2)
        hi = lo + rng.integers(0, 8, size=2)
        accel = rng.integers(1, 4, size=2)
        current = rng.integers(-9, 10, size=2)
        limits = _limits(
            (int(lo[0]), int(lo[1])), (int(hi[0]), int(hi[1])), (int(accel[0]), int(accel[1]))
        )
        window = dynamic_window((int(current[0]), int(current[1])), limits=limits)
        assert window.dtype == torch.int64 and window.shape[1] == 2
        expected = [
            (vx, vy)
            for vx in range(-20, 21)
            for vy in range(-20, 21)
            if abs(vx - current[0]) <= accel[0]
            and abs(vy - current[1]) <= accel[1]
            and lo[0] <= vx <= hi[0]
            and lo[1] <= vy <= hi[1]
        ]
        assert [tuple(v) for v in window.tolist()] == expected  # also vx-major order


def test_window_of_the_paper_occlusion_robot() -> None:
    # vx = 0, 0 <= vy <= 5, accel 1 in y, standing: only (0, 0) and (0, 1).
    limits = _limits((0, 0), (0, 5), (1, 1))
    assert dynamic_window((0, 0), limits=limits).tolist() == [[0, 0], [0, 1]]


def test_braking_steps_against_hand_values() -> None:
    limits = _limits((-9, -9), (9, 9), (2, 1))
    velocities = torch.tensor([[0, 0], [3, 0], [2, 0], [-4, 1], [1, -3], [-5, -5]])
    assert braking_steps(velocities, limits=limits).tolist() == [0, 2, 1, 2, 3, 5]


@pytest.mark.parametrize(
    ("current", "lo", "hi", "accel", "expected"),
    [
        ((3, -1), (-5, -5), (5, 5), (2, 2), (1, 0)),
        ((1, 0), (-5, -5), (5, 5), (2, 2), (0, 0)),
        ((-4, 4), (-5, -5), (5, 5), (1, 3), (-3, 1)),
        ((3, 2), (1, -5), (4, 5), (3, 3), (1, 0)),  # x may not be 0: brake to its least value
        ((0, 0), (1, -5), (4, 5), (2, 2), (1, 0)),  # ... even from standing, towards the bounds
        ((7, 0), (-4, -4), (4, 4), (2, 2), (5, 0)),  # outside the bounds: back towards them
    ],
)
def test_emergency_brake(
    current: tuple[int, int],
    lo: tuple[int, int],
    hi: tuple[int, int],
    accel: tuple[int, int],
    expected: tuple[int, int],
) -> None:
    assert emergency_brake(current, limits=_limits(lo, hi, accel)) == expected


def test_collision_time_is_the_first_step_above_p_safe_or_the_horizon() -> None:
    p = torch.tensor(
        [
            [0.0, 0.05, 0.2, 0.3, 0.5],
            [0.0, 0.0, 0.0, 0.0, 0.1],  # equal to P_safe is not above it
            [0.5, 0.6, 0.7, 0.8, 0.9],
            [0.0, 0.0, 0.0, 0.0, 0.11],
        ]
    )
    assert collision_time_steps(p, p_safe=0.1).tolist() == [3, 5, 1, 5]


def test_utility_against_hand_values() -> None:
    v = torch.tensor([[0, 0], [3, 4], [1, 0]])
    u = utility(v, goal_offset_cells=(3.0, 4.0))
    torch.testing.assert_close(
        u, torch.tensor([1 / 6, 1.0, 1 / (1 + math.sqrt(20))], dtype=torch.float64)
    )
    # The robot's sub-cell offset shifts where it ends up.
    u = utility(v, goal_offset_cells=(3.0, 4.0), robot_offset_cells=(0.5, -0.5))
    assert float(u[1]) == pytest.approx(1 / (1 + math.sqrt(0.5)))


def test_preference_order_breaks_ties_by_speed_then_lexicographically() -> None:
    v = torch.tensor([[1, 1], [0, 0], [-1, 0], [1, 0], [0, -1], [2, 0]])
    # Goal on the robot: utility depends on speed only.
    order = preference_order(v, utility(v, goal_offset_cells=(0.0, 0.0)))
    assert [tuple(v[i].tolist()) for i in order] == [
        (0, 0),
        (-1, 0),
        (0, -1),
        (1, 0),
        (1, 1),
        (2, 0),
    ]


# --- choosing ----------------------------------------------------------------------------


def test_free_space_goal_ahead_takes_the_closest_reachable_velocity() -> None:
    decision = choose_velocity(
        _free_grid(),
        current_cells_per_step=(0, 0),
        limits=_limits((-3, -3), (3, 3), (1, 1)),
        goal_offset_cells=(10.0, 0.0),
        horizon_steps=5,
        p_safe=0.1,
        robot_radius_cells=1.0,
    )
    assert decision.velocity_cells_per_step == (1, 0)
    assert not decision.braked and decision.num_safe == 9
    assert decision.chosen_index is not None
    assert decision.candidates[decision.chosen_index].tolist() == [1, 0]
    assert tuple(decision.p_collision.shape) == (9, 5)


def test_a_velocity_the_robot_cannot_stop_from_within_the_horizon_is_never_safe() -> None:
    # Empty grid, T = 3: safe iff T_coll = 3 > 1 + T_brake, i.e. T_brake <= 1.
    decision = choose_velocity(
        _free_grid(),
        current_cells_per_step=(2, 0),
        limits=_limits((-5, -5), (5, 5), (1, 1)),
        goal_offset_cells=(20.0, 0.0),
        horizon_steps=3,
        p_safe=0.1,
        robot_radius_cells=1.0,
    )
    expected = [abs(vx) <= 1 and abs(vy) <= 1 for vx, vy in decision.candidates.tolist()]
    assert decision.safe.tolist() == expected
    assert decision.velocity_cells_per_step == (1, 0)  # slows down although the way is clear


def test_surrounded_by_certain_obstacles_the_robot_brakes() -> None:
    ring = {
        (dx, dy): 1 for dx, dy in itertools.product(range(-1, 2), repeat=2) if (dx, dy) != (0, 0)
    }
    grid = _with_cells(_free_grid(), ring, occupancy=1.0)
    limits = _limits((-4, -4), (4, 4), (1, 2))
    for current in [(2, -1), (0, 0), (-3, 3), (1, 4)]:
        decision = choose_velocity(
            grid,
            current_cells_per_step=current,
            limits=limits,
            goal_offset_cells=(5.0, 5.0),
            horizon_steps=5,
            p_safe=0.1,
            robot_radius_cells=1.0,
        )
        assert decision.braked and decision.chosen_index is None and decision.num_safe == 0
        assert bool((decision.t_coll_steps == 1).all())  # the ring touches the robot now
        brake = decision.velocity_cells_per_step
        assert brake == emergency_brake(current, limits=limits)
        for axis in (0, 1):
            assert abs(brake[axis] - current[axis]) <= limits.accel_cells_per_step2[axis]
            assert abs(brake[axis]) <= abs(current[axis])  # towards zero, never past it
            assert brake[axis] * current[axis] >= 0


def test_empty_window_brakes() -> None:
    decision = choose_velocity(
        _free_grid(),
        current_cells_per_step=(6, 0),
        limits=_limits((-2, -2), (2, 2), (1, 1)),
        goal_offset_cells=(5.0, 0.0),
        horizon_steps=5,
        p_safe=0.1,
        robot_radius_cells=1.0,
    )
    assert decision.braked and decision.candidates.shape[0] == 0
    assert decision.velocity_cells_per_step == (5, 0)


def _random_scene(seed: int) -> DynamicGrid:
    rng = np.random.default_rng(seed)
    grid = _free_grid(size=41, max_v=2)
    geometry = grid.geometry
    cx, cy = geometry.center_index
    occ = grid.occupancy.clone()
    labels = grid.labels.clone()
    pdf = grid.velocity_pdf.clone()
    num_objects = 4
    for k in range(1, num_objects + 1):  # small blobs with peaked velocity histograms
        ox, oy = rng.integers(-9, 10, size=2)
        hist = rng.random(geometry.num_velocity_bins) ** 6
        hist /= hist.sum()
        for dx, dy in [(0, 0), (1, 0), (0, 1)]:
            ix, iy = cx + ox + dx, cy + oy + dy
            if (ix, iy) == (cx, cy):
                continue
            occ[ix, iy] = float(rng.uniform(0.3, 1.0))
            labels[ix, iy] = k
            pdf[:, ix, iy] = torch.from_numpy(hist).float()
    ix, iy = np.meshgrid(np.arange(41) - cx, np.arange(41) - cy, indexing="ij")
    unknown = torch.from_numpy(np.hypot(ix, iy) > rng.uniform(10, 18))
    labels[unknown] = LABEL_UNKNOWN
    occ[unknown] = 0.5
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=occ,
        velocity_pdf=pdf,
        labels=labels,
        num_objects=num_objects,
    )


def test_choice_is_the_most_useful_safe_velocity_by_brute_force() -> None:
    limits = _limits((-4, -4), (4, 4), (2, 2))
    horizon, p_safe, radius = 5, 0.1, 1.2
    skipped_best = braked = chose = 0
    for seed in range(12):
        rng = np.random.default_rng(1000 + seed)
        grid = _random_scene(seed)
        current = (int(rng.integers(-3, 4)), int(rng.integers(-3, 4)))
        goal = (float(rng.uniform(-15, 15)), float(rng.uniform(-15, 15)))
        offset = (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)))
        decision = choose_velocity(
            grid,
            current_cells_per_step=current,
            limits=limits,
            goal_offset_cells=goal,
            robot_offset_cells=offset,
            horizon_steps=horizon,
            p_safe=p_safe,
            robot_radius_cells=radius,
        )
        # Brute force: every admissible velocity, one at a time, with plain Python rules.
        scored = []
        for vx in range(current[0] - 2, current[0] + 3):
            for vy in range(current[1] - 2, current[1] + 3):
                if not (-4 <= vx <= 4 and -4 <= vy <= 4):
                    continue
                p = collision_probability(
                    grid.occupancy,
                    grid.velocity_pdf,
                    grid.labels,
                    num_objects=grid.num_objects,
                    geometry=grid.geometry,
                    robot_velocities=torch.tensor([[vx, vy]]),
                    horizon_steps=horizon,
                    robot_radius_cells=radius,
                )[0].tolist()
                t_coll = next((t + 1 for t in range(horizon) if p[t] > p_safe), horizon)
                t_safe = 1 + max(math.ceil(abs(vx) / 2), math.ceil(abs(vy) / 2))
                u = 1 / (1 + math.hypot(offset[0] + vx - goal[0], offset[1] + vy - goal[1]))
                scored.append((-u, vx * vx + vy * vy, vx, vy, t_coll > t_safe))
        scored.sort()
        safe = [s for s in scored if s[4]]
        assert decision.num_safe == len(safe)
        if safe:
            chose += 1
            assert decision.velocity_cells_per_step == (safe[0][2], safe[0][3])
            skipped_best += not scored[0][4]
        else:
            braked += 1
            assert decision.braked
            assert decision.velocity_cells_per_step == emergency_brake(current, limits=limits)
    # The scenes must exercise the rule: some choices passed over a more useful
    # but unsafe velocity.
    assert chose >= 6 and skipped_best >= 2, (chose, skipped_best, braked)


def test_bad_p_safe_is_refused() -> None:
    with pytest.raises(ValueError):
        choose_velocity(
            _free_grid(),
            current_cells_per_step=(0, 0),
            limits=_limits((-1, -1), (1, 1), (1, 1)),
            goal_offset_cells=(1.0, 0.0),
            horizon_steps=5,
            p_safe=1.5,
            robot_radius_cells=1.0,
        )
