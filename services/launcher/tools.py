"""``pvonav list | echo | hz | estop | release | goal``: look at a running stack, stop it,
and send it somewhere.

Each tool opens its own Zenoh session, by default a **client** of the router
at ``tcp/127.0.0.1:7447`` (``--connect`` to change it, repeatable; ``--mode
peer`` to join as a peer), under the keys of ``--prefix``/``--robot``, and
stops by itself (``--duration-s``, ``--count``, ``--timeout-s``) or on
Ctrl-C. Exit status: 0 on success, 1 when the tool could not do its job
(nothing reachable, the e-stop or the goal not confirmed), 2 on bad arguments.

* ``list``: the services whose liveliness token is up, every key heard
  under ``<prefix>/<robot>/**`` with its message type, count, rate and bytes,
  and the latest navigation status (``nav/status``) when one was heard.
* ``echo KEY``: each message decoded with the type the key carries
  (:meth:`shared.keys.Keys.message_type_for`), arrays summarised by dtype,
  shape, min and max, never dumped; ``--json`` prints one JSON object per
  line. ``cmd_vel`` payloads carry the supervisor's 32-byte HMAC tag in
  front (:mod:`shared.auth`): it is stripped before decoding and checked
  only with ``--command-key-file``.
* ``hz KEY``: rate, mean/min/max period, jitter (standard deviation of the
  period) and bytes/s per concrete key; a progress line every second, a
  table at the end.
* ``estop`` / ``release``: publish :class:`~shared.messages.EStop` on the
  e-stop key every 0.2 s until the supervisor's state shows it took effect
  (``estop`` after engaging, anything else after releasing), or
  ``--timeout-s`` passes (exit 1).
* ``goal X Y``: publish a :class:`~shared.messages.Goal` (``--frame`` odom or
  map, the same frame: pvonav has no localisation; ``--yaw``) every 0.2 s
  until the planner's ``nav/status`` follows it, or ``--wait-s`` passes (exit
  1); ``--no-wait`` publishes it once and returns. Its ``seq`` is the wall
  clock in nanoseconds when the command starts: the planner follows the
  goal with the highest ``seq``, so a later command wins (across hosts, as
  far as their clocks agree), and the repeats of one command are one goal.

KEY is a full key (``pvonav/r0/sensor/scan``), a key relative to the
robot's root (``sensor/scan``), or a short name: ``scan``, ``odometry``,
``grid``, ``proposal``, ``route``, ``cmd_vel``, ``estop``, ``state``,
``ground_truth``, ``goal``, ``nav_status``.
``hz`` and ``echo`` also take wildcards (``stats/*``, ``**``).

The CLI (:mod:`services.launcher.cli`) adds these sub-commands with
:func:`add_tool_parsers` and runs them through :data:`TOOL_COMMANDS`;
``python -m services.launcher.tools`` runs them on their own.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import math
import os
import socket
import statistics
import sys
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from shared.auth import AuthError, CommandSigner, load_key, new_nonce
from shared.bus import Bus, BusError, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.command_gate import CommandVerifier, split_sealed
from shared.keys import DEFAULT_PREFIX, DEFAULT_ROBOT, Keys, validate_key_expr
from shared.logs import init_logging
from shared.messages import (
    GOAL_FRAMES,
    CodecError,
    EStop,
    Goal,
    Message,
    MessageBase,
    NavStatus,
    SupervisorState,
    decode,
    decode_any,
    encode,
)
from shared.service import StopSignals
from shared.tool_bus import DEFAULT_ENDPOINT, add_trust_arguments, tool_session
from shared.tool_bus import open_tool_bus as open_tool_bus_session

__all__ = [
    "DEFAULT_ENDPOINT",
    "ESTOP_REPEAT_S",
    "GOAL_REPEAT_S",
    "TOOL_COMMANDS",
    "EStopOutcome",
    "EchoRecord",
    "GoalOutcome",
    "KeyTally",
    "ListResult",
    "RateStats",
    "ToolError",
    "add_tool_parsers",
    "build_parser",
    "collect_list",
    "echo_messages",
    "format_nav_status",
    "main",
    "measure_rates",
    "rate_stats",
    "resolve_key",
    "send_estop",
    "send_goal",
    "summarise",
]

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_ARGS = 2
ESTOP_REPEAT_S = 0.2
GOAL_REPEAT_S = 0.2
PROGRESS_PERIOD_S = 1.0
# echo decodes on the tool's thread; a burst larger than this drops its oldest samples.
_ECHO_QUEUE = 1024
_WILDCARDS = frozenset({"*", "**"})


class ToolError(Exception):
    """A tool cannot do its job; the message says why, ``exit_code`` how to exit."""

    def __init__(self, message: str, *, exit_code: int = EXIT_FAILED) -> None:
        super().__init__(message)
        self.exit_code = exit_code


# --- keys ------------------------------------------------------------------------------


def _aliases(keys: Keys) -> dict[str, str]:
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
    full key (see the module doc).

    Raises:
        ToolError: ``text`` is not a valid key expression (exit status 2).
    """
    text = text.strip()
    aliases = _aliases(keys)
    if text in aliases:
        return aliases[text]
    full = text if text == keys.root or text.startswith(keys.root + "/") else f"{keys.root}/{text}"
    try:
        return validate_key_expr(full)
    except ValueError as error:
        raise ToolError(f"bad key {text!r}: {error}", exit_code=EXIT_BAD_ARGS) from None


