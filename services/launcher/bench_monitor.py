"""The monitoring session of ``pvonav bench --stack`` and ``--scale``: what it hears, when.

One session in the launcher hears the chain's four keys (scan, grid,
proposal, ``cmd_vel``) and ground truth; each Zenoh callback takes the
wall-clock time of arrival first and reads the message after (grids off
Zenoh's thread). Every message becomes a :class:`Heard`, whatever wrote it:
the real services' messages (:func:`message_parsers`) or the floor chain's
echoes (:func:`services.launcher.bench_floor.echo_parsers`), so that both
are analysed by the same code (:func:`services.launcher.bench_measure.analyse`).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from shared.auth import AuthError
from shared.bus import Bus, Sample
from shared.codec import CodecError, unpack_map
from shared.command_gate import CommandVerifier
from shared.keys import Keys
from shared.messages import GridMsg, GroundTruth, LaserScan, Proposal, Twist, decode

__all__ = [
    "Arrivals",
    "Heard",
    "Monitor",
    "Parser",
    "Parsers",
    "message_parsers",
    "read_grid_header",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class Heard:
    """One message as the monitor heard it.

    Attributes:
        arrived_ns: wall-clock time of arrival at the monitor.
        stamp_ns: the message's own stamp (its publisher's wall clock).
        seq: the message's ``seq``.
        scan_seq: the scan it derives from (a scan: its own ``seq``).
        size_bytes: the payload's size, the seal left out.
        answers: a command that forwards a proposal (not braking, not waiting).
        compute_ms: a proposal's planning time (NaN elsewhere).
        num_objects: a grid's ``K`` (-1 elsewhere).
    """

    arrived_ns: int
    stamp_ns: int
    seq: int
    scan_seq: int
    size_bytes: int
    answers: bool = True
    compute_ms: float = math.nan
    num_objects: int = -1


Parser = Callable[[int, bytes], Heard]
"""``(arrived_ns, payload) -> Heard``; raises :class:`CodecError` or :class:`AuthError`."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Parsers:
    """How to read each of the chain's keys."""

    scan: Parser
    grid: Parser
    proposal: Parser
    command: Parser


def read_grid_header(payload: bytes) -> tuple[int, int, int, int]:
    """``(seq, stamp_ns, scan_seq, num_objects)`` of an encoded :class:`GridMsg`.

    Reads the map without building the message: the planner checks the
    arrays; the monitor, which shares the cores with the stack, only needs
    the stamps.

    Raises:
        CodecError: not a grid message.
    """
    body = unpack_map(payload, max_bytes=GridMsg.max_payload_bytes, what="GridMsg")
    if body.get("type") != GridMsg.type_tag:
        raise CodecError(f"GridMsg: not a grid message (type {body.get('type')!r})")
    values: list[int] = []
    for name in ("seq", "stamp_ns", "scan_seq", "num_objects"):
        value = body.get(name)
        if not isinstance(value, int) or isinstance(value, bool):
            raise CodecError(f"GridMsg.{name}: expected an int, got {value!r}")
        values.append(value)
    seq, stamp_ns, scan_seq, num_objects = values
    return seq, stamp_ns, scan_seq, num_objects


def message_parsers(verifier: CommandVerifier) -> Parsers:
    """The real services' messages; ``cmd_vel``'s seal checked with the robot's key."""

    def scan(arrived_ns: int, payload: bytes) -> Heard:
        s = decode(LaserScan, payload)
        return Heard(
            arrived_ns=arrived_ns,
            stamp_ns=s.stamp_ns,
            seq=s.seq,
            scan_seq=s.seq,
            size_bytes=len(payload),
        )

    def grid(arrived_ns: int, payload: bytes) -> Heard:
        seq, stamp_ns, scan_seq, num_objects = read_grid_header(payload)
        return Heard(
            arrived_ns=arrived_ns,
            stamp_ns=stamp_ns,
            seq=seq,
            scan_seq=scan_seq,
            size_bytes=len(payload),
            num_objects=num_objects,
        )

    def proposal(arrived_ns: int, payload: bytes) -> Heard:
        p = decode(Proposal, payload)
        return Heard(
            arrived_ns=arrived_ns,
            stamp_ns=p.stamp_ns,
            seq=p.seq,
            scan_seq=p.scan_seq,
            size_bytes=len(payload),
            compute_ms=p.compute_ms,
        )

    def command(arrived_ns: int, payload: bytes) -> Heard:
        # The seal only: a measurement, not the robot's gate (which the simulator runs).
        inner = verifier.open(payload).payload
        t = decode(Twist, inner)
        return Heard(
            arrived_ns=arrived_ns,
            stamp_ns=t.stamp_ns,
            seq=t.seq,
            scan_seq=t.scan_seq,
            size_bytes=len(inner),
            answers=not t.braking and t.source_seq >= 0,
        )

    return Parsers(scan=scan, grid=grid, proposal=proposal, command=command)


