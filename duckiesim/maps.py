"""ROS occupancy-grid maps: the grid type, map_server yaml + image I/O, and grid geometry.

Conventions (those of nav_msgs/OccupancyGrid and nav2_map_server):
- ``occupancy[row, col]`` is int8: -1 unknown, 0 free, 100 occupied (1..99 in ``scale``/``raw``
  maps). Row 0 is the LOWEST y: the image's top row (max y) is the grid's last row.
- ``origin`` (x, y, yaw) is the pose in ``map`` of the lower-left corner of cell (0, 0); the
  "grid frame" is the frame at that pose, where cell (row, col) spans
  x in [col, col + 1) * resolution and y in [row, row + 1) * resolution.
- ``convention`` says how the occupied cells relate to the obstacles the grid depicts, which
  decides where ``grid_to_points`` puts the surfaces (see ``CONVENTIONS``). Map files have no
  such key: a loaded grid is "overlap", as a laser-built map is.
- Loading follows nav2_map_server's ``map_io.cpp`` exactly. ROS 1 map_server differs in
  scale mode (99 * ratio truncated, or 1 + 98 * ratio, by version, vs nav2's rint(100 * ratio))
  and raw mode (it applies ``negate`` and stores any value), and agrees on everything else.

Error messages are one line that names the file, as ``MapError``.
"""

from __future__ import annotations

import io
import json
import math
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from duckiesim import limits, se2, yamlio
from duckiesim.errors import MapError
from duckiesim.outputs import atomic_write_bytes

UNKNOWN, FREE, OCCUPIED = -1, 0, 100
MODES = ("trinary", "scale", "raw")
# Thresholds of new maps: ROS 1 map_saver's. nav2's map_saver writes free_thresh 0.25, under
# which its own unknown grey 205 (p = 50/255 = 0.19608) reloads as FREE (slam_toolbox#587);
# with 0.196 it stays unknown. For other thresholds save_map picks grey levels that survive.
DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_FREE_THRESH = 0.196
# map_saver's trinary pixels (negate: 0): occupied black, free near-white, unknown grey.
_SAVER_PIXEL = {OCCUPIED: 0, FREE: 254, UNKNOWN: 205}
_REQUIRED_KEYS = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")
# How a grid's occupied cells relate to the obstacles it depicts:
# - "overlap": a cell is occupied if it overlaps an obstacle (laser mapping, rasterize_polygons'
#   default): the true surface lies up to half a cell inside the occupied cells;
# - "centre": a cell is occupied if its centre is inside an obstacle;
# - "cells": the obstacles are the occupied cells themselves (the grid a world was built from,
#   for that world: world_from_map): the cell faces are the surfaces.
CONVENTIONS = ("overlap", "centre", "cells")


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A 2D occupancy grid plus the map_server metadata needed to write it back faithfully."""

    occupancy: np.ndarray
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    negate: bool = False
    occupied_thresh: float = DEFAULT_OCCUPIED_THRESH
    free_thresh: float = DEFAULT_FREE_THRESH
    mode: str = "trinary"
    convention: str = "overlap"  # one of CONVENTIONS; not stored in map files

    def __post_init__(self):
        occupancy = np.array(self.occupancy, dtype=np.int8, copy=True)
        if occupancy.ndim != 2 or occupancy.size == 0:
            raise ValueError(f"occupancy must be a non-empty 2D array, got shape {occupancy.shape}")
        occupancy.flags.writeable = False  # the grid is a value: no one edits it in place
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be > 0, got {self.resolution}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 3 or not all(math.isfinite(v) for v in origin):
            raise ValueError(f"origin must be three finite numbers, got {self.origin}")
        if not 0.0 <= self.free_thresh < self.occupied_thresh <= 1.0:
            raise ValueError(
                f"need 0 <= free_thresh < occupied_thresh <= 1, got {self.free_thresh}, "
                f"{self.occupied_thresh}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"convention must be one of {CONVENTIONS}, got {self.convention!r}")
        object.__setattr__(self, "occupancy", occupancy)
        object.__setattr__(self, "resolution", float(self.resolution))
        yaw = origin[2] if -math.pi <= origin[2] < math.pi else se2.wrap_angle(origin[2])
        object.__setattr__(self, "origin", (origin[0], origin[1], yaw))  # (wrap is not idempotent)
        object.__setattr__(self, "negate", bool(self.negate))
        object.__setattr__(self, "occupied_thresh", float(self.occupied_thresh))
        object.__setattr__(self, "free_thresh", float(self.free_thresh))

    def __eq__(self, other):
        if not isinstance(other, OccupancyGrid):
            return NotImplemented
        return (np.array_equal(self.occupancy, other.occupancy)
                and (self.resolution, self.origin, self.negate, self.occupied_thresh,
                     self.free_thresh, self.mode, self.convention)
                == (other.resolution, other.origin, other.negate, other.occupied_thresh,
                    other.free_thresh, other.mode, other.convention))

    __hash__ = None

    @property
    def height(self) -> int:
        return self.occupancy.shape[0]

    @property
    def width(self) -> int:
        return self.occupancy.shape[1]

    @property
    def width_m(self) -> float:
        return self.width * self.resolution

    @property
    def height_m(self) -> float:
        return self.height * self.resolution

    @cached_property
    def occupied(self) -> np.ndarray:
        """Cells map_saver would write as occupied: value >= occupied_thresh * 100."""
        mask = self.occupancy >= int(np.rint(self.occupied_thresh * 100.0))
        mask.flags.writeable = False
        return mask

    @cached_property
    def free(self) -> np.ndarray:
        """Cells map_saver would write as free: 0 <= value <= free_thresh * 100."""
        mask = (self.occupancy >= 0) & (self.occupancy <= int(np.rint(self.free_thresh * 100.0)))
        mask.flags.writeable = False
        return mask

    @cached_property
    def unknown(self) -> np.ndarray:
        """Neither occupied nor free (-1, and scale values between the thresholds)."""
        mask = ~(self.occupied | self.free)
        mask.flags.writeable = False
        return mask

    def world_to_cell(self, points_map) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the cells holding (N, 2) map points; may lie outside the grid."""
        points_map = np.reshape(points_map, (-1, 2))
        grid_points = se2.transform_points(se2.inverse(self.origin), points_map)
        cells = np.floor(grid_points / self.resolution).astype(np.int64)
        return cells[:, 1], cells[:, 0]

    def cell_to_world(self, rows, cols) -> np.ndarray:
        """(N, 2) map coordinates of cell centres."""
        grid_points = (np.column_stack([np.ravel(cols), np.ravel(rows)]) + 0.5) * self.resolution
        return se2.transform_points(self.origin, grid_points)

    def in_bounds(self, rows, cols) -> np.ndarray:
        rows, cols = np.asarray(rows), np.asarray(cols)
        return (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)


