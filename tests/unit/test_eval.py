"""``pvonav eval``: the files it writes, the one metric function, errors as rows."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path

import pytest

from services.launcher import eval as ev
from services.launcher.cli import main
from services.launcher.closed_loop import RunResult, StepRecord
from services.launcher.eval_report import Progress
from shared.config import toml_text
from shared.scenario import Scenario, load_scenario, parse_scenario, scenario_to_dict


def _tiny(name: str, *, base: str, max_steps: int, empty: bool = False) -> dict[str, object]:
    """A shipped scenario on a small grid, with few steps (and no obstacles if ``empty``)."""
    data = scenario_to_dict(load_scenario(base))
    data["name"] = name
    data["max_steps"] = max_steps
    grid = data["grid"]
    assert isinstance(grid, dict)
    grid["size_cells"] = [32, 32]
    if empty:
        data["static_obstacles"] = []
        data["moving_obstacles"] = []
        goal = data["goal"]
        assert isinstance(goal, dict)
        goal["position_m"] = [0.0, 2.0]
    return data


@pytest.fixture
def suite(tmp_path: Path) -> Path:
    """Two scenes: an empty one the robot crosses in a few steps, a crossroad it cannot finish."""
    folder = tmp_path / "suite"
    folder.mkdir()
    scenes = {
        "empty": _tiny("empty", base="occlusion", max_steps=30, empty=True),
        "short_crossroad": _tiny("short_crossroad", base="crossroad", max_steps=4),
    }
    for name, data in scenes.items():
        (folder / f"{name}.toml").write_text(toml_text(data))
    return folder


def _table_rows(markdown: str) -> dict[str, list[str]]:
    """``"planner/input"`` -> the scene rows of its table, as lists of cells."""
    tables: dict[str, list[str]] = {}
    key = ""
    for line in markdown.splitlines():
        if line.startswith("### planner"):
            words = line.replace("`", "").replace(",", "").split()
            key = f"{words[2]}/{words[4]}"
            tables[key] = []
        elif line.startswith("| ") and not line.startswith(("| scene", "| ---")):
            tables[key].append(line)
    return tables


@pytest.mark.parametrize("jobs", [1, 2])
def test_eval_writes_table_json_and_picture_with_a_row_per_run(
    suite: Path, tmp_path: Path, jobs: int, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = ["eval", "--suite", str(suite), "--inputs", "perfect,gaussian", "--seeds", "2"]
    argv += ["--jobs", str(jobs), "--out", str(out), "--json", "--quiet"]
    assert main(argv) == 0
    stdout = capsys.readouterr().out
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["runs"] == 8
    assert summary["errors"] == 0

    document = json.loads((out / "eval.json").read_text())
    rows = document["rows"]
    assert len(rows) == 2 * 2 * 2  # scenes x inputs x seeds
    assert {(r["scene"], r["input"], r["seed"]) for r in rows} == {
        (scene, mode, seed)
        for scene in ("empty", "short_crossroad")
        for mode in ("perfect", "gaussian")
        for seed in (0, 1)
    }
    assert all(r["status"] == "ok" and r["planner"] == "pvonav" for r in rows)
    assert len(document["aggregates"]) == 4
    assert document["command"][:2] == ["pvonav", "eval"]
    assert "--seed-list" in document["command"]
    by_scene = {a["scene"]: a for a in document["aggregates"] if a["input"] == "perfect"}
    assert by_scene["empty"]["reached"] == 2
    assert by_scene["empty"]["time_ratio_median"] is not None
    assert by_scene["short_crossroad"]["reached"] == 0
    assert by_scene["short_crossroad"]["timeouts"] == 2

    markdown = (out / "eval.md").read_text()
    tables = _table_rows(markdown)
    assert set(tables) == {"pvonav/perfect", "pvonav/gaussian"}
    for lines in tables.values():
        assert len(lines) == 2
        assert lines[0].startswith("| empty | 2/2 |")
        assert lines[1].startswith("| short_crossroad | 0/2 |")
    assert "### planner `pvonav`, input `perfect`" in stdout  # the same table on stdout
    assert (out / "eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_run_that_raises_is_an_error_row_and_the_rest_still_run(
    suite: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real_run = ev._run

    def flaky(scenario: Scenario, job: ev.Job) -> RunResult:
        if job.scene == "empty" and job.seed == 1:
            raise RuntimeError("planner exploded\nsecond line")
        return real_run(scenario, job)

    monkeypatch.setattr(ev, "_run", flaky)
    out = tmp_path / "out"
    argv = ["eval", "--suite", str(suite), "--inputs", "perfect", "--seeds", "2", "--jobs", "1"]
    assert main([*argv, "--out", str(out), "--quiet"]) == 1
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert len(rows) == 4
    errors = [r for r in rows if r["status"] == "error"]
    assert len(errors) == 1
    assert errors[0]["error"] == "RuntimeError: planner exploded\nsecond line"
    assert errors[0]["metrics"] is None
    assert "| empty | 1/2 (1 failed) |" in capsys.readouterr().out


def test_a_failed_run_in_a_worker_process_is_an_error_row(suite: Path) -> None:
    good = ev.Job(
        scene="empty",
        scenario=str(suite / "empty.toml"),
        input_mode="perfect",
        seed=0,
        planner="pvonav",
    )
    bad = dataclasses.replace(good, scene="gone", scenario=str(suite / "gone.toml"))
    rows = ev.run_jobs([bad, good], workers=2)
    assert [r["scene"] for r in rows] == ["gone", "empty"]
    assert rows[0]["status"] == "error"
    assert rows[0]["error"] is not None and "gone.toml" in rows[0]["error"]
    assert rows[1]["status"] == "ok"
    assert rows[1]["metrics"] is not None and rows[1]["metrics"]["reached"]


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--inputs", "perfect,lidar"], ["--inputs", "lidar"]),
        (["--planner", "pvonav", "--planner", "dwa"], ["--planner", "dwa"]),
        (["--seed-list", "0,x"], ["--seed-list"]),
        (["--seeds", "0"], ["--seeds"]),
        (["--jobs", "0"], ["--jobs"]),
    ],
)
def test_bad_arguments_are_refused_in_one_line_with_exit_status_2(
    suite: Path, argv: list[str], words: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["eval", "--suite", str(suite), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    for word in words:
        assert word in err


def test_a_bad_scenario_in_the_suite_is_refused_with_exit_status_2(
    suite: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n')
    assert main(["eval", "--suite", str(suite), str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "bad.toml" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --- the metric function on hand-built runs ---------------------------------------


def _scenario() -> Scenario:
    """Occlusion's robot: start (0, 0), goal (0, 6), vx pinned to 0, vy <= 2.5 m/s."""
    return load_scenario("occlusion")


