"""The control core: tasks, the strict-priority HQP and the S1/S2 stages (pure, no I/O).

The entry point is :class:`Controller`; see ``docs/control.md``.
"""

from fleetd.control.controller import Controller, StepResult, parse_goal
from fleetd.control.hqp import (
    HQPProblem,
    HQPSolution,
    HQPSolver,
    Level,
    LevelData,
    WheelMap,
    build_problem,
)
from fleetd.control.stages import (
    ARRIVED,
    ASSEMBLE,
    IDLE,
    RETURN,
    S1,
    S2,
    STAGES,
    WAIT_CONFIRM,
    StageMachine,
)
from fleetd.control.tasks import (
    FleetState,
    FormationTask,
    IndividualMotion,
    IndividualObstacles,
    Inequality,
    InequalityTask,
    KeepOut,
    MotionTargets,
    NavigationTask,
    Objective,
    RobotSeparation,
    Task,
    TeamObstacles,
    WheelSpeedLimit,
)

__all__ = [
    "ARRIVED",
    "ASSEMBLE",
    "IDLE",
    "RETURN",
    "S1",
    "S2",
    "STAGES",
    "WAIT_CONFIRM",
    "Controller",
    "FleetState",
    "FormationTask",
    "HQPProblem",
    "HQPSolution",
    "HQPSolver",
    "IndividualMotion",
    "IndividualObstacles",
    "Inequality",
    "InequalityTask",
    "KeepOut",
    "Level",
    "LevelData",
    "MotionTargets",
    "NavigationTask",
    "Objective",
    "RobotSeparation",
    "StageMachine",
    "StepResult",
    "Task",
    "TeamObstacles",
    "WheelMap",
    "WheelSpeedLimit",
    "build_problem",
    "parse_goal",
]
