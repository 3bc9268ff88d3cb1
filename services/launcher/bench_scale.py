"""``pvonav bench --scale``: how the stack's cost grows, one factor at a time.

A benchmark, not a test: it prints a table and writes JSON; it asserts
nothing. From a base (grid 128 cells a side, horizon T = 5, 4 moving
objects, 1 robot) each case changes one factor: the grid (256, 512), the
horizon (10, 15), the objects (16, 64), or the robots (2, 4 robots' stacks,
each its own key prefix, all clients of one router). Each case runs the
four services per robot in realtime at one rate (10 Hz by default), laser
input, and is measured for ``duration_s`` after the first answered scan and
a second of warm-up, with the same monitor as ``pvonav bench --stack``
(:mod:`services.launcher.bench_measure`): scan-to-command latency p50 and
p99, the grid hop, and CPU per service (``utime + stime`` over the window,
% of one core; with several robots the mean per robot, the total beside it).
A case is bounded in time: 90 s for its processes to come up, 30 s for its
first answered scan, then the window.

The scene (:func:`scale_scenario_dict`): an open field, no walls, the robot
driving north at 1.5 m/s (3 cells per step, inside the grid's velocity
range) between lanes of discs that drive north at the same speed, 2 m and
more to either side, so the objects stay in the laser's 5 m and in every
grid while the robot goes on; the grid's objects (``K``, what the filter
tracks of them) are reported beside.

One router for every robot (:class:`services.launcher.bench_router.SharedRouter`):
the access control of ``pvonav up``'s router, each rule's keys for every
robot's prefix.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import sys
import tempfile
import time
import uuid
from collections.abc import Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

from services.launcher.bench_measure import (
    WARM_UP_S,
    RateResult,
    Window,
    analyse,
    fmt,
    measure_running,
    percentile,
)
from services.launcher.bench_monitor import Monitor, message_parsers
from services.launcher.bench_router import SharedRouter
from services.launcher.bench_stack import sensor_sim_config
from services.launcher.stack import Stack, StackOptions
from shared.auth import load_key
from shared.command_gate import CommandVerifier
from shared.config import toml_text
from shared.keys import Keys
from shared.scenario import load_scenario, scenario_to_dict

__all__ = [
    "BASE",
    "DEFAULT_CASES",
    "DEFAULT_DURATION_S",
    "DEFAULT_RATE_HZ",
    "CaseResult",
    "ScaleCase",
    "build_report",
    "format_table",
    "run_scale_bench",
    "scale_scenario_dict",
]

logger = logging.getLogger(__name__)

DEFAULT_RATE_HZ = 10.0
DEFAULT_DURATION_S = 3.0
MAX_DURATION_S = 120.0
START_TIMEOUT_S = 90.0  # up to 16 processes importing torch on two shared cores
SENSOR_RANGE_M = 5.0
LANE_SPEED_MPS = 1.5
FIRST_LANE_M = 2.0  # lanes at +-2.0, +-2.8, ... m from the robot's
LANE_GAP_M = 0.8
SPREAD_M = 4.0  # each lane's discs spread over y in [-4, 4] m around the robot
DISC_RADIUS_M = 0.2
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
_SCHEMA_VERSION = 1
_SERVICES = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")


# --- the cases ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class ScaleCase:
    """One configuration: the base with at most one factor changed (``factor``)."""

    name: str
    factor: str = "base"  # base | grid | horizon | objects | robots
    grid_cells: int = 128
    horizon_steps: int = 5
    num_objects: int = 4
    robots: int = 1

    @property
    def value(self) -> int | None:
        """The changed factor's value (None for the base)."""
        return {
            "grid": self.grid_cells,
            "horizon": self.horizon_steps,
            "objects": self.num_objects,
            "robots": self.robots,
        }.get(self.factor)


