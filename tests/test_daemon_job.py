"""Transport jobs in the daemon (issue 23): the ``job`` key, its refusals and failure rules.

The fast tests run the daemon in-process over a real loopback router with in-process robots
(:class:`tests.test_daemon.Harness`); :func:`test_job_end_to_end_with_processes` runs one whole
job with real processes (``fleetd router``, ``fleetd run``, and ``fleet-driver --all --backend
fake``: the three robots' drivers in one process) and checks it from the fake drivers' own
records.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

from fleetd.config import FleetConfig, parse_config
from fleetd.control.assign import slots as slot_points
from fleetd.control.jobs import Job
from fleetd.runtime import keys as K
from fleetd.runtime.jobs import JobPlanner, JobRequest
from fleetd.runtime.plan_worker import ThreadPlanWorker
from fleetd.runtime.record import read_record
from tests import maps
from tests.conftest import Procs, query_status, read_lines, wait_for
from tests.test_daemon import Harness, harness, s2_stays  # noqa: F401  (the fixture)
from tests.zenoh_util import client_conf, free_port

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
    "gains": {"individual": 2.0},
    "jobs": {"speed": 1.0, "approach": 0.5},
    "workspace": {"x": [-10, 15], "y": [-10, 10]},
    "watchdog": {"recover_s": 0.4},
}
"""Three robots parked in a row in front of the pickup: a job of about 40 s."""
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


def test_a_job_is_planned_on_a_thread_worker_too() -> None:
    """planning.worker: thread: the worker answers (plan, None), or (None, the refusal)."""
    cfg = row()
    worker = ThreadPlanWorker(JobPlanner(cfg))
    try:
        job = Job((1.2, 0.3, 0.0), (4.5, 0.3, 0.0))
        for request in (JobRequest(job, cfg.start_poses()),
                        JobRequest(Job((1.2, 0.3, 0.0), (40.0, 0.0, 0.0)), cfg.start_poses())):
            worker.submit(request, ("job", request.job))
            assert worker.wait(PLAN_S)
            done = worker.poll()
            assert done is not None and done.error is None
            plan, why = done.value
            if request.job.drop[0] < 10.0:
                assert why is None and sorted(plan.assignment.slot_of) == [0, 1, 2]
            else:
                assert plan is None and "workspace" in why
    finally:
        worker.close()


def test_bad_and_impossible_jobs_are_refused_and_nothing_moves(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """Malformed, outside the workspace, in an obstacle: refused, reason shown, nothing moves.

    The reasons in last_rejected (key job), counters.rejected_jobs counts them, no job.
    """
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


def test_a_job_the_map_refuses_is_refused_before_planning(
    harness: Callable[..., Harness],  # noqa: F811
    tmp_path: Path,
) -> None:
    """A pickup in a blocked cell of the site's map, or a drop there: refused as a goal would be."""
    path = maps.rooms(3.0, 3.0).save(tmp_path)
    h = harness(parse_config(maps.fleet(path, (4.0, 4.0, 0.0))))
    h.wait_stage("IDLE")
    free = {"x": 4.0, "y": 4.0, "theta_deg": 0.0}
    wall = {"x": 12.0, "y": 7.0, "theta_deg": 0.0}
    h.put(h.keys.job, json.dumps({"pickup": wall, "drop": free}))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 10.0, what="a rejection")
    reason = st["last_rejected"]["reason"]
    assert reason.startswith("job pickup (12, 7) lies in a blocked cell of the map"), reason
    h.put(h.keys.job, json.dumps({"pickup": free, "drop": wall}))
    st = wait_for(lambda: (s := h.status())["counters"]["rejected_jobs"] == 2 and s, 10.0,
                  what="the second rejection")
    assert st["last_rejected"]["reason"].startswith("job drop (12, 7)"), st["last_rejected"]
    assert st["job"] is None and not h.fleet.moving()


