"""``pvonav record | replay``: every key of a robot into MCAP files, one run a file, and back.

Recording (``pvonav record OUT.mcap``) subscribes to ``<prefix>/<robot>/**``
and writes two kinds of channels into each file:

* **pvonav channels**, one per concrete key, what ``replay`` and ``report`` read:
  message encoding ``msgpack`` (the stack's own codec, :mod:`shared.messages`);
  ``cmd_vel`` is ``pvonav.hmac-sha256+msgpack``: the supervisor's sealed command
  (``PVC2``, :mod:`shared.command_gate`), a 44-byte header (``b"PVC2"``, an
  8-byte epoch, a 32-byte HMAC-SHA256 tag) followed by the msgpack ``Twist``;
  its channel metadata says ``payload_prefix_bytes = 44``. Files recorded
  before PVC2 hold a bare 32-byte tag there (``payload_prefix_bytes = 32``) and
  still read (:func:`command_payload`). A key that carries no
  known message type is recorded as ``application/octet-stream`` without a
  schema. The schema is named after the message type (``LaserScan``,
  ``GridMsg``, ...), encoding ``jsonschema``: a JSON Schema (draft 2020-12)
  generated from the message's wire fields
  (:attr:`shared.messages.MessageBase.wire_fields`). Arrays are maps
  ``{dtype, shape, data}`` whose ``data`` is a msgpack ``bin`` (JSON Schema has
  no byte type; the schema marks it ``contentMediaType:
  application/octet-stream``); a field with several wire forms (the grid's
  occupancy and labels by dtype, its velocity codes dense or as a sparse map
  ``{shape, cells, codes}``) is a ``oneOf`` of them. :class:`PvonavDecoderFactory`
  decodes them for mcap's reader.
* **Foxglove channels**, what Foxglove (and Lichtblick) open: the viewer's
  topics (``/pvonav/grid`` ``foxglove.Grid``, ``/pvonav/scan``
  ``foxglove.LaserScan``, ``/pvonav/pose`` ``foxglove.PoseInFrame``,
  ``/pvonav/tf`` ``foxglove.FrameTransform``, ``/pvonav/velocity_field`` and
  ``/pvonav/goal`` ``foxglove.SceneUpdate``, ``/pvonav/route``
  ``foxglove.PosesInFrame``, ``/pvonav/log`` ``foxglove.Log``; protobuf with the
  SDK's schemas, and JSON ``/pvonav/supervisor_state``, ``/pvonav/proposal``,
  ``/pvonav/nav_status``), converted by the viewer's own
  :class:`services.viewer.channels.Scene`. Not written: the viewer's
  trajectory (the path is ``/pvonav/pose``'s history in a 3D panel) and its
  collision map (``pvonav report`` recomputes it). They need the optional
  foxglove-sdk (``pvonav[viz]``); without it, or with ``--no-foxglove``, the
  file holds the pvonav channels only. Foxglove lists the pvonav channels as
  an encoding it cannot read; that is all.

``log_time`` is when the recorder received the message (wall clock, ns);
``publish_time`` is the same (reading the message's own ``stamp_ns`` would
cost a decode per message); ``sequence`` counts per channel. A metadata
record ``pvonav`` holds ``prefix``, ``robot``, ``scenario`` and ``input``
(when given with ``--scenario`` / ``--input``), ``started_wall_ns``, ``run``
(1, 2, ... in the recorder's session) and, from the second run on,
``new_run_reason``; ``pvonav report`` reads it.

One run a file (:class:`RunTracker`): a recorder left running does not
record the next run into the same file. A new run begins when the stack
comes back after every one of its services (:data:`RUN_SERVICES`) had
dropped its liveliness token, or when the simulator starts over (its ground
truth, odometry or scan going back, or coming again after the ground truth
said ``done``). The next run goes to
``OUT.run2.mcap``, ``OUT.run3.mcap``, ... (``--new-run split``, the default;
a line on stderr says so), or the recorder stops there (``--new-run stop``).

Recording never slows the stack: the Zenoh callback only stamps the sample
and puts it in a bounded queue (by messages and by bytes; what does not fit
is dropped and counted per key), a writer thread converts and writes. Chunks
are small (64 KiB by default) and the file is flushed at least once a
second, so a recorder killed hard leaves a file readable up to its last
written chunk; SIGINT or SIGTERM finalise it (summary, chunk and message
indexes). The recorder declares the liveliness token ``<root>/alive/recorder``
once subscribed, so a launcher can wait for it before starting a run.

Replay (``pvonav replay FILE.mcap``) republishes the recorded pvonav
messages with their original spacing in ``log_time``, scaled by ``--rate``,
under the recorded keys or re-rooted with ``--prefix``/``--robot``; ``--only``
picks channels. ``--lockstep`` replays the sensors of a lockstep run step by
step: odometry ``k``, then scan ``k``, then it waits for the proposal whose
``scan_seq`` is ``k`` before step ``k + 1``: an estimator and a planner fed
this way see exactly what they saw in the recorded run.

Both print a progress line every second on stderr and a summary at the end.
Exit status: 0 on success, 1 when the job could not be done, 2 on bad
arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.reader import McapReader, NonSeekingReader, make_reader
from mcap.records import Schema
from mcap.writer import CompressionType, Writer

from services.launcher.tools import add_connection_arguments, positive_float, positive_int
from services.viewer.node import foxglove_available
from shared.auth import TAG_BYTES, AuthError
from shared.bus import Bus, BusError, Publisher, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.codec import (
    UNIT_CODE_ONE,
    UNIT_CODE_STEP,
    ArrayField,
    BoolField,
    Field,
    FloatField,
    FloatTupleField,
    GeometryField,
    IntField,
    IntTupleField,
    NarrowIntArrayField,
    OptionalArrayField,
    OptionalFloatField,
    SparseCellArrayField,
    StrField,
    UnitArrayField,
)
from shared.command_gate import HEADER_BYTES, MAGIC, split_sealed
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys
from shared.messages import (
    MESSAGE_TYPES,
    CodecError,
    Goal,
    GridMsg,
    GroundTruth,
    LaserScan,
    Message,
    MessageBase,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
    decode,
)
from shared.service import StopSignals
from shared.tool_bus import DEFAULT_ENDPOINT, open_tool_bus, tool_session

__all__ = [
    "COMMANDS",
    "LEGACY_PREFIX_BYTES",
    "METADATA_NAME",
    "PVONAV_ENCODINGS",
    "RECORDER_TOKEN",
    "RUN_SERVICES",
    "PvonavDecoderFactory",
    "RecordStats",
    "RecordedMessage",
    "Recorder",
    "ReplayStats",
    "RunTracker",
    "add_parsers",
    "channel_spec",
    "command_payload",
    "iter_recording",
    "json_schema",
    "read_metadata",
    "remap_key",
    "replay_lockstep",
    "replay_timed",
    "run_path",
]

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_ARGS = 2
METADATA_NAME = "pvonav"
RECORDER_TOKEN = "recorder"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "msgpack"
SIGNED_MESSAGE_ENCODING = "pvonav.hmac-sha256+msgpack"
RAW_MESSAGE_ENCODING = "application/octet-stream"
# The pvonav channels' encodings: what replay and report read (the rest is Foxglove's view).
PVONAV_ENCODINGS = frozenset({MESSAGE_ENCODING, SIGNED_MESSAGE_ENCODING, RAW_MESSAGE_ENCODING})
# The services whose liveliness tokens make a run: all gone, the run is over.
RUN_SERVICES: tuple[str, ...] = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")
NEW_RUN_ACTIONS = ("split", "stop")
DEFAULT_CHUNK_BYTES = 64 * 1024
DEFAULT_QUEUE_MESSAGES = 4096
DEFAULT_QUEUE_BYTES = 256 * 1024 * 1024
DEFAULT_REPORT_STEPS = (5, 10, 20)
FLUSH_PERIOD_S = 1.0
PROGRESS_PERIOD_S = 1.0
_MIB = 1 << 20
_COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class ToolError(Exception):
    """The command cannot do its job; ``exit_code`` says how to exit."""

    def __init__(self, message: str, *, exit_code: int = EXIT_FAILED) -> None:
        super().__init__(message)
        self.exit_code = exit_code


# --- channels and schemas ----------------------------------------------------------


def _array_schema(
    dtype: str, ndim: int, *, lo: float | None = None, hi: float | None = None, note: str = ""
) -> dict[str, object]:
    """JSON Schema of one ``{dtype, shape, data}`` array map."""
    return {
        "type": "object",
        "description": f"numpy array, {ndim}-D, dtype {dtype}, raw bytes in C order"
        + ("" if lo is None else f", values >= {lo}")
        + ("" if hi is None else f", values <= {hi}")
        + (f", {note}" if note else ""),
        "properties": {
            "dtype": {"const": dtype},
            "shape": {
                "type": "array",
                "items": {"type": "integer", "minimum": 0},
                "minItems": ndim,
                "maxItems": ndim,
            },
            "data": {"contentMediaType": "application/octet-stream"},
        },
        "required": ["dtype", "shape", "data"],
        "additionalProperties": False,
    }


def _field_schema(f: Field) -> dict[str, object]:
    """JSON Schema of one wire field."""
    if isinstance(f, IntField):
        return {"type": "integer", "minimum": f.lo, "maximum": f.hi}
    if isinstance(f, FloatField):
        out: dict[str, object] = {"type": "number"}
        if f.lo is not None:
            out["minimum"] = f.lo
        if f.hi is not None:
            out["maximum"] = f.hi
        if f.allow_pos_inf:
            out["description"] = "+inf allowed (msgpack float)"
        return out
    if isinstance(f, BoolField):
        return {"type": "boolean"}
    if isinstance(f, StrField):
        s: dict[str, object] = {"type": "string", "maxLength": f.max_chars}
        if f.choices is not None:
            s["enum"] = list(f.choices)
        return s
    if isinstance(f, FloatTupleField):
        return {
            "type": "array",
            "items": {"type": "number"},
            "minItems": f.length,
            "maxItems": f.length,
        }
    if isinstance(f, IntTupleField):
        return {
            "type": "array",
            "items": {"type": "integer", "minimum": f.lo, "maximum": f.hi},
            "minItems": f.length,
            "maxItems": f.length,
        }
    if isinstance(f, ArrayField):
        return _array_schema(f.dtype, f.ndim, lo=f.lo, hi=f.hi)
    if isinstance(f, UnitArrayField):
        return {
            "oneOf": [
                _array_schema(
                    "<u2", f.ndim, note=f"value / {UNIT_CODE_STEP}, at most {UNIT_CODE_ONE}"
                ),
                _array_schema("<f4", f.ndim, lo=0.0, hi=1.0),
            ]
        }
    if isinstance(f, NarrowIntArrayField):
        return {"oneOf": [_array_schema(dtype, f.ndim) for dtype in f.wire_dtypes]}
    if isinstance(f, SparseCellArrayField):
        dense = _array_schema("|u1", 3, note="[N, X, Y] codes, when sparse would save too little")
        sparse = {
            "type": "object",
            "description": f"uint8 array [N, X, Y], sparse: the cells (flat index ix * Y + iy, "
            f"strictly increasing) whose N codes are not all {f.fill}, and their codes [N, M]; "
            f"every other cell is all {f.fill}. Sent when it takes at most "
            f"{f.max_sparse_share:.3g} of the dense form's bytes",
            "properties": {
                "shape": {
                    "type": "array",
                    "items": {"type": "integer", "minimum": 0},
                    "minItems": 3,
                    "maxItems": 3,
                },
                "cells": {"oneOf": [_array_schema("<u2", 1), _array_schema("<u4", 1)]},
                "codes": _array_schema("|u1", 2),
            },
            "required": ["shape", "cells", "codes"],
            "additionalProperties": False,
        }
        return {"oneOf": [dense, sparse]}
    if isinstance(f, OptionalArrayField):
        return {"oneOf": [{"type": "null"}, _field_schema(f.inner)]}
    if isinstance(f, OptionalFloatField):
        number = _field_schema(FloatField(lo=f.lo, hi=f.hi))
        return {"oneOf": [{"type": "null"}, number]}
    if isinstance(f, GeometryField):
        return {
            "type": "object",
            "properties": {
                "size_cells": {
                    "type": "array",
                    "items": {"type": "integer", "minimum": 3},
                    "minItems": 2,
                    "maxItems": 2,
                },
                "cell_size_m": {"type": "number"},
                "step_s": {"type": "number"},
                "max_velocity_cells_per_step": {"type": "integer", "minimum": 0},
            },
            "required": ["size_cells", "cell_size_m", "step_s", "max_velocity_cells_per_step"],
            "additionalProperties": False,
        }
    return {"description": f"field of kind {type(f).__name__}"}


def json_schema(message_type: type[MessageBase], *, signed: bool = False) -> dict[str, object]:
    """The JSON Schema of ``message_type``'s msgpack map (see the module doc)."""
    properties: dict[str, object] = {
        "type": {"const": message_type.type_tag},
        "schema_version": {"const": message_type.schema_version},
    }
    for name, f in message_type.wire_fields.items():
        properties[name] = _field_schema(f)
    description = (message_type.__doc__ or message_type.type_tag).strip().split("\n\n")[0]
    if signed:
        description += (
            f' On the wire: a {HEADER_BYTES}-byte header (b"PVC2", an 8-byte epoch, a '
            "32-byte HMAC-SHA256 tag over the magic, the key, the epoch and the msgpack "
            "bytes), then the msgpack map this schema describes."
        )
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": message_type.type_tag,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


