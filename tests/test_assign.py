"""Robots to slots: the slots at a pose, and the optimal assignment against brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from fleetd.config import parse_config
from fleetd.control.assign import Assignment, assign, path_lengths, slots, straight_lengths
from fleetd.control.planner import TeamPlanner
from fleetd.errors import JobError
from fleetd.geometry import Circle, Polygon
from fleetd.team import FleetGeometry
from tests.fleets import config_dict, random_shape


def brute_force(cost: np.ndarray) -> float:
    """The least total of ``cost`` over every permutation (inf when none is finite)."""
    n = len(cost)
    return min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))


def test_slots_put_the_centroid_and_the_team_heading_at_the_pose():
    """The slots' centroid is the pose's x, y and their team heading its theta."""
    rng = np.random.default_rng(3)
    for n in (3, 4, 6):
        shape = random_shape(rng, n)
        cfg = parse_config(config_dict(shape), "t")
        geo = FleetGeometry(cfg)
        pose = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)), float(rng.uniform(-3, 3)))
        pts = slots(shape, pose)
        assert np.allclose(pts.mean(axis=0), pose[:2])
        assert math.isclose(geo.heading(pts), pose[2], abs_tol=1e-9)
        assert np.allclose(pts, geo.goal_points(pose))


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6, 7])
def test_assignment_is_the_brute_force_optimum(n):
    """On random cost matrices the assignment's total equals the least of all permutations."""
    rng = np.random.default_rng(100 + n)
    for _ in range(20):
        cost = rng.uniform(0.0, 10.0, (n, n))
        a = assign(cost)
        assert sorted(a.slot_of) == list(range(n))
        assert math.isclose(a.cost, brute_force(cost), rel_tol=1e-12)
        assert math.isclose(a.total(cost), a.cost, rel_tol=1e-12)
        assert [a.slot_of[r] for r in a.robot_of] == list(range(n))


@pytest.mark.parametrize("n", [3, 5])
def test_assignment_with_unreachable_slots_is_the_finite_optimum(n):
    """Inf entries (no path) are avoided: the total is the least finite one of brute force."""
    rng = np.random.default_rng(7 * n)
    for _ in range(20):
        cost = rng.uniform(1.0, 10.0, (n, n))
        cost[rng.uniform(size=(n, n)) < 0.3] = math.inf
        cost[np.arange(n), rng.permutation(n)] = rng.uniform(1.0, 10.0, n)  # one way stays
        a = assign(cost)
        assert math.isfinite(a.cost)
        assert math.isclose(a.cost, brute_force(cost), rel_tol=1e-12)


def test_euclidean_optimum_beats_every_other_order_for_robots_in_a_row():
    """Robots in a row below a square: straight-line travel is the brute-force least."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        starts = np.column_stack([np.arange(4) * 1.3 + rng.uniform(-3, 3), np.full(4, -6.0)])
        pts = slots(np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float),
                    (float(rng.uniform(-2, 2)), 0.0, float(rng.uniform(-3, 3))))
        cost = straight_lengths(starts, pts)
        assert math.isclose(assign(cost).cost, brute_force(cost), rel_tol=1e-12)


def test_a_robot_without_any_path_is_named():
    """A row of inf names that robot; a column of inf names the slot."""
    cost = np.array([[1.0, 2.0], [math.inf, math.inf]])
    with pytest.raises(JobError, match="r2 has no path to any slot"):
        assign(cost, ["r1", "r2"])
    with pytest.raises(JobError, match="no robot has a path to slot 1"):
        assign(np.array([[1.0, math.inf], [2.0, math.inf]]))


def test_too_few_reachable_slots_are_refused():
    """Two robots that reach only the same slot: no assignment."""
    cost = np.array([[1.0, math.inf, math.inf], [2.0, math.inf, math.inf], [1.0, 1.0, 1.0]])
    with pytest.raises(JobError, match="no assignment"):
        assign(cost)


def test_bad_cost_matrices_are_refused():
    """Not square, NaN or negative: a JobError saying what."""
    with pytest.raises(JobError, match="square"):
        assign(np.ones((2, 3)))
    with pytest.raises(JobError, match="lengths"):
        assign(np.array([[1.0, math.nan], [1.0, 1.0]]))
    with pytest.raises(JobError, match="lengths"):
        assign(np.array([[1.0, -1.0], [1.0, 1.0]]))


def test_path_lengths_go_around_obstacles_and_are_inf_without_a_path():
    """A wall between start and slot lengthens the path; a start walled in has none."""
    wall = Polygon(vertices=((-0.2, -3.0), (0.2, -3.0), (0.2, 3.0), (-0.2, 3.0)))
    box = [Polygon(vertices=((x0, y0), (x0 + w, y0), (x0 + w, y0 + h), (x0, y0 + h)))
           for x0, y0, w, h in ((8, 8, 4, 0.4), (8, 11.6, 4, 0.4), (8, 8, 0.4, 4),
                                (11.6, 8, 0.4, 4))]
    planner = TeamPlanner([wall, *box], 0.4, 0.2)
    starts = np.array([[-2.0, 0.0], [10.0, 10.0]])
    targets = np.array([[2.0, 0.0], [2.0, 1.0]])
    lengths, reasons = path_lengths(planner.path, starts, targets)
    straight = straight_lengths(starts, targets)
    assert np.all(lengths[0] > straight[0] + 1.0)
    assert np.all(np.isinf(lengths[1]))
    assert reasons[0] == "" and "no path" in reasons[1]


def test_path_lengths_equal_straight_lines_in_the_open():
    """Without obstacles the planner's lengths are the straight lines."""
    planner = TeamPlanner([Circle(center=(50.0, 50.0), radius=0.5)], 0.4, 0.2)
    rng = np.random.default_rng(5)
    a, b = rng.uniform(-5, 5, (4, 2)), rng.uniform(-5, 5, (4, 2))
    lengths, _ = path_lengths(planner.path, a, b)
    assert np.allclose(lengths, straight_lengths(a, b))


def test_assignment_robot_of_inverts_slot_of():
    """``robot_of`` is the inverse permutation of ``slot_of``."""
    a = Assignment((2, 0, 3, 1), 0.0)
    assert a.robot_of == (1, 3, 0, 2)
