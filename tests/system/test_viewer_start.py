"""``pvonav view`` as a person starts it: before the stack, from the command line.

It prints the URL to open at once, serves Foxglove clients already, says it
waits for the stack, joins it when its router comes up, streams (the robot's
pose, the navigation status, its log line and the goal marker), and exits 0 on
Ctrl-C. The stack is the launcher's router (``Stack``) with fresh credentials
where a local ``pvonav up`` keeps them: the viewer, given none, finds them
when it joins (the folder does not exist when it starts), and what it shows
comes sealed from sessions of the identities that may put each key.

The WebSocket subprotocols are checked on the way: foxglove-sdk accepts
``foxglove.sdk.v1`` only, so a client offering it (alone or beside
``foxglove.websocket.v1``, as Lichtblick 1.22.1 and later do) is served and
one offering ``foxglove.websocket.v1`` alone is refused with HTTP 400 (the
documented limit: see :mod:`services.viewer.node`).
"""

from __future__ import annotations

import base64
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from uuid import uuid4

import pytest

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_endpoints import free_port
from services.viewer.node import SUBPROTOCOL
from shared.keys import Keys
from shared.messages import Goal, NavStatus, Odometry, encode, quaternion_from_yaw
from shared.scenario import load_scenario
from shared.trust import stack_credentials_dir
from shared.viz import foxglove_available

from .conftest import identity_bus
from .test_viewer import OP_BINARY, OP_TEXT, FoxgloveWsClient

pytestmark = [
    pytest.mark.system,
    pytest.mark.skipif(
        not foxglove_available(), reason="foxglove-sdk not installed: install pvonav[viz]"
    ),
]

ROOT = Path(__file__).resolve().parents[2]
DEADLINE_S = 20.0


def _wait_for_text(log: Path, text: str, *, process: subprocess.Popen[bytes]) -> str:
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        content = log.read_text(errors="replace") if log.exists() else ""
        if text in content:
            return content
        assert process.poll() is None, f"the viewer exited: {content}"
        time.sleep(0.05)
    pytest.fail(f"no {text!r} in {log} within {DEADLINE_S} s")


def _handshake_status(port: int, offered: str) -> tuple[str, str]:
    """The HTTP status of a WebSocket upgrade offering ``offered``, and the protocol chosen."""
    key = base64.b64encode(os.urandom(16)).decode()
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
        sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {offered}\r\n\r\n"
            ).encode()
        )
        response = b""
        while b"\r\n\r\n" not in response:
            chunk = sock.recv(4096)
            if not chunk:
                break
            response += chunk
    head = response.partition(b"\r\n\r\n")[0].decode("latin-1").split("\r\n")
    headers = {
        k.strip().lower(): v.strip() for k, v in (h.split(":", 1) for h in head[1:] if ":" in h)
    }
    return head[0].split(" ")[1], headers.get("sec-websocket-protocol", "")


@contextmanager
def _viewer(
    *, port: int, endpoint: str, keys: Keys, log: Path
) -> Iterator[subprocess.Popen[bytes]]:
    argv = [
        sys.executable,
        "-m",
        "services.launcher.cli",
        "view",
        "--port",
        str(port),
        "--connect",
        endpoint,
        "--prefix",
        keys.prefix,
        "--robot",
        keys.robot,
    ]
    with log.open("wb") as err:
        process = subprocess.Popen(
            argv,
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=10)


def _messages(keys: Keys) -> list[tuple[str, bytes]]:
    odometry = Odometry(
        seq=1,
        stamp_ns=time.time_ns(),
        frame_id="odom",
        child_frame_id="base_link",
        position_m=(1.0, 2.0, 0.0),
        orientation_xyzw=quaternion_from_yaw(0.0),
        linear_mps=(0.0, 0.0, 0.0),
        angular_radps=(0.0, 0.0, 0.0),
    )
    status = NavStatus(
        seq=1,
        stamp_ns=time.time_ns(),
        state="moving",
        reason="on the route",
        goal_m=(5.0, 6.0),
        goal_seq=1,
        remaining_m=math.inf,
        since_ns=1,
    )
    goal = Goal(
        seq=1,
        stamp_ns=time.time_ns(),
        frame_id="odom",
        position_m=(5.0, 6.0),
        yaw_rad=None,
        source="test",
    )
    return [
        (keys.odometry, encode(odometry)),
        (keys.nav_status, encode(status)),
        (keys.goal, encode(goal)),
    ]


