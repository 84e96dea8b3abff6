"""The JSON-lines record: header, one flushed line per tick, torn last lines, numpy values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.errors import FleetError
from fleetd.runtime.record import RecordWriter, jsonable, open_record, read_record

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "config" / "square4.yaml")


def _tick(k: int) -> dict:
    return {
        "t": k * 0.02,
        "stage": "S1",
        "poses": np.arange(12, dtype=float).reshape(4, 3) + k,
        "u": np.zeros((4, 2)),
        "wheels": np.ones((4, 2)),
        "formation_error": np.full(6, 1e-3 * k),
        "centroid": np.array([1.0, 2.0]),
        "heading": 0.5,
        "goal": [12.0, -4.0, 1.5707963],
        "step_us": 123.0,
        "late": bool(np.bool_(k % 2)),
    }


def test_header_then_ticks_round_trip(tmp_path: Path) -> None:
    """The header holds the resolved config, version and start time; ticks read back as written."""
    path = tmp_path / "sub" / "rec.jsonl"
    with RecordWriter(path, CONFIG) as rec:
        for k in range(5):
            rec.write_tick(_tick(k))
    back = read_record(path)
    assert back.header["fleet"] == "demo"
    assert back.header["version"]
    assert back.header["started"]
    assert back.config == CONFIG
    assert len(back.ticks) == 5 and not back.torn
    assert back.ticks[3]["poses"][0] == [3.0, 4.0, 5.0]
    assert back.ticks[1]["late"] is True and back.ticks[2]["late"] is False
    np.testing.assert_allclose(back.array("t"), [0.0, 0.02, 0.04, 0.06, 0.08])


def test_every_tick_is_flushed(tmp_path: Path) -> None:
    """Each line is on disk as soon as write_tick returns (a crash leaves a readable record)."""
    path = tmp_path / "rec.jsonl"
    rec = RecordWriter(path, CONFIG)
    rec.write_tick(_tick(0))
    rec.write_tick(_tick(1))
    # read while the writer is still open
    back = read_record(path)
    assert [t["t"] for t in back.ticks] == [0.0, 0.02]
    rec.close()
    rec.close()  # twice is fine


def test_torn_last_line_is_skipped(tmp_path: Path) -> None:
    """A record cut mid-line (writer killed) reads up to the last whole tick."""
    path = tmp_path / "rec.jsonl"
    with RecordWriter(path, CONFIG) as rec:
        for k in range(3):
            rec.write_tick(_tick(k))
    with path.open("a") as f:
        f.write('{"t": 0.06, "stage": "S')
    back = read_record(path)
    assert back.torn and len(back.ticks) == 3


def test_malformed_middle_line_is_an_error(tmp_path: Path) -> None:
    """A broken line that is not the last one is reported, not skipped."""
    path = tmp_path / "rec.jsonl"
    with RecordWriter(path, CONFIG) as rec:
        rec.write_tick(_tick(0))
    text = path.read_text().splitlines()
    path.write_text("\n".join([text[0], "{not json", text[1]]) + "\n")
    with pytest.raises(FleetError, match=":2"):
        read_record(path)


def test_no_header_is_an_error(tmp_path: Path) -> None:
    """A file whose first line is not a header is not a record."""
    path = tmp_path / "rec.jsonl"
    path.write_text(json.dumps({"t": 0}) + "\n")
    with pytest.raises(FleetError, match="header"):
        read_record(path)
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    with pytest.raises(FleetError, match="empty"):
        read_record(empty)


def test_non_finite_values_become_null(tmp_path: Path) -> None:
    """NaN and inf (a robot without a pose) are written as null, so every line is valid JSON."""
    assert jsonable([1.0, float("nan"), np.inf, np.float32(2.5), np.int64(3)]) == [
        1.0,
        None,
        None,
        2.5,
        3,
    ]
    path = tmp_path / "rec.jsonl"
    with RecordWriter(path, CONFIG) as rec:
        tick = _tick(0)
        tick["poses"][1] = np.nan
        rec.write_tick(tick)
    line = path.read_text().splitlines()[1]
    assert "NaN" not in line
    assert read_record(path).ticks[0]["poses"][1] == [None, None, None]


def test_unwritable_path_is_a_fleet_error(tmp_path: Path) -> None:
    """A record that cannot be created raises FleetError naming the path."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(FleetError, match="cannot write record"):
        RecordWriter(blocker / "rec.jsonl", CONFIG)


def test_append_keeps_the_last_run_and_reads_the_new_one(tmp_path: Path) -> None:
    """A restarted daemon appends (never truncates); read_record gives the last run."""
    path = tmp_path / "rec.jsonl"
    with RecordWriter(path, CONFIG, append=True) as rec:
        for k in range(3):
            rec.write_tick(_tick(k))
    with path.open("a") as f:
        f.write('{"t": 0.06, "stage": "S')  # the first daemon was killed mid-line
    with RecordWriter(path, CONFIG, append=True) as rec:
        rec.write_tick(_tick(7))
    lines = path.read_text().splitlines()
    assert len(lines) == 7  # header, 3 ticks, the torn line, header, 1 tick
    back = read_record(path)
    assert back.runs == 2 and not back.torn
    assert [t["t"] for t in back.ticks] == [pytest.approx(0.14)]


def test_open_record_chooses_the_format_by_the_extension(tmp_path: Path) -> None:
    """.jsonl (and anything but .mcap) is the JSON-lines writer, appended to with keep."""
    sink = open_record(tmp_path / "a.jsonl", CONFIG, source="daemon")
    assert isinstance(sink, RecordWriter)
    sink.tick(_tick(0))
    sink.close()
    again = open_record(tmp_path / "a.jsonl", CONFIG, source="daemon")
    again.tick(_tick(1))
    again.close()
    assert read_record(tmp_path / "a.jsonl").runs == 2
    fresh = open_record(tmp_path / "a.jsonl", CONFIG, source="sim", keep=False)
    fresh.close()
    assert read_record(tmp_path / "a.jsonl").runs == 1


def test_a_failing_sink_never_stops_the_daemon(loopback, tmp_path: Path) -> None:
    """Daemon(sinks=[...]): a sink that raises is counted (sinks.errors), the ticks go on."""
    from fleetd.runtime.daemon import Daemon

    calls: list[tuple[int, bool]] = []

    class Broken:
        def tick(self, line, status=None, encoded=None, sensed=None):
            calls.append((line["tick"], status is not None))
            raise OSError("no space left on device")

        def close(self):
            pass

    s = loopback.client()
    d = Daemon(CONFIG, s, record=tmp_path / "rec.jsonl", sinks=[Broken()])
    try:
        lines = [d.tick() for _ in range(12)]
    finally:
        d.close()
        s.close()
    assert [ln["tick"] for ln in lines] == list(range(12))
    assert d.counters["tick_errors"] == 0
    assert d.sinks.errors == 12 and not d.sinks.healthy
    assert "no space left" in (d.sinks.last_error or "")
    assert [k for k, _ in calls] == list(range(12))
    assert [k for k, has_status in calls if has_status] == [0, 10]  # the status at 5 Hz
    assert len(read_record(tmp_path / "rec.jsonl").ticks) == 12  # the record sink still writes
