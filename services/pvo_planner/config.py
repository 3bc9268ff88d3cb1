"""The planner service's configuration (``deploy/services/pvo_planner.toml``).

The robot's limits, the goal, ``T_pred``, ``P_safe`` and ``tau`` come from the
scenario (the robot's and mission's description, ``--scenario``); this file
holds how the service runs.

A device name is checked in two steps: its form here, wherever the file is read
(``pvonav up`` also reads the configs of services that run on other hosts), and
whether this machine has it when the service starts (:mod:`shared.devices`).
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.devices import parse_device

__all__ = ["PlannerConfig"]


@dataclass(frozen=True, slots=True, kw_only=True)
class PlannerConfig:
    """Attributes:
    device: torch device of the PVO (``cpu`` by default; ``cuda`` or ``cuda:N``
        where there is one, for a holonomic robot).
    max_grid_age_s: a grid stamped earlier than this is stale: refused, not planned on.
    """

    device: str = "cpu"
    max_grid_age_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.device:
            raise ValueError("device must be a torch device name, e.g. 'cpu'")
        parse_device(self.device)
        if not 0.0 < self.max_grid_age_s <= 60.0:
            raise ValueError(f"max_grid_age_s must be in (0, 60] s, got {self.max_grid_age_s}")
