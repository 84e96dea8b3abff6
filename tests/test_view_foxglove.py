"""`fleetd run --foxglove`: a plain WebSocket client (the Foxglove protocol, written from its spec).

A real router, four fake drivers (one ``fleet-driver --all`` process) and the daemon as
processes over loopback Zenoh; the client is ``websockets`` on the subprotocol
``foxglove.sdk.v1``: it reads the advertisements, subscribes, decodes the binary Message Data
frames, and calls the ``estop`` service with a binary Service Call Request (opcode 0x02: service
id, call id, encoding length, encoding, payload; all little-endian). A client publishes with a
JSON ``advertise`` of its channel, then binary Client Message Data frames (opcode 0x01: channel
id, payload).

``--foxglove-operator`` is also checked with Foxglove's own client library,
``@foxglove/ws-protocol`` run by node (``tests/js``; ``npm ci --prefix tests/js``, which
``.ci/run`` does); those checks are skipped, with the reason, where node or the package is
missing.
"""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from fleetd.runtime.record import read_record
from tests.conftest import ROOT, Procs, child_env, wait_for
from tests.zenoh_util import client_conf, free_port

pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
websockets = pytest.importorskip("websockets", reason="websockets (dev extra) is not installed")

IDS = ["r1", "r2", "r3", "r4"]
SUBPROTOCOL = "foxglove.sdk.v1"
JS = ROOT / "tests" / "js"
GOAL_CHANNEL = {"id": 1, "topic": "/fleet/goal", "encoding": "json", "schemaName": "fleetd.Goal"}
"""The client channel of a goal (``--foxglove-operator``)."""
WINDOW_S = 4.0  # how long the client counts ticks [s]


async def _session(ws_port: int) -> dict[str, Any]:
    """Subscribe to telemetry, status and scene for WINDOW_S, then call the estop service."""
    out: dict[str, Any] = {"telemetry": [], "status": [], "scene": 0, "adv": {}}
    async with websockets.connect(
        f"ws://127.0.0.1:{ws_port}", subprotocols=[SUBPROTOCOL], max_size=None
    ) as ws:
        out["subprotocol"] = ws.subprotocol
        channels: dict[str, dict[str, Any]] = {}
        services: dict[str, dict[str, Any]] = {}
        info: dict[str, Any] = {}
        deadline = time.monotonic() + 20.0
        want = {"/fleet/scene", "/fleet/telemetry", "/fleet/status", "/tf", "/fleet/log"}
        while not (want <= set(channels) and "estop" in services and info):
            assert time.monotonic() < deadline, f"advertised: {sorted(channels)}, {services}"
            msg = await asyncio.wait_for(ws.recv(), 20.0)
            if isinstance(msg, bytes):
                continue
            data = json.loads(msg)
            if data["op"] == "serverInfo":
                info = data
            elif data["op"] == "advertise":
                channels.update({c["topic"]: c for c in data["channels"]})
            elif data["op"] == "advertiseServices":
                services.update({s["name"]: s for s in data["services"]})
        out["info"], out["adv"], out["services"] = info, channels, services
        subs = {1: "/fleet/telemetry", 2: "/fleet/status", 3: "/fleet/scene"}
        await ws.send(json.dumps({
            "op": "subscribe",
            "subscriptions": [{"id": k, "channelId": channels[t]["id"]} for k, t in subs.items()],
        }))
        end = time.monotonic() + WINDOW_S
        while time.monotonic() < end:
            msg = await asyncio.wait_for(ws.recv(), 10.0)
            if not isinstance(msg, bytes) or msg[0] != 0x01:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
            payload = msg[13:]
            if subs[sub_id] == "/fleet/telemetry":
                out["telemetry"].append((log_time, json.loads(payload)))
            elif subs[sub_id] == "/fleet/status":
                out["status"].append((log_time, json.loads(payload)))
            else:
                out["scene"] += 1
        # no client publish offered: a client's goal changes nothing (checked by the caller)
        await ws.send(json.dumps({"op": "advertise", "channels": [GOAL_CHANNEL]}))
        await ws.send(struct.pack("<BI", 0x01, 1) + json.dumps({"x": 5.0, "y": -2.0}).encode())
        # the e-stop service: binary Service Call Request
        sid, call_id, enc, req = services["estop"]["id"], 42, b"json", b"{}"
        await ws.send(struct.pack("<BIII", 0x02, sid, call_id, len(enc)) + enc + req)
        deadline = time.monotonic() + 20.0
        while "response" not in out:
            assert time.monotonic() < deadline, "no service call response"
            msg = await asyncio.wait_for(ws.recv(), 20.0)
            if isinstance(msg, bytes) and msg[0] == 0x03:
                r_sid, r_call, r_len = struct.unpack_from("<III", msg, 1)
                encoding = msg[13 : 13 + r_len].decode()
                out["response"] = (r_sid, r_call, encoding, json.loads(msg[13 + r_len :]))
            elif isinstance(msg, str) and json.loads(msg)["op"] == "serviceCallFailure":
                pytest.fail(f"service call failed: {msg}")
    return out


