"""The S2 tick compiled: the tasks and the HQP's fast paths in two numba functions (issue 15).

:class:`fleetd.control.Controller` spends a tick in S2 on a few hundred small numpy operations
and Python calls (see ``docs/performance.md``): the interpreter's dispatch, not arithmetic. On
the path that nearly every S2 tick takes, this module does the same work in compiled loops:

1. :func:`geometry` (every tick, before the stage machine): the offset points (eq. 4), the
   formation's edge vectors and errors ``d - d*`` (eq. 7-10), the centroid (eq. 11), the heading
   vector of eq. 13 and the number of obstacle points within the team's sensing range;
2. :func:`s2_solve` (ticks in S2): the formation objective and its exact null space (the three
   rigid motions, certified by a Cholesky factorization of ``J_f^T J_f + s R R^T``), the
   level-1 least-squares answer when it is inside the wheel box, the team-obstacle rows
   (eq. 17-20), the navigation rows (eq. 14-16) over the rigid motions, and level 2 answered by
   the previous tick's active set (its KKT conditions checked) or by the unconstrained
   least-squares point when that meets every row; then the commands and the residuals.

These are the fast paths of :class:`fleetd.control.hqp.HQPSolver` (its docstring, points 2
and 5), the same mathematics: where they apply the answer is the same optimum, to rounding
(``tests/test_compiled.py`` compares every field of the step with the generic path on random
fleets). Where one does not apply (a framework that is not certainly rigid, a level-1 answer
outside the box, team rows violated at the level-1 answer so that the slack level is needed, a
navigation task that is not certainly of full rank over the rigid motions, a level-2 QP that
needs proxsuite, or a number that is not finite) :func:`s2_solve` says why and the Controller
runs the generic path of :mod:`fleetd.control.hqp` for that tick, proxsuite included.

numba is imported by this module only (the Controller imports it on first use). Compiled code
is cached on disk (numba's ``cache=True``: next to this file, or under ``NUMBA_CACHE_DIR``, or
the user's cache directory when the package is read-only); the Controller loads it when it is
built (about 0.5 s; the first compile on a machine takes some seconds), never inside a tick.
``FLEETD_JIT=0`` in the environment turns the compiled path off (the generic path for every
tick).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from fleetd.control.tasks.base import Array
from fleetd.jit import njit

OK = 0
"""Return code of :func:`s2_solve`: the answer is the HQP's optimum."""
DISTANCES = 0
"""``kind`` of the inter-distance formation task (:class:`~fleetd.control.tasks.FormationTask`)."""
FRAME = 1
"""``kind`` of the team-frame formation task
(:class:`~fleetd.control.tasks.formation_frame.FrameFormationTask`)."""
REASONS = {
    1: "formation not certainly rigid",
    2: "level-1 answer outside the wheel box",
    3: "team rows violated at the level-1 answer (slack level)",
    4: "navigation rows not certainly of full rank over the rigid motions",
    5: "level 2 needs a QP",
    6: "a number is not finite",
}
"""Why :func:`s2_solve` left a tick to the generic path, by return code."""

# The tolerances are the generic path's, written out rather than imported: numba freezes a
# global into the machine code it caches, and its cache notices changes to this file only, so
# an imported value could go stale. tests/test_compiled.py checks that they agree.
FORMATION_RANK_TOL = 1e-10
"""As :data:`fleetd.control.tasks.formation.RANK_TOL` (relative squared pivot) [-]."""
HQP_RANK_TOL = 1e-9
"""As :data:`fleetd.control.hqp.RANK_TOL` (3 x 3 certificate) [-]."""
FEAS_TOL = 1e-9
"""As :data:`fleetd.control.hqp.FEAS_TOL` [rad/s for the box, m/s for rows]."""
MULTIPLIER_TOL = 1e-10
"""A KKT multiplier of the wrong sign by more than this rejects an active set [-]."""
TINY = 1e-9
"""As the obstacle tasks': below this distance [m] a direction is taken by convention."""
ROW_INF = 1e20
"""The lower bound of a one-sided row [m/s] (as the solver's)."""

_jit = njit


