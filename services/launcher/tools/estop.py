"""``pvonav estop`` / ``pvonav release``: publish :class:`~shared.messages.EStop` on the e-stop
key every 0.2 s until the supervisor's state shows it took effect (``estop`` after engaging,
anything else after releasing), or ``--timeout-s`` passes (exit 1).

Anyone may engage the e-stop; the supervisor releases it only on a message signed with the
stack's command key (``--command-key-file``, else the credentials' ``command.key``).
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from shared.auth import CommandSigner, load_key, new_nonce
from shared.bus import Bus, Sample
from shared.clock import NS_PER_S, Clock, SystemClock
from shared.exit_codes import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from shared.keys import Keys
from shared.messages import CodecError, EStop, SupervisorState, decode, encode
from shared.tool_cli import (
    ToolCommand,
    ToolError,
    add_connection_arguments,
    add_robot_arguments,
    interruptible,
    join,
    keys_from_args,
    positive_float,
    session_from_args,
    tool_command,
)
from shared.trust import Credentials

__all__ = ["ESTOP_REPEAT_S", "EStopOutcome", "add_parsers", "estop_command", "send_estop"]

logger = logging.getLogger(__name__)

ESTOP_REPEAT_S = 0.2


@dataclass(frozen=True, slots=True, kw_only=True)
class EStopOutcome:
    """How an e-stop (or release) went.

    Attributes:
        engaged: what was asked.
        confirmed: the supervisor's state showed it took effect.
        state: the last supervisor state heard after the first message (None if none).
        reason: that state's reason.
        sent: EStop messages published.
        elapsed_s: from the first message to the confirmation (or the timeout).
    """

    engaged: bool
    confirmed: bool
    state: str | None
    reason: str
    sent: int
    elapsed_s: float


def _took_effect(state: SupervisorState, *, engaged: bool) -> bool:
    return (state.state == "estop") == engaged


def send_estop(
    bus: Bus,
    keys: Keys,
    *,
    engaged: bool,
    source: str,
    timeout_s: float,
    repeat_s: float = ESTOP_REPEAT_S,
    clock: Clock | None = None,
    stop: threading.Event | None = None,
    signer: CommandSigner | None = None,
) -> EStopOutcome:
    """Publish ``EStop(engaged)`` every ``repeat_s`` until the supervisor's state confirms
    it, ``timeout_s`` passes, or ``stop`` is set.

    With ``signer`` each message is signed with the command key: anyone may engage
    the e-stop, but the supervisor releases it only on a signed message.
    """
    clock = clock or SystemClock()
    stop = stop or threading.Event()
    cond = threading.Condition()
    listening = False
    latest: SupervisorState | None = None

    def on_state(sample: Sample) -> None:
        nonlocal latest
        try:
            state = decode(SupervisorState, sample.payload)
        except CodecError as error:
            logger.warning("refused a supervisor state: %s", error)
            return
        with cond:
            if listening:  # a state from before the first e-stop message proves nothing
                latest = state
                cond.notify_all()

    def confirmed() -> bool:
        return latest is not None and _took_effect(latest, engaged=engaged)

    sent = 0
    with (
        bus.subscribe(keys.supervisor_state, on_state),
        bus.publisher(keys.estop, block_when_congested=True, urgent=True) as publisher,
    ):
        start_ns = clock.now_ns()
        deadline_ns = start_ns + round(timeout_s * NS_PER_S)
        repeat_ns = round(repeat_s * NS_PER_S)
        while True:
            with cond:
                listening = True
            message = EStop(
                seq=sent,
                stamp_ns=clock.wall_ns(),
                engaged=engaged,
                source=source,
                nonce=new_nonce(),  # each message new: a release counts once
            )
            payload = encode(message)
            publisher.put(signer.sign(payload) if signer is not None else payload)
            sent += 1
            next_ns = min(clock.now_ns() + repeat_ns, deadline_ns)
            with cond:
                while not confirmed() and not stop.is_set():
                    remaining_s = (next_ns - clock.now_ns()) / NS_PER_S
                    if remaining_s <= 0:
                        break
                    cond.wait(min(remaining_s, 0.05))
                done = confirmed()
                last = latest
            if done or stop.is_set() or clock.now_ns() >= deadline_ns:
                break
    return EStopOutcome(
        engaged=engaged,
        confirmed=done,
        state=None if last is None else last.state,
        reason="" if last is None else last.reason,
        sent=sent,
        elapsed_s=(clock.now_ns() - start_ns) / NS_PER_S,
    )


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``estop`` and ``release``."""
    for name, engaged in (("estop", True), ("release", False)):
        effect = "state estop" if engaged else "any state but estop"
        note = (
            ""
            if engaged
            else " Releasing does not resume motion by itself: the supervisor brakes, then "
            "waits for fresh valid proposals."
        )
        p = sub.add_parser(
            name,
            help="engage the e-stop" if engaged else "release the e-stop",
            description=f"Publish EStop(engaged={engaged}) every {ESTOP_REPEAT_S:g} s until "
            f"the supervisor's state shows it took effect ({effect}) or --timeout-s passes; "
            f"exit 1 if it was not confirmed.{note}",
        )
        add_connection_arguments(p)
        add_robot_arguments(p)
        p.add_argument(
            "--source",
            help="who asks, for the supervisor's log (default pvonav-cli@<host>:<pid>)",
        )
        p.add_argument(
            "--command-key-file",
            type=Path,
            help="the stack's command key: the supervisor releases the e-stop only on a "
            "message signed with it (default: command.key of the credentials found, which a "
            "local pvonav up's are)" + ("" if not engaged else "; not needed to engage"),
        )
        p.add_argument(
            "--timeout-s",
            type=positive_float,
            default=5.0,
            help="give up without confirmation after this long (default 5)",
        )


