"""``pvonav bench``'s BOF case: the filter's step (observe, predict, update, cluster)
against its slow reference (:mod:`services.bof_estimator.reference`).

The scene: a robot circling among oscillating discs, scanned by a full-circle
laser (:func:`_bof_scene`). The reference step is timed on a small grid and
extrapolated per cell to the big ones (:mod:`services.launcher.bench` says why
that holds).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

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
from shared.geometry import GridGeometry

__all__ = ["BOF_STAGES", "bof_rows"]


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


BOF_STAGES = ("observe", "predict", "update", "cluster")


class _BofRunner:
    """Steps the library's BOF through a scene on ``device``, timing each stage."""

    def __init__(self, scene: _BofScene, *, device: torch.device = CPU) -> None:
        self.scene = scene
        self.device = device
        self.state: BofState = prior_state(scene.geometry, device=device)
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
            device=self.device,
        )

    def shift(self, scan: _Scan) -> tuple[int, int]:
        if self.origin_cell is None:
            return (0, 0)
        return (
            scan.origin_cell[0] - self.origin_cell[0],
            scan.origin_cell[1] - self.origin_cell[1],
        )

    def step(self) -> tuple[float, ...]:
        """One filter cycle on the next scan; seconds per stage, in ``BOF_STAGES`` order."""
        s = self.scene
        scan = s.scans[self.index % len(s.scans)]
        self.index += 1
        sync = functools.partial(synchronize, self.device)
        t0 = time.perf_counter()
        observed = self.observe(scan)
        sync()
        t1 = time.perf_counter()
        predicted = predict(
            self.state, geometry=s.geometry, params=s.params, ego_shift_cells=self.shift(scan)
        )
        sync()
        t2 = time.perf_counter()
        state = update(predicted, observed)
        sync()
        t3 = time.perf_counter()
        _, self.num_objects = cluster(
            state,
            observed_occupancy=observed,
            geometry=s.geometry,
            params=s.params,
            robot_radius_cells=s.robot_radius_cells,
        )
        sync()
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


def _bof_library_row(
    size_cells: int,
    *,
    settings: BenchSettings,
    repeats: int,
    target_ms: float | None,
    reference_per_cell_ms: float,
    reference_method: str,
    case: str,
    device: torch.device,
) -> BenchRow:
    scene = _bof_scene(size_cells, settings=settings, num_steps=settings.warmup_steps + repeats)
    runner = _BofRunner(scene, device=device)
    for _ in range(settings.warmup_steps):
        runner.step()
    start = cpu_mark()
    stages = [runner.step() for _ in range(repeats)]
    end = cpu_mark()
    median_ms, p90_ms = median_p90_ms([sum(st) for st in stages])
    extra = {
        f"{name}_median_ms": median_p90_ms([st[i] for st in stages])[0]
        for i, name in enumerate(BOF_STAGES)
    }
    extra["num_objects"] = float(runner.num_objects)
    extra["reference_per_cell_us"] = reference_per_cell_ms * 1e3
    nx, ny = scene.geometry.size_cells
    return BenchRow(
        case=case,
        size=size_label(scene.geometry),
        median_ms=median_ms,
        p90_ms=p90_ms,
        repeats=repeats,
        target_ms=target_ms,
        reference_ms=reference_per_cell_ms * nx * ny,
        reference_method=reference_method,
        foreign_cpu_share=foreign_share(start, end),
        extra=extra,
    )


def bof_rows(
    *,
    settings: BenchSettings,
    repeats: int,
    progress: Callable[[str], None],
    device: torch.device = CPU,
) -> list[BenchRow]:
    size = settings.bof_reference_size_cells
    scene = _bof_scene(size, settings=settings, num_steps=settings.warmup_steps + 1)
    runner = _BofRunner(scene)  # on the CPU, where the reference reads its state
    for _ in range(settings.warmup_steps):
        runner.step()  # a state with objects and velocities for the reference to chew on
    progress(f"BOF reference step on {size_label(scene.geometry)} ...")
    ref_s = float(
        np.median(
            [
                timed_s(lambda: _bof_reference_step(runner))
                for _ in range(settings.bof_reference_repeats)
            ]
        )
    )
    per_cell_ms = ref_s * 1e3 / (size * size)
    runs = settings.bof_reference_repeats
    ref_label = size_label(scene.geometry)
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
            device=device,
        )
        progress(progress_line(row))
        rows.append(row)
    row = _bof_library_row(
        size,
        settings=settings,
        repeats=repeats,
        target_ms=None,
        reference_per_cell_ms=per_cell_ms,
        reference_method=f"measured: reference step on this grid (median of {runs} runs)",
        case="BOF step (reference size)",
        device=device,
    )
    progress(progress_line(row))
    rows.append(row)
    return rows
