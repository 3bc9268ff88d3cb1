"""``pvonav record``'s files as the tools people use read them: mcap's reader and its decoder
plug-ins.

A few simulated steps of the crossroad (odometry, scan, oracle grid, ground
truth) and every other kind the stack publishes (proposal, route, supervisor
state, navigation status, goal, the signed ``cmd_vel``, a key of no known
type) go through :class:`Recorder` with the Foxglove view on, exactly as the
recorder process writes what it hears. The file is then read with
``mcap.reader.make_reader`` and ``iter_decoded_messages``: the Foxglove
channels with ``mcap_protobuf.decoder.DecoderFactory`` (protobuf, the SDK's
``foxglove.*`` schemas) and a JSON decoder, the pvonav channels with
:class:`PvonavDecoderFactory` (:func:`shared.messages.decode`). Every channel
must decode, and what it holds must be what was recorded.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema
from mcap.writer import Writer

from services.recorder.config import RecorderConfig
from services.recorder.schema import channel_spec, json_schema
from services.recorder.writer import Recorder
from services.sensor_sim.node import _ground_truth
from services.sensor_sim.oracle import oracle_grid
from services.sensor_sim.robot_io import odometry_message, scan_message
from services.sensor_sim.world import World
from shared.bus import Sample
from shared.clock import FakeClock
from shared.command_gate import CommandSealer
from shared.keys import Keys
from shared.messages import (
    Goal,
    GridMsg,
    MessageBase,
    NavStatus,
    Proposal,
    RouteMsg,
    SupervisorState,
    Twist,
    decode,
    encode,
)
from shared.recording import (
    PVONAV_ENCODINGS,
    PvonavDecoderFactory,
    command_payload,
    iter_recording,
)
from shared.scenario import load_scenario
from shared.viz import foxglove_available

KEYS = Keys(prefix="fox", robot="r3")
SEALER = CommandSealer(b"k" * 32, key_expr=KEYS.cmd_vel)  # the supervisor's PVC2 seal
STEPS = 3
GOAL_M = (4.0, 9.0)
needs_sdk = pytest.mark.skipif(
    not foxglove_available(), reason="foxglove-sdk not installed: install pvonav[viz]"
)


class JsonDecoderFactory(DecoderFactory):
    """JSON channels (``message_encoding`` json, a JSON Schema): mcap has no plug-in for these."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Any:
        if message_encoding == "json" and schema is not None and schema.encoding == "jsonschema":
            return json.loads
        return None


def _stamp(clock: FakeClock) -> int:
    return clock.wall_ns()


def _proposal(k: int, stamp_ns: int) -> Proposal:
    return Proposal(
        seq=k,
        stamp_ns=stamp_ns,
        velocity_mps=(0.0, 0.5),
        braking=False,
        t_coll_s=1.5,
        p_collision=0.01,
        num_safe=5,
        num_candidates=9,
        compute_ms=2.0,
        grid_seq=k,
        scan_seq=k,
        scan_stamp_ns=stamp_ns,
    )


