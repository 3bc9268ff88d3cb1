"""The supervisor's pure core: a fail-closed state machine over proposals and input freshness.

One module: the states, the faults that move between them, the recovery rule and the
braking ramp are one transition table; split, a transition would be read across files.
The node (bus, clock), the lockstep adapter and the config live apart.

No bus, no clock, no logging: every call carries the time (``now_ns``, the
monotonic clock, for intervals and watchdogs; ``wall_ns``, the wall clock,
only to compare against message stamps made in other processes). The node
feeds it messages and calls ``tick`` at ``command_rate_hz`` (and after each
accepted proposal), sends the returned ``Command``, and logs when
``Command.changed`` is set.

States (``State``):

* ``waiting``: fail-closed start, zero velocity until every input has been
  seen: a valid proposal, a grid, a scan, and the liveliness of every
  required service. Then ``running``.
* ``running``: forwarding the latest accepted proposal's velocity.
* ``braking``: a fault; the output goes towards zero by at most
  ``accel_max * dt`` per axis per tick (never a jump, never an increase),
  then ``stopped``.
* ``stopped``: a fault, output zero.
* ``estop``: latched by ``on_estop(engaged=True)``; brakes like ``braking``
  and holds zero until ``on_estop(engaged=False)``, which leads to
  ``braking``/``stopped``: release alone never resumes motion.

Faults (``Cause``; each is the ``reason`` it gives, and a ``faults`` counter):
e-stop, a required service's liveliness lost, the latest accepted proposal
older than ``proposal_timeout_s`` (monotonic, since arrival), grid or scan
older than its timeout, a proposal the planner marked ``braking`` (no safe
velocity), and every rejected proposal. A fault in ``waiting`` goes straight
to ``stopped`` (the output is already zero) and then needs the recovery
below, like any other. A required service that said it stops (``on_leaving``:
its final stats) and then goes is a clean shutdown: the supervisor brakes
for ``shutdown:<service>`` as for a lost one, but counts no fault and no brake.

Recovery: back to ``running`` only when no fault condition holds and the
last ``resume_after_valid`` proposals were accepted, fresh, not braking,
and all arrived while every input had been seen and no fault condition
held; any fault (a rejection included) restarts the count.

Choices the design had to make, and why:

* The acceleration envelope of a proposal is checked only in ``running``
  once the output has reached the proposals (the supervisor forwards them
  exactly), against the last commanded velocity, over the time since the
  proposal now commanded arrived (the previous one, when the node ticks after
  each accepted proposal), not since the last tick: the planner changes
  its velocity once per planner step (e.g. 0.2 s), while ticks repeat the
  command at 20 Hz, so the tick interval would reject every legitimate
  change. In steady running this is exactly "the time the commanded velocity
  has been held". ``envelope_tolerance`` only absorbs rounding: without a
  planner step (``step_s == 0``) a planner at full acceleration whose
  proposal arrives early (delivery jitter) is refused, so a deployment gives
  the supervisor's ``accel_max_mps2`` a margin over the planner's; with one,
  that time is at least ``step_s`` and the window below bounds the output.
* The output is bounded over time, not per proposal: over any window of
  ``W = step_s`` (the planner's step) each axis of the forwarded output (x,
  y, turn rate) changes by at most ``accel_max * W``, however fast proposals
  come (a ramp step of one planner step per proposal let a 100 Hz producer
  through at 20 times that). ``tick`` keeps the outputs of the last ``W``
  (change points, and the one in effect when the window opens) and clamps
  each axis of the new output into ``[max - C, min + C]`` over them,
  ``C = accel_max * W``: the interval always holds the current output, so
  holding is always allowed. While running, the ramp towards the latest
  proposal may take a whole step (``accel_max * max(dt, step_s)``) at every
  tick and the window is what bounds it: a planner at ``1 / step_s``
  changing by up to ``C`` per proposal is forwarded exactly when it arrives;
  a faster producer gets what the window leaves (a staircase of ``C`` per
  ``W``), an output cut short goes on ramping at the following ticks until
  it reaches the latest proposal, and a step that arrives a little early
  (delivery jitter) is forwarded at the first tick the window allows it.
  ``envelope_tolerance`` absorbs rounding at the interval's ends.
  The window's clock is ``tick(envelope_now_ns=...)``: left out, ``now_ns``
  (realtime, monotonic); in lockstep the node passes simulated time (the
  latest scan's seq times the step), because there steps take less wall
  time than ``step_s`` and a planner at one proposal per step must not be
  throttled. It is kept monotonic: a regression holds the window still
  (fail-safe) until that time is passed again. With ``step_s == 0`` there is
  no window: the ramp moves by ``accel_max * dt`` of the tick interval and
  forwarded proposals are held to the time since the commanded one arrived,
  both bounds over time already.
* The window bounds what is forwarded (``running``). The supervisor's own
  brake ramps (``braking``, ``estop``) are not clamped by it: they go towards
  zero by ``accel_max * dt`` of monotonic time per tick, which the window
  would bind after a planner's step towards zero within ``W``, and in
  lockstep whenever the simulation (so the window's time) stalls, e.g. when
  the scans stop: braking must never wait. Their outputs still enter the
  window, so running again after a fault starts from them. At start, the
  ramp from the measured velocity (below) restarts the window there: the
  robot's real velocity, not the zeros commanded while waiting.
* Outside ``running`` the supervisor is not forwarding, so it does not
  reject a proposal for its acceleration (the planner's velocity window
  follows the decelerating robot and would be refused for it, resetting
  recovery forever). Instead, on entering ``running`` (after a fault and at
  start) the output is **clamped**: it ramps from where it is towards the
  latest proposal by at most ``accel_max * dt`` per axis per tick (proposals
  arriving meanwhile only move the target), and forwards proposals exactly
  once it has reached one.
* A proposal marked ``braking`` is accepted (a sane planner that found no
  safe velocity) but is a fault; its velocity (the paper's emergency brake)
  is ignored in favour of the supervisor's own ramp, and is not checked
  against the envelope.
* Sequence numbers must increase over accepted proposals; when the planner's
  liveliness comes back after a loss the baseline is forgotten (a restarted
  planner counts from 0 again), the stamp-age check still refusing replays.
* Grid and scan age is measured, not guessed: their age at arrival by stamp
  (wall clock, clamped at zero) plus monotonic time since; the freshest one
  seen counts, so a replayed old message cannot extend the deadline.
* ``reason`` is the most recent fault while it still holds, else the
  highest-priority fault still holding (order of ``Cause`` below), else the
  most recent fault: stable strings, so ``changed`` marks real transitions.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

from services.supervisor.config import SupervisorConfig

__all__ = [
    "ACCEPTED",
    "REASON_RUNNING",
    "Cause",
    "Command",
    "ProposalLike",
    "State",
    "Supervisor",
    "SupervisorCounters",
    "Verdict",
    "is_shutdown",
    "liveliness_lost",
    "shut_down",
]

NS_PER_S = 1_000_000_000

ACCEPTED = "accepted"
"""``Verdict.reason`` of an accepted proposal that can be forwarded."""

REASON_RUNNING = "forwarding"
"""``reason`` while ``running``."""


class State(StrEnum):
    WAITING = "waiting"
    RUNNING = "running"
    BRAKING = "braking"
    STOPPED = "stopped"
    ESTOP = "estop"


class Cause(StrEnum):
    """Why the supervisor brakes; in priority order for ``reason`` (see the module doc)."""

    ESTOP = "estop"
    LIVELINESS_LOST = "liveliness_lost"  # reported as "liveliness_lost:<service>"
    SHUTDOWN = "shutdown"  # reported as "shutdown:<service>": it said it stops; not a fault
    PROPOSAL_TIMEOUT = "proposal_timeout"
    GRID_STALE = "grid_stale"
    SCAN_STALE = "scan_stale"
    NO_SAFE_VELOCITY = "no_safe_velocity"
    SEQ_REPEATED = "invalid_proposal:seq_repeated"
    SEQ_REGRESSED = "invalid_proposal:seq_regressed"
    STAMP_TOO_OLD = "invalid_proposal:stamp_too_old"
    STAMP_FROM_FUTURE = "invalid_proposal:stamp_from_future"
    INPUT_TOO_OLD = "invalid_proposal:input_too_old"
    NON_FINITE = "invalid_proposal:non_finite"
    VELOCITY_BOUNDS = "invalid_proposal:velocity_bounds"
    ACCELERATION = "invalid_proposal:acceleration"
    FRAME_CHANGED = "invalid_proposal:frame_changed"


def liveliness_lost(service: str) -> str:
    """The fault cause for a required service whose liveliness was lost."""
    return f"{Cause.LIVELINESS_LOST}:{service}"


def shut_down(service: str) -> str:
    """The cause for a required service gone after saying it stops (its final stats):
    the supervisor brakes as for a lost one, but a shutdown is not a fault."""
    return f"{Cause.SHUTDOWN}:{service}"


def is_shutdown(cause: str) -> bool:
    """Whether ``cause`` is a clean shutdown (:func:`shut_down`), not a fault."""
    return cause.startswith(f"{Cause.SHUTDOWN}:")


class ProposalLike(Protocol):
    """The fields of ``shared.messages.Proposal`` the supervisor reads."""

    @property
    def seq(self) -> int: ...
    @property
    def stamp_ns(self) -> int: ...
    @property
    def scan_stamp_ns(self) -> int: ...
    @property
    def velocity_mps(self) -> tuple[float, float]: ...
    @property
    def braking(self) -> bool: ...
    @property
    def frame_id(self) -> str: ...
    @property
    def angular_radps(self) -> float: ...


@dataclass(frozen=True, slots=True, kw_only=True)
class Verdict:
    """What ``on_proposal`` made of a proposal.

    Attributes:
        accepted: the proposal passed every check (it may still be a fault:
            ``reason == Cause.NO_SAFE_VELOCITY``).
        reason: ``ACCEPTED``, ``Cause.NO_SAFE_VELOCITY``, or the rejection cause.
        seq: the proposal's ``seq``.
    """

    accepted: bool
    reason: str
    seq: int


@dataclass(frozen=True, slots=True, kw_only=True)
class Command:
    """The velocity to send now.

    Attributes:
        velocity_mps: ``(x, y)`` linear velocity command in ``frame_id``.
        angular_radps: turn rate (differential drive; 0 for a holonomic robot).
        frame_id: the proposals' frame: ``"odom"`` (holonomic) or ``"base_link"``.
        braking: the velocity is the supervisor's own (stop ramp or hold),
            not a forwarded proposal: true in every state but ``running``.
        state: the ``State`` after this tick.
        reason: why (``REASON_RUNNING``, what ``waiting`` still waits for, or a fault cause).
        source_seq: ``seq`` of the proposal the velocity comes from; None
            unless ``running``.
        changed: state or reason differs from the previous tick's (true on
            the first): publish the state and log the transition now.
    """

    velocity_mps: tuple[float, float]
    braking: bool
    state: str
    reason: str
    source_seq: int | None
    changed: bool
    angular_radps: float = 0.0
    frame_id: str = "odom"


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorCounters:
    """A snapshot of the counters.

    Attributes:
        proposals_accepted: proposals that passed every check (no-safe-velocity ones included).
        proposals_rejected: rejections by cause.
        faults: fault events by cause (a condition counts once per onset; a
            clean shutdown is none).
        commands_issued: ``tick`` calls.
        brakes: times the supervisor left ``running`` for a fault or the e-stop.
        last_fault: the most recent fault's cause ("" for none).
    """

    proposals_accepted: int
    proposals_rejected: Mapping[str, int]
    faults: Mapping[str, int]
    commands_issued: int
    brakes: int = 0
    last_fault: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class _Accepted:
    seq: int
    velocity_mps: tuple[float, float]
    braking: bool
    arrival_ns: int
    angular_radps: float = 0.0


def _step_toward(
    current: tuple[float, float],
    target: tuple[float, float],
    *,
    max_step: tuple[float, float],
    tolerance: float,
) -> tuple[float, float]:
    """Move each axis towards ``target`` by at most ``max_step``; lands exactly on it when near.

    Within ``tolerance`` (relative) of one step it snaps onto the target, so that
    rounding (0.3 - 6 * 0.05 != 0) never leaves a 1e-17 residue for an extra tick.
    """
    out = []
    for cur, tgt, step in zip(current, target, max_step, strict=True):
        delta = tgt - cur
        near = abs(delta) <= step * (1.0 + tolerance)
        out.append(tgt if near else cur + math.copysign(step, delta))
    return out[0], out[1]


def _step_scalar(current: float, target: float, *, max_step: float, tolerance: float) -> float:
    """:func:`_step_toward` for one value (the turn rate)."""
    delta = target - current
    if abs(delta) <= max_step * (1.0 + tolerance):
        return target
    return current + math.copysign(max_step, delta)


class Supervisor:
    """Decides, at every tick, the velocity the robot gets (see the module doc)."""

    def __init__(self, config: SupervisorConfig, *, now_ns: int) -> None:
        self._config = config
        self._proposal_timeout_ns = round(config.proposal_timeout_s * NS_PER_S)
        self._grid_timeout_ns = round(config.grid_timeout_s * NS_PER_S)
        self._scan_timeout_ns = round(config.scan_timeout_s * NS_PER_S)
        self._max_stamp_age_ns = round(config.max_stamp_age_s * NS_PER_S)

        self._state = State.WAITING
        self._output_mps: tuple[float, float] = (0.0, 0.0)
        self._output_radps = 0.0
        # The frame of the accepted proposals (and so of the output); the first sets it.
        self._frame_id = "odom"
        self._output_since_ns = now_ns  # arrival of the proposal the output forwards
        self._last_tick_ns = now_ns
        self._ramping = False  # running, but still clamping towards the proposal
        self._cause: str | None = None  # the most recent fault
        self._valid_streak = 0
        # When the recovery count last restarted: a proposal that arrived before it (still
        # queued behind an e-stop's release, say) does not count towards recovery.
        self._streak_since_ns = now_ns
        self._active: tuple[str, ...] = ()  # fault conditions holding at the last check
        self._emitted: tuple[str, str] | None = None  # (state, reason) of the last tick

        self._last_seq: int | None = None
        self._latest: _Accepted | None = None
        self._grid_deadline_ns: int | None = None
        self._scan_deadline_ns: int | None = None
        self._last_grid_seq: int | None = None
        self._last_scan_seq: int | None = None
        self._liveliness: dict[str, bool] = {}  # services seen alive at least once
        self._leaving: set[str] = set()  # said they stop (final stats), not back since
        # A loss counted as a fault, until the service is back: whether it counted a brake.
        self._lost: dict[str, bool] = {}
        self._estop_engaged = False
        self._measured_mps: tuple[float, float] | None = None  # odometry, for the start ramp
        self._measured_body: tuple[float, float, float] | None = None  # (x, y) body, omega
        # The acceleration window (see the module doc): change points of the output as
        # (envelope time, x, y, turn), oldest first; the first may predate the window
        # (the output in effect when it opens). The last is always the current output.
        self._window_ns = round(config.step_s * NS_PER_S)
        self._window: deque[tuple[int, float, float, float]] = deque()
        self._envelope_ns: int | None = None  # the latest envelope time (kept monotonic)

        self._accepted = 0
        self._rejected: Counter[str] = Counter()
        self._faults: Counter[str] = Counter()
        self._commands = 0
        self._brakes = 0
        self._last_fault = ""

    # --- inputs ------------------------------------------------------------

    def on_proposal(self, proposal: ProposalLike, *, now_ns: int, wall_ns: int) -> Verdict:
        """Validate a proposal; an invalid one is a fault (braking from the next tick)."""
        self._refresh(now_ns)
        rejection = self._check(proposal, now_ns=now_ns, wall_ns=wall_ns)
        if rejection is not None:
            self._rejected[rejection] += 1
            self._fault(rejection)
            return Verdict(accepted=False, reason=rejection, seq=proposal.seq)
        self._accepted += 1
        self._last_seq = proposal.seq
        self._frame_id = proposal.frame_id
        vx, vy = proposal.velocity_mps
        self._latest = _Accepted(
            seq=proposal.seq,
            velocity_mps=(float(vx), float(vy)),
            braking=bool(proposal.braking),
            arrival_ns=now_ns,
            angular_radps=float(proposal.angular_radps),
        )
        self._refresh(now_ns)  # this proposal ends a proposal timeout
        if proposal.braking:
            self._fault(Cause.NO_SAFE_VELOCITY)
            return Verdict(accepted=True, reason=Cause.NO_SAFE_VELOCITY, seq=proposal.seq)
        # Only proposals that arrive with every input seen and every fault cleared count
        # towards recovery: N proposals while everything is fine, not N before it was.
        held = self._active or self._missing() or now_ns < self._streak_since_ns
        self._valid_streak = 0 if held else self._valid_streak + 1
        return Verdict(accepted=True, reason=ACCEPTED, seq=proposal.seq)

    def on_grid(self, *, seq: int, stamp_ns: int, now_ns: int, wall_ns: int) -> None:
        """A grid reached the planner's side: its freshness is the planner's input's."""
        deadline_ns = now_ns + self._grid_timeout_ns - max(0, wall_ns - stamp_ns)
        if self._grid_deadline_ns is None or deadline_ns > self._grid_deadline_ns:
            self._grid_deadline_ns = deadline_ns
        self._last_grid_seq = seq
        self._refresh(now_ns)

    def on_scan(self, *, seq: int, stamp_ns: int, now_ns: int, wall_ns: int) -> None:
        """A scan arrived."""
        deadline_ns = now_ns + self._scan_timeout_ns - max(0, wall_ns - stamp_ns)
        if self._scan_deadline_ns is None or deadline_ns > self._scan_deadline_ns:
            self._scan_deadline_ns = deadline_ns
        self._last_scan_seq = seq
        self._refresh(now_ns)

    def forget_proposal_order(self) -> None:
        """A new planner session (a new epoch on a sealed bus): its ``seq`` starts again."""
        self._last_seq = None

    def on_liveliness(self, service: str, *, alive: bool, now_ns: int) -> None:
        """A liveliness token appeared (``alive``) or went away."""
        planner = self._config.planner_service
        if service == planner and alive and self._liveliness.get(service) is False:
            # A new planner instance: its seq starts again.
            self._last_seq = None
        if alive:
            self._leaving.discard(service)
            self._lost.pop(service, None)
        if alive or service in self._liveliness:
            self._liveliness[service] = alive
        self._refresh(now_ns)

    def on_leaving(self, service: str, *, now_ns: int) -> None:
        """``service`` said it is stopping (its final stats): when its liveliness goes,
        the supervisor brakes for ``shutdown:<service>``, which is not a fault.

        The token's loss may arrive first (Zenoh sends declarations at a higher
        priority than data): then the fault it counted is taken back, and the stop,
        already made, is relabelled."""
        self._leaving.add(service)
        counted_brake = self._lost.pop(service, None)
        if counted_brake is not None:
            lost = liveliness_lost(service)
            self._faults[lost] -= 1
            if not self._faults[lost]:
                del self._faults[lost]
            self._brakes -= int(counted_brake)
            if self._last_fault == lost:
                self._last_fault = ""
            if self._cause == lost:
                self._cause = shut_down(service)
            # Relabelled, not a new onset: the next refresh must not count it again.
            self._active = tuple(shut_down(service) if c == lost else c for c in self._active)
        self._refresh(now_ns)

    def on_odometry(
        self,
        *,
        velocity_mps: tuple[float, float],
        now_ns: int,
        body_mps: tuple[float, float] | None = None,
        angular_radps: float = 0.0,
    ) -> None:
        """The robot's measured velocity: where the start ramp begins (not zero when
        the robot starts moving), so the first forwarded command is what the
        planner asked from the velocity the robot really has.

        ``velocity_mps`` is in the odometry frame; ``body_mps`` and ``angular_radps``
        (the twist as odometry reports it) serve body-frame (``base_link``) proposals.
        """
        vx, vy = velocity_mps
        if math.isfinite(vx) and math.isfinite(vy):
            self._measured_mps = (float(vx), float(vy))
        if body_mps is not None and all(map(math.isfinite, (*body_mps, angular_radps))):
            self._measured_body = (float(body_mps[0]), float(body_mps[1]), float(angular_radps))
        self._refresh(now_ns)

    def _measured(self) -> tuple[tuple[float, float], float] | None:
        """The measured velocity in the proposals' frame: ``((x, y), omega)``, or None."""
        if self._frame_id == "base_link":
            if self._measured_body is None:
                return None
            x, y, w = self._measured_body
            return (x, y), w
        return None if self._measured_mps is None else (self._measured_mps, 0.0)

    def on_estop(self, *, engaged: bool, now_ns: int) -> None:
        """Engage latches the e-stop; only an explicit release clears it."""
        if engaged == self._estop_engaged:
            self._refresh(now_ns)
            return
        self._estop_engaged = engaged
        if not engaged:
            self._state = State.BRAKING if self._moving() else State.STOPPED
            self._valid_streak = 0
            self._streak_since_ns = max(self._streak_since_ns, now_ns)
        self._refresh(now_ns)

    # --- output ------------------------------------------------------------

    def tick(self, *, now_ns: int, envelope_now_ns: int | None = None) -> Command:
        """The command to send now; advances the ramps by the time since the last tick.

        ``envelope_now_ns`` is the time of the acceleration window (see the module
        doc): None for ``now_ns`` (realtime); the simulated time in lockstep.
        """
        self._refresh(now_ns)
        dt_s = max(0, now_ns - self._last_tick_ns) / NS_PER_S
        self._last_tick_ns = max(self._last_tick_ns, now_ns)
        tol = self._config.envelope_tolerance
        envelope_ns = self._envelope_time(now_ns if envelope_now_ns is None else envelope_now_ns)

        if self._state is State.WAITING and not self._missing():
            self._state = State.RUNNING
            self._ramping = True
            measured = self._measured()
            if measured is not None:
                self._output_mps, self._output_radps = measured
                self._window.clear()  # the window restarts at the robot's real velocity
        elif self._state in (State.BRAKING, State.STOPPED) and self._can_resume():
            self._state = State.RUNNING
            self._ramping = True
        if self._window_ns > 0 and not self._window:
            self._window.append((envelope_ns, *self._output_mps, self._output_radps))

        # Running, the ramp may take a planner step's worth of acceleration at every tick
        # (see SupervisorConfig.step_s): the window clamp below bounds it over time. The
        # brake ramps (and everything without a step) move by the tick interval only.
        ramp_s = max(dt_s, self._config.step_s) if self._state is State.RUNNING else dt_s
        ax, ay = self._config.accel_max_mps2
        max_step = (ax * ramp_s, ay * ramp_s)
        max_turn = self._config.angular_accel_max_radps2 * ramp_s

        source_seq: int | None = None
        if self._state is State.RUNNING:
            assert self._latest is not None  # running needs an accepted proposal
            target = self._latest.velocity_mps
            target_turn = self._latest.angular_radps
            if self._ramping:
                output = _step_toward(self._output_mps, target, max_step=max_step, tolerance=tol)
                turn = _step_scalar(
                    self._output_radps, target_turn, max_step=max_turn, tolerance=tol
                )
            else:
                output, turn = target, target_turn
            self._output_mps, self._output_radps = self._clamp_to_window(
                output, turn, envelope_ns=envelope_ns
            )
            # Cut short by the window: later ticks go on towards the proposal.
            self._ramping = self._output_mps != target or self._output_radps != target_turn
            if not self._ramping:
                self._output_since_ns = self._latest.arrival_ns
            source_seq = self._latest.seq
        else:
            # The supervisor's own brake ramp: never clamped by the window (module doc).
            self._output_mps = _step_toward(
                self._output_mps, (0.0, 0.0), max_step=max_step, tolerance=tol
            )
            self._output_radps = _step_scalar(
                self._output_radps, 0.0, max_step=max_turn, tolerance=tol
            )
            if self._state is State.BRAKING and not self._moving():
                self._state = State.STOPPED
        self._record_output(envelope_ns)

        reason = self.reason
        changed = self._emitted != (self._state, reason)
        self._emitted = (self._state, reason)
        self._commands += 1
        return Command(
            velocity_mps=self._output_mps,
            braking=self._state is not State.RUNNING,
            state=self._state,
            reason=reason,
            source_seq=source_seq,
            changed=changed,
            angular_radps=self._output_radps,
            frame_id=self._frame_id,
        )

    # --- read-only views ---------------------------------------------------

    @property
    def state(self) -> str:
        return self._state

    @property
    def reason(self) -> str:
        """Why the supervisor is in its state (see the module doc)."""
        if self._state is State.RUNNING:
            return REASON_RUNNING
        if self._state is State.WAITING:
            return "waiting for: " + ", ".join(self._missing())
        if self._state is State.ESTOP:
            return Cause.ESTOP
        if self._cause in self._active or not self._active:
            return self._cause or ""
        return self._active[0]

    @property
    def output_mps(self) -> tuple[float, float]:
        """The velocity of the last command."""
        return self._output_mps

    @property
    def estop_engaged(self) -> bool:
        """Whether the e-stop is latched."""
        return self._estop_engaged

    @property
    def output_radps(self) -> float:
        """The turn rate of the last command."""
        return self._output_radps

    def _moving(self) -> bool:
        return self._output_mps != (0.0, 0.0) or self._output_radps != 0.0

    @property
    def valid_streak(self) -> int:
        """Consecutive fresh valid proposals since the last fault."""
        return self._valid_streak

    @property
    def active_faults(self) -> tuple[str, ...]:
        """Fault conditions holding at the last call (priority order)."""
        return self._active

    @property
    def last_grid_seq(self) -> int | None:
        return self._last_grid_seq

    @property
    def last_scan_seq(self) -> int | None:
        return self._last_scan_seq

    @property
    def counters(self) -> SupervisorCounters:
        return SupervisorCounters(
            proposals_accepted=self._accepted,
            proposals_rejected=dict(self._rejected),
            faults=dict(self._faults),
            commands_issued=self._commands,
            brakes=self._brakes,
            last_fault=self._last_fault,
        )

    # --- internals ---------------------------------------------------------

    def _envelope_time(self, envelope_ns: int) -> int:
        """The window's time now, kept monotonic (a regression holds the window still)."""
        if self._envelope_ns is not None:
            envelope_ns = max(envelope_ns, self._envelope_ns)
        self._envelope_ns = envelope_ns
        return envelope_ns

    def _clamp_to_window(
        self, velocity: tuple[float, float], turn: float, *, envelope_ns: int
    ) -> tuple[tuple[float, float], float]:
        """Clamp each axis into ``[max - C, min + C]`` over the outputs of the last ``step_s``.

        ``C = accel_max * step_s``; within ``envelope_tolerance`` of the interval the
        value is kept as is. Should the window's outputs already spread wider than
        that (a brake ramp in it: braking is not clamped), the output may still hold
        or move towards the interval. No window (``step_s == 0``): unchanged.
        """
        if self._window_ns <= 0:
            return velocity, turn
        window = self._window
        opens_ns = envelope_ns - self._window_ns
        while len(window) >= 2 and window[1][0] <= opens_ns:
            window.popleft()  # window[0] stays: the output in effect when the window opens
        cfg = self._config
        step_s = cfg.step_s
        accels = (*cfg.accel_max_mps2, cfg.angular_accel_max_radps2)
        current = (*self._output_mps, self._output_radps)
        out: list[float] = []
        for axis, (value, accel, cur) in enumerate(
            zip((*velocity, turn), accels, current, strict=True)
        ):
            values = [entry[axis + 1] for entry in window]
            change = accel * step_s
            lo, hi = max(values) - change, min(values) + change
            slack = cfg.envelope_tolerance * max(1.0, change)
            if lo - slack <= value <= hi + slack:
                out.append(value)
            else:
                out.append(min(max(value, min(lo, cur)), max(hi, cur)))
        return (out[0], out[1]), out[2]

    def _record_output(self, envelope_ns: int) -> None:
        """Enter the output just decided in the window, if it changed."""
        if self._window_ns <= 0:
            return  # no window: nothing to keep
        entry = (envelope_ns, *self._output_mps, self._output_radps)
        if not self._window or self._window[-1][1:] != entry[1:]:
            self._window.append(entry)
        opens_ns = envelope_ns - self._window_ns
        while len(self._window) >= 2 and self._window[1][0] <= opens_ns:
            self._window.popleft()

    def _conditions(self, now_ns: int) -> tuple[str, ...]:
        """Fault conditions holding at ``now_ns``, in priority order; unseen inputs never hold."""
        held: list[str] = []
        if self._estop_engaged:
            held.append(Cause.ESTOP)
        held.extend(
            shut_down(s) if s in self._leaving else liveliness_lost(s)
            for s in self._config.required_services
            if self._liveliness.get(s) is False
        )
        latest = self._latest
        if latest is not None and now_ns - latest.arrival_ns > self._proposal_timeout_ns:
            held.append(Cause.PROPOSAL_TIMEOUT)
        if self._grid_deadline_ns is not None and now_ns > self._grid_deadline_ns:
            held.append(Cause.GRID_STALE)
        if self._scan_deadline_ns is not None and now_ns > self._scan_deadline_ns:
            held.append(Cause.SCAN_STALE)
        return tuple(held)

    def _refresh(self, now_ns: int) -> None:
        """Re-evaluate the conditions; each one that has just begun is a fault."""
        active = self._conditions(now_ns)
        for cause in active:
            if cause not in self._active:
                self._fault(cause)
                self._streak_since_ns = max(self._streak_since_ns, now_ns)
        self._active = active

    def _fault(self, cause: str) -> None:
        """A stop: a fault, the e-stop, or (not counted as a fault) a clean shutdown."""
        if not is_shutdown(cause):
            self._faults[cause] += 1
            self._last_fault = cause
            braked = self._state is State.RUNNING
            self._brakes += int(braked)
            prefix = f"{Cause.LIVELINESS_LOST}:"
            if cause.startswith(prefix):
                self._lost[cause.removeprefix(prefix)] = braked
        self._cause = cause
        self._valid_streak = 0
        self._ramping = False
        if cause == Cause.ESTOP:
            self._state = State.ESTOP
        elif self._state is State.RUNNING:
            self._state = State.BRAKING
        elif self._state is State.WAITING:
            self._state = State.STOPPED  # the output is still zero

    def _missing(self) -> list[str]:
        """What ``waiting`` still waits for."""
        missing = []
        if self._latest is None:
            missing.append("proposal")
        if self._grid_deadline_ns is None:
            missing.append("grid")
        if self._scan_deadline_ns is None:
            missing.append("scan")
        missing.extend(
            f"liveliness:{s}" for s in self._config.required_services if s not in self._liveliness
        )
        return missing

    def _can_resume(self) -> bool:
        latest = self._latest
        return (
            not self._estop_engaged
            and not self._active
            and not self._missing()
            and self._valid_streak >= self._config.resume_after_valid
            and latest is not None
            and not latest.braking
        )

    def _reachable(
        self,
        velocity: tuple[tuple[float, float], float],
        start: tuple[tuple[float, float], float],
        interval_s: float,
    ) -> bool:
        """``velocity`` (linear, turn) is within ``accel_max * interval_s`` of ``start``
        on every axis, the turn rate included."""
        tol = self._config.envelope_tolerance
        accels = (*self._config.accel_max_mps2, self._config.angular_accel_max_radps2)
        for v, v0, accel in zip(
            (*velocity[0], velocity[1]), (*start[0], start[1]), accels, strict=True
        ):
            limit = accel * interval_s
            if abs(v - v0) > limit + tol * max(1.0, limit):
                return False
        return True

    def _check(self, proposal: ProposalLike, *, now_ns: int, wall_ns: int) -> Cause | None:
        """The first reason the proposal is invalid, or None."""
        cfg = self._config
        if self._last_seq is not None:
            if proposal.seq == self._last_seq:
                return Cause.SEQ_REPEATED
            if proposal.seq < self._last_seq:
                return Cause.SEQ_REGRESSED
        age_ns = wall_ns - proposal.stamp_ns
        if age_ns > self._max_stamp_age_ns:
            return Cause.STAMP_TOO_OLD
        if -age_ns > self._max_stamp_age_ns:
            return Cause.STAMP_FROM_FUTURE
        # The grid the planner worked on may be no older than grid_timeout_s either, by the
        # stamp of the scan behind it (the robot's clock, not the planner's): a link slow
        # towards the planner only brings fresh proposals planned on late grids.
        if wall_ns - proposal.scan_stamp_ns > self._grid_timeout_ns:
            return Cause.INPUT_TOO_OLD
        velocity = proposal.velocity_mps
        turn = proposal.angular_radps
        if not all(math.isfinite(v) for v in (*velocity, turn)):
            return Cause.NON_FINITE
        if proposal.frame_id != self._frame_id and (self._moving() or self._latest is not None):
            # A robot has one kind: a proposal in another frame is another robot's planner.
            return Cause.FRAME_CHANGED
        if proposal.braking:
            return None  # its velocity is not forwarded: the supervisor ramps on its own
        tol = cfg.envelope_tolerance
        for v, lo, hi in zip(velocity, cfg.velocity_min_mps, cfg.velocity_max_mps, strict=True):
            if v < lo - tol * max(1.0, abs(lo)) or v > hi + tol * max(1.0, abs(hi)):
                return Cause.VELOCITY_BOUNDS
        w_max = cfg.angular_speed_max_radps
        if abs(turn) > w_max + tol * max(1.0, w_max):
            return Cause.VELOCITY_BOUNDS
        if self._state is State.RUNNING and not self._ramping:
            # Forwarding exactly: the proposal is the next command, so it must be reachable
            # from the current one in the time that one has been held (measured from its
            # proposal's arrival, so a tick missed in between changes nothing). While
            # ramping, the ramp itself bounds the output.
            held_s = max((now_ns - self._output_since_ns) / NS_PER_S, cfg.step_s)
            measured = self._measured()
            if not self._reachable(
                (velocity, turn), (self._output_mps, self._output_radps), held_s
            ) and not (
                # In realtime the robot follows commands a step late, and the planner
                # plans from the velocity odometry measured: one step of acceleration
                # from the robot's real velocity is as sound as from the last command.
                measured is not None and self._reachable((velocity, turn), measured, cfg.step_s)
            ):
                return Cause.ACCELERATION
        return None
