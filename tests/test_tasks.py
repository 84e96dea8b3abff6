"""Tasks: errors, Jacobians against finite differences through the exact kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd.control.tasks import (
    FleetState,
    FormationTask,
    IndividualObstacles,
    InequalityTask,
    NavigationTask,
    Task,
    TeamObstacles,
    WheelSpeedLimit,
)
from fleetd.control.tasks.formation import DENSE_MAX_ROBOTS, EIGH_MAX_ROBOTS
from fleetd.errors import ControlError
from fleetd.graph import all_pairs, minimally_rigid
from fleetd.kinematics import b_matrices, integrate_unicycle, jx, wrap_angle
from tests.fleets import (
    make_config,
    poses_on_shape,
    random_poses,
    random_shape,
    random_weights,
    rotation,
)

H = 1e-6
"""Finite-difference step [s]."""


def fd_rate(
    task: Task | InequalityTask,
    poses: np.ndarray,
    u: np.ndarray,
    offset: np.ndarray,
    obstacles: np.ndarray | None,
    angular: tuple[int, ...] = (),
) -> np.ndarray:
    """Central difference of the task error along the unicycle motion with inputs u."""

    def err(p: np.ndarray) -> np.ndarray:
        return np.asarray(task.compute_error(FleetState.from_poses(p, offset, obstacles)))

    plus = err(integrate_unicycle(poses, u, H))
    minus = err(integrate_unicycle(poses, u, -H))
    diff = plus - minus
    for k in angular:
        diff[k] = float(wrap_angle(diff[k]))
    return diff / (2 * H)


def predicted_rate(
    task: Task | InequalityTask,
    poses: np.ndarray,
    u: np.ndarray,
    offset: np.ndarray,
    obstacles: np.ndarray | None,
) -> np.ndarray:
    """J_task J_x u (eq. 1, 6)."""
    state = FleetState.from_poses(poses, offset, obstacles)
    return np.asarray(task.compute_jacobian(state)) @ (jx(poses, offset) @ u.ravel())


Case = tuple[np.random.Generator, np.ndarray, np.ndarray, np.ndarray]


def random_case(seed: int, n: int) -> Case:
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, n, spread=4.0)
    u = rng.normal(size=(n, 2))
    offset = rng.uniform(0.1, 0.5, n)
    return rng, poses, u, offset


CASES = [(seed, n) for n in range(3, 9) for seed in (0, 1)]


@pytest.mark.parametrize(("seed", "n"), CASES)
def test_formation_jacobian_matches_finite_differences(seed: int, n: int) -> None:
    """J_f J_x u is the rate of the inter-distance errors (eq. 8-10), all pairs and rigid."""
    rng, poses, u, offset = random_case(seed, n)
    shape = random_shape(rng, n)
    for edges in (all_pairs(n), minimally_rigid(shape)):
        task = FormationTask.from_shape(shape, edges, gain=1.3)
        np.testing.assert_allclose(
            predicted_rate(task, poses, u, offset, None),
            fd_rate(task, poses, u, offset, None),
            atol=1e-6,
        )


@pytest.mark.parametrize(("seed", "n"), CASES)
def test_navigation_jacobian_matches_finite_differences(seed: int, n: int) -> None:
    """J_n J_x u is the rate of the centroid and team heading errors (eq. 11-15)."""
    rng, _, u, offset = random_case(seed, n)
    shape = random_shape(rng, n)
    w = random_weights(rng, shape)
    task = NavigationTask.from_shape(shape, w, position_gain=0.5, heading_gain=0.7)
    task.set_target((1.0, -2.0, 0.4))
    cfg = make_config(shape, heading_weights=w)
    poses = poses_on_shape(cfg, (0.5, 0.5), rng.uniform(-3, 3), rng=rng, noise=0.2)
    np.testing.assert_allclose(
        predicted_rate(task, poses, u, offset, None),
        fd_rate(task, poses, u, offset, None, angular=(2,)),
        atol=1e-6,
    )


@pytest.mark.parametrize(("seed", "n"), CASES)
def test_individual_obstacle_jacobian_matches_finite_differences(seed: int, n: int) -> None:
    """Each (robot, point) row's Jacobian is the rate of that distance (eq. 17-19)."""
    rng, poses, u, offset = random_case(seed, n)
    obstacles = rng.uniform(-5, 5, (3, 2))
    task = IndividualObstacles(safety=0.4, gain=1.0, sensing_range=100.0)
    state = FleetState.from_poses(poses, offset, obstacles)
    assert len(task.compute_error(state)) == 3 * n
    np.testing.assert_allclose(
        predicted_rate(task, poses, u, offset, obstacles),
        fd_rate(task, poses, u, offset, obstacles),
        atol=1e-6,
    )


