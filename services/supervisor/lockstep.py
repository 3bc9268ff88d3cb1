"""The supervisor on simulated time: lockstep's rules, one core for ``pvonav up`` and ``run``.

In lockstep the world waits for each step's command, so wall time says
nothing about freshness: a starved CPU makes every step slow, not any input
stale. :class:`LockstepSupervisor` drives the same
:class:`~services.supervisor.supervisor.Supervisor` on the simulation's
clock instead: the time is the latest scan's step times ``step_s`` (the
simulator is the clock's only authority: a proposal or a grid cannot move
it), and every stamp it compares is the step a message answers
(``scan_seq x step_s``). So its watchdogs, stamp checks, ramps and the
acceleration window give the same answers however long a step takes.

One command answers each step, and the world takes the first that answers
its step (``Twist.scan_seq``):

* an accepted proposal (a braking one too) is answered at once, as in
  realtime;
* a refused proposal is answered at once with the brake, if nothing has
  answered its step yet (in realtime the next tick brakes; here no tick comes
  until the world steps, and the world waits);
* an e-stop change or a liveliness loss is answered at once (braking at the
  step at hand);
* nothing else: no periodic ticks, so the supervisor never steps the world on
  its own (a braking tick at 20 Hz would run the world ahead of the
  estimator and the planner).

A proposal for a step whose scan has not reached the supervisor yet waits for
that scan (a few, oldest dropped), so the order in which the two arrive
changes nothing. The one-process loop (``pvonav run``) feeds the same class
the same messages in the same order: odometry, scan, grid, proposal.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from services.supervisor.config import SupervisorConfig
from services.supervisor.supervisor import Command, ProposalLike, State, Supervisor, Verdict

__all__ = ["Answer", "LockstepSupervisor", "StepProposal", "Taken"]

NS_PER_S = 1_000_000_000
_PENDING_KEPT = 4
"""Proposals ahead of the scans kept (oldest dropped): the planner is never more than
one step ahead, so more would be a flood."""


@dataclass(frozen=True, slots=True)
class Answer:
    """A command to send, and the step it answers (``Twist.scan_seq``; -1 none)."""

    command: Command
    scan_seq: int


@dataclass(frozen=True, slots=True)
class Taken:
    """A proposal the supervisor judged: its verdict, and the answer to send (or None)."""

    proposal: ProposalLike
    verdict: Verdict
    answer: Answer | None


@dataclass(frozen=True, slots=True)
class StepProposal:
    """A :class:`~services.supervisor.supervisor.ProposalLike` whose stamps are the step it
    answers (simulated time): what the supervisor judges in lockstep, and what the
    one-process loop proposes."""

    seq: int
    stamp_ns: int
    scan_stamp_ns: int
    velocity_mps: tuple[float, float]
    braking: bool
    frame_id: str
    angular_radps: float


class LockstepSupervisor:
    """:class:`Supervisor` on simulated time, answering each step once (module doc)."""

    def __init__(self, config: SupervisorConfig, *, step_s: float) -> None:
        if not step_s > 0:
            raise ValueError(f"lockstep needs the simulator's step, got step_s = {step_s!r}")
        self._step_ns = round(step_s * NS_PER_S)
        self.core = Supervisor(config, now_ns=0)
        self._step = -1  # the latest scan's seq: simulated time
        self._answered = -1  # the latest step a command answered
        self._scan_of: dict[int, int] = {}  # accepted proposal seq -> its scan seq
        self._pending: deque[tuple[ProposalLike, int]] = deque(maxlen=_PENDING_KEPT)

    @property
    def now_ns(self) -> int:
        """Simulated time: the latest scan's step times ``step_s``."""
        return max(0, self._step) * self._step_ns

    @property
    def step(self) -> int:
        """The latest scan's seq (-1: none yet)."""
        return self._step

    def _at(self, step: int) -> int:
        return max(0, step) * self._step_ns

    # --- inputs ------------------------------------------------------------

    def on_scan(self, seq: int) -> list[Taken]:
        """Scan ``seq`` (the simulator's step): time moves on; proposals that waited
        for it are taken now, in order (their verdicts and answers returned)."""
        self._step = max(self._step, seq)
        now = self.now_ns
        self.core.on_scan(seq=seq, stamp_ns=self._at(seq), now_ns=now, wall_ns=now)
        due = [(p, s) for p, s in self._pending if s <= self._step]
        for item in due:
            self._pending.remove(item)
        return [self._take(p, scan_seq=s) for p, s in due]

    def on_grid(self, *, seq: int, scan_seq: int) -> None:
        now = self.now_ns
        self.core.on_grid(seq=seq, stamp_ns=self._at(scan_seq), now_ns=now, wall_ns=now)

    def on_odometry(
        self,
        *,
        velocity_mps: tuple[float, float],
        body_mps: tuple[float, float],
        angular_radps: float,
    ) -> None:
        self.core.on_odometry(
            velocity_mps=velocity_mps,
            body_mps=body_mps,
            angular_radps=angular_radps,
            now_ns=self.now_ns,
        )

    def forget_proposal_order(self) -> None:
        self.core.forget_proposal_order()

    def on_liveliness(self, service: str, *, alive: bool) -> Answer | None:
        """A token came or went. A loss is answered at once (the brake, this step); so is
        the last token ``waiting`` waited for, if a proposal for this step came before it
        (nothing else would answer that step: no periodic tick)."""
        waiting = self.core.state == State.WAITING
        self.core.on_liveliness(service, alive=alive, now_ns=self.now_ns)
        if not alive:
            return self._answer()
        if waiting and self._step > self._answered and self._scan_of:
            answer = self._answer()
            return answer if answer.scan_seq >= 0 else None
        return None

    def on_leaving(self, service: str) -> None:
        """``service`` said it stops (see :meth:`Supervisor.on_leaving`)."""
        self.core.on_leaving(service, now_ns=self.now_ns)

    def on_estop(self, *, engaged: bool) -> Answer | None:
        """The e-stop; a change is answered at once, a repeat changes nothing."""
        before = self.core.estop_engaged
        self.core.on_estop(engaged=engaged, now_ns=self.now_ns)
        return self._answer() if self.core.estop_engaged != before else None

    def on_proposal(self, proposal: ProposalLike, *, scan_seq: int) -> Taken | None:
        """A proposal answering scan ``scan_seq``: its verdict and the answer to send;
        None while it waits for its scan (then :meth:`on_scan` takes it)."""
        if scan_seq > self._step:
            self._pending.append((proposal, scan_seq))
            return None
        return self._take(proposal, scan_seq=scan_seq)

    # --- internals ---------------------------------------------------------

    def _take(self, proposal: ProposalLike, *, scan_seq: int) -> Taken:
        now = self.now_ns
        stamped = self._at(scan_seq)
        vx, vy = proposal.velocity_mps
        verdict = self.core.on_proposal(
            StepProposal(
                seq=proposal.seq,
                stamp_ns=stamped,
                scan_stamp_ns=stamped,
                velocity_mps=(vx, vy),
                braking=proposal.braking,
                frame_id=proposal.frame_id,
                angular_radps=proposal.angular_radps,
            ),
            now_ns=now,
            wall_ns=now,
        )
        if verdict.accepted:
            self._scan_of[proposal.seq] = scan_seq
            while len(self._scan_of) > 256:
                del self._scan_of[next(iter(self._scan_of))]
            return Taken(proposal, verdict, self._answer())
        # Refused: the brake answers the step, once (a flood makes no more commands).
        return Taken(proposal, verdict, self._answer() if self._step > self._answered else None)

    def _answer(self) -> Answer:
        command = self.core.tick(now_ns=self.now_ns)
        if command.state == State.RUNNING and command.source_seq is not None:
            answers = self._scan_of.get(command.source_seq, -1)
        elif command.state == State.WAITING:
            answers = -1
        else:
            answers = self._step  # a braking command answers the step at hand
        self._answered = max(self._answered, answers)
        return Answer(command, answers)
