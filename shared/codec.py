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
never lists, never pickle. Three compact forms, each lossless, serve the grid:
probabilities as uint16 multiples of ``2**-15`` when they are such
(:class:`UnitArrayField`), ints in the narrowest dtype that holds them
(:class:`NarrowIntArrayField`), and per-cell code vectors as the cells that
differ from a fill value when that is much smaller than the dense array
(:class:`SparseCellArrayField`).

One module: the field kinds are one small type system. They share the wire-type
rules, the size limits and the array map, and a rule added to one kind (a
dtype, a limit) is checked against the others here.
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
    "UNIT_CODE_ONE",
    "UNIT_CODE_STEP",
    "ArrayField",
    "BoolField",
    "CodecError",
    "Field",
    "FloatField",
    "FloatTupleField",
    "GeometryField",
    "IntField",
    "IntTupleField",
    "NarrowIntArrayField",
    "OptionalArrayField",
    "OptionalFloatField",
    "SparseCellArrayField",
    "StrField",
    "UnitArrayField",
    "pack_map",
    "scatter_columns",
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


# --- compact array forms ------------------------------------------------------------
#
# Each keeps its value exactly: a message decodes to what it was built from. What
# may be lost (rounding, dropping) is the producer's to do before building it.

UNIT_CODE_ONE = 1 << 15
"""A :class:`UnitArrayField` value ``c * UNIT_CODE_STEP`` travels as the uint16 ``c``."""
UNIT_CODE_STEP = 1.0 / UNIT_CODE_ONE


@dataclass(frozen=True, slots=True, kw_only=True)
class UnitArrayField:
    """A float32 array of values in ``[0, 1]`` (probabilities).

    On the wire an array map of dtype ``"<u2"`` holding ``value / UNIT_CODE_STEP``
    when every value is a multiple of ``UNIT_CODE_STEP = 2**-15`` (exact in
    float32; 0, 0.5 and 1 are), otherwise of dtype ``"<f4"``: either way the
    values come back bit for bit. Decoding takes either form.
    """

    ndim: int

    def _inner(self, dtype: str) -> ArrayField:
        return ArrayField(dtype=dtype, ndim=self.ndim, lo=0.0, hi=1.0)

    def check(self, value: object, *, name: str) -> npt.NDArray[Any]:
        return self._inner("<f4").check(value, name=name)

    def pack(self, value: npt.NDArray[np.float32]) -> object:
        scaled = value * np.float32(UNIT_CODE_ONE)  # exact: a power of two
        if np.array_equal(scaled, np.rint(scaled)):
            return self._inner("<u2").pack(scaled.astype("<u2"))
        return self._inner("<f4").pack(value)

    def unpack(self, raw: object, *, name: str) -> object:
        if isinstance(raw, dict) and raw.get("dtype") == "<u2":
            codes = self._inner("<u2").unpack(raw, name=name)
            assert isinstance(codes, np.ndarray)
            # Exact; a code above UNIT_CODE_ONE becomes a value above 1, which check refuses.
            values = codes.astype(np.float32) * np.float32(UNIT_CODE_STEP)
            values.flags.writeable = False  # fresh: check need not copy it
            return values
        return self._inner("<f4").unpack(raw, name=name)


@dataclass(frozen=True, slots=True, kw_only=True)
class NarrowIntArrayField:
    """An int array held as ``dtype``, sent as the first of ``wire_dtypes`` that holds it.

    ``wire_dtypes`` go narrowest first and end with ``dtype``; decoding takes any
    of them and widens to ``dtype``.
    """

    dtype: str
    ndim: int
    wire_dtypes: tuple[str, ...]

    def check(self, value: object, *, name: str) -> npt.NDArray[Any]:
        return ArrayField(dtype=self.dtype, ndim=self.ndim).check(value, name=name)

    def pack(self, value: npt.NDArray[np.integer[Any]]) -> object:
        lo, hi = (int(value.min()), int(value.max())) if value.size else (0, 0)
        for wire in self.wire_dtypes:
            info = np.iinfo(np.dtype(wire))
            if info.min <= lo and hi <= info.max:
                return ArrayField(dtype=wire, ndim=self.ndim).pack(value.astype(wire))
        raise CodecError(f"values in [{lo}, {hi}] fit none of {self.wire_dtypes}")

    def unpack(self, raw: object, *, name: str) -> object:
        dtype = raw.get("dtype") if isinstance(raw, dict) else None
        if isinstance(raw, dict) and dtype not in self.wire_dtypes:
            raise CodecError(f"{name}: dtype {dtype!r}, expected one of {list(self.wire_dtypes)}")
        wire = dtype if isinstance(dtype, str) else self.dtype
        return ArrayField(dtype=wire, ndim=self.ndim).unpack(raw, name=name)


