"""The control stage: one step, its reason, and only finite commands of the right shape."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.runtime import keys as K
from fleetd.runtime.control_stage import ControlStage
from fleetd.runtime.measure import Measure
from fleetd.runtime.planning import GoalPlanning
from fleetd.safety import HoldPolicy
from tests.conftest import SQUARE4


class Result:
    """A step's result with the fields the stage reads."""

    def __init__(self, stage: str = "S2", u: Any = None, **kw: Any) -> None:
        self.stage = stage
        self.u = np.zeros((4, 2)) if u is None else u
        self.wheels = np.zeros((4, 2))
        self.solved = kw.get("solved", True)
        self.status = kw.get("status", "solved")
        self.stalled_s = kw.get("stalled_s")
        self.goal = (12.0, -4.0, 0.0)
        self.centroid = np.array([9.0, -4.0])


class Ctrl:
    """A controller whose next result is set by the test."""

    def __init__(self) -> None:
        self.stage = "S2"
        self.next = Result()
        self.reforms = 0

    def step(self, poses: Any, goal: Any = None, obstacles: Any = None) -> Any:
        return self.next

    def confirm_payload(self) -> None:
        pass

    def reform(self) -> None:
        self.reforms += 1

    def reset(self) -> None:
        pass


@pytest.fixture
def stage() -> Any:
    """A control stage over the square fleet, without a planner."""
    cfg = load_config(SQUARE4).model_copy(update={"planner": "none"})
    planning = GoalPlanning(cfg, Measure(cfg))
    ctrl = Ctrl()
    counters = {"stalls": 0}
    yield ControlStage(ctrl, K.Keys(cfg.fleet), 4, planning, counters), ctrl, counters
    planning.close()


@pytest.mark.parametrize("u", [np.full((4, 2), np.nan), np.zeros((3, 2)), np.full((4, 2), np.inf)])
def test_a_command_not_finite_or_misshaped_is_a_hold_with_zeros(stage: Any, u: Any) -> None:
    """NaN, infinity or the wrong shape never leave: zeros and HOLD, with the reason."""
    cs, _ctrl, _ = stage
    cmd = cs.command(Result(u=u), "S2", "moving")
    assert cmd.stage == "HOLD" and "non-finite or misshaped" in cmd.reason
    assert cmd.u.tolist() == [[0.0, 0.0]] * 4 and cmd.wheels.tolist() == [[0.0, 0.0]] * 4


def test_a_finite_command_is_published_as_computed(stage: Any) -> None:
    """A good step's commands pass unchanged; no step at all is zeros with its stage."""
    cs, _ctrl, _ = stage
    u = np.arange(8.0).reshape(4, 2)
    cmd = cs.command(Result(u=u), "S2", "moving")
    assert cmd.stage == "S2" and cmd.u is not None and cmd.u.tolist() == u.tolist()
    hold = cs.command(None, "HOLD", "robot r1: no pose")
    assert hold.stage == "HOLD" and not hold.u.any()


def test_a_stall_is_said_and_counted_once(stage: Any) -> None:
    """The reason of a stalled S2 names the distance and what to do; counted once per stall."""
    cs, ctrl, counters = stage
    ctrl.next = Result(stalled_s=12.0)
    for _ in range(3):
        _res, st, reason = cs.run(np.zeros((4, 3)), None, np.zeros((0, 2)))
    assert st == "S2" and "no progress towards the goal for 12 s, 3.00 m from it" in reason
    assert counters["stalls"] == 1
    ctrl.next = Result()
    assert cs.run(np.zeros((4, 3)), None, np.zeros((0, 2)))[2] == "S2: moving to the goal"
    ctrl.next = Result(stalled_s=1.0, solved=False, status="fallback")
    reason = cs.run(np.zeros((4, 3)), None, np.zeros((0, 2)))[2]
    assert counters["stalls"] == 2 and reason.endswith("(safe fallback: fallback)")


def test_back_from_a_hold_reforms_a_moving_fleet_only(stage: Any) -> None:
    """After a HOLD the controller re-forms (S1) when it was moving, once."""
    cs, ctrl, _ = stage
    hold = HoldPolicy(["r1", "r2", "r3", "r4"], 1.0, "fleet/demo/resume")
    assert hold.decide([], {"r1": "gone"}, {}, has_goal=True) is not None
    cs.back(hold)
    cs.back(hold)
    assert ctrl.reforms == 1
    ctrl.stage = "IDLE"
    assert hold.decide([], {"r1": "gone"}, {}, has_goal=True) is not None
    cs.back(hold)
    assert ctrl.reforms == 1
