"""Grid geometry and units: the one place that converts metres and seconds to cells and steps.

Conventions (every service and kernel follows them):

* Interfaces speak SI: metres, seconds, metres per second, radians.
* The grid is **robot-centric and world-aligned**: its axes are the world's
  (odometry frame's) x and y, and its centre cell holds the robot. Because
  the robot is holonomic the grid does not rotate with it; a scan taken in
  the robot frame is rotated by the robot's yaw before it is rasterised.
* Grid tensors are indexed ``[ix, iy]``: the first axis is world x, the
  second world y, so a tensor of shape ``[X, Y]`` is ``size_cells``.
* The grid's centre cell is ``(X // 2, Y // 2)``. The grid is anchored to a
  world cell, ``origin_cell = round(robot_position_m / cell_size_m)``: the
  robot sits within half a cell of the centre cell's centre, and the
  ego-motion shift between two steps is the change of ``origin_cell``
  (whole cells; the remainder stays in the robot's sub-cell offset).
* Velocities inside the grid are integers in cells per step,
  ``[vx, vy]``, both in ``[-V, V]``; there are ``N = (2V + 1) ** 2`` bins,
  ordered with vx major: bin ``n`` is ``(n // (2V+1) - V, n % (2V+1) - V)``.
  Velocities are world-frame (ground) velocities: the grid is
  ego-motion-compensated, so a static wall has velocity zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["GridGeometry"]


@dataclass(frozen=True, slots=True, kw_only=True)
class GridGeometry:
    """Size, resolution, time step and velocity range of a robot-centric grid.

    Attributes:
        size_cells: ``(X, Y)`` cells along world x and world y.
        cell_size_m: side ``q`` of a square cell.
        step_s: time step ``tau``.
        max_velocity_cells_per_step: ``V``; velocity bins span ``[-V, V]`` per axis.
    """

    size_cells: tuple[int, int]
    cell_size_m: float
    step_s: float
    max_velocity_cells_per_step: int

    def __post_init__(self) -> None:
        nx, ny = self.size_cells
        if nx < 3 or ny < 3:
            raise ValueError(f"size_cells must be at least (3, 3), got {self.size_cells}")
        if not (math.isfinite(self.cell_size_m) and self.cell_size_m > 0.0):
            raise ValueError(f"cell_size_m must be finite and > 0, got {self.cell_size_m}")
        if not (math.isfinite(self.step_s) and self.step_s > 0.0):
            raise ValueError(f"step_s must be finite and > 0, got {self.step_s}")
        v = self.max_velocity_cells_per_step
        if v < 0 or 2 * v + 1 > min(nx, ny):
            raise ValueError(
                f"max_velocity_cells_per_step must be in [0, {(min(nx, ny) - 1) // 2}], got {v}"
            )

    # --- cells ---------------------------------------------------------------

    @property
    def center_index(self) -> tuple[int, int]:
        """Index ``(ix, iy)`` of the robot's cell."""
        return self.size_cells[0] // 2, self.size_cells[1] // 2

    def origin_cell_for(self, position_m: tuple[float, float]) -> tuple[int, int]:
        """World cell that anchors a grid centred on a robot at ``position_m``."""
        # floor(x + 0.5), not round(): Python's round() goes to even at half cells and
        # would disagree with world_to_index.
        q = self.cell_size_m
        return math.floor(position_m[0] / q + 0.5), math.floor(position_m[1] / q + 0.5)

    def cell_centers_m(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Offsets from the centre cell's centre to every cell centre.

        Returns:
            ``(dx_m, dy_m)``, each ``[X, Y]`` float64.
        """
        cx, cy = self.center_index
        q = self.cell_size_m
        ix = (np.arange(self.size_cells[0], dtype=np.float64) - cx) * q
        iy = (np.arange(self.size_cells[1], dtype=np.float64) - cy) * q
        dx, dy = np.meshgrid(ix, iy, indexing="ij")
        return dx, dy

    def world_to_index(
        self, xy_m: npt.NDArray[np.float64], *, origin_cell: tuple[int, int]
    ) -> npt.NDArray[np.int64]:
        """Grid index of world points (may fall outside the grid).

        Args:
            xy_m: ``[..., 2]`` world positions.
            origin_cell: world cell of the grid's centre cell.

        Returns:
            ``[..., 2]`` int64 indices ``(ix, iy)``.
        """
        q = self.cell_size_m
        cx, cy = self.center_index
        world_cell = np.floor(np.asarray(xy_m, dtype=np.float64) / q + 0.5).astype(np.int64)
        index: npt.NDArray[np.int64] = world_cell - np.array(origin_cell, dtype=np.int64)
        return index + np.array([cx, cy], dtype=np.int64)

    def index_to_world(
        self, index: npt.NDArray[np.int64], *, origin_cell: tuple[int, int]
    ) -> npt.NDArray[np.float64]:
        """World position of cell centres ``[..., 2]`` from grid indices ``[..., 2]``."""
        cx, cy = self.center_index
        world_cell = np.asarray(index, dtype=np.int64) - np.array([cx, cy]) + np.array(origin_cell)
        world_m: npt.NDArray[np.float64] = world_cell.astype(np.float64) * self.cell_size_m
        return world_m

    # --- velocities ----------------------------------------------------------

    @property
    def velocity_side(self) -> int:
        """Bins per axis, ``2V + 1``."""
        return 2 * self.max_velocity_cells_per_step + 1

    @property
    def num_velocity_bins(self) -> int:
        """``N = (2V + 1) ** 2``."""
        return self.velocity_side**2

    def velocity_bins(self) -> npt.NDArray[np.int64]:
        """Integer velocity of every bin, ``[N, 2]`` int64 ``(vx, vy)`` in cells per step."""
        v = self.max_velocity_cells_per_step
        r = np.arange(-v, v + 1, dtype=np.int64)
        vx, vy = np.meshgrid(r, r, indexing="ij")
        return np.stack([vx.ravel(), vy.ravel()], axis=1)

    def bin_index(self, vx_cells_per_step: int, vy_cells_per_step: int) -> int:
        """Bin of an integer velocity; raises if outside ``[-V, V]``."""
        v = self.max_velocity_cells_per_step
        if abs(vx_cells_per_step) > v or abs(vy_cells_per_step) > v:
            raise ValueError(
                f"velocity ({vx_cells_per_step}, {vy_cells_per_step}) outside [-{v}, {v}]"
            )
        return (vx_cells_per_step + v) * self.velocity_side + (vy_cells_per_step + v)

    # --- units ---------------------------------------------------------------

    def mps_to_cells_per_step(self, speed_mps: float) -> float:
        return speed_mps * self.step_s / self.cell_size_m

    def cells_per_step_to_mps(self, speed_cells_per_step: float) -> float:
        return speed_cells_per_step * self.cell_size_m / self.step_s

    def m_to_cells(self, length_m: float) -> float:
        return length_m / self.cell_size_m

    def mps2_to_cells_per_step2(self, accel_mps2: float) -> float:
        return accel_mps2 * self.step_s * self.step_s / self.cell_size_m
