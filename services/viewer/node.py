"""``pvonav view``: a live Foxglove view of one robot's stack, optionally recorded to MCAP.

A Foxglove WebSocket server on 127.0.0.1 (``--port``, default 8765; open it
in Foxglove with "Open connection", ``ws://127.0.0.1:8765``) with these
channels (see :data:`services.viewer.channels.TOPICS`):

* ``/pvonav/grid`` (``foxglove.Grid``): P(Occ) and cluster labels;
* ``/pvonav/velocity_field`` (``foxglove.SceneUpdate``): mean velocity of
  occupied cells as arrows coloured by speed, subsampled;
* ``/pvonav/scan`` (``foxglove.LaserScan``), placed at the robot's odometry pose;
* ``/pvonav/trajectory`` (``foxglove.PosesInFrame``): the robot's path;
* ``/pvonav/route`` (``foxglove.PosesInFrame``, drawn like the trajectory): the
  planner's global route (published on ``planner/route`` with pvonav's control
  rule only, and only when it changes: the viewer sends the latest again every
  :data:`ROUTE_REFRESH_S`, so a Foxglove client that connects later still sees it);
* ``/pvonav/collision_map`` (``foxglove.Grid``, frame ``pvo_velocity``):
  ``P_{0:T}`` over the scenario's velocity window, recomputed from the latest
  grid at ``--collision-map-hz`` (needs ``--scenario``: proposals carry only
  the chosen velocity's numbers);
* ``/pvonav/supervisor_state`` and ``/pvonav/proposal`` (JSON).

``--record OUT.mcap`` writes the same channels, with their Foxglove schemas.
Needs the optional ``foxglove-sdk`` (``pip install pvonav[viz]``); without
it the command exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from shared.bus import Bus, BusError, Subscriber, ZenohBus
from shared.clock import NS_PER_S, Pacer, SystemClock
from shared.keys import Keys
from shared.logs import init_logging
from shared.messages import (
    CodecError,
    GridMsg,
    LaserScan,
    MessageBase,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
    decode,
)
from shared.service import Counters, StopSignals, limit_torch_threads
from shared.zenoh_config import (
    ZenohOptions,
    add_zenoh_arguments,
    build_zenoh_config,
    zenoh_options_from_args,
)

if TYPE_CHECKING:
    from shared.scenario import Scenario

__all__ = ["ViewerOptions", "add_parser", "cmd", "main", "run_viewer"]

logger = logging.getLogger(__name__)

_M = TypeVar("_M", bound=MessageBase)

SERVICE = "viewer"
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
DESCRIPTION = (
    "A live Foxglove view of one robot's stack (grid, velocity field, scan, trajectory, "
    "route, collision map over velocities, supervisor state) on a WebSocket server on "
    "127.0.0.1, optionally recorded to MCAP. Needs pvonav[viz]."
)
MISSING_SDK = "pvonav view needs foxglove-sdk: install pvonav[viz] (pip install 'pvonav[viz]')"
TRAJECTORY_MIN_STEP_M = 0.01
ROUTE_REFRESH_S = 1.0
ODOMETRY_MAILBOX = 256


def foxglove_available() -> bool:
    """Whether the optional ``foxglove-sdk`` is installed."""
    return importlib.util.find_spec("foxglove") is not None


@dataclass(frozen=True, slots=True, kw_only=True)
class ViewerOptions:
    """What the viewer serves.

    Attributes:
        keys: the robot's keys.
        zenoh: how to join the stack.
        port: WebSocket port on 127.0.0.1 (0: any free one; the log says which).
        record_path: MCAP file to write (must not exist), or None.
        scenario: for the collision map's velocity window; None: no map.
        publish_hz: how often the latest of each input is converted and sent.
        collision_map_hz: how often the map is recomputed.
        arrow_stride_cells: one arrow per this many world cells per axis.
        max_trajectory_poses: the oldest poses are dropped past this.
    """

    keys: Keys
    zenoh: ZenohOptions
    port: int = 8765
    record_path: Path | None = None
    scenario: Scenario | None = None
    publish_hz: float = 10.0
    collision_map_hz: float = 2.0
    arrow_stride_cells: int = 2
    max_trajectory_poses: int = 5000

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in [0, 65535], got {self.port}")
        for name in ("publish_hz", "collision_map_hz"):
            value = getattr(self, name)
            if not 0.0 < value <= 100.0:
                raise ValueError(f"--{name.replace('_', '-')} must be in (0, 100], got {value}")
        if self.arrow_stride_cells < 1:
            raise ValueError(f"--arrow-stride-cells must be >= 1, got {self.arrow_stride_cells}")
        if self.max_trajectory_poses < 2:
            raise ValueError(f"max_trajectory_poses must be >= 2, got {self.max_trajectory_poses}")
        if self.record_path is not None and self.record_path.exists():
            raise ValueError(
                f"--record {self.record_path}: the file exists (refusing to overwrite)"
            )


# --- arguments -------------------------------------------------------------------------


def _add_viewer_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1")
    parser.add_argument("--record", type=Path, metavar="OUT.mcap", help="also write an MCAP file")
    parser.add_argument(
        "--scenario",
        help="scenario name or TOML path: its velocity window for the collision map "
        "(without it, no map)",
    )
    parser.add_argument("--publish-hz", type=float, default=10.0, help="view update rate")
    parser.add_argument(
        "--collision-map-hz", type=float, default=2.0, help="collision map recompute rate"
    )
    parser.add_argument(
        "--arrow-stride-cells", type=int, default=2, help="one velocity arrow per N cells per axis"
    )


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The ``pvonav view`` sub-command."""
    p = sub.add_parser(
        "view",
        help="live Foxglove view of a running stack (needs pvonav[viz])",
        description=DESCRIPTION,
    )
    p.add_argument("--robot", default="r0", help="robot name in the keys (default r0)")
    p.add_argument("--prefix", default="pvonav", help="key prefix (default pvonav)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the collision map")
    _add_viewer_arguments(p)
    add_zenoh_arguments(p)
    p.set_defaults(mode="client")


