"""``pvonav goal`` redirects a running ``pvonav up`` stack: the planner's status goes
``moving`` then ``arrived`` for the new goal, and the simulated robot is there.

The stack is ``python -m services.launcher up --clock realtime`` on a copy of
the 2 m corridor (no moving obstacle) whose own goal is moved 20 m further
north, so that the run cannot end at it while the test is under way; its
router listens on a free loopback port under a key prefix of its own. As
soon as the stack is ready the test sends the robot to a point beside its
start, behind it and off the corridor's axis, with ``pvonav goal`` as a user
types it (the tool finds the run's credentials by itself), and listens on the
router for ``nav/status`` and the ground truth, as the ``observer`` identity.

The simulator follows ``nav/goal`` too: its ``reached_goal``/``done`` refer to
the latest goal, so the run ends there and ``pvonav up`` exits 0.
"""

from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from shared.bus import Sample
from shared.keys import Keys
from shared.messages import Goal, GroundTruth, NavStatus, decode
from shared.scenario import Scenario, load_scenario, scenario_to_dict
from shared.trust import stack_credentials_dir

from .conftest import (
    REPO,
    START_TIMEOUT_S,
    secure_session,
    unique_prefix,
    wait_until,
    write_scenario,
)

pytestmark = pytest.mark.system

NEW_GOAL_M = (2.2, -5.5)  # 2.2 m east of the start, below the corridor's right wall
TOOL_TIMEOUT_S = 30.0  # the CLI's start-up on a loaded two-core machine, and its own wait
ARRIVE_TIMEOUT_S = 30.0  # ~6 m at most at 1.5 m/s; the rest is slack for a loaded machine
EXIT_TIMEOUT_S = 30.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def long_corridor(path: Path) -> Scenario:
    """``suite/corridor_2m`` with its corridor 20 m longer and its goal at the far end."""
    data: dict[str, Any] = scenario_to_dict(load_scenario("suite/corridor_2m"))
    extra_m = 20.0
    x_min, y_min, x_max, y_max = data["world"]["bounds_m"]
    data["name"] = "corridor_long"
    data["input"] = "perfect"
    data["max_steps"] = 400  # 80 s: the test's own deadlines end it first
    data["world"]["bounds_m"] = [x_min, y_min, x_max, y_max + extra_m]
    for wall in data["static_obstacles"]:
        cx, cy = wall["center_m"]
        wall["center_m"] = [cx, cy + extra_m / 2]
        wall["size_m"] = [wall["size_m"][0], wall["size_m"][1] + extra_m]
    gx, gy = data["goal"]["position_m"]
    data["goal"]["position_m"] = [gx, gy + extra_m]
    assert not data.get("moving_obstacles")
    return write_scenario(data, path)


