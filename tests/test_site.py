"""Several teams on one router (fleetd/runtime/site.py and the daemon's use of it).

Two daemons with different fleet names on one loopback router, each with its own in-process fake
robots over real Zenoh sessions: they never see each other's robots, goals, e-stops or status,
and each takes the other team's robots as obstacles (``site.avoid_teams``), so teams whose paths
cross keep their robots apart.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.runtime.site import OTHER_TEAMS_RING, OtherTeams
from tests.conftest import Loopback, wait_for
from tests.test_daemon import Harness

ROOT = Path(__file__).resolve().parents[1]
BASE = load_config(ROOT / "config" / "square4.yaml").model_dump()


def team(name: str, centre: tuple[float, float], heading_deg: float, **over: Any) -> FleetConfig:
    """A square4 team named ``name`` with its centroid at ``centre`` facing ``heading_deg``."""
    th = math.radians(heading_deg)
    c, s = math.cos(th), math.sin(th)
    robots = []
    for k, (fx, fy) in enumerate([(1, 1), (1, -1), (-1, -1), (-1, 1)]):
        x = centre[0] + c * fx - s * fy - 0.3 * c
        y = centre[1] + s * fx + c * fy - 0.3 * s
        robots.append({"id": f"r{k + 1}", "start": {"x": x, "y": y, "theta_deg": heading_deg}})
    data = {**BASE, "fleet": name, "robots": robots, "obstacles": [], "workspace": None}
    data["watchdog"] = {**data["watchdog"], "recover_s": 0.4}
    data.update(over)
    return parse_config(data)


def test_other_teams_become_footprint_points_and_own_team_is_ignored() -> None:
    """Poses of other fleets -> centre + ring points; own fleet and unwatched teams ignored."""
    now = [10.0]
    cfg = team("alpha", (0, 0), 0, site={"avoid_teams": ["beta"], "footprint_points": 4})
    ot = OtherTeams(cfg, wall=lambda: now[0])
    pose = json.dumps({"t": 10.0, "seq": 1, "x": 5.0, "y": 1.0, "theta": 0.0}).encode()
    assert ot.offer("fleet/beta/robot/r1/pose", pose)
    assert not ot.offer("fleet/alpha/robot/r1/pose", pose)  # our own robot
    assert not ot.offer("fleet/gamma/robot/r1/pose", pose)  # not watched
    assert not ot.offer("fleet/beta/robot/r2/pose", b'{"t": 1, "seq": 1, "x": 1e999}')
    assert ot.dropped == 1
    pts = ot.points()
    assert pts.shape == (5, 2)
    np.testing.assert_allclose(pts[0], [5.0, 1.0])
    np.testing.assert_allclose(np.linalg.norm(pts[1:] - [5.0, 1.0], axis=1), 0.6)
    assert ot.seen() == {"beta": 1}
    off = OtherTeams(team("alpha", (0, 0), 0, site={"avoid_teams": []}))
    assert not off.enabled and off.keys() == []
    # the subscriptions: every team's poses for "all", else only the listed teams' (not ours)
    assert OtherTeams(team("alpha", (0, 0), 0)).keys() == ["fleet/*/robot/*/pose"]
    listed = team("alpha", (0, 0), 0, site={"avoid_teams": ["gamma", "alpha", "beta"]})
    assert OtherTeams(listed).keys() == ["fleet/beta/robot/*/pose", "fleet/gamma/robot/*/pose"]


def test_a_neighbour_whose_poses_stop_stays_and_grows_until_forget_s() -> None:
    """No pose for 1 s: still an obstacle, grown by top speed x age (capped), listed stale."""
    now = [10.0]
    cfg = team("alpha", (0, 0), 0, site={"top_speeds": {"beta": 0.5}, "forget_s": 30.0})
    ot = OtherTeams(cfg, wall=lambda: now[0])
    for rid, x in (("r1", 5.0), ("r2", 20.0)):
        pose = json.dumps({"t": 10.0, "seq": 1, "x": x, "y": 0.0, "theta": 0.0}).encode()
        assert ot.offer(f"fleet/beta/robot/{rid}/pose", pose)
    now[0] = 11.0  # the team's drivers crashed a second ago
    pts = ot.points()
    d = np.linalg.norm(pts - [5.0, 0.0], axis=1)
    ring = d[(d > 0.1) & (d < 1.5)]
    np.testing.assert_allclose(ring, 0.6 + 0.5 * 1.0)  # footprint + top speed x age
    spacing = 2 * math.pi * 0.6 / cfg.site.footprint_points
    assert len(ring) == round(2 * math.pi * 1.1 / spacing)  # no wider gaps than configured
    st = ot.status()
    assert st["teams"] == {"beta": 2}
    r1 = st["robots"]["beta"]["r1"]
    assert r1["stale"] is True and r1["age_ms"] == 1000.0 and r1["radius_m"] == 1.1
    now[0] = 25.0  # the growth is capped
    d = np.linalg.norm(ot.points() - [5.0, 0.0], axis=1)
    assert d[(d > 0.1) & (d < 1.9)].max() == pytest.approx(0.6 + cfg.site.max_growth)
    now[0] = 41.0  # forget_s passed
    assert ot.points().shape == (0, 2) and ot.status()["forgotten"] == 2


def test_a_neighbour_pose_time_is_its_stamp_bounded_by_receipt() -> None:
    """The sender's t is used (a late pose is old), never later than receipt; older ignored."""
    now = [100.0]
    ot = OtherTeams(team("alpha", (0, 0), 0), wall=lambda: now[0])
    key = "fleet/beta/robot/r1/pose"

    def pose(t: float, x: float) -> bytes:
        return json.dumps({"t": t, "seq": 1, "x": x, "y": 0.0, "theta": 0.0}).encode()

    assert ot.offer(key, pose(99.0, 1.0))  # stamped a second before receipt: 1 s old
    assert ot.status()["robots"]["beta"]["r1"]["age_ms"] == 1000.0
    assert ot.offer(key, pose(500.0, 2.0))  # a stamp from the future counts from receipt
    assert ot.status()["robots"]["beta"]["r1"]["age_ms"] == 0.0
    assert not ot.offer(key, pose(99.5, 3.0))  # older than the one kept: ignored
    assert ot.status()["robots"]["beta"]["r1"]["pose"][0] == 2.0
    never = OtherTeams(team("alpha", (0, 0), 0), wall=lambda: now[0])
    assert never.offer(key, pose(100.0, 1.0))
    now[0] = 1e6  # default forget_s: never
    assert never.seen() == {"beta": 1} and len(never.points()) > 0


