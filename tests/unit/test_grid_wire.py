"""GridMsg v3 on the wire: compact forms, dropped histograms and the round trip's error bound.

"v2" below is what schema version 2 gave the planner: the occupancy as it was
and every histogram through ``quantise_velocity_pdf``/``dequantise_velocity_pdf``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bof_estimator.filter import BayesianOccupancyFilter, BofParams
from shared.codec import UNIT_CODE_STEP, CodecError, SparseCellArrayField, scatter_columns
from shared.geometry import GridGeometry
from shared.grid import LABEL_FREE, LABEL_UNKNOWN, DynamicGrid
from shared.messages import (
    DEFAULT_PDF_MIN_OCCUPANCY,
    OCCUPANCY_ERROR_BOUND,
    PDF_CODE_PEAK,
    PDF_MIN_RATIO,
    GridMsg,
    MessageBase,
    decode,
    decode_any,
    dequantise_velocity_pdf,
    encode,
    grid_mass_error_bound,
    quantise_occupancy,
    quantise_velocity_pdf,
    velocity_pdf_error_bound,
)

# float32 rounding of decoded values (the v2 bound's tests allow the same).
SLACK = 1e-7


def _geometry(x: int, y: int, *, v: int = 4) -> GridGeometry:
    return GridGeometry(
        size_cells=(x, y), cell_size_m=0.1, step_s=0.1, max_velocity_cells_per_step=v
    )


def _message(grid: DynamicGrid, **kw: Any) -> GridMsg:
    return GridMsg.from_grid(
        grid,
        seq=5,
        stamp_ns=10**9,
        robot_position_m=(0.5, -1.0),
        robot_yaw_rad=0.25,
        robot_velocity_mps=(0.2, 0.0),
        scan_seq=4,
        scan_stamp_ns=10**9 - 7,
        **kw,
    )


def _body(msg: GridMsg) -> dict[str, Any]:
    body = msgpack.unpackb(encode(msg), raw=False)
    assert isinstance(body, dict)
    return body


def _pack(body: dict[str, Any]) -> bytes:
    packed = msgpack.packb(body, use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


def _pdf_field() -> SparseCellArrayField:
    spec = GridMsg.wire_fields["velocity_pdf_code"]
    assert isinstance(spec, SparseCellArrayField)
    return spec


PDF_FIELD = _pdf_field()


def _form(body: dict[str, Any]) -> str:
    """Which wire form the body's velocity codes take."""
    keys = set(body["velocity_pdf_code"])
    assert keys in ({"dtype", "shape", "data"}, {"shape", "cells", "codes"}), keys
    return "dense" if "data" in keys else "sparse"


def _body_as(msg: GridMsg, form: str) -> dict[str, Any]:
    """The message's body with its velocity codes in ``form``, whatever pack would choose."""
    body = _body(msg)
    pack = PDF_FIELD.pack_dense if form == "dense" else PDF_FIELD.pack_sparse
    body["velocity_pdf_code"] = pack(msg.velocity_pdf_code)
    return body


def _random_pdf(rng: np.random.Generator, *, n: int, cells: int) -> np.ndarray:
    """``[N, cells]`` histograms: broad, sparse, peaked over a floor, one-hot."""
    kind = rng.integers(0, 4, size=cells)
    pdf = np.where(
        kind == 0,
        rng.dirichlet(np.full(n, 2.0), size=cells).T,
        rng.dirichlet(np.full(n, 0.05), size=cells).T,
    )  # [N, cells]
    peak = rng.integers(0, n, size=cells)
    floor = np.full((n, cells), 0.1 / n)
    floor[peak, np.arange(cells)] += 0.9
    pdf = np.where(kind == 2, floor, pdf)
    one_hot = np.zeros((n, cells))
    one_hot[peak, np.arange(cells)] = 1.0
    pdf = np.where(kind == 3, one_hot, pdf)
    pdf[:, pdf.max(axis=0) == 0.0] = 1.0  # a dirichlet draw can underflow to all zeros
    out: np.ndarray = (pdf / pdf.sum(axis=0, keepdims=True)).astype(np.float32)
    return out


def random_grid(
    rng: np.random.Generator, geometry: GridGeometry, *, num_objects: int = 4
) -> DynamicGrid:
    """Occupancy uniform in [0, 1] (a quarter of it below 0.05), random histograms and labels."""
    x, y = geometry.size_cells
    n = geometry.num_velocity_bins
    occupancy = rng.uniform(0.0, 1.0, size=(x, y))
    low = rng.random((x, y)) < 0.25
    occupancy[low] = rng.uniform(0.0, 0.05, size=int(low.sum()))
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(7, -3),
        occupancy=torch.from_numpy(occupancy.astype(np.float32)),
        velocity_pdf=torch.from_numpy(_random_pdf(rng, n=n, cells=x * y).reshape(n, x, y)),
        labels=torch.from_numpy(rng.integers(-1, num_objects + 2, size=(x, y))),
        num_objects=num_objects,
    )