@_jit()
def _solve3(a: Array, b: Array, out: Array) -> bool:
    """``out = a^-1 b`` for a 3 x 3 ``a`` by cofactors, when ``a`` is certainly of full rank.

    True when ``|det| >= HQP_RANK_TOL ||a||_F^3`` (the certificate of
    :func:`fleetd.control.hqp._solve3`), else False and ``out`` is untouched.
    """
    a00, a01, a02 = a[0, 0], a[0, 1], a[0, 2]
    a10, a11, a12 = a[1, 0], a[1, 1], a[1, 2]
    a20, a21, a22 = a[2, 0], a[2, 1], a[2, 2]
    c00 = a11 * a22 - a12 * a21
    c01 = a12 * a20 - a10 * a22
    c02 = a10 * a21 - a11 * a20
    det = a00 * c00 + a01 * c01 + a02 * c02
    fro2 = (
        a00 * a00 + a01 * a01 + a02 * a02
        + a10 * a10 + a11 * a11 + a12 * a12
        + a20 * a20 + a21 * a21 + a22 * a22
    )
    if not abs(det) >= HQP_RANK_TOL * fro2 * math.sqrt(fro2) or fro2 == 0.0:
        return False
    c10 = a02 * a21 - a01 * a22
    c11 = a00 * a22 - a02 * a20
    c12 = a01 * a20 - a00 * a21
    c20 = a01 * a12 - a02 * a11
    c21 = a02 * a10 - a00 * a12
    c22 = a00 * a11 - a01 * a10
    inv = 1.0 / det
    x, y, z = b[0], b[1], b[2]
    out[0] = (c00 * x + c10 * y + c20 * z) * inv
    out[1] = (c01 * x + c11 * y + c21 * z) * inv
    out[2] = (c02 * x + c12 * y + c22 * z) * inv
    return True


@_jit()
def _lu_solve(a: Array, b: Array) -> bool:
    """Solve ``a x = b`` in place (``b`` becomes ``x``) by LU with partial pivoting.

    As LAPACK's ``gesv`` (what ``numpy.linalg.solve`` calls): fails (False) on an exactly zero
    pivot only; ``a`` is overwritten.
    """
    n = a.shape[0]
    for c in range(n):
        p = c
        best = abs(a[c, c])
        for r in range(c + 1, n):
            v = abs(a[r, c])
            if v > best:
                best, p = v, r
        if best == 0.0 or best != best:
            return False
        if p != c:
            for k in range(n):
                a[c, k], a[p, k] = a[p, k], a[c, k]
            b[c], b[p] = b[p], b[c]
        piv = a[c, c]
        for r in range(c + 1, n):
            f = a[r, c] / piv
            if f != 0.0:
                for k in range(c + 1, n):
                    a[r, k] -= f * a[c, k]
                b[r] -= f * b[c]
    for c in range(n - 1, -1, -1):
        s = b[c]
        for k in range(c + 1, n):
            s -= a[c, k] * b[k]
        b[c] = s / a[c, c]
    return True


@_jit()
def _kkt(
    H: Array, g: Array, C: Array, lo: Array, hi: Array, idx: Any, sign: Array, x: Array
) -> bool:
    """Whether ``idx`` is the active set of ``min 1/2 x^T H x + g^T x`` s.t. ``lo <= C x <= hi``.

    ``sign`` is +1 where a row sits at its upper bound, -1 at its lower one. On True ``x`` is
    the optimum (as :meth:`fleetd.control.hqp._Pool._kkt`); on False ``x`` is scratch.
    """
    q = g.shape[0]
    na = idx.shape[0]
    nrow = C.shape[0]
    if na > q or na == 0:
        return False
    for t in range(na):
        if idx[t] < 0 or idx[t] >= nrow:
            return False
    if q == 3 and na == 3:
        a = np.empty((3, 3))
        bound = np.empty(3)
        for t in range(3):
            r = idx[t]
            for c in range(3):
                a[t, c] = C[r, c]
            bound[t] = hi[r] if sign[t] > 0.0 else lo[r]
        if not _solve3(a, bound, x):
            return False
        at = np.empty((3, 3))
        rhs = np.empty(3)
        for r in range(3):
            s = g[r]
            for c in range(3):
                at[r, c] = a[c, r]
                s += H[r, c] * x[c]
            rhs[r] = -s
        mu = np.empty(3)
        if not _solve3(at, rhs, mu):
            return False
        for t in range(3):
            if mu[t] * sign[t] < -MULTIPLIER_TOL:
                return False
    else:
        size = q + na
        kkt = np.zeros((size, size))
        sol = np.empty(size)
        for r in range(q):
            for c in range(q):
                kkt[r, c] = H[r, c]
            sol[r] = -g[r]
        for t in range(na):
            r = idx[t]
            for c in range(q):
                kkt[c, q + t] = C[r, c]
                kkt[q + t, c] = C[r, c]
            sol[q + t] = hi[r] if sign[t] > 0.0 else lo[r]
        if not _lu_solve(kkt, sol):
            return False
        for t in range(na):
            if not sol[q + t] * sign[t] >= -MULTIPLIER_TOL:
                return False
        for c in range(q):
            v = sol[c]
            if v - v != 0.0:
                return False
            x[c] = v
    for r in range(nrow):
        s = 0.0
        for c in range(q):
            s += C[r, c] * x[c]
        if not (s - lo[r] >= -FEAS_TOL and hi[r] - s >= -FEAS_TOL):
            return False
    return True


