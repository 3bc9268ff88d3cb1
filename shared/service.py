"""The skeleton every service's ``node.py`` runs on.

One loop shape for every process: common flags
(``--config``, ``--robot``, ``--prefix``, ``--threads``, the Zenoh flags),
one ``init_logging``, torch's threads limited, SIGINT/SIGTERM setting a stop
event (a second signal exits at once), the bus and the liveliness token in
``with`` blocks, counters published every second and once more at exit, and
one line logged per start, stop and fault.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import TypeVar

from shared.bus import Bus, BusError, Declaration, Publisher, ZenohBus
from shared.clock import Clock, SystemClock
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.logs import init_logging
from shared.messages import CodecError, ServiceStats, encode
from shared.secure_bus import SecureBus
from shared.trust import SERVICE_IDENTITY, Credentials, load_credentials, zenoh_settings
from shared.zenoh_config import (
    ZenohOptions,
    add_zenoh_arguments,
    build_zenoh_config,
    zenoh_options_from_args,
)

__all__ = [
    "Counters",
    "ServiceContext",
    "StopSignals",
    "common_parser",
    "exit_process",
    "limit_torch_threads",
    "load_service_credentials",
    "run_service",
]

logger = logging.getLogger(__name__)

_P = TypeVar("_P")

STATS_PERIOD_S = 1.0
REJECT_LOG_INTERVAL_S = 5.0
# A service must be gone within 2 s of a signal. Zenoh's undeclare can block when a
# callback is in flight (eclipse-zenoh/zenoh-python#434 and kin); seen here about once
# in twenty shutdowns. Past this long in teardown the process leaves anyway: the OS
# closes its sockets and the peers see the link go.
TEARDOWN_LIMIT_S = 1.5


class StopSignals:
    """SIGINT/SIGTERM set ``stop``; a second signal exits the process at once."""

    def __init__(self, stop: threading.Event) -> None:
        self._stop = stop
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self._stop.is_set():
            os._exit(128 + signum)
        logger.info("signal %s: stopping", signal.Signals(signum).name)
        self._stop.set()

    def __enter__(self) -> StopSignals:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *_exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)  # type: ignore[arg-type]


@dataclass(slots=True)
class Counters:
    """A service's counters; thread-safe (callbacks count on Zenoh's thread).

    Rejections and faults are logged at most once per kind per
    ``REJECT_LOG_INTERVAL_S``, with how many were suppressed since, never
    per message.
    """

    service: str
    clock: Clock
    messages_in: int = 0
    messages_out: int = 0
    rejected: int = 0
    faults: int = 0
    last_fault: str = ""
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _last_logged_ns: dict[str, int] = field(default_factory=dict)
    _suppressed: dict[str, int] = field(default_factory=dict)

    def count_in(self, n: int = 1) -> None:
        with self._lock:
            self.messages_in += n

    def count_out(self, n: int = 1) -> None:
        with self._lock:
            self.messages_out += n

    def _should_log(self, kind: str) -> tuple[bool, int]:
        now = self.clock.now_ns()
        last = self._last_logged_ns.get(kind)
        if last is not None and now - last < REJECT_LOG_INTERVAL_S * 1e9:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False, 0
        self._last_logged_ns[kind] = now
        return True, self._suppressed.pop(kind, 0)

    def reject(self, key: str, error: Exception) -> None:
        """Count a refused message and log what was wrong and where, rate-limited."""
        kind = f"reject:{key}:{type(error).__name__}:{str(error).split(':')[0]}"
        with self._lock:
            self.rejected += 1
            log, suppressed = self._should_log(kind)
        if log:
            more = f" ({suppressed} more like it suppressed)" if suppressed else ""
            logger.warning("refused a message on %s: %s%s", key, error, more)

    def set_faults(self, total: int, last: str) -> None:
        """For a service whose core keeps the count (the supervisor's, which may learn
        after a stop that it was a shutdown, not a fault): the count it reports."""
        with self._lock:
            self.faults = total
            if last:
                self.last_fault = last

    def fault(self, cause: str, detail: str = "") -> None:
        """Count a fault and log it, rate-limited per cause."""
        with self._lock:
            self.faults += 1
            self.last_fault = cause
            log, suppressed = self._should_log(f"fault:{cause}")
        if log:
            more = f" ({suppressed} more suppressed)" if suppressed else ""
            logger.warning("fault %s%s%s", cause, f": {detail}" if detail else "", more)

    def snapshot(self, *, seq: int, uptime_s: float, final: bool) -> ServiceStats:
        with self._lock:
            return ServiceStats(
                seq=seq,
                stamp_ns=self.clock.wall_ns(),
                service=self.service,
                messages_in=self.messages_in,
                messages_out=self.messages_out,
                rejected=self.rejected,
                faults=self.faults,
                last_fault=self.last_fault,
                uptime_s=uptime_s,
                final=final,
            )


@dataclass(slots=True, kw_only=True)
class ServiceContext:
    """What a service's loop gets: its bus, keys, clock, stop event and counters."""

    service: str
    args: argparse.Namespace
    keys: Keys
    bus: Bus
    clock: Clock
    stop: threading.Event
    counters: Counters
    started_ns: int
    liveliness: Declaration | None = None
    open_session: Callable[[], Bus] | None = None
    """Opens another session like ``bus`` (same identity, options): a lane of its own for
    traffic that must not queue behind the rest (the supervisor's e-stop)."""

    def ready(self) -> None:
        """Declare the service's liveliness token: call once its subscriptions exist, so
        that a peer that sees the token can rely on being heard."""
        if self.liveliness is None:
            self.liveliness = self.bus.declare_liveliness(self.keys.liveliness(self.service))
            logger.info("ready: %s", self.keys.liveliness(self.service))

    def publish(self, publisher: Publisher, payload: bytes) -> None:
        publisher.put(payload)
        self.counters.count_out()


