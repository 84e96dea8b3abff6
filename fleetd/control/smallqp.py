"""The HQP's small QPs solved exactly: a dense dual active-set method (Goldfarb and Idnani, 1983).

Solves

    min 1/2 x^T H x + g^T x   s.t.   lo <= C x <= hi        (H symmetric positive definite)

for the QPs of :mod:`fleetd.control.hqp` with few variables (:data:`MAX_VARS`): level 2 over the
three rigid motions, the minimal-norm choice, the slack QPs and the full-space levels of small
fleets. It is the method of quadprog, written for these sizes:

* In ``y = L^T x`` (``H = L L^T``) the problem is a least-distance one, ``min 1/2 ||y + h||^2``
  with ``h = L^-1 g``, and the rows keep their values (``c_i^T y = C_i x``). It starts from the
  unconstrained optimum ``y = -h`` and adds the most violated row (by distance) one at a time.
  A full step along the projection of its normal onto the orthogonal complement of the active
  normals makes it active; a partial step drops the active row whose multiplier reaches zero
  first. The multipliers stay non-negative, the active rows stay linearly independent (at most
  ``n`` of them, even at a degenerate vertex where many more rows meet), and the dual objective
  grows at every step, so the method ends at the optimum when no row is violated.
* A row whose normal lies in the span of the active ones (``||z|| <= DEP_TOL ||n||``) can only
  enter after an active row is dropped; when none can be, the QP is infeasible.
* The work is bounded: at most :func:`iteration_bound` steps (adds and drops), each a QR
  factorization of at most ``n`` active normals and one pass over the rows.

The answer is returned with its active set (rows and the sides they sit on); the caller
certifies it (``fleetd.control.hqp``: the KKT system of that active set, feasibility and the
multipliers' signs), so an answer that is used is the exact optimum whatever happened here.
Nothing here allocates per row in Python or keeps state between calls.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fleetd.control import linalg
from fleetd.control.tasks.base import Array

MAX_VARS = 12
"""Largest number of variables of a QP given to :func:`solve` by the HQP [-]."""
DEP_TOL = 1e-10
"""A row whose normal is within this sine of the active normals' span counts as dependent [-]."""
VIOL_TOL = 1e-12
"""A row counts as violated when its slack is below ``-VIOL_TOL (1 + |bound| + ||c|| max ||y||)``
(``c`` its normal in ``y``): relative to the rounding of ``C x`` [-]."""
INF = 1e19
"""Bounds at or beyond this magnitude are absent (one-sided rows) [row units]."""

OPTIMAL = "optimal"
INFEASIBLE = "infeasible"
ITERATION_LIMIT = "iteration limit"
NOT_CONVEX = "not strictly convex"
NOT_FINITE = "not finite"


class ActiveSetResult(NamedTuple):
    """What :func:`solve` found.

    Attributes:
        x: ``(n,)`` the optimum [units of x], or None unless ``status`` is ``"optimal"``.
        rows: ``(k,)`` the active rows' indices in ``C`` (``k <= n``).
        signs: ``(k,)`` +1 where the row sits at ``hi``, -1 at ``lo``.
        iterations: steps taken (rows added plus rows dropped).
        status: ``"optimal"``, ``"infeasible"``, ``"iteration limit"``, ``"not strictly
            convex"`` (``H`` has no Cholesky factor) or ``"not finite"``.
    """

    x: Array | None
    rows: NDArray[np.int64]
    signs: Array
    iterations: int
    status: str


def iteration_bound(n: int, m: int) -> int:
    """The most steps :func:`solve` takes on ``n`` variables and ``m`` two-sided rows.

    Every step adds or drops a row, and each row is added at most once in the usual case
    (every drop follows an add): ``2 (n + m)`` covers that with room for the steps of a
    degenerate vertex, where a row can leave and come back.
    """
    return 2 * (n + m) + 8


def _fail(status: str, iterations: int) -> ActiveSetResult:
    return ActiveSetResult(None, np.zeros(0, dtype=np.int64), np.zeros(0), iterations, status)