def _has_wildcard(key_expr: str) -> bool:
    return any(chunk in _WILDCARDS for chunk in key_expr.split("/"))


def _short(keys: Keys, key: str) -> str:
    """``key`` relative to the robot's root, for tables."""
    return key.removeprefix(keys.root + "/")


# --- summarising messages ------------------------------------------------------------------


def _json_float(value: float) -> float | str:
    # JSON has no infinities or NaN: say them as strings rather than emit invalid JSON.
    if math.isfinite(value):
        return value
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def summarise(value: object) -> object:
    """A JSON-ready summary of a message field: arrays as dtype, shape, min and max."""
    if isinstance(value, np.ndarray):
        summary: dict[str, object] = {"dtype": str(value.dtype), "shape": list(value.shape)}
        if value.size:
            summary["min"] = summarise(value.min().item())
            summary["max"] = summarise(value.max().item())
        else:
            summary["min"] = summary["max"] = None
        return summary
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return _json_float(value)
    if isinstance(value, tuple | list):
        return [summarise(v) for v in value]
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: summarise(getattr(value, f.name)) for f in fields(value)}
    return str(value)


def message_fields(message: MessageBase) -> dict[str, object]:
    """Every wire field of ``message`` in wire order, summarised (:func:`summarise`)."""
    return {name: summarise(getattr(message, name)) for name in type(message).wire_fields}


def _text_value(value: object) -> str:
    if isinstance(value, dict) and set(value) == {"dtype", "shape", "min", "max"}:
        shape = ", ".join(str(s) for s in value["shape"])
        if value["min"] is None:
            return f"{value['dtype']}[{shape}] (empty)"
        low, high = _text_value(value["min"]), _text_value(value["max"])
        return f"{value['dtype']}[{shape}]  min {low}  max {high}"
    if isinstance(value, float):
        text = f"{value:.6g}"
        return text + ".0" if text.lstrip("-").isdigit() else text  # 0.0, not 0
    if isinstance(value, list):
        return "(" + ", ".join(_text_value(v) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_text_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str) and value in {"inf", "-inf", "nan"}:
        return value
    return repr(value) if isinstance(value, str) else str(value)


# --- the session ---------------------------------------------------------------------------


def _endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    return tuple(args.connect) or (DEFAULT_ENDPOINT,)


def _keys_of(args: argparse.Namespace) -> Keys:
    try:
        return Keys(prefix=args.prefix, robot=args.robot)
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_ARGS) from None


_TOOL_IDENTITY = {"estop": "operator", "release": "operator", "goal": "operator"}
"""Who each tool joins as (default observer: it only listens)."""


@contextmanager
def open_tool_bus(args: argparse.Namespace) -> Iterator[Bus]:
    """The tool's Zenoh session (client of ``--connect`` by default), closed on exit; with
    credentials (given, or a local ``pvonav up``'s) it seals and checks
    (:mod:`shared.tool_bus`).

    Raises:
        ToolError: bad endpoint, config or credentials (exit 2), or nothing reachable (exit 1).
    """
    endpoints = _endpoints(args)
    keys = _keys_of(args)
    try:
        session = tool_session(
            keys=keys,
            endpoints=endpoints,
            mode=args.mode,
            config_file=args.zenoh_config,
            credentials=getattr(args, "credentials", None),
            identity=getattr(args, "identity", None)
            or _TOOL_IDENTITY.get(getattr(args, "command", ""), "observer"),
        )
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_ARGS) from None
    refused: list[str] = []

    def on_refused(key: str, error: Exception) -> None:
        if len(refused) < 3:
            refused.append(f"{key}: {error}")
            logger.warning("refused a message on %s: %s", key, error)

    try:
        bus = open_tool_bus_session(session, keys=keys, on_refused=on_refused)
    except BusError as error:
        who = (
            f" as {session.credentials.identity} ({session.credentials.folder})"
            if session.credentials is not None
            else " without credentials (give --credentials DIR for a stack that has them)"
        )
        raise ToolError(
            f"cannot join a Zenoh router at {', '.join(endpoints)}{who}: is the stack up "
            f"(`pvonav up`, or `python -m services.router`), and is --connect right? ({error})"
        ) from None
    args.found_credentials = session.credentials  # the e-stop release's command key
    with bus:
        yield bus