def common_parser(service: str, *, description: str) -> argparse.ArgumentParser:
    """The flags every service takes; the service adds its own."""
    parser = argparse.ArgumentParser(prog=f"python -m services.{service}", description=description)
    parser.add_argument("--config", type=Path, help="the service's TOML configuration file")
    parser.add_argument("--robot", default="r0", help="robot name in every key (default r0)")
    parser.add_argument("--prefix", default="pvonav", help="key prefix (default pvonav)")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: four services share the machine's cores)",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    trust = parser.add_argument_group("trust")
    trust.add_argument(
        "--credentials",
        type=Path,
        default=None,
        metavar="DIR",
        help="credentials folder (`pvonav keys DIR`; `pvonav up` makes one per run): the "
        "service joins the router as a client with its identity and seals what it publishes",
    )
    trust.add_argument(
        "--identity",
        default=SERVICE_IDENTITY.get(service),
        help=f"identity to run as (default {SERVICE_IDENTITY.get(service)})",
    )
    trust.add_argument(
        "--insecure",
        action="store_true",
        help="run without credentials: no authentication, no signatures (a bench, never a robot)",
    )
    add_zenoh_arguments(parser)
    return parser


def load_service_credentials(args: argparse.Namespace) -> Credentials | None:
    """The credentials ``--credentials``/``--identity`` name, or None with ``--insecure``.

    Raises:
        ValueError: neither given, both given, or the folder refused (naming why).
    """
    if args.credentials is None:
        if not args.insecure:
            raise ValueError(
                "no credentials: pass --credentials DIR (`pvonav keys DIR` makes them; "
                "`pvonav up` passes its own) or --insecure to run unauthenticated"
            )
        return None
    if args.insecure:
        raise ValueError("--insecure and --credentials contradict each other: give one")
    if args.identity is None:
        raise ValueError("--credentials needs --identity NAME")
    if args.mode == "peer":
        raise ValueError(
            "with credentials a service joins the router as a client (--mode client): "
            "peers reach each other directly and bypass the router's access control"
        )
    return load_credentials(args.credentials, args.identity)


class _StatsReporter:
    """Publishes the counters every ``STATS_PERIOD_S`` from its own thread."""

    def __init__(self, ctx: ServiceContext, publisher: Publisher) -> None:
        self._ctx = ctx
        self._publisher = publisher
        self._seq = 0
        self._finished = False
        self._thread = threading.Thread(target=self._run, name="stats", daemon=True)

    def _uptime_s(self) -> float:
        return max(0.0, (self._ctx.clock.now_ns() - self._ctx.started_ns) / 1e9)

    def publish(self, *, final: bool) -> None:
        stats = self._ctx.counters.snapshot(seq=self._seq, uptime_s=self._uptime_s(), final=final)
        self._seq += 1
        try:
            self._publisher.put(encode(stats))
        except (CodecError, RuntimeError) as error:
            logger.warning("could not publish stats: %s", error)

    def _run(self) -> None:
        while not self._ctx.stop.wait(STATS_PERIOD_S):
            self.publish(final=False)

    def __enter__(self) -> _StatsReporter:
        self._thread.start()
        return self

    def finish(self) -> None:
        """The last report (``final``), once: the service is stopping."""
        if self._finished:
            return
        self._finished = True
        self._ctx.stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2 * STATS_PERIOD_S)
        self.publish(final=True)

    def __exit__(self, *_exc: object) -> None:
        self.finish()


