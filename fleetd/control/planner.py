"""The team's path: the centroid's shortest path around the inflated map, as waypoints.

Pure (numpy, no I/O, no clocks). ``planner: visibility`` (``docs/control.md``); with a site map
(``map:``, issue 21) :meth:`TeamPlanner.from_config` returns the grid planner of
:mod:`fleetd.control.gridplan` instead (same interface, :class:`Planner`), and
:class:`GoalCheck` is the map's refusal of goals (the daemon's goal gate, the simulator). Without
a map:

1. **Inflate.** Every obstacle grows by ``safety.team + planning.margin`` (the centroid's
   clearance plus a margin) and is approximated from outside by convex polygons: a circle by
   the circumscribed regular polygon of ``planning.circle_sides`` sides, a convex polygon by the
   hull of such polygons around its vertices (round corners), a non-convex one (a U, an L) edge
   by edge (one hull per edge). A path outside these polygons keeps the centroid at least
   ``safety.team + margin`` from every obstacle.
2. **Search.** The shortest path among polygons bends only at their vertices, so it is the
   shortest path on the visibility graph of the start, the goal and the free polygon vertices
   (those inside no other polygon). Only the edges tangent to their polygons at both ends can
   be on it (the reduced visibility graph). For the configured map that graph is built once,
   with the planner (tangency of all node pairs in one array operation, then the visibility
   of the tangent pairs against every polygon in one vectorised test); a query then only
   connects its start and goal to the nodes (one vectorised test) and runs A* (heap, the
   straight-line distance to the goal) over the graph's adjacency lists.
3. **Headings.** The path's vertices become waypoints ``(x, y, theta)``: the heading goes from
   the start heading to the goal heading the short way round, in proportion to the distance
   travelled along the path (no waypoint asks the team to turn more than the goal does, and
   none makes it spin). When the straight line is free the plan is the goal alone: the
   controller gets exactly the goal it would get without a planner.

A start or goal inside an inflated obstacle: the goal is refused when closer than
``safety.team`` to an obstacle (the daemon's goal check); the start is never refused for its
distance (a fleet that stopped at its safety distance, or was started near a wall, can still
take a goal that leads away), only when it lies inside an obstacle or too close to one to be
drawn apart from it; the segments leaving such a point are checked against the obstacle grown
only to the point's own distance, so a path never leads closer to it. No path, or a refused
start or goal, raises :class:`~fleetd.errors.PlanningError` with the reason.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from fleetd.errors import ControlError, PlanningError
from fleetd.geometry import Circle, Obstacle, Polygon

if TYPE_CHECKING:
    from fleetd.config import FleetConfig, Workspace
    from fleetd.gridmap import GridMap

Array = NDArray[np.float64]
Waypoint = tuple[float, float, float]

TOL = 1e-7
"""Distance within which a point counts as on a polygon's boundary, not inside it [m]."""
COARSE_SIDES = 8
"""Sides of the polygons circumscribing sensed obstacle points (:meth:`TeamPlanner.with_points`;
8: 8 % larger than the circle)."""


def _wrap(a: float) -> float:
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w <= -math.pi else w


