"""The operator's events between two ticks: goals checked at once, taken once by the loop."""

from __future__ import annotations

import json
import threading

from fleetd.config import load_config
from fleetd.runtime.events import OperatorEvents, Taken
from fleetd.runtime.goal_gate import GoalGate
from tests.conftest import SQUARE4


def events() -> tuple[OperatorEvents, dict[str, int]]:
    """Events over the square fleet's gate, with their counters."""
    counters = {"rejected_goals": 0}
    return OperatorEvents(GoalGate(load_config(SQUARE4)), counters, wall=lambda: 123.0), counters


def test_a_good_goal_waits_for_the_tick_and_is_taken_once() -> None:
    """The newest goal of the period is taken, with the confirms; the next take is empty."""
    ev, counters = events()
    ev.on_goal(b'{"x": 15, "y": 5}')
    ev.on_goal(json.dumps({"x": 12, "y": -4, "theta_deg": 90}).encode())
    ev.on_confirm()
    ev.on_confirm()
    got = ev.take()
    assert got.goal_sent and got.confirms == 2
    assert got.goal is not None and [p[:2] for p in got.goal] == [(12, -4)]
    assert ev.take() == Taken(False, None, 0)
    assert counters["rejected_goals"] == 0


def test_a_cancel_is_a_goal_sent_without_waypoints() -> None:
    """``{"cancel": true}`` is taken as a goal event with no goal."""
    ev, _ = events()
    ev.on_goal(b'{"cancel": true}')
    assert ev.take() == Taken(True, None, 0)


def test_a_bad_goal_is_refused_with_its_reason_and_changes_nothing() -> None:
    """A malformed or disallowed goal is counted and named; a waiting good goal stays."""
    ev, counters = events()
    ev.on_goal(b'{"x": 15, "y": 5}')
    ev.on_goal(b'{"x": 500, "y": 0}')  # outside the workspace
    ev.on_goal(b"not json")
    last, snap = ev.snapshot()
    assert counters["rejected_goals"] == 2 and snap["rejected_goals"] == 2
    assert last is not None and last["t"] == 123.0 and "JSON" in last["reason"]
    got = ev.take()
    assert got.goal is not None and got.goal[0][:2] == (15, 5)


def test_the_snapshot_is_taken_at_one_instant() -> None:
    """The count of refused goals and the last refusal are read together, never torn."""
    ev, counters = events()
    stop = threading.Event()

    def refuse() -> None:
        k = 0
        while not stop.is_set():
            k += 1
            ev.reject(f"refusal {k}")  # the k-th refusal: count k

    th = threading.Thread(target=refuse)
    th.start()
    try:
        seen = 0
        while seen < 2000:
            last, snap = ev.snapshot()
            if last is not None:
                assert last["reason"] == f"refusal {snap['rejected_goals']}"
                seen += 1
    finally:
        stop.set()
        th.join()
    assert counters["rejected_goals"] > 0
