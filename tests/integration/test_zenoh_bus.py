"""ZenohBus over real sessions on loopback: delivery, keep-the-latest, liveliness; configs."""

from __future__ import annotations

import argparse
import itertools
import json
import queue
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from shared.bus import Bus, BusError, Publisher, Subscriber, ZenohBus
from shared.geometry import GridGeometry
from shared.keys import Keys
from shared.messages import PDF_CODE_PEAK, EStop, GridMsg, Proposal, decode, encode
from shared.zenoh_config import (
    ZENOH_CONFIG_DIR,
    ZenohOptions,
    add_zenoh_arguments,
    build_zenoh_config,
    zenoh_options_from_args,
)

from .conftest import DEADLINE_S, Sessions, free_port, wait_until

pytestmark = pytest.mark.integration


def _proposal(seq: int) -> Proposal:
    return Proposal(
        seq=seq, stamp_ns=1000 + seq, velocity_mps=(0.2, -0.1), braking=False, t_coll_s=0.5,
        p_collision=0.02, num_safe=5, num_candidates=25, compute_ms=4.5, grid_seq=seq,
        scan_seq=seq, scan_stamp_ns=990 + seq,
    )  # fmt: skip


def _grid_128x128x81() -> GridMsg:
    rng = np.random.default_rng(0)
    geometry = GridGeometry(
        size_cells=(128, 128), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=4
    )
    code = rng.integers(0, 256, size=(81, 128, 128), dtype=np.uint8)
    code[40] = PDF_CODE_PEAK
    return GridMsg(
        seq=7, stamp_ns=10**9, geometry=geometry, origin_cell=(3, -9),
        robot_position_m=(0.3, -0.9), robot_yaw_rad=0.2, robot_velocity_mps=(0.4, 0.0),
        scan_seq=6, scan_stamp_ns=10**9 - 1,  num_objects=2,
        occupancy=rng.uniform(0.0, 1.0, size=(128, 128)).astype(np.float32),
        velocity_pdf_code=code,
        labels=rng.integers(-1, 4, size=(128, 128)).astype(np.int16),
    )  # fmt: skip


Listener = Subscriber | queue.Queue[bytes]  # a mailbox, or the queue a callback fills


def _next_payload(listener: Listener, timeout_s: float) -> bytes | None:
    timeout_s = max(0.0, timeout_s)
    if isinstance(listener, queue.Queue):
        try:
            return listener.get(timeout=timeout_s)
        except queue.Empty:
            return None
    sample = listener.recv(timeout_s)
    return None if sample is None else sample.payload


def _connect(pub: Publisher, *listeners: Listener) -> None:
    """Put numbered warm-ups until every listener has heard the latest one put, taking
    what they heard: the route exists, and nothing put before is still in flight (one
    link delivers in order, or drops)."""
    numbers = itertools.count()

    def all_heard_latest() -> bool:
        latest = encode(EStop(seq=next(numbers), stamp_ns=0, engaged=False, source="warm-up"))
        pub.put(latest)
        deadline = time.monotonic() + 0.05
        for listener in listeners:
            while (payload := _next_payload(listener, deadline - time.monotonic())) != latest:
                if payload is None:
                    return False  # not yet: put the next one
        return True

    assert wait_until(all_heard_latest), "no route between the sessions"


def test_pub_sub_delivers_across_sessions(peer_pair: tuple[ZenohBus, ZenohBus], keys: Keys) -> None:
    a, b = peer_pair
    bus: Bus = b  # ZenohBus is a Bus
    with a.publisher(keys.proposal) as pub, bus.subscriber(keys.proposal) as sub:
        callback_seen: queue.Queue[bytes] = queue.Queue()
        with b.subscribe(keys.all, lambda s: callback_seen.put(s.payload)):
            _connect(pub, sub, callback_seen)
            sent = [_proposal(seq) for seq in range(1, 6)]
            for msg in sent:
                pub.put(encode(msg))
            got = []
            for _ in sent:
                sample = sub.recv(DEADLINE_S)
                assert sample is not None and sample.key == keys.proposal
                got.append(decode(Proposal, sample.payload))
            assert got == sent
            assert decode(Proposal, callback_seen.get(timeout=DEADLINE_S)).seq >= 1


