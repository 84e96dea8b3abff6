"""Planar obstacle geometry and the sensor model: closest points of circles and polygons.

A leaf module (numpy only): the control core, the daemon, the simulator, the drivers' fake lidar
and goal validation all use it, so there is one copy of the sensor geometry
(:func:`sense`, :func:`closest_all`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Circle:
    """A round obstacle.

    Attributes:
        center: ``(x, y)`` [m], world frame.
        radius: [m], > 0.
    """

    center: tuple[float, float]
    radius: float

    def closest_point(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Closest point of the obstacle to ``p`` (``p`` itself when inside) [m]."""
        return closest_many(self, np.asarray(p, dtype=float).reshape(1, 2))[0]

    def distance(self, p: NDArray[np.float64]) -> float:
        """Distance from ``p`` to the obstacle, 0 inside [m]."""
        c = np.asarray(self.center, dtype=float)
        return max(0.0, float(np.linalg.norm(np.asarray(p, dtype=float) - c)) - self.radius)


@dataclass(frozen=True)
class Polygon:
    """A polygonal obstacle (simple polygon, either orientation).

    Attributes:
        vertices: ``((x, y), ...)`` [m], world frame, at least 3.
    """

    vertices: tuple[tuple[float, float], ...]

    def _array(self) -> NDArray[np.float64]:
        return np.asarray(self.vertices, dtype=float)

    def contains(self, p: NDArray[np.float64]) -> bool:
        """Whether ``p`` lies inside the polygon (even-odd rule)."""
        v = self._array()
        x, y = float(p[0]), float(p[1])
        inside = False
        for k in range(len(v)):
            x1, y1 = v[k]
            x2, y2 = v[(k + 1) % len(v)]
            if (y1 > y) != (y2 > y):
                xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
                if x < xc:
                    inside = not inside
        return inside

    def closest_point(self, p: NDArray[np.float64]) -> NDArray[np.float64]:
        """Closest point of the polygon's boundary to ``p`` (``p`` itself when inside) [m]."""
        return closest_many(self, np.asarray(p, dtype=float).reshape(1, 2))[0]

    def distance(self, p: NDArray[np.float64]) -> float:
        """Distance from ``p`` to the polygon, 0 inside [m]."""
        return float(np.linalg.norm(self.closest_point(p) - np.asarray(p, dtype=float)))


Obstacle = Circle | Polygon


SENSOR_MERGE = 1e-3
"""Sensed points closer than this to one already reported are merged [m]."""
SMALL = 256
"""Pairs of points (obstacles x query points, candidates x query points) up to which the
sensor's functions work in scalars instead of arrays (the same results, to the bit)."""


