"""Strict-priority hierarchical QP over wheel speeds (eq. 23-24, Table I), on proxsuite.

This is the only module that calls proxsuite (its small QPs go to :mod:`fleetd.control.smallqp`
first). Design (see ``docs/control.md``):

1. **Wheel speeds are the decision variables.** ``w = (omega_l1, omega_r1, ...)`` [rad/s], so the
   wheel limits (eq. 21-22) are box bounds, hard at every level (``w = 0`` always meets them).
   Commands are ``u_i = M_i w_i`` and offset-point velocities ``v_i = G_i w_i`` with
   ``G_i = B(theta_i) M_i`` (eq. 5, 21). Tasks give rows in ``v``; they are composed with the
   per-robot ``2 x 2`` blocks once per level, never as dense ``2n x 2n`` products.
2. **Strict priority by null-space parametrization.** After level ``k`` the optimal set is
   ``w = x_k + N_k z`` (intersected with the inequalities kept so far), ``N_k`` a basis of the
   null space of the objectives so far; the next level is solved over ``z``. Level ``k``'s
   residual is therefore preserved to machine precision. For the formation level the null space is
   the three rigid motions of the offset points (given by the task).
3. **Soft inequalities** (obstacles), lexicographically before their level's objective (Escande
   et al.): rows met at the current point stay hard; otherwise a first QP finds the least slack
   ``min ||s||^2`` and the violated rows are relaxed by it. When they can be met the answer is
   exactly the paper's. Inequalities of earlier levels (relaxed or not) stay at later levels.
4. **Final minimal-norm choice**: over what is left of the null space, ``min ||u||^2`` (the paper's
   pseudo-inverse choice, in ``(v, omega)`` space) under every inequality.
5. **Fast paths**: when a level's least-squares solution meets every inequality and the box it is
   the QP optimum and no QP is solved. Otherwise the previous tick's active set is tried
   first (its KKT system, accepted only when the KKT conditions hold, so the answer is exact);
   then, for QPs of at most :data:`fleetd.control.smallqp.MAX_VARS` variables, the exact
   active-set solver of :mod:`fleetd.control.smallqp` (bounded work, its active set checked by
   the same KKT test); then proxsuite, whose workspaces are kept from tick to tick and warm
   started. Every proxsuite answer is polished the same way (its active set's KKT system); a
   warm answer that cannot be polished, or does not report solved, is redone cold.
6. **Bounded work**: every proxsuite call stops after ``max_iter`` outer iterations of at most
   ``max_iter_in`` inner ones (:data:`MAX_ITER`, :data:`MAX_ITER_IN`); a QP makes at most three
   calls. Degenerate QPs (the current point on a corner of the box): a cold solve is retried
   with the other preconditioning, then the current point is tested for optimality directly.
7. **Never fails**: when a QP still does not solve, :meth:`HQPSolver.solve` returns the last
   verified feasible point (the previous level's answer, or zero), with ``solved=False`` and a
   status saying what happened.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from proxsuite import proxqp

from fleetd.control import linalg, smallqp
from fleetd.control.tasks.base import (
    Array,
    FleetState,
    Inequality,
    InequalityTask,
    Objective,
    Task,
)
from fleetd.control.tasks.wheel_limits import WheelSpeedLimit
from fleetd.errors import ControlError, NoSolutionFound

FEAS_TOL = 1e-9
"""Tolerance of the fast-path feasibility checks [rad/s for the box, m/s for rows]."""
QP_FEAS_TOL = 1e-6
"""Largest constraint violation accepted from a QP solution before it counts as failed."""
RANK_TOL = 1e-9
"""Relative singular value below which a direction counts as free (null space) [-]."""
NULL_REG = 1e-10
"""Relative weight of the term that makes a full-space level's QP strictly convex [-]."""
RELAX_MARGIN = 1e-9
"""Added to a relaxed row so that the slack QP's own point stays strictly feasible [m/s]."""
MAX_ITER = 30
"""proxsuite's outer iteration limit per call (``HQPSolver(max_iter=...)``) [-]."""
MAX_ITER_IN = 5
"""proxsuite's inner iteration limit per outer iteration (``HQPSolver(max_iter_in=...)``) [-]."""
_INF = 1e20
_SOLVED = proxqp.QPSolverOutput.PROXQP_SOLVED
_MAX_ITER = proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED


@dataclass(frozen=True)
class Level:
    """One priority level: equality tasks minimized subject to inequality tasks.

    The wheel speed limits apply to every level and are not listed here.
    """

    tasks: tuple[Task, ...] = ()
    constraints: tuple[InequalityTask, ...] = ()
    name: str = ""


class WheelMap:
    """Per-robot ``2 x 2`` maps of one tick and the wheel box.

    Attributes:
        Ginv: ``(n, 2, 2)``, ``w_i = Ginv_i v_i``: wheel speeds of an offset-point velocity
            [rad/s per m/s] (``Ginv = W B(theta)^-1``, eq. 5 and 21).
        M: ``(n, 2, 2)``, ``u_i = M_i w_i`` [m, m/m] (the inverse of eq. 21).
        lower: ``(2n,)`` wheel speed lower bounds [rad/s].
        upper: ``(2n,)`` wheel speed upper bounds [rad/s].
        mid: ``(2n,)`` middle of the box [rad/s].
        half: ``(2n,)`` half width of the box [rad/s].

    ``G`` (``v_i = G_i w_i``, ``G = B(theta) M``) is computed on first use.
    """

    _SIGN = np.array([[1.0], [-1.0]])
    _PLUS_MINUS = np.array([1.0, -1.0])
    _SWAP = np.array([[0.0, -1.0], [1.0, 0.0]])  # (c, s) @ _SWAP = (s, -c)

    def __init__(self, cs: Array, offset: Array, limits: WheelSpeedLimit) -> None:
        """Build the maps from ``cs`` ``(n, 2)`` = ``(cos, sin)`` of the headings, offsets [m]."""
        self._cs = cs
        self._offset = offset
        self._limits = limits
        sc = cs.dot(self._SWAP)  # (s, -c)
        self._sc = sc
        alpha, beta = limits.ginv_coefficients(offset)  # (n, 1): 1/r and b / (2 r l)
        # Ginv rows: alpha (c, s) +- beta (s, -c).
        self.Ginv: Array = (alpha * cs)[:, None, :] + (beta * sc)[:, None, :] * self._SIGN
        self.M: Array = limits.inverse
        self.lower, self.upper = limits.bounds()
        self.mid, self.half = limits.mid, limits.half
        self._G: Array | None = None

    @classmethod
    def build(cls, theta: Array, offset: Array, limits: WheelSpeedLimit) -> WheelMap:
        """The maps at headings ``theta`` ``(n,)`` [rad] with offsets ``l`` ``(n,)`` [m]."""
        th = np.asarray(theta, dtype=float)
        cs = np.stack([np.cos(th), np.sin(th)], axis=1)
        off = np.broadcast_to(np.asarray(offset, dtype=float), th.shape)
        return cls(cs, off, limits)

    @property
    def G(self) -> Array:
        """``(n, 2, 2)``, ``v_i = G_i w_i`` [m/s per rad/s]."""
        if self._G is None:
            lim = self._limits
            gamma = lim.half_radius[:, None, None]  # r / 2
            delta = (lim.radius_over_track * self._offset)[:, None, None]  # l r / b
            # G rows: (r/2) (c, s)_i (1, 1) + (l r / b) (s, -c)_i (1, -1).
            self._G = gamma * self._cs[:, :, None] + delta * self._sc[:, :, None] * self._PLUS_MINUS
        return self._G

    def to_v(self, w: Array) -> Array:
        """Offset-point velocities ``(2n,)`` [m/s] of wheel speeds ``w`` ``(2n,)`` [rad/s]."""
        return _blockwise(self.G, w)

    def to_u(self, w: Array) -> Array:
        """Commands ``(n, 2)`` [m/s, rad/s] of wheel speeds ``w`` ``(2n,)`` [rad/s]."""
        return self._limits.inverse_dense.dot(w).reshape(len(self.M), 2)


