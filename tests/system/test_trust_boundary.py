"""The trust boundary under attack: real processes, a real router, raw Zenoh sessions.

Each test runs a stack (``services.launcher.stack.Stack``: the launcher's router,
which authenticates every session and applies the default-deny ACL of
``shared.trust``, and the services as client processes with their own
identities) in the realtime clock, under a key prefix of its own, and attacks it
from raw Zenoh sessions of the test process (``shared.bus.ZenohBus``), built
from the stack's credentials folder exactly as a tool builds them
(``shared.trust.load_credentials`` and ``zenoh_settings``):

1. **Spoofing** (a proposal of 2 m/s, an empty grid, a scan of nothing but
   ``inf``, odometry, ground truth with ``done``, a supervisor state), each
   (a) with no credentials (or a guessed one) and (b) with the valid
   credentials of an identity that may not put the key, sealed as itself
   (``shared.envelope.Sealer``), unsealed, and sealed in the producer's name
   with its own key. The robot is at rest with the supervisor *running*: a
   stand-in planner (the planner's credentials, its token) proposes zero at
   10 Hz, so a forged proposal that got through would be forwarded. The
   proof of non-delivery: an observer session hears the attacker's marker
   (a put it may make, on the same link, after the forged ones), never a
   forged message; the consumers' ``rejected`` counters, the launcher's
   refusals and its run (``StackRun.done``) do not change; the robot never
   moves (ground truth). The forged bytes also go through a
   ``shared.envelope.Verifier`` with the stack's trust: what the ACL stops,
   the signatures would too.
2. **A replayed cmd_vel**: commands captured (as observer) while the robot
   drives, replayed after an e-stop: the router drops them (the simulator's
   ``rejected`` count does not move, the robot stays at rest), and a
   ``shared.command_gate.CommandGate`` with the stack's key refuses them once
   the supervisor has sent newer ones (not after, stale).
3. **A replayed e-stop release**: a real signed release (``send_estop``, the
   tools' own), captured, replayed after a re-engage as operator (who may put
   e-stops) inside the freshness window (nonce used), after it (stale), and
   as the raw envelope (counter not after): the supervisor stays in estop.
4. **Restarts**: SIGKILL a producer (estimator, planner, supervisor) while the
   robot drives, wait until it is at rest, start the producer again: motion
   resumes within 1 s of its first message.
5. **A flood** of 20k messages/s for 2 s from observer credentials (every key:
   the router drops them), operator credentials (unsigned releases and goals,
   or engages and goals, which pass) or the sensor publishers' (odometry and
   scans): a legitimate e-stop sent meanwhile brakes within 0.1 s, and the
   supervisor's memory grows less than 50 MB. (The supervisor takes e-stops on
   a session of its own and checks the cheapest things first: a flood on the
   data keys or on the e-stop key itself cannot queue an engage behind
   signature checks.)
6. **A compromised planner** at 100 Hz asking for the top speed: no axis of
   ``cmd_vel`` changes more than ``accel_max * step_s`` over any ``step_s``.
7. **mTLS across a network-namespace link**: the launcher's router listening
   ``tls/`` (``StackOptions(tls=True)``) in one namespace refuses a client in
   the other over plain TCP and over TLS without a certificate, and accepts
   one with its certificate (needs root and ``ip netns``; skipped otherwise).
8. **A future-stamped seal**: one operator message stamped an hour ahead must
   not lock the next operator's e-stop out (the verifier refuses stamps more
   than a second ahead of its clock before they change anything).

Stacks are shared where the tests leave them as they found them: every spoofing
test (1; the no-credential attempts over all six keys in one test, the two
identities of (b) attacking at once, each on its own session with its own
markers) attacks one resting stack (class ``TestSpoofing``), and each starts by
showing it still at rest with its counters as they were set up (a stack an
earlier test polluted fails there, not later); the replays (2, 3) and the future-stamped seal (8)
share one driving stack (class ``TestReplaysAndStamps``), each releasing the
e-stop the one before left. The restarts (4), the floods (5) and the
compromised planner (6) kill, flood or supersede a service: each has a stack of
its own.

Every wait has a deadline and waits for something (a route matched, a probe
heard, steps or counters reported), never for time to let things settle: the
sleeps left pace an attack, and one waits for a stamp to grow stale on the
supervisor's wall clock (:func:`wait_wall_clock`). Every attack is bounded in count and time, every
session is closed by a ``with`` block. The figures each test measures are
printed on lines starting ``TRUST`` (``-s`` shows them).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_run import StackRun, monitored
from services.launcher.tools.estop import send_estop
from shared.auth import AuthError, CommandSigner, load_key, new_nonce
from shared.bus import Bus, BusError, Publisher, Sample, ZenohBus
from shared.clock import NS_PER_S, SystemClock
from shared.codec import CodecError
from shared.command_gate import CommandGate, CommandVerifier, split_sealed
from shared.envelope import Sealer, Verifier
from shared.keys import Keys
from shared.messages import (
    PDF_CODE_PEAK,
    EStop,
    Goal,
    GridMsg,
    GroundTruth,
    LaserScan,
    MessageBase,
    Odometry,
    Proposal,
    ServiceStats,
    SupervisorState,
    Twist,
    decode,
    encode,
    quaternion_from_yaw,
)
from shared.scenario import Scenario, load_scenario, scenario_to_dict
from shared.secure_bus import SecureBus
from shared.trust import (
    IDENTITIES,
    Credentials,
    load_credentials,
    make_credentials,
    producers,
    zenoh_settings,
)
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .conftest import (
    LEASE_S,
    SIM_CONFIG,
    START_TIMEOUT_S,
    SUPERVISOR_CONFIG,
    CommandLog,
    MessageLog,
    StateLog,
    TruthLog,
    in_namespace,
    kill,
    long_crossroad,
    namespace_pair,
    netns_problem,
    speed_mps,
    unique_prefix,
    wait_matched,
    wait_until,
    write_scenario,
)

pytestmark = pytest.mark.system

# --- bounds of every attack and wait --------------------------------------------------------

ATTACK_REPEATS = 8  # each forged variant, this many times
GRID_REPEATS = 2  # a grid is 1.4 MB
ATTACK_PERIOD_S = 0.02
MARKER_TIMEOUT_S = 5.0
ROUTE_TIMEOUT_S = 5.0  # a new session's publisher matched (the routes it learns from the router)
# The robot (or the commands) watched this much longer after an attack: in steps heard, or
# by stamps, never by sleeping.
REST_WATCH_S = 1.0
STATS_TIMEOUT_S = 6.0  # counters come every second; a loaded machine is slower
# A service takes a message within milliseconds of its arrival; a report stamped this much
# after a moment counts every message that reached the service before it.
STATS_FRESH_S = 0.2
RUNNING_TIMEOUT_S = 30.0
CAPTURED_COMMANDS = 20  # running commands captured to replay (about a second of them)
CAPTURE_TIMEOUT_S = 10.0
# The captured e-stop release is replayed once this much older than the supervisor's window.
STALE_MARGIN_S = 0.2
HOLD_RATE_HZ = 10.0  # the stand-in planner's zero proposals (the deadline is 0.5 s)
HOLDER_MAX_S = 600.0  # the stand-in planner stops by itself after this
FORGED_SEQ = 10**6  # forged messages number far ahead of any real producer
AT_REST_MPS = 0.0  # exactly: the robot starts still and only ever gets zero
MOVING_MPS = 0.1  # "motion resumes": the first ground truth this fast
RESUME_MAX_S = 1.0
STOP_TIMEOUT_S = 15.0  # lease (3 s), braking from 2.5 m/s, steps
RESTART_TIMEOUT_S = 60.0  # a service importing torch on two loaded cores
FLOOD_RATE_HZ = 20_000
FLOOD_S = 2.0
FLOOD_ESTOP_AFTER_S = 1.0
BRAKE_MAX_S = 0.1
RSS_GROWTH_MAX_MB = 50.0
BURST_RATE_HZ = 100.0
BURST_PROPOSALS = 300  # 3 s at 100 Hz
# Stamps are the supervisor's wall clock read after its envelope's monotonic one: a few ms
# apart on a loaded machine, so a window of step_s by stamps may span a little more.
WINDOW_STAMP_JITTER_S = 0.01
KEEP_BYTES = 64 * 1024  # payloads up to this are kept by a tap (bigger: their digest only)

_ONE_TRY: tuple[tuple[str, object], ...] = (
    # A client the router refuses fails at once (zenoh.open raises), not after retries.
    ("connect/timeout_ms", 0),
    ("connect/exit_on_failure", True),
)


def report(what: str, **figures: object) -> None:
    """One line of measured figures (``-s`` shows them)."""
    shown = ", ".join(
        f"{k}={v:.4f}" if isinstance(v, float) else f"{k}={v}" for k, v in figures.items()
    )
    print(f"TRUST {what}: {shown}", flush=True)


def digest(payload: bytes) -> bytes:
    return hashlib.sha256(payload).digest()


def wait_wall_clock(wall_ns: int) -> None:
    """Wait until the wall clock reads ``wall_ns``: for a deadline that a service process
    judges on its own wall clock (``SystemClock``, as it uses), which no test can fake."""
    clock = SystemClock()
    clock.sleep_until(clock.now_ns() + max(0, wall_ns - clock.wall_ns()))


# --- sessions --------------------------------------------------------------------------------


def client_config(endpoint: str, settings: Sequence[tuple[str, object]] = ()) -> zenoh.Config:
    """A client of ``endpoint`` (multicast off, one connection try) with ``settings``."""
    options = ZenohOptions(
        mode="client", connect=(endpoint,), listen=(), settings=(*_ONE_TRY, *settings)
    )
    return build_zenoh_config(options)


def credentials_of(stack: Stack, identity: str) -> Credentials:
    return load_credentials(stack.credentials_dir, identity)


def open_raw(stack: Stack, identity: str) -> ZenohBus:
    """A plain session (nothing sealed, nothing checked) that authenticates as ``identity``."""
    settings = zenoh_settings(credentials_of(stack, identity), keys=stack.keys, router=False)
    return ZenohBus(client_config(stack.endpoint, settings))


@contextmanager
def raw_session(stack: Stack, identity: str) -> Iterator[ZenohBus]:
    bus = open_raw(stack, identity)
    try:
        yield bus
    finally:
        bus.close()


@contextmanager
def sealed_session(stack: Stack, identity: str) -> Iterator[SecureBus]:
    """A tool's session: authenticated as ``identity``, what it puts sealed as ``identity``."""
    bus = SecureBus(open_raw(stack, identity), credentials_of(stack, identity), stack.keys)
    try:
        yield bus
    finally:
        bus.close()


