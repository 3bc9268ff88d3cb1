"""The supervisor's state machine and config, driven by a FakeClock: no sleeps, no bus."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.supervisor.config import SupervisorConfig
from services.supervisor.supervisor import (
    ACCEPTED,
    REASON_RUNNING,
    Cause,
    Command,
    ProposalLike,
    State,
    Supervisor,
    Verdict,
    liveliness_lost,
)
from shared.clock import NS_PER_S, FakeClock
from shared.config import ConfigError, config_from_mapping, load_config_file

MS = 1_000_000
TICK_NS = 50 * MS  # 20 Hz
SERVICES = ("sensor_sim", "pvo_planner")
CFG = SupervisorConfig(
    command_rate_hz=20.0,
    proposal_timeout_s=0.5,
    grid_timeout_s=0.5,
    scan_timeout_s=0.5,
    max_stamp_age_s=0.3,
    resume_after_valid=3,
    velocity_min_mps=(-1.0, -2.0),
    velocity_max_mps=(2.0, 2.0),
    accel_max_mps2=(1.0, 2.0),
    required_services=SERVICES,
)
V = (0.3, -0.4)  # brakes to zero in 6 ticks on x, 4 on y: well inside every timeout
EPS = 1e-12
RAMP = 1.0 + CFG.envelope_tolerance  # the ramp may snap onto zero within this


@dataclass(frozen=True, slots=True, kw_only=True)
class FakeProposal:
    seq: int
    stamp_ns: int
    velocity_mps: tuple[float, float]
    braking: bool = False
    frame_id: str = "odom"
    angular_radps: float = 0.0
    input_stamp_ns: int | None = None  # the scan behind it; None: the proposal's own stamp

    @property
    def scan_stamp_ns(self) -> int:
        return self.stamp_ns if self.input_stamp_ns is None else self.input_stamp_ns


class Rig:
    """A supervisor, a fake clock, and helpers that stamp inputs with the clock's time."""

    def __init__(self, config: SupervisorConfig = CFG) -> None:
        self.config = config
        self.clock = FakeClock(start_ns=10 * NS_PER_S)
        self.sup = Supervisor(config, now_ns=self.clock.now_ns())
        self.next_seq = 1
        self.last_accepted_seq = 0
        # The acceleration window's time: None for the clock's (realtime), else lockstep's.
        self.envelope_ns: int | None = None

    def propose(
        self,
        velocity: tuple[float, float],
        *,
        braking: bool = False,
        seq: int | None = None,
        stamp_age_s: float = 0.0,
        input_age_s: float | None = None,
    ) -> Verdict:
        seq = self.next_seq if seq is None else seq
        self.next_seq = max(self.next_seq, seq + 1)
        wall_ns = self.clock.wall_ns()
        proposal: ProposalLike = FakeProposal(
            seq=seq,
            stamp_ns=wall_ns - round(stamp_age_s * NS_PER_S),
            velocity_mps=velocity,
            braking=braking,
            input_stamp_ns=None if input_age_s is None else wall_ns - round(input_age_s * NS_PER_S),
        )
        verdict = self.sup.on_proposal(
            proposal, now_ns=self.clock.now_ns(), wall_ns=self.clock.wall_ns()
        )
        if verdict.accepted:
            self.last_accepted_seq = seq
        return verdict

    def grid(self, *, stamp_age_s: float = 0.0) -> None:
        stamp_ns = self.clock.wall_ns() - round(stamp_age_s * NS_PER_S)
        self.sup.on_grid(
            seq=0, stamp_ns=stamp_ns, now_ns=self.clock.now_ns(), wall_ns=self.clock.wall_ns()
        )

    def scan(self, *, stamp_age_s: float = 0.0) -> None:
        stamp_ns = self.clock.wall_ns() - round(stamp_age_s * NS_PER_S)
        self.sup.on_scan(
            seq=0, stamp_ns=stamp_ns, now_ns=self.clock.now_ns(), wall_ns=self.clock.wall_ns()
        )

    def alive(self, *services: str, alive: bool = True) -> None:
        for service in services:
            self.sup.on_liveliness(service, alive=alive, now_ns=self.clock.now_ns())

    def estop(self, *, engaged: bool) -> None:
        self.sup.on_estop(engaged=engaged, now_ns=self.clock.now_ns())

    def tick(self) -> Command:
        return self.sup.tick(now_ns=self.clock.now_ns(), envelope_now_ns=self.envelope_ns)

    def cycle(
        self,
        velocity: tuple[float, float] | None = None,
        *,
        grid: bool = True,
        scan: bool = True,
        ticks: int = 1,
    ) -> list[Command]:
        """``ticks`` command periods, each: time passes, inputs arrive, one tick."""
        out = []
        for _ in range(ticks):
            self.clock.advance(TICK_NS)
            if grid:
                self.grid()
            if scan:
                self.scan()
            if velocity is not None:
                self.propose(velocity)
            out.append(self.tick())
        return out

    def start_running(self, velocity: tuple[float, float] = V) -> Command:
        """All inputs up, ramped in to ``velocity``, forwarding it exactly."""
        self.alive(*self.config.required_services)
        for _ in range(100):
            (command,) = self.cycle(velocity)
            if command.state == State.RUNNING and command.velocity_mps == velocity:
                return command
        raise AssertionError("never reached running")


# --- fail-closed start -------------------------------------------------------------------


def _feed_all_but(rig: Rig, missing: str, k: int) -> None:
    rig.clock.advance(TICK_NS)
    if k == 0:
        rig.alive(*(s for s in SERVICES if f"liveliness:{s}" != missing))
    if missing != "grid":
        rig.grid()
    if missing != "scan":
        rig.scan()
    if missing != "proposal":
        rig.propose((0.1, 0.1))