def solve(
    H: Array, g: Array, C: Array, lo: Array, hi: Array, max_iter: int | None = None
) -> ActiveSetResult:
    """The optimum of ``min 1/2 x^T H x + g^T x`` s.t. ``lo <= C x <= hi``.

    Args:
        H: ``(n, n)`` symmetric positive definite.
        g: ``(n,)``.
        C: ``(m, n)`` rows (box bounds as unit rows).
        lo: ``(m,)`` lower bounds; ``<= -INF`` for none.
        hi: ``(m,)`` upper bounds; ``>= INF`` for none.
        max_iter: most steps; default :func:`iteration_bound`.

    Returns:
        The :class:`ActiveSetResult`; never raises on numerical trouble.
    """
    n = len(g)
    m = len(lo)
    limit = iteration_bound(n, m) if max_iter is None else max_iter
    try:
        L = linalg.cholesky(H)
        Linv = linalg.solve(L, np.eye(n))
    except np.linalg.LinAlgError:
        return _fail(NOT_CONVEX, 0)
    # y = L^T x. Side j < m is row j's upper bound, side m + j its lower bound, each written
    # normal^T y >= beta: normal -c_j, beta -hi_j (upper); normal c_j, beta lo_j (lower), where
    # c_j = L^-1 C_j^T, so that c_j^T y = C_j x.
    T = Linv.dot(C.T)  # (n, m)
    sides = np.concatenate((-T, T), axis=1).T.copy()  # (2m, n): the normals, one per row
    y = -Linv.dot(g)
    if not (linalg.all_finite(y) and linalg.all_finite(sides.ravel())):
        return _fail(NOT_FINITE, 0)
    beta = np.concatenate((np.where(hi < INF, -hi, -np.inf), np.where(lo > -INF, lo, -np.inf)))
    norms = np.sqrt(np.einsum("ij,ij->i", sides, sides))
    flat = norms <= 1e-300
    if flat.any():  # rows without a normal: the constant 0, infeasible unless it is in bounds
        if bool(np.any(flat & (beta > VIOL_TOL))):
            return _fail(INFEASIBLE, 0)
        beta[flat] = -np.inf
        norms[flat] = 1.0
    inv_norm = 1.0 / norms
    # A side is violated when its slack is below -VIOL_TOL (1 + |beta|) - VIOL_TOL ||y|| ||n||:
    # the score (slack + tol) / ||n|| + VIOL_TOL ||y|| is then negative, and picks the row.
    shift = VIOL_TOL * (1.0 + np.abs(np.where(np.isfinite(beta), beta, 0.0))) - beta
    pen = np.zeros(2 * m)  # +inf on both sides of active rows: they cannot enter again
    active: list[int] = []  # sides
    u: list[float] = []  # their multipliers (>= 0); the entering side's last
    Q = np.zeros((n, n))  # orthonormal basis of the active normals' span, in order
    R = np.zeros((n, n))  # normal_j = sum_{i <= j} R[i, j] Q[:, i]
    steps = 0
    yscale = math.sqrt(float(y.dot(y)))
    while m:
        yscale = max(yscale, math.sqrt(float(y.dot(y))))
        score = (sides.dot(y) + shift + pen) * inv_norm
        j = int(np.argmin(score))
        worst = float(score[j]) + VIOL_TOL * yscale
        if not worst < 0.0:
            if math.isnan(worst):
                return _fail(NOT_FINITE, steps)
            break
        npv = sides[j]
        bj = float(beta[j])
        nn = float(npv.dot(npv))
        u.append(0.0)
        while True:
            steps += 1
            if steps > limit:
                return _fail(ITERATION_LIMIT, steps - 1)
            q = len(active)
            if q:
                Qa = Q[:, :q]
                d1 = Qa.T.dot(npv)
                z = npv - Qa.dot(d1)
                d2 = Qa.T.dot(z)  # once more, for orthogonality to rounding
                z = z - Qa.dot(d2)
                d1 = d1 + d2
                r = linalg.solve(R[:q, :q], d1).tolist()
            else:
                z = npv
                d1 = np.zeros(0)
                r = []
            # partial step: the first active multiplier to reach zero
            t1 = math.inf
            k = -1
            for i in range(q):
                ri = r[i]
                if ri > 0.0:
                    ratio = u[i] / ri
                    if ratio < t1:
                        t1, k = ratio, i
            zz = float(z.dot(z))
            dependent = zz <= DEP_TOL * DEP_TOL * nn
            t2 = math.inf if dependent else max(0.0, (bj - float(npv.dot(y))) / zz)
            if dependent and t1 == math.inf:
                return _fail(INFEASIBLE, steps)
            t = min(t1, t2)
            if not dependent:
                y = y + t * z
            for i in range(q):
                u[i] = max(u[i] - t * r[i], 0.0)
            u[q] += t
            if t2 <= t1:  # full step: side j becomes active
                norm_z = math.sqrt(zz)
                Q[:, q] = z / norm_z
                R[:q, q] = d1
                R[q, q] = norm_z
                active.append(j)
                row = j % m
                pen[row] = pen[row + m] = np.inf
                break
            # partial step: the k-th active side leaves, side j is still violated
            row = active[k] % m
            pen[row] = pen[row + m] = 0.0
            del active[k], u[k]
            _gram_schmidt(sides, active, Q, R)
    try:
        x = linalg.solve(L.T.copy(), y)
    except np.linalg.LinAlgError:  # pragma: no cover - a Cholesky factor is invertible
        return _fail(NOT_CONVEX, steps)
    if not linalg.all_finite(x):
        return _fail(NOT_FINITE, steps)
    on = np.array(active, dtype=np.int64)
    rows: NDArray[np.int64] = on % max(m, 1)
    return ActiveSetResult(x, rows, np.where(on < m, 1.0, -1.0), steps, OPTIMAL)


def _gram_schmidt(sides: Array, active: list[int], Q: Array, R: Array) -> None:
    """``Q R`` of the active normals ``sides[active]`` (Gram-Schmidt run twice), in place."""
    R[:] = 0.0
    for q, j in enumerate(active):
        v = sides[j]
        Qa = Q[:, :q]
        d1 = Qa.T.dot(v)
        z = v - Qa.dot(d1)
        d2 = Qa.T.dot(z)
        z = z - Qa.dot(d2)
        norm_z = math.sqrt(float(z.dot(z)))
        Q[:, q] = z / norm_z
        R[:q, q] = d1 + d2
        R[q, q] = norm_z
