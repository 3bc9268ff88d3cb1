"""Message contracts: round trips, strict refusals, fuzzing, the grid's weight and error."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared.codec import SparseCellArrayField
from shared.geometry import GridGeometry
from shared.grid import DynamicGrid
from shared.messages import (
    GOAL_FRAMES,
    MESSAGE_TYPES,
    NAV_STATES,
    OCCUPANCY_ERROR_BOUND,
    PDF_CODE_PEAK,
    PDF_MIN_RATIO,
    CodecError,
    EStop,
    Goal,
    GridMsg,
    GroundTruth,
    LaserScan,
    Message,
    NavStatus,
    Odometry,
    Proposal,
    RouteMsg,
    ServiceStats,
    SupervisorState,
    Twist,
    decode,
    decode_any,
    dequantise_velocity_pdf,
    encode,
    quantise_occupancy,
    quantise_velocity_pdf,
    quaternion_from_yaw,
    velocity_pdf_error_bound,
    yaw_from_quaternion,
)

INT64_MAX = 2**63 - 1

# --- strategies for valid messages --------------------------------------------------

u64 = st.integers(0, INT64_MAX)
finite = st.floats(allow_nan=False, allow_infinity=False)
nonneg = st.floats(0.0, 1e9, allow_nan=False)
text = st.text(max_size=40)
vec2 = st.tuples(finite, finite)
vec3 = st.tuples(finite, finite, finite)


@st.composite
def laser_scans(draw: st.DrawFn) -> LaserScan:
    beams = draw(st.integers(1, 64))
    angle_min = draw(st.floats(-math.pi, 0.0))
    if beams == 1:
        inc = draw(st.floats(1e-3, 0.1))
        angle_max = angle_min
    else:
        inc = draw(st.floats(1e-3, math.pi / (beams - 1)))
        angle_max = angle_min + inc * (beams - 1)
    range_min = draw(st.floats(0.0, 1.0))
    ranges = draw(
        hnp.arrays(
            np.float32,
            beams,
            elements=st.one_of(st.floats(0.0, 100.0, width=32), st.just(math.inf)),
        )
    )
    intensities = draw(
        st.one_of(
            st.just(np.zeros(0, np.float32)),
            hnp.arrays(np.float32, beams, elements=st.floats(-1e3, 1e3, width=32)),
        )
    )
    return LaserScan(
        seq=draw(u64),
        stamp_ns=draw(u64),
        frame_id=draw(text),
        angle_min_rad=angle_min,
        angle_max_rad=angle_max,
        angle_increment_rad=inc,
        time_increment_s=draw(st.floats(0.0, 1e-3)),
        scan_time_s=draw(st.floats(0.0, 1.0)),
        range_min_m=range_min,
        range_max_m=range_min + draw(st.floats(0.1, 100.0)),
        ranges_m=ranges,
        intensities=intensities,
    )


covariances = st.one_of(
    st.none(), hnp.arrays(np.float64, 36, elements=st.floats(-1e6, 1e6, allow_nan=False))
)


@st.composite
def odometries(draw: st.DrawFn) -> Odometry:
    return Odometry(
        seq=draw(u64),
        stamp_ns=draw(u64),
        frame_id=draw(text),
        child_frame_id=draw(text),
        position_m=draw(vec3),
        orientation_xyzw=quaternion_from_yaw(draw(st.floats(-math.pi, math.pi))),
        linear_mps=draw(vec3),
        angular_radps=draw(vec3),
        pose_covariance=draw(covariances),
        twist_covariance=draw(covariances),
    )


@st.composite
def ground_truths(draw: st.DrawFn) -> GroundTruth:
    m = draw(st.integers(0, 6))
    elems = st.floats(-1e4, 1e4, allow_nan=False)
    return GroundTruth(
        seq=draw(u64),
        stamp_ns=draw(u64),
        robot_position_m=draw(vec2),
        robot_velocity_mps=draw(vec2),
        obstacle_positions_m=draw(hnp.arrays(np.float64, (m, 2), elements=elems)),
        obstacle_velocities_mps=draw(hnp.arrays(np.float64, (m, 2), elements=elems)),
        obstacle_radii_m=draw(hnp.arrays(np.float64, m, elements=st.floats(0.0, 10.0))),
        collision=draw(st.booleans()),
        clearance_m=draw(st.one_of(finite, st.just(math.inf))),
        step=draw(u64),
        reached_goal=draw(st.booleans()),
        done=draw(st.booleans()),
    )


def random_grid_msg(
    rng: np.random.Generator,
    *,
    size: tuple[int, int],
    v: int,
    threshold: float = 0.0,
    dyadic: bool = False,
    num_objects: int | None = None,
    **kw: Any,
) -> GridMsg:
    """A valid grid: random peaked codes, a tenth of the cells uniform, and uniform
    below ``threshold``; occupancy on the 2**-15 grid if ``dyadic`` (as from_grid sends it)."""
    geometry = GridGeometry(
        size_cells=size, cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=v
    )
    n, (x, y) = geometry.num_velocity_bins, size
    k = int(rng.integers(0, 5)) if num_objects is None else num_objects
    occupancy = rng.uniform(0.0, 1.0, size=(x, y)).astype(np.float32)
    if dyadic:
        occupancy = quantise_occupancy(occupancy)
    code = rng.integers(0, 256, size=(n, x, y), dtype=np.uint8)
    # Put every cell's peak at code 255, as the quantiser does.
    peak = rng.integers(0, n, size=(x, y))
    np.put_along_axis(code, peak[None], PDF_CODE_PEAK, axis=0)
    code[:, (rng.random((x, y)) < 0.1) | (occupancy < threshold)] = PDF_CODE_PEAK
    fields: dict[str, Any] = {
        "seq": int(rng.integers(0, 1000)),
        "stamp_ns": int(rng.integers(0, 10**18)),
        "geometry": geometry,
        "origin_cell": (int(rng.integers(-1000, 1000)), int(rng.integers(-1000, 1000))),
        "robot_position_m": (float(rng.normal()), float(rng.normal())),
        "robot_yaw_rad": float(rng.uniform(-math.pi, math.pi)),
        "robot_velocity_mps": (float(rng.normal()), float(rng.normal())),
        "scan_seq": int(rng.integers(-1, 1000)),
        "scan_stamp_ns": int(rng.integers(0, 10**18)),
        "num_objects": k,
        "occupancy": occupancy,
        "velocity_pdf_code": code,
        "labels": rng.integers(-1, k + 2, size=(x, y)).astype(np.int16),
        "pdf_min_occupancy": threshold,
    }
    fields.update(kw)
    return GridMsg(**fields)


@st.composite
def grid_msgs(draw: st.DrawFn) -> GridMsg:
    size = (draw(st.integers(3, 7)), draw(st.integers(3, 7)))
    v = draw(st.integers(0, min(1, (min(size) - 1) // 2)))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    return random_grid_msg(
        rng,
        size=size,
        v=v,
        threshold=draw(st.sampled_from([0.0, 0.02, 0.5, 1.0])),
        dyadic=draw(st.booleans()),
        num_objects=draw(st.sampled_from([None, 126, 300])),  # labels int8 or int16
    )


@st.composite
def proposals(draw: st.DrawFn) -> Proposal:
    candidates = draw(st.integers(0, 10_000))
    braking = draw(st.booleans())
    diff_drive = draw(st.booleans())
    velocity = draw(vec2)
    return Proposal(
        seq=draw(u64),
        stamp_ns=draw(u64),
        velocity_mps=(velocity[0], 0.0) if diff_drive else velocity,
        frame_id="base_link" if diff_drive else "odom",
        angular_radps=draw(st.floats(-10.0, 10.0)) if diff_drive else 0.0,
        braking=braking,
        t_coll_s=draw(nonneg),
        p_collision=draw(st.floats(0.0, 1.0)),
        num_safe=draw(st.integers(0, candidates)),
        num_candidates=candidates,
        compute_ms=draw(nonneg),
        grid_seq=draw(u64),
        scan_seq=draw(st.integers(-1, INT64_MAX)),
        scan_stamp_ns=draw(u64),
        evasive=not braking and draw(st.booleans()),
        stalled=draw(st.booleans()),
    )


@st.composite
def routes(draw: st.DrawFn) -> RouteMsg:
    count = draw(st.sampled_from([0, 2, 3, 7]))
    elems = st.floats(-1e4, 1e4, allow_nan=False)
    return RouteMsg(
        seq=draw(u64),
        stamp_ns=draw(u64),
        frame_id=draw(text),
        points_m=draw(hnp.arrays(np.float64, (count, 2), elements=elems)),
        length_m=draw(nonneg),
        goal_m=draw(vec2),
    )


twists = st.builds(
    Twist,
    seq=u64,
    stamp_ns=u64,
    frame_id=text,
    linear_mps=vec3,
    angular_radps=vec3,
    source_seq=st.integers(-1, INT64_MAX),
    scan_seq=st.integers(-1, INT64_MAX),
    braking=st.booleans(),
    reason=st.text(max_size=256),
)
supervisor_states = st.builds(
    SupervisorState,
    seq=u64,
    stamp_ns=u64,
    state=st.sampled_from(["waiting", "running", "braking", "stopped", "estop"]),
    reason=text,
    since_ns=u64,
    num_commands=u64,
    num_proposals=u64,
    num_rejected=u64,
    num_stale=u64,
    num_brakes=u64,
    stalled=st.booleans(),
)
estops = st.builds(
    EStop,
    seq=u64,
    stamp_ns=u64,
    engaged=st.booleans(),
    source=text,
    nonce=st.text(alphabet="0123456789abcdef", max_size=64),
)
service_stats = st.builds(
    ServiceStats,
    seq=u64,
    stamp_ns=u64,
    service=text,
    messages_in=u64,
    messages_out=u64,
    rejected=u64,
    faults=u64,
    last_fault=text,
    uptime_s=nonneg,
    final=st.booleans(),
)

goals = st.builds(
    Goal,
    seq=u64,
    stamp_ns=u64,
    frame_id=st.sampled_from(GOAL_FRAMES),
    position_m=vec2,
    yaw_rad=st.none() | st.floats(-math.pi, math.pi),
    source=text,
)
nav_statuses = st.builds(
    NavStatus,
    seq=u64,
    stamp_ns=u64,
    state=st.sampled_from(NAV_STATES),
    reason=text,
    goal_m=vec2,
    goal_seq=st.integers(-1, INT64_MAX),
    remaining_m=nonneg | st.just(math.inf),
    since_ns=u64,
)

STRATEGIES: dict[type[Any], st.SearchStrategy[Any]] = {
    LaserScan: laser_scans(),
    Odometry: odometries(),
    GroundTruth: ground_truths(),
    GridMsg: grid_msgs(),
    Proposal: proposals(),
    RouteMsg: routes(),
    Twist: twists,
    SupervisorState: supervisor_states,
    EStop: estops,
    ServiceStats: service_stats,
    Goal: goals,
    NavStatus: nav_statuses,
}
any_message = st.one_of(*STRATEGIES.values())


def test_strategies_cover_every_message_type() -> None:
    assert {cls.type_tag for cls in STRATEGIES} == set(MESSAGE_TYPES)


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.type_tag)
def test_round_trip(cls: type[Any]) -> None:
    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(msg=STRATEGIES[cls])
    def check(msg: Message) -> None:
        payload = encode(msg)
        assert decode(cls, payload) == msg
        assert decode(cls.type_tag, payload) == msg
        assert decode_any(payload) == msg
        # Byte-stable: re-encoding the decoded message gives the same payload.
        assert encode(decode(cls, payload)) == payload

    check()


def test_equality_compares_array_contents() -> None:
    rng = np.random.default_rng(1)
    a = random_grid_msg(rng, size=(5, 5), v=1)
    occ = a.occupancy.copy()
    occ[0, 0] = 1.0 - occ[0, 0]
    b = random_grid_msg(np.random.default_rng(1), size=(5, 5), v=1, occupancy=occ)
    assert a == random_grid_msg(np.random.default_rng(1), size=(5, 5), v=1)
    assert a != b
    assert a != "not a message"


def test_message_arrays_are_read_only_copies() -> None:
    ranges = np.ones(3, np.float32)
    scan = LaserScan(
        seq=0, stamp_ns=0, frame_id="laser", angle_min_rad=0.0, angle_max_rad=0.2,
        angle_increment_rad=0.1, time_increment_s=0.0, scan_time_s=0.1,
        range_min_m=0.0, range_max_m=5.0, ranges_m=ranges, intensities=np.zeros(0, np.float32),
    )  # fmt: skip
    ranges[0] = 7.0
    assert scan.ranges_m[0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        scan.ranges_m[0] = 2.0
    decoded = decode(LaserScan, encode(scan))
    with pytest.raises(ValueError, match="read-only"):
        decoded.ranges_m[0] = 2.0


def test_constructor_takes_ints_for_floats_and_wider_dtypes() -> None:
    scan = LaserScan(
        seq=0, stamp_ns=0, frame_id="", angle_min_rad=0, angle_max_rad=1,
        angle_increment_rad=1, time_increment_s=0, scan_time_s=0, range_min_m=0,
        range_max_m=5, ranges_m=np.array([1.0, np.inf]), intensities=np.array([], np.float64),
    )  # fmt: skip
    assert isinstance(scan.angle_max_rad, float)
    assert scan.ranges_m.dtype == np.dtype("<f4")
    assert decode(LaserScan, encode(scan)) == scan


# --- strict refusals, each naming the field ----------------------------------------------


def _scan(**kw: Any) -> LaserScan:
    fields: dict[str, Any] = {
        "seq": 1, "stamp_ns": 2, "frame_id": "laser", "angle_min_rad": -0.5,
        "angle_max_rad": 0.5, "angle_increment_rad": 0.25, "time_increment_s": 0.0,
        "scan_time_s": 0.1, "range_min_m": 0.1, "range_max_m": 10.0,
        "ranges_m": np.array([1.0, 2.0, np.inf, 3.0, 4.0], np.float32),
        "intensities": np.zeros(0, np.float32),
    }  # fmt: skip
    fields.update(kw)
    return LaserScan(**fields)


def _body(msg: Message) -> dict[str, Any]:
    body = msgpack.unpackb(encode(msg), raw=False)
    assert isinstance(body, dict)
    return body


def _pack(body: dict[str, Any]) -> bytes:
    packed = msgpack.packb(body, use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


def _array(dtype: str, values: np.ndarray) -> dict[str, Any]:
    arr = np.ascontiguousarray(values, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def _proposal() -> Proposal:
    return Proposal(
        seq=1, stamp_ns=2, velocity_mps=(0.1, 0.2), braking=False, t_coll_s=0.5,
        p_collision=0.01, num_safe=3, num_candidates=10, compute_ms=3.0, grid_seq=4,
        scan_seq=4, scan_stamp_ns=1,
    )  # fmt: skip


def _odometry() -> Odometry:
    return Odometry(
        seq=0, stamp_ns=0, frame_id="odom", child_frame_id="base_link",
        position_m=(1.0, 2.0, 0.0), orientation_xyzw=quaternion_from_yaw(0.3),
        linear_mps=(0.5, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.1),
    )  # fmt: skip


def _mutated(msg: Message, edit: Callable[[dict[str, Any]], None]) -> bytes:
    body = _body(msg)
    edit(body)
    return _pack(body)


def _set(key: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(body: dict[str, Any]) -> None:
        body[key] = value

    return edit


def _delete(key: str) -> Callable[[dict[str, Any]], None]:
    def edit(body: dict[str, Any]) -> None:
        del body[key]

    return edit


# Grids as from_grid sends them: uint16 occupancy, int8 labels, histograms dropped
# below the threshold (5 x 6 cells, 9 bins). Below 0.3, about 60 % of the cells keep
# theirs: the codes travel dense. Below 0.8, a few: sparse.
_GRID = random_grid_msg(np.random.default_rng(7), size=(5, 6), v=1, threshold=0.3, dyadic=True)
_GRID_SPARSE = random_grid_msg(
    np.random.default_rng(7), size=(5, 6), v=1, threshold=0.8, dyadic=True
)


def _pdf_field() -> SparseCellArrayField:
    spec = GridMsg.wire_fields["velocity_pdf_code"]
    assert isinstance(spec, SparseCellArrayField)
    return spec


_PDF_FIELD = _pdf_field()
_RANGES_NAN = np.array([1.0, np.nan, 2.0, 3.0, 4.0])
_RANGES_F8 = _array("<f8", np.ones(5))
_OCC_WRONG_SHAPE = _array("<u2", np.zeros((6, 5)))
_OCC_SHORT_DATA = {**_array("<u2", np.zeros((5, 6))), "data": b"\x00" * 8}
_CODE_FLAT = _array("|u1", np.full((9, 5, 6), 3))


def _sparse(cells: Any, codes: np.ndarray, *, dtype: str = "<u2", shape: Any = None) -> Any:
    """A velocity_pdf_code wire map, for the 5 x 6 x 9 grid unless ``shape`` says otherwise."""
    return {
        "shape": [9, 5, 6] if shape is None else shape,
        "cells": _array(dtype, np.asarray(cells)),
        "codes": _array("|u1", codes),
    }


def _peaked(m: int) -> np.ndarray:
    codes = np.full((9, m), 7, np.uint8)
    codes[4] = PDF_CODE_PEAK
    return codes


def _set_pdf(value: Any) -> Callable[[dict[str, Any]], None]:
    return _set("velocity_pdf_code", value)


REFUSALS: list[tuple[str, type[Any], Callable[[], bytes], list[str]]] = [
    (
        "schema version",
        Proposal,
        lambda: _mutated(_proposal(), _set("schema_version", 3)),
        ["schema_version", "3"],
    ),
    (
        "schema version bool",
        Proposal,
        lambda: _mutated(_proposal(), _set("schema_version", True)),
        ["schema_version"],
    ),
    ("type tag", Proposal, lambda: _mutated(_proposal(), _set("type", "Twist")), ["type", "Twist"]),
    ("unknown type tag", Proposal, lambda: _mutated(_proposal(), _set("type", "Nope")), ["type"]),
    ("missing field", Proposal, lambda: _mutated(_proposal(), _delete("grid_seq")), ["grid_seq"]),
    ("unknown field", Proposal, lambda: _mutated(_proposal(), _set("extra_m", 1.0)), ["extra_m"]),
    ("bool is not int", Proposal, lambda: _mutated(_proposal(), _set("seq", True)), ["seq"]),
    (
        "int is not float",
        Proposal,
        lambda: _mutated(_proposal(), _set("t_coll_s", 1)),
        ["t_coll_s"],
    ),
    (
        "str is not bool",
        Proposal,
        lambda: _mutated(_proposal(), _set("braking", "no")),
        ["braking"],
    ),
    ("negative seq", Proposal, lambda: _mutated(_proposal(), _set("seq", -1)), ["seq"]),
    (
        "beyond int64",
        Proposal,
        lambda: _mutated(_proposal(), _set("stamp_ns", 2**64 - 1)),
        ["stamp_ns"],
    ),
    (
        "NaN scalar",
        Proposal,
        lambda: _mutated(_proposal(), _set("p_collision", math.nan)),
        ["p_collision", "NaN"],
    ),
    (
        "probability above 1",
        Proposal,
        lambda: _mutated(_proposal(), _set("p_collision", 1.5)),
        ["p_collision"],
    ),
    (
        "inf scalar",
        Proposal,
        lambda: _mutated(_proposal(), _set("compute_ms", math.inf)),
        ["compute_ms", "finite"],
    ),
    (
        "inf in vector",
        Odometry,
        lambda: _mutated(_odometry(), _set("position_m", [1.0, math.inf, 0.0])),
        ["position_m[1]", "finite"],
    ),
    (
        "short vector",
        Odometry,
        lambda: _mutated(_odometry(), _set("linear_mps", [1.0, 2.0])),
        ["linear_mps"],
    ),
    (
        "not a unit quaternion",
        Odometry,
        lambda: _mutated(_odometry(), _set("orientation_xyzw", [0.0, 0.0, 0.0, 2.0])),
        ["orientation_xyzw", "unit"],
    ),
    (
        "covariance shape",
        Odometry,
        lambda: _mutated(_odometry(), _set("pose_covariance", _array("<f8", np.eye(3).ravel()))),
        ["pose_covariance", "(36,)"],
    ),
    (
        "NaN in array",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", _array("<f4", _RANGES_NAN))),
        ["ranges_m", "NaN"],
    ),
    (
        "-inf in array",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", _array("<f4", -np.full(5, np.inf)))),
        ["ranges_m", "infinite"],
    ),
    (
        "inf where finite",
        LaserScan,
        lambda: _mutated(_scan(), _set("intensities", _array("<f4", np.full(5, np.inf)))),
        ["intensities", "infinite"],
    ),
    (
        "negative range",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", _array("<f4", -np.ones(5)))),
        ["ranges_m"],
    ),
    (
        "wrong dtype",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", _RANGES_F8)),
        ["ranges_m", "dtype", "<f8"],
    ),
    (
        "array as list",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", [1.0, 2.0])),
        ["ranges_m"],
    ),
    (
        "beams vs angles",
        LaserScan,
        lambda: _mutated(_scan(), _set("ranges_m", _array("<f4", np.ones(4)))),
        ["ranges_m", "beams"],
    ),
    ("too many beams", LaserScan, lambda: encode_unchecked_scan(9000), ["ranges_m", "8192"]),
    (
        "intensities count",
        LaserScan,
        lambda: _mutated(_scan(), _set("intensities", _array("<f4", np.ones(3)))),
        ["intensities"],
    ),
    (
        "string too long",
        LaserScan,
        lambda: _mutated(_scan(), _set("frame_id", "x" * 257)),
        ["frame_id", "256"],
    ),
    (
        "grid schema version",
        GridMsg,
        lambda: _mutated(_GRID, _set("schema_version", 4)),
        ["schema_version", "4"],
    ),
    (
        "shape vs geometry",
        GridMsg,
        lambda: _mutated(_GRID, _set("occupancy", _OCC_WRONG_SHAPE)),
        ["occupancy", "geometry"],
    ),
    (
        "shape vs data",
        GridMsg,
        lambda: _mutated(_GRID, _set("occupancy", _OCC_SHORT_DATA)),
        ["occupancy", "bytes"],
    ),
    (
        "occupancy code above 1",
        GridMsg,
        lambda: _mutated(_GRID, _set("occupancy", _array("<u2", np.full((5, 6), 32769)))),
        ["occupancy", "above"],
    ),
    (
        "occupancy above 1",
        GridMsg,
        lambda: _mutated(_GRID, _set("occupancy", _array("<f4", np.full((5, 6), 1.5)))),
        ["occupancy", "above"],
    ),
    (
        "occupancy dtype",
        GridMsg,
        lambda: _mutated(_GRID, _set("occupancy", _array("<f8", np.zeros((5, 6))))),
        ["occupancy", "dtype"],
    ),
    (
        "labels out of range",
        GridMsg,
        lambda: _mutated(_GRID, _set("labels", _array("|i1", np.full((5, 6), 99)))),
        ["labels"],
    ),
    (
        "labels dtype",
        GridMsg,
        lambda: _mutated(_GRID, _set("labels", _array("<i4", np.zeros((5, 6))))),
        ["labels", "dtype"],
    ),
    (
        "pdf dense code not peaked",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_CODE_FLAT)),
        ["velocity_pdf_code", "255"],
    ),
    (
        "pdf dense dtype",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_array("<u2", np.full((9, 5, 6), PDF_CODE_PEAK)))),
        ["velocity_pdf_code", "dtype"],
    ),
    (
        "pdf dense rank",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_array("|u1", np.full((9, 30), PDF_CODE_PEAK)))),
        ["velocity_pdf_code", "shape"],
    ),
    (
        "pdf dense shape vs geometry",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_array("|u1", np.full((9, 6, 5), PDF_CODE_PEAK)))),
        ["velocity_pdf_code", "geometry"],
    ),
    (
        "pdf dense data short",
        GridMsg,
        lambda: _mutated(_GRID, lambda b: b["velocity_pdf_code"].update(data=b"\xff" * 269)),
        ["velocity_pdf_code", "bytes"],
    ),
    (
        "pdf map keys mixed",
        GridMsg,
        lambda: _mutated(_GRID, lambda b: b["velocity_pdf_code"].update(cells=b"")),
        ["velocity_pdf_code", "extra ['data', 'dtype']", "missing ['codes']"],
    ),
    (
        "pdf dense map keys",
        GridMsg,
        lambda: _mutated(_GRID, lambda b: b["velocity_pdf_code"].pop("data")),
        ["velocity_pdf_code", "missing ['data']"],
    ),
    (
        "pdf neither map",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf([1, 2])),
        ["velocity_pdf_code", "expected an array map or a sparse one"],
    ),
    (
        "pdf code not peaked",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse(np.arange(30), np.full((9, 30), 3)))),
        ["velocity_pdf_code", "255"],
    ),
    (
        "pdf cells not increasing",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([4, 2], _peaked(2)))),
        ["velocity_pdf_code.cells", "increasing"],
    ),
    (
        "pdf cell twice",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([2, 2], _peaked(2)))),
        ["velocity_pdf_code.cells", "increasing"],
    ),
    (
        "pdf cell out of range",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([3, 30], _peaked(2)))),
        ["velocity_pdf_code.cells", "out of range"],
    ),
    (
        "pdf cells dtype",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([3], _peaked(1), dtype="<i4"))),
        ["velocity_pdf_code.cells", "dtype"],
    ),
    (
        "pdf codes vs cells",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([1, 2], _peaked(3)))),
        ["velocity_pdf_code.codes", "shape"],
    ),
    (
        "pdf codes vs bins",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([1], _peaked(1)[:8]))),
        ["velocity_pdf_code.codes", "shape"],
    ),
    (
        "pdf codes transposed",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([1, 2], _peaked(2).T.copy()))),
        ["velocity_pdf_code.codes", "shape"],
    ),
    (
        "pdf shape vs geometry",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([], _peaked(0), shape=[9, 6, 5]))),
        ["velocity_pdf_code", "geometry"],
    ),
    (
        "pdf shape over the limit",
        GridMsg,
        lambda: _mutated(_GRID, _set_pdf(_sparse([], _peaked(0), shape=[81, 4096, 4096]))),
        ["velocity_pdf_code.shape", "limit"],
    ),
    (
        "pdf map keys",
        GridMsg,
        lambda: _mutated(_GRID_SPARSE, lambda b: b["velocity_pdf_code"].pop("codes")),
        ["velocity_pdf_code", "missing ['codes']"],
    ),
    (
        "pdf histogram below the threshold",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", 1.0)),
        ["velocity_pdf_code", "below pdf_min_occupancy"],
    ),
    (
        "pdf sparse histogram below the threshold",
        GridMsg,
        lambda: _mutated(_GRID_SPARSE, _set("pdf_min_occupancy", 1.0)),
        ["velocity_pdf_code", "below pdf_min_occupancy"],
    ),
    (
        "threshold NaN",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", math.nan)),
        ["pdf_min_occupancy", "NaN"],
    ),
    (
        "threshold infinite",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", math.inf)),
        ["pdf_min_occupancy", "finite"],
    ),
    (
        "threshold above 1",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", 1.5)),
        ["pdf_min_occupancy", "above"],
    ),
    (
        "threshold negative",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", -0.1)),
        ["pdf_min_occupancy", "below"],
    ),
    (
        "threshold int",
        GridMsg,
        lambda: _mutated(_GRID, _set("pdf_min_occupancy", 0)),
        ["pdf_min_occupancy", "float"],
    ),
    (
        "threshold missing",
        GridMsg,
        lambda: _mutated(_GRID, _delete("pdf_min_occupancy")),
        ["pdf_min_occupancy"],
    ),
    (
        "bad geometry",
        GridMsg,
        lambda: _mutated(_GRID, lambda b: b["geometry"].update(cell_size_m=-1.0)),
        ["geometry", "cell_size_m"],
    ),
    (
        "supervisor state name",
        SupervisorState,
        lambda: state_payload(state="flying"),
        ["state", "flying"],
    ),
]


def state_payload(**fields: Any) -> bytes:
    """A SupervisorState payload edited by hand, past the constructor's checks."""
    valid = SupervisorState(
        seq=0, stamp_ns=0, state="running", reason="", since_ns=0, num_commands=0,
        num_proposals=0, num_rejected=0, num_stale=0, num_brakes=0,
    )  # fmt: skip
    body = _body(valid)
    body.update(fields)
    return _pack(body)


