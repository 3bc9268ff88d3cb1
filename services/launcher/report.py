"""Outputs of a closed-loop run: trajectory JSON and a picture in the style of figures 5-8."""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: reports are files, never windows

import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle, Patch, Polygon, Rectangle

from services.launcher.closed_loop import RunResult
from shared.scenario import BoxObstacle, PolygonObstacle

__all__ = ["json_ready", "run_title", "strict_json", "trajectory_document", "write_report"]


def json_ready(value: object) -> object:
    """``value`` with every float that is not finite (NaN, +-inf) replaced by None.

    JSON has no NaN or Infinity: ``json.dumps`` writes them as bare tokens that
    strict parsers (JavaScript's, jq's) refuse. A missing number is ``null``.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    return value


def strict_json(value: object, *, indent: int | None = None) -> str:
    """``value`` as strict JSON (:func:`json_ready`): every JSON document the CLI writes."""
    return json.dumps(json_ready(value), indent=indent, allow_nan=False)


def trajectory_document(result: RunResult) -> dict[str, object]:
    """Everything per step, robot and obstacles, as plain JSON values."""
    return {
        "summary": result.summary(),
        "step_s": result.scenario.planner.step_s,
        "steps": [
            {
                "step": s.step,
                "time_s": s.time_s,
                "robot_position_m": list(s.robot_position_m),
                "robot_velocity_mps": list(s.robot_velocity_mps),
                "command_mps": list(s.command_mps),
                "braked": s.braked,
                "num_safe": s.num_safe,
                "num_candidates": s.num_candidates,
                "p_collision": s.p_collision,
                "t_coll_s": s.t_coll_s,
                "planner_ms": round(s.planner_ms, 4),
                "clearance_m": s.clearance_m,
                "collision": s.collision,
                "obstacles": [
                    {
                        "name": o.name,
                        "position_m": list(o.position_m),
                        "velocity_mps": list(o.velocity_mps),
                    }
                    for o in s.obstacles
                ],
            }
            for s in result.steps
        ],
    }


def _draw_scene(ax: Axes, result: RunResult) -> None:
    scenario = result.scenario
    for obstacle in scenario.static_obstacles:
        patch: Patch
        if isinstance(obstacle, BoxObstacle):
            w, h = obstacle.size_m
            cx, cy = obstacle.center_m
            patch = Rectangle(
                (cx - w / 2, cy - h / 2),
                w,
                h,
                angle=math.degrees(obstacle.yaw_rad),
                rotation_point="center",
                color="0.35",
            )
        elif isinstance(obstacle, PolygonObstacle):
            patch = Polygon(obstacle.vertices_m, closed=True, color="0.35")
        ax.add_patch(patch)
    gx, gy = scenario.goal.position_m
    ax.add_patch(Circle((gx, gy), scenario.goal.tolerance_m, fill=False, ls="--", color="green"))
    ax.plot([gx], [gy], marker="*", color="green", ms=12, label="goal")


def run_title(result: RunResult, *, supervisor_brakes: int | None = None) -> str:
    """The picture's title: the run, its outcome, collisions and brakes.

    ``emergency_brakes`` counts the steps whose proposal the planner marked
    braking (no safe velocity); the supervisor's brakes (its own count: faults
    such as stale inputs, a lost service, an e-stop, a planner brake) are shown
    beside them where the run had a supervisor. Not summed: a planner brake is
    also a supervisor brake.
    """
    summary = result.summary()
    brakes = f"{summary['emergency_brakes']} planner brakes"
    if supervisor_brakes is not None:
        brakes += f", {supervisor_brakes} supervisor brakes"
    return (
        f"{summary['scenario']} / {summary['input']} (seed {summary['seed']}): "
        f"{'goal' if summary['reached_goal'] else 'no goal'}, "
        f"{summary['collisions']} collisions, {brakes}"
    )


def write_report(
    result: RunResult, out_dir: Path, *, supervisor_brakes: int | None = None
) -> dict[str, Path]:
    """Write ``trajectory.json`` and ``run.png`` into ``out_dir``; return their paths.

    ``supervisor_brakes``: the supervisor's brakes over the run (``pvonav up``),
    None where there was no supervisor (``pvonav run``).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"trajectory": out_dir / "trajectory.json", "picture": out_dir / "run.png"}
    paths["trajectory"].write_text(strict_json(trajectory_document(result), indent=1))

    fig, ax = plt.subplots(figsize=(7, 7))
    _draw_scene(ax, result)
    # Obstacles' paths, a dot every second, the last position drawn as the obstacle.
    for name, track in result.obstacle_tracks.items():
        run_points = [
            (x, y) for t, x, y in track if t <= (result.steps[-1].time_s if result.steps else 0)
        ]
        if not run_points:
            continue
        xs, ys = zip(*run_points, strict=True)
        ax.plot(xs, ys, color="tab:red", lw=1, alpha=0.7)
        every = max(1, round(1.0 / result.scenario.planner.step_s))
        ax.plot(xs[::every], ys[::every], "o", color="tab:red", ms=3, alpha=0.7)
        ax.annotate(name, (xs[0], ys[0]), fontsize=8, color="tab:red")
    if result.steps:
        points = [s.robot_position_m for s in result.steps]
        speeds = [math.hypot(*s.command_mps) for s in result.steps]
        segments = [[points[i], points[i + 1]] for i in range(len(points) - 1)]
        lines = LineCollection(segments, cmap="viridis", linewidths=3)
        lines.set_array(speeds[:-1])
        ax.add_collection(lines)
        fig.colorbar(lines, ax=ax, label="robot speed (m/s)", shrink=0.8)
        brakes = [s.robot_position_m for s in result.steps if s.braked]
        if brakes:
            bx, by = zip(*brakes, strict=True)
            ax.plot(bx, by, "x", color="black", ms=6, label="planner brake")
        for s in result.steps:
            if s.collision:
                ax.add_patch(
                    Circle(
                        s.robot_position_m, result.scenario.robot.radius_m, color="red", alpha=0.3
                    )
                )
        start = result.steps[0].robot_position_m
        ax.add_patch(Circle(start, result.scenario.robot.radius_m, fill=False, color="tab:blue"))
    xmin, ymin, xmax, ymax = result.scenario.world.bounds_m
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(run_title(result, supervisor_brakes=supervisor_brakes), fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(paths["picture"], dpi=110)
    plt.close(fig)
    return paths