def _step_samples(world: World, k: int, *, stamp_ns: int, done: bool) -> list[Sample]:
    """What the stack publishes in one simulated step, in the simulator's order."""
    scenario = world.scenario
    position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
    scan = scan_message(world.scan(), seq=k, stamp_ns=stamp_ns, scan_time_s=0.2)
    grid = GridMsg.from_grid(
        oracle_grid(
            world,
            geometry=scenario.geometry,
            robot_position_m=position,
            mode="perfect",
            sigma_cells_per_step=1.0,
            robot_radius_m=scenario.robot.radius_m,
        ),
        seq=k,
        stamp_ns=stamp_ns,
        robot_position_m=position,
        robot_yaw_rad=0.0,
        robot_velocity_mps=(0.0, 0.0),
        scan_seq=k,
        scan_stamp_ns=stamp_ns,
    )
    truth = _ground_truth(world, seq=k, stamp_ns=stamp_ns, done=done)
    state = SupervisorState(
        seq=k,
        stamp_ns=stamp_ns,
        state="waiting" if k == 0 else "running",
        reason="" if k else "no proposal yet",
        since_ns=stamp_ns,
        num_commands=k,
        num_proposals=k,
        num_rejected=0,
        num_stale=0,
        num_brakes=0,
    )
    status = NavStatus(
        seq=k,
        stamp_ns=stamp_ns,
        state="idle" if k == 0 else "moving",
        reason="no grid yet" if k == 0 else "on the route",
        goal_m=GOAL_M,
        goal_seq=0,
        remaining_m=math.inf if k == 0 else 10.0 - k,
        since_ns=stamp_ns,
    )
    twist = Twist(
        seq=k,
        stamp_ns=stamp_ns,
        frame_id="odom",
        linear_mps=(0.0, 0.5, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
        source_seq=k,
        scan_seq=k,
        braking=False,
        reason="",
    )
    messages: list[tuple[str, MessageBase]] = [
        (KEYS.odometry, odometry_message(world, seq=k, stamp_ns=stamp_ns)),
        (KEYS.scan, scan),
        (KEYS.grid, grid),
        (KEYS.ground_truth, truth),
        (KEYS.proposal, _proposal(k, stamp_ns)),
        (KEYS.supervisor_state, state),
        (KEYS.nav_status, status),
    ]
    samples = [Sample(key=key, payload=encode(m)) for key, m in messages]
    samples.append(Sample(key=KEYS.cmd_vel, payload=SEALER.seal(encode(twist))))
    return samples


def _record(path: Path, *, foxglove: bool) -> None:
    scenario = load_scenario("crossroad")
    world = World(scenario, seed=scenario.seed)
    clock = FakeClock()
    goal = Goal(
        seq=0,
        stamp_ns=clock.wall_ns(),
        frame_id="map",
        position_m=GOAL_M,
        yaw_rad=math.pi / 2,
        source="pvonav goal",
    )
    route = RouteMsg(
        seq=0,
        stamp_ns=clock.wall_ns(),
        frame_id="odom",
        points_m=np.array([[0.0, -4.0], [0.0, 0.0], list(GOAL_M)]),
        length_m=4.0 + math.hypot(*GOAL_M),
        goal_m=GOAL_M,
    )
    with (
        path.open("wb") as stream,
        Recorder(
            stream,
            keys=KEYS,
            metadata={"prefix": KEYS.prefix, "robot": KEYS.robot},
            clock=clock,
            config=RecorderConfig(foxglove=foxglove),
        ) as recorder,
    ):
        recorder.offer(Sample(key=KEYS.goal, payload=encode(goal)))
        recorder.offer(Sample(key=KEYS.route, payload=encode(route)))
        for k in range(STEPS):
            for sample in _step_samples(world, k, stamp_ns=clock.wall_ns(), done=k == STEPS - 1):
                recorder.offer(sample)
            recorder.offer(Sample(key=f"{KEYS.root}/custom/blob", payload=b"\x00\x01"))
            world.apply_command((0.0, 0.5))
            world.advance()
            clock.advance_s(0.2)
    stats = recorder.stats()
    assert stats.dropped == 0 and stats.unconverted == 0
    assert (stats.foxglove_messages > 0) == foxglove


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not foxglove_available():
        pytest.skip("foxglove-sdk not installed: install pvonav[viz]")
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    _record(path, foxglove=True)
    return path


def _decoded(path: Path) -> dict[str, list[tuple[Any, Any]]]:
    """Every message of every channel, decoded: topic -> [(schema, decoded)]."""
    protobuf = pytest.importorskip(
        "mcap_protobuf.decoder", reason="mcap-protobuf-support: pip install pvonav[dev]"
    )
    out: dict[str, list[tuple[Any, Any]]] = {}
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
        assert summary is not None
        # A key of no known type is raw bytes without a schema: nothing to decode it with.
        topics = [c.topic for c in summary.channels.values() if c.schema_id != 0]
        stream.seek(0)
        reader = make_reader(
            stream,
            decoder_factories=[
                protobuf.DecoderFactory(),
                PvonavDecoderFactory(),
                JsonDecoderFactory(),
            ],
        )
        for schema, channel, _message, decoded in reader.iter_decoded_messages(
            topics=topics, log_time_order=False
        ):
            out.setdefault(channel.topic, []).append((schema, decoded))
    return out


@needs_sdk
def test_every_channel_decodes_with_the_standard_reader_and_its_plugins(recording: Path) -> None:
    from shared.viz.channels import CHANNELS

    with recording.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    channels = {c.topic: c for c in summary.channels.values()}
    by_name = {c.topic: name for name, c in CHANNELS.items()}
    recorded_views = {by_name[t] for t in channels if t.startswith("/")}
    # Everything the viewer shows but its trajectory (the pose's history) and the
    # collision map (pvonav report recomputes it).
    assert recorded_views == set(CHANNELS) - {"trajectory", "collision_map"}
    for topic, channel in channels.items():
        schema = summary.schemas.get(channel.schema_id)
        if topic.startswith("/"):
            want = CHANNELS[by_name[topic]]
            assert schema is not None
            assert (schema.name, schema.encoding, channel.message_encoding) == (
                want.schema_name,
                want.schema_encoding,
                want.message_encoding,
            )
        else:
            assert channel.message_encoding in PVONAV_ENCODINGS

    decoded = _decoded(recording)
    # Every channel with a schema decoded, every message of it.
    assert set(decoded) == {t for t, c in channels.items() if c.schema_id != 0}
    assert summary.statistics is not None
    for topic, channel in channels.items():
        if channel.schema_id != 0:
            assert len(decoded[topic]) == summary.statistics.channel_message_counts[channel.id]


@needs_sdk
def test_foxglove_messages_hold_what_was_recorded(recording: Path) -> None:
    decoded = _decoded(recording)

    def first(topic: str) -> Any:
        return decoded[topic][0][1]

    grid = first("/pvonav/grid")
    assert grid.frame_id == "odom" and grid.column_count == 128
    assert len(grid.data) == 128 * 128 * grid.cell_stride
    scan = first("/pvonav/scan")
    assert scan.frame_id == "odom" and len(scan.ranges) == 360
    pose = first("/pvonav/pose")
    odometry = first(KEYS.odometry)
    assert (pose.pose.position.x, pose.pose.position.y) == odometry.position_m[:2]
    tf = first("/pvonav/tf")
    assert (tf.parent_frame_id, tf.child_frame_id) == ("odom", odometry.child_frame_id)
    route = first("/pvonav/route")
    assert [(p.position.x, p.position.y) for p in route.poses][-1] == GOAL_M
    (velocity_field,) = first("/pvonav/velocity_field").entities
    assert velocity_field.id == "velocity_field"

    # The goal: the Goal message's marker (disc and heading), not drawn again for the
    # navigation status that follows the same goal.
    goals = [m for _, m in decoded["/pvonav/goal"]]
    assert len(goals) == 1
    (entity,) = goals[0].entities
    assert entity.id == "goal" and entity.frame_id == "odom"
    assert (entity.cylinders[0].pose.position.x, entity.cylinders[0].pose.position.y) == GOAL_M
    assert len(entity.arrows) == 1

    # A log line per change of state: waiting -> running, idle -> moving.
    lines = [m.message for _, m in decoded["/pvonav/log"]]
    assert len(lines) == 4
    assert any(t.startswith("supervisor running") for t in lines)
    assert any(t.startswith("nav idle") and "no grid yet" in t for t in lines)
    assert any(t.startswith("nav moving") for t in lines)

    statuses = [m for _, m in decoded["/pvonav/nav_status"]]
    assert [s["state"] for s in statuses] == ["idle", "moving", "moving"]
    assert statuses[0]["remaining_m"] is None  # +inf: JSON null
    assert statuses[1]["goal_m"] == list(GOAL_M)
    proposal = first("/pvonav/proposal")
    assert proposal["t_coll_s"] == 1.5 and proposal["velocity_mps"] == [0.0, 0.5]
    assert first("/pvonav/supervisor_state")["state"] == "waiting"


@needs_sdk
def test_pvonav_channels_decode_to_the_stack_s_messages(recording: Path) -> None:
    decoded = _decoded(recording)
    assert [m.step for _, m in decoded[KEYS.ground_truth]] == list(range(STEPS))
    assert decoded[KEYS.ground_truth][-1][1].done
    assert [m.seq for _, m in decoded[KEYS.cmd_vel]] == list(range(STEPS))  # seal cut off
    assert isinstance(decoded[KEYS.goal][0][1], Goal)
    assert decoded[KEYS.goal][0][1].yaw_rad == pytest.approx(math.pi / 2)
    assert [m.state for _, m in decoded[KEYS.nav_status]] == ["idle", "moving", "moving"]
    assert {type(m).__name__ for _, m in decoded[KEYS.grid]} == {"GridMsg"}


@needs_sdk
def test_replay_and_report_read_the_pvonav_channels_only(recording: Path) -> None:
    keys = {m.key for m in iter_recording(recording)}
    assert keys and not any(k.startswith("/") for k in keys)
    assert {KEYS.goal, KEYS.nav_status, KEYS.grid, KEYS.cmd_vel} <= keys


def test_without_the_view_the_file_holds_the_pvonav_channels_only(tmp_path: Path) -> None:
    path = tmp_path / "plain.mcap"
    _record(path, foxglove=False)
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    encodings = {c.message_encoding for c in summary.channels.values()}
    assert encodings <= PVONAV_ENCODINGS


@needs_sdk
def test_an_undecodable_message_is_recorded_but_left_out_of_the_view(tmp_path: Path) -> None:
    with (
        (tmp_path / "bad.mcap").open("wb") as stream,
        Recorder(stream, keys=KEYS, metadata={}, config=RecorderConfig(foxglove=True)) as recorder,
    ):
        recorder.offer(Sample(key=KEYS.grid, payload=b"not a grid"))
    stats = recorder.stats()
    assert (stats.messages, stats.unconverted, stats.foxglove_messages) == (1, 1, 0)
    assert [m.payload for m in iter_recording(tmp_path / "bad.mcap")] == [b"not a grid"]


def test_a_file_recorded_before_pvc2_still_decodes(tmp_path: Path) -> None:
    """cmd_vel as files held it before PVC2: a bare 32-byte tag, ``payload_prefix_bytes = 32``."""
    twists = [
        Twist(
            seq=k, stamp_ns=1_700_000_000_000_000_000 + k, frame_id="odom",
            linear_mps=(0.0, 0.5, 0.0), angular_radps=(0.0, 0.0, 0.0), source_seq=k,
            scan_seq=k, braking=False, reason="",
        )
        for k in range(STEPS)
    ]  # fmt: skip
    path = tmp_path / "old.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="pvonav before PVC2")
        schema_id = writer.register_schema(
            name="Twist", encoding="jsonschema", data=json.dumps(json_schema(Twist)).encode()
        )
        channel_id = writer.register_channel(
            topic=KEYS.cmd_vel,
            message_encoding="pvonav.hmac-sha256+msgpack",
            schema_id=schema_id,
            metadata={"payload_prefix_bytes": "32", "payload_prefix": "hmac-sha256 tag"},
        )
        for k, twist in enumerate(twists):
            tag = bytes([k]) * 32
            writer.add_message(
                channel_id=channel_id, log_time=k, publish_time=k, data=tag + encode(twist)
            )
        writer.finish()
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[PvonavDecoderFactory()])
        decoded = [m for _s, _c, _m, m in reader.iter_decoded_messages(log_time_order=False)]
    assert decoded == twists
    # And by the channel's metadata, as a reader that has it reads them.
    with path.open("rb") as stream:
        reader = make_reader(stream)
        got = [
            decode(
                Twist,
                command_payload(
                    message.data, prefix_bytes=int(channel.metadata["payload_prefix_bytes"])
                ),
            )
            for _schema, channel, message in reader.iter_messages(log_time_order=False)
        ]
    assert got == twists


