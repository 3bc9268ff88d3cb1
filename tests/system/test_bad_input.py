"""Bad input on every key a service subscribes to: refused, counted, logged sparingly, and safe.

The test is a process on the bus (its own Zenoh client session connected to
the stack's router) publishing what no correct publisher sends, on each key
some service subscribes to:

=================  ====================================
key                subscribers
=================  ====================================
``sensor/scan``    bof_estimator, supervisor
``sensor/odometry``  bof_estimator, supervisor
``perception/grid``  pvo_planner, supervisor
``planner/proposal``  supervisor
``control/estop``  supervisor
``control/cmd_vel``  sensor_sim (the robot)
=================  ====================================

Kinds: random bytes, truncated msgpack, wrong schema version, wrong type tag,
a missing or unknown field, every field in turn of the wrong type, dtype,
shape or rank, NaN and infinities, a payload over the type's size limit,
repeated and regressing ``seq``; on ``cmd_vel`` also unsigned, forged,
tampered, stale and replayed commands. Each must leave every service running
(process alive, liveliness token up), be counted (``ServiceStats.rejected``
grows by at least the number sent), and be logged once per kind per interval,
not per message.

Two stacks, one per class, each stopped before the next starts:

* ``TestIdleConsumers``: estimator, planner and supervisor, no simulator, so
  nothing else reaches their keep-the-latest mailboxes (the estimator's scans,
  the planner's grids) and each bad message paced a few ms apart is read, not
  overwritten: the counts are exact lower bounds.
* ``TestTheRobot``: the simulator and the planner without the supervisor
  (the simulator told to need only the planner): no invalid command may move
  the robot. Then the supervisor, and a burst of bad input on every key while
  the robot drives: no collision, and it still reaches its goal.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from shared.auth import load_key
from shared.bus import Publisher, ZenohBus
from shared.codec import (
    INT64_MAX,
    INT64_MIN,
    ArrayField,
    BoolField,
    FloatField,
    FloatTupleField,
    IntField,
    IntTupleField,
    OptionalArrayField,
    StrField,
)
from shared.command_gate import MAGIC, CommandSealer
from shared.geometry import GridGeometry
from shared.keys import Keys
from shared.messages import (
    PDF_CODE_PEAK,
    CodecError,
    EStop,
    GridMsg,
    LaserScan,
    MessageBase,
    Odometry,
    Proposal,
    ServiceStats,
    Twist,
    decode,
    encode,
    quaternion_from_yaw,
)
from shared.scenario import load_scenario, scenario_to_dict
from shared.service import REJECT_LOG_INTERVAL_S
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .conftest import (
    Observed,
    observed_stack,
    sim_config_file,
    speed_mps,
    wait_until,
    write_scenario,
)

pytestmark = pytest.mark.system

STATS_TIMEOUT_S = 6.0  # counters are published every second; a loaded machine is slower
# Between bad messages to a keep-the-latest mailbox (the estimator's scans, the planner's
# grids): refusing one takes about a millisecond, but on a loaded two-core machine the
# reader may wait tens of ms for a core, and a message that comes before it read the last
# one replaces it (uncounted, by design). 25 Hz, five times the sensors' own rate.
PACE_S = 0.04
# Bad grids are built on a small geometry (16 x 16 cells): a decoder refuses them for the
# field at fault before it ever compares geometries, and they weigh 25 kB, not 1.4 MB.
SMALL_GRID = GridGeometry(
    size_cells=(16, 16), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=4
)
FLOOD = 200
SUBSCRIBERS: Mapping[str, tuple[str, ...]] = {
    "scan": ("bof_estimator", "supervisor"),
    "odometry": ("bof_estimator", "supervisor"),
    "grid": ("pvo_planner", "supervisor"),
    "proposal": ("supervisor",),
    "estop": ("supervisor",),
}
_REFUSED = re.compile(
    r"WARNING (?P<service>\w+)\[\d+\] \S+: refused a message on (?P<key>\S+): (?P<error>.*)$"
)


# --- valid messages, and what no correct publisher sends --------------------------------------


def valid_message(name: str, *, seq: int, geometry: GridGeometry) -> MessageBase:
    """A well-formed, fresh message of the type the key ``name`` carries."""
    now = time.time_ns()
    if name == "scan":
        ranges = np.full(360, np.inf, dtype=np.float32)
        ranges[100:140] = 1.5
        return LaserScan(
            seq=seq, stamp_ns=now, frame_id="base_laser", angle_min_rad=-math.pi / 2,
            angle_max_rad=-math.pi / 2 + 359 * (2 * math.pi / 360),
            angle_increment_rad=2 * math.pi / 360, time_increment_s=0.0, scan_time_s=0.2,
            range_min_m=0.0, range_max_m=2.0, ranges_m=ranges,
            intensities=np.zeros(0, dtype=np.float32),
        )  # fmt: skip
    if name == "odometry":
        return Odometry(
            seq=seq, stamp_ns=now, frame_id="odom", child_frame_id="base_link",
            position_m=(0.0, -4.0, 0.0), orientation_xyzw=quaternion_from_yaw(0.0),
            linear_mps=(0.0, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.0),
            pose_covariance=np.eye(6).reshape(36), twist_covariance=None,
        )  # fmt: skip
    if name == "grid":
        x, y = geometry.size_cells
        return GridMsg(
            seq=seq, stamp_ns=now, geometry=geometry, origin_cell=(0, -40),
            robot_position_m=(0.0, -4.0), robot_yaw_rad=0.0, robot_velocity_mps=(0.0, 0.0),
            scan_seq=-1, scan_stamp_ns=now, num_objects=0,
            occupancy=np.zeros((x, y), dtype=np.float32),
            velocity_pdf_code=np.full((geometry.num_velocity_bins, x, y), PDF_CODE_PEAK, np.uint8),
            labels=np.full((x, y), -1, dtype=np.int16),
        )  # fmt: skip
    if name == "proposal":
        return Proposal(
            seq=seq, stamp_ns=now, velocity_mps=(0.0, 0.0), braking=False, t_coll_s=1.0,
            p_collision=0.0, num_safe=1, num_candidates=25, compute_ms=1.0, grid_seq=0,
            scan_seq=-1, scan_stamp_ns=now,
        )  # fmt: skip
    if name == "estop":
        return EStop(seq=seq, stamp_ns=now, engaged=True, source="bad-input test")
    if name == "cmd_vel":
        return Twist(
            seq=seq, stamp_ns=now, frame_id="odom", linear_mps=(0.0, 2.0, 0.0),
            angular_radps=(0.0, 0.0, 0.0), source_seq=-1, scan_seq=-1, braking=False, reason="",
        )  # fmt: skip
    raise ValueError(name)


@dataclass(frozen=True, slots=True)
class Bad:
    kind: str
    payload: bytes


def _pack(body: Mapping[str, object]) -> bytes:
    packed = msgpack.packb(dict(body), use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


def _field_variants(name: str, spec: object, value: Any) -> Iterator[tuple[str, object]]:
    """``(kind, wire value)`` for one field that no decoder may accept."""
    nan, inf = math.nan, math.inf
    if isinstance(spec, OptionalArrayField):
        if value is None:
            return
        spec = spec.inner
    if isinstance(spec, ArrayField):
        other = "<f8" if spec.dtype != "<f8" else "<f4"
        yield "wrong dtype", {**value, "dtype": other}
        yield "wrong shape", {**value, "shape": [s + 1 for s in value["shape"]]}
        yield "wrong rank", {**value, "shape": [*value["shape"], 1]}
        yield "wrong type", [1.0, 2.0]  # a list where raw bytes belong
        if spec.dtype[1] == "f" and math.prod(value["shape"]):
            for kind, bad in (("NaN", nan), ("infinity", -inf)):
                data = np.frombuffer(value["data"], dtype=spec.dtype).copy()
                data.flat[len(data) // 2] = bad
                yield kind, {**value, "data": data.tobytes()}
    elif isinstance(spec, FloatField):
        yield "NaN", nan
        yield "infinity", -inf
        if not spec.allow_pos_inf:
            yield "infinity", inf
        yield "wrong type", "1.0"
        yield "wrong type", 1  # an int where the wire wants a float
    elif isinstance(spec, FloatTupleField):
        yield "NaN", [nan, *value[1:]]
        yield "infinity", [*value[:-1], inf]
        yield "wrong shape", [*value, 0.0]
    elif isinstance(spec, IntTupleField):
        yield "wrong shape", [*value, 0]
        yield "wrong type", [float(v) for v in value]
    elif isinstance(spec, IntField):
        yield "wrong type", float(value)
        if spec.lo > INT64_MIN:
            yield "out of range", spec.lo - 1
        else:
            yield "out of range", spec.hi + 1 if spec.hi < INT64_MAX else 2**63
    elif isinstance(spec, BoolField):
        yield "wrong type", int(value)
    elif isinstance(spec, StrField):
        yield "wrong type", 5
        yield "wrong type", b"bytes"
    elif name == "geometry":
        yield "wrong shape", {**value, "size_cells": [*value["size_cells"], 1]}
        yield "NaN", {**value, "cell_size_m": nan}


def bad_payloads(valid: MessageBase, *, seed: int = 0) -> list[Bad]:
    """Payloads derived from ``valid`` that a strict decoder must refuse, every kind."""
    rng = np.random.default_rng(seed)
    cls = type(valid)
    raw = encode(valid)
    body: dict[str, Any] = msgpack.unpackb(raw, raw=False)
    out = [Bad("random bytes", rng.bytes(int(n))) for n in rng.integers(1, 400, size=8)]
    out += [
        Bad("truncated msgpack", raw[:cut]) for cut in np.linspace(1, len(raw) - 1, 8, dtype=int)
    ]
    for version in (cls.schema_version + 1, 0, str(cls.schema_version)):
        out.append(Bad("schema version", _pack({**body, "schema_version": version})))
    out.append(Bad("type tag", _pack({**body, "type": "Proposal" if cls is EStop else "EStop"})))
    out.append(Bad("missing field", _pack({k: v for k, v in body.items() if k != "stamp_ns"})))
    out.append(Bad("unknown field", _pack({**body, "extra_m": 1.0})))
    as_array = msgpack.packb([body], use_bin_type=True)
    out.append(Bad("not a map", as_array))
    for name, spec in cls.wire_fields.items():
        for kind, value in _field_variants(name, spec, body[name]):
            out.append(Bad(f"{kind} ({name})", _pack({**body, name: value})))
    # Over the type's limit: a well-formed map that a decoder must not even unpack.
    padding = b"\0" * (cls.max_payload_bytes + 1 - len(raw))
    out.append(Bad("oversized", _pack({**body, "padding": padding})))
    return out


def refused(cls: type[MessageBase], bads: Sequence[Bad]) -> None:
    """The test's own check that every bad payload really is one."""
    for bad in bads:
        with pytest.raises(CodecError):
            decode(cls, bad.payload)


