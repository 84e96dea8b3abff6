"""The live view's channels: names, schemas, the scene builder, the layout, the CLI options."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.errors import ConfigError
from fleetd.runtime import channels as C
from fleetd.runtime import keys as K
from fleetd.runtime.daemon import Daemon
from tests.conftest import ROOT, Loopback, child_env, wait_for

CONFIG = load_config(ROOT / "config" / "square4.yaml")
LAYOUT = ROOT / "config" / "foxglove" / "fleetd-layout.json"


def test_topic_names_frames_and_schema_titles_are_the_contract() -> None:
    """The names the issue and the docs promise, spelled exactly."""
    assert C.TOPICS == ("/fleet/scene", "/tf", "/fleet/telemetry", "/fleet/status", "/fleet/log")
    assert C.MAP_FRAME == "map" and C.robot_frame("r1") == "r1"
    assert C.TELEMETRY_SCHEMA["title"] == "fleetd.Telemetry" == C.TELEMETRY_TITLE
    assert C.STATUS_SCHEMA["title"] == "fleetd.Status"
    assert C.ESTOP_SERVICE == "estop"
    json.dumps(C.TELEMETRY_SCHEMA)  # plain JSON


def test_the_telemetry_schema_describes_every_field_the_daemon_and_sim_write(
    loopback: Loopback, tmp_path: Path
) -> None:
    """Every key of a daemon tick line and of a simulator record line is a schema property."""
    from fleetd.runtime.record import read_record
    from fleetd.sim import simulate

    props = set(C.TELEMETRY_SCHEMA["properties"])
    s = loopback.client()
    d = Daemon(CONFIG, s)
    try:
        line = d.tick()
    finally:
        d.close()
        s.close()
    assert set(line) - props == set()
    simulate(CONFIG, (4.0, -2.0, 0.0), duration=0.2, record=tmp_path / "r.jsonl",
             latency_ms=20.0)
    sim_keys = set().union(*(set(t) for t in read_record(tmp_path / "r.jsonl").ticks))
    assert sim_keys - props == set()
    for name, spec in C.TELEMETRY_SCHEMA["properties"].items():
        assert spec.get("description"), name


def test_scene_builder_draws_what_it_is_given() -> None:
    """Robots without a pose are left out; the safety contours lie at the safety distances."""
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from fleetd.geometry import Polygon, closest_many
    from fleetd.view.scene import SceneBuilder, contour, edge_color

    b = SceneBuilder(CONFIG)
    poses = CONFIG.start_poses().tolist()
    partial = {"t": 0.0, "stage": "HOLD", "poses": [poses[0], [None, None, None], *poses[2:]]}
    assert b.transforms({"poses": None}, 0.0) is None
    tfs = decode(b.transforms(partial, 0.0))
    assert [tf.child_frame_id for tf in tfs.transforms] == ["r1", "r3", "r4"]
    scene = decode(b.scene(partial, 0.0, sensed=np.array([[1.0, 2.0], [3.0, 4.0]])))
    ids = [e.id for e in scene.entities]
    assert sorted(i for i in ids if i.startswith("robot/")) == ["robot/r1", "robot/r3", "robot/r4"]
    assert "formation" not in ids  # no edges without every robot
    (sensed,) = [e for e in scene.entities if e.id == "sensed"]
    assert [(p.pose.position.x, p.pose.position.y) for p in sensed.spheres] == [(1, 2), (3, 4)]
    obstacles = [e for e in scene.entities if e.id.startswith("obstacle/")]
    assert len(obstacles) == 2 and all(len(e.lines) == 2 for e in obstacles)  # 2 contours each
    poly = Polygon(((0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)))
    pts = contour(poly, 0.4)
    d = np.linalg.norm(closest_many(poly, pts) - pts, axis=1)
    np.testing.assert_allclose(d, 0.4, atol=1e-6)
    red, green = decode(edge_color(0.5)), decode(edge_color(0.0))
    assert (red.r, red.g) == (1.0, 0.0) and (green.r, green.g) == (0.0, 1.0)


def test_scene_draws_the_job_targets_and_the_assignment() -> None:
    """A line with job_targets: one disc per robot at its target, one line from its offset point.

    Without job_targets (or with a robot's pose missing) there is no job entity.
    """
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from fleetd.team import FleetGeometry
    from fleetd.view.scene import SceneBuilder

    b = SceneBuilder(CONFIG)
    poses = CONFIG.start_poses()
    targets = (poses[:, :2] + np.array([[1.0, 2.0]])).tolist()
    line = {"t": 0.0, "stage": "ASSEMBLE", "poses": poses.tolist(), "job_targets": targets}
    (job,) = [e for e in decode(b.scene(line, 0.0)).entities if e.id == "job"]
    assert [(c.pose.position.x, c.pose.position.y) for c in job.cylinders] == [
        (x, y) for x, y in targets
    ]
    pts = FleetGeometry(CONFIG).points(poses)
    ends = [(p.x, p.y) for p in job.lines[0].points]
    want = [v for i, t in enumerate(targets) for v in ((pts[i][0], pts[i][1]), tuple(t))]
    np.testing.assert_allclose(ends, want, atol=1e-9)
    for other in ({**line, "job_targets": None},
                  {**line, "poses": [[None, None, None], *poses.tolist()[1:]]}):
        assert "job" not in [e.id for e in decode(b.scene(other, 0.0)).entities]


def decode(msg: Any) -> Any:
    """Decode a foxglove message with its own protobuf schema (mcap-protobuf-support)."""
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    sch = type(msg).get_schema()
    dec = DecoderFactory().decoder_for(
        "protobuf", Schema(id=1, name=sch.name, encoding=sch.encoding, data=sch.data)
    )
    assert dec is not None
    return dec(msg.encode())


def test_the_layout_opens_the_fleet_channels() -> None:
    """config/foxglove/fleetd-layout.json: the 3D panel, two plots, the stage, the log, Publish."""
    data = json.loads(LAYOUT.read_text())
    panels = data["configById"]
    kinds = sorted(k.split("!")[0] for k in panels)
    assert kinds == ["3D", "Plot", "Plot", "Publish", "RawMessages", "RosOut", "StateTransitions"]
    pub = panels["Publish!goal"]  # goals from Foxglove (fleetd run --foxglove-operator)
    assert (pub["topicName"], pub["datatype"]) == (C.GOAL, C.GOAL_SCHEMA_NAME)
    K.parse(K.GoalMsg, pub["value"])  # the panel's template is a valid goal
    three = panels["3D!fleet"]
    assert three["followTf"] == C.MAP_FRAME and three["cameraState"]["perspective"] is False
    assert set(three["topics"]) <= {*C.TOPICS, C.MAP}  # /fleet/map: with a map (issue 21)
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    paths += [cfg[k] for cfg in panels.values() for k in ("topicPath", "topicToRender") if k in cfg]
    for path in paths:
        assert path.split(".")[0] in C.TOPICS, path
        field = path.split(".", 1)[1].split("[")[0] if "." in path else None
        assert field is None or field in C.TELEMETRY_SCHEMA["properties"], path
    assert any("formation_error" in p for p in paths) and any("wheels" in p for p in paths)

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(data["layout"])) == sorted(panels)


def test_foxglove_option_errors_are_clear() -> None:
    """A bad [HOST:]PORT is bad input (exit 2); without foxglove-sdk: how to install it (exit 1)."""
    from fleetd.view.foxglove import parse_hostport

    assert parse_hostport("8765") == ("127.0.0.1", 8765)
    assert parse_hostport("0.0.0.0:9000") == ("0.0.0.0", 9000)
    for bad in ("x", "70000", "host:"):
        with pytest.raises(ConfigError):
            parse_hostport(bad)
    cfg = str(ROOT / "config" / "square4.yaml")
    code = (
        "import sys; sys.modules['foxglove'] = None; from fleetd.cli import main; "
        f"sys.exit(main(['run', '--config', {cfg!r}, '--foxglove', '8765']))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=ROOT, env=child_env())
    assert out.returncode == 1, out.stderr
    assert "pip install 'fleetd[view]'" in out.stderr
    bad = subprocess.run([sys.executable, "-m", "fleetd", "run", "--config", cfg, "--foxglove",
                          "nope"], capture_output=True, text=True, timeout=60, cwd=ROOT,
                         env=child_env())
    assert bad.returncode == 2 and "PORT" in bad.stderr


def test_sim_with_a_live_server_is_paced_to_real_time() -> None:
    """simulate(realtime=True) with a FoxgloveSink: a client sees the ticks as they are made."""
    websockets = pytest.importorskip("websockets", reason="websockets (dev extra) is missing")
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from fleetd.sim import simulate
    from fleetd.view.foxglove import FoxgloveSink

    sink = FoxgloveSink(CONFIG, server=("127.0.0.1", 0), source="sim")
    assert sink.port
    got: list[int] = []
    ready = threading.Event()

    async def client() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{sink.port}",
                                      subprotocols=["foxglove.sdk.v1"]) as ws:
            chans: dict[str, int] = {}
            while "/fleet/telemetry" not in chans:
                data = json.loads(await ws.recv())
                if data["op"] == "advertise":
                    chans.update({c["topic"]: c["id"] for c in data["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": chans["/fleet/telemetry"]}]}))
            ready.set()
            while True:
                msg = await asyncio.wait_for(ws.recv(), 10.0)
                if isinstance(msg, bytes) and msg[0] == 1:
                    (sub,) = struct.unpack_from("<I", msg, 1)
                    assert sub == 1
                    tick = json.loads(msg[13:])["tick"]
                    got.append(tick)
                    if tick >= 74:
                        return

    th = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    th.start()
    try:
        assert ready.wait(20.0), "the client did not subscribe"
        res = simulate(CONFIG, (4.0, -2.0, 0.0), duration=1.5, sinks=[sink], realtime=True)
        th.join(20.0)
    finally:
        sink.close()
    assert res.wall_s >= 1.5 - 0.05  # paced: never faster than the simulated time
    assert len(res.t) == 76
    wait_for(lambda: got and got[-1] == 74, 5.0, what="the ticks on the client")
    assert len(set(got)) >= 0.8 * 75 and got == sorted(got)
    assert math.isfinite(res.wall_s)


def test_the_goal_channels_schema_is_the_goal_payload() -> None:
    """/fleet/goal's JSON Schema names exactly GoalMsg's fields and its three kinds."""
    sch = C.GOAL_SCHEMA
    assert sch["title"] == C.GOAL_SCHEMA_NAME and sch["additionalProperties"] is False
    assert set(sch["properties"]) == set(K.GoalMsg.model_fields)
    pose = sch["properties"]["waypoints"]["items"]
    assert set(pose["properties"]) == set(K.GoalPose.model_fields)
    assert sch["properties"]["waypoints"]["maxItems"] == K.MAX_WAYPOINTS
    assert [k["required"] for k in sch["oneOf"]] == [["x", "y"], ["waypoints"], ["cancel"]]
    json.dumps(sch)
