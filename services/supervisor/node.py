"""The supervisor as a service: the only publisher of velocity commands to the robot.

Callbacks (Zenoh's thread) decode and queue events (:class:`_Intake`); one
loop owns the pure core and feeds it the events, and :class:`_Outbox` sends
each signed command and publishes the state at each change (and every
second), logging every stop with its cause and timestamps. On a sealed bus
the e-stop comes in on a session of its own (:func:`estop_lane`), so that no
flood on the data keys holds it back behind their signature checks.

Two clocks, one core (:class:`services.supervisor.supervisor.Supervisor`):

* realtime (:class:`_Realtime`): the monotonic and wall clocks; a command
  after each accepted proposal and at ``command_rate_hz`` (a
  :class:`shared.clock.Pacer`), the watchdogs on wall time;
* lockstep (:class:`_Lockstep`): simulated time, through
  :class:`services.supervisor.lockstep.LockstepSupervisor`, the class the
  one-process loop (``pvonav run``) uses too: one command per simulator step,
  no periodic tick, so a starved CPU changes nothing the robot does.

A command's ``scan_seq`` says which simulator step it answers: the
forwarded proposal's while running, the latest scan's while braking (a
braking command answers the step at hand), ``-1`` while waiting.

A required service that publishes its final stats (it is stopping) and then
drops its liveliness token has shut down: the supervisor brakes, as for a
lost service, but counts no fault (``shutdown:<service>``).
"""

from __future__ import annotations

import argparse
import logging
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import cast

from services.supervisor.config import SupervisorConfig
from services.supervisor.intake import Event, Intake, estop_lane
from services.supervisor.lockstep import Answer, LockstepSupervisor, Taken
from services.supervisor.supervisor import (
    Command,
    State,
    Supervisor,
    SupervisorCounters,
    Verdict,
)
from shared.auth import load_key
from shared.bus import Publisher
from shared.clock import NS_PER_S, Clock, Pacer
from shared.command_gate import CommandSealer
from shared.config import ConfigError, load_config_file
from shared.envelope import Origin
from shared.messages import (
    EStop,
    GridMsg,
    LaserScan,
    Odometry,
    Proposal,
    SupervisorState,
    SupervisorStateName,
    Twist,
    encode,
)
from shared.service import ServiceContext, common_parser, run_service

__all__ = ["main"]

logger = logging.getLogger(__name__)

SERVICE = "supervisor"
STATE_PERIOD_S = 1.0
STATE_PERIOD_NS = round(STATE_PERIOD_S * NS_PER_S)
_KEPT_SCAN_SEQS = 256