def _nothing_heard(args: argparse.Namespace) -> str:
    return (
        f"nothing heard under {args.prefix}/{args.robot} via {', '.join(_endpoints(args))}: "
        "is the stack running, with this --prefix and --robot?"
    )


# --- list ------------------------------------------------------------------------------------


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


def _human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB"):
        if abs(n) < 1024.0:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} GiB"


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], *, left: int = 1) -> list[str]:
    """Aligned text table; the first ``left`` columns left-aligned, the rest right-aligned."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        parts = [
            c.ljust(w) if i < left else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ]
        return "  " + "  ".join(parts).rstrip()

    return [line(headers), *(line(r) for r in rows)]


def format_nav_status(status: NavStatus) -> str:
    """One line: state, reason, goal, distance left and for how long (as the planner said)."""
    x, y = status.goal_m
    goal = "the scenario's goal" if status.goal_seq < 0 else f"goal seq {status.goal_seq}"
    left = (
        "distance unknown"
        if not math.isfinite(status.remaining_m)
        else f"{status.remaining_m:.2f} m to go"
    )
    held_s = max(0, status.stamp_ns - status.since_ns) / NS_PER_S
    return (
        f"{status.state} ({status.reason}) for {held_s:.1f} s; {goal} at ({x:.2f}, {y:.2f}) m "
        f"in odom, {left}"
    )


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
                _short(keys, key),
                t.type_name,
                str(t.messages),
                f"{t.messages / result.duration_s:.1f}" if result.duration_s > 0 else "-",
                _human_bytes(t.bytes / result.duration_s) + "/s" if result.duration_s > 0 else "-",
            ]
            for key, t in sorted(result.keys.items())
        ]
        lines += _table(["key", "type", "messages", "rate_hz", "bytes"], rows, left=2)
    else:
        lines.append("  (none)")
    return "\n".join(lines)


# --- echo ------------------------------------------------------------------------------------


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
        head += f"  {_human_bytes(self.size_bytes)}"
        lines = [head]
        if self.signature:
            lines.append(f"signature: {self.signature}")
        for name, value in message_fields(message).items():
            if name == "seq":
                continue
            lines.append(f"{name}: {_text_value(value)}")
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
            raise ToolError(str(error.args[0]), exit_code=EXIT_BAD_ARGS) from None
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


# --- hz --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class RateStats:
    """Timing of the messages on one key over a window.

    ``rate_hz`` is ``(messages - 1) / (last - first arrival)`` (as ``ros2 topic
    hz``); periods are the gaps between consecutive arrivals; ``jitter_s`` is
    their population standard deviation; ``bytes_per_s`` is over the whole
    window. Timing fields are None with fewer than two messages.
    """

    messages: int
    window_s: float
    rate_hz: float | None
    mean_period_s: float | None
    min_period_s: float | None
    max_period_s: float | None
    jitter_s: float | None
    bytes_total: int
    bytes_per_s: float

    def as_json(self) -> dict[str, object]:
        return {f.name: summarise(getattr(self, f.name)) for f in fields(self)}


def rate_stats(arrivals_ns: Sequence[int], sizes: Sequence[int], *, window_s: float) -> RateStats:
    """:class:`RateStats` of arrivals (monotonic ns, in order) and payload sizes."""
    if len(arrivals_ns) != len(sizes):
        raise ValueError("arrivals_ns and sizes differ in length")
    total = int(sum(sizes))
    per_s = total / window_s if window_s > 0 else 0.0
    if len(arrivals_ns) < 2:
        return RateStats(
            messages=len(arrivals_ns),
            window_s=window_s,
            rate_hz=None,
            mean_period_s=None,
            min_period_s=None,
            max_period_s=None,
            jitter_s=None,
            bytes_total=total,
            bytes_per_s=per_s,
        )
    periods_s = [(b - a) / NS_PER_S for a, b in itertools.pairwise(arrivals_ns)]
    span_s = (arrivals_ns[-1] - arrivals_ns[0]) / NS_PER_S
    mean_s = statistics.fmean(periods_s)
    return RateStats(
        messages=len(arrivals_ns),
        window_s=window_s,
        rate_hz=(len(arrivals_ns) - 1) / span_s if span_s > 0 else math.inf,
        mean_period_s=mean_s,
        min_period_s=min(periods_s),
        max_period_s=max(periods_s),
        jitter_s=statistics.pstdev(periods_s, mu=mean_s),
        bytes_total=total,
        bytes_per_s=per_s,
    )


@dataclass(slots=True)
class _Arrivals:
    times_ns: list[int] = field(default_factory=list)
    sizes: list[int] = field(default_factory=list)


def measure_rates(
    bus: Bus,
    key_expr: str,
    *,
    duration_s: float,
    on_progress: Callable[[float, Mapping[str, int], int], None] | None = None,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> dict[str, RateStats]:
    """Listen on ``key_expr`` for ``duration_s``; the timing of each concrete key heard.

    ``on_progress(elapsed_s, messages_by_key_in_last_period, bytes_in_last_period)`` is
    called every second.
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    lock = threading.Lock()
    by_key: dict[str, _Arrivals] = {}

    def on_sample(sample: Sample) -> None:
        now_ns = clock.now_ns()  # stamped on arrival, before any queueing
        with lock:
            arrivals = by_key.get(sample.key)
            if arrivals is None:
                arrivals = by_key[sample.key] = _Arrivals()
            arrivals.times_ns.append(now_ns)
            arrivals.sizes.append(len(sample.payload))

    start_ns = clock.now_ns()
    end_ns = start_ns + round(duration_s * NS_PER_S)
    last_counts: dict[str, int] = {}
    last_bytes = 0
    with bus.subscribe(key_expr, on_sample):
        tick_ns = start_ns
        while not stop.is_set():
            tick_ns = min(tick_ns + round(PROGRESS_PERIOD_S * NS_PER_S), end_ns)
            if not clock.sleep_until(tick_ns, stop=stop):
                break
            if on_progress is not None and tick_ns < end_ns:
                with lock:
                    counts = {k: len(a.times_ns) for k, a in by_key.items()}
                    total_bytes = sum(sum(a.sizes) for a in by_key.values())
                recent = {k: n - last_counts.get(k, 0) for k, n in counts.items()}
                on_progress((tick_ns - start_ns) / NS_PER_S, recent, total_bytes - last_bytes)
                last_counts, last_bytes = counts, total_bytes
            if tick_ns >= end_ns:
                break
    window_s = (min(clock.now_ns(), end_ns) - start_ns) / NS_PER_S
    with lock:
        return {
            key: rate_stats(a.times_ns, a.sizes, window_s=window_s)
            for key, a in sorted(by_key.items())
        }


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value * 1e3:.1f}"


