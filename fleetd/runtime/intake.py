"""What comes into the daemon: its Zenoh subscriptions, and the snapshot of each tick.

:class:`Intake` declares the daemon's subscribers, its liveliness subscriber and token and the
status queryable, and takes the tick's :class:`~fleetd.runtime.inputs.Snapshot`:

* the drivers' poses (``robot/*/pose``) are stamped and held by their subscriber's callback
  (:meth:`FleetInputs.receive <fleetd.runtime.inputs.FleetInputs.receive>`: their receipt time
  is the pose's observation time without synchronized clocks), which wakes the loop once every
  live robot's pose of the period is in (:meth:`FleetInputs.wait_fresh
  <fleetd.runtime.inputs.FleetInputs.wait_fresh>`); the loop validates them
  (:meth:`FleetInputs.on_sample <fleetd.runtime.inputs.FleetInputs.on_sample>`) in its own
  burst of work rather than the callback thread in one burst per pose (issue 24);
* the drivers' other samples (``wheels``, ``obstacles``, ``state``) wait in ring channels
  (:data:`SAMPLE_RING` each, the newest kept) that the loop drains (:meth:`Intake.drain`) into
  the same :meth:`FleetInputs.on_sample` when it takes its snapshot: no thread is woken per
  sample, and the interpreter lock is not handed back and forth while the loop works (issue
  24); their receipt time is when they are drained,
  at most a tick after they arrived (their ages allow for it: ``sensing.max_age_ms``, the
  deadman's timeout); the ``wheels`` are drained once the tick's commands left
  (:meth:`Intake.late`: they go to the tick's telemetry, and their bad samples in a row to the
  next snapshot's health), so that their validation is not on the way from pose to command;
* the other teams' poses (``site.avoid_teams``) wait in ring channels that the tick drains
  (:meth:`OtherTeams.drain <fleetd.runtime.site.OtherTeams.drain>`);
* the drivers' liveliness tokens (``alive/<id>``) go to :meth:`FleetInputs.on_alive`;
* the operator's keys (``goal``, ``job``, ``confirm``, ``estop``, ``resume``) and the status
  queries go to the handlers the daemon gives (:class:`Handlers`).

A callback never raises into Zenoh: an exception is logged and counted
(``counters.callback_errors``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import zenoh

from fleetd.config import RESERVED_ID
from fleetd.runtime import keys as K
from fleetd.runtime.inputs import LEAVES, FleetInputs, Snapshot
from fleetd.runtime.site import OTHER_TEAMS_RING, OtherTeams

log = logging.getLogger("fleetd.daemon")

CALLBACK_LEAVES = ("pose",)
"""Driver keys whose samples are taken by a subscriber callback, as they arrive."""
DRAINED_LEAVES = tuple(leaf for leaf in LEAVES if leaf not in CALLBACK_LEAVES)
"""Driver keys whose samples wait in a ring channel for the loop: ``wheels``, ``obstacles``,
``state``."""
LATE_LEAVES = ("wheels",)
"""Drained keys the tick takes after its commands left (:meth:`Intake.late`): the measured
wheel speeds decide nothing of the tick's command (they go to its telemetry line, and their
bad samples in a row to the next snapshot's health)."""
MAX_KEYS = 4096
"""Keys whose robot id is kept between drains (the fleet's own: a few per robot)."""
_PUT = zenoh.SampleKind.PUT
SAMPLE_RING = 1024
"""Samples held per drained key (every robot's) between two drains: 20 ticks' worth for 50
robots; a flood of more drops the oldest before they are parsed."""


@dataclass(frozen=True)
class Handlers:
    """The daemon's handlers of the operator's keys and of the status queries (any thread).

    Attributes:
        goal: a put on ``goal`` (the payload).
        confirm: a put on ``confirm``.
        estop: a put on ``estop``.
        resume: a put on ``resume``.
        query: a ``get`` on ``status`` (the query).
        job: a put on ``job`` (the payload), or None (not subscribed).
    """

    goal: Callable[[bytes], None]
    confirm: Callable[[], None]
    estop: Callable[[], None]
    resume: Callable[[], None]
    query: Callable[[Any], None]
    job: Callable[[bytes], None] | None = None


