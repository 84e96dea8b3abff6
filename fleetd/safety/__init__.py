"""Pure safety state machines (injected clocks, no I/O), used by the daemon and the drivers.

- :mod:`fleetd.safety.latch`: the one e-stop / resume / fault latch (a generation counter);
- :mod:`fleetd.safety.hold`: when the fleet may move (holds, recovery, re-forming, loop faults);
- :mod:`fleetd.safety.obstacles`: the obstacle points of a tick (the map's known obstacles plus
  the drivers' points, aged and reduced).
"""

from fleetd.safety.hold import FAULT, HOLD, STOPPED, Hold, HoldPolicy, TickHealth
from fleetd.safety.latch import ESTOP, RESTART, ResumeTicket, SafetyLatch, Trip
from fleetd.safety.latch import FAULT as FAULT_TRIP
from fleetd.safety.obstacles import ObstacleMap, ObstacleStats

__all__ = [
    "ESTOP",
    "FAULT",
    "FAULT_TRIP",
    "HOLD",
    "RESTART",
    "STOPPED",
    "Hold",
    "HoldPolicy",
    "ObstacleMap",
    "ObstacleStats",
    "ResumeTicket",
    "SafetyLatch",
    "TickHealth",
    "Trip",
]
