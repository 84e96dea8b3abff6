"""The fleet daemon: a fixed-rate loop from the drivers' data to one command per robot.

It reads the latest driver data, steps the controller and publishes the commands, with the
safety fallbacks of the runtime.

Each tick (``config.rate_hz``, absolute deadlines, see :mod:`fleetd.runtime.rate`):

1. take a :class:`~fleetd.runtime.inputs.Snapshot` of the latest valid samples of every robot;
2. apply the operator's events received since the last tick (goal, cancel, confirm): a goal is
   handed to the planning worker with the snapshot's measured poses
   (:mod:`fleetd.runtime.planning`), and a plan the worker finished is applied;
3. decide: STOPPED (e-stop latched), HOLD (restart, stale or lost robot, a latched pose jump, a
   silent sensor, a deadman, recovery), or a
   :meth:`Controller.step <fleetd.control.Controller.step>` (IDLE, S1, S2, WAIT_CONFIRM, ARRIVED);
4. publish ``robot/<id>/cmd`` for every robot (zero unless the controller ran);
5. publish ``telemetry`` (the record line), hand it to the record writer's queue
   (:mod:`fleetd.runtime.record_writer`), publish ``status`` at 5 Hz and answer the status
   queries parked meanwhile (:mod:`fleetd.runtime.status`), save the state file when the goal
   or waypoint changed, and send the systemd keep-alive.

Latency compensation (issue 8, ``docs/prediction.md``): each tick the new poses go to the
localization filter (``filter.enabled``), and the controller is called with the poses the
:class:`~fleetd.control.filter.PosePipeline` predicts for the time the next command acts, from
the pose stamps ``t`` (or, with ``timing.clocks_synced: false``, the receipt times minus
``timing.pose_latency_ms``) and the daemon's own command history: every command it publishes,
zeros on HOLD and STOP included, is recorded. All these times are on the wall clock
(``wall``), the clock of the pose stamps. The telemetry line carries ``prediction`` (the mode),
``horizon`` (per robot [s]), ``predicted`` (the poses the controller was given) and
``target_time`` (the wall-clock time they are predicted for [s]), null on ticks without a
control step, and ``filtered`` (the filter's estimates) with the filter.

Zenoh callbacks only parse, validate and store; the loop does the work. The only exception is the
e-stop: its callback latches STOPPED and publishes zero commands at once, under the same lock as
the loop's publishing, so no motion command leaves after an e-stop was received. What may take
longer than a tick runs on its own thread: planning (``fleetd-planner``) and the record and live
view (``fleetd-record``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh
from threadpoolctl import threadpool_limits

from fleetd.config import RESERVED_ID, FleetConfig
from fleetd.control.filter import PosePipeline
from fleetd.control.planner import GoalCheck
from fleetd.errors import FleetError, MessageError, PlanningError
from fleetd.geometry import clearance
from fleetd.kinematics import wrap_angle
from fleetd.runtime import keys as K
from fleetd.runtime.inputs import LEAVES, FleetInputs, Snapshot
from fleetd.runtime.notify import Notifier
from fleetd.runtime.planning import GoalPlanning
from fleetd.runtime.rate import RateTimer
from fleetd.runtime.record import Sink, Sinks, encode_line, open_record
from fleetd.runtime.record_writer import SinkWriter
from fleetd.runtime.site import OTHER_TEAMS_RING, OtherTeams
from fleetd.runtime.state import Pose, SavedState, StateFile
from fleetd.runtime.status import Facts, StatusBuilder, pose_dict
from fleetd.safety import (
    ESTOP,
    RESTART,
    STOPPED,
    HoldPolicy,
    ObstacleMap,
    SafetyLatch,
    TickHealth,
)

log = logging.getLogger("fleetd.daemon")

STATUS_HZ = 5.0
"""Rate of the ``status`` publication [Hz]."""
MOVING_STAGES = ("S1", "S2")
"""Controller stages in which a HOLD ends with :meth:`Controller.reform`."""


class ControllerLike(Protocol):
    """The part of :class:`fleetd.control.Controller` the daemon uses."""

    @property
    def stage(self) -> str:
        """The state machine's stage."""
        ...

    def step(self, poses: Any, goal: Any = None, obstacles: Any = None) -> Any:
        """One control step."""
        ...

    def confirm_payload(self) -> None:
        """Tell the controller the payload is mounted."""
        ...

    def reform(self) -> None:
        """Back to S1."""
        ...

    def reset(self) -> None:
        """IDLE."""
        ...


