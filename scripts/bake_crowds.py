"""Bake the suite's crowd scenes: navground agents crossing a square, written as paths.

Each crowd scene (``crowd_8``, ``crowd_16``, ``crowd_30``) is N discs crossing
an 8 m x 8 m square in many directions. Their motion comes from navground
(``navground`` 0.7 on PyPI, an optional dependency: the suite's TOML files
need nothing beyond the core): every agent starts on a side of the square or
up to 1.5 m behind it (so they do not all enter at once), heads for a random
point on another side and 1 m past it, and avoids the other agents with
ORCA (or HL). The robot is not in that simulation: to it the agents are
non-reacting obstacles. Every 0.2 s the agents' positions are recorded; an
agent that has arrived is disabled (navground then ignores it).

Each recorded trajectory becomes one path obstacle: the space-time polyline
is simplified (Douglas-Peucker on the distance between the recorded and the
interpolated position at the same instant, tolerance 2 cm), each segment
gets its own speed, a stop becomes a pause (``pauses_s``; a stop before the
first move becomes ``start_time_s``), and the path goes on straight out of
the world past its bounds, where the obstacle is removed
(``leave_at_end = true``). The script then reloads every file through
``shared.scenario`` and checks the world's motion against the recording.

Seeded and deterministic: one seed per scene, fixed below; a draw whose
simulation does not bring every agent to its goal within 60 s is discarded
and the next draw of the same generator is taken.

    .venv/bin/pip install 'navground>=0.7,<0.8'
    .venv/bin/python scripts/bake_crowds.py [--out deploy/scenarios/suite] [--behavior ORCA|HL]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import cast

import numpy as np
import numpy.typing as npt

try:  # optional: the `eval` extra; main() says how to install it
    from navground import core, sim

    HAVE_NAVGROUND = True
except ImportError:
    HAVE_NAVGROUND = False

from services.sensor_sim.world import World
from shared.scenario import SCENARIO_DIR, load_scenario, parse_scenario, scenario_to_dict

FloatArray = npt.NDArray[np.float64]

# name -> (agents, seed)
CROWDS: dict[str, tuple[int, int]] = {"crowd_8": (8, 8), "crowd_16": (16, 16), "crowd_30": (30, 30)}

SQUARE_HALF_M = 4.0  # the square crossed: [-4, 4]^2
BOUNDS_HALF_M = 6.5  # the world: [-6.5, 6.5]^2
EXIT_M = 7.0  # where an agent leaves: past the bounds by more than its radius
BEHIND_MAX_M = 1.5  # an agent starts on its side or up to this far behind it (1 m in bounds)
PAST_GOAL_M = 1.0  # navground's goal: the point on the side, this far out
CORNER_MARGIN_M = 0.6  # no start or goal nearer a corner of the square than this
MIN_SEPARATION_M = 0.8  # between two starts, and between two goals
RADIUS_RANGE_M = (0.25, 0.3)
SPEED_RANGE_MPS = (0.8, 1.2)  # each agent's optimal (preferred) speed
MAX_SPEED_MPS = 1.3
SAFETY_MARGIN_M = 0.05
SIM_STEP_S = 0.1
RECORD_EVERY = 2  # steps: 0.2 s, the suite's tau
MAX_TIME_S = 60.0
TOLERANCE_M = 0.02  # simplification
STILL_M = 0.002  # a segment shorter than this (after rounding to 1 mm) is a pause
JITTER_M = 0.2
ROBOT_START_M = (-5.0, -5.0)
ROBOT_GOAL_M = (5.0, 5.0)

# Sides of the square: the inward normal of each, and the axis along it.
_SIDES = (
    ("bottom", np.array([0.0, 1.0])),
    ("right", np.array([-1.0, 0.0])),
    ("top", np.array([0.0, -1.0])),
    ("left", np.array([1.0, 0.0])),
)


@dataclass(frozen=True, slots=True, kw_only=True)
class Agent:
    radius_m: float
    speed_mps: float
    start_m: FloatArray  # [2]
    goal_m: FloatArray  # [2] on the goal side
    exit_normal: FloatArray  # [2] outward normal of the goal side


@dataclass(frozen=True, slots=True, kw_only=True)
class BakedPath:
    """One agent as a scene's path obstacle (a disc), in the scenario's terms."""

    name: str
    radius_m: float
    start_time_s: float
    start_m: tuple[float, float]
    waypoints_m: list[tuple[float, float]]
    speeds_mps: list[float]
    pauses_s: list[float]


@dataclass(frozen=True, slots=True, kw_only=True)
class Track:
    """One agent's recording: ``times_s`` ``[K]``, ``positions_m`` ``[K, 2]``."""

    agent: Agent
    times_s: FloatArray
    positions_m: FloatArray


