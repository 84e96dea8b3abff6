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
from fleetd.control import Controller, HQPSolver, Level, build_problem, hqp
from fleetd.control.hqp import _nnls
from fleetd.control.tasks import FleetState
from fleetd.errors import NoSolutionFound
from fleetd.kinematics import integrate_unicycle, jx
from tests.fleets import (
    make_config,
    offsets,
    poses_on_shape,
    random_config,
    regular_polygon,
    rotation,
)

DATA = Path(__file__).parent / "data"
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
    """With proxsuite starved of iterations (and no active-set solver) the step says so.

    The command stays within the limits.
    """
    rng = np.random.default_rng(6)
    cfg = random_config(rng, 5)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=rng, noise=0.4)
    ctrl = Controller(cfg, solver=HQPSolver(max_iter=1, warm_start=False, active_set=False))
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


@pytest.mark.parametrize("active_set", [True, False], ids=["active-set", "proxsuite"])
@pytest.mark.parametrize(("n", "goal"), [(5, (15.0, 0.0, 0.0)), (6, (15.0, 3.0, 0.3)),
                                         (14, (-10.0, 5.0, 1.0))])
def test_a_symmetric_fleet_at_its_wheel_limits_is_polished_exactly(
    n: int, goal: tuple, active_set: bool
) -> None:
    """Every wheel at its limit at once: level 2's optimum is a degenerate vertex.

    A regular polygon, all robots heading the same way: the multipliers at the optimum are
    spread over many rows. The active-set solver answers with an independent subset of them
    (no proxsuite call); with it off, proxsuite's answer is polished by a basic subset (before
    that polish every tick was two proxsuite solves used unverified, "unpolished"). Either
    way the next ticks reuse the set, and each answer is still eq. 24's optimum (quadprog).
    """
    cfg = make_config(regular_polygon(n, 0.5 * n), edges="all" if n < 10 else "rigid")
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    ctrl = Controller(cfg, solver=HQPSolver(active_set=active_set))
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
    assert stats["unpolished"] == 0, stats
    if active_set:
        assert stats["active_set_solves"] >= 1 and stats["active_set_failures"] == 0, stats
        assert stats["proxsuite_solves"] == 0, stats
    else:
        assert stats["degenerate"] >= 1, stats
        assert stats["proxsuite_solves"] <= 3, stats  # the other ticks reuse the polished set
    assert stats["kkt_hits"] >= 30, stats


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


def captured_qps() -> list[tuple[np.ndarray, ...]]:
    """The captured level-2 QPs: the degenerate one of 20 robots, then the warehouse route's."""
    d = np.load(DATA / "degenerate_level2_qp.npz")
    out = [(d["H"], d["g"], d["C"], d["l"], d["u"])]
    w = np.load(DATA / "warehouse_level2_qps.npz")
    out += [(w[f"H{i}"], w[f"g{i}"], w[f"C{i}"], w[f"l{i}"], w[f"u{i}"])
            for i in range(int(w["count"]))]
    return out