def _hull(points: Array) -> Array:
    """Convex hull ``(h, 2)`` of ``points``, counter-clockwise (monotone chain)."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        return np.asarray(pts, dtype=float)

    def half(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while len(out) >= 2:
                (ox, oy), (ax, ay) = out[-2], out[-1]
                if (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) > 1e-12:
                    break
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(pts[::-1])
    return np.asarray(lower[:-1] + upper[:-1], dtype=float)


def _ngon(center: Array, radius: float, sides: int) -> Array:
    """The regular polygon circumscribing the circle ``(center, radius)`` ``(sides, 2)`` [m]."""
    a = 2.0 * math.pi * (np.arange(sides) + 0.5) / sides
    r = radius / math.cos(math.pi / sides)
    return np.asarray(center, dtype=float) + r * np.column_stack([np.cos(a), np.sin(a)])


def _cross(a: Array, b: Array) -> Array:
    """The z of ``a x b``, row by row (broadcast) [m^2]."""
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])


def _is_convex(v: Array) -> bool:
    d = np.roll(v, -1, axis=0) - v
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool(np.all(cross >= -1e-12) or np.all(cross <= 1e-12))


@dataclass(frozen=True)
class _Part:
    """One convex piece of an obstacle, grown and approximated from outside.

    The core is a circle's centre, a convex polygon's vertices, or one edge of a non-convex one.
    """

    obstacle: int
    core: Array  # (k, 2) [m]
    base: float  # radius of the core itself (a circle's), 0 for polygons [m]
    sides: int = 0  # sides of its circumscribed polygons; 0 = the planner's

    def polygon(self, grow: float, sides: int) -> Array:
        """The convex polygon containing every point within ``base + grow`` of the core."""
        sides = self.sides or sides
        if len(self.core) == 1:
            return _ngon(self.core[0], self.base + grow, sides)
        if grow <= 0.0:
            return _hull(self.core)
        return _hull(np.vstack([_ngon(c, grow, sides) for c in self.core]))

    def distance(self, p: Array) -> float:
        """Distance of ``p`` to the core grown by ``base`` (the obstacle's part) [m]."""
        if len(self.core) == 1:
            return max(0.0, float(np.hypot(*(p - self.core[0]))) - self.base)
        if len(self.core) == 2:
            a, b = self.core
            ab = b - a
            t = float(np.clip(np.dot(p - a, ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0))
            return float(np.hypot(*(p - a - t * ab)))
        poly = Polygon(vertices=tuple((float(x), float(y)) for x, y in self.core))
        return poly.distance(p)


class _Pieces:
    """Padded arrays of convex CCW polygons, for vectorised point and segment tests."""

    def __init__(self, polys: Sequence[Array]) -> None:
        e = max((len(p) for p in polys), default=1)
        m = len(polys)
        self.a = np.zeros((m, e, 2))  # edge starts
        self.d = np.zeros((m, e, 2))  # edge vectors
        self.valid = np.zeros((m, e), dtype=bool)
        self.lo = np.zeros((m, 2))
        self.hi = np.zeros((m, 2))
        for k, p in enumerate(polys):
            q = len(p)
            self.a[k, :q] = p
            self.d[k, :q] = np.roll(p, -1, axis=0) - p
            self.valid[k, :q] = True
            self.lo[k], self.hi[k] = p.min(axis=0), p.max(axis=0)
        self.tol = TOL * np.hypot(self.d[..., 0], self.d[..., 1])  # (m, e)
        self.changed: frozenset[int] = frozenset()  # pieces replaced (an end's own)
        self._circles()

    def _circles(self, rows: int | None = None) -> None:
        """Bounding circles of the pieces (the fast rejection of far segments), edge normals.

        ``rows``: recompute only that piece's (the others are copies, already right).
        """
        if rows is None:
            m, e = self.valid.shape
            self.nrm, self.off = np.zeros((m, e, 2)), np.zeros((m, e))
            self.center, self.radius = np.zeros((m, 2)), np.zeros(m)
        sl = slice(None) if rows is None else slice(rows, rows + 1)
        a, d, valid, lo, hi = self.a[sl], self.d[sl], self.valid[sl], self.lo[sl], self.hi[sl]
        nrm = np.stack([-d[..., 1], d[..., 0]], axis=-1)  # (m, e, 2)
        self.nrm[sl] = nrm
        self.off[sl] = np.einsum("mej,mej->me", nrm, a) + self.tol[sl]  # (m, e)
        finite = np.isfinite(lo[:, :1])
        center = np.where(finite, 0.5 * (np.where(finite, lo, 0.0)
                                         + np.where(finite, hi, 0.0)), 0.0)  # (m, 2)
        rel = a - center[:, None, :]
        r = np.where(valid, np.hypot(rel[..., 0], rel[..., 1]), 0.0).max(axis=1, initial=0.0)
        self.center[sl] = center
        self.radius[sl] = np.where(np.isfinite(lo[:, 0]), r + 1e-9, -np.inf)

    def __len__(self) -> int:
        return len(self.a)

    def replaced(self, index: int, poly: Array | None) -> _Pieces:
        """A copy with piece ``index`` replaced by ``poly`` (None: removed, never blocks)."""
        out = object.__new__(_Pieces)
        out.a, out.d, out.valid = self.a.copy(), self.d.copy(), self.valid.copy()
        out.lo, out.hi, out.tol = self.lo.copy(), self.hi.copy(), self.tol.copy()
        out.nrm, out.off = self.nrm.copy(), self.off.copy()
        out.center, out.radius = self.center.copy(), self.radius.copy()
        out.changed = self.changed | {index}
        e = self.a.shape[1]
        if poly is None or len(poly) > e or len(poly) < 3:
            out.valid[index] = True  # an empty intersection: lo > hi below
            out.lo[index], out.hi[index] = (np.inf, np.inf), (-np.inf, -np.inf)
            out._circles(index)
            return out
        q = len(poly)
        out.a[index], out.d[index] = 0.0, 0.0
        out.a[index, :q] = poly
        out.d[index, :q] = np.roll(poly, -1, axis=0) - poly
        out.valid[index] = False
        out.valid[index, :q] = True
        out.lo[index], out.hi[index] = poly.min(axis=0), poly.max(axis=0)
        out.tol[index] = TOL * np.hypot(out.d[index, :, 0], out.d[index, :, 1])
        out._circles(index)
        return out

    def inside(self, pts: Array) -> NDArray[np.bool_]:
        """``(k, m)``: point ``k`` strictly inside piece ``m`` (farther than TOL from its edges)."""
        out = np.zeros((len(pts), len(self)), dtype=bool)
        rel_c = pts[:, None, :] - self.center[None]
        ki, mi = np.nonzero(np.hypot(rel_c[..., 0], rel_c[..., 1]) < self.radius[None])
        if len(ki):
            rel = pts[ki][:, None, :] - self.a[mi]  # (q, e, 2)
            cross = self.d[mi, :, 0] * rel[..., 1] - self.d[mi, :, 1] * rel[..., 0]
            ok = (cross > self.tol[mi]) | ~self.valid[mi]
            out[ki, mi] = np.all(ok, axis=1)
        return out

    def blocked(self, p0: Array, p1: Array) -> NDArray[np.bool_]:
        """``(k,)``: segment ``p0[k] -> p1[k]`` passes through the interior of some piece."""
        k = len(p1)
        out = np.zeros(k, dtype=bool)
        if k == 0 or len(self) == 0:
            return out
        p0 = np.broadcast_to(p0, p1.shape)
        # Far pieces first: the segment's bounding box misses the piece's (strictly: a piece
        # lies within its box, so a segment outside the open box cannot enter its interior),
        # then the segment misses the piece's bounding circle.
        lo, hi = np.minimum(p0, p1), np.maximum(p0, p1)
        near = (lo[:, None, 0] < self.hi[None, :, 0]) & (hi[:, None, 0] > self.lo[None, :, 0])
        near &= (lo[:, None, 1] < self.hi[None, :, 1]) & (hi[:, None, 1] > self.lo[None, :, 1])
        si, pi = np.nonzero(near)
        if not len(si):
            return out
        s0 = p0[si]
        seg = p1[si] - s0  # (q, 2)
        rel_c = self.center[pi] - s0
        ll = np.maximum(seg[:, 0] ** 2 + seg[:, 1] ** 2, 1e-300)
        t_c = np.clip((rel_c[:, 0] * seg[:, 0] + rel_c[:, 1] * seg[:, 1]) / ll, 0.0, 1.0)
        gx, gy = rel_c[:, 0] - t_c * seg[:, 0], rel_c[:, 1] - t_c * seg[:, 1]
        close = gx * gx + gy * gy < self.radius[pi] ** 2
        si, pi, s0, seg = si[close], pi[close], s0[close], seg[close]
        if not len(si):
            return out
        # cross(d, x - a) = nrm . x - off with nrm = (-d_y, d_x), off = nrm . a (+ tol)
        nrm, valid = self.nrm[pi], self.valid[pi]  # (q, e, 2), (q, e)
        alpha = nrm[..., 0] * s0[:, None, 0] + nrm[..., 1] * s0[:, None, 1] - self.off[pi]
        beta = nrm[..., 0] * seg[:, None, 0] + nrm[..., 1] * seg[:, None, 1]  # alpha > 0: in
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -alpha / beta
        pos, neg = (beta > 1e-15) & valid, (beta < -1e-15) & valid
        lower = np.max(np.where(pos, t, 0.0), axis=1, initial=0.0)
        upper = np.min(np.where(neg, t, 1.0), axis=1, initial=1.0)
        flat = valid & ~pos & ~neg & (alpha <= 0.0)  # parallel to an edge, on its outer side
        hit = (upper - lower > 1e-9) & ~np.any(flat, axis=1)
        out[si[hit]] = True
        return out


class Planner(Protocol):
    """What the daemon and the simulator use of a planner.

    :class:`TeamPlanner`, or :class:`~fleetd.control.gridplan.GridPlanner` on a map.
    """

    def plan(self, start: Sequence[float], goals: Sequence[Sequence[float]]) -> Plan:
        """The plan from ``start`` ``(x, y, theta)`` through ``goals``."""
        ...

    def path(self, start: Sequence[float], goal: Sequence[float]) -> Array:
        """The centroid's path ``(k, 2)`` [m]."""
        ...

    def with_points(self, points: Array, radius: float) -> Planner:
        """The same map plus sensed points of ``radius`` [m]."""
        ...


@dataclass(frozen=True)
class Plan:
    """A planned centroid path and the waypoints that follow it.

    Attributes:
        path: ``(k, 2)`` the path's vertices from the start to the last goal [m].
        waypoints: ``path[1:]`` with headings ``(x [m], y [m], theta [rad])``: the controller's
            goal (the last is the goal itself).
        legs: for each waypoint, the index of the requested goal (waypoint) it leads to.
        length: the path's length [m].
        direct: every leg is the straight line (the plan is the requested goal itself).
    """

    path: Array
    waypoints: tuple[Waypoint, ...]
    legs: tuple[int, ...]
    length: float
    direct: bool

    def as_dict(self) -> dict[str, Any]:
        """The plan as JSON-ready data.

        ``path`` [[x, y], ...] [m], ``waypoints`` [[x, y, theta_deg], ...], ``length_m``,
        ``direct``.
        """
        return {
            "path": [[round(float(x), 4), round(float(y), 4)] for x, y in self.path],
            "waypoints": [
                [round(x, 4), round(y, 4), round(math.degrees(t), 3)] for x, y, t in self.waypoints
            ],
            "length_m": round(self.length, 4),
            "direct": self.direct,
        }


class TeamPlanner:
    """Plans the centroid's path over a map of obstacles (``planner: visibility``).

    Args:
        obstacles: the map (:class:`~fleetd.geometry.Circle`, :class:`~fleetd.geometry.Polygon`).
        clearance: the centroid's safety distance ``safety.team`` [m].
        margin: added to ``clearance`` for planning (``planning.margin``) [m].
        sides: sides of the polygon circumscribing each inflated circle (``circle_sides``).
        coarse: the obstacles from index ``coarse`` on (when > 0) are circles drawn with
            :data:`COARSE_SIDES` sides (sensed points at a replan: many small circles).

    Raises:
        PlanningError: a bad argument.
    """

    def __init__(
        self,
        obstacles: Sequence[Obstacle],
        clearance: float,
        margin: float,
        sides: int = 16,
        coarse: int = 0,
    ) -> None:
        if not (math.isfinite(clearance) and clearance >= 0.0):
            raise PlanningError(f"planner: clearance must be >= 0 [m], got {clearance!r}")
        if not (math.isfinite(margin) and margin >= 0.0):
            raise PlanningError(f"planner: margin must be >= 0 [m], got {margin!r}")
        if int(sides) < 6:
            raise PlanningError(f"planner: circle sides must be >= 6, got {sides!r}")
        self.obstacles = list(obstacles)
        self.clearance, self.margin, self.sides = float(clearance), float(margin), int(sides)
        self.grow = self.clearance + self.margin
        parts: list[_Part] = []
        self._solids: list[Polygon] = []  # non-convex polygons: their interiors block nodes
        self.coarse = int(coarse)
        for k, o in enumerate(self.obstacles):
            if isinstance(o, Circle):
                few = COARSE_SIDES if 0 < self.coarse <= k else 0
                parts.append(_Part(k, np.array([o.center], dtype=float), float(o.radius), few))
                continue
            v = np.asarray(o.vertices, dtype=float)
            if _is_convex(v):
                parts.append(_Part(k, v, 0.0))
            else:
                self._solids.append(o)
                for i in range(len(v)):
                    parts.append(_Part(k, np.vstack([v[i], v[(i + 1) % len(v)]]), 0.0))
        self._parts = parts
        # bounding boxes of the polygons, for the inside-an-obstacle check
        polygons = [(k, o) for k, o in enumerate(self.obstacles) if isinstance(o, Polygon)]
        self._box_ids = [k for k, _ in polygons]
        verts = [np.asarray(o.vertices, dtype=float) for _, o in polygons]
        self._box_lo = np.array([v.min(axis=0) for v in verts]).reshape(-1, 2)
        self._box_hi = np.array([v.max(axis=0) for v in verts]).reshape(-1, 2)
        polys = [p.polygon(self.grow, self.sides) for p in parts]
        self._pieces = _Pieces(polys)
        nodes, piece, prev, nxt = [], [], [], []
        for k, poly in enumerate(polys):
            nodes.append(poly)
            piece += [k] * len(poly)
            prev.append(np.roll(poly, 1, axis=0))
            nxt.append(np.roll(poly, -1, axis=0))
        if nodes:
            pts = np.vstack(nodes)
            prv, nx = np.vstack(prev), np.vstack(nxt)
            free = ~np.any(self._pieces.inside(pts), axis=1)
            for solid in self._solids:
                free &= np.array([not solid.contains(p) for p in pts])
            self._nodes = pts[free]
            self._to_prev, self._to_next = prv[free] - pts[free], nx[free] - pts[free]
            self._node_piece = np.asarray(piece)[free]
        else:
            self._nodes = self._to_prev = self._to_next = np.zeros((0, 2))
            self._node_piece = np.zeros(0, dtype=int)
        self._adj = self._graph()

    def _graph(self) -> list[list[tuple[int, float]]]:
        """The reduced visibility graph: each node's visible tangent neighbours and distances.

        ``tangent[i, j]``: the line through nodes ``i`` and ``j`` leaves both their polygons on
        one side (the shortest path uses no other node-to-node edge); every tangent pair is then
        checked for visibility, in one vectorised test.
        """
        n = len(self._nodes)
        self._lin_prev = self._lin_next = np.zeros((0, 3))
        if not n:
            return []
        x, tp, tn = self._nodes, self._to_prev, self._to_next
        self._lin_prev = np.column_stack([tp[:, 1], -tp[:, 0], -_cross(x, tp)])  # (n, 3)
        self._lin_next = np.column_stack([tn[:, 1], -tn[:, 0], -_cross(x, tn)])
        tangent = self._tangent_from(self._nodes)
        tangent &= tangent.T
        i, j = np.nonzero(tangent)
        i, j = i[i < j], j[i < j]
        ok = np.zeros(len(i), dtype=bool)
        for c in range(0, len(i), 4096):  # bounded temporaries: (chunk, pieces, 2)
            sl = slice(c, c + 4096)
            ok[sl] = ~self._pieces.blocked(self._nodes[i[sl]], self._nodes[j[sl]])
        i, j = i[ok], j[ok]
        w = np.hypot(*(self._nodes[j] - self._nodes[i]).T)
        adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
        for a, b, c in zip(i.tolist(), j.tolist(), w.tolist(), strict=True):
            adj[a].append((b, c))
            adj[b].append((a, c))
        return adj

    def _tangent_from(self, pts: Array) -> NDArray[np.bool_]:
        """``(n, k)``: the line from node ``i`` to point ``pts[k]`` is tangent at node ``i``.

        ``cross(p - x_i, t_i) = p_x t_iy - p_y t_ix - (x_ix t_iy - x_iy t_ix)`` for ``t_i`` the
        node's edges to its polygon's previous and next vertices; tangent when both have the
        same sign (or one is zero).
        """
        x, y = pts[:, 0], pts[:, 1]  # elementwise, in place (no BLAS threads)
        lp, ln = self._lin_prev, self._lin_next
        cp = np.multiply.outer(lp[:, 0], x)  # (n, k)
        cp += np.multiply.outer(lp[:, 1], y)
        cp += lp[:, 2:]
        cn = np.multiply.outer(ln[:, 0], x)
        cn += np.multiply.outer(ln[:, 1], y)
        cn += ln[:, 2:]
        cp *= cn
        return np.asarray(cp >= -1e-9)

    @classmethod
    def from_config(cls, config: FleetConfig) -> Planner:
        """The planner of ``config``: its obstacles, ``safety.team`` and ``planning``.

        With a ``map`` (issue 21), the grid planner of that map and the obstacles
        (:class:`~fleetd.control.gridplan.GridPlanner`, same interface), else a TeamPlanner.

        Raises:
            ConfigError: the map cannot be read.
        """
        pc = config.planning
        grid = config.grid_map()
        if grid is not None:
            from fleetd.control.gridplan import GridPlanner

            shape = np.asarray(config.formation.shape, dtype=float)
            return GridPlanner(grid, config.obstacle_shapes(), config.safety.team, pc.margin,
                               config.safety.individual, shape - shape.mean(axis=0))
        return cls(config.obstacle_shapes(), config.safety.team, pc.margin, pc.circle_sides)

    def with_points(self, points: Array, radius: float) -> TeamPlanner:
        """This map plus a circle of ``radius`` [m] around each point ``(k, 2)`` [m].

        The points' circles are drawn with :data:`COARSE_SIDES` sides (a sensed wall is many
        overlapping circles: fewer vertices keep the search fast).
        """
        extra = [Circle(center=(float(x), float(y)), radius=float(radius)) for x, y in points]
        first = self.coarse or len(self.obstacles)
        return TeamPlanner(
            [*self.obstacles, *extra], self.clearance, self.margin, self.sides, first
        )

    @property
    def nodes(self) -> Array:
        """The free vertices of the inflated polygons ``(k, 2)`` [m] (the graph's nodes)."""
        return self._nodes

    def inflated(self) -> list[Array]:
        """The inflated convex polygons ``[(k, 2), ...]`` [m], counter-clockwise."""
        return [p.polygon(self.grow, self.sides) for p in self._parts]

    def blocked(self, p0: Array, p1: Array) -> NDArray[np.bool_]:
        """``(k,)``: segment ``p0 -> p1[k]`` [m] enters an inflated obstacle."""
        return self._pieces.blocked(np.asarray(p0, dtype=float), np.asarray(p1, dtype=float))

    # -- endpoints ----------------------------------------------------------------------------

    def _endpoint(self, p: Array, what: str, least: float, base: _Pieces) -> _Pieces:
        """The pieces that segments from ``p`` are checked against; refuses a ``p`` too close.

        ``p`` is refused when closer than ``least`` [m] to an obstacle.

        A piece of ``base`` that contains ``p`` is replaced by the same part grown only to
        ``p``'s own distance (so ``p`` lies outside it), or dropped when that is nothing.
        """
        in_box = np.all((p >= self._box_lo) & (p <= self._box_hi), axis=1)
        for k in (self._box_ids[b] for b in np.flatnonzero(in_box).tolist()):
            solid = self.obstacles[k]
            assert isinstance(solid, Polygon)
            if solid.contains(p):
                raise PlanningError(f"the {what} ({p[0]:g}, {p[1]:g}) lies inside obstacle {k}")
        pieces = base
        if not len(pieces):
            return pieces
        inside = np.flatnonzero(base.inside(p[None, :])[0])
        for j in inside.tolist():
            part = self._parts[j]
            d = part.distance(p)
            if d < least:
                raise PlanningError(
                    f"the {what} ({p[0]:g}, {p[1]:g}) is {d:.2f} m from obstacle {part.obstacle}, "
                    f"closer than {least:.2f} m"
                    + (" (safety.team)" if what == "goal" else " (safety.team - margin)")
                )
            # Grow this piece only to p's own distance (its polygon stays within it).
            grow = (part.base + d - 1e-6) * math.cos(math.pi / (part.sides or self.sides))
            grow -= part.base
            poly = part.polygon(grow, self.sides) if grow > 0.0 else None
            if poly is not None and (len(poly) < 3 or _Pieces([poly]).inside(p[None, :])[0, 0]):
                poly = None
            if poly is None and what == "start":  # dropping the piece would ignore the obstacle
                raise PlanningError(
                    f"the {what} ({p[0]:g}, {p[1]:g}) is {d:.2f} m from obstacle "
                    f"{part.obstacle}: too close to plan from (move the fleet away first)"
                )
            pieces = pieces.replaced(j, poly)
        return pieces

    def _ends(self, s: Array, g: Array, base: _Pieces) -> tuple[_Pieces, _Pieces, _Pieces]:
        """Pieces for segments from the start, into the goal, and the start-goal segment."""
        from_s = self._endpoint(s, "start", 0.0, base)  # refused only inside (issue 20)
        from_g = self._endpoint(g, "goal", self.clearance, base)
        both = from_s if from_g is base else from_g
        if from_s is not base and from_g is not base:
            both = _merge(from_s, from_g, base)
        return from_s, from_g, both

    # -- search -------------------------------------------------------------------------------

    def path(self, start: Sequence[float], goal: Sequence[float]) -> Array:
        """The shortest path ``(k, 2)`` [m] from ``start`` to ``goal`` (centroid positions [m]).

        Raises:
            PlanningError: the start or the goal is refused, or no path exists.
        """
        s = np.asarray(start[:2], dtype=float)
        g = np.asarray(goal[:2], dtype=float)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(g))):
            raise PlanningError("planner: start and goal must be finite [m]")
        from_s, from_g, direct = self._ends(s, g, self._pieces)
        n = len(self._nodes)
        si, gi = n, n + 1
        # Edges from the start and into the goal: tangent at the node (except at the nodes of
        # a piece replaced for that end: the end lies inside that piece's inflated polygon and
        # leaves through it), then visible from that end's side (its pieces). Segments checked
        # against the same pieces go in one call.
        tangent = self._tangent_from(np.vstack([s, g])) if n else np.zeros((0, 2), dtype=bool)
        cand = []
        for k, pieces in enumerate((from_s, from_g)):
            ok = tangent[:, k]
            if pieces.changed:
                ok = ok | np.isin(self._node_piece, list(pieces.changed))
            cand.append(np.flatnonzero(ok))
        groups: dict[int, list[tuple[int, Array, Array]]] = {}
        for k, (p, pieces, idx) in enumerate(
            ((s, from_s, cand[0]), (g, from_g, cand[1]), (s, direct, None))
        ):
            ends_of = g[None, :] if idx is None else self._nodes[idx]
            groups.setdefault(id(pieces), []).append((k, np.broadcast_to(p, ends_of.shape),
                                                      ends_of))
        free: list[NDArray[np.bool_]] = [np.zeros(0, dtype=bool)] * 3
        by_id = {id(x): x for x in (from_s, from_g, direct)}
        for key, segs in groups.items():
            p0 = np.vstack([a for _, a, _ in segs])
            p1 = np.vstack([b for _, _, b in segs])
            hit = by_id[key].blocked(p0, p1)
            at = 0
            for k, _, b in segs:
                free[k] = ~hit[at: at + len(b)]
                at += len(b)
        if free[2][0]:
            return np.vstack([s, g])
        ends: list[list[tuple[int, float]]] = []
        for k, p in enumerate((s, g)):
            idx = cand[k][free[k]]
            w = np.hypot(*(self._nodes[idx] - p).T) if len(idx) else np.zeros(0)
            ends.append(list(zip(idx.tolist(), w.tolist(), strict=True)))
        into_goal = dict(ends[1])
        if not into_goal:
            cost_g = math.inf
        else:
            cost_g, parent = self._search(g, ends[0], into_goal)
        if math.isfinite(cost_g):
            chain = [gi]
            while chain[-1] != si:
                chain.append(parent[chain[-1]])
            nodes = np.vstack([self._nodes, s, g])
            return np.asarray(nodes[chain[::-1]], dtype=float)
        raise PlanningError(
            f"no path from ({s[0]:g}, {s[1]:g}) to ({g[0]:g}, {g[1]:g}) that keeps the "
            f"centroid {self.grow:g} m (safety.team + planning.margin) from every obstacle"
        )

    def _search(
        self, g: Array, from_start: list[tuple[int, float]], into_goal: dict[int, float]
    ) -> tuple[float, dict[int, int]]:
        """A* from the start (node ``n``) to the goal (node ``n + 1``) over the graph.

        The heuristic is the straight-line distance to the goal (consistent: once the least
        estimate left is no less than the best path into the goal found, that path is the
        shortest). Returns the goal's cost [m] (inf: no path) and each reached node's parent.
        """
        n = len(self._nodes)
        si, gi = n, n + 1
        h = np.hypot(*(self._nodes - g).T).tolist()
        cost: dict[int, float] = {}
        parent: dict[int, int] = {}
        closed: set[int] = set()
        heap: list[tuple[float, int]] = []
        for v, w in from_start:
            cost[v], parent[v] = w, si
            heapq.heappush(heap, (w + h[v], v))
        best = math.inf
        while heap:
            f, u = heapq.heappop(heap)
            if u in closed:
                continue
            if f >= best:  # the goal's cost is settled (consistent heuristic)
                break
            closed.add(u)
            cu = cost[u]
            last = into_goal.get(u)
            if last is not None and cu + last < best:
                best, parent[gi] = cu + last, u
            for v, w in self._adj[u]:
                c = cu + w
                if c < cost.get(v, math.inf) and v not in closed:
                    cost[v], parent[v] = c, u
                    heapq.heappush(heap, (c + h[v], v))
        return best, parent

    def plan(self, start: Sequence[float], goals: Sequence[Sequence[float]]) -> Plan:
        """Plan from ``start`` ``(x, y, theta)`` through every goal ``(x, y, theta)`` in turn.

        Headings are interpolated along each leg from the previous heading to the leg's goal
        heading, the short way round, in proportion to the distance travelled (module doc).

        Raises:
            PlanningError: no goals, a refused start or goal, or no path.
        """
        return waypoints_along(self.path, start, goals)