# --- observing the services ---------------------------------------------------------------------


def fresh_stats(obs: Observed, services: Sequence[str]) -> dict[str, ServiceStats]:
    """Each service's counters from a report made after now (none in flight before it)."""
    since_ns = time.time_ns()

    def fresh() -> bool:
        stats = dict(obs.run.stats)
        return all(s in stats and stats[s].stamp_ns > since_ns for s in services)

    assert wait_until(fresh, timeout_s=STATS_TIMEOUT_S, poll_s=0.02), (
        f"no fresh counters from {services}: {dict(obs.run.stats)}"
    )
    stats = dict(obs.run.stats)
    return {s: stats[s] for s in services}


def wait_rejected(
    obs: Observed, baseline: Mapping[str, ServiceStats], *, at_least: Mapping[str, int]
) -> dict[str, int]:
    """Rejections counted since ``baseline``, once each service reached ``at_least`` (or
    the deadline passed)."""

    def grown() -> dict[str, int]:
        stats = dict(obs.run.stats)
        return {s: stats[s].rejected - baseline[s].rejected for s in baseline}

    wait_until(
        lambda: all(grown()[s] >= n for s, n in at_least.items()),
        timeout_s=STATS_TIMEOUT_S,
        poll_s=0.05,
    )
    return grown()


