"""Choosing the control: the paper's rule (Fulgenzi et al. 2007, eqs. (10)-(12)) and pvonav's.

* The candidates are the dynamic window: every integer velocity within the
  maximum acceleration of the current one on each axis and within the
  per-axis bounds (the paper's dynamic window).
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

That is ``rule = "paper"``. The paper's rule guarantees that the robot can
stop before the predicted collision; it says nothing of the stopped robot,
which may stand in an obstacle's path and be run into. ``rule = "pvonav"``
(the default) keeps the window, eqs. (10)-(12) and the order, and changes
what "safe" means and what happens when nothing is:

* Each candidate ``v`` has a *brake-and-wait* continuation: ``v`` for one
  step, then maximum deceleration on each axis, then standing still at the
  stopping point ``s(v)`` (integer cells: the braking sequence is integer)
  until the horizon. Its collision probability is
  ``P_stop(v) = 1 - prod_k (1 - min(1, P^k_{0:T_safe}(v) + P^k_{T_safe+1:T}(stand at s(v))))``:
  the moving part over-approximated, as in the paper, by ``v`` held for
  ``T_safe`` steps, and the standing part evaluated by the PVO for a robot at
  ``s(v)`` with velocity 0 over the rest of the horizon; per object ``k`` the
  two parts add (a union bound), objects are independent (eq. (8)). The
  standing part counts observed objects only: unknown space is a hazard to
  motion (the paper's point: a robot that sees little moves slowly), not a
  prediction that something will run into a robot standing there; counted, a
  robot next to a doorway could neither stand nor move.
* Over steps, each (object, velocity) hypothesis counts once:
  ``P^k_{0:t} = min(1, sum_n max_{s <= t} P_coll(v, k, v_n, s))``, where eq. (9)
  compounds the same hypothesis at every step as if independent (a hidden
  obstacle would hit at step 3 independently of step 4), which makes unknown
  space near-certain danger within a few steps. ``P_{0:t}`` (the diagnostics,
  ``T_coll`` and the evasive choice) is ``1 - prod_k (1 - P^k_{0:t})``.
* ``v`` is safe iff ``T_safe(v) < T`` (the robot stops within the horizon,
  as the paper's rule requires) and ``P_stop(v) <= P_safe``: the robot can
  stop in time **and** the stopped robot is not predicted hit.
* When no candidate is safe there is no emergency brake by default: the
  robot takes the candidate of least risk, ``min(P_{0:T}(v), P_stop(v))``
  (keeping ``v`` or braking from it, whichever is safer), ties by utility. It
  brakes when braking is that candidate (``braked``), else the move is
  ``evasive``.

What pvonav's rule does not guarantee: the risk is a prediction over
``T`` steps under the constant-velocity hypothesis and the grid's beliefs;
an obstacle that accelerates, one the grid has not seen, or one that comes
after the horizon can still reach a standing robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, TypeAlias

import numpy as np
import torch
from torch import Tensor

from services.pvo_planner.pvo import CollisionTerms, collision_terms
from shared.grid import DynamicGrid

__all__ = [
    "CONTROL_RULES",
    "ControlRule",
    "Decision",
    "VelocityLimits",
    "braking_steps",
    "choose_velocity",
    "collision_time_steps",
    "dynamic_window",
    "emergency_brake",
    "preference_order",
    "stopping_offsets",
    "union_over_objects",
    "utility",
]

ControlRule: TypeAlias = Literal["pvonav", "paper"]
CONTROL_RULES: tuple[ControlRule, ...] = ("pvonav", "paper")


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
        speed_max_cells_per_step: largest speed norm (``inf``: per-axis bounds only).
    """

    min_cells_per_step: tuple[int, int]
    max_cells_per_step: tuple[int, int]
    accel_cells_per_step2: tuple[int, int]
    speed_max_cells_per_step: float = math.inf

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
        if not self.speed_max_cells_per_step > 0.0:  # also refuses NaN
            raise ValueError(
                f"speed_max_cells_per_step must be > 0, got {self.speed_max_cells_per_step}"
            )


