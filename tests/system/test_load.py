"""The estimator under a scan flood: it keeps the latest scan, never a queue.

One ``bof_estimator`` process runs alone (started by the launcher's
``Stack``); the test is its sensor (a session as the ``sensors`` identity,
sealing what it puts): it publishes realistic 360-beam scans of
the crossroad world, with their odometry, far faster than the scenario's
rate, for a bounded time, and listens to the grids that come back.

The rate is 40 times the scenario's (step 0.2 s: 200 Hz, not 5 Hz). Ten
times (50 Hz) does not overload the estimator on a 2-core machine: a step of
the 128 x 128 x 81 filter plus the grid's quantisation takes ~14 ms, so it
keeps up at 50 Hz and drops nothing once warm, which proves nothing about
keep-the-latest. At 200 Hz it must skip three scans in four.

A keep-the-latest estimator answers each time with the newest scan it has:
the distance between the scan a grid was built from and the newest scan
published stays small and does not grow, the scans it had no time for are
dropped (and counted), and its memory stays flat. A FIFO mailbox (64 deep)
would show a lag growing to ~64 scans within the first second of the flood.
"""

from __future__ import annotations

import re
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from services.launcher.stack import Stack, StackOptions
from services.sensor_sim.robot_io import scan_message
from services.sensor_sim.world import Scan, World
from shared.bus import Publisher, Sample
from shared.clock import NS_PER_S, Pacer, SystemClock
from shared.messages import CodecError, GridMsg, Odometry, decode, encode, quaternion_from_yaw
from shared.scenario import Scenario, load_scenario, with_overrides

from .conftest import identity_bus

pytestmark = pytest.mark.system

RATE_FACTOR = 40  # scans at 40 times the scenario's 1 / step_s (see the module doc)
FLOOD_S = 8.0
START_TIMEOUT_S = 30.0
WARM_UP_GRIDS = 3
DISTINCT_SCANS = 100  # 20 s of the world's motion, published round and round
# Bounds on the lag (newest scan published - scan a grid was built from), in scans.
MAX_LAG_SCANS = 20  # 100 ms at 200 Hz; a 64-deep FIFO sits at ~64
# A queue would fill its 64 slots within a second of the flood and break MAX_LAG_SCANS; the
# growth check catches a slower creep, with room for a loaded machine's slower steps.
LAG_GROWTH_SLACK_SCANS = 0.5 * MAX_LAG_SCANS
MAX_RSS_GROWTH_KB = 50 * 1024
RSS_BASELINE_S = 2.0
RSS_PERIOD_S = 0.25


@dataclass(slots=True)
class GridLog:
    """What the test heard of the grids (callbacks run on Zenoh's thread)."""

    newest_published_seq: int = -1
    flood_started_ns: int = 0
    # (seconds since the flood began, lag in scans, the grid's scan_seq), in arrival order
    arrivals: list[tuple[float, int, int]] = field(default_factory=list)
    rejected: list[str] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_grid(self, sample: Sample) -> None:
        received_ns = time.monotonic_ns()
        newest = self.newest_published_seq
        try:
            grid = decode(GridMsg, sample.payload)
        except CodecError as error:
            with self.cond:
                self.rejected.append(str(error))
            return
        with self.cond:
            elapsed_s = (received_ns - self.flood_started_ns) / NS_PER_S
            self.arrivals.append((elapsed_s, newest - grid.scan_seq, grid.scan_seq))
            self.cond.notify_all()

    def wait_for(self, count: int, *, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.arrivals) >= count, timeout=timeout_s)


class Sensor:
    """The estimator's laser and odometry: the crossroad from the robot's start."""

    def __init__(self, scenario: Scenario, *, scan_pub: Publisher, odometry_pub: Publisher) -> None:
        world = World(scenario, seed=scenario.seed)
        self._scans: list[Scan] = []
        for _ in range(DISTINCT_SCANS):  # drawn up front: publishing is encode and put only
            self._scans.append(world.scan())
            world.advance()
        x, y = (float(v) for v in world.robot_position_m)
        self._position_m = (x, y, 0.0)
        self._scan_time_s = scenario.planner.step_s
        self._scan_pub = scan_pub
        self._odometry_pub = odometry_pub

    def publish(self, *, seq: int, stamp_ns: int) -> None:
        odometry = Odometry(
            seq=seq,
            stamp_ns=stamp_ns,
            frame_id="odom",
            child_frame_id="base_link",
            position_m=self._position_m,
            orientation_xyzw=quaternion_from_yaw(0.0),
            linear_mps=(0.0, 0.0, 0.0),
            angular_radps=(0.0, 0.0, 0.0),
        )
        self._odometry_pub.put(encode(odometry))  # first: the scan finds its odometry
        scan = self._scans[seq % len(self._scans)]
        message = scan_message(scan, seq=seq, stamp_ns=stamp_ns, scan_time_s=self._scan_time_s)
        self._scan_pub.put(encode(message))


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS in /proc/{pid}/status")


