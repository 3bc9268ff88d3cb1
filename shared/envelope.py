"""Sealed messages: who said it, in which of its sessions, in what order, signed.

A producer seals each payload it puts on a sealed key (:func:`shared.trust.producers`)
with its identity's Ed25519 key; every consumer opens it with a
:class:`Verifier` before decoding. Wire format (big-endian)::

    b"PVS1" | n (u8) | identity (n bytes, UTF-8) | epoch (8) | counter (u64)
            | stamp_ns (i64) | signature (64) | payload

The signature covers ``b"PVS1" | key | 0x00 | identity | epoch | counter |
stamp_ns | SHA-256(payload)``: the key is bound in (a grid sealed for one
robot cannot be replayed on another's key, nor a scan as a grid), and
hashing first keeps signing a 1.4 MiB grid at the cost of one SHA-256.

* ``epoch``: 8 random bytes per producer session (per :class:`Sealer`).
* ``counter``: per key, from 0, +1 per sealed message.
* ``stamp_ns``: the producer's wall clock when it sealed.

A :class:`Verifier` keeps, per (key, identity), the live epochs, the last
counter of each and the newest stamp. It accepts a message when the identity
may put the key, the signature holds, its stamp is not ahead of the
consumer's clock by more than :data:`MAX_FUTURE_S`, and either the epoch is
live and the counter is after its last (no replay, no reordering), or the
epoch is new and its stamp is after the newest accepted (a restarted
producer: the baseline starts again from its first message, and the old
epoch is superseded). A shared identity (tools, sensor drivers: several
processes at once) keeps up to :data:`LIVE_EPOCHS` sessions live side by
side, and a new one may be stamped up to a second before the newest. An
epoch once superseded is refused for good (a bounded memory of
:data:`RETIRED_EPOCHS` per stream).
A replay of a capture from an epoch this verifier never saw is refused by
the stamp rule once the real producer has spoken; before that, by the
message's own stamp checks downstream (scan and grid age, proposal age).
"""

from __future__ import annotations

import hashlib
import secrets
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)

from shared.auth import AuthError

__all__ = [
    "LIVE_EPOCHS",
    "MAGIC",
    "MAX_FUTURE_S",
    "RETIRED_EPOCHS",
    "Opened",
    "Origin",
    "Sealer",
    "Verifier",
    "is_sealed",
    "peek",
]

MAGIC = b"PVS1"
EPOCH_BYTES = 8
SIGNATURE_BYTES = 64
RETIRED_EPOCHS = 64
"""Superseded epochs remembered per (key, identity): a restart loop cannot grow memory."""
LIVE_EPOCHS = 8
"""Sessions of one shared identity (tools, sensor drivers) live side by side per key."""
MAX_FUTURE_S = 1.0
"""How far ahead of the consumer's clock a stamp may be (clock offset between hosts)."""
NEW_SESSION_SLACK_NS = 1_000_000_000
"""How much older than the newest message a new session of a shared identity may start."""


@dataclass(frozen=True, slots=True)
class Origin:
    """Who sealed a message: the identity and its session epoch (hex)."""

    identity: str
    epoch: str


@dataclass(frozen=True, slots=True)
class Opened:
    """A verified message: its payload and origin."""

    payload: bytes
    origin: Origin
    counter: int
    stamp_ns: int


def peek(data: bytes) -> tuple[str, bytes]:
    """The identity and payload a sealed message claims, UNVERIFIED: only for what is safe
    to act on before the check (an e-stop engage).

    Raises:
        AuthError: not a sealed message, or truncated.
    """
    if data[:4] != MAGIC or len(data) < 5:
        raise AuthError("not sealed (no PVS1 envelope): refused")
    n = data[4]
    head = 5 + n + EPOCH_BYTES + 16 + SIGNATURE_BYTES
    if len(data) < head:
        raise AuthError(f"sealed message truncated: {len(data)} bytes, header needs {head}")
    try:
        return data[5 : 5 + n].decode(), data[head:]
    except UnicodeDecodeError:
        raise AuthError("sealed message: identity is not UTF-8") from None


