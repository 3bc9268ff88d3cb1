"""The supervisor's intake: the callbacks on Zenoh's threads, which decode, check and queue.

Nothing here decides anything: every message becomes an :class:`Event` in a
bounded two-lane :class:`~services.supervisor.inbox.Inbox` (e-stops,
liveliness and shutdowns first), taken by the node's one loop. On a sealed
bus the e-stop comes in on a session of its own (:func:`estop_lane`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from services.supervisor.config import SupervisorConfig
from services.supervisor.inbox import Inbox
from services.supervisor.release import ReleaseGuard
from shared.auth import AuthError, CommandSigner
from shared.bus import Sample
from shared.envelope import Origin, peek
from shared.messages import CodecError, EStop, MessageBase, ServiceStats, decode
from shared.secure_bus import SecureBus
from shared.service import ServiceContext

__all__ = ["INBOX_DATA_CAPACITY", "INBOX_PRIORITY_CAPACITY", "Event", "Intake", "estop_lane"]

SERVICE = "supervisor"


@dataclass(frozen=True, slots=True)
class Event:
    kind: str  # proposal | grid | scan | odometry | estop | liveliness | leaving
    message: object
    received_ns: int
    received_wall_ns: int
    service: str = ""
    alive: bool = False
    verified: bool = False  # an e-stop message signed with the command key
    origin: Origin | None = None  # who sealed it (a sealed bus), for restarts


INBOX_DATA_CAPACITY = 1024
"""Proposals, grids, scans and odometry waiting for the loop (drop-oldest beyond)."""
INBOX_PRIORITY_CAPACITY = 256
"""E-stops and liveliness changes waiting (taken first; drop-oldest beyond)."""


@contextmanager
def estop_lane(
    ctx: ServiceContext,
    *,
    on_estop: Callable[[Sample], None],
    on_lane: Callable[[SecureBus], Callable[[Sample], None]],
) -> Iterator[None]:
    """Subscribe to the e-stop on a Zenoh session of its own where the bus is sealed: its
    own link from the router and its own receive thread, so that a flood on the data
    keys (each sample's signature checked on the main session's thread) cannot hold it
    back. On an unsealed bus, on the main session."""
    if not isinstance(ctx.bus, SecureBus) or ctx.open_session is None:
        with ctx.bus.subscribe(ctx.keys.estop, on_estop):
            yield
        return
    lane = ctx.open_session()
    assert isinstance(lane, SecureBus)
    with lane, lane.inner.subscribe(ctx.keys.estop, on_lane(lane)):
        yield


class Intake:
    """The callbacks (Zenoh's threads): decode, check, queue; nothing else."""

    def __init__(self, ctx: ServiceContext, *, config: SupervisorConfig, key: bytes) -> None:
        self._ctx = ctx
        self._clock = ctx.clock
        self._signer = CommandSigner(key)  # e-stop releases
        self._releases = ReleaseGuard(max_stamp_age_s=config.max_stamp_age_s)
        self._guard_lock = threading.Lock()  # on_estop runs on Zenoh's threads
        self.events: Inbox[Event] = Inbox(
            data_capacity=INBOX_DATA_CAPACITY, priority_capacity=INBOX_PRIORITY_CAPACITY
        )

    def _put(
        self,
        kind: str,
        message: object,
        *,
        priority: bool = False,
        service: str = "",
        alive: bool = False,
        verified: bool = False,
        origin: Origin | None = None,
    ) -> None:
        clock = self._clock
        event = Event(
            kind, message, clock.now_ns(), clock.wall_ns(), service, alive, verified, origin
        )
        self.events.put(event, priority=priority)

    def decoder(self, kind: str, message_type: type[MessageBase]) -> Callable[[Sample], None]:
        def on_sample(sample: Sample) -> None:
            try:
                message = decode(message_type, sample.payload)
            except CodecError as error:
                self._ctx.counters.reject(sample.key, error)
                return
            self._put(kind, message, origin=sample.origin)

        return on_sample

    def on_estop(self, sample: Sample) -> None:
        """Anyone may engage the e-stop (it only stops the robot); only a message signed
        with the command key may release it, so no stray process can undo the latch."""
        counters = self._ctx.counters
        verified = False
        try:
            message = decode(EStop, sample.payload)
        except CodecError as unsigned_error:
            try:
                message = decode(EStop, self._signer.verify(sample.payload))
                verified = True
            except AuthError as error:
                counters.reject(sample.key, AuthError(f"e-stop {error}"))
                return
            except CodecError:
                counters.reject(sample.key, unsigned_error)
                return
        if not message.engaged and not verified:
            counters.reject(sample.key, AuthError("e-stop release not signed: refused"))
            return
        if not message.engaged:
            with self._guard_lock:
                refused = self._releases.check(message, wall_ns=self._clock.wall_ns())
            if refused is not None:
                counters.reject(sample.key, AuthError(refused))
                return
        self._put("estop", message, priority=True, verified=verified)

    def on_estop_lane(self, sealed: SecureBus) -> Callable[[Sample], None]:
        """The e-stop's own session (see :func:`estop_lane`). Cheapest checks first, so a
        flood on the e-stop key itself costs microseconds a message: an engage acts before
        its seal is checked (it only stops the robot, and the router's access control
        already chose who may put it); a release must carry the command key's HMAC (2 us)
        before its seal's signature (0.1 ms) is checked, then the nonce and the stamp."""
        verifier = sealed.verifier()
        counters = self._ctx.counters

        def on_raw(sample: Sample) -> None:
            try:
                _identity, inner = peek(sample.payload)
            except AuthError as error:
                counters.reject(sample.key, error)
                return
            try:
                message = decode(EStop, inner)
            except CodecError:
                pass  # not a plain engage: a signed release, or garbage
            else:
                if message.engaged:
                    self._put("estop", message, priority=True)
                else:
                    counters.reject(sample.key, AuthError("e-stop release not signed"))
                return
            try:
                self._signer.verify(inner)
                opened = verifier.open(sample.key, sample.payload)
            except AuthError as error:
                counters.reject(sample.key, AuthError(f"e-stop {error}"))
                return
            self.on_estop(Sample(key=sample.key, payload=opened.payload, origin=opened.origin))

        return on_raw

    def on_liveliness(self, token_key: str, alive: bool) -> None:
        service = self._ctx.keys.service_of(token_key)
        self._put("liveliness", None, priority=True, service=service, alive=alive)

    def on_stats(self, sample: Sample) -> None:
        """A service's final stats: it is stopping (its token goes next: a shutdown)."""
        try:
            stats = decode(ServiceStats, sample.payload)
        except CodecError as error:
            self._ctx.counters.reject(sample.key, error)
            return
        if stats.final and stats.service != SERVICE:
            self._put("leaving", None, priority=True, service=stats.service)