def _step(
    i: int,
    *,
    velocity: tuple[float, float] = (0.0, 1.0),
    command: tuple[float, float] = (0.0, 1.0),
    collision: bool = False,
    stalled: bool = False,
    braked: bool = False,
    clearance_m: float = 1.0,
) -> StepRecord:
    return StepRecord(
        step=i,
        time_s=0.2 * i,
        robot_position_m=(0.0, 0.2 * i),
        robot_velocity_mps=velocity,
        command_mps=command,
        braked=braked,
        num_safe=1,
        num_candidates=1,
        p_collision=0.0,
        t_coll_s=math.inf,
        planner_ms=1.0,
        clearance_m=clearance_m,
        collision=collision,
        obstacles=(),
        stalled=stalled,
    )


def _result(steps: list[StepRecord], **fields: object) -> RunResult:
    result = RunResult(scenario=_scenario(), input_mode="perfect", seed=0, steps=list(steps))
    for key, value in fields.items():
        setattr(result, key, value)
    return result


def test_collision_episodes_count_once_and_split_moving_from_stopped() -> None:
    still = {"velocity": (0.0, 0.0), "command": (0.0, 0.0)}
    creeping = {"velocity": (0.0, 0.04), "command": (0.03, 0.0)}  # both under 0.05 m/s
    steps = [
        _step(0),
        _step(1, collision=True),  # episode 1 starts moving ...
        _step(2, collision=True, **still),  # ... and stops in contact: one episode, moving
        _step(3),
        _step(4, collision=True, **still),  # episode 2 starts stopped ...
        _step(5, collision=True),
        _step(6, collision=True),  # ... and goes on moving: one episode, stopped
        _step(7),
        _step(8, collision=True, **creeping),  # episode 3: under 0.05 m/s is stopped
        _step(9),
        # Episode 4: standing still but commanding 0.5 m/s is moving.
        _step(10, collision=True, velocity=(0.0, 0.0), command=(0.0, 0.5)),
    ]
    m = ev.run_metrics(_result(steps, reached_goal=True, time_to_goal_s=2.4))
    assert (m["collisions_moving"], m["collisions_stopped"]) == (2, 2)
    assert m["goal_reached"] is True
    assert m["reached"] is False  # the goal, but not without a collision


def test_no_collision_and_the_goal_is_reached() -> None:
    m = ev.run_metrics(_result([_step(i) for i in range(5)], reached_goal=True, time_to_goal_s=1.0))
    assert m["reached"] is True
    assert (m["collisions_moving"], m["collisions_stopped"]) == (0, 0)
    assert m["timeout"] is False


