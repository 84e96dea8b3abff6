"""Pose sources of a driver: ``backend``, ``odometry`` and ``external`` (``localization.source``).

- ``backend``: the backend's own pose (the fake backend's simulated pose, with its noise). A
  backend without a pose of its own (CAN, serial) falls back to ``odometry``.
- ``odometry``: dead reckoning from the wheel feedback (accumulated wheel angles when the backend
  measures them, wheel speeds otherwise), integrated exactly as a unicycle from the robot's
  ``start`` pose.
- ``external``: fixes from a localizer (lidar localizer, ROS 2 bridge, motion capture) on a key,
  default ``fleet/<fleet>/robot/<id>/localization``, payload :class:`fleetd.runtime.keys.PoseMsg`
  with ``t`` the time the fix was measured [s]. Between fixes the pose is propagated by odometry;
  a fix is composed with the odometry increments measured after its ``t``, so a late fix does not
  pull the robot back. With no fix yet, or the last one older than ``localization.stale_ms``, the
  pose is stale: :meth:`PoseSource.update` returns None (the driver publishes no pose, so the
  daemon's pose watchdog holds the fleet) and :attr:`PoseSource.stale` is True (the driver's
  ``state`` says ``localization_stale``).

Every source returns a :class:`LocalizedPose` whose ``t`` is the wall-clock time the pose was
measured (``time.time()``) [s].

One SE(2) composition for the drivers (:func:`compose`, :func:`inverse`, :func:`between`) and
one rule for restarts and jumps (:func:`jump_limit`): :class:`Odometry` drops a wheel angle step
no wheel could make, :class:`ReanchoredOdometry` re-anchors a robot's own odometry poses (a ROS 2
``nav_msgs/Odometry``) when they restart at the origin or jump.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.backends.base import MotorBackend, WheelFeedback
from fleetd.config import FleetConfig, LocalizationConfig
from fleetd.errors import ConfigError, MessageError
from fleetd.kinematics import from_wheels, integrate_unicycle, wrap_angle
from fleetd.runtime.keys import Keys, PoseMsg, parse

log = logging.getLogger(__name__)

HISTORY_S = 5.0
"""Odometry increments kept to re-apply after a late external fix [s]."""


@dataclass(frozen=True)
class LocalizedPose:
    """A pose of the robot centre in the world frame.

    Attributes:
        x: [m].
        y: [m].
        theta: heading [rad], wrapped to ``(-pi, pi]``.
        t: wall-clock time of the measurement (``time.time()``) [s].

    """

    x: float
    y: float
    theta: float
    t: float


Pose = tuple[float, float, float]
"""An SE(2) pose or increment ``(x [m], y [m], theta [rad])``."""


def compose(a: Pose, b: Pose) -> Pose:
    """``a (+) b`` in SE(2): pose (or robot-frame increment) ``b`` given in frame ``a``.

    The one SE(2) composition of the drivers (odometry, external fixes, the ROS 2 backend).
    """
    x, y, th = a
    dx, dy, dth = b
    c, s = math.cos(th), math.sin(th)
    return (x + c * dx - s * dy, y + s * dx + c * dy, float(wrap_angle(th + dth)))


def inverse(a: Pose) -> Pose:
    """Invert ``a`` [m, m, rad] in SE(2): composed with ``a`` it gives the identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (-c * a[0] - s * a[1], s * a[0] - c * a[1], float(wrap_angle(-a[2])))


def between(a: Pose, b: Pose) -> Pose:
    """Return the increment from ``a`` to ``b`` in ``a``'s frame: ``compose(a, it) == b``."""
    return compose(inverse(a), b)


JUMP_FACTOR = 2.0
"""A wheel angle step beyond ``JUMP_FACTOR x wheel_speed_max x dt + JUMP_MARGIN_RAD`` is a
jump (no wheel turns twice as fast as its limit) [-]."""
JUMP_MARGIN_RAD = 0.5
"""Slack of the jump test for encoder quantisation and time-stamp jitter [rad]."""
ORIGIN_TOL = 1e-6
"""An odometry pose within this of ``(0, 0, 0)`` in ``x, y`` [m] and ``theta`` [rad] is at its
frame's origin, where a restarted odometry starts again."""
MAX_STAMP_DT_S = 1.0
"""A step between two odometry stamps longer than this is not trusted to widen the jump
bound (a clock that stepped forward) [s]."""


