"""A ROS 2 robot over Zenoh (registered as ``ros2``): ``cmd_vel`` out, odometry and scans in.

The robot keeps its own ROS 2 stack (a Clearpath Husky on the stock stack, a TurtleBot 4, any
robot that takes ``cmd_vel``); this backend talks to it directly over Zenoh, either to its
``rmw_zenohd`` router (``ros2.transport: rmw_zenoh``) or to a ``zenoh-bridge-ros2dds``
(``bridge``), in its own client session (``ros2.connect``, multicast scouting off), separate
from the driver's fleet session. The :class:`~drivers.driver.Driver` keeps the loop, deadman,
e-stop and clamping; this backend only translates:

- **Commands**: the wheel speeds of each tick [rad/s] become ``(v, omega)``
  (:func:`fleetd.kinematics.from_wheels` with the robot's ``wheel_radius`` and ``track``),
  published as ``geometry_msgs/msg/TwistStamped`` (zero stamp unless ``ros2.stamp_commands``)
  or ``Twist`` on the robot's command topic, every tick: zero under deadman, e-stop, fault and at
  :meth:`~drivers.backends.base.MotorBackend.close`. With rmw_zenoh each sample carries the
  attachment a ROS 2 subscriber requires (sequence from 1, source timestamp, a random GID).
- **Pose**: ``start`` composed with the odometry (``nav_msgs/msg/Odometry`` on ``odom_topic``,
  which starts at the robot's own origin; re-anchored when it restarts there or jumps,
  :class:`~drivers.localization.ReanchoredOdometry`, counted as ``odom_restarts`` /
  ``odom_jumps``), or, when ``pose_topic`` is set, its last fix
  (``geometry_msgs/msg/PoseWithCovarianceStamped``, already in the world frame) moved on by the
  odometry since.
  :meth:`Ros2Backend.open` waits up to ``ros2.odom_timeout_ms`` for the first odometry (and
  pose), so the driver uses this pose (``localization.source: backend``);
  :meth:`Ros2Backend.pose` returns None once it is stale (``ros2.odom_stale_ms``,
  ``ros2.pose_stale_ms``): the driver then publishes no pose and the daemon's watchdog holds
  the fleet. No odometry for ``odom_stale_ms`` is a :attr:`BackendStatus.hold`: the driver
  sends zero ``cmd_vel`` at its next tick, whatever the daemon commands.
- **Wheel speeds**: from the odometry's twist (:func:`fleetd.kinematics.to_wheels`).
- **The robot's e-stop**: ``std_msgs/msg/Bool`` on ``estop_topic`` when set, true while engaged:
  :attr:`~drivers.backends.base.BackendStatus.estop` (the driver commands zero and reports
  ``hardware_estop``; the daemon holds the fleet). Never heard is unknown, and held the same way.
- **Obstacles**: ``sensor_msgs/msg/LaserScan`` on ``scan_topic``: the nearest
  ``max_scan_points`` returns within ``safety.sensing_range``, placed in the world with the pose at
  the scan's stamp (odometry history, bounded whatever the stamps), the laser at ``scan_pose`` on
  the robot; :meth:`Ros2Backend.read_scan` keeps the scan's stamp (the driver publishes nothing
  once it is older than ``sensing.max_age_ms``), and :meth:`Ros2Backend.open` waits for the
  first scan too.

Keys, wire format and the bring-up on a real robot: ``docs/ros2.md``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from drivers import ros2_wire as wire
from drivers.backends.base import (
    BackendStatus,
    MotorBackend,
    Scan,
    WheelFeedback,
    register_backend,
)
from drivers.backends.options import robot_section
from drivers.localization import ReanchoredOdometry, compose, inverse
from fleetd.config import FleetConfig, Ros2Config
from fleetd.errors import ConfigError, DriverError, MessageError
from fleetd.kinematics import from_wheels, to_wheels

log = logging.getLogger(__name__)

HISTORY_S = 2.0
"""Odometry poses kept to place a scan at the pose of its stamp, by receipt time [s]."""
HISTORY_MAX = 1000
"""At most this many odometry poses kept, whatever the robot's stamps (zero stamps, a clock
stepping back): 2 s at 500 Hz."""

Pose = tuple[float, float, float]


def yaw(q: Any) -> float:
    """Heading [rad] of a ``geometry_msgs/Quaternion`` (rotation about z)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def stamp_s(header: Any) -> float:
    """A ``std_msgs/Header`` stamp [s]."""
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def ros2_settings(
    config: FleetConfig, robot_index: int, overrides: dict[str, Any] | None = None
) -> Ros2Config:
    """The robot's ``ros2`` section: fleet ``ros2:``, its own ``robots[i].ros2``, CLI overrides."""
    section: Ros2Config = robot_section(config, robot_index, "ros2", overrides)
    return section


