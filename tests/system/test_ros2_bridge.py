"""A ROS 2 robot (simulated, speaking CDR made by rosbags) driven to the crossroad's goal by the
stack through the ROS 2 bridge, in both key conventions.

The stack runs as processes (estimator, planner, supervisor, bridge; no
simulator service): the test is the robot. Each step it publishes CDR
``Odometry`` then ``LaserScan`` of an in-process :class:`World` on the
ROS-side keys, waits for the supervisor's signed command answering that
step (on the stack's ``cmd_vel``), then for the CDR ``Twist`` the bridge
made of it (decoded with rosbags, as a ROS node would), and moves the
world by that Twist. Malformed and wrong-hash samples are sent too and
must be refused and counted by the bridge.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.launcher.stack import Stack, StackOptions, monitored
from services.ros2_bridge.config import BridgeConfig, ros_keys
from services.ros2_bridge.ros_codec import LASER_SCAN, ODOMETRY, TWIST, RosCodec
from services.sensor_sim.world import World
from shared.auth import AuthError, load_key
from shared.bus import Sample
from shared.command_gate import CommandVerifier
from shared.messages import CodecError, LaserScan, Odometry, Twist, decode
from shared.scenario import load_scenario, with_overrides

pytestmark = pytest.mark.system

CODEC = RosCodec("jazzy")
TS = CODEC.typestore
T = TS.types
RUN_TIMEOUT_S = 60.0
FIRST_STEP_TIMEOUT_S = 30.0
STEP_TIMEOUT_S = 5.0


def _header(stamp_ns: int, frame: str) -> Any:
    stamp = T["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def _cdr_odometry(world: World, *, stamp_ns: int) -> bytes:
    geo = "geometry_msgs/msg/"
    x, y = (float(v) for v in world.robot_position_m)
    vx, vy = (float(v) for v in world.robot_velocity_mps)
    pose = T[geo + "Pose"](
        position=T[geo + "Point"](x=x, y=y, z=0.0),
        orientation=T[geo + "Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    twist = T[geo + "Twist"](
        linear=T[geo + "Vector3"](x=vx, y=vy, z=0.0),
        angular=T[geo + "Vector3"](x=0.0, y=0.0, z=0.0),
    )
    msg = T[ODOMETRY](
        header=_header(stamp_ns, "odom"),
        child_frame_id="base_link",
        pose=T[geo + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T[geo + "TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )
    return bytes(TS.serialize_cdr(msg, ODOMETRY))


def _cdr_scan(world: World, *, stamp_ns: int, scan_time_s: float) -> bytes:
    scan = world.scan()
    beams = scan.ranges_m.shape[0]
    msg = T[LASER_SCAN](
        header=_header(stamp_ns, "base_laser"),
        angle_min=scan.angle_min_rad,
        angle_max=scan.angle_min_rad + scan.angle_increment_rad * (beams - 1),
        angle_increment=scan.angle_increment_rad,
        time_increment=0.0,
        scan_time=scan_time_s,
        range_min=scan.range_min_m,
        range_max=scan.range_max_m,
        ranges=scan.ranges_m,
        intensities=np.zeros(0, dtype=np.float32),
    )
    return bytes(TS.serialize_cdr(msg, LASER_SCAN))


class _Robot:
    """What the ROS robot hears: the stack's commands (to know which step they answer) and the
    bridge's CDR Twists (what it moves by)."""

    def __init__(self, verifier: CommandVerifier) -> None:
        self._verifier = verifier
        self._cond = threading.Condition()
        self.answers: dict[int, Twist] = {}
        self.forwarded: dict[int, int] = {}  # stack scan stamp_ns -> the seq the bridge gave it
        self.odometry_seqs: set[int] = set()
        self.twists: list[tuple[float, float]] = []
        self.bad_twists = 0

    def on_command(self, sample: Sample) -> None:
        try:
            twist = decode(Twist, self._verifier.open(sample.payload).payload)
        except (AuthError, CodecError):
            return
        with self._cond:
            self.answers.setdefault(twist.scan_seq, twist)
            self._cond.notify_all()

    def on_stack_scan(self, sample: Sample) -> None:
        scan = decode(LaserScan, sample.payload)
        with self._cond:
            self.forwarded[scan.stamp_ns] = scan.seq
            self._cond.notify_all()

    def on_stack_odometry(self, sample: Sample) -> None:
        odometry = decode(Odometry, sample.payload)
        with self._cond:
            self.odometry_seqs.add(odometry.seq)
            self._cond.notify_all()

    def wait_odometry(self, seqs: set[int], *, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: seqs <= self.odometry_seqs, timeout=timeout_s)

    def wait_forwarded(self, stamp_ns: int, *, timeout_s: float) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: stamp_ns in self.forwarded, timeout=timeout_s)
            return self.forwarded.get(stamp_ns)

    def on_ros_twist(self, sample: Sample) -> None:
        ros: Any = TS.deserialize_cdr(sample.payload, TWIST)
        with self._cond:
            self.twists.append((float(ros.linear.x), float(ros.linear.y)))
            self._cond.notify_all()

    def wait_answer(self, step: int, *, timeout_s: float) -> Twist | None:
        with self._cond:
            self._cond.wait_for(lambda: step in self.answers, timeout=timeout_s)
            return self.answers.get(step)

    def wait_twist(
        self, want: tuple[float, float], *, start: int, timeout_s: float
    ) -> tuple[int, tuple[float, float]] | None:
        """The first CDR Twist from index ``start`` on equal to ``want`` (yaw 0: no rotation)."""

        def find() -> int | None:
            for i in range(start, len(self.twists)):
                if self.twists[i] == want:
                    return i
            return None

        with self._cond:
            self._cond.wait_for(lambda: find() is not None, timeout=timeout_s)
            i = find()
            return None if i is None else (i, self.twists[i])