@pytest.mark.parametrize(("seed", "n"), CASES)
def test_team_obstacle_jacobian_matches_finite_differences(seed: int, n: int) -> None:
    """Each point's row is the rate of the centroid's distance to it (eq. 17-19)."""
    rng, poses, u, offset = random_case(seed, n)
    obstacles = rng.uniform(-8, 8, (4, 2))
    task = TeamObstacles(safety=2.5, gain=1.0, sensing_range=100.0)
    np.testing.assert_allclose(
        predicted_rate(task, poses, u, offset, obstacles),
        fd_rate(task, poses, u, offset, obstacles),
        atol=1e-6,
    )


def test_objective_and_inequality_carry_the_gains() -> None:
    """Objectives have b = -gain e (eq. 2); rows J v >= -gain h become -J v <= gain h."""
    rng, poses, _, offset = random_case(3, 4)
    shape = random_shape(rng, 4)
    f = FormationTask.from_shape(shape, all_pairs(4), gain=2.0)
    s = FleetState.from_poses(poses, offset, rng.uniform(-3, 3, (2, 2)))
    obj = f.compute_objective(s)
    np.testing.assert_allclose(obj.b, -2.0 * f.compute_error(s))
    np.testing.assert_allclose(obj.A, f.compute_jacobian(s))
    t = TeamObstacles(safety=1.0, gain=3.0, sensing_range=100.0)
    ineq = t.compute_inequality(s)
    np.testing.assert_allclose(ineq.C, -t.compute_jacobian(s))
    np.testing.assert_allclose(ineq.d, 3.0 * t.compute_error(s))