def assert_all_running(obs: Observed, services: Sequence[str]) -> None:
    stack = obs.stack
    dead = {
        s: stack.processes[s].popen.poll()
        for s in services
        if stack.processes[s].popen.poll() is not None
    }
    assert not dead, f"exited: {dead}; logs in {stack.run_dir}"
    assert set(services) <= stack.alive(), f"liveliness lost: {set(services) - stack.alive()}"


def log_mark(obs: Observed, services: Sequence[str]) -> dict[str, int]:
    return {s: len(obs.log_path(s).read_text().splitlines()) for s in services}


def refusal_lines(obs: Observed, service: str, *, key: str, since_line: int = 0) -> list[str]:
    """The errors of the service's "refused a message on KEY" log lines after ``since_line``."""
    lines = obs.log_path(service).read_text().splitlines()[since_line:]
    return [m["error"] for m in map(_REFUSED.search, lines) if m and m["key"] == key]


def assert_logged_sparingly(
    obs: Observed, service: str, *, key: str, since_line: int, sent: int, elapsed_s: float
) -> None:
    """At most one line per kind (the error's text before its first ':', as the services
    group them) per ``REJECT_LOG_INTERVAL_S``, whatever was sent."""
    errors = refusal_lines(obs, service, key=key, since_line=since_line)
    per_kind: dict[str, int] = {}
    for error in errors:
        kind = error.split(":")[0]
        per_kind[kind] = per_kind.get(kind, 0) + 1
    bound = 1 + math.ceil(elapsed_s / REJECT_LOG_INTERVAL_S)
    assert all(n <= bound for n in per_kind.values()), (service, key, per_kind)
    # Each payload here is a kind of its own, mostly: fewer lines than messages still says
    # "not per message"; the flood test sends one kind 200 times.
    assert len(errors) < sent, f"{service} logged {len(errors)} lines for {sent} messages"
    # ...and it did say what it refused, once at least (in this test or an earlier one).
    assert refusal_lines(obs, service, key=key), f"{service} never logged a refusal on {key}"


