"""Sealed ``cmd_vel`` in, the latest valid velocity out: what a real driver does with the
supervisor's commands (step 4 of :mod:`services.example_driver`), and its dead-man.

Pure: the gate (:class:`shared.command_gate.CommandGate`) and the clock are given.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from shared.auth import AuthError
from shared.bus import Sample
from shared.clock import NS_PER_S, Clock
from shared.command_gate import CommandGate
from shared.messages import CodecError

__all__ = ["REFUSAL_LOG_INTERVAL_S", "AcceptedCommand", "CommandReceiver"]

logger = logging.getLogger(__name__)

REFUSAL_LOG_INTERVAL_S = 5.0


@dataclass(frozen=True, slots=True, kw_only=True)
class AcceptedCommand:
    velocity_mps: tuple[float, float]
    seq: int
    received_ns: int


class CommandReceiver:
    """Sealed ``cmd_vel`` in, the latest valid velocity out.

    ``offer`` runs on Zenoh's thread: the gate (seal, decode, checks), store; nothing else.
    A refused command is logged at most once per :data:`REFUSAL_LOG_INTERVAL_S`, with how
    many were refused since.
    """

    def __init__(self, *, gate: CommandGate, clock: Clock) -> None:
        self._gate = gate
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: AcceptedCommand | None = None
        self.accepted = 0
        self.refused = 0
        self._last_log_ns: int | None = None
        self._unlogged = 0

    def offer(self, sample: Sample) -> None:
        try:
            twist = self._gate.check(sample.payload, wall_ns=self._clock.wall_ns())
        except (AuthError, CodecError) as error:
            self._refuse(sample.key, error)
            return
        command = AcceptedCommand(
            velocity_mps=(twist.linear_mps[0], twist.linear_mps[1]),
            seq=twist.seq,
            received_ns=self._clock.now_ns(),
        )
        with self._lock:
            self._latest = command
            self.accepted += 1

    def _refuse(self, key: str, error: Exception) -> None:
        now_ns = self._clock.now_ns()
        with self._lock:
            self.refused += 1
            quiet = (
                self._last_log_ns is not None
                and now_ns - self._last_log_ns < REFUSAL_LOG_INTERVAL_S * NS_PER_S
            )
            if quiet:
                self._unlogged += 1
                return
            self._last_log_ns, unlogged, self._unlogged = now_ns, self._unlogged, 0
        more = f" ({unlogged} more refused since the last report)" if unlogged else ""
        logger.warning("refused a command on %s: %s%s", key, error, more)

    def fresh_velocity_mps(self, *, timeout_s: float) -> tuple[float, float] | None:
        """The latest accepted velocity if it came within ``timeout_s``, else None (dead-man)."""
        with self._lock:
            latest = self._latest
        if latest is None or self._clock.now_ns() - latest.received_ns > timeout_s * NS_PER_S:
            return None
        return latest.velocity_mps