def waypoints_along(
    path: Callable[[Sequence[float], Sequence[float]], Array],
    start: Sequence[float],
    goals: Sequence[Sequence[float]],
) -> Plan:
    """The :class:`Plan` through every goal in turn, each leg's path from ``path(a, b)``.

    Headings are interpolated along each leg from the previous heading to the leg's goal
    heading, the short way round, in proportion to the distance travelled (module doc); the
    rule of both planners (:class:`TeamPlanner`, :class:`~fleetd.control.gridplan.GridPlanner`).

    Raises:
        PlanningError: no goals, or what ``path`` raises.
    """
    if not len(goals):
        raise PlanningError("planner: no goal to plan for")
    here = (float(start[0]), float(start[1]), float(start[2]))
    route = [np.array(here[:2])]
    wps: list[Waypoint] = []
    legs: list[int] = []
    direct = True
    for k, goal in enumerate(goals):
        gx, gy, gt = (float(goal[0]), float(goal[1]), float(goal[2]))
        leg = path(here[:2], (gx, gy))
        direct &= len(leg) == 2
        seg = np.hypot(*np.diff(leg, axis=0).T)
        total = float(seg.sum())
        turn = _wrap(gt - here[2])
        done = np.cumsum(seg)
        for j in range(1, len(leg)):
            last = j == len(leg) - 1
            frac = 1.0 if last or total <= 0.0 else float(done[j - 1]) / total
            th = gt if last else _wrap(here[2] + turn * frac)
            wps.append((float(leg[j, 0]), float(leg[j, 1]), th))
            legs.append(k)
        route += list(leg[1:])
        here = (gx, gy, gt)
    arr = np.asarray(route, dtype=float)
    length = float(np.hypot(*np.diff(arr, axis=0).T).sum())
    return Plan(arr, tuple(wps), tuple(legs), length, direct)


