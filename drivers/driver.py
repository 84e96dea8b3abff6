"""The robot driver: fixed-rate loop, deadman, e-stop, clamping and publishing, written once.

A :class:`Driver` runs one robot. A motor backend (:mod:`drivers.backends`) only sets and reads
wheel speeds; everything that keeps the robot safe lives here:

- **Commands** on ``fleet/<fleet>/robot/<id>/cmd`` (:class:`~fleetd.runtime.keys.CmdMsg`): ``v``
  [m/s] and ``omega`` [rad/s] become wheel speeds by eq. 21 (:func:`kinematics.to_wheels`), each
  clamped to ``[wheel_speed_min, wheel_speed_max]`` [rad/s]; the message's ``left, right`` are
  not used for motion (the driver trusts its own wheel geometry). A payload that does not parse,
  is older than ``driver.cmd_timeout_ms``, is stamped more than ``watchdog.future_tolerance_ms``
  in the future, or is older than the command in force (one that has not expired: after a
  wall-clock step an expired command never blocks a new one) is dropped and counted; it never
  moves the robot. The command in force is sent to the backend at every tick.
- **Deadman**: no valid command for ``driver.cmd_timeout_ms`` (default 300 ms, counted from the
  command's ``t``) -> wheel speeds 0 from the next tick on, until a fresh command arrives.
- **E-stop**: any sample on ``fleet/<fleet>/estop`` zeroes the wheels at once, in the subscriber
  callback, and latches until a put on ``fleet/<fleet>/resume``; commands are ignored while
  latched and a fresh command is needed after the resume. No daemon is involved.
- **Backend faults** (:attr:`BackendStatus.fault`, or a :class:`~fleetd.errors.DriverError`
  from a backend call): wheels 0, the fault is published in ``state`` and latched; a put on
  ``resume`` calls :meth:`MotorBackend.clear_fault`, and the robot moves again only when that
  succeeded and a fresh command arrives. :attr:`BackendStatus.hold` (e.g. a ROS 2 robot's
  odometry went silent) and :attr:`BackendStatus.estop` zero the wheels while they are set,
  without latching.
- **Sensing**: a robot senses when its backend has a sensor (:meth:`MotorBackend.sensor`: a
  ROS 2 ``scan_topic``, the fake lidar) or its ``robots[i].sensing.required`` is set. Each new
  scan (:meth:`MotorBackend.read_scan`) is published once on ``robot/<id>/obstacles`` with
  ``t`` = the scan's own stamp, never the publish time, and none while the newest scan is older
  than ``sensing.max_age_ms`` (or none was heard): ``state.sensor_stale`` then says so, with
  ``sensor`` and ``sensor_age_ms``. A required sensor without one in the backend is a separate
  sensor process: the driver watches its points on ``robot/<id>/obstacles`` (their ``t``,
  bounded by their receipt) and reports their age the same way.
- **Publishing** every tick: ``robot/<id>/pose`` (the localized pose, ``t`` = when it was
  measured, see :mod:`drivers.localization`), ``robot/<id>/wheels`` (measured [rad/s]),
  ``robot/<id>/obstacles`` (world-frame points [m], only from a backend with a sensor, once per
  fresh scan, above); ``robot/<id>/state``
  (:class:`~fleetd.runtime.keys.DriverStateMsg`) at 5 Hz and on every change; the liveliness
  token ``alive/<id>`` while the driver runs.
- **Shutdown** (:meth:`Driver.stop`, e.g. from SIGINT): the loop ends within one tick, the wheels
  are zeroed first, then the backend is closed; the caller closes the session.
- **Record** (optional): one JSON line per tick, flushed every line (see :meth:`Driver.tick`).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh
from threadpoolctl import threadpool_limits

from drivers.backends.base import MotorBackend, Scan, WheelFeedback
from drivers.localization import LocalizedPose, PoseSource, make_pose_source
from fleetd.config import FleetConfig
from fleetd.errors import ConfigError, MessageError
from fleetd.runtime.keys import (
    MAX_POINTS,
    CmdMsg,
    DriverStateMsg,
    Keys,
    ObstaclesMsg,
    PoseMsg,
    WheelsMsg,
    encode,
    encode_finite,
    parse,
)
from fleetd.runtime.rate import RateTimer
from fleetd.safety.latch import ESTOP, FAULT, SafetyLatch

log = logging.getLogger(__name__)

STATE_PERIOD_S = 0.2
"""``state`` is published at least this often (5 Hz) [s]."""

_PLAIN_FIELDS: dict[type[Any], tuple[str, ...]] = {
    PoseMsg: ("t", "seq", "x", "y", "theta"),
    WheelsMsg: ("t", "seq", "left", "right"),
}
"""Messages of finite floats and ``seq``, in the model's field order: encoded without building
the model (the same JSON; anything else goes through the model)."""

COUNTERS = (
    "ticks",
    "late_ticks",
    "cmd_ok",
    "cmd_invalid",
    "cmd_stale",
    "cmd_future",
    "cmd_reordered",
    "cmd_lost",
    "cmd_ignored",
    "cmd_clamped",
    "estops",
    "resumes",
    "faults",
    "publish_errors",
)
"""Names of the driver's event counters, published in ``state.counters``."""


