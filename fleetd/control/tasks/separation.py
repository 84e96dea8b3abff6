"""Robots apart from each other and out of the payload's footprint (a job's individual phases).

Both keep points of the robots away from something. A robot's *body points* are its centre
(``s = 0``) and its offset point (``s = l``); a point ``q = c + s h(theta)`` on the robot's axis
moves with ``q' = (h h^T + (s / l) h_perp h_perp^T) p'`` for the offset-point velocity ``p'``
(eq. 5 solved for ``(v, omega)``), so its rows are linear in ``v`` like the paper's obstacle rows
(eq. 17-20): ``n^T q' >= -gain (d - d_s)``.

- :class:`RobotSeparation`: every pair of robots, every pair of their body points, at least the
  pair's separation apart [m] (one row per pair of points within ``sensing_range``; both robots'
  velocities in the row, so the HQP shares the avoidance between them).
- :class:`KeepOut`: the offset points of the robots that are asked to, at least ``safety``
  outside convex polygons (the payload's footprint at the pickup or the drop). Only the offset
  points, as the paper's obstacle rows: a row on the centre too stops a robot that drives along
  the polygon with its centre nearer than its offset point (it could not turn away first, a
  local minimum of the projection), so the polygon is drawn smaller than the payload instead
  (:func:`fleetd.control.docking.footprint`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fleetd.control.tasks.base import (
    Array,
    FleetState,
    InequalityTask,
    check_distance,
)
from fleetd.errors import ControlError

CENTRE_SHARE = 0.75
"""A robot's centre keeps this share of the pair's separation from the other robot [m/m]."""
_TINY = 1e-9
"""Below this distance [m] a direction is undefined; a fixed one is used (see the classes)."""


def body_points(state: FleetState) -> Array:
    """``(n, 2, 2)``: per robot its centre (``[:, 0]``) and its offset point (``[:, 1]``) [m]."""
    return np.stack([state.poses[:, :2], state.points], axis=1)


def body_jacobians(state: FleetState) -> Array:
    """``(n, 2, 2, 2)``: ``dq/dp'`` of the centre (``[:, 0]``) and the offset point (``[:, 1]``).

    The centre moves along its heading only: ``h h^T p'``; the offset point is ``p'`` itself.
    """
    cs = state.cs
    n = state.n
    out = np.zeros((n, 2, 2, 2))
    out[:, 0] = cs[:, :, None] * cs[:, None, :]
    out[:, 1] = np.eye(2)
    return out


class RobotSeparation(InequalityTask):
    """Keep every two robots' body points at least their pair's separation apart.

    Given per pair of robots (:meth:`set_separation`), the two offset points keep the whole
    separation and a centre keeps ``centre_share`` of it from the other robot's centre and
    offset point: the centre only moves along its heading, so a row on it can hold a robot
    whose way out is to turn first (the projection of the desired velocities onto the rows has
    no turn in it), and the smaller share lets the offset points' rows steer the robots round
    each other first. Or given per pair of body points.

    Args:
        gain: ``lambda`` [1/s] (``gains.obstacle_individual``).
        sensing_range: pairs of points farther apart than this give no row [m].
        centre_share: the share of the separation a centre keeps [m/m].

    Set the separations with :meth:`set_separation` (none by default: no rows). Points that
    coincide (``d < 1e-9`` m) are pushed apart along the x axis, deterministically.
    """

    name = "robot_separation"

    def __init__(
        self, gain: float, sensing_range: float, centre_share: float = CENTRE_SHARE
    ) -> None:
        super().__init__(gain)
        self.sensing_range = check_distance("sensing_range", sensing_range, strict=True)
        if not 0.0 < centre_share <= 1.0:
            raise ControlError(
                f"robot separation: centre_share must be in (0, 1], got {centre_share!r}"
            )
        self.centre_share = float(centre_share)
        self.separation: Array | None = None
        self._pairs: dict[int, tuple[NDArray[np.int64], ...]] = {}

    def set_separation(self, separation: Array | None) -> None:
        """The least distances [m], or None: none.

        ``(n, n)``: per pair of robots, their offset points' (their centres keep
        ``centre_share`` of it); ``(n, n, 2, 2)``: per pair and per pair of body points
        (``[i, j, a, b]``: robot ``i``'s point ``a`` and robot ``j``'s point ``b``, 0 the centre,
        1 the offset point), symmetric (``[i, j, a, b] == [j, i, b, a]``). 0: no row.

        Raises:
            ControlError: not such an array of finite distances >= 0, or not symmetric.
        """
        if separation is None:
            self.separation = None
            return
        s = np.asarray(separation, dtype=float)
        if s.ndim == 2 and s.shape[0] == s.shape[1]:
            share = np.array([[self.centre_share, self.centre_share],
                              [self.centre_share, 1.0]])
            s = s[:, :, None, None] * share
        if s.ndim != 4 or s.shape[0] != s.shape[1] or s.shape[2:] != (2, 2):
            raise ControlError(
                f"robot separation must be an (n, n) or (n, n, 2, 2) array, got {s.shape}"
            )
        sym = np.allclose(s, s.transpose(1, 0, 3, 2))
        if not (np.all(np.isfinite(s)) and np.all(s >= 0.0) and sym):
            raise ControlError("robot separation must be finite, >= 0 and symmetric [m]")
        self.separation = s.copy()

    def _geometry(
        self, state: FleetState
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64],
               Array, Array, Array]:
        key = (id(self), "geom")
        g = state.cache.get(key)
        if g is None:
            n = state.n
            sep = self.separation
            if sep is not None and sep.shape[:2] != (n, n):
                raise ControlError(f"robot separation: set for {len(sep)} robots, got {n}")
            q = body_points(state).reshape(2 * n, 2)  # row 2i + a: robot i, point a
            pairs = self._pairs.get(n)
            if pairs is None:
                i, j = np.triu_indices(2 * n, k=1)
                keep = i // 2 != j // 2
                pairs = (i[keep], j[keep], i[keep] // 2, j[keep] // 2)
                self._pairs[n] = pairs
            i, j, ri, rj = pairs
            diff = q[i] - q[j]
            dist = np.hypot(diff[:, 0], diff[:, 1])
            limit = np.zeros(len(i)) if sep is None else sep[ri, rj, i % 2, j % 2]
            near = (dist <= self.sensing_range) & (limit > 0.0)
            i, j, ri, rj = i[near], j[near], ri[near], rj[near]
            d, diff, limit = dist[near], diff[near], limit[near]
            unit = diff / np.where(d < _TINY, 1.0, d)[:, None]
            unit[d < _TINY] = (1.0, 0.0)
            g = (ri, i % 2, rj, j % 2, d, unit, limit)
            state.cache[key] = g
        return g

    def pairs(self, state: FleetState) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """``(robot i, robot j)`` of each row, two ``(k,)`` integer arrays (``i < j``)."""
        ri, _, rj, _, _, _, _ = self._geometry(state)
        return ri, rj

    def distances(self, state: FleetState) -> Array:
        """The distance of each row's two points ``(k,)`` [m]."""
        return self._geometry(state)[4]

    def compute_error(self, state: FleetState) -> Array:
        """``d - separation`` ``(k,)`` [m] (the centre's share where a centre is in the row)."""
        g = self._geometry(state)
        return g[4] - g[6]

    def compute_jacobian(self, state: FleetState) -> Array:
        """``(k, 2n)``: ``n^T J_a`` at robot ``i``, ``-n^T J_b`` at robot ``j``."""
        ri, ai, rj, aj, _, unit, _ = self._geometry(state)
        k, n = len(ri), state.n
        jac = np.zeros((k, n, 2))
        if k:
            jb = body_jacobians(state)
            rows = np.arange(k)
            jac[rows, ri] = np.einsum("kx,kxy->ky", unit, jb[ri, ai])
            jac[rows, rj] = -np.einsum("kx,kxy->ky", unit, jb[rj, aj])
        return jac.reshape(k, 2 * n)


