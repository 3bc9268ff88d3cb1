"""A reader of protobuf wire bytes, for tests of the Foxglove channels without protobuf.

The Foxglove SDK's messages expose no getters, so tests read back what
:mod:`shared.viz` builds from its bytes, by field number (from ``foxglove/*.proto``):
what a Foxglove client receives, not only what was computed.
"""

from __future__ import annotations

import struct

import numpy as np
import numpy.typing as npt

__all__ = ["ProtoFields"]


class ProtoFields:
    """The fields of one protobuf message, by number, from its wire bytes.

    Values are kept raw (varints as int, everything else as bytes); the
    accessors read them as the schema's types. Absent fields read as proto3
    defaults.
    """

    def __init__(self, data: bytes) -> None:
        self.values: dict[int, list[int | bytes]] = {}
        pos = 0
        view = memoryview(data)
        while pos < len(view):
            key, pos = self._varint(view, pos)
            number, wire_type = key >> 3, key & 7
            value: int | bytes
            if wire_type == 0:
                value, pos = self._varint(view, pos)
            elif wire_type == 1:
                value, pos = bytes(view[pos : pos + 8]), pos + 8
            elif wire_type == 2:
                length, pos = self._varint(view, pos)
                value, pos = bytes(view[pos : pos + length]), pos + length
            elif wire_type == 5:
                value, pos = bytes(view[pos : pos + 4]), pos + 4
            else:
                raise ValueError(f"protobuf: unsupported wire type {wire_type} (field {number})")
            if pos > len(view):
                raise ValueError(f"protobuf: field {number} runs past the end")
            self.values.setdefault(number, []).append(value)

    @staticmethod
    def _varint(view: memoryview, pos: int) -> tuple[int, int]:
        result = shift = 0
        while True:
            if pos >= len(view):
                raise ValueError("protobuf: truncated varint")
            byte = view[pos]
            pos += 1
            result |= (byte & 0x7F) << shift
            if not byte & 0x80:
                return result, pos
            shift += 7

    def _last(self, number: int) -> int | bytes | None:
        found = self.values.get(number)
        return found[-1] if found else None

    def varint(self, number: int) -> int:
        value = self._last(number)
        return value if isinstance(value, int) else 0

    def fixed32(self, number: int) -> int:
        value = self._last(number)
        return int(struct.unpack("<I", value)[0]) if isinstance(value, bytes) else 0

    def double(self, number: int) -> float:
        value = self._last(number)
        return float(struct.unpack("<d", value)[0]) if isinstance(value, bytes) else 0.0

    def string(self, number: int) -> str:
        return self.raw(number).decode("utf-8")

    def raw(self, number: int) -> bytes:
        value = self._last(number)
        return value if isinstance(value, bytes) else b""

    def message(self, number: int) -> ProtoFields:
        return ProtoFields(self.raw(number))

    def messages(self, number: int) -> list[ProtoFields]:
        return [ProtoFields(v) for v in self.values.get(number, []) if isinstance(v, bytes)]

    def packed_doubles(self, number: int) -> npt.NDArray[np.float64]:
        return np.frombuffer(b"".join(self.messages_raw(number)), dtype="<f8").astype(np.float64)

    def messages_raw(self, number: int) -> list[bytes]:
        return [v for v in self.values.get(number, []) if isinstance(v, bytes)]
