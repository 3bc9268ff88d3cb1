"""The planner as a service: the dynamic grid and goals in, a velocity proposal and the
navigation status out.

Grids are read keep-the-latest: the planner always answers the newest grid.
The grid carries the odometry it was built with (pose and velocity), which
is the robot state the plan must start from. A grid that does not decode, is
stale, or whose ``seq`` does not increase is refused and counted.

Goals (``nav/goal``): the planner starts on the scenario's goal and follows
the newest :class:`~shared.messages.Goal` from then on, at once (the route is
planned at the next grid). Newest is by ``seq``: ``pvonav goal`` and the ROS 2
bridge number their goals by the wall clock, so a later command wins. A goal
with the ``seq`` of the one followed is a repeat (``pvonav goal`` repeats
until the status confirms it) and changes nothing; one with a lower ``seq``
is refused and counted, as is one that does not decode. ``"map"`` and
``"odom"`` goals are followed alike: pvonav has no localisation, the map is
given in the odometry frame. A goal's ``yaw_rad`` is logged, not steered to:
``arrived`` is about the position only.

The navigation status (``nav/status``, :class:`~shared.messages.NavStatus`)
goes out on every change of state or goal and at least every
:data:`~services.pvo_planner.navigation.NAV_STATUS_PERIOD_S`; the states, the
status and the goal rule are :mod:`services.pvo_planner.navigation`'s.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from services.pvo_planner.config import PlannerConfig
from services.pvo_planner.navigation import (
    SCENARIO_GOAL_SEQ,
    NavReporter,
    nav_state,
    newer_goal,
)
from services.pvo_planner.planner import Planner, applied_diagnostics, planner_device
from shared.bus import Sample, Subscriber
from shared.clock import NS_PER_S, Clock
from shared.config import load_config_file
from shared.envelope import Origin
from shared.grid import DynamicGrid
from shared.map_server import load_map_server
from shared.messages import (
    CodecError,
    Goal,
    GridMsg,
    NavStatus,
    Proposal,
    RouteMsg,
    decode,
    encode,
)
from shared.ordering import SeqBaseline
from shared.scenario import ROBOT_KINDS, Scenario, load_scenario, with_overrides
from shared.service import ServiceContext, common_parser, run_service
from shared.static_map import StaticMap

__all__ = ["main", "plan"]

logger = logging.getLogger(__name__)

SERVICE = "pvo_planner"

ROUTE_PERIOD_S = 1.0
"""The route is published on every change and at least this often."""

_GOAL_QUEUE = 16

_NOT_SENT = object()


def _remaining_m(planner: Planner, robot_position_m: tuple[float, float] | None) -> float:
    """Along the route (the planner's progress), else the straight line; +inf unknown."""
    remaining = planner.progress.remaining_m
    if math.isfinite(remaining):
        return float(remaining)
    if robot_position_m is None:
        return math.inf
    goal = planner.goal_m
    return math.hypot(robot_position_m[0] - goal[0], robot_position_m[1] - goal[1])


def _drain(inbox: Subscriber) -> Iterator[Sample]:
    while (sample := inbox.recv(0.0)) is not None:
        yield sample


def propose(
    planner: Planner, message: GridMsg, *, seq: int, clock: Clock, time_s: float | None = None
) -> Proposal:
    """The proposal answering one grid message, stamped when it is ready.

    ``time_s``: the time of the stall timer; None for the grid's stamp (realtime)."""
    started = time.perf_counter()
    grid = message.to_grid()
    decision = planner.decide_at(
        grid,
        robot_position_m=message.robot_position_m,
        robot_yaw_rad=message.robot_yaw_rad,
        velocity_mps=message.robot_velocity_mps,
        angular_radps=message.robot_angular_radps,
        # The stall timer runs on the grids' stamps (when each grid was ready), or on
        # simulated time in lockstep.
        time_s=message.stamp_ns / NS_PER_S if time_s is None else time_s,
    )
    compute_ms = (time.perf_counter() - started) * 1e3
    p_collision, t_coll_s = applied_diagnostics(decision, step_s=planner.geometry.step_s)
    command = planner.command(decision)
    return Proposal(
        seq=seq,
        stamp_ns=clock.wall_ns(),
        velocity_mps=command.linear_mps,
        frame_id=command.frame_id,
        angular_radps=command.angular_radps,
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
    started = time.perf_counter()
    planner.decide_at(
        unknown,
        robot_position_m=scenario.robot.start_m,
        robot_yaw_rad=scenario.robot.start_yaw_rad,
        velocity_mps=scenario.robot.start_velocity_mps,
        angular_radps=0.0,
    )
    logger.info("warmed up in %.0f ms", (time.perf_counter() - started) * 1e3)


def _describe(goal: Goal) -> str:
    x, y = goal.position_m
    frame = goal.frame_id if goal.frame_id == "odom" else f"{goal.frame_id} (= odom)"
    heading = "any heading" if goal.yaw_rad is None else f"yaw {goal.yaw_rad:.2f} rad"
    return f"({x:.2f}, {y:.2f}) m in {frame}, {heading}, from {goal.source!r}, seq {goal.seq}"


def _check_grid(
    message: GridMsg,
    *,
    order: SeqBaseline,
    origin: Origin | None,
    age_ns: int,
    max_age_ns: int,
    planner: Planner,
) -> None:
    """Raises :class:`CodecError` for a grid the planner must not plan on."""
    order.check(message.seq, origin)
    if age_ns > max_age_ns:
        raise CodecError(f"GridMsg.stamp_ns: {age_ns / 1e6:.0f} ms old, stale grid")
    if message.geometry != planner.geometry:
        raise CodecError(
            f"GridMsg.geometry: {message.geometry} is not the planner's {planner.geometry}"
        )


def plan(
    ctx: ServiceContext,
    *,
    scenario: Scenario,
    config: PlannerConfig,
    static_map: StaticMap | None = None,
    lockstep: bool = False,
) -> None:
    """The planner's loop (see the module doc). ``lockstep``: simulated time, the
    grid's step (``scan_seq x step_s``), for the stall timer, and no wall-clock age
    check (the world waits for each step, so a slow step is not a stale grid)."""
    planner = Planner(scenario, static_map=static_map, device=config.device)
    reporter = NavReporter(clock=ctx.clock)
    grid_order = SeqBaseline("GridMsg.seq")
    seq = 0
    route_seq = 0
    published_route: object = _NOT_SENT
    route_sent_ns = 0
    max_age_ns = round(config.max_grid_age_s * NS_PER_S)
    goal_seq = SCENARIO_GOAL_SEQ
    # Where the robot was at the last decision, when that grid came (monotonic), and
    # whether a decision has been made for the goal followed now.
    position_m: tuple[float, float] | None = None
    grid_ns: int | None = None
    decided_for_goal = False
    with (
        ctx.bus.subscriber(ctx.keys.grid, latest_only=True) as grids,
        ctx.bus.subscriber(ctx.keys.goal, capacity=_GOAL_QUEUE) as goals,
        # In lockstep the world waits for each proposal: never lose one to congestion.
        ctx.bus.publisher(ctx.keys.proposal, block_when_congested=lockstep) as proposals,
        ctx.bus.publisher(ctx.keys.route) as routes,
        ctx.bus.publisher(ctx.keys.nav_status) as statuses,
        torch.inference_mode(),
    ):
        _warm_up(planner, scenario)
        # The warm-up decided at time 0 on no real grid: forget its route and progress,
        # or the first grid (stamped in wall time) finds the stall timer long run out.
        planner.set_goal(planner.goal_m)
        ctx.ready()
        while not ctx.stop.is_set():
            sample = grids.recv(timeout_s=0.1)
            # Goals after the wait, so that one sent before a grid is planned on at once.
            for goal_sample in _drain(goals):
                try:
                    goal = newer_goal(goal_sample.payload, followed_seq=goal_seq)
                except CodecError as error:
                    ctx.counters.reject(goal_sample.key, error)
                    continue
                ctx.counters.count_in()
                if goal is not None:
                    goal_seq = goal.seq
                    planner.set_goal(goal.position_m)
                    decided_for_goal = False
                    logger.info("new goal %s", _describe(goal))
            message = None
            if sample is not None:
                try:
                    message = decode(GridMsg, sample.payload)
                    _check_grid(
                        message,
                        order=grid_order,
                        origin=sample.origin,
                        age_ns=0 if lockstep else ctx.clock.wall_ns() - message.stamp_ns,
                        max_age_ns=max_age_ns,
                        planner=planner,
                    )
                except CodecError as error:
                    ctx.counters.reject(sample.key, error)
                    message = None
            if message is not None:
                ctx.counters.count_in()
                assert sample is not None
                grid_order.accept(message.seq, sample.origin)
                proposal = propose(
                    planner,
                    message,
                    seq=seq,
                    clock=ctx.clock,
                    time_s=message.scan_seq * scenario.planner.step_s if lockstep else None,
                )
                ctx.publish(proposals, encode(proposal))
                seq += 1
                position_m = message.robot_position_m
                grid_ns = ctx.clock.now_ns()
                decided_for_goal = True
                # On every change (an empty route when there is none), and again every
                # ROUTE_PERIOD_S for those who join later.
                now_ns = ctx.clock.wall_ns()
                due = now_ns - route_sent_ns >= ROUTE_PERIOD_S * NS_PER_S
                if planner.rule == "pvonav" and (planner.route is not published_route or due):
                    published_route = planner.route
                    route_sent_ns = now_ns
                    route = route_message(planner, seq=route_seq, clock=ctx.clock)
                    ctx.publish(routes, encode(route))
                    route_seq += 1
            fresh = grid_ns is not None and ctx.clock.now_ns() - grid_ns <= max_age_ns
            if fresh and not decided_for_goal:
                continue  # a new goal while grids come: its status after the next decision
            status = _report(
                reporter,
                planner,
                robot_position_m=position_m if fresh else None,
                tolerance_m=scenario.goal.tolerance_m,
                goal_seq=goal_seq,
            )
            if status is not None:
                ctx.publish(statuses, encode(status))


def _report(
    reporter: NavReporter,
    planner: Planner,
    *,
    robot_position_m: tuple[float, float] | None,
    tolerance_m: float,
    goal_seq: int,
) -> NavStatus | None:
    """The status after a decision (or without a fresh grid), when it is due."""
    previous = reporter.latest
    same_goal = previous if previous is not None and previous.goal_seq == goal_seq else None
    state, reason = nav_state(
        robot_position_m=robot_position_m,
        goal_m=planner.goal_m,
        tolerance_m=tolerance_m,
        route_found=planner.rule != "pvonav" or planner.route is not None,
        stalled=planner.progress.stalled,
        was_arrived=same_goal is not None and same_goal.state == "arrived",
    )
    status = reporter.update(
        state=state,
        reason=reason,
        goal_m=planner.goal_m,
        goal_seq=goal_seq,
        remaining_m=_remaining_m(planner, robot_position_m),
    )
    if status is not None and (same_goal is None or same_goal.state != state):
        logger.info("navigation %s: %s", state, reason)
    return status


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.add_argument(
        "--scenario",
        default="crossroad",
        help="scenario (name or TOML path) giving the robot's limits, goal, T_pred, P_safe",
    )
    parser.add_argument(
        "--robot-kind",
        choices=ROBOT_KINDS,
        help="make the scenario's holonomic robot differential-drive (diff_drive)",
    )
    parser.add_argument(
        "--device",
        help="override the PVO's torch device (cpu, cuda, cuda:N; cuda for a holonomic "
        "robot only); one this machine lacks is refused at start",
    )
    parser.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="lockstep: the grids' steps are the time (stall timer, no wall-clock age "
        "check: the world waits for each step), as in pvonav run (default realtime)",
    )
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
        scenario = with_overrides(load_scenario(args.scenario), robot_kind=args.robot_kind)
        # A device this machine lacks is refused here (exit 2), not by a traceback once
        # the planner first touches it.
        given = "--device" if args.device is not None else f"{args.config or 'defaults'}: device"
        planner_device(scenario, config.device, option=given)
        return scenario, config, static_map

    def body(ctx: ServiceContext, prepared: Prepared) -> None:
        scenario, config, static_map = prepared
        plan(
            ctx,
            scenario=scenario,
            config=config,
            static_map=static_map,
            lockstep=ctx.args.clock == "lockstep",
        )

    return run_service(
        SERVICE, parser=parser, argv=argv, prepare=prepare, body=body, uses_torch=True
    )
