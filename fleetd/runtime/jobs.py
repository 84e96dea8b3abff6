"""The daemon's transport job (issue 23, ``docs/jobs.md``): the ``job`` key to the runner's steps.

A put on ``fleet/<fleet>/job`` is parsed by the ``job`` callback as strictly as a goal
(:class:`~fleetd.runtime.keys.JobMsg`, :meth:`OperatorEvents.on_job
<fleetd.runtime.events.OperatorEvents.on_job>`); once per tick, on the loop thread,
:meth:`JobTracker.apply` takes it:

* a job is refused (the reason in ``last_rejected``, ``counters.rejected_jobs``; nothing
  changes) while a job runs or is being planned, while the fleet is on its way to a goal
  (controller stage ``S1``, ``S2``, ``WAIT_CONFIRM``, or a goal being planned), when the site's
  map refuses its pickup or drop (as a goal's), or while a robot lacks a fresh pose; otherwise it
  is validated and planned from this tick's measured poses by the runner's
  :meth:`~fleetd.control.jobs.JobRunner.check` on a planning worker (the planner process of
  ``planning.worker``: a job's plan takes a second or more, many ticks), and refused with the
  reason when it is bad or impossible. A goal that has ARRIVED (or none) is replaced by the job
  once it is planned;
* ``{"cancel": true}`` drops a job being planned and ends a running one with every robot
  stopped where it is (``CANCELLED``); a cancel on the ``goal`` key does the same
  (:meth:`JobTracker.cancel`);
* ``confirm`` puts go to the runner while a job runs (``DOCK`` and ``RELEASE`` wait for one
  unless ``stages.payload: auto``).

While a job runs the tick's control stage calls :meth:`JobTracker.run` (the runner's
:meth:`~fleetd.control.jobs.JobRunner.step`) instead of the goal's controller, by the control
stage's calls: :meth:`JobTracker.back` when a HOLD ends (the runner goes on with the same phase,
:meth:`~fleetd.control.jobs.JobRunner.reform`), :meth:`JobTracker.run` for the step, then
:meth:`ControlStage.command <fleetd.runtime.control_stage.ControlStage.command>` for the
commands. Every hold of a goal holds a job the same way (the safety stage runs first). In CARRY
the carry's plan is the goal planning's (:meth:`GoalPlanning.adopt
<fleetd.runtime.planning.GoalPlanning.adopt>`): shown as ``status.plan`` and replanned once on a
stall from the fleet, as a goal's (:meth:`JobTracker.replanned`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from fleetd.config import FleetConfig
from fleetd.control.jobs import (
    CANCELLED,
    CARRY,
    DOCK,
    DONE,
    Job,
    JobPlan,
    JobRunner,
    JobStep,
)
from fleetd.control.planner import GoalCheck
from fleetd.errors import JobError
from fleetd.runtime import keys as K
from fleetd.runtime.events import OperatorEvents, Taken
from fleetd.runtime.inputs import Snapshot
from fleetd.runtime.plan_worker import PlanWorker, make_worker
from fleetd.runtime.planning import GoalPlanning, Planned
from fleetd.safety import HoldPolicy

log = logging.getLogger("fleetd.daemon")

GOAL_MOVING = ("S1", "S2", "WAIT_CONFIRM")
"""Controller stages of a goal under way: a job is refused in them."""


class JobPlanner:
    """What the planning worker plans a job with: the fleet config (inherited by the fork).

    Args:
        config: the fleet config.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.runner = JobRunner(config)

    def plan(self, start: Any, goals: Any) -> Any:
        """``plan_job`` of the job ``start`` for the robots at ``goals`` (the poses)."""
        return self.runner.check(start, goals)

    def with_points(self, points: Any, radius: float) -> Any:
        """A job is planned on the configured obstacles and map only (no sensed points)."""
        return self


