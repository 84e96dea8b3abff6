"""The obstacle points' reduction compiled (numba): :func:`fleetd.geometry.nearest_per_sector`.

Every tick the daemon reduces its obstacle cloud around every query point
(:class:`fleetd.safety.obstacles.ObstacleMap`); for a handful of points and query points the
interpreted function spends its 0.1 ms on numpy's and Python's call overheads, not arithmetic.
:func:`kept` here is the same rule in one compiled loop: the same box, the same
distances (``hypot``), the same sectors (``atan2``) and the same ties, hence the same indices
(``tests/test_geometry_kernels.py`` compares both on random clouds). It is given to
:func:`~fleetd.geometry.nearest_per_sector` as its ``kernel``, which checks the input.

Imported by :class:`~fleetd.safety.obstacles.ObstacleMap` when the compiled paths are on
(:func:`fleetd.jit.enabled`), never by the drivers (their sensor model stays interpreted).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fleetd.jit import njit


@njit("int64[::1](float64[:, ::1], float64[:, ::1], float64, int64)")
def kept(pts: Any, qs: Any, rng: float, sectors: int) -> Any:  # pragma: no cover - compiled
    """The kernel of :func:`fleetd.geometry.nearest_per_sector` (``kernel=kept``).

    Args: the points ``(k, 2)`` and query points ``(q, 2)`` [m], C-contiguous and non-empty;
    the range [m]; the sectors (>= 1). Returns the sorted unique indices kept.
    """
    k, q = pts.shape[0], qs.shape[0]
    lo_x, hi_x = math.inf, -math.inf
    lo_y, hi_y = math.inf, -math.inf
    for j in range(q):
        lo_x, hi_x = min(lo_x, qs[j, 0]), max(hi_x, qs[j, 0])
        lo_y, hi_y = min(lo_y, qs[j, 1]), max(hi_y, qs[j, 1])
    lo_x, hi_x, lo_y, hi_y = lo_x - rng, hi_x + rng, lo_y - rng, hi_y + rng
    per = sectors / (2.0 * math.pi)
    best = np.full(q * sectors, math.inf)
    dist = np.full((q, k), math.inf)
    key = np.zeros((q, k), dtype=np.int64)
    cand = np.zeros(k, dtype=np.bool_)
    for i in range(k):
        x, y = pts[i, 0], pts[i, 1]
        cand[i] = lo_x <= x <= hi_x and lo_y <= y <= hi_y
    for j in range(q):
        for i in range(k):
            if not cand[i]:
                continue
            dx, dy = pts[i, 0] - qs[j, 0], pts[i, 1] - qs[j, 1]
            d = np.hypot(dx, dy)
            if not d <= rng:
                continue
            s = min(int((math.atan2(dy, dx) + math.pi) * per), sectors - 1)
            kk = j * sectors + s
            dist[j, i], key[j, i] = d, kk
            if d < best[kk]:
                best[kk] = d
    keep = np.zeros(k, dtype=np.bool_)
    for j in range(q):
        for i in range(k):
            if dist[j, i] < math.inf and dist[j, i] <= best[key[j, i]]:
                keep[i] = True
    return np.flatnonzero(keep).astype(np.int64)


__all__ = ["kept"]
