"""Suite scenes the navigation work was built for, run in one process (a few seeds each).

The full suite (15 scenes x 3 inputs x 30 seeds) is ``pvonav eval``; these are
the cases that failed before pvonav's rule and must not fail again:

* head-on in a corridor with uncertain input: the robot steps aside and is
  not run into (the paper's rule stands in the path and is hit);
* a 1.2 m gap and a 2 m corridor with the laser: the robot goes through;
* a gap off the straight line and a dead end: the route goes round;
* overtaking: the robot passes the slow obstacle instead of tailing it.
"""

from __future__ import annotations

import math

import pytest

from services.launcher.closed_loop import RunResult, run_closed_loop
from shared.scenario import load_scenario, with_overrides

pytestmark = pytest.mark.scenario

SEEDS = (1, 2)


def run(name: str, mode: str, seed: int, *, rule: str = "pvonav") -> RunResult:
    scenario = with_overrides(load_scenario(name), input=mode, seed=seed, control_rule=rule)
    return run_closed_loop(scenario, input_mode=scenario.input, seed=seed)  # type: ignore[arg-type]


def arrived_safely(result: RunResult) -> None:
    summary = result.summary()
    assert result.reached_goal, summary
    assert not any(s.collision for s in result.steps), summary


@pytest.mark.parametrize("seed", SEEDS)
def test_head_on_with_gaussian_input_steps_aside(seed: int) -> None:
    arrived_safely(run("suite/head_on_corridor", "gaussian", seed))
    paper = run("suite/head_on_corridor", "gaussian", seed, rule="paper")
    assert any(s.collision for s in paper.steps)  # what the paper's rule does there


@pytest.mark.parametrize("name", ["suite/gap_on_line", "suite/corridor_2m"])
@pytest.mark.parametrize("seed", SEEDS)
def test_the_laser_robot_goes_through_gaps_and_corridors(name: str, seed: int) -> None:
    arrived_safely(run(name, "sensor", seed))


@pytest.mark.parametrize("name", ["suite/gap_off_line", "suite/u_dead_end"])
def test_the_route_goes_round_walls(name: str) -> None:
    result = run(name, "perfect", 1)
    arrived_safely(result)
    assert result.route_length_m is not None
    start, goal = result.scenario.robot.start_m, result.scenario.goal.position_m
    assert result.route_length_m > math.dist(start, goal) + 0.5  # not the straight line
    assert result.time_to_goal_s is not None
    assert result.time_to_goal_s <= 1.3 * result.route_length_m / 1.5


@pytest.mark.parametrize("seed", SEEDS)
def test_overtaking_passes_the_slow_obstacle(seed: int) -> None:
    result = run("suite/overtaking", "perfect", seed)
    arrived_safely(result)
    start, goal = result.scenario.robot.start_m, result.scenario.goal.position_m
    assert result.time_to_goal_s is not None
    # Tailing the 0.4 m/s obstacle takes over 20 s; passing it, under 1.5x the line.
    assert result.time_to_goal_s <= 1.5 * math.dist(start, goal) / 1.5
