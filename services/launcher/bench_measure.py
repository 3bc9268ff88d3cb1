"""What ``pvonav bench --stack`` and ``--scale`` measure on a running stack, and how.

From what the monitoring session heard (:mod:`services.launcher.bench_monitor`),
the stack's or the floor chain's alike (:func:`analyse`):

* end-to-end latency: from a scan's ``stamp_ns`` to the arrival of the
  first velocity command that answers that scan (forwards a proposal planned
  on it); braking commands name the latest scan, not the one planned on, and
  are counted apart;
* per-hop latency: arrival minus ``stamp_ns`` per key (the grid's stamp is
  taken before it is quantised and encoded, so its hop includes that work);
* payload sizes per key (what the floor chain copies);
* CPU per process (:class:`CpuMeter`): ``utime + stime`` from
  ``/proc/<pid>/stat`` over the window, as a share of one core;
* keeping up: the mean latency of the first and the last third of the
  answered scans (a queue somewhere would make it grow), and the scans that
  got no proposal or no command.
"""

from __future__ import annotations

import logging
import math
import os
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.launcher.bench_monitor import Arrivals, Heard, Monitor

__all__ = [
    "HOPS",
    "STAGES",
    "WARM_UP_S",
    "CpuMeter",
    "RateResult",
    "Window",
    "analyse",
    "fmt",
    "measure_running",
    "percentile",
    "read_proc_stat",
    "stats",
]

logger = logging.getLogger(__name__)

FIRST_COMMAND_TIMEOUT_S = 30.0
WARM_UP_S = 1.0  # after the first answer: torch's first steps are slow
TAIL_S = 0.5  # after the window: the answers to its last scans are still on their way
_POLL_S = 0.1
KEEP_UP_GROWTH_MS = 2.0  # the last third's mean may exceed the first's by this...
KEEP_UP_GROWTH_RATIO = 0.2  # ...or by this share of it, whichever is larger
KEEP_UP_MAX_SKIPPED = 0.05  # share of scans with no proposal
HOPS = ("scan", "grid", "proposal", "cmd_vel")
STAGES = ("scan_to_grid", "grid_to_proposal", "to_cmd_vel")


# --- CPU ------------------------------------------------------------------------------


def read_proc_stat(pid: int | str) -> str | None:
    """``/proc/<pid>/stat`` (``pid`` may be ``"self"``), or None if the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None


@dataclass(frozen=True, slots=True, kw_only=True)
class CpuMeter:
    """CPU time of processes, from their ``stat`` lines (:manpage:`proc(5)`).

    Attributes:
        read_stat: a process's ``stat`` line, or None once it is gone.
        ticks_per_s: the kernel's clock ticks per second (``SC_CLK_TCK``).
    """

    read_stat: Callable[[int | str], str | None] = read_proc_stat
    ticks_per_s: float = field(default_factory=lambda: float(os.sysconf("SC_CLK_TCK")))

    def ticks(self, pid: int | str) -> int | None:
        """``utime + stime`` in clock ticks, or None if the process is gone."""
        text = self.read_stat(pid)
        if text is None:
            return None
        fields = text.rpartition(")")[2].split()  # the name in parentheses may hold spaces
        return int(fields[11]) + int(fields[12])  # fields 14 and 15 of proc(5)

    def marks(self, pids: Mapping[str, int | str]) -> dict[str, int | None]:
        return {name: self.ticks(pid) for name, pid in pids.items()}

    def percent(
        self,
        start: Mapping[str, int | None],
        end: Mapping[str, int | None],
        *,
        window_s: float,
    ) -> dict[str, float | None]:
        """Each process's CPU over the window, % of one core (None: gone at either end)."""
        out: dict[str, float | None] = {}
        for name, a in start.items():
            b = end.get(name)
            if a is None or b is None or window_s <= 0.0:
                out[name] = None
            else:
                out[name] = 100.0 * (b - a) / self.ticks_per_s / window_s
        return out


# --- one measurement ------------------------------------------------------------------


@dataclass(slots=True, kw_only=True)
class Window:
    """The measured window, or why there was none (``problem``)."""

    problem: str = ""
    measured: bool = False
    start_ns: int = 0
    end_ns: int = 0
    measured_s: float = 0.0
    cpu_percent: dict[str, float | None] = field(default_factory=dict)
    crashed: list[str] = field(default_factory=list)
    ended: bool = False  # a run was over before the window was


