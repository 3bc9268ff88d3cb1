"""Inverse sensor model: a laser scan becomes an observed occupancy grid ``P(occ | z)``.

The paper's BOF, "Observe": cells a beam crosses before its hit are likely
free, the hit cell likely occupied, cells beyond the hit, beyond the range or
outside the field of view carry no information (0.5: the update keeps the
prediction there).

Rules, per cell, with ``d`` the distance from the sensor to the cell's centre
and ``r`` the range of the beam nearest to the cell's bearing, ``h = q / 2``:

* outside the field of view (bearing more than half an increment beyond the
  first or last beam, unless the scan covers the full circle) or
  ``d > range_max_m``: 0.5;
* a return (``range_min_m <= r <= range_max_m``): ``d < r - h`` free,
  ``r - h <= d <= r + h`` hit, ``d > r + h`` 0.5 (occluded);
* no return (``r > range_max_m``, ``+inf``): free up to ``range_max_m``;
* an invalid beam (NaN, ``r < range_min_m``, ``-inf``, as ROS LaserScan
  prescribes discarding them): 0.5 along the whole beam;
* finally the cell holding each return's end point is marked hit, whatever
  the per-cell rule said, so an obstacle thinner than the beam spacing is
  not lost between the beams that pass either side of its cell centre.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from shared.geometry import GridGeometry

__all__ = ["observe_scan"]

_NO_INFORMATION = 0.5


def observe_scan(
    ranges_m: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    *,
    angle_min_rad: float,
    angle_increment_rad: float,
    range_min_m: float,
    range_max_m: float,
    sensor_position_m: tuple[float, float],
    sensor_yaw_rad: float,
    origin_cell: tuple[int, int],
    geometry: GridGeometry,
    p_occupied_hit: float = 0.9,
    p_occupied_free: float = 0.1,
    device: torch.device | str = "cpu",
) -> Tensor:
    """Rasterise one laser scan into ``P(occ | z)`` per cell (see the module doc).

    Args:
        ranges_m: ``[B]`` beam ranges; beam ``k`` points at
            ``angle_min_rad + k * angle_increment_rad`` in the sensor frame.
        angle_min_rad: bearing of beam 0 in the sensor frame.
        angle_increment_rad: bearing step between beams, > 0.
        range_min_m: returns shorter than this are invalid.
        range_max_m: returns longer than this (and ``inf``) mean "nothing hit".
        sensor_position_m: sensor position in the world.
        sensor_yaw_rad: sensor yaw in the world (the grid is world-aligned).
        origin_cell: world cell of the grid's centre cell.
        geometry: the grid.
        p_occupied_hit: value of hit cells, in (0.5, 1).
        p_occupied_free: value of crossed cells, in (0, 0.5).
        device: where the result lives.

    Returns:
        ``(Tensor[X, Y], float32)`` ``P(occ | z)``; exactly 0.5 where the scan says nothing.
    """
    ranges = np.asarray(ranges_m, dtype=np.float64)
    if ranges.ndim != 1 or ranges.size == 0:
        raise ValueError(f"ranges_m must be a non-empty 1-D array, got shape {ranges.shape}")
    if not (math.isfinite(angle_increment_rad) and angle_increment_rad > 0.0):
        raise ValueError(f"angle_increment_rad must be finite and > 0, got {angle_increment_rad}")
    if not (math.isfinite(angle_min_rad) and math.isfinite(sensor_yaw_rad)):
        raise ValueError(
            f"angle_min_rad and sensor_yaw_rad must be finite, got {angle_min_rad}, "
            f"{sensor_yaw_rad}"
        )
    if not (0.0 <= range_min_m < range_max_m and math.isfinite(range_max_m)):
        raise ValueError(
            f"need 0 <= range_min_m < range_max_m < inf, got {range_min_m}, {range_max_m}"
        )
    if not 0.5 < p_occupied_hit < 1.0:
        raise ValueError(f"p_occupied_hit must be in (0.5, 1), got {p_occupied_hit}")
    if not 0.0 < p_occupied_free < 0.5:
        raise ValueError(f"p_occupied_free must be in (0, 0.5), got {p_occupied_free}")

    # float64 for the geometry: bearings of far cells differ by less than float32 resolves.
    f64 = torch.float64
    nx, ny = geometry.size_cells
    cx, cy = geometry.center_index
    q = geometry.cell_size_m
    half = 0.5 * q
    num_beams = ranges.size
    inc = angle_increment_rad
    rng = torch.from_numpy(ranges).to(device=device)  # [B] float64

    wx = (torch.arange(nx, dtype=f64, device=device) + (origin_cell[0] - cx)) * q  # [X]
    wy = (torch.arange(ny, dtype=f64, device=device) + (origin_cell[1] - cy)) * q  # [Y]
    dx = (wx - sensor_position_m[0])[:, None].expand(nx, ny)  # [X, Y]
    dy = (wy - sensor_position_m[1])[None, :].expand(nx, ny)
    dist = torch.hypot(dx, dy)
    # Bearing from beam 0, wrapped to [-inc/2, 2π - inc/2) so that the nearest-beam
    # index below is never negative.
    rel = torch.remainder(
        torch.atan2(dy, dx) - sensor_yaw_rad - angle_min_rad + 0.5 * inc, math.tau
    )
    beam = torch.floor(rel / inc).to(torch.int64)  # = round to the nearest beam
    # A scan leaving a gap narrower than half a beam is a full circle: wrap around.
    if num_beams * inc >= math.tau - 0.5 * inc:
        beam = torch.remainder(beam, num_beams)
        in_fov = torch.ones((nx, ny), dtype=torch.bool, device=device)
    else:
        in_fov = beam < num_beams
        beam = beam.clamp_(max=num_beams - 1)

    r = rng[beam]  # [X, Y]
    returned = (r >= range_min_m) & (r <= range_max_m)  # NaN compares False: invalid
    no_return = r > range_max_m
    seen = in_fov & (dist <= range_max_m)
    free = seen & ((returned & (dist < r - half)) | no_return)
    hit = seen & returned & (dist >= r - half) & (dist <= r + half)

    observed = torch.full((nx, ny), _NO_INFORMATION, dtype=torch.float32, device=device)
    observed[free] = p_occupied_free
    observed[hit] = p_occupied_hit

    # End points of the returns, scattered into their cells.
    ret = (rng >= range_min_m) & (rng <= range_max_m)  # [B]
    k = torch.arange(num_beams, dtype=f64, device=device)[ret]
    r_ret = rng[ret]
    ang = sensor_yaw_rad + angle_min_rad + k * inc
    hx = torch.floor((sensor_position_m[0] + r_ret * torch.cos(ang)) / q + 0.5).to(torch.int64)
    hy = torch.floor((sensor_position_m[1] + r_ret * torch.sin(ang)) / q + 0.5).to(torch.int64)
    ix = hx - origin_cell[0] + cx
    iy = hy - origin_cell[1] + cy
    inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    observed[ix[inside], iy[inside]] = p_occupied_hit
    return observed
