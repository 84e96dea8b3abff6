"""Transport jobs: the robots come to the payload, carry it, and go back (``docs/jobs.md``).

Pure: no I/O, no clocks (every call that needs the time takes ``now`` [s], any monotonic clock),
no Zenoh. A :class:`Job` is "the payload at the pickup goes to the drop"; :func:`plan_job`
validates it against the config and the robots' poses and plans it (:class:`JobPlan`), or
refuses it with the reason (:class:`~fleetd.errors.JobError`) before anything moves;
:class:`JobRunner` runs it, one :meth:`JobRunner.step` per control tick, through the phases

``ASSEMBLE`` -> ``DOCK`` -> ``CARRY`` -> ``RELEASE`` -> ``RETURN`` -> ``DONE``

(or ``CANCELLED``):

- ``ASSEMBLE``: every robot drives on its own (:meth:`Controller.step_individual`) out of its
  parking spot, along its route around the obstacles, the payload's footprint and the other
  robots' slots, and docks into its slot (the assignment of :mod:`fleetd.control.assign`, the
  approaches and order of :mod:`fleetd.control.docking`, the legs of
  :mod:`fleetd.control.legs`), apart from the other robots by ``jobs.separation``.
- ``DOCK``: every offset point within ``stages.arrive_position`` of its slot and every heading
  within ``stages.arrive_heading_deg``: ``WAIT_CONFIRM`` (zero commands) until
  :meth:`JobRunner.confirm` (payload mounted), unless ``stages.payload: auto``.
- ``CARRY``: S1/S2 to the drop, exactly as a goal (:meth:`Controller.step` of a controller
  whose formation order follows the assignment), along the planner's waypoints.
- ``RELEASE``: at ARRIVED, ``WAIT_CONFIRM`` until :meth:`JobRunner.confirm` (payload released),
  unless ``auto``.
- ``RETURN``: ``park: start``: every robot on its own back to where it stood when the job
  started (its pose: position and heading), as in ASSEMBLE; ``park: stay``: every robot backs
  its offset point off the payload by ``safety.individual``, out along its slot's corridor.
- ``DONE``: every robot on its parking spot (or backed off); zero commands.

:meth:`JobRunner.cancel` ends the job in any phase with every robot stopped where it is
(``CANCELLED``, zero commands); :meth:`JobRunner.reform` (after a HOLD) goes on with the same
phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetd.control import stages as st
from fleetd.control.controller import Controller, StepResult, parse_goal
from fleetd.control.jobplan import PARKS, Job, JobPlan, PhasePlan, Pose, carry_config, plan_job
from fleetd.control.legs import Legs, Measured
from fleetd.control.tasks.base import Array
from fleetd.errors import ControlError, JobError

if TYPE_CHECKING:
    from fleetd.config import FleetConfig

ASSEMBLE = "ASSEMBLE"
DOCK = "DOCK"
CARRY = "CARRY"
RELEASE = "RELEASE"
RETURN = "RETURN"
DONE = "DONE"
CANCELLED = "CANCELLED"
PHASES = (ASSEMBLE, DOCK, CARRY, RELEASE, RETURN, DONE, CANCELLED)
"""Every phase a job can be in, in order (``CANCELLED`` ends it from any phase)."""
RUNNING = (ASSEMBLE, DOCK, CARRY, RELEASE, RETURN)
"""The phases of a job that is not over."""


# --------------------------------------------------------------------------------------------
# Running a job
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JobStep:
    """What one tick of a job decided (arrays read-only).

    Attributes:
        stage: ``ASSEMBLE`` / ``RETURN`` in those phases; the carry's ``S1`` / ``S2``;
            ``WAIT_CONFIRM`` while ``DOCK`` or ``RELEASE`` waits for a confirmation; ``DONE``;
            ``IDLE`` after a cancel.
        phase: one of :data:`PHASES`.
        u: ``(n, 2)`` commands ``v`` [m/s], ``omega`` [rad/s], config order.
        wheels: ``(n, 2)`` wheel speeds ``(left, right)`` [rad/s].
        slots: ``(n, 2)`` the slots of the phase's place [m], shape order: at the pickup
            (ASSEMBLE, DOCK), at the drop (CARRY and after).
        targets: ``(n, 2)`` per robot the offset point's target of the phase [m]: its slot
            (ASSEMBLE to RELEASE), its parking spot's offset point or its back-off point
            (RETURN, DONE).
        assignment: ``(n,)`` robot ``i``'s slot index.
        slot_errors: ``(n,)`` per robot the distance of its offset point to its target [m].
        phase_s: time in the phase [s] (the callers' clock).
        robot_states: per robot its leg state in ASSEMBLE / RETURN (:mod:`fleetd.control.legs`),
            else the phase in lower case.
        result: the controller's :class:`StepResult` of this tick, or None (no solve).
        solved: every QP solved (True without a solve).
        status: the controller's status, or why the commands are zero.
        stalled_s: how long the job has made no progress [s] (``stages.stall_s``), else None.
    """

    stage: str
    phase: str
    u: Array
    wheels: Array
    slots: Array
    targets: Array
    assignment: tuple[int, ...]
    slot_errors: Array
    phase_s: float
    robot_states: tuple[str, ...]
    result: StepResult | None
    solved: bool
    status: str
    stalled_s: float | None


def _ro(a: Array) -> Array:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass
class _Progress:
    """No progress for ``stall_s`` in an individual phase: the legs' way left did not shrink."""

    stall_s: float
    step: float
    best: float = math.inf
    since: float | None = None
    states: tuple[str, ...] = ()

    def reset(self) -> None:
        self.best, self.since, self.states = math.inf, None, ()

    def update(self, now: float, remaining: float, states: tuple[str, ...]) -> float | None:
        if self.since is None or states != self.states or remaining < self.best - self.step:
            self.best, self.since, self.states = remaining, now, states
            return None
        if self.stall_s <= 0.0:
            return None
        waited = now - self.since
        return waited if waited >= self.stall_s else None


@dataclass
class _Clock:
    """When the phase began, and when the speed ramp (re)started [s]."""

    phase: float = 0.0
    ramp: float = 0.0
    durations: dict[str, float] = field(default_factory=dict)


class JobRunner:
    """Runs one transport job at a time (module docstring); pure, the caller's clock.

    Args:
        config: the fleet config.
        controller: the :class:`Controller` of the individual phases (default: a new one); the
            carry uses its own, built for each job (the formation order of the assignment).

    Example (the simulator's loop, ``fleetd/sim.py``)::

        runner = JobRunner(config)
        runner.start(Job((2, 0, 0), (12, -4, math.pi / 2)), poses, now=0.0)
        while runner.active:
            out = runner.step(poses, obstacles, now)
            ...  # send out.u; with payload: confirm, runner.confirm() at DOCK and RELEASE
    """

    def __init__(self, config: FleetConfig, controller: Controller | None = None) -> None:
        self.config = config
        self.ctrl = controller if controller is not None else Controller(config)
        self.n = self.ctrl.n
        self.ids = config.robot_ids()
        self.offset = np.asarray(self.ctrl.offset, dtype=float)
        sc = config.stages
        self.auto = sc.payload == "auto"
        self._pos_tol = float(sc.arrive_position)
        self._head_tol = math.radians(float(sc.arrive_heading_deg))
        self._pass = min(float(sc.waypoint_radius), float(config.jobs.route_margin) + 0.1)
        self._speed = float(config.jobs.speed)
        self._ramp_s = float(sc.start_ramp_s)
        self._progress = _Progress(float(sc.stall_s), float(sc.stall_progress))
        self.plan: JobPlan | None = None
        self.phase: str | None = None
        """The job's phase (:data:`PHASES`), None before the first job."""
        self.carry: Controller | None = None
        self.carry_goal: tuple[Pose, ...] = ()
        """The carry's waypoints ``(x, y, theta)`` [m, m, rad] (:meth:`replan_carry`)."""
        self.legs: Legs | None = None
        self._slots = _ro(np.zeros((self.n, 2)))
        self._targets = self._slots
        self._clock = _Clock()
        self._confirmed = False
        self._zero = _ro(np.zeros((self.n, 2)))

    # -- the job's life ----------------------------------------------------------------------

    @property
    def active(self) -> bool:
        """Whether a job is running (not DONE, not CANCELLED, not none)."""
        return self.phase in RUNNING

    @property
    def durations(self) -> dict[str, float]:
        """How long each finished phase of this job took [s] (the callers' clock)."""
        return dict(self._clock.durations)

    def check(self, job: Job, poses: Any) -> JobPlan:
        """Validate and plan ``job`` (:func:`plan_job`) without starting it."""
        return plan_job(self.config, job, poses)

    def start(self, job: Job, poses: Any, now: float) -> JobPlan:
        """Validate, plan and start ``job`` for the robots at ``poses`` at time ``now`` [s].

        Raises:
            JobError: a job is running, or the job is refused (:func:`plan_job`). Nothing is
                changed when it raises.
            ControlError: bad poses.
        """
        if self.active:
            raise JobError(
                f"a job is running (phase {self.phase}): cancel it first "
                '(put {"cancel": true} on the job key)'
            )
        return self.begin(plan_job(self.config, job, poses), now)

    def begin(self, plan: JobPlan, now: float) -> JobPlan:
        """Start a job already planned (:meth:`check`, e.g. on a planning worker) at ``now`` [s].

        The robots' parking spots are ``plan.starts`` (where they stood when it was planned).

        Raises:
            JobError: a job is running, or ``plan`` is not a plan of this fleet. Nothing is
                changed when it raises.
        """
        if self.active:
            raise JobError(
                f"a job is running (phase {self.phase}): cancel it first "
                '(put {"cancel": true} on the job key)'
            )
        if np.shape(plan.starts) != (self.n, 3):
            raise JobError(f"the plan is for {len(plan.starts)} robots, the fleet has {self.n}")
        carry = Controller(carry_config(self.config, plan.assignment.slot_of))
        carry.confirm_payload()  # the job's DOCK confirms; the carry must not wait again
        self.plan, self.carry, self.carry_goal = plan, carry, plan.carry
        self._clock = _Clock(durations={})
        self._confirmed = False
        self._enter(ASSEMBLE, float(now))
        return plan

    def confirm(self) -> bool:
        """The payload is mounted (DOCK) or released (RELEASE); False in any other phase."""
        if self.phase in (DOCK, RELEASE):
            self._confirmed = True
            return True
        return False

    def cancel(self) -> bool:
        """Stop every robot where it is and end the job (CANCELLED); False without a job."""
        if not self.active:
            return False
        self.phase = CANCELLED
        self.legs = None
        return True

    def reform(self, now: float | None = None) -> None:
        """Go on with the same phase after a HOLD: the carry re-forms (S1), the speed ramps again.

        ``now``: the time [s] the ramp restarts from (None: at the next step).
        """
        if self.phase == CARRY and self.carry is not None:
            self.carry.reform()
        self._clock.ramp = math.nan if now is None else float(now)
        self._progress.reset()

    def replan_carry(self, waypoints: Any) -> None:
        """Replace the carry's waypoints (the daemon's replan at a stall), radians.

        Raises:
            ControlError: not a pose or a list of poses.
        """
        wps = parse_goal(waypoints)
        if wps is None:
            raise ControlError("the carry needs at least one waypoint")
        self.carry_goal = wps

    # -- phases ------------------------------------------------------------------------------

    def _enter(self, phase: str, now: float) -> None:
        assert self.plan is not None
        if self.phase in RUNNING and self.phase is not None:
            self._clock.durations[self.phase] = now - self._clock.phase
        self.phase = phase
        self._clock.phase = self._clock.ramp = now
        self._confirmed = False
        self._progress.reset()
        plan = self.plan
        order = list(plan.assignment.slot_of)
        if phase == ASSEMBLE:
            self._slots = _ro(plan.pickup_slots)
            self._targets = _ro(plan.pickup_slots[order])
        elif phase == CARRY:
            self._slots = _ro(plan.drop_slots)
            self._targets = _ro(plan.drop_slots[order])
        elif phase == RETURN:
            self._targets = _ro(np.array([leg.spot[:2] for leg in plan.ret.legs]))
        if phase in (ASSEMBLE, RETURN):
            part = self.plan.assemble if phase == ASSEMBLE else self.plan.ret
            self.legs = Legs(list(part.legs), self.offset, self._pass, self._pos_tol,
                             self._head_tol)
            self.ctrl.separation.set_separation(part.separation)
            self.ctrl.keepout.set_polygons(part.keepout)
        else:
            self.legs = None
            self.ctrl.separation.set_separation(None)
            self.ctrl.keepout.set_polygons(())

    def _speed_now(self, now: float) -> Array:
        if math.isnan(self._clock.ramp):
            self._clock.ramp = now
        frac = 1.0 if self._ramp_s <= 0.0 else (now - self._clock.ramp) / self._ramp_s
        return np.full(self.n, self._speed * min(1.0, max(frac, 0.02)))

    def step(self, poses: Any, obstacles: Any, now: float) -> JobStep:
        """One control tick of the job: the commands for the robots at ``poses``.

        Args:
            poses: ``(n, 3)`` robot centre poses [m, m, rad], config order.
            obstacles: ``(k, 2)`` obstacle points in the world frame [m], or None.
            now: the time [s] (the same clock as :meth:`start`).

        Raises:
            ControlError: no job was ever started, bad poses or obstacles. Nothing is
                changed when it raises.
        """
        if self.plan is None or self.phase is None:
            raise ControlError("no job: start one first")
        p = self.ctrl._check_poses(poses)
        obs = self.ctrl._check_obstacles(obstacles)
        now = float(now)
        res: StepResult | None = None
        stalled: float | None = None
        status = ""
        stage = ""
        if self.phase == ASSEMBLE:
            assert self.legs is not None
            m = self.legs.measure(p)
            if m.all_docked:
                self._enter(DOCK, now)
            else:
                res, stalled = self._individual(m, obs, now, st.ASSEMBLE)
        if self.phase == DOCK:
            if self.auto or self._confirmed:
                self._enter(CARRY, now)
            else:
                stage, status = st.WAIT_CONFIRM, "docked: waiting for the payload (confirm)"
        if self.phase == CARRY:
            assert self.carry is not None
            res = self.carry.step(p, goal=self.carry_goal, obstacles=obs)
            stalled = res.stalled_s
            if res.stage == st.ARRIVED:
                self._enter(RELEASE, now)
                res = None
        if self.phase == RELEASE:
            if self.auto or self._confirmed:
                self._enter(RETURN, now)
            else:
                stage, status = st.WAIT_CONFIRM, "at the drop: waiting for the release (confirm)"
        if self.phase == RETURN:
            assert self.legs is not None
            m = self.legs.measure(p)
            if m.all_docked:
                self._enter(DONE, now)
            else:
                res, stalled = self._individual(m, obs, now, st.RETURN)
        if self.phase == DONE:
            stage, status = "DONE", "job done"
        if self.phase == CANCELLED:
            stage, status = st.IDLE, "job cancelled: every robot stopped where it is"
        if res is not None:
            stage, status = res.stage, res.status
        return self._out(p, res, stage, status, stalled, now)

    def _individual(
        self, m: Measured, obs: Array, now: float, stage: str
    ) -> tuple[StepResult, float | None]:
        assert self.legs is not None
        targets = self.legs.targets(m, self._speed_now(now))
        res = self.ctrl.step_individual(m.poses, targets, obs, stage)
        stalled = self._progress.update(now, self.legs.remaining(m), tuple(self.legs.state))
        return res, stalled

    def _out(
        self,
        p: Array,
        res: StepResult | None,
        stage: str,
        status: str,
        stalled: float | None,
        now: float,
    ) -> JobStep:
        plan = self.plan
        assert plan is not None and self.phase is not None
        slot_of = plan.assignment.slot_of
        targets = self._targets
        pts = p[:, :2] + self.offset[:, None] * np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
        errors = np.hypot(*(pts - targets).T)
        if self.legs is not None and self.phase in (ASSEMBLE, RETURN):
            states = tuple(self.legs.state)
        else:
            states = tuple(self.phase.lower() for _ in range(self.n))
        u = self._zero if res is None else res.u
        w = self._zero if res is None else res.wheels
        return JobStep(
            stage=stage,
            phase=self.phase,
            u=u,
            wheels=w,
            slots=self._slots,
            targets=targets,
            assignment=slot_of,
            slot_errors=_ro(errors),
            phase_s=now - self._clock.phase,
            robot_states=states,
            result=res,
            solved=True if res is None else res.solved,
            status=status,
            stalled_s=stalled,
        )

    def status(self, step: JobStep | None = None) -> dict[str, Any] | None:
        """The job's part of the daemon's status (``status.job``); None before any job.

        ``{id, phase, assignment: {robot_id: slot_index}, slot_errors: {robot_id: m},
        phase_s, durations: {phase: s}, pickup, drop, park}``; ``step``: the last
        :class:`JobStep` (its errors and ``phase_s``; null without).
        """
        if self.plan is None or self.phase is None:
            return None
        ids = self.ids
        out: dict[str, Any] = {
            "id": self.plan.job.id,
            "phase": self.phase,
            "assignment": {r: int(j) for r, j in zip(ids, self.plan.assignment.slot_of,
                                                     strict=True)},
            "slot_errors": None,
            "phase_s": None,
            "durations": {k: round(v, 3) for k, v in self._clock.durations.items()},
            **{k: v for k, v in self.plan.job.as_dict().items() if k != "id"},
        }
        if step is not None:
            out["slot_errors"] = {r: round(float(e), 4) for r, e in zip(ids, step.slot_errors,
                                                                       strict=True)}
            out["phase_s"] = round(step.phase_s, 3)
        return out


__all__ = [
    "ASSEMBLE",
    "CANCELLED",
    "CARRY",
    "DOCK",
    "DONE",
    "PARKS",
    "PHASES",
    "RELEASE",
    "RETURN",
    "RUNNING",
    "Job",
    "JobPlan",
    "JobRunner",
    "JobStep",
    "PhasePlan",
    "carry_config",
    "plan_job",
]