class _Outbox:
    """Sends the commands (sealed, real-time priority) and the state."""

    def __init__(
        self,
        ctx: ServiceContext,
        *,
        sealer: CommandSealer,
        cmd_pub: Publisher,
        state_pub: Publisher,
    ) -> None:
        self._ctx = ctx
        self._clock: Clock = ctx.clock
        self._sealer = sealer
        self._cmd_pub = cmd_pub
        self._state_pub = state_pub
        self._command_seq = 0
        self._state_seq = 0
        self._last_state_ns: int | None = None
        self._last_command: Command | None = None
        self._state: str | None = None
        self._since_wall_ns = 0  # when the state was entered
        self.stalled = False  # the latest accepted proposal's stall flag

    def send(self, command: Command, *, answers: int, counters: SupervisorCounters) -> None:
        self._last_command = command
        self.report_faults(counters)
        clock = self._clock
        wall_ns = clock.wall_ns()
        twist = Twist(
            seq=self._command_seq,
            stamp_ns=wall_ns,
            frame_id=command.frame_id,
            linear_mps=(command.velocity_mps[0], command.velocity_mps[1], 0.0),
            angular_radps=(0.0, 0.0, command.angular_radps),
            source_seq=command.source_seq if command.source_seq is not None else -1,
            scan_seq=answers,
            braking=command.braking,
            reason="" if command.state == State.RUNNING else command.reason,
        )
        self._ctx.publish(self._cmd_pub, self._sealer.seal(encode(twist)))
        self._command_seq += 1
        now_ns = clock.now_ns()
        if command.state != self._state:
            self._state = command.state
            self._since_wall_ns = wall_ns
        if command.changed:
            self._log(command, wall_ns=wall_ns, now_ns=now_ns)
        due = self._last_state_ns is None or now_ns - self._last_state_ns >= STATE_PERIOD_NS
        if command.changed or due:
            self._publish_state(command, counters, wall_ns=wall_ns)
            self._last_state_ns = now_ns

    def report_faults(self, counters: SupervisorCounters) -> None:
        """The service's fault count is the core's (a stop it learns was a shutdown is none):
        synced with each command, and when a stop is relabelled."""
        self._ctx.counters.set_faults(sum(counters.faults.values()), counters.last_fault)

    def state_due(self, core: Supervisor) -> None:
        """Publish the state (and sync the fault count) again if a period has passed since
        the last (lockstep, where commands go only when the world steps: tools waiting on
        the state still hear it). Cheap when not due: the counters are read only then."""
        now_ns = self._clock.now_ns()
        if self._last_command is None or self._last_state_ns is None:
            return
        if now_ns - self._last_state_ns >= STATE_PERIOD_NS:
            counters = core.counters
            self.report_faults(counters)
            self._publish_state(self._last_command, counters, wall_ns=self._clock.wall_ns())
            self._last_state_ns = now_ns

    def _log(self, command: Command, *, wall_ns: int, now_ns: int) -> None:
        if command.state in (State.BRAKING, State.STOPPED, State.ESTOP):
            logger.warning(
                "stop: state %s, cause %s, wall %d ns, monotonic %d ns, output %s",
                command.state,
                command.reason,
                wall_ns,
                now_ns,
                command.velocity_mps,
            )
        else:
            logger.info("state %s (%s)", command.state, command.reason)

    def _publish_state(
        self, command: Command, counters: SupervisorCounters, *, wall_ns: int
    ) -> None:
        state = SupervisorState(
            seq=self._state_seq,
            stamp_ns=wall_ns,
            state=cast(SupervisorStateName, command.state),
            reason=command.reason[:256],
            since_ns=self._since_wall_ns,
            num_commands=counters.commands_issued,
            num_proposals=counters.proposals_accepted,
            num_rejected=sum(counters.proposals_rejected.values()),
            num_stale=sum(
                n for cause, n in counters.faults.items() if "timeout" in cause or "stale" in cause
            ),
            num_brakes=counters.brakes,
            stalled=self.stalled,
        )
        self._ctx.publish(self._state_pub, encode(state))
        self._state_seq += 1


class _Loop:
    """What both clocks share: the planner's sessions and the refusal count."""

    def __init__(self, ctx: ServiceContext, outbox: _Outbox) -> None:
        self._ctx = ctx
        self.outbox = outbox
        self._proposal_origin: Origin | None = None

    def new_planner_session(self, origin: Origin | None) -> bool:
        """A new planner session (its epoch checked newer by the envelope): it numbers
        from 0 again, so the core forgets the proposals' order."""
        if origin is None or origin == self._proposal_origin:
            return False
        known = self._proposal_origin is not None
        self._proposal_origin = origin
        if known:
            logger.info("planner session %s: a new seq baseline", origin.epoch)
        return known

    def judged(self, verdict: Verdict, proposal: Proposal) -> None:
        if verdict.accepted:
            self._ctx.counters.count_in()
            self.outbox.stalled = proposal.stalled
        else:
            self._ctx.counters.reject(self._ctx.keys.proposal, ValueError(verdict.reason))

    @staticmethod
    def estop_logged(message: EStop) -> None:
        logger.warning(
            "e-stop %s by %r", "engaged" if message.engaged else "released", message.source
        )


