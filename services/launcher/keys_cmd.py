"""``pvonav keys DIR``: make the credentials of a deployment (:mod:`shared.trust`).

One folder holds every identity's password and signing key, the public
keys every consumer checks against, the router's user dictionary, the
robot's command key and, with ``--tls-host``, a CA and one certificate per
identity. Copy it to each host of the stack (or, on a host, only what runs
there) and give it to ``pvonav up --credentials DIR``; services started by
hand take ``--credentials DIR --identity NAME``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.exit_codes import EXIT_BAD_INPUT, EXIT_OK
from shared.trust import IDENTITIES, make_credentials

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    identities = "\n".join(f"  {i.name:<14} {i.summary}" for i in IDENTITIES.values())
    p = sub.add_parser(
        "keys",
        help="make credentials (identities, signing keys, command key, certificates) for a stack",
        description=(__doc__ or "").split("\n\n")[0] + "\n\nidentities:\n" + identities,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("dir", type=Path, metavar="DIR", help="a new (or empty) folder; made 0700")
    p.add_argument(
        "--identity",
        action="append",
        choices=list(IDENTITIES),
        metavar="NAME",
        help="only these identities (repeatable; default all)",
    )
    p.add_argument(
        "--tls-host",
        action="append",
        default=[],
        metavar="HOST",
        help="an address or name the router is reached at: makes a CA and one certificate "
        "per identity valid for these hosts, for `pvonav up --tls` (repeatable)",
    )


def cmd(args: argparse.Namespace) -> int:
    try:
        folder = make_credentials(args.dir, identities=args.identity, tls_hosts=args.tls_host)
    except ValueError as error:
        print(f"pvonav keys: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    names = args.identity or list(IDENTITIES)
    tls = f", TLS certificates for {', '.join(args.tls_host)}" if args.tls_host else ""
    print(f"credentials for {', '.join(names)} in {folder}{tls}")
    return EXIT_OK
