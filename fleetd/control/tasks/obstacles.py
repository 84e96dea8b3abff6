"""Individual and team obstacle avoidance inequalities (eq. 17-20).

Obstacle points come from the tick's :class:`~fleetd.control.tasks.base.FleetState`
(``obstacles``, world frame [m]); a point farther than ``sensing_range`` from the controlled point
gives no row ("they can also be null if there is no presence of the obstacle").
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from fleetd.control import linalg
from fleetd.control.tasks.base import (
    Array,
    FleetState,
    Inequality,
    InequalityTask,
    check_distance,
)
from fleetd.errors import ControlError

IndexArray = NDArray[Any]
"""An integer index array."""

_TINY = 1e-9
"""Below this distance [m] the direction to the obstacle point is undefined (see the classes)."""


class IndividualObstacles(InequalityTask):
    """Keep every offset point ``p_i`` at ``d_s_i`` from every obstacle point (eq. 17-20).

    One row per (robot, point) pair within ``sensing_range`` of that robot's offset point:
    ``n_io^T v_i >= -gain (d_io - d_s_i)`` with ``n_io = (p_i - p_o) / d_io``. When an offset point
    sits on an obstacle point (``d < 1e-9`` m), the direction is taken as the robot's backward
    direction, so the row pushes it back.

    Args:
        safety: ``d_s_i`` [m].
        gain: ``lambda_o_i`` [1/s].
        sensing_range: points farther than this are ignored [m].
    """

    name = "individual_obstacles"

    def __init__(self, safety: float, gain: float, sensing_range: float) -> None:
        super().__init__(gain)
        self.safety = check_distance("individual safety", safety)
        self.sensing_range = check_distance("sensing_range", sensing_range, strict=True)

    def _geometry(self, state: FleetState) -> tuple[IndexArray, IndexArray, Array, Array]:
        key = (id(self), "geom")
        g: tuple[IndexArray, IndexArray, Array, Array] | None = state.cache.get(key)
        if g is None:
            obs = state.obstacles
            diff = state.points[:, None, :] - obs[None, :, :]  # (n, k, 2)
            dist = np.hypot(diff[:, :, 0], diff[:, :, 1])
            robot, point = np.nonzero(dist <= self.sensing_range)
            d = dist[robot, point]
            dv = diff[robot, point]
            small = d < _TINY
            unit = dv / np.where(small, 1.0, d)[:, None]
            if np.any(small):
                th = state.poses[robot[small], 2]
                unit[small] = -np.stack([np.cos(th), np.sin(th)], axis=1)
            g = (robot, point, d, unit)
            state.cache[key] = g
        return g

    def pairs(self, state: FleetState) -> tuple[IndexArray, IndexArray]:
        """``(robot index, obstacle point index)`` of each row, two ``(k,)`` integer arrays."""
        robot, point, _, _ = self._geometry(state)
        return robot, point

    def distances(self, state: FleetState) -> Array:
        """``d_io`` of each row ``(k,)`` [m] (eq. 17)."""
        return self._geometry(state)[2]

    def compute_error(self, state: FleetState) -> Array:
        """``d_io - d_s_i`` ``(k,)`` [m]."""
        return self._geometry(state)[2] - self.safety

    def compute_jacobian(self, state: FleetState) -> Array:
        """``(k, 2n)``: row ``io`` holds ``n_io^T`` at robot ``i`` (eq. 19)."""
        robot, _, _, unit = self._geometry(state)
        k = len(robot)
        jac = np.zeros((k, state.n, 2))
        jac[np.arange(k), robot] = unit
        return jac.reshape(k, 2 * state.n)


class TeamObstacles(InequalityTask):
    """Keep the centroid ``p_c`` at ``d_s_t`` from every obstacle point (eq. 17-20).

    One row per point within ``sensing_range`` of the centroid:
    ``n_ot^T (1/n) sum_i v_i >= -gain (d_ot - d_s_t)`` with ``n_ot = (p_c - p_o) / d_ot``. A
    point on the centroid (``d < 1e-9`` m) gives the row ``x``-direction, arbitrarily but
    deterministically.

    Args:
        safety: ``d_s_t`` [m].
        gain: ``lambda_o_t`` [1/s].
        sensing_range: points farther than this from the centroid are ignored [m].
    """

    name = "team_obstacles"

    def __init__(self, safety: float, gain: float, sensing_range: float) -> None:
        super().__init__(gain)
        self.safety = check_distance("team safety", safety)
        self.sensing_range = check_distance("sensing_range", sensing_range, strict=True)
        self._tiles: dict[int, Array] = {}
        self._neg_tiles: dict[int, Array] = {}

    def _geometry(self, state: FleetState) -> tuple[Array, Array]:
        key = (id(self), "geom")
        g: tuple[Array, Array] | None = state.cache.get(key)
        if g is None:
            diff = state.centroid - state.obstacles  # (k, 2)
            d = np.hypot(diff[:, 0], diff[:, 1])
            if len(d) and linalg.vmax(d) > self.sensing_range:
                keep = d <= self.sensing_range
                d, diff = d[keep], diff[keep]
            if len(d) and linalg.vmin(d) < _TINY:
                small = d < _TINY
                unit = diff / np.where(small, 1.0, d)[:, None]
                unit[small] = (1.0, 0.0)
            else:
                unit = diff / d[:, None]
            g = (d, unit)
            state.cache[key] = g
        return g

    def distances(self, state: FleetState) -> Array:
        """``d_ot`` of each row ``(k,)`` [m] (eq. 17)."""
        return self._geometry(state)[0]

    def compute_error(self, state: FleetState) -> Array:
        """``d_ot - d_s_t`` ``(k,)`` [m]."""
        return self._geometry(state)[0] - self.safety

    def compute_jacobian(self, state: FleetState) -> Array:
        """``(k, 2n)``: ``n_ot^T / n`` at every robot (eq. 19)."""
        unit = self._geometry(state)[1]
        n = state.n
        if n < 1:
            raise ControlError("team obstacles: the fleet is empty")
        tile = self._tiles.get(n)
        if tile is None:
            tile = np.tile(np.eye(2) / n, (1, n))  # (2, 2n): (1/n) (I_2 ... I_2) of eq. 19
            self._tiles[n] = tile
        return unit.dot(tile)

    def compute_inequality(self, state: FleetState) -> Inequality:
        """Rows ``C v <= d`` with ``C = -J``, ``d = gain h`` [m/s] (as the base class, fused)."""
        d, unit = self._geometry(state)
        n = state.n
        neg = self._neg_tiles.get(n)
        if neg is None:
            if n < 1:
                raise ControlError("team obstacles: the fleet is empty")
            neg = -np.tile(np.eye(2) / n, (1, n))
            self._neg_tiles[n] = neg
        return Inequality(unit.dot(neg), self.gain * (d - self.safety), self.name)
