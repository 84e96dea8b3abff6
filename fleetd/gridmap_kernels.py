"""The compiled queries of :mod:`fleetd.gridmap` (numba): nearest blocked cells, sensing beams.

Imported by :class:`fleetd.gridmap.GridMap` when a map is built (compiled on the first build on
a machine, loaded from numba's cache after), so that reading a map's YAML and header
(:func:`fleetd.gridmap.check`, the drivers' config check) never imports numba. The rules are
in :mod:`fleetd.gridmap`'s docstring.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

# Written out here rather than imported: numba freezes a global into the machine code it caches,
# and its cache notices changes to this file only. tests/test_gridmap.py checks HALF_DIAGONAL
# against fleetd.gridmap's.
HALF_DIAGONAL = 1.0 / math.sqrt(2.0)
"""Half a cell's diagonal, in cells (as :data:`fleetd.gridmap.HALF_DIAGONAL`)."""
MARCH_STEPS = 48
"""At most this many steps per sensing ray."""
STEP_SLACK = 1.5 * math.sqrt(2.0)
"""A ray's step is the distance to the nearest blocked cell's centre less this many cells
(``3 / sqrt(2)``: the point's offset from its cell's centre, twice, and half a diagonal), so
that it never jumps over a blocked square."""
MIN_STEP = 0.4
"""The shortest step of a beam [cells]: a beam grazing a wall goes on along it."""
MERGE = 1e-3
"""Points within this of one already given are given once [m] (as the shapes' sensor,
:data:`fleetd.geometry.SENSOR_MERGE`)."""


def _jit(signature: str) -> Any:
    def deco(fn: Any) -> Any:
        try:
            return numba.njit(signature, cache=True, nogil=True, error_model="numpy")(fn)
        except RuntimeError:  # no writable cache locator: compile in memory
            return numba.njit(signature, nogil=True, error_model="numpy")(fn)

    return deco


@_jit("void(int32[:, ::1], float64, float64, float64, float64, float64, int64, int64[::1])")
def _site(near: Any, ox: float, oy: float, res: float, x: float, y: float, ring: int,
          out: Any) -> None:  # pragma: no cover - compiled
    """Nearest blocked cell (padded ``row, col`` into ``out``) to ``(x, y)``.

    ``ring`` 1: the nearest-cell indices of the point's cell and its 8 neighbours, the one
    nearest to the point itself (exact but for a sliver of the Voronoi regions); 0: the point's
    cell's own (one array read, for the sensing rays).
    """
    rows, cols = near.shape
    r0 = min(max(math.floor((y - oy) / res) + 1, 0), rows - 1)
    c0 = min(max(math.floor((x - ox) / res) + 1, 0), cols - 1)
    if ring == 0:
        i = near[r0, c0]
        out[0], out[1] = i // cols, i % cols
        return
    best = math.inf
    br, bc = 0, 0
    for r in range(max(r0 - 1, 0), min(r0 + 2, rows)):
        for c in range(max(c0 - 1, 0), min(c0 + 2, cols)):
            i = near[r, c]
            sr, sc = i // cols, i % cols
            sx = ox + (sc - 0.5) * res
            sy = oy + (sr - 0.5) * res
            d = (sx - x) * (sx - x) + (sy - y) * (sy - y)
            if d < best:
                best, br, bc = d, sr, sc
    out[0], out[1] = br, bc


@_jit("void(int32[:, ::1], float64, float64, float64, float64[:, ::1], float64[:, ::1],"
      " float64[::1])")
def nearest(near: Any, ox: float, oy: float, res: float, pts: Any,
             sites: Any, dist: Any) -> None:  # pragma: no cover - compiled
    """Nearest blocked cell centre ``sites[k]`` of each point and its distance ``dist[k]``."""
    cell = np.zeros(2, dtype=np.int64)
    for k in range(pts.shape[0]):
        x, y = pts[k, 0], pts[k, 1]
        _site(near, ox, oy, res, x, y, 1, cell)
        sx = ox + (cell[1] - 0.5) * res
        sy = oy + (cell[0] - 0.5) * res
        sites[k, 0], sites[k, 1] = sx, sy
        dist[k] = math.sqrt((sx - x) * (sx - x) + (sy - y) * (sy - y))


