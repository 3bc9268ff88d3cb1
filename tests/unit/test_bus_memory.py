"""InMemoryBus: pub/sub, keep-the-latest, liveliness; the behaviour ZenohBus shares."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from shared.bus import Bus, BusError, InMemoryBus, MemoryNetwork, Sample
from shared.keys import Keys
from shared.messages import EStop, decode, encode

KEYS = Keys()


def _estop(seq: int) -> bytes:
    return encode(EStop(seq=seq, stamp_ns=seq, engaged=False, source="test"))


def _seq(sample: Sample | None) -> int:
    assert sample is not None
    return decode(EStop, sample.payload).seq


def test_is_a_bus() -> None:
    bus: Bus = InMemoryBus()
    bus.close()


def test_pub_sub_between_buses_on_one_network() -> None:
    net = MemoryNetwork()
    with InMemoryBus(net) as a, InMemoryBus(net) as b, InMemoryBus() as elsewhere:
        sub = b.subscriber(KEYS.estop)
        far = elsewhere.subscriber(KEYS.estop)
        with a.publisher(KEYS.estop) as pub:
            pub.put(_estop(1))
            pub.put(_estop(2))
        first, second = sub.recv(0.0), sub.recv(0.0)
        assert first is not None and first.key == KEYS.estop
        assert [_seq(first), _seq(second)] == [1, 2]
        assert sub.recv(0.0) is None
        assert far.latest() is None  # another network hears nothing


def test_wildcard_subscriptions_match_like_zenoh() -> None:
    with InMemoryBus() as bus:
        everything = bus.subscriber(KEYS.all)
        sensors = bus.subscriber(f"{KEYS.root}/sensor/*")
        other_robot = bus.subscriber(Keys(robot="r1").all)
        for key in (KEYS.scan, KEYS.odometry, KEYS.cmd_vel):
            bus.publisher(key).put(b"x")
        assert everything.num_received == 3
        assert sensors.num_received == 2
        assert other_robot.num_received == 0
        assert [everything.recv(0.0).key for _ in range(3)] == [  # type: ignore[union-attr]
            KEYS.scan,
            KEYS.odometry,
            KEYS.cmd_vel,
        ]


def test_own_publications_reach_own_subscribers() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.proposal)
        bus.publisher(KEYS.proposal).put(b"me")
        got = sub.latest()
        assert got is not None and got.payload == b"me"


def test_latest_only_keeps_the_newest() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.grid, latest_only=True)
        pub = bus.publisher(KEYS.grid)
        for seq in range(10):
            pub.put(_estop(seq))
        assert _seq(sub.latest()) == 9
        assert sub.latest() is None
        assert sub.num_received == 10
        assert sub.num_dropped == 9
        pub.put(_estop(10))
        assert _seq(sub.recv(0.0)) == 10


def test_fifo_mailbox_drops_oldest_when_full_and_latest_skips() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.estop, capacity=3)
        pub = bus.publisher(KEYS.estop)
        for seq in range(5):
            pub.put(_estop(seq))
        assert [_seq(sub.recv(0.0)) for _ in range(3)] == [2, 3, 4]
        assert sub.num_dropped == 2
        for seq in range(5, 8):
            pub.put(_estop(seq))
        assert _seq(sub.latest()) == 7
        assert sub.num_dropped == 4
        assert sub.recv(0.0) is None


def test_recv_waits_for_a_sample_from_another_thread() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.estop)
        pub = bus.publisher(KEYS.estop)
        timer = threading.Timer(0.05, lambda: pub.put(_estop(3)))
        timer.start()
        try:
            assert _seq(sub.recv(5.0)) == 3
        finally:
            timer.cancel()


def test_recv_times_out_and_close_wakes_a_waiting_reader() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.estop)
        start = time.monotonic()
        assert sub.recv(0.02) is None
        assert time.monotonic() - start >= 0.015
        got: list[Sample | None] = []
        reader = threading.Thread(target=lambda: got.append(sub.recv(30.0)))
        reader.start()
        time.sleep(0.02)
        sub.close()
        reader.join(timeout=5.0)
        assert not reader.is_alive() and got == [None]
        with pytest.raises(ValueError, match="timeout_s"):
            sub.recv(-1.0)


def test_closed_subscriber_hears_nothing_more() -> None:
    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.estop)
        pub = bus.publisher(KEYS.estop)
        sub.close()
        sub.close()  # idempotent
        pub.put(_estop(1))
        assert sub.num_received == 0


def test_callback_subscription_stops_when_closed() -> None:
    with InMemoryBus() as bus:
        got: list[str] = []
        with bus.subscribe(f"{KEYS.root}/**", lambda s: got.append(s.key)):
            bus.publisher(KEYS.scan).put(b"1")
        bus.publisher(KEYS.scan).put(b"2")  # after the subscription closed
        assert got == [KEYS.scan]


def test_faulty_callback_is_logged_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    def broken(sample: Sample) -> None:
        raise RuntimeError("boom")

    with InMemoryBus() as bus:
        sub = bus.subscriber(KEYS.scan)
        bus.subscribe(KEYS.scan, broken)
        with caplog.at_level(logging.ERROR, logger="shared.bus"):
            bus.publisher(KEYS.scan).put(b"x")
        assert "callback for" in caplog.text and "boom" in caplog.text
        assert sub.num_received == 1  # the other subscriber still got it


def test_liveliness_up_and_down_with_history() -> None:
    net = MemoryNetwork()
    events: list[tuple[str, bool]] = []
    with InMemoryBus(net) as service, InMemoryBus(net) as watcher:
        early = service.declare_liveliness(KEYS.liveliness("bof_estimator"))
        watcher.watch_liveliness(KEYS.liveliness_all, lambda k, a: events.append((k, a)))
        assert events == [(KEYS.liveliness("bof_estimator"), True)]  # history
        with service.declare_liveliness(KEYS.liveliness("pvo_planner")):
            assert events[-1] == (KEYS.liveliness("pvo_planner"), True)
        assert events[-1] == (KEYS.liveliness("pvo_planner"), False)
        early.close()
        assert events[-1] == (KEYS.liveliness("bof_estimator"), False)
        assert net.alive_keys() == []


def test_watch_without_history_sees_only_changes() -> None:
    with InMemoryBus() as bus:
        bus.declare_liveliness(KEYS.liveliness("sensor_sim"))
        events: list[tuple[str, bool]] = []
        bus.watch_liveliness(KEYS.liveliness_all, lambda k, a: events.append((k, a)), history=False)
        assert events == []
        bus.declare_liveliness(KEYS.liveliness("supervisor"))
        assert events == [(KEYS.liveliness("supervisor"), True)]


def test_dropped_token_simulates_a_death() -> None:
    net = MemoryNetwork()
    events: list[tuple[str, bool]] = []
    key = KEYS.liveliness("pvo_planner")
    with InMemoryBus(net) as service, InMemoryBus(net) as watcher:
        token = service.declare_liveliness(key)
        watcher.watch_liveliness(KEYS.liveliness_all, lambda k, a: events.append((k, a)))
        assert net.drop_liveliness(key) == 1
        assert events == [(key, True), (key, False)]
        token.close()  # the dead token's owner closing later changes nothing
        assert events == [(key, True), (key, False)]
        assert net.drop_liveliness(key) == 0


def test_closing_a_bus_drops_its_tokens_and_subscriptions() -> None:
    net = MemoryNetwork()
    events: list[tuple[str, bool]] = []
    key = KEYS.liveliness("sensor_sim")
    with InMemoryBus(net) as watcher:
        watcher.watch_liveliness(KEYS.liveliness_all, lambda k, a: events.append((k, a)))
        service = InMemoryBus(net)
        service.declare_liveliness(key)
        sub = service.subscriber(KEYS.scan)
        service.close()
        assert events == [(key, True), (key, False)]
        watcher.publisher(KEYS.scan).put(b"x")
        assert sub.num_received == 0


def test_a_key_stays_alive_while_any_token_on_it_does() -> None:
    net = MemoryNetwork()
    events: list[tuple[str, bool]] = []
    key = KEYS.liveliness("supervisor")
    with InMemoryBus(net) as a, InMemoryBus(net) as b, InMemoryBus(net) as watcher:
        watcher.watch_liveliness(key, lambda k, alive: events.append((k, alive)))
        first = a.declare_liveliness(key)
        second = b.declare_liveliness(key)
        first.close()
        assert events == [(key, True)]
        second.close()
        assert events == [(key, True), (key, False)]


def test_closed_bus_and_publisher_refuse_use() -> None:
    bus = InMemoryBus()
    pub = bus.publisher(KEYS.scan)
    pub.close()
    with pytest.raises(BusError, match="closed"):
        pub.put(b"x")
    other = bus.publisher(KEYS.scan)
    bus.close()
    bus.close()  # idempotent
    with pytest.raises(BusError, match="closed"):
        other.put(b"x")
    with pytest.raises(BusError, match="closed"):
        bus.subscriber(KEYS.scan)
    with pytest.raises(BusError, match="closed"):
        bus.declare_liveliness(KEYS.liveliness("x"))


def test_malformed_keys_are_value_errors() -> None:
    with InMemoryBus() as bus:
        with pytest.raises(ValueError, match="wildcard"):
            bus.publisher(KEYS.all)
        with pytest.raises(ValueError, match="wildcard"):
            bus.declare_liveliness(KEYS.liveliness_all)
        with pytest.raises(ValueError, match="empty chunk"):
            bus.subscriber("a//b")
        with pytest.raises(ValueError, match="capacity"):
            bus.subscriber(KEYS.scan, capacity=0)


def test_a_callback_may_publish_in_turn() -> None:
    with InMemoryBus() as bus:
        relay = bus.publisher(KEYS.cmd_vel)
        out = bus.subscriber(KEYS.cmd_vel)
        bus.subscribe(KEYS.proposal, lambda s: relay.put(s.payload))
        bus.publisher(KEYS.proposal).put(b"go")
        got = out.latest()
        assert got is not None and got.payload == b"go"


def test_a_publisher_says_whether_a_subscriber_is_matched() -> None:
    network = MemoryNetwork()
    with InMemoryBus(network) as a, InMemoryBus(network) as b, a.publisher("r/scan") as pub:
        assert not pub.matched()
        with b.subscribe("r/**", lambda _sample: None):
            assert pub.matched()
        assert not pub.matched()
