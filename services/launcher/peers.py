"""Peer planners for ``pvonav eval``: navground's HL and ORCA behaviours driving the same World.

The peers get perfect information, every step: the robot's own state and
target, the moving obstacles' true positions, velocities and radii as
neighbours, and the static obstacles' outlines as line obstacles. They drive
the same :class:`~services.sensor_sim.world.World` as
:func:`~services.launcher.closed_loop.run_closed_loop`, with the same seed and
limits, and return the same :class:`RunResult`, so that one metric function
reads both.

Choices made here:

* Holonomic kinematics (navground's ``Omni``) with the robot's top speed:
  ``min(robot.speed_max_mps, |per-axis maximum|)``; the command is clamped to
  that norm and, per axis, to ``accel_max * tau`` from the current velocity
  (the world clamps both again, with the per-axis velocity bounds, which
  navground has no way to know).
* A moving box becomes a neighbour disc that circumscribes it (navground's
  neighbours are discs).
* The behaviour's safety margin is the planner's ``footprint_margin_m``, as
  the PVO planner inflates its footprint by it.
* navground is optional (``pip install 'pvonav[eval]'``) and imported only
  when a peer runs.
"""

from __future__ import annotations

import importlib
import math
import time
from types import ModuleType
from typing import Any, Final

import numpy as np

from services.launcher.closed_loop import (
    ObstacleRecord,
    RunResult,
    StepRecord,
    record_obstacle_tracks,
)
from services.sensor_sim.world import ObstacleState, World
from shared.scenario import BoxObstacle, PolygonObstacle, Scenario

__all__ = [
    "NAVGROUND_BEHAVIORS",
    "PeerUnavailableError",
    "max_speed_mps",
    "require_navground",
    "run_navground",
    "static_segments_m",
]

# ``pvonav eval --planner`` names -> navground behaviour types.
NAVGROUND_BEHAVIORS: Final[dict[str, str]] = {"navground-hl": "HL", "navground-orca": "ORCA"}

INSTALL_HINT: Final = "pip install 'pvonav[eval]'"


class PeerUnavailableError(RuntimeError):
    """A peer planner that cannot run here (navground missing, unknown behaviour)."""


def require_navground() -> ModuleType:
    """``navground.core``, or :class:`PeerUnavailableError` saying how to install it."""
    try:
        return importlib.import_module("navground.core")
    except ImportError as error:
        raise PeerUnavailableError(
            f"the navground planners need navground 0.7: {INSTALL_HINT} ({error})"
        ) from None


def max_speed_mps(scenario: Scenario) -> float:
    """The robot's top speed: the speed norm if the scenario has one, and the per-axis bounds."""
    r = scenario.robot
    per_axis = math.hypot(
        max(abs(r.velocity_min_mps[0]), abs(r.velocity_max_mps[0])),
        max(abs(r.velocity_min_mps[1]), abs(r.velocity_max_mps[1])),
    )
    return min(r.speed_max_mps, per_axis)  # speed_max_mps is inf without a norm limit


def static_segments_m(
    scenario: Scenario,
) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """Every static obstacle's outline as segments: a box's 4 sides, a polygon's edges."""
    segments: list[tuple[tuple[float, float], tuple[float, float]]] = []
    for obstacle in scenario.static_obstacles:
        if isinstance(obstacle, BoxObstacle):
            vertices = obstacle.vertices_m()
        else:
            assert isinstance(obstacle, PolygonObstacle)
            vertices = obstacle.vertices_m
        for i, start in enumerate(vertices):
            segments.append((start, vertices[(i + 1) % len(vertices)]))
    return segments


def _neighbor_radius_m(state: ObstacleState) -> float:
    if state.radius_m is not None:
        return state.radius_m
    assert state.size_m is not None
    return 0.5 * math.hypot(*state.size_m)


