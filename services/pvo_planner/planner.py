"""The control rule in SI units, around one scenario's robot and goal.

Shared by the planner service and the one-process closed loop, so both
decide exactly alike: velocities in m/s at the interface, integer cells per
step inside, the goal and the robot's sub-cell offset relative to the grid.

With ``control_rule = "paper"`` this is the paper's planner: the grid as the
estimator gives it, the utility aimed at the goal in a straight line. With
``"pvonav"`` (the default) the planner also uses what it knows of the static
world (the scenario's static obstacles, or a ``map_server`` map):

* a global route over the inflated map (:mod:`services.pvo_planner.route`),
  and the utility aimed at a point ``lookahead_m`` along it;
* the map folded into the grid, thin slivers of unknown space dropped and
  unknown space's occupancy set (:mod:`services.pvo_planner.static_prior`);
* stall detection: no progress along the route for ``stall_timeout_s`` sets
  ``stalled`` and replans the route from where the robot stands, with the
  static part of what the grid has seen added to the map: object cells held
  occupied at the same world cell for the whole timeout (a wall the map
  lacks, a parked obstacle);
* a detour: when an object the grid holds (not the map) lies on the route
  within ``_BLOCKED_AHEAD_M`` and moves along it (not across: a crossing
  clears the way by itself), and the robot is held back (at most half its top
  speed), the utility aims along a route planned with
  that object's cells occupied, so the robot goes round a slow or oncoming
  obstacle instead of tailing it or waiting; the route itself (progress,
  stalls) is unchanged.

On a device (``device="cuda"``, a holonomic robot): the route, the stall watch
and the map folded into the grid work on the CPU (numpy, the map's own
arrays); the grid they give goes to the device once per decision, where the
PVO works on it with its tables (:mod:`services.pvo_planner.pvo`); the
candidates stay on the CPU, where the rule sorts them, and the PVO's terms
come back there in one copy. A differential-drive robot plans on the CPU only
(:func:`planner_device`).

One module: :class:`Planner` is one control rule whose route, stall watch,
detour and device placement share the state of each decision; the parts that
stand alone live beside it (:mod:`~services.pvo_planner.route`,
:mod:`~services.pvo_planner.static_prior`,
:mod:`~services.pvo_planner.control`,
:mod:`~services.pvo_planner.diff_drive`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

from services.pvo_planner.control import Decision, VelocityLimits, choose_velocity
from services.pvo_planner.diff_drive import UnicycleDecision, UnicycleLimits, choose_unicycle
from services.pvo_planner.pvo import kernel_device
from services.pvo_planner.route import RoutePlanner
from services.pvo_planner.route_follow import (
    Route,
    lookahead_point,
    point_at_m,
    progress_along_m,
)
from services.pvo_planner.static_prior import (
    with_static_map,
    with_unknown_occupancy,
    without_thin_unknown,
)
from shared.devices import usable_device
from shared.grid import DynamicGrid
from shared.scenario import Scenario
from shared.static_map import StaticMap, static_map_from_scenario

__all__ = [
    "MIN_PROGRESS_M",
    "Command",
    "Planner",
    "Progress",
    "applied_diagnostics",
    "planner_device",
]

MIN_PROGRESS_M = 0.1
"""Progress along the route smaller than this does not reset the stall timer."""

_OFF_ROUTE_M = 1.0
"""A robot this far from its route gets a new one from where it is."""

_BLOCKED_AHEAD_M = 3.0
"""How far along the route an observed object is looked for (the detour below)."""

_BLOCKER_OCCUPANCY = 0.5
"""An object cell at least this likely occupied can block the route."""

_SEEN_STILL_OCCUPANCY = 0.8
"""An object cell this likely occupied, at the same world cell for a whole stall
timeout, is taken as part of the static world when the route is replanned."""

_CROSSING_SPEED_CELLS_PER_STEP = 1.0
"""An object whose mean velocity across the route is faster than this clears the
route by itself (a crossing): no detour round it."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Command:
    """A decision as the robot is commanded (what a :class:`Proposal` carries).

    Attributes:
        frame_id: ``"odom"`` (holonomic: ``linear_mps`` is ``(vx, vy)`` in the
            odometry frame) or ``"base_link"`` (differential drive: ``(v, 0)``).
        linear_mps: the linear velocity in that frame.
        angular_radps: the turn rate (0 for a holonomic robot).
    """

    frame_id: Literal["odom", "base_link"]
    linear_mps: tuple[float, float]
    angular_radps: float