def typical_grid(
    rng: np.random.Generator, geometry: GridGeometry, *, num_objects: int = 6
) -> DynamicGrid:
    """A few discs (a few percent of the cells), free space seen, the corners unknown.

    Free cells hold what the filter leaves there: occupancy a few 1e-3 and a
    histogram that is anything; unknown cells 0.5 and a spread histogram; the
    robot's cells 0 and uniform.
    """
    x, y = geometry.size_cells
    n = geometry.num_velocity_bins
    cx, cy = geometry.center_index
    ix, iy = np.meshgrid(np.arange(x), np.arange(y), indexing="ij")
    dist = np.hypot(ix - cx, iy - cy)  # [X, Y] cells
    labels = np.where(dist <= 0.5 * min(x, y), LABEL_FREE, LABEL_UNKNOWN)
    occupancy = np.where(
        labels == LABEL_FREE, rng.uniform(0.002, 0.015, (x, y)), rng.uniform(0.4, 0.6, (x, y))
    )
    pdf = _random_pdf(rng, n=n, cells=x * y).reshape(n, x, y)
    unknown = labels == LABEL_UNKNOWN
    pdf[:, unknown] = 0.5 * pdf[:, unknown] + 0.5 / n
    for k in range(1, num_objects + 1):
        r = rng.uniform(1.0, max(2.0, 0.06 * min(x, y)))
        ox, oy = rng.uniform(0.15, 0.85) * x, rng.uniform(0.15, 0.85) * y
        disc = np.hypot(ix - ox, iy - oy) <= r
        occupancy[disc] = rng.uniform(0.6, 0.95, int(disc.sum()))
        labels[disc] = k
        peaked = np.full(n, 0.05 / n)
        peaked[rng.integers(n)] += 0.95
        pdf[:, disc] = peaked[:, None]
    robot = dist <= 1.5
    occupancy[robot], labels[robot], pdf[:, robot] = 0.0, num_objects + 1, 1.0 / n
    return DynamicGrid(
        geometry=geometry,
        origin_cell=(0, 0),
        occupancy=torch.from_numpy(occupancy.astype(np.float32)),
        velocity_pdf=torch.from_numpy(pdf.astype(np.float32)),
        labels=torch.from_numpy(labels.astype(np.int64)),
        num_objects=num_objects,
    )


def estimator_grid(size: int = 48, *, steps: int = 12) -> DynamicGrid:
    """The estimator's own grid: a robot that sees a disc of the grid, two objects moving in it."""
    geometry = _geometry(size, size, v=3)
    bof = BayesianOccupancyFilter(geometry, BofParams(), robot_radius_m=0.15)
    c = size // 2
    ix, iy = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    seen = np.hypot(ix - c, iy - c) <= 0.4 * size
    grid = None
    for t in range(steps):
        observed = np.where(seen, 0.1, 0.5)
        for ox, oy, vx, vy in ((c - 12, c - 6, 1, 0), (c + 8, c + 10, 0, -1)):
            px, py = ox + vx * t, oy + vy * t
            observed[px - 1 : px + 2, py - 1 : py + 2] = 0.9
        grid = bof.step_observed(
            observed_occupancy=torch.from_numpy(observed.astype(np.float32)), origin_cell=(0, 0)
        )
    assert grid is not None
    return grid


def sends_histogram_reference(grid: DynamicGrid, threshold: float) -> np.ndarray:
    """``[X, Y]``: the cells whose histogram :meth:`GridMsg.from_grid` sends, cell by cell.

    A cell's histogram travels when its rounded occupancy ``o'`` is at least the
    threshold and, for a threshold above 0, some bin's mass ``o * p_n`` is more
    than the threshold from the uniform histogram's ``o / N``.
    """
    occupancy = grid.occupancy.numpy().astype(np.float64)
    rounded = quantise_occupancy(grid.occupancy.numpy())
    pdf = grid.velocity_pdf.numpy().astype(np.float64)
    n, x, y = pdf.shape
    out = np.zeros((x, y), dtype=bool)
    for ix in range(x):
        for iy in range(y):
            if rounded[ix, iy] < threshold:
                continue
            p = pdf[:, ix, iy] / pdf[:, ix, iy].sum()
            spread = max(abs(float(p_n) - 1.0 / n) for p_n in p)
            out[ix, iy] = threshold == 0.0 or occupancy[ix, iy] * spread > threshold
    return out


def _near_the_rule(grid: DynamicGrid, threshold: float) -> np.ndarray:
    """``[X, Y]``: cells within float32 round-off of the rule's boundary (either side may win)."""
    occupancy = grid.occupancy.numpy().astype(np.float64)
    pdf = grid.velocity_pdf.numpy().astype(np.float64)
    pdf = pdf / pdf.sum(axis=0)
    spread = np.abs(pdf - 1.0 / pdf.shape[0]).max(axis=0)
    near: np.ndarray = np.abs(occupancy * spread - threshold) <= 1e-6
    return near


def with_one_hot_histograms(grid: DynamicGrid, rng: np.random.Generator) -> DynamicGrid:
    """The same grid with every histogram one-hot: each departs from uniform as far as any can."""
    n, x, y = grid.velocity_pdf.shape
    pdf = np.zeros((n, x * y), dtype=np.float32)
    pdf[rng.integers(0, n, size=x * y), np.arange(x * y)] = 1.0
    return DynamicGrid(
        geometry=grid.geometry, origin_cell=grid.origin_cell, occupancy=grid.occupancy,
        velocity_pdf=torch.from_numpy(pdf.reshape(n, x, y)), labels=grid.labels,
        num_objects=grid.num_objects,
    )  # fmt: skip


def _v2_masses(grid: DynamicGrid) -> tuple[np.ndarray, np.ndarray]:
    """``(occupancy [X, Y], pdf [N, X, Y])`` as v2 delivered them, float64."""
    pdf = dequantise_velocity_pdf(quantise_velocity_pdf(grid.velocity_pdf.numpy()))
    return grid.occupancy.numpy().astype(np.float64), pdf.astype(np.float64)


# --- the wire form ------------------------------------------------------------------------


