"""A differential-drive robot on the paper's experiments and the suite's corridor and crossing
scenes, in one process: it arrives without a collision.

Not here: the head-on corridor, where a differential-drive robot that cannot step
aside in time is still run into on some seeds with uncertain input (README, known
limits). The robot is the scenario's holonomic one made differential-drive
(``with_overrides(robot_kind="diff_drive")``: its top speed, backwards as the holonomic
robot moves backwards, 2 rad/s and 5 rad/s^2 of turn). The full comparison over 15
scenes, three inputs and more seeds is ``pvonav eval --planner pvonav,pvonav-diff-drive``
(README).
"""

from __future__ import annotations

import pytest

from services.launcher.closed_loop import RunResult, run_closed_loop
from shared.scenario import load_scenario, with_overrides

pytestmark = pytest.mark.scenario

SEEDS = (1, 2)
SUITE_SEEDS = (1,)


def run(name: str, mode: str, seed: int) -> RunResult:
    scenario = with_overrides(load_scenario(name), input=mode, seed=seed, robot_kind="diff_drive")
    assert scenario.robot.kind == "diff_drive"
    return run_closed_loop(scenario, input_mode=scenario.input, seed=seed)  # type: ignore[arg-type]


def arrived_safely(result: RunResult) -> None:
    summary = result.summary()
    assert result.reached_goal, summary
    hits = [s.step for s in result.steps if s.collision]
    assert not hits, f"collisions at steps {hits}: {summary}"


@pytest.mark.parametrize(
    ("name", "mode"),
    [
        ("occlusion", "perfect"),
        ("occlusion", "sensor"),
        ("crossroad", "perfect"),
        ("crossroad", "gaussian"),
        ("crossroad", "sensor"),
    ],
)
@pytest.mark.parametrize("seed", SEEDS)
def test_the_paper_experiments_with_a_differential_drive_robot(
    name: str, mode: str, seed: int
) -> None:
    result = run(name, mode, seed)
    assert result.scenario.planner.control_rule == "paper"  # as the shipped files choose
    arrived_safely(result)


@pytest.mark.parametrize(
    "name",
    [
        "suite/corridor_2m",
        "suite/crossing_45",
        "suite/crossing_90_fast",
        "suite/crossing_90_slow",
    ],
)
@pytest.mark.parametrize("mode", ["perfect", "sensor"])
@pytest.mark.parametrize("seed", SUITE_SEEDS)
def test_corridor_and_crossing_scenes_with_a_differential_drive_robot(
    name: str, mode: str, seed: int
) -> None:
    arrived_safely(run(name, mode, seed))
