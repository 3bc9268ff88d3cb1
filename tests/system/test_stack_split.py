"""One stack file, two hosts: each runs its part with ``pvonav up --stack FILE --only HOST``.

Two network namespaces joined by a veth pair stand for the robot and the
laptop (the helpers of :mod:`tests.system.test_network`). The stack is the
shipped ``deploy/stacks/robot_and_laptop.toml``, copied with the robot's
address replaced by its end of the veth: the robot's part (simulator and
supervisor) opens the router there, the laptop's part (estimator and
planner) joins it. The robot's part ends at the goal and exits 0 with the
run's summary; the laptop's part, which has no simulator, runs until it is
sent SIGTERM, then exits 0 with its counters.

Both parts share one credentials folder, as two machines would after a copy:
``pvonav keys DIR`` once, then ``pvonav up --stack FILE --only HOST
--credentials DIR --tls`` on each host (a part of a stack across hosts is
refused without them). The laptop's router joins the robot's over mutual TLS
(each proves itself by certificate), every session authenticates with an
identity of that folder, and what each part publishes is checked by the
other's consumers.

Needs root, ``ip netns`` (iproute2) and ``setpriv`` (util-linux); skipped otherwise, with
the reason.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import pytest

from services.launcher.stack_file import STACK_DIR, load_stack

from .test_network import ADDRESS_A, Processes, _netns_problem, two_hosts

pytestmark = pytest.mark.system

ROBOT_ADDRESS_IN_FILE = "192.168.1.10"  # the shipped file's placeholder for the robot's address
RUN_TIMEOUT_S = 360.0  # five processes importing torch on two shared cores, then the crossroad
STOP_TIMEOUT_S = 30.0  # SIGTERM to each service, up to its grace period, then the summary
CLI_TIMEOUT_S = 60.0  # one CLI process on a loaded two-core machine


def split_stack_file(tmp_path: Path) -> Path:
    """The shipped robot-and-laptop stack with the robot's address on the veth."""
    text = (STACK_DIR / "robot_and_laptop.toml").read_text()
    assert ROBOT_ADDRESS_IN_FILE in text
    path = tmp_path / "robot_and_laptop.toml"
    path.write_text(text.replace(ROBOT_ADDRESS_IN_FILE, ADDRESS_A))
    return path


def up_part(stack: Path, *, host: str, prefix: str, out: Path, credentials: Path) -> list[str]:
    return [
        sys.executable, "-m", "services.launcher", "up", "--stack", str(stack), "--only", host,
        "--prefix", prefix, "--out", str(out), "--json", "--credentials", str(credentials),
        "--tls",
    ]  # fmt: skip


