"""``pvonav goal X Y``: publish a :class:`~shared.messages.Goal` every 0.2 s until the planner's
``nav/status`` follows it, or ``--wait-s`` passes (exit 1); ``--no-wait`` publishes it once.

``--frame`` odom or map (the same frame: pvonav has no localisation), ``--yaw``. The goal's
``seq`` is the wall clock in nanoseconds when the command starts: the planner follows the
goal with the highest ``seq``, so a later command wins (across hosts, as far as their
clocks agree), and the repeats of one command are one goal.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import socket
import sys
import threading
from dataclasses import dataclass

from services.launcher.tools.show import format_nav_status
from shared.bus import Bus, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.exit_codes import EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.messages import GOAL_FRAMES, CodecError, Goal, NavStatus, decode, encode
from shared.tool_cli import (
    add_connection_arguments,
    add_robot_arguments,
    finite_float,
    interruptible,
    keys_from_args,
    open_bus,
    positive_float,
    tool_command,
)

__all__ = ["GOAL_REPEAT_S", "GoalOutcome", "add_parser", "cmd", "send_goal", "yaw_rad"]

logger = logging.getLogger(__name__)

GOAL_REPEAT_S = 0.2


@dataclass(frozen=True, slots=True, kw_only=True)
class GoalOutcome:
    """How sending a goal went.

    Attributes:
        goal: what was sent.
        confirmed: the planner's status follows it (its ``goal_seq`` and ``goal_m``).
        status: that status when confirmed; else the last heard (None if none).
        sent: Goal messages published (repeats of one goal, same ``seq``).
        elapsed_s: from the first message to the confirmation (or the end of the wait).
    """

    goal: Goal
    confirmed: bool
    status: NavStatus | None
    sent: int
    elapsed_s: float

    @property
    def superseded(self) -> bool:
        """The planner follows a newer goal (a higher ``seq``) than this one."""
        return self.status is not None and self.status.goal_seq > self.goal.seq


def _follows(status: NavStatus, goal: Goal) -> bool:
    return status.goal_seq == goal.seq and status.goal_m == goal.position_m


def send_goal(
    bus: Bus,
    keys: Keys,
    *,
    goal: Goal,
    wait_s: float | None,
    repeat_s: float = GOAL_REPEAT_S,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
) -> GoalOutcome:
    """Publish ``goal`` every ``repeat_s`` until the planner's status follows it, a newer
    goal supersedes it, ``wait_s`` passes or ``stop`` is set; ``wait_s`` None: publish it
    once and return unconfirmed.
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    cond = threading.Condition()
    latest: NavStatus | None = None

    def on_status(sample: Sample) -> None:
        nonlocal latest
        try:
            status = decode(NavStatus, sample.payload)
        except CodecError as error:
            logger.warning("refused a nav status: %s", error)
            return
        with cond:
            latest = status
            cond.notify_all()

    def settled() -> bool:
        return latest is not None and (_follows(latest, goal) or latest.goal_seq > goal.seq)

    payload = encode(goal)
    sent = 0
    with (
        bus.subscribe(keys.nav_status, on_status),
        bus.publisher(keys.goal, block_when_congested=True) as publisher,
    ):
        start_ns = clock.now_ns()
        deadline_ns = start_ns + round((wait_s or 0.0) * NS_PER_S)
        repeat_ns = round(repeat_s * NS_PER_S)
        while True:
            publisher.put(payload)
            sent += 1
            if wait_s is None:
                break
            next_ns = min(clock.now_ns() + repeat_ns, deadline_ns)
            with cond:
                while not settled() and not stop.is_set():
                    remaining_s = (next_ns - clock.now_ns()) / NS_PER_S
                    if remaining_s <= 0:
                        break
                    cond.wait(min(remaining_s, 0.05))
                done = settled()
            if done or stop.is_set() or clock.now_ns() >= deadline_ns:
                break
    with cond:
        last = latest
    return GoalOutcome(
        goal=goal,
        confirmed=last is not None and _follows(last, goal),
        status=last,
        sent=sent,
        elapsed_s=(clock.now_ns() - start_ns) / NS_PER_S,
    )


