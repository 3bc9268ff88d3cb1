"""A TCP relay that delays, jitters and stalls a byte stream: the network between two hosts.

``tc netem`` is not available where the tests run, so the network's
impairments are made in user space: the relay accepts connections on one
address and opens one to its target for each, and copies bytes both ways,
holding each chunk it reads until its delivery time:

    deliver_at = max(previous chunk's deliver_at, arrival + delay ± jitter [+ retransmit_s])

* **Delay and jitter**: ``delay_s`` plus a uniform draw in ``[-jitter_s,
  jitter_s]`` (never below zero), from a ``random.Random`` seeded by the
  caller: the draws repeat from run to run; which bytes each one holds depends
  on how the kernel splits the stream into reads.
* **Order**: a TCP stream never reorders, so a chunk never overtakes the one
  before it: jitter delays the stream, as on a real link.
* **Loss**: on TCP a lost segment is retransmitted, and everything behind it
  waits (head-of-line blocking). ``loss`` is the chance that a chunk is "lost"
  once: it is then held ``retransmit_s`` longer (Linux's minimum RTO is
  200 ms), and the stream behind it with it.
* **Stall**: while ``stalled``, nothing is delivered (in that direction);
  what was read meanwhile is delivered in a burst when the stall ends, as TCP
  does after an outage shorter than its timeouts. A stall is a latency spike.
* **Backpressure**: each direction holds at most ``max_buffered_bytes``;
  beyond that the relay stops reading, so the sender's socket fills, as with
  a real link's window.

Each direction has its own settings (``up``: towards the target, ``down``:
back): a link is often slower one way, and the bulky direction is the one a
narrow link delays. Settings change at once for chunks read after the change;
chunks already held keep their delivery time (a shorter delay never makes data
overtake).

Used in process (``Relay``, an asyncio server, ``RelayThread`` to run it beside
synchronous code) and as a script for a test that runs it in a network
namespace::

    python tests/system/relay.py --listen 10.0.0.1:0 --target 127.0.0.1:7447 --seed 1

It prints JSON lines on stdout (``{"kind": "ready", "port": P}`` once
listening, ``{"kind": "set", ...}`` after each change, ``{"kind": "stats", ...}``
on request) and reads JSON lines on stdin: ``{"delay_ms": 30, "jitter_ms":
10, "loss": 0.0, "retransmit_ms": 200, "stalled": false}`` (any subset; with
``"direction": "up"`` or ``"down"`` for one direction only, else both),
``{"stats": true}`` or ``{"reset": true}`` (close every relayed connection).
It exits when stdin closes or on SIGTERM/SIGINT.

No import from the project: it starts in a fraction of a second.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import random
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Coroutine, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

__all__ = ["DelayDraws", "Impairment", "Relay", "RelayStats", "RelayThread", "main"]

T = TypeVar("T")
Direction = Literal["up", "down"]
DIRECTIONS: tuple[Direction, ...] = ("up", "down")
CHUNK_BYTES = 64 * 1024
MAX_BUFFERED_BYTES = 32 * 1024 * 1024


@dataclass(frozen=True, slots=True, kw_only=True)
class Impairment:
    """What the relay does to the bytes it copies one way.

    Attributes:
        delay_s: fixed one-way delay added to every chunk.
        jitter_s: a uniform draw in ``[-jitter_s, jitter_s]`` added to the delay (the sum
            is never negative).
        loss: probability in [0, 1] that a chunk is lost once and retransmitted.
        retransmit_s: how much later a lost chunk arrives (with the stream behind it).
        stalled: deliver nothing until cleared.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    retransmit_s: float = 0.2
    stalled: bool = False

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s", "retransmit_s"):
            value = getattr(self, name)
            if not 0.0 <= value <= 60.0:
                raise ValueError(f"{name} must be in [0, 60] s, got {value!r}")
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"loss must be in [0, 1], got {self.loss!r}")

    @classmethod
    def from_json(cls, data: Mapping[str, object], *, base: Impairment) -> Impairment:
        """``base`` with the fields a control line names (``delay_ms``, ``jitter_ms``,
        ``loss``, ``retransmit_ms``, ``stalled``) replaced; unknown keys are refused."""
        names = {"delay_ms": "delay_s", "jitter_ms": "jitter_s", "retransmit_ms": "retransmit_s"}
        known = {*names, "loss", "stalled"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown settings {unknown}; allowed: {sorted(known)}")
        changes: dict[str, object] = {}
        for key, value in data.items():
            if key == "stalled":
                if not isinstance(value, bool):
                    raise ValueError(f"stalled must be true or false, got {value!r}")
                changes[key] = value
            elif isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key} must be a number, got {value!r}")
            elif key in names:
                changes[names[key]] = float(value) / 1e3
            else:
                changes[key] = float(value)
        return dataclasses.replace(base, **changes)  # type: ignore[arg-type]

    def to_json(self) -> dict[str, object]:
        return {
            "delay_ms": self.delay_s * 1e3,
            "jitter_ms": self.jitter_s * 1e3,
            "loss": self.loss,
            "retransmit_ms": self.retransmit_s * 1e3,
            "stalled": self.stalled,
        }


