"""The team's path on the site's map (fleetd/control/gridplan.py): clearance, length, refusals.

Clearances are judged by :class:`tests.maps.Judge` (the image read with Pillow alone, exact
distances to the blocked squares); lengths against an independent search: scipy's Dijkstra on
the map's own cells whose centres keep the clearance exactly, 16 moves per cell.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from fleetd.config import parse_config
from fleetd.control.gridplan import GridPlanner
from fleetd.control.planner import GoalCheck, TeamPlanner
from fleetd.errors import ControlError, PlanningError
from fleetd.geometry import Circle
from fleetd.gridmap import load
from tests import maps

SQUARE = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])
GRID_ERROR = 1.0 / math.cos(math.atan(0.5) / 2.0)
"""The most a 16-move grid path can be longer than the straight line it follows (1.0275)."""


def planner(path: Path, team: float = 1.1, margin: float = 0.3, individual: float = 0.3,
            shapes: list | None = None, shape: np.ndarray = SQUARE) -> GridPlanner:
    return GridPlanner(load(path), shapes or [], team, margin, individual, shape)


def length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum())


def densify(path: np.ndarray, step: float = 0.01) -> np.ndarray:
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(2, math.ceil(float(np.hypot(*(b - a))) / step) + 1)
        out.append(a + np.linspace(0.0, 1.0, n)[1:, None] * (b - a))
    return np.vstack(out)


def reference_length(judge: maps.Judge, start: np.ndarray, goal: np.ndarray,
                     clearance: float) -> float:
    """Shortest 16-move path over the cells whose centre keeps ``clearance`` exactly (Dijkstra)."""
    rows, cols = judge.blocked.shape
    rr, cc = np.mgrid[0:rows, 0:cols]
    centres = np.column_stack([judge.origin[0] + (cc.ravel() + 0.5) * judge.res,
                               judge.origin[1] + (rr.ravel() + 0.5) * judge.res])
    free = (judge.distance(centres) >= clearance).reshape(rows, cols)
    idx = np.arange(rows * cols).reshape(rows, cols)
    pad = np.zeros((rows + 4, cols + 4), dtype=bool)
    pad[2:-2, 2:-2] = free

    def at(dr: int, dc: int) -> np.ndarray:  # free[r + dr, c + dc] for every cell (r, c)
        return pad[2 + dr: 2 + dr + rows, 2 + dc: 2 + dc + cols]

    src, dst, w = [], [], []
    for dr, dc in [(0, 1), (1, 0), (1, 1), (1, -1), (1, 2), (2, 1), (1, -2), (2, -1)]:
        ok = free & at(dr, dc)
        if abs(dr) == 2:  # a knight move crosses two more cells
            ok &= at(1, 0) & at(1, dc)
        elif abs(dc) == 2:
            sc = 1 if dc > 0 else -1
            ok &= at(0, sc) & at(dr, sc)
        ia = idx[ok]
        ib = ia + dr * cols + dc
        src += [ia, ib]
        dst += [ib, ia]
        w += [np.full(len(ia), math.hypot(dr, dc) * judge.res)] * 2
    g = csr_matrix((np.concatenate(w), (np.concatenate(src), np.concatenate(dst))),
                   shape=(rows * cols, rows * cols))

    def cell(p: np.ndarray) -> int:
        c = int((p[0] - judge.origin[0]) / judge.res)
        r = int((p[1] - judge.origin[1]) / judge.res)
        return int(idx[r, c])

    a, b = cell(start), cell(goal)
    d = dijkstra(g, indices=a)[b]
    ends = float(np.hypot(*(start - centres[a])) + np.hypot(*(goal - centres[b])))
    return float(d + ends)


# -- clearance and length ---------------------------------------------------------------------


CASES = [
    ("rooms, one wide door", lambda: maps.rooms(4.0), (4.0, 9.0), (20.0, 10.0)),
    ("rooms, narrow door and a wide one", lambda: maps.rooms(0.8, 4.0), (3.0, 3.0), (21.0, 3.0)),
    ("maze 1", lambda: maps.maze(1), (2.0, 2.0), (18.0, 14.0)),
    ("maze 2", lambda: maps.maze(2), (2.0, 14.0), (18.0, 2.0)),
    ("maze 5", lambda: maps.maze(5, (6, 4)), (2.0, 2.0), (22.0, 2.0)),
    ("racks", lambda: maps.Canvas(20, 14).border().box(4, 4, 5, 14).box(9, 0, 10, 10)
     .box(14, 4, 15, 14), (2.0, 2.0), (18.0, 12.0)),
]


@pytest.mark.parametrize(("name", "make", "start", "goal"), CASES, ids=[c[0] for c in CASES])
def test_path_keeps_its_clearance_and_is_within_5_percent_of_the_shortest(
    tmp_path: Path, name: str, make: object, start: tuple[float, float],
    goal: tuple[float, float]
) -> None:
    """The path keeps team + margin and is within 5 % of the shortest at that clearance.

    Clearance: exact, every 1 cm of the path. Length: against Dijkstra's 16-move path over the
    cells that keep the clearance, divided by the most a grid path can be longer (2.75 %).
    """
    path_yaml = make().save(tmp_path)  # type: ignore[operator]
    pl = planner(path_yaml)
    judge = maps.Judge(path_yaml)
    s, g = np.array(start), np.array(goal)
    route = pl.path(s, g)
    assert np.allclose(route[0], s) and np.allclose(route[-1], g)
    clear = judge.distance(densify(route))
    assert clear.min() >= pl.grow - 1e-6, (name, clear.min())
    ref = reference_length(judge, s, g, pl.grow)
    print(f"{name}: {length(route):.3f} m, reference {ref:.3f} m, ratio {length(route) / ref:.4f}")
    # the true shortest is at least ref / GRID_ERROR: within 5 % of it
    assert length(route) <= 1.05 * ref / GRID_ERROR, (name, length(route), ref)


def test_offset_points_keep_individual_along_the_planned_headings(tmp_path: Path) -> None:
    """A formation wider than safety.team leaves room for keeps safety.individual anyway.

    The formation's radius is planned for: every offset point at any heading keeps its distance.
    """
    path_yaml = maps.rooms(6.0).save(tmp_path)
    wide = np.array([[1.6, 0.0], [-1.6, 0.0], [0.0, 0.4]])  # radius 1.6 m > team - individual
    pl = planner(path_yaml, team=1.0, margin=0.2, individual=0.3, shape=wide - wide.mean(0))
    assert pl.grow == pytest.approx(pl.radius + 0.3)
    plan = pl.plan((4.0, 8.0, 0.0), [(20.0, 8.0, math.pi / 2)])
    judge = maps.Judge(path_yaml)
    pts = densify(plan.path, 0.05)
    # any heading: every offset point stays within the formation's radius of the centroid
    for th in np.linspace(-math.pi, math.pi, 13):
        cs, sn = math.cos(th), math.sin(th)
        off = (wide - wide.mean(0)) @ np.array([[cs, sn], [-sn, cs]])
        for o in off:
            assert judge.distance(pts + o).min() >= 0.3 - 1e-6


# -- refusals ---------------------------------------------------------------------------------


def test_a_goal_in_a_blocked_cell_or_too_close_is_refused_naming_it(tmp_path: Path) -> None:
    """A goal in a wall, within safety.team of one, or outside the map: PlanningError naming it."""
    pl = planner(maps.rooms(4.0).save(tmp_path))
    for goal, words in (((12.0, 10.0), "lies in a blocked cell"),
                        ((11.0, 10.0), "closer than safety.team"),
                        ((30.0, 5.0), "outside the map")):
        with pytest.raises(PlanningError) as err:
            pl.plan((4.0, 8.0, 0.0), [(*goal, 0.0)])
        msg = str(err.value)
        assert msg.startswith(f"goal ({goal[0]:g}, {goal[1]:g})") and words in msg, msg
    with pytest.raises(PlanningError, match=r"^waypoint 1 \(12, 10\) lies in a blocked cell"):
        pl.plan((4.0, 8.0, 0.0), [(6.0, 8.0, 0.0), (12.0, 10.0, 0.0)])


def test_a_door_narrower_than_the_formation_is_not_planned_through(tmp_path: Path) -> None:
    """Through a 0.8 m door (the formation is 1 m wide): no path; with a 4 m door: that one."""
    narrow = planner(maps.rooms(0.8).save(tmp_path))
    with pytest.raises(PlanningError, match=r"^no path to the goal \(20, 4\)"):
        narrow.path((4.0, 4.0), (20.0, 4.0))
    sub = tmp_path / "two"
    sub.mkdir()
    both = planner(maps.rooms(0.8, 4.0).save(sub))
    route = both.path((4.0, 4.0), (20.0, 4.0))
    at_wall = route[np.argmin(np.abs(route[:, 0] - 12.0))]
    crossing = densify(route)
    y_at_12 = crossing[np.argmin(np.abs(crossing[:, 0] - 12.0)), 1]
    assert 7.5 <= y_at_12 <= 11.5, (y_at_12, at_wall)  # through the second door (9.5 +- 2)


def test_where_the_formation_does_not_fit_the_goal_is_refused(tmp_path: Path) -> None:
    """A goal whose centroid is clear but whose formation (at its heading) hits a wall."""
    path_yaml = maps.Canvas(10, 10).border().save(tmp_path)
    long = np.array([[2.0, 0.0], [-2.0, 0.0], [0.0, 0.2]])
    check = GoalCheck(load(path_yaml), 1.0, 0.3, long - long.mean(0))
    check.check([(5.0, 1.6, 0.0)])  # along the wall: fits
    with pytest.raises(ControlError, match=r"^goal \(5, 1.6\): the formation does not fit"):
        check.check([(5.0, 1.6, math.pi / 2)])  # across it: an offset point in the wall
    with pytest.raises(ValueError, match=r"^waypoint 0 \(5, 1.6\): the formation"):
        check.check([(5.0, 1.6, math.pi / 2), (5.0, 5.0, 0.0)], ValueError)
    GoalCheck(None, 1.0, 0.3, long).check([(5.0, 1.6, math.pi / 2)])  # no map: nothing


def test_start_in_the_margin_band_plans_and_too_close_is_refused(tmp_path: Path) -> None:
    """A fleet at rest at safety.team from a wall can replan; nearer than team - margin not."""
    pl = planner(maps.rooms(4.0).save(tmp_path))
    route = pl.path((4.0, 1.2 + 0.2), (8.0, 8.0))  # 1.2 m from the bottom wall (team 1.1)
    judge = maps.Judge(tmp_path / "site.yaml")
    clear = judge.distance(densify(route))
    assert clear.min() >= judge.distance(route[:1])[0] - pl.h * math.sqrt(2) - 1e-6
    with pytest.raises(PlanningError, match=r"^the start \(4, 0.9\) is .* closer than 0.80 m"):
        pl.path((4.0, 0.9), (8.0, 8.0))


# -- the rest of the interface ----------------------------------------------------------------


def test_free_straight_line_is_the_goal_alone(tmp_path: Path) -> None:
    """When the straight line keeps its clearance the plan is the goal itself (direct)."""
    pl = planner(maps.rooms(4.0).save(tmp_path))
    plan = pl.plan((3.0, 6.0, 0.0), [(9.0, 7.0, 0.5)])
    assert plan.direct and plan.waypoints == ((9.0, 7.0, 0.5),)


def test_configured_obstacles_beside_the_map_are_planned_around(tmp_path: Path) -> None:
    """A circle of the config inside a room is kept at team + margin too."""
    path_yaml = maps.Canvas(20, 10).border().save(tmp_path)
    circle = Circle(center=(10.0, 5.0), radius=0.5)
    pl = planner(path_yaml, shapes=[circle])
    route = pl.path((3.0, 5.0), (17.0, 5.0))
    assert len(route) > 2
    pts = densify(route)
    assert np.hypot(*(pts - circle.center).T).min() - 0.5 >= pl.grow - 1e-6
    assert maps.Judge(path_yaml).distance(pts).min() >= pl.grow - 1e-6


def test_a_replan_adds_the_sensed_points(tmp_path: Path) -> None:
    """with_points: sensed points across the straight line make the path go around them."""
    path_yaml = maps.Canvas(20, 12).border().save(tmp_path)
    pl = planner(path_yaml)
    assert len(pl.path((3.0, 6.0), (17.0, 6.0))) == 2
    wall = np.column_stack([np.full(9, 10.0), np.linspace(4.0, 8.0, 9)])
    re = pl.with_points(wall, 0.1)
    route = re.path((3.0, 6.0), (17.0, 6.0))
    pts = densify(route)
    assert len(route) > 2
    assert np.hypot(*(pts[:, None, :] - wall[None]).transpose(2, 0, 1)).min() - 0.1 >= \
        re.grow - 1e-6
    assert len(pl.path((3.0, 6.0), (17.0, 6.0))) == 2  # the planner itself is unchanged


def test_from_config_plans_on_the_map_and_without_one_as_before(tmp_path: Path) -> None:
    """TeamPlanner.from_config: a GridPlanner with a map, the visibility planner without."""
    path_yaml = maps.rooms(4.0).save(tmp_path)
    data = maps.fleet(path_yaml, (4.0, 8.0, 0.0))
    on_map = TeamPlanner.from_config(parse_config(data))
    assert isinstance(on_map, GridPlanner)
    assert on_map.grow == pytest.approx(1.1 + 0.3)
    data.pop("map")
    assert isinstance(TeamPlanner.from_config(parse_config(data)), TeamPlanner)
