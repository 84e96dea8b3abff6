"""A job's plan on the site's map (``map:``): routes and path lengths around the map's walls.

The map: two rooms one above the other (16 x 12 m, walled), the wall between them at
y = 5 m with a door at x in [12, 14] m; the robots are parked in a row in the lower room, the
pickup and the drop are in the upper one, so every straight line from a parking spot to a slot
crosses the wall. Clearances are judged by :class:`tests.maps.Judge` (the image read with
Pillow alone, exact distances to the blocked squares).
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import load_config, parse_config
from fleetd.control.gridplan import GridPlanner
from fleetd.control.jobplan import Job, JobPlan, plan_job
from fleetd.errors import JobError, PlanningError
from fleetd.geometry import Circle, Polygon
from fleetd.gridmap import load
from fleetd.sim import simulate_job
from tests import maps
from tests.conftest import ROOT

WALL_Y = (4.9, 5.1)
"""The wall between the rooms [m]."""
DOOR_X = (12.0, 14.0)
"""The door in it [m]."""
ROW_X = (3.0, 4.5, 6.0, 7.5)
PICK = (5.0, 8.5, 0.0)
DROP = (11.0, 8.5, 0.0)


def site(tmp: Path, door: bool = True) -> Path:
    """The two rooms, with or without the door; the map's YAML."""
    c = maps.Canvas(16.0, 12.0).border()
    c.box(0.0, WALL_Y[0], 16.0, WALL_Y[1])
    if door:
        r0, r1 = (round(v / c.res) for v in WALL_Y)
        c0, c1 = (round(v / c.res) for v in DOOR_X)
        c.blocked[r0:r1, c0:c1] = False
    return c.save(tmp, "door" if door else "nodoor")


def row(xs: tuple[float, ...] = ROW_X) -> np.ndarray:
    """Robots parked in a row in the lower room at y = 2 m, facing the wall."""
    return np.array([[x, 2.0, math.pi / 2] for x in xs])


def fleet(path: Path, starts: np.ndarray, **over: Any) -> Any:
    """``tests.maps.fleet`` (offset 0.2 m, safety.individual 0.3 m) parked at ``starts``."""
    data = maps.fleet(path, (PICK[0], PICK[1], 0.0), **over)
    data["robots"] = [{"id": f"r{i + 1}", "start": {"x": float(p[0]), "y": float(p[1]),
                                                    "theta_deg": math.degrees(float(p[2]))}}
                      for i, p in enumerate(starts)]
    if len(starts) != 4:
        data["formation"] = {"shape": [[0.5, 0.5], [0.5, -0.5], [-0.5, 0.0]]}
    return parse_config(data, "test")


def densify(poly: np.ndarray, step: float = 0.01) -> np.ndarray:
    out = [poly[:1]]
    for a, b in itertools.pairwise(poly):
        n = max(2, math.ceil(float(np.hypot(*(b - a))) / step) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[1:, None] * (b - a))
    return np.vstack(out)


def routes(plan: JobPlan) -> list[np.ndarray]:
    """Every leg's route as a polyline: its way out's end, then the route's waypoints [m]."""
    out = []
    for phase in (plan.assemble, plan.ret):
        for leg in phase.legs:
            assert leg.exit_point is not None
            out.append(np.vstack([leg.exit_point[None, :], leg.route]))
    return out


def door_bound(a: np.ndarray, b: np.ndarray, grow: float) -> float:
    """A lower bound of the length of a path from ``a`` (below the wall) to ``b`` (above) [m].

    A path that keeps ``grow`` [m] from the wall crosses it in the door narrowed by ``grow``
    on each side.
    """
    xs = np.linspace(DOOR_X[0] + grow, DOOR_X[1] - grow, 401)
    lo = np.column_stack([xs, np.full_like(xs, WALL_Y[0])])
    hi = np.column_stack([xs, np.full_like(xs, WALL_Y[1])])
    return float((np.hypot(*(lo - a).T) + (WALL_Y[1] - WALL_Y[0]) + np.hypot(*(b - hi).T)).min())


def test_every_route_goes_through_the_door_and_keeps_its_clearance(tmp_path):
    """ASSEMBLE and RETURN routes on the map: through the door, clear of the walls.

    By safety.individual + jobs.route_margin at every sampled point (exact distances).
    """
    path = site(tmp_path)
    starts = row()
    cfg = fleet(path, starts)
    plan = plan_job(cfg, Job(PICK, DROP), starts)
    judge = maps.Judge(path)
    grow = cfg.safety.individual + cfg.jobs.route_margin
    polys = routes(plan)
    assert len(polys) == 8
    for poly in polys:
        pts = densify(poly)
        assert judge.distance(pts).min() >= grow - 1e-9
        # each route crosses the wall's line once, in the door
        side = pts[:, 1] > 5.0
        cross = np.flatnonzero(side[1:] != side[:-1])
        assert len(cross) >= 1
        for k in cross:
            assert DOOR_X[0] + grow - 0.01 <= pts[k, 0] <= DOOR_X[1] - grow + 0.01
    # the straight lines the visibility planner would draw without the map cross the wall
    for i, leg in enumerate(plan.assemble.legs):
        straight = densify(np.vstack([leg.exit_point, leg.route[-1]]))
        assert judge.distance(straight).min() == 0.0, i