@_jit(
    "Tuple((f8[:, :], f8[:, :], f8[:, :], f8[:], f8[:]))"
    "(f8[:, :], f8[:], i8, i8[:, :], f8[:], f8[:, :], f8, f8[:], f8[:, :], f8)"
)
def geometry(
    poses: Array,
    offset: Array,
    kind: int,
    edges: Any,
    d_star: Array,
    shape: Array,
    heading_offset: float,
    weights: Array,
    obstacles: Array,
    team_range: float,
) -> tuple[Array, Array, Array, Array, Array]:
    """The tick's geometry, before the stage machine.

    Args:
        poses: ``(n, 3)`` [m, m, rad].
        offset: ``(n,)`` offsets ``l`` [m].
        kind: :data:`DISTANCES` or :data:`FRAME`, the formation task.
        edges: ``(m, 2)`` formation edges (``distances``; ``(0, 2)`` for ``frame``).
        d_star: ``(m,)`` desired edge lengths [m] (``distances``).
        shape: ``(n, 2)`` the shape minus its centroid [m] (``frame``).
        heading_offset: the shape's heading offset [rad] (as the navigation task's).
        weights: ``(n,)`` ``a_i - 1/n`` (eq. 12-13) [-].
        obstacles: ``(k, 2)`` [m].
        team_range: the team's sensing range [m].

    Returns:
        ``(points, cs, unit, ferr, info)``: offset points ``(n, 2)`` [m], ``(cos, sin)`` of the
        headings ``(n, 2)``, the edges' unit vectors ``(m, 2)``, the formation error ``ferr``
        (``distances``: ``d - d*`` ``(m,)``; ``frame``: ``R^T (p_i - p_c) - s_i`` stacked
        ``(2n,)``) [m] and ``info = (x_c, y_c, ||ferr||, k_team, X, Y, cos, sin)``
        ([m, m, m, count, m, m, -, -]): the centroid, the error norm, the number of obstacle
        points within ``team_range`` of the centroid, the heading vector
        ``sum_i (a_i - 1/n) p_i`` of eq. 13 and the team frame's rotation
        ``atan2(Y, X) - heading_offset``.
    """
    n = poses.shape[0]
    m = edges.shape[0]
    points = np.empty((n, 2))
    cs = np.empty((n, 2))
    cx = 0.0
    cy = 0.0
    hx = 0.0
    hy = 0.0
    for i in range(n):
        th = poses[i, 2]
        c = math.cos(th)
        s = math.sin(th)
        cs[i, 0] = c
        cs[i, 1] = s
        points[i, 0] = poses[i, 0] + offset[i] * c
        points[i, 1] = poses[i, 1] + offset[i] * s
        cx += points[i, 0]
        cy += points[i, 1]
        hx += weights[i] * points[i, 0]
        hy += weights[i] * points[i, 1]
    cx *= 1.0 / n
    cy *= 1.0 / n
    th = math.atan2(hy, hx) - heading_offset
    rc = math.cos(th)
    rs = math.sin(th)
    unit = np.empty((m, 2))
    norm2 = 0.0
    if kind == FRAME:
        ferr = np.empty(2 * n)
        for i in range(n):
            rx = points[i, 0] - cx
            ry = points[i, 1] - cy
            ex = rx * rc + ry * rs - shape[i, 0]
            ey = -rx * rs + ry * rc - shape[i, 1]
            ferr[2 * i] = ex
            ferr[2 * i + 1] = ey
            norm2 += ex * ex + ey * ey
    else:
        ferr = np.empty(m)
    for e in range(m):
        i = edges[e, 0]
        j = edges[e, 1]
        dx = points[j, 0] - points[i, 0]
        dy = points[j, 1] - points[i, 1]
        d = math.hypot(dx, dy)
        inv = 1.0 / max(d, 1e-12)
        unit[e, 0] = dx * inv
        unit[e, 1] = dy * inv
        ferr[e] = d - d_star[e]
        norm2 += ferr[e] * ferr[e]
    k = 0
    for o in range(obstacles.shape[0]):
        if math.hypot(cx - obstacles[o, 0], cy - obstacles[o, 1]) <= team_range:
            k += 1
    info = np.empty(8)
    info[0] = cx
    info[1] = cy
    info[2] = math.sqrt(norm2)
    info[3] = k
    info[4] = hx
    info[5] = hy
    info[6] = rc
    info[7] = rs
    return points, cs, unit, ferr, info