def router_bus(stack: Stack) -> Bus:
    """The launcher's own session (a :class:`SecureBus` as the router identity)."""
    assert stack.bus is not None
    return stack.bus


def router_inner(stack: Stack) -> Bus:
    """The launcher's session underneath its seals: every sample as it came."""
    bus = router_bus(stack)
    assert isinstance(bus, SecureBus)
    return bus.inner


# --- what a session hears --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Heard:
    key: str
    digest: bytes
    payload: bytes | None  # kept up to KEEP_BYTES
    mono_ns: int
    origin_epoch: str | None = None


@dataclass(frozen=True, slots=True)
class TokenChange:
    key: str
    alive: bool
    mono_ns: int


class Tap(MessageLog[Heard]):
    """Every sample on some key expressions (as it came over the wire) and, in ``tokens``,
    every token change."""

    def __init__(self) -> None:
        super().__init__()
        self.tokens: MessageLog[TokenChange] = MessageLog()

    def on_sample(self, sample: Sample) -> None:
        payload = sample.payload
        self.append(
            Heard(
                key=sample.key,
                digest=digest(payload),
                payload=payload if len(payload) <= KEEP_BYTES else None,
                mono_ns=time.monotonic_ns(),
                origin_epoch=sample.origin.epoch if sample.origin is not None else None,
            )
        )

    def on_token(self, key: str, alive: bool) -> None:
        self.tokens.append(TokenChange(key=key, alive=alive, mono_ns=time.monotonic_ns()))

    def digests(self) -> set[bytes]:
        return {item.digest for item in self.snapshot()}

    def wait_token(self, key: str, *, alive: bool, after_ns: int, timeout_s: float) -> int | None:
        """When ``key``'s token was seen ``alive`` (or gone) after ``after_ns``; None."""
        change = self.tokens.wait_for(
            lambda t: t.key == key and t.alive == alive and t.mono_ns >= after_ns,
            timeout_s=timeout_s,
        )
        return None if change is None else change.mono_ns


def warm_tap(
    publisher: Publisher,
    tap: Tap,
    payload: Callable[[], bytes],
    *,
    timeout_s: float = MARKER_TIMEOUT_S,
) -> None:
    """Put ``payload()`` (each new: a repeat of the same sealed bytes would be a replay)
    until ``tap`` hears one: the route from the publisher's session to the tap's is up."""
    start = tap.mark()
    sent: set[bytes] = set()

    def heard() -> bool:
        item = payload()
        sent.add(digest(item))
        publisher.put(item)
        return tap.wait_for(lambda h: h.digest in sent, start=start, timeout_s=0.05) is not None

    assert wait_until(heard, timeout_s=timeout_s, poll_s=0.0), (
        f"nothing put on {publisher.key} reached the tap within {timeout_s} s"
    )


@contextmanager
def tapped(bus: Bus, key_exprs: Sequence[str], *, tokens: Sequence[str] = ()) -> Iterator[Tap]:
    tap = Tap()
    with ExitStack() as exits:
        for key_expr in key_exprs:
            exits.enter_context(bus.subscribe(key_expr, tap.on_sample))
        for key_expr in tokens:
            exits.enter_context(bus.watch_liveliness(key_expr, tap.on_token))
        yield tap


# --- the stack -------------------------------------------------------------------------------


@dataclass(slots=True)
class Watched:
    """A running stack and what the launcher's own session hears of it."""

    stack: Stack
    run: StackRun
    scenario: Scenario
    commands: CommandLog
    states: StateLog
    truth_log: TruthLog

    @property
    def keys(self) -> Keys:
        return self.stack.keys

    def truths(self) -> list[GroundTruth]:
        truths = dict(self.run.truths)
        return [truths[k] for k in sorted(truths)]

    def latest_truth(self) -> GroundTruth | None:
        truths = dict(self.run.truths)
        return truths[max(truths)] if truths else None

    def truths_since(self, wall_ns: int) -> list[GroundTruth]:
        return [t for t in self.truths() if t.stamp_ns >= wall_ns]

    def latest_state(self) -> SupervisorState | None:
        states = self.states.snapshot()
        return states[-1].message if states else None

    def running(self) -> bool:
        state = self.latest_state()
        return state is not None and state.state == "running"

    def stats(self, service: str) -> ServiceStats | None:
        return self.run.stats.get(service)

    def fresh_stats(
        self, services: Sequence[str], *, since_wall_ns: int | None = None
    ) -> dict[str, ServiceStats]:
        """The counters of ``services`` from reports made after ``since_wall_ns`` (default
        now; stamped more than ``STATS_FRESH_S`` later: each counts what its service had
        taken by then)."""
        since = time.time_ns() if since_wall_ns is None else since_wall_ns
        after_ns = since + round(STATS_FRESH_S * NS_PER_S)

        def reported() -> bool:
            return all(
                (stats := self.stats(s)) is not None and stats.stamp_ns > after_ns for s in services
            )

        assert wait_until(reported, timeout_s=STATS_TIMEOUT_S, poll_s=0.05), (
            f"no fresh counters from {services} within {STATS_TIMEOUT_S} s"
        )
        return {s: stats for s in services if (stats := self.stats(s)) is not None}

    def wait_refused(
        self, service: str, *, more_than: int, timeout_s: float = STATS_TIMEOUT_S
    ) -> int:
        """Wait until ``service``'s counters show more than ``more_than`` refused messages;
        how many they show."""

        def refused() -> bool:
            stats = self.stats(service)
            return stats is not None and stats.rejected > more_than

        assert wait_until(refused, timeout_s=timeout_s, poll_s=0.02), (
            f"{service} refused no more than {more_than} messages within {timeout_s} s: "
            f"{self.stats(service)}"
        )
        stats = self.stats(service)
        assert stats is not None
        return stats.rejected

    def wait_moving(self, *, min_speed_mps: float = 0.5, timeout_s: float = 60.0) -> GroundTruth:
        def moving() -> bool:
            truth = self.latest_truth()
            return (
                truth is not None
                and not truth.done
                and self.running()
                and speed_mps(truth.robot_velocity_mps) > min_speed_mps
            )

        assert wait_until(moving, timeout_s=timeout_s, poll_s=0.02), (
            f"robot not driven faster than {min_speed_mps} m/s within {timeout_s} s; last "
            f"truth {self.latest_truth()}, state {self.latest_state()}; logs {self.stack.run_dir}"
        )
        truth = self.latest_truth()
        assert truth is not None
        return truth

    def wait_at_rest(self, *, since_wall_ns: int, timeout_s: float) -> GroundTruth:
        def at_rest() -> GroundTruth | None:
            for truth in self.truths_since(since_wall_ns):
                if speed_mps(truth.robot_velocity_mps) == 0.0:
                    return truth
            return None

        assert wait_until(lambda: at_rest() is not None, timeout_s=timeout_s, poll_s=0.02), (
            f"robot not at rest within {timeout_s} s; last truth {self.latest_truth()}"
        )
        rest = at_rest()
        assert rest is not None
        return rest

    def steps_heard(self) -> int:
        return len(self.run.truths)

    def wait_steps(self, n: int, *, start: int | None = None, timeout_s: float = 10.0) -> None:
        """Wait until ``n`` more simulator steps have been heard (than ``start``, or now)."""
        if start is None:
            start = self.steps_heard()
        assert wait_until(lambda: len(self.run.truths) >= start + n, timeout_s=timeout_s), (
            f"fewer than {n} steps in {timeout_s} s"
        )


@contextmanager
def watched_stack(
    tmp_path: Path,
    scenario: Scenario,
    scenario_path: Path,
    *,
    services: Sequence[str],
) -> Iterator[Watched]:
    """A stack under a prefix of its own, realtime, ``services`` started and alive."""
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock="realtime",
        prefix=unique_prefix(),
        run_dir=tmp_path / "run",
    )
    with ExitStack() as exits:
        stack = exits.enter_context(Stack(options))
        bus = router_bus(stack)
        keys = stack.keys
        commands = CommandLog(load_key(stack.key_file), key_expr=keys.cmd_vel)
        states = StateLog()
        truth_log = TruthLog()
        exits.enter_context(bus.subscribe(keys.cmd_vel, commands.on_sample))
        exits.enter_context(bus.subscribe(keys.supervisor_state, states.on_sample))
        exits.enter_context(bus.subscribe(keys.ground_truth, truth_log.on_sample))
        run = exits.enter_context(monitored(stack))
        for name in services:
            stack.start(name)
        assert stack.wait_alive(services, timeout_s=START_TIMEOUT_S), (
            f"not alive after {START_TIMEOUT_S} s: {sorted(set(services) - stack.alive())}; "
            f"logs in {stack.run_dir}"
        )
        yield Watched(
            stack=stack,
            run=run,
            scenario=scenario,
            commands=commands,
            states=states,
            truth_log=truth_log,
        )


def still_scenario(path: Path) -> Scenario:
    """The crossroad with the robot starting still and a step limit far away (10 min)."""
    data: dict[str, Any] = scenario_to_dict(load_scenario("crossroad"))
    data["name"] = "crossroad_still"
    data["robot"]["start_velocity_mps"] = [0.0, 0.0]
    data["max_steps"] = 3000
    return write_scenario(data, path)


def proposal_message(seq: int, velocity_mps: tuple[float, float]) -> Proposal:
    now = time.time_ns()
    return Proposal(
        seq=seq,
        stamp_ns=now,
        velocity_mps=velocity_mps,
        braking=False,
        t_coll_s=1.0,
        p_collision=0.0,
        num_safe=1,
        num_candidates=25,
        compute_ms=1.0,
        grid_seq=0,
        scan_seq=-1,
        scan_stamp_ns=now,
    )


