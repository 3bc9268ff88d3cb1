"""What the planner knows of the static world, folded into the dynamic grid it plans on.

The laser alone leaves two things the constant-velocity PVO reads as danger
where there is none (measured on a 2 m corridor and a 1.2 m gap, README's
notes on the method):

* **Walls look like they could move.** A wall cell's velocity histogram is
  fed, at every prediction, by the unknown space behind the wall (0.5,
  uniform velocities), so the BOF gives a wall cell mass on velocities that
  point at the robot; along the wall its velocity is unobservable anyway
  (the aperture problem). A cell that the static map says is occupied is a
  wall: occupancy 1, velocity 0, one object of its own. So is a cell the BOF
  holds as an object within one cell of the map's wall: the laser's hits on
  a wall's face fall in the row of cells in front of the rasterised wall.
* **Unknown space behind a wall could reach the robot through the wall.**
  An obstacle hidden in unknown space moves at most ``V`` cells per step on
  each axis, and not through walls; a cell whose shortest path to the robot
  around the static map (8-connected, chessboard metric) is longer than
  ``reach_cells`` cannot reach any cell the robot sweeps within the horizon,
  so it takes no part. The bound is conservative: a constant-velocity
  obstacle moves in a straight line, and the path is allowed to bend.

Pure: tensors in, a grid out.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from scipy import ndimage
from torch import Tensor

from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid

_EIGHT = np.ones((3, 3), dtype=np.bool_)

__all__ = ["geodesic_reach", "with_static_map", "with_unknown_occupancy", "without_thin_unknown"]


def geodesic_reach(barrier: Tensor, *, start_index: tuple[int, int], reach_cells: int) -> Tensor:
    """Cells within ``reach_cells`` chessboard steps of ``start_index``, around barriers.

    Args:
        barrier: ``(Tensor[X, Y], bool)`` cells nothing passes through.
        start_index: ``(ix, iy)`` where the search starts (reached even if a barrier).
        reach_cells: steps allowed, ``>= 0``.

    Returns:
        ``(Tensor[X, Y], bool)``; barrier cells next to a reached cell are reached
        too (a wall's face is where an obstacle would stop), but never expanded.
    """
    if reach_cells < 0:
        raise ValueError(f"reach_cells must be >= 0, got {reach_cells}")
    blocked = barrier.detach().cpu().numpy().astype(np.bool_)
    seed = np.zeros_like(blocked)
    seed[start_index] = True
    # Geodesic dilation in C: each iteration grows by one chessboard step, only into
    # passable cells (the start itself is kept even if a barrier).
    reached = seed
    if reach_cells > 0:
        reached = ndimage.binary_dilation(
            seed, structure=_EIGHT, iterations=reach_cells, mask=~blocked | seed
        )
    faces = ndimage.binary_dilation(reached, structure=_EIGHT) & blocked
    return torch.from_numpy(reached | faces)


def with_static_map(grid: DynamicGrid, static_cells: Tensor, *, reach_cells: int) -> DynamicGrid:
    """The grid with the static map's cells as a still wall and unreachable unknown space dropped.

    Args:
        grid: the dynamic grid from the estimator (or an oracle).
        static_cells: ``(Tensor[X, Y], bool)`` cells the static map holds occupied,
            aligned with ``grid``.
        reach_cells: how far (chessboard cells, around the map's walls) unknown
            space can matter: ``V T + rho + v_robot T`` covers an obstacle at the
            grid's top speed meeting the robot's fastest candidate within ``T`` steps.

    Returns:
        A new grid: static cells (not the robot's) have occupancy 1, all velocity
        mass on 0 and label ``K + 1`` (one more object; the robot becomes
        ``K + 2``); unknown cells out of reach are free.
    """
    if tuple(static_cells.shape) != tuple(grid.occupancy.shape):
        raise ValueError(
            f"static_cells shape {tuple(static_cells.shape)} != {tuple(grid.occupancy.shape)}"
        )
    labels = grid.labels
    robot = labels == grid.robot_label
    mapped = static_cells.to(torch.bool)
    beside = F.max_pool2d(mapped.to(torch.float32)[None, None], 3, stride=1, padding=1)[0, 0] > 0
    seen_object = (labels >= 1) & (labels <= grid.num_objects)
    wall = (mapped | (beside & seen_object)) & ~robot
    if not bool(wall.any()):
        return grid
    cx, cy = grid.geometry.center_index
    reached = geodesic_reach(wall, start_index=(cx, cy), reach_cells=reach_cells)
    wall_label = grid.num_objects + 1
    new_labels = torch.where(robot, wall_label + 1, labels)
    new_labels = torch.where((labels == LABEL_UNKNOWN) & ~reached, LABEL_FREE, new_labels)
    new_labels = torch.where(wall, wall_label, new_labels)
    occupancy = torch.where(wall, torch.ones_like(grid.occupancy), grid.occupancy)
    still = torch.zeros_like(grid.velocity_pdf[:, 0, 0])
    still[grid.geometry.bin_index(0, 0)] = 1.0
    velocity_pdf = torch.where(wall[None], still[:, None, None], grid.velocity_pdf)
    return replace(
        grid,
        occupancy=occupancy,
        velocity_pdf=velocity_pdf,
        labels=new_labels,
        num_objects=wall_label,
    )


def _disc_kernel(radius_cells: float) -> Tensor:
    reach = math.floor(radius_cells)
    span = torch.arange(-reach, reach + 1, dtype=torch.float32)
    inside = (span[:, None] ** 2 + span[None, :] ** 2) <= radius_cells**2 + 1e-9
    return inside.to(torch.float32)[None, None]  # [1, 1, K, K]


def without_thin_unknown(grid: DynamicGrid, *, radius_cells: float) -> DynamicGrid:
    """The grid with the unknown cells that no hidden obstacle of ``radius_cells`` could cover.

    A hidden obstacle lies wholly in unknown space (not in seen-free cells, not
    in a wall): the unknown cells it can cover are the morphological opening of
    the unknown mask by its disc. Cells outside the opening (thin slivers, such
    as the wedge of shadow next to a doorway's far corner) become free.
    """
    if radius_cells <= 0.0:
        return grid
    unknown = grid.labels == LABEL_UNKNOWN
    if not bool(unknown.any()):
        return grid
    kernel = _disc_kernel(radius_cells)
    pad = kernel.shape[-1] // 2
    outside = (~unknown).to(torch.float32)[None, None]
    # Off the grid counts as unknown: the grid's edge cuts no obstacle.
    centres = F.conv2d(outside, kernel, padding=pad)[0, 0] == 0  # [X, Y] eroded
    covered = F.conv2d(centres.to(torch.float32)[None, None], kernel, padding=pad)[0, 0] > 0
    return replace(grid, labels=torch.where(unknown & ~covered, LABEL_FREE, grid.labels))


def with_unknown_occupancy(grid: DynamicGrid, *, prior: float) -> DynamicGrid:
    """The grid with unknown space's occupancy mapped so that the filter's 0.5 becomes ``prior``.

    Piecewise linear through ``(0, 0)``, ``(0.5, prior)`` and ``(1, 1)``: a cell the
    filter believes more (or less) likely occupied than its prior keeps that order.
    Only unknown cells (label 0) change.
    """
    if not 0.0 < prior < 1.0:
        raise ValueError(f"prior must be in (0, 1), got {prior}")
    if prior == 0.5:
        return grid
    occ = grid.occupancy
    mapped = torch.where(
        occ <= 0.5, occ * (2.0 * prior), prior + (occ - 0.5) * (2.0 * (1.0 - prior))
    )
    return replace(grid, occupancy=torch.where(grid.labels == LABEL_UNKNOWN, mapped, occ))
