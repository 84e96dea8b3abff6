"""The daemon's goal: the operator's waypoints, the one being tracked, and what changes them.

Once per tick, on the loop thread, :meth:`GoalTracker.apply` takes the operator's events
(:class:`~fleetd.runtime.events.Taken`): a cancel clears the goal and resets the controller; a
goal goes to the planning worker with this tick's measured poses
(:meth:`~fleetd.runtime.planning.GoalPlanning.request_goal`, refused while a robot lacks a fresh
pose) or, without a planner, is taken at once; a plan the worker finished is applied (a goal's
waypoints, or a replan after a stall); confirms reach the controller. The controller is given
the waypoints from :attr:`GoalTracker.offset` on; :meth:`GoalTracker.track` follows the index
the controller reports.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

from fleetd.errors import PlanningError
from fleetd.runtime.events import OperatorEvents, Taken
from fleetd.runtime.inputs import Snapshot
from fleetd.runtime.planning import GoalPlanning
from fleetd.runtime.state import Pose
from fleetd.runtime.status import pose_dict

log = logging.getLogger("fleetd.daemon")


class ControllerLike(Protocol):
    """The part of :class:`fleetd.control.Controller` the daemon uses."""

    @property
    def stage(self) -> str:
        """The state machine's stage."""
        ...

    def step(self, poses: Any, goal: Any = None, obstacles: Any = None) -> Any:
        """One control step."""
        ...

    def confirm_payload(self) -> None:
        """Tell the controller the payload is mounted."""
        ...

    def reform(self) -> None:
        """Back to S1."""
        ...

    def reset(self) -> None:
        """IDLE."""
        ...


class GoalTracker:
    """The goal's waypoints and the waypoint being tracked (the loop thread only).

    Args:
        ctrl: the controller (reset on a cancel, told of confirms).
        planning: the goal planning (the worker's plans).
        events: the operator's events (to refuse a goal that cannot be planned).
        counters: the daemon's counters (``goals``, ``cancels``, ``confirms``).
    """

    def __init__(
        self,
        ctrl: ControllerLike,
        planning: GoalPlanning,
        events: OperatorEvents,
        counters: dict[str, int],
    ) -> None:
        self.ctrl = ctrl
        self.planning = planning
        self.events = events
        self.counters = counters
        self.goal: list[Pose] | None = None
        """The full goal (all waypoints), or None."""
        self.offset = 0
        """Index in :attr:`goal` of the controller's first waypoint."""
        self.index = 0
        """Index in :attr:`goal` of the waypoint being tracked."""

    def restore(self, goal: list[Pose], index: int) -> None:
        """Take a restarted daemon's goal, tracked from waypoint ``index`` on."""
        self.goal = list(goal)
        self.offset = min(max(index, 0), len(self.goal) - 1)
        self.index = self.offset

    def apply(self, taken: Taken, snap: Snapshot) -> None:
        """The operator's goal, cancel and confirms; the plan the worker finished (issue 20.7)."""
        if taken.goal_sent:
            if taken.goal is None:
                self.clear()
                self.counters["cancels"] += 1
                log.info("goal cancelled")
            else:
                try:  # planned from this tick's measured poses, on the worker (issue 20.6/7)
                    ready = self.planning.request_goal(taken.goal, snap.poses, snap.pose_problems)
                except PlanningError as exc:
                    self.events.reject(str(exc))  # like other bad goals: the old goal stays
                    ready = None
                if ready is not None:  # planner: none
                    self._set(ready)
        done = self.planning.poll()
        if done is not None and done.kind == "goal":
            if done.waypoints is None:
                self.events.reject(done.error or "the goal could not be planned")
            else:
                self._set(done.waypoints)
        elif done is not None and done.waypoints is not None:  # issue 14: replanned on a stall
            self.goal, self.offset, self.index = done.waypoints, 0, 0
        if taken.confirms:
            self.counters["confirms"] += taken.confirms
            self.ctrl.confirm_payload()
            log.info("payload confirmed")

    def clear(self) -> None:
        """No goal: a plan on the worker is dropped, the controller reset (IDLE)."""
        self.planning.cancelled()  # issue 14; a plan on the worker is dropped
        self.goal = None
        self.offset = self.index = 0
        self.ctrl.reset()

    def _set(self, goal: list[Pose]) -> None:
        self.goal = goal
        self.offset = self.index = 0
        self.counters["goals"] += 1
        log.info("new goal %s", [pose_dict(p) for p in goal])

    def for_controller(self) -> Any:
        """The controller's goal: the waypoints from :attr:`offset` on (one pose alone), or None."""
        if self.goal is None:
            return None
        rest = self.goal[self.offset :]
        return rest[0] if len(rest) == 1 else rest

    def track(self, res: Any) -> None:
        """Follow the waypoint index of a control step's result."""
        self.index = self.offset + int(getattr(res, "waypoint_index", 0) or 0)

    @property
    def tracked(self) -> Pose | None:
        """The waypoint being tracked, or None without a goal."""
        if self.goal is None:
            return None
        return self.goal[min(self.index, len(self.goal) - 1)]

    @property
    def final(self) -> Pose | None:
        """The goal's last waypoint, or None."""
        return None if self.goal is None else self.goal[-1]


__all__ = ["ControllerLike", "GoalTracker"]
