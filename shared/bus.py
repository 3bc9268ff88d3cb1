"""The bus: a Protocol, a Zenoh implementation and an in-memory one for tests.

Services talk to a :class:`Bus` only (``node.py`` opens one, hands its
pieces to the loop, closes it in ``finally``/``with``). The same behaviour on
both implementations:

* :meth:`Bus.publisher` gives a :class:`Publisher` for one concrete key.
* :meth:`Bus.subscriber` gives a pull-style :class:`Subscriber`: a bounded
  mailbox the bus's thread fills and the service's loop reads with
  :meth:`Subscriber.latest` (non-blocking) or :meth:`Subscriber.recv`
  (blocking, with a timeout). ``latest_only=True`` keeps a single slot: a
  reader that falls behind gets the newest sample, never a queue of stale
  ones. A full FIFO mailbox drops its oldest sample rather than block the
  network thread; both count what they drop.
* :meth:`Bus.subscribe` calls a callback per sample, on the bus's thread
  (Zenoh's for :class:`ZenohBus`; the publisher's for :class:`InMemoryBus`):
  keep it short, hand the data off.
* :meth:`Bus.declare_liveliness` declares a token that lives as long as the
  handle (or the session); :meth:`Bus.watch_liveliness` reports
  ``(key, alive)`` for tokens appearing and vanishing, including (with
  ``history``) the ones alive already. A key is alive while at least one
  token on it is, as in Zenoh.
* A session's own publications reach its own subscribers.

Every handle and bus is a context manager and ``close()`` is idempotent;
closing a bus closes what it declared. Using a closed bus raises
:class:`BusError`; a malformed key raises ``ValueError``.

One module: the Protocol and its two implementations are held to the same
behaviour (the list above), share :class:`Handle` and :class:`Mailbox`, and
are read side by side whenever either changes.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, Self

import zenoh

from shared.keys import key_expr_intersects, validate_key, validate_key_expr

if TYPE_CHECKING:
    from shared.envelope import Origin

__all__ = [
    "DEFAULT_MAILBOX_CAPACITY",
    "Bus",
    "BusError",
    "Declaration",
    "Handle",
    "InMemoryBus",
    "LivelinessCallback",
    "Mailbox",
    "MemoryNetwork",
    "Publisher",
    "Sample",
    "SampleCallback",
    "Subscriber",
    "ZenohBus",
]

logger = logging.getLogger(__name__)

DEFAULT_MAILBOX_CAPACITY = 64


class BusError(RuntimeError):
    """The transport failed (session closed, Zenoh refused an operation)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Sample:
    """One received payload and the concrete key it was published on."""

    key: str
    payload: bytes
    origin: Origin | None = None
    """Who sealed it (:class:`shared.envelope.Origin`), when it came through a
    :class:`shared.secure_bus.SecureBus`; None on an unsealed bus."""


SampleCallback = Callable[[Sample], None]
LivelinessCallback = Callable[[str, bool], None]


class Declaration(Protocol):
    """Anything declared on a bus: closing it undeclares it."""

    def close(self) -> None: ...
    def __enter__(self) -> Self: ...
    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class Publisher(Declaration, Protocol):
    @property
    def key(self) -> str: ...

    def put(self, payload: bytes) -> None:
        """Publish ``payload``; raises :class:`BusError` once closed."""
        ...

    def matched(self) -> bool:
        """Whether this session knows a subscriber the key reaches (Zenoh's matching
        status): a put now goes out to it. A new session learns the router's
        subscriptions shortly after it opens; a put before that may go nowhere."""
        ...


class Subscriber(Declaration, Protocol):
    @property
    def key_expr(self) -> str: ...

    @property
    def num_received(self) -> int:
        """Samples that reached the mailbox."""
        ...

    @property
    def num_dropped(self) -> int:
        """Samples discarded unread: overwritten, or skipped by :meth:`latest`."""
        ...

    def latest(self) -> Sample | None:
        """The newest pending sample, discarding older pending ones; None if none."""
        ...

    def recv(self, timeout_s: float) -> Sample | None:
        """The oldest pending sample, waiting up to ``timeout_s``; None on timeout or close."""
        ...


