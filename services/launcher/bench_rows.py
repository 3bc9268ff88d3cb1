"""What every kernel case of ``pvonav bench`` shares: its settings, its row, and how it
is timed.

:class:`BenchSettings` sizes the cases (:data:`QUICK_SETTINGS`: a smoke run),
:class:`BenchRow` is one line of the table. Timing: :func:`timed_s` ends with the
device's work done (:func:`synchronize`), :func:`median_p90_ms` summarises the
calls, and :func:`cpu_mark` / :func:`foreign_share` measure the share of the CPUs
other processes used meanwhile (a row timed under load is one to rerun).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.geometry import GridGeometry

__all__ = [
    "CPU",
    "QUICK_SETTINGS",
    "SPEEDUP_TARGET",
    "BenchRow",
    "BenchSettings",
    "CpuMark",
    "cpu_mark",
    "foreign_share",
    "median_p90_ms",
    "progress_line",
    "size_label",
    "synchronize",
    "timed_s",
]

SPEEDUP_TARGET = 100.0
"""The vectorised kernels must beat their per-cell references by at least this."""

_PROC_STAT = Path("/proc/stat")
CPU = torch.device("cpu")
"""The device the slow references, and by default the library, run on."""


@dataclass(frozen=True, slots=True, kw_only=True)
class BenchSettings:
    """Sizes of the cases; the defaults are the issue's, :data:`QUICK_SETTINGS` a smoke run.

    Attributes:
        bof_sizes_cells: side of each square BOF grid timed.
        bof_targets_ms: target median of the BOF step, one per size.
        bof_reference_size_cells: side of the grid the slow BOF reference runs on.
        bof_reference_repeats: runs of the slow BOF reference (median kept).
        max_velocity_cells_per_step: ``V`` of every grid (N = (2V + 1) ** 2).
        cell_size_m: ``q`` of every grid.
        step_s: ``tau`` of every grid.
        num_beams: beams of the simulated laser scan (full circle).
        warmup_steps: untimed calls before each timed case (allocator, caches).
        pvo_size_cells: side of the PVO grid.
        pvo_window_center_cells_per_step: current robot velocity, centre of the window.
        pvo_window_half_width: the window spans ``centre +- this`` per axis (2: 5 x 5).
        pvo_full_map_max_cells_per_step: the full map spans ``[-this, this]^2``.
        pvo_horizon_steps: ``T``.
        pvo_longer_horizons_steps: the window again at these ``T`` (the cost of a
            longer horizon); empty for none.
        pvo_longer_horizons_targets_ms: target median of each of those rows
            (``None``: none).
        pvo_num_objects: ``K`` objects in the PVO scene.
        pvo_seen_radius_cells: free space seen around the robot; unknown beyond.
        robot_radius_m: the robot's radius (the PVO inflates it by half a cell diagonal).
        pvo_window_target_ms: target median of the window case.
        pvo_full_map_target_ms: target median of the full-map case.
        pvo_reference_samples: ``(v_r, t, n)`` triples the PVO reference is timed on.
        pvo_sweep_max_cells_per_step: the window sweep's robot range, ``[-this, this]^2``.
        pvo_sweep_accel_cells_per_step2: its acceleration: the window's half-width
            and the step between the velocities swept.
    """

    bof_sizes_cells: tuple[int, ...] = (128, 256)
    bof_targets_ms: tuple[float, ...] = (5.0, 20.0)
    bof_reference_size_cells: int = 32
    bof_reference_repeats: int = 3
    max_velocity_cells_per_step: int = 4
    cell_size_m: float = 0.1
    step_s: float = 0.1
    num_beams: int = 720
    warmup_steps: int = 5
    pvo_size_cells: int = 128
    pvo_window_center_cells_per_step: tuple[int, int] = (2, 1)
    pvo_window_half_width: int = 2
    pvo_full_map_max_cells_per_step: int = 10
    pvo_horizon_steps: int = 5
    pvo_longer_horizons_steps: tuple[int, ...] = (10, 15)
    pvo_longer_horizons_targets_ms: tuple[float | None, ...] = (None, 10.0)
    pvo_num_objects: int = 16
    pvo_seen_radius_cells: float = 30.0
    robot_radius_m: float = 0.15
    pvo_window_target_ms: float = 5.0
    pvo_full_map_target_ms: float = 20.0
    pvo_reference_samples: int = 12
    pvo_sweep_max_cells_per_step: int = 10
    pvo_sweep_accel_cells_per_step2: int = 2

    def __post_init__(self) -> None:
        if len(self.bof_sizes_cells) != len(self.bof_targets_ms):
            raise ValueError(
                f"bof_targets_ms needs one target per size: {len(self.bof_sizes_cells)} sizes, "
                f"{len(self.bof_targets_ms)} targets"
            )
        if len(self.pvo_longer_horizons_steps) != len(self.pvo_longer_horizons_targets_ms):
            raise ValueError(
                "pvo_longer_horizons_targets_ms needs one target (or None) per horizon: "
                f"{len(self.pvo_longer_horizons_steps)} horizons, "
                f"{len(self.pvo_longer_horizons_targets_ms)} targets"
            )
        for name, value in (
            ("bof_reference_repeats", self.bof_reference_repeats),
            ("pvo_horizon_steps", self.pvo_horizon_steps),
            ("pvo_reference_samples", self.pvo_reference_samples),
            ("num_beams", self.num_beams),
            ("pvo_sweep_accel_cells_per_step2", self.pvo_sweep_accel_cells_per_step2),
        ):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")


QUICK_SETTINGS = BenchSettings(
    bof_sizes_cells=(20, 24),
    bof_targets_ms=(5.0, 20.0),
    bof_reference_size_cells=12,
    bof_reference_repeats=1,
    max_velocity_cells_per_step=2,
    num_beams=90,
    warmup_steps=1,
    pvo_size_cells=21,
    pvo_window_center_cells_per_step=(1, 0),
    pvo_window_half_width=1,
    pvo_full_map_max_cells_per_step=2,
    pvo_horizon_steps=2,
    pvo_longer_horizons_steps=(3,),
    pvo_longer_horizons_targets_ms=(None,),
    pvo_num_objects=3,
    pvo_seen_radius_cells=7.0,
    pvo_reference_samples=2,
    pvo_sweep_max_cells_per_step=2,
    pvo_sweep_accel_cells_per_step2=1,
)
"""A smoke run in about a second: the same cases on tiny grids (targets meaningless)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class BenchRow:
    """One line of the table.

    Attributes:
        case: what was timed.
        size: the grid, ``X x Y x N``, and the number of robot velocities for the PVO.
        median_ms: median over ``repeats`` timed calls.
        p90_ms: 90th percentile (linear interpolation) over the same calls.
        repeats: timed calls.
        target_ms: the goal for ``median_ms``; ``None`` where there is none.
        reference_ms: time of the slow reference at this size (measured or
            extrapolated, see ``reference_method``); ``None`` where not run.
        reference_method: how ``reference_ms`` was obtained.
        foreign_cpu_share: share of the machine's CPU time other processes used
            while this case was timed (0 = the machine was ours); ``None`` off Linux.
        extra: case-specific numbers (stage medians, plan build time, ...).
    """

    case: str
    size: str
    median_ms: float
    p90_ms: float
    repeats: int
    target_ms: float | None
    reference_ms: float | None
    reference_method: str
    foreign_cpu_share: float | None
    extra: Mapping[str, float] = field(default_factory=dict)

    @property
    def met(self) -> bool | None:
        return None if self.target_ms is None else self.median_ms <= self.target_ms

    @property
    def speedup(self) -> float | None:
        if self.reference_ms is None or self.median_ms <= 0.0:
            return None
        return self.reference_ms / self.median_ms

    @property
    def speedup_met(self) -> bool | None:
        s = self.speedup
        return None if s is None else s >= SPEEDUP_TARGET

    def to_json(self) -> dict[str, object]:
        return {
            "case": self.case,
            "size": self.size,
            "median_ms": self.median_ms,
            "p90_ms": self.p90_ms,
            "repeats": self.repeats,
            "target_ms": self.target_ms,
            "met": self.met,
            "reference_ms": self.reference_ms,
            "reference_method": self.reference_method,
            "speedup": self.speedup,
            "speedup_target": SPEEDUP_TARGET,
            "speedup_met": self.speedup_met,
            "foreign_cpu_share": self.foreign_cpu_share,
            "extra": dict(self.extra),
        }


