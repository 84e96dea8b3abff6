"""Other teams on the same site: their robots' poses, as obstacle points for this team.

Each daemon sees only its own fleet's keys, so two teams whose paths cross on one floor would
collide. With ``site.avoid_teams`` (default ``all``) the daemon also subscribes to
``fleet/*/robot/*/pose`` (a list: each listed team's ``fleet/<team>/robot/*/pose``) and keeps,
for every robot of another fleet (every fleet, or the listed ones), its latest valid pose
(:class:`~fleetd.safety.neighbours.Neighbours`, pure); every tick those robots become obstacle
points: their centre and a ring around it of ``site.footprint_radius``, grown by how far the
robot could have moved since its pose (``site.top_speed`` x age, capped at
``site.max_growth``). A robot whose poses stop (its driver crashed, its link died) stays there
until a newer pose says otherwise or ``site.forget_s`` passes (default: never). The time of a
pose is its stamp ``t`` bounded by the time it was taken from the subscription (with
``timing.clocks_synced: false``, that time alone). Payloads are parsed as strictly as the
fleet's own (:class:`~fleetd.runtime.keys.PoseMsg`); bad ones are counted and dropped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from fleetd.config import FleetConfig
from fleetd.errors import MessageError
from fleetd.runtime import keys as K
from fleetd.safety.neighbours import MAX_OTHER_ROBOTS, Neighbours

POSE_WILDCARD = "fleet/*/robot/*/pose"
"""Every fleet's poses."""
OTHER_TEAMS_RING = 1024
"""Samples of the other teams' poses held between two ticks per subscription (the newest; a
flood drops the oldest)."""
DRAIN_PER_TICK = 256
"""Most samples taken from each subscription per tick (a flood costs a tick a bounded time)."""


def own_top_speed(config: FleetConfig) -> float:
    """This team's top speed [m/s]: the largest wheel speed times the wheel radius, of any robot."""
    best = 0.0
    for i in range(len(config.robots)):
        p = config.robot_params(i)
        best = max(best, p.wheel_radius * max(abs(p.wheel_speed_max), abs(p.wheel_speed_min)))
    return best


class OtherTeams:
    """The other teams' robots (thread-safe; the tick drains and reads).

    Args:
        config: this fleet's config (``fleet``, ``site``, ``timing.clocks_synced``).
        wall: wall clock [s], the clock of the poses' stamps.
    """

    def __init__(self, config: FleetConfig, wall: Callable[[], float] = time.time) -> None:
        self.fleet = config.fleet
        site = config.site
        self.watch: set[str] | None = None if site.avoid_teams == "all" else set(site.avoid_teams)
        self.enabled = self.watch is None or bool(self.watch)
        self.radius = site.footprint_radius
        self.synced = config.timing.clocks_synced
        default = site.top_speed if site.top_speed is not None else own_top_speed(config)
        speeds = dict(site.top_speeds)
        self.robots = Neighbours(
            site.footprint_radius,
            site.footprint_points,
            lambda team: speeds.get(team, default),
            site.max_growth,
            site.max_age_ms / 1e3,
            site.forget_s,
        )
        self.wall = wall
        self.invalid = 0
        """Samples of other teams that did not parse."""

    @property
    def dropped(self) -> int:
        """Samples not kept: invalid ones, and those over the table's size."""
        return self.invalid + self.robots.refused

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

    def offer(self, key: str, payload: bytes, received: float | None = None) -> bool:
        """Store one sample of ``fleet/<team>/robot/<id>/pose``; False when not kept.

        Args:
            key: the sample's key.
            payload: its payload.
            received: when it was received [s, wall clock] (default: now).
        """
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != "fleet" or parts[2] != "robot" or parts[4] != "pose":
            return False
        team, rid = parts[1], parts[3]
        if team == self.fleet or (self.watch is not None and team not in self.watch):
            return False
        try:  # the model's verdict, its common case checked on the decoded JSON (parse_pose)
            msg = K.parse_pose(payload)
        except MessageError:
            self.invalid += 1
            return False
        rx = self.wall() if received is None else received
        stamp = float(msg.t) if self.synced else None
        return self.robots.offer(team, rid, msg.x, msg.y, msg.theta, stamp, rx)

    def drain(self, receivers: Sequence[Any], limit: int = DRAIN_PER_TICK) -> int:
        """Offer what each subscription's ring channel holds (at most ``limit`` each).

        The daemon calls it at every tick; a pose's receipt time is then the tick's, at most one
        period after it arrived, which only bounds its stamp. Returns how many samples were kept.
        """
        kept = 0
        rx = self.wall()
        own = f"fleet/{self.fleet}/"  # this team's own poses (fleet/*/robot/*/pose has them)
        for receiver in receivers:
            for _ in range(limit):
                sample = receiver.try_recv()
                if sample is None:
                    break
                if sample.kind == zenoh.SampleKind.PUT:
                    key = str(sample.key_expr)
                    if not key.startswith(own):  # never offered: skip the payload's copy
                        kept += self.offer(key, sample.payload.to_bytes(), rx)
        return kept

    def points(self, now: float | None = None) -> NDArray[np.float64]:
        """Obstacle points ``(k, 2)`` [m] of the other teams' robots at wall time ``now`` [s]."""
        return self.robots.points(self.wall() if now is None else now)

    def seen(self) -> dict[str, int]:
        """Fleet name -> how many of its robots are kept."""
        return self.robots.seen()

    def status(self, now: float | None = None) -> dict[str, Any]:
        """The status's ``site`` field at wall time ``now`` [s].

        ``teams`` (robots kept per team), ``robots`` (per team and id: ``age_ms`` [ms],
        ``stale``, ``radius_m`` [m], the grown footprint, ``pose`` [m, m, deg]), ``dropped``,
        ``forgotten``.
        """
        now = self.wall() if now is None else now
        return {
            "teams": self.seen(),
            "robots": self.robots.status(now),
            "dropped": self.dropped,
            "forgotten": self.robots.forgotten,
        }


__all__ = ["DRAIN_PER_TICK", "MAX_OTHER_ROBOTS", "OTHER_TEAMS_RING", "POSE_WILDCARD",
           "OtherTeams", "own_top_speed"]
