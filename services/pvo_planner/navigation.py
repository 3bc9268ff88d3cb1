"""What the planner says about its navigation, and which goal it follows.

* The navigation state (:func:`nav_state`: ``idle``, ``arrived``, ``blocked``,
  ``stalled``, ``moving``, in that order) from what the planner knows after a
  decision, and the :class:`~shared.messages.NavStatus` that carries it
  (:func:`nav_status`: ``since_ns`` kept while the state and the goal stay).
* When the status is due on the bus (:class:`NavReporter`): on every change of
  state or goal, and at least every :data:`NAV_STATUS_PERIOD_S`.
* Which goal is followed (:func:`newer_goal`): the newest by ``seq``; a repeat
  changes nothing, an older one is refused.

Pure: the clock is injected, nothing here touches the bus.
:mod:`services.pvo_planner.node` publishes what these decide.
"""

from __future__ import annotations

import math

from shared.clock import NS_PER_S, Clock
from shared.messages import CodecError, Goal, NavStateName, NavStatus, decode

__all__ = [
    "ARRIVED_HOLD",
    "NAV_STATUS_PERIOD_S",
    "SCENARIO_GOAL_SEQ",
    "NavReporter",
    "nav_state",
    "nav_status",
    "newer_goal",
]

NAV_STATUS_PERIOD_S = 1.0
"""The navigation status is published on every change and at least this often."""

SCENARIO_GOAL_SEQ = -1
"""``NavStatus.goal_seq`` while the planner follows the scenario's own goal."""

ARRIVED_HOLD = 2.0
"""Once arrived, the robot stays ``arrived`` until it is this many goal tolerances
away: a robot holding position at the goal wavers by a cell or so, and the status
should not flicker between ``arrived`` and ``moving`` with it."""


def nav_state(
    *,
    robot_position_m: tuple[float, float] | None,
    goal_m: tuple[float, float],
    tolerance_m: float,
    route_found: bool,
    stalled: bool,
    was_arrived: bool = False,
) -> tuple[NavStateName, str]:
    """The navigation state and its reason, from what the planner knows after a decision.

    In this order: ``idle`` without a fresh grid (``robot_position_m`` None: no
    grid yet, or none for the planner's ``max_grid_age_s``); ``arrived`` within
    ``tolerance_m`` of the goal (``ARRIVED_HOLD`` times that while ``was_arrived``);
    ``blocked`` without a route to the goal (``route_found`` False: pvonav's rule
    found none through the known map); ``stalled`` (the planner's stall flag);
    else ``moving``.
    """
    if robot_position_m is None:
        return "idle", "no fresh grid: not planning"
    distance_m = math.hypot(robot_position_m[0] - goal_m[0], robot_position_m[1] - goal_m[1])
    reach_m = tolerance_m * (ARRIVED_HOLD if was_arrived else 1.0)
    if distance_m <= reach_m:
        return "arrived", f"within the goal tolerance ({tolerance_m:g} m)"
    if not route_found:
        return "blocked", "no route to the goal through the known map"
    if stalled:
        return "stalled", "no progress along the route: replanning round what stands still"
    return "moving", "on the way to the goal"


def nav_status(
    previous: NavStatus | None,
    *,
    seq: int,
    stamp_ns: int,
    state: NavStateName,
    reason: str,
    goal_m: tuple[float, float],
    goal_seq: int,
    remaining_m: float,
) -> NavStatus:
    """The status at ``stamp_ns``; ``since_ns`` carries over from ``previous`` while the
    state and the goal are the same, and is ``stamp_ns`` when either changes."""
    same = previous is not None and (previous.state, previous.goal_seq) == (state, goal_seq)
    return NavStatus(
        seq=seq,
        stamp_ns=stamp_ns,
        state=state,
        reason=reason,
        goal_m=goal_m,
        goal_seq=goal_seq,
        remaining_m=remaining_m,
        since_ns=previous.since_ns if same and previous is not None else stamp_ns,
    )


class NavReporter:
    """Keeps the navigation status and says when it is due on the bus.

    :meth:`update` returns the new status on a change of state or goal, and
    again once ``period_s`` (monotonic) has passed since the last one sent;
    None otherwise. Stamps and ``since_ns`` are the clock's wall time, the one
    a reader in another process can compare.
    """

    def __init__(self, *, clock: Clock, period_s: float = NAV_STATUS_PERIOD_S) -> None:
        self._clock = clock
        self._period_ns = round(period_s * NS_PER_S)
        self._seq = 0
        self._sent_ns: int | None = None
        self.latest: NavStatus | None = None

    def update(
        self,
        *,
        state: NavStateName,
        reason: str,
        goal_m: tuple[float, float],
        goal_seq: int,
        remaining_m: float,
    ) -> NavStatus | None:
        previous = self.latest
        status = nav_status(
            previous,
            seq=self._seq,
            stamp_ns=self._clock.wall_ns(),
            state=state,
            reason=reason,
            goal_m=goal_m,
            goal_seq=goal_seq,
            remaining_m=remaining_m,
        )
        self.latest = status
        now_ns = self._clock.now_ns()
        changed = previous is None or (previous.state, previous.goal_seq) != (state, goal_seq)
        if not changed and self._sent_ns is not None and now_ns - self._sent_ns < self._period_ns:
            return None
        self._sent_ns = now_ns
        self._seq += 1
        return status


def newer_goal(payload: bytes, *, followed_seq: int) -> Goal | None:
    """The goal in ``payload`` if it is newer than the one followed; None for a repeat.

    Raises:
        CodecError: it does not decode, or it is older (a lower ``seq``).
    """
    goal = decode(Goal, payload)
    if goal.seq < followed_seq:
        raise CodecError(f"Goal.seq: {goal.seq} before {followed_seq}, the goal followed")
    return None if goal.seq == followed_seq else goal
