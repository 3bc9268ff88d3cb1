"""The static world as the robot knows it: a boolean occupancy map for global routing.

A :class:`StaticMap` is a world-aligned grid of square cells, indexed
``[ix, iy]`` with world x first like every grid of the project
(``shared.geometry``). ``origin_m`` is the world position of the *centre* of
cell ``[0, 0]``, so cell ``(ix, iy)`` covers the square of side
``resolution_m`` centred on ``origin_m + (ix, iy) * resolution_m``, and a
point's cell is ``floor((p - origin_m) / resolution_m + 0.5)``, the rule
``GridGeometry.world_to_index`` uses. A map holds no notion of "unknown": a
cell is occupied (the route may not use it) or not.

Two sources:

* :func:`static_map_from_scenario` rasterises a scenario's static obstacles
  over ``world.bounds_m``. Its cells sit on the world lattice the robot's grid
  uses (centres at whole multiples of the resolution), so a cell the BOF sees
  maps onto one cell here. A cell is occupied if an obstacle covers part of
  it with positive area (touching an edge does not count), or if part of it
  with positive area lies outside the world's bounds: the robot must not
  leave them.
* :func:`load_map_server` reads the ROS map_server format (a YAML file and an
  image), with the semantics of ROS 2's ``nav2_map_server`` (``map_io.cpp``),
  which keeps those of ROS 1's ``map_server``:

  - every pixel's *shade* is the mean of its red, green and blue channels
    scaled to ``[0, 1]`` (a grey pixel is its grey value); in ``trinary``
    mode an image with an alpha channel averages the alpha in as a fourth
    channel (opaque = 1), as map_server does;
  - ``p = 1 - shade``, or ``p = shade`` when ``negate`` is set;
  - ``trinary`` (the default): occupied (100) if ``p > occupied_thresh``,
    free (0) if ``p < free_thresh``, otherwise unknown (-1);
  - ``scale``: unknown if the pixel is not fully opaque; else 100 / 0 as in
    trinary, and in between ``rint(100 * (p - free) / (occupied - free))``;
  - ``raw``: ``round(255 * shade)`` when it is in ``[0, 100]``, otherwise
    unknown; ``negate`` and the thresholds do not apply;
  - image row 0 is the *top* of the map (largest y);
  - ``origin: [x, y, yaw]`` is the pose of the lower-left *corner* of the
    lower-left pixel (ROS's ``OccupancyGrid`` origin: cell centres lie at
    ``origin + (i + 0.5) * resolution``), so our cell-centre origin is
    ``(x, y) + resolution / 2``.

  :func:`load_map_server_grid` returns those values (``-1`` / ``0..100``);
  :func:`load_map_server` keeps only the cells known free (value 0) free, and
  counts unknown and every non-zero value as occupied: a route must not lean
  on space nobody has seen. Differences from map_server, all refusals of
  input it would accept with a surprise: a rotated map (``yaw != 0``) is
  refused (no part of this stack rotates maps, and many ROS consumers ignore
  the yaw, which silently misplaces every wall); ``negate`` must be 0, 1 or a
  boolean; the thresholds must satisfy ``0 <= free < occupied <= 1``. Keys
  map_server does not read are ignored, as it ignores them.

  PGM files (``P5`` binary and ``P2`` ASCII, 8 or 16 bits) are read here,
  exactly (``value / maxval``, as ImageMagick does; Pillow would first round
  a ``maxval`` other than 255 to 8 bits); any other image (PNG, ...) through
  Pillow, which comes with matplotlib. The YAML is parsed with ruamel.yaml's
  safe loader, which rosbags (a dependency of the ROS 2 bridge) brings.
  Every malformed input raises one :class:`MapError` naming the file, the
  field and what is allowed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal, TypeAlias

import numpy as np
import numpy.typing as npt

from shared.scenario import BoxObstacle, Scenario, StaticObstacle

__all__ = [
    "MAP_MODES",
    "MapError",
    "MapMode",
    "MapServerGrid",
    "StaticMap",
    "load_map_server",
    "load_map_server_grid",
    "static_map_from_scenario",
]

BoolArray: TypeAlias = npt.NDArray[np.bool_]
FloatArray: TypeAlias = npt.NDArray[np.float64]
IntArray: TypeAlias = npt.NDArray[np.int64]

MapMode: TypeAlias = Literal["trinary", "scale", "raw"]
MAP_MODES: Final[tuple[MapMode, ...]] = ("trinary", "scale", "raw")

# ROS OccupancyGrid values.
_FREE: Final = 0
_OCCUPIED: Final = 100
_UNKNOWN: Final = -1
# A cell "covers" an obstacle only with positive area: the square is shrunk by
# this much so that an obstacle edge lying on a cell boundary does not mark
# the neighbouring cell. Far below any map's resolution, far above rounding.
_EDGE_EPS_M: Final = 1e-9
# |yaw| below this counts as no rotation (map_saver writes 0.000000).
_YAW_TOLERANCE_RAD: Final = 1e-9


# --- the map ------------------------------------------------------------------


# eq=False: the generated __eq__ would compare arrays with `==`, ambiguous for numpy.
@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StaticMap:
    """A world-aligned boolean occupancy map (see the module doc for conventions).

    The array is copied and made read-only on construction, so a map never
    changes: the ``with_*`` methods return new maps.

    Attributes:
        occupied: ``(ndarray[X, Y], bool)`` indexed ``[ix, iy]``; True where a
            route may not go.
        origin_m: world position of the centre of cell ``[0, 0]``.
        resolution_m: side of a square cell.
    """

    occupied: BoolArray
    origin_m: tuple[float, float]
    resolution_m: float

    def __post_init__(self) -> None:
        occupied = self.occupied
        if not isinstance(occupied, np.ndarray) or occupied.dtype != np.bool_:
            raise ValueError(
                f"occupied must be a numpy bool array, got {type(occupied).__name__}"
                + (f" of {occupied.dtype}" if isinstance(occupied, np.ndarray) else "")
            )
        if occupied.ndim != 2 or occupied.shape[0] < 1 or occupied.shape[1] < 1:
            raise ValueError(f"occupied must be [X, Y] with X, Y >= 1, got {occupied.shape}")
        if len(self.origin_m) != 2 or not all(math.isfinite(v) for v in self.origin_m):
            raise ValueError(f"origin_m must be two finite numbers, got {self.origin_m}")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0.0):
            raise ValueError(f"resolution_m must be finite and > 0, got {self.resolution_m}")
        frozen = np.array(occupied, dtype=np.bool_, copy=True)
        frozen.setflags(write=False)
        object.__setattr__(self, "occupied", frozen)
        object.__setattr__(self, "origin_m", (float(self.origin_m[0]), float(self.origin_m[1])))
        object.__setattr__(self, "resolution_m", float(self.resolution_m))

    @property
    def size_cells(self) -> tuple[int, int]:
        """``(X, Y)``."""
        return int(self.occupied.shape[0]), int(self.occupied.shape[1])

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """Outer edges of the map, ``(xmin, ymin, xmax, ymax)``."""
        h = 0.5 * self.resolution_m
        nx, ny = self.size_cells
        x0, y0 = self.origin_m
        return (
            x0 - h,
            y0 - h,
            x0 + (nx - 1) * self.resolution_m + h,
            y0 + (ny - 1) * self.resolution_m + h,
        )

    def cells_of(self, points_m: npt.ArrayLike) -> IntArray:
        """Cells holding world points, ``[..., 2]`` -> ``[..., 2]`` int64 (may lie outside)."""
        p = np.asarray(points_m, dtype=np.float64)
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(f"points_m must be [..., 2], got shape {p.shape}")
        origin = np.array(self.origin_m, dtype=np.float64)
        cells: IntArray = np.floor((p - origin) / self.resolution_m + 0.5).astype(np.int64)
        return cells

    def cell_of(self, point_m: tuple[float, float]) -> tuple[int, int]:
        """The cell ``(ix, iy)`` holding a world point (may lie outside the map)."""
        c = self.cells_of(np.asarray(point_m, dtype=np.float64))
        return int(c[0]), int(c[1])

    def center_m(self, ix: int, iy: int) -> tuple[float, float]:
        """World position of a cell's centre (any cell, inside the map or not)."""
        q = self.resolution_m
        return self.origin_m[0] + ix * q, self.origin_m[1] + iy * q

    def contains_cell(self, ix: int, iy: int) -> bool:
        nx, ny = self.size_cells
        return 0 <= ix < nx and 0 <= iy < ny

    def is_occupied_at(self, point_m: tuple[float, float]) -> bool:
        """Whether a world point's cell is occupied; outside the map counts as occupied."""
        ix, iy = self.cell_of(point_m)
        return not self.contains_cell(ix, iy) or bool(self.occupied[ix, iy])

    def with_occupied(self, mask_or_cells: npt.ArrayLike) -> StaticMap:
        """This map with more cells occupied (the union).

        Args:
            mask_or_cells: an ``(ndarray[X, Y], bool)`` mask of this map's
                shape, or ``(ndarray[M, 2], int)`` cells ``(ix, iy)``; cells
                outside the map are dropped (outside already counts as
                occupied).

        Returns:
            A new map, or this one when no cell changes (so a caller may
            compare maps by identity to skip work).
        """
        given = np.asarray(mask_or_cells)
        if given.dtype == np.bool_:
            if given.shape != self.occupied.shape:
                raise ValueError(f"mask shape {given.shape} != the map's {self.occupied.shape}")
            added = given & ~self.occupied
        else:
            if given.size == 0:
                return self
            if not np.issubdtype(given.dtype, np.integer) or given.ndim != 2 or given.shape[1] != 2:
                raise ValueError(
                    "mask_or_cells must be a bool mask [X, Y] or integer cells [M, 2], "
                    f"got {given.dtype} of shape {given.shape}"
                )
            nx, ny = self.size_cells
            inside = (
                (given[:, 0] >= 0) & (given[:, 0] < nx) & (given[:, 1] >= 0) & (given[:, 1] < ny)
            )
            cells = given[inside]
            added = np.zeros_like(self.occupied)
            added[cells[:, 0], cells[:, 1]] = True
            added &= ~self.occupied
        if not added.any():
            return self
        return StaticMap(
            occupied=self.occupied | added, origin_m=self.origin_m, resolution_m=self.resolution_m
        )

    def with_occupied_points(self, points_m: npt.ArrayLike) -> StaticMap:
        """This map with the cells holding world points ``[M, 2]`` occupied.

        Points outside the map are dropped; returns this map when no cell
        changes (see :meth:`with_occupied`).
        """
        p = np.asarray(points_m, dtype=np.float64)
        if p.size == 0:
            return self
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points_m must be [M, 2], got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points_m must be finite")
        return self.with_occupied(self.cells_of(p))


