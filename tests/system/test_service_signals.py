"""Every service exits 0 within 2 s of SIGINT or SIGTERM, with its session closed; a
service refuses a bad configuration, or none of credentials, with status 2."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_endpoints import free_port
from shared.scenario import load_scenario, with_overrides
from shared.trust import make_credentials

pytestmark = pytest.mark.system

EXIT_DEADLINE_S = 2.0
SERVICES = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")


def _exit_time_s(popen: subprocess.Popen[bytes], signum: int) -> float:
    started = time.monotonic()
    popen.send_signal(signum)
    popen.wait(timeout=10.0)
    return time.monotonic() - started


@pytest.mark.parametrize("first", [signal.SIGINT, signal.SIGTERM])
def test_services_exit_cleanly_within_two_seconds_of_a_signal(first: int, tmp_path: Path) -> None:
    scenario = with_overrides(load_scenario("crossroad"), input="sensor")
    options = StackOptions(
        scenario=scenario,
        scenario_arg="crossroad",
        clock="realtime",
        prefix=f"sig{uuid.uuid4().hex[:8]}",
        run_dir=tmp_path,
    )
    other = signal.SIGTERM if first == signal.SIGINT else signal.SIGINT
    with Stack(options) as stack:
        for name in SERVICES:
            stack.start(name)
        assert stack.wait_alive(SERVICES, timeout_s=60.0), stack.alive()
        for i, name in enumerate(SERVICES):
            popen = stack.processes[name].popen
            elapsed_s = _exit_time_s(popen, first if i % 2 == 0 else other)
            log = stack.processes[name].log_path.read_text()
            assert popen.returncode == 0, (name, popen.returncode, log[-2000:])
            assert elapsed_s <= EXIT_DEADLINE_S, (name, elapsed_s)
            assert "stopped after" in log, (name, log[-2000:])


def test_router_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    credentials = make_credentials(tmp_path / "credentials")
    log = (tmp_path / "router.log").open("wb")
    popen = subprocess.Popen(
        [sys.executable, "-m", "services.router", "--listen", f"tcp/127.0.0.1:{port}",
         "--prefix", f"sig{uuid.uuid4().hex[:8]}", "--credentials", str(credentials)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        while "ready" not in (tmp_path / "router.log").read_text():
            assert time.monotonic() < deadline, (tmp_path / "router.log").read_text()
            assert popen.poll() is None, (tmp_path / "router.log").read_text()
            time.sleep(0.05)
        assert _exit_time_s(popen, signal.SIGTERM) <= EXIT_DEADLINE_S
        assert popen.returncode == 0
    finally:
        if popen.poll() is None:
            popen.kill()
            popen.wait()
        log.close()


def test_a_service_refuses_a_bad_config_with_status_2(tmp_path: Path) -> None:
    bad = tmp_path / "supervisor.toml"
    bad.write_text("command_rate_hz = -5\n")
    credentials = make_credentials(tmp_path / "credentials")
    done = subprocess.run(
        [sys.executable, "-m", "services.supervisor", "--config", str(bad),
         "--credentials", str(credentials),
         "--command-key-file", str(credentials / "command.key"),
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "supervisor.toml" in done.stderr and "command_rate_hz" in done.stderr


def test_a_service_with_credentials_refuses_to_be_a_peer_with_status_2(tmp_path: Path) -> None:
    """A peer would reach the others directly, past the router's access control."""
    credentials = make_credentials(tmp_path / "credentials")
    done = subprocess.run(
        [sys.executable, "-m", "services.supervisor", "--credentials", str(credentials),
         "--command-key-file", str(credentials / "command.key"),
         "--mode", "peer", "--connect", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "joins the router as a client" in done.stderr, done.stderr


def test_a_service_without_credentials_refuses_to_start_with_status_2(tmp_path: Path) -> None:
    """No --credentials and no --insecure: it says how to get them and never joins a bus."""
    key = tmp_path / "k"
    key.write_text("00" * 32)
    done = subprocess.run(
        [sys.executable, "-m", "services.supervisor", "--command-key-file", str(key),
         "--connect", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "no credentials" in done.stderr and "--credentials DIR" in done.stderr, done.stderr
