"""Choosing the control (PAPER.md section 4, eqs. (10)-(12)).

* The candidates are the dynamic window: every integer velocity within the
  maximum acceleration of the current one on each axis and within the
  per-axis bounds (PAPER.md section 2, last bullet).
* Eq. (10): ``T_safe(v) = 1 + T_brake(v)`` steps: ``v`` is applied for one
  step (``tau``), then the robot brakes at maximum deceleration; ``T_brake``
  is ``max over axes of ceil(|v_axis| / a_axis)``.
* Eq. (11): ``T_coll(v) = min(T_pred, first t in 1..T with P_{0:t}(v) > P_safe)``
  with ``T_pred`` = the horizon. ``v`` is dangerous iff ``T_coll <= T_safe``.
  Taken literally this means that a velocity the robot cannot stop from
  within the horizon (``1 + T_brake >= T``) is never safe, however empty the
  grid: the horizon must exceed the braking time of the speeds one wants to
  use. Standing still (``T_brake = 0``) is safe iff ``P_{0:1} <= P_safe`` and
  ``T >= 2``.
* Eq. (12): ``U(v) = 1 / (1 + ||robot_offset + v - goal_offset||)`` in cells.
* Candidates are taken by decreasing utility (ties: lower speed first, then
  lexicographic ``(vx, vy)``, so the choice is deterministic); the first safe
  one is applied. If none is safe the robot brakes: each axis moves towards
  zero by at most the acceleration bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from services.pvo_planner.pvo import collision_probability
from shared.grid import DynamicGrid

__all__ = [
    "Decision",
    "VelocityLimits",
    "braking_steps",
    "choose_velocity",
    "collision_time_steps",
    "dynamic_window",
    "emergency_brake",
    "preference_order",
    "utility",
]


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True, slots=True, kw_only=True)
class VelocityLimits:
    """Kinematic and dynamic bounds of the robot, per world axis, in cells and steps.

    Attributes:
        min_cells_per_step: lowest ``(vx, vy)``.
        max_cells_per_step: highest ``(vx, vy)``.
        accel_cells_per_step2: largest ``|dv|`` per step on each axis, speeding up
            or braking alike; at least 1, or the robot could never stop.
    """

    min_cells_per_step: tuple[int, int]
    max_cells_per_step: tuple[int, int]
    accel_cells_per_step2: tuple[int, int]

    def __post_init__(self) -> None:
        for name in ("min_cells_per_step", "max_cells_per_step", "accel_cells_per_step2"):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == 2 and all(map(_is_int, value))):
                raise ValueError(f"{name} must be a pair of ints, got {value!r}")
        for axis in (0, 1):
            if self.min_cells_per_step[axis] > self.max_cells_per_step[axis]:
                raise ValueError(
                    f"min_cells_per_step {self.min_cells_per_step} exceeds "
                    f"max_cells_per_step {self.max_cells_per_step} on axis {axis}"
                )
            if self.accel_cells_per_step2[axis] < 1:
                raise ValueError(
                    f"accel_cells_per_step2 must be >= 1 on each axis, "
                    f"got {self.accel_cells_per_step2}"
                )


def dynamic_window(current_cells_per_step: tuple[int, int], *, limits: VelocityLimits) -> Tensor:
    """The velocities reachable in one step, ``(Tensor[R, 2], int64)``, vx-major.

    Each axis spans ``[v - a, v + a]`` clipped to ``[min, max]``. Empty (``R = 0``)
    when the current velocity lies further than one step of acceleration
    outside the bounds (the caller then brakes towards them).
    """
    axes = []
    for axis in (0, 1):
        v = int(current_cells_per_step[axis])
        a = limits.accel_cells_per_step2[axis]
        lo = max(v - a, limits.min_cells_per_step[axis])
        hi = min(v + a, limits.max_cells_per_step[axis])
        axes.append(torch.arange(lo, max(lo, hi + 1), dtype=torch.int64))  # empty if lo > hi
    vx, vy = torch.meshgrid(axes[0], axes[1], indexing="ij")
    return torch.stack([vx.reshape(-1), vy.reshape(-1)], dim=1)


def braking_steps(velocities: Tensor, *, limits: VelocityLimits) -> Tensor:
    """``T_brake``: least whole steps to stop, ``(Tensor[R], int64)``.

    Args:
        velocities: ``(Tensor[R, 2], int64)`` cells per step.

    Returns:
        ``max over axes of ceil(|v_axis| / a_axis)``.
    """
    accel = torch.tensor(limits.accel_cells_per_step2, dtype=torch.int64)
    speed = velocities.to(torch.int64).abs()
    steps = torch.div(speed + accel - 1, accel, rounding_mode="floor")  # exact integer ceil
    return steps.amax(dim=1)


def emergency_brake(
    current_cells_per_step: tuple[int, int], *, limits: VelocityLimits
) -> tuple[int, int]:
    """One step of maximum deceleration: each axis towards 0 by at most its acceleration.

    Where the bounds exclude 0 on an axis, that axis moves towards the allowed
    value nearest 0 instead, so the result never leaves the bounds further.
    """
    out = []
    for axis in (0, 1):
        v = int(current_cells_per_step[axis])
        a = limits.accel_cells_per_step2[axis]
        target = min(max(0, limits.min_cells_per_step[axis]), limits.max_cells_per_step[axis])
        out.append(v + max(-a, min(a, target - v)))
    return out[0], out[1]


def collision_time_steps(p_collision: Tensor, *, p_safe: float) -> Tensor:
    """Eq. (11): ``T_coll`` per candidate, ``(Tensor[R], int64)``.

    Args:
        p_collision: ``(Tensor[R, T])`` ``P_{0:t}`` for ``t = 1..T``.
        p_safe: the largest acceptable probability of collision.

    Returns:
        The first ``t`` (1-based) with ``P_{0:t} > p_safe``, or ``T`` if none.
    """
    horizon = p_collision.shape[1]
    exceeds = p_collision > p_safe  # [R, T]
    first = torch.argmax(exceeds.to(torch.int8), dim=1) + 1  # argmax: first True
    return torch.where(exceeds.any(dim=1), first, horizon).to(torch.int64)


def utility(
    velocities: Tensor,
    *,
    goal_offset_cells: tuple[float, float],
    robot_offset_cells: tuple[float, float] = (0.0, 0.0),
) -> Tensor:
    """Eq. (12): ``1 / (1 + ||robot_offset + v - goal_offset||)``, ``(Tensor[R], float64)``.

    Float64 so that candidates at mathematically equal distances tie exactly
    and fall to the deterministic tie-break.
    """
    offset = torch.tensor(
        [
            robot_offset_cells[0] - goal_offset_cells[0],
            robot_offset_cells[1] - goal_offset_cells[1],
        ],
        dtype=torch.float64,
    )
    distance: Tensor = torch.linalg.vector_norm(velocities.to(torch.float64) + offset, dim=1)
    return torch.reciprocal(distance + 1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class Decision:
    """The chosen velocity and everything that led to it.

    Attributes:
        velocity_cells_per_step: the command for the next step.
        braked: True when no candidate was safe and the robot brakes.
        candidates: ``(Tensor[R, 2], int64)`` the dynamic window.
        p_collision: ``(Tensor[R, T], float32)`` ``P_{0:t}`` per candidate.
        t_coll_steps: ``(Tensor[R], int64)`` eq. (11).
        t_safe_steps: ``(Tensor[R], int64)`` eq. (10).
        safe: ``(Tensor[R], bool)`` ``t_coll > t_safe``.
        utility: ``(Tensor[R], float64)`` eq. (12).
        chosen_index: row of ``candidates`` applied; None when braked.
        num_safe: how many candidates were safe.
    """

    velocity_cells_per_step: tuple[int, int]
    braked: bool
    candidates: Tensor
    p_collision: Tensor
    t_coll_steps: Tensor
    t_safe_steps: Tensor
    safe: Tensor
    utility: Tensor
    chosen_index: int | None
    num_safe: int


def preference_order(candidates: Tensor, utilities: Tensor) -> Tensor:
    """Candidate rows by decreasing utility; ties: lower speed, then lexicographic.

    Returns:
        ``(Tensor[R], int64)`` a permutation of the rows.
    """
    v = candidates.to(torch.int64).numpy()
    speed2 = v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]  # exact integers: ties stay ties
    order = np.lexsort((v[:, 1], v[:, 0], speed2, -utilities.numpy()))  # last key is primary
    return torch.from_numpy(order.astype(np.int64))


def choose_velocity(
    grid: DynamicGrid,
    *,
    current_cells_per_step: tuple[int, int],
    limits: VelocityLimits,
    goal_offset_cells: tuple[float, float],
    robot_offset_cells: tuple[float, float] = (0.0, 0.0),
    horizon_steps: int,
    p_safe: float,
    robot_radius_cells: float,
) -> Decision:
    """The paper's control rule: the most useful safe velocity of the window, else brake.

    Args:
        grid: the dynamic grid around the robot (its centre cell holds the robot).
        current_cells_per_step: the velocity applied during the last step.
        limits: the robot's bounds.
        goal_offset_cells: goal relative to the centre cell's centre.
        robot_offset_cells: the robot's sub-cell position relative to that centre.
        horizon_steps: ``T_pred``, also the PVO horizon.
        p_safe: ``P_safe`` in ``[0, 1]``.
        robot_radius_cells: radius handed to the PVO, already inflated to cover
            the sub-cell offset (see ``pvo.inflated_radius_cells``).
    """
    if not (0.0 <= p_safe <= 1.0):
        raise ValueError(f"p_safe must be in [0, 1], got {p_safe}")
    for name, pair in (
        ("goal_offset_cells", goal_offset_cells),
        ("robot_offset_cells", robot_offset_cells),
    ):
        if not all(math.isfinite(float(x)) for x in pair):
            raise ValueError(f"{name} must be finite, got {pair}")
    candidates = dynamic_window(current_cells_per_step, limits=limits)  # [R, 2]
    p_collision = collision_probability(
        grid.occupancy,
        grid.velocity_pdf,
        grid.labels,
        num_objects=grid.num_objects,
        geometry=grid.geometry,
        robot_velocities=candidates,
        horizon_steps=horizon_steps,
        robot_radius_cells=robot_radius_cells,
    )  # [R, T]
    t_coll = collision_time_steps(p_collision, p_safe=p_safe)
    t_safe = 1 + braking_steps(candidates, limits=limits)
    safe = t_coll > t_safe
    utilities = utility(
        candidates, goal_offset_cells=goal_offset_cells, robot_offset_cells=robot_offset_cells
    )
    num_safe = int(safe.sum())
    chosen_index: int | None = None
    if num_safe:
        order = preference_order(candidates, utilities)
        chosen_index = int(order[torch.nonzero(safe[order])[0, 0]])
        chosen = candidates[chosen_index]
        velocity = (int(chosen[0]), int(chosen[1]))
    else:
        velocity = emergency_brake(current_cells_per_step, limits=limits)
    return Decision(
        velocity_cells_per_step=velocity,
        braked=chosen_index is None,
        candidates=candidates,
        p_collision=p_collision,
        t_coll_steps=t_coll,
        t_safe_steps=t_safe,
        safe=safe,
        utility=utilities,
        chosen_index=chosen_index,
        num_safe=num_safe,
    )