class Intake:
    """The daemon's subscriptions and the tick's snapshot.

    Args:
        keys: the fleet's keys.
        inputs: the drivers' latest samples.
        others: the other teams' robots.
        counters: the daemon's counters (``callback_errors``).
    """

    def __init__(
        self,
        keys: K.Keys,
        inputs: FleetInputs,
        others: OtherTeams,
        counters: dict[str, int],
    ) -> None:
        self.keys = keys
        self.inputs = inputs
        self.others = others
        self.counters = counters
        self._subs: list[Any] = []
        self._rings: list[tuple[str, Any]] = []
        self._rids: dict[str, str] = {}  # key -> robot id, as robot_id_of says
        self._other_subs: list[Any] = []
        self._entities: list[Any] = []

    def declare(self, session: zenoh.Session, on: Handlers) -> None:
        """Declare every subscription, the queryable and the daemon's token ``alive/fleetd``.

        Raises:
            Exception: whatever zenoh raises (the daemon turns it into a FleetError).
        """
        s, k = session, self.keys
        self._subs = [
            s.declare_subscriber(k.robot_wildcard(leaf), self._guard(self._sample_cb(leaf)))
            for leaf in CALLBACK_LEAVES
        ]
        self._rings = [
            (leaf, s.declare_subscriber(k.robot_wildcard(leaf),
                                        zenoh.handlers.RingChannel(SAMPLE_RING)))
            for leaf in DRAINED_LEAVES
        ]
        self._subs += [sub for _leaf, sub in self._rings]
        self._subs += [
            s.declare_subscriber(k.goal, self._guard(_put(lambda smp: on.goal(
                smp.payload.to_bytes())))),
            s.declare_subscriber(k.confirm, self._guard(_put(lambda _smp: on.confirm()))),
            s.declare_subscriber(k.estop, self._guard(_put(lambda _smp: on.estop()))),
            s.declare_subscriber(k.resume, self._guard(_put(lambda _smp: on.resume()))),
        ]
        job = on.job
        if job is not None:  # issue 23: transport jobs
            self._subs.append(s.declare_subscriber(k.job, self._guard(_put(lambda smp: job(
                smp.payload.to_bytes())))))
        # site.avoid_teams: the other teams' poses wait in a ring channel for the next tick
        # (no callback thread woken per sample: half of a site daemon's samples)
        self._other_subs = [
            s.declare_subscriber(key, zenoh.handlers.RingChannel(OTHER_TEAMS_RING))
            for key in self.others.keys()
        ]
        self._subs += self._other_subs
        alive = s.liveliness().declare_subscriber(
            k.alive_wildcard, self._guard(self._on_alive), history=True
        )
        queryable = s.declare_queryable(k.status, self._guard(on.query))
        token = s.liveliness().declare_token(k.alive(RESERVED_ID))
        self._entities = [alive, queryable, token]

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def wrapped(arg: Any) -> None:
            try:
                fn(arg)
            except Exception:  # a callback must never raise into zenoh
                self.counters["callback_errors"] += 1
                log.exception("error in a zenoh callback")

        return wrapped

    def _sample_cb(self, leaf: str) -> Callable[[zenoh.Sample], None]:
        rids = self._rids

        def cb(sample: zenoh.Sample) -> None:
            if sample.kind != _PUT:
                return
            rid = self._robot_id(str(sample.key_expr), rids)
            if rid is not None:
                self.inputs.receive(leaf, rid, sample.payload.to_bytes())

        return cb

    def _robot_id(self, key: str, rids: dict[str, str]) -> str | None:
        """The robot id of a driver key, remembered for the fleet's own keys (any thread)."""
        rid = rids.get(key)
        if rid is None:
            rid = self.keys.robot_id_of(key)
            if rid is not None and len(rids) < MAX_KEYS:  # a stranger's keys bounded
                rids[key] = rid
        return rid

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        if rid is None or rid == RESERVED_ID:
            return
        self.inputs.on_alive(rid, sample.kind == zenoh.SampleKind.PUT)

    def drain(self, late: bool = False) -> int:
        """Hand every sample waiting in the ring channels to the inputs; returns how many.

        Each is stamped with the time it is taken (its receipt time for the inputs: at most a
        tick late, which the ages of ``wheels``, ``obstacles`` and ``state`` allow for). The
        poses the callback held (:meth:`FleetInputs.receive
        <fleetd.runtime.inputs.FleetInputs.receive>`) are validated first, with their own
        receipt times.

        Args:
            late: only the :data:`LATE_LEAVES` (:meth:`late`), and not the held poses; else
                every other ring (the snapshot's).
        """
        taken = 0 if late else self.inputs.take_received()
        rids = self._rids
        for leaf, sub in self._rings:
            if (leaf in LATE_LEAVES) != late:
                continue
            for _ in range(SAMPLE_RING):
                try:
                    sample = sub.try_recv()
                    if sample is None:
                        break
                    if sample.kind != _PUT:
                        continue
                    rid = self._robot_id(str(sample.key_expr), rids)
                    if rid is None:
                        continue
                    self.inputs.on_sample(leaf, rid, sample.payload.to_bytes())
                    taken += 1
                except Exception:  # like a callback: never into the loop
                    self.counters["callback_errors"] += 1
                    log.exception("error taking a %s sample", leaf)
        return taken

    def snapshot(self, clock: Callable[[], float]) -> Snapshot:
        """The tick's inputs: the samples waiting drained, then the snapshot at ``clock()``.

        The other teams' poses are drained first (:meth:`OtherTeams.drain
        <fleetd.runtime.site.OtherTeams.drain>`), then the drivers' (:meth:`drain`), but for
        the :data:`LATE_LEAVES`, which :meth:`late` takes once the commands left.
        """
        if self._other_subs:
            try:
                self.others.drain(self._other_subs)
            except Exception:  # like a callback: never into the loop
                self.counters["callback_errors"] += 1
                log.exception("error taking the other teams' poses")
        self.drain()
        return self.inputs.snapshot(clock())

    def late(self, snap: Snapshot) -> Snapshot:
        """The tick's snapshot with the :data:`LATE_LEAVES` drained after its commands left.

        Its ``wheels`` are then the latest measured ones, as a snapshot taken now would give.
        """
        self.drain(late=True)
        return replace(snap, wheels=self.inputs.wheels())

    def undeclare(self) -> None:
        """Undeclare every subscription, the queryable and the token (errors ignored)."""
        for ent in [*self._subs, *self._entities]:
            try:
                ent.undeclare()
            except Exception:
                pass


def _put(fn: Callable[[zenoh.Sample], None]) -> Callable[[zenoh.Sample], None]:
    """Call ``fn`` for puts only (a delete on an operator key means nothing)."""

    def cb(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            fn(sample)

    return cb


__all__ = ["Handlers", "Intake"]
