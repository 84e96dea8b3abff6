"""Planar obstacle geometry and the sensor model: closest points of circles and polygons."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd import geometry
from fleetd.geometry import (
    Circle,
    Obstacle,
    Polygon,
    clearance,
    closest_all,
    closest_many,
    nearest_per_sector,
    sense,
)


def brute_boundary_distance(poly: Polygon, p: np.ndarray, k: int = 4000) -> float:
    """Distance from p to a dense sampling of the polygon's boundary."""
    v = np.asarray(poly.vertices)
    pts = []
    for a, b in zip(v, np.roll(v, -1, axis=0), strict=True):
        t = np.linspace(0.0, 1.0, k)[:, None]
        pts.append(a + t * (b - a))
    return float(np.min(np.linalg.norm(np.vstack(pts) - p, axis=1)))


def test_circle_closest_point_and_distance() -> None:
    """Outside: the point on the rim toward p; inside: p itself and distance 0."""
    c = Circle(center=(1.0, 2.0), radius=0.5)
    q = c.closest_point(np.array([4.0, 6.0]))
    np.testing.assert_allclose(q, [1.0 + 0.3, 2.0 + 0.4])
    assert c.distance(np.array([4.0, 6.0])) == 4.5
    inside = np.array([1.1, 2.1])
    np.testing.assert_array_equal(c.closest_point(inside), inside)
    assert c.distance(inside) == 0.0


def test_polygon_contains_and_closest_point_match_brute_force() -> None:
    """The closest point of a rotated square matches a dense boundary sampling."""
    a = math.radians(30)
    square = [(math.cos(a + k * math.pi / 2), math.sin(a + k * math.pi / 2)) for k in range(4)]
    poly = Polygon(vertices=tuple((3 + x, -1 + y) for x, y in square))
    rng = np.random.default_rng(5)
    for _ in range(30):
        p = rng.uniform(-2, 8, 2) + np.array([0.0, -1.0])
        if poly.contains(p):
            assert poly.distance(p) == 0.0
            continue
        d = poly.distance(p)
        assert abs(d - brute_boundary_distance(poly, p)) < 1e-3
        assert abs(np.linalg.norm(poly.closest_point(p) - p) - d) < 1e-12
    assert poly.contains(np.array([3.0, -1.0]))


def test_sense_respects_the_range() -> None:
    """One point per obstacle within the range of one query point; none when all are farther."""
    obs: list[Obstacle] = [
        Circle(center=(5.0, 0.0), radius=1.0),
        Polygon(vertices=((0, 3), (1, 3), (1, 4))),
    ]
    origin = np.array([[0.0, 0.0]])
    np.testing.assert_allclose(sense(obs, origin, 4.5), [[4.0, 0.0], [0.0, 3.0]])
    np.testing.assert_allclose(sense(obs, origin, 3.5), [[0.0, 3.0]])
    assert sense(obs, origin, 1.0).shape == (0, 2)
    assert sense([], origin, 10.0).shape == (0, 2)


def test_sense_from_several_query_points_merges_the_same_spot() -> None:
    """Each obstacle's closest point to every query point, query-major; one spot reported once."""
    obstacles: list[Obstacle] = [
        Circle(center=(3.0, 0.0), radius=0.5),
        Polygon(vertices=((0, 5), (1, 5), (1, 6))),
    ]
    pts = np.array([[0.0, 0.0], [2.0, 0.0]])
    query = np.vstack([pts, pts.mean(axis=0)])
    # The circle is seen from all three query points at the same spot: reported once; the
    # polygon (>= 5 m away) from none.
    np.testing.assert_allclose(sense(obstacles, query, 4.0), [[2.5, 0.0]])
    np.testing.assert_allclose(sense(obstacles, query, 1.0), [[2.5, 0.0]])  # only from (2, 0)
    off = np.array([[0.0, 1.0], [2.0, -1.0]])  # distinct spots for distinct query points
    q2 = np.vstack([off, off.mean(axis=0)])
    seen = sense(obstacles, q2, 3.5)
    assert len(seen) == 3
    c, r = np.array([3.0, 0.0]), 0.5
    ref = [c + (p - c) * r / np.linalg.norm(p - c) for p in q2]  # the rim towards each point
    np.testing.assert_allclose(seen, ref)
    assert sense(obstacles, query, 0.1).shape == (0, 2)


