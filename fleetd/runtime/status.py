"""The daemon's status: built on the loop thread from one snapshot, never per query.

:class:`StatusBuilder` builds the ``status`` payload (fields in ``docs/runtime.md``) on the
control thread: once per status period for the 5 Hz publication, and at the end of a tick when
queries are waiting. The Zenoh queryable's callback never builds anything: it parks the query
(:meth:`StatusBuilder.ask`) and the loop answers every parked query at the end of its tick with
a status built from that tick (:meth:`StatusBuilder.serve`), so a ``zenoh get`` right after a put
already shows its effect and never sees a half-updated daemon. While the loop is not ticking (a
hang, before the first tick) or when too many queries are parked, a query is answered at once
with the last status built.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleetd.encoding import encode_json, read_json
from fleetd.runtime.rate import Window
from fleetd.runtime.state import Pose

log = logging.getLogger("fleetd.status")

MAX_PARKED = 64
"""Queries parked for the next tick at most; more are answered at once with the last status."""
LOOP_STALE_S = 0.5
"""A loop that has not ticked for this long answers queries with the last status at once [s]."""


def pose_dict(p: Pose) -> dict[str, float]:
    """``{x [m], y [m], theta_deg [deg]}`` of a pose ``(x, y, theta [rad])``."""
    return {"x": p[0], "y": p[1], "theta_deg": math.degrees(p[2])}


@dataclass(frozen=True)
class Facts:
    """What the loop knows at the end of a tick, as the status shows it.

    Attributes:
        stage, reason: the tick's stage and reason.
        goal: the goal's waypoints ``[(x [m], y [m], theta [rad]), ...]`` or None.
        waypoint_index: the waypoint being tracked.
        line: the tick's telemetry line (or ``{}`` before the first tick).
        obstacle_stats: the tick's obstacle point counts, or None.
        prediction: the prediction's view, or None.
        counters: a copy of the daemon's counters.
        last_rejected: a copy of the last rejected goal or job, or None.
        job: the job's status (:meth:`JobTracker.status
            <fleetd.runtime.jobs.JobTracker.status>`), or None without a job.
    """

    stage: str
    reason: str
    goal: list[Pose] | None
    waypoint_index: int
    line: dict[str, Any]
    obstacle_stats: dict[str, int] | None
    prediction: dict[str, Any] | None
    counters: dict[str, int]
    last_rejected: dict[str, Any] | None
    job: dict[str, Any] | None = None


class StatusBuilder:
    """Builds the status from the daemon's parts, publishes it, answers the queryable.

    Args:
        config: the fleet config.
        key: the status key (queries are answered on it).
        parts: the daemon's parts it reads (``inputs``, ``others``, ``planning``, ``latch``,
            ``timer``, ``sinks``) as attributes of one object.
        step_us: the last ticks' ``Controller.step`` times [us].
        clock: monotonic clock [s].
        wall: wall clock [s] (the status's ``t``).
    """

    def __init__(
        self,
        config: Any,
        key: str,
        parts: Any,
        step_us: Window,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.key = key
        self.parts = parts
        self.step_us = step_us
        self.clock = clock
        self.wall = wall
        self.seq = 0
        self.payload = b"{}"
        """The last status built, encoded (what a query gets while the loop is not ticking)."""
        self._lock = threading.Lock()
        self._parked: deque[Any] = deque()
        self._last_tick: float | None = None
        self.answered = 0
        """Queries answered, in all."""

    # ------------------------------------------------------------------ building
    def build(self, facts: Facts) -> dict[str, Any]:
        """Build the ``status`` payload from ``facts`` and the parts (the loop thread only)."""
        p = self.parts
        v = facts.line
        goal: dict[str, Any] | None = None
        if facts.goal is not None:
            goal = dict(pose_dict(facts.goal[-1]))
            if len(facts.goal) > 1:
                goal["waypoints"] = [pose_dict(q) for q in facts.goal]
        heading = v.get("heading")
        herr = v.get("heading_error")
        loop = p.timer.stats()
        loop["step_us_p50"], loop["step_us_p99"] = self.step_us.percentiles((50, 99))
        loop["blas_threads"] = 1
        self.seq += 1
        sinks = p.sinks
        record = None if not sinks else ("ok" if sinks.healthy else "degraded")
        status = (
            {
                "t": self.wall(),
                "seq": self.seq,
                "fleet": self.config.fleet,
                "stage": facts.stage,
                "reason": facts.reason,
                "goal": goal,
                "waypoint_index": facts.waypoint_index if facts.goal is not None else None,
                "target": v.get("goal"),
                "distance_to_goal": v.get("distance_to_goal"),
                "formation_error_max": v.get("formation_error_max"),
                "centroid": v.get("centroid"),
                "heading_deg": None if heading is None else math.degrees(heading),
                "heading_error_deg": None if herr is None else math.degrees(herr),
                "estop": p.latch.estopped,
                "restart_hold": p.latch.restart_hold,
                "record": record,
                "record_error": sinks.last_error,
                "obstacle_points": facts.obstacle_stats,
                "site": p.others.status(),
                "robots": p.inputs.robots_status(),
                "dropped_unknown_robot": p.inputs.unknown_status(),
                "last_rejected": facts.last_rejected,
                "job": facts.job,
                "counters": facts.counters,
                "solved": v.get("solved"),
                "solver_status": v.get("status"),
                "stalled_s": v.get("stalled_s"),
                "plan": p.planning.view(),
                "loop": loop,
                "prediction": facts.prediction or None,
            }
        )
        # encoded once (orjson: numpy values as lists, NaN as null), and read back as the plain
        # values jsonable() would give, for the sinks and the caller
        self.payload = encode_json(status)
        return dict(read_json(self.payload))

    # ------------------------------------------------------------------ queries
    def ask(self, query: Any) -> None:
        """The queryable's callback: park ``query`` for the end of the tick, or answer now."""
        with self._lock:
            ticking = self._last_tick is not None and self.clock() - self._last_tick < LOOP_STALE_S
            if ticking and len(self._parked) < MAX_PARKED:
                self._parked.append(query)
                return
            payload = self.payload
        self._reply(query, payload)

    def serve(self, facts: Callable[[], Facts], built: dict[str, Any] | None = None) -> None:
        """End of a tick (the loop thread): answer the parked queries with this tick's status.

        Args:
            facts: the tick's facts (called only when a query is parked and ``built`` is None).
            built: the status already built this tick, if any.
        """
        with self._lock:
            self._last_tick = self.clock()
            parked = list(self._parked)
            self._parked.clear()
        if not parked:
            return
        payload = self.payload
        if built is None:
            try:
                self.build(facts())
                payload = self.payload
            except Exception:
                log.exception("cannot build the status for a query; answering the last one")
        for q in parked:
            self._reply(q, payload)

    def stopped(self) -> None:
        """The loop stopped: queries are answered at once from now on (the last status)."""
        with self._lock:
            self._last_tick = None
            parked = list(self._parked)
            self._parked.clear()
            payload = self.payload
        for q in parked:
            self._reply(q, payload)

    def _reply(self, query: Any, payload: bytes) -> None:
        try:
            query.reply(self.key, payload)
        except Exception as exc:  # the asker went away: nothing to do
            log.debug("status reply failed: %s", exc)
        finally:
            try:
                query.drop()  # the reply is final: the asker's get ends now
            except Exception:
                pass
        self.answered += 1


__all__ = ["LOOP_STALE_S", "MAX_PARKED", "Facts", "StatusBuilder", "pose_dict"]
