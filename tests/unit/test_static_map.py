"""The static map: cells and updates, rasterising a scenario, reading map_server files."""

from __future__ import annotations

import io
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from shared.map_server import MapError, load_map_server, load_map_server_grid
from shared.scenario import BoxObstacle, PolygonObstacle, Scenario, WorldSpec, load_scenario
from shared.static_map import StaticMap, static_map_from_scenario

MAP_DIR = Path(__file__).resolve().parents[1] / "data" / "maps"


def small_map(nx: int = 5, ny: int = 4) -> StaticMap:
    return StaticMap(
        occupied=np.zeros((nx, ny), dtype=np.bool_), origin_m=(-1.0, 2.0), resolution_m=0.5
    )


# --- StaticMap ----------------------------------------------------------------------


def test_cells_and_centres_follow_the_cell_centre_origin() -> None:
    m = small_map()
    assert m.size_cells == (5, 4)
    assert m.center_m(0, 0) == (-1.0, 2.0)
    assert m.center_m(2, 3) == (0.0, 3.5)
    assert m.bounds_m == (-1.25, 1.75, 1.25, 3.75)
    assert m.cell_of((-1.0, 2.0)) == (0, 0)
    assert m.cell_of((-1.24, 1.76)) == (0, 0)
    assert m.cell_of((-0.74, 2.24)) == (1, 0)
    assert m.cell_of((-0.76, 2.26)) == (0, 1)
    assert m.cell_of((-0.75, 2.25)) == (1, 1)  # floor(x + 1/2): a shared edge goes up
    assert m.cell_of((-2.0, 0.0)) == (-2, -4)  # outside the map, still a cell
    assert m.contains_cell(4, 3) and not m.contains_cell(5, 0) and not m.contains_cell(0, -1)
    np.testing.assert_array_equal(
        m.cells_of(np.array([[0.0, 3.5], [1.2, 1.8]])), np.array([[2, 3], [4, 0]])
    )
    for ix in range(-2, 7):
        for iy in range(-2, 6):
            assert m.cell_of(m.center_m(ix, iy)) == (ix, iy)


def test_the_map_is_a_frozen_copy() -> None:
    grid = np.zeros((3, 3), dtype=np.bool_)
    m = StaticMap(occupied=grid, origin_m=(0, 0), resolution_m=1)
    grid[1, 1] = True
    assert not m.occupied.any()
    assert not m.occupied.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        m.occupied[0, 0] = True
    assert m.origin_m == (0.0, 0.0) and isinstance(m.resolution_m, float)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"occupied": np.zeros((3, 3), dtype=np.uint8)}, "bool array"),
        ({"occupied": [[False]]}, "bool array"),
        ({"occupied": np.zeros(3, dtype=np.bool_)}, r"\[X, Y\]"),
        ({"occupied": np.zeros((0, 3), dtype=np.bool_)}, r"\[X, Y\]"),
        ({"origin_m": (0.0, math.nan)}, "origin_m"),
        ({"resolution_m": 0.0}, "resolution_m"),
        ({"resolution_m": math.inf}, "resolution_m"),
    ],
)
def test_bad_maps_are_refused(kwargs: dict[str, object], fragment: str) -> None:
    args: dict[str, object] = {
        "occupied": np.zeros((3, 3), dtype=np.bool_),
        "origin_m": (0.0, 0.0),
        "resolution_m": 0.1,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=fragment):
        StaticMap(**args)  # type: ignore[arg-type]


def test_with_occupied_is_a_union_and_returns_the_same_map_when_nothing_changes() -> None:
    m = small_map()
    mask = np.zeros((5, 4), dtype=np.bool_)
    mask[1, 2] = True
    a = m.with_occupied(mask)
    assert a is not m and a.occupied[1, 2] and a.occupied.sum() == 1
    assert not m.occupied.any()  # the original is untouched
    assert a.with_occupied(mask) is a
    b = a.with_occupied(np.array([[0, 0], [1, 2], [9, 9], [-1, 0]]))  # off-map cells dropped
    assert b.occupied.sum() == 2 and b.occupied[0, 0]
    assert b.with_occupied(np.array([[9, 9]])) is b
    assert b.with_occupied(np.zeros((0, 2), dtype=np.int64)) is b
    c = b.with_occupied_points(np.array([[1.2, 3.7], [50.0, 50.0]]))
    assert c.occupied[4, 3] and c.occupied.sum() == 3
    assert c.with_occupied_points(np.array([[1.1, 3.6]])) is c
    assert c.origin_m == m.origin_m and c.resolution_m == m.resolution_m
    with pytest.raises(ValueError, match="shape"):
        m.with_occupied(np.zeros((4, 5), dtype=np.bool_))
    with pytest.raises(ValueError, match="integer cells"):
        m.with_occupied(np.array([[0.5, 1.0]]))
    with pytest.raises(ValueError, match="finite"):
        m.with_occupied_points(np.array([[math.nan, 0.0]]))
    assert m.is_occupied_at((50.0, 0.0)) and not m.is_occupied_at((0.0, 3.0))


