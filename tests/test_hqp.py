"""The strict-priority HQP: checked against independent solves of eq. 23-24 (Table I)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fleetd.config import FleetConfig
from fleetd.control import Controller, HQPSolver, Level, build_problem
from fleetd.control.hqp import _nnls
from fleetd.control.tasks import FleetState
from fleetd.kinematics import integrate_unicycle, jx
from tests.fleets import (
    make_config,
    offsets,
    poses_on_shape,
    random_config,
    regular_polygon,
    rotation,
)

TOL = 1e-6
"""Agreement required between fleetd and the independent solves [task units / s]."""


@dataclass
class Paper:
    """Eq. 23-24 in the paper's variables u = (v_1, omega_1, ...), built independently."""

    A1: np.ndarray
    b1: np.ndarray
    A2: np.ndarray
    b2: np.ndarray
    G: np.ndarray  # inequality rows G u <= h: wheel limits (eq. 22) and obstacles (eq. 20)
    h: np.ndarray
    G_ind: np.ndarray
    h_ind: np.ndarray
    G_team: np.ndarray
    h_team: np.ndarray


def paper_problem(ctrl: Controller, poses: np.ndarray, obstacles: np.ndarray) -> Paper:
    s = FleetState.from_poses(poses, ctrl.offset, obstacles)
    jxu = jx(poses, ctrl.offset)
    jf = ctrl.formation.compute_jacobian(s)
    jn = ctrl.navigation.compute_jacobian(s)
    cfg = ctrl.config
    b1 = -cfg.gains.formation * ctrl.formation.compute_error(s)
    en = ctrl.navigation.compute_error(s)
    b2 = -np.array([cfg.gains.position, cfg.gains.position, cfg.gains.heading]) * en
    ji = ctrl.individual.compute_jacobian(s)
    hi = cfg.gains.obstacle_individual * ctrl.individual.compute_error(s)
    jt = ctrl.team.compute_jacobian(s)
    ht = cfg.gains.obstacle_team * ctrl.team.compute_error(s)
    return Paper(
        A1=jf @ jxu,
        b1=b1,
        A2=jn @ jxu,
        b2=b2,
        G=ctrl.limits.compute_jacobian(),
        h=ctrl.limits.compute_limits(),
        G_ind=-ji @ jxu,
        h_ind=hi,
        G_team=-jt @ jxu,
        h_team=ht,
    )


