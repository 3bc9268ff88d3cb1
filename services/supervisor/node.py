"""The supervisor as a service: the only publisher of velocity commands to the robot.

Callbacks (Zenoh's thread) decode and queue events; one loop owns the pure
:class:`services.supervisor.supervisor.Supervisor`, feeds it the events, and
sends a signed command after each proposal and at ``command_rate_hz``. It
publishes its state at each change (and every second), and logs every stop
with its cause and timestamps. On a sealed bus the e-stop comes in on a
session of its own (:func:`estop_lane`), so that no flood on the data keys
holds it back behind their signature checks.

A command's ``scan_seq`` says which simulator step it answers: the
forwarded proposal's while running, the latest scan's while braking (a
braking command answers the step at hand), ``-1`` while waiting.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import cast

from services.supervisor.config import SupervisorConfig
from services.supervisor.inbox import Inbox
from services.supervisor.release import ReleaseGuard
from services.supervisor.supervisor import Command, State, Supervisor
from shared.auth import AuthError, CommandSigner, load_key
from shared.bus import Sample
from shared.clock import NS_PER_S
from shared.command_gate import CommandSealer
from shared.config import load_config_file
from shared.envelope import Origin, peek
from shared.messages import (
    CodecError,
    EStop,
    GridMsg,
    LaserScan,
    MessageBase,
    Odometry,
    Proposal,
    SupervisorState,
    SupervisorStateName,
    Twist,
    decode,
    encode,
)
from shared.secure_bus import SecureBus
from shared.service import ServiceContext, common_parser, run_service

__all__ = ["main"]

logger = logging.getLogger(__name__)

SERVICE = "supervisor"
STATE_PERIOD_S = 1.0
_KEPT_SCAN_SEQS = 256


@dataclass(frozen=True, slots=True)
class _Event:
    kind: str  # proposal | grid | scan | odometry | estop | liveliness
    message: object
    received_ns: int
    received_wall_ns: int
    service: str = ""
    alive: bool = False
    verified: bool = False  # an e-stop message signed with the command key
    origin: Origin | None = None  # who sealed it (a sealed bus), for restarts


INBOX_DATA_CAPACITY = 1024
"""Proposals, grids, scans and odometry waiting for the loop (drop-oldest beyond)."""
INBOX_PRIORITY_CAPACITY = 256
"""E-stops and liveliness changes waiting (taken first; drop-oldest beyond)."""


@contextmanager
def estop_lane(
    ctx: ServiceContext,
    *,
    on_estop: Callable[[Sample], None],
    on_lane: Callable[[SecureBus], Callable[[Sample], None]],
) -> Iterator[None]:
    """Subscribe to the e-stop on a Zenoh session of its own where the bus is sealed: its
    own link from the router and its own receive thread, so that a flood on the data
    keys (each sample's signature checked on the main session's thread) cannot hold it
    back. On an unsealed bus, on the main session."""
    if not isinstance(ctx.bus, SecureBus) or ctx.open_session is None:
        with ctx.bus.subscribe(ctx.keys.estop, on_estop):
            yield
        return
    lane = ctx.open_session()
    assert isinstance(lane, SecureBus)
    with lane, lane.inner.subscribe(ctx.keys.estop, on_lane(lane)):
        yield


def supervise(
    ctx: ServiceContext, *, config: SupervisorConfig, key: bytes, lockstep: bool = False
) -> None:
    """The supervisor's loop (see the module doc)."""
    signer = CommandSigner(key)  # e-stop releases
    sealer = CommandSealer(key, key_expr=ctx.keys.cmd_vel)  # cmd_vel: one epoch per process
    events: Inbox[_Event] = Inbox(
        data_capacity=INBOX_DATA_CAPACITY, priority_capacity=INBOX_PRIORITY_CAPACITY
    )
    clock = ctx.clock
    keys = ctx.keys

    def decoder(kind: str, message_type: type[MessageBase]) -> Callable[[Sample], None]:
        def on_sample(sample: Sample) -> None:
            try:
                message = decode(message_type, sample.payload)
            except CodecError as error:
                ctx.counters.reject(sample.key, error)
                return
            events.put(_Event(kind, message, clock.now_ns(), clock.wall_ns(), origin=sample.origin))

        return on_sample

    releases = ReleaseGuard(max_stamp_age_s=config.max_stamp_age_s)
    guard_lock = threading.Lock()  # on_estop runs on Zenoh's threads

    def on_estop(sample: Sample) -> None:
        # Anyone may engage the e-stop (it only stops the robot); only a message signed
        # with the command key may release it, so no stray process can undo the latch.
        verified = False
        try:
            message = decode(EStop, sample.payload)
        except CodecError as unsigned_error:
            try:
                message = decode(EStop, signer.verify(sample.payload))
                verified = True
            except AuthError as error:
                ctx.counters.reject(sample.key, AuthError(f"e-stop {error}"))
                return
            except CodecError:
                ctx.counters.reject(sample.key, unsigned_error)
                return
        if not message.engaged and not verified:
            ctx.counters.reject(sample.key, AuthError("e-stop release not signed: refused"))
            return
        if not message.engaged:
            with guard_lock:
                refused = releases.check(message, wall_ns=clock.wall_ns())
            if refused is not None:
                ctx.counters.reject(sample.key, AuthError(refused))
                return
        events.put(
            _Event("estop", message, clock.now_ns(), clock.wall_ns(), verified=verified),
            priority=True,
        )

    def on_estop_lane(sealed: SecureBus) -> Callable[[Sample], None]:
        """The e-stop's own session (see :func:`estop_lane`). Cheapest checks first, so a
        flood on the e-stop key itself costs microseconds a message: an engage acts before
        its seal is checked (it only stops the robot, and the router's access control
        already chose who may put it); a release must carry the command key's HMAC (2 us)
        before its seal's signature (0.1 ms) is checked, then the nonce and the stamp."""
        verifier = sealed.verifier()

        def on_raw(sample: Sample) -> None:
            try:
                _identity, inner = peek(sample.payload)
            except AuthError as error:
                ctx.counters.reject(sample.key, error)
                return
            try:
                message = decode(EStop, inner)
            except CodecError:
                pass  # not a plain engage: a signed release, or garbage
            else:
                if message.engaged:
                    events.put(
                        _Event("estop", message, clock.now_ns(), clock.wall_ns()), priority=True
                    )
                else:
                    ctx.counters.reject(sample.key, AuthError("e-stop release not signed"))
                return
            try:
                signer.verify(inner)
                opened = verifier.open(sample.key, sample.payload)
            except AuthError as error:
                ctx.counters.reject(sample.key, AuthError(f"e-stop {error}"))
                return
            on_estop(Sample(key=sample.key, payload=opened.payload, origin=opened.origin))

        return on_raw

    def on_liveliness(token_key: str, alive: bool) -> None:
        service = keys.service_of(token_key)
        events.put(
            _Event("liveliness", None, clock.now_ns(), clock.wall_ns(), service, alive),
            priority=True,
        )

    supervisor = Supervisor(config, now_ns=clock.now_ns())
    scan_seq_of: OrderedDict[int, int] = OrderedDict()  # proposal seq -> its scan seq
    last_scan_seq = -1
    command_seq = 0
    state_seq = 0
    last_state_ns = 0
    period_ns = round(config.command_period_s * NS_PER_S)
    step_ns = round(config.step_s * NS_PER_S)
    proposal_origin: Origin | None = None

    with (
        ctx.bus.publisher(keys.cmd_vel, urgent=True) as cmd_pub,
        ctx.bus.publisher(keys.supervisor_state) as state_pub,
        ctx.bus.subscribe(keys.proposal, decoder("proposal", Proposal)),
        ctx.bus.subscribe(keys.grid, decoder("grid", GridMsg)),
        ctx.bus.subscribe(keys.scan, decoder("scan", LaserScan)),
        ctx.bus.subscribe(keys.odometry, decoder("odometry", Odometry)),
        estop_lane(ctx, on_estop=on_estop, on_lane=on_estop_lane),
        ctx.bus.watch_liveliness(keys.liveliness_all, on_liveliness),
    ):
        # The latest accepted proposal's stall flag, for the state (a cell: send is a closure).
        stalled = [False]

        def send(command: Command) -> None:
            nonlocal command_seq, state_seq, last_state_ns
            if command.state == State.RUNNING and command.source_seq is not None:
                answers = scan_seq_of.get(command.source_seq, -1)
            elif command.state == State.WAITING:
                answers = -1
            else:
                answers = last_scan_seq
            twist = Twist(
                seq=command_seq,
                stamp_ns=clock.wall_ns(),
                frame_id=command.frame_id,
                linear_mps=(command.velocity_mps[0], command.velocity_mps[1], 0.0),
                angular_radps=(0.0, 0.0, command.angular_radps),
                source_seq=command.source_seq if command.source_seq is not None else -1,
                scan_seq=answers,
                braking=command.braking,
                reason="" if command.state == State.RUNNING else command.reason,
            )
            ctx.publish(cmd_pub, sealer.seal(encode(twist)))
            command_seq += 1
            now_ns = clock.now_ns()
            if command.changed:
                if command.state in (State.BRAKING, State.STOPPED, State.ESTOP):
                    logger.warning(
                        "stop: state %s, cause %s, wall %d ns, monotonic %d ns, output %s",
                        command.state,
                        command.reason,
                        clock.wall_ns(),
                        now_ns,
                        command.velocity_mps,
                    )
                    ctx.counters.fault(command.reason)
                else:
                    logger.info("state %s (%s)", command.state, command.reason)
            if command.changed or now_ns - last_state_ns >= STATE_PERIOD_S * NS_PER_S:
                counters = supervisor.counters
                state = SupervisorState(
                    seq=state_seq,
                    stamp_ns=clock.wall_ns(),
                    state=cast(SupervisorStateName, command.state),
                    reason=command.reason[:256],
                    since_ns=clock.wall_ns(),
                    num_commands=counters.commands_issued,
                    num_proposals=counters.proposals_accepted,
                    num_rejected=sum(counters.proposals_rejected.values()),
                    num_stale=sum(
                        n
                        for cause, n in counters.faults.items()
                        if "timeout" in cause or "stale" in cause
                    ),
                    num_brakes=sum(counters.faults.values()),
                    stalled=stalled[0],
                )
                ctx.publish(state_pub, encode(state))
                state_seq += 1
                last_state_ns = now_ns

        def envelope_now_ns() -> int | None:
            # Lockstep: the envelope's window runs on simulated time (steps the world has
            # scanned), as the planner plans one step per scan however fast that goes.
            return max(0, last_scan_seq) * step_ns if lockstep else None

        def tick() -> Command:
            return supervisor.tick(now_ns=clock.now_ns(), envelope_now_ns=envelope_now_ns())

        def on_proposal_event(event: _Event) -> None:
            nonlocal proposal_origin
            proposal = event.message
            assert isinstance(proposal, Proposal)
            if event.origin is not None and event.origin != proposal_origin:
                # A new planner session (its epoch checked newer by the envelope): it
                # numbers from 0 again.
                if proposal_origin is not None:
                    logger.info("planner session %s: a new seq baseline", event.origin.epoch)
                    supervisor.forget_proposal_order()
                proposal_origin = event.origin
            verdict = supervisor.on_proposal(
                proposal, now_ns=event.received_ns, wall_ns=event.received_wall_ns
            )
            if verdict.accepted:
                ctx.counters.count_in()
                stalled[0] = proposal.stalled
                scan_seq_of[proposal.seq] = proposal.scan_seq
                while len(scan_seq_of) > _KEPT_SCAN_SEQS:
                    scan_seq_of.popitem(last=False)
                # Answered at once (in lockstep the world waits for it).
                send(tick())
            else:
                # A fault: the next tick brakes. Not answered at once, so a flood of bad
                # proposals cannot make a flood of commands.
                ctx.counters.reject(keys.proposal, ValueError(verdict.reason))

        def on_input_event(event: _Event) -> None:
            nonlocal last_scan_seq
            now_ns, wall_ns = event.received_ns, event.received_wall_ns
            message = event.message
            ctx.counters.count_in()
            if isinstance(message, GridMsg):
                supervisor.on_grid(
                    seq=message.seq, stamp_ns=message.stamp_ns, now_ns=now_ns, wall_ns=wall_ns
                )
            elif isinstance(message, LaserScan):
                last_scan_seq = max(last_scan_seq, message.seq)
                supervisor.on_scan(
                    seq=message.seq, stamp_ns=message.stamp_ns, now_ns=now_ns, wall_ns=wall_ns
                )
            elif isinstance(message, Odometry):
                supervisor.on_odometry(
                    velocity_mps=message.planar_velocity_world_mps(),
                    body_mps=(message.linear_mps[0], message.linear_mps[1]),
                    angular_radps=message.angular_radps[2],
                    now_ns=now_ns,
                )
            elif isinstance(message, EStop):
                before = supervisor.estop_engaged
                supervisor.on_estop(engaged=message.engaged, now_ns=now_ns)
                # A change is logged and answered at once; a burst of the same (a flood of
                # engages) changes nothing: the next tick's command answers it.
                if supervisor.estop_engaged != before:
                    logger.warning(
                        "e-stop %s by %r",
                        "engaged" if message.engaged else "released",
                        message.source,
                    )
                    send(tick())
            elif event.kind == "liveliness":
                if not event.alive:
                    logger.warning("liveliness lost: %s", event.service)
                supervisor.on_liveliness(event.service, alive=event.alive, now_ns=now_ns)

        ctx.ready()
        next_tick_ns = clock.now_ns()
        while not ctx.stop.is_set():
            timeout_s = max(0.0, (next_tick_ns - clock.now_ns()) / NS_PER_S)
            event = events.get(timeout_s=timeout_s)
            if event is not None and event.kind == "proposal":
                on_proposal_event(event)
            elif event is not None:
                on_input_event(event)
            # Due ticks go out between events too: a flood cannot starve the commands.
            if clock.now_ns() >= next_tick_ns:
                send(tick())
                next_tick_ns += period_ns
                if next_tick_ns < clock.now_ns():  # overrun: skip missed ticks, keep the phase
                    missed = (clock.now_ns() - next_tick_ns) // period_ns + 1
                    next_tick_ns += missed * period_ns
                    logger.debug("command loop overran by %d ticks", missed)
        if events.dropped_data or events.dropped_priority:
            logger.warning(
                "inbox full: dropped %d data and %d e-stop/liveliness events (oldest first)",
                events.dropped_data,
                events.dropped_priority,
            )


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument(
        "--command-key-file",
        type=Path,
        required=True,
        help="hex key shared with the robot (simulator); commands are signed with it",
    )
    parser.add_argument(
        "--require",
        action="append",
        metavar="SERVICE",
        help="a service whose liveliness is required (repeatable; overrides the config)",
    )
    parser.add_argument("--step-s", type=float, help="override the planner's step (tau)")
    parser.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="lockstep: the acceleration envelope's window runs on simulated time (scan "
        "steps), as the world waits for each command (default realtime: the monotonic clock)",
    )

    def prepare(args: argparse.Namespace) -> tuple[SupervisorConfig, bytes]:
        overrides: dict[str, object] = {"step_s": args.step_s}
        if args.require:
            overrides["required_services"] = list(args.require)
        config = load_config_file(SupervisorConfig, args.config, overrides=overrides)
        return config, load_key(args.command_key_file)

    def body(ctx: ServiceContext, prepared: tuple[SupervisorConfig, bytes]) -> None:
        config, key = prepared
        supervise(ctx, config=config, key=key, lockstep=ctx.args.clock == "lockstep")

    return run_service(SERVICE, parser=parser, argv=argv, prepare=prepare, body=body)