@dataclass(frozen=True, slots=True, kw_only=True)
class ChannelSpec:
    """How one key is written: encodings, schema (None: no schema) and channel metadata."""

    message_encoding: str
    schema_name: str | None
    schema_data: bytes
    metadata: Mapping[str, str]


def channel_spec(keys: Keys, key: str) -> ChannelSpec:
    """The MCAP channel of ``key`` (see the module doc)."""
    try:
        message_type = keys.message_type_for(key)
    except KeyError:
        return ChannelSpec(
            message_encoding=RAW_MESSAGE_ENCODING, schema_name=None, schema_data=b"", metadata={}
        )
    signed = key == keys.cmd_vel
    schema = json.dumps(json_schema(message_type, signed=signed), indent=1).encode()
    metadata = {"message_type": message_type.type_tag}
    if signed:
        metadata["payload_prefix_bytes"] = str(HEADER_BYTES)
        metadata["payload_prefix"] = "PVC2 magic, epoch, hmac-sha256 tag"
    return ChannelSpec(
        message_encoding=SIGNED_MESSAGE_ENCODING if signed else MESSAGE_ENCODING,
        schema_name=message_type.type_tag,
        schema_data=schema,
        metadata=metadata,
    )


# --- runs ------------------------------------------------------------------------------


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


