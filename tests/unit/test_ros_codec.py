"""The ROS 2 bridge's CDR codec and keys, held against rosbags' own (de)serialisation."""

from __future__ import annotations

import contextlib
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.ros2_bridge.config import BridgeConfig, ros_keys, ros_zenoh_options
from services.ros2_bridge.node import Bridge, bridge
from services.ros2_bridge.node import main as bridge_main
from services.ros2_bridge.ros_codec import (
    LASER_SCAN,
    ODOMETRY,
    TWIST,
    RosCodec,
    RosCodecError,
    dds_type_name,
    rotate_to_body,
)
from shared.auth import CommandSigner, new_key_file
from shared.bus import InMemoryBus, Sample
from shared.clock import SystemClock
from shared.command_gate import CommandSealer
from shared.config import load_config_file
from shared.keys import Keys
from shared.messages import CodecError, LaserScan, Odometry, Twist, decode, encode
from shared.service import Counters, ServiceContext

CODEC = RosCodec("jazzy")
DEPLOY_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "services" / "ros2_bridge.toml"
TS = CODEC.typestore
T = TS.types


def header(stamp_ns: int, frame: str) -> Any:
    stamp = T["builtin_interfaces/msg/Time"](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
    )
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def ros_scan(
    ranges: list[float], *, stamp_ns: int = 1_700_000_000_123_456_789, frame: str = "laser"
) -> bytes:
    n = len(ranges)
    inc = np.float32(2 * math.pi / 360)
    msg = T[LASER_SCAN](
        header=header(stamp_ns, frame),
        angle_min=float(np.float32(-math.pi)),
        angle_max=float(np.float32(-math.pi) + inc * np.float32(n - 1)),
        angle_increment=float(inc),
        time_increment=-1e-4,
        scan_time=0.1,
        range_min=0.1,
        range_max=2.0,
        ranges=np.asarray(ranges, dtype=np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )
    return bytes(TS.serialize_cdr(msg, LASER_SCAN))


def ros_odometry(
    *,
    stamp_ns: int = 1_700_000_000_000_000_000,
    yaw_rad: float = 0.3,
    frame: str = "odom",
    child: str = "base_link",
) -> bytes:
    geo = "geometry_msgs/msg/"
    pose = T[geo + "Pose"](
        position=T[geo + "Point"](x=1.0, y=-2.0, z=0.0),
        orientation=T[geo + "Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw_rad / 2), w=math.cos(yaw_rad / 2)
        ),
    )
    twist = T[geo + "Twist"](
        linear=T[geo + "Vector3"](x=0.5, y=0.25, z=0.0),
        angular=T[geo + "Vector3"](x=0.0, y=0.0, z=0.1),
    )
    msg = T[ODOMETRY](
        header=header(stamp_ns, frame),
        child_frame_id=child,
        pose=T[geo + "PoseWithCovariance"](pose=pose, covariance=np.eye(6).ravel()),
        twist=T[geo + "TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )
    return bytes(TS.serialize_cdr(msg, ODOMETRY))


def test_laser_scan_from_rosbags_cdr() -> None:
    nan, inf = float("nan"), float("inf")
    ranges = [1.0, nan, 0.05, 2.5, -inf, inf, 1.999, *([1.5] * 353)]
    scan = CODEC.decode_laser_scan(ros_scan(ranges), seq=7)
    assert isinstance(scan, LaserScan)
    assert scan.seq == 7
    assert scan.stamp_ns == 1_700_000_000_123_456_789
    assert scan.frame_id == "laser"
    assert scan.ranges_m.dtype == np.float32
    assert scan.ranges_m.shape == (360,)
    # NaN, below range_min, above range_max, -inf -> +inf; valid ones kept exactly.
    assert scan.ranges_m[0] == np.float32(1.0)
    assert np.isposinf(scan.ranges_m[1:6]).all()
    assert scan.ranges_m[6] == np.float32(1.999)
    assert scan.time_increment_s == pytest.approx(1e-4)
    assert scan.range_max_m == pytest.approx(2.0)
    # And it survives the stack's own codec.
    assert decode(LaserScan, encode(scan)) == scan


def test_odometry_from_rosbags_cdr() -> None:
    odometry = CODEC.decode_odometry(ros_odometry(yaw_rad=0.3), seq=3)
    assert isinstance(odometry, Odometry)
    assert odometry.seq == 3
    assert odometry.stamp_ns == 1_700_000_000_000_000_000
    assert (odometry.frame_id, odometry.child_frame_id) == ("odom", "base_link")
    assert odometry.position_m == (1.0, -2.0, 0.0)
    assert odometry.yaw_rad == pytest.approx(0.3)
    assert odometry.linear_mps == (0.5, 0.25, 0.0)
    assert odometry.angular_radps == (0.0, 0.0, 0.1)
    assert odometry.pose_covariance is not None
    np.testing.assert_array_equal(odometry.pose_covariance, np.eye(6).ravel())


def test_twist_round_trips_through_rosbags() -> None:
    payload = CODEC.encode_twist(linear_mps=(0.5, -1.25, 0.0), angular_radps=(0.0, 0.0, 0.2))
    ros: Any = TS.deserialize_cdr(payload, TWIST)
    assert (ros.linear.x, ros.linear.y, ros.linear.z) == (0.5, -1.25, 0.0)
    assert (ros.angular.x, ros.angular.y, ros.angular.z) == (0.0, 0.0, 0.2)
    assert payload[:2] == b"\x00\x01"  # CDR little endian, as rmw implementations send
    with pytest.raises(RosCodecError):
        CODEC.encode_twist(linear_mps=(math.nan, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.0))


def test_rotate_to_body() -> None:
    # A robot heading +y (yaw pi/2) told to go +y in odom goes +x in its body frame.
    bx, by = rotate_to_body((0.0, 1.0), yaw_rad=math.pi / 2)
    assert (bx, by) == pytest.approx((1.0, 0.0))
    bx, by = rotate_to_body((1.0, 0.0), yaw_rad=math.pi / 2)
    assert (bx, by) == pytest.approx((0.0, -1.0))


def test_type_hashes_are_rosbags_rihs01_and_keys_follow_each_convention() -> None:
    twist_hash = CODEC.type_hash(TWIST)
    # geometry_msgs/msg/Twist's published RIHS01 hash (unchanged since Iron).
    assert twist_hash == "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    assert dds_type_name(LASER_SCAN) == "sensor_msgs::msg::dds_::LaserScan_"
    keys = ros_keys(BridgeConfig(key_convention="rmw_zenoh", domain_id=7, namespace="/robot1/"))
    assert keys.scan == "7/robot1/scan/sensor_msgs::msg::dds_::LaserScan_/*"
    assert keys.odometry == "7/robot1/odom/nav_msgs::msg::dds_::Odometry_/*"
    assert keys.cmd_vel == f"7/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{twist_hash}"
    assert keys.scan_hash == CODEC.type_hash(LASER_SCAN)
    humble = ros_keys(BridgeConfig(ros_distro="humble", type_hash_mode="not_supported"))
    assert humble.cmd_vel == "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    dds = ros_keys(BridgeConfig(key_convention="ros2dds", namespace="robot1"))
    assert (dds.scan, dds.odometry, dds.cmd_vel) == ("robot1/scan", "robot1/odom", "robot1/cmd_vel")
    assert dds.scan_hash is None
    bare = ros_keys(BridgeConfig(key_convention="ros2dds"))
    assert (bare.scan, bare.cmd_vel) == ("scan", "cmd_vel")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("key_convention", "dds"),
        ("domain_id", 233),
        ("scan_topic", ""),
        ("namespace", "a/*"),
        ("ros_distro", "rolling"),
        ("max_command_age_s", 0.0),
    ],
)
def test_bad_config_refused_with_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        BridgeConfig(**{field: value})  # type: ignore[arg-type]


def test_the_ros_side_is_a_client_of_the_robot_s_router_by_default() -> None:
    config = load_config_file(BridgeConfig, DEPLOY_CONFIG)
    assert (config.ros_mode, config.ros_connect, config.ros_listen) == (
        "client",
        ("tcp/127.0.0.1:7447",),
        (),
    )
    options = ros_zenoh_options(config)
    assert (options.mode, options.connect, options.listen) == (
        "client",
        ("tcp/127.0.0.1:7447",),
        (),
    )
    assert options.settings == ()  # plain Zenoh: no pvonav credentials on the ROS side
    assert not options.multicast_scouting
    peer = BridgeConfig(
        ros_mode="peer", ros_connect=("tcp/10.0.0.2:7447",), ros_listen=("tcp/127.0.0.1:0",)
    )
    assert ros_zenoh_options(peer).listen == ("tcp/127.0.0.1:0",)
    assert BridgeConfig(ros_mode="peer", ros_connect=(), ros_listen=("tcp/0.0.0.0:7450",))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"ros_mode": "router"}, "ros_mode"),
        ({"ros_connect": ()}, "ros_connect must name"),
        ({"ros_connect": ("127.0.0.1:7447",)}, "ros_connect: '127.0.0.1:7447'"),
        ({"ros_connect": "tcp/127.0.0.1:7447"}, "ros_connect must be a list"),
        ({"ros_listen": ("tcp/127.0.0.1:0",)}, "a client listens nowhere"),
        ({"ros_mode": "peer", "ros_connect": (), "ros_listen": ()}, "needs ros_connect"),
        ({"ros_mode": "peer", "ros_listen": ("nonsense",)}, "ros_listen: 'nonsense'"),
    ],
)
def test_bad_ros_side_refused_with_the_field(fields: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        BridgeConfig(**fields)  # type: ignore[arg-type]


def test_the_bridge_refuses_the_stack_s_router_as_its_ros_side(tmp_path: Path) -> None:
    key_file = tmp_path / "command.key"
    new_key_file(key_file)
    common = ["--insecure", "--command-key-file", str(key_file)]
    stack = "tcp/127.0.0.1:7448"
    # Refused at start (exit 2), before any session opens.
    assert bridge_main([*common, "--connect", stack, "--ros-connect", stack]) == 2
    assert bridge_main([*common, "--connect", stack, "--ros-connect", "7447"]) == 2


def test_ros_messages_reach_the_stack_only_through_the_bridge() -> None:
    """Two networks that share nothing: the bridge's ROS side and the stack's bus. Only what
    the bridge made of ROS messages reaches the stack, only its Twist the ROS side."""
    config = BridgeConfig(key_convention="ros2dds")
    rkeys = ros_keys(config)
    clock = SystemClock()
    stack_bus, ros_bus = InMemoryBus(), InMemoryBus()
    ctx = ServiceContext(
        service="ros2_bridge",
        args=None,  # type: ignore[arg-type]
        keys=Keys(prefix="t", robot="r0"),
        bus=stack_bus,
        clock=clock,
        stop=threading.Event(),
        counters=Counters(service="ros2_bridge", clock=clock),
        started_ns=clock.now_ns(),
    )
    on_stack: list[Sample] = []
    on_ros: list[Sample] = []
    thread = threading.Thread(
        target=bridge, kwargs={"ctx": ctx, "config": config, "key": b"k" * 32, "ros_bus": ros_bus}
    )
    with (
        stack_bus.subscribe(ctx.keys.all, on_stack.append),
        ros_bus.subscribe("**", on_ros.append),
        ros_bus.publisher(rkeys.odometry) as odom_pub,
        ros_bus.publisher(rkeys.scan) as scan_pub,
        ros_bus.publisher(ctx.keys.scan) as forged,
        stack_bus.publisher(ctx.keys.cmd_vel) as cmd_pub,
    ):
        thread.start()
        try:
            deadline = time.monotonic() + 5.0
            while ctx.liveliness is None and time.monotonic() < deadline:
                time.sleep(0.001)
            assert ctx.liveliness is not None
            now = clock.wall_ns()
            odom_pub.put(ros_odometry(stamp_ns=now))
            scan_pub.put(ros_scan([1.0] * 10, stamp_ns=now))
            forged.put(encode(decode(LaserScan, on_stack[-1].payload)))  # a ROS node's copy
            sealer = CommandSealer(b"k" * 32, key_expr=ctx.keys.cmd_vel)
            twist = Twist(
                seq=0,
                stamp_ns=clock.wall_ns(),
                frame_id="odom",
                linear_mps=(0.5, 0.0, 0.0),
                angular_radps=(0.0, 0.0, 0.0),
                source_seq=0,
                scan_seq=0,
                braking=False,
                reason="",
            )
            cmd_pub.put(sealer.seal(encode(twist)))
        finally:
            ctx.stop.set()
            thread.join(timeout=5.0)
    assert not thread.is_alive()
    # The stack heard the bridge's odometry and scan (once: not the ROS node's copy) and
    # its own command; nothing of the ROS side as it was.
    assert [s.key for s in on_stack] == [ctx.keys.odometry, ctx.keys.scan, ctx.keys.cmd_vel]
    ros_keys_heard = [s.key for s in on_ros]
    assert ros_keys_heard == [rkeys.odometry, rkeys.scan, ctx.keys.scan, rkeys.cmd_vel]
    assert ctx.counters.rejected == 0


def _malformed() -> list[tuple[str, bytes]]:
    scan = ros_scan([1.0] * 10)
    twist = CODEC.encode_twist(linear_mps=(1.0, 2.0, 3.0), angular_radps=(4.0, 5.0, 6.0))
    return [
        ("empty", b""),
        ("truncated", scan[: len(scan) // 2]),
        ("trailing garbage", scan + b"\x00" * 16),
        ("bad encapsulation", b"\x07\x07" + scan[2:]),
        ("another type", twist),
        ("random", bytes(range(256)) * 3),
        ("too large", b"\x00\x01\x00\x00" + b"\x00" * (256 * 1024)),
    ]


@pytest.mark.parametrize(("what", "payload"), _malformed(), ids=[w for w, _ in _malformed()])
def test_malformed_cdr_refused_with_the_one_error(what: str, payload: bytes) -> None:
    with pytest.raises(RosCodecError):
        CODEC.decode_laser_scan(payload, seq=0)
    with pytest.raises(RosCodecError):
        CODEC.decode_odometry(payload, seq=0)
    assert issubclass(RosCodecError, CodecError)


def test_invalid_fields_refused() -> None:
    # A stamp before 1970 and a non-unit quaternion decode as CDR but are not valid messages.
    bad_stamp = bytearray(ros_odometry())
    bad_stamp[4:8] = (-5).to_bytes(4, "little", signed=True)
    with pytest.raises(RosCodecError, match="stamp"):
        CODEC.decode_odometry(bytes(bad_stamp), seq=0)
    ros: Any = TS.deserialize_cdr(ros_odometry(), ODOMETRY)
    ros.pose.pose.orientation.w = 3.0
    with pytest.raises(RosCodecError, match="quaternion"):
        CODEC.decode_odometry(bytes(TS.serialize_cdr(ros, ODOMETRY)), seq=0)
    scan: Any = TS.deserialize_cdr(ros_scan([1.0] * 10), LASER_SCAN)
    scan.range_max = 0.0
    with pytest.raises(RosCodecError, match="range_max"):
        CODEC.decode_laser_scan(bytes(TS.serialize_cdr(scan, LASER_SCAN)), seq=0)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_random_bytes_raise_only_the_codec_error(payload: bytes) -> None:
    for decoder in (CODEC.decode_laser_scan, CODEC.decode_odometry):
        with contextlib.suppress(RosCodecError):
            decoder(payload, seq=0)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_fuzz_mutated_valid_cdr_raise_only_the_codec_error(data: st.DataObject) -> None:
    base = bytearray(data.draw(st.sampled_from([ros_scan([1.0] * 8), ros_odometry()])))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(base) - 1))
        base[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(base)))
    for decoder in (CODEC.decode_laser_scan, CODEC.decode_odometry):
        with contextlib.suppress(RosCodecError):
            decoder(bytes(base[:cut]), seq=0)


