"""The goal gate: an operator's goal parsed and checked before the daemon takes it.

A goal is refused with the reason (:class:`~fleetd.errors.MessageError`, shown in the status's
``last_rejected``) when it is not a valid :class:`~fleetd.runtime.keys.GoalMsg`, when a waypoint
lies outside ``config.workspace``, within ``safety.team`` of a configured obstacle, or where the
site's map refuses it. Used by the daemon's goal callback, by a restarted daemon for the goal of
its state file, and by ``fleetd demo`` for its ``--goal``.
"""

from __future__ import annotations

import numpy as np

from fleetd.config import FleetConfig
from fleetd.control.planner import GoalCheck
from fleetd.errors import MessageError
from fleetd.geometry import clearance
from fleetd.runtime import keys as K
from fleetd.runtime.state import Pose


class GoalGate:
    """Parses and validates operator goals.

    A goal is rejected (:class:`MessageError` with the reason) when its payload is not a valid
    :class:`~fleetd.runtime.keys.GoalMsg`, when a waypoint lies outside ``config.workspace``, or
    when a waypoint lies within ``config.safety.team`` of a configured obstacle.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.workspace = config.workspace
        self.obstacles = config.obstacle_shapes()
        self.team = config.safety.team
        self.on_map = GoalCheck.from_config(config)  # issue 21: the site's map

    def parse(self, payload: bytes) -> list[Pose] | None:
        """Return the goal's waypoints ``[(x [m], y [m], theta [rad]), ...]``, None for a cancel.

        Raises:
            MessageError: the goal is malformed or not allowed.

        """
        msg = K.parse(K.GoalMsg, payload)
        if msg.cancel:
            return None
        poses = msg.poses()
        self.check(poses)
        return poses

    def check(self, poses: list[Pose]) -> None:
        """Check goal poses against the workspace and the obstacles.

        Raises:
            MessageError: a waypoint is outside the workspace or too close to an obstacle.

        """
        for k, (x, y, _th) in enumerate(poses):
            where = f"waypoint {k} " if len(poses) > 1 else "goal "
            if self.workspace is not None and not self.workspace.contains(x, y):
                raise MessageError(
                    f"{where}({x:g}, {y:g}) is outside the workspace "
                    f"x={list(self.workspace.x)}, y={list(self.workspace.y)}"
                )
            c = clearance(self.obstacles, np.array([x, y]))
            if c < self.team:
                raise MessageError(
                    f"{where}({x:g}, {y:g}) is {c:.2f} m from an obstacle, closer than "
                    f"safety.team = {self.team:g} m"
                )
        self.on_map.check(poses, MessageError)  # issue 21: refused by the map, goal named


__all__ = ["GoalGate"]