@dataclass(slots=True)
class RelayStats:
    """Counters since the relay started.

    Attributes:
        connections: connections accepted (and relayed: one to the target for each).
        refused: accepted connections whose target refused or could not be reached.
        bytes_up: bytes delivered from the accepting side to the target.
        bytes_down: bytes delivered from the target back.
        chunks_lost: chunks held back for a retransmission.
        max_hold_s: the longest a chunk was held (arrival to delivery).
    """

    connections: int = 0
    refused: int = 0
    bytes_up: int = 0
    bytes_down: int = 0
    chunks_lost: int = 0
    max_hold_s: float = 0.0

    def to_json(self) -> dict[str, object]:
        return dataclasses.asdict(self)


class DelayDraws:
    """The relay's random draws, from one generator seeded by the caller."""

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(seed)
        self.lost = 0

    def delay_s(self, impairment: Impairment) -> float:
        """How long the next chunk is held: delay, jitter, a retransmission if lost."""
        delay_s = impairment.delay_s
        if impairment.jitter_s > 0.0:
            delay_s = max(
                0.0, delay_s + self._rng.uniform(-impairment.jitter_s, impairment.jitter_s)
            )
        if impairment.loss > 0.0 and self._rng.random() < impairment.loss:
            self.lost += 1
            delay_s += impairment.retransmit_s
        return delay_s


@dataclass(slots=True)
class _Pipe:
    """One direction of one connection: chunks waiting for their delivery time."""

    direction: Direction
    held: deque[tuple[float, float, bytes]] = field(default_factory=deque)  # arrival, due, data
    held_bytes: int = 0
    last_due: float = 0.0
    changed: asyncio.Event = field(default_factory=asyncio.Event)