def test_typical_grid_travels_compactly() -> None:
    """128 x 128 x 81, a few percent occupied: under 8 % of the v2 payload (1.43 MB).

    Why: the unknown corners (0.5) and the discs carry histograms; with about 23 %
    of the cells that is ~0.30 MB, plus 3 bytes of occupancy and labels per cell.
    """
    rng = np.random.default_rng(0)
    grid = typical_grid(rng, _geometry(128, 128))
    msg = _message(grid)
    payload = encode(msg)
    body = _body(msg)
    assert body["schema_version"] == 3
    assert body["occupancy"]["dtype"] == "<u2"
    assert body["labels"]["dtype"] == "|i1"
    assert body["pdf_min_occupancy"] == DEFAULT_PDF_MIN_OCCUPANCY
    sparse = body["velocity_pdf_code"]
    assert sparse["shape"] == [81, 128, 128]
    cells = np.frombuffer(sparse["cells"]["data"], dtype="<u2")
    occupancy = msg.occupancy.ravel()
    assert sparse["cells"]["dtype"] == "<u2"
    assert (np.diff(cells.astype(np.int64)) > 0).all()
    # The cells sent: those at or above the threshold whose histogram is not uniform.
    uniform = (msg.velocity_pdf_code.reshape(81, -1) == PDF_CODE_PEAK).all(axis=0)
    np.testing.assert_array_equal(cells, np.flatnonzero((occupancy >= 0.02) & ~uniform))
    assert sparse["codes"]["shape"] == [81, cells.size]
    v2_bytes = 128 * 128 * (81 + 4 + 2)
    assert len(payload) < 0.30 * v2_bytes
    assert len(payload) < 128 * 128 * 3 + cells.size * (81 + 2) + 1024
    back = decode(GridMsg, payload)
    assert back == msg
    assert encode(back) == payload


def test_every_histogram_kept_travels_dense_below_the_v2_weight() -> None:
    """pdf_min_occupancy = 0 keeps every histogram: dense, 84 bytes a cell (v2: 87)."""
    grid = random_grid(np.random.default_rng(1), _geometry(128, 128))
    msg = _message(grid, pdf_min_occupancy=0.0)
    payload = encode(msg)
    assert _form(_body(msg)) == "dense"
    assert 128 * 128 * (81 + 2 + 1) <= len(payload) <= 128 * 128 * (81 + 2 + 1) + 1024
    assert decode(GridMsg, payload) == msg


def test_labels_widen_to_int16_when_they_do_not_fit_int8() -> None:
    rng = np.random.default_rng(2)
    geometry = _geometry(9, 8, v=1)
    for num_objects, dtype in ((126, "|i1"), (127, "<i2"), (2000, "<i2")):
        grid = random_grid(rng, geometry, num_objects=num_objects)
        labels = grid.labels.clone()
        labels[0, 0] = num_objects + 1  # the robot's label, the largest
        grid = DynamicGrid(
            geometry=geometry, origin_cell=(0, 0), occupancy=grid.occupancy,
            velocity_pdf=grid.velocity_pdf, labels=labels, num_objects=num_objects,
        )  # fmt: skip
        msg = _message(grid)
        assert _body(msg)["labels"]["dtype"] == dtype
        back = decode(GridMsg, encode(msg))
        assert back == msg and back.labels.dtype == np.int16
        assert torch.equal(back.to_grid().labels, labels)


def test_cell_indices_widen_to_uint32_beyond_65536_cells() -> None:
    rng = np.random.default_rng(3)
    for (x, y), dtype in (((256, 256), "<u2"), ((257, 256), "<u4")):
        grid = with_one_hot_histograms(random_grid(rng, _geometry(x, y, v=1), num_objects=1), rng)
        # one-hot: sent where o * (1 - 1/9) > 0.7, about a sixth of the cells: sparse
        msg = _message(grid, pdf_min_occupancy=0.7)
        sparse = _body(msg)["velocity_pdf_code"]
        assert sparse["cells"]["dtype"] == dtype
        cells = np.frombuffer(sparse["cells"]["data"], dtype=dtype)
        assert cells[-1] > 65535 if dtype == "<u4" else cells[-1] <= 65535
        assert decode(GridMsg, encode(msg)) == msg


def test_a_grid_built_by_hand_keeps_its_occupancy_exactly() -> None:
    """Values off the 2**-15 grid travel as float32: the constructor loses nothing."""
    rng = np.random.default_rng(4)
    geometry = _geometry(6, 5, v=1)
    occupancy = rng.random((6, 5)).astype(np.float32)
    msg = GridMsg(
        seq=0, stamp_ns=0, geometry=geometry, origin_cell=(0, 0), robot_position_m=(0.0, 0.0),
        robot_yaw_rad=0.0, robot_velocity_mps=(0.0, 0.0), scan_seq=-1, scan_stamp_ns=0,
        num_objects=0, occupancy=occupancy,
        velocity_pdf_code=np.full((9, 6, 5), PDF_CODE_PEAK, np.uint8),
        labels=np.full((6, 5), -1, np.int16),
    )  # fmt: skip
    assert msg.pdf_min_occupancy == 0.0
    assert _body(msg)["occupancy"]["dtype"] == "<f4"
    back = decode(GridMsg, encode(msg))
    np.testing.assert_array_equal(back.occupancy, occupancy)
    # No histogram travels: every cell is uniform.
    assert _body(msg)["velocity_pdf_code"]["codes"]["shape"] == [9, 0]
    np.testing.assert_array_equal(back.velocity_pdf(), np.full((9, 6, 5), np.float32(1) / 9))


# --- dense or sparse, by size ---------------------------------------------------------------


def _sparse_share(msg: GridMsg) -> float:
    """The sparse form's code bytes over the dense form's."""
    n, x, y = msg.velocity_pdf_code.shape
    sent = int((msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0).sum())
    return float(sent * (n + (2 if x * y <= 1 << 16 else 4)) / (n * x * y))


