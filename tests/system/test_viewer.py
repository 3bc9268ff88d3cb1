"""The viewer as a process beside a realtime stack: every channel live over Foxglove's
WebSocket protocol, and the same channels in the MCAP file it writes.

The WebSocket client here is a minimal one (RFC 6455 over a socket, the
Foxglove subprotocol: advertise, subscribe, binary message data), so the test
needs nothing beyond ``foxglove-sdk`` and the ``mcap`` reader.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import signal
import socket
import struct
import time
from pathlib import Path
from typing import Any
from uuid import uuid4

import numpy as np
import pytest

# tests/unit's reader of protobuf wire bytes (tests/ is on the path of this package's tests).
from unit.protobuf_wire import ProtoFields

from services.launcher.stack import Stack, StackOptions
from services.launcher.stack_endpoints import free_port
from shared.messages import NAV_STATES, SUPERVISOR_STATES
from shared.scenario import SCENARIO_DIR, load_scenario
from shared.viz import foxglove_available

pytestmark = [
    pytest.mark.system,
    pytest.mark.skipif(
        not foxglove_available(), reason="foxglove-sdk not installed: install pvonav[viz]"
    ),
]

TEST_BUDGET_S = 60.0
# Shown when the planner publishes its navigation status (and the goal it follows): not
# waited for here, checked when they come.
NAV_TOPICS = {"/pvonav/nav_status", "/pvonav/goal"}
# foxglove-sdk >= 0.30 speaks "foxglove.sdk.v1"; older servers "foxglove.websocket.v1".
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
_WS_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 1, 2, 8, 9, 10
FOXGLOVE_MESSAGE_DATA = 1


class FoxgloveWsClient:
    """Just enough of a WebSocket client for the Foxglove protocol (no TLS, no extensions)."""

    def __init__(self, port: int, *, timeout_s: float) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        self._buffer = bytearray()
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n"
        )
        self.sock.sendall(request.encode())
        while b"\r\n\r\n" not in self._buffer:
            self._fill()
        head, _, rest = bytes(self._buffer).partition(b"\r\n\r\n")
        self._buffer = bytearray(rest)
        lines = head.decode("latin-1").split("\r\n")
        assert lines[0].split(" ")[1] == "101", f"handshake refused: {lines[0]}"
        headers = {k.strip().lower(): v.strip() for k, v in (h.split(":", 1) for h in lines[1:])}
        accept = base64.b64encode(hashlib.sha1((key + _WS_GUID).encode()).digest()).decode()
        assert headers["sec-websocket-accept"] == accept
        self.subprotocol = headers.get("sec-websocket-protocol", "")
        assert self.subprotocol in SUBPROTOCOLS

    def _fill(self) -> None:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise ConnectionError("server closed the connection")
        self._buffer += chunk

    def _take(self, n: int) -> bytes:
        while len(self._buffer) < n:
            self._fill()
        out = bytes(self._buffer[:n])
        del self._buffer[:n]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        if n < 126:
            header = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 1 << 16:
            header = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            header = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(header + mask + masked)

    def send_json(self, body: dict[str, Any]) -> None:
        self._send(OP_TEXT, json.dumps(body).encode())

    def recv(self) -> tuple[int, bytes]:
        """The next whole data message ``(opcode, payload)``; answers pings on the way."""
        opcode, parts = 0, []
        while True:
            b0, b1 = self._take(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack("!H", self._take(2))
            elif n == 127:
                (n,) = struct.unpack("!Q", self._take(8))
            mask = self._take(4) if b1 & 0x80 else b""
            payload = self._take(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            frame_op = b0 & 0x0F
            if frame_op == OP_PING:
                self._send(OP_PONG, payload)
                continue
            if frame_op == OP_CLOSE:
                raise ConnectionError("server sent close")
            if frame_op != 0:
                opcode = frame_op
            parts.append(payload)
            if b0 & 0x80:
                return opcode, b"".join(parts)

    def close(self) -> None:
        try:
            self._send(OP_CLOSE, struct.pack("!H", 1000))
        finally:
            self.sock.close()


def _check_message(schema_name: str, topic: str, payload: bytes) -> dict[str, Any]:
    """Decode one message of a viewer channel and check its content; a summary of it."""
    if topic.endswith(("supervisor_state", "proposal", "nav_status")):
        body = json.loads(payload)
        if topic.endswith("supervisor_state"):
            assert body["state"] in SUPERVISOR_STATES
            assert isinstance(body["stalled"], bool)
        elif topic.endswith("nav_status"):
            assert body["state"] in NAV_STATES
            assert len(body["goal_m"]) == 2
        else:
            assert len(body["velocity_mps"]) == 2
            assert 0.0 <= body["p_collision"] <= 1.0
            assert isinstance(body["evasive"], bool) and isinstance(body["stalled"], bool)
        return {"json": body}
    f = ProtoFields(payload)
    if schema_name == "foxglove.Grid":
        columns, row_stride = f.fixed32(4), f.fixed32(6)
        data = f.raw(9)
        assert columns > 0 and len(data) % row_stride == 0
        if topic.endswith("collision_map"):
            assert f.string(2) == "pvo_velocity"
            assert (columns, len(data) // row_stride) == (11, 6)  # crossroad's window
            p = np.frombuffer(data, dtype="<f4")
            assert ((p >= 0.0) & (p <= 1.0)).all()
        else:
            assert f.string(2) == "odom"
            assert (columns, len(data) // row_stride) == (128, 128)
        return {"columns": columns}
    if schema_name == "foxglove.LaserScan":
        ranges = f.packed_doubles(6)
        assert ranges.shape == (360,)
        return {"beams": ranges.shape[0]}
    if schema_name == "foxglove.SceneUpdate":
        (entity,) = f.messages(2)
        if topic.endswith("goal"):
            assert entity.string(3) == "goal" and entity.string(2) == "odom"
            return {"goal": True}
        assert entity.string(3) == "velocity_field"
        return {"arrows": len(entity.messages(7))}
    if schema_name == "foxglove.PoseInFrame":
        assert f.string(2) == "odom"
        return {"pose": True}
    if schema_name == "foxglove.FrameTransform":
        assert (f.string(2), f.string(3)) == ("odom", "base_link")
        return {"tf": True}
    if schema_name == "foxglove.Log":
        assert f.string(3).startswith(("supervisor ", "nav "))
        return {"log": f.string(3)}
    if schema_name == "foxglove.PosesInFrame":
        assert f.string(2) == "odom"
        poses = f.messages(3)
        assert len(poses) >= (2 if topic.endswith("route") else 1)
        return {"poses": len(poses)}
    raise AssertionError(f"unexpected schema {schema_name!r} on {topic}")


def _crossroad_with_pvonav_rule(directory: Path) -> Path:
    """The crossroad with pvonav's control rule: only that rule publishes a route."""
    text = (SCENARIO_DIR / "crossroad.toml").read_text()
    paper = 'control_rule = "paper"'
    assert text.count(paper) == 1, "crossroad.toml no longer sets the paper's rule"
    path = directory / "crossroad_pvonav.toml"
    path.write_text(text.replace(paper, 'control_rule = "pvonav"'))
    return path


