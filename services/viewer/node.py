"""``pvonav view``: a live Foxglove view of one robot's stack, optionally recorded to MCAP.

A Foxglove WebSocket server on 127.0.0.1 (``--port``, default 8765). It starts
at once and prints where to open it::

    pvonav view: open ws://127.0.0.1:8765 in Foxglove (Open connection > Foxglove WebSocket)

then joins the stack; a viewer started before the stack waits for it (it says
so once) until Ctrl-C. Its channels (see
:data:`shared.viz.channels.CHANNELS`), converted by the same
:class:`shared.viz.channels.Scene` that ``pvonav record`` uses:

* ``/pvonav/grid`` (``foxglove.Grid``): P(Occ) and cluster labels;
* ``/pvonav/velocity_field`` (``foxglove.SceneUpdate``): mean velocity of
  occupied cells as arrows coloured by speed, subsampled;
* ``/pvonav/scan`` (``foxglove.LaserScan``), placed at the robot's odometry pose;
* ``/pvonav/pose`` (``foxglove.PoseInFrame``) and ``/pvonav/tf``
  (``foxglove.FrameTransform``, ``odom -> base_link``): the robot;
* ``/pvonav/trajectory`` (``foxglove.PosesInFrame``): the robot's path;
* ``/pvonav/route`` (``foxglove.PosesInFrame``, drawn like the trajectory): the
  planner's global route, and ``/pvonav/goal`` (``foxglove.SceneUpdate``): a
  marker at the goal followed (from ``nav/goal`` and ``nav/status``). Both are
  sent when they change and the latest again every :data:`HELD_REFRESH_S`, so
  a Foxglove client that connects later still sees them;
* ``/pvonav/collision_map`` (``foxglove.Grid``, frame ``pvo_velocity``):
  ``P_{0:T}`` over the scenario's velocity window, recomputed from the latest
  grid at ``--collision-map-hz`` (needs ``--scenario``: proposals carry only
  the chosen velocity's numbers);
* ``/pvonav/supervisor_state``, ``/pvonav/proposal`` and ``/pvonav/nav_status``
  (JSON), and ``/pvonav/log`` (``foxglove.Log``): a line on every change of the
  supervisor's or the navigation's state.

WebSocket subprotocols: foxglove-sdk's server accepts exactly one,
:data:`SUBPROTOCOL` (``foxglove.sdk.v1``); the SDK has no option for another
(its handshake compares the client's list with that one constant). The
Foxglove app, Lichtblick 1.22.1 and later (they offer ``foxglove.sdk.v1``
beside ``foxglove.websocket.v1``) and any client that offers
``foxglove.sdk.v1`` connect; the protocol is the same as
``foxglove.websocket.v1`` under a new name. A client that offers only
``foxglove.websocket.v1`` (Lichtblick before 1.22.1, ``@foxglove/ws-protocol``'s
``FoxgloveClient`` built with its default ``SUPPORTED_SUBPROTOCOL``) is refused
with HTTP 400: give such a client ``["foxglove.sdk.v1"]`` (ws-protocol 0.7.5
and later accept it), or upgrade Lichtblick.

``--record OUT.mcap`` writes the same channels, with their Foxglove schemas.
Needs the optional ``foxglove-sdk`` (``pip install pvonav[viz]``); without
it the command exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from typing import TYPE_CHECKING, TypeVar

from services.viewer.config import ViewerOptions, add_viewer_arguments, options_from_args
from shared.bus import Bus, BusError, Subscriber, ZenohBus
from shared.clock import NS_PER_S, Pacer, SystemClock
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.logs import init_logging
from shared.messages import (
    CodecError,
    Goal,
    GridMsg,
    LaserScan,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    SupervisorState,
    decode,
)
from shared.secure_bus import SecureBus
from shared.service import Counters, StopSignals, limit_torch_threads
from shared.tool_bus import DEFAULT_ENDPOINT, add_trust_arguments, find_credentials
from shared.trust import zenoh_settings
from shared.viz import foxglove_available
from shared.zenoh_config import ZenohOptions, add_zenoh_arguments, build_zenoh_config

if TYPE_CHECKING:
    from shared.viz.channels import Out

__all__ = [
    "SUBPROTOCOL",
    "add_parser",
    "cmd",
    "main",
    "run_viewer",
]

logger = logging.getLogger(__name__)

_M = TypeVar("_M", bound=Message)

SERVICE = "viewer"
# What foxglove-sdk's WebSocket server accepts (fixed in the SDK: see the module doc).
SUBPROTOCOL = "foxglove.sdk.v1"
DESCRIPTION = (
    "A live Foxglove view of one robot's stack (grid, velocity field, scan, pose, trajectory, "
    "route, goal, collision map over velocities, supervisor and navigation state) on a "
    "WebSocket server on 127.0.0.1, optionally recorded to MCAP. Waits for the stack if it "
    f"is not up yet. Speaks the WebSocket subprotocol {SUBPROTOCOL} (the Foxglove app, "
    "Lichtblick 1.22.1 or later). Needs pvonav[viz]."
)
MISSING_SDK = "pvonav view needs foxglove-sdk: install pvonav[viz] (pip install 'pvonav[viz]')"
TRAJECTORY_MIN_STEP_M = 0.01
HELD_REFRESH_S = 1.0
# Channels whose latest message is sent again every HELD_REFRESH_S (they change seldom).
HELD_CHANNELS = frozenset({"route", "goal"})
ODOMETRY_MAILBOX = 256
BUS_RETRY_S = 1.0

Announce = Callable[[str], None]


# --- arguments -------------------------------------------------------------------------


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
    add_viewer_arguments(p)
    add_zenoh_arguments(p)
    add_trust_arguments(p, identity="viewer")
    p.set_defaults(mode="client")


def _print_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def cmd(args: argparse.Namespace) -> int:
    """Run ``pvonav view``: 0 after a clean stop, 2 without foxglove-sdk or on bad input."""
    if not foxglove_available():
        print(MISSING_SDK, file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        options = options_from_args(args)
        if options.scenario is not None:
            limit_torch_threads(args.threads)
    except ValueError as error:  # ScenarioError is a ValueError
        print(f"pvonav view: refused: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return run_viewer(options, announce=_print_line)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.viewer``: the service's flags (as the launcher passes them)."""
    from shared.service import common_parser  # noqa: PLC0415

    parser = common_parser(SERVICE, description=DESCRIPTION)
    add_viewer_arguments(parser)
    args = parser.parse_args(argv)
    init_logging(SERVICE, level=str(args.log_level).upper())
    if not foxglove_available():
        logger.error("%s", MISSING_SDK)
        return EXIT_BAD_INPUT
    try:
        options = options_from_args(args)
        if options.scenario is not None:
            limit_torch_threads(args.threads)
    except ValueError as error:
        logger.error("refused configuration: %s", error)
        return EXIT_BAD_INPUT
    return run_viewer(options)