class LevelData(NamedTuple):
    """A level's numbers at one tick: the stacked objective and the stacked soft rows."""

    objective: Objective | None
    inequality: Inequality | None
    name: str = ""


class HQPProblem(NamedTuple):
    """Everything one solve needs: the levels (in ``v`` space) and the wheel map."""

    levels: tuple[LevelData, ...]
    wheel_map: WheelMap


def objective_key(level: int, q: int, rows: int) -> tuple[Any, ...]:
    """The key of a level's objective QP over a general frame.

    ``q`` free dimensions and ``rows`` rows (the box's ``2n`` and the inequalities kept so far).
    """
    return (level, "objective", q, rows, False)


def stack_objectives(objectives: Sequence[Objective]) -> Objective | None:
    """Stack several objectives of one level (null-space/solution hints kept only for one)."""
    if not objectives:
        return None
    if len(objectives) == 1:
        return objectives[0]
    return Objective(
        np.vstack([o.A for o in objectives]), np.concatenate([o.b for o in objectives])
    )


def stack_inequalities(rows: Sequence[Inequality]) -> Inequality | None:
    """Stack the inequality rows of one level; None when there are none."""
    rows = [r for r in rows if len(r.d)]
    if not rows:
        return None
    if len(rows) == 1:
        return rows[0]
    return Inequality(
        np.vstack([r.C for r in rows]),
        np.concatenate([r.d for r in rows]),
        "+".join(r.name for r in rows),
    )


def build_problem(
    hierarchy: Sequence[Level], state: FleetState, limits: WheelSpeedLimit
) -> HQPProblem:
    """Evaluate every task of ``hierarchy`` at ``state`` (building is separate from solving)."""
    levels = []
    for lvl in hierarchy:
        tasks, cons = lvl.tasks, lvl.constraints
        if len(tasks) == 1:  # the usual case: no stacking
            obj: Objective | None = tasks[0].compute_objective(state)
        else:
            obj = stack_objectives([t.compute_objective(state) for t in tasks])
        if len(cons) == 1:
            only = cons[0].compute_inequality(state)
            rows: Inequality | None = only if len(only.d) else None
        else:
            rows = stack_inequalities([c.compute_inequality(state) for c in cons])
        levels.append(LevelData(obj, rows, lvl.name))
    return HQPProblem(tuple(levels), WheelMap(state.cs, state.offset, limits))


@dataclass(frozen=True)
class HQPSolution:
    """Result of one hierarchical solve.

    Attributes:
        w: ``(2n,)`` wheel speeds [rad/s], within the wheel limits.
        u: ``(n, 2)`` commands ``v`` [m/s], ``omega`` [rad/s].
        solved: every QP reported solved (fast paths count as solved).
        status: ``"solved"`` or why a fallback was used.
        level_residuals: ``||A_k v - b_k||`` per level with an objective [task units / s].
        slack: largest relaxation of an obstacle row [m/s] (0 when every row was met).
        qp_solves: number of proxsuite solves this call (0 = every level took a fast path).
        failed_level: index of the level whose QP failed, or None.
    """

    w: Array
    u: Array
    solved: bool
    status: str
    level_residuals: tuple[float, ...]
    slack: float
    qp_solves: int
    failed_level: int | None = None


def _blockwise(blocks: Array, mat: Array) -> Array:
    """``blockdiag(blocks) @ mat``, ``blocks`` ``(n, 2, 2)``, ``mat`` ``(2n,)`` or ``(2n, q)``."""
    n = len(blocks)
    if mat.ndim == 1:
        return (blocks @ mat.reshape(n, 2, 1)).reshape(2 * n)
    q = mat.shape[1]
    return (blocks @ mat.reshape(n, 2, q)).reshape(2 * n, q)


def _compose_rows(rows: Array, blocks: Array) -> Array:
    """``rows @ blockdiag(blocks)`` for ``rows`` ``(k, 2n)`` and ``blocks`` ``(n, 2, 2)``."""
    k = rows.shape[0]
    n = len(blocks)
    return np.einsum("knj,nji->kni", rows.reshape(k, n, 2), blocks).reshape(k, 2 * n)


def _in_box(w: Array, wm: WheelMap, tol: float) -> bool:
    return linalg.vmax(np.abs(w - wm.mid) - wm.half) <= tol


