"""The example driver's process (``python -m services.example_driver``): join the stack's
router, publish odometry and scans every cycle, take sealed commands, brake on the dead-man,
stop on a signal or ``--duration-s`` (:mod:`services.example_driver` says why each step).

Exit status (:mod:`shared.exit_codes`): 0 once stopped, 1 when the router cannot be
joined, 2 for a refused configuration (flags, scenario, credentials, command key).
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Sequence
from pathlib import Path

from services.example_driver.commands import CommandReceiver
from services.example_driver.config import DriverConfig
from services.example_driver.sensors import World, laser_scan, odometry
from shared.auth import load_key
from shared.bus import Bus, BusError
from shared.clock import NS_PER_S, Clock, Pacer, SystemClock
from shared.command_gate import CommandGate
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys
from shared.logs import init_logging
from shared.messages import encode
from shared.scenario import load_scenario
from shared.service import StopSignals
from shared.tool_bus import DEFAULT_ENDPOINT, add_trust_arguments, open_tool_bus, tool_session
from shared.tool_cli import endpoints_of
from shared.trust import IDENTITIES

__all__ = ["build_parser", "drive", "main"]

logger = logging.getLogger(__name__)

IDENTITY = "sensors"
_DEFAULTS = DriverConfig()


def drive(
    bus: Bus,
    keys: Keys,
    *,
    world: World,
    receiver: CommandReceiver,
    name: str,
    duration_s: float,
    deadman_timeout_s: float,
    clock: Clock,
    stop: threading.Event,
) -> int:
    """The driver's loop (steps 2-5 of :mod:`services.example_driver`); returns the cycles
    published."""
    step_s = world.step_s
    seq = 0
    end_ns = clock.now_ns() + round(duration_s * NS_PER_S)
    stopped_by_deadman = False
    at_goal = False
    with (
        bus.publisher(keys.odometry) as odometry_pub,
        bus.publisher(keys.scan) as scan_pub,
        bus.subscribe(keys.cmd_vel, receiver.offer),
        bus.declare_liveliness(keys.liveliness(name)),
    ):
        logger.info("publishing %s and %s every %.3f s", keys.odometry, keys.scan, step_s)
        pacer = Pacer(step_s, clock=clock)
        while not stop.is_set() and clock.now_ns() < end_ns:
            stamp_ns = clock.wall_ns()
            odometry_pub.put(encode(odometry(world, seq=seq, stamp_ns=stamp_ns)))
            scan_pub.put(encode(laser_scan(world, seq=seq, stamp_ns=stamp_ns)))
            seq += 1
            if not pacer.wait_next(stop=stop):
                break
            if pacer.last_overrun is not None:
                logger.warning("cycle overran by %.1f ms", pacer.last_overrun.late_ns / 1e6)
            velocity = receiver.fresh_velocity_mps(timeout_s=deadman_timeout_s)
            if velocity is None:
                if not stopped_by_deadman and receiver.accepted:
                    logger.warning(
                        "dead-man: no valid command for %.2f s, braking", deadman_timeout_s
                    )
                stopped_by_deadman = True
                velocity = (0.0, 0.0)
            elif stopped_by_deadman:
                logger.info("valid commands again at cycle %d", seq)
                stopped_by_deadman = False
            world.apply_command(velocity)
            world.advance()
            if world.reached_goal() and not at_goal:
                logger.info("the robot is at the scenario's goal (cycle %d)", seq)
            at_goal = world.reached_goal()
    logger.info(
        "stopped after %d cycles: %d commands accepted, %d refused",
        seq,
        receiver.accepted,
        receiver.refused,
    )
    return seq


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.example_driver",
        description="Example real-sensor publisher: LaserScan + Odometry from a synthetic "
        "robot (the scenario's simulated world) on the stack's keys, moved only by sealed "
        "cmd_vel; joins the stack's router as the identity sensors. See the module "
        "documentation for what a real driver must do.",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the stack's router (default {DEFAULT_ENDPOINT}; repeatable)",
    )
    parser.add_argument(
        "--mode",
        choices=("client", "peer"),
        default="client",
        help="Zenoh session mode (default client: with credentials it must be, since peers "
        "bypass the router's access control; peer only for a stack run --insecure)",
    )
    add_trust_arguments(parser, identity=IDENTITY)
    parser.add_argument("--robot", default=DEFAULT_ROBOT, help="robot name in the keys")
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix")
    parser.add_argument(
        "--scenario",
        default="crossroad",
        help="scenario (name or TOML path) whose world is the synthetic source",
    )
    parser.add_argument("--seed", type=int, help="override the scenario's seed")
    parser.add_argument(
        "--command-key-file",
        type=Path,
        help="hex key shared with the supervisor (default: the credentials' command.key)",
    )
    parser.add_argument(
        "--name",
        default="example_publisher",
        help="liveliness token name, alive/<name> (default example_publisher, the only one "
        "the sensors identity may declare)",
    )
    parser.add_argument(
        "--duration-s",
        type=float,
        default=_DEFAULTS.duration_s,
        help="stop after this long (default 60)",
    )
    parser.add_argument(
        "--deadman-timeout-s",
        type=float,
        default=_DEFAULTS.deadman_timeout_s,
        help="brake when no valid command came for this long (default 0.5)",
    )
    parser.add_argument(
        "--max-command-age-s",
        type=float,
        default=_DEFAULTS.max_command_age_s,
        help="refuse commands stamped further than this from now (default 0.5)",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    return parser


def _command_key_file(args: argparse.Namespace, credentials_key: Path | None) -> Path:
    if args.command_key_file is not None:
        return Path(args.command_key_file)
    if credentials_key is None:
        raise ValueError(
            "no credentials found (a stack run --insecure?): give --command-key-file, the key "
            "the supervisor seals cmd_vel with"
        )
    return credentials_key


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    init_logging(args.name, level=str(args.log_level).upper())
    try:
        config = DriverConfig(
            duration_s=args.duration_s,
            deadman_timeout_s=args.deadman_timeout_s,
            max_command_age_s=args.max_command_age_s,
        )
        scenario = load_scenario(args.scenario)
        keys = Keys(prefix=args.prefix, robot=args.robot)
        keys.liveliness(args.name)  # refuses a name that is no single key chunk
        session = tool_session(
            keys=keys,
            endpoints=endpoints_of(args),
            mode=args.mode,
            credentials=args.credentials,
            identity=args.identity,
        )
        credentials = session.credentials
        if credentials is not None:
            token = IDENTITIES[credentials.identity].token
            if args.name != token:
                allowed = f"only alive/{token}" if token else "no liveliness token"
                raise ValueError(
                    f"--name {args.name}: the router lets {credentials.identity} declare {allowed}"
                )
        key_file = _command_key_file(
            args, None if credentials is None else credentials.command_key_file
        )
        key = load_key(key_file)
    except ValueError as error:  # ScenarioError included
        logger.error("refused configuration: %s", error)
        return EXIT_BAD_INPUT
    clock = SystemClock()
    world = World(scenario, seed=scenario.seed if args.seed is None else args.seed)
    receiver = CommandReceiver(
        gate=CommandGate(
            key, key_expr=keys.cmd_vel, max_age_s=config.max_command_age_s, frames=("odom",)
        ),
        clock=clock,
    )
    endpoints = ", ".join(session.options.connect or ())
    if credentials is None:
        logger.warning("no credentials: joining %s unauthenticated, publishing unsealed", endpoints)
    else:
        logger.info(
            "joining %s as %s (%s), command key %s",
            endpoints,
            credentials.identity,
            credentials.folder,
            key_file,
        )
    stop = threading.Event()
    try:
        bus = open_tool_bus(session, keys=keys)
    except BusError as error:
        logger.error("cannot join the stack's router at %s: %s", endpoints, error)
        return EXIT_FAILED
    with StopSignals(stop), bus:
        drive(
            bus,
            keys,
            world=world,
            receiver=receiver,
            name=args.name,
            duration_s=config.duration_s,
            deadman_timeout_s=config.deadman_timeout_s,
            clock=clock,
            stop=stop,
        )
    return EXIT_OK
