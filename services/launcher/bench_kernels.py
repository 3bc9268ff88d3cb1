"""The kernels' medians beside the stack, and the stack against its floor.

``pvonav bench --stack`` times the two kernels on the critical path once its
runs are over (:func:`run_kernels`): the BOF step and the PVO over the
robot's dynamic window, on the scenario's grid, window and horizon, with the
number of objects the stack's grids carried, at the services' torch threads,
through :func:`services.launcher.bench.run_cases` (its slow references
reduced to a token run). :class:`FloorRatios` sets the stack's p50 against
the floor chain's, and against the floor's plus the kernels'.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

from services.launcher.bench import run_cases
from services.launcher.bench_rows import BenchRow, BenchSettings
from shared.scenario import Scenario

__all__ = ["FloorRatios", "Kernels", "kernel_settings", "pick_kernels", "run_kernels"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Kernels:
    """The kernels' medians, timed in the launcher once the runs are over.

    Attributes:
        bof_step_ms: the BOF step (observe, predict, update, cluster) on the scenario's grid.
        pvo_decision_ms: the PVO over the robot's dynamic window at the scenario's horizon.
        threads: torch threads they ran on (the services': each its own).
        num_objects: objects in the PVO's scene (what the stack's grids carried).
        rows: the rows of :func:`services.launcher.bench.run_cases` they come from.
        problem: why a median is missing.
    """

    bof_step_ms: float | None
    pvo_decision_ms: float | None
    threads: int = 1
    num_objects: int = 0
    rows: tuple[BenchRow, ...] = ()
    problem: str = ""

    @property
    def total_ms(self) -> float | None:
        if self.bof_step_ms is None or self.pvo_decision_ms is None:
            return None
        return self.bof_step_ms + self.pvo_decision_ms

    def to_json(self) -> dict[str, object]:
        return {
            "bof_step_ms": self.bof_step_ms,
            "pvo_decision_ms": self.pvo_decision_ms,
            "total_ms": self.total_ms,
            "threads": self.threads,
            "num_objects": self.num_objects,
            "problem": self.problem,
            "rows": [row.to_json() for row in self.rows],
        }


def kernel_settings(scenario: Scenario, *, num_objects: int) -> BenchSettings:
    """:class:`BenchSettings` of the scenario's grid, window and horizon; references kept tiny."""
    g = scenario.geometry
    limits = scenario.velocity_limits_cells_per_step()
    accel = max(limits.accel_cells_per_step2)
    size = g.size_cells[0]
    return BenchSettings(
        bof_sizes_cells=(size,),
        bof_targets_ms=(5.0,),
        bof_reference_size_cells=16,
        bof_reference_repeats=1,
        max_velocity_cells_per_step=g.max_velocity_cells_per_step,
        cell_size_m=g.cell_size_m,
        step_s=g.step_s,
        num_beams=scenario.sensor.beams,
        pvo_size_cells=size,
        pvo_window_center_cells_per_step=(0, accel),
        pvo_window_half_width=accel,
        pvo_full_map_max_cells_per_step=accel,
        pvo_horizon_steps=scenario.planner.horizon_steps,
        pvo_longer_horizons_steps=(),
        pvo_longer_horizons_targets_ms=(),
        pvo_num_objects=num_objects,
        pvo_seen_radius_cells=scenario.sensor.range_m / g.cell_size_m,
        robot_radius_m=scenario.robot.radius_m,
        pvo_reference_samples=1,
        pvo_sweep_max_cells_per_step=accel,
        pvo_sweep_accel_cells_per_step2=accel,
    )


def pick_kernels(rows: Sequence[BenchRow], *, settings: BenchSettings, threads: int) -> Kernels:
    """The BOF step and PVO window rows of ``rows`` (by the case names bench.py gives)."""
    w = 2 * settings.pvo_window_half_width + 1
    window_case = f"PVO {w}x{w} window, T={settings.pvo_horizon_steps}"
    bof = next((r for r in rows if r.case == "BOF step"), None)
    pvo = next((r for r in rows if r.case == window_case), None)
    missing = [name for name, row in (("BOF step", bof), (window_case, pvo)) if row is None]
    return Kernels(
        bof_step_ms=None if bof is None else bof.median_ms,
        pvo_decision_ms=None if pvo is None else pvo.median_ms,
        threads=threads,
        num_objects=settings.pvo_num_objects,
        rows=tuple(r for r in (bof, pvo) if r is not None),
        problem=f"no row {missing} from bench.run_cases" if missing else "",
    )


def run_kernels(scenario: Scenario, *, num_objects: int, repeats: int, threads: int) -> Kernels:
    import torch  # noqa: PLC0415  # imported already, with the stack's modules

    settings = kernel_settings(scenario, num_objects=num_objects)
    torch.set_num_threads(threads)

    def progress(message: str) -> None:
        print(f"bench: kernels: {message}", file=sys.stderr, flush=True)

    rows = run_cases(settings, repeats=repeats, progress=progress)
    return pick_kernels(rows, settings=settings, threads=threads)


@dataclass(frozen=True, slots=True, kw_only=True)
class FloorRatios:
    """The stack's p50 against its floor's, and against the floor's plus the kernels'."""

    stack_p50_ms: float | None
    floor_p50_ms: float | None
    kernels_ms: float | None

    @property
    def over_floor(self) -> float | None:
        if self.stack_p50_ms is None or not self.floor_p50_ms:
            return None
        return self.stack_p50_ms / self.floor_p50_ms

    @property
    def explained_ms(self) -> float | None:
        if self.floor_p50_ms is None or self.kernels_ms is None:
            return None
        return self.floor_p50_ms + self.kernels_ms

    @property
    def over_floor_and_kernels(self) -> float | None:
        explained = self.explained_ms
        if self.stack_p50_ms is None or not explained:
            return None
        return self.stack_p50_ms / explained

    @property
    def unexplained_ms(self) -> float | None:
        explained = self.explained_ms
        if self.stack_p50_ms is None or explained is None:
            return None
        return self.stack_p50_ms - explained

    def to_json(self) -> dict[str, float | None]:
        return {
            "stack_p50_ms": self.stack_p50_ms,
            "floor_p50_ms": self.floor_p50_ms,
            "kernels_ms": self.kernels_ms,
            "stack_over_floor": self.over_floor,
            "stack_over_floor_and_kernels": self.over_floor_and_kernels,
            "unexplained_ms": self.unexplained_ms,
        }
