"""The supervisor's acceleration envelope over time: a sliding window of one planner step.

Over any window of ``W = step_s`` each axis of the forwarded output (x, y and the
turn rate) may change by at most ``accel_max * W``, however fast proposals come;
a planner at ``1 / step_s`` is still forwarded exactly. Pure core, fake clock.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.supervisor.config import SupervisorConfig
from services.supervisor.supervisor import Command, State, Supervisor, Verdict
from shared.clock import NS_PER_S, FakeClock

MS = 1_000_000
SERVICES = ("sensor_sim", "pvo_planner")
CFG = SupervisorConfig(
    velocity_min_mps=(-2.5, -2.5),
    velocity_max_mps=(2.5, 2.5),
    accel_max_mps2=(5.0, 4.0),  # different per axis, so a mixed-up axis shows
    angular_speed_max_radps=3.0,
    angular_accel_max_radps2=10.0,
    required_services=SERVICES,
    step_s=0.2,
)
W_NS = round(CFG.step_s * NS_PER_S)
ACCELS = (*CFG.accel_max_mps2, CFG.angular_accel_max_radps2)
LIMITS = tuple(a * CFG.step_s for a in ACCELS)  # C = accel_max * W per axis
TOL = CFG.envelope_tolerance
EPS = 1e-9
AXES = ("vx", "vy", "turn")

Output = tuple[float, float, float]  # vx, vy, turn rate


@dataclass(frozen=True, slots=True, kw_only=True)
class FakeProposal:
    seq: int
    stamp_ns: int
    velocity_mps: tuple[float, float]
    frame_id: str
    angular_radps: float = 0.0
    braking: bool = False

    @property
    def scan_stamp_ns(self) -> int:
        return self.stamp_ns


@dataclass(frozen=True, slots=True)
class Sample:
    """The output at one moment: at a tick, or (unchanged) at a proposal's arrival."""

    envelope_ns: int
    output: Output
    state: str
    previous: Output  # the output before this moment
    wall_ns: int
    at_tick: bool


def _output(command: Command) -> Output:
    return (*command.velocity_mps, command.angular_radps)


class Rig:
    """A supervisor with every input up, sampling the output at every tick and proposal.

    ``envelope_ns`` None: realtime (the window runs on the clock); else lockstep's
    simulated time, passed as ``tick(envelope_now_ns=...)``.
    """

    def __init__(self, *, diff_drive: bool, envelope_ns: int | None = None) -> None:
        self.clock = FakeClock(start_ns=10 * NS_PER_S)
        self.sup = Supervisor(CFG, now_ns=self.clock.now_ns())
        self.frame_id = "base_link" if diff_drive else "odom"
        self.envelope_ns = envelope_ns
        self.seq = 0
        self.samples: list[Sample] = []
        self.state: str = State.WAITING
        for service in SERVICES:
            self.sup.on_liveliness(service, alive=True, now_ns=self.clock.now_ns())
        self.inputs()

    def now_envelope_ns(self) -> int:
        return self.clock.now_ns() if self.envelope_ns is None else self.envelope_ns

    def current(self) -> Output:
        return (*self.sup.output_mps, self.sup.output_radps)

    def inputs(self) -> None:
        now, wall = self.clock.now_ns(), self.clock.wall_ns()
        self.sup.on_grid(seq=0, stamp_ns=wall, now_ns=now, wall_ns=wall)
        self.sup.on_scan(seq=0, stamp_ns=wall, now_ns=now, wall_ns=wall)

    def tick(self) -> Command:
        previous = self.current()
        command = self.sup.tick(now_ns=self.clock.now_ns(), envelope_now_ns=self.envelope_ns)
        self.state = command.state
        self.samples.append(
            Sample(
                self.now_envelope_ns(),
                _output(command),
                command.state,
                previous,
                self.clock.now_ns(),
                at_tick=True,
            )
        )
        return command

    def propose(self, velocity: Output) -> Verdict:
        """A proposal ``(vx, vy, turn)``; the node ticks at once after an accepted one."""
        self.seq += 1
        proposal = FakeProposal(
            seq=self.seq,
            stamp_ns=self.clock.wall_ns(),
            velocity_mps=(velocity[0], velocity[1]),
            angular_radps=velocity[2],
            frame_id=self.frame_id,
        )
        verdict = self.sup.on_proposal(
            proposal, now_ns=self.clock.now_ns(), wall_ns=self.clock.wall_ns()
        )
        current = self.current()
        self.samples.append(
            Sample(
                self.now_envelope_ns(),
                current,
                self.state,
                current,
                self.clock.now_ns(),
                at_tick=False,
            )
        )
        return verdict


