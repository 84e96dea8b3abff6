"""The team path planner: the centroid's shortest path around the inflated map."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import dijkstra

from fleetd.config import load_config
from fleetd.control.planner import Plan, TeamPlanner
from fleetd.errors import ControlError, PlanningError
from fleetd.geometry import Circle, Obstacle, Polygon, closest_many
from fleetd.plot import load_series, plot_series
from fleetd.sim import SimResult, override_config, simulate
from tests.fleets import make_config, poses_on_shape

ROOT = Path(__file__).resolve().parents[1]
WALL = ROOT / "config" / "wall.yaml"


def box(x0: float, y0: float, x1: float, y1: float) -> Polygon:
    """An axis-aligned rectangle [m]."""
    return Polygon(vertices=((x0, y0), (x1, y0), (x1, y1), (x0, y1)))


def contains(poly: Polygon, pts: np.ndarray) -> np.ndarray:
    """Even-odd rule for many points ``(k, 2)`` at once."""
    v = np.asarray(poly.vertices, dtype=float)
    w = np.roll(v, -1, axis=0)
    x, y = pts[:, :1], pts[:, 1:]
    crosses = (v[None, :, 1] > y) != (w[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = v[None, :, 0] + (y - v[None, :, 1]) * (w[None, :, 0] - v[None, :, 0]) / (
            w[None, :, 1] - v[None, :, 1])
    return np.asarray(np.sum(crosses & (x < xc), axis=1) % 2 == 1)


def distance(obstacles: list[Obstacle], pts: np.ndarray) -> np.ndarray:
    """Least distance of each point ``(k, 2)`` to the obstacles, 0 inside [m]."""
    out = np.full(len(pts), np.inf)
    for o in obstacles:
        d = np.linalg.norm(closest_many(o, pts) - pts, axis=1)
        if isinstance(o, Polygon):
            d = np.where(contains(o, pts), 0.0, d)
        out = np.minimum(out, d)
    return out


def samples(path: np.ndarray, step: float = 0.02) -> np.ndarray:
    """Points along a polyline, ``step`` [m] apart or closer."""
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        k = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        t = np.linspace(0.0, 1.0, k + 1)[1:, None]
        out.append(a + t * (b - a))
    return np.vstack(out)


def length(path: np.ndarray) -> float:
    """Length of a polyline [m]."""
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


def grid_length(
    obstacles: list[Obstacle], grow: float, s: np.ndarray, g: np.ndarray, lo: float, hi: float,
    cell: float,
) -> float:
    """Brute force: the shortest 8-connected grid path at least ``grow`` from the obstacles.

    From the free cell nearest ``s`` to the one nearest ``g``, plus the two end hops [m].
    """
    xs = np.arange(lo, hi + 1e-9, cell)
    nx = len(xs)
    xx, yy = np.meshgrid(xs, xs, indexing="ij")
    pts = np.column_stack([xx.ravel(), yy.ravel()])
    free = distance(obstacles, pts) >= grow
    idx = np.arange(nx * nx).reshape(nx, nx)
    rows, cols, w = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        a = idx[max(0, -dx): nx - max(0, dx), max(0, -dy): nx - max(0, dy)]
        b = idx[max(0, dx): nx - max(0, -dx) or None, max(0, dy): nx - max(0, -dy) or None]
        a, b = a.ravel(), b.ravel()
        ok = free[a] & free[b]
        rows.append(a[ok])
        cols.append(b[ok])
        w.append(np.full(int(ok.sum()), cell * math.hypot(dx, dy)))
    graph = sp.csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(nx * nx, nx * nx))

    def nearest(p: np.ndarray) -> int:
        d = np.linalg.norm(pts - p, axis=1) + np.where(free, 0.0, np.inf)
        return int(np.argmin(d))

    i, j = nearest(s), nearest(g)
    d = float(dijkstra(graph, directed=False, indices=i)[j])
    return d + float(np.linalg.norm(pts[i] - s) + np.linalg.norm(pts[j] - g))


@st.composite
def maps(draw: st.DrawFn) -> tuple[list[Obstacle], np.ndarray, np.ndarray]:
    """Random maps in a 20 m square: circles, boxes and L shapes, and a free start and goal."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    obstacles: list[Obstacle] = []
    for _ in range(draw(st.integers(1, 7))):
        c = rng.uniform(2.0, 18.0, 2)
        kind = rng.integers(0, 3)
        if kind == 0:
            obstacles.append(Circle(center=(float(c[0]), float(c[1])),
                                    radius=float(rng.uniform(0.2, 1.0))))
        elif kind == 1:
            w, h = rng.uniform(0.2, 4.0, 2)
            obstacles.append(box(c[0], c[1], c[0] + w, c[1] + h))
        else:
            a, t = rng.uniform(1.5, 4.0), 0.3
            obstacles.append(Polygon(vertices=(
                (c[0], c[1]), (c[0] + a, c[1]), (c[0] + a, c[1] + t), (c[0] + t, c[1] + t),
                (c[0] + t, c[1] + a), (c[0], c[1] + a))))
    s, g = rng.uniform(0.0, 20.0, 2), rng.uniform(0.0, 20.0, 2)
    return obstacles, s, g