def test_closest_many_matches_brute_force_inside_points_included() -> None:
    """The vectorised closest points match a dense sampling of the boundary; inside: the point."""
    rng = np.random.default_rng(11)
    shapes: list[Obstacle] = [
        Circle(center=(1.0, -2.0), radius=0.7),
        Polygon(vertices=((0, 0), (2, 0), (2, 1), (1, 0.4), (0, 1))),  # non-convex
        Polygon(vertices=((5, 5), (5.7, 5.7), (5, 6.4), (4.3, 5.7))),
    ]
    for o in shapes:
        pts = rng.uniform(-1.0, 6.5, size=(200, 2))
        got = closest_many(o, pts)
        for p, q in zip(pts, got, strict=True):
            if isinstance(o, Circle):
                inside = np.linalg.norm(p - np.asarray(o.center)) <= o.radius
                ref = 0.0 if inside else np.linalg.norm(p - o.center) - o.radius
            else:
                inside = o.contains(p)
                ref = 0.0 if inside else brute_boundary_distance(o, p, 800)
            if inside:
                np.testing.assert_array_equal(q, p)
            assert abs(np.linalg.norm(q - p) - ref) < 2e-3


def test_clearance_is_the_nearest_obstacle_distance() -> None:
    """The clearance is the minimum distance over obstacles, inf without obstacles."""
    obs: list[Obstacle] = [
        Circle(center=(5.0, 0.0), radius=1.0),
        Circle(center=(0.0, 3.0), radius=0.5),
    ]
    assert clearance(obs, np.array([0.0, 0.0])) == 2.5
    assert clearance([], np.array([0.0, 0.0])) == math.inf


def _random_obstacles(rng: np.random.Generator, k: int) -> list[Obstacle]:
    out: list[Obstacle] = []
    for _ in range(k):
        c = rng.uniform(-6, 6, 2)
        if rng.random() < 0.5:
            out.append(Circle((float(c[0]), float(c[1])), float(rng.uniform(0.1, 2.0))))
        else:
            ang = np.sort(rng.uniform(0, 2 * math.pi, int(rng.integers(3, 7))))
            rad = rng.uniform(0.3, 2.0, len(ang))
            out.append(Polygon(tuple((float(c[0] + r * math.cos(a)), float(c[1] + r * math.sin(a)))
                                     for a, r in zip(ang, rad, strict=True))))
    return out


def test_the_small_sensor_paths_give_the_arrays_bits(monkeypatch: pytest.MonkeyPatch) -> None:
    """closest_all, sense and nearest_per_sector in scalars equal their array paths, bitwise."""
    rng = np.random.default_rng(11)
    cases = []
    for _ in range(300):
        obstacles = _random_obstacles(rng, int(rng.integers(1, 5)))
        queries = rng.uniform(-7, 7, (int(rng.integers(1, 6)), 2))
        if rng.random() < 0.2:  # on a vertex, on a circle's centre
            o = obstacles[0]
            queries[0] = o.center if isinstance(o, Circle) else o.vertices[0]
        cloud = np.vstack([rng.uniform(-7, 7, (int(rng.integers(0, 30)), 2)),
                           np.repeat(rng.uniform(-7, 7, (1, 2)), 2, axis=0)])  # a tie
        cases.append((obstacles, queries, cloud, float(rng.uniform(0.5, 6.0)),
                      int(rng.integers(1, 17))))
    small = []
    for obstacles, queries, cloud, rng_m, sectors in cases:
        small.append((closest_all(obstacles, queries), sense(obstacles, queries, rng_m),
                      nearest_per_sector(cloud, queries, rng_m, sectors)))
    monkeypatch.setattr(geometry, "SMALL", -1)  # every call on the array path
    for (obstacles, queries, cloud, rng_m, sectors), (ca, se, nps) in zip(cases, small,
                                                                          strict=True):
        cp, dist = closest_all(obstacles, queries)
        assert ca[0].tobytes() == cp.tobytes() and ca[1].tobytes() == dist.tobytes()
        assert ca[0].shape == cp.shape and ca[1].shape == dist.shape
        assert se.tobytes() == sense(obstacles, queries, rng_m).tobytes()
        assert nps.tolist() == nearest_per_sector(cloud, queries, rng_m, sectors).tolist()
        assert nps.dtype == np.int64


def test_merging_drops_the_same_points_as_the_row_norms() -> None:
    """The merge keeps exactly the points the arrays' row norms keep (ties at 1 mm included)."""
    rng = np.random.default_rng(5)
    for _ in range(300):
        pts = rng.uniform(-1, 1, (int(rng.integers(1, 25)), 2)) * rng.choice([1e-3, 1.0])
        keep = [0]
        for k in range(1, len(pts)):
            if float(np.min(np.linalg.norm(pts[keep] - pts[k], axis=1))) > geometry.SENSOR_MERGE:
                keep.append(k)
        assert geometry._merge(pts).tobytes() == pts[keep].tobytes()
