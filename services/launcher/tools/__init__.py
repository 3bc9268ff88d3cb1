"""``pvonav list | echo | hz | estop | release | goal``: look at a running stack, stop it,
and send it somewhere. One module per sub-command, each with its parser and its command:

* :mod:`~services.launcher.tools.list_cmd`: the services whose liveliness token is up,
  every key heard under ``<prefix>/<robot>/**`` with its message type, count, rate
  and bytes, and the latest navigation status (``nav/status``) when one was heard;
* :mod:`~services.launcher.tools.echo`: each message on a key, decoded;
* :mod:`~services.launcher.tools.hz`: rate, period, jitter and bytes/s per key;
* :mod:`~services.launcher.tools.estop`: engage or release the e-stop until the
  supervisor confirms it;
* :mod:`~services.launcher.tools.goal`: send a goal until the planner follows it;
* :mod:`~services.launcher.tools.show`: how they show messages.

Each tool opens its own Zenoh session (:mod:`shared.tool_cli`), by default a
**client** of the router at ``tcp/127.0.0.1:7447`` (``--connect`` to change it,
repeatable; ``--mode peer`` to join as a peer), under the keys of
``--prefix``/``--robot``, and stops by itself (``--duration-s``, ``--count``,
``--timeout-s``) or on Ctrl-C. Exit status (:mod:`shared.exit_codes`): 0 on success,
1 when the tool could not do its job (nothing reachable, the e-stop or the goal not
confirmed), 2 on bad arguments.

KEY is a full key (``pvonav/r0/sensor/scan``), a key relative to the robot's root
(``sensor/scan``), or a short name (:func:`shared.tool_cli.key_aliases`): ``scan``,
``odometry``, ``grid``, ``proposal``, ``route``, ``cmd_vel``, ``estop``, ``state``,
``ground_truth``, ``goal``, ``nav_status``. ``hz`` and ``echo`` also take wildcards
(``stats/*``, ``**``).

The CLI (:mod:`services.launcher.cli`) adds these sub-commands with
:func:`add_tool_parsers` and runs them through :data:`TOOL_COMMANDS`;
``python -m services.launcher.tools`` runs them on their own.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from services.launcher.tools import echo, estop, goal, hz, list_cmd
from shared.logs import init_logging
from shared.tool_cli import ToolCommand

__all__ = ["TOOL_COMMANDS", "add_tool_parsers", "build_parser", "main"]

TOOL_COMMANDS: dict[str, ToolCommand] = {
    "list": list_cmd.cmd,
    "echo": echo.cmd,
    "hz": hz.cmd,
    "estop": estop.estop_command(engaged=True),
    "release": estop.estop_command(engaged=False),
    "goal": goal.cmd,
}


def add_tool_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``list``, ``echo``, ``hz``, ``estop``, ``release`` and ``goal`` to a sub-parser set."""
    list_cmd.add_parser(sub)
    echo.add_parser(sub)
    hz.add_parser(sub)
    estop.add_parsers(sub)
    goal.add_parser(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m services.launcher.tools",
        description="Look at a running pvonav stack, stop it, send it somewhere (the same "
        "sub-commands as `pvonav list|echo|hz|estop|release|goal`).",
    )
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    add_tool_parsers(parser.add_subparsers(dest="command", required=True))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    init_logging("pvonav", level=str(args.log_level).upper())
    return TOOL_COMMANDS[args.command](args)
