"""The team-frame formation task (``formation.task: frame``): any shape, lines included."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fleetd.config import parse_config
from fleetd.control import Controller
from fleetd.control.tasks import FleetState, FrameFormationTask, NavigationTask
from fleetd.errors import ConfigError, ControlError
from fleetd.kinematics import integrate_unicycle
from fleetd.runtime.daemon import Measure
from fleetd.sim import FleetGeometry, simulate
from tests.fleets import (
    config_dict,
    make_config,
    poses_on_shape,
    random_poses,
    random_shape,
    random_weights,
    rotation,
)
from tests.test_hqp import TOL, far_obstacles, level1_alone, level2_given, paper_problem
from tests.test_tasks import CASES, fd_rate, predicted_rate, random_case

EXPERIMENT = ((12.0, -4.0, math.radians(90.0)), (2.5, -2.0, 0.0))
"""config/square4.yaml's goals: ``--goal 12 -4 90 --then 2.5 -2 0`` [m, m, rad]."""


def line(n: int, spacing: float) -> np.ndarray:
    """``n`` points on the x axis, ``spacing`` [m] apart, centred on 0."""
    x = (np.arange(n) - (n - 1) / 2.0) * spacing
    return np.column_stack([x, np.zeros(n)])


def shapes(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A random shape and a random line (rotated), each with random heading weights."""
    out = []
    for shape in (random_shape(rng, n), line(n, rng.uniform(0.8, 2.0)) @ rotation(1.1).T):
        out.append((shape, random_weights(rng, shape)))
    return out


@pytest.mark.parametrize(("seed", "n"), CASES)
def test_frame_jacobian_matches_finite_differences(seed: int, n: int) -> None:
    """J_e J_x u is the rate of the team-frame errors, for random shapes and lines."""
    rng, poses, u, offset = random_case(seed, n)
    for shape, w in shapes(rng, n):
        task = FrameFormationTask(shape, w, gain=1.3)
        np.testing.assert_allclose(
            predicted_rate(task, poses, u, offset, None),
            fd_rate(task, poses, u, offset, None),
            atol=1e-6,
        )


@pytest.mark.parametrize("n", [2, 3, 4, 6, 9])
def test_frame_error_is_invariant_under_rigid_motions(n: int) -> None:
    """Moving and turning the whole fleet changes no error; the shape itself has error 0."""
    rng = np.random.default_rng(n)
    for shape, w in shapes(rng, n) if n > 2 else [(line(2, 1.5), np.array([0.0, 1.0]))]:
        task = FrameFormationTask(shape, w, gain=1.0)
        on_shape = FleetState(np.zeros((n, 3)), np.zeros(n), shape.copy(), np.zeros((0, 2)),
                              np.zeros((n, 2)))
        assert np.abs(task.compute_error(on_shape)).max() < 1e-12
        pts = shape + rng.normal(scale=0.2, size=shape.shape)
        moved = pts @ rotation(2.4).T + np.array([5.0, -3.0])
        e = [task.compute_error(FleetState(np.zeros((n, 3)), np.zeros(n), p, np.zeros((0, 2)),
                                           np.zeros((n, 2)))) for p in (pts, moved)]
        np.testing.assert_allclose(e[0], e[1], atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 5, 8, 12])
def test_frame_null_space_is_exactly_the_rigid_motions(n: int) -> None:
    """The rank of J_e is 2n - 3; the hints are null(J_e) (rigid motions) and min-norm."""
    rng = np.random.default_rng(10 + n)
    for shape, w in shapes(rng, n):
        task = FrameFormationTask(shape, w, gain=0.7)
        poses = random_poses(rng, n, spread=4.0)
        state = FleetState.from_poses(poses, rng.uniform(0.1, 0.5, n))
        obj = task.compute_objective(state)
        sv = np.linalg.svd(obj.A, compute_uv=False)
        assert int(np.sum(sv > 1e-9 * sv[0])) == 2 * n - 3
        assert obj.nullspace is not None and obj.solution is not None
        np.testing.assert_allclose(obj.nullspace.T @ obj.nullspace, np.eye(3), atol=1e-12)
        assert np.abs(obj.A @ obj.nullspace).max() < 1e-12
        np.testing.assert_allclose(obj.solution, np.linalg.pinv(obj.A) @ obj.b, atol=1e-9)
        np.testing.assert_allclose(obj.A @ obj.solution, obj.b, atol=1e-12)  # e in range(J_e)


def test_frame_heading_is_the_navigation_tasks() -> None:
    """The team frame turns with NavigationTask's team heading (eq. 13 minus the offset)."""
    rng = np.random.default_rng(3)
    shape = line(5, 1.2)
    w = random_weights(rng, shape)
    task = FrameFormationTask(shape, w, 1.0)
    nav = NavigationTask.from_shape(shape, w, 1.0, 1.0)
    for _ in range(5):
        state = FleetState.from_poses(random_poses(rng, 5), 0.3)
        assert task.team_heading(state) == pytest.approx(nav.team_heading(state), abs=1e-12)


def test_frame_task_validates() -> None:
    """Bad shapes, weights and gains raise ControlError."""
    with pytest.raises(ControlError, match="heading weights"):
        FrameFormationTask(line(3, 1.0), np.array([0.5, 0.5]), 1.0)
    with pytest.raises(ControlError, match="centroid"):
        FrameFormationTask(line(3, 1.0), np.array([0.0, 1.0, 0.0]), 1.0)
    with pytest.raises(ControlError, match="gain"):
        FrameFormationTask(line(3, 1.0), np.array([0.0, 0.0, 1.0]), -1.0)


def test_config_picks_frame_for_lines_and_refuses_distances() -> None:
    """auto: distances for a square, frame for a line; distances refuses a line clearly."""
    sq = [[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]]
    assert make_config(sq).formation_task() == "distances"
    assert make_config(sq, formation={"task": "frame"}).formation_task() == "frame"
    for spec in ("all", "rigid"):
        cfg = make_config(line(4, 1.5), edges=spec)
        assert cfg.formation_task() == "frame"
        assert Controller(cfg).formation_task == "frame"
        assert make_config(line(4, 1.5), edges=spec,
                           formation={"task": "frame"}).formation_task() == "frame"
    across = make_config(line(4, 1.5)[:, ::-1])  # along y: carried sideways
    assert across.formation_task() == "frame"
    assert across.heading_weights().tolist() == [0.0, 0.0, 0.0, 1.0]  # the largest y
    with pytest.raises(ConfigError) as info:
        parse_config(config_dict(line(4, 1.5), formation={"task": "distances"}), "f.yaml")
    assert any(p == "formation.edges" and "formation.task" in m for p, m in info.value.errors)
    with pytest.raises(ConfigError) as info:
        parse_config(config_dict(sq, formation={"task": "lines"}), "f.yaml")
    assert "formation.task" in [p for p, _ in info.value.errors]


def test_step_result_reports_per_robot_errors_for_frame() -> None:
    """StepResult.formation_error is ||e_i|| per robot; its norm is ||e||; the sim agrees."""
    cfg = make_config(line(4, 1.5), heading_weights=[0, 0, 0, 1])
    rng = np.random.default_rng(0)
    poses = poses_on_shape(cfg, (1.0, 2.0), 0.3, rng, noise=0.05)
    res = Controller(cfg).step(poses, goal=(5.0, 2.0, 0.0))
    assert res.formation_error.shape == (4,)
    assert res.formation_error_norm == pytest.approx(float(np.linalg.norm(res.formation_error)))
    geo = FleetGeometry(cfg)
    np.testing.assert_allclose(geo.formation_error(geo.points(poses)), res.formation_error,
                               atol=1e-12)
    measured = Measure(cfg)(poses)  # the daemon's figures on ticks without a step
    assert measured is not None
    np.testing.assert_allclose(measured[0], res.formation_error, atol=1e-12)
    assert geo.shape_error(geo.points(poses_on_shape(cfg, (3.0, 1.0), 2.0))) < 1e-12


def frame_case(seed: int, n: int) -> tuple[Any, np.ndarray, tuple[float, float, float]]:
    """test_hqp's random case with the frame task (a random shape or a line)."""
    rng = np.random.default_rng(seed)
    shape = random_shape(rng, n) if seed % 2 else line(n, rng.uniform(0.9, 1.8))
    wmax = float(rng.uniform(2.0, 8.0))
    cfg = make_config(
        shape,
        heading_weights=random_weights(rng, shape),
        formation={"task": "frame"},
        robot={"wheel_speed_max": wmax, "wheel_speed_min": -float(rng.uniform(1.0, wmax))},
        gains={"formation": float(rng.uniform(0.3, 2.0)), "position": float(rng.uniform(0.2, 1)),
               "heading": float(rng.uniform(0.2, 1.0))},
        safety={"team": 1.0, "individual": 0.3, "sensing_range": 6.0},
    )
    c = rng.uniform(-5, 5, 2)
    noise = rng.uniform(0, 0.15) if rng.uniform() < 0.7 else rng.uniform(0.3, 0.8)
    poses = poses_on_shape(cfg, (float(c[0]), float(c[1])), rng.uniform(-3, 3), rng=rng,
                           noise=noise)
    d, a = rng.uniform(0.0, 12.0), rng.uniform(-math.pi, math.pi)
    return cfg, poses, (c[0] + d * math.cos(a), c[1] + d * math.sin(a), rng.uniform(-3, 3))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 8))