def _convex_ccw(vertices: Array) -> Array:
    v = np.asarray(vertices, dtype=float)
    if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3 or not np.all(np.isfinite(v)):
        raise ControlError("keep-out polygon must be a finite (k >= 3, 2) array of vertices [m]")
    x, y = v[:, 0], v[:, 1]
    area = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    if abs(area) < 1e-12:
        raise ControlError("keep-out polygon must have a non-zero area")
    if area < 0.0:
        v = v[::-1]
    d = np.roll(v, -1, axis=0) - v
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    if np.any(cross < -1e-9):
        raise ControlError("keep-out polygon must be convex")
    return np.ascontiguousarray(v)


class ConvexPolygon:
    """A convex polygon's edges, kept for :func:`signed_distance` (vertices CCW [m])."""

    def __init__(self, vertices: Array) -> None:
        self.a = _convex_ccw(vertices)
        self.ab = np.roll(self.a, -1, axis=0) - self.a  # edge vectors (e, 2)
        self.len2 = np.einsum("ej,ej->e", self.ab, self.ab)
        self.outward = np.stack([self.ab[:, 1], -self.ab[:, 0]], axis=1) / np.sqrt(
            self.len2
        )[:, None]


def signed_distance(polygon: Array | ConvexPolygon, pts: Array) -> tuple[Array, Array]:
    """Signed distance ``(k,)`` [m] of ``pts`` ``(k, 2)`` to a convex polygon, and normals.

    Positive outside, negative inside; the normals ``(k, 2)`` point away from the polygon (the
    direction in which the distance grows). A point on the boundary gets the outward normal of
    its nearest edge. ``polygon``: CCW vertices ``(e, 2)`` [m] or a :class:`ConvexPolygon`.
    """
    poly = polygon if isinstance(polygon, ConvexPolygon) else ConvexPolygon(polygon)
    a, ab, outward = poly.a, poly.ab, poly.outward
    rel = pts[:, None, :] - a[None]  # (k, e, 2)
    t = np.clip(np.einsum("kej,ej->ke", rel, ab) / poly.len2, 0.0, 1.0)
    cp = a[None] + t[..., None] * ab[None]
    gap = pts[:, None, :] - cp
    dist = np.hypot(gap[..., 0], gap[..., 1])  # (k, e)
    e = np.argmin(dist, axis=1)
    rows = np.arange(len(pts))
    d = dist[rows, e]
    inside = np.all(np.einsum("kej,ej->ke", rel, outward) <= 0.0, axis=1)
    vec = gap[rows, e]
    unit = np.where(
        (d > _TINY)[:, None], vec / np.where(d > _TINY, d, 1.0)[:, None], outward[e]
    )
    unit = np.where(inside[:, None] & (d > _TINY)[:, None], -unit, unit)
    return np.where(inside, -d, d), unit