def test_the_assignment_minimises_the_map_path_lengths(tmp_path):
    """The cost matrix is the map's path lengths; the assignment the optimum over it.

    Each length goes through the door: at least the shortest line through it narrowed by the
    clearance, at most 6 % more (the grid); the travel is the brute-force optimum.
    """
    path = site(tmp_path)
    starts = row()
    cfg = fleet(path, starts)
    plan = plan_job(cfg, Job(PICK, DROP), starts)
    pts = starts[:, :2] + cfg.robot.offset * np.column_stack(
        [np.cos(starts[:, 2]), np.sin(starts[:, 2])])
    grow = cfg.safety.individual + cfg.jobs.route_margin
    n = len(starts)
    for i, j in itertools.product(range(n), range(n)):
        lb = door_bound(pts[i], plan.pickup_slots[j], grow)
        assert lb - 1e-6 <= plan.costs[i, j] <= 1.06 * lb  # the grid: 16 moves, cells
        assert plan.costs[i, j] > float(np.hypot(*(plan.pickup_slots[j] - pts[i]))) + 5.0
    best = min(sum(plan.costs[i, p[i]] for i in range(n))
               for p in itertools.permutations(range(n)))
    assert math.isclose(plan.travel, best, rel_tol=1e-9)
    assert math.isclose(plan.travel, sum(plan.costs[i, plan.assignment.slot_of[i]]
                                         for i in range(n)), rel_tol=1e-9)
    assert plan.travel > plan.straight + 4 * 5.0


def test_a_pickup_behind_a_wall_without_a_door_is_refused(tmp_path):
    """No door: no robot reaches a slot on the map; refused naming the robot and the map."""
    path = site(tmp_path, door=False)
    starts = row()
    with pytest.raises(JobError, match=r"robot r1 has no path to any slot on the map "
                                       r".*nodoor\.yaml that keeps its offset point 0\.5 m"):
        plan_job(fleet(path, starts), Job(PICK, DROP), starts)


@pytest.mark.parametrize(
    "pick, reason",
    [
        # the square turned 45 deg: slot 2 0.707 m below the centroid, in the wall
        ((5.0, 5.65, math.pi / 4), r"slot 2 at the pickup \(5, 4\.94\d*\) lies in a blocked "
                                   r"cell of the map .*door\.yaml"),
        # slot 1 (0.5, -0.5) from the centroid: 0.15 m above the wall (0.14 m from below)
        ((5.5, 5.75, 0.0), r"slot 1 at the pickup \(6, 5\.25\) is 0\.1[45]\d m from a "
                           r"blocked cell of the map .*door\.yaml, closer than "
                           r"safety\.individual = 0\.3 m"),
        ((5.0, 5.0, 0.0), r"the pickup \(5, 5\) lies in a blocked cell of the map"),
    ],
)
def test_a_slot_in_or_near_a_wall_is_refused(tmp_path, pick, reason):
    """A slot in a blocked cell or within safety.individual of one: refused naming the slot.

    safety.team 0.5 m lets the pickup itself come that near the wall.
    """
    path = site(tmp_path)
    starts = row()
    cfg = fleet(path, starts, safety={"individual": 0.3, "team": 0.5, "sensing_range": 2.5})
    with pytest.raises(JobError, match=reason):
        plan_job(cfg, Job(pick, DROP), starts)


def test_a_robot_parked_in_a_wall_is_refused(tmp_path):
    """A robot whose centre stands in a blocked cell (a bad pose): refused naming it."""
    path = site(tmp_path)
    starts = row()
    starts[2] = [6.0, 5.0, math.pi / 2]  # the centre in the wall, the offset point just above
    with pytest.raises(JobError, match=r"robot r3's centre at its parking spot \(6, 5\) lies in "
                                       r"a blocked cell of the map"):
        plan_job(fleet(path, starts), Job(PICK, DROP), starts)


