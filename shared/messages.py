"""Message contracts of the distributed stack, and their msgpack codec.

Every message is a frozen dataclass with ``seq`` (>= 0, per publisher, +1 per
message, so gaps are counted) and ``stamp_ns`` (>= 0, when the data it
carries was true, in the publisher's clock). Fields mirror ROS 2 so that a
ROS bridge later is a codec, not a redesign; units are in the names.

Frames: the stack's world frame is the odometry frame (``"odom"``). The grid
is world-aligned (see :mod:`shared.geometry`), so velocities the planner and
supervisor exchange (:class:`Proposal`, :class:`Twist` on ``cmd_vel``) are in
the odometry frame too for a holonomic robot; a differential-drive robot's
are in its body frame (``"base_link"``: forward speed and turn rate). :class:`Twist` says its frame
in ``frame_id`` (as a ROS ``TwistStamped``), so a bridge to a ROS base that
wants ``base_link`` rotates by the odometry yaw. :class:`Odometry` keeps ROS's
meaning: pose in ``frame_id``, twist in ``child_frame_id`` (the body).

Wire format (see :mod:`shared.codec`): one msgpack map,
``{"type": <type tag>, "schema_version": <int>, <field>: <value>, ...}`` with
exactly the dataclass's fields; arrays as ``{"dtype", "shape", "data"}`` raw
bytes. :func:`decode` is strict and raises :class:`CodecError` only, for any
input bytes; its message names the type and field at fault.

The velocity histograms of a :class:`GridMsg` travel as one byte per bin,
log-quantised per cell (see :func:`quantise_velocity_pdf`), and only for the
cells where some bin's mass ``P(Occ) P(v_n)`` is more than ``pdf_min_occupancy``
from the uniform histogram's (the others decode as uniform); occupancy travels
as uint16, labels as int8 where they fit. At 128 x 128 cells x 81 bins, all
histograms weigh about 1.4 MB (vs 5.2 MiB as float32); the estimator's grids,
whose unknown cells hold histograms the prediction spread to near uniform,
about 55 KB (the histograms sent sparse, as the cells that carry one, when
that saves at least two thirds of their bytes). What the planner reads comes back
within :func:`grid_mass_error_bound`.

One module: this is the wire contract. Every message type, its limits and the
grid's quantisation (which decides the grid's bytes on the wire) are versioned
together, and :data:`MESSAGE_TYPES` and :func:`decode` serve them all; a reader
checking what goes over the bus reads one file.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar, Literal, TypeVar, overload

import numpy as np
import numpy.typing as npt

from shared.codec import (
    UNIT_CODE_ONE,
    UNIT_CODE_STEP,
    ArrayField,
    BoolField,
    CodecError,
    Field,
    FloatField,
    FloatTupleField,
    GeometryField,
    IntField,
    IntTupleField,
    NarrowIntArrayField,
    OptionalArrayField,
    OptionalFloatField,
    SparseCellArrayField,
    StrField,
    UnitArrayField,
    pack_map,
    scatter_columns,
    unpack_map,
)
from shared.geometry import GridGeometry

if TYPE_CHECKING:
    import torch

    from shared.grid import DynamicGrid

__all__ = [
    "DEFAULT_PDF_MIN_OCCUPANCY",
    "GOAL_FRAMES",
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "NAV_STATES",
    "OCCUPANCY_ERROR_BOUND",
    "PROPOSAL_FRAMES",
    "SUPERVISOR_STATES",
    "CodecError",
    "EStop",
    "Goal",
    "GridMsg",
    "GroundTruth",
    "LaserScan",
    "Message",
    "MessageBase",
    "NavStateName",
    "NavStatus",
    "Odometry",
    "Proposal",
    "RouteMsg",
    "ServiceStats",
    "SupervisorState",
    "SupervisorStateName",
    "Twist",
    "decode",
    "decode_any",
    "dequantise_velocity_pdf",
    "encode",
    "grid_mass_error_bound",
    "quantise_occupancy",
    "quantise_velocity_pdf",
    "quaternion_from_yaw",
    "velocity_pdf_error_bound",
    "yaw_from_quaternion",
]

_MIB = 1 << 20
_DEFAULT_LIMIT_BYTES = 1 * _MIB
MAX_SCAN_BEAMS = 8192
MAX_OBSTACLES = 4096
# Labels are int16 (int8 on the wire when they fit), so the robot's label K + 1 must fit.
MAX_GRID_OBJECTS = 2**15 - 2
# Beam count and angles must agree to this many beams (float32 angles from a
# ROS driver are off by ~1e-4 beams over a full turn; float64 by far less).
_BEAM_COUNT_TOLERANCE = 0.01
_ANGLE_LIMIT_RAD = 2.0 * math.pi
_QUATERNION_NORM_TOLERANCE = 1e-3

_HEADER: dict[str, Field] = {"seq": IntField(lo=0), "stamp_ns": IntField(lo=0)}


def _spec(**body: Field) -> Mapping[str, Field]:
    return MappingProxyType({**_HEADER, **body})


# eq=False: the generated __eq__ compares arrays with `==`, which is ambiguous
# for numpy; MessageBase.__eq__ compares them element-wise instead.
@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class MessageBase:
    """Fields and checks every message shares.

    Class constants of each message type: ``type_tag`` (the wire's ``"type"``),
    ``schema_version`` (bumped on any wire change; decode refuses versions
    other than it and those in ``older_wire_fields``), ``older_wire_fields``
    (earlier versions' wire fields, still read) and ``max_payload_bytes``
    (checked before unpacking).
    """

    type_tag: ClassVar[str] = ""
    schema_version: ClassVar[int] = 1
    max_payload_bytes: ClassVar[int] = _DEFAULT_LIMIT_BYTES
    wire_fields: ClassVar[Mapping[str, Field]] = MappingProxyType(_HEADER)
    # Earlier schema versions still read, each with its wire fields; fields added
    # since take their defaults.
    older_wire_fields: ClassVar[Mapping[int, Mapping[str, Field]]] = MappingProxyType({})

    seq: int
    stamp_ns: int

    def __post_init__(self) -> None:
        cls = type(self)
        for name, spec in cls.wire_fields.items():
            value = getattr(self, name)
            checked = spec.check(value, name=f"{cls.type_tag}.{name}")
            if checked is not value:
                object.__setattr__(self, name, checked)
        self._check_consistency()

    def _check_consistency(self) -> None:
        """Rules across fields; every field is already valid on its own."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (
                    isinstance(a, np.ndarray)
                    and isinstance(b, np.ndarray)
                    and a.dtype == b.dtype
                    and np.array_equal(a, b)
                ):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]  # messages hold arrays: not hashable