class Bus(Protocol):
    def publisher(
        self, key: str, *, block_when_congested: bool = False, urgent: bool = False
    ) -> Publisher:
        """A publisher on ``key``.

        By default a sample meeting a full transmit queue is dropped: a
        sensor or command loop never stalls, and the next sample supersedes
        it. ``block_when_congested=True`` waits for the queue instead; use it
        for large, fragmented payloads (the grid), whose fragments would
        otherwise be dropped when the machine is briefly starved.
        ``urgent=True`` (the e-stop, velocity commands) sends at the
        transport's highest priority without batching.
        """
        ...

    def subscriber(
        self,
        key_expr: str,
        *,
        latest_only: bool = False,
        capacity: int = DEFAULT_MAILBOX_CAPACITY,
    ) -> Subscriber: ...

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Declaration: ...

    def declare_liveliness(self, key: str) -> Declaration: ...

    def watch_liveliness(
        self, key_expr: str, callback: LivelinessCallback, *, history: bool = True
    ) -> Declaration: ...

    def close(self) -> None: ...
    def __enter__(self) -> Self: ...
    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


# --- pieces both buses share -----------------------------------------------------------


class Handle:
    """Close-once context manager around an undeclare action."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare = undeclare
        self._closed = False
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._undeclare()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class Mailbox(Handle):
    """A bounded, thread-safe sample queue: the pull-style :class:`Subscriber`.

    With ``capacity == 1`` it is the keep-the-latest single slot.
    """

    def __init__(self, key_expr: str, *, capacity: int, undeclare: Callable[[], None]) -> None:
        super().__init__(undeclare)
        self._key_expr = key_expr
        self._items: deque[Sample] = deque(maxlen=capacity)
        self._cond = threading.Condition()
        self._num_received = 0
        self._num_dropped = 0

    @property
    def key_expr(self) -> str:
        return self._key_expr

    @property
    def num_received(self) -> int:
        return self._num_received

    @property
    def num_dropped(self) -> int:
        return self._num_dropped

    def push(self, sample: Sample) -> None:
        """Called on the bus's thread: O(1), never blocks on the reader."""
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self._num_dropped += 1  # deque(maxlen) evicts the oldest
            self._items.append(sample)
            self._num_received += 1
            self._cond.notify()

    def latest(self) -> Sample | None:
        with self._cond:
            if not self._items:
                return None
            newest = self._items[-1]
            self._num_dropped += len(self._items) - 1
            self._items.clear()
            return newest

    def recv(self, timeout_s: float) -> Sample | None:
        if not (math.isfinite(timeout_s) and timeout_s >= 0.0):
            raise ValueError(f"timeout_s must be finite and >= 0, got {timeout_s}")
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self.closed, timeout=timeout_s)
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        super().close()
        with self._cond:
            self._cond.notify_all()  # wake a reader blocked in recv()


def _check_capacity(latest_only: bool, capacity: int) -> int:
    if latest_only:
        return 1
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be an int >= 1, got {capacity!r}")
    return capacity


def _guarded(callback: Callable[..., None], what: str) -> Callable[..., None]:
    """Wrap a user callback so that its exception is logged, not raised into the bus thread."""

    def call(*args: object) -> None:
        try:
            callback(*args)
        except Exception:
            # The bus thread must survive a faulty handler; the handler's
            # owner sees the traceback in its log.
            logger.exception("callback for %s raised", what)

    return call


# --- Zenoh -------------------------------------------------------------------------------


def _undeclare(entity: zenoh.Publisher | zenoh.LivelinessToken | zenoh.Subscriber[None]) -> None:
    # Undeclaring after the session closed raises; the entity is gone anyway.
    with contextlib.suppress(zenoh.ZError):
        entity.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stub lacks the annotation


