"""The viewer's collision-probability map over velocities: ``P_{0:T}`` of every velocity of
the scenario's window, on the latest grid, as a ``foxglove.Grid`` in
:data:`shared.viz.convert.VELOCITY_FRAME` (one metre stands for one m/s).

Proposals carry only the chosen velocity's numbers, so the viewer computes the map
itself, with the planner's kernel (:func:`services.pvo_planner.pvo.collision_probability`,
imported when the first map is asked for).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from foxglove.messages import Grid, PackedElementField, PackedElementFieldNumericType, Vector2

from shared.messages import GridMsg
from shared.viz.convert import VELOCITY_FRAME, pose, timestamp

if TYPE_CHECKING:
    from shared.scenario import Scenario

__all__ = [
    "CollisionMap",
    "VelocityWindow",
    "collision_map",
    "collision_map_grid",
    "velocity_window",
]


@dataclass(frozen=True, slots=True, kw_only=True)
class VelocityWindow:
    """The box of integer robot velocities (cells per step) a map covers, both ends in."""

    min_cells_per_step: tuple[int, int]
    max_cells_per_step: tuple[int, int]
    horizon_steps: int
    robot_radius_cells: float

    def __post_init__(self) -> None:
        for axis in (0, 1):
            if self.min_cells_per_step[axis] > self.max_cells_per_step[axis]:
                raise ValueError(
                    f"VelocityWindow: min {self.min_cells_per_step} above max "
                    f"{self.max_cells_per_step} on axis {axis}"
                )
        if self.horizon_steps < 1:
            raise ValueError(f"VelocityWindow.horizon_steps must be >= 1, got {self.horizon_steps}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(columns, rows)``: velocities along vx, along vy."""
        return (
            self.max_cells_per_step[0] - self.min_cells_per_step[0] + 1,
            self.max_cells_per_step[1] - self.min_cells_per_step[1] + 1,
        )

    def velocities(self) -> npt.NDArray[np.int64]:
        """``(ndarray[R, 2], int64)`` every velocity, vy major (Foxglove's row order)."""
        vx = np.arange(self.min_cells_per_step[0], self.max_cells_per_step[0] + 1)
        vy = np.arange(self.min_cells_per_step[1], self.max_cells_per_step[1] + 1)
        gy, gx = np.meshgrid(vy, vx, indexing="ij")  # [rows, columns]
        return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.int64)


def velocity_window(scenario: Scenario) -> VelocityWindow:
    """The scenario's whole velocity window, with the planner's horizon and radius.

    The radius is the planner's (``services/pvo_planner/planner.py``): robot
    radius plus footprint margin, in cells.
    """
    limits = scenario.velocity_limits_cells_per_step()
    return VelocityWindow(
        min_cells_per_step=limits.min_cells_per_step,
        max_cells_per_step=limits.max_cells_per_step,
        horizon_steps=scenario.planner.horizon_steps,
        robot_radius_cells=(scenario.robot.radius_m + scenario.planner.footprint_margin_m)
        / scenario.geometry.cell_size_m,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CollisionMap:
    """``P_{0:T}`` over a velocity window, from one grid.

    Attributes:
        window: the velocities.
        p_collision: ``(ndarray[rows, columns], float32)``, ``[j, i]`` for
            ``vx = min_x + i``, ``vy = min_y + j``.
        velocity_unit_mps: one cell per step in m/s.
        stamp_ns: the grid's.
    """

    window: VelocityWindow
    p_collision: npt.NDArray[np.float32]
    velocity_unit_mps: float
    stamp_ns: int


def collision_map(msg: GridMsg, *, window: VelocityWindow) -> CollisionMap:
    """``P_{0:T}`` of every velocity of ``window`` (eqs. (5)-(9)) on the grid of ``msg``."""
    import torch  # noqa: PLC0415  # ~2 s to import: only when a map is asked for

    from services.pvo_planner.pvo import collision_probability  # noqa: PLC0415

    grid = msg.to_grid()
    cumulative = collision_probability(
        grid.occupancy,
        grid.velocity_pdf,
        grid.labels,
        num_objects=grid.num_objects,
        geometry=grid.geometry,
        robot_velocities=torch.from_numpy(window.velocities()),
        horizon_steps=window.horizon_steps,
        robot_radius_cells=window.robot_radius_cells,
    )  # [R, T]
    columns, rows = window.shape
    p = cumulative[:, -1].numpy().astype(np.float32).reshape(rows, columns)
    geometry = msg.geometry
    return CollisionMap(
        window=window,
        p_collision=p,
        velocity_unit_mps=geometry.cell_size_m / geometry.step_s,
        stamp_ns=msg.stamp_ns,
    )


def collision_map_grid(cmap: CollisionMap) -> Grid:
    """``foxglove.Grid`` (one float32 field ``p_collision``) in :data:`VELOCITY_FRAME`."""
    unit = cmap.velocity_unit_mps
    columns, _rows = cmap.window.shape
    lo_x, lo_y = cmap.window.min_cells_per_step
    return Grid(
        timestamp=timestamp(cmap.stamp_ns),
        frame_id=VELOCITY_FRAME,
        pose=pose((lo_x - 0.5) * unit, (lo_y - 0.5) * unit),
        column_count=columns,
        cell_size=Vector2(x=unit, y=unit),
        row_stride=4 * columns,
        cell_stride=4,
        fields=[
            PackedElementField(
                name="p_collision", offset=0, type=PackedElementFieldNumericType.Float32
            )
        ],
        data=np.ascontiguousarray(cmap.p_collision, dtype="<f4").tobytes(),
    )
