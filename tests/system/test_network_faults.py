"""Network faults a deployment meets, between two hosts: latency, a router restart, a clock jump.

Two network namespaces joined by a veth pair stand for two machines, as in
``test_network``. The deployment is the one the README gives for machines
apart ("Across machines"): namespace A is the robot's computer, with the
Zenoh router, the simulator, the supervisor and a monitor (this file run as a
module), each a client of the router; namespace B holds the planner, a
**client** of A's router, so everything it sends and gets crosses the link.
Both hosts share one credentials folder (``make_credentials``, as ``pvonav
keys`` makes one to copy to each machine): the router authenticates every
session and applies its access control, each service seals what it
publishes, and the monitor listens as the ``observer`` identity, checking
each seal. With credentials every session is a client of the router (a peer
would bypass its access control), so nothing crosses while it is down.
The realtime clock, perfect input, the crossroad with a long south corridor
(``conftest.long_crossroad``): the robot drives at full speed far from
anything when each fault comes.

1. **Latency, jitter, stalls.** ``tc netem`` is not available, so a user-space
   TCP relay (``relay.py``) in A, listening on A's end of the veth, carries the
   planner's link to the router (which listens on A's loopback only, so there
   is no way round it). With 30 ± 15 ms each way (seeded) the robot drives on
   with no brake; with 800 ± 50 ms (above the proposal deadline) the
   supervisor brakes within its deadline; when the latency drops back, motion
   resumes only on fresh proposals. A stall towards the robot (TCP holds what
   it cannot deliver, then sends it in a burst) brakes too, and nothing of the
   late burst is forwarded. With the link slow towards the planner only (grids
   late, proposals on time) the supervisor refuses proposals planned on a scan
   older than its grid deadline (``invalid_proposal:input_too_old``).
2. **A router restart.** SIGKILL the router while the robot drives, start it
   again on the same endpoints (the same credentials folder): every link goes
   with it, so the supervisor's brake is read from its log (within its
   deadline, though no command reaches the robot), the simulator's dead-man
   stops the robot (its log, then the first ground truths after the restart),
   the sessions reconnect by themselves, and motion resumes only on proposals
   made after the router came back. Two runs do the same with every process
   ``--insecure`` and the planner a *peer* listening on B's veth
   (``test_network``'s old mesh, which only exists without credentials), where
   the peers reach each other without the router: what the supervisor does
   there is recorded, and ``--require router`` makes it a fault.
3. **A jump of B's wall clock.** A namespace has no CLOCK_REALTIME of its own
   and the machine's clock is not to be touched, so the planner runs under
   libfaketime (``LD_PRELOAD``, the ``libfaketime`` package's bundled
   library) with an offset read from a file the test rewrites: the planner's
   process, Zenoh's threads in it included, sees its wall clock jump, the
   monotonic clock does not (``FAKETIME_DONT_FAKE_MONOTONIC``). 5 s forward,
   back, 5 s backward, back: the supervisor brakes within its deadline when
   the stamps lose their meaning and resumes only on fresh proposals. Ahead,
   the planner finds every grid stale and the supervisor every seal of the
   planner's stamped too far ahead; behind, the planner's envelope refuses
   every grid as sealed too far ahead of its clock: proposals stop either way.

Every figure measured is printed (``-s`` shows them) and asserted against the
deadline ``deploy/services/supervisor.toml`` gives plus ``BRAKE_SLACK_S``.

Needs root, ``ip netns``, ``setpriv`` and, for the clock jump, libfaketime;
skipped otherwise, with the reason.
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

# The monitor runs this file as a module: only light imports here (no torch), so that it
# is listening within a second; the heavy ones (the conftest's) are in the fixtures.
from services.supervisor.config import SupervisorConfig
from shared.auth import AuthError, load_key, new_key_file
from shared.bus import Bus, BusError, Sample, ZenohBus
from shared.command_gate import CommandVerifier
from shared.config import load_config_file
from shared.keys import Keys
from shared.messages import CodecError, GroundTruth, Proposal, SupervisorState, Twist, decode
from shared.secure_bus import SecureBus
from shared.service import StopSignals
from shared.trust import load_credentials, make_credentials, zenoh_settings
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .test_network import (
    ADDRESS_A,
    ADDRESS_B,
    AT_REST_MPS,
    BRAKE_SLACK_S,
    LEASE_DEADLINE_S,
    MONITOR_START_TIMEOUT_S,
    MOVING_MPS,
    REST_DEADLINE_S,
    SETTLED_PROPOSALS,
    START_TIMEOUT_S,
    Heard,
    Processes,
    TwoHosts,
    _forwarding,
    _is_command,
    _is_truth,
    _netns_problem,
    _speed,
    two_hosts,
)

pytestmark = pytest.mark.system

REPO_ROOT = Path(__file__).resolve().parents[2]
RELAY_SCRIPT = str(Path(__file__).with_name("relay.py"))
DEPLOY_SERVICES = REPO_ROOT / "deploy" / "services"
RELAY_SEED = 20260101
MODERATE_DELAY_MS = 30.0
MODERATE_JITTER_MS = 15.0
HIGH_DELAY_MS = 800.0  # above the proposal deadline (0.5 s) and the stamp age limit (0.3 s)
HIGH_JITTER_MS = 50.0
ONE_WAY_HOLD_S = 3.0  # the link slow towards the planner only, this long
FAULT_SPEED_MPS = 2.0  # each fault finds the robot this fast (its top speed: 2.5 m/s)
DRIVE_WINDOW_S = 4.0  # driven under moderate latency, watched for brakes
MIN_MEAN_SPEED_MPS = 1.0  # over that window: it drives, not creeps
RESUME_DEADLINE_S = 10.0  # reconnection (client retries, peers' 1 s) and three fresh proposals
MONITOR_CONNECT_TIMEOUT_S = 10.0  # a client fails at once without a router: the monitor retries
MESH_OUTAGE_S = 2.0  # how long the router stays down in the mesh that does not brake
CLOCK_JUMP_S = 5.0
# libfaketime re-reads its offset file once the (real) second changes: the jump lands
# within a second of the write.
FAKETIME_REREAD_S = 1.0
# Between the monitor's and the supervisor's arrival of one sample, both in namespace A.
ARRIVAL_SKEW_S = 0.05
# What a consumer logs of a message sealed further ahead of its clock than it allows.
AHEAD_OF_ITS_CLOCK = "ahead of this clock"


def _report(name: str, figures: dict[str, object]) -> None:
    """The measured figures, one JSON line (``pytest -s`` shows it)."""
    print(f"\n{name}: {json.dumps(figures, sort_keys=True)}")


# --- processes ---------------------------------------------------------------------------


def _argv(
    name: str,
    *,
    keys: Keys,
    mode: str,
    trust: Sequence[str],
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    extra: Sequence[str] = (),
) -> list[str]:
    """``python -m services.<name>`` with its deploy config, ``trust`` (``--credentials DIR``
    or ``--insecure``) and the Zenoh endpoints."""
    argv = [
        sys.executable, "-m", f"services.{name}", "--robot", keys.robot, "--prefix", keys.prefix,
        "--mode", mode, *trust,
    ]  # fmt: skip
    for endpoint in connect:
        argv += ["--connect", endpoint]
    for endpoint in listen:
        argv += ["--listen", endpoint]
    config = DEPLOY_SERVICES / f"{name}.toml"
    if config.is_file():
        argv += ["--config", str(config)]
    return argv + list(extra)


class RelayControl:
    """``relay.py`` run in a namespace, driven by JSON lines on its stdin."""

    def __init__(self, processes: Processes, *, ns: str, listen: str, target: str) -> None:
        command = [
            "ip", "netns", "exec", ns, "setpriv", "--pdeathsig", "KILL", "--",
            sys.executable, RELAY_SCRIPT, "--listen", listen, "--target", target,
            "--seed", str(RELAY_SEED),
        ]  # fmt: skip
        log = (processes.log_dir / "relay.log").open("ab")
        try:
            self._popen = subprocess.Popen(
                command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True
            )
        finally:
            log.close()
        processes.popens["relay"] = self._popen  # type: ignore[assignment]  # stopped with them
        self._replies: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()
        ready = self._wait("ready", after=0)
        self.port = int(ready["port"])

    def _read(self) -> None:
        assert self._popen.stdout is not None
        for line in self._popen.stdout:
            with suppress(ValueError), self._cond:
                self._replies.append(json.loads(line))
                self._cond.notify_all()

    def _wait(self, kind: str, *, after: int, timeout_s: float = 10.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for reply in self._replies[after:]:
                    if reply["kind"] in (kind, "error"):
                        assert reply["kind"] == kind, reply
                        return reply
                remaining = deadline - time.monotonic()
                assert remaining > 0, f"the relay did not answer {kind!r}: {self._replies}"
                self._cond.wait(remaining)

    def send(self, reply_kind: str, **settings: object) -> dict[str, Any]:
        """Send one control line; the relay's reply (its ``t_ns``: when it took effect)."""
        with self._cond:
            after = len(self._replies)
        assert self._popen.stdin is not None
        self._popen.stdin.write(json.dumps(settings) + "\n")
        self._popen.stdin.flush()
        return self._wait(reply_kind, after=after)

    def set(self, **settings: object) -> dict[str, Any]:
        return self.send("set", **settings)

    def stats(self) -> dict[str, Any]:
        return self.send("stats", stats=True)


