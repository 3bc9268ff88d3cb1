"""Bad input on every key a service subscribes to: refused, counted, logged sparingly, and safe.

The test is a process on the bus (its own Zenoh client sessions connected to
the stack's router, each authenticated as an identity that may put the keys
it injects on, one that does not run in that stack) publishing what no
correct publisher sends, on each key some service subscribes to:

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

The bad payloads go sealed by the key's legitimate producer (the test seals
them itself on a raw authenticated session), so that what refuses them is
the consumer's decoder. The envelope's own refusals, per key: unsealed, sealed
by an identity that may not put the key (the key's consumer, the launcher's
router identity), a forged or tampered signature, sealed for another robot's
key, truncated, a replay within a session, one of a session superseded by a
restart, one of a session older than the newest. And no session opens
without valid credentials, nor puts outside its identity's keys.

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
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from services.launcher.stack import Stack
from shared.auth import CommandSigner, load_key, new_nonce
from shared.bus import BusError, Publisher, Sample, ZenohBus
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
from shared.envelope import Sealer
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
from shared.secure_bus import SecureBus
from shared.service import REJECT_LOG_INTERVAL_S
from shared.trust import producers
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .conftest import (
    Observed,
    identity_credentials,
    identity_sealer,
    observed_stack,
    raw_identity_bus,
    router_session,
    sim_config_file,
    speed_mps,
    wait_until,
    warm_route,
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


# Who the test injects each key as: a producer the key allows (the router drops what a
# session puts outside its identity's keys), and, per stack, one that is not running there,
# so that the test's session epoch supersedes no real service's on that key. The idle stack
# runs the planner, which proposes only on a valid grid (one test): a test that needs its own
# proposals accepted starts a new planner session first (``Attacker.restart``). No simulator
# runs there: its identity brings the scans, the odometry and the grids.
IDLE_AS: Mapping[str, str] = {
    "scan": "sensor_sim",
    "odometry": "sensor_sim",
    "grid": "sensor_sim",
    "proposal": "pvo_planner",
    "estop": "operator",
}
# The robot's stack runs the simulator (scans, odometry, grids: sensor_sim) and the planner:
# decoder-bad proposals, which only a pvo_planner seal would carry to the supervisor's
# decoder, would supersede the real planner there; while driving they come unsealed instead.
ROBOT_AS: Mapping[str, str] = {
    "scan": "sensors",
    "odometry": "sensors",
    "grid": "bof_estimator",
    "proposal": "pvo_planner",
    "estop": "operator",
    "cmd_vel": "supervisor",
}
# Identities one service holds: a new session of one supersedes the old for good (its
# restart, to every consumer). The tools' and sensor drivers' (operator, sensors, ...) may
# be held by several processes at once, whose sessions the verifier treats as it sees fit.
ONE_SESSION = frozenset({"sensor_sim", "bof_estimator", "pvo_planner", "supervisor", "ros2_bridge"})
# A trusted identity that may not put the key: mostly the key's own consumer (the estimator
# checks scans with public keys only, so it cannot forge them).
FOREIGN: Mapping[str, str] = {
    "scan": "bof_estimator",
    "odometry": "pvo_planner",
    "grid": "pvo_planner",
    "proposal": "supervisor",
    "estop": "supervisor",
}


@dataclass(slots=True)
class Attacker:
    """The test's own sessions on the bus, one per identity it injects as (each a client of
    the stack's router with that identity's credentials), with a warmed-up publisher per key.

    :meth:`send` seals each payload as the key's producer (``cmd_vel``: as it is, the
    supervisor's command key seals it), so that what judges it is the consumer's decoder;
    :meth:`send_raw` puts the bytes as they are (an envelope the test built, or none).
    """

    stack: Stack
    identities: dict[str, str]  # key -> identity
    publishers: dict[str, Publisher]
    sealers: dict[str, Sealer]  # identity -> its session's sealer

    def identity(self, key: str) -> str:
        return self.identities[key]

    def sealer(self, key: str) -> Sealer:
        return self.sealers[self.identities[key]]

    def restart(self, identity: str) -> Sealer:
        """A new session epoch for ``identity``: consumers take it as a restart of it."""
        self.sealers[identity] = identity_sealer(self.stack, identity)
        return self.sealers[identity]

    def seal(self, key: str, payload: bytes) -> bytes:
        if key == self.stack.keys.cmd_vel:
            return payload
        return self.sealer(key).seal(key, payload)

    def send(self, key: str, payloads: Sequence[bytes], *, pace_s: float) -> None:
        """Seal (when it is put: the stamp is fresh) and put each payload."""
        self._put(key, payloads, pace_s=pace_s, seal=True)

    def send_raw(self, key: str, payloads: Sequence[bytes], *, pace_s: float) -> None:
        self._put(key, payloads, pace_s=pace_s, seal=False)

    def _put(self, key: str, payloads: Sequence[bytes], *, pace_s: float, seal: bool) -> None:
        publisher = self.publishers[key]
        for payload in payloads:
            publisher.put(self.seal(key, payload) if seal else payload)
            if pace_s:
                time.sleep(pace_s)


def open_attacker(obs: Observed, identities: Mapping[str, str], exits: ExitStack) -> Attacker:
    """A session per identity of ``identities`` (name -> identity), each with a publisher per
    key, each put on a route that exists (unsealed warm-ups, refused by every consumer,
    until the router hears one)."""
    stack = obs.stack
    sessions: dict[str, ZenohBus] = {}
    publishers: dict[str, Publisher] = {}
    by_key: dict[str, str] = {}
    for name, identity in identities.items():
        if identity not in sessions:
            sessions[identity] = exits.enter_context(raw_identity_bus(stack, identity))
        key = _key(stack.keys, name)
        publisher = sessions[identity].publisher(key, block_when_congested=True)
        warm_route(stack, publisher)
        publishers[key] = publisher
        by_key[key] = identity
    sealers = {identity: identity_sealer(stack, identity) for identity in sessions}
    return Attacker(stack=stack, identities=by_key, publishers=publishers, sealers=sealers)


@dataclass(slots=True)
class Tally:
    """What a verifier on the launcher's session, on the consumers' rules, made of a key."""

    opened: int = 0
    refused: int = 0


@contextmanager
def envelope_tally(obs: Observed, key: str) -> Iterator[Tally]:
    """Count, from now on, the samples on ``key`` that a verifier of its own (one
    subscription of the router identity, as a consumer keeps one) opens and refuses."""
    tally = Tally()

    def on_refused(_key: str, _error: Exception) -> None:
        tally.refused += 1

    def on_sample(_sample: Sample) -> None:
        tally.opened += 1

    router = identity_credentials(obs.stack, "router")
    verifying = SecureBus(router_session(obs.stack), router, obs.stack.keys, on_refused=on_refused)
    with verifying.subscribe(key, on_sample):  # not closed itself: it is the launcher's session
        yield tally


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
def idle(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Idle]:
    folder = tmp_path_factory.mktemp("bad_input_idle")
    path = crossroad_file(folder / "crossroad_sensor.toml", input_mode="sensor")
    scenario = load_scenario(path)
    with (
        observed_stack(
            scenario, path, run_dir=folder / "run", without=frozenset({"sensor_sim"})
        ) as obs,
        ExitStack() as exits,
    ):
        attacker = open_attacker(obs, IDLE_AS, exits)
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

        # Sealed by the key's producer, in a session of its own: the envelope lets each
        # through (the launcher's verifier, on the same rules, opens every one), so what
        # refuses them is the consumer's decoder.
        idle.attacker.restart(idle.attacker.identity(key))
        baseline = fresh_stats(obs, services)
        marks = log_mark(obs, services)
        states = obs.states.mark()
        started = time.monotonic()
        pace = PACE_S if name in ("grid", "scan") else 0.002  # the others: callbacks
        with envelope_tally(obs, key) as tally:
            idle.attacker.send(key, [b.payload for b in bads], pace_s=pace)
            grown = wait_rejected(obs, baseline, at_least=dict.fromkeys(services, len(bads)))
            elapsed_s = time.monotonic() - started
            assert wait_until(lambda: tally.opened >= len(bads), timeout_s=STATS_TIMEOUT_S)
            assert tally.refused == 0, "the envelope refused the test's own sealed input"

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

    @pytest.mark.parametrize("name", sorted(SUBSCRIBERS))
    def test_unsealed_foreign_forged_or_replayed_input_is_refused_by_the_envelope(
        self, idle: Idle, name: str
    ) -> None:
        obs, attacker, services = idle.obs, idle.attacker, SUBSCRIBERS[name]
        stack = obs.stack
        key = _key(stack.keys, name)
        legit, foreign = attacker.identity(key), FOREIGN[name]
        allowed = producers(stack.keys)[key]
        assert legit in allowed and foreign not in allowed and "router" not in allowed
        # Valid in every way but the envelope: a consumer that let one through would act on
        # it. The replays carry a payload only the decoder refuses, so that the ones the
        # envelope must let through still change nothing.
        message = valid_message(name, seq=2, geometry=idle.geometry)
        valid = encode(message)
        spoiled = _pack({**msgpack.unpackb(valid, raw=False), "extra_m": 1.0})
        refused(type(message), [Bad("unknown field", spoiled)])
        if name == "estop":
            # An engage acts before its seal is checked (it only stops the robot; the
            # router's access control chose who may put it): what the seal guards is the
            # release, signed with the command key, which is then valid in every way but
            # its envelope.
            signer = CommandSigner(load_key(stack.key_file))
            release = EStop(seq=2, stamp_ns=time.time_ns(), engaged=False,
                            source="bad-input test", nonce=new_nonce())  # fmt: skip
            valid, spoiled = signer.sign(encode(release)), signer.sign(spoiled)
        foreign_key = identity_credentials(stack, foreign).signing_key
        elsewhere = _key(Keys(prefix=stack.keys.prefix, robot="elsewhere"), name)
        copies = 3
        earlier = Sealer(legit, identity_credentials(stack, legit).signing_key)
        early = earlier.seal(key, spoiled)  # a session of the legit producer, sent late
        sealer = attacker.restart(legit)
        first, captured = sealer.seal(key, spoiled), sealer.seal(key, spoiled)
        tampered = bytearray(sealer.seal(key, valid))
        tampered[-1] ^= 0x01
        cases: list[tuple[str, list[bytes]]] = [
            ("not sealed", [valid] * copies),
            (
                f"identity {foreign!r} may not publish on {key}",
                [Sealer(foreign, foreign_key).seal(key, valid) for _ in range(copies)],
            ),
            (
                f"signature of {legit!r} does not verify",  # another identity's key
                [Sealer(legit, foreign_key).seal(key, valid) for _ in range(copies)],
            ),
            ("signature of", [sealer.seal(elsewhere, valid)] * copies),  # another robot's
            ("signature of", [bytes(tampered)]),  # changed after sealing
            ("sealed message truncated", [sealer.seal(key, valid)[:40]] * copies),
            ("", [first]),  # the envelope lets it through: the decoder refuses it
            ("not after", [first] * copies),  # the same message again
        ]
        pace = PACE_S if name in ("grid", "scan") else 0.002
        baseline = fresh_stats(obs, services)
        marks = log_mark(obs, services)
        started = time.monotonic()
        with envelope_tally(obs, key) as tally:
            for _, payloads in cases:
                attacker.send_raw(key, payloads, pace_s=pace)
            if legit in ONE_SESSION:
                # The producer restarts: its new session's first message goes through; then
                # one of the session it replaced, and one of a session older than the newest.
                attacker.restart(legit)
                attacker.send(key, [spoiled], pace_s=pace)
                cases.append(("", [spoiled]))
                attacker.send_raw(key, [captured], pace_s=pace)
                cases.append(("was superseded", [captured]))
                attacker.send_raw(key, [early], pace_s=pace)
                cases.append(("new epoch", [early]))
            # The launcher's own session: the router identity may publish nothing.
            assert stack.bus is not None
            with stack.bus.publisher(key) as as_router:
                for _ in range(copies):
                    as_router.put(valid)
            cases.append((f"identity 'router' may not publish on {key}", [valid] * copies))
            sent = sum(len(payloads) for _, payloads in cases)
            through = sum(len(payloads) for why, payloads in cases if not why)
            grown = wait_rejected(obs, baseline, at_least=dict.fromkeys(services, sent))
            elapsed_s = time.monotonic() - started
            # The launcher's verifier, on the same rules, opened exactly the ones it must.
            assert wait_until(lambda: tally.refused >= sent - through, timeout_s=3.0)
            assert (tally.opened, tally.refused) == (through, sent - through)
        for service in services:
            assert grown[service] >= sent, (
                f"{service} counted {grown[service]} of {sent} badly sealed {name} messages"
            )
            # Each reason, as the services group them for their log (the text before the
            # first ':'), logged once at least (the first of a kind may be older than this).
            errors = refusal_lines(obs, service, key=key)
            for reasons in (
                ("not sealed",),
                (f"identity {foreign!r} may not publish",),
                ("identity 'router' may not publish",),
                (f"signature of {legit!r} does not verify",),
                ("sealed message truncated",),
                ("not after", "was superseded", "new epoch"),  # one kind: the stream's order
            ):
                assert any(r in e for e in errors for r in reasons), (service, reasons, errors)
            assert_logged_sparingly(
                obs, service, key=key, since_line=marks[service], sent=sent, elapsed_s=elapsed_s
            )
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))
        if name == "estop":  # none of them engaged it
            after = obs.states.wait_for(lambda r: True, start=obs.states.mark(), timeout_s=3.0)
            assert after is not None and after.message.state != "estop", after

    def test_no_session_joins_without_credentials_or_puts_outside_its_identity(
        self, idle: Idle
    ) -> None:
        obs, attacker = idle.obs, idle.attacker
        stack, keys = obs.stack, obs.stack.keys
        # No credentials, a wrong password, an unknown user: the router refuses the session.
        plain = ZenohOptions(mode="client", connect=(stack.endpoint,), listen=())
        for settings in (
            (),
            (("transport/auth/usrpwd/user", "operator"), ("transport/auth/usrpwd/password", "x")),
            (("transport/auth/usrpwd/user", "intruder"), ("transport/auth/usrpwd/password", "x")),
        ):
            with pytest.raises(BusError):
                ZenohBus(build_zenoh_config(replace(plain, settings=settings))).close()
        # Authenticated sessions putting what their identity may not: the router drops it,
        # even sealed with the right producer's key (a stolen signing key alone is no use).
        marker = b"marker after the refused puts"
        with (
            raw_identity_bus(stack, "observer") as observer,
            raw_identity_bus(stack, "operator") as operator,
            router_session(stack).subscriber(keys.all, capacity=4096) as heard,
        ):
            dropped: set[bytes] = set()
            for name in sorted(SUBSCRIBERS):
                key = _key(keys, name)
                signer = identity_sealer(stack, attacker.identity(key))
                payload = signer.seal(
                    key, encode(valid_message(name, seq=3, geometry=idle.geometry))
                )
                for session in (observer, operator) if name != "estop" else (observer,):
                    with session.publisher(key) as publisher:
                        for _ in range(3):
                            publisher.put(payload)
                dropped.add(payload)
            with observer.publisher(keys.cmd_vel) as publisher:
                publisher.put(b"a command from an observer")
            dropped.add(b"a command from an observer")
            attacker.send_raw(keys.estop, [marker], pace_s=0.0)
            deadline = time.monotonic() + 5.0
            seen: list[bytes] = []
            while marker not in seen and time.monotonic() < deadline:
                sample = heard.recv(0.05)
                if sample is not None:
                    seen.append(sample.payload)
            assert marker in seen, "the router did not hear the operator's marker"
            assert not dropped & set(seen), "the router let a session put outside its identity"
        assert_all_running(obs, ("bof_estimator", "pvo_planner", "supervisor"))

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
        # A session of its own: the real planner (which proposed on the grid test's grid)
        # supersedes an older one of the test's, and a new one starts a new seq baseline.
        attacker.restart(attacker.identity(keys.proposal))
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
def robot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Robot]:
    folder = tmp_path_factory.mktemp("bad_input_robot")
    path = crossroad_file(folder / "crossroad.toml", input_mode="perfect")
    scenario = load_scenario(path)
    # The simulator steps with the planner alone: without a supervisor no command comes,
    # and the dead-man holds the robot.
    config = sim_config_file(folder / "sensor_sim.toml", required_services=["pvo_planner"])
    with (
        observed_stack(
            scenario, path, run_dir=folder / "run", services=("sensor_sim", "pvo_planner"),
            extra_args={"sensor_sim": ("--config", str(config))},
        ) as obs,
        ExitStack() as exits,
    ):  # fmt: skip
        keys = obs.stack.keys
        attacker = open_attacker(obs, ROBOT_AS, exits)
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
        # And correctly sealed 2 m/s commands, fresh and in order, put by a session whose
        # identity may not put cmd_vel: the router drops them (the robot never hears them).
        with (
            raw_identity_bus(obs.stack, "operator") as operator,
            operator.publisher(keys.cmd_vel) as not_the_supervisor,
        ):
            for burst in range(8):  # 1.6 s, 8 simulator steps: every kind, then the forgeries
                bads = bad_commands(signer, key=robot.key, replay_seq=1, with_payloads=burst == 0)
                attacker.send_raw(keys.cmd_vel, [b.payload for b in bads], pace_s=0.001)
                sent += len(bads)
                not_the_supervisor.put(signer.seal(_twist(2 * 10**6 + burst, vy_mps=2.0)))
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
            key = _key(keys, name)
            bads = [
                b.payload for b in bad_payloads(valid_message(name, seq=10**6, geometry=SMALL_GRID))
            ]
            if name == "proposal":
                # Only a pvo_planner seal takes a proposal to the supervisor's decoder, and a
                # new pvo_planner session would supersede the real planner's (its restart):
                # these are refused by the envelope, unsealed or sealed by another identity.
                foreign = identity_sealer(stack, FOREIGN[name])
                bads += [foreign.seal(key, b) for b in bads]
                attacker.send_raw(key, bads, pace_s=0.0)
            else:  # sealed by a producer of the key that is not running here
                attacker.send(key, bads, pace_s=0.0)
            to_supervisor += len(bads)
        commands = bad_commands(robot.signer, key=robot.key, replay_seq=1)
        attacker.send_raw(keys.cmd_vel, [b.payload for b in commands], pace_s=0.0)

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
