"""``pvonav list``: the services alive, every key heard with its type, count, rate and bytes,
and the latest navigation status."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from dataclasses import dataclass, field

from services.launcher.tools.show import format_nav_status, human_bytes, message_fields, short_key
from shared.bus import Bus, Sample
from shared.exit_codes import EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.messages import CodecError, NavStatus, decode
from shared.text_table import table_lines
from shared.tool_cli import (
    add_connection_arguments,
    add_robot_arguments,
    endpoints_of,
    interruptible,
    keys_from_args,
    open_bus,
    positive_float,
    tool_command,
)

__all__ = ["KeyTally", "ListResult", "add_parser", "cmd", "collect_list", "format_list"]

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class KeyTally:
    """What ``list`` heard on one key."""

    type_name: str
    messages: int = 0
    bytes: int = 0


@dataclass(slots=True)
class ListResult:
    """Services alive (at the end of the listening window), keys heard during it, and the
    latest navigation status heard (None if none)."""

    root: str
    duration_s: float
    services: list[str] = field(default_factory=list)
    keys: dict[str, KeyTally] = field(default_factory=dict)
    nav_status: NavStatus | None = None

    def as_json(self) -> dict[str, object]:
        return {
            "root": self.root,
            "duration_s": self.duration_s,
            "services": self.services,
            "nav_status": None if self.nav_status is None else message_fields(self.nav_status),
            "keys": {
                key: {
                    "type": t.type_name,
                    "messages": t.messages,
                    "bytes": t.bytes,
                    "rate_hz": t.messages / self.duration_s if self.duration_s > 0 else None,
                }
                for key, t in sorted(self.keys.items())
            },
        }


def _type_name_of(keys: Keys, key: str) -> str:
    message_type = keys.message_types.get(key)
    return message_type.__name__ if message_type is not None else "?"


def collect_list(
    bus: Bus, keys: Keys, *, duration_s: float, stop: threading.Event | None = None
) -> ListResult:
    """Listen for ``duration_s``: liveliness tokens under ``alive/*`` and every key of the robot."""
    lock = threading.Lock()
    alive: set[str] = set()
    result = ListResult(root=keys.root, duration_s=duration_s)

    def on_token(key: str, is_alive: bool) -> None:
        try:
            service = keys.service_of(key)
        except ValueError:
            return
        with lock:
            (alive.add if is_alive else alive.discard)(service)

    def on_sample(sample: Sample) -> None:
        status = None
        if sample.key == keys.nav_status:
            try:
                status = decode(NavStatus, sample.payload)
            except CodecError as error:
                logger.warning("refused a nav status: %s", error)
        with lock:
            tally = result.keys.get(sample.key)
            if tally is None:
                tally = result.keys[sample.key] = KeyTally(_type_name_of(keys, sample.key))
            tally.messages += 1
            tally.bytes += len(sample.payload)
            if status is not None:
                result.nav_status = status

    waiter = stop if stop is not None else threading.Event()
    with bus.watch_liveliness(keys.liveliness_all, on_token), bus.subscribe(keys.all, on_sample):
        waiter.wait(duration_s)
    with lock:
        result.services = sorted(alive)
        result.keys = dict(result.keys)
    return result


def format_list(result: ListResult, keys: Keys) -> str:
    lines = [f"{result.root}: listened {result.duration_s:g} s", ""]
    lines.append(f"services alive ({len(result.services)}):")
    lines += [f"  {s}" for s in result.services] or ["  (none)"]
    if result.nav_status is not None:
        lines += ["", "navigation:", f"  {format_nav_status(result.nav_status)}"]
    lines += ["", f"keys heard ({len(result.keys)}):"]
    if result.keys:
        rows = [
            [
                short_key(keys, key),
                t.type_name,
                str(t.messages),
                f"{t.messages / result.duration_s:.1f}" if result.duration_s > 0 else "-",
                human_bytes(t.bytes / result.duration_s) + "/s" if result.duration_s > 0 else "-",
            ]
            for key, t in sorted(result.keys.items())
        ]
        lines += table_lines(["key", "type", "messages", "rate_hz", "bytes"], rows, left=2)
    else:
        lines.append("  (none)")
    return "\n".join(lines)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "list",
        help="services alive, keys heard and the navigation status of a running stack",
        description="Listen for --duration-s: print the services whose liveliness token is "
        "up, every key heard under <prefix>/<robot>/** with its message type, count, rate "
        "and bytes/s, and the latest navigation status (nav/status) when one was heard.",
    )
    add_connection_arguments(p)
    add_robot_arguments(p)
    p.add_argument(
        "--duration-s", type=positive_float, default=2.0, help="how long to listen (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead")


@tool_command
def cmd(args: argparse.Namespace) -> int:
    keys = keys_from_args(args)
    with open_bus(args, keys=keys, identity="observer") as bus, interruptible() as stop:
        result = collect_list(bus, keys, duration_s=args.duration_s, stop=stop)
    if args.json:
        print(json.dumps(result.as_json(), allow_nan=False), flush=True)
    else:
        print(format_list(result, keys), flush=True)
    if not result.services and not result.keys:
        print(
            f"pvonav: nothing heard under {args.prefix}/{args.robot} via "
            f"{', '.join(endpoints_of(args))}: is the stack running, with this --prefix and "
            "--robot?",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_FAILED
    return EXIT_OK