# --- from a scenario ----------------------------------------------------------------


def static_map_from_scenario(scenario: Scenario, *, resolution_m: float | None = None) -> StaticMap:
    """Rasterise a scenario's static obstacles over its world bounds.

    Args:
        scenario: the experiment; only ``world`` and ``static_obstacles`` are read.
        resolution_m: cell side; default the scenario's grid cell size, so
            the map's cells are the robot grid's world cells.

    Returns:
        A map whose cell centres are whole multiples of ``resolution_m`` and
        which covers ``world.bounds_m``; cells an obstacle overlaps with
        positive area, and cells reaching past the bounds, are occupied.
    """
    q = scenario.grid.cell_size_m if resolution_m is None else resolution_m
    if not (math.isfinite(q) and q > 0.0):
        raise ValueError(f"resolution_m must be finite and > 0, got {resolution_m}")
    xmin, ymin, xmax, ymax = scenario.world.bounds_m
    # Every cell with part of its area inside the bounds: centres within half a cell of them.
    i0, j0 = math.floor(xmin / q - 0.5) + 1, math.floor(ymin / q - 0.5) + 1
    i1, j1 = math.ceil(xmax / q + 0.5) - 1, math.ceil(ymax / q + 0.5) - 1
    xs = np.arange(i0, i1 + 1, dtype=np.float64) * q  # [X] cell centres
    ys = np.arange(j0, j1 + 1, dtype=np.float64) * q  # [Y]
    half = 0.5 * q - _EDGE_EPS_M
    occupied = np.zeros((xs.size, ys.size), dtype=np.bool_)
    # Cells with part of their area outside the bounds.
    occupied[(xs - half < xmin) | (xs + half > xmax), :] = True
    occupied[:, (ys - half < ymin) | (ys + half > ymax)] = True
    for obstacle in scenario.static_obstacles:
        occupied |= _obstacle_mask(obstacle, xs_m=xs, ys_m=ys, half_m=half)
    return StaticMap(occupied=occupied, origin_m=(i0 * q, j0 * q), resolution_m=q)