@dataclass(frozen=True)
class Command:
    """A validated command in force.

    Attributes:
        left: clamped left wheel speed [rad/s].
        right: clamped right wheel speed [rad/s].
        v: commanded speed [m/s].
        omega: commanded turn rate [rad/s].
        t: the sender's stamp [s].
        seq: the sender's counter.
        expires: ``time.monotonic()`` after which the deadman holds the wheels at 0 [s].

    """

    left: float
    right: float
    v: float
    omega: float
    t: float
    seq: int
    expires: float


class Driver:
    """Runs one robot: the loop, the deadman, e-stop, clamping and publishing.

    Usable in-process: ``Driver(config, robot_id, backend, session)``, then :meth:`run` (blocks
    until :meth:`stop`, then shuts down) or :meth:`tick` per step and :meth:`shutdown`.

    Args:
        config: the fleet config.
        robot_id: this robot's id.
        backend: the motor backend (opened here if it is not open yet).
        session: an open Zenoh session (not closed by the driver).
        rate_hz: loop rate [Hz]; default ``config.driver.rate_hz``.
        record: path of the JSON-lines record, or None.
        pose_latency_ms: publish each pose this long after it was measured (tests) [ms];
            default ``config.fake.pose_latency_ms`` for the fake backend, else 0.
        pose_source: the pose source; default from ``localization`` in the config.
        wall_clock: the wall clock (``time.time``) [s]: commands' ages, the stamps published.

    Raises:
        ConfigError: unknown robot id, or a localization source the robot cannot use.
        DriverError: the backend cannot be opened.

    """

    def __init__(
        self,
        config: FleetConfig,
        robot_id: str,
        backend: MotorBackend,
        session: zenoh.Session,
        *,
        rate_hz: float | None = None,
        record: str | Path | None = None,
        pose_latency_ms: float | None = None,
        pose_source: PoseSource | None = None,
        wall_clock: Callable[[], float] | None = None,
    ) -> None:
        self.config = config
        self._wall: Callable[[], float] = wall_clock or time.time
        self.robot_id = robot_id
        self.index = config.index_of(robot_id)
        self.params = config.robot_params(self.index)
        self.backend = backend
        self.session = session
        self.keys = Keys(config.fleet)
        self.rate_hz = float(rate_hz if rate_hz is not None else config.driver.rate_hz)
        if not (math.isfinite(self.rate_hz) and 0.0 < self.rate_hz <= 1000.0):
            raise ConfigError(f"driver rate must be in (0, 1000] Hz, got {rate_hz}")
        self.period = 1.0 / self.rate_hz
        self.cmd_timeout_s = config.driver.cmd_timeout_ms / 1000.0
        self.future_s = config.watchdog.future_tolerance_ms / 1000.0
        if pose_latency_ms is None:
            pose_latency_ms = config.fake.pose_latency_ms if backend.name == "fake" else 0.0
        self.pose_latency_s = max(0.0, float(pose_latency_ms)) / 1000.0

        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._lock = threading.Lock()  # command, latches, counters
        self._backend_lock = threading.RLock()  # every backend call that moves the robot
        self._record_lock = threading.Lock()
        self._stop = threading.Event()
        self._cmd: Command | None = None
        # The one e-stop / fault latch (fleetd/safety/latch.py): a resume clears only the trips
        # older than itself, so an e-stop that lands during a slow fault reset stays latched.
        self.latch = SafetyLatch()
        self._sent = (0.0, 0.0)
        self._deadman = True  # as decided at the last tick
        self._closed = False
        self._tick_no = 0
        self._seq = {"pose": 0, "wheels": 0, "obstacles": 0, "state": 0}
        self._last_state: tuple[Any, ...] | None = None
        self._last_state_mono = -math.inf
        self._pose_queue: deque[tuple[float, bytes]] = deque()
        self._last_pose: LocalizedPose | None = None
        self._record: IO[str] | None = None
        # Sensing: the backend's own sensor, else (sensing.required) a separate sensor process
        # whose points on robot/<id>/obstacles are watched.
        entry = config.robots[self.index]
        required = entry.sensing is not None and entry.sensing.required
        self._sensor: str | None = backend.sensor()
        self._own_sensor = self._sensor is not None
        if self._sensor is None and required:
            self._sensor = f"points on {self.keys.obstacles(robot_id)}"
        self.sensing = self._sensor is not None
        self.sensor_max_age_s = config.sensing.max_age_ms / 1000.0
        self._scan_mono: float | None = None  # Scan.t of the newest scan read [s]
        self._scan_wall: float | None = None  # its stamp on the wall clock [s]

        backend.open()
        try:
            with self._backend_lock:
                backend.set_wheel_speeds(0.0, 0.0)
            self.pose_source = pose_source or make_pose_source(
                config, self.index, backend, session, self.keys
            )
            if record is not None:
                self._record = open(record, "a", encoding="utf-8")

            k, rid = self.keys, robot_id
            enc = zenoh.Encoding.APPLICATION_JSON
            self._pub_pose = session.declare_publisher(k.pose(rid), encoding=enc)
            self._pub_wheels = session.declare_publisher(k.wheels(rid), encoding=enc)
            self._pub_obstacles = session.declare_publisher(k.obstacles(rid), encoding=enc)
            self._pub_state = session.declare_publisher(k.state(rid), encoding=enc)
            self._subs = [
                session.declare_subscriber(k.estop, self._on_estop),
                session.declare_subscriber(k.resume, self._on_resume),
                session.declare_subscriber(k.cmd(rid), self._on_cmd),
            ]
            if self.sensing and not self._own_sensor:
                self._subs.append(session.declare_subscriber(k.obstacles(rid), self._on_points))
            self._token = session.liveliness().declare_token(k.alive(rid))
        except BaseException:
            backend.close()  # zeroes the wheels
            if self._record is not None:
                self._record.close()
            raise
        self._publish_state(time.monotonic(), force=True)

    # --- subscriber callbacks (Zenoh threads) -------------------------------------------
    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] = self.counters.get(name, 0) + n

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            self.offer_command(sample.payload.to_bytes())
        except Exception:  # never let a payload kill the callback thread
            log.exception("unexpected error handling a command")
            self._count("cmd_invalid")

    def _on_points(self, sample: zenoh.Sample) -> None:
        """A separate sensor process's points (``sensing.required``): only their age is kept."""
        wall = self._wall()
        try:
            msg = parse(ObstaclesMsg, sample.payload.to_bytes())
        except MessageError:
            return
        except Exception:  # never let a payload kill the callback thread
            log.exception("unexpected error reading a sensor process's points")
            return
        t = min(float(msg.t), wall)  # a stamp from the future counts as now
        with self._lock:
            if self._scan_wall is None or t > self._scan_wall:
                self._scan_wall = t

    def offer_command(self, payload: bytes | str) -> bool:
        """Validate a ``cmd`` payload and put it in force; False (and counted) when dropped.

        The order check compares with the command in force only while it has not expired, so
        a wall-clock step back (the sender's stamps go back too) never blocks new commands
        for longer than the old one's ``cmd_timeout_ms``.
        """
        recv = time.monotonic()
        wall = self._wall()
        if self._closed:
            return False
        lose = getattr(self.backend, "lose_command", None)
        if callable(lose) and lose():
            self._count("cmd_lost")
            return False
        try:
            msg = parse(CmdMsg, payload)
        except MessageError as exc:
            log.debug("dropped command: %s", exc)
            self._count("cmd_invalid")
            return False
        age = wall - msg.t  # [s]
        if self.config.timing.clocks_synced:
            if age > self.cmd_timeout_s:
                self._count("cmd_stale")
                return False
            if -age > self.future_s:
                self._count("cmd_future")
                return False
        else:
            age = 0.0
        # to_wheels (eq. 21) for one robot, in scalars: the same products and sum, no numpy
        r, b = float(self.params.wheel_radius), float(self.params.track)
        raw_l = (1.0 / r) * msg.v + (-0.5 * b / r) * msg.omega
        raw_r = (1.0 / r) * msg.v + (0.5 * b / r) * msg.omega
        if not (math.isfinite(raw_l) and math.isfinite(raw_r)):
            self._count("cmd_invalid")
            return False
        lo, hi = self.params.wheel_speed_min, self.params.wheel_speed_max
        left, right = min(max(raw_l, lo), hi), min(max(raw_r, lo), hi)
        cmd = Command(
            left=left,
            right=right,
            v=msg.v,
            omega=msg.omega,
            t=msg.t,
            seq=msg.seq,
            expires=recv + self.cmd_timeout_s - max(0.0, age),
        )
        with self._lock:
            if self.latch.latched:
                self.counters["cmd_ignored"] += 1
                return False
            if self._cmd is not None and recv < self._cmd.expires and msg.t < self._cmd.t:
                self.counters["cmd_reordered"] += 1
                return False
            self._cmd = cmd
            self.counters["cmd_ok"] += 1
            if (left, right) != (raw_l, raw_r):
                self.counters["cmd_clamped"] += 1
        return True

    def _on_estop(self, sample: zenoh.Sample) -> None:
        self.estop()

    def estop(self) -> None:
        """Zero the wheels now and latch the e-stop until :meth:`resume`."""
        with self._lock:
            self.latch.trip(ESTOP, f"put on {self.keys.estop}")
            self._cmd = None
            self._deadman = True
            self.counters["estops"] += 1
        self._zero_now()
        self._write_record("estop", time.monotonic(), self._wall())
        self._publish_state(time.monotonic())

    def _on_resume(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self.resume()

    def resume(self) -> None:
        """Release the e-stop latch and try to clear a latched backend fault.

        Only the trips latched before this resume arrived are cleared (an e-stop received while
        the backend's fault reset runs stays latched), the fault only when the reset succeeded.
        The robot moves again only on a command received afterwards.
        """
        ticket = self.latch.begin_resume()
        cleared = True
        with self._backend_lock:
            if self._closed:
                return
            if self.latch.fault is not None:
                try:
                    cleared = bool(self.backend.clear_fault()) and (
                        self.backend.status().fault is None
                    )
                except Exception as exc:
                    log.warning("clear_fault failed: %s", exc)
                    cleared = False
        with self._lock:
            self.latch.finish_resume(ticket, faults_cleared=cleared)
            self._cmd = None
            self._deadman = True
            self.counters["resumes"] += 1
        self._publish_state(time.monotonic())

    def _zero_now(self) -> None:
        with self._backend_lock:
            if self._closed:
                return
            try:
                self.backend.set_wheel_speeds(0.0, 0.0)
            except Exception as exc:
                self._latch_fault(f"set_wheel_speeds failed: {exc}")
            self._sent = (0.0, 0.0)

    def _latch_fault(self, reason: str) -> None:
        with self._lock:
            new = self.latch.trip(FAULT, reason)
            if new:
                self.counters["faults"] += 1
                self._cmd = None
        if new:
            log.error("robot %s backend fault: %s", self.robot_id, reason)

    # --- the loop -------------------------------------------------------------------------
    def tick(self, now: float | None = None, wall: float | None = None) -> None:
        """One driver step at ``now`` (``time.monotonic()`` [s]).

        ``wall``: the wall clock's time at ``now`` [s] (default: read now). :func:`run_drivers`
        gives each robot of its loop the same instant on both clocks, so that a robot ticked
        later in the turn does not stamp a state of ``now`` with a later time.

        Pumps the backend, checks its health, sends the wheel speeds (zero under deadman, e-stop
        or fault), reads the feedback, localizes, publishes, and writes the record line
        ``{"event": "tick", "t": wall clock [s], "mono": monotonic [s], "tick": n,
        "pose": [x, y, theta] (the fake's true pose, else the localized one) [m, m, rad],
        "pose_est": published pose or null, "cmd": [left, right] of the command in force or
        null, "sent": [left, right] sent to the backend, "applied": [left, right] in effect at
        the motors (the fake's, else the measured), "measured": [left, right] or null [rad/s],
        "deadman", "estopped", "fault", "localization_stale"}``.
        """
        mono = time.monotonic() if now is None else float(now)
        wall = self._wall() if wall is None else float(wall)
        self._count("ticks")
        self._tick_no += 1
        with self._backend_lock:  # the e-stop callback waits at most one tick's backend calls
            if self._closed:
                return
            hw_estop: str | None = None
            hold: str | None = None
            try:
                self.backend.step(mono)
                bstatus = self.backend.status()
                status_fault, hw_estop, hold = bstatus.fault, bstatus.estop, bstatus.hold
            except Exception as exc:
                status_fault = f"backend error: {exc}"
            if status_fault is not None:
                self._latch_fault(status_fault)
            with self._lock:
                cmd, latched = self._cmd, self.latch.latched
            deadman = cmd is None or mono >= cmd.expires
            with self._lock:
                self._deadman = deadman
            # The robot's own e-stop (or its unknown state), a backend hold (a ROS 2 robot's
            # silent odometry): command zero too, so that nothing moves when it is released
            # (the daemon holds the fleet and re-forms once the robot is healthy again).
            if latched or cmd is None or deadman or hw_estop is not None or hold is not None:
                left, right = 0.0, 0.0
            else:
                left, right = cmd.left, cmd.right
            try:
                self.backend.set_wheel_speeds(left, right)
            except Exception as exc:
                self._latch_fault(f"set_wheel_speeds failed: {exc}")
                left, right = 0.0, 0.0
                try:
                    self.backend.set_wheel_speeds(0.0, 0.0)
                except Exception:
                    pass
            self._sent = (left, right)
            fb: WheelFeedback | None
            try:
                fb = self.backend.read_wheel_speeds()
            except Exception as exc:
                self._latch_fault(f"read_wheel_speeds failed: {exc}")
                fb = None
            try:
                lp = self.pose_source.update(self.backend, fb, mono, wall)
            except Exception as exc:
                log.warning("localization failed: %s", exc)
                lp = None
        self._last_pose = lp
        self._publish_tick(mono, wall, fb, lp)
        self._publish_state(mono)
        self._write_record("tick", mono, wall, fb=fb, cmd=cmd, deadman=deadman)

    def _publish_tick(
        self, mono: float, wall: float, fb: WheelFeedback | None, lp: LocalizedPose | None
    ) -> None:
        if lp is not None:
            payload = self._encode(
                PoseMsg, t=lp.t, seq=self._next("pose"), x=lp.x, y=lp.y, theta=lp.theta
            )
            if payload is not None:
                self._pose_queue.append((mono + self.pose_latency_s, payload))
        while self._pose_queue and self._pose_queue[0][0] <= mono:
            self._put(self._pub_pose, self._pose_queue.popleft()[1])
        if fb is not None:
            t_fb = wall - max(0.0, mono - fb.t) if math.isfinite(fb.t) else wall
            payload = self._encode(
                WheelsMsg, t=t_fb, seq=self._next("wheels"), left=fb.left, right=fb.right
            )
            if payload is not None:
                self._put(self._pub_wheels, payload)
        if self._own_sensor:
            self._publish_scan(mono, wall)

    def _publish_scan(self, mono: float, wall: float) -> None:
        """Publish a new scan once, stamped with its own time, unless it is already stale."""
        try:
            scan: Scan | None = self.backend.read_scan()
        except Exception as exc:
            log.warning("scan failed: %s", exc)
            scan = None
        if scan is None or not math.isfinite(scan.t):
            return
        if self._scan_mono is not None and scan.t <= self._scan_mono:
            return  # the same scan as before: published already (or too old then)
        t_scan = wall - max(0.0, mono - scan.t)  # its stamp, on the wall clock [s]
        with self._lock:
            self._scan_mono = scan.t
            if self._scan_wall is None or t_scan > self._scan_wall:
                self._scan_wall = t_scan
        if wall - t_scan > self.sensor_max_age_s:
            return  # an old scan is no picture of the room now
        try:
            pts = np.asarray(scan.points, dtype=float).reshape(-1, 2)[:MAX_POINTS]
        except Exception as exc:
            log.warning("scan failed: %s", exc)
            return
        if len(pts):  # (an empty scan, the common case, needs no filtering)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
        payload = self._encode(
            ObstaclesMsg,
            t=float(t_scan),
            seq=self._next("obstacles"),
            points=[(float(x), float(y)) for x, y in pts.tolist()],
        )
        if payload is not None:
            self._put(self._pub_obstacles, payload)

    def sensor_age(self, wall: float | None = None) -> float | None:
        """Age of the newest scan [s] at ``wall`` (default now); None when none was heard."""
        with self._lock:
            t = self._scan_wall
        if t is None:
            return None
        return max(0.0, (self._wall() if wall is None else wall) - t)

    def sensor_stale(self, wall: float | None = None) -> bool:
        """True for a sensing robot whose newest scan is older than ``sensing.max_age_ms``."""
        if not self.sensing:
            return False
        age = self.sensor_age(wall)
        return age is None or age > self.sensor_max_age_s

    def _next(self, what: str) -> int:
        with self._lock:
            s = self._seq[what]
            self._seq[what] = s + 1
            return s

    def _encode(self, model: type[Any], **fields: Any) -> bytes | None:
        names = _PLAIN_FIELDS.get(model)
        if names is not None:  # pose, wheels: every tick per robot; the model's checks, inline
            out: dict[str, Any] = {}
            finite = True
            for k in names:
                v = fields[k]
                if k == "seq":
                    if type(v) is not int or v < 0:
                        break
                elif isinstance(v, float):
                    finite = finite and math.isfinite(v)
                    v = float(v)
                else:
                    break
                out[k] = v
            else:
                if finite:
                    return encode_finite(out)
                log.debug("not publishing %s: a non-finite value", model.__name__)
                self._count("publish_errors")
                return None
        elif model is ObstaclesMsg and type(fields["seq"]) is int and fields["seq"] >= 0:
            t, points = fields["t"], fields["points"]  # finite (float, float) (_publish_tick)
            if isinstance(t, float) and math.isfinite(t) and len(points) <= MAX_POINTS:
                return encode_finite({"t": float(t), "seq": fields["seq"], "points": points})
        try:
            return encode(model(**fields))
        except Exception as exc:  # non-finite values from a backend
            log.debug("not publishing %s: %s", model.__name__, exc)
            self._count("publish_errors")
            return None

    def _put(self, pub: Any, payload: bytes) -> None:
        try:
            pub.put(payload)
        except Exception as exc:
            log.debug("publish failed: %s", exc)
            self._count("publish_errors")

    def state(self) -> DriverStateMsg:
        """Return the driver's current state (what ``robot/<id>/state`` carries)."""
        with self._lock:
            counters = dict(self.counters)
            estopped, fault, deadman = self.latch.estopped, self.latch.fault, self._deadman
        hw_estop: str | None = None
        warnings: list[str] = []
        try:
            bstatus = self.backend.status()
            counters.update({f"backend_{k}": int(v) for k, v in bstatus.counters.items()})
            hw_estop, warnings = bstatus.estop, list(bstatus.warnings)
            if bstatus.hold is not None and bstatus.hold not in warnings:
                warnings.append(bstatus.hold)
        except Exception:
            pass
        counters.update({f"localization_{k}": int(v) for k, v in self.pose_source.counters.items()})
        wall = self._wall()
        age = self.sensor_age(wall) if self.sensing else None
        return DriverStateMsg(
            t=wall,
            seq=self._seq["state"],
            backend=self.backend.name,
            fault=fault,
            deadman=deadman,
            estopped=estopped,
            localization_stale=self.pose_source.stale,
            counters=counters,
            hardware_estop=hw_estop,
            warnings=warnings,
            sensing=self.sensing,
            sensor_stale=self.sensor_stale(wall),
            sensor=self._sensor,
            sensor_age_ms=None if age is None else age * 1000.0,
        )

    def _state_key(self) -> tuple[Any, ...]:
        """What makes ``state`` due at once when it changes (cheaper than :meth:`state`)."""
        with self._lock:
            estopped, fault, deadman = self.latch.estopped, self.latch.fault, self._deadman
        hw_estop: str | None = None
        warnings: tuple[str, ...] = ()
        try:
            bstatus = self.backend.status()
            hw_estop, warnings = bstatus.estop, tuple(bstatus.warnings)
            if bstatus.hold is not None and bstatus.hold not in warnings:
                warnings += (bstatus.hold,)
        except Exception:
            pass
        stale = self.sensor_stale()
        return (fault, deadman, estopped, self.pose_source.stale, hw_estop, warnings, stale)

    def _publish_state(self, mono: float, force: bool = False) -> None:
        if not force:  # most ticks: nothing changed and the period is not over
            with self._lock:
                recent = mono - self._last_state_mono < STATE_PERIOD_S
            if recent and self._state_key() == self._last_state:
                return
        st = self.state()
        key = (
            st.fault,
            st.deadman,
            st.estopped,
            st.localization_stale,
            st.hardware_estop,
            tuple(st.warnings),
            st.sensor_stale,
        )
        with self._lock:
            due = force or key != self._last_state or mono - self._last_state_mono >= STATE_PERIOD_S
            if not due or self._closed:
                return
            self._last_state = key
            self._last_state_mono = mono
            st = st.model_copy(update={"seq": self._seq["state"]})
            self._seq["state"] += 1
        self._put(self._pub_state, encode(st))

    def _write_record(
        self,
        event: str,
        mono: float,
        wall: float,
        fb: WheelFeedback | None = None,
        cmd: Command | None = None,
        deadman: bool | None = None,
    ) -> None:
        if self._record is None:
            return
        true_pose = getattr(self.backend, "true_pose", None)
        lp = self._last_pose
        est = [lp.x, lp.y, lp.theta] if lp is not None else None
        pose = list(true_pose) if true_pose is not None else est
        applied = getattr(self.backend, "applied_wheels", None)
        measured = [fb.left, fb.right] if fb is not None else None
        with self._lock:
            estopped, fault = self.latch.estopped, self.latch.fault
            if deadman is None:
                deadman = self._deadman
            sent = list(self._sent)
        line = {
            "event": event,
            "t": wall,
            "mono": mono,
            "tick": self._tick_no,
            "robot": self.robot_id,
            "pose": pose,
            "pose_est": est,
            "cmd": [cmd.left, cmd.right] if cmd is not None and mono < cmd.expires else None,
            "sent": sent,
            "applied": list(applied) if applied is not None else (measured or sent),
            "measured": measured,
            "deadman": deadman,
            "estopped": estopped,
            "fault": fault,
            "localization_stale": self.pose_source.stale,
        }
        text = json.dumps(line, separators=(",", ":"), default=float)
        with self._record_lock:
            if self._record is not None:
                self._record.write(text + "\n")
                self._record.flush()

    def run(self) -> None:
        """Tick at ``rate_hz`` until :meth:`stop`, then :meth:`shutdown` (:func:`run_drivers`)."""
        run_drivers([self], self.rate_hz, self._stop)

    def stop(self) -> None:
        """Ask :meth:`run` to end (safe from a signal handler); it shuts down within a tick."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        """True once :meth:`stop` was called."""
        return self._stop.is_set()

    def shutdown(self) -> None:
        """Zero the wheels, write the last record line, undeclare, close the backend (idempotent).

        The Zenoh session stays open; its owner closes it.
        """
        with self._backend_lock:
            if self._closed:
                return
            try:
                self.backend.set_wheel_speeds(0.0, 0.0)
            except Exception as exc:
                log.error("could not zero the wheels at shutdown: %s", exc)
            self._sent = (0.0, 0.0)
            with self._lock:
                self._cmd = None
                self._deadman = True
            try:
                self.backend.step(time.monotonic())
            except Exception:
                pass
            self._write_record("shutdown", time.monotonic(), self._wall())
            try:
                self._publish_state(time.monotonic(), force=True)
            except Exception:
                pass
            self._closed = True
            entities: list[Any] = [self._token, *self._subs]
            for ent in entities:
                try:
                    ent.undeclare()
                except Exception:
                    pass
            for pub in (self._pub_pose, self._pub_wheels, self._pub_obstacles, self._pub_state):
                try:
                    pub.undeclare()
                except Exception:
                    pass
            self.pose_source.close()
            try:
                self.backend.close()
            except Exception as exc:
                log.error("backend close failed: %s", exc)
            with self._record_lock:
                if self._record is not None:
                    self._record.close()
                    self._record = None

    def __enter__(self) -> Driver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def run_drivers(drivers: list[Driver], rate_hz: float, stop: threading.Event) -> None:
    """Tick several drivers in one loop at ``rate_hz`` until ``stop``, then shut each down.

    One process, one Zenoh session and one thread for many robots (``fleet-driver --robots`` /
    ``--all``): each :class:`Driver` keeps its own backend, deadman, e-stop latch, localization,
    ``state`` and liveliness token, so a robot whose backend faults stops alone. Ticks start on
    the wall clock's period boundaries (:class:`RateTimer` with phase 0), so every driver on one
    clock publishes its pose at the same instant and the daemon, ticking just after, computes
    from fresh poses. A tick more than a period behind skips the missed slots (no burst of
    catch-up ticks); late ticks are counted in each driver's ``late_ticks``. Every driver of a
    turn steps and stamps at the turn's start (both clocks), however late in the turn it runs.
    A driver whose own :meth:`Driver.stop` was called leaves the loop alone (it is shut down at
    once).
    """
    timer = RateTimer(rate_hz, phase=0.0)
    active = list(drivers)
    try:
        with threadpool_limits(1):
            while active and not stop.is_set():
                now = timer.wait(stop)
                if stop.is_set():
                    break
                walls: dict[int, float] = {}  # the turn's instant on each wall clock, read once
                for d in list(active):
                    if d.stopping:
                        d.shutdown()
                        active.remove(d)
                        continue
                    try:
                        clock = id(d._wall)
                        if clock not in walls:
                            walls[clock] = d._wall() - (time.monotonic() - now)
                        d.tick(now, walls[clock])
                    except Exception:  # one robot's bug must not stop the others' loop
                        log.exception("robot %s: tick failed; zeroing its wheels", d.robot_id)
                        d._latch_fault("driver tick failed (see the log)")
                        d._zero_now()
                late = timer.done()
                for d in active:
                    if late:
                        d._count("late_ticks")
    finally:
        for d in drivers:
            d.shutdown()