class GoalGate:
    """Parses and validates operator goals.

    A goal is rejected (:class:`MessageError` with the reason) when its payload is not a valid
    :class:`~fleetd.runtime.keys.GoalMsg`, when a waypoint lies outside ``config.workspace``, or
    when a waypoint lies within ``config.safety.team`` of a configured obstacle.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.workspace = config.workspace
        self.obstacles = config.obstacle_shapes()
        self.team = config.safety.team
        self.on_map = GoalCheck.from_config(config)  # issue 21: the site's map

    def parse(self, payload: bytes) -> list[Pose] | None:
        """Return the goal's waypoints ``[(x [m], y [m], theta [rad]), ...]``, None for a cancel.

        Raises:
            MessageError: the goal is malformed or not allowed.

        """
        msg = K.parse(K.GoalMsg, payload)
        if msg.cancel:
            return None
        poses = msg.poses()
        self.check(poses)
        return poses

    def check(self, poses: list[Pose]) -> None:
        """Check goal poses against the workspace and the obstacles.

        Raises:
            MessageError: a waypoint is outside the workspace or too close to an obstacle.

        """
        for k, (x, y, _th) in enumerate(poses):
            where = f"waypoint {k} " if len(poses) > 1 else "goal "
            if self.workspace is not None and not self.workspace.contains(x, y):
                raise MessageError(
                    f"{where}({x:g}, {y:g}) is outside the workspace "
                    f"x={list(self.workspace.x)}, y={list(self.workspace.y)}"
                )
            c = clearance(self.obstacles, np.array([x, y]))
            if c < self.team:
                raise MessageError(
                    f"{where}({x:g}, {y:g}) is {c:.2f} m from an obstacle, closer than "
                    f"safety.team = {self.team:g} m"
                )
        self.on_map.check(poses, MessageError)  # issue 21: refused by the map, goal named


class Measure:
    """Formation error, centroid and team heading of poses, for ticks without a control step.

    Uses the control core's own tasks (:class:`~fleetd.control.FormationTask`,
    :class:`~fleetd.control.NavigationTask`), so the figures match the controller's.
    """

    def __init__(self, config: FleetConfig) -> None:
        from fleetd.control import FleetState, NavigationTask
        from fleetd.control.controller import formation_error_of, make_formation_task

        n = len(config.robots)
        shape = np.asarray(config.formation.shape, dtype=float)
        self.offsets = np.array([config.robot_params(i).offset for i in range(n)])
        self.state = FleetState
        self.formation = make_formation_task(config)  # follows formation.task (issue 14)
        self.error_of = formation_error_of
        self.navigation = NavigationTask.from_shape(shape, config.heading_weights(), 1.0, 1.0)

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Return ``(formation_error (m,) [m], centroid (2,) [m], heading [rad])``.

        None when a pose is missing (NaN).
        """
        if not np.isfinite(poses).all():
            return None
        st = self.state.from_poses(poses, self.offsets)
        fe = np.asarray(self.error_of(self.formation, st), dtype=float)
        return fe, np.asarray(st.centroid, dtype=float), self.navigation.team_heading(st)


