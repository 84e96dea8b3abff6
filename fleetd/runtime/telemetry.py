"""The tick's telemetry line: what the daemon publishes on ``telemetry`` and records.

One JSON object a tick (the record line of :mod:`fleetd.runtime.record`, fields in
``docs/runtime.md``): the stage and reason, the poses, commands and wheel speeds, the formation
error, centroid and heading (the step's, or measured from the poses on ticks without a step),
the goal, the obstacle points' counts, the pose ages and the loop's timing. The daemon adds the
plan and the prediction's fields.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from fleetd.kinematics import wrap_angle
from fleetd.runtime.goals import GoalTracker
from fleetd.runtime.inputs import Snapshot
from fleetd.runtime.measure import Measure
from fleetd.runtime.rate import RateTimer, Window

STEP_WINDOW = 1000
"""The status's ``loop.step_us_p50`` / ``p99`` are over this many last steps."""


class TickLine:
    """Builds the telemetry line of a tick.

    Args:
        measure: the figures of poses without a step.
        timer: the loop's timer (``tick_us``, ``period_ms``, ``late``).
        wall: wall clock [s] (the line's ``wall``).
        t_start: the daemon's start on the monotonic clock [s] (the line's ``t`` counts from it).
    """

    def __init__(
        self, measure: Measure, timer: RateTimer, wall: Callable[[], float], t_start: float
    ) -> None:
        self.measure = measure
        self.timer = timer
        self.wall = wall
        self.t_start = t_start
        self.step_us = Window(STEP_WINDOW)
        """The last steps' ``Controller.step`` times [us] (the status's percentiles)."""

    def build(
        self,
        tick: int,
        snap: Snapshot,
        res: Any,
        stage: str,
        reason: str,
        u: np.ndarray,
        wheels: np.ndarray,
        goals: GoalTracker,
        obstacle_stats: dict[str, int] | None,
    ) -> dict[str, Any]:
        """The line of tick ``tick`` (``res``: the step's result, None on a tick without one)."""
        fe: np.ndarray | None
        centroid: np.ndarray | None
        if res is not None:
            fe = np.asarray(res.formation_error, dtype=float)
            centroid = np.asarray(res.centroid, dtype=float)
            heading: float | None = float(res.heading)
            heading_error: float | None = float(res.heading_error)
            target = None if res.goal is None else [float(v) for v in res.goal]
            step_us: float | None = float(res.step_us)
            self.step_us.append(float(res.step_us))
        else:
            m = self.measure(snap.poses)
            fe, centroid, heading = (m[0], m[1], m[2]) if m else (None, None, None)
            heading_error = None
            tgt = goals.tracked
            if tgt is not None and heading is not None:
                target = list(tgt)
                heading_error = float(wrap_angle(heading - tgt[2]))
            else:
                target = None
            step_us = None
        final = goals.final
        dist = None
        if final is not None and centroid is not None:
            dist = float(math.hypot(centroid[0] - final[0], centroid[1] - final[1]))
        fe_max = None if fe is None or len(fe) == 0 else _max_abs(fe.tolist())
        t = self.timer
        return {
            "t": snap.now - self.t_start,
            "wall": self.wall(),
            "tick": tick,
            "seq": tick,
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
            "waypoint_index": goals.index if goals.goal is not None else None,
            "distance_to_goal": dist,
            # points given to the controller (known + sensed, reduced); the counts behind them
            "obstacles": len(snap.obstacles) if obstacle_stats is None else obstacle_stats["kept"],
            "obstacle_points": obstacle_stats,
            "pose_age_ms": snap.pose_age * 1e3,
            "step_us": step_us,
            "tick_us": None if t.last_work is None else t.last_work * 1e6,
            "period_ms": None if t.last_period is None else t.last_period * 1e3,
            "late": t.last_late,
            "solved": None if res is None else bool(res.solved),
            "status": None if res is None else str(res.status),
            "stalled_s": None if res is None else res.stalled_s,
        }


def _max_abs(values: list[float]) -> float:
    """``max |v|`` as numpy's (NaN when any is NaN), over a list of a few numbers."""
    out = 0.0
    for v in values:
        a = abs(v)
        if a != a:  # NaN
            return math.nan
        if a > out:
            out = a
    return out if values else math.nan


__all__ = ["STEP_WINDOW", "TickLine"]