def test_other_teams_poses_wait_in_a_ring_for_the_tick(loopback: Loopback) -> None:
    """The daemon's ring-channel subscription: a drain offers every waiting pose, bounded."""
    sub_s, pub_s = loopback.client(), loopback.client()
    try:
        ot = OtherTeams(team("alpha", (0, 0), 0, site={"top_speed": 1e-6}))  # no growth
        rx = sub_s.declare_subscriber(ot.keys()[0], zenoh.handlers.RingChannel(OTHER_TEAMS_RING))
        time.sleep(0.3)  # the declaration reaches the router before the puts
        for k in range(5):
            pose = {"t": time.time(), "seq": k, "x": float(k), "y": 0.0, "theta": 0.0}
            pub_s.put(f"fleet/beta/robot/r{k}/pose", json.dumps(pose))
        pub_s.put("fleet/alpha/robot/r1/pose", json.dumps(pose))  # our own: not kept
        pub_s.put("fleet/beta/robot/r9/pose", b"not json")  # dropped and counted
        taken: list[int] = []
        wait_for(lambda: taken.append(ot.drain([rx], limit=2)) or sum(taken) == 5, 10.0)
        assert max(taken) <= 2 and ot.seen() == {"beta": 5}
        wait_for(lambda: ot.drain([rx]) == 0 and ot.dropped == 1, 10.0)
        assert ot.points().shape == (5 * 9, 2)
        rx.undeclare()
    finally:
        pub_s.close()
        sub_s.close()


class Recorder:
    """Samples both teams' true poses at 50 Hz (the fake robots' own state)."""

    def __init__(self, a: Harness, b: Harness) -> None:
        self.a, self.b = a, b
        self.least = math.inf
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop_ev.wait(0.02):
            with self.a.fleet.lock:
                pa = self.a.fleet.poses[:, :2].copy()
            with self.b.fleet.lock:
                pb = self.b.fleet.poses[:, :2].copy()
            d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
            self.least = min(self.least, float(d.min()))

    def close(self) -> None:
        self.stop_ev.set()
        self.thread.join(2)


@pytest.fixture
def two_teams(loopback: Loopback, tmp_path: Path) -> Iterator[tuple[Harness, Harness]]:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = Harness(loopback, team("alpha", (0.0, 0.0), 0.0), tmp_path / "a")
    b = Harness(loopback, team("beta", (6.0, -6.0), 90.0), tmp_path / "b")
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def test_two_teams_on_one_router_never_see_each_others_goals_estops_or_status(
    two_teams: tuple[Harness, Harness],
) -> None:
    """A goal to alpha leaves beta IDLE; alpha's e-stop leaves beta moving; statuses apart."""
    a, b = two_teams
    a.wait_stage("IDLE")
    b.wait_stage("IDLE")
    sa, sb = a.status(), b.status()
    assert sa["fleet"] == "alpha" and sb["fleet"] == "beta"
    assert set(sa["robots"]) == set(sb["robots"]) == {"r1", "r2", "r3", "r4"}
    assert sa["dropped_unknown_robot"]["total"] == 0 == sb["dropped_unknown_robot"]["total"]
    a.put(a.keys.goal, json.dumps({"x": 2.0, "y": 0.0, "theta_deg": 0.0}))
    a.wait_stage(("S1", "S2"))
    time.sleep(0.5)
    assert b.last()["stage"] == "IDLE" and not b.fleet.moving()
    assert b.status()["goal"] is None
    b.put(b.keys.goal, json.dumps({"x": 6.0, "y": -4.0, "theta_deg": 90.0}))
    b.wait_stage(("S1", "S2"))
    a.put(a.keys.estop, b"")
    a.wait_stage("STOPPED", 5.0)
    time.sleep(0.5)
    assert b.last()["stage"] in ("S1", "S2", "ARRIVED") and not b.status()["estop"]
    seen_a = a.status()["site"]["teams"]
    assert seen_a == {"beta": 4}, seen_a  # the other team's robots, as obstacles only