@_jit(
    "Tuple((i8, f8[:], f8[:, :], f8, f8, b1))"
    "(f8[:, :], f8[:, :], f8[:, :], f8[:], f8[:], f8[:, :], i8, i8[:, :], f8[:, :], f8[:, :],"
    " f8[:], f8[:], f8[:], i8[:], f8[:])"
)
def s2_solve(
    points: Array,
    cs: Array,
    unit: Array,
    ferr: Array,
    info: Array,
    obstacles: Array,
    kind: int,
    edges: Any,
    shape: Array,
    robot: Array,
    weights: Array,
    params: Array,
    nav: Array,
    act_idx: Any,
    act_sign: Array,
) -> tuple[int, Array, Array, float, float, bool]:
    """The S2 hierarchy's fast paths (the module docstring, point 2).

    Args:
        points: :func:`geometry`'s offset points of this tick.
        cs: :func:`geometry`'s ``(cos, sin)``.
        unit: :func:`geometry`'s edge unit vectors.
        ferr: :func:`geometry`'s ``d - d*``.
        info: :func:`geometry`'s ``info``.
        obstacles: ``(k, 2)`` [m].
        kind: :data:`DISTANCES` or :data:`FRAME`, the formation task.
        edges: ``(m, 2)`` formation edges (``distances``).
        shape: ``(n, 2)`` the shape minus its centroid [m] (``frame``).
        robot: ``(n, 5)`` per robot: offset ``l`` [m], ``1/r`` [1/m], ``b / (2 r)`` [-],
            ``r / 2`` [m], ``r / b`` [-] (``r`` wheel radius, ``b`` track).
        weights: ``(n,)`` ``a_i - 1/n`` of eq. 12-13 [-].
        params: ``(5 + 4n,)``: formation gain [1/s], ``m / n`` [-] (``distances``), team
            safety [m], team gain
            [1/s], team sensing range [m], then the wheel box ``lower (2n)``, ``upper (2n)``
            [rad/s].
        nav: ``(3,)`` the navigation rates ``b`` of eq. 16 [m/s, m/s, rad/s].
        act_idx: the rows of the previous level-2 active set (empty: none).
        act_sign: per row, +1 at its upper bound, -1 at its lower one.

    Returns:
        ``(code, w (2n,) [rad/s], u (n, 2) [m/s, rad/s], ||A1 v - b1||, ||A2 v - b2||,
        kkt_hit)``; ``code`` :data:`OK` or a key of :data:`REASONS` (then the rest is
        meaningless).
    """
    n = points.shape[0]
    n2 = 2 * n
    m = edges.shape[0]
    fgain = params[0]
    kscale = params[1]
    t_safety = params[2]
    t_gain = params[3]
    t_range = params[4]
    lower = params[5:5 + n2]
    upper = params[5 + n2:5 + 2 * n2]
    w_out = np.zeros(n2)
    u_out = np.zeros((n, 2))
    cx = info[0]
    cy = info[1]
    # -- wheel maps: w_i = Ginv_i v_i, v_i = G_i w_i -------------------------------------------
    ginv = np.empty((n, 2, 2))
    gmap = np.empty((n, 2, 2))
    for i in range(n):
        c = cs[i, 0]
        s = cs[i, 1]
        alpha = robot[i, 1]
        beta = robot[i, 2] / robot[i, 0]
        ginv[i, 0, 0] = alpha * c + beta * s
        ginv[i, 0, 1] = alpha * s - beta * c
        ginv[i, 1, 0] = alpha * c - beta * s
        ginv[i, 1, 1] = alpha * s + beta * c
        gamma = robot[i, 3]
        delta = robot[i, 4] * robot[i, 0]
        gmap[i, 0, 0] = gamma * c + delta * s
        gmap[i, 0, 1] = gamma * c - delta * s
        gmap[i, 1, 0] = gamma * s - delta * c
        gmap[i, 1, 1] = gamma * s + delta * c
    # -- level 1: the formation; its null space, the rigid motions: translations along x, y
    # and the rotation about the centroid
    basis = np.zeros((n2, 3))
    tr = 1.0 / math.sqrt(n)
    rot2 = 0.0
    for i in range(n):
        basis[2 * i, 0] = tr
        basis[2 * i + 1, 1] = tr
        rx = -(points[i, 1] - cy)
        ry = points[i, 0] - cx
        basis[2 * i, 2] = rx
        basis[2 * i + 1, 2] = ry
        rot2 += rx * rx + ry * ry
    rinv = 1.0 / max(math.sqrt(rot2), 1e-300)
    for i in range(n2):
        basis[i, 2] *= rinv
    if kind == DISTANCES:
        # K = J^T J, rhs = J^T b from the edges, then K + s R R^T (see FormationTask)
        kmat = np.zeros((n2, n2))
        rhs = np.zeros(n2)
        for e in range(m):
            i = edges[e, 0]
            j = edges[e, 1]
            ux = unit[e, 0]
            uy = unit[e, 1]
            be = -fgain * ferr[e]
            xx = ux * ux
            xy = ux * uy
            yy = uy * uy
            for a, b, sg in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
                kmat[2 * a, 2 * b] += sg * xx
                kmat[2 * a, 2 * b + 1] += sg * xy
                kmat[2 * a + 1, 2 * b] += sg * xy
                kmat[2 * a + 1, 2 * b + 1] += sg * yy
            rhs[2 * i] -= ux * be
            rhs[2 * i + 1] -= uy * be
            rhs[2 * j] += ux * be
            rhs[2 * j + 1] += uy * be
        # K + s R R^T: K on range(R)^perp, s I on range(R); rigid when positive definite
        for r in range(n2):
            for c in range(r + 1):
                rr = basis[r, 0] * basis[c, 0] + basis[r, 1] * basis[c, 1]
                kmat[r, c] += kscale * (rr + basis[r, 2] * basis[c, 2])
        # Cholesky (lower triangle, in place); pivots checked as the generic path does
        pmin = math.inf
        pmax = 0.0
        for c in range(n2):
            s = kmat[c, c]
            for k in range(c):
                s -= kmat[c, k] * kmat[c, k]
            if not s > 0.0:
                return 1, w_out, u_out, 0.0, 0.0, False
            p = math.sqrt(s)
            kmat[c, c] = p
            pmin = min(pmin, p)
            pmax = max(pmax, p)
            for r in range(c + 1, n2):
                t = kmat[r, c]
                for k in range(c):
                    t -= kmat[r, k] * kmat[c, k]
                kmat[r, c] = t / p
        if not pmin * pmin >= FORMATION_RANK_TOL * pmax * pmax:
            return 1, w_out, u_out, 0.0, 0.0, False
        xv = rhs.copy()  # the min-norm least-squares solution: (K + s R R^T)^-1 J^T b
        for r in range(n2):
            t = xv[r]
            for k in range(r):
                t -= kmat[r, k] * xv[k]
            xv[r] = t / kmat[r, r]
        for r in range(n2 - 1, -1, -1):
            t = xv[r]
            for k in range(r + 1, n2):
                t -= kmat[k, r] * xv[k]
            xv[r] = t / kmat[r, r]
    else:
        # the team frame (FrameFormationTask): v0_i = R b_i meets J_e v0 = b; minus its
        # rigid-motion part it is the min-norm solution
        rc = info[6]
        rs = info[7]
        xv = np.empty(n2)
        for i in range(n):
            bx = -fgain * ferr[2 * i]
            by = -fgain * ferr[2 * i + 1]
            xv[2 * i] = rc * bx - rs * by
            xv[2 * i + 1] = rs * bx + rc * by
        p0 = 0.0
        p1 = 0.0
        p2 = 0.0
        for r in range(n2):
            p0 += basis[r, 0] * xv[r]
            p1 += basis[r, 1] * xv[r]
            p2 += basis[r, 2] * xv[r]
        for r in range(n2):
            xv[r] -= basis[r, 0] * p0 + basis[r, 1] * p1 + basis[r, 2] * p2
    xw = np.empty(n2)
    nw = np.empty((n2, 3))
    for i in range(n):
        for a in range(2):
            xw[2 * i + a] = ginv[i, a, 0] * xv[2 * i] + ginv[i, a, 1] * xv[2 * i + 1]
            for c in range(3):
                nw[2 * i + a, c] = (
                    ginv[i, a, 0] * basis[2 * i, c] + ginv[i, a, 1] * basis[2 * i + 1, c]
                )
    for r in range(n2):
        x = xw[r]
        if x - x != 0.0:
            return 6, w_out, u_out, 0.0, 0.0, False
        if not (x - lower[r] >= -FEAS_TOL and upper[r] - x >= -FEAS_TOL):
            return 2, w_out, u_out, 0.0, 0.0, False
    # -- level 2: team rows C v <= d (in z: cz z <= dz), navigation over the rigid motions ----
    k_team = 0
    for o in range(obstacles.shape[0]):
        if math.hypot(cx - obstacles[o, 0], cy - obstacles[o, 1]) <= t_range:
            k_team += 1
    cv = np.empty((k_team, 2))  # per row: the v-space coefficients -(1/n) n_ot, every robot
    drow = np.empty(k_team)  # gain (d - d_s) [m/s]
    dz = np.empty(k_team)
    cz = np.empty((k_team, 3))
    inv_n = 1.0 / n
    row = 0
    for o in range(obstacles.shape[0]):
        dx = cx - obstacles[o, 0]
        dy = cy - obstacles[o, 1]
        d = math.hypot(dx, dy)
        if not d <= t_range:
            continue
        if d < TINY:
            ux, uy = 1.0, 0.0
        else:
            ux, uy = dx / d, dy / d
        ax = -ux * inv_n
        ay = -uy * inv_n
        cv[row, 0] = ax
        cv[row, 1] = ay
        cxv = 0.0
        for i in range(n):
            cxv += ax * xv[2 * i] + ay * xv[2 * i + 1]
        drow[row] = t_gain * (d - t_safety)
        margin = drow[row] - cxv
        if not margin >= -FEAS_TOL:
            return 3, w_out, u_out, 0.0, 0.0, False
        dz[row] = margin
        for c in range(3):
            s = 0.0
            for i in range(n):
                s += ax * basis[2 * i, c] + ay * basis[2 * i + 1, c]
            cz[row, c] = s
        row += 1
    hx = info[4]
    hy = info[5]
    den = max(hx * hx + hy * hy, 1e-24)
    az = np.zeros((3, 3))
    bz = np.empty(3)
    a2v = np.zeros(3)
    for i in range(n):
        px = -hy / den * weights[i]
        py = hx / den * weights[i]
        for c in range(3):
            az[0, c] += inv_n * basis[2 * i, c]
            az[1, c] += inv_n * basis[2 * i + 1, c]
            az[2, c] += px * basis[2 * i, c] + py * basis[2 * i + 1, c]
        a2v[0] += inv_n * xv[2 * i]
        a2v[1] += inv_n * xv[2 * i + 1]
        a2v[2] += px * xv[2 * i] + py * xv[2 * i + 1]
    for r in range(3):
        bz[r] = nav[r] - a2v[r]
    z = np.empty(3)
    if not _solve3(az, bz, z):
        return 4, w_out, u_out, 0.0, 0.0, False
    kkt_hit = False
    if act_idx.shape[0] > 0:
        # the previous tick's active set first: exact when its KKT conditions hold
        nrow = n2 + k_team
        crows = np.empty((nrow, 3))
        lo = np.empty(nrow)
        hi = np.empty(nrow)
        for r in range(n2):
            for c in range(3):
                crows[r, c] = nw[r, c]
            lo[r] = lower[r] - xw[r]
            hi[r] = upper[r] - xw[r]
        for t in range(k_team):
            for c in range(3):
                crows[n2 + t, c] = cz[t, c]
            lo[n2 + t] = -ROW_INF
            hi[n2 + t] = dz[t]
        hmat = np.empty((3, 3))
        gvec = np.empty(3)
        for r in range(3):
            s = 0.0
            for t in range(3):
                s += az[t, r] * bz[t]
            gvec[r] = -s
            for c in range(3):
                s = 0.0
                for t in range(3):
                    s += az[t, r] * az[t, c]
                hmat[r, c] = s
        guess = np.empty(3)
        if _kkt(hmat, gvec, crows, lo, hi, act_idx, act_sign, guess):
            z[0], z[1], z[2] = guess[0], guess[1], guess[2]
            kkt_hit = True
    w2 = np.empty(n2)
    v2 = np.empty(n2)
    for r in range(n2):
        w2[r] = xw[r] + nw[r, 0] * z[0] + nw[r, 1] * z[1] + nw[r, 2] * z[2]
        v2[r] = xv[r] + basis[r, 0] * z[0] + basis[r, 1] * z[1] + basis[r, 2] * z[2]
    if not kkt_hit:
        # the least-squares point: the optimum when it meets the box and every row
        for r in range(n2):
            x = w2[r]
            if not (x - lower[r] >= -FEAS_TOL and upper[r] - x >= -FEAS_TOL):
                return 5, w_out, u_out, 0.0, 0.0, False
        for t in range(k_team):
            s = 0.0
            for i in range(n):
                s += cv[t, 0] * v2[2 * i] + cv[t, 1] * v2[2 * i + 1]
            if not s - drow[t] <= FEAS_TOL:
                return 5, w_out, u_out, 0.0, 0.0, False
    # -- the answer: clipped to the box (rounding only), commands and residuals -------------
    clipped = 0.0
    for r in range(n2):
        x = min(max(w2[r], lower[r]), upper[r])
        if x - x != 0.0:
            return 6, w_out, u_out, 0.0, 0.0, False
        w_out[r] = x
        clipped = max(clipped, abs(x - w2[r]))
    if clipped > FEAS_TOL:
        for i in range(n):
            for a in range(2):
                v2[2 * i + a] = gmap[i, a, 0] * w_out[2 * i] + gmap[i, a, 1] * w_out[2 * i + 1]
    r1 = 0.0
    for e in range(m):
        i = edges[e, 0]
        j = edges[e, 1]
        jv = unit[e, 0] * (v2[2 * j] - v2[2 * i]) + unit[e, 1] * (v2[2 * j + 1] - v2[2 * i + 1])
        t = jv + fgain * ferr[e]
        r1 += t * t
    if kind == FRAME:
        # J_e v, block i: R^T (v_i - mean v) - (J q_i) (h . v), q_i = e_i + s_i (J: +90 deg)
        rc = info[6]
        rs = info[7]
        mx = 0.0
        my = 0.0
        hv = 0.0
        for i in range(n):
            mx += v2[2 * i]
            my += v2[2 * i + 1]
            hv += (-hy / den * weights[i]) * v2[2 * i] + (hx / den * weights[i]) * v2[2 * i + 1]
        mx *= inv_n
        my *= inv_n
        for i in range(n):
            wx = v2[2 * i] - mx
            wy = v2[2 * i + 1] - my
            qx = ferr[2 * i] + shape[i, 0]
            qy = ferr[2 * i + 1] + shape[i, 1]
            tx = rc * wx + rs * wy + qy * hv + fgain * ferr[2 * i]
            ty = -rs * wx + rc * wy - qx * hv + fgain * ferr[2 * i + 1]
            r1 += tx * tx + ty * ty
    a2 = np.zeros(3)
    for i in range(n):
        a2[0] += inv_n * v2[2 * i]
        a2[1] += inv_n * v2[2 * i + 1]
        a2[2] += (-hy / den * weights[i]) * v2[2 * i] + (hx / den * weights[i]) * v2[2 * i + 1]
    r2 = 0.0
    for r in range(3):
        t = a2[r] - nav[r]
        r2 += t * t
    for i in range(n):
        wl = w_out[2 * i]
        wr = w_out[2 * i + 1]
        u_out[i, 0] = robot[i, 3] * wl + robot[i, 3] * wr
        u_out[i, 1] = -robot[i, 4] * wl + robot[i, 4] * wr
    return OK, w_out, u_out, math.sqrt(r1), math.sqrt(r2), kkt_hit


