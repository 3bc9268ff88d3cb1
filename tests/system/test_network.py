"""The planner on another host, and the link to it cut: the supervisor brakes, then resumes.

Two network namespaces, made by the test and joined by one veth pair, stand
for two machines. Namespace A holds the robot's side: a Zenoh router
process (listening on A's loopback and on its end of the veth), the
simulator, the supervisor and a monitor (a client of the router that prints
what it hears as JSON lines: this file, run as a module). Namespace B holds
the planner alone, a client of the router across the veth. Every non-loopback
address lives on the veth, inside the namespaces; deleting the namespaces at
the end deletes the veth with them.

Both hosts share one credentials folder (``make_credentials``, as ``pvonav
keys`` makes one to copy to each machine): the router authenticates every
session and applies its access control, each service joins as a client with
its own identity and seals what it publishes, and the monitor listens as the
``observer`` identity, checking each seal.

The run (realtime clock, perfect input, the crossroad without its discs so
the planner never brakes by itself): once the robot drives, B's end of the
veth goes down. Proposals stop coming; the supervisor must brake within its
proposal deadline and bring the robot to rest. The link stays down until
the Zenoh lease has expired and the supervisor has seen the planner's
liveliness go; then it comes back up. Motion must resume only on proposals
made after the link came back, and only after ``resume_after_valid`` of
them.

Needs root, ``ip netns`` (iproute2) and ``setpriv`` (util-linux); skipped otherwise, with
the reason.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pytest

# The monitor runs this file as a module: only light imports here (no torch), so that it
# is listening within a second; the test's own heavy imports are in the fixture.
from shared.auth import AuthError, load_key
from shared.bus import Sample, ZenohBus
from shared.command_gate import CommandVerifier
from shared.keys import Keys
from shared.messages import CodecError, GroundTruth, Proposal, SupervisorState, Twist, decode
from shared.scenario import load_scenario, scenario_to_dict
from shared.secure_bus import SecureBus
from shared.service import StopSignals
from shared.trust import load_credentials, make_credentials, zenoh_settings
from shared.zenoh_config import ZenohOptions, build_zenoh_config

from .netns import NamespacePair, in_namespace, namespace_pair, netns_problem

pytestmark = pytest.mark.system

REPO_ROOT = Path(__file__).resolve().parents[2]
DEPLOY_SERVICES = REPO_ROOT / "deploy" / "services"
ADDRESS_A = "10.213.0.1"  # on the veth inside namespace A only
ADDRESS_B = "10.213.0.2"  # inside namespace B only
START_TIMEOUT_S = 45.0  # four Python processes importing torch on two cores
MOVING_MPS = 0.4
AT_REST_MPS = 0.01
BRAKE_SLACK_S = 0.3  # a command tick, scheduling, the monitor's hop
REST_DEADLINE_S = 2.5  # braking from 2.5 m/s at 5 m/s^2, plus the simulator's steps
LEASE_DEADLINE_S = 10.0  # the 3 s lease, with margin
RESUME_DEADLINE_S = 20.0  # reconnection (retries up to 1 s apart) and three fresh proposals
STOP_GRACE_S = 3.0
MONITOR_START_TIMEOUT_S = 15.0
SETTLED_PROPOSALS = 3
CONNECT_RETRY_MS = 50  # the monitor's tries to reach the router while it starts


# --- namespaces ------------------------------------------------------------------------------

# The names test_network_faults and test_stack_split take from here.
TwoHosts = NamespacePair
_netns_problem = netns_problem


def two_hosts() -> AbstractContextManager[NamespacePair]:
    """Namespace ``a`` (the robot, ``ADDRESS_A``) and ``b`` (the planner, ``ADDRESS_B``)."""
    return namespace_pair(address_a=ADDRESS_A, address_b=ADDRESS_B)


# --- processes --------------------------------------------------------------------------------


class Processes:
    """Processes started inside a namespace; each dies with the test process too."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.popens: dict[str, subprocess.Popen[bytes]] = {}

    def start(
        self, name: str, *, ns: str, argv: Sequence[str], stdout_pipe: bool = False
    ) -> subprocess.Popen[bytes]:
        command = in_namespace(ns, argv)
        log = (self.log_dir / f"{name}.log").open("ab")
        try:
            popen = subprocess.Popen(
                command,
                cwd=REPO_ROOT,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if stdout_pipe else log,
                stderr=log,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )
        finally:
            log.close()
        self.popens[name] = popen
        return popen

    def stop_all(self) -> None:
        for popen in self.popens.values():
            if popen.poll() is None:
                popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for popen in self.popens.values():
            try:
                popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                popen.kill()
                popen.wait()

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.log_dir.glob("*.log"))
        )


