"""The tick's obstacle points (fleetd/safety/obstacles.py): the shapes, the map's cells, reduced."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fleetd.config import load_config, parse_config
from fleetd.control import Controller
from fleetd.geometry import Circle, Obstacle, Polygon, clearance, nearest_per_sector, sense
from fleetd.gridmap import load as load_map
from fleetd.kinematics import integrate_unicycle, offset_points
from fleetd.safety.obstacles import ObstacleMap

ROOT = Path(__file__).resolve().parents[1]
SHAPES: list[Obstacle] = [
    Circle(center=(3.0, 1.0), radius=0.5),
    Polygon(vertices=((5.0, -3.0), (6.0, -3.0), (6.0, 3.0), (5.0, 3.0))),
]


def test_known_shapes_are_the_sensor_model_seen_from_offset_points_and_centroid() -> None:
    """Without reduction the map's points are exactly fleetd.geometry.sense of the queries."""
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.5], [2.0, 2.0, -1.0]])
    offsets = np.array([0.3, 0.3, 0.4])
    omap = ObstacleMap(SHAPES, offsets, 4.0, sectors=0)
    pts, stats = omap.points(poses, np.zeros((0, 2)))
    q = offset_points(poses, offsets)
    q = np.vstack([q, q.mean(axis=0)])
    np.testing.assert_array_equal(pts, sense(SHAPES, q, 4.0))
    assert stats.known == len(pts) and stats.sensed == 0 and stats.reduced == 0
    off = ObstacleMap(SHAPES, offsets, 4.0, sectors=0, known=False)
    assert len(off.points(poses, np.zeros((0, 2)))[0]) == 0


def test_nearest_per_sector_keeps_exactly_the_nearest_point_of_each_sector() -> None:
    """Brute force: for each query and sector, the kept set holds the nearest in-range point."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(600, 2))
    queries = rng.uniform(-2, 2, size=(3, 2))
    kept = set(nearest_per_sector(pts, queries, 3.0, 8).tolist())
    want: set[int] = set()
    for q in queries:
        d = np.linalg.norm(pts - q, axis=1)
        ang = np.arctan2(pts[:, 1] - q[1], pts[:, 0] - q[0])
        sec = np.minimum(((ang + math.pi) / (2 * math.pi) * 8).astype(int), 7)
        for s in range(8):
            idx = np.flatnonzero((sec == s) & (d <= 3.0))
            if len(idx):
                want.add(int(idx[np.argmin(d[idx])]))
    assert kept == want
    assert len(nearest_per_sector(np.zeros((0, 2)), queries, 3.0, 8)) == 0


def dense_scan(shapes: list[Obstacle], centre: np.ndarray, rng: float, step: float) -> np.ndarray:
    """Boundary samples of every shape every ``step`` [m] within ``rng`` of ``centre``."""
    out = []
    for o in shapes:
        if isinstance(o, Circle):
            k = max(8, int(2 * math.pi * o.radius / step))
            a = np.linspace(0, 2 * math.pi, k, endpoint=False)
            cx, cy = o.center
            out.append(np.c_[cx + o.radius * np.cos(a), cy + o.radius * np.sin(a)])
        else:
            v = np.asarray(o.vertices)
            for a, b in zip(v, np.roll(v, -1, axis=0), strict=True):
                k = max(2, int(np.linalg.norm(b - a) / step))
                t = np.linspace(0, 1, k, endpoint=False)[:, None]
                out.append(a + t * (b - a))
    pts = np.vstack(out)
    return pts[np.linalg.norm(pts - centre, axis=1) <= rng]


def test_dense_scans_are_reduced_to_a_bounded_number_of_rows() -> None:
    """4 robots x 1000 points -> at most sectors x (n + 1) points; the counts add up."""
    cfg = load_config(ROOT / "config" / "square4.yaml")
    poses = cfg.start_poses()
    rng = np.random.default_rng(0)
    sensed = np.vstack([p[:2] + rng.uniform(-3, 3, size=(1000, 2)) for p in poses])
    omap = ObstacleMap(cfg.obstacle_shapes(), np.full(4, 0.3), 4.0, sectors=16)
    pts, st = omap.points(poses, sensed)
    assert st.sensed == 4000 and st.kept == len(pts) <= 16 * 5
    assert st.reduced == st.sensed + st.known - st.kept


def closed_loop(reduce: bool, steps: int = 700) -> tuple[np.ndarray, float, float]:
    """The paper's experiment (square4) between two obstacles, sensing them every 5 cm a tick.

    Returns the centroid path, the least offset-point clearance and the least centroid clearance.
    """
    cfg = parse_config(
        {
            **load_config(ROOT / "config" / "square4.yaml").model_dump(),
            "prediction": "none",
            "obstacles": [  # both close enough to the straight path that the team rows bind
                {"circle": {"center": [7.0, -1.2], "radius": 0.4}},
                {"polygon": [[9.0, -7.5], [10.0, -7.5], [10.0, -5.9], [9.0, -5.9]]},
            ],
        }
    )
    shapes = cfg.obstacle_shapes()
    ctrl = Controller(cfg)
    offsets = np.full(4, cfg.robot.offset)
    omap = ObstacleMap([], offsets, cfg.safety.sensing_range, sectors=16 if reduce else 0)
    poses = cfg.start_poses().copy()
    path, clear_p, clear_c = [], math.inf, math.inf
    for _ in range(steps):
        pts = offset_points(poses, offsets)
        cen = pts.mean(axis=0)
        scan = dense_scan(shapes, cen, cfg.safety.sensing_range + 2.0, 0.05)
        obs, _ = omap.points(poses, scan)
        res = ctrl.step(poses, goal=(12.0, -4.0, math.pi / 2), obstacles=obs)
        poses = integrate_unicycle(poses, np.asarray(res.u), 1.0 / cfg.rate_hz)
        path.append(cen)
        clear_p = min(clear_p, min(clearance(shapes, p) for p in pts))
        clear_c = min(clear_c, clearance(shapes, cen))
    return np.array(path), clear_p, clear_c


def test_reduced_dense_scans_give_the_same_avoidance_as_the_full_scans() -> None:
    """The same closed loop with the full 5 cm scan and with the reduced one: same clearances."""
    full_path, full_p, full_c = closed_loop(reduce=False)
    red_path, red_p, red_c = closed_loop(reduce=True)
    assert full_c >= 2.5 - 0.02 and red_c >= 2.5 - 0.02  # safety.team held either way
    assert abs(full_p - red_p) < 0.02 and abs(full_c - red_c) < 0.02
    assert float(np.max(np.linalg.norm(full_path - red_path, axis=1))) < 0.05


# -- the site's map (issue 21) ----------------------------------------------------------------


def test_map_cells_are_the_grid_sensor_not_reduced_again(tmp_path: Path) -> None:
    """Alone, the map's points are GridMap.sense of the queries; known=False drops them."""
    from tests import maps

    grid = load_map(maps.rooms(3.0).save(tmp_path))
    poses = np.array([[10.0, 4.0, 0.0], [10.0, 5.0, 0.3], [9.0, 4.5, -0.2]])
    offsets = np.array([0.3, 0.3, 0.4])
    omap = ObstacleMap([], offsets, 2.5, sectors=16, grid=grid)
    pts, stats = omap.points(poses, np.zeros((0, 2)))
    q = offset_points(poses, offsets)
    q = np.vstack([q, q.mean(axis=0)])
    np.testing.assert_array_equal(pts, grid.sense(q, 2.5, 16))
    assert len(pts) >= 2 and stats.known == len(pts) and stats.reduced == 0  # the two jambs
    off = ObstacleMap([], offsets, 2.5, sectors=16, known=False, grid=grid)
    assert len(off.points(poses, np.zeros((0, 2)))[0]) == 0


