"""Fault injection into the distributed stack: the supervisor brakes on any fault.

Real processes, real Zenoh (each stack on its own loopback router port and key
prefix), the realtime clock, and the crossroad with a long south corridor
(``conftest.long_crossroad``): the robot drives at full speed for tens of
seconds, so each fault is injected while it moves (> 0.5 m/s) far from any
obstacle it could hit when it stops. For each fault the test checks:

1. the supervisor's braking starts within its deadline: the first ``cmd_vel``
   with ``braking`` and the fault's cause as ``reason``, timed from the
   injection to its arrival at the test's session;
2. the robot stops without collision: in the simulator's ground truth its
   speed never rises once braking began and reaches zero within the time the
   robot's deceleration needs, and no step collides;
3. the stop is logged with its cause (``stop: state braking, cause <cause>``
   in supervisor.log with a wall time after the injection, or the simulator's
   ``fault deadman``).

Deadlines come from ``deploy/services/*.toml`` and ``deploy/zenoh/peer.json5``
(see ``conftest``); ``SLACK_S`` absorbs scheduling on a loaded two-core machine.

Most faults share one stack (``moving_stack``), injected one after the other:
each test waits for the robot to be driven again at speed before it injects
its fault, so each holds on its own and any subset runs. The supervisor kill
is last (nothing restarts it). The estimator hang needs sensor input, the scan
cut a relay in front of the simulator, and the start-up without a planner a
stack of its own.
"""

from __future__ import annotations

import itertools
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from services.launcher.stack import Stack, StackOptions
from shared.auth import AuthError, CommandSigner, load_key, new_nonce
from shared.bus import Publisher, Sample
from shared.clock import NS_PER_S
from shared.command_gate import CommandSealer, CommandVerifier
from shared.messages import (
    EStop,
    GroundTruth,
    Odometry,
    Proposal,
    Twist,
    decode,
    encode,
    quaternion_from_yaw,
)
from shared.scenario import Scenario

from .conftest import (
    BLOCK_WAIT_S,
    LEASE_S,
    SIM_CONFIG,
    SLACK_S,
    SUPERVISOR_CONFIG,
    TICK_S,
    Observed,
    Received,
    SessionTap,
    fault_lines,
    identity_bus,
    identity_sealer,
    kill,
    log_time_ns,
    long_crossroad,
    observed_stack,
    publish_proposal,
    raw_identity_bus,
    sim_config_file,
    speed_mps,
    unique_prefix,
    wait_for_stop_log,
    wait_until,
)

pytestmark = pytest.mark.system

logger = logging.getLogger(__name__)

RESUME_AFTER_VALID = SUPERVISOR_CONFIG.resume_after_valid


# --- checks shared by every fault ------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Braked:
    """The first braking command with the fault's cause, and the injection it answers."""

    injected_mono_ns: int
    injected_wall_ns: int
    latency_s: float  # injection -> arrival of that command at the test's session
    command: Twist
    index: int  # of that command in the test's CommandLog
    truth_at_injection: GroundTruth


def _commands_text(items: list[Received]) -> str:
    return "; ".join(
        f"{'brake' if r.message.braking else 'run'}({r.message.reason or 'forwarding'})"
        for r in items[:12]
    )


def inject_expecting_braking(
    obs: Observed,
    inject: Callable[[], None],
    *,
    cause: str,
    deadline_s: float,
    prepare: Callable[[], None] | None = None,
) -> Braked:
    """Wait until the robot is driven at speed, ``prepare``, inject the fault, and check (1)."""
    truth = obs.wait_moving()
    if prepare is not None:
        prepare()
    mark = obs.commands.mark()
    injected_wall_ns = time.time_ns()
    injected_mono_ns = time.monotonic_ns()
    inject()
    got = obs.commands.wait_for(
        lambda r: r.message.braking and r.message.reason == cause,
        start=mark,
        timeout_s=deadline_s + SLACK_S + 2.0,
    )
    assert got is not None, (
        f"no braking command with cause {cause!r}; commands after the injection: "
        f"{_commands_text(obs.commands.since(mark))}"
    )
    latency_s = (got.mono_ns - injected_mono_ns) / NS_PER_S
    logger.info(
        "braking (%s) %.3f s after the fault (deadline %.3f s)", cause, latency_s, deadline_s
    )
    assert latency_s <= deadline_s + SLACK_S, (
        f"braking ({cause}) began {latency_s:.3f} s after the fault, deadline {deadline_s:.3f} s "
        f"(+ {SLACK_S} s slack)"
    )
    return Braked(
        injected_mono_ns=injected_mono_ns,
        injected_wall_ns=injected_wall_ns,
        latency_s=latency_s,
        command=got.message,
        index=obs.commands.index_of(got),
        truth_at_injection=truth,
    )


def rest_deadline_s(scenario: Scenario, *, speed_mps_: float) -> float:
    """How long the robot needs to stop from ``speed_mps_`` once the commands brake.

    The simulator lets the velocity change by ``accel_max * step_s`` per step
    (the supervisor's own ramp is steeper); one step more for the step under
    way when the first braking command arrives.
    """
    accel_mps2 = min(scenario.robot.accel_max_mps2)
    step_s = scenario.planner.step_s
    return speed_mps_ / accel_mps2 + 2 * step_s


