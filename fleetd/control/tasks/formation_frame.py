"""The formation task in the team frame: any shape, lines included (``formation.task: frame``).

Inter-distances (eq. 7-10) cannot hold a collinear shape: every edge length is stationary under
sideways motions of the robots. This task holds each offset point's position relative to the
centroid, expressed in the team frame, at the shape's:

    e_i = R(theta_c)^T (p_i - p_c) - s_i        (2,) per robot, stacked (2n,) [m]

with ``p_c`` the centroid (eq. 11), ``theta_c`` the team heading of
:class:`~fleetd.control.tasks.navigation.NavigationTask` (eq. 13 minus the shape's offset) and
``s_i`` the shape's point minus the shape's centroid. ``e`` is invariant under rigid motions of
the offset points, and its Jacobian's null space is exactly the team's rigid motions (3
dimensions) wherever the heading is defined; the derivation is in ``docs/control.md``.
"""

from __future__ import annotations

import math

import numpy as np

from fleetd.control.tasks.base import Array, FleetState, Objective, Task
from fleetd.control.tasks.navigation import heading_offset, wrap
from fleetd.errors import ControlError

_PERP = np.array([[0.0, 1.0], [-1.0, 0.0]])  # (x, y) @ _PERP = (-y, x): J (x, y)


class FrameFormationTask(Task):
    """Hold the offset points at the shape in the team frame: ``J_e v = -gain e``.

    Args:
        shape: ``(n, 2)`` offset points in the formation frame [m] (``formation.shape``).
        weights: ``a_i`` of eq. 12, ``(n,)``, summing to 1 [-].
        gain: ``lambda_f`` [1/s].

    The objective carries its null space (the three rigid motions of the offset points, an
    orthonormal basis) and its min-norm least-squares solution, both analytic.
    """

    name = "formation_frame"

    def __init__(self, shape: Array, weights: Array, gain: float) -> None:
        super().__init__(gain)
        pts = np.asarray(shape, dtype=float)
        w = np.asarray(weights, dtype=float).reshape(-1)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ControlError(f"formation_frame: shape must be (n >= 2, 2) [m], got {pts.shape}")
        if len(w) != len(pts) or not np.all(np.isfinite(w)) or abs(float(w.sum()) - 1.0) > 1e-6:
            raise ControlError(
                f"formation_frame: {len(pts)} heading weights summing to 1 expected, got {w}"
            )
        self.n = n = len(pts)
        self.s: Array = pts - pts.mean(axis=0)  # (n, 2) [m]
        self.s.setflags(write=False)
        self._c = w - 1.0 / n  # a_i - 1/n
        if float(np.linalg.norm(self._c @ pts)) < 1e-9:
            raise ControlError("formation_frame: the heading point is on the centroid")
        self.heading_offset = heading_offset(pts, w)
        self._center = np.eye(n) - 1.0 / n  # I - 1 1^T / n

    @property
    def d_star(self) -> Array:
        """The shape's points relative to its centroid ``(n, 2)`` [m] (the desired ``q_i``)."""
        return self.s

    def _geometry(self, state: FleetState) -> tuple[Array, Array, Array, Array]:
        """``(R (2, 2), q (n, 2), h (n, 2), r (n, 2))`` of the tick, cached.

        ``R`` = rotation by the team heading, ``r_i = p_i - p_c`` [m], ``q_i = R^T r_i`` [m],
        ``h_i`` = the heading's derivative w.r.t. ``p_i`` [rad/m].
        """
        key = (id(self), "geom")
        g = state.cache.get(key)
        if g is None:
            if state.n != self.n:
                raise ControlError(f"formation_frame: built for {self.n} robots, got {state.n}")
            r = state.points - state.centroid  # (n, 2)
            x, y = self._c.dot(state.points).tolist()  # (X, Y) of eq. 13
            th = math.atan2(y, x) - self.heading_offset
            c, s = math.cos(th), math.sin(th)
            rot = np.array([[c, -s], [s, c]])
            q = r.dot(rot)  # rows R^T r_i
            den = max(x * x + y * y, 1e-24)
            h = self._c[:, None] * np.array([-y / den, x / den])  # (n, 2) [rad/m]
            g = (rot, q, h, r)
            state.cache[key] = g
        return g

    def team_heading(self, state: FleetState) -> float:
        """The team heading ``theta_c`` the task uses [rad] (NavigationTask's), wrapped."""
        rot = self._geometry(state)[0]
        return wrap(math.atan2(float(rot[1, 0]), float(rot[0, 0])))

    def compute_error(self, state: FleetState) -> Array:
        """``e = (R^T (p_i - p_c) - s_i)_i`` stacked ``(2n,)`` [m], in the team frame."""
        q = self._geometry(state)[1]
        return (q - self.s).reshape(2 * self.n)

    def point_errors(self, state: FleetState) -> Array:
        """``||e_i||`` per robot ``(n,)`` [m]: how far each offset point is from its place."""
        d = self._geometry(state)[1] - self.s
        return np.asarray(np.hypot(d[:, 0], d[:, 1]), dtype=float)

    def compute_jacobian(self, state: FleetState) -> Array:
        """``J_e`` ``(2n, 2n)``: block ``(i, j)`` = ``R^T (delta_ij - 1/n) - (J q_i) h_j^T``.

        ``J = [[0, -1], [1, 0]]``; ``h_j`` is the heading row of eq. 14 at robot ``j``.
        """
        rot, q, h, _ = self._geometry(state)
        n = self.n
        jac = np.einsum("ij,ab->iajb", self._center, rot.T).reshape(2 * n, 2 * n)
        jac -= np.outer(q.dot(_PERP).reshape(2 * n), h.reshape(2 * n))
        return jac

    def rigid_motions(self, state: FleetState) -> Array:
        """Orthonormal ``(2n, 3)`` basis of the rigid motions of the offset points.

        Columns: translation along x, along y, rotation about the centroid [-].
        """
        n = self.n
        r = self._geometry(state)[3]
        basis = np.zeros((n, 2, 3))
        inv = 1.0 / math.sqrt(n)
        basis[:, 0, 0] = inv
        basis[:, 1, 1] = inv
        rot = r.dot(_PERP)
        norm = math.sqrt(float(np.vdot(rot, rot)))
        basis[:, :, 2] = rot * (1.0 / max(norm, 1e-300))
        return basis.reshape(2 * n, 3)

    def compute_objective(self, state: FleetState) -> Objective:
        """``J_e v = -gain e`` with its null space (rigid motions) and min-norm solution.

        ``v_i = R b_i`` meets ``J_e v = b`` exactly for every ``b`` in the range of ``J_e``
        (where ``e`` lies): it changes the team-frame points by ``b`` and neither the centroid
        nor the heading. Minus its rigid-motion part it is the min-norm solution.
        """
        jac = self.compute_jacobian(state)
        b = -self.gain * self.compute_error(state)
        rot = self._geometry(state)[0]
        v0 = b.reshape(self.n, 2).dot(rot.T).reshape(2 * self.n)
        null = self.rigid_motions(state)
        sol: Array = v0 - null.dot(null.T.dot(v0))
        return Objective(jac, b, null, sol)


__all__ = ["FrameFormationTask"]
