"""Stack files: which services run on which host, with which configuration, over which endpoints.

A stack file (TOML, shipped ones in ``deploy/stacks/``) describes one robot's
stack, on one machine or across several; ``pvonav up --stack FILE --only
HOST`` runs one host's part of it::

    schema_version = 1
    name = "robot_and_laptop"
    description = "what this split is for"
    scenario = "crossroad"      # optional: the robot and mission (--scenario overrides)
    input = "sensor"            # optional: perfect | gaussian | sensor (--input overrides)
    clock = "lockstep"          # optional: lockstep | realtime (--clock overrides)
    command_key_file = "/etc/pvonav/command.key"   # optional (--command-key-file overrides)

    [robot]                     # optional: the keys' root (--robot, --prefix override)
    name = "r0"
    prefix = "pvonav"

    [hosts.robot]               # each host's launcher opens a router on its loopback port
    listen = ["tcp/192.168.1.10:7447"]  # ... which also listens here, for the other hosts
    port = 7447                 # optional: that loopback port (--port overrides; 0: a free one)

    [hosts.laptop]
    connect = ["tcp/192.168.1.10:7447"]  # ... which joins the robot's router there (--tls: tls/)

    [services.supervisor]       # a service's full name, or planner / estimator
    host = "robot"              # optional when there is one host
    config = "../services/supervisor.toml"  # optional; relative to this file
    [services.supervisor.parameters]        # per-run values over the config file's
    command_rate_hz = 20.0

Without ``[hosts]`` there is one host, ``local``, reached by no other. Every
problem of a file is reported at once, one line each, ``<file>: <field> =
<value>: <what is allowed>`` (:class:`StackFileError`, read with
:mod:`shared.toml_check` as scenarios are); parameters are
checked against the service's own config dataclass, as the service would
load them, before anything starts.

Parsing reads the stack file and the service config files it names, nothing
else: no bus, no processes.

One module: a stack file's tables and the reader that checks them (hosts, endpoints,
services, each service's parameters against its config's schema) are one contract; every
check names a field of the tables above.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal, cast

from services.bof_estimator.config import EstimatorConfig
from services.pvo_planner.config import PlannerConfig
from services.ros2_bridge.config import BridgeConfig
from services.sensor_sim.config import SensorSimConfig
from services.supervisor.config import SupervisorConfig
from shared.config import ConfigError, config_from_mapping
from shared.keys import Keys
from shared.resources import deploy_dir
from shared.scenario import INPUT_MODES, InputMode
from shared.toml_check import Problems, Table, Unset, annotation_problem, kind
from shared.zenoh_config import ZenohOptions

__all__ = [
    "CONFIG_CLASSES",
    "DEFAULT_STACK",
    "OPTIONAL_SERVICES",
    "SCHEMA_VERSION",
    "SERVICE_NAMES",
    "SHORT_NAMES",
    "STACK_DIR",
    "HostSpec",
    "ServiceSpec",
    "StackFile",
    "StackFileError",
    "endpoint_problem",
    "load_stack",
    "parse_stack",
    "service_name",
    "tcp_address",
]

SCHEMA_VERSION: Final = 1
STACK_DIR: Final = deploy_dir("stacks")
DEFAULT_STACK: Final = STACK_DIR / "local.toml"
SERVICE_CONFIG_DIR: Final = deploy_dir("services")
DEFAULT_HOST: Final = "local"
ClockMode = Literal["lockstep", "realtime"]
CLOCK_MODES: Final[tuple[ClockMode, ...]] = ("lockstep", "realtime")
# In the launcher's start order.
SERVICE_NAMES: Final = ("supervisor", "pvo_planner", "bof_estimator", "sensor_sim", "ros2_bridge")
# Not in the default stack: started on request (pvonav up --with, or a stack file naming it).
OPTIONAL_SERVICES: Final = ("ros2_bridge",)
SHORT_NAMES: Final[Mapping[str, str]] = types.MappingProxyType(
    {"planner": "pvo_planner", "estimator": "bof_estimator"}
)
# The launcher composes the services: the one place that knows every service's config class.
CONFIG_CLASSES: Final[Mapping[str, type]] = types.MappingProxyType(
    {
        "supervisor": SupervisorConfig,
        "pvo_planner": PlannerConfig,
        "bof_estimator": EstimatorConfig,
        "sensor_sim": SensorSimConfig,
        "ros2_bridge": BridgeConfig,
    }
)
# Config fields that pvonav up sets on each service's command line, from what: a parameter
# for one of them would be overridden without a word, so it is refused.
_SET_BY_LAUNCHER: Final[Mapping[str, Mapping[str, str]]] = types.MappingProxyType(
    {
        "supervisor": {
            "required_services": "the stack's services",
            "step_s": "the scenario's planner.step_s",
        },
        "bof_estimator": {
            "block_grid_when_congested": "the clock (block in lockstep, drop in realtime)"
        },
        "sensor_sim": {"clock": "the stack's clock (clock = ... or --clock)"},
    }
)
_HOST_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,62}$")
_TCP = re.compile(r"^tcp/(?P<host>\[[^\]]+\]|[^:\[\]]+):(?P<port>[0-9]+)$")
_MAX_PORT = 65535


class StackFileError(ValueError):
    """A stack file that cannot be used; the message lists every problem, one per line.

    Attributes:
        problems: one line per problem, each ``"<file>: <field> = <value>: <what is allowed>"``.
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        super().__init__("\n".join(self.problems))


