"""The network-impairing TCP relay of the system tests (``tests/system/relay.py``), on loopback.

No root, no namespaces: an echo server on 127.0.0.1, the relay in front of
it, a client through the relay. Timing checks have lower bounds from the
settings and upper bounds with a generous slack for a loaded machine.
"""

from __future__ import annotations

import importlib.util
import json
import socket
import socketserver
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import pytest

RELAY_PATH = Path(__file__).resolve().parents[1] / "system" / "relay.py"
SLACK_S = 0.5  # scheduling on a loaded two-core machine
IO_TIMEOUT_S = 5.0


def _load_relay() -> ModuleType:
    # tests/ is not a package (each test folder is imported on its own), so the relay, which
    # lives beside the system tests that run it as a script, is loaded from its path.
    spec = importlib.util.spec_from_file_location("network_relay", RELAY_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


relay_module = _load_relay()
Impairment = relay_module.Impairment
DelayDraws = relay_module.DelayDraws
RelayThread = relay_module.RelayThread


class _Echo(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        while data := self.request.recv(65536):
            self.request.sendall(data)


@contextmanager
def echo_server() -> Iterator[int]:
    server = socketserver.ThreadingTCPServer(("127.0.0.1", 0), _Echo)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield server.server_address[1]
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=IO_TIMEOUT_S)


@contextmanager
def relayed(impairment: object, *, seed: int = 1) -> Iterator[tuple[RelayThread, socket.socket]]:
    """An echo server behind a relay, and a client connected through it."""
    with (
        echo_server() as port,
        RelayThread(
            listen=("127.0.0.1", 0), target=("127.0.0.1", port), seed=seed, impairment=impairment
        ) as relay,
        socket.create_connection(("127.0.0.1", relay.port), timeout=IO_TIMEOUT_S) as client,
    ):
        yield relay, client


def recv_exactly(sock: socket.socket, n: int) -> bytes:
    chunks = []
    while n > 0:
        chunk = sock.recv(n)
        assert chunk, "connection closed early"
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def round_trip_s(client: socket.socket, payload: bytes = b"ping") -> float:
    started = time.monotonic()
    client.sendall(payload)
    assert recv_exactly(client, len(payload)) == payload
    return time.monotonic() - started


# --- the draws -----------------------------------------------------------------------------


def test_draws_are_repeatable_for_a_seed_and_within_the_jitter() -> None:
    impairment = Impairment(delay_s=0.03, jitter_s=0.01)
    first, second = DelayDraws(7), DelayDraws(7)
    a = [first.delay_s(impairment) for _ in range(500)]
    b = [second.delay_s(impairment) for _ in range(500)]
    c = [DelayDraws(8).delay_s(impairment) for _ in range(500)]
    assert a == b
    assert a != c
    assert all(0.02 <= d <= 0.04 for d in a)
    assert max(a) - min(a) > 0.015  # it does spread over the jitter


def test_jitter_never_makes_a_negative_delay() -> None:
    draws = DelayDraws(3)
    delays = [draws.delay_s(Impairment(delay_s=0.005, jitter_s=0.05)) for _ in range(500)]
    assert min(delays) == 0.0
    assert max(delays) <= 0.055


def test_a_lost_chunk_waits_for_its_retransmission() -> None:
    draws = DelayDraws(5)
    impairment = Impairment(delay_s=0.01, loss=0.25, retransmit_s=0.2)
    delays = [draws.delay_s(impairment) for _ in range(2000)]
    lost = [d for d in delays if d > 0.1]
    assert draws.lost == len(lost)
    assert all(d == pytest.approx(0.21) for d in lost)
    assert 0.2 < len(lost) / len(delays) < 0.3


def test_settings_from_a_control_line() -> None:
    base = Impairment(delay_s=0.03)
    changed = Impairment.from_json({"jitter_ms": 10, "stalled": True}, base=base)
    assert changed == Impairment(delay_s=0.03, jitter_s=0.01, stalled=True)
    assert Impairment.from_json(changed.to_json(), base=Impairment()) == changed
    with pytest.raises(ValueError, match="unknown settings"):
        Impairment.from_json({"delay": 1}, base=base)
    with pytest.raises(ValueError, match="must be a number"):
        Impairment.from_json({"delay_ms": "30"}, base=base)
    with pytest.raises(ValueError, match="delay_s must be in"):
        Impairment.from_json({"delay_ms": -1}, base=base)
    with pytest.raises(ValueError, match="loss must be in"):
        Impairment(loss=1.5)


# --- over sockets --------------------------------------------------------------------------


def test_each_direction_is_delayed() -> None:
    delay_s = 0.1
    with relayed(Impairment(delay_s=delay_s)) as (relay, client):
        rtt_s = round_trip_s(client)
        stats = relay.stats()
    assert 2 * delay_s <= rtt_s <= 2 * delay_s + SLACK_S
    assert stats.connections == 1
    assert stats.bytes_up == stats.bytes_down == 4
    assert stats.max_hold_s >= delay_s


def test_the_delay_changes_while_connected() -> None:
    with relayed(Impairment()) as (relay, client):
        fast_s = round_trip_s(client)
        relay.set(Impairment(delay_s=0.15))
        slow_s = round_trip_s(client)
        relay.set(Impairment())
        again_s = round_trip_s(client)
    assert fast_s < 0.1 + SLACK_S
    assert 0.3 <= slow_s <= 0.3 + SLACK_S
    assert again_s < 0.1 + SLACK_S


def test_each_direction_has_its_own_settings() -> None:
    with relayed(Impairment()) as (relay, client):
        relay.set(Impairment(delay_s=0.2), direction="down")
        down_only_s = round_trip_s(client)
        relay.set(Impairment(delay_s=0.1), direction="up")
        both_s = round_trip_s(client)
        assert relay.relay.impairment("up") == Impairment(delay_s=0.1)
    assert 0.2 <= down_only_s <= 0.2 + SLACK_S
    assert 0.3 <= both_s <= 0.3 + SLACK_S


def test_jitter_never_reorders_the_stream() -> None:
    messages = [f"{i:05d};".encode() for i in range(300)]
    expected = b"".join(messages)
    with relayed(Impairment(delay_s=0.01, jitter_s=0.01)) as (_, client):
        for message in messages:
            client.sendall(message)
        received = recv_exactly(client, len(expected))
    assert received == expected


def test_a_stall_holds_everything_then_delivers_it_in_a_burst() -> None:
    with relayed(Impairment()) as (relay, client):
        assert round_trip_s(client) < SLACK_S
        relay.set(Impairment(stalled=True))
        client.sendall(b"held")
        client.settimeout(0.3)
        with pytest.raises(TimeoutError):
            client.recv(4)  # bounded: 0.3 s of silence is what a stall means
        client.settimeout(IO_TIMEOUT_S)
        released = time.monotonic()
        relay.set(Impairment())
        assert recv_exactly(client, 4) == b"held"
        assert time.monotonic() - released < SLACK_S
        # Read by the relay at most a little after it was sent, held until released.
        assert relay.stats().max_hold_s >= 0.2


def test_reset_closes_the_relayed_connection() -> None:
    with relayed(Impairment()) as (relay, client):
        assert round_trip_s(client) < SLACK_S
        assert relay.reset_connections() == 1
        client.settimeout(IO_TIMEOUT_S)
        try:
            end = client.recv(1)
        except ConnectionResetError:
            end = b""
        assert end == b""


def test_a_refused_target_closes_the_accepted_connection() -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        closed_port = probe.getsockname()[1]  # bound, never listening: refused
        with (
            RelayThread(
                listen=("127.0.0.1", 0), target=("127.0.0.1", closed_port), seed=0
            ) as relay,
            socket.create_connection(("127.0.0.1", relay.port), timeout=IO_TIMEOUT_S) as client,
        ):
            assert client.recv(1) == b""
            deadline = time.monotonic() + IO_TIMEOUT_S
            while relay.stats().refused == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert relay.stats().refused == 1


def test_the_script_is_driven_by_json_lines_and_exits_when_stdin_closes() -> None:
    with echo_server() as port:
        script = subprocess.Popen(
            [
                sys.executable, str(RELAY_PATH), "--listen", "127.0.0.1:0",
                "--target", f"127.0.0.1:{port}", "--seed", "3", "--delay-ms", "50",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            assert script.stdin is not None and script.stdout is not None
            ready = json.loads(script.stdout.readline())
            assert ready["kind"] == "ready"
            assert ready["up"]["delay_ms"] == ready["down"]["delay_ms"] == 50.0
            with socket.create_connection(
                ("127.0.0.1", ready["port"]), timeout=IO_TIMEOUT_S
            ) as client:
                assert 0.1 <= round_trip_s(client) <= 0.1 + SLACK_S
                script.stdin.write(json.dumps({"delay_ms": 0, "jitter_ms": 5}) + "\n")
                script.stdin.flush()
                changed = json.loads(script.stdout.readline())
                assert changed["kind"] == "set"
                assert changed["up"] == changed["down"]
                assert changed["up"]["delay_ms"] == 0.0 and changed["up"]["jitter_ms"] == 5.0
                script.stdin.write(json.dumps({"direction": "down", "delay_ms": 100}) + "\n")
                script.stdin.flush()
                changed = json.loads(script.stdout.readline())
                assert changed["up"]["delay_ms"] == 0.0 and changed["down"]["delay_ms"] == 100.0
                assert changed["down"]["jitter_ms"] == 5.0  # the rest of that direction's kept
                assert 0.1 <= round_trip_s(client) <= 0.1 + SLACK_S
                script.stdin.write('{"delay": 1}\n')
                script.stdin.flush()
                assert json.loads(script.stdout.readline())["kind"] == "error"
                script.stdin.write('{"stats": true}\n')
                script.stdin.flush()
                stats = json.loads(script.stdout.readline())
                assert stats["kind"] == "stats" and stats["connections"] == 1
            script.stdin.close()
            assert script.wait(timeout=IO_TIMEOUT_S) == 0
        finally:
            if script.poll() is None:
                script.kill()
                script.wait()
