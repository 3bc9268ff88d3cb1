"""The world simulator: ray casting, noise, robot dynamics, obstacle motion, outcomes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sensor_sim.geometry import (
    point_in_polygon,
    polygon_boundary_distance_m,
    ray_disc_distances_m,
    ray_segment_distances_m,
)
from services.sensor_sim.world import _ACCEL_SLACK, World, beam_angles
from shared.scenario import Scenario, load_scenario, parse_scenario, scenario_to_dict


def make(
    *,
    statics: list[dict[str, Any]] | None = None,
    movers: list[dict[str, Any]] | None = None,
    **tables: dict[str, Any],
) -> Scenario:
    """A scenario on the crossroad's settings with the given obstacles and table updates."""
    data: dict[str, Any] = scenario_to_dict(load_scenario("crossroad"))
    data["static_obstacles"] = statics or []
    data["moving_obstacles"] = movers or []
    data["sensor"].update(range_m=5.0, beams=4, range_noise_std_m=0.0)
    data["robot"].update(start_m=[0.0, 0.0], start_velocity_mps=[0.0, 0.0])
    for name, fields in tables.items():
        data[name].update(fields)
    return parse_scenario(data, source="test")


def box(center: tuple[float, float], size: tuple[float, float], yaw: float = 0.0) -> dict[str, Any]:
    return {"shape": "box", "center_m": list(center), "size_m": list(size), "yaw_rad": yaw}


def disc(name: str, start: tuple[float, float], radius: float, **motion: Any) -> dict[str, Any]:
    return {
        "name": name,
        "shape": "disc",
        "radius_m": radius,
        "start_m": list(start),
        **({"velocity_mps": [0.0, 0.0]} | motion),
    }


# Four beams: -pi/2 (down), 0 (right), pi/2 (up), pi (left).
DOWN, RIGHT, UP, LEFT = range(4)


# --- ray casting: hand cases -----------------------------------------------------------


def test_beam_straight_at_box_faces_hits_at_the_face() -> None:
    s = make(statics=[box((0.0, 2.0), (1.0, 1.0)), box((-3.0, 0.0), (2.0, 4.0))])
    scan = World(s, seed=0).scan()
    assert scan.angle_min_rad == pytest.approx(-math.pi / 2)
    assert scan.angle_increment_rad == pytest.approx(math.pi / 2)
    assert scan.ranges_m.dtype == np.float32
    assert scan.ranges_m[UP] == pytest.approx(1.5)  # face y = 1.5
    assert scan.ranges_m[LEFT] == pytest.approx(2.0)  # face x = -2
    assert scan.ranges_m[RIGHT] == np.inf
    assert scan.ranges_m[DOWN] == np.inf
    assert (scan.x_m, scan.y_m, scan.yaw_rad) == (0.0, 0.0, 0.0)
    assert scan.range_max_m == 5.0 and scan.range_min_m == 0.0


def test_beam_at_rotated_box_hits_its_corner() -> None:
    s = make(statics=[box((0.0, 2.0), (1.0, 1.0), yaw=math.pi / 4)])
    scan = World(s, seed=0).scan()
    assert scan.ranges_m[UP] == pytest.approx(2.0 - math.sqrt(0.5), abs=1e-6)


def test_beam_through_polygon_hits_the_nearest_edge() -> None:
    triangle = {"shape": "polygon", "vertices_m": [[1.0, -1.0], [3.0, 0.0], [1.0, 1.0]]}
    scan = World(make(statics=[triangle]), seed=0).scan()
    assert scan.ranges_m[RIGHT] == pytest.approx(1.0)
    assert np.isinf(scan.ranges_m[[UP, LEFT, DOWN]]).all()


def test_beam_at_disc_hits_its_near_side_and_tangent_cases() -> None:
    r = 0.5
    hit = make(movers=[disc("d", (0.0, 3.0), r)])
    assert World(hit, seed=0).scan().ranges_m[UP] == pytest.approx(2.5)
    # Offset sideways by just less / just more than the radius: grazing hit, then a miss.
    near = make(movers=[disc("d", (r - 1e-4, 3.0), r)])
    expected = 3.0 - math.sqrt(r * r - (r - 1e-4) ** 2)
    assert World(near, seed=0).scan().ranges_m[UP] == pytest.approx(expected, abs=1e-5)
    miss = make(movers=[disc("d", (r + 1e-4, 3.0), r)])
    assert World(miss, seed=0).scan().ranges_m[UP] == np.inf


def test_returns_beyond_range_are_inf() -> None:
    s = make(statics=[box((0.0, 2.0), (1.0, 1.0))], sensor={"range_m": 1.4})
    assert World(s, seed=0).scan().ranges_m[UP] == np.inf
    s = make(statics=[box((0.0, 2.0), (1.0, 1.0))], sensor={"range_m": 1.5})
    assert World(s, seed=0).scan().ranges_m[UP] == pytest.approx(1.5)


