"""A fixed-rate loop timer on absolute deadlines, with late-tick and jitter statistics.

Deadlines are ``t0 + k * period`` on ``time.monotonic()``, so the loop never drifts: a slow tick
shortens the next sleep instead of pushing every later tick back. A tick whose work ends after
the next deadline is *late*; when the loop falls more than a whole period behind, the missed
deadlines are skipped (counted in :attr:`RateTimer.skipped`) instead of run back to back.

With a ``phase``, the deadlines are also aligned to the wall clock: tick ``k`` starts when
``time.time()`` is a multiple of the period plus the phase. Every fleet process on one clock
(one machine, or chrony/PTP across machines) then ticks in step: the drivers publish their
poses at phase 0 and the daemon, ticking just after, computes from poses that are fresh instead
of up to a whole period old. The alignment is re-checked every :data:`REALIGN_TICKS` ticks, so a
slewed or stepped wall clock is followed.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

WINDOW = 1000
"""Ticks kept for the period and work-time statistics."""
REALIGN_TICKS = 50
"""With a phase, the wall-clock alignment is re-checked this often [ticks]."""


def percentiles(values: deque[float] | list[float], qs: tuple[float, ...]) -> list[float | None]:
    """The ``q``-th percentiles of ``values`` for each ``q`` of ``qs`` (None when empty).

    numpy's default (linear) method, computed as numpy does it, on one sorted copy (the loop's
    own windows are :class:`Window` s, sorted by numpy: :meth:`Window.percentiles`).
    """
    if not values:
        return [None] * len(qs)
    return _linear(sorted(values), qs)


def _linear(s: Sequence[float] | np.ndarray, qs: tuple[float, ...]) -> list[float | None]:
    """The percentiles ``qs`` of the sorted, non-empty ``s`` by numpy's linear method."""
    n = len(s)
    out: list[float | None] = []
    for q in qs:
        pos = (n - 1) * (q / 100.0)
        lo = min(max(math.floor(pos), 0), n - 1)
        hi = min(lo + 1, n - 1)
        t = pos - lo
        a, b = float(s[lo]), float(s[hi])
        d = b - a
        out.append(b - d * (1.0 - t) if t >= 0.5 else a + d * t)  # numpy's _lerp
    return out


