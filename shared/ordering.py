"""Message order per producer: ``seq`` must increase, and a restarted producer is let in.

Every producer numbers its messages from 0 (``seq``) and stamps them with its
wall clock. A consumer refuses a message whose ``seq`` does not increase (a
duplicate, a late delivery, a replay); but a producer that restarts counts from
0 again, and refusing it until its ``seq`` passes its predecessor's locks it out
for as long as that one ran. A message whose ``seq`` goes back *and* whose stamp is
later than every accepted one's is taken as the first of a new run of that
producer, and the baseline moves to it; from then on a message stamped before
that restart (the old run's, late or replayed) is refused whatever its ``seq``.
(What stops a forged fresh message is the consumer's freshness check and, on the
command path, its signature, not this.)
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.messages import CodecError

__all__ = ["SeqOrder"]


@dataclass(slots=True)
class SeqOrder:
    """The order check of one producer's messages (see the module doc).

    Attributes:
        what: names the messages in errors (``"GridMsg"``).
        last_seq: the last accepted ``seq``; None before the first.
        last_stamp_ns: the latest accepted stamp.
        restarts: how many times a new run of the producer was let in.
        run_start_ns: the stamp the current run began with; anything stamped
            before it (the previous run's, late or replayed) is refused.
    """

    what: str
    last_seq: int | None = None
    last_stamp_ns: int = -1
    restarts: int = 0
    run_start_ns: int = -1

    def check(self, *, seq: int, stamp_ns: int) -> bool:
        """Accept a message (and remember it) or raise.

        Returns:
            True when it starts a new run of the producer (its ``seq`` went back).

        Raises:
            CodecError: ``seq`` does not increase and the stamp is no later than the
                latest accepted (a duplicate, a late or a replayed message).
        """
        restarted = False
        if stamp_ns < self.run_start_ns:
            raise CodecError(
                f"{self.what}.stamp_ns: {stamp_ns} before its producer's restart at "
                f"{self.run_start_ns} (a late or replayed message)"
            )
        if self.last_seq is not None and seq <= self.last_seq:
            if stamp_ns <= self.last_stamp_ns:
                raise CodecError(f"{self.what}.seq: {seq} not after {self.last_seq}")
            restarted = True
            self.restarts += 1
            self.run_start_ns = stamp_ns
        self.last_seq = seq
        self.last_stamp_ns = max(self.last_stamp_ns, stamp_ns)
        return restarted

    def forget(self) -> None:
        """Start again (a producer known to have restarted)."""
        self.last_seq = None
        self.last_stamp_ns = -1
        self.run_start_ns = -1
