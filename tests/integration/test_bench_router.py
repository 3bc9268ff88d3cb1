"""The router ``pvonav bench --scale`` shares between robots: each robot's identities may
put that robot's keys, on one router, over real Zenoh sessions on loopback.

Every session binds 127.0.0.1 (the router on a free port, the clients its
clients), multicast scouting off, under key prefixes of the test's own; every
wait has a deadline, and every session is closed by a ``with`` block.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from services.launcher.bench_router import SharedRouter
from shared.bus import Sample, ZenohBus
from shared.keys import Keys
from shared.secure_bus import SecureBus
from shared.trust import load_credentials, zenoh_settings
from shared.zenoh_config import ZenohOptions, build_zenoh_config

pytestmark = pytest.mark.integration

DEADLINE_S = 10.0


@contextmanager
def _client(router: SharedRouter, identity: str, keys: Keys) -> Iterator[SecureBus]:
    """A session of ``identity`` joining ``router``, sealing for ``keys``' robot."""
    credentials = load_credentials(router.credentials_dir, identity)
    options = ZenohOptions(
        mode="client",
        connect=(f"tcp/127.0.0.1:{router.port}",),
        listen=(),
        settings=zenoh_settings(credentials, keys=keys, router=False),
    )
    with (
        ZenohBus(build_zenoh_config(options)) as inner,
        SecureBus(inner, credentials, keys) as bus,
    ):
        yield bus


def _put_until_heard(bus: SecureBus, key: str, heard: threading.Event) -> bool:
    """Put on ``key`` every 20 ms until ``heard`` is set (the route may take a few puts)."""
    deadline = time.monotonic() + DEADLINE_S
    with bus.publisher(key) as publisher:
        while not heard.is_set() and time.monotonic() < deadline:
            publisher.put(b"proposal-ish")
            heard.wait(0.02)
    return heard.is_set()


def test_each_robots_planner_puts_its_own_proposal_through_one_router(tmp_path: Path) -> None:
    tag = uuid.uuid4().hex[:10]
    robots = [Keys(prefix=f"scaletest{tag}x{i}", robot="r0") for i in range(2)]
    with SharedRouter(robots, credentials_dir=tmp_path / "credentials") as router:
        for i, keys in enumerate(robots):
            heard = threading.Event()
            got: list[Sample] = []

            def on_sample(
                sample: Sample, got: list[Sample] = got, ev: threading.Event = heard
            ) -> None:
                got.append(sample)
                ev.set()

            with (
                router.buses[i].subscribe(keys.proposal, on_sample),
                _client(router, "pvo_planner", keys) as planner,
            ):
                assert _put_until_heard(planner, keys.proposal, heard), f"robot {i} not heard"
            assert got[0].payload == b"proposal-ish"
            assert got[0].origin is not None and got[0].origin.identity == "pvo_planner"


def test_the_router_tells_which_robots_services_are_alive(tmp_path: Path) -> None:
    tag = uuid.uuid4().hex[:10]
    robots = [Keys(prefix=f"scaletest{tag}x{i}", robot="r0") for i in range(2)]
    with SharedRouter(robots, credentials_dir=tmp_path / "credentials") as router:
        assert router.missing(["pvo_planner"]) == ["r0/pvo_planner", "r1/pvo_planner"]
        with (
            _client(router, "pvo_planner", robots[1]) as planner,
            planner.declare_liveliness(robots[1].liveliness("pvo_planner")),
        ):
            deadline = time.monotonic() + DEADLINE_S
            while router.missing(["pvo_planner"]) != ["r0/pvo_planner"]:
                assert time.monotonic() < deadline, router.missing(["pvo_planner"])
                time.sleep(0.01)
            assert not router.wait_alive(["pvo_planner"], timeout_s=0.0, processes={})