class _Realtime(_Loop):
    """The wall clock: a command after each accepted proposal and at ``command_rate_hz``."""

    def __init__(self, ctx: ServiceContext, outbox: _Outbox, *, config: SupervisorConfig) -> None:
        super().__init__(ctx, outbox)
        self.core = Supervisor(config, now_ns=ctx.clock.now_ns())
        self._scan_seq_of: OrderedDict[int, int] = OrderedDict()  # proposal seq -> scan seq
        self._last_scan_seq = -1

    def tick(self) -> None:
        command = self.core.tick(now_ns=self._ctx.clock.now_ns())
        if command.state == State.RUNNING and command.source_seq is not None:
            answers = self._scan_seq_of.get(command.source_seq, -1)
        elif command.state == State.WAITING:
            answers = -1
        else:
            answers = self._last_scan_seq
        self.outbox.send(command, answers=answers, counters=self.core.counters)

    def handle(self, event: Event) -> None:
        core, now_ns, wall_ns = self.core, event.received_ns, event.received_wall_ns
        message = event.message
        if isinstance(message, Proposal):
            if self.new_planner_session(event.origin):
                core.forget_proposal_order()
            verdict = core.on_proposal(message, now_ns=now_ns, wall_ns=wall_ns)
            self.judged(verdict, message)
            if verdict.accepted:
                self._scan_seq_of[message.seq] = message.scan_seq
                while len(self._scan_seq_of) > _KEPT_SCAN_SEQS:
                    self._scan_seq_of.popitem(last=False)
                self.tick()  # answered at once (in lockstep the world waits for it)
            # A refused one is a fault the next tick brakes for: not answered at once,
            # so a flood of bad proposals cannot make a flood of commands.
            return
        if event.kind not in ("liveliness", "leaving"):
            self._ctx.counters.count_in()
        if isinstance(message, GridMsg):
            core.on_grid(seq=message.seq, stamp_ns=message.stamp_ns, now_ns=now_ns, wall_ns=wall_ns)
        elif isinstance(message, LaserScan):
            self._last_scan_seq = max(self._last_scan_seq, message.seq)
            core.on_scan(seq=message.seq, stamp_ns=message.stamp_ns, now_ns=now_ns, wall_ns=wall_ns)
        elif isinstance(message, Odometry):
            core.on_odometry(
                velocity_mps=message.planar_velocity_world_mps(),
                body_mps=(message.linear_mps[0], message.linear_mps[1]),
                angular_radps=message.angular_radps[2],
                now_ns=now_ns,
            )
        elif isinstance(message, EStop):
            before = core.estop_engaged
            core.on_estop(engaged=message.engaged, now_ns=now_ns)
            # A change is logged and answered at once; a burst of the same (a flood of
            # engages) changes nothing: the next tick's command answers it.
            if core.estop_engaged != before:
                self.estop_logged(message)
                self.tick()
        elif event.kind == "liveliness":
            if not event.alive:
                logger.warning("liveliness lost: %s", event.service)
            core.on_liveliness(event.service, alive=event.alive, now_ns=now_ns)
        elif event.kind == "leaving":
            logger.info("%s is stopping", event.service)
            core.on_leaving(event.service, now_ns=now_ns)
            self.outbox.report_faults(core.counters)  # a stop relabelled


class _Lockstep(_Loop):
    """Simulated time (:class:`LockstepSupervisor`): one command answers each step."""

    def __init__(self, ctx: ServiceContext, outbox: _Outbox, *, config: SupervisorConfig) -> None:
        super().__init__(ctx, outbox)
        self.lockstep = LockstepSupervisor(config, step_s=config.step_s)

    def _send(self, answer: Answer | None) -> None:
        if answer is not None:
            self.outbox.send(
                answer.command, answers=answer.scan_seq, counters=self.lockstep.core.counters
            )

    def handle(self, event: Event) -> None:
        lockstep, message = self.lockstep, event.message
        if isinstance(message, Proposal):
            if self.new_planner_session(event.origin):
                lockstep.forget_proposal_order()
            taken = lockstep.on_proposal(message, scan_seq=message.scan_seq)
            if taken is not None:
                self._judged_and_sent(taken)
            return
        if event.kind not in ("liveliness", "leaving"):
            self._ctx.counters.count_in()
        if isinstance(message, GridMsg):
            lockstep.on_grid(seq=message.seq, scan_seq=message.scan_seq)
        elif isinstance(message, LaserScan):
            for taken in lockstep.on_scan(message.seq):
                self._judged_and_sent(taken)
        elif isinstance(message, Odometry):
            lockstep.on_odometry(
                velocity_mps=message.planar_velocity_world_mps(),
                body_mps=(message.linear_mps[0], message.linear_mps[1]),
                angular_radps=message.angular_radps[2],
            )
        elif isinstance(message, EStop):
            answer = lockstep.on_estop(engaged=message.engaged)
            if answer is not None:
                self.estop_logged(message)
            self._send(answer)
        elif event.kind == "liveliness":
            if not event.alive:
                logger.warning("liveliness lost: %s", event.service)
            self._send(lockstep.on_liveliness(event.service, alive=event.alive))
        elif event.kind == "leaving":
            logger.info("%s is stopping", event.service)
            lockstep.on_leaving(event.service)
            self.outbox.report_faults(lockstep.core.counters)  # a stop relabelled

    def _judged_and_sent(self, taken: Taken) -> None:
        assert isinstance(taken.proposal, Proposal)
        self.judged(taken.verdict, taken.proposal)
        self._send(taken.answer)


