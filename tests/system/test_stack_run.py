"""The whole stack as processes: it drives the crossroad, and it cleans up after itself.

* Lockstep over processes is ``pvonav run``: the same world, the same
  grids (through the same wire encoding), the same planner, so the robot's
  positions agree step for step with the one-process loop
  (``run_closed_loop``, torch on one thread as the services are).
* Realtime reaches the goal too (the world steps in wall time; not
  bit-equal, since commands are taken as they come).
* ``pvonav up`` leaves no service behind, whether it is killed with SIGKILL
  (its children die with it: ``setpriv --pdeathsig KILL``) or stopped with
  SIGINT.

The scenario is the shipped crossroad, copied once per test into its
temporary folder, so that the services and the in-process loop read the same
file.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from services.launcher.closed_loop import RunResult, run_closed_loop
from services.launcher.stack import StackOptions
from services.launcher.stack_run import run_stack
from shared.scenario import Scenario, load_scenario, scenario_to_dict, with_overrides

from .conftest import (
    REPO,
    long_crossroad,
    supervisor_stops,
    unique_prefix,
    wait_until,
    write_scenario,
)

pytestmark = pytest.mark.system

RUN_TIMEOUT_S = 120.0
POSITION_TOLERANCE_M = 1e-9
GONE_WITHIN_S = 3.0


def crossroad_copy(path: Path, *, input_mode: str) -> Scenario:
    scenario = with_overrides(load_scenario("crossroad"), input=input_mode)
    return write_scenario(scenario_to_dict(scenario), path)


def run_over_processes(
    scenario: Scenario, path: Path, *, clock: str, run_dir: Path
) -> tuple[RunResult, dict[str, object]]:
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(path),
        clock=clock,
        prefix=unique_prefix(),
        run_dir=run_dir,
    )
    return run_stack(options, timeout_s=RUN_TIMEOUT_S)


def assert_reached_goal_safely(result: RunResult, summary: dict[str, object]) -> None:
    assert summary["completed"], f"run not completed: {summary}"
    assert result.reached_goal, f"goal not reached: {summary}"
    collisions = [s.step for s in result.steps if s.collision]
    assert not collisions, f"collisions at steps {collisions}"


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as every service runs (--threads 1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("input_mode", ["perfect", "sensor"])
def test_lockstep_over_processes_equals_pvonav_run(
    input_mode: str, tmp_path: Path, one_torch_thread: None
) -> None:
    path = tmp_path / "crossroad.toml"
    scenario = crossroad_copy(path, input_mode=input_mode)
    result, summary = run_over_processes(scenario, path, clock="lockstep", run_dir=tmp_path / "run")
    assert_reached_goal_safely(result, summary)

    reference = run_closed_loop(scenario, input_mode=scenario.input, seed=scenario.seed)
    assert reference.reached_goal
    # A difference is a fault in the run over processes: the supervisor's stops say which.
    stops = [
        f"{s['state']} ({s['cause']})"
        for s in supervisor_stops(tmp_path / "run" / "supervisor.log")
        if not s["cause"].startswith("liveliness_lost:")  # the stack stopping at the end
    ]
    assert len(result.steps) == len(reference.steps), (
        f"{len(result.steps)} steps over processes, {len(reference.steps)} in one process; "
        f"supervisor stops: {stops}"
    )
    for ours, theirs in zip(result.steps, reference.steps, strict=True):
        assert ours.step == theirs.step
        dx = abs(ours.robot_position_m[0] - theirs.robot_position_m[0])
        dy = abs(ours.robot_position_m[1] - theirs.robot_position_m[1])
        assert max(dx, dy) <= POSITION_TOLERANCE_M, (
            f"step {ours.step}: {ours.robot_position_m} over processes, "
            f"{theirs.robot_position_m} in one process; supervisor stops: {stops}"
        )
    assert result.time_to_goal_s == reference.time_to_goal_s
    if input_mode == "sensor":
        # The world waits for each step: the estimator never has two scans to choose from.
        estimator_log = (tmp_path / "run" / "bof_estimator.log").read_text()
        assert "could not keep up" not in estimator_log


@pytest.mark.parametrize(
    ("name", "kind"),
    [
        ("suite/corridor_2m", "holonomic"),
        ("suite/gap_off_line", "holonomic"),
        ("suite/head_on_corridor", "holonomic"),
        # A differential-drive robot: body-frame proposals with a turn rate, through the
        # supervisor to the simulated unicycle (scenes without a brake: see issue notes
        # on the supervisor's braking ramp in lockstep).
        ("suite/corridor_2m", "diff_drive"),
        ("suite/gap_off_line", "diff_drive"),
    ],
)
def test_lockstep_over_processes_equals_pvonav_run_on_suite_scenes(
    name: str, kind: str, tmp_path: Path, one_torch_thread: None
) -> None:
    # pvonav's rule, with the route and the static map, over processes as in one.
    path = tmp_path / "scene.toml"
    base = with_overrides(load_scenario(name), robot_kind=kind)
    scenario = write_scenario(scenario_to_dict(base), path)
    assert scenario.robot.kind == kind
    assert scenario.planner.control_rule == "pvonav"
    result, summary = run_over_processes(scenario, path, clock="lockstep", run_dir=tmp_path / "run")
    assert_reached_goal_safely(result, summary)
    reference = run_closed_loop(scenario, input_mode=scenario.input, seed=scenario.seed)
    assert reference.reached_goal
    assert len(result.steps) == len(reference.steps)
    for ours, theirs in zip(result.steps, reference.steps, strict=True):
        dx = abs(ours.robot_position_m[0] - theirs.robot_position_m[0])
        dy = abs(ours.robot_position_m[1] - theirs.robot_position_m[1])
        assert max(dx, dy) <= POSITION_TOLERANCE_M, f"step {ours.step}"
    assert result.time_to_goal_s == reference.time_to_goal_s


HOG_PROCESSES = 2
"""Busy processes beside the stack: as many as the cores CI has, each bounded in time."""


@contextmanager
def cpu_hogs(count: int, *, limit_s: float) -> Iterator[None]:
    """``count`` processes spinning on a core each, for at most ``limit_s``."""
    spin = f"import time\nend = time.monotonic() + {limit_s}\nwhile time.monotonic() < end: pass"
    hogs = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(count)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def test_lockstep_equals_pvonav_run_with_emergency_brakes_beside_a_cpu_hog(
    tmp_path: Path, one_torch_thread: None
) -> None:
    # A crowd where the planner finds no safe velocity (the paper's emergency brake):
    # the supervisor brakes and waits for fresh proposals over processes as in one
    # process (one supervisor core, on simulated time), however starved the services
    # are by the busy processes beside them.
    path = tmp_path / "scene.toml"
    scenario = write_scenario(scenario_to_dict(load_scenario("suite/crowd_16")), path)
    reference = run_closed_loop(scenario, input_mode=scenario.input, seed=scenario.seed)
    assert reference.reached_goal
    brakes = sum(s.braked for s in reference.steps)
    assert brakes >= 1, "the scene no longer makes the planner brake: pick another"
    with cpu_hogs(HOG_PROCESSES, limit_s=RUN_TIMEOUT_S):
        result, summary = run_over_processes(
            scenario, path, clock="lockstep", run_dir=tmp_path / "run"
        )
    assert_reached_goal_safely(result, summary)
    stops = supervisor_stops(tmp_path / "run" / "supervisor.log")
    causes = [s["cause"] for s in stops]
    assert len(result.steps) == len(reference.steps), (
        f"{len(result.steps)} steps over processes, {len(reference.steps)} in one process; "
        f"supervisor stops: {causes}"
    )
    for ours, theirs in zip(result.steps, reference.steps, strict=True):
        assert ours.step == theirs.step
        assert ours.braked == theirs.braked, f"step {ours.step}"
        dx = abs(ours.robot_position_m[0] - theirs.robot_position_m[0])
        dy = abs(ours.robot_position_m[1] - theirs.robot_position_m[1])
        assert max(dx, dy) <= POSITION_TOLERANCE_M, f"step {ours.step}; stops: {causes}"
    assert result.time_to_goal_s == reference.time_to_goal_s
    # Every stop was the planner's (no watchdog fired on a slow step), and the services
    # stopping at the end were shutdowns, not faults: one brake per emergency.
    faults = [c for c in causes if not c.startswith(("shutdown:", "liveliness_lost:"))]
    assert faults and set(faults) == {"no_safe_velocity"}, causes
    # num_brakes counts the times running turned into a stop: at most one per run of
    # braked steps in one process.
    braked = [s.braked for s in reference.steps]
    episodes = sum(b and (i == 0 or not braked[i - 1]) for i, b in enumerate(braked))
    brakes = summary["supervisor_brakes"]
    assert isinstance(brakes, int) and 1 <= brakes <= episodes, summary


def test_realtime_over_processes_reaches_the_goal(tmp_path: Path) -> None:
    path = tmp_path / "crossroad.toml"
    scenario = crossroad_copy(path, input_mode="perfect")
    result, summary = run_over_processes(scenario, path, clock="realtime", run_dir=tmp_path / "run")
    assert_reached_goal_safely(result, summary)
    # Steps follow each other in wall time, not as fast as the services answer.
    assert summary["clock"] == "realtime"


# --- pvonav up leaves nothing behind -----------------------------------------------------------


def processes_with(marker: str, *, besides: int) -> dict[int, str]:
    """Live (not zombie) processes whose command line contains ``marker``, but ``besides``."""
    found: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) in (besides, os.getpid()):
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue  # gone meanwhile
        if marker in cmdline and state not in ("Z", "X"):
            found[int(entry.name)] = cmdline
    return found


def start_up(tmp_path: Path) -> tuple[subprocess.Popen[bytes], str, dict[int, str]]:
    """``python -m services.launcher up`` on a long run; wait for its services' readiness."""
    path = tmp_path / "crossroad_long.toml"
    long_crossroad(path)  # ~30 s to the goal: still running when the launcher is signalled
    prefix = unique_prefix()
    out = tmp_path / "up"
    launcher = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.launcher",
            "up",
            "--scenario",
            str(path),
            "--clock",
            "realtime",
            "--prefix",
            prefix,
            "--port",
            "0",  # a free port: never the default 7447 a person's stack may hold
            "--out",
            str(out),
        ],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "launcher.log").open("wb"),
    )
    services = ("sensor_sim", "pvo_planner", "supervisor")

    def ready() -> bool:
        logs = [out / f"{name}.log" for name in services]
        return all(log.exists() and "ready:" in log.read_text() for log in logs)

    try:
        assert wait_until(ready, timeout_s=60.0, poll_s=0.1), f"services not ready; see {out}"
        children = processes_with(f"--prefix {prefix}", besides=launcher.pid)
        assert len(children) == len(services), f"services of the launcher: {children}"
    except BaseException:
        launcher.kill()
        launcher.wait()
        raise
    return launcher, prefix, children


