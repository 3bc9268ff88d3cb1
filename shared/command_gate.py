"""Sealed velocity commands: the supervisor seals each ``cmd_vel``, the robot gates them.

Wire format (``PVC2``)::

    b"PVC2" (4 bytes) || epoch (8 bytes) || tag (32 bytes) || payload
    tag = HMAC-SHA256(key, b"PVC2" || key_expr (UTF-8) || b"\\0" || epoch || payload)

* ``payload`` is the msgpack :class:`~shared.messages.Twist`
  (:func:`shared.messages.encode`).
* ``epoch`` is 8 random bytes drawn once per :class:`CommandSealer`, that
  is once per supervisor process: a restarted supervisor numbers its
  commands from ``seq`` 0 again under a new epoch.
* ``key_expr`` is the command key the command is published on
  (``<prefix>/<robot>/control/cmd_vel``, :attr:`shared.keys.Keys.cmd_vel`):
  it is in the tag but not on the wire, so a command sealed for one robot
  does not verify on another robot sharing the key.

A robot's driver puts every sample through a :class:`CommandGate`; it
accepts a command only when all of these hold, and refuses it otherwise
(:class:`shared.auth.AuthError` for the seal, :class:`shared.codec.CodecError`
for the rest, each message naming what failed):

1. magic ``PVC2`` and a tag that matches (the shared key, this robot's key expression);
2. the payload decodes as a ``Twist`` whose ``frame_id`` the robot takes;
3. fresh: ``|now - stamp_ns|`` at most ``max_age_s`` (wall clocks);
4. in order: within one epoch ``seq`` only increases;
5. restarts: a command from a new epoch replaces the current one (and
   restarts the ``seq`` check) only when its ``stamp_ns`` is after the newest
   stamp accepted so far, so a capture from an epoch the gate never saw,
   replayed later, is refused; an epoch once replaced is refused for good
   ("old epoch"; the last :data:`MAX_RETIRED_EPOCHS` are remembered, and
   older ones are out of the freshness window anyway).

Display tools that only show commands verify the seal alone
(:class:`CommandVerifier`) or strip it (:func:`split_sealed`).
The e-stop release keeps the plain :class:`shared.auth.CommandSigner` format.
"""

from __future__ import annotations

import secrets
import threading
from collections import OrderedDict
from collections.abc import Collection
from dataclasses import dataclass

from shared.auth import TAG_BYTES, AuthError, CommandSigner
from shared.clock import NS_PER_S
from shared.codec import CodecError
from shared.messages import Twist, decode

__all__ = [
    "COMMAND_FRAMES",
    "EPOCH_BYTES",
    "HEADER_BYTES",
    "MAGIC",
    "MAX_RETIRED_EPOCHS",
    "CommandGate",
    "CommandSealer",
    "CommandVerifier",
    "SealedCommand",
    "split_sealed",
]

MAGIC = b"PVC2"
"""The first 4 bytes of every sealed command (version 2; version 1 was ``tag || payload``)."""
EPOCH_BYTES = 8
HEADER_BYTES = len(MAGIC) + EPOCH_BYTES + TAG_BYTES
"""Bytes in front of the payload: magic, epoch, tag (44)."""
COMMAND_FRAMES: tuple[str, ...] = ("odom", "base_link")
"""Frames the stack commands in: ``odom`` (holonomic), ``base_link`` (differential drive)."""
MAX_RETIRED_EPOCHS = 64
"""Replaced epochs a gate remembers (refused as "old epoch"); the oldest are forgotten."""


@dataclass(frozen=True, slots=True)
class SealedCommand:
    """The parts of a sealed command."""

    epoch: bytes
    tag: bytes
    payload: bytes


def split_sealed(signed: bytes) -> SealedCommand:
    """The parts of a sealed command, unverified.

    Raises:
        AuthError: too short for the header, or not ``PVC2``.
    """
    if len(signed) < HEADER_BYTES:
        raise AuthError(
            f"sealed command too short: {len(signed)} bytes, the header alone is {HEADER_BYTES}"
        )
    if signed[: len(MAGIC)] != MAGIC:
        raise AuthError(f"sealed command magic {bytes(signed[: len(MAGIC)])!r} is not {MAGIC!r}")
    epoch_end = len(MAGIC) + EPOCH_BYTES
    return SealedCommand(
        epoch=bytes(signed[len(MAGIC) : epoch_end]),
        tag=bytes(signed[epoch_end:HEADER_BYTES]),
        payload=bytes(signed[HEADER_BYTES:]),
    )


def _bound_key_expr(key_expr: str) -> bytes:
    if not key_expr:
        raise ValueError("key_expr must name the command key, got ''")
    if "\0" in key_expr:
        raise ValueError(f"key_expr must not contain NUL: {key_expr!r}")
    return MAGIC + key_expr.encode("utf-8") + b"\0"


def _signer_of(key: bytes | CommandSigner) -> CommandSigner:
    return key if isinstance(key, CommandSigner) else CommandSigner(key)


class CommandSealer:
    """Seals commands for one key expression under one epoch (the supervisor's side).

    Args:
        key: the shared command key (at least 16 bytes).
        key_expr: the key the commands are published on (``keys.cmd_vel``).
        epoch: :data:`EPOCH_BYTES` bytes; random when None (the normal case:
            one sealer per supervisor process).
    """

    __slots__ = ("_epoch", "_key_expr", "_prefix", "_signer")

    def __init__(self, key: bytes, *, key_expr: str, epoch: bytes | None = None) -> None:
        self._signer = CommandSigner(key)
        self._prefix = _bound_key_expr(key_expr)
        self._key_expr = key_expr
        if epoch is None:
            epoch = secrets.token_bytes(EPOCH_BYTES)
        if len(epoch) != EPOCH_BYTES:
            raise ValueError(f"epoch must be {EPOCH_BYTES} bytes, got {len(epoch)}")
        self._epoch = bytes(epoch)

    @property
    def epoch(self) -> bytes:
        return self._epoch

    @property
    def key_expr(self) -> str:
        return self._key_expr

    def seal(self, payload: bytes) -> bytes:
        """``PVC2 || epoch || tag || payload`` (see the module doc)."""
        tag = self._signer.digest(self._prefix + self._epoch + payload)
        return MAGIC + self._epoch + tag + payload


