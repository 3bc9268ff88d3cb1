"""The operator's tools and the example driver against real stacks of processes.

* ``pvonav estop`` / ``pvonav release`` (run as ``python -m services.launcher ...``
  subprocesses, Zenoh clients of the stack's router) stop a robot driving down
  a long corridor (ground-truth velocity 0, and it stays there) and let it go
  (the supervisor leaves ``estop``, and the robot is driven again).
* ``pvonav list``, ``echo`` and ``hz`` see the running stack as it is.
* ``python -m services.example_driver``, in the simulator's place,
  is a robot the stack can drive: its scans and odometry feed the estimator,
  and it moves on the supervisor's signed commands, never on unsigned, forged
  or replayed ones.

Every stack runs on 127.0.0.1 under a key prefix of its own (see
``tests/system/conftest.py``); every wait and every subprocess is bounded.
"""

from __future__ import annotations

import contextlib
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

from services.launcher.tools import TOOL_COMMANDS
from shared.auth import load_key, new_key_file
from shared.bus import Sample
from shared.command_gate import MAGIC, CommandSealer
from shared.messages import CodecError, Odometry, Twist, decode, encode

from .conftest import (
    Observed,
    long_crossroad,
    observed_stack,
    raw_identity_bus,
    speed_mps,
    wait_until,
)

pytestmark = pytest.mark.system

TOOL_TIMEOUT_S = 30.0  # a tool imports the CLI (torch) on a loaded two-core machine


def _cli_wired() -> None:
    from services.launcher import cli

    missing = sorted(set(TOOL_COMMANDS) - set(cli._commands()))
    if missing:
        pytest.fail(
            f"services/launcher/cli.py does not wire the sub-commands {missing}: add "
            "`add_tool_parsers(sub)` to build_parser() and `COMMANDS.update(TOOL_COMMANDS)` "
            "(from services.launcher.tools)"
        )


def tool(
    observed: Observed, *argv: str, timeout_s: float = TOOL_TIMEOUT_S
) -> subprocess.Popen[str]:
    """``pvonav <argv>`` against the stack, as a user types it (started, not awaited)."""
    _cli_wired()
    options = observed.stack.options
    command = [sys.executable, "-m", "services.launcher", *argv]
    command += ["--connect", observed.stack.endpoint, "--prefix", options.prefix]
    command += ["--robot", options.robot]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(
    process: subprocess.Popen[str], *, timeout_s: float = TOOL_TIMEOUT_S
) -> tuple[int, str, str]:
    try:
        out, err = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
        pytest.fail(f"{process.args!r} did not finish in {timeout_s} s: {err[-2000:]}")
    return process.returncode, out, err


@pytest.fixture(scope="module")
def driving(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Observed]:
    """The whole stack (oracle grid, realtime), its robot 80 m from the junction."""
    folder = tmp_path_factory.mktemp("tools")
    scenario = long_crossroad(folder / "long_crossroad.toml")
    with observed_stack(scenario, folder / "long_crossroad.toml", run_dir=folder / "run") as obs:
        yield obs


