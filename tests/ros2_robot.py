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
  sequence from 1 and GID) or none (bridge).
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
    ) -> None:
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.transport = transport
        self.cmd_type = cmd_type
        self.cmd_key = ros_key(transport, domain, f"/{namespace}/cmd_vel", cmd_type, bridge_ns)
        self.odom_key = ros_key(
            transport, domain, f"/{namespace}/{odom_topic}", "nav_msgs/msg/Odometry", bridge_ns
        )
        self.dt = 1.0 / rate_hz
        self.cmd_timeout_s = cmd_timeout_s
        self.pose = [0.0, 0.0, 0.0]  # odometry frame: the robot's own origin [m, m, rad]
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

    def _odometry(self, now_ns: int) -> bytes:
        T = self.ts.types
        x, y, th = self.pose
        hdr = T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](
                sec=now_ns // 1_000_000_000, nanosec=now_ns % 1_000_000_000
            ),
            frame_id="odom",
        )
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
                payload = self._odometry(time.time_ns()) if publish else b""
                if publish and self.transport == "rmw_zenoh":
                    self._seq += 1
                    att: bytes | None = (
                        struct.pack("<qqB", self._seq, time.time_ns(), 16) + self._gid
                    )
                else:
                    att = None
            if publish:
                try:
                    if att is not None:
                        self._pub.put(payload, attachment=att)
                    else:
                        self._pub.put(payload)
                except Exception:
                    pass
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def commands(self) -> list[Received]:
        """The commands accepted so far."""
        with self._lock:
            return list(self.received)

    def true_pose(self) -> tuple[float, float, float]:
        """The odometry-frame pose ``(x [m], y [m], theta [rad])``."""
        with self._lock:
            return (self.pose[0], self.pose[1], self.pose[2])

    def close(self) -> None:
        """Stop the loop and close the session."""
        self._stop.set()
        self._thread.join(2.0)
        for ent in (self._sub, self._pub):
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
