"""A :class:`~shared.bus.Bus` that seals what it puts and opens what it hears.

:class:`SecureBus` wraps any bus (Zenoh's, or the in-memory one in tests)
for one identity (:class:`shared.trust.Credentials`): a publisher on a sealed
key (:func:`shared.trust.producers`) seals each payload
(:class:`shared.envelope.Sealer`, one epoch per bus); every subscription opens
each sample with its own :class:`shared.envelope.Verifier` and hands on only
the payload, with its :class:`~shared.envelope.Origin` in ``Sample.origin``.
A sample that does not verify, or arrives on a key nobody may put, is
refused: counted through ``on_refused`` and never delivered. ``cmd_vel``
passes through as it came: the robot's command key protects it
(:mod:`shared.command_gate`).
"""

from __future__ import annotations

from collections.abc import Callable
from types import TracebackType
from typing import Self

from shared.auth import AuthError
from shared.bus import (
    DEFAULT_MAILBOX_CAPACITY,
    Bus,
    Declaration,
    Handle,
    LivelinessCallback,
    Mailbox,
    Publisher,
    Sample,
    SampleCallback,
    Subscriber,
)
from shared.envelope import Sealer, Verifier
from shared.keys import Keys
from shared.trust import SHARED_IDENTITIES, Credentials, producers

__all__ = ["RefusedCallback", "SecureBus"]

RefusedCallback = Callable[[str, Exception], None]


class _SealingPublisher(Handle):
    def __init__(self, inner: Publisher, sealer: Sealer) -> None:
        super().__init__(inner.close)
        self._inner = inner
        self._sealer = sealer

    @property
    def key(self) -> str:
        return self._inner.key

    def put(self, payload: bytes) -> None:
        self._inner.put(self._sealer.seal(self._inner.key, payload))

    def matched(self) -> bool:
        return self._inner.matched()


class SecureBus:
    """Seals and opens for ``credentials.identity`` on ``keys``' robot (see the module doc)."""

    def __init__(
        self,
        inner: Bus,
        credentials: Credentials,
        keys: Keys,
        *,
        on_refused: RefusedCallback | None = None,
    ) -> None:
        self._inner = inner
        self._credentials = credentials
        self._producers = producers(keys)
        self._passthrough = frozenset({keys.cmd_vel})
        self._sealer = Sealer(credentials.identity, credentials.signing_key)
        self._on_refused = on_refused

    @property
    def epoch(self) -> bytes:
        """This session's epoch (what every message it seals carries)."""
        return self._sealer.epoch

    @property
    def inner(self) -> Bus:
        return self._inner

    def publisher(
        self, key: str, *, block_when_congested: bool = False, urgent: bool = False
    ) -> Publisher:
        inner = self._inner.publisher(key, block_when_congested=block_when_congested, urgent=urgent)
        if key in self._passthrough:
            return inner
        return _SealingPublisher(inner, self._sealer)

    def verifier(self) -> Verifier:
        """A fresh verifier with this bus's trust (for a raw subscription that checks some
        samples itself)."""
        return Verifier(
            self._credentials.public_keys, self._producers, concurrent=SHARED_IDENTITIES
        )

    def _opener(self, deliver: Callable[[Sample], None]) -> Callable[[Sample], None]:
        verifier = self.verifier()
        passthrough = self._passthrough

        def on_sample(sample: Sample) -> None:
            if sample.key in passthrough:
                deliver(sample)
                return
            try:
                opened = verifier.open(sample.key, sample.payload)
            except AuthError as error:
                if self._on_refused is not None:
                    self._on_refused(sample.key, error)
                return
            deliver(Sample(key=sample.key, payload=opened.payload, origin=opened.origin))

        return on_sample

    def subscriber(
        self,
        key_expr: str,
        *,
        latest_only: bool = False,
        capacity: int = DEFAULT_MAILBOX_CAPACITY,
    ) -> Subscriber:
        size = 1 if latest_only else capacity
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"capacity must be an int >= 1, got {capacity!r}")
        handle: list[Declaration] = []

        def undeclare() -> None:
            handle[0].close()

        mailbox = Mailbox(key_expr, capacity=size, undeclare=undeclare)
        handle.append(self._inner.subscribe(key_expr, self._opener(mailbox.push)))
        return mailbox

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Declaration:
        return self._inner.subscribe(key_expr, self._opener(callback))

    def declare_liveliness(self, key: str) -> Declaration:
        return self._inner.declare_liveliness(key)

    def watch_liveliness(
        self, key_expr: str, callback: LivelinessCallback, *, history: bool = True
    ) -> Declaration:
        return self._inner.watch_liveliness(key_expr, callback, history=history)

    def close(self) -> None:
        self._inner.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
