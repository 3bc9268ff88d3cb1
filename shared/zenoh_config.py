"""Zenoh session configuration: a JSON5 file from ``deploy/zenoh/`` plus CLI overrides.

Topology of the local stack (multicast scouting is off, so nothing is found
by broadcast):

* The launcher starts one **router** first: ``--mode router --listen
  tcp/127.0.0.1:7447`` (``router.json5`` itself listens on
  ``tcp/0.0.0.0:7447`` for a robot reachable from other machines). It
  authenticates every session and applies the access control of
  :mod:`shared.trust` (settings added through :attr:`ZenohOptions.settings`).
* Every service and tool is a **client** (``client.json5``) of it, with its
  identity's credentials: clients reach each other only through the router,
  so its access control sees every message (peers with gossip would make
  direct links and bypass it; ``peer.json5`` remains for ``--insecure``
  benches). A client fails at once if no router is there.

The lease is shortened from Zenoh's 10 s to 3 s in all three files, so that
a killed process's liveliness tokens vanish within about 3 s.

``--connect`` / ``--listen`` replace the file's endpoints (repeat the flag
for several); ``--mode`` replaces its mode. Multicast scouting is forced off
unless ``--multicast-scouting`` is given.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass
from pathlib import Path

import zenoh

from shared.resources import deploy_dir

__all__ = [
    "ZENOH_CONFIG_DIR",
    "ZENOH_MODES",
    "ZenohOptions",
    "add_zenoh_arguments",
    "build_zenoh_config",
    "zenoh_options_from_args",
]

ZENOH_MODES: tuple[str, ...] = ("peer", "client", "router")
# The shipped deploy/zenoh, found the same way from a checkout and from an installed wheel.
ZENOH_CONFIG_DIR = deploy_dir("zenoh")
# <protocol>/<address>[#<config>]; Zenoh parses the rest when the session opens.
_ENDPOINT = re.compile(r"^[a-z][a-z0-9-]*/[^\s/][^\s]*$")


@dataclass(frozen=True, slots=True, kw_only=True)
class ZenohOptions:
    """What selects and overrides a Zenoh configuration.

    Attributes:
        mode: ``"peer"``, ``"client"`` or ``"router"``; None keeps the file's
            (and picks ``peer.json5`` when no file is given).
        config_file: JSON5 file; None means ``deploy/zenoh/<mode>.json5``.
        connect: endpoints that replace the file's ``connect/endpoints``;
            None keeps the file's, ``()`` connects nowhere.
        listen: the same for ``listen/endpoints``.
        multicast_scouting: turn multicast scouting on (off otherwise,
            whatever the file says).
        settings: further ``(key, value)`` pairs set last (credentials and access
            control, :func:`shared.trust.zenoh_settings`).
    """

    mode: str | None = None
    config_file: Path | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    multicast_scouting: bool = False
    settings: tuple[tuple[str, object], ...] = ()

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in ZENOH_MODES:
            raise ValueError(f"zenoh mode must be one of {ZENOH_MODES}, got {self.mode!r}")
        for flag, endpoints in (("connect", self.connect), ("listen", self.listen)):
            for endpoint in endpoints or ():
                if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
                    raise ValueError(
                        f"--{flag} {endpoint!r}: expected an endpoint like tcp/127.0.0.1:7447"
                    )

    @property
    def resolved_config_file(self) -> Path:
        if self.config_file is not None:
            return self.config_file
        return ZENOH_CONFIG_DIR / f"{self.mode or 'peer'}.json5"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--mode``, ``--zenoh-config``, ``--connect``, ``--listen``, ``--multicast-scouting``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode",
        choices=ZENOH_MODES,
        default=None,
        help="zenoh session mode (default: the config file's; peer.json5 if no file)",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help=f"zenoh JSON5 config (default: {ZENOH_CONFIG_DIR}/<mode>.json5)",
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447; repeatable; replaces the file's",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:0; repeatable; replaces the file's",
    )
    group.add_argument(
        "--multicast-scouting",
        action="store_true",
        help="find peers by UDP multicast (off by default)",
    )


def zenoh_options_from_args(args: argparse.Namespace) -> ZenohOptions:
    """:class:`ZenohOptions` from a namespace parsed with :func:`add_zenoh_arguments`."""
    return ZenohOptions(
        mode=args.mode,
        config_file=args.zenoh_config,
        # No flag keeps the file's endpoints; the CLI cannot ask for none.
        connect=tuple(args.connect) or None,
        listen=tuple(args.listen) or None,
        multicast_scouting=bool(args.multicast_scouting),
    )


def build_zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """A ``zenoh.Config`` from the options' file and overrides.

    Raises:
        ValueError: the file is missing or Zenoh refuses it or an override,
            naming the file (and the key).
    """
    path = options.resolved_config_file
    if not path.is_file():
        raise ValueError(f"zenoh config file {path} does not exist")
    try:
        config = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config file {path}: {exc}") from None
    overrides: list[tuple[str, object]] = [
        ("scouting/multicast/enabled", options.multicast_scouting),
    ]
    if options.mode is not None:
        overrides.append(("mode", options.mode))
    if options.connect is not None:
        overrides.append(("connect/endpoints", list(options.connect)))
    if options.listen is not None:
        overrides.append(("listen/endpoints", list(options.listen)))
    overrides.extend(options.settings)
    for key, value in overrides:
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            shown = "(secret)" if "password" in key or "private_key" in key else repr(value)
            raise ValueError(f"zenoh config {path}: cannot set {key} to {shown}: {exc}") from None
    return config