def clarabel(p: np.ndarray, q: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """A second, interior-point QP solver (PSD objectives are fine)."""
    x = qpsolvers.solve_qp(
        sp.csc_matrix(p),
        q,
        sp.csc_matrix(g),
        h,
        solver="clarabel",
        tol_gap_abs=1e-11,
        tol_gap_rel=1e-11,
        tol_feas=1e-11,
        verbose=False,
    )
    assert x is not None, "clarabel found no solution"
    return np.asarray(x)


def quadprog(p: np.ndarray, q: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """A third, active-set QP solver (needs a positive definite objective)."""
    x = qpsolvers.solve_qp(p, q, g, h, solver="quadprog")
    assert x is not None, "quadprog found no solution"
    return np.asarray(x)


def null_basis(a: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    _, s, vt = np.linalg.svd(a)
    rank = int(np.sum(s > tol * s[0]))
    return np.asarray(vt[rank:].T)


def level1_alone(p: Paper, with_individual: bool) -> np.ndarray:
    """Level 1 of Table I on its own: min ||A1 u - b1||^2 s.t. wheel limits (+ obstacles)."""
    g, h = p.G, p.h
    if with_individual and len(p.h_ind):
        g, h = np.vstack([g, p.G_ind]), np.concatenate([h, p.h_ind])
    return clarabel(p.A1.T @ p.A1, -p.A1.T @ p.b1, g, h)


def level2_given(p: Paper, u1: np.ndarray) -> np.ndarray:
    """Level 2 of eq. 24: min ||A2 u - b2||^2 s.t. A1 u = A1 u1, team obstacles, limits."""
    z = null_basis(p.A1)
    a = p.A2 @ z
    g = np.vstack([p.G, p.G_team]) @ z
    h = np.concatenate([p.h, p.h_team]) - np.vstack([p.G, p.G_team]) @ u1 + 1e-8
    y = quadprog(a.T @ a, -a.T @ (p.b2 - p.A2 @ u1), g, h)
    return u1 + z @ y


def min_norm_given(p: Paper, u1: np.ndarray) -> np.ndarray:
    """S1's final choice: min ||u||^2 s.t. A1 u = A1 u1, individual obstacles, limits."""
    z = null_basis(p.A1)
    gg = np.vstack([p.G, p.G_ind]) if len(p.h_ind) else p.G
    hh = np.concatenate([p.h, p.h_ind]) if len(p.h_ind) else p.h
    y = quadprog(z.T @ z, z.T @ u1, gg @ z, hh - gg @ u1 + 1e-8)
    return u1 + z @ y


def random_case(seed: int, n: int) -> tuple[FleetConfig, np.ndarray, tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    wmax = float(rng.uniform(2.0, 8.0))
    cfg = random_config(
        rng,
        n,
        robot={"wheel_speed_max": wmax, "wheel_speed_min": -float(rng.uniform(1.0, wmax))},
        gains={
            "formation": float(rng.uniform(0.3, 2.0)),
            "position": float(rng.uniform(0.2, 1.0)),
            "heading": float(rng.uniform(0.2, 1.0)),
        },
        safety={"team": 1.0, "individual": 0.3, "sensing_range": 6.0},
    )
    centroid = rng.uniform(-5, 5, 2)
    noise = rng.uniform(0, 0.15) if rng.uniform() < 0.7 else rng.uniform(0.3, 0.8)
    heading = rng.uniform(-math.pi, math.pi)
    poses = poses_on_shape(cfg, tuple(centroid), heading, rng=rng, noise=noise)
    d = rng.uniform(0.0, 12.0)
    a = rng.uniform(-math.pi, math.pi)
    goal = (centroid[0] + d * math.cos(a), centroid[1] + d * math.sin(a), rng.uniform(-3, 3))
    return cfg, poses, goal


def far_obstacles(
    rng: np.random.Generator,
    poses: np.ndarray,
    cfg: FleetConfig,
    goal: tuple[float, float, float],
) -> np.ndarray:
    """Points in sensing range of the centroid, outside every safety distance, one ahead."""
    pts = poses[:, :2] + offsets(cfg)[:, None] * np.column_stack(
        [np.cos(poses[:, 2]), np.sin(poses[:, 2])]
    )
    c = pts.mean(axis=0)
    ahead = math.atan2(goal[1] - c[1], goal[0] - c[0])
    out = []
    for k in range(int(rng.integers(0, 4))):
        for _ in range(100):
            a = ahead + rng.uniform(-0.6, 0.6) if k == 0 else rng.uniform(-math.pi, math.pi)
            q = c + rotation(a) @ np.array([rng.uniform(1.15, 3.0), 0])
            if np.min(np.linalg.norm(pts - q, axis=1)) > 0.8:
                out.append(q)
                break
    return np.array(out).reshape(-1, 2)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 8))
def test_s2_keeps_strict_priority_and_matches_independent_solves(seed: int, n: int) -> None:
    """S2 keeps level 1 optimal alone and level 2 equals eq. 24 solved by quadprog (3 ticks)."""
    cfg, poses, goal = random_case(seed, n)
    rng = np.random.default_rng(seed + 1)
    obstacles = far_obstacles(rng, poses, cfg, goal)
    ctrl = Controller(cfg)
    for _ in range(3):
        res = ctrl.step(poses, goal=goal, obstacles=obstacles, stage="S2")
        assert res.solved, res.status
        # Feasible states only: a saturated level 1 can make a team row unsatisfiable (rare).
        assume(res.slack == 0.0)
        p = paper_problem(ctrl, poses, obstacles)
        u = res.u.ravel()
        r1 = float(np.linalg.norm(p.A1 @ u - p.b1))
        u1 = level1_alone(p, with_individual=False)
        r1_alone = float(np.linalg.norm(p.A1 @ u1 - p.b1))
        assert r1 == pytest.approx(r1_alone, abs=TOL)
        assert res.level_residuals[0] == pytest.approx(r1, abs=1e-9)
        u2 = level2_given(p, u1)
        r2_ref = float(np.linalg.norm(p.A2 @ u2 - p.b2))
        r2 = float(np.linalg.norm(p.A2 @ u - p.b2))
        # fleetd may not be worse than the reference. It may come out slightly better: the
        # reference is level 2 in the null space of quadprog's own level-1 answer u1, which is
        # only as accurate as quadprog (a hypothesis example gave fleetd 1.4e-6 less). Level 1
        # itself is checked above, and the constraints below, so a better level 2 leaks nothing.
        assert r2 <= r2_ref + TOL * (1.0 + r2_ref), (r2, r2_ref)
        assert r2 >= r2_ref - 10 * TOL * (1.0 + r2_ref), (r2, r2_ref)
        assert res.level_residuals[1] == pytest.approx(r2, abs=1e-9)
        # Hard constraints of level 2 hold: wheel limits (eq. 22) and team obstacles (eq. 20).
        assert np.all(p.G @ u <= p.h + 1e-9)
        assert np.all(p.G_team @ u <= p.h_team + 1e-7)
        poses = integrate_unicycle(poses, res.u, 0.02)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 8))
