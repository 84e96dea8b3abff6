"""Pure safety state machines (injected clocks, no I/O), used by the daemon and the drivers.

- :mod:`fleetd.safety.latch`: the one e-stop / resume / fault latch (a generation counter);
- :mod:`fleetd.safety.hold`: when the fleet may move (holds, recovery, re-forming, loop faults);
- :mod:`fleetd.safety.obstacles`: the obstacle points of a tick (the map's known obstacles plus
  the drivers' points, aged and reduced);
- :mod:`fleetd.safety.jumps`: the pose-jump latch (a pose that jumped is never accepted without
  an operator's resume);
- :mod:`fleetd.safety.sensors`: a sensing robot without fresh points holds the fleet;
- :mod:`fleetd.safety.deadman`: a robot in deadman while the daemon commands it holds the fleet;
- :mod:`fleetd.safety.neighbours`: the other teams' robots, kept with their age and grown by it.
"""

from fleetd.safety.deadman import DeadmanWatch
from fleetd.safety.hold import FAULT, HOLD, STOPPED, Hold, HoldPolicy, TickHealth
from fleetd.safety.jumps import JumpTrip, PoseJumps
from fleetd.safety.latch import ESTOP, RESTART, ResumeTicket, SafetyLatch, Trip
from fleetd.safety.latch import FAULT as FAULT_TRIP
from fleetd.safety.neighbours import Neighbours
from fleetd.safety.obstacles import ObstacleMap, ObstacleStats
from fleetd.safety.sensors import sensor_problem

__all__ = [
    "ESTOP",
    "FAULT",
    "FAULT_TRIP",
    "HOLD",
    "RESTART",
    "STOPPED",
    "DeadmanWatch",
    "Hold",
    "HoldPolicy",
    "JumpTrip",
    "Neighbours",
    "ObstacleMap",
    "ObstacleStats",
    "PoseJumps",
    "ResumeTicket",
    "SafetyLatch",
    "TickHealth",
    "Trip",
    "sensor_problem",
]
