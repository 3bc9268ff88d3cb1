"""Helpers for the system tests: the services as real processes over real Zenoh.

Every stack here binds 127.0.0.1 only (the launcher's router session on a
free port, the services its clients), multicast scouting
off, under a key prefix of its own, with its logs in the test's temporary
folder; every wait is bounded by a deadline and every session is closed by
a ``with`` block whatever the test does.

Every session joins a stack's router with credentials (:mod:`shared.trust`):
the test's own sessions too. :func:`identity_bus` opens one as an identity of
the running stack, sealing what it puts and checking what it hears, as that
identity's service would; :func:`raw_identity_bus` opens one that puts bytes as
they are (the test seals them itself with :func:`identity_sealer`, or not at
all), for input that a :class:`~shared.secure_bus.SecureBus` would never send.
The launcher's own session (``stack.bus``) is the router identity, whose puts
every consumer refuses: tests never publish through it, unless to show that.

What the tests observe, each on the launcher's own router session, in a
:class:`MessageLog` (what a callback hears, in order, waited on with a deadline):

* :class:`CommandLog`: every ``cmd_vel`` the supervisor sends, signature
  checked with the stack's key, with the monotonic time it arrived.
* :class:`StateLog`: the supervisor's ``supervisor/state`` messages.
* :class:`ProposalLog`: every proposal on the bus (the planner's and the test's own).
* :class:`TruthLog`, or ground truth by step through ``services.launcher.stack_run.monitored``.

Nothing here sleeps for things to settle: a new session's routes are waited
for (:func:`warm_route`: a probe heard; :func:`wait_matched`: Zenoh's matching
status), anything else with :func:`wait_until` or :meth:`MessageLog.wait_for`.
"""

from __future__ import annotations

import hashlib
import math
import re
import signal
import struct
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Generic, TypeVar

import pytest
import zenoh

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_run import StackRun, monitored
from services.sensor_sim.config import SensorSimConfig
from services.supervisor.config import SupervisorConfig
from shared.auth import AuthError, load_key
from shared.bus import Bus, Publisher, Sample, ZenohBus
from shared.clock import NS_PER_S
from shared.command_gate import CommandVerifier
from shared.config import load_config_file, toml_text
from shared.envelope import MAGIC, Sealer, Verifier
from shared.keys import Keys
from shared.messages import (
    CodecError,
    GroundTruth,
    Proposal,
    SupervisorState,
    Twist,
    decode,
    encode,
)
from shared.scenario import Scenario, load_scenario, scenario_to_dict
from shared.secure_bus import RefusedCallback, SecureBus
from shared.trust import Credentials, load_credentials, producers, zenoh_settings
from shared.zenoh_config import ZenohOptions, build_zenoh_config

# Two hosts on one machine (network namespaces), re-exported: they live in a module of their
# own, light enough for the monitors that run inside the namespaces (this one imports torch).
from .netns import NamespacePair, in_namespace, namespace_pair, netns_problem  # noqa: F401

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
START_TIMEOUT_S = 60.0  # four Python processes importing torch on two shared cores
# Scheduling and delivery on a loaded two-core machine: added to every deadline
# that the services' configuration gives, never instead of it.
SLACK_S = 0.3

SUPERVISOR_CONFIG: SupervisorConfig = load_config_file(
    SupervisorConfig, DEPLOY / "services" / "supervisor.toml"
)
SIM_CONFIG: SensorSimConfig = load_config_file(
    SensorSimConfig, DEPLOY / "services" / "sensor_sim.toml"
)
TICK_S = SUPERVISOR_CONFIG.command_period_s
_PEER_CONFIG = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "peer.json5"))
# A killed peer's liveliness tokens vanish at the latest after the Zenoh lease.
LEASE_S = float(_PEER_CONFIG.get_json("transport/link/tx/lease")) / 1000.0
# How long a publisher with congestion control "block" waits on a full queue
# before Zenoh closes the link (microseconds in the config).
BLOCK_WAIT_S = (
    float(
        _PEER_CONFIG.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")
    )
    / 1e6
)

T = TypeVar("T")

