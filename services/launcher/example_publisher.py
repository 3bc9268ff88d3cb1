"""A real robot's driver in miniature: publish LaserScan + Odometry, obey only sealed cmd_vel.

Start the stack without the simulator, then this in its place::

    pvonav up --scenario crossroad --input sensor --without sensor_sim --clock realtime
    python -m services.launcher.example_publisher --scenario crossroad

On the machine of that ``pvonav up`` it needs no more: it connects to
``tcp/127.0.0.1:7447`` and finds the credentials the launcher made for that
port. Elsewhere, or for a stack given ``--credentials DIR``, add ``--connect
tcp/HOST:PORT --credentials DIR``.

Its "robot" is the simulator's world (:class:`services.sensor_sim.world.World`)
stepped in wall time: the scans it publishes are that world's, and the world's
robot moves only by the velocity commands it accepts. Everything else is what
a real driver must do, in this order:

1. **Join the bus**: one Zenoh session, a *client* of the stack's router
   (``--connect``; multicast scouting off), authenticated as the identity
   ``sensors`` (``--identity``; :mod:`shared.trust`) with the credentials of
   ``--credentials DIR`` (``pvonav keys DIR``), or of a local ``pvonav up``
   (:func:`shared.tool_bus.tool_session`). The router lets ``sensors`` put
   only ``sensor/scan`` and ``sensor/odometry`` and declare only
   ``alive/example_publisher``; everything it publishes is sealed with its
   signing key (:class:`shared.secure_bus.SecureBus`), which the estimator and
   the supervisor check. Not a peer: peers reach each other directly and
   bypass the router's access control. Keys come from ``--prefix``/``--robot``
   (:class:`shared.keys.Keys`). A stack run ``--insecure`` has no credentials:
   then a plain session, and ``--command-key-file`` is needed.
2. **Listen before announcing**: subscribe to ``control/cmd_vel``, then
   declare the liveliness token ``alive/<--name>`` (``pvonav list`` shows
   it; with credentials only the identity's own, ``example_publisher`` for
   ``sensors``).
3. **Every sensor cycle** (the scenario's ``step_s``): publish
   :class:`~shared.messages.Odometry` first, then the
   :class:`~shared.messages.LaserScan` taken at the same pose, both with the
   same ``seq`` (+1 per cycle, from 0) and ``stamp_ns`` (wall-clock ns when
   the data was true); the estimator pairs a scan with the odometry of its
   ``seq``. Encoding is :func:`shared.messages.encode`: a msgpack map, ranges
   as float32 raw bytes, ``+inf`` for "no return", angles in radians in the
   sensor frame, pose in ``odom``, twist in the body frame (``base_link``).
4. **Commands**: each ``cmd_vel`` payload is sealed by the supervisor
   (:mod:`shared.command_gate`): ``b"PVC2"``, an 8-byte epoch (random per
   supervisor process), a 32-byte HMAC-SHA256 tag, then an encoded
   :class:`~shared.messages.Twist`; the tag covers the magic, this robot's
   ``cmd_vel`` key, the epoch and the payload. Put each one through a
   :class:`shared.command_gate.CommandGate` built with the key shared with
   the supervisor (the credentials' ``command.key``, or
   ``--command-key-file``) and the ``cmd_vel`` key: it checks the tag,
   decodes, refuses a frame other than ``odom``, a command stamped more than
   ``--max-command-age-s`` away from now, a ``seq`` that does not increase
   within the epoch (a replay), and an old epoch; a restarted supervisor's
   new epoch is taken at once. Apply ``linear_mps[0:2]``, a velocity in the
   ``odom`` frame (the robot is holonomic). Anything refused is logged
   (rate-limited) and ignored.
5. **Dead-man**: with no valid command for ``--deadman-timeout-s`` the robot
   brakes to a stop by itself (the world clamps to its deceleration).
6. **Stop cleanly**: SIGINT/SIGTERM or ``--duration-s`` end the loop; the
   token, subscriptions and session close in ``with`` blocks.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from services.sensor_sim.node import scan_message
from services.sensor_sim.world import World
from shared.auth import AuthError, load_key
from shared.bus import Bus, BusError, Sample
from shared.clock import NS_PER_S, Clock, Pacer, SystemClock
from shared.command_gate import CommandGate
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys
from shared.logs import init_logging
from shared.messages import (
    CodecError,
    Odometry,
    encode,
    quaternion_from_yaw,
)
from shared.scenario import load_scenario
from shared.service import StopSignals
from shared.tool_bus import DEFAULT_ENDPOINT, add_trust_arguments, open_tool_bus, tool_session
from shared.trust import IDENTITIES

__all__ = ["CommandReceiver", "main", "odometry"]

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_NO_BUS = 1
EXIT_BAD_CONFIG = 2
IDENTITY = "sensors"
REFUSAL_LOG_INTERVAL_S = 5.0


@dataclass(frozen=True, slots=True, kw_only=True)
class AcceptedCommand:
    velocity_mps: tuple[float, float]
    seq: int
    received_ns: int


class CommandReceiver:
    """Sealed ``cmd_vel`` in, the latest valid velocity out (step 4 of the module doc).

    ``offer`` runs on Zenoh's thread: the gate (seal, decode, checks), store; nothing else.
    """

    def __init__(self, *, gate: CommandGate, clock: Clock) -> None:
        self._gate = gate
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: AcceptedCommand | None = None
        self.accepted = 0
        self.refused = 0
        self._last_log_ns: int | None = None
        self._unlogged = 0

    def offer(self, sample: Sample) -> None:
        try:
            twist = self._gate.check(sample.payload, wall_ns=self._clock.wall_ns())
        except (AuthError, CodecError) as error:
            self._refuse(sample.key, error)
            return
        command = AcceptedCommand(
            velocity_mps=(twist.linear_mps[0], twist.linear_mps[1]),
            seq=twist.seq,
            received_ns=self._clock.now_ns(),
        )
        with self._lock:
            self._latest = command
            self.accepted += 1

    def _refuse(self, key: str, error: Exception) -> None:
        now_ns = self._clock.now_ns()
        with self._lock:
            self.refused += 1
            quiet = (
                self._last_log_ns is not None
                and now_ns - self._last_log_ns < REFUSAL_LOG_INTERVAL_S * NS_PER_S
            )
            if quiet:
                self._unlogged += 1
                return
            self._last_log_ns, unlogged, self._unlogged = now_ns, self._unlogged, 0
        more = f" ({unlogged} more refused since the last report)" if unlogged else ""
        logger.warning("refused a command on %s: %s%s", key, error, more)

    def fresh_velocity_mps(self, *, timeout_s: float) -> tuple[float, float] | None:
        """The latest accepted velocity if it came within ``timeout_s``, else None (dead-man)."""
        with self._lock:
            latest = self._latest
        if latest is None or self._clock.now_ns() - latest.received_ns > timeout_s * NS_PER_S:
            return None
        return latest.velocity_mps


def odometry(world: World, *, seq: int, stamp_ns: int) -> Odometry:
    """The fake robot's odometry: pose in ``odom``, twist in the body frame (yaw 0 here)."""
    x, y = (float(v) for v in world.robot_position_m)
    vx, vy = (float(v) for v in world.robot_velocity_mps)
    yaw_rad = 0.0  # the simulated robot never turns; a real one rotates the twist into its body
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return Odometry(
        seq=seq,
        stamp_ns=stamp_ns,
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(x, y, 0.0),
        orientation_xyzw=quaternion_from_yaw(yaw_rad),
        linear_mps=(c * vx + s * vy, -s * vx + c * vy, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )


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
    """The driver's loop (steps 2-5 of the module doc); returns the cycles published."""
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
            scan = scan_message(world.scan(), seq=seq, stamp_ns=stamp_ns, scan_time_s=step_s)
            scan_pub.put(encode(scan))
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
        prog="python -m services.launcher.example_publisher",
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
        "--duration-s", type=float, default=60.0, help="stop after this long (default 60)"
    )
    parser.add_argument(
        "--deadman-timeout-s",
        type=float,
        default=0.5,
        help="brake when no valid command came for this long (default 0.5)",
    )
    parser.add_argument(
        "--max-command-age-s",
        type=float,
        default=0.5,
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
        for flag in ("duration_s", "deadman_timeout_s", "max_command_age_s"):
            value = getattr(args, flag)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{flag.replace('_', '-')} must be > 0, got {value}")
        scenario = load_scenario(args.scenario)
        keys = Keys(prefix=args.prefix, robot=args.robot)
        keys.liveliness(args.name)  # refuses a name that is no single key chunk
        session = tool_session(
            keys=keys,
            endpoints=tuple(args.connect) or (DEFAULT_ENDPOINT,),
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
        return EXIT_BAD_CONFIG
    clock = SystemClock()
    world = World(scenario, seed=scenario.seed if args.seed is None else args.seed)
    receiver = CommandReceiver(
        gate=CommandGate(
            key, key_expr=keys.cmd_vel, max_age_s=args.max_command_age_s, frames=("odom",)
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
        return EXIT_NO_BUS
    with StopSignals(stop), bus:
        drive(
            bus,
            keys,
            world=world,
            receiver=receiver,
            name=args.name,
            duration_s=args.duration_s,
            deadman_timeout_s=args.deadman_timeout_s,
            clock=clock,
            stop=stop,
        )
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(main())
