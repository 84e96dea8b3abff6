"""Control tasks, one a module: an error and its Jacobian w.r.t. offset-point velocities."""

from fleetd.control.tasks.base import (
    FleetState,
    Inequality,
    InequalityTask,
    Objective,
    Task,
)
from fleetd.control.tasks.formation import FormationTask
from fleetd.control.tasks.formation_frame import FrameFormationTask
from fleetd.control.tasks.individual import IndividualMotion, MotionTargets
from fleetd.control.tasks.navigation import NavigationTask, heading_offset
from fleetd.control.tasks.obstacles import IndividualObstacles, TeamObstacles
from fleetd.control.tasks.separation import KeepOut, RobotSeparation
from fleetd.control.tasks.wheel_limits import WheelSpeedLimit

__all__ = [
    "FleetState",
    "FormationTask",
    "FrameFormationTask",
    "IndividualMotion",
    "IndividualObstacles",
    "Inequality",
    "InequalityTask",
    "KeepOut",
    "MotionTargets",
    "NavigationTask",
    "Objective",
    "RobotSeparation",
    "Task",
    "TeamObstacles",
    "WheelSpeedLimit",
    "heading_offset",
]