def _in_window(samples: list[Sample], i: int, j: int) -> bool:
    """Sample ``i`` is in the window of sample ``j`` (``i < j``): within ``W`` before it,
    or exactly ``W`` before and the output in effect then (the last at its moment)."""
    dt = samples[j].envelope_ns - samples[i].envelope_ns
    if dt < W_NS:
        return True
    return dt == W_NS and samples[i + 1].envelope_ns != samples[i].envelope_ns


def _window_pairs(samples: list[Sample]) -> list[tuple[int, int]]:
    pairs = []
    for j in range(len(samples)):
        for i in range(j - 1, -1, -1):
            if samples[j].envelope_ns - samples[i].envelope_ns > W_NS:
                break
            if _in_window(samples, i, j):
                pairs.append((i, j))
    return pairs


def _bound(axis: int) -> float:
    return LIMITS[axis] + TOL * max(1.0, LIMITS[axis]) + EPS


def _window_violations(samples: list[Sample], *, same_run_only: bool = False) -> list[str]:
    """Every pair within ``W`` whose change exceeds ``accel_max * W`` on some axis.

    ``same_run_only``: only pairs in one uninterrupted stretch of ``running``.
    """
    bad = []
    for i, j in _window_pairs(samples):
        if same_run_only and any(s.state != State.RUNNING for s in samples[i : j + 1]):
            continue
        a, b = samples[i], samples[j]
        for axis, name in enumerate(AXES):
            change = abs(b.output[axis] - a.output[axis])
            if change > _bound(axis):
                dt_ms = (b.envelope_ns - a.envelope_ns) / MS
                bad.append(f"{name}: {a.output[axis]} -> {b.output[axis]} in {dt_ms} ms")
    return bad


def _burst_target(diff_drive: bool) -> Output:
    return (2.5, 0.0, -3.0) if diff_drive else (2.5, -2.5, 0.0)


# --- (1) a fast producer cannot bypass the envelope --------------------------------------


@pytest.mark.parametrize("diff_drive", [False, True], ids=["holonomic", "diff_drive"])
def test_a_100hz_burst_from_rest_is_held_to_the_envelope_over_every_window(
    diff_drive: bool,
) -> None:
    """Proposals at 100 Hz, each the maximum velocity from rest, the node ticking at
    20 Hz and after each: the old per-proposal allowance made 0 -> 2.5 m/s in 40 ms."""
    rig = Rig(diff_drive=diff_drive)
    target = _burst_target(diff_drive)
    rig.tick()  # waiting for a proposal: zero
    start_ns = rig.clock.now_ns()
    for k in range(150):  # 1.5 s
        if k:
            rig.clock.advance(10 * MS)
        rig.inputs()
        if k % 5 == 0:
            rig.tick()  # the 20 Hz tick
        assert rig.propose(target).accepted
        command = rig.tick()
        assert command.state == State.RUNNING
    assert _window_violations(rig.samples) == []
    # ... and it still gets there, within target / accel + W on each axis.
    for axis, name in enumerate(AXES):
        reached = next(
            s.envelope_ns for s in rig.samples if s.at_tick and s.output[axis] == target[axis]
        )
        allowed_s = abs(target[axis]) / ACCELS[axis] + CFG.step_s
        assert (reached - start_ns) / NS_PER_S <= allowed_s + EPS, name
    assert rig.samples[-1].output == target


# --- (2) a legitimate planner is unaffected ----------------------------------------------


def _full_acceleration_profile(diff_drive: bool) -> list[Output]:
    """A 5 Hz planner at full acceleration: each axis changes by ``accel * step_s`` per
    proposal (up to the bound, hold, down through zero to the other bound, back)."""
    directions = [1] * 4 + [0] * 2 + [-1] * 7 + [0] + [1] * 4 + [-1] * 2
    lo = (*CFG.velocity_min_mps, -CFG.angular_speed_max_radps)
    hi = (*CFG.velocity_max_mps, CFG.angular_speed_max_radps)
    used = (0, 2) if diff_drive else (0, 1)
    out: list[Output] = []
    current = [0.0, 0.0, 0.0]
    for d in directions:
        for axis in used:
            current[axis] = min(max(current[axis] + d * LIMITS[axis], lo[axis]), hi[axis])
        out.append((current[0], current[1], current[2]))
    return out


