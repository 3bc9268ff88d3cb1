"""``--map``: a ROS map_server map given on the command line is what the planner routes on."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.launcher.cli import main
from shared.map_server import load_map_server
from shared.scenario import load_scenario, parse_scenario, scenario_to_dict
from shared.static_map import StaticMap, static_map_from_scenario


def write_map_server(static_map: StaticMap, folder: Path) -> Path:
    """The map as map_server files: P5 PGM (row 0 at the top, black occupied) and YAML."""
    occupied = static_map.occupied  # [X, Y]
    image = np.where(occupied.T[::-1], 0, 254).astype(np.uint8)  # rows top-down
    height, width = image.shape
    (folder / "map.pgm").write_bytes(f"P5\n{width} {height}\n255\n".encode() + image.tobytes())
    q = static_map.resolution_m
    corner = (static_map.origin_m[0] - q / 2, static_map.origin_m[1] - q / 2)
    yaml = folder / "map.yaml"
    yaml.write_text(
        f"image: map.pgm\nresolution: {q}\norigin: [{corner[0]}, {corner[1]}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return yaml


def test_the_written_map_reads_back_as_the_same_map(tmp_path: Path) -> None:
    static_map = static_map_from_scenario(load_scenario("suite/gap_off_line"))
    back = load_map_server(write_map_server(static_map, tmp_path))
    np.testing.assert_array_equal(back.occupied, static_map.occupied)
    assert back.origin_m == pytest.approx(static_map.origin_m)


def test_run_routes_on_the_map_given(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The map holds the wall with its gap; the scenario the robot runs in has the
    # same wall, so the map is right. Without the wall in the map the route would
    # be the straight line into it.
    scene = load_scenario("suite/gap_off_line")
    yaml = write_map_server(static_map_from_scenario(scene), tmp_path)
    rc = main(
        ["run", "--scenario", "suite/gap_off_line", "--seed", "1", "--map", str(yaml), "--json"]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["reached_goal"], summary
    assert summary["route_length_m"] > math.dist(scene.robot.start_m, scene.goal.position_m) + 0.5

    # An empty map: the planner believes the straight line is open.
    data = scenario_to_dict(scene)
    empty = static_map_from_scenario(
        parse_scenario(data | {"static_obstacles": []}, source=str(tmp_path / "empty.toml"))
    )
    (tmp_path / "empty").mkdir()
    empty_yaml = write_map_server(empty, tmp_path / "empty")
    rc = main(
        [
            "run",
            "--scenario",
            "suite/gap_off_line",
            "--seed",
            "1",
            "--map",
            str(empty_yaml),
            "--json",
        ]
    )
    assert rc == 0
    straight = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert straight["route_length_m"] == pytest.approx(
        math.dist(scene.robot.start_m, scene.goal.position_m), abs=0.2
    )


def test_a_bad_map_is_refused_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("image: missing.pgm\nresolution: -1\n")
    rc = main(["run", "--scenario", "suite/gap_off_line", "--map", str(bad)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "map refused" in err
    assert "resolution" in err
