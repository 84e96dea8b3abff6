"""A stand-in ROS 2 robot on Zenoh for tests: a unicycle behind rmw_zenoh's (or the bridge's) rules.

Written from the rmw_zenoh and zenoh-plugin-ros2dds sources, independently of the project's
backend (it imports nothing of ``drivers``): its own key building, its own attachment parsing,
``rosbags`` for CDR.

- Subscribes the exact command key: ``<domain>/<ns>/cmd_vel/geometry_msgs::msg::dds_::
  TwistStamped_/RIHS01_...`` (rmw_zenoh) or ``[<bridge ns>/]<ns>/cmd_vel`` (bridge).
- rmw_zenoh receive rules: a sample without an attachment, or whose attachment is not
  ``<q q`` + ``0x10`` + 16 bytes (33 bytes), is dropped (counted); the payload is deserialized
  with rosbags (a sample that does not parse is dropped).
- Integrates the unicycle exactly at ``rate_hz`` from its own origin; like Clearpath's
  diff_drive_controller it stops when no command arrived for ``cmd_timeout_s`` (0.5 s).
- Publishes ``nav_msgs/msg/Odometry`` on the odometry key, with rmw_zenoh attachments (its own
  sequence from 1 and GID) or none (bridge); optionally a ``sensor_msgs/msg/LaserScan`` (a fixed
  pattern of ranges) and a ``std_msgs/msg/Bool`` e-stop state, every ``aux_every`` ticks.
- Faults on purpose: :meth:`StandInRobot.restart_odometry` (its base node restarted: the odometry
  starts again at the origin while the robot goes on), ``odom_on`` / ``scan_on`` (silent topics),
  ``odom_stamp`` (``"zero"`` stamps) and ``stamp_offset_s`` (a clock stepped back or a lidar
  pipeline running late).
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

HASHES = {  # rosidl RIHS01 of the Jazzy definitions (checked against hash_rihs01 in the tests)
    "geometry_msgs/msg/TwistStamped": (
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    "geometry_msgs/msg/Twist": (
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    ),
    "nav_msgs/msg/Odometry": (
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    ),
    "sensor_msgs/msg/LaserScan": (
        "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828"
    ),
    "std_msgs/msg/Bool": (
        "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9"
    ),
}


def ros_key(
    transport: str, domain: int, topic: str, msgtype: str, bridge_ns: str | None = None
) -> str:
    """The key of absolute ROS topic ``topic`` (``/a200_0000/cmd_vel``) for ``transport``."""
    name = topic.lstrip("/")
    if transport == "bridge":
        return f"{bridge_ns.strip('/')}/{name}" if bridge_ns else name
    pkg, sub, typ = msgtype.split("/")
    return f"{domain}/{name}/{pkg}::{sub}::dds_::{typ}_/{HASHES[msgtype]}"


def parse_attachment(att: bytes) -> tuple[int, int, bytes] | None:
    """``(seq, source_ns, gid)`` of a 33-byte rmw_zenoh attachment, None when not valid."""
    if len(att) != 33 or att[16] != 16:
        return None
    seq, ts = struct.unpack_from("<qq", att)
    return seq, ts, bytes(att[17:])


@dataclass
class Received:
    """A command the robot accepted: ``v`` [m/s], ``omega`` [rad/s], receipt time [s]."""

    v: float
    omega: float
    t: float
    key: str
    attachment: bytes | None
    seq: int | None
    stamp_ns: int


class StandInRobot:
    """One simulated ROS 2 robot on its own Zenoh session.

    Args:
        conf: Zenoh config of the robot's session (a client of the "robot router").
        namespace: ROS namespace, e.g. ``a200_0000``.
        transport: ``rmw_zenoh`` or ``bridge``.
        cmd_type: ``geometry_msgs/msg/TwistStamped`` or ``.../Twist``.
        odom_topic: relative odometry topic.
        domain: ROS domain id.
        bridge_ns: the bridge's namespace (bridge transport).
        rate_hz: integration and odometry rate [Hz].
        cmd_timeout_s: stop after this long without a command [s].
        scan_topic: relative topic of a LaserScan, None = no lidar.
        estop_topic: relative topic of the e-stop state (Bool), None = none.
        aux_every: publish the scan and the e-stop state every this many ticks.
    """

    def __init__(
        self,
        conf: zenoh.Config,
        namespace: str,
        transport: str = "rmw_zenoh",
        cmd_type: str = "geometry_msgs/msg/TwistStamped",
        odom_topic: str = "platform/odom/filtered",
        domain: int = 0,
        bridge_ns: str | None = None,
        rate_hz: float = 50.0,
        cmd_timeout_s: float = 0.5,
        scan_topic: str | None = None,
        estop_topic: str | None = None,
        aux_every: int = 5,
    ) -> None:
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.transport = transport
        self.cmd_type = cmd_type
        self.cmd_key = ros_key(transport, domain, f"/{namespace}/cmd_vel", cmd_type, bridge_ns)
        self.odom_key = ros_key(
            transport, domain, f"/{namespace}/{odom_topic}", "nav_msgs/msg/Odometry", bridge_ns
        )
        self.scan_key = (
            ros_key(
                transport,
                domain,
                f"/{namespace}/{scan_topic}",
                "sensor_msgs/msg/LaserScan",
                bridge_ns,
            )
            if scan_topic
            else None
        )
        self.estop_key = (
            ros_key(
                transport, domain, f"/{namespace}/{estop_topic}", "std_msgs/msg/Bool", bridge_ns
            )
            if estop_topic
            else None
        )
        self.dt = 1.0 / rate_hz
        self.cmd_timeout_s = cmd_timeout_s
        self.aux_every = max(1, int(aux_every))
        self.pose = [0.0, 0.0, 0.0]  # odometry frame: the robot's own origin [m, m, rad]
        self.frame = (0.0, 0.0, 0.0)  # the current odometry frame in the first one [m, m, rad]
        self.restarts = 0
        self.scan_on = True
        self.scan_ranges = [3.0, 2.0, 3.0]  # [m], beams at -45, 0, +45 deg in the laser frame
        self.scans_sent = 0
        self.estop: bool | None = None  # the e-stop state published (None: nothing)
        self.odom_stamp = "clock"  # "clock" or "zero"
        self.stamp_offset_s = 0.0  # added to every stamp (odometry and scan) [s]
        self.v = 0.0
        self.omega = 0.0
        self.last_cmd_t = -math.inf
        self.received: list[Received] = []
        self.dropped = 0
        self.odom_on = True
        self._gid = os.urandom(16)
        self._seq = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.session = zenoh.open(conf)
        self._sub = self.session.declare_subscriber(self.cmd_key, self._on_cmd)
        self._pub = self.session.declare_publisher(self.odom_key)
        self._pub_scan = self.session.declare_publisher(self.scan_key) if self.scan_key else None
        self._pub_estop = self.session.declare_publisher(self.estop_key) if self.estop_key else None
        self._tick = 0
        self._thread = threading.Thread(target=self._run, name=f"robot-{namespace}", daemon=True)
        self._thread.start()

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        parsed = parse_attachment(att) if att is not None else None
        if self.transport == "rmw_zenoh" and parsed is None:
            with self._lock:
                self.dropped += 1
            return
        try:
            msg = self.ts.deserialize_cdr(sample.payload.to_bytes(), self.cmd_type)
        except Exception:
            with self._lock:
                self.dropped += 1
            return
        twist = msg.twist if hasattr(msg, "twist") else msg
        stamp = msg.header.stamp if hasattr(msg, "header") else None
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec if stamp is not None else -1
        now = time.monotonic()
        with self._lock:
            self.v, self.omega = float(twist.linear.x), float(twist.angular.z)
            self.last_cmd_t = now
            self.received.append(
                Received(
                    v=self.v,
                    omega=self.omega,
                    t=now,
                    key=str(sample.key_expr),
                    attachment=att,
                    seq=parsed[0] if parsed else None,
                    stamp_ns=stamp_ns,
                )
            )

    def _header(self, now_ns: int, frame: str) -> object:
        T = self.ts.types
        ns = max(0, now_ns + int(self.stamp_offset_s * 1e9))
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](
                sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
            ),
            frame_id=frame,
        )

    def _scan(self, now_ns: int) -> bytes:
        T = self.ts.types
        msg = T["sensor_msgs/msg/LaserScan"](
            header=self._header(now_ns, "laser"),
            angle_min=-math.pi / 4,
            angle_max=math.pi / 4,
            angle_increment=math.pi / 4,
            time_increment=0.0,
            scan_time=self.dt * self.aux_every,
            range_min=0.1,
            range_max=30.0,
            ranges=np.array(self.scan_ranges, dtype=np.float32),
            intensities=np.zeros(len(self.scan_ranges), dtype=np.float32),
        )
        return bytes(self.ts.serialize_cdr(msg, "sensor_msgs/msg/LaserScan"))

    def _estop(self, value: bool) -> bytes:
        msg = self.ts.types["std_msgs/msg/Bool"](data=value)
        return bytes(self.ts.serialize_cdr(msg, "std_msgs/msg/Bool"))

    def _odometry(self, now_ns: int) -> bytes:
        T = self.ts.types
        x, y, th = self.pose
        hdr = self._header(0 if self.odom_stamp == "zero" else now_ns, "odom")
        vec = T["geometry_msgs/msg/Vector3"]
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(th / 2.0), w=math.cos(th / 2.0)
                ),
            ),
            covariance=np.zeros(36),
        )
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=vec(x=self.v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=self.omega)
            ),
            covariance=np.zeros(36),
        )
        msg = T["nav_msgs/msg/Odometry"](
            header=hdr, child_frame_id="base_link", pose=pose, twist=twist
        )
        return bytes(self.ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.dt
            with self._lock:
                if time.monotonic() - self.last_cmd_t > self.cmd_timeout_s:
                    self.v, self.omega = 0.0, 0.0  # the drive controller's command timeout
                v, om = self.v, self.omega
                x, y, th = self.pose
                if abs(om) < 1e-9:
                    x += v * self.dt * math.cos(th)
                    y += v * self.dt * math.sin(th)
                else:
                    x += v / om * (math.sin(th + om * self.dt) - math.sin(th))
                    y -= v / om * (math.cos(th + om * self.dt) - math.cos(th))
                th = math.atan2(math.sin(th + om * self.dt), math.cos(th + om * self.dt))
                self.pose = [x, y, th]
                publish = self.odom_on
                now_ns = time.time_ns()
                payload = self._odometry(now_ns) if publish else b""
                if publish and self.transport == "rmw_zenoh":
                    self._seq += 1
                    att: bytes | None = (
                        struct.pack("<qqB", self._seq, time.time_ns(), 16) + self._gid
                    )
                else:
                    att = None
                self._tick += 1
                aux = self._tick % self.aux_every == 0
                scan = self._scan(now_ns) if aux and self.scan_on and self._pub_scan else None
                if scan is not None:
                    self.scans_sent += 1
                estop = self._estop(self.estop) if aux and self.estop is not None else None
            if publish:
                self._put(self._pub, payload, att)
            if scan is not None and self._pub_scan is not None:
                self._put(self._pub_scan, scan, self._attachment())
            if estop is not None and self._pub_estop is not None:
                self._put(self._pub_estop, estop, self._attachment())
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def _attachment(self) -> bytes | None:
        if self.transport != "rmw_zenoh":
            return None
        return struct.pack("<qqB", 1, time.time_ns(), 16) + self._gid

    @staticmethod
    def _put(pub: zenoh.Publisher, payload: bytes, att: bytes | None) -> None:
        try:
            if att is not None:
                pub.put(payload, attachment=att)
            else:
                pub.put(payload)
        except Exception:
            pass

    def restart_odometry(self) -> None:
        """The base node restarts: its odometry starts again at the origin, the robot goes on."""
        with self._lock:
            self.frame = _compose(self.frame, (self.pose[0], self.pose[1], self.pose[2]))
            self.pose = [0.0, 0.0, 0.0]
            self.restarts += 1

    def commands(self) -> list[Received]:
        """The commands accepted so far."""
        with self._lock:
            return list(self.received)

    def true_pose(self) -> tuple[float, float, float]:
        """The true pose in the first odometry frame ``(x [m], y [m], theta [rad])``.

        The same as the odometry until :meth:`restart_odometry`, continuous across restarts.
        """
        with self._lock:
            return _compose(self.frame, (self.pose[0], self.pose[1], self.pose[2]))

    def odom_pose(self) -> tuple[float, float, float]:
        """The pose the odometry reports, in its current frame ``(x [m], y [m], theta [rad])``."""
        with self._lock:
            return (self.pose[0], self.pose[1], self.pose[2])

    def close(self) -> None:
        """Stop the loop and close the session."""
        self._stop.set()
        self._thread.join(2.0)
        for ent in (self._sub, self._pub, self._pub_scan, self._pub_estop):
            if ent is None:
                continue
            try:
                ent.undeclare()
            except Exception:
                pass
        self.session.close()


def world(start: tuple[float, float, float], odom: tuple[float, float, float]) -> tuple[float, ...]:
    """``start (+) odom``: the odometry pose placed in the world at the start pose."""
    c, s = math.cos(start[2]), math.sin(start[2])
    return (
        start[0] + c * odom[0] - s * odom[1],
        start[1] + s * odom[0] + c * odom[1],
        start[2] + odom[2],
    )


def _compose(
    a: tuple[float, float, float], b: tuple[float, float, float]
) -> tuple[float, float, float]:
    """``a (+) b`` in SE(2) [m, m, rad], the heading wrapped to ``(-pi, pi]``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    th = math.atan2(math.sin(a[2] + b[2]), math.cos(a[2] + b[2]))
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], th)
