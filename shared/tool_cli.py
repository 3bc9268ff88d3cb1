"""The command-line plumbing every tool shares (``pvonav list``, ``echo``, ``hz``, ``estop``,
``release``, ``goal``, ``record``, ``replay``): one definition each, as zenoh-python's
examples keep theirs in one ``common.py``.

* the flags: :func:`add_connection_arguments` (``--connect``, ``--mode``,
  ``--zenoh-config``, ``--credentials``, ``--identity``) and
  :func:`add_robot_arguments` (``--robot``, ``--prefix``), and the argument types;
* the session: :func:`open_bus` (:func:`session_from_args`, then :func:`join`)
  on :mod:`shared.tool_bus`'s one opener, its errors as :class:`ToolError`;
* keys: :func:`resolve_key`, a full key, a key under the robot's root, or a short
  name of :func:`key_aliases`;
* stopping: :func:`interruptible` (Ctrl-C / SIGTERM set an event);
* errors: :class:`ToolError` and :func:`tool_command`, which prints it and exits
  with its status (:mod:`shared.exit_codes`).
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import sys
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from shared.bus import Bus, BusError
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys, validate_key_expr
from shared.service import StopSignals
from shared.tool_bus import (
    DEFAULT_ENDPOINT,
    ToolSession,
    add_trust_arguments,
    open_tool_bus,
    tool_session,
)

__all__ = [
    "KEY_HELP",
    "ToolCommand",
    "ToolError",
    "add_connection_arguments",
    "add_robot_arguments",
    "endpoints_of",
    "finite_float",
    "interruptible",
    "join",
    "key_aliases",
    "keys_from_args",
    "open_bus",
    "positive_float",
    "positive_int",
    "resolve_key",
    "session_from_args",
    "tool_command",
]

logger = logging.getLogger(__name__)

ToolCommand = Callable[[argparse.Namespace], int]
"""A sub-command: parsed arguments in, exit status out."""


class ToolError(Exception):
    """A tool cannot do its job; the message says why, ``exit_code`` how to exit."""

    def __init__(self, message: str, *, exit_code: int = EXIT_FAILED) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def tool_command(command: ToolCommand) -> ToolCommand:
    """``command`` with its :class:`ToolError` printed (``pvonav: ...`` on stderr) and turned
    into its exit status."""

    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except ToolError as error:
            print(f"pvonav: {error}", file=sys.stderr, flush=True)
            return error.exit_code

    return run


# --- argument types ------------------------------------------------------------------


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number > 0")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} must be >= 1")
    return value


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text} must be a finite number")
    return value


# --- flags ---------------------------------------------------------------------------


def add_connection_arguments(p: argparse.ArgumentParser) -> None:
    """``--connect``, ``--mode``, ``--zenoh-config``, ``--credentials``, ``--identity``: how a
    tool joins the stack."""
    add_trust_arguments(
        p,
        identity=None,
        shown="operator for estop, release and goal; observer for the others",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the stack's router (default {DEFAULT_ENDPOINT}); repeatable",
    )
    p.add_argument(
        "--mode",
        choices=("client", "peer"),
        default="client",
        help="join as a Zenoh client of the router (default; fails at once if none is "
        "reachable) or as a peer",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="Zenoh JSON5 config to start from (default deploy/zenoh/<mode>.json5); "
        "--connect and --mode override it",
    )


def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    """``--robot`` and ``--prefix``: whose keys (:func:`keys_from_args`)."""
    p.add_argument(
        "--robot", default=DEFAULT_ROBOT, help=f"robot name in the keys (default {DEFAULT_ROBOT})"
    )
    p.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})"
    )


def keys_from_args(args: argparse.Namespace) -> Keys:
    """The keys of ``--prefix``/``--robot``.

    Raises:
        ToolError: a prefix or robot that is no key chunk (exit 2).
    """
    try:
        return Keys(prefix=args.prefix, robot=args.robot)
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_INPUT) from None


def endpoints_of(args: argparse.Namespace) -> tuple[str, ...]:
    """``--connect``'s endpoints, or the default one."""
    return tuple(args.connect) or (DEFAULT_ENDPOINT,)


# --- keys ----------------------------------------------------------------------------