@_jit("void(int32[:, ::1], float64, float64, float64, float64[:, ::1], float64[::1])")
def clearance(near: Any, ox: float, oy: float, res: float, pts: Any,
              out: Any) -> None:  # pragma: no cover - compiled
    """Each point's clearance from below into ``out`` [m].

    The distance to its nearest blocked cell's centre less half a diagonal; 0 in a blocked cell
    or outside the image.
    """
    rows, cols = near.shape
    cell = np.zeros(2, dtype=np.int64)
    half = HALF_DIAGONAL * res
    for k in range(pts.shape[0]):
        x, y = pts[k, 0], pts[k, 1]
        r0 = min(max(math.floor((y - oy) / res) + 1, 0), rows - 1)
        c0 = min(max(math.floor((x - ox) / res) + 1, 0), cols - 1)
        if near[r0, c0] == r0 * cols + c0:
            out[k] = 0.0  # a blocked cell (the ring around the image is blocked too)
            continue
        _site(near, ox, oy, res, x, y, 1, cell)
        sx = ox + (cell[1] - 0.5) * res
        sy = oy + (cell[0] - 0.5) * res
        out[k] = max(math.sqrt((sx - x) * (sx - x) + (sy - y) * (sy - y)) - half, 0.0)


@_jit("int64(int32[:, ::1], float64, float64, float64, float64[:, ::1], float64, int64,"
      " boolean, float64[:, ::1])")
def sense(near: Any, ox: float, oy: float, res: float, queries: Any, rng: float, sectors: int,
          minima: bool, out: Any) -> int:  # pragma: no cover - compiled
    """The map's obstacle points of every query point into ``out``; returns how many.

    Per query point: its nearest blocked cell, and per sector a beam along the bisector whose
    points' nearest cells are candidates, until the beam enters a blocked cell; the nearest
    candidate of each sector within ``rng`` (once pulled towards the query point by half a
    cell's diagonal); with ``minima`` only the sectors where that distance is a local minimum
    over the sectors; pulled; a point within :data:`MERGE` of one already written is not
    written again.
    """
    rows, cols = near.shape
    pull = HALF_DIAGONAL * res
    two_pi = 2.0 * math.pi
    best_d = np.empty(sectors)
    best_x = np.empty(sectors)
    best_y = np.empty(sectors)
    cell = np.zeros(2, dtype=np.int64)
    count = 0
    for q in range(queries.shape[0]):
        qx, qy = queries[q, 0], queries[q, 1]
        for s in range(sectors):
            best_d[s] = math.inf
        for s in range(-1, sectors):
            if s < 0:  # the nearest blocked cell of the point itself
                _site(near, ox, oy, res, qx, qy, 1, cell)
                steps = 1
                dx, dy = 0.0, 0.0
            else:
                ang = -math.pi + (s + 0.5) * two_pi / sectors
                dx, dy = math.cos(ang), math.sin(ang)
                steps = MARCH_STEPS
            t = 0.0
            for _ in range(steps):
                px, py = qx + t * dx, qy + t * dy
                inside = False
                if s >= 0:
                    r0 = math.floor((py - oy) / res) + 1
                    c0 = math.floor((px - ox) / res) + 1
                    if r0 < 0 or r0 >= rows or c0 < 0 or c0 >= cols:
                        break  # beyond the ring of blocked cells around the image
                    i = near[r0, c0]
                    cell[0], cell[1] = i // cols, i % cols
                    inside = i == r0 * cols + c0
                sx = ox + (cell[1] - 0.5) * res
                sy = oy + (cell[0] - 0.5) * res
                ex, ey = sx - qx, sy - qy
                dq = math.sqrt(ex * ex + ey * ey)
                if dq - pull <= rng:
                    a = math.atan2(ey, ex)
                    k = min(int((a + math.pi) * sectors / two_pi), sectors - 1)
                    if dq < best_d[k]:
                        best_d[k], best_x[k], best_y[k] = dq, sx, sy
                if inside:
                    break  # the beam's return
                dp = math.sqrt((sx - px) * (sx - px) + (sy - py) * (sy - py))
                # the disc around p free of blocked squares: dp less the distance of p from its
                # cell's centre (twice: p's nearest centre may be another) and a half diagonal
                t += max(dp - STEP_SLACK * res, MIN_STEP * res)
                if t > rng + pull:
                    break
        for s in range(sectors):
            d = best_d[s]
            if d == math.inf:
                continue
            if sectors > 2 and minima:
                # only where the distance profile over the sectors has a local minimum: the
                # closest point of each wall, post or rack as seen from here (a straight wall
                # seen through many sectors gives one row, not one per sector)
                if not (d < best_d[(s - 1) % sectors] and d <= best_d[(s + 1) % sectors]):
                    continue
            sx, sy = best_x[s], best_y[s]
            if d <= pull:  # the query point is within the cell: the point itself
                px, py = qx, qy
            else:
                f = pull / d
                px, py = sx + (qx - sx) * f, sy + (qy - sy) * f
            seen = False  # the same point from another query point: once
            for j in range(count):
                if abs(out[j, 0] - px) <= MERGE and abs(out[j, 1] - py) <= MERGE:
                    seen = True
                    break
            if not seen:
                out[count, 0], out[count, 1] = px, py
                count += 1
    return count


__all__ = ["clearance", "nearest", "sense"]
