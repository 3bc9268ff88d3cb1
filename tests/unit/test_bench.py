"""``pvonav bench`` on tiny grids: the table and the JSON have their structure.

Timings are never asserted (STYLE.md 17): the machine is shared and a test
of a speed is a test of the neighbours.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from services.launcher.bench import format_table, run_bench
from services.launcher.bench_pvo import SWEEP_WORST_OVER_MEDIAN_TARGET
from services.launcher.bench_rows import QUICK_SETTINGS, SPEEDUP_TARGET, BenchRow, BenchSettings

ROW_KEYS = {
    "case",
    "size",
    "median_ms",
    "p90_ms",
    "repeats",
    "target_ms",
    "met",
    "reference_ms",
    "reference_method",
    "speedup",
    "speedup_target",
    "speedup_met",
    "foreign_cpu_share",
    "extra",
}
MACHINE_KEYS = {"torch_version", "torch_threads", "cpu_count", "platform", "date"}
CASES = [
    "BOF step",
    "BOF step",
    "BOF step (reference size)",
    "PVO 3x3 window, T=2",
    "PVO full 5x5 map, T=2",
    "PVO 3x3 window, T=3",
    "PVO 3x3 window sweep, T=2",
]
TIMED_AGAINST_A_REFERENCE = CASES[:-1]  # the sweep is a sequence of cycles, no reference


@pytest.fixture
def restore_threads() -> Iterator[None]:
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, str, str]:
    threads = torch.get_num_threads()
    out = tmp_path_factory.mktemp("bench") / "nested" / "dir" / "bench.json"
    stdout, stderr = io.StringIO(), io.StringIO()
    try:
        rc = run_bench(out=out, threads=1, repeats=3, quick=True, stdout=stdout, stderr=stderr)
    finally:
        torch.set_num_threads(threads)
    return rc, out, stdout.getvalue(), stderr.getvalue()


def test_quick_run_writes_json_with_every_row_and_key(
    quick_run: tuple[int, Path, str, str],
) -> None:
    rc, out, _, _ = quick_run
    assert rc == 0
    report = json.loads(out.read_text())  # the parent directories were created
    assert report["schema_version"] == 1
    assert MACHINE_KEYS.issubset(report["machine"])
    assert report["machine"]["torch_threads"] == 1
    assert {"loadavg_before", "loadavg_after", "foreign_cpu_share"} <= set(report["load"])
    assert report["settings"]["quick"] is True
    assert report["settings"]["repeats"] == 3
    rows = report["rows"]
    assert [row["case"] for row in rows] == CASES
    for row in rows:
        assert set(row) == ROW_KEYS, row["case"]
    for row in rows[: len(TIMED_AGAINST_A_REFERENCE)]:
        assert row["repeats"] == 3
        assert 0.0 < row["median_ms"] <= row["p90_ms"]
        assert row["reference_ms"] > 0.0
        assert row["reference_method"].startswith(("measured", "extrapolated"))
        # The derived columns follow from the measured ones.
        assert math.isclose(row["speedup"], row["reference_ms"] / row["median_ms"])
        assert row["speedup_met"] == (row["speedup"] >= SPEEDUP_TARGET)
        if row["target_ms"] is None:
            assert row["met"] is None
        else:
            assert row["met"] == (row["median_ms"] <= row["target_ms"])
        share = row["foreign_cpu_share"]
        assert share is None or 0.0 <= share <= 1.0
    # Where the sizes came from, and what each row carries besides.
    assert [row["size"] for row in rows[:3]] == ["20x20x25", "24x24x25", "12x12x25"]
    assert rows[3]["size"] == "21x21x25, R=9"
    assert rows[4]["size"] == "21x21x25, R=25"
    assert rows[2]["reference_method"].startswith("measured")
    for row in rows[:3]:
        assert {"observe_median_ms", "predict_median_ms", "cluster_median_ms"} <= set(row["extra"])
    for row in rows[3:]:
        assert row["extra"]["first_call_ms"] > 0.0
    # The horizon each PVO row ran at: T, then the longer horizons, then the sweep's T.
    assert [row["extra"]["horizon_steps"] for row in rows[3:]] == [2, 2, 3, 2]
    assert rows[5]["target_ms"] is None


def test_window_sweep_row_reports_the_worst_cycle_and_no_table_builds(
    quick_run: tuple[int, Path, str, str],
) -> None:
    _, out, stdout, _ = quick_run
    sweep = json.loads(out.read_text())["rows"][-1]
    assert sweep["case"] == "PVO 3x3 window sweep, T=2"
    assert sweep["size"] == "21x21x25, 25 cycles"  # [-2, 2]^2 in steps of 1
    assert sweep["repeats"] == 25
    assert sweep["reference_ms"] is None and sweep["speedup"] is None
    assert sweep["reference_method"].startswith("not run")
    assert sweep["target_ms"] is None and sweep["met"] is None
    extra = sweep["extra"]
    assert extra["cycles"] == 25
    assert extra["table_builds"] == 0  # the start-up built every table the sweep needs
    assert extra["worst_ms"] >= sweep["p90_ms"] >= sweep["median_ms"] > 0.0
    assert math.isclose(extra["worst_over_median"], extra["worst_ms"] / sweep["median_ms"])
    assert extra["worst_over_median_target"] == SWEEP_WORST_OVER_MEDIAN_TARGET
    assert extra["first_call_ms"] > 0.0
    line = next(x for x in stdout.splitlines() if x.startswith("PVO 3x3 window sweep, T=2: worst"))
    assert "the median (goal <= 2x" in line
    assert line.endswith("tables built during the sweep: 0")


def test_bof_reference_is_extrapolated_per_cell(quick_run: tuple[int, Path, str, str]) -> None:
    _, out, _, _ = quick_run
    rows = json.loads(out.read_text())["rows"]
    per_cell_ms = rows[2]["reference_ms"] / (12 * 12)
    for row, cells in zip(rows[:2], (20 * 20, 24 * 24), strict=True):
        assert math.isclose(row["reference_ms"], per_cell_ms * cells)


def test_quick_run_prints_the_table_and_a_progress_line_per_case(
    quick_run: tuple[int, Path, str, str],
) -> None:
    _, out, stdout, stderr = quick_run
    lines = stdout.splitlines()
    header = lines[0].split()
    for column in ("case", "size", "median", "p90", "target", "met?", "reference", "speedup"):
        assert column in header
    assert f">={SPEEDUP_TARGET:.0f}x?" in header
    table = lines[2 : 2 + len(CASES)]
    for line, case in zip(table, CASES, strict=True):
        assert line.startswith(case)
    for i in range(1, len(CASES) + 1):
        assert f"[{i}] " in stdout  # each reference method is explained
    assert "first call" in stdout
    assert str(out) in stdout
    for case in CASES:
        assert any(
            line.startswith(f"bench: {case}") and "median" in line for line in stderr.splitlines()
        )


def test_refuses_bad_arguments_without_writing(tmp_path: Path, restore_threads: None) -> None:
    out = tmp_path / "bench.json"
    stderr = io.StringIO()
    assert run_bench(out=out, threads=0, repeats=3, quick=True, stderr=stderr) == 2
    assert run_bench(out=out, threads=1, repeats=0, quick=True, stderr=stderr) == 2
    assert not out.exists()
    assert "must be >= 1" in stderr.getvalue()


def test_row_flags_and_table_cells() -> None:
    fast = BenchRow(
        case="fast",
        size="8x8x9",
        median_ms=2.0,
        p90_ms=3.0,
        repeats=5,
        target_ms=5.0,
        reference_ms=400.0,
        reference_method="measured: by hand",
        foreign_cpu_share=None,
    )
    slow = BenchRow(
        case="slow",
        size="8x8x9",
        median_ms=10.0,
        p90_ms=12.0,
        repeats=5,
        target_ms=5.0,
        reference_ms=500.0,
        reference_method="extrapolated: by hand",
        foreign_cpu_share=0.25,
    )
    bare = BenchRow(
        case="bare",
        size="8x8x9",
        median_ms=1.0,
        p90_ms=1.0,
        repeats=1,
        target_ms=None,
        reference_ms=None,
        reference_method="not run",
        foreign_cpu_share=None,
    )
    assert (fast.met, fast.speedup, fast.speedup_met) == (True, 200.0, True)
    assert (slow.met, slow.speedup, slow.speedup_met) == (False, 50.0, False)
    assert (bare.met, bare.speedup, bare.speedup_met) == (None, None, None)
    lines = format_table([fast, slow, bare]).splitlines()
    assert lines[2].split()[-3:] == ["[1]", "200x", "yes"]
    assert lines[3].split()[-3:] == ["[2]", "50x", "NO"]
    assert lines[3].split()[5] == "NO"  # met?
    assert lines[4].split()[-3:] == ["[3]", "-", "-"]
    flagged = [line for line in lines if line.startswith("! ")]
    assert len(flagged) == 1  # only the row timed while others used the CPUs
    assert flagged[0].startswith("! slow 8x8x9: other processes used 25% of the CPUs")


def test_settings_refuse_mismatched_targets() -> None:
    with pytest.raises(ValueError, match="one target per size"):
        BenchSettings(bof_sizes_cells=(64, 128), bof_targets_ms=(5.0,))
    with pytest.raises(ValueError, match="one target \\(or None\\) per horizon"):
        BenchSettings(pvo_longer_horizons_steps=(10, 15), pvo_longer_horizons_targets_ms=(None,))
    assert len(QUICK_SETTINGS.bof_sizes_cells) == len(QUICK_SETTINGS.bof_targets_ms)
    # The targets: the full map and, at the longest horizon, the window.
    assert BenchSettings().pvo_full_map_target_ms == 20.0
    assert BenchSettings().pvo_longer_horizons_targets_ms[-1] == 10.0