def closest_many(obstacle: Obstacle, pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Closest point of ``obstacle`` to each of ``pts`` ``(k, 2)`` (the point itself inside) [m]."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    if isinstance(obstacle, Circle):
        c = np.asarray(obstacle.center, dtype=float)
        d = pts - c
        r = np.linalg.norm(d, axis=1)
        inside = r <= obstacle.radius
        scale = np.where(inside, 1.0, obstacle.radius / np.where(inside, 1.0, r))
        return np.asarray(np.where(inside[:, None], pts, c + d * scale[:, None]))
    v = np.asarray(obstacle.vertices, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a  # (e, 2)
    t = np.einsum("kej,ej->ke", pts[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("ej,ej->e", ab, ab), 1e-18
    )
    q = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]  # (k, e, 2)
    best = np.argmin(np.linalg.norm(q - pts[:, None, :], axis=2), axis=1)
    out = q[np.arange(len(pts)), best]
    # Even-odd inside test, as Polygon.contains.
    x, y = pts[:, 0:1], pts[:, 1:2]
    x1, y1, x2, y2 = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (y1 > y) != (y2 > y)
    dy = np.where(crosses, y2 - y1, 1.0)
    xc = x1 + (y - y1) * (x2 - x1) / dy
    inside = (np.sum(crosses & (x < xc), axis=1) % 2) == 1
    out[inside] = pts[inside]
    return np.asarray(out)


def closest_all(
    obstacles: list[Obstacle], pts: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest points ``(o, k, 2)`` and distances ``(o, k)`` of every obstacle to ``pts`` [m]."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    if not obstacles:
        return np.zeros((0, len(pts), 2)), np.zeros((0, len(pts)))
    if len(obstacles) * len(pts) <= SMALL:
        return _closest_all_small(obstacles, pts)
    cp = np.stack([closest_many(o, pts) for o in obstacles])
    return cp, np.linalg.norm(cp - pts[None], axis=2)


def _closest_all_small(
    obstacles: list[Obstacle], pts: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`closest_all` in scalars: the array version's operations, one pair at a time.

    For the daemon's every tick (a few obstacles, the offset points and the centroid), where a
    hundred numpy calls on two-element rows cost more than the arithmetic. The same operations
    in the same order (elementwise IEEE products, sums and square roots), so the same bits
    (``tests/test_geometry.py`` compares them).
    """
    ql = pts.tolist()
    cps: list[list[list[float]]] = []
    dists: list[list[float]] = []
    for o in obstacles:
        row = [_closest_circle(o, q) if isinstance(o, Circle) else _closest_polygon(o, q)
               for q in ql]
        cps.append(row)
        dists.append([math.sqrt((c[0] - q[0]) * (c[0] - q[0]) + (c[1] - q[1]) * (c[1] - q[1]))
                      for c, q in zip(row, ql, strict=True)])
    return np.array(cps, dtype=float).reshape(len(obstacles), len(ql), 2), np.array(
        dists, dtype=float
    ).reshape(len(obstacles), len(ql))


def _closest_circle(c: Circle, q: list[float]) -> list[float]:
    """The closest point of circle ``c`` to ``q`` (``q`` inside), as :func:`closest_many`."""
    cx, cy = float(c.center[0]), float(c.center[1])
    dx, dy = q[0] - cx, q[1] - cy
    r = math.sqrt(dx * dx + dy * dy)
    if r <= c.radius:
        return [q[0], q[1]]
    scale = c.radius / r
    return [cx + dx * scale, cy + dy * scale]


def _closest_polygon(poly: Polygon, q: list[float]) -> list[float]:
    """The closest boundary point of ``poly`` to ``q`` (``q`` inside), as :func:`closest_many`."""
    x, y = q
    v = poly.vertices
    best: list[float] = []
    best_d = math.inf
    inside = False
    for k in range(len(v)):
        ax, ay = float(v[k][0]), float(v[k][1])
        bx, by = float(v[(k + 1) % len(v)][0]), float(v[(k + 1) % len(v)][1])
        abx, aby = bx - ax, by - ay
        t = ((x - ax) * abx + (y - ay) * aby) / max(abx * abx + aby * aby, 1e-18)
        t = min(max(t, 0.0), 1.0)
        qx, qy = ax + t * abx, ay + t * aby
        d = math.sqrt((qx - x) * (qx - x) + (qy - y) * (qy - y))
        if d < best_d or not best:  # the first of equal distances, as argmin
            best_d, best = d, [qx, qy]
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            inside = not inside  # even-odd, as Polygon.contains
    return [x, y] if inside else best


def _merge(pts: NDArray[np.float64]) -> NDArray[np.float64]:
    # The same spot seen twice (e.g. by a robot on the line from the centroid to the obstacle)
    # is reported once: points within SENSOR_MERGE of an earlier one are dropped. (In scalars:
    # sqrt(dx * dx + dy * dy), the row norm of the array version, per pair kept.)
    pl = pts.tolist()
    keep = [0]
    for k in range(1, len(pl)):
        x, y = pl[k]
        if all(math.sqrt((pl[j][0] - x) * (pl[j][0] - x) + (pl[j][1] - y) * (pl[j][1] - y))
               > SENSOR_MERGE for j in keep):
            keep.append(k)
    return np.asarray(pts[keep])


def sensed(
    cp: NDArray[np.float64], dist: NDArray[np.float64], sensing_range: float
) -> NDArray[np.float64]:
    """Sensor points from :func:`closest_all`'s ``(o, q, 2)`` points and ``(o, q)`` distances.

    Query-major order (all obstacles of the first query point, then the next), only those within
    ``sensing_range`` [m] of their query point, a point within 1 mm of an earlier one dropped.
    Returns ``(k, 2)`` [m], possibly empty.
    """
    cpq = np.swapaxes(cp, 0, 1).reshape(-1, 2)
    ok = np.swapaxes(dist, 0, 1).reshape(-1) <= sensing_range
    if not ok.any():
        return np.zeros((0, 2))
    return _merge(cpq[ok])


def sense(
    obstacles: list[Obstacle], queries: NDArray[np.float64], sensing_range: float
) -> NDArray[np.float64]:
    """The ideal 2-D sensor: the closest point of every obstacle to every query point in range.

    The one sensor model of fleetd: the simulator and the daemon query it from each robot's
    offset point and from the formation centroid (the ``p_o`` and ``p_o_t`` of eq. 17), the fake
    driver's lidar from its robot's centre.

    Args:
        obstacles: the obstacles (world frame).
        queries: query points ``(q, 2)`` [m].
        sensing_range: a closest point farther than this from its query point is not sensed [m].

    Returns:
        ``(k, 2)`` world points [m], query-major, a point within 1 mm of an earlier one dropped;
        empty when nothing is in range.
    """
    if not obstacles:
        return np.zeros((0, 2))
    qs = np.asarray(queries, dtype=float).reshape(-1, 2)
    if len(obstacles) * len(qs) <= SMALL:
        return _sense_small(obstacles, qs.tolist(), sensing_range)
    cp, dist = closest_all(obstacles, qs)
    return sensed(cp, dist, sensing_range)


def _sense_small(
    obstacles: list[Obstacle], queries: list[list[float]], sensing_range: float
) -> NDArray[np.float64]:
    """:func:`sense` in one pass of scalars (query-major, in range, merged): the same bits."""
    kept: list[list[float]] = []
    for q in queries:
        qx, qy = q
        for o in obstacles:
            c = _closest_circle(o, q) if isinstance(o, Circle) else _closest_polygon(o, q)
            cx, cy = c
            if not math.sqrt((cx - qx) * (cx - qx) + (cy - qy) * (cy - qy)) <= sensing_range:
                continue  # (NaN: not sensed, as the arrays' mask)
            for k in kept:
                if not math.sqrt((k[0] - cx) * (k[0] - cx) + (k[1] - cy) * (k[1] - cy)) > (
                    SENSOR_MERGE
                ):
                    break  # the same spot as an earlier point (NaN too, as the arrays' min)
            else:
                kept.append(c)
    if not kept:
        return np.zeros((0, 2))
    return np.array(kept, dtype=float)


def clearance(obstacles: list[Obstacle], p: NDArray[np.float64]) -> float:
    """Distance from ``p`` to the nearest obstacle, ``inf`` when there is none [m]."""
    return min((o.distance(p) for o in obstacles), default=float("inf"))


def nearest_per_sector(
    points: NDArray[np.float64],
    queries: NDArray[np.float64],
    sensing_range: float,
    sectors: int,
    kernel: Callable[[Any, Any, float, int], Any] | None = None,
) -> NDArray[np.int64]:
    """Indices of the points kept when a dense cloud is reduced for the obstacle tasks.

    Around every query point the plane is cut into ``sectors`` equal angular sectors; in each,
    only the point nearest to the query point (within ``sensing_range``) is kept. An avoidance row
    ``n^T v >= -gain (d - d_s)`` can only bind for the nearest points of a direction, so the
    reduced cloud gives the obstacle tasks (eq. 17-20) the same constraints where they matter, in
    a number of rows bounded by ``sectors x queries`` whatever the scan density.

    Args:
        points: candidate points ``(k, 2)`` [m].
        queries: query points ``(q, 2)`` [m] (the offset points and the centroid).
        sensing_range: points farther than this from a query point are ignored for it [m].
        sectors: angular sectors per query point (>= 1).
        kernel: the same rule compiled (:func:`fleetd.geometry_kernels.kept`, the same
            indices), or None: computed here.

    Returns:
        Sorted unique indices into ``points``.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    qs = np.asarray(queries, dtype=float).reshape(-1, 2)
    if len(pts) == 0 or len(qs) == 0:
        return np.zeros(0, dtype=np.int64)
    if kernel is not None:
        return np.asarray(kernel(np.ascontiguousarray(pts), np.ascontiguousarray(qs),
                                 float(sensing_range), int(sectors)))
    if len(pts) * len(qs) <= SMALL:
        return _nearest_per_sector_small(pts, qs, sensing_range, sectors)
    # Cheap first cut: the box around the query points grown by the range.
    lo, hi = qs.min(axis=0) - sensing_range, qs.max(axis=0) + sensing_range
    cand = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
    if len(cand) == 0:
        return np.zeros(0, dtype=np.int64)
    diff = pts[cand][None, :, :] - qs[:, None, :]  # (q, c, 2)
    dist = np.hypot(diff[..., 0], diff[..., 1])  # (q, c)
    qi, ci = np.nonzero(dist <= sensing_range)
    if len(qi) == 0:
        return np.zeros(0, dtype=np.int64)
    d = dist[qi, ci]
    ang = np.arctan2(diff[qi, ci, 1], diff[qi, ci, 0])  # [-pi, pi]
    sector = np.minimum(((ang + np.pi) * (sectors / (2.0 * np.pi))).astype(np.int64), sectors - 1)
    key = qi.astype(np.int64) * sectors + sector
    # The nearest of each (query, sector) without sorting: the least distance per key, then the
    # points that reach it (ties keep both).
    best = np.full(len(qs) * sectors, np.inf)
    np.minimum.at(best, key, d)
    return np.unique(cand[ci[d <= best[key]]]).astype(np.int64)


def _nearest_per_sector_small(
    pts: NDArray[np.float64], qs: NDArray[np.float64], sensing_range: float, sectors: int
) -> NDArray[np.int64]:
    """:func:`nearest_per_sector` in scalars (the same box, distances, angles and ties)."""
    rng = sensing_range
    xs, ys = qs[:, 0].tolist(), qs[:, 1].tolist()
    lo_x, hi_x, lo_y, hi_y = min(xs) - rng, max(xs) + rng, min(ys) - rng, max(ys) + rng
    cand = [(i, p[0], p[1]) for i, p in enumerate(pts.tolist())
            if lo_x <= p[0] <= hi_x and lo_y <= p[1] <= hi_y]
    if not cand:
        return np.zeros(0, dtype=np.int64)
    dx = [px - qx for qx in xs for _i, px, _py in cand]  # query-major, as the arrays'
    dy = [py - qy for qy in ys for _i, _px, py in cand]
    dist = np.hypot(dx, dy).tolist()  # numpy's hypot (the C library's), as the array path
    per = sectors / (2.0 * math.pi)
    best: dict[int, float] = {}
    hits: list[tuple[int, int, float]] = []  # (key, candidate, distance)
    k = 0
    for qi in range(len(xs)):
        base = qi * sectors
        for i, _px, _py in cand:
            d = dist[k]
            if d <= rng:
                key = base + min(int((math.atan2(dy[k], dx[k]) + math.pi) * per), sectors - 1)
                hits.append((key, i, d))
                b = best.get(key)
                if b is None or d < b:
                    best[key] = d
            k += 1
    return np.array(sorted({i for key, i, d in hits if d <= best[key]}), dtype=np.int64)


def convex_hull(points: NDArray[np.float64]) -> list[int]:
    """Indices of the convex hull of ``points`` ``(k, 2)`` [m], counter-clockwise.

    Andrew's monotone chain; collinear points on an edge are dropped. Fewer than two indices
    for fewer than two distinct points (callers that draw an outline fall back to the points).
    """
    pts = np.asarray(points, dtype=float).tolist()
    idx = sorted(range(len(pts)), key=lambda i: (pts[i][0], pts[i][1]))

    def cross(o: int, a: int, b: int) -> float:
        return (pts[a][0] - pts[o][0]) * (pts[b][1] - pts[o][1]) - (
            pts[a][1] - pts[o][1]
        ) * (pts[b][0] - pts[o][0])

    lower: list[int] = []
    for i in idx:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], i) <= 1e-12:
            lower.pop()
        lower.append(i)
    upper: list[int] = []
    for i in reversed(idx):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], i) <= 1e-12:
            upper.pop()
        upper.append(i)
    return lower[:-1] + upper[:-1]