def _options_from_args(args: argparse.Namespace) -> ViewerOptions:
    scenario = None
    if args.scenario is not None:
        from shared.scenario import load_scenario  # noqa: PLC0415

        scenario = load_scenario(args.scenario)
    return ViewerOptions(
        keys=Keys(prefix=args.prefix, robot=args.robot),
        zenoh=zenoh_options_from_args(args),
        port=args.port,
        record_path=args.record,
        scenario=scenario,
        publish_hz=args.publish_hz,
        collision_map_hz=args.collision_map_hz,
        arrow_stride_cells=args.arrow_stride_cells,
    )


def cmd(args: argparse.Namespace) -> int:
    """Run ``pvonav view``: 0 after a clean stop, 2 without foxglove-sdk or on bad input."""
    if not foxglove_available():
        print(MISSING_SDK, file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        options = _options_from_args(args)
        if options.scenario is not None:
            limit_torch_threads(args.threads)
    except ValueError as error:  # ScenarioError is a ValueError
        print(f"pvonav view: refused: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run_viewer(options)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.viewer``: the service's flags (as the launcher passes them)."""
    from shared.service import common_parser  # noqa: PLC0415

    parser = common_parser(SERVICE, description=DESCRIPTION)
    _add_viewer_arguments(parser)
    args = parser.parse_args(argv)
    init_logging(SERVICE, level=str(args.log_level).upper())
    if not foxglove_available():
        logger.error("%s", MISSING_SDK)
        return EXIT_BAD_INPUT
    try:
        options = _options_from_args(args)
        if options.scenario is not None:
            limit_torch_threads(args.threads)
    except ValueError as error:
        logger.error("refused configuration: %s", error)
        return EXIT_BAD_INPUT
    return run_viewer(options)


# --- the view --------------------------------------------------------------------------


class _Channels:
    """The Foxglove channels of one view, on their own context."""

    def __init__(self) -> None:
        import foxglove  # noqa: PLC0415
        from foxglove.channels import (  # noqa: PLC0415
            GridChannel,
            LaserScanChannel,
            PosesInFrameChannel,
            SceneUpdateChannel,
        )

        from services.viewer import channels as conv  # noqa: PLC0415

        self.context = foxglove.Context()
        t = conv.TOPICS
        ctx = self.context
        self.grid = GridChannel(t["grid"], context=ctx)
        self.velocity_field = SceneUpdateChannel(t["velocity_field"], context=ctx)
        self.scan = LaserScanChannel(t["scan"], context=ctx)
        self.trajectory = PosesInFrameChannel(t["trajectory"], context=ctx)
        self.route = PosesInFrameChannel(t["route"], context=ctx)
        self.collision_map = GridChannel(t["collision_map"], context=ctx)
        self.supervisor_state = foxglove.Channel(
            t["supervisor_state"], schema=conv.json_schema_of(SupervisorState), context=ctx
        )
        self.proposal = foxglove.Channel(
            t["proposal"], schema=conv.json_schema_of(Proposal), context=ctx
        )


class _View:
    """Converts the newest input of each kind and logs it on its channel."""

    def __init__(self, options: ViewerOptions, *, channels: _Channels, counters: Counters) -> None:
        from services.viewer import channels as conv  # noqa: PLC0415

        self._conv = conv
        self._options = options
        self._ch = channels
        self._counters = counters
        self._odometry: Odometry | None = None
        self._positions: deque[tuple[float, float, float]] = deque(
            maxlen=options.max_trajectory_poses
        )
        self._trajectory_changed = False
        self._route: RouteMsg | None = None
        self._route_logged_ns: int | None = None  # monotonic
        self._latest_grid: GridMsg | None = None
        self._grid_lock = threading.Lock()
        self._grid_ready = threading.Condition(self._grid_lock)
        self._grid_version = 0

    def _decode(
        self, message_type: type[_M], subscriber: Subscriber, sample_payload: bytes
    ) -> _M | None:
        try:
            message = decode(message_type, sample_payload)
        except CodecError as error:
            self._counters.reject(subscriber.key_expr, error)
            return None
        self._counters.count_in()
        return message

    def on_odometry(self, subscriber: Subscriber) -> None:
        while (sample := subscriber.recv(0.0)) is not None:
            odometry = self._decode(Odometry, subscriber, sample.payload)
            if odometry is None:
                continue
            self._odometry = odometry
            x, y, _z = odometry.position_m
            last = self._positions[-1] if self._positions else None
            if last is None or np.hypot(x - last[0], y - last[1]) >= TRAJECTORY_MIN_STEP_M:
                self._positions.append((x, y, odometry.yaw_rad))
                self._trajectory_changed = True

    def publish_trajectory(self, now_ns: int) -> None:
        if not self._trajectory_changed:
            return
        path = np.asarray(self._positions, dtype=np.float64)  # [P, 3]
        self._ch.trajectory.log(
            self._conv.trajectory(path[:, :2], yaws_rad=path[:, 2], stamp_ns=now_ns),
            log_time=now_ns,
        )
        self._trajectory_changed = False
        self._counters.count_out()

    def on_route(self, subscriber: Subscriber, now_ns: int, *, monotonic_ns: int) -> None:
        """Log a new route at once, and the held one again every :data:`ROUTE_REFRESH_S`
        (the planner sends it only when it changes)."""
        sample = subscriber.latest()
        if sample is not None:
            route = self._decode(RouteMsg, subscriber, sample.payload)
            if route is not None:
                self._route = route
                self._route_logged_ns = None
        if self._route is None:
            return
        refresh_ns = round(ROUTE_REFRESH_S * NS_PER_S)
        if self._route_logged_ns is not None and monotonic_ns - self._route_logged_ns < refresh_ns:
            return
        self._ch.route.log(self._conv.route(self._route), log_time=now_ns)
        self._route_logged_ns = monotonic_ns
        self._counters.count_out()

    def on_grid(self, subscriber: Subscriber, now_ns: int) -> None:
        sample = subscriber.latest()
        if sample is None:
            return
        grid = self._decode(GridMsg, subscriber, sample.payload)
        if grid is None:
            return
        conv = self._conv
        self._ch.grid.log(conv.occupancy_grid(grid), log_time=now_ns)
        arrows = conv.velocity_arrows(grid, stride_cells=self._options.arrow_stride_cells)
        self._ch.velocity_field.log(
            conv.velocity_scene(arrows, stamp_ns=grid.stamp_ns), log_time=now_ns
        )
        self._counters.count_out(2)
        with self._grid_ready:
            self._latest_grid = grid
            self._grid_version += 1
            self._grid_ready.notify_all()

    def on_scan(self, subscriber: Subscriber, now_ns: int) -> None:
        sample = subscriber.latest()
        if sample is None:
            return
        scan = self._decode(LaserScan, subscriber, sample.payload)
        if scan is None or self._odometry is None:
            return  # no pose to place it at yet
        self._ch.scan.log(self._conv.laser_scan(scan, robot=self._odometry), log_time=now_ns)
        self._counters.count_out()

    def on_json(
        self,
        subscriber: Subscriber,
        message_type: type[SupervisorState] | type[Proposal],
        now_ns: int,
    ) -> None:
        sample = subscriber.latest()
        if sample is None:
            return
        message = self._decode(message_type, subscriber, sample.payload)
        if message is None:
            return
        channel = (
            self._ch.supervisor_state if message_type is SupervisorState else self._ch.proposal
        )
        channel.log(json.dumps(self._conv.message_json(message)), log_time=now_ns)
        self._counters.count_out()

    def collision_maps(self, stop: threading.Event) -> None:
        """Worker: the collision map of the newest grid, at most ``collision_map_hz``."""
        scenario = self._options.scenario
        if scenario is None:
            return
        window = self._conv.velocity_window(scenario)
        period_s = 1.0 / self._options.collision_map_hz
        seen = 0
        while not stop.is_set():
            with self._grid_ready:
                self._wait_for_grid(newer_than=seen, stop=stop, timeout_s=period_s)
                grid, seen = self._latest_grid, self._grid_version
            if grid is None or stop.is_set():
                continue
            started = time.monotonic()
            try:
                cmap = self._conv.collision_map(grid, window=window)
            except ValueError as error:  # a grid that does not fit the scenario's window
                self._counters.fault("collision_map", str(error))
            else:
                self._ch.collision_map.log(
                    self._conv.collision_map_grid(cmap), log_time=time.time_ns()
                )
                self._counters.count_out()
            stop.wait(max(0.0, period_s - (time.monotonic() - started)))

    def _wait_for_grid(self, *, newer_than: int, stop: threading.Event, timeout_s: float) -> None:
        """Wait (holding ``_grid_ready``) for a grid newer than version ``newer_than``."""
        self._grid_ready.wait_for(
            lambda: self._grid_version != newer_than or stop.is_set(), timeout=timeout_s
        )

    def wake(self) -> None:
        with self._grid_ready:
            self._grid_ready.notify_all()


@contextmanager
def _sinks(options: ViewerOptions, channels: _Channels) -> Iterator[int]:
    """The WebSocket server (and the MCAP writer); yields the server's port."""
    import foxglove  # noqa: PLC0415

    with ExitStack() as stack:
        writer = None
        if options.record_path is not None:
            options.record_path.parent.mkdir(parents=True, exist_ok=True)
            writer = foxglove.open_mcap(options.record_path, context=channels.context)
            stack.callback(writer.close)
        server = foxglove.start_server(
            name=f"pvonav {options.keys.root}",
            host="127.0.0.1",
            port=options.port,
            context=channels.context,
        )
        stack.callback(server.stop)
        logger.info("Foxglove WebSocket server on ws://127.0.0.1:%d", server.port)
        if writer is not None:
            logger.info("recording to %s", options.record_path)
        yield server.port


def run_viewer(options: ViewerOptions, *, bus: Bus | None = None) -> int:
    """Serve the view until SIGINT/SIGTERM: 0 after a clean stop, 1 when the bus or the
    WebSocket port cannot be had."""
    try:
        return _serve(options, bus=bus)
    except BusError as error:
        logger.error("cannot join the stack: %s", error)
    except RuntimeError as error:  # foxglove-sdk: port taken, MCAP file not writable
        logger.error("cannot serve the view: %s", error)
    return EXIT_FAILED


def _serve(options: ViewerOptions, *, bus: Bus | None) -> int:
    clock = SystemClock()
    stop = threading.Event()
    counters = Counters(service=SERVICE, clock=clock)
    keys = options.keys
    channels = _Channels()
    view = _View(options, channels=channels, counters=counters)
    logger.info("viewing %s (collision map: %s)", keys.root, "on" if options.scenario else "off")
    worker = threading.Thread(target=view.collision_maps, args=(stop,), name="collision_map")
    with ExitStack() as stack:
        stack.enter_context(StopSignals(stop))
        if bus is None:
            bus = stack.enter_context(ZenohBus(build_zenoh_config(options.zenoh)))
        stack.enter_context(_sinks(options, channels))
        grid = stack.enter_context(bus.subscriber(keys.grid, latest_only=True))
        scan = stack.enter_context(bus.subscriber(keys.scan, latest_only=True))
        odometry = stack.enter_context(bus.subscriber(keys.odometry, capacity=ODOMETRY_MAILBOX))
        state = stack.enter_context(bus.subscriber(keys.supervisor_state, latest_only=True))
        proposal = stack.enter_context(bus.subscriber(keys.proposal, latest_only=True))
        route = stack.enter_context(bus.subscriber(keys.route, latest_only=True))
        stack.enter_context(bus.declare_liveliness(keys.liveliness(SERVICE)))
        worker.start()
        try:
            pacer = Pacer(1.0 / options.publish_hz, clock=clock)
            while pacer.wait_next(stop=stop):
                if pacer.last_overrun is not None:
                    late_ms = pacer.last_overrun.late_ns / 1e6
                    counters.fault("overrun", f"view update {late_ms:.0f} ms late")
                now_ns = clock.wall_ns()
                view.on_odometry(odometry)
                view.on_grid(grid, now_ns)
                view.on_scan(scan, now_ns)
                view.publish_trajectory(now_ns)
                view.on_route(route, now_ns, monotonic_ns=clock.now_ns())
                view.on_json(state, SupervisorState, now_ns)
                view.on_json(proposal, Proposal, now_ns)
        finally:
            stop.set()
            view.wake()
            worker.join()
    logger.info(
        "stopped (in %d, out %d, rejected %d, faults %d)",
        counters.messages_in,
        counters.messages_out,
        counters.rejected,
        counters.faults,
    )
    return EXIT_OK
