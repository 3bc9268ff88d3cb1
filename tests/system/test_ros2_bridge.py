"""A ROS 2 robot (simulated, speaking CDR made by rosbags) driven to the crossroad's goal by the
stack through the ROS 2 bridge, in both key conventions.

The stack runs as processes (estimator, planner, supervisor, bridge; no
simulator service), every one authenticated to the launcher's router with
its identity. The test is the robot, on a Zenoh network of its own that
shares nothing with the stack's: a router session standing in for
rmw_zenohd (a free 127.0.0.1 port, multicast scouting off, no credentials)
and a ROS node, a client of it. The bridge joins that router with its own
ROS-side session (``--ros-connect``). Each step the ROS node publishes CDR
``Odometry`` then ``LaserScan`` of an in-process :class:`World` on the
ROS-side keys, the test waits for the supervisor's sealed command answering
that step (heard on the stack's router), then for the CDR ``Twist`` the
bridge made of it (heard by the ROS node, decoded with rosbags, as a ROS
node would), and moves the world by that Twist. Malformed and wrong-hash
samples are sent too and must be refused and counted by the bridge.

The trust boundary: what the ROS node puts on the stack's own keys
(``<prefix>/r0/sensor/scan``, ``nav/goal``, ``control/cmd_vel``,
``control/estop``) is heard on the ROS side and nowhere on the stack's (its
router's raw session never sees it: the ROS network is not connected to it),
a plain session cannot even open one to the stack's router, and every scan
the stack hears is sealed by ``ros2_bridge``.
"""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_endpoints import free_port
from services.launcher.stack_run import monitored
from services.ros2_bridge.config import BridgeConfig, ros_keys
from services.ros2_bridge.ros_codec import LASER_SCAN, ODOMETRY, TWIST, RosCodec
from services.sensor_sim.world import World
from shared.auth import AuthError, load_key
from shared.bus import BusError, Sample, ZenohBus
from shared.command_gate import CommandVerifier
from shared.messages import CodecError, LaserScan, Odometry, Twist, decode
from shared.scenario import load_scenario, with_overrides
from shared.secure_bus import SecureBus
from shared.zenoh_config import ZenohOptions, build_zenoh_config

pytestmark = pytest.mark.system

CODEC = RosCodec("jazzy")
TS = CODEC.typestore
T = TS.types
RUN_TIMEOUT_S = 60.0
FIRST_STEP_TIMEOUT_S = 30.0
STEP_TIMEOUT_S = 5.0
FORGED = b"a ROS node's forgery"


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
        self.scan_origins: set[str | None] = set()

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
            self.scan_origins.add(None if sample.origin is None else sample.origin.identity)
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


class _Heard:
    """Every sample one session hears: key and payload."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[str, bytes]] = []

    def on_sample(self, sample: Sample) -> None:
        with self._lock:
            self.samples.append((sample.key, sample.payload))

    def keys_with(self, marker: bytes) -> set[str]:
        with self._lock:
            return {key for key, payload in self.samples if marker in payload}


def _session(mode: str, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> ZenohBus:
    """A plain Zenoh session on loopback (the deploy files, multicast scouting off)."""
    return ZenohBus(build_zenoh_config(ZenohOptions(mode=mode, listen=listen, connect=connect)))


@pytest.mark.parametrize("convention", ["rmw_zenoh", "ros2dds"])
def test_ros_robot_reaches_the_crossroad_goal_through_the_bridge(
    tmp_path: Path, convention: str
) -> None:
    scenario = with_overrides(load_scenario("crossroad"), input="sensor")
    prefix = f"t{uuid.uuid4().hex[:8]}"
    namespace = f"robot_{prefix}"  # the ROS side's keys are not under the prefix: keep them apart
    ros_endpoint = f"tcp/127.0.0.1:{free_port()}"  # the test's rmw_zenohd
    options = StackOptions(
        scenario=scenario,
        scenario_arg="crossroad",
        without=frozenset({"sensor_sim"}),
        with_services=frozenset({"ros2_bridge"}),  # and the supervisor requires it
        prefix=prefix,
        run_dir=tmp_path,
        extra_args={
            "ros2_bridge": (
                "--key-convention",
                convention,
                "--namespace",
                namespace,
                "--ros-connect",
                ros_endpoint,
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
    with (
        _session("router", listen=(ros_endpoint,)) as rmw_zenohd,
        _session("client", connect=(ros_endpoint,)) as ros_node,
        Stack(options) as stack,
        monitored(stack) as run,
    ):
        assert isinstance(stack.bus, SecureBus)
        assert set(options.services) == set(services)
        robot = _Robot(CommandVerifier(load_key(stack.key_file), key_expr=stack.keys.cmd_vel))
        on_ros_side, on_stack_router = _Heard(), _Heard()
        with (
            stack.bus.subscribe(stack.keys.cmd_vel, robot.on_command),
            stack.bus.subscribe(stack.keys.scan, robot.on_stack_scan),
            stack.bus.subscribe(stack.keys.odometry, robot.on_stack_odometry),
            # The stack router's own session, unsealed: whatever reaches the router at all.
            stack.bus.inner.subscribe(stack.keys.all, on_stack_router.on_sample),
            rmw_zenohd.subscribe(stack.keys.all, on_ros_side.on_sample),
            ros_node.subscribe(rkeys.cmd_vel, robot.on_ros_twist),
            ros_node.publisher(scan_key) as scan_pub,
            ros_node.publisher(odom_key) as odom_pub,
        ):
            for name in services:
                stack.start(name)
            assert stack.wait_alive(services, timeout_s=30.0), f"not alive; logs in {tmp_path}"
            expected_rejections = 1
            scan_pub.put(b"\x00\x01\x00\x00 not a LaserScan")
            if wrong_hash_key is not None:
                with ros_node.publisher(wrong_hash_key) as wrong:
                    wrong.put(_cdr_scan(World(scenario, seed=0), stamp_ns=1, scan_time_s=0.2))
                expected_rejections += 1

            # The ROS side cannot reach the stack's keys: the ROS node's puts on them are heard
            # on its own network only, and a plain session cannot join the stack's router.
            forged_keys = {
                stack.keys.scan,
                stack.keys.goal,
                stack.keys.cmd_vel,
                stack.keys.estop,
            }
            for key in sorted(forged_keys):
                with ros_node.publisher(key) as forged:
                    for _ in range(5):
                        forged.put(FORGED)
                        time.sleep(0.01)
            with pytest.raises(BusError):
                _session("client", connect=(stack.endpoint,)).close()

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
            # The trust boundary held: the forgeries went out on the ROS side, never reached
            # the stack's router; every scan the stack heard was sealed by the bridge.
            assert on_ros_side.keys_with(FORGED) == forged_keys
            assert on_stack_router.keys_with(FORGED) == set()
            assert robot.scan_origins == {"ros2_bridge"}
            assert stack.refused == 0
        codes = stack.stop_all()
    assert all(code == 0 for code in codes.values()), codes
