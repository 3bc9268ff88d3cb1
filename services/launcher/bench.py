"""``pvonav bench``: speed of the BOF step and of the PVO against their slow references.

A benchmark, not a test: it prints a table of medians and p90s
and writes the same rows as JSON, with the machine and the load that other
processes put on its CPUs while each case ran (the development machine is
shared, and with torch on every core one busy neighbour stalls each parallel
op: a row measured under load is a row to rerun, not a regression).

Cases (default settings):

* **BOF step** = ``observe_scan`` (a 720-beam laser scan among oscillating discs)
  + ``predict`` (with the ego-motion shift of a moving robot) + ``update`` +
  ``cluster``, at 128 x 128 x 81 and 256 x 256 x 81 (V = 4). The slow
  reference step (``services.bof_estimator.reference``: observe, predict,
  update and cluster loops) is timed on a 32 x 32 x 81 grid of the same scene;
  its cost is linear in the cells (each loop does a fixed amount of work per
  cell; the scan's end-point loop over the 720 beams is a fixed cost of well
  under 1 % of it), so the big grids' reference time is its per-cell cost
  times their cells. A row
  at 32 x 32 gives the speed-up measured at equal size.
* **PVO** ``collision_probability`` over a 5 x 5 dynamic window and over the
  full 21 x 21 map of robot velocities in ``[-10, 10]^2``, T = 5, 16 objects
  plus unknown space, 128 x 128 x 81. The kernel's tables are built by a first
  call from cold caches, timed apart (``first_call_ms``). The reference
  (``services.pvo_planner.reference``) visits every cell for every
  ``(v_r, t, n)``, the same work for each; it is timed on a few sampled
  ``(v_r, t, n)`` on the same grid and multiplied by ``R * T * N`` (eqs. (7)-(9)
  on top are a few sums per ``(v_r, t)``, negligible).
* **PVO window sweep**: planning cycles (``control.choose_velocity``, pvonav's
  rule: the dynamic window and the stopping points) while the robot's velocity
  sweeps its whole range, ``[-10, 10]^2`` in steps of the acceleration (2 cells
  per step^2), on the same scene. A start-up builds the kernel for that range
  (``first_call_ms``), a few cycles at the first velocity warm the allocator;
  the row holds the median and p90 cycle, and ``extra`` the worst one over the
  median (the goal: no cycle above 2x the median) and the table builds during
  the sweep (0: no window change rebuilds anything).
"""

from __future__ import annotations

import datetime
import functools
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import numpy.typing as npt
import torch

from services.bof_estimator.cluster import cluster
from services.bof_estimator.filter import BofParams, BofState, predict, prior_state, update
from services.bof_estimator.reference import (
    cluster_reference,
    observe_reference,
    predict_reference,
    update_reference,
)
from services.bof_estimator.sensor_model import observe_scan
from services.pvo_planner import pvo
from services.pvo_planner.control import VelocityLimits, choose_velocity
from services.pvo_planner.pvo import collision_probability, inflated_radius_cells, kernel_for
from services.pvo_planner.reference import reference_bin_maxima
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid

__all__ = [
    "LOADED_SHARE",
    "QUICK_SETTINGS",
    "SPEEDUP_TARGET",
    "SWEEP_WORST_OVER_MEDIAN_TARGET",
    "BenchRow",
    "BenchSettings",
    "format_table",
    "run_bench",
    "run_cases",
]

SPEEDUP_TARGET = 100.0
"""The vectorised kernels must beat their per-cell references by at least this."""

SWEEP_WORST_OVER_MEDIAN_TARGET = 2.0
"""No planning cycle of the window sweep may take more than this times the median."""

LOADED_SHARE = 0.10
"""A row timed while other processes used more than this share of the CPUs is flagged."""

EXIT_BAD_INPUT = 2

_SCHEMA_VERSION = 1
_PROC_STAT = Path("/proc/stat")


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
class _CpuMark:
    busy_s: float | None  # CPU time of every process since boot (/proc/stat), None off Linux
    own_s: float  # this process's CPU time, all threads
    wall_s: float