def test_goal_and_nav_status_are_recorded_with_their_schemas() -> None:
    goal = channel_spec(KEYS, KEYS.goal)
    status = channel_spec(KEYS, KEYS.nav_status)
    assert (goal.schema_name, status.schema_name) == ("Goal", "NavStatus")
    yaw = json.loads(goal.schema_data)["properties"]["yaw_rad"]
    assert yaw["oneOf"][0] == {"type": "null"}
    assert yaw["oneOf"][1]["type"] == "number"
    assert yaw["oneOf"][1]["minimum"] == pytest.approx(-math.pi)
    remaining = json_schema(NavStatus)["properties"]["remaining_m"]
    assert remaining["minimum"] == 0.0 and "+inf" in remaining["description"]


def test_the_view_needs_the_sdk(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from services.recorder import foxglove_view

    monkeypatch.setattr(foxglove_view, "foxglove_available", lambda: False)
    with (
        (tmp_path / "x.mcap").open("wb") as stream,
        pytest.raises(ValueError, match=r"pvonav\[viz\]"),
    ):
        Recorder(stream, keys=KEYS, metadata={}, config=RecorderConfig(foxglove=True))


def test_record_without_the_sdk_says_so_and_records_the_pvonav_channels(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from services.recorder import foxglove_view, node

    parser = argparse.ArgumentParser()
    node.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["record", "out.mcap"])
    assert (args.new_run, args.no_foxglove) == ("split", False)
    assert parser.parse_args(["record", "o.mcap", "--new-run", "stop"]).new_run == "stop"
    assert node._foxglove_wanted(parser.parse_args(["record", "o", "--no-foxglove"])) is False
    monkeypatch.setattr(foxglove_view, "foxglove_available", lambda: False)
    assert node._foxglove_wanted(args) is False
    assert "install pvonav[viz] for the Foxglove topics" in capsys.readouterr().err
