"""Reading a ROS map_server map (a YAML file and an image) into a
:class:`~shared.static_map.StaticMap`.

The semantics are those of ROS 2's ``nav2_map_server`` (``map_io.cpp``),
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

Separate from :mod:`shared.static_map`, which defines the map and rasterises a
scenario's obstacles: this module is a file format's parser and its refusals.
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

from shared.static_map import StaticMap
from shared.toml_check import UNSET

__all__ = [
    "MAP_MODES",
    "MapError",
    "MapMode",
    "MapServerGrid",
    "load_map_server",
    "load_map_server_grid",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]

MapMode: TypeAlias = Literal["trinary", "scale", "raw"]
MAP_MODES: Final[tuple[MapMode, ...]] = ("trinary", "scale", "raw")

# ROS OccupancyGrid values.
_FREE: Final = 0
_OCCUPIED: Final = 100
_UNKNOWN: Final = -1
# |yaw| below this counts as no rotation (map_saver writes 0.000000).
_YAW_TOLERANCE_RAD: Final = 1e-9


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

    def bad(field: str, allowed: str, value: object = UNSET) -> None:
        if value is UNSET:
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


def _show(value: object) -> str:
    """A YAML value as the file has it (``null``, ``{k: v}``): the TOML formatting of
    :func:`shared.toml_check.format_value` would show a map file what it does not hold."""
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
