"""The control rule for a differential-drive robot: ``(v, omega)`` candidates on arcs.

A differential-drive base moves along its heading at ``v`` and turns at
``omega``. The holonomic rule (:mod:`services.pvo_planner.control`) and this one
share every definition but the candidates and the robot's cells over the
horizon:

* Candidates (the dynamic window): ``v`` every whole number of cells per step
  within the linear acceleration of the current speed and within
  ``[v_min, v_max]``; ``omega`` the current turn rate plus ``{-1, -1/2, 0, 1/2, 1}``
  times the angular acceleration per step, within ``+-omega_max``, and the
  turn rate one step of braking gives (towards 0 by at most the acceleration).
* The robot's cells over the horizon follow the candidate's arc held for
  ``T`` steps (a unicycle from the robot's pose, rounded to the lattice at every
  step), evaluated by the path PVO (:mod:`services.pvo_planner.pvo_paths`). The
  radius is inflated by the arc's largest sagitta over a step,
  ``|v omega| / 8`` cells, so the chord between two lattice points covers the arc.
* ``T_safe = 1 + ceil(|v| / a)``: one step at ``v``, then braking; a disc that
  turns in place does not move, so only the linear speed counts.
* The paper's rule: ``P_{0:t}`` compounds over steps (eq. (9)) along the held
  arc; safe iff ``T_coll > T_safe``.
* pvonav's rule: the brake-and-wait continuation is followed exactly, not
  over-approximated: one step at ``(v, omega)``, then ``v`` and ``omega`` each
  towards 0 at their largest deceleration, then standing still until ``T``;
  ``P_stop`` counts each (object, velocity) hypothesis once over that whole
  path, unknown space only while moving (the holonomic rule's reasons). Safe
  iff ``T_safe < T`` and ``P_stop <= P_safe``; with nothing safe, the least risky
  of ``min(P_{0:T}, P_stop)``, braking when that is the brake.
* Utility: ``1 / (1 + ||p_1 - goal|| + ||c - goal||)`` in cells: ``p_1`` is where
  the first step ends (eq. (12)'s one-step progress) and ``c`` lies one step of
  top speed (at most the distance to the goal) beyond it, along the heading the
  held arc has at the horizon: how well the candidate's turn faces the goal, so
  that a robot facing away turns towards its goal rather than standing. Ties:
  lower ``|v|``, then lower ``|omega|``, then lower ``omega``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from services.pvo_planner.control import ControlRule, collision_time_steps, union_over_objects
from services.pvo_planner.pvo_paths import path_bin_maxima
from shared.grid import DynamicGrid

__all__ = [
    "UnicycleDecision",
    "UnicycleLimits",
    "arc_positions_cells",
    "braking_path_commands",
    "choose_unicycle",
    "unicycle_window",
]

_OMEGA_FRACTIONS = (-1.0, -0.5, 0.0, 0.5, 1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class UnicycleLimits:
    """A differential-drive base's limits in cells and steps.

    Attributes:
        linear_min_cells_per_step: slowest ``v`` (<= 0; negative: it may back up).
        linear_max_cells_per_step: fastest ``v`` (>= 1).
        linear_accel_cells_per_step2: largest change of ``v`` per step (>= 1).
        angular_max_rad_per_step: largest ``|omega|``, radians per step.
        angular_accel_rad_per_step2: largest change of ``omega`` per step.
    """

    linear_min_cells_per_step: int
    linear_max_cells_per_step: int
    linear_accel_cells_per_step2: int
    angular_max_rad_per_step: float
    angular_accel_rad_per_step2: float

    def __post_init__(self) -> None:
        if not self.linear_min_cells_per_step <= 0 < self.linear_max_cells_per_step:
            raise ValueError(
                f"need linear_min_cells_per_step <= 0 < linear_max_cells_per_step, got "
                f"{self.linear_min_cells_per_step}, {self.linear_max_cells_per_step}"
            )
        if self.linear_accel_cells_per_step2 < 1:
            raise ValueError(
                "linear_accel_cells_per_step2 must be >= 1, got "
                f"{self.linear_accel_cells_per_step2}"
            )
        for name in ("angular_max_rad_per_step", "angular_accel_rad_per_step2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")


def unicycle_window(
    speed_cells_per_step: float, angular_rad_per_step: float, *, limits: UnicycleLimits
) -> Tensor:
    """The ``(v, omega)`` reachable in one step, ``(Tensor[R, 2], float64)`` (see the module doc).

    Rows are ``v``-major, ``omega`` ascending; never empty (a speed outside the
    bounds is first brought back within them).
    """
    a = limits.linear_accel_cells_per_step2
    v0 = round(speed_cells_per_step)
    v0 = min(max(v0, limits.linear_min_cells_per_step - a), limits.linear_max_cells_per_step + a)
    lo = max(v0 - a, limits.linear_min_cells_per_step)
    hi = min(v0 + a, limits.linear_max_cells_per_step)
    speeds = np.arange(lo, hi + 1, dtype=np.float64)
    w_max, alpha = limits.angular_max_rad_per_step, limits.angular_accel_rad_per_step2
    w0 = min(max(angular_rad_per_step, -w_max - alpha), w_max + alpha)
    turns = {min(max(w0 + f * alpha, -w_max), w_max) for f in _OMEGA_FRACTIONS}
    turns.add(w0 - min(max(w0, -alpha), alpha))  # one step of braking
    omegas = np.array(sorted(round(w, 12) for w in turns), dtype=np.float64)
    v, w = np.meshgrid(speeds, omegas, indexing="ij")
    return torch.from_numpy(np.stack([v.ravel(), w.ravel()], axis=1))


def _arc_steps(
    start: np.ndarray, yaw: np.ndarray, *, speeds: np.ndarray, turns: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Integrate per-step ``(v, omega)`` ``[R, T]`` from ``start`` ``[2]`` and ``yaw`` ``[R]``.

    Returns ``[R, T + 1, 2]`` positions and ``[R, T + 1]`` headings (exact arcs).
    """
    num_r, num_t = speeds.shape
    positions = np.empty((num_r, num_t + 1, 2))
    headings = np.empty((num_r, num_t + 1))
    positions[:, 0] = start
    headings[:, 0] = yaw
    for t in range(num_t):
        th, v, w = headings[:, t], speeds[:, t], turns[:, t]
        straight = np.abs(w) < 1e-9
        safe_w = np.where(straight, 1.0, w)
        dx = np.where(straight, v * np.cos(th + w / 2), v / safe_w * (np.sin(th + w) - np.sin(th)))
        dy = np.where(straight, v * np.sin(th + w / 2), v / safe_w * (np.cos(th) - np.cos(th + w)))
        positions[:, t + 1, 0] = positions[:, t, 0] + dx
        positions[:, t + 1, 1] = positions[:, t, 1] + dy
        headings[:, t + 1] = th + w
    return positions, headings


