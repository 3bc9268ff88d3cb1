"""The MCAP file contract: what ``pvonav record`` (:mod:`services.recorder`) writes and
``pvonav replay`` and ``pvonav report`` read.

A recording holds two kinds of channels:

* **pvonav channels**, one per concrete key (the channel's topic is the key),
  what replay and report read (:data:`PVONAV_ENCODINGS`): message encoding
  :data:`MESSAGE_ENCODING` (``msgpack``, the stack's own codec,
  :mod:`shared.messages`); ``cmd_vel`` is :data:`SIGNED_MESSAGE_ENCODING`
  (``pvonav.hmac-sha256+msgpack``): the supervisor's sealed command (``PVC2``,
  :mod:`shared.command_gate`), a 44-byte header (``b"PVC2"``, an 8-byte epoch, a
  32-byte HMAC-SHA256 tag) followed by the msgpack ``Twist``; its channel
  metadata says ``payload_prefix_bytes = 44``. Files recorded before PVC2 hold a
  bare 32-byte tag there (``payload_prefix_bytes = 32``,
  :data:`LEGACY_PREFIX_BYTES`) and still read (:func:`command_payload`). A key
  that carries no known message type is :data:`RAW_MESSAGE_ENCODING`
  (``application/octet-stream``) without a schema. Every other channel's schema
  is named after the message type's tag (``LaserScan``, ``GridMsg``, ...), schema
  encoding :data:`SCHEMA_ENCODING` (``jsonschema``), and its channel metadata
  names the type (``message_type``). :func:`pvonav_channel` says which for a key.
* **Foxglove channels** (the viewer's topics, ``/pvonav/...``), for Foxglove and
  Lichtblick: any other encoding, which replay and report skip.

``log_time`` is when the recorder received the message (wall clock, ns);
``publish_time`` is the same; ``sequence`` counts per channel. File order is
``log_time`` order. A metadata record named :data:`METADATA_NAME` (``pvonav``)
holds ``prefix``, ``robot``, ``scenario`` and ``input`` (when given),
``started_wall_ns``, ``schema_encoding``, ``run`` (1, 2, ... in the recorder's
session) and, from the second run on, ``new_run_reason``
(:func:`recording_metadata` builds it, :func:`read_metadata` reads it,
:func:`recorded_keys` takes the keys from it).

One run a file: where one run ends and the next begins is :class:`RunTracker`'s
rule, the same for the recorder (which starts a new file there,
:func:`run_path`) and for the report (which refuses a file holding several). The
recorder declares the liveliness token ``<root>/alive/recorder``
(:data:`RECORDER_TOKEN`) once subscribed.

A recorder killed hard leaves a file without summary: it still reads, up to its
last complete chunk (:func:`iter_recording`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Final

from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.reader import McapReader, NonSeekingReader, make_reader
from mcap.records import Schema

from shared.auth import TAG_BYTES, AuthError
from shared.command_gate import HEADER_BYTES, MAGIC, split_sealed
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys
from shared.messages import (
    MESSAGE_TYPES,
    CodecError,
    GroundTruth,
    LaserScan,
    Message,
    Odometry,
    decode,
)

__all__ = [
    "LEGACY_PREFIX_BYTES",
    "MESSAGE_ENCODING",
    "METADATA_NAME",
    "PVONAV_ENCODINGS",
    "RAW_MESSAGE_ENCODING",
    "RECORDER_TOKEN",
    "RUN_SERVICES",
    "SCHEMA_ENCODING",
    "SIGNED_MESSAGE_ENCODING",
    "PvonavChannel",
    "PvonavDecoderFactory",
    "RecordedMessage",
    "RunTracker",
    "command_payload",
    "iter_recording",
    "pvonav_channel",
    "read_metadata",
    "recorded_keys",
    "recording_metadata",
    "run_path",
]

logger = logging.getLogger(__name__)

METADATA_NAME: Final = "pvonav"
RECORDER_TOKEN: Final = "recorder"
SCHEMA_ENCODING: Final = "jsonschema"
MESSAGE_ENCODING: Final = "msgpack"
SIGNED_MESSAGE_ENCODING: Final = "pvonav.hmac-sha256+msgpack"
RAW_MESSAGE_ENCODING: Final = "application/octet-stream"
PVONAV_ENCODINGS: Final = frozenset(
    {MESSAGE_ENCODING, SIGNED_MESSAGE_ENCODING, RAW_MESSAGE_ENCODING}
)
"""The pvonav channels' encodings: what replay and report read (the rest is Foxglove's view)."""
LEGACY_PREFIX_BYTES: Final = TAG_BYTES
"""A recorded ``cmd_vel``'s prefix before PVC2: the bare HMAC-SHA256 tag."""
RUN_SERVICES: Final[tuple[str, ...]] = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")
"""The services whose liveliness tokens make a run: all gone, the run is over."""


