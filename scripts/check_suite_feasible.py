"""Whether each suite scene can be solved at all, by a robot that knows the future.

For every scene of ``deploy/scenarios/suite/`` and a few seeds (the seed moves
the moving obstacles' starts, as in a run), a breadth-first search over
space-time ``(x, y, t)`` finds the earliest time at which a robot that knows
every obstacle's motion exactly can reach the goal without touching anything:

* positions on a 0.1 m lattice over ``world.bounds_m`` (the robot's centre
  stays inside the bounds), time in steps of ``planner.step_s`` (0.2 s);
* from one step to the next the robot moves by any lattice offset no longer
  than ``speed_max_mps * step_s`` (and within the per-axis limits), or waits;
  acceleration is not limited (this asks whether a way exists, not whether
  this robot's controller can take it);
* a lattice point is free at an instant when the robot's disc there clears
  every obstacle (static ones included) by a margin that covers the motion
  between two instants: both move linearly over a step, so two free instants
  could hide a contact in between. The margin is ``sqrt(R^2 + (L/2)^2) - R``
  for a relative displacement ``L`` over one step and a combined radius ``R``
  (robot + disc; the robot alone against a box's or a polygon's corners;
  static polygons count as unions of convex pieces here, which the suite's
  are): the depth of a chord of length ``L`` in a circle of radius
  ``R + margin``. So a way found is collision-free at every instant, not
  only at the step instants.

The goal is reached when the centre is within ``goal.tolerance_m``. A scene
is feasible for a seed when the goal is reached within ``max_steps``. The
table gives the earliest arrival time, or NONE; ``--json`` writes it too.
Each way found is then replayed through the simulator's own swept clearance
(``World.min_clearance_over_step_m``, every instant of every step), and the
least clearance along it is checked to be positive (the ``clear`` column:
the least over the seeds).

    .venv/bin/python scripts/check_suite_feasible.py [--seeds 5] [--scene NAME ...] [--json OUT]

Exit status 0 when every scene is feasible for every seed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from services.sensor_sim.geometry import point_in_polygon, polygon_boundary_distance_m
from services.sensor_sim.world import ObstacleState, World
from shared.scenario import Scenario, load_scenario, suite_scenarios

LATTICE_M = 0.1
BoolGrid = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class Result:
    scene: str
    seed: int
    feasible: bool
    time_s: float | None  # earliest arrival; None when none within max_steps
    straight_line_s: float  # the straight line at full speed, for comparison
    min_clearance_m: float | None  # along the way found, every instant (World's swept check)


def _chord_margin_m(*, combined_radius_m: float, step_displacement_m: float) -> float:
    """How much clearance at both ends of a step keeps the whole step clear (see module doc)."""
    r = combined_radius_m
    return math.sqrt(r * r + (step_displacement_m / 2.0) ** 2) - r


def _signed_distance_m(points_m: FloatArray, state: ObstacleState) -> FloatArray:
    """``[M]`` signed distance from points to an obstacle's outline (negative inside)."""
    if state.radius_m is not None:
        return np.hypot(*(points_m - state.position_m).T) - state.radius_m  # type: ignore[no-any-return]
    assert state.vertices_m is not None
    d = polygon_boundary_distance_m(points_m, state.vertices_m)
    return np.where(point_in_polygon(points_m, state.vertices_m), -d, d)


def _max_speed_mps(scenario: Scenario, name: str) -> float:
    (spec,) = (m for m in scenario.moving_obstacles if m.name == name)
    if spec.velocity_mps is not None:
        return math.hypot(*spec.velocity_mps)
    return max(spec.speeds_mps)


def _move_kernel(*, axis_cells: tuple[int, int], norm_cells: float) -> BoolGrid:
    """``[2n+1, 2n+1]`` the lattice moves of one step: per axis and in norm."""
    n = max(axis_cells)
    dx, dy = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1), indexing="ij")
    return (
        (np.abs(dx) <= axis_cells[0])
        & (np.abs(dy) <= axis_cells[1])
        & ((dx * dx + dy * dy) <= norm_cells * norm_cells + 1e-9)
    )


