"""The dynamic grid: what the estimator (or an oracle) hands the planner.

Object labels follow the paper's Bayesian Occupancy Filter:

* ``LABEL_FREE`` (-1): a cell seen free; no object, never an obstacle.
* ``LABEL_UNKNOWN`` (0): a cell occluded or out of sensor range; it takes
  part in the collision probability as one object, with whatever occupancy
  and velocity the filter holds for it (the prior 0.5 / uniform where
  nothing is known), so a robot that sees little moves carefully.
* ``1..K``: the K objects found by clustering.
* ``K + 1``: the robot's own cells; never an obstacle.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from shared.geometry import GridGeometry

__all__ = ["LABEL_FREE", "LABEL_UNKNOWN", "DynamicGrid"]

LABEL_FREE = -1
LABEL_UNKNOWN = 0


@dataclass(frozen=True, slots=True, kw_only=True)
class DynamicGrid:
    """Occupancy, velocity histograms and object labels around the robot.

    Attributes:
        geometry: size, resolution, step and velocity range.
        origin_cell: world cell of the grid's centre cell (the robot's cell).
        occupancy: ``(Tensor[X, Y], float32)`` ``P_c(Occ)``.
        velocity_pdf: ``(Tensor[N, X, Y], float32)`` ``P_c(v_n)`` of the
            occupying object, summing to 1 over ``N`` in every cell.
        labels: ``(Tensor[X, Y], int64)`` object index per cell (see module doc).
        num_objects: ``K``; the robot's label is ``K + 1``.
    """

    geometry: GridGeometry
    origin_cell: tuple[int, int]
    occupancy: torch.Tensor
    velocity_pdf: torch.Tensor
    labels: torch.Tensor
    num_objects: int

    def __post_init__(self) -> None:
        x, y = self.geometry.size_cells
        n = self.geometry.num_velocity_bins
        if tuple(self.occupancy.shape) != (x, y):
            raise ValueError(f"occupancy shape {tuple(self.occupancy.shape)} != {(x, y)}")
        if tuple(self.velocity_pdf.shape) != (n, x, y):
            raise ValueError(f"velocity_pdf shape {tuple(self.velocity_pdf.shape)} != {(n, x, y)}")
        if tuple(self.labels.shape) != (x, y):
            raise ValueError(f"labels shape {tuple(self.labels.shape)} != {(x, y)}")
        if self.num_objects < 0:
            raise ValueError(f"num_objects must be >= 0, got {self.num_objects}")

    @property
    def robot_label(self) -> int:
        return self.num_objects + 1
