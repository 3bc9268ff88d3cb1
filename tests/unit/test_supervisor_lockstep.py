"""The supervisor on simulated time (LockstepSupervisor), clean shutdowns, and its brake count.

No clock at all: lockstep's time is the scans' steps, so every test here would
give the same answer on a machine of any speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from services.supervisor.config import SupervisorConfig
from services.supervisor.lockstep import Answer, LockstepSupervisor
from services.supervisor.node import _Outbox
from services.supervisor.supervisor import (
    Cause,
    State,
    Supervisor,
    liveliness_lost,
    shut_down,
)
from shared.clock import NS_PER_S, FakeClock
from shared.command_gate import CommandSealer
from shared.messages import SupervisorState, decode
from shared.service import Counters

STEP_S = 0.2
STEP_NS = 200_000_000
CFG = SupervisorConfig(
    accel_max_mps2=(5.0, 5.0),
    velocity_min_mps=(-2.5, -2.5),
    velocity_max_mps=(2.5, 2.5),
    required_services=(),
    step_s=STEP_S,
)


@dataclass(frozen=True, slots=True)
class P:
    """A proposal as the planner sends it (its wall stamps are never looked at here)."""

    seq: int
    velocity_mps: tuple[float, float]
    braking: bool = False
    frame_id: str = "odom"
    angular_radps: float = 0.0
    stamp_ns: int = 123  # wall time in another process: lockstep ignores it
    scan_stamp_ns: int = 123


def step(sup: LockstepSupervisor, k: int, proposal: P) -> Answer | None:
    """One simulator step as the service sees it: odometry, scan, grid, proposal."""
    sup.on_odometry(velocity_mps=(0.0, 0.0), body_mps=(0.0, 0.0), angular_radps=0.0)
    sup.on_scan(k)
    sup.on_grid(seq=k, scan_seq=k)
    taken = sup.on_proposal(proposal, scan_seq=k)
    assert taken is not None
    return taken.answer


def test_each_step_is_answered_once_with_its_step() -> None:
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    for k in range(5):
        answer = step(sup, k, P(seq=k, velocity_mps=(0.5 * (k + 1), 0.0)))
        assert answer is not None and answer.scan_seq == k
        assert answer.command.state == State.RUNNING
        assert answer.command.velocity_mps == (0.5 * (k + 1), 0.0)
    assert sup.now_ns == 4 * STEP_NS


def test_time_is_the_scans_step_so_a_slow_step_is_never_stale() -> None:
    # Realtime would brake for proposal_timeout / scan_stale after 0.5 s of wall time;
    # lockstep has no wall time: many "slow" steps in a row change nothing.
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    for k in range(50):
        answer = step(sup, k, P(seq=k, velocity_mps=(1.0, 0.0)))
        assert answer is not None and answer.command.state == State.RUNNING
    assert sup.core.counters.faults == {}


def test_an_emergency_brake_ramps_per_step_and_recovery_needs_fresh_proposals() -> None:
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    for k in range(3):
        step(sup, k, P(seq=k, velocity_mps=(0.5 * (k + 1), 0.0)))
    braked = step(sup, 3, P(seq=3, velocity_mps=(2.0, 0.0), braking=True))
    assert braked is not None and braked.scan_seq == 3
    assert braked.command.braking and braked.command.reason == Cause.NO_SAFE_VELOCITY
    # One step of the brake ramp (simulated time): accel_max x step_s = 1 m/s off 1.5.
    assert braked.command.velocity_mps[0] == pytest.approx(0.5)
    states = []
    for k in range(4, 4 + CFG.resume_after_valid + 1):
        answer = step(sup, k, P(seq=k, velocity_mps=(0.5, 0.0)))
        assert answer is not None and answer.scan_seq == k
        states.append(answer.command.state)
    # Stopped until resume_after_valid fresh proposals came, then running again.
    n = CFG.resume_after_valid
    assert states[: n - 1] == [State.STOPPED] * (n - 1), states
    assert states[n - 1] == State.RUNNING, states
    assert sup.core.counters.brakes == 1


def test_a_refused_proposal_brakes_its_step_once() -> None:
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    step(sup, 0, P(seq=0, velocity_mps=(0.5, 0.0)))
    sup.on_scan(1)
    first = sup.on_proposal(P(seq=0, velocity_mps=(0.5, 0.0)), scan_seq=1)  # repeated seq
    assert first is not None and not first.verdict.accepted
    assert first.answer is not None and first.answer.scan_seq == 1 and first.answer.command.braking
    again = sup.on_proposal(P(seq=0, velocity_mps=(0.5, 0.0)), scan_seq=1)
    assert again is not None and again.answer is None  # a flood makes no more commands


def test_a_proposal_ahead_of_its_scan_waits_for_it() -> None:
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    step(sup, 0, P(seq=0, velocity_mps=(0.5, 0.0)))
    assert sup.on_proposal(P(seq=1, velocity_mps=(1.0, 0.0)), scan_seq=1) is None
    taken = sup.on_scan(1)
    assert len(taken) == 1 and taken[0].answer is not None
    assert taken[0].answer.scan_seq == 1 and taken[0].answer.command.velocity_mps == (1.0, 0.0)


def test_proposals_cannot_move_simulated_time() -> None:
    # Only the simulator's scans advance the clock: a proposal claiming a later step waits.
    sup = LockstepSupervisor(CFG, step_s=STEP_S)
    step(sup, 0, P(seq=0, velocity_mps=(0.5, 0.0)))
    sup.on_proposal(P(seq=1, velocity_mps=(1.0, 0.0)), scan_seq=1000)
    assert sup.now_ns == 0


def test_an_estop_and_a_lost_service_are_answered_at_once() -> None:
    cfg = SupervisorConfig(
        accel_max_mps2=(5.0, 5.0), required_services=("pvo_planner",), step_s=STEP_S
    )
    sup = LockstepSupervisor(cfg, step_s=STEP_S)
    assert sup.on_liveliness("pvo_planner", alive=True) is None
    step(sup, 0, P(seq=0, velocity_mps=(1.0, 0.0)))
    engaged = sup.on_estop(engaged=True)
    assert engaged is not None and engaged.scan_seq == 0 and engaged.command.state == State.ESTOP
    assert sup.on_estop(engaged=True) is None  # a repeat changes nothing
    lost = sup.on_liveliness("pvo_planner", alive=False)
    assert lost is not None and lost.command.braking


def test_lockstep_needs_a_step() -> None:
    with pytest.raises(ValueError, match="step_s"):
        LockstepSupervisor(CFG, step_s=0.0)


# --- shutdown is not a fault --------------------------------------------------------------


def running(required: tuple[str, ...] = ("pvo_planner",)) -> Supervisor:
    sup = Supervisor(
        SupervisorConfig(required_services=required, accel_max_mps2=(5.0, 5.0)), now_ns=0
    )
    for service in required:
        sup.on_liveliness(service, alive=True, now_ns=0)
    sup.on_scan(seq=0, stamp_ns=0, now_ns=0, wall_ns=0)
    sup.on_grid(seq=0, stamp_ns=0, now_ns=0, wall_ns=0)
    sup.on_proposal(P(seq=0, velocity_mps=(0.0, 0.0), stamp_ns=0), now_ns=0, wall_ns=0)
    assert sup.tick(now_ns=0).state == State.RUNNING
    return sup


def test_a_service_that_says_it_stops_is_a_shutdown_not_a_fault() -> None:
    sup = running()
    sup.on_leaving("pvo_planner", now_ns=1)
    sup.on_liveliness("pvo_planner", alive=False, now_ns=2)
    command = sup.tick(now_ns=3)
    assert command.braking and command.reason == shut_down("pvo_planner")
    assert sup.counters.faults == {} and sup.counters.brakes == 0


def test_a_shutdown_heard_after_the_token_went_is_relabelled() -> None:
    # Zenoh sends declarations ahead of data: the token's loss may come first.
    sup = running()
    sup.on_liveliness("pvo_planner", alive=False, now_ns=2)
    assert sup.tick(now_ns=3).reason == liveliness_lost("pvo_planner")
    assert sup.counters.faults == {liveliness_lost("pvo_planner"): 1}
    assert sup.counters.brakes == 1
    sup.on_leaving("pvo_planner", now_ns=4)
    command = sup.tick(now_ns=5)
    assert command.braking and command.reason == shut_down("pvo_planner")
    assert sup.counters.faults == {} and sup.counters.brakes == 0


def test_a_lost_service_without_a_goodbye_is_a_fault() -> None:
    sup = running()
    sup.on_liveliness("pvo_planner", alive=False, now_ns=2)
    assert sup.tick(now_ns=3).reason == liveliness_lost("pvo_planner")
    assert sup.counters.faults == {liveliness_lost("pvo_planner"): 1}
    assert sup.counters.brakes == 1
    assert sup.counters.last_fault == liveliness_lost("pvo_planner")


def test_brakes_count_stops_from_running_not_faults() -> None:
    # Three faults, one stop from running: num_brakes is 1 (it was the sum of faults).
    sup = running()
    sup.on_estop(engaged=True, now_ns=1)
    sup.on_proposal(P(seq=0, velocity_mps=(0.0, 0.0), stamp_ns=1), now_ns=1, wall_ns=1)
    sup.on_proposal(P(seq=0, velocity_mps=(0.0, 0.0), stamp_ns=1), now_ns=2, wall_ns=2)
    sup.tick(now_ns=3)
    counters = sup.counters
    assert sum(counters.faults.values()) == 3
    assert counters.brakes == 1


def test_proposals_that_arrived_before_a_release_do_not_count_towards_recovery() -> None:
    # A flood delays the data lane: proposals that arrived before the release are taken
    # after it (the e-stop lane goes first). Only those that arrived after it count.
    sup = running()
    sup.on_estop(engaged=True, now_ns=10)
    sup.tick(now_ns=10)
    sup.on_estop(engaged=False, now_ns=100)
    for seq, arrived_ns in enumerate((20, 30, 40, 50), start=1):
        sup.on_proposal(
            P(seq=seq, velocity_mps=(0.0, 0.0), stamp_ns=arrived_ns),
            now_ns=arrived_ns,
            wall_ns=arrived_ns,
        )
    assert sup.valid_streak == 0
    assert sup.tick(now_ns=110).state != State.RUNNING
    for seq in range(5, 5 + 3):
        sup.on_proposal(P(seq=seq, velocity_mps=(0.0, 0.0), stamp_ns=120), now_ns=120, wall_ns=120)
    assert sup.tick(now_ns=130).state == State.RUNNING


# --- the published state: since_ns and num_brakes -----------------------------------------


class _Ctx:
    """What the supervisor's outbox uses of a service context: a clock, counters, publish."""

    def __init__(self, clock: FakeClock) -> None:
        self.clock = clock
        self.counters = Counters(service="supervisor", clock=clock)
        self.sent: list[tuple[object, bytes]] = []

    def publish(self, publisher: object, payload: bytes) -> None:
        self.sent.append((publisher, payload))


