"""Message order per producer session: ``seq`` must increase, and starts again with a new one.

A consumer refuses a message whose ``seq`` is not after the last it accepted
(a replay, a duplicate, a reordering). A producer that restarts numbers from
0 again; on a sealed bus (:mod:`shared.secure_bus`) its messages carry a new
session epoch (``Sample.origin``), which the envelope has already checked is
newer than the old one's, so the baseline starts again at its first message.
On an unsealed bus there is no epoch and the order is simply increasing.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.envelope import Origin
from shared.messages import CodecError

__all__ = ["SeqBaseline"]


@dataclass(slots=True)
class SeqBaseline:
    """The last accepted ``seq`` of one stream, and the producer session it came from.

    Attributes:
        what: the field named in errors (``"LaserScan.seq"``).
    """

    what: str
    last_seq: int | None = None
    origin: Origin | None = None

    def check(self, seq: int, origin: Origin | None) -> None:
        """Raise :class:`CodecError` unless ``seq`` comes after the baseline (a new session
        always does)."""
        if self.last_seq is None or origin != self.origin:
            return
        if seq <= self.last_seq:
            raise CodecError(f"{self.what}: {seq} not after {self.last_seq}")

    def accept(self, seq: int, origin: Origin | None) -> None:
        self.last_seq = seq
        self.origin = origin