def test_frame_s2_keeps_strict_priority_against_quadprog(seed: int, n: int) -> None:
    """S2 with the frame task: level 1 as optimal as alone, level 2 = eq. 24 by quadprog."""
    cfg, poses, goal = frame_case(seed, n)
    obstacles = far_obstacles(np.random.default_rng(seed + 1), poses, cfg, goal)
    ctrl = Controller(cfg)
    for _ in range(3):
        res = ctrl.step(poses, goal=goal, obstacles=obstacles, stage="S2")
        assert res.solved, res.status
        assume(res.slack == 0.0)
        p = paper_problem(ctrl, poses, obstacles)
        u = res.u.ravel()
        u1 = level1_alone(p, with_individual=False)
        r1_alone = float(np.linalg.norm(p.A1 @ u1 - p.b1))
        assert float(np.linalg.norm(p.A1 @ u - p.b1)) == pytest.approx(r1_alone, abs=TOL)
        r2_ref = float(np.linalg.norm(p.A2 @ level2_given(p, u1) - p.b2))
        r2 = float(np.linalg.norm(p.A2 @ u - p.b2))
        assert r2 <= r2_ref + TOL * (1.0 + r2_ref), (r2, r2_ref)
        assert r2 >= r2_ref - 10 * TOL * (1.0 + r2_ref), (r2, r2_ref)
        assert np.all(p.G @ u <= p.h + 1e-9)
        poses = integrate_unicycle(poses, res.u, 0.02)