BASE = ScaleCase(name="base")
DEFAULT_CASES: tuple[ScaleCase, ...] = (
    BASE,
    dataclasses.replace(BASE, name="grid256", factor="grid", grid_cells=256),
    dataclasses.replace(BASE, name="grid512", factor="grid", grid_cells=512),
    dataclasses.replace(BASE, name="T10", factor="horizon", horizon_steps=10),
    dataclasses.replace(BASE, name="T15", factor="horizon", horizon_steps=15),
    dataclasses.replace(BASE, name="objects16", factor="objects", num_objects=16),
    dataclasses.replace(BASE, name="objects64", factor="objects", num_objects=64),
    dataclasses.replace(BASE, name="robots2", factor="robots", robots=2),
    dataclasses.replace(BASE, name="robots4", factor="robots", robots=4),
)


def _lane_discs(num_objects: int) -> list[dict[str, object]]:
    """``num_objects`` discs in lanes on both sides of the robot's, driving north with it."""
    per_side = max(1, round(math.sqrt(num_objects) / 2))
    lanes = [side * (FIRST_LANE_M + LANE_GAP_M * k) for k in range(per_side) for side in (-1, 1)]
    per_lane = math.ceil(num_objects / len(lanes))
    discs: list[dict[str, object]] = []
    for i in range(num_objects):
        row = i // len(lanes)
        discs.append(
            {
                "name": f"disc{i}",
                "shape": "disc",
                "radius_m": DISC_RADIUS_M,
                "start_time_s": 0.0,
                "start_m": [
                    lanes[i % len(lanes)],
                    -SPREAD_M + 2 * SPREAD_M * (row + 0.5) / per_lane,
                ],
                "velocity_mps": [0.0, LANE_SPEED_MPS],
                "start_jitter_m": 0.0,
                "leave_at_end": False,
            }
        )
    return discs


def scale_scenario_dict(case: ScaleCase) -> dict[str, object]:
    """The open field of the module doc, with ``case``'s grid, horizon and objects."""
    data = scenario_to_dict(load_scenario("crossroad"))
    robot = dict(cast(Mapping[str, object], data["robot"]))
    robot.update(
        start_m=[0.0, 0.0],
        start_velocity_mps=[0.0, LANE_SPEED_MPS],
        velocity_min_mps=[-LANE_SPEED_MPS, 0.0],
        velocity_max_mps=[LANE_SPEED_MPS, LANE_SPEED_MPS],
    )
    grid = dict(cast(Mapping[str, object], data["grid"]))
    grid["size_cells"] = [case.grid_cells, case.grid_cells]
    sensor = dict(cast(Mapping[str, object], data["sensor"]))
    sensor["range_m"] = SENSOR_RANGE_M
    planner = dict(cast(Mapping[str, object], data["planner"]))
    planner["horizon_steps"] = case.horizon_steps
    data.update(
        name=f"scale_{case.name}",
        description=f"pvonav bench --scale: an open field, {case.num_objects} discs in lanes",
        input="sensor",
        max_steps=100_000,
        world={"bounds_m": [-12.0, -10.0, 12.0, 600.0]},
        static_obstacles=[],
        moving_obstacles=_lane_discs(case.num_objects),
        robot=robot,
        goal={"position_m": [0.0, 590.0], "tolerance_m": 0.3},
        sensor=sensor,
        grid=grid,
        planner=planner,
    )
    return data


# --- one case -------------------------------------------------------------------------


