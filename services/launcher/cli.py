"""``pvonav``: the command line.

Every sub-command explains its options with ``--help``. Exit status: 0 on
success, 2 when the input (scenario file, arguments) is refused, 141 when
standard output was closed before the command was done writing to it
(``pvonav echo scan | head -1``): quietly, as a program killed by SIGPIPE
exits in a shell (128 + 13), so ``set -o pipefail`` sees the same as for
``yes | head -1``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from shared.logs import init_logging
from shared.scenario import Scenario, ScenarioError, load_scenario, with_overrides
from shared.static_map import MapError, StaticMap, load_map_server

__all__ = ["main"]

logger = logging.getLogger(__name__)

EXIT_BAD_INPUT = 2
EXIT_BROKEN_PIPE = 128 + 13  # 128 + SIGPIPE, what a shell reports for `yes | head -1`


def _add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """``--scenario`` and its overrides, the same for ``run`` and ``up``."""
    p.add_argument(
        "--scenario",
        required=True,
        help="a shipped scenario name (occlusion, crossroad) or a path to a TOML file",
    )
    p.add_argument(
        "--input",
        choices=("perfect", "gaussian", "sensor"),
        help="where the grid comes from: the true world (perfect), the truth with Gaussian "
        "velocity uncertainty (gaussian), or the laser range finder through the BOF (sensor); "
        "default: the scenario's",
    )
    p.add_argument("--sensor-range-m", type=float, help="override the laser's range (metres)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument(
        "--map",
        type=Path,
        help="a ROS map_server map (YAML + PGM) of the static world, in the odom frame, for "
        "pvonav's route and planner (default: the scenario's static obstacles)",
    )


def _map_from(args: argparse.Namespace) -> StaticMap | None:
    """The ``--map`` given, loaded (MapError: refused with every problem, exit 2)."""
    if args.map is None:
        return None
    return load_map_server(args.map)


def _checked_map_path(args: argparse.Namespace) -> Path | None:
    """``--map`` for the planner service, checked here so a bad one fails before any start."""
    _map_from(args)
    return None if args.map is None else args.map.resolve()


def _scenario_from(args: argparse.Namespace) -> Scenario:
    return with_overrides(
        load_scenario(args.scenario),
        input=args.input,
        sensor_range_m=args.sensor_range_m,
        seed=args.seed,
    )


def _print_summary(summary: dict[str, object], *, as_json: bool) -> None:
    """The run's summary: one JSON line (the last of stdout), or one field a line."""
    from services.launcher.report import strict_json

    if as_json:
        print(strict_json(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>18}: {value}")


def _add_run(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    _add_scenario_arguments(p)
    p.add_argument("--out", type=Path, help="directory for trajectory.json and run.png")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def _cmd_run(args: argparse.Namespace) -> int:
    from services.launcher.closed_loop import run_closed_loop  # heavy imports after parsing
    from services.launcher.report import write_report

    scenario = _scenario_from(args)
    import torch

    torch.set_num_threads(args.threads)
    result = run_closed_loop(
        scenario, input_mode=scenario.input, seed=scenario.seed, static_map=_map_from(args)
    )
    summary = result.summary()
    if args.out is not None:
        paths = write_report(result, args.out)
        summary["outputs"] = {k: str(v) for k, v in paths.items()}
    _print_summary(summary, as_json=args.json)
    return 0


def _add_figure4(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "figure4",
        help="compute the paper's figure 4 (P_0:T over robot velocities)",
        description=(
            "Robot at the centre, free space seen around it to a limited range, unknown "
            "beyond; writes figure4.png and figure4.json (maps of P_0:T for T = 2, 4, 5 over "
            "robot velocities in [-10, 10]^2 cells/step)."
        ),
    )
    p.add_argument("--out", type=Path, default=Path("out/figure4"), help="output directory")
    p.add_argument(
        "--seen-radius-cells", type=float, default=10.0, help="range of the seen free space (cells)"
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def _cmd_figure4(args: argparse.Namespace) -> int:
    import torch

    from services.launcher.figure4 import compute_figure4, write_figure4

    torch.set_num_threads(args.threads)
    figure = compute_figure4(seen_radius_cells=args.seen_radius_cells)
    paths = write_figure4(figure, args.out)
    for t, m in sorted(figure.maps.items()):
        c = (figure.side - 1) // 2
        print(f"T={t}: P(standing still)={m[c, c]:.4f}  max={m.max():.4f}  mean={m.mean():.4f}")
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0


def _add_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark the BOF step and the PVO against their slow references",
        description=(
            "Prints a table of medians and writes JSON: BOF step (predict, update, cluster) at "
            "128x128x81 and 256x256x81; PVO over a 5x5 window and the full 21x21 map, T = 5, "
            "16 objects, and the window again at T = 10 and 15 (a longer horizon's cost); each "
            "against the slow reference on a grid where it finishes."
        ),
    )
    p.add_argument(
        "--out",
        type=Path,
        help="JSON output file (default out/bench.json; with --stack, out/bench_stack.json)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--repeats", type=int, default=30, help="timed repetitions per case")
    p.add_argument(
        "--stack",
        action="store_true",
        help="instead, the whole stack as processes in realtime (laser input, 128x128x81 grid): "
        "scan-to-command latency, per-hop latency and CPU per service at each --rates-hz",
    )
    p.add_argument(
        "--rates-hz",
        type=float,
        nargs="+",
        metavar="HZ",
        help="with --stack: scan rates, one run each (default 10 20)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=10.0,
        help="with --stack: measured seconds per rate (default 10)",
    )


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.stack:
        from services.launcher.bench_stack import DEFAULT_RATES_HZ, run_stack_bench

        return run_stack_bench(
            out=args.out or Path("out/bench_stack.json"),
            rates_hz=args.rates_hz or DEFAULT_RATES_HZ,
            duration_s=args.duration_s,
        )
    from services.launcher.bench import run_bench

    return run_bench(
        out=args.out or Path("out/bench.json"), threads=args.threads, repeats=args.repeats
    )


def _add_up(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "up",
        help="run the whole stack, each service its own process, over Zenoh on loopback",
        description=(
            "Starts a Zenoh router session on 127.0.0.1 (multicast scouting off) and the "
            "services as processes (sensor_sim, bof_estimator in sensor mode, pvo_planner, "
            "supervisor), waits until all are alive, runs to the goal or the step limit, prints "
            "the same summary as `pvonav run` plus per-service counters, and stops everything."
        ),
    )
    _add_scenario_arguments(p)
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: deterministic, the world waits for each command; realtime: the "
        "world steps in wall time (default lockstep)",
    )
    p.add_argument(
        "--without",
        action="append",
        default=[],
        choices=("sensor_sim",),
        help="do not start this service (real sensor publishers replace the simulator)",
    )
    p.add_argument(
        "--with",
        dest="with_services",
        action="append",
        default=[],
        choices=("ros2_bridge",),
        help="also start this service (ros2_bridge: a ROS 2 robot over Zenoh; see README)",
    )
    p.add_argument("--robot", default="r0", help="robot name in the keys (default r0)")
    p.add_argument("--prefix", default="pvonav", help="key prefix (default pvonav)")
    p.add_argument("--out", type=Path, help="directory for logs, trajectory.json and run.png")
    p.add_argument(
        "--port",
        type=int,
        default=7447,
        help="the launcher's router listens on tcp/127.0.0.1:PORT (default 7447, where "
        "pvonav list/echo/hz/estop/view connect by default; 0: any free port)",
    )
    p.add_argument("--timeout-s", type=float, default=300.0, help="give up after this long")
    p.add_argument("--threads", type=int, default=1, help="torch threads per service")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


def _cmd_up(args: argparse.Namespace) -> int:
    from services.launcher.report import write_report
    from services.launcher.stack import StackOptions, port_in_use, run_stack

    scenario = _scenario_from(args)
    if args.port and port_in_use(args.port):
        print(f"pvonav up: port {args.port} is in use (use --port)", file=sys.stderr)
        return EXIT_BAD_INPUT
    run_dir = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="pvonav-up-"))
    options = StackOptions(
        scenario=scenario,
        scenario_arg=args.scenario,
        clock=args.clock,
        without=frozenset(args.without),
        with_services=frozenset(args.with_services),
        prefix=args.prefix,
        robot=args.robot,
        threads=args.threads,
        run_dir=run_dir,
        port=args.port or None,
        map_path=_checked_map_path(args),
    )
    where = f"tcp/127.0.0.1:{options.port}" if options.port is not None else "a free port"
    print(
        f"pvonav up: router on {where}; logs and the command key (for pvonav release "
        f"--command-key-file) in {run_dir}",
        file=sys.stderr,
    )
    result, summary = run_stack(options, timeout_s=args.timeout_s, on_ready=_print_ready)
    if result.steps:
        brakes = summary.get("supervisor_brakes")
        paths = write_report(
            result, run_dir, supervisor_brakes=brakes if isinstance(brakes, int) else None
        )
        summary["outputs"] = {k: str(v) for k, v in paths.items()}
    _print_summary(summary, as_json=args.json)
    return 0 if summary["completed"] else 1


