"""``pvonav goal`` and the navigation status in ``pvonav list``, against an in-process Zenoh
router (loopback, multicast scouting off, a key prefix per test).

A fake planner on the router's session hears ``nav/goal`` and answers on
``nav/status`` as the planner does; the tool joins as a Zenoh client, parsed
from its flags exactly as the CLI runs it.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator

import pytest

from services.launcher.tools import TOOL_COMMANDS, build_parser
from services.launcher.tools.goal import send_goal
from shared.bus import Bus, Sample, ZenohBus
from shared.keys import Keys
from shared.messages import Goal, NavStatus, decode, encode
from shared.tool_cli import resolve_key
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .conftest import DEADLINE_S, free_port, wait_until

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def router() -> Iterator[tuple[ZenohBus, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = ZenohOptions(mode="router", listen=(endpoint,), connect=())
    with ZenohBus(build_zenoh_config(options)) as bus:
        yield bus, endpoint


def run_tool(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return TOOL_COMMANDS[args.command](args)


def flags(endpoint: str, keys: Keys) -> list[str]:
    return ["--connect", endpoint, "--prefix", keys.prefix, "--robot", keys.robot]


def nav_status(seq: int, *, goal_seq: int, goal_m: tuple[float, float], state: str) -> NavStatus:
    now = time.time_ns()
    return NavStatus(
        seq=seq, stamp_ns=now, state=state, reason=f"{state} (test)",  # type: ignore[arg-type]
        goal_m=goal_m, goal_seq=goal_seq, remaining_m=2.5, since_ns=now - 1_500_000_000,
    )  # fmt: skip


class FakePlanner:
    """Follows the newest goal it hears (after ``ignore_first`` messages) and says so on
    ``nav/status`` at once; ``newer_seq`` makes it claim to follow a newer goal instead."""

    def __init__(self, bus: Bus, keys: Keys, *, ignore_first: int = 0, newer_seq: int = 0) -> None:
        self.heard: list[Goal] = []
        self._bus = bus
        self._keys = keys
        self._ignore_first = ignore_first
        self._newer_seq = newer_seq
        self._lock = threading.Lock()

    def on_goal(self, sample: Sample) -> None:
        goal = decode(Goal, sample.payload)
        with self._lock:
            self.heard.append(goal)
            if len(self.heard) <= self._ignore_first:
                return
            seq = len(self.heard)
        goal_seq = max(goal.seq, self._newer_seq)
        goal_m = goal.position_m if goal_seq == goal.seq else (9.0, 9.0)
        status = nav_status(seq, goal_seq=goal_seq, goal_m=goal_m, state="moving")
        self._pub.put(encode(status))

    def __enter__(self) -> FakePlanner:
        self._pub = self._bus.publisher(self._keys.nav_status)
        self._sub = self._bus.subscribe(self._keys.goal, self.on_goal)
        return self

    def __exit__(self, *_exc: object) -> None:
        self._sub.close()
        self._pub.close()


def test_goal_is_confirmed_by_the_planner_status(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    before_ns = time.time_ns()
    with FakePlanner(bus, keys) as planner:
        argv = ["goal", "-2.5", "3", "--frame", "map", "--yaw", "-1.5", "--source", "test"]
        code = run_tool([*argv, *flags(endpoint, keys)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    goal = planner.heard[-1]
    assert (goal.frame_id, goal.position_m, goal.yaw_rad, goal.source) == (
        "map",
        (-2.5, 3.0),
        -1.5,
        "test",
    )
    assert before_ns <= goal.seq <= time.time_ns()  # the wall clock: a later command wins
    assert len({g.seq for g in planner.heard}) == 1  # repeats of one goal, if any
    line = captured.out.strip()
    assert line.startswith(f"goal (-2.5, 3) m in map (seq {goal.seq}) followed after ")
    assert "moving (moving (test)) for 1.5 s" in line and "2.50 m to go" in line

    # A second command is a newer goal.
    with FakePlanner(bus, keys) as planner:
        assert run_tool(["goal", "1", "1", *flags(endpoint, keys)]) == 0
    assert planner.heard[-1].seq > goal.seq
    assert planner.heard[-1].frame_id == "odom" and planner.heard[-1].yaw_rad is None


def test_goal_repeats_until_followed(router: tuple[ZenohBus, str], keys: Keys) -> None:
    bus, endpoint = router
    client = ZenohOptions(mode="client", connect=(endpoint,), listen=())
    goal = Goal(
        seq=time.time_ns(), stamp_ns=0, frame_id="odom", position_m=(1.0, 2.0), yaw_rad=None,
        source="t",
    )  # fmt: skip
    with (
        ZenohBus(build_zenoh_config(client)) as tool_bus,
        FakePlanner(bus, keys, ignore_first=2) as planner,
    ):
        outcome = send_goal(tool_bus, keys, goal=goal, wait_s=DEADLINE_S)
    assert outcome.confirmed and outcome.status is not None
    assert outcome.status.goal_seq == goal.seq
    assert outcome.sent >= 3 and all(g == goal for g in planner.heard)
    assert outcome.elapsed_s >= 2 * 0.2 - 0.05  # repeated every 0.2 s, not flooded


def test_goal_not_heard_or_superseded_exits_1(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    assert run_tool(["goal", "1", "2", "--wait-s", "0.5", *flags(endpoint, keys)]) == 1
    err = capsys.readouterr().err
    assert "NOT confirmed after 0.5 s" in err and "no nav status heard" in err

    with FakePlanner(bus, keys, newer_seq=2**62) as _planner:
        code = run_tool(["goal", "1", "2", "--wait-s", str(DEADLINE_S), *flags(endpoint, keys)])
    assert code == 1
    err = capsys.readouterr().err
    assert "the planner follows a newer goal" in err and f"goal seq {2**62}" in err

    nowhere = f"tcp/127.0.0.1:{free_port()}"
    assert run_tool(["goal", "1", "2", *flags(nowhere, keys)]) == 1
    assert "cannot join a Zenoh router at " + nowhere in capsys.readouterr().err


def test_goal_no_wait_publishes_and_returns(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    with FakePlanner(bus, keys) as planner:
        assert run_tool(["goal", "4", "5", "--no-wait", *flags(endpoint, keys)]) == 0
        assert wait_until(lambda: len(planner.heard) == 1)
    assert planner.heard[0].position_m == (4.0, 5.0)
    assert "sent, not waiting for the planner" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [["1"], ["1", "nan"], ["1", "2", "--yaw", "4"], ["1", "2", "--frame", "base_link"],
     ["1", "2", "--no-wait", "--wait-s", "1"]],
)  # fmt: skip
def test_goal_bad_arguments_exit_2(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        build_parser().parse_args(["goal", *argv])
    assert exited.value.code == 2


def test_list_shows_the_nav_status(
    router: tuple[ZenohBus, str], keys: Keys, capsys: pytest.CaptureFixture[str]
) -> None:
    bus, endpoint = router
    assert resolve_key(keys, "nav_status") == keys.nav_status
    assert resolve_key(keys, "goal") == keys.goal
    stop = threading.Event()

    def publish_statuses() -> None:
        with bus.publisher(keys.nav_status) as pub:
            seq = 0
            while not stop.wait(0.05):
                status = nav_status(seq, goal_seq=-1, goal_m=(0.0, 5.5), state="arrived")
                pub.put(encode(status))
                seq += 1

    thread = threading.Thread(target=publish_statuses, daemon=True)
    thread.start()
    try:
        assert run_tool(["list", "--duration-s", "0.5", *flags(endpoint, keys)]) == 0
        text = capsys.readouterr().out
        assert run_tool(["list", "--duration-s", "0.5", "--json", *flags(endpoint, keys)]) == 0
        listed = json.loads(capsys.readouterr().out)
    finally:
        stop.set()
        thread.join(timeout=DEADLINE_S)
    lines = text.splitlines()
    line = lines[lines.index("navigation:") + 1].strip()
    assert line.startswith(
        "arrived (arrived (test)) for 1.5 s; the scenario's goal at (0.00, 5.50)"
    )
    assert listed["nav_status"]["state"] == "arrived"
    assert listed["nav_status"]["goal_m"] == [0.0, 5.5]
    assert listed["keys"][keys.nav_status]["type"] == "NavStatus"
