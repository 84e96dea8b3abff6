"""The map's obstacles bind on backends that sense nothing (issue 11, point 1).

A fleet of real processes whose fake drivers publish no obstacle points (``fake.lidar: false``,
a stand-in for CAN or serial robots) is sent between two configured obstacles, one of them right
on the straight line to the goal. The daemon adds the configured shapes' closest points every
tick, so the robots' true poses (from the drivers' own records) never come within
``safety.individual`` of an obstacle, nor their centroid within ``safety.team``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fleetd.geometry import clearance
from fleetd.kinematics import offset_points
from tests.conftest import wait_for
from tests.faults.conftest import RUN_S, Fleet, assert_arrived, is_zero

GOAL = {"x": 11.0, "y": -2.0, "theta_deg": 0.0}
OBSTACLES = [
    {"circle": {"center": [7.0, -1.0], "radius": 0.4}},  # 1 m from the straight path
    {"polygon": [[5.0, -8.5], [9.0, -8.5], [9.0, -7.5], [5.0, -7.5]]},  # the corridor's floor
]
TOLERANCE = 0.01
"""What one 20 ms tick and the record's sampling may show beyond the barrier [m]."""


def test_configured_obstacles_bind_when_drivers_sense_nothing(
    make_fleet: Callable[..., Fleet],
) -> None:
    """No robot within safety.individual of an obstacle, the centroid never within safety.team."""
    # planner none: the planner would route around the circle with its margin, and this test
    # is about the controller's rows binding on the known obstacles
    fleet = make_fleet(
        {"obstacles": OBSTACLES, "fake": {"lidar": False}, "planner": "none"}, one_process=True
    )
    st0 = fleet.start()
    assert all(not r["dropped"] for r in st0["robots"].values())
    fleet.put(fleet.keys.goal, '{"x": 11, "y": -2, "theta_deg": 0}')
    st = fleet.wait_stage("ARRIVED", RUN_S)
    assert st["obstacle_points"] is None or st["obstacle_points"]["sensed"] == 0
    # ARRIVED is in the status a tick before every driver has applied its zero command
    wait_for(
        lambda: all(is_zero(tr.applied[-1]) for tr in fleet.tracks().values()), 10.0,
        what="every robot's wheels at zero after ARRIVED",
    )
    assert_arrived(fleet, GOAL)
    cfg = fleet.cfg
    shapes = cfg.obstacle_shapes()
    tracks = fleet.tracks()
    ids = cfg.robot_ids()
    t0 = max(float(tracks[r].t[0]) for r in ids)
    t1 = min(float(tracks[r].t[-1]) for r in ids)
    offsets = np.array([cfg.robot_params(i).offset for i in range(len(ids))])
    least_robot = least_team = np.inf
    for when in np.arange(t0, t1, 0.02):
        poses = [tracks[r].at(float(when)) for r in ids]
        if any(p is None for p in poses):
            continue
        p = np.array(poses)
        pts = offset_points(p, offsets)
        least_robot = min(least_robot, *(clearance(shapes, q) for q in [*pts, *p[:, :2]]))
        least_team = min(least_team, clearance(shapes, pts.mean(axis=0)))
    # the circle lies on the straight line: without the known obstacles the centroid passes
    # 0.6 m from it; with them the team row binds
    assert least_team >= cfg.safety.team - TOLERANCE, least_team
    assert least_team < cfg.safety.team + 0.3, least_team  # it did bind: a real test
    assert least_robot >= cfg.safety.individual, least_robot
    ticks = fleet.daemon_ticks()
    moving = [t for t in ticks if t["stage"] in ("S1", "S2")]
    assert moving and max(t["obstacle_points"]["known"] for t in moving) > 0
