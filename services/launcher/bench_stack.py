"""``pvonav bench --stack``: the whole stack's latency and CPU in real time, against its floor.

A benchmark, not a test: it prints a table and writes JSON, and says which
targets were met; it asserts nothing.

What runs, at each rate, one after the other on this machine:

* **the stack**: the four services as processes (``sensor_sim`` with the
  laser, ``bof_estimator`` on the 128 x 128 x 81 grid, ``pvo_planner``,
  ``supervisor``) and the launcher's router session, in realtime mode;
* **the floor**: the same four processes through the same kind of router,
  with the same identities, seals and message sizes (the stack's medians,
  heard in the same run) but no compute: an echo chain
  (:mod:`services.launcher.bench_floor`).

Then, once, **the kernels** (:func:`services.launcher.bench.run_cases` on the
scenario's grid, at the services' torch threads and the number of objects
the stack's grids carried): the BOF step and the PVO decision over the
robot's dynamic window at the scenario's horizon. The stack's p50 is
reported over the floor's p50, and over the floor's p50 plus the kernels'
medians: what is left is neither transport nor kernels (codecs, quantising,
scheduling on the shared cores).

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

What is measured, and how: :mod:`services.launcher.bench_measure`.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import tomllib
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO, cast

from services.launcher.bench_floor import bench_floor_rate, floor_payload_bytes
from services.launcher.bench_kernels import FloorRatios, Kernels, run_kernels
from services.launcher.bench_measure import (
    HOPS,
    STAGES,
    WARM_UP_S,
    RateResult,
    analyse,
    fmt,
    measure_running,
    percentile,
)
from services.launcher.bench_monitor import Monitor, message_parsers
from services.launcher.stack import DEPLOY_DIR, Stack, StackOptions
from shared.auth import load_key
from shared.command_gate import CommandVerifier
from shared.config import toml_text
from shared.scenario import (
    BoxObstacle,
    Scenario,
    load_scenario,
    scenario_to_dict,
    with_overrides,
)

__all__ = [
    "DEFAULT_RATES_HZ",
    "FloorRatios",
    "Kernels",
    "RatePair",
    "RateResult",
    "Target",
    "bench_scenario_dict",
    "build_report",
    "format_table",
    "run_stack_bench",
    "sensor_sim_config",
    "targets",
]

DEFAULT_RATES_HZ: tuple[float, ...] = (10.0, 20.0)
DEFAULT_DURATION_S = 10.0
DEFAULT_REPEATS = 30
CORRIDOR_END_M = 120.0
START_TIMEOUT_S = 60.0
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
_SCHEMA_VERSION = 2
# Targets (ms), from the "done when".
TARGET_P50_MS_AT_10HZ = 12.0
TARGET_P99_MS_AT_10HZ = 30.0
TARGET_GRID_HOP_P99_MS = 2.0
TARGET_OVER_FLOOR = 2.0  # the stack's p50 over (the floor's p50 + the kernels' medians)
_SERVICES = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor", "launcher")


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


def sensor_sim_config(*, realtime_factor: float) -> dict[str, object]:
    with (DEPLOY_DIR / "sensor_sim.toml").open("rb") as f:
        config: dict[str, object] = tomllib.load(f)
    config.update(clock="realtime", realtime_factor=realtime_factor)
    return config


# --- one rate: the stack, then its floor ---------------------------------------------


def bench_rate(
    *, rate_hz: float, duration_s: float, scenario_path: Path, run_dir: Path
) -> RateResult:
    """One run of the stack at ``rate_hz`` scans per wall second, measured for ``duration_s``."""
    scenario = with_overrides(load_scenario(scenario_path), input="sensor")
    realtime_factor = 1.0 / (rate_hz * scenario.planner.step_s)
    result = RateResult(rate_hz=rate_hz)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "sensor_sim.toml"
    config_path.write_text(toml_text(sensor_sim_config(realtime_factor=realtime_factor)))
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
        verifier = CommandVerifier(load_key(stack.key_file), key_expr=stack.keys.cmd_vel)
        with Monitor(message_parsers(verifier)).watching(stack.bus, stack.keys) as monitor:
            for name in options.services:
                stack.start(name)
            if not stack.wait_alive(options.services, timeout_s=START_TIMEOUT_S):
                missing = sorted(set(options.services) - stack.alive())
                result.problem = f"not alive after {START_TIMEOUT_S:.0f} s: {missing}"
                return result
            processes = {n: p.popen for n, p in stack.processes.items()}
            window = measure_running(monitors=[monitor], processes=processes, duration_s=duration_s)
            stack.stop_all()
        return analyse(result, monitor.snapshot(), window=window)


@dataclass(slots=True, kw_only=True)
class RatePair:
    """The stack and its floor at one rate, and the sizes the floor's echoes took."""

    rate_hz: float
    stack: RateResult
    floor: RateResult
    floor_payload_bytes: dict[str, int] = field(default_factory=dict)