def test_an_obstacle_behind_a_box_gets_no_beam() -> None:
    sensor = {"beams": 720}
    wall = box((0.0, 2.0), (2.0, 0.4))
    hidden = disc("hidden", (0.0, 4.0), 0.5)
    alone = World(make(movers=[hidden], sensor=sensor), seed=0).scan().ranges_m
    assert np.isfinite(alone).sum() > 0  # visible without the wall...
    with_wall = World(make(statics=[wall], movers=[hidden], sensor=sensor), seed=0).scan()
    wall_only = World(make(statics=[wall], sensor=sensor), seed=0).scan()
    np.testing.assert_array_equal(with_wall.ranges_m, wall_only.ranges_m)  # ...not behind it
    # And the beams that would have hit it stop at the wall, before 2 m + the disc.
    assert (with_wall.ranges_m[np.isfinite(alone)] < 2.0).all()


def test_occlusion_scenario_hides_the_crosser_during_the_approach() -> None:
    """The shipped occluder hides the disc from the robot's start and approach.

    While the robot is below y = 1 m, wherever the disc is in range it is
    behind the wall, until it comes within 1.8 m of the robot's path (its top
    shows over the wall's end); once the robot is past the wall all is in sight.
    """
    s = load_scenario("occlusion")
    world = World(s, seed=0)
    (crosser,) = s.moving_obstacles
    occluder = world.obstacle_states()[0]
    assert occluder.vertices_m is not None
    segments = np.stack([occluder.vertices_m, np.roll(occluder.vertices_m, -1, axis=0)], axis=1)
    angles = np.linspace(-math.pi, math.pi, 3600, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    assert crosser.radius_m is not None
    for robot_y in np.arange(0.0, 1.05, 0.1):
        origin = np.array([0.0, robot_y])
        wall = ray_segment_distances_m(origin, dirs, segments_m=segments).min(axis=1)
        for x in np.arange(crosser.start_m[0], -1.8, 0.1):
            d = ray_disc_distances_m(
                origin,
                dirs,
                centers_m=np.array([[x, crosser.start_m[1]]]),
                radii_m=np.array([crosser.radius_m]),
            )[:, 0]
            assert not np.any((d < wall) & (d <= s.sensor.range_m)), (robot_y, x)
    # Once past the box's top the whole track is in sight.
    origin = np.array([0.0, 2.8])
    wall = ray_segment_distances_m(origin, dirs, segments_m=segments).min(axis=1)
    d = ray_disc_distances_m(
        origin,
        dirs,
        centers_m=np.array([[-3.5, crosser.start_m[1]]]),
        radii_m=np.array([crosser.radius_m]),
    )[:, 0]
    assert np.any((d < wall) & (d <= s.sensor.range_m))


def test_field_of_view_is_centred_on_plus_y() -> None:
    s = make(sensor={"fov_rad": math.pi, "beams": 5})
    angle_min, inc = beam_angles(s.sensor)
    assert angle_min == pytest.approx(0.0)
    assert inc == pytest.approx(math.pi / 4)
    scan = World(s, seed=0).scan()
    np.testing.assert_allclose(scan.angles_rad(), np.linspace(0.0, math.pi, 5))
    one = make(sensor={"fov_rad": 1.0, "beams": 1})
    np.testing.assert_allclose(beam_angles(one.sensor), (math.pi / 2, 0.0))
    full = make(sensor={"beams": 8})
    np.testing.assert_allclose(beam_angles(full.sensor), (-math.pi / 2, math.pi / 4))


# --- noise ---------------------------------------------------------------------------


def noisy_world(seed: int, *, std: float = 0.05) -> World:
    s = make(
        statics=[box((0.0, 0.0), (6.0, 6.0))],  # the robot sits inside: every beam hits at 3 m+
        sensor={"beams": 2000, "range_noise_std_m": std, "range_m": 10.0},
    )
    return World(s, seed=seed)


def test_range_noise_is_seeded() -> None:
    a, b, c = noisy_world(1).scan(), noisy_world(1).scan(), noisy_world(2).scan()
    np.testing.assert_array_equal(a.ranges_m, b.ranges_m)
    assert not np.array_equal(a.ranges_m, c.ranges_m)
    world = noisy_world(1)
    first, second = world.scan(), world.scan()
    assert not np.array_equal(first.ranges_m, second.ranges_m)  # fresh noise each scan


def test_range_noise_has_the_configured_spread() -> None:
    noisy = noisy_world(3, std=0.05).scan().ranges_m.astype(np.float64)
    exact = noisy_world(3, std=0.0).scan().ranges_m.astype(np.float64)
    error = noisy - exact
    assert abs(error.mean()) < 0.005
    assert error.std() == pytest.approx(0.05, rel=0.1)


def test_noisy_ranges_stay_inside_zero_and_range() -> None:
    sensor = {"beams": 3, "fov_rad": 0.01, "range_noise_std_m": 0.1, "range_m": 0.3}
    # A wall 1 cm away: about half the draws would be negative.
    near = World(make(statics=[box((0.0, 0.11), (1.0, 0.2))], sensor=sensor), seed=0)
    ranges = np.concatenate([near.scan().ranges_m for _ in range(100)])
    assert ranges.min() == 0.0 and np.isfinite(ranges).all()
    # A wall 1 cm inside the range: about half the draws would pass it.
    far = World(make(statics=[box((0.0, 0.39), (1.0, 0.2))], sensor=sensor), seed=0)
    ranges = np.concatenate([far.scan().ranges_m for _ in range(100)])
    assert ranges.max() == np.float32(0.3) and np.isfinite(ranges).all()


# --- robot dynamics -------------------------------------------------------------------


def test_command_is_clamped_to_acceleration_then_bounds() -> None:
    s = load_scenario("crossroad")  # vx in [-2.5, 2.5], vy in [0, 2.5], 5 m/s^2, tau 0.2
    world = World(s, seed=0)
    assert world.robot_velocity_mps.tolist() == [0.0, 0.5]
    world.apply_command((3.0, -3.0))
    np.testing.assert_allclose(world.robot_velocity_mps, [1.0, 0.0])  # +1 m/s; vy >= 0
    world.apply_command((0.3, 1.0))  # a second command in the step replaces the first
    np.testing.assert_allclose(world.robot_velocity_mps, [0.3, 1.0])
    world.apply_command((0.0, 1.5))  # exactly the acceleration limit: not shaved
    assert world.robot_velocity_mps[1] == pytest.approx(1.5, abs=1e-12)
    world.advance()
    np.testing.assert_allclose(world.robot_position_m, [0.0, -4.0 + 1.5 * 0.2])
    for _ in range(5):
        world.apply_command((0.0, 10.0))
        world.advance()
    np.testing.assert_allclose(world.robot_velocity_mps, [0.0, 2.5])  # capped at vmax
    assert world.step_index == 6
    assert world.time_s == pytest.approx(1.2)


def test_occlusion_robot_cannot_move_sideways() -> None:
    world = World(load_scenario("occlusion"), seed=0)
    world.apply_command((1.0, 1.0))
    np.testing.assert_allclose(world.robot_velocity_mps, [0.0, 0.5])


def test_command_must_be_two_finite_numbers() -> None:
    world = World(load_scenario("occlusion"), seed=0)
    with pytest.raises(ValueError, match="finite"):
        world.apply_command((math.nan, 0.0))
    with pytest.raises(ValueError, match="2 finite numbers"):
        world.apply_command((0.0, 0.0, 0.0))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0)), min_size=1, max_size=15))