def speeds_between(obs: Observed, *, start_wall_ns: int, end_wall_ns: int) -> list[float]:
    """The robot's speed in the ground truths stamped in ``[start, end]``, in step order."""
    return [
        speed_mps(t.robot_velocity_mps)
        for t in obs.truths()
        if start_wall_ns <= t.stamp_ns <= end_wall_ns
    ]


def assert_never_speeds_up(speeds: list[float], *, what: str) -> None:
    rises = [(a, b) for a, b in itertools.pairwise(speeds) if b > a + 1e-9]
    assert not rises, f"the robot sped up {what}: {rises} in {speeds}"


def expect_robot_stops(
    obs: Observed, braked: Braked, *, scenario: Scenario, wait_s: float = 2.0
) -> GroundTruth:
    """Check (2): from the braking command on the robot slows to rest, no collision.

    The deadline holds on the ground truth's stamps (when the simulator took
    the step); ``wait_s`` more is allowed for them to arrive.
    """
    start_ns = braked.command.stamp_ns
    speed = max(speed_mps(braked.truth_at_injection.robot_velocity_mps), 0.0)
    deadline_s = rest_deadline_s(scenario, speed_mps_=max(speed, *scenario.robot.velocity_max_mps))
    rest = obs.wait_at_rest(since_wall_ns=start_ns, timeout_s=deadline_s + SLACK_S + wait_s)
    assert rest is not None, (
        f"robot not at rest {deadline_s + SLACK_S + wait_s:.1f} s after braking began; speeds "
        f"{speeds_between(obs, start_wall_ns=start_ns, end_wall_ns=time.time_ns())}"
    )
    took_s = (rest.stamp_ns - start_ns) / NS_PER_S
    logger.info("at rest %.3f s after braking began (deadline %.3f s)", took_s, deadline_s)
    assert took_s <= deadline_s + SLACK_S, (
        f"robot at rest {took_s:.2f} s after braking began, deadline {deadline_s:.2f} s"
    )
    # The first truth after the braking command may still carry the step begun before it.
    speeds = speeds_between(obs, start_wall_ns=start_ns, end_wall_ns=rest.stamp_ns)[1:]
    assert_never_speeds_up(speeds, what="while braking")
    assert not obs.collisions(), f"collision at steps {obs.collisions()}"
    return rest


def expect_slowed_until_resumed(obs: Observed, braked: Braked, *, what: str) -> None:
    """For a one-off fault that clears by itself: from the braking command until the
    supervisor forwards again, the robot only slows down (and does slow), no collision."""
    resumed = obs.commands.wait_for(
        lambda r: not r.message.braking, start=braked.index, timeout_s=5.0
    )
    assert resumed is not None, "the supervisor did not resume after a one-off fault"
    # The supervisor's own ramp to zero, whatever the proposals say, until it forwards again.
    ramp = [speed_mps(c.message.linear_mps) for c in obs.commands.snapshot()[braked.index :]]
    ramp = ramp[: obs.commands.index_of(resumed) - braked.index]
    assert_never_speeds_up(ramp, what=f"in the braking commands {what}")
    start_ns, end_ns = braked.command.stamp_ns, resumed.message.stamp_ns
    assert wait_until(lambda: obs.truths_since(end_ns) != [], timeout_s=3.0)
    speeds = speeds_between(obs, start_wall_ns=start_ns, end_wall_ns=end_ns)
    assert speeds[1:], f"no ground truth while braking ({what})"
    assert_never_speeds_up(speeds[1:], what=what)
    assert min(speeds) < speed_mps(braked.truth_at_injection.robot_velocity_mps), (
        f"the robot did not slow {what}: {speeds}"
    )
    assert not obs.collisions(), f"collision at steps {obs.collisions()}"


def expect_stop_logged(
    obs: Observed, braked: Braked, *, cause: str, state: str = "braking"
) -> dict[str, str]:
    """Check (3): supervisor.log has ``stop: state <state>, cause <cause>`` after the injection."""
    line = wait_for_stop_log(
        obs.log_path("supervisor"), cause=cause, since_wall_ns=braked.injected_wall_ns
    )
    assert line is not None, f"no 'stop: ... cause {cause}' in {obs.log_path('supervisor')}"
    assert line["state"] == state, f"stop logged as {line}, expected state {state}"
    logged_s = (int(line["wall_ns"]) - braked.injected_wall_ns) / NS_PER_S
    assert 0.0 <= logged_s <= braked.latency_s + SLACK_S, f"stop logged {logged_s:.3f} s after"
    return line


def latest_state_counters(obs: Observed) -> int:
    """Proposals the supervisor has accepted, from its latest state message."""
    states = obs.states.snapshot()
    assert states, "no supervisor state heard yet"
    return int(states[-1].message.num_proposals)


