"""``pvonav eval``'s outputs: progress, aggregates per (scene, input, planner), tables, plot."""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Final, TextIO, TypedDict

import matplotlib

matplotlib.use("Agg")  # headless: reports are files, never windows

import matplotlib.pyplot as plt
import numpy as np

from services.launcher.eval import STOPPED_SPEED_MPS, Row

__all__ = ["Aggregate", "Progress", "aggregate", "markdown", "summary_line", "write_outputs"]

SCHEMA_VERSION: Final = 1


class Aggregate(TypedDict):
    """The runs of one (scene, input, planner): counts over runs, medians over runs that have one.

    ``reached`` counts runs that reached the goal without a collision; error
    rows count in ``runs`` (and as failures), not in the medians.
    """

    scene: str
    input: str
    planner: str
    runs: int
    errors: int
    reached: int
    success_rate: float
    collisions_moving: int
    collisions_stopped: int
    timeouts: int
    out_of_bounds: int
    stalls: int | None
    time_ratio_median: float | None
    time_ratio_runs: int
    min_clearance_median_m: float | None
    brakes_median: float | None
    path_length_median_m: float | None


class Progress:
    """Runs done, on ``stream``: a bar redrawn in place on a terminal, else a line per 10 %."""

    def __init__(
        self,
        total: int,
        *,
        stream: TextIO,
        bar: bool,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._total = total
        self._stream = stream
        self._bar = bar
        self._clock = clock
        self._started = clock()
        self._done = 0
        self._errors = 0
        self._decile = 0
        if bar:
            self._draw()

    def advance(self, *, error: bool = False) -> None:
        self._done += 1
        self._errors += error
        if self._bar:
            self._draw()
            return
        decile = self._done * 10 // max(self._total, 1)
        if decile > self._decile:
            self._decile = decile
            print(f"pvonav eval: {self._status()}", file=self._stream, flush=True)

    def close(self) -> None:
        if self._bar:
            print(file=self._stream, flush=True)

    def _status(self) -> str:
        elapsed_s = self._clock() - self._started
        percent = 100 * self._done // max(self._total, 1)
        text = f"{self._done}/{self._total} runs ({percent} %), {elapsed_s:.0f} s"
        if 0 < self._done < self._total:
            text += f", ~{elapsed_s / self._done * (self._total - self._done):.0f} s left"
        if self._errors:
            text += f", {self._errors} failed"
        return text

    def _draw(self) -> None:
        width = 30
        filled = width * self._done // max(self._total, 1)
        bar = "#" * filled + "." * (width - filled)
        self._stream.write(f"\reval [{bar}] {self._status()}\x1b[K")
        self._stream.flush()


def _median(values: Sequence[float | int | None]) -> float | None:
    present = [float(v) for v in values if v is not None]
    return round(statistics.median(present), 4) if present else None


def aggregate(rows: Sequence[Row]) -> list[Aggregate]:
    """One aggregate per (scene, input, planner), in the rows' order of first appearance."""
    groups: dict[tuple[str, str, str], list[Row]] = {}
    for row in rows:
        groups.setdefault((row["scene"], row["input"], row["planner"]), []).append(row)
    out: list[Aggregate] = []
    for (scene, input_mode, planner), members in groups.items():
        ok = [r["metrics"] for r in members if r["metrics"] is not None]
        reached = sum(1 for m in ok if m["reached"])
        stall_counts = [m["stalls"] for m in ok if m["stalls"] is not None]
        ratios = [m["time_ratio"] for m in ok if m["reached"] and m["time_ratio"] is not None]
        out.append(
            Aggregate(
                scene=scene,
                input=input_mode,
                planner=planner,
                runs=len(members),
                errors=len(members) - len(ok),
                reached=reached,
                success_rate=round(reached / len(members), 4),
                collisions_moving=sum(m["collisions_moving"] for m in ok),
                collisions_stopped=sum(m["collisions_stopped"] for m in ok),
                timeouts=sum(1 for m in ok if m["timeout"]),
                out_of_bounds=sum(1 for m in ok if m["out_of_bounds"]),
                stalls=sum(stall_counts) if stall_counts else None,
                time_ratio_median=_median(ratios),
                time_ratio_runs=len(ratios),
                min_clearance_median_m=_median([m["min_clearance_m"] for m in ok]),
                brakes_median=_median([m["emergency_brakes"] for m in ok]),
                path_length_median_m=_median([m["path_length_m"] for m in ok]),
            )
        )
    return out


def _cell(value: float | int | None, digits: int = 2) -> str:
    if value is None:
        return "–"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def markdown(aggregates: Sequence[Aggregate]) -> str:
    """One table per (planner, input), a row per scene."""
    sections: dict[tuple[str, str], list[Aggregate]] = {}
    for a in aggregates:
        sections.setdefault((a["planner"], a["input"]), []).append(a)
    lines: list[str] = []
    for (planner, input_mode), rows in sections.items():
        if lines:
            lines.append("")
        lines += [
            f"### planner `{planner}`, input `{input_mode}`",
            "",
            "| scene | success n/N | collisions moving | collisions stopped | timeouts | stalls "
            "| time ratio median | min clearance median (m) | brakes median |",
            "| --- | --- | --: | --: | --: | --: | --: | --: | --: |",
        ]
        for a in rows:
            success = f"{a['reached']}/{a['runs']}"
            if a["errors"]:
                success += f" ({a['errors']} failed)"
            lines.append(
                f"| {a['scene']} | {success} | {a['collisions_moving']} "
                f"| {a['collisions_stopped']} | {a['timeouts']} | {_cell(a['stalls'])} "
                f"| {_cell(a['time_ratio_median'])} | {_cell(a['min_clearance_median_m'], 3)} "
                f"| {_cell(a['brakes_median'], 1)} |"
            )
    return "\n".join(lines) + "\n"


def _json_safe(value: object) -> object:
    """Plain JSON: a float that is not finite becomes ``null``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _document(
    rows: Sequence[Row], aggregates: Sequence[Aggregate], *, command: Sequence[str], wall_s: float
) -> dict[str, object]:
    straight = sum(
        1
        for r in rows
        if r["metrics"] is not None and r["metrics"]["route_length_source"] == "straight_line"
    )
    return {
        "schema_version": SCHEMA_VERSION,
        "command": list(command),
        "argv": list(sys.argv),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "wall_s": round(wall_s, 3),
        "notes": {
            "reached": "goal reached and no collision during the run",
            "collisions": "one per contact episode (consecutive colliding steps count once); "
            f"'stopped' when the episode's first step began with velocity and command both "
            f"under {STOPPED_SPEED_MPS} m/s",
            "stalls": "False->True transitions of StepRecord.stalled; null where not recorded",
            "time_ratio": "time_to_goal_s / (route_length_m / max_speed_mps), "
            "max_speed_mps = min(robot.speed_max_mps, norm of the per-axis maxima); median over "
            "runs that reached the goal",
            "route_length": (
                f"{straight} of {len(rows)} runs had no route length: their time ratio uses the "
                "straight start-goal distance (route_length_source = 'straight_line')"
                if straight
                else "every run's route length came from its scene's route"
            ),
            "navground": "the navground peers plan on perfect information; they run once per "
            "scene and seed, recorded under input 'perfect'",
        },
        "rows": list(rows),
        "aggregates": list(aggregates),
    }


def _plot(aggregates: Sequence[Aggregate], path: Path) -> None:
    scenes = list(dict.fromkeys(a["scene"] for a in aggregates))
    series = list(dict.fromkeys((a["planner"], a["input"]) for a in aggregates))
    by_key = {(a["scene"], a["planner"], a["input"]): a for a in aggregates}
    x = np.arange(len(scenes), dtype=np.float64)
    width = 0.8 / max(len(series), 1)
    fig, (top, middle, bottom) = plt.subplots(
        3,
        1,
        figsize=(min(16.0, max(5.0, 0.35 * len(scenes) * max(len(series), 2)) + 3.0), 10.0),
        sharex=True,
        layout="constrained",
    )
    for k, (planner, input_mode) in enumerate(series):
        offset = x + (k - (len(series) - 1) / 2) * width
        found = [by_key.get((s, planner, input_mode)) for s in scenes]
        success = [a["success_rate"] if a is not None else np.nan for a in found]
        ratio = [
            a["time_ratio_median"]
            if a is not None and a["time_ratio_median"] is not None
            else np.nan
            for a in found
        ]
        # Per run: collision episodes (solid) with the stalls stacked on them (hatched).
        runs = [max(a["runs"], 1) if a is not None else 1 for a in found]
        hits = [
            (a["collisions_moving"] + a["collisions_stopped"]) / n if a is not None else np.nan
            for a, n in zip(found, runs, strict=True)
        ]
        stalls = [
            (a["stalls"] or 0) / n if a is not None else np.nan
            for a, n in zip(found, runs, strict=True)
        ]
        label = f"{planner} / {input_mode}"
        bars = top.bar(offset, success, width, label=label)
        color = bars.patches[0].get_facecolor() if bars.patches else None
        middle.bar(offset, hits, width, color=color)
        middle.bar(
            offset, stalls, width, bottom=np.nan_to_num(hits), color=color, alpha=0.35, hatch="//"
        )
        bottom.bar(offset, ratio, width, label=label)
    top.set_ylabel("success rate")
    top.set_ylim(0.0, 1.05)
    top.set_title("pvonav eval: success (goal reached, no collision)")
    fig.legend(*top.get_legend_handles_labels(), loc="outside right upper", fontsize="small")
    middle.set_ylabel("per run: collisions (solid), stalls (hatched)")
    middle.set_ylim(bottom=0.0)
    bottom.set_ylabel("time ratio (median, reached runs)")
    bottom.axhline(1.0, color="grey", linewidth=0.8, linestyle="--")
    bottom.set_ylim(bottom=0.0)
    bottom.set_xticks(x, scenes, rotation=30, ha="right")
    for ax in (top, middle, bottom):
        ax.grid(axis="y", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(
    rows: Sequence[Row],
    aggregates: Sequence[Aggregate],
    *,
    out_dir: Path,
    command: Sequence[str],
    wall_s: float,
) -> dict[str, Path]:
    """Write ``eval.json``, ``eval.md`` and ``eval.png`` into ``out_dir`` (made if missing)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": out_dir / "eval.json",
        "markdown": out_dir / "eval.md",
        "png": out_dir / "eval.png",
    }
    document = _document(rows, aggregates, command=command, wall_s=wall_s)
    paths["json"].write_text(json.dumps(_json_safe(document), indent=1) + "\n")
    paths["markdown"].write_text("# pvonav eval\n\n" + markdown(aggregates))
    _plot(aggregates, paths["png"])
    return paths


def summary_line(
    aggregates: Sequence[Aggregate],
    *,
    runs: int,
    errors: int,
    paths: dict[str, Path],
    wall_s: float,
) -> str:
    """The ``--json`` line: counts, success per planner/input over all scenes, the files."""
    totals: dict[str, list[int]] = {}
    for a in aggregates:
        t = totals.setdefault(f"{a['planner']}/{a['input']}", [0, 0])
        t[0] += a["reached"]
        t[1] += a["runs"]
    return json.dumps(
        {
            "runs": runs,
            "errors": errors,
            "wall_s": round(wall_s, 3),
            "success_rate": {k: round(r / n, 4) for k, (r, n) in totals.items()},
            "outputs": {k: str(v) for k, v in paths.items()},
        }
    )
