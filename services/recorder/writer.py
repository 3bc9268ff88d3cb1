"""The recorder's writer: samples into MCAP files, one run a file, without ever slowing the
stack.

The bus's callback only stamps a sample and puts it in a bounded queue (by messages
and by bytes; what does not fit is dropped and counted per key); a writer thread
converts and writes. Chunks are small (64 KiB by default) and the file is flushed at
least once a second, so a recorder killed hard leaves a file readable up to its last
written chunk; closing finalises it (summary, chunk and message indexes). Where a run
ends and the next begins is :class:`shared.recording.RunTracker`'s rule; the channels
are :func:`services.recorder.schema.channel_spec`'s. No bus, no signals: the clock is
injected.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import IO

from mcap.writer import CompressionType, Writer

from services.recorder import foxglove_view
from services.recorder.config import MIB, Compression, RecorderConfig
from services.recorder.schema import channel_spec
from shared.bus import Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.keys import Keys
from shared.recording import METADATA_NAME, SCHEMA_ENCODING, RunTracker

__all__ = ["NewRunCallback", "RecordStats", "Recorder", "RunFile", "RunOutput"]

logger = logging.getLogger(__name__)

FLUSH_PERIOD_S = 1.0
_COMPRESSION_TYPES: dict[Compression, CompressionType] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


@dataclass(slots=True)
class RecordStats:
    """What a recorder did so far.

    ``messages``/``bytes_written`` count the pvonav channels; ``foxglove_messages``
    the Foxglove channels written beside them; ``unconverted`` the messages the
    Foxglove view could not take (undecodable: recorded on their pvonav channel
    all the same); ``not_recorded`` the messages after the file's end: the next
    run's once the recorder stopped for it (``--new-run stop``), and those still
    arriving while it closes (Ctrl-C); ``dropped`` only the messages of the
    recording lost to a full queue.
    """

    messages: int = 0
    bytes_written: int = 0
    dropped: int = 0
    dropped_by_key: Counter[str] = field(default_factory=Counter)
    messages_by_key: Counter[str] = field(default_factory=Counter)
    foxglove_messages: int = 0
    unconverted: int = 0
    not_recorded: int = 0
    runs: int = 1
    new_run_reasons: list[str] = field(default_factory=list)

    def line(self) -> str:
        runs = f", {self.runs} runs" if self.runs > 1 else ""
        return (
            f"recorded {self.messages} messages, {self.bytes_written / MIB:.1f} MB, "
            f"{self.dropped} dropped{runs}"
        )

    def summary(self) -> dict[str, object]:
        return {
            "messages": self.messages,
            "bytes": self.bytes_written,
            "dropped": self.dropped,
            "dropped_by_key": dict(self.dropped_by_key),
            "messages_by_key": dict(sorted(self.messages_by_key.items())),
            "foxglove_messages": self.foxglove_messages,
            "unconverted": self.unconverted,
            "not_recorded": self.not_recorded,
            "runs": self.runs,
            "new_run_reasons": list(self.new_run_reasons),
        }

    def add(self, other: RecordStats) -> None:
        """Add the written counts of ``other`` (a writer's batch: messages, bytes, Foxglove)."""
        self.messages += other.messages
        self.bytes_written += other.bytes_written
        self.messages_by_key.update(other.messages_by_key)
        self.foxglove_messages += other.foxglove_messages
        self.unconverted += other.unconverted
        self.not_recorded += other.not_recorded

    def copy(self) -> RecordStats:
        return RecordStats(
            messages=self.messages,
            bytes_written=self.bytes_written,
            dropped=self.dropped,
            dropped_by_key=Counter(self.dropped_by_key),
            messages_by_key=Counter(self.messages_by_key),
            foxglove_messages=self.foxglove_messages,
            unconverted=self.unconverted,
            not_recorded=self.not_recorded,
            runs=self.runs,
            new_run_reasons=list(self.new_run_reasons),
        )


@dataclass(frozen=True, slots=True)
class _Token:
    """A liveliness change, queued in order with the samples."""

    service: str
    alive: bool


class RunFile:
    """One run's MCAP file: its writer, its channels and its Foxglove view."""

    def __init__(
        self,
        output: IO[bytes],
        *,
        keys: Keys,
        metadata: Mapping[str, str],
        chunk_bytes: int,
        compression: CompressionType,
        foxglove: bool,
        owned: bool,
    ) -> None:
        self._keys = keys
        self._output = output
        self._owned = owned
        self.writer = Writer(output, chunk_size=chunk_bytes, compression=compression)
        self.writer.start(profile="", library="pvonav-recorder")
        self.writer.add_metadata(METADATA_NAME, dict(metadata))
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequences: Counter[str] = Counter()
        self.foxglove = foxglove_view.FoxgloveTopics(self.writer, keys=keys) if foxglove else None

    def _channel(self, key: str) -> int:
        channel_id = self._channels.get(key)
        if channel_id is None:
            spec = channel_spec(self._keys, key)
            schema_id = 0
            if spec.schema_name is not None:
                schema_id = self._schemas.get(spec.schema_name, 0)
                if not schema_id:
                    schema_id = self.writer.register_schema(
                        name=spec.schema_name, encoding=SCHEMA_ENCODING, data=spec.schema_data
                    )
                    self._schemas[spec.schema_name] = schema_id
            channel_id = self.writer.register_channel(
                topic=key,
                message_encoding=spec.message_encoding,
                schema_id=schema_id,
                metadata=dict(spec.metadata),
            )
            self._channels[key] = channel_id
        return channel_id

    def write(self, log_time_ns: int, sample: Sample) -> None:
        self.writer.add_message(
            channel_id=self._channel(sample.key),
            log_time=log_time_ns,
            publish_time=log_time_ns,
            data=sample.payload,
            sequence=self._sequences[sample.key],
        )
        self._sequences[sample.key] += 1

    def finish(self, *, finalise: bool) -> None:
        """Finalise the file (summary and indexes; not after a write failed) and let it go."""
        try:
            if finalise:
                self.writer.finish()  # type: ignore[no-untyped-call]
            self._output.flush()
        finally:
            if self._owned:
                self._output.close()


RunOutput = Callable[[int], IO[bytes]]
NewRunCallback = Callable[[int, str], None]


class Recorder:
    """Writes samples into MCAP files, one run a file: :meth:`offer` and :meth:`on_token`
    on the bus's thread, a writer thread.

    Use as a context manager: entering starts the writer thread, leaving
    drains the queue and finalises the file (summary and indexes).

    Args:
        output: the first run's file (the caller's to close).
        config: chunks, compression, queue bounds, and whether to write the Foxglove
            channels (which need foxglove-sdk); its ``new_run`` is the caller's, who
            passes ``next_run_output`` or not.
        next_run_output: opens the file of run 2, 3, ... when :class:`RunTracker`
            sees a new run (the recorder closes those); None: the recorder stops
            at the new run (:attr:`new_run_reason` says why) and records nothing more.
        on_new_run: called on the writer thread with the new run's number and why,
            once its file is open (or, without ``next_run_output``, once the
            recorder has stopped for it).

    Raises:
        ValueError: the Foxglove channels asked for without foxglove-sdk.
    """

    def __init__(
        self,
        output: IO[bytes],
        *,
        keys: Keys,
        metadata: Mapping[str, str],
        config: RecorderConfig | None = None,
        clock: Clock | None = None,
        next_run_output: RunOutput | None = None,
        on_new_run: NewRunCallback | None = None,
    ) -> None:
        config = config or RecorderConfig()
        if config.foxglove and not foxglove_view.foxglove_available():
            raise ValueError("the Foxglove channels need foxglove-sdk: install pvonav[viz]")
        self._keys = keys
        self._clock = clock or SystemClock()
        self._metadata = {**metadata, "run": "1"}
        self._config = config
        self._next_run_output = next_run_output
        self._on_new_run = on_new_run
        self._file = self._open_run(output, owned=False)
        self._runs = RunTracker(keys)
        self._queue: deque[tuple[int, Sample | _Token]] = deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._new_run_reason: str | None = None
        self._stats = RecordStats()
        self._unconverted_keys: set[str] = set()
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._error: BaseException | None = None

    def _open_run(self, output: IO[bytes], *, owned: bool) -> RunFile:
        return RunFile(
            output,
            keys=self._keys,
            metadata=self._metadata,
            chunk_bytes=self._config.chunk_bytes,
            compression=_COMPRESSION_TYPES[self._config.compression],
            foxglove=self._config.foxglove,
            owned=owned,
        )

    # Called on Zenoh's thread: stamp, enqueue, return.
    def offer(self, sample: Sample) -> None:
        size = len(sample.payload)
        with self._cond:
            # Stamped under the lock, so the file's messages are in log-time order.
            log_time_ns = self._clock.wall_ns()
            if self._new_run_reason is not None or self._closing:
                # After this file's end (a new run, or told to stop): not lost, not ours.
                self._stats.not_recorded += 1
                return
            if (
                len(self._queue) >= self._config.max_queue_messages
                or self._queued_bytes + size > self._config.max_queue_bytes
            ):
                self._stats.dropped += 1
                self._stats.dropped_by_key[sample.key] += 1
                return
            self._queue.append((log_time_ns, sample))
            self._queued_bytes += size
            self._cond.notify()

    # Called on Zenoh's thread (a liveliness watch on ``<root>/alive/*``).
    def on_token(self, key: str, alive: bool) -> None:
        try:
            service = self._keys.service_of(key)
        except ValueError:
            return
        with self._cond:
            # Never dropped: a token is a few bytes, and a lost one would hide a run's end.
            self._queue.append((self._clock.wall_ns(), _Token(service, alive)))
            self._cond.notify()

    def stats(self) -> RecordStats:
        with self._cond:
            return self._stats.copy()

    @property
    def error(self) -> BaseException | None:
        """Why the writer thread stopped early, if it did."""
        return self._error

    @property
    def new_run_reason(self) -> str | None:
        """Why the recorder stopped (a new run began and there was no file for it), if it did."""
        with self._cond:
            return self._new_run_reason

    def _new_run(self, reason: str) -> bool:
        """Move to the next run's file; False when there is none (the recorder stops)."""
        with self._cond:
            run = self._stats.runs + 1
            self._stats.new_run_reasons.append(reason)
            if self._next_run_output is None:
                self._new_run_reason = reason
        if self._next_run_output is not None:
            self._file.finish(finalise=True)
            self._metadata = {
                **self._metadata,
                "run": str(run),
                "new_run_reason": reason,
                "started_wall_ns": str(self._clock.wall_ns()),
            }
            self._file = self._open_run(self._next_run_output(run), owned=True)
            with self._cond:
                self._stats.runs = run
        if self._on_new_run is not None:
            self._on_new_run(run, reason)
        return self._next_run_output is not None

    def _write(self, log_time_ns: int, sample: Sample) -> tuple[int, bool]:
        """One sample on its pvonav channel and its Foxglove ones: (Foxglove messages, read)."""
        self._file.write(log_time_ns, sample)
        if self._file.foxglove is None:
            return 0, True
        written = self._file.foxglove.write(sample.key, sample.payload, log_time_ns=log_time_ns)
        if written is None and sample.key not in self._unconverted_keys:
            self._unconverted_keys.add(sample.key)  # said once per key, not per message
            logger.warning("%s: unreadable, left out of the Foxglove view", sample.key)
        return written or 0, written is not None

    def _write_loop(self) -> None:
        next_flush_ns = self._clock.now_ns() + round(FLUSH_PERIOD_S * NS_PER_S)
        try:
            while True:
                with self._cond:
                    while not self._queue and not self._closing:
                        remaining_s = (next_flush_ns - self._clock.now_ns()) / NS_PER_S
                        if remaining_s <= 0:
                            break
                        self._cond.wait(remaining_s)
                    batch = list(self._queue)
                    self._queue.clear()
                    self._queued_bytes = 0
                    closing = self._closing
                done = RecordStats()  # this batch's counts, added under one lock
                for log_time_ns, item in batch:
                    if isinstance(item, _Token):
                        self._runs.on_token(item.service, alive=item.alive)
                        continue
                    if self._new_run_reason is not None:  # stopped (--new-run stop)
                        done.not_recorded += 1
                        continue
                    reason = self._runs.new_run(item.key, item.payload)
                    if reason is not None and not self._new_run(reason):
                        done.not_recorded += 1
                        continue
                    foxglove_messages, converted = self._write(log_time_ns, item)
                    done.messages += 1
                    done.bytes_written += len(item.payload)
                    done.messages_by_key[item.key] += 1
                    done.foxglove_messages += foxglove_messages
                    done.unconverted += not converted
                with self._cond:
                    self._stats.add(done)
                if self._clock.now_ns() >= next_flush_ns:
                    self._file.writer.flush()  # type: ignore[no-untyped-call]  # ends the chunk: a hard kill loses at most ~1 s
                    next_flush_ns = self._clock.now_ns() + round(FLUSH_PERIOD_S * NS_PER_S)
                if closing:
                    with self._cond:
                        if not self._queue:
                            return
        except Exception as error:  # the file is broken: say so, stop taking messages
            logger.exception("the MCAP writer failed")
            self._error = error
            with self._cond:
                self._closing = True

    def __enter__(self) -> Recorder:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Drain the queue and finalise the file (idempotent)."""
        with self._cond:
            if self._closing and not self._thread.is_alive():
                return
            self._closing = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join()
        self._file.finish(finalise=self._error is None)
