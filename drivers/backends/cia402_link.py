"""The host's side of the drives' watchdog: its heartbeat and node-guarding remote frames.

One thread (:class:`HostSignals`) sends, every ``can.host_heartbeat_ms``, the host heartbeat
(COB-ID ``0x700 + host_node_id``, one byte 0x05 = OPERATIONAL) and a node-guarding remote frame
(RTR on ``0x700 + node id``) to every drive guarded by node guarding, but only while the driver
loop shows it is alive (``alive()``): a loop that hangs while its process lives goes silent on
the bus like a killed one, and every drive stops by itself.

A send that fails (python-can ``CanOperationError`` "transmit buffer full", an interface
momentarily down) is counted and the thread tries again at the next period: it never gives
up. ``WARN_AFTER`` failures in a row raise a standing warning (:attr:`HostSignals.warning`),
which the next successful send clears; failures for longer than ``gone_after_s`` mean the bus
is gone, and ``on_gone(reason)`` is called once per outage (the backend latches a fault: the
drives have stopped by then).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

NMT_OPERATIONAL = 5
WARN_AFTER = 3
"""Failed periods in a row before the standing warning."""


class HostSignals:
    """The host heartbeat and guarding RTRs, from a thread that follows the driver loop's life.

    Args:
        send: ``send(can_id, data, remote)`` sends one frame (True) or returns False when there
            is no bus (nothing sent, nothing counted: a bus closed under the backend, as
            ``kill -9`` leaves it); raises when the send fails.
        host_node_id: COB-ID ``0x700 + host_node_id`` of the heartbeat.
        period_s: heartbeat and guard period [s].
        alive: True while the driver loop (or the backend's own bring-up) is alive.
        gone_after_s: sends failing for this long mean the bus is gone [s].
        on_gone: called with the reason once the bus is gone (once per outage).
    """

    def __init__(
        self,
        send: Callable[[int, bytes, bool], bool],
        host_node_id: int,
        period_s: float,
        alive: Callable[[], bool],
        gone_after_s: float,
        on_gone: Callable[[str], None],
    ) -> None:
        self._send = send
        self.cob_id = 0x700 + host_node_id
        self.period_s = period_s
        self._alive = alive
        self.gone_after_s = gone_after_s
        self._on_gone = on_gone
        self._lock = threading.Lock()
        self._guarded: tuple[int, ...] = ()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters = {"host_heartbeats": 0, "host_send_errors": 0, "guard_rtr_tx": 0}
        self._in_a_row = 0
        self._failing_since: float | None = None
        self._last_error = ""
        self._gone_reported = False

    # --- control ------------------------------------------------------------------------------
    def guard(self, node_ids: tuple[int, ...]) -> None:
        """Send guarding RTRs to these drives (node ids) from the next period on."""
        with self._lock:
            self._guarded = tuple(node_ids)

    @property
    def running(self) -> bool:
        """The thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Start the thread (again, after a stop or a dead thread); the failure record restarts."""
        if self.running:
            return
        self._stop = threading.Event()
        with self._lock:
            self._in_a_row, self._failing_since, self._gone_reported = 0, None, False
        self._thread = threading.Thread(target=self._run, name="can-host-signals", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (joined unless called from it)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(1.0)

    # --- state --------------------------------------------------------------------------------
    @property
    def warning(self) -> str | None:
        """The standing warning while sends fail in a row, else None."""
        with self._lock:
            if self._in_a_row < WARN_AFTER:
                return None
            return (  # the same text while it stands: state is not republished every period
                f"host heartbeat: {WARN_AFTER} or more sends in a row failed (last: "
                f"{self._last_error}); retrying every {1000 * self.period_s:.0f} ms"
            )

    def snapshot(self) -> dict[str, int]:
        """The counters (``host_heartbeats``, ``host_send_errors``, ``guard_rtr_tx``)."""
        with self._lock:
            return dict(self.counters)

    # --- the thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        stop = self._stop
        while not stop.wait(self.period_s):
            if not self._alive():
                continue  # the driver loop is not alive: stay silent
            self.beat()

    def beat(self) -> None:
        """One period: the heartbeat, then a guarding RTR per guarded drive."""
        with self._lock:
            guarded = self._guarded
        frames = [(self.cob_id, bytes([NMT_OPERATIONAL]), False)]
        frames += [(0x700 + node, b"", True) for node in guarded]
        failed: str | None = None
        for can_id, data, remote in frames:
            try:
                if not self._send(can_id, data, remote):
                    return  # no bus: nothing sent, nothing counted
            except Exception as exc:  # CanOperationError, OSError, RuntimeError, ...
                failed = f"{type(exc).__name__}: {exc}"
                continue
            with self._lock:
                self.counters["guard_rtr_tx" if remote else "host_heartbeats"] += 1
        self._record(failed)

    def _record(self, failed: str | None) -> None:
        now = time.monotonic()
        gone = None
        with self._lock:
            if failed is None:
                self._in_a_row, self._failing_since, self._gone_reported = 0, None, False
                return
            self.counters["host_send_errors"] += 1
            self._in_a_row += 1
            self._last_error = failed
            if self._failing_since is None:
                self._failing_since = now
            outage = now - self._failing_since
            if outage >= self.gone_after_s and not self._gone_reported:
                self._gone_reported = True
                gone = (
                    f"host heartbeat: no frame sent for {1000 * outage:.0f} ms ({self._in_a_row} "
                    f"sends in a row failed, last: {failed}): the CAN bus is gone"
                )
        if self._in_a_row == 1:
            log.warning("can backend: host heartbeat send failed (retrying): %s", failed)
        if gone is not None:
            self._on_gone(gone)
