"""``pvonav record OUT.mcap`` (or ``python -m services.recorder OUT.mcap``): the recorder's
process: every key of a robot into MCAP files, one run a file.

It joins the stack's router as a tool does (:mod:`shared.tool_cli`: a client of
``--connect``, as the identity ``observer`` unless ``--identity``), subscribes to
``<prefix>/<robot>/**`` and watches ``<root>/alive/*``, hands each sample and token
to the writer (:class:`services.recorder.writer.Recorder`), then declares the
liveliness token ``<root>/alive/recorder`` (:data:`shared.recording.RECORDER_TOKEN`)
so that a launcher can wait for it before starting a run. What the file holds is the
contract of :mod:`shared.recording`; the Foxglove view beside it
(:mod:`services.recorder.foxglove_view`) needs foxglove-sdk (``pvonav[viz]``), and
without it, or with ``--no-foxglove``, the file holds the pvonav channels only.

A new run (the stack's services all gone and back, or the simulator starting over)
goes to ``OUT.run2.mcap``, ``OUT.run3.mcap``, ... (``--new-run split``, the
default; a line on stderr says so), or the recorder stops there (``--new-run
stop``). SIGINT or SIGTERM (or ``--duration-s``) finalise the file. A progress line
every second on stderr, a summary at the end (``--json``: one JSON line on stdout).
Exit status (:mod:`shared.exit_codes`): 0 on success, 1 when the job could not be
done (no router, the file could not be written), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from services.recorder import foxglove_view
from services.recorder.config import COMPRESSIONS, MIB, NEW_RUN_ACTIONS, RecorderConfig
from services.recorder.writer import Recorder
from shared.clock import NS_PER_S, SystemClock
from shared.exit_codes import EXIT_FAILED, EXIT_OK
from shared.logs import init_logging
from shared.recording import RECORDER_TOKEN, recording_metadata, run_path
from shared.scenario import INPUT_MODES
from shared.tool_cli import (
    add_connection_arguments,
    add_robot_arguments,
    interruptible,
    join,
    keys_from_args,
    positive_float,
    positive_int,
    session_from_args,
    tool_command,
)

__all__ = ["add_parser", "build_parser", "cmd", "main"]

SERVICE = "recorder"
PROGRESS_PERIOD_S = 1.0
_DEFAULTS = RecorderConfig()
DESCRIPTION = (
    "Subscribe to <prefix>/<robot>/** and write each key as an MCAP channel "
    "(msgpack messages, jsonschema schemas named after the message type; cmd_vel keeps "
    "its 32-byte HMAC tag in front) for pvonav replay and report, and beside them the "
    "viewer's Foxglove topics (/pvonav/grid, /pvonav/scan, ...: Foxglove's protobuf "
    "schemas; needs pvonav[viz]) so that Foxglove opens the file. One run a file: when "
    "the stack's services all leave or the simulator starts over, the next run goes to "
    "OUT.run2.mcap, ... (--new-run). Stops on Ctrl-C/SIGTERM (the file is finalised) or "
    "after --duration-s; a progress line every second on stderr."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The recorder's flags (the same for ``pvonav record`` and ``python -m services.recorder``)."""
    p.add_argument("out", type=Path, metavar="OUT.mcap", help="file to write")
    add_connection_arguments(p)
    add_robot_arguments(p)
    p.add_argument("--duration-s", type=positive_float, help="stop after this long")
    p.add_argument("--scenario", help="scenario name or path, stored in the file's metadata")
    p.add_argument("--input", choices=INPUT_MODES, help="input mode, stored too")
    p.add_argument(
        "--chunk-kib",
        type=positive_int,
        default=_DEFAULTS.chunk_bytes // 1024,
        help="MCAP chunk size in KiB (default 64): a hard kill loses at most one chunk",
    )
    p.add_argument("--compression", choices=COMPRESSIONS, default=_DEFAULTS.compression)
    p.add_argument(
        "--queue-mib",
        type=positive_int,
        default=_DEFAULTS.max_queue_bytes // MIB,
        help="writer queue bound in MiB (default 256); messages beyond it are dropped",
    )
    p.add_argument(
        "--new-run",
        choices=NEW_RUN_ACTIONS,
        default=_DEFAULTS.new_run,
        help="when a new run starts: split (default) records it into OUT.run2.mcap, "
        "OUT.run3.mcap, ...; stop ends the recording there",
    )
    p.add_argument(
        "--no-foxglove",
        action="store_true",
        help="write the pvonav channels only (without foxglove-sdk, the default too)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``record`` to a sub-parser set (``pvonav record``; run it with :func:`cmd`)."""
    p = sub.add_parser(
        "record",
        help="record every key of a robot into an MCAP file, one run a file",
        description=DESCRIPTION,
    )
    add_arguments(p)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.recorder", description=DESCRIPTION)
    add_arguments(parser)
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    return parser


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _foxglove_wanted(args: argparse.Namespace) -> bool:
    if args.no_foxglove:
        return False
    if not foxglove_view.foxglove_available():
        _stderr(
            "pvonav record: foxglove-sdk is not installed: recording the pvonav channels "
            "only (install pvonav[viz] for the Foxglove topics)"
        )
        return False
    return True


@tool_command
def cmd(args: argparse.Namespace) -> int:
    """``pvonav record``: record until a signal, ``--duration-s`` or (``--new-run stop``) the
    next run; the exit status."""
    keys = keys_from_args(args)
    clock = SystemClock()
    metadata = recording_metadata(
        keys, started_wall_ns=clock.wall_ns(), scenario=args.scenario, input_mode=args.input
    )
    config = RecorderConfig(
        chunk_bytes=args.chunk_kib * 1024,
        compression=args.compression,
        max_queue_bytes=args.queue_mib * MIB,
        foxglove=_foxglove_wanted(args),
        new_run=args.new_run,
    )
    files = [args.out]

    def next_run_output(run: int) -> IO[bytes]:
        path = run_path(args.out, run)
        files.append(path)
        return path.open("wb")

    stop = threading.Event()

    def on_new_run(run: int, reason: str) -> None:
        if config.new_run == "split":
            _stderr(f"new run ({reason}): recording run {run} into {run_path(args.out, run)}")
        else:
            _stderr(f"new run ({reason}): stopping (--new-run stop)")
            stop.set()

    with interruptible(stop):
        session = session_from_args(args, keys=keys, identity="observer")
        bus = join(session, keys=keys, log_refusals=0)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        # A chunk (64 KiB) outgrows the file buffer and reaches the kernel as soon as it
        # is finished, and the recorder flushes every second: a hard kill loses ~1 s at most.
        with (
            bus,
            args.out.open("wb") as stream,
            Recorder(
                stream,
                keys=keys,
                metadata=metadata,
                config=config,
                clock=clock,
                next_run_output=next_run_output if config.new_run == "split" else None,
                on_new_run=on_new_run,
            ) as recorder,
            bus.watch_liveliness(keys.liveliness_all, recorder.on_token),
            bus.subscribe(keys.all, recorder.offer),
            bus.declare_liveliness(keys.liveliness(RECORDER_TOKEN)),
        ):
            _stderr(
                f"recording {keys.all} into {args.out}"
                + (" (with the Foxglove topics)" if config.foxglove else "")
            )
            started_ns = clock.now_ns()
            end_ns = (
                None if args.duration_s is None else started_ns + round(args.duration_s * NS_PER_S)
            )
            next_ns = started_ns + round(PROGRESS_PERIOD_S * NS_PER_S)
            while not stop.is_set() and recorder.error is None:
                deadline_ns = next_ns if end_ns is None else min(next_ns, end_ns)
                clock.sleep_until(deadline_ns, stop=stop)
                if end_ns is not None and clock.now_ns() >= end_ns:
                    break
                if clock.now_ns() >= next_ns:
                    _stderr(recorder.stats().line())
                    next_ns += round(PROGRESS_PERIOD_S * NS_PER_S)
    stats = recorder.stats()
    if recorder.error is not None:
        _stderr(f"pvonav: writing {args.out} failed: {recorder.error}")
        return EXIT_FAILED
    _stderr(stats.line() + f" into {', '.join(str(f) for f in files)} (finalised)")
    if args.json:
        summary = {"file": str(args.out), "files": [str(f) for f in files], **stats.summary()}
        print(json.dumps(summary, allow_nan=False), flush=True)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.recorder OUT.mcap ...``: the same as ``pvonav record``."""
    args = build_parser().parse_args(argv)
    init_logging(SERVICE, level=str(args.log_level).upper())
    return cmd(args)
