"""Oracle grids: the dynamic grid a perfect (or Gaussian-blurred) estimator would hand the planner.

These are the paper's inputs (a) "perfect knowledge of grid and velocity"
and (b) "Gaussian velocity uncertainty, σ = 1.5 cells/step around the true
value" (the paper's experiments), built straight from the simulator's truth, with
no sensor and no filter in between. Pure: numpy and torch, no bus, no clock.

Choices made here (the brief left them open):

* **Occupancy.** A cell is occupied (1.0) when the obstacle covers any part
  of it with positive area: its centre lies inside the obstacle, or the
  obstacle's boundary crosses the cell. A cell the outline only touches along
  its border is not occupied. Every other cell is free (0.0): the oracle sees
  everything, occluded or not.
* **Velocity histograms.** The true velocity in cells/step is clipped into
  ``[-V, V]`` per axis. ``"perfect"`` splits it bilinearly over the four
  nearest integer bins (``max(0, 1 - |b - v|)`` per axis, so an integer
  velocity fills exactly one bin). ``"gaussian"`` samples
  ``exp(-|b - v|^2 / (2 σ^2))`` at the integer bins and normalises over the
  grid's bins (truncated at ``±V``, so the spread shrinks near the edges);
  it applies to moving obstacles only, since the map of static obstacles is
  known: a wall keeps the exact zero bin.
* **Labels.** Obstacle ``k`` of ``World.obstacle_states()`` (static ones first,
  then moving ones, in file order) is object ``k + 1``, whether or not it is
  on the grid, so a label names the same obstacle at every step and
  ``K`` is the number of obstacles. Where obstacles overlap, the later one
  wins (a moving obstacle over a wall). Free cells are ``-1``.
* **Robot.** Cells whose centre lies inside the robot's disc (and always the
  centre cell) get label ``K + 1``, occupancy 0 and a uniform histogram. An
  obstacle cell overlapping the robot's disc stays the obstacle's: hiding a
  real obstacle under the robot's label would hide a collision.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal, TypeAlias

import numpy as np
import numpy.typing as npt
import torch

from services.sensor_sim.geometry import point_in_polygon
from services.sensor_sim.world import ObstacleState, World
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, DynamicGrid

__all__ = ["OracleMode", "obstacle_cells", "oracle_grid", "velocity_histogram"]

OracleMode: TypeAlias = Literal["perfect", "gaussian"]
FloatArray: TypeAlias = npt.NDArray[np.float64]
BoolArray: TypeAlias = npt.NDArray[np.bool_]

# Cells are shrunk by this much (metres) in the overlap test, so an outline
# lying exactly on a cell border (a box edge at x = 0.05 with q = 0.1) does
# not mark the neighbouring cell.
_BORDER_EPS_M = 1e-9


def velocity_histogram(
    velocity_cells_per_step: tuple[float, float] | FloatArray,
    *,
    geometry: GridGeometry,
    mode: OracleMode,
    sigma_cells_per_step: float,
) -> FloatArray:
    """The velocity pdf over the grid's bins for one true velocity.

    Args:
        velocity_cells_per_step: ``(vx, vy)``, clipped into ``[-V, V]``.
        geometry: gives ``V`` and the bin order (vx major).
        mode: ``"perfect"`` (bilinear) or ``"gaussian"`` (discretised Gaussian).
        sigma_cells_per_step: the Gaussian's standard deviation per axis (``"gaussian"``).

    Returns:
        ``(ndarray[N], float64)`` summing to 1.
    """
    v = geometry.max_velocity_cells_per_step
    bins = np.arange(-v, v + 1, dtype=np.float64)  # [2V+1]
    true = np.clip(np.asarray(velocity_cells_per_step, dtype=np.float64), -v, v)
    offsets = bins[None, :] - true[:, None]  # [2, 2V+1]
    if mode == "perfect":
        per_axis = np.maximum(0.0, 1.0 - np.abs(offsets))
    elif mode == "gaussian":
        if not (math.isfinite(sigma_cells_per_step) and sigma_cells_per_step > 0.0):
            raise ValueError(f"sigma_cells_per_step must be > 0, got {sigma_cells_per_step}")
        per_axis = np.exp(-0.5 * (offsets / sigma_cells_per_step) ** 2)
    else:
        raise ValueError(f"mode must be 'perfect' or 'gaussian', got {mode!r}")
    joint = np.outer(per_axis[0], per_axis[1]).ravel()  # [N], vx major
    normalised: FloatArray = joint / joint.sum()
    return normalised


def obstacle_cells(
    obstacle: ObstacleState, *, geometry: GridGeometry, origin_cell: tuple[int, int]
) -> BoolArray:
    """Cells an obstacle covers (any part with positive area).

    Args:
        obstacle: disc, box or polygon in the world frame.
        geometry: the grid.
        origin_cell: world cell of the grid's centre cell.

    Returns:
        ``(ndarray[X, Y], bool)``.
    """
    nx, ny = geometry.size_cells
    q = geometry.cell_size_m
    cx, cy = geometry.center_index
    mask = np.zeros((nx, ny), dtype=np.bool_)
    if obstacle.radius_m is not None:
        lo = obstacle.position_m - obstacle.radius_m
        hi = obstacle.position_m + obstacle.radius_m
    else:
        assert obstacle.vertices_m is not None
        lo = obstacle.vertices_m.min(axis=0)
        hi = obstacle.vertices_m.max(axis=0)
    # Only the cells under the obstacle's bounding box can overlap it.
    first = np.floor(lo / q + 0.5).astype(np.int64) - np.array(origin_cell) + np.array([cx, cy])
    last = np.floor(hi / q + 0.5).astype(np.int64) - np.array(origin_cell) + np.array([cx, cy])
    i0, j0 = max(int(first[0]), 0), max(int(first[1]), 0)
    i1, j1 = min(int(last[0]), nx - 1), min(int(last[1]), ny - 1)
    if i0 > i1 or j0 > j1:
        return mask
    ix = np.arange(i0, i1 + 1)
    iy = np.arange(j0, j1 + 1)
    xs = (ix - cx + origin_cell[0]) * q  # [W]
    ys = (iy - cy + origin_cell[1]) * q  # [H]
    half = 0.5 * q - _BORDER_EPS_M
    vertices = obstacle.vertices_m
    if vertices is not None and _is_axis_aligned_box(vertices):
        # Walls and moving boxes: the overlap is a product of two intervals.
        (x0, y0), (x1, y1) = vertices.min(axis=0), vertices.max(axis=0)
        in_x = (xs + half >= x0) & (xs - half <= x1)  # [W]
        in_y = (ys + half >= y0) & (ys - half <= y1)  # [H]
        window = in_x[:, None] & in_y[None, :]  # [W, H]
    else:
        centers = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)  # [W*H, 2]
        if obstacle.radius_m is not None:
            nearest = np.clip(obstacle.position_m[None, :], centers - half, centers + half)
            gap = nearest - obstacle.position_m[None, :]
            flat = np.sum(gap * gap, axis=1) < obstacle.radius_m**2
        else:
            assert vertices is not None
            flat = point_in_polygon(centers, vertices) | _edges_cross_squares(
                centers, vertices, half_m=half
            )
        window = flat.reshape(ix.size, iy.size)
    mask[i0 : i1 + 1, j0 : j1 + 1] = window
    return mask


def _is_axis_aligned_box(vertices_m: FloatArray) -> bool:
    if vertices_m.shape[0] != 4:
        return False
    edges = np.roll(vertices_m, -1, axis=0) - vertices_m  # [4, 2]
    return bool(np.all((edges[:, 0] == 0.0) | (edges[:, 1] == 0.0)))


def _edges_cross_squares(
    centers_m: FloatArray, vertices_m: FloatArray, *, half_m: float
) -> BoolArray:
    """Whether any edge of a closed outline meets each closed square (separating axes).

    Args:
        centers_m: ``[M, 2]`` square centres.
        vertices_m: ``[V, 2]`` outline.
        half_m: the squares' half side.

    Returns:
        ``[M]`` bool.
    """
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    c = centers_m[:, None, :]  # [M, 1, 2]
    # Axis x and y: the segment's bounding box meets the square.
    overlap_x = (np.minimum(a[:, 0], b[:, 0]) <= c[..., 0] + half_m) & (
        np.maximum(a[:, 0], b[:, 0]) >= c[..., 0] - half_m
    )  # [M, V]
    overlap_y = (np.minimum(a[:, 1], b[:, 1]) <= c[..., 1] + half_m) & (
        np.maximum(a[:, 1], b[:, 1]) >= c[..., 1] - half_m
    )
    # Axis normal to the segment: the square's projection reaches the segment's line.
    e = b - a  # [V, 2]
    normal = np.stack([-e[:, 1], e[:, 0]], axis=1)  # [V, 2]
    offset = np.sum((c - a[None, :, :]) * normal[None, :, :], axis=2)  # [M, V]
    reach = half_m * (np.abs(normal[:, 0]) + np.abs(normal[:, 1]))  # [V]
    crosses = overlap_x & overlap_y & (np.abs(offset) <= reach[None, :])
    return np.any(crosses, axis=1)  # type: ignore[no-any-return]


def oracle_grid(
    world_or_obstacles: World | Sequence[ObstacleState],
    *,
    geometry: GridGeometry,
    robot_position_m: tuple[float, float] | FloatArray,
    mode: OracleMode,
    sigma_cells_per_step: float,
    robot_radius_m: float,
) -> DynamicGrid:
    """The dynamic grid of perfect knowledge around the robot (see the module doc).

    Args:
        world_or_obstacles: a world (its obstacles now) or obstacles in label order.
        geometry: the grid; it is centred on ``geometry.origin_cell_for(robot_position_m)``.
        robot_position_m: the robot's centre in the world.
        mode: ``"perfect"`` or ``"gaussian"`` velocity knowledge.
        sigma_cells_per_step: the Gaussian's σ (ignored by ``"perfect"``).
        robot_radius_m: the robot's disc, for its cells.

    Returns:
        occupancy ``(Tensor[X, Y], float32)``, velocity_pdf ``(Tensor[N, X, Y],
        float32)``, labels ``(Tensor[X, Y], int64)``, ``num_objects`` = the
        number of obstacles.
    """
    obstacles = (
        world_or_obstacles.obstacle_states()
        if isinstance(world_or_obstacles, World)
        else list(world_or_obstacles)
    )
    position = np.asarray(robot_position_m, dtype=np.float64)
    origin = geometry.origin_cell_for((float(position[0]), float(position[1])))
    nx, ny = geometry.size_cells
    n_bins = geometry.num_velocity_bins
    k = len(obstacles)
    occupancy = np.zeros((nx, ny), dtype=np.float32)
    labels = np.full((nx, ny), LABEL_FREE, dtype=np.int64)
    # Each cell's histogram is a row of `histograms`: row 0 uniform (free and
    # robot cells), row k obstacle k's; one gather builds the [N, X, Y] pdf.
    histograms = np.full((k + 1, n_bins), 1.0 / n_bins, dtype=np.float32)  # [K+1, N]
    row = np.zeros((nx, ny), dtype=np.int64)

    dx, dy = geometry.cell_centers_m()  # [X, Y] offsets from the centre cell's centre
    q = geometry.cell_size_m
    rx = dx + origin[0] * q - position[0]
    ry = dy + origin[1] * q - position[1]
    robot_cells = rx * rx + ry * ry <= robot_radius_m * robot_radius_m
    robot_cells[geometry.center_index] = True
    labels[robot_cells] = k + 1

    per_step = geometry.step_s / q  # m/s -> cells/step
    for label, obstacle in enumerate(obstacles, start=1):
        cells = obstacle_cells(obstacle, geometry=geometry, origin_cell=origin)
        if not cells.any():
            continue
        histogram = velocity_histogram(
            obstacle.velocity_mps * per_step,
            geometry=geometry,
            # The map of static obstacles is known: no velocity uncertainty.
            mode=mode if obstacle.moving else "perfect",
            sigma_cells_per_step=sigma_cells_per_step,
        )
        occupancy[cells] = 1.0
        labels[cells] = label
        row[cells] = label
        histograms[label] = histogram
    velocity_pdf = np.take(np.ascontiguousarray(histograms.T), row, axis=1)  # [N, X, Y]
    return DynamicGrid(
        geometry=geometry,
        origin_cell=origin,
        occupancy=torch.from_numpy(occupancy),
        velocity_pdf=torch.from_numpy(velocity_pdf),
        labels=torch.from_numpy(labels),
        num_objects=k,
    )
