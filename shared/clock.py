"""Clocks as objects, so loops and watchdogs can be driven by a fake one in tests.

Two time bases, never mixed:

* ``now_ns()``: monotonic. Intervals, deadlines, watchdogs, loop pacing. It
  never jumps, but its zero means nothing outside this process.
* ``wall_ns()``: wall clock (``time.time_ns``). Message stamps, the one time
  that can be compared across processes (on hosts kept in sync). It may jump.

``SystemClock`` is the real thing; ``FakeClock`` only moves when a test moves
it (or when something sleeps on it), so a test of a 500 ms deadline takes no
500 ms and no luck. ``Pacer`` paces a loop against monotonic deadlines.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Protocol

__all__ = ["NS_PER_S", "Clock", "FakeClock", "Overrun", "Pacer", "SystemClock"]

NS_PER_S = 1_000_000_000


class Clock(Protocol):
    """What loops and watchdogs need from a clock."""

    def now_ns(self) -> int:
        """Monotonic time, for intervals and deadlines."""
        ...

    def wall_ns(self) -> int:
        """Wall-clock time since the epoch, for message stamps."""
        ...

    def sleep_until(self, deadline_ns: int, *, stop: threading.Event | None = None) -> bool:
        """Sleep until ``now_ns() >= deadline_ns``.

        Returns:
            True once the deadline is reached (at once if it has passed);
            False if ``stop`` was set first (checked before sleeping too).
        """
        ...


class SystemClock:
    """The process's clocks: ``time.monotonic_ns``, ``time.time_ns``, ``Event.wait``."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def wall_ns(self) -> int:
        return time.time_ns()

    def sleep_until(self, deadline_ns: int, *, stop: threading.Event | None = None) -> bool:
        # An Event that is never set makes the no-stop case the same code path.
        event = stop if stop is not None else threading.Event()
        while not event.is_set():
            remaining_ns = deadline_ns - time.monotonic_ns()
            if remaining_ns <= 0:
                return True
            # Event.wait may return a little early (timer granularity): loop until the
            # monotonic clock agrees the deadline has passed.
            if event.wait(remaining_ns / NS_PER_S):
                return False
        return False


class FakeClock:
    """A clock that moves only when told to; thread-safe.

    The wall clock is the monotonic clock plus an offset, so both advance
    together; ``set_wall_ns`` steps the wall clock alone (an NTP step), which
    the monotonic clock never sees.

    ``sleep_until`` does not block: it advances the clock to the deadline
    and returns, so a paced loop under test runs as fast as the CPU allows
    and every deadline is hit exactly.
    """

    def __init__(
        self, *, start_ns: int = 0, wall_offset_ns: int = 1_700_000_000 * NS_PER_S
    ) -> None:
        self._lock = threading.Lock()
        self._now_ns = start_ns
        self._wall_offset_ns = wall_offset_ns

    def now_ns(self) -> int:
        with self._lock:
            return self._now_ns

    def wall_ns(self) -> int:
        with self._lock:
            return self._now_ns + self._wall_offset_ns

    def advance(self, ns: int) -> None:
        """Move both clocks forward by ``ns`` (>= 0: a monotonic clock never goes back)."""
        if ns < 0:
            raise ValueError(f"advance(ns) needs ns >= 0, got {ns}")
        with self._lock:
            self._now_ns += ns

    def advance_s(self, seconds: float) -> None:
        """``advance`` in seconds, rounded to the nearest nanosecond."""
        self.advance(round(seconds * NS_PER_S))

    def set(self, now_ns: int) -> None:
        """Set the monotonic time (not earlier than now); the wall clock follows."""
        with self._lock:
            if now_ns < self._now_ns:
                raise ValueError(f"a monotonic clock never goes back: {now_ns} < {self._now_ns}")
            self._now_ns = now_ns

    def set_wall_ns(self, wall_ns: int) -> None:
        """Step the wall clock to ``wall_ns``, leaving the monotonic clock alone."""
        with self._lock:
            self._wall_offset_ns = wall_ns - self._now_ns

    def sleep_until(self, deadline_ns: int, *, stop: threading.Event | None = None) -> bool:
        if stop is not None and stop.is_set():
            return False
        with self._lock:
            self._now_ns = max(self._now_ns, deadline_ns)
        return True


