"""A driver lost mid-motion: the fleet holds at once, and goes on when the driver is back.

Real processes on loopback (router, daemon, fake drivers); what the robots did is read from
the drivers' own records. One fleet serves the module (a fleet start is the expensive part):
robot r3's driver is a process (killed -9 and started again: where it was, then elsewhere),
robot r2's runs in the test process (its backend takes an injected drive fault), robot r4's is
started again with every command lost (its deadman). Each test starts from a fleet at rest with
every robot healthy, whatever the other test left.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest

from fleetd.runtime import keys as K
from tests.conftest import Procs
from tests.faults.conftest import (
    RUN_S,
    SHORT_GOAL,
    Fleet,
    assert_arrived,
    assert_moving_before,
    assert_reformed,
    is_zero,
)

KILLED = "r3"
"""The robot whose driver process is killed."""
FAULTED = "r2"
"""The robot whose (in-process) driver's backend takes a drive fault."""
FAULT_GOAL = {"x": 6.0, "y": -2.0, "theta_deg": 0.0}
"""The drive-fault test's goal: 2 m on from :data:`SHORT_GOAL`, 4 m from the start."""
JUMP_GOAL = {"x": 8.0, "y": -2.0, "theta_deg": 0.0}
"""The restart-elsewhere test's goal: 2 m on from :data:`FAULT_GOAL`."""
DEADMAN_GOAL = {"x": 10.0, "y": -2.0, "theta_deg": 0.0}
"""The deadman test's goal: 2 m on from :data:`JUMP_GOAL`."""
DEAF = "r4"
"""The robot whose driver is started again with every command lost (``--loss 100``)."""
STILL_S = 1.5
"""How long a held fleet is watched for motion [s]."""
STOP_WITHIN_S = 0.3
"""Issue 7: the others are at zero within 300 ms of the kill (``pose_timeout_ms`` 200 ms, or the
liveliness token's loss, plus a daemon tick and a driver tick) [s]."""


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    """One started fleet for the module, robot :data:`FAULTED`'s driver in this process."""
    folder = tmp_path_factory.mktemp("driver-loss")
    fl = Fleet(procs=Procs(folder=folder), folder=folder)
    try:
        fl.start(local=(FAULTED,))
        yield fl
    finally:
        fl.close()


def reforms(fleet: Fleet) -> int:
    """How often the daemon's log says it re-forms (S1) so far."""
    assert fleet.daemon is not None
    return fleet.daemon.output().count("re-forming (S1)")


def at_rest(fleet: Fleet) -> None:
    """Wait until the fleet is at rest (IDLE or ARRIVED) with every robot healthy."""
    fleet.wait_status(
        lambda st: st["stage"] in ("IDLE", "ARRIVED")
        and all(r["healthy"] for r in st["robots"].values()),
        RUN_S,
        "the fleet at rest with every robot healthy",
    )