@dataclass(slots=True, kw_only=True)
class CaseResult:
    """One case: each robot's measurement, and the launcher's CPU (router and monitors)."""

    case: ScaleCase
    robots: list[RateResult] = field(default_factory=list)
    launcher_cpu_percent: float | None = None
    problem: str = ""
    wall_s: float = 0.0  # the case's whole time, start-up and teardown included

    @property
    def completed(self) -> bool:
        return bool(self.robots) and all(r.completed for r in self.robots)

    def latency_ms(self) -> list[float]:
        return [v for r in self.robots for v in r.latency_ms]

    def grid_hop_ms(self) -> list[float]:
        return [v for r in self.robots for v in r.hop_ms.get("grid", [])]

    def grid_objects(self) -> float | None:
        seen = [r.grid_objects for r in self.robots if r.grid_objects is not None]
        return sum(seen) / len(seen) if seen else None

    def cpu_per_robot(self) -> dict[str, float | None]:
        """Each service's CPU, % of one core, the mean over the robots."""
        out: dict[str, float | None] = {}
        for service in _SERVICES:
            values = [r.cpu_percent.get(service) for r in self.robots]
            known = [v for v in values if v is not None]
            out[service] = sum(known) / len(known) if known and len(known) == len(values) else None
        return out

    def cpu_total(self) -> float | None:
        """Every service of every robot and the launcher, % of one core."""
        values = [r.cpu_percent.get(s) for r in self.robots for s in _SERVICES]
        values.append(self.launcher_cpu_percent)
        known = [v for v in values if v is not None]
        return sum(known) if self.robots and len(known) == len(values) else None

    def to_json(self) -> dict[str, object]:
        latency, hop = self.latency_ms(), self.grid_hop_ms()
        return {
            "case": dataclasses.asdict(self.case),
            "completed": self.completed,
            "problem": self.problem,
            "wall_s": round(self.wall_s, 3),
            "scans": sum(r.scans for r in self.robots),
            "latency_ms": {"p50": percentile(latency, 50), "p99": percentile(latency, 99)},
            "grid_hop_ms": {"p50": percentile(hop, 50), "p99": percentile(hop, 99)},
            "grid_objects": self.grid_objects(),
            "cpu_percent_per_robot": self.cpu_per_robot(),
            "cpu_percent_launcher": self.launcher_cpu_percent,
            "cpu_percent_total": self.cpu_total(),
            "robots": [r.to_json() for r in self.robots],
        }