def place_refusal(
    workspace: Workspace | None, obstacles: Sequence[Obstacle], team: float, x: float, y: float
) -> str | None:
    """Why the workspace or the configured obstacles refuse the position ``(x, y)`` [m], or None.

    Args:
        workspace: ``config.workspace`` (None: no bounds).
        obstacles: the configured obstacles.
        team: ``safety.team`` [m]: the least distance from any of them.
        x: the position's x [m].
        y: the position's y [m].

    The reason starts with the position, e.g. ``(4, 2) lies outside the workspace ...``.
    """
    if workspace is not None and not workspace.contains(x, y):
        return (f"({x:g}, {y:g}) lies outside the workspace x={list(workspace.x)}, "
                f"y={list(workspace.y)}")
    p = np.array([x, y])
    for k, o in enumerate(obstacles):
        d = o.distance(p)
        if d < team:
            return (f"({x:g}, {y:g}) is {d:.3f} m from obstacle {k}, closer than "
                    f"safety.team = {team} m")
    return None


def goal_refusal(grid: GridMap, goal: Sequence[float], team: float, individual: float,
                 shape: Array) -> str | None:
    """Why the map refuses a goal ``(x [m], y [m], theta [rad])``, or None (it is fine).

    The reason starts with the goal's position, e.g. ``(4, 2) lies in a blocked cell ...``.
    """
    x, y, th = (float(goal[0]), float(goal[1]), float(goal[2]))
    if not all(math.isfinite(v) for v in (x, y, th)):
        return f"({x:g}, {y:g}) is not finite"
    p = np.array([[x, y]])
    where = f"({x:g}, {y:g})"
    if not bool(grid.inside(p)[0]):
        x0, x1, y0, y1 = grid.bounds
        return (f"{where} is outside the map {grid.path} (x in [{x0:g}, {x1:g}], "
                f"y in [{y0:g}, {y1:g}] m)")
    if bool(grid.blocked_at(p)[0]):
        return f"{where} lies in a blocked cell of the map {grid.path}"
    c = float(grid.clearance(p)[0])
    if c < team:
        return (f"{where} is {c:.2f} m from a blocked cell of the map {grid.path}, closer than "
                f"safety.team = {team:g} m")
    rel = np.asarray(shape, dtype=float).reshape(-1, 2)
    if len(rel):
        cs, sn = math.cos(th), math.sin(th)
        pts = rel @ np.array([[cs, sn], [-sn, cs]]) + p  # R(theta) rel + p
        cl = grid.clearance(pts)
        worst = int(np.argmin(cl))
        if float(cl[worst]) < individual:
            return (f"{where}: the formation does not fit there at {math.degrees(th):g} deg: "
                    f"offset point {worst} would be {float(cl[worst]):.2f} m from a blocked cell "
                    f"of the map {grid.path}, closer than safety.individual = {individual:g} m")
    return None