class Window:
    """The last ``size`` values of a loop figure, for its percentiles (in the figure's unit).

    A ring of floats in one numpy array: appending costs a store, and the percentiles sort the
    window in numpy (the status asks for them five times a second; the loop appends every tick).

    Args:
        size: values kept (the oldest is overwritten).
    """

    def __init__(self, size: int = WINDOW) -> None:
        if size < 1:
            raise ValueError(f"a window holds at least one value, got {size}")
        self._a = np.empty(int(size))
        self._n = 0
        self._i = 0

    def append(self, x: float) -> None:
        """Add ``x``; the oldest value goes once the window is full."""
        self._a[self._i] = x
        self._i = (self._i + 1) % len(self._a)
        if self._n < len(self._a):
            self._n += 1

    def __len__(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        """A copy of the values held, oldest first."""
        if self._n < len(self._a):
            return self._a[: self._n].copy()
        return np.concatenate((self._a[self._i:], self._a[: self._i]))

    def percentiles(
        self, qs: tuple[float, ...], around: float | None = None
    ) -> list[float | None]:
        """The ``q``-th percentiles (numpy's linear method) of the values; None each when empty.

        ``around``: the percentiles of the distances ``|x - around|`` instead (a jitter).
        """
        if not self._n:
            return [None] * len(qs)
        v = self._a[: self._n]
        return _linear(np.sort(v if around is None else np.abs(v - around)), qs)


class RateTimer:
    """Paces a loop at ``rate_hz`` on absolute deadlines.

    Usage::

        timer = RateTimer(50.0)
        while not stop.is_set():
            now = timer.wait(stop)        # sleeps until the next deadline
            ...work...
            timer.done()                  # counts late ticks, measures work time

    Args:
        rate_hz: loop rate [Hz].
        clock: the monotonic clock [s] (tests may pass their own).
        phase: None (deadlines from the first tick), or the offset of the deadlines after the
            wall clock's period boundaries [s], in ``[0, period)``.
        wall: the wall clock [s] used for the alignment.

    """

    def __init__(
        self,
        rate_hz: float,
        clock: Callable[[], float] = time.monotonic,
        *,
        phase: float | None = None,
        wall: Callable[[], float] = time.time,
    ) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        """[s]."""
        if phase is not None and not (math.isfinite(phase) and 0.0 <= phase < self.period):
            raise ValueError(f"phase must be in [0, {self.period}) s, got {phase}")
        self.phase = phase
        self.wall = wall
        self.clock = clock
        self.ticks = 0
        self.late_ticks = 0
        """Ticks whose work ended after the next deadline."""
        self.skipped = 0
        """Deadlines skipped because the loop was more than a period behind."""
        self.last_late = False
        self.last_period: float | None = None
        """Time between the last two tick starts [s]."""
        self.last_work: float | None = None
        """Work time of the last tick [s]."""
        self.periods = Window(WINDOW)
        """The last tick periods [s]."""
        self.works = Window(WINDOW)
        """The last ticks' work times [s]."""
        self._t0: float | None = None
        self._k = 0
        self._start: float | None = None

    @property
    def deadline(self) -> float:
        """The current tick's deadline [s, monotonic]."""
        if self._t0 is None:
            return self.clock()
        return self._t0 + self._k * self.period

    def upcoming(self) -> float | None:
        """The deadline :meth:`wait` will sleep until next [s, monotonic]; None before the first.

        Without the wall-clock re-alignment :meth:`wait` may apply at that tick (a correction
        of the clocks' drift since the last one: microseconds).
        """
        if self._t0 is None:
            return None
        return self._t0 + (self._k + 1) * self.period

    def wait(self, stop: threading.Event | None = None) -> float:
        """Sleep until the next deadline (or until ``stop`` is set); returns the tick start [s]."""
        if self._t0 is None:
            self._t0 = self.clock()
            if self.phase is not None:
                self._t0 += self._misalignment(self._t0) % self.period
        else:
            self._k += 1
            if self.phase is not None and self._k % REALIGN_TICKS == 0:
                # Follow the wall clock: shift the grid by the (wrapped) misalignment.
                err = self._misalignment(self._t0 + self._k * self.period)
                self._t0 += (err + 0.5 * self.period) % self.period - 0.5 * self.period
            target = self._t0 + self._k * self.period
            delay = target - self.clock()
            if delay > 0:
                if stop is not None:
                    stop.wait(delay)
                else:
                    time.sleep(delay)
            elif -delay >= self.period:
                missed = int(-delay // self.period)
                self._k += missed
                self.skipped += missed
        now = self.clock()
        if self._start is not None:
            self.last_period = now - self._start
            self.periods.append(self.last_period)
        self._start = now
        return now

    def _misalignment(self, mono_deadline: float) -> float:
        """How far [s] a deadline at monotonic time ``mono_deadline`` is before the wall grid."""
        assert self.phase is not None
        wall_deadline = mono_deadline + (self.wall() - self.clock())
        return (self.phase - wall_deadline) % self.period

    def done(self) -> bool:
        """End the tick's work; returns whether the tick was late."""
        end = self.clock()
        start = self._start if self._start is not None else end
        self.last_work = end - start
        self.works.append(self.last_work)
        self.ticks += 1
        next_deadline = self.deadline + self.period
        self.last_late = end > next_deadline
        if self.last_late:
            self.late_ticks += 1
        return self.last_late

    def stats(self) -> dict[str, float | int | None]:
        """Return the loop figures.

        ``rate_hz``, ``ticks``, ``late_ticks``, ``skipped``, the period's p50 [ms] and jitter p99
        (``|period - 1/rate|``) [ms], and the work time p50/p99 [us].
        """
        p50 = self.periods.percentiles((50,))[0]
        j99 = self.periods.percentiles((99,), around=self.period)[0]
        w50, w99 = self.works.percentiles((50, 99))
        return {
            "rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "skipped": self.skipped,
            "period_ms_p50": None if p50 is None else p50 * 1e3,
            "period_jitter_ms_p99": None if j99 is None else j99 * 1e3,
            "tick_us_p50": None if w50 is None else w50 * 1e6,
            "tick_us_p99": None if w99 is None else w99 * 1e6,
        }