# --- from a scenario ----------------------------------------------------------------


def with_world(
    bounds_m: tuple[float, float, float, float],
    obstacles: tuple[BoxObstacle | PolygonObstacle, ...],
) -> Scenario:
    return replace(
        load_scenario("crossroad"), world=WorldSpec(bounds_m=bounds_m), static_obstacles=obstacles
    )


def test_crossroad_blocks_and_bounds() -> None:
    s = load_scenario("crossroad")
    m = static_map_from_scenario(s)
    assert m.resolution_m == s.grid.cell_size_m
    assert m.origin_m == pytest.approx((-6.0, -6.0))
    assert m.size_cells == (121, 121)
    # The cell centred on a block's edge is half inside it: occupied; the next one is free.
    assert m.is_occupied_at((1.5, 3.0)) and not m.is_occupied_at((1.4, 3.0))
    assert m.is_occupied_at((-1.5, -3.0)) and not m.is_occupied_at((-1.4, -3.0))
    assert m.is_occupied_at((3.75, 3.75)) and m.is_occupied_at((-5.0, -5.0))
    assert not m.is_occupied_at((0.0, 0.0)) and not m.is_occupied_at((5.0, 0.0))
    # Cells centred on the bounds reach outside them.
    assert m.occupied[0, :].all() and m.occupied[-1, :].all()
    assert m.occupied[:, 0].all() and m.occupied[:, -1].all()
    assert not m.is_occupied_at((5.9, 0.0)) and not m.is_occupied_at((0.0, -5.9))
    # Centres lie on the robot grid's world lattice: whole multiples of the cell size.
    ix, iy = m.cell_of((0.0, 0.0))
    assert m.center_m(ix, iy) == pytest.approx((0.0, 0.0))


def test_bounds_on_cell_edges_leave_no_ring_and_resolution_can_be_overridden() -> None:
    m = static_map_from_scenario(with_world((-1.0, -1.0, 1.0, 2.0), ()), resolution_m=0.5)
    # Centres at -1, -0.5, ..., 1 and -1 .. 2: the end cells still reach outside.
    assert m.size_cells == (5, 7) and m.origin_m == (-1.0, -1.0)
    assert m.occupied[0].all() and m.occupied[-1].all() and not m.occupied[1:-1, 1:-1].any()
    edges = static_map_from_scenario(with_world((-1.25, -0.25, 1.25, 0.25), ()), resolution_m=0.5)
    assert edges.size_cells == (5, 1) and not edges.occupied.any()
    with pytest.raises(ValueError, match="resolution_m"):
        static_map_from_scenario(with_world((0.0, 0.0, 1.0, 1.0), ()), resolution_m=-1.0)


def covers_with_positive_area(m: StaticMap, vertices: np.ndarray, ix: int, iy: int) -> bool:
    """Slow reference: does any of a fine lattice of points strictly inside the cell lie
    inside the polygon? (Even-odd by crossing count, edge by edge.)"""
    cx, cy = m.center_m(ix, iy)
    h = m.resolution_m / 2.0
    offsets = np.linspace(-h, h, 23)[1:-1]
    px = (cx + offsets[:, None] + 0.0 * offsets[None, :]).ravel()
    py = (cy + 0.0 * offsets[:, None] + offsets[None, :]).ravel()
    inside = np.zeros(px.shape, dtype=bool)
    n = len(vertices)
    for k in range(n):
        (x0, y0), (x1, y1) = vertices[k], vertices[(k + 1) % n]
        if y0 == y1:
            continue  # a horizontal edge is never crossed by a horizontal ray
        crosses = ((y0 > py) != (y1 > py)) & (px < x0 + (py - y0) * (x1 - x0) / (y1 - y0))
        inside ^= crosses
    return bool(inside.any())