class _Frame:
    """The current optimal set ``w = xw + N z`` (``N`` None = identity, i.e. ``z = w - xw``).

    ``xv`` / ``Nv`` are the same in offset-point velocities (``G xw``, ``G Nw``); ``C v <= d``
    are the inequality rows kept so far (v space).
    """

    __slots__ = ("C", "Nv", "Nw", "d", "q", "xv", "xw")

    def __init__(
        self, xw: Array, xv: Array, Nw: Array | None, Nv: Array | None, C: Array, d: Array
    ) -> None:
        self.xw = xw  # (2n,) [rad/s]
        self.xv = xv  # (2n,) [m/s]
        self.Nw = Nw  # (2n, q)
        self.Nv = Nv  # (2n, q)
        self.C = C  # (k, 2n)
        self.d = d  # (k,)
        self.q: int = len(xw) if Nw is None else Nw.shape[1]  # dimension of the free set

    def rows_z(self, C: Array, d: Array, wm: WheelMap) -> tuple[Array, Array]:
        """Rows ``C v <= d`` as ``Cz z <= dz``."""
        cz = _compose_rows(C, wm.G) if self.Nv is None else C.dot(self.Nv)
        return cz, d - C.dot(self.xv)

    def point(self, z: Array, wm: WheelMap) -> tuple[Array, Array]:
        """``(w, v)`` of ``z``."""
        if self.Nw is None:
            w = self.xw + z
            return w, wm.to_v(w)
        assert self.Nv is not None
        return self.xw + self.Nw.dot(z), self.xv + self.Nv.dot(z)

    def feasible(self, w: Array, v: Array, wm: WheelMap, tol: float) -> bool:
        """Whether ``(w, v)`` meets the box and the rows kept so far, within ``tol``."""
        if not _in_box(w, wm, tol):
            return False
        return not len(self.d) or linalg.vmax(self.C.dot(v) - self.d) <= tol


class _Rows(NamedTuple):
    """The rows of one QP as ``lo <= C x <= hi``, the box (if any) appended as unit rows."""

    C: Array
    lo: Array
    hi: Array

    @classmethod
    def of(
        cls,
        n: int,
        C: Array | None,
        lo: Array | None,
        hi: Array | None,
        lbox: Array | None,
        ubox: Array | None,
    ) -> _Rows:
        parts_c, parts_lo, parts_hi = [], [], []
        if C is not None and lo is not None and hi is not None and len(lo):
            parts_c.append(C)
            parts_lo.append(lo)
            parts_hi.append(hi)
        if lbox is not None and ubox is not None:
            parts_c.append(np.eye(n))
            parts_lo.append(lbox)
            parts_hi.append(ubox)
        if not parts_c:
            return cls(np.zeros((0, n)), np.zeros(0), np.zeros(0))
        if len(parts_c) == 1:
            return cls(parts_c[0], parts_lo[0], parts_hi[0])
        return cls(np.vstack(parts_c), np.concatenate(parts_lo), np.concatenate(parts_hi))