def scatter_columns(
    values: npt.NDArray[Any], cells: npt.NDArray[np.integer[Any]], *, num_columns: int, fill: Any
) -> npt.NDArray[Any]:
    """``[R, num_columns]`` array of ``fill`` whose column ``cells[j]`` is ``values[:, j]``.

    Args:
        values: ``(ndarray[R, M])``.
        cells: ``(ndarray[M], int)`` distinct, each in ``[0, num_columns)``.
    """
    rows, m = values.shape
    if m > 0.4 * num_columns:
        # One gather through a column map: cost by the output, whatever M.
        extended = np.empty((rows, m + 1), dtype=values.dtype)  # [R, M + 1]
        extended[:, :m] = values
        extended[:, m] = fill
        source = np.full(num_columns, m, dtype=np.intp)  # [C]
        source[cells] = np.arange(m)
        return np.take(extended, source, axis=1)
    # Row by row: numpy's two-dimensional fancy assignment is several times slower.
    out = np.full((rows, num_columns), fill, dtype=values.dtype)
    index = cells.astype(np.intp)
    for row in range(rows):
        out[row, index] = values[row]
    return out


_SPARSE_KEYS = frozenset({"shape", "cells", "codes"})
_CELL_INDEX_DTYPES = ("<u2", "<u4")
_DENSE_CODES = ArrayField(dtype="|u1", ndim=3)


