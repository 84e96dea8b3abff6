"""The daemon killed mid-motion: every deadman stops its robot; a restarted daemon waits.

Real processes on loopback; what the robots did is read from the fake drivers' own records.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

from fleetd.runtime import keys as K
from tests.faults.conftest import (
    RUN_S,
    SHORT_GOAL,
    Fleet,
    assert_arrived,
    assert_moving_before,
    assert_reformed,
    is_zero,
)

CLOCK_EPS_S = 0.002
"""Slack between the test's and the drivers' readings of the same wall clock [s]."""


def test_kill_daemon_deadman_then_restart_holds_until_resume_and_arrives(
    make_fleet: Callable[..., Fleet],
) -> None:
    """Daemon killed (-9) -> zero from the first tick past cmd_timeout; restart: HOLD, resume."""
    fleet = make_fleet(one_process=True)  # the daemon is killed, never one driver
    fleet.start()
    cfg = fleet.cfg
    timeout = cfg.driver.cmd_timeout_ms / 1e3  # [s]
    fleet.put(fleet.keys.goal, K.encode(SHORT_GOAL))
    fleet.wait_stage("S2", RUN_S)
    fleet.wait_all_moving(20.0)
    assert fleet.daemon is not None
    t_kill = fleet.kill(fleet.daemon)
    deadline = t_kill + timeout  # no command the dead daemon sent is in force after this

    # the state file kept the goal
    saved = json.loads(fleet.state_file.read_text())
    assert saved["goal"] == [[SHORT_GOAL["x"], SHORT_GOAL["y"], 0.0]]

    time.sleep(timeout + 1.0)
    t_restart = time.time()
    for rid in cfg.robot_ids():
        ticks = [ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick"]
        assert_moving_before(ticks, t_kill, rid)
        moving = [ln for ln in ticks if not is_zero(ln["applied"])]
        # the last motion is before the deadline, the first tick past it is at zero, deadman on
        assert moving[-1]["t"] < deadline + CLOCK_EPS_S, (rid, moving[-1]["t"] - t_kill)
        after = [ln for ln in ticks if ln["t"] >= deadline + CLOCK_EPS_S]
        assert after and all(is_zero(ln["applied"]) and ln["deadman"] for ln in after), rid
        stop = next(ln for ln in ticks if ln["t"] > moving[-1]["t"])
        assert is_zero(stop["applied"]) and stop["deadman"], (rid, stop)

    # a restarted daemon (same state file) comes up in HOLD with the goal, and waits for resume
    fleet.start_daemon()
    st = fleet.wait_status(
        lambda s: s["stage"] == "HOLD" and s["reason"].startswith("restarted"),
        RUN_S,
        "the restarted daemon in HOLD",
    )
    assert "waiting for resume" in st["reason"], st["reason"]
    assert st["restart_hold"] is True
    assert st["goal"]["x"] == SHORT_GOAL["x"] and st["goal"]["y"] == SHORT_GOAL["y"]
    # every robot fresh, and still it waits
    fleet.wait_status(
        lambda s: all(r["healthy"] for r in s["robots"].values()), RUN_S, "robots healthy"
    )
    time.sleep(cfg.watchdog.recover_s + 0.5)
    later = fleet.status()
    assert later is not None and later["stage"] == "HOLD", later
    assert "waiting for resume" in later["reason"]
    t_resume = time.time()
    for rid in cfg.robot_ids():
        waiting = [
            ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick" and ln["t"] > t_restart
        ]
        assert waiting and all(is_zero(ln["applied"]) for ln in waiting), rid

    fleet.put(fleet.keys.resume, b"go")
    fleet.wait_stage("ARRIVED", RUN_S)
    time.sleep(0.3)
    # the restarted daemon's ticks: HOLD until the resume, then S1 before moving on
    ticks = [t for t in fleet.daemon_ticks() if t["wall"] <= t_resume]
    assert ticks and all(t["stage"] == "HOLD" for t in ticks), {t["stage"] for t in ticks}
    assert_reformed(fleet, ticks[-1]["wall"] - 1e-6, hold_reason="restarted")
    assert_arrived(fleet, SHORT_GOAL, after=t_resume)
    assert all(fleet.alive().values()), fleet.logs()
