"""The tick's control stage: one controller step on the predicted poses, checked, and its reason.

The stage is the one place the daemon calls the control core (:meth:`Controller.step
<fleetd.control.Controller.step>`); whatever else steps a fleet (a job's runner) takes its place
by the same three calls: :meth:`ControlStage.back` when a HOLD ends, :meth:`ControlStage.run`
for a step, :meth:`ControlStage.command` for the commands to publish. A command that is not
finite or not ``(n, 2)`` is never published: the tick holds with zeros instead.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetd.runtime import keys as K
from fleetd.runtime.goals import ControllerLike
from fleetd.runtime.planning import GoalPlanning
from fleetd.safety import HoldPolicy

log = logging.getLogger("fleetd.daemon")

MOVING_STAGES = ("S1", "S2")
"""Controller stages in which a HOLD ends with :meth:`Controller.reform`."""


@dataclass(frozen=True)
class Command:
    """What a tick publishes.

    Attributes:
        u: ``(n, 2)`` commands ``v`` [m/s], ``omega`` [rad/s] (zero unless the step ran well).
        wheels: ``(n, 2)`` wheel speeds [rad/s].
        stage: the tick's stage.
        reason: why.
    """

    u: np.ndarray
    wheels: np.ndarray
    stage: str
    reason: str


class ControlStage:
    """The controller's step, its stage's reason, and the commands it may publish.

    Args:
        ctrl: the controller.
        keys: the fleet's keys (named in the reasons).
        n: the number of robots.
        planning: the goal planning (a goal being planned is said so while IDLE).
        counters: the daemon's counters (``stalls``).
    """

    def __init__(
        self,
        ctrl: ControllerLike,
        keys: K.Keys,
        n: int,
        planning: GoalPlanning,
        counters: dict[str, int],
    ) -> None:
        self.ctrl = ctrl
        self.keys = keys
        self.n = n
        self.planning = planning
        self.counters = counters
        self._stalled = False

    def back(self, hold: HoldPolicy) -> None:
        """The fleet may move: after a HOLD while moving, the controller re-forms first (S1)."""
        if hold.take_reform() and self.ctrl.stage in MOVING_STAGES:
            self.ctrl.reform()
            log.info("fleet back: re-forming (S1)")

    def run(self, poses: np.ndarray, goal: Any, points: np.ndarray) -> tuple[Any, str, str]:
        """One step at ``poses`` towards ``goal`` around ``points``: ``(result, stage, reason)``.

        Raises:
            FleetError: the controller refused the inputs (the tick holds).
        """
        res = self.ctrl.step(poses, goal=goal, obstacles=points)
        stage = str(res.stage)
        return res, stage, self.reason(stage, res)

    def reason(self, stage: str, res: Any) -> str:
        """The status's reason for a controller stage (a stall is counted once, and said)."""
        f = self.keys
        reasons = {
            "IDLE": f"no goal (put one on {f.goal})",
            "S1": "S1: forming up before moving",
            "S2": "S2: moving to the goal",
            "WAIT_CONFIRM": f"formed up: waiting for the payload (put on {f.confirm})",
            "ARRIVED": "arrived at the goal",
        }
        text = reasons.get(stage, stage)
        if stage == "IDLE" and self.planning.planning:
            text = "planning the goal: the fleet starts once it is planned"
        stalled = getattr(res, "stalled_s", None)
        if stage == "S2" and stalled is not None:
            goal = res.goal
            dist = math.hypot(res.centroid[0] - goal[0], res.centroid[1] - goal[1])
            text = (
                f"S2: no progress towards the goal for {stalled:.0f} s, {dist:.2f} m from it "
                "(blocked by obstacles? put waypoints around them, another goal, or "
                f'{{"cancel": true}} on {f.goal})'
            )
            if not self._stalled:
                self.counters["stalls"] += 1
                log.warning("fleet stalled: %s", text)
        self._stalled = stage == "S2" and stalled is not None
        if not getattr(res, "solved", True):
            text += f" (safe fallback: {getattr(res, 'status', '?')})"
        return text

    def command(self, res: Any, stage: str, reason: str) -> Command:
        """The commands of a tick: the step's when finite and ``(n, 2)``, else zeros and HOLD."""
        u = np.zeros((self.n, 2))
        wheels = np.zeros((self.n, 2))
        if res is not None:
            u_r = np.asarray(res.u, dtype=float)
            w_r = np.asarray(res.wheels, dtype=float)
            if u_r.shape == (self.n, 2) and _finite(u_r) and _finite(w_r):
                u, wheels = u_r, w_r
            else:
                stage, reason = "HOLD", "control error: non-finite or misshaped command"
        return Command(u, wheels, stage, reason)


def _finite(a: np.ndarray) -> bool:
    """Every value of ``a`` finite (over a list: a handful of numbers, no numpy reduction)."""
    return all(map(math.isfinite, a.ravel().tolist()))


__all__ = ["MOVING_STAGES", "Command", "ControlStage"]