def quadprog_answer(H: np.ndarray, g: np.ndarray, C: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> np.ndarray:
    import quadprog

    rows = np.vstack([C, -C])
    bounds = np.concatenate([lo, -hi])
    keep = np.abs(bounds) < 1e19
    return np.asarray(quadprog.solve_qp(H, -g, rows[keep].T, bounds[keep])[0])


def test_captured_level2_qps_are_answered_exactly_without_proxsuite() -> None:
    """The QPs on which proxsuite stalled for seconds: the active-set solver, quadprog's optimum.

    20 robots turning at their wheel limits (3 variables, 40 rows, many meeting at the optimum:
    118,765 inner iterations, 7.7 s with proxsuite's preconditioner), and the warehouse
    route's level 2 by the outer wall (3 variables, 12-14 rows: proxsuite ran out of 1000
    outer iterations, up to 590,722 inner ones, 1-11 s, and the level failed).
    """
    for H, g, C, lo, hi in captured_qps():
        solver = HQPSolver()
        x = solver._pool.solve(1, "objective", H, g, C, lo, hi, try_kkt=False)
        st = solver.stats
        assert st["active_set_solves"] == 1 and st["active_set_failures"] == 0, st
        assert st["proxsuite_solves"] == 0, st
        np.testing.assert_allclose(x, quadprog_answer(H, g, C, lo, hi), rtol=0, atol=1e-8)
        assert np.all(C @ x <= hi + 1e-9) and np.all(C @ x >= lo - 1e-9)


def test_proxsuite_alone_stops_within_its_bound_on_the_captured_qps() -> None:
    """Without the active-set solver every proxsuite call stays within its iteration bound.

    The degenerate QP is still answered by one cold (unpreconditioned) solve whose active set
    passes the KKT check; the warehouse QPs end, within the bound, in the fallback of
    ``NoSolutionFound`` (the hierarchy then keeps the previous level's command).
    """
    bound = hqp.MAX_ITER * (hqp.MAX_ITER_IN + 1)
    for k, (H, g, C, lo, hi) in enumerate(captured_qps()):
        solver = HQPSolver(active_set=False)
        try:
            x = solver._pool.solve(1, "objective", H, g, C, lo, hi, try_kkt=False)
        except NoSolutionFound as exc:
            assert k > 0, "the degenerate QP is answered"
            assert "MAX_ITER" in exc.status
        else:
            np.testing.assert_allclose(x, quadprog_answer(H, g, C, lo, hi), rtol=0, atol=1e-8)
        st = solver.stats
        assert st["proxsuite_max_iterations"] <= bound, st
        assert st["cold_solves"] <= 2 and st["active_set_solves"] == 0, st
        if k == 0:
            assert st["cold_solves"] == 1, st


WALL_GOAL = (-12.595, -21.895, 0.24)
"""The goal of the warehouse route along the outer wall (docs/maps.md) [m, m, rad]."""


class StepCounts(Controller):
    """A Controller that records its solver's counters after every step."""

    def __init__(self, cfg: FleetConfig) -> None:
        super().__init__(cfg)
        self.after: list[dict[str, int]] = []

    def step(self, *args: object, **kwargs: object) -> object:  # type: ignore[override]
        res = super().step(*args, **kwargs)  # type: ignore[arg-type]
        self.after.append(dict(self.solver.stats))
        return res


def test_the_warehouse_wall_route_solves_every_tick_with_bounded_work() -> None:
    """By the warehouse's outer wall every tick solves, each QP in a few active-set steps.

    The route of docs/maps.md from (3.035, -18.385, 1.59 rad) to (-12.595, -21.895, 0.24 rad),
    resumed at 44 s from its recorded poses, for 4 s: level 2 needs a QP on several ticks
    there (3 variables, the wheel rows active at a vertex). Before the active-set solver
    proxsuite ran to its iteration limit on them (a tick of 5 s of CPU in this segment, and a
    failed level 2); now each is answered exactly, proxsuite is never called, and no tick
    does more than a bounded number of steps. The clearances hold.
    """
    from fleetd.config import load_config
    from fleetd.control import smallqp
    from fleetd.sim import simulate
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "warehouse.yaml")
    start = np.load(DATA / "warehouse_wall_poses.npz")["poses"]
    ctrl = StepCounts(cfg)
    res = simulate(cfg, WALL_GOAL, start=start, controller=ctrl, duration=4.0)
    assert res.reason == "timeout" and res.unsolved_ticks == 0, res.detail
    st = ctrl.solver.stats
    assert st["active_set_solves"] >= 5 and st["active_set_failures"] == 0, st
    assert st["proxsuite_solves"] == 0 and st["proxsuite_limit_hits"] == 0, st
    # Work per tick: at most one QP per level, and at most as many active-set steps as the
    # bound of a 3-variable QP with the wheel rows alone (30; each step is tens of us).
    steps = np.diff([0] + [a["active_set_iterations"] for a in ctrl.after])
    assert 0 < steps.max() <= smallqp.iteration_bound(3, 2 * len(cfg.robots)), steps.max()
    solves = np.diff([0] + [a["solves"] for a in ctrl.after])
    assert solves.max() <= len(ctrl.hierarchies["S2"]), solves.max()
    assert res.min_team_clearance >= cfg.safety.team
