"""Edge sets of the distance formation and their rigidity (eq. 7-9)."""

from __future__ import annotations

import numpy as np
import pytest

from fleetd.graph import (
    all_pairs,
    is_infinitesimally_rigid,
    minimally_rigid,
    resolve_edges,
    rigidity_matrix,
)
from tests.fleets import random_shape, regular_polygon


def test_all_pairs_is_the_papers_order() -> None:
    """all_pairs(4) lists 12, 13, 14, 23, 24, 34 (eq. 9) and has n(n-1)/2 rows."""
    e = all_pairs(4)
    assert e.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert len(all_pairs(10)) == 45


@pytest.mark.parametrize("n", [3, 4, 6, 10, 20, 50])
def test_minimally_rigid_has_2n_minus_3_edges_and_is_rigid(n: int) -> None:
    """The Henneberg set has 2n-3 distinct edges and the framework is infinitesimally rigid."""
    rng = np.random.default_rng(n)
    for shape in (regular_polygon(n, 3.0), random_shape(rng, n)):
        e = minimally_rigid(shape)
        assert len(e) == 2 * n - 3
        assert len({tuple(x) for x in e.tolist()}) == len(e)
        assert np.all(e[:, 0] < e[:, 1])
        assert is_infinitesimally_rigid(shape, e)


def test_rigidity_matrix_matches_finite_differences() -> None:
    """Row ij of the rigidity matrix is the gradient of ||p_j - p_i|| (eq. 8)."""
    rng = np.random.default_rng(7)
    pts = rng.normal(size=(5, 2))
    e = all_pairs(5)

    def lengths(x: np.ndarray) -> np.ndarray:
        p = x.reshape(5, 2)
        return np.linalg.norm(p[e[:, 1]] - p[e[:, 0]], axis=1)

    h = 1e-6
    x0 = pts.ravel()
    fd = np.stack(
        [(lengths(x0 + h * ei) - lengths(x0 - h * ei)) / (2 * h) for ei in np.eye(10)], axis=1
    )
    np.testing.assert_allclose(rigidity_matrix(pts, e), fd, atol=1e-8)


def test_rigidity_detects_flexible_and_collinear_frameworks() -> None:
    """A 4-cycle flexes, collinear points flex sideways, a braced square is rigid."""
    sq = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    cycle = np.array([[0, 1], [1, 2], [2, 3], [0, 3]])
    assert not is_infinitesimally_rigid(sq, cycle)
    assert is_infinitesimally_rigid(sq, np.vstack([cycle, [[0, 2]]]))
    line = np.column_stack([np.arange(4.0), np.zeros(4)])
    assert not is_infinitesimally_rigid(line, all_pairs(4))


@pytest.mark.parametrize(
    ("spec", "reason"),
    [
        ("some", "must be 'all', 'rigid'"),
        ([[0, 1, 2]], "must be a pair"),
        ([[0, 9]], "outside"),
        ([[1, 1]], "to itself"),
        ([[0, 1], [1, 0], [1, 2], [0, 2], [2, 3], [0, 3]], "listed twice"),
        ([[0, 1], [1, 2], [2, 3], [0, 3]], "do not make the formation rigid"),
    ],
)
def test_resolve_edges_rejects_bad_specs(spec: object, reason: str) -> None:
    """Bad edge specs raise ValueError naming the problem."""
    sq = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    with pytest.raises(ValueError, match=reason):
        resolve_edges(sq, spec)  # type: ignore[arg-type]  # bad specs on purpose


@pytest.mark.parametrize("spec", ["all", "rigid"])
def test_collinear_shapes_are_refused_for_every_edge_keyword(spec: str) -> None:
    """Three or more points on a line (or within 1e-10 of it) cannot be held by distances."""
    line = np.column_stack([np.arange(4.0), np.zeros(4)])
    almost = line + np.array([[0.0, 0.0], [0.0, 1e-10], [0.0, 0.0], [0.0, 0.0]])
    for shape in (line, almost):
        with pytest.raises(ValueError, match="collinear"):
            resolve_edges(shape, spec)
    bent = line + np.array([[0.0, 0.0], [0.0, 0.3], [0.0, 0.0], [0.0, -0.2]])
    assert len(resolve_edges(bent, spec)) in (5, 6)
    two = np.array([[0.0, 0.0], [2.0, 0.0]])  # two robots: a line is all there is
    assert resolve_edges(two, spec).tolist() == [[0, 1]]


def test_resolve_edges_normalizes_explicit_pairs() -> None:
    """Explicit pairs come back with i < j, in the given order."""
    sq = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    e = resolve_edges(sq, [[1, 0], [2, 1], [3, 2], [3, 0], [2, 0]])
    assert e.tolist() == [[0, 1], [1, 2], [2, 3], [0, 3], [0, 2]]
