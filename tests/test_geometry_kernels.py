"""The compiled reduction (fleetd/geometry_kernels.py): the interpreted rule's very indices."""

from __future__ import annotations

import numpy as np
import pytest

from fleetd import geometry, geometry_kernels
from fleetd.geometry import Circle, Polygon
from fleetd.safety.obstacles import ObstacleMap


def _case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float, int]:
    cloud = rng.uniform(-7, 7, (int(rng.integers(0, 80)), 2))
    if len(cloud) and rng.random() < 0.4:  # a tie: the same point twice
        cloud = np.vstack([cloud, cloud[int(rng.integers(0, len(cloud)))][None]])
    queries = rng.uniform(-7, 7, (int(rng.integers(1, 8)), 2))
    if len(cloud) and rng.random() < 0.2:  # a query point on a point (distance 0)
        queries[0] = cloud[0]
    return cloud, queries, float(rng.uniform(0.2, 8.0)), int(rng.integers(1, 33))


def test_the_compiled_reduction_keeps_the_interpreted_indices(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Random clouds, ties and points on a query point: the same indices as both numpy paths."""
    rng = np.random.default_rng(24)
    cases = [_case(rng) for _ in range(1500)]
    small = [geometry.nearest_per_sector(*c).tolist() for c in cases]
    monkeypatch.setattr(geometry, "SMALL", -1)  # the array path
    for c, ref in zip(cases, small, strict=True):
        got = geometry.nearest_per_sector(*c, kernel=geometry_kernels.kept)
        assert got.dtype == np.int64
        assert got.tolist() == ref == geometry.nearest_per_sector(*c).tolist()


def test_nothing_in_range_and_empty_inputs_keep_nothing() -> None:
    """No points, no queries, every point out of range: nothing kept."""
    q = np.array([[0.0, 0.0]])
    kept = geometry_kernels.kept
    assert geometry.nearest_per_sector(np.zeros((0, 2)), q, 3.0, 8, kept).tolist() == []
    assert geometry.nearest_per_sector(q, np.zeros((0, 2)), 3.0, 8, kept).tolist() == []
    far = np.array([[10.0, 0.0], [0.0, -3.5]])
    assert geometry.nearest_per_sector(far, q, 3.0, 8, kept).tolist() == []
    assert kept(far, q, 3.0, 8).dtype == np.int64
    # a non-contiguous view is accepted as the interpreted function accepts it
    cloud = np.random.default_rng(1).uniform(-3, 3, (40, 4))[:, ::2]
    assert (geometry.nearest_per_sector(cloud, q, 3.0, 8, kept).tolist()
            == geometry.nearest_per_sector(cloud, q, 3.0, 8).tolist())


def test_the_obstacle_map_gives_the_same_points_compiled_or_not() -> None:
    """ObstacleMap with and without the compiled reduction: the same points, the same stats."""
    shapes = [Circle(center=(3.0, 1.0), radius=0.5),
              Polygon(vertices=((5.0, -3.0), (6.0, -3.0), (6.0, 3.0), (5.0, 3.0)))]
    rng = np.random.default_rng(7)
    offsets = np.array([0.3, 0.3, 0.4, 0.25])
    plain = ObstacleMap(shapes, offsets, 4.0, sectors=12, compiled=False)
    fast = ObstacleMap(shapes, offsets, 4.0, sectors=12, compiled=True)
    for _ in range(200):
        poses = np.column_stack([rng.uniform(-1, 7, (4, 2)), rng.uniform(-3, 3, 4)])
        sensed = rng.uniform(-2, 8, (int(rng.integers(0, 200)), 2))
        a, sa = plain.points(poses, sensed)
        b, sb = fast.points(poses, sensed)
        assert a.tobytes() == b.tobytes() and sa == sb
