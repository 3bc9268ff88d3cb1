"""``pvonav hz KEY``: rate, mean/min/max period, jitter (standard deviation of the period) and
bytes/s per concrete key; a progress line every second, a table at the end."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields

from services.launcher.tools.show import human_bytes, short_key, summarise
from shared.bus import Bus, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.exit_codes import EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.text_table import table_lines
from shared.tool_cli import (
    KEY_HELP,
    add_connection_arguments,
    add_robot_arguments,
    interruptible,
    keys_from_args,
    open_bus,
    positive_float,
    resolve_key,
    tool_command,
)

__all__ = ["RateStats", "add_parser", "cmd", "format_rates", "measure_rates", "rate_stats"]

PROGRESS_PERIOD_S = 1.0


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
            short_key(keys, key),
            str(s.messages),
            "-" if s.rate_hz is None else f"{s.rate_hz:.2f}",
            _ms(s.mean_period_s),
            _ms(s.min_period_s),
            _ms(s.max_period_s),
            _ms(s.jitter_s),
            human_bytes(s.bytes_per_s) + "/s",
        ]
        for key, s in stats.items()
    ]
    headers = ["key", "messages", "rate_hz", "mean_ms", "min_ms", "max_ms", "jitter_ms", "bytes"]
    return "\n".join(table_lines(headers, rows))


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "hz",
        help="rate, period, jitter and bandwidth of the messages on a key",
        description="Listen on KEY for --duration-s; print a progress line every second and, "
        "at the end, per concrete key: messages, rate (Hz), mean/min/max period and jitter "
        "(standard deviation of the period) in ms, and bytes/s.",
    )
    p.add_argument("key", metavar="KEY", help=KEY_HELP + "; wildcards (sensor/*, **) allowed")
    add_connection_arguments(p)
    add_robot_arguments(p)
    p.add_argument(
        "--duration-s", type=positive_float, default=5.0, help="how long to listen (default 5)"
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the result as one JSON object (progress lines go to stderr)",
    )


@tool_command
def cmd(args: argparse.Namespace) -> int:
    keys = keys_from_args(args)
    key_expr = resolve_key(keys, args.key)
    progress_out = sys.stderr if args.json else sys.stdout

    def progress(elapsed_s: float, recent: Mapping[str, int], recent_bytes: int) -> None:
        total = sum(recent.values())
        if len(recent) == 1:
            (key,) = recent
            text = f"{short_key(keys, key)}: {total} messages, {total / PROGRESS_PERIOD_S:.1f} Hz"
        else:
            text = f"{total} messages on {len(recent)} keys"
        rate = human_bytes(recent_bytes / PROGRESS_PERIOD_S)
        print(f"[{elapsed_s:5.1f} s] {text}, {rate}/s", file=progress_out, flush=True)

    with open_bus(args, keys=keys, identity="observer") as bus, interruptible() as stop:
        stats = measure_rates(
            bus, key_expr, duration_s=args.duration_s, on_progress=progress, stop=stop
        )
    if args.json:
        out = {"key_expr": key_expr, "keys": {k: s.as_json() for k, s in stats.items()}}
        print(json.dumps(out, allow_nan=False), flush=True)
    elif stats:
        print(f"{key_expr}:", flush=True)
        print(format_rates(stats, keys), flush=True)
    if not stats:
        print(
            f"pvonav: no message on {key_expr} in {args.duration_s:g} s",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_FAILED
    return EXIT_OK