def test_stalls_count_false_to_true_transitions() -> None:
    pattern = [True, True, False, True, False, False, True, True, True, False]
    m = ev.run_metrics(_result([_step(i, stalled=s) for i, s in enumerate(pattern)]))
    assert m["stalls"] == 3


def test_time_ratio_uses_the_route_else_the_straight_line() -> None:
    steps = [_step(i) for i in range(24)]
    # Straight line (0, 0) -> (0, 6) at 2.5 m/s takes 2.4 s; 4.8 s is twice that.
    m = ev.run_metrics(_result(steps, reached_goal=True, time_to_goal_s=4.8))
    assert m["route_length_source"] == "straight_line"
    assert m["max_speed_mps"] == pytest.approx(2.5)
    assert m["time_ratio"] == pytest.approx(2.0)
    # An 8 m route takes 3.2 s at top speed.
    m = ev.run_metrics(_result(steps, reached_goal=True, time_to_goal_s=4.8, route_length_m=8.0))
    assert m["route_length_source"] == "route"
    assert m["time_ratio"] == pytest.approx(1.5)
    assert ev.run_metrics(_result(steps))["time_ratio"] is None  # not reached: none


def test_time_ratio_top_speed_is_the_norm_of_the_axis_limits_capped_by_speed_max() -> None:
    data = scenario_to_dict(load_scenario("crossroad"))  # |v| per axis <= 2.5: norm 3.54
    scenario = parse_scenario(data, source="test")
    result = RunResult(scenario=scenario, input_mode="perfect", seed=0, reached_goal=True)
    result.time_to_goal_s = 8.5 / 2.5
    m = ev.run_metrics(result)
    assert m["max_speed_mps"] == pytest.approx(math.hypot(2.5, 2.5), abs=1e-4)
    assert m["time_ratio"] == pytest.approx(math.hypot(2.5, 2.5) / 2.5, abs=1e-3)
    capped = dataclasses.replace(
        scenario, robot=dataclasses.replace(scenario.robot, speed_max_mps=2.0)
    )
    result.scenario = capped
    assert ev.run_metrics(result)["max_speed_mps"] == pytest.approx(2.0)


def test_timeout_out_of_bounds_path_clearance_and_brakes() -> None:
    steps = [_step(i, braked=i in (2, 3, 7), clearance_m=1.0 - 0.1 * i) for i in range(10)]
    m = ev.run_metrics(_result(steps))
    assert m["timeout"] is True
    assert m["out_of_bounds"] is False
    assert m["emergency_brakes"] == 3
    assert m["min_clearance_m"] == pytest.approx(0.1)
    # Ten steps 0.2 m apart, and the last one's command (1 m/s for 0.2 s).
    assert m["path_length_m"] == pytest.approx(2.0)
    assert m["steps"] == 10
    m = ev.run_metrics(_result(steps, end_reason="out_of_bounds"))
    assert (m["timeout"], m["out_of_bounds"]) == (False, True)
    flagged = [*steps[:-1], dataclasses.replace(steps[-1], out_of_bounds=True)]
    assert ev.run_metrics(_result(flagged, end_reason="max_steps"))["out_of_bounds"] is True
    assert ev.run_metrics(_result(steps, end_reason="max_steps"))["timeout"] is True


def test_peers_without_a_route_share_their_scene_s_route() -> None:
    m = ev.run_metrics(_result([_step(0)], reached_goal=True, time_to_goal_s=4.8))
    peer = ev.Row(
        scene="s",
        scenario="s",
        input="perfect",
        seed=0,
        planner="navground-hl",
        status="ok",
        error=None,
        wall_s=0.0,
        metrics=m,
    )
    routed = ev.Row(
        **{
            **peer,
            "planner": "pvonav",
            "metrics": {**m, "route_length_m": 8.0, "route_length_source": "route"},
        }
    )
    fixed = ev.with_scene_routes([peer, routed])
    assert fixed[0]["metrics"] is not None
    assert fixed[0]["metrics"]["route_length_m"] == 8.0
    assert fixed[0]["metrics"]["time_ratio"] == pytest.approx(1.5)
    assert fixed[1] == routed


# --- progress -----------------------------------------------------------------------


@pytest.mark.parametrize(("total", "lines"), [(20, 10), (3, 3), (25, 10)])
def test_progress_without_a_terminal_prints_one_line_per_ten_percent(
    total: int, lines: int
) -> None:
    stream = io.StringIO()
    progress = Progress(total, stream=stream, bar=False, clock=lambda: 0.0)
    for _ in range(total):
        progress.advance()
    progress.close()
    printed = stream.getvalue().splitlines()
    assert len(printed) == lines
    assert printed[-1].startswith(f"pvonav eval: {total}/{total} runs (100 %)")
