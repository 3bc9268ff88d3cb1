"""Following one run of the stack: what the launcher hears (ground truth, proposals, stats,
the supervisor's state) and the run it makes of it (:func:`run_stack`, ``pvonav up``'s body).

:class:`StackRun.result` turns what was heard into the :class:`RunResult` the one-process
loop records, so a run over processes and ``pvonav run`` are compared field by field.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from services.launcher.closed_loop import InputMode, ObstacleRecord, RunResult, StepRecord
from services.launcher.stack import Stack, StackOptions
from shared.bus import Sample
from shared.messages import (
    CodecError,
    GroundTruth,
    Proposal,
    ServiceStats,
    SupervisorState,
    decode,
)
from shared.scenario import Scenario

__all__ = ["FINAL_STATS_S", "StackRun", "monitored", "run_stack"]

logger = logging.getLogger(__name__)


FINAL_STATS_S = 2.0
"""How long the launcher waits for the stopped services' final stats to reach it."""


@dataclass(slots=True)
class StackRun:
    """What the launcher saw of one run."""

    truths: dict[int, GroundTruth] = field(default_factory=dict)
    proposals: dict[int, Proposal] = field(default_factory=dict)  # by scan_seq
    stats: dict[str, ServiceStats] = field(default_factory=dict)
    supervisor_state: SupervisorState | None = None  # the latest heard
    done: threading.Event = field(default_factory=threading.Event)
    rejected: int = 0
    _stats_came: threading.Condition = field(default_factory=threading.Condition)

    def on_truth(self, sample: Sample) -> None:
        try:
            truth = decode(GroundTruth, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        self.truths[truth.step] = truth
        if truth.done:
            self.done.set()

    def on_proposal(self, sample: Sample) -> None:
        try:
            proposal = decode(Proposal, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        self.proposals.setdefault(proposal.scan_seq, proposal)

    def on_supervisor_state(self, sample: Sample) -> None:
        try:
            state = decode(SupervisorState, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        if self.supervisor_state is None or state.seq > self.supervisor_state.seq:
            self.supervisor_state = state

    def on_stats(self, sample: Sample) -> None:
        try:
            stats = decode(ServiceStats, sample.payload)
        except CodecError:
            self.rejected += 1
            return
        with self._stats_came:
            self.stats[stats.service] = stats
            self._stats_came.notify_all()

    def wait_final_stats(self, services: Sequence[str], *, timeout_s: float) -> bool:
        """Wait (up to ``timeout_s``) for each service's last report (``final``)."""
        deadline = time.monotonic() + timeout_s
        with self._stats_came:
            while not all((s := self.stats.get(name)) is not None and s.final for name in services):
                remaining_s = deadline - time.monotonic()
                if remaining_s <= 0:
                    return False
                self._stats_came.wait(remaining_s)
        return True

    def result(self, scenario: Scenario, *, input_mode: InputMode) -> RunResult:
        """The run as the one-process loop would have recorded it."""
        step_s = scenario.planner.step_s
        names = [o.name for o in scenario.moving_obstacles]
        result = RunResult(scenario=scenario, input_mode=input_mode, seed=scenario.seed)
        steps = sorted(self.truths)
        for k in steps:
            truth, after = self.truths[k], self.truths.get(k + 1)
            if truth.done or after is None:
                continue
            proposal = self.proposals.get(k)
            obstacles = tuple(
                ObstacleRecord(
                    name=names[i] if i < len(names) else f"obstacle_{i}",
                    position_m=(float(p[0]), float(p[1])),
                    velocity_mps=(float(v[0]), float(v[1])),
                )
                for i, (p, v) in enumerate(
                    zip(truth.obstacle_positions_m, truth.obstacle_velocities_mps, strict=True)
                )
            )
            result.steps.append(
                StepRecord(
                    step=k,
                    time_s=round(k * step_s, 6),
                    robot_position_m=truth.robot_position_m,
                    robot_velocity_mps=truth.robot_velocity_mps,
                    command_mps=after.robot_velocity_mps,
                    # No proposal answered this step (realtime): not an emergency brake.
                    braked=proposal.braking if proposal is not None else False,
                    num_safe=proposal.num_safe if proposal is not None else 0,
                    num_candidates=proposal.num_candidates if proposal is not None else 0,
                    p_collision=proposal.p_collision if proposal is not None else math.nan,
                    t_coll_s=proposal.t_coll_s if proposal is not None else math.nan,
                    planner_ms=proposal.compute_ms if proposal is not None else math.nan,
                    clearance_m=after.clearance_m,
                    collision=after.collision,
                    obstacles=obstacles,
                    evasive=proposal.evasive if proposal is not None else False,
                    stalled=proposal.stalled if proposal is not None else False,
                )
            )
            for o in obstacles:
                result.obstacle_tracks.setdefault(o.name, []).append((k * step_s, *o.position_m))
        last = self.truths[steps[-1]] if steps else None
        if last is not None and last.reached_goal:
            result.reached_goal = True
            result.time_to_goal_s = round(last.step * step_s, 6)
            result.end_reason = "goal"
        return result


@contextmanager
def monitored(stack: Stack, *, ground_truth: bool = True) -> Iterator[StackRun]:
    """Follow stats, the supervisor's state and (``ground_truth``) ground truth and
    proposals on the launcher's own session.

    Without ground truth nothing is kept per step, so a run of any length (a real
    robot's, until Ctrl-C) holds a constant amount of memory.
    """
    assert stack.bus is not None
    run = StackRun()
    keys = stack.keys
    with ExitStack() as subscriptions:
        if ground_truth:
            subscriptions.enter_context(stack.bus.subscribe(keys.ground_truth, run.on_truth))
            subscriptions.enter_context(stack.bus.subscribe(keys.proposal, run.on_proposal))
        subscriptions.enter_context(stack.bus.subscribe(keys.stats_all, run.on_stats))
        subscriptions.enter_context(
            stack.bus.subscribe(keys.supervisor_state, run.on_supervisor_state)
        )
        yield run


def _service_counters(
    stack: Stack, run: StackRun, exit_codes: Mapping[str, int | None]
) -> dict[str, object]:
    """This part's services: their last counters heard (None: none heard), exit status, log."""
    out: dict[str, object] = {}
    for name in sorted(stack.processes):
        s = run.stats.get(name)
        out[name] = {
            "messages_in": None if s is None else s.messages_in,
            "messages_out": None if s is None else s.messages_out,
            "rejected": None if s is None else s.rejected,
            "faults": None if s is None else s.faults,
            "last_fault": None if s is None else s.last_fault,
            "uptime_s": None if s is None else round(s.uptime_s, 3),
            "exit_code": exit_codes.get(name),
            "log": str(stack.processes[name].log_path) if stack.options.run_dir else None,
        }
    return out


def _supervisor_counts(state: SupervisorState | None) -> dict[str, object] | None:
    """The supervisor's own counts (:class:`SupervisorState`); None: none heard."""
    if state is None:
        return None
    return {
        "state": state.state,
        "reason": state.reason,
        "commands": state.num_commands,
        "proposals": state.num_proposals,
        "rejected": state.num_rejected,
        "stale": state.num_stale,
        "brakes": state.num_brakes,
    }


def run_stack(
    options: StackOptions,
    *,
    timeout_s: float | None,
    start_timeout_s: float = 60.0,
    on_ready: Callable[[Sequence[str]], None] | None = None,
) -> tuple[RunResult, dict[str, object]]:
    """Start this part of the stack, run it, stop it.

    With the simulator, the run goes to the goal or the step limit (or
    ``timeout_s``, or a signal). Without it there is no ground truth and no
    end: it runs until SIGINT or SIGTERM, or ``timeout_s`` if not None.
    ``on_ready`` is called once with the services started, when every one of
    them is alive (holds its liveliness token), before the run is followed.

    Returns the run as the one-process loop records it (no steps without the
    simulator), and the summary. With the simulator: the same fields as
    ``pvonav run``'s, plus ``clock``, ``completed`` (the run is over),
    ``supervisor_brakes``, ``host``, ``run_time_s`` and the per-service counters.
    Without it: ``ground_truth`` false, ``end_reason`` (``signal``,
    ``timeout``, ``service_exited`` or ``not_alive``), ``completed`` (it ran
    until told to stop, every service up), ``run_time_s``, the supervisor's
    counts and the per-service counters.
    """
    interrupted = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logger.warning("signal %s: stopping the stack", signal.Signals(signum).name)
        interrupted.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    simulator = options.has_simulator
    try:
        with Stack(options) as stack, monitored(stack, ground_truth=simulator) as run:
            for name in options.services:
                stack.start(name)
            alive = stack.wait_alive(options.services, timeout_s=start_timeout_s, stop=interrupted)
            end_reason = "signal"
            if not alive and not interrupted.is_set():
                missing = sorted(set(options.services) - stack.alive())
                logger.error("services not alive after %.0f s: %s", start_timeout_s, missing)
                end_reason = "not_alive"
            elif alive and on_ready is not None:
                on_ready(options.services)
            started = time.monotonic()
            deadline = None if timeout_s is None else started + timeout_s
            while alive and not run.done.is_set() and not interrupted.is_set():
                if deadline is not None and time.monotonic() > deadline:
                    if simulator:
                        logger.error("run not over after %.0f s", timeout_s)
                    else:
                        logger.info("stopping after %.0f s (--timeout-s)", timeout_s)
                    end_reason = "timeout"
                    break
                crashed = [n for n, p in stack.processes.items() if p.popen.poll() is not None]
                if crashed:
                    logger.error("service(s) exited early: %s", crashed)
                    end_reason = "service_exited"
                    break
                run.done.wait(0.2)
            run_time_s = round(time.monotonic() - started, 3)
            # Before the teardown: a service stopping is a fault to the supervisor, not a
            # brake of the run.
            last_state = run.supervisor_state
            exit_codes = stack.stop_all()
            # Each service that exited cleanly sent its final stats before it went.
            run.wait_final_stats(
                [name for name, code in exit_codes.items() if code == 0], timeout_s=FINAL_STATS_S
            )
            result = run.result(options.scenario, input_mode=options.scenario.input)
            summary: dict[str, object]
            if simulator:
                summary = result.summary()
                summary["clock"] = options.clock
                summary["completed"] = run.done.is_set()
            else:
                summary = {
                    "scenario": options.scenario.name,
                    "input": options.scenario.input,
                    "clock": options.clock,
                    "ground_truth": False,  # no simulator here: nothing known of the world
                    "end_reason": end_reason,
                    "completed": end_reason in ("signal", "timeout"),
                }
            summary["host"] = options.host
            summary["run_time_s"] = run_time_s
            # The supervisor's own count (SupervisorState.num_brakes); None: none heard.
            summary["supervisor_brakes"] = None if last_state is None else last_state.num_brakes
            if not simulator:
                summary["supervisor"] = _supervisor_counts(last_state)
            summary["services"] = _service_counters(stack, run, exit_codes)
            return result, summary
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