def run_path(out: Path, run: int) -> Path:
    """The file of the ``run``-th run of a recording into ``out``: ``out`` itself for the
    first, then ``OUT.run2.mcap``, ``OUT.run3.mcap``, ..."""
    if run < 1:
        raise ValueError(f"run must be >= 1, got {run}")
    return out if run == 1 else out.with_name(f"{out.stem}.run{run}{out.suffix}")


# --- recording -----------------------------------------------------------------------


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
            f"recorded {self.messages} messages, {self.bytes_written / _MIB:.1f} MB, "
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


class _FoxgloveTopics:
    """The Foxglove view of one run (:class:`services.viewer.channels.Scene`, the viewer's
    conversion), written into the run's file beside the pvonav channels."""

    def __init__(self, writer: Writer, *, keys: Keys) -> None:
        from services.viewer import channels  # noqa: PLC0415  # foxglove-sdk: optional

        self._conv = channels
        self._scene = channels.Scene()
        self._writer = writer
        self._types: dict[str, type[Message]] = {
            keys.odometry: Odometry,
            keys.scan: LaserScan,
            keys.grid: GridMsg,
            keys.route: RouteMsg,
            keys.proposal: Proposal,
            keys.supervisor_state: SupervisorState,
            keys.nav_status: NavStatus,
            keys.goal: Goal,
        }
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[tuple[str, str], int] = {}
        self._sequences: Counter[str] = Counter()

    def _channel_id(self, name: str) -> int:
        channel_id = self._channel_ids.get(name)
        if channel_id is None:
            c = self._conv.CHANNELS[name]
            schema_key = (c.schema_name, c.schema_encoding)
            schema_id = self._schema_ids.get(schema_key)
            if schema_id is None:
                schema_id = self._schema_ids[schema_key] = self._writer.register_schema(
                    name=c.schema_name, encoding=c.schema_encoding, data=c.schema_data
                )
            channel_id = self._channel_ids[name] = self._writer.register_channel(
                topic=c.topic, message_encoding=c.message_encoding, schema_id=schema_id
            )
        return channel_id

    def write(self, key: str, payload: bytes, *, log_time_ns: int) -> int | None:
        """Write the Foxglove messages of one sample: how many; None if it could not be read."""
        message_type = self._types.get(key)
        if message_type is None:
            return 0
        try:
            # A CodecError (a ValueError) for a bad message; what the SDK refuses to build
            # (a ValueError or OverflowError) must not cost the pvonav channels either.
            outs = [
                (out.channel, out.payload())
                for out in self._scene.convert(decode(message_type, payload))
            ]
        except (ValueError, OverflowError):
            return None
        for name, data in outs:
            self._writer.add_message(
                channel_id=self._channel_id(name),
                log_time=log_time_ns,
                publish_time=log_time_ns,
                data=data,
                sequence=self._sequences[name],
            )
            self._sequences[name] += 1
        return len(outs)


