"""``pvonav report FILE.mcap --out DIR``: a run's report from its recording alone.

From the messages recorded by ``pvonav record`` (:mod:`services.recorder`; the file's
contract is :mod:`shared.recording`):

* the trajectory picture and ``trajectory.json`` of :func:`services.launcher.report.write_report`,
  the run rebuilt from ground truth and proposals by
  :meth:`services.launcher.stack_run.StackRun.result` (the same code ``pvonav up`` uses);
* for each of ``--steps``: ``step_NNNN.png`` with the recorded grid's occupancy and
  labels, and ``P_{0:T}`` over every robot velocity of the scenario's limits (not
  only the dynamic window), recomputed from the grid with
  :func:`services.pvo_planner.pvo.collision_probability`; the proposal's velocity
  is marked;
* ``summary.json``: the run summary, what the file holds per key, and per
  chosen step the map's numbers and the recomputed ``P_{0:T}`` of the proposed
  velocity next to the one the planner reported. Strict JSON
  (:func:`services.launcher.report.strict_json`): a number that is not finite
  is ``null``.

One run at a time: a file that holds several (the simulator starting over in
it, :class:`shared.recording.RunTracker`; ``pvonav record`` writes
one run a file, older recordings or other writers may not) is refused
(:class:`MixedRunsError`, exit status 2) unless ``--run N`` picks one; runs
are never merged.

The scenario comes from ``--scenario`` or from the recording's metadata
(``pvonav record --scenario``). The sub-command (its flags, and the entry point
that imports this module) is :mod:`services.launcher.report_cmd`, so that ``pvonav
--help`` does not import torch and matplotlib.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt
import torch

from services.launcher.report import strict_json, write_report
from services.launcher.stack_run import StackRun
from services.pvo_planner.planner import Planner
from services.pvo_planner.pvo import collision_probability
from shared.bus import Sample
from shared.messages import CodecError, GridMsg, Proposal, decode
from shared.recording import RunTracker, iter_recording, read_metadata, recorded_keys
from shared.scenario import INPUT_MODES, InputMode, Scenario

__all__ = ["MixedRunsError", "StepMap", "step_map", "write_mcap_report"]

logger = logging.getLogger(__name__)


class MixedRunsError(ValueError):
    """The file holds several runs and none was picked, or not the one asked for.

    Attributes:
        runs: how many runs the file holds.
        reasons: why each run after the first began.
    """

    def __init__(self, message: str, *, runs: int, reasons: list[str]) -> None:
        super().__init__(message)
        self.runs = runs
        self.reasons = reasons


@dataclass(frozen=True, slots=True, kw_only=True)
class StepMap:
    """``P_{0:T}`` over the scenario's full velocity window at one recorded grid.

    Attributes:
        step: the grid's ``scan_seq`` (the simulator step).
        vx_cells_per_step, vy_cells_per_step: the window's axes (int).
        p_collision: ``(ndarray[VX, VY], float64)`` ``P_{0:T}``, indexed ``[vx, vy]``.
        proposal_cells_per_step: the recorded proposal's velocity, if one was recorded.
        proposal_p_collision: ``P_{0:T}`` the planner reported for it.
    """

    step: int
    vx_cells_per_step: npt.NDArray[np.int64]
    vy_cells_per_step: npt.NDArray[np.int64]
    p_collision: npt.NDArray[np.float64]
    proposal_cells_per_step: tuple[int, int] | None
    proposal_p_collision: float | None
    proposal_braking: bool | None

    def at(self, velocity_cells_per_step: tuple[int, int]) -> float:
        """``P_{0:T}`` of one velocity of the window."""
        ix = int(np.searchsorted(self.vx_cells_per_step, velocity_cells_per_step[0]))
        iy = int(np.searchsorted(self.vy_cells_per_step, velocity_cells_per_step[1]))
        if (
            ix >= len(self.vx_cells_per_step)
            or iy >= len(self.vy_cells_per_step)
            or self.vx_cells_per_step[ix] != velocity_cells_per_step[0]
            or self.vy_cells_per_step[iy] != velocity_cells_per_step[1]
        ):
            raise KeyError(f"{velocity_cells_per_step} is outside the velocity window")
        return float(self.p_collision[ix, iy])


def step_map(
    grid: GridMsg, *, scenario: Scenario, planner: Planner, proposal: Proposal | None
) -> StepMap:
    """``P_{0:T}`` of every velocity within the scenario's limits, from one grid."""
    lo, hi = planner.limits.min_cells_per_step, planner.limits.max_cells_per_step
    vx = np.arange(lo[0], hi[0] + 1, dtype=np.int64)
    vy = np.arange(lo[1], hi[1] + 1, dtype=np.int64)
    gx, gy = np.meshgrid(vx, vy, indexing="ij")  # [VX, VY]
    velocities = np.stack([gx.ravel(), gy.ravel()], axis=1)  # [R, 2]
    dynamic = grid.to_grid()
    with torch.inference_mode():
        p = collision_probability(
            dynamic.occupancy,
            dynamic.velocity_pdf,
            dynamic.labels,
            num_objects=dynamic.num_objects,
            geometry=dynamic.geometry,
            robot_velocities=torch.from_numpy(velocities),
            horizon_steps=scenario.planner.horizon_steps,
            robot_radius_cells=planner.robot_radius_cells,
        )  # [R, T]
    p_final = p[:, -1].clamp(max=1.0).numpy().astype(np.float64).reshape(len(vx), len(vy))
    return StepMap(
        step=grid.scan_seq,
        vx_cells_per_step=vx,
        vy_cells_per_step=vy,
        p_collision=p_final,
        proposal_cells_per_step=(
            planner.to_cells_per_step(proposal.velocity_mps) if proposal is not None else None
        ),
        proposal_p_collision=proposal.p_collision if proposal is not None else None,
        proposal_braking=proposal.braking if proposal is not None else None,
    )


