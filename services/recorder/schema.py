"""The recorder's MCAP schemas: a JSON Schema (draft 2020-12) for each message type, from its
wire fields (:attr:`shared.messages.MessageBase.wire_fields`), and the channel of each key.

Arrays are maps ``{dtype, shape, data}`` whose ``data`` is a msgpack ``bin`` (JSON
Schema has no byte type; the schema marks it ``contentMediaType:
application/octet-stream``); a field with several wire forms (the grid's occupancy
and labels by dtype, its velocity codes dense or as a sparse map ``{shape, cells,
codes}``) is a ``oneOf`` of them. Which encoding, schema name and channel metadata a
key gets is the file contract's (:func:`shared.recording.pvonav_channel`); this module
adds the schema's text. Pure.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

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
from shared.command_gate import HEADER_BYTES
from shared.keys import Keys
from shared.messages import MessageBase
from shared.recording import SIGNED_MESSAGE_ENCODING, pvonav_channel

__all__ = ["ChannelSpec", "channel_spec", "json_schema"]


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
    """The MCAP channel of ``key``: the contract's (:func:`shared.recording.pvonav_channel`)
    with its JSON Schema."""
    channel = pvonav_channel(keys, key)
    schema = b""
    if channel.message_type is not None:
        signed = channel.message_encoding == SIGNED_MESSAGE_ENCODING
        schema = json.dumps(json_schema(channel.message_type, signed=signed), indent=1).encode()
    return ChannelSpec(
        message_encoding=channel.message_encoding,
        schema_name=channel.schema_name,
        schema_data=schema,
        metadata=channel.metadata,
    )
