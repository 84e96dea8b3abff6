"""Robots to slots: the formation's offset points at the pickup, and which robot takes which.

Pure (numpy, scipy; no I/O). A job's slots are the formation's offset points placed at the
pickup pose (:func:`slots`): the shape's centroid at the pickup's ``x, y`` and its frame turned
by the pickup heading, so that a fleet standing on its slots has the pickup as its centroid and
team heading (the heading convention of ``docs/control.md``). Every robot faces the pickup
heading in its slot.

The robots are assigned to the slots to minimise their total travel (:func:`assign`): the
optimal assignment (``scipy.optimize.linear_sum_assignment``, the Hungarian method's modern
form, exact) over a cost matrix of travel lengths from each robot's offset point to each slot:
the individual route planner's path lengths around the obstacles (:func:`path_lengths`) or, with
``planner: none``, straight lines (:func:`straight_lengths`). The carry's formation order then
follows the assignment: robot ``i`` holds shape point ``slot_of[i]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fleetd.control.tasks.base import Array
from fleetd.errors import JobError, PlanningError

Pose = tuple[float, float, float]
"""``(x [m], y [m], theta [rad])``."""


def slots(shape: Array, pose: Pose) -> Array:
    """The shape's offset points ``(n, 2)`` [m] at ``pose`` (centroid ``x, y``, frame ``theta``).

    Args:
        shape: ``(n, 2)`` offset points in the formation frame (``formation.shape``) [m].
        pose: ``(x [m], y [m], theta [rad])`` of the centroid and the formation frame.
    """
    s = np.asarray(shape, dtype=float)
    x, y, th = (float(v) for v in pose)
    c, sn = math.cos(th), math.sin(th)
    rel = s - s.mean(axis=0)
    return np.column_stack([x + c * rel[:, 0] - sn * rel[:, 1], y + sn * rel[:, 0] + c * rel[:, 1]])


def straight_lengths(starts: Array, targets: Array) -> Array:
    """``(n, m)`` straight-line distances from each start ``(n, 2)`` to each target ``(m, 2)``.

    Units: [m].
    """
    a = np.asarray(starts, dtype=float)
    b = np.asarray(targets, dtype=float)
    d = a[:, None, :] - b[None, :, :]
    return np.asarray(np.hypot(d[..., 0], d[..., 1]))


PathFn = Callable[[Sequence[float], Sequence[float]], Array]
"""``path(start, goal) -> (k, 2)`` polyline [m], raising :class:`PlanningError` without one."""


def path_lengths(path: PathFn, starts: Array, targets: Array) -> tuple[Array, list[str]]:
    """Lengths ``(n, m)`` [m] of the paths from each start to each target; inf without one.

    Args:
        path: the planner's ``path(start, goal)`` (e.g. :meth:`TeamPlanner.path` of a planner
            built with the individual clearance).
        starts: ``(n, 2)`` [m].
        targets: ``(m, 2)`` [m].

    Returns:
        The lengths and, per start, the planner's reason when it has no path to any target
        (else an empty string).
    """
    a = np.asarray(starts, dtype=float)
    b = np.asarray(targets, dtype=float)
    out = np.full((len(a), len(b)), math.inf)
    reasons = [""] * len(a)
    for i, s in enumerate(a):
        for j, g in enumerate(b):
            try:
                p = path(s.tolist(), g.tolist())
            except PlanningError as exc:
                reasons[i] = reasons[i] or str(exc)
                continue
            out[i, j] = float(np.hypot(*np.diff(p, axis=0).T).sum())
        if np.isfinite(out[i]).any():
            reasons[i] = ""
    return out, reasons


@dataclass(frozen=True)
class Assignment:
    """Which robot takes which slot.

    Attributes:
        slot_of: ``slot_of[i]`` is robot ``i``'s slot (config order of the robots).
        cost: the total of the cost matrix over the assignment [m].
    """

    slot_of: tuple[int, ...]
    cost: float

    @property
    def robot_of(self) -> tuple[int, ...]:
        """``robot_of[j]`` is the robot in slot ``j``."""
        out = [0] * len(self.slot_of)
        for i, j in enumerate(self.slot_of):
            out[j] = i
        return tuple(out)

    def total(self, cost: Array) -> float:
        """The total of another cost matrix ``(n, n)`` over this assignment [m]."""
        c = np.asarray(cost, dtype=float)
        return float(sum(c[i, j] for i, j in enumerate(self.slot_of)))


def assign(cost: Array, names: list[str] | None = None) -> Assignment:
    """The assignment of robots (rows) to slots (columns) of least total cost (exact).

    Args:
        cost: ``(n, n)`` travel lengths [m], ``inf`` where a robot cannot reach a slot.
        names: the robots' ids, for the error messages (default ``robot 0``, ...).

    Raises:
        JobError: a robot reaches no slot, or no assignment gives every robot a reachable slot.
    """
    c = np.asarray(cost, dtype=float)
    n = len(c)
    if c.ndim != 2 or c.shape != (n, n) or n == 0:
        raise JobError(f"the cost matrix must be square and non-empty, got shape {c.shape}")
    if np.any(np.isnan(c)) or np.any(c < 0.0):
        raise JobError("the cost matrix must hold lengths >= 0 [m] or inf")
    label = names if names is not None else [f"robot {i}" for i in range(n)]
    for i in range(n):
        if not np.isfinite(c[i]).any():
            raise JobError(f"{label[i]} has no path to any slot")
    for j in range(n):
        if not np.isfinite(c[:, j]).any():
            raise JobError(f"no robot has a path to slot {j}")
    try:
        from scipy.optimize import linear_sum_assignment  # 1 s to import: when a job comes

        rows, cols = linear_sum_assignment(c)
    except ValueError:
        raise JobError(
            "no assignment gives every robot a slot it has a path to (the reachable slots "
            "are too few for the robots that reach them)"
        ) from None
    slot_of: list[int] = [0] * n
    for i, j in zip(rows.tolist(), cols.tolist(), strict=True):
        slot_of[i] = j
    total = float(c[rows, cols].sum())
    return Assignment(tuple(slot_of), total)


__all__ = [
    "Assignment",
    "assign",
    "path_lengths",
    "slots",
    "straight_lengths",
]
