"""The ROS 2 bridge's loop on real Zenoh sessions: a CDR ``PoseStamped`` on rmw_zenoh's
``/goal_pose`` key (a concrete type hash in the last chunk, as rmw_zenoh sends it)
comes out as a :class:`~shared.messages.Goal` on the stack's ``nav/goal``.

Two Zenoh networks that share nothing, as on a robot: the stack's (a peer the
bridge's ``ctx.bus`` is) and the ROS side's (a router standing in for
rmw_zenohd, and a ROS node, a client of it). The bridge opens its ROS-side
session itself from ``ros_connect``, waiting for that router when it is not up
yet; a ROS node's put on the stack's own keys reaches nothing on the stack's
side.
"""

from __future__ import annotations

import math
import threading
import time

import pytest

from services.ros2_bridge.config import BridgeConfig, ros_keys
from services.ros2_bridge.node import ROS_RETRY_S, bridge
from services.ros2_bridge.ros_codec import POSE_STAMPED, RosCodec
from shared.bus import ZenohBus
from shared.clock import SystemClock
from shared.keys import Keys
from shared.messages import Goal, decode, encode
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


def _context(bus: ZenohBus, keys: Keys) -> ServiceContext:
    clock = SystemClock()
    return ServiceContext(
        service="ros2_bridge",
        args=None,  # type: ignore[arg-type]
        keys=keys,
        bus=bus,
        clock=clock,
        stop=threading.Event(),
        counters=Counters(service="ros2_bridge", clock=clock),
        started_ns=clock.now_ns(),
    )


def test_goal_pose_reaches_nav_goal_through_the_bridge_s_own_ros_session(
    sessions: Sessions, keys: Keys
) -> None:
    stack_side = sessions.open(listen=(f"tcp/127.0.0.1:{free_port()}",))
    ros_port = free_port()
    ros_endpoint = f"tcp/127.0.0.1:{ros_port}"
    config = BridgeConfig(
        key_convention="rmw_zenoh", namespace="robot1", ros_connect=(ros_endpoint,)
    )
    ctx = _context(stack_side, keys)
    goals: list[Goal] = []
    stack_heard: list[str] = []
    thread = threading.Thread(
        target=bridge, kwargs={"ctx": ctx, "config": config, "key": b"k" * 32}
    )
    with (
        stack_side.subscribe(keys.goal, lambda s: goals.append(decode(Goal, s.payload))),
        stack_side.subscribe(keys.all, lambda s: stack_heard.append(s.key)),
    ):
        thread.start()
        try:
            # No ROS router yet: the bridge waits for it, and is not ready meanwhile.
            time.sleep(3 * ROS_RETRY_S)
            assert thread.is_alive() and ctx.liveliness is None
            rmw_zenohd = sessions.open(mode="router", listen=(ros_endpoint,))
            ros_node = sessions.open(mode="client", connect=(ros_endpoint,))
            assert wait_until(lambda: ctx.liveliness is not None, timeout_s=3 * DEADLINE_S)
            key = ros_keys(config).goal.replace("*", CODEC.type_hash(POSE_STAMPED))
            assert key.startswith("0/robot1/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/")
            ros_heard: list[str] = []
            with (
                rmw_zenohd.subscribe(keys.all, lambda s: ros_heard.append(s.key)),
                ros_node.publisher(key) as publisher,
                ros_node.publisher(keys.goal) as forged,
            ):
                # Until the route to the bridge is up, a sample may be lost: resend.
                sent_at = [-math.inf]

                def heard() -> bool:
                    if not goals and time.monotonic() - sent_at[0] >= RESEND_S:
                        publisher.put(ros_goal(1.5, -2.0, yaw_rad=1.0))
                        sent_at[0] = time.monotonic()
                    return bool(goals)

                assert wait_until(heard, timeout_s=DEADLINE_S)
                # A ROS node putting on the stack's own goal key: heard on the ROS side only.
                fake = Goal(
                    seq=1, stamp_ns=time.time_ns(), frame_id="map", position_m=(9.0, 9.0),
                    yaw_rad=None, source="ros node",
                )  # fmt: skip
                for _ in range(10):
                    forged.put(encode(fake))
                    time.sleep(RESEND_S)
                assert wait_until(lambda: keys.goal in ros_heard)
        finally:
            ctx.stop.set()
            thread.join(timeout=DEADLINE_S)
    assert not thread.is_alive()
    goal = goals[0]
    assert (goal.frame_id, goal.position_m, goal.source) == ("map", (1.5, -2.0), "ros2_bridge")
    assert goal.yaw_rad == pytest.approx(1.0)
    assert all(g.source == "ros2_bridge" for g in goals), "a ROS node's put reached the stack"
    assert set(stack_heard) == {keys.goal}
    assert ctx.counters.rejected == 0


def test_the_bridge_stops_while_it_waits_for_the_ros_side(sessions: Sessions, keys: Keys) -> None:
    config = BridgeConfig(ros_connect=(f"tcp/127.0.0.1:{free_port()}",))  # nobody there
    ctx = _context(sessions.open(listen=(f"tcp/127.0.0.1:{free_port()}",)), keys)
    thread = threading.Thread(
        target=bridge, kwargs={"ctx": ctx, "config": config, "key": b"k" * 32}
    )
    thread.start()
    time.sleep(2 * ROS_RETRY_S)
    assert thread.is_alive() and ctx.liveliness is None
    stopped_at = time.monotonic()
    ctx.stop.set()
    thread.join(timeout=DEADLINE_S)
    assert not thread.is_alive()
    assert time.monotonic() - stopped_at < ROS_RETRY_S + 0.5
