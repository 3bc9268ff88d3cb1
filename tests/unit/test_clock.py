"""shared.clock: the fake clock, the system clock's stop handling, and the pacer."""

from __future__ import annotations

import threading
import time

import pytest

from shared.clock import NS_PER_S, Clock, FakeClock, Pacer, SystemClock

MS = 1_000_000


def test_fake_clock_moves_only_when_told() -> None:
    clock = FakeClock(start_ns=5, wall_offset_ns=1000)
    assert (clock.now_ns(), clock.wall_ns()) == (5, 1005)
    clock.advance(10)
    assert (clock.now_ns(), clock.wall_ns()) == (15, 1015)
    clock.advance_s(0.25)
    assert clock.now_ns() == 15 + 250 * MS
    clock.set(10 * NS_PER_S)
    assert clock.now_ns() == 10 * NS_PER_S
    assert clock.wall_ns() == 10 * NS_PER_S + 1000


def test_fake_clock_refuses_to_go_back() -> None:
    clock = FakeClock(start_ns=100)
    with pytest.raises(ValueError, match="never goes back"):
        clock.set(99)
    with pytest.raises(ValueError, match="ns >= 0"):
        clock.advance(-1)
    assert clock.now_ns() == 100


def test_fake_wall_clock_steps_alone() -> None:
    clock = FakeClock(start_ns=100)
    clock.set_wall_ns(5)
    assert (clock.now_ns(), clock.wall_ns()) == (100, 5)
    clock.advance(10)
    assert (clock.now_ns(), clock.wall_ns()) == (110, 15)


def test_fake_sleep_until_jumps_to_the_deadline_and_never_back() -> None:
    clock = FakeClock(start_ns=0)
    assert clock.sleep_until(7 * MS) is True
    assert clock.now_ns() == 7 * MS
    assert clock.sleep_until(3 * MS) is True  # already passed: no move backwards
    assert clock.now_ns() == 7 * MS


def test_fake_sleep_until_honours_stop() -> None:
    clock = FakeClock(start_ns=0)
    stop = threading.Event()
    stop.set()
    assert clock.sleep_until(7 * MS, stop=stop) is False
    assert clock.now_ns() == 0


def test_fake_clock_is_thread_safe() -> None:
    clock = FakeClock(start_ns=0)

    def bump() -> None:
        for _ in range(10_000):
            clock.advance(1)

    threads = [threading.Thread(target=bump) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert clock.now_ns() == 40_000


def test_clocks_satisfy_the_protocol() -> None:
    clocks: list[Clock] = [SystemClock(), FakeClock()]
    assert all(isinstance(c.now_ns(), int) for c in clocks)


def test_system_clock_sleeps_until_the_deadline() -> None:
    clock = SystemClock()
    deadline_ns = clock.now_ns() + 5 * MS
    assert clock.sleep_until(deadline_ns) is True
    assert clock.now_ns() >= deadline_ns
    assert abs(clock.wall_ns() - time.time_ns()) < NS_PER_S


def test_system_clock_stop_wins_over_a_far_deadline() -> None:
    clock = SystemClock()
    stop = threading.Event()
    timer = threading.Timer(0.02, stop.set)
    timer.start()
    started_ns = clock.now_ns()
    try:
        assert clock.sleep_until(started_ns + 30 * NS_PER_S, stop=stop) is False
    finally:
        timer.cancel()
    assert clock.now_ns() - started_ns < 10 * NS_PER_S
    # Already set: returns at once, even for a deadline that has passed.
    assert clock.sleep_until(0, stop=stop) is False


def test_pacer_hits_every_deadline_on_phase() -> None:
    clock = FakeClock(start_ns=1000)
    pacer = Pacer(0.05, clock=clock)
    seen = []
    for _ in range(4):
        assert pacer.wait_next() is True
        assert pacer.last_overrun is None
        seen.append(clock.now_ns())
        clock.advance(3 * MS)  # the loop body takes 3 ms: no drift
    assert seen == [1000 + k * 50 * MS for k in range(1, 5)]
    assert pacer.overruns == 0


def test_pacer_overrun_skips_missed_ticks_without_sleeping() -> None:
    clock = FakeClock(start_ns=0)
    pacer = Pacer(0.05, clock=clock)
    assert pacer.wait_next()  # t = 50 ms
    clock.advance(170 * MS)  # body overran: now 220 ms; deadlines 100, 150, 200 have passed
    assert pacer.wait_next() is True
    assert clock.now_ns() == 220 * MS  # no sleep
    overrun = pacer.last_overrun
    assert overrun is not None
    assert overrun.deadline_ns == 100 * MS
    assert overrun.late_ns == 120 * MS
    assert overrun.missed_ticks == 2  # 100 and 150 skipped, this call serves 200
    assert (pacer.overruns, pacer.missed_ticks) == (1, 2)
    assert pacer.next_deadline_ns == 250 * MS  # phase kept
    assert pacer.wait_next()
    assert clock.now_ns() == 250 * MS
    assert pacer.last_overrun is None


def test_pacer_exactly_on_the_deadline_is_on_time() -> None:
    clock = FakeClock(start_ns=0)
    pacer = Pacer(0.05, clock=clock)
    clock.advance(50 * MS)
    assert pacer.wait_next()
    assert pacer.last_overrun is None
    assert pacer.next_deadline_ns == 100 * MS


def test_pacer_stops_when_asked() -> None:
    clock = FakeClock(start_ns=0)
    pacer = Pacer(0.05, clock=clock)
    stop = threading.Event()
    stop.set()
    assert pacer.wait_next(stop=stop) is False
    assert clock.now_ns() == 0
    assert pacer.next_deadline_ns == 50 * MS


def test_pacer_with_an_explicit_start_and_bad_periods() -> None:
    clock = FakeClock(start_ns=0)
    assert Pacer(1.0, clock=clock, start_ns=5).next_deadline_ns == 5 + NS_PER_S
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="period_s"):
            Pacer(bad, clock=clock)


def test_pacer_poll_never_sleeps_and_keeps_the_phase() -> None:
    # For an event loop waiting on its own queue: poll says whether a deadline came.
    clock = FakeClock()
    pacer = Pacer(0.05, clock=clock)
    start = pacer.next_deadline_ns
    assert not pacer.poll()
    clock.advance(50_000_000)
    assert pacer.poll() and pacer.last_overrun is None
    assert pacer.next_deadline_ns == start + pacer.period_ns
    assert not pacer.poll()  # the same deadline is not taken twice
    clock.advance(175_000_000)  # 0.125 s past the next deadline: 2 whole ticks gone
    assert pacer.poll()
    overrun = pacer.last_overrun
    assert overrun is not None and overrun.missed_ticks == 2
    assert pacer.next_deadline_ns == start + 4 * pacer.period_ns
    assert pacer.overruns == 1
    assert clock.now_ns() == start + 3 * pacer.period_ns + 25_000_000  # never slept