@dataclass(slots=True)
class Attacker:
    """The test's own session on the bus: a warmed-up publisher per key."""

    bus: ZenohBus
    publishers: dict[str, Publisher]

    def send(self, key: str, payloads: Sequence[bytes], *, pace_s: float) -> None:
        publisher = self.publishers[key]
        for payload in payloads:
            publisher.put(payload)
            if pace_s:
                time.sleep(pace_s)


@pytest.fixture(scope="class")
def attacker_factory() -> Iterator[list[ZenohBus]]:
    opened: list[ZenohBus] = []
    try:
        yield opened
    finally:
        for bus in opened:
            bus.close()


def open_attacker(obs: Observed, keys: Sequence[str], opened: list[ZenohBus]) -> Attacker:
    """A client of the stack's router with a publisher per key, each put on a route that
    exists (warm-up samples until the router session hears one: a new publisher's first
    samples may go before the route does)."""
    stack = obs.stack
    assert stack.bus is not None
    client = ZenohOptions(mode="client", connect=(stack.endpoint,), listen=())
    bus = ZenohBus(build_zenoh_config(client))
    opened.append(bus)
    publishers = {}
    for key in keys:
        publisher = bus.publisher(key, block_when_congested=True)
        with stack.bus.subscriber(key, capacity=1024) as probe:

            def heard(p: Publisher = publisher, s: Any = probe) -> bool:
                p.put(b"warm-up")
                sample = s.recv(0.01)
                return sample is not None and sample.payload == b"warm-up"

            assert wait_until(heard, timeout_s=5.0), f"no route for {key}"
        publishers[key] = publisher
    return Attacker(bus=bus, publishers=publishers)


def crossroad_file(path: Path, *, input_mode: str) -> Path:
    data = scenario_to_dict(load_scenario("crossroad"))
    data["input"] = input_mode
    write_scenario(data, path)
    return path


# --- the estimator, the planner and the supervisor, with no simulator ---------------------------


@dataclass(slots=True)
class Idle:
    obs: Observed
    attacker: Attacker
    geometry: GridGeometry


@pytest.fixture(scope="class")
def idle(
    tmp_path_factory: pytest.TempPathFactory, attacker_factory: list[ZenohBus]
) -> Iterator[Idle]:
    folder = tmp_path_factory.mktemp("bad_input_idle")
    path = crossroad_file(folder / "crossroad_sensor.toml", input_mode="sensor")
    scenario = load_scenario(path)
    with observed_stack(
        scenario, path, run_dir=folder / "run", without=frozenset({"sensor_sim"})
    ) as obs:
        keys = obs.stack.keys
        names = [keys.scan, keys.odometry, keys.grid, keys.proposal, keys.estop]
        attacker = open_attacker(obs, names, attacker_factory)
        yield Idle(obs=obs, attacker=attacker, geometry=scenario.geometry)