def _side_point(side: int, u: float) -> tuple[FloatArray, FloatArray]:
    """A point on a side of the square (``u`` along it) and that side's inward normal."""
    inward = _SIDES[side][1]
    along = np.array([-inward[1], inward[0]])
    return -inward * SQUARE_HALF_M + along * u, inward


def draw_agents(n: int, rng: np.random.Generator) -> list[Agent]:
    """``n`` agents with starts and goals on the square's sides, kept apart."""
    lim = SQUARE_HALF_M - CORNER_MARGIN_M
    while True:
        agents: list[Agent] = []
        for _ in range(1000):
            if len(agents) == n:
                return agents
            side = int(rng.integers(4))
            goal_side = (side + int(rng.integers(1, 4))) % 4
            on_side, inward = _side_point(side, float(rng.uniform(-lim, lim)))
            start = on_side - inward * float(rng.uniform(0.0, BEHIND_MAX_M))
            goal, goal_inward = _side_point(goal_side, float(rng.uniform(-lim, lim)))
            if any(
                np.hypot(*(start - a.start_m)) < MIN_SEPARATION_M
                or np.hypot(*(goal - a.goal_m)) < MIN_SEPARATION_M
                for a in agents
            ):
                continue
            agents.append(
                Agent(
                    radius_m=round(float(rng.uniform(*RADIUS_RANGE_M)), 3),
                    speed_mps=round(float(rng.uniform(*SPEED_RANGE_MPS)), 3),
                    start_m=np.round(start, 3),
                    goal_m=np.round(goal, 3),
                    exit_normal=-goal_inward,
                )
            )


def simulate(agents: list[Agent], *, behavior: str) -> list[Track] | None:
    """The agents' trajectories from navground, or ``None`` if some did not arrive."""
    world = sim.World()
    sim_agents = []
    tasks = []
    for a in agents:
        kinematics = core.kinematics.OmnidirectionalKinematics(
            max_speed=MAX_SPEED_MPS, max_angular_speed=10.0
        )
        cls = core.behaviors.ORCABehavior if behavior == "ORCA" else core.behaviors.HLBehavior
        b = cls(kinematics=kinematics, radius=a.radius_m)
        b.optimal_speed = a.speed_mps
        b.safety_margin = SAFETY_MARGIN_M
        b.horizon = 5.0
        target = a.goal_m + a.exit_normal * PAST_GOAL_M
        task = sim.tasks.WaypointsTask(waypoints=[target], loop=False, tolerance=0.1)
        agent = sim.Agent(
            radius=a.radius_m,
            behavior=b,
            kinematics=kinematics,
            task=task,
            control_period=SIM_STEP_S,
        )
        agent.pose = core.Pose2(a.start_m.copy(), 0.0)
        world.add_agent(agent)
        sim_agents.append(agent)
        tasks.append(task)
    times: list[list[float]] = [[0.0] for _ in agents]
    positions: list[list[FloatArray]] = [[a.start_m.astype(np.float64)] for a in agents]
    steps = round(MAX_TIME_S / SIM_STEP_S)
    for step in range(1, steps + 1):
        world.update(SIM_STEP_S)
        if step % RECORD_EVERY:
            continue
        now_s = step * SIM_STEP_S
        for k, agent in enumerate(sim_agents):
            if not agent.enabled:
                continue
            times[k].append(now_s)
            positions[k].append(np.array(agent.position, dtype=np.float64))
            if tasks[k].done():
                agent.enabled = False
        if not any(agent.enabled for agent in sim_agents):
            break
    if any(agent.enabled for agent in sim_agents):
        return None
    tracks = []
    for a, t, p in zip(agents, times, positions, strict=True):
        # Navground's agent stops within its goal's tolerance before the task is
        # done; in the scene it walks on out of the world instead.
        end = len(p)
        while end > 2 and np.hypot(*(p[end - 1] - p[end - 2])) < STILL_M:
            end -= 1
        tracks.append(Track(agent=a, times_s=np.array(t[:end]), positions_m=np.array(p[:end])))
    return tracks