def line_fleet(n: int, spacing: float, shape: np.ndarray | None = None) -> Any:
    """``n`` robots on a line (or ``shape``) at the experiment's start, its two obstacles.

    The offset points start on the shape (jittered) around (2.5, -2), heading 0; safety.team
    covers the formation's radius plus safety.individual.
    """
    pts = line(n, spacing) if shape is None else shape
    radius = float(np.linalg.norm(pts - pts.mean(axis=0), axis=1).max())
    rng = np.random.default_rng(n)
    starts = []
    for x, y in pts + np.array([2.5, -2.0]):
        th = float(rng.normal(0.0, 0.15))
        px, py = x + rng.normal(0.0, 0.1), y + rng.normal(0.0, 0.1)
        starts.append((px - 0.3 * math.cos(th), py - 0.3 * math.sin(th), th))
    return make_config(
        pts,
        starts=np.array(starts),
        safety={"individual": 0.4, "team": max(2.5, radius + 0.6), "sensing_range": radius + 3},
        obstacles=[{"circle": {"center": [7.0, 0.9], "radius": 0.3}},
                   {"circle": {"center": [9.5, -7.6], "radius": 0.3}}],
        workspace={"x": [-5, 25], "y": [-15, 15]},
    )


def square_like(n: int, spacing: float) -> np.ndarray:
    """The square whose circumradius is the line's half length [m]."""
    r = (n - 1) * spacing / 2.0
    a = math.pi / 4 + np.arange(4) * math.pi / 2
    return r * np.column_stack([np.cos(a), np.sin(a)])


@pytest.mark.parametrize(
    ("n", "spacing"),
    [(4, 1.5), pytest.param(6, 1.1, marks=pytest.mark.slow)],
)
def test_lines_carry_the_load_through_the_experiments_path(n: int, spacing: float) -> None:
    """A line of n robots follows the experiment's path, as a square of the same size does.

    Shape error <= 20 mm in S2, arrival within 1.5x the square's time, no robot near an obstacle.
    """
    cfg = line_fleet(n, spacing)
    assert cfg.formation_task() == "frame"
    r = simulate(cfg, EXPERIMENT[0], then=[EXPERIMENT[1]], duration=150)
    assert r.arrived, r.detail
    assert r.max_shape_error_s2 <= 0.020
    assert r.max_formation_error_s2 <= 0.020
    assert r.min_clearance >= cfg.safety.individual
    assert r.max_wheel_ratio <= 1.0 + 1e-6
    sq = simulate(line_fleet(4, spacing, square_like(n, spacing)), EXPERIMENT[0],
                  then=[EXPERIMENT[1]], duration=150)
    assert sq.arrived, sq.detail
    assert r.t_arrive is not None and sq.t_arrive is not None
    assert r.t_arrive <= 1.5 * sq.t_arrive, (r.t_arrive, sq.t_arrive)
