"""The viewer's options (:class:`ViewerOptions`) and the flags they come from.

The viewer has no TOML file: ``pvonav view`` and ``python -m services.viewer``
(as the launcher starts it) both build its options from the flags below.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from shared.keys import Keys
from shared.zenoh_config import ZenohOptions, zenoh_options_from_args

if TYPE_CHECKING:
    from shared.scenario import Scenario

__all__ = ["ViewerOptions", "add_viewer_arguments", "options_from_args"]


@dataclass(frozen=True, slots=True, kw_only=True)
class ViewerOptions:
    """What the viewer serves.

    Attributes:
        keys: the robot's keys.
        zenoh: how to join the stack.
        credentials: credentials folder; None: a local ``pvonav up``'s, if any
            (:mod:`shared.tool_bus`), looked for at each attempt to join.
        identity: who the viewer joins as.
        port: WebSocket port on 127.0.0.1 (0: any free one; the log says which).
        record_path: MCAP file to write (must not exist), or None.
        scenario: for the collision map's velocity window; None: no map.
        publish_hz: how often the latest of each input is converted and sent.
        collision_map_hz: how often the map is recomputed.
        arrow_stride_cells: one arrow per this many world cells per axis.
        max_trajectory_poses: the oldest poses are dropped past this.
    """

    keys: Keys
    zenoh: ZenohOptions
    credentials: Path | None = None
    identity: str = "viewer"
    port: int = 8765
    record_path: Path | None = None
    scenario: Scenario | None = None
    publish_hz: float = 10.0
    collision_map_hz: float = 2.0
    arrow_stride_cells: int = 2
    max_trajectory_poses: int = 5000

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in [0, 65535], got {self.port}")
        for name in ("publish_hz", "collision_map_hz"):
            value = getattr(self, name)
            if not 0.0 < value <= 100.0:
                raise ValueError(f"--{name.replace('_', '-')} must be in (0, 100], got {value}")
        if self.arrow_stride_cells < 1:
            raise ValueError(f"--arrow-stride-cells must be >= 1, got {self.arrow_stride_cells}")
        if self.max_trajectory_poses < 2:
            raise ValueError(f"max_trajectory_poses must be >= 2, got {self.max_trajectory_poses}")
        if self.record_path is not None and self.record_path.exists():
            raise ValueError(
                f"--record {self.record_path}: the file exists (refusing to overwrite)"
            )


def add_viewer_arguments(parser: argparse.ArgumentParser) -> None:
    """The viewer's own flags (the bus's and the trust's are added beside them)."""
    parser.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1")
    parser.add_argument("--record", type=Path, metavar="OUT.mcap", help="also write an MCAP file")
    parser.add_argument(
        "--scenario",
        help="scenario name or TOML path: its velocity window for the collision map "
        "(without it, no map)",
    )
    parser.add_argument("--publish-hz", type=float, default=10.0, help="view update rate")
    parser.add_argument(
        "--collision-map-hz", type=float, default=2.0, help="collision map recompute rate"
    )
    parser.add_argument(
        "--arrow-stride-cells", type=int, default=2, help="one velocity arrow per N cells per axis"
    )


def options_from_args(args: argparse.Namespace) -> ViewerOptions:
    """The options of parsed flags; a ValueError (a ScenarioError too) for a bad value."""
    scenario = None
    if args.scenario is not None:
        from shared.scenario import load_scenario  # noqa: PLC0415

        scenario = load_scenario(args.scenario)
    return ViewerOptions(
        keys=Keys(prefix=args.prefix, robot=args.robot),
        zenoh=zenoh_options_from_args(args),
        credentials=args.credentials,
        identity=args.identity,
        port=args.port,
        record_path=args.record,
        scenario=scenario,
        publish_hz=args.publish_hz,
        collision_map_hz=args.collision_map_hz,
        arrow_stride_cells=args.arrow_stride_cells,
    )
