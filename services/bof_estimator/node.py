"""The estimator as a service: laser scans and odometry in, the dynamic grid out.

Scans are read keep-the-latest (a Zenoh ring of one): when scans come faster
than the filter runs, the estimator works on the newest one and the older
ones are dropped and counted, never queued. Each scan is paired with the
odometry of the same ``seq`` (waiting ``odometry_wait_s`` for it), else the
latest odometry. Scans whose ``seq`` does not increase are refused.
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections import OrderedDict
from collections.abc import Sequence

import torch

from services.bof_estimator.config import EstimatorConfig
from services.bof_estimator.filter import BayesianOccupancyFilter
from shared.bus import Sample
from shared.clock import NS_PER_S
from shared.config import load_config_file
from shared.devices import usable_device
from shared.messages import CodecError, GridMsg, LaserScan, Odometry, decode, encode
from shared.ordering import SeqBaseline
from shared.scenario import Scenario, load_scenario
from shared.service import ServiceContext, common_parser, run_service

__all__ = ["OdometryBook", "main"]

logger = logging.getLogger(__name__)

SERVICE = "bof_estimator"
_ODOMETRY_KEPT = 64


class OdometryBook:
    """The latest odometry messages by ``seq`` (callbacks on Zenoh's thread write it)."""

    def __init__(self, ctx: ServiceContext) -> None:
        self._ctx = ctx
        self._cond = threading.Condition()
        self._by_seq: OrderedDict[int, Odometry] = OrderedDict()
        self._latest: Odometry | None = None

    def offer(self, sample: Sample) -> None:
        try:
            odometry = decode(Odometry, sample.payload)
        except CodecError as error:
            self._ctx.counters.reject(sample.key, error)
            return
        self._ctx.counters.count_in()
        with self._cond:
            if self._latest is not None and odometry.seq <= self._latest.seq:
                pass  # an older one arriving late: keep it by seq, not as the latest
            else:
                self._latest = odometry
            self._by_seq[odometry.seq] = odometry
            while len(self._by_seq) > _ODOMETRY_KEPT:
                self._by_seq.popitem(last=False)
            self._cond.notify_all()

    def for_seq(self, seq: int, *, wait_s: float) -> Odometry | None:
        """The odometry of ``seq`` if it comes within ``wait_s``, else the latest."""
        deadline_ns = self._ctx.clock.now_ns() + round(wait_s * NS_PER_S)
        with self._cond:
            while seq not in self._by_seq:
                remaining_s = (deadline_ns - self._ctx.clock.now_ns()) / NS_PER_S
                if remaining_s <= 0:
                    return self._latest
                self._cond.wait(remaining_s)
            return self._by_seq[seq]


def estimate(ctx: ServiceContext, *, scenario: Scenario, config: EstimatorConfig) -> None:
    """The estimator's loop (see the module doc)."""
    bof = BayesianOccupancyFilter(
        scenario.geometry,
        config.params(),
        robot_radius_m=scenario.robot.radius_m,
        device=config.device,
    )
    odometry = OdometryBook(ctx)
    scan_order = SeqBaseline("LaserScan.seq")
    grid_seq = 0
    with (
        ctx.bus.subscriber(ctx.keys.scan, latest_only=True) as scans,
        ctx.bus.subscribe(ctx.keys.odometry, odometry.offer),
        ctx.bus.publisher(
            ctx.keys.grid, block_when_congested=config.block_grid_when_congested
        ) as grid_pub,
        torch.inference_mode(),
    ):
        ctx.ready()
        while not ctx.stop.is_set():
            sample = scans.recv(timeout_s=0.1)
            if sample is None:
                continue
            try:
                scan = decode(LaserScan, sample.payload)
                scan_order.check(scan.seq, sample.origin)
            except CodecError as error:
                ctx.counters.reject(sample.key, error)
                continue
            ctx.counters.count_in()
            pose = odometry.for_seq(scan.seq, wait_s=config.odometry_wait_s)
            if pose is None:
                ctx.counters.fault("no_odometry", f"scan {scan.seq} has no odometry yet")
                continue
            scan_order.accept(scan.seq, sample.origin)
            position = (pose.position_m[0], pose.position_m[1])
            grid = bof.step(
                ranges_m=scan.ranges_m,
                angle_min_rad=scan.angle_min_rad,
                angle_increment_rad=scan.angle_increment_rad,
                range_min_m=scan.range_min_m,
                range_max_m=scan.range_max_m,
                robot_position_m=position,
                robot_yaw_rad=pose.yaw_rad,
            )
            message = GridMsg.from_grid(
                grid,
                seq=grid_seq,
                stamp_ns=ctx.clock.wall_ns(),
                robot_position_m=position,
                robot_yaw_rad=pose.yaw_rad,
                robot_velocity_mps=pose.planar_velocity_world_mps(),
                robot_angular_radps=pose.angular_radps[2],
                scan_seq=scan.seq,
                scan_stamp_ns=scan.stamp_ns,
            )
            try:
                payload = encode(message)
            except CodecError as error:
                # A grid the wire cannot carry (over GridMsg's size limit): a fault of this
                # service's configuration, counted and logged; the filter goes on.
                ctx.counters.fault("grid_not_encodable", str(error))
                continue
            ctx.publish(grid_pub, payload)
            grid_seq += 1
        if scans.num_dropped:
            logger.info("dropped %d scans the filter could not keep up with", scans.num_dropped)


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument(
        "--scenario",
        default="crossroad",
        help="scenario (name or TOML path) giving the grid geometry and the robot's radius",
    )
    parser.add_argument("--device", help="override the torch device (e.g. cpu, cuda)")
    parser.add_argument(
        "--grid-congestion",
        choices=("drop", "block"),
        help="on a congested link, drop the grid (realtime) or wait (lockstep)",
    )

    def prepare(args: argparse.Namespace) -> tuple[Scenario, EstimatorConfig]:
        block = None if args.grid_congestion is None else args.grid_congestion == "block"
        config = load_config_file(
            EstimatorConfig,
            args.config,
            overrides={"device": args.device, "block_grid_when_congested": block},
        )
        # A device this machine lacks is refused here (exit 2), not by a traceback once
        # the filter first touches it.
        given = "--device" if args.device is not None else f"{args.config or 'defaults'}: device"
        usable_device(config.device, option=given)
        return load_scenario(args.scenario), config

    def body(ctx: ServiceContext, prepared: tuple[Scenario, EstimatorConfig]) -> None:
        scenario, config = prepared
        estimate(ctx, scenario=scenario, config=config)

    return run_service(
        SERVICE, parser=parser, argv=argv, prepare=prepare, body=body, uses_torch=True
    )
