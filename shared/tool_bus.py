"""How a tool (``pvonav list``, ``echo``, ``estop``, ``record``, ``view``, a sensor driver)
joins a stack's bus: one opener for all of them.

A tool is a Zenoh client of the stack's router. It proves an identity
(:mod:`shared.trust`): the one ``--credentials DIR --identity NAME`` name,
or, with no ``--credentials``, the folder a local ``pvonav up`` made for the
router port it connects to (:func:`shared.trust.stack_credentials_dir`), so
that on the machine of a local ``up`` the tools need no flag. Found
credentials give a :class:`shared.secure_bus.SecureBus`: what the tool
publishes is sealed, what it hears is checked. Without any (a stack run
``--insecure``), a plain session.

The command-line side shared by the tools (their flags, this opener with its errors
as exit statuses) is :mod:`shared.tool_cli`.
"""

from __future__ import annotations

import argparse
import ipaddress
import re
from dataclasses import dataclass, replace
from pathlib import Path

from shared.bus import Bus, ZenohBus
from shared.keys import Keys
from shared.secure_bus import RefusedCallback, SecureBus
from shared.trust import (
    IDENTITIES,
    Credentials,
    load_credentials,
    stack_credentials_dir,
    zenoh_settings,
)
from shared.zenoh_config import ZenohOptions, build_zenoh_config

__all__ = [
    "DEFAULT_ENDPOINT",
    "DEFAULT_PORT",
    "ToolSession",
    "add_trust_arguments",
    "find_credentials",
    "loopback_port",
    "open_tool_bus",
    "tool_session",
]

DEFAULT_PORT = 7447
"""The loopback port ``pvonav up``'s router listens on by default."""
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
"""Where ``pvonav up`` listens by default, and so where every tool connects by default."""

_TCP = re.compile(r"^tcp/(?P<host>\[[^\]]+\]|[^:/\[\]]+):(?P<port>\d{1,5})$")


def loopback_port(endpoint: str) -> int | None:
    """The port of a ``tcp/`` endpoint on this machine's loopback, else None."""
    match = _TCP.match(endpoint.split("#", 1)[0])
    if match is None:
        return None
    host = match["host"].strip("[]")
    if host != "localhost":
        try:
            if not ipaddress.ip_address(host).is_loopback:
                return None
        except ValueError:
            return None
    return int(match["port"])


def add_trust_arguments(
    p: argparse.ArgumentParser, *, identity: str | None, shown: str | None = None
) -> None:
    """``--credentials DIR`` and ``--identity NAME`` (default ``identity``; None: the
    command picks, as ``shown`` says)."""
    p.add_argument(
        "--credentials",
        type=Path,
        metavar="DIR",
        help="credentials folder (`pvonav keys`); default: the one a local `pvonav up` made "
        "for the router port --connect names, if any",
    )
    p.add_argument(
        "--identity",
        default=identity,
        choices=list(IDENTITIES),
        metavar="NAME",
        help=f"identity to join as (default {shown or identity})",
    )


def find_credentials(
    *, credentials: Path | None, identity: str, endpoints: tuple[str, ...]
) -> Credentials | None:
    """``identity``'s credentials from ``credentials``, else from a local ``pvonav up``'s folder
    for the first loopback endpoint, else None.

    Raises:
        ValueError: a folder given (or found) is refused, naming why.
    """
    if credentials is not None:
        return load_credentials(credentials, identity)
    for endpoint in endpoints:
        port = loopback_port(endpoint)
        if port is None:
            continue
        folder = stack_credentials_dir(port)
        if folder.is_dir():
            return load_credentials(folder, identity)
    return None


@dataclass(frozen=True, slots=True)
class ToolSession:
    """What :func:`open_tool_bus` opens: where, as whom."""

    options: ZenohOptions
    credentials: Credentials | None


def tool_session(
    *,
    keys: Keys,
    endpoints: tuple[str, ...],
    mode: str | None = "client",
    config_file: Path | None = None,
    credentials: Path | None = None,
    identity: str = "observer",
) -> ToolSession:
    """The options and credentials of a tool's session (checked; nothing opened).

    Raises:
        ValueError: a bad endpoint, config, or credentials folder.
    """
    found = find_credentials(credentials=credentials, identity=identity, endpoints=endpoints)
    options = ZenohOptions(mode=mode, config_file=config_file, connect=endpoints, listen=())
    if found is not None:
        if options.mode == "peer":
            raise ValueError(
                "with credentials a tool joins the router as a client: peers bypass its "
                "access control"
            )
        options = replace(options, settings=zenoh_settings(found, keys=keys, router=False))
    return ToolSession(options=options, credentials=found)


def open_tool_bus(
    session: ToolSession, *, keys: Keys, on_refused: RefusedCallback | None = None
) -> Bus:
    """Open ``session`` (raises :class:`shared.bus.BusError` when no router answers or it
    refuses the credentials)."""
    bus = ZenohBus(build_zenoh_config(session.options))
    if session.credentials is None:
        return bus
    return SecureBus(bus, session.credentials, keys, on_refused=on_refused)
