"""The demo fleet with hardware backends on simulated devices, as users run it.

``fleet-driver --backend can --simulate`` (two CiA 402 drives on a private virtual CAN bus in the
driver process) drives r1 and ``fleet-driver --backend serial --simulate`` (a Husky MCU on a pty
in the driver process) drives r2, both localized by odometry; r3 and r4 are fake drivers. The
daemon brings the formation to the goal.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.conftest import Procs, query_status, read_lines, wait_stage_cli, zenoh_cli
from tests.zenoh_util import client_conf, free_port

BACKENDS = {"r1": ["--backend", "can", "--simulate"], "r2": ["--backend", "serial", "--simulate"]}
SHORT_GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}
DEMO_GOAL = {"x": 12.0, "y": -4.0, "theta_deg": 90.0}  # the paper's experiment (config comment)


def run_to_goal(
    procs: Procs, write_config: Any, tmp: Path, goal: dict[str, float], timeout: float
) -> dict[str, Any]:
    port = free_port()
    cfg = write_config(port)
    procs.router(port)
    for rid in ("r1", "r2", "r3", "r4"):
        procs.driver(cfg, rid, *BACKENDS.get(rid, []), "--record", str(tmp / f"{rid}.jsonl"))
    procs.daemon(cfg)

    def alive() -> None:
        for p in procs.procs:
            assert p.alive(), f"{p.name} exited:\n{p.output()[-3000:]}"

    op = zenoh.open(client_conf(port))
    try:
        wait_stage_cli(op, port, "IDLE", 60.0, alive)
        put = zenoh_cli(port, "put", "-k", "fleet/demo/goal", "-v", json.dumps(goal))
        assert put.returncode == 0, put.stderr
        final = wait_stage_cli(op, port, "ARRIVED", timeout, alive)
    except BaseException:
        print("last status:", json.dumps(query_status(op)))
        for p in procs.procs:
            print(f"--- {p.name}\n{p.output()[-1500:]}")
        raise
    finally:
        op.close()
    for p in reversed(procs.procs):
        p.popen.send_signal(signal.SIGINT)
    for p in procs.procs:  # one SIGINT each: wait, do not signal again
        assert p.popen.wait(timeout=10.0) == 0, f"{p.name}:\n{p.output()[-2000:]}"
    return final


def check_hardware_drivers(tmp: Path) -> None:
    """r1 and r2 moved on their own wheel feedback, without a fault, and stopped at the end."""
    for rid in BACKENDS:
        lines = read_lines(tmp / f"{rid}.jsonl")
        assert lines, rid
        measured = [ln["measured"] for ln in lines if ln.get("measured")]
        assert any(abs(w) > 0.5 for m in measured for w in m), f"{rid} never drove its wheels"
        assert all(ln.get("fault") is None for ln in lines), rid
        assert lines[-1]["sent"] == [0.0, 0.0], (rid, lines[-1])


def test_can_and_serial_simulated_drivers_reach_a_goal(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """r1 on CiA 402 drives and r2 on a Husky MCU (both simulated) reach a goal 2 m away."""
    final = run_to_goal(procs, write_config, tmp_path, SHORT_GOAL, 90.0)
    assert final["goal"] == SHORT_GOAL
    assert final["distance_to_goal"] <= 0.05 + 1e-9
    assert abs(final["heading_deg"]) <= 2.0
    assert final["formation_error_max"] < 0.05
    check_hardware_drivers(tmp_path)


@pytest.mark.slow
def test_full_demo_with_can_and_serial_simulated_drivers(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """The paper's run (to (12, -4, 90 deg) past two obstacles) with r1 on CAN, r2 on serial."""
    final = run_to_goal(procs, write_config, tmp_path, DEMO_GOAL, 400.0)
    assert final["distance_to_goal"] <= 0.05 + 1e-9
    assert abs(final["heading_deg"] - 90.0) <= 2.0
    check_hardware_drivers(tmp_path)