# --- channels and metadata -----------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class PvonavChannel:
    """The pvonav channel of one key: its message encoding, the message type its schema is
    named after (None: raw bytes, no schema) and its channel metadata."""

    message_encoding: str
    message_type: type[Message] | None
    metadata: Mapping[str, str]

    @property
    def schema_name(self) -> str | None:
        return None if self.message_type is None else self.message_type.type_tag


def pvonav_channel(keys: Keys, key: str) -> PvonavChannel:
    """How ``key`` is recorded (see the module doc)."""
    try:
        message_type = keys.message_type_for(key)
    except KeyError:
        return PvonavChannel(message_encoding=RAW_MESSAGE_ENCODING, message_type=None, metadata={})
    metadata = {"message_type": message_type.type_tag}
    if key != keys.cmd_vel:
        return PvonavChannel(
            message_encoding=MESSAGE_ENCODING, message_type=message_type, metadata=metadata
        )
    metadata["payload_prefix_bytes"] = str(HEADER_BYTES)
    metadata["payload_prefix"] = "PVC2 magic, epoch, hmac-sha256 tag"
    return PvonavChannel(
        message_encoding=SIGNED_MESSAGE_ENCODING, message_type=message_type, metadata=metadata
    )


def recording_metadata(
    keys: Keys, *, started_wall_ns: int, scenario: str | None, input_mode: str | None
) -> dict[str, str]:
    """The :data:`METADATA_NAME` record of a recording's first run (the recorder adds
    ``run`` and, from the second run on, ``new_run_reason`` and that run's start)."""
    metadata = {
        "prefix": keys.prefix,
        "robot": keys.robot,
        "started_wall_ns": str(started_wall_ns),
        "schema_encoding": SCHEMA_ENCODING,
    }
    if scenario:
        metadata["scenario"] = scenario
    if input_mode:
        metadata["input"] = input_mode
    return metadata


def recorded_keys(metadata: Mapping[str, str]) -> Keys:
    """The keys a recording was made under (the defaults where its metadata says none).

    Raises:
        ValueError: a recorded prefix or robot that is no key chunk.
    """
    return Keys(
        prefix=metadata.get("prefix", DEFAULT_PREFIX), robot=metadata.get("robot", DEFAULT_ROBOT)
    )


def run_path(out: Path, run: int) -> Path:
    """The file of the ``run``-th run of a recording into ``out``: ``out`` itself for the
    first, then ``OUT.run2.mcap``, ``OUT.run3.mcap``, ..."""
    if run < 1:
        raise ValueError(f"run must be >= 1, got {run}")
    return out if run == 1 else out.with_name(f"{out.stem}.run{run}{out.suffix}")