def _vertices(obstacle: StaticObstacle) -> FloatArray:
    raw = obstacle.vertices_m() if isinstance(obstacle, BoxObstacle) else obstacle.vertices_m
    return np.asarray(raw, dtype=np.float64)


def _obstacle_mask(
    obstacle: StaticObstacle, *, xs_m: FloatArray, ys_m: FloatArray, half_m: float
) -> BoolArray:
    """Cells ``[X, Y]`` whose (shrunk) squares meet a polygon's interior."""
    vertices = _vertices(obstacle)  # [V, 2]
    mask = np.zeros((xs_m.size, ys_m.size), dtype=np.bool_)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    # Only cells under the polygon's bounding box can meet it.
    cols = np.flatnonzero((xs_m + half_m > lo[0]) & (xs_m - half_m < hi[0]))
    rows = np.flatnonzero((ys_m + half_m > lo[1]) & (ys_m - half_m < hi[1]))
    if cols.size == 0 or rows.size == 0:
        return mask
    cx, cy = np.meshgrid(xs_m[cols], ys_m[rows], indexing="ij")
    centers = np.stack([cx.ravel(), cy.ravel()], axis=1)  # [M, 2]
    # A square meets the interior iff its centre is inside, or an edge of the
    # polygon crosses it (then interior lies on one side of that edge within it).
    hit = _points_in_polygon(centers, vertices) | _edges_meet_squares(
        centers, vertices, half_m=half_m
    )
    mask[np.ix_(cols, rows)] = hit.reshape(cols.size, rows.size)
    return mask


