"""The formation task: inter-distances of the offset points over an edge set (eq. 7-10)."""

from __future__ import annotations

import bisect
import math

import numpy as np
from numpy.typing import NDArray

from fleetd.control import linalg
from fleetd.control.tasks.base import Array, FleetState, Objective, Task
from fleetd.errors import ControlError

RANK_TOL = 1e-10
"""Relative pivot / eigenvalue below which the rigidity matrix counts as rank-deficient [-]."""

EIGH_MAX_ROBOTS = 8
"""Up to this many robots the null space comes from one eigendecomposition of ``J_f^T J_f``
(cheapest there); above, from the analytic rigid motions with a Cholesky rigidity check
(measured: 47 us against 67 us for the eigendecomposition at 10 robots, 92 against 220 at 20)."""

DENSE_MAX_ROBOTS = 16
"""Up to this many robots ``J_f`` is built dense and ``J_f^T J_f`` by one product; above, from
the edges' unit vectors in O(m) (measured: about even at 18 robots, O(m) 2.8x cheaper at 40)."""

_TRANSLATIONS = np.array([[1.0, 0.0], [0.0, 1.0]])  # per robot: x and y translation columns
_PERP = np.array([[0.0, 1.0], [-1.0, 0.0]])  # (x, y) @ _PERP = (-y, x)