def test_live_client_sees_the_channels_the_ticks_and_stops_the_fleet(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """Channels advertised, >= 80% of the ticks received, poses as in the status, e-stop works."""
    port, ws_port = free_port(), free_port()
    cfg = write_config(port)
    procs.router(port)
    procs.drivers(cfg)  # the four robots' fake drivers, one process
    daemon = procs.daemon(cfg, "--foxglove", f"127.0.0.1:{ws_port}")
    session = zenoh.open(client_conf(port))
    estops: list[bytes] = []
    status: dict[str, Any] = {}
    try:
        session.declare_subscriber("fleet/demo/estop", lambda s: estops.append(
            s.payload.to_bytes()))
        session.declare_subscriber("fleet/demo/status", lambda s: status.update(
            json.loads(s.payload.to_bytes())))
        wait_for(lambda: status.get("stage") == "IDLE" or not daemon.alive(), 40.0,
                 interval=0.2, what="the fleet IDLE with every robot fresh")
        assert daemon.alive(), daemon.output()[-2000:]
        out = asyncio.run(_session(ws_port))

        assert out["subprotocol"] == SUBPROTOCOL
        assert "services" in out["info"]["capabilities"]
        assert "clientPublish" not in out["info"]["capabilities"]  # no --foxglove-operator
        assert set(out["services"]) == {"estop"}
        tel = out["adv"]["/fleet/telemetry"]
        assert tel["encoding"] == "json" and tel["schemaName"] == "fleetd.Telemetry"
        assert json.loads(tel["schema"])["title"] == "fleetd.Telemetry"
        assert out["adv"]["/fleet/scene"]["schemaName"] == "foxglove.SceneUpdate"
        # at least 80% of the ticks of the window, in order
        ticks = [line["tick"] for _t, line in out["telemetry"]]
        assert ticks == sorted(ticks)
        span = ticks[-1] - ticks[0] + 1
        assert span >= 0.5 * WINDOW_S * 50, span
        assert len(set(ticks)) >= 0.8 * span, (len(set(ticks)), span)
        assert out["scene"] >= 0.5 * WINDOW_S * 10
        # poses: the status built at a tick shows the poses of that tick's telemetry line
        lines = dict(out["telemetry"])
        matched = 0
        for t, st in out["status"]:
            if t not in lines:
                continue
            poses = lines[t]["poses"]
            for i, rid in enumerate(IDS):
                x, y, th_deg = st["robots"][rid]["pose"]
                assert (x, y) == pytest.approx(poses[i][:2], abs=1e-9)
                assert math.radians(th_deg) == pytest.approx(poses[i][2], abs=1e-9)
            matched += 1
        assert matched >= 0.5 * WINDOW_S * 5, matched
        # the estop service: a put on the fleet's estop key, then STOPPED
        r_sid, r_call, encoding, body = out["response"]
        assert (r_sid, r_call, encoding) == (out["services"]["estop"]["id"], 42, "json")
        assert body == {"ok": True, "key": "fleet/demo/estop"}
        wait_for(lambda: estops, 10.0, what="the put on fleet/demo/estop")
        wait_for(lambda: status.get("stage") == "STOPPED" and status.get("estop"), 10.0,
                 what="the fleet STOPPED")
        assert status["counters"]["estops"] >= 1
        # the goal published before the e-stop changed nothing
        seq = status["seq"]
        wait_for(lambda: status["seq"] > seq + 1, 10.0, what="two statuses more")
        assert status["goal"] is None and status["counters"]["goals"] == 0
        assert status["counters"]["rejected_goals"] == 0
        # Foxglove's own client does no better
        if _js_client() is None:
            n = status["counters"]["estops"]
            res = _node_goal(ws_port, {"x": 5.0, "y": -2.0, "theta_deg": 0.0}, barrier=True)
            assert "clientPublish" not in res["serverInfo"]["capabilities"]
            assert res["estop"] == {"ok": True, "key": "fleet/demo/estop"}
            wait_for(lambda: status["counters"]["estops"] > n, 10.0,
                     what="the node client's e-stop, after its goal")
            seq = status["seq"]
            wait_for(lambda: status["seq"] > seq + 1, 10.0, what="two statuses more")
            assert status["goal"] is None and status["counters"]["goals"] == 0
    finally:
        session.close()
    assert daemon.stop() == 0, daemon.output()[-2000:]


def _js_client() -> str | None:
    """Why Foxglove's own client cannot run here, or None when it can."""
    if shutil.which("node") is None:
        return "node is not installed"
    if not (JS / "node_modules" / "@foxglove" / "ws-protocol").exists():
        return "@foxglove/ws-protocol is not installed (npm ci --prefix tests/js)"
    return None


def _node_goal(ws_port: int, goal: Any, barrier: bool) -> dict[str, Any]:
    """Publish ``goal`` on /fleet/goal with @foxglove/ws-protocol; its events by name."""
    args = ["node", str(JS / "foxglove_goal.js"), f"ws://127.0.0.1:{ws_port}", json.dumps(goal)]
    res = subprocess.run([*args, *(["estop"] if barrier else [])], capture_output=True,
                         text=True, timeout=60, cwd=ROOT)
    events: dict[str, Any] = {}
    for line in res.stdout.splitlines():
        events.update(json.loads(line))
    assert res.returncode == 0 and "error" not in events, res.stdout + res.stderr
    return events


async def _operator_session(ws_port: int, bad_goal: dict[str, Any]) -> dict[str, Any]:
    """With --foxglove-operator: read the offer; publish a bad goal; call cancel, resume, confirm.

    Also subscribes to /fleet/log and returns its raw messages.
    """
    out: dict[str, Any] = {"log": [], "responses": {}}
    async with websockets.connect(
        f"ws://127.0.0.1:{ws_port}", subprotocols=[SUBPROTOCOL], max_size=None
    ) as ws:
        channels: dict[str, dict[str, Any]] = {}
        services: dict[str, dict[str, Any]] = {}
        info: dict[str, Any] = {}
        deadline = time.monotonic() + 20.0
        while not ("/fleet/log" in channels and len(services) == 4 and info):
            assert time.monotonic() < deadline, f"advertised: {sorted(channels)}, {services}"
            msg = await asyncio.wait_for(ws.recv(), 20.0)
            if isinstance(msg, bytes):
                continue
            data = json.loads(msg)
            if data["op"] == "serverInfo":
                info = data
            elif data["op"] == "advertise":
                channels.update({c["topic"]: c for c in data["channels"]})
            elif data["op"] == "advertiseServices":
                services.update({s["name"]: s for s in data["services"]})
        out["info"], out["services"] = info, services
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 9, "channelId": channels["/fleet/log"]["id"]}]}))
        wrong = {**GOAL_CHANNEL, "id": 2, "schemaName": "geometry_msgs/PoseStamped"}
        await ws.send(json.dumps({"op": "advertise", "channels": [GOAL_CHANNEL, wrong]}))
        await ws.send(struct.pack("<BI", 0x01, 2) + json.dumps({"x": 3.0, "y": 0.0}).encode())
        await ws.send(struct.pack("<BI", 0x01, 1) + json.dumps(bad_goal).encode())
        for call_id, name in enumerate(("cancel", "resume", "confirm"), 100):
            sid = services[name]["id"]
            await ws.send(struct.pack("<BIII", 0x02, sid, call_id, 4) + b"json{}")
            while name not in out["responses"]:
                msg = await asyncio.wait_for(ws.recv(), 20.0)
                if isinstance(msg, bytes) and msg[0] == 0x03:
                    _sid, r_call, r_len = struct.unpack_from("<III", msg, 1)
                    assert r_call == call_id
                    out["responses"][name] = json.loads(msg[13 + r_len :])
                elif isinstance(msg, bytes) and msg[0] == 0x01:
                    out["log"].append(msg[13:])
                elif isinstance(msg, str) and json.loads(msg)["op"] == "serviceCallFailure":
                    pytest.fail(f"service call failed: {msg}")
        end = time.monotonic() + 2.0  # the last lines of /fleet/log
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            if isinstance(msg, bytes) and msg[0] == 0x01:
                out["log"].append(msg[13:])
    return out


