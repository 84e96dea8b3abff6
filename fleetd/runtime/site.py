"""Other teams on the same site: their robots' latest poses, as obstacle points for this team.

Each daemon sees only its own fleet's keys, so two teams whose paths cross on one floor would
collide. With ``site.avoid_teams`` (default ``all``) the daemon also subscribes to
``fleet/*/robot/*/pose`` (a list: each listed team's ``fleet/<team>/robot/*/pose``) and keeps,
for every robot of another fleet (every fleet, or the listed ones), its latest valid pose;
every tick those robots become obstacle points: their centre and ``site.footprint_points``
points on a circle of ``site.footprint_radius`` around it. Poses older
than ``site.max_age_ms`` are forgotten. Payloads are parsed as strictly as the fleet's own
(:class:`~fleetd.runtime.keys.PoseMsg`); bad ones are counted and dropped.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from fleetd.config import FleetConfig
from fleetd.errors import MessageError
from fleetd.runtime import keys as K

POSE_WILDCARD = "fleet/*/robot/*/pose"
"""Every fleet's poses."""
MAX_OTHER_ROBOTS = 256
"""Most robots of other teams tracked (a flood of made-up ids cannot grow the table further)."""
OTHER_TEAMS_RING = 1024
"""Samples of the other teams' poses held between two ticks per subscription (the newest; a
flood drops the oldest)."""
DRAIN_PER_TICK = 256
"""Most samples taken from each subscription per tick (a flood costs a tick a bounded time)."""


class OtherTeams:
    """The latest poses of the other teams' robots (thread-safe; callbacks store, ticks read).

    Args:
        config: this fleet's config (``fleet``, ``site``).
        clock: monotonic clock [s].
    """

    def __init__(self, config: FleetConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.fleet = config.fleet
        site = config.site
        self.watch: set[str] | None = None if site.avoid_teams == "all" else set(site.avoid_teams)
        self.enabled = self.watch is None or bool(self.watch)
        self.radius = site.footprint_radius
        self.max_age = site.max_age_ms / 1e3
        a = np.linspace(0.0, 2.0 * math.pi, site.footprint_points, endpoint=False)
        self._ring = np.vstack([[0.0, 0.0], np.c_[np.cos(a), np.sin(a)] * self.radius])
        self.clock = clock
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], tuple[float, float, float, float]] = {}
        self.dropped = 0
        """Samples of other teams that did not parse (or went over the table's size)."""

    def keys(self) -> list[str]:
        """The keys the daemon subscribes to for the other teams' poses.

        ``fleet/*/robot/*/pose`` for ``all``, else each listed team's
        ``fleet/<team>/robot/*/pose`` (so that a site's access rules can grant a daemon exactly
        the teams it watches, ``tools/secure_zenoh.py``); none when off.
        """
        if not self.enabled:
            return []
        if self.watch is None:
            return [POSE_WILDCARD]
        return [K.Keys(t).robot_wildcard("pose") for t in sorted(self.watch) if t != self.fleet]

    def offer(self, key: str, payload: bytes) -> bool:
        """Store one sample of ``fleet/<team>/robot/<id>/pose``; False when not kept."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != "fleet" or parts[2] != "robot" or parts[4] != "pose":
            return False
        team, rid = parts[1], parts[3]
        if team == self.fleet or (self.watch is not None and team not in self.watch):
            return False
        try:
            msg = K.parse(K.PoseMsg, payload)
        except MessageError:
            with self._lock:
                self.dropped += 1
            return False
        with self._lock:
            if (team, rid) not in self._latest and len(self._latest) >= MAX_OTHER_ROBOTS:
                self.dropped += 1
                return False
            self._latest[(team, rid)] = (msg.x, msg.y, msg.theta, self.clock())
        return True

    def drain(self, receivers: Sequence[Any], limit: int = DRAIN_PER_TICK) -> int:
        """Offer what each subscription's ring channel holds (at most ``limit`` each).

        The daemon calls it at every tick, so a pose counts as received at the tick after it
        arrived (at most one period later [s]). Returns how many samples were kept.
        """
        kept = 0
        for rx in receivers:
            for _ in range(limit):
                sample = rx.try_recv()
                if sample is None:
                    break
                if sample.kind == zenoh.SampleKind.PUT:
                    kept += self.offer(str(sample.key_expr), sample.payload.to_bytes())
        return kept

    def points(self, now: float | None = None) -> NDArray[np.float64]:
        """Obstacle points ``(k, 2)`` [m] of every fresh robot of the other teams."""
        now = self.clock() if now is None else now
        with self._lock:
            for k in [k for k, v in self._latest.items() if now - v[3] > self.max_age]:
                del self._latest[k]
            centres = np.array([(v[0], v[1]) for v in self._latest.values()], dtype=float)
        if len(centres) == 0:
            return np.zeros((0, 2))
        return (centres[:, None, :] + self._ring[None, :, :]).reshape(-1, 2)

    def seen(self) -> dict[str, int]:
        """Fleet name -> how many of its robots are tracked now."""
        with self._lock:
            out: dict[str, int] = {}
            for team, _ in self._latest:
                out[team] = out.get(team, 0) + 1
            return out