# --- the view --------------------------------------------------------------------------


class _Channels:
    """The Foxglove channels of one view (every one of ``CHANNELS``), on their own context."""

    def __init__(self) -> None:
        import foxglove  # noqa: PLC0415

        from shared.viz.channels import CHANNELS  # noqa: PLC0415

        self.context = foxglove.Context()
        self._by_name = {
            name: foxglove.Channel(
                c.topic,
                schema=foxglove.Schema(
                    name=c.schema_name, encoding=c.schema_encoding, data=c.schema_data
                ),
                message_encoding=c.message_encoding,
                context=self.context,
            )
            for name, c in CHANNELS.items()
        }

    def log(self, out: Out, *, log_time: int) -> None:
        self._by_name[out.channel].log(out.payload(), log_time=log_time)


class _View:
    """Converts the newest input of each kind (:class:`~shared.viz.channels.Scene`) and
    logs it on its channel."""

    def __init__(self, options: ViewerOptions, *, channels: _Channels, counters: Counters) -> None:
        from shared.viz.channels import Scene  # noqa: PLC0415

        self._options = options
        self._ch = channels
        self._counters = counters
        self._scene = Scene(
            arrow_stride_cells=options.arrow_stride_cells,
            max_trajectory_poses=options.max_trajectory_poses,
            trajectory_min_step_m=TRAJECTORY_MIN_STEP_M,
        )
        self._held: dict[str, tuple[Out, int]] = {}  # channel -> (latest, monotonic ns logged)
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

    def _log(self, outs: Sequence[Out], now_ns: int, *, monotonic_ns: int) -> None:
        for out in outs:
            self._ch.log(out, log_time=now_ns)
            if out.channel in HELD_CHANNELS:
                self._held[out.channel] = (out, monotonic_ns)
        self._counters.count_out(len(outs))

    def on_odometry(self, subscriber: Subscriber, now_ns: int, *, monotonic_ns: int) -> None:
        """Every pending odometry grows the path; the newest one's pose goes out."""
        outs: list[Out] = []
        while (sample := subscriber.recv(0.0)) is not None:
            odometry = self._decode(Odometry, subscriber, sample.payload)
            if odometry is not None:
                outs = self._scene.odometry(odometry)
        self._log(outs, now_ns, monotonic_ns=monotonic_ns)

    def publish_trajectory(self, now_ns: int, *, monotonic_ns: int) -> None:
        self._log(self._scene.trajectory(stamp_ns=now_ns), now_ns, monotonic_ns=monotonic_ns)

    def on_latest(
        self, subscriber: Subscriber, message_type: type[Message], now_ns: int, *, monotonic_ns: int
    ) -> None:
        """The newest pending message of ``subscriber``, converted and logged."""
        sample = subscriber.latest()
        if sample is None:
            return
        message = self._decode(message_type, subscriber, sample.payload)
        if message is None:
            return
        self._log(self._scene.convert(message), now_ns, monotonic_ns=monotonic_ns)
        if isinstance(message, GridMsg):
            with self._grid_ready:
                self._latest_grid = message
                self._grid_version += 1
                self._grid_ready.notify_all()

    def refresh_held(self, now_ns: int, *, monotonic_ns: int) -> None:
        """Log the held route and goal again once :data:`HELD_REFRESH_S` has passed (they are
        sent on change only: a client that connects later would not see them)."""
        refresh_ns = round(HELD_REFRESH_S * NS_PER_S)
        due = [
            out for out, logged_ns in self._held.values() if monotonic_ns - logged_ns >= refresh_ns
        ]
        self._log(due, now_ns, monotonic_ns=monotonic_ns)

    def collision_maps(self, stop: threading.Event) -> None:
        """Worker: the collision map of the newest grid, at most ``collision_map_hz``."""
        scenario = self._options.scenario
        if scenario is None:
            return
        from services.viewer import collision_map as cmaps  # noqa: PLC0415
        from shared.viz.channels import Out  # noqa: PLC0415

        window = cmaps.velocity_window(scenario)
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
                cmap = cmaps.collision_map(grid, window=window)
            except ValueError as error:  # a grid that does not fit the scenario's window
                self._counters.fault("collision_map", str(error))
            else:
                out = Out("collision_map", cmaps.collision_map_grid(cmap))
                self._ch.log(out, log_time=time.time_ns())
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
def _sinks(options: ViewerOptions, channels: _Channels, *, announce: Announce) -> Iterator[int]:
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
        announce(
            f"pvonav view: open ws://127.0.0.1:{server.port} in Foxglove "
            "(Open connection > Foxglove WebSocket)"
        )
        if writer is not None:
            announce(f"pvonav view: recording to {options.record_path}")
        yield server.port


