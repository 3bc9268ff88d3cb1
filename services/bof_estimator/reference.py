"""Slow, obvious per-cell references of the BOF kernels, for tests and benchmarks only.

Each function restates one rule of the paper's BOF (and of the kernels'
docstrings) one cell, one bin, one beam at a time, in float64 Python and
numpy scalars, without the kernels' tricks (strided views, separable blurs,
graph libraries). They are what ``tests/reference`` holds the vectorised
kernels against, and what ``pvonav bench`` measures the speed-up over. They
take seconds on a few hundred cells: never call them on the hot path.

* :func:`predict_reference`: eq. (1) in the Coué 2006 joint form, with ego-motion
  shift, birth mass and acceleration noise (``filter.predict``);
* :func:`update_reference`: eq. (2), clamped (``filter.update``);
* :func:`observe_reference`: the inverse sensor model (``sensor_model.observe_scan``);
* :func:`cluster_reference`: a flood fill over 4-neighbours with the velocity
  split (``cluster.cluster``).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from services.bof_estimator.filter import OCCUPANCY_CLAMP, BofParams, BofState
from shared.geometry import GridGeometry

__all__ = ["cluster_reference", "observe_reference", "predict_reference", "update_reference"]

_FloatArray = npt.NDArray[np.float64]
_IntArray = npt.NDArray[np.int64]


def predict_reference(
    state: BofState,
    *,
    geometry: GridGeometry,
    params: BofParams,
    ego_shift_cells: tuple[int, int],
) -> tuple[_FloatArray, _FloatArray]:
    """the paper's BOF / Coué 2006, one cell and one bin at a time, in float64.

    Args:
        state: ``occupancy (Tensor[X, Y])``, ``velocity_pdf (Tensor[N, X, Y])`` on the CPU.
        geometry: the grid's size and velocity range.
        params: ``occupancy_transition``, ``birth_weight``, ``velocity_noise``.
        ego_shift_cells: change of the grid's ``origin_cell`` since ``state``.

    Returns:
        ``(occupancy [X, Y], velocity_pdf [N, X, Y])``, float64.
    """
    nx, ny = geometry.size_cells
    side = geometry.velocity_side
    n = geometry.num_velocity_bins
    bins = geometry.velocity_bins()
    occ = state.occupancy.double().cpu().numpy()
    vel = state.velocity_pdf.double().cpu().numpy()
    eps = params.occupancy_transition
    beta = params.birth_weight
    lam = params.velocity_noise
    sx, sy = ego_shift_cells
    out_occ = np.zeros((nx, ny))
    out_vel = np.zeros((n, nx, ny))
    for i in range(nx):
        for j in range(ny):
            a_occ = np.zeros(n)
            a_emp = np.zeros(n)
            for k in range(n):
                vx, vy = int(bins[k, 0]), int(bins[k, 1])
                ai, aj = i + sx - vx, j + sy - vy
                if 0 <= ai < nx and 0 <= aj < ny:
                    o, w = float(occ[ai, aj]), float(vel[k, ai, aj])
                else:
                    o, w = 0.5, 1.0 / n  # off the old grid: the prior
                a_occ[k] = w * (o * (1 - eps) + (1 - o) * eps) + beta * 0.5 / n
                a_emp[k] = w * ((1 - o) * (1 - eps) + o * eps) + beta * 0.5 / n
            out_occ[i, j] = a_occ.sum() / (a_occ.sum() + a_emp.sum())
            pdf = a_occ / a_occ.sum()
            mixed = np.zeros(n)
            for k in range(n):
                a, b = divmod(k, side)
                total = 0.0
                for da in (-1, 0, 1):
                    for db in (-1, 0, 1):
                        na = min(max(a + da, 0), side - 1)
                        nb = min(max(b + db, 0), side - 1)
                        total += float(pdf[na * side + nb])
                mixed[k] = (1 - lam) * pdf[k] + lam * total / 9.0
            out_vel[:, i, j] = mixed / mixed.sum()
    return out_occ, out_vel


def update_reference(occupancy: _FloatArray, observed_occupancy: _FloatArray) -> _FloatArray:
    """Eq. (2) one cell at a time: ``p o / (p o + (1 - p)(1 - o))``, clamped.

    Args:
        occupancy: ``[X, Y]`` predicted ``P(Occ)``.
        observed_occupancy: ``[X, Y]`` ``P(occ | z)``.

    Returns:
        ``[X, Y]`` float64 posterior.
    """
    nx, ny = occupancy.shape
    out = np.zeros((nx, ny))
    for i in range(nx):
        for j in range(ny):
            p, o = float(observed_occupancy[i, j]), float(occupancy[i, j])
            post = p * o / (p * o + (1 - p) * (1 - o))
            out[i, j] = min(max(post, OCCUPANCY_CLAMP), 1 - OCCUPANCY_CLAMP)
    return out


def observe_reference(
    ranges: _FloatArray,
    *,
    angle_min_rad: float,
    angle_increment_rad: float,
    range_min_m: float,
    range_max_m: float,
    sensor_position_m: tuple[float, float],
    sensor_yaw_rad: float,
    origin_cell: tuple[int, int],
    geometry: GridGeometry,
    p_hit: float,
    p_free: float,
) -> _FloatArray:
    """The rules of ``sensor_model``'s docstring, one cell at a time, then one beam at a time.

    Returns:
        ``[X, Y]`` float64 ``P(occ | z)``; 0.5 where the scan says nothing.
    """
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    q = geometry.cell_size_m
    num_beams = len(ranges)
    inc = angle_increment_rad
    full_circle = num_beams * inc >= 2 * math.pi - 0.5 * inc
    out = np.full((nx, ny), 0.5)
    for i in range(nx):
        for j in range(ny):
            wx = (i - cx + origin_cell[0]) * q
            wy = (j - cy + origin_cell[1]) * q
            dx, dy = wx - sensor_position_m[0], wy - sensor_position_m[1]
            d = math.hypot(dx, dy)
            if d > range_max_m:
                continue
            rel = (math.atan2(dy, dx) - sensor_yaw_rad - angle_min_rad + inc / 2) % (2 * math.pi)
            k = math.floor(rel / inc)
            if k >= num_beams:
                if not full_circle:
                    continue
                k %= num_beams
            r = float(ranges[k])
            if math.isnan(r) or r < range_min_m:
                continue
            if r > range_max_m or d < r - q / 2:
                out[i, j] = p_free
            elif d <= r + q / 2:
                out[i, j] = p_hit
    for k in range(num_beams):
        r = float(ranges[k])
        if not (range_min_m <= r <= range_max_m):
            continue
        a = sensor_yaw_rad + angle_min_rad + k * inc
        hx = math.floor((sensor_position_m[0] + r * math.cos(a)) / q + 0.5)
        hy = math.floor((sensor_position_m[1] + r * math.sin(a)) / q + 0.5)
        i, j = hx - origin_cell[0] + cx, hy - origin_cell[1] + cy
        if 0 <= i < nx and 0 <= j < ny:
            out[i, j] = p_hit
    return out


def cluster_reference(
    occ: _FloatArray,
    observed: _FloatArray,
    vel: _FloatArray,
    *,
    geometry: GridGeometry,
    threshold: float,
    split: float,
    robot_radius_cells: float,
) -> tuple[_IntArray, int]:
    """Flood fill over 4-neighbours, one cell at a time.

    Args:
        occ: ``[X, Y]`` updated ``P(Occ)``.
        observed: ``[X, Y]`` this step's ``P(occ | z)``; exactly 0.5 is "not seen".
        vel: ``[N, X, Y]`` velocity histograms.
        geometry: the grid.
        threshold: seen cells at or above are object cells.
        split: 4-neighbours whose mean velocities differ by more are not joined.
        robot_radius_cells: cells within this of the centre are the robot's.

    Returns:
        ``(labels [X, Y] int64, K)``: -1 free, 0 unseen, ``1..K`` objects in
        row-major order of their first cell, ``K + 1`` robot.
    """
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    bins = geometry.velocity_bins().astype(np.float64)
    labels = np.zeros((nx, ny), dtype=np.int64)
    robot = np.zeros((nx, ny), dtype=bool)
    objects = np.zeros((nx, ny), dtype=bool)
    mean = np.zeros((nx, ny, 2))
    for i in range(nx):
        for j in range(ny):
            robot[i, j] = (i - cx) ** 2 + (j - cy) ** 2 <= robot_radius_cells**2
            seen = observed[i, j] != 0.5
            labels[i, j] = -1 if seen else 0
            objects[i, j] = seen and occ[i, j] >= threshold and not robot[i, j]
            mean[i, j] = vel[:, i, j] @ bins
    k = 0
    visited = np.zeros((nx, ny), dtype=bool)
    for i in range(nx):
        for j in range(ny):
            if not objects[i, j] or visited[i, j]:
                continue
            k += 1
            queue = [(i, j)]
            visited[i, j] = True
            while queue:
                a, b = queue.pop()
                labels[a, b] = k
                for na, nb in ((a + 1, b), (a - 1, b), (a, b + 1), (a, b - 1)):
                    if (
                        0 <= na < nx
                        and 0 <= nb < ny
                        and objects[na, nb]
                        and not visited[na, nb]
                        and np.linalg.norm(mean[a, b] - mean[na, nb]) <= split
                    ):
                        visited[na, nb] = True
                        queue.append((na, nb))
    labels[robot] = k + 1
    return labels, k