class FormationTask(Task):
    """Keep the edge lengths ``d_ij = ||p_j - p_i||`` at ``d*_ij``: ``J_f v = -gain (d - d*)``.

    Args:
        edges: ``(m, 2)`` robot index pairs ``(i, j)``, ``i < j`` (see
            :mod:`fleetd.graph`).
        d_star: ``(m,)`` desired edge lengths [m].
        gain: ``lambda_f`` [1/s].
        n: number of robots.

    The objective also carries the null space of ``J_f`` and the min-norm least-squares solution,
    both cheap here: when the framework is infinitesimally rigid at the current points,
    ``null(J_f)`` is spanned by the three rigid motions of the offset points (translations along
    x and y, and the rotation about the centroid); otherwise (e.g. collinear points) it is
    computed numerically.
    """

    name = "formation"

    def __init__(self, edges: NDArray[np.int64], d_star: Array, gain: float, n: int) -> None:
        super().__init__(gain)
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        d = np.asarray(d_star, dtype=float).reshape(-1)
        if len(e) != len(d):
            raise ControlError(f"formation: {len(e)} edges but {len(d)} desired lengths")
        if len(e) == 0:
            raise ControlError("formation: the edge set is empty")
        if e.min() < 0 or e.max() >= n or np.any(e[:, 0] == e[:, 1]):
            raise ControlError(f"formation: edges must join two different robots of 0..{n - 1}")
        if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
            raise ControlError("formation: desired lengths must be finite and > 0 [m]")
        self.n = n
        self.edges = e
        self.d_star = d
        m = len(e)
        # Signed incidence (m, n): -1 at i, +1 at j, so p_j - p_i = (D @ p)[ij] and
        # J_f = D (x) n_ij row by row (eq. 9).
        inc = np.zeros((m, n))
        inc[np.arange(m), e[:, 0]] = -1.0
        inc[np.arange(m), e[:, 1]] = 1.0
        self._inc = inc
        self._inc3 = inc[:, :, None]
        self._abs_inc = np.abs(inc)
        rows = np.arange(m) * (2 * n)  # flat positions of each row's entries at robots i and j
        self._pos_i = np.stack([rows + 2 * e[:, 0], rows + 2 * e[:, 0] + 1], axis=1)
        self._pos_j = np.stack([rows + 2 * e[:, 1], rows + 2 * e[:, 1] + 1], axis=1)
        self._kscale = m / n  # trace(J_f^T J_f) / 2n: every row of J_f has squared norm 2

    @classmethod
    def from_shape(cls, shape: Array, edges: NDArray[np.int64], gain: float) -> FormationTask:
        """The task whose desired lengths are those of ``shape`` ``(n, 2)`` [m] over ``edges``."""
        pts = np.asarray(shape, dtype=float)
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        d = np.linalg.norm(pts[e[:, 1]] - pts[e[:, 0]], axis=1)
        return cls(e, d, gain, len(pts))

    def _geometry(self, state: FleetState) -> tuple[Array, Array]:
        key = (id(self), "geom")
        g = state.cache.get(key)
        if g is None:
            if state.n != self.n:
                raise ControlError(f"formation: built for {self.n} robots, got {state.n}")
            diff = self._inc.dot(state.points)  # (m, 2): p_j - p_i
            dist = np.hypot(diff[:, 0], diff[:, 1])
            if linalg.vmin(dist) < 1e-12:
                unit = diff / np.maximum(dist, 1e-12)[:, None]
            else:
                unit = diff / dist[:, None]
            g = (dist, unit)
            state.cache[key] = g
        return g

    def distances(self, state: FleetState) -> Array:
        """Current edge lengths ``d`` ``(m,)`` [m] (eq. 7)."""
        return self._geometry(state)[0]

    def compute_error(self, state: FleetState) -> Array:
        """``d - d*`` ``(m,)`` [m] (eq. 10)."""
        return self._geometry(state)[0] - self.d_star

    def compute_jacobian(self, state: FleetState) -> Array:
        """``J_f`` ``(m, 2n)``: row ``ij`` is ``-n_ij`` at robot ``i``, ``n_ij`` at ``j`` (eq 9)."""
        unit = self._geometry(state)[1]
        m = len(unit)
        if self.n <= DENSE_MAX_ROBOTS:
            return (self._inc3 * unit[:, None, :]).reshape(m, 2 * self.n)
        # Large fleets: write the 4 non-zeros of each row into zeros (O(m), not O(m n)).
        jac = np.zeros(m * 2 * self.n)
        jac[self._pos_i] = -unit
        jac[self._pos_j] = unit
        return jac.reshape(m, 2 * self.n)

    def rigid_motions(self, state: FleetState) -> Array:
        """Orthonormal ``(2n, 3)`` basis of the rigid motions of the offset points.

        Columns: translation along x, along y, rotation about the centroid [-].
        """
        n = self.n
        basis = np.empty((n, 2, 3))
        basis[:, :, :2] = _TRANSLATIONS / math.sqrt(n)
        rot = (state.points - state.centroid).dot(_PERP)  # (-(y - y_c), x - x_c)
        norm = math.sqrt(float(np.vdot(rot, rot)))
        basis[:, :, 2] = rot * (1.0 / max(norm, 1e-300))
        return basis.reshape(2 * n, 3)

    def compute_objective(self, state: FleetState) -> Objective:
        """Objective of eq. 10 with its null space and min-norm least-squares solution."""
        jac = self.compute_jacobian(state)
        b = -self.gain * self.compute_error(state)
        if self.n <= DENSE_MAX_ROBOTS:
            jt = jac.T
            k, rhs = jt.dot(jac), jt.dot(b)
            if self.n <= EIGH_MAX_ROBOTS:
                return self._objective_eigh(jac, b, k, rhs)
        else:
            k, rhs = self._normal_equations(state, b)
        basis = self.rigid_motions(state)
        kr = k + self._kscale * basis.dot(basis.T)
        try:
            piv = linalg.cholesky(kr).diagonal()
            rigid = bool(linalg.vmin(piv) ** 2 >= RANK_TOL * linalg.vmax(piv) ** 2)
        except np.linalg.LinAlgError:
            rigid = False
        if rigid:
            # K + s R R^T is K on range(R)^perp and s I on range(R); J^T b is in range(R)^perp,
            # so this is K^+ J^T b = J_f^+ b, the min-norm least-squares solution.
            sol = linalg.solve(kr, rhs)
            return Objective(jac, b, basis, sol)
        return self._objective_eigh(jac, b, k, rhs)

    def _normal_equations(self, state: FleetState, b: Array) -> tuple[Array, Array]:
        """``J_f^T J_f`` and ``J_f^T b`` from the edges' unit vectors, in O(m) work.

        Block ``(i, j)`` of ``J_f^T J_f`` is ``-n n^T`` for an edge ``ij`` and block ``(i, i)`` the
        sum of ``n n^T`` over the edges at ``i`` (dense ``J^T J`` would cost O(m n^2)).
        """
        unit = self._geometry(state)[1]
        n = self.n
        outer = unit[:, :, None] * unit[:, None, :]  # (m, 2, 2)
        k4 = np.zeros((n, 2, n, 2))
        i, j = self.edges[:, 0], self.edges[:, 1]
        k4[i, :, j, :] = -outer
        k4[j, :, i, :] = -outer
        idx = np.arange(n)
        k4[idx, :, idx, :] = (self._abs_inc.T @ outer.reshape(-1, 4)).reshape(n, 2, 2)
        rhs = (self._inc.T @ (unit * b[:, None])).reshape(2 * n)
        return k4.reshape(2 * n, 2 * n), rhs

    @staticmethod
    def _objective_eigh(jac: Array, b: Array, k: Array, rhs: Array) -> Objective:
        """Null space and min-norm solution from the eigenvectors of ``K = J_f^T J_f``.

        One LAPACK call; used for small fleets (cheaper than the rigid-motion basis, a Cholesky
        check and a solve) and as the fallback for rank-deficient frameworks.
        """
        lam, vec = linalg.eigh(k)  # ascending
        values = lam.tolist()
        q = bisect.bisect_right(values, RANK_TOL * max(values[-1], 1e-300))
        vr = vec[:, q:]
        sol: Array = vr.dot(rhs.dot(vr) / lam[q:])
        null: Array = vec[:, :q]
        return Objective(jac, b, null, sol)