class _RunFile:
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
        self.foxglove = _FoxgloveTopics(self.writer, keys=keys) if foxglove else None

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
        foxglove: also write the Foxglove channels (needs foxglove-sdk).
        next_run_output: opens the file of run 2, 3, ... when :class:`RunTracker`
            sees a new run (the recorder closes those); None: the recorder stops
            at the new run (:attr:`new_run_reason` says why) and records nothing more.
        on_new_run: called on the writer thread with the new run's number and why,
            once its file is open (or, without ``next_run_output``, once the
            recorder has stopped for it).
    """

    def __init__(
        self,
        output: IO[bytes],
        *,
        keys: Keys,
        metadata: Mapping[str, str],
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        compression: str = "zstd",
        max_queue_messages: int = DEFAULT_QUEUE_MESSAGES,
        max_queue_bytes: int = DEFAULT_QUEUE_BYTES,
        clock: Clock | None = None,
        foxglove: bool = False,
        next_run_output: RunOutput | None = None,
        on_new_run: NewRunCallback | None = None,
    ) -> None:
        if compression not in _COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: one of {', '.join(_COMPRESSIONS)}")
        if chunk_bytes < 1 or max_queue_messages < 1 or max_queue_bytes < 1:
            raise ValueError("chunk_bytes, max_queue_messages and max_queue_bytes must be >= 1")
        if foxglove and not foxglove_available():
            raise ValueError("the Foxglove channels need foxglove-sdk: install pvonav[viz]")
        self._keys = keys
        self._clock = clock or SystemClock()
        self._metadata = {**metadata, "run": "1"}
        self._chunk_bytes = chunk_bytes
        self._compression = _COMPRESSIONS[compression]
        self._foxglove = foxglove
        self._next_run_output = next_run_output
        self._on_new_run = on_new_run
        self._file = self._open_run(output, owned=False)
        self._runs = RunTracker(keys)
        self._max_messages = max_queue_messages
        self._max_bytes = max_queue_bytes
        self._queue: deque[tuple[int, Sample | _Token]] = deque()
        self._queued_bytes = 0
        self._cond = threading.Condition()
        self._closing = False
        self._new_run_reason: str | None = None
        self._stats = RecordStats()
        self._unconverted_keys: set[str] = set()
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._error: BaseException | None = None

    def _open_run(self, output: IO[bytes], *, owned: bool) -> _RunFile:
        return _RunFile(
            output,
            keys=self._keys,
            metadata=self._metadata,
            chunk_bytes=self._chunk_bytes,
            compression=self._compression,
            foxglove=self._foxglove,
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
                len(self._queue) >= self._max_messages
                or self._queued_bytes + size > self._max_bytes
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


# --- reading ------------------------------------------------------------------------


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
    """The recording's ``pvonav`` metadata record (empty if absent)."""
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


