"""The team's path on the site's map (issue 21): A* on the inflated grid, then a shortcut pass.

Pure (numpy, scipy's labelling, numba; no I/O, no clocks). :class:`GridPlanner` has the
interface of :class:`~fleetd.control.planner.TeamPlanner` (``plan``, ``path``, ``with_points``)
and is what ``TeamPlanner.from_config`` returns for a config with a ``map``
(``docs/control.md``, "On the site's map", says why this algorithm):

1. **Inflate** (once per config): the planning grid has cells of ``h = k res`` (``k`` the
   integer nearest to :data:`PLAN_CELL` / the map's resolution, at least 1). A cell's
   clearance ``L`` is a lower bound of the distance to the blocked area of *every point* of the
   cell: the least of the map's clearances of its map cells (:meth:`GridMap.clearance_field`,
   itself a lower bound at each map cell's centre) less half a map cell's diagonal, and of the
   distances of its centre to the configured obstacles (and, at a replan, to the sensed points
   grown by ``planning.point_radius``) less half a planning cell's diagonal. A cell is free when
   ``L >= R`` with ``R = max(safety.team + planning.margin, rho + safety.individual)``, ``rho``
   the formation's radius (the largest distance of an offset point from the centroid): a
   centroid path through free cells keeps ``safety.team + margin`` from every blocked cell and
   obstacle, and every offset point ``safety.individual``, whatever the team's heading. The
   free cells' 8-connected components are labelled (a goal in another component is refused at
   once, without a search).
2. **Search**: A* from the start's cell to the goal's over the free cells, 16 moves per cell
   (the 8 neighbours and the 8 knight moves, which need both cells they cross free: at most
   2.7 % longer than a straight line, against 8.2 % with 8 moves), heuristic the straight-line
   distance (consistent: the shortest path on that graph). A start or goal closer than ``R``
   to an obstacle (at its safety distance after a stall, or a goal just outside
   ``safety.team``) gets a zone: the cells within ``2 (R - c) + 3 h`` of it whose ``L`` is at
   least its own clearance ``c`` less a planning cell's diagonal are open to the search, so the
   path leaves it without coming closer.
3. **Shortcut**: from the start, the farthest cell of the grid path still in line of sight
   (every planning cell the segment crosses is open, an exact grid traversal) is the next
   vertex, and so on: the path's vertices are the few corners where it bends. The ends are the
   exact start and goal.

The path is then made into waypoints with headings by
:func:`fleetd.control.planner.waypoints_along` (the rule of the visibility planner).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fleetd.errors import PlanningError
from fleetd.geometry import Circle, Obstacle, closest_many
from fleetd.jit import njit

if TYPE_CHECKING:
    from fleetd.control.planner import Plan
    from fleetd.gridmap import GridMap

Array = NDArray[np.float64]

PLAN_CELL = 0.1
"""Target size of a planning cell [m] (the map's resolution times the nearest integer)."""
SQRT2 = math.sqrt(2.0)
_MOVES = np.array(
    [(0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1),
     (1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)], dtype=np.int64)
"""The 16 moves ``(d_row, d_col)`` of the search."""


_jit = njit


@_jit("int64(uint8[:, ::1], int64, int64, int64[:, ::1], int32[::1])")
def _astar(open_: Any, start: int, goal: int, moves: Any, parent: Any) -> int:  # pragma: no cover
    """A* over the open cells from ``start`` to ``goal`` (flat indices).

    Fills ``parent`` (flat index of each reached cell's predecessor) and returns the number of
    cells settled, or -1 when the goal cannot be reached.
    """
    rows, cols = open_.shape
    n = rows * cols
    gr, gc = goal // cols, goal % cols
    cost = np.full(n, np.inf)
    pos = np.full(n, -1, dtype=np.int32)  # index in the heap, -1 never seen, -2 closed
    hk = np.empty(n)  # heap keys (f = g + h)
    hn = np.empty(n, dtype=np.int32)  # heap nodes
    size = 0
    cost[start] = 0.0
    sr, sc = start // cols, start % cols
    hk[0] = math.sqrt((sr - gr) ** 2 + (sc - gc) ** 2)
    hn[0] = start
    pos[start] = 0
    size = 1
    parent[start] = start
    settled = 0
    steps = np.empty(16)
    for m in range(16):
        steps[m] = math.sqrt(moves[m, 0] ** 2 + moves[m, 1] ** 2)
    while size > 0:
        u = hn[0]
        # pop the root
        size -= 1
        pos[u] = -2
        if size > 0:
            lk, ln = hk[size], hn[size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hk[c + 1] < hk[c]:
                    c += 1
                if hk[c] >= lk:
                    break
                hk[i], hn[i] = hk[c], hn[c]
                pos[hn[i]] = i
                i = c
            hk[i], hn[i] = lk, ln
            pos[ln] = i
        settled += 1
        if u == goal:
            return settled
        ur, uc = u // cols, u % cols
        cu = cost[u]
        for m in range(16):
            dr, dc = moves[m, 0], moves[m, 1]
            vr, vc = ur + dr, uc + dc
            if vr < 0 or vr >= rows or vc < 0 or vc >= cols or open_[vr, vc] == 0:
                continue
            if m >= 8:  # a knight move crosses two more cells
                if abs(dr) == 2:
                    sr2 = 1 if dr > 0 else -1
                    if open_[ur + sr2, uc] == 0 or open_[ur + sr2, uc + dc] == 0:
                        continue
                else:
                    sc2 = 1 if dc > 0 else -1
                    if open_[ur, uc + sc2] == 0 or open_[ur + dr, uc + sc2] == 0:
                        continue
            v = vr * cols + vc
            if pos[v] == -2:
                continue
            cv = cu + steps[m]
            if cv >= cost[v]:
                continue
            cost[v] = cv
            parent[v] = u
            f = cv + math.sqrt((vr - gr) ** 2 + (vc - gc) ** 2)
            i = pos[v]
            if i < 0:
                i = size
                size += 1
            while i > 0:  # sift up
                p = (i - 1) // 2
                if hk[p] <= f:
                    break
                hk[i], hn[i] = hk[p], hn[p]
                pos[hn[i]] = i
                i = p
            hk[i], hn[i] = f, v
            pos[v] = i
    return -1


@_jit("boolean(uint8[:, ::1], float64, float64, float64, float64)")
def _visible(open_: Any, u0: float, v0: float, u1: float, v1: float) -> bool:  # pragma: no cover
    """Whether every cell the segment ``(u0, v0) -> (u1, v1)`` crosses is open.

    Coordinates in cells (``u`` along the columns, ``v`` along the rows; cell ``(r, c)`` is
    ``[c, c + 1) x [r, r + 1)``). An exact grid traversal (Amanatides and Woo); where the
    segment passes through a cell corner it goes on diagonally (the two side cells only touch
    it at the corner, which belongs to the open cells before and after).
    """
    rows, cols = open_.shape
    c, r = math.floor(u0), math.floor(v0)
    c1, r1 = math.floor(u1), math.floor(v1)
    du, dv = u1 - u0, v1 - v0
    step_c = 1 if du > 0 else -1
    step_r = 1 if dv > 0 else -1
    t_dc = abs(1.0 / du) if du != 0.0 else math.inf
    t_dr = abs(1.0 / dv) if dv != 0.0 else math.inf
    if du > 0:
        t_c = (c + 1 - u0) / du
    elif du < 0:
        t_c = (u0 - c) / -du
    else:
        t_c = math.inf
    if dv > 0:
        t_r = (r + 1 - v0) / dv
    elif dv < 0:
        t_r = (v0 - r) / -dv
    else:
        t_r = math.inf
    n = abs(c1 - c) + abs(r1 - r) + 2
    for _ in range(n):
        if r < 0 or r >= rows or c < 0 or c >= cols or open_[r, c] == 0:
            return False
        if r == r1 and c == c1:
            return True
        if abs(t_c - t_r) < 1e-9:  # through a corner
            t_c += t_dc
            t_r += t_dr
            c += step_c
            r += step_r
        elif t_c < t_r:
            t_c += t_dc
            c += step_c
        else:
            t_r += t_dr
            r += step_r
        if min(t_c, t_r) > 1.0 + 1e-9 and not (r == r1 and c == c1):
            # rounding left the end cell behind: check it and stop
            return bool(0 <= r1 < rows and 0 <= c1 < cols and open_[r1, c1] != 0)
    return True


@_jit("int64(uint8[:, ::1], float64[:, ::1], int64[::1])")
def _shortcut(open_: Any, pts: Any, keep: Any) -> int:  # pragma: no cover
    """Greedy string pulling of the polyline ``pts`` (in cells): indices of the kept vertices.

    From each kept vertex, the farthest later vertex still in line of sight is the next one.
    Returns how many indices were written into ``keep`` (the first and the last included).
    """
    n = pts.shape[0]
    k = 0
    i = 0
    keep[k] = 0
    k += 1
    while i < n - 1:
        j = i + 1
        while j + 1 < n and _visible(open_, pts[i, 0], pts[i, 1], pts[j + 1, 0], pts[j + 1, 1]):
            j += 1
        keep[k] = j
        k += 1
        i = j
    return k


def _block_min(field: NDArray[np.float32], k: int) -> NDArray[np.float32]:
    """The least value of each ``k x k`` block (the edge padded with 0)."""
    rows, cols = field.shape
    rp, cp = -(-rows // k), -(-cols // k)
    if k == 1:
        return np.array(field, dtype=np.float32)
    pad = np.zeros((rp * k, cp * k), dtype=np.float32)
    pad[:rows, :cols] = field
    return np.asarray(pad.reshape(rp, k, cp, k).min(axis=(1, 3)), dtype=np.float32)


class GridPlanner:
    """Plans the centroid's path on the site's map (``planner: visibility`` with a ``map``).

    Args:
        grid: the map.
        shapes: the configured obstacles (beside the map), world frame.
        team: ``safety.team`` [m].
        margin: ``planning.margin`` [m].
        individual: ``safety.individual`` [m].
        shape: the formation's offset points relative to its centroid, in the formation frame
            ``(n, 2)`` [m] (the goal check and the formation's radius).
        points: sensed obstacle points ``(k, 2)`` [m] (a replan), or None.
        point_radius: their radius [m].

    Raises:
        PlanningError: a bad argument.
    """

    def __init__(
        self,
        grid: GridMap,
        shapes: Sequence[Obstacle],
        team: float,
        margin: float,
        individual: float,
        shape: Array,
        points: Array | None = None,
        point_radius: float = 0.0,
        _base: GridPlanner | None = None,
        _extra: Sequence[Obstacle] = (),
    ) -> None:
        for name, v in (("clearance", team), ("margin", margin), ("individual", individual),
                        ("point radius", point_radius)):
            if not (math.isfinite(v) and v >= 0.0):
                raise PlanningError(f"planner: {name} must be >= 0 [m], got {v!r}")
        self.grid = grid
        self.obstacles = list(shapes)
        self.team, self.margin, self.individual = float(team), float(margin), float(individual)
        self.shape = np.asarray(shape, dtype=float).reshape(-1, 2)
        self.radius = float(np.hypot(*self.shape.T).max()) if len(self.shape) else 0.0
        self.clearance = self.team
        self.grow = max(self.team + self.margin, self.radius + self.individual)
        self.points = np.zeros((0, 2)) if points is None else np.asarray(points, float)
        self.point_radius = float(point_radius)
        self.k = max(1, round(PLAN_CELL / grid.resolution))
        self.h = self.k * grid.resolution
        self.origin = grid.origin
        static: NDArray[np.float32]
        if _base is None:
            static = _block_min(grid.clearance_field(), self.k)
            static -= np.float32(0.5 * SQRT2 * grid.resolution)  # any point of a map cell
            np.maximum(static, np.float32(0.0), out=static)
            self._burn(static, self.obstacles, None, 0.0)
            static.flags.writeable = False
        else:
            static = _base.static
            if _extra:  # more shapes (with_shapes): burned into a copy of the base's
                static = static.copy()
                self._burn(static, list(_extra), None, 0.0)
                static.flags.writeable = False
        self.static: NDArray[np.float32] = static  # the map and the shapes, no sensed points
        low = static
        if len(self.points):
            low = static.copy()
            self._burn(low, [], self.points, self.point_radius)
        self.low = low
        self.rows, self.cols = low.shape
        self.free = np.ascontiguousarray(low >= np.float32(self.grow), dtype=np.uint8)
        from scipy.ndimage import label

        self.labels, _ = label(self.free, structure=np.ones((3, 3), dtype=int))

    # -- the clearance of the planning cells --------------------------------------------------

    def _window(self, lo: Array, hi: Array, reach: float | None = None
                ) -> tuple[slice, slice] | None:
        """The planning cells within ``reach`` (default ``R + 3 h``) of the box ``[lo, hi]``."""
        if reach is None:
            reach = self.grow + 3.0 * self.h
        c0 = max(0, math.floor((lo[0] - reach - self.origin[0]) / self.h))
        c1 = min(self.cols_of(), math.ceil((hi[0] + reach - self.origin[0]) / self.h))
        r0 = max(0, math.floor((lo[1] - reach - self.origin[1]) / self.h))
        r1 = min(self.rows_of(), math.ceil((hi[1] + reach - self.origin[1]) / self.h))
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)

    def rows_of(self) -> int:
        """Rows of the planning grid."""
        return -(-self.grid.rows // self.k)

    def cols_of(self) -> int:
        """Columns of the planning grid."""
        return -(-self.grid.cols // self.k)

    def _centres(self, rs: slice, cs: slice) -> Array:
        r = np.arange(rs.start, rs.stop, dtype=float)
        c = np.arange(cs.start, cs.stop, dtype=float)
        xx, yy = np.meshgrid(self.origin[0] + (c + 0.5) * self.h,
                             self.origin[1] + (r + 0.5) * self.h)
        return np.stack([xx.ravel(), yy.ravel()], axis=1)

    def _burn(self, low: NDArray[np.float32], shapes: Sequence[Obstacle],
              points: Array | None, radius: float) -> None:
        """Lower ``low`` to the distances of the planning cells to shapes or points."""
        half = 0.5 * SQRT2 * self.h
        for o in shapes:
            if isinstance(o, Circle):
                c = np.asarray(o.center, dtype=float)
                lo, hi = c - o.radius, c + o.radius
            else:
                v = np.asarray(o.vertices, dtype=float)
                lo, hi = v.min(axis=0), v.max(axis=0)
            win = self._window(lo, hi)
            if win is None:
                continue
            pts = self._centres(*win)
            d = np.hypot(*(closest_many(o, pts) - pts).T) - half  # 0 inside a polygon
            cur = low[win]
            np.minimum(cur, np.maximum(d, 0.0).reshape(cur.shape).astype(np.float32), out=cur)
        if points is not None:
            for p in points:
                win = self._window(p - radius, p + radius)
                if win is None:
                    continue
                pts = self._centres(*win)
                d = np.hypot(*(pts - p).T) - radius - half
                cur = low[win]
                np.minimum(cur, np.maximum(d, 0.0).reshape(cur.shape).astype(np.float32),
                           out=cur)

    # -- points -------------------------------------------------------------------------------

    def point_clearance(self, p: Array) -> float:
        """Distance of ``p`` to the blocked cells, the obstacles and the sensed points [m].

        From below (the map's part is :meth:`GridMap.clearance`).
        """
        p = np.asarray(p, dtype=float).reshape(2)
        c = float(self.grid.clearance(p[None, :])[0])
        for o in self.obstacles:
            c = min(c, float(o.distance(p)))
        if len(self.points):
            c = min(c, float(np.hypot(*(self.points - p).T).min()) - self.point_radius)
        return max(c, 0.0)

    def _cell(self, p: Array) -> tuple[int, int]:
        return (math.floor((p[1] - self.origin[1]) / self.h),
                math.floor((p[0] - self.origin[0]) / self.h))

    def _uv(self, p: Array) -> tuple[float, float]:
        return ((p[0] - self.origin[0]) / self.h, (p[1] - self.origin[1]) / self.h)

    def refusal(self, goal: Sequence[float]) -> str | None:
        """Why the map refuses ``goal`` ``(x [m], y [m], theta [rad])``, or None.

        Outside the map, in a blocked cell, closer than ``safety.team`` to a blocked cell, or
        the formation at the goal (at its heading) with an offset point closer than
        ``safety.individual`` to a blocked cell.
        """
        from fleetd.control.planner import goal_refusal

        return goal_refusal(self.grid, goal, self.team, self.individual, self.shape)

    def _endpoint(self, p: Array, what: str) -> tuple[float, tuple[int, int]]:
        """``(clearance [m], cell)`` of the start or the goal; refuses a bad one."""
        r, c = self._cell(p)
        if not (0 <= r < self.rows and 0 <= c < self.cols and bool(self.grid.inside(p[None])[0])):
            x0, x1, y0, y1 = self.grid.bounds
            raise PlanningError(
                f"the {what} ({p[0]:g}, {p[1]:g}) is outside the map {self.grid.path} "
                f"(x in [{x0:g}, {x1:g}], y in [{y0:g}, {y1:g}] m)"
            )
        if bool(self.grid.blocked_at(p[None])[0]):
            raise PlanningError(
                f"the {what} ({p[0]:g}, {p[1]:g}) lies in a blocked cell of the map "
                f"{self.grid.path}"
            )
        cl = self.point_clearance(p)
        least = self.team if what == "goal" else max(0.0, self.team - self.margin)
        if cl < least:
            why = "safety.team" if what == "goal" else "safety.team - planning.margin"
            raise PlanningError(
                f"the {what} ({p[0]:g}, {p[1]:g}) is {cl:.2f} m from an obstacle or a blocked "
                f"cell of the map, closer than {least:.2f} m ({why})"
            )
        return cl, (r, c)

    def _zone(self, open_: NDArray[np.uint8], p: Array, cl: float, cell: tuple[int, int]) -> None:
        """Open the cells near an end closer than ``R`` to an obstacle (module docstring)."""
        if cl >= self.grow and self.free[cell]:
            return
        reach = 2.0 * max(self.grow - cl, 0.0) + 3.0 * self.h
        win = self._window(p, p, reach)
        if win is None:
            return
        rs, cs = win
        pts = self._centres(rs, cs).reshape(rs.stop - rs.start, cs.stop - cs.start, 2)
        near = np.hypot(pts[..., 0] - p[0], pts[..., 1] - p[1]) <= reach
        thr = min(float(self.low[cell]), cl - SQRT2 * self.h)
        ok = near & (self.low[rs, cs] >= np.float32(thr))
        ok[cell[0] - rs.start, cell[1] - cs.start] = True
        open_[rs, cs] |= ok.astype(np.uint8)

    def path(self, start: Sequence[float], goal: Sequence[float]) -> Array:
        """The centroid's path ``(k, 2)`` [m] from ``start`` to ``goal`` (positions [m]).

        Raises:
            PlanningError: the start or the goal is refused, or no path exists.
        """
        s = np.asarray(start[:2], dtype=float)
        g = np.asarray(goal[:2], dtype=float)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(g))):
            raise PlanningError("planner: start and goal must be finite [m]")
        cl_g, cell_g = self._endpoint(g, "goal")
        cl_s, cell_s = self._endpoint(s, "start")
        open_ = self.free.copy()
        self._zone(open_, s, cl_s, cell_s)
        self._zone(open_, g, cl_g, cell_g)
        us, ug = self._uv(s), self._uv(g)
        if _visible(open_, us[0], us[1], ug[0], ug[1]):
            return np.vstack([s, g])
        if not self._may_connect(open_, cell_s, cell_g):
            raise self._no_path(s, g)
        cols = self.cols
        parent = np.empty(self.rows * cols, dtype=np.int32)
        a = cell_s[0] * cols + cell_s[1]
        b = cell_g[0] * cols + cell_g[1]
        if _astar(open_, a, b, _MOVES, parent) < 0:
            raise self._no_path(s, g)
        chain = [b]
        while chain[-1] != a:
            chain.append(int(parent[chain[-1]]))
        idx = np.asarray(chain[::-1], dtype=np.int64)
        uv = np.vstack([us, np.column_stack([idx % cols + 0.5, idx // cols + 0.5]), ug])
        keep = np.empty(len(uv), dtype=np.int64)
        n = _shortcut(open_, np.ascontiguousarray(uv), keep)
        kept = uv[keep[:n]]
        xy = np.column_stack([self.origin[0] + kept[:, 0] * self.h,
                              self.origin[1] + kept[:, 1] * self.h])
        xy[0], xy[-1] = s, g
        return np.asarray(xy, dtype=float)

    def _may_connect(self, open_: NDArray[np.uint8], a: tuple[int, int],
                     b: tuple[int, int]) -> bool:
        """False when the ends' free components differ and their zones do not meet."""
        la, lb = int(self.labels[a]), int(self.labels[b])
        if la and la == lb:
            return True
        zone = (open_ != 0) & (self.free == 0)
        if not zone.any():
            return bool(la and la == lb)
        from scipy.ndimage import label

        # the open cells' components (zones included), only when an end lies in a zone
        lab, _ = label(open_, structure=np.ones((3, 3), dtype=int))
        return bool(lab[a] and lab[a] == lab[b])

    def _no_path(self, s: Array, g: Array) -> PlanningError:
        return PlanningError(
            f"no path to the goal ({g[0]:g}, {g[1]:g}) from ({s[0]:g}, {s[1]:g}) that keeps the "
            f"centroid {self.grow:g} m from every blocked cell of the map {self.grid.path} and "
            f"every obstacle (max(safety.team + planning.margin, formation radius "
            f"{self.radius:.2f} m + safety.individual))"
        )

    def with_points(self, points: Array, radius: float) -> GridPlanner:
        """This map plus a disc of ``radius`` [m] around each point ``(k, 2)`` [m] (a replan).

        Points this planner already had keep their radius only if it is the same.
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        merged = np.vstack([self.points, pts]) if len(self.points) else pts
        return GridPlanner(self.grid, self.obstacles, self.team, self.margin, self.individual,
                           self.shape, merged, radius, _base=self)

    def with_shapes(self, shapes: Sequence[Obstacle]) -> GridPlanner:
        """This planner plus the obstacles ``shapes`` (world frame, e.g. a job's footprint).

        The map's part of the clearance is this planner's (not computed again): only the
        cells near the new shapes are lowered, in a copy. Sensed points are kept.
        """
        extra = list(shapes)
        if not extra:
            return self
        return GridPlanner(self.grid, [*self.obstacles, *extra], self.team, self.margin,
                           self.individual, self.shape,
                           self.points if len(self.points) else None, self.point_radius,
                           _base=self, _extra=extra)

    def plan(self, start: Sequence[float], goals: Sequence[Sequence[float]]) -> Plan:
        """Plan from ``start`` ``(x, y, theta)`` through every goal in turn (as TeamPlanner).

        Raises:
            PlanningError: no goals, a refused start or goal, or no path.
        """
        from fleetd.control.planner import waypoints_along

        for k, goal in enumerate(goals):
            why = self.refusal(goal)
            if why is not None:
                what = "goal" if len(goals) == 1 else f"waypoint {k}"
                raise PlanningError(f"{what} {why}")
        return waypoints_along(self.path, start, goals)


__all__ = ["GridPlanner"]