# --- sensors -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LaserScan(MessageBase):
    """One planar laser scan (``sensor_msgs/LaserScan``), in the sensor frame.

    Beam ``i`` points at ``angle_min_rad + i * angle_increment_rad``; there are
    ``B = round((angle_max_rad - angle_min_rad) / angle_increment_rad) + 1``
    beams, ``1 <= B <= 8192``.

    Attributes:
        ranges_m: ``(ndarray[B], float32)``; ``+inf`` means no return within
            range; NaN and negative values are refused. As in ROS, values
            outside ``[range_min_m, range_max_m]`` are to be discarded by the
            reader.
        intensities: ``(ndarray[B] or ndarray[0], float32)``, finite.
    """

    type_tag: ClassVar[str] = "LaserScan"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        frame_id=StrField(),
        angle_min_rad=FloatField(lo=-_ANGLE_LIMIT_RAD, hi=_ANGLE_LIMIT_RAD),
        angle_max_rad=FloatField(lo=-_ANGLE_LIMIT_RAD, hi=_ANGLE_LIMIT_RAD),
        angle_increment_rad=FloatField(lo=-_ANGLE_LIMIT_RAD, hi=_ANGLE_LIMIT_RAD),
        time_increment_s=FloatField(lo=0.0),
        scan_time_s=FloatField(lo=0.0),
        range_min_m=FloatField(lo=0.0),
        range_max_m=FloatField(lo=0.0),
        ranges_m=ArrayField(dtype="<f4", ndim=1, allow_pos_inf=True, lo=0.0),
        intensities=ArrayField(dtype="<f4", ndim=1),
    )

    frame_id: str
    angle_min_rad: float
    angle_max_rad: float
    angle_increment_rad: float
    time_increment_s: float
    scan_time_s: float
    range_min_m: float
    range_max_m: float
    ranges_m: npt.NDArray[np.float32]
    intensities: npt.NDArray[np.float32]

    def _check_consistency(self) -> None:
        beams = self.ranges_m.shape[0]
        if not 1 <= beams <= MAX_SCAN_BEAMS:
            raise ValueError(f"LaserScan.ranges_m: {beams} beams, expected 1..{MAX_SCAN_BEAMS}")
        if self.intensities.shape[0] not in {0, beams}:
            raise ValueError(
                f"LaserScan.intensities: {self.intensities.shape[0]} values for {beams} beams "
                "(expected 0 or one per beam)"
            )
        if self.range_max_m <= self.range_min_m:
            raise ValueError(
                f"LaserScan.range_max_m: {self.range_max_m} not above range_min_m "
                f"{self.range_min_m}"
            )
        span = self.angle_max_rad - self.angle_min_rad
        if beams == 1:
            if span != 0.0:
                raise ValueError("LaserScan.angle_max_rad: one beam needs angle_max == angle_min")
            return
        if self.angle_increment_rad == 0.0:
            raise ValueError("LaserScan.angle_increment_rad: zero with more than one beam")
        implied = span / self.angle_increment_rad
        if abs(implied - (beams - 1)) > _BEAM_COUNT_TOLERANCE:
            raise ValueError(
                f"LaserScan.ranges_m: {beams} beams but the angles imply {implied + 1:.3f}"
            )

    def beam_angles_rad(self) -> npt.NDArray[np.float64]:
        """Angle of every beam in the sensor frame, ``[B]`` float64."""
        beams = self.ranges_m.shape[0]
        return self.angle_min_rad + self.angle_increment_rad * np.arange(beams, dtype=np.float64)


def quaternion_from_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion ``(x, y, z, w)`` of a rotation by ``yaw_rad`` about z."""
    half = 0.5 * yaw_rad
    return (0.0, 0.0, math.sin(half), math.cos(half))


def yaw_from_quaternion(q_xyzw: tuple[float, float, float, float]) -> float:
    """Rotation about z (radians, in ``(-pi, pi]``) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = q_xyzw
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


