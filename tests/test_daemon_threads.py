"""Issue 20.7 / 20.9: a tick's work is bounded: planning, records and status queries off it.

The daemon in-process over a real loopback router with in-process fake robots
(``test_daemon``'s harness). A planner or a record sink that blocks must not stop the ticks or
the commands; status queries are answered from a status built on the loop thread.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.runtime import keys as K
from fleetd.runtime import record_writer
from fleetd.runtime.daemon import Daemon
from fleetd.runtime.record import read_record
from tests.conftest import Loopback, wait_for
from tests.test_daemon import BASE, GOAL, Harness, config, harness  # noqa: F401  (the fixture)


class BlockingPlanner:
    """The daemon's planner, but ``plan`` waits until ``release`` is set."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.entered = threading.Event()
        self.release = threading.Event()

    def plan(self, *a: Any, **kw: Any) -> Any:
        self.entered.set()
        self.release.wait(30.0)
        return self.inner.plan(*a, **kw)

    def with_points(self, *a: Any, **kw: Any) -> Any:
        return self.inner.with_points(*a, **kw)


def ticks_go_on(h: Harness, more: int = 25) -> None:
    """The loop keeps ticking: ``more`` telemetry lines (0.5 s at 50 Hz) after now."""
    k = int(h.last()["tick"])
    wait_for(lambda: int(h.last()["tick"]) >= k + more, 10.0, what=f"{more} more ticks")


