"""One process of ``pvonav bench --stack``'s floor chain: an echo, under a service's name.

``python -m services.launcher.bench_echo ROLE [flags]`` runs on the service
skeleton (:func:`shared.service.run_service`) as ``ROLE``'s identity, and
passes the chain on without computing anything (see
:mod:`services.launcher.bench_floor`). It imports no torch and no service:
only the contracts.

Every echo is a 32-byte header (magic, ``seq``, ``stamp_ns``, the
``scan_seq`` it answers) and random bytes up to ``--payload-bytes``.
"""

from __future__ import annotations

import argparse
import logging
import os
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from shared.auth import load_key
from shared.bus import Sample, Subscriber
from shared.clock import Pacer
from shared.codec import CodecError
from shared.command_gate import CommandSealer, CommandVerifier
from shared.service import ServiceContext, common_parser, exit_process, run_service

__all__ = ["FLOOR_ROLES", "echo_payload", "main", "padding_for", "read_echo"]

logger = logging.getLogger(__name__)

FLOOR_ROLES: tuple[str, ...] = ("sensor_sim", "bof_estimator", "pvo_planner", "supervisor")
_HEADER = struct.Struct("<8sqqq")  # magic, seq, stamp_ns, scan_seq
_MAGIC = b"pvofloor"


def echo_payload(*, seq: int, stamp_ns: int, scan_seq: int, padding: bytes) -> bytes:
    """A header and ``padding``: ``32 + len(padding)`` bytes."""
    return _HEADER.pack(_MAGIC, seq, stamp_ns, scan_seq) + padding


def padding_for(size_bytes: int) -> bytes:
    """Random bytes that make an echo ``size_bytes`` long (at least its header)."""
    return os.urandom(max(0, size_bytes - _HEADER.size))


def read_echo(payload: bytes) -> tuple[int, int, int]:
    """``(seq, stamp_ns, scan_seq)`` of an echo.

    Raises:
        CodecError: too short, or not an echo.
    """
    if len(payload) < _HEADER.size:
        raise CodecError(f"echo: {len(payload)} bytes, shorter than its {_HEADER.size}-byte header")
    magic, seq, stamp_ns, scan_seq = _HEADER.unpack_from(payload)
    if magic != _MAGIC:
        raise CodecError(f"echo: magic {magic!r}, expected {_MAGIC!r}")
    return seq, stamp_ns, scan_seq


@dataclass(frozen=True, slots=True, kw_only=True)
class _EchoConfig:
    role: str
    rate_hz: float
    padding: bytes
    command_key: bytes | None


def _source(ctx: ServiceContext, config: _EchoConfig) -> None:
    assert config.command_key is not None
    verifier = CommandVerifier(config.command_key, key_expr=ctx.keys.cmd_vel)

    def on_command(sample: Sample) -> None:
        try:
            read_echo(verifier.open(sample.payload).payload)
        except ValueError as error:  # AuthError and CodecError are ValueErrors
            ctx.counters.reject(sample.key, error)
            return
        ctx.counters.count_in()

    pacer = Pacer(1.0 / config.rate_hz, clock=ctx.clock)
    with (
        ctx.bus.publisher(ctx.keys.scan) as scan_pub,
        ctx.bus.subscribe(ctx.keys.cmd_vel, on_command),
    ):
        ctx.ready()
        seq = 0
        while pacer.wait_next(stop=ctx.stop):
            if pacer.last_overrun is not None:
                ctx.counters.fault("overrun", f"{pacer.last_overrun.late_ns / 1e6:.1f} ms late")
            payload = echo_payload(
                seq=seq, stamp_ns=ctx.clock.wall_ns(), scan_seq=seq, padding=config.padding
            )
            ctx.publish(scan_pub, payload)
            seq += 1


