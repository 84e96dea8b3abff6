"""The loopback fake backend: a simulated robot in place of the motors (registered as ``fake``).

It integrates the unicycle exactly (:func:`fleetd.kinematics.integrate_unicycle` on
:func:`~fleetd.kinematics.from_wheels`) over each driver tick from the wheel speeds it was
given, starting at the robot's ``start`` pose, and simulates an ideal 2-D lidar against the
config's obstacles: the closest point of each obstacle within ``safety.sensing_range`` of the
robot centre (:func:`fleetd.geometry.sense`, the sensor model of the simulator and the daemon).

Test options (``config.fake``, overridden by keyword options / the CLI):

- ``pose_noise`` [m]: standard deviation of the Gaussian noise added to ``x`` and ``y`` of the
  pose returned by :meth:`FakeBackend.pose`; :attr:`FakeBackend.true_pose` is exact.
- ``latency_ms`` [ms]: a wheel speed command takes effect this long after it is given.
- ``loss_pct`` [%]: share of received commands lost at random; the driver asks
  :meth:`FakeBackend.lose_command` once per received ``cmd`` message.
- ``seed``: seed of the noise and loss generator (None: from the OS).
- ``lidar`` (config only): false = no lidar (``scan()`` is None, the driver publishes no
  obstacle points), like a hardware backend.
- ``lidar_hz`` [Hz] (config ``fake.lidar_hz``, 10): the lidar's scan rate; the driver publishes
  each scan once;
- ``lidar_fail_after_m`` [m], ``lidar_fail_after_s`` [s] (fault injection, ``fleet-driver
  --lidar-fail-after-m`` / ``--lidar-fail-after-s``): the lidar goes silent once the robot has
  truly travelled this far, or this long after the first step: no new scan, the last one keeps
  its stamp (the driver then reports ``sensor_stale`` and publishes no points).
  :meth:`FakeBackend.fail_lidar` and :meth:`FakeBackend.restore_lidar` do it from Python.
- ``drive_timeout_ms`` [ms] (config only): the simulated drive's own watchdog: no wheel command
  for this long and the motors stop by themselves (at that moment of the integration), as a
  real drive's does; a driver process starved of CPU does not leave its robot running.
- ``clock``: the clock that stamps commands, ``time.monotonic`` by default; it must be the clock
  of the ``now`` passed to :meth:`~drivers.backends.base.MotorBackend.step`.

:meth:`FakeBackend.inject_fault` latches a fault (tests of the driver's fault handling) until
:meth:`~drivers.backends.base.MotorBackend.clear_fault`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.backends.base import (
    BackendStatus,
    MotorBackend,
    Scan,
    WheelFeedback,
    register_backend,
)
from fleetd.config import FleetConfig
from fleetd.errors import ConfigError
from fleetd.geometry import sense
from fleetd.kinematics import integrate_one


@register_backend("fake")
class FakeBackend(MotorBackend):
    """A simulated differential-drive robot with exact unicycle integration and an ideal lidar.

    Args:
        config: the fleet config; the robot needs a ``start`` pose.
        robot_index: index of the robot in ``config.robots``.
        **options: ``pose_noise`` [m], ``latency_ms`` [ms], ``loss_pct`` [%], ``seed``,
            ``clock``, ``lidar_fail_after_m`` [m], ``lidar_fail_after_s`` [s] (see the module
            docstring); unknown options are ignored.

    Raises:
        ConfigError: the robot has no start pose, or an option is out of range.

    """

    def __init__(self, config: FleetConfig, robot_index: int, **options: Any) -> None:
        super().__init__(config, robot_index, **options)
        start = config.robots[robot_index].start
        if start is None:
            raise ConfigError(
                f"robot {self.robot_id!r} has no start pose, which the fake backend needs"
            )
        fake = config.fake
        self.pose_noise = _option(options, "pose_noise", fake.pose_noise, 0.0, None)
        self.latency_s = _option(options, "latency_ms", fake.latency_ms, 0.0, None) / 1000.0
        self.loss_pct = _option(options, "loss_pct", fake.loss_pct, 0.0, 100.0)
        seed = options.get("seed", fake.seed)
        self._rng = np.random.default_rng(seed)
        self.clock: Callable[[], float] = options.get("clock") or time.monotonic
        self._lock = threading.Lock()
        self._pose = np.array(start.as_tuple(), dtype=float)  # (3,) [m, m, rad]
        self._wheels = (0.0, 0.0)  # in effect at the motors [rad/s]
        self._wheel_pos = [0.0, 0.0]  # accumulated wheel angles [rad]
        self._pending: deque[tuple[float, float, float]] = deque()  # (t_effect [s], l, r)
        self._now: float | None = None  # time of the last step [s]
        self._fault: str | None = None
        self._counters = {"commands": 0, "commands_lost": 0}
        self._obstacles = config.obstacle_shapes()
        self._lidar = fake.lidar
        self._range = config.safety.sensing_range
        self._fail_after_m = _optional(options, "lidar_fail_after_m", fake.lidar_fail_after_m)
        self._fail_after_s = _optional(options, "lidar_fail_after_s", fake.lidar_fail_after_s)
        self._travelled = 0.0  # true distance travelled [m]
        self._first_step: float | None = None  # time of the first step [s]
        self._lidar_failed = False
        self._last_scan: Scan | None = None
        self._scan_period = 1.0 / _option(options, "lidar_hz", fake.lidar_hz, 1e-3, None)  # [s]
        if self._lidar and self._scan_period * 1e3 >= config.sensing.max_age_ms:
            raise ConfigError(
                f"fake lidar_hz ({1.0 / self._scan_period:g} Hz) scans less often than "
                f"sensing.max_age_ms ({config.sensing.max_age_ms:g} ms): every scan would be "
                "stale before the next"
            )
        self._scan_slot: int | None = None  # the period of the last scan on the clock
        # [s]; 0 = no drive watchdog; never within three driver ticks (the driver sets every tick)
        self._drive_timeout_s = (
            max(fake.drive_timeout_ms / 1e3, 3.0 / config.driver.rate_hz)
            if fake.drive_timeout_ms > 0.0
            else 0.0
        )
        self._last_cmd: float | None = None  # clock time of the last wheel command [s]
        self._counters["drive_timeouts"] = 0

    # --- hooks --------------------------------------------------------------------------
    def _open_internal(self) -> None:
        """Nothing to open: the robot is simulated."""

    def _set_internal(self, left: float, right: float) -> None:
        """Queue wheel speeds [rad/s], effective ``latency_ms`` after now (never retroactive).

        While a fault is latched the motors ignore commands and stay at zero.
        """
        with self._lock:
            if self._fault is not None:
                left, right = 0.0, 0.0  # a faulted drive does not move
            self._last_cmd = self.clock()
            t = self._last_cmd + self.latency_s
            if self._now is not None:
                t = max(t, self._now)
            if self._pending:
                t = max(t, self._pending[-1][0])
            if self.latency_s == 0.0 and self._now is None:
                self._wheels = (left, right)
                return
            self._pending.append((t, left, right))

    def _read_internal(self) -> WheelFeedback | None:
        """Return the wheel speeds in effect [rad/s] and the accumulated wheel angles [rad]."""
        with self._lock:
            t = self._now if self._now is not None else self.clock()
            return WheelFeedback(
                left=self._wheels[0],
                right=self._wheels[1],
                t=t,
                left_pos=self._wheel_pos[0],
                right_pos=self._wheel_pos[1],
            )

    # --- simulation ---------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Integrate the unicycle exactly up to ``now`` [s], switching wheel speeds on time."""
        with self._lock:
            if self._now is None:
                self._now = now
                self._first_step = now
                self._apply_due(now)
                return
            while self._pending and self._pending[0][0] <= now:
                t_eff, left, right = self._pending.popleft()
                self._advance(t_eff)
                self._wheels = (left, right)
            if self._drive_timeout_s > 0.0 and self._last_cmd is not None and not self._pending:
                stop_at = self._last_cmd + self._drive_timeout_s
                if stop_at < now and self._wheels != (0.0, 0.0):  # the drive's own watchdog
                    self._advance(stop_at)
                    self._wheels = (0.0, 0.0)
                    self._counters["drive_timeouts"] += 1
            self._advance(now)

    def _apply_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            _, left, right = self._pending.popleft()
            self._wheels = (left, right)

    def _advance(self, t: float) -> None:
        assert self._now is not None
        dt = t - self._now
        if dt <= 0.0:
            return
        self._now = t
        if self._wheels == (0.0, 0.0):
            return  # at rest: the pose is exactly unchanged
        left, right = self._wheels  # [rad/s]
        r, b = self.params.wheel_radius, self.params.track
        # from_wheels and integrate_unicycle (fleetd/kinematics.py) on one robot, in scalars:
        # the same formulas, without a dozen numpy calls on (1, n) arrays per tick
        v, om = 0.5 * r * (left + right), r * (right - left) / b  # [m/s, rad/s]
        x, y, th = (float(c) for c in self._pose)
        self._pose = np.array(integrate_one(x, y, th, v, om, dt), dtype=float)
        self._travelled += abs(v) * dt
        self._wheel_pos[0] += self._wheels[0] * dt
        self._wheel_pos[1] += self._wheels[1] * dt

    @property
    def true_pose(self) -> tuple[float, float, float]:
        """The exact simulated pose ``(x [m], y [m], theta [rad])``, without noise."""
        with self._lock:
            return (float(self._pose[0]), float(self._pose[1]), float(self._pose[2]))

    @property
    def applied_wheels(self) -> tuple[float, float]:
        """Wheel speeds in effect at the simulated motors now ``(left, right)`` [rad/s]."""
        with self._lock:
            now = self.clock()
            wheels = self._wheels
            for t_eff, left, right in self._pending:
                if t_eff > now:
                    break
                wheels = (left, right)
            return wheels

    def pose(self) -> tuple[float, float, float] | None:
        """Return the simulated pose, Gaussian noise of sigma ``pose_noise`` on x, y [m, m, rad]."""
        x, y, th = self.true_pose
        if self.pose_noise > 0.0:
            with self._lock:
                dx, dy = self._rng.normal(0.0, self.pose_noise, size=2)
            x, y = x + float(dx), y + float(dy)
        return (x, y, th)

    def sensor(self) -> str | None:
        """``"fake lidar"``; None with ``fake.lidar: false``."""
        return "fake lidar" if self._lidar else None

    def read_scan(self) -> Scan | None:
        """A scan of the ideal lidar at the true pose, stamped with the last step's time.

        A new scan once per ``1 / fake.lidar_hz`` of the backend's clock (the periods counted
        from its epoch), the same scan, with its stamp, in between.

        Closest point of each obstacle within ``sensing_range`` of the true centre ``(k, 2)``
        [m]. Once the lidar failed (:meth:`fail_lidar`, ``lidar_fail_after_m``,
        ``lidar_fail_after_s``) the last scan, with its old stamp (None if there was none).
        None with ``fake.lidar: false`` (no sensor, like a hardware backend).
        """
        if not self._lidar:
            return None
        with self._lock:
            t = self._now if self._now is not None else self.clock()
            if not self._lidar_failed:
                by_m = self._fail_after_m is not None and self._travelled >= self._fail_after_m
                by_s = (
                    self._fail_after_s is not None
                    and self._first_step is not None
                    and t - self._first_step >= self._fail_after_s
                )
                self._lidar_failed = by_m or by_s
            if self._lidar_failed:
                return self._last_scan
            slot = math.floor(t / self._scan_period)
            if slot == self._scan_slot and self._last_scan is not None:
                return self._last_scan  # the lidar's next scan is not due yet (lidar_hz)
            self._scan_slot = slot
            x, y = float(self._pose[0]), float(self._pose[1])
        scan = Scan(points=sense(self._obstacles, np.array([[x, y]]), self._range), t=t)
        with self._lock:
            self._last_scan = scan
        return scan

    def scan(self) -> np.ndarray | None:
        """The points of :meth:`read_scan` ``(k, 2)`` [m]; None without a lidar (or no scan)."""
        sc = self.read_scan()
        return None if sc is None else sc.points

    def fail_lidar(self) -> None:
        """The lidar goes silent: no new scan from now on (the last one keeps its stamp)."""
        with self._lock:
            self._lidar_failed = True

    def restore_lidar(self) -> None:
        """The lidar scans again (and the ``lidar_fail_after_*`` triggers are spent)."""
        with self._lock:
            self._lidar_failed = False
            self._fail_after_m = self._fail_after_s = None

    @property
    def lidar_failed(self) -> bool:
        """True once the lidar went silent."""
        with self._lock:
            return self._lidar_failed

    def lose_command(self) -> bool:
        """Whether a received command is lost (probability ``loss_pct`` / 100); counts both."""
        with self._lock:
            self._counters["commands"] += 1
            lost = self.loss_pct > 0.0 and float(self._rng.random()) * 100.0 < self.loss_pct
            if lost:
                self._counters["commands_lost"] += 1
            return lost

    # --- faults -------------------------------------------------------------------------
    def inject_fault(self, reason: str) -> None:
        """Latch a simulated drive fault named ``reason`` and stop the wheels at once."""
        with self._lock:
            self._fault = reason
            self._pending.clear()
            self._wheels = (0.0, 0.0)

    def status(self) -> BackendStatus:
        """Return the latched fault, if any, and the command counters."""
        with self._lock:
            return BackendStatus(fault=self._fault, counters=dict(self._counters))

    def clear_fault(self) -> bool:
        """Clear an injected fault; always succeeds."""
        with self._lock:
            self._fault = None
        return True


def _option(
    options: dict[str, Any], name: str, default: float, lo: float, hi: float | None
) -> float:
    value = options.get(name)
    if value is None:
        value = default
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"fake backend option {name}: not a number: {value!r}") from None
    if not np.isfinite(v) or v < lo or (hi is not None and v > hi):
        bound = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ConfigError(f"fake backend option {name} must be {bound}, got {value!r}")
    return v


def _optional(options: dict[str, Any], name: str, default: float | None) -> float | None:
    value = options.get(name)
    if value is None:
        value = default
    if value is None:
        return None
    return _option({name: value}, name, 0.0, 0.0, None)