def dynamic_window(current_cells_per_step: tuple[int, int], *, limits: VelocityLimits) -> Tensor:
    """The velocities reachable in one step, ``(Tensor[R, 2], int64)``, vx-major.

    Each axis spans ``[v - a, v + a]`` clipped to ``[min, max]``, and velocities
    whose norm exceeds the speed limit are dropped (0 never is). Empty (``R = 0``)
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
    window = torch.stack([vx.reshape(-1), vy.reshape(-1)], dim=1)
    if math.isfinite(limits.speed_max_cells_per_step):
        speed2 = (window * window).sum(dim=1).to(torch.float64)
        window = window[speed2 <= limits.speed_max_cells_per_step**2 + 1e-9]
    return window


def stopping_offsets(velocities: Tensor, *, limits: VelocityLimits) -> Tensor:
    """Where the robot stands after one step at ``v`` and braking at full deceleration.

    Per axis ``sum_{k >= 0} sign(v) max(|v| - k a, 0)`` cells: the step at ``v``,
    then ``v - a``, ``v - 2a``, ... down to 0 (each axis brakes on its own, as
    :func:`emergency_brake` does).

    Args:
        velocities: ``(Tensor[R, 2], int64)`` cells per step.

    Returns:
        ``(Tensor[R, 2], int64)`` offsets from the robot's cell.
    """
    accel = torch.tensor(limits.accel_cells_per_step2, dtype=torch.int64)  # [2]
    speed = velocities.to(torch.int64).abs()  # [R, 2]
    moving_steps = torch.div(speed + accel - 1, accel, rounding_mode="floor")  # ceil(|v| / a)
    # sum_{k < m} (|v| - k a) = m |v| - a m (m - 1) / 2, with m = ceil(|v| / a).
    distance = moving_steps * speed - accel * moving_steps * (moving_steps - 1) // 2
    return torch.sign(velocities.to(torch.int64)) * distance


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


def union_over_objects(per_object: Tensor) -> Tensor:
    """Eq. (8) over the last axis: ``1 - prod_k (1 - P(k))``, objects independent.

    Args:
        per_object: ``(Tensor[..., K+1])`` probabilities in ``[0, 1]``.

    Returns:
        ``(Tensor[...])``; exactly 1 where some ``P(k)`` is 1.
    """
    return -torch.expm1(torch.log1p(-per_object).sum(dim=-1))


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
        chosen_index: row of ``candidates`` applied; None when the paper's
            rule braked (pvonav's rule always picks a candidate, braking included).
        num_safe: how many candidates were safe.
        rule: the control rule that decided.
        risk: ``(Tensor[R], float32)`` what "safe" was judged on: ``P_{0:T_safe}``
            for the paper's rule, ``P_stop`` for pvonav's (see the module doc).
        evasive: no candidate was safe and pvonav's rule took the least risky move
            instead of braking.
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
    rule: ControlRule = "paper"
    risk: Tensor | None = None
    evasive: bool = False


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
    rule: ControlRule = "paper",
) -> Decision:
    """The control rule: the most useful safe velocity of the window (see the module doc).

    Args:
        grid: the dynamic grid around the robot (its centre cell holds the robot).
        current_cells_per_step: the velocity applied during the last step.
        limits: the robot's bounds.
        goal_offset_cells: where to go (the goal, or a point on the route) relative
            to the centre cell's centre.
        robot_offset_cells: the robot's sub-cell position relative to that centre.
        horizon_steps: ``T_pred``, also the PVO horizon.
        p_safe: ``P_safe`` in ``[0, 1]``.
        robot_radius_cells: radius handed to the PVO, already inflated to cover
            the sub-cell offset (see ``pvo.inflated_radius_cells``).
        rule: ``"paper"`` or ``"pvonav"``.
    """
    if not (0.0 <= p_safe <= 1.0):
        raise ValueError(f"p_safe must be in [0, 1], got {p_safe}")
    if rule not in CONTROL_RULES:
        raise ValueError(f"rule must be one of {CONTROL_RULES}, got {rule!r}")
    for name, pair in (
        ("goal_offset_cells", goal_offset_cells),
        ("robot_offset_cells", robot_offset_cells),
    ):
        if not all(math.isfinite(float(x)) for x in pair):
            raise ValueError(f"{name} must be finite, got {pair}")
    candidates = dynamic_window(current_cells_per_step, limits=limits)  # [R, 2]
    num_r = candidates.shape[0]
    t_safe = 1 + braking_steps(candidates, limits=limits)  # [R]
    horizon = horizon_steps

    def pvo(motions: Tensor, offsets: Tensor | None, *, exclusive: bool) -> CollisionTerms:
        return collision_terms(
            grid.occupancy,
            grid.velocity_pdf,
            grid.labels,
            num_objects=grid.num_objects,
            geometry=grid.geometry,
            robot_velocities=motions,
            robot_offsets_cells=offsets,
            horizon_steps=horizon,
            robot_radius_cells=robot_radius_cells,
            exclusive_over_steps=exclusive,
        )

    index_t_safe = (t_safe.clamp(max=horizon) - 1).unsqueeze(1)  # [R, 1]
    if rule == "paper":
        p_collision = pvo(candidates, None, exclusive=False).cumulative  # [R, T]
        t_coll = collision_time_steps(p_collision, p_safe=p_safe)
        safe = t_coll > t_safe
        risk = p_collision.gather(1, index_t_safe).squeeze(1) if num_r else t_safe.float()
    else:
        # One PVO call for the moving candidates and the standing robots at their
        # stopping points (velocity 0, offset s(v)); stopping points repeat, so
        # each distinct one is evaluated once.
        stops, stand_of = torch.unique(
            stopping_offsets(candidates, limits=limits), dim=0, return_inverse=True
        )  # [S, 2], [R]
        motions = torch.cat([candidates, torch.zeros_like(stops)])  # [R + S, 2]
        offsets = torch.cat([torch.zeros_like(candidates), stops])
        terms = pvo(motions, offsets, exclusive=True)
        assert terms.per_object_prefix is not None and terms.per_object_suffix is not None
        prefix = terms.per_object_prefix[:num_r]  # [R, T, K+1] P_{0:t}(k)
        stand_suffix = terms.per_object_suffix[num_r:]  # [S, T, K+1] P_{t:T}(k), standing
        # P_{0:t}: objects independent (eq. 8), each (object, velocity) counted once.
        p_collision = union_over_objects(prefix)  # [R, T]
        t_coll = collision_time_steps(p_collision, p_safe=p_safe)
        # Per object: moving for T_safe steps, then standing at s(v) until T (union bound).
        k1 = prefix.shape[2]
        moving = prefix.gather(1, index_t_safe[:, :, None].expand(-1, 1, k1)).squeeze(1)  # [R, K+1]
        # [S, T + 1, K+1]: step T + 1 holds nothing (a robot that stops at T).
        suffix = torch.cat([stand_suffix, torch.zeros_like(stand_suffix[:, :1])], dim=1)
        standing = suffix[stand_of, t_safe.clamp(max=horizon)]  # [R, K+1] steps > T_safe
        # Unknown space (k = 0) is a hazard to motion, not a prediction: a hidden
        # obstacle could reach a robot wherever it stands, and standing still is
        # the least exposure there is, so only observed objects count when standing.
        standing[:, 0] = 0.0
        per_object = (moving + standing).clamp(max=1.0)
        risk = union_over_objects(per_object)  # [R] P_stop
        safe = (t_safe < horizon) & (risk <= p_safe)
    utilities = utility(
        candidates, goal_offset_cells=goal_offset_cells, robot_offset_cells=robot_offset_cells
    )
    num_safe = int(safe.sum())
    chosen_index: int | None = None
    order = preference_order(candidates, utilities) if num_r else torch.zeros(0, dtype=torch.int64)
    if num_safe:
        chosen_index = int(order[torch.nonzero(safe[order])[0, 0]])
    elif rule == "pvonav" and num_r:
        # Least risk; among equal risks the first in preference order.
        least = torch.minimum(p_collision[:, -1], risk)[order]
        chosen_index = int(order[int(torch.argmin(least))])  # argmin: first minimum
    if chosen_index is not None:
        chosen = candidates[chosen_index]
        velocity = (int(chosen[0]), int(chosen[1]))
    else:
        velocity = emergency_brake(current_cells_per_step, limits=limits)
    braked = chosen_index is None or (
        num_safe == 0 and velocity == emergency_brake(current_cells_per_step, limits=limits)
    )
    evasive = num_safe == 0 and not braked
    return Decision(
        velocity_cells_per_step=velocity,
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
        evasive=evasive,
    )