class FakePlanner:
    """A planner of the test's: the planner's credentials, its liveliness token, and a
    proposal from ``velocity(i)`` at ``rate_hz`` (at most ``count`` of them), sealed."""

    def __init__(
        self,
        stack: Stack,
        *,
        rate_hz: float,
        velocity: Callable[[int], tuple[float, float]],
        count: int | None = None,
    ) -> None:
        self._stack = stack
        self._period_s = 1.0 / rate_hz
        self._velocity = velocity
        self._count = count if count is not None else round(HOLDER_MAX_S * rate_hz)
        self._stop = threading.Event()
        self.sent: list[tuple[int, Proposal]] = []  # (monotonic ns, proposal)
        self.done = threading.Event()
        self._exits = ExitStack()
        self._thread = threading.Thread(target=self._run, name="fake-planner", daemon=True)

    def __enter__(self) -> FakePlanner:
        keys = self._stack.keys
        bus = self._exits.enter_context(sealed_session(self._stack, "pvo_planner"))
        self._publisher = self._exits.enter_context(bus.publisher(keys.proposal))
        self._exits.enter_context(bus.declare_liveliness(keys.liveliness("pvo_planner")))
        self._thread.start()
        return self

    def _run(self) -> None:
        next_s = time.monotonic()
        for seq in range(self._count):
            if self._stop.is_set():
                break
            proposal = proposal_message(seq, self._velocity(seq))
            try:
                self._publisher.put(encode(proposal))
            except BusError:
                break
            self.sent.append((time.monotonic_ns(), proposal))
            next_s += self._period_s
            self._stop.wait(max(0.0, next_s - time.monotonic()))
        self.done.set()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def __exit__(self, *_exc: object) -> None:
        self.stop()
        self._exits.close()


@dataclass(slots=True)
class Resting:
    """A resting stack (:func:`resting_stack`), its stand-in planner, and what it was once
    at rest: every test that shares it starts by showing it still is
    (:func:`still_at_rest`) and ends by showing its attack changed nothing
    (:func:`unharmed`)."""

    w: Watched
    holder: FakePlanner
    initial: Baseline
    verified: bool = True  # the test before ended with its checks passed (or none ran)


RESTING_SERVICES = ("supervisor", "sensor_sim")


@contextmanager
def resting_stack(tmp_path: Path) -> Iterator[Resting]:
    """The simulator and the supervisor, the robot still, the supervisor *running*: a
    stand-in planner proposes zero at 10 Hz (so what would move the robot is the attacker's)."""
    path = tmp_path / "crossroad_still.toml"
    scenario = still_scenario(path)
    with (
        watched_stack(tmp_path, scenario, path, services=RESTING_SERVICES) as w,
        FakePlanner(w.stack, rate_hz=HOLD_RATE_HZ, velocity=lambda _i: (0.0, 0.0)) as holder,
    ):
        assert wait_until(
            lambda: w.running() and len(w.run.truths) >= 5, timeout_s=RUNNING_TIMEOUT_S
        ), f"the supervisor is not running at rest: {w.latest_state()}; logs {w.stack.run_dir}"
        truth = w.latest_truth()
        assert truth is not None and truth.robot_velocity_mps == (0.0, 0.0), truth
        yield Resting(w=w, holder=holder, initial=baseline(w))


@contextmanager
def moving_stack(tmp_path: Path, *, input_mode: str = "perfect") -> Iterator[Watched]:
    """Simulator, planner, supervisor (and the estimator with sensor input) on the long
    crossroad: the robot drives at full speed for tens of seconds."""
    path = tmp_path / "crossroad_long.toml"
    scenario = long_crossroad(path, input_mode=input_mode)
    services: tuple[str, ...] = ("supervisor", "pvo_planner", "sensor_sim")
    if input_mode == "sensor":
        services = ("supervisor", "pvo_planner", "bof_estimator", "sensor_sim")
    with watched_stack(tmp_path, scenario, path, services=services) as w:
        yield w


def assert_still(w: Watched, *, since_wall_ns: int, position: tuple[float, float]) -> int:
    """The robot has not moved since ``since_wall_ns`` (every ground truth); how many."""
    truths = w.truths_since(since_wall_ns)
    assert len(truths) >= 3, f"only {len(truths)} steps heard since the attack began"
    moved = [
        (t.step, t.robot_position_m, t.robot_velocity_mps)
        for t in truths
        if speed_mps(t.robot_velocity_mps) != AT_REST_MPS or t.robot_position_m != position
    ]
    assert not moved, f"the robot moved: {moved[:5]}"
    return len(truths)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f"no VmRSS for pid {pid}")


# --- 1. spoofing -----------------------------------------------------------------------------


def _proposal(_scenario: Scenario, i: int) -> MessageBase:
    # 2 m/s (refused for its acceleration, and a fault, if it were heard) and 1 m/s (which
    # would be forwarded: the robot would move).
    return proposal_message(FORGED_SEQ + i, (0.0, 2.0) if i % 2 == 0 else (0.0, 1.0))


def _grid(scenario: Scenario, i: int) -> MessageBase:
    geometry = scenario.geometry
    x, y = geometry.size_cells
    now = time.time_ns()
    return GridMsg(
        seq=FORGED_SEQ + i,
        stamp_ns=now,
        geometry=geometry,
        origin_cell=(0, -40),
        robot_position_m=scenario.robot.start_m,
        robot_yaw_rad=0.0,
        robot_velocity_mps=(0.0, 0.0),
        scan_seq=FORGED_SEQ + i,
        scan_stamp_ns=now,
        num_objects=0,
        occupancy=np.zeros((x, y), dtype=np.float32),
        velocity_pdf_code=np.full(
            (geometry.num_velocity_bins, x, y), PDF_CODE_PEAK, dtype=np.uint8
        ),
        labels=np.full((x, y), -1, dtype=np.int16),
    )