# --- the bridge's callbacks on the in-memory bus -------------------------------------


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


def _bridge(config: BridgeConfig) -> tuple[Bridge, ServiceContext, dict[str, _Recorder]]:
    clock = SystemClock()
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
    out = {"scan": _Recorder(), "odometry": _Recorder(), "twist": _Recorder()}
    bridge = Bridge(
        ctx,
        config=config,
        command_key=b"k" * 32,
        scan_out=out["scan"],
        odometry_out=out["odometry"],
        twist_out=out["twist"],
    )
    return bridge, ctx, out


def test_bridge_pairs_odometry_with_each_scan_and_checks_the_hash() -> None:
    config = BridgeConfig(key_convention="rmw_zenoh")
    bridge, ctx, out = _bridge(config)
    keys = ros_keys(config)
    scan_key = keys.scan.replace("*", CODEC.type_hash(LASER_SCAN))
    odom_key = keys.odometry.replace("*", CODEC.type_hash(ODOMETRY))
    t0 = 1_700_000_000_000_000_000
    # Two topics, no order between them: a scan before any odometry waits for one...
    bridge.on_scan(Sample(key=scan_key, payload=ros_scan([1.0] * 10, stamp_ns=t0 - 1)))
    # ... and a newer scan replaces it (the one waiting is dropped and counted).
    bridge.on_scan(Sample(key=scan_key, payload=ros_scan([1.0] * 10, stamp_ns=t0)))
    assert out["scan"].payloads == []
    assert ctx.counters.faults == 1
    # The odometry that comes next pairs the waiting scan and forwards it.
    bridge.on_odometry(Sample(key=odom_key, payload=ros_odometry(stamp_ns=t0)))
    assert len(out["scan"].payloads) == 1
    for i in range(3):
        bridge.on_scan(Sample(key=scan_key, payload=ros_scan([1.0] * 10, stamp_ns=t0 + i + 1)))
    scans = [decode(LaserScan, p) for p in out["scan"].payloads]
    odoms = [decode(Odometry, p) for p in out["odometry"].payloads]
    assert [s.seq for s in scans] == [0, 1, 2, 3]
    assert [o.seq for o in odoms] == [0, 1, 2, 3]
    assert [s.stamp_ns for s in scans] == [t0, t0 + 1, t0 + 2, t0 + 3]
    # A scan far from the latest odometry waits; an odometry that moved on past it drops it.
    late = t0 + 10 * round(config.max_odometry_lag_s * 1e9)
    bridge.on_scan(Sample(key=scan_key, payload=ros_scan([1.0] * 10, stamp_ns=late)))
    assert len(out["scan"].payloads) == 4 and ctx.counters.faults == 1
    bridge.on_odometry(Sample(key=odom_key, payload=ros_odometry(stamp_ns=late + late - t0)))
    assert len(out["scan"].payloads) == 4 and ctx.counters.faults == 2
    # A sample whose key carries another type hash is refused and counted.
    wrong = scan_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    bridge.on_scan(Sample(key=wrong, payload=ros_scan([1.0] * 10, stamp_ns=late + 1)))
    bridge.on_odometry(Sample(key=wrong, payload=ros_odometry()))
    bridge.on_scan(Sample(key=scan_key, payload=b"\x00\x01\x00\x00garbage"))
    assert len(out["scan"].payloads) == 4
    assert ctx.counters.rejected == 3
    # An Odometry in an unexpected frame is refused too.
    bridge.on_odometry(Sample(key=odom_key, payload=ros_odometry(frame="map")))
    assert ctx.counters.rejected == 4


