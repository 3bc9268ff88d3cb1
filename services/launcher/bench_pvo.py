"""``pvonav bench``'s PVO cases: ``collision_probability`` over the dynamic window and
the full map of robot velocities against the per-cell reference
(:mod:`services.pvo_planner.reference`), and the window sweep of planning cycles.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from services.launcher.bench_rows import (
    CPU,
    BenchRow,
    BenchSettings,
    cpu_mark,
    foreign_share,
    median_p90_ms,
    progress_line,
    size_label,
    synchronize,
    timed_s,
)
from services.pvo_planner import pvo
from services.pvo_planner.control import VelocityLimits, choose_velocity
from services.pvo_planner.pvo import collision_probability, inflated_radius_cells, kernel_for
from services.pvo_planner.reference import reference_bin_maxima
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid

__all__ = ["SWEEP_WORST_OVER_MEDIAN_TARGET", "pvo_rows"]

SWEEP_WORST_OVER_MEDIAN_TARGET = 2.0
"""No planning cycle of the window sweep may take more than this times the median."""


@dataclass(frozen=True, slots=True, kw_only=True)
class _PvoScene:
    geometry: GridGeometry
    occupancy: torch.Tensor  # [X, Y] float32
    velocity_pdf: torch.Tensor  # [N, X, Y] float32
    labels: torch.Tensor  # [X, Y] int64
    num_objects: int
    robot_radius_cells: float

    def on(self, device: torch.device) -> _PvoScene:
        """The same scene with its grid on ``device`` (itself on the CPU)."""
        if device.type == "cpu":
            return self
        return replace(
            self,
            occupancy=self.occupancy.to(device),
            velocity_pdf=self.velocity_pdf.to(device),
            labels=self.labels.to(device),
        )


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
    device: torch.device = CPU,
) -> BenchRow:
    """One PVO case: the library on ``device``, the reference on the CPU (``scene``)."""
    horizon = settings.pvo_horizon_steps if horizon_steps is None else horizon_steps
    on_device = scene.on(device)

    def call() -> torch.Tensor:
        return collision_probability(
            on_device.occupancy,
            on_device.velocity_pdf,
            on_device.labels,
            num_objects=scene.num_objects,
            geometry=scene.geometry,
            robot_velocities=robot_velocities,
            horizon_steps=horizon,
            robot_radius_cells=scene.robot_radius_cells,
        )

    num_r = robot_velocities.shape[0]
    progress(f"{case}: first call (builds the kernel's tables) ...")
    pvo.clear_caches()  # a cold start, as a node's first call
    first_call_s = timed_s(call, device=device)
    for _ in range(max(1, settings.warmup_steps)):
        call()
    synchronize(device)
    start = cpu_mark()
    times = [timed_s(call, device=device) for _ in range(repeats)]
    end = cpu_mark()
    median_ms, p90_ms = median_p90_ms(times)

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
        size=f"{size_label(scene.geometry)}, R={num_r}",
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
        foreign_cpu_share=foreign_share(start, end),
        extra={
            "first_call_ms": first_call_s * 1e3,
            "reference_per_triple_ms": per_triple_ms,
            "num_robot_velocities": float(num_r),
            "horizon_steps": float(horizon),
            "robot_radius_cells": scene.robot_radius_cells,
        },
    )


def _serpentine(max_cells_per_step: int, step: int) -> list[tuple[int, int]]:
    """Velocities over ``[-max, max]^2`` in steps of ``step``, row by row, turning at the ends."""
    span = list(range(-max_cells_per_step, max_cells_per_step + 1, step))
    return [(vx, vy) for i, vy in enumerate(span) for vx in (span if i % 2 == 0 else span[::-1])]


def _pvo_sweep_row(
    scene: _PvoScene,
    *,
    settings: BenchSettings,
    progress: Callable[[str], None],
    device: torch.device = CPU,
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
    on_device = scene.on(device)
    grid = DynamicGrid(
        geometry=scene.geometry,
        origin_cell=(0, 0),
        occupancy=on_device.occupancy,
        velocity_pdf=on_device.velocity_pdf,
        labels=on_device.labels,
        num_objects=scene.num_objects,
    )
    currents = _serpentine(top, accel)
    progress(f"{case}: start-up (builds the kernel for [-{top}, {top}]^2) ...")
    pvo.clear_caches()  # a cold start, as a node's first call
    start_up = functools.partial(
        kernel_for,
        scene.geometry,
        robot_radius_cells=scene.robot_radius_cells,
        horizon_steps=horizon,
        max_robot_speed_cells_per_step=top,
        device=device,
    )
    first_call_s = timed_s(start_up, device=device)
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
    synchronize(device)
    start = cpu_mark()
    times = [timed_s(functools.partial(cycle, current), device=device) for current in currents]
    end = cpu_mark()
    median_ms, p90_ms = median_p90_ms(times)
    worst_ms = max(times) * 1e3
    return BenchRow(
        case=case,
        size=f"{size_label(scene.geometry)}, {len(currents)} cycles",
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
        foreign_cpu_share=foreign_share(start, end),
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


def pvo_rows(
    *,
    settings: BenchSettings,
    repeats: int,
    progress: Callable[[str], None],
    device: torch.device = CPU,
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
            device=device,
        )
        progress(progress_line(row))
        rows.append(row)
    row = _pvo_sweep_row(scene, settings=settings, progress=progress, device=device)
    progress(progress_line(row))
    rows.append(row)
    return rows
