"""``pvonav bench --stack``: the whole stack's latency and CPU, in real time, on this machine.

A benchmark, not a test: it prints a table and writes JSON,
and says which targets were met; it asserts nothing.

What runs: the four services as processes (``sensor_sim`` with the laser,
``bof_estimator`` on the 128 x 128 x 81 grid, ``pvo_planner``,
``supervisor``) and the launcher's router session, all on this machine, in
realtime mode, one run per rate.

How a rate is set: the simulator's ``realtime_factor`` (wall seconds per
simulated second; a temporary copy of ``deploy/services/sensor_sim.toml``).
The world, the filter, the planner and the supervisor's envelope keep the
scenario's step (0.2 s): each step takes ``1 / rate`` of wall time, so the
stack does at 10 or 20 Hz exactly the work it does at 5 Hz, only with less
time for it. Overriding ``[planner] step_s`` instead would change the work:
at 0.05 s a cell per step is 2 m/s, and the robot's 5 m/s^2 cannot change
its velocity by a whole cell in a step, so the planner would find no
reachable velocity and brake for ever.

The scenario is the crossroad with its northern corridor drawn out to
:data:`CORRIDOR_END_M` (the north blocks and the goal moved, nothing else),
so the run outlasts the measurement while the robot drives as it does in the
crossroad: through the crossing as the discs pass, then on up the corridor.

What is measured, on a monitoring session inside the launcher (a Zenoh
callback takes the wall-clock time of arrival; decoding happens after):

* end-to-end latency: from a scan's ``stamp_ns`` to the arrival of the
  first velocity command forwarding a proposal that answers that scan
  (``cmd_vel``'s ``scan_seq``); p50, p99, max over the measured window.
  Braking commands are not answers (they name the latest scan, not the one
  planned on) and are counted apart;
* per-hop latency: arrival minus ``stamp_ns`` for the scan, grid and
  proposal keys (the grid's stamp is taken before it is quantised and
  encoded, so its hop includes that work);
* CPU per service: ``utime + stime`` from ``/proc/<pid>/stat`` over the
  window, as a share of one core; the launcher's own (router + monitor) too;
* keeping up: the mean latency of the first and the last third of the
  answered scans (a queue somewhere would make it grow), and the scans that
  got no proposal (skipped by a keep-the-latest stage that fell behind) or no
  command.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import sys
import tempfile
import threading
import time
import tomllib
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

import numpy as np

from services.launcher.stack import DEPLOY_DIR, Stack, StackOptions
from shared.auth import AuthError, load_key
from shared.bus import Sample
from shared.command_gate import CommandVerifier
from shared.config import toml_text
from shared.messages import (
    CodecError,
    GridMsg,
    GroundTruth,
    LaserScan,
    Proposal,
    Twist,
    decode,
)
from shared.scenario import (
    BoxObstacle,
    Scenario,
    load_scenario,
    scenario_to_dict,
    with_overrides,
)

__all__ = [
    "DEFAULT_RATES_HZ",
    "RateResult",
    "Target",
    "bench_scenario_dict",
    "run_stack_bench",
]

logger = logging.getLogger(__name__)

DEFAULT_RATES_HZ: tuple[float, ...] = (10.0, 20.0)
DEFAULT_DURATION_S = 10.0
CORRIDOR_END_M = 120.0
START_TIMEOUT_S = 60.0
FIRST_COMMAND_TIMEOUT_S = 30.0
WARM_UP_S = 1.0  # after the first forwarded command: torch's first steps are slow
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
_SCHEMA_VERSION = 1
# Targets (ms) and how "keeps up" is judged.
TARGET_P50_MS_AT_10HZ = 15.0
TARGET_P99_MS_AT_10HZ = 40.0
TARGET_GRID_HOP_P99_MS = 2.0
KEEP_UP_GROWTH_MS = 2.0  # the last third's mean may exceed the first's by this...
KEEP_UP_GROWTH_RATIO = 0.2  # ...or by this share of it, whichever is larger
KEEP_UP_MAX_SKIPPED = 0.05  # share of scans with no proposal


# --- the scenario and config files ---------------------------------------------------


def bench_scenario_dict(
    base: Scenario, *, corridor_end_m: float = CORRIDOR_END_M
) -> dict[str, object]:
    """The crossroad with its north corridor drawn out to ``corridor_end_m`` (see the module doc).

    The world's top edge, the blocks north of the crossing (drawn up to it)
    and the goal (1.5 m short of it) move; everything else is ``base``'s.
    """
    data = scenario_to_dict(base)
    xmin, ymin, xmax, _ = base.world.bounds_m
    statics: list[dict[str, object]] = []
    for obstacle, table in zip(
        base.static_obstacles, cast(list[dict[str, object]], data["static_obstacles"]), strict=True
    ):
        block = dict(table)
        if isinstance(obstacle, BoxObstacle) and obstacle.center_m[1] > 0.0:
            width, height = obstacle.size_m
            bottom_m = obstacle.center_m[1] - height / 2
            block["size_m"] = [width, corridor_end_m - bottom_m]
            block["center_m"] = [obstacle.center_m[0], (bottom_m + corridor_end_m) / 2]
        statics.append(block)
    data.update(
        name=f"{base.name}_long",
        description=f"{base.name} with its north corridor drawn out to {corridor_end_m} m",
        max_steps=100_000,
        world={"bounds_m": [xmin, ymin, xmax, corridor_end_m]},
        static_obstacles=statics,
        goal={
            "position_m": [base.goal.position_m[0], corridor_end_m - 1.5],
            "tolerance_m": base.goal.tolerance_m,
        },
    )
    return data


def _sensor_sim_config(*, realtime_factor: float) -> dict[str, object]:
    with (DEPLOY_DIR / "sensor_sim.toml").open("rb") as f:
        config: dict[str, object] = tomllib.load(f)
    config.update(clock="realtime", realtime_factor=realtime_factor)
    return config


# --- the monitor ---------------------------------------------------------------------


@dataclass(slots=True)
class _Arrivals:
    """What the monitoring session heard: (arrival wall ns, message) per key."""

    scans: list[tuple[int, LaserScan]] = field(default_factory=list)
    grids: list[tuple[int, int, int]] = field(default_factory=list)  # (arrival, stamp, scan_seq)
    proposals: list[tuple[int, Proposal]] = field(default_factory=list)
    commands: list[tuple[int, Twist]] = field(default_factory=list)
    rejected: int = 0
    done: threading.Event = field(default_factory=threading.Event)
    first_forward: threading.Event = field(default_factory=threading.Event)


class _Monitor:
    """Callbacks note the arrival time first; grids are decoded off Zenoh's thread."""

    def __init__(self, verifier: CommandVerifier) -> None:
        self.arrivals = _Arrivals()
        self._verifier = verifier
        self._lock = threading.Lock()
        self._grid_queue: queue.SimpleQueue[tuple[int, bytes] | None] = queue.SimpleQueue()
        self._grid_thread = threading.Thread(target=self._decode_grids, name="grids", daemon=True)

    def __enter__(self) -> _Monitor:
        self._grid_thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._grid_queue.put(None)
        self._grid_thread.join(timeout=10.0)

    def _decode_grids(self) -> None:
        while (item := self._grid_queue.get()) is not None:
            arrived_ns, payload = item
            try:
                grid = decode(GridMsg, payload)
            except CodecError:
                self._reject()
                continue
            with self._lock:
                self.arrivals.grids.append((arrived_ns, grid.stamp_ns, grid.scan_seq))

    def _reject(self) -> None:
        with self._lock:
            self.arrivals.rejected += 1

    def on_grid(self, sample: Sample) -> None:
        self._grid_queue.put((time.time_ns(), sample.payload))

    def on_scan(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        try:
            scan = decode(LaserScan, sample.payload)
        except CodecError:
            self._reject()
            return
        with self._lock:
            self.arrivals.scans.append((arrived_ns, scan))

    def on_proposal(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        try:
            proposal = decode(Proposal, sample.payload)
        except CodecError:
            self._reject()
            return
        with self._lock:
            self.arrivals.proposals.append((arrived_ns, proposal))

    def on_command(self, sample: Sample) -> None:
        arrived_ns = time.time_ns()
        try:
            # The seal only: a measurement, not the robot's gate (which the simulator runs).
            twist = decode(Twist, self._verifier.open(sample.payload).payload)
        except (AuthError, CodecError):
            self._reject()
            return
        with self._lock:
            self.arrivals.commands.append((arrived_ns, twist))
        if not twist.braking and twist.source_seq >= 0:
            self.arrivals.first_forward.set()

    def on_truth(self, sample: Sample) -> None:
        try:
            truth = decode(GroundTruth, sample.payload)
        except CodecError:
            self._reject()
            return
        if truth.done:
            self.arrivals.done.set()


# --- CPU -----------------------------------------------------------------------------


def _cpu_ticks(pid: int | str) -> int | None:
    """``utime + stime`` of a process in clock ticks, or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rpartition(")")[2].split()  # the name in parentheses may hold spaces
    return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc(5)


def _cpu_marks(pids: Mapping[str, int | str]) -> dict[str, int | None]:
    return {name: _cpu_ticks(pid) for name, pid in pids.items()}


# --- one rate ------------------------------------------------------------------------


@dataclass(slots=True, kw_only=True)
class RateResult:
    """One run at one rate (see :meth:`to_json` for the fields)."""

    rate_hz: float
    realtime_factor: float
    completed: bool
    problem: str = ""
    measured_s: float = 0.0
    scans: int = 0
    latency_ms: list[float] = field(default_factory=list)  # answered scans, in seq order
    hop_ms: dict[str, list[float]] = field(default_factory=dict)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    planner_compute_ms: list[float] = field(default_factory=list)
    cpu_percent: dict[str, float | None] = field(default_factory=dict)
    scans_without_proposal: int = 0
    scans_without_command: int = 0
    braking_commands: int = 0
    commands: int = 0
    rejected: int = 0

    def thirds_ms(self) -> tuple[float | None, float | None]:
        third = len(self.latency_ms) // 3
        if third == 0:
            return None, None
        return float(np.mean(self.latency_ms[:third])), float(np.mean(self.latency_ms[-third:]))

    def keeps_up(self) -> bool:
        first, last = self.thirds_ms()
        if first is None or last is None or self.scans == 0:
            return False
        allowed = max(KEEP_UP_GROWTH_MS, KEEP_UP_GROWTH_RATIO * first)
        skipped = self.scans_without_proposal / self.scans
        return last - first <= allowed and skipped <= KEEP_UP_MAX_SKIPPED

    def to_json(self) -> dict[str, object]:
        first, last = self.thirds_ms()
        return {
            "rate_hz": self.rate_hz,
            "realtime_factor": self.realtime_factor,
            "completed": self.completed,
            "problem": self.problem,
            "measured_s": round(self.measured_s, 3),
            "scans": self.scans,
            "latency_ms": {
                **_stats(self.latency_ms),
                "mean_first_third": first,
                "mean_last_third": last,
            },
            "hop_ms": {key: _stats(values) for key, values in self.hop_ms.items()},
            "stage_ms": {key: _stats(values) for key, values in self.stage_ms.items()},
            "planner_compute_ms": _stats(self.planner_compute_ms),
            "cpu_percent": self.cpu_percent,
            "scans_without_proposal": self.scans_without_proposal,
            "scans_without_command": self.scans_without_command,
            "braking_commands": self.braking_commands,
            "commands": self.commands,
            "rejected_by_monitor": self.rejected,
            "keeps_up": self.keeps_up(),
        }


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _stats(values: Sequence[float]) -> dict[str, float | int | None]:
    return {
        "count": len(values),
        "p50": _percentile(values, 50),
        "p99": _percentile(values, 99),
        "max": max(values) if values else None,
    }


def _analyse(result: RateResult, arrivals: _Arrivals, *, window_ns: tuple[int, int]) -> RateResult:
    lo, hi = window_ns
    scans = {s.seq: s for t, s in arrivals.scans if lo <= t < hi}
    result.scans = len(scans)
    answered_at: dict[int, int] = {}
    for arrived_ns, twist in arrivals.commands:
        if not lo <= arrived_ns:
            continue
        if twist.braking or twist.source_seq < 0:
            if arrived_ns < hi:
                result.braking_commands += 1
            continue
        answered_at.setdefault(twist.scan_seq, arrived_ns)
    result.commands = sum(1 for t, _ in arrivals.commands if lo <= t < hi)
    proposed = {p.scan_seq for _, p in arrivals.proposals}
    result.latency_ms = [
        (answered_at[seq] - scan.stamp_ns) / 1e6
        for seq, scan in sorted(scans.items())
        if seq in answered_at
    ]
    # Where the time goes, scan by scan: first grid, proposal and command naming it.
    grid_at: dict[int, int] = {}
    for arrived_ns, _, scan_seq in arrivals.grids:
        grid_at.setdefault(scan_seq, arrived_ns)
    proposal_at: dict[int, int] = {}
    for arrived_ns, proposal in arrivals.proposals:
        proposal_at.setdefault(proposal.scan_seq, arrived_ns)
    stages: dict[str, list[float]] = {"scan_to_grid": [], "grid_to_proposal": [], "to_cmd_vel": []}
    for seq, scan in scans.items():
        if seq in grid_at and seq in proposal_at and seq in answered_at:
            stages["scan_to_grid"].append((grid_at[seq] - scan.stamp_ns) / 1e6)
            stages["grid_to_proposal"].append((proposal_at[seq] - grid_at[seq]) / 1e6)
            stages["to_cmd_vel"].append((answered_at[seq] - proposal_at[seq]) / 1e6)
    result.stage_ms = stages
    result.planner_compute_ms = [p.compute_ms for t, p in arrivals.proposals if lo <= t < hi]
    result.scans_without_command = sum(1 for seq in scans if seq not in answered_at)
    result.scans_without_proposal = sum(1 for seq in scans if seq not in proposed)
    result.hop_ms = {
        "scan": [(t - s.stamp_ns) / 1e6 for t, s in arrivals.scans if lo <= t < hi],
        "grid": [(t - stamp) / 1e6 for t, stamp, _ in arrivals.grids if lo <= t < hi],
        "proposal": [(t - p.stamp_ns) / 1e6 for t, p in arrivals.proposals if lo <= t < hi],
        "cmd_vel": [(t - c.stamp_ns) / 1e6 for t, c in arrivals.commands if lo <= t < hi],
    }
    result.rejected = arrivals.rejected
    return result


def bench_rate(
    *, rate_hz: float, duration_s: float, scenario_path: Path, run_dir: Path
) -> RateResult:
    """One run of the stack at ``rate_hz`` scans per wall second, measured for ``duration_s``."""
    scenario = with_overrides(load_scenario(scenario_path), input="sensor")
    realtime_factor = 1.0 / (rate_hz * scenario.planner.step_s)
    result = RateResult(rate_hz=rate_hz, realtime_factor=realtime_factor, completed=False)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "sensor_sim.toml"
    config_path.write_text(toml_text(_sensor_sim_config(realtime_factor=realtime_factor)))
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock="realtime",
        prefix=f"bench{uuid.uuid4().hex[:8]}",
        run_dir=run_dir,
        extra_args={"sensor_sim": ("--config", str(config_path))},  # the last --config wins
    )
    with Stack(options) as stack:
        assert stack.bus is not None
        keys = stack.keys
        verifier = CommandVerifier(load_key(stack.key_file), key_expr=keys.cmd_vel)
        with (
            _Monitor(verifier) as monitor,
            stack.bus.subscribe(keys.scan, monitor.on_scan),
            stack.bus.subscribe(keys.grid, monitor.on_grid),
            stack.bus.subscribe(keys.proposal, monitor.on_proposal),
            stack.bus.subscribe(keys.cmd_vel, monitor.on_command),
            stack.bus.subscribe(keys.ground_truth, monitor.on_truth),
        ):
            for name in options.services:
                stack.start(name)
            if not stack.wait_alive(options.services, timeout_s=START_TIMEOUT_S):
                missing = sorted(set(options.services) - stack.alive())
                result.problem = f"not alive after {START_TIMEOUT_S:.0f} s: {missing}"
                return result
            arrivals = monitor.arrivals
            if not arrivals.first_forward.wait(FIRST_COMMAND_TIMEOUT_S):
                result.problem = f"no forwarded command within {FIRST_COMMAND_TIMEOUT_S:.0f} s"
                return result
            time.sleep(WARM_UP_S)  # a fixed warm-up period, not a wait for an event
            pids: dict[str, int | str] = {n: p.popen.pid for n, p in stack.processes.items()}
            pids["launcher"] = "self"
            cpu_start = _cpu_marks(pids)
            start_ns, start_mono = time.time_ns(), time.monotonic()
            arrivals.done.wait(duration_s)
            measured_s = time.monotonic() - start_mono
            end_ns = time.time_ns()
            cpu_end = _cpu_marks(pids)
            crashed = [n for n, p in stack.processes.items() if p.popen.poll() is not None]
            # Answers to the window's last scans are still on their way.
            time.sleep(0.5)
            stack.stop_all()
        ticks_per_s = os.sysconf("SC_CLK_TCK")
        for name in pids:
            a, b = cpu_start.get(name), cpu_end.get(name)
            result.cpu_percent[name] = (
                None if a is None or b is None else 100.0 * (b - a) / ticks_per_s / measured_s
            )
        result.measured_s = measured_s
        if crashed:
            result.problem = f"exited during the run: {crashed}"
        elif arrivals.done.is_set():
            result.problem = "the run ended before the measurement did"
        result.completed = not crashed
        return _analyse(result, arrivals, window_ns=(start_ns, end_ns))


# --- report --------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


@dataclass(frozen=True, slots=True, kw_only=True)
class Target:
    """One of the benchmark's goals, the measured figure, and whether it is met."""

    name: str
    value: float | bool | None
    met: bool

    def shown(self) -> str:
        return str(self.value) if isinstance(self.value, bool) else _fmt(self.value, 2)


def _at_most(name: str, value: float | None, bound: float) -> Target:
    return Target(name=name, value=value, met=value is not None and value <= bound)


def targets(results: Sequence[RateResult]) -> list[Target]:
    """The targets that apply to the rates run."""
    out: list[Target] = []
    for r in results:
        if not r.completed:
            continue
        if math.isclose(r.rate_hz, 10.0):
            p50, p99 = _percentile(r.latency_ms, 50), _percentile(r.latency_ms, 99)
            out.append(_at_most("p50 latency at 10 Hz <= 15 ms", p50, TARGET_P50_MS_AT_10HZ))
            out.append(_at_most("p99 latency at 10 Hz <= 40 ms", p99, TARGET_P99_MS_AT_10HZ))
        if math.isclose(r.rate_hz, 20.0):
            out.append(Target(name="keeps up at 20 Hz", value=r.keeps_up(), met=r.keeps_up()))
        grid_p99 = _percentile(r.hop_ms.get("grid", []), 99)
        out.append(
            _at_most(f"grid hop p99 at {r.rate_hz:g} Hz <= 2 ms", grid_p99, TARGET_GRID_HOP_P99_MS)
        )
    return out


def format_table(results: Sequence[RateResult]) -> str:
    services = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor", "launcher")
    lines = [
        f"{'rate':>6} {'scans':>6} {'lat p50':>8} {'p99':>7} {'max':>7} {'1st/3rd':>8} "
        f"{'last/3rd':>8} {'no prop':>7} {'no cmd':>7} {'brake':>6} {'keeps up':>8}",
    ]
    for r in results:
        first, last = r.thirds_ms()
        lat = r.latency_ms
        lines.append(
            f"{r.rate_hz:>4g}Hz {r.scans:>6d} {_fmt(_percentile(lat, 50)):>8} "
            f"{_fmt(_percentile(lat, 99)):>7} {_fmt(max(lat) if lat else None):>7} "
            f"{_fmt(first):>8} {_fmt(last):>8} {r.scans_without_proposal:>7d} "
            f"{r.scans_without_command:>7d} {r.braking_commands:>6d} "
            f"{'yes' if r.keeps_up() else 'no':>8}"
        )
    lines += ["", f"{'hop (ms)':>10} " + " ".join(f"{k + ' p50/p99':>20}" for k in _HOPS)]
    for r in results:
        cells = [
            f"{_fmt(_percentile(r.hop_ms.get(k, []), 50), 2)}/"
            f"{_fmt(_percentile(r.hop_ms.get(k, []), 99), 2)}"
            for k in _HOPS
        ]
        lines.append(f"{r.rate_hz:>8g}Hz " + " ".join(f"{c:>20}" for c in cells))
    lines += ["", f"{'stage (ms)':>10} " + " ".join(f"{k + ' p50/p99':>24}" for k in _STAGES)]
    for r in results:
        cells = [
            f"{_fmt(_percentile(v, 50), 1)}/{_fmt(_percentile(v, 99), 1)}"
            for v in (*(r.stage_ms.get(k, []) for k in _STAGES[:-1]), r.planner_compute_ms)
        ]
        lines.append(f"{r.rate_hz:>8g}Hz " + " ".join(f"{c:>24}" for c in cells))
    lines += ["", f"{'CPU (%)':>10} " + " ".join(f"{s:>13}" for s in services)]
    for r in results:
        cells = [_fmt(r.cpu_percent.get(s)) for s in services]
        lines.append(f"{r.rate_hz:>8g}Hz " + " ".join(f"{c:>13}" for c in cells))
    problems = [f"{r.rate_hz:g} Hz: {r.problem}" for r in results if r.problem]
    if problems:
        lines += ["", *problems]
    return "\n".join(lines)


_HOPS = ("scan", "grid", "proposal", "cmd_vel")
_STAGES = ("scan_to_grid", "grid_to_proposal", "to_cmd_vel", "planner_compute")


def run_stack_bench(
    *,
    out: Path,
    rates_hz: Sequence[float],
    duration_s: float,
    stdout: TextIO | None = None,
) -> int:
    """Run the stack once per rate, print the table, write JSON to ``out``.

    Args:
        out: the JSON file; its parent directories are created. The services'
            logs go to ``<out without suffix>_logs/<rate>hz/``.
        rates_hz: scans per wall second, each in [0.5, 50] (the simulator's
            realtime factor must stay in [0.1, 100] at a 0.2 s step).
        duration_s: measured seconds per rate, after the stack is up and a
            second of warm-up.

    Returns:
        0 once the table and JSON are written, whether or not the targets are
        met (the table says); 1 if a run could not be measured; 2 on bad
        arguments.
    """
    table_out = sys.stdout if stdout is None else stdout
    base = load_scenario("crossroad")
    bad = [r for r in rates_hz if not 0.1 <= 1.0 / (r * base.planner.step_s) <= 100.0]
    if not rates_hz or bad or not 0.0 < duration_s <= 600.0:
        print(
            f"pvonav bench --stack: rates must give a realtime factor in [0.1, 100] at the "
            f"scenario's {base.planner.step_s} s step, and duration_s in (0, 600]; "
            f"got rates {list(rates_hz)}, duration_s {duration_s}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    logs_dir = out.with_suffix("").with_name(out.stem + "_logs")
    load_before = os.getloadavg()
    results: list[RateResult] = []
    with tempfile.TemporaryDirectory(prefix="pvonav-bench-stack-") as tmp:
        scenario_path = Path(tmp) / "crossroad_long.toml"
        scenario_path.write_text(toml_text(bench_scenario_dict(base)))
        for rate in rates_hz:
            print(f"bench --stack: {rate:g} Hz for {duration_s:g} s", file=sys.stderr, flush=True)
            results.append(
                bench_rate(
                    rate_hz=rate,
                    duration_s=duration_s,
                    scenario_path=scenario_path,
                    run_dir=logs_dir / f"{rate:g}hz",
                )
            )
    load_after = os.getloadavg()
    goals = targets(results)
    report = {
        "schema_version": _SCHEMA_VERSION,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": sys.platform,
            # Other work on the machine skews every figure: look here first.
            "loadavg_before": load_before,
            "loadavg_after": load_after,
        },
        "method": {
            "scenario": "crossroad, north corridor drawn out to "
            f"{CORRIDOR_END_M} m, sensor input (128x128x81 grid)",
            "rate": "sensor_sim realtime_factor = 1 / (rate * step_s); step_s stays 0.2 s",
            "latency": "scan stamp_ns -> arrival of the first forwarded cmd_vel with that "
            "scan_seq, at a monitor session in the launcher",
            "hop": "arrival at the monitor - stamp_ns",
            "cpu": "utime+stime over the window / window, % of one core",
            "warm_up_s": WARM_UP_S,
            "duration_s": duration_s,
        },
        "rates": [r.to_json() for r in results],
        "targets": [{"target": t.name, "value": t.value, "met": t.met} for t in goals],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(results), file=table_out)
    print("", file=table_out)
    for t in goals:
        print(f"{'met' if t.met else 'NOT met':>8}: {t.name} ({t.shown()})", file=table_out)
    print(
        f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before, "
        f"{load_after[0]:.1f} after; JSON: {out}; logs: {logs_dir}",
        file=table_out,
    )
    return EXIT_OK if all(r.completed for r in results) else EXIT_FAILED
