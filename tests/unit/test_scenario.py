"""Scenario loading: the shipped files, every kind of refusal, overrides."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.sensor_sim.geometry import point_in_polygon, polygon_boundary_distance_m
from services.sensor_sim.world import World
from shared.scenario import (
    SCENARIO_DIR,
    BoxObstacle,
    PolygonObstacle,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_to_dict,
    suite_scenarios,
    with_overrides,
)

BAD_DIR = Path(__file__).resolve().parents[1] / "data" / "bad_scenarios"


def base() -> dict[str, Any]:
    """A valid scenario table to break, one field at a time."""
    return scenario_to_dict(load_scenario("crossroad"))


def problems_of(data: dict[str, Any]) -> list[str]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, source="test.toml")
    assert str(info.value) == "\n".join(info.value.problems)
    return list(info.value.problems)


def set_path(data: dict[str, Any], path: str, value: object) -> None:
    """Set ``a.b[1].c`` in a nested table; ``value`` ``DELETE`` removes the key."""
    *parents, last = path.split(".")
    node: Any = data
    for part in parents:
        name, _, index = part.partition("[")
        node = node[name]
        if index:
            node = node[int(index[:-1])]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value


DELETE = object()


# --- shipped files -------------------------------------------------------------


@pytest.mark.parametrize("name", ["occlusion", "crossroad"])
def test_shipped_scenarios_load_by_name_and_by_path(name: str) -> None:
    by_name = load_scenario(name)
    by_path = load_scenario(SCENARIO_DIR / f"{name}.toml")
    assert by_name == by_path
    assert by_name.name == name
    assert by_name.source == str(SCENARIO_DIR / f"{name}.toml")
    assert by_name.max_steps >= 200
    assert by_name.grid.size_cells == (128, 128)
    assert by_name.geometry.cell_size_m == 0.1
    assert by_name.geometry.step_s == 0.2
    assert by_name.geometry.max_velocity_cells_per_step == 4
    assert by_name.planner.horizon_steps == 5
    assert by_name.planner.p_safe == 0.1
    assert all(0.05 <= m.start_jitter_m <= 0.15 for m in by_name.moving_obstacles)
    world = by_name.world
    for m in by_name.moving_obstacles:
        assert world.contains(m.start_m)


def test_occlusion_matches_the_paper_in_cells_and_steps() -> None:
    s = load_scenario("occlusion")
    limits = s.velocity_limits_cells_per_step()
    assert limits.min_cells_per_step == (0, 0)
    assert limits.max_cells_per_step == (0, 5)
    assert limits.accel_cells_per_step2 == (1, 1)
    assert s.robot.start_velocity_mps == (0.0, 0.0)
    (crosser,) = s.moving_obstacles
    assert crosser.velocity_mps is not None
    assert s.geometry.mps_to_cells_per_step(crosser.velocity_mps[0]) == pytest.approx(3.0)
    assert crosser.velocity_mps[1] == 0.0
    assert crosser.start_m[0] < -4.0
    assert crosser.start_m[1] == pytest.approx(3.0)
    (occluder,) = s.static_obstacles
    assert isinstance(occluder, BoxObstacle)
    xs = [v[0] for v in occluder.vertices_m()]
    assert max(xs) < -s.robot.radius_m  # left of the robot's path, not on it


def test_crossroad_matches_the_paper_in_cells_and_steps() -> None:
    s = load_scenario("crossroad")
    limits = s.velocity_limits_cells_per_step()
    assert limits.min_cells_per_step == (-5, 0)
    assert limits.max_cells_per_step == (5, 5)
    assert limits.accel_cells_per_step2 == (2, 2)
    assert s.geometry.mps_to_cells_per_step(s.robot.start_velocity_mps[1]) == pytest.approx(1.0)
    assert s.geometry.m_to_cells(s.sensor.range_m) == pytest.approx(20.0)
    assert len(s.static_obstacles) == 4
    left, right = s.moving_obstacles
    assert left.velocity_mps is not None and right.velocity_mps is not None
    assert s.geometry.mps_to_cells_per_step(left.velocity_mps[0]) == pytest.approx(2.0)
    assert s.geometry.mps_to_cells_per_step(right.velocity_mps[0]) == pytest.approx(-2.0)
    assert left.start_m[0] < 0.0 < right.start_m[0]
    assert s.robot.start_m == (0.0, -4.0)
    assert s.goal.position_m == (0.0, 4.5)


def test_round_trip_through_dict() -> None:
    for name in ("occlusion", "crossroad", *suite_scenarios()):
        s = load_scenario(name)
        assert parse_scenario(scenario_to_dict(s), source=s.source) == s


def test_round_trip_keeps_every_new_field() -> None:
    data = path_data(pauses_s=[0.5, 0.0], leave_at_end=True)
    data["moving_obstacles"][0]["waypoints_m"][-1] = [0.0, 9.0]  # exits past the bounds
    data["robot"].update(speed_max_mps=2.0)
    data["planner"].update(
        control_rule="paper", stall_timeout_s=3.0, lookahead_m=1.5, route_margin_m=0.0
    )
    s = parse_scenario(data, source="test.toml")
    again = scenario_to_dict(s)
    assert again["robot"]["speed_max_mps"] == 2.0  # type: ignore[index]
    assert parse_scenario(again, source="test.toml") == s
    # No limit: left out of the table (TOML's inf would be refused), restored as inf.
    plain = scenario_to_dict(load_scenario("crossroad"))
    assert "speed_max_mps" not in plain["robot"]  # type: ignore[operator]


# --- bad files -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("file", "fragments"),
    [
        ("missing_field.toml", ["robot.radius_m", "missing", "a number > 0"]),
        ("wrong_type.toml", ['robot.radius_m = "big"', "must be a number", "got a string"]),
        ("bool_not_number.toml", ["sensor.range_m = true", "must be a number", "got a boolean"]),
        ("out_of_range.toml", ["robot.radius_m = -1.0", "must be > 0"]),
        ("unknown_key.toml", ["robot.radiuss = 0.25", "unknown key", "radius_m"]),
        ("unknown_table.toml", ["lidar = {range_m = 3.0}", "unknown key", "sensor"]),
        ("bad_enum.toml", ['input = "laser"', '"perfect", "gaussian", "sensor"']),
        ("bad_length.toml", ["robot.start_m = [0.0, 0.0, 0.0]", "2 numbers", "got 3"]),
        ("start_outside_bounds.toml", ["robot.start_m = [0.0, -7.0]", "inside world.bounds_m"]),
        ("not_toml.toml", ["not valid TOML", "line 8"]),
        (
            "accel_below_one_cell.toml",
            ["robot.accel_max_mps2[0] = 2.0", "must be >= 2.5 m/s^2, one cell per step^2"],
        ),
        (
            "exit_without_leave.toml",
            ["moving_obstacles[0].waypoints_m[1] = [6.0, 2.0]", "must lie inside"],
        ),
    ],
)
def test_bad_file_is_refused_naming_file_field_value_and_range(
    file: str, fragments: list[str]
) -> None:
    path = BAD_DIR / file
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    (line,) = info.value.problems  # one defect, one line
    assert line.startswith(f"{path}: ")
    for fragment in fragments:
        assert fragment in line


def test_several_errors_are_all_reported_at_once() -> None:
    path = BAD_DIR / "several_errors.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    lines = message.splitlines()
    assert len(lines) == 6
    assert all(line.startswith(f"{path}: ") for line in lines)
    for fragment in (
        "robot.radius_m = -1.0: must be > 0",
        'input = "laser": must be one of',
        "planner.p_safe = 1.5: must be in (0, 1)",
        'planner.colour = "red": unknown key',
        "moving_obstacles[0].velocity_mps = [1.0]: must be an array of 2 numbers",
        "sensor.beams: missing; expected an integer in [1, 8192]",
    ):
        assert fragment in message


def test_missing_file_and_unknown_name_are_scenario_errors() -> None:
    with pytest.raises(ScenarioError, match=r"no such scenario file.*crossroad"):
        load_scenario("no_such_scenario")
    with pytest.raises(ScenarioError, match=r"no such scenario file.*suite/head_on_corridor"):
        load_scenario("no_such_scenario")
    with pytest.raises(ScenarioError, match=r"does_not_exist\.toml"):
        load_scenario(BAD_DIR / "does_not_exist.toml")


# --- field checks, table by table --------------------------------------------------


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        ("schema_version", 2, "schema_version = 2: must be 1"),
        ("name", "", 'name = "": must be a non-empty string'),
        ("seed", -1, "seed = -1: must be >= 0"),
        ("seed", 1.5, "seed = 1.5: must be an integer, got a float"),
        ("seed", True, "seed = true: must be an integer, got a boolean"),
        ("max_steps", 0, "max_steps = 0: must be >= 1"),
        ("world.bounds_m", [1.0, 0.0, 0.0, 5.0], "xmin < xmax"),
        ("world.bounds_m", [0.0, 0.0, 5.0], "must be an array of 4 numbers, got 3"),
        ("world.bounds_m", [0.0, 0.0, math.inf, 5.0], "world.bounds_m[2] = inf: must be finite"),
        ("world.bounds_m", "big", "must be an array of 4 numbers, got a string"),
        ("world", 3, "world = 3: must be a table, got an integer"),
        ("robot.radius_m", 0.0, "robot.radius_m = 0.0: must be > 0"),
        ("robot.radius_m", math.nan, "robot.radius_m = nan: must be finite"),
        ("robot.accel_max_mps2", [2.5, 0.0], "robot.accel_max_mps2[1] = 0.0: must be > 0"),
        ("robot.velocity_min_mps", [0.0, 3.0], "robot.velocity_min_mps[1] = 3.0: must be <="),
        ("robot.start_velocity_mps", [3.0, 0.5], "robot.start_velocity_mps[0] = 3.0: must be in"),
        ("robot.start_m", [0.0, 9.0], "robot.start_m = [0.0, 9.0]: must lie inside"),
        ("goal.position_m", [7.0, 0.0], "goal.position_m = [7.0, 0.0]: must lie inside"),
        ("goal.tolerance_m", -0.1, "goal.tolerance_m = -0.1: must be > 0"),
        ("sensor.beams", 0, "sensor.beams = 0: must be in [1, 8192]"),
        ("sensor.beams", 9000, "sensor.beams = 9000: must be in [1, 8192]"),
        ("sensor.beams", 360.0, "sensor.beams = 360.0: must be an integer, got a float"),
        ("sensor.fov_rad", 7.0, "sensor.fov_rad = 7.0: must be in (0, 6.283185307179586]"),
        ("sensor.fov_rad", 0.0, "sensor.fov_rad = 0.0: must be in (0, 6.283185307179586]"),
        ("sensor.range_m", -2.0, "sensor.range_m = -2.0: must be > 0"),
        ("sensor.range_noise_std_m", -0.01, "sensor.range_noise_std_m = -0.01: must be >= 0"),
        ("grid.size_cells", [8, 128], "grid.size_cells[0] = 8: must be in [16, 1024]"),
        ("grid.size_cells", [128, 2048], "grid.size_cells[1] = 2048: must be in [16, 1024]"),
        ("grid.size_cells", [128], "grid.size_cells = [128]: must be an array of 2 integers"),
        ("grid.cell_size_m", 0.0, "grid.cell_size_m = 0.0: must be > 0"),
        ("grid.max_velocity_cells_per_step", 0, "must be >= 1"),
        ("grid.max_velocity_cells_per_step", 64, "= 64: must be in [1, 63]"),
        ("planner.step_s", 0.0, "planner.step_s = 0.0: must be > 0"),
        ("planner.horizon_steps", 0, "planner.horizon_steps = 0: must be in [1, 20]"),
        ("planner.horizon_steps", 21, "planner.horizon_steps = 21: must be in [1, 20]"),
        ("planner.p_safe", 0.0, "planner.p_safe = 0.0: must be in (0, 1)"),
        ("planner.p_safe", 1.0, "planner.p_safe = 1.0: must be in (0, 1)"),
        ("planner.footprint_margin_m", -0.1, "planner.footprint_margin_m = -0.1: must be >= 0"),
        ("planner.control_rule", "dwa", 'control_rule = "dwa": must be one of "pvonav", "paper"'),
        ("planner.control_rule", 1, 'planner.control_rule = 1: must be one of "pvonav"'),
        ("planner.stall_timeout_s", 0.0, "planner.stall_timeout_s = 0.0: must be > 0"),
        ("planner.lookahead_m", -1.0, "planner.lookahead_m = -1.0: must be > 0"),
        ("planner.route_margin_m", -0.1, "planner.route_margin_m = -0.1: must be >= 0"),
        ("moving_obstacles[1].leave_at_end", 1, "leave_at_end = 1: must be a boolean, got an"),
        (
            "moving_obstacles[1].pauses_s",
            [1.0],
            "pauses_s = [1.0]: only allowed with waypoints_m (a path), not with velocity_mps",
        ),
        ("inputs.gaussian_sigma_cells_per_step", 0.0, "must be > 0"),
        ("static_obstacles[0].shape", "circle", '= "circle": must be one of "box", "polygon"'),
        ("static_obstacles[0].size_m", [1.0, -1.0], "static_obstacles[0].size_m[1] = -1.0"),
        ("static_obstacles[0].vertices_m", [[0.0, 0.0]], 'only allowed with shape = "polygon"'),
        ("moving_obstacles[1].velocity_mps", [1.0, "x"], 'velocity_mps[1] = "x": must be a number'),
        ("moving_obstacles[1].shape", "blob", 'moving_obstacles[1].shape = "blob"'),
        (
            "moving_obstacles[1].size_m",
            [1.0, 1.0],
            'size_m = [1.0, 1.0]: only allowed with shape = "box"',
        ),
        (
            "moving_obstacles[1].start_m",
            [9.0, 0.0],
            "moving_obstacles[1].start_m = [9.0, 0.0]: must lie inside",
        ),
        ("moving_obstacles[1].start_time_s", -1.0, "start_time_s = -1.0: must be >= 0"),
        ("moving_obstacles[1].start_jitter_m", -0.1, "start_jitter_m = -0.1: must be >= 0"),
        ("moving_obstacles[1].name", "left", 'moving_obstacles[1].name = "left": must be unique'),
        ("moving_obstacles[1].waypoints_m", [[0.0, 0.0]], "either velocity_mps or waypoints_m"),
        ("moving_obstacles", {"name": "x"}, "must be an array of tables"),
    ],
)
def test_each_bad_field_is_named_with_its_value_and_range(
    path: str, value: object, expected: str
) -> None:
    data = base()
    set_path(data, path, value)
    problems = problems_of(data)
    assert len(problems) == 1, problems
    assert problems[0].startswith("test.toml: ")
    assert expected in problems[0]


@pytest.mark.parametrize(
    "path",
    [
        "name",
        "input",
        "seed",
        "max_steps",
        "world",
        "world.bounds_m",
        "robot",
        "robot.radius_m",
        "robot.start_m",
        "goal.tolerance_m",
        "sensor.beams",
        "grid.cell_size_m",
        "planner.step_s",
        "planner.p_safe",
        "inputs",
        "moving_obstacles[0].name",
        "moving_obstacles[0].start_m",
        "moving_obstacles[0].radius_m",
        "moving_obstacles[0].velocity_mps",
        "static_obstacles[2].center_m",
    ],
)
def test_missing_required_field_is_named(path: str) -> None:
    data = base()
    set_path(data, path, DELETE)
    problems = problems_of(data)
    assert len(problems) == 1, problems
    assert f"test.toml: {path}: missing; expected " in problems[0]


@pytest.mark.parametrize(
    "table", ["", "world.", "robot.", "static_obstacles[1].", "moving_obstacles[0]."]
)
def test_unknown_keys_are_refused_at_every_level(table: str) -> None:
    data = base()
    set_path(data, f"{table}colour", "red")
    (problem,) = problems_of(data)
    assert f'{table}colour = "red": unknown key; allowed keys here: ' in problem


def test_optional_fields_take_their_defaults() -> None:
    data = base()
    for path in (
        "description",
        "static_obstacles[0].yaw_rad",
        "static_obstacles[0].name",
        "moving_obstacles[0].start_time_s",
        "moving_obstacles[0].start_jitter_m",
        "planner.footprint_margin_m",
        "planner.control_rule",
    ):
        set_path(data, path, DELETE)
    data["grid"]["cell_size_m"] = 0.2
    data["planner"]["step_s"] = 0.4  # keep the robot's bounds whole cells per step
    s = parse_scenario(data, source="test.toml")
    assert s.description == ""
    assert s.static_obstacles[0].name == "static_0"
    assert isinstance(s.static_obstacles[0], BoxObstacle)
    assert s.static_obstacles[0].yaw_rad == 0.0
    assert s.moving_obstacles[0].start_time_s == 0.0
    assert s.moving_obstacles[0].start_jitter_m == 0.0
    assert s.planner.footprint_margin_m == pytest.approx(0.1)  # half a cell
    assert s.planner.control_rule == "pvonav"
    assert s.planner.stall_timeout_s == 5.0
    assert s.planner.lookahead_m == 1.0
    assert s.planner.route_margin_m == 0.1
    assert s.robot.speed_max_mps == math.inf
    assert s.moving_obstacles[0].leave_at_end is False


def test_integers_are_accepted_for_floats() -> None:
    data = base()
    data["robot"]["radius_m"] = 1
    data["goal"]["position_m"] = [0, 4]
    s = parse_scenario(data, source="test.toml")
    assert s.robot.radius_m == 1.0 and isinstance(s.robot.radius_m, float)
    assert s.goal.position_m == (0.0, 4.0)
    assert all(isinstance(v, float) for v in s.goal.position_m)


def test_several_problems_in_several_tables_are_listed_together() -> None:
    data = base()
    data["robot"]["radius_m"] = -1.0
    data["sensor"]["beams"] = 0
    data["grid"]["bogus"] = 1
    del data["goal"]["tolerance_m"]
    data["moving_obstacles"][1]["velocity_mps"] = [1.0, True]
    problems = problems_of(data)
    assert len(problems) == 5
    joined = "\n".join(problems)
    for fragment in (
        "robot.radius_m = -1.0",
        "sensor.beams = 0",
        "grid.bogus = 1: unknown key",
        "goal.tolerance_m: missing",
        "moving_obstacles[1].velocity_mps[1] = true",
    ):
        assert fragment in joined


# --- obstacles -------------------------------------------------------------------


def polygon_data(vertices: list[list[float]]) -> dict[str, Any]:
    data = base()
    data["static_obstacles"] = [{"shape": "polygon", "vertices_m": vertices}]
    return data


def test_clockwise_polygon_is_normalised_counter_clockwise() -> None:
    clockwise = [[0.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, 0.0]]
    s = parse_scenario(polygon_data(clockwise), source="test.toml")
    (poly,) = s.static_obstacles
    assert isinstance(poly, PolygonObstacle)
    assert poly.vertices_m == ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.0, 0.0))
    ccw = parse_scenario(polygon_data([list(v) for v in poly.vertices_m]), source="t")
    assert ccw.static_obstacles[0] == poly


@pytest.mark.parametrize(
    ("vertices", "expected"),
    [
        ([[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], "must be a simple polygon"),
        ([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], "must enclose a positive area"),
        ([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]], "must not repeat a vertex"),
        ([[0.0, 0.0], [1.0, 0.0]], "at least 3"),
        ([[0.0, 0.0], [1.0, 0.0], [0.0]], "vertices_m[2] = [0.0]: must be an array of 2 numbers"),
    ],
)
def test_bad_polygons_are_refused(vertices: list[list[float]], expected: str) -> None:
    (problem,) = problems_of(polygon_data(vertices))
    assert "static_obstacles[0].vertices_m" in problem
    assert expected in problem


def path_data(**fields: object) -> dict[str, Any]:
    data = base()
    mover: dict[str, Any] = {
        "name": "walker",
        "shape": "box",
        "size_m": [0.4, 0.6],
        "start_m": [-1.0, 0.0],
        "waypoints_m": [[0.0, 0.0], [0.0, 1.0]],
        "speeds_mps": [1.0, 0.5],
    }
    mover.update(fields)
    data["moving_obstacles"] = [mover]
    return data


def test_waypoint_box_obstacle_loads() -> None:
    s = parse_scenario(path_data(), source="test.toml")
    (m,) = s.moving_obstacles
    assert m.follows_path and m.velocity_mps is None
    assert m.shape == "box" and m.size_m == (0.4, 0.6) and m.radius_m is None
    assert m.waypoints_m == ((0.0, 0.0), (0.0, 1.0))
    assert m.speeds_mps == (1.0, 0.5)
    assert m.pauses_s == (0.0, 0.0)  # no pauses_s: never waits
    assert m.leave_at_end is False


def test_pauses_and_leave_at_end_load() -> None:
    s = parse_scenario(path_data(pauses_s=[2, 0.5], leave_at_end=True), source="test.toml")
    (m,) = s.moving_obstacles
    assert m.pauses_s == (2.0, 0.5) and all(isinstance(p, float) for p in m.pauses_s)
    assert m.leave_at_end is True
    crossroad = load_scenario("crossroad")
    assert all(m.pauses_s == () and not m.leave_at_end for m in crossroad.moving_obstacles)


def test_only_a_leaving_obstacle_may_end_outside_the_bounds() -> None:
    outside = [[0.0, 0.0], [0.0, 9.0]]  # the crossroad's bounds end at y = 6
    s = parse_scenario(path_data(waypoints_m=outside, leave_at_end=True), source="t")
    assert s.moving_obstacles[0].waypoints_m[-1] == (0.0, 9.0)
    (problem,) = problems_of(path_data(waypoints_m=outside))
    assert "moving_obstacles[0].waypoints_m[1] = [0.0, 9.0]: must lie inside" in problem
    # Only the last waypoint, and never the start.
    (problem,) = problems_of(path_data(waypoints_m=[[0.0, 9.0], [0.0, 1.0]], leave_at_end=True))
    assert "moving_obstacles[0].waypoints_m[0] = [0.0, 9.0]: must lie inside" in problem
    (problem,) = problems_of(path_data(start_m=[-9.0, 0.0], leave_at_end=True))
    assert "moving_obstacles[0].start_m = [-9.0, 0.0]: must lie inside" in problem


@pytest.mark.parametrize(
    ("fields", "expected"),
    [
        ({"speeds_mps": [1.0]}, "speeds_mps = [1.0]: must hold one speed per segment (2"),
        ({"speeds_mps": [1.0, 0.0]}, "speeds_mps[1] = 0.0: must be > 0"),
        ({"waypoints_m": [[-1.0, 0.0], [0.0, 1.0]]}, "waypoints_m[0] = [-1.0, 0.0]: must differ"),
        ({"waypoints_m": [[0.0, 0.0], [0.0, 9.0]]}, "waypoints_m[1] = [0.0, 9.0]: must lie inside"),
        ({"velocity_mps": [1.0, 0.0]}, "give either velocity_mps or waypoints_m"),
        ({"radius_m": 0.3}, 'radius_m = 0.3: only allowed with shape = "disc"'),
        ({"pauses_s": [1.0]}, "pauses_s = [1.0]: must hold one pause per waypoint (2"),
        ({"pauses_s": [1.0, -0.5]}, "pauses_s[1] = -0.5: must be >= 0"),
        ({"pauses_s": 1.0}, "pauses_s = 1.0: must be an array of numbers, got a float"),
        ({"leave_at_end": "yes"}, 'leave_at_end = "yes": must be a boolean, got a string'),
    ],
)
def test_bad_paths_are_refused(fields: dict[str, object], expected: str) -> None:
    (problem,) = problems_of(path_data(**fields))
    assert "moving_obstacles[0]." in problem
    assert expected in problem


# --- velocity limits in cells per step ---------------------------------------------


def limits_for(**robot: object) -> Scenario:
    data = base()
    data["robot"].update(robot)
    return parse_scenario(data, source="test.toml")


def test_velocity_limits_are_the_integers_inside_the_bounds() -> None:
    # 1 cell/step = 0.5 m/s; 1 cell/step^2 = 2.5 m/s^2.
    s = limits_for(
        velocity_min_mps=[-1.2, -0.2],
        velocity_max_mps=[2.4, 0.2],
        accel_max_mps2=[4.9, 7.6],
        start_velocity_mps=[0.0, 0.0],
    )
    limits = s.velocity_limits_cells_per_step()
    assert limits.min_cells_per_step == (-2, 0)  # -2.4 -> -2, -0.4 -> 0: towards zero
    assert limits.max_cells_per_step == (4, 0)  # 4.8 -> 4, 0.4 -> 0
    assert limits.accel_cells_per_step2 == (1, 3)  # 1.96 -> 1, 3.04 -> 3: never rounded up
    assert limits.speed_max_cells_per_step == math.inf  # no norm limit given


def test_acceleration_below_one_cell_per_step2_is_refused_not_rounded_up() -> None:
    # 1 cell/step^2 = 2.5 m/s^2: 2.0 m/s^2 would be planned as 2.5, more than the robot can do.
    data = base()
    data["robot"]["accel_max_mps2"] = [2.0, 2.4999]
    problems = problems_of(data)
    assert len(problems) == 2, problems
    assert problems[0].startswith("test.toml: robot.accel_max_mps2[0] = 2.0: must be >= 2.5 m/s^2")
    assert "one cell per step^2" in problems[0]
    assert "grid.cell_size_m / planner.step_s^2 = 0.1 / 0.2^2" in problems[0]
    assert problems[1].startswith("test.toml: robot.accel_max_mps2[1] = 2.4999: must be >= 2.5")
    # Exactly one cell per step^2 on paper survives the float rounding of q / tau^2.
    s = limits_for(accel_max_mps2=[2.5, 2.5])
    assert s.velocity_limits_cells_per_step().accel_cells_per_step2 == (1, 1)
    # The minimum follows the grid and the step: q = 0.2 m makes it 5 m/s^2.
    data = base()
    data["grid"]["cell_size_m"] = 0.2
    data["planner"]["step_s"] = 0.4  # keep the velocity bounds whole cells per step
    data["robot"]["accel_max_mps2"] = [1.0, 1.25]
    (problem,) = problems_of(data)
    assert "robot.accel_max_mps2[0] = 1.0: must be >= 1.25 m/s^2" in problem


def test_speed_limit_is_optional_positive_and_in_cells_per_step() -> None:
    s = limits_for(speed_max_mps=1.5)
    assert s.robot.speed_max_mps == 1.5
    assert s.velocity_limits_cells_per_step().speed_max_cells_per_step == 3.0  # exactly
    assert load_scenario("crossroad").robot.speed_max_mps == math.inf
    for bad, expected in (
        (0.0, "robot.speed_max_mps = 0.0: must be > 0"),
        (-1.0, "robot.speed_max_mps = -1.0: must be > 0"),
        (math.inf, "robot.speed_max_mps = inf: must be finite"),
        ("fast", 'robot.speed_max_mps = "fast": must be a number, got a string'),
    ):
        data = base()
        data["robot"]["speed_max_mps"] = bad
        (problem,) = problems_of(data)
        assert expected in problem


def test_start_velocity_faster_than_the_speed_limit_is_refused() -> None:
    data = base()
    data["robot"].update(speed_max_mps=1.0, start_velocity_mps=[0.8, 0.8])
    (problem,) = problems_of(data)
    assert "robot.start_velocity_mps = [0.8, 0.8]: its norm" in problem
    assert "must be <= speed_max_mps = 1.0" in problem


def test_velocity_bounds_without_a_whole_cell_velocity_are_refused() -> None:
    data = base()
    # [0.1, 0.3] m/s is [0.2, 0.6] cells/step: no integer velocity inside.
    data["robot"].update(
        velocity_min_mps=[-2.5, 0.1], velocity_max_mps=[2.5, 0.3], start_velocity_mps=[0.0, 0.2]
    )
    (problem,) = problems_of(data)
    assert "robot.velocity_max_mps[1] = 0.3: the range [0.1, 0.3] m/s" in problem
    assert "must hold a whole number of cells per step (0.5 m/s)" in problem


def test_velocity_limits_exact_on_paper_survive_float_rounding() -> None:
    # 2.5 m/s * 0.2 s / 0.1 m is not exactly 5 in binary floating point.
    s = limits_for(velocity_min_mps=[-2.5, -0.5], velocity_max_mps=[2.5, 1.5])
    limits = s.velocity_limits_cells_per_step()
    assert limits.min_cells_per_step == (-5, -1)
    assert limits.max_cells_per_step == (5, 3)


# --- overrides ---------------------------------------------------------------------


def test_overrides_apply_and_keep_everything_else() -> None:
    s = load_scenario("crossroad")
    o = with_overrides(
        s, input="sensor", sensor_range_m=1.5, seed=7, control_rule="paper", horizon_steps=8
    )
    assert (o.input, o.sensor.range_m, o.seed) == ("sensor", 1.5, 7)
    assert (o.planner.control_rule, o.planner.horizon_steps) == ("paper", 8)
    assert o.source == s.source
    restored = with_overrides(
        o,
        input=s.input,
        sensor_range_m=s.sensor.range_m,
        seed=s.seed,
        control_rule=s.planner.control_rule,
        horizon_steps=s.planner.horizon_steps,
    )
    assert restored == s
    assert with_overrides(s) == s


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({"input": "lidar"}, 'input = "lidar": must be one of'),
        ({"sensor_range_m": -1.0}, "sensor.range_m = -1.0: must be > 0"),
        ({"sensor_range_m": math.inf}, "sensor.range_m = inf: must be finite"),
        ({"seed": -3}, "seed = -3: must be >= 0"),
        ({"control_rule": "dwa"}, 'planner.control_rule = "dwa": must be one of "pvonav"'),
        ({"horizon_steps": 0}, "planner.horizon_steps = 0: must be in [1, 20]"),
        ({"horizon_steps": 21}, "planner.horizon_steps = 21: must be in [1, 20]"),
        ({"horizon_steps": 2.5}, "planner.horizon_steps = 2.5: must be an integer, got a float"),
    ],
)
def test_overrides_are_validated(overrides: dict[str, Any], expected: str) -> None:
    s = load_scenario("occlusion")
    with pytest.raises(ScenarioError) as info:
        with_overrides(s, **overrides)
    (problem,) = info.value.problems
    assert problem.startswith(f"{s.source} (overrides): ")
    assert expected in problem


# --- loading by name: the suite ------------------------------------------------------


def test_suite_names_resolve_under_the_scenario_dir(tmp_path: Path, monkeypatch: Any) -> None:
    s = load_scenario("suite/head_on_corridor")
    path = SCENARIO_DIR / "suite" / "head_on_corridor.toml"
    assert s.source == str(path)
    assert s == load_scenario(path) == load_scenario(str(path))
    # A name with "/" that exists as a path (here relative, without .toml) stays a path.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "scene").write_bytes(path.read_bytes())
    assert load_scenario("mine/scene").source == "mine/scene"
    # A name that resolves nowhere names the file it looked for and the shipped ones.
    with pytest.raises(ScenarioError) as info:
        load_scenario("suite/no_such_scene")
    (problem,) = info.value.problems
    assert problem.startswith(f"{SCENARIO_DIR / 'suite' / 'no_such_scene.toml'}: no such")
    assert "suite/crowd_30" in problem


SUITE_SCENES = {
    "head_on_corridor",
    "overtaking",
    "crossing_90_slow",
    "crossing_90_fast",
    "crossing_45",
    "doorway_emerging",
    "hidden_behind_box",
    "gap_on_line",
    "gap_off_line",
    "u_dead_end",
    "corridor_2m",
    "cluttered_room",
    "crowd_8",
    "crowd_16",
    "crowd_30",
}


def test_suite_lists_every_scene_sorted() -> None:
    names = suite_scenarios()
    assert names == sorted(names)
    assert {n.removeprefix("suite/") for n in names} == SUITE_SCENES
    assert names == sorted(f"suite/{p.stem}" for p in (SCENARIO_DIR / "suite").glob("*.toml"))


@pytest.mark.parametrize("name", suite_scenarios())
def test_suite_scene_uses_the_suite_settings(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name.removeprefix("suite/")
    assert s.input == "perfect"
    assert (s.grid.size_cells, s.grid.cell_size_m, s.grid.max_velocity_cells_per_step) == (
        (128, 128),
        0.1,
        4,
    )
    assert (s.planner.step_s, s.planner.horizon_steps, s.planner.p_safe) == (0.2, 5, 0.1)
    r = s.robot
    assert r.radius_m == 0.25
    assert (r.velocity_min_mps, r.velocity_max_mps) == ((-1.5, -1.5), (1.5, 1.5))
    assert (r.speed_max_mps, r.accel_max_mps2) == (1.5, (2.5, 2.5))
    limits = s.velocity_limits_cells_per_step()
    assert limits.min_cells_per_step == (-3, -3) and limits.max_cells_per_step == (3, 3)
    assert limits.accel_cells_per_step2 == (1, 1)
    assert limits.speed_max_cells_per_step == 3.0
    assert (s.sensor.range_m, s.sensor.beams, s.sensor.fov_rad) == (4.0, 360, 2 * math.pi)
    assert s.goal.tolerance_m == 0.3
    # About 3x the straight-line time at full speed, plus 20 s.
    line_s = math.dist(r.start_m, s.goal.position_m) / r.speed_max_mps
    assert s.max_steps == math.ceil(round((3 * line_s + 20.0) / s.planner.step_s, 6))
    assert all(0.2 <= m.start_jitter_m <= 0.5 for m in s.moving_obstacles)
    assert all(m.leave_at_end for m in s.moving_obstacles)


def _static_outlines(s: Scenario) -> list[np.ndarray]:
    return [
        np.array(o.vertices_m() if isinstance(o, BoxObstacle) else o.vertices_m)
        for o in s.static_obstacles
    ]


@pytest.mark.parametrize("name", suite_scenarios())
def test_suite_scene_fits_its_bounds_and_keeps_start_and_goal_clear(name: str) -> None:
    s = load_scenario(name)
    xmin, ymin, xmax, ymax = s.world.bounds_m
    points = [s.robot.start_m, s.goal.position_m]
    for outline in _static_outlines(s):
        points += [(float(x), float(y)) for x, y in outline]
    for m in s.moving_obstacles:
        # The last waypoint of a leaving obstacle is where it exits: outside on purpose.
        points += [m.start_m, *(m.waypoints_m[:-1] if m.leave_at_end else m.waypoints_m)]
    spare = min(min(x - xmin, xmax - x, y - ymin, ymax - y) for x, y in points)
    assert spare >= 1.0 - 1e-9, f"{name}: only {spare:.2f} m inside the bounds"
    # No static obstacle on the robot's start disc, nor on its disc at the goal.
    for outline in _static_outlines(s):
        for where in (s.robot.start_m, s.goal.position_m):
            p = np.array([where])
            assert not point_in_polygon(p, outline)[0]
            gap = float(polygon_boundary_distance_m(p, outline)[0])
            assert gap > s.robot.radius_m + s.goal.tolerance_m, (name, where, gap)
    # Nor a moving one at the start, whatever the seed moves.
    for seed in range(5):
        assert World(s, seed=seed).clearance_m() > 0.1