def _print_ready(services: Sequence[str]) -> None:
    """One line, on stderr beside the launcher's other status lines, once all are alive."""
    print(f"stack ready: {', '.join(services)}", file=sys.stderr, flush=True)


def _add_eval(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
        help="pvonav, paper, navground-hl, navground-orca; repeat or comma-separate "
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


def _cmd_eval(args: argparse.Namespace) -> int:
    from services.launcher.eval import EvalError, parse_options, run_eval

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


def _version() -> str:
    try:
        return importlib.metadata.version("pvonav")
    except importlib.metadata.PackageNotFoundError:  # run from a checkout, not installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pvonav",
        description="Navigation among moving obstacles with a Bayesian Occupancy Filter and "
        "cell-to-cell Probabilistic Velocity Obstacles.",
    )
    parser.add_argument("--version", action="version", version=f"pvonav {_version()}")
    parser.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_run(sub)
    _add_figure4(sub)
    _add_bench(sub)
    _add_up(sub)
    _add_eval(sub)
    from services.launcher.recorder import add_parsers as _add_record_parsers
    from services.launcher.tools import add_tool_parsers
    from services.viewer.node import add_parser as _add_view

    _add_record_parsers(sub)
    add_tool_parsers(sub)
    _add_view(sub)
    return parser