@dataclass
class _Pool:
    """The QP solvers of the hierarchy: the previous active set, the exact small solver, proxsuite.

    A QP is answered by the first of: the previous tick's active set of the same (level, role,
    size) when its KKT conditions hold; :func:`fleetd.control.smallqp.solve` (a dense dual
    active-set method) for QPs of at most :data:`~fleetd.control.smallqp.MAX_VARS` variables,
    its answer kept when its active set passes the same KKT check; proxsuite, with workspaces
    kept per (role, size) and warm started, every call bounded by ``max_iter`` outer and
    ``max_iter_in`` inner iterations.

    Every answer is made exact by its active set: the rows where proxsuite's multipliers are
    non-zero are taken as equalities and the KKT system is solved; the point is kept when it
    meets every row and every multiplier has the sign of its bound (the KKT conditions of the
    convex QP, so it is an optimum to machine precision). Measured here: warm-started proxsuite
    answers were 1e-6 suboptimal although reported solved; the polished ones are not. The same
    test makes the previous tick's active set a guess tried first (most ticks keep their
    active set), and a warm solve that cannot be polished is redone cold.
    """

    eps_abs: float
    max_iter: int
    warm_start: bool
    max_iter_in: int = 1500
    active_set: bool = True
    qps: dict[tuple[Any, ...], Any] = field(default_factory=dict)
    active: dict[tuple[Any, ...], tuple[NDArray[Any], NDArray[Any]]] = field(default_factory=dict)
    solves: int = 0
    proxsuite_solves: int = 0
    kkt_hits: int = 0
    warm_failures: int = 0
    cold_solves: int = 0
    unpolished: int = 0
    origin_certified: int = 0
    degenerate: int = 0
    certified: int = 0
    active_set_solves: int = 0
    active_set_failures: int = 0
    active_set_iterations: int = 0
    active_set_max_iterations: int = 0
    proxsuite_iterations: int = 0
    proxsuite_max_iterations: int = 0
    proxsuite_limit_hits: int = 0

    def _new(self, n: int, n_in: int, box: bool) -> Any:
        qp = proxqp.dense.QP(n, 0, n_in, box_constraints=box)
        qp.settings.eps_abs = self.eps_abs
        qp.settings.eps_rel = 0.0
        # The hard bound of one call: at most max_iter * (max_iter_in + 1) inner iterations
        # (proxsuite runs an inner loop of up to max_iter_in + 1 steps per outer iteration).
        qp.settings.max_iter = self.max_iter
        qp.settings.max_iter_in = self.max_iter_in
        # Every QP built here is feasible (the current point meets every row: earlier levels'
        # answers do, and soft rows are relaxed first) and bounded (the wheel box bounds every
        # direction). proxsuite's default infeasibility tolerances declared such problems
        # "primal infeasible" (measured: a 3-variable level-2 QP whose origin is feasible), so
        # its infeasibility checks are made strict enough never to trigger.
        qp.settings.eps_primal_inf = 1e-14
        qp.settings.eps_dual_inf = 1e-14
        qp.settings.verbose = False
        qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
        return qp

    @staticmethod
    def _kkt(
        H: Array, g: Array, rows: _Rows, act: tuple[NDArray[Any], NDArray[Any]]
    ) -> Array | None:
        """Optimum of the QP if the rows ``act`` are its active set, else None.

        ``act = (rows, sign)``: ``sign`` +1 where the row sits at its upper bound, -1 at its
        lower bound. The equality-constrained KKT system is solved; the point is accepted only
        when it meets every row and every multiplier has the sign of its bound.
        """
        idx, sign = act
        C, lo, hi = rows
        a = C[idx]
        n = len(g)
        na = len(idx)
        if na > n:
            return None
        bound = np.where(sign > 0.0, hi[idx], lo[idx])
        # Stationarity H x + g + a^T mu = 0: mu >= 0 at an upper bound, <= 0 at a lower one.
        if n == na == 3:
            # A vertex: x from the active rows, mu from stationarity (two 3 x 3 solves).
            vertex = _solve3(a, bound)
            if vertex is None:
                return None
            x = vertex
            mu = _solve3(a.T, -(H.dot(x) + g))
            if mu is None:
                return None
            s0, s1, s2 = sign.tolist()
            m0, m1, m2 = mu.tolist()
            if min(m0 * s0, m1 * s1, m2 * s2) < -1e-10:
                return None
        else:
            kkt = np.zeros((n + na, n + na))
            kkt[:n, :n] = H
            kkt[:n, n:] = a.T
            kkt[n:, :n] = a
            try:
                sol = linalg.solve(kkt, np.concatenate((-g, bound)))
            except np.linalg.LinAlgError:
                return None
            if na and not linalg.vmin(sol[n:] * sign) >= -1e-10:
                return None
            x = sol[:n]
            if not linalg.all_finite(x):
                return None
        if len(lo):
            cx = C.dot(x)
            if not (linalg.vmin(cx - lo) >= -FEAS_TOL and linalg.vmin(hi - cx) >= -FEAS_TOL):
                return None
        return x

    def _degenerate(
        self, H: Array, g: Array, rows: _Rows, act: tuple[NDArray[Any], NDArray[Any]], x0: Array
    ) -> tuple[tuple[NDArray[Any], NDArray[Any]], Array] | None:
        """The optimum at a degenerate point: more rows with multipliers than variables.

        When several rows meet at the optimum (e.g. every wheel of a fleet driving straight
        at its limit) the multipliers are not unique and proxsuite's spread over all of them,
        so the KKT system of all those rows is over-determined. By Caratheodory's theorem some
        multipliers of the right signs use at most ``n`` of them: a basic non-negative solution
        of the stationarity condition at proxsuite's point ``x0`` (:func:`_nnls`) names them,
        and :meth:`_kkt` then checks that subset exactly. ``act``: the rows with multipliers and
        their signs. Returns the subset and its point, or None.
        """
        idx, sign = act
        normals = rows.C[idx] * sign[:, None]  # outward normals of the rows
        target = -(H.dot(x0) + g)
        support = _nnls(normals.T, target)
        if support is not None and 0 < len(support) <= len(g):
            sub = (idx[support], sign[support])
            x = self._kkt(H, g, rows, sub)
            if x is not None:
                self.degenerate += 1
                return sub, x
        return None

    def _keep(self, key: tuple[Any, ...], qp: Any) -> None:
        """Keep ``qp`` as the warm-start workspace of ``key`` (the 64 most recent keys)."""
        self.qps.pop(key, None)
        self.qps[key] = qp
        while len(self.qps) > 64:
            self.qps.pop(next(iter(self.qps)))

    def has_active(self, key: tuple[Any, ...]) -> bool:
        """Whether the last solve of ``key`` = ``(level, role, n, n_in, box)`` had active rows."""
        act = self.active.get(key) if self.warm_start else None
        return act is not None and len(act[0]) > 0

    def guess(self, key: tuple[Any, ...], H: Array, g: Array, rows: _Rows) -> Array | None:
        """The optimum when the active set of the last solve of ``key`` still holds, else None."""
        act = self.active.get(key) if self.warm_start else None
        if act is None or not len(act[0]):
            return None
        x = self._kkt(H, g, rows, act)
        if x is not None:
            self.solves += 1
            self.kkt_hits += 1
        return x

    def _polish(
        self, key: tuple[Any, ...], H: Array, g: Array, rows: _Rows, qp: Any
    ) -> Array | None:
        z = np.asarray(qp.results.z)
        if len(z) != len(rows.lo):
            return None
        scale = max(1.0, float(np.abs(z).max(initial=0.0)))
        idx = np.flatnonzero(np.abs(z) > 1e-9 * scale)
        act = (idx, np.where(z[idx] > 0.0, 1.0, -1.0))
        x = self._kkt(H, g, rows, act)
        if x is None and len(idx) > len(g):
            found = self._degenerate(H, g, rows, act, np.asarray(qp.results.x))
            if found is not None:
                act, x = found
        if x is not None:
            self._remember(key, act)
        return x

    def _remember(self, key: tuple[Any, ...], act: tuple[NDArray[Any], NDArray[Any]]) -> None:
        """Keep ``act`` as the active set of ``key`` for the next tick (the 64 newest keys)."""
        self.active.pop(key, None)
        self.active[key] = act
        while len(self.active) > 64:
            self.active.pop(next(iter(self.active)))

    def _exact_small(self, H: Array, g: Array, rows: _Rows) -> tuple[Array, Any] | None:
        """The small solver's answer certified by :meth:`_kkt`, with its active set, or None."""
        self.active_set_solves += 1
        res = smallqp.solve(H, g, rows.C, rows.lo, rows.hi)
        self.active_set_iterations += res.iterations
        self.active_set_max_iterations = max(self.active_set_max_iterations, res.iterations)
        if res.x is not None:
            act = (res.rows, res.signs)
            x = self._kkt(H, g, rows, act)
            if x is not None:
                return x, act
        self.active_set_failures += 1
        return None

    def _run(self, qp: Any) -> None:
        """One proxsuite solve, its iterations counted."""
        qp.solve()
        info = qp.results.info
        it = int(info.iter)
        self.proxsuite_iterations += it
        self.proxsuite_max_iterations = max(self.proxsuite_max_iterations, it)
        if info.status == _MAX_ITER:
            self.proxsuite_limit_hits += 1

    def solve(
        self,
        level: int,
        role: str,
        H: Array,
        g: Array,
        C: Array | None,
        lo: Array | None,
        hi: Array | None,
        lbox: Array | None = None,
        ubox: Array | None = None,
        try_kkt: bool = True,
    ) -> Array:
        """Solve ``min 1/2 x^T H x + g^T x`` s.t. ``lo <= C x <= hi``, ``lbox <= x <= ubox``.

        Raises:
            NoSolutionFound: neither a warm nor a cold solve reported solved.
        """
        n = len(g)
        n_in = 0 if C is None else C.shape[0]
        box = lbox is not None
        key = (level, role, n, n_in, box)
        rows = _Rows.of(n, C, lo, hi, lbox, ubox)
        if try_kkt:
            x = self.guess(key, H, g, rows)
            if x is not None:
                return x
        self.solves += 1
        if self.active_set and n <= smallqp.MAX_VARS:
            found = self._exact_small(H, g, rows)
            if found is not None:
                x, act = found
                self._remember(key, act)
                return x
        self.proxsuite_solves += 1
        qp = self.qps.get(key)
        if qp is not None and self.warm_start:
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            if box:
                qp.update(H=H, g=g, C=C, l=lo, u=hi, l_box=lbox, u_box=ubox)
            else:
                qp.update(H=H, g=g, C=C, l=lo, u=hi)
            self._run(qp)
            if qp.results.info.status == _SOLVED and np.isfinite(qp.results.x).all():
                x = self._polish(key, H, g, rows, qp)
                if x is not None:
                    return x
            self.warm_failures += 1
        status = None
        # Degenerate problems (the current point on a corner of the box, a thin feasible set,
        # many rows meeting at the optimum) made proxsuite stall with its Ruiz preconditioner;
        # without it, it solved them. The level-2 QPs (3 variables, tens of rows) are the ones
        # that degenerate: there the unpreconditioned solve goes first (measured: 0.07 s for a
        # QP that took 7.7 s with the preconditioner, tests/test_hqp.py).
        order = (False, True) if n <= 3 else (True, False)
        for precondition in order:
            self.cold_solves += 1
            qp = self._new(n, n_in, box)
            if box:
                qp.init(H, g, None, None, C, lo, hi, lbox, ubox, precondition)
            else:
                qp.init(H, g, None, None, C, lo, hi, precondition)
            self._run(qp)
            status = qp.results.info.status
            finite = bool(np.isfinite(qp.results.x).all())
            if status == _SOLVED and finite:
                self._keep(key, qp)
                x = self._polish(key, H, g, rows, qp)
                if x is not None:
                    return x
                self.unpolished += 1
                self.active.pop(key, None)
                return np.array(qp.results.x)
            if finite:
                # Out of iterations short of its tolerance (measured: degenerate 3-variable
                # level-2 QPs, many rows meeting at the optimum, whose x was already the
                # optimum to 1e-9): the answer counts when its active set is the optimum's.
                x = self._polish(key, H, g, rows, qp)
                if x is not None:
                    self.certified += 1
                    self._keep(key, qp)
                    return x
        if _origin_is_optimal(H, g, rows):
            self.origin_certified += 1
            return np.zeros(n)
        raise NoSolutionFound(
            level,
            str(status).rsplit(".", 1)[-1],
            {"H": H, "g": g, "C": C, "l": lo, "u": hi, "l_box": lbox, "u_box": ubox},
        )