@pytest.mark.parametrize("n", [3, 5, 8, 12, 13, 30])
def test_formation_hints_are_the_null_space_and_min_norm_solution(n: int) -> None:
    """Formation hints: orthonormal N, J_f N = 0, and the pseudo-inverse solution (both paths)."""
    rng = np.random.default_rng(n)
    shape = random_shape(rng, n)
    cfg = make_config(shape)
    poses = poses_on_shape(cfg, (1.0, 2.0), 0.3, rng=rng, noise=0.1)
    task = FormationTask.from_shape(shape, all_pairs(n), gain=1.0)
    obj = task.compute_objective(FleetState.from_poses(poses, 0.3))
    assert obj.nullspace is not None and obj.solution is not None
    assert obj.nullspace.shape == (2 * n, 3)
    np.testing.assert_allclose(obj.nullspace.T @ obj.nullspace, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(obj.A @ obj.nullspace, 0.0, atol=1e-12)
    np.testing.assert_allclose(obj.solution, np.linalg.pinv(obj.A) @ obj.b, atol=1e-10)
    # every path is covered: eigh (<= 8), dense rigid motions (<= 16), O(m) rigid motions
    assert (n <= EIGH_MAX_ROBOTS) == (n in (3, 5, 8))
    assert (n <= DENSE_MAX_ROBOTS) == (n in (3, 5, 8, 12, 13))


@pytest.mark.parametrize("n", [4, 12])
def test_formation_hints_handle_collinear_points(n: int) -> None:
    """Collinear offset points (rank-deficient J_f): a larger numerical null space."""
    shape = random_shape(np.random.default_rng(0), n)
    task = FormationTask.from_shape(shape, all_pairs(n), gain=1.0)
    poses = np.column_stack([np.arange(n) * 1.3, np.zeros(n), np.zeros(n)])
    obj = task.compute_objective(FleetState.from_poses(poses, 0.3))
    assert obj.nullspace is not None and obj.solution is not None
    assert obj.nullspace.shape[1] == n + 1  # only motions along the line are constrained
    np.testing.assert_allclose(obj.A @ obj.nullspace, 0.0, atol=1e-9)
    np.testing.assert_allclose(obj.solution, np.linalg.pinv(obj.A) @ obj.b, atol=1e-8)


def test_team_heading_follows_the_shape_frame_for_any_weights() -> None:
    """A formation rotated by theta has team heading theta, whatever shape and weights."""
    rng = np.random.default_rng(11)
    for n in (3, 5, 8):
        shape = random_shape(rng, n)
        w = random_weights(rng, shape)
        cfg = make_config(shape, heading_weights=w)
        task = NavigationTask.from_shape(shape, w, 0.5, 0.5)
        for theta in (-3.0, -1.0, 0.0, 2.0, math.pi):
            poses = poses_on_shape(cfg, (3.0, -1.0), theta, rng=rng)
            got = task.team_heading(FleetState.from_poses(poses, 0.3))
            assert abs(float(wrap_angle(got - theta))) < 1e-9


def test_heading_error_is_wrapped() -> None:
    """A fleet at -179 deg sent to +179 deg has heading error +2 deg, not -358 deg."""
    shape = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    cfg = make_config(shape)
    task = NavigationTask.from_shape(shape, cfg.heading_weights(), 0.5, 0.5)
    task.set_target((0.0, 0.0, math.radians(179.0)))
    poses = poses_on_shape(cfg, (0.0, 0.0), math.radians(-179.0))
    e = task.compute_error(FleetState.from_poses(poses, 0.3))
    # heading - target = -179 - 179 = -358 deg, wrapped: +2 deg; the task then turns by -2 deg.
    assert math.degrees(e[2]) == pytest.approx(2.0, abs=1e-9)
    obj = task.compute_objective(FleetState.from_poses(poses, 0.3))
    assert obj.b[2] == pytest.approx(-0.5 * math.radians(2.0))


def test_an_intermediate_waypoint_keeps_the_speed_asked_for() -> None:
    """``rest`` > 0: the position part of b is min(through_speed, lambda_p (d + rest)) or more.

    Same direction as eq. 16's, the heading part unchanged; far from the waypoint (already
    faster) and with rest 0 (the final waypoint) b is eq. 16; a bad rest is refused.
    """
    shape = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    cfg = make_config(shape)
    task = NavigationTask.from_shape(shape, cfg.heading_weights(), 0.5, 0.5)
    task.through_speed = 1.0
    state = FleetState.from_poses(poses_on_shape(cfg, (0.0, 0.0), 0.1), 0.3)
    task.set_target((0.6, 0.8, 0.0))  # 1 m away: eq. 16 asks 0.5 m/s
    final = task.compute_objective(state).b
    assert math.hypot(final[0], final[1]) == pytest.approx(0.5)
    task.set_target((0.6, 0.8, 0.0), rest=3.0)  # 4 m left: lambda_p * 4 > 1 m/s
    b = task.compute_objective(state).b
    assert math.hypot(b[0], b[1]) == pytest.approx(1.0)
    np.testing.assert_allclose(b[:2], 2.0 * final[:2], atol=1e-12)  # same direction
    assert b[2] == pytest.approx(final[2])  # the heading part is eq. 16's
    task.set_target((0.6, 0.8, 0.0), rest=0.4)  # 1.4 m left: eq. 16 at that distance
    b = task.compute_objective(state).b
    assert math.hypot(b[0], b[1]) == pytest.approx(0.5 * 1.4)
    task.set_target((0.6, 0.8, 0.0), rest=0.0)
    np.testing.assert_allclose(task.compute_objective(state).b, final)
    task.set_target((6.0, 8.0, 0.0), rest=3.0)  # 10 m away: 5 m/s already
    far = task.compute_objective(state).b
    task.set_target((6.0, 8.0, 0.0))
    np.testing.assert_allclose(far, task.compute_objective(state).b)
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ControlError, match="rest"):
            task.set_target((0.6, 0.8, 0.0), rest=bad)


def test_navigation_needs_a_target() -> None:
    """compute_error without a target is a ControlError."""
    shape = np.array([[1.0, 0.0], [-1.0, 1.0], [-1.0, -1.0]])
    task = NavigationTask.from_shape(shape, np.array([1.0, 0.0, 0.0]), 0.5, 0.5)
    with pytest.raises(ControlError, match="no target"):
        task.compute_error(FleetState.from_poses(np.zeros((3, 3)), 0.3))
    with pytest.raises(ControlError, match="finite"):
        task.set_target((0.0, math.nan, 0.0))