GROW = (1.0, 0.3)  # (clearance, margin) of the property tests [m]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps())
def test_the_path_never_enters_an_inflated_obstacle(case: tuple) -> None:
    """Every point of the path keeps clearance + margin from every obstacle (exact distance)."""
    obstacles, s, g = case
    planner = TeamPlanner(obstacles, *GROW, sides=12)
    grow = sum(GROW)
    assume(bool(np.all(distance(obstacles, np.vstack([s, g])) > grow + 1e-3)))
    try:
        plan = planner.plan((s[0], s[1], 0.0), [(g[0], g[1], 1.0)])
    except PlanningError as exc:
        assert "no path" in str(exc)
        return
    np.testing.assert_allclose(plan.path[0], s)
    np.testing.assert_allclose(plan.path[-1], g)
    assert float(distance(obstacles, samples(plan.path)).min()) >= grow - 1e-6
    assert plan.length == pytest.approx(length(plan.path))
    assert plan.waypoints[-1] == pytest.approx((g[0], g[1], 1.0))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps())
def test_the_path_is_as_short_as_a_brute_force_grid_search(case: tuple) -> None:
    """No longer than the 8-connected grid path (0.1 m cells) by more than 10 %.

    It exists whenever the grid path does.
    """
    obstacles, s, g = case
    grow = sum(GROW)
    assume(bool(np.all(distance(obstacles, np.vstack([s, g])) > grow + 0.3)))
    grid = grid_length(obstacles, grow, s, g, -4.0, 24.0, 0.1)
    assume(math.isfinite(grid))
    # Circles and corners are circumscribed polygons: a grid path may squeeze past a little
    # closer, hence the 10 % (the grid's own detours are at most 8 %, 1 / cos 22.5 deg).
    plan = TeamPlanner(obstacles, *GROW, sides=16).plan((s[0], s[1], 0.0), [(g[0], g[1], 0.0)])
    assert plan.length <= 1.10 * grid + 0.2
    assert plan.length >= float(np.linalg.norm(g - s)) - 1e-9


def test_straight_line_free_gives_the_goal_itself() -> None:
    """A free straight line: the plan is the goal alone (the paper's run, unchanged)."""
    planner = TeamPlanner([Circle(center=(5.0, 6.0), radius=0.5)], 2.5, 0.5)
    plan = planner.plan((0.0, 0.0, 0.3), [(10.0, 0.0, 1.2)])
    assert plan.direct and plan.waypoints == ((10.0, 0.0, 1.2),)
    assert plan.path.tolist() == [[0.0, 0.0], [10.0, 0.0]]
    assert TeamPlanner([], 2.5, 0.5).plan((0, 0, 0), [(3, 4, 0)]).length == pytest.approx(5.0)


def test_a_wall_between_start_and_goal() -> None:
    """Around the nearer end of the wall; headings turn evenly, never beyond the goal's."""
    wall = [box(4.8, -3.0, 5.2, 5.0)]
    plan = TeamPlanner(wall, 2.5, 0.5).plan((0.0, 0.0, 0.0), [(10.0, 0.0, math.pi / 2)])
    assert not plan.direct and len(plan.waypoints) >= 2
    assert float(plan.path[:, 1].min()) < -3.0 - 2.9  # the lower end is the nearer one
    assert float(distance(wall, samples(plan.path)).min()) >= 3.0 - 1e-6
    th = [w[2] for w in plan.waypoints]
    assert all(0.0 <= a <= b + 1e-12 for a, b in itertools.pairwise(th))
    assert th[-1] == pytest.approx(math.pi / 2)