def test_any_command_sequence_respects_bounds_and_acceleration(
    commands: list[tuple[float, float]],
) -> None:
    s = load_scenario("crossroad")
    world = World(s, seed=0)
    dv = np.array(s.robot.accel_max_mps2) * s.planner.step_s
    lo, hi = np.array(s.robot.velocity_min_mps), np.array(s.robot.velocity_max_mps)
    for command in commands:
        before_v, before_p = world.robot_velocity_mps, world.robot_position_m
        world.apply_command(command)
        v = world.robot_velocity_mps
        # The world allows _ACCEL_SLACK (relative) over accel * tau, for float rounding.
        assert np.all(np.abs(v - before_v) <= dv * (1.0 + 2 * _ACCEL_SLACK))
        assert np.all((lo <= v) & (v <= hi))
        world.advance()
        np.testing.assert_allclose(world.robot_position_m, before_p + v * s.planner.step_s)


# --- collision, clearance, goal -------------------------------------------------------------


def test_clearance_and_collision_hand_cases() -> None:
    r = 0.25
    # Face 0.5 m above the robot's centre: gap 0.25.
    world = World(make(statics=[box((0.0, 1.0), (1.0, 1.0))]), seed=0)
    assert world.clearance_m() == pytest.approx(0.5 - r)
    assert not world.collision()
    # Nearest point is a corner at (1, 1): gap sqrt(2) - r.
    world = World(make(statics=[box((1.5, 1.5), (1.0, 1.0))]), seed=0)
    assert world.clearance_m() == pytest.approx(math.sqrt(2.0) - r)
    # Disc centred 0.7 m away with radius 0.3: gap 0.15, the nearest of the two obstacles.
    world = World(
        make(statics=[box((0.0, 1.0), (1.0, 1.0))], movers=[disc("d", (0.7, 0.0), 0.3)]), seed=0
    )
    assert world.clearance_m() == pytest.approx(0.7 - 0.3 - r)
    # Overlaps: disc 0.4 m away, box face 0.1 m away, robot centre inside a box.
    assert World(make(movers=[disc("d", (0.4, 0.0), 0.3)]), seed=0).clearance_m() == (
        pytest.approx(0.4 - 0.3 - r)
    )
    assert World(make(movers=[disc("d", (0.4, 0.0), 0.3)]), seed=0).collision()
    world = World(make(statics=[box((0.0, 0.6), (1.0, 1.0))]), seed=0)
    assert world.clearance_m() == pytest.approx(0.1 - r) and world.collision()
    world = World(make(statics=[box((0.0, 0.3), (1.0, 1.0))]), seed=0)
    assert world.clearance_m() == pytest.approx(-0.2 - r) and world.collision()
    # No obstacle at all.
    assert World(make(), seed=0).clearance_m() == math.inf


