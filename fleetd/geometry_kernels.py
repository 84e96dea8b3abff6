"""The obstacle points compiled (numba): the sensor model and the reduction of each tick.

Every tick the daemon reduces its obstacle cloud around every query point
(:class:`fleetd.safety.obstacles.ObstacleMap`); for a handful of points and query points the
interpreted function spends its 0.1 ms on numpy's and Python's call overheads, not arithmetic.
:func:`kept` here is the same rule in one compiled loop: the same box, the same
distances (``hypot``), the same sectors (``atan2``) and the same ties, hence the same indices
(``tests/test_geometry_kernels.py`` compares both on random clouds). It is given to
:func:`~fleetd.geometry.nearest_per_sector` as its ``kernel``, which checks the input.

:func:`cloud` is the whole of :meth:`ObstacleMap.points
<fleetd.safety.obstacles.ObstacleMap.points>` without a site map in one compiled call: the
query points (:meth:`~fleetd.safety.obstacles.ObstacleMap.queries`), the known shapes' closest
points (:func:`fleetd.geometry.sense`), the sensed points after them and the reduction
(:func:`kept`), with the same arithmetic in the same order, hence the same bits
(``tests/test_geometry_kernels.py`` compares it with the interpreted path on random fleets,
shapes and scans). Interpreted, that is about 50 us of call overheads a tick (issue 24).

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


CIRCLE, POLYGON = 0, 1
"""The shape kinds of :func:`cloud`'s ``kinds``."""


@njit("Tuple((float64[:, ::1], int64))(float64[:, ::1], float64[::1], int64[::1], "
      "float64[:, ::1], int64[:, ::1], float64[:, ::1], float64[:, ::1], float64, int64, "
      "float64)")
def cloud(poses: Any, offsets: Any, kinds: Any, circles: Any, spans: Any, verts: Any,
          sensed: Any, rng: float, sectors: int, merge: float) -> Any:  # pragma: no cover
    """The obstacle points of a tick without a site map, and how many came from the shapes.

    Args: the poses ``(n, 3)`` [m, m, rad] (n >= 1) and offsets ``(n,)`` [m]; per shape, in
    the config's order, its kind (:data:`CIRCLE`, :data:`POLYGON`), its circle ``(cx, cy, r)``
    [m] (a circle's row) and its vertices' span ``(start, count)`` in ``verts`` ``(v, 2)``
    [m] (a polygon's row); the sensed points ``(k, 2)`` [m]; the range [m]; the sectors (0:
    no reduction); the merge distance [m]. All C-contiguous.
    """
    n = poses.shape[0]
    q = np.empty((n + 1, 2))
    sx, sy = 0.0, 0.0
    for i in range(n):
        x, y, th, off = poses[i, 0], poses[i, 1], poses[i, 2], offsets[i]
        q[i, 0], q[i, 1] = x + off * math.cos(th), y + off * math.sin(th)
        sx += q[i, 0]
        sy += q[i, 1]
    q[n, 0], q[n, 1] = sx / n, sy / n
    m = kinds.shape[0]
    known = np.empty(((n + 1) * m, 2))
    nk = 0
    for j in range(n + 1):
        qx, qy = q[j, 0], q[j, 1]
        for o in range(m):
            if kinds[o] == 0:  # a circle: geometry._closest_circle
                cx, cy, r = circles[o, 0], circles[o, 1], circles[o, 2]
                dx, dy = qx - cx, qy - cy
                d = math.sqrt(dx * dx + dy * dy)
                if d <= r:
                    px, py = qx, qy
                else:
                    scale = r / d
                    px, py = cx + dx * scale, cy + dy * scale
            else:  # a polygon: geometry._closest_polygon
                start, count = spans[o, 0], spans[o, 1]
                best_d = math.inf
                bx_, by_ = 0.0, 0.0
                found = False
                inside = False
                for kk in range(count):
                    ax, ay = verts[start + kk, 0], verts[start + kk, 1]
                    nxt = start + (kk + 1) % count
                    bx, by = verts[nxt, 0], verts[nxt, 1]
                    abx, aby = bx - ax, by - ay
                    den = abx * abx + aby * aby
                    den = 1e-18 if 1e-18 > den else den  # Python's max(den, 1e-18), ties too
                    t = ((qx - ax) * abx + (qy - ay) * aby) / den
                    t = 0.0 if 0.0 > t else t  # min(max(t, 0.0), 1.0), as Python picks
                    t = 1.0 if 1.0 < t else t
                    cqx, cqy = ax + t * abx, ay + t * aby
                    dd = math.sqrt((cqx - qx) * (cqx - qx) + (cqy - qy) * (cqy - qy))
                    if dd < best_d or not found:
                        best_d, bx_, by_, found = dd, cqx, cqy, True
                    if (ay > qy) != (by > qy) and qx < ax + (qy - ay) * (bx - ax) / (by - ay):
                        inside = not inside
                px, py = (qx, qy) if inside else (bx_, by_)
            if not math.sqrt((px - qx) * (px - qx) + (py - qy) * (py - qy)) <= rng:
                continue
            dup = False
            for e in range(nk):
                ex, ey = known[e, 0], known[e, 1]
                if not math.sqrt((ex - px) * (ex - px) + (ey - py) * (ey - py)) > merge:
                    dup = True
                    break
            if not dup:
                known[nk, 0], known[nk, 1] = px, py
                nk += 1
    ks = sensed.shape[0]
    out = np.empty((nk + ks, 2))
    out[:nk] = known[:nk]
    out[nk:] = sensed
    if sectors > 0 and nk + ks > 0:
        return out[kept(out, q, rng, sectors)], nk
    return out, nk


__all__ = ["CIRCLE", "POLYGON", "cloud", "kept"]
