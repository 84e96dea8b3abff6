"""The planning workers (fleetd/runtime/plan_worker.py): off the loop, the latest request wins."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import pytest

from fleetd.config import load_config
from fleetd.control.planner import TeamPlanner
from fleetd.errors import PlanningError
from fleetd.runtime import plan_worker
from fleetd.runtime.plan_worker import (
    SWITCH_INTERVAL_S,
    PlanRequest,
    ProcessPlanWorker,
    ThreadPlanWorker,
)
from tests.conftest import ROOT

PLANNER = TeamPlanner.from_config(load_config(ROOT / "config" / "wall.yaml"))
"""A wall between the start and (14, -2): every plan has waypoints around it."""


def request(x: float) -> PlanRequest:
    """A plan from the origin to ``(x, -2)`` behind the wall."""
    return PlanRequest((0.0, 0.0, 0.0), ((x, -2.0, 0.0),))


class Call:
    """A thread worker's request that runs ``fn`` (and records what ran)."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn

    def run(self, planner: Any) -> Any:
        return self.fn()


@dataclass(frozen=True)
class Sleepy:
    """A process worker's request that sleeps ``s`` [s] (or hangs), then plans."""

    s: float

    def run(self, planner: Any) -> Any:
        time.sleep(self.s)
        return planner.plan((0.0, 0.0, 0.0), [(14.0, -2.0, 0.0)])


def test_the_thread_worker_lets_the_latest_submission_win() -> None:
    """A request replaced before it ran never runs; a running one's outcome is dropped."""
    w = ThreadPlanWorker(PLANNER)
    gate, entered = threading.Event(), threading.Event()
    ran: list[str] = []

    def blocking() -> str:
        entered.set()
        gate.wait(10.0)
        ran.append("first")
        return "first"

    try:
        w.submit(Call(blocking), "a")
        assert entered.wait(10.0) and w.busy
        w.submit(Call(lambda: ran.append("second") or "second"), "b")  # replaced below
        w.submit(Call(lambda: ran.append("third") or "third"), "c")
        assert w.poll() is None
        gate.set()
        assert w.wait(10.0)
        out = w.poll()
        assert out is not None and out.tag == "c" and out.value == "third" and out.error is None
        assert ran == ["first", "third"] and w.dropped == 2  # b replaced, a obsolete
        assert w.poll() is None and not w.busy  # given once
        w.submit(request(14.0), "plan")  # a real plan
        assert w.wait(30.0)
        out = w.poll()
        assert out is not None and out.value.waypoints[-1] == (14.0, -2.0, 0.0)
    finally:
        w.close()
    with pytest.raises(RuntimeError, match="closed"):
        w.submit(request(14.0))


def test_the_thread_worker_lowers_the_switch_interval_only_while_planning() -> None:
    """While planning, a thread waiting for the interpreter gets it within 0.5 ms; then back."""
    before = sys.getswitchinterval()
    w = ThreadPlanWorker(PLANNER)
    seen: list[float] = []
    try:
        w.submit(Call(lambda: seen.append(sys.getswitchinterval())))
        assert w.wait(10.0)
        w.poll()
    finally:
        w.close()
    assert seen == [pytest.approx(min(before, SWITCH_INTERVAL_S))]
    assert sys.getswitchinterval() == before


def test_the_process_worker_plans_refuses_and_lets_the_latest_win() -> None:
    """Plans come back from the planner process; a refusal is a PlanningError; latest wins."""
    w = ProcessPlanWorker(PLANNER)
    try:
        assert w._pid is not None and w._pid != os.getpid()
        w.submit(request(14.0), "first")
        assert w.wait(30.0)
        out = w.poll()
        assert out is not None and out.tag == "first" and out.error is None
        assert len(out.value.waypoints) >= 2 and out.value.waypoints[-1] == (14.0, -2.0, 0.0)
        w.submit(request(8.0), "in the wall")
        assert w.wait(30.0)
        out = w.poll()
        assert out is not None and isinstance(out.error, PlanningError) and out.value is None
        w.submit(Sleepy(0.3), "slow")
        w.submit(request(14.0), "latest")
        assert w.wait(30.0)
        out = w.poll()
        assert out is not None and out.tag == "latest" and out.error is None
        w.submit(Sleepy(0.3), "cancelled")
        w.cancel()
        time.sleep(0.5)
        assert w.poll() is None and not w.busy
    finally:
        w.close()
    assert w._pid is None


def test_a_dead_or_hung_planner_process_is_refused_and_forked_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Killed mid-plan, or over PLAN_TIMEOUT_S: the request fails with why; the next plans."""
    monkeypatch.setattr(plan_worker, "PLAN_TIMEOUT_S", 0.5)
    w = ProcessPlanWorker(PLANNER)
    try:
        w.submit(Sleepy(5.0), "killed")
        time.sleep(0.2)
        assert w._pid is not None
        os.kill(w._pid, signal.SIGKILL)
        assert w.wait(10.0)
        out = w.poll()
        assert out is not None and "died" in str(out.error)
        w.submit(Sleepy(60.0), "hung")
        assert w.wait(10.0)
        out = w.poll()
        assert out is not None and "longer than 0.5 s" in str(out.error)
        w.submit(request(14.0), "again")
        assert w.wait(30.0)
        out = w.poll()
        assert out is not None and out.error is None and w.restarts == 2
    finally:
        w.close()
