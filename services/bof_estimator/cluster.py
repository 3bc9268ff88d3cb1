"""Object labelling of the filtered grid (the paper's BOF, "Cluster").

Labels follow ``shared.grid``: ``LABEL_UNKNOWN`` (0) for cells this scan did
not see (observed exactly 0.5: occluded or out of range), ``LABEL_FREE`` (-1)
for seen cells below ``occupied_threshold``, ``1..K`` for objects, ``K + 1``
for the robot's own cells, which are never part of an object.

Objects: the paper first takes 4-connected components of occupied cells,
then splits each where groups of cells have incoherent velocity profiles. We
do both at once as the connected components of one graph: nodes are object
cells, edges join 4-neighbours whose mean velocities (under their
occupied-conditional histograms) differ by at most
``velocity_split_cells_per_step`` (Euclidean, cells per step). With an
infinite threshold this is exactly 4-connected labelling; a finite one only
removes edges inside a 4-connected component, so every object stays inside
one component of the first pass, split where neighbouring cells' velocities
disagree. Like any single-linkage rule, a slow drift of velocity across a
blob does not split it; a jump between neighbours does.

Component labelling is sequential (union-find) and has no torch kernel, so it
runs on the CPU with ``scipy.sparse.csgraph.connected_components``: only the
``[X, Y]`` mask and the object cells' mean velocities leave the device, and a
grid of 256 x 256 cells labels in well under a millisecond.

What it reads of the filter's state and parameters is named here as two
protocols (:class:`Belief`, :class:`ClusterParams`), which ``filter.BofState``
and ``filter.BofParams`` satisfy: the filter calls this module, never the
other way round.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Protocol

import numpy as np
import numpy.typing as npt
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from torch import Tensor

from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN

__all__ = ["Belief", "ClusterParams", "cluster", "robot_mask"]

_NOT_SEEN = 0.5


class Belief(Protocol):
    """The part of the filter's state that labelling reads (``filter.BofState``)."""

    @property
    def occupancy(self) -> Tensor:
        """``(Tensor[X, Y], float32)`` P(Occ) per cell."""
        ...

    @property
    def velocity_pdf(self) -> Tensor:
        """``(Tensor[N, X, Y], float32)`` each cell's velocity histogram given occupied."""
        ...


class ClusterParams(Protocol):
    """The clustering's parameters (``filter.BofParams``; ranges checked there)."""

    @property
    def occupied_threshold(self) -> float: ...

    @property
    def velocity_split_cells_per_step(self) -> float: ...


@lru_cache(maxsize=16)
def _robot_mask_cached(size_cells: tuple[int, int], radius_cells: float, device: str) -> Tensor:
    nx, ny = size_cells
    cx, cy = nx // 2, ny // 2
    ix = torch.arange(nx, dtype=torch.float64)[:, None] - cx
    iy = torch.arange(ny, dtype=torch.float64)[None, :] - cy
    return (ix * ix + iy * iy <= radius_cells * radius_cells).to(device)


def robot_mask(
    geometry: GridGeometry, *, robot_radius_cells: float, device: torch.device | str
) -> Tensor:
    """Cells whose centre lies within ``robot_radius_cells`` of the centre cell's centre.

    Returns:
        ``(Tensor[X, Y], bool)``; the centre cell is always included.
    """
    if not robot_radius_cells >= 0.0:
        raise ValueError(f"robot_radius_cells must be >= 0, got {robot_radius_cells}")
    return _robot_mask_cached(geometry.size_cells, float(robot_radius_cells), str(device))


@lru_cache(maxsize=16)
def _bin_velocities(max_velocity_cells_per_step: int, device: str) -> Tensor:
    """``(Tensor[2, N], float32)`` (vx, vy) of every bin, vx-major as in ``shared.geometry``."""
    v = max_velocity_cells_per_step
    r = torch.arange(-v, v + 1, dtype=torch.float32)
    vx, vy = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([vx.reshape(-1), vy.reshape(-1)]).to(device)