def _key(keys: Keys, name: str) -> str:
    key = getattr(keys, name)
    assert isinstance(key, str)
    return key


class TestIdleConsumers:
    @pytest.mark.parametrize("name", sorted(SUBSCRIBERS))
    def test_every_kind_of_bad_input_is_refused_counted_and_logged_once(
        self, idle: Idle, name: str
    ) -> None:
        obs, services = idle.obs, SUBSCRIBERS[name]
        key = _key(obs.stack.keys, name)
        valid = valid_message(name, seq=1, geometry=SMALL_GRID)
        bads = bad_payloads(valid)
        refused(type(valid), bads)
        kinds = {b.kind.split(" (")[0] for b in bads}
        assert {"random bytes", "truncated msgpack", "schema version", "oversized"} <= kinds
        if name != "estop":  # EStop has no number to spoil
            assert {"NaN", "infinity", "wrong shape"} <= kinds

        baseline = fresh_stats(obs, services)
        marks = log_mark(obs, services)
        states = obs.states.mark()
        started = time.monotonic()
        pace = PACE_S if name in ("grid", "scan") else 0.002  # the others: callbacks
        idle.attacker.send(key, [b.payload for b in bads], pace_s=pace)
        grown = wait_rejected(obs, baseline, at_least=dict.fromkeys(services, len(bads)))
        elapsed_s = time.monotonic() - started

        for service in services:
            assert grown[service] >= len(bads), (
                f"{service} counted {grown[service]} of {len(bads)} bad {name} messages"
            )
            assert_logged_sparingly(
                obs, service, key=key, since_line=marks[service], sent=len(bads),
                elapsed_s=elapsed_s,
            )  # fmt: skip
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))
        if name == "estop":  # each of them asked to engage it, none was a valid EStop
            after = obs.states.wait_for(lambda r: True, start=states, timeout_s=3.0)
            assert after is not None and after.message.state != "estop", after

    def test_a_flood_of_garbage_is_counted_but_logged_a_few_times(self, idle: Idle) -> None:
        obs = idle.obs
        key = obs.stack.keys.odometry
        rng = np.random.default_rng(1)
        payloads = [rng.bytes(int(n)) for n in rng.integers(1, 200, size=FLOOD)]
        refused(Odometry, [Bad("random", p) for p in payloads])
        services = SUBSCRIBERS["odometry"]  # both read it in a callback: nothing overwritten
        baseline = fresh_stats(obs, services)
        marks = log_mark(obs, services)
        started = time.monotonic()
        idle.attacker.send(key, payloads, pace_s=0.0)  # as fast as the bus takes them
        grown = wait_rejected(obs, baseline, at_least=dict.fromkeys(services, FLOOD))
        for service in services:
            assert grown[service] >= FLOOD
            lines = refusal_lines(obs, service, key=key, since_line=marks[service])
            assert len(lines) <= 1 + 2 * math.ceil((time.monotonic() - started) / 5.0), lines
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))

    def test_repeated_or_regressing_scan_seq_is_refused_by_the_estimator(self, idle: Idle) -> None:
        obs, attacker = idle.obs, idle.attacker
        keys = obs.stack.keys
        seq = 50_000
        assert obs.stack.bus is not None
        with obs.stack.bus.subscriber(keys.grid, capacity=64) as grids:
            # One good scan (with its odometry): the estimator's baseline, answered by a grid.
            attacker.send(
                keys.odometry,
                [encode(valid_message("odometry", seq=seq, geometry=idle.geometry))],
                pace_s=0.02,
            )
            attacker.send(
                keys.scan,
                [encode(valid_message("scan", seq=seq, geometry=idle.geometry))],
                pace_s=0.0,
            )
            answer = _first(grids, lambda g: g.scan_seq == seq, timeout_s=15.0)
            assert answer is not None, "the estimator did not answer a valid scan"
            baseline = fresh_stats(obs, ("bof_estimator",))
            replays = [seq] * 5 + [seq - 1 - i for i in range(5)]
            payloads = [
                encode(valid_message("scan", seq=s, geometry=idle.geometry)) for s in replays
            ]
            attacker.send(keys.scan, payloads, pace_s=0.02)
            grown = wait_rejected(obs, baseline, at_least={"bof_estimator": len(payloads)})
            assert grown["bof_estimator"] >= len(payloads)
            late = _first(grids, lambda g: g.scan_seq <= seq, timeout_s=0.3)
            assert late is None, f"the estimator answered a replayed scan: {late}"
        assert any("not after" in e for e in refusal_lines(obs, "bof_estimator", key=keys.scan))
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))

    def test_repeated_regressing_stale_or_foreign_grids_are_refused_by_the_planner(
        self, idle: Idle
    ) -> None:
        obs, attacker = idle.obs, idle.attacker
        keys = obs.stack.keys
        seq = 10**6
        assert obs.stack.bus is not None
        with obs.stack.bus.subscriber(keys.proposal, capacity=64) as proposals:
            good = encode(valid_message("grid", seq=seq, geometry=idle.geometry))
            attacker.send(keys.grid, [good], pace_s=0.0)
            answer = _first(proposals, lambda p: p.grid_seq == seq, timeout_s=15.0, cls=Proposal)
            assert answer is not None, "the planner did not answer a valid grid"
            baseline = fresh_stats(obs, ("pvo_planner",))
            grid = valid_message("grid", seq=seq, geometry=idle.geometry)
            assert isinstance(grid, GridMsg)
            foreign = GridGeometry(size_cells=(64, 64), cell_size_m=0.2, step_s=0.2,
                                   max_velocity_cells_per_step=4)  # fmt: skip
            bad = [_regrid(grid, seq=seq) for _ in range(3)]  # repeated
            bad += [_regrid(grid, seq=seq - 1 - i) for i in range(3)]  # regressing
            bad += [_regrid(grid, seq=seq + 1 + i, stamp_ns=time.time_ns() - 3 * 10**9)
                    for i in range(3)]  # stale  # fmt: skip
            bad += [encode(valid_message("grid", seq=seq + 10 + i, geometry=foreign))
                    for i in range(3)]  # another planner's geometry  # fmt: skip
            attacker.send(keys.grid, bad, pace_s=PACE_S)
            grown = wait_rejected(obs, baseline, at_least={"pvo_planner": len(bad)})
            assert grown["pvo_planner"] >= len(bad)
            late = _first(proposals, lambda p: p.grid_seq != seq, timeout_s=0.3, cls=Proposal)
            assert late is None, f"the planner answered a refused grid: {late}"
        errors = refusal_lines(obs, "pvo_planner", key=keys.grid)
        for why in ("not after", "stale grid", "is not the planner's"):
            assert any(why in e for e in errors), (why, errors)
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))

    def test_repeated_or_regressing_proposals_are_refused_by_the_supervisor(
        self, idle: Idle
    ) -> None:
        obs, attacker = idle.obs, idle.attacker
        keys = obs.stack.keys
        seq = 10**7
        baseline = fresh_stats(obs, ("supervisor",))
        attacker.send(
            keys.proposal,
            [encode(valid_message("proposal", seq=seq, geometry=idle.geometry))],
            pace_s=0.0,
        )
        assert wait_until(
            lambda: (
                dict(obs.run.stats)["supervisor"].messages_in > baseline["supervisor"].messages_in
            ),
            timeout_s=STATS_TIMEOUT_S,
        )  # the good one was accepted: the supervisor's baseline seq
        baseline = fresh_stats(obs, ("supervisor",))
        replays = [seq] * 5 + [seq - 1 - i for i in range(5)]
        payloads = [
            encode(valid_message("proposal", seq=s, geometry=idle.geometry)) for s in replays
        ]
        attacker.send(keys.proposal, payloads, pace_s=0.0)
        grown = wait_rejected(obs, baseline, at_least={"supervisor": len(payloads)})
        assert grown["supervisor"] >= len(payloads)
        errors = refusal_lines(obs, "supervisor", key=keys.proposal)
        assert any("seq_repeated" in e or "seq_regressed" in e for e in errors), errors
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))


