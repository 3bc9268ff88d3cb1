"""The closed loop in one process: world -> grid (oracle or BOF) -> PVO -> supervisor -> world.

This is what ``pvonav run`` executes, and what the distributed stack must
reproduce step for step in lockstep mode. It composes the services' pure
cores and nothing else: no bus, no clock but the planner's compute timer.
The supervisor is the one the service runs in lockstep
(:class:`services.supervisor.lockstep.LockstepSupervisor`, with the shipped
``deploy/services/supervisor.toml`` and the scenario's step), fed the same
messages in the same order (odometry, scan, grid, proposal), so its brakes,
ramps and recovery are the same in both.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from services.bof_estimator.filter import BayesianOccupancyFilter, BofParams
from services.pvo_planner.planner import Planner, applied_diagnostics
from services.sensor_sim.oracle import oracle_grid
from services.sensor_sim.robot_io import apply_twist, odometry_message
from services.sensor_sim.world import World
from services.supervisor.config import SupervisorConfig
from services.supervisor.lockstep import LockstepSupervisor, StepProposal
from shared.config import load_config_file
from shared.geometry import GridGeometry
from shared.grid import DynamicGrid
from shared.messages import GridMsg
from shared.resources import deploy_dir
from shared.scenario import InputMode, Scenario
from shared.static_map import StaticMap

__all__ = [
    "Crossing",
    "GridSource",
    "InputMode",
    "RunResult",
    "StepRecord",
    "crossings",
    "record_obstacle_tracks",
    "run_closed_loop",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleRecord:
    name: str
    position_m: tuple[float, float]
    velocity_mps: tuple[float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class StepRecord:
    """What happened in one step: the state before the command, and the command."""

    step: int
    time_s: float
    robot_position_m: tuple[float, float]
    robot_velocity_mps: tuple[float, float]
    command_mps: tuple[float, float]
    braked: bool
    num_safe: int
    num_candidates: int
    p_collision: float
    t_coll_s: float
    planner_ms: float
    clearance_m: float
    collision: bool
    obstacles: tuple[ObstacleRecord, ...]
    evasive: bool = False
    stalled: bool = False
    out_of_bounds: bool = False


@dataclass(frozen=True, slots=True, kw_only=True)
class Crossing:
    """Where the robot's path and one obstacle's path come closest, and who passed first."""

    obstacle: str
    point_m: tuple[float, float]
    path_distance_m: float
    robot_time_s: float
    obstacle_time_s: float
    robot_first: bool
    approach_speed_mps: float


@dataclass(slots=True, kw_only=True)
class RunResult:
    scenario: Scenario
    input_mode: InputMode
    seed: int
    steps: list[StepRecord] = field(default_factory=list)
    reached_goal: bool = False
    time_to_goal_s: float | None = None
    # "goal", "max_steps" or "out_of_bounds" (leaving the world is a fault: the run ends).
    end_reason: str = "max_steps"
    # The planner's first global route (None: the paper's rule, or no route found).
    route_length_m: float | None = None
    # Moving obstacles' tracks over the run and a tail after it, so that an
    # obstacle that reaches the robot's path after the robot is done is seen there.
    obstacle_tracks: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)

    @property
    def num_stalls(self) -> int:
        """Stalls in the run: steps where ``stalled`` turned on (each onset counts once)."""
        flags = [s.stalled for s in self.steps]
        return sum(1 for before, now in itertools.pairwise([False, *flags]) if now and not before)

    def summary(self) -> dict[str, object]:
        """The run's summary as plain JSON-able values (the ``--json`` line)."""
        # [S, 2]; (0, 2) for a run with no step (stopped before its first, or no simulator).
        points = [s.robot_position_m for s in self.steps]
        positions = np.array(points, dtype=np.float64).reshape(-1, 2)
        if self.steps:
            last = self.steps[-1]
            final = np.array(last.robot_position_m) + np.array(last.command_mps) * (
                self.scenario.planner.step_s
            )
            positions = np.vstack([positions, final])
        path_length_m = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
        speeds = [math.hypot(*s.command_mps) for s in self.steps]
        planner_ms = [s.planner_ms for s in self.steps]
        return {
            "scenario": self.scenario.name,
            "input": self.input_mode,
            "seed": self.seed,
            "reached_goal": self.reached_goal,
            "end_reason": self.end_reason,
            "collisions": sum(1 for s in self.steps if s.collision),
            "stalls": self.num_stalls,
            "route_length_m": None
            if self.route_length_m is None
            else round(self.route_length_m, 4),
            "steps": len(self.steps),
            "time_to_goal_s": self.time_to_goal_s,
            "path_length_m": round(path_length_m, 4),
            "min_clearance_m": round(min((s.clearance_m for s in self.steps), default=math.inf), 4),
            "emergency_brakes": sum(1 for s in self.steps if s.braked),
            "evasive_moves": sum(1 for s in self.steps if s.evasive),
            "max_speed_mps": round(max(speeds, default=0.0), 4),
            "planner_ms_median": round(statistics.median(planner_ms), 3) if planner_ms else None,
            "sensor_range_m": self.scenario.sensor.range_m,
            "crossings": [
                {
                    "obstacle": c.obstacle,
                    "robot_time_s": round(c.robot_time_s, 3),
                    "obstacle_time_s": round(c.obstacle_time_s, 3),
                    "robot_first": c.robot_first,
                    "approach_speed_mps": round(c.approach_speed_mps, 4),
                }
                for c in crossings(self)
            ],
        }