def encode_unchecked_scan(beams: int) -> bytes:
    body = _body(_scan())
    inc = 0.0005
    body.update(
        angle_min_rad=0.0,
        angle_max_rad=inc * (beams - 1),
        angle_increment_rad=inc,
        ranges_m=_array("<f4", np.ones(beams)),
    )
    return _pack(body)


@pytest.mark.parametrize(
    ("cls", "payload", "words"),
    [pytest.param(cls, make, words, id=name) for name, cls, make, words in REFUSALS],
)
def test_refusal_names_the_field(
    cls: type[Any], payload: Callable[[], bytes], words: list[str]
) -> None:
    data = payload()
    with pytest.raises(CodecError) as info:
        decode(cls, data)
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_oversized_payload_is_refused_before_unpacking() -> None:
    # Not even msgpack: an unpack attempt would complain about the bytes instead.
    junk = b"\xc1" * (Proposal.max_payload_bytes + 1)
    with pytest.raises(CodecError, match=r"Proposal: payload of \d+ bytes over the"):
        decode(Proposal, junk)
    with pytest.raises(CodecError, match="over the"):
        decode_any(b"\xc1" * (GridMsg.max_payload_bytes + 1))
    # A small type's limit holds in decode_any too, after reading the tag.
    body = _body(_proposal())
    body["padding"] = b"\x00" * Proposal.max_payload_bytes
    with pytest.raises(CodecError, match="Proposal: payload of"):
        decode_any(_pack(body))


