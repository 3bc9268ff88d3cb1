"""``pvonav bench``: the kernels against their slow references (:mod:`services.launcher.bench`),
or, with ``--stack``, ``--scale`` or ``--trust``, the stack's latency, its growth, and what
sealing costs (:mod:`~services.launcher.bench_stack`, :mod:`~services.launcher.bench_scale`,
:mod:`~services.launcher.bench_trust`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.exit_codes import EXIT_BAD_INPUT

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark the BOF step and the PVO against their slow references",
        description=(
            "Prints a table of medians and writes JSON: BOF step (predict, update, cluster) at "
            "128x128x81 and 256x256x81; PVO over a 5x5 window and the full 21x21 map, T = 5, "
            "16 objects, and the window again at T = 10 and 15 (a longer horizon's cost); each "
            "against the slow reference on a grid where it finishes. --stack, --scale and "
            "--trust measure the stack instead."
        ),
    )
    p.add_argument(
        "--out",
        type=Path,
        help="JSON output file (default out/bench.json; with --stack, out/bench_stack.json; "
        "with --scale, out/bench_scale.json; with --trust, out/bench_trust.json)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument(
        "--repeats",
        type=int,
        default=30,
        help="timed repetitions per case (with --stack: per kernel; default 30)",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--stack",
        action="store_true",
        help="instead, the whole stack as processes in realtime (laser input, 128x128x81 grid): "
        "scan-to-command latency, per-hop latency and CPU per service at each --rates-hz, "
        "beside its floor measured in the same run (the same four processes echoing, no "
        "compute) and the kernels' medians, with the ratios",
    )
    mode.add_argument(
        "--scale",
        action="store_true",
        help="instead, how the stack's cost grows: from a base (grid 128, T = 5, 4 objects, "
        "1 robot) one factor at a time (grid 256/512, T = 10/15, 16/64 objects, 2/4 robots' "
        "stacks on one router): latency, grid hop and CPU per service per case",
    )
    mode.add_argument(
        "--trust",
        action="store_true",
        help="instead, what sealing and checking cost per message (grid, scan, proposal, "
        "cmd_vel): medians in microseconds",
    )
    p.add_argument(
        "--rates-hz",
        type=float,
        nargs="+",
        metavar="HZ",
        help="with --stack: scan rates, one run each (default 10 20); with --scale: the one "
        "rate of every case (default 10)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        help="measured seconds per rate with --stack (default 10), per case with --scale "
        "(default 3)",
    )
    p.add_argument(
        "--cases",
        nargs="+",
        metavar="NAME",
        help="with --scale: only these cases (default all: base grid256 grid512 T10 T15 "
        "objects16 objects64 robots2 robots4)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="torch device of the kernels (cpu, cuda, cuda:N; default cpu); the slow "
        "references stay on the CPU. Not with --stack, --scale or --trust",
    )


def cmd(args: argparse.Namespace) -> int:
    if args.cases is not None and not args.scale:
        print("pvonav bench: --cases goes with --scale", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.device != "cpu" and (args.stack or args.scale or args.trust):
        print(
            "pvonav bench: --device is for the kernels, not --stack/--scale/--trust",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    if args.trust:
        from services.launcher.bench_trust import run_trust_bench

        return run_trust_bench(
            out=args.out or Path("out/bench_trust.json"), repeats=max(args.repeats, 50)
        )
    if args.scale:
        from services.launcher.bench_scale import (
            DEFAULT_DURATION_S,
            DEFAULT_RATE_HZ,
            run_scale_bench,
        )

        rates = args.rates_hz or [DEFAULT_RATE_HZ]
        if len(rates) != 1:
            print(f"pvonav bench --scale: one rate, got {rates}", file=sys.stderr)
            return EXIT_BAD_INPUT
        return run_scale_bench(
            out=args.out or Path("out/bench_scale.json"),
            rate_hz=rates[0],
            duration_s=DEFAULT_DURATION_S if args.duration_s is None else args.duration_s,
            case_names=args.cases,
        )
    if args.stack:
        from services.launcher import bench_stack

        return bench_stack.run_stack_bench(
            out=args.out or Path("out/bench_stack.json"),
            rates_hz=args.rates_hz or bench_stack.DEFAULT_RATES_HZ,
            duration_s=bench_stack.DEFAULT_DURATION_S
            if args.duration_s is None
            else args.duration_s,
            repeats=args.repeats,
        )
    from services.launcher.bench import run_bench

    return run_bench(
        out=args.out or Path("out/bench.json"),
        threads=args.threads,
        repeats=args.repeats,
        device=args.device,
    )