@dataclass(frozen=True, slots=True, kw_only=True)
class HostSpec:
    """``[hosts.<name>]``: one machine's part of the stack.

    Attributes:
        name: what ``--only`` calls it.
        listen: endpoints where this host's router also listens, for the other hosts.
        connect: routers this host's router joins (another host's part of the stack).
        port: the loopback port of this host's router, for its own services and tools
            (None: ``pvonav up --port``'s default, 7447; 0: a free one).
    """

    name: str
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    port: int | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class ServiceSpec:
    """``[services.<name>]``: one service, where it runs and how it is configured.

    Attributes:
        name: the full service name (``pvo_planner``), whatever the file called it.
        host: the host it runs on.
        config: its TOML configuration file (None: the service's code defaults).
        parameters: values over the config file's, already checked against the
            service's config dataclass.
    """

    name: str
    host: str
    config: Path | None
    parameters: Mapping[str, object] = dataclasses.field(
        default_factory=lambda: types.MappingProxyType({})
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class StackFile:
    """A parsed, checked stack file (module doc)."""

    source: str
    name: str
    description: str
    robot: str
    prefix: str
    scenario: str | None
    input: InputMode | None
    clock: ClockMode | None
    command_key_file: Path | None
    hosts: tuple[HostSpec, ...]
    services: tuple[ServiceSpec, ...]  # in the launcher's start order

    def host(self, name: str) -> HostSpec:
        for host in self.hosts:
            if host.name == name:
                return host
        raise KeyError(name)

    def service(self, name: str) -> ServiceSpec:
        for service in self.services:
            if service.name == name:
                return service
        raise KeyError(name)

    @property
    def service_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.services)

    def services_on(self, host: str) -> tuple[str, ...]:
        return tuple(s.name for s in self.services if s.host == host)

    def host_of(self, service: str) -> str:
        return self.service(service).host

    def select(self, names: Sequence[str]) -> tuple[HostSpec, tuple[str, ...]]:
        """The host and the services that ``--only NAMES`` picks.

        Each name is a service (full or short name) or a host of this file; a
        host stands for all its services. They must all be on one host.

        Raises:
            ValueError: one line saying which name is wrong and why.
        """
        hosts = [h.name for h in self.hosts]
        picked: list[str] = []
        where: dict[str, str] = {}
        for raw in names:
            name = raw.strip()
            if name in hosts:
                where[f"host {name}"] = name
                picked += self.services_on(name)
                continue
            service = service_name(name)
            if service is None:
                raise ValueError(
                    f"{name!r} is not a service ({', '.join(_all_names())}) "
                    f"or a host of {self.source} ({', '.join(hosts)})"
                )
            if service not in self.service_names:
                listed = ", ".join(self.service_names) or "none"
                raise ValueError(f"{name!r} is not in {self.source} (its services: {listed})")
            where[service] = self.host_of(service)
            picked.append(service)
        if not where:
            raise ValueError("names no service or host")
        if len(set(where.values())) > 1:
            spread = ", ".join(f"{name} on {host}" for name, host in where.items())
            raise ValueError(f"one host's part at a time: {spread} ({self.source})")
        host = self.host(next(iter(where.values())))
        return host, tuple(s for s in self.service_names if s in picked)