def test_grid_limit_is_per_type() -> None:
    big = random_grid_msg(np.random.default_rng(0), size=(128, 128), v=4)
    payload = encode(big)
    assert Proposal.max_payload_bytes < len(payload) <= GridMsg.max_payload_bytes
    assert decode(GridMsg, payload) == big


def test_encode_refuses_what_the_receiver_would_refuse() -> None:
    # 448 x 448 cells x 13 x 13 bins: 33.9 M codes, over the 32 Mi a grid may carry.
    huge = random_grid_msg(np.random.default_rng(0), size=(448, 448), v=6)
    with pytest.raises(CodecError, match="over the"):
        encode(huge)


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x81", b"\xde\x00", b"\x92\x01\x02", b"\xc1", b"\x01", b"\xa3abc"],
    ids=["empty", "truncated map", "truncated map16", "array", "reserved byte", "int", "str"],
)
def test_malformed_msgpack_is_a_codec_error(payload: bytes) -> None:
    with pytest.raises(CodecError):
        decode(Twist, payload)
    with pytest.raises(CodecError):
        decode_any(payload)


def test_truncated_valid_payload_is_refused() -> None:
    payload = encode(_scan())
    with pytest.raises(CodecError, match="msgpack"):
        decode(LaserScan, payload[:-3])