@dataclass(frozen=True, slots=True, kw_only=True)
class Progress:
    """Where the robot stands on its way, after a decision.

    Attributes:
        remaining_m: the least distance left to the goal along the route (the
            straight line without one) since the stall timer last started.
        stalled: no progress for ``stall_timeout_s``.
        num_stalls: stalls since the start (each onset counts once).
        target_m: the point the utility aimed at.
    """

    remaining_m: float
    stalled: bool
    num_stalls: int
    target_m: tuple[float, float]


class Planner:
    """The control rule in SI units around one scenario's robot and goal.

    Args:
        scenario: the robot, the goal and the planner's parameters.
        static_map: what the robot knows of the static world; default (pvonav's
            rule) the scenario's static obstacles. The paper's rule uses none.
        device: where the PVO runs (see the module doc and :func:`planner_device`).

    Raises:
        ValueError: a device this machine lacks, or one the robot cannot plan on.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        static_map: StaticMap | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self._scenario = scenario
        self.device = planner_device(scenario, device)
        self.geometry = scenario.geometry
        self.rule = scenario.planner.control_rule
        cells = scenario.velocity_limits_cells_per_step()
        self.limits = VelocityLimits(
            min_cells_per_step=cells.min_cells_per_step,
            max_cells_per_step=cells.max_cells_per_step,
            accel_cells_per_step2=cells.accel_cells_per_step2,
            speed_max_cells_per_step=cells.speed_max_cells_per_step,
        )
        q = self.geometry.cell_size_m
        self.robot_radius_cells = (
            scenario.robot.radius_m + scenario.planner.footprint_margin_m
        ) / q
        self.kind = scenario.robot.kind
        self.unicycle: UnicycleLimits | None = None
        base = scenario.robot.diff_drive
        if base is not None:
            g = self.geometry
            self.unicycle = UnicycleLimits(
                linear_min_cells_per_step=math.ceil(
                    g.mps_to_cells_per_step(base.linear_speed_min_mps) - 1e-9
                ),
                linear_max_cells_per_step=math.floor(
                    g.mps_to_cells_per_step(base.linear_speed_max_mps) + 1e-9
                ),
                linear_accel_cells_per_step2=cells.accel_cells_per_step2[0],
                angular_max_rad_per_step=base.angular_speed_max_radps * g.step_s,
                angular_accel_rad_per_step2=base.angular_accel_max_radps2 * g.step_s**2,
            )
        self.goal_m = scenario.goal.position_m
        self._routes: RoutePlanner | None = None
        if self.rule == "pvonav":
            if static_map is None:
                static_map = static_map_from_scenario(scenario)
            self._routes = RoutePlanner(static_map, inflation_m=_route_inflation_m(scenario))
        self.static_map = static_map
        top_speed = max(abs(v) for v in (*cells.min_cells_per_step, *cells.max_cells_per_step))
        self._top_speed_cells = min(float(top_speed), cells.speed_max_cells_per_step)
        # How far unknown space can matter (static_prior.with_static_map).
        horizon = scenario.planner.horizon_steps
        self._reach_cells = (
            (self.geometry.max_velocity_cells_per_step + top_speed) * horizon
            + math.ceil(self.robot_radius_cells)
            + 1
        )
        self.route: Route | None = None
        self._progress_m = 0.0
        self._best_remaining_m = math.inf
        self._best_time_s: float | None = None
        self._stalled = False
        self._num_stalls = 0
        # World cell -> since when it has been seen occupied without a break.
        self._occupied_since_s: dict[tuple[int, int], float] = {}
        self._target_m = self.goal_m

    # --- units ---------------------------------------------------------------

    def to_cells_per_step(self, velocity_mps: tuple[float, float]) -> tuple[int, int]:
        g = self.geometry
        return (
            round(g.mps_to_cells_per_step(velocity_mps[0])),
            round(g.mps_to_cells_per_step(velocity_mps[1])),
        )

    def to_mps(self, velocity_cells_per_step: tuple[int, int]) -> tuple[float, float]:
        g = self.geometry
        return (
            g.cells_per_step_to_mps(velocity_cells_per_step[0]),
            g.cells_per_step_to_mps(velocity_cells_per_step[1]),
        )

    # --- the route -----------------------------------------------------------

    def set_goal(self, goal_m: tuple[float, float]) -> None:
        """Go somewhere else from now on (the route is planned at the next decision)."""
        self.goal_m = (float(goal_m[0]), float(goal_m[1]))
        self.route = None
        self._best_remaining_m = math.inf
        self._best_time_s = None
        self._stalled = False

    def _replan(self, position_m: tuple[float, float]) -> None:
        if self._routes is None:
            return
        self.route = self._routes.plan(position_m, self.goal_m)
        self._progress_m = 0.0

    def _remaining_m(self, position_m: tuple[float, float]) -> float:
        if self.route is None:
            return math.hypot(position_m[0] - self.goal_m[0], position_m[1] - self.goal_m[1])
        return self.route.length_m - self._progress_m

    def _aim(self, position_m: tuple[float, float]) -> tuple[float, float]:
        """The utility's target: a look-ahead point on the route, or the goal."""
        if self._routes is None:
            return self.goal_m
        if self.route is None:
            self._replan(position_m)
        route = self.route
        if route is None:
            return self.goal_m
        lookahead = self._scenario.planner.lookahead_m
        self._progress_m = progress_along_m(
            route, position_m, progress_m=self._progress_m, search_ahead_m=2.0 * lookahead
        )
        here = np.asarray(position_m)
        nearest = lookahead_point(route, position_m, lookahead_m=0.0, progress_m=self._progress_m)
        if float(np.hypot(*(here - np.asarray(nearest)))) > _OFF_ROUTE_M:
            self._replan(position_m)
            if self.route is None:
                return self.goal_m
            route = self.route
        if self.unicycle is not None:
            # A robot that faces where it goes aims no further than it can see round a
            # corner, or it would face into the corner.
            return self._routes.farthest_visible_m(
                route,
                position_m,
                from_m=self._progress_m,
                to_m=self._progress_m + lookahead,
                clearance_m=self._scenario.robot.radius_m,
            )
        return lookahead_point(
            route, position_m, lookahead_m=lookahead, progress_m=self._progress_m
        )

    def _detour_target(
        self,
        grid: DynamicGrid,
        position_m: tuple[float, float],
        static: torch.Tensor,
        *,
        target_m: tuple[float, float],
    ) -> tuple[float, float] | None:
        """The look-ahead point of a route round the objects blocking the route ahead."""
        route, static_map = self.route, self.static_map
        if route is None or static_map is None:
            return None
        labels = grid.labels
        objects = (labels >= 1) & (labels <= grid.num_objects) & ~_beside(static)
        objects &= grid.occupancy >= _BLOCKER_OCCUPANCY
        if not bool(objects.any()):
            return None
        g = grid.geometry
        heading = np.asarray(target_m) - np.asarray(position_m)
        norm = float(np.hypot(*heading))
        if norm == 0.0:
            return None
        heading /= norm
        cells_t = torch.nonzero(objects)  # [M, 2] grid indices
        pdf = grid.velocity_pdf[:, cells_t[:, 0], cells_t[:, 1]].double().numpy()  # [N, M]
        mean_v = pdf.T @ g.velocity_bins().astype(np.float64)  # [M, 2] cells/step
        across = np.abs(mean_v @ np.array([-heading[1], heading[0]]))  # [M]
        cells = cells_t.numpy()[across <= _CROSSING_SPEED_CELLS_PER_STEP]
        if cells.shape[0] == 0:
            return None
        world = g.index_to_world(cells, origin_cell=grid.origin_cell)  # [M, 2] m
        # Route points ahead, every half cell.
        q = g.cell_size_m
        ahead = np.arange(self._progress_m, self._progress_m + _BLOCKED_AHEAD_M, 0.5 * q)
        points = np.array([point_at_m(route, float(a)) for a in ahead])  # [A, 2]
        reach = self._scenario.robot.radius_m + self._scenario.planner.footprint_margin_m + q
        gaps = np.linalg.norm(points[:, None, :] - world[None, :, :], axis=-1)  # [A, M]
        if not bool((gaps <= reach).any()):
            return None
        assert self._routes is not None
        detour = RoutePlanner(
            static_map.with_occupied_points(world), inflation_m=self._routes.inflation_m
        ).plan(position_m, self.goal_m)
        if detour is None:
            return None
        return lookahead_point(detour, position_m, lookahead_m=self._scenario.planner.lookahead_m)

    def _watch_occupied(self, grid: DynamicGrid, time_s: float) -> None:
        """Keep, per world cell the grid holds an object in, since when it has (no break)."""
        labels = grid.labels
        seen = (labels >= 1) & (labels <= grid.num_objects)
        seen &= grid.occupancy >= _SEEN_STILL_OCCUPANCY
        cells = torch.nonzero(seen).numpy()  # [M, 2] grid indices
        cx, cy = grid.geometry.center_index
        ox, oy = grid.origin_cell
        now = {(int(i) - cx + ox, int(j) - cy + oy) for i, j in cells}  # world cells
        since = self._occupied_since_s
        self._occupied_since_s = {c: since.get(c, time_s) for c in now}

    def _watch_progress(self, position_m: tuple[float, float], time_s: float) -> None:
        remaining = self._remaining_m(position_m)
        if self._best_time_s is None or remaining < self._best_remaining_m - MIN_PROGRESS_M:
            self._best_remaining_m = remaining
            self._best_time_s = time_s
            self._stalled = False
            return
        timeout_s = self._scenario.planner.stall_timeout_s
        if time_s - self._best_time_s >= timeout_s:
            if not self._stalled:
                self._num_stalls += 1
            self._stalled = True
            # Try another way from here, round what has stood still all along; the
            # timer starts again.
            still = [c for c, t in self._occupied_since_s.items() if time_s - t >= timeout_s]
            if still and self._routes is not None:
                q = self.geometry.cell_size_m
                self._routes.add_occupied_points(np.asarray(still, dtype=np.float64) * q)
            self._replan(position_m)
            self._best_remaining_m = self._remaining_m(position_m)
            self._best_time_s = time_s

    @property
    def progress(self) -> Progress:
        """Where the robot stood at the last decision (see :class:`Progress`)."""
        remaining = self._best_remaining_m if math.isfinite(self._best_remaining_m) else math.nan
        return Progress(
            remaining_m=remaining,
            stalled=self._stalled,
            num_stalls=self._num_stalls,
            target_m=self._target_m,
        )

    # --- deciding ------------------------------------------------------------

    def static_cells(self, grid: DynamicGrid) -> torch.Tensor:
        """``(Tensor[X, Y], bool)`` the grid's cells that the static map holds occupied
        (off the map counts as occupied)."""
        static_map = self.static_map
        if static_map is None:
            return torch.zeros(grid.geometry.size_cells, dtype=torch.bool)
        nx, ny = grid.geometry.size_cells
        cx, cy = grid.geometry.center_index
        q = grid.geometry.cell_size_m
        ix = np.arange(nx) - cx + grid.origin_cell[0]  # world cells
        iy = np.arange(ny) - cy + grid.origin_cell[1]
        centers = np.stack(np.meshgrid(ix * q, iy * q, indexing="ij"), axis=-1)  # [X, Y, 2]
        cells = static_map.cells_of(centers)
        mx, my = static_map.size_cells
        inside = (cells[..., 0] >= 0) & (cells[..., 0] < mx) & (cells[..., 1] >= 0)
        inside &= cells[..., 1] < my
        occupied = np.ones((nx, ny), dtype=np.bool_)
        occupied[inside] = static_map.occupied[cells[..., 0][inside], cells[..., 1][inside]]
        return torch.from_numpy(occupied)

    def decide(
        self,
        grid: DynamicGrid,
        *,
        robot_position_m: tuple[float, float],
        current_cells_per_step: tuple[int, int],
        time_s: float = 0.0,
    ) -> Decision:
        """Choose the next velocity.

        Args:
            grid: the dynamic grid around the robot.
            robot_position_m: where the robot is (odom frame).
            current_cells_per_step: its velocity, on the grid's lattice.
            time_s: when (the simulation's time, or the grid's stamp): the stall
                timer runs on it.
        """
        if self.unicycle is not None:
            raise ValueError("decide: the robot is differential-drive; use decide_unicycle")
        q = self.geometry.cell_size_m
        ox, oy = grid.origin_cell
        position = (float(robot_position_m[0]), float(robot_position_m[1]))
        planned_on, target = self._prepare(
            grid, position, time_s=time_s, speed_cells_per_step=math.hypot(*current_cells_per_step)
        )
        return choose_velocity(
            self._on_device(planned_on),
            current_cells_per_step=current_cells_per_step,
            limits=self.limits,
            goal_offset_cells=(target[0] / q - ox, target[1] / q - oy),
            robot_offset_cells=(position[0] / q - ox, position[1] / q - oy),
            horizon_steps=self._scenario.planner.horizon_steps,
            p_safe=self._scenario.planner.p_safe,
            robot_radius_cells=self.robot_radius_cells,
            rule=self.rule,
        )

    def decide_unicycle(
        self,
        grid: DynamicGrid,
        *,
        robot_position_m: tuple[float, float],
        robot_yaw_rad: float,
        speed_mps: float,
        angular_radps: float,
        time_s: float = 0.0,
    ) -> UnicycleDecision:
        """Choose the next ``(v, omega)`` of a differential-drive robot.

        Args:
            grid: the dynamic grid around the robot.
            robot_position_m: where the robot is (odom frame).
            robot_yaw_rad: its heading (odom frame).
            speed_mps: its forward speed (odometry).
            angular_radps: its turn rate (odometry).
            time_s: as :meth:`decide`.
        """
        limits = self.unicycle
        if limits is None:
            raise ValueError("decide_unicycle: the robot is holonomic; use decide")
        g = self.geometry
        q = g.cell_size_m
        ox, oy = grid.origin_cell
        position = (float(robot_position_m[0]), float(robot_position_m[1]))
        speed_cells = g.mps_to_cells_per_step(speed_mps)
        planned_on, target = self._prepare(
            grid, position, time_s=time_s, speed_cells_per_step=abs(speed_cells)
        )
        return choose_unicycle(
            planned_on,
            speed_cells_per_step=speed_cells,
            angular_rad_per_step=angular_radps * g.step_s,
            yaw_rad=robot_yaw_rad,
            limits=limits,
            goal_offset_cells=(target[0] / q - ox, target[1] / q - oy),
            robot_offset_cells=(position[0] / q - ox, position[1] / q - oy),
            horizon_steps=self._scenario.planner.horizon_steps,
            p_safe=self._scenario.planner.p_safe,
            robot_radius_cells=self.robot_radius_cells,
            rule=self.rule,
        )

    def decide_at(
        self,
        grid: DynamicGrid,
        *,
        robot_position_m: tuple[float, float],
        robot_yaw_rad: float,
        velocity_mps: tuple[float, float],
        angular_radps: float,
        time_s: float = 0.0,
    ) -> Decision | UnicycleDecision:
        """:meth:`decide` or :meth:`decide_unicycle`, whichever the robot's kind needs,
        from the robot's state as odometry gives it (velocity in the odometry frame)."""
        if self.unicycle is None:
            return self.decide(
                grid,
                robot_position_m=robot_position_m,
                current_cells_per_step=self.to_cells_per_step(velocity_mps),
                time_s=time_s,
            )
        speed = velocity_mps[0] * math.cos(robot_yaw_rad) + velocity_mps[1] * math.sin(
            robot_yaw_rad
        )
        return self.decide_unicycle(
            grid,
            robot_position_m=robot_position_m,
            robot_yaw_rad=robot_yaw_rad,
            speed_mps=speed,
            angular_radps=angular_radps,
            time_s=time_s,
        )

    def command(self, decision: Decision | UnicycleDecision) -> Command:
        """The decision as a velocity command in SI units, in the robot's frame of command."""
        g = self.geometry
        if isinstance(decision, UnicycleDecision):
            return Command(
                frame_id="base_link",
                linear_mps=(g.cells_per_step_to_mps(decision.linear_cells_per_step), 0.0),
                angular_radps=decision.angular_rad_per_step / g.step_s,
            )
        return Command(
            frame_id="odom",
            linear_mps=self.to_mps(decision.velocity_cells_per_step),
            angular_radps=0.0,
        )

    def _on_device(self, grid: DynamicGrid) -> DynamicGrid:
        """The grid the rule plans on, on the planner's device: one copy of each tensor
        per decision, none where they are there already (the CPU)."""
        device = self.device
        tensors = (grid.occupancy, grid.velocity_pdf, grid.labels)
        if all(t.device == device for t in tensors):
            return grid
        return replace(
            grid,
            occupancy=grid.occupancy.to(device),
            velocity_pdf=grid.velocity_pdf.to(device),
            labels=grid.labels.to(device),
        )

    def _prepare(
        self,
        grid: DynamicGrid,
        position: tuple[float, float],
        *,
        time_s: float,
        speed_cells_per_step: float,
    ) -> tuple[DynamicGrid, tuple[float, float]]:
        """Progress, stalls and the route; the grid the rule plans on and the utility's target."""
        q = self.geometry.cell_size_m
        target = self._aim(position)
        if self._routes is not None:
            self._watch_occupied(grid, time_s)
        self._watch_progress(position, time_s)
        if self._stalled:
            target = self._aim(position)
        planned_on = grid
        if self.rule == "pvonav":
            spec = self._scenario.planner
            if self.static_map is not None:
                static = self.static_cells(grid)
                # Only a robot held back looks for a way round (at speed it is not tailing);
                # a differential-drive one always does, as it cannot step aside late.
                slow = (
                    self.unicycle is not None or speed_cells_per_step <= 0.5 * self._top_speed_cells
                )
                detour = (
                    self._detour_target(grid, position, static, target_m=target) if slow else None
                )
                if detour is not None:
                    target = detour
                planned_on = with_static_map(planned_on, static, reach_cells=self._reach_cells)
            planned_on = without_thin_unknown(
                planned_on, radius_cells=spec.hidden_obstacle_radius_m / q
            )
            planned_on = with_unknown_occupancy(planned_on, prior=spec.unknown_occupancy)
        self._target_m = target
        return planned_on, target


