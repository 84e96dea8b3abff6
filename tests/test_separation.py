"""RobotSeparation and KeepOut: margins, Jacobians against finite differences, closed loops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.control import Controller
from fleetd.control.tasks.base import FleetState
from fleetd.control.tasks.individual import POINT, MotionTargets
from fleetd.control.tasks.separation import (
    CENTRE_SHARE,
    ConvexPolygon,
    KeepOut,
    RobotSeparation,
    body_points,
    signed_distance,
)
from fleetd.errors import ControlError
from fleetd.kinematics import integrate_unicycle, offset_points
from tests.test_sim import SIM1
from tests.test_tasks import fd_rate, predicted_rate, random_case

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])


@pytest.mark.parametrize("seed", range(6))
def test_separation_jacobian_matches_finite_differences(seed):
    """The rows' rate J J_x u equals the finite difference of the margins along the motion."""
    _, poses, u, offset = random_case(seed, int(3 + seed % 4))
    n = len(poses)
    task = RobotSeparation(1.0, 50.0)
    task.set_separation(np.full((n, n), 0.8))
    got = predicted_rate(task, poses, u, offset, None)
    want = fd_rate(task, poses, u, offset, None)
    assert got.shape == want.shape and len(got) == 4 * n * (n - 1) // 2
    assert np.allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("seed", range(6))
def test_keepout_jacobian_matches_finite_differences(seed):
    """The same for the offset points' signed distance to a convex polygon."""
    rng, poses, u, offset = random_case(seed + 50, 4)
    task = KeepOut(0.4, 1.0, 100.0)
    task.set_polygons([SQUARE + rng.uniform(-1, 1, 2)])
    task.set_active(np.array([True, True, False, True]))
    got = predicted_rate(task, poses, u, offset, None)
    want = fd_rate(task, poses, u, offset, None)
    assert len(got) == 3
    assert np.allclose(got, want, atol=1e-5)


def test_separation_margins_and_shares():
    """Offset points keep the whole separation, a centre its share; far pairs give no row."""
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi], [20.0, 0.0, 0.0]])
    offset = np.full(3, 0.3)
    task = RobotSeparation(1.0, 4.0)
    task.set_separation(np.full((3, 3), 0.8))
    state = FleetState.from_poses(poses, offset)
    ri, rj = task.pairs(state)
    assert set(zip(ri.tolist(), rj.tolist(), strict=True)) == {(0, 1)}  # robot 2 is far
    q = body_points(state)
    d = task.distances(state)
    want = sorted(float(np.hypot(*(q[0, a] - q[1, b]))) for a in (0, 1) for b in (0, 1))
    assert np.allclose(sorted(d.tolist()), want)
    limits = d - task.compute_error(state)
    pp = float(np.hypot(*(q[0, 1] - q[1, 1])))  # the offset points face each other: 0.4 m
    assert math.isclose(float(limits[np.argmin(np.abs(d - pp))]), 0.8)
    assert np.isclose(sorted(limits.tolist())[0], CENTRE_SHARE * 0.8)


def test_separation_per_body_point_and_validation():
    """An (n, n, 2, 2) array sets each point pair; asymmetric or negative ones are refused."""
    task = RobotSeparation(1.0, 4.0)
    s = np.zeros((2, 2, 2, 2))
    s[0, 1, 1, 1] = s[1, 0, 1, 1] = 0.5
    task.set_separation(s)
    state = FleetState.from_poses(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 0.3)
    assert len(task.distances(state)) == 1  # only the offset points' row
    bad = s.copy()
    bad[0, 1, 0, 1] = 0.3  # no [1, 0, 1, 0] twin
    for wrong in (bad, -np.ones((2, 2)), np.ones((2, 3)), np.full((2, 2), np.nan)):
        with pytest.raises(ControlError, match="robot separation"):
            task.set_separation(wrong)


def test_signed_distance_inside_outside_and_normals():
    """Positive outside, negative inside, normals pointing away; either vertex order."""
    pts = np.array([[1.0, 0.5], [3.0, 0.5], [1.0, -1.0], [1.0, 0.0]])
    for poly in (SQUARE, SQUARE[::-1]):
        d, n = signed_distance(ConvexPolygon(poly), pts)
        assert np.allclose(d, [-0.5, 1.0, 1.0, 0.0])
        assert np.allclose(n[0], [0.0, -1.0]) or np.allclose(n[0], [0.0, 1.0])
        assert np.allclose(n[1], [1.0, 0.0]) and np.allclose(n[2], [0.0, -1.0])
    with pytest.raises(ControlError, match="convex"):
        ConvexPolygon(np.array([[0, 0], [2, 0], [1, 0.2], [2, 1], [0, 1]], float))


def test_keepout_rows_only_for_active_robots():
    """Robots not asked to keep out give no row; none without polygons."""
    task = KeepOut(0.4, 1.0, 10.0)
    poses = np.array([[5.0, 0.5, 0.0], [-3.0, 0.5, 0.0]])
    state = FleetState.from_poses(poses, 0.3)
    assert len(task.compute_error(state)) == 0
    task.set_polygons([SQUARE])
    task.set_active(np.array([False, True]))
    state = FleetState.from_poses(poses, 0.3)
    assert task.robots(state).tolist() == [1]
    assert np.allclose(task.distances(state), [2.7])


def _head_on(ctrl: Controller, poses: np.ndarray, goals: np.ndarray, sep: float) -> float:
    """Drive two robots at each other's place; the least centre distance on the way."""
    n = len(poses)
    ctrl.separation.set_separation(np.full((n, n), sep))
    t = MotionTargets(np.full(n, POINT), np.column_stack([goals, np.zeros(n)]), np.zeros(n),
                      np.full(n, 0.5), np.zeros(n, dtype=bool))
    least = math.inf
    for _ in range(600):
        res = ctrl.step_individual(poses, t, None)
        poses = integrate_unicycle(poses, np.asarray(res.u), 0.02)
        d = np.hypot(*(poses[0, :2] - poses[1, :2]))
        least = min(least, float(d))
    return least


def test_two_robots_sent_through_each_other_keep_apart():
    """Sent head on at each other's place, two robots keep CENTRE_SHARE * 0.8 or more apart.

    (The rows alone hold them nose to nose; the legs' keep-right passes them, test_legs.py.)
    """
    ctrl = Controller(load_config(SIM1))
    poses = np.array([[0.0, 0.0, 0.0], [3.0, 0.05, math.pi], [0, 9, 0], [0, -9, 0]])
    goals = offset_points(poses[[1, 0, 2, 3]], ctrl.offset)
    least = _head_on(ctrl, poses, goals, 0.8)
    assert least >= CENTRE_SHARE * 0.8 - 0.01