class Relay:
    """An asyncio TCP relay from ``listen`` to ``target`` with an ``Impairment`` (module doc).

    Args:
        listen: (host, port) to accept on; port 0 takes a free one (see ``port``).
        target: (host, port) each accepted connection is relayed to.
        seed: seeds the jitter and loss draws.
        impairment: the initial settings, both directions.
        max_buffered_bytes: per direction and connection, before reading pauses.
        clock: monotonic seconds (``time.monotonic``; a test may pass its own).
    """

    def __init__(
        self,
        *,
        listen: tuple[str, int],
        target: tuple[str, int],
        seed: int,
        impairment: Impairment | None = None,
        max_buffered_bytes: int = MAX_BUFFERED_BYTES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._listen = listen
        self._target = target
        self._draws = DelayDraws(seed)
        initial = impairment or Impairment()
        self._impairments = {direction: initial for direction in DIRECTIONS}
        self._max_buffered = max_buffered_bytes
        self._clock = clock
        self._server: asyncio.Server | None = None
        self._flowing = {direction: asyncio.Event() for direction in DIRECTIONS}
        for event in self._flowing.values():
            event.set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self.stats = RelayStats()

    def impairment(self, direction: Direction) -> Impairment:
        """The settings of one direction: ``up`` (to the target) or ``down`` (back)."""
        return self._impairments[direction]

    @property
    def port(self) -> int:
        """The port it listens on (after ``start``)."""
        assert self._server is not None, "start() first"
        port: int = self._server.sockets[0].getsockname()[1]
        return port

    def set(self, impairment: Impairment, *, direction: Direction | None = None) -> None:
        """Apply new settings to one direction, or to both (from the event loop's thread)."""
        for d in DIRECTIONS if direction is None else (direction,):
            self._impairments[d] = impairment
            if impairment.stalled:
                self._flowing[d].clear()
            else:
                self._flowing[d].set()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self._listen)

    async def close(self) -> None:
        """Stop accepting, close every relayed connection, wait for their tasks."""
        if self._server is not None:
            self._server.close()
        for writer in list(self._writers):
            writer.close()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()

    def reset_connections(self) -> int:
        """Close every relayed connection now (both sides see the link go); how many."""
        closed = 0
        for writer in list(self._writers):
            writer.close()
            closed += 1
        return closed // 2

    # --- internals ---------------------------------------------------------

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.stats.connections += 1
        try:
            target_reader, target_writer = await asyncio.open_connection(*self._target)
        except OSError:
            self.stats.refused += 1
            writer.close()
            return
        self._writers.update((writer, target_writer))

        def done(_: object) -> None:
            # One direction delivered its end (or failed): the link is gone both ways.
            for w in (writer, target_writer):
                w.close()
                self._writers.discard(w)

        routes: tuple[tuple[asyncio.StreamReader, asyncio.StreamWriter, Direction], ...] = (
            (reader, target_writer, "up"),
            (target_reader, writer, "down"),
        )
        for src, dst, direction in routes:
            pipe = _Pipe(direction=direction)
            reading = asyncio.ensure_future(self._read(src, pipe))
            writing = asyncio.ensure_future(self._write(dst, pipe))
            writing.add_done_callback(done)
            for task in (reading, writing):
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)

    async def _read(self, src: asyncio.StreamReader, pipe: _Pipe) -> None:
        while True:
            while pipe.held_bytes >= self._max_buffered:
                pipe.changed.clear()
                await pipe.changed.wait()
            try:
                data = await src.read(CHUNK_BYTES)
            except OSError:
                data = b""  # a reset ends the stream like a close, in its turn
            arrival = self._clock()
            delay_s = self._draws.delay_s(self._impairments[pipe.direction])
            due = max(pipe.last_due, arrival + delay_s)
            pipe.last_due = due
            self.stats.chunks_lost = self._draws.lost
            pipe.held.append((arrival, due, data))  # b"" (end of stream) is delivered in turn
            pipe.held_bytes += len(data)
            pipe.changed.set()
            if not data:
                return

    async def _write(self, dst: asyncio.StreamWriter, pipe: _Pipe) -> None:
        flowing = self._flowing[pipe.direction]
        while True:
            while not pipe.held:
                pipe.changed.clear()
                await pipe.changed.wait()
            arrival, due, data = pipe.held[0]
            # Due, and flowing: a stall that begins during the sleep holds the chunk too.
            while not flowing.is_set() or due > self._clock():
                await flowing.wait()
                wait_s = due - self._clock()
                if wait_s > 0.0:
                    await asyncio.sleep(wait_s)
            pipe.held.popleft()
            pipe.held_bytes -= len(data)
            pipe.changed.set()
            if not data:
                return
            self.stats.max_hold_s = max(self.stats.max_hold_s, self._clock() - arrival)
            if pipe.direction == "up":
                self.stats.bytes_up += len(data)
            else:
                self.stats.bytes_down += len(data)
            try:
                dst.write(data)
                await dst.drain()
            except OSError:
                return


