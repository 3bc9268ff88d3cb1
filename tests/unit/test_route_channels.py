"""The planner's route (``planner/route``) in the tools and the viewer, and the new
``evasive``/``stalled`` fields on the viewer's JSON channels.

Foxglove messages are read back from their protobuf wire bytes
(:class:`protobuf_wire.ProtoFields`; field numbers from
``foxglove/PosesInFrame.proto`` and ``foxglove/Pose.proto``).
"""

from __future__ import annotations

import json
import math
from types import ModuleType
from typing import Any

import numpy as np
import pytest
from protobuf_wire import ProtoFields

from services.launcher import replay
from services.recorder.schema import channel_spec
from services.viewer import node
from services.viewer.config import ViewerOptions
from shared.bus import InMemoryBus
from shared.clock import NS_PER_S, FakeClock
from shared.keys import Keys
from shared.messages import Proposal, RouteMsg, SupervisorState, encode
from shared.service import Counters
from shared.tool_cli import resolve_key
from shared.viz import foxglove_available
from shared.zenoh_config import ZenohOptions

POSES_FRAME_ID, POSES_POSES = 2, 3
POSE_POSITION, POSE_ORIENTATION = 1, 2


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


def _route(points_m: list[list[float]], *, seq: int = 0) -> RouteMsg:
    points = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    return RouteMsg(
        seq=seq,
        stamp_ns=3_000_000_007,
        frame_id="odom",
        points_m=points,
        length_m=float(np.hypot(*np.diff(points, axis=0).T).sum()),
        goal_m=(2.0, 1.0),
    )


def _positions_and_yaws(data: bytes) -> tuple[list[Any], list[float]]:
    f = ProtoFields(data)
    assert f.string(POSES_FRAME_ID) == "odom"
    positions, yaws = [], []
    for pose in f.messages(POSES_POSES):
        p = pose.message(POSE_POSITION)
        positions.append((p.double(1), p.double(2)))
        q = pose.message(POSE_ORIENTATION)
        yaws.append(2.0 * math.atan2(q.double(3), q.double(4)))  # a yaw-only quaternion
    return positions, yaws


# --- the conversion ------------------------------------------------------------------


def test_route_is_one_pose_per_point_each_facing_the_next(conv: ModuleType) -> None:
    msg = _route([[0.0, -4.0], [0.0, -1.0], [2.0, 1.0]])
    positions, yaws = _positions_and_yaws(conv.route(msg).encode())
    assert positions == [(0.0, -4.0), (0.0, -1.0), (2.0, 1.0)]
    # north, then north-east; the goal keeps the last leg's heading
    assert yaws == pytest.approx([math.pi / 2, math.pi / 4, math.pi / 4])
    ts = ProtoFields(conv.route(msg).encode()).message(1)
    assert (ts.varint(1), ts.varint(2)) == (3, 7)


def test_no_route_is_no_poses(conv: ModuleType) -> None:
    positions, _yaws = _positions_and_yaws(conv.route(_route([])).encode())
    assert positions == []


def test_route_has_its_own_topic(channels: ModuleType) -> None:
    assert channels.TOPICS["route"] == "/pvonav/route"
    assert len(set(channels.TOPICS.values())) == len(channels.TOPICS)


# --- the viewer's loop: new routes at once, the held one again every refresh -------------


class _Log:
    def __init__(self) -> None:
        self.messages: list[tuple[bytes, int]] = []

    def log(self, out: Any, *, log_time: int) -> None:
        assert out.channel == "route"
        self.messages.append((out.payload(), log_time))


def test_viewer_logs_a_new_route_at_once_and_repeats_the_held_one(conv: ModuleType) -> None:
    keys = Keys()
    clock = FakeClock()
    channel = _Log()
    view = node._View(
        ViewerOptions(keys=keys, zenoh=ZenohOptions(mode="client")),
        channels=channel,  # type: ignore[arg-type]
        counters=Counters(service="viewer", clock=clock),
    )

    def tick() -> None:
        now_ns, monotonic_ns = clock.wall_ns(), clock.now_ns()
        view.on_latest(subscriber, RouteMsg, now_ns, monotonic_ns=monotonic_ns)
        view.refresh_held(now_ns, monotonic_ns=monotonic_ns)
        clock.advance(NS_PER_S // 10)

    with InMemoryBus() as bus:
        subscriber = bus.subscriber(keys.route, latest_only=True)
        publisher = bus.publisher(keys.route)
        tick()
        assert channel.messages == []  # nothing until a route comes
        publisher.put(encode(_route([[0.0, 0.0], [1.0, 0.0]], seq=0)))
        for _ in range(10):  # one second
            tick()
        assert len(channel.messages) == 1
        tick()
        assert len(channel.messages) == 2  # the same route again, for late clients
        assert channel.messages[1][0] == channel.messages[0][0]
        publisher.put(encode(_route([[0.0, 0.0], [0.0, 1.0]], seq=1)))
        tick()
        assert len(channel.messages) == 3  # a change goes out at once
        positions, _yaws = _positions_and_yaws(channel.messages[2][0])
        assert positions == [(0.0, 0.0), (0.0, 1.0)]
        publisher.put(b"not a route")
        tick()
        assert len(channel.messages) == 3  # refused; the held route stays
    assert view._counters.rejected == 1


# --- JSON channels: the new flags ------------------------------------------------------


def test_proposal_and_supervisor_state_json_carry_evasive_and_stalled(
    channels: ModuleType,
) -> None:
    proposal = Proposal(
        seq=1,
        stamp_ns=2,
        velocity_mps=(0.5, 0.0),
        braking=False,
        t_coll_s=0.4,
        p_collision=0.2,
        num_safe=0,
        num_candidates=9,
        compute_ms=3.0,
        grid_seq=4,
        scan_seq=4,
        scan_stamp_ns=1,
        evasive=True,
        stalled=True,
    )
    state = SupervisorState(
        seq=4,
        stamp_ns=9,
        state="running",
        reason="",
        since_ns=8,
        num_commands=10,
        num_proposals=9,
        num_rejected=0,
        num_stale=0,
        num_brakes=0,
        stalled=True,
    )
    for message, flags in ((proposal, ("evasive", "stalled")), (state, ("stalled",))):
        schema = channels.json_schema_of(type(message))
        props = schema["properties"]
        body = json.loads(json.dumps(channels.message_json(message)))
        assert set(props) == set(body)
        for name in flags:
            assert props[name] == {"type": "boolean"}
            assert body[name] is True


# --- the tools' short name, and the recorder -------------------------------------------


def test_route_short_name_for_echo_hz_and_replay() -> None:
    keys = Keys(prefix="p", robot="r7")
    assert resolve_key(keys, "route") == keys.route == "p/r7/planner/route"
    assert replay.only_keys("route,scan", keys) == [keys.route, keys.scan]


def test_record_writes_the_route_with_its_schema() -> None:
    # `pvonav record` subscribes to keys.all; each key's channel comes from its message type.
    keys = Keys()
    spec = channel_spec(keys, keys.route)
    assert spec.schema_name == "RouteMsg"
    schema = json.loads(spec.schema_data)
    assert {"frame_id", "points_m", "length_m", "goal_m"} <= set(schema["properties"])