def test_cancel_in_assemble_stops_every_robot_where_it_is(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """A cancel in ASSEMBLE: CANCELLED, zero commands from the next tick, every robot stays put."""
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
    """An e-stop in ASSEMBLE stops the fleet in ASSEMBLE; a resume goes on in ASSEMBLE.

    Zero commands while STOPPED, the job's phase kept; a goal meanwhile is refused.
    """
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
    """A stale robot in ASSEMBLE holds the whole fleet; back, the job goes on in ASSEMBLE.

    HOLD names it, every command is zero; a second job meanwhile is refused.
    """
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


def test_dock_waits_for_confirm_then_carries(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """With stages.payload: confirm, DOCK waits in WAIT_CONFIRM (zero commands) until a confirm.

    The confirm reaches the job (counters.confirms), the carry starts (S1 / S2) with its plan in
    status.plan; held back (the wheels turn, the robots do not move) the carry stalls and is
    replanned once, as a goal; a goal's cancel then cancels the job in CARRY, every robot stops
    and no goal comes of the replan.
    """
    h = harness(row(stages={**ROW["stages"], "payload": "confirm", "stall_s": 1.0}))
    h.wait_stage("IDLE")
    h.put(h.keys.job, json.dumps(JOB))
    line = job_phase(h, "DOCK", PLAN_S + 60.0)
    assert line["stage"] == "WAIT_CONFIRM" and "put on" in line["reason"]
    tick = int(line["tick"]) + 1
    wait_for(lambda: h.fleet.all_zero_since(tick), 5.0, what="zero commands while docked")
    docked = poses(h)
    wait_for(lambda: h.last()["tick"] > tick + 25, 5.0, what="half a second more")
    assert h.last()["job_phase"] == "DOCK" and np.allclose(poses(h), docked, atol=1e-9)
    st = h.status()
    assert max(st["job"]["slot_errors"].values()) <= ROW["stages"]["arrive_position"] + 0.02
    h.put(h.keys.confirm, b"mounted")
    line = job_phase(h, "CARRY", 10.0)
    h.wait_stage(("S1", "S2"), 10.0)
    wait_for(h.fleet.moving, 10.0, what="the carry moving")
    st = h.status()
    assert st["counters"]["confirms"] == 1
    assert st["plan"]["status"] in ("direct", "planned") and st["plan"]["replans"] == 0
    assert st["goal"] is None
    since = int(h.wait_stage("S2", 20.0)["tick"]) - 1  # a stall is a lack of progress in S2
    # a loaded machine may have reported a slow ASSEMBLE as a stall (stall_s is 1 s): counted
    stalls = h.status()["counters"]["stalls"]
    h.fleet.frozen = True  # against a wall the sensors do not see
    st = wait_for(lambda: (s := h.status())["plan"]["replans"] == 1 and s["stalled_s"] and s,
                  20.0, what="the stalled carry replanned")
    assert st["job"]["phase"] == "CARRY" and "no progress" in st["reason"]
    assert 1 <= st["counters"]["stalls"] - stalls <= s2_stays(h, since)  # once per stay in S2
    wait_for(lambda: h.status()["plan"]["status"] != "planning", 20.0, what="the replan done")
    h.put(h.keys.goal, json.dumps({"cancel": True}))
    line = job_phase(h, "CANCELLED", 10.0)
    tick = int(line["tick"]) + 1
    wait_for(lambda: h.fleet.all_zero_since(tick), 5.0, what="zero commands to every robot")
    wait_for(lambda: h.last()["tick"] > tick + 25, 5.0, what="half a second more")
    st = h.status()
    assert st["goal"] is None and st["plan"]["status"] == "no goal" and st["stage"] == "IDLE"


# --------------------------------------------------------------------------------------------
# One whole job with real processes
# --------------------------------------------------------------------------------------------


def _track(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A fake driver's record: its ticks' wall times [s] and true poses ``(k, 3)``."""
    ticks = [ln for ln in read_lines(path) if ln.get("event") == "tick" and ln.get("pose")]
    ticks.sort(key=lambda ln: ln["t"])
    t = np.array([float(ln["t"]) for ln in ticks])
    return t, np.array([ln["pose"] for ln in ticks], dtype=float).reshape(-1, 3)


def _at(track: tuple[np.ndarray, np.ndarray], when: float) -> np.ndarray:
    """The pose of the last record at or before ``when`` [s]."""
    t, p = track
    return p[max(int(np.searchsorted(t, when, side="right")) - 1, 0)]


def _points(poses: np.ndarray, offset: float) -> np.ndarray:
    """The offset points ``(n, 2)`` of poses ``(n, 3)`` [m]."""
    return poses[:, :2] + offset * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])


def _first(lines: list[dict[str, Any]], phase: str, after: float = -math.inf) -> float:
    """The wall time of the first daemon tick in ``phase`` after ``after`` [s]."""
    return next(float(ln["wall"]) for ln in lines
                if ln.get("job_phase") == phase and float(ln["wall"]) > after)


def _end(lines: list[dict[str, Any]], phase: str, after: float) -> float:
    """The wall time of the first daemon tick after ``after`` [s] no longer in ``phase``.

    With ``stages.payload: auto`` DOCK and RELEASE last no tick: ASSEMBLE ends in CARRY, CARRY
    in RETURN.
    """
    return next(float(ln["wall"]) for ln in lines
                if float(ln["wall"]) > after and ln.get("job_phase") not in (phase, None))


def test_job_end_to_end_with_processes(procs: Procs, tmp_path: Path) -> None:
    """One put on job, real processes: the issue's acceptance, from the drivers' own records.

    Robots parked in a row: every offset point within 0.10 m of a distinct slot at the end of
    ASSEMBLE, the straight-line travel within 1.05x of the optimal assignment's, no two centres
    closer than 0.6 m on the way, the carry at the drop, DONE with every robot within 0.25 m of
    its parking spot.
    """
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    data = {**ROW, "zenoh": {"mode": "client", "connect": [ep], "router_listen": [ep],
                             "multicast_scouting": False}}
    cfg_path = tmp_path / "row3.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    cfg = parse_config(data)
    keys = K.Keys(cfg.fleet)
    procs.router(port)
    recs = {rid: tmp_path / f"driver-{rid}.jsonl" for rid in IDS}
    # the three robots' fake drivers in one process: --record writes driver-<id>.jsonl per robot
    procs.drivers(cfg_path, "--record", str(tmp_path / "driver-{robot}.jsonl"))
    record = tmp_path / "record.jsonl"
    procs.daemon(cfg_path, "--record", str(record))
    s = zenoh.open(client_conf(port))
    try:
        wait_for(lambda: (st := query_status(s, keys.status)) and st["stage"] == "IDLE", 60.0,
                 interval=0.3, what="the daemon IDLE with every robot fresh")
        s.put(keys.job, json.dumps(JOB))
        last: dict[str, Any] = {}

        def over() -> dict[str, Any] | None:
            st = query_status(s, keys.status)
            if st:
                last.update(st)
            ended = st and (st["last_rejected"] or (st["job"] and st["job"]["phase"] in (
                "DONE", "CANCELLED")))
            return st if ended else None

        done = wait_for(over, 240.0, interval=0.5, what=f"the job DONE (last: {last})")
    finally:
        s.close()
    procs.stop_all()
    assert done["last_rejected"] is None, done["last_rejected"]
    assert done["job"]["phase"] == "DONE" and done["stage"] == "DONE", done["reason"]
    assert done["counters"]["jobs"] == 1 and done["last_rejected"] is None
    lines = read_record(record).ticks
    tracks = {rid: _track(recs[rid]) for rid in IDS}
    offset = cfg.robot.offset
    start = cfg.start_poses()

    # ASSEMBLE: at its end every offset point within 0.10 m of its own slot (a distinct one)
    slot_of = [int(done["job"]["assignment"][rid]) for rid in IDS]
    assert sorted(slot_of) == list(range(len(IDS)))
    pickup = (PICKUP["x"], PICKUP["y"], math.radians(PICKUP["theta_deg"]))
    slots = slot_points(np.array(cfg.formation.shape), pickup)
    t_asm = _first(lines, "ASSEMBLE")
    t_docked = _end(lines, "ASSEMBLE", t_asm)
    assert _first(lines, "CARRY", t_asm) == t_docked
    at_dock = np.array([_at(tracks[rid], t_docked) for rid in IDS])
    slot_err = np.hypot(*(_points(at_dock, offset) - slots[slot_of]).T)
    assert slot_err.max() <= 0.10, slot_err
    # the assignment's straight-line travel against every assignment's (brute force)
    cost = np.hypot(*(_points(start, offset)[:, None, :] - slots[None, :, :]).transpose(2, 0, 1))
    travel = float(cost[range(len(IDS)), slot_of].sum())
    best = min(float(cost[range(len(IDS)), list(p)].sum())
               for p in itertools.permutations(range(len(IDS))))
    assert travel <= 1.05 * best + 1e-9, (travel, best)

    # CARRY: the offset points' centroid at the drop when it ends (RELEASE, then RETURN: auto)
    t_release = _end(lines, "CARRY", t_docked)
    at_drop = np.array([_at(tracks[rid], t_release) for rid in IDS])
    centroid = _points(at_drop, offset).mean(axis=0)
    drop_err = float(np.hypot(centroid[0] - DROP["x"], centroid[1] - DROP["y"]))
    assert drop_err <= 0.10, drop_err
    assert {"S1", "S2"} & {ln["stage"] for ln in lines if ln.get("job_phase") == "CARRY"}

    # on the way: no two centres closer than 0.6 m (every driver tick of r1, the others then)
    t_done = _first(lines, "DONE", t_release)
    t1 = tracks[IDS[0]][0]
    closest = math.inf
    for when in t1[(t1 >= t_asm) & (t1 <= t_done)]:
        c = np.array([_at(tracks[rid], when)[:2] for rid in IDS])
        d = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
        closest = min(closest, float(d[np.triu_indices(len(IDS), 1)].min()))
    assert closest >= 0.6, closest

    # DONE: every robot within 0.25 m of its parking spot
    final = np.array([tracks[rid][1][-1] for rid in IDS])
    park_err = np.hypot(*(final[:, :2] - start[:, :2]).T)
    assert park_err.max() <= 0.25, park_err
    print(f"[e2e job] slot errors {np.round(slot_err, 4).tolist()} m, travel {travel:.3f} m "
          f"(optimum {best:.3f} m), drop error {drop_err:.4f} m, closest centres {closest:.3f} m, "
          f"parking errors {np.round(park_err, 4).tolist()} m, phases {done['job']['durations']}")