@pytest.mark.parametrize(
    "missing", ["proposal", "grid", "scan", "liveliness:sensor_sim", "liveliness:pvo_planner"]
)
def test_no_motion_until_every_input_is_seen(missing: str) -> None:
    rig = Rig()
    for k in range(40):  # 2 s with everything else flowing
        _feed_all_but(rig, missing, k)
        command = rig.tick()
        assert command.velocity_mps == (0.0, 0.0)
        assert command.state == State.WAITING
        assert command.braking and command.source_seq is None
        assert command.reason == f"waiting for: {missing}"
    # The missing input arrives: running on the next tick, ramping in from rest.
    rig.clock.advance(TICK_NS)
    rig.alive(*SERVICES)
    rig.grid()
    rig.scan()
    verdict = rig.propose((0.1, 0.1))
    command = rig.tick()
    assert command.state == State.RUNNING and command.changed
    assert command.source_seq == verdict.seq
    assert command.velocity_mps == pytest.approx((0.05, 0.1))  # accel * 50 ms per axis, clamped


def test_waiting_reason_lists_everything_missing() -> None:
    rig = Rig()
    assert rig.tick().reason == (
        "waiting for: proposal, grid, scan, liveliness:sensor_sim, liveliness:pvo_planner"
    )
    rig.grid()
    rig.alive("pvo_planner")
    command = rig.tick()
    assert command.reason == "waiting for: proposal, scan, liveliness:sensor_sim"
    assert command.changed


def test_a_fault_while_waiting_needs_full_recovery_and_every_input() -> None:
    rig = Rig()
    rig.alive(*SERVICES)
    assert not rig.propose((math.nan, 0.0)).accepted
    command = rig.tick()
    assert command.state == State.STOPPED
    assert command.reason == Cause.NON_FINITE
    # Valid proposals but no grid or scan yet: they do not count towards recovery.
    for _ in range(5):
        rig.cycle((0.1, 0.1), grid=False, scan=False)
    assert rig.sup.state == State.STOPPED
    assert rig.sup.valid_streak == 0
    # Once every input is seen, N fresh valid proposals are needed, counted from then.
    commands = rig.cycle((0.1, 0.1), ticks=3)
    assert [c.state for c in commands] == [State.STOPPED, State.STOPPED, State.RUNNING]


# --- forwarding --------------------------------------------------------------------------


def test_start_ramps_in_then_forwards_exactly() -> None:
    rig = Rig()
    rig.alive(*SERVICES)
    target = (0.3, -0.4)
    commands = rig.cycle(target, ticks=8)
    xs = [c.velocity_mps[0] for c in commands]
    ys = [c.velocity_mps[1] for c in commands]
    assert xs == pytest.approx([0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.3, 0.3])
    assert ys == pytest.approx([-0.1, -0.2, -0.3, -0.4, -0.4, -0.4, -0.4, -0.4])
    assert commands[-1].velocity_mps == target  # lands exactly, no rounding residue
    assert all(c.state == State.RUNNING and not c.braking for c in commands)


def test_running_forwards_the_latest_accepted_proposal() -> None:
    rig = Rig()
    rig.start_running()
    for velocity in [(0.33, -0.4), (0.36, -0.35), (0.36, -0.3)]:  # within accel * 50 ms
        rig.clock.advance(TICK_NS)
        rig.grid()
        rig.scan()
        verdict = rig.propose(velocity)
        assert verdict == Verdict(accepted=True, reason=ACCEPTED, seq=verdict.seq)
        command = rig.tick()
        assert command.velocity_mps == velocity
        assert command.source_seq == verdict.seq
        assert command.state == State.RUNNING and command.reason == REASON_RUNNING
        assert not command.braking and not command.changed
    # Between proposals the last one is repeated.
    (command,) = rig.cycle()
    assert command.velocity_mps == (0.36, -0.3)


def test_acceleration_envelope_counts_the_time_since_the_previous_proposal() -> None:
    """A 5 Hz planner's full step is allowed although ticks run at 20 Hz."""
    rig = Rig()
    rig.start_running((0.0, 0.0))
    rig.cycle(ticks=3)  # 150 ms since the last proposal
    rig.clock.advance(TICK_NS)
    verdict = rig.propose((0.2, 0.4))  # exactly accel * 200 ms on both axes
    assert verdict.accepted
    assert rig.tick().velocity_mps == (0.2, 0.4)  # forwarded as is: no ramp in running
    rig.cycle(ticks=3)
    rig.clock.advance(TICK_NS)
    verdict = rig.propose((0.2 + 0.2 * 1.001, 0.4))  # 0.1 % over on x
    assert verdict == Verdict(accepted=False, reason=Cause.ACCELERATION, seq=verdict.seq)
    command = rig.tick()
    assert command.state == State.BRAKING
    assert command.velocity_mps[0] < 0.2


def test_acceleration_envelope_is_measured_from_the_commanded_proposal() -> None:
    """Two proposals with no tick between: the second is held against the command."""
    rig = Rig()
    rig.start_running((0.0, 0.0))
    rig.clock.advance(100 * MS)
    assert rig.propose((0.1, 0.0)).accepted  # accel_x * 100 ms since (0, 0) was proposed
    rig.clock.advance(100 * MS)
    # No tick yet: the output is still (0, 0), proposed 200 ms ago.
    assert rig.propose((0.2, 0.0)).accepted
    assert rig.tick().velocity_mps == (0.2, 0.0)
    rig.clock.advance(50 * MS)
    verdict = rig.propose((0.2 + 0.06, 0.0))
    assert verdict.reason == Cause.ACCELERATION


# --- faults ------------------------------------------------------------------------------


def _fresh(rig: Rig) -> None:
    rig.grid()
    rig.scan()


def _once(bad: Callable[[Rig], object]) -> Callable[[Rig, int], None]:
    """A one-shot fault: ``bad`` on the first cycle, then fresh inputs and no proposals."""

    def cycle(rig: Rig, k: int) -> None:
        _fresh(rig)
        if k == 0:
            bad(rig)

    return cycle


def _fresh_and_proposing(rig: Rig, k: int) -> None:
    _fresh(rig)
    rig.propose(V)


