"""What several ``pvonav`` sub-commands share: the scenario's arguments and their reading,
the map, and the run's summary (``run`` and ``up``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.map_server import load_map_server
from shared.scenario import INPUT_MODES, ROBOT_KINDS, Scenario, load_scenario, with_overrides
from shared.static_map import StaticMap

__all__ = ["add_scenario_arguments", "map_from", "print_summary", "scenario_from"]


def add_scenario_arguments(p: argparse.ArgumentParser, *, scenario_required: bool = True) -> None:
    """``--scenario`` and its overrides, the same for ``run`` and ``up`` (where a stack file
    may name the scenario instead)."""
    p.add_argument(
        "--scenario",
        required=scenario_required,
        help="a shipped scenario name (occlusion, crossroad) or a path to a TOML file"
        + ("" if scenario_required else " (default: the stack file's scenario)"),
    )
    p.add_argument(
        "--input",
        choices=INPUT_MODES,
        help="where the grid comes from: the true world (perfect), the truth with Gaussian "
        "velocity uncertainty (gaussian), or the laser range finder through the BOF (sensor); "
        "default: the scenario's",
    )
    p.add_argument("--sensor-range-m", type=float, help="override the laser's range (metres)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument(
        "--robot-kind",
        choices=ROBOT_KINDS,
        help="holonomic or diff_drive: make the scenario's holonomic robot differential-drive "
        "(its top speed, backwards as fast as it moves backwards on both axes, 2 rad/s and "
        "5 rad/s^2 of turn); default: the scenario's",
    )
    p.add_argument(
        "--map",
        type=Path,
        help="a ROS map_server map (YAML + PGM) of the static world, in the odom frame, for "
        "pvonav's route and planner (default: the scenario's static obstacles)",
    )


def map_from(args: argparse.Namespace) -> StaticMap | None:
    """The ``--map`` given, loaded (MapError: refused with every problem, exit 2)."""
    if args.map is None:
        return None
    return load_map_server(args.map)


def scenario_from(args: argparse.Namespace) -> Scenario:
    """``--scenario`` loaded, with the overrides given (ScenarioError: refused, exit 2)."""
    return with_overrides(
        load_scenario(args.scenario),
        input=args.input,
        sensor_range_m=args.sensor_range_m,
        seed=args.seed,
        robot_kind=args.robot_kind,
    )


def print_summary(summary: dict[str, object], *, as_json: bool) -> None:
    """The run's summary: one JSON line (the last of stdout), or one field a line."""
    from services.launcher.report import strict_json

    if as_json:
        print(strict_json(summary))
    else:
        for key, value in summary.items():
            print(f"{key:>18}: {value}")
