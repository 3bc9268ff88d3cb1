"""The ROS 2 bridge as a service: a ROS 2 robot's scan and odometry in, its velocity commands out,
and goals from ROS tools in, all in CDR over Zenoh (rmw_zenoh's keys, or zenoh-bridge-ros2dds's).

Two Zenoh sessions, one on each side of pvonav's trust boundary:

* **The pvonav bus** (``ctx.bus``): the stack's router, authenticated as
  identity ``ros2_bridge`` (:mod:`shared.trust`), every message sealed
  (:class:`shared.secure_bus.SecureBus`). The bridge publishes scans,
  odometry and goals there and takes the supervisor's ``cmd_vel``.
* **The ROS side**: a plain :class:`shared.bus.ZenohBus` the bridge opens
  itself from its configuration (``ros_mode``, ``ros_connect``,
  ``ros_listen``; ``--ros-connect`` overrides): a client of the robot's
  rmw_zenohd (or zenoh-bridge-ros2dds), ``tcp/127.0.0.1:7447`` by default.
  It carries the CDR keys (``0/scan/...``), which lie outside the robot's
  root ``<prefix>/<robot>/``.

Why two: the ROS nodes hold no pvonav credentials and sign nothing, so the
ROS network is outside pvonav's trust boundary. The stack's router does not
join rmw_zenohd (its default-deny access control would refuse the ROS keys
anyway), and the ROS-side session is not connected to the stack's router:
no ROS message, and no ROS node, can reach the pvonav bus except through
this bridge's checks (type hash, CDR decoding, frames, stamps, the odometry
pairing below), and what comes out is sealed as ``ros2_bridge``. Only
``geometry_msgs/msg/Twist`` goes the other way, made by the bridge from
commands that passed :class:`shared.command_gate.CommandGate`. A client
session opened before rmw_zenohd is up is retried every
:data:`ROS_RETRY_S`; the bridge declares its liveliness token (and so the
supervisor starts driving) only once both sides are open.

In: each CDR ``LaserScan`` is numbered ``seq`` = 0, 1, 2, ... in arrival
order; when it arrives, the latest CDR ``Odometry`` is published on the
stack's odometry key with that same ``seq`` (the estimator pairs scan and
odometry by ``seq``), then the scan. Scan and odometry come on two topics
with no order between them, so a scan with no odometry yet, or none within
``max_odometry_lag_s`` of its stamp, waits (the newest one only) for the next
odometry, which forwards it if it is within ``max_odometry_lag_s`` of it; a
scan that waits in vain (a newer scan, or an odometry too far from it) is
dropped and a fault counted. Out: the supervisor's sealed ``cmd_vel`` (refused unless correctly
sealed for this robot, fresh and in order: :class:`shared.command_gate.CommandGate`)
is rotated from the odometry frame into the body frame by the latest odometry
yaw and sent as a CDR ``geometry_msgs/msg/Twist``. Goals: a CDR ``geometry_msgs/msg/PoseStamped``
on ``goal_topic`` (RViz's "2D Goal Pose", ``/goal_pose``) in the ``map`` or
``odom`` frame is published on the stack's ``nav/goal``, numbered as ``pvonav
goal`` numbers its goals, by the wall clock in ns (and above the last), so
the planner follows whichever was sent last. Anything malformed is refused
and counted.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import threading
from collections.abc import Sequence
from pathlib import Path

from services.ros2_bridge.config import (
    KEY_CONVENTIONS,
    BridgeConfig,
    RosKeys,
    ros_keys,
    ros_zenoh_options,
)
from services.ros2_bridge.ros_codec import RosCodec, RosCodecError, rotate_to_body
from shared.auth import AuthError, load_key
from shared.bus import Bus, BusError, Publisher, Sample, ZenohBus
from shared.clock import NS_PER_S
from shared.command_gate import CommandGate
from shared.config import load_config_file
from shared.messages import CodecError, LaserScan, Odometry, encode
from shared.service import ServiceContext, common_parser, run_service
from shared.zenoh_config import build_zenoh_config

__all__ = ["ROS_RETRY_S", "Bridge", "bridge", "main", "open_ros_bus"]

logger = logging.getLogger(__name__)

SERVICE = "ros2_bridge"
ROS_RETRY_S = 1.0
"""How often a ROS-side client retries while no router answers at ``ros_connect``."""
ROS_RETRY_LOG_EVERY = 30


def _hash_chunk(key: str) -> str:
    return key.rsplit("/", 1)[-1]


class Bridge:
    """The bridge's state and its four callbacks (they run on Zenoh's threads)."""

    def __init__(
        self,
        ctx: ServiceContext,
        *,
        config: BridgeConfig,
        command_key: bytes,
        scan_out: Publisher,
        odometry_out: Publisher,
        twist_out: Publisher,
        goal_out: Publisher | None = None,
    ) -> None:
        self._ctx = ctx
        self._config = config
        self._keys: RosKeys = ros_keys(config)
        self._codec = RosCodec(config.ros_distro)
        odom_frame = config.odom_frame_id or "odom"
        # The stack calls the robot's body "base_link" (a differential-drive planner's
        # commands); the robot may name it otherwise (base_footprint): the same frame.
        self._command_gate = CommandGate(
            command_key,
            key_expr=ctx.keys.cmd_vel,
            max_age_s=config.max_command_age_s,
            frames=(odom_frame, config.base_frame_id, "base_link"),
        )
        self._scan_out = scan_out
        self._odometry_out = odometry_out
        self._twist_out = twist_out
        self._goal_out = goal_out
        self._last_goal_seq = -1
        self._lock = threading.Lock()
        self._odometry: Odometry | None = None
        self._waiting_scan: LaserScan | None = None  # for an odometry to pair it with
        self._next_scan_seq = 0
        self._last_scan_stamp_ns: int | None = None
        self._max_odometry_lag_ns = round(config.max_odometry_lag_s * NS_PER_S)

    @property
    def ros_keys(self) -> RosKeys:
        return self._keys

    def _check_hash(self, key: str, expected: str | None, *, what: str) -> None:
        if expected is not None and _hash_chunk(key) != expected:
            raise RosCodecError(
                f"{what} type hash {_hash_chunk(key)!r} is not this bridge's {expected!r} "
                f"({self._config.ros_distro} definitions)"
            )

    def on_odometry(self, sample: Sample) -> None:
        try:
            self._check_hash(sample.key, self._keys.odometry_hash, what="Odometry")
            odometry = self._codec.decode_odometry(sample.payload, seq=0)
            frames = (self._config.odom_frame_id, self._config.base_frame_id)
            got = (odometry.frame_id, odometry.child_frame_id)
            for want, have in zip(frames, got, strict=True):
                if want and have != want:
                    raise RosCodecError(f"Odometry frames {got} are not the configured {frames}")
        except CodecError as error:
            self._ctx.counters.reject(sample.key, error)
            return
        self._ctx.counters.count_in()
        with self._lock:
            waiting = self._waiting_scan
            if waiting is not None and self._pairs(waiting, odometry):
                self._waiting_scan = None
                self._odometry = odometry
                self._forward(waiting, odometry)
                return
            if (
                waiting is not None
                and odometry.stamp_ns - waiting.stamp_ns > self._max_odometry_lag_ns
            ):
                # Odometry has moved past it: none to come can pair it any more.
                self._drop_waiting("the odometry since is too far after it")
            self._odometry = odometry

    def on_scan(self, sample: Sample) -> None:
        with self._lock:
            try:
                self._check_hash(sample.key, self._keys.scan_hash, what="LaserScan")
                scan = self._codec.decode_laser_scan(sample.payload, seq=self._next_scan_seq)
                want = self._config.laser_frame_id
                if want and scan.frame_id != want:
                    raise RosCodecError(f"LaserScan frame {scan.frame_id!r} is not {want!r}")
                last = self._last_scan_stamp_ns
                if last is not None and scan.stamp_ns <= last:
                    raise RosCodecError(
                        f"LaserScan stamp {scan.stamp_ns} ns not after the last, {last} ns"
                    )
            except CodecError as error:
                self._ctx.counters.reject(sample.key, error)
                return
            self._ctx.counters.count_in()
            self._last_scan_stamp_ns = scan.stamp_ns
            odometry = self._odometry
            if odometry is not None and self._pairs(scan, odometry):
                self._drop_waiting("a newer scan was paired first")
                self._forward(scan, odometry)
                return
            self._drop_waiting("a newer scan came first")
            self._waiting_scan = scan  # the next odometry may pair it

    def _pairs(self, scan: LaserScan, odometry: Odometry) -> bool:
        return abs(scan.stamp_ns - odometry.stamp_ns) <= self._max_odometry_lag_ns

    def _drop_waiting(self, why: str) -> None:
        waiting = self._waiting_scan
        if waiting is None:
            return
        self._waiting_scan = None
        if self._odometry is None:
            self._ctx.counters.fault("no_odometry", f"a scan with no odometry before it: {why}")
        else:
            lag_ms = (waiting.stamp_ns - self._odometry.stamp_ns) / 1e6
            self._ctx.counters.fault(
                "stale_odometry", f"a scan {lag_ms:.0f} ms from the latest odometry: {why}"
            )

    def _forward(self, scan: LaserScan, odometry: Odometry) -> None:
        """Scan and odometry out, both with the scan's seq (lock held)."""
        self._next_scan_seq += 1
        paired = dataclasses.replace(odometry, seq=scan.seq)
        self._ctx.publish(self._odometry_out, encode(paired))
        self._ctx.publish(self._scan_out, encode(scan))

    def on_goal(self, sample: Sample) -> None:
        with self._lock:
            seq = max(self._ctx.clock.wall_ns(), self._last_goal_seq + 1)
            try:
                self._check_hash(sample.key, self._keys.goal_hash, what="PoseStamped")
                goal = self._codec.decode_goal(sample.payload, seq=seq, source=SERVICE)
            except CodecError as error:
                self._ctx.counters.reject(sample.key, error)
                return
            self._last_goal_seq = seq
        self._ctx.counters.count_in()
        x, y = goal.position_m
        logger.info("goal from ROS: (%.2f, %.2f) m in %s, seq %d", x, y, goal.frame_id, seq)
        if self._goal_out is not None:
            self._ctx.publish(self._goal_out, encode(goal))

    def on_command(self, sample: Sample) -> None:
        try:
            # Seal, decode, frame (odometry or body), freshness, order (per supervisor epoch).
            twist = self._command_gate.check(sample.payload, wall_ns=self._ctx.clock.wall_ns())
            with self._lock:
                odometry = self._odometry
            vx, vy = twist.linear_mps[0], twist.linear_mps[1]
            odom_frame = self._config.odom_frame_id or "odom"
            if twist.frame_id == odom_frame and (vx, vy) != (0.0, 0.0):
                if odometry is None:
                    raise CodecError(f"Twist in {odom_frame!r}: no odometry yet to rotate by")
                vx, vy = rotate_to_body((vx, vy), yaw_rad=odometry.yaw_rad)
            payload = self._codec.encode_twist(
                linear_mps=(vx, vy, twist.linear_mps[2]), angular_radps=twist.angular_radps
            )
        except (AuthError, CodecError) as error:
            self._ctx.counters.reject(sample.key, error)
            return
        self._ctx.counters.count_in()
        self._ctx.publish(self._twist_out, payload)


