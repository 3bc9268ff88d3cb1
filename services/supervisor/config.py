"""The supervisor's configuration: code defaults here, overrides from a TOML file.

Loaded like every service's, by :func:`shared.config.load_config_file` (types
checked from the annotations below); the ranges are checked here. A bad value
is refused at start-up, naming the field, the allowed range and (when loaded
from a file) the file.

The velocity defaults are the paper's crossroad envelope in SI for a 0.1 m
cell and a 0.2 s step (|v| <= 5 cells/step = 2.5 m/s, 2 cells/step per step
= 5 m/s^2); a deployment sets its own in ``deploy/``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SupervisorConfig"]

_MAX_TIMEOUT_S = 60.0


def _check_float(name: str, value: float, *, low: float, high: float, low_open: bool) -> None:
    ok_low = value > low if low_open else value >= low
    if not (math.isfinite(value) and ok_low and value <= high):
        bracket = "(" if low_open else "["
        raise ValueError(f"{name} must be in {bracket}{low}, {high}], got {value!r}")


def _check_pair(name: str, value: tuple[float, float]) -> None:
    if len(value) != 2 or not all(math.isfinite(v) for v in value):
        raise ValueError(f"{name} must be a pair (x, y) of finite numbers, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class SupervisorConfig:
    """Rates, timeouts and the velocity envelope the supervisor enforces.

    Attributes:
        command_rate_hz: how often the node calls ``Supervisor.tick`` and sends a command.
        proposal_timeout_s: the latest accepted proposal may be this old (monotonic,
            since it arrived) before the supervisor brakes: a hung planner whose
            liveliness token is still up.
        grid_timeout_s: the grid the planner works on may be this old (age at
            arrival by its stamp, plus time since arrival) before the supervisor brakes.
        scan_timeout_s: the same for the latest scan.
        max_stamp_age_s: a proposal stamped earlier than this before its arrival
            (wall clock) is invalid, which catches a burst delivered late after a
            stall; one stamped later than this after arrival is invalid too.
        resume_after_valid: consecutive fresh valid proposals needed after a fault,
            with every fault condition cleared, before motion resumes.
        velocity_min_mps: per-axis ``(x, y)`` lower velocity bound; must admit zero.
        velocity_max_mps: per-axis ``(x, y)`` upper velocity bound; must admit zero.
        accel_max_mps2: per-axis ``(x, y)`` acceleration bound: of a forwarded
            proposal relative to the last command, and the supervisor's own ramps.
        angular_speed_max_radps: largest turn rate of a differential-drive
            proposal (``base_link`` frame); holonomic proposals turn at 0.
        angular_accel_max_radps2: the turn rate's acceleration bound, as
            ``accel_max_mps2`` for the linear axes.
        required_services: services whose liveliness must be seen before motion
            and whose loss brakes.
        planner_service: the service that sends proposals; when its liveliness
            comes back after a loss it is a new planner whose ``seq`` restarts.
        envelope_tolerance: slack on every envelope comparison, relative to the
            bound (absolute below a bound of 1), for float rounding only.
        step_s: the planner's step ``tau`` (0 to ignore). The planner changes its
            velocity once per step, within ``accel_max * step_s`` of the robot's
            velocity, and the robot needs a step to follow; so the envelope is a
            sliding window of ``step_s``: over any ``step_s`` each axis of the
            forwarded command changes by at most ``accel_max * step_s``, however
            often proposals come (a proposal per step at full acceleration is
            forwarded exactly). Its time is ``Supervisor.tick``'s
            ``envelope_now_ns``: simulated time in lockstep, where steps take
            less wall time than ``step_s``. 0: no window, the bounds are per
            tick interval and per time since the commanded proposal arrived.
    """

    command_rate_hz: float = 20.0
    proposal_timeout_s: float = 0.5
    grid_timeout_s: float = 0.5
    scan_timeout_s: float = 0.5
    max_stamp_age_s: float = 0.3
    resume_after_valid: int = 3
    velocity_min_mps: tuple[float, float] = (-2.5, -2.5)
    velocity_max_mps: tuple[float, float] = (2.5, 2.5)
    accel_max_mps2: tuple[float, float] = (5.0, 5.0)
    angular_speed_max_radps: float = 3.0
    angular_accel_max_radps2: float = 10.0
    required_services: tuple[str, ...] = ("sensor_sim", "pvo_planner")
    planner_service: str = "pvo_planner"
    envelope_tolerance: float = 1e-6
    step_s: float = 0.0

    def __post_init__(self) -> None:
        _check_float("command_rate_hz", self.command_rate_hz, low=0.0, high=1000.0, low_open=True)
        for name in ("proposal_timeout_s", "grid_timeout_s", "scan_timeout_s", "max_stamp_age_s"):
            _check_float(name, getattr(self, name), low=0.0, high=_MAX_TIMEOUT_S, low_open=True)
        if isinstance(self.resume_after_valid, bool) or not (1 <= self.resume_after_valid <= 1000):
            raise ValueError(
                "resume_after_valid must be an integer in [1, 1000], "
                f"got {self.resume_after_valid!r}"
            )
        _check_pair("velocity_min_mps", self.velocity_min_mps)
        _check_pair("velocity_max_mps", self.velocity_max_mps)
        _check_pair("accel_max_mps2", self.accel_max_mps2)
        for axis, (lo, hi) in enumerate(
            zip(self.velocity_min_mps, self.velocity_max_mps, strict=True)
        ):
            # Braking ends at zero, so zero must be inside the envelope on every axis.
            if not lo <= 0.0 <= hi:
                raise ValueError(
                    f"velocity_min_mps[{axis}] <= 0 <= velocity_max_mps[{axis}] is required "
                    f"(braking ends at zero), got {lo!r} and {hi!r}"
                )
        for axis, accel in enumerate(self.accel_max_mps2):
            if not accel > 0.0:
                raise ValueError(f"accel_max_mps2[{axis}] must be in (0, inf), got {accel!r}")
        for name in ("angular_speed_max_radps", "angular_accel_max_radps2"):
            _check_float(name, getattr(self, name), low=0.0, high=1000.0, low_open=True)
        names = self.required_services
        if any(not isinstance(s, str) or not s for s in names) or len(set(names)) != len(names):
            raise ValueError(
                "required_services must be distinct non-empty names, "
                f"got {self.required_services!r}"
            )
        if not isinstance(self.planner_service, str) or not self.planner_service:
            raise ValueError(
                f"planner_service must be a non-empty name, got {self.planner_service!r}"
            )
        _check_float(
            "envelope_tolerance", self.envelope_tolerance, low=0.0, high=1e-2, low_open=False
        )
        _check_float("step_s", self.step_s, low=0.0, high=_MAX_TIMEOUT_S, low_open=False)

    @property
    def command_period_s(self) -> float:
        return 1.0 / self.command_rate_hz