def yaw_rad(text: str) -> float:
    value = finite_float(text)
    if not -math.pi <= value <= math.pi:
        raise argparse.ArgumentTypeError(f"{text} must be in [-pi, pi] rad")
    return value


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "goal",
        help="send the robot to a point",
        description="Publish a Goal at (X, Y) m on nav/goal every "
        f"{GOAL_REPEAT_S:g} s until the planner's nav/status follows it or --wait-s passes; "
        "print that status; exit 1 if it was not confirmed. Its seq is the wall clock in ns, "
        "so a later command wins. The map and odom frames are the same frame: pvonav has no "
        "localisation.",
    )
    p.add_argument("x_m", metavar="X", type=finite_float, help="goal x in metres")
    p.add_argument("y_m", metavar="Y", type=finite_float, help="goal y in metres")
    p.add_argument(
        "--yaw",
        dest="yaw_rad",
        metavar="RAD",
        type=yaw_rad,
        help="heading wanted at the goal, in [-pi, pi] rad (default: any; logged by the "
        "planner, which does not turn to it)",
    )
    p.add_argument(
        "--frame",
        choices=GOAL_FRAMES,
        default="odom",
        help="frame of X and Y (default odom; map is the same frame)",
    )
    add_connection_arguments(p)
    add_robot_arguments(p)
    p.add_argument(
        "--source",
        help="who asks, for the planner's log (default pvonav-cli@<host>:<pid>)",
    )
    wait = p.add_mutually_exclusive_group()
    wait.add_argument(
        "--wait-s",
        type=positive_float,
        default=3.0,
        help="give up without confirmation after this long (default 3)",
    )
    wait.add_argument(
        "--no-wait",
        action="store_true",
        help="publish the goal once and return without waiting for the planner",
    )


@tool_command
def cmd(args: argparse.Namespace) -> int:
    keys = keys_from_args(args)
    source = args.source or f"pvonav-cli@{socket.gethostname()}:{os.getpid()}"
    clock = SystemClock()
    now_ns = clock.wall_ns()
    goal = Goal(
        seq=now_ns,  # a later command's is higher: the planner follows the newest
        stamp_ns=now_ns,
        frame_id=args.frame,
        position_m=(args.x_m, args.y_m),
        yaw_rad=args.yaw_rad,
        source=source[:256],
    )
    wait_s = None if args.no_wait else args.wait_s
    with open_bus(args, keys=keys, identity="operator") as bus, interruptible() as stop:
        outcome = send_goal(bus, keys, goal=goal, wait_s=wait_s, clock=clock, stop=stop)
    where = f"goal ({args.x_m:g}, {args.y_m:g}) m in {args.frame} (seq {goal.seq})"
    if wait_s is None:
        print(f"{where} sent, not waiting for the planner", flush=True)
        return EXIT_OK
    if outcome.confirmed:
        assert outcome.status is not None
        print(
            f"{where} followed after {outcome.elapsed_s:.2f} s, {outcome.sent} message(s) "
            f"sent: {format_nav_status(outcome.status)}",
            flush=True,
        )
        return EXIT_OK
    status = outcome.status
    if outcome.superseded:
        assert status is not None
        heard = f"the planner follows a newer goal: {format_nav_status(status)}"
    elif status is not None:
        heard = f"last nav status heard: {format_nav_status(status)}"
    else:
        heard = "no nav status heard: is the planner running, with this --prefix and --robot?"
    print(
        f"pvonav: {where} NOT confirmed after {outcome.elapsed_s:.1f} s "
        f"({outcome.sent} message(s) sent); {heard}",
        file=sys.stderr,
        flush=True,
    )
    return EXIT_FAILED
