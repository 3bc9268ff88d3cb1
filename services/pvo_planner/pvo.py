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

* Everything that depends on the geometry alone (stencils, which cell each
  ``(v_r, v_n, t)`` visits) is computed once per (grid size, ``V``, ``rho``,
  ``T``, set of robot velocities) in numpy and kept in an LRU cache, so a
  control loop whose dynamic window revisits the same velocities pays for it
  once.
* Unknown space (label 0) is usually a large region: its per-step maxima are
  one gather plus a dense ``amax`` over padded stencil rows.
* Objects 1..K are usually a few small clusters: their terms are enumerated
  from the cell side. The plan stores, for every (velocity bin, cell), the
  ``(v_r, t)`` whose search region contains it (a CSR table); a call looks up
  only the object cells with ``J_n > 0`` and reduces with ``scatter_reduce``
  (``amax``) per ``(v_r, t, k, n)``. A zero ``J_n`` can never raise a maximum of
  non-negative terms, so skipping it is exact.

Costs to know about (measured on the 2-core dev machine, 128x128, V = 4, T = 5):
a plan takes ~50-100 ms to build for a 5x5 window and 2-6 s for the full
21x21 map, and holds ~8-12 MB (window) to ~80-130 MB (full map); the cache keeps the
last :data:`PLAN_CACHE_SIZE`. :func:`prepare_plan` builds one ahead of time.
Cells off the grid are ignored, so a search region that leaves the grid
under-counts: size the grid to at least ``T (max |v_r| + V) + rho + 1`` cells
from the centre in every direction, or accept that the fastest candidates see
less than is there.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from shared.geometry import GridGeometry
from shared.grid import LABEL_UNKNOWN

__all__ = [
    "TOUCH_TOLERANCE_CELLS",
    "CollisionTerms",
    "collision_probability",
    "collision_terms",
    "inflated_radius_cells",
    "prepare_plan",
    "search_stencil",
    "segment_square_distance",
]

TOUCH_TOLERANCE_CELLS = 1e-9
"""A cell at distance ``rho`` from the swept segment counts as touched; this much
round-off is forgiven so that exact tangencies (common on an integer lattice)
do not depend on the order of float operations."""

PLAN_CACHE_SIZE = 16
"""Plans kept (LRU). A window plan is ~8-12 MB: 16 cover a control loop whose
velocity wanders over a wide range for ~130-190 MB; a miss costs one plan build."""