def test_viewer_streams_every_channel_and_records_them(tmp_path: Path) -> None:
    mcap_reader = pytest.importorskip("mcap.reader", reason="the mcap reader: pip install mcap")
    from shared.viz import channels as conv

    started = time.monotonic()
    deadline = started + TEST_BUDGET_S - 10.0  # leaves time to stop everything
    # Perfect input (the simulator is the grid's oracle); the crossroad's velocity window.
    scenario_path = str(_crossroad_with_pvonav_rule(tmp_path))
    scenario = load_scenario(scenario_path)
    assert scenario.planner.control_rule == "pvonav"
    port = free_port()
    record = tmp_path / "view.mcap"
    options = StackOptions(
        scenario=scenario,
        scenario_arg=scenario_path,
        clock="realtime",
        prefix=f"t{uuid4().hex[:8]}",
        run_dir=tmp_path / "run",
        extra_args={
            "viewer": (
                "--port",
                str(port),
                "--record",
                str(record),
                "--scenario",
                scenario_path,
                "--collision-map-hz",
                "4",
            )
        },
    )
    topics = set(conv.TOPICS.values())
    required = topics - NAV_TOPICS
    seen: dict[str, dict[str, Any]] = {}
    arrows = 0
    with Stack(options) as stack:
        viewer = stack.start("viewer")
        assert stack.wait_alive(["viewer"], timeout_s=20.0), viewer.log_path.read_text()
        client = FoxgloveWsClient(port, timeout_s=5.0)
        try:
            for name in options.services:
                stack.start(name)
            assert stack.wait_alive(options.services, timeout_s=30.0)
            channels: dict[int, dict[str, Any]] = {}
            by_subscription: dict[int, dict[str, Any]] = {}
            while (not required <= set(seen) or arrows == 0) and time.monotonic() < deadline:
                opcode, payload = client.recv()
                if opcode == OP_TEXT:
                    body = json.loads(payload)
                    if body.get("op") == "advertise":
                        new = [c for c in body["channels"] if c["id"] not in channels]
                        subs = []
                        for c in new:
                            channels[c["id"]] = c
                            sub_id = len(by_subscription) + 1
                            by_subscription[sub_id] = c
                            subs.append({"id": sub_id, "channelId": c["id"]})
                        if subs:
                            client.send_json({"op": "subscribe", "subscriptions": subs})
                    continue
                assert opcode == OP_BINARY and payload[0] == FOXGLOVE_MESSAGE_DATA
                sub_id, _log_time_ns = struct.unpack_from("<IQ", payload, 1)
                channel = by_subscription[sub_id]
                summary = _check_message(
                    channel.get("schemaName", ""), channel["topic"], payload[13:]
                )
                seen.setdefault(channel["topic"], summary)
                arrows = max(arrows, summary.get("arrows", 0))
        finally:
            client.close()
        assert {c["topic"] for c in channels.values()} == topics
        assert required <= set(seen), f"no message on {sorted(required - set(seen))}"
        assert arrows > 0, "the velocity field never showed a moving cell"
        stack.signal("viewer", signal.SIGTERM)
        assert viewer.popen.wait(timeout=10.0) == 0, viewer.log_path.read_text()

    with record.open("rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        recorded = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        counts: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if counts[channel.topic] == 1:
                _check_message(schema.name if schema else "", channel.topic, message.data)
    assert required <= set(counts) <= topics
    assert recorded[conv.TOPICS["grid"]] == "foxglove.Grid"
    assert recorded[conv.TOPICS["pose"]] == "foxglove.PoseInFrame"
    assert recorded[conv.TOPICS["tf"]] == "foxglove.FrameTransform"
    assert recorded[conv.TOPICS["log"]] == "foxglove.Log"
    assert recorded[conv.TOPICS["velocity_field"]] == "foxglove.SceneUpdate"
    assert recorded[conv.TOPICS["scan"]] == "foxglove.LaserScan"
    assert recorded[conv.TOPICS["trajectory"]] == "foxglove.PosesInFrame"
    assert recorded[conv.TOPICS["route"]] == "foxglove.PosesInFrame"
    assert recorded[conv.TOPICS["collision_map"]] == "foxglove.Grid"
    assert time.monotonic() - started < TEST_BUDGET_S
