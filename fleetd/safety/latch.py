"""The one e-stop / resume / fault latch of fleetd, used by every driver and by the daemon.

A latch holds *trips*: an e-stop, a fault, or a restart hold. While any trip is latched the robot
(or the fleet) must not move. A resume clears only the trips that are **older than itself**: each
trip gets a generation number from one counter, and a resume takes its ticket (the counter's value)
*before* it does its slow work (a drive's fault reset, an MCU's resubscription) and clears, when it
finishes, only the trips whose generation is at most its ticket. An e-stop that lands while a
resume is still clearing a fault therefore stays latched, and the robot does not move on the next
command. That was the bug this module was written for: a resume that set ``estopped = False`` after
its slow ``clear_fault()`` erased an e-stop received meanwhile.

Pure and thread-safe: no I/O, the clock is injected; tests drive it without Zenoh.

Example::

    latch = SafetyLatch()
    latch.trip(ESTOP, "put on fleet/demo/estop")
    ticket = latch.begin_resume()           # resume arrives; its slow part starts
    latch.trip(ESTOP, "a second e-stop")    # lands during the slow part
    latch.finish_resume(ticket, faults_cleared=True)
    assert latch.estopped                   # the second e-stop is still latched
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

ESTOP = "estop"
"""A put on the e-stop key (or the Foxglove / page e-stop): stop at once, until a resume."""
FAULT = "fault"
"""A backend or drive fault: cleared by a resume only when the fault reset succeeded."""
RESTART = "restart"
"""The daemon restarted with a saved goal: hold until an operator's resume."""
KINDS = (ESTOP, FAULT, RESTART)


@dataclass(frozen=True)
class Trip:
    """One latched reason not to move.

    Attributes:
        kind: :data:`ESTOP`, :data:`FAULT` or :data:`RESTART`.
        reason: what happened, for people.
        generation: the latch's counter when it tripped (a resume clears generations <= its ticket).
        since: clock time of the trip [s].
    """

    kind: str
    reason: str
    generation: int
    since: float


@dataclass(frozen=True)
class ResumeTicket:
    """What :meth:`SafetyLatch.begin_resume` hands out: the generation the resume may clear."""

    generation: int


class SafetyLatch:
    """E-stop, fault and restart trips with a generation counter.

    Args:
        clock: clock of the trips' ``since`` [s] (``time.monotonic``).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._generation = 0
        self._trips: dict[str, Trip] = {}
        self.counts: dict[str, int] = dict.fromkeys(KINDS, 0)
        """How many trips of each kind were taken (repeated trips of a latched kind included)."""
        self.resumes = 0
        """Resumes finished."""

    # ------------------------------------------------------------------ tripping
    def trip(self, kind: str, reason: str) -> bool:
        """Latch a trip of ``kind``; True when that kind was not latched before.

        A fault already latched keeps its first reason (the cause, not the consequences) and its
        generation: the same fault reported again (every tick while it lasts) is not a new trip,
        so a resume whose reset succeeded clears it even when a tick re-reported it during the
        reset (issue 20: one resume clears a fault even when it lands during a tick). A fault
        that was not latched when the resume took its ticket is newer than the resume and stays.
        A new e-stop or restart refreshes the generation, so a resume that started before it
        cannot clear it.

        Raises:
            ValueError: an unknown kind.
        """
        if kind not in KINDS:
            raise ValueError(f"unknown trip kind {kind!r}; known: {list(KINDS)}")
        with self._lock:
            self._generation += 1
            self.counts[kind] += 1
            old = self._trips.get(kind)
            if old is not None and kind == FAULT:
                return False  # the same fault, still there: neither a new cause nor a new trip
            since = old.since if old is not None else self._clock()
            self._trips[kind] = Trip(kind, reason, self._generation, since)
            return old is None

    # ------------------------------------------------------------------ resuming
    def begin_resume(self) -> ResumeTicket:
        """Start a resume: the trips latched so far are the ones it may clear."""
        with self._lock:
            return ResumeTicket(self._generation)

    def finish_resume(
        self, ticket: ResumeTicket, *, faults_cleared: bool = True, kinds: Iterable[str] = KINDS
    ) -> list[Trip]:
        """Clear the trips of ``kinds`` not newer than ``ticket``; return the trips still latched.

        Args:
            ticket: from :meth:`begin_resume`, taken before the resume's slow work.
            faults_cleared: whether the fault reset succeeded; False keeps a latched fault.
            kinds: the kinds this resume may clear (all by default).
        """
        allowed = set(kinds)
        with self._lock:
            for kind, trip in list(self._trips.items()):
                if kind not in allowed or trip.generation > ticket.generation:
                    continue
                if kind == FAULT and not faults_cleared:
                    continue
                del self._trips[kind]
            self.resumes += 1
            return list(self._trips.values())

    def resume(self, *, faults_cleared: bool = True) -> list[Trip]:
        """A resume with nothing slow to do: :meth:`begin_resume` then :meth:`finish_resume`."""
        return self.finish_resume(self.begin_resume(), faults_cleared=faults_cleared)

    # ------------------------------------------------------------------ reading
    @property
    def latched(self) -> bool:
        """Any trip latched: nothing may move."""
        with self._lock:
            return bool(self._trips)

    def get(self, kind: str) -> Trip | None:
        """The latched trip of ``kind``, or None."""
        with self._lock:
            return self._trips.get(kind)

    @property
    def estopped(self) -> bool:
        """An e-stop is latched."""
        return self.get(ESTOP) is not None

    @property
    def fault(self) -> str | None:
        """The latched fault's reason, or None."""
        trip = self.get(FAULT)
        return None if trip is None else trip.reason

    @property
    def restart_hold(self) -> bool:
        """A restart hold is latched."""
        return self.get(RESTART) is not None

    def trips(self) -> list[Trip]:
        """Every latched trip, oldest generation first."""
        with self._lock:
            return sorted(self._trips.values(), key=lambda t: t.generation)


__all__ = ["ESTOP", "FAULT", "KINDS", "RESTART", "ResumeTicket", "SafetyLatch", "Trip"]
