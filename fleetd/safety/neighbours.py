"""Other teams' robots: a crashed neighbour is still there, and it may have moved.

Each robot of another team is kept at its latest pose, with the time of that pose: the
sender's stamp ``t`` bounded by the receipt time (a stamp from the future cannot make a pose
younger than its arrival; with unsynchronized clocks the receipt time alone). A newer pose
replaces it; an older one (reordered, or a sender whose clock stepped back) is ignored. Poses
that stop do not make the robot disappear: it stays an obstacle at its last pose, its footprint
grown by how far it could have moved since, ``top speed x age``, capped at ``max_growth``,
until a newer pose says otherwise or ``forget_s`` has passed (None: never). A pose older than
``stale_s`` is reported ``stale``.

The footprint is the robot's centre and a ring of points at the grown radius, as many as keep
about the spacing of the configured ring (``footprint_points`` on ``footprint_radius``: 0.47 m
by default), so that a grown footprint has no wider gaps than a fresh one.

Pure: the caller passes the times [s, one clock: the wall clock of the stamps]; thread-safe
(callbacks store, ticks read).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

MAX_OTHER_ROBOTS = 256
"""Most robots of other teams tracked (a flood of made-up ids cannot grow the table further)."""


@dataclass(frozen=True)
class Neighbour:
    """The latest pose of one robot of another team.

    Attributes:
        x, y: centre [m].
        theta: heading [rad].
        t: time of the pose [s]: its stamp, bounded by its receipt time.
    """

    x: float
    y: float
    theta: float
    t: float


class Neighbours:
    """The other teams' robots, kept with their age.

    Args:
        footprint_radius: ``site.footprint_radius`` [m].
        footprint_points: ``site.footprint_points``: points on that ring [-].
        top_speed: team name -> its top speed [m/s] (how fast its robots could move away).
        max_growth: cap of the footprint's growth [m].
        stale_s: a pose older than this is reported stale [s].
        forget_s: a robot whose pose is older than this is forgotten [s]; None = never.
    """

    def __init__(
        self,
        footprint_radius: float,
        footprint_points: int,
        top_speed: Callable[[str], float],
        max_growth: float,
        stale_s: float,
        forget_s: float | None = None,
    ) -> None:
        self.radius = float(footprint_radius)
        self.min_points = int(footprint_points)
        self.spacing = 2.0 * math.pi * self.radius / self.min_points  # [m] between ring points
        self.top_speed = top_speed
        self.max_growth = float(max_growth)
        self.stale_s = float(stale_s)
        self.forget_s = None if forget_s is None else float(forget_s)
        self._lock = threading.Lock()
        self._robots: dict[tuple[str, str], Neighbour] = {}
        self._rings: dict[int, NDArray[np.float64]] = {}
        self.refused = 0
        """Poses not kept because the table was full."""
        self.older = 0
        """Poses ignored because they were older than the one kept."""
        self.forgotten = 0
        """Robots forgotten after ``forget_s``."""

    def offer(
        self, team: str, rid: str, x: float, y: float, theta: float, stamp: float | None,
        received: float,
    ) -> bool:
        """Keep a pose of robot ``rid`` of ``team``; False when not kept.

        Args:
            team: the robot's team (fleet name).
            rid: the robot's id.
            x: centre x [m].
            y: centre y [m].
            theta: heading [rad].
            stamp: the sender's stamp ``t`` [s], or None (clocks not synchronized).
            received: receipt time [s].
        """
        t = float(received) if stamp is None else min(float(stamp), float(received))
        key = (team, rid)
        with self._lock:
            old = self._robots.get(key)
            if old is None and len(self._robots) >= MAX_OTHER_ROBOTS:
                self.refused += 1
                return False
            if old is not None and t < old.t:
                self.older += 1
                return False
            self._robots[key] = Neighbour(float(x), float(y), float(theta), t)
        return True

    def _forget(self, now: float) -> None:
        if self.forget_s is None:
            return
        gone = [k for k, v in self._robots.items() if now - v.t > self.forget_s]
        for k in gone:
            del self._robots[k]
        self.forgotten += len(gone)

    def grown(self, team: str, age: float) -> float:
        """The footprint radius of a robot of ``team`` whose pose is ``age`` old [m]."""
        growth = min(max(0.0, self.top_speed(team) * max(0.0, age)), self.max_growth)
        return self.radius + growth

    def _ring(self, radius: float) -> NDArray[np.float64]:
        """Centre and ring points of a footprint of ``radius`` [m], around the origin."""
        n = max(self.min_points, round(2.0 * math.pi * radius / self.spacing))
        unit = self._rings.get(n)
        if unit is None:
            a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
            unit = np.vstack([[0.0, 0.0], np.c_[np.cos(a), np.sin(a)]])
            self._rings[n] = unit
        return np.asarray(unit * radius, dtype=float)  # the centre stays at the origin

    def points(self, now: float) -> NDArray[np.float64]:
        """Obstacle points ``(k, 2)`` [m] of every robot kept, grown by its age at ``now`` [s]."""
        with self._lock:
            self._forget(now)
            items = list(self._robots.items())
        if not items:
            return np.zeros((0, 2))
        out = [
            self._ring(self.grown(team, now - v.t)) + np.array([v.x, v.y])
            for (team, _), v in items
        ]
        return np.vstack(out)

    def seen(self) -> dict[str, int]:
        """Team name -> how many of its robots are kept."""
        with self._lock:
            out: dict[str, int] = {}
            for team, _ in self._robots:
                out[team] = out.get(team, 0) + 1
            return out

    def status(self, now: float) -> dict[str, dict[str, dict[str, Any]]]:
        """Team -> robot id -> ``age_ms`` [ms], ``stale``, ``radius_m`` [m], ``pose``.

        ``pose`` is ``[x [m], y [m], theta_deg [deg]]``; ``radius_m`` the grown footprint.
        """
        with self._lock:
            self._forget(now)
            items = sorted(self._robots.items())
        out: dict[str, dict[str, dict[str, Any]]] = {}
        for (team, rid), v in items:
            age = max(0.0, now - v.t)
            out.setdefault(team, {})[rid] = {
                "age_ms": round(age * 1e3, 1),
                "stale": age > self.stale_s,
                "radius_m": round(self.grown(team, age), 3),
                "pose": [v.x, v.y, math.degrees(v.theta)],
            }
        return out


__all__ = ["MAX_OTHER_ROBOTS", "Neighbour", "Neighbours"]
