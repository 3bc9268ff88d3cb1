"""The MCAP recorder's file format and ``pvonav report`` from a recording alone.

A short closed loop (oracle grid, the planner's own ``propose``, the world
moved by each proposal) is written through :class:`Recorder` exactly as the
recorder process writes what it hears, then read back and reported on.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.launcher.mcap_report import write_mcap_report
from services.launcher.replay import remap_key
from services.pvo_planner.node import propose
from services.pvo_planner.planner import Planner
from services.recorder.config import RecorderConfig
from services.recorder.writer import Recorder
from services.sensor_sim.node import _ground_truth
from services.sensor_sim.oracle import oracle_grid
from services.sensor_sim.world import World
from shared.auth import AuthError
from shared.bus import Sample
from shared.clock import FakeClock
from shared.command_gate import HEADER_BYTES, CommandSealer, CommandVerifier
from shared.keys import Keys
from shared.messages import GridMsg, Proposal, Twist, decode, encode
from shared.recording import (
    LEGACY_PREFIX_BYTES,
    METADATA_NAME,
    SIGNED_MESSAGE_ENCODING,
    command_payload,
    iter_recording,
    read_metadata,
)
from shared.scenario import load_scenario

STEPS = 12
KEYS = Keys(prefix="rec", robot="r7")
SEALER = CommandSealer(b"k" * 32, key_expr=KEYS.cmd_vel)


def _record_closed_loop(path: Path) -> dict[int, Proposal]:
    """Run STEPS oracle steps of the crossroad, recording truth, grid, proposal, cmd_vel."""
    scenario = load_scenario("crossroad")
    world = World(scenario, seed=scenario.seed)
    planner = Planner(scenario)
    clock = FakeClock()
    proposals: dict[int, Proposal] = {}
    with (
        path.open("wb") as stream,
        Recorder(
            stream,
            keys=KEYS,
            metadata={"prefix": KEYS.prefix, "robot": KEYS.robot, "scenario": "crossroad"},
            clock=clock,
        ) as recorder,
    ):
        for k in range(STEPS + 1):
            stamp_ns = clock.wall_ns()
            truth = _ground_truth(world, seq=k, stamp_ns=stamp_ns, done=k == STEPS)
            recorder.offer(Sample(key=KEYS.ground_truth, payload=encode(truth)))
            if k == STEPS:
                break
            position = (float(world.robot_position_m[0]), float(world.robot_position_m[1]))
            velocity = (float(world.robot_velocity_mps[0]), float(world.robot_velocity_mps[1]))
            grid = oracle_grid(
                world,
                geometry=scenario.geometry,
                robot_position_m=position,
                mode="perfect",
                sigma_cells_per_step=1.0,
                robot_radius_m=scenario.robot.radius_m,
            )
            message = GridMsg.from_grid(
                grid,
                seq=k,
                stamp_ns=stamp_ns,
                robot_position_m=position,
                robot_yaw_rad=0.0,
                robot_velocity_mps=velocity,
                scan_seq=k,
                scan_stamp_ns=stamp_ns,
            )
            payload = encode(message)
            recorder.offer(Sample(key=KEYS.grid, payload=payload))
            proposal = propose(planner, decode(GridMsg, payload), seq=k, clock=clock)
            proposals[k] = proposal
            recorder.offer(Sample(key=KEYS.proposal, payload=encode(proposal)))
            twist = Twist(
                seq=k,
                stamp_ns=stamp_ns,
                frame_id="odom",
                linear_mps=(*proposal.velocity_mps, 0.0),
                angular_radps=(0.0, 0.0, 0.0),
                source_seq=k,
                scan_seq=k,
                braking=proposal.braking,
                reason="",
            )
            recorder.offer(Sample(key=KEYS.cmd_vel, payload=SEALER.seal(encode(twist))))
            recorder.offer(Sample(key=f"{KEYS.root}/custom/blob", payload=b"\x00\x01"))
            world.apply_command(proposal.velocity_mps)
            world.advance()
            clock.advance_s(scenario.planner.step_s)
    assert recorder.stats().dropped == 0
    return proposals


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[int, Proposal]]:
    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    return path, _record_closed_loop(path)


def test_file_has_summary_schemas_channels_and_metadata(
    recording: tuple[Path, dict[int, Proposal]],
) -> None:
    path, _ = recording
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 1 + STEPS * 5
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = summary.schemas
        grid = channels[KEYS.grid]
        assert grid.message_encoding == "msgpack"
        assert schemas[grid.schema_id].name == "GridMsg"
        assert schemas[grid.schema_id].encoding == "jsonschema"
        doc = json.loads(schemas[grid.schema_id].data)
        occupancy = doc["properties"]["occupancy"]["oneOf"]
        assert [o["properties"]["dtype"] for o in occupancy] == [{"const": "<u2"}, {"const": "<f4"}]
        pdf_forms = doc["properties"]["velocity_pdf_code"]["oneOf"]  # dense, sparse
        assert [f["required"] for f in pdf_forms] == [
            ["dtype", "shape", "data"],
            ["shape", "cells", "codes"],
        ]
        assert set(doc["required"]) >= {"type", "seq", "stamp_ns", "labels"}
        cmd = channels[KEYS.cmd_vel]
        assert cmd.message_encoding == SIGNED_MESSAGE_ENCODING
        assert cmd.metadata["payload_prefix_bytes"] == str(HEADER_BYTES) == "44"
        assert cmd.metadata["payload_prefix"] == "PVC2 magic, epoch, hmac-sha256 tag"
        assert schemas[cmd.schema_id].name == "Twist"
        description = json.loads(schemas[cmd.schema_id].data)["description"]
        assert '44-byte header (b"PVC2", an 8-byte epoch, a 32-byte HMAC-SHA256' in description
        blob = channels[f"{KEYS.root}/custom/blob"]
        assert blob.schema_id == 0 and blob.message_encoding == "application/octet-stream"
        assert summary.chunk_indexes, "chunked, with an index"
        assert [m.name for m in reader.iter_metadata()] == [METADATA_NAME]
    assert read_metadata(path)["scenario"] == "crossroad"
    times = [m.log_time_ns for m in iter_recording(path)]
    assert times == sorted(times) and len(times) == 1 + STEPS * 5


def test_recorded_payloads_round_trip(recording: tuple[Path, dict[int, Proposal]]) -> None:
    path, proposals = recording
    got = [decode(Proposal, m.payload) for m in iter_recording(path, keys=[KEYS.proposal])]
    assert [p.velocity_mps for p in got] == [proposals[k].velocity_mps for k in range(STEPS)]
    # The commands as sealed (PVC2): the seal still checks, the Twist under it reads.
    verifier = CommandVerifier(b"k" * 32, key_expr=KEYS.cmd_vel)
    commands = list(iter_recording(path, keys=[KEYS.cmd_vel]))
    assert [verifier.open(m.payload).epoch for m in commands] == [SEALER.epoch] * STEPS
    twists = [decode(Twist, command_payload(m.payload, prefix_bytes=44)) for m in commands]
    assert [t.seq for t in twists] == list(range(STEPS))


def test_command_payload_reads_pvc2_and_the_older_bare_tag() -> None:
    twist = encode(
        Twist(
            seq=3, stamp_ns=1, frame_id="odom", linear_mps=(0.5, 0.0, 0.0),
            angular_radps=(0.0, 0.0, 0.0), source_seq=3, scan_seq=3, braking=False, reason="",
        )
    )  # fmt: skip
    sealed, legacy = SEALER.seal(twist), bytes(range(32)) + twist
    assert command_payload(sealed) == command_payload(sealed, prefix_bytes=44) == twist
    assert command_payload(legacy) == command_payload(legacy, prefix_bytes=32) == twist
    assert LEGACY_PREFIX_BYTES == 32
    with pytest.raises(AuthError, match="magic"):
        command_payload(legacy, prefix_bytes=44)  # the metadata says PVC2: no guessing
    with pytest.raises(AuthError, match="too short"):
        command_payload(b"PVC2" + bytes(10))
    with pytest.raises(AuthError, match="too short"):
        command_payload(bytes(31), prefix_bytes=32)
    with pytest.raises(ValueError, match="payload_prefix_bytes 16"):
        command_payload(sealed, prefix_bytes=16)


def test_queue_bound_drops_and_counts(tmp_path: Path) -> None:
    with (tmp_path / "small.mcap").open("wb") as stream:
        recorder = Recorder(
            stream,
            keys=KEYS,
            metadata={},
            config=RecorderConfig(max_queue_messages=3, max_queue_bytes=1 << 20),
        )
        # Writer thread not started yet: the queue fills and the rest is dropped.
        for i in range(5):
            recorder.offer(Sample(key=KEYS.scan, payload=bytes([i])))
        with recorder:
            pass
    stats = recorder.stats()
    assert (stats.messages, stats.dropped) == (3, 2)
    assert stats.dropped_by_key[KEYS.scan] == 2


def test_remap_key() -> None:
    assert remap_key("a/r0/sensor/scan", source_root="a/r0", target_root="b/r1") == (
        "b/r1/sensor/scan"
    )
    assert remap_key("a/r00/x", source_root="a/r0", target_root="b/r1") == "a/r00/x"


def test_report_from_recording(recording: tuple[Path, dict[int, Proposal]], tmp_path: Path) -> None:
    path, proposals = recording
    summary = write_mcap_report(
        path, tmp_path / "report", scenario=load_scenario("crossroad"), steps=(2, 5, 99)
    )
    out = tmp_path / "report"
    for name in ("run.png", "trajectory.json", "step_0002.png", "step_0005.png", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    assert json.loads((out / "summary.json").read_text())["scenario"] == "crossroad"
    run = summary["run"]
    assert isinstance(run, dict) and run["steps"] == STEPS
    trajectory = json.loads((out / "trajectory.json").read_text())
    # The rebuilt run's commands are the recorded proposals (the world applied each).
    for record in trajectory["steps"]:
        want = proposals[record["step"]].velocity_mps
        assert record["command_mps"] == pytest.approx(list(want), abs=1e-9)
    steps = {d["step"]: d for d in summary["steps"]}  # type: ignore[union-attr]
    assert steps[99] == {"step": 99, "grid": False}
    for k in (2, 5):
        doc = steps[k]
        # 11 x 6 velocities: vx in [-5, 5], vy in [0, 5] cells/step (the scenario's limits).
        assert doc["velocities"] == 66
        assert doc["proposal_cells_per_step"] is not None
        # The full-window map, recomputed from the recorded grid, holds the planner's value
        # at the velocity it chose.
        assert not math.isnan(doc["recomputed_p_collision"])
        assert doc["recomputed_p_collision"] == pytest.approx(proposals[k].p_collision, abs=1e-5)


def test_timed_replay_keeps_the_recorded_timing_scaled_by_rate_and_only_the_keys_asked(
    recording: tuple[Path, dict[int, Proposal]],
) -> None:
    """``pvonav replay --rate 2 --only grid``: grids only, at half the recorded intervals."""
    from services.launcher.replay import replay_timed
    from shared.bus import InMemoryBus

    path, _ = recording
    recorded = [m.log_time_ns for m in iter_recording(path, keys=[KEYS.grid])]
    assert len(recorded) == STEPS
    clock = FakeClock()
    delivered: list[tuple[str, int]] = []
    with (
        InMemoryBus() as bus,
        bus.subscribe(KEYS.all, lambda s: delivered.append((s.key, clock.now_ns()))),
    ):
        start_ns = clock.now_ns()
        stats = replay_timed(
            bus,
            iter_recording(path, keys=[KEYS.grid]),
            rate=2.0,
            remap=lambda key: key,
            stop=threading.Event(),
            clock=clock,
        )
    assert stats.messages == STEPS
    assert {key for key, _ in delivered} == {KEYS.grid}
    offsets = [t - start_ns for _, t in delivered]
    expected = [round((t - recorded[0]) / 2.0) for t in recorded]
    assert offsets == expected
    assert expected[1] == round(0.2e9 / 2.0)  # the recording's 0.2 s steps, replayed at 0.1 s