def floor_ratios(pair: RatePair, kernels: Kernels | None) -> FloorRatios:
    return FloorRatios(
        stack_p50_ms=pair.stack.p50_ms(),
        floor_p50_ms=pair.floor.p50_ms(),
        kernels_ms=None if kernels is None else kernels.total_ms,
    )


# --- report ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Target:
    """One of the benchmark's goals, the measured figure, and whether it is met."""

    name: str
    value: float | bool | None
    met: bool

    def shown(self) -> str:
        return str(self.value) if isinstance(self.value, bool) else fmt(self.value, 2)


def _at_most(name: str, value: float | None, bound: float) -> Target:
    return Target(name=name, value=value, met=value is not None and value <= bound)


def targets(pairs: Sequence[RatePair], kernels: Kernels | None) -> list[Target]:
    """The targets that apply to the rates run."""
    out: list[Target] = []
    for pair in pairs:
        r = pair.stack
        if not r.completed:
            continue
        if math.isclose(r.rate_hz, 10.0):
            p50, p99 = percentile(r.latency_ms, 50), percentile(r.latency_ms, 99)
            for name, value, bound in (
                ("p50", p50, TARGET_P50_MS_AT_10HZ),
                ("p99", p99, TARGET_P99_MS_AT_10HZ),
            ):
                out.append(_at_most(f"{name} latency at 10 Hz <= {bound:g} ms", value, bound))
        if math.isclose(r.rate_hz, 20.0):
            out.append(Target(name="keeps up at 20 Hz", value=r.keeps_up(), met=r.keeps_up()))
        grid_p99 = percentile(r.hop_ms.get("grid", []), 99)
        out.append(
            _at_most(
                f"grid hop p99 at {r.rate_hz:g} Hz <= {TARGET_GRID_HOP_P99_MS:g} ms",
                grid_p99,
                TARGET_GRID_HOP_P99_MS,
            )
        )
        if pair.floor.completed:
            out.append(
                _at_most(
                    f"stack p50 / (floor p50 + kernels) at {r.rate_hz:g} Hz "
                    f"<= {TARGET_OVER_FLOOR:g}",
                    floor_ratios(pair, kernels).over_floor_and_kernels,
                    TARGET_OVER_FLOOR,
                )
            )
    return out


def _runs(pairs: Sequence[RatePair]) -> list[tuple[str, RateResult]]:
    return [
        (f"{p.rate_hz:>4g}Hz {name:<5}", r)
        for p in pairs
        for name, r in (("stack", p.stack), ("floor", p.floor))
    ]