LEGACY_PREFIX_BYTES = TAG_BYTES
"""A recorded ``cmd_vel``'s prefix before PVC2: the bare HMAC-SHA256 tag."""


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


def remap_key(key: str, *, source_root: str, target_root: str) -> str:
    """``key`` moved from under ``source_root`` to under ``target_root``."""
    if key == source_root or key.startswith(source_root + "/"):
        return target_root + key[len(source_root) :]
    return key


# --- replay --------------------------------------------------------------------------


@dataclass(slots=True)
class ReplayStats:
    messages: int = 0
    bytes_sent: int = 0
    steps: int = 0
    late_max_ms: float = 0.0
    by_key: Counter[str] = field(default_factory=Counter)

    def line(self) -> str:
        return f"replayed {self.messages} messages, {self.bytes_sent / _MIB:.1f} MB" + (
            f", {self.steps} steps" if self.steps else ""
        )

    def summary(self) -> dict[str, object]:
        return {
            "messages": self.messages,
            "bytes": self.bytes_sent,
            "steps": self.steps,
            "late_max_ms": round(self.late_max_ms, 3),
            "by_key": dict(sorted(self.by_key.items())),
        }


class _Publishers:
    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._pubs: dict[str, Publisher] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._bus.publisher(key)
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.close()


ProgressCallback = Callable[[ReplayStats], None]


def replay_timed(
    bus: Bus,
    messages: Iterator[RecordedMessage],
    *,
    rate: float,
    remap: Callable[[str], str],
    stop: threading.Event,
    clock: Clock | None = None,
    progress: ProgressCallback | None = None,
) -> ReplayStats:
    """Publish each message at its recorded ``log_time`` offset divided by ``rate``."""
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    clock = clock or SystemClock()
    stats = ReplayStats()
    publishers = _Publishers(bus)
    first_log_ns: int | None = None
    start_ns = clock.now_ns()
    next_progress_ns = start_ns + round(PROGRESS_PERIOD_S * NS_PER_S)
    try:
        for message in messages:
            if first_log_ns is None:
                first_log_ns = message.log_time_ns
            due_ns = start_ns + round((message.log_time_ns - first_log_ns) / rate)
            if not clock.sleep_until(due_ns, stop=stop):
                break
            stats.late_max_ms = max(stats.late_max_ms, (clock.now_ns() - due_ns) / 1e6)
            key = remap(message.key)
            publishers.put(key, message.payload)
            stats.messages += 1
            stats.bytes_sent += len(message.payload)
            stats.by_key[key] += 1
            if progress is not None and clock.now_ns() >= next_progress_ns:
                progress(stats)
                next_progress_ns += round(PROGRESS_PERIOD_S * NS_PER_S)
    finally:
        publishers.close()
    return stats