def _log_reason(log_path: Path, *, exited: bool) -> str:
    """Why a service failed, from its log: an exited one's last line (a traceback's
    exception), else its last ERROR line; '' if none."""
    try:
        lines = [line.strip() for line in log_path.read_text(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [line for line in lines if line]
    if exited:
        return lines[-1][-300:] if lines else ""
    return next((line[-300:] for line in reversed(lines) if " ERROR " in line), "")


def _why(stacks: Sequence[Stack], window: Window) -> str:
    """The first reason found in the logs of the services that exited, else of any."""
    logs = {
        f"r{i}/{name}": p.log_path
        for i, st in enumerate(stacks)
        for name, p in st.processes.items()
    }
    for name in (*window.crashed, *logs):
        if reason := _log_reason(logs[name], exited=name in window.crashed):
            return f"{name}: {reason}"
    return ""


def _stop(stacks: Sequence[Stack]) -> None:
    """Signal every process first, then wait for each (as :meth:`Stack.stop_all` does)."""
    for stack in stacks:
        for name, process in stack.processes.items():
            if process.popen.poll() is None:
                stack.signal(name, signal.SIGTERM)
    for stack in stacks:
        stack.stop_all()


def run_case(case: ScaleCase, *, rate_hz: float, duration_s: float, run_dir: Path) -> CaseResult:
    """Run ``case`` (its robots' stacks on one router) and measure it for ``duration_s``."""
    started = time.monotonic()
    result = CaseResult(case=case)
    run_dir.mkdir(parents=True, exist_ok=True)
    scenario_path = run_dir / "scenario.toml"
    scenario_path.write_text(toml_text(scale_scenario_dict(case)))
    scenario = load_scenario(scenario_path)
    config_path = run_dir / "sensor_sim.toml"
    realtime_factor = 1.0 / (rate_hz * scenario.planner.step_s)
    config_path.write_text(toml_text(sensor_sim_config(realtime_factor=realtime_factor)))
    run_id = uuid.uuid4().hex[:8]
    keys = [Keys(prefix=f"scale{run_id}x{i}", robot="r0") for i in range(case.robots)]
    with (
        tempfile.TemporaryDirectory(prefix="pvonav-bench-scale-") as tmp,
        SharedRouter(keys, credentials_dir=Path(tmp) / "credentials") as router,
        ExitStack() as running,
    ):
        stacks = [
            Stack(
                StackOptions(
                    scenario=scenario,
                    scenario_arg=str(scenario_path),
                    clock="realtime",
                    prefix=k.prefix,
                    robot=k.robot,
                    port=router.port,
                    credentials=router.credentials_dir,
                    run_dir=run_dir / f"robot{i}",
                    extra_args={"sensor_sim": ("--config", str(config_path))},
                )
            )
            for i, k in enumerate(keys)
        ]
        running.callback(_stop, stacks)  # whatever happens below
        monitors = []
        for i, k in enumerate(keys):
            verifier = CommandVerifier(
                load_key(router.credentials_dir / "command.key"), key_expr=k.cmd_vel
            )
            monitor = Monitor(message_parsers(verifier))
            monitors.append(running.enter_context(monitor.watching(router.buses[i], k)))
        services = stacks[0].options.services
        for stack in stacks:
            for name in services:
                stack.start(name)
        processes = {
            f"r{i}/{name}": p.popen
            for i, st in enumerate(stacks)
            for name, p in st.processes.items()
        }
        if not router.wait_alive(services, timeout_s=START_TIMEOUT_S, processes=processes):
            exited = [name for name, p in processes.items() if p.poll() is not None]
            window = Window(
                problem=f"not alive within {START_TIMEOUT_S:.0f} s: {router.missing(services)}"
                + (f", exited: {exited}" if exited else ""),
                crashed=exited,
            )
        else:
            window = measure_running(monitors=monitors, processes=processes, duration_s=duration_s)
        _stop(stacks)
        for i, monitor in enumerate(monitors):
            robot = analyse(RateResult(rate_hz=rate_hz), monitor.snapshot(), window=window)
            robot.cpu_percent = {s: window.cpu_percent.get(f"r{i}/{s}") for s in _SERVICES}
            result.robots.append(robot)
        result.launcher_cpu_percent = window.cpu_percent.get("launcher")
        result.problem = window.problem
        if window.problem and (why := _why(stacks, window)):
            result.problem += f" ({why})"
    result.wall_s = time.monotonic() - started
    return result


# --- report ---------------------------------------------------------------------------


def format_table(results: Sequence[CaseResult]) -> str:
    head = (
        f"{'case':<10} {'factor':>7} {'value':>5} {'scans':>6} {'lat p50':>8} {'p99':>7} "
        f"{'grid hop p50':>12} {'K':>5} "
        + " ".join(f"{s:>13}" for s in _SERVICES)
        + f" {'launcher':>8} {'total':>6} {'wall s':>6}"
    )
    lines = [
        head,
        f"{'':<10} {'':>7} {'':>5} {'':>6} {'(ms)':>8} {'(ms)':>7} {'(ms)':>12} "
        f"{'':>5} "
        + " ".join(f"{'CPU % /robot':>13}" for _ in _SERVICES)
        + f" {'CPU %':>8} {'CPU %':>6}",
    ]
    for r in results:
        latency, hop = r.latency_ms(), r.grid_hop_ms()
        cpu = r.cpu_per_robot()
        value = "-" if r.case.value is None else str(r.case.value)
        lines.append(
            f"{r.case.name:<10} {r.case.factor:>7} {value:>5} "
            f"{sum(x.scans for x in r.robots):>6d} {fmt(percentile(latency, 50)):>8} "
            f"{fmt(percentile(latency, 99)):>7} {fmt(percentile(hop, 50), 2):>12} "
            f"{fmt(r.grid_objects()):>5} "
            + " ".join(f"{fmt(cpu[s]):>13}" for s in _SERVICES)
            + f" {fmt(r.launcher_cpu_percent):>8} {fmt(r.cpu_total()):>6} {r.wall_s:>6.0f}"
        )
    problems = [f"{r.case.name}: {r.problem}" for r in results if r.problem]
    if problems:
        lines += ["", *problems]
    return "\n".join(lines)


def build_report(
    results: Sequence[CaseResult],
    *,
    rate_hz: float,
    duration_s: float,
    load_before: Sequence[float],
    load_after: Sequence[float],
) -> dict[str, object]:
    """The JSON written by :func:`run_scale_bench`."""
    return {
        "schema_version": _SCHEMA_VERSION,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": sys.platform,
            "loadavg_before": list(load_before),
            "loadavg_after": list(load_after),
        },
        "method": {
            "scene": f"open field, the robot driving north at {LANE_SPEED_MPS} m/s between "
            f"lanes of discs driving with it, laser {SENSOR_RANGE_M} m, sensor input",
            "base": dataclasses.asdict(BASE),
            "rate_hz": rate_hz,
            "duration_s": duration_s,
            "warm_up_s": WARM_UP_S,
            "latency": "scan stamp_ns -> arrival of the first forwarded cmd_vel with that "
            "scan_seq at the launcher's monitor; every robot's scans pooled",
            "grid_hop": "arrival of the grid at the monitor - its stamp_ns, robots pooled",
            "cpu": "utime+stime over the window / window, % of one core; per robot: the "
            "mean over the robots; total: every process and the launcher",
            "robots": "each robot its own key prefix, all clients of one router",
        },
        "cases": [r.to_json() for r in results],
    }


def run_scale_bench(
    *,
    out: Path,
    rate_hz: float = DEFAULT_RATE_HZ,
    duration_s: float = DEFAULT_DURATION_S,
    case_names: Sequence[str] | None = None,
    stdout: TextIO | None = None,
) -> int:
    """Run the cases one after the other, print the table, write JSON to ``out``.

    Args:
        out: the JSON file; its parent directories are created. The services'
            logs go to ``<out without suffix>_logs/<case>/robot<i>/``.
        rate_hz: scans per wall second in every case (the simulator's realtime
            factor must stay in [0.1, 100] at the scenario's 0.2 s step).
        duration_s: measured seconds per case, in (0, 120].
        case_names: the cases to run, by name (None: :data:`DEFAULT_CASES`).

    Returns:
        0 once the table and JSON are written, whether or not every case could
        be measured (the table says); 1 if none could; 2 on bad arguments.
    """
    table_out = sys.stdout if stdout is None else stdout
    known = {c.name: c for c in DEFAULT_CASES}
    names = list(known) if case_names is None else list(case_names)
    unknown = [n for n in names if n not in known]
    step_s = load_scenario("crossroad").planner.step_s
    if (
        unknown
        or not names
        or not 0.1 <= 1.0 / (rate_hz * step_s) <= 100.0
        or not 0.0 < duration_s <= MAX_DURATION_S
    ):
        print(
            f"pvonav bench --scale: cases must be among {', '.join(known)}, the rate must give "
            f"a realtime factor in [0.1, 100] at the {step_s} s step and duration_s be in "
            f"(0, {MAX_DURATION_S:g}]; got cases {names}, rate {rate_hz}, duration_s "
            f"{duration_s}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    logs_dir = out.with_suffix("").with_name(out.stem + "_logs")
    load_before = os.getloadavg()
    results: list[CaseResult] = []
    for name in names:
        print(f"bench --scale: {name} for {duration_s:g} s", file=sys.stderr, flush=True)
        results.append(
            run_case(known[name], rate_hz=rate_hz, duration_s=duration_s, run_dir=logs_dir / name)
        )
    load_after = os.getloadavg()
    report = build_report(
        results,
        rate_hz=rate_hz,
        duration_s=duration_s,
        load_before=load_before,
        load_after=load_after,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(results), file=table_out)
    print(
        f"\n{rate_hz:g} Hz, {duration_s:g} s per case; {os.cpu_count()} CPUs, load average "
        f"{load_before[0]:.1f} before, {load_after[0]:.1f} after; JSON: {out}; logs: {logs_dir}",
        file=table_out,
    )
    return EXIT_OK if any(r.completed for r in results) else EXIT_FAILED