@dataclass(frozen=True, slots=True, kw_only=True)
class Wiring:
    """How the two hosts are connected for one run.

    Attributes:
        planner_mode: ``client`` (the README's machines apart) or ``peer`` (listening on
            B's veth: ``test_network``'s old mesh, where A's peers reach it directly;
            ``insecure`` only).
        relay: the planner's link goes through ``relay.py`` (the router then listens on
            A's loopback only).
        require: the supervisor's ``--require`` services.
        planner_env: ``NAME=VALUE`` settings for the planner's process alone.
        insecure: every process ``--insecure`` (no credentials, no seals), A's peers meshed
            on A's loopback and the monitor one of them: the only way a peer mesh exists,
            since a service with credentials joins the router as a client.
    """

    planner_mode: str = "client"
    relay: bool = False
    require: tuple[str, ...] = ("sensor_sim", "pvo_planner")
    planner_env: tuple[str, ...] = ()
    insecure: bool = False

    def __post_init__(self) -> None:
        if self.planner_mode == "peer" and not self.insecure:
            raise ValueError("a peer bypasses the router's access control: insecure only")


@dataclass(slots=True)
class TwoHostStack:
    """A running two-host stack and what the monitor heard of it."""

    hosts: TwoHosts
    processes: Processes
    heard: Heard
    keys: Keys
    router_argv: list[str]
    relay: RelayControl | None
    supervisor_config: SupervisorConfig
    step_s: float
    wall_minus_mono_ns: int = field(default_factory=lambda: time.time_ns() - time.monotonic_ns())

    def logs(self) -> str:
        return self.processes.logs()

    def start_router(self) -> None:
        self.processes.start("router", ns=self.hosts.a, argv=self.router_argv)

    def kill_router(self) -> int:
        """SIGKILL the router and reap it; the monotonic ns of the kill."""
        popen = self.processes.popens["router"]
        killed_ns = time.monotonic_ns()
        popen.kill()
        popen.wait(timeout=10.0)
        return killed_ns

    def wall_at(self, mono_ns: int) -> int:
        """The wall-clock ns of a monotonic instant (this machine's real clocks)."""
        return mono_ns + self.wall_minus_mono_ns

    def age_s(self, proposal: dict[str, Any]) -> float:
        """A proposal's age when the monitor got it: A's wall clock minus its stamp."""
        return float(proposal["w_ns"] - proposal["stamp_ns"]) / 1e9

    def input_age_s(self, proposal: dict[str, Any]) -> float:
        """The age of the scan behind a proposal's grid when the monitor got the proposal
        (the scan is stamped in A, by the simulator)."""
        return float(proposal["w_ns"] - proposal["scan_stamp_ns"]) / 1e9

    def wait_driving(self) -> dict[str, Any]:
        """Wait until proposals are forwarded and the robot drives at ``FAULT_SPEED_MPS``;
        the truth that showed it."""
        heard = self.heard
        forwarding = heard.wait_for(_forwarding, after_ns=0, timeout_s=START_TIMEOUT_S)
        assert forwarding is not None, f"no proposal was forwarded\n{self.logs()}"
        settled = heard.wait_for(
            lambda e: e["kind"] == "proposal" and e["seq"] >= SETTLED_PROPOSALS,
            after_ns=0,
            timeout_s=10.0,
        )
        assert settled is not None, f"the planner stalled\n{self.logs()}"
        return self.wait_at_speed(after_ns=settled["t_ns"])

    def wait_at_speed(self, *, after_ns: int) -> dict[str, Any]:
        """The first truth after ``after_ns`` with the robot at ``FAULT_SPEED_MPS``."""
        fast = self.heard.wait_for(
            lambda e: _is_truth(e) and _speed(e) >= FAULT_SPEED_MPS,
            after_ns=after_ns,
            timeout_s=5.0,
        )
        assert fast is not None, f"the robot never reached {FAULT_SPEED_MPS} m/s\n{self.logs()}"
        return fast

    def driving_again(self, after_ns: int) -> dict[str, Any] | None:
        return self.heard.wait_for(
            lambda e: _is_truth(e) and _speed(e) >= MOVING_MPS, after_ns=after_ns, timeout_s=5.0
        )


