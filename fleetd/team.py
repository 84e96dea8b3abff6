"""The fleet's shape-derived constants and team quantities (:class:`FleetGeometry`).

A leaf module (numpy, the config and the kinematics only) shared by the simulator
(:mod:`fleetd.sim`), the leader-follower baseline (:mod:`fleetd.baseline`), the plots
(:mod:`fleetd.plot`) and the live view (:mod:`fleetd.view`), so that none of them imports another.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fleetd import kinematics as kin
from fleetd.config import FleetConfig

Array = NDArray[np.float64]
Goal = tuple[float, float, float]
"""``(x [m], y [m], theta [rad])``."""

__all__ = ["FleetGeometry"]


class FleetGeometry:
    """Shape-derived constants of a fleet and the team quantities measured on offset points.

    The conventions are the controller's: centroid = mean of the offset points (eq. 11); team
    heading = ``atan2(p_h - p_c)`` (eq. 12-13) minus the same angle on the configured shape, so a
    heading ``theta`` means "the formation frame's x axis points at ``theta``".

    Args:
        config: the fleet config.

    """

    def __init__(self, config: FleetConfig) -> None:
        self.n = len(config.robots)
        self.shape: Array = np.asarray(config.formation.shape, dtype=float)  # (n, 2) [m]
        self.task = config.formation_task()  # "distances" | "frame" (formation.task)
        self.edges = config.edges()  # (m, 2)
        self.d_star: Array = np.linalg.norm(
            self.shape[self.edges[:, 1]] - self.shape[self.edges[:, 0]], axis=1
        )  # (m,) [m]
        self.weights: Array = config.heading_weights()  # (n,)
        params = [config.robot_params(i) for i in range(self.n)]
        self.offset: Array = np.array([p.offset for p in params])  # (n,) [m]
        self.wheel_radius: Array = np.array([p.wheel_radius for p in params])  # (n,) [m]
        self.track: Array = np.array([p.track for p in params])  # (n,) [m]
        self.wheel_max: Array = np.array([p.wheel_speed_max for p in params])  # (n,) [rad/s]
        self.wheel_min: Array = np.array([p.wheel_speed_min for p in params])  # (n,) [rad/s]
        c = self.shape.mean(axis=0)
        h = self.weights @ self.shape
        self.shape_centroid: Array = c  # (2,) [m]
        self.shape_heading = math.atan2(float(h[1] - c[1]), float(h[0] - c[0]))  # [rad]

    def points(self, poses: Array) -> Array:
        """Offset points ``(n, 2)`` [m] of poses ``(n, 3)`` (eq. 4)."""
        return kin.offset_points(poses, self.offset)

    def formation_error(self, points: Array) -> Array:
        """The formation task's error, as ``StepResult.formation_error`` reports it [m].

        ``formation.task`` ``distances``: ``d - d*`` per edge ``(m,)`` (eq. 7, 10); ``frame``:
        ``||e_i||`` per robot ``(n,)``, the distance of each offset point from its place in the
        team frame (centroid and team heading of ``points``).
        """
        if self.task == "frame":
            c = points.mean(axis=0)
            th = self.heading(points)
            cs, sn = math.cos(th), math.sin(th)
            q = (points - c) @ np.array([[cs, -sn], [sn, cs]])  # rows R^T (p_i - p_c)
            e = q - (self.shape - self.shape_centroid)
            return np.asarray(np.hypot(e[:, 0], e[:, 1]), dtype=float)
        d = np.linalg.norm(points[self.edges[:, 1]] - points[self.edges[:, 0]], axis=1)
        return np.asarray(d - self.d_star, dtype=float)

    def error_labels(self) -> list[str]:
        """One label per column of :meth:`formation_error` (``d12`` per edge, ``|e_r1|``...)."""
        if self.task == "frame":
            return [f"|e{i + 1}|" for i in range(self.n)]
        return [f"d{i + 1}{j + 1}" for i, j in self.edges]

    def shape_error(self, points: Array) -> float:
        """Largest distance of an offset point from the shape fitted rigidly to ``points`` [m].

        The rigid best fit (rotation and translation, least squares: Kabsch) of the configured
        shape onto the points; the same measure for every formation task.
        """
        a = self.shape - self.shape_centroid
        b = points - points.mean(axis=0)
        u, _, vt = np.linalg.svd(a.T @ b)
        d = np.sign(np.linalg.det(u @ vt)) or 1.0
        rot = u @ np.diag([1.0, d]) @ vt  # a @ rot ~ b
        r = a @ rot - b
        return float(np.hypot(r[:, 0], r[:, 1]).max())

    def centroid(self, points: Array) -> Array:
        """Return the formation centroid ``(2,)`` [m] (eq. 11)."""
        return np.asarray(points.mean(axis=0), dtype=float)

    def heading(self, points: Array) -> float:
        """Team heading [rad], wrapped to ``(-pi, pi]`` (eq. 13 minus the shape's angle)."""
        d = self.weights @ points - points.mean(axis=0)
        return float(kin.wrap_angle(math.atan2(float(d[1]), float(d[0])) - self.shape_heading))

    def goal_points(self, goal: Goal) -> Array:
        """Offset points ``(n, 2)`` [m] of the formation at ``goal`` (x, y [m], theta [rad])."""
        x, y, th = goal
        c, s = math.cos(th), math.sin(th)
        rot = np.array([[c, -s], [s, c]])
        return np.asarray((self.shape - self.shape_centroid) @ rot.T + np.array([x, y]))

    def formation_radius(self) -> float:
        """Largest distance of an offset point from the centroid in the shape [m]."""
        return float(np.linalg.norm(self.shape - self.shape_centroid, axis=1).max())

    def wheels(self, u: Array) -> Array:
        """Wheel speeds ``(n, 2)`` [rad/s] of commands ``u`` ``(n, 2)`` [m/s, rad/s] (eq. 21)."""
        return kin.to_wheels(u, self.wheel_radius, self.track)