def _cpu_mark() -> _CpuMark:
    busy: float | None = None
    try:
        fields = [int(x) for x in _PROC_STAT.read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        fields = []
    if len(fields) >= 8:
        idle = fields[3] + fields[4]  # idle + iowait
        busy = (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")
    return _CpuMark(busy_s=busy, own_s=time.process_time(), wall_s=time.perf_counter())


def _foreign_share(start: _CpuMark, end: _CpuMark) -> float | None:
    """Share of all CPUs' time that other processes used between the two marks."""
    if start.busy_s is None or end.busy_s is None:
        return None
    wall = end.wall_s - start.wall_s
    if wall <= 0.0:
        return None
    foreign = (end.busy_s - start.busy_s) - (end.own_s - start.own_s)
    return min(1.0, max(0.0, foreign / (wall * (os.cpu_count() or 1))))


def _median_p90_ms(times_s: Sequence[float]) -> tuple[float, float]:
    ms = np.asarray(times_s, dtype=np.float64) * 1e3
    return float(np.median(ms)), float(np.percentile(ms, 90.0))


def _timed_s(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# --- BOF ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class _Scan:
    ranges_m: npt.NDArray[np.float32]  # [B]
    robot_position_m: tuple[float, float]
    origin_cell: tuple[int, int]


@dataclass(frozen=True, slots=True, kw_only=True)
class _BofScene:
    geometry: GridGeometry
    params: BofParams
    scans: tuple[_Scan, ...]
    angle_min_rad: float
    angle_increment_rad: float
    range_min_m: float
    range_max_m: float
    sensor_yaw_rad: float
    robot_radius_cells: float


def _bof_scene(size_cells: int, *, settings: BenchSettings, num_steps: int) -> _BofScene:
    """A robot circling among 12 oscillating discs, scanned by a full-circle laser.

    The laser reaches 40 % of the grid's side, so the corners stay unknown; the
    robot moves by a fraction of a cell per step, so the grid's anchor shifts
    every few steps (``predict``'s ego-motion path). Every motion is periodic,
    so the scene looks the same however many steps a case runs.
    """
    geometry = GridGeometry(
        size_cells=(size_cells, size_cells),
        cell_size_m=settings.cell_size_m,
        step_s=settings.step_s,
        max_velocity_cells_per_step=settings.max_velocity_cells_per_step,
    )
    range_max_m = 0.4 * size_cells * settings.cell_size_m
    rng = np.random.default_rng(size_cells)
    num_discs = 12
    dist = rng.uniform(0.3, 0.8, num_discs) * range_max_m
    bearing = rng.uniform(-math.pi, math.pi, num_discs)
    centers = np.stack([dist * np.cos(bearing), dist * np.sin(bearing)], axis=1)  # [C, 2]
    radii = rng.uniform(1.5, 4.0, num_discs) * settings.cell_size_m  # [C]
    # Peak speed a * w <= 1 m/s: well inside the V cells per step of the velocity bins.
    amplitude_m = rng.uniform(0.05, 0.15, (num_discs, 2)) * range_max_m  # [C, 2]
    omega = rng.uniform(0.5, 1.0, (num_discs, 2)) / np.maximum(amplitude_m, 1.0)  # rad/s
    phase = rng.uniform(0.0, 2.0 * math.pi, (num_discs, 2))
    robot_orbit_m, robot_omega = 0.3, 1.0  # 0.3 m/s on a circle
    num_beams = settings.num_beams
    inc = 2.0 * math.pi / num_beams
    angle_min = -math.pi
    yaw = 0.3
    beam_angle = yaw + angle_min + inc * np.arange(num_beams)  # [B], world frame
    ux, uy = np.cos(beam_angle)[:, None], np.sin(beam_angle)[:, None]  # [B, 1]
    scans = []
    for k in range(num_steps):  # scene set-up, outside every timed region
        t_s = k * settings.step_s
        robot = robot_orbit_m * np.array([math.cos(robot_omega * t_s), math.sin(robot_omega * t_s)])
        discs = centers + amplitude_m * np.sin(omega * t_s + phase)  # [C, 2]
        rel = discs - robot  # [C, 2]
        # Ray against disc: |s u - c|^2 = r^2, nearest root in front of the sensor.
        along = ux * rel[:, 0] + uy * rel[:, 1]  # [B, C]
        gap = (rel * rel).sum(axis=1) - radii * radii  # [C], > 0: sensor outside the disc
        disc = along * along - gap
        hit = (disc >= 0.0) & (gap > 0.0) & (along > 0.0)
        root = np.where(hit, along - np.sqrt(np.where(hit, disc, 0.0)), np.inf)
        ranges = root.min(axis=1)
        ranges[ranges > range_max_m] = np.inf  # no return
        position = (float(robot[0]), float(robot[1]))
        scans.append(
            _Scan(
                ranges_m=ranges.astype(np.float32),
                robot_position_m=position,
                origin_cell=geometry.origin_cell_for(position),
            )
        )
    return _BofScene(
        geometry=geometry,
        params=BofParams(),
        scans=tuple(scans),
        angle_min_rad=angle_min,
        angle_increment_rad=inc,
        range_min_m=0.05,
        range_max_m=range_max_m,
        sensor_yaw_rad=yaw,
        robot_radius_cells=geometry.m_to_cells(settings.robot_radius_m),
    )


_BOF_STAGES = ("observe", "predict", "update", "cluster")


class _BofRunner:
    """Steps the library's BOF through a scene, timing each stage."""

    def __init__(self, scene: _BofScene) -> None:
        self.scene = scene
        self.state: BofState = prior_state(scene.geometry)
        self.origin_cell: tuple[int, int] | None = None
        self.index = 0
        self.num_objects = 0

    def observe(self, scan: _Scan) -> torch.Tensor:
        s = self.scene
        return observe_scan(
            scan.ranges_m,
            angle_min_rad=s.angle_min_rad,
            angle_increment_rad=s.angle_increment_rad,
            range_min_m=s.range_min_m,
            range_max_m=s.range_max_m,
            sensor_position_m=scan.robot_position_m,
            sensor_yaw_rad=s.sensor_yaw_rad,
            origin_cell=scan.origin_cell,
            geometry=s.geometry,
            p_occupied_hit=s.params.p_occupied_hit,
            p_occupied_free=s.params.p_occupied_free,
        )

    def shift(self, scan: _Scan) -> tuple[int, int]:
        if self.origin_cell is None:
            return (0, 0)
        return (
            scan.origin_cell[0] - self.origin_cell[0],
            scan.origin_cell[1] - self.origin_cell[1],
        )

    def step(self) -> tuple[float, ...]:
        """One filter cycle on the next scan; seconds per stage, in ``_BOF_STAGES`` order."""
        s = self.scene
        scan = s.scans[self.index % len(s.scans)]
        self.index += 1
        t0 = time.perf_counter()
        observed = self.observe(scan)
        t1 = time.perf_counter()
        predicted = predict(
            self.state, geometry=s.geometry, params=s.params, ego_shift_cells=self.shift(scan)
        )
        t2 = time.perf_counter()
        state = update(predicted, observed)
        t3 = time.perf_counter()
        _, self.num_objects = cluster(
            state,
            observed_occupancy=observed,
            geometry=s.geometry,
            params=s.params,
            robot_radius_cells=s.robot_radius_cells,
        )
        t4 = time.perf_counter()
        self.state = state
        self.origin_cell = scan.origin_cell
        return (t1 - t0, t2 - t1, t3 - t2, t4 - t3)


def _bof_reference_step(runner: _BofRunner) -> None:
    """The slow reference of the runner's next step (observe, predict, update, cluster)."""
    s = runner.scene
    scan = s.scans[runner.index % len(s.scans)]
    observed = observe_reference(
        scan.ranges_m.astype(np.float64),
        angle_min_rad=s.angle_min_rad,
        angle_increment_rad=s.angle_increment_rad,
        range_min_m=s.range_min_m,
        range_max_m=s.range_max_m,
        sensor_position_m=scan.robot_position_m,
        sensor_yaw_rad=s.sensor_yaw_rad,
        origin_cell=scan.origin_cell,
        geometry=s.geometry,
        p_hit=s.params.p_occupied_hit,
        p_free=s.params.p_occupied_free,
    )
    occupancy, velocity_pdf = predict_reference(
        runner.state, geometry=s.geometry, params=s.params, ego_shift_cells=runner.shift(scan)
    )
    posterior = update_reference(occupancy, observed)
    cluster_reference(
        posterior,
        observed,
        velocity_pdf,
        geometry=s.geometry,
        threshold=s.params.occupied_threshold,
        split=s.params.velocity_split_cells_per_step,
        robot_radius_cells=s.robot_radius_cells,
    )


def _size_label(geometry: GridGeometry) -> str:
    nx, ny = geometry.size_cells
    return f"{nx}x{ny}x{geometry.num_velocity_bins}"


def _bof_library_row(
    size_cells: int,
    *,
    settings: BenchSettings,
    repeats: int,
    target_ms: float | None,
    reference_per_cell_ms: float,
    reference_method: str,
    case: str,
) -> BenchRow:
    scene = _bof_scene(size_cells, settings=settings, num_steps=settings.warmup_steps + repeats)
    runner = _BofRunner(scene)
    for _ in range(settings.warmup_steps):
        runner.step()
    start = _cpu_mark()
    stages = [runner.step() for _ in range(repeats)]
    end = _cpu_mark()
    median_ms, p90_ms = _median_p90_ms([sum(st) for st in stages])
    extra = {
        f"{name}_median_ms": _median_p90_ms([st[i] for st in stages])[0]
        for i, name in enumerate(_BOF_STAGES)
    }
    extra["num_objects"] = float(runner.num_objects)
    extra["reference_per_cell_us"] = reference_per_cell_ms * 1e3
    nx, ny = scene.geometry.size_cells
    return BenchRow(
        case=case,
        size=_size_label(scene.geometry),
        median_ms=median_ms,
        p90_ms=p90_ms,
        repeats=repeats,
        target_ms=target_ms,
        reference_ms=reference_per_cell_ms * nx * ny,
        reference_method=reference_method,
        foreign_cpu_share=_foreign_share(start, end),
        extra=extra,
    )


def _bof_rows(
    *, settings: BenchSettings, repeats: int, progress: Callable[[str], None]
) -> list[BenchRow]:
    size = settings.bof_reference_size_cells
    scene = _bof_scene(size, settings=settings, num_steps=settings.warmup_steps + 1)
    runner = _BofRunner(scene)
    for _ in range(settings.warmup_steps):
        runner.step()  # a state with objects and velocities for the reference to chew on
    progress(f"BOF reference step on {_size_label(scene.geometry)} ...")
    ref_s = float(
        np.median(
            [
                _timed_s(lambda: _bof_reference_step(runner))
                for _ in range(settings.bof_reference_repeats)
            ]
        )
    )
    per_cell_ms = ref_s * 1e3 / (size * size)
    runs = settings.bof_reference_repeats
    ref_label = _size_label(scene.geometry)
    extrapolated = (
        f"extrapolated: reference step timed on {ref_label} (median of {runs} runs) "
        f"= {per_cell_ms * 1e3:.0f} us/cell, times this grid's cells"
    )
    rows = []
    for size_cells, target_ms in zip(
        settings.bof_sizes_cells, settings.bof_targets_ms, strict=True
    ):
        row = _bof_library_row(
            size_cells,
            settings=settings,
            repeats=repeats,
            target_ms=target_ms,
            reference_per_cell_ms=per_cell_ms,
            reference_method=extrapolated,
            case="BOF step",
        )
        progress(_progress_line(row))
        rows.append(row)
    row = _bof_library_row(
        size,
        settings=settings,
        repeats=repeats,
        target_ms=None,
        reference_per_cell_ms=per_cell_ms,
        reference_method=f"measured: reference step on this grid (median of {runs} runs)",
        case="BOF step (reference size)",
    )
    progress(_progress_line(row))
    rows.append(row)
    return rows


# --- PVO ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class _PvoScene:
    geometry: GridGeometry
    occupancy: torch.Tensor  # [X, Y] float32
    velocity_pdf: torch.Tensor  # [N, X, Y] float32
    labels: torch.Tensor  # [X, Y] int64
    num_objects: int
    robot_radius_cells: float


def _pvo_scene(settings: BenchSettings) -> _PvoScene:
    """Free space seen around the robot, unknown beyond, K round objects in the free space.

    Objects have Gaussian velocity histograms (sigma 1.5 cells per step) around a
    random integer mean; free cells are uniform; the robot's cells are labelled
    ``K + 1``.
    """
    size = settings.pvo_size_cells
    geometry = GridGeometry(
        size_cells=(size, size),
        cell_size_m=settings.cell_size_m,
        step_s=settings.step_s,
        max_velocity_cells_per_step=settings.max_velocity_cells_per_step,
    )
    rng = np.random.default_rng(0)
    cx, cy = geometry.center_index
    ix, iy = np.meshgrid(np.arange(size) - cx, np.arange(size) - cy, indexing="ij")
    dist = np.hypot(ix, iy)  # [X, Y] cells from the robot
    seen = dist <= settings.pvo_seen_radius_cells
    bins = geometry.velocity_bins().astype(np.float64)  # [N, 2]
    v = settings.max_velocity_cells_per_step
    occupancy = np.where(seen, 0.02, 0.5)
    labels = np.where(seen, LABEL_FREE, LABEL_UNKNOWN).astype(np.int64)
    pdf = np.ones((geometry.num_velocity_bins, size, size))
    robot_radius_cells = geometry.m_to_cells(settings.robot_radius_m)
    blob_radius_cells = 2.0
    low = robot_radius_cells + blob_radius_cells + 1.0
    high = max(low, settings.pvo_seen_radius_cells - blob_radius_cells - 1.0)
    for k in range(1, settings.pvo_num_objects + 1):  # scene set-up, not timed
        r = rng.uniform(low, high)
        a = rng.uniform(-math.pi, math.pi)
        blob = np.hypot(ix - r * math.cos(a), iy - r * math.sin(a)) <= blob_radius_cells
        mean = rng.integers(-v, v + 1, size=2)
        labels[blob] = k
        occupancy[blob] = 0.9
        pdf[:, blob] = np.exp(-((bins - mean) ** 2).sum(axis=1) / (2 * 1.5**2))[:, None]
    labels[dist <= robot_radius_cells] = settings.pvo_num_objects + 1
    pdf /= pdf.sum(axis=0, keepdims=True)
    return _PvoScene(
        geometry=geometry,
        occupancy=torch.from_numpy(occupancy.astype(np.float32)),
        velocity_pdf=torch.from_numpy(pdf.astype(np.float32)),
        labels=torch.from_numpy(labels),
        num_objects=settings.pvo_num_objects,
        robot_radius_cells=inflated_radius_cells(settings.robot_radius_m, geometry=geometry),
    )


def _velocity_square(center: tuple[int, int], half_width: int) -> torch.Tensor:
    """``(Tensor[(2h+1)^2, 2], int64)`` integer velocities ``center +- h`` per axis, vx-major."""
    r = torch.arange(-half_width, half_width + 1)
    vx, vy = torch.meshgrid(r + center[0], r + center[1], indexing="ij")
    return torch.stack([vx.reshape(-1), vy.reshape(-1)], dim=1)


def _pvo_row(
    scene: _PvoScene,
    *,
    case: str,
    robot_velocities: torch.Tensor,
    settings: BenchSettings,
    repeats: int,
    target_ms: float | None,
    progress: Callable[[str], None],
    horizon_steps: int | None = None,
) -> BenchRow:
    horizon = settings.pvo_horizon_steps if horizon_steps is None else horizon_steps

    def call() -> torch.Tensor:
        return collision_probability(
            scene.occupancy,
            scene.velocity_pdf,
            scene.labels,
            num_objects=scene.num_objects,
            geometry=scene.geometry,
            robot_velocities=robot_velocities,
            horizon_steps=horizon,
            robot_radius_cells=scene.robot_radius_cells,
        )

    num_r = robot_velocities.shape[0]
    progress(f"{case}: first call (builds the kernel's tables) ...")
    _cold_pvo_caches()
    first_call_s = _timed_s(call)
    for _ in range(max(1, settings.warmup_steps)):
        call()
    start = _cpu_mark()
    times = [_timed_s(call) for _ in range(repeats)]
    end = _cpu_mark()
    median_ms, p90_ms = _median_p90_ms(times)

    # The reference does the same work for every (v_r, t, n): time a spread of them.
    num_n = scene.geometry.num_velocity_bins
    rng = np.random.default_rng(1)
    occupancy = scene.occupancy.double().numpy()
    velocity_pdf = scene.velocity_pdf.double().numpy()
    labels = scene.labels.numpy()
    samples = settings.pvo_reference_samples
    progress(f"{case}: reference on {samples} (v_r, t, n) samples ...")
    ref_times = []
    for _ in range(samples):
        r = int(rng.integers(num_r))
        step = int(rng.integers(1, horizon + 1))
        bin_index = int(rng.integers(num_n))
        t0 = time.perf_counter()
        reference_bin_maxima(
            occupancy,
            velocity_pdf,
            labels,
            num_objects=scene.num_objects,
            geometry=scene.geometry,
            robot_velocity=(int(robot_velocities[r, 0]), int(robot_velocities[r, 1])),
            step=step,
            bin_index=bin_index,
            robot_radius_cells=scene.robot_radius_cells,
        )
        ref_times.append(time.perf_counter() - t0)
    per_triple_ms = float(np.median(ref_times)) * 1e3
    return BenchRow(
        case=case,
        size=f"{_size_label(scene.geometry)}, R={num_r}",
        median_ms=median_ms,
        p90_ms=p90_ms,
        repeats=repeats,
        target_ms=target_ms,
        reference_ms=per_triple_ms * num_r * horizon * num_n,
        reference_method=(
            f"extrapolated: reference eqs. (5)-(6) over every cell timed on {samples} sampled "
            f"(v_r, t, n) on this grid, median {per_triple_ms:.0f} ms each, "
            f"times R*T*N = {num_r}*{horizon}*{num_n}"
        ),
        foreign_cpu_share=_foreign_share(start, end),
        extra={
            "first_call_ms": first_call_s * 1e3,
            "reference_per_triple_ms": per_triple_ms,
            "num_robot_velocities": float(num_r),
            "horizon_steps": float(horizon),
            "robot_radius_cells": scene.robot_radius_cells,
        },
    )


def _cold_pvo_caches() -> None:
    """A cold start, as a node's first call: no kernel and no stencils cached.

    The caches are private to pvo; clearing them only costs the next call a build.
    """
    pvo._kernels.clear()
    pvo._stencil_cached.cache_clear()


def _serpentine(max_cells_per_step: int, step: int) -> list[tuple[int, int]]:
    """Velocities over ``[-max, max]^2`` in steps of ``step``, row by row, turning at the ends."""
    span = list(range(-max_cells_per_step, max_cells_per_step + 1, step))
    return [(vx, vy) for i, vy in enumerate(span) for vx in (span if i % 2 == 0 else span[::-1])]


def _pvo_sweep_row(
    scene: _PvoScene, *, settings: BenchSettings, progress: Callable[[str], None]
) -> BenchRow:
    top = settings.pvo_sweep_max_cells_per_step
    accel = settings.pvo_sweep_accel_cells_per_step2
    horizon = settings.pvo_horizon_steps
    w = 2 * accel + 1
    case = f"PVO {w}x{w} window sweep, T={horizon}"
    limits = VelocityLimits(
        min_cells_per_step=(-top, -top),
        max_cells_per_step=(top, top),
        accel_cells_per_step2=(accel, accel),
    )
    grid = DynamicGrid(
        geometry=scene.geometry,
        origin_cell=(0, 0),
        occupancy=scene.occupancy,
        velocity_pdf=scene.velocity_pdf,
        labels=scene.labels,
        num_objects=scene.num_objects,
    )
    currents = _serpentine(top, accel)
    progress(f"{case}: start-up (builds the kernel for [-{top}, {top}]^2) ...")
    _cold_pvo_caches()
    start_up = functools.partial(
        kernel_for,
        scene.geometry,
        robot_radius_cells=scene.robot_radius_cells,
        horizon_steps=horizon,
        max_robot_speed_cells_per_step=top,
    )
    first_call_s = _timed_s(start_up)
    kernel = start_up()
    builds = kernel.table_builds

    def cycle(current: tuple[int, int]) -> object:
        return choose_velocity(
            grid,
            current_cells_per_step=current,
            limits=limits,
            goal_offset_cells=(0.0, float(scene.geometry.size_cells[1] // 2)),
            horizon_steps=horizon,
            p_safe=0.1,
            robot_radius_cells=scene.robot_radius_cells,
            rule="pvonav",
        )

    for _ in range(settings.warmup_steps):  # the allocator, as for every case; no tables
        cycle(currents[0])
    start = _cpu_mark()
    times = [_timed_s(functools.partial(cycle, current)) for current in currents]
    end = _cpu_mark()
    median_ms, p90_ms = _median_p90_ms(times)
    worst_ms = max(times) * 1e3
    return BenchRow(
        case=case,
        size=f"{_size_label(scene.geometry)}, {len(currents)} cycles",
        median_ms=median_ms,
        p90_ms=p90_ms,
        repeats=len(times),
        target_ms=None,
        reference_ms=None,
        reference_method=(
            "not run: a sequence of planning cycles (pvonav's rule), each velocity of "
            f"[-{top}, {top}]^2 in steps of {accel} once; the goal is the worst cycle "
            f"<= {SWEEP_WORST_OVER_MEDIAN_TARGET:.0f}x the median"
        ),
        foreign_cpu_share=_foreign_share(start, end),
        extra={
            "first_call_ms": first_call_s * 1e3,
            "worst_ms": worst_ms,
            "worst_over_median": worst_ms / median_ms,
            "worst_over_median_target": SWEEP_WORST_OVER_MEDIAN_TARGET,
            "table_builds": float(kernel.table_builds - builds),
            "cycles": float(len(times)),
            "horizon_steps": float(horizon),
            "robot_radius_cells": scene.robot_radius_cells,
        },
    )


def _pvo_rows(
    *, settings: BenchSettings, repeats: int, progress: Callable[[str], None]
) -> list[BenchRow]:
    scene = _pvo_scene(settings)
    t = settings.pvo_horizon_steps
    w = 2 * settings.pvo_window_half_width + 1
    m = settings.pvo_full_map_max_cells_per_step
    window = _velocity_square(
        settings.pvo_window_center_cells_per_step, settings.pvo_window_half_width
    )
    cases: list[tuple[str, torch.Tensor, float | None, int]] = [
        (f"PVO {w}x{w} window, T={t}", window, settings.pvo_window_target_ms, t),
        (
            f"PVO full {2 * m + 1}x{2 * m + 1} map, T={t}",
            _velocity_square((0, 0), m),
            settings.pvo_full_map_target_ms,
            t,
        ),
    ]
    # A longer horizon: the cost it adds (the navigation suite chose T).
    cases += [
        (f"PVO {w}x{w} window, T={h}", window, target, h)
        for h, target in zip(
            settings.pvo_longer_horizons_steps,
            settings.pvo_longer_horizons_targets_ms,
            strict=True,
        )
    ]
    rows = []
    for case, velocities, target_ms, horizon in cases:
        row = _pvo_row(
            scene,
            case=case,
            robot_velocities=velocities,
            settings=settings,
            repeats=repeats,
            target_ms=target_ms,
            progress=progress,
            horizon_steps=horizon,
        )
        progress(_progress_line(row))
        rows.append(row)
    row = _pvo_sweep_row(scene, settings=settings, progress=progress)
    progress(_progress_line(row))
    rows.append(row)
    return rows


# --- report ---------------------------------------------------------------------------


def _progress_line(row: BenchRow) -> str:
    load = "" if row.foreign_cpu_share is None else f", others used {row.foreign_cpu_share:.0%} CPU"
    return f"{row.case} {row.size}: median {row.median_ms:.2f} ms, p90 {row.p90_ms:.2f} ms{load}"


def _fmt_ms(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:,.0f}" if value >= 1000.0 else f"{value:.2f}"


def _fmt_flag(flag: bool | None) -> str:
    return "-" if flag is None else ("yes" if flag else "NO")


_COLUMNS = (
    "case",
    "size",
    "median ms",
    "p90 ms",
    "target ms",
    "met?",
    "reference ms",
    "speedup",
    f">={SPEEDUP_TARGET:.0f}x?",
)


def format_table(rows: Sequence[BenchRow]) -> str:
    """The table, one line per row, then how each reference time was obtained."""
    cells = [
        (
            row.case,
            row.size,
            f"{row.median_ms:.2f}",
            f"{row.p90_ms:.2f}",
            _fmt_ms(row.target_ms),
            _fmt_flag(row.met),
            _fmt_ms(row.reference_ms) + f" [{i + 1}]",
            "-" if row.speedup is None else f"{row.speedup:,.0f}x",
            _fmt_flag(row.speedup_met),
        )
        for i, row in enumerate(rows)
    ]
    widths = [max(len(c[k]) for c in [_COLUMNS, *cells]) for k in range(len(_COLUMNS))]

    def line(values: Sequence[str]) -> str:
        left = values[:2]
        right = values[2:]
        return "  ".join(
            [v.ljust(w) for v, w in zip(left, widths[:2], strict=True)]
            + [v.rjust(w) for v, w in zip(right, widths[2:], strict=True)]
        )

    out = [line(_COLUMNS), "  ".join("-" * w for w in widths)]
    out += [line(c) for c in cells]
    out.append("")
    for i, row in enumerate(rows):
        out.append(f"[{i + 1}] {row.reference_method}")
    for row in rows:
        if "first_call_ms" in row.extra:
            out.append(
                f"{row.case}: first call (table build, cold caches) "
                f"{row.extra['first_call_ms']:.0f} ms, not in the median"
            )
    for row in rows:
        if "worst_over_median" in row.extra:
            ratio = row.extra["worst_over_median"]
            goal = row.extra["worst_over_median_target"]
            out.append(
                f"{row.case}: worst cycle {row.extra['worst_ms']:.2f} ms = {ratio:.2f}x the "
                f"median (goal <= {goal:.0f}x: {_fmt_flag(ratio <= goal)}); tables built "
                f"during the sweep: {row.extra['table_builds']:.0f}"
            )
    for row in rows:
        if "predict_median_ms" in row.extra:
            stages = ", ".join(f"{n} {row.extra[f'{n}_median_ms']:.2f}" for n in _BOF_STAGES)
            out.append(
                f"{row.case} {row.size} stage medians (ms): {stages}; "
                f"K={row.extra['num_objects']:.0f}"
            )
    for row in rows:
        share = row.foreign_cpu_share
        if share is not None and share > LOADED_SHARE:
            out.append(
                f"! {row.case} {row.size}: other processes used {share:.0%} of the CPUs while "
                "it was timed; with torch on every core that stalls each parallel op: rerun "
                "on a quiet machine before reading its times"
            )
    return "\n".join(out)


def _machine_info() -> dict[str, object]:
    cpu_model = platform.processor()
    try:
        for text_line in Path("/proc/cpuinfo").read_text().splitlines():
            if text_line.startswith("model name"):
                cpu_model = text_line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return {
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": None if affinity is None else len(affinity),
        "cpu_model": cpu_model,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy_version": np.__version__,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _load_average() -> list[float] | None:
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def run_cases(
    settings: BenchSettings,
    *,
    repeats: int,
    progress: Callable[[str], None],
) -> list[BenchRow]:
    """Every case, in table order: BOF rows, then PVO rows."""
    rows = _bof_rows(settings=settings, repeats=repeats, progress=progress)
    rows += _pvo_rows(settings=settings, repeats=repeats, progress=progress)
    return rows


def run_bench(
    *,
    out: Path,
    threads: int,
    repeats: int,
    quick: bool = False,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """Run every case, print the table to ``stdout``, write JSON to ``out``.

    Args:
        out: the JSON file; its parent directories are created.
        threads: torch intra-op threads for the whole run.
        repeats: timed calls per case (median and p90 over them).
        quick: tiny grids (:data:`QUICK_SETTINGS`), for a smoke test of the
            command; the timings say nothing about the targets.
        stdout: where the table goes (default ``sys.stdout``).
        stderr: where progress, one line per case, goes (default ``sys.stderr``).

    Returns:
        0 once the table and the JSON are written, whether or not targets are
        met (the table says); 2 if ``threads`` or ``repeats`` is below 1.
    """
    table_out = sys.stdout if stdout is None else stdout
    progress_out = sys.stderr if stderr is None else stderr
    if threads < 1 or repeats < 1:
        print(
            f"pvonav bench: threads and repeats must be >= 1, got {threads} and {repeats}",
            file=progress_out,
        )
        return EXIT_BAD_INPUT

    def progress(message: str) -> None:
        print(f"bench: {message}", file=progress_out, flush=True)

    settings = QUICK_SETTINGS if quick else BenchSettings()
    torch.set_num_threads(threads)
    load_before = _load_average()
    start = _cpu_mark()
    rows = run_cases(settings, repeats=repeats, progress=progress)
    end = _cpu_mark()
    share = _foreign_share(start, end)
    report = {
        "schema_version": _SCHEMA_VERSION,
        "machine": _machine_info(),
        "load": {
            "loadavg_before": load_before,
            "loadavg_after": _load_average(),
            "foreign_cpu_share": share,
            "wall_s": end.wall_s - start.wall_s,
        },
        "settings": {"quick": quick, "repeats": repeats, "threads": threads, **asdict(settings)},
        "rows": [row.to_json() for row in rows],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(rows), file=table_out)
    load_note = "" if share is None else f"; other processes used {share:.0%} of the CPUs"
    print(
        f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{os.cpu_count()} CPUs{load_note}; JSON: {out}",
        file=table_out,
    )
    return 0