@contextmanager
def two_host_stack(tmp_path: Path, wiring: Wiring) -> Iterator[TwoHostStack]:
    """The stack over two namespaces, wired as ``wiring`` says, stopped on exit."""
    problem = _netns_problem()
    if problem is not None:
        pytest.skip(problem)
    from services.launcher.stack_endpoints import free_port

    from .conftest import long_crossroad

    scenario_path = tmp_path / "crossroad_long.toml"
    scenario = long_crossroad(scenario_path)
    if wiring.insecure:
        key_file = tmp_path / "command.key"
        new_key_file(key_file)
        trust = ["--insecure"]
        monitor_trust: list[str] = []
    else:
        # One folder for both hosts, as `pvonav keys` makes one to copy to each machine.
        credentials = make_credentials(tmp_path / "credentials")
        key_file = credentials / "command.key"
        trust = ["--credentials", str(credentials)]
        monitor_trust = trust
    keys = Keys(prefix=f"t{uuid.uuid4().hex[:8]}", robot="r0")
    local = f"tcp/127.0.0.1:{free_port()}"  # A's loopback
    remote = f"tcp/{ADDRESS_A}:{free_port()}"  # A's end of the veth
    processes = Processes(tmp_path)
    heard = Heard()
    with two_hosts() as hosts:
        try:
            router_listen = [local] if wiring.relay else [local, remote]
            router_argv = _argv(
                "router", keys=keys, mode="router", trust=trust, listen=router_listen
            )
            stack = TwoHostStack(
                hosts=hosts,
                processes=processes,
                heard=heard,
                keys=keys,
                router_argv=router_argv,
                relay=None,
                supervisor_config=load_config_file(
                    SupervisorConfig, DEPLOY_SERVICES / "supervisor.toml"
                ),
                step_s=scenario.planner.step_s,
            )
            stack.start_router()
            monitor = processes.start(
                "monitor",
                ns=hosts.a,
                argv=[
                    sys.executable, "-m", "tests.system.test_network_faults",
                    "--connect", local, "--prefix", keys.prefix, "--robot", keys.robot,
                    "--command-key-file", str(key_file), *monitor_trust,
                ],
                stdout_pipe=True,
            )  # fmt: skip
            assert monitor.stdout is not None
            threading.Thread(target=heard.read, args=(monitor.stdout,), daemon=True).start()
            ready = heard.wait_for(
                lambda e: e["kind"] == "ready", after_ns=0, timeout_s=MONITOR_START_TIMEOUT_S
            )
            assert ready is not None, f"the monitor did not start\n{processes.logs()}"
            planner_connect = remote
            if wiring.relay:
                # The relay takes a free port on A's veth address and relays to the router.
                stack.relay = RelayControl(
                    processes,
                    ns=hosts.a,
                    listen=f"{ADDRESS_A}:0",
                    target=local.removeprefix("tcp/"),
                )
                stack.relay.set(delay_ms=MODERATE_DELAY_MS, jitter_ms=MODERATE_JITTER_MS)
                planner_connect = f"tcp/{ADDRESS_A}:{stack.relay.port}"
            requires = list(itertools.chain.from_iterable(("--require", s) for s in wiring.require))
            supervisor_extra = [
                "--command-key-file", str(key_file), *requires,
                "--step-s", repr(scenario.planner.step_s),
            ]  # fmt: skip
            sensor_sim_extra = [
                "--scenario", str(scenario_path), "--input", "perfect", "--clock", "realtime",
                "--command-key-file", str(key_file),
            ]  # fmt: skip
            for name, extra in (("supervisor", supervisor_extra), ("sensor_sim", sensor_sim_extra)):
                if wiring.insecure:  # peers, meshed on A's loopback
                    argv = _argv(
                        name, keys=keys, mode="peer", trust=trust, connect=[local],
                        listen=["tcp/127.0.0.1:0"], extra=extra,
                    )  # fmt: skip
                else:
                    argv = _argv(
                        name, keys=keys, mode="client", trust=trust, connect=[local], extra=extra
                    )
                processes.start(name, ns=hosts.a, argv=argv)
            planner_listen = [f"tcp/{ADDRESS_B}:0"] if wiring.planner_mode == "peer" else []
            planner_argv = _argv(
                "pvo_planner",
                keys=keys,
                mode=wiring.planner_mode,
                trust=trust,
                connect=[planner_connect],
                listen=planner_listen,
                extra=["--scenario", str(scenario_path)],
            )
            if wiring.planner_env:
                planner_argv = ["env", *wiring.planner_env, *planner_argv]
            processes.start("pvo_planner", ns=hosts.b, argv=planner_argv)
            yield stack
        finally:
            processes.stop_all()


# --- checks shared by the faults ------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Episode:
    """One fault and the recovery from it, as the monitor heard them.

    Attributes:
        start_ns: when the fault was injected (monotonic).
        speed_mps: the robot's speed then (the last truth before it).
        brake: the first braking command after it (None: never).
        last_proposal: the last proposal heard before that command.
        at_rest: the first truth at rest after it.
        held: the event ``hold`` waited for once at rest (None: not asked, or never came).
        end_ns: when the fault was removed (monotonic).
        end_wall_ns: the same instant on the wall clock.
        resumed: the first forwarding command after ``end_ns``.
        driving: the first truth at speed after ``resumed``.
    """

    start_ns: int
    speed_mps: float
    brake: dict[str, Any] | None
    last_proposal: dict[str, Any] | None
    at_rest: dict[str, Any] | None
    held: dict[str, Any] | None
    end_ns: int
    end_wall_ns: int
    resumed: dict[str, Any] | None
    driving: dict[str, Any] | None

    def figures(self) -> dict[str, object]:
        def s(a: dict[str, Any] | int | None, b: int | dict[str, Any] | None) -> float | None:
            if a is None or b is None:
                return None
            a_ns = a if isinstance(a, int) else a["t_ns"]
            b_ns = b if isinstance(b, int) else b["t_ns"]
            return round((a_ns - b_ns) / 1e9, 3)

        return {
            "speed_at_fault_mps": round(self.speed_mps, 2),
            "brake_after_fault_s": s(self.brake, self.start_ns),
            "brake_after_last_proposal_s": s(self.brake, self.last_proposal),
            "brake_reason": None if self.brake is None else self.brake["reason"],
            "at_rest_after_brake_s": s(self.at_rest, self.brake),
            "resume_after_fault_end_s": s(self.resumed, self.end_ns),
            "driving_after_fault_end_s": s(self.driving, self.end_ns),
        }


