"""``pvonav echo KEY``: each message on a key decoded with the type the key carries
(:meth:`shared.keys.Keys.message_type_for`), arrays summarised by dtype, shape, min and max,
never dumped; ``--json`` prints one JSON object per line.

``cmd_vel`` payloads carry the supervisor's seal in front (:mod:`shared.command_gate`):
it is cut off before decoding and checked only with ``--command-key-file``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from services.launcher.tools.show import human_bytes, message_fields, text_value
from shared.auth import AuthError, CommandSigner, load_key
from shared.bus import Bus, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.command_gate import CommandVerifier, split_sealed
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.messages import CodecError, Message, decode, decode_any
from shared.tool_cli import (
    KEY_HELP,
    ToolError,
    add_connection_arguments,
    add_robot_arguments,
    interruptible,
    keys_from_args,
    open_bus,
    positive_float,
    positive_int,
    resolve_key,
    tool_command,
)

__all__ = ["EchoRecord", "add_parser", "cmd", "decode_sample", "echo_messages"]

logger = logging.getLogger(__name__)

# echo decodes on the tool's thread; a burst larger than this drops its oldest samples.
_ECHO_QUEUE = 1024
_WILDCARDS = frozenset({"*", "**"})


@dataclass(frozen=True, slots=True, kw_only=True)
class EchoRecord:
    """One message as ``echo`` saw it.

    Attributes:
        key: the concrete key it came on.
        received_wall_ns: when it arrived (wall clock).
        size_bytes: payload size on the wire.
        message: the decoded message, or None if it was refused.
        error: why it was refused (empty when decoded).
        signature: for ``cmd_vel``: ``"verified"``, ``"invalid: ..."`` or
            ``"unchecked"``; empty on other keys.
    """

    key: str
    received_wall_ns: int
    size_bytes: int
    message: Message | None
    error: str = ""
    signature: str = ""

    def as_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "key": self.key,
            "received_ns": self.received_wall_ns,
            "bytes": self.size_bytes,
        }
        if self.signature:
            out["signature"] = self.signature
        if self.message is None:
            out["error"] = self.error
        else:
            out["type"] = type(self.message).__name__
            out["message"] = message_fields(self.message)
        return out

    def as_text(self, keys: Keys) -> str:
        head = f"--- {self.key}"
        if self.message is None:
            sig = f"  signature {self.signature}" if self.signature else ""
            return f"{head}  REFUSED ({self.size_bytes} B){sig}: {self.error}"
        message = self.message
        age_ms = (self.received_wall_ns - message.stamp_ns) / 1e6
        head += f"  {type(message).__name__}  seq {message.seq}  age {age_ms:.1f} ms"
        head += f"  {human_bytes(self.size_bytes)}"
        lines = [head]
        if self.signature:
            lines.append(f"signature: {self.signature}")
        for name, value in message_fields(message).items():
            if name == "seq":
                continue
            lines.append(f"{name}: {text_value(value)}")
        return "\n".join(lines)


def decode_sample(
    keys: Keys, sample: Sample, *, signer: CommandSigner | None, received_wall_ns: int
) -> EchoRecord:
    """Decode one sample the way ``echo`` shows it (never raises on bad bytes)."""
    payload = sample.payload
    signature = ""

    def refused(error: Exception, signature: str) -> EchoRecord:
        return EchoRecord(
            key=sample.key,
            received_wall_ns=received_wall_ns,
            size_bytes=len(sample.payload),
            message=None,
            error=str(error),
            signature=signature,
        )

    if sample.key == keys.cmd_vel:
        # The seal (shared.command_gate), its tag only: display is not the robot's gate.
        signature = "unchecked (no --command-key-file)"
        try:
            payload = split_sealed(sample.payload).payload
        except AuthError as error:
            return refused(error, signature if signer is None else f"invalid: {error}")
        if signer is not None:
            try:
                CommandVerifier(signer, key_expr=sample.key).open(sample.payload)
                signature = "verified"
            except AuthError as error:
                signature = f"invalid: {error}"
    message_type = keys.message_types.get(sample.key)
    try:
        message = decode(message_type, payload) if message_type else decode_any(payload)
    except CodecError as error:
        return refused(error, signature)
    return EchoRecord(
        key=sample.key,
        received_wall_ns=received_wall_ns,
        size_bytes=len(sample.payload),
        message=message,
        signature=signature,
    )


def _has_wildcard(key_expr: str) -> bool:
    return any(chunk in _WILDCARDS for chunk in key_expr.split("/"))


def echo_messages(
    bus: Bus,
    keys: Keys,
    key_expr: str,
    *,
    on_record: Callable[[EchoRecord], None],
    count: int | None = None,
    duration_s: float | None = None,
    signer: CommandSigner | None = None,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> int:
    """Decode messages on ``key_expr`` and hand each to ``on_record``, until ``count``
    messages, ``duration_s`` or ``stop``. Returns how many were handed on.

    Raises:
        ToolError: a concrete ``key_expr`` that carries no known message type (exit 2).
    """
    if not _has_wildcard(key_expr):
        try:
            keys.message_type_for(key_expr)
        except KeyError as error:
            raise ToolError(str(error.args[0]), exit_code=EXIT_BAD_INPUT) from None
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    deadline_ns = None if duration_s is None else clock.now_ns() + round(duration_s * NS_PER_S)
    seen = 0
    with bus.subscriber(key_expr, capacity=_ECHO_QUEUE) as inbox:
        while not stop.is_set() and (count is None or seen < count):
            wait_s = 0.1
            if deadline_ns is not None:
                remaining_s = (deadline_ns - clock.now_ns()) / NS_PER_S
                if remaining_s <= 0:
                    break
                wait_s = min(wait_s, remaining_s)
            sample = inbox.recv(wait_s)
            if sample is None:
                continue
            on_record(decode_sample(keys, sample, signer=signer, received_wall_ns=clock.wall_ns()))
            seen += 1
        if inbox.num_dropped:
            logger.warning("dropped %d messages that came faster than shown", inbox.num_dropped)
    return seen


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "echo",
        help="decode and print the messages on a key",
        description="Print each message on KEY decoded (arrays summarised by dtype, shape, "
        "min and max). cmd_vel payloads start with the supervisor's 32-byte HMAC tag: it is "
        "stripped, and checked only with --command-key-file. Stops after --count messages or "
        "--duration-s, whichever comes first.",
    )
    p.add_argument("key", metavar="KEY", help=KEY_HELP + "; wildcards (stats/*) allowed")
    add_connection_arguments(p)
    add_robot_arguments(p)
    p.add_argument("--count", type=positive_int, help="stop after this many messages")
    p.add_argument(
        "--duration-s",
        type=positive_float,
        default=10.0,
        help="stop after this long (default 10)",
    )
    p.add_argument(
        "--command-key-file",
        type=Path,
        metavar="FILE",
        help="the hex key the supervisor signs cmd_vel with: verify each command's signature",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per message per line")


@tool_command
def cmd(args: argparse.Namespace) -> int:
    keys = keys_from_args(args)
    key_expr = resolve_key(keys, args.key)
    signer = None
    if args.command_key_file is not None:
        try:
            signer = CommandSigner(load_key(args.command_key_file))
        except ValueError as error:
            raise ToolError(str(error), exit_code=EXIT_BAD_INPUT) from None

    def show(record: EchoRecord) -> None:
        if args.json:
            print(json.dumps(record.as_json(), allow_nan=False), flush=True)
        else:
            print(record.as_text(keys), flush=True)

    with open_bus(args, keys=keys, identity="observer") as bus, interruptible() as stop:
        seen = echo_messages(
            bus,
            keys,
            key_expr,
            on_record=show,
            count=args.count,
            duration_s=args.duration_s,
            signer=signer,
            stop=stop,
        )
    if seen == 0:
        print(
            f"pvonav: no message on {key_expr} in {args.duration_s:g} s",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_FAILED
    return EXIT_OK
