"""``pvonav record`` / ``replay`` against the real stack, each service its own process.

One recorded lockstep run (sensor input, the crossroad cut to a few steps)
feeds three tests: the recorder stopped by SIGINT leaves a finalised file, a
second recorder SIGKILLed mid-run leaves a file readable up to its last
chunk, and replaying the recorded scans and odometry step by step into a
fresh estimator and planner gives the recorded proposals, velocity for
velocity. A last test compares the planner's rate in a realtime run with and
without a recorder attached.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from uuid import uuid4

import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_run import monitored
from shared.auth import load_key
from shared.bus import Sample
from shared.command_gate import HEADER_BYTES, CommandVerifier
from shared.keys import Keys
from shared.messages import GroundTruth, Proposal, Twist, decode
from shared.recording import iter_recording, read_metadata
from shared.scenario import Scenario, load_scenario

pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[2]
CROSSROAD = ROOT / "deploy" / "scenarios" / "crossroad.toml"
LOCKSTEP_STEPS = 14
KILL_AT_STEP = 8


def _scenario_file(tmp: Path, *, max_steps: int) -> tuple[Path, Scenario]:
    text = CROSSROAD.read_text()
    assert "max_steps = 300" in text and 'input = "perfect"' in text
    text = text.replace("max_steps = 300", f"max_steps = {max_steps}")
    text = text.replace('input = "perfect"', 'input = "sensor"')
    path = tmp / "scenario.toml"
    path.write_text(text)
    return path, load_scenario(path)


def _recorder(
    *, endpoint: str, out: Path, keys: Keys, scenario: Path, log: Path
) -> subprocess.Popen[bytes]:
    argv = [
        sys.executable,
        "-m",
        "services.recorder",
        str(out),
        "--connect",
        endpoint,
        "--prefix",
        keys.prefix,
        "--robot",
        keys.robot,
        "--scenario",
        str(scenario),
        "--input",
        "sensor",
        "--json",
    ]
    with log.open("wb") as err:
        return subprocess.Popen(
            argv,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=err,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )


def _wait_for_line(log: Path, text: str, *, process: subprocess.Popen[bytes], timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if log.exists() and text in log.read_text(errors="replace"):
            return
        assert process.poll() is None, f"exited: {log.read_text(errors='replace')}"
        time.sleep(0.05)
    pytest.fail(f"no {text!r} in {log} within {timeout_s} s")


def _kill(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.kill()
        process.wait(timeout=10)


@dataclass
class Recorded:
    scenario_path: Path
    scenario: Scenario
    keys: Keys
    full: Path
    killed: Path
    full_summary: dict[str, object]
    full_returncode: int
    killed_returncode: int
    seen_proposals: dict[int, Proposal]
    command_key: bytes  # the run's (its credentials folder is gone with it)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Recorded]:
    tmp = tmp_path_factory.mktemp("record")
    scenario_path, scenario = _scenario_file(tmp, max_steps=LOCKSTEP_STEPS)
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock="lockstep",
        prefix=f"t{uuid4().hex[:8]}",
        run_dir=tmp / "run",
    )
    full, killed = tmp / "full.mcap", tmp / "killed.mcap"
    with Stack(options) as stack, monitored(stack) as run:
        command_key = load_key(stack.key_file)
        recorders = []
        try:
            for out in (full, killed):
                log = tmp / f"{out.stem}.log"
                p = _recorder(
                    endpoint=stack.endpoint,
                    out=out,
                    keys=stack.keys,
                    scenario=scenario_path,
                    log=log,
                )
                recorders.append(p)
                _wait_for_line(log, "recording ", process=p, timeout_s=30)
            assert stack.wait_alive(["recorder"], timeout_s=10)
            for name in options.services:
                stack.start(name)
            assert stack.wait_alive(options.services, timeout_s=60)
            deadline = time.monotonic() + 60
            while max(run.truths, default=-1) < KILL_AT_STEP:
                assert time.monotonic() < deadline, "the run did not reach the kill step"
                time.sleep(0.05)
            recorders[1].send_signal(signal.SIGKILL)
            killed_rc = recorders[1].wait(timeout=10)
            assert run.done.wait(60), "run not over"
            # The last proposal and truth are on the wire before `done`; give the recorder's
            # session the same moment to receive them as the launcher's had.
            time.sleep(0.5)
            recorders[0].send_signal(signal.SIGINT)
            stdout, _ = recorders[0].communicate(timeout=20)
            full_rc = recorders[0].returncode
        finally:
            for p in recorders:
                _kill(p)
        seen = dict(run.proposals)
    yield Recorded(
        scenario_path=scenario_path,
        scenario=scenario,
        keys=stack.keys,
        full=full,
        killed=killed,
        full_summary=json.loads(stdout.decode().strip().splitlines()[-1]),
        full_returncode=full_rc,
        killed_returncode=killed_rc,
        seen_proposals=seen,
        command_key=command_key,
    )


def _proposals_in(path: Path, keys: Keys) -> dict[int, Proposal]:
    out: dict[int, Proposal] = {}
    for m in iter_recording(path, keys=[keys.proposal]):
        p = decode(Proposal, m.payload)
        out.setdefault(p.scan_seq, p)
    return out


def test_sigint_finalises_the_file(recorded: Recorded) -> None:
    assert recorded.full_returncode == 0
    assert recorded.full_summary["dropped"] == 0
    with recorded.full.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        k = recorded.keys
        for key in (k.scan, k.odometry, k.grid, k.proposal, k.cmd_vel, k.ground_truth):
            assert key in topics, key
            assert summary.statistics.channel_message_counts[topics[key].id] > 0, key
        assert summary.schemas[topics[k.scan].schema_id].name == "LaserScan"
        # cmd_vel as the supervisor sealed it (PVC2: magic, epoch, tag), then the Twist.
        assert topics[k.cmd_vel].metadata["payload_prefix_bytes"] == str(HEADER_BYTES)
    verifier = CommandVerifier(recorded.command_key, key_expr=recorded.keys.cmd_vel)
    commands = list(iter_recording(recorded.full, keys=[recorded.keys.cmd_vel]))
    assert commands
    for m in commands:
        sealed = verifier.open(m.payload)  # the seal kept intact
        assert decode(Twist, m.payload[HEADER_BYTES:]) == decode(Twist, sealed.payload)
    assert read_metadata(recorded.full)["scenario"] == str(recorded.scenario_path)
    # Everything the launcher saw, the recorder wrote.
    assert _proposals_in(recorded.full, recorded.keys).keys() == recorded.seen_proposals.keys()


def test_sigkill_leaves_a_readable_file(recorded: Recorded) -> None:
    assert recorded.killed_returncode == -signal.SIGKILL
    with recorded.killed.open("rb") as stream:
        # No footer, no summary: mcap's seeking reader (make_reader on a file) refuses it...
        with pytest.raises(McapError):
            make_reader(stream).get_summary()
        stream.seek(0)
        # ...and the records up to the last written chunk read in order, from the start.
        count = 0
        with pytest.raises(McapError):  # the cut-off last record ends it
            for _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
                count += 1
    assert count > 0
    # The recorder's own reader falls back to reading it linearly; what survived is a
    # prefix of the run, and the file kept its metadata.
    truths = [
        decode(GroundTruth, m.payload).step
        for m in iter_recording(recorded.killed, keys=[recorded.keys.ground_truth])
    ]
    assert truths and truths == sorted(truths)
    assert read_metadata(recorded.killed)["scenario"] == str(recorded.scenario_path)


def test_lockstep_replay_reproduces_the_proposals(recorded: Recorded, tmp_path: Path) -> None:
    recorded_proposals = _proposals_in(recorded.full, recorded.keys)
    assert len(recorded_proposals) >= LOCKSTEP_STEPS - 1
    options = StackOptions(
        scenario=recorded.scenario,
        scenario_arg=str(recorded.scenario_path),
        prefix=f"t{uuid4().hex[:8]}",  # a fresh prefix: replay re-roots the keys
        run_dir=tmp_path / "run",
    )
    with Stack(options) as stack, monitored(stack) as run:
        for name in ("bof_estimator", "pvo_planner"):
            stack.start(name)
        assert stack.wait_alive(["bof_estimator", "pvo_planner"], timeout_s=60)
        replay = subprocess.run(
            [
                sys.executable,
                "-m",
                "services.launcher",
                "replay",
                str(recorded.full),
                "--lockstep",
                "--connect",
                stack.endpoint,
                "--prefix",
                options.prefix,
                "--json",
            ],
            cwd=ROOT,
            capture_output=True,
            timeout=90,
            check=False,
        )
        assert replay.returncode == 0, replay.stderr.decode()
        replayed = dict(run.proposals)
    summary = json.loads(replay.stdout.decode().strip().splitlines()[-1])
    scans = sum(1 for _ in iter_recording(recorded.full, keys=[recorded.keys.scan]))
    assert summary["steps"] == scans
    assert replayed.keys() >= recorded_proposals.keys()
    for seq, want in recorded_proposals.items():
        got = replayed[seq]
        assert (got.velocity_mps, got.braking) == (want.velocity_mps, want.braking), seq


def _planner_rate_hz(tmp: Path, *, with_recorder: bool, window_s: float) -> tuple[float, dict]:
    tmp.mkdir(parents=True, exist_ok=True)
    scenario_path, scenario = _scenario_file(tmp, max_steps=300)
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock="realtime",
        prefix=f"t{uuid4().hex[:8]}",
        run_dir=tmp / "run",
    )
    arrivals: list[float] = []
    lock = threading.Lock()

    def on_proposal(_sample: Sample) -> None:
        with lock:
            arrivals.append(time.monotonic())

    recorder_summary: dict = {}
    with Stack(options) as stack:
        assert stack.bus is not None
        recorder = None
        try:
            if with_recorder:
                log = tmp / "recorder.log"
                recorder = _recorder(
                    endpoint=stack.endpoint,
                    out=tmp / "rt.mcap",
                    keys=stack.keys,
                    scenario=scenario_path,
                    log=log,
                )
                _wait_for_line(log, "recording ", process=recorder, timeout_s=30)
            with stack.bus.subscribe(stack.keys.proposal, on_proposal):
                for name in options.services:
                    stack.start(name)
                assert stack.wait_alive(options.services, timeout_s=60)
                deadline = time.monotonic() + 60
                while not arrivals:
                    assert time.monotonic() < deadline, "no proposal"
                    time.sleep(0.05)
                start = arrivals[0] + 1.0  # past the first steps' warm-up
                time.sleep(max(0.0, start + window_s - time.monotonic()))
                with lock:
                    n = sum(1 for t in arrivals if start <= t < start + window_s)
            if recorder is not None:
                recorder.send_signal(signal.SIGINT)
                stdout, _ = recorder.communicate(timeout=20)
                assert recorder.returncode == 0
                recorder_summary = json.loads(stdout.decode().strip().splitlines()[-1])
        finally:
            if recorder is not None:
                _kill(recorder)
    return n / window_s, recorder_summary


def test_recording_does_not_slow_the_planner(tmp_path: Path) -> None:
    window_s = 4.0
    without, _ = _planner_rate_hz(tmp_path / "without", with_recorder=False, window_s=window_s)
    with_rec, summary = _planner_rate_hz(tmp_path / "with", with_recorder=True, window_s=window_s)
    assert without > 2.0, f"the realtime stack should plan at ~5 Hz, got {without:.2f} Hz"
    assert with_rec >= 0.9 * without, f"{with_rec:.2f} Hz with the recorder, {without:.2f} without"
    assert summary["dropped"] == 0 and summary["messages"] > 0