def _service(
    name: str,
    *,
    keys: Keys,
    credentials: Path,
    connect: str | None = None,
    listen: Sequence[str] = (),
    extra: Sequence[str] = (),
) -> list[str]:
    """``python -m services.<name>`` with the shared credentials: the router (``connect``
    None) listening on ``listen``, any other a client of the router at ``connect``."""
    argv = [
        sys.executable, "-m", f"services.{name}", "--robot", keys.robot, "--prefix", keys.prefix,
        "--credentials", str(credentials),
    ]  # fmt: skip
    for endpoint in listen:
        argv += ["--listen", endpoint]
    if connect is not None:
        argv += ["--connect", connect, "--mode", "client"]
    config = DEPLOY_SERVICES / f"{name}.toml"
    if config.is_file():
        argv += ["--config", str(config)]
    return argv + list(extra)


# --- what the monitor heard --------------------------------------------------------------------


@dataclass(slots=True)
class Heard:
    """The monitor's JSON lines, read on a thread; ``t_ns`` is its monotonic arrival time."""

    events: list[dict[str, Any]] = field(default_factory=list, repr=False)
    cond: threading.Condition = field(default_factory=threading.Condition, repr=False)

    def read(self, stream: IO[bytes]) -> None:
        for line in stream:
            with suppress(ValueError):
                event = json.loads(line)
                with self.cond:
                    self.events.append(event)
                    self.cond.notify_all()

    def wait_for(
        self, predicate: Callable[[dict[str, Any]], bool], *, after_ns: int, timeout_s: float
    ) -> dict[str, Any] | None:
        """The first event after ``after_ns`` that satisfies ``predicate``, waiting up to
        ``timeout_s`` for it."""
        deadline = time.monotonic() + timeout_s

        def found() -> dict[str, Any] | None:
            return next((e for e in self.events if e["t_ns"] > after_ns and predicate(e)), None)

        with self.cond:
            while (event := found()) is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self.cond.wait(remaining)
            return event

    def between(self, kind: str, lo_ns: int, hi_ns: int) -> list[dict[str, Any]]:
        with self.cond:
            return [e for e in self.events if e["kind"] == kind and lo_ns < e["t_ns"] <= hi_ns]


def _speed(event: dict[str, Any]) -> float:
    return math.hypot(*event["v"])


def _is_truth(event: dict[str, Any]) -> bool:
    return bool(event["kind"] == "truth")


def _is_command(event: dict[str, Any]) -> bool:
    return bool(event["kind"] == "cmd")


def _forwarding(event: dict[str, Any]) -> bool:
    return _is_command(event) and not bool(event["braking"])


# --- the run ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class CutRun:
    """One run with the link cut and restored; the milestones the monitor saw (None: never)."""

    heard: Heard = field(repr=False)
    logs: str = field(repr=False)
    proposal_timeout_s: float
    resume_after_valid: int
    cut_ns: int
    brake: dict[str, Any] | None
    at_rest: dict[str, Any] | None
    lost: dict[str, Any] | None
    up_ns: int
    up_wall_ns: int
    resumed: dict[str, Any] | None
    driving: dict[str, Any] | None
    stopping_ns: int


