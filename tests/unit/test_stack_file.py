"""Stack files: every shipped one parses; a bad one is refused with every problem listed.

Also the pure parts of a stack's launch that need no process: which services a
part runs, what the supervisor requires across hosts, where the router listens,
and the parameters written over a service's config file.
"""

from __future__ import annotations

import socket
import textwrap
import tomllib
from pathlib import Path

import pytest

from services.launcher.stack import ALL_SERVICES, OPTIONAL_SERVICES, Stack, StackOptions
from services.launcher.stack_endpoints import is_loopback, listen_problem, router_endpoints
from services.launcher.stack_file import (
    DEFAULT_STACK,
    SERVICE_CONFIG_DIR,
    SERVICE_NAMES,
    STACK_DIR,
    StackFile,
    StackFileError,
    endpoint_problem,
    load_stack,
    service_name,
    tcp_address,
)
from services.sensor_sim.config import SensorSimConfig
from shared.config import load_config_file
from shared.scenario import load_scenario, with_overrides

SHIPPED = sorted(STACK_DIR.glob("*.toml"))


def write(tmp_path: Path, text: str, name: str = "stack.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def refused(path: Path) -> list[str]:
    with pytest.raises(StackFileError) as error:
        load_stack(path)
    assert str(error.value) == "\n".join(error.value.problems)
    return list(error.value.problems)


# --- the shipped files ---------------------------------------------------------------------------


def test_the_shipped_stacks_are_the_documented_ones() -> None:
    names = {p.stem for p in SHIPPED}
    assert {"local", "robot_and_laptop", "ros2_robot_and_laptop"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_stack_file_parses(path: Path) -> None:
    stack = load_stack(path)
    assert stack.name == path.stem
    assert stack.description
    assert stack.services, "a stack runs something"
    for service in stack.services:
        assert service.host in {h.name for h in stack.hosts}
        assert service.config is not None and service.config.is_file(), service
    if stack.scenario is not None:
        load_scenario(stack.scenario)
    # By name as well as by path.
    assert load_stack(path.stem) == stack


def test_the_local_stack_is_the_default_one_every_service_on_one_host() -> None:
    stack = load_stack(DEFAULT_STACK)
    assert [h.name for h in stack.hosts] == ["local"]
    assert stack.hosts[0].listen == () and stack.hosts[0].connect == ()
    assert stack.service_names == ALL_SERVICES
    assert (stack.robot, stack.prefix) == ("r0", "pvonav")
    assert all(s.config == SERVICE_CONFIG_DIR / f"{s.name}.toml" for s in stack.services)
    assert all(not s.parameters for s in stack.services)
    # Nothing pvonav up takes from --scenario, --clock or --input: flags as they were.
    assert (stack.scenario, stack.clock, stack.input) == (None, None, None)


def test_robot_and_laptop_splits_the_robot_side_from_the_computing() -> None:
    stack = load_stack("robot_and_laptop")
    robot, laptop = stack.host("robot"), stack.host("laptop")
    assert robot.listen == ("tcp/192.168.1.10:7447",) and robot.connect == ()
    assert laptop.connect == robot.listen and laptop.listen == ()
    assert set(stack.services_on("robot")) == {"sensor_sim", "supervisor"}
    assert set(stack.services_on("laptop")) == {"bof_estimator", "pvo_planner"}
    assert stack.service("sensor_sim").parameters == {"start_timeout_s": 120.0}


def test_the_ros2_stack_keeps_rmw_zenohd_outside_and_the_laptop_joins_the_robot() -> None:
    stack = load_stack("ros2_robot_and_laptop")
    robot, laptop = stack.host("robot"), stack.host("laptop")
    assert robot.port == 7448  # rmw_zenohd holds 7447
    assert robot.listen == ("tcp/192.168.1.10:7448",) and robot.connect == ()
    assert laptop.connect == robot.listen and laptop.listen == ()
    assert stack.service("ros2_bridge").parameters["ros_connect"] == ["tcp/127.0.0.1:7447"]
    assert set(stack.services_on("robot")) == {"ros2_bridge", "supervisor"}
    assert "sensor_sim" not in stack.service_names


# --- what a file may leave out -----------------------------------------------------------------


def test_a_minimal_file_has_one_host_and_the_services_defaults(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        schema_version = 1
        name = "minimal"
        [services.planner]
        [services.supervisor]
        """,
    )
    stack = load_stack(path)
    assert [h.name for h in stack.hosts] == ["local"]
    assert stack.service_names == ("supervisor", "pvo_planner")  # start order, not file order
    assert stack.service("pvo_planner").host == "local"
    assert stack.service("pvo_planner").config == SERVICE_CONFIG_DIR / "pvo_planner.toml"
    assert stack.description == ""
    assert stack.command_key_file is None


def test_paths_are_relative_to_the_stack_file(tmp_path: Path) -> None:
    (tmp_path / "mine.toml").write_text("max_grid_age_s = 0.5\n")
    (tmp_path / "mission.toml").write_text("")
    path = write(
        tmp_path,
        """
        schema_version = 1
        name = "relative"
        scenario = "mission.toml"
        command_key_file = "keys/command.key"
        [services.pvo_planner]
        config = "mine.toml"
        """,
    )
    stack = load_stack(path)
    assert stack.service("pvo_planner").config == tmp_path / "mine.toml"
    assert stack.scenario == str(tmp_path / "mission.toml")
    assert stack.command_key_file == tmp_path / "keys" / "command.key"


def test_valid_parameters_are_kept_as_given(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        schema_version = 1
        name = "tuned"
        [services.supervisor.parameters]
        command_rate_hz = 50
        velocity_max_mps = [1.0, 1.0]
        [services.sensor_sim.parameters]
        start_timeout_s = 90.0
        """,
    )
    stack = load_stack(path)
    assert stack.service("supervisor").parameters == {
        "command_rate_hz": 50,
        "velocity_max_mps": [1.0, 1.0],
    }


# --- a bad file: every problem, with file, field and value --------------------------------------


BAD = """
schema_version = 2
clock = "fast"
surprise = 1

[robot]
name = "a/b"

[hosts.robot]
listen = ["nonsense", "tcp/10.0.0.1:0"]
port = 70000

[hosts.laptop]

[hosts.planner]
connect = ["tcp/10.0.0.1:7447"]

[services.planner]
host = "laptop"
[services.planner.parameters]
max_grid_age_s = true

[services.pvo_planner]
host = "laptop"

[services.teleporter]
host = "robot"

[services.supervisor]
host = "nowhere"
[services.supervisor.parameters]
command_rate_hz = -1.0
required_services = ["pvo_planner"]
nonsense = 1

[services.sensor_sim]
host = "robot"
colour = "red"
[services.sensor_sim.parameters]
start_timeout_s = "long"

[services.estimator]
host = "laptop"
config = "missing.toml"
"""


def test_a_bad_file_is_refused_with_every_problem_listed(tmp_path: Path) -> None:
    path = write(tmp_path, BAD)
    problems = refused(path)
    expected = [
        ("schema_version = 2", "must be 1"),
        ("name: missing", ""),
        ('clock = "fast"', 'must be one of "lockstep", "realtime"'),
        ("surprise = 1", "unknown key"),
        ('robot.name = "a/b"', "single chunk"),
        ('hosts.robot.listen[0] = "nonsense"', "endpoint"),
        ('hosts.robot.listen[1] = "tcp/10.0.0.1:0"', "port"),
        ("hosts.robot.port = 70000", "[0, 65535]"),
        ("hosts.laptop:", "neither"),
        ('hosts.planner = "planner"', "named as a service"),
        ("services.planner.parameters.max_grid_age_s = true", "must be a number"),
        ('services.pvo_planner = "pvo_planner"', "the same service as services.planner"),
        ('services.teleporter = "teleporter"', "not a service"),
        ('services.supervisor.host = "nowhere"', "not a host of this file"),
        ("services.supervisor.parameters.command_rate_hz = -1.0", "command_rate_hz must be in"),
        ("services.supervisor.parameters.required_services", "set by pvonav up"),
        ("services.supervisor.parameters.nonsense = 1", "not a parameter of supervisor"),
        ('services.sensor_sim.colour = "red"', "unknown key"),
        ('services.sensor_sim.parameters.start_timeout_s = "long"', "must be a number"),
        ("services.estimator.config", "no such file"),
    ]
    for field, words in expected:
        lines = [p for p in problems if f"{path}: {field}" in p]
        assert lines, f"no problem for {field!r} in:\n" + "\n".join(problems)
        assert words in lines[0], lines[0]
    assert len(problems) == len(expected), "\n".join(problems)
    assert all(p.startswith(f"{path}: ") for p in problems)


def test_launcher_set_fields_say_where_they_come_from(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        """
        schema_version = 1
        name = "fighting"
        [services.sensor_sim.parameters]
        clock = "realtime"
        [services.estimator.parameters]
        block_grid_when_congested = true
        [services.supervisor.parameters]
        step_s = 0.1
        """,
    )
    problems = refused(path)
    assert len(problems) == 3, problems
    assert any("the stack's clock" in p for p in problems)
    assert any("the scenario's planner.step_s" in p for p in problems)
    assert any("block in lockstep" in p for p in problems)


def test_a_bad_config_file_is_named_with_its_own_problem(tmp_path: Path) -> None:
    (tmp_path / "bad_planner.toml").write_text("max_grid_age_s = 100.0\n")
    (tmp_path / "broken.toml").write_text("= nope\n")
    path = write(
        tmp_path,
        """
        schema_version = 1
        name = "configs"
        [services.planner]
        config = "bad_planner.toml"
        [services.supervisor]
        config = "broken.toml"
        """,
    )
    problems = refused(path)
    assert len(problems) == 2, problems
    assert "services.planner.config" in problems[0] and "max_grid_age_s" in problems[0]
    assert "services.supervisor.config" in problems[1] and "not valid TOML" in problems[1]


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("schema_version = 1\nname = 'x'\n", "services: missing"),
        ("schema_version = 1\nname = 'x'\nservices = 3\n", "must be a table"),
        ("schema_version = 1\nname = 'x'\nhosts = {}\n[services.planner]\n", "names no host"),
        (
            "schema_version = 1\nname = 'x'\n[hosts.a]\nlisten = ['tcp/10.0.0.1:7447']\n"
            "[hosts.b]\nconnect = ['tcp/10.0.0.1:7447']\n[services.planner]\n",
            "services.planner.host: missing; expected one of the hosts a, b",
        ),
        ("schema_version = 1\nname = 'x'\n[services.planner]\nparameters = 2\n", "a table"),
        (
            "schema_version = 1\nname = 'x'\n[services.planner.parameters]\ndevice = 3\n",
            "services.planner.parameters.device = 3: must be a string",
        ),
        (
            "schema_version = 1\nname = 'x'\n[services.supervisor.parameters]\n"
            "velocity_max_mps = [1.0]\n",
            "must be an array of 2",
        ),
    ],
)
def test_shape_problems(tmp_path: Path, text: str, words: str) -> None:
    problems = refused(write(tmp_path, text))
    assert any(words in p for p in problems), problems


