"""The ROS 2 bridge's loop on real Zenoh sessions: a CDR ``PoseStamped`` on rmw_zenoh's
``/goal_pose`` key (a concrete type hash in the last chunk, as rmw_zenoh sends it)
comes out as a :class:`~shared.messages.Goal` on the stack's ``nav/goal``."""

from __future__ import annotations

import math
import threading
import time

import pytest

from services.ros2_bridge.config import BridgeConfig, ros_keys
from services.ros2_bridge.node import bridge
from services.ros2_bridge.ros_codec import POSE_STAMPED, RosCodec
from shared.clock import SystemClock
from shared.keys import Keys
from shared.messages import Goal, decode
from shared.service import Counters, ServiceContext

from .conftest import DEADLINE_S, Sessions, free_port, wait_until

pytestmark = pytest.mark.integration

CODEC = RosCodec("jazzy")
RESEND_S = 0.05


def ros_goal(x: float, y: float, *, yaw_rad: float) -> bytes:
    """A CDR PoseStamped in ``map``, as RViz's "2D Goal Pose" sends it."""
    types = CODEC.typestore.types
    geo = "geometry_msgs/msg/"
    message = types[POSE_STAMPED](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=1_700_000_000, nanosec=0),
            frame_id="map",
        ),
        pose=types[geo + "Pose"](
            position=types[geo + "Point"](x=x, y=y, z=0.0),
            orientation=types[geo + "Quaternion"](
                x=0.0, y=0.0, z=math.sin(yaw_rad / 2), w=math.cos(yaw_rad / 2)
            ),
        ),
    )
    return bytes(CODEC.typestore.serialize_cdr(message, POSE_STAMPED))


def test_goal_pose_reaches_nav_goal(sessions: Sessions, keys: Keys) -> None:
    port = free_port()
    stack_side = sessions.open(listen=(f"tcp/127.0.0.1:{port}",))
    ros_side = sessions.open(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",))
    config = BridgeConfig(key_convention="rmw_zenoh", namespace="robot1")
    clock = SystemClock()
    ctx = ServiceContext(
        service="ros2_bridge",
        args=None,  # type: ignore[arg-type]
        keys=keys,
        bus=stack_side,
        clock=clock,
        stop=threading.Event(),
        counters=Counters(service="ros2_bridge", clock=clock),
        started_ns=clock.now_ns(),
    )
    goals: list[Goal] = []
    thread = threading.Thread(
        target=bridge, kwargs={"ctx": ctx, "config": config, "key": b"k" * 32}
    )
    with stack_side.subscribe(keys.goal, lambda s: goals.append(decode(Goal, s.payload))):
        thread.start()
        try:
            assert wait_until(lambda: ctx.liveliness is not None)
            key = ros_keys(config).goal.replace("*", CODEC.type_hash(POSE_STAMPED))
            assert key.startswith("0/robot1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/")
            with ros_side.publisher(key) as publisher:
                # Until the route between the two peers is up, a sample may be lost: resend.
                sent_at = [-math.inf]

                def heard() -> bool:
                    if not goals and time.monotonic() - sent_at[0] >= RESEND_S:
                        publisher.put(ros_goal(1.5, -2.0, yaw_rad=1.0))
                        sent_at[0] = time.monotonic()
                    return bool(goals)

                assert wait_until(heard, timeout_s=DEADLINE_S)
        finally:
            ctx.stop.set()
            thread.join(timeout=DEADLINE_S)
    assert not thread.is_alive()
    goal = goals[0]
    assert (goal.frame_id, goal.position_m, goal.source) == ("map", (1.5, -2.0), "ros2_bridge")
    assert goal.yaw_rad == pytest.approx(1.0)
    assert ctx.counters.rejected == 0
