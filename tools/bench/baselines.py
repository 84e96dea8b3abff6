"""The two things a user would otherwise write: the S2 HQP with cvxpy, and "naive proxsuite".

Both solve the same two-level hierarchy as :class:`fleetd.control.Controller` in S2 (Table I),
over the same decision variables (wheel speeds ``w`` (2n,) [rad/s], wheel limits as box bounds)
and from the same task matrices (:func:`fleetd.control.hqp.build_problem`), but in the textbook
way: level 2 carries level 1 as the equality ``A1 w = A1 w1``.

1. level 1: ``min ||A1 w - b1||^2`` s.t. ``w_min <= w <= w_max``  ->  ``w1``;
2. if the team-obstacle rows ``C w <= d`` are violated at ``w1``: ``min ||s||^2`` s.t.
   ``C w <= d + s``, ``s >= 0``, ``A1 w = A1 w1``, box, and the violated rows are relaxed by
   ``s`` (the Escande et al. slack level; skipped when the rows hold at ``w1``, as in fleetd);
3. level 2: ``min ||A2 w - b2||^2`` s.t. ``A1 w = A1 w1``, ``C w <= d (+ s)``, box  ->  ``w``.

In S2 the navigation task's three rows span the three rigid motions left free by the formation,
so the level-2 answer is unique and no final minimal-norm level is needed: every method's command
is the same point, up to its solver's tolerance (which :func:`compare` measures).

- :class:`CvxpyHQP`: one ``cvxpy.Problem`` per level, built once with ``Parameter`` s (DPP, so
  cvxpy compiles once and only refills the data each step), solved by Clarabel.
- :class:`NaiveProxsuiteHQP`: a new ``proxqp.dense.QP`` object per level per step, cold start,
  the same tolerance as fleetd's solver (``eps_abs = 1e-9``) and infeasibility thresholds of
  1e-12 (with proxsuite's default of 1e-4 most level-2 problems end "primal infeasible").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from proxsuite import proxqp

from fleetd.control.hqp import HQPProblem
from fleetd.control.tasks.base import Array
from fleetd.kinematics import block_diag

FEAS_TOL = 1e-9
"""Rows violated by more than this at the level-1 answer trigger the slack level [m/s]."""
RELAX_MARGIN = 1e-9
"""Added to a relaxed row, as fleetd does [m/s]."""
INACTIVE = 1e6
"""Right-hand side of a padding row ``0 w <= INACTIVE`` (cvxpy needs fixed shapes) [m/s]."""
_SOLVED = proxqp.QPSolverOutput.PROXQP_SOLVED


@dataclass(frozen=True)
class WheelProblem:
    """An S2 HQP in wheel space: every row composed with ``blockdiag(G)`` (dense).

    Attributes:
        A1: ``(m, 2n)`` formation rows; ``b1`` ``(m,)``.
        A2: ``(3, 2n)`` navigation rows; ``b2`` ``(3,)``.
        C: ``(k, 2n)`` team-obstacle rows ``C w <= d``, ``d`` ``(k,)`` [m/s].
        lower, upper: ``(2n,)`` wheel bounds [rad/s].
        M: ``(n, 2, 2)`` wheel speeds -> ``(v, omega)``.
    """

    A1: Array
    b1: Array
    A2: Array
    b2: Array
    C: Array
    d: Array
    lower: Array
    upper: Array
    M: Array

    @classmethod
    def from_problem(cls, problem: HQPProblem) -> WheelProblem:
        """Compose the two levels of an S2 :class:`HQPProblem` with the wheel map."""
        if len(problem.levels) != 2:
            raise ValueError(f"an S2 problem has 2 levels, got {len(problem.levels)}")
        wm = problem.wheel_map
        gbd = block_diag(wm.G)
        lvl1, lvl2 = problem.levels
        if lvl1.objective is None or lvl2.objective is None:
            raise ValueError("both S2 levels need an objective")
        n2 = gbd.shape[0]
        if lvl2.inequality is None:
            c, d = np.zeros((0, n2)), np.zeros(0)
        else:
            c, d = lvl2.inequality.C @ gbd, np.asarray(lvl2.inequality.d, dtype=float)
        return cls(
            lvl1.objective.A @ gbd,
            np.asarray(lvl1.objective.b, dtype=float),
            lvl2.objective.A @ gbd,
            np.asarray(lvl2.objective.b, dtype=float),
            c,
            d,
            np.asarray(wm.lower, dtype=float),
            np.asarray(wm.upper, dtype=float),
            np.asarray(wm.M, dtype=float),
        )

    def commands(self, w: Array) -> Array:
        """``(n, 2)`` ``(v [m/s], omega [rad/s])`` of wheel speeds ``w`` ``(2n,)``."""
        return (self.M @ w.reshape(-1, 2, 1)).reshape(-1, 2)

    def residual1(self, w: Array) -> float:
        """``||A1 w - b1||`` [m/s]."""
        return float(np.linalg.norm(self.A1 @ w - self.b1))

    def residual2(self, w: Array) -> float:
        """``||A2 w - b2||`` [m/s, rad/s]."""
        return float(np.linalg.norm(self.A2 @ w - self.b2))


@dataclass(frozen=True)
class BaselineResult:
    """One baseline step.

    Attributes:
        w: ``(2n,)`` final wheel speeds [rad/s] (NaN when a level failed).
        u: ``(n, 2)`` commands [m/s, rad/s].
        w1: ``(2n,)`` the level-1 answer alone [rad/s].
        solved: every problem reported solved (``optimal`` / ``PROXQP_SOLVED``).
        status: the first non-solved status, or ``"solved"``.
        slack_level: the slack level was needed.
    """

    w: Array
    u: Array
    w1: Array
    solved: bool
    status: str
    slack_level: bool


def _violated(prob: WheelProblem, w1: Array) -> bool:
    return bool(len(prob.d) and np.any(prob.C @ w1 > prob.d + FEAS_TOL))


def _relaxed(prob: WheelProblem, w: Array) -> Array:
    excess = prob.C @ w - prob.d
    return np.asarray(prob.d + np.where(excess > 0.0, excess + RELAX_MARGIN, 0.0), dtype=float)


class CvxpyHQP:
    """The S2 HQP in cvxpy (Clarabel), one ``Problem`` per level, compiled once (DPP).

    Args:
        m: formation rows; n2: wheel speeds (``2n``); k: obstacle rows (padded to ``k``).
        solver_opts: passed to ``Problem.solve`` (default: Clarabel's defaults).
    """

    def __init__(self, m: int, n2: int, k: int, **solver_opts: Any) -> None:
        import cvxpy as cp

        self.cp = cp
        self.k = k
        self.opts = solver_opts
        self.A1 = cp.Parameter((m, n2), name="A1")
        self.b1 = cp.Parameter(m, name="b1")
        self.A2 = cp.Parameter((3, n2), name="A2")
        self.b2 = cp.Parameter(3, name="b2")
        self.C = cp.Parameter((k, n2), name="C")
        self.d = cp.Parameter(k, name="d")
        self.lo = cp.Parameter(n2, name="lower")
        self.hi = cp.Parameter(n2, name="upper")
        self.c1 = cp.Parameter(m, name="A1_w1")
        x = cp.Variable(n2, name="w")
        s = cp.Variable(k, name="slack")
        self.x, self.s = x, s
        box = [x >= self.lo, x <= self.hi]
        keep1 = [self.A1 @ x == self.c1]
        self.level1 = cp.Problem(cp.Minimize(cp.sum_squares(self.A1 @ x - self.b1)), box)
        self.slack = cp.Problem(
            cp.Minimize(cp.sum_squares(s)), [*box, *keep1, self.C @ x <= self.d + s, s >= 0]
        )
        self.level2 = cp.Problem(
            cp.Minimize(cp.sum_squares(self.A2 @ x - self.b2)), [*box, *keep1, self.C @ x <= self.d]
        )

    def _solve(self, prob: Any) -> str:
        try:
            prob.solve(solver=self.cp.CLARABEL, warm_start=False, **self.opts)
        except self.cp.error.SolverError as exc:
            return f"solver error: {exc}"
        return str(prob.status)

    def solve(self, p: WheelProblem) -> BaselineResult:
        """Solve the hierarchy of ``p`` level by level."""
        kp = len(p.d)
        if kp > self.k:
            raise ValueError(f"{kp} obstacle rows, built for at most {self.k}")
        cpad = np.zeros((self.k, p.A1.shape[1]))
        dpad = np.full(self.k, INACTIVE)
        cpad[:kp], dpad[:kp] = p.C, p.d
        self.A1.value, self.b1.value = p.A1, p.b1
        self.A2.value, self.b2.value = p.A2, p.b2
        self.lo.value, self.hi.value = p.lower, p.upper
        self.C.value, self.d.value = cpad, dpad
        nan = np.full(p.A1.shape[1], np.nan)
        st = self._solve(self.level1)
        if st != "optimal" or self.x.value is None:
            return BaselineResult(nan, p.commands(nan), nan, False, f"level 1: {st}", False)
        w1 = np.array(self.x.value, dtype=float)
        self.c1.value = p.A1 @ w1
        need_slack = _violated(p, w1)
        if need_slack:
            st = self._solve(self.slack)
            if st != "optimal" or self.x.value is None:
                return BaselineResult(nan, p.commands(nan), w1, False, f"slack: {st}", True)
            dpad[:kp] = _relaxed(p, np.array(self.x.value, dtype=float))
            self.d.value = dpad
        st = self._solve(self.level2)
        if st != "optimal" or self.x.value is None:
            return BaselineResult(nan, p.commands(nan), w1, False, f"level 2: {st}", need_slack)
        w = np.array(self.x.value, dtype=float)
        return BaselineResult(w, p.commands(w), w1, True, "solved", need_slack)


class NaiveProxsuiteHQP:
    """The S2 HQP on proxsuite, the naive way: a fresh dense QP per level per step, cold start.

    Args:
        eps_abs: absolute tolerance [-] (fleetd's solver uses the same).
        max_iter: iteration limit per QP (fleetd's solver uses the same).
        eps_infeasible: proxsuite's primal and dual infeasibility thresholds
            (``eps_primal_inf``, ``eps_dual_inf``) [-]. proxsuite's default, 1e-4, declares
            most of these (feasible) level-2 problems primal infeasible after a few iterations;
            None keeps the default.
    """

    def __init__(
        self, eps_abs: float = 1e-9, max_iter: int = 1000, eps_infeasible: float | None = 1e-12
    ) -> None:
        self.eps_abs = eps_abs
        self.max_iter = max_iter
        self.eps_infeasible = eps_infeasible

    def _qp(
        self,
        H: Array,
        g: Array,
        A: Array | None,
        b: Array | None,
        C: Array | None,
        u: Array | None,
        lbox: Array,
        ubox: Array,
    ) -> tuple[Array, str]:
        n = len(g)
        n_eq = 0 if A is None else A.shape[0]
        n_in = 0 if C is None else C.shape[0]
        qp = proxqp.dense.QP(n, n_eq, n_in, box_constraints=True)
        qp.settings.eps_abs = self.eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = self.max_iter
        qp.settings.verbose = False
        if self.eps_infeasible is not None:
            qp.settings.eps_primal_inf = self.eps_infeasible
            qp.settings.eps_dual_inf = self.eps_infeasible
        lo = None if C is None else np.full(n_in, -1e20)
        qp.init(H, g, A, b, C, lo, u, lbox, ubox)
        qp.solve()
        status = qp.results.info.status
        x = np.array(qp.results.x)
        ok = status == _SOLVED and bool(np.all(np.isfinite(x)))
        return x, "solved" if ok else str(status).rsplit(".", 1)[-1]

    def solve(self, p: WheelProblem) -> BaselineResult:
        """Solve the hierarchy of ``p`` level by level, every QP new and cold."""
        n2 = p.A1.shape[1]
        nan = np.full(n2, np.nan)
        h1 = p.A1.T @ p.A1
        w1, st = self._qp(h1, -(p.A1.T @ p.b1), None, None, None, None, p.lower, p.upper)
        if st != "solved":
            return BaselineResult(nan, p.commands(nan), nan, False, f"level 1: {st}", False)
        c1 = p.A1 @ w1
        d = p.d
        need_slack = _violated(p, w1)
        k = len(d)
        if need_slack:
            hs = np.zeros((n2 + k, n2 + k))
            hs[n2:, n2:] = np.eye(k)
            y, st = self._qp(
                hs,
                np.zeros(n2 + k),
                np.hstack([p.A1, np.zeros((len(c1), k))]),
                c1,
                np.hstack([p.C, -np.eye(k)]),
                d,
                np.concatenate([p.lower, np.zeros(k)]),
                np.concatenate([p.upper, np.full(k, 1e20)]),
            )
            if st != "solved":
                return BaselineResult(nan, p.commands(nan), w1, False, f"slack: {st}", True)
            d = _relaxed(p, y[:n2])
        c = p.C if k else None
        w, st = self._qp(
            p.A2.T @ p.A2, -(p.A2.T @ p.b2), p.A1, c1, c, d if k else None, p.lower, p.upper
        )
        if st != "solved":
            return BaselineResult(nan, p.commands(nan), w1, False, f"level 2: {st}", need_slack)
        return BaselineResult(w, p.commands(w), w1, True, "solved", need_slack)