def _exited(processes: Mapping[str, subprocess.Popen[bytes]]) -> list[str]:
    return [name for name, p in processes.items() if p.poll() is not None]


def measure_running(
    *,
    monitors: Sequence[Monitor],
    processes: Mapping[str, subprocess.Popen[bytes]],
    duration_s: float,
    cpu: CpuMeter | None = None,
) -> Window:
    """Wait for every monitor's first answer, warm up, then measure ``duration_s``.

    CPU is taken for ``processes`` and the launcher itself (``"launcher"``:
    the router and the monitors).
    """
    meter = CpuMeter() if cpu is None else cpu
    deadline = time.monotonic() + FIRST_COMMAND_TIMEOUT_S
    for monitor in monitors:
        while not monitor.arrivals.first_answer.wait(_POLL_S):
            if crashed := _exited(processes):
                return Window(
                    problem=f"exited before the first command: {crashed}", crashed=crashed
                )
            if time.monotonic() > deadline:
                return Window(
                    problem=f"no forwarded command within {FIRST_COMMAND_TIMEOUT_S:.0f} s"
                )
    time.sleep(WARM_UP_S)  # a fixed warm-up period, not a wait for an event
    pids: dict[str, int | str] = {name: p.pid for name, p in processes.items()}
    pids["launcher"] = "self"
    cpu_start = meter.marks(pids)
    start_ns, start_mono = time.time_ns(), time.monotonic()
    end_mono = start_mono + duration_s
    while (left := end_mono - time.monotonic()) > 0:
        if any(m.arrivals.done.is_set() for m in monitors) or _exited(processes):
            break
        monitors[0].arrivals.done.wait(min(left, _POLL_S))
    measured_s = time.monotonic() - start_mono
    end_ns = time.time_ns()
    cpu_end = meter.marks(pids)
    window = Window(
        measured=True,
        start_ns=start_ns,
        end_ns=end_ns,
        measured_s=measured_s,
        cpu_percent=meter.percent(cpu_start, cpu_end, window_s=measured_s),
        crashed=_exited(processes),
        ended=any(m.arrivals.done.is_set() for m in monitors),
    )
    if window.crashed:
        window.problem = f"exited during the run: {window.crashed}"
    elif window.ended:
        window.problem = "the run ended before the measurement did"
    time.sleep(TAIL_S)
    return window


# --- analysis -------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def stats(values: Sequence[float]) -> dict[str, float | int | None]:
    return {
        "count": len(values),
        "p50": percentile(values, 50),
        "p99": percentile(values, 99),
        "max": max(values) if values else None,
    }


def fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


@dataclass(slots=True, kw_only=True)
class RateResult:
    """One measured run at one rate (see :meth:`to_json` for the fields)."""

    rate_hz: float
    completed: bool = False
    problem: str = ""
    measured_s: float = 0.0
    scans: int = 0
    latency_ms: list[float] = field(default_factory=list)  # answered scans, in seq order
    hop_ms: dict[str, list[float]] = field(default_factory=dict)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)
    planner_compute_ms: list[float] = field(default_factory=list)
    payload_bytes: dict[str, float | None] = field(default_factory=dict)  # medians
    grid_objects: float | None = None  # median K of the grids
    cpu_percent: dict[str, float | None] = field(default_factory=dict)
    scans_without_proposal: int = 0
    scans_without_command: int = 0
    braking_commands: int = 0
    commands: int = 0
    rejected: int = 0

    def p50_ms(self) -> float | None:
        return percentile(self.latency_ms, 50)

    def thirds_ms(self) -> tuple[float | None, float | None]:
        third = len(self.latency_ms) // 3
        if third == 0:
            return None, None
        return float(np.mean(self.latency_ms[:third])), float(np.mean(self.latency_ms[-third:]))

    def keeps_up(self) -> bool:
        first, last = self.thirds_ms()
        if first is None or last is None or self.scans == 0:
            return False
        allowed = max(KEEP_UP_GROWTH_MS, KEEP_UP_GROWTH_RATIO * first)
        skipped = self.scans_without_proposal / self.scans
        return last - first <= allowed and skipped <= KEEP_UP_MAX_SKIPPED

    def to_json(self) -> dict[str, object]:
        first, last = self.thirds_ms()
        return {
            "rate_hz": self.rate_hz,
            "completed": self.completed,
            "problem": self.problem,
            "measured_s": round(self.measured_s, 3),
            "scans": self.scans,
            "latency_ms": {
                **stats(self.latency_ms),
                "mean_first_third": first,
                "mean_last_third": last,
            },
            "hop_ms": {key: stats(values) for key, values in self.hop_ms.items()},
            "stage_ms": {key: stats(values) for key, values in self.stage_ms.items()},
            "planner_compute_ms": stats(self.planner_compute_ms),
            "payload_bytes_p50": self.payload_bytes,
            "grid_objects_p50": self.grid_objects,
            "cpu_percent": self.cpu_percent,
            "scans_without_proposal": self.scans_without_proposal,
            "scans_without_command": self.scans_without_command,
            "braking_commands": self.braking_commands,
            "commands": self.commands,
            "rejected_by_monitor": self.rejected,
            "keeps_up": self.keeps_up(),
        }