def _release_signer(
    args: argparse.Namespace, *, found: Credentials | None, engaged: bool
) -> CommandSigner | None:
    """The command key that signs an e-stop message: ``--command-key-file``, else the one in
    the credentials the session found; an engage needs none, a release does."""
    path = args.command_key_file
    if path is None and found is not None and found.command_key_file.is_file():
        path = found.command_key_file
    if path is None:
        if engaged:
            return None
        raise ToolError(
            "no command key to sign the release with: give --command-key-file FILE or "
            "--credentials DIR (a local pvonav up's are found by themselves)",
            exit_code=EXIT_BAD_INPUT,
        )
    try:
        return CommandSigner(load_key(path))
    except ValueError as error:
        raise ToolError(str(error), exit_code=EXIT_BAD_INPUT) from None


def estop_command(*, engaged: bool) -> ToolCommand:
    """``pvonav estop`` (``engaged``) or ``pvonav release``."""

    @tool_command
    def command(args: argparse.Namespace) -> int:
        keys = keys_from_args(args)
        source = args.source or f"pvonav-cli@{socket.gethostname()}:{os.getpid()}"
        session = session_from_args(args, keys=keys, identity="operator")
        with join(session, keys=keys) as bus, interruptible() as stop:
            outcome = send_estop(
                bus,
                keys,
                engaged=engaged,
                source=source[:256],
                timeout_s=args.timeout_s,
                stop=stop,
                signer=_release_signer(args, found=session.credentials, engaged=engaged),
            )
        what = "e-stop engaged" if engaged else "e-stop released"
        if outcome.confirmed:
            print(
                f"{what}: supervisor state {outcome.state} ({outcome.reason}) after "
                f"{outcome.elapsed_s:.2f} s, {outcome.sent} message(s) sent",
                flush=True,
            )
            return EXIT_OK
        heard = (
            f"last state heard: {outcome.state} ({outcome.reason})"
            if outcome.state is not None
            else "no supervisor state heard: is the supervisor running, with this "
            "--prefix and --robot?"
        )
        print(
            f"pvonav: {what} NOT confirmed after {outcome.elapsed_s:.1f} s "
            f"({outcome.sent} message(s) sent); {heard}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_FAILED

    return command
