"""``pvonav report FILE.mcap --out DIR``: the sub-command's flags and entry point.

The report itself is :mod:`services.launcher.mcap_report` (torch, matplotlib), imported
only when the command runs, so that ``pvonav --help`` answers at once.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Final

from shared.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from shared.recording import read_metadata
from shared.scenario import ScenarioError, load_scenario
from shared.tool_cli import positive_int

__all__ = ["DEFAULT_STEPS", "add_parser", "cmd"]

DEFAULT_STEPS: Final[tuple[int, ...]] = (5, 10, 20)
"""The steps drawn when ``--steps`` is not given."""


def _steps(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"steps must be integers, e.g. 5,10,20: {text!r}"
        ) from None
    if not steps or min(steps) < 0:
        raise argparse.ArgumentTypeError(f"steps must be >= 0: {text!r}")
    return steps


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``report`` to a sub-parser set (no heavy imports; run it with :func:`cmd`)."""
    p = sub.add_parser(
        "report",
        help="trajectory, grid and P_0:T pictures of a run from its MCAP recording",
        description="Rebuild the run from the recorded ground truth and proposals (run.png, "
        "trajectory.json), draw the recorded grid (occupancy, labels) and recompute P_0:T over "
        "the scenario's whole velocity window at --steps (step_NNNN.png), and write "
        "summary.json.",
    )
    p.add_argument("file", type=Path, metavar="FILE.mcap")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument(
        "--scenario", help="scenario name or TOML path (default: the recording's metadata)"
    )
    p.add_argument(
        "--steps",
        type=_steps,
        default=DEFAULT_STEPS,
        help="comma-separated steps for grid and P_0:T pictures (default "
        + ",".join(str(s) for s in DEFAULT_STEPS)
        + ")",
    )
    p.add_argument(
        "--run",
        type=positive_int,
        help="which run of a file that holds several (1, 2, ...; a file that pvonav record "
        "wrote holds one): without it such a file is refused",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


def cmd(args: argparse.Namespace) -> int:
    """``pvonav report``: the exit status (2 for a file of several runs and no ``--run``)."""
    if not args.file.is_file():
        print(f"pvonav: {args.file}: no such file", file=sys.stderr)
        return EXIT_BAD_INPUT
    scenario_arg = args.scenario or read_metadata(args.file).get("scenario")
    if not scenario_arg:
        print(
            f"pvonav: {args.file} names no scenario (record with --scenario): give --scenario",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    try:
        scenario = load_scenario(scenario_arg)
    except ScenarioError as error:
        print(f"pvonav: scenario refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    # torch and matplotlib: only now that the command runs.
    import torch

    from services.launcher.mcap_report import MixedRunsError, write_mcap_report
    from services.launcher.report import strict_json

    torch.set_num_threads(args.threads)
    try:
        summary = write_mcap_report(
            args.file, args.out, scenario=scenario, steps=args.steps, run_index=args.run
        )
    except MixedRunsError as error:
        print(f"pvonav report: refused: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        print(strict_json(summary))
    else:
        outputs = summary["outputs"]
        assert isinstance(outputs, dict)
        for name, value in outputs.items():
            print(f"{name}: {value}")
    return EXIT_OK
