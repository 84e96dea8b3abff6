"""MCAP records: the same ticks as the JSON lines, the scene at the poses, a killed writer's file.

Files are read back with the ``mcap`` package's own readers (and ``mcap-protobuf-support`` for the
Foxglove messages), not with fleetd's writer.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from fleetd.config import load_config
from fleetd.errors import FleetError
from fleetd.runtime import channels as C
from fleetd.runtime.record import Sinks, open_record, read_record
from fleetd.sim import simulate
from fleetd.view.foxglove import FoxgloveSink
from tests.conftest import ROOT, child_env, wait_for

CONFIG = load_config(ROOT / "config" / "square4.yaml")
GOAL = (4.0, -2.0, 0.0)  # ~2 m from the start: a short run


def _messages(path: Path, topic: str) -> list[tuple[int, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        return [(m.log_time, m.data) for _s, _c, m in reader.iter_messages(topics=[topic])]


@pytest.fixture(scope="module")
def sim_records(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, int]:
    """One simulated run written to a JSON-lines record and an MCAP record at once."""
    d = tmp_path_factory.mktemp("mcap")
    jsonl, mcap = d / "run.jsonl", d / "run.mcap"
    extra = {"sim": {"controller": "hqp"}}
    mc = open_record(mcap, CONFIG, source="sim", extra=extra, keep=False)
    res = simulate(CONFIG, GOAL, duration=15.0, record=jsonl, sinks=[mc])
    assert res.arrived
    return jsonl, mcap, len(res.t)


def test_mcap_telemetry_equals_the_jsonl_record_tick_for_tick(sim_records) -> None:
    """/fleet/telemetry holds one message per tick, each equal to the JSON-lines record's line."""
    jsonl, mcap, ticks = sim_records
    a, b = read_record(jsonl), read_record(mcap)
    assert len(a.ticks) == len(b.ticks) == ticks
    assert b.ticks == a.ticks
    assert not b.torn and b.header["source"] == "sim" and b.config == a.config
    raw = _messages(mcap, C.TELEMETRY)
    assert len(raw) == ticks
    assert [json.loads(d)["tick"] for _t, d in raw] == list(range(ticks))
    with mcap.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chans = {c.topic: c for c in summary.channels.values()}
    assert set(C.TOPICS) - {C.STATUS} <= set(chans)
    schema = summary.schemas[chans[C.TELEMETRY].schema_id]
    assert schema.name == C.TELEMETRY_TITLE and schema.encoding == "jsonschema"
    assert json.loads(schema.data)["title"] == "fleetd.Telemetry"
    assert summary.schemas[chans[C.SCENE].schema_id].name == "foxglove.SceneUpdate"


