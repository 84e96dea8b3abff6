"""The compiled S2 path (fleetd.control.compiled) against the generic path of fleetd.control.hqp.

Two Controllers of the same config, one compiled and one not, are stepped on the very same
poses (the generic one's commands drive the closed loop): every field of every StepResult and
the solvers' counters must agree, to rounding. Fleets are drawn at random (shapes, heading
weights, per-robot wheels and offsets, edge sets, goals with waypoints, obstacles), so the
compiled path is checked on fleets it was not written for. The quadprog checks of test_hqp go
through the compiled path too (it is the Controller's default).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetd.config import parse_config
from fleetd.control import Controller, StepResult, compiled, hqp
from fleetd.errors import ControlError
from fleetd.kinematics import integrate_unicycle
from tests.conftest import examples
from tests.fleets import (
    SQUARE4,
    config_dict,
    make_config,
    poses_on_shape,
    random_shape,
    random_weights,
)

DT = 0.02


def random_fleet(
    rng: np.random.Generator, n: int, line: bool = False, **sections: Any
) -> Any:
    """A random fleet config: shape, weights, edges, task, per-robot wheels and offsets.

    ``line``: the robots on a line (the ``frame`` task); else a random shape, with the
    ``distances`` task or (one in three) the ``frame`` task.
    """
    if line:
        gaps = rng.uniform(0.9, 2.0, n - 1)
        shape = np.column_stack([np.concatenate([[0.0], np.cumsum(gaps)]), np.zeros(n)])
        shape -= shape.mean(axis=0)
    else:
        shape = random_shape(rng, n)
    edges = "all" if line or rng.uniform() < 0.5 or n < 5 else "rigid"
    task = "frame" if line or rng.uniform() < 1 / 3 else "distances"
    formation = {"task": task}
    data = config_dict(shape, edges=edges, heading_weights=random_weights(rng, shape),
                       formation=formation, **sections)
    for robot in data["robots"]:
        if rng.uniform() < 0.5:
            robot.update(
                offset=float(rng.uniform(0.15, 0.6)),
                wheel_radius=float(rng.uniform(0.08, 0.2)),
                track=float(rng.uniform(0.35, 0.7)),
                wheel_speed_max=float(rng.uniform(3.0, 9.0)),
                wheel_speed_min=-float(rng.uniform(2.0, 9.0)),
            )
    return parse_config(data)


def path_obstacles(rng: np.random.Generator, goal: tuple[float, float]) -> np.ndarray:
    """A few points near the straight path from the origin to ``goal`` [m]."""
    k = int(rng.integers(0, 5))
    t = rng.uniform(0.2, 0.9, k)
    side = rng.choice([-1.0, 1.0], k) * rng.uniform(2.6, 4.0, k)
    gx, gy = goal
    d = math.hypot(gx, gy)
    nx, ny = -gy / d, gx / d
    return np.column_stack([t * gx + side * nx, t * gy + side * ny]).reshape(-1, 2)


def assert_same(a: StepResult, b: StepResult, where: str) -> None:
    """Every field of two StepResults, to rounding."""
    assert a.stage == b.stage, where
    assert a.status == b.status, where
    assert a.solved == b.solved, where
    assert a.qp_solves == b.qp_solves, where
    assert a.goal == b.goal and a.waypoint_index == b.waypoint_index, where
    assert a.stalled_s == b.stalled_s, where
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9, err_msg=where)
    np.testing.assert_allclose(a.wheels, b.wheels, rtol=0, atol=1e-9, err_msg=where)
    np.testing.assert_allclose(a.formation_error, b.formation_error, rtol=0, atol=1e-12)
    assert a.formation_error_norm == pytest.approx(b.formation_error_norm, abs=1e-12), where
    np.testing.assert_allclose(a.centroid, b.centroid, rtol=0, atol=1e-12, err_msg=where)
    assert a.heading == pytest.approx(b.heading, abs=1e-12), where
    assert a.heading_error == pytest.approx(b.heading_error, abs=1e-12), where
    assert len(a.level_residuals) == len(b.level_residuals), where
    np.testing.assert_allclose(a.level_residuals, b.level_residuals, rtol=0, atol=1e-9)
    assert a.slack == pytest.approx(b.slack, abs=1e-9), where


def run_pair(
    cfg: Any,
    poses: np.ndarray,
    goal: Any,
    obstacles: np.ndarray,
    steps: int,
    stage: str | None = None,
) -> tuple[Controller, Controller]:
    """Step a compiled and a generic Controller side by side; return both."""
    fast, slow = Controller(cfg, compiled=True), Controller(cfg, compiled=False)
    for k in range(steps):
        a = fast.step(poses, goal=goal, obstacles=obstacles, stage=stage)
        b = slow.step(poses, goal=goal, obstacles=obstacles, stage=stage)
        assert_same(a, b, f"step {k}")
        poses = integrate_unicycle(poses, np.asarray(b.u), DT)
    assert fast.solver.stats == slow.solver.stats
    assert slow.compiled_stats == {"ticks": 0}
    return fast, slow


@settings(max_examples=examples(40, 12), deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 12), line=st.booleans())
def test_the_compiled_step_is_the_generic_step(seed: int, n: int, line: bool) -> None:
    """State machine, waypoints, soft start and obstacles: the same results, tick by tick."""
    rng = np.random.default_rng(seed)
    cfg = random_fleet(rng, n, line, stages={"start_ramp_s": float(rng.uniform(0.0, 1.0))})
    heading = float(rng.uniform(-math.pi, math.pi))
    turned = heading + rng.normal(0.0, 0.3, n)
    poses = poses_on_shape(cfg, (0.0, 0.0), heading, rng=rng, noise=0.03, robot_headings=turned)
    far = (float(rng.uniform(8.0, 15.0)), float(rng.uniform(-6.0, 6.0)))
    goal = [(far[0] / 2, far[1] / 2 + float(rng.uniform(-1, 1)), 0.0),
            (far[0], far[1], float(rng.uniform(-math.pi, math.pi)))]
    fast, _ = run_pair(cfg, poses, goal, path_obstacles(rng, far), steps=200)
    assert fast.compiled_stats["ticks"] > 0


@pytest.mark.parametrize(("n", "line"), [(4, False), (10, False), (24, False), (4, True),
                                         (7, True)])
def test_explicit_s2_over_a_closed_loop(n: int, line: bool) -> None:
    """``step(stage="S2")`` as the bench calls it, with the team rows active on the way."""
    rng = np.random.default_rng(n)
    cfg = random_fleet(rng, n, line)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.03)
    obstacles = np.array([[3.0, 2.9], [4.5, -3.0], [6.0, 3.2]])
    fast, _ = run_pair(cfg, poses, (15.0, 0.0, 0.3), obstacles, steps=200, stage="S2")
    assert fast.compiled_stats["ticks"] > 150


def test_every_fallback_gives_the_generic_answer() -> None:
    """Ticks the compiled path cannot certify go to the generic path, and say why."""
    rng = np.random.default_rng(7)
    cfg = random_fleet(rng, 5)
    shape_poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.02)
    # level 2 needs proxsuite: a goal far away makes the wheel limits bind
    fast, _ = run_pair(cfg, shape_poses, (40.0, 5.0, 2.0), np.zeros((0, 2)), 60, "S2")
    assert fast.compiled_stats.get(compiled.REASONS[5], 0) > 0
    # the centroid inside the team safety distance: the slack level
    near = np.array([[0.5, 0.3]])
    fast, _ = run_pair(cfg, shape_poses, (10.0, 0.0, 0.0), near, 5, "S2")
    assert fast.compiled_stats.get(compiled.REASONS[3], 0) > 0
    # a formation far from its shape under slow wheels: level 1 leaves the box
    slow_cfg = parse_config(config_dict(cfg.formation.shape, robot={"wheel_speed_max": 0.2,
                                                                     "wheel_speed_min": -0.2}))
    scattered = poses_on_shape(slow_cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.8)
    fast, _ = run_pair(slow_cfg, scattered, (10.0, 0.0, 0.0), np.zeros((0, 2)), 5, "S2")
    assert fast.compiled_stats.get(compiled.REASONS[2], 0) > 0
    # the offset points on a line: the framework is not rigid there
    tri = parse_config(config_dict([[0.0, 1.0], [-1.0, -0.5], [1.0, -0.5]]))
    line = np.array([[-1.3, 0.0, 0.0], [-0.3, 0.0, 0.0], [0.7, 0.0, 0.0]])
    fast, _ = run_pair(tri, line, (10.0, 0.0, 0.0), np.zeros((0, 2)), 3, "S2")
    assert fast.compiled_stats.get(compiled.REASONS[1], 0) > 0


def test_read_only_and_strided_inputs() -> None:
    """Frozen or non-contiguous poses and obstacles (e.g. a StepResult's arrays) are fine."""
    rng = np.random.default_rng(3)
    cfg = make_config(SQUARE4)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.01)
    obstacles = np.array([[3.0, 2.0], [2.0, -2.5]])
    ref = Controller(cfg, compiled=False).step(poses, goal=(0.5, 0.1, 0.05), obstacles=obstacles,
                                               stage="S2")
    frozen_p, frozen_o = poses.copy(), obstacles.copy()
    frozen_p.setflags(write=False)
    frozen_o.setflags(write=False)
    strided = np.asfortranarray(np.repeat(poses, 2, axis=1))[:, ::2]
    for p, o in ((frozen_p, frozen_o), (strided, np.asfortranarray(obstacles)),
                 (poses.tolist(), obstacles.tolist())):
        ctrl = Controller(cfg, compiled=True)
        res = ctrl.step(p, goal=(0.5, 0.1, 0.05), obstacles=o, stage="S2")
        assert_same(res, ref, "inputs")
        assert ctrl.compiled_stats["ticks"] == 1