def test_teams_whose_paths_cross_keep_their_robots_apart(
    two_teams: tuple[Harness, Harness],
) -> None:
    """Team alpha goes east, beta north, across each other: no robot pair within the safety."""
    a, b = two_teams
    a.wait_stage("IDLE")
    b.wait_stage("IDLE")
    rec = Recorder(a, b)
    try:
        a.put(a.keys.goal, json.dumps({"x": 12.0, "y": 0.0, "theta_deg": 0.0}))
        b.put(b.keys.goal, json.dumps({"x": 6.0, "y": 6.0, "theta_deg": 90.0}))
        a.wait_stage(("S1", "S2"))
        b.wait_stage(("S1", "S2"))
        wait_for(
            lambda: (a.last().get("centroid") or [0])[0] > 9.0
            or (b.last().get("centroid") or [0, 0])[1] > 3.0,
            60.0,
            what="one team past the crossing",
        )
        time.sleep(3.0)
    finally:
        rec.close()
    least = rec.least
    print(f"least distance between robots of the two teams: {least:.3f} m")
    assert least >= a.cfg.safety.individual, least
    assert a.status()["obstacle_points"] is not None or b.status()["obstacle_points"] is not None


class ParkedTeam:
    """Team beta's robots parked in a square around ``centre``, published until it crashes."""

    def __init__(self, session: zenoh.Session, centre: tuple[float, float]) -> None:
        self.s = session
        self.poses = [(centre[0] + dx, centre[1] + dy) for dx, dy in
                      ((-1, 1), (-1, -1), (1, -1), (1, 1))]
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop_ev.wait(0.02):
            seq += 1
            for k, (x, y) in enumerate(self.poses):
                msg = {"t": time.time(), "seq": seq, "x": x, "y": y, "theta": 0.0}
                self.s.put(f"fleet/beta/robot/r{k + 1}/pose", json.dumps(msg))

    def crash(self) -> None:
        """Every driver of the team dies at once: no pose ever again."""
        self.stop_ev.set()
        self.thread.join(2)

    def least(self, poses: np.ndarray) -> float:
        """Least centre distance from ``poses`` (n, 2+) to a parked robot [m]."""
        d = np.linalg.norm(poses[:, None, :2] - np.array(self.poses)[None], axis=2)
        return float(d.min())


def test_a_crashed_team_parked_in_the_path_is_kept_away_from(
    loopback: Loopback, tmp_path: Path
) -> None:
    """Team beta's drivers crash with its robots in alpha's path: alpha stays >= 0.8 m away."""
    over = {"planner": "none", "stages": {**BASE["stages"], "stall_s": 1.0}}
    a = Harness(loopback, team("alpha", (0.0, 0.0), 0.0, **over), tmp_path)
    beta_session = loopback.client()
    parked = ParkedTeam(beta_session, (6.0, 0.0))
    least = [math.inf]
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.02):
            with a.fleet.lock:
                least[0] = min(least[0], parked.least(a.fleet.poses))

    watcher = threading.Thread(target=watch, daemon=True)
    try:
        a.wait_stage("IDLE")
        wait_for(lambda: a.status()["site"]["teams"] == {"beta": 4}, 10.0, what="beta seen")
        parked.crash()
        t_crash = time.monotonic()

        def all_stale() -> dict[str, Any] | None:  # their last poses were put one after another
            s = a.status()
            return s if all(r["stale"] for r in s["site"]["robots"]["beta"].values()) else None

        st = wait_for(all_stale, 10.0, what="beta's robots listed stale")
        assert st["site"]["teams"] == {"beta": 4}
        assert min(r["age_ms"] for r in st["site"]["robots"]["beta"].values()) >= 500.0
        watcher.start()
        a.put(a.keys.goal, json.dumps({"x": 12.0, "y": 0.0, "theta_deg": 0.0}))
        a.wait_stage(("S1", "S2"))
        # with the neighbours remembered the fleet stalls in front of them; forgotten, it
        # would drive through to the goal
        wait_for(
            lambda: (s := a.status())["stalled_s"] is not None or s["stage"] == "ARRIVED",
            60.0,
            what="alpha at rest",
        )
        assert time.monotonic() - t_crash > 2.0  # long after the crash
    finally:
        stop.set()
        if watcher.is_alive():
            watcher.join(2)
        parked.crash()
        a.close()
        beta_session.close()
    print(f"least centre distance to the crashed team's robots: {least[0]:.3f} m")
    assert least[0] >= 0.8, least[0]