class _ZenohPublisher(Handle):
    """One Zenoh publisher that any thread may put on, and any thread close.

    zenoh's Python publisher is a Rust object borrowed for each call: undeclaring
    it while another thread's ``put`` holds it raises ``RuntimeError: Already
    borrowed``. So every use and the undeclare take ``_using`` in turn: a ``put``
    racing ``close`` either finishes first or finds the publisher closed.
    """

    def __init__(self, publisher: zenoh.Publisher, key: str) -> None:
        super().__init__(self._undeclare_when_unused)
        self._publisher = publisher
        self._key = key
        self._using = threading.Lock()

    def _undeclare_when_unused(self) -> None:
        with self._using:
            _undeclare(self._publisher)

    @property
    def key(self) -> str:
        return self._key

    def put(self, payload: bytes) -> None:
        with self._using:
            if self.closed:
                raise BusError(f"publisher on {self._key!r} is closed")
            try:
                self._publisher.put(payload)
            except zenoh.ZError as exc:
                raise BusError(f"put on {self._key!r} failed: {exc}") from None

    def matched(self) -> bool:
        with self._using:
            if self.closed:
                return False
            # A MatchingStatus at run time (its .matching), a bool in zenoh's type stubs.
            status: object = self._publisher.matching_status
        return bool(getattr(status, "matching", status))