_COVARIANCE = OptionalArrayField(inner=ArrayField(dtype="<f8", ndim=1))


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Odometry(MessageBase):
    """Robot pose and velocity estimate (``nav_msgs/Odometry``).

    Attributes:
        frame_id: frame of the pose (``"odom"``).
        child_frame_id: frame of the twist (the body, ``"base_link"``).
        position_m: ``(x, y, z)`` in ``frame_id``.
        orientation_xyzw: unit quaternion (norm within 1e-3 of 1).
        linear_mps: ``(x, y, z)`` in ``child_frame_id``, as in ROS.
        angular_radps: ``(x, y, z)`` in ``child_frame_id``.
        pose_covariance: ``(ndarray[36], float64)`` row-major 6 x 6 over
            (x, y, z, rot x, rot y, rot z), or None if not estimated.
        twist_covariance: the same for the twist, or None.
    """

    type_tag: ClassVar[str] = "Odometry"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        frame_id=StrField(),
        child_frame_id=StrField(),
        position_m=FloatTupleField(length=3),
        orientation_xyzw=FloatTupleField(length=4),
        linear_mps=FloatTupleField(length=3),
        angular_radps=FloatTupleField(length=3),
        pose_covariance=_COVARIANCE,
        twist_covariance=_COVARIANCE,
    )

    frame_id: str
    child_frame_id: str
    position_m: tuple[float, float, float]
    orientation_xyzw: tuple[float, float, float, float]
    linear_mps: tuple[float, float, float]
    angular_radps: tuple[float, float, float]
    pose_covariance: npt.NDArray[np.float64] | None = None
    twist_covariance: npt.NDArray[np.float64] | None = None

    def _check_consistency(self) -> None:
        norm = math.sqrt(sum(c * c for c in self.orientation_xyzw))
        if abs(norm - 1.0) > _QUATERNION_NORM_TOLERANCE:
            raise ValueError(
                f"Odometry.orientation_xyzw: norm {norm:.6f}, expected a unit quaternion"
            )
        for name in ("pose_covariance", "twist_covariance"):
            cov = getattr(self, name)
            if cov is not None and cov.shape != (36,):
                raise ValueError(f"Odometry.{name}: shape {cov.shape}, expected (36,)")

    @property
    def yaw_rad(self) -> float:
        """Heading about z in ``frame_id``."""
        return yaw_from_quaternion(self.orientation_xyzw)

    def planar_velocity_world_mps(self) -> tuple[float, float]:
        """``(vx, vy)`` of the body in ``frame_id`` (the twist rotated by the yaw)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        vx, vy = self.linear_mps[0], self.linear_mps[1]
        return (c * vx - s * vy, s * vx + c * vy)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GroundTruth(MessageBase):
    """What the simulated world really is (simulator only; scoring and oracles).

    Obstacles are discs.

    Attributes:
        robot_position_m, robot_velocity_mps: ``(x, y)`` in the odometry frame.
        obstacle_positions_m: ``(ndarray[M, 2], float64)`` disc centres.
        obstacle_velocities_mps: ``(ndarray[M, 2], float64)``.
        obstacle_radii_m: ``(ndarray[M], float64)``, >= 0.
        collision: the robot overlaps an obstacle now.
        clearance_m: signed distance from the robot's boundary to the nearest
            obstacle's (negative when overlapping; ``+inf`` with no obstacle).
        step: the simulator step this describes (``seq`` of the scan of that step).
        reached_goal: the robot is within the goal's tolerance.
        done: the run is over (goal reached or step limit); the last message.
    """

    type_tag: ClassVar[str] = "GroundTruth"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        robot_position_m=FloatTupleField(length=2),
        robot_velocity_mps=FloatTupleField(length=2),
        obstacle_positions_m=ArrayField(dtype="<f8", ndim=2),
        obstacle_velocities_mps=ArrayField(dtype="<f8", ndim=2),
        obstacle_radii_m=ArrayField(dtype="<f8", ndim=1, lo=0.0),
        collision=BoolField(),
        clearance_m=FloatField(allow_pos_inf=True),
        step=IntField(lo=0),
        reached_goal=BoolField(),
        done=BoolField(),
    )

    robot_position_m: tuple[float, float]
    robot_velocity_mps: tuple[float, float]
    obstacle_positions_m: npt.NDArray[np.float64]
    obstacle_velocities_mps: npt.NDArray[np.float64]
    obstacle_radii_m: npt.NDArray[np.float64]
    collision: bool
    clearance_m: float
    step: int
    reached_goal: bool
    done: bool

    def _check_consistency(self) -> None:
        m = self.obstacle_radii_m.shape[0]
        if m > MAX_OBSTACLES:
            raise ValueError(
                f"GroundTruth.obstacle_radii_m: {m} obstacles, at most {MAX_OBSTACLES}"
            )
        for name in ("obstacle_positions_m", "obstacle_velocities_mps"):
            shape = getattr(self, name).shape
            if shape != (m, 2):
                raise ValueError(f"GroundTruth.{name}: shape {shape}, expected ({m}, 2)")


# --- perception: the dynamic grid ---------------------------------------------------

# Velocity histograms, one byte per bin, per cell:
#   code 255 is the cell's peak bin; code c in 1..255 stands for
#   peak * exp((c - 255) * _PDF_LOG_STEP), spanning peak * [1e-4, 1];
#   code 0 stands for "below 1e-4 of the peak" (sent as zero).
# A log scale keeps the *relative* error of every bin bounded, which the PVO's
# sums and products need: uniform (unknown) cells come back exact, and a floor
# of small probabilities under a peak is not rounded away as it would be on a
# linear byte scale.
PDF_CODE_PEAK = 255
PDF_MIN_RATIO = 1e-4
_PDF_LOG_STEP = -math.log(PDF_MIN_RATIO) / (PDF_CODE_PEAK - 1)
_PDF_LUT: npt.NDArray[np.float32] = np.concatenate(
    [
        np.zeros(1, dtype=np.float64),
        np.exp((np.arange(1, PDF_CODE_PEAK + 1, dtype=np.float64) - PDF_CODE_PEAK) * _PDF_LOG_STEP),
    ]
).astype(np.float32)
_PDF_LUT.flags.writeable = False


def velocity_pdf_error_bound(num_bins: int) -> tuple[float, float]:
    """``(rtol, atol)`` such that every dequantised bin ``p'`` of a pdf ``p`` has
    ``|p' - p| <= atol + rtol * p``.

    Derivation: a kept bin is off by at most ``step / 2`` in log before
    renormalisation; renormalising over kept bins moves it by at most another
    ``step / 2`` plus the mass of the dropped bins, at most
    ``(num_bins - 1) * PDF_MIN_RATIO``. A dropped bin was below
    ``PDF_MIN_RATIO`` (times a peak <= 1). 81 bins: about ``(0.0452, 1e-4)``.
    """
    dropped = (num_bins - 1) * PDF_MIN_RATIO
    rtol = math.exp(_PDF_LOG_STEP) / (1.0 - dropped) - 1.0
    return rtol, PDF_MIN_RATIO


# The quantiser and dequantiser work through their arrays a block at a time, so
# that each elementwise step reads what the previous one wrote from cache, not
# memory: 10-40 % faster at 128 x 128 x 81 and beyond, and the same values (the
# same float32 operations on each element, each cell's sum bin by bin in order).
_BLOCK_BYTES = 512 * 1024
# The dequantiser's block copy costs more than it saves on arrays that fit in cache.
_DEQUANTISE_BLOCKED_ABOVE_BYTES = 8 * _MIB


def _cell_sums(pdf: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """``[1, C]`` the sums over bins of ``pdf [N, C]``, bin by bin in order.

    numpy sums a two-dimensional array's columns so, but one lone column
    pairwise (other last bits): a cell's sum must not depend on its company.
    """
    sums: npt.NDArray[np.float32]
    if pdf.shape[1] == 1:
        sums = np.add.accumulate(pdf[:, 0])[-1:].reshape(1, 1)
    else:
        sums = pdf.sum(axis=0, keepdims=True)
    return sums


def quantise_velocity_pdf(velocity_pdf: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.uint8]:
    """Log-quantise velocity histograms to one byte per bin (see module notes).

    Args:
        velocity_pdf: ``(ndarray[N, X, Y], float32)``, finite, >= 0, each cell
            with a positive bin (any positive scale: only ratios are kept).

    Returns:
        ``(ndarray[N, X, Y], uint8)``, every cell's peak at code 255.
    """
    pdf = np.asarray(velocity_pdf, dtype=np.float32)
    if pdf.ndim != 3:
        raise ValueError(f"velocity_pdf: expected [N, X, Y], got shape {pdf.shape}")
    if pdf.size == 0:
        raise ValueError("velocity_pdf: values must be >= 0 and not NaN")
    n = pdf.shape[0]
    flat = pdf.reshape(n, -1)  # [N, C]
    cells = flat.shape[1]
    rows = max(1, _BLOCK_BYTES // (4 * cells))  # bins per block
    peak = np.empty(cells, dtype=np.float32)  # [C]
    for r0 in range(0, n, rows):
        block = flat[r0 : r0 + rows]  # [R, C]
        # min() propagates NaN, so one pass refuses NaN and negatives; +inf would
        # be a cell's peak, checked on the small [C] array.
        if not block.min() >= 0.0:
            raise ValueError("velocity_pdf: values must be >= 0 and not NaN")
        if r0 == 0:
            np.max(block, axis=0, out=peak)
        else:
            np.maximum(peak, block.max(axis=0), out=peak)
    if not (np.isfinite(peak) & (peak > 0.0)).all():
        raise ValueError("velocity_pdf: every cell needs a finite, positive peak bin")
    log_peak = np.log(peak)  # [C]
    scale = np.float32(1.0 / _PDF_LOG_STEP)
    offset = np.float32(PDF_CODE_PEAK + 0.5)
    code = np.empty((n, cells), dtype=np.uint8)  # [N, C]
    work = np.empty((min(rows, n), cells), dtype=np.float32)
    with np.errstate(divide="ignore"):
        for r0 in range(0, n, rows):
            r1 = min(n, r0 + rows)
            level = work[: r1 - r0]
            np.log(flat[r0:r1], out=level)  # -inf for empty bins
            level -= log_peak
            level *= scale
            # Truncating x + 255.5 rounds to the nearest code; anything below code 1
            # (including -inf) becomes 0.
            level += offset
            np.maximum(level, 0.0, out=level)
            code[r0:r1] = level  # truncates, as astype(np.uint8) does
    return code.reshape(pdf.shape)


def dequantise_velocity_pdf(code: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """Histograms from :func:`quantise_velocity_pdf` codes, summing to 1 per cell.

    Args:
        code: ``(ndarray[N, X, Y], uint8)`` with a code 255 in every cell.

    Returns:
        ``(ndarray[N, X, Y], float32)``; each cell's values depend on its codes only.
    """
    n = code.shape[0]
    flat = code.reshape(n, -1)  # [N, C]
    cells = flat.shape[1]
    # "clip" skips the bounds check: a uint8 code always indexes the 256 entries.
    if 4 * code.size <= _DEQUANTISE_BLOCKED_ABOVE_BYTES:
        pdf = np.take(_PDF_LUT, flat, mode="clip")  # [N, C]
        pdf /= _cell_sums(pdf)
        return pdf.reshape(code.shape)
    width = max(2, _BLOCK_BYTES // (4 * n))  # cells per block
    bounds = [*range(0, cells, width), cells]
    if len(bounds) > 2 and bounds[-1] - bounds[-2] == 1:
        del bounds[-2]  # no block of one cell (see _cell_sums)
    out = np.empty((n, cells), dtype=np.float32)  # [N, C]
    for c0, c1 in itertools.pairwise(bounds):
        block = np.take(_PDF_LUT, flat[:, c0:c1], mode="clip")  # [N, W]
        block /= _cell_sums(block)
        out[:, c0:c1] = block
    return out.reshape(code.shape)


DEFAULT_PDF_MIN_OCCUPANCY = 0.02
""":meth:`GridMsg.from_grid`'s ``pdf_min_occupancy``: the histogram of a cell is sent only
where it moves some bin's mass ``P(Occ) P(v_n)`` by more than this from the uniform
histogram's (so never for a cell less likely occupied than this); elsewhere it decodes
as uniform."""

OCCUPANCY_ERROR_BOUND = 0.5 * UNIT_CODE_STEP
""":func:`quantise_occupancy` moves a value by at most this (``2**-16``)."""

# A grid may stand for no more velocity codes than its size limit holds at one byte each
# (a 512 x 512 x 81 grid: 21.2 M), whatever few bytes a payload has.
_GRID_LIMIT_BYTES = 32 * _MIB
_MAX_GRID_CODES = _GRID_LIMIT_BYTES
# The histograms travel sparse when that takes at most this share of the dense
# bytes. Sparse saves copying and hashing bytes (both ends SHA-256 a sealed grid)
# but costs a scatter on decode that a dense payload, viewed in place, does not.
# Measured at 128 x 128 and 256 x 256 x 81 (median of 30, from_grid to to_grid
# with both hashes): below about a third sparse is the cheaper end to end, above
# it dense. decode + to_grid alone is always cheaper dense (by ~25 % at a quarter).
_PDF_MAX_SPARSE_SHARE = 1.0 / 3.0


def quantise_occupancy(occupancy: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.float32]:
    """``P(Occ)`` rounded to the nearest multiple of ``2**-15``, as :meth:`GridMsg.from_grid` does.

    Args:
        occupancy: ``(ndarray[X, Y], float)`` in ``[0, 1]``.

    Returns:
        ``(ndarray[X, Y], float32)``, every value within :data:`OCCUPANCY_ERROR_BOUND`
        (``2**-16``) of the input and exact in float32 (0, 0.5 and 1 unchanged);
        such an array travels as uint16.
    """
    occ = np.asarray(occupancy)
    work = occ if occ.dtype == np.float32 else occ.astype(np.float64)
    scaled = work * UNIT_CODE_ONE  # exact: a power of two, as is the step below
    np.rint(scaled, out=scaled)
    scaled *= UNIT_CODE_STEP
    return scaled.astype(np.float32, copy=False)


def _sends_histogram(
    occupancy: npt.NDArray[np.float32], pdf_min_occupancy: float
) -> npt.NDArray[np.bool_]:
    """``[X, Y]``: the cells whose histogram a grid may carry (compared in float64)."""
    return occupancy >= np.float64(pdf_min_occupancy)


def _departs_from_uniform(
    pdf: torch.Tensor, occupancy: torch.Tensor, threshold: float
) -> npt.NDArray[np.bool_]:
    """``[C]``: the cells where some bin's mass ``P(Occ) P(v_n)`` is more than ``threshold``
    from the uniform histogram's, i.e. ``P(Occ) max_n |p_n - 1/N| > threshold``.

    Args:
        pdf: ``(Tensor[N, C], float32)`` histograms, any positive scale per cell.
        occupancy: ``(Tensor[C], float32)`` ``P(Occ)`` before rounding.

    A cell whose histogram is no histogram (no positive bin, a negative bin, NaN
    or inf) counts as departing, so that quantising it refuses it as before.
    """
    import torch  # noqa: PLC0415  # the grid's own tensors: imported already

    total = pdf.sum(dim=0)  # [C]
    mean = total / pdf.shape[0]
    lowest = pdf.amin(dim=0)  # [C]
    spread = torch.maximum(pdf.amax(dim=0) - mean, mean - lowest)  # [C]
    # Comparisons with NaN (from NaN or inf bins) are false: such a cell departs.
    close = (occupancy * spread <= threshold * total) & (total > 0.0) & (lowest >= 0.0)
    departs: npt.NDArray[np.bool_] = (~close).to("cpu").numpy()
    return departs


def grid_mass_error_bound(num_bins: int, *, pdf_min_occupancy: float) -> tuple[float, float]:
    """``(rtol, atol)`` of the grid's whole round trip, for what the PVO reads.

    The PVO reads, per cell and velocity bin, the mass ``m = P(Occ) * P(v_n)``
    (eq. 5). From :meth:`GridMsg.from_grid` through the wire to
    :meth:`GridMsg.to_grid`, every ``m`` comes back as ``m'`` with
    ``|m' - m| <= atol + rtol * m``.

    Derivation, with ``o, p`` the producer's values, ``o', p'`` the planner's,
    ``e = OCCUPANCY_ERROR_BOUND`` (``|o' - o| <= e``), ``t = pdf_min_occupancy``
    and ``(r, a) = velocity_pdf_error_bound(N)``:

    * a cell at or above the threshold (``o' >= t``) keeps its quantised
      histogram, ``|p' - p| <= a + r p``, so ``|o'p' - op| <= |o' - o| p' +
      o |p' - p| <= e + a + r m`` (as ``p' <= 1`` and ``o <= 1``);
    * a cell below it (``o' < t``, so ``o < t + e``) decodes to the uniform
      ``p' = 1/N``: ``|o'/N - op| <= e/N + o |p - 1/N| < e/N + (t + e) |p - 1/N|``,
      below ``t + e`` as ``|p - 1/N| <= 1 - 1/N``. Over any set of velocities
      (what one cell adds to eq. 7) its mass moves by less than
      ``(t + e)(1 - 1/N) + e``;
    * a cell at or above it whose histogram is near uniform (``t > 0`` and
      ``o max_n |p_n - 1/N| <= t``) decodes to the uniform ``p' = 1/N`` too:
      ``|o'/N - op| <= e/N + o |p - 1/N| <= t + e/N`` in every bin. Over a set
      of velocities its mass moves by up to ``2 o TV(p, uniform)``, which the
      per-bin bound does not cap: in eq. (7) unknown space then counts as the
      paper's model has it (``P(Occ)`` and uniform velocities) rather than as
      the maxima over cells of histograms the prediction spread from what was
      seen (measured on the estimator's grids of the crossroad: ``P_{0:5}``
      lower by 0.005-0.03 in the median over the 21 x 21 velocities, by up to
      0.18 at worst).

    Hence ``rtol = r``, ``atol = max(a, t) + e``: at 81 bins and ``t = 0.02``,
    about ``(0.0452, 0.02002)``; with ``t = 0`` it is the v2 bound plus ``e``.
    Eq. (6) keeps the largest term over cells, which moves by no more than the
    terms do, so every ``P_coll(v_r, k, v_n)`` is within the same bound.
    """
    rtol, pdf_atol = velocity_pdf_error_bound(num_bins)
    return rtol, max(pdf_atol, pdf_min_occupancy) + OCCUPANCY_ERROR_BOUND


# The fields of every grid schema since v2, after the header.
_GRID_COMMON: dict[str, Field] = {
    "geometry": GeometryField(),
    "origin_cell": IntTupleField(length=2, lo=-(2**53), hi=2**53),
    "robot_position_m": FloatTupleField(length=2),
    "robot_yaw_rad": FloatField(),
    "robot_velocity_mps": FloatTupleField(length=2),
    "robot_angular_radps": FloatField(),
    "scan_seq": IntField(lo=-1),
    "scan_stamp_ns": IntField(lo=0),
    "num_objects": IntField(lo=0, hi=MAX_GRID_OBJECTS),
}


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class GridMsg(MessageBase):
    """The dynamic grid (see :mod:`shared.grid`) with the robot state it was built at.

    On the wire (schema version 3), each form lossless, so a message decodes
    to itself (see :mod:`shared.codec`):

    * ``occupancy`` as uint16 multiples of ``2**-15`` (as float32 if some
      value is not one: a grid built by hand);
    * ``velocity_pdf_code`` in one of two forms, decided per message by size
      (:class:`shared.codec.SparseCellArrayField`), both decoding to the same
      array. Sparse: only the cells whose codes are not all
      :data:`PDF_CODE_PEAK` (the uniform histogram), their flat indices
      (uint16 up to 65,536 cells, else uint32) and codes ``[N, M]`` uint8;
      sent when it takes at most a third of the dense bytes. Otherwise dense,
      the whole ``[N, X, Y]`` uint8 array as in v2 (the cells not sent
      holding uniform codes), which decodes without a copy: scattering the
      codes back costs the planner more than a sparse form that saves less
      than two thirds of the bytes repays. A cell less likely occupied than
      ``pdf_min_occupancy`` must be uniform, so only cells at or above it
      carry a histogram (and of those, :meth:`from_grid` sends only the ones
      far enough from uniform);
    * ``labels`` as int8 when every label fits (always with ``K <= 126``),
      else int16.

    :meth:`from_grid` is where the grid loses precision: it rounds the
    occupancy (:func:`quantise_occupancy`), log-quantises the histograms
    (:func:`quantise_velocity_pdf`) and makes uniform the histograms that
    move no bin's mass by more than ``pdf_min_occupancy`` from uniform (all
    the cells below it among them); :func:`grid_mass_error_bound` bounds the
    result. At 128 x 128 x 81 the estimator's grids of the crossroad weigh
    53-57 KB (v2: 1.43 MB; v3 before this rule, which sent the unknown
    cells' near-uniform histograms too: dense, 1.38 MB).

    Attributes:
        geometry: size ``(X, Y)``, cell size, step and velocity range ``V``.
        origin_cell: world cell of the grid's centre cell.
        robot_position_m: ``(x, y)`` in the odometry frame.
        robot_yaw_rad: heading in the odometry frame.
        robot_velocity_mps: ``(vx, vy)`` in the odometry frame.
        robot_angular_radps: turn rate (odometry; 0 for a holonomic robot).
        scan_seq: ``seq`` of the :class:`LaserScan` the grid was last updated
            with; ``-1`` for an oracle grid drawn from the simulator.
        scan_stamp_ns: ``stamp_ns`` of that scan (for an oracle grid, the
            simulation time it was drawn at); the planner copies it into its
            :class:`Proposal` to measure end-to-end latency.
        num_objects: ``K``; labels are ``-1`` free, ``0`` unknown, ``1..K``
            objects, ``K + 1`` the robot.
        occupancy: ``(ndarray[X, Y], float32)`` ``P(Occ)`` in ``[0, 1]``.
        velocity_pdf_code: ``(ndarray[N, X, Y], uint8)`` log-quantised
            velocity histograms (:func:`quantise_velocity_pdf`), all
            :data:`PDF_CODE_PEAK` where ``occupancy < pdf_min_occupancy``;
            read them with :meth:`velocity_pdf` or :meth:`to_grid`.
        labels: ``(ndarray[X, Y], int16)`` in ``[-1, K + 1]``.
        pdf_min_occupancy: in ``[0, 1]``; the histograms of the cells below it
            were not sent, nor those within it of uniform in every bin's mass
            (0, the constructor's default: all were).
    """

    type_tag: ClassVar[str] = "GridMsg"
    schema_version: ClassVar[int] = 3
    # All 16,384 histograms of 128 x 128 x 81 weigh ~1.4 MB; the limit leaves room
    # for a dense 512 x 512 grid (21.5 MB).
    max_payload_bytes: ClassVar[int] = _GRID_LIMIT_BYTES
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        **_GRID_COMMON,
        occupancy=UnitArrayField(ndim=2),
        pdf_min_occupancy=FloatField(lo=0.0, hi=1.0),
        velocity_pdf_code=SparseCellArrayField(
            fill=PDF_CODE_PEAK, max_elements=_MAX_GRID_CODES, max_sparse_share=_PDF_MAX_SPARSE_SHARE
        ),
        labels=NarrowIntArrayField(dtype="<i2", ndim=2, wire_dtypes=("|i1", "<i2")),
    )
    # Earlier wire forms still read (recordings hold them): v2 sent every
    # histogram, float32 occupancy and int16 labels; it decodes with
    # pdf_min_occupancy = 0.
    older_wire_fields: ClassVar[Mapping[int, Mapping[str, Field]]] = MappingProxyType(
        {
            2: _spec(
                **_GRID_COMMON,
                occupancy=ArrayField(dtype="<f4", ndim=2, lo=0.0, hi=1.0),
                velocity_pdf_code=ArrayField(dtype="|u1", ndim=3),
                labels=ArrayField(dtype="<i2", ndim=2),
            )
        }
    )

    geometry: GridGeometry
    origin_cell: tuple[int, int]
    robot_position_m: tuple[float, float]
    robot_yaw_rad: float
    robot_velocity_mps: tuple[float, float]
    scan_seq: int
    scan_stamp_ns: int
    num_objects: int
    occupancy: npt.NDArray[np.float32]
    velocity_pdf_code: npt.NDArray[np.uint8]
    labels: npt.NDArray[np.int16]
    robot_angular_radps: float = 0.0
    pdf_min_occupancy: float = 0.0

    def _check_consistency(self) -> None:
        x, y = self.geometry.size_cells
        n = self.geometry.num_velocity_bins
        for name, want in (
            ("occupancy", (x, y)),
            ("velocity_pdf_code", (n, x, y)),
            ("labels", (x, y)),
        ):
            shape = getattr(self, name).shape
            if shape != want:
                raise ValueError(f"GridMsg.{name}: shape {shape} does not match geometry {want}")
        lo, hi = int(self.labels.min()), int(self.labels.max())
        if lo < -1 or hi > self.num_objects + 1:
            raise ValueError(
                f"GridMsg.labels: values in [{lo}, {hi}], expected within "
                f"[-1, {self.num_objects + 1}] for num_objects={self.num_objects}"
            )
        code = self.velocity_pdf_code
        not_peaked = code.max(axis=0) != PDF_CODE_PEAK  # [X, Y]
        if not_peaked.any():
            ix, iy = (int(i[0]) for i in np.nonzero(not_peaked))
            raise ValueError(
                f"GridMsg.velocity_pdf_code: cell ({ix}, {iy}) has no bin at code "
                f"{PDF_CODE_PEAK} (not a quantised histogram)"
            )
        dropped = ~_sends_histogram(self.occupancy, self.pdf_min_occupancy)  # [X, Y]
        if dropped.any():
            kept_anyway = dropped & (code.min(axis=0) != PDF_CODE_PEAK)  # [X, Y]
            if kept_anyway.any():
                ix, iy = (int(i[0]) for i in np.nonzero(kept_anyway))
                raise ValueError(
                    f"GridMsg.velocity_pdf_code: cell ({ix}, {iy}) has occupancy "
                    f"{float(self.occupancy[ix, iy])} below pdf_min_occupancy "
                    f"{self.pdf_min_occupancy} but a histogram that is not uniform "
                    f"(codes all {PDF_CODE_PEAK})"
                )

    def velocity_pdf(self) -> npt.NDArray[np.float32]:
        """Dequantised histograms, ``(ndarray[N, X, Y], float32)``, summing to 1 per cell.

        The same values as ``dequantise_velocity_pdf(velocity_pdf_code)``; uniform
        cells (all the dropped ones) are filled, not dequantised.
        """
        code = self.velocity_pdf_code
        n = code.shape[0]
        flat = code.reshape(n, -1)  # [N, XY]
        cells = np.flatnonzero(flat.min(axis=0) != PDF_CODE_PEAK)  # [M]
        if 2 * cells.size > flat.shape[1]:  # mostly not uniform: one pass is cheaper
            return dequantise_velocity_pdf(code)
        sent = dequantise_velocity_pdf(np.take(flat, cells, axis=1)[:, :, None])[:, :, 0]  # [N, M]
        uniform = np.float32(1.0) / np.float32(n)  # what dequantising all-peak codes gives
        pdf = scatter_columns(sent, cells, num_columns=flat.shape[1], fill=uniform)  # [N, XY]
        return pdf.reshape(code.shape)

    @classmethod
    def from_grid(
        cls,
        grid: DynamicGrid,
        *,
        seq: int,
        stamp_ns: int,
        robot_position_m: tuple[float, float],
        robot_yaw_rad: float,
        robot_velocity_mps: tuple[float, float],
        scan_seq: int,
        scan_stamp_ns: int,
        robot_angular_radps: float = 0.0,
        pdf_min_occupancy: float = DEFAULT_PDF_MIN_OCCUPANCY,
    ) -> GridMsg:
        """Message of a :class:`shared.grid.DynamicGrid`: occupancy rounded, histograms
        quantised, and uniform where they move no bin's mass ``P(Occ) P(v_n)`` by more
        than ``pdf_min_occupancy`` (below it, every histogram; 0: none is dropped; see
        :func:`grid_mass_error_bound`).

        When at most half the cells are kept, only their histograms are
        quantised (and checked), and only they leave the grid's device.
        """
        occupancy = quantise_occupancy(grid.occupancy.detach().to("cpu").numpy())
        x, y = grid.geometry.size_cells
        n = grid.geometry.num_velocity_bins
        keep = _sends_histogram(occupancy, pdf_min_occupancy).reshape(x * y)  # [XY]
        pdf = grid.velocity_pdf.detach().reshape(n, x * y)  # [N, XY]
        if pdf_min_occupancy > 0.0 and keep.any():
            keep &= _departs_from_uniform(
                pdf, grid.occupancy.detach().reshape(x * y), pdf_min_occupancy
            )
        kept = np.flatnonzero(keep)  # [M]
        if 2 * kept.size > x * y:  # gathering and scattering would cost more than they save
            flat_code = quantise_velocity_pdf(pdf.to("cpu").numpy()[:, :, None])[:, :, 0]
            # max(code, 255) = 255 in the dropped cells, max(code, 0) = code in the others.
            blank = np.where(keep, 0, PDF_CODE_PEAK).astype(np.uint8)  # [XY]
            np.maximum(flat_code, blank[None, :], out=flat_code)  # [N, XY]
        elif kept.size:
            import torch  # noqa: PLC0415  # the grid's own tensors: imported already

            index = torch.from_numpy(kept).to(pdf.device)
            picked = pdf.index_select(1, index).to("cpu").numpy()  # [N, M]
            sent = quantise_velocity_pdf(picked[:, :, None])[:, :, 0]  # [N, M]
            flat_code = scatter_columns(sent, kept, num_columns=x * y, fill=PDF_CODE_PEAK)
        else:
            flat_code = np.full((n, x * y), PDF_CODE_PEAK, dtype=np.uint8)  # [N, XY]
        code = flat_code.reshape(n, x, y)
        code.flags.writeable = False  # fresh array: the message may keep it as is
        occupancy.flags.writeable = False
        labels_i64 = grid.labels.detach().to("cpu").numpy()
        if labels_i64.size and (labels_i64.min() < -1 or labels_i64.max() > MAX_GRID_OBJECTS + 1):
            raise ValueError("labels: values outside the int16 range the message carries")
        return cls(
            seq=seq,
            stamp_ns=stamp_ns,
            geometry=grid.geometry,
            origin_cell=grid.origin_cell,
            robot_position_m=robot_position_m,
            robot_yaw_rad=robot_yaw_rad,
            robot_velocity_mps=robot_velocity_mps,
            robot_angular_radps=robot_angular_radps,
            scan_seq=scan_seq,
            scan_stamp_ns=scan_stamp_ns,
            num_objects=grid.num_objects,
            occupancy=occupancy,
            velocity_pdf_code=code,
            labels=labels_i64.astype(np.int16),
            pdf_min_occupancy=pdf_min_occupancy,
        )

    def to_grid(self) -> DynamicGrid:
        """The grid as torch tensors (float32; labels int64), pdf renormalised per cell."""
        # torch takes ~2 s to import; only the services that build or read grids
        # should pay for it, not every process that imports the contracts.
        import torch  # noqa: PLC0415

        from shared.grid import DynamicGrid  # noqa: PLC0415

        return DynamicGrid(
            geometry=self.geometry,
            origin_cell=self.origin_cell,
            occupancy=torch.from_numpy(self.occupancy.copy()),
            velocity_pdf=torch.from_numpy(self.velocity_pdf()),
            labels=torch.from_numpy(self.labels.astype(np.int64)),
            num_objects=self.num_objects,
        )


# --- planning and control -----------------------------------------------------------


# The frames a proposal's velocity can be in: one per robot kind (see Proposal).
PROPOSAL_FRAMES: tuple[str, ...] = ("odom", "base_link")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Proposal(MessageBase):
    """The planner's velocity for the next step, with why.

    Attributes:
        velocity_mps: ``(vx, vy)`` in the odometry frame; when ``braking``, the
            emergency-braking velocity (current speed reduced by the maximum
            deceleration).
        braking: no candidate velocity was safe (the paper's control rule).
        t_coll_s: ``T_coll`` of the chosen velocity (eq. 11), in seconds.
        p_collision: ``P_{0:T}`` of the chosen velocity, in ``[0, 1]``.
        num_safe: candidates found safe; ``num_candidates``: candidates studied.
        compute_ms: planning time for this grid.
        grid_seq: ``seq`` of the :class:`GridMsg` this answers.
        scan_seq: that grid's ``scan_seq`` (the simulator step it answers, in lockstep).
        scan_stamp_ns: that grid's ``scan_stamp_ns`` (end-to-end latency).
        evasive: no candidate was safe and the planner took the least risky move
            instead of braking (pvonav's rule); the supervisor forwards it.
        stalled: no progress along the route for the planner's stall timeout.
        frame_id: ``"odom"`` (a holonomic robot: ``velocity_mps`` is ``(vx, vy)``
            in the odometry frame) or ``"base_link"`` (a differential-drive
            robot: ``velocity_mps`` is ``(v, 0)``, the forward speed in the
            body frame, and ``angular_radps`` its turn rate).
        angular_radps: rotation rate about z (0 for a holonomic robot).
    """

    type_tag: ClassVar[str] = "Proposal"
    schema_version: ClassVar[int] = 2
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        velocity_mps=FloatTupleField(length=2),
        braking=BoolField(),
        t_coll_s=FloatField(lo=0.0),
        p_collision=FloatField(lo=0.0, hi=1.0),
        num_safe=IntField(lo=0),
        num_candidates=IntField(lo=0),
        compute_ms=FloatField(lo=0.0),
        grid_seq=IntField(lo=0),
        scan_seq=IntField(lo=-1),
        scan_stamp_ns=IntField(lo=0),
        evasive=BoolField(),
        stalled=BoolField(),
        frame_id=StrField(choices=PROPOSAL_FRAMES),
        angular_radps=FloatField(),
    )

    velocity_mps: tuple[float, float]
    braking: bool
    t_coll_s: float
    p_collision: float
    num_safe: int
    num_candidates: int
    compute_ms: float
    grid_seq: int
    scan_seq: int
    scan_stamp_ns: int
    evasive: bool = False
    stalled: bool = False
    frame_id: str = "odom"
    angular_radps: float = 0.0

    def _check_consistency(self) -> None:
        if self.frame_id == "base_link" and self.velocity_mps[1] != 0.0:
            raise ValueError(
                f"Proposal.velocity_mps: {self.velocity_mps} in base_link; a differential-drive "
                "robot has no sideways speed (expected (v, 0))"
            )
        if self.frame_id == "odom" and self.angular_radps != 0.0:
            raise ValueError(
                f"Proposal.angular_radps: {self.angular_radps} in the odom frame; only a "
                "differential-drive proposal (base_link) turns"
            )
        if self.evasive and self.braking:
            raise ValueError("Proposal.evasive: an evasive move is not a brake (braking is set)")
        if self.num_safe > self.num_candidates:
            raise ValueError(
                f"Proposal.num_safe: {self.num_safe} above num_candidates {self.num_candidates}"
            )


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class RouteMsg(MessageBase):
    """The planner's global route (``planner/route``), published whenever it changes.

    Attributes:
        frame_id: the frame of the points (the odometry frame).
        points_m: ``(ndarray[P, 2], float64)`` from where the robot was to the goal;
            ``P = 0`` when there is no route to the goal.
        length_m: the route's length.
        goal_m: the goal it leads to.
    """

    type_tag: ClassVar[str] = "RouteMsg"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        frame_id=StrField(),
        points_m=ArrayField(dtype="<f8", ndim=2),
        length_m=FloatField(lo=0.0),
        goal_m=FloatTupleField(length=2),
    )

    frame_id: str
    points_m: npt.NDArray[np.float64]
    length_m: float
    goal_m: tuple[float, float]

    def _check_consistency(self) -> None:
        shape = self.points_m.shape
        if shape[1:] != (2,) or shape[0] == 1:
            raise ValueError(
                f"RouteMsg.points_m: shape {shape}, expected (P, 2) with P = 0 or P >= 2"
            )


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Twist(MessageBase):
    """Velocity command to the robot (``geometry_msgs/TwistStamped``), supervisor only.

    Attributes:
        frame_id: frame of the velocities; the stack sends ``"odom"`` (see
            the module notes on frames).
        linear_mps: ``(x, y, z)``.
        angular_radps: ``(x, y, z)``.
        source_seq: ``seq`` of the :class:`Proposal` forwarded; ``-1`` when the
            supervisor commands on its own (braking with no proposal, e-stop).
        scan_seq: the forwarded proposal's ``scan_seq`` (the simulator step
            it answers, for lockstep); ``-1`` when none.
        braking: this command brakes (a fault, e-stop or the planner's brake).
        reason: why, for the log; empty when forwarding a proposal as is.
    """

    type_tag: ClassVar[str] = "Twist"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        frame_id=StrField(),
        linear_mps=FloatTupleField(length=3),
        angular_radps=FloatTupleField(length=3),
        source_seq=IntField(lo=-1),
        scan_seq=IntField(lo=-1),
        braking=BoolField(),
        reason=StrField(),
    )

    frame_id: str
    linear_mps: tuple[float, float, float]
    angular_radps: tuple[float, float, float]
    source_seq: int
    scan_seq: int
    braking: bool
    reason: str


SupervisorStateName = Literal["waiting", "running", "braking", "stopped", "estop"]
SUPERVISOR_STATES: tuple[SupervisorStateName, ...] = (
    "waiting",
    "running",
    "braking",
    "stopped",
    "estop",
)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SupervisorState(MessageBase):
    """The supervisor's state machine, published on every change and periodically.

    Attributes:
        state: ``"waiting"`` (no valid proposal yet), ``"running"``
            (forwarding proposals), ``"braking"`` (a fault: stale or missing
            proposal, dead service, planner brake), ``"stopped"`` (at rest
            after braking), ``"estop"`` (e-stop engaged; zero commands).
        reason: why it is in that state.
        since_ns: when it entered it (supervisor clock).
        num_commands: ``cmd_vel`` messages sent.
        num_proposals: proposals accepted.
        num_rejected: messages refused (undecodable, out of order).
        num_stale: proposals missing their deadline.
        num_brakes: entries into ``"braking"``.
        stalled: the latest accepted proposal says the robot makes no progress
            along its route (the planner's stall timeout).
    """

    type_tag: ClassVar[str] = "SupervisorState"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        state=StrField(choices=SUPERVISOR_STATES),
        reason=StrField(),
        since_ns=IntField(lo=0),
        num_commands=IntField(lo=0),
        num_proposals=IntField(lo=0),
        num_rejected=IntField(lo=0),
        num_stale=IntField(lo=0),
        num_brakes=IntField(lo=0),
        stalled=BoolField(),
    )

    state: SupervisorStateName
    reason: str
    since_ns: int
    num_commands: int
    num_proposals: int
    num_rejected: int
    num_stale: int
    num_brakes: int
    stalled: bool = False


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class EStop(MessageBase):
    """Emergency stop: ``engaged`` latches the supervisor into zero commands.

    Attributes:
        engaged: engage (anyone may) or release (signed with the command key only).
        source: who sent it, for the log.
        nonce: random per message (hex); a release is accepted once, while fresh
            (see ``services.supervisor.release``). Empty in an engage is fine.
    """

    type_tag: ClassVar[str] = "EStop"
    schema_version: ClassVar[int] = 2
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        engaged=BoolField(), source=StrField(), nonce=StrField(max_chars=64)
    )

    engaged: bool
    source: str
    nonce: str = ""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ServiceStats(MessageBase):
    """A service's counters, published every second and once more as it stops.

    Attributes:
        service: the service's name.
        messages_in: messages received and accepted.
        messages_out: messages published.
        rejected: messages refused (undecodable, invalid, out of order).
        faults: faults the service detected or acted on.
        last_fault: the latest fault, or empty.
        uptime_s: seconds since the service started.
        final: this is the last report (the service is stopping).
    """

    type_tag: ClassVar[str] = "ServiceStats"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        service=StrField(),
        messages_in=IntField(lo=0),
        messages_out=IntField(lo=0),
        rejected=IntField(lo=0),
        faults=IntField(lo=0),
        last_fault=StrField(),
        uptime_s=FloatField(lo=0.0),
        final=BoolField(),
    )

    service: str
    messages_in: int
    messages_out: int
    rejected: int
    faults: int
    last_fault: str
    uptime_s: float
    final: bool


# --- navigation --------------------------------------------------------------------

GOAL_FRAMES: tuple[str, ...] = ("odom", "map")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Goal(MessageBase):
    """Where the robot should go (``nav/goal``; ``geometry_msgs/PoseStamped`` from ROS 2).

    The planner follows the latest goal at once, replacing the scenario's.

    Attributes:
        frame_id: ``"odom"`` or ``"map"``. pvonav has no localisation: the
            static map (``--map``) is given in the odometry frame, so both
            name the same frame; ``"map"`` is accepted for what ROS tools send.
        position_m: ``(x, y)`` of the goal in that frame.
        yaw_rad: the heading wanted at the goal, or None for any heading.
        source: who sent it (``"pvonav goal"``, ``"ros2_bridge"``), for the log.
    """

    type_tag: ClassVar[str] = "Goal"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        frame_id=StrField(choices=GOAL_FRAMES),
        position_m=FloatTupleField(length=2),
        yaw_rad=OptionalFloatField(lo=-math.pi, hi=math.pi),
        source=StrField(),
    )

    frame_id: str
    position_m: tuple[float, float]
    yaw_rad: float | None
    source: str


NavStateName = Literal["idle", "moving", "arrived", "stalled", "blocked"]
NAV_STATES: tuple[NavStateName, ...] = ("idle", "moving", "arrived", "stalled", "blocked")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class NavStatus(MessageBase):
    """Where the navigation stands (``nav/status``), on every change and every second.

    Attributes:
        state: ``"idle"`` (no goal, or no grid yet), ``"moving"`` (making progress
            towards the goal), ``"arrived"`` (within the goal's tolerance),
            ``"stalled"`` (no progress along the route for the planner's stall
            timeout; it replans round what stands still), ``"blocked"`` (no route to
            the goal through the known map).
        reason: why, in words.
        goal_m: the goal followed, in the odometry frame.
        goal_seq: ``seq`` of the :class:`Goal` message followed; ``-1`` for the
            scenario's own goal.
        remaining_m: distance left along the route (straight line when there is
            no route); ``+inf`` before the first grid.
        since_ns: when the state was entered (planner clock).
    """

    type_tag: ClassVar[str] = "NavStatus"
    wire_fields: ClassVar[Mapping[str, Field]] = _spec(
        state=StrField(choices=NAV_STATES),
        reason=StrField(),
        goal_m=FloatTupleField(length=2),
        goal_seq=IntField(lo=-1),
        remaining_m=FloatField(lo=0.0, allow_pos_inf=True),
        since_ns=IntField(lo=0),
    )

    state: NavStateName
    reason: str
    goal_m: tuple[float, float]
    goal_seq: int
    remaining_m: float
    since_ns: int


# --- codec --------------------------------------------------------------------------

Message = (
    LaserScan
    | Odometry
    | GroundTruth
    | GridMsg
    | Proposal
    | RouteMsg
    | Twist
    | SupervisorState
    | EStop
    | ServiceStats
    | Goal
    | NavStatus
)
_M = TypeVar("_M", bound=MessageBase)

MESSAGE_TYPES: Mapping[str, type[Message]] = MappingProxyType(
    {
        cls.type_tag: cls
        for cls in (
            LaserScan,
            Odometry,
            GroundTruth,
            GridMsg,
            Proposal,
            RouteMsg,
            Twist,
            SupervisorState,
            EStop,
            ServiceStats,
            Goal,
            NavStatus,
        )
    }
)
MAX_PAYLOAD_BYTES = max(cls.max_payload_bytes for cls in MESSAGE_TYPES.values())

for _cls in MESSAGE_TYPES.values():
    # A field missing from the wire spec would silently not travel.
    assert set(_cls.wire_fields) == {f.name for f in fields(_cls)}, _cls


def encode(msg: MessageBase) -> bytes:
    """msgpack bytes of a message.

    Raises:
        CodecError: the payload would exceed the type's ``max_payload_bytes``
            (the receiver would refuse it).
    """
    cls = type(msg)
    if cls.type_tag not in MESSAGE_TYPES:
        raise CodecError(f"{cls.__name__} is not a message type")
    body: dict[str, object] = {"type": cls.type_tag, "schema_version": cls.schema_version}
    for name, spec in cls.wire_fields.items():
        body[name] = spec.pack(getattr(msg, name))
    payload = pack_map(body)
    if len(payload) > cls.max_payload_bytes:
        raise CodecError(
            f"{cls.type_tag}: payload of {len(payload)} bytes over the "
            f"{cls.max_payload_bytes}-byte limit"
        )
    return payload


def _build(cls: type[_M], body: dict[str, object]) -> _M:
    tag = cls.type_tag
    version = body.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise CodecError(f"{tag}.schema_version: missing or not an int")
    specs = cls.wire_fields if version == cls.schema_version else cls.older_wire_fields.get(version)
    if specs is None:
        raise CodecError(f"{tag}.schema_version: {version}, this build reads {cls.schema_version}")
    names = set(body) - {"type", "schema_version"}
    expected = set(specs)
    if missing := sorted(expected - names):
        raise CodecError(f"{tag}: missing field(s) {missing}")
    if extra := sorted(names - expected):
        raise CodecError(f"{tag}: unknown field(s) {extra}")
    values: dict[str, Any] = {
        name: spec.unpack(body[name], name=f"{tag}.{name}") for name, spec in specs.items()
    }
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        # The constructor names the field; the type is the same contract.
        raise CodecError(str(exc)) from None


def _tag_of(body: dict[str, object]) -> str:
    tag = body.get("type")
    if not isinstance(tag, str):
        raise CodecError("type: missing or not a str")
    return tag


@overload
def decode(message_type: type[_M], payload: bytes | bytearray | memoryview) -> _M: ...
@overload
def decode(message_type: str, payload: bytes | bytearray | memoryview) -> Message: ...
def decode(message_type: type[MessageBase] | str, payload: bytes | bytearray | memoryview) -> Any:
    """Decode a payload that must be of ``message_type`` (a class or its type tag).

    Raises:
        CodecError: for anything but a valid message of that type (and for
            nothing else, whatever the bytes).
    """
    cls: type[MessageBase]
    if isinstance(message_type, str):
        found = MESSAGE_TYPES.get(message_type)
        if found is None:
            raise CodecError(f"type: unknown message type tag {message_type!r}")
        cls = found
    else:
        cls = message_type
        if MESSAGE_TYPES.get(getattr(cls, "type_tag", "")) is not cls:
            raise CodecError(f"{getattr(cls, '__name__', cls)!r} is not a message type")
    body = unpack_map(payload, max_bytes=cls.max_payload_bytes, what=cls.type_tag)
    tag = _tag_of(body)
    if tag != cls.type_tag:
        raise CodecError(f"type: {tag!r}, expected {cls.type_tag!r}")
    return _build(cls, body)


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any message type, by the type tag it carries."""
    body = unpack_map(payload, max_bytes=MAX_PAYLOAD_BYTES, what="message")
    tag = _tag_of(body)
    cls = MESSAGE_TYPES.get(tag)
    if cls is None:
        raise CodecError(f"type: unknown message type tag {tag!r}")
    size = memoryview(payload).nbytes
    if size > cls.max_payload_bytes:
        raise CodecError(
            f"{tag}: payload of {size} bytes over the {cls.max_payload_bytes}-byte limit"
        )
    return _build(cls, body)
