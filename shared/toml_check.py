"""Checking what a TOML file holds: the one reader behind scenarios, stack files and configs.

A file is read table by table; every problem is collected (:class:`Problems`),
not only the first, one line each naming the file, the dotted field, the value
as TOML writes it and what is allowed::

    crossroad.toml: robot.radius_m = -1.0: must be > 0

:class:`Table` reads one table with typed readers (numbers in a range, integers,
strings, choices, booleans, arrays, sub-tables and arrays of tables), remembers
the keys read and reports the others as unknown. :func:`annotation_problem`
checks a value against a dataclass field's annotation (``float``, ``int``,
``bool``, ``str``, ``Literal``, fixed and variadic ``tuple``, unions), as a
service config declares its fields; :func:`coerce` then gives the value the
annotation's Python form.

Values are named by their TOML kind (:func:`kind`: ``a boolean``, ``an integer``,
``a float``, ``a string``, ``a table``, ``an array``): TOML's ``true`` is not a
number of seconds, and ``1`` is not a flag.

One module past 500 lines for one job: the typed readers of :class:`Table` are most
of it, and splitting them from the naming and the problem lines they share would
give two modules that cannot be read apart.
"""

from __future__ import annotations

import datetime
import json
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Final, cast

__all__ = [
    "UNSET",
    "Problems",
    "Table",
    "Unset",
    "annotation_problem",
    "coerce",
    "describe",
    "format_value",
    "in_range",
    "kind",
    "range_text",
]


class Unset:
    """Marks a value that is absent, or a field that is required (no default)."""


UNSET: Final = Unset()

_BARE_KEY: Final = re.compile(r"[A-Za-z0-9_-]+")
# The scalar annotations, as a TOML file's author would call them: one, and several.
_SCALARS: Final[tuple[tuple[type, str, str], ...]] = (
    (bool, "a boolean", "booleans"),
    (int, "an integer", "integers"),
    (float, "a number", "numbers"),
    (str, "a string", "strings"),
)


# --- naming values and annotations ------------------------------------------------------------


def format_value(value: object) -> str:
    """``value`` as TOML writes it, on one line, for messages (tables inline)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, Mapping):
        items = (f"{_toml_key(str(k))} = {format_value(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, datetime.date | datetime.time):
        return value.isoformat()
    return repr(value)  # numbers: 0.2, 1e-05, inf and nan are all TOML


def _toml_string(text: str) -> str:
    # JSON's escapes are TOML basic-string escapes: a quote, a backslash or a newline in
    # the value cannot end the string or the message's line.
    return json.dumps(text, ensure_ascii=False)


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def kind(value: object) -> str:
    """What a TOML value is, with its article: ``a boolean``, ``an integer``, ``a table`` ..."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return "an array"
    if isinstance(value, datetime.datetime):
        return "a date-time"
    if isinstance(value, datetime.date):
        return "a date"
    if isinstance(value, datetime.time):
        return "a time"
    return type(value).__name__


def _union_members(annotation: object) -> tuple[object, ...] | None:
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return typing.get_args(annotation)
    return None


def _tuple_items(annotation: object, length: int) -> list[object] | None:
    """The item annotations of a ``tuple`` annotation for ``length`` items (a variadic one
    repeats its item), or None where ``annotation`` is no tuple."""
    if typing.get_origin(annotation) is not tuple:
        return None
    args = typing.get_args(annotation)
    if len(args) == 2 and args[1] is Ellipsis:
        return [args[0]] * length
    return list(args)


