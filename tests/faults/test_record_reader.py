"""The fault tests' incremental record reader gives what a whole read gives, as the file grows."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import read_lines
from tests.faults.conftest import RecordReader


def test_the_reader_sees_what_a_whole_read_sees_as_the_record_grows(tmp_path: Path) -> None:
    """Torn and foreign lines skipped, a line completed later taken once, no file: nothing."""
    p = tmp_path / "driver.jsonl"
    r = RecordReader()
    assert r.lines(p) == [] == read_lines(p)
    p.write_bytes(b'{"a": 1}\n{"b": 2}\nnot json\n[1]\n{"c":')
    assert r.lines(p) == read_lines(p) == [{"a": 1}, {"b": 2}]
    with p.open("ab") as f:
        f.write(b" 3}")  # complete, its newline not written yet
    assert r.lines(p) == read_lines(p) == [{"a": 1}, {"b": 2}, {"c": 3}]
    with p.open("ab") as f:
        f.write(b'\n\xff\xfe\n{"d": 4}\n')
    assert r.lines(p) == read_lines(p) == [{"a": 1}, {"b": 2}, {"c": 3}, {"d": 4}]
    assert r.lines(p) == read_lines(p)  # a second read of the same file changes nothing
