"""A simulated Clearpath Husky A200 MCU on a pseudo-terminal, speaking the horizon protocol.

The MCU owns the master side of an ``os.openpty()`` pair; a backend opens :attr:`HuskyMcu.port`
(the slave's path, e.g. ``/dev/pts/7``) with pyserial, exactly as it would open a real
``/dev/ttyUSB0``. A thread of the calling process plays the MCU:

- it acknowledges every command and request with a frame of the same type and timestamp and a
  u16 result (0 accepted, 0x02 unknown type, 0x04 bad payload length, 0x20 frequency too high);
- ``SET_DIFF_WHEEL_SPEEDS`` (0x0200) sets the wheel targets [m/s] and accelerations [m/s^2];
- requests 0x4200 / 0x4800 subscribe ``0x8200`` (speeds, accelerations) / ``0x8800`` (encoder
  travels [mm], speeds [mm/s]) at the requested frequency [Hz] (0 = once, 0xFFFF = stop);
- request 0x4010 subscribes ``0x8010`` (safety system status: u16 flags, 0x0008 e-stop, 0x0001
  command timeout, ...);
- each wheel follows its target with first-order dynamics (time constant ``tau`` [s]) whose
  rate of change is limited by the commanded acceleration (0 = unlimited);
- the e-stop (:meth:`press_estop` / :meth:`release_estop`) cuts the motors: targets 0, speed
  commands acknowledged but ignored, flag 0x0008 set; released, the wheels stay at 0 until the
  next speed command;
- with ``command_timeout`` [s] set, no speed command for that long stops the wheels and sets
  flag 0x0001 until the next one (the real MCU's timeout value is not public, so the default
  is off; see docs/backends.md).

Faults to inject: :meth:`corrupt_crc` (outgoing frames with a broken CRC), :meth:`drop_acks`,
:meth:`nack_speeds` (refuse speed commands), :meth:`send_garbage`, :meth:`truncate_next`, and
:meth:`set_silent` (no acks, no data).
Everything the MCU received is kept in :attr:`received` (decoded) and :attr:`received_raw`.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

from drivers.backends import horizon as hz
from fleetd.errors import ProtocolError

MAX_FREQUENCY_HZ = 1000
"""Subscriptions faster than this are refused with ``ACK_OVER_FREQ``."""


@dataclass
class _Subscription:
    period: float  # [s]
    next_due: float  # monotonic [s]


class HuskyMcu:
    """A Husky MCU on a pty, run by a thread (:meth:`start` / :meth:`stop`, or ``with``).

    Args:
        tau: first-order time constant of each wheel [s].
        rate_hz: simulation step rate [Hz].
        start_travel: initial encoder travels ``(left, right)`` [m].
        command_timeout: stop the wheels after this long without a speed command [s] (None =
            never).

    """

    def __init__(
        self,
        tau: float = 0.05,
        rate_hz: float = 200.0,
        start_travel: tuple[float, float] = (0.0, 0.0),
        command_timeout: float | None = None,
    ) -> None:
        if tau <= 0 or rate_hz <= 0:
            raise ValueError(f"tau and rate_hz must be > 0, got {tau}, {rate_hz}")
        self.tau = tau
        self.dt = 1.0 / rate_hz
        self._lock = threading.Lock()
        self._target = [0.0, 0.0]  # [m/s]
        self._accel_cmd = [0.0, 0.0]  # [m/s^2], 0 = unlimited
        self._speed = [0.0, 0.0]  # [m/s]
        self._accel = [0.0, 0.0]  # measured [m/s^2]
        self._travel = [float(start_travel[0]), float(start_travel[1])]  # [m]
        self._subs: dict[int, _Subscription] = {}
        self._once: list[int] = []  # data types to send once, at the next step
        self._parser = hz.FrameParser()
        self._t0 = time.monotonic()
        self._silent = False
        self._corrupt = 0
        self._truncate = 0
        self._drop_acks = 0
        self._garbage = bytearray()
        self._flags = 0  # safety system flags
        self._nack_speeds = 0
        self.command_timeout = command_timeout
        self._last_cmd = time.monotonic()
        self.received: deque[hz.Frame] = deque(maxlen=5000)
        self.received_raw: deque[bytes] = deque(maxlen=5000)
        self.counters: dict[str, int] = {
            "acks": 0,
            "nacks": 0,
            "data_sent": 0,
            "tx_dropped": 0,
        }
        self._master: int | None = None
        self._slave: int | None = None
        self._port = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # --- lifecycle ----------------------------------------------------------------------------
    @property
    def port(self) -> str:
        """Path of the pty's slave side, to open with pyserial."""
        return self._port

    def start(self) -> HuskyMcu:
        """Open the pty and start the MCU thread."""
        if self._thread is not None:
            return self
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass unchanged
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._port = os.ttyname(slave)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="husky-mcu-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the pty. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> HuskyMcu:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- state and fault injection ------------------------------------------------------------
    def wheel_speeds(self) -> tuple[float, float]:
        """Return the current wheel surface speeds ``(left, right)`` [m/s]."""
        with self._lock:
            return (self._speed[0], self._speed[1])

    def targets(self) -> tuple[float, float]:
        """Last commanded wheel speeds ``(left, right)`` [m/s]."""
        with self._lock:
            return (self._target[0], self._target[1])

    def travels(self) -> tuple[float, float]:
        """Return the encoder travels ``(left, right)`` [m]."""
        with self._lock:
            return (self._travel[0], self._travel[1])

    def subscriptions(self) -> dict[int, float]:
        """Active subscriptions: data type -> frequency [Hz]."""
        with self._lock:
            return {t: 1.0 / s.period for t, s in self._subs.items()}

    def parser_counters(self) -> dict[str, int]:
        """Return what the MCU's own parser skipped (bad frames sent by the host)."""
        with self._lock:
            return dict(self._parser.counters)

    def set_silent(self, silent: bool) -> None:
        """Silence: no acknowledgments and no data until un-silenced (input is still read)."""
        with self._lock:
            self._silent = silent

    def corrupt_crc(self, n: int) -> None:
        """Break the CRC of the next ``n`` frames sent."""
        with self._lock:
            self._corrupt += n

    def truncate_next(self, n: int) -> None:
        """Cut the next ``n`` frames sent in half."""
        with self._lock:
            self._truncate += n

    def drop_acks(self, n: int) -> None:
        """Do not acknowledge the next ``n`` commands or requests (they still take effect)."""
        with self._lock:
            self._drop_acks += n

    def press_estop(self) -> None:
        """Press the robot's e-stop: motors cut, flag 0x0008 in the safety status."""
        with self._lock:
            self._flags |= hz.SAFETY_ESTOP
            self._target = [0.0, 0.0]
            self._accel_cmd = [0.0, 0.0]

    def release_estop(self) -> None:
        """Release the e-stop (the wheels stay at 0 until the next speed command)."""
        with self._lock:
            self._flags &= ~hz.SAFETY_ESTOP

    @property
    def safety_flags(self) -> int:
        """The safety system flags the MCU reports (0x8010)."""
        with self._lock:
            return self._flags

    def nack_speeds(self, n: int) -> None:
        """Refuse the next ``n`` speed commands (result 0x08 "value out of range")."""
        with self._lock:
            self._nack_speeds += n

    def send_garbage(self, data: bytes) -> None:
        """Write ``data`` raw to the host before the next frame."""
        with self._lock:
            self._garbage.extend(data)

    # --- the MCU ------------------------------------------------------------------------------
    def _timestamp(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _write(self, frame: bytes) -> None:
        """Send one frame (called with the lock held), applying injected faults."""
        if self._master is None:
            return
        out = bytearray()
        if self._garbage:
            out += self._garbage
            self._garbage.clear()
        data = bytearray(frame)
        if self._corrupt > 0:
            self._corrupt -= 1
            data[-1] ^= 0xFF
        if self._truncate > 0:
            self._truncate -= 1
            data = data[: len(data) // 2]
        out += data
        try:
            os.write(self._master, bytes(out))
        except (BlockingIOError, OSError):
            self.counters["tx_dropped"] += 1

    def _handle(self, frame: hz.Frame, now: float) -> None:
        """React to one frame from the host (lock held)."""
        self.received.append(frame)
        self.received_raw.append(frame.encode())
        if frame.is_data:
            return
        result = hz.ACK_OK
        if frame.type == hz.SET_DIFF_WHEEL_SPEEDS:
            try:
                cmd = hz.parse_diff_speeds(frame.payload)
            except ProtocolError:
                result = hz.ACK_BAD_FORMAT
            else:
                if self._nack_speeds > 0:
                    self._nack_speeds -= 1
                    result = 0x08  # value out of range
                elif not self._flags & hz.SAFETY_ESTOP:
                    self._target = [cmd.left, cmd.right]
                    self._accel_cmd = [abs(cmd.left_accel), abs(cmd.right_accel)]
                    self._last_cmd = now
                    self._flags &= ~hz.SAFETY_TIMEOUT
        elif frame.type in (
            hz.REQUEST_DIFF_WHEEL_SPEEDS,
            hz.REQUEST_ENCODER,
            hz.REQUEST_SAFETY_SYSTEM,
        ):
            try:
                freq = hz.parse_request(frame.payload)
            except ProtocolError:
                result = hz.ACK_BAD_FORMAT
            else:
                data_type = frame.type + hz.REQUEST_TO_DATA
                if freq == hz.UNSUBSCRIBE:
                    self._subs.pop(data_type, None)
                elif freq == hz.SUBSCRIBE_ONCE:
                    self._subs.pop(data_type, None)
                    self._once.append(data_type)
                elif freq > MAX_FREQUENCY_HZ:
                    result = hz.ACK_OVER_FREQ
                else:
                    self._subs[data_type] = _Subscription(1.0 / freq, now)
        else:
            result = hz.ACK_BAD_TYPE
        if frame.flags & hz.FLAG_NO_ACK or self._silent:
            return
        if self._drop_acks > 0:
            self._drop_acks -= 1
            return
        self.counters["acks" if result == hz.ACK_OK else "nacks"] += 1
        self._write(hz.encode_frame(frame.type, hz.ack_payload(result), frame.timestamp))

    def _data_frame(self, data_type: int) -> bytes:
        if data_type == hz.DATA_SAFETY_SYSTEM:
            payload = hz.safety_payload(self._flags)
        elif data_type == hz.DATA_DIFF_WHEEL_SPEEDS:
            payload = hz.diff_speeds_payload(
                hz.DiffSpeeds(self._speed[0], self._speed[1], self._accel[0], self._accel[1])
            )
        else:
            payload = hz.encoders_payload(hz.Encoders(tuple(self._travel), tuple(self._speed)))
        return hz.encode_frame(data_type, payload, self._timestamp())

    def _integrate(self, dt: float, now: float) -> None:
        if (
            self.command_timeout is not None
            and now - self._last_cmd > self.command_timeout
            and not self._flags & hz.SAFETY_TIMEOUT
        ):
            self._flags |= hz.SAFETY_TIMEOUT
            self._target = [0.0, 0.0]
        if self._flags & hz.SAFETY_ESTOP:  # motors cut: no acceleration limit applies
            self._accel_cmd = [0.0, 0.0]
        alpha = 1.0 - math.exp(-dt / self.tau)
        for i in (0, 1):
            dv = (self._target[i] - self._speed[i]) * alpha
            limit = self._accel_cmd[i] * dt
            if limit > 0.0:
                dv = max(-limit, min(limit, dv))
            v0 = self._speed[i]
            self._speed[i] = v0 + dv
            self._accel[i] = dv / dt
            self._travel[i] += 0.5 * (v0 + self._speed[i]) * dt

    def _run(self) -> None:
        last = time.monotonic()
        assert self._master is not None
        master = self._master
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master], [], [], self.dt)
            except (OSError, ValueError):
                break
            chunk = b""
            if ready:
                try:
                    chunk = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    chunk = b""
                except OSError:  # slave side closed and gone
                    time.sleep(self.dt)
                    chunk = b""
            now = time.monotonic()
            with self._lock:
                if chunk:
                    for frame in self._parser.feed(chunk):
                        self._handle(frame, now)
                dt = now - last
                if dt >= self.dt:
                    self._integrate(dt, now)
                    last = now
                if self._silent:
                    self._once.clear()
                    continue
                for data_type in self._once:
                    self._write(self._data_frame(data_type))
                    self.counters["data_sent"] += 1
                self._once.clear()
                for data_type, sub in self._subs.items():
                    if now >= sub.next_due:
                        self._write(self._data_frame(data_type))
                        self.counters["data_sent"] += 1
                        sub.next_due = max(sub.next_due + sub.period, now - sub.period)
        self._drain(master)

    def _drain(self, master: int) -> None:
        """Handle what the host wrote before the MCU stopped (e.g. its last commands)."""
        for _ in range(64):
            try:
                chunk = os.read(master, 4096)
            except OSError:  # BlockingIOError: nothing left
                return
            if not chunk:
                return
            with self._lock:
                for frame in self._parser.feed(chunk):
                    self._handle(frame, time.monotonic())
