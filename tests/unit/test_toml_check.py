from __future__ import annotations

import datetime
from typing import Literal

import pytest

from shared.toml_check import Problems, Table, annotation_problem, coerce, describe, format_value


@pytest.mark.parametrize(
    ("value", "text"),
    [
        (True, "true"),
        (0.2, "0.2"),
        (float("inf"), "inf"),
        ("plain", '"plain"'),
        ('a "quoted"\\ path', r'"a \"quoted\"\\ path"'),
        ("two\nlines", r'"two\nlines"'),  # one problem, one line
        ({"range_m": 3.0, "odd key": [1, "x"]}, '{range_m = 3.0, "odd key" = [1, "x"]}'),
        (datetime.date(2024, 5, 1), "2024-05-01"),
    ],
)
def test_values_are_shown_as_toml_writes_them(value: object, text: str) -> None:
    assert format_value(value) == text


@pytest.mark.parametrize(
    ("value", "annotation", "problem"),
    [
        (1, float, None),
        (True, float, "must be a number, got a boolean"),
        (1, bool, "must be a boolean, got an integer"),
        (2.0, int, "must be an integer, got a float"),
        ("cpu", str, None),
        ("fast", Literal["lockstep", "realtime"], 'must be one of "lockstep", "realtime"'),
        (1, Literal[True], "must be one of true"),
        ([1, 2.5], tuple[float, float], None),
        ((1, 2.5), tuple[float, float], None),
        ([1.0], tuple[float, float], "must be an array of 2 numbers, got 1"),
        ([1.0, True], tuple[float, float], "must be an array of 2 numbers, got a boolean at [1]"),
        (["a", 1], tuple[str, ...], "must be an array of strings, got an integer at [1]"),
        (
            ["a", "b"],
            tuple[str, int],
            "must be an array of 2: [a string, an integer], got a string at [1]",
        ),
        (
            ["x"],
            tuple[Literal["a", "b"], ...],
            'must be an array, each one of "a", "b", got "x" at [0]',
        ),
        ("a", tuple[str, ...], "must be an array of strings, got a string"),
        (
            [[1.0, 2.0], [1.0]],
            tuple[tuple[float, float], ...],
            "must be an array, each an array of 2 numbers, got an array of 1 at [1]",
        ),
        (3, str | None, "must be a string, got an integer"),
        (None, str | None, None),
        ({"a": 1}, dict[str, int], None),  # not checked here: the dataclass does
    ],
)
def test_annotation_problem(value: object, annotation: object, problem: str | None) -> None:
    assert annotation_problem(value, annotation) == problem


def test_describe_uses_the_words_of_a_toml_file() -> None:
    assert describe(tuple[float, float]) == "an array of 2 numbers"
    assert describe(tuple[str, ...]) == "an array of strings"
    assert describe(float | None) == "a number"


def test_coerce_gives_the_annotation_s_python_form() -> None:
    assert coerce([1, 2], tuple[float, float]) == (1.0, 2.0)
    assert isinstance(coerce(1, float), float)
    assert coerce(1, float | None) == 1.0 and isinstance(coerce(1, float | None), float)
    assert coerce(True, bool) is True
    assert coerce([[1, 2]], object) == ((1, 2),)


def test_a_table_reports_every_problem_and_unknown_keys() -> None:
    problems = Problems("f.toml")
    root = Table(
        {"rate_hz": -1, "mode": "x", "flag": 1, "extra": {"a": 1}, "sub": {"k": "v"}},
        path="",
        problems=problems,
    )
    assert root.number("rate_hz", gt=0) is None
    assert root.choice("mode", ("a", "b"), default=None) is None
    assert root.boolean("flag", default=False) is None
    assert root.string("name", default=None) is None  # optional and absent: no problem
    assert root.integer("count") is None  # required and absent
    sub = root.table("sub", required=False)
    assert sub is not None and sub.path == "sub"
    assert sub.string("k") == "v"
    sub.finish()
    root.finish()
    assert problems.lines == [
        "f.toml: rate_hz = -1: must be > 0",
        'f.toml: mode = "x": must be one of "a", "b"',
        "f.toml: flag = 1: must be a boolean, got an integer",
        "f.toml: count: missing; expected an integer",
        "f.toml: extra = {a = 1}: unknown key; allowed keys here: count, flag, mode, name, "
        "rate_hz, sub",
    ]