def solve(scenario: Scenario, *, seed: int, name: str) -> Result:
    """The earliest collision-free arrival for one scene and seed (see the module doc)."""
    world = World(scenario, seed=seed)
    robot = scenario.robot
    tau = scenario.planner.step_s
    xmin, ymin, xmax, ymax = scenario.world.bounds_m
    xs = np.arange(xmin, xmax + 1e-9, LATTICE_M)
    ys = np.arange(ymin, ymax + 1e-9, LATTICE_M)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")  # [X, Y]
    points = np.stack([gx.ravel(), gy.ravel()], axis=1)  # [X*Y, 2]
    shape = gx.shape

    vx, vy = robot.velocity_max_mps
    if robot.velocity_min_mps != (-vx, -vy):
        raise ValueError(f"{name}: the search assumes per-axis limits symmetric about zero")
    speed_mps = min(robot.speed_max_mps, math.hypot(vx, vy))
    step_m = speed_mps * tau  # the longest move in one step
    kernel = _move_kernel(
        axis_cells=(
            math.floor(vx * tau / LATTICE_M + 1e-9),
            math.floor(vy * tau / LATTICE_M + 1e-9),
        ),
        norm_cells=step_m / LATTICE_M,
    )

    # Static obstacles: the robot alone against convex corners, the robot's own step.
    static_margin = _chord_margin_m(combined_radius_m=robot.radius_m, step_displacement_m=step_m)
    free_static = np.ones(points.shape[0], dtype=bool)
    for state in world.obstacle_states(time_s=0.0):
        if not state.moving:
            free_static &= _signed_distance_m(points, state) > robot.radius_m + static_margin
    margins = {}
    for m in scenario.moving_obstacles:
        combined = robot.radius_m + (m.radius_m or 0.0)
        margins[m.name] = _chord_margin_m(
            combined_radius_m=combined,
            step_displacement_m=step_m + _max_speed_mps(scenario, m.name) * tau,
        )

    def free_at(step: int) -> BoolGrid:
        free = free_static.copy()
        for state in world.obstacle_states(time_s=step * tau):
            if state.moving:
                clear = robot.radius_m + margins[state.name]
                free &= _signed_distance_m(points, state) > clear
        return free.reshape(shape)

    goal = np.hypot(gx - scenario.goal.position_m[0], gy - scenario.goal.position_m[1])
    at_goal = goal <= scenario.goal.tolerance_m
    start = (
        round((robot.start_m[0] - xmin) / LATTICE_M),
        round((robot.start_m[1] - ymin) / LATTICE_M),
    )
    reach = np.zeros(shape, dtype=bool)
    reach[start] = free_at(0)[start]
    layers = [reach]
    line_s = math.dist(robot.start_m, scenario.goal.position_m) / speed_mps
    for step in range(scenario.max_steps + 1):
        if not reach.any():
            break
        if (reach & at_goal).any():
            path = _backtrack(layers, end=reach & at_goal, kernel=kernel)
            positions = [(float(xs[i]), float(ys[j])) for i, j in path]
            clearance = _replay_min_clearance_m(world, positions, step_s=tau)
            return Result(
                scene=name,
                seed=seed,
                feasible=clearance > 0.0,
                time_s=round(step * tau, 6),
                straight_line_s=line_s,
                min_clearance_m=clearance,
            )
        reach = ndimage.binary_dilation(reach, structure=kernel) & free_at(step + 1)
        layers.append(reach)
    return Result(
        scene=name,
        seed=seed,
        feasible=False,
        time_s=None,
        straight_line_s=line_s,
        min_clearance_m=None,
    )


def _backtrack(layers: list[BoolGrid], *, end: BoolGrid, kernel: BoolGrid) -> list[tuple[int, int]]:
    """Lattice indices of one way through the reachable layers, start first.

    Every cell of layer ``k + 1`` has a reachable cell of layer ``k`` within one
    move (that is how the layer was made); the nearest one is taken.
    """
    n = kernel.shape[0] // 2
    offsets = [(int(a), int(b)) for a, b in np.argwhere(kernel) - n]
    offsets.sort(key=lambda o: o[0] * o[0] + o[1] * o[1])
    i, j = (int(v) for v in np.argwhere(end)[0])
    path = [(i, j)]
    for layer in reversed(layers[:-1]):
        for di, dj in offsets:
            a, b = i + di, j + dj
            if 0 <= a < layer.shape[0] and 0 <= b < layer.shape[1] and layer[a, b]:
                break
        else:
            raise AssertionError("a reachable cell without a predecessor")
        i, j = a, b
        path.append((i, j))
    return path[::-1]


def _replay_min_clearance_m(
    world: World, positions: list[tuple[float, float]], *, step_s: float
) -> float:
    """The least clearance along a way, every instant of every step (the world's own check)."""
    least = math.inf
    for k in range(len(positions) - 1):
        (x0, y0), (x1, y1) = positions[k], positions[k + 1]
        least = min(
            least,
            world.min_clearance_over_step_m(
                time_s=k * step_s,
                start_m=(x0, y0),
                velocity_mps=((x1 - x0) / step_s, (y1 - y0) / step_s),
            ),
        )
    return least


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default 5)")
    parser.add_argument(
        "--scene", action="append", help="a suite scene (e.g. suite/crowd_8); default all"
    )
    parser.add_argument("--json", type=Path, help="also write the table as JSON here")
    args = parser.parse_args(argv)
    names = args.scene or suite_scenarios()
    results: list[Result] = []
    seeds = range(args.seeds)
    header = (
        f"{'scene':<24} {'line':>6} "
        + " ".join(f"{'seed ' + str(s):>8}" for s in seeds)
        + f" {'clear':>7}"
    )
    print(header)
    print("-" * len(header))
    for name in names:
        scenario = load_scenario(name)
        row = [solve(scenario, seed=s, name=name) for s in seeds]
        results += row
        cells = " ".join(
            f"{r.time_s:>7.1f}s" if r.feasible and r.time_s is not None else f"{'NONE':>8}"
            for r in row
        )
        clear = [r.min_clearance_m for r in row if r.min_clearance_m is not None]
        least = f"{min(clear):>6.3f}m" if clear else f"{'-':>7}"
        line = f"{row[0].straight_line_s:>5.1f}s"
        print(f"{name.removeprefix('suite/'):<24} {line} {cells} {least}", flush=True)
    if args.json is not None:
        args.json.write_text(
            json.dumps(
                [
                    {
                        "scene": r.scene,
                        "seed": r.seed,
                        "feasible": r.feasible,
                        "time_s": r.time_s,
                        "straight_line_s": r.straight_line_s,
                        "min_clearance_m": r.min_clearance_m,
                    }
                    for r in results
                ],
                indent=2,
            )
            + "\n"
        )
    infeasible = [f"{r.scene} seed {r.seed}" for r in results if not r.feasible]
    if infeasible:
        print("no collision-free way: " + ", ".join(infeasible), file=sys.stderr)
        return 1
    print(f"every scene feasible for seeds 0..{args.seeds - 1}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