@pytest.mark.parametrize("diff_drive", [False, True], ids=["holonomic", "diff_drive"])
def test_a_5hz_planner_at_full_acceleration_is_forwarded_exactly(diff_drive: bool) -> None:
    rig = Rig(diff_drive=diff_drive)
    rig.tick()
    for velocity in _full_acceleration_profile(diff_drive):
        rig.inputs()
        assert rig.propose(velocity).accepted
        command = rig.tick()
        assert command.state == State.RUNNING
        assert _output(command) == velocity  # forwarded the moment it arrives
        for _ in range(3):  # the 20 Hz ticks until the next step repeat it
            rig.clock.advance(50 * MS)
            rig.inputs()
            assert _output(rig.tick()) == velocity
        rig.clock.advance(50 * MS)
    assert _window_violations(rig.samples) == []


# --- (3) lockstep: the window runs on simulated time -------------------------------------


@pytest.mark.parametrize("diff_drive", [False, True], ids=["holonomic", "diff_drive"])
def test_in_lockstep_a_planner_faster_than_wall_time_is_forwarded_exactly(
    diff_drive: bool,
) -> None:
    """Steps of 10 ms wall time, ``envelope_now_ns`` one step further per proposal."""
    profile = _full_acceleration_profile(diff_drive)
    rig = Rig(diff_drive=diff_drive, envelope_ns=0)
    rig.tick()
    for k, velocity in enumerate(profile):
        rig.clock.advance(10 * MS)
        assert rig.envelope_ns is not None
        rig.envelope_ns += W_NS  # the simulator's next step (its scan seq x step)
        rig.inputs()
        assert rig.propose(velocity).accepted
        assert _output(rig.tick()) == velocity
        if k % 5 == 4:  # a 20 Hz wall tick between two steps: same simulated time
            rig.clock.advance(5 * MS)
            assert _output(rig.tick()) == velocity
    assert _window_violations(rig.samples) == []

    # The same stream on the wall clock (realtime) is a burst: throttled to the window.
    rig = Rig(diff_drive=diff_drive)
    rig.tick()
    forwarded = []
    for velocity in profile:
        rig.clock.advance(10 * MS)
        rig.inputs()
        assert rig.propose(velocity).accepted
        forwarded.append(_output(rig.tick()) == velocity)
    assert not all(forwarded)
    assert _window_violations(rig.samples) == []


def test_a_regressing_envelope_time_does_not_open_the_window() -> None:
    """Simulated time that goes back (a restarted simulation) holds the window still."""
    rig = Rig(diff_drive=False, envelope_ns=5 * NS_PER_S)
    rig.tick()
    step = LIMITS[0]
    assert rig.propose((step, 0.0, 0.0)).accepted
    assert _output(rig.tick()) == (step, 0.0, 0.0)
    rig.clock.advance(10 * MS)
    rig.envelope_ns = 0  # went back 5 s
    rig.inputs()
    assert rig.propose((2 * step, 0.0, 0.0)).accepted
    assert _output(rig.tick()) == (step, 0.0, 0.0)  # not a fresh window
    rig.clock.advance(10 * MS)
    rig.envelope_ns = 5 * NS_PER_S + W_NS
    rig.inputs()
    assert _output(rig.tick()) == (2 * step, 0.0, 0.0)  # a step after the last seen time


# --- braking is never held by the window -------------------------------------------------