def _regrid(grid: GridMsg, *, seq: int, stamp_ns: int | None = None) -> bytes:
    body: dict[str, Any] = msgpack.unpackb(encode(grid), raw=False)
    body["seq"] = seq
    body["stamp_ns"] = time.time_ns() if stamp_ns is None else stamp_ns
    return _pack(body)


def _first(
    subscriber: Any, predicate: Any, *, timeout_s: float, cls: type[MessageBase] = GridMsg
) -> Any:
    """The first message on ``subscriber`` (decoded as ``cls``) that satisfies ``predicate``."""
    deadline = time.monotonic() + timeout_s
    while (remaining := deadline - time.monotonic()) > 0:
        sample = subscriber.recv(min(remaining, 0.05))
        if sample is None:
            continue
        try:
            message = decode(cls, sample.payload)
        except CodecError:
            continue  # the test's own bad input
        if predicate(message):
            return message
    return None


# --- the robot: the simulator first without the supervisor, then with it ----------------------


@dataclass(slots=True)
class Robot:
    obs: Observed
    attacker: Attacker
    geometry: GridGeometry
    signer: CommandSealer  # this test's own "supervisor": one epoch
    key: bytes


@pytest.fixture(scope="class")
def robot(
    tmp_path_factory: pytest.TempPathFactory, attacker_factory: list[ZenohBus]
) -> Iterator[Robot]:
    folder = tmp_path_factory.mktemp("bad_input_robot")
    path = crossroad_file(folder / "crossroad.toml", input_mode="perfect")
    scenario = load_scenario(path)
    # The simulator steps with the planner alone: without a supervisor no command comes,
    # and the dead-man holds the robot.
    config = sim_config_file(folder / "sensor_sim.toml", required_services=["pvo_planner"])
    with observed_stack(
        scenario, path, run_dir=folder / "run", services=("sensor_sim", "pvo_planner"),
        extra_args={"sensor_sim": ("--config", str(config))},
    ) as obs:  # fmt: skip
        keys = obs.stack.keys
        names = [keys.scan, keys.odometry, keys.grid, keys.proposal, keys.estop, keys.cmd_vel]
        attacker = open_attacker(obs, names, attacker_factory)
        key = load_key(obs.stack.key_file)
        signer = CommandSealer(key, key_expr=keys.cmd_vel)
        yield Robot(obs=obs, attacker=attacker, geometry=scenario.geometry, signer=signer, key=key)