class RelayThread:
    """A ``Relay`` on an event loop of its own thread, for synchronous tests (a context manager).

    ``set``, ``reset_connections`` and ``stats`` are safe to call from any thread.
    """

    def __init__(
        self,
        *,
        listen: tuple[str, int],
        target: tuple[str, int],
        seed: int,
        impairment: Impairment | None = None,
    ) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)

        async def make() -> Relay:
            relay = Relay(listen=listen, target=target, seed=seed, impairment=impairment)
            await relay.start()
            return relay

        self._make = make
        self._relay: Relay | None = None

    def __enter__(self) -> RelayThread:
        self._thread.start()
        self._relay = self._call(self._make())
        return self

    def __exit__(self, *exc: object) -> None:
        if self._relay is not None:
            self._call(self._relay.close())
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5.0)
        self._loop.close()

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout=10.0)

    @property
    def relay(self) -> Relay:
        assert self._relay is not None, "use it as a context manager"
        return self._relay

    @property
    def port(self) -> int:
        return self.relay.port

    def set(self, impairment: Impairment, *, direction: Direction | None = None) -> None:
        async def apply() -> None:
            self.relay.set(impairment, direction=direction)

        self._call(apply())

    def reset_connections(self) -> int:
        async def reset() -> int:
            return self.relay.reset_connections()

        return self._call(reset())

    def stats(self) -> RelayStats:
        async def copy() -> RelayStats:
            return dataclasses.replace(self.relay.stats)

        return self._call(copy())


# --- the script ----------------------------------------------------------------------------


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


async def _serve(args: argparse.Namespace) -> int:
    loop = asyncio.get_running_loop()
    impairment = Impairment(delay_s=args.delay_ms / 1e3, jitter_s=args.jitter_ms / 1e3)
    relay = Relay(listen=args.listen, target=args.target, seed=args.seed, impairment=impairment)
    await relay.start()
    stop = asyncio.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)

    def settings() -> dict[str, object]:
        return {d: relay.impairment(d).to_json() for d in DIRECTIONS}

    def emit(kind: str, **fields: object) -> None:
        line = json.dumps({"kind": kind, "t_ns": time.monotonic_ns(), **fields})
        with contextlib.suppress(BrokenPipeError):
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    def on_line(line: str) -> None:
        try:
            data = json.loads(line)
            if not isinstance(data, dict):
                raise ValueError(f"expected a JSON object, got {line.strip()!r}")
            if data.get("stats") is True:
                emit("stats", **relay.stats.to_json())
                return
            if data.get("reset") is True:
                emit("reset", closed=relay.reset_connections())
                return
            direction = data.pop("direction", None)
            if direction not in (None, *DIRECTIONS):
                raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
            changed = [
                (d, Impairment.from_json(data, base=relay.impairment(d)))
                for d in (DIRECTIONS if direction is None else (direction,))
            ]
            for d, impairment in changed:  # all checked before any is applied
                relay.set(impairment, direction=d)
        except ValueError as error:
            emit("error", error=str(error))
            return
        emit("set", **settings())

    def read_stdin() -> None:
        # A thread: asyncio's pipe readers need a loop policy dance that this does not.
        for line in sys.stdin:
            if line.strip():
                loop.call_soon_threadsafe(on_line, line)
        loop.call_soon_threadsafe(stop.set)  # stdin closed: whoever drove us is gone

    threading.Thread(target=read_stdin, daemon=True).start()
    emit("ready", port=relay.port, **settings())
    await stop.wait()
    await relay.close()
    emit("stats", **relay.stats.to_json())
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument("--listen", type=_address, required=True, help="HOST:PORT (port 0: any)")
    parser.add_argument("--target", type=_address, required=True, help="HOST:PORT to relay to")
    parser.add_argument("--seed", type=int, default=0, help="seeds the jitter and loss draws")
    parser.add_argument("--delay-ms", type=float, default=0.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    args = parser.parse_args(argv)
    return asyncio.run(_serve(args))


if __name__ == "__main__":
    sys.exit(main())