def run_episode(
    stack: TwoHostStack,
    *,
    inject: Callable[[], int],
    remove: Callable[[], int],
    brake_timeout_s: float,
    hold: Callable[[dict[str, Any]], bool] | None = None,
    hold_timeout_s: float = 5.0,
) -> Episode:
    """Inject a fault while the robot drives, keep it until the robot rests (and, with
    ``hold``, until an event satisfying it is heard), then remove it.

    ``inject`` and ``remove`` do it and return the monotonic ns at which it took effect.
    """
    heard = stack.heard
    start_ns = inject()
    truths = heard.between("truth", 0, start_ns)
    brake = heard.wait_for(
        lambda e: _is_command(e) and e["braking"], after_ns=start_ns, timeout_s=brake_timeout_s
    )
    last_proposal = at_rest = held = None
    if brake is not None:
        before = heard.between("proposal", 0, brake["t_ns"])
        last_proposal = before[-1] if before else None
        at_rest = heard.wait_for(
            lambda e: _is_truth(e) and _speed(e) <= AT_REST_MPS,
            after_ns=brake["t_ns"],
            timeout_s=REST_DEADLINE_S,
        )
    if at_rest is not None and hold is not None:
        held = heard.wait_for(hold, after_ns=at_rest["t_ns"], timeout_s=hold_timeout_s)
    end_ns = remove()
    end_wall_ns = stack.wall_at(end_ns)
    resumed = heard.wait_for(_forwarding, after_ns=end_ns, timeout_s=RESUME_DEADLINE_S)
    driving = None if resumed is None else stack.driving_again(resumed["t_ns"])
    return Episode(
        start_ns=start_ns,
        speed_mps=_speed(truths[-1]) if truths else 0.0,
        brake=brake,
        last_proposal=last_proposal,
        at_rest=at_rest,
        held=held,
        end_ns=end_ns,
        end_wall_ns=end_wall_ns,
        resumed=resumed,
        driving=driving,
    )


def check_brake(
    stack: TwoHostStack,
    episode: Episode,
    *,
    reasons: Sequence[str],
    deadline_after_fault_s: float,
    proposal_watchdog: bool = True,
) -> None:
    """Braked within its deadline for one of ``reasons``; at rest; braking only until resumed.

    With ``proposal_watchdog`` the fault stops proposals, so the brake also comes within
    the proposal deadline of the last proposal heard.
    """
    run = episode
    logs = stack.logs()
    timeout_s = stack.supervisor_config.proposal_timeout_s
    assert run.brake is not None, f"no braking command after the fault\n{logs}"
    assert run.brake["reason"] in reasons, run.brake
    brake_s = (run.brake["t_ns"] - run.start_ns) / 1e9
    assert brake_s <= deadline_after_fault_s + BRAKE_SLACK_S, (
        f"braked {brake_s:.2f} s after the fault"
    )
    assert run.last_proposal is not None, "no proposal before the brake"
    if proposal_watchdog:
        late_s = (run.brake["t_ns"] - run.last_proposal["t_ns"]) / 1e9
        assert late_s <= timeout_s + BRAKE_SLACK_S, f"braked {late_s:.2f} s after the last proposal"
    assert run.at_rest is not None, f"not at rest {REST_DEADLINE_S} s after the brake\n{logs}"
    end_ns = run.resumed["t_ns"] if run.resumed is not None else time.monotonic_ns()
    during = stack.heard.between("cmd", run.brake["t_ns"] - 1, end_ns - 1)
    assert all(e["braking"] for e in during), [e for e in during if not e["braking"]][:3]
    speeds = [_speed(e) for e in during]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds)), speeds
    assert speeds[-1] == 0.0
    rest = stack.heard.between("truth", run.at_rest["t_ns"] - 1, end_ns - 1)
    assert all(_speed(e) <= AT_REST_MPS for e in rest), rest[:3]


def check_resume(stack: TwoHostStack, episode: Episode, *, fresh_after_wall_ns: int) -> None:
    """Motion resumed, and only on ``resume_after_valid`` proposals made after
    ``fresh_after_wall_ns`` (by their stamps) and fresh when they arrived.

    The monitor may miss a proposal the supervisor got (both reconnect to a restarted
    router on their own schedule), so the proposals made are counted by ``seq`` from the
    first fresh one heard: the planner numbers each proposal it publishes.
    """
    run = episode
    config = stack.supervisor_config
    assert run.resumed is not None, f"motion never resumed\n{stack.logs()}"
    assert run.driving is not None, "commands resumed but the robot did not drive"
    proposals = stack.heard.between("proposal", run.end_ns, time.monotonic_ns())
    source_seq = run.resumed["source_seq"]
    forwarded = next((p for p in proposals if p["seq"] == source_seq), None)
    assert forwarded is not None, (run.resumed, proposals[:8])
    assert forwarded["stamp_ns"] >= fresh_after_wall_ns, "resumed on a proposal from before"
    max_age_s = config.max_stamp_age_s + ARRIVAL_SKEW_S
    assert abs(stack.age_s(forwarded)) <= max_age_s, forwarded
    fresh = [
        p
        for p in proposals
        if p["seq"] <= source_seq
        and p["stamp_ns"] >= fresh_after_wall_ns
        and abs(stack.age_s(p)) <= max_age_s
    ]
    made = source_seq - min(p["seq"] for p in fresh) + 1
    assert made >= config.resume_after_valid, (run.resumed, fresh)


# --- 1. latency and jitter ----------------------------------------------------------------------