def distance_to_outline(point: tuple[float, float], vertices: np.ndarray) -> float:
    best = math.inf
    n = len(vertices)
    p = np.asarray(point)
    for k in range(n):
        a, b = vertices[k], vertices[(k + 1) % n]
        t = float(np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))))
    return best


@pytest.mark.reference
@pytest.mark.parametrize(
    "obstacle",
    [
        BoxObstacle(name="rotated", center_m=(0.13, -0.21), size_m=(1.3, 0.45), yaw_rad=0.6),
        BoxObstacle(name="diamond", center_m=(0.0, 0.0), size_m=(1.0, 1.0), yaw_rad=math.pi / 4),
        PolygonObstacle(
            name="concave",
            vertices_m=(
                (-1.1, -0.9),
                (1.05, -0.9),
                (1.05, 1.1),
                (0.5, 1.1),
                (0.5, -0.2),
                (-1.1, -0.2),
            ),
        ),
        PolygonObstacle(name="sliver", vertices_m=((-1.0, 0.02), (1.0, 0.0), (1.0, 0.07))),
        # Reaching past the bounds: only the part inside counts (the rest is outside anyway).
        BoxObstacle(name="past", center_m=(1.4, 0.0), size_m=(1.0, 0.4)),
    ],
    ids=lambda o: o.name,
)
def test_rasterised_obstacles_against_a_slow_reference(
    obstacle: BoxObstacle | PolygonObstacle,
) -> None:
    bounds = (-1.5, -1.5, 1.5, 1.5)
    m = static_map_from_scenario(with_world(bounds, (obstacle,)), resolution_m=0.1)
    empty = static_map_from_scenario(with_world(bounds, ()), resolution_m=0.1)
    vertices = np.asarray(
        obstacle.vertices_m() if isinstance(obstacle, BoxObstacle) else obstacle.vertices_m
    )
    nx, ny = m.size_cells
    half_diagonal = m.resolution_m / math.sqrt(2.0)
    for ix in range(nx):
        for iy in range(ny):
            if empty.occupied[ix, iy]:
                assert m.occupied[ix, iy]
                continue
            if covers_with_positive_area(m, vertices, ix, iy):
                assert m.occupied[ix, iy], (ix, iy)
            elif m.occupied[ix, iy]:
                # Only a cell the outline passes through can overlap with an area the
                # reference's lattice is too coarse to see.
                assert distance_to_outline(m.center_m(ix, iy), vertices) <= half_diagonal


def test_an_edge_on_a_cell_boundary_does_not_mark_the_neighbour() -> None:
    box = BoxObstacle(name="b", center_m=(0.0, 0.0), size_m=(0.4, 0.2))  # x in [-0.2, 0.2]
    m = static_map_from_scenario(with_world((-1.05, -1.05, 1.05, 1.05), (box,)), resolution_m=0.1)
    # Cell edges at +-0.05, +-0.15, +-0.25: the box's edge at 0.2 is inside the 0.2 cell...
    assert m.is_occupied_at((0.2, 0.0)) and not m.is_occupied_at((0.3, 0.0))
    box = BoxObstacle(name="b", center_m=(0.0, 0.0), size_m=(0.5, 0.3))  # x in [-0.25, 0.25]
    m = static_map_from_scenario(with_world((-1.05, -1.05, 1.05, 1.05), (box,)), resolution_m=0.1)
    # ... and at 0.25 on the boundary between the 0.2 and 0.3 cells: only the 0.2 cell.
    assert m.is_occupied_at((0.2, 0.1)) and not m.is_occupied_at((0.3, 0.1))
    assert m.is_occupied_at((0.0, 0.1)) and not m.is_occupied_at((0.0, 0.2))


# --- map_server -----------------------------------------------------------------------

TINY_EXPECTED = np.array(
    # As drawn, top row first; the loaded grid is [ix, iy] with iy = 0 at the bottom.
    [[100, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 100]],
    dtype=np.int8,
)


