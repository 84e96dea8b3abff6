"""The daemon's view of the drivers: the latest valid sample of every robot, and its health.

:meth:`FleetInputs.on_sample` parses, validates and stores one sample (under a lock);
:meth:`FleetInputs.on_alive` notes a liveliness token. The daemon's pose callback only stamps and
queues each pose (:meth:`FleetInputs.receive`), waking the loop once every live robot has one
of the period; the loop validates the queue in one go (:meth:`FleetInputs.take_received`, from
:meth:`FleetInputs.wait_fresh` and before its snapshot): on this kind of machine a thread's work
right after it wakes costs several times its cost in a busy loop, so the parsing belongs in the
loop's one burst per tick, not in a callback thread's burst per pose (issue 24). The loop calls
:meth:`FleetInputs.snapshot` once per tick and gets the poses, obstacle points, ages and the
robots' problems.

Checks (defaults from ``config.watchdog``):

* a payload that :func:`fleetd.runtime.keys.parse` rejects (malformed JSON, NaN/inf, unknown or
  missing fields, wrong types) is dropped (``invalid``);
* a message stamped more than ``future_tolerance_ms`` (100 ms) ahead of the daemon's clock is
  dropped (``future``; only with ``timing.clocks_synced``);
* a message stamped before the last accepted one of the same key is dropped (``backwards``),
  unless the robot's pose is older than ``pose_timeout_ms`` or its token went away (its driver
  may have restarted with another clock): the time order starts again after such a gap;
* a pose farther than ``max_pose_jump`` (0.5 m) from the last accepted pose is dropped (``jump``),
  **always**: the reference is never reset because earlier samples were refused, the robot went
  stale or was unhealthy; jumps that persist latch a HOLD until a ``resume``
  (:class:`~fleetd.safety.jumps.PoseJumps`);
* a message for a robot id that is not in the fleet is dropped and counted (``unknown_robot``).

A robot is *unhealthy* when its liveliness token ``alive/<id>`` is absent, its driver's latest
``state`` reports a latched backend fault or e-stop (the robot cannot follow its commands), its
pose jump is latched, its sensor is silent (:func:`~fleetd.safety.sensors.sensor_problem`), it
stays in deadman while the daemon commands it (:class:`~fleetd.safety.deadman.DeadmanWatch`), it
has no pose yet, its pose is older than ``pose_timeout_ms`` (200 ms) or ``bad_samples_stale``
(10) samples of one key in a row were dropped. A robot that comes back (a restarted or
reconnected driver) within ``max_pose_jump`` of its last accepted pose is accepted at once; it
must then stay healthy for ``recover_s`` (1 s) before the fleet moves again. One that comes back
elsewhere needs a ``resume``.

The pose age is the time since receipt plus the pose's age at receipt: ``receipt wall time - t``
with synchronized clocks (``timing.clocks_synced``), else ``timing.pose_latency_ms``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel

from fleetd.config import FleetConfig
from fleetd.errors import MessageError
from fleetd.geometry import nearest_per_sector
from fleetd.runtime import keys as K
from fleetd.safety.deadman import DeadmanWatch
from fleetd.safety.jumps import PoseJumps
from fleetd.safety.sensors import sensor_problem

LEAVES: dict[str, type[BaseModel]] = {
    "pose": K.PoseMsg,
    "wheels": K.WheelsMsg,
    "obstacles": K.ObstaclesMsg,
    "state": K.DriverStateMsg,
}
"""The driver -> daemon keys under ``robot/<id>/`` and their payload models."""

THIN_FACTOR = 4
"""A dense scan is thinned at receipt to this many times ``sensing.sectors`` around its robot."""
MAX_UNKNOWN_IDS = 32
"""Distinct unknown robot ids counted by name; the rest only in the total."""
RECEIVED_MAX = 1024
"""Samples :meth:`FleetInputs.receive` holds for the loop; a flood of more drops the oldest
before they are parsed (counted in :attr:`FleetInputs.received_dropped`)."""


@dataclass(slots=True)
class _Latest:
    msg: Any
    rx_mono: float
    """Receipt time [s, daemon monotonic clock]."""
    age_at_rx: float
    """Age of the message when it was received [s] (>= 0)."""
    points: np.ndarray | None = None
    """``obstacles`` only: the points as an ``(k, 2)`` array [m], converted once at receipt."""


@dataclass
class RobotSlot:
    """What the daemon knows about one robot (guarded by :class:`FleetInputs`' lock).

    Attributes:
        id: robot id.
        index: index in formation order.
        alive: state of the liveliness token (None: never seen).
        latest: latest accepted sample per key (``pose``, ``wheels``, ``obstacles``).
        bad_in_row: dropped samples in a row, per key.
        dropped: dropped samples per reason (``invalid``, ``future``, ``backwards``, ``jump``).
        accepted: accepted samples per key.
        healthy_since: monotonic time since which the robot has been healthy at every tick [s].
        last_problem: why the robot was last unhealthy.

    """

    id: str
    index: int
    alive: bool | None = None
    latest: dict[str, _Latest] = field(default_factory=dict)
    bad_in_row: dict[str, int] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    accepted: dict[str, int] = field(default_factory=dict)
    healthy_since: float | None = None
    last_problem: str | None = None

    def age(self, leaf: str, now: float) -> float | None:
        """Age of the latest accepted ``leaf`` sample at monotonic time ``now`` [s]."""
        s = self.latest.get(leaf)
        if s is None:
            return None
        return max(0.0, now - s.rx_mono + s.age_at_rx)


@dataclass(frozen=True)
class Snapshot:
    """The inputs of one tick.

    Attributes:
        now: monotonic time of the snapshot [s].
        poses: ``(n, 3)`` latest poses [m, m, rad]; NaN rows for robots without one.
        pose_t: ``(n,)`` the poses' stamps ``t`` (sender's clock) [s]; NaN when missing.
        pose_seq: the poses' ``seq`` (None when missing).
        pose_age: ``(n,)`` pose ages [s]; NaN when missing.
        wheels: ``(n, 2)`` latest measured wheel speeds [rad/s]; NaN when missing.
        obstacles: ``(k, 2)`` every robot's latest obstacle points no older than
            ``sensing.max_age_ms``, world frame [m].
        problems: robot id -> why it is unhealthy (only the unhealthy ones).
        recovering: robot id -> time it has been healthy so far [s], for robots healthy for less
            than ``recover_s``.
        obstacles_old: obstacle points left out because their message was older than
            ``sensing.max_age_ms``.
        pose_problems: robot id -> why it lacks a fresh pose (none yet, too old, or a latched
            jump): a goal is planned from measured poses only.

    """

    now: float
    poses: np.ndarray
    pose_t: np.ndarray
    pose_seq: list[int | None]
    pose_age: np.ndarray
    wheels: np.ndarray
    obstacles: np.ndarray
    problems: dict[str, str]
    recovering: dict[str, float]
    obstacles_old: int = 0
    pose_problems: dict[str, str] = field(default_factory=dict)

    @property
    def healthy(self) -> bool:
        """Every robot healthy for at least ``recover_s``."""
        return not self.problems and not self.recovering


class FleetInputs:
    """Latest valid samples of every robot, validated as they arrive.

    Args:
        config: the fleet config (ids, watchdog and timing settings).
        clock: monotonic clock [s].
        wall: wall clock, the clock of the messages' ``t`` [s].

    """

    def __init__(
        self,
        config: FleetConfig,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.wd = config.watchdog
        self.clock = clock
        self.wall = wall
        self._synced = config.timing.clocks_synced
        self._future_s = self.wd.future_tolerance_ms / 1e3  # [s]
        self._latency_s = config.timing.pose_latency_ms / 1e3  # a pose's age at receipt [s]
        self.lock = threading.Lock()
        self.fresh = threading.Condition(self.lock)
        """Notified when the pose :meth:`wait_fresh` waits for is accepted."""
        self._waiting_since: float | None = None
        self._waiting_first = False  # the waiting loop wants the period's first pose too
        self._received: deque[tuple[str, str, bytes, float, float]] = deque(maxlen=RECEIVED_MAX)
        """Samples received, not yet validated: ``(leaf, id, payload, rx_mono, rx_wall)``."""
        self._rx_pose: dict[str, float] = {}
        """Receipt time of each robot's latest pose received, valid or not [s, monotonic]."""
        self.received_dropped = 0
        """Received samples dropped unparsed because the loop had not taken them in time."""
        self.slots = {r.id: RobotSlot(id=r.id, index=i) for i, r in enumerate(config.robots)}
        self.order = config.robot_ids()
        self.unknown_total = 0
        self.unknown: dict[str, int] = {}
        self._resume = K.Keys(config.fleet).resume
        self.max_points_age = config.sensing.max_age_ms / 1e3  # [s]
        self._thin_sectors = THIN_FACTOR * config.sensing.sectors
        shape = np.asarray(config.formation.shape, dtype=float)
        span = float(np.max(np.linalg.norm(shape[:, None] - shape[None], axis=2)))
        # a point this far from a robot can still be in range of another robot or the centroid
        self._thin_range = config.safety.sensing_range + span + 1.0
        self._offsets = {r.id: config.robot_params(i).offset for i, r in enumerate(config.robots)}
        self.thinned = 0
        """Obstacle points dropped at receipt by :meth:`_thin`, in all."""
        self._driver_estops: list[str] = []
        """Robots whose driver's state turned ``estopped`` since :meth:`take_driver_estops`."""
        self.jumps = PoseJumps(
            self.order, self.wd.max_pose_jump, self.wd.pose_timeout_ms / 1e3, self._resume
        )
        """The pose references and latched jumps (guarded by ``lock``)."""
        self.deadman = DeadmanWatch(self.order, config.driver.cmd_timeout_ms / 1e3)
        """Each robot's deadman while commanded (guarded by ``lock``)."""

    # ---------------------------------------------------------------- callbacks (any thread)
    def on_sample(
        self, leaf: str, robot_id: str, payload: bytes, rx: tuple[float, float] | None = None
    ) -> str | None:
        """Validate and store one driver sample.

        Args:
            leaf: ``pose``, ``wheels`` or ``obstacles``.
            robot_id: the ``<id>`` of the key.
            payload: the raw payload.
            rx: its receipt time ``(monotonic, wall)`` [s]; default: now.

        Returns:
            None when accepted, else the reason it was dropped.

        """
        rx_mono, rx_wall = (self.clock(), self.wall()) if rx is None else rx
        model = LEAVES.get(leaf)
        if robot_id not in self.slots or model is None:
            with self.lock:
                self._count_unknown(robot_id)
            return "unknown_robot"
        # Parse outside the lock: a flood of big payloads must not hold up the loop's snapshot.
        msg: Any = None
        points: np.ndarray | None = None
        try:
            if leaf == "pose":  # the messages of every tick: their values, checked once
                msg = K.parse_pose(payload)
            elif leaf == "wheels":
                msg = K.parse_wheels(payload)
            elif leaf == "obstacles":  # dense scans: one array check, then thinned
                msg, pts = K.parse_scan(payload)
                points = self._thin(robot_id, pts)
            else:
                msg = K.parse(model, payload)
        except MessageError:
            msg = None
        with self.lock:
            slot = self.slots[robot_id]
            if msg is None:
                return self._drop(slot, leaf, "invalid")
            reason = self._check(slot, leaf, msg, rx_mono, rx_wall)
            if reason is not None:
                return self._drop(slot, leaf, reason)
            age = self._age_at_rx(float(msg.t), rx_wall)
            if points is not None:
                points.setflags(write=False)  # shared with the snapshots that take it
            if leaf == "state" and msg.estopped:
                before = slot.latest.get("state")
                if before is None or not before.msg.estopped:  # its e-stop latched just now
                    self._driver_estops.append(robot_id)
            slot.latest[leaf] = _Latest(msg=msg, rx_mono=rx_mono, age_at_rx=age, points=points)
            slot.bad_in_row[leaf] = 0
            slot.accepted[leaf] = slot.accepted.get(leaf, 0) + 1
            if leaf == "pose":
                self.jumps.accept(robot_id, msg.x, msg.y)
                self._pose_in(rx_mono)
            elif leaf == "state":
                excused = msg.estopped or msg.fault is not None or msg.hardware_estop is not None
                self.deadman.state(robot_id, msg.deadman, excused, rx_mono)
            return None

    def receive(self, leaf: str, robot_id: str, payload: bytes) -> None:
        """Stamp one driver sample and hold it for the loop (any thread; validated later).

        The receipt time is taken now, as :meth:`on_sample` would take it. A pose wakes
        :meth:`wait_fresh` once every live robot has a pose received since the time it waits
        for (valid or not: the loop then validates them, and waits on if one was refused).
        Samples of robots that are not in the fleet are counted and dropped at once.
        """
        rx_mono, rx_wall = self.clock(), self.wall()
        with self.lock:
            if robot_id not in self.slots:
                self._count_unknown(robot_id)
                return
            if len(self._received) == RECEIVED_MAX:
                self.received_dropped += 1  # the oldest goes: the deque's maxlen
            self._received.append((leaf, robot_id, payload, rx_mono, rx_wall))
            if leaf == "pose":
                self._rx_pose[robot_id] = rx_mono
                self._pose_in(rx_mono, self._rx_pose)

    def _pose_in(self, rx_mono: float, rx: dict[str, float] | None = None) -> None:
        """A pose came at ``rx_mono`` [s]: wake the waiting loop if it waits for this one.

        That is once all are fresh, or for the period's first (:meth:`wait_fresh`'s
        ``spread``); the caller holds the lock. ``rx``: receipt times per robot to judge by (as
        :meth:`_all_fresh`).
        """
        since = self._waiting_since
        if since is None:
            return
        if (self._waiting_first and rx_mono >= since) or self._all_fresh(since, rx):
            self.fresh.notify_all()  # the loop waits for this one: wake it, once

    def _count_unknown(self, robot_id: str) -> None:
        """Count a sample of a robot that is not in the fleet (the caller holds the lock)."""
        self.unknown_total += 1
        if robot_id in self.unknown or len(self.unknown) < MAX_UNKNOWN_IDS:
            self.unknown[robot_id] = self.unknown.get(robot_id, 0) + 1

    def take_received(self) -> int:
        """Validate and store every sample :meth:`receive` holds, in order (the loop's thread).

        Returns:
            How many were taken.
        """
        with self.lock:
            if not self._received:
                return 0
            taken = list(self._received)
            self._received.clear()
        for leaf, rid, payload, rx_mono, rx_wall in taken:
            self.on_sample(leaf, rid, payload, (rx_mono, rx_wall))
        return len(taken)

    def wait_fresh(
        self,
        since: float,
        deadline: float,
        spread: float | None = None,
        latest: float | None = None,
    ) -> bool:
        """Wait until every live robot has a pose received at or after ``since``.

        The daemon calls it before a tick so that it computes from the poses the drivers
        published at this period's boundary rather than the previous period's. Robots whose
        liveliness token is gone are not waited for (the fleet holds anyway). The samples held
        by :meth:`receive` are validated here, in the caller's thread.

        Args:
            since: monotonic time [s]; a pose received before it is not fresh.
            deadline: monotonic time [s] after which the wait gives up.
            spread: with ``latest``, the deadline moves to ``spread`` [s] after the first fresh
                pose received, when that is later, and to ``latest`` while none has come: the
                fleet's poses may come late together (a loaded machine delays them all), and
                the wait then bounds how far apart they come rather than how late.
            latest: monotonic time [s] the wait never goes past (with ``spread``).

        Returns:
            True when every live robot had a fresh pose, False on the deadline.
        """
        while True:
            self.take_received()
            with self.fresh:
                if self._all_fresh(since):
                    return True
                end, first = deadline, None
                if spread is not None and latest is not None:
                    first = self._first_fresh(since)
                    end = latest if first is None else min(latest, max(deadline, first + spread))
                left = end - self.clock()
                if left <= 0.0:
                    return False
                if self._received:
                    continue  # arrived meanwhile: validate them first
                self._waiting_since = since
                self._waiting_first = spread is not None and latest is not None and first is None
                try:
                    self.fresh.wait(left)
                finally:
                    self._waiting_since = None
                    self._waiting_first = False

    def _first_fresh(self, since: float) -> float | None:
        """The first receipt time [s] at or after ``since`` of the robots' latest poses.

        Held or accepted ones; None when there is none (the caller holds the lock).
        """
        first: float | None = None
        for s in self.slots.values():
            p = s.latest.get("pose")
            for t in (self._rx_pose.get(s.id), None if p is None else p.rx_mono):
                if t is not None and t >= since and (first is None or t < first):
                    first = t
        return first

    def _all_fresh(self, since: float, rx: dict[str, float] | None = None) -> bool:
        """Whether every live robot has a pose received at or after ``since`` (under the lock).

        ``rx``: receipt times per robot to judge by (default: its latest accepted pose's).
        """
        for s in self.slots.values():
            if s.alive is False:
                continue
            if rx is not None:
                t = rx.get(s.id)
            else:
                p = s.latest.get("pose")
                t = None if p is None else p.rx_mono
            if t is None or t < since:
                return False
        return True

    def on_alive(self, robot_id: str, alive: bool) -> None:
        """Note that the token ``alive/<id>`` appeared (True) or disappeared (False)."""
        with self.lock:
            slot = self.slots.get(robot_id)
            if slot is None:
                return
            slot.alive = alive
            if not alive:
                self.deadman.forget(robot_id)
                if self._waiting_since is not None:
                    self.fresh.notify_all()  # a robot gone is not waited for

    def commanded(self, now: float | None = None) -> None:
        """The daemon published a command to every robot (at monotonic time ``now`` [s])."""
        now = self.clock() if now is None else now
        with self.lock:
            self.deadman.commanded(now)

    def take_driver_estops(self) -> list[str]:
        """The robots whose driver reported its e-stop latched since the last call, in order.

        A driver's state turning ``estopped`` (from not, or as its first state) is an e-stop
        the driver received: the daemon latches it too (:meth:`Daemon.tick
        <fleetd.runtime.daemon.Daemon.tick>`), so that an e-stop put the daemon's own
        subscription missed (a flooded link drops it; the daemon was restarting) still makes
        the fleet STOPPED rather than a HOLD that ends when the robot is released.
        """
        with self.lock:
            out, self._driver_estops = self._driver_estops, []
        return out

    def resume(self) -> list[str]:
        """An operator's resume: release the latched pose jumps; return the robots released.

        Each released robot's next valid pose becomes its new reference.
        """
        with self.lock:
            return self.jumps.resume()

    def _thin(self, robot_id: str, points: np.ndarray) -> np.ndarray:
        """Thin a dense scan at receipt: the nearest point per fine sector around the robot.

        A scan is taken from its robot, so around the robot's offset point (at its latest pose)
        only the nearest point of each of ``THIN_FACTOR x sensing.sectors`` angular sectors is
        kept: a point behind a nearer one of nearly the same direction adds no avoidance row
        that binds. Done once per message in the callback (10 Hz per robot), it leaves the tick's
        own reduction (:class:`~fleetd.safety.obstacles.ObstacleMap`, every query point) a few
        hundred points instead of thousands. Scans of at most ``4 x`` that many points, and
        scans that arrive before the robot's first pose, are kept whole.
        """
        if self._thin_sectors <= 0 or len(points) <= 4 * self._thin_sectors:
            return points
        with self.lock:
            p = self.slots[robot_id].latest.get("pose")
            pose = None if p is None else (p.msg.x, p.msg.y, p.msg.theta)
        if pose is None:
            return points
        off = self._offsets[robot_id]
        q = np.array([[pose[0] + off * math.cos(pose[2]), pose[1] + off * math.sin(pose[2])]])
        keep = nearest_per_sector(points, q, self._thin_range, self._thin_sectors)
        with self.lock:
            self.thinned += len(points) - len(keep)
        return points[keep]

    # ---------------------------------------------------------------- checks
    def _age_at_rx(self, t: float, rx_wall: float) -> float:
        if self._synced:
            return max(0.0, rx_wall - t)
        return self._latency_s

    def _drop(self, slot: RobotSlot, leaf: str, reason: str) -> str:
        slot.dropped[reason] = slot.dropped.get(reason, 0) + 1
        slot.bad_in_row[leaf] = slot.bad_in_row.get(leaf, 0) + 1
        return reason

    def _check(
        self, slot: RobotSlot, leaf: str, msg: Any, rx_mono: float, rx_wall: float
    ) -> str | None:
        t = float(msg.t)
        if self._synced and t > rx_wall + self._future_s:
            return "future"
        prev = slot.latest.get(leaf)
        if prev is not None and t < float(prev.msg.t) and self._time_order_holds(slot, rx_mono):
            return "backwards"
        if leaf == "pose" and not self.jumps.judge(slot.id, msg.x, msg.y, rx_mono):
            return "jump"  # against the last accepted pose, always (PoseJumps)
        return None

    def _time_order_holds(self, slot: RobotSlot, now: float) -> bool:
        """Whether stamps must follow the last accepted ones (not after a gap or a lost token).

        Only the time order starts again after a gap (a restarted driver's clock may differ);
        the position is always checked against the last accepted pose.
        """
        if slot.alive is False:
            return False
        age = slot.age("pose", now)
        return age is not None and age <= self.wd.pose_timeout_ms / 1e3

    def _problem(
        self, slot: RobotSlot, now: float, pose: tuple[str | None, str | None] | None = None
    ) -> str | None:
        """Why robot ``slot`` is unhealthy at ``now``, or None.

        ``pose``: its latched jump's and its pose age's problems, when the caller has them.
        """
        if slot.alive is None:
            return f"robot {slot.id}: no liveliness token (driver not seen)"
        if slot.alive is False:
            return f"robot {slot.id}: liveliness token lost (driver gone)"
        state = slot.latest.get("state")
        if state is not None and state.msg.fault is not None:
            fault = state.msg.fault
            return f"robot {slot.id}: drive fault: {fault} (put on {self._resume} to clear)"
        if state is not None and state.msg.hardware_estop is not None:
            return (
                f"robot {slot.id}: its own e-stop is engaged ({state.msg.hardware_estop}); "
                "release it on the robot"
            )
        if state is not None and state.msg.estopped:
            return f"robot {slot.id}: its driver is e-stopped (put on {self._resume} to release)"
        jump = self.jumps.problem(slot.id) if pose is None else pose[0]
        if jump is not None:
            return jump
        if state is not None:
            sensor = sensor_problem(
                slot.id,
                sensing=state.msg.sensing,
                stale=state.msg.sensor_stale,
                sensor=state.msg.sensor,
                sensor_age_ms=state.msg.sensor_age_ms,
                points_age_s=slot.age("obstacles", now),
                max_age_s=self.max_points_age,
            )
            if sensor is not None:
                return sensor
        deadman = self.deadman.problem(slot.id, now)
        if deadman is not None:
            return deadman
        for leaf, n in slot.bad_in_row.items():
            if n >= self.wd.bad_samples_stale:
                return f"robot {slot.id}: {n} bad {leaf} samples in a row"
        return self._pose_age_problem(slot, now) if pose is None else pose[1]

    # ---------------------------------------------------------------- the loop's side
    def snapshot(self, now: float | None = None) -> Snapshot:
        """Take the inputs for one tick at monotonic time ``now``; updates each robot's health."""
        now = self.clock() if now is None else now
        n = len(self.order)
        nan = math.nan
        # rows as lists, one array each at the end (NaN where missing): a numpy row store per
        # robot and key costs more than the tick's other bookkeeping
        poses_l: list[tuple[float, float, float]] = [(nan, nan, nan)] * n
        pose_t_l: list[float] = [nan] * n
        pose_age_l: list[float] = [nan] * n
        seqs: list[int | None] = [None] * n
        pts: list[np.ndarray] = []
        old_points = 0
        problems: dict[str, str] = {}
        recovering: dict[str, float] = {}
        pose_problems: dict[str, str] = {}
        with self.lock:
            self.jumps.update(now)
            wheels = self._wheels()
            for i, rid in enumerate(self.order):
                slot = self.slots[rid]
                p = slot.latest.get("pose")
                if p is not None:
                    m = p.msg
                    poses_l[i] = (float(m.x), float(m.y), float(m.theta))
                    pose_t_l[i] = float(m.t)
                    seqs[i] = int(m.seq)
                    pose_age_l[i] = max(0.0, now - p.rx_mono + p.age_at_rx)  # slot.age("pose")
                o = slot.latest.get("obstacles")
                if o is not None and o.points is not None and len(o.points):
                    o_age = slot.age("obstacles", now)
                    if o_age is not None and o_age > self.max_points_age:
                        old_points += len(o.points)
                    else:
                        pts.append(o.points)
                jump = self.jumps.problem(rid)
                age_problem = self._pose_age_problem(slot, now)
                stale_pose = jump if jump is not None else age_problem  # as _pose_problem
                if stale_pose is not None:
                    pose_problems[rid] = stale_pose
                problem = self._problem(slot, now, (jump, age_problem))
                if problem is not None:
                    problems[rid] = problem
                    slot.last_problem = problem
                    slot.healthy_since = None
                    continue
                if slot.healthy_since is None:
                    slot.healthy_since = now
                healthy_for = now - slot.healthy_since
                if healthy_for < self.config.watchdog.recover_s:
                    recovering[rid] = healthy_for
        obstacles = np.concatenate(pts, axis=0) if pts else np.zeros((0, 2))
        if len(pts) == 1:
            obstacles = pts[0]  # read-only since its receipt: shared, not copied
        return Snapshot(
            now=now,
            poses=np.array(poses_l, dtype=float).reshape(n, 3),
            pose_t=np.array(pose_t_l, dtype=float),
            pose_seq=seqs,
            pose_age=np.array(pose_age_l, dtype=float),
            wheels=wheels,
            obstacles=obstacles,
            problems=problems,
            recovering=recovering,
            obstacles_old=old_points,
            pose_problems=pose_problems,
        )

    def wheels(self) -> np.ndarray:
        """The latest accepted wheel speeds ``(n, 2)`` [rad/s] in fleet order, NaN if none."""
        with self.lock:
            return self._wheels()

    def _wheels(self) -> np.ndarray:
        """:meth:`wheels` (the caller holds the lock)."""
        nan = math.nan
        rows: list[tuple[float, float]] = []
        for rid in self.order:
            w = self.slots[rid].latest.get("wheels")
            rows.append((nan, nan) if w is None else (float(w.msg.left), float(w.msg.right)))
        return np.array(rows, dtype=float).reshape(len(self.order), 2)

    def _pose_problem(self, slot: RobotSlot, now: float) -> str | None:
        """Why robot ``slot`` lacks a fresh, accepted pose now, or None."""
        jump = self.jumps.problem(slot.id)
        return jump if jump is not None else self._pose_age_problem(slot, now)

    def _pose_age_problem(self, slot: RobotSlot, now: float) -> str | None:
        """Why robot ``slot``'s latest accepted pose is missing or too old, or None."""
        age = slot.age("pose", now)
        if age is None:
            return f"robot {slot.id}: no pose received yet"
        if age > self.wd.pose_timeout_ms / 1e3:
            return (
                f"robot {slot.id}: pose {age * 1e3:.0f} ms old "
                f"(timeout {self.wd.pose_timeout_ms:.0f} ms)"
            )
        return None

    def robots_status(self, now: float | None = None) -> dict[str, dict[str, Any]]:
        """Return the status of each robot.

        Per robot: ``alive``, ``pose_age_ms``, ``healthy``, ``problem``, ``pose``
        ``[x [m], y [m], theta_deg [deg]]``, ``dropped`` per reason, ``accepted`` per key,
        ``pose_jump`` (the latched jump's reason, or null), ``deadman`` (its driver's flag, null
        before its first state), ``sensor`` (null before its first state, else ``sensing``,
        ``stale``, ``name``, ``age_ms`` as its driver says, and ``points_age_ms`` [ms], the age
        of its latest obstacle points).
        """
        now = self.clock() if now is None else now
        out: dict[str, dict[str, Any]] = {}
        with self.lock:
            for rid in self.order:
                slot = self.slots[rid]
                age = slot.age("pose", now)
                p = slot.latest.get("pose")
                state = slot.latest.get("state")
                o_age = slot.age("obstacles", now)
                problem = self._problem(slot, now)
                out[rid] = {
                    "alive": bool(slot.alive),
                    "pose_age_ms": None if age is None else round(age * 1e3, 1),
                    "healthy": problem is None,
                    "problem": problem,
                    "pose": None if p is None else [p.msg.x, p.msg.y, math.degrees(p.msg.theta)],
                    "dropped": dict(slot.dropped),
                    "accepted": dict(slot.accepted),
                    "pose_jump": self.jumps.problem(rid),
                    "deadman": None if state is None else bool(state.msg.deadman),
                    "sensor": None if state is None else {
                        "sensing": state.msg.sensing,
                        "stale": state.msg.sensor_stale,
                        "name": state.msg.sensor,
                        "age_ms": state.msg.sensor_age_ms,
                        "points_age_ms": None if o_age is None else round(o_age * 1e3, 1),
                    },
                }
        return out

    def unknown_status(self) -> dict[str, Any]:
        """Return the samples dropped for unknown robot ids: ``total`` and ``by_id``."""
        with self.lock:
            return {"total": self.unknown_total, "by_id": dict(self.unknown)}
