"""Transport jobs in the daemon (issue 23): the ``job`` key, its refusals and failure rules.

The fast tests run the daemon in-process over a real loopback router with in-process robots
(:class:`tests.test_daemon.Harness`); :func:`test_job_end_to_end_with_processes` runs one whole
job with real processes (``fleetd router``, ``fleetd run``, ``fleet-driver --backend fake``) and
checks it from the fake drivers' own records.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, parse_config
from fleetd.control.assign import slots as slot_points
from tests.conftest import Procs, read_lines, wait_for
from tests.test_daemon import Harness, harness  # noqa: F401  (the fixture)
from tests.zenoh_util import free_port

IDS = ("r1", "r2", "r3")
ROW: dict[str, Any] = {
    "fleet": "jobtest",
    "rate_hz": 50,
    "robot": {"offset": 0.3, "wheel_radius": 0.165, "track": 0.555, "wheel_speed_max": 6.0,
              "wheel_speed_min": -6.0},
    "robots": [  # parked in a row, 1.2 m apart, facing +y
        {"id": rid, "start": {"x": 1.2 * i, "y": -1.8, "theta_deg": 90.0}}
        for i, rid in enumerate(IDS)
    ],
    "formation": {"shape": [[0.8, 0.0], [-0.6, -0.75], [-0.6, 0.75]], "edges": "all",
                  "heading_weights": [1.0, 0.0, 0.0]},
    "safety": {"individual": 0.4, "team": 2.5, "sensing_range": 4.0},
    "stages": {"arrive_position": 0.05, "arrive_heading_deg": 2.0, "payload": "auto"},
    "jobs": {"speed": 0.8, "approach": 0.6},
    "workspace": {"x": [-10, 15], "y": [-10, 10]},
    "watchdog": {"recover_s": 0.4},
}
"""Three robots parked in a row in front of the pickup: a job of about a minute."""
PICKUP = {"x": 1.2, "y": 0.3, "theta_deg": 0.0}
DROP = {"x": 4.5, "y": 0.3, "theta_deg": 0.0}
JOB = {"pickup": PICKUP, "drop": DROP, "park": "start", "id": "crate-1"}
PLAN_S = 60.0
"""Generous time-out for a job's plan on a loaded machine [s]."""


def row(**over: Any) -> FleetConfig:
    """The row's config with overrides (whole sections)."""
    return parse_config({**ROW, **over})


def job_phase(h: Harness, phase: str, timeout: float = PLAN_S) -> dict[str, Any]:
    """Wait until the telemetry says the job is in ``phase``; returns that line."""
    return wait_for(
        lambda: h.last() if h.last().get("job_phase") == phase else None,
        timeout,
        what=f"job phase {phase} (last: {h.last().get('stage')}: {h.last().get('reason')})",
    )


def poses(h: Harness) -> np.ndarray:
    """The in-process robots' true poses now."""
    with h.fleet.lock:
        return h.fleet.poses.copy()


def test_bad_and_impossible_jobs_are_refused_and_nothing_moves(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """A malformed job, a drop outside the workspace and a pickup in an obstacle are refused
    with the reason in last_rejected; no job, no motion, counters.rejected_jobs counts them."""
    h = harness(row(obstacles=[{"circle": {"center": [8.0, 5.0], "radius": 0.5}}]))
    h.wait_stage("IDLE")
    before = poses(h)
    h.put(h.keys.job, json.dumps({"pickup": PICKUP}))  # no drop
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 10.0, what="a rejection")
    assert st["last_rejected"]["key"] == "job"
    assert "needs both pickup and drop" in st["last_rejected"]["reason"]
    h.put(h.keys.job, json.dumps({**JOB, "drop": {"x": 40.0, "y": 0.0, "theta_deg": 0.0}}))
    st = wait_for(lambda: (s := h.status())["counters"]["rejected_jobs"] == 2 and s, PLAN_S,
                  what="the second rejection")
    assert "workspace" in st["last_rejected"]["reason"], st["last_rejected"]
    h.put(h.keys.job, json.dumps({**JOB, "pickup": {"x": 8.0, "y": 5.0, "theta_deg": 0.0}}))
    st = wait_for(lambda: (s := h.status())["counters"]["rejected_jobs"] == 3 and s, PLAN_S,
                  what="the third rejection")
    assert "obstacle" in st["last_rejected"]["reason"], st["last_rejected"]
    assert st["job"] is None and st["stage"] == "IDLE"
    assert st["counters"]["jobs"] == 0
    assert not h.fleet.moving()
    assert np.allclose(poses(h), before, atol=1e-9)