def expect_resumes_after_fresh_proposals(
    obs: Observed,
    *,
    since_wall_ns: int,
    state_mark: int,
    command_mark: int,
    accepted_before: int | None,
    timeout_s: float,
) -> Received:
    """Motion resumes only after ``resume_after_valid`` fresh valid proposals since the event.

    The supervisor's own counters (its state messages) must show that many
    accepted between the event and the state turning ``running``; the first
    forwarded command must answer a proposal made after the event; and until
    then the robot must not move.
    """
    resumed = obs.commands.wait_for(
        lambda r: not r.message.braking, start=command_mark, timeout_s=timeout_s
    )
    assert resumed is not None, f"motion did not resume within {timeout_s} s"
    # The state message follows the command that changed it.
    got = obs.states.wait_for(
        lambda s: s.message.state == "running", start=state_mark, timeout_s=2.0
    )
    states = [s.message for s in obs.states.since(state_mark)]
    assert got is not None, f"no 'running' state after the event: {states}"
    running = got.message
    # Between the event and running: stopped or braking (an e-stop state may still be
    # in flight when the release is sent).
    before = [s for s in states[: states.index(running)] if s.state != "estop"]
    assert before, f"running at once after the event: {states}"
    assert all(s.state in ("braking", "stopped") for s in before), states
    if accepted_before is None:  # the counters when the supervisor took the event
        accepted_before = before[0].num_proposals
    accepted = running.num_proposals - accepted_before
    assert accepted >= RESUME_AFTER_VALID, (
        f"resumed after {accepted} accepted proposals, needs {RESUME_AFTER_VALID}"
    )
    # The proposal may reach this session after the command it caused (two links, two
    # receive threads): wait for it rather than read the log at once.
    forwarded = obs.proposals.wait_for(
        lambda p: (
            p.message.seq == resumed.message.source_seq and p.message.stamp_ns >= since_wall_ns
        ),
        timeout_s=2.0,
    )
    assert forwarded is not None, (
        f"the first command after the event forwards proposal {resumed.message.source_seq}, "
        "which was not made after the event"
    )
    moving_before = [
        s
        for s in speeds_between(
            obs, start_wall_ns=since_wall_ns, end_wall_ns=resumed.message.stamp_ns
        )
        if s > 0.0
    ]
    assert not moving_before, f"the robot moved before the supervisor resumed: {moving_before}"
    return resumed


# --- the shared stack ----------------------------------------------------------------------


@dataclass(slots=True)
class SharedStack:
    obs: Observed
    scenario: Scenario
    supervisor_alive: bool = True

    def ready(self) -> Observed:
        assert self.supervisor_alive, "the supervisor was killed by an earlier test"
        assert not self.obs.collisions(), f"collision at steps {self.obs.collisions()}"
        return self.obs


@pytest.fixture(scope="module")
def moving_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedStack]:
    """Simulator, planner and supervisor on the long crossroad, realtime, perfect input."""
    folder = tmp_path_factory.mktemp("faults")
    path = folder / "crossroad_long.toml"
    scenario = long_crossroad(path)
    with observed_stack(scenario, path, run_dir=folder / "run") as obs:
        yield SharedStack(obs=obs, scenario=scenario)


def test_planner_killed_brakes_and_restart_needs_fresh_proposals(
    moving_stack: SharedStack,
) -> None:
    """Faults 1 and 10: SIGKILL the planner, then start a new one."""
    obs = moving_stack.ready()
    stack = obs.stack
    cause = "liveliness_lost:pvo_planner"
    braked = inject_expecting_braking(
        obs, lambda: kill(stack, "pvo_planner"), cause=cause, deadline_s=LEASE_S + TICK_S
    )
    rest = expect_robot_stops(obs, braked, scenario=moving_stack.scenario)
    expect_stop_logged(obs, braked, cause=cause)

    # No planner: the robot stays at rest.
    wait_until(lambda: (obs.latest_truth() or rest).step >= rest.step + 3, timeout_s=5.0)
    assert all(
        s == 0.0
        for s in speeds_between(obs, start_wall_ns=rest.stamp_ns, end_wall_ns=time.time_ns())
    ), "the robot moved with no planner"

    # A new planner: its seq starts again at 0, and motion resumes only once
    # resume_after_valid of its proposals have been accepted.
    accepted_before = latest_state_counters(obs)
    state_mark, command_mark, proposal_mark = (
        obs.states.mark(),
        obs.commands.mark(),
        obs.proposals.mark(),
    )
    restarted_wall_ns = time.time_ns()
    stack.start("pvo_planner")
    resumed = expect_resumes_after_fresh_proposals(
        obs,
        since_wall_ns=restarted_wall_ns,
        state_mark=state_mark,
        command_mark=command_mark,
        accepted_before=accepted_before,
        timeout_s=60.0,
    )
    new_seqs = [p.message.seq for p in obs.proposals.since(proposal_mark)]
    assert new_seqs and new_seqs[0] == 0, f"the new planner's seqs: {new_seqs[:10]}"
    assert resumed.message.source_seq >= RESUME_AFTER_VALID - 1, (
        f"resumed on the new planner's proposal {resumed.message.source_seq}"
    )