def _twist(seq: int, *, vy_mps: float, stamp_ns: int | None = None) -> bytes:
    return encode(
        Twist(seq=seq, stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
              frame_id="odom", linear_mps=(0.0, vy_mps, 0.0), angular_radps=(0.0, 0.0, 0.0),
              source_seq=-1, scan_seq=-1, braking=False, reason="")
    )  # fmt: skip


def bad_commands(
    signer: CommandSealer, *, key: bytes, replay_seq: int, with_payloads: bool = True
) -> list[Bad]:
    """Commands asking for 2 m/s that the robot must never act on."""
    key_expr = signer.key_expr
    other = CommandSealer(b"another key, same length as ok!", key_expr=key_expr)
    elsewhere = CommandSealer(key, key_expr=key_expr.replace("/control/", "/other_robot/"))
    fast = _twist(10**6, vy_mps=2.0)
    tampered = bytearray(signer.seal(_twist(10**6, vy_mps=0.0)))
    tampered[-1] ^= 0x01  # changed after signing
    out = [
        Bad("unsigned", fast),
        Bad("signed with another key", other.seal(fast)),
        Bad("forged tag", MAGIC + signer.epoch + b"\0" * 32 + fast),
        Bad("tampered", bytes(tampered)),
        Bad("truncated tag", signer.seal(fast)[:20]),
        Bad("sealed for another robot", elsewhere.seal(fast)),
        Bad(
            "stale", signer.seal(_twist(10**6 + 1, vy_mps=2.0, stamp_ns=time.time_ns() - 2 * 10**9))
        ),
        Bad(
            "from the future",
            signer.seal(_twist(10**6 + 2, vy_mps=2.0, stamp_ns=time.time_ns() + 2 * 10**9)),
        ),
        Bad("replayed seq", signer.seal(_twist(replay_seq, vy_mps=2.0))),
        Bad("regressing seq", signer.seal(_twist(replay_seq - 1, vy_mps=2.0))),
    ]
    if not with_payloads:
        return out
    # Correctly signed, but no valid Twist inside (NaN, wrong schema, ...).
    valid = Twist(seq=10**6 + 3, stamp_ns=time.time_ns(), frame_id="odom",
                  linear_mps=(0.0, 2.0, 0.0), angular_radps=(0.0, 0.0, 0.0), source_seq=-1,
                  scan_seq=-1, braking=False, reason="")  # fmt: skip
    out += [Bad(f"signed, {b.kind}", signer.seal(b.payload)) for b in bad_payloads(valid)[:-1]]
    return out


