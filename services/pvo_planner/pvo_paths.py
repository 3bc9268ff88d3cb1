"""The cell-to-cell PVO along a path: the robot's cells over the horizon follow any curve.

:mod:`services.pvo_planner.pvo` evaluates robots that move in a straight line
at an integer velocity (a holonomic robot's candidates); a differential-drive
robot's candidates are arcs. Here the robot's position at each step is given,
``P[r, t]`` for ``t = 0..T`` (integer cells relative to the centre cell, the
arc rounded to the lattice), and between two steps it moves in a straight line.
Everything else is the same definition (eqs. (5)-(6)):

* step ``t`` (1-based) of path ``r`` against velocity bin ``n`` (``v_n``) has
  the search region ``SO(r, n, t) = {o : dist(segment(P[t-1] - (t-1) v_n,
  P[t] - t v_n), square(o)) <= rho}``: the cells that the disc, moving relative
  to a cell that moves at ``v_n``, touches during ``[t-1, t]``. For
  ``P[t] = P[0] + t v_r`` this is the straight-line kernel's region exactly
  (tested);
* ``maxima[r, t, k, n] = max_{o in SO(r, n, t), label(o) = k} J_n(o)``, with
  ``J_n(o) = P_o(Occ) P_o(v_n)``.

Because the segment's displacement ``(P[t] - P[t-1]) - v_n`` is an integer
vector, each region is the straight-line kernel's one-step stencil of that
displacement, shifted to ``P[t-1] - (t-1) v_n``. The paths change with the
robot's heading at every decision, so nothing is cached across calls: the
region's cells are gathered directly (``R T N S`` of them, ``S`` the stencil's
size) and reduced with one ``scatter_reduce``.

``standing[r, t]`` drops unknown space (label 0) from that step, for the part of
a path where the robot stands still (see the control rule).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from services.pvo_planner.pvo import search_stencil
from shared.geometry import GridGeometry

__all__ = ["path_bin_maxima"]


def path_bin_maxima(
    occupancy: Tensor,
    velocity_pdf: Tensor,
    labels: Tensor,
    *,
    num_objects: int,
    geometry: GridGeometry,
    positions_cells: Tensor,
    robot_radius_cells: float,
    standing: Tensor | None = None,
) -> Tensor:
    """Eqs. (5)-(6) for robots on given paths: per step, object and velocity bin.

    Args:
        occupancy: ``(Tensor[X, Y], float)`` ``P_o(Occ)``.
        velocity_pdf: ``(Tensor[N, X, Y], float)`` ``P_o(v_n)``, bins vx-major.
        labels: ``(Tensor[X, Y], int)`` -1 free, 0 unknown, 1..K objects, above K
            never counted (the robot).
        num_objects: ``K``.
        geometry: the grid.
        positions_cells: ``(Tensor[R, T + 1, 2], int64)`` the robot's cell at steps
            ``0..T`` relative to the centre cell.
        robot_radius_cells: ``rho >= 0``.
        standing: ``(Tensor[R, T], bool)`` steps where unknown space does not count;
            None: it counts everywhere.

    Returns:
        ``(Tensor[R, T, K + 1, N], float32)`` ``max J_n`` over each region's cells of
        label ``k``; 0 where there is none.
    """
    if positions_cells.ndim != 3 or positions_cells.shape[2] != 2 or positions_cells.shape[1] < 2:
        raise ValueError(
            f"positions_cells must be [R, T + 1, 2] with T >= 1, got {tuple(positions_cells.shape)}"
        )
    nx, ny = geometry.size_cells
    nxy = nx * ny
    cx, cy = geometry.center_index
    k1 = num_objects + 1
    paths = positions_cells.to(torch.int64).cpu().numpy()
    num_r, num_t = paths.shape[0], paths.shape[1] - 1
    if standing is not None and tuple(standing.shape) != (num_r, num_t):
        raise ValueError(
            f"standing must be [R, T] = [{num_r}, {num_t}], got {tuple(standing.shape)}"
        )
    bins = geometry.velocity_bins()  # [N, 2]
    num_n = bins.shape[0]
    steps = np.arange(num_t, dtype=np.int64)
    # Row (r, t, n): displacement of the segment and where it starts, both integer.
    rel = (paths[:, 1:, None, :] - paths[:, :-1, None, :]) - bins[None, None, :, :]  # [R,T,N,2]
    start = paths[:, :-1, None, :] - steps[None, :, None, None] * bins[None, None, :, :]
    rel = rel.reshape(-1, 2)
    start = start.reshape(-1, 2)
    num_rows = rel.shape[0]
    # Paths share steps (every candidate starts where the robot is; a slow turn
    # rounds to the same cells as a straight line): each distinct (start,
    # displacement, standing, bin) row is evaluated once and copied back.
    stand = (
        np.zeros(num_rows, dtype=np.int64)
        if standing is None
        else np.repeat(standing.reshape(-1).to(torch.bool).cpu().numpy(), num_n).astype(np.int64)
    )
    bin_of_row = np.arange(num_rows, dtype=np.int64) % num_n
    keys = np.stack([start[:, 0], start[:, 1], rel[:, 0], rel[:, 1], stand, bin_of_row], axis=1)
    keys -= keys.min(axis=0)
    spans = keys.max(axis=0) + 1
    key_code = np.ravel_multi_index(tuple(keys.T), tuple(spans.tolist()))
    _, first_row, row_of = np.unique(key_code, return_index=True, return_inverse=True)
    rel, start, stand = rel[first_row], start[first_row], stand[first_row]
    bin_of = first_row % num_n
    num_unique = rel.shape[0]
    # Unique displacements through a scalar code (np.unique on rows is slow).
    lo = rel.min(axis=0)
    width_y = int(rel[:, 1].max() - lo[1]) + 1
    code = (rel[:, 0] - lo[0]) * width_y + (rel[:, 1] - lo[1])
    uniq_code, row_u = np.unique(code, return_inverse=True)
    stencils = [
        search_stencil(
            (int(c // width_y + lo[0]), int(c % width_y + lo[1])),
            robot_radius_cells=robot_radius_cells,
        )
        for c in uniq_code.tolist()
    ]
    # The grid inside a frame of free cells wide enough for every region: a region's
    # cell is then start + offset in one flat index, with no bounds test per cell.
    reach = max(int(np.abs(st).max(initial=0)) for st in stencils)
    margin = int(np.abs(start).max(initial=0)) + reach + 1
    wx, wy = nx + 2 * margin, ny + 2 * margin
    framed = torch.full((wx, wy), -1, dtype=torch.int64)
    framed[margin : margin + nx, margin : margin + ny] = labels.to(torch.int64).cpu()
    framed_flat = torch.cat([framed.reshape(-1), torch.tensor([-1])])  # last: padding's cell
    padding = framed_flat.shape[0] - 1
    width = max(st.shape[0] for st in stencils)
    offsets = np.zeros((len(stencils), width), dtype=np.int64)
    lengths = np.array([st.shape[0] for st in stencils], dtype=np.int64)
    for u, st in enumerate(stencils):
        offsets[u, : st.shape[0]] = st[:, 0] * wy + st[:, 1]
    offsets_t = torch.from_numpy(offsets)
    valid = torch.from_numpy(np.arange(width)[None, :] < lengths[:, None])  # [U, S]
    base = torch.from_numpy((start[:, 0] + cx + margin) * wy + (start[:, 1] + cy + margin))
    row_u_t = torch.from_numpy(row_u.reshape(-1))
    flat = torch.where(
        valid[row_u_t], offsets_t[row_u_t] + base[:, None], padding
    )  # [rows, S] framed cells
    label = framed_flat[flat]
    keep = (label >= 0) & (label <= num_objects)
    if standing is not None:
        keep &= ~(torch.from_numpy(stand.astype(np.bool_))[:, None] & (label == 0))
    rows, _ = torch.nonzero(keep, as_tuple=True)
    cells, label = flat[keep], label[keep]
    ix = torch.div(cells, wy, rounding_mode="floor") - margin
    iy = cells - (ix + margin) * wy - margin
    n = torch.from_numpy(bin_of)[rows]
    joint = occupancy.reshape(1, -1).to(torch.float32) * velocity_pdf.reshape(num_n, -1).to(
        torch.float32
    )  # [N, X * Y]
    values = joint.reshape(-1)[n * nxy + ix * ny + iy]
    unique_out = torch.zeros(num_unique * k1, dtype=torch.float32)
    unique_out.scatter_reduce_(0, rows * k1 + label, values, reduce="amax", include_self=True)
    out = unique_out.reshape(num_unique, k1)[torch.from_numpy(row_of.reshape(-1))]
    # [R, T, N, K+1] -> [R, T, K+1, N]
    return out.reshape(num_r, num_t, num_n, k1).permute(0, 1, 3, 2).contiguous()