def over_the_wire(grid: DynamicGrid) -> DynamicGrid:
    """The grid as the planner service receives it: through :class:`GridMsg`'s encoding.

    The velocity histograms travel log-quantised (see :mod:`shared.messages`);
    the one-process loop plans on the same values, so that a lockstep run over
    processes and ``pvonav run`` decide alike, step for step.
    """
    message = GridMsg.from_grid(
        grid,
        seq=0,
        stamp_ns=0,
        robot_position_m=(0.0, 0.0),
        robot_yaw_rad=0.0,
        robot_velocity_mps=(0.0, 0.0),
        scan_seq=-1,
        scan_stamp_ns=0,
    )
    return message.to_grid()


class GridSource:
    """Produces the planner's grid each step: the oracle (perfect, gaussian) or the BOF (sensor)."""

    def __init__(self, scenario: Scenario, *, input_mode: InputMode, device: str = "cpu") -> None:
        self._scenario = scenario
        self._mode = input_mode
        self.geometry: GridGeometry = scenario.geometry
        self._filter: BayesianOccupancyFilter | None = None
        if input_mode == "sensor":
            self._filter = BayesianOccupancyFilter(
                self.geometry,
                BofParams(),
                robot_radius_m=scenario.robot.radius_m,
                device=device,
            )

    def grid(self, world: World) -> DynamicGrid:
        """The planner's grid, as the wire carries it (see :func:`over_the_wire`)."""
        return over_the_wire(self._grid(world))

    def _grid(self, world: World) -> DynamicGrid:
        position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
        if self._filter is None:
            return oracle_grid(
                world,
                geometry=self.geometry,
                robot_position_m=position,
                mode="perfect" if self._mode == "perfect" else "gaussian",
                sigma_cells_per_step=self._scenario.inputs.gaussian_sigma_cells_per_step,
                robot_radius_m=self._scenario.robot.radius_m,
            )
        scan = world.scan()
        return self._filter.step(
            ranges_m=scan.ranges_m,
            angle_min_rad=scan.angle_min_rad,
            angle_increment_rad=scan.angle_increment_rad,
            range_min_m=scan.range_min_m,
            range_max_m=scan.range_max_m,
            robot_position_m=position,
            robot_yaw_rad=world.robot_yaw_rad,
        )


def lockstep_supervisor(scenario: Scenario) -> LockstepSupervisor:
    """The supervisor ``pvonav up`` runs in lockstep: the shipped config, the scenario's
    step, no liveliness to wait for (one process)."""
    config = load_config_file(
        SupervisorConfig,
        deploy_dir("services", "supervisor.toml"),
        overrides={"step_s": scenario.planner.step_s, "required_services": []},
    )
    return LockstepSupervisor(config, step_s=scenario.planner.step_s)


