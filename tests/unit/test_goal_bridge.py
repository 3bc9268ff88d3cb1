"""ROS 2 goals (``geometry_msgs/msg/PoseStamped`` on ``/goal_pose``, what RViz's "2D Goal Pose"
sends) through the bridge's codec and its ``on_goal`` callback, the CDR made by rosbags."""

from __future__ import annotations

import contextlib
import math
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.ros2_bridge.config import BridgeConfig, ros_keys
from services.ros2_bridge.node import Bridge
from services.ros2_bridge.ros_codec import POSE_STAMPED, TWIST, RosCodec, RosCodecError
from shared.bus import InMemoryBus, Sample
from shared.clock import FakeClock
from shared.keys import Keys
from shared.messages import Goal, decode, encode
from shared.service import Counters, ServiceContext

CODEC = RosCodec("jazzy")
TS = CODEC.typestore
T = TS.types
STAMP_NS = 1_700_000_000_250_000_000


def ros_goal(
    x: float = 2.0,
    y: float = -1.5,
    *,
    yaw_rad: float | None = 0.5,
    frame: str = "map",
    q_xyzw: tuple[float, float, float, float] | None = None,
    stamp_ns: int = STAMP_NS,
) -> bytes:
    geo = "geometry_msgs/msg/"
    if q_xyzw is None:
        half = 0.0 if yaw_rad is None else yaw_rad / 2
        q_xyzw = (0.0, 0.0, math.sin(half), math.cos(half))
    stamp = T["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    msg = T[POSE_STAMPED](
        header=T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame),
        pose=T[geo + "Pose"](
            position=T[geo + "Point"](x=x, y=y, z=0.0),
            orientation=T[geo + "Quaternion"](x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3]),
        ),
    )
    return bytes(TS.serialize_cdr(msg, POSE_STAMPED))


def test_pose_stamped_decodes_as_a_goal() -> None:
    goal = CODEC.decode_goal(ros_goal(yaw_rad=0.5), seq=42, source="ros2_bridge")
    assert isinstance(goal, Goal)
    assert (goal.seq, goal.stamp_ns, goal.frame_id) == (42, STAMP_NS, "map")
    assert goal.position_m == (2.0, -1.5)
    assert goal.yaw_rad == pytest.approx(0.5)
    assert goal.source == "ros2_bridge"
    assert decode(Goal, encode(goal)) == goal  # and it survives the stack's own codec
    facing_back = CODEC.decode_goal(ros_goal(yaw_rad=math.pi, frame="odom"), seq=0, source="s")
    assert facing_back.frame_id == "odom"
    assert abs(facing_back.yaw_rad or 0.0) == pytest.approx(math.pi)


def test_an_all_zero_orientation_is_any_heading() -> None:
    goal = CODEC.decode_goal(ros_goal(q_xyzw=(0.0, 0.0, 0.0, 0.0)), seq=0, source="s")
    assert goal.yaw_rad is None


@pytest.mark.parametrize(
    ("what", "payload", "match"),
    [
        ("another frame", ros_goal(frame="base_link"), "frame_id"),
        ("no frame", ros_goal(frame=""), "frame_id"),
        ("a non-unit quaternion", ros_goal(q_xyzw=(0.0, 0.0, 0.0, 2.0)), "unit quaternion"),
        ("a non-finite position", ros_goal(x=math.nan), "position_m"),
        (
            "another type",
            CODEC.encode_twist(linear_mps=(1.0, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.0)),
            "PoseStamped",
        ),
        ("empty", b"", "PoseStamped"),
    ],
)
def test_bad_goals_refused_with_the_one_error(what: str, payload: bytes, match: str) -> None:
    with pytest.raises(RosCodecError, match=match):
        CODEC.decode_goal(payload, seq=0, source="s")


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_fuzz_mutated_goals_raise_only_the_codec_error(data: st.DataObject) -> None:
    base = bytearray(ros_goal())
    for _ in range(data.draw(st.integers(1, 8))):
        base[data.draw(st.integers(0, len(base) - 1))] = data.draw(st.integers(0, 255))
    with contextlib.suppress(RosCodecError):
        CODEC.decode_goal(bytes(base[: data.draw(st.integers(0, len(base)))]), seq=0, source="s")


def test_goal_keys_follow_each_convention() -> None:
    keys = ros_keys(BridgeConfig(key_convention="rmw_zenoh", domain_id=3, namespace="robot1"))
    assert keys.goal == "3/robot1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/*"
    assert keys.goal_hash == CODEC.type_hash(POSE_STAMPED)
    assert CODEC.type_hash(POSE_STAMPED).startswith("RIHS01_")
    dds = ros_keys(BridgeConfig(key_convention="ros2dds", goal_topic="/nav/goal_pose"))
    assert (dds.goal, dds.goal_hash) == ("nav/goal_pose", None)
    with pytest.raises(ValueError, match="goal_topic"):
        BridgeConfig(goal_topic="")


class _Recorder:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    @property
    def key(self) -> str:
        return "recorder"

    def put(self, payload: bytes) -> None:
        self.payloads.append(payload)

    def matched(self) -> bool:
        return True

    def close(self) -> None:
        pass

    def __enter__(self) -> _Recorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        pass


def test_bridge_publishes_each_ros_goal_numbered_by_the_wall_clock() -> None:
    clock = FakeClock()
    ctx = ServiceContext(
        service="ros2_bridge",
        args=None,  # type: ignore[arg-type]
        keys=Keys(prefix="t", robot="r0"),
        bus=InMemoryBus(),
        clock=clock,
        stop=threading.Event(),
        counters=Counters(service="ros2_bridge", clock=clock),
        started_ns=clock.now_ns(),
    )
    config = BridgeConfig(key_convention="rmw_zenoh")
    goals = _Recorder()
    bridge = Bridge(
        ctx,
        config=config,
        command_key=b"k" * 32,
        scan_out=_Recorder(),
        odometry_out=_Recorder(),
        twist_out=_Recorder(),
        goal_out=goals,
    )
    key = ros_keys(config).goal.replace("*", CODEC.type_hash(POSE_STAMPED))
    bridge.on_goal(Sample(key=key, payload=ros_goal(1.0, 2.0)))
    bridge.on_goal(Sample(key=key, payload=ros_goal(3.0, 4.0)))  # same instant: still after
    clock.advance_s(1.0)
    bridge.on_goal(Sample(key=key, payload=ros_goal(5.0, 6.0, frame="odom")))
    sent = [decode(Goal, p) for p in goals.payloads]
    assert [g.position_m for g in sent] == [(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)]
    t0 = clock.wall_ns() - 1_000_000_000
    assert [g.seq for g in sent] == [t0, t0 + 1, clock.wall_ns()]
    assert all(g.source == "ros2_bridge" for g in sent)
    # Refused and counted: another type hash, another frame, bytes of another type.
    wrong_hash = key.rsplit("/", 1)[0] + "/" + CODEC.type_hash(TWIST)
    bridge.on_goal(Sample(key=wrong_hash, payload=ros_goal()))
    bridge.on_goal(Sample(key=key, payload=ros_goal(frame="base_link")))
    bridge.on_goal(Sample(key=key, payload=b"\x00\x01\x00\x00"))
    assert len(goals.payloads) == 3
    assert ctx.counters.rejected == 3
    assert ctx.counters.messages_out == 3