def jump_limit(wheel_speed_max: float, dt: float) -> float:
    """The largest wheel angle step [rad] that is motion, not a jump, over ``dt`` [s].

    ``JUMP_FACTOR x |wheel_speed_max| x dt + JUMP_MARGIN_RAD``, ``wheel_speed_max`` [rad/s]:
    the one jump bound of every odometry (wheel angles and odometry poses).
    """
    return JUMP_FACTOR * abs(wheel_speed_max) * max(0.0, dt) + JUMP_MARGIN_RAD


def wheel_angles(inc: Pose, wheel_radius: float, track: float) -> tuple[float, float]:
    """Wheel angles ``(left, right)`` [rad] of a robot-frame increment ``inc`` [m, m, rad].

    Eq. 21 applied to the step: the travelled distance (the chord, signed by ``dx``) and the
    turn; a sideways step, which no differential drive makes, counts as travel.
    """
    s = math.copysign(math.hypot(inc[0], inc[1]), inc[0])
    half = 0.5 * track * inc[2]
    return ((s - half) / wheel_radius, (s + half) / wheel_radius)


def _at_origin(p: Pose) -> bool:
    return abs(p[0]) <= ORIGIN_TOL and abs(p[1]) <= ORIGIN_TOL and abs(p[2]) <= ORIGIN_TOL


class ReanchoredOdometry:
    """A robot's own odometry poses (its odom frame), made continuous across restarts and jumps.

    A robot base that reports its pose (a ROS 2 ``nav_msgs/Odometry``) starts its odom frame
    again at the origin when its node restarts, and an EKF can jump. :meth:`update` returns the
    pose in one continuous frame (the frame of the first sample) and re-anchors, as
    :class:`Odometry` does with wheel angles, on a sample that

    - lands on the origin (``ORIGIN_TOL``) when the one before did not: a **restart**
      (:attr:`restarts`);
    - or steps further than any wheel could turn (:func:`wheel_angles` of the step beyond
      :func:`jump_limit`, with ``dt`` the time between the samples' receipt, or between their
      stamps when that is longer and below ``MAX_STAMP_DT_S``): a **restart** when the sample
      is itself within that bound of the origin (a restarted odometry that moved on already),
      else a **jump** (:attr:`jumps`).

    The bound is the robot's wheel limit, not the commands it was sent: a joystick override
    moves the robot without them, and the wheel limit still bounds that motion. The step of a
    re-anchored sample is dropped (the pose stays where it was; the next step is measured from
    the new sample), so one sample's motion is lost per event.

    Args:
        wheel_radius: ``r`` [m].
        track: ``b`` [m].
        wheel_speed_max: the largest wheel speed the robot can reach [rad/s]; None = only the
            restart test.

    """

    def __init__(
        self, wheel_radius: float, track: float, wheel_speed_max: float | None = None
    ) -> None:
        self.r = wheel_radius
        self.b = track
        self.wheel_speed_max = wheel_speed_max
        self.anchor: Pose = (0.0, 0.0, 0.0)
        """Where the robot's current odom frame lies in the continuous frame [m, m, rad]."""
        self.pose: Pose | None = None
        """The continuous pose after the last sample, None before the first [m, m, rad]."""
        self.restarts = 0
        """Samples back at the origin of the odom frame (a restarted odometry), re-anchored."""
        self.jumps = 0
        """Samples further than any wheel could turn since the last one, re-anchored."""
        self._last: tuple[float, float | None, Pose] | None = None  # (received, stamp, raw)

    def _wheel_step(self, inc: Pose) -> float:
        dl, dr = wheel_angles(inc, self.r, self.b)
        return max(abs(dl), abs(dr))

    def update(self, raw: Pose, received: float, stamp: float | None = None) -> Pose:
        """Take one odometry pose; return the continuous pose [m, m, rad].

        Args:
            raw: the pose in the robot's odom frame [m, m, rad].
            received: when it arrived, ``time.monotonic()`` [s].
            stamp: its own stamp [s] (the robot's clock), None when it has none.

        """
        last, self._last = self._last, (received, stamp, raw)
        if last is None or self.pose is None:
            self.pose = compose(self.anchor, raw)
            return self.pose
        t0, s0, prev = last
        event = None
        if _at_origin(raw) and not _at_origin(prev):
            event = "restart"
        elif self.wheel_speed_max is not None:
            dt = received - t0
            if stamp is not None and s0 is not None and 0.0 < stamp - s0 <= MAX_STAMP_DT_S:
                dt = max(dt, stamp - s0)
            limit = jump_limit(self.wheel_speed_max, dt)
            if self._wheel_step(between(prev, raw)) > limit:
                # a restart whose first sample already moved on from the origin, or a jump
                event = "restart" if self._wheel_step(raw) <= limit else "jump"
        if event is not None:
            self.anchor = compose(self.pose, inverse(raw))
            if event == "restart":
                self.restarts += 1
            else:
                self.jumps += 1
            log.warning(
                "odometry %s: (%.3f, %.3f, %.3f) -> (%.3f, %.3f, %.3f) in the odom frame: "
                "re-anchored, the pose goes on from (%.3f, %.3f, %.3f)",
                event,
                *prev,
                *raw,
                *self.pose,
            )
        self.pose = compose(self.anchor, raw)
        return self.pose