def command_payload(data: bytes, *, prefix_bytes: int | None = None) -> bytes:
    """The msgpack ``Twist`` of a recorded ``cmd_vel``, its seal cut off, not checked.

    ``prefix_bytes`` is the channel's ``payload_prefix_bytes`` metadata:
    :data:`shared.command_gate.HEADER_BYTES` (PVC2) or :data:`LEGACY_PREFIX_BYTES`
    (a file recorded before PVC2). Without it (mcap's decoders see no channel
    metadata) the PVC2 magic tells them apart: a bare tag begins with it once in
    2**32 commands, and such a command then loses 12 bytes of its ``Twist``, which
    the decoder refuses.

    Raises:
        AuthError: too short for its prefix, or a PVC2 prefix without the magic.
        ValueError: a prefix size neither format has.
    """
    if prefix_bytes is None:
        prefix_bytes = HEADER_BYTES if data[: len(MAGIC)] == MAGIC else LEGACY_PREFIX_BYTES
    if prefix_bytes == HEADER_BYTES:
        return split_sealed(data).payload
    if prefix_bytes == LEGACY_PREFIX_BYTES:
        if len(data) < LEGACY_PREFIX_BYTES:
            raise AuthError(f"recorded command too short: {len(data)} bytes")
        return bytes(data[LEGACY_PREFIX_BYTES:])
    raise ValueError(
        f"payload_prefix_bytes {prefix_bytes}: neither PVC2's {HEADER_BYTES} "
        f"nor the bare tag's {LEGACY_PREFIX_BYTES}"
    )


# --- reading -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordedMessage:
    key: str
    log_time_ns: int
    payload: bytes
    message_encoding: str


_READ_ERRORS = (McapError, EOFError, ValueError, KeyError)


def _reader(stream: IO[bytes]) -> McapReader:
    """A reader of a finalised file, or a linear one for a file cut short.

    mcap's seeking reader locates the summary through the footer; a recorder
    killed hard left none, and reading garbage as one raises. Such a file is
    still readable from the start, record after record.
    """
    reader = make_reader(stream)
    try:
        reader.get_summary()
    except _READ_ERRORS:
        stream.seek(0)
        return NonSeekingReader(stream)
    return reader


def read_metadata(path: Path) -> dict[str, str]:
    """The recording's :data:`METADATA_NAME` metadata record (empty if absent)."""
    with path.open("rb") as stream:
        try:
            for record in _reader(stream).iter_metadata():
                if record.name == METADATA_NAME:
                    return dict(record.metadata)
        except _READ_ERRORS as error:  # cut short: the metadata comes first, keep what we got
            logger.warning("%s: metadata unreadable (%s)", path, error)
    return {}


def iter_recording(path: Path, *, keys: Sequence[str] | None = None) -> Iterator[RecordedMessage]:
    """The pvonav channels' messages (never the Foxglove view) in ``log_time`` order; a file cut
    short ends at its last complete chunk."""
    with path.open("rb") as stream:
        reader = _reader(stream)
        try:
            # File order is log-time order (the recorder stamps under its queue's lock);
            # sorting would read the whole file first and lose it all to a truncated end.
            for _schema, channel, message in reader.iter_messages(
                topics=keys, log_time_order=False
            ):
                if channel.message_encoding not in PVONAV_ENCODINGS:
                    continue
                yield RecordedMessage(
                    key=channel.topic,
                    log_time_ns=message.log_time,
                    payload=message.data,
                    message_encoding=channel.message_encoding,
                )
        except _READ_ERRORS as error:
            logger.warning("%s ends early (%r): the rest is lost", path, error)


class PvonavDecoderFactory(DecoderFactory):
    """Decodes the pvonav channels for mcap's reader, with :func:`shared.messages.decode`.

    ``make_reader(f, decoder_factories=[PvonavDecoderFactory()]).iter_decoded_messages()``
    yields :mod:`shared.messages` objects; ``cmd_vel``'s seal (PVC2, or a file's
    older bare tag) is cut off, not checked (:func:`command_payload`;
    :class:`shared.command_gate.CommandVerifier` checks it). Channels of other
    encodings (the Foxglove view, raw bytes) are left to other factories
    (``mcap_protobuf.decoder.DecoderFactory`` reads the protobuf ones).
    """

    def decoder_for(
        self, message_encoding: str, schema: Schema | None
    ) -> Callable[[bytes], object] | None:
        if schema is None or schema.encoding != SCHEMA_ENCODING:
            return None
        message_type = MESSAGE_TYPES.get(schema.name)
        if message_type is None:
            return None
        if message_encoding == MESSAGE_ENCODING:
            return lambda data: decode(message_type, data)
        if message_encoding == SIGNED_MESSAGE_ENCODING:
            return lambda data: decode(message_type, command_payload(data))
        return None


