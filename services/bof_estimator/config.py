"""The estimator service's configuration (``deploy/services/bof_estimator.toml``).

The grid's geometry and the robot's radius come from the scenario (the
robot's and mission's description, ``--scenario``); this file holds the
filter's own parameters.

A device name is checked in two steps: its form here, wherever the file is read
(``pvonav up`` also reads the configs of services that run on other hosts), and
whether this machine has it when the service starts (:mod:`shared.devices`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.bof_estimator.filter import BofParams
from shared.devices import parse_device

__all__ = ["EstimatorConfig"]

_DEFAULT = BofParams()


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimatorConfig:
    """Attributes:
    device: torch device of the filter (``cpu`` by default; ``cuda`` where there is one).
    odometry_wait_s: how long a scan waits for the odometry of the same ``seq``
        before the latest odometry is used instead.
    block_grid_when_congested: wait for a congested link rather than drop the grid.
        Right in lockstep (the world waits for each step anyway, and a dropped grid
        would cost the step its command); wrong in realtime, where a slow or dead
        subscriber would stall the estimator (``pvonav up`` sets it by clock mode).
    occupancy_transition, velocity_noise, birth_weight, p_occupied_hit,
    p_occupied_free, occupied_threshold, velocity_split_cells_per_step: the
        filter's parameters (see :class:`services.bof_estimator.filter.BofParams`).
    """

    device: str = "cpu"
    odometry_wait_s: float = 0.05
    block_grid_when_congested: bool = False
    occupancy_transition: float = _DEFAULT.occupancy_transition
    velocity_noise: float = _DEFAULT.velocity_noise
    birth_weight: float = _DEFAULT.birth_weight
    p_occupied_hit: float = _DEFAULT.p_occupied_hit
    p_occupied_free: float = _DEFAULT.p_occupied_free
    occupied_threshold: float = _DEFAULT.occupied_threshold
    velocity_split_cells_per_step: float = _DEFAULT.velocity_split_cells_per_step

    def __post_init__(self) -> None:
        if not self.device:
            raise ValueError("device must be a torch device name, e.g. 'cpu'")
        parse_device(self.device)
        if not (math.isfinite(self.odometry_wait_s) and 0.0 <= self.odometry_wait_s <= 1.0):
            raise ValueError(f"odometry_wait_s must be in [0, 1] s, got {self.odometry_wait_s}")
        self.params()  # BofParams checks its own ranges, naming the field

    def params(self) -> BofParams:
        return BofParams(
            occupancy_transition=self.occupancy_transition,
            velocity_noise=self.velocity_noise,
            birth_weight=self.birth_weight,
            p_occupied_hit=self.p_occupied_hit,
            p_occupied_free=self.p_occupied_free,
            occupied_threshold=self.occupied_threshold,
            velocity_split_cells_per_step=self.velocity_split_cells_per_step,
        )