def _components(
    flat_index: npt.NDArray[np.int64],
    mean_velocity: npt.NDArray[np.float32],
    *,
    size_cells: tuple[int, int],
    split_cells_per_step: float,
) -> tuple[int, npt.NDArray[np.int64]]:
    """Connected components of object cells, cut where neighbours' velocities disagree.

    Args:
        flat_index: ``[M]`` row-major indices ``ix * Y + iy`` of the object cells, ascending.
        mean_velocity: ``[M, 2]`` their mean velocities.
        size_cells: ``(X, Y)``.
        split_cells_per_step: largest velocity difference an edge may join.

    Returns:
        ``(K, component [M])``, components numbered ``0..K-1`` in the row-major
        order of their first cell (scipy numbers them as it discovers them).
    """
    nx, ny = size_cells
    m = flat_index.shape[0]
    heads = []
    tails = []
    # The +x neighbour is Y further on, the +y neighbour 1 (unless at the row's end);
    # a binary search over the sorted object cells says whether it is one of them.
    for offset, has_neighbour in (
        (ny, flat_index < (nx - 1) * ny),
        (1, flat_index % ny != ny - 1),
    ):
        neighbour = flat_index + offset
        pos = np.minimum(np.searchsorted(flat_index, neighbour), m - 1)
        joined = has_neighbour & (flat_index[pos] == neighbour)
        heads.append(np.flatnonzero(joined))
        tails.append(pos[joined])
    head = np.concatenate(heads)
    tail = np.concatenate(tails)
    diff = mean_velocity[head] - mean_velocity[tail]
    keep = np.sqrt(np.sum(diff * diff, axis=1)) <= split_cells_per_step
    graph = coo_matrix(
        (np.ones(int(keep.sum()), dtype=np.int8), (head[keep], tail[keep])), shape=(m, m)
    )
    num, component = connected_components(graph, directed=False)
    return int(num), np.asarray(component, dtype=np.int64)


def cluster(
    state: Belief,
    *,
    observed_occupancy: Tensor,
    geometry: GridGeometry,
    params: ClusterParams,
    robot_radius_cells: float,
) -> tuple[Tensor, int]:
    """Label every cell: unknown, free, object ``1..K`` or robot ``K + 1``.

    Args:
        state: the updated state; ``occupancy (Tensor[X, Y])`` decides object cells,
            ``velocity_pdf (Tensor[N, X, Y])`` splits them.
        observed_occupancy: ``(Tensor[X, Y])`` this step's ``P(occ | z)``; exactly 0.5
            marks a cell not seen.
        geometry: the grid.
        params: ``occupied_threshold`` and ``velocity_split_cells_per_step``.
        robot_radius_cells: cells within this of the centre are the robot's.

    Returns:
        ``(labels (Tensor[X, Y], int64), K)`` on the state's device.
    """
    occ = state.occupancy
    device = occ.device
    nx, ny = geometry.size_cells
    n = geometry.num_velocity_bins
    if tuple(occ.shape) != (nx, ny) or tuple(observed_occupancy.shape) != (nx, ny):
        raise ValueError(
            f"occupancy {tuple(occ.shape)} and observed_occupancy "
            f"{tuple(observed_occupancy.shape)} must both be {(nx, ny)}"
        )
    robot = robot_mask(geometry, robot_radius_cells=robot_radius_cells, device=device)
    seen = observed_occupancy.to(device) != _NOT_SEEN
    objects = seen & (occ >= params.occupied_threshold) & ~robot
    labels = torch.where(seen, LABEL_FREE, LABEL_UNKNOWN).to(torch.int64)

    flat_index = torch.nonzero(objects.reshape(-1)).squeeze(1)  # [M], row-major order
    num_objects = 0
    if flat_index.numel() > 0:
        # index_select: plain advanced indexing took milliseconds here at 128 x 128.
        pdf = state.velocity_pdf.reshape(n, nx * ny).index_select(1, flat_index)  # [N, M]
        bins = _bin_velocities(geometry.max_velocity_cells_per_step, str(device))  # [2, N]
        mean_velocity = (bins @ pdf).T  # [M, 2]
        num_objects, component = _components(
            flat_index.cpu().numpy(),
            mean_velocity.cpu().numpy(),
            size_cells=(nx, ny),
            split_cells_per_step=params.velocity_split_cells_per_step,
        )
        labels.view(-1)[flat_index] = torch.from_numpy(component).to(device) + 1
    labels[robot] = num_objects + 1
    return labels, num_objects