def open_ros_bus(config: BridgeConfig, *, stop: threading.Event) -> Bus | None:
    """The ROS-side session (module doc), retried every :data:`ROS_RETRY_S` while no router
    answers at ``ros_connect``; None if ``stop`` is set first.

    Raises:
        ValueError: Zenoh refuses the configuration.
    """
    options = ros_zenoh_options(config)
    zenoh_config = build_zenoh_config(options)
    where = ", ".join(options.connect or ()) or "nowhere"
    attempts = 0
    while not stop.is_set():
        try:
            bus = ZenohBus(zenoh_config)
        except BusError as error:
            if attempts % ROS_RETRY_LOG_EVERY == 0:
                logger.warning(
                    "ROS side: no Zenoh router at %s yet (is rmw_zenohd or zenoh-bridge-ros2dds "
                    "running?), retrying every %.0f s: %s",
                    where,
                    ROS_RETRY_S,
                    error,
                )
            attempts += 1
            stop.wait(ROS_RETRY_S)
            continue
        listen = f", listening on {', '.join(options.listen)}" if options.listen else ""
        logger.info(
            "ROS side: %s of %s%s (plain Zenoh, outside pvonav's trust boundary)",
            config.ros_mode,
            where,
            listen,
        )
        return bus
    return None


def bridge(
    ctx: ServiceContext, *, config: BridgeConfig, key: bytes, ros_bus: Bus | None = None
) -> None:
    """The bridge's loop: open the ROS side (unless ``ros_bus`` is given), declare
    everything on both sides, say ready, serve until stopped."""
    keys = ros_keys(config)
    logger.info(
        "%s keys: scan %s, odometry %s, cmd_vel %s, goal %s",
        config.key_convention,
        keys.scan,
        keys.odometry,
        keys.cmd_vel,
        keys.goal,
    )
    ros = ros_bus if ros_bus is not None else open_ros_bus(config, stop=ctx.stop)
    if ros is None:
        return  # stopped before the ROS side answered
    with contextlib.ExitStack() as exits:
        if ros_bus is None:
            exits.enter_context(ros)
        scan_out = exits.enter_context(ctx.bus.publisher(ctx.keys.scan))
        odometry_out = exits.enter_context(ctx.bus.publisher(ctx.keys.odometry))
        goal_out = exits.enter_context(ctx.bus.publisher(ctx.keys.goal))
        twist_out = exits.enter_context(ros.publisher(keys.cmd_vel))
        state = Bridge(
            ctx,
            config=config,
            command_key=key,
            scan_out=scan_out,
            odometry_out=odometry_out,
            twist_out=twist_out,
            goal_out=goal_out,
        )
        exits.enter_context(ros.subscribe(keys.odometry, state.on_odometry))
        exits.enter_context(ros.subscribe(keys.scan, state.on_scan))
        exits.enter_context(ros.subscribe(keys.goal, state.on_goal))
        exits.enter_context(ctx.bus.subscribe(ctx.keys.cmd_vel, state.on_command))
        ctx.ready()
        ctx.stop.wait()


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument(
        "--command-key-file",
        type=Path,
        required=True,
        help="hex key shared with the supervisor; unsigned commands are not forwarded",
    )
    parser.add_argument("--key-convention", choices=KEY_CONVENTIONS, help="ROS-side key layout")
    parser.add_argument("--domain-id", type=int, help="override the ROS domain id")
    parser.add_argument("--namespace", help="override the robot's ROS namespace")
    parser.add_argument(
        "--ros-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="the ROS side's Zenoh router (rmw_zenohd, zenoh-bridge-ros2dds), e.g. "
        "tcp/127.0.0.1:7447; repeatable; replaces the config's ros_connect. A plain Zenoh "
        "session of its own, never the stack's router",
    )

    def prepare(args: argparse.Namespace) -> tuple[BridgeConfig, bytes]:
        overrides = {
            "key_convention": args.key_convention,
            "domain_id": args.domain_id,
            "namespace": args.namespace,
            "ros_connect": tuple(args.ros_connect) or None,
        }
        config = load_config_file(BridgeConfig, args.config, overrides=overrides)
        stack_side = set(args.connect) & set(config.ros_connect)
        if stack_side:
            raise ValueError(
                f"ros_connect {sorted(stack_side)} is the stack's router (--connect): the ROS "
                "side is a router of its own (rmw_zenohd, zenoh-bridge-ros2dds)"
            )
        build_zenoh_config(ros_zenoh_options(config))  # Zenoh's refusals at start, exit 2
        return config, load_key(args.command_key_file)

    def body(ctx: ServiceContext, prepared: tuple[BridgeConfig, bytes]) -> None:
        config, key = prepared
        bridge(ctx, config=config, key=key)

    return run_service(SERVICE, parser=parser, argv=argv, prepare=prepare, body=body)
