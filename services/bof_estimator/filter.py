"""The Bayesian Occupancy Filter: predict, update and a stateful wrapper (Coué et al. 2006).

Each cell holds ``P_c(Occ)`` and the histogram ``P_c(v_n | Occ)`` over the
``N = (2V + 1) ** 2`` integer velocities of the grid (bins ordered vx-major,
see ``shared.geometry``). Prediction follows Coué et al. 2006 rather than the
literal eq. (1) of the paper: it keeps the joint over (occupied / empty,
velocity) and normalises per cell, so every value stays a probability where
antecedents converge or where nothing flows in.

The kernels are pure: tensors in, tensors out, no clock, bus or logging
(``predict`` keeps per-thread scratch buffers between calls, never returned).
``BayesianOccupancyFilter`` chains them with ``sensor_model`` and ``cluster``.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from services.bof_estimator.cluster import cluster
from services.bof_estimator.sensor_model import observe_scan
from shared.geometry import GridGeometry
from shared.grid import DynamicGrid

__all__ = [
    "OCCUPANCY_CLAMP",
    "BayesianOccupancyFilter",
    "BofParams",
    "BofState",
    "predict",
    "prior_state",
    "update",
]

OCCUPANCY_CLAMP = 1e-4
"""Posterior occupancy is kept in ``[OCCUPANCY_CLAMP, 1 - OCCUPANCY_CLAMP]``: a cell
that became certain could never change again, whatever it is shown later."""

_PRIOR_OCCUPANCY = 0.5


def _check_range(
    name: str, value: float, *, low: float, high: float, low_open: bool, high_open: bool
) -> None:
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    if not (above and below):  # also refuses NaN
        lo_b = "(" if low_open else "["
        hi_b = ")" if high_open else "]"
        raise ValueError(f"{name} must be in {lo_b}{low}, {high}{hi_b}, got {value}")


@dataclass(frozen=True, slots=True, kw_only=True)
class BofParams:
    """Parameters of the filter, the sensor model and the clustering.

    Attributes:
        occupancy_transition: ``ε = P(occ now | empty before) = P(empty now | occ before)``;
            each prediction forgets towards 0.5 by this much.
        velocity_noise: ``λ``, share of velocity mass moved to the 3x3 neighbourhood
            of velocity bins per step (acceleration noise).
        birth_weight: ``β``, prior (0.5, uniform) mass mixed into every cell's
            prediction, so a cell nothing flows into is still defined.
        p_occupied_hit: ``P(occ | z)`` of the cell where a beam ends.
        p_occupied_free: ``P(occ | z)`` of cells a beam crosses before its hit.
        occupied_threshold: clustering: seen cells at or above are object cells.
        velocity_split_cells_per_step: clustering: 4-neighbouring object cells whose
            mean velocities differ by more than this (Euclidean) are cut apart;
            ``math.inf`` never splits.
    """

    occupancy_transition: float = 0.02
    velocity_noise: float = 0.2
    birth_weight: float = 1e-3
    p_occupied_hit: float = 0.9
    p_occupied_free: float = 0.1
    occupied_threshold: float = 0.6
    velocity_split_cells_per_step: float = 1.0

    def __post_init__(self) -> None:
        _check_range(
            "occupancy_transition",
            self.occupancy_transition,
            low=0.0,
            high=0.5,
            low_open=False,
            high_open=False,
        )
        _check_range(
            "velocity_noise",
            self.velocity_noise,
            low=0.0,
            high=1.0,
            low_open=False,
            high_open=False,
        )
        # β > 0 keeps the per-cell normalisation away from 0 / 0.
        _check_range(
            "birth_weight", self.birth_weight, low=0.0, high=1.0, low_open=True, high_open=False
        )
        _check_range(
            "p_occupied_hit", self.p_occupied_hit, low=0.5, high=1.0, low_open=True, high_open=True
        )
        _check_range(
            "p_occupied_free",
            self.p_occupied_free,
            low=0.0,
            high=0.5,
            low_open=True,
            high_open=True,
        )
        _check_range(
            "occupied_threshold",
            self.occupied_threshold,
            low=0.0,
            high=1.0,
            low_open=True,
            high_open=True,
        )
        _check_range(
            "velocity_split_cells_per_step",
            self.velocity_split_cells_per_step,
            low=0.0,
            high=math.inf,
            low_open=False,
            high_open=False,
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class BofState:
    """The filter's belief over the grid.

    Attributes:
        occupancy: ``(Tensor[X, Y], float32)`` ``P_c(Occ)``.
        velocity_pdf: ``(Tensor[N, X, Y], float32)`` ``P_c(v_n | Occ)``, the velocity
            histogram of whatever occupies the cell; sums to 1 over ``N``.
    """

    occupancy: Tensor
    velocity_pdf: Tensor

    def __post_init__(self) -> None:
        if self.occupancy.dim() != 2:
            raise ValueError(f"occupancy must be [X, Y], got {tuple(self.occupancy.shape)}")
        if self.velocity_pdf.dim() != 3 or self.velocity_pdf.shape[1:] != self.occupancy.shape:
            raise ValueError(
                f"velocity_pdf must be [N, {', '.join(map(str, self.occupancy.shape))}], "
                f"got {tuple(self.velocity_pdf.shape)}"
            )
        if self.occupancy.dtype != torch.float32 or self.velocity_pdf.dtype != torch.float32:
            raise ValueError(
                f"occupancy and velocity_pdf must be float32, got "
                f"{self.occupancy.dtype} and {self.velocity_pdf.dtype}"
            )
        if self.occupancy.device != self.velocity_pdf.device:
            raise ValueError(
                f"occupancy on {self.occupancy.device} but velocity_pdf on "
                f"{self.velocity_pdf.device}"
            )


def prior_state(geometry: GridGeometry, *, device: torch.device | str = "cpu") -> BofState:
    """No knowledge: every cell 0.5 occupied with a uniform velocity histogram."""
    nx, ny = geometry.size_cells
    n = geometry.num_velocity_bins
    return BofState(
        occupancy=torch.full((nx, ny), _PRIOR_OCCUPANCY, dtype=torch.float32, device=device),
        velocity_pdf=torch.full((n, nx, ny), 1.0 / n, dtype=torch.float32, device=device),
    )


@lru_cache(maxsize=16)
def _bin_blur_weights(side: int, device: str) -> Tensor:
    """1-D edge-replicated 3-tap box over one velocity axis, as integer weights.

    Returns:
        ``(Tensor[side, side, side], float32)``: the ``[side, side]`` matrix ``K``
        with ``(K @ h)[a] = h[a-1] + h[a] + h[a+1]`` (indices clamped to the edge),
        expanded over a batch of ``side`` for ``baddbmm``. Every column of ``K``
        sums to 3, so the 3x3 mean ``(K ⊗ K) / 9`` keeps each cell's mass. Integer
        weights (the 1/9 goes into ``alpha``) make a uniform histogram come out
        exactly uniform: every bin then sums the same three equal values.
    """
    k = torch.zeros((side, side), dtype=torch.float32)
    for a in range(side):  # cached: built once per (side, device)
        for da in (-1, 0, 1):
            k[a, min(max(a + da, 0), side - 1)] += 1.0
    return k.to(device).expand(side, side, side)


@dataclass(frozen=True, slots=True, kw_only=True)
class _Workspace:
    """Scratch tensors of ``predict``, reused from call to call.

    Fresh multi-megabyte tensors cost a page fault per 4 KiB on first touch,
    which at 256 x 256 x 81 cells doubled the time of the prediction. Nothing
    returned by ``predict`` aliases these.

    Attributes:
        padded: ``(Tensor[2, N, X + 2P, Y + 2P], float32)``: channel 0 holds
            ``w * t(a)`` (occupied mass), channel 1 ``w`` (all mass), each inside
            a border of ``P`` cells of prior values written once at creation:
            ``0.5 / N`` and ``1 / N``. Calls only overwrite the interior.
        blurred: ``(Tensor[N, X, Y], float32)`` the velocity blur along vx.
    """

    padded: Tensor
    blurred: Tensor


_WORKSPACE_SLOTS = 4
_workspaces = threading.local()  # per thread: a call never shares scratch with another


def _workspace(*, n: int, nx: int, ny: int, pad_cells: int, device: torch.device) -> _Workspace:
    cache: OrderedDict[tuple[int, int, int, int, str], _Workspace] | None = getattr(
        _workspaces, "cache", None
    )
    if cache is None:
        cache = OrderedDict()
        _workspaces.cache = cache
    key = (n, nx, ny, pad_cells, str(device))
    ws = cache.get(key)
    if ws is not None:
        cache.move_to_end(key)
        return ws
    p = pad_cells
    padded = torch.empty((2, n, nx + 2 * p, ny + 2 * p), dtype=torch.float32, device=device)
    padded[0].fill_(0.5 / n)  # t = 0.5 and w = 1/N: the prior beyond the grid
    padded[1].fill_(1.0 / n)
    ws = _Workspace(
        padded=padded,
        blurred=torch.empty((n, nx, ny), dtype=torch.float32, device=device),
    )
    cache[key] = ws
    while len(cache) > _WORKSPACE_SLOTS:
        cache.popitem(last=False)
    return ws


_MIN_SHIFT_PAD_CELLS = 2
"""Border kept for ego-motion beyond ``V``: shifts up to this share one workspace."""


def predict(
    state: BofState,
    *,
    geometry: GridGeometry,
    params: BofParams,
    ego_shift_cells: tuple[int, int] = (0, 0),
) -> BofState:
    """One constant-velocity prediction step with ego-motion (the paper's eq. (1), Coué 2006).

    For cell ``c`` and bin ``n`` (velocity ``v_n``) the antecedent in the old grid is
    ``a = c + shift - v_n``; the new grid's cell ``c`` is the old grid's
    ``c + shift`` because the grid's ``origin_cell`` moved by ``shift``. With
    ``w_n = P_a(v_n)``, ``t(a) = P_a(Occ)(1 - ε) + (1 - P_a(Occ)) ε``::

        occ_n = w_n t(a) + β / 2N        emp_n = w_n (1 - t(a)) + β / 2N
        P_c(Occ) = Σ occ_n / Σ (occ_n + emp_n),   P_c(v_n) ∝ occ_n

    then acceleration noise ``P(v) ← (1 - λ) P(v) + λ mean_3x3(P)(v)`` over the
    velocity bins (edge-replicated), renormalised. Antecedents off the old grid
    take the prior (0.5, uniform); nothing wraps around.

    Args:
        state: ``occupancy (Tensor[X, Y])``, ``velocity_pdf (Tensor[N, X, Y])``.
        geometry: the grid's size and velocity range.
        params: ``occupancy_transition`` (ε), ``birth_weight`` (β), ``velocity_noise`` (λ).
        ego_shift_cells: change of the grid's ``origin_cell`` since ``state`` (any size).

    Returns:
        The predicted state: new tensors of the same shapes, float32, on the
        state's device.
    """
    nx, ny = geometry.size_cells
    v = geometry.max_velocity_cells_per_step
    side = geometry.velocity_side
    n = geometry.num_velocity_bins
    sx, sy = ego_shift_cells
    occ = state.occupancy
    vel = state.velocity_pdf
    if tuple(occ.shape) != (nx, ny) or tuple(vel.shape) != (n, nx, ny):
        raise ValueError(
            f"state shapes {tuple(occ.shape)}, {tuple(vel.shape)} do not match geometry "
            f"{(nx, ny)}, N={n}"
        )
    device = occ.device
    if abs(sx) >= nx + v or abs(sy) >= ny + v:
        # Every antecedent is off the old grid: the general path would give the prior.
        return prior_state(geometry, device=device)

    eps = params.occupancy_transition
    beta = params.birth_weight
    lam = params.velocity_noise

    # Antecedents span [s - V, X - 1 + s + V] per axis: a border of V + |s| covers them.
    p = v + max(abs(sx), abs(sy), _MIN_SHIFT_PAD_CELLS)
    ws = _workspace(n=n, nx=nx, ny=ny, pad_cells=p, device=device)
    buf = ws.padded
    t = occ * (1.0 - 2.0 * eps) + eps  # [X, Y]
    torch.mul(vel, t, out=buf[0, :, p : p + nx, p : p + ny])
    buf[1, :, p : p + nx, p : p + ny].copy_(vel)

    # view[a, b, i, j] = buf[ch, a * side + b, i + p + sx + V - a, j + p + sy + V - b]:
    # bin (a, b) has velocity (a - V, b - V), and the shift of the antecedent with
    # the bin is folded into the bin strides, so no gather index is needed.
    s_c, s_n, s_x, s_y = buf.stride()
    strides = (side * s_n - s_x, s_n - s_y, s_x, s_y)
    base = (p + sx + v) * s_x + (p + sy + v) * s_y
    shape = (side, side, nx, ny)
    joint_view = buf.as_strided(shape, strides, base)  # w_n t(a_n), [side, side, X, Y]
    inflow_view = buf.as_strided(shape, strides, s_c + base)  # w_n

    birth = 0.5 * beta / n
    # Reducing b then a is ~4x faster than one reduction over both strided dims.
    occ_mass = joint_view.sum(1).sum(0) + 0.5 * beta  # Σ_n occ_n, [X, Y]
    inflow = inflow_view.sum(1).sum(0)  # Σ_n w_n, [X, Y]
    occupancy = occ_mass / (inflow + beta)

    # P(v_n) = occ_n / Σ occ_n, written straight from the strided view.
    inv_mass = occ_mass.reciprocal()  # [X, Y]
    pdf = torch.addcmul(inv_mass * birth, joint_view, inv_mass)  # [side, side, X, Y]

    if lam > 0.0:
        # Acceleration noise, separable over the two velocity axes, vx then vy; the
        # blur keeps each cell's mass, so the histogram stays normalised.
        k = _bin_blur_weights(side, str(device))
        blurred = ws.blurred.view(side, side * nx * ny)
        torch.mm(k[0], pdf.view(side, side * nx * ny), out=blurred)
        pdf.view(side, side, nx * ny).baddbmm_(
            k, blurred.view(side, side, nx * ny), beta=1.0 - lam, alpha=lam / 9.0
        )
    return BofState(occupancy=occupancy, velocity_pdf=pdf.view(n, nx, ny))


def update(state: BofState, observed_occupancy: Tensor) -> BofState:
    """Bayes update of each cell's occupancy with an observed grid, eq. (2).

    ``P(Occ | z) = p P(Occ) / (p P(Occ) + (1 - p)(1 - P(Occ)))`` with ``p = P(occ | z)``
    of the inverse sensor model; clamped into ``[OCCUPANCY_CLAMP, 1 - OCCUPANCY_CLAMP]``.
    Cells with ``p == 0.5`` (no information) are returned bit-for-bit unchanged.
    The velocity histograms are unchanged: they are conditional on occupancy and
    the observation carries no velocity, so its likelihood cancels in them.

    Args:
        state: the predicted state.
        observed_occupancy: ``(Tensor[X, Y], float32)`` ``P(occ | z)``; 0.5 = no information.
    """
    occ = state.occupancy
    if observed_occupancy.shape != occ.shape:
        raise ValueError(
            f"observed_occupancy shape {tuple(observed_occupancy.shape)} != {tuple(occ.shape)}"
        )
    p = observed_occupancy.to(device=occ.device, dtype=torch.float32)
    hit = p * occ
    posterior = (hit / (hit + (1.0 - p) * (1.0 - occ))).clamp_(
        OCCUPANCY_CLAMP, 1.0 - OCCUPANCY_CLAMP
    )
    occupancy = torch.where(p == _PRIOR_OCCUPANCY, occ, posterior)
    return BofState(occupancy=occupancy, velocity_pdf=state.velocity_pdf)


class BayesianOccupancyFilter:
    """Stateful convenience wrapper: ego-motion, predict, observe, update, cluster.

    Holds the state and the grid's last ``origin_cell``; each ``step`` re-anchors
    the grid on the robot (``geometry.origin_cell_for``) and shifts the belief by
    the change of anchor. The sensor is assumed at the robot's position, with its
    yaw.
    """

    def __init__(
        self,
        geometry: GridGeometry,
        params: BofParams | None = None,
        *,
        robot_radius_m: float,
        device: torch.device | str = "cpu",
    ) -> None:
        if not (math.isfinite(robot_radius_m) and robot_radius_m >= 0.0):
            raise ValueError(f"robot_radius_m must be finite and >= 0, got {robot_radius_m}")
        self.geometry = geometry
        self.params = params if params is not None else BofParams()
        self.robot_radius_m = robot_radius_m
        self.device = torch.device(device)
        self._state = prior_state(geometry, device=self.device)
        self._origin_cell: tuple[int, int] | None = None

    @property
    def state(self) -> BofState:
        return self._state

    @property
    def origin_cell(self) -> tuple[int, int] | None:
        """World cell of the grid's centre after the last step; ``None`` before the first."""
        return self._origin_cell

    def reset(self) -> None:
        """Forget everything: back to the prior."""
        self._state = prior_state(self.geometry, device=self.device)
        self._origin_cell = None

    def step(
        self,
        *,
        ranges_m: npt.NDArray[np.float32],
        angle_min_rad: float,
        angle_increment_rad: float,
        range_min_m: float,
        range_max_m: float,
        robot_position_m: tuple[float, float],
        robot_yaw_rad: float,
    ) -> DynamicGrid:
        """One filter cycle on a laser scan taken at the robot's pose.

        Args:
            ranges_m: ``[B]`` ranges of the scan's beams (robot frame, ROS LaserScan layout).
            angle_min_rad: bearing of beam 0 in the robot frame.
            angle_increment_rad: bearing step between beams (> 0).
            range_min_m: shorter returns are invalid (no information on that beam).
            range_max_m: longer returns, and ``inf``, are "no return": free up to here.
            robot_position_m: robot (and sensor) position in the world.
            robot_yaw_rad: robot (and sensor) yaw in the world.
        """
        origin_cell = self.geometry.origin_cell_for(robot_position_m)
        observed = observe_scan(
            ranges_m,
            angle_min_rad=angle_min_rad,
            angle_increment_rad=angle_increment_rad,
            range_min_m=range_min_m,
            range_max_m=range_max_m,
            sensor_position_m=robot_position_m,
            sensor_yaw_rad=robot_yaw_rad,
            origin_cell=origin_cell,
            geometry=self.geometry,
            p_occupied_hit=self.params.p_occupied_hit,
            p_occupied_free=self.params.p_occupied_free,
            device=self.device,
        )
        return self.step_observed(observed_occupancy=observed, origin_cell=origin_cell)

    def step_observed(
        self, *, observed_occupancy: Tensor, origin_cell: tuple[int, int]
    ) -> DynamicGrid:
        """One filter cycle on an already rasterised observation.

        Args:
            observed_occupancy: ``(Tensor[X, Y], float32)`` ``P(occ | z)`` on the grid
                anchored at ``origin_cell``; 0.5 = not seen.
            origin_cell: world cell of the grid's centre for this step.
        """
        if self._origin_cell is None:
            shift = (0, 0)  # the prior is the same wherever it is anchored
        else:
            shift = (
                origin_cell[0] - self._origin_cell[0],
                origin_cell[1] - self._origin_cell[1],
            )
        predicted = predict(
            self._state, geometry=self.geometry, params=self.params, ego_shift_cells=shift
        )
        observed = observed_occupancy.to(device=self.device, dtype=torch.float32)
        self._state = update(predicted, observed)
        self._origin_cell = origin_cell
        labels, num_objects = cluster(
            self._state,
            observed_occupancy=observed,
            geometry=self.geometry,
            params=self.params,
            robot_radius_cells=self.geometry.m_to_cells(self.robot_radius_m),
        )
        return DynamicGrid(
            geometry=self.geometry,
            origin_cell=origin_cell,
            occupancy=self._state.occupancy,
            velocity_pdf=self._state.velocity_pdf,
            labels=labels,
            num_objects=num_objects,
        )