def _relay(ctx: ServiceContext, config: _EchoConfig, *, heard: str, put: str) -> None:
    """Take the latest message on key ``heard``, put an echo naming its scan on key ``put``."""
    with (
        ctx.bus.subscriber(heard, latest_only=True) as inbox,
        ctx.bus.publisher(put) as publisher,
    ):
        ctx.ready()
        _echo(ctx, config, inbox=inbox, send=lambda payload: ctx.publish(publisher, payload))


def _echo(
    ctx: ServiceContext,
    config: _EchoConfig,
    *,
    inbox: Subscriber,
    send: Callable[[bytes], None],
) -> None:
    """Until stopped: each message taken from ``inbox`` answered by an echo naming its scan."""
    seq = 0
    while not ctx.stop.is_set():
        sample = inbox.recv(timeout_s=0.1)
        if sample is None:
            continue
        try:
            _, _, scan_seq = read_echo(sample.payload)
        except CodecError as error:
            ctx.counters.reject(sample.key, error)
            continue
        ctx.counters.count_in()
        send(
            echo_payload(
                seq=seq, stamp_ns=ctx.clock.wall_ns(), scan_seq=scan_seq, padding=config.padding
            )
        )
        seq += 1


def _supervisor(ctx: ServiceContext, config: _EchoConfig) -> None:
    assert config.command_key is not None
    sealer = CommandSealer(config.command_key, key_expr=ctx.keys.cmd_vel)

    def heard(_sample: Sample) -> None:  # opened (checked) by the bus: freshness only
        ctx.counters.count_in()

    with (
        ctx.bus.subscriber(ctx.keys.proposal) as proposals,
        ctx.bus.subscribe(ctx.keys.scan, heard),
        ctx.bus.subscribe(ctx.keys.grid, heard),
        ctx.bus.publisher(ctx.keys.cmd_vel, urgent=True) as cmd_pub,
    ):
        ctx.ready()
        _echo(
            ctx,
            config,
            inbox=proposals,
            send=lambda payload: ctx.publish(cmd_pub, sealer.seal(payload)),
        )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m services.launcher.bench_echo ROLE [flags]``: one process of the floor chain."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in FLOOR_ROLES:
        print(
            f"usage: python -m services.launcher.bench_echo {{{','.join(FLOOR_ROLES)}}} [flags]",
            file=sys.stderr,
        )
        return 2
    role = args[0]
    parser = common_parser(role, description=f"the floor chain's {role}: an echo, no compute")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="scans per second")
    parser.add_argument(
        "--payload-bytes", type=int, default=64, help="size of each message this role puts"
    )
    parser.add_argument("--command-key-file", type=Path, help="the robot's command key")

    def prepare(ns: argparse.Namespace) -> _EchoConfig:
        if not 0.1 <= ns.rate_hz <= 1000.0:
            raise ValueError(f"--rate-hz must be in [0.1, 1000], got {ns.rate_hz}")
        if not 0 <= ns.payload_bytes <= 64 * 1024 * 1024:
            raise ValueError(f"--payload-bytes must be in [0, 64 MiB], got {ns.payload_bytes}")
        key = None
        if role in ("sensor_sim", "supervisor"):
            if ns.command_key_file is None:
                raise ValueError(f"the {role} echo needs --command-key-file")
            key = load_key(ns.command_key_file)
        return _EchoConfig(
            role=role,
            rate_hz=ns.rate_hz,
            padding=padding_for(ns.payload_bytes),
            command_key=key,
        )

    def body(ctx: ServiceContext, config: _EchoConfig) -> None:
        if role == "sensor_sim":
            _source(ctx, config)
        elif role == "bof_estimator":
            _relay(ctx, config, heard=ctx.keys.scan, put=ctx.keys.grid)
        elif role == "pvo_planner":
            _relay(ctx, config, heard=ctx.keys.grid, put=ctx.keys.proposal)
        else:
            _supervisor(ctx, config)

    return run_service(role, parser=parser, argv=args[1:], prepare=prepare, body=body)


if __name__ == "__main__":
    exit_process(main())