class Odometry:
    """Dead reckoning from wheel feedback, exact unicycle arcs between feedback samples.

    A wheel angle step that no wheel could make in one sample (more than ``JUMP_FACTOR x
    wheel_speed_max x dt + JUMP_MARGIN_RAD``: an MCU reset, a drive reboot, an encoder
    roll-over) is dropped and counted in :attr:`jumps`; odometry re-anchors on the new sample
    (the pose stays where it was, the next step is measured from the new angles).

    Args:
        start: initial pose ``(x [m], y [m], theta [rad])``.
        wheel_radius: ``r`` [m].
        track: ``b`` [m].
        wheel_speed_max: the largest wheel speed the robot can reach [rad/s]; None = no jump
            check.

    """

    def __init__(
        self,
        start: tuple[float, float, float],
        wheel_radius: float,
        track: float,
        wheel_speed_max: float | None = None,
    ) -> None:
        self.pose = np.array(start, dtype=float)  # (3,) [m, m, rad]
        self.r = wheel_radius
        self.b = track
        self.wheel_speed_max = wheel_speed_max
        self._last: WheelFeedback | None = None
        self.invalid = 0
        """Feedback samples rejected (non-finite, time going backwards)."""
        self.jumps = 0
        """Wheel angle steps no wheel could make, dropped (odometry re-anchored)."""

    def advance(self, fb: WheelFeedback | None) -> tuple[float, float, float] | None:
        """Integrate up to ``fb.t``; return the robot-frame increment, None when nothing moved."""
        if fb is None:
            return None
        values = [fb.left, fb.right, fb.t]
        if fb.left_pos is not None and fb.right_pos is not None:
            values += [fb.left_pos, fb.right_pos]
        if not all(math.isfinite(v) for v in values):
            self.invalid += 1
            return None
        last, self._last = self._last, fb
        if last is None:
            return None
        dt = fb.t - last.t
        if dt < 0.0:
            self.invalid += 1
            return None
        if dt == 0.0:
            return None
        if (
            fb.left_pos is not None
            and fb.right_pos is not None
            and last.left_pos is not None
            and last.right_pos is not None
        ):
            dl, dr = fb.left_pos - last.left_pos, fb.right_pos - last.right_pos  # [rad]
            if self.wheel_speed_max is not None:
                limit = jump_limit(self.wheel_speed_max, dt)
                if max(abs(dl), abs(dr)) > limit:
                    self.jumps += 1
                    log.warning(
                        "odometry: wheel angle step (%.3f, %.3f) rad in %.3f s exceeds %.3f rad "
                        "(reset or roll-over?): dropped, re-anchored",
                        dl,
                        dr,
                        dt,
                        limit,
                    )
                    return None  # self._last is the new sample: the next step starts there
            wl = dl / dt  # mean wheel speeds [rad/s]
            wr = dr / dt
        else:
            wl = 0.5 * (fb.left + last.left)
            wr = 0.5 * (fb.right + last.right)
        u = from_wheels(np.array([[wl, wr]]), self.r, self.b)  # (1, 2) [m/s, rad/s]
        inc = integrate_unicycle(np.zeros((1, 3)), u, dt)[0]
        inc_t = (float(inc[0]), float(inc[1]), float(inc[2]))
        self.pose = np.array(compose((self.pose[0], self.pose[1], self.pose[2]), inc_t))
        return inc_t

    def reset(self, pose: np.ndarray) -> None:
        """Set the pose [m, m, rad], keeping the feedback reference."""
        self.pose = np.asarray(pose, dtype=float).copy()