def _points_in_polygon(points_m: FloatArray, vertices_m: FloatArray) -> BoolArray:
    """Even-odd rule, ``[M, 2]`` points against a ``[V, 2]`` outline -> ``[M]``."""
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    px, py = points_m[:, None, 0], points_m[:, None, 1]  # [M, 1]
    straddles = (a[:, 1] > py) != (b[:, 1] > py)  # [M, V]
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (py - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    crossings = straddles & (px < x_cross)
    inside: BoolArray = (np.count_nonzero(crossings, axis=1) % 2) == 1
    return inside


def _edges_meet_squares(
    centers_m: FloatArray, vertices_m: FloatArray, *, half_m: float
) -> BoolArray:
    """Whether any edge of a closed outline meets each closed square (separating axes)."""
    a = vertices_m  # [V, 2]
    b = np.roll(vertices_m, -1, axis=0)
    c = centers_m[:, None, :]  # [M, 1, 2]
    meets_x = (np.minimum(a[:, 0], b[:, 0]) <= c[..., 0] + half_m) & (
        np.maximum(a[:, 0], b[:, 0]) >= c[..., 0] - half_m
    )  # [M, V]
    meets_y = (np.minimum(a[:, 1], b[:, 1]) <= c[..., 1] + half_m) & (
        np.maximum(a[:, 1], b[:, 1]) >= c[..., 1] - half_m
    )
    e = b - a  # [V, 2]
    normal = np.stack([-e[:, 1], e[:, 0]], axis=1)  # [V, 2]
    offset = np.sum((c - a[None, :, :]) * normal[None, :, :], axis=2)  # [M, V]
    reach = half_m * (np.abs(normal[:, 0]) + np.abs(normal[:, 1]))  # [V]
    meets: BoolArray = np.any(meets_x & meets_y & (np.abs(offset) <= reach[None, :]), axis=1)
    return meets


# --- ROS map_server ---------------------------------------------------------------


class MapError(ValueError):
    """A map file that cannot be used; one line per problem, each
    ``"<file>: <field> = <value>: <what is allowed>"``.

    Attributes:
        problems: the lines of the message.
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems: tuple[str, ...] = tuple(problems)
        super().__init__("\n".join(self.problems))


# eq=False: the generated __eq__ would compare arrays with `==`, ambiguous for numpy.
@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class MapServerGrid:
    """A map_server map as ROS would publish it, re-indexed the project's way.

    Attributes:
        values: ``(ndarray[X, Y], int8)`` ROS ``OccupancyGrid`` values indexed
            ``[ix, iy]``: ``-1`` unknown, ``0`` free, ``100`` occupied, and in
            ``scale`` / ``raw`` modes anything in ``0..100``.
        origin_m: world position of the centre of cell ``[0, 0]`` (the
            lower-left pixel), in the map's frame.
        resolution_m: side of a cell.
        mode: how the image was read.
        source: the YAML file.
    """

    values: npt.NDArray[np.int8]
    origin_m: tuple[float, float]
    resolution_m: float
    mode: MapMode
    source: str

    def __post_init__(self) -> None:
        v = self.values
        if not isinstance(v, np.ndarray) or v.dtype != np.int8 or v.ndim != 2 or v.size == 0:
            raise ValueError("values must be a non-empty [X, Y] int8 array")
        if not np.all((v == _UNKNOWN) | ((v >= _FREE) & (v <= _OCCUPIED))):
            raise ValueError("values must be -1 (unknown) or in [0, 100]")
        if not (math.isfinite(self.resolution_m) and self.resolution_m > 0.0):
            raise ValueError(f"resolution_m must be finite and > 0, got {self.resolution_m}")
        if self.mode not in MAP_MODES:
            raise ValueError(f"mode must be one of {MAP_MODES}, got {self.mode!r}")
        frozen = v.copy()
        frozen.setflags(write=False)
        object.__setattr__(self, "values", frozen)

    def to_static_map(self) -> StaticMap:
        """Free where the value is 0 (known free); unknown and every other value occupied."""
        return StaticMap(
            occupied=self.values != _FREE, origin_m=self.origin_m, resolution_m=self.resolution_m
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class _MapYaml:
    image_given: str
    image: Path
    resolution_m: float
    corner_m: tuple[float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: MapMode


def load_map_server(yaml_path: str | Path) -> StaticMap:
    """Read a map_server map for routing: only cells known free are free.

    Raises:
        MapError: naming the file, the field and what is allowed.
    """
    return load_map_server_grid(yaml_path).to_static_map()


def load_map_server_grid(yaml_path: str | Path) -> MapServerGrid:
    """Read a map_server map (YAML and image) into ROS ``OccupancyGrid`` values.

    Raises:
        MapError: naming the file, the field and what is allowed.
    """
    path = Path(yaml_path)
    meta = _read_map_yaml(path)
    shade, alpha = _read_image(meta, source=str(path))  # [H, W] each, top row first
    values = _occupancy_values(shade, alpha, meta)  # [H, W]
    # Image row 0 is the top (largest y): flip rows, then put x first.
    grid = np.ascontiguousarray(np.flipud(values).T)  # [X, Y]
    half = 0.5 * meta.resolution_m
    return MapServerGrid(
        values=grid,
        origin_m=(meta.corner_m[0] + half, meta.corner_m[1] + half),
        resolution_m=meta.resolution_m,
        mode=meta.mode,
        source=str(path),
    )


def _occupancy_values(
    shade: FloatArray, alpha: FloatArray | None, meta: _MapYaml
) -> npt.NDArray[np.int8]:
    """map_server's per-pixel rule (module doc); ``shade`` and ``alpha`` in ``[0, 1]``."""
    if meta.mode == "raw":
        level = np.floor(shade * 255.0 + 0.5)  # std::round on non-negative values
        raw = np.where(level <= _OCCUPIED, level, _UNKNOWN)
        return raw.astype(np.int8)
    if meta.mode == "trinary" and alpha is not None:
        # map_server averages the alpha in as a fourth channel in trinary mode.
        shade = (3.0 * shade + alpha) / 4.0
    occ = shade if meta.negate else 1.0 - shade
    occupied = meta.occupied_thresh < occ
    free = occ < meta.free_thresh
    if meta.mode == "trinary":
        between = np.full(occ.shape, _UNKNOWN, dtype=np.float64)
    else:
        span = meta.occupied_thresh - meta.free_thresh
        between = np.rint((occ - meta.free_thresh) / span * 100.0)
    values = np.where(occupied, _OCCUPIED, np.where(free, _FREE, between))
    if meta.mode == "scale" and alpha is not None:
        values = np.where(alpha < 1.0, _UNKNOWN, values)
    return values.astype(np.int8)


# --- the YAML file ------------------------------------------------------------------


def _read_map_yaml(path: Path) -> _MapYaml:
    from ruamel.yaml import YAML  # noqa: PLC0415  # only map loading needs it
    from ruamel.yaml.error import YAMLError  # noqa: PLC0415

    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MapError([f"{source}: cannot read the map's YAML file: {exc}"]) from exc
    try:
        doc: object = YAML(typ="safe", pure=True).load(text)
    except YAMLError as exc:
        raise MapError([f"{source}: not valid YAML: {_yaml_problem(exc)}"]) from exc
    if not isinstance(doc, Mapping):
        raise MapError(
            [
                f"{source}: must be a YAML mapping with image, resolution, origin, negate, "
                f"occupied_thresh and free_thresh keys, got {_type_name(doc)}"
            ]
        )
    problems: list[str] = []

    def bad(field: str, allowed: str, value: object = _MISSING) -> None:
        if value is _MISSING:
            problems.append(f"{source}: {field}: missing; must be {allowed}")
        else:
            problems.append(f"{source}: {field} = {_show(value)}: must be {allowed}")

    def number(key: str, allowed: str) -> float | None:
        if key not in doc:
            bad(key, allowed)
            return None
        value = doc[key]
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            bad(key, allowed, value)
            return None
        return float(value)

    image: Path | None = None
    image_allowed = "a non-empty path to the image, absolute or relative to the YAML file"
    if "image" not in doc:
        bad("image", image_allowed)
    elif not isinstance(doc["image"], str) or not doc["image"].strip():
        bad("image", image_allowed, doc["image"])
    else:
        given = Path(doc["image"])
        image = given if given.is_absolute() else path.parent / given

    resolution = number("resolution", "a number > 0 (metres per pixel)")
    if resolution is not None and resolution <= 0.0:
        bad("resolution", "a number > 0 (metres per pixel)", doc["resolution"])
        resolution = None

    corner: tuple[float, float] | None = None
    origin_allowed = "[x, y, yaw]: three numbers, the pose of the lower-left pixel's corner"
    if "origin" not in doc:
        bad("origin", origin_allowed)
    else:
        origin = doc["origin"]
        if (
            not isinstance(origin, Sequence)
            or isinstance(origin, str)
            or len(origin) != 3
            or not all(
                not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
                for v in origin
            )
        ):
            bad("origin", origin_allowed, origin)
        elif abs(origin[2]) > _YAW_TOLERANCE_RAD:
            problems.append(
                f"{source}: origin[2] (yaw) = {_show(origin[2])}: must be 0; rotated maps are "
                "not supported (rotate the image instead)"
            )
        else:
            corner = (float(origin[0]), float(origin[1]))

    negate: bool | None = None
    negate_allowed = "0, 1, true or false"
    if "negate" not in doc:
        bad("negate", negate_allowed)
    elif doc["negate"] in (0, 1) and isinstance(doc["negate"], int):  # bool is an int too
        negate = bool(doc["negate"])
    else:
        bad("negate", negate_allowed, doc["negate"])

    thresh_allowed = "a number in [0, 1]"
    occupied_thresh = number("occupied_thresh", thresh_allowed)
    free_thresh = number("free_thresh", thresh_allowed)
    for key, value in (("occupied_thresh", occupied_thresh), ("free_thresh", free_thresh)):
        if value is not None and not 0.0 <= value <= 1.0:
            bad(key, thresh_allowed, doc[key])
    if (
        occupied_thresh is not None
        and free_thresh is not None
        and 0.0 <= free_thresh <= 1.0
        and 0.0 <= occupied_thresh <= 1.0
        and not free_thresh < occupied_thresh
    ):
        problems.append(
            f"{source}: free_thresh = {_show(doc['free_thresh'])}: must be < occupied_thresh "
            f"= {_show(doc['occupied_thresh'])}"
        )
        free_thresh = None

    mode: MapMode | None = "trinary"
    if "mode" in doc:
        given_mode = doc["mode"]
        mode = next((m for m in MAP_MODES if m == given_mode), None)
        if mode is None:
            bad("mode", "one of " + ", ".join(f'"{m}"' for m in MAP_MODES), given_mode)

    if problems:
        raise MapError(problems)
    if (
        image is None
        or resolution is None
        or corner is None
        or negate is None
        or occupied_thresh is None
        or free_thresh is None
        or mode is None
    ):
        raise AssertionError("a field failed without reporting a problem")
    return _MapYaml(
        image_given=str(doc["image"]),
        image=image,
        resolution_m=resolution,
        corner_m=corner,
        negate=negate,
        occupied_thresh=occupied_thresh,
        free_thresh=free_thresh,
        mode=mode,
    )


def _yaml_problem(exc: Exception) -> str:
    """A parser error as one line: where and what, without the echo of the input."""
    from ruamel.yaml.error import MarkedYAMLError  # noqa: PLC0415

    if isinstance(exc, MarkedYAMLError) and exc.problem:
        mark = exc.problem_mark
        where = "" if mark is None else f"line {mark.line + 1}, column {mark.column + 1}: "
        return where + " ".join(str(exc.problem).split())
    return " ".join(str(exc).split())


class _Missing:
    pass


_MISSING: Final = _Missing()


def _show(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}: {_show(v)}" for k, v in value.items()) + "}"
    if isinstance(value, Sequence):
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if value is None:
        return "null"
    return repr(value)