def test_estop_latches_and_release_needs_fresh_proposals(moving_stack: SharedStack) -> None:
    """Fault 9: e-stop engaged while moving, held while proposals keep coming, released."""
    obs = moving_stack.ready()
    # The operator's session (as `pvonav estop` and `release` join): its e-stops sealed.
    with (
        identity_bus(obs.stack, "operator") as operator,
        operator.publisher(obs.stack.keys.estop) as estop,
    ):

        def engage() -> None:
            message = EStop(seq=0, stamp_ns=time.time_ns(), engaged=True, source="test_faults")
            estop.put(encode(message))

        # The supervisor answers an e-stop at once, not at its next watchdog tick.
        braked = inject_expecting_braking(obs, engage, cause="estop", deadline_s=TICK_S)
        rest = expect_robot_stops(obs, braked, scenario=moving_stack.scenario)
        expect_stop_logged(obs, braked, cause="estop", state="estop")

        # Held: proposals keep coming, every command brakes, the robot stays at rest.
        hold_wall_ns = time.time_ns()
        proposal_mark, command_mark = obs.proposals.mark(), obs.commands.mark()
        assert wait_until(
            lambda: len(obs.proposals.since(proposal_mark)) >= RESUME_AFTER_VALID + 2,
            timeout_s=5.0,
        ), "the planner stopped proposing during the e-stop"
        held = obs.commands.since(command_mark)
        assert held and all(c.message.braking and c.message.reason == "estop" for c in held), (
            f"commands during the e-stop: {_commands_text(held)}"
        )
        still = speeds_between(obs, start_wall_ns=rest.stamp_ns, end_wall_ns=time.time_ns())
        assert still and all(s == 0.0 for s in still), f"speeds while held: {still}"
        assert hold_wall_ns >= rest.stamp_ns

        # Released: braking/stopped first, running only after fresh valid proposals.
        state_mark, command_mark = obs.states.mark(), obs.commands.mark()
        released_wall_ns = time.time_ns()
        # A release must be signed with the command key (anyone may engage).
        signer = CommandSigner(load_key(obs.stack.key_file))
        sniffed = signer.sign(
            encode(
                EStop(
                    seq=1,
                    stamp_ns=released_wall_ns,
                    engaged=False,
                    source="test_faults",
                    nonce=new_nonce(),
                )
            )
        )
        estop.put(sniffed)
        expect_resumes_after_fresh_proposals(
            obs,
            since_wall_ns=released_wall_ns,
            state_mark=state_mark,
            command_mark=command_mark,
            accepted_before=None,
            timeout_s=5.0,
        )

        # Engaged again: the release sniffed above, replayed, does not release it (it is
        # stale, and its nonce was used).
        inject_expecting_braking(obs, engage, cause="estop", deadline_s=TICK_S)
        state_mark = obs.states.mark()
        estop.put(sniffed)
        left = wait_until(
            lambda: any(s.message.state != "estop" for s in obs.states.since(state_mark)),
            timeout_s=1.0,
        )
        assert not left, "a replayed e-stop release was accepted"
        # A fresh release does, for the tests after this one.
        release_until_out_of_estop(obs, estop, signer)


FLOOD_MESSAGES = 20_000
FLOOD_MAX_S = 3.0
RSS_GROWTH_MAX_MB = 50.0


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


