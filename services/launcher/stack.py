"""``pvonav up``: the stack (or one host's part of it) as processes, over Zenoh.

The launcher opens a Zenoh session in router mode on ``127.0.0.1:<port>``
(multicast scouting off), starts each service as its own process connecting
to it, waits until all are alive, follows the run through the simulator's
ground truth until it is over, then stops everything (SIGTERM, then SIGKILL
after a grace period). Every child is started with ``PR_SET_PDEATHSIG =
SIGKILL``, so none is left behind even when the launcher itself is killed
hard.

A stack across hosts (:mod:`services.launcher.stack_file`) runs as one part
per host, each with its own launcher and router: one router also listens
where the other hosts reach it (``listen``), the others join it
(``connect``), and the routers route between them, over mutual TLS
(``--tls``: a joining router proves itself by password and certificate, the
joined one by its certificate).

Every session authenticates to the router (:mod:`shared.trust`): the
launcher makes fresh credentials per run in a 0700 folder it removes at exit
(:func:`shared.trust.stack_credentials_dir`, where this machine's tools find
them), or uses the folder ``--credentials`` names (a stack across hosts: the
same folder, made by ``pvonav keys``, on each host). The router applies the
default-deny access control; every service joins it as a client with its
own identity and seals what it publishes. A part without the simulator has no ground truth:
it runs until it is signalled (or its timeout) and reports what it can
(run time, the services' counters, the supervisor's).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import ipaddress
import logging
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from services.launcher import stack_file
from services.launcher.closed_loop import InputMode, ObstacleRecord, RunResult, StepRecord
from services.launcher.stack_file import tcp_address
from shared.bus import Bus, Sample, ZenohBus
from shared.config import toml_text
from shared.keys import Keys
from shared.messages import (
    CodecError,
    GroundTruth,
    Proposal,
    ServiceStats,
    SupervisorState,
    decode,
)
from shared.resources import deploy_dir
from shared.scenario import Scenario
from shared.secure_bus import SecureBus
from shared.trust import (
    load_credentials,
    make_credentials,
    stack_credentials_dir,
    zenoh_settings,
)
from shared.zenoh_config import ZenohOptions, build_zenoh_config

__all__ = [
    "Stack",
    "StackOptions",
    "StackRun",
    "free_port",
    "is_loopback",
    "listen_problem",
    "port_in_use",
    "router_endpoints",
    "run_stack",
    "tls_beyond_loopback",
]

logger = logging.getLogger(__name__)

# The services in start order (defined once, in the stack file's module): the default stack's
# four, and the ones started only on request (--with, or a stack file naming them).
OPTIONAL_SERVICES: tuple[str, ...] = stack_file.OPTIONAL_SERVICES
ALL_SERVICES: tuple[str, ...] = tuple(
    s for s in stack_file.SERVICE_NAMES if s not in OPTIONAL_SERVICES
)
DEPLOY_DIR = deploy_dir("services")
STOP_GRACE_S = 3.0
# Who reads the command key: the supervisor signs with it, the robot's side checks with it.
COMMAND_KEY_USERS = ("supervisor", "sensor_sim", "ros2_bridge")
_PR_SET_PDEATHSIG = 1
_WILDCARDS = ("0.0.0.0", "::")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def port_in_use(port: int) -> bool:
    """Whether a socket already holds TCP ``port`` on 127.0.0.1 (the router could not listen).

    The probe sets ``SO_REUSEADDR``, as Zenoh's listener does, so a port left
    in TIME_WAIT by a stack that just stopped does not count as in use.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