class HQPSolver:
    """Solves :class:`HQPProblem` hierarchies with strict priorities; keeps its workspaces.

    Args:
        eps_abs: proxsuite absolute tolerance [-].
        max_iter: proxsuite's outer iteration limit per call.
        warm_start: reuse the previous tick's QP of the same role and size as a warm start
            (proxsuite warm start, and the previous active set as a KKT-checked guess).
        max_iter_in: proxsuite's inner iteration limit per outer iteration; one call runs at
            most ``max_iter * (max_iter_in + 1)`` inner iterations.
        active_set: solve QPs of at most :data:`fleetd.control.smallqp.MAX_VARS` variables
            with the exact active-set solver before proxsuite.

    Raises:
        ControlError: ``eps_abs`` not > 0, or an iteration limit that is not an integer >= 1.
    """

    def __init__(
        self,
        eps_abs: float = 1e-9,
        max_iter: int = MAX_ITER,
        warm_start: bool = True,
        max_iter_in: int = MAX_ITER_IN,
        active_set: bool = True,
    ):
        if not eps_abs > 0:
            raise ControlError(f"eps_abs must be > 0, got {eps_abs}")
        for name, value in (("max_iter", max_iter), ("max_iter_in", max_iter_in)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ControlError(f"{name} must be an integer >= 1, got {value!r}")
        self._pool = _Pool(eps_abs, max_iter, warm_start, max_iter_in, bool(active_set))

    @property
    def stats(self) -> dict[str, int]:
        """Counters since construction.

        ``solves`` (QPs the hierarchy needed), ``proxsuite_solves``, ``kkt_hits`` (QPs answered
        by the previous active set), ``warm_failures`` (warm solves redone cold),
        ``cold_solves``, ``unpolished`` (cold answers whose active set could not be verified,
        used as proxsuite returned them), ``origin_certified`` (QPs proxsuite could not solve
        whose current point was proven optimal instead), ``degenerate`` (answers polished at a
        point where more rows than variables carry multipliers, by a subset of them),
        ``certified`` (answers of a proxsuite solve that ran out of iterations, kept because
        their active set passed the KKT check), ``active_set_solves`` (QPs given to the exact
        small solver), ``active_set_failures`` (of those, the ones it did not answer: iteration
        bound, infeasible, not strictly convex, or an active set the KKT check refused; they
        went on to proxsuite), ``active_set_iterations`` (its steps, summed) and
        ``active_set_max_iterations`` (its most steps on one QP), ``proxsuite_iterations``
        (proxsuite's inner iterations, summed over its calls), ``proxsuite_max_iterations``
        (its most on one call, at most ``max_iter * (max_iter_in + 1)``) and
        ``proxsuite_limit_hits`` (calls that stopped at that bound).
        """
        p = self._pool
        return {
            "solves": p.solves,
            "proxsuite_solves": p.proxsuite_solves,
            "kkt_hits": p.kkt_hits,
            "warm_failures": p.warm_failures,
            "cold_solves": p.cold_solves,
            "unpolished": p.unpolished,
            "origin_certified": p.origin_certified,
            "degenerate": p.degenerate,
            "certified": p.certified,
            "active_set_solves": p.active_set_solves,
            "active_set_failures": p.active_set_failures,
            "active_set_iterations": p.active_set_iterations,
            "active_set_max_iterations": p.active_set_max_iterations,
            "proxsuite_iterations": p.proxsuite_iterations,
            "proxsuite_max_iterations": p.proxsuite_max_iterations,
            "proxsuite_limit_hits": p.proxsuite_limit_hits,
        }

    def previous_active(self, key: tuple[Any, ...]) -> tuple[NDArray[Any], NDArray[Any]] | None:
        """The active set ``(rows, signs)`` of the last proxsuite solve of ``key``, or None.

        None: none, empty, or no warm start. ``key``: :func:`objective_key`. For
        :mod:`fleetd.control.compiled`, which tries it as this solver would.
        """
        return self._pool.active.get(key) if self._pool.has_active(key) else None

    def count_fast(self, kkt_hit: bool) -> None:
        """Count a hierarchy answered by :mod:`fleetd.control.compiled` in :attr:`stats`.

        A level answered by the previous active set is a solve and a KKT hit, as here.
        """
        if kkt_hit:
            self._pool.solves += 1
            self._pool.kkt_hits += 1

    def reset(self) -> None:
        """Forget every workspace and active set (the next solves are cold)."""
        self._pool.qps.clear()
        self._pool.active.clear()

    # -- the hierarchy ---------------------------------------------------------------------------

    def solve(self, problem: HQPProblem) -> HQPSolution:
        """Solve the hierarchy. Never raises on numerical failure (see the module docstring)."""
        wm = problem.wheel_map
        n2 = len(wm.lower)
        zero = _zeros(n2)
        fr = _Frame(zero, zero, None, None, _no_rows(n2), _NO_D)
        start = self._pool.solves
        slack = 0.0
        status = "solved"
        failed: int | None = None
        for k, lvl in enumerate(problem.levels):
            try:
                fr, s = self._level(k, lvl, fr, wm)
            except NoSolutionFound as exc:
                failed = k
                status = (
                    f"level {k + 1} ({lvl.name or 'unnamed'}) QP did not solve ({exc.status}); "
                    + ("returned zero" if k == 0 else f"returned the level-{k} command")
                )
                break
            slack = max(slack, s)
        if failed is None and fr.q > 0:
            try:
                fr = self._final(len(problem.levels), fr, wm)
            except NoSolutionFound as exc:
                failed = len(problem.levels)
                status = (
                    f"minimal-norm QP did not solve ({exc.status}); "
                    "returned the last level's command"
                )
        w = np.minimum(np.maximum(fr.xw, wm.lower), wm.upper)
        # Clipping only removes rounding at the box's faces (<= FEAS_TOL): the residuals of
        # the unclipped v are then those of w to ~1e-9 [m/s], and the G map is not needed.
        v = fr.xv if linalg.vmax(np.abs(w - fr.xw)) <= FEAS_TOL else wm.to_v(w)
        res: list[float] = []
        for lvl in problem.levels:
            if lvl.objective is not None:
                r = lvl.objective.A.dot(v) - lvl.objective.b
                res.append(math.sqrt(float(r.dot(r))))
        residuals = tuple(res)
        return HQPSolution(
            w=w,
            u=wm.to_u(w),
            solved=failed is None,
            status=status,
            level_residuals=residuals,
            slack=slack if slack > RELAX_MARGIN else 0.0,
            qp_solves=self._pool.solves - start,
            failed_level=failed,
        )

    def _general_rows(
        self, fr: _Frame, cz: Array, dz: Array, wm: WheelMap
    ) -> tuple[Array, Array, Array]:
        """Box rows ``l - xw <= Nw z <= u - xw`` stacked over ``cz z <= dz`` (general frame)."""
        assert fr.Nw is not None
        if not len(dz):
            return fr.Nw, wm.lower - fr.xw, wm.upper - fr.xw
        return (
            np.concatenate((fr.Nw, cz)),
            np.concatenate((wm.lower - fr.xw, _minus_inf(len(dz)))),
            np.concatenate((wm.upper - fr.xw, dz)),
        )

    def _qp(
        self, k: int, role: str, fr: _Frame, H: Array, g: Array, C: Array, d: Array, wm: WheelMap
    ) -> Array:
        """``min 1/2 z^T H z + g^T z`` over the frame's box and the rows ``C v <= d``."""
        cz, dz = fr.rows_z(C, d, wm)
        nrow = len(dz)
        if fr.Nw is None:
            lbox, ubox = wm.lower - fr.xw, wm.upper - fr.xw
            if nrow:
                z = self._pool.solve(k, role, H, g, cz, np.full(nrow, -_INF), dz, lbox, ubox)
            else:
                z = self._pool.solve(k, role, H, g, None, None, None, lbox, ubox)
            return np.minimum(np.maximum(z, lbox), ubox)
        cc, lo, hi = self._general_rows(fr, cz, dz, wm)
        return self._pool.solve(k, role, H, g, cc, lo, hi)

    def _check(
        self, k: int, role: str, fr: _Frame, z: Array, C: Array, d: Array, wm: WheelMap
    ) -> tuple[Array, Array]:
        w, v = fr.point(z, wm)
        if not _in_box(w, wm, QP_FEAS_TOL) or (
            len(d) and not linalg.vmax(C.dot(v) - d) <= QP_FEAS_TOL
        ):
            raise NoSolutionFound(k, f"{role} QP answer violates its constraints")
        return w, v

    def _level(self, k: int, lvl: LevelData, fr: _Frame, wm: WheelMap) -> tuple[_Frame, float]:
        slack = 0.0
        C, d = fr.C, fr.d
        cz_new: Array | None = None  # this level's rows in z (general frames)
        dz_new: Array | None = None
        if lvl.inequality is not None:
            ci, di = lvl.inequality.C, lvl.inequality.d
            if fr.Nv is None:
                margin = di - ci.dot(fr.xv)  # >= 0: met at the current point
            else:
                cz_new, margin = fr.rows_z(ci, di, wm)
                dz_new = margin
            if not linalg.vmin(margin) >= -FEAS_TOL:
                relax = self._slack(k, fr, ci, di, wm)
                slack = float(relax.max(initial=0.0))
                grow = np.where(relax > 0.0, relax + RELAX_MARGIN, 0.0)
                di = di + grow
                if dz_new is not None:
                    dz_new = dz_new + grow
            if len(fr.d):
                C, d = np.vstack((C, ci)), np.concatenate((d, di))
                cz_new = dz_new = None
            else:
                C, d = ci, di
        obj = lvl.objective
        nxt = _Frame(fr.xw, fr.xv, fr.Nw, fr.Nv, C, d)  # the frame with this level's rows
        if obj is None or fr.q == 0:
            return nxt, slack
        if fr.Nw is None:
            if obj.nullspace is not None and obj.solution is not None:
                # Hinted (the formation): least-squares solution and null space in v space.
                nv = obj.nullspace
                both = _blockwise(wm.Ginv, np.concatenate((obj.solution[:, None], nv), axis=1))
                cand = (both[:, 0], obj.solution)
                nw = both[:, 1:]
                if nxt.feasible(cand[0], cand[1], wm, FEAS_TOL):
                    return _Frame(cand[0], cand[1], nw, nv, C, d), slack
                az = _compose_rows(obj.A, wm.G)
                bz = obj.b - obj.A.dot(fr.xv)
            else:
                az = _compose_rows(obj.A, wm.G)
                bz = obj.b - obj.A.dot(fr.xv)
                z_ls, nw = _least_squares(az, bz)
                nv = _blockwise(wm.G, nw)
                cand = fr.point(z_ls, wm)
                if nxt.feasible(cand[0], cand[1], wm, FEAS_TOL):
                    return _Frame(cand[0], cand[1], nw, nv, C, d), slack
            at = az.T
            H = at.dot(az)
            if nw.shape[1]:
                # H is singular along the level's null space (the formation's rigid motions):
                # a tiny term there makes the optimum unique, so that its active set can be
                # verified exactly (KKT polish), at a cost of ~1e-10 relative in the objective.
                H = H + (NULL_REG * max(float(H.diagonal().max()), 1e-12)) * nw.dot(nw.T)
            z = self._qp(k, "objective", fr, H, -at.dot(bz), C, d, wm)
            w, v = self._check(k, "objective", fr, z, C, d, wm)
            return _Frame(w, v, nw, nv, C, d), slack
        # General frame: a small problem in z.
        assert fr.Nv is not None
        az = obj.A.dot(fr.Nv)
        bz = obj.b - obj.A.dot(fr.xv)
        z_ls, null_z = _least_squares(az, bz)
        if null_z.shape[1]:
            nw, nv = fr.Nw.dot(null_z), fr.Nv.dot(null_z)
        else:
            nw = nv = _empty(len(fr.xw))
        if cz_new is None or dz_new is None:
            cz_new, dz_new = fr.rows_z(C, d, wm)
        key = objective_key(k, fr.q, len(wm.lower) + len(d))
        pool = self._pool
        rows: tuple[Array, Array, Array] | None = None
        if pool.has_active(key):
            # The previous tick's active set first: exact when its KKT conditions hold.
            rows = self._general_rows(fr, cz_new, dz_new, wm)
            H, g = _objective_qp(az, bz, null_z)
            guess = pool.guess(key, H, g, _Rows(*rows))
            if guess is not None:
                w, v = fr.point(guess, wm)
                return _Frame(w, v, nw, nv, C, d), slack
        w, v = fr.point(z_ls, wm)
        if nxt.feasible(w, v, wm, FEAS_TOL):
            return _Frame(w, v, nw, nv, C, d), slack
        if rows is None:
            rows = self._general_rows(fr, cz_new, dz_new, wm)
            H, g = _objective_qp(az, bz, null_z)
        z = pool.solve(k, "objective", H, g, *rows, try_kkt=False)
        w, v = self._check(k, "objective", fr, z, C, d, wm)
        return _Frame(w, v, nw, nv, C, d), slack

    def _slack(self, k: int, fr: _Frame, ci: Array, di: Array, wm: WheelMap) -> Array:
        """Least relaxation ``s >= 0`` of the rows ``ci v <= di + s`` (min ``||s||^2``).

        The frame's box and earlier rows stay hard. Returns ``s`` per row [m/s].
        """
        czi, dzi = fr.rows_z(ci, di, wm)
        q = fr.q
        if q == 0:
            return np.maximum(-dzi, 0.0)
        ks = len(dzi)
        cz_prev, dz_prev = fr.rows_z(fr.C, fr.d, wm)
        H = np.zeros((q + ks, q + ks))
        H[q:, q:] = np.eye(ks)
        # z is free in the objective: the tiny term of a full-space level makes the QP strictly
        # convex (the least slack moves by about NULL_REG ||z||^2 / ||s||, see docs/control.md)
        H[:q, :q] = NULL_REG * np.eye(q)
        g = np.zeros(q + ks)
        rows = [np.hstack([czi, -np.eye(ks)])]
        lo = [np.full(ks, -_INF)]
        hi = [dzi]
        if len(dz_prev):
            rows.append(np.hstack([cz_prev, np.zeros((len(dz_prev), ks))]))
            lo.append(np.full(len(dz_prev), -_INF))
            hi.append(dz_prev)
        if fr.Nw is None:
            lbox = np.concatenate([wm.lower - fr.xw, np.zeros(ks)])
            ubox = np.concatenate([wm.upper - fr.xw, np.full(ks, _INF)])
        else:
            rows.append(np.hstack([fr.Nw, np.zeros((len(fr.xw), ks))]))
            lo.append(wm.lower - fr.xw)
            hi.append(wm.upper - fr.xw)
            lbox = np.concatenate([np.full(q, -_INF), np.zeros(ks)])
            ubox = np.full(q + ks, _INF)
        y = self._pool.solve(
            k, "slack", H, g, np.vstack(rows), np.concatenate(lo), np.concatenate(hi), lbox, ubox
        )
        z = y[:q]
        if fr.Nw is None:
            z = np.minimum(np.maximum(z, wm.lower - fr.xw), wm.upper - fr.xw)
        w, v = fr.point(z, wm)
        if not fr.feasible(w, v, wm, QP_FEAS_TOL):
            raise NoSolutionFound(k, "slack QP answer violates its constraints")
        return np.maximum(ci.dot(v) - di, 0.0)

    def _final(self, k: int, fr: _Frame, wm: WheelMap) -> _Frame:
        """Minimal ``||u||^2 = ||M w||^2`` over the remaining null space, under every row."""
        mx = _blockwise(wm.M, fr.xw)
        if fr.Nw is None:
            n = len(wm.M)
            mn = np.zeros((2 * n, 2 * n))
            idx = np.arange(n)
            mn.reshape(n, 2, n, 2)[idx, :, idx, :] = wm.M
        else:
            mn = _blockwise(wm.M, fr.Nw)
        mt = mn.T
        H = mt.dot(mn)
        g = mt.dot(mx)
        try:
            z: Array = linalg.solve(H, -g)
        except np.linalg.LinAlgError:
            z = np.asarray(np.linalg.lstsq(H, -g, rcond=None)[0], dtype=np.float64)
        w, v = fr.point(z, wm)
        if not fr.feasible(w, v, wm, FEAS_TOL):
            z = self._qp(k, "final", fr, H, g, fr.C, fr.d, wm)
            w, v = self._check(k, "final", fr, z, fr.C, fr.d, wm)
        empty = _empty(len(fr.xw))
        return _Frame(w, v, empty, empty, fr.C, fr.d)


_CONSTANTS: dict[tuple[str, int], Array] = {}


def _constant(kind: str, n: int) -> Array:
    """Read-only constant arrays, made once per size."""
    a = _CONSTANTS.get((kind, n))
    if a is None:
        if kind == "zeros":
            a = np.zeros(n)
        elif kind == "-inf":
            a = np.full(n, -_INF)
        elif kind == "empty":
            a = np.zeros((n, 0))
        else:
            a = np.zeros((0, n))
        a.setflags(write=False)
        _CONSTANTS[(kind, n)] = a
    return a


_NO_D = _constant("zeros", 0)


def _zeros(n: int) -> Array:
    return _constant("zeros", n)


def _minus_inf(n: int) -> Array:
    return _constant("-inf", n)


def _empty(n: int) -> Array:
    return _constant("empty", n)


def _no_rows(n: int) -> Array:
    return _constant("rows", n)


def _objective_qp(az: Array, bz: Array, null: Array) -> tuple[Array, Array]:
    """``H = az^T az``, ``g = -az^T bz`` of ``min ||az z - bz||^2``, strictly convex.

    ``null``: an orthonormal basis of ``null(az)``. When it is not empty the level leaves those
    directions free, and the tiny term of a full-space level (``NULL_REG`` relative, along the
    null space) makes the optimum unique, so that its active set can be verified exactly.
    """
    at = az.T
    H = at.dot(az)
    if null.shape[1]:
        H = H + (NULL_REG * max(float(H.diagonal().max()), 1e-12)) * null.dot(null.T)
    return H, -at.dot(bz)


def _least_squares(az: Array, bz: Array) -> tuple[Array, Array]:
    """Min-norm least-squares solution of ``az z = bz`` and an orthonormal basis of null(az)."""
    r, q = az.shape
    if r == q == 3:
        z = _solve3(az, bz)
        if z is not None:
            return z, _EMPTY3
    elif r == q:
        # Full-rank certificate without an SVD: sigma_min / sigma_max >= |det| / ||az||_F^q.
        det = abs(float(np.linalg.det(az)))
        fro = math.sqrt(float(np.vdot(az, az)))
        if fro > 0.0 and det >= RANK_TOL * fro**q:
            return linalg.solve(az, bz), np.zeros((q, 0))
    if r == 0:
        return np.zeros(q), np.eye(q)
    u_, s_, vt = np.linalg.svd(az, full_matrices=True)
    top = float(s_[0]) if len(s_) else 0.0
    rank = int(np.count_nonzero(s_ > RANK_TOL * top)) if top > 0.0 else 0
    z = vt[:rank].T @ ((u_[:, :rank].T @ bz) / s_[:rank])
    return np.asarray(z, dtype=np.float64), np.asarray(vt[rank:].T, dtype=np.float64)


_EMPTY3 = np.zeros((3, 0))


def _nnls(A: Array, t: Array, max_iter: int = 50) -> NDArray[Any] | None:
    """The support of a basic solution of ``A mu = t``, ``mu >= 0`` (Lawson and Hanson).

    ``A`` is ``(n, k)`` with ``k`` possibly much larger than ``n``; the passive set stays
    linearly independent, so the support has at most ``n`` columns. Returns the sorted column
    indices, or None when no such solution exists to ``1e-9`` relative (or the iterations run
    out).
    """
    n, k = A.shape
    mu = np.zeros(k)
    passive: list[int] = []
    tol = 1e-12 * max(1.0, float(np.abs(A).max(initial=0.0)) * float(np.abs(t).max(initial=0.0)))
    for _ in range(max_iter):
        w = A.T.dot(t - A.dot(mu))
        free = [j for j in range(k) if j not in passive and w[j] > tol]
        if not free or len(passive) >= n:
            break
        passive.append(max(free, key=lambda j: w[j]))
        while True:
            cols = A[:, passive]
            sol = np.linalg.lstsq(cols, t, rcond=None)[0]
            if sol.min() > 0.0:
                mu[:] = 0.0
                mu[passive] = sol
                break
            cur = mu[passive]
            neg = sol <= 0.0
            step = float(np.min(cur[neg] / (cur[neg] - sol[neg])))
            new = cur + step * (sol - cur)
            mu[:] = 0.0
            mu[passive] = new
            passive = [j for j, v in zip(passive, new, strict=True) if v > 1e-15]
            if not passive:
                break
    res = float(np.linalg.norm(A.dot(mu) - t))
    if res > 1e-9 * max(1.0, float(np.linalg.norm(t))):
        return None
    return np.array(sorted(passive), dtype=np.int64)


def _origin_is_optimal(H: Array, g: Array, rows: _Rows, max_tight: int = 12) -> bool:
    """Whether ``x = 0`` is an optimum of ``min 1/2 x^T H x + g^T x`` s.t. ``lo <= C x <= hi``.

    Used when proxsuite cannot solve a degenerate 3-variable QP whose origin (the previous
    level's answer) is feasible and sits on several rows at once. ``x = 0`` is optimal iff
    ``-g`` is a non-negative combination of the outward normals of the rows tight there; by
    Caratheodory's theorem three independent ones suffice, so every triple is tried.
    """
    C, lo, hi = rows
    n = len(g)
    tol = FEAS_TOL
    if n != 3 or (len(lo) and (lo.max() > tol or hi.min() < -tol)):
        return False
    if float(np.abs(g).max(initial=0.0)) <= 1e-14:
        return True
    normals = np.concatenate((C[np.abs(hi) <= tol], -C[np.abs(lo) <= tol]))
    if not 3 <= len(normals) <= max_tight:
        return False
    target = -g
    k = len(normals)
    for i in range(k):
        for j in range(i + 1, k):
            for m in range(j + 1, k):
                mu = _solve3(normals[[i, j, m]].T, target)
                if mu is not None and float(mu.min()) >= -1e-12:
                    return True
    return False


def _solve3(az: Array, bz: Array) -> Array | None:
    """``az^-1 bz`` for a ``3 x 3`` ``az`` by cofactors, or None when not certainly full rank.

    Certificate: ``sigma_min / sigma_max >= |det| / ||az||_F^3 >= RANK_TOL``.
    """
    (a, b, c), (d, e, f), (g, h, i) = az.tolist()
    x, y, z = bz.tolist()
    c00, c01, c02 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    fro2 = a * a + b * b + c * c + d * d + e * e + f * f + g * g + h * h + i * i
    if not abs(det) >= RANK_TOL * fro2 * math.sqrt(fro2) or fro2 == 0.0:
        return None
    c10, c11, c12 = c * h - b * i, a * i - c * g, b * g - a * h
    c20, c21, c22 = b * f - c * e, c * d - a * f, a * e - b * d
    inv = 1.0 / det
    return np.array(
        [
            (c00 * x + c10 * y + c20 * z) * inv,
            (c01 * x + c11 * y + c21 * z) * inv,
            (c02 * x + c12 * y + c22 * z) * inv,
        ]
    )