def test_an_estop_gets_through_a_flood(moving_stack: SharedStack) -> None:
    """A flood of odometry and e-stop messages (20k, as fast as one client sends them,
    at most 3 s): the first e-stop brakes within a tick, the supervisor's memory stays
    bounded, and it answers the flood with no more than one command per tick."""
    obs = moving_stack.ready()
    assert obs.stack.bus is not None
    supervisor_pid = obs.stack.processes["supervisor"].popen.pid
    odometry = encode(
        Odometry(
            seq=0,
            stamp_ns=0,
            frame_id="odom",
            child_frame_id="base_link",
            position_m=(0.0, 0.0, 0.0),
            orientation_xyzw=quaternion_from_yaw(0.0),
            linear_mps=(0.0, 0.0, 0.0),
            angular_radps=(0.0, 0.0, 0.0),
        )
    )
    engage = encode(EStop(seq=0, stamp_ns=time.time_ns(), engaged=True, source="flood"))
    keys = obs.stack.keys
    # Each message sealed by a producer its key allows (odometry: a sensor driver's, the
    # simulator's own being another; e-stops: the operator's), before the flood: it goes
    # out as fast as one client puts them, not as fast as the test signs.
    as_sensors, as_operator = (
        identity_sealer(obs.stack, "sensors"),
        identity_sealer(obs.stack, "operator"),
    )
    pairs = [
        (as_sensors.seal(keys.odometry, odometry), as_operator.seal(keys.estop, engage))
        for _ in range(FLOOD_MESSAGES // 2)
    ]
    rss_before_mb = _rss_mb(supervisor_pid)
    flooded = threading.Event()
    sent = [0]
    with (
        raw_identity_bus(obs.stack, "sensors") as sensors,
        raw_identity_bus(obs.stack, "operator") as operator,
        sensors.publisher(keys.odometry) as odom_pub,
        operator.publisher(keys.estop) as estop_pub,
    ):

        def flood() -> None:
            deadline = time.monotonic() + FLOOD_MAX_S
            for sealed_odometry, sealed_engage in pairs:
                if time.monotonic() >= deadline:
                    break
                odom_pub.put(sealed_odometry)
                estop_pub.put(sealed_engage)
                sent[0] += 2
            flooded.set()

        worker = threading.Thread(target=flood, daemon=True)
        command_mark = obs.commands.mark()
        started_wall_ns = time.time_ns()
        braked = inject_expecting_braking(obs, worker.start, cause="estop", deadline_s=TICK_S)
        assert flooded.wait(FLOOD_MAX_S + 5.0), "the flood did not end"
        worker.join(5.0)
        ended_wall_ns = time.time_ns()
    flood_s = (ended_wall_ns - started_wall_ns) / NS_PER_S
    rss_growth_mb = _rss_mb(supervisor_pid) - rss_before_mb
    logger.info(
        "flood: %d messages in %.2f s, brake %.3f s after its start, supervisor RSS %+.1f MB",
        sent[0],
        flood_s,
        braked.latency_s,
        rss_growth_mb,
    )
    assert rss_growth_mb < RSS_GROWTH_MAX_MB, f"supervisor RSS grew {rss_growth_mb:.0f} MB"
    commands = [
        c
        for c in obs.commands.since(command_mark)
        if started_wall_ns <= c.message.stamp_ns <= ended_wall_ns
    ]
    ticks = flood_s / TICK_S
    proposals = [
        p
        for p in obs.proposals.snapshot()
        if started_wall_ns <= p.message.stamp_ns <= ended_wall_ns
    ]
    # One command a tick, and one answering each of the planner's proposals.
    assert len(commands) <= ticks + len(proposals) + 3, (
        f"{len(commands)} commands in a {flood_s:.2f} s flood ({len(proposals)} proposals)"
    )
    rest = expect_robot_stops(obs, braked, scenario=moving_stack.scenario)
    assert rest is not None
    # Released (fresh, signed, repeated as `pvonav release` does while the flood's backlog
    # drains): motion resumes on fresh proposals, as after any e-stop.
    signer = CommandSigner(load_key(obs.stack.key_file))
    with (
        identity_bus(obs.stack, "operator") as releasing,
        releasing.publisher(keys.estop) as estop_pub,
    ):
        release_until_out_of_estop(obs, estop_pub, signer)


def release_until_out_of_estop(obs: Observed, estop: Publisher, signer: CommandSigner) -> None:
    """Send fresh signed releases every 0.2 s (at most 5 s) until the supervisor leaves the
    e-stop, then check that motion resumes only on fresh proposals."""
    state_mark, command_mark = obs.states.mark(), obs.commands.mark()
    released_wall_ns = time.time_ns()
    deadline = time.monotonic() + 5.0
    for seq in itertools.count(1):
        release = EStop(
            seq=seq, stamp_ns=time.time_ns(), engaged=False, source="test_faults", nonce=new_nonce()
        )
        estop.put(signer.sign(encode(release)))
        out = wait_until(
            lambda: any(s.message.state != "estop" for s in obs.states.since(state_mark)),
            timeout_s=0.2,
        )
        if out or time.monotonic() > deadline:
            break
    expect_resumes_after_fresh_proposals(
        obs,
        since_wall_ns=released_wall_ns,
        state_mark=state_mark,
        command_mark=command_mark,
        accepted_before=None,
        timeout_s=10.0,
    )


class _TappedPublisher:
    """A raw publisher whose payloads go out sealed in a tapped producer's session."""

    def __init__(self, inner: Publisher, tap: SessionTap) -> None:
        self._inner = inner
        self._tap = tap
        self.skip = 0  # counters to leave out before the next one (then none)

    @property
    def key(self) -> str:
        return self._inner.key

    def put(self, payload: bytes) -> None:
        self._inner.put(self._tap.seal(payload, skip=self.skip))
        self.skip = 0

    def matched(self) -> bool:
        return self._inner.matched()

    def close(self) -> None:
        self._inner.close()

    def __enter__(self) -> _TappedPublisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def test_stale_proposal_burst_is_refused_and_brakes(moving_stack: SharedStack) -> None:
    """Fault 6: a burst of proposals stamped 1 s ago (a stall, then delivered together).

    The burst is the planner's own (in its session: ``SessionTap``), as a stall would
    deliver it; its next few proposals, whose counters the burst took, are replays then.
    """
    obs = moving_stack.ready()
    burst = 5
    keys = obs.stack.keys
    with (
        SessionTap(obs.stack, "pvo_planner", keys.proposal) as planner,
        raw_identity_bus(obs.stack, "pvo_planner") as session,
        session.publisher(keys.proposal) as raw,
    ):
        burst_seqs: list[int] = []
        rejected_before: list[int] = []
        publisher = _TappedPublisher(raw, planner)

        def count_rejections() -> None:
            # Right after one of the planner's: the burst takes the counters after it.
            assert planner.next_payload(timeout_s=2.0) is not None, "no planner proposal"
            rejected_before.append(obs.states.snapshot()[-1].message.num_rejected)

        def deliver_burst() -> None:
            # Sequence numbers ahead of the planner's, so only the stamp is wrong.
            base = max(p.message.seq for p in obs.proposals.snapshot()) + 1000
            stamp_ns = time.time_ns() - NS_PER_S
            publisher.skip = 1  # room for the planner's next, in flight: before, or refused
            for i in range(burst):
                publish_proposal(
                    publisher, seq=base + i, stamp_ns=stamp_ns, velocity_mps=(1.0, 1.0)
                )
                burst_seqs.append(base + i)

        cause = "invalid_proposal:stamp_too_old"
        # Each proposal is checked as it arrives: braking from the command that follows it.
        braked = inject_expecting_braking(
            obs, deliver_burst, cause=cause, deadline_s=TICK_S, prepare=count_rejections
        )
    expect_stop_logged(obs, braked, cause=cause)
    assert wait_until(
        lambda: obs.states.snapshot()[-1].message.num_rejected >= rejected_before[0] + burst,
        timeout_s=3.0,
    ), "the supervisor did not count every proposal of the burst as rejected"
    # The planner's next fresh proposals bring the robot back; until then it slows.
    expect_slowed_until_resumed(obs, braked, what="after the burst")
    forwarded = [c.message for c in obs.commands.snapshot() if c.message.source_seq in burst_seqs]
    assert not forwarded, f"commands forwarding the stale burst: {forwarded}"


def test_no_safe_velocity_brakes_at_once(moving_stack: SharedStack) -> None:
    """Fault 7: a proposal marked braking (the planner found no safe velocity), in the
    planner's own session (``SessionTap``): the planner itself says so."""
    obs = moving_stack.ready()
    keys = obs.stack.keys
    with (
        SessionTap(obs.stack, "pvo_planner", keys.proposal) as planner,
        raw_identity_bus(obs.stack, "pvo_planner") as session,
        session.publisher(keys.proposal) as raw,
    ):
        publisher = _TappedPublisher(raw, planner)
        latest_seq: list[int] = []
        sent_wall_ns: list[int] = []

        def after_a_planner_proposal() -> None:
            # Right after a planner proposal, with the next seq and the next counter: the
            # planner's own next one (the same counter, the same seq) is then refused as a
            # replay, and the ones after count.
            latest = planner.next_payload(timeout_s=2.0)
            assert latest is not None, "no planner proposal"
            latest_seq.append(decode(Proposal, latest).seq)

        def propose_braking() -> None:
            sent_wall_ns.append(time.time_ns())
            # Its velocity would keep the robot going: the supervisor must ramp on its own.
            publish_proposal(
                publisher,
                seq=latest_seq[0] + 1,
                stamp_ns=sent_wall_ns[0],
                velocity_mps=(0.0, 2.5),
                braking=True,
            )

        cause = "no_safe_velocity"
        braked = inject_expecting_braking(
            obs,
            propose_braking,
            cause=cause,
            deadline_s=TICK_S,
            prepare=after_a_planner_proposal,
        )
    expect_stop_logged(obs, braked, cause=cause)
    # The next command brakes: at most what the loop was already sending comes between (the
    # answer to an event it had taken, and the tick due with it: two commands 0.5 ms apart
    # were seen on a loaded machine).
    after = [c.message for c in obs.commands.snapshot() if c.message.stamp_ns >= sent_wall_ns[0]]
    index = next(i for i, c in enumerate(after) if c.seq == braked.command.seq)
    assert index <= 2, f"braking only from command {index} after the proposal: {after[:index]}"
    expect_slowed_until_resumed(obs, braked, what="after the no-safe-velocity proposal")


def test_hung_planner_caught_by_proposal_watchdog(moving_stack: SharedStack) -> None:
    """Fault 2: SIGSTOP the planner; its liveliness stays up, the proposal timeout brakes."""
    obs = moving_stack.ready()
    stack = obs.stack
    cause = "proposal_timeout"
    try:
        braked = inject_expecting_braking(
            obs,
            lambda: stack.signal("pvo_planner", signal.SIGSTOP),
            cause=cause,
            deadline_s=SUPERVISOR_CONFIG.proposal_timeout_s + TICK_S,
        )
        assert "pvo_planner" in stack.alive(), "the planner's liveliness went: not a hang"
        # The simulator publishes its grid with congestion control "block": once the hung
        # planner's receive buffers are full it blocks there, mid-step, until Zenoh drops
        # the planner's link (the lease). The steps it took are stamped when taken, so the
        # deadline holds on their stamps; they may only arrive that late.
        expect_robot_stops(
            obs, braked, scenario=moving_stack.scenario, wait_s=LEASE_S + BLOCK_WAIT_S
        )
        expect_stop_logged(obs, braked, cause=cause)
    finally:
        stack.signal("pvo_planner", signal.SIGCONT)


def test_supervisor_killed_deadman_stops_the_robot(moving_stack: SharedStack) -> None:
    """Fault 5: SIGKILL the supervisor; the simulator's dead-man timeout stops the robot."""
    obs = moving_stack.ready()
    stack, scenario = obs.stack, moving_stack.scenario
    truth = obs.wait_moving()
    killed_wall_ns = time.time_ns()
    kill(stack, "supervisor")
    moving_stack.supervisor_alive = False
    # The last command is followed for deadman_timeout_s (to the next step), then the
    # robot decelerates at its limit.
    step_s = scenario.planner.step_s
    deadline_s = (
        SIM_CONFIG.deadman_timeout_s
        + step_s
        + rest_deadline_s(scenario, speed_mps_=max(scenario.robot.velocity_max_mps))
    )
    rest = obs.wait_at_rest(since_wall_ns=killed_wall_ns, timeout_s=deadline_s + SLACK_S + 2.0)
    assert rest is not None, "the robot did not stop after the supervisor died"
    took_s = (rest.stamp_ns - killed_wall_ns) / NS_PER_S
    logger.info("dead-man: at rest %.3f s after the kill (deadline %.3f s)", took_s, deadline_s)
    assert took_s <= deadline_s + SLACK_S, f"at rest {took_s:.2f} s after, deadline {deadline_s}"
    speeds = speeds_between(obs, start_wall_ns=killed_wall_ns, end_wall_ns=rest.stamp_ns)[1:]
    assert_never_speeds_up(speeds, what="after the supervisor died")
    assert not obs.collisions(), f"collision at steps {obs.collisions()}"
    # It stays at rest.
    wait_until(lambda: (obs.latest_truth() or rest).step >= rest.step + 3, timeout_s=5.0)
    after = speeds_between(obs, start_wall_ns=rest.stamp_ns, end_wall_ns=time.time_ns())
    assert len(after) >= 3 and all(s == 0.0 for s in after), f"speeds after rest: {after}"

    sim_log = obs.log_path("sensor_sim")
    assert wait_until(
        lambda: bool(fault_lines(sim_log, cause="deadman")), timeout_s=3.0, poll_s=0.05
    ), f"no 'fault deadman' in {sim_log}"
    line = fault_lines(sim_log, cause="deadman")[-1]
    logged_ns = log_time_ns(str(line["time"]))
    assert logged_ns >= killed_wall_ns - NS_PER_S // 100, f"dead-man logged before the kill: {line}"
    detail = str(line["detail"])
    step = int(detail.rsplit(" ", 1)[-1])
    assert truth.step <= step <= rest.step, f"dead-man at step {step}: {line}"


# --- faults that need a stack of their own ---------------------------------------------------


def test_hung_estimator_stale_grid_brakes(tmp_path: Path) -> None:
    """Fault 3: SIGSTOP the estimator (sensor input): the grid goes stale."""
    path = tmp_path / "crossroad_long_sensor.toml"
    scenario = long_crossroad(path, input_mode="sensor")
    with observed_stack(scenario, path, run_dir=tmp_path / "run") as obs:
        stack = obs.stack
        cause = "grid_stale"
        try:
            braked = inject_expecting_braking(
                obs,
                lambda: stack.signal("bof_estimator", signal.SIGSTOP),
                cause=cause,
                deadline_s=SUPERVISOR_CONFIG.grid_timeout_s + TICK_S,
            )
            assert "bof_estimator" in stack.alive(), "the estimator's liveliness went"
            expect_robot_stops(obs, braked, scenario=scenario)
            expect_stop_logged(obs, braked, cause=cause)
        finally:
            stack.signal("bof_estimator", signal.SIGCONT)


@dataclass(slots=True)
class _Relay:
    cut: threading.Event
    forwarded_after_cut: dict[str, int]
    lock: threading.Lock


@contextmanager
def scan_cutting_relay(obs: Observed, *, sim_stack: Stack) -> Iterator[_Relay]:
    """Forward the simulator's topics from its own stack (``sim_stack``: a router, keys and
    credentials of its own) to the observed stack's, and the supervisor's commands back;
    once ``cut`` is set, scans are no longer forwarded and everything else still is.

    On the stack's side the relay is the simulator (its identity, which runs nowhere
    there): what it forwards it has checked (the simulator's seals, on ``sim_stack``'s
    router session) and seals again. The commands it forwards only when the supervisor's
    seal holds (the stack's command key, its key), sealed again for the simulator's key
    with ``sim_stack``'s command key; their ``seq`` and stamps are the supervisor's."""
    keys, sim_keys = obs.stack.keys, sim_stack.keys
    assert obs.stack.bus is not None and sim_stack.bus is not None
    relay = _Relay(cut=threading.Event(), forwarded_after_cut={}, lock=threading.Lock())
    routes = {
        sim_keys.scan: keys.scan,
        sim_keys.odometry: keys.odometry,
        sim_keys.grid: keys.grid,
        sim_keys.ground_truth: keys.ground_truth,
    }
    supervisor_seal = CommandVerifier(load_key(obs.stack.key_file), key_expr=keys.cmd_vel)
    sim_seal = CommandSealer(load_key(sim_stack.key_file), key_expr=sim_keys.cmd_vel)
    with ExitStack() as exits:
        as_sim = exits.enter_context(identity_bus(obs.stack, "sensor_sim"))
        publishers = {
            src: exits.enter_context(as_sim.publisher(dst, block_when_congested=dst == keys.grid))
            for src, dst in routes.items()
        }
        commands = exits.enter_context(sim_stack.bus.publisher(sim_keys.cmd_vel))

        def forward(sample: Sample) -> None:
            key, payload = sample.key, sample.payload
            if relay.cut.is_set():
                if key == sim_keys.scan:
                    return
                with relay.lock:
                    relay.forwarded_after_cut[key] = relay.forwarded_after_cut.get(key, 0) + 1
            publishers[key].put(payload)

        def forward_command(sample: Sample) -> None:
            try:
                opened = supervisor_seal.open(sample.payload)
            except AuthError:
                return
            commands.put(sim_seal.seal(opened.payload))

        for src in routes:
            exits.enter_context(sim_stack.bus.subscribe(src, forward))
        exits.enter_context(obs.stack.bus.subscribe(keys.cmd_vel, forward_command))
        yield relay


def test_scans_stop_brakes(tmp_path: Path) -> None:
    """Fault 4: the scans stop while odometry, grid and ground truth keep coming.

    The simulator cannot be told to stop scanning, so it runs in a stack of its own (its
    own router, key prefix and credentials) and the test relays its topics to the
    stack's (and the commands back), then stops relaying the scans only. The relay stands
    in for the simulator's liveliness on the stack's side (as the simulator's identity)
    and for the planner's and supervisor's on the simulator's (it declares them only once
    those are alive).
    """
    path = tmp_path / "crossroad_long.toml"
    scenario = long_crossroad(path)
    with observed_stack(
        scenario,
        path,
        run_dir=tmp_path / "run",
        services=("supervisor", "pvo_planner"),
    ) as obs:
        stack = obs.stack
        sim_options = StackOptions(
            scenario=scenario,
            scenario_arg=str(path),
            clock=stack.options.clock,
            prefix=unique_prefix(),
            run_dir=tmp_path / "sim_run",
        )
        with ExitStack() as exits:
            sim_stack = exits.enter_context(Stack(sim_options))
            assert sim_stack.bus is not None
            relay = exits.enter_context(scan_cutting_relay(obs, sim_stack=sim_stack))
            # The simulator waits for the planner and the supervisor: alive, on the stack.
            for token in (
                sim_stack.keys.liveliness("pvo_planner"),
                sim_stack.keys.liveliness("supervisor"),
            ):
                exits.enter_context(sim_stack.bus.declare_liveliness(token))
            sim_stack.start("sensor_sim")
            assert sim_stack.wait_alive(["sensor_sim"], timeout_s=60.0), (
                f"the simulator did not come up; see {sim_stack.run_dir}"
            )
            as_sim = exits.enter_context(identity_bus(stack, "sensor_sim"))
            exits.enter_context(as_sim.declare_liveliness(stack.keys.liveliness("sensor_sim")))

            cause = "scan_stale"
            braked = inject_expecting_braking(
                obs,
                relay.cut.set,
                cause=cause,
                deadline_s=SUPERVISOR_CONFIG.scan_timeout_s + TICK_S,
            )
            expect_robot_stops(obs, braked, scenario=scenario)
            expect_stop_logged(obs, braked, cause=cause)
            with relay.lock:
                after = dict(relay.forwarded_after_cut)
            sim_keys = sim_stack.keys
            for key in (sim_keys.odometry, sim_keys.grid, sim_keys.ground_truth):
                assert after.get(key, 0) >= 2, f"only the scans were to stop; relayed {after}"


def test_startup_without_planner_never_moves(tmp_path: Path) -> None:
    """Fault 8: start-up with the planner missing.

    The shipped simulator waits for the planner's liveliness before its first
    step, so with no planner nothing ever moves; this stack's simulator is
    told to wait for the supervisor only (a robot that is already rolling
    when the stack comes up: the crossroad starts at vy = 0.5 m/s). The
    supervisor must hold it: every command brakes, the robot never speeds up
    and comes to rest; once the planner comes, motion starts.
    """
    path = tmp_path / "crossroad_long.toml"
    scenario = long_crossroad(path)
    sim_config = sim_config_file(tmp_path / "sensor_sim.toml", required_services=["supervisor"])
    with observed_stack(
        scenario,
        path,
        run_dir=tmp_path / "run",
        services=("supervisor", "sensor_sim"),
        extra_args={"sensor_sim": ("--config", str(sim_config))},
    ) as obs:
        steps = 10
        assert wait_until(lambda: obs.steps_seen() > steps, timeout_s=30.0), "no steps"
        truths = obs.truths()
        speeds = [speed_mps(t.robot_velocity_mps) for t in truths]
        start_speed = speed_mps(scenario.robot.start_velocity_mps)
        assert truths[0].step == 0 and speeds[0] == pytest.approx(start_speed)
        assert max(speeds) <= start_speed + 1e-9, f"the robot sped up: {speeds}"
        assert_never_speeds_up(speeds, what="with no planner")
        assert speeds[-1] == 0.0, f"not at rest with no planner: {speeds}"
        commands = obs.commands.snapshot()
        assert len(commands) >= steps, f"the supervisor sent {len(commands)} commands"
        running = [c.message for c in commands if not c.message.braking]
        assert not running, f"non-braking commands with no planner: {running[:3]}"
        states = [s.message for s in obs.states.snapshot()]
        assert states and all(s.state == "waiting" for s in states), states
        assert "liveliness:pvo_planner" in states[-1].reason, states[-1].reason
        waiting = [
            line
            for line in obs.log_path("supervisor").read_text().splitlines()
            if "state waiting (waiting for: " in line
        ]
        assert waiting and "liveliness:pvo_planner" in waiting[-1], waiting
        assert not obs.collisions()

        # The planner comes: the supervisor starts forwarding.
        obs.stack.start("pvo_planner")
        obs.wait_moving(timeout_s=60.0)