def test_a_u_shaped_trap() -> None:
    """A U open towards the start: the path goes around it, not into it."""
    u = [Polygon(vertices=((4, -3), (8, -3), (8, 3), (4, 3), (4, 2.6), (7.6, 2.6), (7.6, -2.6),
                           (4, -2.6)))]
    plan = TeamPlanner(u, 1.0, 0.3).plan((0.0, 0.0, 0.0), [(12.0, 0.0, 0.0)])
    assert float(np.abs(plan.path[:, 1]).max()) > 3.0 + 1.2  # around an arm of the U
    assert float(distance(u, samples(plan.path)).min()) >= 1.3 - 1e-6
    # Inside the trap, to a goal behind it: out through the mouth first, then around.
    out = TeamPlanner(u, 1.0, 0.3).plan((6.0, 0.0, 0.0), [(12.0, 0.0, 0.0)])
    assert float(out.path[:, 0].min()) < 4.0 - 1.2 and out.length > 2 * 2.0 + 6.0
    assert float(distance(u, samples(out.path)).min()) >= 1.3 - 1e-6
    assert TeamPlanner(u, 1.0, 0.3).plan((0.0, 0.0, 0.0), [(6.0, 0.0, 0.0)]).direct  # the mouth


def room(door: float) -> list[Obstacle]:
    """A 12 m square room around (0, 0), walls 0.3 m thick, a door of ``door`` [m] at x = -6."""
    half = door / 2.0
    return [
        box(-6.0, -6.0, 6.0, -5.7), box(-6.0, 5.7, 6.0, 6.0), box(5.7, -6.0, 6.0, 6.0),
        box(-6.0, -6.0, -5.7, -half), box(-6.0, half, -5.7, 6.0),
    ]


def test_a_door_the_team_fits_through_and_one_it_does_not() -> None:
    """A door wider than twice clearance + margin lets the team in; a narrower one does not."""
    clearance, margin = 1.0, 0.2
    wide = room(2 * (clearance + margin) / math.cos(math.pi / 16) + 0.2)
    plan = TeamPlanner(wide, clearance, margin).plan((-12.0, 0.0, 0.0), [(0.0, 0.0, 0.0)])
    assert plan.direct  # straight through the middle of the door
    assert float(distance(wide, samples(plan.path)).min()) >= clearance + margin - 1e-6
    narrow = room(2 * (clearance + margin) - 0.2)
    with pytest.raises(PlanningError, match="no path"):
        TeamPlanner(narrow, clearance, margin).plan((-12.0, 0.0, 0.0), [(0.0, 0.0, 0.0)])


def test_refused_starts_and_goals_name_the_reason() -> None:
    """Goals within safety.team, starts inside or touching an obstacle: refused.

    A start closer than safety.team - margin is not refused when its path leads away (issue 20).
    """
    planner = TeamPlanner([Circle(center=(5.0, 0.0), radius=0.5)], 2.0, 0.5)
    with pytest.raises(PlanningError, match=r"goal .* closer than 2\.00 m"):
        planner.plan((0.0, 0.0, 0.0), [(7.0, 0.0, 0.0)])
    away = planner.plan((6.5, 0.0, 0.0), [(12.0, 0.0, 0.0)])  # 1.0 m from it, going away
    assert away.direct and away.waypoints[-1][:2] == (12.0, 0.0)
    with pytest.raises(PlanningError, match=r"start .* too close to plan from"):
        planner.plan((5.505, 0.0, 0.0), [(12.0, 0.0, 0.0)])
    with pytest.raises(PlanningError, match="inside obstacle 0"):
        TeamPlanner([box(0, 0, 1, 1)], 1.0, 0.2).plan((0.5, 0.5, 0.0), [(5.0, 5.0, 0.0)])
    assert issubclass(PlanningError, ControlError)
    with pytest.raises(PlanningError, match="no goal"):
        planner.plan((0.0, 0.0, 0.0), [])


def test_a_start_in_the_margin_still_plans_outwards() -> None:
    """A fleet stopped at its safety distance (inside the margin) still gets a path.

    The path does not bring it closer to that obstacle.
    """
    wall = [box(4.8, -3.0, 5.2, 3.0)]
    start = np.array([4.8 - 2.2, 0.0])  # 2.2 m from the wall: within 2.0 + 0.5, beyond 2.0
    plan = TeamPlanner(wall, 2.0, 0.5).plan((start[0], start[1], 0.0), [(10.0, 0.0, 0.0)])
    assert float(distance(wall, samples(plan.path)).min()) >= 2.2 * math.cos(math.pi / 16) - 1e-6


