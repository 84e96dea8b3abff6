"""The daemon's state file: the current goal and waypoint index, kept across restarts.

Written atomically (a temporary file in the same folder, fsync, rename) every time the goal or the
waypoint index changes, so a crash never leaves half a file. Format (JSON)::

    {"goal": [[x [m], y [m], theta [rad]], ...] | null, "waypoint_index": 0, "saved": <unix s>}

A daemon started with a state file holding a goal comes up in HOLD ("restarted: waiting for
resume") with that goal restored, from the saved waypoint on, and moves only after a put on
``fleet/<fleet>/resume``. :class:`GoalStore` is the daemon's side: what to restore at start,
and a save each time the goal or the waypoint index changes.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from fleetd.errors import FleetError

log = logging.getLogger("fleetd.daemon")

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class SavedState:
    """What a state file holds.

    Attributes:
        goal: the goal's waypoints ``[(x [m], y [m], theta [rad]), ...]``, or None.
        waypoint_index: index of the waypoint being tracked when saved.

    """

    goal: list[Pose] | None
    waypoint_index: int = 0

    def remaining(self) -> list[Pose] | None:
        """Return the waypoints still to go (from ``waypoint_index`` on), or None."""
        if not self.goal:
            return None
        k = min(max(self.waypoint_index, 0), len(self.goal) - 1)
        return self.goal[k:]


class StateFile:
    """Loads and atomically saves :class:`SavedState` at ``path``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.saves = 0

    def load(self) -> SavedState | None:
        """Load the saved state; None when there is no file.

        Raises:
            FleetError: the file exists but cannot be read or is not a valid state.

        """
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise FleetError(f"state file {self.path}: {exc.strerror}") from None
        try:
            data = json.loads(text)
            goal_raw = data["goal"]
            idx = int(data.get("waypoint_index", 0))
            goal: list[Pose] | None = None
            if goal_raw is not None:
                goal = []
                for p in goal_raw:
                    x, y, th = (float(v) for v in p)
                    if not all(math.isfinite(v) for v in (x, y, th)):
                        raise ValueError("non-finite goal value")
                    goal.append((x, y, th))
                if not goal:
                    goal = None
        except (ValueError, TypeError, KeyError) as exc:
            raise FleetError(f"state file {self.path} is not a valid state: {exc}") from None
        return SavedState(goal=goal, waypoint_index=idx)

    def save(self, state: SavedState) -> None:
        """Write ``state`` atomically.

        Raises:
            FleetError: the file cannot be written.

        """
        data = {
            "goal": None if state.goal is None else [list(p) for p in state.goal],
            "waypoint_index": int(state.waypoint_index),
            "saved": time.time(),
        }
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=self.path.name + ".", dir=self.path.parent)
        except OSError as exc:  # the folder cannot be made (a file is in the way, no right)
            raise FleetError(
                f"cannot write state file {self.path}: {exc.strerror or exc}"
            ) from None
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(data, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise FleetError(f"cannot write state file {self.path}: {exc.strerror}") from None
        self.saves += 1


@dataclass(frozen=True)
class Restored:
    """What a daemon found in its state file at start.

    Attributes:
        goal: the saved goal's waypoints ``[(x [m], y [m], theta [rad]), ...]``, or None when the
            file was not used.
        index: the waypoint to track from (clamped to the goal).
        error: why the file was not used (unreadable, invalid, or its goal refused), or None.
    """

    goal: list[Pose] | None
    index: int = 0
    error: str | None = None


class GoalStore:
    """The daemon's goal across restarts: restored at start, saved whenever it changes.

    Args:
        path: the state file (None: no state file; then nothing is restored or saved).
    """

    def __init__(self, path: str | Path | None) -> None:
        self.file = StateFile(path) if path else None
        self._saved: tuple[tuple[Pose, ...] | None, int] | None = None

    def restore(self, check: Callable[[list[Pose]], None]) -> Restored | None:
        """Load the saved goal; None when there is none to restore.

        Args:
            check: raises :class:`~fleetd.errors.FleetError` when a goal is not allowed (the
                daemon's goal gate: the workspace, the obstacles and the map may have changed).

        Returns:
            The goal from its saved waypoint on, or the error that made the file unusable.
        """
        if self.file is None:
            return None
        try:
            saved = self.file.load()
            if saved is not None and saved.goal:
                check(saved.goal)
        except FleetError as exc:
            return Restored(None, 0, str(exc))
        if saved is None or saved.goal is None or saved.remaining() is None:
            return None
        goal = list(saved.goal)
        index = min(max(saved.waypoint_index, 0), len(goal) - 1)
        self._saved = (tuple(goal), index)
        return Restored(goal, index)

    def save(self, goal: list[Pose] | None, index: int) -> None:
        """Write the goal and its waypoint index when they changed since the last save.

        A failure is logged, never raised (the loop goes on; the next change tries again).
        """
        if self.file is None:
            return
        key = (None if goal is None else tuple(goal), index)
        if key == self._saved:
            return
        try:
            self.file.save(SavedState(goal=goal, waypoint_index=index))
            self._saved = key
        except FleetError as exc:
            log.error("%s", exc)
