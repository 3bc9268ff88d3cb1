"""The viewer's and the recorder's one conversion (:class:`~shared.viz.channels.Scene`):
the robot's pose, the navigation status, the goal marker and the log lines, and the viewer
sending the goal again for clients that connect later.

Foxglove messages are read back from their protobuf wire bytes
(:class:`protobuf_wire.ProtoFields`; field numbers from
``foxglove/*.proto``).
"""

from __future__ import annotations

import json
import math
from types import ModuleType
from typing import Any

import pytest
from protobuf_wire import ProtoFields

from services.viewer import node
from services.viewer.config import ViewerOptions
from shared.bus import InMemoryBus
from shared.clock import NS_PER_S, FakeClock
from shared.keys import Keys
from shared.messages import (
    Goal,
    LaserScan,
    NavStatus,
    Odometry,
    SupervisorState,
    encode,
    quaternion_from_yaw,
)
from shared.service import Counters
from shared.viz import foxglove_available
from shared.zenoh_config import ZenohOptions

# foxglove/Log.proto, SceneUpdate.proto, SceneEntity.proto, PoseInFrame.proto, FrameTransform.proto
LOG_LEVEL, LOG_MESSAGE, LOG_NAME = 2, 3, 4
WARNING, ERROR, INFO = 3, 4, 2
UPDATE_ENTITIES, ENTITY_FRAME, ENTITY_ID, ENTITY_ARROWS, ENTITY_CYLINDERS = 2, 2, 3, 7, 10
POSE_IN_FRAME_FRAME, POSE_IN_FRAME_POSE = 2, 3
TF_PARENT, TF_CHILD, TF_TRANSLATION = 2, 3, 4


@pytest.fixture
def conv() -> ModuleType:
    if not foxglove_available():
        pytest.skip("foxglove-sdk not installed: install pvonav[viz]")
    from shared.viz import channels

    return channels