def test_bridge_forwards_signed_fresh_commands_rotated_into_the_body_frame() -> None:
    config = BridgeConfig(key_convention="ros2dds")
    bridge, ctx, out = _bridge(config)
    sealer = CommandSealer(b"k" * 32, key_expr=ctx.keys.cmd_vel)
    now = ctx.clock.wall_ns()
    bridge.on_odometry(Sample(key="odom", payload=ros_odometry(stamp_ns=now, yaw_rad=math.pi / 2)))

    def command(seq: int, *, stamp_ns: int, frame: str = "odom") -> bytes:
        twist = Twist(
            seq=seq,
            stamp_ns=stamp_ns,
            frame_id=frame,
            linear_mps=(0.0, 1.0, 0.0),
            angular_radps=(0.0, 0.0, 0.0),
            source_seq=seq,
            scan_seq=seq,
            braking=False,
            reason="",
        )
        return encode(twist)

    key = ctx.keys.cmd_vel
    bridge.on_command(Sample(key=key, payload=sealer.seal(command(0, stamp_ns=now))))
    assert len(out["twist"].payloads) == 1
    ros: Any = TS.deserialize_cdr(out["twist"].payloads[0], TWIST)
    assert (ros.linear.x, ros.linear.y) == pytest.approx((1.0, 0.0))
    refused = [
        command(1, stamp_ns=now),  # unsigned
        CommandSigner(b"k" * 32).sign(command(1, stamp_ns=now)),  # the old format (no seal)
        CommandSealer(b"x" * 32, key_expr=key).seal(command(2, stamp_ns=now)),  # wrong key
        CommandSealer(b"k" * 32, key_expr="t/r1/control/cmd_vel").seal(
            command(2, stamp_ns=now)
        ),  # sealed for another robot
        sealer.seal(command(3, stamp_ns=now - 2_000_000_000)),  # stale
        sealer.seal(command(0, stamp_ns=now)),  # not after the last seq
        sealer.seal(command(5, stamp_ns=now, frame="map")),  # unknown frame
    ]
    for payload in refused:
        bridge.on_command(Sample(key=key, payload=payload))
    assert len(out["twist"].payloads) == 1
    assert ctx.counters.rejected == len(refused)
    # A restarted supervisor (a new epoch, seq from 0 again) is forwarded at once; the old
    # one's commands are not.
    restarted = CommandSealer(b"k" * 32, key_expr=key)
    for seq in range(3):
        stamp = now + 1 + seq  # later than the old supervisor's last
        bridge.on_command(Sample(key=key, payload=restarted.seal(command(seq, stamp_ns=stamp))))
    assert len(out["twist"].payloads) == 4
    bridge.on_command(Sample(key=key, payload=sealer.seal(command(10, stamp_ns=now))))
    assert len(out["twist"].payloads) == 4
    assert ctx.counters.rejected == len(refused) + 1


def test_a_differential_drive_command_reaches_a_base_whose_body_frame_has_another_name() -> None:
    # A TurtleBot-like base: its odometry's child frame is base_footprint.
    config = BridgeConfig(key_convention="ros2dds", base_frame_id="base_footprint")
    bridge, ctx, out = _bridge(config)
    sealer = CommandSealer(b"k" * 32, key_expr=ctx.keys.cmd_vel)
    now = ctx.clock.wall_ns()
    twist = Twist(
        seq=0,
        stamp_ns=now,
        frame_id="base_link",  # what the supervisor sends a differential-drive robot
        linear_mps=(0.4, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.7),
        source_seq=0,
        scan_seq=0,
        braking=False,
        reason="",
    )
    bridge.on_command(Sample(key=ctx.keys.cmd_vel, payload=sealer.seal(encode(twist))))
    assert ctx.counters.rejected == 0
    ros: Any = TS.deserialize_cdr(out["twist"].payloads[0], TWIST)
    assert (ros.linear.x, ros.linear.y, ros.angular.z) == pytest.approx((0.4, 0.0, 0.7))