def _grid_extent_m(grid: GridMsg) -> tuple[float, float, float, float]:
    g = grid.geometry
    q = g.cell_size_m
    cx, cy = g.center_index
    x0 = (grid.origin_cell[0] - cx - 0.5) * q
    y0 = (grid.origin_cell[1] - cy - 0.5) * q
    return x0, x0 + g.size_cells[0] * q, y0, y0 + g.size_cells[1] * q


def _write_step_picture(grid: GridMsg, m: StepMap, path: Path, *, horizon_steps: int) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    extent = _grid_extent_m(grid)
    image = axes[0].imshow(
        grid.occupancy.T, origin="lower", extent=extent, vmin=0.0, vmax=1.0, cmap="gray_r"
    )
    axes[0].set_title(f"P(Occ), step {m.step}")
    fig.colorbar(image, ax=axes[0], shrink=0.8)
    labels = grid.labels.astype(np.float64)
    image = axes[1].imshow(
        labels.T,
        origin="lower",
        extent=extent,
        cmap="tab20",
        vmin=-1,
        vmax=max(1, grid.num_objects + 1),
        interpolation="nearest",
    )
    axes[1].set_title(f"labels (-1 free, 0 unknown, 1..{grid.num_objects} objects, robot)")
    fig.colorbar(image, ax=axes[1], shrink=0.8)
    for ax in axes[:2]:
        ax.plot(*grid.robot_position_m, "+", color="tab:blue", ms=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    vx, vy = m.vx_cells_per_step, m.vy_cells_per_step
    image = axes[2].imshow(
        m.p_collision.T,
        origin="lower",
        extent=(vx[0] - 0.5, vx[-1] + 0.5, vy[0] - 0.5, vy[-1] + 0.5),
        vmin=0.0,
        vmax=1.0,
        cmap="jet",
    )
    if m.proposal_cells_per_step is not None:
        axes[2].plot(*m.proposal_cells_per_step, "o", mfc="none", mec="white", ms=12, mew=2)
    axes[2].set_title(f"$P_{{0:{horizon_steps}}}$ over robot velocities (o: proposal)")
    axes[2].set_xlabel("vx (cells/step)")
    axes[2].set_ylabel("vy (cells/step)")
    fig.colorbar(image, ax=axes[2], shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _json_float(value: float | None) -> float | None:
    """Rounded; None (JSON null) for a missing or non-finite number."""
    if value is None or not math.isfinite(value):
        return None
    return round(value, 6)


def _input_mode(text: str, scenario: Scenario) -> InputMode:
    for mode in INPUT_MODES:
        if mode == text:
            return mode
    return scenario.input


def write_mcap_report(
    path: Path,
    out_dir: Path,
    *,
    scenario: Scenario,
    steps: tuple[int, ...],
    input_mode: InputMode | None = None,
    run_index: int | None = None,
) -> dict[str, object]:
    """Write the report of one recording into ``out_dir``; return its summary (also written).

    ``run_index`` (1, 2, ...) picks one run of a file that holds several.

    Raises:
        MixedRunsError: the file holds several runs and ``run_index`` is None, or it
            holds fewer than ``run_index``; nothing is written then.
    """
    if run_index is not None and run_index < 1:
        raise ValueError(f"run_index must be >= 1, got {run_index}")
    metadata = read_metadata(path)
    keys = recorded_keys(metadata)
    wanted = set(steps)
    wanted_run = run_index or 1
    run = StackRun()
    grids: dict[int, GridMsg] = {}
    proposals: dict[int, Proposal] = {}
    by_key: Counter[str] = Counter()
    bytes_by_key: Counter[str] = Counter()
    undecodable = 0
    tracker = RunTracker(keys)
    runs, reasons = 1, []
    for message in iter_recording(path):
        reason = tracker.new_run(message.key, message.payload)
        if reason is not None:
            runs += 1
            reasons.append(reason)
        if runs != wanted_run:
            continue
        by_key[message.key] += 1
        bytes_by_key[message.key] += len(message.payload)
        sample = Sample(key=message.key, payload=message.payload)
        if message.key == keys.ground_truth:
            run.on_truth(sample)
        elif message.key == keys.proposal:
            run.on_proposal(sample)
            try:
                proposal = decode(Proposal, message.payload)
            except CodecError:
                continue
            proposals.setdefault(proposal.scan_seq, proposal)
        elif message.key == keys.grid:
            try:
                grid = decode(GridMsg, message.payload)
            except CodecError:
                undecodable += 1
                continue
            if grid.scan_seq in wanted:
                grids.setdefault(grid.scan_seq, grid)
    if runs < wanted_run or (run_index is None and runs > 1):
        starts = "; ".join(f"run {i + 2}: {r}" for i, r in enumerate(reasons))
        found = f"{path} holds {runs} run{'s' if runs > 1 else ''}"
        if starts:
            found += f" ({starts})"
        if runs < wanted_run:
            found += f": there is no run {wanted_run}"
        if runs > 1:
            found += f": pick one with --run 1..{runs} (runs are never merged)"
        raise MixedRunsError(found, runs=runs, reasons=reasons)
    mode = input_mode or _input_mode(metadata.get("input", scenario.input), scenario)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = run.result(scenario, input_mode=mode)
    outputs: dict[str, str] = {}
    if result.steps:
        outputs.update({k: str(v) for k, v in write_report(result, out_dir).items()})
    planner = Planner(scenario)
    step_docs: list[dict[str, object]] = []
    for step in steps:
        chosen = grids.get(step)
        if chosen is None:
            logger.warning("%s: no grid recorded for step %d", path, step)
            step_docs.append({"step": step, "grid": False})
            continue
        grid = chosen
        m = step_map(grid, scenario=scenario, planner=planner, proposal=proposals.get(step))
        picture = out_dir / f"step_{step:04d}.png"
        _write_step_picture(grid, m, picture, horizon_steps=scenario.planner.horizon_steps)
        outputs[f"step_{step}"] = str(picture)
        recomputed = (
            m.at(m.proposal_cells_per_step) if m.proposal_cells_per_step is not None else None
        )
        step_docs.append(
            {
                "step": step,
                "grid": True,
                "picture": str(picture),
                "num_objects": grid.num_objects,
                "velocities": int(m.p_collision.size),
                "p_collision_min": _json_float(float(m.p_collision.min())),
                "p_collision_max": _json_float(float(m.p_collision.max())),
                "below_p_safe": int((m.p_collision <= scenario.planner.p_safe).sum()),
                "proposal_cells_per_step": (
                    list(m.proposal_cells_per_step) if m.proposal_cells_per_step else None
                ),
                "proposal_braking": m.proposal_braking,
                "proposal_p_collision": _json_float(m.proposal_p_collision),
                "recomputed_p_collision": _json_float(recomputed),
            }
        )
    summary: dict[str, object] = {
        "file": str(path),
        "metadata": metadata,
        "run_index": wanted_run,
        "runs_in_file": runs,
        "scenario": scenario.name,
        "keys": {k: {"messages": n, "bytes": bytes_by_key[k]} for k, n in sorted(by_key.items())},
        "undecodable_grids": undecodable,
        "run": result.summary() if result.steps else None,
        "steps": step_docs,
        "outputs": outputs,
    }
    summary_path = out_dir / "summary.json"
    summary["outputs"] = {**outputs, "summary": str(summary_path)}
    summary_path.write_text(strict_json(summary, indent=1))
    return summary
