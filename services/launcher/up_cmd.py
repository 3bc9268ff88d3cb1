"""``pvonav up``: the stack, each service its own process, over Zenoh
(:mod:`services.launcher.stack`), on one host or, with a stack file
(:mod:`services.launcher.stack_file`), one host's part of several.

Every argument is checked before anything starts: a refused one is one line on stderr and
exit status 2.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from services.launcher.args import add_scenario_arguments, map_from, print_summary
from shared.exit_codes import EXIT_BAD_INPUT
from shared.scenario import load_scenario, with_overrides
from shared.tool_bus import DEFAULT_PORT

if TYPE_CHECKING:
    from services.launcher.stack import StackOptions
    from services.launcher.stack_file import HostSpec, StackFile

__all__ = ["add_parser", "cmd"]

UP_DEFAULT_TIMEOUT_S = 300.0  # a run with the simulator; without it, none


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "up",
        help="run the stack, each service its own process, over Zenoh (on one host or several)",
        description=(
            "Starts a Zenoh router session on 127.0.0.1 (multicast scouting off) and the "
            "services as processes (sensor_sim, bof_estimator in sensor mode, pvo_planner, "
            "supervisor), waits until all are alive, runs to the goal or the step limit, prints "
            "the same summary as `pvonav run` plus per-service counters, and stops everything. "
            "--stack FILE says which services run on which host, with which configuration and "
            "parameters, over which endpoints; --only runs one host's part of it. Without the "
            "simulator (--without sensor_sim, a real robot, or a part without it) there is no "
            "ground truth: it runs until Ctrl-C or SIGTERM, then prints what it can (run time, "
            "the services' and the supervisor's counters) and exits 0."
        ),
    )
    add_scenario_arguments(p, scenario_required=False)
    p.add_argument(
        "--stack",
        metavar="FILE",
        help="a stack file (TOML): the services, their hosts, config files and parameters, "
        "the Zenoh endpoints; a path, or a shipped stack's name (local, robot_and_laptop, "
        "ros2_robot_and_laptop in deploy/stacks/; default: local, every service here)",
    )
    p.add_argument(
        "--only",
        action="append",
        metavar="NAMES",
        help="run only one host's part of the stack: a host of the stack file, or "
        "comma-separated services on one host (planner, estimator, supervisor, sensor_sim, "
        "ros2_bridge, or the full names pvo_planner, bof_estimator); repeatable",
    )
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="lockstep: deterministic, the world waits for each command; realtime: the "
        "world steps in wall time (default: the stack file's, else lockstep)",
    )
    p.add_argument(
        "--without",
        action="append",
        default=[],
        choices=("sensor_sim",),
        help="do not start this service (real sensor publishers replace the simulator; "
        "then it runs until Ctrl-C or SIGTERM)",
    )
    p.add_argument(
        "--with",
        dest="with_services",
        action="append",
        default=[],
        choices=("ros2_bridge",),
        help="also start this service (ros2_bridge: a ROS 2 robot over Zenoh; see README)",
    )
    p.add_argument("--robot", help="robot name in the keys (default: the stack file's, r0)")
    p.add_argument("--prefix", help="key prefix (default: the stack file's, pvonav)")
    p.add_argument("--out", type=Path, help="directory for logs, trajectory.json and run.png")
    p.add_argument(
        "--port",
        type=int,
        help=f"the launcher's router listens on tcp/127.0.0.1:PORT for this machine's services "
        f"and tools (default: the stack host's port, else {DEFAULT_PORT}, where pvonav "
        "list/echo/hz/estop/view connect by default; 0: any free port)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="where the router also listens, for the other hosts' parts "
        "(e.g. tcp/0.0.0.0:7447; repeatable; replaces the stack host's listen). Every "
        "session authenticates; add --tls to encrypt and use certificates beyond loopback",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="join the router at ENDPOINT (another host's pvonav up; with --credentials, --tls) "
        "instead of listening for other hosts (repeatable; replaces the stack host's connect, "
        "and its listen unless --listen is given)",
    )
    p.add_argument(
        "--command-key-file",
        type=Path,
        metavar="PATH",
        help="sign and check commands with this key (hex, at least 16 bytes; shared/auth.py) "
        "instead of a fresh one per run, so the robot's side keeps it across runs; the same "
        "file on every host when the supervisor and the robot's side run on different hosts "
        "(default: the stack file's command_key_file, else a fresh key in the logs folder)",
    )
    p.add_argument(
        "--credentials",
        type=Path,
        metavar="DIR",
        help="the identities' credentials folder (`pvonav keys DIR`), the same on every host "
        "of a stack across hosts (default: fresh ones for this run, removed at exit, found by "
        "this machine's pvonav list/echo/hz/estop/goal/record/view)",
    )
    p.add_argument(
        "--tls",
        action="store_true",
        help="listen beyond loopback with mutual TLS (tls/ endpoints, one certificate per "
        "identity): fresh credentials get a CA and certificates; a --credentials folder must "
        "have been made with `pvonav keys --tls-host ...`",
    )
    p.add_argument(
        "--tls-host",
        action="append",
        default=[],
        metavar="HOST",
        help="with --tls and fresh credentials: a further name or address the other hosts "
        "reach this router at (default: the --listen addresses, or this machine's name and "
        "addresses for 0.0.0.0)",
    )
    p.add_argument(
        "--timeout-s",
        type=float,
        help=f"stop after this long (default: {UP_DEFAULT_TIMEOUT_S:.0f} s where this part runs "
        "the simulator; without it, no limit: until Ctrl-C or SIGTERM)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads per service")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")


class _UpRefused(Exception):
    """An argument of ``pvonav up`` refused before anything starts: one line, exit status 2."""


def _up_names(values: Sequence[str]) -> list[str]:
    """``--only a,b --only c``: the names, in order."""
    return [name.strip() for value in values for name in value.split(",") if name.strip()]


def _up_part(args: argparse.Namespace, stack: StackFile) -> tuple[HostSpec, frozenset[str] | None]:
    """The host whose part this launcher runs, and the services of it (None: all of the file)."""
    if args.only:
        names = _up_names(args.only)
        if not names:
            raise _UpRefused("--only: give a host or services, e.g. --only planner,estimator")
        try:
            host, services = stack.select(names)
        except ValueError as error:
            raise _UpRefused(f"--only: {error}") from None
        return host, frozenset(services) | frozenset(args.with_services)
    if len(stack.hosts) > 1:
        parts = "; ".join(
            f"{h.name}: {', '.join(stack.services_on(h.name)) or 'the router only'}"
            for h in stack.hosts
        )
        raise _UpRefused(
            f"{stack.source} spans {len(stack.hosts)} hosts ({parts}): run each host's part "
            "there with --only HOST"
        )
    return stack.hosts[0], None


def _up_key_file(args: argparse.Namespace, stack: StackFile) -> Path | None:
    """The command key file given (checked), or None for a fresh key per run."""
    from shared.auth import load_key

    path: Path | None = args.command_key_file
    given = "--command-key-file"
    if path is None and stack.command_key_file is not None:
        path, given = stack.command_key_file, f"command_key_file of {stack.source}"
    if path is None:
        return None
    try:
        load_key(path)
    except ValueError as error:
        raise _UpRefused(f"{given} refused: {error}") from None
    return path.resolve()


def _up_credentials(args: argparse.Namespace, stack: StackFile) -> Path | None:
    """The credentials folder given (checked), or None for fresh ones; a stack across hosts
    needs one folder shared by all of them."""
    from shared.trust import credentials_problem

    path: Path | None = args.credentials
    if path is None:
        return None
    problem = credentials_problem(path)
    if problem is not None:
        raise _UpRefused(f"--credentials refused: {problem}")
    if args.tls and not (path / "tls" / "ca.pem").is_file():
        raise _UpRefused(
            f"--tls: {path} has no certificates; make it with `pvonav keys {path} --tls-host HOST`"
        )
    return path.resolve()


def _up_check_credentials_shared(stack: StackFile, options: StackOptions) -> None:
    """The parts of a stack across hosts share one credentials folder, and their routers
    prove themselves to each other with certificates."""
    across = len(stack.hosts) > 1 or bool(options.connect)
    if options.credentials is None and across:
        where = f"{stack.source} spans hosts" if len(stack.hosts) > 1 else "--connect"
        raise _UpRefused(
            f"{where}: every host needs the same identities; make them once with "
            "`pvonav keys DIR --tls-host ROUTER_ADDRESS`, copy DIR to each host, give "
            "--credentials DIR --tls"
        )
    if across and not options.tls:
        raise _UpRefused(
            "routers of different hosts authenticate each other by certificate: give --tls "
            "(with credentials made by `pvonav keys DIR --tls-host ROUTER_ADDRESS`)"
        )


def _up_check_key_shared(
    stack: StackFile, services: Sequence[str], *, host: HostSpec, key_file: Path | None
) -> None:
    """A supervisor and a robot side on different hosts need one key file, given on both."""
    from services.launcher.stack import COMMAND_KEY_USERS

    where = {
        s: stack.host_of(s) if s in stack.service_names else host.name
        for s in services
        if s in COMMAND_KEY_USERS
    }
    if key_file is None and len(set(where.values())) > 1:
        spread = ", ".join(f"{s} on {h}" for s, h in where.items())
        raise _UpRefused(
            f"{spread} share the command key: give the same --command-key-file on each host "
            f"(or command_key_file in {stack.source})"
        )


def _up_endpoints(
    args: argparse.Namespace, host: HostSpec
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Where this part's router listens for other hosts, and which routers it joins."""
    from services.launcher.stack_file import endpoint_problem

    for flag, values in (("--listen", args.listen), ("--connect", args.connect)):
        for endpoint in values:
            problem = endpoint_problem(endpoint)
            if problem is not None:
                raise _UpRefused(f"{flag} {endpoint!r}: {problem}")
    connect = tuple(args.connect) or host.connect
    listen = host.listen if not args.connect else ()  # --connect alone: joining, not listening
    return tuple(args.listen) or listen, connect


