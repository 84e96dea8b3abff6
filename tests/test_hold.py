"""When the fleet may move (fleetd/safety/hold.py), without Zenoh."""

from __future__ import annotations

from fleetd.safety.hold import FAULT, HOLD, STOPPED, HoldPolicy, TickHealth
from fleetd.safety.latch import ESTOP, RESTART, SafetyLatch
from fleetd.safety.latch import FAULT as FAULT_TRIP

IDS = ["r1", "r2", "r3"]


def policy() -> HoldPolicy:
    return HoldPolicy(IDS, 1.0, "fleet/demo/resume")


def test_estop_wins_over_everything_then_restart_then_robots_then_recovery() -> None:
    """The order of the rules: e-stop, restart hold, unhealthy robots, recovering robots."""
    p = policy()
    latch = SafetyLatch()
    latch.trip(RESTART, "restarted")
    latch.trip(ESTOP, "button")
    problems = {"r2": "robot r2: pose 300 ms old"}
    h = p.decide(latch.trips(), problems, {"r1": 0.3}, has_goal=False)
    assert h is not None and h.stage == STOPPED and "fleet/demo/resume" in h.reason
    latch.finish_resume(latch.begin_resume(), kinds=[ESTOP])
    h = p.decide(latch.trips(), problems, {}, has_goal=False, restart_note=" (why)")
    assert h is not None and h.stage == HOLD and h.reason.startswith("restarted")
    assert "(why)" in h.reason
    latch.resume()
    gone = {"r3": "robot r3: gone", "r1": "robot r1: gone"}
    h = p.decide(latch.trips(), gone, {}, has_goal=False)
    assert h is not None and h.reason == "robot r1: gone; robot r3: gone"  # formation order
    h = p.decide([], {}, {"r2": 0.25}, has_goal=False)
    assert h is not None and h.reason == "recovering: robot r2 back, fresh for 0.2 of 1 s"
    assert p.decide([], {}, {}, has_goal=False) is None


def test_a_fault_trip_alone_does_not_hold_the_fleet_policy_but_robots_do() -> None:
    """Driver-side faults reach the daemon as robot problems; a FAULT trip is the driver's own."""
    p = policy()
    latch = SafetyLatch()
    latch.trip(FAULT_TRIP, "drive")
    assert p.decide(latch.trips(), {}, {}, has_goal=False) is None


def test_a_hold_with_a_goal_reforms_once_when_the_fleet_may_move_again() -> None:
    """take_reform is True once after a hold with a goal, never after one without."""
    p = policy()
    assert p.decide([], {"r1": "gone"}, {}, has_goal=False) is not None
    assert p.decide([], {}, {}, has_goal=False) is None and not p.take_reform()
    assert p.decide([], {"r1": "gone"}, {}, has_goal=True) is not None
    assert p.decide([], {}, {}, has_goal=True) is None
    assert p.take_reform() and not p.take_reform()
    p.note_error(has_goal=True)
    assert p.take_reform()


def test_tick_health_says_fault_while_ticks_fail() -> None:
    """FAULT with the error and the count in a row; ok() resets the run, not the total."""
    h = TickHealth()
    f = h.failed(RuntimeError("boom"))
    assert f.stage == FAULT and "RuntimeError: boom" in f.reason and "1 time(s)" in f.reason
    f = h.failed(KeyError("x"))
    assert "2 time(s)" in f.reason and h.errors == 2
    h.ok()
    assert h.in_row == 0 and h.errors == 2
