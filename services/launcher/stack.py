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
import logging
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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from services.launcher import stack_file
from services.launcher.stack_endpoints import (
    WILDCARDS,
    free_port,
    router_endpoints,
    tls_beyond_loopback,
)
from services.launcher.stack_file import tcp_address
from shared.bus import Bus, ZenohBus
from shared.config import toml_text
from shared.keys import Keys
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
            argv += ["--clock", self.service_clock]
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
            argv += ["--step-s", repr(o.scenario.planner.step_s), "--clock", self.service_clock]
        argv += list(o.extra_args.get(name, ()))
        return argv

    @property
    def service_clock(self) -> str:
        """The planner's and supervisor's clock: lockstep is the simulator's time, so a stack
        without the simulator (on any host: a real robot) runs on the wall clock."""
        return self.options.clock if "sensor_sim" in self.options.all_services else "realtime"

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
            if address[0] in WILDCARDS:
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
