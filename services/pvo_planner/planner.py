"""The PVO control rule in SI units, around one scenario's robot and goal.

Shared by the planner service and the one-process closed loop, so both
decide exactly alike: velocities in m/s at the interface, integer cells per
step inside, the goal and the robot's sub-cell offset relative to the grid.
"""

from __future__ import annotations

from services.pvo_planner.control import Decision, VelocityLimits, choose_velocity
from shared.grid import DynamicGrid
from shared.scenario import Scenario

__all__ = ["Planner", "applied_diagnostics"]


class Planner:
    """The PVO control rule in SI units around one scenario's robot and goal."""

    def __init__(self, scenario: Scenario) -> None:
        self._scenario = scenario
        self.geometry = scenario.geometry
        cells = scenario.velocity_limits_cells_per_step()
        self.limits = VelocityLimits(
            min_cells_per_step=cells.min_cells_per_step,
            max_cells_per_step=cells.max_cells_per_step,
            accel_cells_per_step2=cells.accel_cells_per_step2,
        )
        q = self.geometry.cell_size_m
        self.robot_radius_cells = (
            scenario.robot.radius_m + scenario.planner.footprint_margin_m
        ) / q

    def to_cells_per_step(self, velocity_mps: tuple[float, float]) -> tuple[int, int]:
        g = self.geometry
        return (
            round(g.mps_to_cells_per_step(velocity_mps[0])),
            round(g.mps_to_cells_per_step(velocity_mps[1])),
        )

    def decide(
        self,
        grid: DynamicGrid,
        *,
        robot_position_m: tuple[float, float],
        current_cells_per_step: tuple[int, int],
    ) -> Decision:
        q = self.geometry.cell_size_m
        ox, oy = grid.origin_cell
        goal = self._scenario.goal.position_m
        return choose_velocity(
            grid,
            current_cells_per_step=current_cells_per_step,
            limits=self.limits,
            goal_offset_cells=(goal[0] / q - ox, goal[1] / q - oy),
            robot_offset_cells=(robot_position_m[0] / q - ox, robot_position_m[1] / q - oy),
            horizon_steps=self._scenario.planner.horizon_steps,
            p_safe=self._scenario.planner.p_safe,
            robot_radius_cells=self.robot_radius_cells,
        )

    def to_mps(self, velocity_cells_per_step: tuple[int, int]) -> tuple[float, float]:
        g = self.geometry
        return (
            g.cells_per_step_to_mps(velocity_cells_per_step[0]),
            g.cells_per_step_to_mps(velocity_cells_per_step[1]),
        )


def applied_diagnostics(decision: Decision, *, step_s: float) -> tuple[float, float]:
    """``(P_{0:T}, T_coll in s)`` of the chosen velocity (of the first candidate when braking).

    With no candidate at all (a current velocity outside every bound) nothing was
    evaluated: collision probability 1, ``T_coll`` 0.
    """
    if decision.p_collision.numel() == 0:
        return 1.0, 0.0
    index = decision.chosen_index if decision.chosen_index is not None else 0
    p_collision = min(1.0, float(decision.p_collision[index, -1]))
    return p_collision, float(decision.t_coll_steps[index]) * step_s
