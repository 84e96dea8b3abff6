"""Edge sets of a distance formation and their rigidity.

An edge set is an ``(m, 2)`` integer array of robot index pairs ``(i, j)`` with ``i < j``; the
formation task controls the distance of each edge (eq. 7-10). ``all`` is the paper's choice
(``n (n - 1) / 2`` edges); ``rigid`` is a minimally rigid set of ``2 n - 3`` edges built by
Henneberg vertex additions, which keeps the task small for large fleets.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

EdgeSpec = str | Sequence[Sequence[int]]


def all_pairs(n: int) -> NDArray[np.int64]:
    """Every pair ``(i, j)``, ``i < j``, in the paper's order (12, 13, ..., 23, ...).

    Args:
        n: number of robots.

    Returns:
        Edge array of shape ``(n (n - 1) / 2, 2)``.
    """
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1).astype(np.int64)


def minimally_rigid(shape: NDArray[np.float64]) -> NDArray[np.int64]:
    """A minimally rigid edge set of ``2 n - 3`` edges for the points of ``shape``.

    Henneberg type-I construction: start from the best-conditioned triangle of the first robots,
    then attach every further robot to the two already placed robots that make the widest angle
    at it (the best-conditioned pair), so the framework stays infinitesimally rigid.

    Args:
        shape: formation points, shape ``(n, 2)`` [m].

    Returns:
        Edge array of shape ``(2 n - 3, 2)`` (``(1, 2)`` for ``n = 2``).
    """
    pts = np.asarray(shape, dtype=float)
    n = len(pts)
    if n < 2:
        raise ValueError(f"a formation needs at least 2 robots, got {n}")
    if n == 2:
        return np.array([[0, 1]], dtype=np.int64)
    edges: list[tuple[int, int]] = [(0, 1)]
    placed = [0, 1]
    for k in range(2, n):
        best: tuple[float, int, int] | None = None
        for ai in range(len(placed)):
            for bi in range(ai + 1, len(placed)):
                a, b = placed[ai], placed[bi]
                da, db = pts[a] - pts[k], pts[b] - pts[k]
                na, nb = float(np.linalg.norm(da)), float(np.linalg.norm(db))
                if na < 1e-9 or nb < 1e-9:
                    continue
                sin = abs(float(da[0] * db[1] - da[1] * db[0])) / (na * nb)
                if best is None or sin > best[0] + 1e-12:
                    best = (sin, a, b)
        if best is None:
            raise ValueError(f"robot {k} coincides with another formation point")
        _, a, b = best
        edges.append((min(a, k), max(a, k)))
        edges.append((min(b, k), max(b, k)))
        placed.append(k)
    return np.array(sorted(edges), dtype=np.int64)


def rigidity_matrix(points: NDArray[np.float64], edges: NDArray[np.int64]) -> NDArray[np.float64]:
    """Jacobian of the edge lengths with respect to the stacked points (eq. 8-9).

    Args:
        points: shape ``(n, 2)`` [m].
        edges: shape ``(m, 2)``.

    Returns:
        Matrix of shape ``(m, 2 n)`` [-]; row ``k`` holds ``-n_ij`` at robot ``i`` and ``n_ij`` at
        robot ``j``.
    """
    pts = np.asarray(points, dtype=float)
    n = len(pts)
    diff = pts[edges[:, 1]] - pts[edges[:, 0]]  # (m, 2)
    dist = np.linalg.norm(diff, axis=1)
    unit = diff / np.maximum(dist, 1e-12)[:, None]
    m = len(edges)
    jac = np.zeros((m, n, 2))
    rows = np.arange(m)
    jac[rows, edges[:, 0]] = -unit
    jac[rows, edges[:, 1]] = unit
    return jac.reshape(m, 2 * n)


def is_infinitesimally_rigid(points: NDArray[np.float64], edges: NDArray[np.int64]) -> bool:
    """Whether the framework ``(points, edges)`` is infinitesimally rigid in the plane.

    True when the rigidity matrix has rank ``2 n - 3`` (``1`` for two robots): the only motions
    that keep every edge length are translations and rotations of the whole formation.
    """
    n = len(points)
    if n < 2:
        return False
    need = 2 * n - 3
    if len(edges) < need:
        return False
    r = rigidity_matrix(points, edges)
    s = np.linalg.svd(r, compute_uv=False)
    scale = max(1.0, float(s[0])) if len(s) else 1.0
    return int(np.sum(s > 1e-8 * scale)) >= need


DEGENERATE_TOL = 1e-3
"""A shape whose all-pairs rigidity matrix has its ``(2n - 3)``-th singular value below this
share of its largest is degenerate for inter-distances (collinear or nearly so) [-]."""


def is_degenerate(shape: NDArray[np.float64]) -> bool:
    """Whether inter-distances cannot hold ``shape`` ``(n, 2)`` [m] well (e.g. a line).

    True when even every pair of robots leaves the framework not infinitesimally rigid, or
    rigid only by a thin margin: the ``(2n - 3)``-th singular value of the all-pairs rigidity
    matrix is below :data:`DEGENERATE_TOL` of the largest. A straight line of robots is the
    typical case (every edge length is stationary under sideways motions).
    """
    pts = np.asarray(shape, dtype=float)
    n = len(pts)
    if n < 3:
        return False
    s = np.linalg.svd(rigidity_matrix(pts, all_pairs(n)), compute_uv=False)
    return bool(s[2 * n - 4] < DEGENERATE_TOL * s[0])


def resolve_edges(
    shape: NDArray[np.float64], spec: EdgeSpec, check_rigid: bool = True
) -> NDArray[np.int64]:
    """Turn an edge specification into an edge array, validating it.

    Args:
        shape: formation points, shape ``(n, 2)`` [m].
        spec: ``"all"``, ``"rigid"`` or an explicit list of index pairs.
        check_rigid: require the edges to make the formation infinitesimally rigid (the
            distance task needs it; the team-frame task does not use edges to hold the shape).

    Returns:
        Edge array ``(m, 2)`` with ``i < j`` in each row.

    Raises:
        ValueError: unknown keyword, index out of range, a self-loop, a duplicate edge, or
            (with ``check_rigid``) an edge set that does not make the formation rigid.
    """
    pts = np.asarray(shape, dtype=float)
    n = len(pts)
    if isinstance(spec, str):
        if spec == "all":
            edges = all_pairs(n)
        elif spec == "rigid":
            edges = minimally_rigid(pts)
        else:
            raise ValueError(f"edges must be 'all', 'rigid' or a list of pairs, got {spec!r}")
        if check_rigid and not is_infinitesimally_rigid(pts, edges):
            # Collinear points: every edge length is stationary under sideways motions, so the
            # inter-distance task (eq. 10) cannot hold the robots on the line to first order.
            raise ValueError(
                "the shape is degenerate (its points are collinear or nearly so): "
                "inter-distances cannot hold it; use formation.task: frame (or auto), "
                "or move a point off the line"
            )
        return edges
    seen: set[tuple[int, int]] = set()
    out: list[tuple[int, int]] = []
    for k, pair in enumerate(spec):
        if len(pair) != 2:
            raise ValueError(f"edge {k} must be a pair of robot indices, got {list(pair)!r}")
        i, j = int(pair[0]), int(pair[1])
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge {k} {[i, j]} names a robot outside 0..{n - 1}")
        if i == j:
            raise ValueError(f"edge {k} joins robot {i} to itself")
        key = (min(i, j), max(i, j))
        if key in seen:
            raise ValueError(f"edge {k} {[i, j]} is listed twice")
        seen.add(key)
        out.append(key)
    edges = np.array(out, dtype=np.int64).reshape(-1, 2)
    if check_rigid and not is_infinitesimally_rigid(pts, edges):
        raise ValueError(
            f"the {len(edges)} edges listed do not make the formation rigid "
            f"(need rank {2 * n - 3}; use 'rigid', add edges, or formation.task: frame)"
        )
    return edges