def make_keys(folder: Path) -> None:
    """``pvonav keys DIR --tls-host ROBOT``: the one credentials folder both hosts get, with
    certificates for the robot's router, which the laptop's joins over mutual TLS."""
    made = subprocess.run(
        [sys.executable, "-m", "services.launcher", "keys", str(folder), "--tls-host", ADDRESS_A],
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, check=False,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert (folder / "trust.json").is_file() and (folder / "command.key").is_file()


def summary_of(popen: subprocess.Popen[bytes]) -> dict[str, Any]:
    assert popen.stdout is not None
    lines = popen.stdout.read().decode().strip().splitlines()
    assert lines, "no summary on stdout"
    summary: dict[str, Any] = json.loads(lines[-1])
    return summary


def test_one_stack_file_split_across_two_hosts_reaches_the_goal(tmp_path: Path) -> None:
    problem = _netns_problem()
    if problem is not None:
        pytest.skip(problem)
    stack = split_stack_file(tmp_path)
    parsed = load_stack(stack)
    assert parsed.host("robot").listen == (f"tcp/{ADDRESS_A}:7447",)
    assert set(parsed.services_on("robot")) == {"sensor_sim", "supervisor"}
    assert set(parsed.services_on("laptop")) == {"bof_estimator", "pvo_planner"}
    prefix = f"t{uuid.uuid4().hex[:8]}"
    # Without one credentials folder for both parts, a part is refused before it starts.
    alone = subprocess.run(
        [sys.executable, "-m", "services.launcher", "up", "--stack", str(stack), "--only",
         "laptop", "--prefix", prefix, "--out", str(tmp_path / "alone")],
        capture_output=True, text=True, timeout=CLI_TIMEOUT_S, check=False,
    )  # fmt: skip
    assert alone.returncode == 2, alone.stderr
    assert "spans hosts" in alone.stderr and "pvonav keys DIR" in alone.stderr, alone.stderr
    credentials = tmp_path / "credentials"
    make_keys(credentials)
    processes = Processes(tmp_path)
    with two_hosts() as hosts:
        try:
            robot = processes.start(
                "robot",
                ns=hosts.a,
                argv=up_part(
                    stack, host="robot", prefix=prefix, out=tmp_path / "robot",
                    credentials=credentials,
                ),
                stdout_pipe=True,
            )  # fmt: skip
            laptop = processes.start(
                "laptop",
                ns=hosts.b,
                argv=up_part(
                    stack, host="laptop", prefix=prefix, out=tmp_path / "laptop",
                    credentials=credentials,
                ),
                stdout_pipe=True,
            )  # fmt: skip
            try:
                robot_code = robot.wait(timeout=RUN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(
                    f"the robot's part did not end in {RUN_TIMEOUT_S:.0f} s\n{logs(tmp_path)}"
                )
            assert laptop.poll() is None, f"the laptop's part ended by itself\n{logs(tmp_path)}"
            laptop.send_signal(signal.SIGTERM)
            try:
                laptop_code = laptop.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pytest.fail(f"the laptop's part did not stop on SIGTERM\n{logs(tmp_path)}")
            robot_summary, laptop_summary = summary_of(robot), summary_of(laptop)
        finally:
            processes.stop_all()

    assert robot_code == 0, f"robot's part exited {robot_code}: {robot_summary}\n{logs(tmp_path)}"
    assert robot_summary["completed"] is True, robot_summary
    assert robot_summary["reached_goal"] is True, robot_summary
    assert robot_summary["collisions"] == 0, robot_summary
    assert robot_summary["host"] == "robot"
    assert set(robot_summary["services"]) == {"sensor_sim", "supervisor"}
    robot_err = (tmp_path / "robot.log").read_text()
    # Beyond loopback, mutual TLS: no warning about an unencrypted listener.
    assert f"listening for other hosts on tls/{ADDRESS_A}:7447" in robot_err
    assert "without encryption" not in robot_err
    assert "stack ready: supervisor, sensor_sim" in robot_err

    assert laptop_code == 0, f"laptop's part exited {laptop_code}\n{logs(tmp_path)}"
    assert laptop_summary["ground_truth"] is False
    assert laptop_summary["end_reason"] == "signal"
    assert laptop_summary["completed"] is True
    assert laptop_summary["host"] == "laptop"
    services = laptop_summary["services"]
    assert set(services) == {"bof_estimator", "pvo_planner"}
    # Scans crossed the veth to the estimator, and proposals back to the supervisor.
    assert services["bof_estimator"]["messages_in"] > 0, laptop_summary
    assert services["pvo_planner"]["messages_out"] > 0, laptop_summary
    assert "stack ready: pvo_planner, bof_estimator" in (tmp_path / "laptop.log").read_text()
    # A given folder is the user's: neither part removes it.
    assert (credentials / "trust.json").is_file()


def logs(tmp_path: Path) -> str:
    """The launchers' stderr and every service's log, the tail of each."""
    paths = sorted(tmp_path.glob("*.log")) + sorted(tmp_path.glob("*/*.log"))
    return "\n".join(f"--- {p}\n{p.read_text()[-3000:]}" for p in paths)
