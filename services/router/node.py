"""A Zenoh session in router mode: it routes between the services, nothing more.

For a deployment across machines, run it where every machine can reach it
(``python -m services.router --listen tcp/0.0.0.0:7447``) and start the
services with ``--mode client --connect tcp/<router-host>:7447``.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

from shared.service import ServiceContext, common_parser, run_service

__all__ = ["main"]

logger = logging.getLogger(__name__)

SERVICE = "router"


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(SERVICE, description=__doc__.split("\n\n")[0] if __doc__ else "")
    parser.set_defaults(mode="router")

    def prepare(args: argparse.Namespace) -> None:
        if args.mode != "router":
            raise ValueError(f"the router runs in router mode, not {args.mode!r}")

    def body(ctx: ServiceContext, _prepared: None) -> None:
        ctx.ready()
        logger.info("routing for %s", ctx.keys.root)
        ctx.stop.wait()

    return run_service(SERVICE, parser=parser, argv=argv, prepare=prepare, body=body)
