"""The behaviour state machine (Table I): IDLE -> S1 -> (WAIT_CONFIRM ->) S2 -> ARRIVED.

- ``IDLE``: no goal; the command is zero.
- ``S1``: form up (formation under individual obstacles and wheel limits).
- ``WAIT_CONFIRM``: ``payload: confirm`` only: the formation is good, the fleet stands still
  (zero command) until :meth:`StageMachine.confirm_payload` (the paper mounts the payload by hand
  between S1 and S2). A confirmation is remembered until :meth:`StageMachine.reset`.
- ``S2``: carry the payload (formation, then navigation under team obstacles and wheel limits).
- ``ARRIVED``: the centroid is within ``arrive_position`` of the final waypoint and the team
  heading within ``arrive_heading_deg`` of its heading; the command is zero.

Transitions, at most one per tick, evaluated on the tick's measured formation error:
``S1 -> S2`` (or ``WAIT_CONFIRM``) when ``||d - d*|| < enter_s2``; ``S2 -> S1`` when it exceeds
``back_to_s1`` (hysteresis); ``S2 -> ARRIVED`` as above. A new goal (one that differs from the
previous one) restarts waypoint tracking and puts the fleet in ``S1`` (straight on to ``S2`` next
tick when the formation is already good). Intermediate waypoints count as passed when the centroid
comes within ``waypoint_radius``; only the final one requires the heading.

The daemon's own holds (HOLD, STOPPED) live in the daemon; it calls :meth:`StageMachine.reform`
after a hold and :meth:`StageMachine.reset` on stop.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from fleetd.kinematics import wrap_angle

if TYPE_CHECKING:
    from fleetd.config import Stages

IDLE = "IDLE"
S1 = "S1"
S2 = "S2"
WAIT_CONFIRM = "WAIT_CONFIRM"
ARRIVED = "ARRIVED"
STAGES = (IDLE, S1, WAIT_CONFIRM, S2, ARRIVED)
"""Every stage name :class:`StageMachine` can report."""
ASSEMBLE = "ASSEMBLE"
"""A job's robots drive on their own to their slots at the pickup (``docs/jobs.md``)."""
RETURN = "RETURN"
"""A job's robots drive on their own back to their parking spots, or back off the payload."""
INDIVIDUAL = "INDIVIDUAL"
"""The hierarchy of :meth:`~fleetd.control.Controller.step_individual` (ASSEMBLE, RETURN)."""

Waypoint = tuple[float, float, float]
"""A goal pose ``(x [m], y [m], theta [rad])`` of the centroid and team heading."""


class StageMachine:
    """Stage and waypoint progress of one fleet.

    Args:
        stages: the thresholds (``config.stages``): ``enter_s2``, ``back_to_s1`` [m],
            ``arrive_position`` [m], ``arrive_heading_deg`` [deg], ``waypoint_radius`` [m],
            ``payload`` (``auto`` | ``confirm``).
    """

    def __init__(self, stages: Stages) -> None:
        self.enter_s2 = float(stages.enter_s2)
        self.back_to_s1 = float(stages.back_to_s1)
        self.arrive_position = float(stages.arrive_position)
        self.arrive_heading = math.radians(float(stages.arrive_heading_deg))
        self.waypoint_radius = float(stages.waypoint_radius)
        self.needs_confirm = stages.payload == "confirm"
        self.stage = IDLE
        self.waypoints: tuple[Waypoint, ...] | None = None
        self.waypoint_index = 0
        self.payload_confirmed = False

    @property
    def target(self) -> Waypoint | None:
        """The waypoint being tracked, or None without a goal."""
        if self.waypoints is None:
            return None
        return self.waypoints[self.waypoint_index]

    @property
    def at_final(self) -> bool:
        """Whether the tracked waypoint is the last one."""
        return self.waypoints is not None and self.waypoint_index == len(self.waypoints) - 1

    def set_goal(self, waypoints: tuple[Waypoint, ...] | None) -> bool:
        """Give this tick's goal; returns True when it is new (differs from the previous one).

        A new goal restarts waypoint tracking and sets ``S1``; None sets ``IDLE``.
        """
        if waypoints == self.waypoints:
            return False
        self.waypoints = waypoints
        self.waypoint_index = 0
        self.stage = IDLE if waypoints is None else S1
        return True

    def advance(self, formation_error_norm: float, centroid: np.ndarray, heading: float) -> str:
        """Apply this tick's transition from the measured state; returns the new stage.

        Args:
            formation_error_norm: ``||d - d*||`` [m].
            centroid: ``(2,)`` centroid of the offset points [m].
            heading: team heading [rad].
        """
        if self.stage == S1:
            if formation_error_norm < self.enter_s2:
                if self.needs_confirm and not self.payload_confirmed:
                    self.stage = WAIT_CONFIRM
                else:
                    self.stage = S2
        elif self.stage == S2:
            if formation_error_norm > self.back_to_s1:
                self.stage = S1
            else:
                self._track(centroid, heading)
        return self.stage

    def _track(self, centroid: np.ndarray, heading: float) -> None:
        assert self.waypoints is not None
        cx, cy = float(centroid[0]), float(centroid[1])
        last = len(self.waypoints) - 1
        while self.waypoint_index < last:
            x, y, _ = self.waypoints[self.waypoint_index]
            if math.hypot(cx - x, cy - y) >= self.waypoint_radius:
                break
            self.waypoint_index += 1
        if self.waypoint_index == last:
            x, y, th = self.waypoints[last]
            if (
                math.hypot(cx - x, cy - y) < self.arrive_position
                and abs(float(wrap_angle(heading - th))) < self.arrive_heading
            ):
                self.stage = ARRIVED

    def confirm_payload(self) -> None:
        """The payload is mounted: leave ``WAIT_CONFIRM`` for ``S2`` (remembered until reset)."""
        self.payload_confirmed = True
        if self.stage == WAIT_CONFIRM:
            self.stage = S2

    def reform(self) -> None:
        """Force ``S1`` (re-form before moving on), keeping the goal and waypoint progress."""
        self.stage = IDLE if self.waypoints is None else S1

    def reset(self) -> None:
        """Back to ``IDLE``: forget the goal, waypoint progress and payload confirmation."""
        self.stage = IDLE
        self.waypoints = None
        self.waypoint_index = 0
        self.payload_confirmed = False