def is_loopback(endpoint: str) -> bool:
    """Whether ``endpoint`` is reachable from this machine only (127.0.0.0/8, ::1, localhost)."""
    address = tcp_address(endpoint)
    if address is None:
        return False
    host = address[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_problem(endpoint: str) -> str | None:
    """Why a router could not listen on ``endpoint`` here (port taken, address not on this
    machine), or None; only ``tcp/HOST:PORT`` endpoints are probed.

    The probe sets ``SO_REUSEADDR``, as Zenoh's listener does (see :func:`port_in_use`).
    """
    address = tcp_address(endpoint)
    if address is None:
        return None
    host, port = address
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        return f"cannot resolve {host!r}: {error.strerror}"
    family, _, _, _, sockaddr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(sockaddr)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                return f"port {port} is in use"
            if error.errno == errno.EADDRNOTAVAIL:
                return f"{host} is not an address of this machine"
            return f"cannot bind {host}:{port}: {error.strerror}"
    return None


def router_endpoints(port: int, listen: Sequence[str]) -> tuple[str, tuple[str, ...]]:
    """The loopback endpoint of this machine's services and tools, and every endpoint the
    router listens on: ``listen`` and that loopback one, unless a listener on every
    interface (``0.0.0.0``, ``::``) at the same port already covers it."""
    local = f"tcp/127.0.0.1:{port}"
    covered = False
    for endpoint in listen:
        address = tcp_address(endpoint)
        if address is not None and address[1] == port and address[0] in (*_WILDCARDS, "127.0.0.1"):
            covered = True
    return local, tuple(listen) if covered else (local, *listen)


def tls_beyond_loopback(endpoints: Sequence[str]) -> tuple[str, ...]:
    """``tcp/`` endpoints beyond loopback as ``tls/`` ones (same address and port)."""
    return tuple(
        e if is_loopback(e) or not e.startswith("tcp/") else "tls/" + e[4:] for e in endpoints
    )


def _die_with_parent() -> None:  # runs in the child between fork and exec
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


# util-linux's setpriv sets the parent-death signal and execs the service, so no
# Python code runs between fork and exec (preexec_fn is unsafe once Zenoh's
# threads run); preexec_fn only where setpriv is missing.
_SETPRIV = shutil.which("setpriv")


@dataclass(frozen=True, slots=True, kw_only=True)
class StackOptions:
    """What ``pvonav up`` runs.

    Attributes:
        scenario: the validated scenario (overrides applied).
        scenario_arg: how the services find it (name or path).
        clock: ``lockstep`` or ``realtime``.
        without: services not started (e.g. ``sensor_sim`` for real sensors).
        with_services: optional services started too (``ros2_bridge``: a ROS 2 robot
            over Zenoh instead of, or beside, the simulator).
        prefix, robot: the keys' root.
        threads: torch threads per service.
        port: the router's port on 127.0.0.1 (None: a free one).
        run_dir: where logs and the command key go (a temporary folder if None).
        extra_args: per-service extra command-line arguments.
        map_path: a ``map_server`` map for the planner (``--map``); None: the scenario's.
        stack_services: the whole stack's services, on every host (None: the four of
            :data:`ALL_SERVICES`); ``without`` and ``with_services`` apply to them.
        only: the services this launcher runs, its host's part (None: all of them).
        host: the name of this part's host (in the summary).
        listen: endpoints where the router also listens, for other hosts.
        connect: routers the router joins (another host's part of the stack).
        key_file: the command key file to use (None: the credentials folder's).
        credentials: the credentials folder to use (None: fresh ones for this run).
        tls: make the fresh credentials with TLS certificates for the hosts the router
            listens on beyond loopback, and listen there with mutual TLS (``tls/``).
        tls_hosts: further names or addresses the fresh certificates are valid for.
        configs: per-service config file (None: the code defaults; a service not named
            here gets ``deploy/services/<name>.toml``).
        parameters: per-service values written over its config file, into
            ``run_dir/config/<name>.toml``, which the service then reads.
    """

    scenario: Scenario
    scenario_arg: str
    clock: str = "lockstep"
    without: frozenset[str] = frozenset()
    with_services: frozenset[str] = frozenset()
    prefix: str = "pvonav"
    robot: str = "r0"
    threads: int = 1
    run_dir: Path | None = None
    port: int | None = None
    extra_args: dict[str, tuple[str, ...]] = field(default_factory=dict)
    map_path: Path | None = None
    stack_services: tuple[str, ...] | None = None
    only: frozenset[str] | None = None
    host: str = "local"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    key_file: Path | None = None
    credentials: Path | None = None
    tls: bool = False
    tls_hosts: tuple[str, ...] = ()
    configs: Mapping[str, Path | None] = field(default_factory=dict)
    parameters: Mapping[str, Mapping[str, object]] = field(default_factory=dict)

    @property
    def all_services(self) -> tuple[str, ...]:
        """The whole stack's services, on every host, in start order."""
        base = ALL_SERVICES if self.stack_services is None else self.stack_services
        wanted = [
            s
            for s in stack_file.SERVICE_NAMES
            if (s in base or s in self.with_services) and s not in self.without
        ]
        if self.scenario.input != "sensor":
            wanted = [s for s in wanted if s != "bof_estimator"]  # the simulator is the oracle
        return tuple(wanted)

    @property
    def services(self) -> tuple[str, ...]:
        """The services this launcher runs, in start order."""
        return tuple(s for s in self.all_services if self.only is None or s in self.only)

    @property
    def has_simulator(self) -> bool:
        """Whether this part runs the simulator, and so sees ground truth and an end."""
        return "sensor_sim" in self.services


@dataclass(slots=True)
class ServiceProcess:
    name: str
    popen: subprocess.Popen[bytes]
    log_path: Path
    argv: list[str]


class Stack:
    """The launcher's router session and the service processes (a context manager)."""

    def __init__(self, options: StackOptions) -> None:
        self.options = options
        self.keys = Keys(prefix=options.prefix, robot=options.robot)
        self.port = options.port if options.port is not None else free_port()
        # The loopback endpoint this machine's services and tools connect to.
        self.endpoint, self.listen = router_endpoints(self.port, options.listen)
        # Beyond loopback, mutual TLS (listening and joining); this machine's services stay
        # on tcp.
        self.listen = tls_beyond_loopback(self.listen) if options.tls else self.listen
        self.connect = tls_beyond_loopback(options.connect) if options.tls else options.connect
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self.run_dir = options.run_dir or Path(self._make_tmp())
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.fresh_credentials = options.credentials is None
        self.credentials_dir = options.credentials or stack_credentials_dir(self.port)
        self.key_file = options.key_file or self.credentials_dir / "command.key"
        self.processes: dict[str, ServiceProcess] = {}
        self.refused = 0
        self.bus: Bus | None = None
        self._alive: set[str] = set()
        self._alive_cond = threading.Condition()

    def _make_tmp(self) -> str:
        self._tmp = tempfile.TemporaryDirectory(prefix="pvonav-up-")
        return self._tmp.name

    # --- processes -----------------------------------------------------------

    def config_path(self, name: str) -> Path | None:
        """The config file ``name`` reads: its stack parameters over its config file, or
        that file (or none: the code defaults)."""
        if self.options.parameters.get(name):
            return self.run_dir / "config" / f"{name}.toml"
        return self._base_config(name)

    def _base_config(self, name: str) -> Path | None:
        if name in self.options.configs:
            return self.options.configs[name]
        default = DEPLOY_DIR / f"{name}.toml"
        return default if default.is_file() else None

    def _write_configs(self) -> None:
        """Write each service's parameters over its config file (checked by the stack file's
        parser against the service's config dataclass)."""
        for name in self.options.services:
            parameters = self.options.parameters.get(name)
            path = self.config_path(name)
            if not parameters or path is None:
                continue
            base = self._base_config(name)
            data: dict[str, object] = {}
            if base is not None:
                with base.open("rb") as f:
                    data.update(tomllib.load(f))
            data.update(parameters)
            path.parent.mkdir(parents=True, exist_ok=True)
            header = f"# {base or 'code defaults'} with the stack's parameters, by pvonav up\n"
            path.write_text(header + toml_text(data))

    def service_argv(self, name: str) -> list[str]:
        o = self.options
        argv = [
            sys.executable,
            "-m",
            f"services.{name}",
            "--robot",
            o.robot,
            "--prefix",
            o.prefix,
            "--threads",
            str(o.threads),
            "--mode",
            "client",
            "--connect",
            self.endpoint,
            "--credentials",
            str(self.credentials_dir),
        ]
        config = self.config_path(name)
        if config is not None:
            argv += ["--config", str(config)]
        if name in ("sensor_sim", "bof_estimator", "pvo_planner"):
            argv += ["--scenario", o.scenario_arg]
        if name in ("sensor_sim", "pvo_planner"):
            argv += ["--robot-kind", o.scenario.robot.kind]
        if name == "pvo_planner" and o.map_path is not None:
            argv += ["--map", str(o.map_path)]
        if name == "pvo_planner":
            argv += ["--clock", o.clock]
        if name == "bof_estimator":
            argv += ["--grid-congestion", "block" if o.clock == "lockstep" else "drop"]
        if name == "sensor_sim":
            argv += [
                "--input",
                o.scenario.input,
                "--clock",
                o.clock,
                "--seed",
                str(o.scenario.seed),
            ]
            argv += ["--sensor-range-m", repr(o.scenario.sensor.range_m)]
        if name in COMMAND_KEY_USERS:
            argv += ["--command-key-file", str(self.key_file)]
        if name == "supervisor":
            # Every service of the stack, on whichever host it runs.
            stack = o.all_services
            required = ["pvo_planner"]
            required += [s for s in ("sensor_sim", "bof_estimator", "ros2_bridge") if s in stack]
            for service in required:
                argv += ["--require", service]
            argv += ["--step-s", repr(o.scenario.planner.step_s), "--clock", o.clock]
        argv += list(o.extra_args.get(name, ()))
        return argv

    def start(self, name: str) -> ServiceProcess:
        argv = self.service_argv(name)
        log_path = self.run_dir / f"{name}.log"
        log = log_path.open("ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if _SETPRIV is not None:
            popen = subprocess.Popen(
                [_SETPRIV, "--pdeathsig", "KILL", "--", *argv],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        else:
            popen = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
                preexec_fn=_die_with_parent,  # noqa: PLW1509 - prctl only
            )
        log.close()
        process = ServiceProcess(name=name, popen=popen, log_path=log_path, argv=argv)
        self.processes[name] = process
        logger.info("started %s (pid %d), log %s", name, popen.pid, log_path)
        return process

    def signal(self, name: str, signum: int) -> None:
        self.processes[name].popen.send_signal(signum)

    def stop(self, name: str, *, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGTERM, then SIGKILL after ``grace_s``; the exit status."""
        process = self.processes[name].popen
        if process.poll() is None:
            process.send_signal(signal.SIGCONT)  # a stopped (SIGSTOP) process cannot exit
            process.terminate()
            try:
                process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                logger.warning("%s did not stop within %.1f s: killing it", name, grace_s)
                process.kill()
                process.wait()
        return process.returncode

    def stop_all(self) -> dict[str, int | None]:
        codes: dict[str, int | None] = {}
        for name in reversed(list(self.processes)):
            codes[name] = self.stop(name)
        return codes

    # --- liveliness ----------------------------------------------------------

    def _on_token(self, key: str, alive: bool) -> None:
        service = self.keys.service_of(key)
        with self._alive_cond:
            (self._alive.add if alive else self._alive.discard)(service)
            self._alive_cond.notify_all()

    def alive(self) -> set[str]:
        with self._alive_cond:
            return set(self._alive)

    def wait_alive(
        self,
        services: Sequence[str],
        *,
        timeout_s: float,
        stop: threading.Event | None = None,
    ) -> bool:
        """Wait until every one of ``services`` holds its liveliness token.

        False after ``timeout_s``, as soon as one of them has exited, or once
        ``stop`` is set.
        """
        deadline = time.monotonic() + timeout_s
        with self._alive_cond:
            while not set(services) <= self._alive:
                if stop is not None and stop.is_set():
                    return False
                for name in services:
                    process = self.processes.get(name)
                    if process is not None and process.popen.poll() is not None:
                        logger.error("%s exited with %s", name, process.popen.returncode)
                        return False
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._alive_cond.wait(min(remaining, 0.2))
        return True

    # --- context -------------------------------------------------------------

    def _tls_hosts(self) -> list[str]:
        """The names and addresses the router's certificate must carry: loopback, every
        address it listens on, ``tls_hosts``, and, for a wildcard listener, this machine's
        name and addresses."""
        hosts = {"127.0.0.1", *self.options.tls_hosts}
        for endpoint in self.options.listen:
            address = tcp_address(endpoint)
            if address is None:
                continue
            if address[0] in _WILDCARDS:
                name = socket.gethostname()
                hosts.add(name)
                with contextlib.suppress(OSError):
                    hosts.update(str(i[4][0]) for i in socket.getaddrinfo(name, None))
            else:
                hosts.add(address[0])
        return sorted(h for h in hosts if "%" not in h)

    def _make_credentials(self) -> None:
        if self.credentials_dir.exists():  # left by a launcher killed hard on this port
            shutil.rmtree(self.credentials_dir)
        make_credentials(
            self.credentials_dir, tls_hosts=self._tls_hosts() if self.options.tls else ()
        )

    def __enter__(self) -> Stack:
        if self.fresh_credentials:
            self._make_credentials()
        try:
            return self._open()
        except BaseException:
            self._remove_credentials()
            raise

    def _remove_credentials(self) -> None:
        if self.fresh_credentials:
            shutil.rmtree(self.credentials_dir, ignore_errors=True)

    def _open(self) -> Stack:
        self._write_configs()
        router = load_credentials(self.credentials_dir, "router")
        options = ZenohOptions(
            mode="router",
            listen=self.listen,
            connect=self.connect,
            settings=zenoh_settings(router, keys=self.keys, router=True),
        )
        self.bus = SecureBus(
            ZenohBus(build_zenoh_config(options)), router, self.keys, on_refused=self._refused
        )
        logger.info(
            "stack router on %s%s (logs in %s)",
            ", ".join(self.listen),
            f", joining {', '.join(self.connect)}" if self.connect else "",
            self.run_dir,
        )
        self._token_watch = self.bus.watch_liveliness(self.keys.liveliness_all, self._on_token)
        return self

    def _refused(self, key: str, error: Exception) -> None:
        self.refused += 1
        if self.refused <= 3 or self.refused % 1000 == 0:
            logger.warning(
                "launcher refused a message on %s (%d so far): %s", key, self.refused, error
            )

    def __exit__(self, *_exc: object) -> None:
        try:
            self.stop_all()
        finally:
            if self.bus is not None:
                self._token_watch.close()
                self.bus.close()
            self._remove_credentials()
            if self._tmp is not None:
                self._tmp.cleanup()


FINAL_STATS_S = 2.0
"""How long the launcher waits for the stopped services' final stats to reach it."""


@dataclass(slots=True)
class StackRun:
    """What the launcher saw of one run."""

    truths: dict[int, GroundTruth] = field(default_factory=dict)
    proposals: dict[int, Proposal] = field(default_factory=dict)  # by scan_seq
    stats: dict[str, ServiceStats] = field(default_factory=dict)
    supervisor_state: SupervisorState | None = None  # the latest heard
    done: threading.Event = field(default_factory=threading.Event)
    rejected: int = 0
    _stats_came: threading.Condition = field(default_factory=threading.Condition)

    def on_truth(self, sample: Sample) -> None:
        try:
            truth = decode(GroundTruth, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        self.truths[truth.step] = truth
        if truth.done:
            self.done.set()

    def on_proposal(self, sample: Sample) -> None:
        try:
            proposal = decode(Proposal, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        self.proposals.setdefault(proposal.scan_seq, proposal)

    def on_supervisor_state(self, sample: Sample) -> None:
        try:
            state = decode(SupervisorState, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        if self.supervisor_state is None or state.seq > self.supervisor_state.seq:
            self.supervisor_state = state

    def on_stats(self, sample: Sample) -> None:
        try:
            stats = decode(ServiceStats, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        with self._stats_came:
            self.stats[stats.service] = stats
            self._stats_came.notify_all()

    def wait_final_stats(self, services: Sequence[str], *, timeout_s: float) -> bool:
        """Wait (up to ``timeout_s``) for each service's last report (``final``)."""
        deadline = time.monotonic() + timeout_s
        with self._stats_came:
            while not all((s := self.stats.get(name)) is not None and s.final for name in services):
                remaining_s = deadline - time.monotonic()
                if remaining_s <= 0:
                    return False
                self._stats_came.wait(remaining_s)
        return True

    def result(self, scenario: Scenario, *, input_mode: InputMode) -> RunResult:
        """The run as the one-process loop would have recorded it."""
        step_s = scenario.planner.step_s
        names = [o.name for o in scenario.moving_obstacles]
        result = RunResult(scenario=scenario, input_mode=input_mode, seed=scenario.seed)
        steps = sorted(self.truths)
        for k in steps:
            truth, after = self.truths[k], self.truths.get(k + 1)
            if truth.done or after is None:
                continue
            proposal = self.proposals.get(k)
            obstacles = tuple(
                ObstacleRecord(
                    name=names[i] if i < len(names) else f"obstacle_{i}",
                    position_m=(float(p[0]), float(p[1])),
                    velocity_mps=(float(v[0]), float(v[1])),
                )
                for i, (p, v) in enumerate(
                    zip(truth.obstacle_positions_m, truth.obstacle_velocities_mps, strict=True)
                )
            )
            result.steps.append(
                StepRecord(
                    step=k,
                    time_s=round(k * step_s, 6),
                    robot_position_m=truth.robot_position_m,
                    robot_velocity_mps=truth.robot_velocity_mps,
                    command_mps=after.robot_velocity_mps,
                    # No proposal answered this step (realtime): not an emergency brake.
                    braked=proposal.braking if proposal is not None else False,
                    num_safe=proposal.num_safe if proposal is not None else 0,
                    num_candidates=proposal.num_candidates if proposal is not None else 0,
                    p_collision=proposal.p_collision if proposal is not None else math.nan,
                    t_coll_s=proposal.t_coll_s if proposal is not None else math.nan,
                    planner_ms=proposal.compute_ms if proposal is not None else math.nan,
                    clearance_m=after.clearance_m,
                    collision=after.collision,
                    obstacles=obstacles,
                    evasive=proposal.evasive if proposal is not None else False,
                    stalled=proposal.stalled if proposal is not None else False,
                )
            )
            for o in obstacles:
                result.obstacle_tracks.setdefault(o.name, []).append((k * step_s, *o.position_m))
        last = self.truths[steps[-1]] if steps else None
        if last is not None and last.reached_goal:
            result.reached_goal = True
            result.time_to_goal_s = round(last.step * step_s, 6)
            result.end_reason = "goal"
        return result


@contextmanager
def monitored(stack: Stack, *, ground_truth: bool = True) -> Iterator[StackRun]:
    """Follow stats, the supervisor's state and (``ground_truth``) ground truth and
    proposals on the launcher's own session.

    Without ground truth nothing is kept per step, so a run of any length (a real
    robot's, until Ctrl-C) holds a constant amount of memory.
    """
    assert stack.bus is not None
    run = StackRun()
    keys = stack.keys
    with ExitStack() as subscriptions:
        if ground_truth:
            subscriptions.enter_context(stack.bus.subscribe(keys.ground_truth, run.on_truth))
            subscriptions.enter_context(stack.bus.subscribe(keys.proposal, run.on_proposal))
        subscriptions.enter_context(stack.bus.subscribe(keys.stats_all, run.on_stats))
        subscriptions.enter_context(
            stack.bus.subscribe(keys.supervisor_state, run.on_supervisor_state)
        )
        yield run


def _service_counters(
    stack: Stack, run: StackRun, exit_codes: Mapping[str, int | None]
) -> dict[str, object]:
    """This part's services: their last counters heard (None: none heard), exit status, log."""
    out: dict[str, object] = {}
    for name in sorted(stack.processes):
        s = run.stats.get(name)
        out[name] = {
            "messages_in": None if s is None else s.messages_in,
            "messages_out": None if s is None else s.messages_out,
            "rejected": None if s is None else s.rejected,
            "faults": None if s is None else s.faults,
            "last_fault": None if s is None else s.last_fault,
            "uptime_s": None if s is None else round(s.uptime_s, 3),
            "exit_code": exit_codes.get(name),
            "log": str(stack.processes[name].log_path) if stack.options.run_dir else None,
        }
    return out


def _supervisor_counts(state: SupervisorState | None) -> dict[str, object] | None:
    """The supervisor's own counts (:class:`SupervisorState`); None: none heard."""
    if state is None:
        return None
    return {
        "state": state.state,
        "reason": state.reason,
        "commands": state.num_commands,
        "proposals": state.num_proposals,
        "rejected": state.num_rejected,
        "stale": state.num_stale,
        "brakes": state.num_brakes,
    }


def run_stack(
    options: StackOptions,
    *,
    timeout_s: float | None,
    start_timeout_s: float = 60.0,
    on_ready: Callable[[Sequence[str]], None] | None = None,
) -> tuple[RunResult, dict[str, object]]:
    """Start this part of the stack, run it, stop it.

    With the simulator, the run goes to the goal or the step limit (or
    ``timeout_s``, or a signal). Without it there is no ground truth and no
    end: it runs until SIGINT or SIGTERM, or ``timeout_s`` if not None.
    ``on_ready`` is called once with the services started, when every one of
    them is alive (holds its liveliness token), before the run is followed.

    Returns the run as the one-process loop records it (no steps without the
    simulator), and the summary. With the simulator: the same fields as
    ``pvonav run``'s, plus ``clock``, ``completed`` (the run is over),
    ``supervisor_brakes``, ``host``, ``run_time_s`` and the per-service counters.
    Without it: ``ground_truth`` false, ``end_reason`` (``signal``,
    ``timeout``, ``service_exited`` or ``not_alive``), ``completed`` (it ran
    until told to stop, every service up), ``run_time_s``, the supervisor's
    counts and the per-service counters.
    """
    interrupted = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logger.warning("signal %s: stopping the stack", signal.Signals(signum).name)
        interrupted.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    simulator = options.has_simulator
    try:
        with Stack(options) as stack, monitored(stack, ground_truth=simulator) as run:
            for name in options.services:
                stack.start(name)
            alive = stack.wait_alive(options.services, timeout_s=start_timeout_s, stop=interrupted)
            end_reason = "signal"
            if not alive and not interrupted.is_set():
                missing = sorted(set(options.services) - stack.alive())
                logger.error("services not alive after %.0f s: %s", start_timeout_s, missing)
                end_reason = "not_alive"
            elif alive and on_ready is not None:
                on_ready(options.services)
            started = time.monotonic()
            deadline = None if timeout_s is None else started + timeout_s
            while alive and not run.done.is_set() and not interrupted.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    if simulator:
                        logger.error("run not over after %.0f s", timeout_s)
                    else:
                        logger.info("stopping after %.0f s (--timeout-s)", timeout_s)
                    end_reason = "timeout"
                    break
                crashed = [n for n, p in stack.processes.items() if p.popen.poll() is not None]
                if crashed:
                    logger.error("service(s) exited early: %s", crashed)
                    end_reason = "service_exited"
                    break
                run.done.wait(0.2)
            run_time_s = round(time.monotonic() - started, 3)
            # Before the teardown: a service stopping is a fault to the supervisor, not a
            # brake of the run.
            last_state = run.supervisor_state
            exit_codes = stack.stop_all()
            # Each service that exited cleanly sent its final stats before it went.
            run.wait_final_stats(
                [name for name, code in exit_codes.items() if code == 0], timeout_s=FINAL_STATS_S
            )
            result = run.result(options.scenario, input_mode=options.scenario.input)
            summary: dict[str, object]
            if simulator:
                summary = result.summary()
                summary["clock"] = options.clock
                summary["completed"] = run.done.is_set()
            else:
                summary = {
                    "scenario": options.scenario.name,
                    "input": options.scenario.input,
                    "clock": options.clock,
                    "ground_truth": False,  # no simulator here: nothing known of the world
                    "end_reason": end_reason,
                    "completed": end_reason in ("signal", "timeout"),
                }
            summary["host"] = options.host
            summary["run_time_s"] = run_time_s
            # The supervisor's own count (SupervisorState.num_brakes); None: none heard.
            summary["supervisor_brakes"] = None if last_state is None else last_state.num_brakes
            if not simulator:
                summary["supervisor"] = _supervisor_counts(last_state)
            summary["services"] = _service_counters(stack, run, exit_codes)
            return result, summary
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
