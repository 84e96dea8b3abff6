"""The exact small-QP solver: checked against quadprog (and clarabel) on QPs of the HQP's shapes.

The QPs are built as ``fleetd.control.hqp`` builds them: level 2 over the three rigid motions of
a fleet (the wheel box around the level-1 answer as rows, team rows), the full-space level of a
small fleet (the box as unit rows, a rank-deficient objective with the HQP's tiny term along
its null space) and the slack QP. Degenerate ones are included on purpose: the level-1 answer
on a corner of the wheel box (every wheel at its limit, so that the origin is a vertex where
many rows meet), symmetric fleets (regular polygons, every robot heading the same way: equal
rows), duplicated team rows.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import qpsolvers
import quadprog
import scipy.sparse as sp

from fleetd.control import smallqp
from fleetd.control.hqp import NULL_REG, WheelMap, _Pool, _Rows
from fleetd.control.tasks.wheel_limits import WheelSpeedLimit
from tests.fleets import regular_polygon

DATA = Path(__file__).parent / "data"


class QP(NamedTuple):
    """``min 1/2 x^T H x + g^T x`` s.t. ``lo <= C x <= hi`` (``+-1e20``: no bound)."""

    H: np.ndarray
    g: np.ndarray
    C: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def one_sided(qp: QP) -> tuple[np.ndarray, np.ndarray]:
    """The rows as ``A x >= b`` (quadprog's form)."""
    up, down = qp.hi < 1e19, qp.lo > -1e19
    return np.vstack([-qp.C[up], qp.C[down]]), np.concatenate([-qp.hi[up], qp.lo[down]])


def quadprog_ref(qp: QP) -> np.ndarray | None:
    """The answer of quadprog, or None where it gives up (on some degenerate vertices)."""
    A, b = one_sided(qp)
    try:
        return np.asarray(quadprog.solve_qp(qp.H, -qp.g, A.T, b)[0])
    except ValueError:  # "constraints are inconsistent" on a feasible degenerate QP
        return None


def clarabel_ref(qp: QP, tol: float = 1e-12) -> np.ndarray:
    """An interior-point answer with tight tolerances (a second, independent reference)."""
    A, b = one_sided(qp)
    x = qpsolvers.solve_qp(sp.csc_matrix(qp.H), qp.g, sp.csc_matrix(-A), -b, solver="clarabel",
                           tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol, verbose=False)
    assert x is not None
    return np.asarray(x)


def objective(qp: QP, x: np.ndarray) -> float:
    return float(0.5 * x @ qp.H @ x + qp.g @ x)


def assert_optimal(qp: QP, res: smallqp.ActiveSetResult, flat: np.ndarray | None = None) -> None:
    """Feasible, no worse than the references, equal to them, and certified by the HQP's test.

    ``flat``: an orthonormal basis of directions where only the HQP's 1e-10 term curves the
    objective; there the point is compared to 1e-5 (both solvers round the gradient by about
    1e-16 of its size, which such a term turns into 1e-6 of motion) and elsewhere to 1e-8.
    """
    assert res.status == smallqp.OPTIMAL, res.status
    assert res.x is not None
    n, m = len(qp.g), len(qp.lo)
    assert res.iterations <= smallqp.iteration_bound(n, m)
    assert len(res.rows) <= n
    cx = qp.C @ res.x
    assert np.all(cx <= qp.hi + 1e-9) and np.all(cx >= qp.lo - 1e-9)
    ref = quadprog_ref(qp)
    if ref is None:
        ref = clarabel_ref(qp)
        tol = 1e-6
    else:
        tol = 1e-8
    scale = 1.0 + float(np.abs(ref).max())
    assert_close(res.x, ref, tol * scale, flat)
    assert objective(qp, res.x) <= objective(qp, ref) + 1e-9 * (1.0 + abs(objective(qp, ref)))
    kkt = _Pool._kkt(qp.H, qp.g, _Rows(qp.C, qp.lo, qp.hi), (res.rows, res.signs))
    assert kkt is not None, "the HQP's KKT check refused the active set"
    assert_close(kkt, res.x, 1e-9 * scale, flat)


def assert_close(a: np.ndarray, b: np.ndarray, atol: float, flat: np.ndarray | None) -> None:
    """``a == b`` within ``atol``; along ``flat``'s columns within ``1e-5 (1 + |b|)``."""
    if flat is None:
        np.testing.assert_allclose(a, b, rtol=0, atol=atol)
        return
    along = flat @ flat.T
    np.testing.assert_allclose(along @ a, along @ b, rtol=0,
                               atol=1e-5 * (1.0 + float(np.abs(b).max())))
    np.testing.assert_allclose(a - along @ a, b - along @ b, rtol=0, atol=atol)


def fleet_frame(rng: np.random.Generator, n: int, symmetric: bool) -> tuple[WheelMap, np.ndarray]:
    """A fleet's wheel map and the wheel speeds ``(2n, 3)`` of its three rigid motions."""
    if symmetric:
        pts = regular_polygon(n, 0.5 * n)
        theta = np.full(n, float(rng.uniform(-math.pi, math.pi)))
    else:
        pts = rng.uniform(-3.0, 3.0, (n, 2))
        theta = rng.uniform(-math.pi, math.pi, n)
    wmax = float(rng.uniform(2.0, 12.0))
    limits = WheelSpeedLimit(np.full(n, 0.1), np.full(n, 0.4), np.full(n, -wmax), np.full(n, wmax))
    wm = WheelMap.build(theta, np.full(n, 0.15), limits)
    rel = pts - pts.mean(axis=0)
    nv = np.zeros((2 * n, 3))
    nv[0::2, 0] = 1.0
    nv[1::2, 1] = 1.0
    nv[0::2, 2] = -rel[:, 1]
    nv[1::2, 2] = rel[:, 0]
    nv /= np.linalg.norm(nv, axis=0)
    nw = (wm.Ginv @ nv.reshape(n, 2, 3)).reshape(2 * n, 3)
    return wm, nw


def level2_qp(rng: np.random.Generator, n: int, kind: str) -> QP:
    """Level 2 over the rigid motions: ``l - xw <= Nw z <= u - xw`` and team rows ``<= d``.

    ``kind``: ``free`` (the level-1 answer inside the box), ``corner`` (every wheel at one of
    its limits), ``symmetric`` (a regular polygon heading one way, on a corner).
    """
    wm, nw = fleet_frame(rng, n, symmetric=kind == "symmetric")
    if kind == "free":
        xw = rng.uniform(wm.lower, wm.upper)
    else:
        xw = np.where(rng.uniform(size=2 * n) < 0.5, wm.lower, wm.upper)
    k = int(rng.integers(0, 10))
    team = rng.normal(size=(k, 3)) * 0.4
    if k >= 3:
        team[1] = team[0]  # the same point seen twice
        team[2] = team[0] * (1.0 + 1e-10)
    d = np.abs(rng.normal(size=k)) * (rng.uniform(size=k) < 0.7)  # some tight at z = 0
    az = rng.normal(size=(3, 3))
    bz = rng.normal(size=3) * float(rng.uniform(0.1, 30.0))  # often more than the wheels give
    return QP(
        az.T @ az,
        -az.T @ bz,
        np.vstack([nw, team]),
        np.concatenate([wm.lower - xw, np.full(k, -1e20)]),
        np.concatenate([wm.upper - xw, d]),
    )


def full_space_qp(rng: np.random.Generator, n: int) -> tuple[QP, np.ndarray]:
    """A small fleet's full-space level: rank ``2n - 3`` rows, the HQP's term on the rest.

    Returns the QP and the null space of its rows.
    """
    q = 2 * n
    A = rng.normal(size=(q - 3, q))
    null = np.linalg.svd(A)[2][q - 3:].T
    H = A.T @ A
    H = H + NULL_REG * float(H.diagonal().max()) * null @ null.T
    g = -A.T @ (rng.normal(size=q - 3) * float(rng.uniform(0.5, 20.0)))
    wmax = float(rng.uniform(1.0, 8.0))
    k = int(rng.integers(0, 6))
    rows = rng.normal(size=(k, q))
    d = np.abs(rng.normal(size=k))
    return QP(
        H, g, np.vstack([rows, np.eye(q)]), np.concatenate([np.full(k, -1e20), np.full(q, -wmax)]),
        np.concatenate([d, np.full(q, wmax)]),
    ), null


def slack_qp(rng: np.random.Generator, n: int) -> QP:
    """The slack QP of level 2: ``min ||s||^2`` s.t. ``Cz z - s <= d`` (violated at 0), the box."""
    wm, nw = fleet_frame(rng, n, symmetric=False)
    xw = rng.uniform(wm.lower, wm.upper)
    ks = int(rng.integers(1, 5))
    cz = rng.normal(size=(ks, 3))
    dz = -np.abs(rng.normal(size=ks))  # every row violated at the current point
    H = np.zeros((3 + ks, 3 + ks))
    H[3:, 3:] = np.eye(ks)
    H[:3, :3] = NULL_REG * np.eye(3)
    C = np.vstack([np.hstack([cz, -np.eye(ks)]), np.hstack([nw, np.zeros((2 * n, ks))]),
                   np.hstack([np.zeros((ks, 3)), np.eye(ks)])])
    lo = np.concatenate([np.full(ks, -1e20), wm.lower - xw, np.zeros(ks)])
    hi = np.concatenate([dz, wm.upper - xw, np.full(ks, 1e20)])
    return QP(H, np.zeros(3 + ks), C, lo, hi)


@pytest.mark.parametrize("kind", ["free", "corner", "symmetric"])
@pytest.mark.parametrize("seed", range(25))
def test_level2_qps_are_solved_exactly(kind: str, seed: int) -> None:
    """Level-2 QPs of 3 to 12 robots, degenerate ones included, equal quadprog's optimum."""
    rng = np.random.default_rng(seed)
    qp = level2_qp(rng, int(rng.integers(3, 13)), kind)
    assert_optimal(qp, smallqp.solve(*qp))


def test_a_corner_of_the_box_is_often_a_degenerate_vertex() -> None:
    """The generator makes the degenerate case: more rows tight at the optimum than variables."""
    many = 0
    for seed in range(25):
        qp = level2_qp(np.random.default_rng(seed), 8, "corner")
        res = smallqp.solve(*qp)
        assert res.x is not None
        cx = qp.C @ res.x
        tight = int(np.count_nonzero(np.abs(cx - qp.hi) < 1e-9)) + int(
            np.count_nonzero(np.abs(cx - qp.lo) < 1e-9))
        many += tight > 3
    assert many >= 5


@pytest.mark.parametrize("seed", range(20))
def test_full_space_levels_of_small_fleets_are_solved_exactly(seed: int) -> None:
    """6 to 12 variables, the box as unit rows, a 1e10-conditioned objective: quadprog's optimum."""
    rng = np.random.default_rng(seed)
    qp, null = full_space_qp(rng, int(rng.integers(3, 7)))
    assert_optimal(qp, smallqp.solve(*qp), flat=null)


@pytest.mark.parametrize("seed", range(20))
def test_slack_qps_are_solved_exactly(seed: int) -> None:
    """The least-slack QP (the HQP's tiny term on z) equals quadprog's and clarabel's slack."""
    rng = np.random.default_rng(seed)
    qp = slack_qp(rng, int(rng.integers(3, 9)))
    res = smallqp.solve(*qp)
    assert_optimal(qp, res, flat=np.eye(len(qp.g))[:, :3])
    assert res.x is not None
    # the slack of the problem without the tiny term (clarabel on H without it): within 1e-6
    plain = qp._replace(H=np.diag(np.r_[np.zeros(3), np.ones(len(qp.g) - 3)]))
    exact = clarabel_ref(plain, tol=1e-10)
    assert float(res.x[3:] @ res.x[3:]) <= float(exact[3:] @ exact[3:]) + 1e-6


def test_captured_level2_qps_are_solved_exactly() -> None:
    """The QPs of the warehouse route and the degenerate one of 20 robots turning: quadprog's."""
    d = np.load(DATA / "warehouse_level2_qps.npz")
    count = int(d["count"])
    assert count >= 5
    for i in range(count):
        qp = QP(d[f"H{i}"], d[f"g{i}"], d[f"C{i}"], d[f"l{i}"], d[f"u{i}"])
        assert_optimal(qp, smallqp.solve(*qp))
    d = np.load(DATA / "degenerate_level2_qp.npz")
    assert_optimal(QP(d["H"], d["g"], d["C"], d["l"], d["u"]), smallqp.solve(
        d["H"], d["g"], d["C"], d["l"], d["u"]))


def test_an_infeasible_qp_says_so() -> None:
    """Rows that cannot hold together: ``infeasible``, no point."""
    C = np.array([[1.0, 0.0], [1.0, 0.0]])
    res = smallqp.solve(np.eye(2), np.array([1.0, 0.0]), C, np.array([1.0, -1e20]),
                        np.array([1e20, 0.0]))
    assert res.status == smallqp.INFEASIBLE and res.x is None


def test_the_iteration_bound_stops_it() -> None:
    """A bound below what the QP needs: ``iteration limit`` within the bound, no point."""
    qp = level2_qp(np.random.default_rng(2), 8, "free")
    full = smallqp.solve(*qp)
    assert full.iterations >= 2
    res = smallqp.solve(*qp, max_iter=full.iterations - 1)
    assert res.status == smallqp.ITERATION_LIMIT and res.x is None
    assert res.iterations <= full.iterations - 1


def test_a_singular_or_non_finite_objective_is_refused() -> None:
    """No Cholesky factor: ``not strictly convex``; NaN in g: ``not finite``."""
    C, lo, hi = np.eye(2), -np.ones(2), np.ones(2)
    res = smallqp.solve(np.diag([1.0, 0.0]), np.ones(2), C, lo, hi)
    assert res.status == smallqp.NOT_CONVEX and res.x is None
    res = smallqp.solve(np.eye(2), np.array([np.nan, 1.0]), C, lo, hi)
    assert res.status == smallqp.NOT_FINITE and res.x is None


def test_no_rows_and_zero_rows() -> None:
    """No rows: the unconstrained optimum; a zero row within its bounds is ignored."""
    H, g = np.diag([2.0, 4.0]), np.array([-2.0, 4.0])
    res = smallqp.solve(H, g, np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    assert res.status == smallqp.OPTIMAL and res.iterations == 0 and res.x is not None
    np.testing.assert_allclose(res.x, np.array([1.0, -1.0]), atol=1e-15)
    res = smallqp.solve(H, g, np.zeros((1, 2)), np.array([-1.0]), np.array([1.0]))
    assert res.x is not None
    np.testing.assert_allclose(res.x, np.array([1.0, -1.0]), atol=1e-15)
    res = smallqp.solve(H, g, np.zeros((1, 2)), np.array([1.0]), np.array([2.0]))
    assert res.status == smallqp.INFEASIBLE