def _checked_map_path(args: argparse.Namespace) -> Path | None:
    """``--map`` for the planner service, checked here so a bad one fails before any start."""
    map_from(args)
    return None if args.map is None else args.map.resolve()


def _up_options(args: argparse.Namespace, stack: StackFile) -> tuple[StackOptions, float | None]:
    """What ``pvonav up`` runs, from the stack file and the flags (flags win), and its timeout.

    Raises:
        _UpRefused: an argument is wrong (one line).
        ScenarioError, MapError: the scenario or the map is refused.
    """
    from services.launcher.stack import StackOptions
    from shared.keys import Keys

    host, only = _up_part(args, stack)
    bridge = "ros2_bridge" in args.with_services and "ros2_bridge" not in stack.service_names
    if bridge and len(stack.hosts) > 1:
        raise _UpRefused(
            f"--with ros2_bridge: {stack.source} spans hosts; name the bridge's host there "
            "([services.ros2_bridge] host = ...)"
        )
    key_file = _up_key_file(args, stack)
    credentials = _up_credentials(args, stack)
    listen, connect = _up_endpoints(args, host)
    port = args.port if args.port is not None else host.port
    port = DEFAULT_PORT if port is None else port
    if not 0 <= port <= 65535:
        raise _UpRefused(f"--port {port}: must be in [0, 65535] (0: any free port)")
    if args.timeout_s is not None and not args.timeout_s > 0:
        raise _UpRefused(f"--timeout-s {args.timeout_s}: must be > 0")
    robot = args.robot if args.robot is not None else stack.robot
    prefix = args.prefix if args.prefix is not None else stack.prefix
    try:
        Keys(prefix=prefix, robot=robot)
    except ValueError as error:
        raise _UpRefused(f"--robot/--prefix: {error}") from None
    scenario_arg = args.scenario if args.scenario is not None else stack.scenario
    if scenario_arg is None:
        raise _UpRefused(
            f"give --scenario (a shipped name such as crossroad, or a TOML file), or "
            f"scenario = ... in {stack.source}"
        )
    scenario = with_overrides(
        load_scenario(scenario_arg),
        input=args.input if args.input is not None else stack.input,
        sensor_range_m=args.sensor_range_m,
        seed=args.seed,
        robot_kind=args.robot_kind,
    )
    options = StackOptions(
        scenario=scenario,
        scenario_arg=scenario_arg,
        clock=args.clock or stack.clock or "lockstep",
        without=frozenset(args.without),
        with_services=frozenset(args.with_services),
        prefix=prefix,
        robot=robot,
        threads=args.threads,
        port=port or None,
        map_path=_checked_map_path(args),
        stack_services=stack.service_names,
        only=only,
        host=host.name,
        listen=listen,
        connect=connect,
        key_file=key_file,
        credentials=credentials,
        tls=bool(args.tls),
        tls_hosts=tuple(args.tls_host),
        configs={s.name: s.config for s in stack.services},
        parameters={s.name: s.parameters for s in stack.services if s.parameters},
    )
    _up_check_key_shared(
        stack,
        options.all_services,
        host=host,
        key_file=key_file if credentials is None else credentials / "command.key",
    )
    if args.timeout_s is not None:
        timeout_s: float | None = args.timeout_s
    else:
        timeout_s = UP_DEFAULT_TIMEOUT_S if options.has_simulator else None
    return options, timeout_s


