"""Dense scans stay within the tick (issue 11, point 2): a load test on real processes, slow.

A fleet of real processes (router, daemon, the four fake drivers without a lidar in one
``fleet-driver --all`` process) is driven past two obstacles while a sensor process (here a
thread of the test process, on its own Zenoh session) publishes each robot's 1000-point scan at
10 Hz on ``robot/<id>/obstacles``: the boundaries of the configured obstacles sampled every 2 cm,
padded with clutter beyond the sensing range. The daemon reduces the points before they become
QP rows: the control step's p99 below the period, no more late ticks than a run on the known
obstacles alone in the same test, and the same clearances.

``pytest -m slow tests/faults/test_dense_scans.py`` (``make test-slow``) prints the figures.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import zenoh

from fleetd.geometry import Circle, Obstacle, clearance
from fleetd.kinematics import offset_points
from fleetd.runtime import keys as K
from tests.faults.conftest import RUN_S, Fleet
from tests.zenoh_util import client_conf

POINTS = 1000
"""Obstacle points per robot and message."""
SCAN_HZ = 10.0
OBSTACLES = [
    {"circle": {"center": [7.0, -1.0], "radius": 0.4}},
    {"polygon": [[5.0, -8.5], [9.0, -8.5], [9.0, -7.5], [5.0, -7.5]]},
]
GOAL = '{"x": 11, "y": -2, "theta_deg": 0}'


def boundary(shapes: list[Obstacle], step: float) -> np.ndarray:
    """Boundary samples of every shape every ``step`` [m]."""
    out = []
    for o in shapes:
        if isinstance(o, Circle):
            a = np.linspace(0, 2 * math.pi, max(8, int(2 * math.pi * o.radius / step)))
            cx, cy = o.center
            out.append(np.c_[cx + o.radius * np.cos(a), cy + o.radius * np.sin(a)])
        else:
            v = np.asarray(o.vertices)
            for a0, b0 in zip(v, np.roll(v, -1, axis=0), strict=True):
                t = np.linspace(0, 1, max(2, int(np.linalg.norm(b0 - a0) / step)))[:, None]
                out.append(a0 + t * (b0 - a0))
    return np.vstack(out)


class Scanner:
    """A sensor process: each robot's dense scan at 10 Hz, around its latest published pose."""

    def __init__(self, fleet: Fleet) -> None:
        self.keys = fleet.keys
        self.ids = fleet.cfg.robot_ids()
        self.wall = boundary(fleet.cfg.obstacle_shapes(), 0.02)
        self.poses: dict[str, tuple[float, float]] = {}
        self.session = zenoh.open(client_conf(fleet.port))
        self.sub = self.session.declare_subscriber(self.keys.robot_wildcard("pose"), self._on)
        self.stop_ev = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on(self, sample: zenoh.Sample) -> None:
        msg = K.parse(K.PoseMsg, sample.payload.to_bytes())
        self.poses[str(self.keys.robot_id_of(str(sample.key_expr)))] = (msg.x, msg.y)

    def _run(self) -> None:
        rng = np.random.default_rng(1)
        pubs = {r: self.session.declare_publisher(self.keys.obstacles(r)) for r in self.ids}
        seq = 0
        while not self.stop_ev.wait(1.0 / SCAN_HZ):
            seq += 1
            for rid in self.ids:
                if rid not in self.poses:
                    continue
                c = np.asarray(self.poses[rid])
                near = self.wall[np.linalg.norm(self.wall - c, axis=1) <= 6.0][:POINTS]
                far = c + 9.0 + rng.uniform(0, 5, size=(POINTS - len(near), 2))  # out of range
                pts = np.vstack([near, far]).round(4).tolist()
                pubs[rid].put(json.dumps({"t": time.time(), "seq": seq, "points": pts}))
                self.sent += 1

    def close(self) -> None:
        self.stop_ev.set()
        self.thread.join(2)
        self.session.close()


def run(make: Callable[..., Fleet], dense: bool) -> tuple[dict[str, Any], float, float]:
    """One run to the goal; returns the final status and the least robot / team clearances."""
    over = {"obstacles": OBSTACLES, "fake": {"lidar": False}, "planner": "none"}
    fleet = make(over, name=f"dense-{dense}", one_process=True)
    fleet.start()
    scanner = Scanner(fleet) if dense else None
    try:
        fleet.put(fleet.keys.goal, GOAL)
        st = fleet.wait_stage("ARRIVED", RUN_S)
    finally:
        if scanner is not None:
            scanner.close()
    cfg = fleet.cfg
    shapes = cfg.obstacle_shapes()
    off = np.array([cfg.robot_params(i).offset for i in range(len(cfg.robots))])
    robot = team = math.inf
    for t in fleet.daemon_ticks():
        p = np.asarray(t["poses"], dtype=float)
        if t["stage"] not in ("S1", "S2") or not np.isfinite(p).all():
            continue
        pts = offset_points(p, off)
        robot = min(robot, *(clearance(shapes, q) for q in pts))
        team = min(team, clearance(shapes, pts.mean(axis=0)))
    fleet.close()
    return st, robot, team


@pytest.mark.slow
def test_dense_scans_are_reduced_within_the_tick_with_the_same_avoidance(
    make_fleet: Callable[..., Fleet],
) -> None:
    """4 x 1000 points at 10 Hz against the known obstacles alone, in the same run.

    The reduction keeps the control step's p99 below the period and adds no late ticks beyond
    the machine's own (the run on the known obstacles alone is the baseline: on a shared 2-core
    machine the absolute count of late ticks is the machine's, not the daemon's); the clearances
    are those of the baseline.
    """
    base, robot0, team0 = run(make_fleet, dense=False)
    st, robot, team = run(make_fleet, dense=True)

    def figures(s: dict[str, Any]) -> tuple[float, float]:
        lp = s["loop"]
        return 100.0 * lp["late_ticks"] / max(1, lp["ticks"]), float(lp["step_us_p99"])

    late0, step0 = figures(base)
    late, step = figures(st)
    print(
        f"known only: late {late0:.1f} %, step p99 {step0:.0f} us, clearance robot "
        f"{robot0:.3f} m team {team0:.3f} m\n"
        f"dense: late {late:.1f} %, step p99 {step:.0f} us, reduced "
        f"{st['counters']['obstacle_points_reduced']}, clearance robot {robot:.3f} m team "
        f"{team:.3f} m"
    )
    assert st["counters"]["obstacle_points_reduced"] > 10 * POINTS
    assert step < 1e6 / st["loop"]["rate_hz"], st["loop"]
    assert late <= late0 + 2.0, (late, late0)
    assert abs(team - team0) < 0.03 and abs(robot - robot0) < 0.05
    assert team >= 2.5 - 0.01
