"""``pvonav bench --scale``: its cases, its scene, its router's access control, its CPU
accounting, its table and JSON, and its argument checks.

Nothing here is timed and no stack runs: the results are built by hand, the
CPU meter reads fake ``stat`` lines (and, once, a busy child process, read
with loose logic: its ticks grow, a reaped one reads None).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.launcher import bench_cmd, bench_scale
from services.launcher.bench_measure import CpuMeter, RateResult
from services.launcher.bench_router import merged_access_control
from services.launcher.bench_scale import (
    BASE,
    DEFAULT_CASES,
    CaseResult,
    ScaleCase,
    build_report,
    format_table,
    run_scale_bench,
    scale_scenario_dict,
)
from shared.config import toml_text
from shared.keys import Keys
from shared.scenario import load_scenario
from shared.trust import access_control

DEADLINE_S = 30.0

# --- the cases --------------------------------------------------------------------------


def test_each_case_changes_one_factor_of_the_base() -> None:
    assert DEFAULT_CASES[0] == BASE
    assert (BASE.grid_cells, BASE.horizon_steps, BASE.num_objects, BASE.robots) == (128, 5, 4, 1)
    names = [c.name for c in DEFAULT_CASES]
    assert len(set(names)) == len(names)
    fields = {"grid": "grid_cells", "horizon": "horizon_steps", "objects": "num_objects"}
    fields["robots"] = "robots"
    for case in DEFAULT_CASES[1:]:
        changed = [
            f.name
            for f in dataclasses.fields(ScaleCase)
            if f.name not in ("name", "factor") and getattr(case, f.name) != getattr(BASE, f.name)
        ]
        assert changed == [fields[case.factor]], case
        assert case.value == getattr(case, fields[case.factor])
    assert BASE.value is None
    values = {(c.factor, c.value) for c in DEFAULT_CASES[1:]}
    assert values == {
        ("grid", 256),
        ("grid", 512),
        ("horizon", 10),
        ("horizon", 15),
        ("objects", 16),
        ("objects", 64),
        ("robots", 2),
        ("robots", 4),
    }


@pytest.mark.parametrize("case", [BASE, *DEFAULT_CASES[1:7]], ids=lambda c: c.name)
def test_the_scene_is_a_valid_scenario_with_the_cases_grid_horizon_and_objects(
    tmp_path: Path, case: ScaleCase
) -> None:
    path = tmp_path / "scene.toml"
    path.write_text(toml_text(scale_scenario_dict(case)))
    scenario = load_scenario(path)  # validated as a file
    assert scenario.input == "sensor"
    assert scenario.grid.size_cells == (case.grid_cells, case.grid_cells)
    assert scenario.planner.horizon_steps == case.horizon_steps
    assert len(scenario.moving_obstacles) == case.num_objects
    assert scenario.static_obstacles == ()
    geometry = scenario.geometry
    half_m = 64 * geometry.cell_size_m  # half the base grid's side
    for disc in scenario.moving_obstacles:
        x, y = disc.start_m
        assert disc.velocity_mps is not None
        # Beside the robot's lane, in the smallest grid and near the laser, driving with it.
        assert abs(x) >= bench_scale.FIRST_LANE_M and abs(x) < half_m and abs(y) < half_m
        assert math.hypot(x, 0.0) <= scenario.sensor.range_m
        assert disc.velocity_mps == (0.0, scenario.robot.velocity_max_mps[1])
        speed_cells = geometry.mps_to_cells_per_step(disc.velocity_mps[1])
        assert speed_cells <= geometry.max_velocity_cells_per_step
    assert scenario.robot.start_velocity_mps == (0.0, bench_scale.LANE_SPEED_MPS)


@pytest.mark.parametrize("count", [1, 4, 5, 16, 17, 64])
def test_the_lanes_hold_exactly_the_objects_asked_none_on_top_of_another(count: int) -> None:
    discs = bench_scale._lane_discs(count)
    assert len(discs) == count
    starts = [tuple(d["start_m"]) for d in discs]
    assert len(set(starts)) == count
    for i, a in enumerate(starts):
        for b in starts[i + 1 :]:
            assert math.dist(a, b) > 2 * bench_scale.DISC_RADIUS_M


# --- one router for every robot ---------------------------------------------------------


def _puts(table: dict[str, object]) -> dict[str, list[str]]:
    return {r["id"]: r["key_exprs"] for r in table["rules"]}


def test_one_robots_merged_access_control_is_up_s() -> None:
    keys = Keys(prefix="scaletest0", robot="r0")
    assert merged_access_control([keys]) == access_control(keys, tls=False)


def test_the_merged_access_control_gives_each_rule_every_robots_keys() -> None:
    a, b = Keys(prefix="scaletesta", robot="r0"), Keys(prefix="scaletestb", robot="r0")
    merged = merged_access_control([a, b])
    one, other = access_control(a, tls=False), access_control(b, tls=False)
    assert merged["subjects"] == one["subjects"] and merged["policies"] == one["policies"]
    assert merged["default_permission"] == "deny"
    for rule_id, exprs in _puts(merged).items():
        assert exprs == _puts(one)[rule_id] + _puts(other)[rule_id]
    assert a.proposal in _puts(merged)["put-pvo_planner"]
    assert b.proposal in _puts(merged)["put-pvo_planner"]
    assert b.cmd_vel not in _puts(merged)["put-pvo_planner"]


# --- CPU --------------------------------------------------------------------------------


def _stat(name: str, utime: int, stime: int) -> str:
    # proc(5): pid (comm) state ppid ... utime (14th) stime (15th) ...
    rest = ["S", "1"] + ["0"] * 9 + [str(utime), str(stime)] + ["0"] * 30
    return f"4242 ({name}) " + " ".join(rest)


def test_cpu_is_utime_plus_stime_over_the_window_as_a_share_of_one_core() -> None:
    lines = {1: _stat("python -m x (a) b", 100, 50), 2: _stat("sim", 10, 0)}
    meter = CpuMeter(read_stat=lines.get, ticks_per_s=100.0)
    assert meter.ticks(1) == 150  # the name's spaces and parentheses do not shift the fields
    start = meter.marks({"estimator": 1, "sim": 2, "gone": 3})
    assert start == {"estimator": 150, "sim": 10, "gone": None}
    lines[1] = _stat("python -m x (a) b", 120, 80)  # +50 ticks = 0.5 s of CPU
    del lines[2]  # exited during the window
    end = meter.marks({"estimator": 1, "sim": 2, "gone": 3})
    percent = meter.percent(start, end, window_s=2.0)
    assert percent == {"estimator": pytest.approx(25.0), "sim": None, "gone": None}
    assert meter.percent(start, start, window_s=0.0) == dict.fromkeys(start)


def test_a_busy_child_gains_ticks_and_a_reaped_one_reads_none() -> None:
    meter = CpuMeter()
    assert isinstance(meter.ticks("self"), int)
    child = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        first = meter.ticks(child.pid)
        assert first is not None
        deadline = time.monotonic() + DEADLINE_S
        while (now := meter.ticks(child.pid)) is not None and now < first + 5:
            assert time.monotonic() < deadline, "a busy child gained no CPU time"
            time.sleep(0.01)
    finally:
        child.kill()
        child.wait(timeout=DEADLINE_S)
    assert meter.ticks(child.pid) is None


# --- the table and the JSON -------------------------------------------------------------


def _robot(latency_ms: list[float], *, cpu: float) -> RateResult:
    return RateResult(
        rate_hz=10.0,
        completed=True,
        scans=len(latency_ms),
        latency_ms=latency_ms,
        hop_ms={"grid": [5.0] * len(latency_ms)},
        grid_objects=4.0,
        cpu_percent={s: cpu for s in ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")},
    )


def _two_robots() -> CaseResult:
    return CaseResult(
        case=DEFAULT_CASES[7],
        robots=[_robot([10.0, 20.0], cpu=10.0), _robot([30.0, 40.0], cpu=20.0)],
        launcher_cpu_percent=6.0,
        wall_s=12.0,
    )


def test_a_case_pools_its_robots_latency_and_averages_their_cpu() -> None:
    r = _two_robots()
    assert r.completed
    assert sorted(r.latency_ms()) == [10.0, 20.0, 30.0, 40.0]
    assert r.cpu_per_robot() == dict.fromkeys(bench_scale._SERVICES, 15.0)
    assert r.cpu_total() == pytest.approx(4 * 10.0 + 4 * 20.0 + 6.0)
    data = r.to_json()
    assert data["latency_ms"] == {"p50": 25.0, "p99": pytest.approx(39.7)}
    assert data["case"]["robots"] == 2
    assert len(data["robots"]) == 2
    gone = dataclasses.replace(r, launcher_cpu_percent=None)
    assert gone.cpu_total() is None


def test_a_failed_case_has_no_figures_and_says_why() -> None:
    failed = CaseResult(case=DEFAULT_CASES[2], robots=[RateResult(rate_hz=10.0)], problem="boom")
    assert not failed.completed
    assert failed.cpu_total() is None
    table = format_table([_two_robots(), failed])
    lines = table.splitlines()
    assert lines[0].split()[:4] == ["case", "factor", "value", "scans"]
    assert any(line.startswith("robots2") and " 25.0 " in line for line in lines)
    assert "grid512: boom" in table


def test_the_report_is_json_with_the_method_and_every_case() -> None:
    report = build_report(
        [_two_robots()], rate_hz=10.0, duration_s=3.0, load_before=(1.0,), load_after=(1.5,)
    )
    data = json.loads(json.dumps(report))
    assert data["schema_version"] == 1
    assert data["method"]["base"] == dataclasses.asdict(BASE)
    assert data["method"]["duration_s"] == 3.0
    assert [c["case"]["name"] for c in data["cases"]] == ["robots2"]
    assert data["cases"][0]["cpu_percent_per_robot"]["bof_estimator"] == 15.0


# --- arguments --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rate_hz", "duration_s", "names"),
    [
        (10.0, 3.0, ["base", "grid1024"]),
        (10.0, 3.0, []),
        (10.0, 0.0, ["base"]),
        (10.0, 500.0, ["base"]),
        (1000.0, 3.0, ["base"]),
    ],
)
def test_bad_arguments_are_refused_before_anything_runs(
    tmp_path: Path, rate_hz: float, duration_s: float, names: list[str]
) -> None:
    out = tmp_path / "scale.json"
    code = run_scale_bench(out=out, rate_hz=rate_hz, duration_s=duration_s, case_names=names)
    assert code == bench_scale.EXIT_BAD_INPUT
    assert not out.exists()


def _bench_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_cmd.add_parser(parser.add_subparsers())
    return parser.parse_args(["bench", *argv])


def test_the_command_line_takes_scale_with_one_rate_and_cases_only_with_scale(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "x.json")
    assert bench_cmd.cmd(_bench_args("--cases", "base", "--out", out)) == 2
    assert "--cases goes with --scale" in capsys.readouterr().err
    assert bench_cmd.cmd(_bench_args("--scale", "--rates-hz", "10", "20", "--out", out)) == 2
    assert "one rate" in capsys.readouterr().err
    assert bench_cmd.cmd(_bench_args("--scale", "--cases", "nope", "--out", out)) == 2
    with pytest.raises(SystemExit):
        _bench_args("--scale", "--stack")
    args = _bench_args("--scale", "--duration-s", "2", "--cases", "base", "robots2")
    assert (args.scale, args.duration_s, args.cases) == (True, 2.0, ["base", "robots2"])