class PoseSource(ABC):
    """Where the driver's published pose comes from; :meth:`update` is called once a tick."""

    name: str = ""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {}

    @property
    def stale(self) -> bool:
        """True when the source has no fresh pose (the driver then publishes none)."""
        return False

    @abstractmethod
    def update(
        self, backend: MotorBackend, fb: WheelFeedback | None, mono: float, wall: float
    ) -> LocalizedPose | None:
        """Return the pose at this tick, or None when there is none to publish.

        Args:
            backend: the motor backend.
            fb: this tick's wheel feedback (``fb.t`` on the monotonic clock), or None.
            mono: this tick's ``time.monotonic()`` [s].
            wall: this tick's ``time.time()`` [s].

        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release subscriptions."""


class BackendPoseSource(PoseSource):
    """The backend's own pose (the fake backend's simulated pose), stamped when read."""

    name = "backend"

    def update(
        self, backend: MotorBackend, fb: WheelFeedback | None, mono: float, wall: float
    ) -> LocalizedPose | None:
        """``backend.pose()`` stamped with ``wall``."""
        p = backend.pose()
        if p is None or not all(math.isfinite(v) for v in p):
            self.counters["pose_invalid"] = self.counters.get("pose_invalid", 0) + 1
            return None
        return LocalizedPose(float(p[0]), float(p[1]), float(wrap_angle(p[2])), wall)


def _feedback_wall_time(fb: WheelFeedback | None, mono: float, wall: float) -> float:
    if fb is None or not math.isfinite(fb.t):
        return wall
    return wall - max(0.0, mono - fb.t)


class OdometrySource(PoseSource):
    """Dead reckoning from the wheel feedback, from the robot's ``start`` pose.

    Args:
        start: initial pose ``(x [m], y [m], theta [rad])``.
        wheel_radius: ``r`` [m].
        track: ``b`` [m].

    """

    name = "odometry"

    def __init__(
        self,
        start: tuple[float, float, float],
        wheel_radius: float,
        track: float,
        wheel_speed_max: float | None = None,
    ) -> None:
        super().__init__()
        self.odometry = Odometry(start, wheel_radius, track, wheel_speed_max)

    def update(
        self, backend: MotorBackend, fb: WheelFeedback | None, mono: float, wall: float
    ) -> LocalizedPose | None:
        """Return the odometry pose, stamped with the feedback's measurement time."""
        self.odometry.advance(fb)
        self.counters["odometry_invalid"] = self.odometry.invalid
        self.counters["odometry_jumps"] = self.odometry.jumps
        x, y, th = (float(v) for v in self.odometry.pose)
        return LocalizedPose(x, y, th, _feedback_wall_time(fb, mono, wall))


