"""One run a file: the recorder never records two runs into one file, and ``pvonav report``
never merges two runs of a file; its ``summary.json`` is strict JSON.

:class:`RunTracker` is held against the two ends of a run it knows (the stack's
services all leaving, the simulator starting over); :class:`Recorder` is fed
two short closed loops of the crossroad (oracle grid, the planner's own
``propose``) back to back, as the recorder process hears a stack stopped and
started again.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import pytest
from mcap.writer import CompressionType

from services.launcher.cli import main
from services.launcher.mcap_report import MixedRunsError, write_mcap_report
from services.pvo_planner.node import propose
from services.pvo_planner.planner import Planner
from services.recorder.writer import Recorder, RunFile
from services.sensor_sim.node import _ground_truth
from services.sensor_sim.oracle import oracle_grid
from services.sensor_sim.robot_io import odometry_message
from services.sensor_sim.world import World
from shared.bus import Sample
from shared.clock import FakeClock
from shared.keys import Keys
from shared.messages import GridMsg, GroundTruth, Odometry, decode, encode
from shared.recording import RUN_SERVICES, RunTracker, iter_recording, read_metadata, run_path
from shared.scenario import load_scenario

KEYS = Keys(prefix="runs", robot="r1")
Sink = Callable[[Sample], None]


def _run(sink: Sink, *, steps: int, clock: FakeClock, clearance_m: float | None = None) -> None:
    """One simulated run, ``steps`` steps: odometry, grid, proposal, ground truth each step."""
    scenario = load_scenario("crossroad")
    world = World(scenario, seed=scenario.seed)
    planner = Planner(scenario)
    for k in range(steps + 1):
        stamp_ns = clock.wall_ns()
        done = k == steps
        sink(
            Sample(
                key=KEYS.odometry, payload=encode(odometry_message(world, seq=k, stamp_ns=stamp_ns))
            )
        )
        truth = _ground_truth(world, seq=k, stamp_ns=stamp_ns, done=done)
        if clearance_m is not None:
            truth = dataclasses.replace(truth, clearance_m=clearance_m)
        if not done:
            position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
            grid = GridMsg.from_grid(
                oracle_grid(
                    world,
                    geometry=scenario.geometry,
                    robot_position_m=position,
                    mode="perfect",
                    sigma_cells_per_step=1.0,
                    robot_radius_m=scenario.robot.radius_m,
                ),
                seq=k,
                stamp_ns=stamp_ns,
                robot_position_m=position,
                robot_yaw_rad=0.0,
                robot_velocity_mps=(0.0, 0.0),
                scan_seq=k,
                scan_stamp_ns=stamp_ns,
            )
            payload = encode(grid)
            sink(Sample(key=KEYS.grid, payload=payload))
            proposal = propose(planner, decode(GridMsg, payload), seq=k, clock=clock)
            sink(Sample(key=KEYS.proposal, payload=encode(proposal)))
        sink(Sample(key=KEYS.ground_truth, payload=encode(truth)))
        if done:
            break
        world.apply_command(proposal.velocity_mps)
        world.advance()
        clock.advance_s(scenario.planner.step_s)


def _tokens(recorder: Recorder, *, alive: bool, services: tuple[str, ...] = RUN_SERVICES) -> None:
    for service in services:
        recorder.on_token(KEYS.liveliness(service), alive)


def _truth_steps(path: Path) -> list[int]:
    return [
        decode(GroundTruth, m.payload).step for m in iter_recording(path, keys=[KEYS.ground_truth])
    ]


# --- the tracker -----------------------------------------------------------------------


def _truth(step: int, *, done: bool = False) -> bytes:
    clock = FakeClock()
    world = World(load_scenario("crossroad"), seed=1)
    return encode(_ground_truth(world, seq=step, stamp_ns=clock.wall_ns(), done=done))


def _odom(seq: int) -> bytes:
    world = World(load_scenario("crossroad"), seed=1)
    return encode(odometry_message(world, seq=seq, stamp_ns=1))


def test_a_new_run_begins_when_the_stack_comes_back_after_it_all_left() -> None:
    tracker = RunTracker(KEYS)
    for service in RUN_SERVICES:
        tracker.on_token(service, alive=True)
    assert tracker.new_run(KEYS.proposal, b"x") is None
    for service in RUN_SERVICES[:-1]:
        tracker.on_token(service, alive=False)
    assert tracker.new_run(KEYS.proposal, b"x") is None  # one is still up
    # Observers and tools come and go within a run.
    tracker.on_token("recorder", alive=False)
    tracker.on_token("viewer", alive=True)
    assert tracker.new_run(KEYS.proposal, b"x") is None
    tracker.on_token(RUN_SERVICES[-1], alive=False)
    # While the stack is down: a leaving service's last command and counters, sent after
    # its token went, are still the ended run's.
    assert tracker.new_run(KEYS.cmd_vel, b"last") is None
    assert tracker.new_run(KEYS.stats("supervisor"), b"final") is None
    tracker.on_token("viewer", alive=False)
    assert tracker.new_run(KEYS.estop, b"x") is None
    # The stack is back: the next message is the new run's first.
    tracker.on_token("supervisor", alive=True)
    tracker.on_token("pvo_planner", alive=True)
    reason = tracker.new_run(KEYS.supervisor_state, b"x")
    assert reason == "the stack's services all left, then supervisor came back"
    assert tracker.new_run(KEYS.proposal, b"x") is None
    tracker.on_token("pvo_planner", alive=False)  # one of two leaving is no end
    tracker.on_token("pvo_planner", alive=True)
    assert tracker.new_run(KEYS.proposal, b"x") is None


def test_a_stack_not_up_yet_is_no_run_over() -> None:
    tracker = RunTracker(KEYS)
    tracker.on_token("pvo_planner", alive=True)
    tracker.on_token("pvo_planner", alive=False)  # before any message: nothing to end
    tracker.on_token("pvo_planner", alive=True)
    assert tracker.new_run(KEYS.proposal, b"x") is None


def test_the_simulator_starting_over_starts_a_new_run_at_its_first_odometry() -> None:
    tracker = RunTracker(KEYS)
    for step in range(3):
        assert tracker.new_run(KEYS.odometry, _odom(step)) is None
        assert tracker.new_run(KEYS.ground_truth, _truth(step)) is None
    reason = tracker.new_run(KEYS.odometry, _odom(0))
    assert reason is not None and "sensor/odometry starts over at seq 0 (after 2)" in reason
    assert tracker.new_run(KEYS.ground_truth, _truth(0)) is None  # the same, new run
    assert tracker.new_run(KEYS.odometry, _odom(1)) is None


def test_ground_truth_after_done_and_a_repeated_step_start_new_runs() -> None:
    tracker = RunTracker(KEYS)
    assert tracker.new_run(KEYS.ground_truth, _truth(0)) is None
    assert tracker.new_run(KEYS.ground_truth, _truth(1, done=True)) is None
    reason = tracker.new_run(KEYS.ground_truth, _truth(2))
    assert reason is not None and "after the run was done" in reason
    reason = tracker.new_run(KEYS.ground_truth, _truth(2))
    assert reason is not None and "starts over at seq 2 (after 2)" in reason


def test_without_ground_truth_a_sensor_restart_is_the_same_run() -> None:
    # A real robot's driver restarting mid-run resets its seq: no simulator, no new run.
    tracker = RunTracker(KEYS)
    for seq in (5, 6, 0, 1):
        assert tracker.new_run(KEYS.odometry, _odom(seq)) is None
    assert tracker.new_run(KEYS.ground_truth, b"garbage") is None


def test_run_paths() -> None:
    out = Path("/tmp/x/run.mcap")
    assert run_path(out, 1) == out
    assert run_path(out, 3) == Path("/tmp/x/run.run3.mcap")
    with pytest.raises(ValueError):
        run_path(out, 0)


# --- the recorder --------------------------------------------------------------------------


def _opener(out: Path, opened: list[Path]) -> Callable[[int], IO[bytes]]:
    def next_run_output(run: int) -> IO[bytes]:
        path = run_path(out, run)
        opened.append(path)
        return path.open("wb")

    return next_run_output


def test_a_recorder_left_running_puts_the_next_run_in_its_own_file(tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    clock = FakeClock()
    opened: list[Path] = []
    new_runs: list[tuple[int, str]] = []
    with (
        out.open("wb") as stream,
        Recorder(
            stream,
            keys=KEYS,
            metadata={"prefix": KEYS.prefix, "robot": KEYS.robot, "scenario": "crossroad"},
            clock=clock,
            next_run_output=_opener(out, opened),
            on_new_run=lambda run, reason: new_runs.append((run, reason)),
        ) as recorder,
    ):
        _tokens(recorder, alive=True, services=(*RUN_SERVICES, "recorder"))
        _run(recorder.offer, steps=4, clock=clock)
        _tokens(recorder, alive=False)  # `pvonav up` is over ...
        recorder.offer(Sample(key=KEYS.stats("supervisor"), payload=b"final counters"))
        clock.advance_s(5.0)
        _tokens(recorder, alive=True)  # ... and started again
        _run(recorder.offer, steps=2, clock=clock)
    assert opened == [run_path(out, 2)]
    reason = "the stack's services all left, then sensor_sim came back"
    assert new_runs == [(2, reason)]
    assert _truth_steps(out) == [0, 1, 2, 3, 4]
    assert _truth_steps(run_path(out, 2)) == [0, 1, 2]
    assert [m.payload for m in iter_recording(out, keys=[KEYS.stats("supervisor")])] == [
        b"final counters"
    ]
    first, second = read_metadata(out), read_metadata(run_path(out, 2))
    assert (first["run"], second["run"]) == ("1", "2")
    assert second["scenario"] == "crossroad" and "new_run_reason" not in first
    assert second["new_run_reason"] == reason
    assert int(second["started_wall_ns"]) > clock.wall_ns() - 2 * 10**9
    stats = recorder.stats()
    assert (stats.runs, stats.new_run_reasons, stats.dropped) == (2, [new_runs[0][1]], 0)


def test_a_simulator_restart_alone_splits_before_the_new_run_s_first_step(tmp_path: Path) -> None:
    out = tmp_path / "sim.mcap"
    clock = FakeClock()
    with (
        out.open("wb") as stream,
        Recorder(
            stream, keys=KEYS, metadata={}, clock=clock, next_run_output=_opener(out, [])
        ) as recorder,
    ):
        _run(recorder.offer, steps=3, clock=clock)
        _run(recorder.offer, steps=3, clock=clock)  # no token change: the ground truth tells
    for path in (out, run_path(out, 2)):
        assert _truth_steps(path) == [0, 1, 2, 3]
        odometry = [
            decode(Odometry, m.payload).seq for m in iter_recording(path, keys=[KEYS.odometry])
        ]
        assert odometry == [0, 1, 2, 3]  # step 0 of the second run whole in the second file
    assert not run_path(out, 3).exists()


def test_with_new_run_stop_the_recorder_stops_at_the_next_run(tmp_path: Path) -> None:
    out = tmp_path / "stop.mcap"
    clock = FakeClock()
    new_runs: list[tuple[int, str]] = []
    with (
        out.open("wb") as stream,
        Recorder(
            stream,
            keys=KEYS,
            metadata={},
            clock=clock,
            on_new_run=lambda run, reason: new_runs.append((run, reason)),
        ) as recorder,
    ):
        _run(recorder.offer, steps=2, clock=clock)
        _run(recorder.offer, steps=2, clock=clock)
    reason = recorder.new_run_reason
    assert reason is not None and "sensor/odometry seq 0 after the run was done" in reason
    assert [run for run, _ in new_runs] == [2]
    assert _truth_steps(out) == [0, 1, 2]
    stats = recorder.stats()
    assert stats.runs == 1 and stats.not_recorded > 0 and stats.dropped == 0
    assert not run_path(out, 2).exists()


# --- the report ----------------------------------------------------------------------------


def _mixed_file(path: Path) -> None:
    """Two runs in one file, as an older recorder left them: one writer for everything."""
    clock = FakeClock()
    with path.open("wb") as stream:
        file = RunFile(
            stream,
            keys=KEYS,
            metadata={"prefix": KEYS.prefix, "robot": KEYS.robot, "scenario": "crossroad"},
            chunk_bytes=1 << 16,
            compression=CompressionType.ZSTD,
            foxglove=False,
            owned=False,
        )
        _run(lambda s: file.write(clock.wall_ns(), s), steps=3, clock=clock)
        _run(lambda s: file.write(clock.wall_ns(), s), steps=2, clock=clock)
        file.finish(finalise=True)


def test_report_refuses_to_merge_two_runs_and_reports_the_one_asked(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    _mixed_file(path)
    scenario = load_scenario("crossroad")
    with pytest.raises(MixedRunsError, match=r"holds 2 runs .*--run 1\.\.2") as refused:
        write_mcap_report(path, tmp_path / "refused", scenario=scenario, steps=(1,))
    assert refused.value.runs == 2
    assert not (tmp_path / "refused").exists()  # nothing written
    summary = write_mcap_report(
        path, tmp_path / "second", scenario=scenario, steps=(1,), run_index=2
    )
    assert (summary["run_index"], summary["runs_in_file"]) == (2, 2)
    run = summary["run"]
    assert isinstance(run, dict) and run["steps"] == 2  # the second run's alone
    with pytest.raises(MixedRunsError, match="no run 3"):
        write_mcap_report(path, tmp_path / "third", scenario=scenario, steps=(1,), run_index=3)


def test_report_command_exits_2_on_a_file_of_two_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "mixed.mcap"
    _mixed_file(path)
    assert main(["report", str(path), "--out", str(tmp_path / "r"), "--steps", "1"]) == 2
    assert "--run" in capsys.readouterr().err
    assert (
        main(["report", str(path), "--out", str(tmp_path / "r"), "--steps", "1", "--run", "1"]) == 0
    )


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"not JSON: {name}")


def test_report_summary_is_strict_json(tmp_path: Path) -> None:
    # No obstacle in reach: clearance +inf in every ground truth, so min_clearance_m is too.
    path = tmp_path / "far.mcap"
    clock = FakeClock()
    with (
        path.open("wb") as stream,
        Recorder(
            stream,
            keys=KEYS,
            metadata={"prefix": KEYS.prefix, "robot": KEYS.robot},
            clock=clock,
        ) as recorder,
    ):
        _run(recorder.offer, steps=2, clock=clock, clearance_m=math.inf)
    summary = write_mcap_report(
        path, tmp_path / "report", scenario=load_scenario("crossroad"), steps=(1,)
    )
    run = summary["run"]
    assert isinstance(run, dict) and run["min_clearance_m"] == math.inf  # in memory
    text = (tmp_path / "report" / "summary.json").read_text()
    doc = json.loads(text, parse_constant=_refuse_constant)  # no NaN / Infinity tokens
    assert doc["run"]["min_clearance_m"] is None
    assert doc["steps"][0]["grid"] is True
    trajectory = (tmp_path / "report" / "trajectory.json").read_text()
    json.loads(trajectory, parse_constant=_refuse_constant)


def test_report_prints_strict_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "far.mcap"
    clock = FakeClock()
    with (
        path.open("wb") as stream,
        Recorder(
            stream, keys=KEYS, metadata={"prefix": KEYS.prefix, "robot": KEYS.robot}, clock=clock
        ) as recorder,
    ):
        _run(recorder.offer, steps=1, clock=clock, clearance_m=math.inf)
    out = tmp_path / "r"
    argv = ["report", str(path), "--out", str(out), "--steps", "0", "--scenario", "crossroad"]
    assert main([*argv, "--json"]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(line, parse_constant=_refuse_constant)["run"]["min_clearance_m"] is None
