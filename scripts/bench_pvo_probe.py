"""Throwaway timing probe for services.pvo_planner.pvo (not a test; prints medians in ms).

Scene: 128x128 grid, V = 4 (N = 81), T = 5; free space seen within a radius,
unknown space (label 0, P(Occ) = 0.5, uniform velocities) beyond it, 16 round
objects with Gaussian velocity histograms (sigma 1.5 cells/step, no zero bin),
the robot's own cells labelled K + 1. Also a dense worst case (every cell
labelled at random, every bin non-zero).

    .venv/bin/python scripts/bench_pvo_probe.py [--reference]
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from services.pvo_planner.pvo import _plan_for, collision_probability
from shared.geometry import GridGeometry

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "reference"))


def scene(
    *, seed: int, seen_radius_cells: float, dense: bool
) -> tuple[GridGeometry, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    geometry = GridGeometry(
        size_cells=(128, 128), cell_size_m=0.1, step_s=0.2, max_velocity_cells_per_step=4
    )
    rng = np.random.default_rng(seed)
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    ix, iy = np.meshgrid(np.arange(nx) - cx, np.arange(ny) - cy, indexing="ij")
    dist = np.hypot(ix, iy)
    bins = geometry.velocity_bins().astype(np.float64)
    num_objects = 16
    if dense:
        occ = rng.random((nx, ny))
        pdf = rng.random((geometry.num_velocity_bins, nx, ny)) + 1e-3
        labels = rng.integers(-1, num_objects + 2, size=(nx, ny))
    else:
        occ = np.where(dist <= seen_radius_cells, 0.02, 0.5)
        labels = np.where(dist <= seen_radius_cells, -1, 0)
        pdf = np.ones((geometry.num_velocity_bins, nx, ny))
        for k in range(1, num_objects + 1):
            r = rng.uniform(6, seen_radius_cells - 3)
            a = rng.uniform(0, 2 * np.pi)
            ox, oy = r * np.cos(a), r * np.sin(a)
            blob = np.hypot(ix - ox, iy - oy) <= 2.0
            mean = rng.integers(-3, 4, size=2)
            g = np.exp(-((bins - mean) ** 2).sum(1) / (2 * 1.5**2))
            labels[blob] = k
            occ[blob] = 0.9
            pdf[:, blob] = g[:, None]
        labels[dist <= 1.0] = num_objects + 1
    pdf = pdf / pdf.sum(0, keepdims=True)
    return (
        geometry,
        torch.from_numpy(occ.astype(np.float32)),
        torch.from_numpy(pdf.astype(np.float32)),
        torch.from_numpy(labels.astype(np.int64)),
        num_objects,
    )


def window(center: tuple[int, int], half: int) -> torch.Tensor:
    r = torch.arange(-half, half + 1)
    vx, vy = torch.meshgrid(r + center[0], r + center[1], indexing="ij")
    return torch.stack([vx.reshape(-1), vy.reshape(-1)], dim=1)


def _busy_jiffies() -> int:
    """CPU time used by the whole machine (all processes), in clock ticks."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    user, nice, system, _idle, _iowait, irq, softirq, steal = (int(f) for f in fields[:8])
    return user + nice + system + irq + softirq + steal


def _own_jiffies() -> int:
    fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


def median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float, float]:
    """Median and min wall time (ms), and the CPU share other processes took meanwhile.

    The machine is shared (2 cores); with torch at 2 threads one busy neighbour
    stalls every parallel op, so the foreign share tells which rows to trust.
    """
    times = []
    busy0, own0, t_start = _busy_jiffies(), _own_jiffies(), time.perf_counter()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    elapsed = time.perf_counter() - t_start
    foreign = (_busy_jiffies() - busy0) - (_own_jiffies() - own0)
    tick = os.sysconf("SC_CLK_TCK")
    cores = os.cpu_count() or 1
    return statistics.median(times), min(times), max(0.0, foreign / tick / elapsed / cores)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--reference", action="store_true", help="also time the slow reference")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--only", default="", help="comma-separated scenes: seen30,seen15,dense")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")
    print(
        f"{'scene':>8} {'rho':>5} {'velocities':>10} {'R':>4} {'build ms':>9} "
        f"{'median ms':>10} {'min ms':>8} {'foreign cpu':>12}"
    )
    cases = [
        ("5x5@0,0", window((0, 0), 2)),
        ("5x5@3,2", window((3, 2), 2)),
        ("5x5@-5,4", window((-5, 4), 2)),
        ("21x21", window((0, 0), 10)),
    ]
    kinds = args.only.split(",") if args.only else ["seen30", "seen15", "dense"]
    for kind in kinds:
        geometry, occ, pdf, labels, k = scene(
            seed=0, seen_radius_cells=30.0 if kind == "seen30" else 15.0, dense=kind == "dense"
        )
        for rho in (1.5, 2.5):
            for name, rv in cases:
                run = functools.partial(
                    collision_probability,
                    occ,
                    pdf,
                    labels,
                    num_objects=k,
                    geometry=geometry,
                    robot_velocities=rv,
                    horizon_steps=5,
                    robot_radius_cells=rho,
                )
                _plan_for.cache_clear()
                t0 = time.perf_counter()
                run()
                build = (time.perf_counter() - t0) * 1e3
                run()  # warm caches and the allocator
                med, best, foreign = median_ms(
                    run, args.repeats if rv.shape[0] < 100 else max(5, args.repeats // 3)
                )
                print(
                    f"{kind:>8} {rho:>5} {name:>10} {rv.shape[0]:>4} {build:>9.1f} "
                    f"{med:>10.2f} {best:>8.2f} {foreign:>11.0%}"
                )
    if args.reference:
        reference_collision_terms = importlib.import_module(
            "test_pvo_reference"
        ).reference_collision_terms

        geometry, occ, pdf, labels, k = scene(seed=0, seen_radius_cells=30.0, dense=False)
        ref_v = np.array([[0, 0]], dtype=np.int64)
        t0 = time.perf_counter()
        reference_collision_terms(
            occ.numpy().astype(np.float64),
            pdf.numpy().astype(np.float64),
            labels.numpy(),
            num_objects=k,
            geometry=geometry,
            robot_velocities=ref_v,
            horizon_steps=1,
            robot_radius_cells=1.5,
        )
        one = time.perf_counter() - t0
        print(
            f"reference: {one:.1f} s for R=1, T=1 -> 5x5 window, T=5 extrapolated: "
            f"{one * 25 * 5:.0f} s"
        )


if __name__ == "__main__":
    main()