def test_foxglove_operator_takes_goals_and_offers_cancel_resume_confirm(
    procs: Procs, write_config: Any
) -> None:
    """--foxglove-operator: a client's /fleet/goal goal moves the fleet; services act; logged.

    Foxglove's own client publishes the goal; a bad one is rejected as a put would be.
    """
    why = _js_client()
    port, ws_port = free_port(), free_port()
    cfg = write_config(port)
    procs.router(port)
    procs.drivers(cfg)  # the four robots' fake drivers, one process
    daemon = procs.daemon(cfg, "--foxglove", f"127.0.0.1:{ws_port}", "--foxglove-operator")
    session = zenoh.open(client_conf(port))
    status: dict[str, Any] = {}
    try:
        session.declare_subscriber("fleet/demo/status", lambda s: status.update(
            json.loads(s.payload.to_bytes())))
        wait_for(lambda: status.get("stage") == "IDLE" or not daemon.alive(), 40.0,
                 interval=0.2, what="the fleet IDLE")
        assert daemon.alive(), daemon.output()[-2000:]
        start = list(status["centroid"])
        goal = {"x": 5.0, "y": -2.0, "theta_deg": 0.0}
        if why is None:  # Foxglove's own client library moves the fleet
            res = _node_goal(ws_port, goal, barrier=False)
            assert "clientPublish" in res["serverInfo"]["capabilities"]
        else:  # the plain client, as a fallback
            async def publish() -> None:
                async with websockets.connect(f"ws://127.0.0.1:{ws_port}",
                                              subprotocols=[SUBPROTOCOL]) as ws:
                    await ws.send(json.dumps({"op": "advertise", "channels": [GOAL_CHANNEL]}))
                    await ws.send(struct.pack("<BI", 0x01, 1) + json.dumps(goal).encode())

            asyncio.run(publish())
        wait_for(lambda: status.get("goal") == goal, 20.0, what="the client's goal taken")
        wait_for(lambda: math.dist(status["centroid"], start) > 0.3, 60.0, interval=0.2,
                 what="the fleet moving to the client's goal")
        counts = dict(status["counters"])
        out = asyncio.run(_operator_session(ws_port, {"x": 100.0, "y": 0.0}))
        assert {"clientPublish", "services"} <= set(out["info"]["capabilities"])
        assert set(out["services"]) == {"estop", "cancel", "resume", "confirm"}
        assert out["responses"]["cancel"] == {"ok": True, "key": "fleet/demo/goal"}
        assert out["responses"]["resume"] == {"ok": True, "key": "fleet/demo/resume"}
        assert out["responses"]["confirm"] == {"ok": True, "key": "fleet/demo/confirm"}
        wait_for(lambda: status["counters"]["confirms"] > counts["confirms"], 10.0,
                 what="the confirm counted")
        c = status["counters"]
        assert status["goal"] is None and c["cancels"] == counts["cancels"] + 1
        assert c["resumes"] == counts["resumes"] + 1
        # the bad goal: rejected exactly as a put on the goal key; the wrong schema: ignored
        assert c["rejected_goals"] == counts["rejected_goals"] + 1
        assert "outside the workspace" in status["last_rejected"]["reason"]
        assert c["goals"] == counts["goals"]
        logs = b"\n".join(out["log"])
        for line in (b"cancel by foxglove client", b"resume by foxglove client",
                     b"confirm by foxglove client", b"goal (100, 0, 0 deg) by foxglove client",
                     b"goal rejected: goal (100, 0) is outside the workspace"):
            assert line in logs, logs
    finally:
        session.close()
    assert daemon.stop() == 0, daemon.output()[-2000:]
    assert "advertised '/fleet/goal' (encoding 'json', schema 'geometry_msgs/PoseStamped')" in (
        daemon.output()
    )