def format_rates(stats: Mapping[str, RateStats], keys: Keys) -> str:
    rows = [
        [
            _short(keys, key),
            str(s.messages),
            "-" if s.rate_hz is None else f"{s.rate_hz:.2f}",
            _ms(s.mean_period_s),
            _ms(s.min_period_s),
            _ms(s.max_period_s),
            _ms(s.jitter_s),
            _human_bytes(s.bytes_per_s) + "/s",
        ]
        for key, s in stats.items()
    ]
    headers = ["key", "messages", "rate_hz", "mean_ms", "min_ms", "max_ms", "jitter_ms", "bytes"]
    return "\n".join(_table(headers, rows))


# --- estop / release --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class EStopOutcome:
    """How an e-stop (or release) went.

    Attributes:
        engaged: what was asked.
        confirmed: the supervisor's state showed it took effect.
        state: the last supervisor state heard after the first message (None if none).
        reason: that state's reason.
        sent: EStop messages published.
        elapsed_s: from the first message to the confirmation (or the timeout).
    """

    engaged: bool
    confirmed: bool
    state: str | None
    reason: str
    sent: int
    elapsed_s: float


def _took_effect(state: SupervisorState, *, engaged: bool) -> bool:
    return (state.state == "estop") == engaged


def send_estop(
    bus: Bus,
    keys: Keys,
    *,
    engaged: bool,
    source: str,
    timeout_s: float,
    repeat_s: float = ESTOP_REPEAT_S,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
    signer: CommandSigner | None = None,
) -> EStopOutcome:
    """Publish ``EStop(engaged)`` every ``repeat_s`` until the supervisor's state confirms
    it, ``timeout_s`` passes, or ``stop`` is set.

    With ``signer`` each message is signed with the command key: anyone may engage
    the e-stop, but the supervisor releases it only on a signed message.
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    cond = threading.Condition()
    listening = False
    latest: SupervisorState | None = None

    def on_state(sample: Sample) -> None:
        nonlocal latest
        try:
            state = decode(SupervisorState, sample.payload)
        except CodecError as error:
            logger.warning("refused a supervisor state: %s", error)
            return
        with cond:
            if listening:  # a state from before the first e-stop message proves nothing
                latest = state
                cond.notify_all()

    def confirmed() -> bool:
        return latest is not None and _took_effect(latest, engaged=engaged)

    sent = 0
    with (
        bus.subscribe(keys.supervisor_state, on_state),
        bus.publisher(keys.estop, block_when_congested=True, urgent=True) as publisher,
    ):
        start_ns = clock.now_ns()
        deadline_ns = start_ns + round(timeout_s * NS_PER_S)
        repeat_ns = round(repeat_s * NS_PER_S)
        while True:
            with cond:
                listening = True
            message = EStop(
                seq=sent,
                stamp_ns=clock.wall_ns(),
                engaged=engaged,
                source=source,
                nonce=new_nonce(),  # each message new: a release counts once
            )
            payload = encode(message)
            publisher.put(signer.sign(payload) if signer is not None else payload)
            sent += 1
            next_ns = min(clock.now_ns() + repeat_ns, deadline_ns)
            with cond:
                while not confirmed() and not stop.is_set():
                    remaining_s = (next_ns - clock.now_ns()) / NS_PER_S
                    if remaining_s <= 0:
                        break
                    cond.wait(min(remaining_s, 0.05))
                done = confirmed()
                last = latest
            if done or stop.is_set() or clock.now_ns() >= deadline_ns:
                break
    return EStopOutcome(
        engaged=engaged,
        confirmed=done,
        state=None if last is None else last.state,
        reason="" if last is None else last.reason,
        sent=sent,
        elapsed_s=(clock.now_ns() - start_ns) / NS_PER_S,
    )


# --- goal ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class GoalOutcome:
    """How sending a goal went.

    Attributes:
        goal: what was sent.
        confirmed: the planner's status follows it (its ``goal_seq`` and ``goal_m``).
        status: that status when confirmed; else the last heard (None if none).
        sent: Goal messages published (repeats of one goal, same ``seq``).
        elapsed_s: from the first message to the confirmation (or the end of the wait).
    """

    goal: Goal
    confirmed: bool
    status: NavStatus | None
    sent: int
    elapsed_s: float

    @property
    def superseded(self) -> bool:
        """The planner follows a newer goal (a higher ``seq``) than this one."""
        return self.status is not None and self.status.goal_seq > self.goal.seq


def _follows(status: NavStatus, goal: Goal) -> bool:
    return status.goal_seq == goal.seq and status.goal_m == goal.position_m


def send_goal(
    bus: Bus,
    keys: Keys,
    *,
    goal: Goal,
    wait_s: float | None,
    repeat_s: float = GOAL_REPEAT_S,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> GoalOutcome:
    """Publish ``goal`` every ``repeat_s`` until the planner's status follows it, a newer
    goal supersedes it, ``wait_s`` passes or ``stop`` is set; ``wait_s`` None: publish it
    once and return unconfirmed.
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    cond = threading.Condition()
    latest: NavStatus | None = None

    def on_status(sample: Sample) -> None:
        nonlocal latest
        try:
            status = decode(NavStatus, sample.payload)
        except CodecError as error:
            logger.warning("refused a nav status: %s", error)
            return
        with cond:
            latest = status
            cond.notify_all()

    def settled() -> bool:
        return latest is not None and (_follows(latest, goal) or latest.goal_seq > goal.seq)

    payload = encode(goal)
    sent = 0
    with (
        bus.subscribe(keys.nav_status, on_status),
        bus.publisher(keys.goal, block_when_congested=True) as publisher,
    ):
        start_ns = clock.now_ns()
        deadline_ns = start_ns + round((wait_s or 0.0) * NS_PER_S)
        repeat_ns = round(repeat_s * NS_PER_S)
        while True:
            publisher.put(payload)
            sent += 1
            if wait_s is None:
                break
            next_ns = min(clock.now_ns() + repeat_ns, deadline_ns)
            with cond:
                while not settled() and not stop.is_set():
                    remaining_s = (next_ns - clock.now_ns()) / NS_PER_S
                    if remaining_s <= 0:
                        break
                    cond.wait(min(remaining_s, 0.05))
                done = settled()
            if done or stop.is_set() or clock.now_ns() >= deadline_ns:
                break
    with cond:
        last = latest
    return GoalOutcome(
        goal=goal,
        confirmed=last is not None and _follows(last, goal),
        status=last,
        sent=sent,
        elapsed_s=(clock.now_ns() - start_ns) / NS_PER_S,
    )