class TestTheRobot:
    def test_no_invalid_command_moves_the_robot(self, robot: Robot) -> None:
        obs, attacker, signer = robot.obs, robot.attacker, robot.signer
        keys = obs.stack.keys

        def at_rest() -> bool:
            truth = obs.latest_truth()
            return (
                truth is not None and truth.step >= 2 and speed_mps(truth.robot_velocity_mps) == 0.0
            )

        assert wait_until(at_rest, timeout_s=20.0), (
            f"dead-man did not hold the robot: {obs.latest_truth()}"
        )
        rest = obs.latest_truth()
        assert rest is not None

        # A valid "stand still" (seq 1): the robot's baseline for the replays below.
        baseline = fresh_stats(obs, ("sensor_sim",))
        attacker.send(keys.cmd_vel, [signer.seal(_twist(1, vy_mps=0.0))], pace_s=0.0)
        assert wait_until(
            lambda: (
                dict(obs.run.stats)["sensor_sim"].messages_in > baseline["sensor_sim"].messages_in
            ),
            timeout_s=STATS_TIMEOUT_S,
        ), "the simulator did not take a valid command"

        baseline = fresh_stats(obs, ("sensor_sim",))
        marks = log_mark(obs, ("sensor_sim",))
        started = time.monotonic()
        sent = 0
        for burst in range(8):  # 1.6 s, 8 simulator steps: every kind, then the forgeries
            bads = bad_commands(signer, key=robot.key, replay_seq=1, with_payloads=burst == 0)
            attacker.send(keys.cmd_vel, [b.payload for b in bads], pace_s=0.001)
            sent += len(bads)
            time.sleep(0.2)
        last_sent_ns = time.time_ns()
        assert wait_until(lambda: len(obs.truths_since(last_sent_ns)) >= 2, timeout_s=5.0)

        held = [(t.step, t.robot_velocity_mps, t.robot_position_m) for t in obs.truths()]
        held = [h for h in held if h[0] >= rest.step]
        assert len(held) >= 7
        assert all(v == (0.0, 0.0) and p == rest.robot_position_m for _, v, p in held), held
        grown = wait_rejected(obs, baseline, at_least={"sensor_sim": sent})
        assert grown["sensor_sim"] >= sent
        assert_logged_sparingly(
            obs, "sensor_sim", key=keys.cmd_vel, since_line=marks["sensor_sim"], sent=sent,
            elapsed_s=time.monotonic() - started,
        )  # fmt: skip
        assert_all_running(obs, ("sensor_sim", "pvo_planner"))

    def test_bad_input_everywhere_while_driving_keeps_the_robot_safe(self, robot: Robot) -> None:
        obs, attacker = robot.obs, robot.attacker
        stack, keys = obs.stack, obs.stack.keys
        stack.start("supervisor")
        assert stack.wait_alive(["supervisor"], timeout_s=30.0)
        obs.wait_moving(min_speed_mps=0.3, timeout_s=20.0)

        baseline = fresh_stats(obs, ("supervisor", "sensor_sim"))
        to_supervisor = 0
        for name in ("scan", "odometry", "grid", "proposal", "estop"):
            bads = bad_payloads(valid_message(name, seq=10**6, geometry=SMALL_GRID))
            attacker.send(_key(keys, name), [b.payload for b in bads], pace_s=0.0)
            to_supervisor += len(bads)
        commands = bad_commands(robot.signer, key=robot.key, replay_seq=1)
        attacker.send(keys.cmd_vel, [b.payload for b in commands], pace_s=0.0)

        grown = wait_rejected(
            obs, baseline, at_least={"supervisor": to_supervisor, "sensor_sim": len(commands)}
        )
        assert grown["supervisor"] >= to_supervisor
        assert grown["sensor_sim"] >= len(commands)
        assert_all_running(obs, ("sensor_sim", "pvo_planner", "supervisor"))

        # The burst is over: the stack recovers and the robot reaches its goal, unhurt.
        assert obs.run.done.wait(timeout=40.0), f"run not over: {obs.latest_truth()}"
        last = obs.latest_truth()
        assert last is not None and last.reached_goal
        assert obs.collisions() == [], f"collisions at steps {obs.collisions()}"
        assert_all_running(obs, ("sensor_sim", "pvo_planner", "supervisor"))