def test_estimator_keeps_the_latest_scan_under_a_scan_flood(tmp_path: Path) -> None:
    scenario = with_overrides(load_scenario("crossroad"), input="sensor")
    nominal_hz = 1.0 / scenario.planner.step_s
    rate_hz = RATE_FACTOR * nominal_hz
    options = StackOptions(
        scenario=scenario,
        scenario_arg="crossroad",
        prefix=f"t{uuid.uuid4().hex[:8]}",
        run_dir=tmp_path,
    )
    log = GridLog()
    clock = SystemClock()
    rss_kb: list[tuple[float, int]] = []
    with Stack(options) as stack:
        assert stack.bus is not None
        keys = stack.keys
        with (
            stack.bus.subscribe(keys.grid, log.on_grid),
            # The test is the robot's sensor driver: it joins as the identity real sensor
            # publishers have, and seals what it publishes.
            identity_bus(stack, "sensors") as sensors,
            sensors.publisher(keys.scan) as scan_pub,
            sensors.publisher(keys.odometry) as odometry_pub,
        ):
            sensor = Sensor(scenario, scan_pub=scan_pub, odometry_pub=odometry_pub)
            estimator = stack.start("bof_estimator")
            assert stack.wait_alive(["bof_estimator"], timeout_s=START_TIMEOUT_S), (
                estimator.log_path.read_text()
            )
            pid = estimator.popen.pid
            # Warm up at the nominal rate until grids come back: torch's first steps are slow.
            seq = 0
            pacer = Pacer(1.0 / nominal_hz, clock=clock)
            while not log.wait_for(WARM_UP_GRIDS, timeout_s=0.0):
                assert seq < 10 * WARM_UP_GRIDS, "no grids at the nominal rate"
                sensor.publish(seq=seq, stamp_ns=clock.wall_ns())
                log.newest_published_seq = seq
                seq += 1
                pacer.wait_next()
            with log.cond:
                warm_grids = len(log.arrivals)
                log.flood_started_ns = clock.now_ns()
            first_flood_seq = seq
            published_s: list[float] = []  # when each flood scan went out, since the start
            end_ns = log.flood_started_ns + round(FLOOD_S * NS_PER_S)
            next_rss_ns = log.flood_started_ns
            pacer = Pacer(1.0 / rate_hz, clock=clock)
            while clock.now_ns() < end_ns:
                sensor.publish(seq=seq, stamp_ns=clock.wall_ns())
                log.newest_published_seq = seq
                seq += 1
                now_ns = clock.now_ns()
                published_s.append((now_ns - log.flood_started_ns) / NS_PER_S)
                if now_ns >= next_rss_ns:
                    rss_kb.append(((now_ns - log.flood_started_ns) / NS_PER_S, _rss_kb(pid)))
                    next_rss_ns += round(RSS_PERIOD_S * NS_PER_S)
                pacer.wait_next()
            flood_s = (clock.now_ns() - log.flood_started_ns) / NS_PER_S
            rss_kb.append((flood_s, _rss_kb(pid)))
            num_flood = seq - first_flood_seq
            assert estimator.popen.poll() is None, "the estimator died under load"
        exit_code = stack.stop("bof_estimator")
    assert exit_code == 0
    text = estimator.log_path.read_text()

    # The publisher kept most of the rate (the estimator manages ~70 Hz), else this proves
    # nothing about overload.
    assert num_flood >= 0.5 * rate_hz * FLOOD_S, f"{num_flood} scans in {flood_s:.1f} s"
    assert not log.rejected, log.rejected[:3]
    arrivals = log.arrivals[warm_grids:]
    assert len(arrivals) >= 2 * FLOOD_S, f"only {len(arrivals)} grids in {flood_s:.1f} s"
    scan_seqs = [s for _, _, s in log.arrivals]
    assert scan_seqs == sorted(set(scan_seqs)), "grids out of order or repeated"

    # No growing lag: grids are built from (nearly) the newest scan, the last second like
    # the first. Percentiles and medians, not maxima: a process descheduled for a few
    # hundred ms by a busy machine gives one late grid, a queue gives nothing but.
    lags = [lag for _, lag, _ in arrivals]
    lag_p95 = float(np.percentile(lags, 95))
    assert lag_p95 <= MAX_LAG_SCANS, f"lag p95 {lag_p95:.0f} scans; the first ones: {lags[:40]}"
    first = [lag for t, lag, _ in arrivals if t < 1.0]
    last = [lag for t, lag, _ in arrivals if t >= flood_s - 1.0]
    assert first and last, arrivals
    growth = float(np.median(last)) - float(np.median(first))
    assert growth <= LAG_GROWTH_SLACK_SCANS, (first, last)

    # It skipped, and skips all along: in each half of the flood, far fewer grids than scans.
    found = re.search(r"dropped (\d+) scans", text)
    assert found is not None, f"the estimator reported no dropped scans:\n{text}"
    dropped = int(found.group(1))
    assert dropped >= num_flood - len(arrivals) - 5, (dropped, num_flood, len(arrivals))
    half_s = flood_s / 2
    for lo, hi in ((0.0, half_s), (half_s, flood_s)):
        answered = sum(1 for t, _, _ in arrivals if lo <= t < hi)
        published = sum(1 for t in published_s if lo <= t < hi)
        assert answered < 0.8 * published, (
            f"{answered} grids for {published} scans in [{lo:.1f}, {hi:.1f}) s"
        )

    # Flat memory once the filter is warm.
    baseline = [kb for t, kb in rss_kb if t >= RSS_BASELINE_S]
    assert len(baseline) >= 2, rss_kb
    growth_kb = max(baseline) - baseline[0]
    assert growth_kb < MAX_RSS_GROWTH_KB, f"RSS grew by {growth_kb} kB: {rss_kb}"