def _no_safe_velocity(rig: Rig, k: int) -> None:
    _fresh(rig)
    rig.propose((V[0] - 0.05, V[1] + 0.1), braking=True)


def _no_proposals(rig: Rig, k: int) -> None:
    _fresh(rig)


def _no_grid(rig: Rig, k: int) -> None:
    rig.scan()
    rig.propose(V)


def _no_scan(rig: Rig, k: int) -> None:
    rig.grid()
    rig.propose(V)


def _planner_lost(rig: Rig, k: int) -> None:
    if k == 0:
        rig.alive("pvo_planner", alive=False)
    _fresh_and_proposing(rig, k)


def _estop(rig: Rig, k: int) -> None:
    if k == 0:
        rig.estop(engaged=True)
    _fresh_and_proposing(rig, k)


@dataclass(frozen=True, slots=True, kw_only=True)
class FaultCase:
    reason: str
    cycle: Callable[[Rig, int], None]
    first_braking_cycle: int = 0  # timeouts: the first tick past 0.5 s since the last input
    state: str = State.BRAKING


FAULTS = {
    "no_safe_velocity": FaultCase(reason="no_safe_velocity", cycle=_no_safe_velocity),
    "proposal_timeout": FaultCase(
        reason="proposal_timeout", cycle=_no_proposals, first_braking_cycle=10
    ),
    "grid_stale": FaultCase(reason="grid_stale", cycle=_no_grid, first_braking_cycle=10),
    "scan_stale": FaultCase(reason="scan_stale", cycle=_no_scan, first_braking_cycle=10),
    "liveliness_lost": FaultCase(reason="liveliness_lost:pvo_planner", cycle=_planner_lost),
    "nan": FaultCase(
        reason="invalid_proposal:non_finite", cycle=_once(lambda r: r.propose((math.nan, V[1])))
    ),
    "inf": FaultCase(
        reason="invalid_proposal:non_finite", cycle=_once(lambda r: r.propose((V[0], -math.inf)))
    ),
    "over_max_velocity": FaultCase(
        reason="invalid_proposal:velocity_bounds", cycle=_once(lambda r: r.propose((2.01, V[1])))
    ),
    "under_min_velocity": FaultCase(
        reason="invalid_proposal:velocity_bounds", cycle=_once(lambda r: r.propose((V[0], -2.01)))
    ),
    "over_accel": FaultCase(
        # accel_max_x * 50 ms = 0.05 m/s allowed; 0.06 asked.
        reason="invalid_proposal:acceleration",
        cycle=_once(lambda r: r.propose((V[0] + 0.06, V[1]))),
    ),
    "seq_repeated": FaultCase(
        reason="invalid_proposal:seq_repeated",
        cycle=_once(lambda r: r.propose(V, seq=r.last_accepted_seq)),
    ),
    "seq_regressed": FaultCase(
        reason="invalid_proposal:seq_regressed",
        cycle=_once(lambda r: r.propose(V, seq=r.last_accepted_seq - 1)),
    ),
    "stamp_too_old": FaultCase(
        reason="invalid_proposal:stamp_too_old",
        cycle=_once(lambda r: r.propose(V, stamp_age_s=0.301)),
    ),
    "stamp_from_future": FaultCase(
        reason="invalid_proposal:stamp_from_future",
        cycle=_once(lambda r: r.propose(V, stamp_age_s=-0.301)),
    ),
    "input_too_old": FaultCase(
        # A fresh proposal planned on a grid whose scan is older than grid_timeout_s.
        reason="invalid_proposal:input_too_old",
        cycle=_once(lambda r: r.propose(V, input_age_s=0.501)),
    ),
    "estop": FaultCase(reason="estop", cycle=_estop, state=State.ESTOP),
}


def test_a_proposal_planned_on_a_grid_just_within_its_deadline_is_accepted() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.clock.advance(TICK_NS)
    assert rig.propose(V, input_age_s=0.499).accepted


def test_every_fault_has_its_own_reason() -> None:
    kinds = {c.reason for name, c in FAULTS.items() if name not in ("inf", "under_min_velocity")}
    assert len(kinds) == len(FAULTS) - 2


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_brakes_at_full_ramp_to_zero_then_stops(name: str) -> None:
    case = FAULTS[name]
    rig = Rig()
    rig.start_running(V)
    accepted_before = rig.sup.counters.proposals_accepted
    commands: list[Command] = []
    for k in range(60):
        rig.clock.advance(TICK_NS)
        case.cycle(rig, k)
        commands.append(rig.tick())
        if commands[-1].velocity_mps == (0.0, 0.0) and len(commands) > case.first_braking_cycle:
            break
    for _ in range(3):  # and it holds there
        rig.clock.advance(TICK_NS)
        case.cycle(rig, 99)
        commands.append(rig.tick())

    first = case.first_braking_cycle
    # Up to the fault: still forwarding; then braking on the very next tick.
    assert all(c.state == State.RUNNING and c.velocity_mps == V for c in commands[:first])
    assert commands[first].state == case.state
    assert commands[first].reason == case.reason
    assert commands[first].changed and commands[first].braking
    assert commands[first].source_seq is None

    # The ramp: every axis towards zero at exactly accel * dt per tick, never past it.
    ax, ay = CFG.accel_max_mps2
    dt_s = TICK_NS / NS_PER_S
    braking = commands[first:]
    for k, command in enumerate(braking, start=1):
        vx, vy = command.velocity_mps
        assert vx == pytest.approx(max(0.0, V[0] - ax * dt_s * k), abs=EPS)
        assert vy == pytest.approx(min(0.0, V[1] + ay * dt_s * k), abs=EPS)
        assert command.source_seq is None and command.braking
    for prev, cur in itertools.pairwise(braking):
        for axis, accel in enumerate(CFG.accel_max_mps2):
            assert abs(cur.velocity_mps[axis]) <= abs(prev.velocity_mps[axis])
            assert (
                abs(cur.velocity_mps[axis] - prev.velocity_mps[axis]) <= accel * dt_s * RAMP + EPS
            )
    # The state becomes stopped exactly when the output reaches zero, and stays.
    zero_at = next(i for i, c in enumerate(braking) if c.velocity_mps == (0.0, 0.0))
    stopped = State.ESTOP if case.state == State.ESTOP else State.STOPPED
    assert all(c.state == case.state for c in braking[:zero_at])
    assert all(c.state == stopped for c in braking[zero_at:])
    assert all(c.reason == case.reason for c in braking[: zero_at + 1])
    changes = [i for i, c in enumerate(braking) if c.changed]
    assert changes == ([0] if stopped == case.state else [0, zero_at])
    # The fault was counted.
    faults = rig.sup.counters.faults
    assert faults[case.reason] >= 1
    if case.reason.startswith("invalid_proposal:"):
        assert rig.sup.counters.proposals_rejected == {case.reason: 1}
        assert rig.sup.counters.proposals_accepted == accepted_before