def test_non_bytes_payload_is_refused() -> None:
    with pytest.raises(CodecError, match="bytes"):
        decode(EStop, "not bytes")  # type: ignore[call-overload]
    assert decode(EStop, bytearray(encode(EStop(seq=0, stamp_ns=0, engaged=True, source="t"))))


def test_decode_refuses_a_non_message_type() -> None:
    with pytest.raises(CodecError, match="not a message type"):
        decode(GridGeometry, encode(_proposal()))  # type: ignore[type-var]
    with pytest.raises(CodecError, match="unknown message type tag"):
        decode("Nope", encode(_proposal()))


@pytest.mark.parametrize(
    ("build", "words"),
    [
        (lambda: _scan(ranges_m=np.array([1.0, np.nan, 2, 3, 4])), ["ranges_m", "NaN"]),
        (lambda: _scan(frame_id=3), ["frame_id", "str"]),
        (lambda: _scan(seq=True), ["seq", "int"]),
        (lambda: _scan(ranges_m=[1.0, 2.0]), ["ranges_m", "ndarray"]),
        (lambda: _scan(ranges_m=np.ones(5, bool)), ["ranges_m", "dtype"]),
        (lambda: _scan(range_max_m=0.05), ["range_max_m"]),
        (lambda: EStop(seq=-1, stamp_ns=0, engaged=True, source=""), ["seq"]),
    ],
)
def test_constructor_refuses_bad_values(build: Callable[[], Any], words: list[str]) -> None:
    with pytest.raises((TypeError, ValueError)) as info:
        build()
    for word in words:
        assert word in str(info.value)