class Ros2Keys:
    """Every key expression of one robot's ROS 2 topics.

    Args:
        rc: the robot's merged ``ros2`` section.
    """

    def __init__(self, rc: Ros2Config) -> None:
        self.rc = rc
        self.cmd_type = wire.TWIST_STAMPED if rc.cmd_type == "TwistStamped" else wire.TWIST
        self.cmd_topic = wire.full_name(rc.namespace, rc.cmd_topic)
        self.odom_topic = wire.full_name(rc.namespace, rc.odom_topic)
        self.pose_topic = wire.full_name(rc.namespace, rc.pose_topic) if rc.pose_topic else None
        self.scan_topic = wire.full_name(rc.namespace, rc.scan_topic) if rc.scan_topic else None
        self.estop_topic = wire.full_name(rc.namespace, rc.estop_topic) if rc.estop_topic else None

    def key(self, topic: str, msgtype: str) -> str:
        """The key of fully qualified ``topic`` carrying ``msgtype`` for this transport."""
        if self.rc.transport == "bridge":
            return wire.bridge_key(topic, self.rc.bridge_namespace)
        return wire.rmw_zenoh_key(self.rc.domain_id, topic, msgtype, self.rc.distro)

    @property
    def cmd(self) -> str:
        """Key of the velocity command."""
        return self.key(self.cmd_topic, self.cmd_type)

    @property
    def odom(self) -> str:
        """Key of the odometry."""
        return self.key(self.odom_topic, wire.ODOMETRY)

    @property
    def pose(self) -> str | None:
        """Key of the world-frame pose, or None."""
        return self.key(self.pose_topic, wire.POSE_COV_STAMPED) if self.pose_topic else None

    @property
    def scan(self) -> str | None:
        """Key of the laser scan, or None."""
        return self.key(self.scan_topic, wire.LASER_SCAN) if self.scan_topic else None

    @property
    def estop(self) -> str | None:
        """Key of the robot's e-stop state, or None."""
        return self.key(self.estop_topic, wire.BOOL) if self.estop_topic else None