# Unknown-space rows are padded to the longest row of their bucket; sorting rows
# by length into a few buckets keeps the padding small (measured: 5-13 % extra).
_DENSE_BUCKETS = 8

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
    inflation (rather than the actual offset) keeps the plan cache warm.
    """
    return geometry.m_to_cells(robot_radius_m) + math.sqrt(2.0) / 2.0


def _check_radius(robot_radius_cells: float) -> None:
    if not (math.isfinite(robot_radius_cells) and robot_radius_cells >= 0.0):
        raise ValueError(f"robot_radius_cells must be finite and >= 0, got {robot_radius_cells}")


# --- plan: everything that depends on geometry only ----------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class _Plan:
    """Cached index tables for one (grid, V, rho, T, robot velocities).

    Rows are ``(r, n, t)`` flattened as ``(r * N + n) * T + t`` (``t`` from 0).
    Index tables are int32 (``index_select`` reads them ~2x faster than int64
    ``take`` and they take half the memory); every count fits: a plan holds at
    most ``R * N * T * S`` entries.
    """

    num_rows: int
    # Unknown space: per bucket, row ids [B] (int64) and padded flat indices
    # [B * L] (int32) into J0 = [N * X * Y + 1], whose last entry is the zero
    # that padding and off-grid cells point at; ``dense_width`` holds each L.
    dense_rows: tuple[Tensor, ...]
    dense_index: tuple[Tensor, ...]
    dense_width: tuple[int, ...]
    # Objects: entries sorted by key n * X * Y + cell; ``csr_offsets`` [N, X * Y + 1]
    # (int32): key (n, cell) owns entries [off[n, cell], off[n, cell + 1]);
    # ``csr_rt`` [E] (int32) holds r * T + t.
    csr_offsets: Tensor
    csr_rt: Tensor
    # [X * Y] bool: cells that some search region of the plan contains; object
    # cells outside it cannot contribute, so a call never looks them up.
    reached: Tensor


@dataclass(frozen=True, slots=True, kw_only=True)
class _PlanKey:
    """What a plan depends on; hashable, so plans can be cached by it."""

    size_cells: tuple[int, int]
    max_velocity_cells_per_step: int
    robot_radius_cells: float
    horizon_steps: int
    robot_velocities_bytes: bytes  # [R, 2] int64, C order
    robot_offsets_bytes: bytes  # [R, 2] int64, C order; b"" when every offset is 0


@functools.lru_cache(maxsize=PLAN_CACHE_SIZE)
def _plan_for(key: _PlanKey) -> _Plan:
    nx, ny = key.size_cells
    nxy = nx * ny
    cx, cy = nx // 2, ny // 2
    max_velocity = key.max_velocity_cells_per_step
    radius = key.robot_radius_cells
    horizon = key.horizon_steps
    robot_v = np.frombuffer(key.robot_velocities_bytes, dtype=np.int64).reshape(-1, 2)
    num_r = robot_v.shape[0]
    if key.robot_offsets_bytes:
        robot_off = np.frombuffer(key.robot_offsets_bytes, dtype=np.int64).reshape(-1, 2)
    else:
        robot_off = np.zeros((num_r, 2), dtype=np.int64)
    span = np.arange(-max_velocity, max_velocity + 1, dtype=np.int64)
    bx, by = np.meshgrid(span, span, indexing="ij")
    bins = np.stack([bx.ravel(), by.ravel()], axis=1)  # [N, 2], vx-major as GridGeometry
    num_n = bins.shape[0]

    rel = (robot_v[:, None, :] - bins[None, :, :]).reshape(-1, 2)  # [R * N, 2]
    # Unique relative velocities through a scalar code (np.unique on rows is slow).
    lo = rel.min(axis=0)
    width_y = int(rel[:, 1].max() - lo[1]) + 1
    code = (rel[:, 0] - lo[0]) * width_y + (rel[:, 1] - lo[1])
    uniq_code, pair_u = np.unique(code, return_inverse=True)
    uniq = np.stack([uniq_code // width_y + lo[0], uniq_code % width_y + lo[1]], axis=1)
    pair_u = pair_u.reshape(-1)
    stencils = [_stencil_cached(int(v[0]), int(v[1]), radius) for v in uniq]
    st_len = np.array([s.shape[0] for s in stencils], dtype=np.int64)
    st_off = np.cumsum(st_len) - st_len
    st_d = np.concatenate(stencils, axis=0)  # [sum S, 2]
    # 1-D arrays throughout: numpy's fancy indexing of [E, 2] rows is ~10x slower.
    st_dx, st_dy = np.ascontiguousarray(st_d[:, 0]), np.ascontiguousarray(st_d[:, 1])
    uniq_x, uniq_y = np.ascontiguousarray(uniq[:, 0]), np.ascontiguousarray(uniq[:, 1])

    num_rows = num_r * num_n * horizon
    row_u = np.repeat(pair_u, horizon)  # [rows]
    row_t = np.tile(np.arange(horizon, dtype=np.int64), num_r * num_n)
    row_len = st_len[row_u]
    elem_row = np.repeat(np.arange(num_rows, dtype=np.int64), row_len)  # [E], ascending
    local = np.arange(elem_row.shape[0], dtype=np.int64) - (np.cumsum(row_len) - row_len)[elem_row]
    u_e = row_u[elem_row]
    st_e = st_off[u_e] + local
    t_e = row_t[elem_row]
    r_e = elem_row // (num_n * horizon)
    ix = st_dx[st_e] + t_e * uniq_x[u_e] + robot_off[r_e, 0] + cx  # centre + s + (t-1) v' + d
    iy = st_dy[st_e] + t_e * uniq_y[u_e] + robot_off[r_e, 1] + cy
    on_grid = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
    elem_row = elem_row[on_grid]
    elem_n = (elem_row // horizon) % num_n
    flat = elem_n * nxy + ix[on_grid] * ny + iy[on_grid]  # into J [N * X * Y]

    # Dense rows for unknown space, bucketed by length; all buckets share one
    # flat int32 array, bucket b holding its rows back to back at width edges[b].
    kept_len = np.bincount(elem_row, minlength=num_rows)
    live = np.flatnonzero(kept_len)
    dense_rows: list[Tensor] = []
    dense_index: list[Tensor] = []
    dense_width: list[int] = []
    if live.size:
        quantiles = np.linspace(0.0, 1.0, _DENSE_BUCKETS + 1)[1:]
        edges = np.unique(np.ceil(np.quantile(kept_len[live], quantiles)).astype(np.int64))
        live_bucket = np.searchsorted(edges, kept_len[live], side="left")  # len <= edges[b]
        # Within a bucket, order rows by velocity bin so consecutive rows read one J_n plane.
        order_live = np.lexsort(((live // horizon) % num_n, live_bucket))
        rows_sorted = live[order_live]
        bucket_sorted = live_bucket[order_live]
        bucket_count = np.bincount(bucket_sorted, minlength=edges.size)
        bucket_first = np.cumsum(bucket_count) - bucket_count  # first sorted row of bucket b
        bucket_base = np.cumsum(bucket_count * edges) - bucket_count * edges  # flat offset
        row_base = np.zeros(num_rows, dtype=np.int64)
        row_base[rows_sorted] = (
            bucket_base[bucket_sorted]
            + (np.arange(rows_sorted.size) - bucket_first[bucket_sorted]) * edges[bucket_sorted]
        )
        pos = (
            np.arange(elem_row.shape[0], dtype=np.int64)
            - (np.cumsum(kept_len) - kept_len)[elem_row]
        )
        table = np.full(int((bucket_count * edges).sum()), num_n * nxy, dtype=np.int32)
        table[row_base[elem_row] + pos] = flat
        table_t = torch.from_numpy(table)
        rows_t = torch.from_numpy(rows_sorted)
        for b in np.flatnonzero(bucket_count).tolist():
            first, count, width = int(bucket_first[b]), int(bucket_count[b]), int(edges[b])
            base = int(bucket_base[b])
            dense_rows.append(rows_t[first : first + count])
            dense_index.append(table_t[base : base + count * width])
            dense_width.append(width)

    # CSR from (bin, cell) to (r, t) for the objects.
    # Stable, so each key's entries keep ascending (r, t); torch's sort is ~4x numpy's here.
    order = torch.argsort(torch.from_numpy(flat), stable=True).numpy()
    offsets = np.zeros(num_n * nxy + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=num_n * nxy), out=offsets[1:])
    # Row n holds the offsets of keys (n, 0..XY): start and end of (n, cell) in one row.
    offsets_by_n = np.lib.stride_tricks.as_strided(
        offsets, shape=(num_n, nxy + 1), strides=(nxy * offsets.itemsize, offsets.itemsize)
    )
    rt = (elem_row // (num_n * horizon)) * horizon + elem_row % horizon
    return _Plan(
        num_rows=num_rows,
        dense_rows=tuple(dense_rows),
        dense_index=tuple(dense_index),
        dense_width=tuple(dense_width),
        csr_offsets=torch.from_numpy(offsets_by_n.astype(np.int32)),
        csr_rt=torch.from_numpy(rt[order].astype(np.int32)),
        reached=torch.from_numpy(np.bincount(flat % nxy, minlength=nxy) > 0),
    )


def _plan_key(
    geometry: GridGeometry,
    *,
    robot_velocities: Tensor,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets_cells: Tensor | None = None,
) -> _PlanKey:
    rv = np.ascontiguousarray(robot_velocities.detach().cpu().numpy().astype(np.int64))
    offsets = b""
    if robot_offsets_cells is not None:
        if tuple(robot_offsets_cells.shape) != tuple(robot_velocities.shape):
            raise ValueError(
                f"robot_offsets_cells must be [R, 2] like robot_velocities "
                f"{tuple(robot_velocities.shape)}, got {tuple(robot_offsets_cells.shape)}"
            )
        off = np.ascontiguousarray(robot_offsets_cells.detach().cpu().numpy().astype(np.int64))
        if off.any():
            offsets = off.tobytes()
    return _PlanKey(
        size_cells=geometry.size_cells,
        max_velocity_cells_per_step=geometry.max_velocity_cells_per_step,
        robot_radius_cells=float(robot_radius_cells),
        horizon_steps=horizon_steps,
        robot_velocities_bytes=rv.tobytes(),
        robot_offsets_bytes=offsets,
    )


def prepare_plan(
    geometry: GridGeometry,
    *,
    robot_velocities: Tensor,
    horizon_steps: int,
    robot_radius_cells: float,
    robot_offsets_cells: Tensor | None = None,
) -> None:
    """Build and cache the plan that a later call with these arguments will use.

    For a node's start-up: the first :func:`collision_terms` call for a new set
    of robot velocities otherwise pays for the build (see the module doc).
    """
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    _check_radius(robot_radius_cells)
    if robot_velocities.shape[0] > 0:
        _plan_for(
            _plan_key(
                geometry,
                robot_velocities=robot_velocities,
                horizon_steps=horizon_steps,
                robot_radius_cells=robot_radius_cells,
                robot_offsets_cells=robot_offsets_cells,
            )
        )


# --- the PVO --------------------------------------------------------------------------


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

    Returns:
        The terms for ``t = 1..T``.
    """
    nx, ny = geometry.size_cells
    num_n = geometry.num_velocity_bins
    if tuple(occupancy.shape) != (nx, ny):
        raise ValueError(f"occupancy shape {tuple(occupancy.shape)} != {(nx, ny)}")
    if tuple(velocity_pdf.shape) != (num_n, nx, ny):
        raise ValueError(f"velocity_pdf shape {tuple(velocity_pdf.shape)} != {(num_n, nx, ny)}")
    if tuple(labels.shape) != (nx, ny):
        raise ValueError(f"labels shape {tuple(labels.shape)} != {(nx, ny)}")
    if robot_velocities.dim() != 2 or robot_velocities.shape[1] != 2:
        raise ValueError(f"robot_velocities must be [R, 2], got {tuple(robot_velocities.shape)}")
    if horizon_steps < 1:
        raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps}")
    if num_objects < 0:
        raise ValueError(f"num_objects must be >= 0, got {num_objects}")
    _check_radius(robot_radius_cells)
    if labels.numel() and (int(labels.min()) < -1 or int(labels.max()) > num_objects + 1):
        raise ValueError(
            f"labels must lie in [-1, {num_objects + 1}] (free, unknown, 1..K, robot), "
            f"got [{int(labels.min())}, {int(labels.max())}]"
        )

    num_r = robot_velocities.shape[0]
    horizon = horizon_steps
    nxy = nx * ny
    shape = (num_r, horizon, num_objects + 1)
    reduced = {name: torch.zeros(shape, dtype=torch.float32) for name in _REDUCTIONS}
    if num_r > 0:
        plan = _plan_for(
            _plan_key(
                geometry,
                robot_velocities=robot_velocities,
                horizon_steps=horizon,
                robot_radius_cells=robot_radius_cells,
                robot_offsets_cells=robot_offsets_cells,
            )
        )
        occ = occupancy.detach().to(torch.float32).reshape(nxy)  # [XY]
        vel = velocity_pdf.detach().to(torch.float32).reshape(num_n, nxy)  # [N, XY]
        lab = labels.detach().to(torch.int64).reshape(nxy)  # [XY]
        names = _REDUCTIONS if exclusive_over_steps else _REDUCTIONS[:1]
        unknown = _unknown_terms(
            occ, vel, lab, plan=plan, num_r=num_r, num_n=num_n, horizon=horizon, names=names
        )
        objects = _object_terms(
            occ,
            vel,
            lab,
            plan=plan,
            num_objects=num_objects,
            num_r=num_r,
            num_n=num_n,
            horizon=horizon,
            names=names,
        )
        for name in names:
            reduced[name][:, :, 0] = unknown[name]
            reduced[name][:, :, 1:] = objects[name]
    for value in reduced.values():
        value.clamp_(max=1.0)
    per_object = reduced["step"]
    # log-space products keep small probabilities exact-ish in float32 and make
    # P_{0:t} non-decreasing by construction (a cumulative sum of terms <= 0).
    # (+ 0.0 turns the -0.0 of -expm1(0) into 0.0.)
    log_free = torch.log1p(-per_object).sum(dim=-1)  # [R, T] log(1 - P_t)
    step = torch.expm1(log_free).neg_().add_(0.0)
    cumulative = torch.expm1(torch.cumsum(log_free, dim=1)).neg_().add_(0.0)
    if exclusive_over_steps:
        return CollisionTerms(
            per_object=per_object,
            step=step,
            cumulative=cumulative,
            per_object_prefix=reduced["prefix"],
            per_object_suffix=reduced["suffix"],
        )
    return CollisionTerms(per_object=per_object, step=step, cumulative=cumulative)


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
        elif name == "prefix":
            values = torch.cummax(maxima, dim=-1).values
        else:
            values = torch.cummax(maxima.flip(-1), dim=-1).values.flip(-1)
        out[name] = values.sum(dim=bin_dim)
    return out