class GoalCheck:
    """The map's refusal of operator goals (the daemon's goal gate and the simulator).

    Args:
        grid: the map, or None (nothing is refused).
        team: ``safety.team`` [m].
        individual: ``safety.individual`` [m].
        shape: the formation's offset points relative to its centroid ``(n, 2)`` [m].
    """

    def __init__(self, grid: GridMap | None, team: float, individual: float,
                 shape: Array) -> None:
        self.grid = grid
        self.team, self.individual = float(team), float(individual)
        self.shape = np.asarray(shape, dtype=float).reshape(-1, 2)

    @classmethod
    def from_config(cls, config: Any) -> GoalCheck:
        """The check of a :class:`~fleetd.config.FleetConfig` (its map, safety and shape)."""
        shape = np.asarray(config.formation.shape, dtype=float)
        return cls(config.grid_map(), config.safety.team, config.safety.individual,
                   shape - shape.mean(axis=0))

    def check(self, goals: Sequence[Sequence[float]],
              error: type[Exception] = ControlError) -> None:
        """Raise ``error`` when the map refuses one of ``goals``.

        ``goals``: ``[(x [m], y [m], theta [rad]), ...]``; the message names the goal
        (``waypoint k`` with several).
        """
        if self.grid is None:
            return
        for k, goal in enumerate(goals):
            why = goal_refusal(self.grid, goal, self.team, self.individual, self.shape)
            if why is not None:
                what = "goal" if len(goals) == 1 else f"waypoint {k}"
                raise error(f"{what} {why}")


def _merge(a: _Pieces, b: _Pieces, base: _Pieces) -> _Pieces:
    """Pieces with the replacements of both ``a`` and ``b`` (each made from ``base``)."""
    out = a.replaced(0, None) if len(base) else a  # a copy
    for j in range(len(base)):
        if np.array_equal(a.a[j], base.a[j]) and np.array_equal(a.lo[j], base.lo[j]):
            out.a[j], out.d[j], out.valid[j] = b.a[j], b.d[j], b.valid[j]
            out.lo[j], out.hi[j], out.tol[j] = b.lo[j], b.hi[j], b.tol[j]
        else:
            out.a[j], out.d[j], out.valid[j] = a.a[j], a.d[j], a.valid[j]
            out.lo[j], out.hi[j], out.tol[j] = a.lo[j], a.hi[j], a.tol[j]
    out.changed = a.changed | b.changed
    out._circles()
    return out


__all__ = ["GoalCheck", "Plan", "Planner", "TeamPlanner", "goal_refusal", "waypoints_along"]
