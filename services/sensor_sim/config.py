"""The simulator service's configuration (``deploy/services/sensor_sim.toml``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["CLOCK_MODES", "ClockMode", "SensorSimConfig"]

ClockMode = Literal["lockstep", "realtime"]
CLOCK_MODES: tuple[ClockMode, ...] = ("lockstep", "realtime")


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorSimConfig:
    """How the simulator paces the world and guards the robot.

    Attributes:
        clock: ``lockstep`` (step k+1 only after the command answering step k:
            deterministic however long each step takes) or ``realtime`` (one step
            every ``step_s`` of wall time; the robot follows the latest command).
        deadman_timeout_s: like a motor driver, with no valid command for this
            long the robot decelerates to a stop by itself (realtime).
        step_timeout_s: lockstep: how long (wall) a step waits for its command
            before the dead-man acts for it: a hung stack, never a slow one (a
            starved CPU must not change the run).
        start_timeout_s: how long to wait for the downstream services'
            liveliness (and, in lockstep, the first step's command).
        required_services: whose liveliness the simulator waits for before step 0.
        max_command_age_s: a command stamped earlier than this is stale and refused.
        realtime_factor: wall seconds per simulated second in realtime (1 = real time).
    """

    clock: ClockMode = "lockstep"
    deadman_timeout_s: float = 0.5
    step_timeout_s: float = 30.0
    start_timeout_s: float = 30.0
    required_services: tuple[str, ...] = ("pvo_planner", "supervisor")
    max_command_age_s: float = 0.5
    realtime_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.clock not in CLOCK_MODES:
            raise ValueError(f"clock must be one of {', '.join(CLOCK_MODES)}, got {self.clock!r}")
        for name in ("deadman_timeout_s", "step_timeout_s", "start_timeout_s", "max_command_age_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and 0 < value <= 3600):
                raise ValueError(f"{name} must be in (0, 3600] s, got {value!r}")
        if not 0.1 <= self.realtime_factor <= 100.0:
            raise ValueError(f"realtime_factor must be in [0.1, 100], got {self.realtime_factor}")
        if not all(isinstance(s, str) and s for s in self.required_services):
            raise ValueError(
                f"required_services must be service names, got {self.required_services}"
            )