def test_fleetd_jit_0_turns_it_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """``FLEETD_JIT=0``: the generic path only; asking for the compiled one is an error."""
    cfg = make_config(SQUARE4)
    monkeypatch.setenv("FLEETD_JIT", "0")
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    ctrl.step(poses, goal=(0.5, 0.1, 0.05), stage="S2")
    assert ctrl.compiled_stats == {"ticks": 0}
    with pytest.raises(ControlError, match="FLEETD_JIT"):
        Controller(cfg, compiled=True)
    monkeypatch.delenv("FLEETD_JIT")
    ctrl = Controller(cfg)
    ctrl.step(poses, goal=(0.5, 0.1, 0.05), stage="S2")
    assert ctrl.compiled_stats["ticks"] == 1


def test_a_line_of_robots_is_compiled_too() -> None:
    """A line (``formation.task: auto`` -> ``frame``) takes the compiled path."""
    cfg = parse_config(config_dict([[-1.5, 0.0], [-0.5, 0.0], [0.5, 0.0], [1.5, 0.0]],
                                   heading_weights=[0.0, 0.0, 0.0, 1.0]))
    assert cfg.formation_task() == "frame"
    rng = np.random.default_rng(5)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.2, rng=rng, noise=0.02,
                           robot_headings=np.full(4, 0.2))
    fast, _ = run_pair(cfg, poses, (0.6, 0.3, 0.25), np.zeros((0, 2)), 30, "S2")
    assert fast.compiled_stats["ticks"] > 0