def is_sealed(data: bytes) -> bool:
    """Whether ``data`` starts like a sealed message (cheap; proves nothing)."""
    return data[:4] == MAGIC


def _signed_bytes(
    key: str, identity: bytes, *, epoch: bytes, counter: int, stamp_ns: int, payload: bytes
) -> bytes:
    return b"".join(
        (
            MAGIC,
            key.encode(),
            b"\0",
            identity,
            epoch,
            struct.pack(">Qq", counter, stamp_ns),
            hashlib.sha256(payload).digest(),
        )
    )


class Sealer:
    """Seals payloads as one identity, for one producer session (one epoch)."""

    __slots__ = ("_counters", "_epoch", "_identity", "_key", "_lock", "_wall_ns")

    def __init__(
        self,
        identity: str,
        key: Ed25519PrivateKey,
        *,
        epoch: bytes | None = None,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        encoded = identity.encode()
        if not 0 < len(encoded) < 256:
            raise ValueError(f"identity {identity!r}: 1 to 255 bytes of UTF-8")
        self._identity = encoded
        self._key = key
        self._epoch = epoch if epoch is not None else secrets.token_bytes(EPOCH_BYTES)
        if len(self._epoch) != EPOCH_BYTES:
            raise ValueError(f"epoch must be {EPOCH_BYTES} bytes")
        self._counters: dict[str, int] = {}
        self._lock = threading.Lock()
        self._wall_ns = wall_ns

    @property
    def epoch(self) -> bytes:
        return self._epoch

    def seal(self, key: str, payload: bytes) -> bytes:
        with self._lock:
            counter = self._counters.get(key, 0)
            self._counters[key] = counter + 1
        stamp = self._wall_ns()
        signature = self._key.sign(
            _signed_bytes(
                key,
                self._identity,
                epoch=self._epoch,
                counter=counter,
                stamp_ns=stamp,
                payload=payload,
            )
        )
        return b"".join(
            (
                MAGIC,
                bytes((len(self._identity),)),
                self._identity,
                self._epoch,
                struct.pack(">Qq", counter, stamp),
                signature,
                payload,
            )
        )


@dataclass(slots=True)
class _Stream:
    live: OrderedDict[bytes, int]  # epoch -> last counter, oldest first
    newest_stamp_ns: int
    retired: OrderedDict[bytes, None]


class Verifier:
    """Opens sealed messages for one consumer (keep one per subscription).

    Args:
        public_keys: every trusted identity's public key.
        producers: per concrete key, the identities that may put it.
        concurrent: identities held by several processes at once (tools,
            sensor drivers): up to :data:`LIVE_EPOCHS` of their sessions stay
            live side by side, each in order; a service's new session
            supersedes its old one.
        wall_ns: the consumer's wall clock.
        max_future_s: a stamp further ahead of ``wall_ns`` is refused before
            it changes anything (else one message stamped far ahead would make
            every later session of its identity look older).
    """

    def __init__(
        self,
        public_keys: Mapping[str, Ed25519PublicKey],
        producers: Mapping[str, frozenset[str]],
        *,
        concurrent: frozenset[str] = frozenset(),
        wall_ns: Callable[[], int] = time.time_ns,
        max_future_s: float = MAX_FUTURE_S,
    ) -> None:
        self._public = dict(public_keys)
        self._producers = dict(producers)
        self._concurrent = concurrent
        self._wall_ns = wall_ns
        self._max_future_ns = round(max_future_s * 1e9)
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._lock = threading.Lock()

    def open(self, key: str, data: bytes) -> Opened:
        """The verified payload of ``data`` received on ``key``.

        Raises:
            AuthError: not sealed, malformed, an identity that may not put
                ``key`` or is not trusted, a bad signature, a replay, or an
                old epoch; the message says which.
        """
        allowed = self._producers.get(key)
        if allowed is None:
            raise AuthError(f"no identity may publish on {key}")
        if data[:4] != MAGIC:
            raise AuthError("not sealed (no PVS1 envelope): refused")
        if len(data) < 5:
            raise AuthError("sealed message truncated")
        n = data[4]
        head = 5 + n + EPOCH_BYTES + 16 + SIGNATURE_BYTES
        if len(data) < head:
            raise AuthError(f"sealed message truncated: {len(data)} bytes, header needs {head}")
        raw_identity = data[5 : 5 + n]
        try:
            identity = raw_identity.decode()
        except UnicodeDecodeError:
            raise AuthError("sealed message: identity is not UTF-8") from None
        if identity not in allowed:
            only = ", ".join(sorted(allowed))
            raise AuthError(f"identity {identity!r} may not publish on {key} (only {only})")
        public = self._public.get(identity)
        if public is None:
            raise AuthError(f"identity {identity!r} is not in the trust file")
        at = 5 + n
        epoch = data[at : at + EPOCH_BYTES]
        counter, stamp = struct.unpack_from(">Qq", data, at + EPOCH_BYTES)
        signature = data[at + EPOCH_BYTES + 16 : head]
        payload = data[head:]
        try:
            public.verify(
                signature,
                _signed_bytes(
                    key, raw_identity, epoch=epoch, counter=counter, stamp_ns=stamp, payload=payload
                ),
            )
        except InvalidSignature:
            raise AuthError(f"signature of {identity!r} does not verify on {key}") from None
        with self._lock:
            self._admit(key, identity, epoch=epoch, counter=counter, stamp=stamp)
        return Opened(
            payload=payload,
            origin=Origin(identity=identity, epoch=epoch.hex()),
            counter=counter,
            stamp_ns=stamp,
        )

    def _admit(self, key: str, identity: str, *, epoch: bytes, counter: int, stamp: int) -> None:
        ahead_ns = stamp - self._wall_ns()
        if ahead_ns > self._max_future_ns:
            raise AuthError(
                f"{identity!r} on {key}: stamped {ahead_ns / 1e9:.1f} s ahead of this "
                f"clock (at most {self._max_future_ns / 1e9:g} s)"
            )
        stream = self._streams.get((key, identity))
        if stream is None:
            self._streams[(key, identity)] = _Stream(
                OrderedDict({epoch: counter}), stamp, OrderedDict()
            )
            return
        last = stream.live.get(epoch)
        if last is not None:
            if counter <= last:
                raise AuthError(
                    f"{identity!r} on {key}: counter {counter} not after {last} "
                    "(a replay or reordering)"
                )
            stream.live[epoch] = counter
            stream.newest_stamp_ns = max(stream.newest_stamp_ns, stamp)
            return
        if epoch in stream.retired:
            raise AuthError(f"{identity!r} on {key}: epoch {epoch.hex()} was superseded (a replay)")
        concurrent = identity in self._concurrent
        # A new session of a service must be newer than everything its predecessor said;
        # one of a shared identity may start while another runs, so only not older by more
        # than the slack (a capture of a session this consumer never heard, replayed later).
        floor = stream.newest_stamp_ns - (NEW_SESSION_SLACK_NS if concurrent else 0)
        if stamp <= floor:
            raise AuthError(
                f"{identity!r} on {key}: new epoch {epoch.hex()} stamped "
                f"{(stream.newest_stamp_ns - stamp) / 1e6:.0f} ms before the newest message "
                "of a current one (a replay of an older session)"
            )
        stream.live[epoch] = counter
        stream.newest_stamp_ns = max(stream.newest_stamp_ns, stamp)
        keep = LIVE_EPOCHS if concurrent else 1
        while len(stream.live) > keep:
            old, _ = stream.live.popitem(last=False)
            stream.retired[old] = None
        while len(stream.retired) > RETIRED_EPOCHS:
            stream.retired.popitem(last=False)
