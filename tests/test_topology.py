"""Across machines: the fleet PC's router plus a robot-side router, on loopback (issue 15).

The documented topology (docs/runtime.md, "Routers"): ``fleetd router`` on the fleet PC, a router
on the robot side (``fleetd router --connect <fleet PC>``, or rmw_zenohd), the daemon on the
first, the drivers on the second. Here both routers run on 127.0.0.1 on two ports, as real
processes, and the four robots' drivers run in one ``fleet-driver --all`` process (each robot's
driver with its own deadman and liveliness token, on one session). When the link between the
routers drops (the robot-side router killed), the daemon holds and every driver's deadman stops
its wheels; when the router is back, the drivers reconnect and the fleet re-forms and arrives.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from typing import Any

import yaml
import zenoh

from tests.conftest import Procs, config_data, read_lines, wait_for
from tests.zenoh_util import client_conf, endpoint, free_port

GOAL = {"x": 7.0, "y": -2.0, "theta_deg": 0.0}


def status(op: zenoh.Session) -> dict[str, Any] | None:
    for reply in op.get("fleet/demo/status", timeout=2.0):
        if reply.ok is not None:
            return dict(json.loads(reply.ok.payload.to_bytes()))
    return None


def wait_status(op: zenoh.Session, pred: Any, timeout: float, what: str) -> dict[str, Any]:
    return wait_for(lambda: (st := status(op)) is not None and pred(st) and st, timeout, 0.1, what)


def test_fleet_across_two_routers_holds_and_stops_when_the_link_drops_then_recovers(
    procs: Procs, tmp_path: Path
) -> None:
    """Kill the robot-side router mid-motion: daemon HOLD, wheels zero; restart: ARRIVED."""
    pc, robot = free_port(), free_port()
    pc_cfg = tmp_path / "fleet-pc.yaml"
    pc_cfg.write_text(yaml.safe_dump(config_data(pc)))
    robot_data = config_data(robot)
    robot_cfg = tmp_path / "robot.yaml"
    robot_cfg.write_text(yaml.safe_dump(robot_data))
    procs.router(pc)
    side = procs.router(robot, None, "--connect", endpoint(pc))
    ids = [r["id"] for r in robot_data["robots"]]
    recs = {r: tmp_path / f"driver-{r}.jsonl" for r in ids}
    # every robot's fake driver in one process (--record: driver-<id>.jsonl per robot)
    procs.drivers(robot_cfg, "--record", str(tmp_path / "driver-{robot}.jsonl"))
    procs.daemon(pc_cfg)
    op = zenoh.open(client_conf(pc))
    try:
        wait_status(op, lambda s: s["stage"] == "IDLE", 60.0, "IDLE across the two routers")
        op.put("fleet/demo/goal", json.dumps(GOAL))
        wait_status(op, lambda s: s["stage"] == "S2", 60.0, "the fleet moving (S2)")
        time.sleep(1.0)
        t_cut = time.time()
        side.popen.send_signal(signal.SIGKILL)  # the link between the routers drops
        side.popen.wait(10.0)
        st = wait_status(op, lambda s: s["stage"] == "HOLD", 10.0, "HOLD after the link drop")
        assert "robot" in st["reason"], st["reason"]
        time.sleep(1.0)
        for r in ids:  # deadman: zero within cmd_timeout_ms + a tick of the last command
            ticks = [ln for ln in read_lines(recs[r]) if ln["event"] == "tick"]
            late = [ln for ln in ticks if ln["t"] > t_cut + 0.3 + 0.1]
            assert late and all(ln["sent"] == [0, 0] for ln in late), r
        procs.router(robot, None, "--connect", endpoint(pc))  # the link is back
        wait_status(op, lambda s: s["stage"] == "ARRIVED", 120.0, "ARRIVED after the link is back")
    finally:
        op.close()
