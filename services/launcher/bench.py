"""``pvonav bench``: speed of the BOF step and of the PVO against their slow references.

A benchmark, not a test: it prints a table of medians and p90s
and writes the same rows as JSON, with the machine and the load that other
processes put on its CPUs while each case ran (the development machine is
shared, and with torch on every core one busy neighbour stalls each parallel
op: a row measured under load is a row to rerun, not a regression).

Cases (default settings):

* **BOF step** = ``observe_scan`` (a 720-beam laser scan among oscillating discs)
  + ``predict`` (with the ego-motion shift of a moving robot) + ``update`` +
  ``cluster``, at 128 x 128 x 81 and 256 x 256 x 81 (V = 4). The slow
  reference step (``services.bof_estimator.reference``: observe, predict,
  update and cluster loops) is timed on a 32 x 32 x 81 grid of the same scene;
  its cost is linear in the cells (each loop does a fixed amount of work per
  cell; the scan's end-point loop over the 720 beams is a fixed cost of well
  under 1 % of it), so the big grids' reference time is its per-cell cost
  times their cells. A row
  at 32 x 32 gives the speed-up measured at equal size.
* **PVO** ``collision_probability`` over a 5 x 5 dynamic window and over the
  full 21 x 21 map of robot velocities in ``[-10, 10]^2``, T = 5, 16 objects
  plus unknown space, 128 x 128 x 81. The kernel's tables are built by a first
  call from cold caches, timed apart (``first_call_ms``). The reference
  (``services.pvo_planner.reference``) visits every cell for every
  ``(v_r, t, n)``, the same work for each; it is timed on a few sampled
  ``(v_r, t, n)`` on the same grid and multiplied by ``R * T * N`` (eqs. (7)-(9)
  on top are a few sums per ``(v_r, t)``, negligible).
* **PVO window sweep**: planning cycles (``control.choose_velocity``, pvonav's
  rule: the dynamic window and the stopping points) while the robot's velocity
  sweeps its whole range, ``[-10, 10]^2`` in steps of the acceleration (2 cells
  per step^2), on the same scene. A start-up builds the kernel for that range
  (``first_call_ms``), a few cycles at the first velocity warm the allocator;
  the row holds the median and p90 cycle, and ``extra`` the worst one over the
  median (the goal: no cycle above 2x the median) and the table builds during
  the sweep (0: no window change rebuilds anything).

``device`` (``pvonav bench --device cuda``) runs the library's kernels there: the
BOF's state and scans, the PVO's grid and kernel (its candidates stay on the
CPU, as the planner's, and its terms come back there inside the timed call).
Each timed call ends with the device's work done (synchronised), and so does
each BOF stage. The slow references always run on the CPU.

The cases live in :mod:`services.launcher.bench_bof` and
:mod:`services.launcher.bench_pvo`, what they share (settings, rows, timing) in
:mod:`services.launcher.bench_rows`; this module runs them and reports.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TextIO

import numpy as np
import torch

from services.launcher.bench_bof import BOF_STAGES, bof_rows
from services.launcher.bench_pvo import pvo_rows
from services.launcher.bench_rows import (
    CPU,
    QUICK_SETTINGS,
    SPEEDUP_TARGET,
    BenchRow,
    BenchSettings,
    cpu_mark,
    foreign_share,
)
from shared.devices import usable_device

__all__ = ["LOADED_SHARE", "format_table", "run_bench", "run_cases"]

LOADED_SHARE = 0.10
"""A row timed while other processes used more than this share of the CPUs is flagged."""

EXIT_BAD_INPUT = 2

_SCHEMA_VERSION = 1


def _fmt_ms(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:,.0f}" if value >= 1000.0 else f"{value:.2f}"


def _fmt_flag(flag: bool | None) -> str:
    return "-" if flag is None else ("yes" if flag else "NO")


_COLUMNS = (
    "case",
    "size",
    "median ms",
    "p90 ms",
    "target ms",
    "met?",
    "reference ms",
    "speedup",
    f">={SPEEDUP_TARGET:.0f}x?",
)


def format_table(rows: Sequence[BenchRow]) -> str:
    """The table, one line per row, then how each reference time was obtained."""
    cells = [
        (
            row.case,
            row.size,
            f"{row.median_ms:.2f}",
            f"{row.p90_ms:.2f}",
            _fmt_ms(row.target_ms),
            _fmt_flag(row.met),
            _fmt_ms(row.reference_ms) + f" [{i + 1}]",
            "-" if row.speedup is None else f"{row.speedup:,.0f}x",
            _fmt_flag(row.speedup_met),
        )
        for i, row in enumerate(rows)
    ]
    widths = [max(len(c[k]) for c in [_COLUMNS, *cells]) for k in range(len(_COLUMNS))]

    def line(values: Sequence[str]) -> str:
        left = values[:2]
        right = values[2:]
        return "  ".join(
            [v.ljust(w) for v, w in zip(left, widths[:2], strict=True)]
            + [v.rjust(w) for v, w in zip(right, widths[2:], strict=True)]
        )

    out = [line(_COLUMNS), "  ".join("-" * w for w in widths)]
    out += [line(c) for c in cells]
    out.append("")
    for i, row in enumerate(rows):
        out.append(f"[{i + 1}] {row.reference_method}")
    for row in rows:
        if "first_call_ms" in row.extra:
            out.append(
                f"{row.case}: first call (table build, cold caches) "
                f"{row.extra['first_call_ms']:.0f} ms, not in the median"
            )
    for row in rows:
        if "worst_over_median" in row.extra:
            ratio = row.extra["worst_over_median"]
            goal = row.extra["worst_over_median_target"]
            out.append(
                f"{row.case}: worst cycle {row.extra['worst_ms']:.2f} ms = {ratio:.2f}x the "
                f"median (goal <= {goal:.0f}x: {_fmt_flag(ratio <= goal)}); tables built "
                f"during the sweep: {row.extra['table_builds']:.0f}"
            )
    for row in rows:
        if "predict_median_ms" in row.extra:
            stages = ", ".join(f"{n} {row.extra[f'{n}_median_ms']:.2f}" for n in BOF_STAGES)
            out.append(
                f"{row.case} {row.size} stage medians (ms): {stages}; "
                f"K={row.extra['num_objects']:.0f}"
            )
    for row in rows:
        share = row.foreign_cpu_share
        if share is not None and share > LOADED_SHARE:
            out.append(
                f"! {row.case} {row.size}: other processes used {share:.0%} of the CPUs while "
                "it was timed; with torch on every core that stalls each parallel op: rerun "
                "on a quiet machine before reading its times"
            )
    return "\n".join(out)


def _device_info(device: torch.device) -> dict[str, object]:
    if device.type != "cuda":
        return {"device": str(device)}
    return {
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device),
        "cuda_version": torch.version.cuda,
    }


def _machine_info() -> dict[str, object]:
    cpu_model = platform.processor()
    try:
        for text_line in Path("/proc/cpuinfo").read_text().splitlines():
            if text_line.startswith("model name"):
                cpu_model = text_line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    return {
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": None if affinity is None else len(affinity),
        "cpu_model": cpu_model,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy_version": np.__version__,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def _load_average() -> list[float] | None:
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def run_cases(
    settings: BenchSettings,
    *,
    repeats: int,
    progress: Callable[[str], None],
    device: torch.device = CPU,
) -> list[BenchRow]:
    """Every case, in table order: BOF rows, then PVO rows; the library on ``device``."""
    rows = bof_rows(settings=settings, repeats=repeats, progress=progress, device=device)
    rows += pvo_rows(settings=settings, repeats=repeats, progress=progress, device=device)
    return rows


def run_bench(
    *,
    out: Path,
    threads: int,
    repeats: int,
    quick: bool = False,
    device: str = "cpu",
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """Run every case, print the table to ``stdout``, write JSON to ``out``.

    Args:
        out: the JSON file; its parent directories are created.
        threads: torch intra-op threads for the whole run.
        repeats: timed calls per case (median and p90 over them).
        quick: tiny grids (:data:`QUICK_SETTINGS`), for a smoke test of the
            command; the timings say nothing about the targets.
        device: torch device of the library's kernels (``cpu``, ``cuda``, ``cuda:N``);
            the references run on the CPU.
        stdout: where the table goes (default ``sys.stdout``).
        stderr: where progress, one line per case, goes (default ``sys.stderr``).

    Returns:
        0 once the table and the JSON are written, whether or not targets are
        met (the table says); 2 if ``threads`` or ``repeats`` is below 1, or
        ``device`` is not one this machine can compute on.
    """
    table_out = sys.stdout if stdout is None else stdout
    progress_out = sys.stderr if stderr is None else stderr
    if threads < 1 or repeats < 1:
        print(
            f"pvonav bench: threads and repeats must be >= 1, got {threads} and {repeats}",
            file=progress_out,
        )
        return EXIT_BAD_INPUT
    try:
        on = usable_device(device, option="--device")
    except ValueError as error:
        print(f"pvonav bench: {error}", file=progress_out)
        return EXIT_BAD_INPUT

    def progress(message: str) -> None:
        print(f"bench: {message}", file=progress_out, flush=True)

    settings = QUICK_SETTINGS if quick else BenchSettings()
    torch.set_num_threads(threads)
    load_before = _load_average()
    start = cpu_mark()
    rows = run_cases(settings, repeats=repeats, progress=progress, device=on)
    end = cpu_mark()
    share = foreign_share(start, end)
    report = {
        "schema_version": _SCHEMA_VERSION,
        "machine": {**_machine_info(), **_device_info(on)},
        "load": {
            "loadavg_before": load_before,
            "loadavg_after": _load_average(),
            "foreign_cpu_share": share,
            "wall_s": end.wall_s - start.wall_s,
        },
        "settings": {
            "quick": quick,
            "repeats": repeats,
            "threads": threads,
            "device": str(on),
            **asdict(settings),
        },
        "rows": [row.to_json() for row in rows],
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(rows), file=table_out)
    load_note = "" if share is None else f"; other processes used {share:.0%} of the CPUs"
    info = _device_info(on)
    on_note = f"kernels on {on}" + (f" ({info['device_name']})" if "device_name" in info else "")
    print(
        f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{os.cpu_count()} CPUs, {on_note}{load_note}; JSON: {out}",
        file=table_out,
    )
    return 0