def test_estop_stops_the_robot_and_release_lets_it_go(driving: Observed) -> None:
    obs = driving
    obs.wait_moving(min_speed_mps=0.5, timeout_s=30.0)
    mark = obs.states.mark()
    code, out, err = finish(tool(obs, "estop", "--source", "system-test"))
    assert code == 0, err
    assert out.startswith("e-stop engaged: supervisor state estop")
    engaged = obs.states.wait_for(lambda r: r.message.state == "estop", start=mark, timeout_s=1.0)
    assert engaged is not None, "the tool said engaged, the supervisor's state did not"

    # From the e-stop on (not from when the tool started: a fault may brake the robot
    # and let it go again in between), the robot comes to rest and stays there.
    rest = obs.wait_at_rest(since_wall_ns=engaged.wall_ns, timeout_s=3.0)
    assert rest is not None, f"robot not at rest 3 s after the e-stop: {obs.latest_truth()}"
    assert wait_until(lambda: (t := obs.latest_truth()) is not None and t.step >= rest.step + 5,
                      timeout_s=5.0)  # fmt: skip
    held = [(t.step, t.robot_velocity_mps, t.robot_position_m) for t in obs.truths()]
    held = [h for h in held if h[0] >= rest.step]
    assert all(v == (0.0, 0.0) and p == rest.robot_position_m for _, v, p in held), held
    log = obs.log_path("supervisor").read_text()
    assert "e-stop engaged by 'system-test'" in log

    # A release signed with another key is refused: the latch holds.
    wrong_key = obs.stack.run_dir / "wrong.key"
    new_key_file(wrong_key)
    mark = obs.states.mark()
    code, out, err = finish(tool(obs, "release", "--command-key-file", str(wrong_key),
                                 "--timeout-s", "1"))  # fmt: skip
    assert code == 1, (out, err)
    left = obs.states.wait_for(lambda r: r.message.state != "estop", start=mark, timeout_s=1.0)
    assert left is None, "an e-stop release with the wrong key was obeyed"
    assert "e-stop command signature does not match" in obs.log_path("supervisor").read_text()

    mark = obs.states.mark()
    code, out, err = finish(tool(obs, "release", "--command-key-file", str(obs.stack.key_file)))
    assert code == 0, err
    assert out.startswith("e-stop released: supervisor state ")
    left = obs.states.wait_for(lambda r: r.message.state != "estop", start=mark, timeout_s=3.0)
    assert left is not None, "the supervisor's state did not leave estop"
    # Released, it recovers on fresh proposals: the robot is driven again.
    obs.wait_moving(min_speed_mps=0.5, timeout_s=15.0)


def test_list_echo_and_hz_see_the_running_stack(driving: Observed) -> None:
    obs = driving
    keys = obs.stack.keys
    key_file = str(obs.stack.key_file)
    # Three tools at once: each pays the CLI's start-up, the stack keeps running.
    listing = tool(obs, "list", "--duration-s", "2", "--json")
    echo = tool(obs, "echo", "cmd_vel", "--count", "3", "--json", "--command-key-file", key_file)
    hz = tool(obs, "hz", "scan", "--duration-s", "3", "--json")

    code, out, err = finish(listing)
    assert code == 0, err
    seen = json.loads(out)
    assert {"sensor_sim", "pvo_planner", "supervisor"} <= set(seen["services"])
    wanted = {keys.scan, keys.odometry, keys.grid, keys.proposal, keys.cmd_vel,
              keys.ground_truth, keys.supervisor_state, keys.stats("supervisor")}  # fmt: skip
    assert wanted <= set(seen["keys"]), sorted(seen["keys"])
    assert seen["keys"][keys.grid]["type"] == "GridMsg"
    assert 6 <= seen["keys"][keys.scan]["messages"] <= 14  # 5 Hz for 2 s

    code, out, err = finish(echo)
    assert code == 0, err
    records = [json.loads(line) for line in out.splitlines()]
    assert len(records) == 3
    assert all(r["type"] == "Twist" and r["signature"] == "verified" for r in records)
    assert all(r["message"]["frame_id"] == "odom" for r in records)

    code, out, err = finish(hz)
    assert code == 0, err
    scan = json.loads(out)["keys"][keys.scan]
    step_s = obs.stack.options.scenario.planner.step_s
    assert scan["rate_hz"] == pytest.approx(1.0 / step_s, rel=0.15)
    assert scan["bytes_per_s"] > 0 and scan["jitter_s"] < step_s
    assert err.count(" s] sensor/scan: ") >= 2  # progress lines every second


# --- the example driver ---------------------------------------------------------------------


class OdometryLog:
    def __init__(self) -> None:
        self.items: list[Odometry] = []

    def on_sample(self, sample: Sample) -> None:
        with contextlib.suppress(CodecError):  # only the driver publishes on this key
            self.items.append(decode(Odometry, sample.payload))

    def speeds(self, since: int = 0) -> list[float]:
        return [speed_mps(o.linear_mps) for o in self.items[since:]]


def _command(seq: int, *, stamp_ns: int, vy_mps: float) -> bytes:
    return encode(
        Twist(seq=seq, stamp_ns=stamp_ns, frame_id="odom", linear_mps=(0.0, vy_mps, 0.0),
              angular_radps=(0.0, 0.0, 0.0), source_seq=-1, scan_seq=-1, braking=False,
              reason="")
    )  # fmt: skip