def test_the_state_says_when_it_was_entered_and_how_many_brakes() -> None:
    clock = FakeClock()
    ctx = _Ctx(clock)
    state_pub, cmd_pub = object(), object()
    outbox = _Outbox(
        ctx,  # type: ignore[arg-type]
        sealer=CommandSealer(b"k" * 32, key_expr="pvonav/r0/cmd_vel"),
        cmd_pub=cmd_pub,  # type: ignore[arg-type]
        state_pub=state_pub,  # type: ignore[arg-type]
    )
    sup = running()
    entered_wall = clock.wall_ns()
    outbox.send(sup.tick(now_ns=1), answers=0, counters=sup.counters)
    clock.advance(2 * NS_PER_S)  # still running two seconds later: a periodic state
    outbox.send(sup.tick(now_ns=2), answers=1, counters=sup.counters)
    sup.on_estop(engaged=True, now_ns=3)
    braked_wall = clock.wall_ns()
    outbox.send(sup.tick(now_ns=3), answers=2, counters=sup.counters)
    states = [decode(SupervisorState, payload) for pub, payload in ctx.sent if pub is state_pub]
    assert [s.state for s in states] == ["running", "running", "estop"]
    # since_ns: when the state was entered, not when the message went out.
    assert states[0].since_ns == entered_wall and states[1].since_ns == entered_wall
    assert states[1].stamp_ns > entered_wall
    assert states[2].since_ns == braked_wall
    assert [s.num_brakes for s in states] == [0, 0, 1]
    # The service's own fault count is the core's, synced with the command.
    assert ctx.counters.faults == 1 and ctx.counters.last_fault == "estop"