def replay_lockstep(
    bus: Bus,
    messages: Iterator[RecordedMessage],
    *,
    recorded_keys: Keys,
    target_keys: Keys,
    stop: threading.Event,
    step_timeout_s: float = 10.0,
    first_step_timeout_s: float = 60.0,
    resend_after_s: float = 2.0,
    progress: ProgressCallback | None = None,
) -> tuple[ReplayStats, dict[int, Proposal]]:
    """Replay odometry and scans step by step, waiting for each step's proposal.

    Step ``k`` publishes the recorded odometry of ``seq`` ``k``, then the scan
    of ``seq`` ``k``, then waits for a proposal with ``scan_seq == k`` on
    ``target_keys.proposal``. A step whose proposal has not come after
    ``resend_after_s`` is sent again (a publisher's first messages may go out
    before the route to a new subscriber is known; the estimator refuses a scan
    it already has). Returns the stats and the proposals by ``scan_seq``.

    Raises:
        ToolError: no proposal for a step within its timeout.
    """
    odometry: dict[int, bytes] = {}
    scans: list[tuple[int, bytes]] = []
    for message in messages:
        if message.key == recorded_keys.odometry:
            odometry[decode(Odometry, message.payload).seq] = message.payload
        elif message.key == recorded_keys.scan:
            scans.append((decode(LaserScan, message.payload).seq, message.payload))
    proposals: dict[int, Proposal] = {}
    cond = threading.Condition()

    def on_proposal(sample: Sample) -> None:
        try:
            proposal = decode(Proposal, sample.payload)
        except CodecError:
            return
        with cond:
            proposals.setdefault(proposal.scan_seq, proposal)
            cond.notify_all()

    stats = ReplayStats()
    next_progress_s = time.monotonic() + PROGRESS_PERIOD_S
    with (
        bus.subscribe(target_keys.proposal, on_proposal),
        bus.publisher(target_keys.odometry) as odometry_pub,
        bus.publisher(target_keys.scan) as scan_pub,
    ):
        for index, (seq, scan) in enumerate(scans):
            if stop.is_set():
                break
            timeout_s = first_step_timeout_s if index == 0 else step_timeout_s
            deadline_s = time.monotonic() + timeout_s
            answered = False
            while not answered and not stop.is_set():
                pose = odometry.get(seq)
                if pose is not None:
                    odometry_pub.put(pose)
                    stats.messages += 1
                    stats.bytes_sent += len(pose)
                    stats.by_key[target_keys.odometry] += 1
                scan_pub.put(scan)
                stats.messages += 1
                stats.bytes_sent += len(scan)
                stats.by_key[target_keys.scan] += 1
                resend_s = min(deadline_s, time.monotonic() + resend_after_s)
                with cond:
                    while seq not in proposals and time.monotonic() < resend_s:
                        if stop.is_set():
                            break
                        cond.wait(min(0.1, max(0.0, resend_s - time.monotonic())))
                    answered = seq in proposals
                if not answered and time.monotonic() >= deadline_s:
                    raise ToolError(f"no proposal for scan {seq} within {timeout_s:g} s")
            stats.steps += 1
            if progress is not None and time.monotonic() >= next_progress_s:
                progress(stats)
                next_progress_s += PROGRESS_PERIOD_S
    with cond:
        return stats, dict(proposals)


# --- command line --------------------------------------------------------------------


def _steps(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"steps must be integers, e.g. 5,10,20: {text!r}"
        ) from None
    if not steps or min(steps) < 0:
        raise argparse.ArgumentTypeError(f"steps must be >= 0: {text!r}")
    return steps