KEY_HELP = (
    "a full key (pvonav/r0/sensor/scan), a key under <prefix>/<robot> (sensor/scan), or a "
    "short name: scan, odometry, grid, proposal, route, cmd_vel, estop, state, ground_truth, "
    "goal, nav_status, stats"
)


def key_aliases(keys: Keys) -> Mapping[str, str]:
    """The short names a tool takes for a key (:data:`KEY_HELP`)."""
    return {
        "scan": keys.scan,
        "odometry": keys.odometry,
        "odom": keys.odometry,
        "grid": keys.grid,
        "proposal": keys.proposal,
        "route": keys.route,
        "cmd_vel": keys.cmd_vel,
        "estop": keys.estop,
        "state": keys.supervisor_state,
        "supervisor_state": keys.supervisor_state,
        "ground_truth": keys.ground_truth,
        "goal": keys.goal,
        "nav_status": keys.nav_status,
        "nav": keys.nav_status,
        "stats": keys.stats_all,
        "all": keys.all,
    }


def resolve_key(keys: Keys, text: str) -> str:
    """The key expression ``text`` names: a short name, a key under the robot's root, or a
    full key.

    Raises:
        ToolError: ``text`` is not a valid key expression (exit status 2).
    """
    text = text.strip()
    aliases = key_aliases(keys)
    if text in aliases:
        return aliases[text]
    full = text if text == keys.root or text.startswith(keys.root + "/") else f"{keys.root}/{text}"
    try:
        return validate_key_expr(full)
    except ValueError as error:
        raise ToolError(f"bad key {text!r}: {error}", exit_code=EXIT_BAD_INPUT) from None


# --- the session ---------------------------------------------------------------------


def session_from_args(args: argparse.Namespace, *, keys: Keys, identity: str) -> ToolSession:
    """The session the flags ask for (nothing opened); ``identity`` unless ``--identity``.

    Raises:
        ToolError: a bad endpoint, config or credentials folder (exit 2).
    """
    try:
        return tool_session(
            keys=keys,
            endpoints=endpoints_of(args),
            mode=args.mode,
            config_file=args.zenoh_config,
            credentials=args.credentials,
            identity=args.identity or identity,
        )
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_INPUT) from None


def join(session: ToolSession, *, keys: Keys, log_refusals: int = 3) -> Bus:
    """Open ``session`` (:func:`shared.tool_bus.open_tool_bus`); with credentials it seals what
    it publishes and checks what it hears, logging the first ``log_refusals`` refusals.

    Raises:
        ToolError: no router answered, or it refused the credentials (exit 1).
    """
    logged = 0

    def on_refused(key: str, error: Exception) -> None:
        nonlocal logged
        if logged < log_refusals:
            logged += 1
            logger.warning("refused a message on %s: %s", key, error)

    try:
        return open_tool_bus(session, keys=keys, on_refused=on_refused)
    except BusError as error:
        who = (
            f" as {session.credentials.identity} ({session.credentials.folder})"
            if session.credentials is not None
            else " without credentials (give --credentials DIR for a stack that has them)"
        )
        raise ToolError(
            f"cannot join a Zenoh router at {', '.join(session.options.connect or ())}{who}: is "
            "the stack up (`pvonav up`, or `python -m services.router`), and is --connect "
            f"right? ({error})"
        ) from None


@contextmanager
def open_bus(
    args: argparse.Namespace, *, keys: Keys, identity: str, log_refusals: int = 3
) -> Iterator[Bus]:
    """The tool's session (a client of ``--connect`` by default, as ``identity`` unless
    ``--identity``), closed on exit (:func:`session_from_args`, :func:`join`).

    Raises:
        ToolError: bad endpoint, config or credentials (exit 2), or nothing reachable (exit 1).
    """
    session = session_from_args(args, keys=keys, identity=identity)
    with join(session, keys=keys, log_refusals=log_refusals) as bus:
        yield bus


# --- stopping ------------------------------------------------------------------------


@contextmanager
def interruptible(stop: threading.Event | None = None) -> Iterator[threading.Event]:
    """Ctrl-C / SIGTERM set ``stop`` (a new event if None; a second signal exits at once)
    while inside, when called on the main thread (elsewhere signals cannot be caught)."""
    stop = stop if stop is not None else threading.Event()
    if threading.current_thread() is threading.main_thread():
        with StopSignals(stop):
            yield stop
    else:
        yield stop
