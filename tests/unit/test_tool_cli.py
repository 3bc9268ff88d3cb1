"""The tools' shared plumbing (``shared/tool_cli.py``), their exit statuses and the one text
table printer (``shared/text_table.py``)."""

from __future__ import annotations

import argparse
import threading

import pytest

from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.text_table import table_lines
from shared.tool_cli import (
    ToolError,
    interruptible,
    key_aliases,
    keys_from_args,
    resolve_key,
    tool_command,
)


def test_exit_statuses() -> None:
    assert (EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT) == (0, 1, 2)


def test_a_tool_error_is_printed_and_becomes_its_exit_status(
    capsys: pytest.CaptureFixture[str],
) -> None:
    @tool_command
    def fails(args: argparse.Namespace) -> int:
        raise ToolError(f"no {args.what}", exit_code=EXIT_BAD_INPUT)

    assert fails(argparse.Namespace(what="router")) == EXIT_BAD_INPUT
    assert capsys.readouterr().err == "pvonav: no router\n"
    assert ToolError("x").exit_code == EXIT_FAILED


def test_keys_come_as_short_names_relative_or_full_and_bad_ones_exit_2() -> None:
    keys = Keys(prefix="p", robot="r2")
    assert resolve_key(keys, " scan ") == keys.scan
    assert resolve_key(keys, "sensor/scan") == resolve_key(keys, keys.scan) == keys.scan
    assert resolve_key(keys, "stats/*") == keys.stats_all
    assert all(resolve_key(keys, name) == key for name, key in key_aliases(keys).items())
    with pytest.raises(ToolError, match="bad key") as refused:
        resolve_key(keys, "sensor/$x")
    assert refused.value.exit_code == EXIT_BAD_INPUT
    with pytest.raises(ToolError) as refused:
        keys_from_args(argparse.Namespace(prefix="pvonav", robot="a/b"))
    assert refused.value.exit_code == EXIT_BAD_INPUT


def test_interruptible_off_the_main_thread_gives_the_event_without_signals() -> None:
    given = threading.Event()
    seen: list[threading.Event] = []

    def body() -> None:
        with interruptible(given) as stop:
            seen.append(stop)

    thread = threading.Thread(target=body)
    thread.start()
    thread.join(timeout=5)
    assert seen == [given]


def test_table_aligns_left_then_right_without_trailing_spaces() -> None:
    lines = table_lines(["key", "n", "rate"], [["scan", "10", "5.0"], ["odom", "2", "12.5"]])
    assert lines == ["  key    n  rate", "  scan  10   5.0", "  odom   2  12.5"]
    lines = table_lines(["a", "b"], [["x", ""]], left=2, indent="", rule=True)
    assert lines == ["a  b", "-  -", "x"]
    assert table_lines(["only"], []) == ["  only"]
    with pytest.raises(ValueError, match="2 cells under 1"):
        table_lines(["one"], [["a", "b"]])
