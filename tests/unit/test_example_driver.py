"""The example driver's pure parts: its command receiver (the gate and the dead-man) on a fake
clock, its settings, and what it publishes each cycle."""

from __future__ import annotations

import math

import pytest

from services.example_driver.commands import REFUSAL_LOG_INTERVAL_S, CommandReceiver
from services.example_driver.config import DriverConfig
from services.example_driver.sensors import World, laser_scan, odometry
from shared.bus import Sample
from shared.clock import NS_PER_S, FakeClock
from shared.command_gate import CommandGate, CommandSealer
from shared.keys import Keys
from shared.messages import Twist, encode
from shared.scenario import load_scenario

KEYS = Keys(prefix="drv", robot="r1")
KEY = b"k" * 32


def _twist(seq: int, *, stamp_ns: int, vy_mps: float, frame_id: str = "odom") -> bytes:
    return encode(
        Twist(seq=seq, stamp_ns=stamp_ns, frame_id=frame_id, linear_mps=(0.0, vy_mps, 0.0),
              angular_radps=(0.0, 0.0, 0.0), source_seq=-1, scan_seq=-1, braking=False,
              reason="")
    )  # fmt: skip


def _receiver(clock: FakeClock) -> CommandReceiver:
    gate = CommandGate(KEY, key_expr=KEYS.cmd_vel, max_age_s=0.5, frames=("odom",))
    return CommandReceiver(gate=gate, clock=clock)


def test_a_sealed_command_is_taken_until_the_dead_man_times_it_out() -> None:
    clock = FakeClock()
    receiver = _receiver(clock)
    sealer = CommandSealer(KEY, key_expr=KEYS.cmd_vel)
    assert receiver.fresh_velocity_mps(timeout_s=0.5) is None  # nothing yet: stand still
    payload = sealer.seal(_twist(1, stamp_ns=clock.wall_ns(), vy_mps=0.4))
    receiver.offer(Sample(key=KEYS.cmd_vel, payload=payload))
    assert receiver.fresh_velocity_mps(timeout_s=0.5) == (0.0, 0.4)
    clock.advance_s(0.5)
    assert receiver.fresh_velocity_mps(timeout_s=0.5) == (0.0, 0.4)
    clock.advance(1)
    assert receiver.fresh_velocity_mps(timeout_s=0.5) is None  # the dead-man
    assert (receiver.accepted, receiver.refused) == (1, 0)


def test_unsealed_forged_stale_replayed_and_foreign_frame_commands_are_refused(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    receiver = _receiver(clock)
    sealer = CommandSealer(KEY, key_expr=KEYS.cmd_vel)
    other = CommandSealer(b"x" * 32, key_expr=KEYS.cmd_vel)
    now_ns = clock.wall_ns()
    receiver.offer(
        Sample(key=KEYS.cmd_vel, payload=sealer.seal(_twist(5, stamp_ns=now_ns, vy_mps=0.1)))
    )
    bad = [
        _twist(6, stamp_ns=now_ns, vy_mps=2.0),  # not sealed
        other.seal(_twist(7, stamp_ns=now_ns, vy_mps=2.0)),  # another key
        sealer.seal(_twist(8, stamp_ns=now_ns - 2 * NS_PER_S, vy_mps=2.0)),  # stale
        sealer.seal(_twist(5, stamp_ns=now_ns, vy_mps=2.0)),  # a replay of seq 5
        sealer.seal(_twist(9, stamp_ns=now_ns, vy_mps=2.0, frame_id="base_link")),
    ]  # fmt: skip
    with caplog.at_level("WARNING"):
        for payload in bad:
            receiver.offer(Sample(key=KEYS.cmd_vel, payload=payload))
    assert (receiver.accepted, receiver.refused) == (1, len(bad))
    assert receiver.fresh_velocity_mps(timeout_s=0.5) == (0.0, 0.1)
    # Logged once per interval, not per message.
    assert len([r for r in caplog.records if "refused a command" in r.message]) == 1
    clock.advance_s(REFUSAL_LOG_INTERVAL_S)
    with caplog.at_level("WARNING"):
        receiver.offer(Sample(key=KEYS.cmd_vel, payload=bad[0]))
    assert f"({len(bad) - 1} more refused since the last report)" in caplog.records[-1].message


@pytest.mark.parametrize("field", ["duration_s", "deadman_timeout_s", "max_command_age_s"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan])
def test_settings_refuse_what_is_not_a_positive_time(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        DriverConfig(**{field: value})  # type: ignore[arg-type]


def test_each_cycle_publishes_odometry_and_the_scan_of_the_same_pose() -> None:
    scenario = load_scenario("crossroad")
    world = World(scenario, seed=scenario.seed)
    pose = odometry(world, seq=3, stamp_ns=7)
    scan = laser_scan(world, seq=3, stamp_ns=7)
    assert (pose.seq, pose.stamp_ns, scan.seq, scan.stamp_ns) == (3, 7, 3, 7)
    assert pose.position_m[:2] == pytest.approx(tuple(world.robot_position_m))
    assert (pose.frame_id, pose.child_frame_id) == ("odom", "base_link")
    assert scan.scan_time_s == world.step_s
    assert scan.ranges_m.shape == (scenario.sensor.beams,)