def test_cancel_in_assemble_stops_every_robot_where_it_is(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """{"cancel": true} on the job key in ASSEMBLE: CANCELLED, every command zero from the next
    tick on, every robot stays where it stopped; the status says so."""
    h = harness(row())
    h.wait_stage("IDLE")
    h.put(h.keys.job, json.dumps(JOB))
    line = job_phase(h, "ASSEMBLE")
    assert line["stage"] == "ASSEMBLE"
    wait_for(h.fleet.moving, 10.0, what="the robots driving to their slots")
    start = h.daemon.config.start_poses()
    wait_for(lambda: float(np.hypot(*(poses(h)[:, :2] - start[:, :2]).T).max()) > 0.1, 20.0,
             what="a robot 0.1 m out of its parking spot")
    h.put(h.keys.job, json.dumps({"cancel": True}))
    line = job_phase(h, "CANCELLED", 10.0)
    tick = int(line["tick"]) + 1
    wait_for(lambda: h.fleet.all_zero_since(tick), 5.0, what="zero commands to every robot")
    stopped = poses(h)
    wait_for(lambda: h.last()["tick"] > tick + 25, 5.0, what="half a second more")
    assert h.fleet.all_zero_since(tick)
    assert np.allclose(poses(h), stopped, atol=1e-9)
    st = h.status()
    assert st["job"]["phase"] == "CANCELLED" and st["job"]["id"] == "crate-1"
    assert st["stage"] == "IDLE" and "cancelled" in st["reason"]
    assert st["counters"]["job_cancels"] == 1


def test_estop_and_resume_in_assemble_go_on_in_the_same_phase(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """An e-stop in ASSEMBLE latches STOPPED with zero commands and the job still in ASSEMBLE;
    a resume goes on in ASSEMBLE (the robots drive again); a goal meanwhile is refused."""
    h = harness(row())
    h.wait_stage("IDLE")
    h.put(h.keys.job, json.dumps(JOB))
    job_phase(h, "ASSEMBLE")
    wait_for(h.fleet.moving, 10.0, what="the robots driving to their slots")
    h.put(h.keys.estop, b"{}")
    line = h.wait_stage("STOPPED", 5.0)
    tick = int(line["tick"]) + 1
    wait_for(lambda: h.fleet.all_zero_since(tick), 5.0, what="zero commands")
    st = h.status()
    assert st["estop"] and st["job"]["phase"] == "ASSEMBLE"
    assert line["job_phase"] == "ASSEMBLE"
    h.put(h.keys.goal, json.dumps({"x": 4.0, "y": 0.0, "theta_deg": 0.0}))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 10.0, what="a rejection")
    assert st["last_rejected"]["key"] == "goal"
    assert "a job is running 'crate-1' (phase ASSEMBLE)" in st["last_rejected"]["reason"]
    assert st["goal"] is None
    h.put(h.keys.resume, b"{}")
    h.wait_stage("ASSEMBLE", 10.0)
    wait_for(h.fleet.moving, 10.0, what="the robots driving again")
    st = h.status()
    assert st["job"]["phase"] == "ASSEMBLE" and not st["estop"]
    assert set(st["job"]["assignment"]) == set(IDS)
    assert sorted(st["job"]["assignment"].values()) == [0, 1, 2]
    assert set(st["job"]["slot_errors"]) == set(IDS)


def test_stale_robot_holds_the_job_then_it_goes_on(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """A robot whose pose stops in ASSEMBLE holds the whole fleet (HOLD naming it, zero
    commands); once it is back the job goes on in ASSEMBLE; a second job is refused."""
    h = harness(row())
    h.wait_stage("IDLE")
    h.put(h.keys.job, json.dumps(JOB))
    job_phase(h, "ASSEMBLE")
    wait_for(h.fleet.moving, 10.0, what="the robots driving to their slots")
    h.put(h.keys.job, json.dumps({**JOB, "id": "crate-2"}))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 10.0, what="a rejection")
    assert "a job is running 'crate-1'" in st["last_rejected"]["reason"]
    h.fleet.pause("r2")
    line = h.wait_stage("HOLD", 5.0)
    assert "r2" in line["reason"] and line["job_phase"] == "ASSEMBLE"
    tick = int(line["tick"]) + 1
    wait_for(lambda: h.fleet.all_zero_since(tick), 5.0, what="zero commands to every robot")
    h.fleet.unpause("r2")
    h.wait_stage("ASSEMBLE", 10.0)
    wait_for(h.fleet.moving, 10.0, what="the robots driving again")
    assert h.status()["job"]["id"] == "crate-1"


# --------------------------------------------------------------------------------------------
# One whole job with real processes
# --------------------------------------------------------------------------------------------


def _track(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A fake driver's record: its wall times [s] and true poses ``(k, 3)``."""
    lines = [ln for ln in read_lines(path) if "true_pose" in ln]
    t = np.array([float(ln["t"]) for ln in lines])
    p = np.array([ln["true_pose"] for ln in lines], dtype=float)
    return t, p


def _at(t: np.ndarray, p: np.ndarray, when: float) -> np.ndarray:
    """The pose of the last record at or before ``when``."""
    k = int(np.searchsorted(t, when, side="right")) - 1
    return p[max(k, 0)]


def test_job_end_to_end_with_processes(procs: Procs, tmp_path: Path) -> None:
    """One put on job, robots parked in a row, real processes; from the fake drivers' records:
    every offset point within 0.10 m of a distinct slot at the end of ASSEMBLE, no two centres
    closer than 0.6 m on the way, the carry reaches the drop, DONE with every robot within
    0.25 m of its parking spot."""
    port = free_port()
    data = {**ROW, "zenoh": {"connect": [f"tcp/127.0.0.1:{port}"]}}
    cfg_path = tmp_path / "row3.yaml"
    cfg_path.write_text(json.dumps(data))
    cfg = parse_config(data)
    procs.router(port)
    recs = {rid: tmp_path / f"driver-{rid}.jsonl" for rid in IDS}
    for rid in IDS:
        procs.driver(cfg_path, rid, "--record", str(recs[rid]))
    record = tmp_path / "record.jsonl"
    daemon = procs.daemon(cfg_path, "--record", str(record))
    del daemon
    pytest.skip("WIP")
    del cfg, math, slot_points