def test_no_safe_velocity_brakes_at_once_and_never_jumps() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    verdict = rig.propose((0.0, 0.0), braking=True)  # the paper's brake: ignored for the ramp
    assert verdict.accepted and verdict.reason == Cause.NO_SAFE_VELOCITY
    assert rig.sup.state == State.BRAKING
    command = rig.tick()  # the node ticks right after an accepted proposal
    assert command.state == State.BRAKING and command.changed
    assert command.velocity_mps == pytest.approx((0.25, -0.3))  # one ramp step, not zero


def test_proposal_watchdog_fires_on_the_monotonic_clock_only() -> None:
    rig = Rig()
    rig.start_running(V)
    last_proposal_ns = rig.clock.now_ns()
    rig.clock.set(last_proposal_ns + 500 * MS)  # exactly the timeout: still fine
    _fresh(rig)
    assert rig.tick().state == State.RUNNING
    rig.clock.set(last_proposal_ns + 500 * MS + 1)
    _fresh(rig)
    command = rig.tick()
    assert command.state == State.BRAKING and command.reason == Cause.PROPOSAL_TIMEOUT
    # A wall-clock step does not move the watchdog.
    rig2 = Rig()
    rig2.start_running(V)
    rig2.clock.set_wall_ns(rig2.clock.wall_ns() + 3600 * NS_PER_S)
    rig2.clock.advance(TICK_NS)
    assert rig2.tick().state == State.RUNNING


def test_delayed_burst_after_a_stall_is_never_forwarded() -> None:
    rig = Rig()
    rig.start_running(V)
    stall_start_wall_ns = rig.clock.wall_ns()
    commands = rig.cycle(ticks=20)  # the planner stalls for 1 s; the watchdog brakes
    assert commands[-1].state == State.STOPPED
    assert {c.reason for c in commands[10:]} == {Cause.PROPOSAL_TIMEOUT}
    # Its queued proposals, stamped during the stall, all arrive at once.
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    verdicts = [
        rig.sup.on_proposal(
            FakeProposal(
                seq=rig.next_seq + i,
                stamp_ns=stall_start_wall_ns + (i + 1) * 100 * MS,
                velocity_mps=(V[0] + 0.05, V[1]),
            ),
            now_ns=rig.clock.now_ns(),
            wall_ns=rig.clock.wall_ns(),
        )
        for i in range(5)
    ]
    assert [v.reason for v in verdicts] == [Cause.STAMP_TOO_OLD] * 5
    for command in [rig.tick(), *rig.cycle(ticks=5)]:
        assert command.velocity_mps == (0.0, 0.0)
        assert command.source_seq is None
    assert rig.sup.counters.proposals_rejected == {Cause.STAMP_TOO_OLD: 5}


def test_a_late_burst_is_caught_before_the_watchdog() -> None:
    rig = Rig()
    rig.start_running(V)
    stall_wall_ns = rig.clock.wall_ns()
    rig.cycle(ticks=8)  # 0.4 s without proposals: under the 0.5 s timeout
    assert rig.sup.state == State.RUNNING
    late = FakeProposal(seq=rig.next_seq, stamp_ns=stall_wall_ns + 50 * MS, velocity_mps=V)
    verdict = rig.sup.on_proposal(late, now_ns=rig.clock.now_ns(), wall_ns=rig.clock.wall_ns())
    assert verdict.reason == Cause.STAMP_TOO_OLD  # 0.35 s old on arrival
    (command,) = rig.cycle()
    assert command.state == State.BRAKING


def test_grid_age_counts_its_stamp_and_replays_do_not_refresh_it() -> None:
    rig = Rig()
    t0 = rig.clock.now_ns()
    rig.grid(stamp_age_s=0.4)  # delivered late: 0.1 s of freshness left
    rig.clock.set(t0 + 100 * MS)
    rig.tick()
    assert not rig.sup.active_faults
    # A replay of an older grid arrives: it must not extend (nor shorten) the deadline.
    rig.grid(stamp_age_s=0.6)
    rig.clock.set(t0 + 100 * MS + 1)
    rig.tick()
    assert rig.sup.active_faults == (Cause.GRID_STALE,)
    assert rig.sup.state == State.STOPPED  # seen, then stale while waiting: a fault


def test_scan_age_counts_its_stamp() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.clock.advance(TICK_NS)
    rig.grid()
    rig.propose(V)
    rig.scan(stamp_age_s=0.6)  # an old scan does not refresh the freshest one
    rig.tick()
    commands = rig.cycle(V, scan=False, ticks=9)
    # The last fresh scan arrived 0.5 s before the last of these ticks.
    assert commands[-1].state == State.RUNNING
    (command,) = rig.cycle(V, scan=False)
    assert command.state == State.BRAKING and command.reason == Cause.SCAN_STALE


def test_unrequired_liveliness_is_ignored() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.alive("bof_estimator", alive=False)
    (command,) = rig.cycle(V)
    assert command.state == State.RUNNING


# --- recovery ----------------------------------------------------------------------------