@pytest.mark.parametrize("convention", ["rmw_zenoh", "ros2dds"])
def test_ros_robot_reaches_the_crossroad_goal_through_the_bridge(
    tmp_path: Path, convention: str
) -> None:
    scenario = with_overrides(load_scenario("crossroad"), input="sensor")
    prefix = f"t{uuid.uuid4().hex[:8]}"
    namespace = f"robot_{prefix}"  # the ROS side's keys are not under the prefix: keep them apart
    options = StackOptions(
        scenario=scenario,
        scenario_arg="crossroad",
        without=frozenset({"sensor_sim"}),
        prefix=prefix,
        run_dir=tmp_path,
        extra_args={
            "supervisor": ("--require", "ros2_bridge"),
            "ros2_bridge": (
                "--command-key-file",
                str(tmp_path / "command.key"),
                "--key-convention",
                convention,
                "--namespace",
                namespace,
            ),
        },
    )
    config = BridgeConfig(key_convention=convention, namespace=namespace)
    rkeys = ros_keys(config)
    if rkeys.scan_hash is not None and rkeys.odometry_hash is not None:
        scan_key = rkeys.scan.replace("*", rkeys.scan_hash)
        odom_key = rkeys.odometry.replace("*", rkeys.odometry_hash)
        wrong_hash_key = rkeys.scan.replace("*", "RIHS01_" + "0" * 64)
    else:
        scan_key, odom_key, wrong_hash_key = rkeys.scan, rkeys.odometry, None
    services = ("bof_estimator", "pvo_planner", "ros2_bridge", "supervisor")
    started = time.monotonic()
    with Stack(options) as stack, monitored(stack) as run:
        assert stack.bus is not None
        robot = _Robot(CommandVerifier(load_key(stack.key_file), key_expr=stack.keys.cmd_vel))
        with (
            stack.bus.subscribe(stack.keys.cmd_vel, robot.on_command),
            stack.bus.subscribe(rkeys.cmd_vel, robot.on_ros_twist),
            stack.bus.subscribe(stack.keys.scan, robot.on_stack_scan),
            stack.bus.subscribe(stack.keys.odometry, robot.on_stack_odometry),
            stack.bus.publisher(scan_key) as scan_pub,
            stack.bus.publisher(odom_key) as odom_pub,
        ):
            for name in services:
                stack.start(name)
            assert stack.wait_alive(services, timeout_s=30.0), f"not alive; logs in {tmp_path}"
            expected_rejections = 1
            scan_pub.put(b"\x00\x01\x00\x00 not a LaserScan")
            if wrong_hash_key is not None:
                with stack.bus.publisher(wrong_hash_key) as wrong:
                    wrong.put(_cdr_scan(World(scenario, seed=0), stamp_ns=1, scan_time_s=0.2))
                expected_rejections += 1

            world = World(scenario, seed=scenario.seed)
            consumed = 0
            resent = 0
            collisions = 0
            deadline = started + RUN_TIMEOUT_S
            while not world.reached_goal() and world.step_index < scenario.max_steps:
                assert time.monotonic() < deadline, f"run over {RUN_TIMEOUT_S} s; logs {tmp_path}"
                step = world.step_index
                seq: int | None = None
                # The very first scan may beat the first odometry to the bridge (two keys, no
                # order between them), which then drops it: send that step again.
                for _attempt in range(3):
                    stamp_ns = time.time_ns()
                    odom_pub.put(_cdr_odometry(world, stamp_ns=stamp_ns))
                    scan_pub.put(
                        _cdr_scan(world, stamp_ns=stamp_ns, scan_time_s=scenario.planner.step_s)
                    )
                    seq = robot.wait_forwarded(stamp_ns, timeout_s=1.0)
                    if seq is not None:
                        break
                    resent += 1
                assert seq is not None, f"step {step} never forwarded; logs {tmp_path}"
                # The bridge numbers the scans it forwards +1 each, with odometry of the same seq.
                assert seq == step
                timeout_s = FIRST_STEP_TIMEOUT_S if step == 0 else STEP_TIMEOUT_S
                answer = robot.wait_answer(seq, timeout_s=timeout_s)
                assert answer is not None, f"no command answered step {step}; logs {tmp_path}"
                want = (answer.linear_mps[0], answer.linear_mps[1])
                got = robot.wait_twist(want, start=consumed, timeout_s=STEP_TIMEOUT_S)
                assert got is not None, f"no CDR Twist {want} for step {step}; logs {tmp_path}"
                consumed = got[0] + 1
                world.apply_command(got[1])
                world.advance()
                collisions += int(world.collision())

            assert world.reached_goal(), f"stopped at step {world.step_index}, not at the goal"
            assert collisions == 0
            steps = world.step_index
            # ... each scan paired with an odometry of its seq (arriving in any order).
            assert robot.wait_odometry(set(range(steps)), timeout_s=2.0)
            # The bridge's counters: every scan forwarded with its odometry, the bad ones refused.
            stats_deadline = time.monotonic() + 5.0
            while time.monotonic() < stats_deadline:
                stats = run.stats.get("ros2_bridge")
                if stats is not None and stats.messages_out >= 2 * steps + steps:
                    break
                time.sleep(0.05)
            stats = run.stats.get("ros2_bridge")
            assert stats is not None
            assert stats.rejected == expected_rejections
            assert stats.messages_out >= 3 * steps  # odometry + scan per step, a Twist per step
            assert stats.faults == resent  # each resent step was a scan with no odometry yet
        codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), codes