@pytest.fixture(scope="module")
def cut_run(tmp_path_factory: pytest.TempPathFactory) -> CutRun:
    problem = _netns_problem()
    if problem is not None:
        pytest.skip(problem)
    from services.launcher.stack_endpoints import free_port
    from services.supervisor.config import SupervisorConfig
    from shared.config import load_config_file, toml_text

    tmp_path = tmp_path_factory.mktemp("network")
    supervisor_config = load_config_file(SupervisorConfig, DEPLOY_SERVICES / "supervisor.toml")
    data = scenario_to_dict(load_scenario("crossroad"))
    data.update(name="crossroad_without_discs", moving_obstacles=[])
    scenario_path = tmp_path / "crossroad_without_discs.toml"
    scenario_path.write_text(toml_text(data))
    step_s = load_scenario(scenario_path).planner.step_s
    # One folder for both hosts, as `pvonav keys` makes one to copy to each machine.
    credentials = make_credentials(tmp_path / "credentials")
    key_file = credentials / "command.key"
    keys = Keys(prefix=f"t{uuid.uuid4().hex[:8]}", robot="r0")
    local_port, veth_port = free_port(), free_port()
    local = f"tcp/127.0.0.1:{local_port}"  # A's loopback
    remote = f"tcp/{ADDRESS_A}:{veth_port}"  # A's end of the veth
    processes = Processes(tmp_path)
    heard = Heard()
    with two_hosts() as hosts:
        try:
            processes.start(
                "router",
                ns=hosts.a,
                argv=_service("router", keys=keys, credentials=credentials, listen=[local, remote]),
            )
            monitor = processes.start(
                "monitor",
                ns=hosts.a,
                argv=[
                    sys.executable, "-m", "tests.system.test_network", "--connect", local,
                    "--prefix", keys.prefix, "--robot", keys.robot,
                    "--command-key-file", str(key_file), "--credentials", str(credentials),
                ],
                stdout_pipe=True,
            )  # fmt: skip
            assert monitor.stdout is not None
            threading.Thread(target=heard.read, args=(monitor.stdout,), daemon=True).start()
            ready = heard.wait_for(
                lambda e: e["kind"] == "ready", after_ns=0, timeout_s=MONITOR_START_TIMEOUT_S
            )
            assert ready is not None, f"the monitor did not start\n{processes.logs()}"
            supervisor_extra = [
                "--command-key-file", str(key_file), "--require", "sensor_sim",
                "--require", "pvo_planner", "--step-s", repr(step_s),
            ]  # fmt: skip
            sensor_sim_extra = [
                "--scenario", str(scenario_path), "--input", "perfect", "--clock", "realtime",
                "--command-key-file", str(key_file),
            ]  # fmt: skip
            for name, extra in (("supervisor", supervisor_extra), ("sensor_sim", sensor_sim_extra)):
                argv = _service(
                    name, keys=keys, credentials=credentials, connect=local, extra=extra
                )
                processes.start(name, ns=hosts.a, argv=argv)
            planner_argv = _service(
                "pvo_planner",
                keys=keys,
                credentials=credentials,
                connect=remote,
                extra=["--scenario", str(scenario_path)],
            )
            processes.start("pvo_planner", ns=hosts.b, argv=planner_argv)

            # The supervisor forwards the planner's proposals and the robot follows; a few
            # proposals first, so that the planner is past its slow first steps.
            forwarding = heard.wait_for(_forwarding, after_ns=0, timeout_s=START_TIMEOUT_S)
            assert forwarding is not None, f"no proposal was forwarded\n{processes.logs()}"
            settled = heard.wait_for(
                lambda e: e["kind"] == "proposal" and e["seq"] >= SETTLED_PROPOSALS,
                after_ns=0,
                timeout_s=10.0,
            )
            assert settled is not None, f"the planner stalled\n{processes.logs()}"
            moving = heard.wait_for(
                lambda e: _is_truth(e) and _speed(e) >= MOVING_MPS,
                after_ns=settled["t_ns"],
                timeout_s=5.0,
            )
            assert moving is not None, f"the robot never drove\n{processes.logs()}"

            cut_ns = time.monotonic_ns()
            hosts.set_link(up=False)
            brake = heard.wait_for(
                lambda e: _is_command(e) and e["braking"], after_ns=cut_ns, timeout_s=5.0
            )
            at_rest = heard.wait_for(
                lambda e: _is_truth(e) and _speed(e) <= AT_REST_MPS,
                after_ns=cut_ns,
                timeout_s=REST_DEADLINE_S,
            )
            # Down past the lease: the planner's session is declared dead.
            lost = heard.wait_for(
                lambda e: e["kind"] == "state" and "liveliness_lost:pvo_planner" in e["reason"],
                after_ns=cut_ns,
                timeout_s=LEASE_DEADLINE_S,
            )

            up_ns, up_wall_ns = time.monotonic_ns(), time.time_ns()
            hosts.set_link(up=True)
            resumed = heard.wait_for(_forwarding, after_ns=up_ns, timeout_s=RESUME_DEADLINE_S)
            driving = None
            if resumed is not None:
                driving = heard.wait_for(
                    lambda e: _is_truth(e) and _speed(e) >= MOVING_MPS,
                    after_ns=resumed["t_ns"],
                    timeout_s=5.0,
                )
        finally:
            stopping_ns = time.monotonic_ns()
            processes.stop_all()
    return CutRun(
        heard=heard,
        logs=processes.logs(),
        proposal_timeout_s=supervisor_config.proposal_timeout_s,
        resume_after_valid=supervisor_config.resume_after_valid,
        cut_ns=cut_ns,
        brake=brake,
        at_rest=at_rest,
        lost=lost,
        up_ns=up_ns,
        up_wall_ns=up_wall_ns,
        resumed=resumed,
        driving=driving,
        stopping_ns=stopping_ns,
    )