@dataclass(frozen=True, slots=True, kw_only=True)
class SparseCellArrayField:
    """A uint8 array ``[N, X, Y]``: one vector of ``N`` codes per cell, often most all ``fill``.

    Two wire forms, told apart by their keys, both decoding to the same array:

    * dense: the array map of an :class:`ArrayField` of dtype ``"|u1"``, rank 3
      (zero-copy to decode);
    * sparse: a map ``{"shape": [N, X, Y], "cells": <array [M] of "<u2" (when
      X * Y <= 2**16) or "<u4">, "codes": <array [N, M] of "|u1">}``: the flat
      indices ``ix * Y + iy``, strictly increasing, of the cells whose vector
      is not all ``fill``, and those vectors (``codes[:, j]`` is cell
      ``cells[j]``'s, the array's own layout); every other cell decodes to all
      ``fill``.

    :meth:`pack` sends the sparse form when it takes at most ``max_sparse_share``
    of the dense form's bytes (``M * (N + index bytes) <= max_sparse_share * N * X * Y``),
    else the dense one: sparse saves bytes (copies, hashing, the network) but
    costs a gather to encode and a scatter to decode, which only a large saving
    repays. The array may have at most ``max_elements`` elements (a few sparse
    bytes must not make gigabytes); ``pack`` refuses a larger one as the
    receiver would.
    """

    fill: int
    max_elements: int
    max_sparse_share: float

    def check(self, value: object, *, name: str) -> npt.NDArray[Any]:
        return _DENSE_CODES.check(value, name=name)

    def _refuse_size(self, value: npt.NDArray[np.uint8]) -> None:
        if value.size > self.max_elements:
            n, x, y = value.shape
            raise CodecError(
                f"{n} x {x} x {y} codes over the {self.max_elements}-element limit of the receiver"
            )

    def _sent(self, value: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """``[X * Y]`` whether each cell's vector is not all ``fill``."""
        n, x, y = value.shape
        if n == 0:  # an empty vector is all fill
            return np.zeros(x * y, dtype=bool)
        sent: npt.NDArray[np.bool_] = value.reshape(n, x * y).min(axis=0) != self.fill
        return sent

    def pack(self, value: npt.NDArray[np.uint8]) -> object:
        self._refuse_size(value)
        n, x, y = value.shape
        sent = self._sent(value)
        index_bytes = 2 if x * y <= 1 << 16 else 4
        if np.count_nonzero(sent) * (n + index_bytes) <= self.max_sparse_share * value.size:
            return self._pack_sparse(value, np.flatnonzero(sent))
        return _DENSE_CODES.pack(value)

    def pack_dense(self, value: npt.NDArray[np.uint8]) -> object:
        """The dense form, whatever the array (tests; :meth:`pack` chooses)."""
        self._refuse_size(value)
        return _DENSE_CODES.pack(value)

    def pack_sparse(self, value: npt.NDArray[np.uint8]) -> object:
        """The sparse form, whatever the array (tests; :meth:`pack` chooses)."""
        self._refuse_size(value)
        return self._pack_sparse(value, np.flatnonzero(self._sent(value)))

    def _pack_sparse(self, value: npt.NDArray[np.uint8], cells: npt.NDArray[np.intp]) -> object:
        n, x, y = value.shape
        index_dtype = _CELL_INDEX_DTYPES[0] if x * y <= 1 << 16 else _CELL_INDEX_DTYPES[1]
        codes = np.take(value.reshape(n, x * y), cells, axis=1)  # [N, M]
        return {
            "shape": [n, x, y],
            "cells": ArrayField(dtype=index_dtype, ndim=1).pack(cells.astype(index_dtype)),
            "codes": ArrayField(dtype="|u1", ndim=2).pack(codes),
        }

    def unpack(self, raw: object, *, name: str) -> object:
        if not isinstance(raw, dict):
            raise CodecError(
                f"{name}: expected an array map or a sparse one, got {_type_name(raw)}"
            )
        keys = set(raw)
        if keys == _ARRAY_KEYS:
            dense = _DENSE_CODES.unpack(raw, name=name)
            assert isinstance(dense, np.ndarray)
            if dense.size > self.max_elements:
                limit = self.max_elements
                raise CodecError(
                    f"{name}: shape {list(dense.shape)} is over the {limit}-element limit"
                )
            return dense
        if keys != _SPARSE_KEYS:
            # Name the form it comes nearer to: sparse if it has a key of its own.
            form, want = (
                ("sparse", _SPARSE_KEYS) if keys & {"cells", "codes"} else ("array", _ARRAY_KEYS)
            )
            missing = sorted(want - keys)
            extra = sorted(str(k) for k in keys - want)
            raise CodecError(
                f"{name}: {form} map keys wrong (missing {missing}, extra {extra}); expected "
                f"{sorted(_ARRAY_KEYS)} (dense) or {sorted(_SPARSE_KEYS)} (sparse)"
            )
        return self._unpack_sparse(raw, name=name)

    def _unpack_sparse(self, raw: dict[Any, Any], *, name: str) -> npt.NDArray[np.uint8]:
        shape = raw["shape"]
        if not isinstance(shape, list) or len(shape) != 3:
            raise CodecError(f"{name}.shape: expected an array of 3 ints, got {shape!r}")
        for s in shape:
            if not _is_int(s) or not 0 <= s <= _MAX_AXIS:
                raise CodecError(f"{name}.shape: entry {s!r} not an int in [0, {_MAX_AXIS}]")
        n, x, y = shape
        if n * x * y > self.max_elements:
            raise CodecError(f"{name}.shape: {shape} is over the {self.max_elements}-element limit")
        cells_raw = raw["cells"]
        dtype = cells_raw.get("dtype") if isinstance(cells_raw, dict) else None
        if isinstance(cells_raw, dict) and dtype not in _CELL_INDEX_DTYPES:
            raise CodecError(
                f"{name}.cells: dtype {dtype!r}, expected one of {list(_CELL_INDEX_DTYPES)}"
            )
        wire = dtype if isinstance(dtype, str) else _CELL_INDEX_DTYPES[1]
        cells = ArrayField(dtype=wire, ndim=1).unpack(cells_raw, name=f"{name}.cells")
        codes = ArrayField(dtype="|u1", ndim=2).unpack(raw["codes"], name=f"{name}.codes")
        assert isinstance(cells, np.ndarray) and isinstance(codes, np.ndarray)
        m = cells.shape[0]
        if codes.shape != (n, m):
            raise CodecError(
                f"{name}.codes: shape {list(codes.shape)}, expected [{n}, {m}] "
                f"({n} codes for each of the {m} cells listed)"
            )
        if m:
            index = cells.astype(np.int64)
            if m > 1 and not (np.diff(index) > 0).all():
                raise CodecError(f"{name}.cells: flat cell indices not strictly increasing")
            if index[-1] >= x * y:
                raise CodecError(
                    f"{name}.cells: cell index {int(index[-1])} out of range for {x} x {y} cells"
                )
        dense = scatter_columns(codes, cells, num_columns=x * y, fill=self.fill)  # [N, XY]
        dense.flags.writeable = False  # fresh: check need not copy it
        return dense.reshape(n, x, y)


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