@pytest.mark.parametrize("name", ["tiny.yaml", "tiny_ascii.yaml"])
def test_shipped_tiny_maps_rows_flip_and_origin_is_the_corner(name: str) -> None:
    grid = load_map_server_grid(MAP_DIR / name)
    assert grid.values.shape == (4, 3)
    np.testing.assert_array_equal(grid.values, np.flipud(TINY_EXPECTED).T)
    assert grid.values[0, 2] == 100  # the image's top-left pixel: smallest x, largest y
    assert grid.values[3, 0] == 100  # bottom-right: largest x, smallest y
    assert grid.values[1, 1] == -1  # 205 is map_saver's unknown grey
    assert grid.origin_m == (-0.75, 2.25)  # corner (-1, 2) + half a 0.5 m cell
    assert grid.resolution_m == 0.5 and grid.mode == "trinary"
    m = load_map_server(MAP_DIR / name)
    np.testing.assert_array_equal(m.occupied, grid.values != 0)  # unknown counts as occupied
    assert m.is_occupied_at((-0.75, 3.25)) and not m.is_occupied_at((-0.25, 3.25))
    assert m.bounds_m == (-1.0, 2.0, 1.0, 3.5)


def pgm_p5(rows: list[list[int]], *, maxval: int = 255) -> bytes:
    h, w = len(rows), len(rows[0])
    dtype = ">u2" if maxval > 255 else "u1"
    return f"P5\n{w} {h}\n{maxval}\n".encode() + np.array(rows, dtype=dtype).tobytes()


def pgm_p2(rows: list[list[int]], *, maxval: int = 255) -> bytes:
    h, w = len(rows), len(rows[0])
    body = "\n".join(" ".join(str(v) for v in row) for row in rows)
    return f"P2\n# comment\n{w} {h}\n# another\n{maxval}\n{body}\n".encode()


def png(array: np.ndarray, mode: str) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array, mode=mode).save(out, format="PNG")
    return out.getvalue()


