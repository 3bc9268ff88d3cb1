"""``pvonav list | echo | hz | estop | release`` against an in-process Zenoh router.

The module opens one router session on a free loopback port (multicast
scouting off); each test works under a key prefix of its own, plays the
stack's part from a thread of its own (a token, a publisher, a fake
supervisor), and runs the tool exactly as the CLI does: parsed flags in, exit
status and printed lines out, the tool joining as a Zenoh client of that
router.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from services.launcher.tools import TOOL_COMMANDS, build_parser
from services.launcher.tools.echo import EchoRecord, echo_messages
from services.launcher.tools.estop import send_estop
from services.launcher.tools.hz import rate_stats
from shared.auth import CommandSigner, load_key, new_key_file
from shared.bus import Bus, Sample, ZenohBus
from shared.clock import NS_PER_S, Pacer, SystemClock
from shared.command_gate import MAGIC, CommandSealer
from shared.keys import Keys
from shared.messages import (
    EStop,
    LaserScan,
    ServiceStats,
    SupervisorState,
    SupervisorStateName,
    Twist,
    decode,
    encode,
)
from shared.tool_cli import resolve_key
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .conftest import DEADLINE_S, free_port, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def router() -> Iterator[tuple[ZenohBus, str]]:
    """One router for the module: every test has its own key prefix (``keys``)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohOptions(mode="router", listen=(endpoint,), connect=())
    with ZenohBus(build_zenoh_config(options)) as bus:
        yield bus, endpoint


def run_tool(argv: list[str]) -> int:
    """The tool as ``pvonav <argv>`` runs it (without the CLI's logging set-up)."""
    args = build_parser().parse_args(argv)
    return TOOL_COMMANDS[args.command](args)


def flags(endpoint: str, keys: Keys) -> list[str]:
    return ["--connect", endpoint, "--prefix", keys.prefix, "--robot", keys.robot]


class Repeater:
    """Calls ``publish(i)`` every ``period_s`` on a thread until stopped (a with block)."""

    def __init__(self, publish: Callable[[int], None], *, period_s: float) -> None:
        self._publish = publish
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.count = 0

    def _run(self) -> None:
        pacer = Pacer(self._period_s, clock=SystemClock())
        while pacer.wait_next(stop=self._stop):
            self._publish(self.count)
            self.count += 1

    def __enter__(self) -> Repeater:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=DEADLINE_S)


def scan(seq: int) -> LaserScan:
    ranges = np.full(360, np.inf, dtype=np.float32)
    ranges[:90] = np.linspace(0.5, 1.9, 90, dtype=np.float32)
    return LaserScan(
        seq=seq, stamp_ns=time.time_ns(), frame_id="base_laser", angle_min_rad=-np.pi,
        angle_max_rad=-np.pi + 359 * (2 * np.pi / 360), angle_increment_rad=2 * np.pi / 360,
        time_increment_s=0.0, scan_time_s=0.2, range_min_m=0.0, range_max_m=2.0,
        ranges_m=ranges, intensities=np.zeros(0, dtype=np.float32),
    )  # fmt: skip


def twist(seq: int, *, vx_mps: float = 0.3) -> Twist:
    return Twist(
        seq=seq, stamp_ns=time.time_ns(), frame_id="odom", linear_mps=(vx_mps, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.0), source_seq=seq, scan_seq=seq, braking=False, reason="",
    )  # fmt: skip


def state(seq: int, name: SupervisorStateName) -> SupervisorState:
    return SupervisorState(
        seq=seq, stamp_ns=time.time_ns(), state=name, reason=name, since_ns=0, num_commands=0,
        num_proposals=0, num_rejected=0, num_stale=0, num_brakes=0,
    )  # fmt: skip


def json_lines(text: str) -> list[dict[str, object]]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


# --- keys ------------------------------------------------------------------------------------


def test_keys_resolve_from_short_relative_and_full_names(keys: Keys) -> None:
    assert resolve_key(keys, "scan") == keys.scan
    assert resolve_key(keys, "state") == keys.supervisor_state
    assert resolve_key(keys, "sensor/scan") == keys.scan
    assert resolve_key(keys, keys.cmd_vel) == keys.cmd_vel
    assert resolve_key(keys, "stats/*") == keys.stats_all


# --- list ------------------------------------------------------------------------------------