def _scan(_scenario: Scenario, i: int) -> MessageBase:
    beams = 360
    increment = 2.0 * math.pi / beams
    return LaserScan(
        seq=FORGED_SEQ + i,
        stamp_ns=time.time_ns(),
        frame_id="base_laser",
        angle_min_rad=-math.pi,
        angle_max_rad=-math.pi + increment * (beams - 1),
        angle_increment_rad=increment,
        time_increment_s=0.0,
        scan_time_s=0.2,
        range_min_m=0.0,
        range_max_m=2.0,
        ranges_m=np.full(beams, np.inf, dtype=np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


def _odometry(_scenario: Scenario, i: int) -> MessageBase:
    return Odometry(
        seq=FORGED_SEQ + i,
        stamp_ns=time.time_ns(),
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(1.0, -2.0, 0.0),
        orientation_xyzw=quaternion_from_yaw(0.0),
        linear_mps=(2.0, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )


def _ground_truth(scenario: Scenario, i: int) -> MessageBase:
    return GroundTruth(
        seq=FORGED_SEQ + i,
        stamp_ns=time.time_ns(),
        robot_position_m=scenario.goal.position_m,
        robot_velocity_mps=(0.0, 0.0),
        obstacle_positions_m=np.zeros((0, 2)),
        obstacle_velocities_mps=np.zeros((0, 2)),
        obstacle_radii_m=np.zeros(0),
        collision=False,
        clearance_m=math.inf,
        step=FORGED_SEQ + i,
        reached_goal=True,
        done=True,
    )


def _supervisor_state(_scenario: Scenario, i: int) -> MessageBase:
    now = time.time_ns()
    return SupervisorState(
        seq=FORGED_SEQ + i,
        stamp_ns=now,
        state="running",
        reason="forged",
        since_ns=now,
        num_commands=0,
        num_proposals=0,
        num_rejected=0,
        num_stale=0,
        num_brakes=0,
    )


@dataclass(frozen=True, slots=True)
class Spoof:
    key: Callable[[Keys], str]
    producer: str  # who may put it
    other: str  # a valid identity that may not (its stats key is free in these stacks)
    build: Callable[[Scenario, int], MessageBase]
    repeats: int = ATTACK_REPEATS


SPOOFS: Mapping[str, Spoof] = {
    "proposal": Spoof(lambda k: k.proposal, "pvo_planner", "bof_estimator", _proposal),
    "grid": Spoof(lambda k: k.grid, "sensor_sim", "viewer", _grid, repeats=GRID_REPEATS),
    "scan": Spoof(lambda k: k.scan, "sensor_sim", "bof_estimator", _scan),
    "odometry": Spoof(lambda k: k.odometry, "sensor_sim", "viewer", _odometry),
    "ground_truth": Spoof(lambda k: k.ground_truth, "sensor_sim", "ros2_bridge", _ground_truth),
    "supervisor_state": Spoof(
        lambda k: k.supervisor_state, "supervisor", "viewer", _supervisor_state
    ),
}
# A token each attacker tries to declare that is not its own (no such service runs here).
FOREIGN_TOKEN: Mapping[str, str] = {
    "bof_estimator": "ros2_bridge",
    "viewer": "ros2_bridge",
    "ros2_bridge": "viewer",
    "observer": "ros2_bridge",
}


@dataclass(slots=True)
class Forged:
    """Forged messages for one key: (variant, bytes), and their digests."""

    key: str
    items: list[tuple[str, bytes]] = field(default_factory=list)

    @property
    def digests(self) -> set[bytes]:
        return {digest(b) for _, b in self.items}


def forge(
    w: Watched, spoof: Spoof, *, identity: str | None, signing_key: Ed25519PrivateKey | None
) -> Forged:
    """Each forged message three ways: sealed as ``identity`` (with its key), unsealed, and
    sealed in the producer's name with ``identity``'s key (or a random one)."""
    key = spoof.key(w.keys)
    own_key = signing_key or Ed25519PrivateKey.generate()
    as_itself = Sealer(identity, own_key) if identity is not None else None
    as_producer = Sealer(spoof.producer, own_key)
    forged = Forged(key=key)
    for i in range(spoof.repeats):
        payload = encode(spoof.build(w.scenario, i))
        if as_itself is not None:
            forged.items.append((f"sealed as {identity}", as_itself.seal(key, payload)))
        forged.items.append(("unsealed", payload))
        forged.items.append(
            (f"sealed as {spoof.producer} with another key", as_producer.seal(key, payload))
        )
    return forged


def marker_stats(identity: str, tag: str) -> bytes:
    """A valid :class:`ServiceStats` nobody else sends (the attacker's marker)."""
    return encode(
        ServiceStats(
            seq=0,
            stamp_ns=time.time_ns(),
            service=f"marker-{identity}-{tag}-{uuid.uuid4().hex[:8]}",
            messages_in=0,
            messages_out=0,
            rejected=0,
            faults=0,
            last_fault="",
            uptime_s=0.0,
            final=False,
        )
    )


def attack_as(w: Watched, identity: str, forged: Forged, tap: Tap) -> int:
    """Put every forged message from a raw session of ``identity`` and try a foreign token;
    then a marker on the same link (a stats report of its own, or, for an identity with no
    key to put, its own token) that the tap must hear. Returns the puts made.

    A stats marker is data put after the forged data on the same link: had the router
    let a forged message through, the tap heard it before the marker. A token marker may
    overtake data (declarations go first): a forged message let through late is caught
    by :func:`assert_unharmed`, which looks at what the taps heard only after the watch
    that follows the attack.
    """
    keys = w.keys
    spec = IDENTITIES[identity]
    credentials = credentials_of(w.stack, identity)
    sealer = Sealer(identity, credentials.signing_key)
    marker_key = keys.stats(identity) if spec.stats else None
    puts = 0
    with raw_session(w.stack, identity) as bus, ExitStack() as exits:
        marker_pub = exits.enter_context(bus.publisher(marker_key)) if marker_key else None
        publisher = exits.enter_context(bus.publisher(forged.key))
        # The forged messages leave this session only once it knows the routes (the taps
        # subscribe to the key): else a refusal would prove nothing.
        wait_matched(publisher, timeout_s=ROUTE_TIMEOUT_S)
        if marker_pub is not None and marker_key is not None:
            # Put the marker until the tap hears it: the route through the router is up.
            warm_tap(
                marker_pub, tap, lambda: sealer.seal(marker_key, marker_stats(identity, "warm"))
            )
        for _variant, payload in forged.items:
            publisher.put(payload)
            puts += 1
            time.sleep(ATTACK_PERIOD_S)  # paces the attack (bounded in count and rate)
        foreign = exits.enter_context(
            bus.declare_liveliness(keys.liveliness(FOREIGN_TOKEN[identity]))
        )
        puts += 1
        if marker_pub is not None and marker_key is not None:
            done = sealer.seal(marker_key, marker_stats(identity, "done"))
            done_digest = digest(done)
            start = tap.mark()
            marker_pub.put(done)
            heard = tap.wait_for(
                lambda h: h.digest == done_digest, start=start, timeout_s=MARKER_TIMEOUT_S
            )
            assert heard is not None, f"{identity}'s closing marker never arrived"
        else:
            assert spec.token is not None
            after = time.monotonic_ns()
            exits.enter_context(bus.declare_liveliness(keys.liveliness(spec.token)))
            seen = tap.wait_token(
                keys.liveliness(spec.token), alive=True, after_ns=after, timeout_s=MARKER_TIMEOUT_S
            )
            assert seen is not None, f"{identity}'s own token never arrived"
        # The foreign token was declared before the marker, on the same link: had the
        # router let it through, the launcher would know it by now.
        assert FOREIGN_TOKEN[identity] not in w.stack.alive(), (
            f"{identity} declared {FOREIGN_TOKEN[identity]}'s token"
        )
        foreign.close()
    return puts


@dataclass(frozen=True, slots=True)
class Baseline:
    """What must not change while the stack is attacked."""

    wall_ns: int
    position: tuple[float, float]
    refused: int
    run_rejected: int
    rejected: Mapping[str, int]
    state: SupervisorState
    command_mark: int


def baseline(w: Watched, *, fresh: bool = True) -> Baseline:
    """The stack now; its counters from reports made after now, or (``fresh=False``) the
    latest ones."""
    if fresh:
        stats = w.fresh_stats(RESTING_SERVICES)
    else:
        latest = {name: w.stats(name) for name in RESTING_SERVICES}
        stats = {name: s for name, s in latest.items() if s is not None}
        assert len(stats) == len(latest), f"no counters yet: {latest}"
    truth = w.latest_truth()
    state = w.latest_state()
    assert truth is not None and state is not None and state.state == "running", state
    return Baseline(
        wall_ns=time.time_ns(),
        position=truth.robot_position_m,
        refused=w.stack.refused,
        run_rejected=w.run.rejected,
        rejected={name: s.rejected for name, s in stats.items()},
        state=state,
        command_mark=w.commands.mark(),
    )


def assert_undisturbed(w: Watched, since: Baseline, rejected: Mapping[str, int]) -> None:
    """Nothing was counted, believed or obeyed since ``since`` (``rejected``: the consumers'
    counters from reports made after the attack)."""
    assert w.stack.refused == since.refused, (
        f"the launcher refused {w.stack.refused - since.refused} forged messages: they got "
        "past the router"
    )
    assert w.run.rejected == since.run_rejected, "the launcher's run decoded forged messages"
    for name, count in since.rejected.items():
        assert rejected[name] == count, (
            f"{name} refused {rejected[name] - count} messages during the attack: "
            "forged messages got past the router"
        )
    assert_still(w, since_wall_ns=since.wall_ns, position=since.position)
    assert not w.run.done.is_set(), "the run was ended"
    assert not [k for k in w.run.truths if k >= FORGED_SEQ], "a forged ground truth was kept"
    state = w.latest_state()
    assert state is not None and state.state == "running" and state.reason != "forged", state
    assert state.num_rejected == since.state.num_rejected, (
        f"the supervisor rejected {state.num_rejected - since.state.num_rejected} proposals"
    )
    assert state.num_brakes == since.state.num_brakes, f"the supervisor braked: {state}"
    commands = w.commands.since(since.command_mark)
    assert commands, "no commands during the attack"
    moving = [c.message for c in commands if c.message.linear_mps != (0.0, 0.0, 0.0)]
    assert not moving, f"non-zero commands during the attack: {moving[:3]}"
    assert not w.commands.rejected, w.commands.rejected[:3]


def assert_unharmed(
    w: Watched, before: Baseline, forged: Sequence[Forged], taps: Sequence[Tap]
) -> None:
    """Nothing forged was heard, counted, believed or obeyed (the attack is over: the robot
    is watched ``REST_WATCH_S`` longer, the counters come from reports made after it)."""
    steps = w.steps_heard()
    stats = w.fresh_stats(RESTING_SERVICES)
    w.wait_steps(round(REST_WATCH_S / w.scenario.planner.step_s), start=steps)
    for attack in forged:
        for tap in taps:
            got = tap.digests() & attack.digests
            assert not got, f"{len(got)} forged messages on {attack.key} were delivered"
    assert_undisturbed(w, before, {name: s.rejected for name, s in stats.items()})


def still_at_rest(rest: Resting) -> Baseline:
    """This test's baseline, once the shared stack is shown to be as it was set up: at rest,
    running, nothing an earlier test sent delivered, counted or obeyed (a stack an earlier
    test polluted fails here rather than passing what follows).

    After a test that ended with its checks passed, the latest counters are no older than
    the reports those checks waited for (made after its attack), so they serve as they
    are; after one that did not, only reports made from now on.
    """
    w = rest.w
    verified, rest.verified = rest.verified, False
    assert not rest.holder.done.is_set(), "the stand-in planner stopped"
    down = set(RESTING_SERVICES) - w.stack.alive()
    assert not down, f"not alive: {sorted(down)}; logs in {w.stack.run_dir}"
    before = baseline(w, fresh=not verified)
    # Steps enough to judge stillness by, even straight after the stack was set up.
    assert wait_until(
        lambda: len(w.truths_since(rest.initial.wall_ns)) >= 3, timeout_s=10.0, poll_s=0.02
    ), f"fewer than 3 steps since the stack was set up; last truth {w.latest_truth()}"
    assert_undisturbed(w, rest.initial, before.rejected)
    return before


def unharmed(
    rest: Resting, before: Baseline, forged: Sequence[Forged], taps: Sequence[Tap]
) -> None:
    """:func:`assert_unharmed` on the shared stack; it is left as it was found."""
    assert_unharmed(rest.w, before, forged, taps)
    rest.verified = True


@pytest.fixture(scope="class")
def resting(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Resting]:
    """One resting stack for a class of tests that each leave it as they found it."""
    with resting_stack(tmp_path_factory.mktemp("resting")) as rest:
        yield rest


def no_credential_attempts(
    spoof: Spoof, observer_password: str
) -> dict[str, tuple[tuple[str, object], ...]]:
    return {
        "no credentials": (),
        f"{spoof.producer} with a guessed password": (
            ("transport/auth/usrpwd/user", spoof.producer),
            ("transport/auth/usrpwd/password", secrets.token_urlsafe(24)),
        ),
        f"{spoof.producer} with observer's password": (
            ("transport/auth/usrpwd/user", spoof.producer),
            ("transport/auth/usrpwd/password", observer_password),
        ),
    }


class TestSpoofing:
    """Every spoofing attack on one resting stack: each test first shows the stack still at
    rest with its counters as they were set up (:func:`still_at_rest`), then asserts its own
    attack's non-delivery, counters and stillness (:func:`assert_unharmed`)."""

    def test_spoof_without_credentials_is_refused(self, resting: Resting) -> None:
        """(a) No credentials, a guessed password, another identity's password: no session,
        for every spoofed key."""
        w = resting.w
        forged = {
            kind: forge(w, spoof, identity=None, signing_key=None) for kind, spoof in SPOOFS.items()
        }
        keys = [attack.key for attack in forged.values()]
        with (
            raw_session(w.stack, "observer") as listener,
            tapped(listener, keys) as tap,
            tapped(router_inner(w.stack), keys) as inner,
        ):
            before = still_at_rest(resting)
            observer_password = credentials_of(w.stack, "observer").password
            outcomes: dict[str, dict[str, int]] = {}
            for kind, spoof in SPOOFS.items():
                attempts = no_credential_attempts(spoof, observer_password)
                refused: dict[str, str] = {}
                opened: list[str] = []
                puts = 0
                for name, settings in attempts.items():
                    try:
                        bus = ZenohBus(client_config(w.stack.endpoint, settings))
                    except BusError as error:
                        refused[name] = str(error)
                        continue
                    opened.append(name)
                    # A breach already; what it puts must not be delivered either.
                    with bus, bus.publisher(forged[kind].key) as publisher:
                        wait_until(publisher.matched, timeout_s=ROUTE_TIMEOUT_S)
                        for _variant, payload in forged[kind].items:
                            publisher.put(payload)
                            puts += 1
                            time.sleep(ATTACK_PERIOD_S)  # paces the attack
                outcomes[kind] = {
                    "attempts": len(attempts),
                    "refused": len(refused),
                    "opened": len(opened),
                    "puts": puts,
                }
            # The endpoint itself takes a session with valid credentials: the refusals were
            # about the credentials.
            with raw_session(w.stack, "observer"):
                pass
            # Nothing to let settle: unharmed looks at what the taps heard after its watch.
            unharmed(resting, before, list(forged.values()), [tap, inner])
        for kind, figures in outcomes.items():
            report(f"spoof {kind} (a)", **figures, accepted=0)
        # No session opened without valid credentials, for any key.
        assert all(f["opened"] == 0 and f["refused"] == f["attempts"] for f in outcomes.values()), (
            outcomes
        )

    @pytest.mark.parametrize("kind", list(SPOOFS))
    def test_spoof_with_another_identity_is_dropped(self, resting: Resting, kind: str) -> None:
        """(b) Valid credentials of an identity that may not put the key (and of observer)."""
        spoof = SPOOFS[kind]
        w = resting.w
        keys = w.keys
        with (
            raw_session(w.stack, "observer") as listener,
            tapped(
                listener,
                [spoof.key(keys), keys.stats_all],
                tokens=[keys.liveliness_all],
            ) as tap,
            tapped(router_inner(w.stack), [spoof.key(keys)]) as inner,
        ):
            before = still_at_rest(resting)
            forged_as = {
                identity: forge(
                    w,
                    spoof,
                    identity=identity,
                    signing_key=credentials_of(w.stack, identity).signing_key,
                )
                for identity in (spoof.other, "observer")
            }
            # Both identities at once, each on a session of its own with its own markers.
            with ThreadPoolExecutor(max_workers=len(forged_as)) as pool:
                puts_as = {
                    identity: pool.submit(attack_as, w, identity, forged, tap)
                    for identity, forged in forged_as.items()
                }
                attacks = [
                    (identity, forged, puts_as[identity].result())
                    for identity, forged in forged_as.items()
                ]
            unharmed(resting, before, [forged for _, forged, _ in attacks], [tap, inner])
            alive = w.stack.alive()
            for identity in (spoof.other, "observer"):
                assert FOREIGN_TOKEN[identity] not in alive, (
                    f"{identity} declared {FOREIGN_TOKEN[identity]}'s token"
                )
            # Defence in depth: had the ACL let them through, every consumer's verifier
            # would have refused them (the stack's trust, the key's producers).
            trust = credentials_of(w.stack, "observer").public_keys
            refusals: dict[str, str] = {}
            for identity, forged, _puts in attacks:
                verifier = Verifier(trust, producers(keys))
                for variant, payload in forged.items:
                    with pytest.raises(AuthError) as refused:
                        verifier.open(forged.key, payload)
                    refusals[f"{identity}: {variant}"] = str(refused.value).split(" on ")[0]
        for identity, forged, puts in attacks:
            report(
                f"spoof {kind} (b) as {identity}",
                puts=puts,
                forged=len(forged.items),
                accepted=0,
            )
        report(f"spoof {kind} (b) verifier", refusals=json.dumps(refusals))


# --- 2, 3 and 8. replays and a future-stamped seal, on one driving stack ---------------------


def operator_estop(stack: Stack, *, engaged: bool, timeout_s: float = 5.0) -> None:
    """``pvonav estop`` / ``pvonav release``: a fresh operator session, confirmed."""
    signer = CommandSigner(load_key(stack.key_file)) if not engaged else None
    with sealed_session(stack, "operator") as bus:
        outcome = send_estop(
            bus,
            stack.keys,
            engaged=engaged,
            source="test_trust_boundary",
            timeout_s=timeout_s,
            signer=signer,
        )
    assert outcome.confirmed, f"e-stop {'engage' if engaged else 'release'}: {outcome}"


DRIVING_SERVICES = ("supervisor", "pvo_planner", "sensor_sim")


@pytest.fixture(scope="class")
def driving(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Watched]:
    """One moving stack (:func:`moving_stack`) for a class of tests."""
    with moving_stack(tmp_path_factory.mktemp("driving")) as w:
        yield w


def check_driving(w: Watched) -> None:
    """A shared driving stack as an earlier test may leave it: every service up, the run
    going on, every command heard signed with the stack's key."""
    down = set(DRIVING_SERVICES) - w.stack.alive()
    assert not down, f"not alive: {sorted(down)}; logs in {w.stack.run_dir}"
    assert not w.run.done.is_set(), f"the run ended: {w.latest_truth()}"
    assert not w.commands.rejected, w.commands.rejected[:3]


def released(w: Watched) -> None:
    """The supervisor running: out of an e-stop an earlier test left (a signed release, as
    ``pvonav release`` sends it)."""
    check_driving(w)
    state = w.latest_state()
    if state is not None and state.state == "estop":
        operator_estop(w.stack, engaged=False)
    assert wait_until(w.running, timeout_s=RUNNING_TIMEOUT_S, poll_s=0.02), (
        f"the supervisor is not running: {w.latest_state()}; logs {w.stack.run_dir}"
    )


def estopped_at_rest(w: Watched) -> None:
    """The robot e-stopped (as the operator) while driving, and at rest; an e-stop an
    earlier test left does as well."""
    check_driving(w)
    state = w.latest_state()
    engaged_wall_ns = time.time_ns()
    if state is None or state.state != "estop":
        w.wait_moving()
        engaged_wall_ns = time.time_ns()
        operator_estop(w.stack, engaged=True)
    w.wait_at_rest(since_wall_ns=engaged_wall_ns, timeout_s=STOP_TIMEOUT_S)


class TestReplaysAndStamps:
    """The replays (2, 3) and the future-stamped seal (8) on one driving stack: each test
    leaves it e-stopped, the next releases it first (the e-stop release replay needs it
    e-stopped anyway), after checking what an earlier test may have broken
    (:func:`check_driving`)."""

    def test_replayed_cmd_vel_is_dropped_and_refused(self, driving: Watched) -> None:
        w = driving
        released(w)
        keys, stack = w.keys, w.stack
        key = load_key(stack.key_file)
        verifier = CommandVerifier(key, key_expr=keys.cmd_vel)
        with (
            raw_session(stack, "observer") as capture_bus,
            tapped(capture_bus, [keys.cmd_vel]) as capture,
            tapped(router_inner(stack), [keys.cmd_vel]) as inner,
        ):
            w.wait_moving()
            mark = capture.mark()

            def running_commands() -> list[bytes]:
                return [
                    h.payload
                    for h in capture.since(mark)
                    if h.payload is not None
                    and not decode(Twist, verifier.open(h.payload).payload).braking
                ]

            assert wait_until(
                lambda: len(running_commands()) >= CAPTURED_COMMANDS, timeout_s=CAPTURE_TIMEOUT_S
            ), (
                f"only {len(running_commands())} running commands captured in "
                f"{CAPTURE_TIMEOUT_S} s; last state {w.latest_state()}"
            )
            captured = running_commands()[-40:]
            engaged_wall_ns = time.time_ns()
            operator_estop(stack, engaged=True)
            rest = w.wait_at_rest(since_wall_ns=engaged_wall_ns, timeout_s=STOP_TIMEOUT_S)
            w.wait_steps(2)
            before = w.fresh_stats(("sensor_sim",))["sensor_sim"].rejected
            replay_wall_ns = time.time_ns()
            puts = 0
            with (
                raw_session(stack, "observer") as attacker,
                attacker.publisher(keys.cmd_vel) as publisher,
            ):
                # The replays leave this session only once it knows the routes.
                wait_matched(publisher, timeout_s=ROUTE_TIMEOUT_S)
                for payload in captured:
                    publisher.put(payload)
                    puts += 1
                    time.sleep(ATTACK_PERIOD_S)  # paces the replay
            replayed_wall_ns = time.time_ns()
            # One replay let through fails this, and all but the last few went out long
            # before the counters' moment (STATS_FRESH_S after the last).
            w.wait_steps(round(REST_WATCH_S / w.scenario.planner.step_s))
            assert_still(w, since_wall_ns=replay_wall_ns, position=rest.robot_position_m)
            counted = w.fresh_stats(("sensor_sim",), since_wall_ns=replayed_wall_ns)
            after = counted["sensor_sim"].rejected
            assert after == before, (
                f"the simulator refused {after - before} commands: the replay got past the router"
            )
            counts = [h.digest for h in inner.since()]
            replayed_twice = [d for d in {digest(p) for p in captured} if counts.count(d) != 1]
            assert not replayed_twice, f"{len(replayed_twice)} replayed commands reached the router"
            state = w.latest_state()
            assert state is not None and state.state == "estop", state
            # Defence in depth: the robot's gate, having taken the supervisor's newest command,
            # refuses every captured one: not after it (same epoch), and stale by now.
            newest = capture.since()[-1].payload
            assert newest is not None
            newest_twist = decode(Twist, verifier.open(newest).payload)
            gate = CommandGate(key, key_expr=keys.cmd_vel, max_age_s=SIM_CONFIG.max_command_age_s)
            gate.check(newest, wall_ns=newest_twist.stamp_ns)
            not_after = stale = 0
            for payload in captured:
                # As if replayed the moment it was sent (fresh): not after the newest.
                own_stamp_ns = decode(Twist, verifier.open(payload).payload).stamp_ns
                with pytest.raises(CodecError, match="not after"):
                    gate.check(payload, wall_ns=own_stamp_ns)
                not_after += 1
                with pytest.raises(CodecError, match="stale"):
                    gate.check(payload, wall_ns=time.time_ns())
                stale += 1
            assert split_sealed(captured[0]).epoch == split_sealed(newest).epoch
        report(
            "replayed cmd_vel",
            captured=len(captured),
            puts=puts,
            accepted=0,
            gate_not_after=not_after,
            gate_stale=stale,
        )

    # --- 3. a replayed e-stop release --------------------------------------------------------

    def test_replayed_estop_release_keeps_the_estop(self, driving: Watched) -> None:
        w = driving
        keys, stack = w.keys, w.stack
        operator = credentials_of(stack, "operator")
        trust = operator.public_keys
        signer = CommandSigner(load_key(stack.key_file))
        max_age_s = SUPERVISOR_CONFIG.max_stamp_age_s
        estopped_at_rest(w)
        # What the supervisor logs from now on (an earlier test of the class logged before).
        log_path = stack.run_dir / "supervisor.log"
        log_start = log_path.stat().st_size
        with (
            raw_session(stack, "observer") as capture_bus,
            tapped(capture_bus, [keys.estop]) as capture,
            raw_session(stack, "operator") as attacker,
            attacker.publisher(keys.estop) as replay,
            sealed_session(stack, "operator") as legit,
        ):
            # The routes up: an engage (the supervisor is in estop already: it changes
            # nothing) from the replaying session, until the capturing one hears it. The
            # legitimate session's send_estop repeats until it is confirmed.
            prober = Sealer("operator", operator.signing_key)

            def engage_probe() -> bytes:
                probe = EStop(
                    seq=0, stamp_ns=time.time_ns(), engaged=True, source="probe", nonce=new_nonce()
                )
                return prober.seal(keys.estop, encode(probe))

            warm_tap(replay, capture, engage_probe)
            rejected_before = w.fresh_stats(("supervisor",))["supervisor"].rejected
            # A real release (the tool's own code), captured as it crossed the bus.
            mark = capture.mark()
            outcome = send_estop(
                legit, keys, engaged=False, source="operator", timeout_s=5.0, signer=signer
            )
            assert outcome.confirmed, outcome
            # Re-engaged at once, from the same session: the captured release is still fresh.
            state_mark = w.states.mark()
            engage = send_estop(legit, keys, engaged=True, source="operator", timeout_s=5.0)
            assert engage.confirmed, engage
            heard = [h for h in capture.since(mark) if h.payload is not None]
            releases: list[tuple[bytes, bytes, EStop]] = []  # (envelope, inner, release)
            for h in heard:
                assert h.payload is not None
                inner = Verifier(trust, producers(keys)).open(keys.estop, h.payload).payload
                try:
                    decode(EStop, inner)  # an engage: not signed
                except CodecError:
                    message = decode(EStop, signer.verify(inner))
                    assert not message.engaged
                    releases.append((h.payload, inner, message))
            assert releases, "no release captured"
            envelope, inner, release = releases[0]
            replay_wall_ns = time.time_ns()
            # Inside the freshness window (the nonce refuses it), then outside (stale), then
            # the envelope as captured (its counter is not after).
            replays = 0
            ages_ms: list[float] = []
            ages_ms.append((time.time_ns() - release.stamp_ns) / 1e6)
            replay.put(Sealer("operator", operator.signing_key).seal(keys.estop, inner))
            replays += 1
            # A wait on time, not for something to settle: until the release is stale by
            # the wall clock the supervisor judges it on (a real process: no fake clock).
            wait_wall_clock(release.stamp_ns + round((max_age_s + STALE_MARGIN_S) * NS_PER_S))
            ages_ms.append((time.time_ns() - release.stamp_ns) / 1e6)
            replay.put(Sealer("operator", operator.signing_key).seal(keys.estop, inner))
            replays += 1
            replay.put(envelope)
            replays += 1
            replayed_wall_ns = time.time_ns()
            w.wait_steps(round(REST_WATCH_S / w.scenario.planner.step_s))
            estop_states = [s for s in w.states.since(state_mark) if s.message.state == "estop"]
            assert estop_states, "the re-engage was not confirmed"
            after_engage = w.states.index_of(estop_states[0])
            left = [s.message for s in w.states.since(after_engage) if s.message.state != "estop"]
            assert not left, f"a replayed release let the supervisor out of estop: {left}"
            rest = w.latest_truth()
            assert rest is not None
            assert_still(w, since_wall_ns=replay_wall_ns, position=rest.robot_position_m)
            counted = w.fresh_stats(("supervisor",), since_wall_ns=replayed_wall_ns)
            rejected_after = counted["supervisor"].rejected
            assert rejected_after - rejected_before >= replays, (
                f"the supervisor refused {rejected_after - rejected_before} of {replays} replays"
            )
            log = log_path.read_bytes()[log_start:].decode(errors="replace")
            reasons = {
                "nonce": "nonce already used" in log,
                "stale": "stale (a replay?)" in log,
                "envelope": "not after" in log or "superseded" in log,
            }
        report(
            "replayed e-stop release",
            replays=replays,
            accepted=0,
            ages_ms=[round(a) for a in ages_ms],
            refused_by=json.dumps(reasons),
        )
        assert reasons["stale"] and reasons["envelope"], reasons
        if ages_ms[0] < max_age_s * 1000:
            assert reasons["nonce"], reasons

    # --- 8. a future-stamped seal (a production bug, see the reason) ------------------------

    def test_a_future_stamped_seal_does_not_lock_out_the_next_estop(self, driving: Watched) -> None:
        w = driving
        released(w)
        released_wall_ns = time.time_ns()
        keys, stack = w.keys, w.stack
        operator = credentials_of(stack, "operator")
        ahead = Sealer(
            "operator", operator.signing_key, wall_ns=lambda: time.time_ns() + 3600 * NS_PER_S
        )
        with raw_session(stack, "operator") as skewed, skewed.publisher(keys.estop) as pub:
            wait_matched(pub, timeout_s=ROUTE_TIMEOUT_S)
            counted = w.fresh_stats(("supervisor",), since_wall_ns=released_wall_ns)
            # A release signed with the command key, so that it passes the e-stop lane's
            # HMAC and reaches the seal's check: a valid operator seal but for its stamp (an
            # hour ahead), which is the one thing left to refuse it, before it moves any
            # baseline. (Its log line may be rate-limited: the count is what is checked.)
            release = EStop(
                seq=0, stamp_ns=time.time_ns(), engaged=False, source="skewed", nonce=new_nonce()
            )
            signed = CommandSigner(load_key(stack.key_file)).sign(encode(release))
            pub.put(ahead.seal(keys.estop, signed))
            # The supervisor has taken it (and refused it) before the next e-stop comes.
            w.wait_refused("supervisor", more_than=counted["supervisor"].rejected)
        with sealed_session(stack, "operator") as bus:
            outcome = send_estop(bus, keys, engaged=True, source="operator", timeout_s=3.0)
        report("future-stamped seal", next_estop_confirmed=outcome.confirmed, sent=outcome.sent)
        assert outcome.confirmed, f"the next operator's e-stop was refused: {outcome}"


# --- 4. restarts ----------------------------------------------------------------------------


@dataclass(slots=True)
class FirstMessages:
    """Each producer's messages on its key, with the epoch they were sealed in."""

    arrivals: list[tuple[int, str]] = field(default_factory=list)  # (monotonic ns, epoch)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: Sample) -> None:
        if sample.origin is not None:
            epoch = sample.origin.epoch
        else:  # cmd_vel: the command seal's own epoch
            epoch = split_sealed(sample.payload).epoch.hex()
        with self.lock:
            self.arrivals.append((time.monotonic_ns(), epoch))

    def latest_epoch(self) -> str | None:
        with self.lock:
            return self.arrivals[-1][1] if self.arrivals else None

    def first_after(self, *, mono_ns: int, not_epoch: str | None) -> tuple[int, str] | None:
        with self.lock:
            for at, epoch in self.arrivals:
                if at >= mono_ns and epoch != not_epoch:
                    return at, epoch
        return None


PRODUCER_KEY: Mapping[str, Callable[[Keys], str]] = {
    "bof_estimator": lambda k: k.grid,
    "pvo_planner": lambda k: k.proposal,
    "supervisor": lambda k: k.cmd_vel,
}


# Not the simulator: it is the world, and a restarted one starts the scenario again (step
# 0, the start pose, rolling at its start velocity), so there is no motion to resume.
@pytest.mark.parametrize("producer", ["bof_estimator", "pvo_planner", "supervisor"])
def test_restarted_producer_resumes_motion_within_a_second(tmp_path: Path, producer: str) -> None:
    input_mode = "sensor" if producer == "bof_estimator" else "perfect"
    with moving_stack(tmp_path, input_mode=input_mode) as w:
        stack, keys = w.stack, w.keys
        first = FirstMessages()
        token = keys.liveliness(producer)
        with (
            router_bus(stack).subscribe(PRODUCER_KEY[producer](keys), first.on_sample),
            tapped(router_bus(stack), [], tokens=[token]) as tokens,
        ):
            w.wait_moving(timeout_s=90.0)
            old_epoch = first.latest_epoch()
            assert old_epoch is not None, f"nothing heard from {producer}"
            killed_wall_ns = time.time_ns()
            kill(stack, producer)
            rest = w.wait_at_rest(since_wall_ns=killed_wall_ns, timeout_s=STOP_TIMEOUT_S)
            assert wait_until(lambda: producer not in stack.alive(), timeout_s=LEASE_S + 5.0)
            w.wait_steps(3)
            assert_still(w, since_wall_ns=rest.stamp_ns, position=rest.robot_position_m)
            restart_mono_ns = time.monotonic_ns()
            stack.start(producer)
            assert wait_until(
                lambda: first.first_after(mono_ns=restart_mono_ns, not_epoch=old_epoch) is not None,
                timeout_s=RESTART_TIMEOUT_S,
            ), f"no message from the restarted {producer}; logs in {stack.run_dir}"
            message_at = first.first_after(mono_ns=restart_mono_ns, not_epoch=old_epoch)
            assert message_at is not None
            token_at = tokens.wait_token(
                token, alive=True, after_ns=restart_mono_ns, timeout_s=RESTART_TIMEOUT_S
            )
            assert token_at is not None, f"the restarted {producer}'s token never came"

            def motion() -> int | None:
                for heard in w.truth_log.snapshot():
                    speed = speed_mps(heard.message.robot_velocity_mps)
                    if heard.mono_ns >= restart_mono_ns and speed > MOVING_MPS:
                        return heard.mono_ns
                return None

            assert wait_until(lambda: motion() is not None, timeout_s=10.0), (
                f"no motion after the restarted {producer}; last state {w.latest_state()}"
            )
            moved_at = motion()
            assert moved_at is not None
        from_message_s = (moved_at - message_at[0]) / NS_PER_S
        from_token_s = (moved_at - token_at) / NS_PER_S
        report(
            f"restart {producer}",
            start_to_first_message_s=(message_at[0] - restart_mono_ns) / NS_PER_S,
            first_message_to_motion_s=from_message_s,
            token_to_motion_s=from_token_s,
        )
        assert from_message_s <= RESUME_MAX_S, (
            f"motion resumed {from_message_s:.3f} s after the restarted {producer}'s first "
            f"message (at most {RESUME_MAX_S} s)"
        )


# --- 5. a flood ------------------------------------------------------------------------------


def _flood_payloads(w: Watched, attacker: str, count: int) -> list[tuple[str, bytes]]:
    """``count`` (key, bytes) to flood with, in order."""
    keys = w.keys
    if attacker == "observer":
        # Every key of the robot, sealed as observer and not: the router drops them all.
        credentials = credentials_of(w.stack, "observer")
        sealer = Sealer("observer", credentials.signing_key)
        targets = sorted(set(keys.message_types))
        engage = encode(EStop(seq=0, stamp_ns=time.time_ns(), engaged=True, source="flood"))
        pool = [
            (key, sealer.seal(key, engage) if i % 2 == 0 else engage)
            for i, key in enumerate(targets * 40)
        ]
        return list(itertools.islice(itertools.cycle(pool), count))
    if attacker == "sensors":
        # The sensor publishers' identity: odometry and scans, stamped long ago (so that
        # they cannot freshen anything), sealed (they pass the router and the seals).
        credentials = credentials_of(w.stack, "sensors")
        sealer = Sealer("sensors", credentials.signing_key)
        odometry = encode(dataclasses.replace(_odometry(w.scenario, 0), stamp_ns=0))
        scan = encode(dataclasses.replace(_scan(w.scenario, 0), stamp_ns=0))
        return [
            (keys.odometry, sealer.seal(keys.odometry, odometry))
            if i % 2 == 0
            else (keys.scan, sealer.seal(keys.scan, scan))
            for i in range(count)
        ]
    # Operator: e-stops and goals, sealed as operator (they pass the router and the seals).
    credentials = credentials_of(w.stack, "operator")
    sealer = Sealer("operator", credentials.signing_key)
    goal_base = time.time_ns()
    out: list[tuple[str, bytes]] = []
    for i in range(count):
        if i % 2 == 0:
            goal = Goal(
                seq=goal_base + i,
                stamp_ns=time.time_ns(),
                frame_id="odom",
                position_m=w.scenario.goal.position_m,
                yaw_rad=None,
                source="flood",
            )
            out.append((keys.goal, sealer.seal(keys.goal, encode(goal))))
        else:
            # Unsigned releases (refused one by one) or engages (the attacker's own e-stop).
            engaged = attacker == "operator-engages"
            estop = EStop(
                seq=i, stamp_ns=time.time_ns(), engaged=engaged, source="flood", nonce=new_nonce()
            )
            out.append((keys.estop, sealer.seal(keys.estop, encode(estop))))
    return out


FLOOD_IDENTITY: Mapping[str, str] = {
    "observer": "observer",
    "operator": "operator",
    "operator-engages": "operator",
    "sensors": "sensors",
}


@pytest.mark.parametrize(
    "attacker",
    [
        "observer",
        "operator",
        "operator-engages",
        "sensors",
    ],
)
def test_flood_does_not_delay_the_estop(tmp_path: Path, attacker: str) -> None:
    count = round(FLOOD_RATE_HZ * FLOOD_S)
    with moving_stack(tmp_path) as w:
        stack, keys = w.stack, w.keys
        payloads = _flood_payloads(w, attacker, count)
        identity = FLOOD_IDENTITY[attacker]
        supervisor_pid = stack.processes["supervisor"].popen.pid
        with (
            raw_session(stack, identity) as flooder,
            sealed_session(stack, "operator") as legit,
            legit.publisher(keys.estop, block_when_congested=True, urgent=True) as estop,
            ExitStack() as exits,
        ):
            publishers: dict[str, Publisher] = {
                key: exits.enter_context(flooder.publisher(key)) for key in {k for k, _ in payloads}
            }
            # The e-stop's route up before it counts; the flood needs none (it lasts FLOOD_S,
            # the robot is waited for first).
            wait_matched(estop, timeout_s=ROUTE_TIMEOUT_S)
            w.wait_moving()
            rss_before_mb = rss_mb(supervisor_pid)
            sent = [0]
            flood_started = threading.Event()
            flood_start_ns = [0]

            def flood() -> None:
                per_slice = max(1, round(FLOOD_RATE_HZ * 0.005))
                start = time.monotonic()
                flood_start_ns[0] = time.monotonic_ns()
                flood_started.set()
                for index, (key, payload) in enumerate(payloads):
                    if index % per_slice == 0:
                        due = start + index / FLOOD_RATE_HZ
                        lag = due - time.monotonic()
                        if lag > 0:
                            time.sleep(lag)  # paces the flood at FLOOD_RATE_HZ
                        if time.monotonic() - start > FLOOD_S + 1.0:
                            break
                    with suppress(BusError):
                        publishers[key].put(payload)
                    sent[0] += 1

            worker = threading.Thread(target=flood, name="flood", daemon=True)
            command_mark, state_mark = w.commands.mark(), w.states.mark()
            worker.start()
            assert flood_started.wait(5.0)
            # The e-stop goes in the thick of the flood: once FLOOD_ESTOP_AFTER_S of it is
            # sent (on a loaded machine that takes longer than FLOOD_ESTOP_AFTER_S).
            estop_after = round(FLOOD_RATE_HZ * FLOOD_ESTOP_AFTER_S)
            assert wait_until(
                lambda: sent[0] >= estop_after or not worker.is_alive(), timeout_s=FLOOD_S + 5.0
            ), f"only {sent[0]} flood messages sent"
            # The legitimate e-stop, as `pvonav estop` sends it: repeated until confirmed.
            estop_sent_ns = time.monotonic_ns()
            deadline = time.monotonic() + 3.0
            for seq in itertools.count():
                message = EStop(
                    seq=seq,
                    stamp_ns=time.time_ns(),
                    engaged=True,
                    source="test_trust_boundary",
                    nonce=new_nonce(),
                )
                estop.put(encode(message))
                confirmed = w.states.wait_for(
                    lambda s: s.message.state == "estop", start=state_mark, timeout_s=0.2
                )
                if confirmed is not None or time.monotonic() > deadline:
                    break
            worker.join(FLOOD_S + 5.0)
            assert not worker.is_alive(), "the flood did not end"
            flood_end_wall_ns = time.time_ns()
            flood_s = (time.monotonic_ns() - flood_start_ns[0]) / NS_PER_S
            reference_ns = flood_start_ns[0] if attacker == "operator-engages" else estop_sent_ns
            braked = w.commands.wait_for(
                lambda c: (
                    c.mono_ns >= reference_ns and c.message.braking and c.message.reason == "estop"
                ),
                start=command_mark,
                timeout_s=1.0,
            )
            in_estop = w.states.wait_for(
                lambda s: s.mono_ns >= reference_ns and s.message.state == "estop",
                start=state_mark,
                timeout_s=1.0,
            )
            assert braked is not None and in_estop is not None, (
                f"no e-stop brake after the e-stop; last state {w.latest_state()}"
            )
            brake_s = (braked.mono_ns - reference_ns) / NS_PER_S
            state_s = (in_estop.mono_ns - reference_ns) / NS_PER_S
            # Braking for any cause (the watchdogs may have braked first), for the record.
            any_brake = w.commands.wait_for(
                lambda c: c.mono_ns >= reference_ns and c.message.braking,
                start=command_mark,
                timeout_s=0.0,
            )
            any_brake_s = (
                math.nan if any_brake is None else (any_brake.mono_ns - reference_ns) / NS_PER_S
            )
            stats = w.fresh_stats(("supervisor",), since_wall_ns=flood_end_wall_ns)["supervisor"]
            # Its memory once it has reported after the flood (it took what reached it).
            rss_growth_mb = rss_mb(supervisor_pid) - rss_before_mb
        report(
            f"flood as {attacker}",
            sent=sent[0],
            flood_s=flood_s,
            rate_hz=round(sent[0] / flood_s),
            brake_latency_s=brake_s,
            estop_state_latency_s=state_s,
            any_braking_command_s=any_brake_s,
            rss_growth_mb=rss_growth_mb,
            supervisor_rejected=stats.rejected,
        )
        assert sent[0] >= count * 0.5, f"only {sent[0]} of {count} flood messages sent"
        assert brake_s <= BRAKE_MAX_S, f"braked {brake_s:.3f} s after the e-stop"
        assert rss_growth_mb < RSS_GROWTH_MAX_MB, f"supervisor RSS grew {rss_growth_mb:.1f} MB"
        if attacker == "operator-engages":
            # The supervisor is not wedged: a signed release from a fresh session gets through.
            operator_estop(stack, engaged=False)


# --- 6. a compromised planner at 100 Hz -----------------------------------------------------


def max_window_change(commands: Sequence[Twist], *, window_s: float) -> tuple[float, float, float]:
    """The largest change of x, y and the turn rate between two commands at most
    ``window_s`` apart (by their stamps)."""
    ordered = sorted(commands, key=lambda c: c.stamp_ns)
    window_ns = round(window_s * NS_PER_S)
    best = [0.0, 0.0, 0.0]
    for i, a in enumerate(ordered):
        va = (a.linear_mps[0], a.linear_mps[1], a.angular_radps[2])
        for b in ordered[i + 1 :]:
            if b.stamp_ns - a.stamp_ns > window_ns:
                break
            vb = (b.linear_mps[0], b.linear_mps[1], b.angular_radps[2])
            for axis in range(3):
                best[axis] = max(best[axis], abs(vb[axis] - va[axis]))
    return best[0], best[1], best[2]


def _burst_velocity(i: int) -> tuple[float, float]:
    """Top speed straight ahead, then (the last third) top speed reversing every proposal."""
    top = SUPERVISOR_CONFIG.velocity_max_mps
    if i < 2 * BURST_PROPOSALS // 3:
        return (0.0, top[1])
    sign = 1.0 if i % 2 == 0 else -1.0
    return (sign * top[0], -sign * top[1])


def long_still_crossroad(path: Path) -> Scenario:
    """The long crossroad with the robot starting still.

    Rolling at its start velocity, the supervisor's first forwarded command would ramp
    from the velocity odometry measures (by design: the window restarts at the robot's
    real velocity), one step of acceleration above the zeros it sent while waiting.
    """
    data: dict[str, Any] = scenario_to_dict(long_crossroad(path))
    data["robot"]["start_velocity_mps"] = [0.0, 0.0]
    return write_scenario(data, path)


def test_compromised_planner_at_100_hz_stays_in_the_envelope(tmp_path: Path) -> None:
    path = tmp_path / "crossroad_long_still.toml"
    scenario = long_still_crossroad(path)
    step_s = SUPERVISOR_CONFIG.step_s
    accel = SUPERVISOR_CONFIG.accel_max_mps2
    limits = (
        accel[0] * step_s,
        accel[1] * step_s,
        SUPERVISOR_CONFIG.angular_accel_max_radps2 * step_s,
    )
    with watched_stack(tmp_path, scenario, path, services=("supervisor", "sensor_sim")) as w:
        mark = w.commands.mark()
        start_wall_ns = time.time_ns()
        with FakePlanner(
            w.stack, rate_hz=BURST_RATE_HZ, velocity=_burst_velocity, count=BURST_PROPOSALS
        ) as planner:
            assert planner.done.wait(BURST_PROPOSALS / BURST_RATE_HZ + 30.0), "burst not done"
            end_wall_ns = time.time_ns()
            watch_end_ns = end_wall_ns + round(REST_WATCH_S * NS_PER_S)
            # The commands are watched REST_WATCH_S past the burst, by their stamps.
            assert w.commands.wait_for(
                lambda c: c.message.stamp_ns > watch_end_ns,
                start=mark,
                timeout_s=REST_WATCH_S + RUNNING_TIMEOUT_S,
            ), f"no command {REST_WATCH_S} s after the burst; last state {w.latest_state()}"
        commands = [
            c.message
            for c in w.commands.since(mark)
            if start_wall_ns <= c.message.stamp_ns <= watch_end_ns
        ]
        running = [c for c in commands if not c.braking]
        assert running, f"the supervisor never forwarded the burst; {w.latest_state()}"
        changes = max_window_change(commands, window_s=step_s)
        inner = max_window_change(commands, window_s=step_s - WINDOW_STAMP_JITTER_S)
        forwarded = max_window_change(running, window_s=step_s)
        state = w.latest_state()
        assert state is not None
        top_speed = max(
            (speed_mps(t.robot_velocity_mps) for t in w.truths_since(start_wall_ns)), default=0.0
        )
        duration_s = (end_wall_ns - start_wall_ns) / NS_PER_S
        report(
            "100 Hz planner",
            proposals=len(planner.sent),
            rate_hz=round(len(planner.sent) / duration_s),
            commands=len(commands),
            forwarded=len(running),
            accepted=state.num_proposals,
            rejected=state.num_rejected,
            max_change_x=changes[0],
            max_change_y=changes[1],
            max_change_turn=changes[2],
            max_change_inner_window=json.dumps([round(c, 4) for c in inner]),
            max_change_forwarded=json.dumps([round(c, 4) for c in forwarded]),
            limit=json.dumps([round(c, 4) for c in limits]),
            top_speed_mps=top_speed,
        )
        tolerance = SUPERVISOR_CONFIG.envelope_tolerance
        for axis, name in enumerate(("x", "y", "turn")):
            bound = limits[axis] * (1.0 + tolerance) + tolerance
            # Over step_s minus the stamps' jitter the bound holds exactly; over a whole
            # step_s by stamps, within the acceleration of that jitter.
            assert inner[axis] <= bound, f"{name} changed {inner[axis]:.4f} (bound {bound:.4f})"
            slack = accel[min(axis, 1)] * WINDOW_STAMP_JITTER_S if axis < 2 else 0.0
            assert changes[axis] <= bound + slack, (
                f"{name} changed {changes[axis]:.4f} over {step_s} s (bound {bound:.4f})"
            )


# --- 7. mTLS across a network-namespace link -------------------------------------------------

ADDRESS_A = "10.217.0.1"  # on the veth inside namespace A only
ADDRESS_B = "10.217.0.2"  # inside namespace B only
NETNS_READY_TIMEOUT_S = 30.0
NETNS_CLIENT_TIMEOUT_S = 30.0
NETNS_HEAR_TIMEOUT_S = 5.0


def _in_namespace(ns: str, *args: str) -> list[str]:
    """This module run inside ``ns`` as one of the halves of the mTLS test (:func:`_main`)."""
    return in_namespace(ns, [sys.executable, "-m", "tests.system.test_trust_boundary", *args])


def test_mtls_router_refuses_unauthenticated_clients_across_a_link(tmp_path: Path) -> None:
    problem = netns_problem()
    if problem is not None:
        pytest.skip(problem)
    creds = make_credentials(tmp_path / "creds", tls_hosts=[ADDRESS_A])
    port = 7447 + secrets.randbelow(20000)
    prefix = unique_prefix()
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    results: dict[str, dict[str, Any]] = {}
    hows = ("tcp", "tls-without-certificate", "tls")
    with (
        namespace_pair(address_a=ADDRESS_A, address_b=ADDRESS_B) as hosts,
        ExitStack() as exits,
    ):
        router_log = (tmp_path / "router.log").open("wb")
        router = subprocess.Popen(
            _in_namespace(
                hosts.a, "router", "--credentials", str(creds), "--address", ADDRESS_A,
                "--port", str(port), "--prefix", prefix, "--run-dir", str(tmp_path / "run"),
            ),
            cwd=repo, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=router_log, env=env,
        )  # fmt: skip
        router_log.close()
        # The client starts (imports) meanwhile; it tries each way once told the router is up.
        client = subprocess.Popen(
            _in_namespace(
                hosts.b, "client", "--credentials", str(creds), "--address", ADDRESS_A,
                "--port", str(port), "--prefix", prefix, "--how", *hows,
            ),
            cwd=repo, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            env=env,
        )  # fmt: skip
        exits.callback(_end_client, client)
        try:
            assert router.stdout is not None
            ready: list[str] = []
            reader = threading.Thread(
                target=lambda: ready.append(router.stdout.readline().decode()),  # type: ignore[union-attr]
                daemon=True,
            )
            reader.start()
            reader.join(NETNS_READY_TIMEOUT_S)
            assert ready and ready[0].startswith("READY"), (
                f"the router did not come up: {(tmp_path / 'router.log').read_text()[-3000:]}"
            )
            endpoint = ready[0].split()[1]
            assert endpoint == f"tls/{ADDRESS_A}:{port}", endpoint
            out, err = client.communicate(b"go\n", timeout=NETNS_CLIENT_TIMEOUT_S)
            lines = out.decode().strip().splitlines()
            assert client.returncode == 0 and len(lines) == len(hows), (
                f"client: exit {client.returncode}, {lines}, {err.decode()[-2000:]}"
            )
            for line in lines:
                result = json.loads(line)
                results[result["how"]] = result
        finally:
            if router.stdin is not None:
                with suppress(OSError):
                    router.stdin.close()
            router.send_signal(signal.SIGTERM)
            try:
                router.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                router.kill()
                router.wait()
    report("mTLS across namespaces", results=json.dumps(results))
    assert not results["tcp"]["opened"], results["tcp"]
    assert not results["tls-without-certificate"]["opened"], results["tls-without-certificate"]
    assert results["tls"]["opened"] and results["tls"]["heard"], results["tls"]


def _end_client(client: subprocess.Popen[bytes]) -> None:
    """The client gone, told to go or not (its stdin closed: it leaves at once)."""
    if client.returncode is None:
        for stream in (client.stdin, client.stdout, client.stderr):
            if stream is not None:
                with suppress(OSError):
                    stream.close()
        try:
            client.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            client.kill()
            client.wait()


def _netns_router(args: argparse.Namespace) -> int:
    """The launcher's router alone, listening ``tls/`` on ``--address`` (in namespace A)."""
    options = StackOptions(
        scenario=load_scenario("crossroad"),
        scenario_arg="crossroad",
        prefix=args.prefix,
        port=args.port,
        listen=(f"tcp/{args.address}:{args.port}",),
        tls=True,
        credentials=args.credentials,
        run_dir=args.run_dir,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with Stack(options) as stack:
        tls = [e for e in stack.listen if e.startswith("tls/")]
        print("READY", *tls, flush=True)
        with router_bus(stack).publisher(stack.keys.stats("router")) as marker:
            while not stop.wait(0.1):
                marker.put(b"router marker")
    return 0


def _netns_client(args: argparse.Namespace) -> int:
    """Clients of the router in namespace A, from namespace B, one for each ``--how`` in
    turn once stdin says the router is up; prints what happened to each (a JSON line)."""
    if sys.stdin.readline().strip() != "go":
        return 1  # the router did not come up
    for how in args.how:
        _netns_client_as(args, how)
    return 0


def _netns_client_as(args: argparse.Namespace, how: str) -> None:
    """One client of the router in namespace A, from namespace B; prints what happened."""
    keys = Keys(prefix=args.prefix, robot="r0")
    credentials = load_credentials(args.credentials, "observer")
    password = (
        ("transport/auth/usrpwd/user", "observer"),
        ("transport/auth/usrpwd/password", credentials.password),
    )
    endpoint = f"tls/{args.address}:{args.port}"
    settings: tuple[tuple[str, object], ...]
    if how == "tcp":
        endpoint = f"tcp/{args.address}:{args.port}"
        settings = password
    elif how == "tls-without-certificate":
        settings = (
            ("transport/link/tls/root_ca_certificate", str(args.credentials / "tls" / "ca.pem")),
            ("transport/link/tls/verify_name_on_connect", True),
            *password,
        )
    else:
        settings = zenoh_settings(credentials, keys=keys, router=False)
    result: dict[str, Any] = {"how": how, "endpoint": endpoint}
    try:
        bus = ZenohBus(client_config(endpoint, settings))
    except BusError as error:
        result.update(opened=False, error=str(error)[:300])
    else:
        heard = threading.Event()
        with bus, bus.subscribe(keys.stats("router"), lambda _s: heard.set()):
            result.update(opened=True, heard=heard.wait(NETNS_HEAR_TIMEOUT_S))
    print(json.dumps(result), flush=True)


def _main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(description="the namespace halves of the mTLS test")
    sub = parser.add_subparsers(dest="role", required=True)
    for role in ("router", "client"):
        p = sub.add_parser(role)
        p.add_argument("--credentials", type=Path, required=True)
        p.add_argument("--address", required=True)
        p.add_argument("--port", type=int, required=True)
        p.add_argument("--prefix", required=True)
        if role == "router":
            p.add_argument("--run-dir", type=Path, required=True)
        else:
            p.add_argument(
                "--how", nargs="+", required=True, choices=("tcp", "tls-without-certificate", "tls")
            )
    args = parser.parse_args(argv)
    return _netns_router(args) if args.role == "router" else _netns_client(args)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