class Daemon:
    """The fleet daemon around a controller, over an open Zenoh session.

    Args:
        config: the fleet config.
        session: an open Zenoh session (the daemon declares and undeclares its own entities; the
            caller closes the session).
        controller: the controller (default ``fleetd.control.Controller(config)``).
        record: a record path, or None (``.jsonl``: appended to; ``.mcap``: a new file,
            :func:`~fleetd.runtime.record.open_record`).
        sinks: more :class:`~fleetd.runtime.record.Sink` s given every tick (e.g. the Foxglove
            server), on the record writer's thread; their exceptions are counted in
            ``sinks.errors`` and the ticks the writer could not keep up with in
            ``sinks.dropped``, never raised.
        state_file: the state file path (default ``config.state_file``; None = no state file).
        notifier: the systemd notifier (default from ``$NOTIFY_SOCKET``).
        clock: monotonic clock [s].
        wall: wall clock [s] (messages' ``t``).

    Raises:
        FleetError: the record or the Zenoh entities cannot be created.

    """

    def __init__(
        self,
        config: FleetConfig,
        session: zenoh.Session,
        *,
        controller: ControllerLike | None = None,
        record: str | Path | None = None,
        state_file: str | Path | None = None,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
        sinks: Sequence[Sink] | None = None,
    ) -> None:
        self.config = config
        self.session = session
        self.keys = K.Keys(config.fleet)
        if controller is None:
            from fleetd.control import Controller

            controller = Controller(config)
        self.ctrl: ControllerLike = controller
        self.clock, self.wall = clock, wall
        self.ids = config.robot_ids()
        self.n = len(self.ids)
        self.inputs = FleetInputs(config, clock, wall)
        # Ticks on the wall clock's period boundaries, like the drivers (see wait_fresh below).
        self.timer = RateTimer(config.rate_hz, clock, phase=0.0, wall=wall)
        self.gate = GoalGate(config)
        self.measure = Measure(config)
        self.planning = GoalPlanning(config, self.measure)  # issue 14: the team's path planner
        self.pipeline = PosePipeline(config)  # issue 8: filter + state predictor
        self._fused: list[tuple[int, float] | None] = [None] * self.n  # (seq, t) fused last
        self._prediction_view: dict[str, Any] = {}
        self.notifier = notifier if notifier is not None else Notifier()
        self.recorder = open_record(record, config, source="daemon") if record else None
        self.sinks = SinkWriter(
            Sinks([*([self.recorder] if self.recorder else []), *(sinks or [])])
        )
        sf = state_file if state_file is not None else config.state_file
        self.state_file = StateFile(sf) if sf else None

        self._lock = threading.Lock()  # operator events
        self._pub_lock = threading.Lock()  # e-stop latch + command publishing
        self._pred_lock = threading.Lock()  # the pipeline's command history (after _pub_lock)
        # The safety policy, pure and clock-injected (fleetd/safety/): the e-stop / restart latch,
        # the hold and recovery rules, the loop's own health, the tick's obstacle points.
        self.latch = SafetyLatch(clock)
        self.hold = HoldPolicy(self.ids, config.watchdog.recover_s, self.keys.resume)
        self.health = TickHealth()
        self.obstacle_map = ObstacleMap(
            config.obstacle_shapes(),
            np.array([config.robot_params(i).offset for i in range(self.n)]),
            config.safety.sensing_range,
            config.sensing.sectors,
            known=config.sensing.known_obstacles,
            grid=config.grid_map(),  # issue 21: the site's map binds like the shapes
        )
        self._obstacle_stats: dict[str, int] | None = None
        self.others = OtherTeams(config, wall)  # site.avoid_teams: the other teams' robots
        self._restart_note = ""
        self._pending_goal: tuple[bool, list[Pose] | None] | None = None
        self._confirms = 0
        self._last_rejected: dict[str, Any] | None = None
        self.counters: dict[str, int] = {
            "goals": 0,
            "cancels": 0,
            "rejected_goals": 0,
            "confirms": 0,
            "estops": 0,
            "resumes": 0,
            "callback_errors": 0,
            "tick_errors": 0,
            "stalls": 0,
            "record_errors": 0,
            "record_dropped": 0,
            "pose_jumps": 0,
            "obstacle_points_old": 0,
            "obstacle_points_reduced": 0,
            "obstacle_points_thinned": 0,
        }
        self._stalled = False
        self._goal: list[Pose] | None = None  # the full goal (all waypoints)
        self._wp_offset = 0  # index in _goal of the controller's first waypoint
        self._wp_index = 0
        self._saved: tuple[Any, int] | None = None
        self._restore_state()

        self.tick_count = 0
        self.stage = "HOLD"
        self.reason = "starting"
        self._t_start = clock()
        self._cmd_seq = 0
        self._status_every = max(1, round(config.rate_hz / STATUS_HZ))
        self._step_us: deque[float] = deque(maxlen=1000)
        self._view: dict[str, Any] = {}
        self.status_builder = StatusBuilder(config, self.keys.status, self, self._step_us,
                                            clock, wall)
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

        try:
            self._declare()
        except FleetError:
            self.planning.close()  # its planner process
            self.sinks.close()
            raise
        self.build_status()

    # ------------------------------------------------------------------ zenoh entities
    def _declare(self) -> None:
        s, k = self.session, self.keys
        try:
            self._cmd_pubs = [s.declare_publisher(k.cmd(i)) for i in self.ids]
            self._status_pub = s.declare_publisher(k.status)
            self._telemetry_pub = s.declare_publisher(k.telemetry)
            self._subs = [
                s.declare_subscriber(k.robot_wildcard(leaf), self._guard(self._sample_cb(leaf)))
                for leaf in LEAVES
            ]
            self._subs += [
                s.declare_subscriber(k.goal, self._guard(self._on_goal)),
                s.declare_subscriber(k.confirm, self._guard(self._on_confirm)),
                s.declare_subscriber(k.estop, self._guard(self._on_estop)),
                s.declare_subscriber(k.resume, self._guard(self._on_resume)),
            ]
            # site.avoid_teams: the other teams' poses wait in a ring channel for the next tick
            # (no callback thread woken per sample: half of a site daemon's samples)
            self._other_subs: list[Any] = [
                s.declare_subscriber(key, zenoh.handlers.RingChannel(OTHER_TEAMS_RING))
                for key in self.others.keys()
            ]
            self._subs += self._other_subs
            self._alive_sub = s.liveliness().declare_subscriber(
                k.alive_wildcard, self._guard(self._on_alive), history=True
            )
            self._queryable = s.declare_queryable(k.status, self._guard(self.status_builder.ask))
            self._token = s.liveliness().declare_token(k.alive(RESERVED_ID))
        except Exception as exc:
            raise FleetError(f"cannot declare the daemon's zenoh entities: {exc}") from None

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def wrapped(arg: Any) -> None:
            try:
                fn(arg)
            except Exception:  # a callback must never raise into zenoh
                self.counters["callback_errors"] += 1
                log.exception("error in a zenoh callback")

        return wrapped

    def _sample_cb(self, leaf: str) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            rid = self.keys.robot_id_of(str(sample.key_expr))
            if rid is None:
                return
            self.inputs.on_sample(leaf, rid, sample.payload.to_bytes())

        return cb

    def _take_other_teams(self) -> None:
        try:
            self.others.drain(self._other_subs)
        except Exception:  # like a callback: never into the loop
            self.counters["callback_errors"] += 1
            log.exception("error taking the other teams' poses")

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        if rid is None or rid == RESERVED_ID:
            return
        self.inputs.on_alive(rid, sample.kind == zenoh.SampleKind.PUT)

    def _reject(self, reason: str) -> None:
        with self._lock:
            self._last_rejected = {"t": self.wall(), "reason": reason}
            self.counters["rejected_goals"] += 1
        log.warning("goal rejected: %s", reason)

    def _on_goal(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            goal = self.gate.parse(sample.payload.to_bytes())
        except MessageError as exc:
            self._reject(str(exc))
            return
        with self._lock:
            self._pending_goal = (True, goal)

    def _on_confirm(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._confirms += 1

    def _on_estop(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self._pub_lock:
            first = self.latch.trip(ESTOP, f"put on {self.keys.estop}")
            self.counters["estops"] += 1
            self._publish(np.zeros((self.n, 2)), np.zeros((self.n, 2)), [None] * self.n)
        if first:
            log.warning("E-STOP: every command is zero until a put on %s", self.keys.resume)

    def _on_resume(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self._pub_lock:
            was = self.latch.latched
            self.latch.resume()
            released = self.inputs.resume()  # latched pose jumps: the new poses are accepted
            self.counters["resumes"] += 1
        if was:
            log.info("resume received")
        if released:
            log.warning("resume: accepting the new poses of %s", ", ".join(released))

    # ------------------------------------------------------------------ state file
    def _restore_state(self) -> None:
        if self.state_file is None:
            return
        try:
            saved = self.state_file.load()
            if saved is not None and saved.goal:
                self.gate.check(saved.goal)
        except FleetError as exc:
            log.error("%s; starting without a goal, in HOLD", exc)
            self.latch.trip(RESTART, f"state file not used: {exc}")
            self._restart_note = f" (state file not used: {exc})"
            return
        if saved is None or saved.remaining() is None:
            return
        self._goal = list(saved.goal or [])
        self._wp_offset = min(max(saved.waypoint_index, 0), len(self._goal) - 1)
        self._wp_index = self._wp_offset
        self.latch.trip(RESTART, f"restarted with the goal of {self.state_file.path}")
        self._saved = (self._goal_key(), self._wp_index)
        log.warning(
            "restarted with goal %s (waypoint %d) from %s: HOLD until a put on %s",
            [pose_dict(p) for p in self._goal],
            self._wp_index,
            self.state_file.path,
            self.keys.resume,
        )

    def _goal_key(self) -> Any:
        return None if self._goal is None else tuple(self._goal)

    def _save_state(self) -> None:
        if self.state_file is None:
            return
        key = (self._goal_key(), self._wp_index)
        if key == self._saved:
            return
        try:
            self.state_file.save(SavedState(goal=self._goal, waypoint_index=self._wp_index))
            self._saved = key
        except FleetError as exc:
            log.error("%s", exc)

    # ------------------------------------------------------------------ the tick
    def _apply_events(self, snap: Snapshot) -> None:
        """The operator's goal, cancel and confirms; the plan the worker finished (issue 20.7)."""
        with self._lock:
            pending, self._pending_goal = self._pending_goal, None
            confirms, self._confirms = self._confirms, 0
        if pending is not None:
            _, goal = pending
            if goal is None:
                self.planning.cancelled()  # issue 14; a plan on the worker is dropped
                self._goal = None
                self._wp_offset = self._wp_index = 0
                self.ctrl.reset()
                self.counters["cancels"] += 1
                log.info("goal cancelled")
            else:
                try:  # planned from this tick's measured poses, on the worker (issue 20.6/7)
                    ready = self.planning.request_goal(goal, snap.poses, snap.pose_problems)
                except PlanningError as exc:
                    self._reject(str(exc))  # like other bad goals: the old goal stays
                    ready = None
                if ready is not None:  # planner: none
                    self._set_goal(ready)
        done = self.planning.poll()
        if done is not None and done.kind == "goal":
            if done.waypoints is None:
                self._reject(done.error or "the goal could not be planned")
            else:
                self._set_goal(done.waypoints)
        elif done is not None and done.waypoints is not None:  # issue 14: replanned on a stall
            self._goal, self._wp_offset, self._wp_index = done.waypoints, 0, 0
        if confirms:
            self.counters["confirms"] += confirms
            self.ctrl.confirm_payload()
            log.info("payload confirmed")

    def _set_goal(self, goal: list[Pose]) -> None:
        self._goal = goal
        self._wp_offset = self._wp_index = 0
        self.counters["goals"] += 1
        log.info("new goal %s", [pose_dict(p) for p in goal])

    def _controller_goal(self) -> Any:
        if self._goal is None:
            return None
        rest = self._goal[self._wp_offset :]
        return rest[0] if len(rest) == 1 else rest

    def _moving_reason(self, stage: str, res: Any) -> str:
        f = self.keys
        reasons = {
            "IDLE": f"no goal (put one on {f.goal})",
            "S1": "S1: forming up before moving",
            "S2": "S2: moving to the goal",
            "WAIT_CONFIRM": f"formed up: waiting for the payload (put on {f.confirm})",
            "ARRIVED": "arrived at the goal",
        }
        text = reasons.get(stage, stage)
        if stage == "IDLE" and self.planning.planning:
            text = "planning the goal: the fleet starts once it is planned"
        stalled = getattr(res, "stalled_s", None)
        if stage == "S2" and stalled is not None:
            goal = res.goal
            dist = math.hypot(res.centroid[0] - goal[0], res.centroid[1] - goal[1])
            text = (
                f"S2: no progress towards the goal for {stalled:.0f} s, {dist:.2f} m from it "
                "(blocked by obstacles? put waypoints around them, another goal, or "
                f'{{"cancel": true}} on {f.goal})'
            )
            if not self._stalled:
                self.counters["stalls"] += 1
                log.warning("fleet stalled: %s", text)
        self._stalled = stage == "S2" and stalled is not None
        if not getattr(res, "solved", True):
            text += f" (safe fallback: {getattr(res, 'status', '?')})"
        return text

    def tick(self) -> dict[str, Any]:
        """Run one tick now (the loop calls it at each deadline); returns the telemetry line."""
        now = self.clock()
        if self._other_subs:
            self._take_other_teams()
        snap = self.inputs.snapshot(now)
        self._apply_events(snap)
        wall_now = self.wall()  # the prediction's "now", on the clock of the pose stamps
        res: Any = None
        pred: Any = None
        filtered: np.ndarray | None = None
        t_obs = self._observation_times(snap, wall_now)
        self._fuse(snap, t_obs)
        has_goal = self._goal is not None
        hold = self.hold.decide(
            self.latch.trips(),
            snap.problems,
            snap.recovering,
            has_goal=has_goal,
            restart_note=self._restart_note,
        )
        self._obstacle_stats = None
        tick_points: np.ndarray | None = None  # what the controller was given (the live view)
        if hold is not None:
            stage, reason = hold.stage, hold.reason
        else:
            if self.hold.take_reform() and self.ctrl.stage in MOVING_STAGES:
                self.ctrl.reform()
                log.info("fleet back: re-forming (S1)")
            try:
                with self._pred_lock:
                    pred, filtered = self.pipeline.predict(snap.poses, t_obs, wall_now)
                # The map's obstacles bind on every backend: known shapes + the drivers' points,
                # reduced, seen from the poses the controller is given (fleetd/safety/obstacles.py).
                sensed = snap.obstacles
                others = self.others.points(wall_now) if self.others.enabled else sensed[:0]
                if len(others):  # the other teams' robots, with their footprint
                    sensed = np.vstack([sensed, others])
                points, ostats = self.obstacle_map.points(pred.poses, sensed)
                tick_points = points
                self._obstacle_stats = ostats.as_dict()
                self.counters["obstacle_points_reduced"] += ostats.reduced
                res = self.ctrl.step(pred.poses, goal=self._controller_goal(), obstacles=points)
                stage = str(res.stage)
                reason = self._moving_reason(stage, res)
            except FleetError as exc:
                res = None
                stage, reason = "HOLD", f"control error: {exc}"
                self.hold.note_error(has_goal)
        self.counters["obstacle_points_old"] += snap.obstacles_old
        u = np.zeros((self.n, 2))
        wheels = np.zeros((self.n, 2))
        if res is not None:
            u_r = np.asarray(res.u, dtype=float)
            w_r = np.asarray(res.wheels, dtype=float)
            if u_r.shape == (self.n, 2) and np.isfinite(u_r).all() and np.isfinite(w_r).all():
                u, wheels = u_r, w_r
            else:
                stage, reason = "HOLD", "control error: non-finite or misshaped command"
        with self._pub_lock:
            if self.latch.estopped and stage != STOPPED:
                # an e-stop received during this tick: nothing that moves leaves after it
                stage, reason = STOPPED, f"e-stop latched: put on {self.keys.resume} to release"
                u, wheels = np.zeros((self.n, 2)), np.zeros((self.n, 2))
            self._publish(u, wheels, snap.pose_seq)
        self.timer.done()
        if stage != self.stage:
            log.info("stage %s -> %s: %s", self.stage, stage, reason)
        self.stage, self.reason = stage, reason
        line = self._line(snap, res, stage, reason, u, wheels)
        # issue 14: replan once on a stall, from the fleet (on the worker; applied when done)
        self.planning.on_tick(res, snap.obstacles, self._wp_index - self._wp_offset)
        line["plan"] = self.planning.view()  # issue 14
        line.update(self._prediction_fields(pred if res is not None else None, filtered))
        self._emit(line, snap.obstacles if tick_points is None else tick_points)
        self.tick_count += 1
        return line

    def _publish(self, u: np.ndarray, wheels: np.ndarray, pose_seq: list[int | None]) -> None:
        """Publish one :class:`~fleetd.runtime.keys.CmdMsg` per robot (values must be finite).

        The payload is built as a plain dict with CmdMsg's field names (validating a pydantic
        model per robot per tick costs more than the rest of the publishing).
        """
        t = self.wall()
        self._cmd_seq += 1
        ul, wl = u.tolist(), wheels.tolist()
        finite = bool(np.isfinite(u).all() and np.isfinite(wheels).all()) and math.isfinite(t)
        enc = K.encode_finite if finite else K.encode  # else as before: MessageError
        for i, pub in enumerate(self._cmd_pubs):
            msg: dict[str, Any] = {
                "t": t,
                "seq": self._cmd_seq,
                "v": ul[i][0],
                "omega": ul[i][1],
                "left": wl[i][0],
                "right": wl[i][1],
                "tick": self.tick_count,
            }
            if pose_seq[i] is not None:
                msg["pose_seq"] = pose_seq[i]
            pub.put(enc(msg))
        self.inputs.commanded()  # issue 20.5: a robot in deadman while commanded is a HOLD
        with self._pred_lock:
            self.pipeline.sent(t, u)  # what the robots were told, zeros included

    # ------------------------------------------------------------------ prediction (issue 8)
    def _observation_times(self, snap: Snapshot, wall_now: float) -> np.ndarray:
        """Observation times ``(n,)`` of the snapshot's poses on the wall clock [s].

        The stamps ``t`` with ``timing.clocks_synced``; else the receipt times (the pipeline
        then subtracts ``timing.pose_latency_ms``). NaN for robots without a pose.
        """
        if self.config.timing.clocks_synced:
            return np.asarray(snap.pose_t, dtype=float).copy()
        at_rx = self.config.timing.pose_latency_ms * 1e-3  # the inputs' age at receipt [s]
        return wall_now - (np.asarray(snap.pose_age, dtype=float) - at_rx)

    def _fuse(self, snap: Snapshot, t_obs: np.ndarray) -> None:
        """Feed the poses that are new since the last tick to the filter (every tick)."""
        if self.pipeline.filter is None:
            return
        fresh = [False] * self.n
        for i, seq in enumerate(snap.pose_seq):
            key = None if seq is None else (int(seq), float(snap.pose_t[i]))
            if key is not None and key != self._fused[i]:
                fresh[i] = True
                self._fused[i] = key
        if any(fresh):
            with self._pred_lock:  # the filter reads the command history
                self.pipeline.fuse(snap.poses, t_obs, fresh)

    def _prediction_fields(self, pred: Any, filtered: np.ndarray | None) -> dict[str, Any]:
        """The telemetry fields of the tick's prediction (null on ticks without a step)."""
        fields: dict[str, Any] = {
            "prediction": self.pipeline.mode,
            "horizon": None if pred is None else pred.horizon,
            "predicted": None if pred is None else pred.poses,
            "target_time": None if pred is None else pred.target_time,
        }
        if self.pipeline.filter is not None:
            fields["filtered"] = filtered
        self._prediction_view = {
            "mode": self.pipeline.mode,
            "cmd_latency_ms": self.config.timing.cmd_latency_ms,
            "clocks_synced": self.config.timing.clocks_synced,
            "horizon_ms": None if pred is None else [float(h) * 1e3 for h in pred.horizon],
            "filter": None
            if self.pipeline.filter is None
            else self.pipeline.filter.stats().as_dict(),
        }
        return fields

    def _line(
        self,
        snap: Snapshot,
        res: Any,
        stage: str,
        reason: str,
        u: np.ndarray,
        wheels: np.ndarray,
    ) -> dict[str, Any]:
        fe: np.ndarray | None
        centroid: np.ndarray | None
        if res is not None:
            fe = np.asarray(res.formation_error, dtype=float)
            centroid = np.asarray(res.centroid, dtype=float)
            heading: float | None = float(res.heading)
            heading_error: float | None = float(res.heading_error)
            target = None if res.goal is None else [float(v) for v in res.goal]
            self._wp_index = self._wp_offset + int(getattr(res, "waypoint_index", 0) or 0)
            step_us: float | None = float(res.step_us)
            self._step_us.append(float(res.step_us))
        else:
            m = self.measure(snap.poses)
            fe, centroid, heading = (m[0], m[1], m[2]) if m else (None, None, None)
            heading_error = None
            if self._goal is not None and heading is not None:
                tgt = self._goal[min(self._wp_index, len(self._goal) - 1)]
                target = list(tgt)
                heading_error = float(wrap_angle(heading - tgt[2]))
            else:
                target = None
            step_us = None
        final = None if self._goal is None else self._goal[-1]
        dist = None
        if final is not None and centroid is not None:
            dist = float(math.hypot(centroid[0] - final[0], centroid[1] - final[1]))
        fe_max = None if fe is None or len(fe) == 0 else float(np.max(np.abs(fe)))
        t = self.timer
        ostats = self._obstacle_stats
        return {
            "t": snap.now - self._t_start,
            "wall": self.wall(),
            "tick": self.tick_count,
            "seq": self.tick_count,
            "stage": stage,
            "reason": reason,
            "poses": snap.poses,
            "u": u,
            "wheels": wheels,
            "wheels_measured": snap.wheels,
            "formation_error": fe,
            "formation_error_max": fe_max,
            "centroid": centroid,
            "heading": heading,
            "heading_error": heading_error,
            "goal": target,
            "final_goal": None if final is None else list(final),
            "waypoint_index": self._wp_index if self._goal is not None else None,
            "distance_to_goal": dist,
            # points given to the controller (known + sensed, reduced); the counts behind them
            "obstacles": len(snap.obstacles) if ostats is None else ostats["kept"],
            "obstacle_points": self._obstacle_stats,
            "pose_age_ms": snap.pose_age * 1e3,
            "step_us": step_us,
            "tick_us": None if t.last_work is None else t.last_work * 1e6,
            "period_ms": None if t.last_period is None else t.last_period * 1e3,
            "late": t.last_late,
            "solved": None if res is None else bool(res.solved),
            "status": None if res is None else str(res.status),
            "stalled_s": None if res is None else res.stalled_s,
        }

    def _emit(self, line: dict[str, Any], sensed: Any = None) -> None:
        self._view = line
        text = encode_line(line)
        self._telemetry_pub.put(text.encode())
        status = None
        if self.tick_count % self._status_every == 0:
            status = self.build_status()
            self._status_pub.put(self.status_builder.payload)
        self.sinks.tick(line, status, text, sensed)  # record, live view: queued, never raises
        self._save_state()
        self.status_builder.serve(self._facts, status)  # the queries parked meanwhile

    @property
    def record_state(self) -> str | None:
        """None without a record or live view, ``"ok"``, or ``"degraded"``.

        Degraded once a sink failed (a full disk, a broken viewer: counted by
        :class:`~fleetd.runtime.record.Sinks`) or the record writer fell behind and dropped a
        tick (:class:`~fleetd.runtime.record_writer.SinkWriter`); neither stops the loop.
        """
        if not self.sinks:
            return None
        return "ok" if self.sinks.healthy else "degraded"

    @property
    def last_line(self) -> dict[str, Any]:
        """The last tick's telemetry line (``{}`` before the first tick)."""
        return self._view

    # ------------------------------------------------------------------ status
    def _facts(self) -> Facts:
        """What the status shows of this tick (the loop thread)."""
        self.counters["record_errors"] = self.sinks.errors
        self.counters["record_dropped"] = self.sinks.dropped
        self.counters["pose_jumps"] = self.inputs.jumps.latches
        self.counters["obstacle_points_thinned"] = self.inputs.thinned
        with self._lock:  # one snapshot: a goal rejected meanwhile is in both or in neither
            last_rejected = None if self._last_rejected is None else dict(self._last_rejected)
            counters = dict(self.counters)
        return Facts(
            stage=self.stage,
            reason=self.reason,
            goal=self._goal,
            waypoint_index=self._wp_index,
            line=self._view,
            obstacle_stats=self._obstacle_stats,
            prediction=dict(self._prediction_view) or None,
            counters=counters,
            last_rejected=last_rejected,
        )

    def build_status(self) -> dict[str, Any]:
        """Build the ``status`` payload now (fields in ``docs/runtime.md``; the loop thread)."""
        return self.status_builder.build(self._facts())

    # ------------------------------------------------------------------ running
    def run(self, stop: threading.Event | None = None) -> None:
        """Run the loop until ``stop`` is set (or :meth:`stop` is called), then shut down.

        BLAS is pinned to one thread for the whole loop.
        """
        stop = stop if stop is not None else self._stop
        self._stop = stop
        with threadpool_limits(limits=1):
            log.info(
                "fleetd: fleet %r, %d robots, %.0f Hz loop, BLAS pinned to 1 thread "
                "(threadpoolctl), keys under %s/",
                self.config.fleet,
                self.n,
                self.config.rate_hz,
                self.keys.prefix,
            )
            last_status = -math.inf
            wait_s = self.config.timing.tick_wait_ms / 1e3
            try:
                while not stop.is_set():
                    start = self.timer.wait(stop)
                    if stop.is_set():
                        break
                    if wait_s > 0.0:
                        # The drivers published at this boundary too: take their fresh poses.
                        self.inputs.wait_fresh(start - 0.5 * self.timer.period, start + wait_s)
                    try:
                        self.tick()
                        self.health.ok()
                    except Exception as exc:
                        self._tick_failed(exc)
                        continue
                    self.notifier.ready(f"{self.stage}: {self.reason}")
                    self.notifier.watchdog()
                    now = self.clock()
                    if self.notifier.enabled and now - last_status >= 1.0:
                        last_status = now
                        self.notifier.status(f"{self.stage}: {self.reason}")
            finally:
                self.close()

    def _tick_failed(self, exc: BaseException) -> None:
        """A tick raised: zero commands, and a status that says FAULT (not the last stage)."""
        self.counters["tick_errors"] += 1
        log.exception("tick failed; commanding zero")
        self._safe_zero()
        fault = self.health.failed(exc)
        self.hold.note_error(self._goal is not None)
        self.stage, self.reason = fault.stage, fault.reason
        try:
            built = self.build_status()
            self._status_pub.put(self.status_builder.payload)
            self.status_builder.serve(self._facts, built)
        except Exception:
            log.exception("cannot publish the status")

    def _safe_zero(self) -> None:
        try:
            with self._pub_lock:
                self._publish(np.zeros((self.n, 2)), np.zeros((self.n, 2)), [None] * self.n)
        except Exception:
            log.exception("cannot publish zero commands")

    def start(self) -> None:
        """Run the loop in a background thread (tests, embedding)."""
        self._thread = threading.Thread(target=self.run, name="fleetd-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (and join the background thread, if any)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        else:
            self.close()

    def close(self) -> None:
        """Publish zero commands, say STOPPING, undeclare everything, close the record.

        Safe to call twice.
        """
        if self._closed:
            return
        self._closed = True
        self._safe_zero()
        self.notifier.stopping()
        self.stage, self.reason = "STOPPED", "daemon shutting down"
        try:
            self.build_status()
            self._status_pub.put(self.status_builder.payload)
        except Exception:
            pass
        self.status_builder.stopped()
        self.planning.close()
        entities: list[Any] = [*self._subs, self._alive_sub, self._queryable, self._token]
        for ent in entities:
            try:
                ent.undeclare()
            except Exception:
                pass
        for pub in [*self._cmd_pubs, self._status_pub, self._telemetry_pub]:
            try:
                pub.undeclare()
            except Exception:
                pass
        self.sinks.close()
        self.notifier.close()
        log.info("fleetd stopped")