class Tick(NamedTuple):
    """:func:`geometry`'s answer for one tick, and the tick's obstacle points.

    The obstacle points are those the kernels read (made C-contiguous and writable once, by
    :meth:`FastS2.geometry`), so that :meth:`FastS2.solve` works on the same ones.
    """

    points: Array
    cs: Array
    unit: Array
    ferr: Array
    info: Array
    obstacles: Array


class FastS2:
    """The compiled S2 path of one Controller: its tasks' constants, packed once.

    Args:
        kind: :data:`DISTANCES` or :data:`FRAME`.
        edges: ``(m, 2)`` formation edges and d_star: ``(m,)`` [m] (``distances``; empty for
            ``frame``).
        shape: ``(n, 2)`` the formation shape minus its centroid [m] (``frame``).
        heading_offset: the shape's heading offset [rad] (the navigation task's).
        formation_gain: [1/s].
        offset: ``(n,)`` [m]; weights: ``(n,)`` heading weights ``a_i`` [-].
        team_safety [m], team_gain [1/s], team_range [m]: the team-obstacle task.
        wheel_radius, track: ``(n,)`` [m]; lower, upper: the wheel box ``(2n,)`` [rad/s].

    The arrays handed to the compiled functions are private, C-contiguous and writable (numba
    compiles one signature; a read-only or strided array would not match it).
    """

    def __init__(
        self,
        kind: int,
        edges: Any,
        d_star: Array,
        shape: Array,
        heading_offset: float,
        formation_gain: float,
        offset: Array,
        weights: Array,
        team_safety: float,
        team_gain: float,
        team_range: float,
        wheel_radius: Array,
        track: Array,
        lower: Array,
        upper: Array,
    ) -> None:
        n = len(offset)
        if kind not in (DISTANCES, FRAME):
            raise ValueError(f"kind must be DISTANCES or FRAME, got {kind!r}")
        self.kind = kind
        self.edges = np.array(edges, dtype=np.int64).reshape(-1, 2)
        self.d_star = np.array(d_star, dtype=np.float64).reshape(-1)
        self.shape = np.array(shape, dtype=np.float64).reshape(n, 2)
        self.heading_offset = float(heading_offset)
        self.offset = np.array(offset, dtype=np.float64).reshape(n)
        r = np.asarray(wheel_radius, dtype=np.float64).reshape(n)
        b = np.asarray(track, dtype=np.float64).reshape(n)
        self.robot = np.ascontiguousarray(
            np.stack([self.offset, 1.0 / r, 0.5 * b / r, 0.5 * r, r / b], axis=1)
        )
        self.weights = np.array(weights, dtype=np.float64).reshape(n) - 1.0 / n
        self.team_range = float(team_range)
        head = [float(formation_gain), len(self.edges) / n, float(team_safety),
                float(team_gain), float(team_range)]
        self.params = np.concatenate(
            [np.array(head), np.asarray(lower, dtype=np.float64).reshape(2 * n),
             np.asarray(upper, dtype=np.float64).reshape(2 * n)]
        )
        self._nav = np.zeros(3)
        self._no_idx = np.zeros(0, dtype=np.int64)
        self._no_sign = np.zeros(0)

    def geometry(self, poses: Array, obstacles: Array) -> Tick:
        """:func:`geometry` of ``poses`` ``(n, 3)`` and ``obstacles`` ``(k, 2)`` [m, rad]."""
        obs = _plain(obstacles)
        points, cs, unit, ferr, info = geometry(
            _plain(poses), self.offset, self.kind, self.edges, self.d_star, self.shape,
            self.heading_offset, self.weights, obs, self.team_range,
        )
        return Tick(points, cs, unit, ferr, info, obs)

    def solve(
        self,
        tick: Tick,
        rates: tuple[float, float, float],
        active: tuple[Any, Any] | None,
    ) -> tuple[str | None, Array, Array, float, float, bool]:
        """:func:`s2_solve` at ``tick``.

        ``rates``: the navigation rates of eq. 16 [m/s, m/s, rad/s]; ``active``: the previous
        level-2 active set ``(rows, signs)``, or None. Returns ``(reason, w, u, ||A1 v - b1||,
        ||A2 v - b2||, kkt_hit)``: ``reason`` None when the answer is the HQP's optimum, else
        why the generic path must answer this tick (:data:`REASONS`; the rest is then
        meaningless).
        """
        nav = self._nav
        nav[0], nav[1], nav[2] = rates
        if active is None:
            idx, sign = self._no_idx, self._no_sign
        else:
            idx = np.ascontiguousarray(active[0], dtype=np.int64)
            sign = np.ascontiguousarray(active[1], dtype=np.float64)
        code, w, u, r1, r2, hit = s2_solve(
            tick.points, tick.cs, tick.unit, tick.ferr, tick.info, tick.obstacles, self.kind,
            self.edges, self.shape, self.robot, self.weights, self.params, nav, idx, sign,
        )
        return (None if code == OK else REASONS[code]), w, u, r1, r2, hit


def _plain(a: Array) -> Array:
    """``a`` as a writable C-contiguous float64 array (a copy only when it is not one)."""
    if a.dtype == np.float64 and a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="C")