def test_legs_and_waypoints_follow_each_requested_goal() -> None:
    """Several goals: one leg each, the waypoints of leg k end at goal k."""
    planner = TeamPlanner([box(4.8, -3.0, 5.2, 3.0)], 1.0, 0.3)
    goals = [(10.0, 0.0, 1.0), (10.0, 8.0, 2.0), (0.0, 0.0, -3.0)]
    plan = planner.plan((0.0, 0.0, 0.0), goals)
    assert isinstance(plan, Plan) and set(plan.legs) == {0, 1, 2}
    for k, goal in enumerate(goals):
        last = [w for w, leg in zip(plan.waypoints, plan.legs, strict=True) if leg == k][-1]
        assert last == pytest.approx(goal)
    d = plan.as_dict()
    assert d["path"][0] == [0.0, 0.0]
    assert d["waypoints"][-1][2] == pytest.approx(math.degrees(-3.0), abs=1e-3)
    assert d["length_m"] == pytest.approx(plan.length, abs=1e-3) and d["direct"] is False


def test_sensed_points_become_circles() -> None:
    """with_points adds a circle per point: a line of points across the way is a wall."""
    base = TeamPlanner([], 1.0, 0.2)
    assert base.plan((0, 0, 0), [(10, 0, 0)]).direct
    pts = np.column_stack([np.full(21, 5.0), np.linspace(-3.0, 3.0, 21)])
    plan = base.with_points(pts, 0.1).plan((0, 0, 0), [(10, 0, 0)])
    assert not plan.direct
    assert float(np.abs(plan.path[:, 1]).max()) > 3.0 + 1.2


def test_fifty_obstacles_plan_on_every_random_map() -> None:
    """Maps of 50 circles and boxes: a plan (or a clean "no path") on each, well inside 1 s.

    The timing itself is measured by ``tools/plan_bench.py`` (not asserted here).
    """
    rng = np.random.default_rng(7)
    for _ in range(3):
        obs: list[Obstacle] = []
        for _ in range(50):
            c = rng.uniform(0.0, 60.0, 2)
            if rng.uniform() < 0.5:
                obs.append(Circle(center=(float(c[0]), float(c[1])), radius=0.5))
            else:
                obs.append(box(c[0], c[1], c[0] + 1.0, c[1] + 2.0))
        planner = TeamPlanner(obs, 1.0, 0.3)
        for _ in range(3):
            s, g = rng.uniform(0.0, 60.0, 2), rng.uniform(0.0, 60.0, 2)
            if float(distance(obs, np.vstack([s, g])).min()) <= 1.3:
                continue
            try:
                plan = planner.plan((s[0], s[1], 0.0), [(g[0], g[1], 0.0)])
            except PlanningError:
                continue
            assert float(distance(obs, samples(plan.path, 0.05)).min()) >= 1.3 - 1e-6


@pytest.fixture(scope="module")
def wall_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimResult, Path]:
    """The wall run of docs/results.md (once for the module's tests) and its record."""
    rec = tmp_path_factory.mktemp("wall") / "wall.jsonl"
    return simulate(load_config(WALL), (14.0, -2.0, 0.0), duration=90, record=rec), rec


def test_a_team_sent_behind_a_wall_arrives_safely(
    tmp_path: Path, wall_run: tuple[SimResult, Path]
) -> None:
    """End to end in the simulator: around the wall to the goal, safely.

    The centroid never within safety.team of the wall, no robot within safety.individual;
    with ``planner: none`` the same run stalls.
    """
    cfg = load_config(WALL)
    r, rec = wall_run
    assert r.arrived, r.detail
    assert r.min_team_clearance >= cfg.safety.team
    assert min(r.min_clearance, r.min_clearance_centre) >= cfg.safety.individual
    assert r.plans and not r.plans[0]["direct"] and r.summary()["plan"] == r.plans[0]
    series = load_series(rec)  # fleetd plot draws the plan from the record
    assert len(series.plans) == 1 and series.plans[0].tolist() == r.plans[0]["path"]
    assert (plot_series(series, tmp_path)[0]).stat().st_size > 20_000
    off = simulate(override_config(cfg, ["planner=none"]), (14.0, -2.0, 0.0), duration=30)
    assert not off.arrived and off.stalled_s is not None and off.plans == []