def test_s1_is_level1_then_the_minimal_norm_choice(seed: int, n: int) -> None:
    """S1 is level 1's optimum (with obstacles), then the least-norm u among its optima."""
    cfg, poses, goal = random_case(seed, n)
    rng = np.random.default_rng(seed + 2)
    # Obstacle points near, but outside the safety distance of, some offset points.
    pts = poses[:, :2] + offsets(cfg)[:, None] * np.column_stack(
        [np.cos(poses[:, 2]), np.sin(poses[:, 2])]
    )
    obstacles = pts[: min(2, n)] + rotation(rng.uniform(-3, 3)) @ np.array([0.6, 0.0])
    others = np.delete(pts, np.s_[: min(2, n)], axis=0)
    if len(others):
        keep = np.min(np.linalg.norm(obstacles[:, None] - others[None], axis=2), axis=1) > 0.45
        obstacles = obstacles[keep]
    ctrl = Controller(cfg)
    res = ctrl.step(poses, goal=goal, obstacles=obstacles, stage="S1")
    assert res.solved, res.status
    p = paper_problem(ctrl, poses, obstacles)
    u = res.u.ravel()
    assert res.slack == 0.0
    u1 = level1_alone(p, with_individual=True)
    r1_alone = float(np.linalg.norm(p.A1 @ u1 - p.b1))
    assert float(np.linalg.norm(p.A1 @ u - p.b1)) == pytest.approx(r1_alone, abs=TOL)
    u_min = min_norm_given(p, u1)
    assert float(np.linalg.norm(u)) == pytest.approx(float(np.linalg.norm(u_min)), abs=1e-5)
    assert np.all(p.G @ u <= p.h + 1e-9)
    if len(p.h_ind):
        assert np.all(p.G_ind @ u <= p.h_ind + 1e-7)


def test_level1_residual_is_not_leaked_by_level2() -> None:
    """Along a closed loop, S2's level-1 residual equals the formation level solved alone."""
    rng = np.random.default_rng(3)
    cfg = random_config(rng, 6, safety={"team": 1.0, "sensing_range": 5.0})
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.5, rng=rng, noise=0.1)
    ctrl = Controller(cfg)
    alone = HQPSolver()
    level1 = [Level((ctrl.formation,), (), "formation")]
    worst = 0.0
    for _ in range(60):
        res = ctrl.step(poses, goal=(8.0, -3.0, 2.0), stage="S2")
        state = FleetState.from_poses(poses, ctrl.offset)
        ref = alone.solve(build_problem(level1, state, ctrl.limits))
        worst = max(worst, abs(res.level_residuals[0] - ref.level_residuals[0]))
        poses = integrate_unicycle(poses, res.u, 0.02)
    assert worst <= 1e-9


def test_warm_starts_give_the_same_commands_as_cold_solves() -> None:
    """Reusing workspaces and previous active sets changes nothing but the time taken."""
    rng = np.random.default_rng(4)
    cfg = random_config(rng, 5, safety={"team": 1.5, "sensing_range": 6.0})
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.05)
    warm = Controller(cfg)
    cold = Controller(cfg, solver=HQPSolver(warm_start=False))
    obstacles = np.array([[4.0, 2.5], [7.0, -2.8]])
    for _ in range(120):
        a = warm.step(poses, goal=(10.0, 0.0, 0.5), obstacles=obstacles, stage="S2")
        b = cold.step(poses, goal=(10.0, 0.0, 0.5), obstacles=obstacles, stage="S2")
        assert a.solved and b.solved
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        poses = integrate_unicycle(poses, a.u, 0.02)
    assert warm.solver.stats["kkt_hits"] > 0
    assert cold.solver.stats["kkt_hits"] == 0