@pytest.mark.parametrize("threshold", [0.0, 0.3, 0.6, 0.66, 0.7, 0.9, 1.0])
def test_the_smaller_form_by_a_third_is_sent(threshold: float) -> None:
    """Sparse when it takes at most a third of the dense bytes, else dense."""
    msg = _message(
        random_grid(np.random.default_rng(15), _geometry(40, 30)), pdf_min_occupancy=threshold
    )
    share = _sparse_share(msg)
    assert PDF_FIELD.max_sparse_share == pytest.approx(1 / 3)
    assert _form(_body(msg)) == ("sparse" if share <= PDF_FIELD.max_sparse_share else "dense")
    assert decode(GridMsg, encode(msg)) == msg


def test_the_boundary_is_exact() -> None:
    """M (N + 2) <= N X Y / 3 is sparse, one cell more is dense."""
    geometry = _geometry(9, 9, v=1)  # 81 cells, 9 bins: 27 cells of 11 bytes vs 729 / 3 = 243
    base = GridMsg(
        seq=0, stamp_ns=0, geometry=geometry, origin_cell=(0, 0), robot_position_m=(0.0, 0.0),
        robot_yaw_rad=0.0, robot_velocity_mps=(0.0, 0.0), scan_seq=-1, scan_stamp_ns=0,
        num_objects=0, occupancy=np.full((9, 9), 0.5, np.float32),
        velocity_pdf_code=np.full((9, 9, 9), PDF_CODE_PEAK, np.uint8),
        labels=np.zeros((9, 9), np.int16),
    )  # fmt: skip
    fields = {f: getattr(base, f) for f in GridMsg.wire_fields}
    for sent, form in ((22, "sparse"), (23, "dense")):  # 22 * 11 = 242, 23 * 11 = 253
        codes = np.full((9, 81), PDF_CODE_PEAK, np.uint8)
        codes[0, :sent] = 7
        msg = GridMsg(**{**fields, "velocity_pdf_code": codes.reshape(9, 9, 9)})
        assert _form(_body(msg)) == form
        assert decode(GridMsg, encode(msg)) == msg


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    size=st.tuples(st.integers(3, 12), st.integers(3, 12)),
    v=st.integers(0, 2),
    threshold=st.sampled_from([0.0, 0.02, 0.3, 0.7, 0.95, 1.0]),
)
def test_both_forms_decode_to_the_same_message(
    seed: int, size: tuple[int, int], v: int, threshold: float
) -> None:
    """Whatever form a sender picks, the receiver builds the same message; re-encoding
    gives the form pack chooses."""
    v = min(v, (min(size) - 1) // 2)
    msg = _message(
        random_grid(np.random.default_rng(seed), _geometry(*size, v=v)), pdf_min_occupancy=threshold
    )
    payload = encode(msg)
    for form in ("dense", "sparse"):
        back = decode(GridMsg, _pack(_body_as(msg, form)))
        assert back == msg
        assert encode(back) == payload


def test_the_estimators_grid_sends_only_the_histograms_that_depart_from_uniform() -> None:
    """Its unknown cells (0.5) hold histograms the prediction spread to near uniform: they
    travel as uniform, the objects' peaked ones as they are; the codes travel sparse."""
    grid = estimator_grid(64)
    msg = _message(grid)
    body = _body(msg)
    assert _form(body) == "sparse"
    sent = (msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0)  # [X, Y]
    labels = msg.labels
    np.testing.assert_array_equal(
        sent & ~_near_the_rule(grid, DEFAULT_PDF_MIN_OCCUPANCY),
        sends_histogram_reference(grid, DEFAULT_PDF_MIN_OCCUPANCY)
        & ~_near_the_rule(grid, DEFAULT_PDF_MIN_OCCUPANCY),
    )
    assert (labels == 0).sum() > 1000 and not sent[labels == 0].any()
    assert sent[labels > 0].sum() >= 0.5 * (labels > 0).sum()
    dense_bytes = 49 * 64 * 64
    assert len(encode(msg)) < 0.15 * dense_bytes
    # Every bin's mass within the derived bound of what v2 sent.
    o2, p2 = _v2_masses(grid)
    back = decode(GridMsg, encode(msg)).to_grid()
    m3 = back.occupancy.numpy().astype(np.float64) * back.velocity_pdf.numpy().astype(np.float64)
    rtol, atol = grid_mass_error_bound(49, pdf_min_occupancy=DEFAULT_PDF_MIN_OCCUPANCY)
    assert (np.abs(m3 - o2 * p2) <= atol + rtol * o2 * p2 + SLACK).all()


def test_a_dense_grid_decodes_without_a_copy() -> None:
    msg = _message(estimator_grid(64), pdf_min_occupancy=0.0)
    body = _body(msg)
    assert _form(body) == "dense"
    dense = body["velocity_pdf_code"]
    assert dense["dtype"] == "|u1" and dense["shape"] == [49, 64, 64]
    back = decode(GridMsg, encode(msg))
    assert back == msg
    assert not back.velocity_pdf_code.flags.owndata  # a view of the payload's bytes
    assert not back.velocity_pdf_code.flags.writeable


@pytest.mark.reference
@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    threshold=st.sampled_from([0.0, 1e-3, 0.01, 0.02, 0.1, 0.5]),
    scale=st.sampled_from([1.0, 1e-3, 7.0]),
)
def test_sent_cells_match_a_loop(seed: int, threshold: float, scale: float) -> None:
    """The cells whose histograms travel, against a per-cell loop, histograms at any scale."""
    rng = np.random.default_rng(seed)
    grid = random_grid(rng, _geometry(9, 7, v=1))
    mix = rng.uniform(0.0, 1.0, size=(1, 9, 7)).astype(np.float32)  # towards uniform
    pdf = (mix * grid.velocity_pdf.numpy() + (1 - mix) / 9).astype(np.float32) * np.float32(scale)
    grid = DynamicGrid(
        geometry=grid.geometry, origin_cell=grid.origin_cell, occupancy=grid.occupancy,
        velocity_pdf=torch.from_numpy(pdf), labels=grid.labels, num_objects=grid.num_objects,
    )  # fmt: skip
    msg = _message(grid, pdf_min_occupancy=threshold)
    sent = (msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0)  # not the uniform codes
    want = sends_histogram_reference(grid, threshold)
    near = _near_the_rule(grid, threshold)
    # a histogram that is sent may itself quantise to uniform; none that is dropped is anything else
    assert not (sent & ~want & ~near).any()
    kept_codes = quantise_velocity_pdf(pdf)
    np.testing.assert_array_equal(
        msg.velocity_pdf_code[:, want & ~near], kept_codes[:, want & ~near]
    )


