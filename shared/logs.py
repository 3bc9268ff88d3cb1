"""One logging set-up for every entry point: service name and pid on every line."""

from __future__ import annotations

import logging
import os
import sys

__all__ = ["init_logging"]


def init_logging(service: str, *, level: int | str = logging.INFO) -> None:
    """Log to stderr as ``time level service[pid] logger: message``; idempotent."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        logging.Formatter(
            f"%(asctime)s %(levelname)s {service}[{os.getpid()}] %(name)s: %(message)s"
        )
    )
    root.addHandler(handler)
    root.setLevel(level)
