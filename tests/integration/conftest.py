"""Loopback Zenoh sessions for the integration tests.

Every session binds 127.0.0.1 only, on a port picked free for the test, with
multicast scouting off, and is closed whatever the test does: an unclosed
session keeps the interpreter from exiting. Each test gets its own key
prefix, so tests never hear each other.
"""

from __future__ import annotations

import socket
import time
import uuid
from collections.abc import Callable, Iterator

import pytest

from shared.bus import ZenohBus
from shared.keys import Keys
from shared.zenoh_config import ZenohOptions, build_zenoh_config

# Every wait in these tests is bounded by this; a healthy loopback run needs
# milliseconds.
DEADLINE_S = 5.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def wait_until(predicate: Callable[[], bool], *, timeout_s: float = DEADLINE_S) -> bool:
    """Poll ``predicate`` every millisecond until true or ``timeout_s`` passed."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


class Sessions:
    """Opens ZenohBus sessions and closes all of them at teardown."""

    def __init__(self) -> None:
        self._buses: list[ZenohBus] = []

    def open(
        self,
        *,
        mode: str = "peer",
        listen: tuple[str, ...] = (),
        connect: tuple[str, ...] = (),
    ) -> ZenohBus:
        # The deploy files, with the endpoints replaced: a test never joins a
        # router that may be running on this machine's 7447.
        config = build_zenoh_config(ZenohOptions(mode=mode, listen=listen, connect=connect))
        bus = ZenohBus(config)
        self._buses.append(bus)
        return bus

    def close_all(self) -> None:
        for bus in reversed(self._buses):
            bus.close()


@pytest.fixture
def sessions() -> Iterator[Sessions]:
    opened = Sessions()
    try:
        yield opened
    finally:
        opened.close_all()


@pytest.fixture
def keys() -> Keys:
    return Keys(prefix=f"pvonavtest{uuid.uuid4().hex[:12]}", robot="r0")


@pytest.fixture
def peer_pair(sessions: Sessions) -> tuple[ZenohBus, ZenohBus]:
    """Two peers: ``a`` listens on a free loopback port, ``b`` connects to it."""
    port = free_port()
    a = sessions.open(listen=(f"tcp/127.0.0.1:{port}",))
    b = sessions.open(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",))
    return a, b