@pytest.mark.slow  # 15 s; fleetd run --foxglove is tested above, MCAP records in test_record_mcap
def test_demo_records_mcap_and_serves_foxglove(tmp_path: Path) -> None:
    """`fleetd demo --record run.mcap --foxglove --foxglove-operator`: serves, records, ARRIVED."""
    ws_port, out = free_port(), tmp_path / "demo"
    rec = tmp_path / "run.mcap"
    rec.write_bytes(b"an earlier run")  # kept: the demo records to run-1.mcap
    res = subprocess.run(
        [sys.executable, "-m", "fleetd", "demo", "--goal", "4", "-2", "0", "--timeout", "90",
         "--out", str(out), "--no-plots", "--record", str(rec), "--foxglove",
         f"127.0.0.1:{ws_port}", "--foxglove-operator"],
        cwd=ROOT, capture_output=True, text=True, timeout=180, env=child_env(),
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert rec.read_bytes() == b"an earlier run"
    back = read_record(tmp_path / "run-1.mcap")
    assert not back.torn and back.header["source"] == "daemon"
    assert back.ticks[-1]["stage"] in ("ARRIVED", "STOPPED")
    assert any(t["stage"] == "ARRIVED" for t in back.ticks)
    daemon_log = (out / "daemon.log").read_text()
    assert f"Foxglove server on ws://127.0.0.1:{ws_port}" in daemon_log
    assert "Foxglove clients may publish goals on /fleet/goal" in daemon_log  # the demo's flag
    assert "run-1.mcap" in res.stdout


def test_foxglove_operator_without_foxglove_is_bad_input(tmp_path: Path) -> None:
    """`--foxglove-operator` alone (run and demo): exit 2 with the reason, nothing started."""
    cfg = str(ROOT / "config" / "square4.yaml")
    for cmd in (["run", "--config", cfg], ["demo", "--config", cfg, "--out", str(tmp_path)]):
        res = subprocess.run(
            [sys.executable, "-m", "fleetd", *cmd, "--foxglove-operator"],
            cwd=ROOT, capture_output=True, text=True, timeout=60, env=child_env(),
        )
        assert res.returncode == 2, res.stdout + res.stderr
        assert "--foxglove-operator needs --foxglove [HOST:]PORT" in res.stderr
    assert not (tmp_path / "daemon.log").exists()


def test_the_operators_client_channels_are_bounded_and_checked() -> None:
    """Only /fleet/goal (json, fleetd.Goal) channels are held, at most max_channels of them."""
    from types import SimpleNamespace as NS

    from fleetd.view.foxglove import FoxgloveOperator

    puts: list[tuple[str, bytes, bytes]] = []
    op = FoxgloveOperator(lambda leaf, p, a: puts.append((leaf, p, a)) or f"fleet/demo/{leaf}",
                          max_channels=4)

    def chan(cid: int, topic: str = "/fleet/goal", enc: str = "json",
             name: str = "fleetd.Goal") -> NS:
        return NS(id=cid, topic=topic, encoding=enc, schema_name=name)

    client = NS(id=7)
    for bad in (chan(1, topic="/goal"), chan(2, enc="protobuf"), chan(3, name="x.Goal")):
        op.on_client_advertise(client, bad)
        op.on_message_data(client, bad.id, b'{"x": 1, "y": 1}')
    assert puts == [] and op.ignored == 6
    for cid in range(10, 20):  # ten goal channels: the six oldest are dropped
        op.on_client_advertise(client, chan(cid))
    op.on_message_data(client, 10, b'{"x": 1, "y": 1}')
    assert puts == []
    op.on_message_data(client, 19, b'{"x": 1, "y": 1}')
    assert puts == [("goal", b'{"x": 1, "y": 1}', b'{"via":"foxglove","client":7}')]
    op.on_client_unadvertise(client, 19)
    op.on_message_data(client, 19, b'{"x": 2, "y": 2}')
    op.on_message_data(NS(id=8), 18, b'{"x": 2, "y": 2}')  # another client's channel id
    assert len(puts) == 1 and op.goals == 1
