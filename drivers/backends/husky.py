"""The ``serial`` backend: a Clearpath Husky A200 MCU over a serial port (horizon protocol).

Wiring: the MCU's USB-serial port (``serial.port``, default ``/dev/ttyUSB0``, 115200 8N1), or
``fleet-driver --backend serial --port /dev/ttyUSB1``; ``--simulate`` plays the MCU on a
pseudo-terminal in a thread of the driver process (:mod:`drivers.devices.husky_mcu`).

Behaviour:

- ``open()`` subscribes wheel speeds (request 0x4200) and encoders (0x4800) at
  ``serial.feedback_hz``, the safety system status (0x4010) at ``serial.safety_hz``, and
  sends a zero speed command; it raises
  :class:`~fleetd.errors.DriverError` if the port cannot be opened, if the MCU refuses a
  subscription, or if nothing (no acknowledgment, no data) comes back within
  ``ack_timeout_ms x (retries + 1)`` plus two feedback periods.
- ``set_wheel_speeds(left, right)`` [rad/s] sends one ``SET_DIFF_WHEEL_SPEEDS`` frame: surface
  speeds ``omega r`` [m/s x 100] and ``serial.acceleration`` [m/s^2 x 100] on both wheels.
- Every command and request must be acknowledged (same type; the echoed timestamp tells the
  answer to a replaced older frame from the answer to its replacement) within
  ``ack_timeout_ms``; an unacknowledged frame is resent up to ``retries`` times, a refused
  speed command too, and a result code with the
  bad-checksum bit is resent at once. A newer speed command replaces an unacknowledged one, but
  the acknowledgment deadline runs from the first unacknowledged frame, so a mute MCU is
  noticed whatever the command rate.
- Feedback: ``0x8800`` gives the wheel speeds [mm/s] and the travels [mm] (accumulated wheel
  angles ``travel / r`` [rad], from 0 at the first sample); ``0x8200`` [m/s x 100] is used for
  the speeds only while no encoder data is fresh. A data type missing for half of
  ``feedback_timeout_ms`` is subscribed again (e.g. after an MCU reset).
- The MCU's own safety system (``DATA_SAFETY_SYSTEM`` 0x8010 flags): the e-stop (0x0008) or a
  lockout (0x0002) is reported as ``status().estop`` (the driver publishes it as
  ``state.hardware_estop`` and commands zero, the daemon holds the fleet with the reason);
  the MCU's command timeout (0x0001), current limit (0x0040), no battery (0x0020) and PC pause
  (0x0010) as standing ``status().warnings``. An MCU that refuses the 0x4010 request, or whose
  status is older than ``feedback_timeout_ms``, leaves a warning that its e-stop state is
  unknown.
- Faults (latched, see :meth:`HuskyBackend.status`): no acknowledgment after the resends, a
  speed command refused (NACK) after ``retries`` resends, no feedback for
  ``feedback_timeout_ms``, a serial I/O error. While faulted every speed command sent is zero.
  :meth:`HuskyBackend.clear_fault` subscribes again and succeeds once the MCU acknowledges a
  command and sends data.
- Bytes that are not valid frames (garbage, bad CRC, truncated frames) are skipped and counted
  (``status().counters``), never raised.
- After the process is gone: :meth:`HuskyBackend.zero` (``fleet-driver --zero``) opens the
  port, sends a zero speed command and waits for its acknowledgment.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any

import serial

from drivers.backends import horizon as hz
from drivers.backends.base import BackendStatus, MotorBackend, WheelFeedback, register_backend
from drivers.backends.options import option, robot_section
from drivers.devices.husky_mcu import HuskyMcu
from fleetd.config import FleetConfig, SerialConfig
from fleetd.errors import DriverError, ProtocolError

log = logging.getLogger(__name__)

SIMULATED_WATCHDOG_S = 2.0
"""With ``simulate``, the acknowledgment and feedback deadlines are at least this long [s]."""
TX_BUFFER_BYTES = 4096
"""Most bytes queued for a port that does not take them; beyond, the backlog is dropped."""
CLOSE_FLUSH_S = 0.2
"""How long ``close()`` waits for the port to take its last frames [s]."""
POLL_S = 0.002
"""Sleep between reads while :meth:`HuskyBackend.open` / ``clear_fault`` wait [s]."""


@dataclass
class _Pending:
    """A command or request waiting for its acknowledgment."""

    frame: bytes
    sent_at: float  # monotonic time of the last transmission [s]
    tries: int  # resends so far
    since: float  # first unacknowledged transmission of this type [s]
    superseded: tuple[tuple[int, float], ...] = ()
    """(timestamp [ms], first sent [s]) of the unacknowledged older frames this one replaced."""
    first_sent: float = 0.0  # first transmission of this frame [s]

    @property
    def timestamp(self) -> int:
        """The frame's timestamp, which its acknowledgment echoes [ms]."""
        return int.from_bytes(self.frame[4:8], "little")