class ExternalPoseSource(PoseSource):
    """Fixes from a localizer on ``key``, propagated by odometry between fixes.

    Args:
        session: the driver's Zenoh session.
        key: key expression of the fixes (:class:`~fleetd.runtime.keys.PoseMsg` payloads).
        start: odometry's initial pose (unused for publishing until the first fix) [m, m, rad].
        wheel_radius: ``r`` [m].
        track: ``b`` [m].
        stale_ms: a fix older than this makes the pose stale [ms].
        future_tolerance_ms: a fix stamped further than this in the future is dropped [ms].
        clock: wall clock for the callback's checks (``time.time``).
        wheel_speed_max: the largest wheel speed [rad/s] for odometry's jump check (None =
            none).

    """

    name = "external"

    def __init__(
        self,
        session: Any,
        key: str,
        start: tuple[float, float, float],
        wheel_radius: float,
        track: float,
        stale_ms: float,
        future_tolerance_ms: float,
        clock: Any = None,
        wheel_speed_max: float | None = None,
    ) -> None:
        super().__init__()
        self.key = key
        self.odometry = Odometry(start, wheel_radius, track, wheel_speed_max)
        self.stale_s = stale_ms / 1000.0
        self.future_s = future_tolerance_ms / 1000.0
        self._clock = clock or time.time
        self._lock = threading.Lock()
        self._pending: PoseMsg | None = None
        self._last_fix_t: float | None = None  # measurement time of the newest accepted fix [s]
        self._has_fix = False
        self._stale = True
        self._history: deque[tuple[float, tuple[float, float, float]]] = deque()
        self.counters = {"fixes": 0, "fixes_invalid": 0, "fixes_dropped": 0}
        self._sub = session.declare_subscriber(key, self._on_fix) if session is not None else None

    def _on_fix(self, sample: Any) -> None:
        try:
            msg = parse(PoseMsg, sample.payload.to_bytes())
        except MessageError:
            with self._lock:
                self.counters["fixes_invalid"] += 1
            return
        self.offer(msg)

    def offer(self, msg: PoseMsg) -> bool:
        """Accept a fix unless it is from the future, older than the last one, or too old."""
        now = self._clock()
        with self._lock:
            newest = self._last_fix_t
            if (
                msg.t > now + self.future_s
                or now - msg.t > HISTORY_S
                or (newest is not None and msg.t <= newest)
            ):
                self.counters["fixes_dropped"] += 1
                return False
            self._last_fix_t = msg.t
            self._pending = msg
            self.counters["fixes"] += 1
            return True

    @property
    def stale(self) -> bool:
        """True before the first fix and when the last fix is older than ``stale_ms``."""
        return self._stale

    def update(
        self, backend: MotorBackend, fb: WheelFeedback | None, mono: float, wall: float
    ) -> LocalizedPose | None:
        """Return the last fix composed with the odometry since its ``t``; None while stale."""
        inc = self.odometry.advance(fb)
        t_meas = _feedback_wall_time(fb, mono, wall)
        if inc is not None:
            self._history.append((t_meas, inc))
        while self._history and self._history[0][0] < wall - HISTORY_S:
            self._history.popleft()
        with self._lock:
            fix, self._pending = self._pending, None
            last_t = self._last_fix_t
        if fix is not None:
            pose = np.array([fix.x, fix.y, float(wrap_angle(fix.theta))])
            for t_inc, d in self._history:
                if t_inc > fix.t:
                    pose = np.array(compose((pose[0], pose[1], pose[2]), d))
            self.odometry.reset(pose)
            self._has_fix = True
        self._stale = not self._has_fix or last_t is None or wall - last_t > self.stale_s
        self.counters["odometry_invalid"] = self.odometry.invalid
        self.counters["odometry_jumps"] = self.odometry.jumps
        if self._stale:
            return None
        x, y, th = (float(v) for v in self.odometry.pose)
        return LocalizedPose(x, y, th, t_meas)

    def close(self) -> None:
        """Undeclare the subscriber."""
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # the session may be closed already
                pass
            self._sub = None


def localization_config(config: FleetConfig, robot_index: int) -> LocalizationConfig:
    """Return the robot's ``localization`` section, else the fleet's."""
    return config.robots[robot_index].localization or config.localization


def localization_key(config: FleetConfig, robot_index: int, keys: Keys | None = None) -> str:
    """The key robot ``robot_index``'s external pose fixes arrive on.

    ``localization.key`` of the robot, else of the fleet, else
    ``fleet/<fleet>/robot/<id>/localization``. The secure router's access rules
    (``tools/secure_zenoh.py``) are made from the same function.
    """
    keys = keys or Keys(config.fleet)
    lc = localization_config(config, robot_index)
    return lc.key or keys.localization(config.robots[robot_index].id)


def make_pose_source(
    config: FleetConfig,
    robot_index: int,
    backend: MotorBackend,
    session: Any,
    keys: Keys | None = None,
) -> PoseSource:
    """Build the configured pose source of robot ``robot_index``.

    ``backend`` falls back to ``odometry`` when ``backend.pose()`` is None.

    Raises:
        ConfigError: ``odometry`` or ``external`` without a ``start`` pose for the robot.

    """
    lc = localization_config(config, robot_index)
    entry = config.robots[robot_index]
    params = config.robot_params(robot_index)
    source = lc.source
    if source == "backend":
        if backend.pose() is not None:
            return BackendPoseSource()
        source = "odometry"
    if source == "odometry" and entry.start is None:
        raise ConfigError(
            f"robots.{robot_index}.start: localization source odometry needs the robot's "
            "start pose (where dead reckoning begins)"
        )
    start = entry.start.as_tuple() if entry.start is not None else (0.0, 0.0, 0.0)
    vmax = max(abs(params.wheel_speed_max), abs(params.wheel_speed_min))  # [rad/s]
    if source == "odometry":
        return OdometrySource(start, params.wheel_radius, params.track, vmax)
    return ExternalPoseSource(
        session,
        localization_key(config, robot_index, keys),
        start,
        params.wheel_radius,
        params.track,
        lc.stale_ms,
        config.watchdog.future_tolerance_ms,
        wheel_speed_max=vmax,
    )
