"""Goals in the planner: the navigation state, its ``since_ns``, and the planner's loop on
the in-memory bus following ``nav/goal`` and reporting on ``nav/status``.

The loop runs on its own thread with a fake clock (grid stamps, the status period
and ``since_ns`` all read it); the test plays the estimator's part (oracle grids of
an empty world, the planner folding in the scenario's walls) and moves the robot
by the position it puts in each grid.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest

from services.pvo_planner.config import PlannerConfig
from services.pvo_planner.navigation import (
    ARRIVED_HOLD,
    NAV_STATUS_PERIOD_S,
    SCENARIO_GOAL_SEQ,
    NavReporter,
    nav_state,
    nav_status,
    newer_goal,
)
from services.pvo_planner.node import plan
from services.sensor_sim.oracle import oracle_grid
from shared.bus import InMemoryBus, Subscriber
from shared.clock import NS_PER_S, FakeClock
from shared.keys import Keys
from shared.messages import CodecError, Goal, GridMsg, NavStatus, Proposal, decode, encode
from shared.scenario import Scenario, load_scenario
from shared.service import Counters, ServiceContext

DEADLINE_S = 30.0  # torch on a loaded two-core machine; a healthy run needs well under 1 s
GOAL = (0.0, 5.5)
TOLERANCE_M = 0.3


# --- the state ------------------------------------------------------------------------


def state_of(**overrides: object) -> str:
    args: dict[str, object] = {
        "robot_position_m": (0.0, -5.5),
        "goal_m": GOAL,
        "tolerance_m": TOLERANCE_M,
        "route_found": True,
        "stalled": False,
    }
    args.update(overrides)
    state, reason = nav_state(**args)  # type: ignore[arg-type]
    assert reason
    return state


def test_nav_state_in_its_order() -> None:
    assert state_of() == "moving"
    assert state_of(robot_position_m=None) == "idle"
    assert state_of(robot_position_m=None, route_found=False, stalled=True) == "idle"
    assert state_of(stalled=True) == "stalled"
    assert state_of(route_found=False) == "blocked"
    assert state_of(route_found=False, stalled=True) == "blocked"
    assert state_of(robot_position_m=(0.0, 5.3)) == "arrived"
    # At the goal nothing else counts: a robot holding there makes no progress.
    assert state_of(robot_position_m=(0.2, 5.5), stalled=True, route_found=False) == "arrived"


def test_arrived_holds_until_the_robot_is_well_away() -> None:
    just_out = (0.0, GOAL[1] - 1.5 * TOLERANCE_M)
    assert state_of(robot_position_m=just_out) == "moving"
    assert state_of(robot_position_m=just_out, was_arrived=True) == "arrived"
    away = (0.0, GOAL[1] - (ARRIVED_HOLD + 0.1) * TOLERANCE_M)
    assert state_of(robot_position_m=away, was_arrived=True) == "moving"


def status(previous: NavStatus | None, *, stamp_ns: int, state: str, goal_seq: int) -> NavStatus:
    return nav_status(
        previous,
        seq=0 if previous is None else previous.seq + 1,
        stamp_ns=stamp_ns,
        state=state,  # type: ignore[arg-type]
        reason="r",
        goal_m=GOAL,
        goal_seq=goal_seq,
        remaining_m=1.0,
    )


def test_since_is_when_the_state_or_the_goal_changed() -> None:
    first = status(None, stamp_ns=10, state="moving", goal_seq=-1)
    assert first.since_ns == 10
    same = status(first, stamp_ns=20, state="moving", goal_seq=-1)
    assert (same.stamp_ns, same.since_ns) == (20, 10)
    other_state = status(same, stamp_ns=30, state="stalled", goal_seq=-1)
    assert other_state.since_ns == 30
    other_goal = status(other_state, stamp_ns=40, state="stalled", goal_seq=7)
    assert other_goal.since_ns == 40


def test_reporter_sends_on_change_and_every_period() -> None:
    clock = FakeClock()
    reporter = NavReporter(clock=clock)

    def update(state: str = "moving", goal_seq: int = -1) -> NavStatus | None:
        return reporter.update(
            state=state,  # type: ignore[arg-type]
            reason="r",
            goal_m=GOAL,
            goal_seq=goal_seq,
            remaining_m=math.inf,
        )

    t0 = clock.wall_ns()
    sent = update()
    assert sent is not None and (sent.seq, sent.since_ns, sent.stamp_ns) == (0, t0, t0)
    clock.advance_s(0.5 * NAV_STATUS_PERIOD_S)
    assert update() is None  # nothing new, not due yet
    assert reporter.latest is not None and reporter.latest.since_ns == t0
    clock.advance_s(0.5 * NAV_STATUS_PERIOD_S)
    again = update()
    assert again is not None and (again.seq, again.since_ns) == (1, t0)
    assert again.stamp_ns == t0 + round(NAV_STATUS_PERIOD_S * NS_PER_S)
    clock.advance(1)
    changed = update("arrived")  # a change goes out at once
    assert changed is not None and (changed.state, changed.since_ns) == ("arrived", clock.wall_ns())
    new_goal = update("arrived", goal_seq=5)  # a new goal too, even in the same nanosecond
    assert new_goal is not None and (new_goal.goal_seq, new_goal.seq) == (5, 3)


def test_the_newest_goal_wins_a_repeat_is_nothing_an_older_one_is_refused() -> None:
    def goal(seq: int) -> bytes:
        return encode(
            Goal(seq=seq, stamp_ns=0, frame_id="odom", position_m=(1.0, 2.0), yaw_rad=None,
                 source="t")
        )  # fmt: skip

    followed = newer_goal(goal(5), followed_seq=SCENARIO_GOAL_SEQ)
    assert followed is not None and followed.seq == 5
    assert newer_goal(goal(0), followed_seq=SCENARIO_GOAL_SEQ) is not None  # any beats -1
    assert newer_goal(goal(5), followed_seq=5) is None
    with pytest.raises(CodecError, match=r"Goal\.seq: 4 before 5"):
        newer_goal(goal(4), followed_seq=5)
    with pytest.raises(CodecError):
        newer_goal(b"\x81\xa4type\xa4Goal", followed_seq=5)


# --- the loop -------------------------------------------------------------------------


@dataclass
class Harness:
    """The planner's loop on a thread, and the test's end of the in-memory bus."""

    scenario: Scenario
    keys: Keys
    clock: FakeClock
    ctx: ServiceContext
    bus: InMemoryBus
    statuses: Subscriber
    proposals: Subscriber
    grid_seq: int = 0
    goal_seq: int = 1_000

    def grid(self, position_m: tuple[float, float]) -> None:
        geometry = self.scenario.geometry
        grid = oracle_grid(
            [],
            geometry=geometry,
            robot_position_m=position_m,
            mode="perfect",
            sigma_cells_per_step=1.0,
            robot_radius_m=self.scenario.robot.radius_m,
        )
        stamp_ns = self.clock.wall_ns()
        message = GridMsg.from_grid(
            grid,
            seq=self.grid_seq,
            stamp_ns=stamp_ns,
            robot_position_m=position_m,
            robot_yaw_rad=0.0,
            robot_velocity_mps=(0.0, 0.0),
            scan_seq=self.grid_seq,
            scan_stamp_ns=stamp_ns,
        )
        self.grid_seq += 1
        self.bus.publisher(self.keys.grid).put(encode(message))

    def goal(self, position_m: tuple[float, float], *, seq: int | None = None) -> int:
        if seq is None:
            self.goal_seq += 1
            seq = self.goal_seq
        goal = Goal(
            seq=seq,
            stamp_ns=self.clock.wall_ns(),
            frame_id="map",
            position_m=position_m,
            yaw_rad=None,
            source="test",
        )
        self.bus.publisher(self.keys.goal).put(encode(goal))
        return seq

    def status(self, predicate: Callable[[NavStatus], bool]) -> NavStatus:
        """The first status from now on that satisfies ``predicate`` (failing at the deadline)."""
        deadline = time.monotonic() + DEADLINE_S
        seen: list[str] = []
        while (left := deadline - time.monotonic()) > 0:
            sample = self.statuses.recv(min(left, 0.1))
            if sample is None:
                continue
            message = decode(NavStatus, sample.payload)
            if predicate(message):
                return message
            seen.append(f"{message.state}/{message.goal_seq}")
        pytest.fail(f"no such status within {DEADLINE_S} s; saw {seen}")

    def proposal_after(self, grid_seq: int) -> Proposal:
        deadline = time.monotonic() + DEADLINE_S
        while (left := deadline - time.monotonic()) > 0:
            sample = self.proposals.recv(min(left, 0.1))
            if sample is not None and (p := decode(Proposal, sample.payload)).grid_seq >= grid_seq:
                return p
        pytest.fail(f"no proposal for grid {grid_seq} within {DEADLINE_S} s")


def wait_until(predicate: Callable[[], bool]) -> bool:
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


@pytest.fixture
def loop() -> Iterator[Harness]:
    scenario = load_scenario("suite/corridor_2m")  # pvonav's rule: route, static map
    keys = Keys(prefix="t", robot="r0")
    clock = FakeClock()
    with InMemoryBus() as bus:
        ctx = ServiceContext(
            service="pvo_planner",
            args=None,  # type: ignore[arg-type]
            keys=keys,
            bus=bus,
            clock=clock,
            stop=threading.Event(),
            counters=Counters(service="pvo_planner", clock=clock),
            started_ns=clock.now_ns(),
        )
        harness = Harness(
            scenario=scenario,
            keys=keys,
            clock=clock,
            ctx=ctx,
            bus=bus,
            statuses=bus.subscriber(keys.nav_status, capacity=256),
            proposals=bus.subscriber(keys.proposal, capacity=256),
        )
        thread = threading.Thread(
            target=plan, kwargs={"ctx": ctx, "scenario": scenario, "config": PlannerConfig()}
        )
        thread.start()
        try:
            assert wait_until(lambda: keys.liveliness("pvo_planner") in bus.network.alive_keys())
            yield harness
        finally:
            ctx.stop.set()
            thread.join(timeout=DEADLINE_S)
        assert not thread.is_alive()


def test_the_loop_follows_goals_and_reports_each_state(loop: Harness) -> None:
    start = loop.scenario.robot.start_m
    first = loop.status(lambda s: True)
    assert (first.state, first.goal_seq, first.goal_m) == ("idle", SCENARIO_GOAL_SEQ, GOAL)
    assert first.remaining_m == math.inf

    # The scenario's goal, along the corridor (11 m of route); the first grid is no stall.
    loop.grid(start)
    moving = loop.status(lambda s: s.state != "idle")
    assert (moving.state, moving.goal_seq) == ("moving", SCENARIO_GOAL_SEQ)
    assert moving.remaining_m == pytest.approx(11.0, abs=0.5)

    # A goal beside the start: the next proposal heads east, and the status follows it.
    east = (2.2, start[1])
    seq = loop.goal(east)
    loop.grid(start)
    redirected = loop.status(lambda s: s.goal_seq == seq)
    assert (redirected.state, redirected.goal_m) == ("moving", east)
    assert redirected.remaining_m == pytest.approx(2.2, abs=0.3)
    proposal = loop.proposal_after(loop.grid_seq - 1)
    vx, vy = proposal.velocity_mps
    assert vx > 0.0 and abs(vy) < vx, proposal.velocity_mps

    # There: arrived, for that goal.
    loop.grid((2.05, start[1]))
    arrived = loop.status(lambda s: s.state == "arrived")
    assert (arrived.goal_seq, arrived.since_ns) == (seq, loop.clock.wall_ns())

    # A repeat of the goal followed changes nothing (the status a period later is the
    # same state since the same time); an older one and a malformed one are refused.
    loop.goal(east, seq=seq)
    loop.goal((0.0, 0.0), seq=seq - 1)
    loop.bus.publisher(loop.keys.goal).put(b"\x00not a goal")
    assert wait_until(lambda: loop.ctx.counters.rejected == 2)
    loop.clock.advance_s(NAV_STATUS_PERIOD_S)
    loop.grid((2.1, start[1]))
    held = loop.status(lambda s: s.seq > arrived.seq)
    assert (held.state, held.goal_seq, held.since_ns) == ("arrived", seq, arrived.since_ns)

    # A new goal: moving again, from where it stands.
    back = (0.0, start[1])
    seq = loop.goal(back)
    loop.grid((2.1, start[1]))
    again = loop.status(lambda s: s.goal_seq == seq)
    assert (again.state, again.goal_m) == ("moving", back)
    assert loop.proposal_after(loop.grid_seq - 1).velocity_mps[0] < 0.0

    # A goal in the wall: no route to it.
    seq = loop.goal((1.25, 0.0))
    loop.grid((2.1, start[1]))
    blocked = loop.status(lambda s: s.goal_seq == seq)
    assert blocked.state == "blocked"
    assert blocked.remaining_m == pytest.approx(math.hypot(0.85, 5.5), abs=0.2)

    # A reachable goal, and no progress for the stall timeout: stalled.
    seq = loop.goal(GOAL)
    loop.grid((2.1, start[1]))
    assert loop.status(lambda s: s.goal_seq == seq).state == "moving"
    loop.clock.advance_s(loop.scenario.planner.stall_timeout_s)
    loop.grid((2.1, start[1]))
    stalled = loop.status(lambda s: s.state != "moving")
    assert (stalled.state, stalled.goal_seq) == ("stalled", seq)


def test_a_goal_before_any_grid_is_confirmed_idle(loop: Harness) -> None:
    seq = loop.goal((1.0, -5.0))
    idle = loop.status(lambda s: s.goal_seq == seq)
    assert (idle.state, idle.goal_m, idle.remaining_m) == ("idle", (1.0, -5.0), math.inf)
    loop.grid(loop.scenario.robot.start_m)
    assert loop.status(lambda s: s.state != "idle").state == "moving"
    # No grid for longer than the planner takes a grid to be fresh: idle again.
    loop.clock.advance_s(PlannerConfig().max_grid_age_s + 0.1)
    stale = loop.status(lambda s: s.state == "idle")
    assert stale.goal_seq == seq
