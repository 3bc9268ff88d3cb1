"""The paper's figure 4: maps of ``P_{0:T}`` over robot velocities, robot at the centre.

Setting (the paper's figure 4): free space seen around the robot up to a
limited range, free cells with uniform velocities over [-3, 3]; everything
beyond the range unknown (P(Occ) = 0.5, uniform velocities, object index 0);
robot velocities over [-10, 10] cells/step per axis; T = 2, 4, 5.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import torch

from services.pvo_planner.pvo import collision_probability
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid

__all__ = ["Figure4", "compute_figure4", "figure4_grid", "write_figure4"]

FIGURE4_HORIZONS = (2, 4, 5)


@dataclass(frozen=True, slots=True, kw_only=True)
class Figure4:
    robot_velocities: np.ndarray  # [R, 2] int64
    side: int  # velocities per axis (21)
    maps: dict[int, np.ndarray]  # T -> [side, side] P_{0:T}, indexed [vx, vy]
    seen_radius_cells: float
    robot_radius_cells: float


def figure4_grid(
    *,
    size_cells: int = 160,
    max_velocity_cells_per_step: int = 3,
    seen_radius_cells: float = 10.0,
    free_occupancy: float = 0.01,
    robot_radius_cells: float = 2.0,
) -> DynamicGrid:
    """A grid seen free within ``seen_radius_cells`` of the robot and unknown beyond."""
    geometry = GridGeometry(
        size_cells=(size_cells, size_cells),
        cell_size_m=0.1,
        step_s=0.2,
        max_velocity_cells_per_step=max_velocity_cells_per_step,
    )
    dx, dy = geometry.cell_centers_m()
    r_cells = torch.from_numpy(np.hypot(dx, dy) / geometry.cell_size_m)
    seen = r_cells <= seen_radius_cells
    occupancy = torch.where(seen, free_occupancy, 0.5).to(torch.float32)
    n = geometry.num_velocity_bins
    velocity_pdf = torch.full((n, size_cells, size_cells), 1.0 / n, dtype=torch.float32)
    labels = torch.where(seen, LABEL_FREE, LABEL_UNKNOWN).to(torch.int64)
    labels[r_cells <= robot_radius_cells] = 1  # K = 0, the robot is K + 1
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=occupancy,
        velocity_pdf=velocity_pdf,
        labels=labels,
        num_objects=0,
    )


def compute_figure4(
    *, robot_speed_cells_per_step: int = 10, seen_radius_cells: float = 10.0
) -> Figure4:
    robot_radius_cells = 2.0
    grid = figure4_grid(seen_radius_cells=seen_radius_cells, robot_radius_cells=robot_radius_cells)
    r = np.arange(-robot_speed_cells_per_step, robot_speed_cells_per_step + 1)
    vx, vy = np.meshgrid(r, r, indexing="ij")
    velocities = np.stack([vx.ravel(), vy.ravel()], axis=1).astype(np.int64)
    with torch.inference_mode():
        p = collision_probability(
            grid.occupancy,
            grid.velocity_pdf,
            grid.labels,
            num_objects=grid.num_objects,
            geometry=grid.geometry,
            robot_velocities=torch.from_numpy(velocities),
            horizon_steps=max(FIGURE4_HORIZONS),
            robot_radius_cells=robot_radius_cells,
        )  # [R, T]
    side = len(r)
    maps = {t: p[:, t - 1].reshape(side, side).numpy().astype(np.float64) for t in FIGURE4_HORIZONS}
    return Figure4(
        robot_velocities=velocities,
        side=side,
        maps=maps,
        seen_radius_cells=seen_radius_cells,
        robot_radius_cells=robot_radius_cells,
    )


def write_figure4(figure: Figure4, out_dir: Path) -> dict[str, Path]:
    """Write ``figure4.png`` (one map per T) and ``figure4.json`` (the numbers)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"picture": out_dir / "figure4.png", "numbers": out_dir / "figure4.json"}
    half = (figure.side - 1) // 2
    fig, axes = plt.subplots(1, len(figure.maps), figsize=(5 * len(figure.maps), 4.4))
    for ax, (t, m) in zip(axes, sorted(figure.maps.items()), strict=True):
        image = ax.imshow(
            m.T,
            origin="lower",
            extent=(-half - 0.5, half + 0.5, -half - 0.5, half + 0.5),
            vmin=0.0,
            vmax=1.0,
            cmap="jet",
        )
        ax.set_title(f"$P_{{0:{t}}}$ over robot velocities")
        ax.set_xlabel("vx (cells/step)")
        ax.set_ylabel("vy (cells/step)")
        fig.colorbar(image, ax=ax, shrink=0.85)
    fig.suptitle(
        f"Figure 4: seen free to {figure.seen_radius_cells:g} cells, unknown beyond; "
        "obstacle velocities uniform over [-3, 3]",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(paths["picture"], dpi=100)
    plt.close(fig)
    paths["numbers"].write_text(
        json.dumps(
            {
                "robot_velocities_cells_per_step": figure.robot_velocities.tolist(),
                "seen_radius_cells": figure.seen_radius_cells,
                "robot_radius_cells": figure.robot_radius_cells,
                "maps": {
                    str(t): {
                        "indexing": "[vx + 10][vy + 10]",
                        "p_collision": np.round(m, 6).tolist(),
                    }
                    for t, m in figure.maps.items()
                },
            },
            indent=1,
        )
    )
    return paths