@st.composite
def broken_dense_grids(draw: st.DrawFn) -> tuple[bytes, list[str]]:
    """A valid grid's payload, codes dense, made invalid there; the words its refusal names."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    size = (draw(st.integers(3, 9)), draw(st.integers(3, 9)))
    msg = _message(random_grid(rng, _geometry(*size, v=1)), pdf_min_occupancy=0.3)
    body = _body_as(msg, "dense")
    codes = msg.velocity_pdf_code.copy()  # [9, X, Y]
    dropped = np.argwhere(msg.occupancy < 0.3)
    kinds = ["no peak", "shape", "short", "dtype"] + (["dropped kept"] if dropped.size else [])
    kind = draw(st.sampled_from(kinds))
    words = ["velocity_pdf_code"]
    raw = body["velocity_pdf_code"]
    if kind == "no peak":
        ix, iy = draw(st.integers(0, size[0] - 1)), draw(st.integers(0, size[1] - 1))
        codes[:, ix, iy] = draw(st.integers(0, PDF_CODE_PEAK - 1))
        raw["data"] = codes.tobytes()
        words.append(str(PDF_CODE_PEAK))
    elif kind == "dropped kept":  # a histogram where the occupancy is below the threshold
        ix, iy = dropped[draw(st.integers(0, len(dropped) - 1))]
        codes[:, ix, iy] = 3
        codes[draw(st.integers(0, 8)), ix, iy] = PDF_CODE_PEAK
        raw["data"] = codes.tobytes()
        words.append("below pdf_min_occupancy")
    elif kind == "shape":  # the same bytes, other axes
        x, y = size
        raw["shape"] = draw(
            st.sampled_from([[9, y, x] if x != y else [9, x * y, 1], [3, 3 * x, y]])
        )
        words.append("geometry")
    elif kind == "short":
        raw["data"] = raw["data"][: draw(st.integers(0, len(raw["data"]) - 1))]
        words.append("bytes")
    else:
        raw["dtype"] = draw(st.sampled_from(["<u2", "|i1", "<f4"]))
        words.append("dtype")
    return _pack(body), words


@settings(max_examples=150, deadline=None)
@given(case=broken_dense_grids())
def test_broken_dense_codes_are_refused_by_name(case: tuple[bytes, list[str]]) -> None:
    payload, words = case
    with pytest.raises(CodecError) as info:
        decode(GridMsg, payload)
    for word in words:
        assert word in str(info.value)


# --- the blocked quantiser and dequantiser ------------------------------------------------


# v2's step, as shared.messages computes it.
_LOG_STEP = -math.log(PDF_MIN_RATIO) / (PDF_CODE_PEAK - 1)


def _quantise_whole(pdf: np.ndarray) -> np.ndarray:
    """v2's quantiser: each step over the whole array."""
    peak = pdf.max(axis=0)
    with np.errstate(divide="ignore"):
        level = np.log(pdf)
    level -= np.log(peak)
    level *= np.float32(1.0 / _LOG_STEP)
    level += np.float32(PDF_CODE_PEAK + 0.5)
    np.maximum(level, 0.0, out=level)
    out: np.ndarray = level.astype(np.uint8)
    return out


def _dequantise_whole(code: np.ndarray) -> np.ndarray:
    """v2's dequantiser (each cell summed bin by bin, as numpy does for [N, X, Y], X, Y > 1)."""
    levels = (np.arange(1, PDF_CODE_PEAK + 1, dtype=np.float64) - PDF_CODE_PEAK) * _LOG_STEP
    table = np.concatenate([np.zeros(1), np.exp(levels)]).astype(np.float32)
    pdf = table[code]
    out: np.ndarray = pdf / pdf.sum(axis=0, keepdims=True)
    return out


@pytest.mark.parametrize(
    "shape",
    [(81, 128, 128), (49, 96, 57), (9, 3, 3), (1, 5, 4), (81, 1, 27507), (81, 2, 12950)],
)
def test_blocked_quantiser_and_dequantiser_match_the_whole_array_steps(
    shape: tuple[int, int, int],
) -> None:
    """Bit for bit, whatever the blocks (the last two shapes take the dequantiser's blocked
    path, the first of them with a remainder of one cell)."""
    rng = np.random.default_rng(16)
    n, x, y = shape
    pdf = _random_pdf(rng, n=n, cells=x * y).reshape(shape)
    pdf[:, :, 0] = 0.0
    pdf[0, :, 0] = 1.0  # one-hot column: empty bins
    code = quantise_velocity_pdf(pdf)
    np.testing.assert_array_equal(code, _quantise_whole(pdf))
    np.testing.assert_array_equal(dequantise_velocity_pdf(code), _dequantise_whole(code))


def test_a_cells_histogram_does_not_depend_on_its_company() -> None:
    """One cell alone dequantises as in the whole grid (numpy would sum it pairwise)."""
    rng = np.random.default_rng(17)
    code = quantise_velocity_pdf(_random_pdf(rng, n=81, cells=60).reshape(81, 6, 10))
    whole = dequantise_velocity_pdf(code)
    for ix, iy in ((0, 0), (3, 7), (5, 9)):
        alone = dequantise_velocity_pdf(code[:, ix : ix + 1, iy : iy + 1])
        np.testing.assert_array_equal(alone[:, 0, 0], whole[:, ix, iy])


