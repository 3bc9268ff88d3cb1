"""A ``pvonav record`` left running across two runs of the real stack: one file per run.

The stack (each service its own process, lockstep, the crossroad cut to a few
steps, perfect input) runs, stops, and runs again under the same router while
one recorder process listens throughout. The first run must be all of
``OUT.mcap`` and the second all of ``OUT.run2.mcap``, each one run from step 0
to its ``done``, each with its Foxglove channels beside the pvonav ones.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from uuid import uuid4

import pytest
from mcap.reader import make_reader

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_run import monitored
from shared.messages import GroundTruth, decode
from shared.recording import iter_recording, read_metadata, run_path
from shared.scenario import load_scenario
from shared.viz import foxglove_available

from .test_record_replay import CROSSROAD, _kill, _recorder, _wait_for_line

pytestmark = pytest.mark.system

STEPS = 6
START_TIMEOUT_S = 60.0


def test_a_recorder_left_running_records_each_run_into_its_own_file(tmp_path: Path) -> None:
    text = CROSSROAD.read_text()
    assert "max_steps = 300" in text
    scenario_path = tmp_path / "scenario.toml"
    scenario_path.write_text(text.replace("max_steps = 300", f"max_steps = {STEPS}"))
    scenario = load_scenario(scenario_path)
    options = StackOptions(
        scenario=scenario,
        scenario_arg=str(scenario_path),
        clock="lockstep",
        prefix=f"t{uuid4().hex[:8]}",
        run_dir=tmp_path / "run",
    )
    out = tmp_path / "rec.mcap"
    log = tmp_path / "recorder.log"
    with Stack(options) as stack:
        recorder = _recorder(
            endpoint=stack.endpoint, out=out, keys=stack.keys, scenario=scenario_path, log=log
        )
        try:
            _wait_for_line(log, "recording ", process=recorder, timeout_s=30)
            assert stack.wait_alive(["recorder"], timeout_s=10)
            for _run in range(2):
                with monitored(stack) as run:
                    for name in options.services:
                        stack.start(name)
                    assert stack.wait_alive(options.services, timeout_s=START_TIMEOUT_S)
                    assert run.done.wait(60), "run not over"
                stack.stop_all()
                deadline = time.monotonic() + 15
                while set(options.services) & stack.alive():
                    assert time.monotonic() < deadline, f"still alive: {stack.alive()}"
                    time.sleep(0.05)
            _wait_for_line(
                log,
                f"came back): recording run 2 into {run_path(out, 2)}",
                process=recorder,
                timeout_s=10,
            )
            recorder.send_signal(signal.SIGINT)
            stdout, _ = recorder.communicate(timeout=20)
        finally:
            _kill(recorder)
    assert recorder.returncode == 0, log.read_text()
    summary = json.loads(stdout.decode().strip().splitlines()[-1])
    assert summary["runs"] == 2 and summary["dropped"] == 0
    assert summary["files"] == [str(out), str(run_path(out, 2))]
    for index, path in enumerate((out, run_path(out, 2)), start=1):
        truths = [
            decode(GroundTruth, m.payload)
            for m in iter_recording(path, keys=[stack.keys.ground_truth])
        ]
        assert [t.step for t in truths] == list(range(STEPS + 1)), path
        assert truths[-1].done and not any(t.done for t in truths[:-1])
        assert read_metadata(path)["run"] == str(index)
        with path.open("rb") as stream:
            found = make_reader(stream).get_summary()
        assert found is not None
        topics = {c.topic for c in found.channels.values()}
        assert stack.keys.grid in topics
        if foxglove_available():
            assert {"/pvonav/grid", "/pvonav/scan", "/pvonav/pose", "/pvonav/log"} <= topics
    assert not run_path(out, 3).exists()
