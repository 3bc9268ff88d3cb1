"""Loading a service's frozen config dataclass from TOML: the one path every service uses.

Code defaults live in the dataclass, range checks in its ``__post_init__``;
a TOML file under ``deploy/`` sets what differs; CLI flags override last. A
bad file is refused at start-up with the file, the field and what is allowed.
Types are checked against the dataclass's annotations before the dataclass
sees a value (:func:`shared.toml_check.annotation_problem`: ``float``, ``int``,
``bool``, ``str``, ``Literal``, fixed and variadic ``tuple``): TOML's ``true``
is not a number of seconds, ``1`` is not a flag::

    supervisor.toml: proposal_timeout_s = true: must be a number, got a boolean
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from shared.toml_check import annotation_problem, coerce, format_value

__all__ = ["ConfigError", "config_from_mapping", "load_config_file", "toml_text"]

_T = TypeVar("_T")


class ConfigError(ValueError):
    """A configuration refused at start-up; the message names the file and the field."""


def config_from_mapping(cls: type[_T], data: Mapping[str, Any], *, source: str) -> _T:
    """Build ``cls`` from a mapping, refusing unknown keys and values of the wrong type;
    errors name ``source``, the field, the value and what it must be."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            f"{source}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}"
        )
    hints = typing.get_type_hints(cls)
    values: dict[str, object] = {}
    for name, value in data.items():
        annotation = hints.get(name, object)
        problem = annotation_problem(value, annotation)
        if problem is not None:
            raise ConfigError(f"{source}: {name} = {format_value(value)}: {problem}")
        values[name] = coerce(value, annotation)
    try:
        return cls(**values)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{source}: {error}") from error


def load_config_file(
    cls: type[_T], path: Path | None, *, overrides: Mapping[str, Any] | None = None
) -> _T:
    """``cls`` from the defaults, then the TOML file (if any), then ``overrides``."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        try:
            with path.open("rb") as f:
                data.update(tomllib.load(f))
        except OSError as error:
            raise ConfigError(f"{path}: cannot read: {error.strerror}") from error
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"{path}: not valid TOML: {error}") from error
    if overrides:
        data.update({k: v for k, v in overrides.items() if v is not None})
        source += " (with command-line overrides)"
    return config_from_mapping(cls, data, source=source)


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)  # floats: 0.2, 1e-05, inf are all TOML
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string for what scenarios hold
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def toml_text(data: Mapping[str, object]) -> str:
    """TOML for a table of scalars, arrays, sub-tables and arrays of tables.

    Enough for :func:`shared.scenario.scenario_to_dict` and the flat service
    configs; ``tomllib.loads`` of the text gives ``data`` back.
    """
    lines: list[str] = []
    tables: list[tuple[str, Mapping[str, object]]] = []
    arrays: list[tuple[str, Sequence[Mapping[str, object]]]] = []
    for key, value in data.items():
        if isinstance(value, Mapping):
            tables.append((key, value))
        elif isinstance(value, list) and value and all(isinstance(v, Mapping) for v in value):
            arrays.append((key, value))
        elif isinstance(value, list) and not value:
            continue  # an empty array of tables is the same as none
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, table in tables:
        lines += ["", f"[{key}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    for key, items in arrays:
        for item in items:
            lines += ["", f"[[{key}]]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in item.items()]
    return "\n".join(lines) + "\n"
