"""The pose-jump latch: a pose that jumped is never accepted without an operator's decision.

A robot's pose is checked against the **last accepted** one, always: not only while the robot is
healthy, and never reset because earlier samples were refused, because its pose went stale, its
driver restarted or it was unhealthy for any other reason. A sample farther than
``watchdog.max_pose_jump`` from that reference is dropped (``jump``); when such samples go on
(at least :data:`MIN_JUMPS` of them, and for ``persist_s`` without one sample near the
reference) the robot's jump is *latched*: the fleet holds with a reason that names the robot
and the jump, until a ``resume``. The resume is the operator's decision that the new pose is
the truth: the robot's next valid sample becomes its new reference.

So a driver that comes back (restarted, reconnected) within the bound of where its robot was is
accepted at once; one whose odometry restarted at zero, or whose robot was carried elsewhere
while it was down, holds the fleet until someone looks. A single outlier (a localizer's
glitch) is dropped and forgotten at the next good sample.

Pure: positions and times in, verdicts out; the caller's lock guards it (not thread-safe).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

MIN_JUMPS = 2
"""Jumped samples in a row (besides ``persist_s``) before a jump latches."""


@dataclass(frozen=True)
class JumpTrip:
    """A latched pose jump.

    Attributes:
        reason: what the status says, naming the robot and the jump.
        distance: the jump [m].
        since: clock time of the latch [s].
    """

    reason: str
    distance: float
    since: float


@dataclass
class _Robot:
    ref: tuple[float, float] | None = None
    """The last accepted position [m] (None: nothing accepted yet, or a resume released it)."""
    run: int = 0
    """Samples dropped as jumps since the last accepted one."""
    run_since: float | None = None
    """Clock time of the first of them [s]."""
    seen: tuple[float, float] | None = None
    """Where the latest jumped sample was [m]."""
    trip: JumpTrip | None = None


class PoseJumps:
    """The pose references of a fleet's robots and their latched jumps.

    Args:
        robot_ids: the robots' ids.
        max_jump: ``watchdog.max_pose_jump`` [m].
        persist_s: how long jumped samples must go on, with none near the reference, before the
            jump latches [s] (the daemon uses ``watchdog.pose_timeout_ms``: by then the robot is
            stale anyway).
        resume_key: the resume key, quoted in the reasons.
    """

    def __init__(
        self, robot_ids: Sequence[str], max_jump: float, persist_s: float, resume_key: str
    ) -> None:
        self.max_jump = float(max_jump)
        self.persist_s = float(persist_s)
        self.resume_key = resume_key
        self._robots = {rid: _Robot() for rid in robot_ids}
        self.latches = 0
        """Jumps latched, in all."""

    def judge(self, rid: str, x: float, y: float, now: float) -> bool:
        """Whether a sample at ``(x, y)`` [m] may be accepted; False: drop it as a jump.

        A refused sample joins the robot's run of jumps (which latches once it persists,
        :meth:`update`). The caller calls :meth:`accept` when it keeps the sample.
        """
        r = self._robots[rid]
        if r.ref is None:
            return True
        if math.hypot(x - r.ref[0], y - r.ref[1]) <= self.max_jump:
            return True
        r.run += 1
        if r.run_since is None:
            r.run_since = now
        r.seen = (x, y)
        self.update(now, rid)
        return False

    def accept(self, rid: str, x: float, y: float) -> None:
        """The sample at ``(x, y)`` [m] was accepted: it is the new reference."""
        r = self._robots[rid]
        r.ref = (x, y)
        r.run, r.run_since, r.seen = 0, None, None

    def update(self, now: float, rid: str | None = None) -> None:
        """Latch the jumps that have persisted until ``now`` [s] (one robot, or every robot)."""
        for key in [rid] if rid is not None else list(self._robots):
            r = self._robots[key]
            if (
                r.trip is not None
                or r.run < MIN_JUMPS
                or r.run_since is None
                or now - r.run_since < self.persist_s
                or r.ref is None
                or r.seen is None
            ):
                continue
            (x0, y0), (x1, y1) = r.ref, r.seen
            d = math.hypot(x1 - x0, y1 - y0)
            r.trip = JumpTrip(
                f"robot {key}: pose jumped {d:.2f} m, from ({x0:.2f}, {y0:.2f}) to "
                f"({x1:.2f}, {y1:.2f}) (watchdog.max_pose_jump {self.max_jump:g} m); "
                f"put on {self.resume_key} to accept the new pose",
                d,
                now,
            )
            self.latches += 1

    def problem(self, rid: str) -> str | None:
        """The latched jump's reason for robot ``rid``, or None."""
        trip = self._robots[rid].trip
        return None if trip is None else trip.reason

    def trip(self, rid: str) -> JumpTrip | None:
        """The latched jump of robot ``rid``, or None."""
        return self._robots[rid].trip

    def resume(self) -> list[str]:
        """Release every latched jump; return the robots released.

        Each released robot's next valid sample becomes its new reference (the operator took the
        new pose for the truth). A run of jumps that has not latched yet goes on: a resume
        clears only what was latched before it.
        """
        released = []
        for rid, r in self._robots.items():
            if r.trip is not None:
                r.trip = None
                r.ref = None
                r.run, r.run_since, r.seen = 0, None, None
                released.append(rid)
        return released


__all__ = ["MIN_JUMPS", "JumpTrip", "PoseJumps"]