def test_moderate_latency_drives_on_high_latency_and_stalls_brake_then_resume(
    tmp_path: Path,
) -> None:
    with two_host_stack(tmp_path, Wiring(relay=True)) as stack:
        relay = stack.relay
        assert relay is not None
        config = stack.supervisor_config
        moving = stack.wait_driving()
        window_end_ns = moving["t_ns"] + round(DRIVE_WINDOW_S * 1e9)
        stack.heard.wait_for(lambda e: e["t_ns"] > window_end_ns, after_ns=0, timeout_s=10.0)
        truths = stack.heard.between("truth", moving["t_ns"], window_end_ns)
        commands = stack.heard.between("cmd", moving["t_ns"], window_end_ns)
        proposals = stack.heard.between("proposal", moving["t_ns"], window_end_ns)
        ages_s = sorted(stack.age_s(p) for p in proposals)

        def set_delay(delay_ms: float, jitter_ms: float) -> int:
            return int(relay.set(delay_ms=delay_ms, jitter_ms=jitter_ms)["t_ns"])

        episode = run_episode(
            stack,
            inject=lambda: set_delay(HIGH_DELAY_MS, HIGH_JITTER_MS),
            remove=lambda: set_delay(MODERATE_DELAY_MS, MODERATE_JITTER_MS),
            brake_timeout_s=5.0,
            # The late proposals do come, and are refused: nothing resumes on them.
            hold=lambda e: e["kind"] == "proposal" and stack.age_s(e) > config.max_stamp_age_s,
        )
        high_reasons = sorted(
            {e["reason"] for e in stack.heard.between("state", episode.start_ns, episode.end_ns)}
        )
        assert episode.driving is not None, f"not driving after the high latency\n{stack.logs()}"
        stack.wait_at_speed(after_ns=episode.driving["t_ns"])
        # A stall towards the robot (TCP's answer to loss on the link): nothing for a while,
        # then a burst of what the planner proposed meanwhile, on the grids it still got.
        stall = run_episode(
            stack,
            inject=lambda: int(relay.set(direction="up", stalled=True)["t_ns"]),
            remove=lambda: int(relay.set(direction="up", stalled=False)["t_ns"]),
            brake_timeout_s=5.0,
        )
        burst = stack.heard.between("proposal", stall.end_ns, stall.end_ns + round(0.1e9))
        stats = {k: v for k, v in relay.stats().items() if k not in ("kind", "t_ns")}
        logs = stack.logs()

    distance_m = sum(
        _speed(a) * (b["t_ns"] - a["t_ns"]) / 1e9 for a, b in itertools.pairwise(truths)
    )
    figures: dict[str, object] = {
        "moderate_delay_ms": f"{MODERATE_DELAY_MS} ± {MODERATE_JITTER_MS}",
        "high_delay_ms": f"{HIGH_DELAY_MS} ± {HIGH_JITTER_MS}",
        "window_s": DRIVE_WINDOW_S,
        "window_brakes": sum(c["braking"] for c in commands),
        "window_mean_speed_mps": round(distance_m / DRIVE_WINDOW_S, 2),
        "proposal_age_ms_p50_max": [
            round(statistics.median(ages_s) * 1e3, 1),
            round(ages_s[-1] * 1e3, 1),
        ],
        "relay": stats,
        "high": {**episode.figures(), "supervisor_reasons": high_reasons},
        "stall": {
            **stall.figures(),
            "burst_proposals": len(burst),
            "burst_ages_ms": [round(stack.age_s(p) * 1e3) for p in burst],
        },
    }
    _report("latency", figures)

    # Moderate latency: it drives, no brake, proposals arrive as late as the link makes them.
    assert commands and truths, logs
    assert not any(c["braking"] for c in commands), [c for c in commands if c["braking"]][:3]
    assert distance_m / DRIVE_WINDOW_S >= MIN_MEAN_SPEED_MPS, figures
    assert statistics.median(ages_s) >= (MODERATE_DELAY_MS - MODERATE_JITTER_MS) / 1e3
    assert ages_s[-1] <= config.max_stamp_age_s, figures
    # High latency: proposals stop coming in time; the watchdog brakes.
    check_brake(
        stack,
        episode,
        reasons=("proposal_timeout", "invalid_proposal:stamp_too_old"),
        deadline_after_fault_s=(MODERATE_DELAY_MS + MODERATE_JITTER_MS) / 1e3
        + config.proposal_timeout_s,
    )
    assert episode.held is not None, "no late proposal arrived while the latency was high"
    # Back to moderate: what was held under the high delay arrives stale and is refused.
    check_resume(stack, episode, fresh_after_wall_ns=episode.end_wall_ns)
    # The stall: the watchdog brakes; the burst after it is mostly stale, none of that is
    # forwarded, and motion resumes on proposals fresh when they came.
    check_brake(
        stack,
        stall,
        reasons=("proposal_timeout",),
        deadline_after_fault_s=config.proposal_timeout_s,
    )
    assert any(stack.age_s(p) > config.max_stamp_age_s for p in burst), figures
    max_age_ns = round(config.max_stamp_age_s * 1e9)
    check_resume(stack, stall, fresh_after_wall_ns=stall.end_wall_ns - max_age_ns)


def test_latency_towards_the_planner_only_brakes_then_resumes(tmp_path: Path) -> None:
    """The link slow one way: grids (A to B) 800 ms late, proposals (B to A) on time.

    A narrow link delays the bulky direction: a grid is up to 1.36 MiB, a proposal
    a few hundred bytes. The proposals then arrive fresh by their stamps, but each
    was planned on a grid 0.8 s old, older than the supervisor's ``grid_timeout_s``
    allows "the grid the planner works on" to be.
    """
    with two_host_stack(tmp_path, Wiring(relay=True)) as stack:
        relay = stack.relay
        assert relay is not None
        config = stack.supervisor_config
        stack.wait_driving()
        hold_until_ns = [0]

        def slow_down() -> int:
            slowed_ns = int(relay.set(direction="down", delay_ms=HIGH_DELAY_MS)["t_ns"])
            hold_until_ns[0] = slowed_ns + round(ONE_WAY_HOLD_S * 1e9)
            return slowed_ns

        episode = run_episode(
            stack,
            inject=slow_down,
            remove=lambda: int(relay.set(direction="down", delay_ms=MODERATE_DELAY_MS)["t_ns"]),
            brake_timeout_s=5.0,
            # Slow long enough for proposals planned on late grids to come, if any do.
            hold=lambda e: e["t_ns"] >= hold_until_ns[0],
        )
        end_ns = time.monotonic_ns()
    by_seq = {p["seq"]: p for p in stack.heard.between("proposal", episode.start_ns, end_ns)}
    forwarded = [
        by_seq[c["source_seq"]]
        for c in stack.heard.between("cmd", episode.start_ns, end_ns)
        if not c["braking"] and c["source_seq"] in by_seq
    ]
    input_ages_s = [stack.input_age_s(p) for p in forwarded]
    figures = {
        **episode.figures(),
        "forwarded_input_age_ms_max": round(max(input_ages_s, default=0.0) * 1e3),
        "proposal_input_age_ms_max": round(
            max((stack.input_age_s(p) for p in by_seq.values()), default=0.0) * 1e3
        ),
    }
    _report("latency towards the planner only", figures)
    # Never forwarded a proposal planned on inputs older than the grid deadline.
    assert max(input_ages_s, default=0.0) <= config.grid_timeout_s + ARRIVAL_SKEW_S, (
        f"forwarded proposals planned on grids up to {max(input_ages_s):.2f} s old"
    )
    # Grids already at the planner when the link slowed are still planned on and answered.
    check_brake(
        stack,
        episode,
        reasons=("proposal_timeout", "invalid_proposal:input_too_old"),
        deadline_after_fault_s=stack.step_s
        + (MODERATE_DELAY_MS + MODERATE_JITTER_MS) / 1e3
        + config.proposal_timeout_s,
    )
    check_resume(stack, episode, fresh_after_wall_ns=episode.end_wall_ns)


