"""The router's access control (shared/trust.py) on real Zenoh sessions over loopback.

One router with the users dictionary and the default-deny ACL of
:func:`shared.trust.access_control`; one client per identity, each putting
on every key of the robot. What reaches a subscriber on the router must be
exactly :func:`shared.trust.producers`' table. Ordering on one link is FIFO,
so each identity puts its forbidden keys first and its allowed ones last:
once the allowed ones have arrived, a forbidden one that got through would
have too. Sessions without or with wrong credentials cannot open at all.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared.keys import Keys
from shared.trust import IDENTITIES, load_credentials, make_credentials, producers, zenoh_settings

DEADLINE_S = 10.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _config(
    mode: str, settings: tuple[tuple[str, object], ...], **endpoints: list[str]
) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/timeout_ms", "2000")
    for key, value in endpoints.items():
        config.insert_json5(f"{key}/endpoints", json.dumps(value))
    for key, value in settings:
        config.insert_json5(key, json.dumps(value))
    return config


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[Path, Keys, str, zenoh.Session]]:
    folder = make_credentials(tmp_path_factory.mktemp("acl") / "creds")
    keys = Keys(prefix=f"acl{uuid.uuid4().hex[:8]}", robot="r0")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = zenoh.open(
        _config(
            "router",
            zenoh_settings(load_credentials(folder, "router"), keys=keys, router=True),
            listen=[endpoint],
            connect=[],
        )
    )
    try:
        yield folder, keys, endpoint, router
    finally:
        router.close()  # type: ignore[no-untyped-call]


def _client(folder: Path, keys: Keys, endpoint: str, identity: str) -> zenoh.Session:
    settings = zenoh_settings(load_credentials(folder, identity), keys=keys, router=False)
    return zenoh.open(_config("client", settings, connect=[endpoint], listen=[]))


def test_each_identity_puts_exactly_the_keys_the_trust_table_gives_it(
    stack: tuple[Path, Keys, str, zenoh.Session],
) -> None:
    folder, keys, endpoint, router = stack
    table = producers(keys)
    every_key = sorted({*keys.message_types, *table})
    heard: set[tuple[str, str]] = set()
    cond = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        with cond:
            heard.add((str(sample.key_expr), sample.payload.to_bytes().decode()))
            cond.notify_all()

    subscriber = router.declare_subscriber(keys.all, on_sample)
    expected: set[tuple[str, str]] = set()
    sessions = []
    try:
        for name in IDENTITIES:
            if name == "router":
                continue  # another host's router: it may carry everything
            session = _client(folder, keys, endpoint, name)
            sessions.append(session)
            allowed = [k for k in every_key if name in table.get(k, frozenset())]
            forbidden = [k for k in every_key if k not in allowed]
            for key in [*forbidden, *allowed]:  # one link is FIFO: forbidden ones first
                session.put(key, name.encode())
            expected |= {(k, name) for k in allowed}
        deadline = time.monotonic() + DEADLINE_S
        with cond:
            while not expected <= heard and time.monotonic() < deadline:
                cond.wait(0.1)
            # The observer may put nothing: no marker of its own, so watch it a while.
            cond.wait_for(lambda: any(who == "observer" for _, who in heard), timeout=1.0)
            got = set(heard)
    finally:
        subscriber.undeclare()  # type: ignore[no-untyped-call]
        for session in sessions:
            session.close()  # type: ignore[no-untyped-call]
    assert got == expected, (
        f"got beyond the table: {sorted(got - expected)}; missing: {sorted(expected - got)}"
    )


@pytest.mark.parametrize("how", ["none", "wrong_password", "unknown_user"])
def test_a_session_without_valid_credentials_cannot_open(
    stack: tuple[Path, Keys, str, zenoh.Session], how: str
) -> None:
    _, _, endpoint, _ = stack
    settings: tuple[tuple[str, object], ...] = {
        "none": (),
        "wrong_password": (
            ("transport/auth/usrpwd/user", "pvo_planner"),
            ("transport/auth/usrpwd/password", "guess"),
        ),
        "unknown_user": (
            ("transport/auth/usrpwd/user", "mallory"),
            ("transport/auth/usrpwd/password", "guess"),
        ),
    }[how]
    with pytest.raises(zenoh.ZError):
        zenoh.open(_config("client", settings, connect=[endpoint], listen=[]))