def _stopped_by_nan(rig: Rig) -> None:
    rig.start_running(V)
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    rig.propose((math.nan, 0.0))
    commands = rig.cycle(ticks=6)
    assert commands[-1].state == State.STOPPED


def test_recovery_needs_n_consecutive_valid_proposals() -> None:
    rig = Rig()
    _stopped_by_nan(rig)
    target = (0.2, 0.2)
    commands = rig.cycle(target, ticks=2)  # N - 1 = 2: not enough
    assert all(c.state == State.STOPPED and c.velocity_mps == (0.0, 0.0) for c in commands)
    (command,) = rig.cycle(target)
    assert command.state == State.RUNNING and command.changed
    assert command.reason == REASON_RUNNING
    assert command.source_seq == rig.last_accepted_seq
    assert command.velocity_mps == pytest.approx((0.05, 0.1))  # clamped: ramps in from rest


def test_a_rejection_restarts_the_recovery_count() -> None:
    rig = Rig()
    _stopped_by_nan(rig)
    rig.cycle((0.1, 0.1), ticks=2)
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    assert not rig.propose((0.1, math.inf)).accepted
    assert rig.tick().state == State.STOPPED
    commands = rig.cycle((0.1, 0.1), ticks=2)
    assert all(c.state == State.STOPPED for c in commands)
    assert rig.cycle((0.1, 0.1))[0].state == State.RUNNING


def test_no_safe_velocity_also_restarts_the_count() -> None:
    rig = Rig()
    _stopped_by_nan(rig)
    rig.cycle((0.1, 0.1), ticks=2)
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    assert rig.propose((0.0, 0.0), braking=True).accepted
    assert rig.tick().reason == Cause.NO_SAFE_VELOCITY
    assert all(c.state == State.STOPPED for c in rig.cycle((0.1, 0.1), ticks=2))
    assert rig.cycle((0.1, 0.1))[0].state == State.RUNNING


def test_recovery_waits_until_every_condition_has_cleared() -> None:
    rig = Rig()
    rig.start_running(V)
    commands = rig.cycle(V, grid=False, ticks=30)  # grid stale; the planner keeps proposing
    assert commands[-1].state == State.STOPPED
    assert all(c.reason == Cause.GRID_STALE for c in commands[10:])
    # The grid is back: only proposals arriving after that count.
    commands = rig.cycle(V, ticks=2)
    assert all(c.state == State.STOPPED for c in commands)
    assert commands[0].reason == Cause.GRID_STALE  # the cause of the stop, until resumed
    assert rig.cycle(V)[0].state == State.RUNNING


def test_resume_while_braking_ramps_back_towards_the_proposal() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.clock.advance(TICK_NS)
    _fresh(rig)
    rig.propose((math.nan, 0.0))
    (first,) = rig.cycle()  # braking
    commands = [first, *rig.cycle(V, ticks=12)]  # the planner insists on V at once
    states = [c.state for c in commands]
    resumed = states.index(State.RUNNING)
    assert states[:resumed] == [State.BRAKING] * resumed
    assert resumed == 3  # the third valid proposal
    dt_s = TICK_NS / NS_PER_S
    for prev, cur in itertools.pairwise(commands):
        for axis, accel in enumerate(CFG.accel_max_mps2):
            assert (
                abs(cur.velocity_mps[axis] - prev.velocity_mps[axis]) <= accel * dt_s * RAMP + EPS
            )
    # Ramping up again: monotone towards V, then forwarding it exactly.
    up = [c.velocity_mps[0] for c in commands[resumed:]]
    assert up == sorted(up)
    assert commands[-1].velocity_mps == V
    assert all(c.source_seq is not None for c in commands[resumed:])


def test_restarted_planner_may_count_from_zero_again() -> None:
    rig = Rig()
    rig.start_running(V)
    assert rig.last_accepted_seq > 3
    rig.alive("pvo_planner", alive=False)
    rig.cycle(ticks=6)
    rig.alive("pvo_planner", alive=True)
    for seq in (1, 2, 3):
        rig.clock.advance(TICK_NS)
        _fresh(rig)
        assert rig.propose((0.0, 0.0), seq=seq).accepted
        command = rig.tick()
    assert command.state == State.RUNNING
    # Without a restart, counting from zero is a regression.
    rig.clock.advance(TICK_NS)
    assert rig.propose((0.0, 0.0), seq=1).reason == Cause.SEQ_REGRESSED


# --- e-stop ------------------------------------------------------------------------------


def test_estop_latches_while_proposals_keep_coming() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.estop(engaged=True)
    commands = rig.cycle(V, ticks=40)
    assert all(c.state == State.ESTOP and c.reason == Cause.ESTOP for c in commands)
    assert all(c.source_seq is None and c.braking for c in commands)
    assert all(c.velocity_mps == (0.0, 0.0) for c in commands[6:])
    rig.estop(engaged=True)  # a repeated engage changes nothing, counts nothing
    assert rig.sup.counters.faults[Cause.ESTOP] == 1
    assert rig.cycle(V)[0].state == State.ESTOP


def test_estop_release_goes_through_recovery() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.estop(engaged=True)
    rig.cycle(V, ticks=10)
    rig.estop(engaged=False)
    command = rig.tick()
    assert command.state == State.STOPPED and command.changed
    assert command.velocity_mps == (0.0, 0.0)
    assert rig.sup.valid_streak == 0  # proposals during the e-stop do not count
    assert [c.state for c in rig.cycle(V, ticks=3)] == [
        State.STOPPED,
        State.STOPPED,
        State.RUNNING,
    ]


def test_estop_release_while_still_moving_keeps_braking() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.estop(engaged=True)
    (command,) = rig.cycle(V)
    assert command.velocity_mps != (0.0, 0.0)
    rig.estop(engaged=False)
    (command,) = rig.cycle()
    assert command.state == State.BRAKING
    assert command.reason == Cause.ESTOP


def test_release_without_engage_is_a_no_op() -> None:
    rig = Rig()
    rig.start_running(V)
    rig.estop(engaged=False)
    assert rig.cycle(V)[0].state == State.RUNNING