# --- 2. a router restart ---------------------------------------------------------------------


def _restart_router(stack: TwoHostStack) -> int:
    restarted_ns = time.monotonic_ns()
    stack.start_router()
    return restarted_ns


def _alive(service: str, *, alive: bool) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e["kind"] == "alive" and e["service"] == service and e["alive"] is alive


def test_router_restart_with_the_planner_a_client_brakes_then_resumes(tmp_path: Path) -> None:
    """The README's machines apart, every session a client of the router: its loss is every
    link's at once, so nothing is heard until it is back. The supervisor brakes within its
    deadline all the same (its log: its commands reach nobody), the simulator's dead-man
    stops the robot (its log), and once the router is back on the same endpoints, with the
    same credentials, the sessions reconnect by themselves: the robot is found at rest,
    held there, and motion resumes only on proposals made after the router came back."""
    from .conftest import SIM_CONFIG, fault_lines, log_time_ns, supervisor_stops, wait_until

    with two_host_stack(tmp_path, Wiring(planner_mode="client")) as stack:
        config, heard, log_dir = stack.supervisor_config, stack.heard, stack.processes.log_dir
        stack.wait_driving()
        truths = heard.between("truth", 0, time.monotonic_ns())
        killed_ns = stack.kill_router()
        killed_wall_ns = stack.wall_at(killed_ns)

        def stops() -> list[dict[str, str]]:
            lines = supervisor_stops(log_dir / "supervisor.log")
            return [line for line in lines if int(line["wall_ns"]) >= killed_wall_ns]

        def deadman() -> list[dict[str, str | None]]:
            lines = fault_lines(log_dir / "sensor_sim.log", cause="deadman")
            # logging's asctime has ms: a line of the kill's millisecond counts
            return [f for f in lines if log_time_ns(str(f["time"])) >= killed_wall_ns - 10**6]

        wait_until(lambda: bool(stops() and deadman()), timeout_s=REST_DEADLINE_S, poll_s=0.05)
        stop_lines, deadman_lines = stops(), deadman()
        restarted_ns = _restart_router(stack)
        at_rest = heard.wait_for(
            lambda e: _is_truth(e) and _speed(e) <= AT_REST_MPS,
            after_ns=restarted_ns,
            timeout_s=RESUME_DEADLINE_S,
        )
        resumed = heard.wait_for(_forwarding, after_ns=restarted_ns, timeout_s=RESUME_DEADLINE_S)
        driving = None if resumed is None else stack.driving_again(resumed["t_ns"])
        back = heard.wait_for(
            _alive("pvo_planner", alive=True), after_ns=restarted_ns, timeout_s=0.0
        )
        first_proposal = heard.wait_for(
            lambda e: e["kind"] == "proposal", after_ns=restarted_ns, timeout_s=0.0
        )
        end_ns = time.monotonic_ns() if resumed is None else resumed["t_ns"]
        # (one sent as the router died may still land: in flight at the kill)
        heard_down = heard.between("cmd", killed_ns + round(ARRIVAL_SKEW_S * 1e9), restarted_ns)
        held_commands = heard.between("cmd", restarted_ns, end_ns - 1)
        held_truths = heard.between("truth", restarted_ns, end_ns - 1)
        logs = stack.logs()

    def since_kill_s(wall_ns: int) -> float:
        return round((wall_ns - killed_wall_ns) / 1e9, 3)

    first_stop = stop_lines[0] if stop_lines else None
    first_deadman = deadman_lines[0] if deadman_lines else None
    deadman_wall_ns = None if first_deadman is None else log_time_ns(str(first_deadman["time"]))
    figures = {
        "speed_at_fault_mps": round(_speed(truths[-1]), 2) if truths else None,
        "supervisor_stop_after_kill_s": None
        if first_stop is None
        else since_kill_s(int(first_stop["wall_ns"])),
        "supervisor_stop_causes": [line["cause"] for line in stop_lines],
        "deadman_after_kill_s": None if deadman_wall_ns is None else since_kill_s(deadman_wall_ns),
        "planner_back_after_restart_s": None
        if back is None
        else round((back["t_ns"] - restarted_ns) / 1e9, 3),
        "first_proposal_after_restart_s": None
        if first_proposal is None
        else round((first_proposal["t_ns"] - restarted_ns) / 1e9, 3),
        "resume_after_restart_s": None
        if resumed is None
        else round((resumed["t_ns"] - restarted_ns) / 1e9, 3),
    }
    _report("router restart, every session a client", figures)
    # The supervisor's own decision, within its deadline, on the loss of its inputs.
    assert first_stop is not None, f"the supervisor logged no stop after the kill\n{logs}"
    assert first_stop["state"] == "braking", stop_lines
    assert (
        int(first_stop["wall_ns"]) - killed_wall_ns
        <= (config.proposal_timeout_s + BRAKE_SLACK_S) * 1e9
    ), figures
    # No command reached anyone meanwhile: the robot stopped by itself, in time.
    assert not heard_down, heard_down[:3]
    assert deadman_wall_ns is not None, f"no 'fault deadman' in sensor_sim.log\n{logs}"
    deadman_s = (deadman_wall_ns - killed_wall_ns) / 1e9
    assert deadman_s <= SIM_CONFIG.deadman_timeout_s + stack.step_s + BRAKE_SLACK_S, figures
    # Back: at rest, held there by braking commands, until fresh proposals.
    assert at_rest is not None, f"the robot was not found at rest after the restart\n{logs}"
    assert all(e["braking"] for e in held_commands), held_commands[:3]
    moving = [e for e in held_truths if e["t_ns"] >= at_rest["t_ns"] and _speed(e) > AT_REST_MPS]
    assert not moving, moving[:3]
    episode = Episode(
        start_ns=killed_ns,
        speed_mps=_speed(truths[-1]) if truths else 0.0,
        brake=None,
        last_proposal=None,
        at_rest=at_rest,
        held=None,
        end_ns=restarted_ns,
        end_wall_ns=stack.wall_at(restarted_ns),
        resumed=resumed,
        driving=driving,
    )
    check_resume(stack, episode, fresh_after_wall_ns=episode.end_wall_ns)


