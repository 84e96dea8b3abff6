"""The motor backend interface and its registry.

A backend only sets and reads wheel speeds; the :class:`drivers.driver.Driver` owns the loop, the
deadman, e-stop, clamping and publishing. Backends register by name::

    @register_backend("fake")
    class FakeBackend(MotorBackend): ...

and :func:`get_backend` returns the class, or raises :class:`BackendUnavailable` listing the
names that are available and how to install the rest.
"""

from __future__ import annotations

import importlib
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, ClassVar, TypeVar

import numpy as np

from fleetd.config import FleetConfig
from fleetd.errors import BackendUnavailable


@dataclass(frozen=True)
class WheelFeedback:
    """What a backend measured.

    Attributes:
        left: left wheel speed [rad/s].
        right: right wheel speed [rad/s].
        t: time of the measurement, ``time.monotonic()`` clock of the driver [s].
        left_pos: left wheel angle, accumulated [rad] (None when not measured).
        right_pos: right wheel angle, accumulated [rad] (None when not measured).
    """

    left: float
    right: float
    t: float
    left_pos: float | None = None
    right_pos: float | None = None


@dataclass(frozen=True)
class Scan:
    """One scan of the robot's sensor, as obstacle points.

    Attributes:
        points: obstacle points in the world frame ``(k, 2)`` [m]; empty = nothing seen.
        t: when the scan was taken, ``time.monotonic()`` clock of the driver [s] (its own stamp,
            not the time it was read).
    """

    points: np.ndarray
    t: float


@dataclass
class BackendStatus:
    """Health of a backend.

    Attributes:
        fault: None when healthy, else a human-readable reason (the robot must not move).
        counters: named event counters (e.g. ``crc_errors``, ``resends``, ``emcy``).
        estop: None, or why the robot's own e-stop (MCU or drive input) holds it; published in
            the driver's ``state`` as ``hardware_estop`` (the daemon holds the fleet).
        warnings: standing conditions an operator must know that do not stop the robot
            (published in ``state.warnings``).
        hold: None, or why the robot must not move right now, for a reason that clears by
            itself (e.g. a ROS 2 robot's odometry went silent): the driver commands zero while
            it is set, without latching, and lists it in ``state.warnings``.
    """

    fault: str | None = None
    counters: dict[str, int] = field(default_factory=dict)
    estop: str | None = None
    warnings: list[str] = field(default_factory=list)
    hold: str | None = None