# --- transitions and counters ------------------------------------------------------------


def test_changed_marks_state_and_reason_transitions_only() -> None:
    rig = Rig()
    flags = [rig.tick().changed]  # first tick: always
    flags.append(rig.tick().changed)  # same waiting reason
    rig.alive(*SERVICES)
    flags.append(rig.tick().changed)  # waiting for fewer things
    assert flags == [True, False, True]
    commands = rig.cycle(V, ticks=10)  # running from the first, ramping in
    assert [c.changed for c in commands] == [True] + [False] * 9
    rig.propose((math.nan, 0.0))  # arrives just after the last tick
    commands = rig.cycle(ticks=8)
    assert [c.state for c in commands] == [State.BRAKING] * 5 + [State.STOPPED] * 3
    assert [c.changed for c in commands] == [True, False, False, False, False, True, False, False]


def test_counters() -> None:
    rig = Rig()
    rig.start_running(V)  # 6 ticks to ramp in x
    accepted = rig.sup.counters.proposals_accepted
    assert accepted == 6
    rig.clock.advance(TICK_NS)
    rig.propose((math.nan, 0.0))
    rig.propose((math.nan, 0.0))
    rig.propose(V, stamp_age_s=1.0)
    rig.propose(V, braking=True)
    rig.tick()
    counters = rig.sup.counters
    assert counters.proposals_accepted == accepted + 1
    assert counters.proposals_rejected == {Cause.NON_FINITE: 2, Cause.STAMP_TOO_OLD: 1}
    assert counters.faults == {
        Cause.NON_FINITE: 2,
        Cause.STAMP_TOO_OLD: 1,
        Cause.NO_SAFE_VELOCITY: 1,
    }
    assert counters.commands_issued == 7
    # A condition counts once per onset, however long it lasts.
    rig.cycle(grid=False, ticks=30)
    assert rig.sup.counters.faults[Cause.GRID_STALE] == 1
    assert rig.sup.counters.faults[Cause.PROPOSAL_TIMEOUT] == 1


def test_liveliness_reason_names_the_service() -> None:
    assert liveliness_lost("sensor_sim") == "liveliness_lost:sensor_sim"
    rig = Rig()
    rig.start_running(V)
    rig.alive("sensor_sim", alive=False)
    (command,) = rig.cycle(V)
    assert command.reason == "liveliness_lost:sensor_sim"


# --- invariants over random event streams -----------------------------------------------

_VELOCITIES = [(0.0, 0.0), (0.05, -0.1), (0.3, 0.4), (1.9, -1.9), (2.5, 0.0), (math.nan, 0.0)]
_EVENT = st.one_of(
    st.tuples(
        st.just("proposal"),
        st.sampled_from(_VELOCITIES),
        st.integers(-1, 2),  # seq step
        st.sampled_from([0.0, 0.1, 0.5, -0.5]),  # stamp age
        st.booleans(),  # braking
    ),
    st.tuples(st.just("grid")),
    st.tuples(st.just("scan")),
    st.tuples(st.just("alive"), st.sampled_from(SERVICES), st.booleans()),
    st.tuples(st.just("estop"), st.booleans()),
    st.tuples(st.just("tick")),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 150), _EVENT), min_size=1, max_size=80))
def test_invariants_hold_for_any_event_stream(events: list[tuple[int, tuple[object, ...]]]) -> None:
    rig = Rig()
    seq = 0
    seen: set[str] = set()
    prev = rig.tick()
    prev_ns = rig.clock.now_ns()
    rejected_since_tick = False
    for dt_ms, event in events:
        rig.clock.advance(dt_ms * MS)
        kind = event[0]
        if kind == "proposal":
            _, velocity, step, age_s, braking = event
            seq += int(step)  # type: ignore[call-overload]
            verdict = rig.propose(
                velocity,  # type: ignore[arg-type]
                seq=seq,
                stamp_age_s=float(age_s),  # type: ignore[arg-type]
                braking=bool(braking),
            )
            if verdict.accepted and verdict.reason == ACCEPTED:
                seen.add("proposal")
            rejected_since_tick |= not verdict.accepted
        elif kind == "grid":
            rig.grid()
            seen.add("grid")
        elif kind == "scan":
            rig.scan()
            seen.add("scan")
        elif kind == "alive":
            rig.alive(str(event[1]), alive=bool(event[2]))
            if event[2]:
                seen.add(str(event[1]))
        elif kind == "estop":
            rig.estop(engaged=bool(event[1]))
        command = rig.tick()
        now_ns = rig.clock.now_ns()
        dt_s = (now_ns - prev_ns) / NS_PER_S
        lo, hi = CFG.velocity_min_mps, CFG.velocity_max_mps
        for axis in range(2):
            v, p = command.velocity_mps[axis], prev.velocity_mps[axis]
            assert lo[axis] <= v <= hi[axis]
            if command.state != State.RUNNING:
                # Braking or holding: never an increase, never a jump, never a sign flip.
                assert abs(v) <= abs(p)
                assert v * p >= 0.0
                assert abs(v - p) <= CFG.accel_max_mps2[axis] * dt_s * (1 + 1e-6) + EPS
        if command.state == State.RUNNING:
            assert seen >= {"proposal", "grid", "scan", *SERVICES}
            assert not rig.sup.active_faults
            assert command.source_seq is not None and not command.braking
            assert not rejected_since_tick
        else:
            assert command.source_seq is None and command.braking
        if Cause.ESTOP in rig.sup.active_faults:
            assert command.state == State.ESTOP
        prev, prev_ns, rejected_since_tick = command, now_ns, False


# --- config ------------------------------------------------------------------------------