@pytest.mark.parametrize("stalled", [False, True], ids=["realtime", "lockstep_stalled"])
def test_braking_right_after_a_step_is_not_held_by_the_window(stalled: bool) -> None:
    """A planner step towards zero, then the e-stop at once: the brake ramp goes on by
    ``accel * dt`` per tick, also when the simulated time (the window's) has stopped."""
    rig = Rig(diff_drive=False, envelope_ns=0 if stalled else None)
    rig.tick()
    for velocity in _full_acceleration_profile(False)[:5]:  # up to (2.5, 2.5): full speed
        rig.clock.advance(200 * MS)
        if rig.envelope_ns is not None:
            rig.envelope_ns += W_NS
        rig.inputs()
        assert rig.propose(velocity).accepted
        rig.tick()
    rig.clock.advance(200 * MS)
    if rig.envelope_ns is not None:
        rig.envelope_ns += W_NS
    rig.inputs()
    down = (2.5 - LIMITS[0], 2.5 - LIMITS[1], 0.0)  # a full step towards zero
    assert rig.propose(down).accepted
    assert _output(rig.tick()) == down
    rig.sup.on_estop(engaged=True, now_ns=rig.clock.now_ns())
    outputs = [down]
    for _ in range(40):
        rig.clock.advance(50 * MS)  # wall time only: in lockstep the world has stopped
        rig.inputs()
        command = rig.tick()
        assert command.state == State.ESTOP
        outputs.append(_output(command))
    for before, after in itertools.pairwise(outputs):
        for axis in range(3):
            step = ACCELS[axis] * 0.05
            assert abs(after[axis]) <= abs(before[axis])
            assert abs(before[axis]) - abs(after[axis]) >= min(abs(before[axis]), step) * (1 - TOL)
    assert outputs[-1] == (0.0, 0.0, 0.0)


# --- (4) the window bound for any proposal stream ----------------------------------------

_SPEED = st.one_of(st.sampled_from([-2.5, 0.0, 2.5]), st.floats(-2.5, 2.5))
_TURN = st.one_of(st.sampled_from([-3.0, 0.0, 3.0]), st.floats(-3.0, 3.0))
_EVENT = st.tuples(
    st.integers(0, 60),  # ms of wall time before it
    st.integers(0, 250),  # ms of simulated time before it (lockstep only)
    st.one_of(
        st.tuples(st.just("proposal"), _SPEED, _SPEED, _TURN),
        st.tuples(st.just("tick")),
    ),
)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    diff_drive=st.booleans(),
    lockstep=st.booleans(),
    events=st.lists(_EVENT, min_size=1, max_size=80),
)
def test_the_window_bound_holds_for_any_proposal_stream(
    diff_drive: bool, lockstep: bool, events: list[tuple[int, int, tuple[object, ...]]]
) -> None:
    rig = Rig(diff_drive=diff_drive, envelope_ns=0 if lockstep else None)
    rig.tick()
    for wall_ms, sim_ms, event in events:
        rig.clock.advance(wall_ms * MS)
        if rig.envelope_ns is not None:
            rig.envelope_ns += sim_ms * MS
        rig.inputs()
        if event[0] == "proposal":
            vx, vy, turn = (float(v) for v in event[1:])  # type: ignore[arg-type]
            velocity = (vx, 0.0, turn) if diff_drive else (vx, vy, 0.0)
            if rig.propose(velocity).accepted:
                rig.tick()  # as the node does
        else:
            rig.tick()
    samples = rig.samples

    # Within one stretch of running, every pair of outputs within W is within accel * W.
    assert _window_violations(samples, same_run_only=True) == []
    for j, sample in enumerate(samples):
        if not sample.at_tick:
            continue
        if sample.state == State.RUNNING:
            # Across a brake ramp (not clamped) too: within accel * W of every output
            # in its window, or no further from it than the output it replaces.
            for i in range(j):
                if sample.envelope_ns - samples[i].envelope_ns > W_NS or not _in_window(
                    samples, i, j
                ):
                    continue
                for axis in range(3):
                    change = abs(sample.output[axis] - samples[i].output[axis])
                    before = abs(sample.previous[axis] - samples[i].output[axis])
                    assert change <= max(_bound(axis), before + EPS), (i, j, axis)
        else:
            # The brake ramp: towards zero by at most accel * dt, never past it.
            prev_wall = max((s.wall_ns for s in samples[:j] if s.at_tick), default=None)
            dt_s = 0.0 if prev_wall is None else (sample.wall_ns - prev_wall) / NS_PER_S
            for axis in range(3):
                v, p = sample.output[axis], sample.previous[axis]
                assert abs(v) <= abs(p) and v * p >= 0.0
                step = ACCELS[axis] * dt_s
                assert abs(v - p) <= step + TOL * max(1.0, step) + EPS
    assert all(math.isfinite(v) for s in samples for v in s.output)