def test_list_sees_live_tokens_and_keys_with_counts(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    gone = bus.declare_liveliness(keys.liveliness("supervisor"))
    gone.close()  # a token that went away is not listed
    stats = ServiceStats(
        seq=0, stamp_ns=0, service="sensor_sim", messages_in=0, messages_out=0, rejected=0,
        faults=0, last_fault="", uptime_s=0.0, final=False,
    )  # fmt: skip
    with (
        bus.declare_liveliness(keys.liveliness("sensor_sim")),
        bus.publisher(keys.estop) as estop_pub,
        bus.publisher(keys.stats("sensor_sim")) as stats_pub,
    ):

        def publish(i: int) -> None:
            estop_pub.put(encode(EStop(seq=i, stamp_ns=0, engaged=False, source="t")))
            stats_pub.put(encode(stats))

        with Repeater(publish, period_s=0.02) as publisher:
            code = run_tool(["list", "--duration-s", "0.6", "--json", *flags(endpoint, keys)])
            sent = publisher.count
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["services"] == ["sensor_sim"]
    heard = out["keys"]
    assert set(heard) == {keys.estop, keys.stats("sensor_sim")}
    assert heard[keys.estop]["type"] == "EStop"
    assert heard[keys.stats("sensor_sim")]["type"] == "ServiceStats"
    # 0.6 s of a 50 Hz publisher that ran for longer (route set-up may lose the first few).
    assert 15 <= heard[keys.estop]["messages"] <= sent
    size = len(encode(EStop(seq=1, stamp_ns=0, engaged=False, source="t")))
    assert heard[keys.estop]["bytes"] >= 15 * (size - 2)


def test_list_prints_a_readable_table(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    with (
        bus.declare_liveliness(keys.liveliness("pvo_planner")),
        bus.publisher(keys.estop) as pub,
        Repeater(
            lambda i: pub.put(encode(EStop(seq=i, stamp_ns=0, engaged=False, source="t"))),
            period_s=0.05,
        ),
    ):
        assert run_tool(["list", "--duration-s", "0.5", *flags(endpoint, keys)]) == 0
    text = capsys.readouterr().out
    assert "services alive (1):" in text and "pvo_planner" in text
    row = next(line for line in text.splitlines() if "control/estop" in line)
    assert row.split()[:2] == ["control/estop", "EStop"]


def test_tools_say_when_nothing_is_reachable(
    keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    assert run_tool(["list", "--duration-s", "0.2", *flags(nowhere, keys)]) == 1
    err = capsys.readouterr().err
    assert "cannot join a Zenoh router at " + nowhere in err
    assert "without credentials" in err  # and it says what it joined as
    assert run_tool(["estop", "--timeout-s", "0.2", *flags(nowhere, keys)]) == 1
    assert "cannot join a Zenoh router at " + nowhere in capsys.readouterr().err


# --- echo ------------------------------------------------------------------------------------


def test_echo_decodes_n_messages_and_summarises_arrays(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    with (
        bus.publisher(keys.scan) as pub,
        Repeater(lambda i: pub.put(encode(scan(i))), period_s=0.02),
    ):
        code = run_tool(["echo", "scan", "--count", "3", "--json", *flags(endpoint, keys)])
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    records = [json.loads(line) for line in lines]
    seqs = [r["message"]["seq"] for r in records]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3
    for record in records:
        assert record["key"] == keys.scan and record["type"] == "LaserScan"
        ranges = record["message"]["ranges_m"]
        assert ranges == {"dtype": "float32", "shape": [360], "min": 0.5, "max": "inf"}
        assert record["message"]["intensities"]["shape"] == [0]
        assert len(lines[0]) < 1000  # summarised, never the 360 values


def test_echo_text_shows_one_block_per_message(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    with (
        bus.publisher(keys.scan) as pub,
        Repeater(lambda i: pub.put(encode(scan(i))), period_s=0.02),
    ):
        assert run_tool(["echo", keys.scan, "--count", "2", *flags(endpoint, keys)]) == 0
    text = capsys.readouterr().out
    assert text.count(f"--- {keys.scan}  LaserScan  seq ") == 2
    assert "ranges_m: float32[360]  min 0.5  max inf" in text


def test_echo_strips_and_checks_the_command_signature(
    router: tuple[ZenohBus, str], keys: Keys, tmp_path: Path
) -> None:
    bus, endpoint = router
    key_file = tmp_path / "command.key"
    sealer = CommandSealer(new_key_file(key_file), key_expr=keys.cmd_vel)
    other = CommandSealer(b"x" * 32, key_expr=keys.cmd_vel)
    payloads: list[Callable[[int], bytes]] = [
        lambda i: sealer.seal(encode(twist(i))),  # the supervisor's
        lambda i: other.seal(encode(twist(i))),  # signed with another key
        lambda i: MAGIC + sealer.epoch + b"\x01" * 32 + encode(twist(i)),  # a forged tag
        lambda i: b"not a command at all",  # garbage
    ]
    with ZenohBus(
        build_zenoh_config(ZenohOptions(mode="client", connect=(endpoint,), listen=()))
    ) as tool_bus:

        def collect(signer_for_echo: CommandSigner | None) -> list[EchoRecord]:
            records: list[EchoRecord] = []
            with bus.publisher(keys.cmd_vel) as pub, Repeater(
                lambda i: pub.put(payloads[i % 4](i)), period_s=0.01
            ):  # fmt: skip
                echo_messages(
                    tool_bus, keys, keys.cmd_vel, on_record=records.append, count=12,
                    duration_s=DEADLINE_S, signer=signer_for_echo,
                )  # fmt: skip
            return records

        checked = collect(CommandSigner(load_key(key_file)))
        unchecked = collect(None)
    assert len(checked) == 12
    verdicts = {r.message.seq % 4 if r.message else 3: r.signature for r in checked}
    assert verdicts[0] == "verified"
    assert verdicts[1].startswith("invalid") and verdicts[2].startswith("invalid")
    decoded = [r for r in checked if r.message is not None]
    assert all(isinstance(r.message, Twist) and r.message.linear_mps[0] == 0.3 for r in decoded)
    assert any(r.message is None and r.error for r in checked)  # the garbage, refused
    assert {r.signature for r in unchecked} == {"unchecked (no --command-key-file)"}
    assert any(r.message is not None and r.message.seq % 4 == 0 for r in unchecked)


def test_echo_refuses_a_key_without_a_message_type(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    _, endpoint = router
    assert run_tool(["echo", "no/such/key", "--count", "1", *flags(endpoint, keys)]) == 2
    assert "is not a data key" in capsys.readouterr().err


def test_bad_arguments_exit_2_and_help_explains_every_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for argv in (["hz", "scan", "--duration-s", "-1"], ["echo", "scan", "--count", "0"], ["hz"]):
        with pytest.raises(SystemExit) as exited:
            run_tool(argv)
        assert exited.value.code == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exited:
        run_tool(["estop", "--help"])
    assert exited.value.code == 0
    text = capsys.readouterr().out
    for option in ("--connect", "--mode", "--robot", "--prefix", "--source", "--timeout-s"):
        assert option in text


# --- hz --------------------------------------------------------------------------------------


def test_rate_stats_of_known_arrivals() -> None:
    ms = NS_PER_S // 1000
    stats = rate_stats([0, 100 * ms, 200 * ms, 400 * ms], [10, 10, 10, 10], window_s=0.5)
    assert stats.messages == 4
    assert stats.rate_hz == pytest.approx(3 / 0.4)
    assert stats.mean_period_s == pytest.approx(0.4 / 3)
    assert stats.min_period_s == pytest.approx(0.1)
    assert stats.max_period_s == pytest.approx(0.2)
    assert stats.jitter_s == pytest.approx(np.std([0.1, 0.1, 0.2]))
    assert stats.bytes_per_s == pytest.approx(80.0)
    assert rate_stats([5], [7], window_s=1.0).rate_hz is None


def test_hz_measures_a_known_rate(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    rate_hz = 40.0
    payload = encode(EStop(seq=0, stamp_ns=0, engaged=False, source="hz"))
    with (
        bus.publisher(keys.estop) as pub,
        Repeater(lambda _: pub.put(payload), period_s=1 / rate_hz),
    ):
        code = run_tool(["hz", "estop", "--duration-s", "1.5", "--json", *flags(endpoint, keys)])
    assert code == 0
    captured = capsys.readouterr()
    stats = json.loads(captured.out)["keys"][keys.estop]
    assert stats["rate_hz"] == pytest.approx(rate_hz, rel=0.1)
    assert stats["mean_period_s"] == pytest.approx(1 / rate_hz, rel=0.1)
    assert stats["min_period_s"] <= stats["mean_period_s"] <= stats["max_period_s"]
    assert 0.0 <= stats["jitter_s"] < 0.5 / rate_hz
    assert stats["bytes_per_s"] == pytest.approx(rate_hz * len(payload), rel=0.15)
    assert "[  1.0 s] control/estop: " in captured.err  # the progress line, on stderr with --json


def test_hz_prints_a_table(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    with (
        bus.publisher(keys.scan) as pub,
        Repeater(lambda i: pub.put(encode(scan(i))), period_s=0.05),
    ):
        assert run_tool(["hz", "sensor/*", "--duration-s", "1.1", *flags(endpoint, keys)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("[  1.0 s] sensor/scan: ")
    header = next(line for line in lines if "rate_hz" in line).split()
    assert header == [
        "key", "messages", "rate_hz", "mean_ms", "min_ms", "max_ms", "jitter_ms", "bytes"
    ]  # fmt: skip
    row = lines[-1].split()
    assert row[0] == "sensor/scan" and 18.0 <= float(row[2]) <= 22.0


# --- estop / release ---------------------------------------------------------------------------


class FakeSupervisor:
    """Hears e-stops; reports ``running`` every 50 ms until the ``answer_after``-th
    e-stop message asking for ``engaged``, then reports ``answer`` instead."""

    def __init__(
        self, bus: Bus, keys: Keys, *, engaged: bool, answer: SupervisorStateName, answer_after: int
    ) -> None:
        self.heard: list[EStop] = []
        self._engaged = engaged
        self._answer = answer
        self._answer_after = answer_after
        self._bus = bus
        self._keys = keys

    def on_estop(self, sample: Sample) -> None:
        self.heard.append(decode(EStop, sample.payload))

    def current(self) -> SupervisorStateName:
        asked = [m for m in self.heard if m.engaged == self._engaged]
        return self._answer if len(asked) >= self._answer_after else "running"

    def __enter__(self) -> FakeSupervisor:
        self._sub = self._bus.subscribe(self._keys.estop, self.on_estop)
        self._pub = self._bus.publisher(self._keys.supervisor_state)
        self._repeater = Repeater(
            lambda i: self._pub.put(encode(state(i, self.current()))), period_s=0.05
        ).__enter__()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._repeater.__exit__()
        self._pub.close()
        self._sub.close()


def test_estop_repeats_until_the_supervisor_state_confirms(
    router: tuple[ZenohBus, str], keys: Keys
) -> None:
    bus, endpoint = router
    client = ZenohOptions(mode="client", connect=(endpoint,), listen=())
    with ZenohBus(build_zenoh_config(client)) as tool_bus:
        with FakeSupervisor(bus, keys, engaged=True, answer="estop", answer_after=3) as fake:
            outcome = send_estop(tool_bus, keys, engaged=True, source="test", timeout_s=DEADLINE_S)
        assert outcome.confirmed and outcome.state == "estop"
        assert outcome.sent >= 3  # "running" before the third e-stop did not confirm it
        assert outcome.elapsed_s >= 2 * 0.2 - 0.05  # repeated every 0.2 s, not flooded
        assert all(m.engaged and m.source == "test" for m in fake.heard)
        assert [m.seq for m in fake.heard] == list(range(len(fake.heard)))

        with FakeSupervisor(bus, keys, engaged=False, answer="estop", answer_after=10**9) as fake:
            # The supervisor keeps saying "running": a release is confirmed at once.
            released = send_estop(tool_bus, keys, engaged=False, source="t", timeout_s=DEADLINE_S)
        assert released.confirmed and released.state == "running"
        assert released.sent <= 2


def test_estop_without_confirmation_exits_1_after_the_timeout(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    heard: list[EStop] = []
    with bus.subscribe(keys.estop, lambda s: heard.append(decode(EStop, s.payload))):
        started = time.monotonic()
        code = run_tool(["estop", "--timeout-s", "0.7", "--source", "me", *flags(endpoint, keys)])
        elapsed = time.monotonic() - started
        assert wait_until(lambda: len(heard) >= 3)
    assert code == 1
    # Not before its timeout (an upper bound would race a loaded machine: that it ended
    # at all, unconfirmed, is what the exit code says).
    assert elapsed >= 0.7
    assert 3 <= len(heard) <= 5 and all(m.engaged and m.source == "me" for m in heard)
    err = capsys.readouterr().err
    assert "NOT confirmed" in err and "no supervisor state heard" in err