def test_config_defaults() -> None:
    cfg = SupervisorConfig()
    assert cfg.command_rate_hz == 20.0 and cfg.command_period_s == 0.05
    assert (cfg.proposal_timeout_s, cfg.grid_timeout_s, cfg.scan_timeout_s) == (0.5, 0.5, 0.5)
    assert cfg.max_stamp_age_s == 0.3
    assert cfg.resume_after_valid == 3
    assert cfg.required_services == ("sensor_sim", "pvo_planner")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("command_rate_hz", 0.0),
        ("command_rate_hz", math.nan),
        ("proposal_timeout_s", 0.0),
        ("grid_timeout_s", math.inf),
        ("scan_timeout_s", -0.1),
        ("max_stamp_age_s", 61.0),
        ("resume_after_valid", 0),
        ("resume_after_valid", True),
        ("velocity_min_mps", (0.5, -1.0)),  # zero must be admitted
        ("velocity_max_mps", (1.0, -0.1)),
        ("velocity_max_mps", (math.nan, 1.0)),
        ("accel_max_mps2", (0.0, 1.0)),
        ("accel_max_mps2", (1.0,)),
        ("required_services", ("a", "a")),
        ("required_services", ("",)),
        ("planner_service", ""),
        ("envelope_tolerance", -1e-9),
        ("envelope_tolerance", 0.5),
    ],
)
def test_config_refuses_bad_values_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field) as info:
        SupervisorConfig(**{field: value})  # type: ignore[arg-type]
    message = str(info.value)
    assert "must be" in message or "is required" in message, message
    assert "got" in message, message


def test_config_range_is_in_the_message() -> None:
    with pytest.raises(ValueError, match=r"command_rate_hz must be in \(0.0, 1000.0\], got 0.0"):
        SupervisorConfig(command_rate_hz=0.0)


def load_config(path: Path) -> SupervisorConfig:
    """The loader the service runs (services/supervisor/node.py's prepare)."""
    return load_config_file(SupervisorConfig, path)


def test_load_config_from_toml(tmp_path: Path) -> None:
    path = tmp_path / "supervisor.toml"
    path.write_text(
        "command_rate_hz = 10\n"
        "velocity_min_mps = [0, 0]\n"
        "velocity_max_mps = [0, 2.5]\n"
        "accel_max_mps2 = [1, 2.5]\n"
        'required_services = ["sensor_sim", "pvo_planner", "bof_estimator"]\n'
        "resume_after_valid = 5\n"
    )
    cfg = load_config(path)
    assert cfg.command_rate_hz == 10.0 and isinstance(cfg.command_rate_hz, float)
    assert cfg.velocity_min_mps == (0.0, 0.0)
    assert cfg.velocity_max_mps == (0.0, 2.5)
    assert cfg.accel_max_mps2 == (1.0, 2.5)
    assert cfg.required_services == ("sensor_sim", "pvo_planner", "bof_estimator")
    assert cfg.resume_after_valid == 5
    assert cfg.grid_timeout_s == 0.5  # defaults for what the file leaves out


def test_load_config_refuses_unknown_keys(tmp_path: Path) -> None:
    path = tmp_path / "supervisor.toml"
    path.write_text("command_rate_hz = 10\nproposal_timeout = 0.5\n")
    with pytest.raises(ConfigError, match="unknown key") as info:
        load_config(path)
    assert str(path) in str(info.value)
    assert "proposal_timeout" in str(info.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("grid_timeout_s = -1.0\n", "grid_timeout_s"),
        ("grid_timeout_s = true\n", "grid_timeout_s"),
        ('scan_timeout_s = "0.5"\n', "scan_timeout_s"),
        ("accel_max_mps2 = [1.0]\n", "accel_max_mps2"),
        ("accel_max_mps2 = [1.0, true]\n", "accel_max_mps2"),
        ("resume_after_valid = 2.5\n", "resume_after_valid"),
        ("required_services = [1]\n", "required_services"),
        ("planner_service = 3\n", "planner_service"),
        ("proposal_timeout_s = true\n", "proposal_timeout_s"),
        ("command_rate_hz = false\n", "command_rate_hz"),
        ('required_services = "pvo_planner"\n', "required_services"),
    ],
)
def test_load_config_names_the_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=field) as info:
        load_config(path)
    assert str(info.value).startswith(str(path))
    assert "got" in str(info.value)


