"""The daemon's use of the team planner (``planner: visibility``): plan, replan once, report.

An adapter around :class:`fleetd.control.planner.TeamPlanner` (pure) whose planning runs on a
worker of :mod:`fleetd.runtime.plan_worker` (a forked planner process by default,
``planning.worker``), off the control thread. The daemon calls it
at three points and reports :meth:`GoalPlanning.view` in its status and telemetry (``plan``):

* :meth:`GoalPlanning.request_goal` when an operator goal arrives. A goal is planned from the
  fleet's **measured** poses only (the snapshot of this tick: centroid and team heading): while
  a robot lacks a fresh pose (none yet, older than ``watchdog.pose_timeout_ms``, or a latched
  pose jump) the goal is refused with that reason, never planned from the configured start
  poses. Else the plan is handed to the worker (``status: planning``) and the goal waits for
  it: the fleet goes on with what it was doing (IDLE, or the previous goal) and never starts
  towards an unplanned goal.
* :meth:`GoalPlanning.poll` at every tick: a finished plan (:class:`Planned`), which the daemon
  applies (the goal's waypoints) or refuses (no path: ``last_rejected``, the previous goal
  and its plan stay).
* :meth:`GoalPlanning.on_tick` after each control step: at the first stall of a goal
  (``StepResult.stalled_s``, the progress monitor) it hands the worker a replan from where the
  fleet is, to the operator waypoints not yet reached, over the configured obstacles plus the
  obstacle points sensed now (they have persisted for the whole stall) as circles of
  ``planning.point_radius``. The fleet is at rest meanwhile (that is what a stall is).

With ``planner: none`` a goal is taken as given, at once, and nothing is reported.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetd.config import FleetConfig
from fleetd.control.planner import Plan, TeamPlanner
from fleetd.errors import PlanningError
from fleetd.runtime.plan_worker import PlanRequest, PlanWorker, make_worker
from fleetd.runtime.state import Pose

log = logging.getLogger("fleetd.planning")

MAX_SENSED = 64
"""At most this many sensed points join a replan: thinned to one per cell of the larger of
``2 * point_radius`` and ``planning.margin`` (the inflation closes the gaps), the nearest to the
centroid first. 64 keeps a replan near 0.1 s on this machine (on the planning worker)."""

Measure = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, float] | None]
"""``poses (n, 3) -> (formation error, centroid (2,) [m], heading [rad])`` or None."""


@dataclass(frozen=True)
class Planned:
    """A plan the worker finished, for the daemon to apply.

    Attributes:
        kind: ``goal`` (an operator goal) or ``replan`` (after a stall).
        waypoints: the controller's new waypoints ``[(x [m], y [m], theta [rad]), ...]``, or
            None when nothing changes (refused, failed, or no better way).
        error: why a goal was refused (for ``last_rejected``), else None.
    """

    kind: str
    waypoints: list[Pose] | None
    error: str | None = None


@dataclass
class _Shown:
    """What the status shows of the current goal's plan (restored when a new goal fails)."""

    request: list[Pose] | None
    plan: Plan | None
    status: str
    replans: int
    sensed: int