def _make_behavior(core: ModuleType, scenario: Scenario, *, behavior: str) -> Any:
    if behavior not in core.Behavior.types:
        raise PeerUnavailableError(
            f"navground has no behaviour {behavior!r} (it has: {', '.join(core.Behavior.types)})"
        )
    speed = max_speed_mps(scenario)
    agent = core.Behavior.make_type(behavior)
    agent.kinematics = core.kinematics.OmnidirectionalKinematics(max_speed=speed)
    agent.radius = scenario.robot.radius_m
    agent.max_speed = speed
    agent.optimal_speed = speed
    agent.safety_margin = scenario.planner.footprint_margin_m
    agent.target = core.Target.Point(
        np.array(scenario.goal.position_m, dtype=np.float64), scenario.goal.tolerance_m
    )
    agent.environment_state.line_obstacles = [
        core.LineSegment(np.array(a, dtype=np.float64), np.array(b, dtype=np.float64))
        for a, b in static_segments_m(scenario)
    ]
    return agent


def run_navground(
    scenario: Scenario,
    *,
    behavior: str,
    seed: int,
    max_steps: int | None = None,
    tail_steps: int = 100,
) -> RunResult:
    """Run one scenario with a navground behaviour (``"HL"``, ``"ORCA"``) to its goal or step limit.

    The result is recorded as :func:`run_closed_loop` records it, with
    ``input_mode = "perfect"``; the PVO's diagnostics (``num_safe``,
    ``p_collision`` ...) are 0 or NaN, ``braked`` is always false.

    Raises:
        PeerUnavailableError: navground is not installed, or has no such behaviour.
    """
    core = require_navground()
    agent = _make_behavior(core, scenario, behavior=behavior)
    world = World(scenario, seed=seed)
    step_s = scenario.planner.step_s
    speed_limit = max_speed_mps(scenario)
    dv_max = np.array(scenario.robot.accel_max_mps2, dtype=np.float64) * step_s
    result = RunResult(scenario=scenario, input_mode="perfect", seed=seed)
    limit = scenario.max_steps if max_steps is None else max_steps
    for step in range(limit):
        if world.reached_goal():
            result.reached_goal = True
            result.time_to_goal_s = round(world.time_s, 6)
            break
        position = world.robot_position_m
        velocity = world.robot_velocity_mps
        moving = [o for o in world.obstacle_states() if o.moving]
        started = time.perf_counter()
        agent.position = position
        agent.orientation = 0.0
        agent.velocity = velocity
        agent.environment_state.neighbors = [
            core.Neighbor(
                position=o.position_m,
                radius=_neighbor_radius_m(o),
                velocity=o.velocity_mps,
                id=i,
            )
            for i, o in enumerate(moving)
        ]
        twist = agent.compute_cmd(step_s, frame=core.Frame.absolute)
        wanted = np.asarray(twist.velocity, dtype=np.float64)[:2]
        planner_ms = (time.perf_counter() - started) * 1e3
        speed = float(np.hypot(wanted[0], wanted[1]))
        if speed > speed_limit:
            wanted = wanted * (speed_limit / speed)
        wanted = np.clip(wanted, velocity - dv_max, velocity + dv_max)
        command = (float(wanted[0]), float(wanted[1]))
        world.apply_command(command)
        world.advance()
        result.steps.append(
            StepRecord(
                step=step,
                time_s=round(world.time_s - step_s, 6),
                robot_position_m=(float(position[0]), float(position[1])),
                robot_velocity_mps=(float(velocity[0]), float(velocity[1])),
                command_mps=command,
                braked=False,
                num_safe=0,
                num_candidates=0,
                p_collision=math.nan,
                t_coll_s=math.nan,
                planner_ms=planner_ms,
                clearance_m=float(world.last_step_min_clearance_m),
                collision=world.collision_during_last_step(),  # swept over the step
                out_of_bounds=not world.robot_in_bounds(),
                obstacles=tuple(
                    ObstacleRecord(
                        name=o.name,
                        position_m=(float(o.position_m[0]), float(o.position_m[1])),
                        velocity_mps=(float(o.velocity_mps[0]), float(o.velocity_mps[1])),
                    )
                    for o in moving
                ),
            )
        )
    else:
        if world.reached_goal():
            result.reached_goal = True
            result.time_to_goal_s = round(world.time_s, 6)
    result.end_reason = "goal" if result.reached_goal else "max_steps"
    record_obstacle_tracks(result, world, tail_steps=tail_steps)
    return result
