"""``pvonav eval``: run the suite's jobs (:mod:`services.launcher.eval`), then write and print
what they gave (:mod:`services.launcher.eval_report`, which imports matplotlib).

Both are imported when the command runs, not when its parser is built (they import torch and
matplotlib).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

from shared.exit_codes import EXIT_BAD_INPUT

if TYPE_CHECKING:
    from services.launcher.eval_options import EvalOptions

__all__ = ["add_parser", "cmd", "run_eval"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "eval",
        help="run a suite of scenarios x inputs x seeds x planners and write a table, JSON, plot",
        description=(
            "Runs every scenario of the suite with every input mode, seed and planner, in "
            "parallel worker processes, and writes eval.json (every run and the aggregates per "
            "scene, input and planner), eval.md (the tables, also printed) and eval.png to "
            "--out. A run that fails is an error row; the exit status is then 1."
        ),
    )
    p.add_argument(
        "--suite",
        nargs="+",
        metavar="DIR_OR_NAME",
        help="scenario files, directories of them, or names (suite/head_on_corridor); "
        "default: every scenario in deploy/scenarios/suite/",
    )
    p.add_argument(
        "--inputs",
        metavar="LIST",
        help="comma-separated input modes: perfect, gaussian, sensor (default all three); "
        "the navground planners always run on perfect information",
    )
    seeds = p.add_mutually_exclusive_group()
    seeds.add_argument("--seeds", type=int, metavar="N", help="seeds 0 .. N-1 (default 3)")
    seeds.add_argument("--seed-list", metavar="LIST", help="comma-separated seeds, e.g. 0,1,2")
    p.add_argument(
        "--planner",
        action="append",
        metavar="NAME",
        help="pvonav, paper, pvonav-diff-drive, paper-diff-drive, navground-hl, navground-orca; "
        "repeat or comma-separate "
        "(default pvonav; navground ones need pip install 'pvonav[eval]')",
    )
    p.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="worker processes (default: the CPU count; 1: in this process)",
    )
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="output directory (default runs/eval-<timestamp>)"
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.add_argument(
        "--quiet", action="store_true", help="no progress bar: a line per 10 %% of the runs"
    )


def cmd(args: argparse.Namespace) -> int:
    from services.launcher.eval_options import EvalError, parse_options

    try:
        options = parse_options(
            suite=args.suite,
            inputs=args.inputs,
            seeds=args.seeds,
            seed_list=args.seed_list,
            planners=args.planner,
            jobs=args.jobs,
            out=args.out,
            as_json=args.json,
            quiet=args.quiet,
        )
        return run_eval(options)
    except EvalError as error:
        print(f"pvonav eval: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


def run_eval(options: EvalOptions, *, stdout: TextIO | None = None) -> int:
    """Run the eval, write ``eval.json``, ``eval.md`` and ``eval.png`` to ``options.out``.

    Prints the tables (and with ``as_json`` a last JSON line) on stdout.
    Returns 0, or 1 when some run failed (its error row says why).

    Raises:
        ScenarioError: a scenario of the suite is refused.
        EvalError: a planner cannot run here; two scenarios share a name.
    """
    from services.launcher import eval as ev  # torch
    from services.launcher import eval_report  # matplotlib

    out = sys.stdout if stdout is None else stdout
    ev.check_planners(options.planners)
    scenes = ev.load_suite(options.suite)
    jobs = ev.make_jobs(
        scenes, inputs=options.inputs, seeds=options.seeds, planners=options.planners
    )
    bar = not options.quiet and sys.stderr.isatty()
    progress = eval_report.Progress(len(jobs), stream=sys.stderr, bar=bar)
    started = time.perf_counter()
    try:
        rows = ev.run_jobs(
            jobs,
            workers=options.jobs,
            on_done=lambda row: progress.advance(error=row["status"] == "error"),
        )
    finally:
        progress.close()
    wall_s = time.perf_counter() - started
    rows = ev.with_scene_routes(rows)
    aggregates = eval_report.aggregate(rows)
    paths = eval_report.write_outputs(
        rows, aggregates, out_dir=options.out, command=options.command_line(), wall_s=wall_s
    )
    print(eval_report.markdown(aggregates), file=out)
    errors = sum(1 for r in rows if r["status"] == "error")
    if options.as_json:
        print(
            eval_report.summary_line(
                aggregates, runs=len(rows), errors=errors, paths=paths, wall_s=wall_s
            ),
            file=out,
        )
    else:
        for name, path in paths.items():
            print(f"{name}: {path}", file=out)
    return 1 if errors else 0