def test_map_cells_shapes_and_driver_points_are_reduced_together(tmp_path: Path) -> None:
    """With shapes and driver points, the union is reduced to the nearest per sector."""
    from tests import maps

    grid = load_map(maps.rooms(3.0).save(tmp_path))
    poses = np.array([[10.0, 4.0, 0.0], [10.0, 5.0, 0.3], [9.0, 4.5, -0.2]])
    offsets = np.full(3, 0.3)
    circle = [Circle(center=(8.0, 6.0), radius=0.3)]
    sensed = np.random.default_rng(2).uniform([8.0, 2.0], [12.0, 7.0], size=(300, 2))
    omap = ObstacleMap(circle, offsets, 2.5, sectors=8, grid=grid)
    pts, stats = omap.points(poses, sensed)
    q = offset_points(poses, offsets)
    q = np.vstack([q, q.mean(axis=0)])
    cloud = np.vstack([sense(circle, q, 2.5), grid.sense(q, 2.5, 8), sensed])
    np.testing.assert_array_equal(pts, cloud[nearest_per_sector(cloud, q, 2.5, 8)])
    assert stats.sensed == 300 and stats.reduced == len(cloud) - len(pts)


def test_the_map_binds_where_nothing_is_sensed(tmp_path: Path) -> None:
    """With nothing sensed, the map's cells alone keep the fleet at safety.team from a wall.

    Planner none, a goal behind the wall: the centroid's exact distance to the wall never goes
    below safety.team, and the fleet comes to rest there.
    """
    from tests import maps

    path = maps.rooms(0.0).save(tmp_path)  # no door
    data = maps.fleet(path, (8.0, 6.5, 0.0), planner="none", prediction="none")
    cfg = parse_config(data)
    ctrl = Controller(cfg)
    offsets = np.full(4, cfg.robot.offset)
    omap = ObstacleMap([], offsets, cfg.safety.sensing_range, 16, grid=cfg.grid_map())
    judge = maps.Judge(path)
    poses = cfg.start_poses().copy()
    least = math.inf
    for _ in range(500):
        obs, _ = omap.points(poses, np.zeros((0, 2)))
        res = ctrl.step(poses, goal=(16.0, 6.5, 0.0), obstacles=obs)
        poses = integrate_unicycle(poses, np.asarray(res.u), 1.0 / cfg.rate_hz)
        cen = offset_points(poses, offsets).mean(axis=0)
        least = min(least, float(judge.distance(cen[None])[0]))
    assert least >= cfg.safety.team - 1e-6, least
    assert 11.9 - cen[0] <= cfg.safety.team + 0.1  # it went up to the wall