def test_collision_with_a_moving_obstacle_happens_when_it_arrives() -> None:
    s = make(movers=[disc("d", (-2.0, 0.0), 0.3, velocity_mps=[1.0, 0.0])])
    world = World(s, seed=0)
    hits = []
    for _ in range(20):
        hits.append(world.collision())
        world.advance()
    # Centre distance |2.0 - t| m; they overlap while it is under 0.55 m: 1.45 < t < 2.55 s.
    assert hits == [False] * 8 + [True] * 5 + [False] * 7


def test_reached_goal_within_tolerance() -> None:
    s = make(goal={"position_m": [0.0, 0.5], "tolerance_m": 0.3})
    world = World(s, seed=0)
    assert not world.reached_goal()
    world.apply_command((0.0, 1.0))
    world.advance()  # y = 0.2: 0.3 from the goal
    assert world.reached_goal()
    assert world.robot_in_bounds()


# --- obstacle motion ------------------------------------------------------------------


def test_constant_velocity_obstacle_waits_then_moves() -> None:
    s = make(movers=[disc("d", (-2.0, 1.0), 0.3, velocity_mps=[1.5, -0.5], start_time_s=0.4)])
    world = World(s, seed=0)
    for step in range(6):
        (state,) = world.obstacle_states()
        t = step * 0.2
        moving = t >= 0.4 - 1e-12
        expected = np.array([-2.0, 1.0]) + np.array([1.5, -0.5]) * max(t - 0.4, 0.0)
        np.testing.assert_allclose(state.position_m, expected, atol=1e-12)
        np.testing.assert_allclose(state.velocity_mps, [1.5, -0.5] if moving else [0.0, 0.0])
        assert state.moving and state.shape == "disc" and state.radius_m == 0.3
        world.advance()


def test_waypoint_obstacle_follows_its_path_at_segment_speeds_and_stops() -> None:
    walker = {
        "name": "walker",
        "shape": "box",
        "size_m": [0.4, 0.2],
        "start_m": [0.0, 0.0],
        "start_time_s": 1.0,
        "waypoints_m": [[1.0, 0.0], [1.0, 2.0]],
        "speeds_mps": [1.0, 2.0],
    }
    world = World(make(movers=[walker]), seed=0)
    cases = [
        (0.5, [0.0, 0.0], [0.0, 0.0]),  # waiting
        (1.5, [0.5, 0.0], [1.0, 0.0]),  # first segment, 1 m/s
        (2.5, [1.0, 1.0], [0.0, 2.0]),  # second segment, 2 m/s
        (3.0, [1.0, 2.0], [0.0, 0.0]),  # arrived
        (9.0, [1.0, 2.0], [0.0, 0.0]),  # stays
    ]
    for t, position, velocity in cases:
        (state,) = world.obstacle_states(time_s=t)
        np.testing.assert_allclose(state.position_m, position, atol=1e-12)
        np.testing.assert_allclose(state.velocity_mps, velocity, atol=1e-12)
        assert state.shape == "box" and state.vertices_m is not None
        np.testing.assert_allclose(state.vertices_m.min(axis=0), np.subtract(position, [0.2, 0.1]))
        np.testing.assert_allclose(state.vertices_m.max(axis=0), np.add(position, [0.2, 0.1]))


def test_start_jitter_is_seeded_bounded_and_along_the_motion() -> None:
    movers = [
        disc("a", (-3.0, 1.0), 0.3, velocity_mps=[0.6, 0.8], start_jitter_m=0.2),
        disc("b", (3.0, 1.0), 0.3, velocity_mps=[-1.0, 0.0], start_jitter_m=0.0),
    ]
    s = make(movers=movers)
    offsets = {seed: World(s, seed=seed).start_offsets_m for seed in range(20)}
    assert offsets[0] == World(s, seed=0).start_offsets_m
    assert len({o[0] for o in offsets.values()}) == 20  # seeds differ
    assert all(abs(o[0]) <= 0.2 and o[1] == 0.0 for o in offsets.values())
    for seed, (a, _) in offsets.items():
        state, unjittered = World(s, seed=seed).obstacle_states()
        shift = state.position_m - np.array([-3.0, 1.0])
        np.testing.assert_allclose(shift, a * np.array([0.6, 0.8]), atol=1e-12)
        np.testing.assert_allclose(unjittered.position_m, [3.0, 1.0])


def test_path_jitter_moves_the_start_along_the_path() -> None:
    walker = disc("w", (0.0, 0.0), 0.2, waypoints_m=[[1.0, 0.0], [1.0, 1.0]], speeds_mps=[0.5, 0.5])
    del walker["velocity_mps"]
    s = make(movers=[walker | {"start_jitter_m": 0.3}])
    seen = set()
    for seed in range(12):
        world = World(s, seed=seed)
        (offset,) = world.start_offsets_m
        (state,) = world.obstacle_states()
        np.testing.assert_allclose(state.position_m, [offset, 0.0], atol=1e-12)
        # The rest of the path is unchanged: it still ends at the last waypoint.
        (end,) = world.obstacle_states(time_s=100.0)
        np.testing.assert_allclose(end.position_m, [1.0, 1.0])
        seen.add(offset > 0)
    assert seen == {True, False}