# --- sub-commands ------------------------------------------------------------------------------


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


def yaw_rad(text: str) -> float:
    value = finite_float(text)
    if not -math.pi <= value <= math.pi:
        raise argparse.ArgumentTypeError(f"{text} must be in [-pi, pi] rad")
    return value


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


def _add_common(p: argparse.ArgumentParser) -> None:
    add_connection_arguments(p)
    p.add_argument(
        "--robot", default=DEFAULT_ROBOT, help=f"robot name in the keys (default {DEFAULT_ROBOT})"
    )
    p.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})"
    )


_KEY_HELP = (
    "a full key (pvonav/r0/sensor/scan), a key under <prefix>/<robot> (sensor/scan), or a "
    "short name: scan, odometry, grid, proposal, route, cmd_vel, estop, state, ground_truth, "
    "goal, nav_status, stats"
)


def _add_goal_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "goal",
        help="send the robot to a point",
        description="Publish a Goal at (X, Y) m on nav/goal every "
        f"{GOAL_REPEAT_S:g} s until the planner's nav/status follows it or --wait-s passes; "
        "print that status; exit 1 if it was not confirmed. Its seq is the wall clock in ns, "
        "so a later command wins. The map and odom frames are the same frame: pvonav has no "
        "localisation.",
    )
    p.add_argument("x_m", metavar="X", type=finite_float, help="goal x in metres")
    p.add_argument("y_m", metavar="Y", type=finite_float, help="goal y in metres")
    p.add_argument(
        "--yaw",
        dest="yaw_rad",
        metavar="RAD",
        type=yaw_rad,
        help="heading wanted at the goal, in [-pi, pi] rad (default: any; logged by the "
        "planner, which does not turn to it)",
    )
    p.add_argument(
        "--frame",
        choices=GOAL_FRAMES,
        default="odom",
        help="frame of X and Y (default odom; map is the same frame)",
    )
    _add_common(p)
    p.add_argument(
        "--source",
        help="who asks, for the planner's log (default pvonav-cli@<host>:<pid>)",
    )
    wait = p.add_mutually_exclusive_group()
    wait.add_argument(
        "--wait-s",
        type=positive_float,
        default=3.0,
        help="give up without confirmation after this long (default 3)",
    )
    wait.add_argument(
        "--no-wait",
        action="store_true",
        help="publish the goal once and return without waiting for the planner",
    )