def _up_check_listen(options: StackOptions) -> None:
    """Refuse, before anything starts, a port in use or an address not on this machine."""
    from services.launcher.stack_endpoints import listen_problem, port_in_use, router_endpoints

    if options.port is None:
        listen: tuple[str, ...] = options.listen  # the loopback one: a free port, found later
    else:
        local, listen = router_endpoints(options.port, options.listen)
        if local in listen and port_in_use(options.port):
            raise _UpRefused(f"port {options.port} is in use (use --port)")
        listen = tuple(e for e in listen if e != local)
    for endpoint in listen:
        problem = listen_problem(endpoint)
        if problem is not None:
            raise _UpRefused(f"cannot listen on {endpoint}: {problem}")


def cmd(args: argparse.Namespace) -> int:
    import dataclasses

    from services.launcher.report import write_report
    from services.launcher.stack_endpoints import is_loopback, tls_beyond_loopback
    from services.launcher.stack_file import DEFAULT_STACK, StackFileError, load_stack
    from services.launcher.stack_run import run_stack

    try:
        stack = load_stack(args.stack if args.stack is not None else DEFAULT_STACK)
    except StackFileError as error:
        print(f"pvonav up: stack file refused:\n{error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        options, timeout_s = _up_options(args, stack)
        _up_check_listen(options)
        _up_check_credentials_shared(stack, options)
    except _UpRefused as error:
        print(f"pvonav up: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    run_dir = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="pvonav-up-"))
    options = dataclasses.replace(options, run_dir=run_dir)
    for endpoint in options.listen:
        if not is_loopback(endpoint) and not options.tls:
            print(
                f"pvonav up: warning: the router listens on {endpoint}, beyond this machine, "
                "without encryption: sessions authenticate and messages are signed, but anyone "
                "on that network can read them; use --tls",
                file=sys.stderr,
            )
    where = f"tcp/127.0.0.1:{options.port}" if options.port is not None else "a free port"
    listen, connect = options.listen, options.connect
    if options.tls:
        listen, connect = tls_beyond_loopback(listen), tls_beyond_loopback(connect)
    others = "".join(
        [
            f", listening for other hosts on {', '.join(listen)}" if listen else "",
            f", joining {', '.join(connect)}" if connect else "",
        ]
    )
    from shared.trust import stack_credentials_dir

    creds = options.credentials or (
        stack_credentials_dir(options.port) if options.port is not None else "a fresh folder"
    )
    files = f"logs in {run_dir}, credentials {creds}"
    if options.key_file is not None:
        files += f", command key {options.key_file}"
    print(f"pvonav up: router on {where}{others}; {files}", file=sys.stderr)
    if len(stack.hosts) > 1 or options.only is not None:
        elsewhere = [s for s in options.all_services if s not in options.services]
        print(
            f"pvonav up: host {options.host} of {stack.source}: "
            f"{', '.join(options.services) or 'the router only'}"
            + (f" (elsewhere: {', '.join(elsewhere)})" if elsewhere else ""),
            file=sys.stderr,
        )
    if not options.has_simulator and timeout_s is None:
        print("pvonav up: no simulator here: running until Ctrl-C or SIGTERM", file=sys.stderr)
    result, summary = run_stack(options, timeout_s=timeout_s, on_ready=_print_ready)
    if result.steps:
        brakes = summary.get("supervisor_brakes")
        paths = write_report(
            result, run_dir, supervisor_brakes=brakes if isinstance(brakes, int) else None
        )
        summary["outputs"] = {k: str(v) for k, v in paths.items()}
    print_summary(summary, as_json=args.json)
    return 0 if summary["completed"] else 1


def _print_ready(services: Sequence[str]) -> None:
    """One line, on stderr beside the launcher's other status lines, once all are alive."""
    print(f"stack ready: {', '.join(services)}", file=sys.stderr, flush=True)