def write_map(
    tmp_path: Path,
    image_bytes: bytes | None,
    *,
    image_name: str = "map.pgm",
    yaml_text: str | None = None,
    **fields: Any,
) -> Path:
    values: dict[str, object] = {
        "image": image_name,
        "resolution": 0.05,
        "origin": "[0.0, 0.0, 0.0]",
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    values.update(fields)
    if image_bytes is not None:
        (tmp_path / image_name).write_bytes(image_bytes)
    path = tmp_path / "map.yaml"
    if yaml_text is None:
        yaml_text = "".join(f"{k}: {v}\n" for k, v in values.items() if v is not DROP)
    path.write_text(yaml_text)
    return path


DROP = object()


def values_of(path: Path) -> np.ndarray:
    """The loaded values as drawn: top row first."""
    return np.flipud(load_map_server_grid(path).values.T)


def test_trinary_thresholds_are_strict(tmp_path: Path) -> None:
    row = [[0, 50, 52, 128, 200, 206, 255]]
    # p = 1 - v/255: 1.0, 0.804, 0.796, 0.498, 0.216, 0.192, 0.0
    path = write_map(tmp_path, pgm_p5(row), occupied_thresh=0.8, free_thresh=0.2)
    np.testing.assert_array_equal(values_of(path), [[100, 100, -1, -1, -1, 0, 0]])
    # A tie is neither: occupied needs p > occupied_thresh, free needs p < free_thresh.
    path = write_map(tmp_path, pgm_p5(row), occupied_thresh=1.0, free_thresh=0.0)
    np.testing.assert_array_equal(values_of(path), [[-1] * 7])


def test_negate_swaps_black_and_white(tmp_path: Path) -> None:
    row = [[0, 128, 255]]
    plain = write_map(tmp_path, pgm_p5(row))
    np.testing.assert_array_equal(values_of(plain), [[100, -1, 0]])
    for negate in (1, "true"):
        path = write_map(tmp_path, pgm_p5(row), negate=negate)
        np.testing.assert_array_equal(values_of(path), [[0, -1, 100]])
    path = write_map(tmp_path, pgm_p5(row), negate="false")
    np.testing.assert_array_equal(values_of(path), [[100, -1, 0]])


def test_ascii_and_16_bit_pgm_scale_by_maxval_exactly(tmp_path: Path) -> None:
    # 3505 / 10000: p = 0.6495, not above 0.65; rounded to 8 bits first (89 / 255) it would be.
    path = write_map(tmp_path, pgm_p2([[0, 3505, 10000]], maxval=10000))
    np.testing.assert_array_equal(values_of(path), [[100, -1, 0]])
    path = write_map(tmp_path, pgm_p5([[0, 3505, 10000]], maxval=10000))
    np.testing.assert_array_equal(values_of(path), [[100, -1, 0]])
    path = write_map(tmp_path, pgm_p5([[0, 30000, 65535]], maxval=65535))
    np.testing.assert_array_equal(values_of(path), [[100, -1, 0]])
    path = write_map(tmp_path, pgm_p2([[0, 1, 3]], maxval=3))  # p = 1, 2/3, 0
    np.testing.assert_array_equal(values_of(path), [[100, 100, 0]])


def test_colour_averages_the_channels(tmp_path: Path) -> None:
    rgb = np.array([[[255, 0, 0], [255, 255, 0], [255, 255, 255], [10, 10, 10]]], dtype=np.uint8)
    # shade 1/3 -> p 0.667 occupied; 2/3 -> 0.333 unknown; white free; dark occupied.
    path = write_map(tmp_path, png(rgb, "RGB"), image_name="map.png")
    np.testing.assert_array_equal(values_of(path), [[100, -1, 0, 100]])


def test_trinary_averages_alpha_in_as_map_server_does(tmp_path: Path) -> None:
    la = np.array([[[0, 255], [0, 0], [255, 0], [255, 255]]], dtype=np.uint8)
    # shades (3L + A) / 4: 0.25 (p 0.75), 0 (p 1), 0.75 (p 0.25), 1 (p 0).
    path = write_map(tmp_path, png(la, "LA"), image_name="map.png")
    np.testing.assert_array_equal(values_of(path), [[100, 100, -1, 0]])


def test_scale_mode_grades_between_thresholds_and_alpha_is_unknown(tmp_path: Path) -> None:
    la = np.array(
        [[[255, 255], [0, 255], [128, 255], [230, 255], [255, 254], [0, 0]]], dtype=np.uint8
    )
    path = write_map(
        tmp_path,
        png(la, "LA"),
        image_name="map.png",
        mode="scale",
        occupied_thresh=0.8,
        free_thresh=0.2,
    )
    # 128: p = 127/255 = 0.498 -> rint(100 * 0.298 / 0.6) = 50; 230: p = 0.098 < 0.2 -> 0.
    np.testing.assert_array_equal(values_of(path), [[0, 100, 50, 0, -1, -1]])
    m = load_map_server(path)
    assert m.occupied.ravel().tolist() == [False, True, True, False, True, True]


def test_raw_mode_keeps_the_value_and_ignores_negate(tmp_path: Path) -> None:
    row = [[0, 1, 100, 101, 255]]
    for negate in (0, 1):
        path = write_map(tmp_path, pgm_p5(row), mode="raw", negate=negate)
        np.testing.assert_array_equal(values_of(path), [[0, 1, 100, -1, -1]])
    # Routing: only 0 is free.
    assert load_map_server(path).occupied.ravel().tolist() == [False, True, True, True, True]


def test_palette_png_with_transparency(tmp_path: Path) -> None:
    img = Image.new("P", (3, 1))
    img.putpalette([0, 0, 0, 255, 255, 255, 128, 128, 128])
    img.putdata([0, 1, 2])
    out = io.BytesIO()
    img.save(out, format="PNG", transparency=1)  # white fully transparent
    path = write_map(tmp_path, out.getvalue(), image_name="map.png", mode="scale")
    # Grey 128: p = 127/255 = 0.498 -> rint(100 * (0.498 - 0.196) / (0.65 - 0.196)) = 67.
    np.testing.assert_array_equal(values_of(path), [[100, -1, 67]])


def test_absolute_image_path(tmp_path: Path) -> None:
    image = tmp_path / "elsewhere.pgm"
    image.write_bytes(pgm_p5([[0, 255]]))
    sub = tmp_path / "sub"
    sub.mkdir()
    path = write_map(sub, None, image=str(image))
    np.testing.assert_array_equal(values_of(path), [[100, 0]])


def refusal(path: Path) -> str:
    with pytest.raises(MapError) as info:
        load_map_server(path)
    message = str(info.value)
    assert message == "\n".join(info.value.problems)
    assert all(line.startswith(str(path)) for line in info.value.problems)
    assert isinstance(info.value, ValueError)
    return message


@pytest.mark.parametrize(
    ("fields", "fragments"),
    [
        ({"image": DROP}, ["image: missing", "path to the image"]),
        ({"image": '""'}, ['image = ""', "non-empty path"]),
        ({"resolution": DROP}, ["resolution: missing", "> 0"]),
        ({"resolution": -0.05}, ["resolution = -0.05", "> 0"]),
        ({"resolution": "fine"}, ['resolution = "fine"', "a number"]),
        ({"resolution": "true"}, ["resolution = true", "a number"]),
        ({"resolution": ".nan"}, ["resolution = nan", "a number"]),
        ({"origin": DROP}, ["origin: missing", "[x, y, yaw]"]),
        ({"origin": "[0.0, 0.0]"}, ["origin = [0.0, 0.0]", "three numbers"]),
        ({"origin": "[0.0, a, 0.0]"}, ['origin = [0.0, "a", 0.0]', "three numbers"]),
        ({"origin": "[1.0, 2.0, 0.5]"}, ["origin[2] (yaw) = 0.5", "must be 0", "rotated"]),
        ({"negate": DROP}, ["negate: missing", "0, 1, true or false"]),
        ({"negate": 2}, ["negate = 2", "0, 1, true or false"]),
        ({"occupied_thresh": DROP}, ["occupied_thresh: missing", "in [0, 1]"]),
        ({"occupied_thresh": 1.5}, ["occupied_thresh = 1.5", "in [0, 1]"]),
        ({"free_thresh": -0.1}, ["free_thresh = -0.1", "in [0, 1]"]),
        ({"free_thresh": 0.7}, ["free_thresh = 0.7", "< occupied_thresh = 0.65"]),
        ({"mode": "binary"}, ['mode = "binary"', '"trinary", "scale", "raw"']),
        ({"mode": "Trinary"}, ['mode = "Trinary"', '"trinary", "scale", "raw"']),
    ],
)
def test_bad_yaml_fields_are_refused_naming_file_field_and_allowed(
    tmp_path: Path, fields: dict[str, Any], fragments: list[str]
) -> None:
    message = refusal(write_map(tmp_path, pgm_p5([[0, 255]]), **fields))
    for fragment in fragments:
        assert fragment in message


def test_every_bad_field_is_reported_at_once(tmp_path: Path) -> None:
    path = write_map(tmp_path, pgm_p5([[0]]), resolution=DROP, mode="binary", negate=3)
    with pytest.raises(MapError) as info:
        load_map_server(path)
    assert len(info.value.problems) == 3


@pytest.mark.parametrize(
    ("yaml_text", "fragments"),
    [
        ("image: [unclosed\n", ["not valid YAML"]),
        ("- a\n- b\n", ["must be a YAML mapping", "got a list"]),
        ("", ["must be a YAML mapping", "got an empty document"]),
        ("image: a.pgm\nimage: b.pgm\n", ["not valid YAML", "duplicate"]),
    ],
)
def test_bad_yaml_documents_are_refused(
    tmp_path: Path, yaml_text: str, fragments: list[str]
) -> None:
    message = refusal(write_map(tmp_path, None, yaml_text=yaml_text))
    for fragment in fragments:
        assert fragment in message


def test_missing_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="cannot read the map's YAML file"):
        load_map_server(tmp_path / "nowhere.yaml")
    message = refusal(write_map(tmp_path, None, image="absent.pgm"))
    assert 'image = "' in message and "absent.pgm" in message
    assert "cannot read the image file" in message


@pytest.mark.parametrize(
    ("image", "fragment"),
    [
        (b"not an image at all", "not a usable image"),
        (b"P5\n2 2\n255\n\x00\x01", "truncated"),
        (b"P5\n2 x\n255\n\x00\x01\x02\x03", "height must be a positive integer"),
        (b"P5\n2 2\n0\n\x00\x01\x02\x03", "maxval in [1, 65535]"),
        (b"P2\n2 1\n255\n0\n", "need 2 non-negative integers"),
        (b"P2\n2 1\n10\n0 11\n", "a value 11 > maxval 10"),
    ],
)
def test_bad_images_are_refused(tmp_path: Path, image: bytes, fragment: str) -> None:
    message = refusal(write_map(tmp_path, image))
    assert "image = " in message and fragment in message


def test_unknown_keys_are_ignored_like_map_server(tmp_path: Path) -> None:
    path = write_map(tmp_path, pgm_p5([[0, 255]]), unknown_key="whatever")
    np.testing.assert_array_equal(values_of(path), [[100, 0]])