def test_obstacle_rows_respect_the_sensing_range() -> None:
    """Rows exist only for points within range: per robot (individual) or of the centroid."""
    poses = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [2.0, 3.0, 0.0]])
    obstacles = np.array([[0.3, 1.0], [10.0, 10.0]])
    s = FleetState.from_poses(poses, 0.3, obstacles)
    ind = IndividualObstacles(safety=0.4, gain=1.0, sensing_range=2.0)
    robot, point = ind.pairs(s)
    assert robot.tolist() == [0] and point.tolist() == [0]
    np.testing.assert_allclose(ind.distances(s), [np.linalg.norm([0.0, 1.0])])
    team = TeamObstacles(safety=2.5, gain=1.0, sensing_range=3.0)
    assert len(team.compute_error(s)) == 1
    assert FleetState.from_poses(poses, 0.3).obstacles.shape == (0, 2)
    assert ind.compute_jacobian(FleetState.from_poses(poses, 0.3)).shape == (0, 6)


def test_obstacle_on_the_offset_point_pushes_the_robot_back() -> None:
    """A point exactly on an offset point gives a finite row along the robot's back."""
    poses = np.array([[0.0, 0.0, 0.5], [3.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    s = FleetState.from_poses(poses, 0.3, None)
    p0 = s.points[0].copy()
    s = FleetState.from_poses(poses, 0.3, p0[None, :])
    ind = IndividualObstacles(safety=0.4, gain=1.0, sensing_range=1.0)
    jac = ind.compute_jacobian(s)
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jac[0, :2], [-math.cos(0.5), -math.sin(0.5)])


def test_wheel_limits_are_eq22_as_a_box() -> None:
    """J_lim u <= omega_lim (eq. 22) holds exactly when the wheel speeds are in the box."""
    rng = np.random.default_rng(5)
    n = 4
    lim = WheelSpeedLimit(
        np.full(n, 0.165), np.full(n, 0.555), np.array([-6.0, -3.0, -6.0, 0.0]), np.full(n, 6.0)
    )
    lower, upper = lim.bounds()
    assert lower.tolist() == [-6, -6, -3, -3, -6, -6, 0, 0]
    jac, h = lim.compute_jacobian(), lim.compute_limits()
    for _ in range(200):
        u = rng.normal(scale=1.0, size=(n, 2))
        w = lim.to_wheels(u).ravel()
        in_box = bool(np.all(w >= lower) and np.all(w <= upper))
        assert in_box == bool(np.all(jac @ u.ravel() <= h))
        assert (lim.max_violation(w) == 0.0) == in_box
        np.testing.assert_allclose(lim.from_wheels(lim.to_wheels(u)), u, atol=1e-12)


def test_wheel_limits_reject_bad_numbers() -> None:
    """Limits that do not contain 0, or non-positive radii, are ControlErrors."""
    with pytest.raises(ControlError, match="wheel_speed_min <= 0"):
        WheelSpeedLimit(np.ones(2), np.ones(2), np.full(2, 1.0), np.full(2, 6.0))
    with pytest.raises(ControlError, match="> 0"):
        WheelSpeedLimit(np.zeros(2), np.ones(2), np.full(2, -1.0), np.full(2, 6.0))


def test_task_constructors_validate() -> None:
    """Gains must be positive, edges valid, weights summing to 1."""
    with pytest.raises(ControlError, match="gain"):
        FormationTask(all_pairs(3), np.ones(3), gain=0.0, n=3)
    with pytest.raises(ControlError, match="edges"):
        FormationTask(np.array([[0, 5]]), np.ones(1), gain=1.0, n=3)
    with pytest.raises(ControlError, match="sum to 1"):
        NavigationTask(np.array([0.5, 0.1, 0.1]), 0.5, 0.5)
    with pytest.raises(ControlError, match="sensing_range"):
        TeamObstacles(safety=1.0, gain=1.0, sensing_range=0.0)


def test_b_matrices_agree_with_the_state() -> None:
    """The state's offset points move with B(theta) (consistency of the two modules)."""
    rng = np.random.default_rng(8)
    poses = random_poses(rng, 3)
    s = FleetState.from_poses(poses, 0.3)
    np.testing.assert_allclose(
        s.points, poses[:, :2] + 0.3 * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
    )
    b = b_matrices(poses[:, 2], 0.3)
    np.testing.assert_allclose(b[:, :, 0], s.cs, atol=1e-15)
    r = rotation(0.3)
    np.testing.assert_allclose(r @ r.T, np.eye(2), atol=1e-15)