def inside_case() -> tuple[Controller, np.ndarray]:
    cfg = random_config(
        np.random.default_rng(9),
        4,
        gains={"obstacle_individual": 5.0, "obstacle_team": 20.0},
        safety={"individual": 0.5, "team": 3.0, "sensing_range": 5.0},
    )
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=np.random.default_rng(1), noise=0.05)
    return Controller(cfg), poses


def test_robot_inside_its_safety_distance_gets_a_finite_command_within_limits() -> None:
    """A robot 0.1 m from a point (safety 0.5 m) gets a finite, limited command moving away."""
    ctrl, poses = inside_case()
    pts = FleetState.from_poses(poses, ctrl.offset).points
    obstacle = pts[0] + np.array([0.1, 0.0])
    res = ctrl.step(poses, goal=(5.0, 0.0, 0.0), obstacles=obstacle[None, :], stage="S1")
    assert res.solved
    assert np.all(np.isfinite(res.u))
    assert ctrl.limits.max_violation(res.wheels) <= 1e-9
    assert res.slack > 0.0  # 5 * 0.4 = 2 m/s away is more than the wheels allow
    v = jx(poses, ctrl.offset) @ res.u.ravel()
    assert float(np.dot(v[:2], pts[0] - obstacle)) > 0.0


def test_centroid_inside_the_team_safety_distance_gets_a_finite_command() -> None:
    """A centroid deep inside the team safety distance gets a finite, limited escape command."""
    ctrl, poses = inside_case()
    c = FleetState.from_poses(poses, ctrl.offset).centroid
    obstacle = c + np.array([1.0, 0.0])
    res = ctrl.step(poses, goal=(5.0, 0.0, 0.0), obstacles=obstacle[None, :], stage="S2")
    assert res.solved
    assert np.all(np.isfinite(res.u))
    assert ctrl.limits.max_violation(res.wheels) <= 1e-9
    assert res.slack > 1.0
    v = (jx(poses, ctrl.offset) @ res.u.ravel()).reshape(-1, 2).mean(axis=0)
    assert float(np.dot(v, c - obstacle)) > 0.0


def test_obstacle_exactly_on_an_offset_point_is_handled() -> None:
    """A point on an offset point (zero distance) still gives a finite command."""
    ctrl, poses = inside_case()
    pts = FleetState.from_poses(poses, ctrl.offset).points
    res = ctrl.step(poses, goal=(5.0, 0.0, 0.0), obstacles=pts[:1].copy(), stage="S1")
    assert np.all(np.isfinite(res.u))
    assert ctrl.limits.max_violation(res.wheels) <= 1e-9


def test_a_qp_that_does_not_solve_gives_a_safe_command() -> None:
    """With proxsuite starved of iterations the step reports it and stays within limits."""
    rng = np.random.default_rng(6)
    cfg = random_config(rng, 5)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.4)
    ctrl = Controller(cfg, solver=HQPSolver(max_iter=1, warm_start=False))
    res = ctrl.step(poses, goal=(30.0, 0.0, 0.0), stage="S2")
    assert not res.solved
    assert "did not solve" in res.status
    assert np.all(np.isfinite(res.u))
    assert ctrl.limits.max_violation(res.wheels) <= 1e-9
    ok = Controller(cfg).step(poses, goal=(30.0, 0.0, 0.0), stage="S2")
    assert ok.solved and ok.qp_solves > 0  # the same problem does need a QP


def test_collinear_robots_are_handled() -> None:
    """Collinear offset points (rank-deficient formation Jacobian): finite, solved, limited."""
    rng = np.random.default_rng(7)
    cfg = random_config(rng, 5)
    poses = np.column_stack([np.arange(5.0) * 1.2, np.zeros(5), np.zeros(5)])
    ctrl = Controller(cfg)
    for stage in ("S1", "S2"):
        res = ctrl.step(poses, goal=(3.0, 3.0, 1.0), stage=stage)
        assert res.solved, res.status
        assert np.all(np.isfinite(res.u))
        assert ctrl.limits.max_violation(res.wheels) <= 1e-9


def test_rigid_edges_for_a_large_fleet() -> None:
    """50 robots with 'rigid' edges: level 1 uses the analytic null space; solved, limited."""
    rng = np.random.default_rng(8)
    cfg = random_config(rng, 50, edges="rigid", random_weights_=False)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.2, rng=rng, noise=0.05)
    ctrl = Controller(cfg)
    for _ in range(5):
        res = ctrl.step(poses, goal=(20.0, 5.0, 1.0), stage="S2")
        assert res.solved, res.status
        assert ctrl.limits.max_violation(res.wheels) <= 1e-9
        poses = integrate_unicycle(poses, res.u, 0.02)
    assert len(ctrl.edges) == 97