def _cmd_view(args: argparse.Namespace) -> int:
    from services.viewer.node import cmd

    return cmd(args)


COMMANDS = {
    "run": _cmd_run,
    "figure4": _cmd_figure4,
    "bench": _cmd_bench,
    "up": _cmd_up,
    "eval": _cmd_eval,
    "view": _cmd_view,
}


def _commands() -> dict[str, Callable[[argparse.Namespace], int]]:
    from services.launcher.recorder import COMMANDS as RECORD_COMMANDS
    from services.launcher.tools import TOOL_COMMANDS

    return {**COMMANDS, **RECORD_COMMANDS, **TOOL_COMMANDS}


def _run(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    init_logging("pvonav", level=args.log_level.upper())
    try:
        return _commands()[args.command](args)
    except ScenarioError as error:
        print(f"pvonav: scenario refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MapError as error:
        print(f"pvonav: map refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _stdout_to_devnull() -> None:
    """Point descriptor 1 at /dev/null: the interpreter's last flush then finds no closed pipe."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced by something without a descriptor
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        try:
            return _run(argv)
        finally:
            # Here (not at the interpreter's exit) a closed pipe shows, also after --help
            # or --version (argparse's SystemExit).
            sys.stdout.flush()
    except BrokenPipeError:  # the reader went away (`| head -1`): nothing left to say
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
