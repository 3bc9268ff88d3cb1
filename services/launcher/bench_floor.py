"""The floor of ``pvonav bench --stack``: the same four processes, doing nothing but passing on.

The floor chain is the stack with its compute taken out: four processes
under the services' names and identities, on the same service skeleton
(:func:`shared.service.run_service`: its signals, stats and liveliness
token), clients of the same router with its access control, each sealing
what it puts and checking what it hears, in the stack's topology:

* ``sensor_sim`` puts a scan every ``1 / rate`` s (paced on monotonic
  deadlines) and checks the commands' seal, as the simulator does;
* ``bof_estimator`` takes the latest scan and puts a grid;
* ``pvo_planner`` takes the latest grid and puts a proposal;
* ``supervisor`` hears scans and grids (checks them, as the real one does
  for their freshness) and answers each proposal with a ``cmd_vel`` sealed
  with the robot's command key.

Each message is an echo (:mod:`services.launcher.bench_echo`), not a real
message: a 32-byte header (magic, ``seq``, ``stamp_ns``, the ``scan_seq`` it
answers) and random bytes up to the size the stack's own message on that
key had in the same run (medians heard by the monitor), so what the floor
pays is transport, sealing and checking, with no filter, planning or codec
work (encoding, checking and decoding the real messages is the stack's, not
the floor's). Odometry and ground truth (small) are left out.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from pathlib import Path

from services.launcher.bench_echo import FLOOR_ROLES, read_echo
from services.launcher.bench_measure import RateResult, analyse, measure_running
from services.launcher.bench_monitor import Heard, Monitor, Parsers
from services.launcher.stack import Stack, StackOptions
from shared.auth import load_key
from shared.command_gate import CommandVerifier
from shared.scenario import Scenario, with_overrides

__all__ = [
    "NOMINAL_PAYLOAD_BYTES",
    "FloorStack",
    "bench_floor_rate",
    "echo_parsers",
    "floor_payload_bytes",
]

logger = logging.getLogger(__name__)

_PUTS = {"sensor_sim": "scan", "bof_estimator": "grid", "pvo_planner": "proposal"}
NOMINAL_PAYLOAD_BYTES: Mapping[str, int] = {
    # Where the stack's run heard none: 360 beams, a dense 128 x 128 x 81 grid.
    "scan": 3_200,
    "grid": 1_380_000,
    "proposal": 330,
    "cmd_vel": 230,
}
START_TIMEOUT_S = 30.0


def echo_parsers(verifier: CommandVerifier) -> Parsers:
    """The floor chain's echoes; ``cmd_vel``'s seal checked with the robot's key."""

    def echo(arrived_ns: int, payload: bytes) -> Heard:
        seq, stamp_ns, scan_seq = read_echo(payload)
        return Heard(
            arrived_ns=arrived_ns,
            stamp_ns=stamp_ns,
            seq=seq,
            scan_seq=scan_seq,
            size_bytes=len(payload),
        )

    def command(arrived_ns: int, payload: bytes) -> Heard:
        return echo(arrived_ns, verifier.open(payload).payload)

    return Parsers(scan=echo, grid=echo, proposal=echo, command=command)


# --- the floor run --------------------------------------------------------------------


class FloorStack(Stack):
    """A :class:`Stack` (its router, credentials and process handling) running the echoes."""

    def __init__(
        self, options: StackOptions, *, rate_hz: float, payload_bytes: Mapping[str, int]
    ) -> None:
        super().__init__(options)
        self.rate_hz = rate_hz
        self.payload_bytes = dict(payload_bytes)

    def service_argv(self, name: str) -> list[str]:
        o = self.options
        put = _PUTS.get(name, "cmd_vel")
        argv = [
            sys.executable,
            "-m",
            "services.launcher.bench_echo",
            name,
            "--robot",
            o.robot,
            "--prefix",
            o.prefix,
            "--mode",
            "client",
            "--connect",
            self.endpoint,
            "--credentials",
            str(self.credentials_dir),
            "--payload-bytes",
            str(self.payload_bytes[put]),
            "--rate-hz",
            repr(self.rate_hz),
        ]
        if name in ("sensor_sim", "supervisor"):
            argv += ["--command-key-file", str(self.key_file)]
        return argv


def floor_payload_bytes(heard: Mapping[str, float | None]) -> dict[str, int]:
    """The sizes the floor's echoes take: the stack's medians, nominal where it heard none."""
    out: dict[str, int] = {}
    for key, nominal in NOMINAL_PAYLOAD_BYTES.items():
        size = heard.get(key)
        out[key] = nominal if size is None else round(size)
    return out


def bench_floor_rate(
    *,
    rate_hz: float,
    duration_s: float,
    payload_bytes: Mapping[str, int],
    scenario: Scenario,
    prefix: str,
    run_dir: Path,
) -> RateResult:
    """The floor chain at ``rate_hz`` scans per second, measured for ``duration_s``."""
    result = RateResult(rate_hz=rate_hz)
    run_dir.mkdir(parents=True, exist_ok=True)
    options = StackOptions(
        scenario=with_overrides(scenario, input="sensor"),
        scenario_arg=scenario.name,
        clock="realtime",
        prefix=prefix,
        run_dir=run_dir,
        stack_services=FLOOR_ROLES,
    )
    with FloorStack(options, rate_hz=rate_hz, payload_bytes=payload_bytes) as stack:
        assert stack.bus is not None
        verifier = CommandVerifier(load_key(stack.key_file), key_expr=stack.keys.cmd_vel)
        with Monitor(echo_parsers(verifier)).watching(stack.bus, stack.keys) as monitor:
            for name in options.services:
                stack.start(name)
            if not stack.wait_alive(options.services, timeout_s=START_TIMEOUT_S):
                missing = sorted(set(options.services) - stack.alive())
                result.problem = f"floor: not alive after {START_TIMEOUT_S:.0f} s: {missing}"
                return result
            processes = {n: p.popen for n, p in stack.processes.items()}
            window = measure_running(monitors=[monitor], processes=processes, duration_s=duration_s)
            stack.stop_all()
        return analyse(result, monitor.snapshot(), window=window)
