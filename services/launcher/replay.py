"""``pvonav replay FILE.mcap``: republish a recording (:mod:`shared.recording`) on the bus.

The recorded pvonav messages go out with their original spacing in ``log_time``,
scaled by ``--rate``, under the recorded keys or re-rooted with
``--prefix``/``--robot``; ``--only`` picks channels (keys as the tools take them,
:func:`shared.tool_cli.resolve_key`). ``--lockstep`` replays the sensors of a
lockstep run step by step: odometry ``k``, then scan ``k``, then it waits for the
proposal whose ``scan_seq`` is ``k`` before step ``k + 1``: an estimator and a
planner fed this way see exactly what they saw in the recorded run.

It joins as the identity ``sensors`` unless ``--identity``. A progress line every
second on stderr and a summary at the end. Exit status (:mod:`shared.exit_codes`):
0 on success, 1 when the job could not be done, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from shared.bus import Bus, Publisher, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from shared.keys import Keys
from shared.messages import CodecError, LaserScan, Odometry, Proposal, decode
from shared.recording import RecordedMessage, iter_recording, read_metadata, recorded_keys
from shared.tool_cli import (
    ToolError,
    add_connection_arguments,
    interruptible,
    open_bus,
    positive_float,
    resolve_key,
    tool_command,
)

__all__ = [
    "ProgressCallback",
    "ReplayStats",
    "add_parser",
    "cmd",
    "only_keys",
    "remap_key",
    "replay_lockstep",
    "replay_timed",
]

PROGRESS_PERIOD_S = 1.0
_MIB = 1 << 20


def remap_key(key: str, *, source_root: str, target_root: str) -> str:
    """``key`` moved from under ``source_root`` to under ``target_root``."""
    if key == source_root or key.startswith(source_root + "/"):
        return target_root + key[len(source_root) :]
    return key


# --- replay --------------------------------------------------------------------------


@dataclass(slots=True)
class ReplayStats:
    messages: int = 0
    bytes_sent: int = 0
    steps: int = 0
    late_max_ms: float = 0.0
    by_key: Counter[str] = field(default_factory=Counter)

    def line(self) -> str:
        return f"replayed {self.messages} messages, {self.bytes_sent / _MIB:.1f} MB" + (
            f", {self.steps} steps" if self.steps else ""
        )

    def summary(self) -> dict[str, object]:
        return {
            "messages": self.messages,
            "bytes": self.bytes_sent,
            "steps": self.steps,
            "late_max_ms": round(self.late_max_ms, 3),
            "by_key": dict(sorted(self.by_key.items())),
        }


class _Publishers:
    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._pubs: dict[str, Publisher] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._bus.publisher(key)
        pub.put(payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.close()


ProgressCallback = Callable[[ReplayStats], None]


def replay_timed(
    bus: Bus,
    messages: Iterator[RecordedMessage],
    *,
    rate: float,
    remap: Callable[[str], str],
    stop: threading.Event,
    clock: Clock | None = None,
    progress: ProgressCallback | None = None,
) -> ReplayStats:
    """Publish each message at its recorded ``log_time`` offset divided by ``rate``."""
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    clock = clock or SystemClock()
    stats = ReplayStats()
    publishers = _Publishers(bus)
    first_log_ns: int | None = None
    start_ns = clock.now_ns()
    next_progress_ns = start_ns + round(PROGRESS_PERIOD_S * NS_PER_S)
    try:
        for message in messages:
            if first_log_ns is None:
                first_log_ns = message.log_time_ns
            due_ns = start_ns + round((message.log_time_ns - first_log_ns) / rate)
            if not clock.sleep_until(due_ns, stop=stop):
                break
            stats.late_max_ms = max(stats.late_max_ms, (clock.now_ns() - due_ns) / 1e6)
            key = remap(message.key)
            publishers.put(key, message.payload)
            stats.messages += 1
            stats.bytes_sent += len(message.payload)
            stats.by_key[key] += 1
            if progress is not None and clock.now_ns() >= next_progress_ns:
                progress(stats)
                next_progress_ns += round(PROGRESS_PERIOD_S * NS_PER_S)
    finally:
        publishers.close()
    return stats


def replay_lockstep(
    bus: Bus,
    messages: Iterator[RecordedMessage],
    *,
    recorded_keys: Keys,
    target_keys: Keys,
    stop: threading.Event,
    step_timeout_s: float = 10.0,
    first_step_timeout_s: float = 60.0,
    resend_after_s: float = 2.0,
    progress: ProgressCallback | None = None,
) -> tuple[ReplayStats, dict[int, Proposal]]:
    """Replay odometry and scans step by step, waiting for each step's proposal.

    Step ``k`` publishes the recorded odometry of ``seq`` ``k``, then the scan
    of ``seq`` ``k``, then waits for a proposal with ``scan_seq == k`` on
    ``target_keys.proposal``. A step whose proposal has not come after
    ``resend_after_s`` is sent again (a publisher's first messages may go out
    before the route to a new subscriber is known; the estimator refuses a scan
    it already has). Returns the stats and the proposals by ``scan_seq``.

    Raises:
        ToolError: no proposal for a step within its timeout.
    """
    odometry: dict[int, bytes] = {}
    scans: list[tuple[int, bytes]] = []
    for message in messages:
        if message.key == recorded_keys.odometry:
            odometry[decode(Odometry, message.payload).seq] = message.payload
        elif message.key == recorded_keys.scan:
            scans.append((decode(LaserScan, message.payload).seq, message.payload))
    proposals: dict[int, Proposal] = {}
    cond = threading.Condition()

    def on_proposal(sample: Sample) -> None:
        try:
            proposal = decode(Proposal, sample.payload)
        except CodecError:
            return
        with cond:
            proposals.setdefault(proposal.scan_seq, proposal)
            cond.notify_all()

    stats = ReplayStats()
    next_progress_s = time.monotonic() + PROGRESS_PERIOD_S
    with (
        bus.subscribe(target_keys.proposal, on_proposal),
        bus.publisher(target_keys.odometry) as odometry_pub,
        bus.publisher(target_keys.scan) as scan_pub,
    ):
        for index, (seq, scan) in enumerate(scans):
            if stop.is_set():
                break
            timeout_s = first_step_timeout_s if index == 0 else step_timeout_s
            deadline_s = time.monotonic() + timeout_s
            answered = False
            while not answered and not stop.is_set():
                pose = odometry.get(seq)
                if pose is not None:
                    odometry_pub.put(pose)
                    stats.messages += 1
                    stats.bytes_sent += len(pose)
                    stats.by_key[target_keys.odometry] += 1
                scan_pub.put(scan)
                stats.messages += 1
                stats.bytes_sent += len(scan)
                stats.by_key[target_keys.scan] += 1
                resend_s = min(deadline_s, time.monotonic() + resend_after_s)
                with cond:
                    while seq not in proposals and time.monotonic() < resend_s:
                        if stop.is_set():
                            break
                        cond.wait(min(0.1, max(0.0, resend_s - time.monotonic())))
                    answered = seq in proposals
                if not answered and time.monotonic() >= deadline_s:
                    raise ToolError(f"no proposal for scan {seq} within {timeout_s:g} s")
            stats.steps += 1
            if progress is not None and time.monotonic() >= next_progress_s:
                progress(stats)
                next_progress_s += PROGRESS_PERIOD_S
    with cond:
        return stats, dict(proposals)


# --- command line --------------------------------------------------------------------


def only_keys(text: str, keys: Keys) -> list[str]:
    """The keys of ``--only``: comma-separated, each as :func:`shared.tool_cli.resolve_key`
    takes it (under the recorded robot's root).

    Raises:
        ToolError: a key that is no valid key expression (exit 2).
    """
    return [resolve_key(keys, item) for item in text.split(",") if item.strip()]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``replay`` to a sub-parser set (run it with :func:`cmd`)."""
    p = sub.add_parser(
        "replay",
        help="republish an MCAP recording with its original timing",
        description="Publish the recorded messages with their log-time spacing scaled by "
        "--rate (2 = twice as fast), under the recorded keys or re-rooted with --prefix/"
        "--robot. --lockstep replays scan and odometry step by step, waiting for each "
        "step's proposal.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    add_connection_arguments(p)
    p.add_argument("--rate", type=positive_float, default=1.0, help="speed factor (default 1)")
    p.add_argument(
        "--only",
        help="comma-separated keys to replay: full keys, keys under the robot's root "
        "(sensor/scan) or short names (scan, odometry, grid, proposal, route, cmd_vel, estop, "
        "state, ground_truth)",
    )
    p.add_argument("--robot", help="publish under this robot (default: the recorded one)")
    p.add_argument("--prefix", help="publish under this prefix (default: the recorded one)")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="odometry k, scan k, wait for the proposal with scan_seq k, next step",
    )
    p.add_argument(
        "--step-timeout-s",
        type=positive_float,
        default=10.0,
        help="--lockstep: give up when a step's proposal takes longer (default 10)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _progress_printer() -> ProgressCallback:
    def show(stats: ReplayStats) -> None:
        _stderr(stats.line())

    return show


@tool_command
def cmd(args: argparse.Namespace) -> int:
    """``pvonav replay``: the exit status."""
    if not args.file.is_file():
        raise ToolError(f"{args.file}: no such file", exit_code=EXIT_BAD_INPUT)
    try:
        recorded = recorded_keys(read_metadata(args.file))
        target = Keys(
            prefix=args.prefix or recorded.prefix,
            robot=args.robot or recorded.robot,
        )
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_INPUT) from None
    only = only_keys(args.only, recorded) if args.only else None
    if args.lockstep:
        only = [recorded.odometry, recorded.scan]
    with (
        interruptible() as stop,
        open_bus(args, keys=target, identity="sensors", log_refusals=0) as bus,
    ):
        messages = iter_recording(args.file, keys=only)
        progress = _progress_printer()
        if args.lockstep:
            stats, _ = replay_lockstep(
                bus,
                messages,
                recorded_keys=recorded,
                target_keys=target,
                stop=stop,
                step_timeout_s=args.step_timeout_s,
                progress=progress,
            )
        else:
            stats = replay_timed(
                bus,
                messages,
                rate=args.rate,
                remap=lambda k: remap_key(k, source_root=recorded.root, target_root=target.root),
                stop=stop,
                progress=progress,
            )
    _stderr(stats.line() + (" (interrupted)" if stop.is_set() else ""))
    if args.json:
        print(json.dumps({"file": str(args.file), **stats.summary()}), flush=True)
    return EXIT_OK
