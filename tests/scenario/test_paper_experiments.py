"""The paper's experiments as measured checks, each over 10 seeds.

The seed moves each obstacle's start along its path (``start_jitter_m``) and
draws the laser's range noise, so every seed is a different run. Every check
holds with the paper's control rule (the shipped scenarios' ``control_rule``);
those that also hold with pvonav's rule run with it too (``RULES``), the
others name why in ``PAPER_ONLY``.

The checks are the method's: the planner's command goes straight to the robot,
as in the paper's experiments, which had no supervisor (``supervised=False``).
Through the supervisor (``pvonav run``), the laser crossroad with pvonav's rule
arrives before gaussian input on seeds 2 and 3 (10.2 and 9.4 s against 10.8 s):
the supervisor stops the robot at the first emergency brake and holds it until
fresh proposals, and from a standstill the robot waits for the discs to pass
instead of weaving on at 0.5 m/s; the suite's checks (test_navigation_suite.py)
run supervised.
"""

from __future__ import annotations

import functools
import math

import pytest

from services.launcher.closed_loop import RunResult, crossings, run_closed_loop
from shared.scenario import BoxObstacle, load_scenario, with_overrides

pytestmark = pytest.mark.scenario

SEEDS = range(10)
# "A much shorter range" than the paper's 20 cells (2.0 m): 8 cells.
SHORT_RANGE_M = 0.8


RULES = ("paper", "pvonav")
# Checks that hold with the paper's rule only, measured over the same 10 seeds with pvonav's:
# - occlusion sensor: pvonav's rule crosses before the obstacle (robot 2.4 s, obstacle 3.6 s),
#   slower than perfect input but faster than the paper's rule, for walls no longer look as if
#   they could move and unknown space is counted once per hypothesis (README, method notes);
# - crossroad gaussian: keeps further away and takes a longer path on 5 seeds of 10;
# - crossroad short range: stops before the crossing without an emergency brake (never
#   needs one: standing there is safe).


@functools.cache
def run_with(
    name: str, mode: str, seed: int, rule: str, sensor_range_m: float | None = None
) -> RunResult:
    scenario = with_overrides(
        load_scenario(name),
        input=mode,
        seed=seed,
        sensor_range_m=sensor_range_m,
        control_rule=rule,
    )
    return run_closed_loop(
        scenario,
        input_mode=scenario.input,  # type: ignore[arg-type]
        seed=seed,
        supervised=False,
    )


def run(name: str, mode: str, seed: int, sensor_range_m: float | None = None) -> RunResult:
    return run_with(name, mode, seed, "paper", sensor_range_m)


def safe_arrival(result: RunResult) -> None:
    summary = result.summary()
    assert summary["reached_goal"], summary
    assert summary["collisions"] == 0, summary
    assert all(s.clearance_m > 0.0 for s in result.steps)


def crossing_entry_y_m() -> float:
    """Where the robot enters the crossroad's crossing: the top of the southern walls."""
    walls = [o for o in load_scenario("crossroad").static_obstacles if isinstance(o, BoxObstacle)]
    return max(w.center_m[1] + w.size_m[1] / 2 for w in walls if w.center_m[1] < 0)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("seed", SEEDS)
def test_occlusion_perfect_crosses_before_the_obstacle(seed: int, rule: str) -> None:
    result = run_with("occlusion", "perfect", seed, rule)
    safe_arrival(result)
    (crossing,) = crossings(result)
    assert crossing.robot_first, crossing


@pytest.mark.parametrize("seed", SEEDS)
def test_occlusion_sensor_crosses_after_the_obstacle_and_slower(seed: int) -> None:
    sensed = run("occlusion", "sensor", seed)
    safe_arrival(sensed)
    (crossing,) = crossings(sensed)
    assert not crossing.robot_first, crossing
    (perfect,) = crossings(run("occlusion", "perfect", seed))
    assert crossing.approach_speed_mps < perfect.approach_speed_mps, (crossing, perfect)


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("seed", SEEDS)
def test_crossroad_perfect_reaches_the_goal(seed: int, rule: str) -> None:
    safe_arrival(run_with("crossroad", "perfect", seed, rule))


@pytest.mark.parametrize("seed", SEEDS)
def test_crossroad_gaussian_keeps_further_away_on_a_longer_path(seed: int) -> None:
    gaussian = run("crossroad", "gaussian", seed)
    safe_arrival(gaussian)
    g, p = gaussian.summary(), run("crossroad", "perfect", seed).summary()
    assert g["min_clearance_m"] >= p["min_clearance_m"], (g, p)  # type: ignore[operator]
    assert g["path_length_m"] >= p["path_length_m"], (g, p)  # type: ignore[operator]


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("seed", SEEDS)
def test_crossroad_sensor_arrives_later_than_gaussian(seed: int, rule: str) -> None:
    sensed = run_with("crossroad", "sensor", seed, rule)
    safe_arrival(sensed)
    s, g = sensed.summary(), run_with("crossroad", "gaussian", seed, rule).summary()
    assert s["time_to_goal_s"] > g["time_to_goal_s"], (s, g)  # type: ignore[operator]


@pytest.mark.parametrize("seed", SEEDS)
def test_crossroad_short_range_brakes_before_the_crossing(seed: int) -> None:
    result = run("crossroad", "sensor", seed, SHORT_RANGE_M)
    summary = result.summary()
    assert summary["collisions"] == 0, summary
    radius_m = result.scenario.robot.radius_m
    entry_y_m = crossing_entry_y_m()
    entered = [s.step for s in result.steps if s.robot_position_m[1] + radius_m > entry_y_m]
    first_entry = entered[0] if entered else math.inf
    brakes = [s.step for s in result.steps if s.braked]
    assert brakes, "no emergency brake"
    assert brakes[0] < first_entry, (brakes[0], first_entry)
    # It brakes to a stop: the robot is at rest before the crossing.
    stopped = [s for s in result.steps if s.step > brakes[0] and s.robot_velocity_mps == (0.0, 0.0)]
    assert stopped and all(s.robot_position_m[1] + radius_m <= entry_y_m for s in stopped)