class ZenohBus:
    """A :class:`Bus` over one Zenoh session (see :mod:`shared.zenoh_config`).

    The session opens in the constructor; close it with ``with ZenohBus(...)``
    or ``close()`` in ``finally``: an open session keeps the interpreter from
    exiting.
    """

    def __init__(self, config: zenoh.Config) -> None:
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open a Zenoh session: {exc}") from None
        self._lock = threading.Lock()
        self._handles: list[Handle] = []
        self._closed = False

    def _track(self, handle: Handle) -> None:
        with self._lock:
            self._handles = [h for h in self._handles if not h.closed]
            self._handles.append(handle)

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    def publisher(
        self, key: str, *, block_when_congested: bool = False, urgent: bool = False
    ) -> Publisher:
        validate_key(key)
        self._check_open()
        congestion = (
            zenoh.CongestionControl.BLOCK if block_when_congested else zenoh.CongestionControl.DROP
        )
        try:
            if urgent:
                # Zenoh's real-time priority queue is served before all others on every
                # link, and express skips batching: an e-stop overtakes a flood.
                pub = self._session.declare_publisher(
                    key,
                    congestion_control=congestion,
                    priority=zenoh.Priority.REAL_TIME,
                    express=True,
                )
            else:
                pub = self._session.declare_publisher(key, congestion_control=congestion)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a publisher on {key!r}: {exc}") from None
        handle = _ZenohPublisher(pub, key)
        self._track(handle)
        return handle

    def _declare_subscriber(
        self, key_expr: str, deliver: Callable[[Sample], None]
    ) -> zenoh.Subscriber[None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                deliver(Sample(key=str(sample.key_expr), payload=sample.payload.to_bytes()))

        try:
            return self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as exc:
            raise BusError(f"cannot subscribe to {key_expr!r}: {exc}") from None

    def subscriber(
        self,
        key_expr: str,
        *,
        latest_only: bool = False,
        capacity: int = DEFAULT_MAILBOX_CAPACITY,
    ) -> Subscriber:
        validate_key_expr(key_expr)
        size = _check_capacity(latest_only, capacity)
        self._check_open()
        # Our own single-slot mailbox rather than zenoh's RingChannel(1): same
        # keep-the-latest semantics, plus recv() with a timeout and counters.
        entity: list[zenoh.Subscriber[None]] = []
        mailbox = Mailbox(key_expr, capacity=size, undeclare=lambda: _undeclare(entity[0]))
        entity.append(self._declare_subscriber(key_expr, mailbox.push))
        self._track(mailbox)
        return mailbox

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Declaration:
        validate_key_expr(key_expr)
        self._check_open()
        sub = self._declare_subscriber(key_expr, _guarded(callback, key_expr))
        handle = Handle(lambda: _undeclare(sub))
        self._track(handle)
        return handle

    def declare_liveliness(self, key: str) -> Declaration:
        validate_key(key)
        self._check_open()
        try:
            token = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise BusError(f"cannot declare a liveliness token on {key!r}: {exc}") from None
        handle = Handle(lambda: _undeclare(token))
        self._track(handle)
        return handle

    def watch_liveliness(
        self, key_expr: str, callback: LivelinessCallback, *, history: bool = True
    ) -> Declaration:
        validate_key_expr(key_expr)
        self._check_open()
        guarded = _guarded(callback, key_expr)

        def on_sample(sample: zenoh.Sample) -> None:
            guarded(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        try:
            sub = self._session.liveliness().declare_subscriber(
                key_expr, on_sample, history=history
            )
        except zenoh.ZError as exc:
            raise BusError(f"cannot watch liveliness on {key_expr!r}: {exc}") from None
        handle = Handle(lambda: _undeclare(sub))
        self._track(handle)
        return handle

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
        try:
            for handle in handles:
                handle.close()
        finally:
            self._session.close()  # type: ignore[no-untyped-call]  # stub lacks the annotation

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# --- in memory -------------------------------------------------------------------------------


class MemoryNetwork:
    """The 'network' that several :class:`InMemoryBus` instances share.

    Thread-safe; delivery is synchronous (a ``put`` returns after every
    matching subscriber has its sample), which makes unit tests
    deterministic. Callbacks run outside the network's lock, so one may
    publish in turn.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._subscribers: dict[int, tuple[str, Callable[[Sample], None]]] = {}
        self._watchers: dict[int, tuple[str, LivelinessCallback]] = {}
        self._tokens: dict[int, str] = {}

    # -- pub/sub --

    def _add_subscriber(self, key_expr: str, deliver: Callable[[Sample], None]) -> int:
        with self._lock:
            sid = next(self._ids)
            self._subscribers[sid] = (key_expr, deliver)
            return sid

    def _remove_subscriber(self, sid: int) -> None:
        with self._lock:
            self._subscribers.pop(sid, None)

    def _publish(self, key: str, payload: bytes) -> None:
        sample = Sample(key=key, payload=payload)
        with self._lock:
            targets = [
                d for expr, d in self._subscribers.values() if key_expr_intersects(key, expr)
            ]
        for deliver in targets:
            deliver(sample)

    def _has_subscriber(self, key: str) -> bool:
        with self._lock:
            return any(key_expr_intersects(key, expr) for expr, _ in self._subscribers.values())

    # -- liveliness --

    def _count(self, key: str) -> int:
        return sum(1 for k in self._tokens.values() if k == key)

    def _notify(self, key: str, alive: bool) -> None:
        with self._lock:
            targets = [cb for expr, cb in self._watchers.values() if key_expr_intersects(key, expr)]
        for callback in targets:
            callback(key, alive)

    def _add_token(self, key: str) -> int:
        with self._lock:
            tid = next(self._ids)
            first = self._count(key) == 0
            self._tokens[tid] = key
        if first:
            self._notify(key, True)
        return tid

    def _remove_token(self, tid: int) -> None:
        with self._lock:
            key = self._tokens.pop(tid, None)
            last = key is not None and self._count(key) == 0
        if last and key is not None:
            self._notify(key, False)

    def _add_watcher(self, key_expr: str, callback: LivelinessCallback, *, history: bool) -> int:
        with self._lock:
            wid = next(self._ids)
            self._watchers[wid] = (key_expr, callback)
            alive = sorted({k for k in self._tokens.values() if key_expr_intersects(k, key_expr)})
        if history:
            for key in alive:
                callback(key, True)
        return wid

    def _remove_watcher(self, wid: int) -> None:
        with self._lock:
            self._watchers.pop(wid, None)

    def drop_liveliness(self, key: str) -> int:
        """Kill every token on ``key`` as a crashed process would; returns how many.

        Watchers see ``(key, False)``; the owners' handles become no-ops.
        """
        with self._lock:
            dead = [tid for tid, k in self._tokens.items() if k == key]
            for tid in dead:
                del self._tokens[tid]
        if dead:
            self._notify(key, False)
        return len(dead)

    def alive_keys(self) -> list[str]:
        """Keys with at least one live token, sorted."""
        with self._lock:
            return sorted(set(self._tokens.values()))


class _MemoryPublisher(Handle):
    def __init__(self, bus: InMemoryBus, key: str) -> None:
        super().__init__(lambda: None)
        self._bus = bus
        self._key = key

    @property
    def key(self) -> str:
        return self._key

    def put(self, payload: bytes) -> None:
        if self.closed:
            raise BusError(f"publisher on {self._key!r} is closed")
        self._bus._check_open()
        self._bus.network._publish(self._key, bytes(payload))

    def matched(self) -> bool:
        return not self.closed and self._bus.network._has_subscriber(self._key)


class InMemoryBus:
    """A :class:`Bus` inside one process, for unit tests.

    Buses built on the same :class:`MemoryNetwork` hear each other (pass one
    ``network`` to several); each bus without one gets its own. Closing a bus
    undeclares its subscribers and tokens, which watchers see as a clean
    exit; :meth:`MemoryNetwork.drop_liveliness` simulates a crash.
    """

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self._lock = threading.Lock()
        self._handles: list[Handle] = []
        self._closed = False

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    def _track(self, handle: Handle) -> None:
        with self._lock:
            self._handles = [h for h in self._handles if not h.closed]
            self._handles.append(handle)

    def publisher(
        self, key: str, *, block_when_congested: bool = False, urgent: bool = False
    ) -> Publisher:
        # Delivery in memory is synchronous and never congested: the flag only
        # keeps the signature the Protocol's.
        validate_key(key)
        self._check_open()
        handle = _MemoryPublisher(self, key)
        self._track(handle)
        return handle

    def subscriber(
        self,
        key_expr: str,
        *,
        latest_only: bool = False,
        capacity: int = DEFAULT_MAILBOX_CAPACITY,
    ) -> Subscriber:
        validate_key_expr(key_expr)
        size = _check_capacity(latest_only, capacity)
        self._check_open()
        sid: list[int] = []
        mailbox = Mailbox(
            key_expr, capacity=size, undeclare=lambda: self.network._remove_subscriber(sid[0])
        )
        sid.append(self.network._add_subscriber(key_expr, mailbox.push))
        self._track(mailbox)
        return mailbox

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Declaration:
        validate_key_expr(key_expr)
        self._check_open()
        sid = self.network._add_subscriber(key_expr, _guarded(callback, key_expr))
        handle = Handle(lambda: self.network._remove_subscriber(sid))
        self._track(handle)
        return handle

    def declare_liveliness(self, key: str) -> Declaration:
        validate_key(key)
        self._check_open()
        tid = self.network._add_token(key)
        handle = Handle(lambda: self.network._remove_token(tid))
        self._track(handle)
        return handle

    def watch_liveliness(
        self, key_expr: str, callback: LivelinessCallback, *, history: bool = True
    ) -> Declaration:
        validate_key_expr(key_expr)
        self._check_open()
        wid = self.network._add_watcher(key_expr, _guarded(callback, key_expr), history=history)
        handle = Handle(lambda: self.network._remove_watcher(wid))
        self._track(handle)
        return handle

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
        for handle in handles:
            handle.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