# --- fuzzing: nothing but CodecError, whatever the bytes -----------------------------------

CLASSES = list(STRATEGIES)


def _decode_all_ways(payload: bytes) -> None:
    for cls in CLASSES:
        try:
            msg = decode(cls, payload)
        except CodecError:
            continue
        assert isinstance(msg, cls)
    with contextlib.suppress(CodecError):
        decode_any(payload)


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=300))
def test_random_bytes_raise_only_codec_error(payload: bytes) -> None:
    _decode_all_ways(payload)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None)
@given(value=msgpack_values, tag=st.sampled_from([*MESSAGE_TYPES, "x"]))
def test_random_msgpack_structures_raise_only_codec_error(value: Any, tag: str) -> None:
    _decode_all_ways(_pack_any(value))
    _decode_all_ways(_pack_any({"type": tag, "schema_version": 1, "seq": 0, "v": value}))


def _pack_any(value: Any) -> bytes:
    packed = msgpack.packb(value, use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


@st.composite
def mutated_payloads(draw: st.DrawFn) -> bytes:
    msg = draw(any_message)
    payload = encode(msg)
    kind = draw(st.sampled_from(["truncate", "flip", "delete", "add", "swap", "array"]))
    if kind == "truncate":
        return payload[: draw(st.integers(0, len(payload) - 1))]
    if kind == "flip":
        data = bytearray(payload)
        for _ in range(draw(st.integers(1, 4))):
            bit = draw(st.integers(0, 8 * len(data) - 1))
            data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    body = _body(msg)
    key = draw(st.sampled_from(sorted(body)))
    if kind == "delete":
        del body[key]
    elif kind == "add":
        body[draw(st.text(max_size=8))] = draw(msgpack_values)
    elif kind == "swap":
        body[key] = draw(msgpack_values)
    else:
        arrays = _array_maps(body)  # the grid's nest some (velocity_pdf_code's cells, codes)
        if arrays:
            target = draw(st.sampled_from(arrays))
            part = draw(st.sampled_from(["dtype", "shape", "data"]))
            target[part] = draw(
                st.one_of(
                    st.sampled_from(["<f4", "<f8", "|u1", "<i2", ">f4", "O"]),
                    st.lists(st.integers(-2, 2**40), max_size=4),
                    st.binary(max_size=64),
                    msgpack_values,
                )
            )
    return _pack_any(body)


@settings(
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(payload=mutated_payloads())
def test_mutated_valid_payloads_raise_only_codec_error(payload: bytes) -> None:
    _decode_all_ways(payload)


def _array_maps(value: Any) -> list[dict[str, Any]]:
    """Every ``{dtype, shape, data}`` map in a decoded body, nested ones too."""
    if not isinstance(value, dict):
        return []
    if "dtype" in value:
        return [value]
    return [a for v in value.values() for a in _array_maps(v)]


def _cells(sparse: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(sparse["cells"]["data"], dtype=sparse["cells"]["dtype"]).astype(np.int64)


@st.composite
def broken_sparse_grids(draw: st.DrawFn) -> tuple[bytes, str]:
    """A valid grid's payload with its histogram cells or codes made invalid, and the word
    the refusal must name."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    size = (draw(st.integers(3, 9)), draw(st.integers(3, 9)))
    msg = random_grid_msg(rng, size=size, v=1, threshold=draw(st.sampled_from([0.0, 0.3])))
    body = _body(msg)
    # Most of these grids' codes would travel dense: send them sparse.
    sparse = body["velocity_pdf_code"] = _PDF_FIELD.pack_sparse(msg.velocity_pdf_code)
    assert isinstance(sparse, dict)
    cells = _cells(sparse)
    codes = np.frombuffer(sparse["codes"]["data"], np.uint8).reshape(9, cells.size)
    kinds = ["out of range", "codes short", "threshold"]
    if cells.size >= 2:
        kinds += ["swap", "repeat"]
    kind = draw(st.sampled_from(kinds))
    word = "velocity_pdf_code"
    if kind == "swap":  # no longer increasing
        i = draw(st.integers(0, cells.size - 2))
        cells[[i, i + 1]] = cells[[i + 1, i]]
    elif kind == "repeat":
        i = draw(st.integers(0, cells.size - 2))
        cells[i + 1] = cells[i]
    elif kind == "out of range":
        cells = np.append(cells, size[0] * size[1] + draw(st.integers(0, 1000)))
        codes = np.concatenate([codes, np.full((9, 1), PDF_CODE_PEAK, np.uint8)], axis=1)
    elif kind == "codes short":  # one cell more than codes, or one fewer
        if cells.size and draw(st.booleans()):
            codes = codes[:, :-1]
        else:
            codes = np.concatenate([codes, np.full((9, 1), PDF_CODE_PEAK, np.uint8)], axis=1)
    else:
        value = draw(st.sampled_from([math.nan, math.inf, -math.inf, -1e-9, 1.0 + 1e-9, 2.0]))
        body["pdf_min_occupancy"] = value
        word = "pdf_min_occupancy"
    sparse["cells"] = _array(sparse["cells"]["dtype"], cells)
    sparse["codes"] = _array("|u1", codes)
    return _pack(body), word


@settings(max_examples=200, deadline=None)
@given(case=broken_sparse_grids())
def test_broken_histogram_cells_are_refused_by_name(case: tuple[bytes, str]) -> None:
    payload, word = case
    with pytest.raises(CodecError, match=word):
        decode(GridMsg, payload)


def test_refusal_fixtures_are_compact_grids() -> None:
    body = _body(_GRID)
    assert body["occupancy"]["dtype"] == "<u2" and body["labels"]["dtype"] == "|i1"
    assert set(body["velocity_pdf_code"]) == {"dtype", "shape", "data"}  # dense
    dropped = _GRID.occupancy < 0.3
    assert 0 < dropped.sum() < 30 and (_GRID.velocity_pdf_code[:, dropped] == PDF_CODE_PEAK).all()
    cells = _cells(_body(_GRID_SPARSE)["velocity_pdf_code"])
    assert 0 < cells.size < 30  # some histograms sent, some dropped
    assert (_GRID_SPARSE.occupancy.ravel()[cells] >= 0.8).all()


def test_grid_strategy_draws_both_wire_forms() -> None:
    """grid_msgs' thresholds give dense codes (most kept) and sparse ones (few): the round
    trips and the mutation fuzz above see both."""
    forms = set()
    for seed in range(20):
        for threshold in (0.0, 0.02, 0.5, 1.0):
            msg = random_grid_msg(
                np.random.default_rng(seed), size=(5, 7), v=1, threshold=threshold
            )
            forms.add("data" in _body(msg)["velocity_pdf_code"])
    assert forms == {True, False}


# --- the grid message: weight, quantisation error, DynamicGrid round trip -------------------

PAPER_GEOMETRY = GridGeometry(
    size_cells=(128, 128), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=4
)


def _random_pdfs(rng: np.random.Generator, *, n: int, x: int, y: int) -> np.ndarray:
    """[N, X, Y] histograms of the shapes the filter makes: spread, peaked, floored, exact."""
    kinds = rng.integers(0, 5, size=(x, y))
    out = np.empty((x, y, n), np.float64)
    for ix in range(x):
        for iy in range(y):
            kind = kinds[ix, iy]
            if kind == 0:  # broad
                p = rng.dirichlet(np.full(n, 2.0))
            elif kind == 1:  # sparse, many near-zero bins
                p = rng.dirichlet(np.full(n, 0.05))
            elif kind == 2:  # a peak over a uniform floor (the filter's mixing)
                p = np.full(n, 0.1 / n)
                p[rng.integers(n)] += 0.9
            elif kind == 3:  # unknown: uniform
                p = np.full(n, 1.0 / n)
            else:  # one-hot
                p = np.zeros(n)
                p[rng.integers(n)] = 1.0
            out[ix, iy] = p / p.sum()
    return np.ascontiguousarray(out.transpose(2, 0, 1)).astype(np.float32)


def _dynamic_grid(rng: np.random.Generator, geometry: GridGeometry) -> DynamicGrid:
    x, y = geometry.size_cells
    pdf = _random_pdfs(rng, n=geometry.num_velocity_bins, x=x, y=y)
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(12, -40),
        occupancy=torch.from_numpy(rng.uniform(0, 1, size=(x, y)).astype(np.float32)),
        velocity_pdf=torch.from_numpy(pdf),
        labels=torch.from_numpy(rng.integers(-1, 6, size=(x, y))),
        num_objects=4,
    )


def _from_grid(grid: DynamicGrid) -> GridMsg:
    return GridMsg.from_grid(
        grid,
        seq=3,
        stamp_ns=10**9,
        robot_position_m=(1.2, -4.0),
        robot_yaw_rad=0.5,
        robot_velocity_mps=(0.3, 0.1),
        scan_seq=2,
        scan_stamp_ns=10**9 - 5,
    )


def test_grid_message_weight_at_128x128x81() -> None:
    """Every histogram kept, a 128 x 128 x 81 grid must weigh at most 1.5 MiB.

    Why this bound: so many histograms travel dense, 81 bytes of velocity
    codes, 2 of occupancy and 1 of labels per cell: 84 bytes, 1.31 MiB; 1.5
    MiB leaves the framing some slack but fails if anything goes back to
    float16 (2.6 MiB) or float32 (5.2 MiB). A typical grid sends a fraction
    of the histograms, sparse (tests/unit/test_grid_wire.py).
    """
    grid = _dynamic_grid(np.random.default_rng(0), PAPER_GEOMETRY)
    msg = GridMsg.from_grid(
        grid, seq=3, stamp_ns=10**9, robot_position_m=(1.2, -4.0), robot_yaw_rad=0.5,
        robot_velocity_mps=(0.3, 0.1), scan_seq=2, scan_stamp_ns=10**9 - 5, pdf_min_occupancy=0.0,
    )  # fmt: skip
    payload = encode(msg)
    sent = int((msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0).sum())
    assert sent > 0.7 * 128 * 128  # a fifth of _random_pdfs' histograms are uniform
    assert len(payload) <= 1.5 * 2**20
    assert len(payload) >= 128 * 128 * (81 + 3)  # and the bytes are really in it


def test_from_grid_to_grid_error_is_bounded() -> None:
    geometry = GridGeometry(
        size_cells=(24, 20), cell_size_m=0.2, step_s=0.1, max_velocity_cells_per_step=4
    )
    grid = _dynamic_grid(np.random.default_rng(3), geometry)
    msg = _from_grid(grid)
    back = decode(GridMsg, encode(msg)).to_grid()
    rtol, atol = velocity_pdf_error_bound(geometry.num_velocity_bins)
    assert rtol < 0.05
    # The histograms sent (the default threshold drops the rest: test_grid_wire.py)
    kept = torch.from_numpy((msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0))
    assert 0 < int(kept.sum()) < 24 * 20
    torch.testing.assert_close(
        back.velocity_pdf[:, kept], grid.velocity_pdf[:, kept], rtol=rtol, atol=atol
    )
    torch.testing.assert_close(back.velocity_pdf.sum(0), torch.ones(24, 20))
    torch.testing.assert_close(back.occupancy, grid.occupancy, rtol=0, atol=OCCUPANCY_ERROR_BOUND)
    assert torch.equal(back.labels, grid.labels)
    assert back.labels.dtype == torch.int64 and back.velocity_pdf.dtype == torch.float32
    assert back.origin_cell == grid.origin_cell and back.num_objects == grid.num_objects
    assert back.geometry == grid.geometry


def test_uniform_and_one_hot_histograms_come_back_exact() -> None:
    n = 81
    pdf = np.full((n, 2, 1), 1.0 / n, np.float32)
    pdf[:, 1, 0] = 0.0
    pdf[17, 1, 0] = 1.0
    back = dequantise_velocity_pdf(quantise_velocity_pdf(pdf))
    np.testing.assert_allclose(back, pdf, rtol=1e-6, atol=0)


@settings(max_examples=50, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    v=st.integers(0, 4),
    concentration=st.floats(0.01, 10.0),
)
def test_quantisation_error_bound_holds(seed: int, v: int, concentration: float) -> None:
    n = (2 * v + 1) ** 2
    rng = np.random.default_rng(seed)
    pdf = rng.dirichlet(np.full(n, concentration), size=(4, 3)).transpose(2, 0, 1)
    pdf = np.ascontiguousarray(pdf, dtype=np.float32)
    pdf[:, pdf.max(axis=0) == 0] = 1.0  # a dirichlet draw can underflow to all zeros
    pdf /= pdf.sum(axis=0, keepdims=True)
    back = dequantise_velocity_pdf(quantise_velocity_pdf(pdf))
    rtol, atol = velocity_pdf_error_bound(n)
    assert (np.abs(back - pdf) <= atol + rtol * pdf + 1e-7).all()


def _quantise_reference(pdf: np.ndarray) -> np.ndarray:
    """Per cell, per bin, with math.log: the obvious version of the byte code."""
    n, x, y = pdf.shape
    step = -math.log(PDF_MIN_RATIO) / (PDF_CODE_PEAK - 1)
    out = np.zeros((n, x, y), np.int64)
    for ix in range(x):
        for iy in range(y):
            peak = max(float(pdf[k, ix, iy]) for k in range(n))
            for k in range(n):
                p = float(pdf[k, ix, iy])
                if p == 0.0:
                    continue
                code = PDF_CODE_PEAK + round(math.log(p / peak) / step)
                out[k, ix, iy] = code if code >= 1 else 0
    return out


def _dequantise_reference(code: np.ndarray) -> np.ndarray:
    n, x, y = code.shape
    step = -math.log(PDF_MIN_RATIO) / (PDF_CODE_PEAK - 1)
    out = np.zeros((n, x, y), np.float64)
    for ix in range(x):
        for iy in range(y):
            vals = [
                0.0 if code[k, ix, iy] == 0 else math.exp((int(code[k, ix, iy]) - 255) * step)
                for k in range(n)
            ]
            total = sum(vals)
            for k in range(n):
                out[k, ix, iy] = vals[k] / total
    return out


@pytest.mark.reference
def test_quantise_matches_reference_loop() -> None:
    rng = np.random.default_rng(11)
    pdf = _random_pdfs(rng, n=25, x=6, y=5)
    pdf[3, 2, 2] = 0.0  # an empty bin
    code = quantise_velocity_pdf(pdf).astype(np.int64)
    ref = _quantise_reference(pdf)
    # float32 vs float64 logs may round a value within a hair of a half-step
    # the other way: at most one code apart, and only rarely.
    assert np.abs(code - ref).max() <= 1
    assert (code != ref).mean() < 0.01
    assert (code.max(axis=0) == PDF_CODE_PEAK).all()


@pytest.mark.reference
def test_dequantise_matches_reference_loop() -> None:
    rng = np.random.default_rng(12)
    code = rng.integers(0, 256, size=(9, 4, 7), dtype=np.uint8)
    code[0] = PDF_CODE_PEAK
    torch.testing.assert_close(
        torch.from_numpy(dequantise_velocity_pdf(code)),
        torch.from_numpy(_dequantise_reference(code)).float(),
        rtol=1e-5,
        atol=1e-7,
    )


def test_quantise_refuses_bad_histograms() -> None:
    ok = np.full((9, 2, 2), 1.0 / 9, np.float32)
    for bad, word in [
        (ok.copy().reshape(9, 4), "shape"),
        (np.where(np.arange(9)[:, None, None] == 0, np.nan, ok).astype(np.float32), "NaN"),
        (-ok, ">= 0"),
        (np.zeros_like(ok), "positive peak"),
        (np.full_like(ok, np.inf), "finite"),
    ]:
        with pytest.raises(ValueError, match=word):
            quantise_velocity_pdf(bad)


def test_from_grid_refuses_labels_beyond_int16() -> None:
    grid = _dynamic_grid(np.random.default_rng(0), GridGeometry(
        size_cells=(5, 5), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=1
    ))  # fmt: skip
    labels = grid.labels.clone()
    labels[0, 0] = 40_000
    bad = DynamicGrid(
        geometry=grid.geometry, origin_cell=grid.origin_cell, occupancy=grid.occupancy,
        velocity_pdf=grid.velocity_pdf, labels=labels, num_objects=40_000,
    )  # fmt: skip
    with pytest.raises(ValueError, match="labels"):
        _from_grid(bad)


# --- helpers on the messages -----------------------------------------------------------------


@given(yaw=st.floats(-math.pi + 1e-9, math.pi))
def test_yaw_quaternion_round_trip(yaw: float) -> None:
    assert yaw_from_quaternion(quaternion_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-9)


def test_odometry_planar_velocity_in_world_frame() -> None:
    odom = Odometry(
        seq=0, stamp_ns=0, frame_id="odom", child_frame_id="base_link",
        position_m=(0.0, 0.0, 0.0), orientation_xyzw=quaternion_from_yaw(math.pi / 2),
        linear_mps=(1.0, 0.0, 0.0), angular_radps=(0.0, 0.0, 0.0),
    )  # fmt: skip
    vx, vy = odom.planar_velocity_world_mps()
    assert vx == pytest.approx(0.0, abs=1e-12) and vy == pytest.approx(1.0)
    assert odom.yaw_rad == pytest.approx(math.pi / 2)


def test_scan_beam_angles() -> None:
    np.testing.assert_allclose(_scan().beam_angles_rad(), [-0.5, -0.25, 0.0, 0.25, 0.5])
