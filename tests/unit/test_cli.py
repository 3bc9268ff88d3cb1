"""The command line as a user types it: exit codes, the --json line, the files written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from services.launcher.cli import main
from services.launcher.figure4 import compute_figure4

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_scenarios"
SUMMARY_KEYS = {
    "scenario",
    "input",
    "seed",
    "reached_goal",
    "collisions",
    "steps",
    "time_to_goal_s",
    "path_length_m",
    "min_clearance_m",
    "emergency_brakes",
    "max_speed_mps",
    "planner_ms_median",
}


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("missing_field.toml", ["robot.radius_m", "missing"]),
        ("wrong_type.toml", ["must be"]),
        ("out_of_range.toml", ["must be"]),
        ("unknown_key.toml", ["unknown"]),
    ],
)
def test_bad_scenario_is_refused_with_exit_status_2(
    name: str, words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    path = BAD / name
    assert main(["run", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert name in err
    for word in words:
        assert word in err


def test_run_prints_the_summary_as_the_last_json_line_and_writes_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["run", "--scenario", "occlusion", "--seed", "3", "--json", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary) >= SUMMARY_KEYS
    assert summary["scenario"] == "occlusion"
    assert summary["seed"] == 3
    assert summary["reached_goal"] is True
    trajectory = json.loads((out / "trajectory.json").read_text())
    assert len(trajectory["steps"]) == summary["steps"]
    assert trajectory["steps"][0]["obstacles"][0]["name"] == "crosser"
    assert (out / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_overrides_are_validated(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--scenario", "crossroad", "--sensor-range-m", "-1"]) == 2
    assert "sensor" in capsys.readouterr().err


def test_figure4_properties() -> None:
    figure = compute_figure4()
    c = (figure.side - 1) // 2
    p2, p4, p5 = figure.maps[2], figure.maps[4], figure.maps[5]
    # Standing still, unseen obstacles could come: P_{0:5} > P_{0:2} > 0.
    assert p5[c, c] > p2[c, c] > 0.0
    # Grows with T everywhere, and with speed along each axis.
    assert np.all(p4 >= p2 - 1e-6) and np.all(p5 >= p4 - 1e-6)
    for t_map in (p2, p4, p5):
        for ray in (t_map[c, c:], t_map[c:, c], t_map[c, c::-1], t_map[c::-1, c]):
            assert np.all(np.diff(ray) >= -1e-6), ray
        assert t_map[c + 10, c] > t_map[c, c]
    # All space seen free: standing still is safe.
    seen = compute_figure4(seen_radius_cells=200.0)
    assert seen.maps[5][c, c] < 1e-3


def test_figure4_writes_pictures_and_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["figure4", "--out", str(tmp_path)]) == 0
    numbers = json.loads((tmp_path / "figure4.json").read_text())
    assert set(numbers["maps"]) == {"2", "4", "5"}
    assert np.array(numbers["maps"]["5"]["p_collision"]).shape == (21, 21)
    assert (tmp_path / "figure4.png").stat().st_size > 0
    assert "T=5" in capsys.readouterr().out


def test_help_explains_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    for command in ("run", "figure4", "bench", "up"):
        with pytest.raises(SystemExit) as exit_info:
            main([command, "--help"])
        assert exit_info.value.code == 0
        assert "--" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_scripts_exist_and_are_executable() -> None:
    root = Path(__file__).resolve().parents[2]
    for script in ("scripts/bootstrap", "scripts/check", "scripts/pvonav", ".ci/run"):
        assert (root / script).stat().st_mode & 0o111, script