def service_name(name: str) -> str | None:
    """The full service name of ``name`` (full or short: ``planner``), or None."""
    if name in SERVICE_NAMES:
        return name
    return SHORT_NAMES.get(name)


def _all_names() -> list[str]:
    return [*SERVICE_NAMES, *SHORT_NAMES]


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/HOST:PORT`` endpoint (brackets of an IPv6 host removed),
    or None for another protocol or shape."""
    match = _TCP.match(endpoint.split("#", 1)[0])
    if match is None:
        return None
    return match["host"].strip("[]"), int(match["port"])


# --- reading ---------------------------------------------------------------------------------


def _endpoints(table: Table, key: str) -> tuple[str, ...]:
    value = table.get(key)
    if isinstance(value, Unset):
        return ()
    if not isinstance(value, list):
        table.problems.add(
            table.field(key), 'must be an array of endpoints, e.g. ["tcp/10.0.0.2:7447"]', value
        )
        return ()
    good: list[str] = []
    for i, endpoint in enumerate(value):
        problem = endpoint_problem(endpoint)
        if problem is not None:
            table.problems.add(f"{table.field(key)}[{i}]", problem, endpoint)
        else:
            good.append(cast(str, endpoint))
    return tuple(good)


def endpoint_problem(endpoint: object) -> str | None:
    """Why ``endpoint`` cannot be where a router listens or connects, or None."""
    if not isinstance(endpoint, str):
        return f"must be an endpoint string such as tcp/10.0.0.2:7447, got {kind(endpoint)}"
    try:
        ZenohOptions(connect=(endpoint,))
    except ValueError:
        return "must be an endpoint such as tcp/10.0.0.2:7447 (<protocol>/<address>)"
    address = tcp_address(endpoint)
    if endpoint.startswith("tcp/"):
        if address is None:
            return "must be tcp/HOST:PORT, e.g. tcp/10.0.0.2:7447 or tcp/[fd00::2]:7447"
        host, port = address
        if not 1 <= port <= _MAX_PORT:
            return f"the port must be in [1, {_MAX_PORT}]: the other hosts must know it"
        if not _is_host(host):
            return f"{host!r} is not an IP address or a host name"
    return None


def _is_host(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return bool(re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,252}[A-Za-z0-9])?", host))
    return True


def _read_config(path: Path, *, field: str, problems: Problems) -> dict[str, object] | None:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        problems.add(field, "no such file", str(path))
    except OSError as error:
        problems.add(field, f"cannot be read: {error.strerror or error}", str(path))
    except tomllib.TOMLDecodeError as error:
        problems.add(field, f"not valid TOML: {error}", str(path))
    return None


def _cause(error: ConfigError) -> str:
    return str(error.__cause__ or error)


def _check_parameters(
    service: str,
    *,
    config: Path | None,
    parameters: Mapping[str, object],
    path: str,
    problems: Problems,
) -> bool:
    """Check the config file and ``parameters`` as the service will load them; False on a
    problem (each one reported)."""
    cls = CONFIG_CLASSES[service]
    before = len(problems.lines)
    base: dict[str, object] = {}
    if config is not None:
        data = _read_config(config, field=f"{path}.config", problems=problems)
        if data is not None:
            try:
                config_from_mapping(cls, data, source=str(config))
                base = data
            except ConfigError as error:
                problems.add(f"{path}.config", f"refused: {error}", str(config))
    hints = typing.get_type_hints(cls)
    known = sorted(f.name for f in dataclasses.fields(cls) if f.init)
    launcher = _SET_BY_LAUNCHER.get(service, {})
    for key, value in parameters.items():
        field = f"{path}.parameters.{key}"
        if key not in known:
            allowed = ", ".join(k for k in known if k not in launcher)
            problems.add(field, f"not a parameter of {service}; its parameters: {allowed}", value)
            continue
        if key in launcher:
            problems.add(field, f"set by pvonav up from {launcher[key]}, not here", value)
            continue
        problem = annotation_problem(value, hints[key])
        if problem is not None:
            problems.add(field, problem, value)
            continue
        try:
            config_from_mapping(cls, {**base, key: value}, source=field)
        except ConfigError as error:
            problems.add(field, _cause(error), value)
    if len(problems.lines) == before and parameters:
        try:  # each alone is fine; together (a range's two ends), perhaps not
            config_from_mapping(cls, {**base, **parameters}, source=path)
        except ConfigError as error:
            problems.add(f"{path}.parameters", _cause(error))
    return len(problems.lines) == before


def _relative(value: str, base_dir: Path) -> Path:
    path = Path(value).expanduser()
    return (path if path.is_absolute() else base_dir / path).resolve()


def _parse_hosts(root: Table, problems: Problems) -> list[HostSpec]:
    table = root.table("hosts", required=False)
    if table is None:
        return [] if root.has("hosts") else [HostSpec(name=DEFAULT_HOST)]
    hosts: list[HostSpec] = []
    if not table.data:
        problems.add("hosts", "names no host; leave it out for one host, local")
    for name, value in table.data.items():
        path = f"hosts.{name}"
        if not _HOST_NAME.match(name):
            problems.add(
                path, "a host name is a letter, then letters, digits, _ or - (63 at most)", name
            )
        elif service_name(name) is not None:
            problems.add(path, "a host may not be named as a service (--only takes both)", name)
        if not isinstance(value, Mapping):
            problems.add(path, f"must be a table, got {kind(value)}", value)
            continue
        host = Table(value, path=path, problems=problems)
        listen = _endpoints(host, "listen")
        connect = _endpoints(host, "connect")
        port = host.integer("port", default=None, ge=0, le=_MAX_PORT)
        host.finish()
        hosts.append(HostSpec(name=name, listen=listen, connect=connect, port=port))
        if len(table.data) > 1 and not host.has("listen") and not host.has("connect"):
            problems.add(
                path,
                "one of several hosts needs listen (the others join it) or connect "
                "(it joins a router): it has neither",
            )
    return hosts


def _parse_services(
    root: Table, hosts: Sequence[HostSpec], *, base_dir: Path, problems: Problems
) -> list[ServiceSpec]:
    table = root.table("services", required=False)
    if table is None:
        if not root.has("services"):
            problems.add("services", "missing; expected a [services.<name>] table per service")
        return []
    host_names = [h.name for h in hosts]
    seen: dict[str, str] = {}
    specs: list[ServiceSpec] = []
    if not table.data:
        problems.add("services", "names no service")
    for key, value in table.data.items():
        path = f"services.{key}"
        name = service_name(key)
        if name is None:
            problems.add(path, f"not a service; services: {', '.join(_all_names())}", key)
            continue
        if name in seen:
            problems.add(path, f"the same service as services.{seen[name]}", key)
            continue
        seen[name] = key
        if not isinstance(value, Mapping):
            problems.add(path, f"must be a table, got {kind(value)}", value)
            continue
        service = Table(value, path=path, problems=problems)
        host = service.string("host", default=None)
        if host is None and not service.has("host"):
            if len(hosts) == 1:
                host = hosts[0].name
            elif hosts:
                problems.add(
                    service.field("host"),
                    f"missing; expected one of the hosts {', '.join(host_names)}",
                )
        elif host is not None and host not in host_names:
            known = ", ".join(host_names) or "none"
            problems.add(service.field("host"), f"not a host of this file ({known})", host)
            host = None
        config_text = service.string("config", default=None)
        config: Path | None = SERVICE_CONFIG_DIR / f"{name}.toml"
        if config_text is not None:
            config = _relative(config_text, base_dir)
        elif service.has("config"):
            config = None  # reported
        elif config is not None and not config.is_file():
            config = None  # the service's code defaults
        parameters_table = service.table("parameters", required=False)
        parameters = {} if parameters_table is None else parameters_table.data
        service.finish()
        ok = _check_parameters(
            name, config=config, parameters=parameters, path=path, problems=problems
        )
        if host is not None and ok:
            specs.append(
                ServiceSpec(
                    name=name,
                    host=host,
                    config=config,
                    parameters=types.MappingProxyType(dict(parameters)),
                )
            )
    return sorted(specs, key=lambda s: SERVICE_NAMES.index(s.name))


def parse_stack(data: Mapping[str, object], *, source: str, base_dir: Path) -> StackFile:
    """A :class:`StackFile` from parsed TOML; paths in it are relative to ``base_dir``.

    Raises:
        StackFileError: every problem found, one per line.
    """
    problems = Problems(source)
    root = Table(data, path="", problems=problems)
    root.integer("schema_version", ge=SCHEMA_VERSION, le=SCHEMA_VERSION)
    name = root.string("name")
    description = root.string("description", default="", nonempty=False)
    scenario = root.string("scenario", default=None)
    if scenario is not None and scenario.endswith(".toml"):
        scenario = str(_relative(scenario, base_dir))
    input_mode = root.choice("input", INPUT_MODES, default=None)
    clock = root.choice("clock", CLOCK_MODES, default=None)
    key_text = root.string("command_key_file", default=None)
    robot_name, prefix = Keys().robot, Keys().prefix
    robot_table = root.table("robot", required=False)
    if robot_table is not None:
        robot_name = robot_table.string("name", default=None) or robot_name
        prefix = robot_table.string("prefix", default=None) or prefix
        robot_table.finish()
        for field, value in (("robot.name", robot_name), ("robot.prefix", prefix)):
            try:
                if field == "robot.name":
                    Keys(robot=value)
                else:
                    Keys(prefix=value)
            except ValueError as error:
                problems.add(field, str(error).split(": ", 1)[-1], value)
    hosts = _parse_hosts(root, problems)
    services = _parse_services(root, hosts, base_dir=base_dir, problems=problems)
    root.finish()
    if problems.lines:
        raise StackFileError(problems.lines)
    assert name is not None
    return StackFile(
        source=source,
        name=name,
        description=description or "",
        robot=robot_name,
        prefix=prefix,
        scenario=scenario,
        input=cast(InputMode | None, input_mode),
        clock=cast(ClockMode | None, clock),
        command_key_file=None if key_text is None else _relative(key_text, base_dir),
        hosts=tuple(hosts),
        services=tuple(services),
    )


def load_stack(path_or_name: str | Path) -> StackFile:
    """Load a stack file: a path, or a shipped stack's name (``robot_and_laptop``).

    Raises:
        StackFileError: the file is missing, is not valid TOML, or fails the checks.
    """
    text = str(path_or_name)
    path = Path(path_or_name)
    if not isinstance(path_or_name, Path) and "/" not in text and not text.endswith(".toml"):
        path = STACK_DIR / f"{text}.toml"
    source = str(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        shipped = ", ".join(sorted(p.stem for p in STACK_DIR.glob("*.toml")))
        raise StackFileError([f"{source}: no such stack file (shipped: {shipped})"]) from None
    except OSError as error:
        raise StackFileError([f"{source}: cannot be read: {error.strerror or error}"]) from error
    except tomllib.TOMLDecodeError as error:
        raise StackFileError([f"{source}: not valid TOML: {error}"]) from error
    return parse_stack(data, source=source, base_dir=path.resolve().parent)