@pytest.mark.parametrize("sent", [1, 2, 7])
def test_velocity_pdf_of_a_few_cells_equals_the_dense_dequantisation(sent: int) -> None:
    rng = np.random.default_rng(18)
    msg = _message(random_grid(rng, _geometry(12, 10)), pdf_min_occupancy=0.0)
    codes = np.full_like(msg.velocity_pdf_code, PDF_CODE_PEAK)
    cells = rng.choice(120, size=sent, replace=False)
    flat = codes.reshape(81, 120)
    flat[:, cells] = msg.velocity_pdf_code.reshape(81, 120)[:, cells]
    fields = {f: getattr(msg, f) for f in GridMsg.wire_fields}
    few = GridMsg(**{**fields, "velocity_pdf_code": codes})
    np.testing.assert_array_equal(few.velocity_pdf(), _dequantise_whole(codes))


# --- occupancy quantisation -----------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), wide=st.booleans())
def test_occupancy_rounds_to_the_2_pow_minus_15_grid(seed: int, wide: bool) -> None:
    rng = np.random.default_rng(seed)
    occ = rng.random((7, 9))
    occ[0, :4] = (0.0, 0.5, 1.0, 1e-4)
    occ = occ if wide else occ.astype(np.float32)
    q = quantise_occupancy(occ)
    assert q.dtype == np.float32
    assert OCCUPANCY_ERROR_BOUND == 2.0**-16
    assert (np.abs(q.astype(np.float64) - occ.astype(np.float64)) <= OCCUPANCY_ERROR_BOUND).all()
    codes = q.astype(np.float64) / UNIT_CODE_STEP
    np.testing.assert_array_equal(codes, np.rint(codes))
    assert q[0, :3].tolist() == [0.0, 0.5, 1.0]
    np.testing.assert_array_equal(quantise_occupancy(q), q)  # idempotent


# --- dropped histograms against v2 ---------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    v=st.integers(0, 4),
    threshold=st.sampled_from([0.0, 1e-3, 0.02, 0.1, 0.5, 1.0]),
)
def test_dropped_cells_against_v2(seed: int, v: int, threshold: float) -> None:
    """Kept cells: v2's histogram bit for bit, occupancy within 2**-16. Dropped cells:
    uniform, and each bin's mass within (t + e) |p2 - 1/N| + e / N <= t + e of v2's."""
    rng = np.random.default_rng(seed)
    geometry = _geometry(11, 9, v=v)
    n = geometry.num_velocity_bins
    grid = random_grid(rng, geometry)
    back = decode(GridMsg, encode(_message(grid, pdf_min_occupancy=threshold))).to_grid()
    o2, p2 = _v2_masses(grid)
    o3, p3 = back.occupancy.numpy().astype(np.float64), back.velocity_pdf.numpy().astype(np.float64)
    near = _near_the_rule(grid, threshold)
    kept = sends_histogram_reference(grid, threshold) & ~near  # [X, Y]
    dropped = ~sends_histogram_reference(grid, threshold) & ~near
    below = dropped & (o3 < threshold)  # dropped for their occupancy
    e = OCCUPANCY_ERROR_BOUND
    assert (np.abs(o3 - o2) <= e).all()
    np.testing.assert_array_equal(p3[:, kept], p2[:, kept])
    assert (p3[:, dropped] == np.float32(1) / np.float32(n)).all()
    delta = np.abs(o3 * p3 - o2 * p2)  # [N, X, Y]
    assert (delta[:, kept] <= e * p2[:, kept] + SLACK).all()
    fine = (threshold + e) * np.abs(p2 - 1.0 / n) + e / n  # [N, X, Y]
    assert (delta[:, below] <= fine[:, below] + SLACK).all()
    # Dropped near uniform, against the producer's own masses: o |p - 1/N| <= t before
    # rounding, and e / N from rounding the occupancy.
    o1 = grid.occupancy.numpy().astype(np.float64)
    p1 = grid.velocity_pdf.numpy().astype(np.float64)
    p1 = p1 / p1.sum(axis=0)
    raw_delta = np.abs(o3 * p3 - o1 * p1)  # [N, X, Y]
    near_uniform = o1 * np.abs(p1 - 1.0 / n) + e / n  # [N, X, Y]
    assert (raw_delta[:, dropped] <= near_uniform[:, dropped] + SLACK).all()
    assert (raw_delta[:, dropped] <= threshold + e + SLACK).all()
    if threshold in (0.02, 0.1) and n > 1:  # random occupancy and histograms: some of each
        assert kept.any() and below.any()


def test_nothing_or_everything_dropped() -> None:
    rng = np.random.default_rng(5)
    geometry = _geometry(6, 6, v=1)
    grid = random_grid(rng, geometry)
    none_kept = _message(grid, pdf_min_occupancy=1.0)  # random occupancy is below 1
    assert _body(none_kept)["velocity_pdf_code"]["codes"]["shape"] == [9, 0]
    assert (none_kept.velocity_pdf_code == PDF_CODE_PEAK).all()
    all_kept = _message(grid, pdf_min_occupancy=0.0)
    want = quantise_velocity_pdf(grid.velocity_pdf.numpy())
    np.testing.assert_array_equal(all_kept.velocity_pdf_code, want)


