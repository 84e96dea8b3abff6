"""The obstacle points of one tick: the map's known obstacles plus what the drivers sensed.

Hardware backends (CAN drives, a Husky MCU) sense nothing, so the configured ``obstacles:`` must
bind on their own: every tick the daemon adds, to the points the drivers published, the closest
point of every configured shape to every robot's offset point and to the formation centroid
within ``safety.sensing_range`` -- :func:`fleetd.geometry.sense`, the very sensor model of the
simulator and of the fake driver's lidar. Then the cloud is reduced before it becomes QP rows:
around every query point only the nearest point of each of ``sensing.sectors`` angular sectors
is kept (:func:`fleetd.geometry.nearest_per_sector`), so a 1000-point scan per robot costs the
controller at most ``sectors x (n + 1)`` rows. (The drivers' points older than
``sensing.max_age_ms`` are dropped before, in :class:`~fleetd.runtime.inputs.FleetInputs`.)

The site's map (``map:``, issue 21) binds the same way: every tick its blocked cells nearest to
each offset point and to the centroid, within the range (:meth:`fleetd.gridmap.GridMap.sense`:
the nearest blocked cell of each query point and the closest part of each wall or post it sees,
found by one beam per angular sector through the distance transform precomputed at load), join
the known points; when they are the only points (no shapes, nothing sensed) they are already at
most one per sector and are not reduced again.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fleetd import jit
from fleetd.geometry import SENSOR_MERGE, Circle, Obstacle, nearest_per_sector, sense

if TYPE_CHECKING:
    from fleetd.gridmap import GridMap

MAP_SECTORS = 16
"""Sectors of the map's rays when ``sensing.sectors`` is 0 (no reduction): a map has too many
cells to give them all."""

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ObstacleStats:
    """What :meth:`ObstacleMap.points` did this tick (counts of points).

    Attributes:
        sensed: points from the drivers (fresh ones).
        known: points of the configured obstacles and of the map.
        kept: points given to the controller.
        reduced: points dropped by the reduction (``sensed + known - kept``).
    """

    sensed: int
    known: int
    kept: int
    reduced: int

    def as_dict(self) -> dict[str, int]:
        """The counts as a JSON object."""
        return {
            "sensed": self.sensed,
            "known": self.known,
            "kept": self.kept,
            "reduced": self.reduced,
        }


class ObstacleMap:
    """Builds each tick's obstacle points from the known shapes and the sensed points.

    Args:
        shapes: the configured obstacles (``FleetConfig.obstacle_shapes()``), world frame.
        offsets: ``l`` per robot ``(n,)`` [m].
        sensing_range: ``safety.sensing_range`` [m].
        sectors: ``sensing.sectors`` per query point; 0 = no reduction.
        known: add the known shapes' points (``sensing.known_obstacles``), and the map's.
        grid: the site's map (``FleetConfig.grid_map()``), or None.
        compiled: reduce with the compiled kernel :func:`fleetd.geometry_kernels.kept` (the
            same indices); default: when the compiled paths are on (:func:`fleetd.jit.enabled`).
    """

    def __init__(
        self,
        shapes: list[Obstacle],
        offsets: Array,
        sensing_range: float,
        sectors: int,
        known: bool = True,
        grid: GridMap | None = None,
        compiled: bool | None = None,
    ) -> None:
        self.shapes = list(shapes) if known else []
        self.grid = grid if known else None
        self.offsets = np.ascontiguousarray(offsets, dtype=float).reshape(-1)
        self.sensing_range = float(sensing_range)
        self.sectors = int(sectors)
        self._offsets = self.offsets.tolist()
        self._kernel: Callable[..., Any] | None = None
        self._cloud: Callable[..., Any] | None = None
        if compiled if compiled is not None else jit.enabled():
            from fleetd import geometry_kernels  # numba: loaded here, never inside a tick

            self._kernel = geometry_kernels.kept
            if self.grid is None and len(self.offsets):  # the whole tick's points, compiled
                self._cloud = geometry_kernels.cloud
                self._packed = _pack(self.shapes, geometry_kernels.CIRCLE,
                                     geometry_kernels.POLYGON)

    def queries(self, poses: Array) -> Array:
        """The sensor's query points ``(n + 1, 2)``: every offset point, then the centroid [m].

        The offset points of eq. 4 (``x + l cos(theta), y + l sin(theta)``), in scalars: a
        handful of numbers, where numpy's calls cost more than the arithmetic.
        """
        rows = [
            [x + off * math.cos(th), y + off * math.sin(th)]
            for (x, y, th), off in zip(np.asarray(poses, dtype=float).tolist(), self._offsets,
                                       strict=True)
        ]
        n = len(rows)
        rows.append([sum(r[0] for r in rows) / n, sum(r[1] for r in rows) / n])
        return np.array(rows, dtype=float)

    def points(self, poses: Array, sensed: Array) -> tuple[Array, ObstacleStats]:
        """The obstacle points for ``Controller.step`` and what was done to get them.

        Args:
            poses: ``(n, 3)`` the poses the controller is given [m, m, rad] (finite).
            sensed: ``(k, 2)`` the drivers' fresh points, world frame [m].

        Returns:
            ``(points (j, 2) [m], stats)``.
        """
        sensed = np.asarray(sensed, dtype=float).reshape(-1, 2)
        if self._cloud is not None:  # no site map: one compiled call, the same bits
            kinds, circles, spans, verts = self._packed
            p = np.array(poses, dtype=float, order="C").reshape(-1, 3)
            if len(p) != len(self.offsets):  # (the kernel does not check its bounds)
                raise ValueError(f"{len(p)} poses for {len(self.offsets)} robots' offsets")
            cloud, n_known = self._cloud(
                p, self.offsets, kinds, circles, spans, verts, np.array(sensed, order="C"),
                self.sensing_range, self.sectors, SENSOR_MERGE)
            total = int(n_known) + len(sensed)
            return cloud, ObstacleStats(len(sensed), int(n_known), len(cloud),
                                        total - len(cloud))
        q = self.queries(poses)
        known = sense(self.shapes, q, self.sensing_range)
        reduce = self.sectors > 0
        if self.grid is not None:
            cells = self.grid.sense(q, self.sensing_range, self.sectors or MAP_SECTORS)
            reduce &= bool(len(known) or len(sensed))  # the cells alone: already reduced
            known = np.vstack([known, cells]) if len(known) else cells
        cloud = np.vstack([known, sensed]) if len(sensed) else known
        if reduce and len(cloud):
            cloud = cloud[nearest_per_sector(cloud, q, self.sensing_range, self.sectors,
                                           self._kernel)]
        total = len(known) + len(sensed)
        return cloud, ObstacleStats(len(sensed), len(known), len(cloud), total - len(cloud))


def _pack(shapes: list[Obstacle], circle: int, polygon: int) -> tuple[np.ndarray, ...]:
    """The shapes as :func:`fleetd.geometry_kernels.cloud` takes them, in their order.

    Returns ``(kinds (m,), circles (m, 3) [m], spans (m, 2), vertices (v, 2) [m])``.
    """
    m = len(shapes)
    kinds = np.zeros(m, dtype=np.int64)
    circles = np.zeros((m, 3))
    spans = np.zeros((m, 2), dtype=np.int64)
    verts: list[tuple[float, float]] = []
    for i, o in enumerate(shapes):
        if isinstance(o, Circle):
            kinds[i] = circle
            circles[i] = (float(o.center[0]), float(o.center[1]), float(o.radius))
        else:
            kinds[i] = polygon
            spans[i] = (len(verts), len(o.vertices))
            verts += [(float(x), float(y)) for x, y in o.vertices]
    return kinds, circles, spans, np.array(verts, dtype=float).reshape(-1, 2)


__all__ = ["ObstacleMap", "ObstacleStats"]
