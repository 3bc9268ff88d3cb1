"""``pvonav bench --stack`` against its floor: the echoes, the analysis, the ratios, the report.

Nothing here is timed and nothing runs a stack: the analysis gets arrivals
written by hand, the report gets results built by hand, and the arithmetic
is checked against numbers worked out in the test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.launcher import bench_stack
from services.launcher.bench_echo import echo_payload, padding_for, read_echo
from services.launcher.bench_floor import NOMINAL_PAYLOAD_BYTES, echo_parsers, floor_payload_bytes
from services.launcher.bench_kernels import FloorRatios, Kernels, kernel_settings, pick_kernels
from services.launcher.bench_measure import RateResult, Window, analyse
from services.launcher.bench_monitor import Arrivals, Heard, message_parsers, read_grid_header
from services.launcher.bench_rows import BenchRow
from shared.auth import AuthError
from shared.codec import CodecError
from shared.command_gate import CommandSealer, CommandVerifier
from shared.geometry import GridGeometry
from shared.keys import Keys
from shared.messages import PDF_CODE_PEAK, GridMsg, Twist, encode
from shared.scenario import load_scenario

KEY = b"k" * 32
KEYS = Keys(prefix="benchtest", robot="r0")


# --- the echoes -------------------------------------------------------------------------


def test_an_echo_carries_its_header_at_the_size_asked() -> None:
    payload = echo_payload(seq=7, stamp_ns=123, scan_seq=5, padding=padding_for(1000))
    assert len(payload) == 1000
    assert read_echo(payload) == (7, 123, 5)
    assert len(echo_payload(seq=0, stamp_ns=0, scan_seq=0, padding=padding_for(3))) == 32


def test_a_short_or_foreign_payload_is_no_echo() -> None:
    with pytest.raises(CodecError, match="shorter"):
        read_echo(b"x" * 10)
    with pytest.raises(CodecError, match="magic"):
        read_echo(b"y" * 64)


def test_the_floor_parsers_read_echoes_and_check_the_command_seal() -> None:
    parsers = echo_parsers(CommandVerifier(KEY, key_expr=KEYS.cmd_vel))
    grid = echo_payload(seq=3, stamp_ns=1_000, scan_seq=2, padding=padding_for(500))
    heard = parsers.grid(2_000, grid)
    assert (heard.seq, heard.stamp_ns, heard.scan_seq, heard.size_bytes) == (3, 1_000, 2, 500)
    command = echo_payload(seq=1, stamp_ns=5, scan_seq=2, padding=b"")
    sealed = CommandSealer(KEY, key_expr=KEYS.cmd_vel).seal(command)
    assert parsers.command(9, sealed).scan_seq == 2
    assert parsers.command(9, sealed).answers
    forged = CommandSealer(b"f" * 32, key_expr=KEYS.cmd_vel).seal(command)
    with pytest.raises(AuthError):
        parsers.command(9, forged)


def test_the_floor_takes_the_stacks_sizes_and_nominal_ones_where_none_were_heard() -> None:
    sizes = floor_payload_bytes({"scan": 1754.6, "grid": None, "proposal": 280.0})
    assert sizes == {
        "scan": 1755,
        "grid": NOMINAL_PAYLOAD_BYTES["grid"],
        "proposal": 280,
        "cmd_vel": NOMINAL_PAYLOAD_BYTES["cmd_vel"],
    }


# --- the real messages, as the monitor reads them --------------------------------------


def _grid(*, seq: int, stamp_ns: int, scan_seq: int, num_objects: int) -> GridMsg:
    geometry = GridGeometry(
        size_cells=(4, 4), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=1
    )
    return GridMsg(
        seq=seq,
        stamp_ns=stamp_ns,
        geometry=geometry,
        origin_cell=(0, 0),
        robot_position_m=(0.0, 0.0),
        robot_yaw_rad=0.0,
        robot_velocity_mps=(0.0, 0.0),
        scan_seq=scan_seq,
        scan_stamp_ns=stamp_ns,
        num_objects=num_objects,
        occupancy=np.full((4, 4), 0.5, dtype=np.float32),
        velocity_pdf_code=np.full((9, 4, 4), PDF_CODE_PEAK, dtype=np.uint8),
        labels=np.zeros((4, 4), dtype=np.int16),
    )


def test_the_grid_header_is_read_without_building_the_grid() -> None:
    payload = encode(_grid(seq=4, stamp_ns=99, scan_seq=3, num_objects=2))
    assert read_grid_header(payload) == (4, 99, 3, 2)
    with pytest.raises(CodecError):
        read_grid_header(encode(_twist(braking=False)))
    with pytest.raises(CodecError):
        read_grid_header(b"\xc1 not msgpack")


def _twist(*, braking: bool) -> Twist:
    return Twist(
        seq=1,
        stamp_ns=10,
        frame_id="odom",
        linear_mps=(0.0, 0.5, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
        source_seq=-1 if braking else 4,
        scan_seq=6,
        braking=braking,
        reason="no_safe_velocity" if braking else "",
    )


def test_a_braking_command_is_no_answer() -> None:
    parsers = message_parsers(CommandVerifier(KEY, key_expr=KEYS.cmd_vel))
    sealer = CommandSealer(KEY, key_expr=KEYS.cmd_vel)
    assert parsers.command(0, sealer.seal(encode(_twist(braking=False)))).answers
    assert not parsers.command(0, sealer.seal(encode(_twist(braking=True)))).answers


# --- the analysis -----------------------------------------------------------------------


def _heard(arrived_ms: float, *, stamp_ms: float, scan_seq: int, **more: object) -> Heard:
    return Heard(
        arrived_ns=round(arrived_ms * 1e6),
        stamp_ns=round(stamp_ms * 1e6),
        seq=scan_seq,
        scan_seq=scan_seq,
        size_bytes=100,
        **more,
    )


def _arrivals() -> Arrivals:
    """Scans every 100 ms from t = 1000 ms; scan k answered (2 + k) ms after its stamp
    by a command, scan 3 braked for; one scan before and one after the window."""
    a = Arrivals()
    for k in range(6):
        stamp = 900.0 + 100 * k
        a.scans.append(_heard(stamp + 1, stamp_ms=stamp, scan_seq=k))
        a.grids.append(_heard(stamp + 1.5, stamp_ms=stamp + 1, scan_seq=k, num_objects=k))
        a.proposals.append(_heard(stamp + 1.8, stamp_ms=stamp + 1.7, scan_seq=k, compute_ms=0.5))
        answers = k != 3
        a.commands.append(_heard(stamp + 2 + k, stamp_ms=stamp + 2, scan_seq=k, answers=answers))
    return a


def test_latency_is_scan_stamp_to_first_answer_within_the_window() -> None:
    window = Window(measured=True, start_ns=round(1_000e6), end_ns=round(1_400e6), measured_s=0.4)
    r = analyse(RateResult(rate_hz=10.0), _arrivals(), window=window)
    # Scans 1..4 arrive inside [1000, 1400) ms; 3 was braked for.
    assert r.scans == 4
    assert r.latency_ms == pytest.approx([3.0, 4.0, 6.0])
    assert r.braking_commands == 1
    assert r.scans_without_command == 1
    assert r.scans_without_proposal == 0
    assert r.stage_ms["scan_to_grid"] == pytest.approx([1.5, 1.5, 1.5])
    assert r.hop_ms["grid"] == pytest.approx([0.5] * 4)
    assert r.planner_compute_ms == [0.5] * 4
    assert r.payload_bytes == {"scan": 100.0, "grid": 100.0, "proposal": 100.0, "cmd_vel": 100.0}
    assert r.grid_objects == 2.5  # the grids of scans 1..4
    assert r.completed


def test_a_window_that_never_started_is_not_completed() -> None:
    r = analyse(RateResult(rate_hz=10.0), _arrivals(), window=Window(problem="no command"))
    assert not r.completed
    assert r.problem == "no command"
    assert r.latency_ms == []


# --- the ratios -------------------------------------------------------------------------


def test_the_ratios_are_the_stacks_p50_over_the_floors_and_over_floor_plus_kernels() -> None:
    q = FloorRatios(stack_p50_ms=36.0, floor_p50_ms=4.0, kernels_ms=8.0)
    assert q.over_floor == 9.0
    assert q.explained_ms == 12.0
    assert q.over_floor_and_kernels == 3.0
    assert q.unexplained_ms == 24.0
    missing = FloorRatios(stack_p50_ms=36.0, floor_p50_ms=None, kernels_ms=8.0)
    assert missing.over_floor is None and missing.over_floor_and_kernels is None
    assert FloorRatios(stack_p50_ms=1.0, floor_p50_ms=0.0, kernels_ms=None).over_floor is None


def _row(case: str, median_ms: float) -> BenchRow:
    return BenchRow(
        case=case,
        size="128x128x81",
        median_ms=median_ms,
        p90_ms=median_ms,
        repeats=3,
        target_ms=None,
        reference_ms=None,
        reference_method="",
        foreign_cpu_share=None,
    )


def test_the_kernels_are_the_bof_step_and_the_pvo_window_at_the_scenarios_horizon() -> None:
    scenario = load_scenario("crossroad")
    settings = kernel_settings(scenario, num_objects=3)
    assert settings.bof_sizes_cells == (128,)
    assert settings.pvo_horizon_steps == scenario.planner.horizon_steps
    assert settings.pvo_window_half_width == 2  # 5 m/s^2 at 0.2 s and 0.1 m: 2 cells/step^2
    assert settings.pvo_num_objects == 3
    assert settings.num_beams == scenario.sensor.beams
    rows = [_row("BOF step", 4.0), _row("PVO 5x5 window, T=5", 3.0), _row("PVO 5x5 window, T=9", 9)]
    kernels = pick_kernels(rows, settings=settings, threads=1)
    assert (kernels.bof_step_ms, kernels.pvo_decision_ms, kernels.total_ms) == (4.0, 3.0, 7.0)
    assert kernels.problem == ""
    lacking = pick_kernels(rows[:1], settings=settings, threads=1)
    assert lacking.total_ms is None
    assert "PVO 5x5 window, T=5" in lacking.problem


# --- the report -------------------------------------------------------------------------


def _result(rate_hz: float, latency_ms: list[float], *, grid_hop_ms: float) -> RateResult:
    return RateResult(
        rate_hz=rate_hz,
        completed=True,
        measured_s=2.0,
        scans=len(latency_ms),
        latency_ms=latency_ms,
        hop_ms={"grid": [grid_hop_ms] * len(latency_ms)},
        payload_bytes={"scan": 1755.0, "grid": 1376745.0},
        cpu_percent={"bof_estimator": 20.0, "launcher": 5.0},
    )


def _pairs() -> list[bench_stack.RatePair]:
    return [
        bench_stack.RatePair(
            rate_hz=rate,
            stack=_result(rate, [20.0, 22.0, 24.0], grid_hop_ms=8.0),
            floor=_result(rate, [2.0, 3.0, 4.0], grid_hop_ms=1.0),
            floor_payload_bytes={"scan": 1755, "grid": 1376745, "proposal": 280, "cmd_vel": 186},
        )
        for rate in (10.0, 20.0)
    ]


def test_the_report_holds_stack_floor_kernels_and_ratios_per_rate(tmp_path: Path) -> None:
    kernels = Kernels(bof_step_ms=5.0, pvo_decision_ms=4.0, threads=1, num_objects=2)
    report = bench_stack.build_report(
        _pairs(), kernels=kernels, duration_s=2.0, load_before=(1.0,), load_after=(2.0,)
    )
    text = json.dumps(report)  # JSON through and through
    assert json.loads(text)["schema_version"] == 2
    assert report["kernels"] == kernels.to_json()
    rates = report["rates"]
    assert isinstance(rates, list) and [r["rate_hz"] for r in rates] == [10.0, 20.0]
    first = rates[0]
    assert set(first) == {"rate_hz", "stack", "floor", "against_floor"}
    assert first["floor"]["payload_bytes"]["grid"] == 1376745
    against = first["against_floor"]
    # Stack p50 22, floor p50 3, kernels 9: 22 / 3 and 22 / 12.
    assert against["stack_over_floor"] == pytest.approx(22.0 / 3.0)
    assert against["stack_over_floor_and_kernels"] == pytest.approx(22.0 / 12.0)
    assert against["unexplained_ms"] == pytest.approx(10.0)
    goals = {t["target"]: t["met"] for t in report["targets"]}
    assert goals["stack p50 / (floor p50 + kernels) at 10 Hz <= 2"] is True
    assert goals["p50 latency at 10 Hz <= 12 ms"] is False
    assert goals["grid hop p99 at 20 Hz <= 2 ms"] is False
    assert "keeps up at 20 Hz" in goals


def test_the_table_shows_both_runs_and_the_ratios() -> None:
    kernels = Kernels(bof_step_ms=5.0, pvo_decision_ms=4.0, threads=1, num_objects=2)
    table = bench_stack.format_table(_pairs(), kernels)
    assert "10Hz stack" in table and "10Hz floor" in table and "20Hz floor" in table
    assert "stack/(floor+kernels)" in table
    assert "1.83" in table  # 22 / 12
    assert "7.33" in table  # 22 / 3
    no_kernels = bench_stack.format_table(_pairs(), None)
    assert "kernels: not run" in no_kernels


@pytest.mark.parametrize(
    ("rates_hz", "duration_s", "repeats"),
    [((), 2.0, 5), ((1000.0,), 2.0, 5), ((10.0,), 0.0, 5), ((10.0,), 2.0, 0)],
)
def test_bad_arguments_are_refused_before_anything_runs(
    tmp_path: Path, rates_hz: tuple[float, ...], duration_s: float, repeats: int
) -> None:
    out = tmp_path / "bench_stack.json"

    def no_kernels(*_args: object, **_kwargs: object) -> Kernels:
        raise AssertionError("nothing may run")

    code = bench_stack.run_stack_bench(
        out=out, rates_hz=rates_hz, duration_s=duration_s, repeats=repeats, kernels_run=no_kernels
    )
    assert code == bench_stack.EXIT_BAD_INPUT
    assert not out.exists()
