"""``pvonav eval``: a suite of scenarios x inputs x seeds x planners, in parallel worker processes.

Each run is one job, ``(scenario, input mode, seed, planner) -> Row``: the
worker loads the scenario, runs it to its goal or its step limit, and sends
back a small plain dict of metrics (never the whole :class:`RunResult`). A run
that raises becomes an error row with its message; it never ends the eval.
:func:`run_metrics` is the one place where a run's metrics are computed, for
the PVO planners and the navground peers alike. The tables, the JSON and the
picture are :mod:`services.launcher.eval_report`'s; :mod:`services.launcher.eval_cmd` runs
both (so that neither imports the other).
The command line is checked by :mod:`services.launcher.eval_options`.

Choices made here:

* The navground peers plan on perfect information whatever ``--inputs``
  says, so they run once per scene and seed, recorded under input
  ``perfect``.
* A collision episode is a run of consecutive colliding steps; it counts
  once, as "stopped" when its first step began with the robot's velocity and
  its command both under :data:`STOPPED_SPEED_MPS`, else as "moving".
* ``--jobs 1`` runs every job in this process, in order.
"""

from __future__ import annotations

import itertools
import logging
import math
import multiprocessing
import statistics
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Final, Literal, TypedDict

import torch

from services.launcher.closed_loop import RunResult, run_closed_loop
from services.launcher.eval_options import EvalError, PlannerName
from services.launcher.peers import (
    NAVGROUND_BEHAVIORS,
    PeerUnavailableError,
    max_speed_mps,
    require_navground,
    run_navground,
)
from shared.scenario import (
    InputMode,
    Scenario,
    ScenarioError,
    load_scenario,
    with_overrides,
)

__all__ = [
    "STOPPED_SPEED_MPS",
    "Job",
    "Metrics",
    "Row",
    "make_jobs",
    "run_job",
    "run_jobs",
    "run_metrics",
    "time_ratio",
    "with_scene_routes",
]

logger = logging.getLogger(__name__)

# Below this speed (m/s) the robot counts as standing still, for collisions "while stopped".
STOPPED_SPEED_MPS: Final = 0.05
# ``RunResult.end_reason`` values that mean "ran out of steps".
STEP_LIMIT_REASONS: Final = frozenset({"max_steps", "step_limit", "timeout"})


# --- one run's metrics ---------------------------------------------------------


class Metrics(TypedDict):
    """One run's metrics, as plain JSON values (``None``: not defined for this run)."""

    goal_reached: bool
    reached: bool
    collisions_moving: int
    collisions_stopped: int
    timeout: bool
    out_of_bounds: bool
    stalls: int | None
    time_to_goal_s: float | None
    route_length_m: float
    route_length_source: Literal["route", "straight_line"]
    max_speed_mps: float
    time_ratio: float | None
    path_length_m: float
    min_clearance_m: float | None
    emergency_brakes: int
    steps: int
    end_reason: str | None
    planner_ms_median: float | None


def time_ratio(
    *, time_to_goal_s: float | None, route_length_m: float, max_speed_mps: float
) -> float | None:
    """Time to the goal over the time the route takes at top speed (1: as fast as possible)."""
    if time_to_goal_s is None or route_length_m <= 0.0 or max_speed_mps <= 0.0:
        return None
    return round(time_to_goal_s / (route_length_m / max_speed_mps), 4)


def _finite(value: float) -> float | None:
    return round(value, 4) if math.isfinite(value) else None


