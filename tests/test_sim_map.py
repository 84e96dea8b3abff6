"""``fleetd sim`` on the site's map: closed loops on a real map and on generated ones.

The real map is nav2_bringup's warehouse (config/maps, config/warehouse.yaml); the generated
ones are tests/maps.py's rooms, doors and mazes. Clearances are judged at every tick by
:class:`tests.maps.Judge`: the image read with Pillow alone and exact distances from the true
offset points and centroid to the blocked squares.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import load_config, parse_config
from fleetd.errors import ControlError
from fleetd.kinematics import offset_points
from fleetd.sim import SimResult, simulate
from tests import maps
from tests.conftest import ROOT, child_env

WAREHOUSE = ROOT / "config" / "warehouse.yaml"


def judged(result: SimResult, judge: maps.Judge, offsets: np.ndarray) -> tuple[float, float]:
    """Least exact distance of the centroid and of any offset point over every tick [m]."""
    poses = result.poses  # (T, n, 3)
    pts = np.stack([offset_points(p, offsets) for p in poses])  # (T, n, 2)
    cen = pts.mean(axis=1)
    return float(judge.distance(cen).min()), float(judge.distance(pts.reshape(-1, 2)).min())


def test_warehouse_route_between_aisles_arrives_with_its_clearances() -> None:
    """On nav2's warehouse map the fleet goes from one aisle to the next around a rack.

    ARRIVED, the centroid at least safety.team and every offset point safety.individual from any
    blocked cell at every tick.
    """
    cfg = load_config(WAREHOUSE)
    res = simulate(cfg, (2.04, -18.0, -np.pi / 2), duration=120.0)
    assert res.reason == "arrived", res.detail
    assert res.plans and not res.plans[0]["direct"]
    judge = maps.Judge(ROOT / "config" / "maps" / "warehouse.yaml")
    team, every = judged(res, judge, np.full(4, cfg.robot.offset))
    assert team >= cfg.safety.team, team
    assert every >= cfg.safety.individual, every
    # the route goes around the rack's end (north of y = -4.2 m), not through it
    assert res.centroid[:, 1].max() > -2.5


def test_a_goal_inside_a_rack_is_refused_naming_the_goal() -> None:
    """`fleetd sim` exits 2 with the goal in the reason (in a blocked cell of the warehouse)."""
    out = subprocess.run(
        [sys.executable, "-m", "fleetd", "sim", str(WAREHOUSE), "--goal", "-2", "-10", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=120, env=child_env(),
    )
    assert out.returncode == 2, out.stdout + out.stderr
    assert "goal (-2, -10)" in out.stderr and "warehouse.yaml" in out.stderr, out.stderr


@pytest.mark.parametrize(
    ("name", "make", "start", "goal"),
    [
        ("a narrow door and a wide one", lambda: maps.rooms(0.8, 3.6), (4.0, 3.0, 0.0),
         (20.0, 3.0, 0.0)),
        ("a maze", lambda: maps.maze(1, (4, 3)), (2.0, 2.0, 0.0), (14.0, 10.0, 1.5)),
    ],
    ids=["narrow-and-wide-door", "maze"],
)
def test_generated_maps_are_crossed_with_their_clearances(
    tmp_path: Path, name: str, make: Any, start: tuple[float, float, float],
    goal: tuple[float, float, float]
) -> None:
    """Through the wide door beside a narrow one, and through a maze: ARRIVED, clearances kept."""
    path = make().save(tmp_path)
    cfg = parse_config(maps.fleet(path, start))
    res = simulate(cfg, goal, duration=120.0)
    assert res.reason == "arrived", (name, res.detail)
    team, every = judged(res, maps.Judge(path), np.full(4, cfg.robot.offset))
    assert team >= cfg.safety.team, (name, team)
    assert every >= cfg.safety.individual, (name, every)
    assert res.min_team_clearance <= team + 1e-9  # the simulator's own figure, from below


def test_a_door_narrower_than_the_formation_refuses_the_goal(tmp_path: Path) -> None:
    """Only a 0.8 m door between the rooms (the formation is 1 m): the goal is refused."""
    path = maps.rooms(0.8).save(tmp_path)
    cfg = parse_config(maps.fleet(path, (4.0, 4.0, 0.0)))
    with pytest.raises(ControlError, match=r"no path to the goal \(20, 4\)"):
        simulate(cfg, (20.0, 4.0, 0.0))  # ControlError: exit 2 on the command line


def test_configured_obstacles_still_bind_beside_the_map(tmp_path: Path) -> None:
    """A circle of the config in an open room: planned around and sensed, kept at safety.team."""
    path = maps.Canvas(20, 10).border().save(tmp_path)
    data = maps.fleet(path, (3.0, 5.0, 0.0))
    data["obstacles"] = [{"circle": {"center": [10.0, 5.0], "radius": 0.5}}]
    res = simulate(parse_config(data), (17.0, 5.0, 0.0), duration=60.0)
    assert res.reason == "arrived", res.detail
    assert not res.plans[0]["direct"]
    assert float(np.hypot(*(res.centroid - [10.0, 5.0]).T).min()) - 0.5 >= 1.1
