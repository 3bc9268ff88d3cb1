"""``pvonav run``: one scenario in a single process (:mod:`services.launcher.closed_loop`),
its summary printed and its report written."""

from __future__ import annotations

import argparse
from pathlib import Path

from services.launcher.args import add_scenario_arguments, map_from, print_summary, scenario_from

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="run one scenario in a single process (closed loop) and write its report",
        description=(
            "Run a scenario to its goal or its step limit: world simulator -> grid "
            "(oracle or Bayesian Occupancy Filter) -> PVO control rule -> world. Prints a "
            "summary (with --json, as the last line of stdout) and writes trajectory.json "
            "and run.png to --out."
        ),
    )
    add_scenario_arguments(p)
    p.add_argument("--out", type=Path, help="directory for trajectory.json and run.png")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def cmd(args: argparse.Namespace) -> int:
    from services.launcher.closed_loop import run_closed_loop  # heavy imports after parsing
    from services.launcher.report import write_report

    scenario = scenario_from(args)
    import torch

    torch.set_num_threads(args.threads)
    result = run_closed_loop(
        scenario, input_mode=scenario.input, seed=scenario.seed, static_map=map_from(args)
    )
    summary = result.summary()
    if args.out is not None:
        paths = write_report(result, args.out)
        summary["outputs"] = {k: str(v) for k, v in paths.items()}
    print_summary(summary, as_json=args.json)
    return 0
