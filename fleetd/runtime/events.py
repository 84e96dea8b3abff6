"""The operator's events between two ticks: a goal or a cancel, a job or its cancel, confirms.

The ``goal`` callback parses and checks the goal at once (:class:`~fleetd.runtime.goal_gate.
GoalGate`): a bad one is refused, counted (``counters.rejected_goals``) and shown as
``last_rejected``; a good one waits for the next tick (a newer one replaces it). The ``job``
callback parses a job as strictly (:class:`~fleetd.runtime.keys.JobMsg`; a bad one is refused,
``counters.rejected_jobs``); whether it can run is decided on the loop thread
(:mod:`fleetd.runtime.jobs`). The ``confirm`` callback only counts. The loop takes them once per
tick (:meth:`OperatorEvents.take`), so that a goal or a job is always applied from one tick's
snapshot, on the loop thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleetd.control.jobplan import Job
from fleetd.errors import JobError, MessageError
from fleetd.runtime import keys as K
from fleetd.runtime.goal_gate import GoalGate
from fleetd.runtime.state import Pose

log = logging.getLogger("fleetd.daemon")


@dataclass(frozen=True)
class Taken:
    """What the operator sent since the last tick.

    Attributes:
        goal_sent: a goal or a cancel arrived (the newest counts).
        goal: its waypoints ``[(x [m], y [m], theta [rad]), ...]``; None for a cancel.
        confirms: how many ``confirm`` puts arrived.
        job_sent: a job or a job's cancel arrived (the newest counts).
        job: the job; None for a cancel.
    """

    goal_sent: bool
    goal: list[Pose] | None
    confirms: int
    job_sent: bool = False
    job: Job | None = None


class OperatorEvents:
    """Holds the operator's goal, cancel and confirms for the next tick (thread-safe).

    Args:
        gate: the goal gate.
        counters: the daemon's counters (``rejected_goals`` is counted here, under the lock).
        wall: wall clock [s] (the ``t`` of ``last_rejected``).
    """

    def __init__(
        self, gate: GoalGate, counters: dict[str, int], wall: Callable[[], float] = time.time
    ) -> None:
        self.gate = gate
        self.counters = counters
        self.wall = wall
        self.lock = threading.Lock()
        self._goal: tuple[list[Pose] | None] | None = None
        self._job: tuple[Job | None] | None = None
        self._confirms = 0
        self._last_rejected: dict[str, Any] | None = None

    def on_goal(self, payload: bytes) -> None:
        """A put on ``goal`` (any thread): checked now, applied at the next tick or refused."""
        try:
            goal = self.gate.parse(payload)
        except MessageError as exc:
            self.reject(str(exc))
            return
        with self.lock:
            self._goal = (goal,)

    def on_job(self, payload: bytes) -> None:
        """A put on ``job`` (any thread): parsed now, decided at the next tick, or refused."""
        try:
            msg = K.parse(K.JobMsg, payload)
            job = None if msg.cancel else Job.from_msg(msg)
        except (MessageError, JobError) as exc:
            self.reject(str(exc), "job")
            return
        with self.lock:
            self._job = (job,)

    def on_confirm(self) -> None:
        """A put on ``confirm`` (any thread)."""
        with self.lock:
            self._confirms += 1

    def reject(self, reason: str, key: str = "goal") -> None:
        """Refuse a goal (or a job): ``last_rejected`` says why, a counter counts it.

        Args:
            reason: why.
            key: ``goal`` (``counters.rejected_goals``) or ``job`` (``counters.rejected_jobs``).
        """
        with self.lock:
            self._last_rejected = {"t": self.wall(), "reason": reason, "key": key}
            self.counters["rejected_jobs" if key == "job" else "rejected_goals"] += 1
        log.warning("%s rejected: %s", key, reason)

    def take(self) -> Taken:
        """What arrived since the last call (the loop, once per tick)."""
        with self.lock:
            goal, self._goal = self._goal, None
            job, self._job = self._job, None
            confirms, self._confirms = self._confirms, 0
        return Taken(goal is not None, None if goal is None else goal[0], confirms,
                     job is not None, None if job is None else job[0])

    def snapshot(self) -> tuple[dict[str, Any] | None, dict[str, int]]:
        """``(last_rejected, counters)``, copied at one instant.

        A goal refused meanwhile is in both or in neither.
        """
        with self.lock:
            last = None if self._last_rejected is None else dict(self._last_rejected)
            return last, dict(self.counters)


__all__ = ["OperatorEvents", "Taken"]