class Heard:
    """What the test's session hears: nav statuses, goals and ground truths, in order."""

    def __init__(self) -> None:
        self.statuses: list[NavStatus] = []
        self.goals: list[Goal] = []
        self.truths: list[GroundTruth] = []
        self.cond = threading.Condition()

    def on(self, kind: type[Any], into: list[Any]) -> Any:
        def callback(sample: Sample) -> None:
            message = decode(kind, sample.payload)
            with self.cond:
                into.append(message)
                self.cond.notify_all()

        return callback

    def wait(self, predicate: Any, *, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.cond.wait(remaining)
            return True


@contextmanager
def pvonav_up(tmp_path: Path, scenario_path: Path, *, prefix: str, port: int) -> Iterator[Any]:
    """``python -m services.launcher up --clock realtime``; stopped (SIGINT, then SIGKILL)
    if still running at the end."""
    command = [sys.executable, "-m", "services.launcher", "up", "--scenario", str(scenario_path)]
    command += ["--clock", "realtime", "--prefix", prefix, "--port", str(port)]
    command += ["--out", str(tmp_path / "up"), "--timeout-s", "120"]
    with (
        (tmp_path / "launcher.out").open("wb") as out,
        (tmp_path / "launcher.log").open("wb") as err,
    ):
        launcher = subprocess.Popen(
            command, cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=err
        )
    try:
        yield launcher
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            try:
                launcher.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                launcher.kill()
                launcher.wait()


def test_goal_redirects_the_running_stack(tmp_path: Path) -> None:
    scenario_path = tmp_path / "corridor_long.toml"
    scenario = long_corridor(scenario_path)
    tolerance_m = scenario.goal.tolerance_m
    prefix, port = unique_prefix(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys(prefix=prefix, robot="r0")
    launcher_log = tmp_path / "launcher.log"
    heard = Heard()

    with pvonav_up(tmp_path, scenario_path, prefix=prefix, port=port) as launcher:
        ready = wait_until(
            lambda: "stack ready" in launcher_log.read_text() or launcher.poll() is not None,
            timeout_s=START_TIMEOUT_S,
            poll_s=0.05,
        )
        assert ready and launcher.poll() is None, (
            f"stack not ready in {START_TIMEOUT_S} s: {launcher_log.read_text()[-3000:]}"
        )
        # `pvonav up` made this run's credentials where this machine's tools find them;
        # the test listens as they do (observer), and checks what it hears.
        folder = stack_credentials_dir(port)
        with (
            secure_session(folder, "observer", keys=keys, endpoint=endpoint) as bus,
            bus.subscribe(keys.nav_status, heard.on(NavStatus, heard.statuses)),
            bus.subscribe(keys.goal, heard.on(Goal, heard.goals)),
            bus.subscribe(keys.ground_truth, heard.on(GroundTruth, heard.truths)),
        ):
            x, y = NEW_GOAL_M
            tool = subprocess.run(
                [
                    *(sys.executable, "-m", "services.launcher", "goal", str(x), str(y)),
                    *("--frame", "map", "--wait-s", "10", "--connect", endpoint),
                    *("--prefix", prefix),
                ],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=TOOL_TIMEOUT_S,
                check=False,
            )
            assert tool.returncode == 0, (tool.stdout, tool.stderr)
            match = re.search(r"\(seq (\d+)\) followed after ", tool.stdout)
            assert match, tool.stdout
            seq = int(match.group(1))

            def of_goal() -> list[NavStatus]:
                return [s for s in heard.statuses if s.goal_seq == seq]

            arrived = heard.wait(
                lambda: any(s.state == "arrived" for s in of_goal()), timeout_s=ARRIVE_TIMEOUT_S
            )
            with heard.cond:
                states = [s.state for s in of_goal()]
                statuses = list(heard.statuses)
                truths = list(heard.truths)
            assert arrived, (
                f"no 'arrived' for goal seq {seq} in {ARRIVE_TIMEOUT_S} s: states {states}; "
                f"last truth {truths[-1] if truths else None}"
            )
            assert any(g.seq == seq and g.position_m == NEW_GOAL_M for g in heard.goals)
            # moving, then arrived; never blocked on the way
            assert states[0] == "moving", states
            assert "blocked" not in states, states
            first_arrived = next(s for s in of_goal() if s.state == "arrived")
            assert first_arrived.goal_m == NEW_GOAL_M
            assert statuses.index(first_arrived) > statuses.index(of_goal()[0])

            # The simulated robot is at the new goal (the truth of about when the planner
            # said so: grids are built from the simulator's own pose).
            def at_goal(truth: GroundTruth) -> bool:
                px, py = truth.robot_position_m
                return math.hypot(px - x, py - y) <= tolerance_m

            assert heard.wait(lambda: any(at_goal(t) for t in heard.truths), timeout_s=5.0), (
                f"ground truth never within {tolerance_m} m of {NEW_GOAL_M}: "
                f"last {heard.truths[-1].robot_position_m if heard.truths else None}"
            )

            # The simulator follows nav/goal: the run ends there, reached.
            ended = heard.wait(lambda: any(t.done for t in heard.truths), timeout_s=10.0)
            with heard.cond:
                last = heard.truths[-1]
            assert ended, (
                "the run did not end at the new goal: the simulator's reached_goal/done must "
                f"follow nav/goal (last truth at {last.robot_position_m}, "
                f"reached_goal {last.reached_goal})"
            )
            done = next(t for t in heard.truths if t.done)
            assert done.reached_goal and at_goal(done), done
        try:
            code = launcher.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"pvonav up still running {EXIT_TIMEOUT_S} s after the run ended")
        assert code == 0, launcher_log.read_text()[-3000:]