def test_the_planned_run_passes_its_waypoints_at_speed(
    wall_run: tuple[SimResult, Path],
) -> None:
    """Around the wall without slowing at each waypoint (simulated time: deterministic).

    At its closest to each intermediate waypoint the centroid moves at >= 0.7 x the top speed
    (all wheels at full speed), and it arrives within t_S2 + length / top speed + the final
    approach of eq. 16 (from the distance where lambda_p * d is the top speed down to
    arrive_position) + 2 s. Slowing to each waypoint (the paper's law) took 36.2 s here.
    """
    cfg = load_config(WALL)
    r, _ = wall_run
    assert r.arrived and r.t_s2 is not None and r.t_arrive is not None
    top = cfg.robot.wheel_radius * cfg.robot.wheel_speed_max  # [m/s]
    wps = np.array([w[:2] for w in r.plans[0]["waypoints"]])
    assert len(wps) >= 3
    speed = np.linalg.norm(np.diff(r.centroid, axis=0), axis=1) / np.diff(r.t)
    for w in wps[:-1]:
        i = int(np.argmin(np.linalg.norm(r.centroid[1:] - w, axis=1)))
        assert speed[i] >= 0.7 * top, (w, speed[i])
    lam = cfg.gains.position
    approach = math.log(top / (lam * cfg.stages.arrive_position)) / lam
    assert r.t_arrive <= r.t_s2 + r.plans[0]["length_m"] / top + approach + 2.0


def test_the_simulator_refuses_a_goal_without_a_path() -> None:
    """A goal sealed off by walls is bad input for the simulator, with the planner's reason."""
    shape = [[1, 1], [1, -1], [-1, -1], [-1, 1]]
    cfg = make_config(
        shape, starts=poses_on_shape(make_config(shape), (-12.0, 0.0), 0.0),
        obstacles=[{"polygon": [list(v) for v in o.vertices]} for o in room(1.0)],
        safety={"team": 1.5, "individual": 0.4, "sensing_range": 4.0},
    )
    with pytest.raises(PlanningError, match="no path"):
        simulate(cfg, (0.0, 0.0, 0.0), duration=5)


def test_start_and_goal_both_in_the_margin_still_go_around() -> None:
    """Both ends in the margin band of the obstacle between them: no straight line through it."""
    obs = [Circle(center=(5.0, 0.0), radius=0.5)]
    plan = TeamPlanner(obs, 2.0, 1.0).plan((2.2, 0.0, 0.0), [(7.8, 0.0, 0.0)])
    assert not plan.direct
    assert float(distance(obs, samples(plan.path)).min()) >= 2.3 * math.cos(math.pi / 16) - 1e-6


def reference_length(planner: TeamPlanner, s: np.ndarray, g: np.ndarray) -> float:
    """Straightforward: Dijkstra on the full visibility graph (every pair checked) [m].

    For a start and goal outside every inflated polygon; inf when there is no path.
    """
    pts = np.vstack([planner.nodes, s, g])
    k = len(pts)
    i, j = np.triu_indices(k, 1)
    free = ~planner.blocked(pts[i], pts[j])
    w = np.linalg.norm(pts[j] - pts[i], axis=1)
    graph = sp.csr_matrix((w[free], (i[free], j[free])), shape=(k, k))
    return float(dijkstra(graph, directed=False, indices=k - 2)[k - 1])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps(), st.booleans())
def test_the_search_finds_the_reference_shortest_path(case: tuple, sensed: bool) -> None:
    """The reduced graph's A* finds the full visibility graph's shortest length (1e-9).

    On configured maps and on a replan's (with sensed points, 8-sided circles) alike.
    """
    obstacles, s, g = case
    planner = TeamPlanner(obstacles, *GROW, sides=12)
    if sensed:
        rng = np.random.default_rng(int(1e3 * s[0]))
        planner = planner.with_points(rng.uniform(2.0, 18.0, (6, 2)), 0.2)
    outside = sum(GROW) / math.cos(math.pi / 12) + 0.2 + 1e-3  # beyond every polygon
    assume(bool(np.all(distance(planner.obstacles, np.vstack([s, g])) > outside)))
    ref = reference_length(planner, s, g)
    try:
        plan = planner.plan((s[0], s[1], 0.0), [(g[0], g[1], 0.0)])
    except PlanningError as exc:
        assert "no path" in str(exc) and not math.isfinite(ref)
        return
    assert plan.length == pytest.approx(ref, rel=1e-9, abs=1e-9)