def _unknown_terms(
    occ: Tensor,
    vel: Tensor,
    lab: Tensor,
    *,
    plan: _Plan,
    num_r: int,
    num_n: int,
    horizon: int,
    names: tuple[str, ...],
) -> dict[str, Tensor]:
    """``P_t(0)``, ``(Tensor[R, T])`` per reduction: dense stencil maxima over unknown cells."""
    unknown = lab == LABEL_UNKNOWN  # [XY]
    if not bool(unknown.any()) or not plan.dense_rows:
        return {name: torch.zeros(num_r, horizon, dtype=torch.float32) for name in names}
    nxy = occ.shape[0]
    j0 = torch.empty(num_n * nxy + 1, dtype=torch.float32)
    j0[-1] = 0.0  # padding and off-grid cells read this
    torch.mul(vel, (occ * unknown)[None, :], out=j0[:-1].view(num_n, nxy))  # J_n on label 0
    maxima = torch.zeros(plan.num_rows, dtype=torch.float32)  # [R * N * T]
    for rows, index, width in zip(plan.dense_rows, plan.dense_index, plan.dense_width, strict=True):
        maxima[rows] = j0.index_select(0, index).view(-1, width).amax(dim=1)  # eq. (6)
    return _reduce_bins(maxima.view(num_r, num_n, horizon), bin_dim=1, names=names)  # eq. (7)