def test_static_obstacles_come_first_and_keep_still() -> None:
    s = make(
        statics=[box((0.0, 2.0), (1.0, 1.0)) | {"name": "block"}],
        movers=[disc("d", (-2.0, 0.0), 0.3, velocity_mps=[1.0, 0.0])],
    )
    world = World(s, seed=0)
    world.advance()
    block, moving = world.obstacle_states()
    assert (block.name, block.moving, block.shape) == ("block", False, "box")
    np.testing.assert_array_equal(block.velocity_mps, [0.0, 0.0])
    assert block.size_m == (1.0, 1.0)
    assert (moving.name, moving.moving) == ("d", True)


# --- kernels against per-beam / per-point references ---------------------------------------


def ref_ray_segment(o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Solve o + t d = a + u (b - a) by Cramer's rule, one beam and one segment."""
    e = b - a
    m = np.array([[d[0], -e[0]], [d[1], -e[1]]])
    det = float(np.linalg.det(m))
    if abs(det) < 1e-12:
        return math.inf
    t, u = np.linalg.solve(m, a - o)
    return float(t) if t >= 0.0 and 0.0 <= u <= 1.0 else math.inf


def ref_ray_disc(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> float:
    """Closest approach along the ray, then back off to the circle."""
    along = float(np.dot(c - o, d))
    closest = o + along * d
    miss2 = float(np.sum((c - closest) ** 2))
    if miss2 > r * r:
        return math.inf
    half = math.sqrt(r * r - miss2)
    for t in (along - half, along + half):
        if t >= 0.0:
            return t
    return math.inf


@pytest.mark.reference
def test_ray_kernels_match_per_beam_loops() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        origin = rng.uniform(-1.0, 1.0, 2)
        angles = rng.uniform(-math.pi, math.pi, 40)
        dirs = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        segments = rng.uniform(-3.0, 3.0, (7, 2, 2))
        centers = rng.uniform(-3.0, 3.0, (5, 2))
        radii = rng.uniform(0.1, 1.5, 5)
        got_s = ray_segment_distances_m(origin, dirs, segments_m=segments)
        got_d = ray_disc_distances_m(origin, dirs, centers_m=centers, radii_m=radii)
        want_s = np.array(
            [[ref_ray_segment(origin, d, s[0], s[1]) for s in segments] for d in dirs]
        )
        want_d = np.array(
            [
                [ref_ray_disc(origin, d, c, r) for c, r in zip(centers, radii, strict=True)]
                for d in dirs
            ]
        )
        assert np.isfinite(want_s).any() and np.isfinite(want_d).any()
        np.testing.assert_array_equal(np.isinf(got_s), np.isinf(want_s))
        np.testing.assert_allclose(
            got_s[np.isfinite(want_s)], want_s[np.isfinite(want_s)], rtol=1e-9
        )
        np.testing.assert_array_equal(np.isinf(got_d), np.isinf(want_d))
        np.testing.assert_allclose(
            got_d[np.isfinite(want_d)], want_d[np.isfinite(want_d)], rtol=1e-9
        )


def ref_inside(p: np.ndarray, vertices: np.ndarray) -> bool:
    """Winding number, one point."""
    winding = 0.0
    n = len(vertices)
    for i in range(n):
        a, b = vertices[i] - p, vertices[(i + 1) % n] - p
        winding += math.atan2(a[0] * b[1] - a[1] * b[0], float(np.dot(a, b)))
    return abs(winding) > math.pi


def ref_boundary_distance(p: np.ndarray, vertices: np.ndarray) -> float:
    """Sample every edge densely, one point."""
    best = math.inf
    for i in range(len(vertices)):
        a, b = vertices[i], vertices[(i + 1) % len(vertices)]
        s = np.linspace(0.0, 1.0, 4001)[:, None]
        best = min(best, float(np.min(np.hypot(*(a + s * (b - a) - p).T))))
    return best


@pytest.mark.reference
def test_polygon_kernels_match_per_point_loops() -> None:
    rng = np.random.default_rng(1)
    for _ in range(4):
        # A random star-shaped (simple, possibly non-convex) polygon.
        n = int(rng.integers(3, 9))
        theta = np.sort(rng.uniform(0.0, 2.0 * math.pi, n))
        rad = rng.uniform(0.5, 2.0, n)
        vertices = np.stack([rad * np.cos(theta), rad * np.sin(theta)], axis=1)
        points = rng.uniform(-2.5, 2.5, (60, 2))
        inside = point_in_polygon(points, vertices)
        assert inside.tolist() == [ref_inside(p, vertices) for p in points]
        dist = polygon_boundary_distance_m(points, vertices)
        want = [ref_boundary_distance(p, vertices) for p in points]
        np.testing.assert_allclose(dist, want, atol=2e-3)


# --- pauses and leaving ----------------------------------------------------------------------


def path_mover(name: str, **fields: Any) -> dict[str, Any]:
    return {"name": name, "shape": "disc", "radius_m": 0.2, "start_m": [0.0, 0.0], **fields}


def test_path_obstacle_waits_its_pause_at_each_waypoint() -> None:
    walker = path_mover(
        "w",
        waypoints_m=[[1.0, 0.0], [1.0, 2.0]],
        speeds_mps=[1.0, 2.0],
        pauses_s=[0.5, 1.0],
        start_time_s=0.2,
    )
    world = World(make(movers=[walker]), seed=0)
    cases = [
        (0.1, [0.0, 0.0], [0.0, 0.0]),  # before its start
        (0.7, [0.5, 0.0], [1.0, 0.0]),  # first segment
        (1.3, [1.0, 0.0], [0.0, 0.0]),  # arrived at 1.2 s: waits until 1.7 s
        (1.6, [1.0, 0.0], [0.0, 0.0]),
        (2.2, [1.0, 1.0], [0.0, 2.0]),  # second segment from 1.7 s, 2 m/s
        (2.8, [1.0, 2.0], [0.0, 0.0]),  # arrived at 2.7 s; stays (it does not leave)
        (50.0, [1.0, 2.0], [0.0, 0.0]),
    ]
    for t, position, velocity in cases:
        (state,) = world.obstacle_states(time_s=t)
        np.testing.assert_allclose(state.position_m, position, atol=1e-12, err_msg=str(t))
        np.testing.assert_allclose(state.velocity_mps, velocity, atol=1e-12, err_msg=str(t))


def test_jitter_ahead_starts_further_on_and_skips_the_pauses_behind_it() -> None:
    walker = path_mover(
        "w",
        waypoints_m=[[1.0, 0.0], [1.0, 3.0]],
        speeds_mps=[1.0, 1.0],
        pauses_s=[1.0, 0.0],
        start_jitter_m=1.5,
    )
    s = make(movers=[walker])
    kinds = set()
    for seed in range(40):
        world = World(s, seed=seed)
        (offset,) = world.start_offsets_m
        if offset > 1.0:  # starts past the waypoint: no pause left
            (state,) = world.obstacle_states(time_s=0.1)
            np.testing.assert_allclose(state.position_m, [1.0, offset - 1.0 + 0.1], atol=1e-12)
            kinds.add("past")
        elif offset > 0.0:  # reaches the waypoint at 1 - offset, waits 1 s there
            for t in (1.0 - offset + 0.05, 2.0 - offset - 0.05):
                (state,) = world.obstacle_states(time_s=t)
                np.testing.assert_allclose(state.position_m, [1.0, 0.0], atol=1e-12)
                np.testing.assert_allclose(state.velocity_mps, [0.0, 0.0])
            (state,) = world.obstacle_states(time_s=2.0 - offset + 0.5)
            np.testing.assert_allclose(state.position_m, [1.0, 0.5], atol=1e-12)
            kinds.add("before")
    assert kinds == {"past", "before"}


def test_leaving_path_obstacle_is_removed_after_its_last_pause() -> None:
    leaver = path_mover(
        "leaver",
        start_m=[-2.0, 2.0],
        waypoints_m=[[0.0, 2.0]],
        speeds_mps=[1.0],
        pauses_s=[0.6],
        leave_at_end=True,
    )
    stayer = disc("stayer", (3.0, 0.0), 0.3)
    s = make(statics=[box((0.0, -3.0), (1.0, 1.0))], movers=[leaver, stayer], sensor={"beams": 4})
    world = World(s, seed=0)
    # Arrives at 2.0 s, waits 0.6 s, is gone from 2.6 s on.
    names = [o.name for o in world.obstacle_states(time_s=2.4)]
    assert names == ["static_0", "leaver", "stayer"]
    assert [o.name for o in world.obstacle_states(time_s=2.6)] == ["static_0", "stayer"]
    assert [o.name for o in world.obstacle_states(time_s=99.0)] == ["static_0", "stayer"]
    for _ in range(12):  # t = 2.4 s: the beam up meets it at (0, 2) - r...
        world.advance()
    assert world.time_s == pytest.approx(2.4)
    assert world.scan().ranges_m[UP] == pytest.approx(1.8)
    assert world.clearance_m() == pytest.approx(2.0 - 0.2 - 0.25)
    world.advance()
    world.advance()  # ...and at 2.8 s it is gone: no return, no clearance.
    assert world.scan().ranges_m[UP] == np.inf
    assert world.clearance_m() == pytest.approx(2.5 - 0.25)  # the box, 2.5 m below


def test_leaving_constant_velocity_obstacle_goes_once_wholly_outside_the_bounds() -> None:
    # The crossroad's bounds: [-6, 6]^2.
    movers = [
        disc("east", (0.0, 0.0), 0.3, velocity_mps=[1.0, 0.0], leave_at_end=True),
        {
            "name": "box_north",
            "shape": "box",
            "size_m": [0.4, 0.2],
            "start_m": [0.0, 0.0],
            "velocity_mps": [0.0, 1.0],
            "leave_at_end": True,
        },
        # Out past the corner (6, 6): gone once 0.3 m from it, at t = 6 + 0.3 / sqrt(2).
        disc("corner", (0.0, 0.0), 0.3, velocity_mps=[1.0, 1.0], leave_at_end=True),
        disc("late", (5.9, 0.0), 0.3, velocity_mps=[1.0, 0.0], start_time_s=2.0, leave_at_end=True),
        disc("still", (5.9, 0.0), 0.3, velocity_mps=[0.0, 0.0], leave_at_end=True),
        disc("stays", (0.0, 0.0), 0.3, velocity_mps=[-1.0, 0.0]),
    ]
    world = World(make(movers=movers), seed=0)

    def present(t: float) -> set[str]:
        return {o.name for o in world.obstacle_states(time_s=t)}

    assert present(0.0) == {"east", "box_north", "corner", "late", "still", "stays"}
    assert {"east", "box_north", "corner"} <= present(6.09)
    assert "box_north" not in present(6.11)  # its top edge leaves at y = 6.1
    assert "corner" in present(6.2) and "corner" not in present(6.22)
    assert "east" in present(6.29) and "east" not in present(6.31)
    assert "late" in present(2.39) and "late" not in present(2.41)  # waits, then goes
    assert {"still", "stays"} <= present(1000.0)


# --- the speed limit -----------------------------------------------------------------------


def limited(**robot: Any) -> World:
    fields = {
        "velocity_min_mps": [-2.0, -2.0],
        "velocity_max_mps": [2.0, 2.0],
        "accel_max_mps2": [5.0, 5.0],
        "speed_max_mps": 1.5,
    } | robot
    return World(make(robot=fields), seed=0)


def test_speed_limit_scales_the_command_down_in_its_direction() -> None:
    world = limited()
    world.apply_command((5.0, 5.0))  # per axis: +1 m/s from rest; norm 1.41 is allowed
    np.testing.assert_allclose(world.robot_velocity_mps, [1.0, 1.0])
    world.advance()
    world.apply_command((2.0, 1.0))  # per axis (2.0, 1.0): norm 2.24, scaled to 1.5
    v = world.robot_velocity_mps
    assert math.hypot(*v) == pytest.approx(1.5)
    np.testing.assert_allclose(v / math.hypot(*v), np.array([2.0, 1.0]) / math.sqrt(5.0))


def test_speed_limit_pulls_back_towards_the_step_start_where_scaling_leaves_the_bounds() -> None:
    # vy may not drop below 1.2 m/s: scaling (1.0, 1.2) down to 1.5 m/s would.
    world = limited(velocity_min_mps=[-2.0, 1.2], start_velocity_mps=[0.0, 1.2], speed_max_mps=1.5)
    world.apply_command((3.0, 1.2))
    np.testing.assert_allclose(world.robot_velocity_mps, [0.9, 1.2], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.3, 3.0),
    st.floats(-1.0, 1.0),
    st.lists(st.tuples(st.floats(-10.0, 10.0), st.floats(-10.0, 10.0)), min_size=1, max_size=12),
)
def test_any_command_sequence_respects_every_limit(
    speed_max: float, vy_min: float, commands: list[tuple[float, float]]
) -> None:
    start_vy = max(vy_min, 0.0)
    if math.hypot(0.0, start_vy) > speed_max:
        return
    world = limited(
        velocity_min_mps=[-2.0, vy_min],
        start_velocity_mps=[0.0, start_vy],
        speed_max_mps=speed_max,
    )
    s = world.scenario
    dv = np.array(s.robot.accel_max_mps2) * s.planner.step_s * (1.0 + 2 * _ACCEL_SLACK)
    lo, hi = np.array(s.robot.velocity_min_mps), np.array(s.robot.velocity_max_mps)
    for command in commands:
        before = world.robot_velocity_mps
        world.apply_command(command)
        v = world.robot_velocity_mps
        assert np.all(np.abs(v - before) <= dv + 1e-12)
        assert np.all((lo - 1e-12 <= v) & (v <= hi + 1e-12))
        assert math.hypot(*v) <= speed_max * (1.0 + 1e-12)
        world.advance()


# --- swept collision -----------------------------------------------------------------------


def test_a_fast_disc_passing_through_between_two_instants_is_a_collision() -> None:
    # 5 m/s: from 0.5 m left of the robot to 0.5 m right of it in one step, through it.
    s = make(movers=[disc("bullet", (-0.5, 0.0), 0.1, velocity_mps=[5.0, 0.0])])
    world = World(s, seed=0)
    assert world.last_step_min_clearance_m == pytest.approx(0.5 - 0.1 - 0.25)  # the start
    assert not world.collision_during_last_step()
    before = world.collision()
    world.advance()
    after = world.collision()
    assert not before and not after  # the instant checks see nothing...
    assert world.clearance_m() == pytest.approx(0.15)
    assert world.collision_during_last_step()  # ...the swept one sees it go through
    assert world.last_step_min_clearance_m == pytest.approx(-0.1 - 0.25)
    world.advance()
    assert not world.collision_during_last_step()  # and it has gone by


def test_swept_clearance_of_a_robot_passing_a_corner_is_the_closest_approach() -> None:
    # The robot moves 0.5 m along y = 0 past a box corner at (0.1, 0.4): closest 0.4 m at x = 0.1.
    s = make(statics=[box((0.6, 0.9), (1.0, 1.0))], robot={"velocity_min_mps": [-2.5, -2.5]})
    world = World(s, seed=0)
    world.apply_command((-1.0, 0.0))  # start from x = -0.2 moving +x is the same as below
    gap = world.min_clearance_over_step_m(start_m=(-0.2, 0.0), velocity_mps=(2.5, 0.0))
    assert gap == pytest.approx(0.4 - 0.25)
    # Instants at x = -0.2 and x = 0.3 are both further from the corner.
    assert math.hypot(0.3, 0.4) - 0.25 > gap and math.hypot(0.2, 0.4) - 0.25 > gap
    # A robot whose centre crosses into the box: negative, about the depth reached.
    inside = world.min_clearance_over_step_m(start_m=(0.8, 0.0), velocity_mps=(0.0, 2.5))
    assert inside == pytest.approx(-0.1 - 0.25, abs=0.005)


def ref_clearance(world: World, position: np.ndarray, t: float) -> float:
    """The robot's signed clearance at ``position`` and time ``t``, one obstacle at a time."""
    gap = math.inf
    for s in world.obstacle_states(time_s=t):
        if s.radius_m is not None:
            d = float(np.hypot(*(position - s.position_m))) - s.radius_m
        else:
            assert s.vertices_m is not None
            # The kernels, held against per-point loops above, at one point.
            point = position[None, :]
            d = float(polygon_boundary_distance_m(point, s.vertices_m)[0])
            if point_in_polygon(point, s.vertices_m)[0]:
                d = -d
        gap = min(gap, d - world.scenario.robot.radius_m)
    return gap


@pytest.mark.reference
def test_swept_clearance_matches_a_dense_sampling_of_the_step() -> None:
    rng = np.random.default_rng(3)
    u_shape = {
        "shape": "polygon",
        "vertices_m": [
            *([-1.8, -0.5], [-1.5, -0.5], [-1.5, 1.7], [1.5, 1.7]),
            *([1.5, -0.5], [1.8, -0.5], [1.8, 2.0], [-1.8, 2.0]),
        ],
    }
    seen = set()
    for trial in range(6):
        statics = [
            box(
                tuple(rng.uniform(-2.0, 2.0, 2)),
                tuple(rng.uniform(0.2, 1.5, 2)),
                rng.uniform(-1, 1),
            )
            for _ in range(2)
        ] + [u_shape]
        movers = [
            disc(
                f"d{k}",
                tuple(rng.uniform(-2.0, 2.0, 2)),
                float(rng.uniform(0.1, 0.4)),
                velocity_mps=list(rng.uniform(-4.0, 4.0, 2)),
            )
            for k in range(3)
        ]
        movers.append(
            {
                "name": "walker",
                "shape": "box",
                "size_m": list(rng.uniform(0.2, 0.8, 2)),
                "start_m": [0.0, -0.3],
                "waypoints_m": [[0.3, 0.0], [0.3, 0.6], [-0.5, 0.6]],
                "speeds_mps": [2.0, 3.0, 2.0],
                "pauses_s": [0.05, 0.0, 0.0],
                "leave_at_end": True,
            }
        )
        world = World(make(statics=statics, movers=movers), seed=trial)
        for _ in range(4):
            t0 = float(rng.choice([0.0, 0.1, 0.2, 0.3, 0.4, 0.5]))
            start = rng.uniform(-1.5, 1.5, 2)
            velocity = rng.uniform(-2.5, 2.5, 2)
            swept = world.min_clearance_over_step_m(
                time_s=t0, start_m=tuple(start), velocity_mps=tuple(velocity)
            )
            ts = np.linspace(t0, t0 + 0.2, 401)
            dense = min(ref_clearance(world, start + velocity * (t - t0), t) for t in ts)
            # Exact outside: no higher than the samples, lower by at most half a sample's
            # relative displacement (<= 9.2 m/s * 0.5 ms / 2); a depth inside is sampled
            # every 1 cm of relative motion (within 5 mm).
            radius = world.scenario.robot.radius_m
            exact = swept > -radius  # no centre entered a box or polygon
            assert swept <= dense + (1e-9 if exact else 0.005), (trial, swept, dense)
            assert swept >= dense - 0.0024 - (0.0 if exact else 0.005), (trial, swept, dense)
            seen.add("clear" if swept > 0.0 else "touching" if exact else "inside")
    assert seen == {"clear", "touching", "inside"}


def test_recorded_swept_clearance_is_never_above_either_instant() -> None:
    world = World(load_scenario("crossroad"), seed=0)
    for _ in range(60):
        before = world.clearance_m()
        world.apply_command((0.0, 2.5))
        world.advance()
        assert world.last_step_min_clearance_m <= min(before, world.clearance_m()) + 1e-12
        assert world.collision_during_last_step() == (world.last_step_min_clearance_m <= 0.0)