def simplify(times_s: FloatArray, positions_m: FloatArray, *, tolerance_m: float) -> list[int]:
    """Indices kept by Douglas-Peucker on the synchronous distance (same instant)."""
    keep = {0, len(times_s) - 1}
    stack = [(0, len(times_s) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        u = (times_s[i + 1 : j] - times_s[i]) / (times_s[j] - times_s[i])  # [M]
        predicted = positions_m[i] + u[:, None] * (positions_m[j] - positions_m[i])
        error = np.hypot(*(positions_m[i + 1 : j] - predicted).T)
        k = int(np.argmax(error))
        if error[k] > tolerance_m:
            m = i + 1 + k
            keep.add(m)
            stack += [(i, m), (m, j)]
    return sorted(keep)


def to_path(track: Track, *, name: str) -> BakedPath:
    """One agent's recording as a path: start, initial wait, waypoints, speeds, pauses, exit."""
    kept = simplify(track.times_s, track.positions_m, tolerance_m=TOLERANCE_M)
    times = track.times_s[kept].tolist()
    points = [(float(x), float(y)) for x, y in np.round(track.positions_m[kept], 3)]
    start_time_s = 0.0
    waypoints: list[tuple[float, float]] = []
    speeds: list[float] = []
    pauses: list[float] = []
    here, here_t = points[0], times[0]
    for t, p in zip(times[1:], points[1:], strict=True):
        length = math.dist(p, here)
        speed = round(length / (t - here_t), 4)
        if length < STILL_M or speed <= 0.0:
            # A stop: a pause at the waypoint reached, or a wait before the first move.
            if waypoints:
                pauses[-1] += t - here_t
            else:
                start_time_s += t - here_t
        else:
            waypoints.append(p)
            speeds.append(speed)
            pauses.append(0.0)
            here = p
        here_t = t
    # Straight out of the world past its bounds, at the agent's own speed.
    normal = track.agent.exit_normal
    axis = int(np.argmax(np.abs(normal)))
    exit_point = [here[0], here[1]]
    exit_point[axis] = EXIT_M * float(np.sign(normal[axis]))
    waypoints.append((exit_point[0], exit_point[1]))
    speeds.append(track.agent.speed_mps)
    pauses.append(0.0)
    return BakedPath(
        name=name,
        radius_m=track.agent.radius_m,
        start_time_s=round(start_time_s, 3),
        start_m=points[0],
        waypoints_m=waypoints,
        speeds_mps=speeds,
        pauses_s=[round(p, 3) for p in pauses],
    )


def _number(value: float) -> str:
    return repr(round(float(value), 4))


def _points(points: list[tuple[float, float]]) -> str:
    return "[" + ", ".join(f"[{_number(x)}, {_number(y)}]" for x, y in points) + "]"


def _numbers(values: list[float]) -> str:
    return "[" + ", ".join(_number(v) for v in values) + "]"


def _path_toml(path: BakedPath) -> list[str]:
    return [
        "",
        "[[moving_obstacles]]",
        f'name = "{path.name}"',
        'shape = "disc"',
        f"radius_m = {_number(path.radius_m)}",
        f"start_time_s = {_number(path.start_time_s)}",
        f"start_m = [{_number(path.start_m[0])}, {_number(path.start_m[1])}]",
        f"waypoints_m = {_points(path.waypoints_m)}",
        f"speeds_mps = {_numbers(path.speeds_mps)}",
        f"pauses_s = {_numbers(path.pauses_s)}",
        f"start_jitter_m = {_number(JITTER_M)}",
        "leave_at_end = true",
    ]


def _max_steps(start: tuple[float, float], goal: tuple[float, float]) -> int:
    """3 x the straight-line time at 1.5 m/s + 20 s, in steps of 0.2 s."""
    return math.ceil(round((3.0 * math.dist(start, goal) / 1.5 + 20.0) / 0.2, 6))


def render(
    name: str,
    *,
    n: int,
    seed: int,
    behavior: str,
    paths: list[BakedPath],
    tracks: list[Track],
) -> str:
    """The scene's TOML text, header comment included."""
    version = metadata.version("navground")
    # When each is gone: its recording, then straight out at its own speed.
    gone = [
        float(t.times_s[-1])
        + abs(EXIT_M - abs(float(t.positions_m[-1] @ t.agent.exit_normal))) / t.agent.speed_mps
        for t in tracks
    ]
    waiting = sum(1 for p in paths if p.start_time_s > 0.0)
    pausing = sum(1 for p in paths if any(pause > 0.0 for pause in p.pauses_s))
    steps = _max_steps(ROBOT_START_M, ROBOT_GOAL_M)
    line_m = math.dist(ROBOT_START_M, ROBOT_GOAL_M)
    lines = [
        f"# A crowd of {n} discs crossing an 8 m x 8 m square in many directions.",
        "#",
        "# BAKED by scripts/bake_crowds.py: do not edit by hand, run it again",
        f"# (navground {version}, {behavior} behaviour, seed {seed}; tolerance 2 cm).",
        "# Each disc (r = 0.25-0.3 m, preferred speed 0.8-1.2 m/s) starts on a side of",
        "# the square [-4, 4]^2 or up to 1.5 m behind it and crosses to a random point on",
        "# another side, avoiding the other discs (not the robot: to the robot they do",
        "# not react); its recorded motion is a path with a speed per segment, stops",
        "# as pauses, and a last waypoint straight out past the world's bounds, where",
        "# it is removed (leave_at_end). The robot crosses the square's diagonal from",
        "# (-5, -5) to (5, 5), corners that no disc's path comes near. Tests moving",
        "# among many obstacles at once, from every direction.",
        f"# Timing: {n - waiting} of the discs are under way at t = 0, {waiting} wait first;"
        f" {pausing} stop on the way;",
        f"# the last is gone at t = {max(gone):.1f} s (the first at {min(gone):.1f} s);",
        f"# the straight line is {line_m:.1f} m ({line_m / 1.5:.1f} s at 1.5 m/s);"
        f" max_steps = {steps} ({steps * 0.2:.0f} s).",
        "#",
        "# Suite settings as every scene of deploy/scenarios/suite/ (see the header of",
        "# head_on_corridor.toml): shipped grid, tau = 0.2 s, robot r = 0.25 m, 1.5 m/s",
        "# per axis and in norm, 2.5 m/s^2, T_pred = 5, p_safe = 0.1, laser 4 m x 360.",
        "",
        "schema_version = 1",
        f'name = "{name}"',
        f'description = "{n} discs cross a square in many directions; the robot crosses its'
        ' diagonal"',
        'input = "perfect"                 # perfect | gaussian | sensor; the CLI may override',
        "seed = 0",
        f"max_steps = {steps}",
        "",
        "[world]",
        f"bounds_m = [{-BOUNDS_HALF_M}, {-BOUNDS_HALF_M}, {BOUNDS_HALF_M}, {BOUNDS_HALF_M}]",
    ]
    for path in paths:
        lines += _path_toml(path)
    lines += [
        "",
        "[robot]",
        "radius_m = 0.25",
        f"start_m = [{ROBOT_START_M[0]}, {ROBOT_START_M[1]}]",
        "start_velocity_mps = [0.0, 0.0]",
        "velocity_min_mps = [-1.5, -1.5]   # 3 cells/step per axis",
        "velocity_max_mps = [1.5, 1.5]",
        "speed_max_mps = 1.5               # and 3 cells/step in norm",
        "accel_max_mps2 = [2.5, 2.5]       # 1 cell/step^2 per axis",
        "",
        "[goal]",
        f"position_m = [{ROBOT_GOAL_M[0]}, {ROBOT_GOAL_M[1]}]",
        "tolerance_m = 0.3",
        "",
        "[sensor]",
        "range_m = 4.0",
        "fov_rad = 6.283185307179586       # full circle",
        "beams = 360",
        "range_noise_std_m = 0.01",
        "",
        "[grid]",
        "size_cells = [128, 128]",
        "cell_size_m = 0.1",
        "max_velocity_cells_per_step = 4",
        "",
        "[planner]",
        "step_s = 0.2                      # tau",
        "horizon_steps = 5                 # T_pred",
        "p_safe = 0.1",
        "footprint_margin_m = 0.05",
        "",
        "[inputs]",
        "gaussian_sigma_cells_per_step = 1.5",
    ]
    return "\n".join(lines) + "\n"


def check(path: Path, tracks: list[Track]) -> float:
    """The largest gap between the world's motion (no jitter) and the recording."""
    scenario = load_scenario(path)
    data = scenario_to_dict(scenario)
    for mover in cast(list[dict[str, object]], data["moving_obstacles"]):
        mover["start_jitter_m"] = 0.0
    world = World(parse_scenario(data, source=str(path)), seed=0)
    worst = 0.0
    for k, track in enumerate(tracks):
        name = scenario.moving_obstacles[k].name
        for t, p in zip(track.times_s.tolist(), track.positions_m, strict=True):
            states = {s.name: s for s in world.obstacle_states(time_s=t)}
            if name in states:
                worst = max(worst, float(np.hypot(*(states[name].position_m - p))))
    return worst


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=SCENARIO_DIR / "suite")
    parser.add_argument("--behavior", choices=("ORCA", "HL"), default="ORCA")
    args = parser.parse_args(argv)
    if not HAVE_NAVGROUND:
        print(
            "bake_crowds: navground is not installed: .venv/bin/pip install 'navground>=0.7,<0.8'",
            file=sys.stderr,
        )
        return 2
    for name, (n, seed) in CROWDS.items():
        rng = np.random.default_rng(seed)
        draws = 0
        tracks = None
        while tracks is None:
            if draws == 100:
                print(
                    f"bake_crowds: {name}: no draw of 100 brought every agent home", file=sys.stderr
                )
                return 1
            tracks = simulate(draw_agents(n, rng), behavior=args.behavior)
            draws += 1
        paths = [to_path(t, name=f"agent_{k:02d}") for k, t in enumerate(tracks)]
        path = args.out / f"{name}.toml"
        path.write_text(
            render(name, n=n, seed=seed, behavior=args.behavior, paths=paths, tracks=tracks)
        )
        waypoints = sum(len(p.waypoints_m) for p in paths)
        print(
            f"{path}: {n} agents (draw {draws - 1}), {waypoints} waypoints, "
            f"largest gap to the recording {check(path, tracks) * 100:.1f} cm"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