def format_table(pairs: Sequence[RatePair], kernels: Kernels | None) -> str:
    runs = _runs(pairs)
    lines = [
        f"{'run':>12} {'scans':>6} {'lat p50':>8} {'p99':>7} {'max':>7} {'1st/3rd':>8} "
        f"{'last/3rd':>8} {'no prop':>7} {'no cmd':>7} {'brake':>6} {'keeps up':>8}",
    ]
    for label, r in runs:
        first, last = r.thirds_ms()
        lat = r.latency_ms
        lines.append(
            f"{label:>12} {r.scans:>6d} {fmt(percentile(lat, 50)):>8} "
            f"{fmt(percentile(lat, 99)):>7} {fmt(max(lat) if lat else None):>7} "
            f"{fmt(first):>8} {fmt(last):>8} {r.scans_without_proposal:>7d} "
            f"{r.scans_without_command:>7d} {r.braking_commands:>6d} "
            f"{'yes' if r.keeps_up() else 'no':>8}"
        )
    lines += ["", f"{'hop (ms)':>12} " + " ".join(f"{k + ' p50/p99':>20}" for k in HOPS)]
    for label, r in runs:
        cells = [
            f"{fmt(percentile(r.hop_ms.get(k, []), 50), 2)}/"
            f"{fmt(percentile(r.hop_ms.get(k, []), 99), 2)}"
            for k in HOPS
        ]
        lines.append(f"{label:>12} " + " ".join(f"{c:>20}" for c in cells))
    stage_names = (*STAGES, "planner_compute")
    lines += ["", f"{'stage (ms)':>12} " + " ".join(f"{k + ' p50/p99':>24}" for k in stage_names)]
    for label, r in runs:
        cells = [
            f"{fmt(percentile(v, 50), 1)}/{fmt(percentile(v, 99), 1)}"
            for v in (*(r.stage_ms.get(k, []) for k in STAGES), r.planner_compute_ms)
        ]
        lines.append(f"{label:>12} " + " ".join(f"{c:>24}" for c in cells))
    lines += ["", f"{'CPU (%)':>12} " + " ".join(f"{s:>13}" for s in _SERVICES)]
    for label, r in runs:
        cells = [fmt(r.cpu_percent.get(s)) for s in _SERVICES]
        lines.append(f"{label:>12} " + " ".join(f"{c:>13}" for c in cells))
    lines += ["", f"{'bytes p50':>12} " + " ".join(f"{k:>13}" for k in HOPS)]
    for label, r in runs:
        cells = [fmt(r.payload_bytes.get(k), 0) for k in HOPS]
        lines.append(f"{label:>12} " + " ".join(f"{c:>13}" for c in cells))
    lines += ["", _kernels_line(kernels), ""]
    lines.append(
        f"{'vs floor':>12} {'stack p50':>10} {'floor p50':>10} {'kernels':>8} "
        f"{'stack/floor':>12} {'stack/(floor+kernels)':>22} {'rest (ms)':>10}"
    )
    for pair in pairs:
        q = floor_ratios(pair, kernels)
        lines.append(
            f"{pair.rate_hz:>10g}Hz {fmt(q.stack_p50_ms):>10} {fmt(q.floor_p50_ms):>10} "
            f"{fmt(q.kernels_ms):>8} {fmt(q.over_floor, 2):>12} "
            f"{fmt(q.over_floor_and_kernels, 2):>22} {fmt(q.unexplained_ms):>10}"
        )
    problems = [f"{label.strip()}: {r.problem}" for label, r in runs if r.problem]
    if kernels is not None and kernels.problem:
        problems.append(f"kernels: {kernels.problem}")
    if problems:
        lines += ["", *problems]
    return "\n".join(lines)


def _kernels_line(kernels: Kernels | None) -> str:
    if kernels is None:
        return "kernels: not run"
    sizes = ", ".join(f"{r.case} {r.size} {r.median_ms:.2f} ms" for r in kernels.rows)
    return (
        f"kernels (medians, {kernels.threads} torch thread(s), K={kernels.num_objects}): "
        f"{sizes or '-'}; sum {fmt(kernels.total_ms, 2)} ms"
    )


def build_report(
    pairs: Sequence[RatePair],
    *,
    kernels: Kernels | None,
    duration_s: float,
    load_before: Sequence[float],
    load_after: Sequence[float],
) -> dict[str, object]:
    """The JSON written by :func:`run_stack_bench`."""
    goals = targets(pairs, kernels)
    return {
        "schema_version": _SCHEMA_VERSION,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": sys.platform,
            # Other work on the machine skews every figure: look here first.
            "loadavg_before": list(load_before),
            "loadavg_after": list(load_after),
        },
        "method": {
            "scenario": "crossroad, north corridor drawn out to "
            f"{CORRIDOR_END_M} m, sensor input (128x128x81 grid)",
            "rate": "sensor_sim realtime_factor = 1 / (rate * step_s); step_s stays 0.2 s",
            "latency": "scan stamp_ns -> arrival of the first forwarded cmd_vel with that "
            "scan_seq, at a monitor session in the launcher",
            "hop": "arrival at the monitor - stamp_ns",
            "cpu": "utime+stime over the window / window, % of one core",
            "floor": "the same 4 processes, identities, router and seals, echoing messages "
            "of the stack's median sizes (payload_bytes) with no compute and no codec",
            "kernels": "bench.run_cases on the scenario's grid, window and horizon, "
            "in the launcher after the runs, at the services' torch threads",
            "warm_up_s": WARM_UP_S,
            "duration_s": duration_s,
        },
        "kernels": None if kernels is None else kernels.to_json(),
        "rates": [
            {
                "rate_hz": p.rate_hz,
                "stack": p.stack.to_json(),
                "floor": {**p.floor.to_json(), "payload_bytes": p.floor_payload_bytes},
                "against_floor": floor_ratios(p, kernels).to_json(),
            }
            for p in pairs
        ],
        "targets": [{"target": t.name, "value": t.value, "met": t.met} for t in goals],
    }


