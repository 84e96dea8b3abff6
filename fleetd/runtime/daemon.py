"""The fleet daemon: a fixed-rate loop from the drivers' data to one command per robot.

A thin loop over small parts, each with one job. Each tick (``config.rate_hz``, absolute
deadlines, :mod:`fleetd.runtime.rate`):

1. **inputs** (:mod:`~fleetd.runtime.intake`): the tick's
   :class:`~fleetd.runtime.inputs.Snapshot` of the latest valid samples of every robot; the
   operator's events since the last tick (:mod:`~fleetd.runtime.events`) applied to the goal
   (:mod:`~fleetd.runtime.goals`: a goal goes to the planning worker with the snapshot's measured
   poses, :mod:`~fleetd.runtime.planning`; a plan the worker finished is applied) and to the
   transport job (:mod:`~fleetd.runtime.jobs`: a job is checked and planned on its own worker
   from the snapshot's measured poses, or refused);
2. **measure** (:mod:`~fleetd.runtime.prediction`): the poses' times, the localization filter;
3. **safety** (:mod:`~fleetd.runtime.safety_stage`): STOPPED (e-stop latched), HOLD (restart,
   stale or lost robot, a latched pose jump, a silent sensor, a deadman, recovery), or move;
4. **control** (:mod:`~fleetd.runtime.control_stage`), when moving: the poses predicted for when
   the command acts, the obstacle points seen from them, one
   :meth:`Controller.step <fleetd.control.Controller.step>` (IDLE, S1, S2, WAIT_CONFIRM, ARRIVED),
   or, while a job is the daemon's, one step of its runner instead
   (:meth:`JobTracker.run <fleetd.runtime.jobs.JobTracker.run>`: ASSEMBLE, DOCK, CARRY,
   RELEASE, RETURN, DONE);
5. **outputs** (:mod:`~fleetd.runtime.publish`): ``robot/<id>/cmd`` for every robot (zero
   unless the controller ran), then the measured wheel speeds are taken (they decide nothing
   of the command: :meth:`Intake.late <fleetd.runtime.intake.Intake.late>`), then
   ``telemetry`` (the record line,
   :mod:`~fleetd.runtime.telemetry`) handed to the record writer's queue as well
   (:mod:`~fleetd.runtime.record_writer`), ``status`` at 5 Hz and the status queries parked
   meanwhile (:mod:`~fleetd.runtime.status`), the state file when the goal or waypoint changed
   (:class:`~fleetd.runtime.state.GoalStore`), and the systemd keep-alive.

Zenoh callbacks only parse, validate and store; the loop does the work. The only exception is the
e-stop: its callback latches STOPPED and publishes zero commands at once, under the same lock as
the loop's publishing, so no motion command leaves after an e-stop was received. What may take
longer than a tick runs on its own thread or process: planning (``fleetd-planner``) and the
record and live view (``fleetd-record``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from threadpoolctl import threadpool_limits

from fleetd.config import FleetConfig
from fleetd.errors import FleetError
from fleetd.runtime import keys as K
from fleetd.runtime.control_stage import MOVING_STAGES, Command, ControlStage
from fleetd.runtime.events import OperatorEvents
from fleetd.runtime.goal_gate import GoalGate
from fleetd.runtime.goals import ControllerLike, GoalTracker
from fleetd.runtime.inputs import FleetInputs, Snapshot
from fleetd.runtime.intake import Handlers, Intake
from fleetd.runtime.jobs import JobTracker
from fleetd.runtime.measure import Measure
from fleetd.runtime.notify import Notifier
from fleetd.runtime.planning import GoalPlanning
from fleetd.runtime.prediction import TickPrediction
from fleetd.runtime.publish import Outputs
from fleetd.runtime.rate import RateTimer
from fleetd.runtime.record import Sink, encode_line
from fleetd.runtime.record_writer import open_sinks
from fleetd.runtime.safety_stage import SafetyStage
from fleetd.runtime.state import GoalStore
from fleetd.runtime.status import Facts, StatusBuilder, pose_dict
from fleetd.runtime.telemetry import TickLine
from fleetd.safety import ESTOP, RESTART, STOPPED

log = logging.getLogger("fleetd.daemon")

STATUS_HZ = 5.0
"""Rate of the ``status`` publication [Hz]."""

COUNTERS = (
    "goals",
    "cancels",
    "rejected_goals",
    "jobs",
    "job_cancels",
    "rejected_jobs",
    "confirms",
    "estops",
    "resumes",
    "callback_errors",
    "tick_errors",
    "stalls",
    "record_errors",
    "record_dropped",
    "pose_jumps",
    "obstacle_points_old",
    "obstacle_points_reduced",
    "obstacle_points_thinned",
    "samples_dropped_unparsed",
)
"""The status's ``counters``, in order."""


