"""The tick's safety stage: hold or move, and the obstacle points that bind the motion.

The policy is pure and clock-injected in :mod:`fleetd.safety` (the e-stop / restart latch, the
hold and recovery rules, the loop's own health, the obstacle points); this stage holds its
parts for the daemon and feeds them one tick's inputs:

* :meth:`SafetyStage.decide`: STOPPED (e-stop latched), HOLD (a restart, a stale or lost
  robot, a latched pose jump, a silent sensor, a deadman, recovery), or None: the fleet may
  move this tick;
* :meth:`SafetyStage.obstacles`: the points the controller must avoid, seen from the poses it
  is given: the drivers' fresh points, the other teams' robots (``site.avoid_teams``), the
  configured obstacles and the site's map (:class:`~fleetd.safety.ObstacleMap`), reduced.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from fleetd.config import FleetConfig
from fleetd.runtime.inputs import Snapshot
from fleetd.runtime.site import OtherTeams
from fleetd.safety import Hold, HoldPolicy, ObstacleMap, SafetyLatch, TickHealth


class SafetyStage:
    """The latch, the hold policy, the loop's health and the obstacle points of a tick.

    Args:
        config: the fleet config.
        resume_key: the ``resume`` key (named in the reasons).
        clock: monotonic clock [s].
        wall: wall clock [s] (the other teams' poses' clock).
        counters: the daemon's counters (``obstacle_points_reduced``, ``obstacle_points_old``).
    """

    def __init__(
        self,
        config: FleetConfig,
        resume_key: str,
        clock: Callable[[], float],
        wall: Callable[[], float],
        counters: dict[str, int],
    ) -> None:
        n = len(config.robots)
        self.counters = counters
        self.latch = SafetyLatch(clock)
        self.hold = HoldPolicy(config.robot_ids(), config.watchdog.recover_s, resume_key)
        self.health = TickHealth()
        self.obstacle_map = ObstacleMap(
            config.obstacle_shapes(),
            np.array([config.robot_params(i).offset for i in range(n)]),
            config.safety.sensing_range,
            config.sensing.sectors,
            known=config.sensing.known_obstacles,
            grid=config.grid_map(),  # issue 21: the site's map binds like the shapes
        )
        self.others = OtherTeams(config, wall)  # site.avoid_teams: the other teams' robots
        self.restart_note = ""
        """Appended to a restart HOLD's reason (why the state file was not used)."""
        self.stats: dict[str, int] | None = None
        """This tick's obstacle point counts (None on a tick without a control step)."""
        self.points: np.ndarray | None = None
        """The points the controller was given this tick (None without a control step)."""

    def decide(self, snap: Snapshot, has_goal: bool) -> Hold | None:
        """STOPPED or HOLD and why, or None when the fleet may move (starts the tick)."""
        self.stats = None
        self.points = None
        return self.hold.decide(
            self.latch.trips(),
            snap.problems,
            snap.recovering,
            has_goal=has_goal,
            restart_note=self.restart_note,
        )

    def obstacles(self, poses: np.ndarray, snap: Snapshot, wall_now: float) -> np.ndarray:
        """The tick's obstacle points ``(k, 2)`` [m], seen from ``poses`` (the controller's).

        Known shapes, the map, the drivers' fresh points and the other teams' robots (with
        their footprint), reduced (``sensing.sectors``).
        """
        sensed = snap.obstacles
        others = self.others.points(wall_now) if self.others.enabled else sensed[:0]
        if len(others):  # the other teams' robots, with their footprint
            sensed = np.vstack([sensed, others])
        points, ostats = self.obstacle_map.points(poses, sensed)
        self.points = points
        self.stats = ostats.as_dict()
        self.counters["obstacle_points_reduced"] += ostats.reduced
        return points

    def end(self, snap: Snapshot) -> None:
        """Count the drivers' points left out for age this tick (every tick)."""
        self.counters["obstacle_points_old"] += snap.obstacles_old


__all__ = ["SafetyStage"]