def test_a_missing_or_broken_file_says_so(tmp_path: Path) -> None:
    (missing,) = refused(tmp_path / "nope.toml")
    assert "no such stack file" in missing and "robot_and_laptop" in missing
    (broken,) = refused(write(tmp_path, "name = \n"))
    assert "not valid TOML" in broken
    (by_name,) = refused(Path("no_such_stack"))
    assert "no such stack file" in by_name


# --- --only: a host's part ----------------------------------------------------------------------


def split() -> StackFile:
    return load_stack("robot_and_laptop")


@pytest.mark.parametrize(
    ("names", "host", "services"),
    [
        (["laptop"], "laptop", ("pvo_planner", "bof_estimator")),
        (["robot"], "robot", ("supervisor", "sensor_sim")),
        (["planner", "estimator"], "laptop", ("pvo_planner", "bof_estimator")),
        (["pvo_planner"], "laptop", ("pvo_planner",)),
        (["sensor_sim", "supervisor"], "robot", ("supervisor", "sensor_sim")),
    ],
)
def test_select_picks_one_host_s_part(names: list[str], host: str, services: tuple[str]) -> None:
    picked_host, picked = split().select(names)
    assert picked_host.name == host
    assert picked == services


@pytest.mark.parametrize(
    ("names", "words"),
    [
        (["planner", "supervisor"], "one host's part at a time"),
        (["laptop", "robot"], "one host's part at a time"),
        (["teleporter"], "is not a service"),
        (["ros2_bridge"], "is not in"),
        ([], "names no service"),
    ],
)
def test_select_refuses_what_is_not_one_host(names: list[str], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        split().select(names)


def test_short_and_full_service_names() -> None:
    assert service_name("planner") == "pvo_planner"
    assert service_name("estimator") == "bof_estimator"
    for name in SERVICE_NAMES:
        assert service_name(name) == name
    assert service_name("router") is None
    assert SERVICE_NAMES == ALL_SERVICES + OPTIONAL_SERVICES


# --- endpoints ----------------------------------------------------------------------------------


def test_endpoints() -> None:
    assert tcp_address("tcp/10.0.0.2:7447") == ("10.0.0.2", 7447)
    assert tcp_address("tcp/[fd00::2]:7447") == ("fd00::2", 7447)
    assert tcp_address("udp/10.0.0.2:7447") is None
    assert endpoint_problem("tcp/robot.local:7447") is None
    assert endpoint_problem("tcp/[::]:7447") is None
    assert endpoint_problem("tcp/10.0.0.2") is not None
    assert endpoint_problem("tcp/10.0.0.2:0") is not None  # the other hosts must know the port
    assert endpoint_problem(7447) is not None
    assert is_loopback("tcp/127.0.0.1:7447") and is_loopback("tcp/[::1]:7447")
    assert is_loopback("tcp/localhost:7447")
    assert not is_loopback("tcp/0.0.0.0:7447") and not is_loopback("tcp/10.0.0.2:7447")


def test_the_router_listens_on_loopback_unless_a_wildcard_covers_it() -> None:
    assert router_endpoints(7447, ()) == ("tcp/127.0.0.1:7447", ("tcp/127.0.0.1:7447",))
    local, listen = router_endpoints(7447, ("tcp/10.0.0.1:7447",))
    assert listen == ("tcp/127.0.0.1:7447", "tcp/10.0.0.1:7447")
    local, listen = router_endpoints(7447, ("tcp/0.0.0.0:7447",))
    assert (local, listen) == ("tcp/127.0.0.1:7447", ("tcp/0.0.0.0:7447",))
    _, listen = router_endpoints(7448, ("tcp/0.0.0.0:7447",))
    assert listen == ("tcp/127.0.0.1:7448", "tcp/0.0.0.0:7447")


def test_listen_problem_sees_a_taken_port_and_a_foreign_address() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        assert listen_problem(f"tcp/127.0.0.1:{port}") == f"port {port} is in use"
    assert listen_problem(f"tcp/127.0.0.1:{port}") is None
    # TEST-NET-3 (RFC 5737): on no machine's interface.
    assert "not an address of this machine" in str(listen_problem("tcp/203.0.113.7:7447"))
    assert listen_problem("udp/127.0.0.1:7447") is None  # only tcp is probed


# --- a part of a stack, without starting it ----------------------------------------------------


def part_options(
    tmp_path: Path, stack: StackFile, host: str, *, key_file: Path | None = None
) -> StackOptions:
    scenario = with_overrides(load_scenario("crossroad"), input="sensor")
    _, services = stack.select([host])
    return StackOptions(
        scenario=scenario,
        scenario_arg="crossroad",
        run_dir=tmp_path,
        port=1,
        stack_services=stack.service_names,
        only=frozenset(services),
        host=host,
        configs={s.name: s.config for s in stack.services},
        parameters={s.name: s.parameters for s in stack.services if s.parameters},
        key_file=key_file,
    )


def test_a_part_runs_its_host_s_services_and_the_supervisor_requires_the_whole_stack(
    tmp_path: Path,
) -> None:
    stack = split()
    laptop = part_options(tmp_path / "laptop", stack, "laptop")
    assert laptop.services == ("pvo_planner", "bof_estimator")
    assert not laptop.has_simulator
    robot = Stack(part_options(tmp_path / "robot", stack, "robot"))  # not entered: no router
    assert robot.options.services == ("supervisor", "sensor_sim")
    assert robot.options.has_simulator
    argv = robot.service_argv("supervisor")
    required = [argv[i + 1] for i, a in enumerate(argv) if a == "--require"]
    assert required == ["pvo_planner", "sensor_sim", "bof_estimator"]
    # Perfect input: the simulator is the oracle, no estimator anywhere.
    perfect = StackOptions(
        scenario=load_scenario("crossroad"),
        scenario_arg="crossroad",
        stack_services=stack.service_names,
        only=frozenset(["pvo_planner", "bof_estimator"]),
    )
    assert perfect.services == ("pvo_planner",)


def test_parameters_are_written_over_the_config_file_and_handed_to_the_service(
    tmp_path: Path,
) -> None:
    stack = Stack(part_options(tmp_path, split(), "robot"))
    path = stack.config_path("sensor_sim")
    assert path == tmp_path / "config" / "sensor_sim.toml"
    stack._write_configs()
    written = tomllib.loads(path.read_text())
    shipped = tomllib.loads((SERVICE_CONFIG_DIR / "sensor_sim.toml").read_text())
    assert written == {**shipped, "start_timeout_s": 120.0}
    config = load_config_file(SensorSimConfig, path)
    assert config.start_timeout_s == 120.0
    argv = stack.service_argv("sensor_sim")
    assert argv[argv.index("--config") + 1] == str(path)
    # Without parameters, the service reads its config file as shipped.
    argv = stack.service_argv("supervisor")
    assert argv[argv.index("--config") + 1] == str(SERVICE_CONFIG_DIR / "supervisor.toml")
    assert not (tmp_path / "config" / "supervisor.toml").exists()


def test_a_given_key_file_is_used_not_replaced(tmp_path: Path) -> None:
    key = tmp_path / "fixed.key"
    stack = Stack(part_options(tmp_path / "run", split(), "robot", key_file=key))
    assert stack.key_file == key
    argv = stack.service_argv("supervisor")
    assert argv[argv.index("--command-key-file") + 1] == str(key)