def _type_name(value: object) -> str:
    if value is None:
        return "an empty document"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, Sequence):
        return "a list"
    return f"a {type(value).__name__}"


# --- the image ----------------------------------------------------------------------

_PGM_MAGIC: Final = (b"P2", b"P5")
_PGM_TOKEN = re.compile(rb"\s*(?:#[^\n]*\n\s*)*(\S+)")


def _read_image(meta: _MapYaml, *, source: str) -> tuple[FloatArray, FloatArray | None]:
    """Shade and alpha of every pixel, each ``[H, W]`` in ``[0, 1]`` (alpha None if absent)."""
    field = f"{source}: image = {_show(meta.image_given)}"
    try:
        data = meta.image.read_bytes()
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise MapError([f"{field}: cannot read the image file {meta.image}: {reason}"]) from exc
    try:
        if data[:2] in _PGM_MAGIC:
            return _decode_pgm(data), None
        return _decode_with_pillow(data)
    except ValueError as exc:
        raise MapError([f"{field}: not a usable image ({meta.image}): {exc}"]) from exc


def _decode_pgm(data: bytes) -> FloatArray:
    """A netpbm greymap (``P2`` or ``P5``, maxval up to 65535) as ``value / maxval``."""
    header: list[int] = []
    pos = 2
    for name in ("width", "height", "maxval"):
        match = _PGM_TOKEN.match(data, pos)
        if match is None or not match.group(1).isdigit():
            raise ValueError(f"PGM header: {name} must be a positive integer")
        header.append(int(match.group(1)))
        pos = match.end()
    width, height, maxval = header
    if width < 1 or height < 1 or not 1 <= maxval <= 65535:
        raise ValueError(
            f"PGM header: width {width}, height {height}, maxval {maxval}: need width, "
            "height >= 1 and maxval in [1, 65535]"
        )
    count = width * height
    if data[:2] == b"P5":
        pos += 1  # exactly one whitespace byte separates the header from the raster
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        raster = data[pos : pos + count * dtype.itemsize]
        if len(raster) < count * dtype.itemsize:
            raise ValueError(
                f"PGM raster: {len(raster)} bytes for {width} x {height} pixels of "
                f"{dtype.itemsize} byte(s): truncated"
            )
        values = np.frombuffer(raster, dtype=dtype).astype(np.int64)
    else:
        tokens = data[pos:].split()
        if len(tokens) < count or not all(t.isdigit() for t in tokens[:count]):
            raise ValueError(f"PGM raster: need {count} non-negative integers")
        values = np.array([int(t) for t in tokens[:count]], dtype=np.int64)
    if values.max() > maxval:
        raise ValueError(f"PGM raster: a value {int(values.max())} > maxval {maxval}")
    shade: FloatArray = values.reshape(height, width).astype(np.float64) / maxval
    return shade


