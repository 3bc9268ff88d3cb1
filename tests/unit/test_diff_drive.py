"""A differential-drive robot: its candidates, arcs, control rule, simulator and scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.pvo_planner.diff_drive import (
    UnicycleLimits,
    arc_positions_cells,
    braking_path_commands,
    choose_unicycle,
    unicycle_window,
)
from services.sensor_sim.node import ReceivedCommand, apply_command
from services.sensor_sim.world import World
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, DynamicGrid
from shared.scenario import (
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_to_dict,
    with_overrides,
)

LIMITS = UnicycleLimits(
    linear_min_cells_per_step=0,
    linear_max_cells_per_step=4,
    linear_accel_cells_per_step2=1,
    angular_max_rad_per_step=0.4,
    angular_accel_rad_per_step2=0.2,
)


def _free_grid(*, size: int = 61, max_v: int = 2) -> DynamicGrid:
    geometry = GridGeometry(
        size_cells=(size, size), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=max_v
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


def _with_wall(grid: DynamicGrid, cells: list[tuple[int, int]]) -> DynamicGrid:
    occ, pdf, labels = grid.occupancy.clone(), grid.velocity_pdf.clone(), grid.labels.clone()
    cx, cy = grid.geometry.center_index
    still = grid.geometry.bin_index(0, 0)
    for dx, dy in cells:
        occ[cx + dx, cy + dy] = 1.0
        labels[cx + dx, cy + dy] = 1
        pdf[:, cx + dx, cy + dy] = 0.0
        pdf[still, cx + dx, cy + dy] = 1.0
    return DynamicGrid(
        geometry=grid.geometry,
        origin_cell=grid.origin_cell,
        occupancy=occ,
        velocity_pdf=pdf,
        labels=labels,
        num_objects=1,
    )


def _choose(grid: DynamicGrid, **kwargs: object) -> object:
    args: dict[str, object] = dict(
        speed_cells_per_step=0.0,
        angular_rad_per_step=0.0,
        yaw_rad=0.0,
        limits=LIMITS,
        goal_offset_cells=(20.0, 0.0),
        robot_offset_cells=(0.0, 0.0),
        horizon_steps=5,
        p_safe=0.1,
        robot_radius_cells=2.5,
        rule="pvonav",
    )
    args.update(kwargs)
    return choose_unicycle(grid, **args)  # type: ignore[arg-type]


# --- candidates and arcs -----------------------------------------------------------------


def test_window_spans_the_reachable_speeds_and_turn_rates() -> None:
    window = unicycle_window(2.0, 0.1, limits=LIMITS).numpy()
    speeds = sorted(set(window[:, 0].tolist()))
    assert speeds == [1.0, 2.0, 3.0]
    turns = sorted(set(np.round(window[:, 1], 9).tolist()))
    assert min(turns) == pytest.approx(-0.1) and max(turns) == pytest.approx(0.3)
    assert 0.0 in turns  # one step of braking the turn (0.1 -> 0)
    assert window.shape[0] == len(speeds) * len(turns)
    # At the bounds: no speed below 0 or above the top, no turn beyond omega_max.
    edge = unicycle_window(4.0, 0.4, limits=LIMITS).numpy()
    assert edge[:, 0].max() == 4.0 and edge[:, 1].max() == pytest.approx(0.4)
    assert unicycle_window(0.0, 0.0, limits=LIMITS).numpy()[:, 0].min() == 0.0


def test_bad_limits_are_refused() -> None:
    with pytest.raises(ValueError, match="linear_min"):
        UnicycleLimits(
            linear_min_cells_per_step=1,
            linear_max_cells_per_step=4,
            linear_accel_cells_per_step2=1,
            angular_max_rad_per_step=0.4,
            angular_accel_rad_per_step2=0.2,
        )
    with pytest.raises(ValueError, match="angular_max"):
        UnicycleLimits(
            linear_min_cells_per_step=0,
            linear_max_cells_per_step=4,
            linear_accel_cells_per_step2=1,
            angular_max_rad_per_step=0.0,
            angular_accel_rad_per_step2=0.2,
        )


def test_arcs_are_exact_unicycle_motion() -> None:
    commands = torch.tensor([[2.0, 0.0], [2.0, math.pi / 8], [0.0, 0.3]], dtype=torch.float64)
    positions, headings = arc_positions_cells(
        commands, start_cells=(0.5, -0.25), yaw_rad=math.pi / 2, horizon_steps=4
    )
    # Straight: along the heading.
    np.testing.assert_allclose(positions[0, -1], (0.5, -0.25 + 8.0), atol=1e-12)
    # A quarter turn in four steps at v = 2 cells/step: radius 2 / (pi / 8), centre to the left.
    radius = 2.0 / (math.pi / 8)
    np.testing.assert_allclose(positions[1, -1], (0.5 - radius, -0.25 + radius), atol=1e-9)
    assert headings[1, -1] == pytest.approx(math.pi)
    # Turning in place does not move.
    np.testing.assert_allclose(positions[2], np.tile((0.5, -0.25), (5, 1)), atol=1e-12)
    assert headings[2, -1] == pytest.approx(math.pi / 2 + 1.2)


def test_braking_path_slows_each_of_v_and_omega_to_zero() -> None:
    speeds, turns = braking_path_commands(
        torch.tensor([[3.0, -0.3]], dtype=torch.float64), limits=LIMITS, horizon_steps=5
    )
    np.testing.assert_allclose(speeds[0], [3.0, 2.0, 1.0, 0.0, 0.0])
    np.testing.assert_allclose(turns[0], [-0.3, -0.1, 0.0, 0.0, 0.0], atol=1e-12)


# --- the control rule ---------------------------------------------------------------------


@pytest.mark.parametrize("rule", ["pvonav", "paper"])
def test_free_space_goal_ahead_speeds_up_straight_at_it(rule: str) -> None:
    decision = _choose(_free_grid(), speed_cells_per_step=2.0, rule=rule)
    assert decision.linear_cells_per_step == 3.0  # type: ignore[attr-defined]
    assert decision.angular_rad_per_step == 0.0  # type: ignore[attr-defined]
    assert not decision.braked  # type: ignore[attr-defined]


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_a_robot_facing_away_turns_towards_its_goal(side: float) -> None:
    # Facing +x, the goal behind on the left (side = 1) or the right.
    decision = _choose(_free_grid(), goal_offset_cells=(-15.0, 5.0 * side))
    assert math.copysign(1.0, decision.angular_rad_per_step) == side  # type: ignore[attr-defined]
    assert decision.angular_rad_per_step != 0.0  # type: ignore[attr-defined]


def test_a_wall_ahead_is_never_driven_into() -> None:
    # A wall across the heading 6 cells ahead; the goal beyond it.
    wall = [(6, dy) for dy in range(-25, 26)]
    grid = _with_wall(_free_grid(), wall)
    decision = _choose(grid, speed_cells_per_step=3.0)
    # At 3 cells/step the robot needs 1 + 3 steps and 3 + 2 + 1 = 6 cells (plus its radius)
    # to stop: only slowing down is safe.
    v = decision.linear_cells_per_step  # type: ignore[attr-defined]
    assert v <= 2.0
    safe = decision.safe  # type: ignore[attr-defined]
    candidates = decision.candidates  # type: ignore[attr-defined]
    assert not bool(safe[candidates[:, 0] >= 3.0].any())


def test_the_path_pvo_sees_an_obstacle_on_the_arc_not_on_the_straight_line() -> None:
    # A post to the left ahead: a left turn meets it, going straight does not.
    post = [(dx, dy) for dx in range(5, 8) for dy in range(5, 8)]
    grid = _with_wall(_free_grid(), post)
    decision = _choose(
        grid, speed_cells_per_step=3.0, angular_rad_per_step=0.2, goal_offset_cells=(6.0, 14.0)
    )
    candidates = decision.candidates.numpy()  # type: ignore[attr-defined]
    risk = decision.risk.numpy()  # type: ignore[attr-defined]
    straight = (candidates[:, 0] == 3.0) & (candidates[:, 1] == 0.0)
    hardest_left = (candidates[:, 0] == 4.0) & np.isclose(candidates[:, 1], 0.4)
    assert risk[hardest_left][0] > risk[straight][0]


def test_surrounded_it_brakes_or_takes_the_least_risk() -> None:
    ring = [
        (dx, dy) for dx in range(-5, 6) for dy in range(-5, 6) if 4 <= max(abs(dx), abs(dy)) <= 5
    ]
    grid = _with_wall(_free_grid(), ring)
    paper = _choose(grid, speed_cells_per_step=2.0, rule="paper")
    assert paper.braked and paper.num_safe == 0  # type: ignore[attr-defined]
    assert paper.linear_cells_per_step == 1.0  # type: ignore[attr-defined]
    pvonav = _choose(grid, speed_cells_per_step=2.0, rule="pvonav")
    assert pvonav.num_safe == 0  # type: ignore[attr-defined]
    least = torch.minimum(pvonav.p_collision[:, -1], pvonav.risk)  # type: ignore[attr-defined]
    chosen = pvonav.chosen_index  # type: ignore[attr-defined]
    assert float(least[chosen]) == pytest.approx(float(least.min()))


# --- the simulated unicycle -----------------------------------------------------------


def _diff_drive(name: str = "suite/corridor_2m") -> object:
    return with_overrides(load_scenario(name), robot_kind="diff_drive")


def test_the_world_moves_a_unicycle_along_exact_arcs_within_its_limits() -> None:
    scenario = _diff_drive()
    world = World(scenario, seed=0)  # type: ignore[arg-type]
    assert world.robot_yaw_rad == pytest.approx(math.pi / 2)
    start = world.robot_position_m
    base = scenario.robot.diff_drive  # type: ignore[attr-defined]
    step_s = world.step_s
    # Far above the limits: clamped to one step of acceleration each.
    world.apply_unicycle_command(10.0, 10.0)
    assert world.robot_speed_mps == pytest.approx(base.linear_accel_max_mps2 * step_s)
    assert world.robot_angular_radps == pytest.approx(base.angular_accel_max_radps2 * step_s)
    world.advance()
    v, w = world.robot_speed_mps, world.robot_angular_radps
    radius = v / w
    # Started facing +y: the arc curves to the left (-x).
    dx = radius * (math.cos(w * step_s) - 1.0)
    dy = radius * math.sin(w * step_s)
    np.testing.assert_allclose(world.robot_position_m - start, (dx, dy), atol=1e-12)
    assert world.robot_yaw_rad == pytest.approx(math.pi / 2 + w * step_s)
    vx, vy = world.robot_velocity_mps
    assert math.atan2(vy, vx) == pytest.approx(world.robot_yaw_rad)


def test_a_base_takes_linear_x_and_angular_z_and_drops_linear_y() -> None:
    world = World(_diff_drive(), seed=0)  # type: ignore[arg-type]
    command = ReceivedCommand(
        frame_id="base_link",
        linear_mps=(0.4, 0.3),
        angular_radps=0.5,
        scan_seq=0,
        braking=False,
        received_ns=0,
    )
    apply_command(world, command)
    assert world.robot_speed_mps == pytest.approx(0.4)
    assert world.robot_angular_radps == pytest.approx(0.5)


def test_the_laser_turns_with_the_robot() -> None:
    world = World(_diff_drive("crossroad"), seed=0)  # type: ignore[arg-type]
    scan = world.scan()
    assert scan.yaw_rad == pytest.approx(math.pi / 2)
    # Facing +y up the corridor: the beam along the heading sees far, the one at
    # 90 degrees sees the wall 1.5 m away.
    angles = scan.angle_min_rad + scan.angle_increment_rad * np.arange(scan.ranges_m.shape[0])
    ahead = int(np.argmin(np.abs(angles)))
    side = int(np.argmin(np.abs(angles - math.pi / 2)))
    assert scan.ranges_m[side] == pytest.approx(1.5, abs=0.05)
    assert scan.ranges_m[ahead] > scan.ranges_m[side]


# --- the scenario --------------------------------------------------------------------


def _diff_drive_table(**robot: object) -> dict[str, object]:
    data = scenario_to_dict(_diff_drive())  # type: ignore[arg-type]
    table = dict(data["robot"])  # type: ignore[call-overload]
    table.update(robot)
    data["robot"] = table
    return data


def test_a_diff_drive_scenario_round_trips() -> None:
    scenario = _diff_drive()
    again = parse_scenario(scenario_to_dict(scenario), source="again")  # type: ignore[arg-type]
    assert again.robot == scenario.robot  # type: ignore[attr-defined]
    assert again.robot.kind == "diff_drive"


@pytest.mark.parametrize(
    ("robot", "message"),
    [
        (dict(start_velocity_mps=[0.5, 0.0]), "must lie along the heading"),
        (dict(accel_max_mps2=[2.5, 2.5]), 'only allowed with kind = "holonomic"'),
        (dict(linear_accel_max_mps2=1.0), "linear_accel_max_mps2"),
        (dict(linear_speed_min_mps=0.5), "linear_speed_min_mps"),
        (dict(angular_speed_max_radps=0.0), "angular_speed_max_radps"),
    ],
)
def test_bad_diff_drive_robots_are_refused(robot: dict[str, object], message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(_diff_drive_table(**robot), source="test")


def test_diff_drive_keys_are_refused_on_a_holonomic_robot() -> None:
    data = scenario_to_dict(load_scenario("crossroad"))
    robot = dict(data["robot"])  # type: ignore[call-overload]
    robot["angular_speed_max_radps"] = 2.0
    data["robot"] = robot
    with pytest.raises(ScenarioError, match='only allowed with kind = "diff_drive"'):
        parse_scenario(data, source="test")


def test_the_shipped_ros2_robot_scenario_is_the_base_the_readme_describes() -> None:
    scenario = load_scenario("robots/ros2_diff_drive")
    base = scenario.robot.diff_drive
    assert scenario.robot.kind == "diff_drive" and base is not None
    assert scenario.robot.radius_m == 0.3
    assert (base.linear_speed_max_mps, base.linear_accel_max_mps2) == (0.7, 1.2)
    assert (base.angular_speed_max_radps, base.angular_accel_max_radps2) == (1.5, 3.0)
    assert scenario.planner.step_s == 0.3
    assert scenario.goal.position_m == scenario.robot.start_m  # no motion before a goal