def require_occupied(grid: OccupancyGrid, source) -> OccupancyGrid:
    """Return the grid, or raise MapError if it has no occupied cell (nothing to localize on)."""
    if not grid.occupied.any():
        raise MapError(f"{source}: map has no occupied cell")
    return grid


_require_occupied = require_occupied  # load_map's keyword of the same name shadows it


# --- loading ---------------------------------------------------------------------------------


def load_map(yaml_path, *, require_occupied: bool = False) -> OccupancyGrid:
    """Read a map_server yaml and its image (PGM P5/P2, or anything Pillow reads)."""
    yaml_path = Path(yaml_path)
    meta = _read_yaml(yaml_path)
    missing = [key for key in _REQUIRED_KEYS if key not in meta]
    if missing:
        raise MapError(f"{yaml_path}: missing key '{missing[0]}'")

    image_name = meta["image"]
    if not isinstance(image_name, str) or not image_name.strip():
        raise MapError(f"{yaml_path}: 'image' must be a non-empty file name")
    image_path = Path(image_name)
    if not image_path.is_absolute():
        image_path = yaml_path.parent / image_path
    resolution = _number(meta["resolution"], yaml_path, "resolution")
    if not resolution > 0:
        raise MapError(f"{yaml_path}: 'resolution' must be > 0, got {meta['resolution']!r}")
    origin = meta["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise MapError(f"{yaml_path}: 'origin' must be three numbers [x, y, yaw], got {origin!r}")
    origin = tuple(_number(v, yaml_path, "origin") for v in origin)
    if not resolution >= 1e-4:
        raise MapError(f"{yaml_path}: 'resolution' {resolution:g} m is below 0.1 mm")
    if max(abs(origin[0]), abs(origin[1])) > limits.MAX_COORDINATE_M:
        raise MapError(f"{yaml_path}: 'origin' must lie within {limits.MAX_COORDINATE_M:g} m of the map frame's "
                       f"origin, not at {origin[0]:g}, {origin[1]:g}")
    occupied_thresh = _number(meta["occupied_thresh"], yaml_path, "occupied_thresh")
    free_thresh = _number(meta["free_thresh"], yaml_path, "free_thresh")
    if not 0.0 <= free_thresh < occupied_thresh <= 1.0:
        raise MapError(
            f"{yaml_path}: thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1, got "
            f"free_thresh {free_thresh}, occupied_thresh {occupied_thresh}")
    negate = meta["negate"]  # yaml-cpp reads it as an int, else as a bool
    if not isinstance(negate, (bool, int)):
        raise MapError(f"{yaml_path}: 'negate' must be 0, 1 or a boolean, got {negate!r}")
    negate = bool(negate)
    mode = meta.get("mode", "trinary")
    if mode not in MODES:
        raise MapError(f"{yaml_path}: unknown mode {mode!r} (expected trinary, scale or raw)")

    if image_path.exists() and not image_path.is_file():
        raise MapError(f"{yaml_path}: image {image_path} is not a regular file")
    if not image_path.is_file():
        raise MapError(f"{yaml_path}: image file {image_path} not found")
    if image_path.stat().st_size > 4 * limits.MAX_GRID_CELLS + 2**20:
        raise MapError(f"{image_path}: image file larger than {(4 * limits.MAX_GRID_CELLS) // 2**20} MB")
    shade, alpha = _read_image(image_path)
    span = max(shade.shape) * resolution
    if max(abs(origin[0]), abs(origin[1])) + span * math.sqrt(2.0) > limits.MAX_COORDINATE_M:
        raise MapError(f"{yaml_path}: {shade.shape[1]} x {shade.shape[0]} cells of {resolution:g} m reach beyond "
                       f"{limits.MAX_COORDINATE_M:g} m of the map frame's origin")
    occupancy = _decode(shade, alpha, mode, negate, occupied_thresh, free_thresh)
    grid = OccupancyGrid(
        occupancy=np.flipud(occupancy), resolution=resolution, origin=origin, negate=negate,
        occupied_thresh=occupied_thresh, free_thresh=free_thresh, mode=mode)
    if require_occupied:
        _require_occupied(grid, yaml_path)
    return grid


def _read_yaml(path: Path) -> dict:
    meta = yamlio.load(path, MapError, "map yaml")
    if not isinstance(meta, dict):
        raise MapError(f"{path}: map yaml must be a mapping of keys to values")
    return meta


def _number(value, path: Path, key: str) -> float:
    # yaml-cpp's as<double>() accepts any scalar that parses as a number ("1e-3", "0.05" quoted),
    # so strings that parse are accepted too; booleans are not numbers.
    if isinstance(value, bool):
        raise MapError(f"{path}: '{key}' must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise MapError(f"{path}: '{key}' must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise MapError(f"{path}: '{key}' must be finite, got {value!r}")
    return number


def _one_line(error) -> str:
    return " ".join(str(error).split())


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(mean RGB shade in [0, 1], alpha in [0, 1] or None), both in image order (row 0 = top)."""
    try:
        data = path.read_bytes()
    except OSError as error:
        raise MapError(f"{path}: cannot read image ({_one_line(error)})") from None
    if data[:2] in (b"P5", b"P2"):
        return _parse_pgm(data, path), None
    return _read_with_pillow(data, path)


_PGM_TOKEN = re.compile(rb"(?:\s|#[^\n\r]*)*(\S+?)(?=\s|#|$)", re.S)


def _parse_pgm(data: bytes, path: Path) -> np.ndarray:
    """Netpbm greyscale, binary (P5) or ASCII (P2), any maxval; returns value / maxval."""
    magic, position = data[:2], 2
    header = []
    for _ in range(3):  # width, height, maxval, each after whitespace and # comments
        match = _PGM_TOKEN.match(data, position)
        if match is None or not match.group(1).isdigit():
            raise MapError(f"{path}: bad PGM header (expected width, height and maxval)")
        header.append(int(match.group(1)))
        position = match.end()
    width, height, maxval = header
    if width == 0 or height == 0:
        raise MapError(f"{path}: PGM image is empty ({width} x {height})")
    _check_pixels(width, height, path)
    if not 0 < maxval < 65536:
        raise MapError(f"{path}: PGM maxval must be 1..65535, got {maxval}")
    count = width * height
    if magic == b"P5":
        if position >= len(data) or not data[position:position + 1].isspace():
            raise MapError(f"{path}: truncated PGM (no pixel data after the header)")
        position += 1  # exactly one whitespace byte separates the header from the raster
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        needed = count * dtype.itemsize
        if len(data) - position < needed:
            raise MapError(f"{path}: truncated PGM (expected {needed} bytes of pixels, found "
                           f"{len(data) - position})")
        values = np.frombuffer(data, dtype=dtype, count=count, offset=position)
    else:
        body = re.sub(rb"#[^\n\r]*", b" ", data[position:]).split()
        if len(body) < count:
            raise MapError(f"{path}: truncated PGM (expected {count} pixel values, found "
                           f"{len(body)})")
        try:
            values = np.array(body[:count]).astype(np.int64)
        except ValueError:
            raise MapError(f"{path}: PGM pixel data is not all integers") from None
        if values.min(initial=0) < 0:
            raise MapError(f"{path}: PGM pixel data is not all integers >= 0")
    if values.max(initial=0) > maxval:
        raise MapError(f"{path}: PGM pixel value above maxval {maxval}")
    return values.reshape(height, width).astype(np.float64) / maxval


def _check_pixels(width: int, height: int, path: Path) -> None:
    """Refuse an image above the cell budget before decoding it."""
    if width * height > limits.MAX_GRID_CELLS:
        raise MapError(f"{path}: {width} x {height} pixels, more than the {limits.MAX_GRID_CELLS:,} cells a map may "
                       f"have (crop it, or save it at a coarser resolution)")


def _read_with_pillow(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow ships with the package
        raise MapError(f"{path}: reading non-PGM images needs Pillow") from None
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                _check_pixels(*image.size, path)
                image.load()
                return _pillow_channels(image)
    except MapError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise MapError(f"{path}: more pixels than the {limits.MAX_GRID_CELLS:,} cells a map may have (crop it, or "
                       f"save it at a coarser resolution)") from None
    except Exception as error:  # Pillow raises many types for bad or truncated files
        raise MapError(f"{path}: not a readable image ({_one_line(error) or type(error).__name__})"
                       ) from None


def _pillow_channels(image) -> tuple[np.ndarray, np.ndarray | None]:
    # GraphicsMagick (nav2) sees every image as RGB(+alpha) quanta: grey is R = G = B.
    mode = image.mode
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.asarray(image, dtype=np.float64) / 65535.0, None
    if mode == "F":
        return np.clip(np.asarray(image, dtype=np.float64), 0.0, 1.0), None
    if mode == "1":
        image = image.convert("L")
    elif mode == "P":
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
    elif mode not in ("L", "LA", "RGB", "RGBA"):
        image = image.convert("RGBA" if "A" in mode or "transparency" in image.info else "RGB")
    pixels = np.asarray(image, dtype=np.float64) / 255.0
    if image.mode == "L":
        return pixels, None
    if image.mode == "LA":
        return pixels[..., 0], pixels[..., 1]
    if image.mode == "RGB":
        return pixels.mean(axis=-1), None
    return pixels[..., :3].mean(axis=-1), pixels[..., 3]


def _decode(shade_rgb, alpha, mode, negate, occupied_thresh, free_thresh) -> np.ndarray:
    """nav2 map_io: pixel shades (image order) -> occupancy values."""
    if mode == "raw":
        # nav2 ignores negate here; std::round rounds halves away from zero.
        value = np.floor(shade_rgb * 255.0 + 0.5)
        return np.where((value >= 0) & (value <= 100), value, UNKNOWN).astype(np.int8)
    shade = shade_rgb
    if mode == "trinary" and alpha is not None:
        # nav2 averages alpha in with R, G, B "to preserve existing behavior".
        shade = (3.0 * shade_rgb + alpha) / 4.0
    occ = shade if negate else 1.0 - shade
    if mode == "trinary":
        between = np.full(occ.shape, UNKNOWN, dtype=np.float64)
    else:
        between = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
    value = np.where(occupied_thresh < occ, OCCUPIED, np.where(occ < free_thresh, FREE, between))
    if mode == "scale" and alpha is not None:
        value = np.where(alpha < 1.0, UNKNOWN, value)
    return value.astype(np.int8)


# --- saving ----------------------------------------------------------------------------------


def save_map(grid: OccupancyGrid, prefix) -> Path:
    """Write PREFIX.pgm (PREFIX.png for scale mode) and PREFIX.yaml; return the yaml path.

    Pixels follow map_saver (trinary: occupied 0, free 254, unknown 205; raw: the value, unknown
    255), chosen so that ``load_map`` returns an identical grid with the grid's own thresholds,
    negate and mode. Scale maps need transparency for unknown cells, hence PNG (grey + alpha),
    as nav2's map_saver also defaults to. Each file is written to a temporary file in the same
    folder and renamed into place, image first, so an interrupted save never leaves a partial
    file or a yaml that names a missing image.
    """
    prefix = Path(prefix)
    try:
        prefix.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise MapError(f"{prefix}: cannot create the map's folder ({_one_line(error)})") from None
    pixels, alpha = _encode(grid, prefix)
    image = np.flipud(pixels)  # image row 0 is the top of the map
    if grid.mode == "scale":
        from PIL import Image

        image_path = prefix.with_name(prefix.name + ".png")
        buffer = io.BytesIO()
        Image.fromarray(np.dstack([image, np.flipud(alpha)]), mode="LA").save(buffer, "PNG")
        image_bytes = buffer.getvalue()
    else:
        image_path = prefix.with_name(prefix.name + ".pgm")
        header = (f"P5\n# CREATOR: duckiesim {grid.resolution!r} m/pix\n"
                  f"{grid.width} {grid.height}\n255\n").encode()
        image_bytes = header + np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    yaml_path = prefix.with_name(prefix.name + ".yaml")
    x, y, yaw = grid.origin
    name = image_path.name
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*", name):
        name = json.dumps(name)  # a JSON string is a valid YAML double-quoted scalar
    yaml_text = (
        f"image: {name}\n"
        f"mode: {grid.mode}\n"
        f"resolution: {_yaml_float(grid.resolution)}\n"
        f"origin: [{_yaml_float(x)}, {_yaml_float(y)}, {_yaml_float(yaw)}]\n"
        f"negate: {int(grid.negate)}\n"
        f"occupied_thresh: {_yaml_float(grid.occupied_thresh)}\n"
        f"free_thresh: {_yaml_float(grid.free_thresh)}\n")
    try:
        atomic_write_bytes(image_path, image_bytes)
        atomic_write_bytes(yaml_path, yaml_text.encode())
    except OSError as error:
        raise MapError(f"{prefix}: cannot write map ({_one_line(error)})") from None
    return yaml_path


def _encode(grid: OccupancyGrid, prefix: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Grey pixels (grid order) and, for scale mode, alpha, that decode back to the grid."""
    values = grid.occupancy.astype(np.int16)
    if grid.mode == "raw":
        return np.where((values >= 0) & (values <= 100), values, 255).astype(np.uint8), None
    levels = np.arange(256, dtype=np.float64)
    decoded = _decode(levels / 255.0, None, grid.mode, grid.negate, grid.occupied_thresh,
                      grid.free_thresh).astype(np.int16)
    if grid.mode == "trinary":
        # map_saver's classification of in-between values, then its three pixel shades.
        target = np.full(values.shape, UNKNOWN, dtype=np.int16)
        target[grid.free] = FREE
        target[grid.occupied] = OCCUPIED
        lut = np.zeros(102, dtype=np.uint8)  # index value + 1, for -1..100
        for value, preferred in _SAVER_PIXEL.items():
            level = _level_for(value, preferred, decoded, grid.negate)
            if level is None and np.any(target == value):
                raise MapError(
                    f"{prefix}: thresholds free {grid.free_thresh} / occupied "
                    f"{grid.occupied_thresh} leave no grey level that reads back as {value}")
            lut[value + 1] = level or 0
        return lut[target + 1], None
    # Scale: unknown is transparency; each value gets a level that decodes back to it (nav2's own
    # saver writes (100 - v) % grey, which its loader reads back as a different value).
    known = (values >= 0) & (values <= 100)
    lut = np.zeros(101, dtype=np.uint8)
    for value in range(101):
        preferred = round(255 * (100 - value) / 100)
        level = _level_for(value, preferred, decoded, grid.negate)
        if level is None:  # thresholds too close to give every value a level: nearest value
            preferred = 255 - preferred if grid.negate else preferred
            level = int(np.argmin(np.abs(decoded - value) * 1000 + np.abs(levels - preferred)))
        lut[value] = level
    pixels = np.where(known, lut[np.clip(values, 0, 100)], 128).astype(np.uint8)
    return pixels, np.where(known, 255, 0).astype(np.uint8)


def _level_for(value, preferred, decoded, negate):
    """The grey level decoding to value that is closest to the (un-negated) preferred level."""
    if negate:
        preferred = 255 - preferred
    candidates = np.flatnonzero(decoded == value)
    if candidates.size == 0:
        return None
    return int(candidates[np.argmin(np.abs(candidates - preferred))])


def _yaml_float(value: float) -> str:
    # repr round-trips exactly; YAML 1.1 (PyYAML) needs a '.' in the mantissa to read 1e-05.
    text = repr(float(value))
    if "e" in text:
        mantissa, exponent = text.split("e")
        if "." not in mantissa:
            mantissa += ".0"
        if exponent[0] not in "+-":
            exponent = "+" + exponent
        text = f"{mantissa}e{exponent}"
    return text


# --- true geometry -> grid (reference maps and tests) ----------------------------------------


def rasterize_polygons(polygons=(), circles=(), resolution: float = 0.05, bounds=(0, 0, 1, 1), *,
                       rule: str = "overlap") -> OccupancyGrid:
    """Grid of convex polygons ((K, 2) corners, e.g. oriented boxes; with 2 corners, a segment
    that marks the cells it passes through) and circles (cx, cy, r).

    ``bounds`` = (x_min, y_min, x_max, y_max) in ``map``; the grid's origin is (x_min, y_min, 0).
    ``rule="overlap"``: a cell is occupied if it overlaps an obstacle with positive area (what a
    laser mapper produces: the cell that holds the hit). ``rule="centre"``: if its centre is
    inside. Every other cell is free.
    """
    if rule not in ("overlap", "centre"):
        raise ValueError(f"rule must be 'overlap' or 'centre', got {rule!r}")
    x_min, y_min, x_max, y_max = (float(v) for v in bounds)
    width = max(1, int(math.ceil((x_max - x_min) / resolution - 1e-9)))
    height = max(1, int(math.ceil((y_max - y_min) / resolution - 1e-9)))
    occupied = np.zeros((height, width), dtype=bool)
    half = 0.5 * resolution if rule == "overlap" else 0.0

    def cell_window(lo_x, lo_y, hi_x, hi_y):
        c0 = max(0, int(math.floor((lo_x - x_min) / resolution)) - 1)
        c1 = min(width, int(math.ceil((hi_x - x_min) / resolution)) + 1)
        r0 = max(0, int(math.floor((lo_y - y_min) / resolution)) - 1)
        r1 = min(height, int(math.ceil((hi_y - y_min) / resolution)) + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        cols, rows = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        centres = np.column_stack([x_min + (cols.ravel() + 0.5) * resolution,
                                   y_min + (rows.ravel() + 0.5) * resolution])
        return rows.ravel(), cols.ravel(), centres

    for polygon in polygons:
        corners = np.asarray(polygon, dtype=float).reshape(-1, 2)
        window = cell_window(*corners.min(axis=0), *corners.max(axis=0))
        if window is None:
            continue
        rows, cols, centres = window
        edges = np.roll(corners, -1, axis=0) - corners
        axes = np.vstack([[1.0, 0.0], [0.0, 1.0], np.column_stack([-edges[:, 1], edges[:, 0]])])
        axes = axes[np.linalg.norm(axes, axis=1) > 0]
        # Separating axis theorem: the square and the polygon overlap iff no axis separates them.
        projected_corners = corners @ axes.T                       # (K, A)
        low, high = projected_corners.min(axis=0), projected_corners.max(axis=0)
        centre_proj = centres @ axes.T                              # (N, A)
        reach = half * np.abs(axes).sum(axis=1)                     # square's half-extent per axis
        inside = np.all((centre_proj - reach < high) & (centre_proj + reach > low), axis=1)
        occupied[rows[inside], cols[inside]] = True

    for cx, cy, radius in circles:
        window = cell_window(cx - radius, cy - radius, cx + radius, cy + radius)
        if window is None:
            continue
        rows, cols, centres = window
        gap = np.maximum(np.abs(centres - [cx, cy]) - half, 0.0)   # centre-to-square distance
        inside = (gap ** 2).sum(axis=1) < radius ** 2
        occupied[rows[inside], cols[inside]] = True

    occupancy = np.where(occupied, OCCUPIED, FREE).astype(np.int8)
    return OccupancyGrid(occupancy=occupancy, resolution=resolution, origin=(x_min, y_min, 0.0), convention=rule)


def sample_surface_points(polygons=(), circles=(), spacing: float = 0.01) -> np.ndarray:
    """(M, 2) points on the true obstacle outlines, about ``spacing`` apart."""
    chunks = [np.zeros((0, 2))]
    for polygon in polygons:
        corners = np.asarray(polygon, dtype=float).reshape(-1, 2)
        for start, end in zip(corners, np.roll(corners, -1, axis=0)):
            count = max(1, int(math.ceil(np.linalg.norm(end - start) / spacing)))
            s = (np.arange(count) + 0.5)[:, None] / count
            chunks.append(start + s * (end - start))
    for cx, cy, radius in circles:
        count = max(8, int(math.ceil(2 * math.pi * radius / spacing)))
        angle = 2 * math.pi * np.arange(count) / count
        chunks.append(np.column_stack([cx + radius * np.cos(angle), cy + radius * np.sin(angle)]))
    return np.vstack(chunks)


NEAREST_POLYGONS = 8  # polygons measured exactly first, to bound which others can be nearer


def signed_distance(points, polygons=(), circles=()) -> np.ndarray:
    """Distance of (N, 2) points to the nearest obstacle outline, negative inside an obstacle.

    Exact outside obstacles and for obstacles that do not overlap each other; ties go to the
    first obstacle. Each point is measured against the polygons whose bounding circle can hold
    something nearer than the NEAREST_POLYGONS nearest centres' best (a k-d tree of the centres):
    a map world's thousands of boxes against a tour's points took 6.3 s one polygon at a time.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(len(points), np.inf)
    polygons = [np.asarray(polygon, dtype=float).reshape(-1, 2) for polygon in polygons]
    if polygons and len(points):
        centres = np.array([corners.mean(axis=0) for corners in polygons])
        radii = np.array([np.hypot(*(corners - centre).T).max() for corners, centre in zip(polygons, centres)])
        tree = cKDTree(centres)
        nearest = tree.query(points, k=min(NEAREST_POLYGONS, len(polygons)))[1].reshape(len(points), -1)
        first = _polygon_distances(points, polygons, np.repeat(np.arange(len(points)), nearest.shape[1]),
                                   nearest.ravel())
        bound = np.nanmin(np.abs(first).reshape(len(points), -1), axis=1, initial=np.inf)
        # a polygon nearer than ``bound`` has its centre within bound + its radius
        reach = bound + radii.max()
        owners, members = [], []
        for point, found in enumerate(tree.query_ball_point(points, reach)):
            owners.append(np.full(len(found), point))
            members.append(np.asarray(found, dtype=np.int64))
        owners, members = np.concatenate(owners), np.concatenate(members)
        keep = np.hypot(*(points[owners] - centres[members]).T) - radii[members] <= bound[owners]
        owners, members = owners[keep], members[keep]
        candidate = _polygon_distances(points, polygons, owners, members)
        measured = ~np.isnan(candidate)  # a degenerate polygon (a zero-length edge) is no nearer than none
        owners, members, candidate = owners[measured], members[measured], candidate[measured]
        order = np.lexsort((members, np.abs(candidate), owners))  # per point: the least |d|, then the first polygon
        chosen = np.ones(len(order), dtype=bool)
        chosen[1:] = owners[order][1:] != owners[order][:-1]
        best[owners[order][chosen]] = candidate[order][chosen]
    for cx, cy, radius in circles:
        candidate = np.hypot(points[:, 0] - cx, points[:, 1] - cy) - radius
        best = np.where(np.abs(candidate) < np.abs(best), candidate, best)
    return best


def _polygon_distances(points, polygons, owners, members) -> np.ndarray:
    """Signed distance of points[owners[i]] to the outline of polygons[members[i]] (convex:
    negative inside), pair by pair, polygons of one corner count at a time."""
    result = np.empty(len(owners))
    counts = np.array([len(polygon) for polygon in polygons])
    for count in np.unique(counts[members]):
        pairs = np.flatnonzero(counts[members] == count)
        shapes, slot = np.unique(members[pairs], return_inverse=True)
        starts = np.stack([polygons[m] for m in shapes])[slot]                 # (M, K, 2)
        edges = np.roll(starts, -1, axis=1) - starts
        relative = points[owners[pairs]][:, None, :] - starts
        s = np.clip((relative * edges).sum(-1) / (edges ** 2).sum(-1), 0.0, 1.0)
        distance = np.linalg.norm(relative - s[..., None] * edges, axis=-1).min(axis=1)
        cross = edges[..., 0] * relative[..., 1] - edges[..., 1] * relative[..., 0]
        inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)          # convex polygon
        result[pairs] = np.where(inside, -distance, distance)
    return result


# --- grid geometry ---------------------------------------------------------------------------


def grid_to_points(grid: OccupancyGrid, *, convention: str | None = None, samples_per_face: int | None = None,
                   normal_sigma_cells: float = 1.5, surface_offset_m: float = 0.0) -> np.ndarray:
    """(N, 2) map-frame points on the obstacle surfaces seen from free space, for scan matching.

    One point (or ``samples_per_face``) per face between an occupied cell and a free neighbour,
    moved to where the true surface is on average, by the grid's convention (``convention``,
    default ``grid.convention``; see ``CONVENTIONS``):
    - ``"cells"`` (the obstacles are the occupied cells: a world built from the grid): the points
      are on the surface; nothing is moved. By default ``CELLS_POINT_SPACING_M`` apart, at least
      two a face (``samples_per_face``): the face midpoints of a 45-degree staircase are collinear,
      so a line fitted through them would stand for faces up to res/(2 sqrt 2) off it (quarter
      points show the steps), and a wall one or two cells thick keeps its two faces apart in a
      line fit over a few centimetres. Faces toward unknown cells next to free space count too
      (``SEE_THROUGH_UNKNOWN_M``).
    - ``"centre"`` (cell occupied iff its centre is inside an obstacle): the face
      midpoint, halfway between an occupied and a free centre, is unbiased.
    - ``"overlap"`` (occupied iff the cell overlaps an obstacle, as laser mapping and
      ``rasterize_polygons`` make): such a grid samples the obstacle grown by the cell square,
      whose outline lies h(n) = res/2 (|nx| + |ny|) further out along the surface normal n; each
      face midpoint is pulled back by h(n), with n from the gradient of the smoothed grid.
      (Plain occupied-cell centres are biased toward free space by res/2 min(|nx|, |ny|).)
    ``surface_offset_m`` moves every point that much further into the obstacle along its normal
    (a laser-built map's walls stand about one range stddev toward free space): it is the
    caller's to give, for a map built by a laser, and 0 for any other.

    Measured on 36 random boxes and discs (tests/test_maps.py), signed distance to the true
    surface (+ = in free space), overlap grids, these points vs plain boundary-cell centres:
      0.05 m cells: mean -0.4 mm, median |d| 9.2 mm, rms 12.4 mm  (centres: +6.3, 11.8, 15.9)
      0.02 m cells: mean +0.2 mm, median |d| 4.0 mm, rms 5.0 mm   (centres: +3.0, 5.4, 6.6)
    "centre" grids with convention="centre": mean +0.6 / -0.2 mm (centres: -22 / -9.5 mm).
    What remains is zero-mean over walls but constant along each one: a wall along a grid axis
    keeps its sub-cell offset, uniform in +-res/2 (rms res/sqrt(12): 14 mm at 0.05 m, 6 mm at
    0.02 m), which no binary grid can recover. Using the wrong convention costs ~res/2: the
    "overlap" pull-back on a world built from the cells moves an axis-aligned wall res/2 into it
    (25 mm at 0.05 m), which a laser in that world sees as a constant bias.
    Grids from ``mapping.OccupancyMapper`` (exact scans from 60 poses) follow "overlap" less
    the cells that only graze an obstacle, which beams clear: points 4.4 mm inside obstacles at
    both 0.05 and 0.02 m with its default increments, 1.5 mm with l_free = -0.1.
    """
    convention = grid.convention if convention is None else convention
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    if samples_per_face is None:
        samples_per_face = 1 if convention != "cells" else max(
            2, int(math.ceil(grid.resolution / CELLS_POINT_SPACING_M - 1e-9)))
    # surface_offset_m: extra shift into the obstacle along the surface normal (see below)
    occupied, free = grid.occupied, grid.free
    if convention == "cells":
        free = _seen_through(grid)
    # Faces in grid-cell units (cell (r, c) spans u in [c, c+1), v in [r, r+1)): midpoint, the
    # axis the face runs along, and the indices of the occupied and free cells it separates.
    faces = []
    east = occupied[:, :-1] & free[:, 1:]
    west = free[:, :-1] & occupied[:, 1:]
    north = occupied[:-1, :] & free[1:, :]
    south = free[:-1, :] & occupied[1:, :]
    for mask, vertical, occ_offset, free_offset in (
            (east, True, (0, 0), (0, 1)), (west, True, (0, 1), (0, 0)),
            (north, False, (0, 0), (1, 0)), (south, False, (1, 0), (0, 0))):
        rows, cols = np.nonzero(mask)
        if vertical:  # face on the line u = col + 1
            mid = np.column_stack([cols + 1.0, rows + 0.5])
        else:         # face on the line v = row + 1
            mid = np.column_stack([cols + 0.5, rows + 1.0])
        faces.append((mid, vertical, rows, cols, occ_offset, free_offset))

    points, directions = [], []
    if convention == "overlap":
        blocked = (~free).astype(np.float32)  # unknown behind a wall counts as wall, not space
        smooth = ndimage.gaussian_filter(blocked, normal_sigma_cells, mode="nearest")
        grad_v, grad_u = np.gradient(smooth)
    for mid, vertical, rows, cols, occ_offset, free_offset in faces:
        if len(mid) == 0:
            continue
        axis_normal = np.zeros_like(mid)  # fallback normal: across the face, toward free
        axis_normal[:, 0 if vertical else 1] = (
            1.0 if free_offset > occ_offset else -1.0)
        if convention == "overlap":
            r_occ, c_occ = rows + occ_offset[0], cols + occ_offset[1]
            r_free, c_free = rows + free_offset[0], cols + free_offset[1]
            # The gradient at the face midpoint: the mean of the two cells beside it.
            g = -0.5 * np.column_stack([grad_u[r_occ, c_occ] + grad_u[r_free, c_free],
                                        grad_v[r_occ, c_occ] + grad_v[r_free, c_free]])
            norm = np.linalg.norm(g, axis=1, keepdims=True)
            usable = (norm[:, 0] > 1e-6) & ((g * axis_normal).sum(axis=1) > 0)
            normal = np.where(usable[:, None], g / np.maximum(norm, 1e-12), axis_normal)
            mid = mid - 0.5 * np.abs(normal).sum(axis=1, keepdims=True) * normal
        else:
            normal = axis_normal
        # Laser-built grids: noisy returns in front of a surface mark the cells in front of it, so
        # the boundary stands about one range-noise stddev toward free space; move it back.
        mid = mid - (surface_offset_m / grid.resolution) * normal
        points.append(mid)
        directions.append(np.tile([0.0, 1.0] if vertical else [1.0, 0.0], (len(mid), 1)))
    if not points:
        return np.zeros((0, 2))
    points, directions = np.vstack(points), np.vstack(directions)
    if samples_per_face > 1:  # spread samples along each face, still one cell long in total
        offsets = (np.arange(samples_per_face) + 0.5) / samples_per_face - 0.5
        points = points[:, None, :] + offsets[None, :, None] * directions[:, None, :]
        points = points.reshape(-1, 2)
    return se2.transform_points(grid.origin, points * grid.resolution)


# Unknown cells have no walls in a world built from the cells, so a laser in free space sees the
# faces behind the unknown cells next to it (a laser-built map's unknown pockets at wall faces:
# 1-3 cells). Faces behind unknown cells farther from free space are the back faces of walls
# (laser-built walls are 1-2 cells thick, unknown behind): the laser never sees them, and as
# points they would lie a cell or two behind the front face, where a local line fit mixes the two.
SEE_THROUGH_UNKNOWN_M = 0.2
CELLS_POINT_SPACING_M = 0.01  # "cells" points along a face (the registration fits lines to 10)


def _seen_through(grid: OccupancyGrid) -> np.ndarray:
    """Non-occupied cells a laser in free space sees the faces behind: free cells, and unknown
    ones within SEE_THROUGH_UNKNOWN_M of free space through non-occupied cells."""
    steps = int(math.ceil(SEE_THROUGH_UNKNOWN_M / grid.resolution - 1e-9))
    if steps == 0 or not grid.unknown.any():
        return grid.free
    return ndimage.binary_dilation(grid.free, structure=np.ones((3, 3), dtype=bool), iterations=steps,
                                   mask=~grid.occupied)


def raycast_grid(grid: OccupancyGrid, map_T_sensor, angles, range_max: float, *,
                 unknown_is_occupied: bool = False) -> np.ndarray:
    """Range of each beam to the boundary of the first occupied cell it enters (inf if none).

    Exact cell traversal (all grid-line crossings of every beam at once, no step size). A beam
    starting inside an occupied cell has range 0; cells outside the grid are empty.
    """
    angles = np.atleast_1d(np.asarray(angles, dtype=float))
    blocked = grid.occupied | grid.unknown if unknown_is_occupied else grid.occupied
    grid_T_sensor = se2.compose(se2.inverse(grid.origin), map_T_sensor)
    u0, v0 = grid_T_sensor[0] / grid.resolution, grid_T_sensor[1] / grid.resolution
    theta = grid_T_sensor[2] + angles
    du, dv = np.cos(theta), np.sin(theta)
    t_end = np.full(len(angles), range_max / grid.resolution)
    # Stop where the beam leaves the grid box for good (slab method).
    with np.errstate(divide="ignore", invalid="ignore"):
        for start, direction, size in ((u0, du, grid.width), (v0, dv, grid.height)):
            exit_t = np.where(direction > 0, (size - start) / direction,
                              np.where(direction < 0, -start / direction, np.inf))
            t_end = np.minimum(t_end, np.maximum(exit_t, 0.0))

    def crossings(start, direction):
        frac = start - np.floor(start)
        first = np.where(direction > 0, 1.0 - frac, np.where(frac > 0, frac, 1.0))
        speed = np.abs(direction)
        count = int(np.ceil(np.max(t_end * speed, initial=0.0))) + 1
        with np.errstate(divide="ignore"):
            t = (first[:, None] + np.arange(count)[None, :]) / speed[:, None]
        return np.where(t < t_end[:, None], t, np.inf)

    t = np.concatenate([np.zeros((len(angles), 1)), crossings(u0, du), crossings(v0, dv),
                        t_end[:, None]], axis=1)
    t.sort(axis=1)
    t_in, t_out = t[:, :-1], t[:, 1:]
    segment = np.isfinite(t_out) & (t_out > t_in)
    mid = np.where(segment, 0.5 * (t_in + t_out), 0.0)
    cols = np.floor(u0 + mid * du[:, None]).astype(np.int64)
    rows = np.floor(v0 + mid * dv[:, None]).astype(np.int64)
    inside = segment & grid.in_bounds(rows, cols)
    hit = np.zeros_like(inside)
    hit[inside] = blocked[rows[inside], cols[inside]]
    first = np.argmax(hit, axis=1)
    any_hit = hit[np.arange(len(angles)), first]
    ranges = np.where(any_hit, t_in[np.arange(len(angles)), first] * grid.resolution, np.inf)
    return np.where(ranges <= range_max, ranges, np.inf)


def occupied_rectangles(grid: OccupancyGrid) -> np.ndarray:
    """(K, 4) rectangles (x_min, y_min, x_max, y_max) exactly covering the occupied cells.

    Runs of occupied cells along each row, merged with the identical run in the next row. With
    origin yaw == 0 they are in ``map``; otherwise they are in the grid frame, so place each box
    at centre ``se2.transform_points(grid.origin, centre)`` with yaw ``grid.origin[2]``.
    """
    occupied = grid.occupied
    padded = np.zeros((grid.height, grid.width + 2), dtype=np.int8)
    padded[:, 1:-1] = occupied
    step = np.diff(padded, axis=1)
    run_rows, run_starts = np.nonzero(step == 1)
    _, run_ends = np.nonzero(step == -1)  # row-major order pairs each end with its start
    if run_rows.size == 0:
        return np.zeros((0, 4))
    order = np.lexsort((run_rows, run_ends, run_starts))
    rows, starts, ends = run_rows[order], run_starts[order], run_ends[order]
    opens = np.ones(rows.size, dtype=bool)
    opens[1:] = (starts[1:] != starts[:-1]) | (ends[1:] != ends[:-1]) | (rows[1:] != rows[:-1] + 1)
    first = np.flatnonzero(opens)
    last = np.append(first[1:], rows.size) - 1
    cells = np.column_stack([starts[first], rows[first], ends[first], rows[last] + 1])
    rectangles = cells.astype(np.float64) * grid.resolution
    if grid.origin[2] == 0.0:
        rectangles += np.array([grid.origin[0], grid.origin[1]] * 2)
    return rectangles


def free_spot(grid: OccupancyGrid, clearance_m: float, *, near=None,
              source="map") -> tuple[float, float]:
    """A free position at least ``clearance_m`` from every occupied or unknown cell.

    Without ``near``: the most open spot (largest clearance; ties go to the first cell in row
    order). With ``near`` = (x, y): the qualifying cell centre closest to it. Clearance is
    conservative: distance between cell centres minus res / sqrt(2).
    """
    padded = np.zeros((grid.height + 2, grid.width + 2), dtype=bool)  # outside the map: unknown
    padded[1:-1, 1:-1] = grid.free
    clearance = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * grid.resolution
    clearance = np.where(grid.free, clearance - grid.resolution / math.sqrt(2.0), -np.inf)
    good = clearance >= clearance_m
    if not good.any():
        raise MapError(f"{source}: no free cell to start in with {clearance_m} m clearance")
    if near is None:
        index = int(np.argmax(clearance))
        row, col = divmod(index, grid.width)
    else:
        rows, cols = np.nonzero(good)
        centres = grid.cell_to_world(rows, cols)
        best = int(np.argmin(np.sum((centres - np.asarray(near, dtype=float)[:2]) ** 2, axis=1)))
        row, col = rows[best], cols[best]
    x, y = grid.cell_to_world([row], [col])[0]
    return float(x), float(y)


def beams_through_walls(grid: OccupancyGrid, map_T_laser, ranges, angles, margin_m: float = 0.2) -> np.ndarray:
    """(valid beams,) bool: the beam crosses an occupied cell of ``grid`` more than ``margin_m``
    before its return. An unmapped object shortens beams (its returns lie in mapped free space);
    a wrong pose makes beams pass through mapped walls: the two look alike to an inlier count and
    unlike here. Sampled every half cell along each beam."""
    ranges = np.asarray(ranges, dtype=float)
    valid = np.isfinite(ranges)
    r, a = ranges[valid], np.asarray(angles, dtype=float)[valid] + float(map_T_laser[2])
    if len(r) == 0:
        return np.zeros(0, dtype=bool)
    # each beam's own samples only (a ragged set: most beams are far shorter than the longest),
    # in the grid's cell coordinates (one transform of the laser, not one per sample)
    step = grid.resolution / 2.0
    reach = np.clip(r - margin_m, 0.0, None)
    counts = np.maximum(np.ceil(reach / step).astype(np.int64) - 1, 0)  # samples k x step < reach, k >= 1
    counts[(counts + 1) * step < reach] += 1  # (ceil's edge: reach an exact multiple of the step)
    beam = np.repeat(np.arange(len(r)), counts)
    if not len(beam):
        return np.zeros(len(r), dtype=bool)
    k = np.arange(1, len(beam) + 1) - np.repeat(np.cumsum(counts) - counts, counts)
    grid_T_laser = se2.compose(se2.inverse(grid.origin), map_T_laser)
    theta = a - float(map_T_laser[2]) + grid_T_laser[2]
    along = k * (step / grid.resolution)
    column = np.floor(grid_T_laser[0] / grid.resolution + np.cos(theta)[beam] * along).astype(np.int64)
    row = np.floor(grid_T_laser[1] / grid.resolution + np.sin(theta)[beam] * along).astype(np.int64)
    on_grid = (column >= 0) & (column < grid.width) & (row >= 0) & (row < grid.height)
    hits = beam[on_grid][grid.occupied[row[on_grid], column[on_grid]]]
    through = np.zeros(len(r), dtype=bool)
    through[hits] = True
    return through
