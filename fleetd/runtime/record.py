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
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from fleetd.config import FleetConfig, parse_config
from fleetd.errors import FleetError

HEADER_META = ("version", "started", "source")
"""Header keys that are not config fields."""


def fleetd_version() -> str:
    """Return the installed fleetd version (``"unknown"`` when not installed)."""
    try:
        return metadata.version("fleetd")
    except metadata.PackageNotFoundError:
        return "unknown"


def jsonable(value: Any) -> Any:
    """Return ``value`` with numpy arrays and scalars as lists and floats, NaN/inf as None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return jsonable(value.tolist())
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.floating):
        f = float(value)
        return f if math.isfinite(f) else None
    return value


def encode_line(obj: dict[str, Any]) -> str:
    """Encode one record line as compact JSON (no newline), via :func:`jsonable`."""
    return json.dumps(jsonable(obj), separators=(",", ":"), allow_nan=False)


def keep_previous(path: Path) -> Path | None:
    """Move an existing non-empty record at ``path`` aside; return its new path (None: none).

    The new name is ``<stem>.<modification time as YYYYmmddTHHMMSS.ffffffZ><suffix>`` beside it
    (a counter is added if that name is taken too). An empty file is simply replaced.

    Raises:
        OSError: the file cannot be renamed.
    """
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    if st.st_size == 0:
        path.unlink()
        return None
    stamp = datetime.fromtimestamp(st.st_mtime, UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    target = path.with_name(f"{path.stem}.{stamp}{path.suffix}")
    k = 1
    while target.exists():
        target = path.with_name(f"{path.stem}.{stamp}-{k}{path.suffix}")
        k += 1
    path.rename(target)
    return target


class RecordWriter:
    """Writes a record: the header at construction, then one line per :meth:`write_tick`.

    Args:
        path: the ``.jsonl`` file (parent folders are created). An existing file is never
            truncated: it is first renamed to ``<stem>.<its modification time, UTC>.jsonl``
            (:func:`keep_previous`), so a restarted daemon keeps the last run's record.
        config: the resolved fleet config written into the header.
        source: who writes the record (``"daemon"``, ``"sim"``, ...), kept in the header.
        extra: more header fields (e.g. the command line).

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
    ) -> None:
        self.path = Path(path)
        self.lines = 0
        self.kept: Path | None = None
        """Where an earlier record found at ``path`` was moved (None: there was none)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.kept = keep_previous(self.path)
            self._file: IO[str] | None = self.path.open("x", encoding="utf-8")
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


@dataclass
class Record:
    """A record read back.

    Attributes:
        header: the header object (config fields plus ``version``, ``started``, ``source``).
        ticks: the tick lines, in order.
        torn: True when the last line was incomplete (the writer died mid-line) and was skipped.

    """

    header: dict[str, Any]
    ticks: list[dict[str, Any]] = field(default_factory=list)
    torn: bool = False

    @property
    def config(self) -> FleetConfig:
        """The fleet config of the header, validated again."""
        data = {k: v for k, v in self.header.items() if k not in HEADER_META}
        return parse_config(data, "record header")

    def column(self, name: str) -> list[Any]:
        """Return the values of one field over all ticks (None where a tick lacks it)."""
        return [t.get(name) for t in self.ticks]

    def array(self, name: str) -> np.ndarray:
        """One numeric field over all ticks as a float array (null -> NaN)."""
        return np.array([np.nan if v is None else v for v in self.column(name)], dtype=float)


def read_record(path: str | Path) -> Record:
    """Read a record written by :class:`RecordWriter`.

    A torn last line is skipped (``Record.torn``); any other bad line is an error.

    Raises:
        FleetError: the file cannot be read, has no header, or holds a malformed line.

    """
    p = Path(path)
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
    for k, line in enumerate(lines):
        last = k == len(lines) - 1
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            if last and not complete_end:
                torn = True
                break
            raise FleetError(f"{p}:{k + 1}: malformed record line") from None
        if not isinstance(obj, dict):
            raise FleetError(f"{p}:{k + 1}: a record line must be a JSON object")
        if k == 0:
            if not isinstance(obj.get("header"), dict):
                raise FleetError(f"{p}: the first line is not a header")
            header = obj["header"]
            continue
        ticks.append(obj)
    if header is None:
        raise FleetError(f"{p}: empty record (no header)")
    return Record(header=header, ticks=ticks, torn=torn)