def test_router_loss_in_a_peer_mesh_is_not_a_fault_today(tmp_path: Path) -> None:
    """``test_network``'s old wiring, every process ``--insecure``: the planner a peer
    listening on B's veth, so A's peers reach it directly. The router goes, every input
    stays fresh over the direct links, and the supervisor, which does not require the
    router, keeps forwarding. (With credentials there is no such mesh: every session is a
    client of the router, whose loss is then every link's.)"""
    with two_host_stack(tmp_path, Wiring(planner_mode="peer", insecure=True)) as stack:
        config = stack.supervisor_config
        stack.wait_driving()
        killed_ns = stack.kill_router()
        lost = stack.heard.wait_for(
            _alive("router", alive=False), after_ns=killed_ns, timeout_s=LEASE_DEADLINE_S
        )
        # Down until a proposal comes MESH_OUTAGE_S into the outage, or it is clear none will.
        late = stack.heard.wait_for(
            lambda e: e["kind"] == "proposal" and e["t_ns"] - killed_ns >= MESH_OUTAGE_S * 1e9,
            after_ns=killed_ns,
            timeout_s=MESH_OUTAGE_S + 2.0,
        )
        restarted_ns = _restart_router(stack)
        back = stack.heard.wait_for(
            _alive("router", alive=True), after_ns=restarted_ns, timeout_s=RESUME_DEADLINE_S
        )
        end_ns = time.monotonic_ns() if back is None else back["t_ns"]
        commands = stack.heard.between("cmd", killed_ns, end_ns)
        proposals = stack.heard.between("proposal", killed_ns, end_ns)
        truths = stack.heard.between("truth", killed_ns, end_ns)
    ages_s = sorted(stack.age_s(p) for p in proposals)
    figures = {
        "router_liveliness_lost_after_kill_s": None
        if lost is None
        else round((lost["t_ns"] - killed_ns) / 1e9, 3),
        "outage_s": round((restarted_ns - killed_ns) / 1e9, 3),
        "router_back_after_restart_s": None
        if back is None
        else round((back["t_ns"] - restarted_ns) / 1e9, 3),
        "braking_commands": sum(c["braking"] for c in commands),
        "proposals_heard": len(proposals),
        "proposal_age_ms_max": round(ages_s[-1] * 1e3, 1) if ages_s else None,
        "min_speed_mps": round(min(_speed(t) for t in truths), 2) if truths else None,
    }
    _report("router loss, peer mesh, supervisor as shipped", figures)
    assert lost is not None, "the router's liveliness did not go"
    assert late is not None, f"proposals stopped with the router\n{stack.logs()}"
    assert back is not None, "the router did not come back"
    assert commands and not any(c["braking"] for c in commands), figures
    assert ages_s[-1] <= config.max_stamp_age_s, figures
    assert min(_speed(t) for t in truths) >= MOVING_MPS, figures


def test_router_loss_in_a_peer_mesh_brakes_when_the_router_is_required(tmp_path: Path) -> None:
    """The same mesh with the supervisor started ``--require router``: the router's
    liveliness is then an input like the planner's, its loss a fault."""
    wiring = Wiring(
        planner_mode="peer", require=("sensor_sim", "pvo_planner", "router"), insecure=True
    )
    with two_host_stack(tmp_path, wiring) as stack:
        stack.wait_driving()
        episode = run_episode(
            stack,
            inject=stack.kill_router,
            remove=lambda: _restart_router(stack),
            brake_timeout_s=5.0,
        )
        back = stack.heard.wait_for(
            _alive("router", alive=True), after_ns=episode.end_ns, timeout_s=0.0
        )
    figures = {
        **episode.figures(),
        "router_back_after_restart_s": None
        if back is None
        else round((back["t_ns"] - episode.end_ns) / 1e9, 3),
    }
    _report("router loss, peer mesh, --require router", figures)
    check_brake(
        stack,
        episode,
        reasons=("liveliness_lost:router",),
        deadline_after_fault_s=stack.supervisor_config.command_period_s,
        # It brakes on the token, not for want of proposals: they keep coming.
        proposal_watchdog=False,
    )
    assert back is not None, "the router did not come back"
    check_resume(stack, episode, fresh_after_wall_ns=episode.end_wall_ns)


# --- 3. a jump of B's wall clock --------------------------------------------------------------


def _faketime_library() -> Path | None:
    """libfaketime's preload library: the ``libfaketime`` package's, else Debian's."""
    spec = importlib.util.find_spec("libfaketime")
    for location in (spec.submodule_search_locations or []) if spec else []:
        library = Path(location) / "vendor" / "libfaketime" / "src" / "libfaketime.so.1"
        if library.is_file():
            return library
    return next(iter(sorted(Path("/usr/lib").glob("*/faketime/libfaketime.so.1"))), None)


def _set_clock_offset(path: Path, offset_s: int) -> int:
    """Write libfaketime's offset (``+5``: 5 s ahead) atomically; the monotonic ns of it."""
    staged = path.with_suffix(".new")
    staged.write_text(f"{offset_s:+d}\n")
    os.replace(staged, path)
    return time.monotonic_ns()