def test_latest_only_keeps_only_the_newest_under_a_burst(
    peer_pair: tuple[ZenohBus, ZenohBus], keys: Keys
) -> None:
    a, b = peer_pair
    burst = 500
    with (
        a.publisher(keys.grid) as pub,
        # The burst's last, put after it on the same link: it waits for room, never dropped.
        a.publisher(keys.grid, block_when_congested=True) as closer,
        b.subscriber(keys.grid, latest_only=True) as latest,
        b.subscriber(keys.grid, capacity=burst + 10) as witness,
    ):
        _connect(pub, latest, witness)  # no warm-up left in flight to count
        base_received = latest.num_received
        for seq in range(1, burst):
            pub.put(encode(_proposal(seq)))
        closer.put(encode(_proposal(burst)))
        # The burst has landed (what was not dropped) once the witness hears its last.
        seen: list[int] = []

        def landed() -> bool:
            while (sample := witness.recv(0.01)) is not None:
                seen.append(decode(Proposal, sample.payload).seq)
                if seen[-1] == burst:
                    return True
            return False

        assert wait_until(landed), f"the burst's last never came: {len(seen)} heard"
        # Each sample goes to the session's subscribers one after the other.
        assert wait_until(lambda: latest.num_received - base_received >= len(seen))
        newest = latest.latest()
        assert newest is not None
        # Both subscribers heard the same samples; the single slot kept the last.
        assert decode(Proposal, newest.payload).seq == max(seen)
        assert latest.latest() is None
        received = latest.num_received - base_received
        assert received == len(seen) > 1
        assert latest.num_dropped >= received - 1