def _where(zenoh: ZenohOptions) -> str:
    if zenoh.connect:
        return ", ".join(zenoh.connect)
    return f"the endpoints of {zenoh.resolved_config_file}"


def _open_session(options: ViewerOptions) -> Bus:
    """One attempt to join, with the credentials found now (:mod:`shared.tool_bus`)."""
    endpoints = options.zenoh.connect or (DEFAULT_ENDPOINT,)
    try:
        found = find_credentials(
            credentials=options.credentials, identity=options.identity, endpoints=endpoints
        )
    except ValueError as error:
        raise BusError(str(error)) from None
    zenoh_options = options.zenoh
    if found is None:
        return ZenohBus(build_zenoh_config(zenoh_options))
    settings = zenoh_settings(found, keys=options.keys, router=False)
    zenoh_options = dataclasses.replace(zenoh_options, settings=settings)
    return SecureBus(ZenohBus(build_zenoh_config(zenoh_options)), found, options.keys)


def _join_stack(options: ViewerOptions, *, stop: threading.Event, announce: Announce) -> Bus | None:
    """A session with the stack, retried every :data:`BUS_RETRY_S` until one opens or ``stop``
    is set (None then). A Zenoh client fails at once while no router is up."""
    waiting = False
    while True:
        try:
            bus = _open_session(options)
        except BusError as error:
            if not waiting:
                announce(
                    f"pvonav view: waiting for the stack at {_where(options.zenoh)} "
                    "(Ctrl-C to stop)"
                )
                logger.info("no stack yet: %s", error)
                waiting = True
        else:
            if waiting:
                announce(f"pvonav view: joined the stack at {_where(options.zenoh)}")
            return bus
        if stop.wait(BUS_RETRY_S):
            return None


