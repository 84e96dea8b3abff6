"""The daemon's goal: applied from the operator's events and the planner, tracked per waypoint."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.runtime.events import OperatorEvents, Taken
from fleetd.runtime.goal_gate import GoalGate
from fleetd.runtime.goals import GoalTracker
from fleetd.runtime.inputs import FleetInputs
from fleetd.runtime.measure import Measure
from fleetd.runtime.planning import GoalPlanning
from tests.conftest import SQUARE4

A, B = (10.0, 5.0, 0.0), (15.0, 5.0, 1.0)


class Ctrl:
    """A controller that records what the tracker told it."""

    stage = "IDLE"

    def __init__(self) -> None:
        self.calls: list[str] = []

    def step(self, poses: Any, goal: Any = None, obstacles: Any = None) -> Any:
        raise AssertionError("the tracker never steps")

    def confirm_payload(self) -> None:
        self.calls.append("confirm")

    def reform(self) -> None:
        self.calls.append("reform")

    def reset(self) -> None:
        self.calls.append("reset")


@pytest.fixture
def tracker() -> Any:
    """A tracker over the square fleet without a planner (goals are taken as given)."""
    cfg = load_config(SQUARE4).model_copy(update={"planner": "none"})
    counters = {"goals": 0, "cancels": 0, "confirms": 0, "rejected_goals": 0}
    planning = GoalPlanning(cfg, Measure(cfg))
    ctrl = Ctrl()
    goals = GoalTracker(ctrl, planning, OperatorEvents(GoalGate(cfg), counters), counters)
    snap = FleetInputs(cfg).snapshot(0.0)
    yield goals, ctrl, counters, snap
    planning.close()


def test_a_goal_is_taken_and_given_to_the_controller_from_its_offset(tracker: Any) -> None:
    """Waypoints go to the controller as a list, one left as a pose; the index follows it."""
    goals, _ctrl, counters, snap = tracker
    goals.apply(Taken(True, [A, B], 0), snap)
    assert goals.goal == [A, B] and counters["goals"] == 1
    assert goals.for_controller() == [A, B] and goals.tracked == A and goals.final == B
    goals.track(type("R", (), {"waypoint_index": 1})())
    assert goals.index == 1 and goals.tracked == B
    goals.restore([A, B], 5)  # a restart from a saved index, clamped
    assert goals.offset == goals.index == 1 and goals.for_controller() == B


def test_a_cancel_clears_the_goal_and_resets_the_controller(tracker: Any) -> None:
    """A cancel forgets the goal (nothing for the controller) and counts; confirms reach it."""
    goals, ctrl, counters, snap = tracker
    goals.apply(Taken(True, [A], 2), snap)
    goals.apply(Taken(True, None, 0), snap)
    assert goals.goal is None and goals.for_controller() is None and goals.tracked is None
    assert ctrl.calls == ["confirm", "reset"]
    assert counters == {"goals": 1, "cancels": 1, "confirms": 2, "rejected_goals": 0}


def test_nothing_sent_changes_nothing(tracker: Any) -> None:
    """A tick without events leaves the goal and the controller alone."""
    goals, ctrl, counters, snap = tracker
    goals.apply(Taken(True, [A], 0), snap)
    goals.apply(Taken(False, None, 0), snap)
    assert goals.goal == [A] and ctrl.calls == [] and counters["goals"] == 1
    assert np.isnan(snap.poses).all()  # planner none: no measured pose needed