class MotorBackend(ABC):
    """Sets and reads the wheel speeds of one robot.

    Subclasses implement the underscore hooks; the public methods are written once here.
    ``close()`` is safe to call twice, and the backend is a context manager.

    Args:
        config: the fleet config.
        robot_index: index of this robot in ``config.robots``.
        options: backend-specific options from the command line (override the config).
    """

    name: ClassVar[str] = ""

    def __init__(self, config: FleetConfig, robot_index: int, **options: Any) -> None:
        self.config = config
        self.robot_index = robot_index
        self.robot_id = config.robots[robot_index].id
        self.params = config.robot_params(robot_index)
        self.options = options
        self._open = False
        self._closed = False

    # --- public API, written once -------------------------------------------------------
    def open(self) -> None:
        """Open the hardware link and bring the motors to a state where they accept speeds."""
        if self._open:
            return
        self._open_internal()
        self._open = True

    def set_wheel_speeds(self, left: float, right: float) -> None:
        """Command wheel speeds [rad/s]; the caller has already clamped them to the limits."""
        if not (np.isfinite(left) and np.isfinite(right)):
            left, right = 0.0, 0.0
        self._set_internal(float(left), float(right))

    def read_wheel_speeds(self) -> WheelFeedback | None:
        """Latest measured wheel speeds, or None when nothing was measured yet."""
        return self._read_internal()

    def pose(self) -> tuple[float, float, float] | None:
        """The backend's own pose estimate ``(x [m], y [m], theta [rad])``, if it has one.

        The fake backend returns its simulated pose; hardware backends return None and the
        driver's localization (odometry or external fixes) provides the pose.
        """
        return None

    def scan(self) -> np.ndarray | None:
        """Obstacle points seen by the robot's sensor, world frame ``(k, 2)`` [m].

        None (the default) when the backend has no sensor: the driver then publishes nothing on
        ``robot/<id>/obstacles``, which leaves the key to a separate sensor process (and the
        daemon adds the configured obstacles itself). An empty array means "nothing seen".
        A backend whose scans carry their own stamp overrides :meth:`read_scan` and
        :meth:`sensor` instead.
        """
        return None

    def sensor(self) -> str | None:
        """What the robot's sensor is, for reasons (``"scan topic /r1/scan"``); None: no sensor.

        The default names the backend when it overrides :meth:`scan`.
        """
        return None if type(self).scan is MotorBackend.scan else f"{self.name} backend scan"

    def read_scan(self) -> Scan | None:
        """The newest scan with its own stamp; None without a sensor or before the first scan.

        The driver publishes a scan once, stamped with :attr:`Scan.t`, and none while the newest
        one is older than ``sensing.max_age_ms``. The default wraps :meth:`scan`, stamped when
        it is read.
        """
        pts = self.scan()
        if pts is None:
            return None
        return Scan(np.asarray(pts, dtype=float).reshape(-1, 2), time.monotonic())

    def status(self) -> BackendStatus:
        """Fault state and counters."""
        return BackendStatus()

    def clear_fault(self) -> bool:
        """Try to clear a latched fault; True when the backend is healthy afterwards."""
        return self.status().fault is None

    def step(self, now: float) -> None:  # noqa: B027 - optional hook, no-op by default
        """Called once per driver tick with the driver's monotonic time [s] (I/O pumping)."""

    def close(self) -> None:
        """Stop the wheels and release the hardware. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._open:
            try:
                self._set_internal(0.0, 0.0)
            finally:
                self._close_internal()

    def __enter__(self) -> MotorBackend:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- hooks --------------------------------------------------------------------------
    @abstractmethod
    def _open_internal(self) -> None:
        """Open the link (port, bus, simulated device)."""

    @abstractmethod
    def _set_internal(self, left: float, right: float) -> None:
        """Send wheel speeds [rad/s] to the motors."""

    @abstractmethod
    def _read_internal(self) -> WheelFeedback | None:
        """Return the latest measured wheel speeds."""

    def _close_internal(self) -> None:  # noqa: B027 - optional hook
        """Release the link."""


B = TypeVar("B", bound=type[MotorBackend])

_REGISTRY: dict[str, type[MotorBackend]] = {}
# Where each known backend lives and which extra installs its dependencies.
_KNOWN: dict[str, tuple[str, str]] = {
    "fake": ("drivers.backends.fake", ""),
    "can": ("drivers.backends.cia402", "can"),
    "serial": ("drivers.backends.husky", "serial"),
    "ros2": ("drivers.backends.ros2", "ros2"),
}


def register_backend(name: str) -> Callable[[B], B]:
    """Class decorator registering a backend under ``name``."""

    def deco(cls: B) -> B:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def get_backend(name: str) -> type[MotorBackend]:
    """The backend class registered as ``name``, importing its module on first use.

    Raises:
        BackendUnavailable: unknown name, or its optional dependencies are missing.
    """
    if name not in _REGISTRY and name in _KNOWN:
        module, extra = _KNOWN[name]
        try:
            importlib.import_module(module)
        except ImportError as exc:
            hint = f" (pip install 'fleetd[{extra}]')" if extra else ""
            raise BackendUnavailable(
                f"backend {name!r} needs {exc.name or 'a missing module'}{hint}"
            ) from None
    if name not in _REGISTRY:
        raise BackendUnavailable(
            f"unknown backend {name!r}; known: {sorted(set(_KNOWN) | set(_REGISTRY))}"
        )
    return _REGISTRY[name]
