"""The daemon on the site's map (issue 21): goals the map refuses, plans on it, its cells sensed.

A daemon in a thread with in-process fake robots over loopback Zenoh (tests/test_daemon.py's
harness), on a generated map of two rooms (tests/maps.py).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from fleetd.config import parse_config
from tests import maps
from tests.conftest import wait_for
from tests.test_daemon import Harness, harness  # noqa: F401  (the fixture)


@pytest.mark.parametrize("planner", ["visibility", "none"])
def test_a_goal_in_a_wall_is_rejected_naming_the_goal(
    harness: Callable[..., Harness], tmp_path: Path, planner: str  # noqa: F811
) -> None:
    """last_rejected names the goal and the map; the fleet stays IDLE (with or without planner)."""
    path = maps.rooms(3.0, 3.0).save(tmp_path)
    h = harness(parse_config(maps.fleet(path, (4.0, 4.0, 0.0), planner=planner)))
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps({"x": 12.0, "y": 7.0, "theta_deg": 0.0}))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 5.0, what="last_rejected")
    reason = st["last_rejected"]["reason"]
    assert reason.startswith("goal (12, 7) lies in a blocked cell of the map"), reason
    assert str(path) in reason
    assert st["goal"] is None and st["stage"] == "IDLE"
    assert st["counters"]["rejected_goals"] == 1


def test_a_goal_beyond_the_door_is_planned_and_the_walls_are_sensed(
    harness: Callable[..., Harness], tmp_path: Path  # noqa: F811
) -> None:
    """The plan goes through the door; the map's cells are among each tick's obstacle points."""
    path = maps.rooms(3.6).save(tmp_path)  # the door: y in [2.2, 5.8] at x = 12
    h = harness(parse_config(maps.fleet(path, (4.0, 2.5, 0.0))))
    first = h.wait_stage("IDLE")
    assert first["obstacle_points"]["known"] > 0 and first["obstacle_points"]["sensed"] == 0
    h.put(h.keys.goal, json.dumps({"x": 20.0, "y": 9.0, "theta_deg": 90.0}))
    st = wait_for(lambda: (s := h.status())["plan"]["status"] == "planned" and s, 10.0,
                  what="a plan")
    route = np.asarray(st["plan"]["path"])
    assert route[-1].tolist() == [20.0, 9.0] and len(route) >= 3
    k = int(np.flatnonzero(route[:, 0] >= 12.0)[0])  # the leg across the wall
    a, b = route[k - 1], route[k]
    y_at_wall = a[1] + (12.0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    assert 2.2 + 1.4 - 0.01 <= y_at_wall <= 5.8 - 1.4 + 0.01, y_at_wall  # the door, clear
    assert st["goal"]["x"] == 20.0
    h.wait_stage(("S1", "S2"), 10.0)


def test_the_demos_copy_of_a_config_keeps_its_map(tmp_path: Path) -> None:
    """The demo writes the config elsewhere: the map's relative path is made absolute."""
    import yaml

    from fleetd.config import load_config
    from fleetd.demo import loopback_config
    from tests.conftest import ROOT

    data = loopback_config(ROOT / "config" / "warehouse.yaml", 7999)
    assert data["map"] == {"file": str(ROOT / "config" / "maps" / "warehouse.yaml"),
                           "unknown": "obstacle"}
    copy = tmp_path / "fleet.yaml"
    copy.write_text(yaml.safe_dump(data))
    cfg = load_config(copy)
    assert cfg.map is not None and cfg.map.file == data["map"]["file"]


def test_goal_planning_plans_on_the_map_and_replans_with_sensed_points(tmp_path: Path) -> None:
    """The daemon's planning adapter plans on the grid, and its stall replan adds sensed points.

    A goal beyond the lower door is straight ahead; once sensed points shut that door, the
    replan goes through the upper one.
    """
    from fleetd.runtime.daemon import Measure
    from fleetd.runtime.planning import GoalPlanning

    path = maps.rooms(3.6, 3.6).save(tmp_path)  # doors at y = 4 and y = 9.5
    cfg = parse_config(maps.fleet(path, (4.0, 4.0, 0.0)))
    gp = GoalPlanning(cfg, Measure(cfg))
    try:
        assert gp.request_goal([(20.0, 4.0, 0.0)], cfg.start_poses(), {}) is None  # on the worker
        assert gp.worker is not None and gp.worker.wait(30.0)
        planned = gp.poll()
        view = gp.view()
        assert planned is not None and planned.waypoints == [(20.0, 4.0, 0.0)]
        assert view is not None and view["status"] == "direct"
        stalled = type("R", (), {"stalled_s": 10.0, "centroid": np.array([9.0, 4.0]),
                                 "heading": 0.0})()
        door = np.column_stack([np.full(12, 12.0), np.linspace(2.2, 5.8, 12)])  # low door shut
        assert gp.on_tick(stalled, door, 0) is True
        assert gp.worker.wait(30.0)
        again = gp.poll()
        view = gp.view()
    finally:
        gp.close()
    assert again is not None and again.waypoints is not None
    assert again.waypoints[-1] == (20.0, 4.0, 0.0) and len(again.waypoints) >= 2
    assert view is not None and view["replans"] == 1 and view["sensed_obstacles"] > 0
    route = np.asarray(view["path"])
    k = int(np.flatnonzero(route[:, 0] >= 12.0)[0])
    a, b = route[k - 1], route[k]
    y_at_wall = a[1] + (12.0 - a[0]) / (b[0] - a[0]) * (b[1] - a[1])
    assert 7.7 <= y_at_wall <= 11.3, y_at_wall  # through the upper door
