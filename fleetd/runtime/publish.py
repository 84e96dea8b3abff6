"""The daemon's publications: one command per robot, the telemetry line, the status.

:class:`Outputs` declares the publishers and puts on them. Commands go out under
:attr:`Outputs.lock`, the lock of the e-stop latch too: the loop and the e-stop's callback both
publish, and no motion command leaves after an e-stop was received (the loop checks the latch
under the same lock). Every command published, zeros included, is reported to ``sent`` (the
prediction's command history, the deadman watch), so what the robots were told is known.
The commands are put with Zenoh's real-time priority, so that they leave ahead of the telemetry
on the same links. They are not express: zenoh's transmission thread sends them at once anyway
(it sends what is queued whenever it is idle), and an express put writes the message out in the
loop's own thread. Measured with ``make bench``'s end-to-end run, four runs of each, interleaved
on a loaded machine: without express the daemon used 15.3-18.2 % of a core (with: 19.3-22.2 %),
pose-to-command p50 3.0-4.1 ms (with: 4.5-8.8 ms) and 0-5 late ticks in 500 (with: 12-52).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from fleetd.runtime import keys as K

CMD_PRIORITY = zenoh.Priority.REAL_TIME
"""Zenoh priority of the ``cmd`` publications (the highest)."""


class Outputs:
    """The daemon's publishers (declared at construction, undeclared by :meth:`undeclare`).

    Args:
        session: the daemon's Zenoh session.
        keys: the fleet's keys.
        ids: the robot ids, in formation order.
        wall: wall clock [s] (the commands' ``t``).
        sent: called with ``(t [s], u (n, 2))`` after every set of commands published.

    Raises:
        Exception: whatever zenoh raises when a publisher cannot be declared (the daemon turns
            it into a :class:`~fleetd.errors.FleetError`).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: K.Keys,
        ids: list[str],
        wall: Callable[[], float],
        sent: Callable[[float, np.ndarray], None],
    ) -> None:
        self.n = len(ids)
        self.wall = wall
        self.sent = sent
        self.lock = threading.Lock()
        """The e-stop latch and the command publishing."""
        self.seq = 0
        # Commands are the loop's reason to be: ahead of the samples and telemetry on the same
        # links (real-time priority); not express (see the module's docstring).
        self._cmd: list[Any] = [
            session.declare_publisher(keys.cmd(i), priority=CMD_PRIORITY) for i in ids
        ]
        self._status = session.declare_publisher(keys.status)
        self._telemetry = session.declare_publisher(keys.telemetry)

    def commands(
        self, u: np.ndarray, wheels: np.ndarray, pose_seq: list[int | None], tick: int
    ) -> None:
        """Publish one :class:`~fleetd.runtime.keys.CmdMsg` per robot (the caller holds the lock).

        The payload is built as a plain dict with CmdMsg's field names (validating a pydantic
        model per robot per tick costs more than the rest of the publishing).

        Args:
            u: ``(n, 2)`` commands ``v`` [m/s], ``omega`` [rad/s] (finite).
            wheels: ``(n, 2)`` wheel speeds [rad/s] (finite).
            pose_seq: the ``seq`` of each robot's pose the commands come from (None: none).
            tick: the tick that computed them.
        """
        t = self.wall()
        self.seq += 1
        ul, wl = u.tolist(), wheels.tolist()
        finite = math.isfinite(t) and all(
            all(map(math.isfinite, row)) for rows in (ul, wl) for row in rows
        )
        enc = K.encode_finite if finite else K.encode  # else as before: MessageError
        for i, pub in enumerate(self._cmd):
            msg: dict[str, Any] = {
                "t": t,
                "seq": self.seq,
                "v": ul[i][0],
                "omega": ul[i][1],
                "left": wl[i][0],
                "right": wl[i][1],
                "tick": tick,
            }
            if pose_seq[i] is not None:
                msg["pose_seq"] = pose_seq[i]
            pub.put(enc(msg))
        self.sent(t, u)

    def zeros(self, tick: int) -> None:
        """Publish zero commands to every robot (the caller holds the lock)."""
        z = np.zeros((self.n, 2))
        self.commands(z, z, [None] * self.n, tick)

    def telemetry(self, text: str) -> None:
        """Put the tick's telemetry line."""
        self._telemetry.put(text.encode())

    def status(self, payload: bytes) -> None:
        """Put the status."""
        self._status.put(payload)

    def undeclare(self) -> None:
        """Undeclare every publisher (errors ignored: the daemon is shutting down)."""
        for pub in [*self._cmd, self._status, self._telemetry]:
            try:
                pub.undeclare()
            except Exception:
                pass


__all__ = ["CMD_PRIORITY", "Outputs"]