def run_metrics(result: RunResult) -> Metrics:
    """The metrics of one run (see the module doc for collision episodes).

    The route is the planner's first one, or the straight line from start to
    goal where the planner had none (the paper's rule, the peers):
    ``route_length_source`` says which.
    """
    scenario = result.scenario
    steps = result.steps
    moving = stopped = 0
    colliding = False
    for s in steps:
        if s.collision and not colliding:
            still = (
                math.hypot(*s.robot_velocity_mps) < STOPPED_SPEED_MPS
                and math.hypot(*s.command_mps) < STOPPED_SPEED_MPS
            )
            stopped += still
            moving += not still
        colliding = s.collision
    stalls = result.num_stalls
    end_reason = result.end_reason
    goal_reached = bool(result.reached_goal)
    out_of_bounds = end_reason == "out_of_bounds" or any(s.out_of_bounds for s in steps)
    route = result.route_length_m
    source: Literal["route", "straight_line"] = "route"
    if route is None:
        source = "straight_line"
        goal, start = scenario.goal.position_m, scenario.robot.start_m
        route = math.hypot(goal[0] - start[0], goal[1] - start[1])
    speed = max_speed_mps(scenario)
    path_m = 0.0
    if steps:
        points = [s.robot_position_m for s in steps]
        last = steps[-1]
        step_s = scenario.planner.step_s
        points.append(
            (
                last.robot_position_m[0] + last.command_mps[0] * step_s,
                last.robot_position_m[1] + last.command_mps[1] * step_s,
            )
        )
        path_m = sum(math.dist(a, b) for a, b in itertools.pairwise(points))
    planner_ms = [s.planner_ms for s in steps]
    return Metrics(
        goal_reached=goal_reached,
        reached=goal_reached and not any(s.collision for s in steps),
        collisions_moving=moving,
        collisions_stopped=stopped,
        timeout=not goal_reached and (end_reason is None or end_reason in STEP_LIMIT_REASONS),
        out_of_bounds=out_of_bounds,
        stalls=stalls,
        time_to_goal_s=result.time_to_goal_s,
        route_length_m=round(float(route), 4),
        route_length_source=source,
        max_speed_mps=round(speed, 4),
        time_ratio=time_ratio(
            time_to_goal_s=result.time_to_goal_s, route_length_m=float(route), max_speed_mps=speed
        ),
        path_length_m=round(path_m, 4),
        min_clearance_m=_finite(min((s.clearance_m for s in steps), default=math.inf)),
        emergency_brakes=sum(1 for s in steps if s.braked),
        steps=len(steps),
        end_reason=end_reason,
        planner_ms_median=round(statistics.median(planner_ms), 3) if planner_ms else None,
    )


# --- jobs ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Job:
    """One run: ``scenario`` is what :func:`load_scenario` takes (a path or a name)."""

    scene: str
    scenario: str
    input_mode: InputMode
    seed: int
    planner: PlannerName


class Row(TypedDict):
    """One run's row: the job, how it went, and its metrics (``None`` for an error)."""

    scene: str
    scenario: str
    input: str
    seed: int
    planner: str
    status: Literal["ok", "error"]
    error: str | None
    wall_s: float
    metrics: Metrics | None


def paper_scenario(scenario: Scenario) -> Scenario:
    """The scenario with the paper's control rule."""
    return with_overrides(scenario, control_rule="paper")


def _run(scenario: Scenario, job: Job) -> RunResult:
    if job.planner.endswith("-diff-drive"):
        scenario = with_overrides(scenario, robot_kind="diff_drive")
    if job.planner in ("pvonav", "pvonav-diff-drive"):
        return run_closed_loop(scenario, input_mode=job.input_mode, seed=job.seed)
    if job.planner in ("paper", "paper-diff-drive"):
        return run_closed_loop(paper_scenario(scenario), input_mode=job.input_mode, seed=job.seed)
    return run_navground(scenario, behavior=NAVGROUND_BEHAVIORS[job.planner], seed=job.seed)


def _row(job: Job, *, wall_s: float, metrics: Metrics | None, error: str | None) -> Row:
    return Row(
        scene=job.scene,
        scenario=job.scenario,
        input=job.input_mode,
        seed=job.seed,
        planner=job.planner,
        status="ok" if error is None else "error",
        error=error,
        wall_s=round(wall_s, 3),
        metrics=metrics,
    )


def run_job(job: Job) -> Row:
    """Run one job; an exception becomes an error row with its message."""
    started = time.perf_counter()
    try:
        metrics = run_metrics(_run(load_scenario(job.scenario), job))
    except Exception as error:  # one failed run is a row of the eval, not its end
        logger.warning(
            "eval: %s %s seed %d %s failed: %s",
            job.scene,
            job.input_mode,
            job.seed,
            job.planner,
            error,
        )
        return _row(job, wall_s=time.perf_counter() - started, metrics=None, error=_message(error))
    return _row(job, wall_s=time.perf_counter() - started, metrics=metrics, error=None)


def _message(error: BaseException) -> str:
    text = str(error).strip()
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def _init_worker() -> None:
    # Parallelism is across runs: one thread per worker keeps the cores for the others.
    torch.set_num_threads(1)