# --- timing and load ------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class CpuMark:
    """CPU time used so far: by every process, by this one, and the wall clock."""

    busy_s: float | None  # CPU time of every process since boot (/proc/stat), None off Linux
    own_s: float  # this process's CPU time, all threads
    wall_s: float


def cpu_mark() -> CpuMark:
    busy: float | None = None
    try:
        fields = [int(x) for x in _PROC_STAT.read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        fields = []
    if len(fields) >= 8:
        idle = fields[3] + fields[4]  # idle + iowait
        busy = (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")
    return CpuMark(busy_s=busy, own_s=time.process_time(), wall_s=time.perf_counter())


def foreign_share(start: CpuMark, end: CpuMark) -> float | None:
    """Share of all CPUs' time that other processes used between the two marks."""
    if start.busy_s is None or end.busy_s is None:
        return None
    wall = end.wall_s - start.wall_s
    if wall <= 0.0:
        return None
    foreign = (end.busy_s - start.busy_s) - (end.own_s - start.own_s)
    return min(1.0, max(0.0, foreign / (wall * (os.cpu_count() or 1))))


def median_p90_ms(times_s: Sequence[float]) -> tuple[float, float]:
    ms = np.asarray(times_s, dtype=np.float64) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 90.0))


def synchronize(device: torch.device) -> None:
    """Wait for the work queued on ``device`` (a CUDA kernel launch returns at once)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_s(fn: Callable[[], object], *, device: torch.device = CPU) -> float:
    t0 = time.perf_counter()
    fn()
    synchronize(device)
    return time.perf_counter() - t0


def size_label(geometry: GridGeometry) -> str:
    nx, ny = geometry.size_cells
    return f"{nx}x{ny}x{geometry.num_velocity_bins}"


def progress_line(row: BenchRow) -> str:
    load = "" if row.foreign_cpu_share is None else f", others used {row.foreign_cpu_share:.0%} CPU"
    return f"{row.case} {row.size}: median {row.median_ms:.2f} ms, p90 {row.p90_ms:.2f} ms{load}"
