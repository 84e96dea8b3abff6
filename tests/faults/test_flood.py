"""An e-stop under a flood (issue 11, point 8).

While a stranger floods the robots' ``pose`` and ``obstacles`` keys at 5000 messages/s (valid
looking poses, 5000-digit integers, big arrays, garbage), a put on ``estop`` reaches every
driver within 100 ms: the drivers subscribe to it themselves, on their own sessions, and the
daemon parses the flood outside its locks. Every flooded sample is dropped and counted; none
makes a Zenoh callback raise (``callback_errors`` stays 0).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable

import pytest
import zenoh

from tests.faults.conftest import RUN_S, SHORT_GOAL, Fleet, is_zero
from tests.zenoh_util import client_conf

# The e-stop latency under a flood is a timing figure: measured alone, after the parallel phase.
pytestmark = pytest.mark.serial

RATE = 5000.0
"""Flood rate [messages/s]."""
ESTOP_LATENCY_S = 0.1
"""The e-stop must reach every driver within this [s]."""


def flood_payloads() -> list[bytes]:
    """A mix of hostile payloads, cycled through."""
    big = "9" * 5000
    return [
        f'{{"t": {big}, "seq": 1, "x": 0, "y": 0, "theta": 0}}'.encode(),
        json.dumps({"t": time.time() + 3600, "seq": 1, "x": 50.0, "y": 0.0, "theta": 0.0}).encode(),
        json.dumps({"t": 1.0, "seq": 1, "points": [[0.5, 0.5]] * 5000}).encode(),
        b'{"t": 1, "seq": 1, "points": ' + b"[" * 20000 + b"]" * 20000 + b"}",
        b"\xff\xfe garbage",
    ]


def test_estop_reaches_every_driver_within_100_ms_under_a_flood(
    make_fleet: Callable[..., Fleet],
) -> None:
    """5000 msg/s on pose/obstacles keys; the e-stop's latency at every driver <= 100 ms."""
    fleet = make_fleet()
    fleet.start()
    fleet.put(fleet.keys.goal, json.dumps(SHORT_GOAL))
    fleet.wait_stage(("S1", "S2"), RUN_S)
    fleet.wait_all_moving(RUN_S)
    ids = fleet.cfg.robot_ids()
    keys = [fleet.keys.pose(r) for r in ids] + [fleet.keys.obstacles(r) for r in ids]
    payloads = flood_payloads()
    stop = threading.Event()
    sent = [0]

    def flood() -> None:
        with zenoh.open(client_conf(fleet.port)) as s:
            pubs = [s.declare_publisher(k) for k in keys]
            t0 = time.monotonic()
            while not stop.is_set():
                due = int((time.monotonic() - t0) * RATE)
                while sent[0] < due:
                    k = sent[0]
                    pubs[k % len(pubs)].put(payloads[k % len(payloads)])
                    sent[0] += 1
                time.sleep(0.002)

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        time.sleep(2.0)  # the flood is on
        t_put = time.time()
        fleet.put(fleet.keys.estop, b"")
        time.sleep(1.0)
    finally:
        stop.set()
        th.join(10.0)
    rate = sent[0] / 3.0
    assert rate > 0.8 * RATE, f"the flood ran at {rate:.0f} msg/s only"
    latency = {}
    for rid in ids:
        lines = fleet.driver_lines(rid)
        est = [ln for ln in lines if ln["event"] == "estop" and ln["t"] >= t_put - 0.05]
        assert est, (rid, "no e-stop in the driver's record")
        latency[rid] = est[0]["t"] - t_put
        after = [ln for ln in lines if ln["event"] == "tick" and ln["t"] > est[0]["t"] + 0.05]
        assert after and all(is_zero(ln["applied"]) for ln in after), rid
    ms = {r: round(v * 1e3, 1) for r, v in latency.items()}
    print(f"e-stop latency under a {rate:.0f} msg/s flood [ms]: {ms}")
    assert max(latency.values()) <= ESTOP_LATENCY_S, latency
    st = fleet.wait_stage("STOPPED", 30.0)
    assert st["counters"]["callback_errors"] == 0, st["counters"]
    invalid = sum(r["dropped"].get("invalid", 0) for r in st["robots"].values())
    assert invalid > 1000, st["robots"]