def test_few_kept_cells_need_no_valid_histogram_elsewhere() -> None:
    """With at most half the cells kept, only theirs are quantised: the others may be anything."""
    rng = np.random.default_rng(6)
    grid = random_grid(rng, _geometry(6, 6, v=1))
    pdf = grid.velocity_pdf.clone()
    keep = grid.occupancy >= 0.6
    assert 0 < int(keep.sum()) <= 18
    pdf[:, ~keep] = 0.0  # not a histogram
    bad = DynamicGrid(
        geometry=grid.geometry, origin_cell=grid.origin_cell, occupancy=grid.occupancy,
        velocity_pdf=pdf, labels=grid.labels, num_objects=grid.num_objects,
    )  # fmt: skip
    msg = _message(bad, pdf_min_occupancy=0.6)
    assert (msg.velocity_pdf_code[:, ~keep.numpy()] == PDF_CODE_PEAK).all()
    with pytest.raises(ValueError, match="positive peak"):
        _message(bad, pdf_min_occupancy=0.0)


@pytest.mark.parametrize("bad", ["zero", "negative", "nan", "inf"])
def test_a_kept_cell_with_no_histogram_is_refused_when_few_are_kept(bad: str) -> None:
    """The near-uniform rule drops no broken histogram as uniform: a cell above the
    threshold whose histogram is not one is refused, on the gather path (few kept) too."""
    rng = np.random.default_rng(16)
    grid = with_one_hot_histograms(random_grid(rng, _geometry(6, 6, v=1)), rng)
    keep = grid.occupancy >= 0.6
    assert 0 < int(keep.sum()) <= 18  # at most half kept: only they are quantised
    ix, iy = (int(i) for i in torch.nonzero(keep)[0])
    pdf = grid.velocity_pdf.clone()
    pdf[:, ix, iy] = 1.0 / 9  # uniform, then broken
    if bad == "zero":
        pdf[:, ix, iy] = 0.0
    else:
        pdf[0, ix, iy] = {"negative": -1e-3, "nan": math.nan, "inf": math.inf}[bad]
    broken = DynamicGrid(
        geometry=grid.geometry, origin_cell=grid.origin_cell, occupancy=grid.occupancy,
        velocity_pdf=pdf, labels=grid.labels, num_objects=grid.num_objects,
    )  # fmt: skip
    with pytest.raises(ValueError, match="velocity_pdf"):
        _message(broken, pdf_min_occupancy=0.5)


@pytest.mark.parametrize("threshold", [0.05, 0.5, 0.95])
def test_both_quantising_paths_agree(threshold: float) -> None:
    """Most cells kept (quantise all, then blank) or few (gather, quantise, scatter): same codes."""
    grid = random_grid(np.random.default_rng(13), _geometry(20, 18))
    msg = _message(grid, pdf_min_occupancy=threshold)
    want = quantise_velocity_pdf(grid.velocity_pdf.numpy())
    want[:, ~sends_histogram_reference(grid, threshold)] = PDF_CODE_PEAK
    near = _near_the_rule(grid, threshold)
    np.testing.assert_array_equal(msg.velocity_pdf_code[:, ~near], want[:, ~near])
    if threshold == 0.05:  # most cells kept: the quantise-all path
        assert sends_histogram_reference(grid, threshold).mean() > 0.5


@pytest.mark.reference
@pytest.mark.parametrize("share", [0.0, 0.1, 0.39, 0.41, 0.8, 1.0])
def test_scatter_columns_matches_a_loop(share: float) -> None:
    rng = np.random.default_rng(14)
    cells = np.flatnonzero(rng.random(50) < share).astype(np.uint16)
    values = rng.integers(0, 200, size=(7, cells.size)).astype(np.uint8)
    out = scatter_columns(values, cells, num_columns=50, fill=255)
    want = np.full((7, 50), 255, np.uint8)
    for j, c in enumerate(cells):
        for r in range(7):
            want[r, int(c)] = values[r, j]
    np.testing.assert_array_equal(out, want)


@pytest.mark.parametrize("threshold", [math.nan, -0.1, 1.5, math.inf])
def test_from_grid_refuses_a_bad_threshold(threshold: float) -> None:
    grid = random_grid(np.random.default_rng(7), _geometry(5, 5, v=1))
    with pytest.raises(ValueError, match="pdf_min_occupancy"):
        _message(grid, pdf_min_occupancy=threshold)


def test_constructor_refuses_a_histogram_below_the_threshold() -> None:
    msg = _message(
        random_grid(np.random.default_rng(8), _geometry(6, 5, v=1)), pdf_min_occupancy=0.0
    )
    fields = {f: getattr(msg, f) for f in GridMsg.wire_fields}
    with pytest.raises(ValueError, match=r"velocity_pdf_code: cell .* below pdf_min_occupancy"):
        GridMsg(**{**fields, "pdf_min_occupancy": 0.5})
    codes = msg.velocity_pdf_code.copy()
    codes[:, msg.occupancy < 0.5] = PDF_CODE_PEAK
    assert GridMsg(**{**fields, "pdf_min_occupancy": 0.5, "velocity_pdf_code": codes})


# --- the whole round trip --------------------------------------------------------------------


def _check_round_trip_bound(grid: DynamicGrid, threshold: float) -> GridMsg:
    """``|m' - m| <= atol + rtol m`` for every cell and bin; over any set of one dropped
    cell's velocities, less than ``(t + e)(1 - 1/N) + e``."""
    msg = _message(grid, pdf_min_occupancy=threshold)
    back = decode(GridMsg, encode(msg)).to_grid()
    n = grid.geometry.num_velocity_bins
    o = grid.occupancy.numpy().astype(np.float64)
    p = grid.velocity_pdf.numpy().astype(np.float64)
    o3 = back.occupancy.numpy().astype(np.float64)
    m, m3 = o * p, o3 * back.velocity_pdf.numpy().astype(np.float64)  # [N, X, Y]
    rtol, atol = grid_mass_error_bound(n, pdf_min_occupancy=threshold)
    assert (np.abs(m3 - m) <= atol + rtol * m + SLACK).all()
    assert (np.abs(o3 - o) <= OCCUPANCY_ERROR_BOUND).all()
    assert torch.equal(back.labels, grid.labels)
    dropped = o3 < threshold  # [X, Y]
    delta = (m3 - m)[:, dropped]  # [N, D]
    worst_set = np.maximum(delta.clip(min=0).sum(axis=0), (-delta).clip(min=0).sum(axis=0))  # [D]
    e = OCCUPANCY_ERROR_BOUND
    assert (worst_set <= (threshold + e) * (1 - 1 / n) + e + SLACK).all()
    return msg