@pytest.mark.parametrize(("n", "goal"), [(5, (15.0, 0.0, 0.0)), (6, (15.0, 3.0, 0.3)),
                                         (14, (-10.0, 5.0, 1.0))])
def test_a_symmetric_fleet_at_its_wheel_limits_is_polished_exactly(n: int, goal: tuple) -> None:
    """Every wheel at its limit at once: level 2's optimum is a degenerate vertex.

    A regular polygon, all robots heading the same way: the multipliers at the optimum are
    spread over many rows. Before the degenerate polish, every tick was two proxsuite solves
    whose answer was used unverified ("unpolished"); now a basic subset of those rows is found
    and checked, the next ticks reuse it, and each answer is still eq. 24's optimum (quadprog).
    """
    cfg = make_config(regular_polygon(n, 0.5 * n), edges="all" if n < 10 else "rigid")
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    ctrl = Controller(cfg)
    for k in range(40):
        res = ctrl.step(poses, goal=goal, stage="S2")
        assert res.solved, res.status
        if k % 8 == 0:
            p = paper_problem(ctrl, poses, np.zeros((0, 2)))
            u1 = level1_alone(p, with_individual=False)
            u2 = level2_given(p, u1)
            r2_ref = float(np.linalg.norm(p.A2 @ u2 - p.b2))
            r2 = float(np.linalg.norm(p.A2 @ res.u.ravel() - p.b2))
            assert r2 == pytest.approx(r2_ref, abs=TOL * (1.0 + r2_ref))
            assert np.all(p.G @ res.u.ravel() <= p.h + 1e-9)
        poses = integrate_unicycle(poses, res.u, 0.02)
    stats = ctrl.solver.stats
    assert stats["degenerate"] >= 1 and stats["unpolished"] == 0, stats
    assert stats["proxsuite_solves"] <= 3, stats  # the other ticks reuse the polished set


@pytest.mark.parametrize("seed", range(40))
def test_nnls_finds_a_basic_non_negative_solution(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 12))
    A = rng.normal(size=(3, k))
    mu = np.zeros(k)
    on = rng.choice(k, min(k, int(rng.integers(1, 4))), replace=False)
    mu[on] = rng.uniform(0.1, 2.0, len(on))
    support = _nnls(A, A @ mu)
    assert support is not None and 1 <= len(support) <= 3
    sol = np.linalg.lstsq(A[:, support], A @ mu, rcond=None)[0]
    assert np.all(sol >= -1e-12)
    np.testing.assert_allclose(A[:, support] @ sol, A @ mu, atol=1e-9)
    # a target outside the cone of the columns: no solution
    assert _nnls(np.eye(3)[:, :2], np.array([1.0, -1.0, 0.0])) is None


def test_a_degenerate_level2_qp_is_answered_exactly_by_one_cold_solve() -> None:
    """A captured level-2 QP that made proxsuite stall is answered at once, and exactly.

    20 robots turning at their wheel limits: 3 variables, 40 rows, many meeting at the optimum.
    With its preconditioner proxsuite ran 118,765 inner iterations on it (7.7 s here) and
    stopped at its iteration limit. For such small QPs the unpreconditioned solve goes first,
    and an answer out of iterations is kept when its active set passes the KKT check.
    """
    import quadprog

    d = np.load(Path(__file__).parent / "data" / "degenerate_level2_qp.npz")
    H, g, C, lo, hi = d["H"], d["g"], d["C"], d["l"], d["u"]
    solver = HQPSolver()
    x = solver._pool.solve(1, "objective", H, g, C, lo, hi, try_kkt=False)
    assert solver.stats["cold_solves"] == 1, solver.stats
    rows = np.vstack([C, -C])
    bounds = np.concatenate([lo, -hi])
    keep = np.abs(bounds) < 1e19
    ref = quadprog.solve_qp(H, -g, rows[keep].T, bounds[keep])[0]
    np.testing.assert_allclose(x, ref, rtol=0, atol=1e-8)
    assert np.all(C @ x <= hi + 1e-9) and np.all(C @ x >= lo - 1e-9)
