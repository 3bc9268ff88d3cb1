"""``pvonav up`` without the simulator (a real robot's mode) runs until SIGTERM, then exits 0.

There is no ground truth and so no end and no timeout: the launcher says
the stack is ready, waits for a signal, stops the services and prints what
it can say (run time, the services' counters, the supervisor's counts).
Loopback only, a free port, a key prefix of its own; every wait is bounded.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
from contextlib import ExitStack
from pathlib import Path
from typing import IO

import pytest

from services.launcher.stack_endpoints import free_port
from shared.bus import BusError, Sample
from shared.keys import Keys
from shared.trust import stack_credentials_dir

from .conftest import REPO, secure_session, unique_prefix, wait_until

pytestmark = pytest.mark.system

READY_TIMEOUT_S = 120.0  # three processes importing torch on two shared cores
STATS_TIMEOUT_S = 10.0  # every service reports its counters once a second
STOP_TIMEOUT_S = 30.0  # SIGTERM to each service, up to its grace period, then the summary


class Lines:
    """A stream's lines, read on a thread; ``wait_for`` waits for one with a deadline."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, prefix: str, *, timeout_s: float) -> str | None:
        def found() -> str | None:
            return next((line for line in self.lines if line.startswith(prefix)), None)

        with self._cond:
            self._cond.wait_for(lambda: found() is not None, timeout=timeout_s)
            return found()

    def text(self) -> str:
        self._thread.join(timeout=STOP_TIMEOUT_S)
        with self._cond:
            return "\n".join(self.lines)


def wait_for_stats(
    folder: Path, endpoint: str, keys: Keys, services: set[str], *, timeout_s: float
) -> bool:
    """Whether every one of ``services`` reported its counters within ``timeout_s`` (heard
    on a client of the launcher's router with the run's credentials, as an observer tool
    hears them: sealed by the service itself)."""
    heard: set[str] = set()

    def on_stats(sample: Sample) -> None:
        # <prefix>/<robot>/stats/<service>, sealed by that service's own identity
        if sample.origin is not None and sample.key == keys.stats(sample.origin.identity):
            heard.add(sample.origin.identity)

    with ExitStack() as exits:
        try:
            bus = exits.enter_context(
                secure_session(folder, "observer", keys=keys, endpoint=endpoint)
            )
        except BusError:
            return False
        exits.enter_context(bus.subscribe(keys.stats_all, on_stats))
        return wait_until(lambda: services <= heard, timeout_s=timeout_s, poll_s=0.05)


def test_up_without_the_simulator_runs_until_sigterm_and_exits_0_with_a_summary(
    tmp_path: Path,
) -> None:
    out = tmp_path / "up"
    keys = Keys(prefix=unique_prefix(), robot="r0")
    port = free_port()
    command = [
        sys.executable, "-m", "services.launcher", "up", "--scenario", "crossroad",
        "--input", "sensor", "--without", "sensor_sim", "--prefix", keys.prefix,
        "--port", str(port), "--out", str(out), "--json",
    ]  # fmt: skip
    launcher = subprocess.Popen(
        command,
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert launcher.stdout is not None and launcher.stderr is not None
    stdout, stderr = Lines(launcher.stdout), Lines(launcher.stderr)
    try:
        ready = stderr.wait_for("stack ready:", timeout_s=READY_TIMEOUT_S)
        assert ready == "stack ready: supervisor, pvo_planner, bof_estimator", stderr.text()
        assert launcher.poll() is None, "the launcher ended by itself"
        services = {"supervisor", "pvo_planner", "bof_estimator"}
        endpoint = f"tcp/127.0.0.1:{port}"
        folder = stack_credentials_dir(port)  # this run's, where the tools find them
        assert folder.is_dir(), f"no credentials in {folder}"
        assert wait_for_stats(folder, endpoint, keys, services, timeout_s=STATS_TIMEOUT_S), (
            stderr.text()
        )
        launcher.send_signal(signal.SIGTERM)
        code = launcher.wait(timeout=STOP_TIMEOUT_S)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    err = stderr.text()
    assert code == 0, err
    assert not stack_credentials_dir(port).exists(), "the run's credentials outlived it"
    assert "Traceback" not in err
    assert "running until Ctrl-C or SIGTERM" in err
    summary = json.loads(stdout.text().splitlines()[-1])
    assert summary["ground_truth"] is False
    assert summary["end_reason"] == "signal"
    assert summary["completed"] is True
    assert summary["run_time_s"] >= 0.0
    assert summary["scenario"] == "crossroad"
    assert "reached_goal" not in summary  # nothing is known of the world without ground truth
    counters = summary["services"]
    assert set(counters) == {"supervisor", "pvo_planner", "bof_estimator"}
    assert all(c["exit_code"] == 0 for c in counters.values()), counters
    assert all(isinstance(c["messages_in"], int) for c in counters.values()), counters
    assert counters["supervisor"]["messages_out"] > 0, counters  # its zero commands, its state
    supervisor = summary["supervisor"]
    assert supervisor is not None, summary
    assert {"state", "commands", "proposals", "rejected", "stale", "brakes"} <= set(supervisor)
    assert isinstance(summary["supervisor_brakes"], int)
    assert not (out / "trajectory.json").exists()  # no steps: no trajectory
