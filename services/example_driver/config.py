"""The example driver's settings: one frozen dataclass, set from its flags."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DriverConfig"]


@dataclass(frozen=True, slots=True, kw_only=True)
class DriverConfig:
    """How the example driver runs and guards its robot.

    Attributes:
        duration_s: stop after this long.
        deadman_timeout_s: with no valid command for this long the robot brakes to a
            stop by itself.
        max_command_age_s: refuse commands stamped further than this from now.
    """

    duration_s: float = 60.0
    deadman_timeout_s: float = 0.5
    max_command_age_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("duration_s", "deadman_timeout_s", "max_command_age_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | float) and math.isfinite(value) and value > 0
            ):
                raise ValueError(f"{name} must be a finite number of seconds > 0, got {value!r}")