def exit_process(code: int) -> None:
    """Leave the process with ``code`` once ``main`` has closed everything it opened.

    The bus, its sessions and tokens are closed and the last log line written by
    then; what is left is the interpreter's own teardown, which with torch loaded
    takes up to seconds on a busy machine. A service must exit within 2 s of a
    signal, so it skips that teardown.
    """
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    os._exit(code)


def limit_torch_threads(threads: int) -> None:
    """Limit torch's intra-op threads so four services share the machine's cores."""
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    import torch  # noqa: PLC0415  # only the services that compute pay torch's import

    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)


def run_service(
    service: str,
    *,
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    prepare: Callable[[argparse.Namespace], _P],
    body: Callable[[ServiceContext, _P], None],
    bus_factory: Callable[[ZenohOptions], Bus] | None = None,
    uses_torch: bool = False,
) -> int:
    """Parse flags, load the configuration, set up logging, signals, bus and stats; run ``body``.

    ``prepare`` loads and checks everything the service needs from its flags
    before any connection is made; a ``ValueError`` from it (config, scenario,
    key file) is logged and the process exits with status 2. ``body``
    declares its subscriptions, calls ``ctx.ready()`` (the liveliness token),
    and returns when ``ctx.stop`` is set (or when its work is done).
    """
    args = parser.parse_args(argv)
    init_logging(service, level=str(args.log_level).upper())
    clock = SystemClock()
    stop = threading.Event()
    try:
        credentials = load_service_credentials(args)
        keys = Keys(prefix=args.prefix, robot=args.robot)
        options = zenoh_options_from_args(args)
        if credentials is not None:
            if options.mode is None:
                options = replace(options, mode="client")
            options = replace(
                options,
                settings=zenoh_settings(credentials, keys=keys, router=options.mode == "router"),
            )
        if uses_torch:
            limit_torch_threads(args.threads)
        prepared = prepare(args)
    except ValueError as error:
        logger.error("refused configuration: %s", error)
        return EXIT_BAD_INPUT
    if credentials is None:
        logger.warning("running --insecure: no authentication, no signatures")
    started = time.monotonic()
    logger.info("starting (robot %s, prefix %s, mode %s)", args.robot, args.prefix, options.mode)

    counters = Counters(service=service, clock=clock)

    def open_bus() -> Bus:
        inner = (
            bus_factory(options)
            if bus_factory is not None
            else ZenohBus(build_zenoh_config(options))
        )
        if credentials is None:
            return inner
        return SecureBus(inner, credentials, keys, on_refused=counters.reject)

    torn_down = threading.Event()

    def teardown_guard() -> None:
        stop.wait()
        if not torn_down.wait(TEARDOWN_LIMIT_S):
            logger.warning(
                "stopped after %.1f s (teardown cut short: still closing the bus after %.1f s)",
                time.monotonic() - started,
                TEARDOWN_LIMIT_S,
            )
            exit_process(EXIT_OK)

    try:
        opened = open_bus()
    except BusError as error:
        # A client cannot open without its router: say so in one line, not a traceback.
        logger.error("cannot join the bus (is the router up, are the credentials its?): %s", error)
        return EXIT_FAILED
    threading.Thread(target=teardown_guard, name="teardown-guard", daemon=True).start()
    with StopSignals(stop), opened as bus:
        ctx = ServiceContext(
            service=service,
            args=args,
            keys=keys,
            bus=bus,
            clock=clock,
            stop=stop,
            counters=counters,
            started_ns=clock.now_ns(),
            open_session=open_bus,
        )
        with (
            bus.publisher(keys.stats(service)) as stats_publisher,
            _StatsReporter(ctx, stats_publisher) as reporter,
        ):
            clean = False
            try:
                body(ctx, prepared)
                clean = True
            finally:
                stop.set()
                if clean:
                    # The final stats before the token goes: a clean shutdown, which the
                    # supervisor brakes for without counting a fault. A crash drops the
                    # token first (a fault) and reports afterwards.
                    reporter.finish()
                if ctx.liveliness is not None:
                    ctx.liveliness.close()
    torn_down.set()
    logger.info(
        "stopped after %.1f s (in %d, out %d, rejected %d, faults %d)",
        time.monotonic() - started,
        ctx.counters.messages_in,
        ctx.counters.messages_out,
        ctx.counters.rejected,
        ctx.counters.faults,
    )
    return EXIT_OK
