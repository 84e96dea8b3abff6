"""A team of stand-in ROS 2 robots driven by ``fleetd run`` and ``fleet-driver --backend ros2``.

The robots' side is an in-process router (their ``rmw_zenohd``, or the bridges' router) with four
stand-in robots (``tests/ros2_robot.py``), each starting its odometry at its own origin; the
fleet's side is a ``fleetd router`` process, the daemon and four driver processes, each driver
a client of both routers. A goal put with the zenoh CLI must bring the team to ARRIVED with the
robots' true centroid (world = config ``start`` composed with odometry) within 0.1 m, also when
one robot's odometry restarts at zero mid-carry (its base node restarted: issue 20.1), with the
true formation error below 0.25 m after the restart.
"""

from __future__ import annotations

import itertools
import json
import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from fleetd.config import load_config
from fleetd.runtime.daemon import Measure
from tests.conftest import Loopback, Procs, config_data, wait_for, wait_stage_cli, zenoh_cli
from tests.ros2_robot import StandInRobot, parse_attachment, world
from tests.zenoh_util import client_conf, free_port

IDS = ["r1", "r2", "r3", "r4"]
GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}  # ~2 m from the start: a quick run
GOAL2 = {"x": 6.0, "y": -2.0, "theta_deg": 0.0}


@pytest.mark.parametrize(
    "transport",
    # the bridge run is slow-marked (19 s): its keys and payloads are tested in test_ros2_backend
    ["rmw_zenoh", pytest.param("bridge", marks=pytest.mark.slow)],
)
def test_ros2_team_reaches_a_goal_from_the_zenoh_cli(
    transport: str, procs: Procs, loopback: Loopback, tmp_path: Path
) -> None:
    """ARRIVED through an odometry restart, centroid within 0.1 m; exact keys; SIGINT -> zero."""
    port = free_port()
    bridge_ns = "site_a" if transport == "bridge" else None
    ros2: dict[str, Any] = {"transport": transport, "connect": [loopback.endpoint]}
    if bridge_ns:
        ros2["bridge_namespace"] = bridge_ns
    data = config_data(port, {"ros2": ros2, "driver": {"backend": "ros2"}})
    for i, r in enumerate(data["robots"]):
        r["ros2"] = {"namespace": f"a200_000{i}"}  # a Clearpath serial number each
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    config = load_config(cfg)

    robots = [
        StandInRobot(
            client_conf(loopback.port), f"a200_000{i}", transport=transport, bridge_ns=bridge_ns
        )
        for i in range(len(IDS))
    ]
    try:
        procs.router(port)
        for rid in IDS:
            procs.driver(cfg, rid, "--backend", "ros2")
        procs.daemon(cfg)
        starts = [r.start.as_tuple() for r in config.robots if r.start is not None]
        measure = Measure(config)

        def true_poses() -> np.ndarray:
            pairs = zip(starts, robots, strict=True)
            return np.array([world(s, rb.true_pose()) for s, rb in pairs])

        with zenoh.open(client_conf(port)) as op:
            wait_stage_cli(op, port, "IDLE", 60.0)
            put = zenoh_cli(port, "put", "-k", "fleet/demo/goal", "-v", json.dumps(GOAL))
            assert put.returncode == 0, put.stderr
            # issue 20.1: robot r3's base node restarts mid-carry, its odometry back at zero; the
            # driver re-anchors and the team carries on in formation (the true poses say so)
            p0 = true_poses()[2, :2]
            wait_for(
                lambda: np.linalg.norm(true_poses()[2, :2] - p0) > 0.3,
                60.0,
                interval=0.05,
                what="robot r3 under way",
            )
            robots[2].restart_odometry()
            worst = [0.0]
            done = threading.Event()

            def watch_formation() -> None:
                while not done.wait(0.02):
                    m = measure(true_poses())
                    if m is not None:
                        worst[0] = max(worst[0], float(np.max(np.abs(m[0]))))

            watcher = threading.Thread(target=watch_formation, daemon=True)
            watcher.start()
            try:
                final = wait_stage_cli(op, port, "ARRIVED", 90.0)
            finally:
                done.set()
                watcher.join(2.0)
        assert final["goal"] == GOAL
        assert robots[2].restarts == 1
        assert worst[0] < 0.25, f"true formation error after the odometry restart: {worst[0]:.3f} m"

        # the team's centroid is the centroid of the controlled (offset) points, eq. 4
        poses = true_poses()
        off = config.robot.offset
        pts = poses[:, :2] + off * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
        assert np.linalg.norm(pts.mean(axis=0) - [GOAL["x"], GOAL["y"]]) <= 0.1
        assert final["distance_to_goal"] <= 0.1

        for i, rb in enumerate(robots):
            cmds = rb.commands()
            assert len(cmds) > 50 and any(abs(c.v) > 0.05 for c in cmds)
            ns = f"a200_000{i}"
            if transport == "rmw_zenoh":
                assert {c.key for c in cmds} == {
                    f"0/{ns}/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
                    "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
                }
                assert all(c.attachment is not None and len(c.attachment) == 33 for c in cmds)
                seqs = [c.seq for c in cmds]
                assert all(b > a for a, b in itertools.pairwise(seqs))
                gids = {parse_attachment(c.attachment)[2] for c in cmds if c.attachment}
                assert len(gids) == 1
            else:
                assert {c.key for c in cmds} == {f"{bridge_ns}/{ns}/cmd_vel"}
                assert all(c.attachment is None for c in cmds)
            assert rb.dropped == 0

        # SIGINT one driver while the team moves to a second goal: its last command is zero
        put = zenoh_cli(port, "put", "-k", "fleet/demo/goal", "-v", json.dumps(GOAL2))
        assert put.returncode == 0, put.stderr
        wait_for(
            lambda: abs(robots[0].commands()[-1].v) > 0.02,
            60.0,
            interval=0.1,
            what="robot r1 moving to the second goal",
        )
        drv = next(p for p in procs.procs if p.name == "driver-r1")
        assert drv.stop(signal.SIGINT, timeout=10.0) == 0, drv.output()[-2000:]
        # the driver's last put may still be in flight: no command comes after it
        last = wait_for(
            lambda: (c := robots[0].commands()[-1]) and (c.v, c.omega) == (0.0, 0.0) and c,
            10.0,
            what="a zero last command",
        )
        assert robots[0].commands()[-1] is last
    finally:
        procs.stop_all()
        for rb in robots:
            rb.close()