def test_a_goal_is_planned_off_the_control_thread_and_not_driven_before(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """A planner that blocks: ticks go on, status plan: planning, IDLE at zero; then S1.

    On the thread worker (``planning.worker: thread``), whose planner the test can block; the
    default planner process is a process apart.
    """
    cfg = config(planning={**BASE.planning.model_dump(), "worker": "thread"})
    h = harness(cfg)
    h.wait_stage("IDLE")
    worker = h.daemon.planning.worker
    slow = BlockingPlanner(worker.planner)  # type: ignore[union-attr]
    worker.planner = slow  # type: ignore[union-attr]
    try:
        h.put(h.keys.goal, json.dumps(GOAL))
        assert slow.entered.wait(10.0)
        ticks_go_on(h)
        st = h.status()
        assert st["plan"]["status"] == "planning" and st["goal"] is None
        assert st["stage"] == "IDLE" and "planning the goal" in st["reason"]
        assert h.fleet.all_zero_since(int(h.last()["tick"]) - 20)
    finally:
        slow.release.set()
    h.wait_stage(("S1", "S2"), 10.0)
    st = h.status()
    assert st["goal"] == GOAL and st["plan"]["status"] == "direct"


class BlockingSink:
    """A record sink that blocks every tick until ``release`` is set (a hung disk)."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.ticks: list[int] = []

    def tick(self, line: dict[str, Any], status: Any = None, encoded: Any = None,
             sensed: Any = None) -> None:
        self.release.wait(30.0)
        self.ticks.append(int(line["tick"]))

    def close(self) -> None:
        self.release.set()


def test_a_record_writer_that_falls_behind_drops_and_counts_never_stalls(
    harness: Callable[..., Harness], monkeypatch: pytest.MonkeyPatch,  # noqa: F811
) -> None:
    """A sink that blocks: the ticks and commands go on; full queue: dropped, record degraded."""
    monkeypatch.setattr(record_writer, "RECORD_QUEUE", 20)
    sink = BlockingSink()
    h = harness(sinks=[sink])
    try:
        h.wait_stage("IDLE")
        h.put(h.keys.goal, json.dumps(GOAL))
        h.wait_stage(("S1", "S2"), 10.0)
        wait_for(h.fleet.moving, 5.0, what="motion while the record is stuck")
        ticks_go_on(h, 50)
        st = wait_for(lambda: (s := h.status())["record"] == "degraded" and s, 5.0)
        assert st["counters"]["record_dropped"] > 0 and st["counters"]["tick_errors"] == 0
        assert "fell behind" in st["record_error"]
    finally:
        sink.release.set()
    h.daemon.sinks.flush(10.0)
    assert sink.ticks == sorted(sink.ticks) and len(set(sink.ticks)) == len(sink.ticks)
    h.close()
    rec = read_record(h.record)  # the record sink behind it wrote every tick it was given
    ticks = [t["tick"] for t in rec.ticks]
    assert ticks == sorted(ticks) and len(ticks) == len(sink.ticks)


def test_status_queries_are_answered_from_the_loops_snapshot(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """40 queries at once: answered with statuses built by the loop, not one per query."""
    h = harness()
    h.wait_stage("IDLE")
    t0 = int(h.last()["tick"])
    handlers = [h.op.get(h.keys.status, timeout=10.0) for _ in range(40)]
    seqs = []
    for handler in handlers:
        replies = [r for r in handler if r.ok is not None]
        assert len(replies) == 1
        st = json.loads(replies[0].ok.payload.to_bytes())
        assert st["fleet"] == h.cfg.fleet and set(st["robots"]) == {"r1", "r2", "r3", "r4"}
        seqs.append(st["seq"])
    t1 = int(h.last()["tick"])
    assert len(set(seqs)) <= t1 - t0 + 1, (len(set(seqs)), t1 - t0)
    # a get right after a put already shows its effect (answered at the end of a later tick)
    h.put(h.keys.goal, json.dumps(GOAL))
    wait_for(lambda: h.status()["goal"] == GOAL, 5.0, what="the goal in the status")


def test_a_pose_flood_past_the_loop_s_queue_is_counted_in_the_status(
    harness: Callable[..., Harness], monkeypatch: pytest.MonkeyPatch,  # noqa: F811
) -> None:
    """Poses pushed out of the loop's queue unparsed: counters.samples_dropped_unparsed."""
    from fleetd.runtime import inputs

    # a queue a burst of 200 overflows, and 8 ticks of the fleet's 4 poses do not (a loop
    # stalled for 2 ticks on a loaded worker once overflowed a queue of 8 before the burst)
    monkeypatch.setattr(inputs, "RECEIVED_MAX", 32)
    h = harness()
    h.wait_stage("IDLE")
    assert h.status()["counters"]["samples_dropped_unparsed"] == 0

    def dropped() -> int:
        for _ in range(200):
            h.put(h.keys.pose("r1"), b"{")
        return int(h.status()["counters"]["samples_dropped_unparsed"])

    assert wait_for(lambda: dropped() > 0, 20.0, what="a burst beyond the queue")


def test_the_loop_sleeps_until_the_period_s_poses_are_in_or_its_wait_ends(
    loopback: Loopback, tmp_path: Path
) -> None:
    """Issue 24: one wake-up a tick. Before its deadline the loop sleeps on the poses' arrival.

    ``Daemon._wait_poses`` returns once every robot's pose of the coming deadline's period came
    in (through Zenoh), before that deadline; with none, not before the deadline plus
    ``timing.tick_wait_ms``; before the first tick (no deadline yet) at once. It never moves
    the timer. A 1 Hz loop, so that the margins are hundreds of milliseconds.
    """
    cfg = config(rate_hz=1.0, timing={**BASE.timing.model_dump(), "tick_wait_ms": 400.0})
    keys = K.Keys(cfg.fleet)
    session, op = loopback.client(), loopback.client()
    dm = Daemon(cfg, session, state_file=tmp_path / "state.json")
    seq = iter(range(1, 1000))

    def publish_poses() -> None:
        for k, rid in enumerate(cfg.robot_ids()):
            op.put(keys.pose(rid), json.dumps(
                {"t": time.time(), "seq": next(seq), "x": float(k), "y": 0.0, "theta": 0.0}
            ))

    try:
        wait_s = cfg.timing.tick_wait_ms / 1e3
        t0 = dm.clock()
        dm._wait_poses(wait_s)
        assert dm.timer.upcoming() is None and dm.clock() - t0 < 0.5
        dm.timer.wait()  # the first tick's start
        target = dm.timer.upcoming()
        assert target is not None
        dm._wait_poses(wait_s)  # no pose: the wait ends on its time limit
        assert dm.clock() >= target + wait_s
        assert dm.timer.upcoming() == target
        dm.timer.wait()  # late: that deadline is gone; the next one
        target = dm.timer.upcoming()
        assert target is not None
        # Poses sent 0.1 s after half a period before the deadline are the period's.
        sender = threading.Timer(target - 0.4 - dm.clock(), publish_poses)
        sender.start()
        dm._wait_poses(wait_s)
        woke = dm.clock()
        sender.join()
        assert target - 0.4 <= woke < target
        assert dm.timer.upcoming() == target
    finally:
        dm.close()
        op.close()
        session.close()


def test_the_measured_wheels_are_taken_after_the_commands_and_shown_in_the_same_tick(
    loopback: Loopback, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 24: the wheels decide nothing of the tick's command, so they wait until it left.

    A wheels sample put through Zenoh: when the tick publishes its commands it is not yet
    taken; the same tick's telemetry shows it (``wheels_measured``). Bad wheels samples in a
    row still make the robot unhealthy (at the next snapshot).
    """
    from fleetd.runtime import publish

    cfg = config()
    keys = K.Keys(cfg.fleet)
    session, op = loopback.client(), loopback.client()
    dm = Daemon(cfg, session, state_file=tmp_path / "state.json")
    seen: list[Any] = []
    commands = publish.Outputs.commands

    def spy(self: Any, *args: Any, **kw: Any) -> Any:
        seen.append(dm.inputs.slots["r2"].latest.get("wheels"))
        return commands(self, *args, **kw)

    monkeypatch.setattr(publish.Outputs, "commands", spy)
    try:
        op.put(keys.wheels("r2"), json.dumps(
            {"t": time.time(), "seq": 1, "left": 1.25, "right": -0.5}))

        def shown() -> Any:
            line = dm.tick()
            return line if np.asarray(line["wheels_measured"])[1, 0] == 1.25 else None

        line = wait_for(shown, 10.0, what="the wheels in the telemetry")
        assert np.asarray(line["wheels_measured"])[1].tolist() == [1.25, -0.5]
        assert seen[-1] is None  # not taken when the commands left
        assert all(w is None for w in seen)
        token = op.liveliness().declare_token(keys.alive("r2"))  # its driver is there
        wait_for(lambda: dm.inputs.slots["r2"].alive, 10.0, what="r2's token")
        n_bad = cfg.watchdog.bad_samples_stale
        for _ in range(n_bad):
            op.put(keys.wheels("r2"), b"{")

        def unhealthy() -> bool:
            dm.tick()
            return "bad wheels samples" in dm.inputs.snapshot().problems.get("r2", "")

        wait_for(unhealthy, 10.0, what="the bad wheels samples' problem")
        token.undeclare()
    finally:
        dm.close()
        op.close()
        session.close()
