"""The daemon's use of the team planner (``planner: visibility``): plan, replan once, report.

A small adapter around :class:`fleetd.control.planner.TeamPlanner` (pure); the daemon calls it
at two points and reports :meth:`GoalPlanning.view` in its status and telemetry (``plan``):

* :meth:`GoalPlanning.goal_applied` when an operator goal is applied: the goal's waypoints
  become the planned waypoints, from the fleet's current centroid and team heading (the last
  tick's poses; with none yet, from the configured start poses when every robot has one, else
  the goal is kept as given, ``status`` ``unplanned``, and the stall replan below is the
  fallback). A goal without a path is refused (:class:`~fleetd.errors.PlanningError`).
* :meth:`GoalPlanning.on_tick` after each control step: at the first stall of a goal
  (``StepResult.stalled_s``, the progress monitor) it replans once from where the fleet is,
  to the operator waypoints not yet reached, over the configured obstacles plus the obstacle
  points sensed now (they have persisted for the whole stall) as circles of
  ``planning.point_radius``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from fleetd.config import FleetConfig
from fleetd.control.planner import Plan, TeamPlanner
from fleetd.errors import ConfigError, PlanningError
from fleetd.runtime.state import Pose

log = logging.getLogger("fleetd.planning")

MAX_SENSED = 64
"""At most this many sensed points join a replan: thinned to one per cell of the larger of
``2 * point_radius`` and ``planning.margin`` (the inflation closes the gaps), the nearest to the
centroid first. 64 keeps a replan near 0.1 s on this machine (it runs in the control tick, once,
with the fleet at rest)."""

Measure = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, float] | None]
"""``poses (n, 3) -> (formation error, centroid (2,) [m], heading [rad])`` or None."""


class GoalPlanning:
    """Plans the daemon's goals and replans once on a stall.

    Args:
        config: the fleet config (``planner``, ``planning``, obstacles, ``safety.team``).
        measure: centroid and team heading of poses (the daemon's ``Measure``).
    """

    def __init__(self, config: FleetConfig, measure: Measure) -> None:
        self.enabled = config.planner == "visibility"
        self.planner = TeamPlanner.from_config(config) if self.enabled else None
        self.point_radius = config.planning.point_radius
        self.cell = max(2.0 * self.point_radius, config.planning.margin)
        self.measure = measure
        self._start: np.ndarray | None = None
        try:
            self._start = config.start_poses()
        except ConfigError:
            self._start = None
        self.request: list[Pose] | None = None  # the operator's goal (waypoints)
        self.plan: Plan | None = None
        self.status = "nothing planned"
        self.replans = 0
        self.sensed = 0
        self._view: dict[str, Any] | None = None
        self._update()

    def _plan(self, start: tuple[float, float, float], goals: list[Pose], sensed: np.ndarray | None
              ) -> Plan:
        assert self.planner is not None
        planner = self.planner
        if sensed is not None and len(sensed):
            planner = planner.with_points(sensed, self.point_radius)
        return planner.plan(start, goals)

    def _pose_of(self, poses: Any) -> tuple[float, float, float] | None:
        """Centroid and team heading of ``poses``, or of the configured start poses."""
        for p in (poses, self._start):
            if p is None:
                continue
            arr = np.asarray(p, dtype=float)
            m = self.measure(arr) if arr.ndim == 2 else None
            if m is not None:
                return (float(m[1][0]), float(m[1][1]), float(m[2]))
        return None

    def goal_applied(self, goal: list[Pose], poses: Any) -> list[Pose]:
        """The waypoints the controller gets for the operator goal ``goal``.

        Args:
            goal: the operator's waypoints ``[(x [m], y [m], theta [rad]), ...]``.
            poses: the fleet's latest poses ``(n, 3)`` (NaN where missing), or None.

        Raises:
            PlanningError: no path, or the start or the goal is refused.
        """
        self.replans, self.sensed = 0, 0
        if self.planner is None:
            self.request, self.plan, self.status = list(goal), None, "off"
            self._update()
            return list(goal)
        here = self._pose_of(poses)
        if here is None:
            self.request, self.plan = list(goal), None
            self.status = "unplanned: no poses yet (a stall replans)"
            self._update()
            return list(goal)
        plan = self._plan(here, goal, None)
        self.request, self.plan = list(goal), plan
        self.status = "direct" if plan.direct else "planned"
        self._update()
        return list(plan.waypoints)

    def cancelled(self) -> None:
        """The goal was cancelled: nothing planned any more."""
        self.request, self.plan, self.status = None, None, "no goal"
        self.replans = self.sensed = 0
        self._update()

    def on_tick(self, res: Any, obstacles: Any, index: int) -> list[Pose] | None:
        """After a control step: at the first stall of a goal, replan once from the fleet.

        Args:
            res: the step's result (``stalled_s``, ``centroid``, ``heading``), or None.
            obstacles: the obstacle points sensed this tick ``(k, 2)`` [m].
            index: the index of the waypoint being tracked in the controller's goal.

        Returns:
            The new waypoints for the controller, or None (nothing changed).
        """
        if (
            self.planner is None
            or self.request is None
            or res is None
            or getattr(res, "stalled_s", None) is None
            or self.replans > 0
        ):
            return None
        self.replans += 1
        first = 0
        if self.plan is not None and self.plan.legs:
            first = self.plan.legs[min(max(index, 0), len(self.plan.legs) - 1)]
        goals = self.request[first:]
        centre = np.asarray(res.centroid, dtype=float)
        sensed = _thin(np.asarray(obstacles, dtype=float).reshape(-1, 2), self.cell, centre)
        self.sensed = len(sensed)
        here = (float(res.centroid[0]), float(res.centroid[1]), float(res.heading))
        try:
            plan = self._plan(here, goals, sensed)
        except PlanningError as exc:
            self.status = f"replan failed: {exc}"
            log.warning("stalled; %s", self.status)
            self._update()
            return None
        if plan.direct and self.plan is not None and self.plan.direct:
            self.status = "stalled; replanning found no other way than the current one"
            log.warning("%s", self.status)
            self._update()
            return None
        self.request = goals
        self.plan = plan
        self.status = (
            f"replanned after a stall of {float(res.stalled_s):.0f} s, with {len(sensed)} sensed "
            "obstacle points"
        )
        log.warning("stalled: %s (%d waypoints, %.1f m)", self.status, len(plan.waypoints),
                    plan.length)
        self._update()
        return list(plan.waypoints)

    def _update(self) -> None:
        if not self.enabled:
            self._view = None
            return
        view: dict[str, Any] = {"status": self.status, "replans": self.replans,
                                "sensed_obstacles": self.sensed}
        if self.plan is not None:
            view.update(self.plan.as_dict())
        self._view = view

    def view(self) -> dict[str, Any] | None:
        """The status / telemetry ``plan`` field (None with ``planner: none``).

        ``status`` (``direct``, ``planned``, ``unplanned: ...``, ``replanned ...``,
        ``replan failed: ...``, ``no goal`` after a cancel, ``nothing planned`` before the first
        goal and for a goal restored from the state file), ``replans``, ``sensed_obstacles``,
        and with a
        plan ``path`` [[x, y], ...] [m], ``waypoints`` [[x, y, theta_deg], ...], ``length_m``,
        ``direct``.
        """
        return self._view


def _thin(points: np.ndarray, cell: float, centre: np.ndarray) -> np.ndarray:
    """One point per grid cell of ``cell`` [m], at most :data:`MAX_SENSED`, nearest first."""
    if not len(points) or not math.isfinite(cell) or cell <= 0.0:
        return points[:0]
    points = points[np.all(np.isfinite(points), axis=1)]
    keys = np.floor(points / cell).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    kept = points[first]
    order = np.argsort(np.hypot(*(kept - centre).T), kind="stable")
    return np.asarray(kept[order][:MAX_SENSED], dtype=float)


__all__ = ["GoalPlanning"]
