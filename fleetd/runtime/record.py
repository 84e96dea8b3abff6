"""The JSON-lines record written by ``fleetd run --record`` and by the simulator.

Format (one JSON object a line, UTF-8):

* line 1, the header: ``{"header": {<the resolved config, FleetConfig.model_dump>, "version":
  "<fleetd version>", "started": "<ISO 8601 UTC time>", "source": "daemon" | "sim" | ...}}``;
* then one line per tick: ``{"t": [s], "stage": str, "poses": [[x [m], y [m], theta [rad]], ...],
  "u": [[v [m/s], omega [rad/s]], ...], "wheels": [[left, right] [rad/s], ...],
  "formation_error": [d - d* [m], one per edge], "centroid": [x, y] [m], "heading": [rad],
  "goal": [x [m], y [m], theta [rad]] | null, "step_us": [us], "late": bool, ...}``; writers may
  add fields (the daemon adds ``tick``, ``reason``, ``period_ms`` and more).

Every line is flushed as it is written, so a crash leaves a readable record up to the last tick;
:func:`read_record` skips a torn last line.

``FILE.mcap`` records (:func:`open_record` chooses by the extension) hold the same header (MCAP
metadata ``fleetd.header``) and the same tick lines (channel ``/fleet/telemetry``), plus the live
view's channels (:mod:`fleetd.runtime.channels`); :func:`read_record` reads both formats.

A record is a *sink* (:class:`Sink`): the daemon, the simulator and the demo hand every tick to
their sinks through :class:`Sinks`, which catches and counts a sink's exceptions so that a full
disk or a broken viewer never stops the control loop.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Protocol

import numpy as np

from fleetd.config import FleetConfig, parse_config
from fleetd.encoding import encode_line, fleetd_version, jsonable  # noqa: F401 (re-exported)
from fleetd.errors import FleetError

log = logging.getLogger("fleetd.record")

HEADER_META = ("version", "started", "source")
"""Header keys that are not config fields."""


class RecordWriter:
    """Writes a record: the header at construction, then one line per :meth:`write_tick`.

    Args:
        path: the ``.jsonl`` file (parent folders are created).
        config: the resolved fleet config written into the header.
        source: who writes the record (``"daemon"``, ``"sim"``, ...), kept in the header.
        extra: more header fields (e.g. the command line).
        append: keep an existing file and append this run (a new header line, then its ticks;
            a torn last line of the previous run is ended first); else an existing file is
            replaced.

    Raises:
        FleetError: the file cannot be created.

    """

    def __init__(
        self,
        path: str | Path,
        config: FleetConfig,
        *,
        source: str = "daemon",
        extra: dict[str, Any] | None = None,
        append: bool = False,
    ) -> None:
        self.path = Path(path)
        self.lines = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            torn = append and _ends_torn(self.path)
            self._file: IO[str] | None = self.path.open("a" if append else "w", encoding="utf-8")
            if torn:
                self._file.write("\n")
        except OSError as exc:
            raise FleetError(f"cannot write record {self.path}: {exc.strerror}") from None
        header: dict[str, Any] = dict(config.model_dump(mode="json"))
        header.update(extra or {})
        header["version"] = fleetd_version()
        header["started"] = datetime.now(UTC).isoformat()
        header["source"] = source
        self._write({"header": header})

    def _write(self, obj: dict[str, Any]) -> str:
        line = encode_line(obj)
        self.write_encoded(line)
        return line

    def write_tick(self, tick: dict[str, Any]) -> str:
        """Append one tick line and flush it (numpy values converted, NaN/inf -> null).

        Returns:
            The encoded line (without the newline), e.g. to publish it as well.
        """
        return self._write(tick)

    def write_encoded(self, line: str) -> None:
        """Append one line already encoded by :func:`encode_line` and flush it."""
        if self._file is None:
            raise FleetError(f"record {self.path} is closed")
        self._file.write(line + "\n")
        self._file.flush()
        self.lines += 1

    def tick(
        self,
        line: dict[str, Any],
        status: dict[str, Any] | None = None,
        encoded: str | None = None,
        sensed: Any = None,
    ) -> None:
        """The :class:`Sink` interface: append the tick line (``encoded`` if given)."""
        self.write_encoded(encoded if encoded is not None else encode_line(line))

    def close(self) -> None:
        """Flush and close the file (safe to call twice)."""
        if self._file is not None:
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError:
                pass
            self._file.close()
            self._file = None

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _ends_torn(path: Path) -> bool:
    """Whether ``path`` exists, is not empty and does not end with a newline."""
    try:
        with path.open("rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return False
            f.seek(-1, os.SEEK_END)
            return f.read(1) != b"\n"
    except OSError:
        return False


class Sink(Protocol):
    """Something that takes every tick: a record file, a live viewer.

    ``tick`` gets the telemetry line (the record line), the status when one was built this tick
    (the daemon: 5 Hz; else None), when the caller has them the line already encoded by
    :func:`encode_line` and the obstacle points ``(k, 2)`` [m] given to the controller
    (``sensed``: the live view draws them; the JSON-lines record does not keep them). A sink
    may raise; :class:`Sinks` catches and counts it.
    """

    def tick(
        self,
        line: dict[str, Any],
        status: dict[str, Any] | None = None,
        encoded: str | None = None,
        sensed: Any = None,
    ) -> None:
        """Take one tick."""
        ...

    def close(self) -> None:
        """Flush and release everything (safe to call twice)."""
        ...


class Sinks:
    """Hands every tick to each sink; a sink's exception is caught, counted and logged.

    A sink must never stop the control loop: after an exception the sink stays in the list
    (the next tick is tried again), ``errors`` counts the failures and ``healthy`` turns False
    (``last_error`` says why); the daemon shows it in its status.

    Args:
        sinks: the sinks, in the order they are called.

    """

    LOG_EVERY = 500
    """After the first failure, log one failure in this many [ticks]."""

    def __init__(self, sinks: list[Sink] | tuple[Sink, ...] = ()) -> None:
        self.sinks: list[Sink] = list(sinks)
        self.errors = 0
        self.last_error: str | None = None

    @property
    def healthy(self) -> bool:
        """No sink has raised."""
        return self.errors == 0

    def __bool__(self) -> bool:
        return bool(self.sinks)

    def __len__(self) -> int:
        return len(self.sinks)

    def _failed(self, sink: Sink, what: str, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(sink).__name__}.{what}: {exc}"
        if self.errors == 1 or self.errors % self.LOG_EVERY == 0:
            log.error("record/view sink failed (%d so far): %s", self.errors, self.last_error)

    def tick(
        self,
        line: dict[str, Any],
        status: dict[str, Any] | None = None,
        encoded: str | None = None,
        sensed: Any = None,
    ) -> None:
        """Call ``tick`` of every sink; never raises."""
        for sink in self.sinks:
            try:
                sink.tick(line, status, encoded, sensed)
            except Exception as exc:
                self._failed(sink, "tick", exc)

    def close(self) -> None:
        """Close every sink; never raises."""
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as exc:
                self._failed(sink, "close", exc)


def free_path(path: str | Path) -> Path:
    """``path`` if it does not exist, else the first free ``<stem>-1<suffix>``, ``-2``, ..."""
    p = Path(path)
    k = 0
    cand = p
    while cand.exists():
        k += 1
        cand = p.with_name(f"{p.stem}-{k}{p.suffix}")
    return cand


def open_record(
    path: str | Path,
    config: FleetConfig,
    *,
    source: str = "daemon",
    extra: dict[str, Any] | None = None,
    keep: bool = True,
) -> Sink:
    """Open a record sink chosen by the file extension.

    * ``.mcap``: MCAP with every channel of :mod:`fleetd.runtime.channels` (needs the ``view``
      extra); with ``keep`` an existing file is never overwritten: the record goes to the first
      free ``<stem>-1.mcap``, ``-2``, ... (logged; the sink's ``path`` says where).
    * anything else (``.jsonl``): JSON lines; with ``keep`` an existing file is appended to (a
      new header line starts the new run), else replaced.

    ``keep`` is what a restarted daemon needs: the last run's record is never truncated.

    Raises:
        FleetError: the file cannot be created, or ``.mcap`` without the ``view`` extra.

    """
    p = Path(path)
    if p.suffix.lower() == ".mcap":
        from fleetd.view.foxglove import FoxgloveSink

        target = free_path(p) if keep else p
        if target != p:
            log.warning("record %s exists: recording to %s", p, target)
        return FoxgloveSink(config, mcap=target, source=source, extra=extra, overwrite=not keep)
    return RecordWriter(p, config, source=source, extra=extra, append=keep)


@dataclass
class Record:
    """A record read back.

    Attributes:
        header: the header object (config fields plus ``version``, ``started``, ``source``).
        ticks: the tick lines, in order.
        torn: True when the last line was incomplete (the writer died mid-line) and was skipped;
            for MCAP: the file ends before its footer (the writer was killed; the ticks up to
            its last flush are read).
        runs: how many runs the file holds (a ``.jsonl`` appended to by restarted daemons);
            ``header`` and ``ticks`` are those of the last one.

    """

    header: dict[str, Any]
    ticks: list[dict[str, Any]] = field(default_factory=list)
    torn: bool = False
    runs: int = 1

    @property
    def config(self) -> FleetConfig:
        """The fleet config of the header, validated again (other header fields ignored)."""
        data = {k: v for k, v in self.header.items() if k in FleetConfig.model_fields}
        return parse_config(data, "record header")

    def column(self, name: str) -> list[Any]:
        """Return the values of one field over all ticks (None where a tick lacks it)."""
        return [t.get(name) for t in self.ticks]

    def array(self, name: str) -> np.ndarray:
        """One numeric field over all ticks as a float array (null -> NaN)."""
        return np.array([np.nan if v is None else v for v in self.column(name)], dtype=float)


def read_record(path: str | Path) -> Record:
    """Read a record written by :class:`RecordWriter` (``.jsonl``) or as MCAP (``.mcap``).

    JSON lines: a torn last line is skipped (``Record.torn``), and so is a torn line just before
    a new header (a daemon killed mid-line, then restarted with the same record); a file holding
    several runs gives the last one (``Record.runs``). Any other bad line is an error.

    Raises:
        FleetError: the file cannot be read, has no header, or holds a malformed line.

    """
    p = Path(path)
    if p.suffix.lower() == ".mcap":
        return read_mcap(p)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FleetError(f"cannot read record {p}: {exc.strerror}") from None
    lines = text.split("\n")
    complete_end = text.endswith("\n")
    if lines and lines[-1] == "":
        lines.pop()
    header: dict[str, Any] | None = None
    ticks: list[dict[str, Any]] = []
    torn = False
    runs = 0
    for k, line in enumerate(lines):
        last = k == len(lines) - 1
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if last and not complete_end:
                torn = True
                break
            if not last and lines[k + 1].startswith('{"header":'):
                continue  # the previous run's writer died mid-line
            raise FleetError(f"{p}:{k + 1}: malformed record line") from None
        if not isinstance(obj, dict):
            raise FleetError(f"{p}:{k + 1}: a record line must be a JSON object")
        if k == 0 or (isinstance(obj.get("header"), dict) and len(obj) == 1):
            if not isinstance(obj.get("header"), dict):
                raise FleetError(f"{p}: the first line is not a header")
            header = obj["header"]
            ticks = []
            runs += 1
            continue
        ticks.append(obj)
    if header is None:
        raise FleetError(f"{p}: empty record (no header)")
    return Record(header=header, ticks=ticks, torn=torn, runs=runs)


def read_mcap(path: str | Path) -> Record:
    """Read an MCAP record: the header metadata and the ``/fleet/telemetry`` messages.

    Read as a stream, so a file whose writer was killed gives every tick up to the writer's
    last flush (``Record.torn``).

    Raises:
        FleetError: the ``mcap`` package (the ``view`` extra) is missing, the file cannot be
            read, is not MCAP, or has no ``fleetd.header`` metadata.

    """
    from fleetd.runtime.channels import HEADER_METADATA, TELEMETRY

    try:
        from mcap.records import Channel, Footer, Message, Metadata
        from mcap.stream_reader import StreamReader
    except ImportError:
        raise FleetError("reading .mcap records needs mcap: pip install 'fleetd[view]'") from None
    p = Path(path)
    header: dict[str, Any] | None = None
    ticks: list[dict[str, Any]] = []
    topics: dict[int, str] = {}
    torn = True
    try:
        with p.open("rb") as f:
            try:
                for rec in StreamReader(f, record_size_limit=1 << 30).records:
                    if isinstance(rec, Message):
                        if topics.get(rec.channel_id) == TELEMETRY:
                            ticks.append(json.loads(rec.data))
                    elif isinstance(rec, Channel):
                        topics[rec.id] = rec.topic
                    elif isinstance(rec, Metadata) and rec.name == HEADER_METADATA:
                        header = json.loads(rec.metadata["json"])
                    elif isinstance(rec, Footer):
                        torn = False
            except Exception as exc:  # a killed writer's file ends anywhere
                if not ticks and header is None:
                    raise FleetError(f"{p}: not a readable MCAP record ({exc})") from None
    except OSError as exc:
        raise FleetError(f"cannot read record {p}: {exc.strerror}") from None
    if header is None:
        raise FleetError(f"{p}: no {HEADER_METADATA} metadata (not a fleetd record)")
    return Record(header=header, ticks=ticks, torn=torn)