# --- runs ----------------------------------------------------------------------------


class RunTracker:
    """Where one run ends and the next begins, in the order a recorder hears things (pure).

    A new run begins

    * when, after every service of :data:`RUN_SERVICES` had dropped its liveliness
      token (the stack was stopped, or died), one of them declares it again: the
      stack is back. What comes while the stack is down (a leaving service's last
      command and counters, sent after its token went) stays with the run that
      ended; or
    * when the simulator starts over, in a run that has ground truth: a ground
      truth whose ``seq`` (its step) is not after the last one, an odometry or
      scan whose ``seq`` is before the last one on its key, or any of the three
      after a ground truth said ``done``. Odometry comes first in each simulated
      step, so the new run's first step lands in the new run whole.

    The first message after that is the new run's first: :meth:`new_run` returns
    why. Tokens come through :meth:`on_token`, in order with the messages.
    Without tokens (``pvonav report`` reading a file) only the simulator rule
    applies. A lost link to the router reads as the stack leaving and coming back.
    """

    def __init__(self, keys: Keys) -> None:
        self._keys = keys
        self._sim_types: dict[str, type[GroundTruth] | type[Odometry] | type[LaserScan]] = {
            keys.ground_truth: GroundTruth,
            keys.odometry: Odometry,
            keys.scan: LaserScan,
        }
        self._alive: set[str] = set()
        self._stack_left = False  # every run service gone, after this run's first message
        self._stack_back: str | None = None  # why the next message starts a new run
        self._messages = 0
        self._simulated = False
        self._done = False
        self._last_seq: dict[str, int] = {}

    def on_token(self, service: str, *, alive: bool) -> None:
        if service not in RUN_SERVICES:
            return  # observers (recorder, viewer) and tools come and go within a run
        if not alive:
            self._alive.discard(service)
            if not self._alive and self._messages:
                self._stack_left = True
            return
        if not self._alive and self._stack_left:
            self._stack_back = f"the stack's services all left, then {service} came back"
        self._alive.add(service)

    def new_run(self, key: str, payload: bytes) -> str | None:
        """Why the message on ``key`` starts a new run; None: it belongs to the current one."""
        reason = self._stack_back or self._sim_restart(key, payload)
        if reason is not None:
            self._stack_left = False
            self._stack_back = None
            self._messages = 0
            self._simulated = self._done = False
            self._last_seq.clear()
            self._sim_restart(key, payload)  # the new run's first message, tracked
        self._messages += 1
        return reason

    def _sim_restart(self, key: str, payload: bytes) -> str | None:
        message_type = self._sim_types.get(key)
        is_truth = key == self._keys.ground_truth
        if message_type is None or not (self._simulated or is_truth):
            return None  # no ground truth, no simulator to start over: nothing to decode
        try:
            message = decode(message_type, payload)
        except CodecError:
            return None
        name = key.removeprefix(self._keys.root + "/")
        last = self._last_seq.get(key)
        reason = None
        if self._simulated and self._done:
            reason = f"{name} seq {message.seq} after the run was done"
        elif last is not None and (message.seq <= last if is_truth else message.seq < last):
            reason = f"{name} starts over at seq {message.seq} (after {last})"
        self._last_seq[key] = message.seq
        if isinstance(message, GroundTruth):
            self._simulated = True
            self._done = message.done
        return reason