def test_scene_has_one_entity_per_robot_at_the_poses(sim_records) -> None:
    """Every /fleet/scene message has robot/<id> boxes at the tick's poses, and /tf agrees."""
    _jsonl, mcap, _ticks = sim_records
    by_time = {t: json.loads(d) for t, d in _messages(mcap, C.TELEMETRY)}
    ids = CONFIG.robot_ids()
    scenes = 0
    with mcap.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, msg, dec in reader.iter_decoded_messages(topics=[C.SCENE, C.TF]):
            poses = by_time[msg.log_time]["poses"]
            if ch.topic == C.TF:
                assert [tf.child_frame_id for tf in dec.transforms] == ids
                for tf, p in zip(dec.transforms, poses, strict=True):
                    assert tf.parent_frame_id == C.MAP_FRAME
                    assert (tf.translation.x, tf.translation.y) == pytest.approx(p[:2])
                continue
            scenes += 1
            robots = {e.id: e for e in dec.entities if e.id.startswith("robot/")}
            assert sorted(robots) == sorted(f"robot/{r}" for r in ids)
            for rid, p in zip(ids, poses, strict=True):
                e = robots[f"robot/{rid}"]
                assert e.frame_id == C.MAP_FRAME
                (cube,) = e.cubes
                assert (cube.pose.position.x, cube.pose.position.y) == pytest.approx(p[:2])
                q = cube.pose.orientation
                yaw = 2.0 * math.atan2(q.z, q.w)
                assert math.remainder(yaw - p[2], 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
            kinds = {e.id.split("/")[0] for e in dec.entities}
            assert {"obstacle", "formation", "offsets", "goal"} <= kinds
    ticks_s = max(by_time.values(), key=lambda x: x["t"])["t"]
    assert scenes >= int(ticks_s * 10) - 1  # 10 Hz in the record's time


def test_a_killed_writer_leaves_every_tick_up_to_its_last_flush(tmp_path: Path) -> None:
    """SIGKILL mid-run: mcap's stream reader (and read_record) recover the flushed ticks."""
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(
        f"""
        import sys, time
        from fleetd.config import load_config
        from fleetd.view.foxglove import FoxgloveSink
        cfg = load_config({str(ROOT / "config" / "square4.yaml")!r})
        sink = FoxgloveSink(cfg, mcap={str(path)!r}, source="test", flush_s=0.3)
        poses = [[r.start.x, r.start.y, 0.0] for r in cfg.robots]
        k, seen = 0, 0
        while True:
            sink.tick({{"t": k * 0.02, "tick": k, "stage": "IDLE", "poses": poses}})
            if sink.flushed != seen:
                seen = sink.flushed
                print("flushed", seen, flush=True)
            k += 1
            time.sleep(0.01)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=child_env(),
        cwd=str(ROOT),
    )
    assert proc.stdout is not None
    flushed: list[int] = []
    try:
        def two_flushes() -> bool:
            line = proc.stdout.readline() if proc.stdout else ""
            if line.startswith("flushed"):
                flushed.append(int(line.split()[1]))
            return len(flushed) >= 2 or proc.poll() is not None

        wait_for(two_flushes, 30.0, interval=0.0, what="two flushes of the writer")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert len(flushed) >= 2, "the writer died early"
    # mcap's own stream reader: every record up to the cut, then an error at the torn end
    ticks: list[int] = []
    topics: dict[int, str] = {}
    with path.open("rb") as f:
        with pytest.raises(EndOfFile):
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message) and topics[rec.channel_id] == C.TELEMETRY:
                    ticks.append(json.loads(rec.data)["tick"])
    assert len(ticks) >= flushed[-1]
    assert ticks == list(range(len(ticks)))
    back = read_record(path)
    assert back.torn and back.header["source"] == "test"
    assert [t["tick"] for t in back.ticks] == ticks


def test_the_flush_period_bounds_what_is_lost(tmp_path: Path) -> None:
    """Ticks reach the file within flush_s of the sink's clock (while the writer is open)."""
    now = [0.0]
    path = tmp_path / "open.mcap"
    sink = FoxgloveSink(CONFIG, mcap=path, clock=lambda: now[0], source="test")
    line = {"t": 0.0, "stage": "IDLE", "poses": None}
    for k in range(10):
        sink.tick({**line, "t": 0.02 * k})
    assert read_record(path).ticks == []  # within the period: still in the chunk
    now[0] = 1.0 + 1e-6  # FLUSH_S later
    sink.tick({**line, "t": 0.2})
    assert len(read_record(path).ticks) == 11
    sink.close()
    sink.close()
    assert not read_record(path).torn


def test_an_existing_mcap_is_never_overwritten_by_a_restarted_daemon(tmp_path: Path) -> None:
    """open_record(keep=True) writes run-1.mcap, run-2.mcap, ... beside an existing run.mcap."""
    path = tmp_path / "run.mcap"
    names = []
    for k in range(3):
        sink = open_record(path, CONFIG, source="daemon")
        assert isinstance(sink, FoxgloveSink) and sink.path is not None
        sink.tick({"t": 0.0, "tick": k, "stage": "IDLE", "poses": None})
        sink.close()
        names.append(sink.path.name)
    assert names == ["run.mcap", "run-1.mcap", "run-2.mcap"]
    assert [read_record(tmp_path / n).ticks[0]["tick"] for n in names] == [0, 1, 2]


def test_a_failing_sink_never_raises_into_the_loop(tmp_path: Path) -> None:
    """Sinks counts a sink's exceptions (healthy False) and still calls the other sinks."""

    class Broken:
        def tick(self, line, status=None, encoded=None, sensed=None):
            raise OSError("disk full")

        def close(self):
            raise OSError("disk full")

    good = open_record(tmp_path / "ok.jsonl", CONFIG)
    sinks = Sinks([Broken(), good])
    for k in range(3):
        sinks.tick({"t": float(k), "stage": "IDLE", "poses": np.zeros((4, 3))})
    sinks.close()
    assert sinks.errors == 4 and not sinks.healthy
    assert "disk full" in (sinks.last_error or "")
    assert len(read_record(tmp_path / "ok.jsonl").ticks) == 3


def test_not_a_record_is_a_clean_error(tmp_path: Path) -> None:
    """A file that is not MCAP, or MCAP without the header, gives a FleetError."""
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(FleetError, match=r"junk\.mcap"):
        read_record(junk)


def _logs(path: Path) -> list[tuple[int, str]]:
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(d.level, d.message) for _s, _c, _m, d in
                reader.iter_decoded_messages(topics=[C.LOG])]


def test_the_log_has_stage_changes_rejections_faults_and_estops(sim_records, tmp_path) -> None:
    """/fleet/log: every stage change of the run, and the events a status reports."""
    _jsonl, mcap, _ticks = sim_records
    stages = [m for _lv, m in _logs(mcap) if m.startswith("stage")]
    assert [s.split(":")[0] for s in stages] == [
        "stage S1", "stage S1 -> S2", "stage S2 -> ARRIVED"]
    path = tmp_path / "events.mcap"
    sink = FoxgloveSink(CONFIG, mcap=path, source="test")
    robots = {r: {"problem": None} for r in CONFIG.robot_ids()}
    base = {"stage": "IDLE", "estop": False, "last_rejected": None, "robots": robots}
    bad = {**robots, "r2": {"problem": "robot r2: drive fault: overcurrent"}}
    statuses = [
        base,
        {**base, "last_rejected": {"t": 5.0, "reason": "goal (99, 0) is outside the workspace"}},
        {**base, "robots": bad, "stage": "HOLD"},
        {**base, "stage": "STOPPED", "estop": True},
    ]
    for k, st in enumerate(statuses):
        sink.tick({"t": float(k), "stage": st["stage"], "reason": "why", "poses": None}, st)
    sink.close()
    msgs = [m for _lv, m in _logs(path)]
    assert "goal rejected: goal (99, 0) is outside the workspace" in msgs
    assert "robot r2: drive fault: overcurrent" in msgs  # the robot named once
    assert "robot r2: healthy again" in msgs
    assert "E-STOP latched" in msgs
    levels = dict((m, lv) for lv, m in _logs(path))
    assert levels["E-STOP latched"] == 4  # foxglove.Log ERROR
