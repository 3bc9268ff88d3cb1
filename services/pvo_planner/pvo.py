"""Cell-to-cell probabilistic velocity obstacle (Fulgenzi et al. 2007, eqs. (5)-(9)).

Geometry (cell units, relative to the centre of the grid's centre cell):

* The robot is a disc of radius ``rho`` at the origin. The caller inflates
  ``rho`` to cover the robot's sub-cell offset (see :func:`inflated_radius_cells`).
* Obstacle cell ``o`` is the closed unit square centred on its index offset
  ``d = o - centre``.
* For a relative velocity ``v' = v_r - v_n`` the search obstacle region of
  step ``t`` is ``SO_t(v') = {o : dist(segment((t-1) v', t v'), square(o)) <= rho}``:
  the cells that the disc, moving with ``v'`` relative to the cell, touches
  during ``[t-1, t]`` (the capsule between the two tangent lines). Touching
  counts, up to :data:`TOUCH_TOLERANCE_CELLS` of round-off.
* Because ``v'`` is an integer vector, ``SO_t(v') = SO_1(v') + (t-1) v'``
  exactly: one stencil per relative velocity serves every step.

Probabilities, with ``J_n(o) = P_o(Occ) P_o(v_n)``:

* (5)-(6) ``P_coll(v_r, k, v_n, t) = max_{o in SO_t(v_r - v_n), label(o) = k} J_n(o)``;
* (7) ``P_t(k)(v_r) = min(1, sum_n P_coll(v_r, k, v_n, t))``;
* (8) ``P_t(v_r) = 1 - prod_{k=0..K} (1 - P_t(k)(v_r))``, unknown space (label 0)
  counting as one object;
* (9) ``P_{0:t} = P_{0:t-1} + (1 - P_{0:t-1}) P_t``, i.e. ``1 - prod_{s<=t} (1 - P_s)``.

Free cells (label -1), the robot's own cells (label ``K + 1``) and cells
off the grid never take part.

How it is made fast (the answer equals the per-cell definition; only float
round-off differs):

* The tables depend on the geometry alone and are indexed by the *relative*
  velocity, never by the candidates. A :class:`PvoKernel` holds, for every
  ``v'`` with ``|v'_x|, |v'_y| <= W`` (``W = V +`` the largest robot speed per axis
  it serves) and every step ``t``, the cells of ``SO_t(v')`` (a *bag*). A planning
  cycle whose dynamic window moves (the robot speeds up, turns, brakes) only
  looks bags up and builds nothing; :attr:`PvoKernel.table_builds` counts the
  builds, and only a robot velocity beyond ``W - V`` grows the tables (see
  :meth:`PvoKernel.reserve`).
* Unknown space (label 0), motions from the centre: row ``(v_r, n, t)`` is the
  maximum of ``J_n`` over bag ``(v_r - v_n, t)``, one gather of its cells from
  ``J``'s planes and an ``amax``. Where rows are many and long (the full map,
  long horizons) a call works per bag instead, for every ``n`` at once: ``J``
  cell-major, ``[X * Y, N]``, a bag's maxima are whole rows of it, and since a
  search region is convex, so one interval per column of the grid, its cells
  become range-maximum look-ups in sparse tables of ``2^k``-cell maxima along
  y and along x (levels 1 to :data:`_LEVELS`, built in a few dense passes per
  call): two look-ups per interval of up to 16 cells. Each call takes the way
  its estimated cost favours. A bag whose bounding box holds no unknown cell
  (a summed-area table answers) has maxima 0 and is skipped.
* Objects 1..K, motions from the centre: from the cell side. An inverse table
  lists the bags that hold each cell; a call visits only the object cells,
  keeps the bags it needs, takes per (bag, object) the maximum of ``J(o, :)``
  over its cells and hands bin ``n`` to row ``(v' + v_n, n, t)``.
* Motions that start elsewhere (``robot_offsets_cells``: the control rule's
  stopping points): unknown space per row over the bag shifted by the offset
  (clipped where it leaves the grid), rows whose box holds no unknown cell
  skipped; objects from the cell side, through an inverse table over positions
  relative to the start, sorted so that only the bags of ``|v'|_inf <= |v_r|_inf + V``
  are visited.
* A zero ``J_n(o)`` can never raise a maximum of non-negative terms, and
  padding repeats a cell or reads a zero: both are exact.

Costs to know about (measured on the 2-core dev machine, 128 x 128, V = 4,
rho ~2.2): a kernel for robot speeds up to 8 (``W = 12``) takes ~0.2 s to build
and holds ~12 MB at T = 5 (~0.3 s and ~36 MB at T = 15; speeds up to 10 at
T = 5: ~0.3 s, ~17 MB), plus ~5 MB of scratch and ~37 MB of look-up levels
that only calls by bag touch. :func:`collision_terms` keeps one kernel per
(grid size, ``V``, ``rho``, ``T``), the last :data:`KERNEL_CACHE_SIZE` of them,
built on first use for speeds up to ``2 V``; :func:`kernel_for` (or
:func:`prepare_plan`) builds it for a node's whole speed range at start-up.
Cells off the grid are ignored, so a search region that leaves the grid
under-counts: size the grid to at least ``T (max |v_r| + V) + rho + 1`` cells
from the centre in every direction, or accept that the fastest candidates see
less than is there.

Devices: a call runs on its grid's device (``cpu``, or ``cuda`` where there is
one), with a kernel of its own there (kernels are cached per device too): the
tables are built on the CPU and copied to the device once, the scratch lives
there, the candidates are copied there per call (a few hundred integers), and
the terms come back on the candidates' device. The call still asks the device
for a few sizes on the way (non-empty groups, the number of cells a gather
yields), each a synchronisation; the ways of taking maxima are chosen with the
CPU's costs above, which changes a call's time on another device, never its
answer.

One module, on purpose: the tables, the ways of evaluating them (row by row, by bag,
from the cell side, from offset starts), the cost model that chooses among them and
their device placement change together, and each way is held to the one per-cell
definition above; split, every piece would have to be read against the others.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from shared.geometry import GridGeometry
from shared.grid import LABEL_UNKNOWN

__all__ = [
    "KERNEL_CACHE_SIZE",
    "TOUCH_TOLERANCE_CELLS",
    "CollisionTerms",
    "PvoKernel",
    "clear_caches",
    "collision_probability",
    "collision_terms",
    "inflated_radius_cells",
    "kernel_device",
    "kernel_for",
    "prepare_plan",
    "search_stencil",
    "segment_square_distance",
]

TOUCH_TOLERANCE_CELLS = 1e-9
"""A cell at distance ``rho`` from the swept segment counts as touched; this much
round-off is forgiven so that exact tangencies (common on an integer lattice)
do not depend on the order of float operations."""

KERNEL_CACHE_SIZE = 4
"""Kernels kept (LRU) by :func:`collision_terms`, one per (grid size, V, rho, T)."""

# Bags are padded to the longest of their bucket; sorting them by length into a
# few buckets keeps the padding small.
_BUCKETS = 8
# Sparse-table levels per axis: an interval of up to 2^(_LEVELS + 1) cells is two
# look-ups, a longer one ceil(length / 2^_LEVELS).
_LEVELS = 3
# What each way of taking unknown space's maxima costs (ns, measured on the dev
# machine); used only to choose one, so they change the time of a call, never its answer.
_NS_PER_ROW_CELL = 3.0  # cell by cell: per cell of every row (v_r, n, t)
_NS_PER_LOOKUP_FLOAT = 0.8  # by bag: per float of every look-up (N floats each)
_NS_PER_LEVEL_FLOAT = 0.2  # per float of one level pass (X Y N floats)
_NS_PER_TRANSPOSED_FLOAT = 0.4  # extra for J cell-major rather than bin-major (X Y N)
# Gather at most this many rows of J (or cells of its planes) at once: the scratch
# stays in cache.
_CHUNK_LOOKUPS = 4096
_CHUNK_CELLS = 1 << 16
# Speeds a shared kernel serves at first: at least this many times V per axis.
_DEFAULT_SPEED_FACTOR = 2

_FloatArray = npt.NDArray[np.float64]
_IntArray = npt.NDArray[np.int64]


# --- geometry -------------------------------------------------------------------------


def segment_square_distance(
    start_cells: tuple[float, float],
    end_cells: tuple[float, float],
    centers_cells: _FloatArray,
) -> _FloatArray:
    """Euclidean distance between a segment and closed axis-aligned unit squares.

    Args:
        start_cells: segment start ``(x, y)``.
        end_cells: segment end ``(x, y)``; equal to the start for a point.
        centers_cells: ``[..., 2]`` float64 square centres.

    Returns:
        ``[...]`` float64 distances; 0 where the segment meets the square.
    """
    ax, ay = float(start_cells[0]), float(start_cells[1])
    bx, by = float(end_cells[0]), float(end_cells[1])
    cx = centers_cells[..., 0]
    cy = centers_cells[..., 1]
    ex, ey = bx - ax, by - ay

    # Slab test (Liang-Barsky): the parameter interval of the segment inside the square.
    lo = np.zeros(cx.shape, dtype=np.float64)
    hi = np.ones(cx.shape, dtype=np.float64)
    for a, e, c in ((ax, ex, cx), (ay, ey, cy)):
        if e == 0.0:
            lo = np.where(np.abs(a - c) <= 0.5, lo, np.inf)
        else:
            s1 = (c - 0.5 - a) / e
            s2 = (c + 0.5 - a) / e
            lo = np.maximum(lo, np.minimum(s1, s2))
            hi = np.minimum(hi, np.maximum(s1, s2))
    meets = lo <= hi

    # Disjoint convex sets are closest at a vertex of one of them: the segment's
    # end points against the square, the square's corners against the segment.
    def point_to_square(px: float, py: float) -> _FloatArray:
        dx = np.maximum(np.abs(px - cx) - 0.5, 0.0)
        dy = np.maximum(np.abs(py - cy) - 0.5, 0.0)
        return np.hypot(dx, dy)

    dist = np.minimum(point_to_square(ax, ay), point_to_square(bx, by))
    length2 = ex * ex + ey * ey
    if length2 > 0.0:
        for sx in (-0.5, 0.5):
            for sy in (-0.5, 0.5):
                qx = cx + sx
                qy = cy + sy
                s = np.clip(((qx - ax) * ex + (qy - ay) * ey) / length2, 0.0, 1.0)
                dist = np.minimum(dist, np.hypot(ax + s * ex - qx, ay + s * ey - qy))
    return np.where(meets, 0.0, dist)


@functools.lru_cache(maxsize=16384)
def _stencil_cached(vx: int, vy: int, radius: float) -> _IntArray:
    reach = math.ceil(radius + 0.5) + 1  # no cell further than rho + 1/2 per axis can touch
    xs = np.arange(min(0, vx) - reach, max(0, vx) + reach + 1, dtype=np.int64)
    ys = np.arange(min(0, vy) - reach, max(0, vy) + reach + 1, dtype=np.int64)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    centers = np.stack([gx, gy], axis=-1).astype(np.float64)
    dist = segment_square_distance((0.0, 0.0), (float(vx), float(vy)), centers)
    touched = dist <= radius + TOUCH_TOLERANCE_CELLS
    out = np.stack([gx[touched], gy[touched]], axis=1)
    out.setflags(write=False)  # shared by every caller through the cache
    return out


def search_stencil(
    relative_velocity_cells_per_step: tuple[int, int], *, robot_radius_cells: float
) -> _IntArray:
    """Offsets of ``SO_1(v')``: cells touched by the disc moving by ``v'`` over one step.

    Args:
        relative_velocity_cells_per_step: ``v' = v_r - v_n`` (integers).
        robot_radius_cells: ``rho >= 0``.

    Returns:
        ``[S, 2]`` int64 offsets ``(dx, dy)`` from the robot's cell, read-only,
        ordered x-major. ``SO_t(v')`` is this plus ``(t - 1) v'``.
    """
    _check_radius(robot_radius_cells)
    vx, vy = relative_velocity_cells_per_step
    return _stencil_cached(int(vx), int(vy), float(robot_radius_cells))


def inflated_radius_cells(robot_radius_m: float, *, geometry: GridGeometry) -> float:
    """Radius to hand the PVO so that the disc at the centre cell covers the real robot.

    The robot's centre lies within half a cell of the centre cell's centre on
    each axis, so at most ``sqrt(2) / 2`` cells away; a disc of ``rho + sqrt(2)/2``
    centred there contains the robot wherever it is in the cell, and so does
    its swept capsule (translation commutes with the sweep). A constant
    inflation (rather than the actual offset) lets one kernel serve every cycle.
    """
    return geometry.m_to_cells(robot_radius_m) + math.sqrt(2.0) / 2.0


def _check_radius(robot_radius_cells: float) -> None:
    if not (math.isfinite(robot_radius_cells) and robot_radius_cells >= 0.0):
        raise ValueError(f"robot_radius_cells must be finite and >= 0, got {robot_radius_cells}")


# --- tables: everything that depends on geometry only ---------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class _Padded:
    """Variable-length int lists, one per bag, padded into a few buckets of equal width.

    Bag ``i`` is row ``slot[i]`` of ``tables[bucket[i]]`` (``[B_b, L_b]`` int32), padded
    with the table's pad value; ``count[i]`` is its length before padding.
    """

    tables: tuple[Tensor, ...]
    bucket: Tensor  # [NB] int64
    slot: Tensor  # [NB] int64
    count: Tensor  # [NB] int64


def _chunks_by_table(
    padded: _Padded, bags: Tensor, *, budget: int
) -> Iterator[tuple[Tensor, Tensor]]:
    """Positions into ``bags`` grouped by the padded table that holds each bag, as
    ``(table, positions)``, at most ``budget // width`` rows at a time (bounded scratch)."""
    bucket = padded.bucket.index_select(0, bags)
    order = torch.argsort(bucket, stable=True)
    counts = torch.bincount(bucket, minlength=len(padded.tables)).tolist()
    first = 0
    for table, count in zip(padded.tables, counts, strict=True):
        chosen = order[first : first + count]
        first += count
        chunk = max(1, budget // table.shape[1])
        for lo in range(0, count, chunk):
            yield table, chosen[lo : lo + chunk]


def _pad_lists(owner: _IntArray, values: _IntArray, *, num_lists: int, pad: int | None) -> _Padded:
    """Pad ``values`` grouped by ``owner`` (ascending, ``[E]``) into :class:`_Padded` buckets.

    ``pad=None`` pads each list with copies of its first value (a maximum does not
    change when one of its terms repeats); every list must then be non-empty.
    """
    length = np.bincount(owner, minlength=num_lists)
    live = length[length > 0]
    if live.size:
        quantiles = np.linspace(0.0, 1.0, _BUCKETS + 1)[1:]
        edges = np.unique(np.ceil(np.quantile(live, quantiles)).astype(np.int64))
    else:
        edges = np.ones(1, dtype=np.int64)
    bucket = np.searchsorted(edges, length, side="left")  # length <= edges[b]; empty: bucket 0
    bucket_count = np.bincount(bucket, minlength=edges.size)
    order = np.argsort(bucket, kind="stable")
    slot = np.empty(num_lists, dtype=np.int64)
    slot[order] = np.arange(num_lists) - (np.cumsum(bucket_count) - bucket_count)[bucket[order]]
    pos = np.arange(owner.size) - (np.cumsum(length) - length)[owner]
    owner_bucket = bucket[owner]
    head = np.zeros(num_lists, dtype=np.int64)
    if pad is None:
        head[owner[pos == 0]] = values[pos == 0]
    tables = []
    for b in range(edges.size):
        table = np.full((int(bucket_count[b]), max(1, int(edges[b]))), pad or 0, dtype=np.int32)
        if pad is None:
            table[slot[bucket == b]] = head[bucket == b][:, None]
        sel = owner_bucket == b
        table[slot[owner[sel]], pos[sel]] = values[sel]
        tables.append(torch.from_numpy(table))
    return _Padded(
        tables=tuple(tables),
        bucket=torch.from_numpy(bucket.astype(np.int64)),
        slot=torch.from_numpy(slot),
        count=torch.from_numpy(length.astype(np.int64)),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class _Tables:
    """Every bag ``b = u T + (t - 1)``: relative velocity ``u`` (vx-major over
    ``[-W, W]^2``, ``U = (2W + 1)^2`` of them) and step ``t``, seen three ways.

    Flat cells are ``ix * Y + iy``; ``XY`` is a zero (padding, off the grid). Look-ups
    are rows of the kernel's scratch ``stack``: ``J`` at ``[0, XY)``, the zero at
    ``XY``, then sparse-table level slot ``s >= 1`` at ``[1 + s XY, 1 + (s + 1) XY)``.
    """

    half_range: int  # W
    speed_codes: int  # (2S + 1)^2: robot velocities (vx + S) (2S + 1) + vy + S, S = W - V
    # Motions from the centre, clipped to the grid.
    cells: _Padded  # per bag, its flat cells; pad XY
    cells_box: Tensor  # [NB, 4] int64 their bounding box x0, x1, y0, y1 (empty: x1 < x0)
    lookups: _Padded  # per bag, range-maximum look-ups (stack rows); pad XY
    level_y: Tensor  # [NB] int64 highest y level its look-ups use (0: none)
    level_x: Tensor  # [NB] int64 the same along x
    inverse_offsets: Tensor  # [XY + 1] int64: cell c's bags: inverse_bags[off[c] : off[c + 1]]
    inverse_bags: Tensor  # [E] int32
    speed_code: Tensor  # [U, N] int64 code of v' + v_n, speed_codes where beyond S
    # Motions from anywhere, relative to their start, unclipped: per bag, cells as
    # dx * Y + dy and as dx, dy apart (same buckets and slots), padded with repeats
    # of the first cell, and their bounding box [NB, 4] dx0, dx1, dy0, dy1.
    offset_cell: _Padded
    offset_dx: _Padded
    offset_dy: _Padded
    offset_box: Tensor
    # Their inverse, over d with |d_x|, |d_y| <= reach, coded (d_x + reach)
    # (2 reach + 1) + d_y + reach: the bags (v', t) that hold d are entries
    # start[d] .. start[d] + upto[d, q] for those with |v'|_inf <= q.
    relative_reach: int
    relative_start: Tensor  # [D] int64
    relative_upto: Tensor  # [D, W + 1] int32
    relative_ux: Tensor  # [E'] int32 v'_x of each entry
    relative_uy: Tensor  # [E'] int32 v'_y
    relative_t: Tensor  # [E'] int64 t - 1


@dataclass(frozen=True, slots=True, kw_only=True)
class _TableKey:
    size_cells: tuple[int, int]
    max_velocity_cells_per_step: int
    robot_radius_cells: float
    horizon_steps: int
    max_robot_speed_cells_per_step: int


def _build_tables(key: _TableKey) -> _Tables:
    nx, ny = key.size_cells
    nxy = nx * ny
    horizon = key.horizon_steps
    v_max = key.max_velocity_cells_per_step
    speed = key.max_robot_speed_cells_per_step
    half = speed + v_max
    span = np.arange(-half, half + 1, dtype=np.int64)
    gx, gy = np.meshgrid(span, span, indexing="ij")
    ux, uy = gx.ravel(), gy.ravel()  # [U] relative velocities, vx-major
    stencils = [
        _stencil_cached(int(a), int(b), key.robot_radius_cells)
        for a, b in zip(ux.tolist(), uy.tolist(), strict=True)
    ]
    st_len = np.array([s.shape[0] for s in stencils], dtype=np.int64)
    st_d = np.concatenate(stencils, axis=0)  # [sum S, 2]
    # 1-D arrays throughout: numpy's fancy indexing of [E, 2] rows is ~10x slower.
    st_dx, st_dy = np.ascontiguousarray(st_d[:, 0]), np.ascontiguousarray(st_d[:, 1])

    # Every cell of every bag, relative to the motion's start.
    num_bags = ux.size * horizon
    bag_u = np.repeat(np.arange(ux.size, dtype=np.int64), horizon)
    bag_t = np.tile(np.arange(horizon, dtype=np.int64), ux.size)  # t - 1
    bag_len = st_len[bag_u]
    bag_start = np.cumsum(bag_len) - bag_len  # a bag always holds its first cell
    e_bag = np.repeat(np.arange(num_bags, dtype=np.int64), bag_len)  # [E], ascending
    e_u = bag_u[e_bag]
    st_e = (np.cumsum(st_len) - st_len)[e_u] + np.arange(e_bag.size) - bag_start[e_bag]
    dx = st_dx[st_e] + bag_t[e_bag] * ux[e_u]  # SO_t = SO_1 + (t - 1) v'
    dy = st_dy[st_e] + bag_t[e_bag] * uy[e_u]
    reach = int(max(np.abs(dx).max(), np.abs(dy).max()))
    rel_side = 2 * reach + 1
    d_code = (dx + reach) * rel_side + (dy + reach)
    norm = np.maximum(np.abs(ux), np.abs(uy))[e_u]  # |v'|_inf
    rel_order = np.lexsort((e_bag, norm, d_code))
    counts = np.bincount(d_code * (half + 1) + norm, minlength=rel_side * rel_side * (half + 1))
    upto = np.cumsum(counts.reshape(-1, half + 1), axis=1)  # [D, W + 1]
    box = [reduce.reduceat(v, bag_start) for v in (dx, dy) for reduce in (np.minimum, np.maximum)]

    # The same from the centre, clipped to the grid.
    ix, iy = dx + nx // 2, dy + ny // 2
    on_grid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    c_bag, ix, iy = e_bag[on_grid], ix[on_grid], iy[on_grid]
    flat = ix * ny + iy
    cells_box = np.tile(np.array([0, -1, 0, -1], dtype=np.int64), (num_bags, 1))
    if c_bag.size:
        firsts = np.flatnonzero(np.r_[True, c_bag[1:] != c_bag[:-1]])
        for column, (values, reduce) in enumerate(
            [(ix, np.minimum), (ix, np.maximum), (iy, np.minimum), (iy, np.maximum)]
        ):
            cells_box[c_bag[firsts], column] = reduce.reduceat(values, firsts)
    inverse_offsets = np.zeros(nxy + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=nxy), out=inverse_offsets[1:])
    # v' + v_n for every bin, as a robot velocity code (speed_codes: not a robot's).
    bin_x, bin_y = np.divmod(np.arange((2 * v_max + 1) ** 2), 2 * v_max + 1)
    robot_x = ux[:, None] + bin_x[None, :] - v_max  # [U, N]
    robot_y = uy[:, None] + bin_y[None, :] - v_max
    speed_code = np.where(
        (np.abs(robot_x) <= speed) & (np.abs(robot_y) <= speed),
        (robot_x + speed) * (2 * speed + 1) + robot_y + speed,
        (2 * speed + 1) ** 2,
    )
    lookups, level_y, level_x = _range_lookups(
        c_bag, ix, iy, wide=(np.abs(ux) > np.abs(uy))[bag_u], size_cells=key.size_cells
    )
    return _Tables(
        half_range=half,
        speed_codes=(2 * speed + 1) ** 2,
        cells=_pad_lists(c_bag, flat, num_lists=num_bags, pad=nxy),
        cells_box=torch.from_numpy(cells_box),
        lookups=lookups,
        level_y=torch.from_numpy(level_y),
        level_x=torch.from_numpy(level_x),
        inverse_offsets=torch.from_numpy(inverse_offsets),
        # stable: each cell's bags stay ascending
        inverse_bags=torch.from_numpy(c_bag[np.argsort(flat, kind="stable")].astype(np.int32)),
        speed_code=torch.from_numpy(speed_code.astype(np.int64)),
        offset_cell=_pad_lists(e_bag, dx * ny + dy, num_lists=num_bags, pad=None),
        offset_dx=_pad_lists(e_bag, dx, num_lists=num_bags, pad=None),
        offset_dy=_pad_lists(e_bag, dy, num_lists=num_bags, pad=None),
        offset_box=torch.from_numpy(np.stack(box, axis=1)),
        relative_reach=reach,
        relative_start=torch.from_numpy(np.cumsum(upto[:, -1]) - upto[:, -1]),
        relative_upto=torch.from_numpy(upto.astype(np.int32)),
        relative_ux=torch.from_numpy(ux[e_u[rel_order]].astype(np.int32)),
        relative_uy=torch.from_numpy(uy[e_u[rel_order]].astype(np.int32)),
        relative_t=torch.from_numpy(bag_t[e_bag[rel_order]]),
    )


def _padded_on(padded: _Padded, device: torch.device) -> _Padded:
    return _Padded(
        tables=tuple(table.to(device) for table in padded.tables),
        bucket=padded.bucket.to(device),
        slot=padded.slot.to(device),
        count=padded.count.to(device),
    )


def _tables_on(tables: _Tables, device: torch.device) -> _Tables:
    """``tables`` with every tensor on ``device`` (the same object on the CPU)."""
    if device.type == "cpu":
        return tables
    moved: dict[str, Any] = {}  # Tensor or _Padded, by field
    for item in fields(tables):
        value = getattr(tables, item.name)
        if isinstance(value, Tensor):
            moved[item.name] = value.to(device)
        elif isinstance(value, _Padded):
            moved[item.name] = _padded_on(value, device)
    return replace(tables, **moved)


def _range_lookups(
    bag: _IntArray,
    ix: _IntArray,
    iy: _IntArray,
    *,
    wide: npt.NDArray[np.bool_],
    size_cells: tuple[int, int],
) -> tuple[_Padded, _IntArray, _IntArray]:
    """Each bag's cells (``bag`` ascending) as range-maximum look-ups in the stack.

    A bag wider than tall (``wide``, per bag) is cut into intervals along x, one per
    grid row, else along y, one per column: fewer intervals. An interval of length
    ``L`` is ``ceil(L / w)`` look-ups of ``w = 2^min(floor(log2 L), _LEVELS)`` cells, the
    last one ending where it ends (two when ``L < 2^(_LEVELS + 1)``, overlapping).

    Returns:
        The look-ups (stack rows, pad ``XY``), and per bag the highest y and x levels.
    """
    nx, ny = size_cells
    nxy = nx * ny
    num_bags = wide.size
    e_wide = wide[bag]
    col = np.where(e_wide, iy, ix)
    pos = np.where(e_wide, ix, iy)
    srt = np.lexsort((pos, col, bag))
    s_bag, s_col, s_pos = bag[srt], col[srt], pos[srt]
    first = np.ones(s_bag.size, dtype=bool)
    first[1:] = (s_bag[1:] != s_bag[:-1]) | (s_col[1:] != s_col[:-1])
    if bool(np.any(~first[1:] & (s_pos[1:] != s_pos[:-1] + 1))):
        raise AssertionError("a search region is not one interval per column")  # convexity
    starts = np.flatnonzero(first)
    ends = np.append(starts[1:], s_bag.size) - 1
    i_bag, i_col, i_lo, i_hi = s_bag[starts], s_col[starts], s_pos[starts], s_pos[ends]
    i_len = i_hi - i_lo + 1
    i_level = np.minimum(np.floor(np.log2(i_len)).astype(np.int64), _LEVELS)
    i_width = np.left_shift(1, i_level)
    i_count = -(-i_len // i_width)
    i_wide = wide[i_bag]
    of = np.repeat(np.arange(i_bag.size, dtype=np.int64), i_count)
    j = np.arange(of.size, dtype=np.int64) - (np.cumsum(i_count) - i_count)[of]
    at = np.where(j == i_count[of] - 1, i_hi[of] - i_width[of] + 1, i_lo[of] + j * i_width[of])
    cell = np.where(i_wide[of], at * ny + i_col[of], i_col[of] * ny + at)
    slot = np.where(i_level == 0, 0, i_level + np.where(i_wide, _LEVELS, 0))[of]
    row = np.where(slot == 0, cell, 1 + slot * nxy + cell)
    level_y = np.zeros(num_bags, dtype=np.int64)
    level_x = np.zeros(num_bags, dtype=np.int64)
    np.maximum.at(level_y, i_bag[~i_wide], i_level[~i_wide])
    np.maximum.at(level_x, i_bag[i_wide], i_level[i_wide])
    return _pad_lists(i_bag[of], row, num_lists=num_bags, pad=nxy), level_y, level_x


# --- the kernel -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class CollisionTerms:
    """The PVO's intermediate terms, for diagnostics and plots.

    Attributes:
        per_object: ``(Tensor[R, T, K+1], float32)`` ``P_t(k)(v_r)``, eq. (7);
            ``k = 0`` is unknown space, ``[:, t-1]`` is step ``t``.
        step: ``(Tensor[R, T], float32)`` ``P_t(v_r)``, eq. (8).
        cumulative: ``(Tensor[R, T], float32)`` ``P_{0:t}(v_r)``, eq. (9).
        per_object_prefix: with ``exclusive_over_steps`` only, ``(Tensor[R, T, K+1])``
            ``P_{0:t}(k) = min(1, sum_n max_{s <= t} P_coll(v_r, k, v_n, s))``: one object
            with one velocity hits at one step or another, not independently at each.
        per_object_suffix: likewise ``(Tensor[R, T, K+1])`` over the steps ``s >= t``.
    """

    per_object: Tensor
    step: Tensor
    cumulative: Tensor
    per_object_prefix: Tensor | None = None
    per_object_suffix: Tensor | None = None


class PvoKernel:
    """The PVO for one grid size, ``V``, ``rho`` and ``T``, for any robot velocities.

    Its tables are built at construction for robot speeds up to
    ``max_robot_speed_cells_per_step`` per axis and indexed by relative velocity,
    so calls with any dynamic window inside that range build nothing
    (:attr:`table_builds` stays 1). Not safe to call from several threads at
    once without its lock, which :meth:`terms` takes (calls share a scratch).

    The tables are built on the CPU (numpy) and then live on ``device``, with the
    scratch; each call computes there and copies only its result back (see
    :meth:`terms`).

    Attributes:
        device: where the tables, the scratch and every call's work live.
        table_builds: how many times tables were built: 1 after construction, one
            more for each growth of the range (:meth:`reserve`).
        max_robot_speed_cells_per_step: the per-axis robot speed the tables cover.
    """

    def __init__(
        self,
        geometry: GridGeometry,
        *,
        robot_radius_cells: float,
        horizon_steps: int,
        max_robot_speed_cells_per_step: int,
        device: torch.device | str = "cpu",
    ) -> None:
        _check_radius(robot_radius_cells)
        if horizon_steps < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
        if max_robot_speed_cells_per_step < 0:
            raise ValueError(
                f"max_robot_speed_cells_per_step must be >= 0, got {max_robot_speed_cells_per_step}"
            )
        self.device = kernel_device(device)
        self.size_cells = geometry.size_cells
        self.max_velocity_cells_per_step = geometry.max_velocity_cells_per_step
        self.robot_radius_cells = float(robot_radius_cells)
        self.horizon_steps = horizon_steps
        self.max_robot_speed_cells_per_step = 0
        self.table_builds = 0
        self._lock = threading.Lock()
        bins = torch.from_numpy(geometry.velocity_bins()).to(self.device)  # [N, 2] int64
        self._bins = bins
        nx, ny = self.size_cells
        self._num_cells = nx * ny
        self._num_bins = bins.shape[0]
        # J at [0, XY), a zero at XY; the look-up levels after it are allocated by
        # the first call that uses them (see _Tables).
        self._stack = torch.zeros(1 + self._num_cells, self._num_bins, device=self.device)
        # J bin-major, each plane followed by a zero (padding and off-grid cells).
        self._planes = torch.zeros(self._num_bins, self._num_cells + 1, device=self.device)
        self._tables = self._build(max_robot_speed_cells_per_step)

    def _build(self, max_robot_speed_cells_per_step: int) -> _Tables:
        tables = _build_tables(
            _TableKey(
                size_cells=self.size_cells,
                max_velocity_cells_per_step=self.max_velocity_cells_per_step,
                robot_radius_cells=self.robot_radius_cells,
                horizon_steps=self.horizon_steps,
                max_robot_speed_cells_per_step=max_robot_speed_cells_per_step,
            )
        )
        tables = _tables_on(tables, self.device)
        self.table_builds += 1
        self.max_robot_speed_cells_per_step = max_robot_speed_cells_per_step
        return tables

    def reserve(self, max_robot_speed_cells_per_step: int) -> None:
        """Cover robot speeds up to this per axis: rebuilds the tables if beyond the range.

        For a start-up. A call to :meth:`terms` with a faster velocity than the
        range grows it too, to at least twice what it was, so that a robot that
        keeps speeding up pays for a few builds, not one per cycle.
        """
        if max_robot_speed_cells_per_step <= self.max_robot_speed_cells_per_step:
            return
        with self._lock:
            if max_robot_speed_cells_per_step > self.max_robot_speed_cells_per_step:
                self._tables = self._build(max_robot_speed_cells_per_step)

    def terms(
        self,
        occupancy: Tensor,
        velocity_pdf: Tensor,
        labels: Tensor,
        *,
        num_objects: int,
        robot_velocities: Tensor,
        robot_offsets_cells: Tensor | None = None,
        exclusive_over_steps: bool = False,
    ) -> CollisionTerms:
        """Eqs. (5)-(9); see :func:`collision_terms` for the arguments and the result.

        The grid and the candidates go to :attr:`device` (no copy where they are
        there already); the terms come back on the candidates' device, in one copy
        of ``R T (K + 1)`` floats per term.
        """
        _check_inputs(
            occupancy,
            velocity_pdf,
            labels,
            size_cells=self.size_cells,
            num_bins=self._num_bins,
            num_objects=num_objects,
            robot_velocities=robot_velocities,
            robot_offsets_cells=robot_offsets_cells,
        )
        num_r = robot_velocities.shape[0]
        horizon = self.horizon_steps
        shape = (num_r, horizon, num_objects + 1)
        reduced = {
            name: torch.zeros(shape, dtype=torch.float32, device=self.device)
            for name in _REDUCTIONS
        }
        names = _REDUCTIONS if exclusive_over_steps else _REDUCTIONS[:1]
        if num_r > 0:
            # The speed from the candidates where they are (the CPU, for the control
            # rule): no round trip from the device for one integer.
            speed = int(robot_velocities.detach().abs().max())
            if speed > self.max_robot_speed_cells_per_step:
                self.reserve(max(speed, 2 * self.max_robot_speed_cells_per_step))
            velocities = robot_velocities.detach().to(self.device, torch.int64)
            if robot_offsets_cells is None:
                offsets = torch.zeros_like(velocities)
            else:
                offsets = robot_offsets_cells.detach().to(self.device, torch.int64)
            grid = _Grid.of(
                occupancy, velocity_pdf, labels, num_objects=num_objects, device=self.device
            )
            with self._lock:
                self._fill(reduced, grid, velocities=velocities, offsets=offsets, names=names)
        for value in reduced.values():
            value.clamp_(max=1.0)
        per_object = reduced["step"]
        # log-space products keep small probabilities exact-ish in float32 and make
        # P_{0:t} non-decreasing by construction (a cumulative sum of terms <= 0).
        # (+ 0.0 turns the -0.0 of -expm1(0) into 0.0.)
        log_free = torch.log1p(-per_object).sum(dim=-1)  # [R, T] log(1 - P_t)
        step = torch.expm1(log_free).neg_().add_(0.0)
        cumulative = torch.expm1(torch.cumsum(log_free, dim=1)).neg_().add_(0.0)
        # Back where the candidates are (a no-op on the CPU): the control rule sorts
        # and picks them there.
        home = robot_velocities.device
        if exclusive_over_steps:
            return CollisionTerms(
                per_object=per_object.to(home),
                step=step.to(home),
                cumulative=cumulative.to(home),
                per_object_prefix=reduced["prefix"].to(home),
                per_object_suffix=reduced["suffix"].to(home),
            )
        return CollisionTerms(
            per_object=per_object.to(home), step=step.to(home), cumulative=cumulative.to(home)
        )

    # --- one call -----------------------------------------------------------------

    def _fill(
        self,
        reduced: dict[str, Tensor],
        grid: _Grid,
        *,
        velocities: Tensor,
        offsets: Tensor,
        names: tuple[str, ...],
    ) -> None:
        """Write eq. (7)'s terms, ``[R, T, K+1]`` per reduction, into ``reduced``."""
        from_centre = ~(offsets != 0).any(dim=1)
        rows_centre = torch.nonzero(from_centre).squeeze(1)
        rows_offset = torch.nonzero(~from_centre).squeeze(1)
        centre = self._centre_plan(grid, velocities[rows_centre]) if rows_centre.numel() else None
        if grid.has_unknown:
            weight = grid.occupancy * grid.unknown  # [XY]: J on label 0
            if rows_offset.numel() or (centre is not None and not centre.by_bag):
                torch.mul(grid.velocity_pdf, weight, out=self._planes[:, : self._num_cells])
            if centre is not None and centre.by_bag:
                # cell-major: a bag's cells are whole rows, every bin at once
                torch.mul(
                    grid.velocity_pdf.t(), weight[:, None], out=self._stack[: self._num_cells]
                )
        parts = []
        if centre is not None:
            parts.append((rows_centre, self._from_centre(grid, centre, names=names)))
        if rows_offset.numel():
            parts.append(
                (
                    rows_offset,
                    self._from_offsets(
                        grid, velocities[rows_offset], offsets[rows_offset], names=names
                    ),
                )
            )
        for rows, (unknown, objects) in parts:
            for name in names:
                out = reduced[name]
                out[rows, :, 0] = unknown[name]  # [rows, T]
                if grid.present.numel():
                    block = torch.zeros(
                        rows.numel(), self.horizon_steps, grid.num_objects, device=self.device
                    )
                    block[:, :, grid.present - 1] = objects[name]  # [rows, T, Kp]
                    out[rows, :, 1:] = block

    def _centre_plan(self, grid: _Grid, velocities: Tensor) -> _CentrePlan:
        """Which bags motions from the centre need, and how to take their maxima."""
        tables = self._tables
        horizon = self.horizon_steps
        speed = self.max_robot_speed_cells_per_step
        half = tables.half_range
        side = 2 * half + 1
        # Distinct velocities only: repeated rows (a window and a standing robot) share.
        code = (velocities[:, 0] + speed) * (2 * speed + 1) + (velocities[:, 1] + speed)
        codes, row_of = torch.unique(code, return_inverse=True)
        vx = codes // (2 * speed + 1) - speed
        vy = codes % (2 * speed + 1) - speed
        rel_code = (vx[:, None] - self._bins[None, :, 0] + half) * side + (
            vy[:, None] - self._bins[None, :, 1] + half
        )  # [Rv, N] v' = v_r - v_n
        uses = torch.bincount(rel_code.reshape(-1), minlength=side * side)  # rows per v'
        needed_u = torch.nonzero(uses).squeeze(1)  # [Nu]
        position = torch.full((side * side,), -1, dtype=torch.int64, device=self.device)
        position[needed_u] = torch.arange(needed_u.numel(), device=self.device)
        steps = torch.arange(horizon, device=self.device)
        bags = (needed_u[:, None] * horizon + steps).view(-1)  # [Nu * T]
        # Bags that hold no unknown cell have maxima 0: skipped, exactly.
        if grid.has_unknown:
            box = tables.cells_box.index_select(0, bags)
            live = _box_count(grid.unknown_sat, box, size_cells=self.size_cells) > 0
        else:
            live = torch.zeros(bags.numel(), dtype=torch.bool, device=self.device)
        live_bags = bags[live]
        # Cost of each way (ns): per cell of every row, or per float of every bag
        # look-up plus the level passes and a transposed J. Speed only: both ways
        # give the same maxima.
        rows_per_bag = uses.index_select(0, live_bags // horizon)
        by_row_ns = _NS_PER_ROW_CELL * float(
            (rows_per_bag * tables.cells.count.index_select(0, live_bags)).sum()
        )
        level_y = int(tables.level_y.index_select(0, live_bags).max()) if live_bags.numel() else 0
        level_x = int(tables.level_x.index_select(0, live_bags).max()) if live_bags.numel() else 0
        dense = self._num_cells * self._num_bins
        by_bag_ns = (
            _NS_PER_LOOKUP_FLOAT
            * self._num_bins
            * float(tables.lookups.count.index_select(0, live_bags).sum())
            + _NS_PER_LEVEL_FLOAT * dense * (level_y + level_x)
            + _NS_PER_TRANSPOSED_FLOAT * dense
        )
        return _CentrePlan(
            codes=codes,
            row_of=row_of,
            rel_code=rel_code,
            needed_u=needed_u,
            position=position,
            bags=bags,
            live=live,
            by_bag=by_bag_ns < by_row_ns,
            level_y=level_y,
            level_x=level_x,
        )

    def _from_centre(
        self, grid: _Grid, plan: _CentrePlan, *, names: tuple[str, ...]
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Terms of motions from the centre: bags looked up by relative velocity.

        Returns:
            Per reduction, unknown space ``(Tensor[R, T])`` and objects ``(Tensor[R, T, Kp])``.
        """
        horizon = self.horizon_steps
        num_n = self._num_bins
        num_v = plan.codes.numel()
        steps = torch.arange(horizon, device=self.device)
        unknown_max = torch.zeros(num_v, num_n, horizon, device=self.device)
        live = torch.nonzero(plan.live).squeeze(1)
        if live.numel() and plan.by_bag:
            self._build_levels(level_y=plan.level_y, level_x=plan.level_x)
            # [Nu * T, N] eq. (6), every bin
            g = torch.zeros(plan.bags.numel(), num_n, device=self.device)
            self._bag_maxima(plan.bags.index_select(0, live), out=g, rows=live)
            g_row = plan.position.index_select(0, plan.rel_code.view(-1)).view(num_v, num_n)
            bin_index = torch.arange(num_n, device=self.device)[:, None]
            index = (g_row[:, :, None] * horizon + steps) * num_n + bin_index
            unknown_max = g.view(-1).index_select(0, index.view(-1)).view(num_v, num_n, horizon)
        elif live.numel():
            # rows (n, v, t): consecutive rows read one plane of J
            g_row = plan.position.index_select(0, plan.rel_code.t().reshape(-1))  # [N * Rv]
            row_live = plan.live.view(-1, horizon).index_select(0, g_row).view(-1)
            rows = torch.nonzero(row_live).squeeze(1)  # into [N, Rv, T]
            bags = plan.bags.view(-1, horizon).index_select(0, g_row).view(-1).index_select(0, rows)
            bins = torch.arange(num_n, device=self.device).repeat_interleave(num_v * horizon)
            bins = bins.index_select(0, rows)
            flat = torch.zeros(num_n * num_v * horizon, device=self.device)
            flat[rows] = self._row_maxima(bags, bins)
            unknown_max = flat.view(num_n, num_v, horizon).transpose(0, 1)
        unknown = _reduce_bins(unknown_max, bin_dim=1, names=names)  # eq. (7): [Rv, T]
        objects = self._objects_from_centre(grid, plan, names=names)  # [Kp, Rv, T]
        return (
            {name: value.index_select(0, plan.row_of) for name, value in unknown.items()},
            {
                name: value.permute(1, 2, 0).index_select(0, plan.row_of)
                for name, value in objects.items()
            },
        )

    def _objects_from_centre(
        self, grid: _Grid, plan: _CentrePlan, *, names: tuple[str, ...]
    ) -> dict[str, Tensor]:
        """Eqs. (6)-(7) for objects 1..K from the cell side, ``(Tensor[Kp, Rv, T])`` per name."""
        tables = self._tables
        horizon = self.horizon_steps
        num_n = self._num_bins
        num_v = plan.codes.numel()
        num_present = grid.present.numel()
        zeros = {
            name: torch.zeros(num_present, num_v, horizon, device=self.device) for name in names
        }
        cells = grid.object_cells
        if cells.numel() == 0:
            return zeros
        # Every (bag, object cell) with the cell in the bag: the inverse table's entries.
        start = tables.inverse_offsets.index_select(0, cells)
        count = tables.inverse_offsets.index_select(0, cells + 1) - start
        of_cell = torch.repeat_interleave(count)  # [E] index into cells
        entry = (start - (torch.cumsum(count, 0) - count)).index_select(0, of_cell)
        entry += torch.arange(of_cell.numel(), device=self.device)
        bag = tables.inverse_bags.index_select(0, entry)
        bag_row = torch.full(
            (tables.lookups.count.numel(),), -1, dtype=torch.int64, device=self.device
        )
        # bag -> (position, t) row
        bag_row[plan.bags] = torch.arange(plan.bags.numel(), device=self.device)
        g_row = bag_row.index_select(0, bag)
        keep = g_row >= 0  # bags of the relative velocities this call needs
        if not bool(keep.any()):
            return zeros
        of_cell = of_cell[keep]
        key = g_row[keep] * num_present + grid.object_compact.index_select(0, of_cell)
        keys, group = torch.unique(key, return_inverse=True)  # (bag, object) pairs
        h = torch.zeros(keys.numel(), num_n, device=self.device)
        h.scatter_reduce_(  # eq. (6) per (bag, object), every bin at once
            0, group[:, None].expand(-1, num_n), grid.object_j.index_select(0, of_cell), "amax"
        )
        g_row, k = keys // num_present, keys % num_present
        t = (g_row % horizon)[:, None]
        # The rows (v' + v_n, n, t) that read each pair's bin n; those that are no
        # candidate of this call go to a spare row, num_v, dropped at the end.
        lut = torch.full((tables.speed_codes + 1,), num_v, dtype=torch.int64, device=self.device)
        lut[plan.codes] = torch.arange(num_v, device=self.device)
        u = plan.needed_u.index_select(0, g_row // horizon)
        r = lut.index_select(0, tables.speed_code.index_select(0, u).view(-1)).view(-1, num_n)
        if names == ("step",):
            # Sum over bins straight away: each (object, row, step) adds its bins' maxima.
            out = torch.zeros(num_present * (num_v + 1) * horizon, device=self.device)
            out.index_add_(0, ((k[:, None] * (num_v + 1) + r) * horizon + t).view(-1), h.view(-1))
            return {"step": out.view(num_present, num_v + 1, horizon)[:, :num_v]}
        bins = torch.arange(num_n, device=self.device)
        target = ((bins * num_present + k[:, None]) * (num_v + 1) + r) * horizon + t
        maxima = torch.zeros(num_n * num_present * (num_v + 1) * horizon, device=self.device)
        maxima.index_put_((target.view(-1),), h.view(-1))  # one source per row but the spare
        reduced = _reduce_bins(
            maxima.view(num_n, num_present, num_v + 1, horizon), bin_dim=0, names=names
        )
        return {name: value[:, :num_v] for name, value in reduced.items()}

    def _row_maxima(self, bags: Tensor, bins: Tensor) -> Tensor:
        """``max_{o in bag} J_n(o)`` per row ``(bag, n)``, ``(Tensor[rows])``, from J's planes."""
        padded = self._tables.cells
        planes = self._planes.view(-1)
        stride = self._num_cells + 1
        out = torch.empty(bags.numel(), device=self.device)
        slot = padded.slot.index_select(0, bags)
        for table, part in _chunks_by_table(padded, bags, budget=_CHUNK_CELLS):
            plane = (bins.index_select(0, part) * stride).to(torch.int32)
            index = table.index_select(0, slot.index_select(0, part))
            index += plane[:, None]
            values = planes.index_select(0, index.view(-1)).view(index.shape)
            out.index_copy_(0, part, values.amax(dim=1))
        return out

    def _bag_maxima(self, bags: Tensor, *, out: Tensor, rows: Tensor) -> None:
        """``max_{o in bag} J(o, :)`` of each bag, from range look-ups, into row ``rows[i]``
        of ``out (Tensor[., N])``."""
        padded = self._tables.lookups
        slot = padded.slot.index_select(0, bags)
        for table, part in _chunks_by_table(padded, bags, budget=_CHUNK_LOOKUPS):
            width = table.shape[1]
            index = table.index_select(0, slot.index_select(0, part)).view(-1)
            values = self._stack.index_select(0, index).view(part.numel(), width, -1)
            out.index_copy_(0, rows.index_select(0, part), values.amax(dim=1))

    def _build_levels(self, *, level_y: int, level_x: int) -> None:
        """Sparse tables of J: slot ``k`` (y) / ``L + k`` (x) holds ``2^k``-cell maxima."""
        if level_y + level_x == 0:
            return
        nx, ny = self.size_cells
        rows = 1 + (1 + 2 * _LEVELS) * self._num_cells
        if self._stack.shape[0] < rows:
            stack = torch.zeros(rows, self._num_bins, device=self.device)
            stack[: self._stack.shape[0]] = self._stack
            self._stack = stack
        base = self._stack[: self._num_cells].view(nx, ny, -1)
        upper = self._stack[self._num_cells + 1 :].view(2 * _LEVELS, nx, ny, -1)
        for levels, first_slot, axis, extent in (
            (level_y, 1, 1, ny),
            (level_x, 1 + _LEVELS, 0, nx),
        ):
            source = base
            for k in range(1, levels + 1):
                half, width = 1 << (k - 1), 1 << k
                valid = extent - width + 1  # starts whose 2^k cells lie on the grid
                dest = upper[first_slot + k - 2]
                torch.maximum(
                    source.narrow(axis, 0, valid),
                    source.narrow(axis, half, valid),
                    out=dest.narrow(axis, 0, valid),
                )
                source = dest

    def _shifted_cells(
        self, rows: Tensor, *, bag: Tensor, start_x: Tensor, start_y: Tensor, inside: Tensor
    ) -> Iterator[tuple[Tensor, Tensor]]:
        """The cells of each row's bag shifted to its start, chunk by chunk.

        Yields:
            ``(part, cell)``: rows ``[P]`` and their cells ``(Tensor[P, L], int32)``, flat
            on the grid, ``XY`` where a cell is off it (or a repeat of an earlier cell).
        """
        nx, ny = self.size_cells
        tables = self._tables
        padded = tables.offset_cell
        key = padded.bucket.index_select(0, bag.index_select(0, rows)) * 2
        key += inside.index_select(0, rows).long()  # (bucket, on the grid whole)
        order = rows.index_select(0, torch.argsort(key, stable=True))
        counts = torch.bincount(key, minlength=2 * len(padded.tables)).tolist()
        first = 0
        for group, count in enumerate(counts):
            chosen = order[first : first + count]
            first += count
            b, unclipped = divmod(group, 2)
            chunk = max(1, _CHUNK_CELLS // padded.tables[b].shape[1])
            for lo in range(0, count, chunk):
                part = chosen[lo : lo + chunk]
                slot = padded.slot.index_select(0, bag.index_select(0, part))
                sx = start_x.index_select(0, part).to(torch.int32)
                sy = start_y.index_select(0, part).to(torch.int32)
                if unclipped:
                    cell = padded.tables[b].index_select(0, slot) + (sx * ny + sy)[:, None]
                else:
                    ix = tables.offset_dx.tables[b].index_select(0, slot) + sx[:, None]
                    iy = tables.offset_dy.tables[b].index_select(0, slot) + sy[:, None]
                    on_grid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
                    cell = torch.where(on_grid, ix * ny + iy, nx * ny)
                yield part, cell

    def _from_offsets(
        self,
        grid: _Grid,
        velocities: Tensor,
        offsets: Tensor,
        *,
        names: tuple[str, ...],
    ) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Terms of motions that start at an offset: unknown space per row, over the bag
        shifted to the start (and clipped), objects from the cell side.

        Returns:
            Per reduction, unknown space ``(Tensor[R, T])`` and objects ``(Tensor[R, T, Kp])``.
        """
        tables = self._tables
        nx, ny = self.size_cells
        nxy = self._num_cells
        horizon = self.horizon_steps
        num_n = self._num_bins
        num_r = velocities.shape[0]
        half = tables.half_range
        side = 2 * half + 1
        rel_code = (velocities[:, None, 0] - self._bins[None, :, 0] + half) * side + (
            velocities[:, None, 1] - self._bins[None, :, 1] + half
        )  # [R, N] v' = v_r - v_n
        steps = torch.arange(horizon, device=self.device)
        bag = (rel_code[:, :, None] * horizon + steps).view(-1)  # rows (r, n, t)
        per_r = num_n * horizon
        start_x = (offsets[:, 0] + nx // 2).repeat_interleave(per_r)  # [R * N * T]
        start_y = (offsets[:, 1] + ny // 2).repeat_interleave(per_r)
        box = tables.offset_box.index_select(0, bag)  # [rows, 4]
        box = box + torch.stack([start_x, start_x, start_y, start_y], dim=1)  # on the grid
        inside = (box[:, 0] >= 0) & (box[:, 1] < nx) & (box[:, 2] >= 0) & (box[:, 3] < ny)
        num_present = grid.present.numel()
        unknown_max = torch.zeros(num_r * per_r, device=self.device)
        object_max = torch.zeros(num_n * num_present * num_r * horizon, device=self.device)
        shifted = functools.partial(
            self._shifted_cells, bag=bag, start_x=start_x, start_y=start_y, inside=inside
        )
        # Rows whose box holds no unknown cell have maxima 0: skipped, exactly.
        if grid.has_unknown:
            wanted = _box_count(grid.unknown_sat, box, size_cells=self.size_cells) > 0
            plane = (torch.arange(num_n, device=self.device) * (nxy + 1)).to(torch.int32)
            planes = self._planes.view(-1)
            for part, cell in shifted(torch.nonzero(wanted).squeeze(1)):
                n = (part // horizon) % num_n
                j = planes.index_select(0, (cell + plane.index_select(0, n)[:, None]).view(-1))
                unknown_max[part] = j.view(cell.shape).amax(dim=1)  # eq. (6)
        if num_present:
            self._objects_from_offsets(
                grid, velocities, offsets, out=object_max.view(num_n, num_present, num_r, horizon)
            )
        unknown = _reduce_bins(unknown_max.view(num_r, num_n, horizon), bin_dim=1, names=names)
        objects = _reduce_bins(
            object_max.view(num_n, num_present, num_r, horizon), bin_dim=0, names=names
        )
        return unknown, {name: value.permute(1, 2, 0) for name, value in objects.items()}

    def _objects_from_offsets(
        self, grid: _Grid, velocities: Tensor, offsets: Tensor, *, out: Tensor
    ) -> None:
        """Eq. (6) for objects, motions from anywhere, from the cell side, into
        ``out (Tensor[N, Kp, R, T])``: per (motion, object cell), the bags that hold the
        cell relative to the motion's start."""
        tables = self._tables
        horizon = self.horizon_steps
        num_n = self._num_bins
        num_r = velocities.shape[0]
        cells = grid.object_cells
        nx, ny = self.size_cells
        reach = tables.relative_reach
        rel_side = 2 * reach + 1
        # (motion, cell) pairs within reach: d = cell - centre - start
        d_x = (cells // ny - nx // 2)[None, :] - offsets[:, 0:1]  # [R, m]
        d_y = (cells % ny - ny // 2)[None, :] - offsets[:, 1:2]
        pair = torch.nonzero((d_x.abs() <= reach) & (d_y.abs() <= reach))  # [P, 2] (r, cell)
        if pair.numel() == 0:
            return
        r, c = pair[:, 0], pair[:, 1]
        d_code = (d_x[r, c] + reach) * rel_side + (d_y[r, c] + reach)
        # Only bags of v' = v_r - v_n can matter: |v'|_inf <= |v_r|_inf + V.
        v_max = self.max_velocity_cells_per_step
        norm = (velocities.abs().amax(dim=1) + v_max).clamp(max=tables.half_range)
        count = (
            tables.relative_upto.view(-1)
            .index_select(0, d_code * (tables.half_range + 1) + norm.index_select(0, r))
            .long()
        )
        of_pair = torch.repeat_interleave(count)  # [E] index into pairs
        start = tables.relative_start.index_select(0, d_code) - (torch.cumsum(count, 0) - count)
        entry = start.index_select(0, of_pair) + torch.arange(of_pair.numel(), device=self.device)
        u_x = tables.relative_ux.index_select(0, entry)
        u_y = tables.relative_uy.index_select(0, entry)
        t = tables.relative_t.index_select(0, entry)
        side_n = 2 * v_max + 1
        if velocities.any():
            r_e = r.index_select(0, of_pair)
            bin_x = velocities[:, 0].index_select(0, r_e) - u_x  # v_n = v_r - v'
            bin_y = velocities[:, 1].index_select(0, r_e) - u_y
            keep = torch.nonzero((bin_x.abs() <= v_max) & (bin_y.abs() <= v_max)).squeeze(1)
            of_pair, r_e, t = of_pair[keep], r_e[keep], t[keep]
            n = (bin_x[keep] + v_max) * side_n + bin_y[keep] + v_max
        else:
            # Standing motions: every entry up to |v'|_inf <= V is some v_n = -v'.
            r_e = r.index_select(0, of_pair)
            n = (v_max - u_x).long() * side_n + (v_max - u_y).long()
        c_e = c.index_select(0, of_pair)
        value = grid.object_j.view(-1).index_select(0, c_e * num_n + n)
        k = grid.object_compact.index_select(0, c_e)
        num_present = out.shape[1]
        target = ((n * num_present + k) * num_r + r_e) * horizon + t
        out.view(-1).scatter_reduce_(0, target, value, reduce="amax")


@dataclass(frozen=True, slots=True, kw_only=True)
class _CentrePlan:
    """One call's motions from the centre: distinct velocities and the bags they need."""

    codes: Tensor  # [Rv] distinct robot velocities, (vx + S) (2S + 1) + vy + S
    row_of: Tensor  # [R] index into codes of each row
    rel_code: Tensor  # [Rv, N] relative velocity u of (v_r, n)
    needed_u: Tensor  # [Nu] relative velocities used, ascending
    position: Tensor  # [U] index into needed_u, -1 if unused
    bags: Tensor  # [Nu * T] their bags, (position, t) order
    live: Tensor  # [Nu * T] bool: the bag holds unknown cells
    by_bag: bool  # unknown space by bag look-ups (else cell by cell per row)
    level_y: int  # look-up levels the bags use
    level_x: int


@dataclass(frozen=True, slots=True, kw_only=True)
class _Grid:
    """One call's grid, flattened, with what every part of the call needs of it."""

    occupancy: Tensor  # [XY] float32
    velocity_pdf: Tensor  # [N, XY] float32
    unknown: Tensor  # [XY] bool, label 0
    has_unknown: bool
    # [(X + 1) * (Y + 1)] int64 summed-area table of unknown cells (see _box_count): a
    # search region that holds none has maxima 0 there and is skipped.
    unknown_sat: Tensor
    num_objects: int
    present: Tensor  # [Kp] int64 labels 1..K that occur
    object_cells: Tensor  # [m] int64 cells of objects 1..K
    object_compact: Tensor  # [m] int64 their index into present
    object_j: Tensor  # [m, N] float32 J(o, :) of those cells

    @staticmethod
    def of(
        occupancy: Tensor,
        velocity_pdf: Tensor,
        labels: Tensor,
        *,
        num_objects: int,
        device: torch.device,
    ) -> _Grid:
        num_n = velocity_pdf.shape[0]
        # One copy each to the kernel's device, none where the grid is there already.
        occ = occupancy.detach().to(device, torch.float32).reshape(-1)
        vel = velocity_pdf.detach().to(device, torch.float32).reshape(num_n, -1)
        lab = labels.detach().to(device, torch.int64).reshape(-1)
        cells = torch.nonzero((lab >= 1) & (lab <= num_objects)).squeeze(1)
        cell_label = lab.index_select(0, cells)
        present_mask = torch.bincount(cell_label, minlength=num_objects + 1) > 0
        present_mask[0] = False
        compact = torch.cumsum(present_mask, dim=0) - 1  # label -> index into present
        # index_select rather than advanced indexing: several times faster on CPU.
        object_j = (vel.index_select(1, cells) * occ.index_select(0, cells)[None, :]).t()
        unknown = lab == LABEL_UNKNOWN
        return _Grid(
            occupancy=occ,
            velocity_pdf=vel,
            unknown=unknown,
            has_unknown=bool(unknown.any()),
            unknown_sat=_summed_area(unknown.view(labels.shape)),
            num_objects=num_objects,
            present=torch.nonzero(present_mask).squeeze(1),
            object_cells=cells,
            object_compact=compact.index_select(0, cell_label),
            object_j=object_j.contiguous(),
        )


def _summed_area(mask: Tensor) -> Tensor:
    """``S[i, j]`` = cells of ``mask [X, Y]`` in ``[0, i) x [0, j)``, flat ``[(X+1) (Y+1)]``."""
    nx, ny = mask.shape
    sat = torch.zeros(nx + 1, ny + 1, dtype=torch.int64, device=mask.device)
    sat[1:, 1:] = mask.to(torch.int64).cumsum(0).cumsum(1)
    return sat.view(-1)


def _box_count(sat: Tensor, box: Tensor, *, size_cells: tuple[int, int]) -> Tensor:
    """Cells that ``sat`` counts in each box ``[..., 4]`` (x0, x1, y0, y1 inclusive, may
    reach off the grid), ``(Tensor[...], int64)``."""
    nx, ny = size_cells
    x0, x1 = box[..., 0].clamp(0, nx), (box[..., 1] + 1).clamp(0, nx)
    y0, y1 = box[..., 2].clamp(0, ny), (box[..., 3] + 1).clamp(0, ny)
    w = ny + 1
    return (
        sat.index_select(0, (x1 * w + y1).view(-1))
        - sat.index_select(0, (x0 * w + y1).view(-1))
        - sat.index_select(0, (x1 * w + y0).view(-1))
        + sat.index_select(0, (x0 * w + y0).view(-1))
    ).view(x0.shape)


def _check_inputs(
    occupancy: Tensor,
    velocity_pdf: Tensor,
    labels: Tensor,
    *,
    size_cells: tuple[int, int],
    num_bins: int,
    num_objects: int,
    robot_velocities: Tensor,
    robot_offsets_cells: Tensor | None,
) -> None:
    nx, ny = size_cells
    if tuple(occupancy.shape) != (nx, ny):
        raise ValueError(f"occupancy shape {tuple(occupancy.shape)} != {(nx, ny)}")
    if tuple(velocity_pdf.shape) != (num_bins, nx, ny):
        raise ValueError(f"velocity_pdf shape {tuple(velocity_pdf.shape)} != {(num_bins, nx, ny)}")
    if tuple(labels.shape) != (nx, ny):
        raise ValueError(f"labels shape {tuple(labels.shape)} != {(nx, ny)}")
    if not occupancy.device == velocity_pdf.device == labels.device:
        raise ValueError(
            f"the grid's tensors must share a device: occupancy on {occupancy.device}, "
            f"velocity_pdf on {velocity_pdf.device}, labels on {labels.device}"
        )
    if robot_velocities.dim() != 2 or robot_velocities.shape[1] != 2:
        raise ValueError(f"robot_velocities must be [R, 2], got {tuple(robot_velocities.shape)}")
    if robot_offsets_cells is not None and tuple(robot_offsets_cells.shape) != tuple(
        robot_velocities.shape
    ):
        raise ValueError(
            f"robot_offsets_cells must be [R, 2] like robot_velocities "
            f"{tuple(robot_velocities.shape)}, got {tuple(robot_offsets_cells.shape)}"
        )
    if num_objects < 0:
        raise ValueError(f"num_objects must be >= 0, got {num_objects}")
    if labels.numel() and (int(labels.min()) < -1 or int(labels.max()) > num_objects + 1):
        raise ValueError(
            f"labels must lie in [-1, {num_objects + 1}] (free, unknown, 1..K, robot), "
            f"got [{int(labels.min())}, {int(labels.max())}]"
        )


# --- the PVO --------------------------------------------------------------------------


def kernel_device(device: torch.device | str) -> torch.device:
    """``device`` as kernels are keyed, the way tensors on it report it: ``cuda`` with
    the current CUDA device's index (``cuda:0``), ``cpu`` without one."""
    resolved = torch.device(device)
    if resolved.type == "cpu":
        return torch.device("cpu")
    if resolved.type == "cuda" and resolved.index is None:
        return torch.device("cuda", torch.cuda.current_device())
    return resolved


_KernelKey = tuple[tuple[int, int], int, float, int, torch.device]


class _KernelCache:
    """The last :data:`KERNEL_CACHE_SIZE` kernels, by (grid size, V, rho, T, device)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._kernels: OrderedDict[_KernelKey, PvoKernel] = OrderedDict()

    def get(
        self,
        geometry: GridGeometry,
        *,
        robot_radius_cells: float,
        horizon_steps: int,
        max_robot_speed_cells_per_step: int,
        first_speed_cells_per_step: int = 0,
        device: torch.device | str = "cpu",
    ) -> PvoKernel:
        """The kernel for this key, covering ``max_robot_speed_cells_per_step``; a new one
        also covers ``first_speed_cells_per_step`` (the first call's velocities)."""
        on = kernel_device(device)
        key = (
            geometry.size_cells,
            geometry.max_velocity_cells_per_step,
            float(robot_radius_cells),
            horizon_steps,
            on,
        )
        with self._lock:
            kernel = self._kernels.get(key)
            if kernel is None:
                kernel = PvoKernel(
                    geometry,
                    robot_radius_cells=robot_radius_cells,
                    horizon_steps=horizon_steps,
                    max_robot_speed_cells_per_step=max(
                        max_robot_speed_cells_per_step,
                        first_speed_cells_per_step,
                        _DEFAULT_SPEED_FACTOR * geometry.max_velocity_cells_per_step,
                    ),
                    device=on,
                )
                self._kernels[key] = kernel
                while len(self._kernels) > KERNEL_CACHE_SIZE:
                    self._kernels.popitem(last=False)
            self._kernels.move_to_end(key)
        kernel.reserve(max_robot_speed_cells_per_step)
        return kernel

    def clear(self) -> None:
        with self._lock:
            self._kernels.clear()


_kernels = _KernelCache()


def clear_caches() -> None:
    """Forget every kernel and stencil built so far: the next call starts cold, as a
    node's first does (for benchmarks of that first call)."""
    _kernels.clear()
    _stencil_cached.cache_clear()


def kernel_for(
    geometry: GridGeometry,
    *,
    robot_radius_cells: float,
    horizon_steps: int,
    max_robot_speed_cells_per_step: int = 0,
    device: torch.device | str = "cpu",
) -> PvoKernel:
    """The kernel that :func:`collision_terms` uses for this grid, ``rho`` and ``T``, on
    ``device`` (the device of the grids it will be given).

    Built on first use for robot speeds up to ``max(2 V, max_robot_speed_cells_per_step)``
    per axis, and grown to the latter if it was built for less. A node passes its
    top speed at start-up, so that no planning cycle ever builds tables.
    """
    _check_radius(robot_radius_cells)
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    return _kernels.get(
        geometry,
        robot_radius_cells=robot_radius_cells,
        horizon_steps=horizon_steps,
        max_robot_speed_cells_per_step=max_robot_speed_cells_per_step,
        device=device,
    )


def prepare_plan(
    geometry: GridGeometry,
    *,
    robot_velocities: Tensor,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets_cells: Tensor | None = None,
    device: torch.device | str = "cpu",
) -> None:
    """Build the tables that later calls with these velocities (or slower ones) use.

    For a node's start-up: pass every velocity the robot can reach (or the
    corners of its range), and the device its grids will be on. Offsets need no
    tables; ``robot_offsets_cells`` is accepted for symmetry with
    :func:`collision_terms` and ignored.
    """
    del robot_offsets_cells
    kernel_for(
        geometry,
        robot_radius_cells=robot_radius_cells,
        horizon_steps=horizon_steps,
        max_robot_speed_cells_per_step=(
            int(robot_velocities.detach().abs().max()) if robot_velocities.numel() else 0
        ),
        device=device,
    )


def collision_terms(
    occupancy: Tensor,
    velocity_pdf: Tensor,
    labels: Tensor,
    *,
    num_objects: int,
    geometry: GridGeometry,
    robot_velocities: Tensor,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets_cells: Tensor | None = None,
    exclusive_over_steps: bool = False,
) -> CollisionTerms:
    """Per-object, per-step and cumulative collision probabilities, eqs. (5)-(9).

    Args:
        occupancy: ``(Tensor[X, Y], float32)`` ``P_o(Occ)``.
        velocity_pdf: ``(Tensor[N, X, Y], float32)`` ``P_o(v_n)``, bins as
            :meth:`GridGeometry.velocity_bins`.
        labels: ``(Tensor[X, Y], int64)`` -1 free, 0 unknown, 1..K objects,
            K+1 robot; free and robot cells are ignored.
        num_objects: ``K``.
        geometry: the grid's geometry.
        robot_velocities: ``(Tensor[R, 2], int64)`` candidate ``(vx, vy)`` in
            cells per step, world frame.
        horizon_steps: ``T >= 1``.
        robot_radius_cells: ``rho``, already inflated by the caller.
        robot_offsets_cells: ``(Tensor[R, 2], int64)`` where each motion starts,
            relative to the centre cell (default: all at the centre). Motion ``r``
            sweeps ``s_r + [(t-1) v_r, t v_r]``: a robot standing at ``s_r`` is
            ``v_r = 0`` with offset ``s_r`` (the control rule's stopping points).
        exclusive_over_steps: also return the per-object terms over step ranges
            in which an (object, velocity) hypothesis counts once (see
            :class:`CollisionTerms`); eq. (9) compounds it at every step, as if a
            hidden obstacle could hit at step 3 independently of step 4.

    The work is done on the grid's device, by the kernel kept for it; the terms
    come back on the device of ``robot_velocities`` (the control rule's candidates
    are on the CPU, where it sorts them: one copy of the terms per call).

    Returns:
        The terms for ``t = 1..T``.
    """
    _check_radius(robot_radius_cells)
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    kernel = _kernels.get(
        geometry,
        robot_radius_cells=robot_radius_cells,
        horizon_steps=horizon_steps,
        max_robot_speed_cells_per_step=0,
        # a first call builds what it needs at once (later ones grow geometrically)
        first_speed_cells_per_step=(
            int(robot_velocities.detach().abs().max()) if robot_velocities.numel() else 0
        ),
        device=occupancy.device,
    )
    return kernel.terms(
        occupancy,
        velocity_pdf,
        labels,
        num_objects=num_objects,
        robot_velocities=robot_velocities,
        robot_offsets_cells=robot_offsets_cells,
        exclusive_over_steps=exclusive_over_steps,
    )


def collision_probability(
    occupancy: Tensor,
    velocity_pdf: Tensor,
    labels: Tensor,
    *,
    num_objects: int,
    geometry: GridGeometry,
    robot_velocities: Tensor,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets_cells: Tensor | None = None,
) -> Tensor:
    """``P_{0:t}(v_r)`` for ``t = 1..T``, ``(Tensor[R, T], float32)``.

    See :func:`collision_terms` for the arguments.
    """
    return collision_terms(
        occupancy,
        velocity_pdf,
        labels,
        num_objects=num_objects,
        geometry=geometry,
        robot_velocities=robot_velocities,
        horizon_steps=horizon_steps,
        robot_radius_cells=robot_radius_cells,
        robot_offsets_cells=robot_offsets_cells,
    ).cumulative


_REDUCTIONS = ("step", "prefix", "suffix")


def _reduce_bins(maxima: Tensor, *, bin_dim: int, names: tuple[str, ...]) -> dict[str, Tensor]:
    """Eq. (7) over the bins of per-(bin, step) maxima (step on the last axis).

    ``step`` sums each step's maxima; ``prefix`` / ``suffix`` first take, per bin,
    the running maximum over steps ``<= t`` / ``>= t``.
    """
    out = {}
    for name in names:
        if name == "step":
            values = maxima
        else:
            # A running maximum, one step at a time (torch.cummax, which also finds
            # the indices, is several times slower for a short horizon).
            values = maxima.clone()
            horizon = values.shape[-1]
            steps = range(1, horizon) if name == "prefix" else range(horizon - 2, -1, -1)
            for t in steps:
                before = t - 1 if name == "prefix" else t + 1
                column = values.select(-1, t)
                torch.maximum(column, values.select(-1, before), out=column)
        out[name] = values.sum(dim=bin_dim)
    return out
