"""The record writer thread (fleetd/runtime/record_writer.py): bounded, ordered, never blocking."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from fleetd.config import load_config
from fleetd.runtime.record import RecordWriter, Sinks, read_record
from fleetd.runtime.record_writer import SinkWriter

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "config" / "square4.yaml")


class Gate:
    """A sink that waits for ``open`` before each tick and records what it got."""

    def __init__(self) -> None:
        self.open = threading.Event()
        self.got: list[int] = []
        self.closed = False

    def tick(self, line: dict[str, Any], status: Any = None, encoded: Any = None,
             sensed: Any = None) -> None:
        self.open.wait(10.0)
        self.got.append(int(line["tick"]))

    def close(self) -> None:
        self.closed = True


def test_a_full_queue_drops_and_counts_and_the_rest_is_written_in_order() -> None:
    """tick() never blocks: past the bound, lines are dropped and counted; order is kept."""
    gate = Gate()
    w = SinkWriter(Sinks([gate]), size=5)
    for k in range(20):
        w.tick({"tick": k})
    assert w.dropped >= 20 - 5 - 1 and not w.healthy  # (one may be in the sink already)
    assert w.last_error is not None and "fell behind" in w.last_error
    gate.open.set()
    assert w.flush(10.0)
    assert gate.got == sorted(gate.got) and len(gate.got) == 20 - w.dropped
    w.close()
    assert gate.closed


def test_close_writes_out_the_queue_before_closing_the_record(tmp_path: Path) -> None:
    """A record closed right after its ticks holds every one of them."""
    rec = RecordWriter(tmp_path / "r.jsonl", CONFIG)
    w = SinkWriter([rec])
    for k in range(50):
        w.tick({"tick": k, "stage": "IDLE"})
    w.close()
    w.close()  # twice is fine
    assert [t["tick"] for t in read_record(tmp_path / "r.jsonl").ticks] == list(range(50))
    assert w.healthy and w.written == 50


def test_no_sinks_no_thread() -> None:
    """Without sinks nothing runs and nothing is counted."""
    w = SinkWriter(Sinks([]))
    w.tick({"tick": 0})
    assert not w and w.dropped == 0 and w.healthy
    w.close()