class GoalPlanning:
    """Plans the daemon's goals and replans once on a stall, on a worker thread.

    Args:
        config: the fleet config (``planner``, ``planning``, obstacles, ``safety.team``).
        measure: centroid and team heading of poses (the daemon's ``Measure``).
        worker: the planning worker (default: :func:`~fleetd.runtime.plan_worker.make_worker`
            of ``planning.worker``; closed by :meth:`close`).
    """

    def __init__(
        self, config: FleetConfig, measure: Measure, worker: PlanWorker | None = None
    ) -> None:
        self.enabled = config.planner == "visibility"
        self.planner = TeamPlanner.from_config(config) if self.enabled else None
        self.point_radius = config.planning.point_radius
        self.cell = max(2.0 * self.point_radius, config.planning.margin)
        self.measure = measure
        self.worker: PlanWorker | None = worker
        if self.worker is None and self.planner is not None:
            self.worker = make_worker(self.planner, config.planning.worker)
        self.request: list[Pose] | None = None  # the operator's goal (waypoints)
        self.plan: Plan | None = None
        self.status = "nothing planned"
        self.replans = 0
        self.sensed = 0
        self._before: _Shown | None = None  # shown before the goal being planned
        self._view: dict[str, Any] | None = None
        self._update()

    # ------------------------------------------------------------------ goals
    def request_goal(
        self, goal: list[Pose], poses: Any, pose_problems: Mapping[str, str]
    ) -> list[Pose] | None:
        """An operator goal arrived: hand it to the worker, or take it as given.

        Args:
            goal: the operator's waypoints ``[(x [m], y [m], theta [rad]), ...]``.
            poses: the fleet's measured poses of this tick ``(n, 3)`` (NaN where missing).
            pose_problems: robot id -> why it lacks a fresh pose (the snapshot's).

        Returns:
            The waypoints to apply now (``planner: none``), or None: the plan is on the worker,
            :meth:`poll` gives it.

        Raises:
            PlanningError: a robot lacks a fresh pose (the goal is refused with that reason).
        """
        if self.planner is None:
            self.request, self.plan, self.status = list(goal), None, "off"
            self._update()
            return list(goal)
        here = self._measured(poses, pose_problems)
        if self._before is None:  # a goal replacing one still being planned keeps the first
            shown = self.status if self.status != "planning" else "replan dropped for a new goal"
            self._before = _Shown(self.request, self.plan, shown, self.replans, self.sensed)
        assert self.worker is not None
        request = PlanRequest(here, tuple(goal), None, self.point_radius)
        self.worker.submit(request, ("goal", list(goal)))
        self.status = "planning"
        self._update()
        return None

    def _measured(
        self, poses: Any, pose_problems: Mapping[str, str]
    ) -> tuple[float, float, float]:
        """Centroid and team heading of the measured poses; refuses when one is missing."""
        if pose_problems:
            why = "; ".join(pose_problems[k] for k in sorted(pose_problems))
            raise PlanningError(
                f"a goal is planned from measured poses only, and not every robot has a fresh "
                f"pose: {why}"
            )
        arr = np.asarray(poses, dtype=float)
        m = self.measure(arr) if arr.ndim == 2 else None
        if m is None:
            raise PlanningError("a goal is planned from measured poses only: a pose is missing")
        return (float(m[1][0]), float(m[1][1]), float(m[2]))

    def cancelled(self) -> None:
        """The goal was cancelled: nothing planned any more (a plan on the worker is dropped)."""
        if self.worker is not None:
            self.worker.cancel()
        self._before = None
        self.request, self.plan, self.status = None, None, "no goal"
        self.replans = self.sensed = 0
        self._update()

    def adopt(self, goal: list[Pose], plan: Plan | None) -> None:
        """Take a plan made elsewhere as the goal's: a job's carry (issue 23, ``docs/jobs.md``).

        Shown as the goal's (``status.plan``) and replanned once on a stall (:meth:`on_tick`)
        like a goal's; :meth:`cancelled` ends it. A plan on the worker is dropped.

        Args:
            goal: the carry's goal ``[(x [m], y [m], theta [rad])]`` (the drop).
            plan: its plan, or None (``planner: none``: nothing is shown or replanned).
        """
        if self.worker is not None:
            self.worker.cancel()
        self._before = None
        self.request = list(goal) if self.planner is not None else None
        self.plan = plan if self.planner is not None else None
        self.status = "off" if self.plan is None else ("direct" if self.plan.direct else "planned")
        self.replans = self.sensed = 0
        self._update()

    # ------------------------------------------------------------------ results
    def poll(self) -> Planned | None:
        """The plan the worker finished since the last call (the latest request's), or None."""
        if self.worker is None:
            return None
        done = self.worker.poll()
        if done is None:
            return None
        kind, arg = done.tag
        if kind == "goal":
            return self._goal_done(arg, done.value, done.error)
        return self._replan_done(arg, done.value, done.error)

    def _goal_done(self, goal: list[Pose], plan: Plan | None, error: BaseException | None
                   ) -> Planned:
        before, self._before = self._before, None
        if error is not None or plan is None:
            if before is not None:  # the previous goal and its plan stay
                self.request, self.plan, self.status = before.request, before.plan, before.status
                self.replans, self.sensed = before.replans, before.sensed
            self._update()
            why = str(error) if error is not None else "the planner returned nothing"
            if not isinstance(error, PlanningError):
                why = f"planning failed: {type(error).__name__}: {error}"
            return Planned("goal", None, why)
        self.request, self.plan = list(goal), plan
        self.status = "direct" if plan.direct else "planned"
        self.replans, self.sensed = 0, 0
        self._update()
        return Planned("goal", list(plan.waypoints))

    def _replan_done(self, arg: tuple[list[Pose], float], plan: Plan | None,
                     error: BaseException | None) -> Planned:
        goals, stalled_s = arg
        if error is not None or plan is None:
            self.status = f"replan failed: {error}"
            log.warning("stalled; %s", self.status)
            self._update()
            return Planned("replan", None)
        if plan.direct and self.plan is not None and self.plan.direct:
            self.status = "stalled; replanning found no other way than the current one"
            log.warning("%s", self.status)
            self._update()
            return Planned("replan", None)
        self.request = goals
        self.plan = plan
        self.status = (
            f"replanned after a stall of {stalled_s:.0f} s, with {self.sensed} sensed "
            "obstacle points"
        )
        log.warning("stalled: %s (%d waypoints, %.1f m)", self.status, len(plan.waypoints),
                    plan.length)
        self._update()
        return Planned("replan", list(plan.waypoints))

    # ------------------------------------------------------------------ the stall replan
    def on_tick(self, res: Any, obstacles: Any, index: int) -> bool:
        """After a control step: at the first stall of a goal, hand the worker a replan.

        Args:
            res: the step's result (``stalled_s``, ``centroid``, ``heading``), or None.
            obstacles: the obstacle points sensed this tick ``(k, 2)`` [m].
            index: the index of the waypoint being tracked in the controller's goal.

        Returns:
            Whether a replan was handed to the worker (:meth:`poll` gives its outcome).
        """
        if (
            self.planner is None
            or self.request is None
            or res is None
            or getattr(res, "stalled_s", None) is None
            or self.replans > 0
            or self._before is not None  # a new goal is being planned
        ):
            return False
        self.replans += 1
        first = 0
        if self.plan is not None and self.plan.legs:
            first = self.plan.legs[min(max(index, 0), len(self.plan.legs) - 1)]
        goals = self.request[first:]
        centre = np.asarray(res.centroid, dtype=float)
        sensed = _thin(np.asarray(obstacles, dtype=float).reshape(-1, 2), self.cell, centre)
        self.sensed = len(sensed)
        here = (float(res.centroid[0]), float(res.centroid[1]), float(res.heading))
        assert self.worker is not None
        request = PlanRequest(here, tuple(goals), sensed, self.point_radius)
        self.worker.submit(request, ("replan", (goals, float(res.stalled_s))))
        self.status = "planning"
        self._update()
        return True

    # ------------------------------------------------------------------ reporting
    @property
    def planning(self) -> bool:
        """A plan is on the worker."""
        return self.worker is not None and self.worker.busy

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

        ``status`` (``planning`` while the worker plans, ``direct``, ``planned``,
        ``replanned ...``, ``replan failed: ...``, ``no goal`` after a cancel, ``nothing
        planned`` before the first goal and for a goal restored from the state file),
        ``replans``, ``sensed_obstacles``, and with a plan ``path`` [[x, y], ...] [m],
        ``waypoints`` [[x, y, theta_deg], ...], ``length_m``, ``direct``.
        """
        return self._view

    def close(self) -> None:
        """Stop the worker (and its planner process)."""
        if self.worker is not None:
            self.worker.close()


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


__all__ = ["MAX_SENSED", "GoalPlanning", "Planned"]
