"""The cooperative navigation task: centroid position and team heading (eq. 11-16).

Team heading convention: eq. 13 gives the angle of ``p_h - p_c`` (heading point minus centroid).
fleetd subtracts the same angle computed on the configured shape (``heading_offset``), so a team
heading of ``theta`` means "the formation frame's x axis points at ``theta``" whatever the shape
and heading weights. With the shipped square and ``a = (0.5, 0.5, 0, 0)`` the offset is 0 and the
convention is the paper's.
"""

from __future__ import annotations

import math

import numpy as np

from fleetd.control.tasks.base import Array, FleetState, Objective, Task
from fleetd.errors import ControlError


def wrap(a: float) -> float:
    """Wrap an angle to ``(-pi, pi]`` [rad] (scalar, no numpy)."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w <= -math.pi else w


def heading_offset(shape: Array, weights: Array) -> float:
    """Angle of ``p_h - p_c`` on the configured shape ``(n, 2)`` [rad] (eq. 13 on the shape)."""
    pts = np.asarray(shape, dtype=float)
    c = np.asarray(weights, dtype=float) - 1.0 / len(pts)
    x, y = c @ pts
    return math.atan2(float(y), float(x))


class NavigationTask(Task):
    """Drive the centroid to ``p_d`` and the team heading to ``theta_d`` (eq. 16).

    Args:
        weights: ``a_i`` of eq. 12, ``(n,)``, summing to 1 [-].
        position_gain: ``lambda_p`` [1/s].
        heading_gain: ``lambda_theta`` [1/s].
        heading_offset: angle of ``p_h - p_c`` on the configured shape [rad], subtracted from
            eq. 13 (see the module docstring); 0 reproduces the paper.

    The error is ``(x_c - x_d, y_c - y_d, wrap(theta_c - theta_d))`` [m, m, rad], the heading part
    wrapped to ``(-pi, pi]``. Set the target with :meth:`set_target` before computing.
    """

    name = "navigation"

    def __init__(
        self,
        weights: Array,
        position_gain: float,
        heading_gain: float,
        heading_offset: float = 0.0,
    ) -> None:
        w = np.asarray(weights, dtype=float).reshape(-1)
        if len(w) < 2 or not np.all(np.isfinite(w)) or abs(float(w.sum()) - 1.0) > 1e-6:
            raise ControlError(f"navigation: heading weights must be finite and sum to 1, got {w}")
        if not math.isfinite(heading_offset):
            raise ControlError("navigation: heading_offset must be finite [rad]")
        super().__init__(np.array([position_gain, position_gain, heading_gain], dtype=float))
        self._gains: tuple[float, float, float] = tuple(np.asarray(self.gain).tolist())
        self.n = n = len(w)
        self.weights = w
        self._c = w - 1.0 / n  # a_i - 1/n
        self._c2 = self._c[:, None]
        self._rows = np.vstack([np.full(n, 1.0 / n), self._c])  # (2, n): centroid; (X, Y)
        base = np.zeros((3, n, 2))
        base[0, :, 0] = 1.0 / n
        base[1, :, 1] = 1.0 / n
        self._jac0 = base.reshape(3, 2 * n)
        self.heading_offset = float(heading_offset)
        self.target: tuple[float, float, float] | None = None
        self.speed_cap = math.inf
        """Largest centroid speed the task asks for [m/s] (the Controller's soft start)."""
        self.rate_cap = math.inf
        """Largest team heading rate the task asks for [rad/s] (the Controller's soft start)."""
        self.rest = 0.0
        """Length of the path beyond the target, through the later waypoints to the last [m]
        (:meth:`set_target`; 0 for the final waypoint: eq. 16 as in the paper)."""
        self.through_speed = 0.0
        """Centroid speed asked for at least towards an intermediate waypoint while the path
        left allows it [m/s] (:meth:`compute_objective`; the Controller sets the fleet's top
        speed; 0: off)."""

    @classmethod
    def from_shape(
        cls, shape: Array, weights: Array, position_gain: float, heading_gain: float
    ) -> NavigationTask:
        """The task with the heading offset of ``shape`` ``(n, 2)`` [m]."""
        return cls(weights, position_gain, heading_gain, heading_offset(shape, weights))

    def set_target(self, target: tuple[float, float, float] | None, rest: float = 0.0) -> None:
        """Set the goal pose ``(x_d [m], y_d [m], theta_d [rad])`` of the centroid, or None.

        ``rest``: for an intermediate waypoint, the path's length beyond it through the later
        waypoints to the last [m] (:attr:`rest`, :meth:`compute_objective`); 0 for the final
        waypoint (eq. 16 as in the paper).
        """
        r = float(rest)
        if not (math.isfinite(r) and r >= 0.0):
            raise ControlError(f"navigation: rest must be finite and >= 0 [m], got {rest!r}")
        self.rest = r if target is not None else 0.0
        if target is None:
            self.target = None
            return
        tx, ty, tt = target
        x, y, th = float(tx), float(ty), float(tt)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            raise ControlError(f"navigation: target must be finite, got {target!r}")
        self.target = (x, y, th)

    def _geometry(self, state: FleetState) -> tuple[float, float]:
        key = (id(self), "geom")
        g: tuple[float, float] | None = state.cache.get(key)
        if g is None:
            if state.n != self.n:
                raise ControlError(f"navigation: built for {self.n} robots, got {state.n}")
            both = self._rows.dot(state.points)  # [[x_c, y_c], [X, Y]] of eq. 11 and 13
            state.cache.setdefault("centroid", both[0])
            x, y = both[1].tolist()
            g = (x, y)
            state.cache[key] = g
        return g

    def team_heading(self, state: FleetState) -> float:
        """Team heading ``theta_c`` (eq. 13 minus ``heading_offset``), wrapped [rad]."""
        key = (id(self), "heading")
        h: float | None = state.cache.get(key)
        if h is None:
            x, y = self._geometry(state)
            h = self.heading_of(x, y)
            state.cache[key] = h
        return h

    def heading_of(self, x: float, y: float) -> float:
        """Team heading of the heading vector ``(X, Y)`` [m], wrapped [rad].

        ``(X, Y) = sum_i (a_i - 1/n) p_i``: eq. 13 minus :attr:`heading_offset`.
        """
        return wrap(math.atan2(y, x) - self.heading_offset)

    def compute_error(self, state: FleetState) -> Array:
        """``(x_c - x_d, y_c - y_d, wrap(theta_c - theta_d))`` ``(3,)`` [m, m, rad]."""
        if self.target is None:
            raise ControlError("navigation: no target set")
        heading = self.team_heading(state)
        cx, cy = state.centroid.tolist()
        xd, yd, thd = self.target
        return np.array([cx - xd, cy - yd, wrap(heading - thd)])

    def compute_objective(self, state: FleetState) -> Objective:
        """``A = J_n``, ``b = -gain e`` (eq. 2), ``b`` within :attr:`speed_cap` / :attr:`rate_cap`.

        Towards an intermediate waypoint (:attr:`rest` > 0) the position part of ``b`` is first
        lengthened, same direction, from ``lambda_p d`` to at least
        ``min(through_speed, lambda_p (d + rest))``, ``d`` the distance to the waypoint: the
        fleet's top speed while the path left to the last waypoint is long, else what eq. 16
        asks for at that distance left. So the speed does not fade as the centroid nears a
        waypoint it only passes, and what is asked for stays continuous when it passes the last
        one (the wheel limits bound the speed as they do far from a goal). The caps scale the
        whole of ``b`` down by one factor, so the centroid velocity and the heading rate keep
        their direction and their ratio; with both infinite (the default) and the final
        waypoint this is eq. 16 as in the paper.
        """
        cx, cy = state.centroid.tolist()
        b = self.rates(cx, cy, self.team_heading(state))
        return Objective(self.compute_jacobian(state), np.array(b))

    def rates(self, cx: float, cy: float, heading: float) -> tuple[float, float, float]:
        """``b`` of :meth:`compute_objective`: ``(x_c', y_c', theta_c')`` [m/s, m/s, rad/s].

        For the centroid ``(cx, cy)`` [m] and the team ``heading`` [rad].
        """
        if self.target is None:
            raise ControlError("navigation: no target set")
        xd, yd, thd = self.target
        gp, gq, gh = self._gains
        b0, b1, b2 = -gp * (cx - xd), -gq * (cy - yd), -gh * wrap(heading - thd)
        if self.rest > 0.0 and self.through_speed > 0.0:
            speed = math.hypot(b0, b1)  # lambda_p d
            want = min(self.through_speed, speed + gp * self.rest)
            if 0.0 < speed < want:
                f = want / speed
                b0, b1 = b0 * f, b1 * f
        if self.speed_cap < math.inf or self.rate_cap < math.inf:
            # One factor for the whole of b: the fleet moves and turns in the proportion eq. 16
            # asks for, only slower.
            speed, rate = math.hypot(b0, b1), abs(b2)
            f = min(
                1.0,
                self.speed_cap / speed if speed > 0.0 else math.inf,
                self.rate_cap / rate if rate > 0.0 else math.inf,
            )
            b0, b1, b2 = b0 * f, b1 * f, b2 * f
        return b0, b1, b2

    def compute_jacobian(self, state: FleetState) -> Array:
        """``J_n`` ``(3, 2n)`` of eq. 14: centroid rows ``1/n``, heading row ``(-m_y, m_x)``."""
        x, y = self._geometry(state)
        den = max(x * x + y * y, 1e-24)
        jac = self._jac0.copy()
        jac[2] = (self._c2 * np.array([-y / den, x / den])).ravel()  # (-m_y, m_x) per robot
        return jac