def with_scene_routes(rows: Sequence[Row]) -> list[Row]:
    """Rows whose time ratio used the straight line, redone with their scene's route.

    The route depends on the scene only (start, goal, static obstacles), so
    where one run of a scene reports it (the closed loop), the runs that could
    not (the peers) are measured against the same route.
    """
    routes: dict[str, float] = {}
    for row in rows:
        m = row["metrics"]
        if m is not None and m["route_length_source"] == "route":
            routes.setdefault(row["scene"], m["route_length_m"])
    out: list[Row] = []
    for row in rows:
        m = row["metrics"]
        route = routes.get(row["scene"])
        if m is None or m["route_length_source"] == "route" or route is None:
            out.append(row)
            continue
        fixed = Metrics(
            **{
                **m,
                "route_length_m": route,
                "route_length_source": "route",
                "time_ratio": time_ratio(
                    time_to_goal_s=m["time_to_goal_s"],
                    route_length_m=route,
                    max_speed_mps=m["max_speed_mps"],
                ),
            }
        )
        out.append(Row(**{**row, "metrics": fixed}))
    return out


def run_jobs(
    jobs: Sequence[Job], *, workers: int, on_done: Callable[[Row], None] | None = None
) -> list[Row]:
    """Every job's row, in the order of ``jobs``; ``workers`` > 1: spawned worker processes.

    ``on_done`` is called with each row as its run ends, in the order they end.
    """
    rows: list[Row | None] = [None] * len(jobs)

    def done(i: int, row: Row) -> None:
        rows[i] = row
        if on_done is not None:
            on_done(row)

    if workers <= 1 or len(jobs) <= 1:
        for i, job in enumerate(jobs):
            done(i, run_job(job))
    else:
        pool = ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)),
            mp_context=multiprocessing.get_context("spawn"),  # torch and fork do not mix
            initializer=_init_worker,
        )
        try:
            futures: dict[Future[Row], int] = {
                pool.submit(run_job, job): i for i, job in enumerate(jobs)
            }
            for future in as_completed(futures):
                i = futures[future]
                try:
                    row = future.result()
                except Exception as error:  # a worker that died (killed, out of memory)
                    row = _row(jobs[i], wall_s=0.0, metrics=None, error=_message(error))
                done(i, row)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    return [r for r in rows if r is not None]


# --- the suite -------------------------------------------------------------------


def check_planners(planners: Sequence[PlannerName]) -> None:
    """Refuse, before any run, a planner that cannot run in this checkout.

    Raises:
        EvalError: a navground planner without navground.
    """
    if any(p in NAVGROUND_BEHAVIORS for p in planners):
        try:
            require_navground()
        except PeerUnavailableError as error:
            raise EvalError(str(error)) from None


def load_suite(suite: Sequence[str]) -> list[tuple[str, Scenario]]:
    """Every scenario of the suite, checked; ``(what to load, scenario)`` per scene.

    Raises:
        ScenarioError: every problem of every refused file.
        EvalError: two scenarios with the same name.
    """
    problems: list[str] = []
    loaded: list[tuple[str, Scenario]] = []
    for item in suite:
        try:
            loaded.append((item, load_scenario(item)))
        except ScenarioError as error:
            problems += error.problems
    if problems:
        raise ScenarioError(problems)
    seen: dict[str, str] = {}
    for item, scenario in loaded:
        if scenario.name in seen:
            raise EvalError(
                f"--suite: two scenarios named {scenario.name!r} ({seen[scenario.name]}, {item})"
            )
        seen[scenario.name] = item
    return loaded


def make_jobs(
    scenes: Sequence[tuple[str, Scenario]],
    *,
    inputs: Sequence[InputMode],
    seeds: Sequence[int],
    planners: Sequence[PlannerName],
) -> list[Job]:
    """Scenes x planners x inputs x seeds; the navground peers under input 'perfect' only."""
    jobs: list[Job] = []
    for item, scenario in scenes:
        for planner in planners:
            modes: Sequence[InputMode] = ("perfect",) if planner in NAVGROUND_BEHAVIORS else inputs
            jobs += [
                Job(scene=scenario.name, scenario=item, input_mode=m, seed=s, planner=planner)
                for m in modes
                for s in seeds
            ]
    return jobs
