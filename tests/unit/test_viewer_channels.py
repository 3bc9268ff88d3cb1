"""The viewer's pure conversions: pvonav messages -> Foxglove schema messages
(:mod:`shared.viz.convert`, the viewer's collision map in :mod:`services.viewer.collision_map`).

Each Foxglove message is read back from its protobuf wire bytes
(:class:`protobuf_wire.ProtoFields`, field numbers from the Foxglove schemas), so these
tests check what a Foxglove client receives, not only what was computed.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from protobuf_wire import ProtoFields

from services.viewer import node
from services.viewer.config import ViewerOptions
from shared.geometry import GridGeometry
from shared.keys import Keys
from shared.messages import (
    GridMsg,
    LaserScan,
    Odometry,
    SupervisorState,
    quantise_velocity_pdf,
    quaternion_from_yaw,
)
from shared.viz import foxglove_available
from shared.zenoh_config import ZenohOptions

needs_sdk = pytest.mark.skipif(
    not foxglove_available(), reason="foxglove-sdk not installed: install pvonav[viz]"
)

# Foxglove schema field numbers (foxglove/*.proto).
GRID = {"timestamp": 1, "frame_id": 2, "pose": 3, "column_count": 4, "cell_size": 5}
GRID |= {"row_stride": 6, "cell_stride": 7, "fields": 8, "data": 9}
POSE_POSITION, POSE_ORIENTATION = 1, 2
FIELD_NAME, FIELD_OFFSET, FIELD_TYPE = 1, 2, 3
FLOAT32, INT16 = 7, 4


@pytest.fixture
def conv() -> ModuleType:
    if not foxglove_available():
        pytest.skip("foxglove-sdk not installed: install pvonav[viz]")
    from shared.viz import convert

    return convert


@pytest.fixture
def channels() -> ModuleType:
    if not foxglove_available():
        pytest.skip("foxglove-sdk not installed: install pvonav[viz]")
    from shared.viz import channels

    return channels


@pytest.fixture
def cmaps() -> ModuleType:
    if not foxglove_available():
        pytest.skip("foxglove-sdk not installed: install pvonav[viz]")
    from services.viewer import collision_map

    return collision_map


def _xyz(fields: Any) -> tuple[float, float, float]:
    return (fields.double(1), fields.double(2), fields.double(3))


def _yaw(pose: Any) -> float:
    q = pose.message(POSE_ORIENTATION)
    x, y, z, w = (q.double(i) for i in (1, 2, 3, 4))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _grid_msg(
    *,
    occupancy: np.ndarray,
    labels: np.ndarray,
    pdf: np.ndarray,
    origin_cell: tuple[int, int] = (10, -3),
    v: int = 1,
    num_objects: int = 2,
) -> GridMsg:
    nx, ny = occupancy.shape
    geometry = GridGeometry(
        size_cells=(nx, ny), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=v
    )
    return GridMsg(
        seq=3,
        stamp_ns=5_000_000_123,
        geometry=geometry,
        origin_cell=origin_cell,
        robot_position_m=(origin_cell[0] * 0.1, origin_cell[1] * 0.1),
        robot_yaw_rad=0.0,
        robot_velocity_mps=(0.0, 0.0),
        scan_seq=-1,
        scan_stamp_ns=0,
        num_objects=num_objects,
        occupancy=occupancy.astype(np.float32),
        velocity_pdf_code=quantise_velocity_pdf(pdf),
        labels=labels.astype(np.int16),
    )


def _uniform_pdf(geometry_bins: int, nx: int, ny: int) -> np.ndarray:
    return np.full((geometry_bins, nx, ny), 1.0 / geometry_bins, dtype=np.float32)


# --- grid ----------------------------------------------------------------------------


@needs_sdk
def test_occupancy_grid_is_row_major_over_y_with_occupancy_and_label_per_cell(
    conv: ModuleType,
) -> None:
    rng = np.random.default_rng(0)
    nx, ny = 5, 4  # not square: a transposition would show
    occupancy = rng.random((nx, ny)).astype(np.float32)
    labels = rng.integers(-1, 4, size=(nx, ny))
    msg = _grid_msg(occupancy=occupancy, labels=labels, pdf=_uniform_pdf(9, nx, ny))

    g = ProtoFields(conv.occupancy_grid(msg).encode())

    assert g.string(GRID["frame_id"]) == "odom"
    ts = g.message(GRID["timestamp"])
    assert (ts.varint(1), ts.varint(2)) == (5, 123)
    assert g.fixed32(GRID["column_count"]) == nx
    assert g.fixed32(GRID["cell_stride"]) == 6
    assert g.fixed32(GRID["row_stride"]) == 6 * nx
    fields = [
        (f.string(FIELD_NAME), f.fixed32(FIELD_OFFSET), f.varint(FIELD_TYPE))
        for f in g.messages(GRID["fields"])
    ]
    assert fields == [("occupancy", 0, FLOAT32), ("label", 4, INT16)]
    cell_size = g.message(GRID["cell_size"])
    assert (cell_size.double(1), cell_size.double(2)) == (0.1, 0.1)

    data = g.raw(GRID["data"])
    assert len(data) == nx * ny * 6
    cells = np.frombuffer(data, dtype=conv.GRID_CELL_DTYPE).reshape(ny, nx)  # [row, column]
    for ix in range(nx):
        for iy in range(ny):
            assert cells["occupancy"][iy, ix] == occupancy[ix, iy]
            assert cells["label"][iy, ix] == labels[ix, iy]

    # Foxglove puts column i, row j at corner + (i + 1/2, j + 1/2) * q: the world centre of
    # grid cell (i, j).
    corner = g.message(GRID["pose"]).message(POSE_POSITION)
    corner_x, corner_y, _ = _xyz(corner)
    for ix, iy in ((0, 0), (4, 1), (2, 3)):
        want = msg.geometry.index_to_world(np.array([ix, iy]), origin_cell=msg.origin_cell)
        assert corner_x + (ix + 0.5) * 0.1 == pytest.approx(want[0])
        assert corner_y + (iy + 0.5) * 0.1 == pytest.approx(want[1])


# --- velocity field ------------------------------------------------------------------


def _field_msg() -> tuple[GridMsg, dict[str, tuple[int, int]]]:
    """A 6 x 6 grid, V = 1, origin (0, 0): cells with known mean velocities."""
    nx = ny = 6
    geometry = GridGeometry(
        size_cells=(nx, ny), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=1
    )
    pdf = _uniform_pdf(9, nx, ny)
    occupancy = np.full((nx, ny), 0.1, dtype=np.float32)
    labels = np.zeros((nx, ny), dtype=np.int64)
    cells = {
        "east": (0, 0),  # world cell (-3, -3): odd, off a stride of 2
        "east_even": (1, 1),  # world cell (-2, -2)
        "diagonal": (3, 1),  # world cell (0, -2)
        "free": (1, 3),
        "robot": (3, 3),
        "faint": (5, 5),
    }
    east = np.zeros(9, dtype=np.float32)
    east[geometry.bin_index(1, 0)] = 1.0
    half = np.zeros(9, dtype=np.float32)
    half[geometry.bin_index(1, 0)] = half[geometry.bin_index(0, 1)] = 0.5
    for name, (ix, iy) in cells.items():
        occupancy[ix, iy] = 0.9
        pdf[:, ix, iy] = half if name == "diagonal" else east
    occupancy[cells["faint"]] = 0.4
    labels[cells["east"]] = labels[cells["east_even"]] = 1
    labels[cells["diagonal"]] = 2
    labels[cells["free"]] = -1
    labels[cells["robot"]] = 3  # K + 1 with K = 2
    return _grid_msg(occupancy=occupancy, labels=labels, pdf=pdf, origin_cell=(0, 0)), cells


@needs_sdk
def test_velocity_arrows_are_mean_velocities_of_occupied_object_cells(conv: ModuleType) -> None:
    msg, cells = _field_msg()
    arrows = conv.velocity_arrows(msg, stride_cells=1)
    shown = {tuple(i) for i in arrows.index.tolist()}
    # Free, robot and faint (P(Occ) < 0.5) cells carry no arrow; unknown space at 0.1 neither.
    assert shown == {cells["east"], cells["east_even"], cells["diagonal"]}
    by_cell = {tuple(i): v for i, v in zip(arrows.index.tolist(), arrows.velocity_mps, strict=True)}
    unit = 0.1 / 0.2  # one cell per step in m/s
    np.testing.assert_allclose(by_cell[cells["east"]], [unit, 0.0], atol=1e-6)
    np.testing.assert_allclose(by_cell[cells["diagonal"]], [0.5 * unit, 0.5 * unit], atol=1e-6)
    for index, position in zip(arrows.index, arrows.position_m, strict=True):
        want = msg.geometry.index_to_world(index, origin_cell=msg.origin_cell)
        np.testing.assert_allclose(position, want)
    assert arrows.max_speed_mps == pytest.approx(unit)

    # A stride of 2 on world cell indices keeps the even cells only.
    strided = {tuple(i) for i in conv.velocity_arrows(msg, stride_cells=2).index.tolist()}
    assert strided == {cells["east_even"], cells["diagonal"]}
    assert conv.velocity_arrows(msg, stride_cells=1, max_arrows=1).index.shape == (1, 2)


@needs_sdk
def test_velocity_scene_draws_one_arrow_per_cell_along_its_velocity(conv: ModuleType) -> None:
    msg, _cells = _field_msg()
    arrows = conv.velocity_arrows(msg, stride_cells=1)
    update = ProtoFields(conv.velocity_scene(arrows, stamp_ns=7).encode())
    (entity,) = update.messages(2)  # SceneUpdate.entities
    assert entity.string(2) == "odom"  # SceneEntity.frame_id
    assert entity.string(3) == "velocity_field"  # SceneEntity.id
    drawn = entity.messages(7)  # SceneEntity.arrows
    assert len(drawn) == arrows.index.shape[0] == 3
    for arrow, position, velocity, speed in zip(
        drawn, arrows.position_m, arrows.velocity_mps, arrows.speed_mps, strict=True
    ):
        pose = arrow.message(1)
        x, y, _z = _xyz(pose.message(POSE_POSITION))
        assert (x, y) == pytest.approx(tuple(position))
        assert _yaw(pose) == pytest.approx(math.atan2(velocity[1], velocity[0]), abs=1e-6)
        # shaft + head = one step's displacement
        assert arrow.double(2) + arrow.double(4) == pytest.approx(speed * 0.2)
        color = arrow.message(6)
        want = conv.speed_color(speed, max_speed_mps=arrows.max_speed_mps)
        assert (color.double(1), color.double(2), color.double(3)) == pytest.approx(want)


@needs_sdk
def test_speed_color_runs_blue_to_red(conv: ModuleType) -> None:
    assert conv.speed_color(0.0, max_speed_mps=2.0) == (0.0, 0.0, 1.0)
    assert conv.speed_color(1.0, max_speed_mps=2.0) == (0.5, 1.0, 0.5)
    assert conv.speed_color(5.0, max_speed_mps=2.0) == (1.0, 0.0, 0.0)  # clipped


# --- scan and trajectory -----------------------------------------------------------------


@needs_sdk
def test_laser_scan_is_placed_at_the_robot_pose_and_drops_invalid_ranges(
    conv: ModuleType,
) -> None:
    ranges = np.array([1.0, np.inf, 0.01, 2.5, 9.0], dtype=np.float32)
    scan = LaserScan(
        seq=1,
        stamp_ns=2_000_000_000,
        frame_id="base_laser",
        angle_min_rad=-1.0,
        angle_max_rad=1.0,
        angle_increment_rad=0.5,
        time_increment_s=0.0,
        scan_time_s=0.1,
        range_min_m=0.05,
        range_max_m=4.0,
        ranges_m=ranges,
        intensities=np.zeros(0, dtype=np.float32),
    )
    robot = Odometry(
        seq=1,
        stamp_ns=0,
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(1.5, -2.0, 0.0),
        orientation_xyzw=quaternion_from_yaw(0.3),
        linear_mps=(0.0, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )
    f = ProtoFields(conv.laser_scan(scan, robot=robot).encode())
    assert f.string(2) == "odom"
    pose = f.message(3)
    assert _xyz(pose.message(POSE_POSITION))[:2] == (1.5, -2.0)
    assert _yaw(pose) == pytest.approx(0.3)
    assert (f.double(4), f.double(5)) == (-1.0, 1.0)
    got = f.packed_doubles(6)
    np.testing.assert_array_equal(got, [1.0, np.nan, np.nan, 2.5, np.nan])


@needs_sdk
def test_trajectory_holds_every_pose_in_order(conv: ModuleType) -> None:
    path = np.array([[0.0, -4.0], [0.1, -3.9], [0.3, -3.5]])
    yaws = np.array([0.0, 0.1, 0.2])
    f = ProtoFields(conv.trajectory(path, yaws_rad=yaws, stamp_ns=1).encode())
    assert f.string(2) == "odom"
    poses = f.messages(3)
    assert [_xyz(p.message(POSE_POSITION))[:2] for p in poses] == [tuple(p) for p in path]
    assert [_yaw(p) for p in poses] == pytest.approx(list(yaws))


# --- collision map ---------------------------------------------------------------------


@needs_sdk
def test_velocity_window_of_the_crossroad_is_the_robots_whole_box(cmaps: ModuleType) -> None:
    from shared.scenario import load_scenario

    window = cmaps.velocity_window(load_scenario("crossroad"))
    assert window.min_cells_per_step == (-5, 0)
    assert window.max_cells_per_step == (5, 5)
    assert window.shape == (11, 6)
    assert window.horizon_steps == 5
    assert window.robot_radius_cells == pytest.approx(3.0)  # (0.25 + 0.05) m / 0.1 m
    v = window.velocities()
    assert v.shape == (66, 2)
    assert v[:3].tolist() == [[-5, 0], [-4, 0], [-3, 0]]  # vx fastest: one row per vy
    assert v[11].tolist() == [-5, 1]


@needs_sdk
def test_collision_map_matches_the_pvo_velocity_by_velocity(cmaps: ModuleType) -> None:
    import torch

    from services.pvo_planner.pvo import collision_probability

    nx = ny = 21
    occupancy = np.zeros((nx, ny), dtype=np.float32)
    labels = np.full((nx, ny), -1, dtype=np.int64)
    labels[10, 10] = 2  # the robot (K + 1)
    occupancy[10:12, 14:16] = 0.95  # an object ahead (+y), at rest
    labels[10:12, 14:16] = 1
    v = 2
    pdf = np.full(((2 * v + 1) ** 2, nx, ny), 1e-6, dtype=np.float32)
    geometry = GridGeometry(
        size_cells=(nx, ny), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=v
    )
    pdf[geometry.bin_index(0, 0)] = 1.0
    msg = _grid_msg(
        occupancy=occupancy, labels=labels, pdf=pdf, origin_cell=(0, 0), v=v, num_objects=1
    )
    window = cmaps.VelocityWindow(
        min_cells_per_step=(-2, -1),
        max_cells_per_step=(2, 2),
        horizon_steps=3,
        robot_radius_cells=1.0,
    )
    cmap = cmaps.collision_map(msg, window=window)
    assert cmap.p_collision.shape == (4, 5)  # rows vy -1..2, columns vx -2..2

    grid = msg.to_grid()
    for i, vx in enumerate(range(-2, 3)):
        for j, vy in enumerate(range(-1, 3)):
            want = collision_probability(
                grid.occupancy,
                grid.velocity_pdf,
                grid.labels,
                num_objects=1,
                geometry=geometry,
                robot_velocities=torch.tensor([[vx, vy]]),
                horizon_steps=3,
                robot_radius_cells=1.0,
            )[0, -1]
            assert cmap.p_collision[j, i] == pytest.approx(float(want), abs=1e-6)
    # Straight at the object is dangerous, away from it is not.
    assert cmap.p_collision[3, 2] > 0.5  # (0, 2)
    assert cmap.p_collision[0, 2] < 0.01  # (0, -1)

    g = ProtoFields(cmaps.collision_map_grid(cmap).encode())
    assert g.string(GRID["frame_id"]) == "pvo_velocity"
    assert g.fixed32(GRID["column_count"]) == 5
    assert g.fixed32(GRID["row_stride"]) == 20
    unit = 0.5  # m/s per cell/step
    corner_x, corner_y, _ = _xyz(g.message(GRID["pose"]).message(POSE_POSITION))
    assert (corner_x, corner_y) == pytest.approx((-2.5 * unit, -1.5 * unit))
    data = np.frombuffer(g.raw(GRID["data"]), dtype="<f4").reshape(4, 5)
    np.testing.assert_array_equal(data, cmap.p_collision)


@needs_sdk
def test_velocity_window_refuses_an_empty_box(cmaps: ModuleType) -> None:
    with pytest.raises(ValueError, match="min"):
        cmaps.VelocityWindow(
            min_cells_per_step=(1, 0),
            max_cells_per_step=(0, 0),
            horizon_steps=1,
            robot_radius_cells=1.0,
        )


# --- JSON and the wire reader ----------------------------------------------------------


@needs_sdk
def test_supervisor_state_json_matches_its_schema(channels: ModuleType) -> None:
    state = SupervisorState(
        seq=4,
        stamp_ns=9,
        state="braking",
        reason="stale proposal",
        since_ns=8,
        num_commands=10,
        num_proposals=9,
        num_rejected=0,
        num_stale=1,
        num_brakes=1,
    )
    body = json.loads(json.dumps(channels.message_json(state)))
    assert body["state"] == "braking"
    assert body["reason"] == "stale proposal"
    assert body["num_stale"] == 1
    schema = channels.json_schema_of(SupervisorState)
    props = schema["properties"]
    assert set(props) == set(body)
    assert props["state"] == {"type": "string"}
    assert props["num_commands"] == {"type": "integer"}


def test_proto_fields_refuses_truncated_bytes() -> None:
    with pytest.raises(ValueError, match=r"truncated|past the end"):
        ProtoFields(b"\x4a\x10abc")  # field 9, 16 bytes announced, 3 there


# --- the command without the SDK, and its options ---------------------------------------


def test_view_without_foxglove_sdk_exits_2_and_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(node, "foxglove_available", lambda: False)
    parser = argparse.ArgumentParser()
    node.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["view", "--connect", "tcp/127.0.0.1:7447"])
    assert node.cmd(args) == 2
    assert "install pvonav[viz]" in capsys.readouterr().err
    assert node.main(["--port", "0"]) == 2


def test_viewer_options_refuse_bad_values(tmp_path: Path) -> None:
    base: dict[str, Any] = {"keys": Keys(), "zenoh": ZenohOptions(mode="client")}
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"")
    with pytest.raises(ValueError, match="exists"):
        ViewerOptions(**base, record_path=existing)
    with pytest.raises(ValueError, match="--port"):
        ViewerOptions(**base, port=70000)
    with pytest.raises(ValueError, match="--collision-map-hz"):
        ViewerOptions(**base, collision_map_hz=0.0)
    with pytest.raises(ValueError, match="--arrow-stride-cells"):
        ViewerOptions(**base, arrow_stride_cells=0)


@needs_sdk
def test_viewer_exits_1_when_its_websocket_port_is_taken(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import socket

    from shared.bus import InMemoryBus

    with socket.socket() as taken, InMemoryBus() as bus:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        options = ViewerOptions(
            keys=Keys(), zenoh=ZenohOptions(mode="client"), port=taken.getsockname()[1]
        )
        assert node.run_viewer(options, bus=bus) == 1
    assert "cannot serve the view" in caplog.text