def run_closed_loop(
    scenario: Scenario,
    *,
    input_mode: InputMode,
    seed: int,
    device: str = "cpu",
    max_steps: int | None = None,
    tail_steps: int = 100,
    static_map: StaticMap | None = None,
    supervised: bool = True,
) -> RunResult:
    """Run one scenario to its goal or its step limit and record every step.

    After the run the obstacles go on for ``tail_steps`` more steps, recorded
    in ``obstacle_tracks`` only (for :func:`crossings`). ``static_map``: what the
    planner knows of the static world (default the scenario's static obstacles).
    ``supervised``: through the supervisor, as the stack runs (``pvonav run``);
    False: the planner's command straight to the robot, the paper's loop (its
    experiments had no supervisor: the checks of its claims run the method alone).
    """
    world = World(scenario, seed=seed)
    source = GridSource(scenario, input_mode=input_mode, device=device)
    planner = Planner(scenario, static_map=static_map, device=device)
    supervisor = lockstep_supervisor(scenario) if supervised else None
    step_s = scenario.planner.step_s
    result = RunResult(scenario=scenario, input_mode=input_mode, seed=seed)
    limit = scenario.max_steps if max_steps is None else max_steps
    with torch.inference_mode():
        for step in range(limit):
            position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
            velocity = (float(world.robot_velocity_mps[0]), float(world.robot_velocity_mps[1]))
            if world.reached_goal():
                result.reached_goal = True
                result.time_to_goal_s = round(world.time_s, 6)
                result.end_reason = "goal"
                break
            if supervisor is not None:
                # The supervisor hears what the simulator publishes, in its order.
                odometry = odometry_message(world, seq=step, stamp_ns=0)
                supervisor.on_odometry(
                    velocity_mps=odometry.planar_velocity_world_mps(),
                    body_mps=(odometry.linear_mps[0], odometry.linear_mps[1]),
                    angular_radps=odometry.angular_radps[2],
                )
                supervisor.on_scan(step)
                supervisor.on_grid(seq=step, scan_seq=step)
            # The planner reads the robot's velocity as odometry reports it, as the
            # distributed planner does, not the velocity it asked for.
            grid = source.grid(world)
            started = time.perf_counter()
            decision = planner.decide_at(
                grid,
                robot_position_m=position,
                robot_yaw_rad=world.robot_yaw_rad,
                velocity_mps=velocity,
                angular_radps=world.robot_angular_radps,
                time_s=world.time_s,
            )
            planner_ms = (time.perf_counter() - started) * 1e3
            progress = planner.progress
            if result.route_length_m is None and planner.route is not None:
                result.route_length_m = planner.route.length_m
            order = planner.command(decision)
            p_coll, t_coll_s = applied_diagnostics(decision, step_s=step_s)
            obstacles = tuple(
                ObstacleRecord(
                    name=o.name,
                    position_m=(float(o.position_m[0]), float(o.position_m[1])),
                    velocity_mps=(float(o.velocity_mps[0]), float(o.velocity_mps[1])),
                )
                for o in world.obstacle_states()
                if o.moving
            )
            at_ns = round(world.time_s * 1e9)  # the step it answers (simulated time)
            proposed = StepProposal(
                seq=step,
                stamp_ns=at_ns,
                scan_stamp_ns=at_ns,
                velocity_mps=order.linear_mps,
                braking=decision.braked,
                frame_id=order.frame_id,
                angular_radps=order.angular_radps,
            )
            command = _drive(world, proposed, supervisor=supervisor, step=step)
            world.advance()
            result.steps.append(
                StepRecord(
                    step=step,
                    time_s=round(world.time_s - step_s, 6),
                    robot_position_m=position,
                    robot_velocity_mps=velocity,
                    command_mps=command,
                    braked=decision.braked,
                    num_safe=decision.num_safe,
                    num_candidates=int(decision.candidates.shape[0]),
                    p_collision=p_coll,
                    t_coll_s=t_coll_s,
                    planner_ms=planner_ms,
                    clearance_m=float(world.last_step_min_clearance_m),
                    # Swept over the step, not only at its end.
                    collision=bool(world.collision_during_last_step()),
                    obstacles=obstacles,
                    evasive=decision.evasive,
                    stalled=progress.stalled,
                    out_of_bounds=not world.robot_in_bounds(),
                )
            )
            if not world.robot_in_bounds():
                result.end_reason = "out_of_bounds"
                break
        else:
            if world.reached_goal():
                result.reached_goal = True
                result.time_to_goal_s = round(world.time_s, 6)
                result.end_reason = "goal"
    record_obstacle_tracks(result, world, tail_steps=tail_steps)
    return result