def _log_line(text: str) -> None:
    logger.info("%s", text)


def run_viewer(
    options: ViewerOptions,
    *,
    bus: Bus | None = None,
    stop: threading.Event | None = None,
    announce: Announce | None = None,
) -> int:
    """Serve the view until SIGINT/SIGTERM (or ``stop``): 0 after a clean stop, 1 when the
    WebSocket port or the MCAP file cannot be had.

    Without ``bus``, joins the stack over Zenoh, waiting for it if it is not up.
    ``announce`` gets the lines a person reads (the URL to open, waiting for the
    stack); the log gets them by default. Signals are handled only on the main thread.
    """
    try:
        return _serve(
            options, bus=bus, stop=stop or threading.Event(), announce=announce or _log_line
        )
    except BusError as error:
        logger.error("cannot join the stack: %s", error)
    except RuntimeError as error:  # foxglove-sdk: port taken, MCAP file not writable
        logger.error("cannot serve the view: %s", error)
    return EXIT_FAILED


def _serve(
    options: ViewerOptions, *, bus: Bus | None, stop: threading.Event, announce: Announce
) -> int:
    clock = SystemClock()
    counters = Counters(service=SERVICE, clock=clock)
    keys = options.keys
    channels = _Channels()
    view = _View(options, channels=channels, counters=counters)
    logger.info("viewing %s (collision map: %s)", keys.root, "on" if options.scenario else "off")
    worker = threading.Thread(target=view.collision_maps, args=(stop,), name="collision_map")
    with ExitStack() as stack:
        if threading.current_thread() is threading.main_thread():
            stack.enter_context(StopSignals(stop))
        stack.enter_context(_sinks(options, channels, announce=announce))
        if bus is None:
            bus = _join_stack(options, stop=stop, announce=announce)
            if bus is None:
                return EXIT_OK  # stopped while waiting for the stack
            stack.enter_context(bus)
        odometry = stack.enter_context(bus.subscriber(keys.odometry, capacity=ODOMETRY_MAILBOX))
        latest: list[tuple[Subscriber, type[Message]]] = [
            (stack.enter_context(bus.subscriber(key, latest_only=True)), message_type)
            for key, message_type in (
                (keys.grid, GridMsg),
                (keys.scan, LaserScan),
                (keys.route, RouteMsg),
                (keys.supervisor_state, SupervisorState),
                (keys.proposal, Proposal),
                (keys.nav_status, NavStatus),
                (keys.goal, Goal),
            )
        ]
        stack.enter_context(bus.declare_liveliness(keys.liveliness(SERVICE)))
        worker.start()
        try:
            pacer = Pacer(1.0 / options.publish_hz, clock=clock)
            while pacer.wait_next(stop=stop):
                if pacer.last_overrun is not None:
                    late_ms = pacer.last_overrun.late_ns / 1e6
                    counters.fault("overrun", f"view update {late_ms:.0f} ms late")
                now_ns, monotonic_ns = clock.wall_ns(), clock.now_ns()
                # Odometry first: a scan is drawn at the newest pose.
                view.on_odometry(odometry, now_ns, monotonic_ns=monotonic_ns)
                for subscriber, message_type in latest:
                    view.on_latest(subscriber, message_type, now_ns, monotonic_ns=monotonic_ns)
                view.publish_trajectory(now_ns, monotonic_ns=monotonic_ns)
                view.refresh_held(now_ns, monotonic_ns=monotonic_ns)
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
