"""``pvonav up`` as a user runs it: the "stack ready" line, and strict JSON from a realtime run.

One realtime run of the shipped occlusion scenario (three services, a few
seconds to the goal), on a free port under a key prefix of its own; every
wait is bounded.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO, unique_prefix

pytestmark = pytest.mark.system

UP_TIMEOUT_S = 180.0  # start-up (three processes importing torch on two cores) and the run


def refuse_constant(name: str) -> object:
    raise ValueError(f"not JSON: {name}")


def test_up_says_when_the_stack_is_ready_and_writes_strict_json(tmp_path: Path) -> None:
    out = tmp_path / "up"
    command = [
        sys.executable,
        "-m",
        "services.launcher",
        "up",
        "--scenario",
        "occlusion",
        "--clock",
        "realtime",  # a step no proposal answered has NaN numbers: null in the JSON
        "--prefix",
        unique_prefix(),
        "--port",
        "0",
        "--out",
        str(out),
        "--timeout-s",
        "60",
        "--json",
    ]
    try:
        done = subprocess.run(
            command,
            cwd=REPO,
            check=False,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=UP_TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as error:
        pytest.fail(f"pvonav up did not end within {UP_TIMEOUT_S:.0f} s; stderr: {error.stderr!r}")
    lines = done.stderr.splitlines()
    ready = [i for i, line in enumerate(lines) if line.startswith("stack ready:")]
    assert len(ready) == 1, done.stderr
    assert lines[ready[0]] == "stack ready: supervisor, pvo_planner, sensor_sim"
    router = [i for i, line in enumerate(lines) if line.startswith("pvonav up: router on")]
    assert router and router[0] < ready[0], done.stderr
    assert "Traceback" not in done.stderr

    summary = json.loads(done.stdout.splitlines()[-1], parse_constant=refuse_constant)
    assert isinstance(summary["supervisor_brakes"], int), summary
    assert summary["completed"], summary
    trajectory = out / "trajectory.json"
    document = json.loads(trajectory.read_text(), parse_constant=refuse_constant)
    assert document["steps"], "no step recorded"
    assert done.returncode == 0, done.stderr