def _kernel_objects(pairs: Sequence[RatePair], scenario: Scenario) -> int:
    seen = [p.stack.grid_objects for p in pairs if p.stack.grid_objects is not None]
    return round(sorted(seen)[len(seen) // 2]) if seen else len(scenario.moving_obstacles)


def run_stack_bench(
    *,
    out: Path,
    rates_hz: Sequence[float],
    duration_s: float,
    repeats: int = DEFAULT_REPEATS,
    stdout: TextIO | None = None,
    kernels_run: Callable[..., Kernels] = run_kernels,
) -> int:
    """Run the stack and its floor once per rate, then the kernels; print the table, write JSON.

    Args:
        out: the JSON file; its parent directories are created. The services'
            logs go to ``<out without suffix>_logs/<rate>hz/`` (the floor's
            to ``<rate>hz_floor/``).
        rates_hz: scans per wall second, each in [0.5, 50] (the simulator's
            realtime factor must stay in [0.1, 100] at a 0.2 s step).
        duration_s: measured seconds per rate and run, after the stack is up
            and a second of warm-up.
        repeats: timed calls per kernel.

    Returns:
        0 once the table and JSON are written, whether or not the targets are
        met (the table says); 1 if a run could not be measured; 2 on bad
        arguments.
    """
    table_out = sys.stdout if stdout is None else stdout
    base = load_scenario("crossroad")
    bad = [r for r in rates_hz if not 0.1 <= 1.0 / (r * base.planner.step_s) <= 100.0]
    if not rates_hz or bad or not 0.0 < duration_s <= 600.0 or repeats < 1:
        print(
            f"pvonav bench --stack: rates must give a realtime factor in [0.1, 100] at the "
            f"scenario's {base.planner.step_s} s step, duration_s in (0, 600] and repeats "
            f">= 1; got rates {list(rates_hz)}, duration_s {duration_s}, repeats {repeats}",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    logs_dir = out.with_suffix("").with_name(out.stem + "_logs")
    load_before = os.getloadavg()
    pairs: list[RatePair] = []
    with tempfile.TemporaryDirectory(prefix="pvonav-bench-stack-") as tmp:
        scenario_path = Path(tmp) / "crossroad_long.toml"
        scenario_path.write_text(toml_text(bench_scenario_dict(base)))
        scenario = with_overrides(load_scenario(scenario_path), input="sensor")
        for rate in rates_hz:
            print(f"bench --stack: {rate:g} Hz for {duration_s:g} s", file=sys.stderr, flush=True)
            stack = bench_rate(
                rate_hz=rate,
                duration_s=duration_s,
                scenario_path=scenario_path,
                run_dir=logs_dir / f"{rate:g}hz",
            )
            sizes = floor_payload_bytes(stack.payload_bytes)
            print(f"bench --stack: {rate:g} Hz floor, {sizes}", file=sys.stderr, flush=True)
            floor = bench_floor_rate(
                rate_hz=rate,
                duration_s=duration_s,
                payload_bytes=sizes,
                scenario=scenario,
                prefix=f"floor{uuid.uuid4().hex[:8]}",
                run_dir=logs_dir / f"{rate:g}hz_floor",
            )
            pairs.append(
                RatePair(rate_hz=rate, stack=stack, floor=floor, floor_payload_bytes=sizes)
            )
        kernels = kernels_run(
            scenario,
            num_objects=_kernel_objects(pairs, scenario),
            repeats=repeats,
            threads=StackOptions(scenario=scenario, scenario_arg="").threads,
        )
    load_after = os.getloadavg()
    report = build_report(
        pairs,
        kernels=kernels,
        duration_s=duration_s,
        load_before=load_before,
        load_after=load_after,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(pairs, kernels), file=table_out)
    print("", file=table_out)
    for t in targets(pairs, kernels):
        print(f"{'met' if t.met else 'NOT met':>8}: {t.name} ({t.shown()})", file=table_out)
    print(
        f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before, "
        f"{load_after[0]:.1f} after; JSON: {out}; logs: {logs_dir}",
        file=table_out,
    )
    completed = all(p.stack.completed and p.floor.completed for p in pairs)
    return EXIT_OK if completed else EXIT_FAILED