def _bad_commands(signer: CommandSealer) -> Sequence[bytes]:
    """Commands asking for 2 m/s that a driver must refuse (``signer``: the valid ones')."""
    other = CommandSealer(b"k" * 32, key_expr=signer.key_expr)
    now = time.time_ns()
    fast = _command(10**6, stamp_ns=now, vy_mps=2.0)
    tampered = bytearray(signer.seal(_command(10**6, stamp_ns=now, vy_mps=0.0)))
    tampered[-1] ^= 0x01  # the signed payload changed after signing
    return [
        fast,  # unsigned
        other.seal(fast),  # signed with another key
        MAGIC + signer.epoch + b"\x00" * 32 + fast,  # a forged tag
        bytes(tampered),
        signer.seal(_command(10**6 + 1, stamp_ns=now - 2 * 10**9, vy_mps=2.0)),  # stale
        signer.seal(_command(5, stamp_ns=now, vy_mps=2.0)),  # a replay of seq 5 (below)
    ]


def test_the_example_publisher_is_a_robot_the_stack_drives(tmp_path: Path) -> None:
    scenario_path = tmp_path / "long_crossroad_sensor.toml"
    scenario = long_crossroad(scenario_path, input_mode="sensor")
    with observed_stack(
        scenario, scenario_path, run_dir=tmp_path / "run",
        without=frozenset({"sensor_sim"}), services=("bof_estimator", "pvo_planner"),
    ) as obs:  # fmt: skip
        stack = obs.stack
        odometry = OdometryLog()
        assert stack.bus is not None
        driver_log_path = tmp_path / "driver.log"
        driver_log = driver_log_path.open("w")
        driver = subprocess.Popen(
            [sys.executable, "-m", "services.example_driver",
             "--connect", stack.endpoint, "--prefix", stack.options.prefix,
             "--scenario", str(scenario_path), "--command-key-file", str(stack.key_file),
             "--duration-s", "60"],
            stdout=driver_log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            with stack.bus.subscribe(stack.keys.odometry, odometry.on_sample):
                assert stack.wait_alive(["example_publisher"], timeout_s=30.0)
                # No supervisor yet: the dead-man holds the robot, and no unsigned, forged,
                # stale or replayed command may move it.
                assert wait_until(lambda: odometry.speeds()[-1:] == [0.0], timeout_s=10.0)
                signer = CommandSealer(load_key(stack.key_file), key_expr=stack.keys.cmd_vel)
                # The test's own "supervisor" (the real one is not started yet): a session
                # the router lets put cmd_vel, with the commands sealed by the test.
                with raw_identity_bus(stack, "supervisor") as attacker, attacker.publisher(
                    stack.keys.cmd_vel, block_when_congested=True
                ) as pub:  # fmt: skip
                    # A valid "stand still" first (seq 5 on), until the driver says it took
                    # one (a new publisher's first samples may go before its route exists):
                    # the replays of seq 5 below come after it.
                    seq = 5
                    while "valid commands again" not in driver_log_path.read_text():
                        assert seq < 5 + 100, "the driver never took a valid command"
                        pub.put(signer.seal(_command(seq, stamp_ns=time.time_ns(), vy_mps=0.0)))
                        seq += 1
                        time.sleep(0.05)
                    mark = len(odometry.items)
                    for _ in range(20):  # 1 s of bad commands at 20 Hz
                        for payload in _bad_commands(signer):
                            pub.put(payload)
                        time.sleep(0.05)
                assert len(odometry.items) - mark >= 4
                assert max(odometry.speeds(mark)) == 0.0, "an invalid command moved the robot"

                # The supervisor now: the estimator's grids, the planner's proposals and the
                # signed commands drive the robot up the corridor.
                stack.start("supervisor")
                assert stack.wait_alive(["supervisor"], timeout_s=30.0)
                assert wait_until(lambda: max(odometry.speeds()[-3:]) > 0.5, timeout_s=30.0), (
                    f"the stack did not drive the example robot; logs in {stack.run_dir}"
                )
                assert odometry.items[-1].position_m[1] > odometry.items[mark].position_m[1]
        finally:
            driver.send_signal(signal.SIGTERM)
            try:
                code: int | None = driver.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                driver.kill()
                driver.wait()
                code = None  # reported below, unless the test failed already
            driver_log.close()
        text = driver_log_path.read_text()
        assert code == 0, f"the driver did not stop cleanly on SIGTERM: {text[-2000:]}"
        assert "refused a command on" in text
        assert text.count("refused a command on") <= 3  # rate-limited, not 120 lines