def _decode_with_pillow(data: bytes) -> tuple[FloatArray, FloatArray | None]:
    import io  # noqa: PLC0415

    from PIL import Image, UnidentifiedImageError  # noqa: PLC0415  # only map loading needs it

    try:
        with Image.open(io.BytesIO(data)) as opened:
            opened.load()
            img = opened.copy()
    except UnidentifiedImageError as exc:
        raise ValueError("not a PGM, nor an image format Pillow reads (PNG, BMP, ...)") from exc
    except (OSError, Image.DecompressionBombError) as exc:
        raise ValueError(str(exc)) from exc
    if "transparency" in img.info and img.mode in ("L", "RGB", "P"):
        img = img.convert("LA" if img.mode == "L" else "RGBA")
    if img.mode == "PA":
        img = img.convert("RGBA")
    elif img.mode in ("P", "1"):
        img = img.convert("RGB" if img.mode == "P" else "L")
    pixels = np.asarray(img)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        if pixels.min() < 0 or pixels.max() > 65535:
            raise ValueError(f"16-bit image with values outside [0, 65535] (mode {img.mode})")
        return pixels.astype(np.float64) / 65535.0, None
    scaled = pixels.astype(np.float64) / 255.0
    if img.mode == "L":
        return scaled, None
    if img.mode == "LA":
        return scaled[..., 0], scaled[..., 1]
    if img.mode == "RGB":
        return scaled.mean(axis=2), None
    if img.mode == "RGBA":
        return scaled[..., :3].mean(axis=2), scaled[..., 3]
    raise ValueError(
        f"image mode {img.mode} is not supported: use greyscale, RGB or a palette, "
        "with or without alpha"
    )