# --- the tests -----------------------------------------------------------------------------------


def test_supervisor_brakes_within_its_deadline_when_the_planner_link_is_cut(
    cut_run: CutRun,
) -> None:
    run = cut_run
    assert run.brake is not None, f"no braking command after the cut\n{run.logs}"
    brake_s = (run.brake["t_ns"] - run.cut_ns) / 1e9
    assert brake_s <= run.proposal_timeout_s + BRAKE_SLACK_S, (
        f"braked {brake_s:.2f} s after the cut"
    )
    # The watchdog's deadline runs from the last proposal that got through.
    assert run.brake["reason"] == "proposal_timeout", run.brake
    before = run.heard.between("proposal", 0, run.brake["t_ns"])
    assert before, "no proposal before the brake"
    late_s = (run.brake["t_ns"] - before[-1]["t_ns"]) / 1e9
    assert late_s <= run.proposal_timeout_s + BRAKE_SLACK_S, (
        f"braked {late_s:.2f} s after the last proposal"
    )
    assert run.at_rest is not None, f"the robot was not at rest {REST_DEADLINE_S} s after the cut"
    assert run.lost is not None, "the planner's liveliness never went"
    # From the first braking command until motion resumes: braking only, never faster.
    end_ns = run.resumed["t_ns"] if run.resumed is not None else run.stopping_ns
    during = run.heard.between("cmd", run.brake["t_ns"] - 1, end_ns - 1)
    assert all(e["braking"] for e in during), [e for e in during if not e["braking"]][:3]
    speeds = [_speed(e) for e in during]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(speeds)), speeds
    assert speeds[-1] == 0.0
    rest = run.heard.between("truth", run.at_rest["t_ns"] - 1, end_ns - 1)
    assert all(_speed(e) <= AT_REST_MPS for e in rest), rest


def test_motion_resumes_only_on_proposals_made_after_the_link_is_back(cut_run: CutRun) -> None:
    run = cut_run
    assert run.resumed is not None, f"motion never resumed\n{run.logs}"
    assert run.driving is not None, "commands resumed but the robot did not drive"
    source_seq = run.resumed["source_seq"]
    proposals = run.heard.between("proposal", run.cut_ns, run.stopping_ns)
    forwarded = [p for p in proposals if p["seq"] == source_seq]
    assert forwarded, (run.resumed, proposals)
    assert forwarded[0]["stamp_ns"] >= run.up_wall_ns, "resumed on a proposal from before"
    fresh = [p for p in proposals if p["stamp_ns"] >= run.up_wall_ns and p["seq"] <= source_seq]
    assert len(fresh) >= run.resume_after_valid, (run.resumed, fresh)