@dataclass(frozen=True, slots=True, kw_only=True)
class Overrun:
    """A ``Pacer.wait_next`` that found its deadline already passed.

    Attributes:
        deadline_ns: the monotonic deadline that was missed.
        late_ns: how far past that deadline the loop came back (> 0).
        missed_ticks: whole periods skipped, not run, to keep the phase.
    """

    deadline_ns: int
    late_ns: int
    missed_ticks: int


class Pacer:
    """Paces a loop at a fixed period against monotonic deadlines.

    Deadlines are ``start_ns + k * period``, so the loop keeps its phase and
    does not drift by the time its body takes. When the body overran (the
    deadline has already passed), ``wait_next`` does not sleep, skips the
    ticks that are wholly gone rather than running them back to back (a
    late velocity command is worth nothing), and keeps the phase; the
    overrun is counted and left in ``last_overrun`` for the caller to log::

        pacer = Pacer(0.05, clock=clock)
        while pacer.wait_next(stop=stop):
            if pacer.last_overrun is not None:
                logger.warning("loop overran by %d ns", pacer.last_overrun.late_ns)
            ...
    """

    def __init__(self, period_s: float, *, clock: Clock, start_ns: int | None = None) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be finite and > 0, got {period_s}")
        self._period_ns = max(1, round(period_s * NS_PER_S))
        self._clock = clock
        origin_ns = clock.now_ns() if start_ns is None else start_ns
        self._next_deadline_ns = origin_ns + self._period_ns
        self._overruns = 0
        self._missed_ticks = 0
        self._last_overrun: Overrun | None = None

    @property
    def period_ns(self) -> int:
        return self._period_ns

    @property
    def next_deadline_ns(self) -> int:
        """The deadline the next ``wait_next`` sleeps until."""
        return self._next_deadline_ns

    @property
    def overruns(self) -> int:
        """How many ``wait_next`` calls found their deadline already passed."""
        return self._overruns

    @property
    def missed_ticks(self) -> int:
        """Total ticks skipped over all overruns."""
        return self._missed_ticks

    @property
    def last_overrun(self) -> Overrun | None:
        """The overrun found by the latest ``wait_next``; None when it was on time."""
        return self._last_overrun

    def wait_next(self, *, stop: threading.Event | None = None) -> bool:
        """Sleep until the next deadline, or not at all if it has passed.

        Returns:
            False if ``stop`` is set (before or during the sleep): the loop
            should end. True otherwise.
        """
        if stop is not None and stop.is_set():
            return False
        deadline_ns = self._next_deadline_ns
        if self._clock.now_ns() <= deadline_ns:
            if not self._clock.sleep_until(deadline_ns, stop=stop):
                return False
            self._last_overrun = None
            self._next_deadline_ns = deadline_ns + self._period_ns
            return True
        self._advance_late()
        return True

    def poll(self) -> bool:
        """For an event loop that waits on its own queue until :attr:`next_deadline_ns`:
        whether a deadline has come (then the next is set, as :meth:`wait_next` sets it:
        overruns counted, wholly missed ticks skipped, the phase kept). Never sleeps."""
        deadline_ns = self._next_deadline_ns
        now_ns = self._clock.now_ns()
        if now_ns < deadline_ns:
            return False
        if now_ns == deadline_ns:
            self._last_overrun = None
            self._next_deadline_ns = deadline_ns + self._period_ns
            return True
        self._advance_late()
        return True

    def _advance_late(self) -> None:
        deadline_ns = self._next_deadline_ns
        late_ns = self._clock.now_ns() - deadline_ns
        missed = max(0, late_ns) // self._period_ns
        self._last_overrun = Overrun(deadline_ns=deadline_ns, late_ns=late_ns, missed_ticks=missed)
        self._overruns += 1
        self._missed_ticks += missed
        # The next deadline is the first one strictly after now, on the original phase.
        self._next_deadline_ns = deadline_ns + (missed + 1) * self._period_ns