def arc_positions_cells(
    commands: Tensor, *, start_cells: tuple[float, float], yaw_rad: float, horizon_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each ``(v, omega)`` of ``commands`` held for the horizon.

    Returns:
        ``([R, T + 1, 2], [R, T + 1])`` float64 positions (cells) and headings (rad).
    """
    c = commands.to(torch.float64).numpy()
    speeds = np.repeat(c[:, :1], horizon_steps, axis=1)
    turns = np.repeat(c[:, 1:], horizon_steps, axis=1)
    return _arc_steps(
        np.asarray(start_cells, dtype=np.float64),
        np.full(c.shape[0], yaw_rad),
        speeds=speeds,
        turns=turns,
    )


def braking_path_commands(
    commands: Tensor, *, limits: UnicycleLimits, horizon_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ``(v, omega)`` of the brake-and-wait continuation, ``[R, T]`` each.

    Step 1 at the candidate; from step 2 each of ``v`` and ``omega`` moves
    towards 0 by at most its acceleration per step (zero once there).
    """
    c = commands.to(torch.float64).numpy()
    k = np.arange(horizon_steps, dtype=np.float64)[None, :]  # 0 for the first step
    a, alpha = limits.linear_accel_cells_per_step2, limits.angular_accel_rad_per_step2
    v, w = c[:, :1], c[:, 1:]
    speeds = np.sign(v) * np.maximum(np.abs(v) - k * a, 0.0)
    turns = np.sign(w) * np.maximum(np.abs(w) - k * alpha, 0.0)
    return speeds, turns


@dataclass(frozen=True, slots=True, kw_only=True)
class UnicycleDecision:
    """The chosen ``(v, omega)`` and what led to it (as :class:`control.Decision`).

    Attributes:
        linear_cells_per_step: ``v`` for the next step.
        angular_rad_per_step: ``omega`` for the next step.
        candidates: ``(Tensor[R, 2], float64)`` the window, ``(v, omega)``.
        (the rest as :class:`services.pvo_planner.control.Decision`)
    """

    linear_cells_per_step: float
    angular_rad_per_step: float
    braked: bool
    candidates: Tensor
    p_collision: Tensor
    t_coll_steps: Tensor
    t_safe_steps: Tensor
    safe: Tensor
    utility: Tensor
    chosen_index: int | None
    num_safe: int
    rule: ControlRule
    risk: Tensor
    evasive: bool = False


def _per_object_exclusive(maxima: Tensor) -> Tensor:
    """``[R, T, K+1, N]`` -> ``P^k_{0:t}`` ``[R, T, K+1]``: each hypothesis once over steps."""
    return torch.cummax(maxima, dim=1).values.sum(dim=-1).clamp(max=1.0)


def _compounded(maxima: Tensor) -> Tensor:
    """Eqs. (7)-(9): ``P_{0:t}`` ``[R, T]`` with every step independent."""
    per_step = union_over_objects(maxima.sum(dim=-1).clamp(max=1.0))  # [R, T] P_t
    return -torch.expm1(torch.cumsum(torch.log1p(-per_step), dim=1))


def _preference(candidates: Tensor, utilities: Tensor) -> Tensor:
    c = candidates.numpy()
    order = np.lexsort((c[:, 1], np.abs(c[:, 1]), np.abs(c[:, 0]), -utilities.numpy()))
    return torch.from_numpy(order.astype(np.int64))


def choose_unicycle(
    grid: DynamicGrid,
    *,
    speed_cells_per_step: float,
    angular_rad_per_step: float,
    yaw_rad: float,
    limits: UnicycleLimits,
    goal_offset_cells: tuple[float, float],
    robot_offset_cells: tuple[float, float],
    horizon_steps: int,
    p_safe: float,
    robot_radius_cells: float,
    rule: ControlRule,
) -> UnicycleDecision:
    """The control rule for a differential-drive robot (see the module doc).

    Args:
        grid: the dynamic grid around the robot (its centre cell holds the robot).
        speed_cells_per_step: the current forward speed ``v``.
        angular_rad_per_step: the current turn rate ``omega``.
        yaw_rad: the heading in the grid's (world-aligned) frame.
        limits: the base's limits.
        goal_offset_cells: where to go, relative to the centre cell's centre.
        robot_offset_cells: the robot's position relative to that centre.
        horizon_steps: ``T``.
        p_safe: ``P_safe`` in ``[0, 1]``.
        robot_radius_cells: ``rho`` (footprint and margin), before the sagitta.
        rule: ``"paper"`` or ``"pvonav"``.
    """
    if not (0.0 <= p_safe <= 1.0):
        raise ValueError(f"p_safe must be in [0, 1], got {p_safe}")
    for name, value in (
        ("speed_cells_per_step", speed_cells_per_step),
        ("angular_rad_per_step", angular_rad_per_step),
        ("yaw_rad", yaw_rad),
        *(("goal_offset_cells", float(x)) for x in goal_offset_cells),
        *(("robot_offset_cells", float(x)) for x in robot_offset_cells),
    ):
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    horizon = horizon_steps
    candidates = unicycle_window(speed_cells_per_step, angular_rad_per_step, limits=limits)
    num_r = candidates.shape[0]
    a = limits.linear_accel_cells_per_step2
    t_safe = 1 + torch.ceil(candidates[:, 0].abs() / a).to(torch.int64)  # [R]
    held, headings = arc_positions_cells(
        candidates, start_cells=robot_offset_cells, yaw_rad=yaw_rad, horizon_steps=horizon
    )
    sagitta = float((candidates[:, 0].abs() * candidates[:, 1].abs()).max()) / 8.0
    radius = robot_radius_cells + sagitta

    def maxima_of(paths: np.ndarray, standing: Tensor | None) -> Tensor:
        return path_bin_maxima(
            grid.occupancy,
            grid.velocity_pdf,
            grid.labels,
            num_objects=grid.num_objects,
            geometry=grid.geometry,
            positions_cells=torch.from_numpy(np.rint(paths).astype(np.int64)),
            robot_radius_cells=radius,
            standing=standing,
        )

    index_t_safe = (t_safe.clamp(max=horizon) - 1).unsqueeze(1)  # [R, 1]
    stop_risk_steps = torch.zeros(num_r, dtype=torch.int64)
    if rule == "paper":
        p_collision = _compounded(maxima_of(held, None))  # [R, T]
        t_coll = collision_time_steps(p_collision, p_safe=p_safe)
        safe = t_coll > t_safe
        risk = p_collision.gather(1, index_t_safe).squeeze(1)
    else:
        speeds, turns = braking_path_commands(candidates, limits=limits, horizon_steps=horizon)
        stopping, _ = _arc_steps(
            np.asarray(robot_offset_cells, dtype=np.float64),
            np.full(num_r, yaw_rad),
            speeds=speeds,
            turns=turns,
        )
        steps = torch.arange(1, horizon + 1)[None, :]  # 1-based
        standing = torch.cat(
            [torch.zeros(num_r, horizon, dtype=torch.bool), steps > t_safe[:, None]]
        )
        maxima = maxima_of(np.concatenate([held, stopping]), standing)
        per_object = _per_object_exclusive(maxima)  # [2R, T, K+1]
        p_collision = union_over_objects(per_object[:num_r])  # [R, T]
        t_coll = collision_time_steps(p_collision, p_safe=p_safe)
        stop_curve = union_over_objects(per_object[num_r:])  # [R, T] along the stopping path
        risk = stop_curve[:, -1]  # [R] P_stop
        stop_risk_steps = collision_time_steps(stop_curve, p_safe=p_safe)
        safe = (t_safe < horizon) & (risk <= p_safe)
    # Utility: from where the first step ends, one step of top speed along the
    # heading the held arc has at the horizon.
    first = held[:, 1]  # [R, 2]
    goal = np.asarray(goal_offset_cells, dtype=np.float64)
    # No further than the goal itself: near it the point must not overshoot.
    reach = np.minimum(float(limits.linear_max_cells_per_step), np.hypot(*(goal - first).T))
    end_yaw = headings[:, -1]
    carrot = first + reach[:, None] * np.stack([np.cos(end_yaw), np.sin(end_yaw)], axis=1)
    distance = np.hypot(*(first - goal).T) + np.hypot(*(carrot - goal).T)
    utilities = torch.from_numpy(1.0 / (1.0 + distance))
    order = _preference(candidates, utilities)
    num_safe = int(safe.sum())
    brake = _brake(speed_cells_per_step, angular_rad_per_step, limits=limits)
    chosen_index: int | None = None
    if num_safe:
        chosen_index = int(order[torch.nonzero(safe[order])[0, 0]])
    elif rule == "pvonav":
        chosen_index = _least_risk(p_collision, risk, stop_risk_steps=stop_risk_steps, order=order)
    if chosen_index is not None:
        v, w = (float(x) for x in candidates[chosen_index])
    else:
        v, w = brake
    braked = chosen_index is None or (
        num_safe == 0 and abs(v - brake[0]) < 1e-9 and abs(w - brake[1]) < 1e-9
    )
    return UnicycleDecision(
        linear_cells_per_step=v,
        angular_rad_per_step=w,
        braked=braked,
        candidates=candidates,
        p_collision=p_collision,
        t_coll_steps=t_coll,
        t_safe_steps=t_safe,
        safe=safe,
        utility=utilities,
        chosen_index=chosen_index,
        num_safe=num_safe,
        rule=rule,
        risk=risk,
        evasive=num_safe == 0 and not braked,
    )


def _least_risk(
    p_collision: Tensor, risk: Tensor, *, stop_risk_steps: Tensor, order: Tensor
) -> int:
    """pvonav's choice when nothing is safe: the least risk, ``min(P_{0:T}, P_stop)``.

    Risks saturate (a certain obstacle gives 1 to many candidates): among equal
    risks the one whose danger comes latest (the later of ``T_coll`` along the
    held arc and along the stopping path) wins, as it leaves the most time to do
    better at the next decision; then the preference order.
    """
    least = torch.minimum(p_collision[:, -1], risk).to(torch.float64)
    t_coll = collision_time_steps(p_collision, p_safe=0.0)  # first step with any risk
    later = torch.maximum(t_coll, stop_risk_steps).to(torch.float64)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.shape[0])
    keys = np.lexsort((rank.numpy(), -later.numpy(), np.round(least.numpy(), 6)))
    return int(keys[0])


def _brake(
    speed_cells_per_step: float, angular_rad_per_step: float, *, limits: UnicycleLimits
) -> tuple[float, float]:
    """One step of the largest deceleration of ``v`` (to a whole cell) and ``omega``."""
    a, alpha = limits.linear_accel_cells_per_step2, limits.angular_accel_rad_per_step2
    v0 = round(speed_cells_per_step)
    v = v0 - max(-a, min(a, v0))
    w0 = angular_rad_per_step
    return float(v), w0 - max(-alpha, min(alpha, w0))