def supervise(
    ctx: ServiceContext, *, config: SupervisorConfig, key: bytes, lockstep: bool = False
) -> None:
    """The supervisor's loop (see the module doc)."""
    intake = Intake(ctx, config=config, key=key)
    keys = ctx.keys
    with (
        # In lockstep the world waits for each step's command: never lose one.
        ctx.bus.publisher(keys.cmd_vel, urgent=True, block_when_congested=lockstep) as cmd_pub,
        ctx.bus.publisher(keys.supervisor_state) as state_pub,
        ctx.bus.subscribe(keys.proposal, intake.decoder("proposal", Proposal)),
        ctx.bus.subscribe(keys.grid, intake.decoder("grid", GridMsg)),
        ctx.bus.subscribe(keys.scan, intake.decoder("scan", LaserScan)),
        ctx.bus.subscribe(keys.odometry, intake.decoder("odometry", Odometry)),
        ctx.bus.subscribe(keys.stats_all, intake.on_stats),
        estop_lane(ctx, on_estop=intake.on_estop, on_lane=intake.on_estop_lane),
        ctx.bus.watch_liveliness(keys.liveliness_all, intake.on_liveliness),
    ):
        outbox = _Outbox(
            ctx,
            sealer=CommandSealer(key, key_expr=keys.cmd_vel),  # one epoch per process
            cmd_pub=cmd_pub,
            state_pub=state_pub,
        )
        events = intake.events
        ctx.ready()
        if lockstep:
            stepped = _Lockstep(ctx, outbox, config=config)
            while not ctx.stop.is_set():
                event = events.get(timeout_s=0.1)
                if event is not None:
                    stepped.handle(event)
                outbox.state_due(stepped.lockstep.core)
        else:
            timed = _Realtime(ctx, outbox, config=config)
            pacer = Pacer(config.command_period_s, clock=ctx.clock)
            while not ctx.stop.is_set():
                wait_ns = pacer.next_deadline_ns - ctx.clock.now_ns()
                event = events.get(timeout_s=max(0.0, wait_ns / NS_PER_S))
                if event is not None:
                    timed.handle(event)
                # Due ticks go out between events too: a flood cannot starve the commands.
                if pacer.poll():
                    if pacer.last_overrun is not None and pacer.last_overrun.missed_ticks:
                        logger.debug(
                            "command loop overran by %d ticks", pacer.last_overrun.missed_ticks
                        )
                    timed.tick()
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
        help="lockstep: simulated time (the scans' steps) for the watchdogs, stamps, ramps "
        "and the acceleration window, one command per step, as the world waits for each "
        "(default realtime: the monotonic and wall clocks, commands at command_rate_hz)",
    )

    def prepare(args: argparse.Namespace) -> tuple[SupervisorConfig, bytes]:
        overrides: dict[str, object] = {"step_s": args.step_s}
        if args.require:
            overrides["required_services"] = list(args.require)
        config = load_config_file(SupervisorConfig, args.config, overrides=overrides)
        if args.clock == "lockstep" and not config.step_s > 0:
            raise ConfigError("--clock lockstep needs the simulator's step: --step-s or step_s")
        return config, load_key(args.command_key_file)

    def body(ctx: ServiceContext, prepared: tuple[SupervisorConfig, bytes]) -> None:
        config, key = prepared
        supervise(ctx, config=config, key=key, lockstep=ctx.args.clock == "lockstep")

    return run_service(SERVICE, parser=parser, argv=argv, prepare=prepare, body=body)