def _add_report_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "report",
        help="trajectory, grid and P_0:T pictures of a run from its MCAP recording",
        description="Rebuild the run from the recorded ground truth and proposals (run.png, "
        "trajectory.json), draw the recorded grid (occupancy, labels) and recompute P_0:T over "
        "the scenario's whole velocity window at --steps (step_NNNN.png), and write "
        "summary.json.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--scenario", help="scenario name or TOML path (default: the recording's metadata)"
    )
    p.add_argument(
        "--steps",
        type=_steps,
        default=DEFAULT_REPORT_STEPS,
        help="comma-separated steps for grid and P_0:T pictures (default 5,10,20)",
    )
    p.add_argument(
        "--run",
        type=positive_int,
        help="which run of a file that holds several (1, 2, ...; a file that pvonav record "
        "wrote holds one): without it such a file is refused",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``record``, ``replay`` and ``report`` to a sub-parser set (no heavy imports)."""
    p = sub.add_parser(
        "record",
        help="record every key of a robot into an MCAP file, one run a file",
        description="Subscribe to <prefix>/<robot>/** and write each key as an MCAP channel "
        "(msgpack messages, jsonschema schemas named after the message type; cmd_vel keeps "
        "its 32-byte HMAC tag in front) for pvonav replay and report, and beside them the "
        "viewer's Foxglove topics (/pvonav/grid, /pvonav/scan, ...: Foxglove's protobuf "
        "schemas; needs pvonav[viz]) so that Foxglove opens the file. One run a file: when "
        "the stack's services all leave or the simulator starts over, the next run goes to "
        "OUT.run2.mcap, ... (--new-run). Stops on Ctrl-C/SIGTERM (the file is finalised) or "
        "after --duration-s; a progress line every second on stderr.",
    )
    p.add_argument("out", type=Path, metavar="OUT.mcap", help="file to write")
    add_connection_arguments(p)
    p.add_argument("--robot", default=DEFAULT_ROBOT, help=f"robot (default {DEFAULT_ROBOT})")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--duration-s", type=positive_float, help="stop after this long")
    p.add_argument("--scenario", help="scenario name or path, stored in the file's metadata")
    p.add_argument(
        "--input", choices=("perfect", "gaussian", "sensor"), help="input mode, stored too"
    )
    p.add_argument(
        "--chunk-kib",
        type=positive_int,
        default=DEFAULT_CHUNK_BYTES // 1024,
        help="MCAP chunk size in KiB (default 64): a hard kill loses at most one chunk",
    )
    p.add_argument("--compression", choices=tuple(_COMPRESSIONS), default="zstd")
    p.add_argument(
        "--queue-mib",
        type=positive_int,
        default=DEFAULT_QUEUE_BYTES // _MIB,
        help="writer queue bound in MiB (default 256); messages beyond it are dropped",
    )
    p.add_argument(
        "--new-run",
        choices=NEW_RUN_ACTIONS,
        default="split",
        help="when a new run starts: split (default) records it into OUT.run2.mcap, "
        "OUT.run3.mcap, ...; stop ends the recording there",
    )
    p.add_argument(
        "--no-foxglove",
        action="store_true",
        help="write the pvonav channels only (without foxglove-sdk, the default too)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")

    p = sub.add_parser(
        "replay",
        help="republish an MCAP recording with its original timing",
        description="Publish the recorded messages with their log-time spacing scaled by "
        "--rate (2 = twice as fast), under the recorded keys or re-rooted with --prefix/"
        "--robot. --lockstep replays scan and odometry step by step, waiting for each "
        "step's proposal.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    add_connection_arguments(p)
    p.add_argument("--rate", type=positive_float, default=1.0, help="speed factor (default 1)")
    p.add_argument(
        "--only",
        help="comma-separated keys to replay: full keys, keys under the robot's root "
        "(sensor/scan) or short names (scan, odometry, grid, proposal, route, cmd_vel, estop, "
        "state, ground_truth)",
    )
    p.add_argument("--robot", help="publish under this robot (default: the recorded one)")
    p.add_argument("--prefix", help="publish under this prefix (default: the recorded one)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="odometry k, scan k, wait for the proposal with scan_seq k, next step",
    )
    p.add_argument(
        "--step-timeout-s",
        type=positive_float,
        default=10.0,
        help="--lockstep: give up when a step's proposal takes longer (default 10)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    _add_report_parser(sub)


def _open_bus(args: argparse.Namespace, *, keys: Keys, identity: str) -> Bus:
    """The recorder's (``observer``) or replay's (``sensors``) session (:mod:`shared.tool_bus`)."""
    endpoints = tuple(args.connect) or (DEFAULT_ENDPOINT,)
    try:
        session = tool_session(
            keys=keys,
            endpoints=endpoints,
            mode=args.mode,
            config_file=args.zenoh_config,
            credentials=args.credentials,
            identity=args.identity or identity,
        )
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_ARGS) from None
    try:
        return open_tool_bus(session, keys=keys)
    except BusError as error:
        raise ToolError(
            f"cannot reach a Zenoh router at {', '.join(endpoints)}: is the stack up? ({error})"
        ) from None


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _interruptible(stop: threading.Event) -> StopSignals | None:
    if threading.current_thread() is threading.main_thread():
        return StopSignals(stop)
    return None


def _foxglove_wanted(args: argparse.Namespace) -> bool:
    if args.no_foxglove:
        return False
    if not foxglove_available():
        _stderr(
            "pvonav record: foxglove-sdk is not installed: recording the pvonav channels "
            "only (install pvonav[viz] for the Foxglove topics)"
        )
        return False
    return True


def cmd_record(args: argparse.Namespace) -> int:
    try:
        keys = Keys(prefix=args.prefix, robot=args.robot)
    except ValueError as error:
        _stderr(f"pvonav: {error}")
        return EXIT_BAD_ARGS
    clock = SystemClock()
    metadata = {
        "prefix": keys.prefix,
        "robot": keys.robot,
        "started_wall_ns": str(clock.wall_ns()),
        "schema_encoding": SCHEMA_ENCODING,
    }
    if args.scenario:
        metadata["scenario"] = args.scenario
    if args.input:
        metadata["input"] = args.input
    foxglove = _foxglove_wanted(args)
    files = [args.out]

    def next_run_output(run: int) -> IO[bytes]:
        path = run_path(args.out, run)
        files.append(path)
        return path.open("wb")

    stop = threading.Event()

    def on_new_run(run: int, reason: str) -> None:
        if args.new_run == "split":
            _stderr(f"new run ({reason}): recording run {run} into {run_path(args.out, run)}")
        else:
            _stderr(f"new run ({reason}): stopping (--new-run stop)")
            stop.set()

    signals = _interruptible(stop)
    if signals is not None:
        signals.__enter__()
    try:
        try:
            bus = _open_bus(args, keys=keys, identity="observer")
        except ToolError as error:
            _stderr(f"pvonav: {error}")
            return error.exit_code
        args.out.parent.mkdir(parents=True, exist_ok=True)
        # A chunk (64 KiB) outgrows the file buffer and reaches the kernel as soon as it
        # is finished, and the recorder flushes every second: a hard kill loses ~1 s at most.
        with (
            bus,
            args.out.open("wb") as stream,
            Recorder(
                stream,
                keys=keys,
                metadata=metadata,
                chunk_bytes=args.chunk_kib * 1024,
                compression=args.compression,
                max_queue_bytes=args.queue_mib * _MIB,
                clock=clock,
                foxglove=foxglove,
                next_run_output=next_run_output if args.new_run == "split" else None,
                on_new_run=on_new_run,
            ) as recorder,
            bus.watch_liveliness(keys.liveliness_all, recorder.on_token),
            bus.subscribe(keys.all, recorder.offer),
            bus.declare_liveliness(keys.liveliness(RECORDER_TOKEN)),
        ):
            _stderr(
                f"recording {keys.all} into {args.out}"
                + (" (with the Foxglove topics)" if foxglove else "")
            )
            started_ns = clock.now_ns()
            end_ns = (
                None if args.duration_s is None else started_ns + round(args.duration_s * NS_PER_S)
            )
            next_ns = started_ns + round(PROGRESS_PERIOD_S * NS_PER_S)
            while not stop.is_set() and recorder.error is None:
                deadline_ns = next_ns if end_ns is None else min(next_ns, end_ns)
                clock.sleep_until(deadline_ns, stop=stop)
                if end_ns is not None and clock.now_ns() >= end_ns:
                    break
                if clock.now_ns() >= next_ns:
                    _stderr(recorder.stats().line())
                    next_ns += round(PROGRESS_PERIOD_S * NS_PER_S)
        stats = recorder.stats()
        summary = {"file": str(args.out), "files": [str(f) for f in files], **stats.summary()}
        if recorder.error is not None:
            _stderr(f"pvonav: writing {args.out} failed: {recorder.error}")
            return EXIT_FAILED
        _stderr(stats.line() + f" into {', '.join(str(f) for f in files)} (finalised)")
        if args.json:
            print(json.dumps(summary, allow_nan=False), flush=True)
        return EXIT_OK
    finally:
        if signals is not None:
            signals.__exit__(None, None, None)


def _resolve_only(text: str, keys: Keys) -> list[str]:
    aliases = {
        "scan": keys.scan,
        "odometry": keys.odometry,
        "grid": keys.grid,
        "proposal": keys.proposal,
        "route": keys.route,
        "cmd_vel": keys.cmd_vel,
        "estop": keys.estop,
        "state": keys.supervisor_state,
        "ground_truth": keys.ground_truth,
    }
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item in aliases:
            out.append(aliases[item])
        elif item.startswith(keys.root + "/"):
            out.append(item)
        else:
            out.append(f"{keys.root}/{item}")
    return out


def cmd_replay(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        _stderr(f"pvonav: {args.file}: no such file")
        return EXIT_BAD_ARGS
    metadata = read_metadata(args.file)
    try:
        recorded = Keys(
            prefix=metadata.get("prefix", DEFAULT_PREFIX),
            robot=metadata.get("robot", DEFAULT_ROBOT),
        )
        target = Keys(
            prefix=args.prefix or recorded.prefix,
            robot=args.robot or recorded.robot,
        )
    except ValueError as error:
        _stderr(f"pvonav: {error}")
        return EXIT_BAD_ARGS
    only = _resolve_only(args.only, recorded) if args.only else None
    if args.lockstep:
        only = [recorded.odometry, recorded.scan]
    stop = threading.Event()
    signals = _interruptible(stop)
    if signals is not None:
        signals.__enter__()
    try:
        bus = _open_bus(args, keys=target, identity="sensors")
        with bus:
            messages = iter_recording(args.file, keys=only)
            progress = _progress_printer()
            if args.lockstep:
                stats, _ = replay_lockstep(
                    bus,
                    messages,
                    recorded_keys=recorded,
                    target_keys=target,
                    stop=stop,
                    step_timeout_s=args.step_timeout_s,
                    progress=progress,
                )
            else:
                stats = replay_timed(
                    bus,
                    messages,
                    rate=args.rate,
                    remap=lambda k: remap_key(
                        k, source_root=recorded.root, target_root=target.root
                    ),
                    stop=stop,
                    progress=progress,
                )
        _stderr(stats.line() + (" (interrupted)" if stop.is_set() else ""))
        if args.json:
            print(json.dumps({"file": str(args.file), **stats.summary()}), flush=True)
        return EXIT_OK
    except ToolError as error:
        _stderr(f"pvonav: {error}")
        return error.exit_code
    finally:
        if signals is not None:
            signals.__exit__(None, None, None)


def _progress_printer() -> ProgressCallback:
    def show(stats: ReplayStats) -> None:
        _stderr(stats.line())

    return show


def _cmd_report(args: argparse.Namespace) -> int:
    from services.launcher.mcap_report import cmd_report  # noqa: PLC0415 - torch, matplotlib

    return cmd_report(args)


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "record": cmd_record,
    "replay": cmd_replay,
    "report": _cmd_report,
}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.launcher.recorder record|replay|report ...``."""
    from shared.logs import init_logging  # noqa: PLC0415

    parser = argparse.ArgumentParser(prog="pvonav")
    parser.add_argument("--log-level", default="WARNING")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parsers(sub)
    args = parser.parse_args(argv)
    init_logging("pvonav", level=args.log_level.upper())
    return COMMANDS[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