def test_a_jump_of_the_planner_hosts_wall_clock_brakes_then_resumes(tmp_path: Path) -> None:
    library = _faketime_library()
    if library is None:
        pytest.skip("needs libfaketime (pip install libfaketime, or Debian's libfaketime)")
    offset_file = tmp_path / "b_clock_offset"
    _set_clock_offset(offset_file, 0)
    env = (
        f"LD_PRELOAD={library}",
        f"FAKETIME_TIMESTAMP_FILE={offset_file}",
        "FAKETIME_CACHE_DURATION=0",  # re-read the file every (real) second
        "FAKETIME_DONT_FAKE_MONOTONIC=1",  # deadlines, leases and pacing keep the real time
    )
    with two_host_stack(tmp_path, Wiring(planner_mode="client", planner_env=env)) as stack:
        config = stack.supervisor_config
        stack.wait_driving()
        ahead = run_episode(
            stack,
            inject=lambda: _set_clock_offset(offset_file, round(CLOCK_JUMP_S)),
            remove=lambda: _set_clock_offset(offset_file, 0),
            brake_timeout_s=FAKETIME_REREAD_S + 5.0,
        )
        assert ahead.driving is not None, f"not driving after the forward jump\n{stack.logs()}"
        stack.wait_at_speed(after_ns=ahead.driving["t_ns"])

        def skewed(e: dict[str, Any]) -> bool:
            return e["kind"] == "proposal" and stack.age_s(e) > config.max_stamp_age_s

        behind = run_episode(
            stack,
            inject=lambda: _set_clock_offset(offset_file, -round(CLOCK_JUMP_S)),
            remove=lambda: _set_clock_offset(offset_file, 0),
            brake_timeout_s=FAKETIME_REREAD_S + 5.0,
        )
        first_skewed = stack.heard.wait_for(skewed, after_ns=behind.start_ns, timeout_s=0.0)
        states = stack.heard.between("state", ahead.start_ns, time.monotonic_ns())
        planner_log = stack.processes.log_dir.joinpath("pvo_planner.log").read_text()
    figures = {
        "jump_s": CLOCK_JUMP_S,
        "forward": ahead.figures(),
        "backward": {
            **behind.figures(),
            "brake_after_first_skewed_proposal_s": None
            if first_skewed is None or behind.brake is None
            else round((behind.brake["t_ns"] - first_skewed["t_ns"]) / 1e9, 3),
            "skewed_proposal_age_s": None
            if first_skewed is None
            else round(stack.age_s(first_skewed), 3),
        },
        "supervisor_reasons": sorted({s["reason"] for s in states}),
        "planner_refused_stale_grids": "stale grid" in planner_log,
        "planner_refused_grids_from_ahead": AHEAD_OF_ITS_CLOCK in planner_log,
    }
    _report("clock jump on the planner's host", figures)

    # 5 s ahead: the planner finds every grid 5 s old and refuses it; proposals stop.
    check_brake(
        stack,
        ahead,
        reasons=("proposal_timeout", "invalid_proposal:stamp_from_future"),
        deadline_after_fault_s=FAKETIME_REREAD_S + config.proposal_timeout_s,
    )
    assert "stale grid" in planner_log, "the planner did not say why it stopped proposing"
    check_resume(stack, ahead, fresh_after_wall_ns=ahead.end_wall_ns)
    # 5 s behind: every grid is sealed 5 s ahead of the planner's clock, and its envelope
    # refuses them (a seal stamped far ahead would lock its producer out); proposals stop,
    # but for one planned on a grid it had already, 5 s old by the supervisor's clock and
    # refused at once.
    check_brake(
        stack,
        behind,
        reasons=("invalid_proposal:stamp_too_old", "proposal_timeout"),
        deadline_after_fault_s=FAKETIME_REREAD_S + config.proposal_timeout_s,
    )
    assert AHEAD_OF_ITS_CLOCK in planner_log, "the planner did not say why it stopped proposing"
    assert behind.brake is not None
    if first_skewed is not None:
        refused_s = (behind.brake["t_ns"] - first_skewed["t_ns"]) / 1e9
        assert refused_s <= config.command_period_s + BRAKE_SLACK_S, figures
    check_resume(stack, behind, fresh_after_wall_ns=behind.end_wall_ns)


# --- the monitor (this file run as a module, inside namespace A) --------------------------------


def _monitor(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(description="print what the stack says, as JSON lines")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--command-key-file", type=Path, required=True)
    parser.add_argument(
        "--credentials", type=Path, help="listen as the observer identity (else a plain peer)"
    )
    args = parser.parse_args(argv)
    keys = Keys(prefix=args.prefix, robot=args.robot)
    verifier = CommandVerifier(load_key(args.command_key_file), key_expr=keys.cmd_vel)
    lock = threading.Lock()

    def emit(kind: str, **fields: object) -> None:
        stamp = {"t_ns": time.monotonic_ns(), "w_ns": time.time_ns()}
        line = json.dumps({"kind": kind, **stamp, **fields}) + "\n"
        with lock, suppress(BrokenPipeError):
            sys.stdout.write(line)
            sys.stdout.flush()

    def on_command(sample: Sample) -> None:
        try:
            twist = decode(Twist, verifier.open(sample.payload).payload)
        except (AuthError, CodecError) as error:
            emit("refused", key=sample.key, error=str(error))
            return
        emit(
            "cmd", seq=twist.seq, source_seq=twist.source_seq, braking=twist.braking,
            v=list(twist.linear_mps[:2]), reason=twist.reason,
        )  # fmt: skip

    def on_truth(sample: Sample) -> None:
        truth = decode(GroundTruth, sample.payload)
        emit(
            "truth", step=truth.step, v=list(truth.robot_velocity_mps),
            p=list(truth.robot_position_m), done=truth.done,
        )  # fmt: skip

    def on_proposal(sample: Sample) -> None:
        p = decode(Proposal, sample.payload)
        emit(
            "proposal", seq=p.seq, stamp_ns=p.stamp_ns, scan_stamp_ns=p.scan_stamp_ns,
            braking=p.braking,
        )  # fmt: skip

    def on_state(sample: Sample) -> None:
        s = decode(SupervisorState, sample.payload)
        emit("state", state=s.state, reason=s.reason)

    def on_alive(key: str, alive: bool) -> None:
        emit("alive", service=keys.service_of(key), alive=alive)

    def on_refused(key: str, error: Exception) -> None:  # a seal that does not verify
        emit("refused", key=key, error=str(error))

    stop = threading.Event()
    with (
        StopSignals(stop),
        _monitor_bus(args.connect, keys, args.credentials, on_refused=on_refused) as bus,
        bus.subscribe(keys.cmd_vel, on_command),
        bus.subscribe(keys.ground_truth, on_truth),
        bus.subscribe(keys.proposal, on_proposal),
        bus.subscribe(keys.supervisor_state, on_state),
        bus.watch_liveliness(keys.liveliness_all, on_alive),
    ):
        emit("ready")
        stop.wait()
    return 0


def _monitor_bus(
    connect: str,
    keys: Keys,
    credentials: Path | None,
    *,
    on_refused: Callable[[str, Exception], None],
) -> Bus:
    """With ``credentials``: a client of the router as the observer, checking every seal
    (retried while the router, started beside it, is not up yet). Without: a peer meshed
    with A's other peers (an insecure stack), which hears them while the router is down and
    waits for a router that is not up yet instead of failing."""
    if credentials is None:
        options = ZenohOptions(mode="peer", connect=(connect,), listen=("tcp/127.0.0.1:0",))
        return ZenohBus(build_zenoh_config(options))
    found = load_credentials(credentials, "observer")
    options = ZenohOptions(
        mode="client",
        connect=(connect,),
        listen=(),
        settings=zenoh_settings(found, keys=keys, router=False),
    )
    deadline = time.monotonic() + MONITOR_CONNECT_TIMEOUT_S
    while True:
        try:
            inner = ZenohBus(build_zenoh_config(options))
        except BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
            continue
        return SecureBus(inner, found, keys, on_refused=on_refused)


if __name__ == "__main__":
    sys.exit(_monitor(sys.argv[1:]))