def _first_by_scan(heard: Sequence[Heard]) -> dict[int, int]:
    out: dict[int, int] = {}
    for h in heard:
        out.setdefault(h.scan_seq, h.arrived_ns)
    return out


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if values else None


def analyse(result: RateResult, arrivals: Arrivals, *, window: Window) -> RateResult:
    """Fill ``result`` from what was heard in ``window`` (and the answers that followed it)."""
    lo, hi = window.start_ns, window.end_ns
    result.measured_s = window.measured_s
    result.cpu_percent = dict(window.cpu_percent)
    result.problem = result.problem or window.problem
    result.completed = window.measured and not window.crashed

    def within(heard: Sequence[Heard]) -> list[Heard]:
        return [h for h in heard if lo <= h.arrived_ns < hi]

    scans = {h.seq: h for h in within(arrivals.scans)}
    result.scans = len(scans)
    answered_at: dict[int, int] = {}
    for c in arrivals.commands:
        if c.arrived_ns < lo:
            continue
        if not c.answers:
            if c.arrived_ns < hi:
                result.braking_commands += 1
            continue
        answered_at.setdefault(c.scan_seq, c.arrived_ns)
    result.commands = len(within(arrivals.commands))
    proposed = {p.scan_seq for p in arrivals.proposals}
    result.latency_ms = [
        (answered_at[seq] - scan.stamp_ns) / 1e6
        for seq, scan in sorted(scans.items())
        if seq in answered_at
    ]
    # Where the time goes, scan by scan: first grid, proposal and command naming it.
    grid_at = _first_by_scan(arrivals.grids)
    proposal_at = _first_by_scan(arrivals.proposals)
    stages: dict[str, list[float]] = {name: [] for name in STAGES}
    for seq, scan in scans.items():
        if seq in grid_at and seq in proposal_at and seq in answered_at:
            stages["scan_to_grid"].append((grid_at[seq] - scan.stamp_ns) / 1e6)
            stages["grid_to_proposal"].append((proposal_at[seq] - grid_at[seq]) / 1e6)
            stages["to_cmd_vel"].append((answered_at[seq] - proposal_at[seq]) / 1e6)
    result.stage_ms = stages
    result.planner_compute_ms = [
        p.compute_ms for p in within(arrivals.proposals) if math.isfinite(p.compute_ms)
    ]
    result.scans_without_command = sum(1 for seq in scans if seq not in answered_at)
    result.scans_without_proposal = sum(1 for seq in scans if seq not in proposed)
    by_key = dict(
        zip(
            HOPS,
            (arrivals.scans, arrivals.grids, arrivals.proposals, arrivals.commands),
            strict=True,
        )
    )
    result.hop_ms = {
        key: [(h.arrived_ns - h.stamp_ns) / 1e6 for h in within(heard)]
        for key, heard in by_key.items()
    }
    result.payload_bytes = {
        key: _median([h.size_bytes for h in within(heard)]) for key, heard in by_key.items()
    }
    result.grid_objects = _median(
        [g.num_objects for g in within(arrivals.grids) if g.num_objects >= 0]
    )
    result.rejected = arrivals.rejected
    return result
