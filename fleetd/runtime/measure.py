"""Formation error, centroid and team heading of measured poses (ticks without a control step).

The daemon shows these figures on every tick (telemetry, status); on a HOLD or STOPPED tick no
:meth:`Controller.step <fleetd.control.Controller.step>` computes them, so they are measured from
the poses with the control core's own tasks, and the planner measures the team's pose for a goal
the same way.
"""

from __future__ import annotations

import numpy as np

from fleetd.config import FleetConfig


class Measure:
    """Formation error, centroid and team heading of poses, for ticks without a control step.

    Uses the control core's own tasks (:class:`~fleetd.control.FormationTask`,
    :class:`~fleetd.control.NavigationTask`), so the figures match the controller's.
    """

    def __init__(self, config: FleetConfig) -> None:
        from fleetd.control import FleetState, NavigationTask
        from fleetd.control.controller import formation_error_of, make_formation_task

        n = len(config.robots)
        shape = np.asarray(config.formation.shape, dtype=float)
        self.offsets = np.array([config.robot_params(i).offset for i in range(n)])
        self.state = FleetState
        self.formation = make_formation_task(config)  # follows formation.task (issue 14)
        self.error_of = formation_error_of
        self.navigation = NavigationTask.from_shape(shape, config.heading_weights(), 1.0, 1.0)

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Return ``(formation_error (m,) [m], centroid (2,) [m], heading [rad])``.

        None when a pose is missing (NaN).
        """
        if not np.isfinite(poses).all():
            return None
        st = self.state.from_poses(poses, self.offsets)
        fe = np.asarray(self.error_of(self.formation, st), dtype=float)
        return fe, np.asarray(st.centroid, dtype=float), self.navigation.team_heading(st)


__all__ = ["Measure"]