def test_error_bound_value() -> None:
    rtol, atol = grid_mass_error_bound(81, pdf_min_occupancy=0.02)
    assert (rtol, atol) == (velocity_pdf_error_bound(81)[0], 0.02 + 2.0**-16)
    assert rtol < 0.0453
    assert grid_mass_error_bound(81, pdf_min_occupancy=0.0)[1] == 1e-4 + 2.0**-16


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    v=st.integers(0, 4),
    threshold=st.sampled_from([0.0, 0.005, 0.02, 0.2]),
)
def test_round_trip_bound_on_random_grids(seed: int, v: int, threshold: float) -> None:
    _check_round_trip_bound(
        random_grid(np.random.default_rng(seed), _geometry(10, 9, v=v)), threshold
    )


@pytest.mark.parametrize("threshold", [0.0, 0.02, 0.05])
def test_round_trip_bound_on_a_typical_grid(threshold: float) -> None:
    grid = typical_grid(np.random.default_rng(9), _geometry(64, 64))
    msg = _check_round_trip_bound(grid, threshold)
    if threshold > 0.0:  # the free cells are dropped, the objects and the unknown kept
        labels = grid.labels.numpy()
        sent = (msg.velocity_pdf_code != PDF_CODE_PEAK).any(axis=0)
        assert not sent[labels == LABEL_FREE].any()
        assert sent[(labels >= 1) & (labels <= grid.num_objects)].all()


@pytest.mark.parametrize("threshold", [0.0, 0.02])
def test_round_trip_bound_on_the_estimators_grid(threshold: float) -> None:
    grid = estimator_grid()
    msg = _check_round_trip_bound(grid, threshold)
    assert grid.num_objects >= 2
    dropped = msg.occupancy < threshold
    assert dropped.mean() > 0.3 if threshold else not dropped.any()  # the seen free space


# --- reading --------------------------------------------------------------------------------


@pytest.mark.parametrize("dropped_share", [0.0, 0.3, 0.9, 1.0])
def test_velocity_pdf_equals_the_dense_dequantisation(dropped_share: float) -> None:
    """velocity_pdf fills uniform cells instead of dequantising them: the same values."""
    rng = np.random.default_rng(10)
    msg = _message(random_grid(rng, _geometry(12, 10)), pdf_min_occupancy=0.0)
    codes = msg.velocity_pdf_code.copy()
    codes[:, rng.random((12, 10)) < dropped_share] = PDF_CODE_PEAK
    fields = {f: getattr(msg, f) for f in GridMsg.wire_fields}
    msg = GridMsg(**{**fields, "velocity_pdf_code": codes})
    np.testing.assert_array_equal(msg.velocity_pdf(), dequantise_velocity_pdf(codes))


def _v2_payload(msg: GridMsg) -> bytes:
    """What GridMsg v2's encode made of the same grid."""
    body = _body(msg)
    body["schema_version"] = 2
    del body["pdf_min_occupancy"]
    for name, dtype in (("occupancy", "<f4"), ("velocity_pdf_code", "|u1"), ("labels", "<i2")):
        arr = np.ascontiguousarray(getattr(msg, name), dtype=dtype)
        body[name] = {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}
    packed = msgpack.packb(body, use_bin_type=True)
    assert isinstance(packed, bytes)
    return packed


def test_v2_wire_fields_read_a_v2_body() -> None:
    """GridMsg's side of reading old recordings: its v2 fields build the same message."""
    msg = _message(
        typical_grid(np.random.default_rng(11), _geometry(16, 12, v=2)), pdf_min_occupancy=0.0
    )
    body = msgpack.unpackb(_v2_payload(msg), raw=False)
    specs = GridMsg.older_wire_fields[2]
    assert set(body) - {"type", "schema_version"} == set(specs)
    values: dict[str, Any] = {
        name: spec.unpack(body[name], name=name) for name, spec in specs.items()
    }
    assert GridMsg(**values) == msg


def test_v2_payload_decodes() -> None:
    """A recording's v2 grid decodes (pdf_min_occupancy 0) and re-encodes as v3."""
    msg = _message(
        typical_grid(np.random.default_rng(12), _geometry(16, 12, v=2)), pdf_min_occupancy=0.0
    )
    v2 = _v2_payload(msg)
    assert decode(GridMsg, v2) == msg
    assert decode("GridMsg", v2) == msg and decode_any(v2) == msg
    assert _body(decode(GridMsg, v2))["schema_version"] == 3
    assert MessageBase.older_wire_fields == {} and set(GridMsg.older_wire_fields) == {2}
    with pytest.raises(CodecError, match="schema_version"):
        decode(GridMsg, v2.replace(b"\xaeschema_version\x02", b"\xaeschema_version\x01"))
    # v2's fields only: v3's threshold, or its compact forms, are refused there.
    body = msgpack.unpackb(v2, raw=False)
    with pytest.raises(CodecError, match=r"unknown field\(s\) \['pdf_min_occupancy'\]"):
        decode(GridMsg, _pack({**body, "pdf_min_occupancy": 0.0}))
    compact = _body(msg)
    with pytest.raises(CodecError, match="occupancy: dtype '<u2'"):
        decode(GridMsg, _pack({**body, "occupancy": compact["occupancy"]}))