def _receive(client: FoxgloveWsClient, wanted: set[str]) -> dict[str, bytes]:
    """Subscribe to ``wanted`` as they are advertised; the first message of each."""
    channels: dict[int, str] = {}  # subscription id -> topic
    subscribed: set[int] = set()  # channel ids
    seen: dict[str, bytes] = {}
    deadline = time.monotonic() + DEADLINE_S
    while set(seen) != wanted and time.monotonic() < deadline:
        opcode, payload = client.recv()
        if opcode == OP_TEXT:
            body = json.loads(payload)
            if body.get("op") == "advertise":
                subs = []
                for c in body["channels"]:
                    if c["topic"] in wanted and c["id"] not in subscribed:
                        subscribed.add(c["id"])
                        sub_id = len(channels) + 1
                        channels[sub_id] = c["topic"]
                        subs.append({"id": sub_id, "channelId": c["id"]})
                if subs:
                    client.send_json({"op": "subscribe", "subscriptions": subs})
            continue
        assert opcode == OP_BINARY
        (sub_id,) = struct.unpack_from("<I", payload, 1)
        seen.setdefault(channels[sub_id], payload[13:])
    assert set(seen) == wanted, f"nothing on {sorted(wanted - set(seen))}"
    return seen


def test_view_started_before_the_stack_waits_for_it_then_streams(tmp_path: Path) -> None:
    keys = Keys(prefix=f"t{uuid4().hex[:8]}", robot="r0")
    port, router_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{router_port}"
    log = tmp_path / "view.log"
    with _viewer(port=port, endpoint=endpoint, keys=keys, log=log) as viewer:
        _wait_for_text(
            log,
            f"pvonav view: open ws://127.0.0.1:{port} in Foxglove "
            "(Open connection > Foxglove WebSocket)",
            process=viewer,
        )
        _wait_for_text(log, f"waiting for the stack at {endpoint}", process=viewer)

        # Served already, before the stack: the subprotocols foxglove-sdk takes.
        assert _handshake_status(port, "foxglove.websocket.v1, foxglove.sdk.v1") == (
            "101",
            SUBPROTOCOL,
        )
        assert _handshake_status(port, "foxglove.sdk.v1") == ("101", SUBPROTOCOL)
        assert _handshake_status(port, "foxglove.websocket.v1")[0] == "400"

        joined = threading.Event()
        publishing = threading.Event()

        def on_token(key: str, alive: bool) -> None:
            if alive and key == keys.liveliness("viewer"):
                joined.set()

        def publish(stack: Stack) -> None:
            # Each key from a session of an identity that may put it, sealed. Again and
            # again: a publisher's first messages may go before its route is known.
            producers = {keys.odometry: "sensors", keys.nav_status: "pvo_planner",
                         keys.goal: "operator"}  # fmt: skip
            with ExitStack() as exits:
                pubs = {}
                for key, _ in _messages(keys):
                    bus = exits.enter_context(identity_bus(stack, producers[key]))
                    pubs[key] = exits.enter_context(bus.publisher(key))
                while not publishing.wait(0.1):
                    for key, payload in _messages(keys):
                        pubs[key].put(payload)

        client = FoxgloveWsClient(port, timeout_s=DEADLINE_S)
        # The stack comes up as `pvonav up` does: fresh credentials where this machine's
        # tools (and the viewer, at each attempt to join) find them, then its router.
        options = StackOptions(
            scenario=load_scenario("crossroad"),
            scenario_arg="crossroad",
            prefix=keys.prefix,
            robot=keys.robot,
            port=router_port,
            run_dir=tmp_path / "stack",
        )
        try:
            with Stack(options) as stack:
                assert stack.bus is not None
                assert stack.credentials_dir == stack_credentials_dir(router_port)
                with stack.bus.watch_liveliness(keys.liveliness_all, on_token):
                    assert joined.wait(DEADLINE_S), log.read_text()
                    _wait_for_text(log, f"joined the stack at {endpoint}", process=viewer)
                    publisher = threading.Thread(target=publish, args=(stack,), name="publish")
                    publisher.start()
                    try:
                        seen = _receive(
                            client,
                            {"/pvonav/pose", "/pvonav/nav_status", "/pvonav/log", "/pvonav/goal"},
                        )
                    finally:
                        publishing.set()
                        publisher.join(timeout=5)
        finally:
            client.close()
        status = json.loads(seen["/pvonav/nav_status"])
        assert status["state"] == "moving" and status["remaining_m"] is None
        assert b"nav moving: on the route" in seen["/pvonav/log"]
        assert b"goal" in seen["/pvonav/goal"]
        viewer.send_signal(signal.SIGINT)
        assert viewer.wait(timeout=DEADLINE_S) == 0, log.read_text()


def test_view_stopped_while_waiting_for_the_stack_exits_0(tmp_path: Path) -> None:
    keys = Keys(prefix=f"t{uuid4().hex[:8]}", robot="r0")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "view.log"
    with _viewer(port=free_port(), endpoint=endpoint, keys=keys, log=log) as viewer:
        _wait_for_text(log, "waiting for the stack", process=viewer)
        viewer.send_signal(signal.SIGINT)
        assert viewer.wait(timeout=DEADLINE_S) == 0, log.read_text()