def test_kill_driver_mid_s2_holds_then_restart_reforms_and_arrives(fleet: Fleet) -> None:
    """A driver killed (-9) in S2 -> the others at zero within 300 ms; restarted -> S1, ARRIVED."""
    victim = KILLED
    at_rest(fleet)
    reformed0 = reforms(fleet)
    fleet.put(fleet.keys.goal, K.encode(SHORT_GOAL))
    fleet.wait_stage("S2", RUN_S)
    fleet.wait_all_moving(20.0)
    t_kill = fleet.kill(fleet.drivers[victim])

    held = fleet.wait_status(
        lambda st: st["stage"] == "HOLD" and victim in st["reason"], 10.0, f"HOLD naming {victim}"
    )
    assert held["goal"]["x"] == SHORT_GOAL["x"], held["goal"]
    time.sleep(1.5)  # the fleet must stay put while the robot is away
    assert fleet.status()["stage"] == "HOLD"  # type: ignore[index]

    others = [r for r in fleet.cfg.robot_ids() if r != victim]
    t_restart = time.time()
    for rid in others:
        ticks = [ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick"]
        assert_moving_before(ticks, t_kill, rid)
        after = [ln for ln in ticks if t_kill < ln["t"] < t_restart]
        first_zero = next(k for k, ln in enumerate(after) if is_zero(ln["applied"]))
        delay = after[first_zero]["t"] - t_kill
        assert delay <= STOP_WITHIN_S, (rid, delay)
        # and held there while the robot is away
        moving = [ln for ln in after[first_zero:] if not is_zero(ln["applied"])]
        assert not moving, (rid, moving[:3])
        assert after[-1]["t"] - after[first_zero]["t"] > 1.0, rid

    # restart it where it stopped (the fake starts at its config's start pose)
    where = fleet.last_true_pose(victim)
    cfg2 = fleet.config_with_start(victim, where, f"restart-{victim}.yaml")
    t_restart = time.time()
    fleet.start_driver(victim, cfg2)
    fleet.wait_stage("ARRIVED", RUN_S)
    time.sleep(0.3)  # a few more record lines at rest

    ticks = assert_reformed(fleet, t_restart)
    first_move = next(k for k, t in enumerate(ticks) if t["stage"] != "HOLD")
    recovering = [t["reason"] for t in ticks[:first_move] if "recovering" in t["reason"]]
    assert recovering and victim in recovering[0]
    assert reforms(fleet) > reformed0
    assert_arrived(fleet, SHORT_GOAL, after=t_restart)
    assert all(fleet.alive().values()), fleet.logs()


def test_drive_fault_on_one_robot_holds_the_fleet_then_resume_arrives(fleet: Fleet) -> None:
    """A latched drive fault on one robot in S2 -> all at zero, HOLD naming it; resume: ARRIVED."""
    victim = FAULTED
    at_rest(fleet)
    reformed0 = reforms(fleet)
    fleet.put(fleet.keys.goal, K.encode(FAULT_GOAL))
    fleet.wait_stage("S2", RUN_S)
    fleet.wait_all_moving(20.0)
    t_fault = time.time()
    fleet.local[victim].backend.inject_fault("injected drive fault")

    held = fleet.wait_status(
        lambda st: st["stage"] == "HOLD" and victim in st["reason"], 10.0, f"HOLD naming {victim}"
    )
    assert "injected drive fault" in held["reason"], held["reason"]
    assert held["robots"][victim]["healthy"] is False
    time.sleep(1.0)
    t_resume = time.time()
    for rid in fleet.cfg.robot_ids():
        ticks = [ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick"]
        assert_moving_before(ticks, t_fault, rid)
        after = [ln for ln in ticks if t_fault < ln["t"] < t_resume]
        first_zero = next(k for k, ln in enumerate(after) if is_zero(ln["applied"]))
        assert after[first_zero]["t"] - t_fault <= STOP_WITHIN_S, (rid, after[first_zero])
        assert not [ln for ln in after[first_zero:] if not is_zero(ln["applied"])], rid
    assert fleet.status()["stage"] == "HOLD"  # type: ignore[index]

    # resume clears the fault (the fake's clear_fault succeeds): the fleet recovers and arrives
    fleet.put(fleet.keys.resume, b"")
    fleet.wait_stage("ARRIVED", RUN_S)
    time.sleep(0.3)
    assert_reformed(fleet, t_resume, hold_reason="drive fault")
    assert reforms(fleet) > reformed0
    assert_arrived(fleet, FAULT_GOAL, after=t_resume)


def still_since(fleet: Fleet, since: float, until: float) -> None:
    """No robot's wheels turned between wall times ``since`` and ``until`` [s] (its records)."""
    for rid in fleet.cfg.robot_ids():
        ticks = [ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick"]
        window = [ln for ln in ticks if since < ln["t"] < until]
        moving = [ln for ln in window if not is_zero(ln["applied"])]
        assert not moving, (rid, moving[:3])


def test_a_driver_restarted_elsewhere_holds_until_resume(fleet: Fleet) -> None:
    """r3 killed in S2, restarted 1.5 m from where it was: HOLD naming the jump; resume: on.

    Issue 20.1: the daemon never takes a pose that jumped from the last accepted one without a
    decision; the other test of this module shows a driver back where it was needs none.
    """
    victim = KILLED
    at_rest(fleet)
    fleet.put(fleet.keys.goal, K.encode(JUMP_GOAL))
    fleet.wait_stage("S2", RUN_S)
    fleet.wait_all_moving(20.0)
    fleet.kill(fleet.drivers[victim])
    fleet.wait_status(lambda st: st["stage"] == "HOLD" and victim in st["reason"], 10.0,
                      f"HOLD naming {victim}")
    x, y, th = fleet.last_true_pose(victim)
    cfg2 = fleet.config_with_start(victim, (x - 1.5, y, th), f"elsewhere-{victim}.yaml")
    fleet.start_driver(victim, cfg2)
    held = fleet.wait_status(
        lambda st: st["stage"] == "HOLD" and "jumped" in st["reason"], 30.0,
        f"HOLD naming {victim}'s pose jump",
    )
    assert f"robot {victim}: pose jumped 1.5" in held["reason"], held["reason"]
    t_held = time.time()
    fleet.wait_status(lambda st: all(r["alive"] for r in st["robots"].values()), 10.0,
                      "every driver alive")
    time.sleep(STILL_S)  # every driver is up and publishing: still nothing moves
    st = fleet.status()
    assert st is not None and st["stage"] == "HOLD" and "jumped" in st["reason"], st
    t_resume = time.time()
    still_since(fleet, t_held, t_resume)
    fleet.put(fleet.keys.resume, b"")  # the operator takes the new pose for the truth
    fleet.wait_stage("ARRIVED", RUN_S)
    time.sleep(0.3)
    assert_reformed(fleet, t_resume)
    assert_arrived(fleet, JUMP_GOAL, after=t_resume)


def test_a_driver_whose_commands_never_arrive_holds_the_fleet(fleet: Fleet) -> None:
    """r4 back with every command lost: HOLD naming its deadman, nobody moves; fixed: on.

    Issue 20.5: a robot in deadman while the daemon commands it is a HOLD with its name.
    """
    victim = DEAF
    at_rest(fleet)
    fleet.kill(fleet.drivers[victim])
    where = fleet.last_true_pose(victim)
    cfg2 = fleet.config_with_start(victim, where, f"deaf-{victim}.yaml")
    fleet.driver_args[victim] = ["--loss", "100"]
    try:
        fleet.start_driver(victim, cfg2)
    finally:
        fleet.driver_args.pop(victim)
    # (on a loaded machine another robot's deadman may show for a moment too: wait for the victim's)
    fleet.wait_status(
        lambda st: st["stage"] == "HOLD" and f"robot {victim}: in deadman" in st["reason"], 30.0,
        f"HOLD naming {victim}'s deadman",
    )
    fleet.put(fleet.keys.goal, K.encode(DEADMAN_GOAL))
    fleet.wait_status(lambda st: st["goal"] is not None and st["goal"]["x"] == 10.0, 10.0,
                      "the goal taken")
    t0 = time.time()
    time.sleep(STILL_S)
    st = fleet.status()
    assert st is not None and st["stage"] == "HOLD" and "deadman" in st["reason"], st
    still_since(fleet, t0, time.time())
    fleet.kill(fleet.drivers[victim])  # the link is fixed: a driver that gets its commands
    t_fixed = time.time()
    fleet.start_driver(victim, fleet.config_with_start(
        victim, fleet.last_true_pose(victim), f"fixed-{victim}.yaml"))
    fleet.wait_stage("ARRIVED", RUN_S)
    time.sleep(0.3)
    assert_arrived(fleet, DEADMAN_GOAL, after=t_fixed)
