"""The fleet as users run it: router, daemon and four fake drivers as processes.

Over loopback Zenoh; goals and status through the real ``zenoh`` CLI; deadman; clean SIGINT
shutdown; e-stop with the daemon down. One fleet serves the whole story (a fleet start is the
expensive part): a goal to ARRIVED, the daemon stopped with SIGINT and started again, a daemon
killed mid-motion (deadman, e-stop without it), then every process stopped with SIGINT.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

import zenoh

from fleetd.runtime import keys as K
from fleetd.runtime.record import read_record
from tests.conftest import (
    Procs,
    cli_status,
    query_status,
    read_lines,
    wait_for,
    wait_stage_cli,
    zenoh_cli,
)
from tests.zenoh_util import client_conf, free_port

IDS = ["r1", "r2", "r3", "r4"]
SHORT_GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}  # ~2 m from the start: a quick run


def start_fleet(procs: Procs, config: Path, port: int, tmp: Path) -> dict[str, Any]:
    """Router, four fake drivers and the daemon (records in ``tmp``); waits for IDLE.

    Used by other modules' process tests (tests/test_daemon_prediction.py). One driver process
    per robot, as a site runs them (the SIGINT test below signals each one).
    """
    procs.router(port)
    for rid in IDS:
        procs.driver(config, rid, "--record", str(tmp / f"driver-{rid}.jsonl"))
    procs.daemon(config, "--record", str(tmp / "record.jsonl"))
    return wait_for(
        lambda: (st := cli_status(port)) and st.get("stage") == "IDLE" and st,
        40.0,
        interval=0.3,
        what="the daemon's status IDLE with every robot fresh",
    )


def test_goal_arrival_sigint_deadman_and_estop_without_daemon(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """The fleet's life as processes, on one router and four drivers.

    1. A goal put with the zenoh CLI -> ARRIVED (seen with zenoh get); SIGINT: the daemon exits
       0 within 2 s, with zero commands.
    2. The daemon started again; killed (-9) mid-motion -> every deadman zeroes its wheels
       (from the drivers' own records); an e-stop put with the CLI still stops every driver.
    3. SIGINT: every driver and the router exit 0 within 2 s.
    """
    port = free_port()
    cfg = write_config(port)
    procs.router(port)
    recs = {rid: tmp_path / f"driver-{rid}.jsonl" for rid in IDS}
    for rid in IDS:
        procs.driver(cfg, rid, "--record", str(recs[rid]))
    daemon = procs.daemon(cfg, "--record", str(tmp_path / "record.jsonl"))
    keys = K.Keys("demo")
    wheels: dict[str, tuple[float, float, float]] = {}
    states: dict[str, K.DriverStateMsg] = {}
    s = zenoh.open(client_conf(port))
    try:

        def on_wheels(sample: zenoh.Sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            msg = K.parse(K.WheelsMsg, sample.payload.to_bytes())
            wheels[str(rid)] = (time.monotonic(), msg.left, msg.right)

        def on_state(sample: zenoh.Sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            states[str(rid)] = K.parse(K.DriverStateMsg, sample.payload.to_bytes())

        subs = [
            s.declare_subscriber(keys.robot_wildcard("wheels"), on_wheels),
            s.declare_subscriber(keys.robot_wildcard("state"), on_state),
        ]

        # 1. a goal from the zenoh CLI to ARRIVED, then SIGINT to the daemon
        st = wait_stage_cli(s, port, "IDLE", 40.0)
        assert set(st["robots"]) == set(IDS) and all(r["alive"] for r in st["robots"].values())
        put = zenoh_cli(port, "put", "-k", "fleet/demo/goal", "-v", json.dumps(SHORT_GOAL))
        assert put.returncode == 0, put.stderr
        seen: set[str] = set()

        def arrived() -> bool:
            st = query_status(s)
            if st:
                seen.add(st["stage"])
            return bool(st and st["stage"] == "ARRIVED")

        wait_for(arrived, 60.0, interval=0.1, what="ARRIVED")
        final = wait_stage_cli(s, port, "ARRIVED", 10.0)  # what an operator sees with zenoh get
        assert final["goal"] == SHORT_GOAL
        assert final["distance_to_goal"] <= 0.05 + 1e-9
        assert abs(final["heading_deg"]) <= 2.0
        assert final["formation_error_max"] < 0.05
        assert seen & {"S1", "S2"}

        t0 = time.monotonic()
        assert daemon.stop(signal.SIGINT, timeout=10.0) == 0, daemon.output()[-2000:]
        assert time.monotonic() - t0 < 2.0
        assert "BLAS pinned to 1 thread" in daemon.output()
        rec = read_record(tmp_path / "record.jsonl")
        stages = [t["stage"] for t in rec.ticks]
        assert "S2" in stages and "ARRIVED" in stages
        assert rec.ticks[-1]["stage"] == "ARRIVED"
        for rid in IDS:
            lines = read_lines(recs[rid])
            assert lines, rid
            assert lines[-1]["applied"] == [0.0, 0.0], (rid, lines[-1])

        # 2. the daemon again; killed -9 mid-motion: deadman, then e-stop without a daemon
        daemon = procs.daemon(cfg)
        wait_stage_cli(s, port, "IDLE", 40.0)
        s.put(keys.goal, json.dumps({"x": 8.0, "y": -2.0, "theta_deg": 0.0}))
        t_goal = time.monotonic()

        def moving() -> bool:
            fresh = [w for w in wheels.values() if w[0] > t_goal]
            return len(fresh) == 4 and any(abs(w[1]) + abs(w[2]) > 0.5 for w in fresh)

        wait_for(moving, 20.0, what="the wheels turning")
        t_kill = time.monotonic()
        t_kill_wall = time.time()
        daemon.popen.send_signal(signal.SIGKILL)
        daemon.popen.wait(5)

        def all_stopped() -> bool:
            return all(
                w[0] > t_kill and w[1] == 0.0 and w[2] == 0.0 for w in wheels.values()
            ) and all(states.get(r) is not None and states[r].deadman for r in IDS)

        wait_for(all_stopped, 5.0, what="every wheel at zero with the deadman on")
        # from the drivers' own records: the wheels go to zero after cmd_timeout_ms (300 ms)
        # plus a driver tick; the bound here is generous (a loaded 2-core machine), the figure
        # is printed (pytest -s) for the report
        for rid in IDS:
            lines = read_lines(recs[rid])
            moving_lines = [ln for ln in lines if ln["applied"] != [0.0, 0.0]]
            assert moving_lines and moving_lines[-1]["t"] > t_kill_wall - 1.0, rid
            stop = next(ln for ln in lines if ln["deadman"] and ln["t"] > moving_lines[-1]["t"])
            assert stop["applied"] == [0.0, 0.0]
            delay = stop["t"] - t_kill_wall
            print(f"deadman {rid}: wheels zero {delay * 1e3:.0f} ms after kill -9")
            assert 0.3 - 0.05 <= delay <= 0.3 + 0.02 + 1.0, (rid, delay)

        # e-stop still works with the daemon dead: every driver latches it
        est = zenoh_cli(port, "put", "-k", "fleet/demo/estop", "-v", "stop")
        assert est.returncode == 0, est.stderr
        wait_for(
            lambda: all(states.get(r) is not None and states[r].estopped for r in IDS),
            5.0,
            what="every driver e-stopped",
        )
        for sub in subs:
            sub.undeclare()
    finally:
        s.close()

    # 3. SIGINT: every driver exits 0 within 2 s, then the router
    drivers = [p for p in procs.procs if p.name.startswith("driver")]
    for p in drivers:
        p.popen.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    for p in drivers:
        assert p.wait(timeout=10.0) == 0, p.output()[-2000:]
        print(f"{p.name}: exit 0 {time.monotonic() - t0:.2f} s after SIGINT")
    assert time.monotonic() - t0 < 2.0
    router = next(p for p in procs.procs if p.name == "router")
    assert router.stop(timeout=10.0) == 0
