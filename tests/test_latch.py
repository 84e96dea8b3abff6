"""The one e-stop / resume / fault latch (fleetd/safety/latch.py), without Zenoh."""

from __future__ import annotations

import threading
from typing import Any

import pytest

from fleetd.safety.latch import ESTOP, FAULT, RESTART, SafetyLatch


class Clock:
    """A clock the test moves by hand [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_trips_latch_until_a_resume_and_report_their_reasons() -> None:
    """Each kind latches with its reason and time; a resume clears them all."""
    clock = Clock()
    latch = SafetyLatch(clock)
    assert not latch.latched and not latch.estopped and latch.fault is None
    assert latch.trip(ESTOP, "button") is True
    clock.t = 101.0
    assert latch.trip(FAULT, "drive 1 fault") is True
    assert latch.trip(FAULT, "a consequence") is False  # the cause is kept
    assert latch.estopped and latch.fault == "drive 1 fault" and latch.latched
    trips = latch.trips()
    assert [t.kind for t in trips] == [ESTOP, FAULT]
    assert trips[0].since == 100.0 and trips[1].since == 101.0
    assert latch.resume() == []
    assert not latch.latched and latch.resumes == 1
    assert latch.counts == {ESTOP: 1, FAULT: 2, RESTART: 0}


def test_a_resume_clears_only_trips_older_than_itself() -> None:
    """An e-stop after the resume's ticket survives the resume."""
    latch = SafetyLatch(Clock())
    latch.trip(ESTOP, "first")
    ticket = latch.begin_resume()
    latch.trip(ESTOP, "second, during the resume")
    left = latch.finish_resume(ticket)
    assert [t.kind for t in left] == [ESTOP]
    assert latch.estopped
    assert latch.resume() == [] and not latch.estopped


def test_a_fault_stays_when_its_reset_failed_and_a_new_fault_survives_the_resume() -> None:
    """faults_cleared=False keeps the fault; a fault first tripped after the ticket is kept."""
    latch = SafetyLatch(Clock())
    latch.trip(FAULT, "heartbeat lost")
    latch.trip(ESTOP, "button")
    left = latch.finish_resume(latch.begin_resume(), faults_cleared=False)
    assert [t.kind for t in left] == [FAULT] and not latch.estopped
    assert latch.resume() == []
    ticket = latch.begin_resume()
    latch.trip(FAULT, "a new fault while the resume ran")  # not latched when it began
    assert [t.kind for t in latch.finish_resume(ticket, faults_cleared=True)] == [FAULT]
    assert latch.fault == "a new fault while the resume ran"
    assert latch.resume() == []


def test_one_resume_clears_a_fault_that_a_tick_reported_again_during_it() -> None:
    """The latched fault re-reported by a tick during the reset is the same trip: cleared."""
    latch = SafetyLatch(Clock())
    latch.trip(FAULT, "heartbeat lost")
    ticket = latch.begin_resume()
    assert latch.trip(FAULT, "heartbeat lost") is False  # the driver's tick, before the reset
    assert latch.finish_resume(ticket, faults_cleared=True) == []
    assert latch.fault is None and not latch.latched


def test_resume_may_be_limited_to_some_kinds() -> None:
    """kinds= clears only those kinds (the others stay whatever their age)."""
    latch = SafetyLatch(Clock())
    latch.trip(RESTART, "restarted with a goal")
    latch.trip(ESTOP, "button")
    left = latch.finish_resume(latch.begin_resume(), kinds=[ESTOP])
    assert [t.kind for t in left] == [RESTART] and latch.restart_hold


def test_unknown_kind_is_refused_and_changes_nothing() -> None:
    """A typo is a ValueError, not a silent trip."""
    latch = SafetyLatch(Clock())
    with pytest.raises(ValueError, match="unknown trip kind"):
        latch.trip("estp", "typo")
    assert not latch.latched


def test_an_estop_landing_during_a_slow_resume_stays_latched() -> None:
    """A resume whose fault reset blocks; an e-stop arrives meanwhile from another thread."""
    latch = SafetyLatch(Clock())
    latch.trip(FAULT, "drive fault")
    in_reset, release = threading.Event(), threading.Event()
    result: list[list[object]] = []

    def slow_resume() -> None:
        ticket = latch.begin_resume()
        in_reset.set()
        release.wait(5.0)  # the drive's fault reset
        result.append(list(latch.finish_resume(ticket, faults_cleared=True)))

    th = threading.Thread(target=slow_resume)
    th.start()
    assert in_reset.wait(5.0)
    latch.trip(ESTOP, "pressed during the reset")
    release.set()
    th.join(5.0)
    assert latch.estopped and latch.fault is None
    assert [t.kind for t in result[0]] == [ESTOP]  # type: ignore[attr-defined]


def test_a_driver_resume_landing_during_a_tick_clears_the_fault(loopback: Any) -> None:
    """Driver + fake backend: one resume whose ticket is taken while a tick runs clears it.

    The tick re-reports the backend's fault (it is still there until the reset); the resume
    waits for the tick's backend lock, resets, and must leave the driver clean (issue 20).
    """
    from drivers.backends.fake import FakeBackend
    from drivers.driver import Driver
    from fleetd.config import load_config
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "square4.yaml")
    backend = FakeBackend(cfg, 0)
    session = loopback.client()
    driver = Driver(cfg, "r1", backend, session)
    try:
        backend.inject_fault("injected drive fault")
        driver.tick()
        assert driver.state().fault == "injected drive fault"
        in_step, release, ticket_taken = threading.Event(), threading.Event(), threading.Event()
        step = backend.step

        def slow_step(now: float) -> None:  # the tick holds the backend lock here
            in_step.set()
            release.wait(5.0)
            step(now)

        begin = driver.latch.begin_resume

        def begin_spy() -> Any:
            ticket = begin()
            ticket_taken.set()
            return ticket

        backend.step = slow_step  # type: ignore[method-assign]
        driver.latch.begin_resume = begin_spy  # type: ignore[method-assign]
        tick = threading.Thread(target=driver.tick)
        tick.start()
        assert in_step.wait(5.0)
        resume = threading.Thread(target=driver.resume)
        resume.start()
        assert ticket_taken.wait(5.0)  # the resume's ticket, taken during the tick
        release.set()  # the tick re-reports the fault, then the resume resets the backend
        tick.join(5.0)
        resume.join(5.0)
        backend.step = step  # type: ignore[method-assign]
        assert driver.state().fault is None, driver.state().fault
        assert not driver.latch.latched
    finally:
        driver.shutdown()
        session.close()
