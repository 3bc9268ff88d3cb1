"""``pvonav figure4``: the paper's figure 4 (:mod:`services.launcher.figure4`), its maps'
numbers printed and its picture and JSON written."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_parser", "cmd"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "figure4",
        help="compute the paper's figure 4 (P_0:T over robot velocities)",
        description=(
            "Robot at the centre, free space seen around it to a limited range, unknown "
            "beyond; writes figure4.png and figure4.json (maps of P_0:T for T = 2, 4, 5 over "
            "robot velocities in [-10, 10]^2 cells/step)."
        ),
    )
    p.add_argument("--out", type=Path, default=Path("out/figure4"), help="output directory")
    p.add_argument(
        "--seen-radius-cells", type=float, default=10.0, help="range of the seen free space (cells)"
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")


def cmd(args: argparse.Namespace) -> int:
    import torch

    from services.launcher.figure4 import compute_figure4, write_figure4

    torch.set_num_threads(args.threads)
    figure = compute_figure4(seen_radius_cells=args.seen_radius_cells)
    paths = write_figure4(figure, args.out)
    for t, m in sorted(figure.maps.items()):
        c = (figure.side - 1) // 2
        print(f"T={t}: P(standing still)={m[c, c]:.4f}  max={m.max():.4f}  mean={m.mean():.4f}")
    for name, path in paths.items():
        print(f"{name}: {path}")
    return 0