def wait_limit(wait_s: float, period: float) -> float:
    """How long past the boundary the loop waits for the period's poses at most [s].

    ``timing.tick_wait_ms`` counted from the first pose of the period may take it up to twice
    that, or half a period when that is shorter (the tick's work must fit in what is left),
    but never below ``tick_wait_ms`` itself.

    Args:
        wait_s: ``timing.tick_wait_ms`` [s].
        period: the loop's period [s].
    """
    return max(wait_s, min(2.0 * wait_s, 0.5 * period))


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
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        # inputs
        self.inputs = FleetInputs(config, clock, wall)
        self.gate = GoalGate(config)
        self.events = OperatorEvents(self.gate, self.counters, wall)
        # Ticks on the wall clock's period boundaries, like the drivers (see wait_fresh below).
        self.timer = RateTimer(config.rate_hz, clock, phase=0.0, wall=wall)
        # measure
        self.measure = Measure(config)
        self.prediction = TickPrediction(config)  # issue 8: filter + state predictor
        self.pipeline = self.prediction.pipeline
        # safety: the policy, pure and clock-injected (fleetd/safety/)
        self.safety = SafetyStage(config, self.keys.resume, clock, wall, self.counters)
        self.latch, self.hold, self.health = self.safety.latch, self.safety.hold, self.safety.health
        self.obstacle_map, self.others = self.safety.obstacle_map, self.safety.others
        self.intake = Intake(self.keys, self.inputs, self.others, self.counters)
        # control
        self.planning = GoalPlanning(config, self.measure)  # issue 14: the team's path planner
        self.goals = GoalTracker(self.ctrl, self.planning, self.events, self.counters)
        self.control = ControlStage(self.ctrl, self.keys, self.n, self.planning, self.counters)
        try:  # issue 23: transport jobs, planned on their own worker (forked before the loop)
            self.jobs = JobTracker(config, self.keys, self.events, self.planning, self.counters)
        except Exception:
            self.planning.close()
            raise
        # outputs
        self.notifier = notifier if notifier is not None else Notifier()
        try:
            self.recorder, self.sinks = open_sinks(config, record, sinks)
        except FleetError:
            self.planning.close()  # its planner process
            self.jobs.close()
            raise
        sf = state_file if state_file is not None else config.state_file
        self.store = GoalStore(sf)
        self.state_file = self.store.file
        self._restore()

        self.tick_count = 0
        self.stage = "HOLD"
        self.reason = "starting"
        self._status_every = max(1, round(config.rate_hz / STATUS_HZ))
        self.lines = TickLine(self.measure, self.timer, wall, clock())
        self._view: dict[str, Any] = {}
        self.status_builder = StatusBuilder(
            config, self.keys.status, self, self.lines.step_us, clock, wall
        )
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        try:
            self.outputs = Outputs(session, self.keys, self.ids, wall, self._sent)
            self.intake.declare(session, Handlers(
                goal=self.events.on_goal,
                job=self.events.on_job,
                confirm=self.events.on_confirm,
                estop=self._on_estop,
                resume=self._on_resume,
                query=self.status_builder.ask,
            ))
        except Exception as exc:
            self.planning.close()  # its planner process
            self.jobs.close()
            self.sinks.close()
            raise FleetError(f"cannot declare the daemon's zenoh entities: {exc}") from None
        self.build_status()

    # ------------------------------------------------------------------ state file
    def _restore(self) -> None:
        """A restarted daemon: its goal back from the state file, held until a resume."""
        restored = self.store.restore(self.gate.check)
        if restored is None:
            return
        if restored.goal is None:
            log.error("%s; starting without a goal, in HOLD", restored.error)
            self.latch.trip(RESTART, f"state file not used: {restored.error}")
            self.safety.restart_note = f" (state file not used: {restored.error})"
            return
        self.goals.restore(restored.goal, restored.index)
        path = self.store.file.path if self.store.file is not None else None
        self.latch.trip(RESTART, f"restarted with the goal of {path}")
        log.warning(
            "restarted with goal %s (waypoint %d) from %s: HOLD until a put on %s",
            [pose_dict(p) for p in restored.goal],
            self.goals.index,
            path,
            self.keys.resume,
        )

    # ------------------------------------------------------------------ e-stop, resume
    def _on_estop(self, cause: str | None = None) -> None:
        """A put on ``estop`` (its callback): STOPPED and zero commands, at once.

        Args:
            cause: what latched it (default: the put on the fleet's ``estop`` key).
        """
        with self.outputs.lock:
            first = self.latch.trip(ESTOP, cause or f"put on {self.keys.estop}")
            self.counters["estops"] += 1
            self.outputs.zeros(self.tick_count)
        if first:
            log.warning("E-STOP (%s): every command is zero until a put on %s",
                        cause or f"put on {self.keys.estop}", self.keys.resume)

    def _on_resume(self) -> None:
        """A put on ``resume``: leave STOPPED or a restart's HOLD; release latched pose jumps."""
        with self.outputs.lock:
            was = self.latch.latched
            self.latch.resume()
            released = self.inputs.resume()  # latched pose jumps: the new poses are accepted
            self.counters["resumes"] += 1
        if was:
            log.info("resume received")
        if released:
            log.warning("resume: accepting the new poses of %s", ", ".join(released))

    def _sent(self, t: float, u: np.ndarray) -> None:
        """Every set of commands published (zeros included): the deadman watch, the history."""
        self.inputs.commanded()  # issue 20.5: a robot in deadman while commanded is a HOLD
        self.prediction.sent(t, u)  # what the robots were told

    # ------------------------------------------------------------------ the tick
    def tick(self) -> dict[str, Any]:
        """Run one tick now (the loop calls it at each deadline); returns the telemetry line."""
        snap = self.intake.snapshot(self.clock)  # 1. inputs
        for rid in self.inputs.take_driver_estops():  # an e-stop a driver got, maybe not we
            self._on_estop(f"robot {rid}: its driver latched an e-stop")
        self._operator(snap)
        wall_now = self.wall()  # the prediction's "now", on the clock of the pose stamps
        t_obs = self.prediction.observation_times(snap, wall_now)  # 2. measure
        self.prediction.fuse(snap, t_obs)
        job = self.jobs.owns  # issue 23: a job's runner steps the fleet instead of the goal
        has_goal = self.goals.goal is not None or self.jobs.active
        hold = self.safety.decide(snap, has_goal)  # 3. safety
        res: Any = None
        pred: Any = None
        filtered: np.ndarray | None = None
        if hold is not None:
            stage, reason = hold.stage, hold.reason
        else:  # 4. control
            if job:
                self.jobs.back(self.hold, self.clock())
            else:
                self.control.back(self.hold)
            try:
                pred, filtered = self.prediction.predict(snap.poses, t_obs, wall_now)
                points = self.safety.obstacles(pred.poses, snap, wall_now)
                if job:
                    res, stage, reason = self.jobs.run(pred.poses, points, self.clock(),
                                                       snap.obstacles)
                else:
                    res, stage, reason = self.control.run(
                        pred.poses, self.goals.for_controller(), points
                    )
                    if stage == "IDLE" and self.jobs.planning is not None:
                        reason = "planning the job: the fleet starts once it is planned"
            except FleetError as exc:
                res = None
                stage, reason = "HOLD", f"control error: {exc}"
                self.hold.note_error(has_goal)
        self.safety.end(snap)
        cmd = self.control.command(res, stage, reason)
        cmd = self._publish(cmd, snap)  # 5. outputs
        snap = self.intake.late(snap)  # the measured wheels, once the commands left
        self.timer.done()
        if cmd.stage != self.stage:
            log.info("stage %s -> %s: %s", self.stage, cmd.stage, cmd.reason)
        self.stage, self.reason = cmd.stage, cmd.reason
        step = res
        if job:  # the job's step: its controller's result, if it solved this tick
            res = None if res is None else res.result
        elif res is not None:
            self.goals.track(res)
        line = self.lines.build(
            self.tick_count, snap, res, cmd.stage, cmd.reason, cmd.u, cmd.wheels, self.goals,
            self.safety.stats,
        )
        if job:
            if step is not None:  # the job's own report, on its ticks without a solve too
                line["solved"], line["status"] = bool(step.solved), str(step.status)
                line["stalled_s"] = step.stalled_s
        else:  # issue 14: replan once on a stall, from the fleet (on the worker; when done)
            self.planning.on_tick(res, snap.obstacles, self.goals.index - self.goals.offset)
        line["plan"] = self.planning.view()  # issue 14
        line.update(self.jobs.fields())  # issue 23: job_phase, job_id
        line.update(self.prediction.fields(pred if res is not None else None, filtered))
        given = self.safety.points  # what the controller was given (the live view draws it)
        self._emit(line, snap.obstacles if given is None else given)
        self.tick_count += 1
        return line

    def _operator(self, snap: Snapshot) -> None:
        """The operator's events of this tick: to the job (issue 23) and to the goal."""
        taken = self.events.take()
        if taken.goal_sent:
            if taken.goal is None and self.jobs.busy:  # a goal's cancel cancels the job too
                self.jobs.cancel(f"put on {self.keys.goal}")  # (and a goal left, as ever)
            elif taken.goal is not None and self.jobs.busy:
                self.events.reject(self.jobs.busy_reason())
                taken = replace(taken, goal_sent=False)
            elif taken.goal is not None:
                self.jobs.release()  # a job that ended is no longer shown
        goal_stage: str | None = None
        if self.planning.planning:
            goal_stage = "PLANNING"
        elif self.goals.goal is not None:
            goal_stage = str(self.ctrl.stage)
        if self.jobs.apply(taken, snap, self.clock(), goal_stage) and self.goals.goal is not None:
            self.goals.clear()  # the job replaces a goal that arrived (or never started)
            log.info("the job replaces the goal")
        if self.jobs.active:  # no goal meanwhile; the goal planning holds the carry's plan
            self.jobs.replanned(self.planning.poll())
            return
        self.goals.apply(taken, snap)

    def _publish(self, cmd: Command, snap: Snapshot) -> Command:
        """Publish the tick's commands; an e-stop received during the tick makes them zeros."""
        with self.outputs.lock:
            if self.latch.estopped and cmd.stage != STOPPED:
                # an e-stop received during this tick: nothing that moves leaves after it
                zero = np.zeros((self.n, 2))
                cmd = Command(zero, zero, STOPPED, f"e-stop latched: put on {self.keys.resume} "
                              "to release")
            self.outputs.commands(cmd.u, cmd.wheels, snap.pose_seq, self.tick_count)
        return cmd

    def _emit(self, line: dict[str, Any], sensed: Any = None) -> None:
        self._view = line
        text = encode_line(line)
        self.outputs.telemetry(text)
        status = None
        if self.tick_count % self._status_every == 0:
            status = self.build_status()
            self.outputs.status(self.status_builder.payload)
        self.sinks.tick(line, status, text, sensed)  # record, live view: queued, never raises
        self.store.save(self.goals.goal, self.goals.index)
        self.status_builder.serve(self._facts, status)  # the queries parked meanwhile

    def _controller_goal(self) -> Any:
        """The controller's goal now (:meth:`GoalTracker.for_controller`)."""
        return self.goals.for_controller()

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
        self.counters["samples_dropped_unparsed"] = self.inputs.received_dropped
        last_rejected, counters = self.events.snapshot()
        return Facts(
            stage=self.stage,
            reason=self.reason,
            goal=self.goals.goal,
            waypoint_index=self.goals.index,
            line=self._view,
            obstacle_stats=self.safety.stats,
            prediction=dict(self.prediction.view) or None,
            counters=counters,
            last_rejected=last_rejected,
            job=self.jobs.status(),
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
                    self._wait_poses(wait_s)
                    self.timer.wait(stop)
                    if stop.is_set():
                        break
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

    def _wait_poses(self, wait_s: float) -> None:
        """Sleep until the poses of the next deadline's period are in, or ``wait_s`` after it.

        The drivers publish their poses at the period's boundary, where the next deadline is
        (:class:`~fleetd.runtime.rate.RateTimer` with a phase): the loop sleeps on the poses'
        arrival (:meth:`FleetInputs.wait_fresh
        <fleetd.runtime.inputs.FleetInputs.wait_fresh>`) rather than on the deadline and then
        on the poses, so that it wakes once a tick, when the last pose is in (issue 24: on
        this machine the work right after a wake-up costs several times its cost in a busy
        loop, and each wake-up pays it). Poses in before the deadline (a driver's clock ahead)
        leave the timer's sleep to the deadline; none at all (``wait_s`` 0, no deadline yet)
        leave the timer alone.

        The wait ends ``wait_s`` after the boundary, or ``wait_s`` after the first of the
        period's poses when that is later, and never past :func:`wait_limit` after the
        boundary (up to which it waits while none has come): on a loaded machine the whole
        fleet's poses come late together (20 driver processes on two cores: 4-6 ms after the
        boundary), and a wait counted from the boundary alone then ticked before they came,
        from the previous period's poses, and kept them from being taken in time for the next
        tick too (their callback waits for the tick's interpreter lock).
        """
        if wait_s <= 0.0:
            return
        target = self.timer.upcoming()
        if target is None or target + wait_s <= self.clock():
            return
        # Poses received since half a period before the boundary are this period's.
        period = self.timer.period
        self.inputs.wait_fresh(target - 0.5 * period, target + wait_s, wait_s,
                               target + wait_limit(wait_s, period))

    def _tick_failed(self, exc: BaseException) -> None:
        """A tick raised: zero commands, and a status that says FAULT (not the last stage)."""
        self.counters["tick_errors"] += 1
        log.exception("tick failed; commanding zero")
        self._safe_zero()
        fault = self.health.failed(exc)
        self.hold.note_error(self.goals.goal is not None)
        self.stage, self.reason = fault.stage, fault.reason
        try:
            built = self.build_status()
            self.outputs.status(self.status_builder.payload)
            self.status_builder.serve(self._facts, built)
        except Exception:
            log.exception("cannot publish the status")

    def _safe_zero(self) -> None:
        try:
            with self.outputs.lock:
                self.outputs.zeros(self.tick_count)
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
            self.outputs.status(self.status_builder.payload)
        except Exception:
            pass
        self.status_builder.stopped()
        self.planning.close()
        self.jobs.close()
        self.intake.undeclare()
        self.outputs.undeclare()
        self.sinks.close()
        self.notifier.close()
        log.info("fleetd stopped")


__all__ = ["COUNTERS", "MOVING_STAGES", "STATUS_HZ", "ControllerLike", "Daemon", "GoalGate",
           "Measure", "wait_limit"]