def test_liveliness_token_seen_with_history_and_lost_on_close(
    sessions: Sessions, keys: Keys
) -> None:
    port = free_port()
    watcher = sessions.open(listen=(f"tcp/127.0.0.1:{port}",))
    service = sessions.open(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",))
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    planner, estimator = keys.liveliness("pvo_planner"), keys.liveliness("bof_estimator")

    service.declare_liveliness(planner)  # alive before anyone watches

    # The token reaches the watcher's session asynchronously; until it does,
    # history has nothing to report, so watch again until it shows.
    def history_shows_token() -> bool:
        seen: queue.Queue[tuple[str, bool]] = queue.Queue()
        with watcher.watch_liveliness(keys.liveliness_all, lambda k, a: seen.put((k, a))):
            try:
                return seen.get(timeout=0.1) == (planner, True)
            except queue.Empty:
                return False

    assert wait_until(history_shows_token)

    watcher.watch_liveliness(keys.liveliness_all, lambda k, a: events.put((k, a)))
    assert events.get(timeout=DEADLINE_S) == (planner, True)
    service.declare_liveliness(estimator)
    assert events.get(timeout=DEADLINE_S) == (estimator, True)

    service.close()  # both tokens die with the session
    lost = {events.get(timeout=DEADLINE_S), events.get(timeout=DEADLINE_S)}
    assert lost == {(planner, False), (estimator, False)}


def test_a_publisher_is_matched_once_the_other_session_subscribes(
    peer_pair: tuple[ZenohBus, ZenohBus], keys: Keys
) -> None:
    a, b = peer_pair
    with a.publisher(keys.proposal) as pub:
        assert not pub.matched()
        with b.subscribe(keys.proposal, lambda _sample: None):
            assert wait_until(pub.matched, timeout_s=DEADLINE_S), "never matched"
        assert wait_until(lambda: not pub.matched(), timeout_s=DEADLINE_S), "still matched"
    assert not pub.matched()  # closed


def test_a_publisher_closed_while_another_thread_puts_refuses_cleanly(
    peer_pair: tuple[ZenohBus, ZenohBus], keys: Keys
) -> None:
    """A relay's callback may be putting when its owner closes the publisher: the put
    either goes out or raises BusError, and close undeclares (never zenoh's "Already
    borrowed" from the Rust object held by the other thread's put)."""
    a, b = peer_pair
    payload = bytes(256 * 1024)  # several batches: each put holds the publisher a while

    def keep_putting(pub: Publisher, started: threading.Event, errors: list[Exception]) -> None:
        started.set()
        while True:
            try:
                pub.put(payload)
            except BusError:
                return  # closed: what a put after close must say
            except Exception as exc:  # the failure to report
                errors.append(exc)
                return

    with b.subscriber(keys.grid, capacity=64):
        for _ in range(20):
            pub = a.publisher(keys.grid)
            errors: list[Exception] = []
            started = threading.Event()
            putter = threading.Thread(target=keep_putting, args=(pub, started, errors))
            putter.start()
            assert started.wait(DEADLINE_S)
            pub.close()
            putter.join(timeout=DEADLINE_S)
            assert not putter.is_alive() and errors == []
            assert pub.closed and not pub.matched()


def test_grid_sized_payload_crosses(peer_pair: tuple[ZenohBus, ZenohBus], keys: Keys) -> None:
    a, b = peer_pair
    grid = _grid_128x128x81()
    payload = encode(grid)
    assert len(payload) > 1 << 20  # several Zenoh batches: fragmentation is exercised
    with (
        a.publisher(keys.grid, block_when_congested=True) as pub,
        b.subscriber(keys.grid, latest_only=True) as sub,
    ):
        _connect(pub, sub)
        pub.put(payload)
        sample = sub.recv(DEADLINE_S)
        assert sample is not None
        assert decode(GridMsg, sample.payload) == grid


def test_peers_meet_through_a_router_with_multicast_off(sessions: Sessions, keys: Keys) -> None:
    """The deployed topology: a router on a fixed port, peers connect to it."""
    port = free_port()
    router = sessions.open(mode="router", listen=(f"tcp/127.0.0.1:{port}",))
    endpoint = (f"tcp/127.0.0.1:{port}",)
    sensor = sessions.open(listen=("tcp/127.0.0.1:0",), connect=endpoint)
    planner = sessions.open(listen=("tcp/127.0.0.1:0",), connect=endpoint)
    assert router is not None
    with sensor.publisher(keys.scan) as pub, planner.subscriber(keys.scan) as sub:
        _connect(pub, sub)
        pub.put(b"scan")
        sample = sub.recv(DEADLINE_S)
        assert sample is not None and sample.payload == b"scan"


def test_client_without_a_router_fails_at_once() -> None:
    config = build_zenoh_config(
        ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",))
    )
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(config).close()


def test_closed_session_refuses_use(sessions: Sessions, keys: Keys) -> None:
    bus = sessions.open(listen=("tcp/127.0.0.1:0",))
    pub = bus.publisher(keys.estop)
    waiting = bus.subscriber(keys.estop)
    got: list[object] = []
    reader = threading.Thread(target=lambda: got.append(waiting.recv(30.0)))
    reader.start()
    bus.close()
    reader.join(timeout=DEADLINE_S)
    assert not reader.is_alive() and got == [None]  # close woke the reader
    with pytest.raises(BusError, match="closed"):
        pub.put(b"x")
    with pytest.raises(BusError, match="closed"):
        bus.publisher(keys.estop)


# --- configuration: deploy files plus CLI overrides ------------------------------------------


def _parse(argv: list[str]) -> ZenohOptions:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return zenoh_options_from_args(parser.parse_args(argv))


def test_cli_flags_override_the_deploy_file() -> None:
    options = _parse(
        ["--mode", "client", "--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2"]
    )
    assert options.resolved_config_file == ZENOH_CONFIG_DIR / "client.json5"
    config = build_zenoh_config(options)
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == [
        "tcp/127.0.0.1:1",
        "tcp/127.0.0.1:2",
    ]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_deploy_files_keep_multicast_off_and_a_short_lease(mode: str) -> None:
    config = build_zenoh_config(_parse(["--mode", mode]))
    assert json.loads(config.get_json("mode")) == mode
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 3000
    if mode == "peer":
        assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
        assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    if mode == "router":
        assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


def test_no_flags_means_the_peer_file_as_written() -> None:
    options = _parse([])
    assert options.mode is None and options.connect is None and options.listen is None
    config = build_zenoh_config(options)
    assert json.loads(config.get_json("mode")) == "peer"


def test_multicast_is_forced_off_unless_asked_for(tmp_path: Path) -> None:
    loud = tmp_path / "loud.json5"
    loud.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    off = build_zenoh_config(_parse(["--zenoh-config", str(loud)]))
    assert json.loads(off.get_json("scouting/multicast/enabled")) is False
    on = build_zenoh_config(_parse(["--zenoh-config", str(loud), "--multicast-scouting"]))
    assert json.loads(on.get_json("scouting/multicast/enabled")) is True


def test_bad_configuration_is_refused_with_the_file_or_flag(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        build_zenoh_config(ZenohOptions(config_file=tmp_path / "missing.json5"))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError, match=r"broken\.json5"):
        build_zenoh_config(ZenohOptions(config_file=broken))
    with pytest.raises(ValueError, match="--connect"):
        ZenohOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="--listen"):
        ZenohOptions(listen=("tcp/ 127.0.0.1:0",))
    with pytest.raises(ValueError, match="mode"):
        ZenohOptions(mode="broker")
    with pytest.raises(SystemExit):
        _parse(["--mode", "broker"])