@dataclass(slots=True)
class Arrivals:
    """What the monitoring session heard, per key, in order of arrival."""

    scans: list[Heard] = field(default_factory=list)
    grids: list[Heard] = field(default_factory=list)
    proposals: list[Heard] = field(default_factory=list)
    commands: list[Heard] = field(default_factory=list)
    rejected: int = 0
    done: threading.Event = field(default_factory=threading.Event)
    first_answer: threading.Event = field(default_factory=threading.Event)


class Monitor:
    """Callbacks note the arrival time first; grids are read off Zenoh's thread."""

    def __init__(self, parsers: Parsers) -> None:
        self.arrivals = Arrivals()
        self._parsers = parsers
        self._lock = threading.Lock()
        self._grid_queue: queue.SimpleQueue[tuple[int, bytes] | None] = queue.SimpleQueue()
        self._grid_thread = threading.Thread(target=self._read_grids, name="grids", daemon=True)

    def __enter__(self) -> Monitor:
        self._grid_thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._grid_queue.put(None)
        self._grid_thread.join(timeout=10.0)

    @contextmanager
    def watching(self, bus: Bus, keys: Keys) -> Iterator[Monitor]:
        """Run the monitor on ``bus``, subscribed to ``keys``' chain and ground truth."""
        with ExitStack() as stack:
            stack.enter_context(self)
            for key, callback in (
                (keys.scan, self.on_scan),
                (keys.grid, self.on_grid),
                (keys.proposal, self.on_proposal),
                (keys.cmd_vel, self.on_command),
                (keys.ground_truth, self.on_truth),
            ):
                stack.enter_context(bus.subscribe(key, callback))
            yield self

    def snapshot(self) -> Arrivals:
        """A copy of what was heard so far (callbacks may still be appending)."""
        a = self.arrivals
        with self._lock:
            return Arrivals(
                scans=list(a.scans),
                grids=list(a.grids),
                proposals=list(a.proposals),
                commands=list(a.commands),
                rejected=a.rejected,
                done=a.done,
                first_answer=a.first_answer,
            )

    def _read(self, parse: Parser, arrived_ns: int, payload: bytes) -> Heard | None:
        try:
            return parse(arrived_ns, payload)
        except (CodecError, AuthError):
            with self._lock:
                self.arrivals.rejected += 1
            return None

    def _keep(self, into: list[Heard], heard: Heard | None) -> None:
        if heard is not None:
            with self._lock:
                into.append(heard)

    def _read_grids(self) -> None:
        while (item := self._grid_queue.get()) is not None:
            self._keep(self.arrivals.grids, self._read(self._parsers.grid, *item))

    def on_grid(self, sample: Sample) -> None:
        self._grid_queue.put((time.time_ns(), sample.payload))

    def on_scan(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        self._keep(self.arrivals.scans, self._read(self._parsers.scan, arrived_ns, sample.payload))

    def on_proposal(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        heard = self._read(self._parsers.proposal, arrived_ns, sample.payload)
        self._keep(self.arrivals.proposals, heard)

    def on_command(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        heard = self._read(self._parsers.command, arrived_ns, sample.payload)
        self._keep(self.arrivals.commands, heard)
        if heard is not None and heard.answers:
            self.arrivals.first_answer.set()

    def on_truth(self, sample: Sample) -> None:
        try:
            truth = decode(GroundTruth, sample.payload)
        except CodecError:
            return
        if truth.done:
            self.arrivals.done.set()