def _object_terms(
    occ: Tensor,
    vel: Tensor,
    lab: Tensor,
    *,
    plan: _Plan,
    num_objects: int,
    num_r: int,
    num_n: int,
    horizon: int,
    names: tuple[str, ...],
) -> dict[str, Tensor]:
    """``P_t(k)`` for ``k = 1..K``, ``(Tensor[R, T, K])`` per reduction, from the object cells."""
    out = {name: torch.zeros(num_r, horizon, num_objects, dtype=torch.float32) for name in names}
    if num_objects == 0 or plan.csr_rt.numel() == 0:
        return out
    cells = torch.nonzero((lab >= 1) & (lab <= num_objects) & plan.reached).squeeze(1)  # [m]
    num_cells = cells.numel()
    if num_cells == 0:
        return out
    # index_select rather than advanced indexing: several times faster on CPU.
    j_obj = (vel.index_select(1, cells) * occ.index_select(0, cells)[None, :]).reshape(-1)
    starts = plan.csr_offsets.index_select(1, cells).reshape(-1).long()  # [N * m]
    ends = plan.csr_offsets.index_select(1, cells + 1).reshape(-1).long()
    # A zero J_n(o) cannot raise a maximum of non-negative terms: skip it exactly.
    count = torch.where(j_obj > 0.0, ends - starts, 0)
    total = int(count.sum())
    if total == 0:
        return out
    # Compact the labels present so the scratch buffer scales with them, not with K.
    cell_lab = lab[cells]  # [m]
    present_mask = torch.bincount(cell_lab, minlength=num_objects + 1) > 0
    present_mask[0] = False
    present = torch.nonzero(present_mask).squeeze(1)  # [Kp] labels
    num_present = present.numel()
    compact = torch.cumsum(present_mask, dim=0) - 1  # label -> compact id
    # Scratch layout [n, k, (r, t)]: one (n, cell)'s entries are sorted by (r, t),
    # so its writes stay inside one row of R * T floats (3x faster than [(r, t), k, n]).
    num_rt = num_r * horizon
    n_of = torch.arange(num_n).repeat_interleave(num_cells)  # [N * m]
    base = (n_of * num_present + compact[cell_lab].repeat(num_n)) * num_rt  # [N * m]
    # Expand each (n, cell) into its CSR entries: entry = start + rank within its run.
    active = torch.repeat_interleave(count)  # [E_obj] index into N * m
    shift = starts - (torch.cumsum(count, dim=0) - count)
    entry = shift.index_select(0, active) + torch.arange(total)
    target = base.index_select(0, active) + plan.csr_rt.index_select(0, entry)  # (n, k, rt)
    maxima = torch.zeros(num_n * num_present * num_rt, dtype=torch.float32)
    maxima.scatter_reduce_(0, target, j_obj.index_select(0, active), reduce="amax")  # eq. (6)
    reduced = _reduce_bins(
        maxima.view(num_n, num_present, num_r, horizon), bin_dim=0, names=names
    )  # eq. (7): [Kp, R, T]
    for name, summed in reduced.items():
        out[name][:, :, present - 1] = summed.permute(1, 2, 0)
    return out