def _odometry(x: float, y: float, *, yaw: float = 0.5, seq: int = 0) -> Odometry:
    return Odometry(
        seq=seq,
        stamp_ns=2_000_000_000 + seq,
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(x, y, 0.0),
        orientation_xyzw=quaternion_from_yaw(yaw),
        linear_mps=(0.0, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )


def _status(state: str, *, goal: tuple[float, float] = (3.0, 4.0), seq: int = 0) -> NavStatus:
    return NavStatus(
        seq=seq,
        stamp_ns=5_000_000_000 + seq,
        state=state,  # type: ignore[arg-type]
        reason=f"{state} now",
        goal_m=goal,
        goal_seq=-1,
        remaining_m=math.inf if state == "idle" else 2.5,
        since_ns=1,
    )


def _supervisor(state: str) -> SupervisorState:
    return SupervisorState(
        seq=0,
        stamp_ns=7,
        state=state,  # type: ignore[arg-type]
        reason="why",
        since_ns=1,
        num_commands=0,
        num_proposals=0,
        num_rejected=0,
        num_stale=0,
        num_brakes=0,
    )


def _goal(*, yaw: float | None) -> Goal:
    return Goal(
        seq=3, stamp_ns=9, frame_id="map", position_m=(1.0, -2.0), yaw_rad=yaw, source="test"
    )


def _by_channel(outs: list[Any]) -> dict[str, Any]:
    return {out.channel: out for out in outs}


def test_odometry_is_the_pose_and_the_transform_to_base_link(conv: ModuleType) -> None:
    scene = conv.Scene()
    outs = _by_channel(scene.convert(_odometry(1.5, -0.5)))
    assert set(outs) == {"pose", "tf"}
    pose = ProtoFields(outs["pose"].payload())
    assert pose.string(POSE_IN_FRAME_FRAME) == "odom"
    position = pose.message(POSE_IN_FRAME_POSE).message(1)
    assert (position.double(1), position.double(2)) == (1.5, -0.5)
    tf = ProtoFields(outs["tf"].payload())
    assert (tf.string(TF_PARENT), tf.string(TF_CHILD)) == ("odom", "base_link")
    assert tf.message(TF_TRANSLATION).double(1) == 1.5


def test_the_path_grows_by_a_centimetre_and_goes_out_when_it_grew(conv: ModuleType) -> None:
    scene = conv.Scene()
    assert scene.trajectory(stamp_ns=1) == []
    scene.convert(_odometry(0.0, 0.0))
    scene.convert(_odometry(0.001, 0.0))  # under a centimetre: the same pose
    scene.convert(_odometry(0.5, 0.0))
    (out,) = scene.trajectory(stamp_ns=1)
    assert len(ProtoFields(out.payload()).messages(3)) == 2
    assert scene.trajectory(stamp_ns=2) == []  # nothing new


def test_a_scan_needs_a_pose_first(conv: ModuleType) -> None:
    import numpy as np

    scene = conv.Scene()
    scan = LaserScan(
        seq=0,
        stamp_ns=1,
        frame_id="base_link",
        angle_min_rad=-math.pi,
        angle_max_rad=math.pi / 2,
        angle_increment_rad=math.pi / 2,
        time_increment_s=0.0,
        scan_time_s=0.2,
        range_min_m=0.1,
        range_max_m=10.0,
        ranges_m=np.ones(4, dtype=np.float32),
        intensities=np.zeros(4, dtype=np.float32),
    )
    assert scene.convert(scan) == []
    scene.convert(_odometry(0.0, 0.0))
    assert [o.channel for o in scene.convert(scan)] == ["scan"]


def test_nav_status_is_json_with_a_log_line_on_change_and_the_goal_it_follows(
    conv: ModuleType,
) -> None:
    scene = conv.Scene()
    first = _by_channel(scene.convert(_status("idle")))
    assert set(first) == {"nav_status", "log", "goal"}
    body = json.loads(first["nav_status"].payload())
    assert body["state"] == "idle" and body["remaining_m"] is None  # +inf
    assert body["goal_m"] == [3.0, 4.0]
    line = ProtoFields(first["log"].payload())
    assert line.string(LOG_MESSAGE).startswith("nav idle: idle now (goal (3.00, 4.00)")
    assert (line.varint(LOG_LEVEL), line.string(LOG_NAME)) == (INFO, "pvo_planner")
    # The same state and goal: JSON only.
    assert [o.channel for o in scene.convert(_status("idle", seq=1))] == ["nav_status"]
    blocked = _by_channel(scene.convert(_status("blocked", seq=2)))
    assert set(blocked) == {"nav_status", "log"}
    assert ProtoFields(blocked["log"].payload()).varint(LOG_LEVEL) == ERROR
    moved = _by_channel(scene.convert(_status("blocked", goal=(0.0, 1.0), seq=3)))
    assert set(moved) == {"nav_status", "goal"}


def test_a_goal_is_a_marker_in_the_odometry_frame(conv: ModuleType) -> None:
    scene = conv.Scene()
    (out,) = scene.convert(_goal(yaw=0.3))
    (entity,) = ProtoFields(out.payload()).messages(UPDATE_ENTITIES)
    assert (entity.string(ENTITY_ID), entity.string(ENTITY_FRAME)) == ("goal", "odom")
    disc = entity.messages(ENTITY_CYLINDERS)[0].message(1).message(1)  # pose.position
    assert (disc.double(1), disc.double(2)) == (1.0, -2.0)
    assert len(entity.messages(ENTITY_ARROWS)) == 1  # the heading asked for
    (no_heading,) = conv.Scene().convert(_goal(yaw=None))
    (entity,) = ProtoFields(no_heading.payload()).messages(UPDATE_ENTITIES)
    assert entity.messages(ENTITY_ARROWS) == []
    # The navigation status that follows that goal draws nothing new.
    assert "goal" not in _by_channel(scene.convert(_status("moving", goal=(1.0, -2.0))))


def test_supervisor_state_changes_are_log_lines(conv: ModuleType) -> None:
    scene = conv.Scene()
    assert [o.channel for o in scene.convert(_supervisor("running"))] == [
        "supervisor_state",
        "log",
    ]
    assert [o.channel for o in scene.convert(_supervisor("running"))] == ["supervisor_state"]
    braking = _by_channel(scene.convert(_supervisor("braking")))
    line = ProtoFields(braking["log"].payload())
    assert line.string(LOG_MESSAGE) == "supervisor braking: why"
    assert line.varint(LOG_LEVEL) == WARNING


def test_every_channel_has_a_schema_and_a_topic_of_its_own(conv: ModuleType) -> None:
    topics = [c.topic for c in conv.CHANNELS.values()]
    assert len(set(topics)) == len(topics) and dict(conv.TOPICS) == {
        n: c.topic for n, c in conv.CHANNELS.items()
    }
    for channel in conv.CHANNELS.values():
        if channel.message_encoding == "json":
            assert channel.schema_encoding == "jsonschema"
            assert json.loads(channel.schema_data)["title"] == channel.schema_name
            assert channel.schema_name.startswith("pvonav.")
        else:
            assert channel.schema_encoding == "protobuf"
            assert channel.schema_name.startswith("foxglove.") and channel.schema_data
    assert conv.CHANNELS["nav_status"].topic == "/pvonav/nav_status"
    assert conv.CHANNELS["goal"].schema_name == "foxglove.SceneUpdate"
    assert conv.CHANNELS["log"].schema_name == "foxglove.Log"


# --- the viewer's loop: the goal, held and sent again ------------------------------------


class _Log:
    def __init__(self) -> None:
        self.outs: list[tuple[str, int]] = []

    def log(self, out: Any, *, log_time: int) -> None:
        self.outs.append((out.channel, log_time))


def test_viewer_sends_the_goal_again_for_clients_that_connect_later(conv: ModuleType) -> None:
    keys = Keys()
    clock = FakeClock()
    channels = _Log()
    view = node._View(
        ViewerOptions(keys=keys, zenoh=ZenohOptions(mode="client")),
        channels=channels,  # type: ignore[arg-type]
        counters=Counters(service="viewer", clock=clock),
    )
    with InMemoryBus() as bus:
        goal = bus.subscriber(keys.goal, latest_only=True)
        status = bus.subscriber(keys.nav_status, latest_only=True)
        bus.publisher(keys.goal).put(encode(_goal(yaw=None)))
        for _ in range(25):  # 2.5 s at the viewer's 10 Hz
            now_ns, monotonic_ns = clock.wall_ns(), clock.now_ns()
            view.on_latest(goal, Goal, now_ns, monotonic_ns=monotonic_ns)
            view.on_latest(status, NavStatus, now_ns, monotonic_ns=monotonic_ns)
            view.refresh_held(now_ns, monotonic_ns=monotonic_ns)
            clock.advance(NS_PER_S // 10)
    goals = [t for name, t in channels.outs if name == "goal"]
    assert len(goals) == 3  # at once, then after each second
    assert goals[1] - goals[0] == NS_PER_S and goals[2] - goals[1] == NS_PER_S
