"""The job runner (fleetd/control/jobs.py): its phases in order, confirms, holds, cancels.

Pure: the runner on exact unicycles (``integrate_unicycle``), the caller's clock; the whole job
through ``fleetd sim``'s :func:`~fleetd.sim.simulate_job` for robots parked beyond the payload
and behind a wall.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, parse_config
from fleetd.control.jobs import Job, JobRunner, JobStep
from fleetd.errors import ControlError, JobError
from fleetd.kinematics import integrate_unicycle
from fleetd.sim import simulate_job
from tests.test_daemon_job import ROW

DT = 0.02
"""The control period [s] (``rate_hz`` 50)."""
JOB = Job((1.2, 0.3, 0.0), (4.5, 0.3, 0.0), "start", "crate-1")


def row(**over: Any) -> FleetConfig:
    """The three robots in a row of tests/test_daemon_job.py, with whole sections replaced."""
    return parse_config({**ROW, **over})


class Run:
    """A runner driving exact unicycles, one :meth:`tick` per control period."""

    def __init__(self, cfg: FleetConfig, job: Job = JOB) -> None:
        self.runner = JobRunner(cfg)
        self.poses = cfg.start_poses()
        self.t = 0.0
        self.runner.start(job, self.poses, self.t)
        self.phases: list[str] = []

    def tick(self) -> JobStep:
        out = self.runner.step(self.poses, None, self.t)
        if not self.phases or self.phases[-1] != out.phase:
            self.phases.append(out.phase)
        self.poses = integrate_unicycle(self.poses, np.asarray(out.u), DT)
        self.t += DT
        return out

    def until(self, phase: str, limit_s: float = 120.0) -> JobStep:
        """Tick until the runner is in ``phase`` (fails after ``limit_s`` simulated [s])."""
        for _ in range(round(limit_s / DT)):
            out = self.tick()
            if out.phase == phase:
                return out
        pytest.fail(f"not in {phase} after {limit_s} s (phase {self.runner.phase})")

    def ticks(self, seconds: float) -> JobStep:
        """Tick for ``seconds`` [s] more; the last step."""
        out = self.tick()
        for _ in range(round(seconds / DT) - 1):
            out = self.tick()
        return out


def test_phases_in_order_with_confirms_and_holds_keep_the_phase() -> None:
    """ASSEMBLE, DOCK, CARRY, RELEASE, RETURN, DONE in order (payload: confirm).

    DOCK and RELEASE give WAIT_CONFIRM with zero commands until a confirm; a confirm in another
    phase is refused; a reform (after a HOLD) keeps the phase in each; DONE stops every robot
    within the tolerances of its parking spot.
    """
    cfg = row(stages={**ROW["stages"], "payload": "confirm"})
    run = Run(cfg)
    r = run.runner
    assert r.active and r.phase == "ASSEMBLE" and not r.confirm()
    with pytest.raises(JobError, match="a job is running"):
        r.start(JOB, run.poses, run.t)
    run.ticks(2.0)
    r.reform(run.t)
    assert run.tick().phase == "ASSEMBLE"
    out = run.until("DOCK")
    for _ in range(25):  # waiting: nothing moves
        out = run.tick()
        assert out.phase == "DOCK" and out.stage == "WAIT_CONFIRM"
        assert not np.any(out.u) and not np.any(out.wheels)
    assert float(np.max(out.slot_errors)) <= cfg.stages.arrive_position + 1e-9
    r.reform(run.t)
    assert run.tick().phase == "DOCK"
    assert r.confirm()
    assert run.tick().phase == "CARRY"
    out = run.ticks(2.0)
    assert out.stage in ("S1", "S2")
    drop = r.carry_goal[-1]
    r.replan_carry([(3.0, 1.0, 0.0), drop])  # a replan after a stall: its waypoints are tracked
    out = run.tick()
    assert out.result is not None and tuple(out.result.goal) == pytest.approx((3.0, 1.0, 0.0))
    with pytest.raises(ControlError):
        r.replan_carry([])
    r.replan_carry([drop])
    r.reform(run.t)  # the carry re-forms (S1, on to S2 once formed), in CARRY
    out = run.tick()
    assert out.phase == "CARRY" and out.stage in ("S1", "S2")
    out = run.until("RELEASE")
    assert out.stage == "WAIT_CONFIRM" and not np.any(out.u)
    assert r.confirm()
    run.until("RETURN")
    run.ticks(2.0)
    r.reform(run.t)
    assert run.tick().phase == "RETURN"
    out = run.until("DONE")
    assert not r.active and not np.any(out.u) and out.stage == "DONE"
    assert run.phases == ["ASSEMBLE", "DOCK", "CARRY", "RELEASE", "RETURN", "DONE"]
    assert set(r.durations) == {"ASSEMBLE", "DOCK", "CARRY", "RELEASE", "RETURN"}
    park = np.hypot(*(run.poses[:, :2] - cfg.start_poses()[:, :2]).T)
    assert park.max() <= 0.1, park
    st = r.status(out)
    assert st is not None and st["id"] == "crate-1" and st["phase"] == "DONE"
    assert sorted(st["assignment"].values()) == [0, 1, 2]
    assert set(st["slot_errors"]) == {"r1", "r2", "r3"} and st["phase_s"] >= 0.0


@pytest.mark.parametrize("phase", ["ASSEMBLE", "CARRY"])
def test_a_cancel_stops_every_robot_in_any_phase(phase: str) -> None:
    """A cancel gives CANCELLED, zero commands from that step on, and frees the runner."""
    cfg = row()
    run = Run(cfg)
    plan = run.runner.check(JOB, cfg.start_poses())
    run.until(phase)
    run.ticks(1.0)
    r = run.runner
    assert r.cancel() and r.phase == "CANCELLED" and not r.active
    for _ in range(10):
        out = run.tick()
        assert out.phase == "CANCELLED" and out.stage == "IDLE" and not np.any(out.u)
    assert not r.cancel() and not r.confirm()
    r.begin(plan, run.t)  # the runner is free for the next job
    assert r.phase == "ASSEMBLE"


def test_begin_takes_a_plan_made_elsewhere_and_refuses_another_fleets() -> None:
    """begin(check(...)) starts the job as start() would; a plan for another fleet is refused."""
    cfg = row()
    r = JobRunner(cfg)
    plan = r.check(JOB, cfg.start_poses())
    assert r.phase is None  # check changes nothing
    four = parse_config({**ROW, "robots": [*ROW["robots"], {"id": "r4", "start": {
        "x": 3.6, "y": -1.8, "theta_deg": 90.0}}], "formation": {
        "shape": [[0.75, 0.75], [0.75, -0.75], [-0.75, -0.75], [-0.75, 0.75]], "edges": "all"}})
    other = JobRunner(four).check(JOB, four.start_poses())
    with pytest.raises(JobError, match="4 robots"):
        r.begin(other, 0.0)
    assert r.phase is None
    r.begin(plan, 0.0)
    assert r.phase == "ASSEMBLE" and r.plan is plan


def test_robots_parked_beyond_the_payload_go_round_it_apart() -> None:
    """Parked on the far side of the pickup, the robots reach distinct slots and come back.

    The straight-line travel is the optimum's, no two centres come closer than 0.6 m.
    """
    start = np.array([[0.0, 2.6, -math.pi / 2], [1.2, 2.6, -math.pi / 2],
                      [2.4, 2.6, -math.pi / 2]])
    res = simulate_job(row(), Job((1.2, 0.3, math.pi), (1.2, -3.0, math.pi)), start=start)
    assert res.reason == "done", res.detail
    assert res.assemble_error is not None and res.assemble_error <= 0.10
    assert res.straight <= 1.05 * res.straight_optimum + 1e-9
    assert res.closest_all >= 0.6, res.closest_all
    assert res.park_error <= 0.25


def test_a_job_behind_a_wall_goes_round_it() -> None:
    """A wall between the parking row and the pickup: the routes go round it, the robots dock.

    The travel is longer than the straight lines; every robot docks within 0.10 m of its slot,
    never closer than safety.individual / 2 to the wall.
    """
    wall = [{"polygon": [[-1.0, -2.8], [3.4, -2.8], [3.4, -2.6], [-1.0, -2.6]]}]
    cfg = row(obstacles=wall)
    start = np.array([[0.0, -4.0, math.pi / 2], [1.2, -4.0, math.pi / 2],
                      [2.4, -4.0, math.pi / 2]])
    res = simulate_job(cfg, JOB, start=start, duration=25.0)  # ASSEMBLE takes about 21 s
    assert res.reason != "collision", res.detail
    assert res.assemble_error is not None and res.assemble_error <= 0.10, res.detail
    assert res.travel > 1.2 * res.straight  # round the wall, not through it
    assert res.min_clearance >= cfg.safety.individual / 2