def test_a_simulated_job_on_the_map_goes_through_the_door(tmp_path):
    """``simulate_job`` on the map (its walls sensed) goes through the door to DONE.

    No robot centre or offset point ever closer than safety.individual / 2 to a blocked
    square (exact, from the image).
    """
    path = site(tmp_path)
    starts = row(ROW_X[:3])
    cfg = fleet(path, starts, jobs={"speed": 1.0, "approach": 0.5}, gains={"individual": 2.0},
                rate_hz=20)
    res = simulate_job(cfg, Job(PICK, (9.0, 8.5, 0.0)), duration=150.0)
    assert res.reason == "done", res.detail
    judge = maps.Judge(path)
    centres = res.poses[:, :, :2].reshape(-1, 2)
    th = res.poses[:, :, 2].reshape(-1)
    points = centres + cfg.robot.offset * np.column_stack([np.cos(th), np.sin(th)])
    assert judge.distance(centres).min() > cfg.safety.individual / 2
    assert judge.distance(points).min() > cfg.safety.individual / 2
    # they did go through the door: some robot's centre was in it on the way
    in_door = ((centres[:, 0] > DOOR_X[0]) & (centres[:, 0] < DOOR_X[1])
               & (np.abs(centres[:, 1] - 5.0) < 0.1))
    assert in_door.any()
    assert res.park_error < 0.25


def test_a_job_on_nav2s_warehouse_map_keeps_off_its_walls():
    """``config/warehouse.yaml`` (nav2's warehouse map): every route keeps off the racks.

    Robots parked in the cross aisle at the racks' foot, the pickup in one aisle and the drop
    in the next: every route keeps safety.individual + jobs.route_margin from the map's blocked
    cells (the map's own distance, a lower bound) where the straight lines cut the racks.
    """
    cfg = load_config(ROOT / "config" / "warehouse.yaml")
    grid = cfg.grid_map()
    assert grid is not None
    starts = np.array([[x, -23.2, 0.0] for x in (-12.0, -10.8, -9.6, -8.4)])
    job = Job((-5.5, -18.0, math.pi / 2), (2.04, -18.0, -math.pi / 2))
    t0 = time.perf_counter()
    plan = plan_job(cfg, job, starts)
    assert time.perf_counter() - t0 < 5.0
    grow = cfg.safety.individual + cfg.jobs.route_margin
    cut = 0
    for poly in routes(plan):
        assert float(grid.clearance(densify(poly)).min()) >= grow - 0.01
        cut += bool(grid.blocked_at(densify(poly[[0, -1]])).any())
    assert cut >= 4  # the map binds: half the straight lines at least would hit a rack
    pts = starts[:, :2] + cfg.robot.offset * np.array([1.0, 0.0])  # heading 0
    gap = plan.pickup_slots[None, :, :] - pts[:, None, :]
    assert np.all(plan.costs >= np.hypot(gap[..., 0], gap[..., 1]) - 1e-9)


def test_without_a_map_routes_stay_the_visibility_planners(tmp_path):
    """The same walls as configured polygons, no map: the visibility planner's costs.

    Exact (no grid): within 3 % of the door bound (the corners' circles are polygons).
    """
    starts = row()
    walls = [{"polygon": [[-50.0, 4.9], [12.0, 4.9], [12.0, 5.1], [-50.0, 5.1]]},
             {"polygon": [[14.0, 4.9], [50.0, 4.9], [50.0, 5.1], [14.0, 5.1]]}]
    data = maps.fleet(site(tmp_path), (PICK[0], PICK[1], 0.0))
    data.pop("map")
    data["obstacles"] = walls
    data["robots"] = [{"id": f"r{i + 1}", "start": {"x": float(p[0]), "y": float(p[1]),
                                                    "theta_deg": 90.0}}
                      for i, p in enumerate(starts)]
    cfg = parse_config(data, "test")
    plan = plan_job(cfg, Job(PICK, DROP), starts)
    pts = starts[:, :2] + cfg.robot.offset * np.array([0.0, 1.0])
    grow = cfg.safety.individual + cfg.jobs.route_margin
    for i, j in itertools.product(range(4), range(4)):
        lb = door_bound(pts[i], plan.pickup_slots[j], grow)
        assert lb - 1e-6 <= plan.costs[i, j] <= 1.03 * lb


def test_with_shapes_is_the_planner_built_with_them_and_leaves_its_base(tmp_path):
    """``GridPlanner.with_shapes``: the grid of a planner built with the shapes from the start.

    The base planner is unchanged; a disc in the door closes it.
    """
    grid = load(site(tmp_path))
    post = Circle(center=(13.0, 5.0), radius=0.3)
    box = Polygon(vertices=((2.0, 7.0), (3.0, 7.0), (3.0, 8.0), (2.0, 8.0)))
    base = GridPlanner(grid, [], 0.0, 0.0, 0.5, np.zeros((1, 2)))
    before = base.static.copy()
    more = base.with_shapes([post, box])
    fresh = GridPlanner(grid, [post, box], 0.0, 0.0, 0.5, np.zeros((1, 2)))
    assert np.array_equal(more.static, fresh.static)
    assert np.array_equal(more.free, fresh.free)
    assert np.array_equal(base.static, before)
    assert not np.array_equal(more.static, before)
    a, b = np.array([5.0, 2.0]), np.array([5.0, 8.5])
    assert len(base.path(a.tolist(), b.tolist())) >= 3  # round by the door
    with pytest.raises(PlanningError, match="no path"):
        more.path(a.tolist(), b.tolist())
    assert base.with_shapes([]) is base