class CommandVerifier:
    """Checks the seal of commands for one key expression: the tag only, no ordering.

    For tools that show or measure commands; a robot uses :class:`CommandGate`.
    ``key`` may be the raw key or a :class:`~shared.auth.CommandSigner` holding it.
    """

    __slots__ = ("_prefix", "_signer")

    def __init__(self, key: bytes | CommandSigner, *, key_expr: str) -> None:
        self._signer = _signer_of(key)
        self._prefix = _bound_key_expr(key_expr)

    def open(self, signed: bytes) -> SealedCommand:
        """The parts of a correctly sealed command.

        Raises:
            AuthError: malformed header, or a tag that does not match the key
                and key expression.
        """
        sealed = split_sealed(signed)
        if not self._signer.check_digest(sealed.tag, self._prefix + sealed.epoch + sealed.payload):
            raise AuthError(
                "command tag does not match the shared key and this robot's command key"
            )
        return sealed


class CommandGate:
    """The robot's side: the seal, then a valid, fresh, in-order ``Twist`` (module doc).

    Thread-safe: :meth:`check` may run on any thread (Zenoh's callbacks).

    Args:
        key: the shared command key.
        key_expr: this robot's command key (``keys.cmd_vel``).
        max_age_s: the most a command's ``stamp_ns`` may differ from ``wall_ns``.
        frames: the ``frame_id`` values this robot takes.
        max_retired_epochs: replaced epochs remembered.
    """

    def __init__(
        self,
        key: bytes,
        *,
        key_expr: str,
        max_age_s: float,
        frames: Collection[str] = COMMAND_FRAMES,
        max_retired_epochs: int = MAX_RETIRED_EPOCHS,
    ) -> None:
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0, got {max_age_s}")
        if max_retired_epochs < 1:
            raise ValueError(f"max_retired_epochs must be >= 1, got {max_retired_epochs}")
        if not frames:
            raise ValueError("frames must name at least one frame")
        self._verifier = CommandVerifier(key, key_expr=key_expr)
        self._max_age_ns = round(max_age_s * NS_PER_S)
        self._frames = tuple(dict.fromkeys(frames))
        self._max_retired = max_retired_epochs
        self._lock = threading.Lock()
        self._epoch: bytes | None = None
        self._last_seq: int | None = None
        self._newest_stamp_ns: int | None = None
        self._retired: OrderedDict[bytes, None] = OrderedDict()

    @property
    def frames(self) -> tuple[str, ...]:
        return self._frames

    @property
    def epoch(self) -> bytes | None:
        """The epoch of the commands accepted now (None before the first)."""
        with self._lock:
            return self._epoch

    @property
    def retired_epochs(self) -> tuple[bytes, ...]:
        """The replaced epochs remembered, oldest first (at most ``max_retired_epochs``)."""
        with self._lock:
            return tuple(self._retired)

    def check(self, signed: bytes, *, wall_ns: int) -> Twist:
        """The command's ``Twist`` if the gate lets it through (and it becomes the newest).

        Raises:
            AuthError: not sealed with the key for this robot's command key.
            CodecError: no valid ``Twist``, a frame this robot does not take, stale,
                out of order within its epoch, an old epoch, or a new epoch stamped
                no later than the newest command accepted.
        """
        sealed = self._verifier.open(signed)
        twist = decode(Twist, sealed.payload)
        if twist.frame_id not in self._frames:
            raise CodecError(
                f"Twist.frame_id: {twist.frame_id!r}, this robot takes "
                + " or ".join(repr(f) for f in self._frames)
            )
        age_ns = wall_ns - twist.stamp_ns
        if abs(age_ns) > self._max_age_ns:
            when = f"{age_ns / 1e6:.0f} ms old" if age_ns > 0 else f"{-age_ns / 1e6:.0f} ms ahead"
            raise CodecError(
                f"Twist.stamp_ns: {when}, stale command (max {self._max_age_ns / 1e6:.0f} ms)"
            )
        epoch = sealed.epoch
        with self._lock:
            if epoch == self._epoch:
                if self._last_seq is not None and twist.seq <= self._last_seq:
                    raise CodecError(
                        f"Twist.seq: {twist.seq} not after {self._last_seq} "
                        f"in epoch {epoch.hex()} (a replay?)"
                    )
            elif epoch in self._retired:
                raise CodecError(
                    f"command epoch {epoch.hex()}: old epoch, replaced by "
                    f"{self._epoch.hex() if self._epoch else '?'} (a replay of a "
                    "supervisor that has restarted?)"
                )
            else:
                newest = self._newest_stamp_ns
                if newest is not None and twist.stamp_ns <= newest:
                    raise CodecError(
                        f"Twist.stamp_ns: {twist.stamp_ns} of a new epoch {epoch.hex()} is not "
                        f"after the newest command accepted, {newest} (a replayed capture?)"
                    )
                if self._epoch is not None:
                    self._retired[self._epoch] = None
                    while len(self._retired) > self._max_retired:
                        self._retired.popitem(last=False)
                self._epoch = epoch
            self._last_seq = twist.seq
            if self._newest_stamp_ns is None or twist.stamp_ns > self._newest_stamp_ns:
                self._newest_stamp_ns = twist.stamp_ns
        return twist
