"""Throwaway timing probe of one BOF step (predict + update + cluster).

Usage: ``.venv/bin/python scripts/bench_bof_probe.py [--threads 2] [--device cpu]``.

The development machine is shared, so steps run in batches and, on Linux,
a batch is kept only if other processes used less than ``--max-foreign``
of the CPUs meanwhile (read from ``/proc/stat`` against this process's own
CPU time). Prints the median and quartiles per stage over the kept steps.
Not a test: speed goals are checked by eye.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import torch

from services.bof_estimator.cluster import cluster
from services.bof_estimator.filter import BofParams, BofState, predict, prior_state, update
from services.bof_estimator.sensor_model import observe_scan
from shared.geometry import GridGeometry

_STAT = Path("/proc/stat")


def _busy_s() -> float | None:
    """CPU seconds all processes spent busy since boot, or None off Linux."""
    if not _STAT.exists():
        return None
    fields = [int(x) for x in _STAT.read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


class _Scene:
    def __init__(self, size: int, *, v: int, device: torch.device) -> None:
        self.geometry = GridGeometry(
            size_cells=(size, size), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=v
        )
        self.params = BofParams()
        self.device = device
        gen = torch.Generator().manual_seed(0)
        observed = torch.full((size, size), 0.1)
        for _ in range(12):  # a few blocks in a free field, and some unseen space
            x0, y0 = torch.randint(0, size - 6, (2,), generator=gen).tolist()
            observed[x0 : x0 + 5, y0 : y0 + 5] = 0.9
        observed[: size // 8, :] = 0.5
        self.observed = observed.to(device)
        self.state: BofState = prior_state(self.geometry, device=device)
        self.shifts = [(0, 0), (1, 0), (0, -1), (1, 1)]
        self.i = 0
        self.num_objects = 0

    def step(self, times: dict[str, list[float]] | None) -> None:
        shift = self.shifts[self.i % len(self.shifts)]
        self.i += 1
        _sync(self.device)
        t0 = time.perf_counter()
        state = predict(
            self.state, geometry=self.geometry, params=self.params, ego_shift_cells=shift
        )
        _sync(self.device)
        t1 = time.perf_counter()
        state = update(state, self.observed)
        _sync(self.device)
        t2 = time.perf_counter()
        _, self.num_objects = cluster(
            state,
            observed_occupancy=self.observed,
            geometry=self.geometry,
            params=self.params,
            robot_radius_cells=3.0,
        )
        _sync(self.device)
        t3 = time.perf_counter()
        self.state = state
        if times is not None:
            for name, dt in (
                ("predict", t1 - t0),
                ("update", t2 - t1),
                ("cluster", t3 - t2),
                ("step", t3 - t0),
            ):
                times[name].append(dt)


def bench(
    size: int, *, v: int, steps: int, batch: int, max_foreign: float, device: torch.device
) -> None:
    scene = _Scene(size, v=v, device=device)
    for _ in range(10):
        scene.step(None)
    times: dict[str, list[float]] = {k: [] for k in ("predict", "update", "cluster", "step")}
    dropped = 0
    ncpu = os.cpu_count() or 1
    deadline = time.monotonic() + 120.0
    while len(times["step"]) < steps and time.monotonic() < deadline:
        batch_times: dict[str, list[float]] = {k: [] for k in times}
        busy0, own0, wall0 = _busy_s(), time.process_time(), time.perf_counter()
        for _ in range(batch):
            scene.step(batch_times)
        busy1, own1, wall1 = _busy_s(), time.process_time(), time.perf_counter()
        if busy0 is not None and busy1 is not None:
            foreign = (busy1 - busy0) - (own1 - own0)
            if foreign > max_foreign * ncpu * (wall1 - wall0):
                dropped += 1
                time.sleep(0.2)
                continue
        for k, ts in batch_times.items():
            times[k].extend(ts)
    parts = []
    for name, ts in times.items():
        if len(ts) < 4:
            parts.append(f"{name} n/a")
            continue
        q1, med, q3 = statistics.quantiles(ts, n=4)
        parts.append(f"{name} {q1 * 1e3:6.2f}/{med * 1e3:6.2f}/{q3 * 1e3:6.2f}")
    print(
        f"{size}x{size}x{scene.geometry.num_velocity_bins} (K={scene.num_objects}, "
        f"{len(times['step'])} steps kept, {dropped} batches dropped) "
        f"ms q1/median/q3: {'  '.join(parts)}"
    )

    ranges = torch.full((720,), 3.0).numpy()
    ts = []
    for _ in range(50):
        t0 = time.perf_counter()
        observe_scan(
            ranges,
            angle_min_rad=-3.14159,
            angle_increment_rad=2 * 3.14159 / 720,
            range_min_m=0.05,
            range_max_m=8.0,
            sensor_position_m=(0.03, -0.02),
            sensor_yaw_rad=0.3,
            origin_cell=(0, 0),
            geometry=scene.geometry,
            device=device,
        )
        _sync(device)
        ts.append(time.perf_counter() - t0)
    print(f"    observe_scan (720 beams) median {statistics.median(ts) * 1e3:.2f} ms (unfiltered)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=25)
    parser.add_argument("--max-foreign", type=float, default=0.05)
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}")
    for size in args.sizes:
        bench(
            size,
            v=4,
            steps=args.steps,
            batch=args.batch if size <= 128 else max(5, args.batch // 4),
            max_foreign=args.max_foreign,
            device=device,
        )


if __name__ == "__main__":
    main()
