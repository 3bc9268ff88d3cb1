"""The navground peers of ``pvonav eval``: the same World, limits and RunResult as the loop."""

from __future__ import annotations

import math

import pytest

from services.launcher import eval as ev
from services.launcher import peers
from services.launcher.cli import main
from services.launcher.peers import max_speed_mps, run_navground, static_segments_m
from shared.scenario import Scenario, load_scenario, parse_scenario, scenario_to_dict


def _empty_scene() -> Scenario:
    """Occlusion's robot (vx pinned to 0, vy <= 2.5 m/s) with nothing around it."""
    data = scenario_to_dict(load_scenario("occlusion"))
    data["static_obstacles"] = []
    data["moving_obstacles"] = []
    data["max_steps"] = 40
    return parse_scenario(data, source="empty")


def test_static_obstacles_become_their_outlines() -> None:
    crossroad = load_scenario("crossroad")
    segments = static_segments_m(crossroad)
    assert len(segments) == 4 * len(crossroad.static_obstacles)
    # Each box's outline is closed: every segment ends where the next begins.
    for box in range(len(crossroad.static_obstacles)):
        sides = segments[4 * box : 4 * box + 4]
        for (_, end), (start, _) in zip(sides, sides[1:] + sides[:1], strict=True):
            assert end == start


def test_top_speed_is_the_norm_of_the_axis_limits() -> None:
    assert max_speed_mps(load_scenario("occlusion")) == pytest.approx(2.5)
    assert max_speed_mps(load_scenario("crossroad")) == pytest.approx(math.hypot(2.5, 2.5))


@pytest.mark.parametrize("behavior", ["HL", "ORCA"])
def test_a_navground_peer_reaches_the_goal_of_an_empty_scene(behavior: str) -> None:
    pytest.importorskip("navground", reason="the navground peers need pip install 'pvonav[eval]'")
    scenario = _empty_scene()
    result = run_navground(scenario, behavior=behavior, seed=0)
    assert result.reached_goal
    assert result.time_to_goal_s is not None
    assert not any(s.collision for s in result.steps)
    # The world's per-axis bounds hold whatever navground asks: vx is pinned to 0 here.
    assert all(s.robot_velocity_mps[0] == 0.0 for s in result.steps)
    # From rest at 2.5 m/s^2 up to 2.5 m/s, the 5.7 m to the goal's disc take at least 2.8 s,
    # a time ratio of 1.16 against the straight 6 m at top speed.
    m = ev.run_metrics(result)
    assert m["reached"]
    assert m["time_ratio"] is not None and 1.1 <= m["time_ratio"] < 1.5


def test_a_navground_job_is_a_row_like_the_closed_loop_s() -> None:
    pytest.importorskip("navground", reason="the navground peers need pip install 'pvonav[eval]'")
    job = ev.Job(
        scene="crossroad",
        scenario="crossroad",
        input_mode="perfect",
        seed=1,
        planner="navground-hl",
    )
    row = ev.run_job(job)
    assert row["status"] == "ok", row["error"]
    assert row["metrics"] is not None
    assert row["metrics"]["steps"] > 0


def test_without_navground_the_eval_says_how_to_install_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def missing(name: str) -> object:
        raise ImportError(f"No module named {name!r}")

    monkeypatch.setattr(peers.importlib, "import_module", missing)
    assert main(["eval", "--suite", "crossroad", "--planner", "navground-orca"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "pip install 'pvonav[eval]'" in err