_STOP_LINE = re.compile(
    r"^(?P<time>\S+ \S+) WARNING supervisor\[(?P<pid>\d+)\] \S+: stop: state (?P<state>\w+), "
    r"cause (?P<cause>\S+), wall (?P<wall_ns>\d+) ns, monotonic (?P<mono_ns>\d+) ns"
)
_FAULT_LINE = re.compile(
    r"^(?P<time>\S+ \S+) WARNING (?P<service>\w+)\[(?P<pid>\d+)\] \S+: fault (?P<cause>[^:\s]+)"
    r"(?:: (?P<detail>.*))?$"
)


def unique_prefix() -> str:
    """A key prefix no other test (or engineer on this machine) uses."""
    return f"t{uuid.uuid4().hex[:10]}"


def wait_until(predicate: Callable[[], bool], *, timeout_s: float, poll_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passed; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


def speed_mps(velocity_mps: Sequence[float]) -> float:
    return math.hypot(velocity_mps[0], velocity_mps[1])


# --- sessions as an identity of a running stack -----------------------------------------------


def identity_credentials(stack: Stack, identity: str) -> Credentials:
    """``identity``'s credentials from the stack's credentials folder."""
    return load_credentials(stack.credentials_dir, identity)


def session_options(folder: Path, identity: str, *, keys: Keys, endpoint: str) -> ZenohOptions:
    """A client of the router at ``endpoint`` proving ``identity`` of the credentials
    ``folder`` (user and password)."""
    credentials = load_credentials(folder, identity)
    return ZenohOptions(
        mode="client",
        connect=(endpoint,),
        listen=(),
        settings=zenoh_settings(credentials, keys=keys, router=False),
    )


@contextmanager
def raw_session(folder: Path, identity: str, *, keys: Keys, endpoint: str) -> Iterator[ZenohBus]:
    """An authenticated session as ``identity`` that puts bytes as given (no seal)."""
    options = session_options(folder, identity, keys=keys, endpoint=endpoint)
    with ZenohBus(build_zenoh_config(options)) as bus:
        yield bus


@contextmanager
def secure_session(
    folder: Path,
    identity: str,
    *,
    keys: Keys,
    endpoint: str,
    on_refused: RefusedCallback | None = None,
) -> Iterator[SecureBus]:
    """An authenticated session as ``identity`` that seals what it puts and checks what
    it hears (for a stack the test did not start itself: ``pvonav up``'s folder is
    :func:`shared.trust.stack_credentials_dir` of its port)."""
    credentials = load_credentials(folder, identity)
    with (
        raw_session(folder, identity, keys=keys, endpoint=endpoint) as inner,
        SecureBus(inner, credentials, keys, on_refused=on_refused) as bus,
    ):
        yield bus


def identity_options(stack: Stack, identity: str) -> ZenohOptions:
    """A client of the stack's router proving ``identity``."""
    return session_options(
        stack.credentials_dir, identity, keys=stack.keys, endpoint=stack.endpoint
    )


@contextmanager
def raw_identity_bus(stack: Stack, identity: str) -> Iterator[ZenohBus]:
    """An authenticated session as ``identity`` of a running stack that puts bytes as
    given (no seal).

    The router lets it put only ``identity``'s keys; consumers refuse what it
    puts unless the test sealed it (:func:`identity_sealer`).
    """
    with raw_session(
        stack.credentials_dir, identity, keys=stack.keys, endpoint=stack.endpoint
    ) as bus:
        yield bus


@contextmanager
def identity_bus(
    stack: Stack, identity: str, *, on_refused: RefusedCallback | None = None
) -> Iterator[SecureBus]:
    """A session as ``identity`` of a running stack that seals what it puts and checks
    what it hears.

    Its epoch is new: on every key it puts, it supersedes a running service of
    the same identity for every consumer (as that service's restart would).
    Inject as an identity that is not running, or expect that.
    """
    with secure_session(
        stack.credentials_dir,
        identity,
        keys=stack.keys,
        endpoint=stack.endpoint,
        on_refused=on_refused,
    ) as bus:
        yield bus


def identity_sealer(stack: Stack, identity: str) -> Sealer:
    """A sealer as ``identity``, with a fresh epoch (a new session of it)."""
    return Sealer(identity, identity_credentials(stack, identity).signing_key)


def seal_in_session(
    credentials: Credentials, key: str, payload: bytes, *, epoch: bytes, counter: int
) -> bytes:
    """``payload`` sealed for ``key`` as ``credentials.identity`` in the session ``epoch``
    with ``counter``, stamped now: the wire format of :mod:`shared.envelope`'s doc, built
    here (a :class:`~shared.envelope.Sealer` numbers its own session from 0)."""
    identity = credentials.identity.encode()
    header = struct.pack(">Qq", counter, time.time_ns())
    digest = hashlib.sha256(payload).digest()
    signed = b"".join((MAGIC, key.encode(), b"\0", identity, epoch, header, digest))
    signature = credentials.signing_key.sign(signed)
    return b"".join((MAGIC, bytes((len(identity),)), identity, epoch, header, signature, payload))


class SessionTap:
    """Puts messages *in* a running producer's own session on one key.

    It follows the producer's messages as the router hears them (identity,
    epoch, counter: :mod:`shared.envelope`) and seals the test's with the same
    identity and epoch and the counters after the producer's, as the wire
    format documented there says. To every consumer they are that producer's
    next messages, a fault of its own (a stale burst, a braking proposal);
    the producer's own next ones with those counters are then refused as
    replays. An impostor's new session would instead supersede the producer's
    for good (its restart, to every consumer).
    """

    def __init__(self, stack: Stack, identity: str, key: str) -> None:
        self._credentials = identity_credentials(stack, identity)
        self._identity = identity
        self._key = key
        self._verifier = Verifier(self._credentials.public_keys, producers(stack.keys))
        self._cond = threading.Condition()
        self._epoch: bytes | None = None
        self._counter = -1
        self._heard: list[bytes] = []  # the producer's payloads, in order
        self._declaration = router_session(stack).subscribe(key, self._on_sample)

    def _on_sample(self, sample: Sample) -> None:
        try:
            opened = self._verifier.open(sample.key, sample.payload)
        except AuthError:
            return
        if opened.origin.identity != self._identity:
            return
        epoch = bytes.fromhex(opened.origin.epoch)
        with self._cond:
            if epoch != self._epoch:  # the producer (re)started: a new session to follow
                self._epoch, self._counter = epoch, opened.counter
            else:
                self._counter = max(self._counter, opened.counter)
            self._heard.append(opened.payload)
            self._cond.notify_all()

    def next_payload(self, *, timeout_s: float) -> bytes | None:
        """The payload of the producer's next message (heard after this call)."""
        with self._cond:
            mark = len(self._heard)
            self._cond.wait_for(lambda: len(self._heard) > mark, timeout=timeout_s)
            return self._heard[mark] if len(self._heard) > mark else None

    def seal(self, payload: bytes, *, skip: int = 0) -> bytes:
        """``payload`` sealed as the producer's next message (``skip`` counters left out:
        room for one of its own in flight, which then comes before or is refused)."""
        with self._cond:
            if self._epoch is None:
                raise AssertionError(f"no message of {self._identity} heard on {self._key} yet")
            epoch = self._epoch
            self._counter += 1 + skip
            counter = self._counter
        return seal_in_session(self._credentials, self._key, payload, epoch=epoch, counter=counter)

    def close(self) -> None:
        self._declaration.close()

    def __enter__(self) -> SessionTap:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def router_session(stack: Stack) -> Bus:
    """The launcher's router session without its seal checks: what the router hears."""
    assert isinstance(stack.bus, SecureBus)
    return stack.bus.inner


def warm_route(stack: Stack, publisher: Publisher, *, timeout_s: float = 5.0) -> None:
    """Put ``b"warm-up"`` on a raw publisher until the router hears one: a new session's
    first samples may go before its route does. Consumers refuse the warm-ups (unsealed)."""
    with router_session(stack).subscriber(publisher.key, capacity=1024) as probe:

        def heard() -> bool:
            publisher.put(b"warm-up")
            sample = probe.recv(0.01)
            return sample is not None and sample.payload == b"warm-up"

        assert wait_until(heard, timeout_s=timeout_s), f"no route for {publisher.key}"


def wait_matched(publisher: Publisher, *, timeout_s: float = 5.0) -> None:
    """Wait until ``publisher.matched()``, for a session that cannot :func:`warm_route`: one
    whose puts the router drops (an attacker's), or that must put only what the test
    counts."""
    assert wait_until(publisher.matched, timeout_s=timeout_s, poll_s=0.002), (
        f"no subscriber matched {publisher.key} within {timeout_s} s"
    )


# --- scenarios -----------------------------------------------------------------------------


def write_scenario(data: Mapping[str, object], path: Path) -> Scenario:
    """Write a scenario table as TOML and load it back (validated as a file is)."""
    path.write_text(toml_text(data))
    return load_scenario(path)


def long_crossroad(
    path: Path, *, approach_m: float = 80.0, input_mode: str = "perfect", max_steps: int = 3000
) -> Scenario:
    """The shipped crossroad with its south corridor ``approach_m`` long.

    The junction, its walls and its two discs are those of
    ``deploy/scenarios/crossroad.toml``; only the corridor the robot starts in
    is longer, so that it drives at full speed for tens of seconds before it
    reaches the junction (by then the discs are long gone): a fault injected
    on the way finds the robot moving, far from anything it could hit when it
    stops.
    """
    data: dict[str, Any] = scenario_to_dict(load_scenario("crossroad"))
    x_min, _, x_max, y_max = data["world"]["bounds_m"]
    corridor_top_m = -1.5  # the junction's south edge (the walls' inner corners)
    y_min = corridor_top_m - approach_m
    data["name"] = "crossroad_long"
    data["description"] = f"crossroad with a {approach_m:g} m south corridor"
    data["input"] = input_mode
    data["max_steps"] = max_steps
    data["world"]["bounds_m"] = [x_min, y_min, x_max, y_max]
    for wall in data["static_obstacles"]:
        if wall["center_m"][1] < 0.0:  # the two south walls reach down the corridor
            wall["center_m"] = [wall["center_m"][0], 0.5 * (y_min + corridor_top_m)]
            wall["size_m"] = [wall["size_m"][0], approach_m]
    data["robot"]["start_m"] = [0.0, y_min + 2.0]
    return write_scenario(data, path)


def sim_config_file(path: Path, **fields: object) -> Path:
    """``deploy/services/sensor_sim.toml`` with some fields replaced (a TOML file)."""
    import tomllib

    with (DEPLOY / "services" / "sensor_sim.toml").open("rb") as f:
        data: dict[str, object] = tomllib.load(f)
    data.update(fields)
    path.write_text(toml_text(data))
    return path


# --- observers -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Received:
    """A message and when the test's session got it (monotonic and wall ns)."""

    mono_ns: int
    wall_ns: int
    message: Any


class MessageLog(Generic[T]):
    """What a callback hears, in order, and waits on it with a deadline.

    The bus's thread appends (:meth:`append`, or a subclass's ``on_sample``); the
    test reads a snapshot, or waits for the first item from an index on that
    satisfies a predicate (:meth:`wait_for`), never for time to pass.
    """

    def __init__(self) -> None:
        self.items: list[T] = []
        self.rejected: list[str] = []  # what a subclass's on_sample could not take
        self.cond = threading.Condition()

    def append(self, item: T) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()

    def reject(self, reason: str) -> None:
        with self.cond:
            self.rejected.append(reason)

    def snapshot(self) -> list[T]:
        with self.cond:
            return list(self.items)

    def mark(self) -> int:
        """Index of the next item: ``since(mark)`` gives what came after."""
        with self.cond:
            return len(self.items)

    def index_of(self, item: T) -> int:
        with self.cond:
            return next(i for i, x in enumerate(self.items) if x is item)

    def since(self, mark: int = 0) -> list[T]:
        with self.cond:
            return self.items[mark:]

    def wait_for(
        self, predicate: Callable[[T], bool], *, start: int = 0, timeout_s: float
    ) -> T | None:
        """The first item from index ``start`` on that satisfies ``predicate`` (called once
        per item, in order), waiting up to ``timeout_s`` for it; None after that."""
        deadline = time.monotonic() + timeout_s
        index = start
        with self.cond:
            while True:
                while index < len(self.items):
                    if predicate(self.items[index]):
                        return self.items[index]
                    index += 1
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self.cond.wait(remaining)


class _Log(MessageLog[Received]):
    """Decoded messages, each with when the test's session got it."""

    def add(self, message: object) -> None:
        self.append(Received(time.monotonic_ns(), time.time_ns(), message))


class CommandLog(_Log):
    """Every ``cmd_vel``: the seal checked with the stack's key, then decoded."""

    def __init__(self, key: bytes, *, key_expr: str) -> None:
        super().__init__()
        self._verifier = CommandVerifier(key, key_expr=key_expr)

    def on_sample(self, sample: Sample) -> None:
        try:
            self.add(decode(Twist, self._verifier.open(sample.payload).payload))
        except (AuthError, CodecError) as error:
            self.reject(str(error))


class StateLog(_Log):
    def on_sample(self, sample: Sample) -> None:
        try:
            self.add(decode(SupervisorState, sample.payload))
        except CodecError as error:
            self.reject(str(error))


class ProposalLog(_Log):
    def on_sample(self, sample: Sample) -> None:
        try:
            self.add(decode(Proposal, sample.payload))
        except CodecError as error:
            self.reject(str(error))


class TruthLog(_Log):
    """Ground truth as it arrives (``StackRun.truths`` keeps it by step, without times)."""

    def on_sample(self, sample: Sample) -> None:
        try:
            self.add(decode(GroundTruth, sample.payload))
        except CodecError as error:
            self.reject(str(error))


@dataclass(slots=True)
class Observed:
    """A running stack and what the test hears of it."""

    stack: Stack
    run: StackRun
    commands: CommandLog
    states: StateLog
    proposals: ProposalLog

    # --- ground truth --------------------------------------------------------

    def truths(self) -> list[GroundTruth]:
        """Every ground truth so far, by step."""
        return [self.run.truths[k] for k in sorted(dict(self.run.truths))]

    def latest_truth(self) -> GroundTruth | None:
        truths = dict(self.run.truths)
        return truths[max(truths)] if truths else None

    def truths_since(self, wall_ns: int) -> list[GroundTruth]:
        return [t for t in self.truths() if t.stamp_ns >= wall_ns]

    def collisions(self) -> list[int]:
        return [t.step for t in self.truths() if t.collision]

    def wait_moving(self, *, min_speed_mps: float = 0.5, timeout_s: float = 20.0) -> GroundTruth:
        """Wait until the robot is driven (supervisor running) faster than ``min_speed_mps``."""

        def moving() -> bool:
            truth = self.latest_truth()
            if truth is None or truth.done:
                return False
            last = self.commands.snapshot()[-1:] or None
            running = last is not None and not last[0].message.braking
            return running and speed_mps(truth.robot_velocity_mps) > min_speed_mps

        if not wait_until(moving, timeout_s=timeout_s):
            states = self.states.snapshot()
            pytest.fail(
                f"robot not moving faster than {min_speed_mps} m/s within {timeout_s} s; "
                f"last truth {self.latest_truth()}, last supervisor state "
                f"{states[-1].message if states else None}"
            )
        truth = self.latest_truth()
        assert truth is not None and not truth.done, "the run ended before the fault"
        return truth

    def steps_seen(self) -> int:
        """How many steps the simulator has published."""
        return len(self.run.truths)

    def at_rest_since(self, wall_ns: int) -> GroundTruth | None:
        """The first ground truth stamped after ``wall_ns`` with the robot at rest."""
        for truth in self.truths_since(wall_ns):
            if speed_mps(truth.robot_velocity_mps) == 0.0:
                return truth
        return None

    def wait_at_rest(self, *, since_wall_ns: int, timeout_s: float) -> GroundTruth | None:
        """Wait for :meth:`at_rest_since`; None after ``timeout_s``."""
        wait_until(lambda: self.at_rest_since(since_wall_ns) is not None, timeout_s=timeout_s)
        return self.at_rest_since(since_wall_ns)

    # --- the supervisor ------------------------------------------------------

    def log_path(self, service: str) -> Path:
        return self.stack.run_dir / f"{service}.log"


def supervisor_stops(log_path: Path) -> list[dict[str, str]]:
    """The supervisor's ``stop: state ..., cause ...`` lines, parsed, in order."""
    if not log_path.exists():
        return []
    return [m.groupdict() for m in map(_STOP_LINE.match, log_path.read_text().splitlines()) if m]


def fault_lines(log_path: Path, *, cause: str) -> list[dict[str, str | None]]:
    """A service's ``fault <cause>: <detail>`` lines (``shared.service.Counters.fault``)."""
    if not log_path.exists():
        return []
    matches = map(_FAULT_LINE.match, log_path.read_text().splitlines())
    return [m.groupdict() for m in matches if m and m["cause"] == cause]


def log_time_ns(stamp: str) -> int:
    """``2026-12-14 17:28:54,994`` (``logging``'s asctime, local time) as wall ns."""
    parsed = datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f")
    return round(parsed.timestamp() * NS_PER_S)


def wait_for_stop_log(
    log_path: Path, *, cause: str, since_wall_ns: int, timeout_s: float = 3.0
) -> dict[str, str] | None:
    """The first supervisor stop line with ``cause`` whose wall time is after ``since_wall_ns``."""
    found: list[dict[str, str]] = []

    def logged() -> bool:
        for stop in supervisor_stops(log_path):
            if stop["cause"] == cause and int(stop["wall_ns"]) >= since_wall_ns:
                found.append(stop)
                return True
        return False

    wait_until(logged, timeout_s=timeout_s, poll_s=0.05)
    return found[0] if found else None


# --- stacks --------------------------------------------------------------------------------


@contextmanager
def observed_stack(
    scenario: Scenario,
    scenario_path: Path,
    *,
    run_dir: Path,
    clock: str = "realtime",
    services: Sequence[str] | None = None,
    without: frozenset[str] = frozenset(),
    extra_args: Mapping[str, tuple[str, ...]] | None = None,
    wait_for: Sequence[str] | None = None,
) -> Iterator[Observed]:
    """A stack under a unique prefix, observed from its router session, stopped on exit.

    Starts ``services`` (default: the stack's own list) and waits until
    ``wait_for`` (default: the same) are alive.
    """
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock=clock,
        without=without,
        prefix=unique_prefix(),
        run_dir=run_dir,
        extra_args=dict(extra_args or {}),
    )
    with ExitStack() as exits:
        stack = exits.enter_context(Stack(options))
        assert stack.bus is not None
        commands = CommandLog(load_key(stack.key_file), key_expr=stack.keys.cmd_vel)
        states = StateLog()
        proposals = ProposalLog()
        exits.enter_context(stack.bus.subscribe(stack.keys.cmd_vel, commands.on_sample))
        exits.enter_context(stack.bus.subscribe(stack.keys.supervisor_state, states.on_sample))
        exits.enter_context(stack.bus.subscribe(stack.keys.proposal, proposals.on_sample))
        run = exits.enter_context(monitored(stack))
        names = tuple(options.services if services is None else services)
        for name in names:
            stack.start(name)
        alive = tuple(names if wait_for is None else wait_for)
        assert stack.wait_alive(alive, timeout_s=START_TIMEOUT_S), (
            f"not alive after {START_TIMEOUT_S} s: {sorted(set(alive) - stack.alive())}; "
            f"logs in {run_dir}"
        )
        yield Observed(stack=stack, run=run, commands=commands, states=states, proposals=proposals)


def kill(stack: Stack, name: str) -> None:
    """SIGKILL a service and reap it."""
    popen = stack.processes[name].popen
    popen.send_signal(signal.SIGKILL)
    popen.wait(timeout=10.0)


def publish_proposal(
    publisher: Publisher,
    *,
    seq: int,
    stamp_ns: int,
    velocity_mps: tuple[float, float],
    braking: bool = False,
) -> Proposal:
    """Publish a well-formed proposal, as the planner would."""
    proposal = Proposal(
        seq=seq,
        stamp_ns=stamp_ns,
        velocity_mps=velocity_mps,
        braking=braking,
        t_coll_s=0.0 if braking else 1.0,
        p_collision=1.0 if braking else 0.0,
        num_safe=0 if braking else 1,
        num_candidates=25,
        compute_ms=1.0,
        grid_seq=0,
        scan_seq=-1,
        scan_stamp_ns=stamp_ns,
    )
    publisher.put(encode(proposal))
    return proposal
