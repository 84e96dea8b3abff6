"""One exception tree for fleetd and its drivers.

Every error raised on purpose by fleetd derives from :class:`FleetError`, so a caller can catch
the whole family at one boundary. Third-party exceptions (pydantic, proxsuite, python-can,
pyserial, zenoh) are wrapped at the boundary where they arise, to avoid abstraction leakage.
"""

from __future__ import annotations

from typing import Any


class FleetError(Exception):
    """Base class of every error fleetd raises on purpose."""


class ConfigError(FleetError, ValueError):
    """The fleet configuration is invalid.

    Examples: a missing field, a wheel speed limit with min > max, heading weights that do not sum
    to 1, a formation shape whose length differs from the number of robots, an edge list that does
    not make the formation rigid.

    Attributes:
        errors: list of ``(field_path, reason)`` pairs, e.g. ``("robots.0.start.x", "Field
            required")``.
    """

    def __init__(self, message: str, errors: list[tuple[str, str]] | None = None) -> None:
        super().__init__(message)
        self.errors: list[tuple[str, str]] = list(errors or [])


class ControlError(FleetError):
    """The control core was called with inputs it cannot use.

    Examples: a pose array of the wrong shape, NaN in a pose, an unknown stage name, a goal that
    is not a pose or a list of poses.
    """


class NoSolutionFound(ControlError):
    """A QP of the hierarchy did not report "solved".

    The controller never lets this escape :meth:`fleetd.control.Controller.step` (it returns a safe
    command and says so in the result); it is raised by the lower-level solver API and carries the
    problem for a post-mortem.

    Attributes:
        level: index of the level that failed (0-based).
        status: proxsuite's status string.
        problem: the matrices of the failing QP, as a dict of arrays.
    """

    def __init__(self, level: int, status: str, problem: dict[str, Any] | None = None) -> None:
        super().__init__(f"QP of level {level} did not solve: {status}")
        self.level = level
        self.status = status
        self.problem = problem or {}


class PlanningError(ControlError):
    """The team's path planner cannot serve a goal (``fleetd/control/planner.py``).

    Examples: no path keeps the centroid ``safety.team + planning.margin`` from the obstacles;
    the goal (or the start) lies inside an inflated obstacle.
    """


class JobError(ControlError):
    """A transport job cannot be done, or not now (``fleetd/control/jobs.py``).

    Examples: a drop outside the workspace, a slot inside an obstacle, no path from a robot to
    any slot, no path for the payload from the pickup to the drop, another job still running.
    The job is refused before anything moves; the reason names what and where.
    """


class MessageError(FleetError, ValueError):
    """A message on a Zenoh key cannot be used.

    Examples: malformed JSON, a missing or unknown field, a wrong type, NaN or infinity, a
    timestamp from the future, a goal outside the workspace or inside an obstacle's safety
    distance. The message is dropped and counted; nothing else changes.
    """


class DriverError(FleetError):
    """A robot driver or motor backend failed.

    Examples: the serial port cannot be opened, the CAN bus is down, a drive reports a fault, a
    heartbeat is missing, the MCU does not acknowledge a command.
    """


class BackendUnavailable(DriverError):
    """A motor backend name is unknown or its optional dependencies are not installed."""


class DriveFault(DriverError):
    """A motor drive reported a fault (statusword fault bit, EMCY, missing heartbeat).

    The driver stops every wheel and does not move again until the fault is cleared.
    """


class ProtocolError(DriverError, ValueError):
    """Bytes from a device break its protocol.

    Examples: a Husky horizon frame with a bad CRC, a length that does not match its complement,
    a missing STX byte, a truncated frame, a payload of the wrong length for its message type.
    Stream parsers skip and count such frames; the strict decoders raise this error.
    """


class AccessError(FleetError):
    """A request to the operator's console (``fleetd view``'s HTTP API) is refused.

    Examples: a ``POST`` from another site's origin or without a JSON body (403), no operator
    session (401), a wrong token (401), a body over 16 kB (413), too many failed logins (429).
    Nothing is done; the reason goes back to the client and to the view's log.

    Attributes:
        status: the HTTP status code of the answer.
        headers: extra response headers, ``[(name, value), ...]`` (e.g. ``Retry-After``).
    """

    def __init__(self, status: int, message: str, headers: list[tuple[str, str]] | None = None):
        super().__init__(message)
        self.status = int(status)
        self.headers: list[tuple[str, str]] = list(headers or [])