def test_up_killed_with_sigkill_leaves_no_process(tmp_path: Path) -> None:
    launcher, prefix, children = start_up(tmp_path)
    launcher.send_signal(signal.SIGKILL)
    launcher.wait(timeout=5.0)
    marker = f"--prefix {prefix}"
    gone = wait_until(
        lambda: not processes_with(marker, besides=launcher.pid),
        timeout_s=GONE_WITHIN_S,
        poll_s=0.05,
    )
    remaining = processes_with(marker, besides=launcher.pid)
    for pid in remaining:  # don't leave them to the next test either
        os.kill(pid, signal.SIGKILL)
    assert gone and not remaining, f"left behind after SIGKILL: {remaining} (of {children})"


def test_up_stopped_with_sigint_exits_and_leaves_no_process(tmp_path: Path) -> None:
    launcher, prefix, children = start_up(tmp_path)
    launcher.send_signal(signal.SIGINT)
    try:
        code = launcher.wait(timeout=30.0)  # each service gets a SIGTERM and 3 s of grace
    except subprocess.TimeoutExpired:
        launcher.kill()
        launcher.wait()
        pytest.fail("the launcher did not exit after SIGINT")
    remaining = processes_with(f"--prefix {prefix}", besides=launcher.pid)
    for pid in remaining:
        os.kill(pid, signal.SIGKILL)
    assert not remaining, f"left behind after SIGINT: {remaining} (of {children})"
    assert code == 1, f"exit status {code}: an interrupted run is not completed"
