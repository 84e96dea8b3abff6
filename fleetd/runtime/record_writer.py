"""The record writer: the daemon's sinks (record files, the live view) on their own thread.

A tick hands its line to :meth:`SinkWriter.tick`, which only puts it in a bounded queue
(:data:`RECORD_QUEUE` ticks) and returns: writing, flushing, MCAP encoding and the live view's
scene happen on the writer thread, so a slow disk or a busy viewer never delays a command. When
the writer falls behind and the queue is full, the tick's line is **dropped** and counted
(:attr:`SinkWriter.dropped`); the status then says ``record: degraded``, as it does when a sink
raises (a full disk: :attr:`SinkWriter.errors`). The lines of one run are written in tick order.

A killed daemon loses what is still in the queue (normally nothing or one tick) besides what its
sinks had not flushed; :meth:`SinkWriter.close` writes out the queue before it closes the sinks.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fleetd.config import FleetConfig
from fleetd.runtime.record import Sink, Sinks, open_record

log = logging.getLogger("fleetd.record")

RECORD_QUEUE = 256
"""Ticks the writer may fall behind by before lines are dropped (5 s at 50 Hz)."""
CLOSE_S = 5.0
"""How long :meth:`SinkWriter.close` waits for the queue to be written out [s]."""

_STOP = object()


class SinkWriter:
    """Hands every tick to a :class:`~fleetd.runtime.record.Sinks` on a writer thread.

    It has the same reading interface as :class:`Sinks` (``errors``, ``healthy``,
    ``last_error``, ``sinks``, truth and length), plus ``dropped``.

    Args:
        sinks: the sinks (their exceptions are caught and counted by :class:`Sinks`).
        size: the queue's bound [ticks] (default :data:`RECORD_QUEUE`).
        name: the thread's name.
    """

    def __init__(
        self, sinks: Sinks | list[Sink], size: int | None = None, name: str = "fleetd-record"
    ) -> None:
        self.inner = sinks if isinstance(sinks, Sinks) else Sinks(list(sinks))
        self.size = RECORD_QUEUE if size is None else int(size)
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=self.size)
        self.dropped = 0
        """Ticks dropped because the queue was full."""
        self.written = 0
        """Ticks handed to the sinks by the writer thread."""
        self._drop_error: str | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        if self.inner:
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ Sinks' interface
    @property
    def sinks(self) -> list[Sink]:
        """The sinks, in the order they are called."""
        return self.inner.sinks

    @property
    def errors(self) -> int:
        """Sink failures, in all."""
        return self.inner.errors

    @property
    def last_error(self) -> str | None:
        """The last sink failure, or why lines were dropped."""
        return self.inner.last_error or self._drop_error

    @property
    def healthy(self) -> bool:
        """No sink has raised and no line was dropped."""
        return self.inner.healthy and self.dropped == 0

    def __bool__(self) -> bool:
        return bool(self.inner)

    def __len__(self) -> int:
        return len(self.inner)

    # ------------------------------------------------------------------ the loop's side
    def tick(
        self,
        line: dict[str, Any],
        status: dict[str, Any] | None = None,
        encoded: str | None = None,
        sensed: Any = None,
    ) -> None:
        """Queue one tick for the sinks (never blocks, never raises; full: dropped, counted).

        The caller must not change ``line``, ``status`` or ``sensed`` afterwards.
        """
        if self._thread is None or self._closed:
            return
        try:
            self._queue.put_nowait((line, status, encoded, sensed))
        except queue.Full:
            self.dropped += 1
            self._drop_error = (
                f"the record writer fell behind: {self.dropped} tick(s) dropped "
                f"(queue of {self.size} full)"
            )
            if self.dropped == 1 or self.dropped % Sinks.LOG_EVERY == 0:
                log.error("%s", self._drop_error)

    def flush(self, timeout: float = CLOSE_S) -> bool:
        """Wait until every queued tick is written (tests, tools); False on the time-out [s]."""
        deadline = time.monotonic() + timeout
        while self._thread is not None and self._thread.is_alive():
            if self._queue.unfinished_tasks == 0:
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)
        return self._queue.unfinished_tasks == 0

    def close(self, timeout: float = CLOSE_S) -> None:
        """Write out the queue, then close every sink (never raises; safe to call twice).

        A writer stuck longer than ``timeout`` [s] (a hung disk) is left behind, logged.
        """
        if self._closed:
            return
        self._closed = True
        if self._thread is None:
            self.inner.close()
            return
        try:
            self._queue.put(_STOP, timeout=timeout)
        except queue.Full:
            log.error("record writer stuck: %d ticks not written", self._queue.qsize())
            return
        self._thread.join(timeout)
        if self._thread.is_alive():
            log.error("record writer stuck: the record is not closed")
            return
        self.inner.close()

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is _STOP:
                    return
                self.inner.tick(*item)  # never raises (Sinks counts)
                self.written += 1
            finally:
                self._queue.task_done()


def open_sinks(
    config: FleetConfig, record: str | Path | None, sinks: Sequence[Sink] | None = None
) -> tuple[Sink | None, SinkWriter]:
    """The daemon's record (``record``: a path, or None) and its other sinks, on one writer.

    Returns:
        ``(the record's sink or None, the writer over the record first, then ``sinks``)``.

    Raises:
        FleetError: the record cannot be created (:func:`~fleetd.runtime.record.open_record`).
    """
    recorder = open_record(record, config, source="daemon") if record else None
    return recorder, SinkWriter(Sinks([*([recorder] if recorder else []), *(sinks or [])]))


__all__ = ["CLOSE_S", "RECORD_QUEUE", "SinkWriter", "open_sinks"]