# --- the monitor (this file run as a module, inside namespace A) --------------------------------


def _monitor(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(description="print what the stack says, as JSON lines")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--prefix", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--command-key-file", type=Path, required=True)
    parser.add_argument("--credentials", type=Path, required=True)
    parser.add_argument("--connect-timeout-s", type=float, default=10.0)
    args = parser.parse_args(argv)
    keys = Keys(prefix=args.prefix, robot=args.robot)
    credentials = load_credentials(args.credentials, "observer")
    verifier = CommandVerifier(load_key(args.command_key_file), key_expr=keys.cmd_vel)
    lock = threading.Lock()

    def emit(kind: str, arrived_ns: int, **fields: object) -> None:
        line = json.dumps({"kind": kind, "t_ns": arrived_ns, **fields}) + "\n"
        with lock, suppress(BrokenPipeError):
            sys.stdout.write(line)
            sys.stdout.flush()

    def on_command(sample: Sample) -> None:
        arrived_ns = time.monotonic_ns()
        try:
            twist = decode(Twist, verifier.open(sample.payload).payload)
        except (AuthError, CodecError) as error:
            emit("refused", arrived_ns, key=sample.key, error=str(error))
            return
        emit(
            "cmd", arrived_ns, seq=twist.seq, source_seq=twist.source_seq, scan_seq=twist.scan_seq,
            braking=twist.braking, v=list(twist.linear_mps[:2]), reason=twist.reason,
        )  # fmt: skip

    def on_truth(sample: Sample) -> None:
        arrived_ns = time.monotonic_ns()
        truth = decode(GroundTruth, sample.payload)
        emit("truth", arrived_ns, step=truth.step, v=list(truth.robot_velocity_mps))

    def on_proposal(sample: Sample) -> None:
        arrived_ns = time.monotonic_ns()
        p = decode(Proposal, sample.payload)
        emit("proposal", arrived_ns, seq=p.seq, stamp_ns=p.stamp_ns, braking=p.braking)

    def on_state(sample: Sample) -> None:
        arrived_ns = time.monotonic_ns()
        s = decode(SupervisorState, sample.payload)
        emit("state", arrived_ns, state=s.state, reason=s.reason)

    def on_refused(key: str, error: Exception) -> None:  # a seal that does not verify
        emit("refused", time.monotonic_ns(), key=key, error=str(error))

    stop = threading.Event()
    # The router starts beside us and a client fails at once without one (connect/timeout_ms
    # 0): here Zenoh's open waits for it instead, trying every CONNECT_RETRY_MS until the
    # deadline.
    connect_wait = (
        ("connect/timeout_ms", round(args.connect_timeout_s * 1000)),
        ("connect/exit_on_failure", True),
        (
            "connect/retry",
            {
                "period_init_ms": CONNECT_RETRY_MS,
                "period_max_ms": CONNECT_RETRY_MS,
                "period_increase_factor": 1.0,
            },
        ),
    )
    options = ZenohOptions(
        mode="client",
        connect=(args.connect,),
        listen=(),
        settings=(*zenoh_settings(credentials, keys=keys, router=False), *connect_wait),
    )
    bus = SecureBus(ZenohBus(build_zenoh_config(options)), credentials, keys, on_refused=on_refused)
    with (
        StopSignals(stop),
        bus,
        bus.subscribe(keys.cmd_vel, on_command),
        bus.subscribe(keys.ground_truth, on_truth),
        bus.subscribe(keys.proposal, on_proposal),
        bus.subscribe(keys.supervisor_state, on_state),
    ):
        emit("ready", time.monotonic_ns())
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(_monitor(sys.argv[1:]))