@dataclass(frozen=True)
class JobRequest:
    """A job to plan on the worker (plain data: it crosses to the planner process).

    Attributes:
        job: the job.
        poses: ``(n, 3)`` the robots' measured poses when it arrived [m, m, rad].
    """

    job: Job
    poses: Any

    def run(self, planner: Any) -> tuple[JobPlan | None, str | None]:
        """``(plan, None)``, or ``(None, reason)`` when the job is refused (a JobError)."""
        try:
            return planner.plan(self.job, self.poses), None
        except JobError as exc:
            return None, str(exc)


class JobTracker:
    """The daemon's job: taken from the operator, planned, run, shown (the loop thread only).

    Args:
        config: the fleet config.
        keys: the fleet's keys (named in the reasons).
        events: the operator's events (refusals go to ``last_rejected``).
        planning: the goal planning (the carry's plan is shown and replanned there).
        counters: the daemon's counters (``jobs``, ``rejected_jobs``, ``job_cancels``,
            ``confirms``, ``stalls``).
        worker: the planning worker (default: :func:`~fleetd.runtime.plan_worker.make_worker`
            of ``planning.worker``; closed by :meth:`close`).
    """

    def __init__(
        self,
        config: FleetConfig,
        keys: K.Keys,
        events: OperatorEvents,
        planning: GoalPlanning,
        counters: dict[str, int],
        worker: PlanWorker | None = None,
    ) -> None:
        self.keys = keys
        self.events = events
        self.goal_planning = planning
        self.counters = counters
        self.on_map = GoalCheck.from_config(config)  # the site's map (issue 21), as for a goal
        self.runner = JobRunner(config)
        self.worker = worker if worker is not None else make_worker(
            JobPlanner(config), config.planning.worker
        )
        self.planning: Job | None = None
        """The job on the worker, or None."""
        self.last: JobStep | None = None
        """The runner's last step (None before a job's first step)."""
        self.shown = False
        """The runner's job (running or ended) is the daemon's: status.job shows it, the
        control stage steps it; a goal taken afterwards clears it."""
        self._stalled = False
        self._carry: JobPlan | None = None  # the job whose carry the goal planning holds

    # ------------------------------------------------------------------ state
    @property
    def active(self) -> bool:
        """A job runs (ASSEMBLE to RETURN)."""
        return self.shown and self.runner.active

    @property
    def busy(self) -> bool:
        """A job runs or is being planned: goals and other jobs are refused."""
        return self.active or self.planning is not None

    @property
    def owns(self) -> bool:
        """The control stage steps the job (running, or ended and not replaced by a goal)."""
        return self.shown

    def busy_reason(self) -> str:
        """Why a goal or another job is refused now (:attr:`busy`)."""
        if self.planning is not None:
            what = f"a job is being planned{_named(self.planning)}"
        else:
            plan = self.runner.plan
            what = (f"a job is running{_named(None if plan is None else plan.job)} "
                    f"(phase {self.runner.phase})")
        return f'{what}: cancel it first (put {{"cancel": true}} on {self.keys.job})'

    # ------------------------------------------------------------------ the operator
    def apply(self, taken: Taken, snap: Snapshot, now: float, goal_stage: str | None) -> bool:
        """The operator's job or cancel; a plan the worker finished; confirms while a job runs.

        Args:
            taken: the operator's events of this tick.
            snap: this tick's snapshot (the measured poses a job is planned from).
            now: monotonic time [s] (the runner's clock).
            goal_stage: the goal's controller stage when a goal is set or being planned, else
                None (a goal under way refuses a job).

        Returns:
            True when a job started this tick (the caller clears the goal it replaces).
        """
        if taken.job_sent:
            if taken.job is None:
                self.cancel(f"put on {self.keys.job}")
            else:
                self._request(taken.job, snap, goal_stage)
        started = self._poll(now)
        if taken.confirms and self.active:
            self.counters["confirms"] += taken.confirms
            phase = self.runner.phase
            if self.runner.confirm():
                log.info("job: payload %s confirmed", "mounted" if phase == DOCK else "released")
            else:  # never ahead of time: a confirm counts in DOCK and RELEASE only
                log.warning("confirm ignored: the job is in %s (it counts in DOCK and RELEASE)",
                            phase)
        return started

    def _request(self, job: Job, snap: Snapshot, goal_stage: str | None) -> None:
        if self.busy:
            self.events.reject(self.busy_reason(), "job")
            return
        if goal_stage in GOAL_MOVING:
            self.events.reject(
                f"the fleet is on its way to a goal (stage {goal_stage}): cancel it first "
                f'(put {{"cancel": true}} on {self.keys.goal})', "job")
            return
        if goal_stage == "PLANNING":
            self.events.reject("a goal is being planned: cancel it first "
                               f'(put {{"cancel": true}} on {self.keys.goal})', "job")
            return
        why = self._off_map(job)
        if why is not None:
            self.events.reject(why, "job")
            return
        if snap.pose_problems:
            rid, why = next(iter(snap.pose_problems.items()))
            self.events.reject(f"robot {rid} has no fresh pose ({why}): a job is planned from "
                               "every robot's measured pose", "job")
            return
        self.worker.submit(JobRequest(job, snap.poses.copy()), ("job", job))
        self.planning = job
        log.info("job%s: planning (pickup %s, drop %s, park %s)", _named(job),
                 job.as_dict()["pickup"], job.as_dict()["drop"], job.park)

    def _off_map(self, job: Job) -> str | None:
        """Why the site's map refuses the pickup or the drop (as it would a goal), or None.

        The formation must fit there (every slot ``safety.individual`` from a blocked cell, the
        centroid ``safety.team``): the job's own plan reads the configured obstacles only.
        """
        for name, pose in (("pickup", job.pickup), ("drop", job.drop)):
            try:
                self.on_map.check([pose], JobError)
            except JobError as exc:
                return f"job {name} {str(exc).removeprefix('goal ')}"
        return None

    def _poll(self, now: float) -> bool:
        if self.planning is None:
            return False
        done = self.worker.poll()
        if done is None:
            return False
        job, self.planning = self.planning, None
        plan, refused = done.value if done.value is not None else (None, None)
        if plan is None:
            why = refused or f"the job could not be planned: {done.error}"
            self.events.reject(why, "job")
            return False
        try:
            self.runner.begin(plan, now)
        except JobError as exc:  # never: busy refuses a second job
            self.events.reject(str(exc), "job")
            return False
        self.shown, self.last, self._stalled = True, None, False
        self.counters["jobs"] += 1
        log.info("job%s started (planned in %.2f s): ASSEMBLE, assignment %s", _named(job),
                 done.seconds, plan.as_dict(self.runner.ids)["assignment"])
        return True

    def cancel(self, why: str) -> bool:
        """Drop a job being planned, end a running one (every robot stops where it is).

        Returns:
            True when there was one to cancel.
        """
        had = False
        if self.planning is not None:
            self.worker.cancel()
            self.planning = None
            had = True
        phase = self.runner.phase
        if self.active and self.runner.cancel():
            had = True
            log.info("job cancelled in %s (%s): every robot stopped where it is", phase, why)
        self._carry_over()
        if had:
            self.counters["job_cancels"] += 1
        elif why.endswith(self.keys.job):
            log.info("job cancel (%s): no job to cancel", why)
        return had

    def release(self) -> None:
        """A goal was taken: the ended job is no longer the daemon's (status.job null)."""
        if not self.active:
            self.shown, self.last = False, None

    # ------------------------------------------------------------------ the control stage
    def back(self, hold: HoldPolicy, now: float) -> None:
        """The fleet may move: after a HOLD, the job goes on with the same phase."""
        if hold.take_reform() and self.active:
            self.runner.reform(now)
            log.info("fleet back: the job goes on in %s", self.runner.phase)

    def run(
        self, poses: Any, points: Any, now: float, sensed: Any = None
    ) -> tuple[JobStep, str, str]:
        """One step of the job at ``poses`` around ``points``: ``(step, stage, reason)``.

        ``sensed``: the drivers' obstacle points of the tick ``(k, 2)`` [m] (a stalled carry's
        replan goes round them), or None.

        Raises:
            FleetError: the runner refused the inputs (the tick holds).
        """
        out = self.runner.step(poses, points, now)
        self.last = out
        plan = self.runner.plan
        if out.phase == CARRY and plan is not None:
            if self._carry is not plan:  # the carry began: its plan is the goal planning's
                self.goal_planning.adopt([plan.job.drop], plan.carry_plan)
                self._carry = plan
            res = out.result
            if res is not None and sensed is not None:  # issue 14: one replan on a stall
                index = int(getattr(res, "waypoint_index", 0) or 0)
                self.goal_planning.on_tick(res, sensed, index)
        else:
            self._carry_over()
        return out, out.stage, self.reason(out)

    def replanned(self, done: Planned | None) -> None:
        """A stalled carry's replan the worker finished: its waypoints become the carry's."""
        if done is None or done.kind != "replan" or not done.waypoints:
            return
        if self.runner.phase == CARRY and self._carry is not None:
            self.runner.replan_carry(done.waypoints)
            log.warning("job: the carry replanned after a stall (%d waypoints)",
                        len(done.waypoints))

    def _carry_over(self) -> None:
        """The carry ended (or never began): the goal planning forgets its plan."""
        if self._carry is not None:
            self._carry = None
            self.goal_planning.cancelled()

    def reason(self, out: JobStep) -> str:
        """The status's reason for a job step (a stall is counted once, and said)."""
        job = self.runner.plan.job if self.runner.plan is not None else None
        name = _named(job)
        f = self.keys
        if out.phase == DONE:
            return f"job{name} done"
        if out.phase == CANCELLED:
            return f"job{name} cancelled: every robot stopped where it is"
        if out.stage == "WAIT_CONFIRM":
            what = "docked: waiting for the payload" if out.phase == DOCK else (
                "at the drop: waiting for the release")
            return f"job{name} {out.phase}: {what} (put on {f.confirm})"
        texts = {
            "ASSEMBLE": "the robots drive to their slots",
            "RETURN": "the robots drive back to their parking spots"
            if job is not None and job.park == "start" else "the robots back off the payload",
            "S1": "CARRY: forming up before moving",
            "S2": "CARRY: moving to the drop",
        }
        text = f"job{name} {texts.get(out.stage, out.phase)}"
        stalled = out.stalled_s
        if stalled is not None:
            text += (f": no progress for {stalled:.0f} s (blocked? "
                     f'{{"cancel": true}} on {f.job} stops every robot)')
            if not self._stalled:
                self.counters["stalls"] += 1
                log.warning("job stalled: %s", text)
        self._stalled = stalled is not None
        if not out.solved:
            text += f" (safe fallback: {out.status})"
        return text

    # ------------------------------------------------------------------ what is shown
    def status(self) -> dict[str, Any] | None:
        """``status.job`` (``docs/jobs.md``): None without a job of the daemon's."""
        if not self.shown:
            return None
        out = self.runner.status(self.last)
        if out is not None and self.last is not None:
            out["slots"] = [[round(float(v), 4) for v in s] for s in self.last.slots]
            out["targets"] = [[round(float(v), 4) for v in s] for s in self.last.targets]
        return out

    def fields(self) -> dict[str, Any]:
        """The telemetry line's job fields (null without a job).

        ``job_phase``, ``job_id``, and ``job_targets``: ``[[x, y], ...]`` [m] each robot's target
        of the phase (its slot, its parking spot's offset point, its back-off point), config
        order: the assignment the views draw.
        """
        if not self.shown or self.runner.plan is None:
            return {"job_phase": None, "job_id": None, "job_targets": None}
        last = self.last
        return {
            "job_phase": self.runner.phase,
            "job_id": self.runner.plan.job.id,
            "job_targets": None if last is None else last.targets.tolist(),
        }

    @property
    def phase(self) -> str | None:
        """The job's phase, or None without a job of the daemon's."""
        return self.runner.phase if self.shown else None

    def close(self) -> None:
        """Stop the planning worker."""
        self.worker.close()


def _named(job: Job | None) -> str:
    """`` 'crate-7'`` for a job with an id, else ``""``."""
    return f" {job.id!r}" if job is not None and job.id else ""


__all__ = ["GOAL_MOVING", "JobPlanner", "JobRequest", "JobTracker"]