def test_a_custom_hierarchy_or_solver_uses_the_generic_path() -> None:
    """The compiled path answers the default S2 only; anything else is the generic path's."""
    cfg = make_config(SQUARE4)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)

    class Counting(hqp.HQPSolver):
        calls = 0

        def solve(self, problem: hqp.HQPProblem) -> hqp.HQPSolution:
            Counting.calls += 1
            return super().solve(problem)

    ctrl = Controller(cfg, solver=Counting())
    ctrl.step(poses, goal=(5.0, 0.0, 0.0), stage="S2")
    assert Counting.calls == 1 and ctrl.compiled_stats == {"ticks": 0}
    ctrl = Controller(cfg)
    ctrl.hierarchies["S2"] = ctrl.hierarchies["S2"][:1]
    res = ctrl.step(poses, goal=(5.0, 0.0, 0.0), stage="S2")
    assert len(res.level_residuals) == 1 and ctrl.compiled_stats == {"ticks": 0}


# -- the kernels' pieces against the generic path's ----------------------------------------


def test_the_tolerances_are_the_generic_paths() -> None:
    from fleetd.control.tasks import formation, obstacles

    assert compiled.FORMATION_RANK_TOL == formation.RANK_TOL
    assert compiled.HQP_RANK_TOL == hqp.RANK_TOL
    assert compiled.FEAS_TOL == hqp.FEAS_TOL
    assert compiled.TINY == obstacles._TINY
    assert compiled.ROW_INF == hqp._INF


@pytest.mark.parametrize("seed", range(30))
def test_solve3_is_the_generic_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    if seed % 5 == 0:
        a[2] = a[0] + 1e-13 * a[1]  # not certainly of full rank: both refuse
    b = rng.normal(size=3)
    out = np.full(3, np.nan)
    ok = compiled._solve3(a, b, out)
    ref = hqp._solve3(a, b)
    assert ok == (ref is not None)
    if ref is not None:
        assert out.tolist() == ref.tolist()  # same formulas, same order: to the bit


@pytest.mark.parametrize("seed", range(30))
def test_lu_solve_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 8))
    a = rng.normal(size=(k, k))
    b = rng.normal(size=k)
    x = b.copy()
    assert compiled._lu_solve(a.copy(), x)
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9, atol=1e-9)
    singular = np.zeros((k, k))
    assert not compiled._lu_solve(singular, b.copy())


@pytest.mark.parametrize("seed", range(60))
def test_kkt_accepts_and_rejects_as_the_generic_one(seed: int) -> None:
    """Random 3-variable QPs and random guessed active sets: the same verdict and point."""
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(3, 3))
    H = m.T @ m + 0.1 * np.eye(3)
    g = rng.normal(size=3)
    rows = int(rng.integers(3, 9))
    C = rng.normal(size=(rows, 3))
    lo = np.where(rng.uniform(size=rows) < 0.5, -1e20, -rng.uniform(0.1, 1.0, rows))
    hi = rng.uniform(0.1, 1.0, rows)
    na = int(rng.integers(1, 4))
    idx = np.sort(rng.choice(rows, na, replace=False)).astype(np.int64)
    sign = np.where(rng.uniform(size=na) < 0.7, 1.0, -1.0)
    sign[lo[idx] < -1e19] = 1.0
    x = np.zeros(3)
    ok = compiled._kkt(H, g, C, lo, hi, idx, sign, x)
    ref = hqp._Pool._kkt(H, g, hqp._Rows(C, lo, hi), (idx, sign))
    assert ok == (ref is not None)
    if ref is not None:
        np.testing.assert_allclose(x, ref, rtol=0, atol=1e-12)
