"""Field codecs behind the message contracts: msgpack in, checked values out.

A message type declares one :class:`Field` per dataclass field. Each field
does three jobs, so a rule is written once:

* ``check(value, name=...)``: the constructor's validation (``__post_init__``):
  type and range; returns the value normalised (ints to floats, arrays to
  read-only little-endian arrays of the declared dtype). Raises
  ``TypeError``/``ValueError`` naming the field.
* ``pack(value)``: the msgpack-ready wire form.
* ``unpack(raw, name=...)``: strict wire-type check of a decoded msgpack
  value, returning what ``check`` then validates. Raises :class:`CodecError`.

Wire forms: ints and bools as msgpack ints and bools (a bool is never an int,
an int is never a float), floats as float64, strings as UTF-8 str, small
fixed-size tuples (a 2- or 3-vector, a quaternion) as msgpack arrays of
exactly that length, and every ndarray as a map
``{"dtype": "<f4", "shape": [..], "data": <bin>}``: raw little-endian bytes,
never lists, never pickle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import msgpack
import numpy as np
import numpy.typing as npt

from shared.geometry import GridGeometry

__all__ = [
    "INT64_MAX",
    "INT64_MIN",
    "MAX_STRING_CHARS",
    "ArrayField",
    "BoolField",
    "CodecError",
    "Field",
    "FloatField",
    "FloatTupleField",
    "GeometryField",
    "IntField",
    "IntTupleField",
    "OptionalArrayField",
    "OptionalFloatField",
    "StrField",
    "pack_map",
    "unpack_map",
]

INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
MAX_STRING_CHARS = 256
# No array in a message has more than this many elements along one axis; the
# payload size limit bounds the total, this bounds a lying shape header.
_MAX_AXIS = 1 << 24
_MAX_WIRE_ARRAY_LEN = 64
_MAX_WIRE_MAP_LEN = 64


class CodecError(ValueError):
    """A payload could not be decoded (or a message encoded): says what and which field."""


class Field(Protocol):
    def check(self, value: object, *, name: str) -> object: ...
    def pack(self, value: Any) -> object: ...
    def unpack(self, raw: object, *, name: str) -> object: ...


def _type_name(value: object) -> str:
    return type(value).__name__


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# --- scalars -----------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class IntField:
    """An int (never a bool) in ``[lo, hi]``."""

    lo: int = INT64_MIN
    hi: int = INT64_MAX

    def check(self, value: object, *, name: str) -> int:
        if not _is_int(value):
            raise TypeError(f"{name}: expected int, got {_type_name(value)}")
        assert isinstance(value, int)
        if not self.lo <= value <= self.hi:
            raise ValueError(f"{name}: {value} outside [{self.lo}, {self.hi}]")
        return value

    def pack(self, value: int) -> object:
        return value

    def unpack(self, raw: object, *, name: str) -> object:
        if not _is_int(raw):
            raise CodecError(f"{name}: expected int, got {_type_name(raw)}")
        return raw


def _check_float(
    value: float, *, name: str, lo: float | None, hi: float | None, allow_pos_inf: bool
) -> float:
    if math.isnan(value):
        raise ValueError(f"{name}: NaN where a number is required")
    if math.isinf(value) and not (allow_pos_inf and value > 0):
        raise ValueError(f"{name}: {value} where a finite number is required")
    if lo is not None and value < lo:
        raise ValueError(f"{name}: {value} below {lo}")
    if hi is not None and value > hi:
        raise ValueError(f"{name}: {value} above {hi}")
    return value


@dataclass(frozen=True, slots=True, kw_only=True)
class FloatField:
    """A float; finite unless ``allow_pos_inf`` (then +inf, never NaN or -inf)."""

    lo: float | None = None
    hi: float | None = None
    allow_pos_inf: bool = False

    def check(self, value: object, *, name: str) -> float:
        # The constructor takes ints too (Python's numeric tower); the wire does not.
        if not (isinstance(value, float) or _is_int(value)):
            raise TypeError(f"{name}: expected float, got {_type_name(value)}")
        assert isinstance(value, (int, float))
        return _check_float(
            float(value), name=name, lo=self.lo, hi=self.hi, allow_pos_inf=self.allow_pos_inf
        )

    def pack(self, value: float) -> object:
        return value

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, float):
            raise CodecError(f"{name}: expected float, got {_type_name(raw)}")
        return raw


@dataclass(frozen=True, slots=True, kw_only=True)
class OptionalFloatField:
    """A :class:`FloatField` or None (msgpack nil)."""

    lo: float | None = None
    hi: float | None = None

    def check(self, value: object, *, name: str) -> float | None:
        if value is None:
            return None
        return FloatField(lo=self.lo, hi=self.hi).check(value, name=name)

    def pack(self, value: float | None) -> object:
        return value

    def unpack(self, raw: object, *, name: str) -> object:
        if raw is not None and not isinstance(raw, float):
            raise CodecError(f"{name}: expected float or nil, got {_type_name(raw)}")
        return raw


@dataclass(frozen=True, slots=True, kw_only=True)
class BoolField:
    def check(self, value: object, *, name: str) -> bool:
        if not isinstance(value, bool):
            raise TypeError(f"{name}: expected bool, got {_type_name(value)}")
        return value

    def pack(self, value: bool) -> object:
        return value

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, bool):
            raise CodecError(f"{name}: expected bool, got {_type_name(raw)}")
        return raw


@dataclass(frozen=True, slots=True, kw_only=True)
class StrField:
    """A str of at most ``max_chars``, optionally one of ``choices``."""

    max_chars: int = MAX_STRING_CHARS
    choices: tuple[str, ...] | None = None

    def check(self, value: object, *, name: str) -> str:
        if not isinstance(value, str):
            raise TypeError(f"{name}: expected str, got {_type_name(value)}")
        if len(value) > self.max_chars:
            raise ValueError(f"{name}: {len(value)} characters, at most {self.max_chars}")
        if self.choices is not None and value not in self.choices:
            raise ValueError(f"{name}: {value!r} not one of {self.choices}")
        return value

    def pack(self, value: str) -> object:
        return value

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, str):
            raise CodecError(f"{name}: expected str, got {_type_name(raw)}")
        return raw


# --- small fixed tuples ----------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class FloatTupleField:
    """A fixed-length tuple of finite floats (a 2-vector, 3-vector, quaternion)."""

    length: int

    def check(self, value: object, *, name: str) -> tuple[float, ...]:
        if not isinstance(value, (tuple, list)) or len(value) != self.length:
            raise TypeError(f"{name}: expected a tuple of {self.length} floats, got {value!r}")
        out = []
        for i, v in enumerate(value):
            item = f"{name}[{i}]"
            if not (isinstance(v, float) or _is_int(v)):
                raise TypeError(f"{item}: expected float, got {_type_name(v)}")
            out.append(_check_float(float(v), name=item, lo=None, hi=None, allow_pos_inf=False))
        return tuple(out)

    def pack(self, value: tuple[float, ...]) -> object:
        return list(value)

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, list) or len(raw) != self.length:
            raise CodecError(f"{name}: expected an array of {self.length} floats")
        for i, v in enumerate(raw):
            if not isinstance(v, float):
                raise CodecError(f"{name}[{i}]: expected float, got {_type_name(v)}")
        return tuple(raw)


@dataclass(frozen=True, slots=True, kw_only=True)
class IntTupleField:
    """A fixed-length tuple of ints in ``[lo, hi]``."""

    length: int
    lo: int = INT64_MIN
    hi: int = INT64_MAX

    def check(self, value: object, *, name: str) -> tuple[int, ...]:
        if not isinstance(value, (tuple, list)) or len(value) != self.length:
            raise TypeError(f"{name}: expected a tuple of {self.length} ints, got {value!r}")
        item = IntField(lo=self.lo, hi=self.hi)
        return tuple(item.check(v, name=f"{name}[{i}]") for i, v in enumerate(value))

    def pack(self, value: tuple[int, ...]) -> object:
        return list(value)

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, list) or len(raw) != self.length:
            raise CodecError(f"{name}: expected an array of {self.length} ints")
        for i, v in enumerate(raw):
            if not _is_int(v):
                raise CodecError(f"{name}[{i}]: expected int, got {_type_name(v)}")
        return tuple(raw)


# --- arrays ------------------------------------------------------------------------


def _first_bad(mask: npt.NDArray[np.bool_]) -> tuple[int, ...]:
    flat = int(np.flatnonzero(mask)[0])
    return tuple(int(i) for i in np.unravel_index(flat, mask.shape))


_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrayField:
    """An ndarray of one dtype and rank, with optional value checks.

    Float arrays are finite unless ``allow_pos_inf`` (+inf allowed, NaN and
    -inf never); ``lo``/``hi`` bound every element (inclusive). The array
    kept in the message is a read-only, C-contiguous, little-endian array of
    exactly ``dtype``: a writable input is copied so the frozen message stays
    frozen.
    """

    dtype: str  # numpy dtype string on the wire: "<f4", "<f8", "<i2", "|u1"
    ndim: int
    allow_pos_inf: bool = False
    lo: float | None = None
    hi: float | None = None

    def check(self, value: object, *, name: str) -> npt.NDArray[Any]:
        if not isinstance(value, np.ndarray):
            raise TypeError(f"{name}: expected numpy.ndarray, got {_type_name(value)}")
        want = np.dtype(self.dtype)
        if value.dtype != want:
            # Accept the same kind of number (float64 for float32, int64 for
            # int16, ...); refuse bools and kind changes, which hide bugs.
            kinds = {"f": "fiu", "i": "iu", "u": "u"}[want.kind]
            if value.dtype.kind not in kinds:
                raise TypeError(f"{name}: dtype {value.dtype} cannot be taken as {want}")
            if want.kind in "iu" and value.size:
                info = np.iinfo(want)
                if value.min() < info.min or value.max() > info.max:
                    raise ValueError(f"{name}: values outside the {want} range")
        if value.ndim != self.ndim:
            raise ValueError(f"{name}: expected {self.ndim} dimensions, got shape {value.shape}")
        if value.flags.writeable or value.dtype != want or not value.flags.c_contiguous:
            arr = np.array(value, dtype=want, order="C", copy=True)
            arr.flags.writeable = False
        else:
            arr = value
        if want.kind == "f" and arr.size:
            nan = np.isnan(arr)
            if nan.any():
                raise ValueError(f"{name}: NaN at index {_first_bad(nan)}")
            bad_inf = np.isneginf(arr) if self.allow_pos_inf else np.isinf(arr)
            if bad_inf.any():
                raise ValueError(f"{name}: infinite value at index {_first_bad(bad_inf)}")
        if self.lo is not None and arr.size:
            low = arr < self.lo
            if low.any():
                raise ValueError(f"{name}: value below {self.lo} at index {_first_bad(low)}")
        if self.hi is not None and arr.size:
            high = arr > self.hi
            if high.any():
                raise ValueError(f"{name}: value above {self.hi} at index {_first_bad(high)}")
        return arr

    def pack(self, value: npt.NDArray[Any]) -> object:
        return {"dtype": self.dtype, "shape": list(value.shape), "data": value.tobytes()}

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, dict):
            raise CodecError(f"{name}: expected an array map, got {_type_name(raw)}")
        keys = set(raw)
        if keys != _ARRAY_KEYS:
            missing = sorted(_ARRAY_KEYS - keys)
            extra = sorted(str(k) for k in keys - _ARRAY_KEYS)
            raise CodecError(f"{name}: array map keys wrong (missing {missing}, extra {extra})")
        dtype, shape, data = raw["dtype"], raw["shape"], raw["data"]
        if dtype != self.dtype:
            raise CodecError(f"{name}: dtype {dtype!r}, expected {self.dtype!r}")
        if not isinstance(shape, list) or len(shape) != self.ndim:
            raise CodecError(f"{name}: shape must be an array of {self.ndim} ints, got {shape!r}")
        for s in shape:
            if not _is_int(s) or not 0 <= s <= _MAX_AXIS:
                raise CodecError(f"{name}: shape entry {s!r} not an int in [0, {_MAX_AXIS}]")
        if not isinstance(data, bytes):
            raise CodecError(f"{name}: data must be bin, got {_type_name(data)}")
        want = np.dtype(self.dtype)
        count = math.prod(shape)
        if count * want.itemsize != len(data):
            raise CodecError(
                f"{name}: {len(data)} data bytes do not hold shape {shape} of {self.dtype}"
            )
        # Zero-copy and read-only: the array views the unpacked bin object.
        return np.frombuffer(data, dtype=want, count=count).reshape(shape)


@dataclass(frozen=True, slots=True, kw_only=True)
class OptionalArrayField:
    """An :class:`ArrayField` or None (msgpack nil)."""

    inner: ArrayField

    def check(self, value: object, *, name: str) -> npt.NDArray[Any] | None:
        return None if value is None else self.inner.check(value, name=name)

    def pack(self, value: npt.NDArray[Any] | None) -> object:
        return None if value is None else self.inner.pack(value)

    def unpack(self, raw: object, *, name: str) -> object:
        return None if raw is None else self.inner.unpack(raw, name=name)


# --- nested structs ----------------------------------------------------------------

_GEOMETRY_KEYS = frozenset({"size_cells", "cell_size_m", "step_s", "max_velocity_cells_per_step"})
# Bounds a geometry that the size limit alone would let through as a header.
MAX_GRID_SIDE_CELLS = 4096


@dataclass(frozen=True, slots=True, kw_only=True)
class GeometryField:
    """A :class:`shared.geometry.GridGeometry`, sent as a map of its four fields."""

    def check(self, value: object, *, name: str) -> GridGeometry:
        if not isinstance(value, GridGeometry):
            raise TypeError(f"{name}: expected GridGeometry, got {_type_name(value)}")
        side = IntTupleField(length=2, lo=3, hi=MAX_GRID_SIDE_CELLS)
        side.check(value.size_cells, name=f"{name}.size_cells")
        IntField(lo=0, hi=MAX_GRID_SIDE_CELLS).check(
            value.max_velocity_cells_per_step, name=f"{name}.max_velocity_cells_per_step"
        )
        FloatField().check(value.cell_size_m, name=f"{name}.cell_size_m")
        FloatField().check(value.step_s, name=f"{name}.step_s")
        return value

    def pack(self, value: GridGeometry) -> object:
        return {
            "size_cells": list(value.size_cells),
            "cell_size_m": float(value.cell_size_m),
            "step_s": float(value.step_s),
            "max_velocity_cells_per_step": value.max_velocity_cells_per_step,
        }

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, dict):
            raise CodecError(f"{name}: expected a map, got {_type_name(raw)}")
        keys = set(raw)
        if keys != _GEOMETRY_KEYS:
            missing = sorted(_GEOMETRY_KEYS - keys)
            extra = sorted(str(k) for k in keys - _GEOMETRY_KEYS)
            raise CodecError(f"{name}: keys wrong (missing {missing}, extra {extra})")
        size = IntTupleField(length=2).unpack(raw["size_cells"], name=f"{name}.size_cells")
        cell = FloatField().unpack(raw["cell_size_m"], name=f"{name}.cell_size_m")
        step = FloatField().unpack(raw["step_s"], name=f"{name}.step_s")
        v = IntField().unpack(
            raw["max_velocity_cells_per_step"], name=f"{name}.max_velocity_cells_per_step"
        )
        assert isinstance(size, tuple) and isinstance(cell, float)
        assert isinstance(step, float) and isinstance(v, int)
        if not all(3 <= s <= MAX_GRID_SIDE_CELLS for s in size):
            raise CodecError(f"{name}.size_cells: {size} outside [3, {MAX_GRID_SIDE_CELLS}]")
        try:
            return GridGeometry(
                size_cells=(size[0], size[1]),
                cell_size_m=cell,
                step_s=step,
                max_velocity_cells_per_step=v,
            )
        except ValueError as exc:
            raise CodecError(f"{name}: {exc}") from None


# --- msgpack framing -----------------------------------------------------------------


def pack_map(body: Mapping[str, object]) -> bytes:
    """msgpack bytes of a str-keyed map (bin type on, so bytes stay bytes)."""
    packed = msgpack.packb(body, use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


def unpack_map(payload: object, *, max_bytes: int, what: str) -> dict[str, object]:
    """Unpack ``payload`` into a str-keyed map, refusing anything else.

    The size is checked before unpacking so an oversized payload costs no
    allocation. Raises :class:`CodecError` only.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"{what}: payload must be bytes, got {_type_name(payload)}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > max_bytes:
        raise CodecError(f"{what}: payload of {size} bytes over the {max_bytes}-byte limit")
    try:
        body = msgpack.unpackb(
            payload,
            raw=False,  # str fields must be valid UTF-8
            use_list=True,
            strict_map_key=True,  # map keys must be str or bytes
            # No message nests more than a few short arrays and small maps, and
            # none uses ext types: tight limits keep a hostile payload from
            # making millions of Python objects out of a few megabytes.
            max_array_len=_MAX_WIRE_ARRAY_LEN,
            max_map_len=_MAX_WIRE_MAP_LEN,
            max_ext_len=0,
        )
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        # ValueError covers ExtraData, FormatError, StackError and bad UTF-8.
        raise CodecError(f"{what}: not a valid msgpack payload ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise CodecError(f"{what}: payload must be a msgpack map, got {_type_name(body)}")
    for key in body:
        if not isinstance(key, str):
            raise CodecError(f"{what}: map key {key!r} is not a str")
    return body
