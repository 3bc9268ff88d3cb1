"""The recorder's settings: one frozen dataclass, set from ``pvonav record``'s flags."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

__all__ = [
    "COMPRESSIONS",
    "NEW_RUN_ACTIONS",
    "Compression",
    "NewRunAction",
    "RecorderConfig",
]

Compression = Literal["zstd", "lz4", "none"]
COMPRESSIONS: Final[tuple[Compression, ...]] = ("zstd", "lz4", "none")
NewRunAction = Literal["split", "stop"]
NEW_RUN_ACTIONS: Final[tuple[NewRunAction, ...]] = ("split", "stop")
MIB: Final = 1 << 20


@dataclass(frozen=True, slots=True, kw_only=True)
class RecorderConfig:
    """How the recorder writes.

    Attributes:
        chunk_bytes: MCAP chunk size: a recorder killed hard loses at most the
            chunk it was filling (and the file is flushed every second besides).
        compression: of the chunks, one of :data:`COMPRESSIONS`.
        max_queue_messages, max_queue_bytes: the bound of the queue between the
            bus's thread and the writer; what does not fit is dropped and counted.
        foxglove: also write the viewer's Foxglove channels (needs foxglove-sdk).
        new_run: when a new run begins, ``split`` records it into the next file
            (``OUT.run2.mcap``, ...), ``stop`` ends the recording there.
    """

    chunk_bytes: int = 64 * 1024
    compression: Compression = "zstd"
    max_queue_messages: int = 4096
    max_queue_bytes: int = 256 * MIB
    foxglove: bool = False
    new_run: NewRunAction = "split"

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression {self.compression!r}: one of {', '.join(COMPRESSIONS)}")
        if self.new_run not in NEW_RUN_ACTIONS:
            raise ValueError(f"new_run {self.new_run!r}: one of {', '.join(NEW_RUN_ACTIONS)}")
        for name in ("chunk_bytes", "max_queue_messages", "max_queue_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