@register_backend("ros2")
class Ros2Backend(MotorBackend):
    """A ROS 2 robot: Twist / TwistStamped out, Odometry (and a pose, a LaserScan) in.

    Args:
        config: the fleet config; the robot needs a ``start`` pose unless ``ros2.pose_topic``.
        robot_index: index of the robot in ``config.robots``.
        **options: ``connect`` (list of endpoints, overrides ``ros2.connect``), ``simulate``
            (must be false: the stand-in robot lives in ``tests/ros2_robot.py``).

    Raises:
        ConfigError: no start pose without a pose topic, ``--simulate``, or an invalid merged
            ``ros2`` section.

    """

    def __init__(self, config: FleetConfig, robot_index: int, **options: Any) -> None:
        super().__init__(config, robot_index, **options)
        if options.get("simulate"):
            raise ConfigError(
                "the ros2 backend has no simulated device: run a ROS 2 robot (or the stand-in "
                "tests/ros2_robot.py) and point ros2.connect at its router"
            )
        connect = options.get("connect")
        self.rc = ros2_settings(config, robot_index, {"connect": connect} if connect else None)
        self.keys = Ros2Keys(self.rc)
        entry = config.robots[robot_index]
        if entry.start is None and self.rc.pose_topic is None:
            raise ConfigError(
                f"robots.{robot_index}.start: the ros2 backend places the robot's odometry "
                "frame in the world at its start pose (or set ros2.pose_topic)"
            )
        self.start: Pose = entry.start.as_tuple() if entry.start is not None else (0.0, 0.0, 0.0)
        self._lock = threading.Lock()
        # (mono, continuous odometry pose, v, omega): the odometry re-anchored across restarts
        self._odom: tuple[float, Pose, float, float] | None = None
        vmax = max(abs(self.params.wheel_speed_max), abs(self.params.wheel_speed_min))
        self._odometry = ReanchoredOdometry(self.params.wheel_radius, self.params.track, vmax)
        # pose_topic: (mono, world pose, the odometry pose at the fix's stamp or None)
        self._world: tuple[float, Pose, Pose | None] | None = None
        # (receipt mono [s], odom stamp [s], continuous odometry pose), bounded in count and age
        self._history: deque[tuple[float, float, Pose]] = deque(maxlen=HISTORY_MAX)
        self._scan: tuple[float, float, Any] | None = None  # (receipt mono, taken mono, LaserScan)
        self._placed: tuple[Any, Scan] | None = None  # the last LaserScan placed in the world
        self._estop: bool | None = None  # the robot's own e-stop, last reported (None: unheard)
        self._pub_info = wire.Publication(self.rc.distro)
        self._counters = dict.fromkeys(
            (
                "cmd_sent",
                "odom",
                "odom_invalid",
                "odom_restarts",
                "odom_jumps",
                "pose",
                "pose_invalid",
                "scans",
                "scan_invalid",
            ),
            0,
        )
        self._session: zenoh.Session | None = None
        self._pub: zenoh.Publisher | None = None
        self._entities: list[Any] = []
        self._first_odom = threading.Event()
        self._first_pose = threading.Event()
        self._first_scan = threading.Event()
        self._types = wire.types(self.rc.distro)

    # --- session ------------------------------------------------------------------------
    def _zenoh_config(self) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.rc.connect)))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return conf

    def _open_internal(self) -> None:
        """Open the robot session, declare the command publisher and subscribers, wait for data.

        Raises:
            DriverError: the robot's router cannot be reached, or no odometry (pose, scan)
                arrived within ``ros2.odom_timeout_ms`` (the message names the key listened on,
                and the topic of a missing scan).
        """
        endpoints = ", ".join(self.rc.connect)
        try:
            self._session = zenoh.open(self._zenoh_config())
        except Exception as exc:
            raise DriverError(
                f"robot {self.robot_id}: cannot reach its ROS 2 router at {endpoints}: {exc}"
            ) from None
        s = self._session
        try:
            self._pub = s.declare_publisher(self.keys.cmd)
            self._entities.append(s.declare_subscriber(self.keys.odom, self._on_odom))
            if self.keys.pose is not None:
                self._entities.append(s.declare_subscriber(self.keys.pose, self._on_pose))
            if self.keys.scan is not None:
                self._entities.append(s.declare_subscriber(self.keys.scan, self._on_scan))
            if self.keys.estop is not None:
                self._entities.append(s.declare_subscriber(self.keys.estop, self._on_estop))
            if self.rc.transport == "rmw_zenoh":
                for key in wire.liveliness_tokens(
                    self.rc.domain_id,
                    str(s.info.zid()),
                    "/" + self.rc.namespace.strip("/"),
                    f"fleetd_{self.robot_id}",
                    self.keys.cmd_topic,
                    self.keys.cmd_type,
                    self.rc.distro,
                ):
                    self._entities.append(s.liveliness().declare_token(key))
        except Exception as exc:
            self._close_internal()
            raise DriverError(
                f"robot {self.robot_id}: cannot declare its ROS 2 keys: {exc}"
            ) from None
        deadline = time.monotonic() + self.rc.odom_timeout_ms / 1000.0
        waits = [(self._first_odom, "odometry", self.keys.odom)]
        if self.keys.pose is not None:
            waits.append((self._first_pose, "pose", self.keys.pose))
        if self.keys.scan is not None:  # a configured sensor that is silent is no free space
            waits.append(
                (self._first_scan, f"scan (scan topic {self.keys.scan_topic})", self.keys.scan)
            )
        for event, what, wait_key in waits:
            if event.wait(max(0.0, deadline - time.monotonic())):
                continue
            self._close_internal()
            raise DriverError(
                f"robot {self.robot_id}: no {what} within {self.rc.odom_timeout_ms / 1000.0:g} s "
                f"on {wait_key} (via {endpoints}); check ros2.namespace, ros2.domain_id, "
                f"ros2.transport and that the robot's ROS 2 stack runs"
            )

    def _close_internal(self) -> None:
        for ent in self._entities:
            try:
                ent.undeclare()
            except Exception:
                pass
        self._entities.clear()
        pub = self._pub
        if pub is not None:
            try:
                pub.undeclare()
            except Exception:
                pass
            self._pub = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception:
                pass
            self._session = None

    # --- callbacks (Zenoh threads) ------------------------------------------------------
    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] += 1

    def _on_odom(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.deserialize(sample.payload.to_bytes(), wire.ODOMETRY, self.rc.distro)
            p = msg.pose.pose
            pose = (float(p.position.x), float(p.position.y), yaw(p.orientation))
            v, om = float(msg.twist.twist.linear.x), float(msg.twist.twist.angular.z)
            if not all(math.isfinite(x) for x in (*pose, v, om)):
                raise MessageError("non-finite odometry")
        except (MessageError, AttributeError) as exc:
            log.debug("dropped odometry: %s", exc)
            self._count("odom_invalid")
            return
        now = time.monotonic()
        t = stamp_s(msg.header)
        with self._lock:
            self._counters["odom"] += 1
            pose = self._odometry.update(pose, now, t if t > 0.0 else None)
            self._counters["odom_restarts"] = self._odometry.restarts
            self._counters["odom_jumps"] = self._odometry.jumps
            self._odom = (now, pose, v, om)
            self._history.append((now, t, pose))  # bounded (HISTORY_MAX), pruned by receipt
            while self._history and self._history[0][0] < now - HISTORY_S:
                self._history.popleft()
            if self._world is not None and self._world[2] is None:
                self._world = (self._world[0], self._world[1], pose)  # a fix before odometry
        self._first_odom.set()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.deserialize(sample.payload.to_bytes(), wire.POSE_COV_STAMPED, self.rc.distro)
            p = msg.pose.pose
            pose = (float(p.position.x), float(p.position.y), yaw(p.orientation))
            if not all(math.isfinite(x) for x in pose):
                raise MessageError("non-finite pose")
        except (MessageError, AttributeError) as exc:
            log.debug("dropped pose: %s", exc)
            self._count("pose_invalid")
            return
        t = stamp_s(msg.header)
        with self._lock:
            self._counters["pose"] += 1
            anchor = self._odom_at(t)
            if anchor is None and self._odom is not None:
                anchor = self._odom[1]  # unstamped fix: the latest odometry
            self._world = (time.monotonic(), pose, anchor)
        self._first_pose.set()

    def _on_scan(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.deserialize(sample.payload.to_bytes(), wire.LASER_SCAN, self.rc.distro)
        except MessageError as exc:
            log.debug("dropped scan: %s", exc)
            self._count("scan_invalid")
            return
        now, wall = time.monotonic(), time.time()
        stamp = stamp_s(msg.header)
        # Taken when its stamp says, on synchronized clocks (never after it arrived); else when
        # it arrived. A robot clock far behind makes its scans old: the driver then says so.
        age = wall - stamp if stamp > 0.0 and self.config.timing.clocks_synced else 0.0
        with self._lock:
            self._counters["scans"] += 1
            self._scan = (now, now - max(0.0, age), msg)
        self._first_scan.set()

    def _on_estop(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.deserialize(sample.payload.to_bytes(), wire.BOOL, self.rc.distro)
        except MessageError as exc:
            log.debug("dropped e-stop state: %s", exc)
            return
        with self._lock:
            self._estop = bool(msg.data)

    # --- hooks --------------------------------------------------------------------------
    def _set_internal(self, left: float, right: float) -> None:
        """Publish ``(v, omega)`` of the wheel speeds [rad/s] as the robot's command."""
        pub = self._pub
        if pub is None:
            return
        u = from_wheels(np.array([[left, right]]), self.params.wheel_radius, self.params.track)
        payload = self.command_bytes(float(u[0, 0]), float(u[0, 1]))
        if self.rc.transport == "rmw_zenoh":
            att = self._pub_info.next(time.time_ns()).encode()
            pub.put(payload, attachment=att)
        else:
            pub.put(payload)
        self._count("cmd_sent")

    def command_bytes(self, v: float, omega: float, now_ns: int | None = None) -> bytes:
        """CDR of the command message for ``v`` [m/s] and ``omega`` [rad/s]."""
        T = self._types
        vec = T["geometry_msgs/msg/Vector3"]
        twist = T[wire.TWIST](linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=omega))
        if self.keys.cmd_type == wire.TWIST:
            return wire.serialize(twist, wire.TWIST, self.rc.distro)
        ns = (time.time_ns() if now_ns is None else now_ns) if self.rc.stamp_commands else 0
        stamp = T["builtin_interfaces/msg/Time"](
            sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
        )
        header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="base_link")
        msg = T[wire.TWIST_STAMPED](header=header, twist=twist)
        return wire.serialize(msg, wire.TWIST_STAMPED, self.rc.distro)

    def _read_internal(self) -> WheelFeedback | None:
        """Wheel speeds [rad/s] of the latest odometry twist, stamped when it arrived."""
        with self._lock:
            odom = self._odom
        if odom is None:
            return None
        t, _, v, om = odom
        w = to_wheels(np.array([[v, om]]), self.params.wheel_radius, self.params.track)
        return WheelFeedback(left=float(w[0, 0]), right=float(w[0, 1]), t=t)

    def _fresh(self, mono: float | None) -> bool:
        return mono is not None and time.monotonic() - mono <= self.rc.odom_stale_ms / 1000.0

    def _odom_at(self, t: float) -> Pose | None:
        """The odometry pose nearest robot stamp ``t`` [s]; the latest for an unstamped ``t``.

        Call with the lock held.
        """
        if not self._history:
            return None
        if t <= 0.0:
            return self._history[-1][2]
        return min(self._history, key=lambda h: abs(h[1] - t))[2]

    def pose(self) -> tuple[float, float, float] | None:
        """World pose ``(x [m], y [m], theta [rad])``; None when none arrived or it is stale.

        Odometry: ``start (+) odom``, with the odometry re-anchored across restarts and jumps
        (:class:`~drivers.localization.ReanchoredOdometry`), stale after ``odom_stale_ms``. Pose
        topic: the last fix moved on by the odometry since its stamp (a localizer such as AMCL
        publishes only after the robot moved), stale when the odometry is, or the fix older than
        ``pose_stale_ms``; a robot without odometry uses the fix alone, stale after
        ``odom_stale_ms``.
        """
        with self._lock:
            odom, world = self._odom, self._world
        if self.keys.pose is not None:
            if world is None:
                return None
            mono, fix, anchor = world
            if anchor is None or odom is None:
                return fix if self._fresh(mono) else None
            if not self._fresh(odom[0]) or time.monotonic() - mono > self.rc.pose_stale_ms / 1e3:
                return None
            return compose(fix, compose(inverse(anchor), odom[1]))
        if odom is None or not self._fresh(odom[0]):
            return None
        return compose(self.start, odom[1])

    def _pose_at(self, t: float) -> Pose | None:
        """World pose at robot stamp ``t`` [s]: now's pose moved back by the odometry since."""
        now = self.pose()
        with self._lock:
            odom_now = self._history[-1][2] if self._history else None
            odom_t = self._odom_at(t)
        if now is None or odom_now is None or odom_t is None:
            return now
        return compose(now, compose(inverse(odom_now), odom_t))

    def sensor(self) -> str | None:
        """``"scan topic /<ns>/<scan_topic>"``, or None without a ``scan_topic``."""
        return f"scan topic {self.keys.scan_topic}" if self.keys.scan_topic else None

    def read_scan(self) -> Scan | None:
        """The newest LaserScan as world points, stamped when it was taken; None before one.

        The nearest ``max_scan_points`` returns within ``safety.sensing_range``, placed with the
        pose at the scan's stamp (odometry history), the laser at ``scan_pose``. Its ``t`` is
        the scan's stamp on this machine's monotonic clock (the receipt time when the stamp is
        zero, later than the receipt or the clocks are not synchronized). However old it is, it
        is returned as it is: the driver decides that it is stale (never an empty scan). None
        also while the robot's pose is unknown (the points cannot be placed).
        """
        if self.keys.scan is None:
            return None
        with self._lock:
            scan, placed = self._scan, self._placed
        if scan is None:
            return None
        _, taken, msg = scan
        if placed is not None and placed[0] is msg:
            return placed[1]  # placed once per scan, not at every driver tick
        pose = self._pose_at(stamp_s(msg.header))
        if pose is None:
            return None
        r = np.asarray(msg.ranges, dtype=float)
        a = float(msg.angle_min) + float(msg.angle_increment) * np.arange(r.size)
        far = min(float(msg.range_max), self.config.safety.sensing_range)
        ok = np.isfinite(r) & (r >= float(msg.range_min)) & (r <= far)
        r, a = r[ok], a[ok]
        order = np.argsort(r, kind="stable")[: self.rc.max_scan_points]
        r, a = r[order], a[order]
        sensor = compose(pose, self.rc.scan_pose.as_tuple())
        c, s = math.cos(sensor[2]), math.sin(sensor[2])
        lx, ly = r * np.cos(a), r * np.sin(a)
        pts = np.column_stack([sensor[0] + c * lx - s * ly, sensor[1] + s * lx + c * ly])
        out = Scan(points=pts, t=taken)
        with self._lock:
            self._placed = (msg, out)
        return out

    def scan(self) -> np.ndarray | None:
        """The points of :meth:`read_scan` ``(k, 2)`` [m], whatever their age; None before one.

        None also without a ``scan_topic`` (no sensor: the driver publishes no obstacle points).
        """
        sc = self.read_scan()
        return None if sc is None else sc.points

    @property
    def history_len(self) -> int:
        """Odometry poses kept for placing scans (at most ``HISTORY_MAX``)."""
        with self._lock:
            return len(self._history)

    def status(self) -> BackendStatus:
        """Counters; warnings while stale; a hold while the odometry is silent; the e-stop.

        - ``hold`` (the driver commands zero at its next tick, not latched): no odometry for
          ``odom_stale_ms``.
        - ``estop``: the robot's e-stop is engaged, or, with an ``estop_topic``, nothing was
          heard on it yet (unknown is not released).
        """
        with self._lock:
            counters = dict(self._counters)
            estop, odom = self._estop, self._odom
        counters["cmd_seq"] = self._pub_info.seq
        warnings: list[str] = []
        if self._open and self.pose() is None:
            keys = [k for k in (self.keys.pose, self.keys.odom) if k is not None]
            warnings.append(f"ros2 pose stale: no fresh data on {' / '.join(keys)}")
        hold = None
        if self._open and (odom is None or not self._fresh(odom[0])):
            # (a steady text: state is republished on every change of its warnings)
            hold = (
                f"ros2 odometry silent: nothing on {self.keys.odom_topic} for more than "
                f"{self.rc.odom_stale_ms:g} ms (ros2.odom_stale_ms): commanding zero"
            )
        held = None
        if self.keys.estop_topic is not None:
            if estop is None:
                held = (
                    f"robot e-stop state unknown: nothing heard on {self.keys.estop_topic} yet "
                    "(not moving until it is)"
                )
            elif estop:
                held = f"robot e-stop engaged ({self.keys.estop_topic})"
        return BackendStatus(counters=counters, warnings=warnings, estop=held, hold=hold)
