"""The supervisor's inbox stays bounded under a flood and lets e-stops jump the queue."""

from __future__ import annotations

import threading

import pytest

from services.supervisor.inbox import Inbox


def test_a_flood_is_bounded_and_drops_the_oldest() -> None:
    inbox: Inbox[int] = Inbox(data_capacity=100, priority_capacity=10)
    for i in range(20_000):
        inbox.put(i)
    assert len(inbox) == 100
    assert inbox.dropped_data == 19_900
    assert [inbox.get(timeout_s=0.0) for _ in range(3)] == [19_900, 19_901, 19_902]


def test_priority_items_come_first_even_behind_a_flood() -> None:
    inbox: Inbox[str] = Inbox(data_capacity=1000, priority_capacity=10)
    for i in range(1000):
        inbox.put(f"proposal {i}")
    inbox.put("estop", priority=True)
    assert inbox.get(timeout_s=0.0) == "estop"
    assert inbox.get(timeout_s=0.0) == "proposal 0"


def test_a_flood_of_priority_items_is_bounded_too() -> None:
    inbox: Inbox[int] = Inbox(data_capacity=10, priority_capacity=4)
    for i in range(50):
        inbox.put(i, priority=True)
    assert inbox.dropped_priority == 46
    assert [inbox.get(timeout_s=0.0) for _ in range(4)] == [46, 47, 48, 49]
    assert inbox.get(timeout_s=0.0) is None


def test_get_waits_for_a_put_from_another_thread() -> None:
    inbox: Inbox[str] = Inbox(data_capacity=4, priority_capacity=4)
    ready = threading.Event()

    def later() -> None:
        ready.wait(5.0)
        inbox.put("late")

    worker = threading.Thread(target=later)
    worker.start()
    ready.set()
    try:
        assert inbox.get(timeout_s=10.0) == "late"
    finally:
        worker.join(5.0)


def test_bad_capacities_are_refused() -> None:
    with pytest.raises(ValueError, match="capacities"):
        Inbox(data_capacity=0, priority_capacity=1)
