"""The simulator as a service: the world, its laser and odometry on the bus, the robot moved
only by signed velocity commands from the supervisor, with a motor driver's dead-man timeout.

Per step ``k`` it publishes odometry and a scan (``seq = k``), the ground
truth and, in the ``perfect`` and ``gaussian`` input modes, the oracle grid
(``scan_seq = k``; no estimator runs then). Then it takes the command:

* lockstep: waits for the command whose ``scan_seq`` is ``k`` (the supervisor
  forwarding the proposal for this step, or braking at this step), however
  long it takes (up to ``step_timeout_s``: a hung stack, then the dead-man),
  then advances;
* realtime: advances every ``step_s`` of wall time with the latest valid
  command, or decelerates if none came within the dead-man timeout.

When the robot reaches its goal or the step limit is hit it publishes a
last ground truth with ``done`` and idles until stopped.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.sensor_sim.config import CLOCK_MODES, SensorSimConfig
from services.sensor_sim.oracle import oracle_grid
from services.sensor_sim.robot_io import apply_twist, odometry_message, scan_message
from services.sensor_sim.world import World
from shared.auth import AuthError, load_key
from shared.bus import Publisher, Sample
from shared.clock import NS_PER_S, Pacer
from shared.command_gate import COMMAND_FRAMES, CommandGate
from shared.config import load_config_file
from shared.messages import (
    CodecError,
    Goal,
    GridMsg,
    GroundTruth,
    decode,
    encode,
)
from shared.scenario import INPUT_MODES, ROBOT_KINDS, Scenario, load_scenario, with_overrides
from shared.service import ServiceContext, common_parser, run_service

__all__ = ["CommandInbox", "GoalInbox", "apply_command", "main"]

logger = logging.getLogger(__name__)

SERVICE = "sensor_sim"


@dataclass(frozen=True, slots=True, kw_only=True)
class ReceivedCommand:
    """A checked command: ``linear_mps`` ``(x, y)`` and ``angular_radps`` in ``frame_id``."""

    frame_id: str
    linear_mps: tuple[float, float]
    angular_radps: float
    scan_seq: int
    braking: bool
    received_ns: int


def apply_command(world: World, command: ReceivedCommand) -> None:
    """Drive the simulated robot with a checked command (:func:`apply_twist`)."""
    apply_twist(
        world,
        frame_id=command.frame_id,
        linear_mps=command.linear_mps,
        angular_radps=command.angular_radps,
    )


class GoalInbox:
    """Goals on ``nav/goal`` (Zenoh's thread): the simulator scores the run against the
    newest, as the planner follows it."""

    def __init__(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._lock = threading.Lock()
        self._latest: Goal | None = None
        self._taken_seq: int | None = None

    def offer(self, sample: Sample) -> None:
        try:
            goal = decode(Goal, sample.payload)
        except CodecError as error:
            self._ctx.counters.reject(sample.key, error)
            return
        with self._lock:
            if self._latest is None or goal.seq > self._latest.seq:
                self._latest = goal

    def take_new(self) -> Goal | None:
        """The newest goal if it has not been taken yet."""
        with self._lock:
            goal = self._latest
            if goal is None or goal.seq == self._taken_seq:
                return None
            self._taken_seq = goal.seq
            return goal


_COMMANDS_BY_STEP_KEPT = 64
"""Answers kept per simulator step, waiting for lockstep to take them."""


class CommandInbox:
    """Sealed velocity commands from the supervisor, checked and kept for the loop.

    Runs on Zenoh's thread (``offer``): the gate (:class:`shared.command_gate.CommandGate`:
    seal, decode, frame, freshness, order; a restarted supervisor's new epoch
    resets the order), then store, notify; nothing else.
    """

    def __init__(self, ctx: ServiceContext, *, key: bytes, max_age_s: float) -> None:
        self._ctx = ctx
        self._gate = CommandGate(
            key, key_expr=ctx.keys.cmd_vel, max_age_s=max_age_s, frames=COMMAND_FRAMES
        )
        self._cond = threading.Condition()
        self._latest: ReceivedCommand | None = None
        self._by_step: dict[int, ReceivedCommand] = {}

    def offer(self, sample: Sample) -> None:
        try:
            twist = self._gate.check(sample.payload, wall_ns=self._ctx.clock.wall_ns())
        except (AuthError, CodecError) as error:
            self._ctx.counters.reject(self._ctx.keys.cmd_vel, error)
            return
        self._ctx.counters.count_in()
        command = ReceivedCommand(
            frame_id=twist.frame_id,
            linear_mps=(twist.linear_mps[0], twist.linear_mps[1]),
            angular_radps=twist.angular_radps[2],
            scan_seq=twist.scan_seq,
            braking=twist.braking,
            received_ns=self._ctx.clock.now_ns(),
        )
        with self._cond:
            self._latest = command
            if twist.scan_seq >= 0:
                self._by_step[twist.scan_seq] = command
                # Bounded: in realtime nothing takes the answers by step (dicts keep
                # insertion order, so the first is the oldest).
                while len(self._by_step) > _COMMANDS_BY_STEP_KEPT:
                    del self._by_step[next(iter(self._by_step))]
            self._cond.notify_all()

    def wait_for_step(self, step: int, *, timeout_s: float) -> ReceivedCommand | None:
        """The first command answering ``step``, or None after ``timeout_s`` (or on stop)."""
        deadline_ns = self._ctx.clock.now_ns() + round(timeout_s * NS_PER_S)
        with self._cond:
            while step not in self._by_step and not self._ctx.stop.is_set():
                remaining_s = (deadline_ns - self._ctx.clock.now_ns()) / NS_PER_S
                if remaining_s <= 0:
                    return None
                self._cond.wait(min(remaining_s, 0.1))
            command = self._by_step.get(step)
            # Older answers can no longer be used.
            for old in [s for s in self._by_step if s <= step]:
                del self._by_step[old]
            return command

    def latest_fresh(self, *, timeout_s: float) -> ReceivedCommand | None:
        with self._cond:
            latest = self._latest
        if latest is None:
            return None
        if self._ctx.clock.now_ns() - latest.received_ns > timeout_s * NS_PER_S:
            return None
        return latest


def _ground_truth(world: World, *, seq: int, stamp_ns: int, done: bool) -> GroundTruth:
    moving = [o for o in world.obstacle_states() if o.moving]
    radii = [
        o.radius_m if o.radius_m is not None else 0.5 * math.hypot(*(o.size_m or (0.0, 0.0)))
        for o in moving
    ]
    x, y = (float(v) for v in world.robot_position_m)
    vx, vy = (float(v) for v in world.robot_velocity_mps)
    return GroundTruth(
        seq=seq,
        stamp_ns=stamp_ns,
        robot_position_m=(x, y),
        robot_velocity_mps=(vx, vy),
        obstacle_positions_m=np.array([o.position_m for o in moving], dtype=np.float64).reshape(
            -1, 2
        ),
        obstacle_velocities_mps=np.array(
            [o.velocity_mps for o in moving], dtype=np.float64
        ).reshape(-1, 2),
        obstacle_radii_m=np.array(radii, dtype=np.float64),
        collision=bool(world.collision()),
        clearance_m=float(world.clearance_m()),
        step=world.step_index,
        reached_goal=bool(world.reached_goal()),
        done=done,
    )


class _Publishers:
    def __init__(
        self,
        ctx: ServiceContext,
        *,
        scan: Publisher,
        odometry: Publisher,
        truth: Publisher,
        grid: Publisher | None,
    ) -> None:
        self.ctx = ctx
        self.scan = scan
        self.odometry = odometry
        self.truth = truth
        self.grid = grid


def _publish_step(pubs: _Publishers, world: World, scenario: Scenario, *, done: bool) -> None:
    ctx = pubs.ctx
    step = world.step_index
    stamp_ns = ctx.clock.wall_ns()
    ctx.publish(pubs.odometry, encode(odometry_message(world, seq=step, stamp_ns=stamp_ns)))
    scan = world.scan()
    message = scan_message(scan, seq=step, stamp_ns=stamp_ns, scan_time_s=scenario.planner.step_s)
    ctx.publish(pubs.scan, encode(message))
    if pubs.grid is not None:  # the last step too: the planner sees the robot arrive
        position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
        velocity = (float(world.robot_velocity_mps[0]), float(world.robot_velocity_mps[1]))
        grid = oracle_grid(
            world,
            geometry=scenario.geometry,
            robot_position_m=position,
            mode="perfect" if scenario.input == "perfect" else "gaussian",
            sigma_cells_per_step=scenario.inputs.gaussian_sigma_cells_per_step,
            robot_radius_m=scenario.robot.radius_m,
        )
        msg = GridMsg.from_grid(
            grid,
            seq=step,
            stamp_ns=ctx.clock.wall_ns(),
            robot_position_m=position,
            robot_yaw_rad=world.robot_yaw_rad,
            robot_velocity_mps=velocity,
            robot_angular_radps=world.robot_angular_radps,
            scan_seq=step,
            scan_stamp_ns=stamp_ns,
        )
        ctx.publish(pubs.grid, encode(msg))
    ctx.publish(pubs.truth, encode(_ground_truth(world, seq=step, stamp_ns=stamp_ns, done=done)))


def _wait_for_services(ctx: ServiceContext, services: Sequence[str], *, timeout_s: float) -> bool:
    alive: set[str] = set()
    cond = threading.Condition()

    def on_token(key: str, is_alive: bool) -> None:
        with cond:
            service = ctx.keys.service_of(key)
            (alive.add if is_alive else alive.discard)(service)
            cond.notify_all()

    deadline_ns = ctx.clock.now_ns() + round(timeout_s * NS_PER_S)
    with ctx.bus.watch_liveliness(ctx.keys.liveliness_all, on_token), cond:
        while not set(services) <= alive:
            remaining_s = (deadline_ns - ctx.clock.now_ns()) / NS_PER_S
            if remaining_s <= 0 or ctx.stop.is_set():
                logger.error(
                    "services not alive after %.0f s: %s", timeout_s, set(services) - alive
                )
                return False
            cond.wait(min(remaining_s, 0.1))
    return True


def simulate(
    ctx: ServiceContext, *, scenario: Scenario, config: SensorSimConfig, key: bytes
) -> None:
    """The simulator's loop (see the module doc)."""
    world = World(scenario, seed=scenario.seed)
    oracle = scenario.input in ("perfect", "gaussian")
    inbox = CommandInbox(ctx, key=key, max_age_s=config.max_command_age_s)
    goals = GoalInbox(ctx)
    step_s = scenario.planner.step_s
    required = list(config.required_services)
    if not oracle and "bof_estimator" not in required:
        required.append("bof_estimator")
    # Lockstep waits for each step's answer, so what a step publishes may block on a
    # congested link rather than be lost (a lost scan or ground truth would stall the step
    # or drop it from the run's record); in realtime the world must never stall on a slow
    # consumer (a hung planner), so it is dropped like any sensor sample.
    lockstep = config.clock == "lockstep"
    with (
        ctx.bus.publisher(ctx.keys.scan, block_when_congested=lockstep) as scan_pub,
        ctx.bus.publisher(ctx.keys.odometry, block_when_congested=lockstep) as odom_pub,
        ctx.bus.publisher(ctx.keys.ground_truth, block_when_congested=lockstep) as truth_pub,
        ctx.bus.publisher(ctx.keys.grid, block_when_congested=lockstep) as grid_pub,
        ctx.bus.subscribe(ctx.keys.cmd_vel, inbox.offer),
        ctx.bus.subscribe(ctx.keys.goal, goals.offer),
    ):
        ctx.ready()
        pubs = _Publishers(
            ctx,
            scan=scan_pub,
            odometry=odom_pub,
            truth=truth_pub,
            grid=grid_pub if oracle else None,
        )
        if not _wait_for_services(ctx, required, timeout_s=config.start_timeout_s):
            return
        logger.info(
            "running %s (%s input, %s clock, seed %d)",
            scenario.name,
            scenario.input,
            config.clock,
            scenario.seed,
        )
        pacer = Pacer(step_s * config.realtime_factor, clock=ctx.clock)
        deadman = False
        while not ctx.stop.is_set():
            goal = goals.take_new()
            if goal is not None:
                world.set_goal(goal.position_m)
                logger.info("goal (%.2f, %.2f) from %s", *goal.position_m, goal.source)
            done = world.reached_goal() or world.step_index >= scenario.max_steps
            _publish_step(pubs, world, scenario, done=done)
            if done:
                logger.info(
                    "run over at step %d: %s",
                    world.step_index,
                    "goal reached" if world.reached_goal() else "step limit",
                )
                break
            if config.clock == "lockstep":
                timeout_s = (
                    config.start_timeout_s if world.step_index == 0 else config.step_timeout_s
                )
                command = inbox.wait_for_step(world.step_index, timeout_s=timeout_s)
            else:
                if not pacer.wait_next(stop=ctx.stop):
                    break
                command = inbox.latest_fresh(timeout_s=config.deadman_timeout_s)
            if command is None:
                if not deadman:
                    ctx.counters.fault("deadman", f"no valid command at step {world.step_index}")
                deadman = True
                # A motor driver's dead-man: decelerate to a stop (the world clamps to the
                # robot's deceleration limit).
                world.apply_command((0.0, 0.0))
            else:
                if deadman:
                    logger.info("commands back at step %d", world.step_index)
                deadman = False
                apply_command(world, command)
            world.advance()
        ctx.stop.wait()


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument("--scenario", default="crossroad", help="scenario name or TOML path")
    parser.add_argument("--input", choices=INPUT_MODES, help="input mode")
    parser.add_argument("--sensor-range-m", type=float, help="override the laser's range")
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument("--clock", choices=CLOCK_MODES, help="override the clock mode")
    parser.add_argument(
        "--robot-kind",
        choices=ROBOT_KINDS,
        help="make the scenario's holonomic robot differential-drive (diff_drive)",
    )
    parser.add_argument(
        "--command-key-file",
        type=Path,
        required=True,
        help="hex key shared with the supervisor; unsigned commands are refused",
    )

    def prepare(args: argparse.Namespace) -> tuple[Scenario, SensorSimConfig, bytes]:
        config = load_config_file(SensorSimConfig, args.config, overrides={"clock": args.clock})
        scenario = with_overrides(
            load_scenario(args.scenario),
            input=args.input,
            sensor_range_m=args.sensor_range_m,
            seed=args.seed,
            robot_kind=args.robot_kind,
        )
        return scenario, config, load_key(args.command_key_file)

    def body(ctx: ServiceContext, prepared: tuple[Scenario, SensorSimConfig, bytes]) -> None:
        scenario, config, key = prepared
        simulate(ctx, scenario=scenario, config=config, key=key)

    return run_service(SERVICE, parser=parser, argv=argv, prepare=prepare, body=body)
