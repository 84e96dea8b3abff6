"""Every lidar dies on the way to an obstacle that no map shows (issue 20, point 2, end to end).

A fleet of real processes drives towards a pallet in the aisle that only the fake lidars see: the
daemon knows no obstacle (``sensing.known_obstacles: false``, ``planner: none``), so the drivers'
points are the only thing that keeps the team away from it. Every lidar goes silent once its
robot has driven ``LIDAR_FAILS_AFTER_M`` (``fleet-driver --lidar-fail-after-m``). The drivers then
publish no points and say ``sensor_stale``; the daemon holds the fleet with a reason naming the
robot and its sensor, long before the team could reach the pallet. The truth is the fake
drivers' own records: the true centroid never comes within ``safety.team`` of the pallet.
"""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np

from fleetd.geometry import clearance
from fleetd.kinematics import offset_points
from tests.conftest import wait_for
from tests.faults.conftest import RUN_S, Fleet, is_zero

PALLET = {"circle": {"center": [8.5, -2.0], "radius": 0.3}}
"""On the straight line from the start (centroid near (2.5, -2)) to the goal [m]."""
GOAL = {"x": 14.0, "y": -2.0, "theta_deg": 0.0}
LIDAR_FAILS_AFTER_M = 0.8
"""Each robot's lidar goes silent after it has driven this far [m]."""
TOLERANCE = 0.01
"""What one tick and the record's sampling may show beyond the barrier [m]."""


def test_dead_lidars_hold_the_fleet_before_an_unmapped_obstacle(
    make_fleet: Callable[..., Fleet],
) -> None:
    """Lidars die mid-run: HOLD naming the sensor; the centroid never within safety.team."""
    ids = ["r1", "r2", "r3", "r4"]
    fleet = make_fleet(
        {
            "obstacles": [PALLET],
            "sensing": {"known_obstacles": False},
            "planner": "none",
        },
        driver_args={r: ["--lidar-fail-after-m", str(LIDAR_FAILS_AFTER_M)] for r in ids},
        one_process=True,  # the same option for every robot: one fleet-driver --all
    )
    fleet.start()
    fleet.put(fleet.keys.goal, json.dumps(GOAL))
    fleet.wait_stage(("S1", "S2"), RUN_S)
    st = fleet.wait_status(
        lambda s: s["stage"] == "HOLD" and "a silent sensor is not free space" in s["reason"],
        RUN_S,
        "a HOLD naming a silent sensor",
    )
    assert "fake lidar" in st["reason"], st["reason"]
    fleet.wait_status(
        lambda s: s["stage"] == "HOLD"
        and any((v.get("sensor") or {}).get("stale") for v in s["robots"].values()),
        10.0,
        "a robot whose status says its sensor is stale",
    )
    # the drivers apply the zero commands of the HOLD
    wait_for(
        lambda: all(is_zero(tr.applied[-1]) for tr in fleet.tracks().values()),
        10.0,
        what="every robot's wheels at zero in the HOLD",
    )
    tracks = fleet.tracks()
    cfg = fleet.cfg
    offsets = np.array([cfg.robot_params(i).offset for i in range(len(ids))])
    shapes = cfg.obstacle_shapes()
    travelled = max(
        float(np.sum(np.linalg.norm(np.diff(tracks[r].pose[:, :2], axis=0), axis=1))) for r in ids
    )
    assert travelled >= LIDAR_FAILS_AFTER_M, travelled  # it did drive until the lidars died
    t0 = max(float(tracks[r].t[0]) for r in ids)
    t1 = min(float(tracks[r].t[-1]) for r in ids)
    least_team = np.inf
    for when in np.arange(t0, t1, 0.02):
        poses = [tracks[r].at(float(when)) for r in ids]
        if any(p is None for p in poses):
            continue
        centroid = offset_points(np.array(poses), offsets).mean(axis=0)
        least_team = min(least_team, clearance(shapes, centroid))
    assert least_team >= cfg.safety.team - TOLERANCE, least_team