def planner_device(
    scenario: Scenario, device: torch.device | str, *, option: str = "device"
) -> torch.device:
    """The device a planner for ``scenario`` runs its PVO on (``cuda`` with its index).

    ``option`` says how ``device`` was given, for the message (``--device``).

    Raises:
        ValueError: this machine cannot compute on ``device`` (see
            :func:`services.pvo_planner.config.usable_device`), or a differential-drive
            robot on another device than the CPU: its PVO along arcs
            (:mod:`services.pvo_planner.pvo_paths`) and its rule run on the CPU only.
    """
    name = str(device)
    resolved = usable_device(name, option=option)
    if resolved.type != "cpu" and scenario.robot.diff_drive is not None:
        raise ValueError(
            f"{option} {name!r}: a differential-drive robot's planner (the PVO along arcs) "
            "runs on the CPU only; use cpu"
        )
    return kernel_device(resolved)


def _route_inflation_m(scenario: Scenario) -> float:
    """How far the route keeps the robot's centre from the map: its radius and
    ``route_margin_m``. A differential-drive robot keeps at least as far as the
    PVO's own footprint reaches (radius, ``footprint_margin_m``, and the lattice's
    rounding of its arcs, ``sqrt(2)/2 + 1/2`` cell): it cannot slide sideways off a
    route that hugs a corner, so a route inside that band would have it face a
    corner it may not approach."""
    robot, spec = scenario.robot, scenario.planner
    inflation = robot.radius_m + spec.route_margin_m
    if robot.diff_drive is not None:
        lattice_m = (math.sqrt(2.0) / 2.0 + 0.5) * scenario.grid.cell_size_m
        inflation = max(inflation, robot.radius_m + spec.footprint_margin_m + lattice_m)
    return inflation


def _beside(mask: torch.Tensor) -> torch.Tensor:
    """``mask`` grown by one cell (8-neighbours)."""
    grown = torch.nn.functional.max_pool2d(mask.to(torch.float32)[None, None], 3, 1, 1)
    return grown[0, 0] > 0


def applied_diagnostics(
    decision: Decision | UnicycleDecision, *, step_s: float
) -> tuple[float, float]:
    """``(P_{0:T}, T_coll in s)`` of the chosen velocity (of the first candidate when braking).

    With no candidate at all (a current velocity outside every bound) nothing was
    evaluated: collision probability 1, ``T_coll`` 0.
    """
    if decision.p_collision.numel() == 0:
        return 1.0, 0.0
    index = decision.chosen_index if decision.chosen_index is not None else 0
    p_collision = min(1.0, float(decision.p_collision[index, -1]))
    return p_collision, float(decision.t_coll_steps[index]) * step_s