def add_tool_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``list``, ``echo``, ``hz``, ``estop``, ``release`` and ``goal`` to a sub-parser set."""
    p = sub.add_parser(
        "list",
        help="services alive, keys heard and the navigation status of a running stack",
        description="Listen for --duration-s: print the services whose liveliness token is "
        "up, every key heard under <prefix>/<robot>/** with its message type, count, rate "
        "and bytes/s, and the latest navigation status (nav/status) when one was heard.",
    )
    _add_common(p)
    p.add_argument(
        "--duration-s", type=positive_float, default=2.0, help="how long to listen (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead")

    p = sub.add_parser(
        "echo",
        help="decode and print the messages on a key",
        description="Print each message on KEY decoded (arrays summarised by dtype, shape, "
        "min and max). cmd_vel payloads start with the supervisor's 32-byte HMAC tag: it is "
        "stripped, and checked only with --command-key-file. Stops after --count messages or "
        "--duration-s, whichever comes first.",
    )
    p.add_argument("key", metavar="KEY", help=_KEY_HELP + "; wildcards (stats/*) allowed")
    _add_common(p)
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

    p = sub.add_parser(
        "hz",
        help="rate, period, jitter and bandwidth of the messages on a key",
        description="Listen on KEY for --duration-s; print a progress line every second and, "
        "at the end, per concrete key: messages, rate (Hz), mean/min/max period and jitter "
        "(standard deviation of the period) in ms, and bytes/s.",
    )
    p.add_argument("key", metavar="KEY", help=_KEY_HELP + "; wildcards (sensor/*, **) allowed")
    _add_common(p)
    p.add_argument(
        "--duration-s", type=positive_float, default=5.0, help="how long to listen (default 5)"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the result as one JSON object (progress lines go to stderr)",
    )

    for name, engaged in (("estop", True), ("release", False)):
        effect = "state estop" if engaged else "any state but estop"
        note = (
            ""
            if engaged
            else " Releasing does not resume motion by itself: the supervisor brakes, then "
            "waits for fresh valid proposals."
        )
        p = sub.add_parser(
            name,
            help="engage the e-stop" if engaged else "release the e-stop",
            description=f"Publish EStop(engaged={engaged}) every {ESTOP_REPEAT_S:g} s until "
            f"the supervisor's state shows it took effect ({effect}) or --timeout-s passes; "
            f"exit 1 if it was not confirmed.{note}",
        )
        _add_common(p)
        p.add_argument(
            "--source",
            help="who asks, for the supervisor's log (default pvonav-cli@<host>:<pid>)",
        )
        p.add_argument(
            "--command-key-file",
            type=Path,
            help="the stack's command key: the supervisor releases the e-stop only on a "
            "message signed with it (default: command.key of the credentials found, which a "
            "local pvonav up's are)" + ("" if not engaged else "; not needed to engage"),
        )
        p.add_argument(
            "--timeout-s",
            type=positive_float,
            default=5.0,
            help="give up without confirmation after this long (default 5)",
        )

    _add_goal_parser(sub)


@contextmanager
def _interruptible() -> Iterator[threading.Event]:
    """Ctrl-C / SIGTERM set the event (a second one exits at once), in the main thread."""
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        with StopSignals(stop):
            yield stop
    else:
        yield stop


def _print(text: str, *, file: TextIO | None = None) -> None:
    print(text, file=file or sys.stdout, flush=True)


def _run(body: Callable[[], int]) -> int:
    try:
        return body()
    except ToolError as error:
        _print(f"pvonav: {error}", file=sys.stderr)
        return error.exit_code


def cmd_list(args: argparse.Namespace) -> int:
    def body() -> int:
        keys = _keys_of(args)
        with open_tool_bus(args) as bus, _interruptible() as stop:
            result = collect_list(bus, keys, duration_s=args.duration_s, stop=stop)
        if args.json:
            _print(json.dumps(result.as_json(), allow_nan=False))
        else:
            _print(format_list(result, keys))
        if not result.services and not result.keys:
            _print(f"pvonav: {_nothing_heard(args)}", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK

    return _run(body)


def cmd_echo(args: argparse.Namespace) -> int:
    def body() -> int:
        keys = _keys_of(args)
        key_expr = resolve_key(keys, args.key)
        signer = None
        if args.command_key_file is not None:
            try:
                signer = CommandSigner(load_key(args.command_key_file))
            except ValueError as error:
                raise ToolError(str(error), exit_code=EXIT_BAD_ARGS) from None

        def show(record: EchoRecord) -> None:
            if args.json:
                _print(json.dumps(record.as_json(), allow_nan=False))
            else:
                _print(record.as_text(keys))

        with open_tool_bus(args) as bus, _interruptible() as stop:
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
            _print(f"pvonav: no message on {key_expr} in {args.duration_s:g} s", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK

    return _run(body)


def cmd_hz(args: argparse.Namespace) -> int:
    def body() -> int:
        keys = _keys_of(args)
        key_expr = resolve_key(keys, args.key)
        progress_out = sys.stderr if args.json else sys.stdout

        def progress(elapsed_s: float, recent: Mapping[str, int], recent_bytes: int) -> None:
            total = sum(recent.values())
            if len(recent) == 1:
                (key,) = recent
                text = f"{_short(keys, key)}: {total} messages, {total / PROGRESS_PERIOD_S:.1f} Hz"
            else:
                text = f"{total} messages on {len(recent)} keys"
            rate = _human_bytes(recent_bytes / PROGRESS_PERIOD_S)
            _print(f"[{elapsed_s:5.1f} s] {text}, {rate}/s", file=progress_out)

        with open_tool_bus(args) as bus, _interruptible() as stop:
            stats = measure_rates(
                bus, key_expr, duration_s=args.duration_s, on_progress=progress, stop=stop
            )
        if args.json:
            out = {"key_expr": key_expr, "keys": {k: s.as_json() for k, s in stats.items()}}
            _print(json.dumps(out, allow_nan=False))
        elif stats:
            _print(f"{key_expr}:")
            _print(format_rates(stats, keys))
        if not stats:
            _print(f"pvonav: no message on {key_expr} in {args.duration_s:g} s", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK

    return _run(body)


def _release_signer(args: argparse.Namespace, *, engaged: bool) -> CommandSigner | None:
    """The command key that signs an e-stop message: ``--command-key-file``, else the one in
    the credentials the session found; an engage needs none, a release does."""
    path = args.command_key_file
    found = getattr(args, "found_credentials", None)
    if path is None and found is not None and found.command_key_file.is_file():
        path = found.command_key_file
    if path is None:
        if engaged:
            return None
        raise ToolError(
            "no command key to sign the release with: give --command-key-file FILE or "
            "--credentials DIR (a local pvonav up's are found by themselves)",
            exit_code=EXIT_BAD_ARGS,
        )
    try:
        return CommandSigner(load_key(path))
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_ARGS) from None


def _estop_command(*, engaged: bool) -> Callable[[argparse.Namespace], int]:
    def command(args: argparse.Namespace) -> int:
        def body() -> int:
            keys = _keys_of(args)
            source = args.source or f"pvonav-cli@{socket.gethostname()}:{os.getpid()}"
            with open_tool_bus(args) as bus, _interruptible() as stop:
                outcome = send_estop(
                    bus,
                    keys,
                    engaged=engaged,
                    source=source[:256],
                    timeout_s=args.timeout_s,
                    stop=stop,
                    signer=_release_signer(args, engaged=engaged),
                )
            what = "e-stop engaged" if engaged else "e-stop released"
            if outcome.confirmed:
                _print(
                    f"{what}: supervisor state {outcome.state} ({outcome.reason}) after "
                    f"{outcome.elapsed_s:.2f} s, {outcome.sent} message(s) sent"
                )
                return EXIT_OK
            heard = (
                f"last state heard: {outcome.state} ({outcome.reason})"
                if outcome.state is not None
                else "no supervisor state heard: is the supervisor running, with this "
                "--prefix and --robot?"
            )
            _print(
                f"pvonav: {what} NOT confirmed after {outcome.elapsed_s:.1f} s "
                f"({outcome.sent} message(s) sent); {heard}",
                file=sys.stderr,
            )
            return EXIT_FAILED

        return _run(body)

    return command


def cmd_goal(args: argparse.Namespace) -> int:
    def body() -> int:
        keys = _keys_of(args)
        source = args.source or f"pvonav-cli@{socket.gethostname()}:{os.getpid()}"
        clock = SystemClock()
        now_ns = clock.wall_ns()
        goal = Goal(
            seq=now_ns,  # a later command's is higher: the planner follows the newest
            stamp_ns=now_ns,
            frame_id=args.frame,
            position_m=(args.x_m, args.y_m),
            yaw_rad=args.yaw_rad,
            source=source[:256],
        )
        wait_s = None if args.no_wait else args.wait_s
        with open_tool_bus(args) as bus, _interruptible() as stop:
            outcome = send_goal(bus, keys, goal=goal, wait_s=wait_s, clock=clock, stop=stop)
        where = f"goal ({args.x_m:g}, {args.y_m:g}) m in {args.frame} (seq {goal.seq})"
        if wait_s is None:
            _print(f"{where} sent, not waiting for the planner")
            return EXIT_OK
        if outcome.confirmed:
            assert outcome.status is not None
            _print(
                f"{where} followed after {outcome.elapsed_s:.2f} s, {outcome.sent} message(s) "
                f"sent: {format_nav_status(outcome.status)}"
            )
            return EXIT_OK
        status = outcome.status
        if outcome.superseded:
            assert status is not None
            heard = f"the planner follows a newer goal: {format_nav_status(status)}"
        elif status is not None:
            heard = f"last nav status heard: {format_nav_status(status)}"
        else:
            heard = "no nav status heard: is the planner running, with this --prefix and --robot?"
        _print(
            f"pvonav: {where} NOT confirmed after {outcome.elapsed_s:.1f} s "
            f"({outcome.sent} message(s) sent); {heard}",
            file=sys.stderr,
        )
        return EXIT_FAILED

    return _run(body)


TOOL_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "list": cmd_list,
    "echo": cmd_echo,
    "hz": cmd_hz,
    "estop": _estop_command(engaged=True),
    "release": _estop_command(engaged=False),
    "goal": cmd_goal,
}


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


if __name__ == "__main__":
    sys.exit(main())
