"""pvonav's control rule against the paper's, stall detection and the bounds fault.

* Head-on: an obstacle comes straight at a robot that can only move sideways
  (the goal is ahead). The paper's rule keeps standing still (it can always
  stop: it is stopped) and is run into; pvonav's rule sees that the stopped
  robot would be hit and steps aside.
* A robot that makes no progress along its route for ``stall_timeout_s``
  is stalled, once per onset, and progress clears it.
* Leaving the world's bounds ends a run as a fault.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from services.launcher.closed_loop import run_closed_loop
from services.pvo_planner.control import (
    VelocityLimits,
    choose_velocity,
    emergency_brake,
    stopping_offsets,
)
from services.pvo_planner.planner import Planner
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, DynamicGrid
from shared.scenario import load_scenario, parse_scenario, scenario_to_dict

GEOMETRY = GridGeometry(
    size_cells=(41, 41), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=2
)
RADIUS_CELLS = 0.4
GOAL_CELLS = (0.0, 15.0)
# A robot that can only move along x (vy pinned to 0), one cell/step^2.
SIDEWAYS = VelocityLimits(
    min_cells_per_step=(-2, 0), max_cells_per_step=(2, 0), accel_cells_per_step2=(1, 1)
)


def head_on_grid(obstacle_offset_cells: tuple[int, int]) -> DynamicGrid:
    """Free space but one certain cell moving at (0, -2) cells/step, at an offset from the robot."""
    nx, ny = GEOMETRY.size_cells
    n = GEOMETRY.num_velocity_bins
    cx, cy = GEOMETRY.center_index
    occupancy = torch.zeros(nx, ny)
    velocity_pdf = torch.full((n, nx, ny), 1.0 / n)
    labels = torch.full((nx, ny), LABEL_FREE, dtype=torch.int64)
    ox, oy = cx + obstacle_offset_cells[0], cy + obstacle_offset_cells[1]
    if 0 <= ox < nx and 0 <= oy < ny:
        occupancy[ox, oy] = 1.0
        velocity_pdf[:, ox, oy] = 0.0
        velocity_pdf[GEOMETRY.bin_index(0, -2), ox, oy] = 1.0
        labels[ox, oy] = 1
    labels[cx, cy] = 2  # the robot
    return DynamicGrid(
        geometry=GEOMETRY,
        origin_cell=(0, 0),
        occupancy=occupancy,
        velocity_pdf=velocity_pdf,
        labels=labels,
        num_objects=1,
    )


def drive_head_on(rule: str) -> tuple[bool, list[tuple[int, int]]]:
    """Step a robot and the obstacle (8 cells ahead, closing at 2 cells/step) for 6 steps.

    Returns whether the obstacle's cell came within the robot's radius, and the commands.
    """
    robot = [0, 0]
    velocity = (0, 0)
    obstacle = [0, 8]
    commands = []
    hit = False
    for _ in range(6):
        grid = head_on_grid((obstacle[0] - robot[0], obstacle[1] - robot[1]))
        decision = choose_velocity(
            grid,
            current_cells_per_step=velocity,
            limits=SIDEWAYS,
            goal_offset_cells=(GOAL_CELLS[0] - robot[0], GOAL_CELLS[1] - robot[1]),
            horizon_steps=5,
            p_safe=0.1,
            robot_radius_cells=RADIUS_CELLS,
            rule=rule,  # type: ignore[arg-type]
        )
        velocity = decision.velocity_cells_per_step
        commands.append(velocity)
        robot[0] += velocity[0]
        robot[1] += velocity[1]
        obstacle[1] -= 2
        # The obstacle's unit square against the robot's disc.
        dx = max(abs(obstacle[0] - robot[0]) - 0.5, 0.0)
        dy = max(abs(obstacle[1] - robot[1]) - 0.5, 0.0)
        hit = hit or math.hypot(dx, dy) <= RADIUS_CELLS
    return hit, commands


def test_the_papers_rule_stands_in_the_obstacles_path_and_is_hit() -> None:
    hit, commands = drive_head_on("paper")
    assert commands[0] == (0, 0)  # standing still ranks above stepping aside
    assert hit


def test_pvonavs_rule_steps_aside_and_is_not_hit() -> None:
    hit, commands = drive_head_on("pvonav")
    assert commands[0] != (0, 0)
    assert not hit


def test_standing_still_in_the_path_is_not_safe_for_pvonavs_rule() -> None:
    grid = head_on_grid((0, 8))
    kwargs = {
        "current_cells_per_step": (0, 0),
        "limits": SIDEWAYS,
        "goal_offset_cells": GOAL_CELLS,
        "horizon_steps": 5,
        "p_safe": 0.1,
        "robot_radius_cells": RADIUS_CELLS,
    }
    paper = choose_velocity(grid, rule="paper", **kwargs)  # type: ignore[arg-type]
    ours = choose_velocity(grid, rule="pvonav", **kwargs)  # type: ignore[arg-type]
    rows = [tuple(int(x) for x in v) for v in ours.candidates.tolist()]
    still = rows.index((0, 0))
    assert bool(paper.safe[still])
    assert not bool(ours.safe[still])
    assert ours.risk is not None and float(ours.risk[still]) > 0.9


def test_when_nothing_is_safe_pvonav_takes_the_least_risky_move() -> None:
    # The obstacle is already beside the robot's path and closing: every
    # candidate is above P_safe, the least risky one is not a plain brake.
    grid = head_on_grid((0, 4))
    decision = choose_velocity(
        grid,
        current_cells_per_step=(0, 0),
        limits=SIDEWAYS,
        goal_offset_cells=GOAL_CELLS,
        horizon_steps=5,
        p_safe=0.01,
        robot_radius_cells=1.6,
        rule="pvonav",
    )
    assert decision.num_safe == 0
    assert decision.risk is not None
    least = torch.minimum(decision.p_collision[:, -1], decision.risk)
    assert decision.chosen_index is not None
    assert float(least[decision.chosen_index]) == pytest.approx(float(least.min()))
    assert decision.braked == (
        decision.velocity_cells_per_step == emergency_brake((0, 0), limits=SIDEWAYS)
    )
    assert decision.evasive == (not decision.braked)


def test_stopping_offsets_against_the_braking_sequence() -> None:
    limits = VelocityLimits(
        min_cells_per_step=(-5, -5), max_cells_per_step=(5, 5), accel_cells_per_step2=(2, 1)
    )
    velocities = torch.tensor([[0, 0], [1, 1], [3, -3], [-5, 2], [4, 0]])
    got = stopping_offsets(velocities, limits=limits).tolist()
    expected = []
    for vx, vy in velocities.tolist():
        row = []
        for v, a in ((vx, 2), (vy, 1)):
            total, speed = 0, abs(v)
            while speed > 0:  # one step at v, then v - a, v - 2a, ... while moving
                total += speed
                speed = max(speed - a, 0)
            row.append(total if v >= 0 else -total)
        expected.append(row)
    assert got == expected


def free_grid(planner: Planner, position_m: tuple[float, float]) -> DynamicGrid:
    g = planner.geometry
    nx, ny = g.size_cells
    n = g.num_velocity_bins
    cx, cy = g.center_index
    labels = torch.full((nx, ny), LABEL_FREE, dtype=torch.int64)
    labels[cx, cy] = 1
    return DynamicGrid(
        geometry=g,
        origin_cell=g.origin_cell_for(position_m),
        occupancy=torch.zeros(nx, ny),
        velocity_pdf=torch.full((n, nx, ny), 1.0 / n),
        labels=labels,
        num_objects=0,
    )


def test_no_progress_for_the_stall_timeout_is_one_stall_and_progress_clears_it() -> None:
    scenario = load_scenario("suite/corridor_2m")
    planner = Planner(scenario)
    timeout_s = scenario.planner.stall_timeout_s
    start = scenario.robot.start_m
    flags = []
    for k in range(int(timeout_s / 0.5) + 4):  # standing where it started, 0.5 s apart
        planner.decide(
            free_grid(planner, start),
            robot_position_m=start,
            current_cells_per_step=(0, 0),
            time_s=0.5 * k,
        )
        flags.append(planner.progress.stalled)
    first = flags.index(True)
    assert 0.5 * first == pytest.approx(timeout_s)
    assert not any(flags[:first])
    assert planner.progress.num_stalls == 1
    assert planner.route is not None  # replanned from where it stands
    ahead = planner.route.points_m[1]
    moved = (start[0] + 0.5 * (ahead[0] - start[0]), start[1] + 0.5 * (ahead[1] - start[1]))
    planner.decide(
        free_grid(planner, moved),
        robot_position_m=moved,
        current_cells_per_step=(0, 0),
        time_s=0.5 * len(flags),
    )
    assert not planner.progress.stalled
    assert planner.progress.num_stalls == 1


def test_leaving_the_world_bounds_ends_the_run_as_a_fault(tmp_path: Path) -> None:
    # Start 0.2 m inside the left bound at 1.5 m/s towards it: braking at 2.5 m/s^2
    # needs 0.45 m, so the robot leaves the world whatever it is told.
    data = scenario_to_dict(load_scenario("suite/corridor_2m"))
    robot = dict(data["robot"])  # type: ignore[call-overload]
    world = data["world"]
    xmin = world["bounds_m"][0]  # type: ignore[index]
    data["static_obstacles"] = []
    data["moving_obstacles"] = []
    data["planner"] = {**data["planner"], "control_rule": "paper"}  # type: ignore[dict-item]
    robot["start_m"] = [xmin + 0.2, robot["start_m"][1]]
    robot["start_velocity_mps"] = [-1.5, 0.0]
    data["robot"] = robot
    scenario = parse_scenario(data, source=str(tmp_path / "leaving.toml"))
    result = run_closed_loop(scenario, input_mode="perfect", seed=0)
    assert result.end_reason == "out_of_bounds"
    assert result.steps[-1].out_of_bounds
    assert not result.reached_goal


def test_a_stall_replans_round_what_the_grid_has_seen_standing_still(tmp_path: Path) -> None:
    # The planner's map lacks the wall (a real robot without a map); the grid shows
    # it (the oracle of the real scene). Standing still, the robot stalls, and the
    # new route goes round the wall it has seen, through the gap 2.5 m off the line.
    from services.launcher.closed_loop import GridSource
    from services.sensor_sim.world import World

    real = load_scenario("suite/gap_off_line")
    data = scenario_to_dict(real)
    data["static_obstacles"] = []
    planner = Planner(parse_scenario(data, source=str(tmp_path / "no_walls.toml")))
    world = World(real, seed=0)
    source = GridSource(real, input_mode="perfect")
    start = real.robot.start_m
    straight_m = math.dist(start, real.goal.position_m)
    timeout_s = real.planner.stall_timeout_s
    for k in range(int(timeout_s / 0.5) + 2):
        planner.decide(
            source.grid(world),
            robot_position_m=start,
            current_cells_per_step=(0, 0),
            time_s=0.5 * k,
        )
        if not planner.progress.stalled:
            assert planner.route is not None
            assert planner.route.length_m == pytest.approx(straight_m, abs=0.2)
    assert planner.progress.stalled
    assert planner.route is not None
    assert planner.route.length_m > straight_m + 0.5
