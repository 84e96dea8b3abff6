"""The fixed-rate timer: absolute deadlines without drift, late ticks, skipped deadlines."""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
import pytest

from fleetd.runtime.rate import RateTimer, Window, percentiles


class FakeClock:
    """A clock that advances only when the timer sleeps (through the stop event) or work runs."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class SleepEvent(threading.Event):
    """An event whose wait() advances the fake clock instead of sleeping."""

    def __init__(self, clock: FakeClock) -> None:
        super().__init__()
        self.clock = clock

    def wait(self, timeout: float | None = None) -> bool:
        self.clock.t += timeout or 0.0
        return self.is_set()


def test_deadlines_do_not_drift() -> None:
    """With varying work times the ticks still start on t0 + k/rate exactly."""
    clk = FakeClock()
    timer = RateTimer(50.0, clock=clk)
    ev = SleepEvent(clk)
    starts = []
    for k in range(100):
        starts.append(timer.wait(ev))
        clk.t += 0.001 * (k % 7)  # work: 0..6 ms
        assert not timer.done()
    assert starts == pytest.approx([k * 0.02 for k in range(100)], abs=1e-12)
    assert timer.late_ticks == 0 and timer.ticks == 100
    st = timer.stats()
    assert st["period_ms_p50"] == pytest.approx(20.0)
    assert st["period_jitter_ms_p99"] == pytest.approx(0.0, abs=1e-9)


def test_late_ticks_counted_and_missed_deadlines_skipped() -> None:
    """A tick overrunning its period is late; a long stall skips deadlines, keeping the phase."""
    clk = FakeClock()
    timer = RateTimer(10.0, clock=clk)  # 100 ms
    ev = SleepEvent(clk)
    timer.wait(ev)
    clk.t += 0.15  # overrun: ends after the next deadline (0.1)
    assert timer.done() and timer.late_ticks == 1
    t1 = timer.wait(ev)  # deadline 0.1 already passed: run at once
    assert t1 == pytest.approx(0.15)
    clk.t += 0.52  # a stall of several periods inside the work
    assert timer.done() and timer.late_ticks == 2
    t2 = timer.wait(ev)  # at 0.67: deadlines 0.2 .. 0.6 are skipped, not run back to back
    assert t2 == pytest.approx(0.67)
    assert timer.skipped == 4
    clk.t += 0.01
    assert not timer.done()  # on time for its (skipped-to) deadline 0.6
    t3 = timer.wait(ev)
    assert t3 == pytest.approx(0.7)  # back on the original phase


def test_rate_must_be_positive() -> None:
    """A zero or negative rate is refused."""
    with pytest.raises(ValueError, match="rate_hz"):
        RateTimer(0.0)


def test_phase_aligns_ticks_to_the_wall_clock_and_follows_it() -> None:
    """With a phase, ticks start at wall-clock period boundaries + phase, even after a step."""
    clk = FakeClock()
    clk.t = 5.0
    wall_offset = [1_700_000_000.0137]
    timer = RateTimer(50.0, clock=clk, phase=0.003, wall=lambda: clk.t + wall_offset[0])
    ev = SleepEvent(clk)

    def residual(mono: float) -> float:
        return ((mono + wall_offset[0]) - 0.003) % 0.02

    first = timer.wait(ev)
    assert first >= 5.0 and first - 5.0 < 0.02
    for _ in range(20):
        start = timer.wait(ev)
        clk.t += 0.002
        timer.done()
        assert min(residual(start), 0.02 - residual(start)) < 1e-6  # float resolution at 1.7e9 s
    wall_offset[0] += 0.007  # the wall clock is stepped by 7 ms
    starts = []
    for _ in range(60):
        starts.append(timer.wait(ev))
        timer.done()
    assert min(residual(starts[-1]), 0.02 - residual(starts[-1])) < 1e-6


def test_phase_must_lie_within_a_period() -> None:
    """A phase outside [0, period) is refused."""
    with pytest.raises(ValueError, match="phase"):
        RateTimer(50.0, phase=0.02)


@pytest.mark.parametrize("count", [1, 2, 7, 10, 11, 25, 1000])
def test_a_window_gives_numpy_s_percentiles_of_its_last_values(count: int) -> None:
    """Window keeps the last ``size`` values; its percentiles are np.percentile's (linear)."""
    rng = np.random.default_rng(count)
    xs = rng.normal(0.02, 0.003, count)
    w = Window(10)
    for x in xs:
        w.append(float(x))
    kept = xs[-10:]
    assert len(w) == len(kept)
    assert w.values().tolist() == kept.tolist()  # oldest first
    qs = (0.0, 50.0, 99.0, 100.0)
    assert w.percentiles(qs) == pytest.approx(np.percentile(kept, qs).tolist(), abs=1e-15)
    assert w.percentiles((99.0,), around=0.02) == pytest.approx(
        [np.percentile(np.abs(kept - 0.02), 99.0)], abs=1e-15
    )
    # the same figures as the deque the window replaced
    assert w.percentiles(qs) == percentiles(deque(kept.tolist()), qs)


def test_an_empty_window_has_no_percentiles_and_a_window_holds_one_value_at_least() -> None:
    """No value: None for each percentile; a size below 1 is refused."""
    assert Window(5).percentiles((50.0, 99.0)) == [None, None]
    assert len(Window(5).values()) == 0
    with pytest.raises(ValueError, match="at least one"):
        Window(0)


def test_the_timer_s_statistics_come_from_its_windows() -> None:
    """stats(): the period p50, the jitter |period - 1/rate| p99 and the work p50/p99."""
    clk = FakeClock()
    stop = SleepEvent(clk)
    timer = RateTimer(50.0, clock=clk)
    works = [0.001, 0.025, 0.004, 0.003] * 5  # a 25 ms tick: a longer period, a shorter one
    for work in works:
        timer.wait(stop)
        clk.t += work
        timer.done()
    st = timer.stats()
    periods = np.array(timer.periods.values())
    assert len(periods) == len(works) - 1 and periods.max() > 0.024 > 0.016 > periods.min()
    assert st["period_ms_p50"] == pytest.approx(1e3 * np.percentile(periods, 50))
    assert st["period_jitter_ms_p99"] == pytest.approx(
        1e3 * np.percentile(np.abs(periods - 0.02), 99))
    assert st["tick_us_p50"] == pytest.approx(1e6 * np.percentile(works, 50))
    assert st["tick_us_p99"] == pytest.approx(1e6 * np.percentile(works, 99))
