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


def _shapes(rng: np.random.Generator, m: int) -> list[Circle | Polygon]:
    """Circles and star-shaped polygons in a random order; now and then one shape twice."""
    out: list[Circle | Polygon] = []
    for _ in range(m):
        c = rng.uniform(-6, 6, 2)
        if rng.random() < 0.5:
            out.append(Circle(center=(float(c[0]), float(c[1])),
                              radius=float(rng.uniform(0.05, 2.0))))
        else:
            k = int(rng.integers(3, 9))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(0.2, 2.0, k)
            out.append(Polygon(vertices=tuple(
                (float(c[0] + r * np.cos(a)), float(c[1] + r * np.sin(a)))
                for a, r in zip(ang, rad, strict=True))))
    if out and rng.random() < 0.2:
        out.append(out[int(rng.integers(0, len(out)))])  # the same spot twice: merged
    return out


def test_the_compiled_tick_points_are_the_interpreted_ones_to_the_bit() -> None:
    """geometry_kernels.cloud through ObstacleMap against the interpreted sensor model.

    Random fleets (1-8 robots, poses inside shapes too), 0-60 shapes (past geometry.SMALL
    pairs, where the interpreted model works on arrays), scans of 0-120 points, ranges, and
    0-24 sectors (0: no reduction): the same points in the same order, the same stats.
    """
    rng = np.random.default_rng(2024)
    for case in range(400):
        n = int(rng.integers(1, 9))
        shapes = _shapes(rng, int(rng.integers(0, 61 if case % 4 == 0 else 8)))
        offsets = rng.uniform(0.0, 0.6, n)
        rngs, sectors = float(rng.uniform(0.3, 9.0)), int(rng.integers(0, 25))
        plain = ObstacleMap(shapes, offsets, rngs, sectors=sectors, compiled=False)
        fast = ObstacleMap(shapes, offsets, rngs, sectors=sectors, compiled=True)
        assert fast._cloud is not None and plain._cloud is None
        poses = np.column_stack([rng.uniform(-7, 7, (n, 2)), rng.uniform(-4, 4, n)])
        if shapes and isinstance(shapes[0], Circle) and rng.random() < 0.3:
            poses[0, :2] = shapes[0].center  # a robot (near) on a shape's centre
        sensed = rng.uniform(-8, 8, (int(rng.integers(0, 121)), 2))
        a, sa = plain.points(poses, sensed)
        b, sb = fast.points(poses, sensed)
        assert a.shape == b.shape and a.tobytes() == b.tobytes(), case
        assert sa == sb, case


def test_the_compiled_tick_points_take_read_only_and_strided_inputs() -> None:
    """The snapshot's read-only scans and a strided pose view, as the interpreted path does."""
    shapes = [Circle(center=(2.0, 0.0), radius=0.5)]
    offsets = np.array([0.3, 0.3])
    plain = ObstacleMap(shapes, offsets, 4.0, sectors=8, compiled=False)
    fast = ObstacleMap(shapes, offsets, 4.0, sectors=8, compiled=True)
    sensed = np.array([[2.4, 0.1], [2.5, -0.2]])
    sensed.setflags(write=False)
    poses = np.array([[0.0, 0.5, 0.0, 9.0, 9.0, 9.0], [0.0, -0.5, 0.1, 9.0, 9.0, 9.0]])[:, :3]
    a, sa = plain.points(poses, sensed)
    b, sb = fast.points(poses, sensed)
    assert a.tobytes() == b.tobytes() and sa == sb and len(b) > 0


def test_a_site_map_keeps_the_interpreted_tick_points() -> None:
    """With a grid map the map's sensing runs between the shapes and the reduction: no kernel."""
    from pathlib import Path

    from fleetd import gridmap as G

    occ = np.zeros((40, 40), dtype=np.int8)
    occ[10:14, 20:24] = 100  # a post
    meta = G.MapMeta(Path("/m.yaml"), Path("/m.png"), 0.1, (0.0, 0.0, 0.0), False, 0.65, 0.2,
                     "trinary")
    grid = G.GridMap(meta, occ, "obstacle")
    shapes = [Circle(center=(1.0, 3.0), radius=0.3)]
    plain = ObstacleMap(shapes, np.array([0.3]), 4.0, sectors=8, grid=grid, compiled=False)
    fast = ObstacleMap(shapes, np.array([0.3]), 4.0, sectors=8, grid=grid, compiled=True)
    assert fast._cloud is None and fast._kernel is not None
    poses = np.array([[1.5, 1.5, 0.2]])
    a, sa = plain.points(poses, np.zeros((0, 2)))
    b, sb = fast.points(poses, np.zeros((0, 2)))
    assert len(a) > 1 and a.tobytes() == b.tobytes() and sa == sb


def test_poses_that_do_not_match_the_offsets_are_an_error_compiled_or_not() -> None:
    """One pose too few or too many: ValueError on both paths, never a read past the offsets."""
    shapes = [Circle(center=(2.0, 0.0), radius=0.5)]
    offsets = np.arange(6, dtype=float)[::2] * 0.1  # a strided view of three offsets
    for compiled in (False, True):
        om = ObstacleMap(shapes, offsets, 4.0, sectors=8, compiled=compiled)
        for n in (2, 4):
            with pytest.raises(ValueError):
                om.points(np.zeros((n, 3)), np.zeros((0, 2)))
        pts, _ = om.points(np.zeros((3, 3)), np.zeros((0, 2)))
        assert len(pts) == 1
