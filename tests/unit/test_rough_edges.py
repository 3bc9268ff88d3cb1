"""Rough edges of the command line: --version, closed pipes, strict JSON, brakes in the
picture's title, a port in use, references to files, the readiness wait."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from services.launcher import cli, up_cmd
from services.launcher.args import print_summary
from services.launcher.closed_loop import ObstacleRecord, RunResult, StepRecord
from services.launcher.report import run_title, strict_json, write_report
from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_endpoints import port_in_use
from services.launcher.stack_run import StackRun
from shared.bus import Sample
from shared.messages import SupervisorState, encode
from shared.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
COMMAND_TIMEOUT_S = 120.0  # a Python process importing torch on two shared cores


def refuse_constant(name: str) -> object:
    raise ValueError(f"not JSON: {name}")


def strict_loads(text: str) -> object:
    """``json.loads`` that refuses NaN, Infinity and -Infinity, as strict parsers do."""
    return json.loads(text, parse_constant=refuse_constant)


def pvonav(*args: str, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.launcher", *args],
        cwd=REPO,
        check=False,
        stdin=subprocess.DEVNULL,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
        **kwargs,
    )


# --- 1. --version -----------------------------------------------------------------------------


def test_version_prints_the_package_version_and_exits_0(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out == f"pvonav {importlib.metadata.version('pvonav')}\n"


# --- 2. a closed pipe -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "buffered"),
    [
        # Block-buffered stdout: the help text waits in the buffer until the final flush.
        (("--help",), True),
        # Unbuffered: the summary's print itself meets the closed pipe.
        (("run", "--scenario", "occlusion", "--json"), False),
    ],
    ids=["help-buffered", "run-json-unbuffered"],
)
def test_a_closed_stdout_exits_141_without_a_traceback(
    args: tuple[str, ...], buffered: bool
) -> None:
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the command writes anything
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    if not buffered:
        env["PYTHONUNBUFFERED"] = "1"
    try:
        done = pvonav(*args, stdout=write_end, stderr=subprocess.PIPE, env=env)
    finally:
        os.close(write_end)
    assert "Traceback" not in done.stderr
    assert "BrokenPipeError" not in done.stderr
    assert "Exception ignored" not in done.stderr
    assert done.returncode == cli.EXIT_BROKEN_PIPE == 141, done.stderr


# --- 3. strict JSON ---------------------------------------------------------------------------


def run_with_non_finite_values() -> RunResult:
    """One step whose numbers are missing (realtime: no proposal) or unbounded."""
    scenario = load_scenario("occlusion")
    result = RunResult(scenario=scenario, input_mode="perfect", seed=0)
    result.steps.append(
        StepRecord(
            step=0,
            time_s=0.0,
            robot_position_m=(0.0, 0.0),
            robot_velocity_mps=(0.0, 0.0),
            command_mps=(0.1, 0.0),
            braked=False,
            num_safe=0,
            num_candidates=0,
            p_collision=math.nan,
            t_coll_s=math.inf,
            planner_ms=math.nan,
            clearance_m=math.inf,  # min_clearance_m: inf
            collision=False,
            obstacles=(ObstacleRecord(name="o", position_m=(3.0, 0.0), velocity_mps=(0.0, 0.0)),),
        )
    )
    # No robot step before the crossing: approach_speed_mps is NaN.
    result.obstacle_tracks["o"] = [(0.0, 3.0, 0.0)]
    return result


def test_the_fixture_holds_nan_and_inf() -> None:
    summary = run_with_non_finite_values().summary()
    assert summary["min_clearance_m"] == math.inf
    crossings = summary["crossings"]
    assert isinstance(crossings, list)
    assert math.isnan(crossings[0]["approach_speed_mps"])


def test_trajectory_json_is_strict_json_with_null_for_non_finite(tmp_path: Path) -> None:
    paths = write_report(run_with_non_finite_values(), tmp_path)
    document = strict_loads(paths["trajectory"].read_text())
    assert isinstance(document, dict)
    assert document["summary"]["min_clearance_m"] is None
    assert document["summary"]["crossings"][0]["approach_speed_mps"] is None
    (step,) = document["steps"]
    assert step["p_collision"] is None
    assert step["t_coll_s"] is None
    assert step["clearance_m"] is None
    assert step["command_mps"] == [0.1, 0.0]


def test_the_json_summary_line_is_strict_json(capsys: pytest.CaptureFixture[str]) -> None:
    summary = run_with_non_finite_values().summary()
    print_summary(summary, as_json=True)
    line = capsys.readouterr().out.strip()
    parsed = strict_loads(line)
    assert isinstance(parsed, dict)
    assert parsed["min_clearance_m"] is None
    assert parsed["crossings"][0]["approach_speed_mps"] is None


def test_strict_json_keeps_finite_values() -> None:
    value = {"a": [1, 2.5, None, True, "x"], "b": (-math.inf, 0.0), "c": {"d": math.nan}}
    assert strict_loads(strict_json(value)) == {
        "a": [1, 2.5, None, True, "x"],
        "b": [None, 0.0],
        "c": {"d": None},
    }


# --- 4. brakes in the picture's title ---------------------------------------------------------


def test_title_counts_planner_and_supervisor_brakes() -> None:
    result = run_with_non_finite_values()
    result.steps.append(dataclasses.replace(result.steps[0], step=1, time_s=0.2, braked=True))
    assert run_title(result).endswith("0 collisions, 1 planner brakes")
    title = run_title(result, supervisor_brakes=3)
    assert title.endswith("0 collisions, 1 planner brakes, 3 supervisor brakes")


def test_up_keeps_the_supervisors_latest_brake_count() -> None:
    run = StackRun()

    def state(seq: int, num_brakes: int) -> Sample:
        message = SupervisorState(
            seq=seq,
            stamp_ns=1,
            state="braking",
            reason="stale proposal",
            since_ns=1,
            num_commands=seq,
            num_proposals=seq,
            num_rejected=0,
            num_stale=0,
            num_brakes=num_brakes,
        )
        return Sample(key="pvonav/r0/supervisor/state", payload=encode(message))

    assert run.supervisor_state is None
    run.on_supervisor_state(state(5, 2))
    run.on_supervisor_state(state(4, 1))  # late: an older state changes nothing
    run.on_supervisor_state(Sample(key="pvonav/r0/supervisor/state", payload=b"junk"))
    assert run.supervisor_state is not None
    assert run.supervisor_state.num_brakes == 2
    assert run.rejected == 1


# --- 5. a port in use -------------------------------------------------------------------------


def test_port_in_use_sees_a_bound_socket() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        assert port_in_use(port)
    assert not port_in_use(port)


def test_up_on_a_port_in_use_says_so_in_one_line_and_exits_2(tmp_path: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        started = time.monotonic()
        done = pvonav(
            "up",
            "--scenario",
            "occlusion",
            "--port",
            str(port),
            "--out",
            str(tmp_path / "up"),
            "--timeout-s",
            "5",
            capture_output=True,
        )
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"pvonav up: port {port} is in use (use --port)\n"
    assert done.stdout == ""
    assert time.monotonic() - started < COMMAND_TIMEOUT_S
    assert not (tmp_path / "up").exists()  # refused before anything was started


# --- 6. no reference to a file the repository does not hold ----------------------------------

# A Markdown file's name, or anything under docs/.
_FILE_REFERENCE = re.compile(r"(?<![\w./-])((?:[\w.-]+/)*[\w.-]+\.md|docs/[\w./-]*[\w-])(?!\w)")


def references(text: str) -> set[str]:
    return set(_FILE_REFERENCE.findall(text))


def test_the_reference_pattern_finds_markdown_and_docs_names() -> None:
    text = "See PAPER.md section 5, docs/ros2.md. and docs/setup; the README.md; not a.mdx."
    assert references(text) == {"PAPER.md", "docs/ros2.md", "docs/setup", "README.md"}


def test_readme_deploy_files_and_code_name_only_files_the_repository_holds() -> None:
    sources = [
        REPO / "README.md",
        *sorted((REPO / "deploy").rglob("*.toml")),
        *sorted((REPO / "services").rglob("*.py")),
        *sorted((REPO / "shared").rglob("*.py")),
        *sorted((REPO / "scripts").glob("*")),
    ]
    written = {"eval.md"}  # a file the code writes (pvonav eval's table), not one it reads
    missing = {
        f"{source.relative_to(REPO)}: {name}"
        for source in sources
        for name in references(source.read_text())
        if name not in written
        and not (REPO / name).exists()
        and not (source.parent / name).exists()
    }
    assert not missing, f"names of files not in the repository: {sorted(missing)}"


def test_the_repository_has_the_apache_2_license_its_metadata_names() -> None:
    text = (REPO / "LICENSE").read_text()
    assert "Apache License\n                           Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text
    assert "9. Accepting Warranty or Additional Liability." in text


# --- 7. readiness -----------------------------------------------------------------------------


def test_wait_alive_returns_once_every_service_holds_its_token(tmp_path: Path) -> None:
    options = StackOptions(
        scenario=load_scenario("occlusion"), scenario_arg="occlusion", run_dir=tmp_path, port=1
    )
    stack = Stack(options)  # not entered: no router, no process
    services = ("supervisor", "pvo_planner", "sensor_sim")
    assert not stack.wait_alive(services, timeout_s=0.05)

    def tokens() -> None:
        for name in services:
            time.sleep(0.05)
            stack._on_token(stack.keys.liveliness(name), True)

    writer = threading.Thread(target=tokens)
    writer.start()
    try:
        assert stack.wait_alive(services, timeout_s=10.0)
    finally:
        writer.join()
    assert stack.alive() == set(services)
    stack._on_token(stack.keys.liveliness("pvo_planner"), False)  # a token lost
    assert not stack.wait_alive(services, timeout_s=0.05)


def test_the_ready_line_names_every_service(capsys: pytest.CaptureFixture[str]) -> None:
    up_cmd._print_ready(("supervisor", "pvo_planner", "sensor_sim"))
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == "stack ready: supervisor, pvo_planner, sensor_sim\n"
