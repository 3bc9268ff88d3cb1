"""``pvonav``: the command line.

Every sub-command lives in its own module, which adds its parser (``add_parser``) and runs it
(``cmd``); this one builds the top parser from them (:data:`SUBCOMMANDS`), dispatches, and
turns refused input and closed pipes into exit statuses.

Every sub-command explains its options with ``--help``. Exit status: 0 on
success, 2 when the input (scenario file, arguments) is refused, 141 when
standard output was closed before the command was done writing to it
(``pvonav echo scan | head -1``): quietly, as a program killed by SIGPIPE
exits in a shell (128 + 13), so ``set -o pipefail`` sees the same as for
``yes | head -1``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Final

from services.launcher import (
    bench_cmd,
    eval_cmd,
    figure4_cmd,
    keys_cmd,
    replay,
    report_cmd,
    run_cmd,
    up_cmd,
)
from services.launcher.tools import TOOL_COMMANDS, add_tool_parsers
from services.recorder import node as recorder
from services.viewer import node as viewer
from shared.exit_codes import EXIT_BAD_INPUT
from shared.logs import init_logging
from shared.map_server import MapError
from shared.scenario import ScenarioError

__all__ = ["SUBCOMMANDS", "build_parser", "main"]

EXIT_BROKEN_PIPE = 128 + 13  # 128 + SIGPIPE, what a shell reports for `yes | head -1`

if TYPE_CHECKING:  # argparse's sub-parser action is generic to the type checker only
    Command = Callable[[argparse.Namespace], int]
    AddParsers = Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]

# Each module's parsers and its commands by name, in the order `pvonav --help` lists them.
SUBCOMMANDS: Final[tuple[tuple[AddParsers, Mapping[str, Command]], ...]] = (
    (run_cmd.add_parser, {"run": run_cmd.cmd}),
    (figure4_cmd.add_parser, {"figure4": figure4_cmd.cmd}),
    (bench_cmd.add_parser, {"bench": bench_cmd.cmd}),
    (up_cmd.add_parser, {"up": up_cmd.cmd}),
    (eval_cmd.add_parser, {"eval": eval_cmd.cmd}),
    (recorder.add_parser, {"record": recorder.cmd}),
    (replay.add_parser, {"replay": replay.cmd}),
    (report_cmd.add_parser, {"report": report_cmd.cmd}),
    (add_tool_parsers, TOOL_COMMANDS),  # list, echo, hz, estop, release, goal
    (keys_cmd.add_parser, {"keys": keys_cmd.cmd}),
    (viewer.add_parser, {"view": viewer.cmd}),
)


def _version() -> str:
    try:
        return importlib.metadata.version("pvonav")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout, not installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pvonav",
        description="Navigation among moving obstacles with a Bayesian Occupancy Filter and "
        "cell-to-cell Probabilistic Velocity Obstacles.",
    )
    parser.add_argument("--version", action="version", version=f"pvonav {_version()}")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", required=True)
    for add_parsers, _ in SUBCOMMANDS:
        add_parsers(sub)
    return parser


def _commands() -> dict[str, Command]:
    return {name: command for _, commands in SUBCOMMANDS for name, command in commands.items()}


def _run(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    init_logging("pvonav", level=args.log_level.upper())
    try:
        return _commands()[args.command](args)
    except ScenarioError as error:
        print(f"pvonav: scenario refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MapError as error:
        print(f"pvonav: map refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _stdout_to_devnull() -> None:
    """Point descriptor 1 at /dev/null: the interpreter's last flush then finds no closed pipe."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced by something without a descriptor
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _run(argv)
        finally:
            # Here (not at the interpreter's exit) a closed pipe shows, also after --help
            # or --version (argparse's SystemExit).
            sys.stdout.flush()
    except BrokenPipeError:  # the reader went away (`| head -1`): nothing left to say
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