def describe(annotation: object) -> str:
    """What a field annotated ``annotation`` takes, in a TOML file's words: ``a number``,
    ``one of "lockstep", "realtime"``, ``an array of strings``, ``an array of 2 numbers``."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return "one of " + ", ".join(format_value(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            plural = _plural(args[0])
            return f"an array of {plural}" if plural else f"an array, each {describe(args[0])}"
        if not args:
            return "an empty array"
        plural = _plural(args[0])
        if plural and all(a is args[0] for a in args):
            return f"an array of {len(args)} {plural}"
        return f"an array of {len(args)}: [" + ", ".join(describe(a) for a in args) + "]"
    members = _union_members(annotation)
    if members is not None:  # TOML has no null: a None member is a value only code gives
        return " or ".join(describe(a) for a in members if a is not type(None))
    for scalar, one, _ in _SCALARS:
        if annotation is scalar:
            return one
    if isinstance(annotation, type):
        return f"a {annotation.__name__}"
    return str(annotation)


def _plural(annotation: object) -> str | None:
    for scalar, _, several in _SCALARS:
        if annotation is scalar:
            return several
    return None


# --- checking a value against an annotation ---------------------------------------------------


def annotation_problem(value: object, annotation: object) -> str | None:
    """Why ``value`` (as TOML gives it) cannot be a field annotated ``annotation``, or None.

    The text is what follows ``<field> = <value>: `` in a message, such as ``must be a
    number, got a boolean`` or ``must be an array of 2 numbers, got 1``. Classes,
    ``Literal``, ``tuple`` and unions are checked; another annotation (``dict[str,
    float]``) is left to the dataclass's ``__post_init__``.
    """
    got = _mismatch(value, annotation, index="")
    if got is None:
        return None
    wanted = f"must be {describe(annotation)}"
    return f"{wanted}, got {got}" if got else wanted


def _mismatch(value: object, annotation: object, *, index: str) -> str | None:
    """None where ``value`` fits; else what it is instead (the text after "got"), with
    where in an array (``index``, as ``[1][0]``); "" where the message needs none."""
    at = f" at {index}" if index else ""
    if typing.get_origin(annotation) is typing.Literal:
        args = typing.get_args(annotation)
        if any(value == a and type(value) is type(a) for a in args):
            return None
        return f"{format_value(value)}{at}" if index else ""  # the value is in the message
    if typing.get_origin(annotation) is tuple:
        if not isinstance(value, list | tuple):
            return kind(value) + at
        items = cast(list[object], _tuple_items(annotation, len(value)))
        if len(items) != len(value):
            return f"an array of {len(value)}{at}" if index else str(len(value))
        for i, (item, item_annotation) in enumerate(zip(value, items, strict=True)):
            got = _mismatch(item, item_annotation, index=f"{index}[{i}]")
            if got is not None:
                return got
        return None
    members = _union_members(annotation)
    if members is not None:
        if any(_mismatch(value, a, index=index) is None for a in members):
            return None
        return kind(value) + at
    if annotation is float:  # bool is an int in Python: `true` is not 1 second
        ok = isinstance(value, int | float) and not isinstance(value, bool)
    elif annotation is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(annotation, type):
        ok = isinstance(value, annotation)
    else:
        ok = True
    return None if ok else kind(value) + at


def coerce(value: object, annotation: object) -> object:
    """A value that fits ``annotation`` in the annotation's Python form: arrays as tuples
    (frozen dataclasses hold tuples), an integer where a float is declared as that float
    (TOML's ``1`` for ``1.0``)."""
    if isinstance(value, list | tuple):
        items = _tuple_items(annotation, len(value))
        if items is None or len(items) != len(value):
            items = [object] * len(value)
        return tuple(coerce(v, a) for v, a in zip(value, items, strict=True))
    members = _union_members(annotation)
    if members is not None:
        for member in members:
            if _mismatch(value, member, index="") is None:
                return coerce(value, member)
        return value
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


# --- ranges -------------------------------------------------------------------------------------


def _bound(value: float) -> str:
    """A range bound as people write it: ``0`` rather than ``0.0``."""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(value)


def range_text(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> str:
    """What a range allows: ``"> 0"``, ``"in (0, 1)"``, ``"1"`` ..."""
    lo = gt if gt is not None else ge
    hi = lt if lt is not None else le
    if lo is not None and hi is not None:
        if lo == hi:
            return _bound(lo)
        left = "(" if gt is not None else "["
        right = ")" if lt is not None else "]"
        return f"in {left}{_bound(lo)}, {_bound(hi)}{right}"
    if gt is not None:
        return f"> {_bound(gt)}"
    if ge is not None:
        return f">= {_bound(ge)}"
    if lt is not None:
        return f"< {_bound(lt)}"
    if le is not None:
        return f"<= {_bound(le)}"
    return "finite"


def in_range(
    value: float,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> bool:
    return (
        (gt is None or value > gt)
        and (ge is None or value >= ge)
        and (lt is None or value < lt)
        and (le is None or value <= le)
    )


# --- collecting problems, reading tables --------------------------------------------------------


class Problems:
    """Every problem of one file, one line each.

    A line is ``<source>: <field> = <value>: <message>``, or ``<source>: <field>:
    <message>`` where no value is shown (a missing key, a relation between fields).
    """

    def __init__(self, source: str) -> None:
        self.source = source
        self.lines: list[str] = []

    def add(self, field: str, message: str, value: object = UNSET) -> None:
        if isinstance(value, Unset):
            self.lines.append(f"{self.source}: {field}: {message}")
        else:
            self.lines.append(f"{self.source}: {field} = {format_value(value)}: {message}")


class Table:
    """One TOML table being read: remembers the keys read, so the others are unknown.

    Each reader returns the value, its default when the key is absent, or None after
    reporting a problem; a reader without a default requires the key. ``path`` is the
    table's dotted field (``""`` for the document), the prefix of its keys' fields.
    """

    def __init__(self, data: Mapping[str, object], *, path: str, problems: Problems) -> None:
        self.data = data
        self.path = path
        self.problems = problems
        self._read: set[str] = set()

    def field(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str) -> object:
        """The value of ``key`` or None, without marking it read."""
        return self.data.get(key)

    def skip(self, *keys: str) -> None:
        """Mark keys as known without reading them (another problem makes them moot)."""
        self._read.update(keys)

    def only_with(
        self, shape: str | None, owners: Mapping[str, str], *, selector: str = "shape"
    ) -> None:
        """Refuse keys that belong to another shape than ``shape`` (``owners``: key -> shape);
        ``selector`` names the key that chooses (``shape``, a robot's ``kind``)."""
        for key, owner in owners.items():
            if not self.has(key):
                continue
            self.skip(key)
            if shape is not None and shape != owner:
                self.problems.add(
                    self.field(key), f'only allowed with {selector} = "{owner}"', self.raw(key)
                )

    def get(self, key: str, *, expected: str | None = None) -> object:
        """The value of ``key``, marked read, or :data:`UNSET` when absent. With
        ``expected`` (what it must hold), the key is required: a missing one is reported."""
        self._read.add(key)
        if key in self.data:
            return self.data[key]
        if expected is not None:
            self.problems.add(self.field(key), f"missing; expected {expected}")
        return UNSET

    def _required(self, key: str, default: object, expected: str) -> object:
        return self.get(key, expected=expected if isinstance(default, Unset) else None)

    def _number(
        self,
        value: object,
        field: str,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float | None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.problems.add(field, f"must be a number, got {kind(value)}", value)
            return None
        number = float(value)
        if not math.isfinite(number):
            self.problems.add(field, "must be finite", value)
            return None
        if not in_range(number, gt=gt, ge=ge, lt=lt, le=le):
            self.problems.add(field, "must be " + range_text(gt=gt, ge=ge, lt=lt, le=le), value)
            return None
        return number

    def number(
        self,
        key: str,
        *,
        default: float | Unset | None = UNSET,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float | None:
        """A finite float (integers accepted, booleans not), in the range given."""
        expected = "a number" + (
            "" if (gt, ge, lt, le) == (None,) * 4 else " " + range_text(gt=gt, ge=ge, lt=lt, le=le)
        )
        value = self._required(key, default, expected)
        if isinstance(value, Unset):
            return None if isinstance(default, Unset) else default
        return self._number(value, self.field(key), gt=gt, ge=ge, lt=lt, le=le)

    def integer(
        self,
        key: str,
        *,
        default: int | Unset | None = UNSET,
        ge: int | None = None,
        le: int | None = None,
    ) -> int | None:
        """An integer (not a boolean), in the range given."""
        expected = "an integer" + (
            "" if ge is None and le is None else " " + range_text(ge=ge, le=le)
        )
        value = self._required(key, default, expected)
        if isinstance(value, Unset):
            return None if isinstance(default, Unset) else default
        return self._integer(value, self.field(key), ge=ge, le=le)

    def _integer(
        self, value: object, field: str, *, ge: int | None = None, le: int | None = None
    ) -> int | None:
        if isinstance(value, bool) or not isinstance(value, int):
            self.problems.add(field, f"must be an integer, got {kind(value)}", value)
            return None
        if not in_range(value, ge=ge, le=le):
            self.problems.add(field, "must be " + range_text(ge=ge, le=le), value)
            return None
        return value

    def string(
        self, key: str, *, default: str | Unset | None = UNSET, nonempty: bool = True
    ) -> str | None:
        """A string; with ``nonempty``, one that is not blank."""
        value = self._required(key, default, "a string")
        if isinstance(value, Unset):
            return None if isinstance(default, Unset) else default
        if not isinstance(value, str):
            self.problems.add(self.field(key), f"must be a string, got {kind(value)}", value)
            return None
        if nonempty and not value.strip():
            self.problems.add(self.field(key), "must be a non-empty string", value)
            return None
        return value

    def choice(
        self, key: str, choices: Sequence[str], *, default: str | Unset | None = UNSET
    ) -> str | None:
        """One of the strings ``choices``."""
        allowed = "one of " + ", ".join(format_value(c) for c in choices)
        value = self._required(key, default, allowed)
        if isinstance(value, Unset):
            return None if isinstance(default, Unset) else default
        if not isinstance(value, str) or value not in choices:
            self.problems.add(self.field(key), f"must be {allowed}", value)
            return None
        return value

    def boolean(self, key: str, *, default: bool) -> bool | None:
        """An optional boolean (``true``/``false`` only, not 0/1)."""
        value = self.get(key)
        if isinstance(value, Unset):
            return default
        if not isinstance(value, bool):
            self.problems.add(self.field(key), f"must be a boolean, got {kind(value)}", value)
            return None
        return value

    def _array(
        self, value: object, field: str, *, length: int | None, what: str
    ) -> list[object] | None:
        if not isinstance(value, list | tuple):
            sized = what if length is None else f"{length} {what}"
            self.problems.add(field, f"must be an array of {sized}, got {kind(value)}", value)
            return None
        if length is not None and len(value) != length:
            self.problems.add(
                field, f"must be an array of {length} {what}, got {len(value)}", value
            )
            return None
        return list(value)

    def numbers(
        self,
        key: str,
        *,
        length: int | None,
        default: tuple[float, ...] | Unset = UNSET,
        gt: float | None = None,
        ge: float | None = None,
    ) -> tuple[float, ...] | None:
        """An array of numbers (of ``length`` when given), each checked against the range."""
        what = "numbers" if length is None else f"{length} numbers"
        value = self._required(key, default, f"an array of {what}")
        if isinstance(value, Unset):
            return None if isinstance(default, Unset) else default
        return self._numbers(value, self.field(key), length=length, gt=gt, ge=ge)

    def _numbers(
        self,
        value: object,
        field: str,
        *,
        length: int | None,
        gt: float | None = None,
        ge: float | None = None,
    ) -> tuple[float, ...] | None:
        items = self._array(value, field, length=length, what="numbers")
        if items is None:
            return None
        out = [self._number(v, f"{field}[{i}]", gt=gt, ge=ge) for i, v in enumerate(items)]
        if any(v is None for v in out):
            return None
        return tuple(cast(list[float], out))

    def vec2(
        self,
        key: str,
        *,
        default: tuple[float, float] | Unset = UNSET,
        gt: float | None = None,
        ge: float | None = None,
    ) -> tuple[float, float] | None:
        values = self.numbers(key, length=2, default=default, gt=gt, ge=ge)
        return None if values is None else (values[0], values[1])

    def int_pair(self, key: str, *, ge: int, le: int) -> tuple[int, int] | None:
        value = self.get(key, expected="an array of 2 integers")
        if isinstance(value, Unset):
            return None
        field = self.field(key)
        items = self._array(value, field, length=2, what="integers")
        if items is None:
            return None
        out = [self._integer(v, f"{field}[{i}]", ge=ge, le=le) for i, v in enumerate(items)]
        if out[0] is None or out[1] is None:
            return None
        return out[0], out[1]

    def points(self, key: str, *, min_count: int) -> tuple[tuple[float, float], ...] | None:
        """An array of ``[x, y]`` points, at least ``min_count`` of them."""
        value = self.get(key, expected="an array of [x, y] points")
        if isinstance(value, Unset):
            return None
        field = self.field(key)
        items = self._array(value, field, length=None, what="[x, y] points")
        if items is None:
            return None
        if len(items) < min_count:
            self.problems.add(field, f"must hold at least {min_count} [x, y] points", value)
            return None
        points = [self._numbers(v, f"{field}[{i}]", length=2) for i, v in enumerate(items)]
        if any(p is None for p in points):
            return None
        return tuple((p[0], p[1]) for p in cast(list[tuple[float, ...]], points))

    def table(self, key: str, *, required: bool = True) -> Table | None:
        """The sub-table ``[key]``, to be read and finished in turn."""
        expected = f"a [{self.field(key)}] table" if required else None
        value = self.get(key, expected=expected)
        if isinstance(value, Unset):
            return None
        if not isinstance(value, Mapping):
            self.problems.add(self.field(key), f"must be a table, got {kind(value)}", value)
            return None
        return Table(
            cast(Mapping[str, object], value), path=self.field(key), problems=self.problems
        )

    def tables(self, key: str) -> list[Table]:
        """An optional array of tables (``[[key]]``); absent means empty."""
        value = self.get(key)
        if isinstance(value, Unset):
            return []
        field = self.field(key)
        if not isinstance(value, list | tuple):
            self.problems.add(field, f"must be an array of tables, got {kind(value)}", value)
            return []
        out = []
        for i, item in enumerate(value):
            if isinstance(item, Mapping):
                mapping = cast(Mapping[str, object], item)
                out.append(Table(mapping, path=f"{field}[{i}]", problems=self.problems))
            else:
                self.problems.add(f"{field}[{i}]", f"must be a table, got {kind(item)}", item)
        return out

    def finish(self, *, known: Sequence[str] = ()) -> None:
        """Report every key that no reader asked for.

        ``known`` adds keys to the list shown as allowed (keys of another shape
        or motion that this table did not read).
        """
        allowed = ", ".join(sorted(self._read.union(known)))
        for key, value in self.data.items():
            if key not in self._read:
                self.problems.add(
                    self.field(key), f"unknown key; allowed keys here: {allowed}", value
                )
