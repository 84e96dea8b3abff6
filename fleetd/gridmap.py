"""The site's own map: a nav2 ``map_server`` occupancy grid, read once (issue 21).

A leaf module (numpy, PyYAML; Pillow and scipy when a map is read; nothing of fleetd but the
errors), used by the config check, the daemon's obstacle points, the planner, the simulator,
the plots and the views. Its compiled queries live in :mod:`fleetd.gridmap_kernels` (numba),
imported when a map is built: checking a config's map (the drivers do) imports no numba.

**Reading** (:func:`read_meta`, :func:`decode`) follows ``nav2_map_server/src/map_io.cpp``
(``ros-navigation/navigation2``, read at commit ``a3a97043``; ``docs/maps.md`` lists every
rule): the YAML's ``image`` (relative to the YAML's folder), ``resolution`` [m/cell], ``origin``
``[x, y, yaw]`` (the lower-left pixel's corner), ``negate``, ``occupied_thresh``,
``free_thresh`` and ``mode`` (``trinary`` by default, ``scale``, ``raw``). Trinary and scale:
``p = gray / 255`` (``1 - gray / 255`` unless ``negate``) in single precision, occupied (100)
when ``p >= occupied_thresh``, free (0) when ``p <= free_thresh`` (free wins where both hold),
else unknown (-1), or in scale mode ``round(100 (p - free) / (occupied - free))``; a pixel whose
alpha is below 255 is unknown. Raw: the gray level itself where it is 0..100, else unknown.
The image's first row is the map's top: rows are flipped so that row 0 is the bottom (``y`` up).
A non-zero origin yaw is **refused**: nav2's AMCL (``amcl_node.cpp``) and costmaps
(``static_layer.cpp``) place the map by ``origin`` x and y only, so the poses on ``pose_topic``
are in the unrotated frame, and applying the yaw would put the map elsewhere than the poses.

**Blocked cells** (:class:`GridMap`): occupied cells (100, the costmap static layer's default
``lethal_cost_threshold``), unknown cells unless ``unknown: free``, and everything outside the
image. A cell is the square ``res x res`` around its centre ``origin + (col + 1/2, row + 1/2)
res``.

**Distances** are precomputed at load: the Euclidean distance transform of the grid with the
index of the nearest blocked cell of every cell (``scipy.ndimage.distance_transform_edt``), so
that a query costs a few array reads whatever the map's size. A point's clearance is reported
as its distance to the nearest blocked cell's centre minus half a cell's diagonal
(``res / sqrt(2)``): never more than its true distance to the blocked squares, and at most
``0.21 res`` less (:meth:`GridMap.clearance`).

**Sensing** (:meth:`GridMap.sense`) gives, for every query point (the offset points and the
centroid), the closest part of each wall, rack or post it sees, as the shapes' sensor gives the
closest point of each shape: its nearest blocked cell (exact but for slivers of the Voronoi
regions: the nearest-cell indices of the point's cell and its 8 neighbours) and, per angular
sector, a beam along the sector's bisector marched through the distance field (each step as
long as the free disc around the point allows, at least 0.4 cell) until it enters a blocked cell
or leaves the range; the cells met (the nearest cell of every point the beam passes, and the
cell it enters) are candidates, the nearest candidate of each sector is the sector's distance,
and only the sectors where that distance is a local minimum over the sectors are kept (a
straight wall seen through many sectors gives one point, its closest, not one per sector: fewer
and less redundant QP rows). Each cell is handed over as its centre moved towards the query
point by half a cell's diagonal, so that the controller's distance to it never exceeds the true
distance to the blocked square; a point within 1 mm of one already given is given once. Cost:
compiled (numba, :mod:`fleetd.gridmap_kernels`), ``(n + 1) x sectors`` beams of a few steps
each, independent of the number of cells.
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from fleetd.errors import ConfigError

Array = NDArray[np.float64]
Unknown = Literal["obstacle", "free"]

FREE = 0
"""Occupancy of a free cell (nav2's ``OCC_GRID_FREE``)."""
OCCUPIED = 100
"""Occupancy of an occupied cell (``OCC_GRID_OCCUPIED``); cells at 100 are blocked."""
UNKNOWN = -1
"""Occupancy of an unknown cell (``OCC_GRID_UNKNOWN``)."""
MODES = ("trinary", "scale", "raw")
"""``mode`` values of a map YAML (case-insensitive, as nav2's ``map_mode_from_string``)."""
YAW_TOLERANCE = 1e-9
"""An origin yaw of at most this magnitude counts as zero [rad]."""
HALF_DIAGONAL = 1.0 / math.sqrt(2.0)
"""Half a cell's diagonal, in cells: the clearance reported is the distance to the nearest
blocked cell's centre minus this (times the resolution)."""
REC709 = (0.212656, 0.715158, 0.072186)
"""Weights of R, G, B in a colour image's gray level (ImageMagick 7's default intensity,
Rec. 709 luma of the sRGB values): nav2 converts with ``Magick::GrayscaleType``."""


def _err(path: Path | str, field: str, reason: str) -> ConfigError:
    return ConfigError(f"{path}: {field}: {reason}", [(field, reason)])


# --------------------------------------------------------------------------------------------
# The YAML
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapMeta:
    """A map YAML as nav2's ``loadMapYaml`` reads it.

    Attributes:
        yaml: the YAML file (absolute).
        image: the image file (absolute: relative names are relative to the YAML's folder).
        resolution: cell size [m/cell].
        origin: ``(x [m], y [m], yaw [rad])`` of the lower-left pixel's corner (yaw is 0).
        negate: white is occupied (``negate: 1``) instead of black.
        occupied_thresh: ``p >= occupied_thresh`` is occupied [-].
        free_thresh: ``p <= free_thresh`` is free [-].
        mode: ``trinary``, ``scale`` or ``raw``.
    """

    yaml: Path
    image: Path
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str


def _number(path: Path, doc: dict[str, Any], key: str) -> float:
    if key not in doc:
        raise _err(path, key, "missing (nav2's map_server requires it)")
    v = doc[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise _err(path, key, f"must be a finite number, got {v!r}")
    return float(v)


def expand(path: str | Path) -> Path:
    """``~/`` expanded (as nav2 does for the YAML's name), made absolute."""
    return Path(os.path.expanduser(str(path))).absolute()


def read_meta(path: str | Path) -> MapMeta:
    """Read and check a map YAML.

    Raises:
        ConfigError: the file cannot be read, is not YAML, or a field is missing or invalid;
            the message names the file and the field.
    """
    p = expand(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise _err(p, "file", f"cannot read the map YAML: {exc.strerror or exc}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise _err(p, "file", f"not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise _err(p, "file", f"a map YAML is a mapping, got {type(doc).__name__}")
    image = doc.get("image")
    if image is None:
        raise _err(p, "image", "missing (nav2's map_server requires it)")
    if not isinstance(image, str) or not image:
        raise _err(p, "image", f"must be a non-empty file name, got {image!r}")
    img = Path(image) if image.startswith("/") else p.parent / image
    res = _number(p, doc, "resolution")
    if res <= 0.0:
        raise _err(p, "resolution", f"must be > 0 [m/cell], got {res:g}")
    origin = doc.get("origin")
    if origin is None:
        raise _err(p, "origin", "missing (nav2's map_server requires it)")
    if not isinstance(origin, list) or len(origin) != 3:
        raise _err(p, "origin", f"must be [x, y, yaw] (3 numbers), got {origin!r}")
    if not all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))
        for v in origin
    ):
        raise _err(p, "origin", f"must be 3 finite numbers [m, m, rad], got {origin!r}")
    ox, oy, yaw = (float(v) for v in origin)
    if abs(yaw) > YAW_TOLERANCE:
        raise _err(
            p, "origin",
            f"a non-zero yaw ({yaw:g} rad) is refused: nav2's AMCL and costmaps place the map "
            "by origin x and y only, so the AMCL poses fleetd reads are in the unrotated frame; "
            "set the yaw to 0 (rotate the image itself if the map must turn)",
        )
    free = _number(p, doc, "free_thresh")
    occ = _number(p, doc, "occupied_thresh")
    for key, v in (("free_thresh", free), ("occupied_thresh", occ)):
        if not 0.0 <= v <= 1.0:
            raise _err(p, key, f"must be in [0, 1], got {v:g}")
    if free > occ:
        raise _err(p, "free_thresh",
                   f"{free:g} is above occupied_thresh {occ:g}: no cell could be occupied")
    if "negate" not in doc:
        raise _err(p, "negate", "missing (nav2's map_server requires it)")
    neg = doc["negate"]
    if not isinstance(neg, int):  # bool is an int; nav2 reads an int, else a bool
        raise _err(p, "negate", f"must be 0 / 1 (or true / false), got {neg!r}")
    mode = doc.get("mode", "trinary")
    if not isinstance(mode, str) or mode.lower() not in MODES:
        raise _err(p, "mode", f"must be one of {', '.join(MODES)}, got {mode!r}")
    return MapMeta(p, img, res, (ox, oy, yaw), bool(neg), occ, free, mode.lower())


# --------------------------------------------------------------------------------------------
# The image
# --------------------------------------------------------------------------------------------


def _gray_alpha(meta: MapMeta) -> tuple[NDArray[np.uint8], NDArray[np.uint8] | None]:
    """The image's gray levels ``(H, W)`` (first row = the image's top) and its alpha, if any."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(meta.image) as im:
            im.load()
            mode = im.mode
            transparent = "transparency" in im.info
            if mode == "P" or (transparent and mode in ("L", "RGB")):
                im2 = im.convert("RGBA" if transparent or mode == "PA" else "RGB")
            elif mode == "PA":
                im2 = im.convert("RGBA")
            elif mode == "1":
                im2 = im.convert("L")
            else:
                im2 = im.copy()
    except FileNotFoundError:
        raise _err(meta.yaml, "image", f"{meta.image} does not exist") from None
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise _err(meta.yaml, "image", f"cannot read {meta.image}: {exc}") from None
    m = im2.mode
    a = np.asarray(im2)
    if m == "L":
        return np.ascontiguousarray(a, dtype=np.uint8), None
    if m == "LA":
        return np.ascontiguousarray(a[..., 0]), np.ascontiguousarray(a[..., 1])
    if m in ("RGB", "RGBA"):
        rgb = a[..., :3].astype(np.float64)
        g = rgb[..., 0] * REC709[0] + rgb[..., 1] * REC709[1] + rgb[..., 2] * REC709[2]
        gray = np.clip(np.floor(g + 0.5), 0, 255).astype(np.uint8)
        return gray, (np.ascontiguousarray(a[..., 3]) if m == "RGBA" else None)
    if m in ("I;16", "I;16L", "I;16B", "I"):
        v = a.astype(np.int64)
        if v.min() < 0 or v.max() > 65535:
            raise _err(meta.yaml, "image", f"{meta.image}: pixel values outside 0..65535")
        return np.floor(v / 257.0 + 0.5).astype(np.uint8), None  # 16-bit -> 8-bit, rounded
    raise _err(meta.yaml, "image",
               f"{meta.image}: image mode {mode!r} is not supported (gray, gray + alpha, RGB, "
               "RGBA, palette or 16-bit gray)")


def occupancy_of(gray: NDArray[np.uint8], alpha: NDArray[np.uint8] | None,
                 meta: MapMeta) -> NDArray[np.int8]:
    """The nav2 occupancy ``(H, W)`` of gray levels (image order: first row = top), unflipped.

    The rules of ``loadMapFromFile`` (module docstring), in single precision like its Eigen
    arrays.
    """
    if meta.mode == "raw":
        return np.where(gray <= OCCUPIED, gray, UNKNOWN).astype(np.int8)
    f32 = np.float32
    p = gray.astype(f32) / f32(255.0)
    if not meta.negate:
        p = f32(1.0) - p
    occ_t, free_t = f32(meta.occupied_thresh), f32(meta.free_thresh)
    out = np.full(gray.shape, UNKNOWN, dtype=np.int8)
    out[p >= occ_t] = OCCUPIED
    out[p <= free_t] = FREE
    if meta.mode == "scale":
        between = (p > free_t) & (p < occ_t)
        if between.any():
            scaled = (p[between] - free_t) / (occ_t - free_t) * f32(100.0)
            out[between] = np.floor(scaled + f32(0.5)).astype(np.int8)  # half away from zero
    if alpha is not None:
        out[alpha < 255] = UNKNOWN
    return out


def decode(meta: MapMeta) -> NDArray[np.int8]:
    """The occupancy grid ``(rows, cols)`` of a map, row 0 at the bottom (nav2's data order).

    Raises:
        ConfigError: the image cannot be read or is of an unsupported kind (names the file).
    """
    gray, alpha = _gray_alpha(meta)
    if gray.ndim != 2 or gray.size == 0:
        raise _err(meta.yaml, "image", f"{meta.image}: an empty image")
    return np.ascontiguousarray(occupancy_of(gray, alpha, meta)[::-1])


# --------------------------------------------------------------------------------------------
# The map
# --------------------------------------------------------------------------------------------


class GridMap:
    """A nav2 map with its blocked cells and the precomputed distance transform.

    Args:
        meta: the map's YAML.
        occupancy: ``(rows, cols)`` nav2 occupancy, row 0 at the bottom (:func:`decode`).
        unknown: ``obstacle`` (unknown cells are blocked) or ``free``.

    Attributes:
        meta: the YAML.
        occupancy: the occupancy grid (read-only).
        blocked: ``(rows, cols)`` the blocked cells (read-only).
        resolution: [m/cell].
        origin: ``(x, y)`` of the lower-left corner [m].
        rows, cols: grid size [cells].
        unknown: the unknown cells' policy.
    """

    def __init__(self, meta: MapMeta, occupancy: NDArray[np.int8], unknown: Unknown) -> None:
        from scipy.ndimage import distance_transform_edt

        if unknown not in ("obstacle", "free"):
            raise ConfigError(f"map.unknown must be obstacle or free, got {unknown!r}")
        self.meta = meta
        self.unknown: Unknown = unknown
        self.occupancy = np.asarray(occupancy, dtype=np.int8)
        self.occupancy.flags.writeable = False
        self.rows, self.cols = self.occupancy.shape
        self.resolution = float(meta.resolution)
        self.origin = (float(meta.origin[0]), float(meta.origin[1]))
        blocked = self.occupancy >= OCCUPIED
        if unknown == "obstacle":
            blocked |= self.occupancy == UNKNOWN
        blocked.flags.writeable = False
        self.blocked = blocked
        padded = np.zeros((self.rows + 2, self.cols + 2), dtype=bool)  # outside: blocked
        padded[1:-1, 1:-1] = ~blocked
        idx = distance_transform_edt(padded, return_distances=False, return_indices=True)
        # one linear index per cell (4 bytes, one memory read per query)
        near = idx[0].astype(np.int32)
        near *= np.int32(self.cols + 2)
        near += idx[1]
        del idx, padded
        self._near = near
        self._field: NDArray[np.float32] | None = None
        from fleetd import gridmap_kernels  # noqa: F401  (compiled or loaded now, not in a tick)

    # -- frame --------------------------------------------------------------------------------

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the image [m]."""
        x0, y0 = self.origin
        return (x0, x0 + self.cols * self.resolution, y0, y0 + self.rows * self.resolution)

    @property
    def path(self) -> Path:
        """The map's YAML file."""
        return self.meta.yaml

    def cells(self, points: Array) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """``(rows, cols)`` of the cells holding ``points`` ``(k, 2)`` [m] (may be outside)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        c = np.floor((p[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        r = np.floor((p[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return r, c

    def centres(self, rows: Any, cols: Any) -> Array:
        """World centres ``(k, 2)`` [m] of cells ``(rows, cols)``."""
        r = np.asarray(rows, dtype=float)
        c = np.asarray(cols, dtype=float)
        return np.stack([self.origin[0] + (c + 0.5) * self.resolution,
                         self.origin[1] + (r + 0.5) * self.resolution], axis=-1)

    def inside(self, points: Array) -> NDArray[np.bool_]:
        """``(k,)``: the point lies on the image."""
        r, c = self.cells(points)
        return np.asarray((r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols))

    def blocked_at(self, points: Array) -> NDArray[np.bool_]:
        """``(k,)``: the point lies in a blocked cell (or outside the image)."""
        r, c = self.cells(points)
        ok = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        out = np.ones(len(r), dtype=bool)
        out[ok] = self.blocked[r[ok], c[ok]]
        return out

    # -- distances ----------------------------------------------------------------------------

    def nearest(self, points: Array) -> tuple[Array, Array]:
        """Nearest blocked cell centres ``(k, 2)`` [m] of ``points`` and their distances ``(k,)``.

        Outside the image the nearest blocked "cell" is the ring just outside it.
        """
        p = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        sites = np.empty_like(p)
        dist = np.empty(len(p))
        from fleetd import gridmap_kernels as kern

        kern.nearest(self._near, self.origin[0], self.origin[1], self.resolution,
                 p, sites, dist)
        return sites, dist

    def clearance(self, points: Array) -> Array:
        """Distance of each point to the blocked area, from below ``(k,)`` [m].

        The distance to the nearest blocked cell's centre minus half its diagonal: never more
        than the true distance to the blocked squares, at most ``(1/sqrt(2) - 1/2) res`` less;
        0 in a blocked cell.
        """
        from fleetd import gridmap_kernels as kern

        p = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2))
        out = np.empty(len(p))
        kern.clearance(self._near, self.origin[0], self.origin[1], self.resolution, p, out)
        return out

    def clearance_field(self) -> NDArray[np.float32]:
        """:meth:`clearance` of every cell centre ``(rows, cols)`` [m] (computed once)."""
        if self._field is None:
            rr = np.arange(1, self.rows + 1, dtype=np.float32)[:, None]
            cc = np.arange(1, self.cols + 1, dtype=np.float32)[None, :]
            inner = self._near[1:-1, 1:-1]
            nr = (inner // (self.cols + 2)).astype(np.float32)
            nc = (inner % (self.cols + 2)).astype(np.float32)
            d = np.hypot(nr - rr, nc - cc)
            d -= np.float32(HALF_DIAGONAL)
            np.maximum(d, np.float32(0.0), out=d)
            d *= np.float32(self.resolution)
            d[self.blocked] = 0.0
            d.flags.writeable = False
            self._field = d
        return self._field

    def sense(self, queries: Array, sensing_range: float, sectors: int,
              minima: bool = True) -> Array:
        """The map's obstacle points for the query points ``(q, 2)`` [m] (module docstring).

        Args:
            queries: the offset points and the centroid [m].
            sensing_range: farther points are not reported [m].
            sectors: angular sectors per query point (>= 1).
            minima: keep only the sectors whose point is a local minimum of the distance over
                the sectors (the closest point of each wall or post); False: every sector's.

        Returns:
            ``(k, 2)`` points [m], at most ``q x sectors``.
        """
        q = np.ascontiguousarray(np.asarray(queries, dtype=float).reshape(-1, 2))
        s = max(1, int(sectors))
        out = np.empty((len(q) * s, 2))
        from fleetd import gridmap_kernels as kern

        k = kern.sense(self._near, self.origin[0], self.origin[1], self.resolution,
                       q, float(sensing_range), s, bool(minima), out)
        return out[:k]

    def describe(self) -> str:
        """``FILE (cols x rows cells of res m)``, for messages."""
        return f"{self.meta.yaml} ({self.cols} x {self.rows} cells of {self.resolution:g} m)"


# --------------------------------------------------------------------------------------------
# Loading, once per process
# --------------------------------------------------------------------------------------------

_CACHE: dict[tuple[Any, ...], GridMap] = {}
_LOCK = threading.Lock()


def _key(meta: MapMeta, unknown: str) -> tuple[Any, ...]:
    stats: list[tuple[int, int] | None] = []
    for f in (meta.yaml, meta.image):
        try:
            st = f.stat()
            stats.append((st.st_mtime_ns, st.st_size))
        except OSError:
            stats.append(None)
    return (str(meta.yaml), str(meta.image), unknown, *stats)


def load(path: str | Path, unknown: Unknown = "obstacle") -> GridMap:
    """The map of a nav2 YAML, read once per process.

    A second call returns the same object unless a file changed.

    Raises:
        ConfigError: a field or the image is invalid (the message names the file and field).
    """
    meta = read_meta(path)
    key = _key(meta, unknown)
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            return hit
        grid = GridMap(meta, decode(meta), unknown)
        if len(_CACHE) >= 4:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = grid
        return grid


def check(path: str | Path) -> MapMeta:
    """Check a map without decoding it: the YAML's fields and the image's header.

    Raises:
        ConfigError: as :func:`load`.
    """
    from PIL import Image, UnidentifiedImageError

    meta = read_meta(path)
    try:
        with Image.open(meta.image) as im:
            w, h = im.size
    except FileNotFoundError:
        raise _err(meta.yaml, "image", f"{meta.image} does not exist") from None
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise _err(meta.yaml, "image", f"cannot read {meta.image}: {exc}") from None
    if w <= 0 or h <= 0:
        raise _err(meta.yaml, "image", f"{meta.image}: an empty image")
    return meta


__all__ = ["FREE", "MODES", "OCCUPIED", "UNKNOWN", "GridMap", "MapMeta", "check", "decode",
           "load", "occupancy_of", "read_meta"]
