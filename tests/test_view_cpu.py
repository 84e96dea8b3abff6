"""CPU budget of the record and the live view (slow: ``pytest -m slow tests/test_view_cpu.py``).

The daemon's CPU time (``/proc/<pid>/stat`` utime + stime) over a window of wall time, beside a
router and four fake drivers (one ``fleet-driver --all`` process), idle fleet at 50 Hz: plain,
with a JSON-lines record, with an MCAP record, and with the Foxglove server and one subscribed
WebSocket client. CPU time of the one process is what is compared, so other load on the machine
matters little.
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.conftest import Procs, wait_for
from tests.zenoh_util import client_conf, free_port

WINDOW_S = 12.0
MCAP_BUDGET = 0.06
"""Most CPU an MCAP record may add to the daemon [share of one core]."""
LIVE_BUDGET = 0.10
"""Most CPU the Foxglove server with one client subscribed to everything may add."""


def cpu_s(pid: int) -> float:
    """CPU time (user + system) of a process [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _client(port: int, stop: threading.Event, counts: dict[str, int]) -> None:
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None) as ws:
        chans: dict[int, str] = {}
        subscribed = False
        while not stop.is_set():
            try:
                msg = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                data = json.loads(msg)
                if data["op"] == "advertise":
                    chans.update({c["id"]: c["topic"] for c in data["channels"]})
                    if len(chans) >= 5 and not subscribed:
                        subscribed = True
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": k, "channelId": k} for k in chans]}))
            else:
                counts[chans.get(int.from_bytes(msg[1:5], "little"), "?")] += 1


def measure(procs: Procs, cfg: Path, port: int, extra: list[str], ws_port: int | None) -> dict:
    """Start the daemon with ``extra``, wait for IDLE, return its CPU share over WINDOW_S."""
    daemon = procs.daemon(cfg, *extra)
    session = zenoh.open(client_conf(port))
    status: dict[str, Any] = {}
    counts: dict[str, int] = {}
    stop = threading.Event()
    th = None
    try:
        session.declare_subscriber("fleet/demo/status", lambda s: status.update(
            json.loads(s.payload.to_bytes())))
        wait_for(lambda: status.get("stage") == "IDLE" or not daemon.alive(), 40.0,
                 interval=0.2, what="IDLE")
        assert daemon.alive(), daemon.output()[-2000:]
        if ws_port is not None:
            counts.update({t: 0 for t in ("/fleet/scene", "/tf", "/fleet/telemetry",
                                          "/fleet/status", "/fleet/log", "?")})
            th = threading.Thread(target=lambda: asyncio.run(_client(ws_port, stop, counts)),
                                  daemon=True)
            th.start()
            wait_for(lambda: counts["/fleet/telemetry"] > 0, 20.0, what="the client's data")
        time.sleep(2.0)
        c0, w0 = cpu_s(daemon.popen.pid), time.monotonic()
        n0 = dict(counts)
        ticks0 = status["loop"]["ticks"]
        time.sleep(WINDOW_S)
        c1, w1 = cpu_s(daemon.popen.pid), time.monotonic()
        ticks1 = status["loop"]["ticks"]
        rates = {t: (counts[t] - n0[t]) / (w1 - w0) for t in counts}
        late = status["loop"]["late_ticks"]
    finally:
        stop.set()
        if th is not None:
            th.join(5.0)
        session.close()
    assert daemon.stop() == 0, daemon.output()[-2000:]
    procs.procs.remove(daemon)
    ticks = max(1, ticks1 - ticks0)
    return {
        "cpu": (c1 - c0) / (w1 - w0),
        "cpu_at_50hz": (c1 - c0) / ticks * 50.0,  # per tick: skipped ticks do not flatter it
        "tick_us": (c1 - c0) / ticks * 1e6,
        "tick_hz": ticks / (w1 - w0),
        "rates": rates,
        "late": late,
    }


@pytest.mark.slow
def test_cpu_budget_of_the_record_and_the_live_view(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """MCAP adds at most MCAP_BUDGET of a core, the server with a client at most LIVE_BUDGET."""
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    port = free_port()
    cfg = write_config(port)
    procs.router(port)
    procs.drivers(cfg)  # the four robots' fake drivers, one process
    ws_port = free_port()
    measure(procs, cfg, port, [], None)  # warm-up: the drivers' start is over
    runs = {
        "plain": measure(procs, cfg, port, [], None),
        "jsonl": measure(procs, cfg, port, ["--record", str(tmp_path / "r.jsonl")], None),
        "mcap": measure(procs, cfg, port, ["--record", str(tmp_path / "r.mcap")], None),
        "live": measure(procs, cfg, port, ["--foxglove", f"127.0.0.1:{ws_port}"], ws_port),
    }
    print(json.dumps(runs, indent=1))  # the figures for docs/view.md
    base = runs["plain"]["cpu_at_50hz"]
    assert runs["mcap"]["cpu_at_50hz"] - base <= MCAP_BUDGET, runs
    assert runs["live"]["cpu_at_50hz"] - base <= LIVE_BUDGET, runs
    assert runs["live"]["rates"]["/fleet/telemetry"] >= 0.8 * runs["live"]["tick_hz"], runs