@register_backend("serial")
class HuskyBackend(MotorBackend):
    """Husky A200 MCU over a serial port (horizon protocol).

    Options (override the config): ``port`` (str), ``simulate`` (bool: run a simulated MCU on a
    pty in this process).

    Attributes:
        settings: the merged ``serial`` section of this robot.
        sim_mcu: the simulated MCU with ``simulate``, else None.

    """

    def __init__(self, config: FleetConfig, robot_index: int, **options: Any) -> None:
        super().__init__(config, robot_index, **options)
        self.settings: SerialConfig = robot_section(
            config, robot_index, "serial", {"port": options.get("port")}
        )
        self.simulate = bool(option(options, "simulate", False))
        self.sim_mcu: HuskyMcu | None = None
        self.port_name = self.settings.port
        self._radius = self.params.wheel_radius
        self._ser: serial.Serial | None = None
        self._tx = bytearray()  # bytes not yet taken by the port
        self._residual = [0.0, 0.0]  # dithering: speed not yet sent, per wheel [m/s]
        self._parser = hz.FrameParser()
        self._lock = threading.RLock()
        self._t0 = time.monotonic()
        self._pending: dict[int, _Pending] = {}
        self._fault: str | None = None
        self._counters: dict[str, int] = {
            "tx_frames": 0,
            "acks": 0,
            "nacks": 0,
            "resends": 0,
            "unacked": 0,
            "unexpected_acks": 0,
            "bad_payloads": 0,
            "resubscribes": 0,
            "io_errors": 0,
            "tx_overflows": 0,
            "speed_nacks": 0,
            "stale_acks": 0,
        }
        self._last_ack = -1.0  # monotonic [s]
        self._last_data: dict[int, float] = {}
        self._last_sub: dict[int, float] = {}
        self._watch_since = time.monotonic()  # feedback watchdog reference without data [s]
        self._speeds_8200: tuple[float, float, float] | None = None  # left, right [m/s], t
        self._encoders: tuple[float, float, float, float, float] | None = None
        self._travel0: tuple[float, float] | None = None
        self._nack: str | None = None
        self._safety: tuple[int, float] | None = None  # flags, monotonic time [s]
        self._safety_refused: str | None = None
        self._safety_freq = max(1, min(0xFFFE, round(self.settings.safety_hz)))
        s = self.settings
        self._ack_timeout = s.ack_timeout_ms / 1000.0
        self._chain_timeout = self._ack_timeout * (s.retries + 1)
        self._feedback_timeout = s.feedback_timeout_ms / 1000.0
        if self.simulate:  # the MCU shares this process: ride out scheduling stalls
            self._chain_timeout = max(self._chain_timeout, SIMULATED_WATCHDOG_S)
            self._feedback_timeout = max(self._feedback_timeout, SIMULATED_WATCHDOG_S)
        self._freq = max(1, min(0xFFFE, round(s.feedback_hz)))

    # --- hooks --------------------------------------------------------------------------------
    def _open_internal(self) -> None:
        if self.simulate:
            self.sim_mcu = HuskyMcu().start()
            self.port_name = self.sim_mcu.port
        try:
            self._ser = serial.Serial(
                port=self.port_name,
                baudrate=self.settings.baud,
                timeout=0,
            )
            self._ser.reset_input_buffer()
            os.set_blocking(self._ser.fileno(), False)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._stop_sim()
            raise DriverError(f"cannot open serial port {self.port_name!r}: {exc}") from None
        self._t0 = time.monotonic()
        start = time.monotonic()
        with self._lock:
            self._watch_since = start
            self._subscribe(start)
            self._subscribe_safety(start)
            self._send_speeds(0.0, 0.0, start)
        deadline = start + self._chain_timeout + 2.0 / self._freq
        while True:
            now = time.monotonic()
            with self._lock:
                self._pump(now, latch=False)
                if self._nack is not None:
                    reason = self._nack
                    break
                contact = self._last_ack >= start or bool(self._last_data)
                both = all(
                    t in self._last_data for t in (hz.DATA_DIFF_WHEEL_SPEEDS, hz.DATA_ENCODER)
                )
                if contact and (not self._pending or both or now >= deadline):
                    if self._pending and not both:
                        log.warning(
                            "serial backend %s: MCU answered, but not to 0x%s",
                            self.robot_id,
                            ", 0x".join(f"{t:04X}" for t in self._pending),
                        )
                    return
            if now >= deadline:
                reason = (
                    f"no answer from the Husky MCU on {self.port_name} within "
                    f"{1000 * (deadline - start):.0f} ms (check the port, baud "
                    f"{self.settings.baud}, and that the MCU is powered)"
                )
                break
            time.sleep(POLL_S)
        self._close_port()
        self._stop_sim()
        raise DriverError(reason)

    def _set_internal(self, left: float, right: float) -> None:
        with self._lock:
            now = time.monotonic()
            if self._fault is not None:
                left, right = 0.0, 0.0
            self._send_speeds(left, right, now)
            self._pump(now)

    def _read_internal(self) -> WheelFeedback | None:
        with self._lock:
            now = time.monotonic()
            self._pump(now)
            r = self._radius
            enc = self._encoders
            if enc is not None and now - enc[4] <= self._feedback_timeout:
                assert self._travel0 is not None
                return WheelFeedback(
                    left=enc[0] / r,
                    right=enc[1] / r,
                    t=enc[4],
                    left_pos=(enc[2] - self._travel0[0]) / r,
                    right_pos=(enc[3] - self._travel0[1]) / r,
                )
            sp = self._speeds_8200
            if sp is not None:
                return WheelFeedback(left=sp[0] / r, right=sp[1] / r, t=sp[2])
            return None

    def _close_internal(self) -> None:
        with self._lock:
            if self._ser is not None:
                try:
                    for req in (
                        hz.REQUEST_DIFF_WHEEL_SPEEDS,
                        hz.REQUEST_ENCODER,
                        hz.REQUEST_SAFETY_SYSTEM,
                    ):
                        self._write(
                            hz.encode_frame(
                                req, hz.request_payload(hz.UNSUBSCRIBE), self._timestamp()
                            )
                        )
                    deadline = time.monotonic() + CLOSE_FLUSH_S
                    while self._tx and self._ser is not None and time.monotonic() < deadline:
                        time.sleep(POLL_S)
                        self._flush_tx()
                except (serial.SerialException, OSError):
                    pass
            self._close_port()
        self._stop_sim()

    # --- public -------------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Read the port, handle acknowledgments and data, resend, check the watchdogs."""
        with self._lock:
            self._pump(time.monotonic())

    def status(self) -> BackendStatus:
        """Latched fault, the MCU's e-stop / lockout, counters and standing warnings."""
        with self._lock:
            now = time.monotonic()
            counters = dict(self._parser.counters)
            counters.update(self._counters)
            estop = None
            warnings: list[str] = []
            if self._safety_refused is not None:
                warnings.append(f"e-stop state of the Husky MCU unknown: {self._safety_refused}")
            elif self._safety is not None:
                flags, t = self._safety
                if now - t > self._feedback_timeout:
                    warnings.append(
                        "e-stop state of the Husky MCU unknown: no safety status (0x8010) for "
                        f"{1000 * (now - t):.0f} ms"
                    )
                stop = flags & (hz.SAFETY_ESTOP | hz.SAFETY_LOCKOUT)
                if stop:
                    estop = f"Husky MCU: {hz.safety_reason(stop)}"
                rest = flags & ~stop
                if rest:
                    warnings.append(f"Husky MCU safety system: {hz.safety_reason(rest)}")
            elif self._ser is not None and now - self._watch_since > self._feedback_timeout:
                warnings.append("e-stop state of the Husky MCU unknown: no safety status (0x8010)")
            return BackendStatus(
                fault=self._fault, counters=counters, estop=estop, warnings=warnings
            )

    def zero(self) -> str:
        """Stop the wheels without the start-up (``fleet-driver --zero``, after the driver died).

        Opens the port, sends ``SET_DIFF_WHEEL_SPEEDS`` 0 (resent as configured) and waits for
        the MCU's acknowledgment. Returns one summary line.

        Raises:
            DriverError: the port cannot be opened, or the MCU does not acknowledge / refuses.

        """
        if self.simulate:
            self.sim_mcu = HuskyMcu().start()
            self.port_name = self.sim_mcu.port
        try:
            self._ser = serial.Serial(port=self.port_name, baudrate=self.settings.baud, timeout=0)
            self._ser.reset_input_buffer()
            os.set_blocking(self._ser.fileno(), False)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._stop_sim()
            raise DriverError(f"cannot open serial port {self.port_name!r}: {exc}") from None
        try:
            start = time.monotonic()
            with self._lock:
                self._send_speeds(0.0, 0.0, start)
            while True:
                now = time.monotonic()
                with self._lock:
                    self._pump(now, latch=False)
                    if self._fault is not None or self._nack is not None:
                        raise DriverError(str(self._fault or self._nack))
                    if self._last_ack >= start and hz.SET_DIFF_WHEEL_SPEEDS not in self._pending:
                        return f"Husky MCU on {self.port_name}: zero speed acknowledged"
                if now - start > self._chain_timeout:
                    raise DriverError(
                        f"the Husky MCU on {self.port_name} did not acknowledge the zero speed "
                        f"command within {1000 * self._chain_timeout:.0f} ms "
                        f"({self.settings.retries} resends)"
                    )
                time.sleep(POLL_S)
        finally:
            with self._lock:
                self._close_port()
            self._stop_sim()

    def clear_fault(self) -> bool:
        """Subscribe again and wait for an acknowledgment and fresh data; True when healthy."""
        with self._lock:
            if self._fault is None:
                return True
            if self._ser is None:
                return False
            start = time.monotonic()
            self._pending.clear()
            self._last_data.clear()
            self._nack = None
            self._watch_since = start
            self._subscribe(start)
            self._subscribe_safety(start)
            self._send_speeds(0.0, 0.0, start)
        deadline = start + self._chain_timeout + 2.0 / self._freq
        while time.monotonic() < deadline:
            with self._lock:
                self._pump(time.monotonic(), latch=False)
                if self._last_ack >= start and self._last_data:
                    log.info("serial backend %s: fault cleared (%s)", self.robot_id, self._fault)
                    self._fault = None
                    return True
            time.sleep(POLL_S)
        return False

    # --- internals (lock held) ----------------------------------------------------------------
    def _timestamp(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _latch(self, reason: str) -> None:
        if self._fault is None:
            self._fault = reason
            log.error("serial backend %s: %s", self.robot_id, reason)

    def _write(self, frame: bytes) -> None:
        """Queue a frame and write what the port takes now (never blocks the driver loop)."""
        if self._ser is None:
            return
        if len(self._tx) + len(frame) > TX_BUFFER_BYTES:
            self._counters["tx_overflows"] += 1  # the port is stuck: drop the backlog
            self._tx.clear()
        self._tx += frame
        self._counters["tx_frames"] += 1
        self._flush_tx()

    def _flush_tx(self) -> None:
        if self._ser is None or not self._tx:
            return
        try:
            n = os.write(self._ser.fileno(), self._tx)
        except BlockingIOError:
            return
        except OSError as exc:
            self._counters["io_errors"] += 1
            self._tx.clear()
            self._latch(f"serial port {self.port_name} write failed: {exc}")
            return
        del self._tx[:n]

    def _send(self, msg_type: int, payload: bytes, now: float) -> None:
        frame = hz.encode_frame(msg_type, payload, self._timestamp())
        self._write(frame)
        prev = self._pending.get(msg_type)
        older = (*prev.superseded[-7:], (prev.timestamp, prev.first_sent)) if prev else ()
        since = prev.since if prev else now
        self._pending[msg_type] = _Pending(frame, now, 0, since, older, now)

    def _send_speeds(self, left: float, right: float, now: float) -> None:
        r = self._radius
        acc = self.settings.acceleration
        speeds = [left * r, right * r]  # [m/s]
        if self.settings.dither:
            for i in (0, 1):
                if speeds[i] == 0.0:  # a stop is exact
                    self._residual[i] = 0.0
                    continue
                want = speeds[i] + self._residual[i]
                sent = round(want * 100.0) / 100.0
                self._residual[i] = max(-0.01, min(0.01, want - sent))
                speeds[i] = sent
        payload = hz.diff_speeds_payload(hz.DiffSpeeds(speeds[0], speeds[1], acc, acc))
        self._send(hz.SET_DIFF_WHEEL_SPEEDS, payload, now)

    def _subscribe(self, now: float, data_types: tuple[int, ...] | None = None) -> None:
        for data_type in data_types or (hz.DATA_DIFF_WHEEL_SPEEDS, hz.DATA_ENCODER):
            req = data_type - hz.REQUEST_TO_DATA
            self._send(req, hz.request_payload(self._freq), now)
            self._last_sub[data_type] = now

    def _subscribe_safety(self, now: float) -> None:
        self._send(hz.REQUEST_SAFETY_SYSTEM, hz.request_payload(self._safety_freq), now)
        self._last_sub[hz.DATA_SAFETY_SYSTEM] = now

    def _pump(self, now: float, latch: bool = True) -> None:
        """Read everything available, handle it, resend, check deadlines."""
        ser = self._ser
        if ser is None:
            return
        self._flush_tx()
        for _ in range(64):
            try:
                n = ser.in_waiting
                chunk = ser.read(n) if n else b""
            except (serial.SerialException, OSError) as exc:
                self._counters["io_errors"] += 1
                self._latch(f"serial port {self.port_name} read failed: {exc}")
                return
            if not chunk:
                break
            for frame in self._parser.feed(chunk):
                self._handle(frame, now)
        self._resend(now, latch)
        if not latch:
            return
        newest = max(self._last_data.values(), default=self._watch_since)
        if now - newest > self._feedback_timeout:
            self._latch(
                f"no feedback from the Husky MCU on {self.port_name} for "
                f"{(now - newest) * 1000:.0f} ms"
            )
        for data_type in (hz.DATA_DIFF_WHEEL_SPEEDS, hz.DATA_ENCODER):
            last = self._last_data.get(data_type, self._last_sub.get(data_type, now))
            since_sub = now - self._last_sub.get(data_type, now)
            req = data_type - hz.REQUEST_TO_DATA
            if (
                now - last > self._feedback_timeout / 2
                and since_sub > self._feedback_timeout / 2
                and req not in self._pending
            ):
                self._counters["resubscribes"] += 1
                self._subscribe(now, (data_type,))
        last_safety = self._safety[1] if self._safety is not None else None
        since_sub = now - self._last_sub.get(hz.DATA_SAFETY_SYSTEM, now)
        if (
            self._safety_refused is None
            and (last_safety is None or now - last_safety > self._feedback_timeout / 2)
            and since_sub > self._feedback_timeout / 2
            and hz.REQUEST_SAFETY_SYSTEM not in self._pending
        ):
            self._counters["resubscribes"] += 1
            self._subscribe_safety(now)

    def _resend(self, now: float, latch: bool) -> None:
        for msg_type, p in list(self._pending.items()):
            if now - p.since > self._chain_timeout:
                del self._pending[msg_type]
                self._counters["unacked"] += 1
                if latch:
                    self._latch(
                        f"the Husky MCU on {self.port_name} did not acknowledge 0x{msg_type:04X} "
                        f"within {self._chain_timeout * 1000:.0f} ms "
                        f"({self.settings.retries} resends)"
                    )
            elif now - p.sent_at > self._ack_timeout and p.tries < self.settings.retries:
                self._write(p.frame)
                p.sent_at = now
                p.tries += 1
                self._counters["resends"] += 1

    def _handle(self, frame: hz.Frame, now: float) -> None:
        if not frame.is_data:
            self._handle_ack(frame, now)
            return
        try:
            if frame.type == hz.DATA_ENCODER:
                enc = hz.parse_encoders(frame.payload)
                if len(enc.travels) < 2:
                    raise ProtocolError(f"{len(enc.travels)} encoders, 2 needed")
                if self._travel0 is None:
                    self._travel0 = (enc.travels[0], enc.travels[1])
                self._encoders = (enc.speeds[0], enc.speeds[1], enc.travels[0], enc.travels[1], now)
            elif frame.type == hz.DATA_DIFF_WHEEL_SPEEDS:
                sp = hz.parse_diff_speeds(frame.payload)
                self._speeds_8200 = (sp.left, sp.right, now)
            elif frame.type == hz.DATA_SAFETY_SYSTEM:
                flags = hz.parse_safety(frame.payload)
                before = self._safety[0] if self._safety is not None else 0
                stop = hz.SAFETY_ESTOP | hz.SAFETY_LOCKOUT
                if flags & stop and not before & stop:
                    log.warning(
                        "serial backend %s: Husky MCU e-stop: %s",
                        self.robot_id,
                        hz.safety_reason(flags),
                    )
                self._safety = (flags, now)
                return
            else:
                return
        except ProtocolError as exc:
            self._counters["bad_payloads"] += 1
            log.debug("serial backend: bad 0x%04X payload: %s", frame.type, exc)
            return
        self._last_data[frame.type] = now

    def _handle_ack(self, frame: hz.Frame, now: float) -> None:
        p = self._pending.get(frame.type)
        if p is None:
            self._counters["unexpected_acks"] += 1
            return
        older = [ts for ts, _ in p.superseded]
        if frame.timestamp != p.timestamp and frame.timestamp in older:
            # The answer to an older frame that a newer one of the same type replaced (its
            # timestamp tells them apart): the newer frame still waits, its deadline now runs
            # from the first frame sent after the answered one.
            self._counters["stale_acks"] += 1
            self._last_ack = now
            i = older.index(frame.timestamp)
            rest = p.superseded[i + 1 :]
            p.since = rest[0][1] if rest else p.first_sent
            p.superseded = rest
            return
        del self._pending[frame.type]
        try:
            code = hz.parse_ack(frame.payload)
        except ProtocolError:
            self._counters["bad_payloads"] += 1
            self._pending[frame.type] = p
            return
        self._last_ack = now
        if code == hz.ACK_OK:
            self._counters["acks"] += 1
            return
        self._counters["nacks"] += 1
        speed = frame.type == hz.SET_DIFF_WHEEL_SPEEDS
        if speed:
            self._counters["speed_nacks"] += 1
        if (speed or code & hz.ACK_BAD_CHECKSUM) and p.tries < self.settings.retries:
            self._write(p.frame)
            self._pending[frame.type] = _Pending(
                p.frame, now, p.tries + 1, p.since, p.superseded, p.first_sent
            )
            self._counters["resends"] += 1
            return
        reason = f"the Husky MCU refused 0x{frame.type:04X}: {hz.ack_reason(code)}"
        if speed:
            reason = (
                f"the Husky MCU refused the speed command 0x0200 after {p.tries} resends: "
                f"{hz.ack_reason(code)}"
            )
            self._nack = reason
            self._latch(reason)
            return
        log.warning("serial backend %s: %s", self.robot_id, reason)
        if frame.type == hz.REQUEST_SAFETY_SYSTEM:
            self._safety_refused = f"0x4010 refused: {hz.ack_reason(code)}"
            return
        if frame.is_request:
            self._nack = reason

    def _close_port(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
            self._ser = None
        self._parser.flush()

    def _stop_sim(self) -> None:
        if self.sim_mcu is not None:
            self.sim_mcu.stop()