class KeepOut(InequalityTask):
    """Keep the offset points of chosen robots at least ``safety`` outside convex polygons.

    Args:
        safety: least distance of an offset point to a polygon [m] (``safety.individual``).
        gain: ``lambda`` [1/s] (``gains.obstacle_individual``).
        sensing_range: points farther than this from a polygon give no row [m].

    Set the polygons with :meth:`set_polygons` and which robots keep out with
    :meth:`set_active` (none by default: no rows).
    """

    name = "keep_out"

    def __init__(self, safety: float, gain: float, sensing_range: float) -> None:
        super().__init__(gain)
        self.safety = check_distance("keep-out safety", safety)
        self.sensing_range = check_distance("sensing_range", sensing_range, strict=True)
        self.polygons: tuple[ConvexPolygon, ...] = ()
        self.active: NDArray[np.bool_] | None = None

    def set_polygons(self, polygons: Sequence[Array]) -> None:
        """The convex polygons ``[(k, 2), ...]`` [m] to keep out of (either orientation).

        Raises:
            ControlError: a polygon that is not finite, convex, of 3 or more vertices.
        """
        self.polygons = tuple(ConvexPolygon(p) for p in polygons)

    def set_active(self, active: NDArray[np.bool_] | None) -> None:
        """Which robots keep out ``(n,)``; None: none."""
        self.active = None if active is None else np.asarray(active, dtype=bool).copy()

    def _geometry(self, state: FleetState) -> tuple[NDArray[np.int64], Array, Array]:
        key = (id(self), "geom")
        g = state.cache.get(key)
        if g is None:
            n = state.n
            act = self.active
            if act is not None and act.shape != (n,):
                raise ControlError(f"keep-out: active set for {len(act)} robots, got {n}")
            robot = np.zeros(0, dtype=np.int64)
            d, unit = np.zeros(0), np.zeros((0, 2))
            idx = np.zeros(0, dtype=np.int64) if act is None else np.flatnonzero(act)
            if len(idx) and self.polygons:
                q = state.points[idx]
                rs, ds, us = [], [], []
                for poly in self.polygons:
                    sd, un = signed_distance(poly, q)
                    near = sd <= self.sensing_range
                    rs.append(idx[near])
                    ds.append(sd[near])
                    us.append(un[near])
                robot, d, unit = np.concatenate(rs), np.concatenate(ds), np.concatenate(us)
            g = (robot, d, unit)
            state.cache[key] = g
        return g

    def robots(self, state: FleetState) -> NDArray[np.int64]:
        """The robot of each row ``(k,)``."""
        return self._geometry(state)[0]

    def distances(self, state: FleetState) -> Array:
        """Signed distance of each row's point to its polygon ``(k,)`` [m] (negative inside)."""
        return self._geometry(state)[1]

    def compute_error(self, state: FleetState) -> Array:
        """``d - safety`` ``(k,)`` [m]."""
        return self._geometry(state)[1] - self.safety

    def compute_jacobian(self, state: FleetState) -> Array:
        """``(k, 2n)``: ``n^T`` at the row's robot."""
        robot, _, unit = self._geometry(state)
        k, n = len(robot), state.n
        jac = np.zeros((k, n, 2))
        jac[np.arange(k), robot] = unit
        return jac.reshape(k, 2 * n)


__all__ = [
    "ConvexPolygon",
    "KeepOut",
    "RobotSeparation",
    "body_jacobians",
    "body_points",
    "signed_distance",
]
