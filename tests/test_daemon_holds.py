"""Issue 20 in the daemon: what is missing, old or implausible holds the fleet, with a reason.

The daemon in-process over a real loopback router, in-process fake robots (``test_daemon``'s
harness), and driver ``state`` / ``obstacles`` messages published by the test over real Zenoh as
a driver would (a sensing driver, a driver in deadman).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from tests.conftest import wait_for
from tests.test_daemon import GOAL, Harness, config, harness  # noqa: F401  (the fixture)


class DriverVoice:
    """Publishes one robot's driver ``state`` (5 Hz) and, while ``scanning``, its scans (10 Hz)."""

    def __init__(self, h: Harness, rid: str, **state: Any) -> None:
        self.h, self.rid = h, rid
        self.state = {"backend": "fake", **state}
        self.scanning = True
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        seq = 0
        while not self.stop_ev.wait(0.1):
            seq += 1
            if seq % 2 == 0:
                msg = {"t": time.time(), "seq": seq, **self.state}
                self.h.put(self.h.keys.state(self.rid), json.dumps(msg))
            if self.scanning:  # nothing in sight: an empty scan, stamped now
                scan = {"t": time.time(), "seq": seq, "points": []}
                self.h.put(self.h.keys.obstacles(self.rid), json.dumps(scan))

    def set(self, **state: Any) -> None:
        """Change the state (published at once, as a driver does on every change)."""
        self.state.update(state)
        msg = {"t": time.time(), "seq": 0, **self.state}
        self.h.put(self.h.keys.state(self.rid), json.dumps(msg))

    def close(self) -> None:
        self.stop_ev.set()
        self.thread.join(2)


@pytest.fixture
def voices() -> Iterator[list[DriverVoice]]:
    made: list[DriverVoice] = []
    yield made
    for v in made:
        v.close()


def moving_fleet(make: Callable[..., Harness]) -> Harness:
    """A harness whose fleet drives towards :data:`GOAL`."""
    h = make()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    wait_for(h.fleet.moving, 5.0, what="motion")
    return h


def held_still(h: Harness, tick: int, seconds: float) -> None:
    """Every command from ``tick`` on is zero, for ``seconds`` [s] more (waited, then checked)."""
    time.sleep(seconds)
    assert h.fleet.all_zero_since(tick + 1)
    assert h.last()["stage"] == "HOLD"


def test_an_odometry_restart_elsewhere_holds_until_resume(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """r2's poses jump 3.65 m mid-motion and stay there: HOLD naming it; only resume moves."""
    h = moving_fleet(harness)
    h.fleet.offsets["r2"] = (-3.65, 0.0)  # its odometry restarted at zero
    line = wait_for(
        lambda: (t := h.last())["stage"] == "HOLD" and "jumped" in t["reason"] and t, 5.0,
        what="HOLD naming the jump",
    )
    assert "robot r2: pose jumped 3.65 m" in line["reason"] and "resume" in line["reason"]
    held_still(h, line["tick"], 1.5)  # fresh poses keep coming: still held, at zero
    st = h.status()
    assert st["robots"]["r2"]["pose_jump"] is not None and st["counters"]["pose_jumps"] == 1
    assert "jumped" in h.last()["reason"]
    h.put(h.keys.resume, b"")
    h.wait_stage("S1", 10.0)  # the new pose is accepted, the fleet re-forms
    wait_for(h.fleet.moving, 5.0, what="motion after the resume")
    assert h.status()["robots"]["r2"]["pose_jump"] is None


def test_a_silent_sensor_holds_the_fleet_naming_robot_and_sensor(
    harness: Callable[..., Harness], voices: list[DriverVoice],  # noqa: F811
) -> None:
    """A sensing robot's scans stop, or it reports sensor_stale: HOLD; scans back: it goes on."""
    h = harness()
    voice = DriverVoice(h, "r1", sensing=True, sensor="fake lidar")
    voices.append(voice)
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"), 10.0)
    wait_for(h.fleet.moving, 5.0, what="motion with the sensor alive")
    voice.scanning = False  # the lidar died: no points at all
    line = wait_for(
        lambda: (t := h.last())["stage"] == "HOLD" and "fake lidar" in t["reason"] and t, 5.0,
        what="HOLD naming the sensor",
    )
    assert "robot r1" in line["reason"] and "no obstacle points" in line["reason"]
    held_still(h, line["tick"], 0.5)
    voice.set(sensor_stale=True, sensor_age_ms=900.0)
    wait_for(lambda: "is stale" in h.last()["reason"], 5.0, what="the stale sensor's reason")
    assert h.status()["robots"]["r1"]["sensor"]["stale"] is True
    voice.set(sensor_stale=False, sensor_age_ms=20.0)
    voice.scanning = True
    h.wait_stage("S1", 10.0)
    wait_for(h.fleet.moving, 5.0, what="motion with the sensor back")


def test_a_robot_in_deadman_while_commanded_holds_the_fleet(
    harness: Callable[..., Harness], voices: list[DriverVoice],  # noqa: F811
) -> None:
    """r3's driver says deadman although commanded every tick: HOLD naming it after the grace."""
    h = moving_fleet(harness)
    voice = DriverVoice(h, "r3", deadman=False)
    voices.append(voice)
    time.sleep(0.5)
    assert h.last()["stage"] in ("S1", "S2")  # a driver taking its commands is fine
    t0 = time.monotonic()
    voice.set(deadman=True)  # its commands stopped arriving
    line = wait_for(
        lambda: (t := h.last())["stage"] == "HOLD" and "deadman" in t["reason"] and t, 5.0,
        what="HOLD naming the deadman",
    )
    grace = h.cfg.driver.cmd_timeout_ms / 1e3
    assert time.monotonic() - t0 >= grace  # not before one deadman period of grace
    assert "robot r3: in deadman" in line["reason"]
    held_still(h, line["tick"], 0.5)
    voice.set(deadman=False)
    h.wait_stage("S1", 10.0)


def test_a_goal_is_refused_while_a_robot_lacks_a_fresh_pose(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """r4's poses stop: a goal is refused naming r4 (never planned from the start poses)."""
    h = harness()
    h.wait_stage("IDLE")
    h.fleet.pause("r4")
    h.wait_stage("HOLD", 5.0)
    h.put(h.keys.goal, json.dumps(GOAL))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 5.0, what="last_rejected")
    why = st["last_rejected"]["reason"]
    assert "measured poses only" in why and "robot r4: pose" in why, why
    assert st["goal"] is None and st["counters"]["goals"] == 0
    h.fleet.unpause("r4")
    h.wait_stage("IDLE", 10.0)
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"), 10.0)
    assert h.status()["goal"] == GOAL


def test_a_fleet_started_near_a_wall_takes_a_goal_away_from_it(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """The centroid 1.6 m from a wall (team 2.5, margin 0.5): a goal away is taken and driven."""
    base = config()
    xs = [r.start.x for r in base.robots if r.start is not None]
    wall_x = (sum(xs) / len(xs) + 0.3) + 1.6  # the centroid of the offset points, + 1.6 m
    wall = {"polygon": [[wall_x, -8.0], [wall_x + 0.4, -8.0], [wall_x + 0.4, 8.0],
                        [wall_x, 8.0]]}
    h = harness(config(obstacles=[wall]))
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps({"x": -2.5, "y": 0.0, "theta_deg": 0.0}))
    h.wait_stage(("S1", "S2"), 10.0)
    st = h.status()
    assert st["last_rejected"] is None, st["last_rejected"]
    assert st["goal"]["x"] == -2.5
