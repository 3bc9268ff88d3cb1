"""The planner as a service: the dynamic grid in, a velocity proposal out.

Grids are read keep-the-latest: the planner always answers the newest grid.
The grid carries the odometry it was built with (pose and velocity), which
is the robot state the plan must start from. A grid that does not decode, is
stale, or whose ``seq`` does not increase is refused and counted.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from services.pvo_planner.config import PlannerConfig
from services.pvo_planner.planner import Planner, applied_diagnostics
from shared.clock import NS_PER_S, Clock
from shared.config import load_config_file
from shared.grid import DynamicGrid
from shared.messages import CodecError, GridMsg, Proposal, RouteMsg, decode, encode
from shared.scenario import Scenario, load_scenario
from shared.service import ServiceContext, common_parser, run_service
from shared.static_map import StaticMap, load_map_server

__all__ = ["main", "plan"]

logger = logging.getLogger(__name__)

SERVICE = "pvo_planner"

ROUTE_PERIOD_S = 1.0
"""The route is published on every change and at least this often."""

_NOT_SENT = object()


def propose(planner: Planner, message: GridMsg, *, seq: int, clock: Clock) -> Proposal:
    """The proposal answering one grid message, stamped when it is ready."""
    started = time.perf_counter()
    grid = message.to_grid()
    decision = planner.decide(
        grid,
        robot_position_m=message.robot_position_m,
        current_cells_per_step=planner.to_cells_per_step(message.robot_velocity_mps),
        # The stall timer runs on the grids' stamps (when each grid was ready).
        time_s=message.stamp_ns / NS_PER_S,
    )
    compute_ms = (time.perf_counter() - started) * 1e3
    p_collision, t_coll_s = applied_diagnostics(decision, step_s=planner.geometry.step_s)
    return Proposal(
        seq=seq,
        stamp_ns=clock.wall_ns(),
        velocity_mps=planner.to_mps(decision.velocity_cells_per_step),
        braking=decision.braked,
        t_coll_s=t_coll_s,
        p_collision=p_collision,
        num_safe=decision.num_safe,
        num_candidates=int(decision.candidates.shape[0]),
        compute_ms=compute_ms,
        grid_seq=message.seq,
        scan_seq=message.scan_seq,
        scan_stamp_ns=message.scan_stamp_ns,
        evasive=decision.evasive,
        stalled=planner.progress.stalled,
    )


def route_message(planner: Planner, *, seq: int, clock: Clock) -> RouteMsg:
    """The planner's current route (no points: no route to the goal)."""
    route = planner.route
    points = np.zeros((0, 2)) if route is None else np.asarray(route.points_m, dtype=np.float64)
    return RouteMsg(
        seq=seq,
        stamp_ns=clock.wall_ns(),
        frame_id="odom",
        points_m=points,
        length_m=0.0 if route is None else route.length_m,
        goal_m=planner.goal_m,
    )


def _warm_up(planner: Planner, scenario: Scenario) -> None:
    """Build the PVO's search-region tables for the start velocity's window before the
    first grid comes: a cold first plan takes ~0.1 s (more on a busy machine), enough to
    make the first proposal, or the scan behind it, look stale to the supervisor."""
    geometry = planner.geometry
    x, y = geometry.size_cells
    n = geometry.num_velocity_bins
    unknown = DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=torch.full((x, y), 0.5),
        velocity_pdf=torch.full((n, x, y), 1.0 / n),
        labels=torch.zeros((x, y), dtype=torch.int64),
        num_objects=0,
    )
    start = scenario.robot.start_velocity_mps
    started = time.perf_counter()
    planner.decide(
        unknown,
        robot_position_m=scenario.robot.start_m,
        current_cells_per_step=planner.to_cells_per_step(start),
    )
    logger.info("warmed up in %.0f ms", (time.perf_counter() - started) * 1e3)


def plan(
    ctx: ServiceContext,
    *,
    scenario: Scenario,
    config: PlannerConfig,
    static_map: StaticMap | None = None,
) -> None:
    """The planner's loop (see the module doc)."""
    planner = Planner(scenario, static_map=static_map)
    last_grid_seq: int | None = None
    seq = 0
    route_seq = 0
    published_route: object = _NOT_SENT
    route_sent_ns = 0
    max_age_ns = round(config.max_grid_age_s * NS_PER_S)
    with (
        ctx.bus.subscriber(ctx.keys.grid, latest_only=True) as grids,
        ctx.bus.publisher(ctx.keys.proposal) as proposals,
        ctx.bus.publisher(ctx.keys.route) as routes,
        torch.inference_mode(),
    ):
        _warm_up(planner, scenario)
        ctx.ready()
        while not ctx.stop.is_set():
            sample = grids.recv(timeout_s=0.1)
            if sample is None:
                continue
            try:
                message = decode(GridMsg, sample.payload)
                if last_grid_seq is not None and message.seq <= last_grid_seq:
                    raise CodecError(f"GridMsg.seq: {message.seq} not after {last_grid_seq}")
                age_ns = ctx.clock.wall_ns() - message.stamp_ns
                if age_ns > max_age_ns:
                    raise CodecError(f"GridMsg.stamp_ns: {age_ns / 1e6:.0f} ms old, stale grid")
                if message.geometry != planner.geometry:
                    raise CodecError(
                        f"GridMsg.geometry: {message.geometry} is not the planner's "
                        f"{planner.geometry}"
                    )
            except CodecError as error:
                ctx.counters.reject(sample.key, error)
                continue
            ctx.counters.count_in()
            last_grid_seq = message.seq
            proposal = propose(planner, message, seq=seq, clock=ctx.clock)
            ctx.publish(proposals, encode(proposal))
            seq += 1
            # On every change (an empty route when there is none), and again every
            # ROUTE_PERIOD_S for those who join later.
            now_ns = ctx.clock.wall_ns()
            due = now_ns - route_sent_ns >= ROUTE_PERIOD_S * NS_PER_S
            if planner.rule == "pvonav" and (planner.route is not published_route or due):
                published_route = planner.route
                route_sent_ns = now_ns
                ctx.publish(routes, encode(route_message(planner, seq=route_seq, clock=ctx.clock)))
                route_seq += 1


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument(
        "--scenario",
        default="crossroad",
        help="scenario (name or TOML path) giving the robot's limits, goal, T_pred, P_safe",
    )
    parser.add_argument("--device", help="override the torch device (e.g. cpu, cuda)")
    parser.add_argument(
        "--map",
        type=Path,
        help="a ROS map_server map (YAML + PGM) of the static world for the route "
        "(default: the scenario's static obstacles)",
    )

    Prepared = tuple[Scenario, PlannerConfig, StaticMap | None]

    def prepare(args: argparse.Namespace) -> Prepared:
        config = load_config_file(PlannerConfig, args.config, overrides={"device": args.device})
        static_map = None if args.map is None else load_map_server(args.map)
        return load_scenario(args.scenario), config, static_map

    def body(ctx: ServiceContext, prepared: Prepared) -> None:
        scenario, config, static_map = prepared
        plan(ctx, scenario=scenario, config=config, static_map=static_map)

    return run_service(
        SERVICE, parser=parser, argv=argv, prepare=prepare, body=body, uses_torch=True
    )