def test_load_config_refuses_broken_toml(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("command_rate_hz = = 3\n")
    with pytest.raises(ValueError, match="not valid TOML") as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_config_from_mapping_names_its_source() -> None:
    with pytest.raises(ConfigError, match=r"^--set: unknown key"):
        config_from_mapping(SupervisorConfig, {"rate": 1}, source="--set")


def test_the_service_loads_its_config_through_the_tested_loader(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # `python -m services.supervisor --config F` refuses a boolean timeout at start-up
    # (exit 2 through the config-error path), as load_config above does.
    from services.supervisor import node

    path = tmp_path / "supervisor.toml"
    path.write_text("proposal_timeout_s = true\n")
    key = tmp_path / "key"
    key.write_text("00" * 32)
    code = node.main(["--config", str(path), "--command-key-file", str(key), "--insecure"])
    assert code == 2


# --- planner steps and measured velocity (lockstep and realtime timing) ---------------

STEP_CFG = SupervisorConfig(
    velocity_min_mps=(-2.5, -2.5),
    velocity_max_mps=(2.5, 2.5),
    accel_max_mps2=(5.0, 5.0),
    required_services=SERVICES,
    step_s=0.2,
)


def test_a_new_proposal_may_change_by_one_planner_step_however_soon_it_comes() -> None:
    """Lockstep: steps take 30 ms of wall time, the planner changes by a * tau per step."""
    rig = Rig(STEP_CFG)
    rig.envelope_ns = 0  # lockstep: the window runs on simulated time, as the node passes it
    rig.start_running((0.0, 0.5))
    rig.clock.advance(30 * MS)
    rig.envelope_ns += round(STEP_CFG.step_s * NS_PER_S)  # the next simulated step
    assert rig.propose((0.0, 1.5)).accepted  # 5 m/s^2 * 0.2 s = 1 m/s
    assert rig.tick().velocity_mps == (0.0, 1.5)
    rig.clock.advance(30 * MS)
    verdict = rig.propose((0.0, 0.49))  # 1.01 m/s less: beyond one step
    assert verdict.reason == Cause.ACCELERATION


def test_without_a_step_the_acceleration_is_bounded_by_wall_time() -> None:
    rig = Rig(dataclasses.replace(STEP_CFG, step_s=0.0))
    rig.start_running((0.0, 0.5))
    rig.clock.advance(30 * MS)
    assert rig.propose((0.0, 1.5)).reason == Cause.ACCELERATION


def test_the_start_ramp_begins_at_the_measured_velocity() -> None:
    """The robot starts moving at 0.5 m/s: the first command is the planner's, not a ramp from 0."""
    rig = Rig(STEP_CFG)
    rig.sup.on_odometry(velocity_mps=(0.0, 0.5), now_ns=rig.clock.now_ns())
    rig.alive(*SERVICES)
    rig.grid()
    rig.scan()
    assert rig.propose((0.0, 1.5)).accepted
    command = rig.tick()
    assert command.state == State.RUNNING
    assert command.velocity_mps == (0.0, 1.5)


def test_a_proposal_reachable_from_the_measured_velocity_is_accepted() -> None:
    """Realtime: the robot is a step behind the last command; the planner plans from odometry."""
    rig = Rig(STEP_CFG)
    rig.start_running((0.0, 2.0))
    rig.sup.on_odometry(velocity_mps=(0.0, 0.5), now_ns=rig.clock.now_ns())
    rig.clock.advance(30 * MS)
    assert rig.propose((0.0, 0.0)).accepted  # 2 m/s below the command, 0.5 below the robot
    rig.clock.advance(30 * MS)
    assert rig.propose((0.0, -1.0)).reason == Cause.ACCELERATION  # from neither


# --- differential drive: body-frame proposals with a turn rate ---------------------------


class DiffDriveRig(Rig):
    """A rig whose proposals are a differential-drive planner's: ``(v, 0)`` and ``omega``."""

    turn_radps = 0.0

    def propose(
        self,
        velocity: tuple[float, float],
        *,
        braking: bool = False,
        seq: int | None = None,
        stamp_age_s: float = 0.0,
    ) -> Verdict:
        seq = self.next_seq if seq is None else seq
        self.next_seq = max(self.next_seq, seq + 1)
        proposal = FakeProposal(
            seq=seq,
            stamp_ns=self.clock.wall_ns() - round(stamp_age_s * NS_PER_S),
            velocity_mps=velocity,
            braking=braking,
            frame_id="base_link",
            angular_radps=self.turn_radps,
        )
        verdict = self.sup.on_proposal(
            proposal, now_ns=self.clock.now_ns(), wall_ns=self.clock.wall_ns()
        )
        if verdict.accepted:
            self.last_accepted_seq = seq
        return verdict


def _turning_rig(turn_radps: float) -> tuple[DiffDriveRig, Command]:
    rig = DiffDriveRig()
    rig.turn_radps = turn_radps
    rig.alive(*rig.config.required_services)
    for _ in range(100):
        (command,) = rig.cycle((0.3, 0.0))
        if (
            command.state == State.RUNNING
            and command.angular_radps == turn_radps
            and command.velocity_mps == (0.3, 0.0)
        ):
            return rig, command
    raise AssertionError("never reached running")


def test_a_body_frame_proposal_is_forwarded_with_its_turn_rate_and_frame() -> None:
    _, command = _turning_rig(0.8)
    assert command.frame_id == "base_link"
    assert command.velocity_mps == (0.3, 0.0)
    assert command.angular_radps == 0.8


def test_the_turn_rate_ramps_in_and_brakes_within_its_acceleration() -> None:
    rig = DiffDriveRig()
    rig.turn_radps = 2.0
    rig.alive(*rig.config.required_services)
    limit = rig.config.angular_accel_max_radps2 * max(TICK_NS / NS_PER_S, rig.config.step_s)
    turns = [0.0]
    for _ in range(40):
        (command,) = rig.cycle((0.0, 0.0))
        turns.append(command.angular_radps)
    assert turns[-1] == 2.0
    assert all(abs(b - a) <= limit * RAMP + EPS for a, b in itertools.pairwise(turns))
    rig.estop(engaged=True)
    braking = [turns[-1]]
    for _ in range(40):
        (command,) = rig.cycle((0.0, 0.0))
        braking.append(command.angular_radps)
    assert braking[-1] == 0.0
    assert command.state == State.ESTOP
    step = rig.config.angular_accel_max_radps2 * TICK_NS / NS_PER_S
    assert all(0.0 <= a - b <= step * RAMP + EPS for a, b in itertools.pairwise(braking))


def test_a_turn_rate_out_of_bounds_or_too_sudden_is_refused() -> None:
    rig, _ = _turning_rig(0.5)
    rig.turn_radps = rig.config.angular_speed_max_radps * 1.5
    rig.clock.advance(TICK_NS)
    assert rig.propose((0.3, 0.0)).reason == Cause.VELOCITY_BOUNDS
    rig, _ = _turning_rig(0.0)
    held_s = max(TICK_NS / NS_PER_S, rig.config.step_s)  # one tick since the last proposal
    jump = rig.config.angular_accel_max_radps2 * held_s * 2
    assert jump < rig.config.angular_speed_max_radps  # within bounds: only too sudden
    rig.turn_radps = jump
    rig.clock.advance(TICK_NS)
    assert rig.propose((0.3, 0.0)).reason == Cause.ACCELERATION


def test_a_proposal_in_another_frame_is_refused() -> None:
    rig, _ = _turning_rig(0.5)
    rig.clock.advance(TICK_NS)
    proposal = FakeProposal(seq=rig.next_seq, stamp_ns=rig.clock.wall_ns(), velocity_mps=(0.3, 0.1))
    verdict = rig.sup.on_proposal(proposal, now_ns=rig.clock.now_ns(), wall_ns=rig.clock.wall_ns())
    assert verdict.reason == Cause.FRAME_CHANGED