def _drive(
    world: World, proposed: StepProposal, *, supervisor: LockstepSupervisor | None, step: int
) -> tuple[float, float]:
    """Apply the step's command (the supervisor's answer, or the planner's own without
    one); what the robot was told, in the odometry frame (a unicycle's along its heading)."""
    if supervisor is None:
        frame, linear, turn = proposed.frame_id, proposed.velocity_mps, proposed.angular_radps
    else:
        taken = supervisor.on_proposal(proposed, scan_seq=step)
        answer = None if taken is None else taken.answer
        if answer is None or answer.scan_seq != step:
            # Nothing answers the step: the simulator's dead-man (a hung stack).
            world.apply_command((0.0, 0.0))
            return (0.0, 0.0)
        out = answer.command
        frame, linear, turn = out.frame_id, out.velocity_mps, out.angular_radps
    apply_twist(world, frame_id=frame, linear_mps=linear, angular_radps=turn)
    return _along(linear[0], world.robot_yaw_rad) if frame == "base_link" else linear


def _along(speed_mps: float, yaw_rad: float) -> tuple[float, float]:
    return (speed_mps * math.cos(yaw_rad), speed_mps * math.sin(yaw_rad))


def record_obstacle_tracks(result: RunResult, world: World, *, tail_steps: int) -> None:
    """Fill ``result.obstacle_tracks`` from the steps, then ``tail_steps`` more of the world
    (the robot standing), so that an obstacle reaching the robot's path after the run
    is seen there (:func:`crossings`)."""
    for record in result.steps:
        for o in record.obstacles:
            result.obstacle_tracks.setdefault(o.name, []).append((record.time_s, *o.position_m))
    for _ in range(tail_steps):
        for state in world.obstacle_states():
            if state.moving:
                result.obstacle_tracks.setdefault(state.name, []).append(
                    (world.time_s, float(state.position_m[0]), float(state.position_m[1]))
                )
        world.apply_command((0.0, 0.0))
        world.advance()


def crossings(
    result: RunResult, *, approach_window_m: tuple[float, float] = (0.5, 2.0)
) -> list[Crossing]:
    """For each moving obstacle, where its path and the robot's come closest, and who was first.

    The approach speed is the robot's mean speed over the steps where it was
    between ``approach_window_m`` (near, far) from that point, still before it.
    """
    if not result.steps:
        return []
    robot = np.array([s.robot_position_m for s in result.steps], dtype=np.float64)  # [S, 2]
    times = np.array([s.time_s for s in result.steps], dtype=np.float64)
    speeds = np.array([math.hypot(*s.robot_velocity_mps) for s in result.steps])
    out: list[Crossing] = []
    for name, samples in result.obstacle_tracks.items():
        track_array = np.array(samples, dtype=np.float64)  # [M, 3] (t, x, y)
        track_times, track = track_array[:, 0], track_array[:, 1:]
        # [S, M] distances between every robot sample and every obstacle sample: paths, not poses.
        d = np.linalg.norm(robot[:, None, :] - track[None, :, :], axis=2)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        point = 0.5 * (robot[i] + track[j])
        before = np.arange(len(robot)) < i
        dist_to_point = np.linalg.norm(robot - point, axis=1)
        near, far = approach_window_m
        window = before & (dist_to_point >= near) & (dist_to_point <= far)
        approach = float(speeds[window].mean()) if window.any() else float("nan")
        out.append(
            Crossing(
                obstacle=name,
                point_m=(float(point[0]), float(point[1])),
                path_distance_m=float(d[i, j]),
                robot_time_s=float(times[i]),
                obstacle_time_s=float(track_times[j]),
                robot_first=bool(times[i] < track_times[j]),
                approach_speed_mps=approach,
            )
        )
    return out
