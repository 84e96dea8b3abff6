"""The ``can`` backend: one CiA 402 (CANopen drive profile) node per wheel, canopen on python-can.

Wiring: both drives on one CAN bus (``can.interface`` / ``can.channel`` / ``can.bitrate``, e.g.
``socketcan`` on ``can0`` at 500 kbit/s, or ``fleet-driver --interface pcan --channel
PCAN_USBBUS1``), node ids ``can.node_left`` / ``can.node_right``. ``--simulate`` starts two
simulated drives (:mod:`drivers.devices.cia402_sim`) in the driver process on a private
``virtual`` channel.

Start-up (:meth:`Cia402Backend.open`): the host's own heartbeat starts (COB-ID ``0x700 +
can.host_node_id``, one byte 0x05 = OPERATIONAL, every ``can.host_heartbeat_ms``, only while
the driver loop is alive: :meth:`Cia402Backend._start_host_heartbeat`), then for
each drive:

1. NMT PRE-OPERATIONAL; heartbeat producer 0x1017 = ``can.heartbeat_period_ms`` by SDO (a node
   that does not answer is a :class:`~fleetd.errors.DriverError` naming it);
2. the drive's watchdog of the host: consumer heartbeat time 0x1016:01 = ``(host_node_id << 16)
   | host_timeout_ms`` (CiA 301), abort connection option code 0x6007 = 3 (quick stop), both
   read back (and 0x1016:00 must be >= 1). Refused or read back different: a DriverError naming
   the object and what came back, or with ``can.require_drive_watchdog: false`` a logged
   warning and a standing entry of ``status().warnings``;
3. PDOs by SDO: RPDO1 (``0x200 + id``) = target velocity 0x60FF; TPDO1 (``0x180 + id``) =
   statusword 0x6041 + velocity actual 0x606C; TPDO2 (``0x280 + id``) = position actual 0x6064;
   synchronous (type 1) when ``can.sync_period_ms`` > 0, else asynchronous (type 255) with an
   event timer of ``can.pdo_period_ms``;
4. max profile velocity 0x607F = the robot's largest wheel speed ``max(|wheel_speed_max|,
   |wheel_speed_min|)`` in drive units (rounded up), read back; modes of operation 0x6060 = 3
   (profile velocity), confirmed by 0x6061 (modes of operation display) within
   ``can.state_timeout_ms``; target velocity 0;
5. NMT OPERATIONAL, confirmed by the drive's heartbeat;
6. the 402 state machine: fault reset (0x80) if in FAULT, then 0x06 -> READY TO SWITCH ON,
   0x07 -> SWITCHED ON, 0x0F -> OPERATION ENABLED, each within ``can.state_timeout_ms``.

Then SYNC is produced every ``can.sync_period_ms`` if configured. Each
:meth:`~MotorBackend.set_wheel_speeds` writes the targets by RPDO; TPDOs bring the statusword,
velocity and position back, and the heartbeat consumer watches both drives.

Units: wheel ``omega`` [rad/s] <-> drive velocity [drive units]:
``v = sign * omega / (2 pi) * counts_per_rev * gear_ratio * velocity_units_per_count``; the
position actual [counts] -> wheel angle ``sign * counts / (counts_per_rev * gear_ratio) * 2 pi``
[rad], unwrapped across int32 roll-over and counted from 0 at the first sample.

Faults (latched): a statusword with the fault bit or in any 402 state other than OPERATION
ENABLED (QUICK STOP ACTIVE after the drive's own watchdog fired, SWITCH ON DISABLED, NOT READY
TO SWITCH ON, ...; the reason names the state), an EMCY (other than "error reset"), a
heartbeat older than ``can.heartbeat_timeout_ms``, a drive leaving NMT OPERATIONAL, a failed
CAN send. On the fault both drives get target velocity 0 at once (from the receiving thread),
every later command is sent as 0, and :meth:`Cia402Backend.clear_fault` must succeed (fault
reset, start-up again, both drives OPERATION ENABLED) before the robot moves again. The check
of the latch and the send of a command are one step under the backend's lock, so the zero of
a fault latched by the receiving thread is always the last target on the bus.

After the process is gone: :meth:`Cia402Backend.zero` (``fleet-driver --zero``) opens the bus
without the start-up and sends each drive target 0, quick stop, disable voltage. While nothing
runs at all (host power loss, a hung process), the drives' own watchdog (0x1016 / 0x6007)
quick-stops them ``can.host_timeout_ms`` after the last host heartbeat.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

import can
import canopen
from canopen.emcy import EmcyError

from drivers.backends.base import BackendStatus, MotorBackend, WheelFeedback, register_backend
from drivers.backends.options import option, robot_section
from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State, decode_state
from drivers.devices.cia402_sim import Cia402Drive
from fleetd.config import CanConfig, FleetConfig
from fleetd.errors import ConfigError, DriverError

log = logging.getLogger(__name__)

NMT_OPERATIONAL = 5
_NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_I32 = (-(1 << 31), (1 << 31) - 1)
SIMULATED_HEARTBEAT_TIMEOUT_S = 2.0
"""With ``simulate``, the heartbeat timeout and the drives' host timeout are at least this
long [s]."""
NOTIFIER_CYCLE_S = 0.05
"""Wake-up period of canopen's receive thread, which bounds how long ``close()`` takes [s]."""
POLL_S = 0.003
"""Statusword polling interval during state transitions [s]."""


@dataclass(frozen=True)
class DriveUnits:
    """Conversion between wheel angles/speeds and drive units.

    Attributes:
        counts_per_rev: encoder counts per motor revolution [counts].
        gear_ratio: motor revolutions per wheel revolution [-].
        velocity_units_per_count: drive velocity unit per count/s [-].
    """

    counts_per_rev: float
    gear_ratio: float
    velocity_units_per_count: float

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per wheel radian [counts/rad]."""
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    def to_drive_velocity(self, omega: float, sign: int) -> int:
        """Wheel speed [rad/s] -> target velocity [drive units], rounded, saturated to int32."""
        x = sign * omega * self.counts_per_rad * self.velocity_units_per_count
        if not math.isfinite(x):
            return 0
        return int(max(_I32[0], min(_I32[1], round(x))))

    def from_drive_velocity(self, value: float, sign: int) -> float:
        """Velocity actual [drive units] -> wheel speed [rad/s]."""
        return sign * value / self.velocity_units_per_count / self.counts_per_rad

    def from_counts(self, counts: float, sign: int) -> float:
        """Position [counts] -> wheel angle [rad]."""
        return sign * counts / self.counts_per_rad


@dataclass
class _Wheel:
    """One drive and what it last reported."""

    side: str
    node_id: int
    sign: int
    node: canopen.RemoteNode
    statusword: int | None = None
    velocity: int | None = None
    tpdo_t: float | None = None  # monotonic [s]
    position_raw: int | None = None
    position_acc: int = 0  # unwrapped counts since the first sample
    position_t: float | None = None
    heartbeat_t: float | None = None
    nmt_state: int | None = None

    @property
    def name(self) -> str:
        """``CAN node <id> (<side>)``."""
        return f"CAN node {self.node_id} ({self.side})"


def check_can_settings(settings: CanConfig, where: str) -> None:
    """Cross-field checks of a merged ``can`` section.

    Raises:
        ConfigError: equal node ids (drives or host), a heartbeat period not shorter than its
            timeout, or a host heartbeat period more than half of ``host_timeout_ms``.

    """
    if settings.node_left == settings.node_right:
        raise ConfigError(
            f"{where}: can.node_left and can.node_right are both {settings.node_left}"
        )
    if settings.host_node_id in (settings.node_left, settings.node_right):
        raise ConfigError(
            f"{where}: can.host_node_id ({settings.host_node_id}) is also a drive's node id"
        )
    if 2 * settings.host_heartbeat_ms > settings.host_timeout_ms:
        raise ConfigError(
            f"{where}: can.host_heartbeat_ms ({settings.host_heartbeat_ms}) must be at most "
            f"half of can.host_timeout_ms ({settings.host_timeout_ms})"
        )
    if settings.heartbeat_period_ms >= settings.heartbeat_timeout_ms:
        raise ConfigError(
            f"{where}: can.heartbeat_period_ms ({settings.heartbeat_period_ms}) must be less "
            f"than can.heartbeat_timeout_ms ({settings.heartbeat_timeout_ms})"
        )


@register_backend("can")
class Cia402Backend(MotorBackend):
    """Two CiA 402 drives (left, right wheel) on a CAN bus.

    Options (override the config): ``interface``, ``channel`` (python-can), ``simulate`` (bool:
    simulated drives on a private ``virtual`` channel in this process).

    Attributes:
        settings: the merged ``can`` section of this robot (with the options applied).
        units: the unit conversion.
        sim_drives: ``[left, right]`` simulated drives with ``simulate``, else empty.
    """

    def __init__(self, config: FleetConfig, robot_index: int, **options: Any) -> None:
        super().__init__(config, robot_index, **options)
        self.simulate = bool(option(options, "simulate", False))
        overrides: dict[str, Any] = {
            "interface": options.get("interface"),
            "channel": options.get("channel"),
        }
        if self.simulate:
            overrides["interface"] = "virtual"
            overrides["channel"] = f"fleetd-sim-{self.robot_id}-{os.getpid()}-{id(self):x}"
        self.settings: CanConfig = robot_section(config, robot_index, "can", overrides)
        check_can_settings(self.settings, f"robots.{robot_index} ({self.robot_id})")
        s = self.settings
        self.units = DriveUnits(s.counts_per_rev, s.gear_ratio, s.velocity_units_per_count)
        self.sim_drives: list[Cia402Drive] = []
        self.network: canopen.Network | None = None
        self._wheels: list[_Wheel] = []
        self._lock = threading.RLock()
        self._fault: str | None = None
        self._armed = False
        self._hb_timeout = s.heartbeat_timeout_ms / 1000.0
        self.host_timeout_ms = s.host_timeout_ms
        """Consumer heartbeat time written to the drives' 0x1016:01 [ms]."""
        if self.simulate:  # the drives share this process: ride out scheduling stalls
            self._hb_timeout = max(self._hb_timeout, SIMULATED_HEARTBEAT_TIMEOUT_S)
            self.host_timeout_ms = max(
                self.host_timeout_ms, round(1000 * SIMULATED_HEARTBEAT_TIMEOUT_S)
            )
        self._host_heartbeat: Any = None  # (stop event, thread) of the host heartbeat
        self._busy = 0  # > 0 while the backend brings drives up (open, clear_fault)
        self._loop_seen = time.monotonic()  # the driver loop's last sign of life [s]
        self._warnings: list[str] = []
        self._state_timeout = s.state_timeout_ms / 1000.0
        self._counters: dict[str, int] = {
            "rpdo_tx": 0,
            "tpdo_rx": 0,
            "emcy": 0,
            "heartbeats": 0,
            "faults": 0,
            "fault_resets": 0,
            "can_errors": 0,
        }

    def _connect(self) -> canopen.Network:
        """Start the simulated drives (``simulate``) and connect to the bus (``self.network``).

        Raises:
            DriverError: the bus cannot be opened (the simulated drives are stopped again).
        """
        s = self.settings
        if self.simulate:
            self.sim_drives = [
                Cia402Drive(
                    s.channel, node_id, velocity_units_per_count=s.velocity_units_per_count
                ).start()
                for node_id in (s.node_left, s.node_right)
            ]
        net = canopen.Network()
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S  # receive-thread wake-up: fast shutdown
        try:
            net.connect(interface=s.interface, channel=s.channel, bitrate=s.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            self._stop_sims()
            raise DriverError(
                f"cannot open CAN bus {s.interface}:{s.channel} at {s.bitrate} bit/s: {exc}"
            ) from None
        self.network = net
        return net

    # --- hooks --------------------------------------------------------------------------------
    def _open_internal(self) -> None:
        s = self.settings
        net = self._connect()
        self._busy += 1
        try:
            self._add_wheels(net)
            for wheel in self._wheels:
                self._subscribe(wheel)
            self._start_host_heartbeat()
            for wheel in self._wheels:
                self._bring_up(wheel)
            if s.sync_period_ms > 0:
                net.sync.start(s.sync_period_ms / 1000.0)
        except Exception:
            self._stop_host_heartbeat()
            self._shutdown_network()
            self._stop_sims()
            self._wheels.clear()
            raise
        finally:
            self._busy -= 1
            self._loop_seen = time.monotonic()
        with self._lock:
            self._armed = True

    def _set_internal(self, left: float, right: float) -> None:
        # One step under the lock: a fault latched by the notifier thread (which takes the
        # lock to latch and to send its zeros) lands either before the check (then these
        # targets are zeros) or after the sends (then its zeros follow them on the bus).
        self._loop_seen = time.monotonic()  # the driver loop is alive (the host heartbeat)
        with self._lock:
            self._check(time.monotonic())
            if self._fault is not None:
                left, right = 0.0, 0.0
            for wheel, omega in zip(self._wheels, (left, right), strict=True):
                self._send_target(wheel, self.units.to_drive_velocity(omega, wheel.sign))

    def _read_internal(self) -> WheelFeedback | None:
        self._check(time.monotonic())
        with self._lock:
            if len(self._wheels) != 2:
                return None
            wl, wr = self._wheels
            if wl.velocity is None or wr.velocity is None:
                return None
            assert wl.tpdo_t is not None and wr.tpdo_t is not None
            u = self.units
            times = [wl.tpdo_t, wr.tpdo_t]
            if wl.position_t is not None and wr.position_t is not None:
                times += [wl.position_t, wr.position_t]
            have_pos = len(times) == 4
            return WheelFeedback(
                left=u.from_drive_velocity(wl.velocity, wl.sign),
                right=u.from_drive_velocity(wr.velocity, wr.sign),
                t=max(times),
                left_pos=u.from_counts(wl.position_acc, wl.sign) if have_pos else None,
                right_pos=u.from_counts(wr.position_acc, wr.sign) if have_pos else None,
            )

    def _close_internal(self) -> None:
        with self._lock:
            self._armed = False
        net = self.network
        if net is not None:
            net.sync.stop()
            now = time.monotonic()
            for wheel in self._wheels:
                if wheel.heartbeat_t is not None and now - wheel.heartbeat_t < self._hb_timeout:
                    try:  # power stage off: READY TO SWITCH ON
                        wheel.node.sdo[od402.CONTROLWORD].raw = od402.CW_SHUTDOWN
                    except Exception as exc:
                        log.debug("%s: shutdown controlword failed: %s", wheel.name, exc)
        self._stop_host_heartbeat()
        self._shutdown_network()
        self._stop_sims()

    # --- public -------------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Check the heartbeats (the bus is read by canopen's notifier thread)."""
        self._loop_seen = time.monotonic()
        self._check(time.monotonic())

    def status(self) -> BackendStatus:
        """Latched fault (None when healthy), counters and standing warnings.

        A warning stands while a drive runs without its host watchdog (with
        ``can.require_drive_watchdog: false``).
        """
        self._check(time.monotonic())
        with self._lock:
            return BackendStatus(
                fault=self._fault, counters=dict(self._counters), warnings=list(self._warnings)
            )

    def clear_fault(self) -> bool:
        """Fault-reset and start both drives again; True when both are OPERATION ENABLED."""
        with self._lock:
            if self._fault is None:
                return True
            if self.network is None:
                return False
            self._armed = False
            reason = self._fault
        self._busy += 1  # the host heartbeat goes on while the drives are brought up again
        try:
            for wheel in self._wheels:
                self._send_target(wheel, 0)
            for wheel in self._wheels:
                self._bring_up(wheel)
            for wheel in self._wheels:
                state = self._read_state(wheel)
                if state != State.OPERATION_ENABLED:
                    raise DriverError(f"{wheel.name} is {state}, not OPERATION_ENABLED")
        except DriverError as exc:
            log.warning("can backend %s: clear_fault failed: %s", self.robot_id, exc)
            with self._lock:
                self._armed = True
            return False
        finally:
            self._busy -= 1
            self._loop_seen = time.monotonic()
        with self._lock:
            self._fault = None
            self._armed = True
        log.info("can backend %s: fault cleared (%s)", self.robot_id, reason)
        self._check(time.monotonic())
        with self._lock:
            return self._fault is None

    def zero(self) -> str:
        """Stop the drives without the start-up (``fleet-driver --zero``, after the driver died).

        Opens the bus, and for each drive: RPDO1 target 0, then by SDO target velocity 0x60FF =
        0, controlword quick stop (0x02), a wait of up to ``can.state_timeout_ms`` for the
        velocity actual 0x606C to reach 0, controlword disable voltage (0x00). Nothing is
        enabled, no heartbeat is produced. Returns one summary line.

        Raises:
            DriverError: the bus cannot be opened or a drive does not answer (naming it; the
                other drive was still stopped).

        """
        net = self._connect()
        done: list[str] = []
        failed: list[str] = []
        try:
            self._add_wheels(net)
            for wheel in self._wheels:  # the fast path first: both targets 0 by RPDO
                self._send_target(wheel, 0)
            for wheel in self._wheels:
                try:
                    done.append(self._zero_drive(wheel))
                except DriverError as exc:
                    failed.append(str(exc))
        finally:
            self._shutdown_network()
            self._stop_sims()
            self._wheels.clear()
        if failed:
            raise DriverError("; ".join(failed + done))
        return "; ".join(done)

    def _zero_drive(self, wheel: _Wheel) -> str:
        first = self._read_state(wheel)
        self._sdo_raw_write(wheel, od402.TARGET_VELOCITY, 0, "<i", 0)
        self._sdo_raw_write(wheel, od402.CONTROLWORD, 0, "<H", od402.CW_QUICK_STOP)
        deadline = time.monotonic() + self._state_timeout
        velocity = self._sdo_raw_read(wheel, od402.VELOCITY_ACTUAL, 0, "<i")
        while velocity != 0 and time.monotonic() < deadline:
            time.sleep(POLL_S)
            velocity = self._sdo_raw_read(wheel, od402.VELOCITY_ACTUAL, 0, "<i")
        stopping = self._read_state(wheel)
        self._sdo_raw_write(wheel, od402.CONTROLWORD, 0, "<H", od402.CW_DISABLE_VOLTAGE)
        last = self._read_state(wheel)
        names = [st.name if st is not None else "unknown" for st in (first, stopping, last)]
        moving = "" if velocity == 0 else f", still moving ({velocity} drive units)"
        return f"{wheel.name}: {' -> '.join(names)}{moving}"

    # --- bring-up (driver thread, never from a bus callback) ----------------------------------
    def _sdo_write(self, wheel: _Wheel, index: int, value: int, subindex: int = 0) -> None:
        try:
            if subindex:
                wheel.node.sdo[index][subindex].raw = value
            else:
                wheel.node.sdo[index].raw = value
        except Exception as exc:  # SdoCommunicationError, SdoAbortedError, CanError
            raise DriverError(
                f"{wheel.name}: SDO write 0x{index:04X}:{subindex:02X} = {value} failed: {exc}"
            ) from None

    def _sdo_raw_write(self, wheel: _Wheel, index: int, sub: int, fmt: str, value: int) -> None:
        try:
            wheel.node.sdo.download(index, sub, struct.pack(fmt, value))
        except Exception as exc:  # SdoAbortedError, SdoCommunicationError, CanError
            raise DriverError(
                f"{wheel.name}: SDO write 0x{index:04X}:{sub:02X} = {value} refused: {exc}"
            ) from None

    def _sdo_raw_read(self, wheel: _Wheel, index: int, sub: int, fmt: str) -> int:
        try:
            data = bytes(wheel.node.sdo.upload(index, sub))
        except Exception as exc:
            raise DriverError(
                f"{wheel.name}: SDO read of 0x{index:04X}:{sub:02X} failed: {exc}"
            ) from None
        size = struct.calcsize(fmt)
        if len(data) < size:  # a shorter answer of an unsigned value: zero-extend
            data = data + bytes(size - len(data))
        return int(struct.unpack_from(fmt, data)[0])

    def _write_checked(self, wheel: _Wheel, index: int, sub: int, fmt: str, value: int) -> None:
        """Write an object by SDO and read it back; DriverError naming it on a difference."""
        self._sdo_raw_write(wheel, index, sub, fmt, value)
        back = self._sdo_raw_read(wheel, index, sub, fmt)
        if back != value:
            raise DriverError(
                f"{wheel.name}: 0x{index:04X}:{sub:02X} reads back {back} (0x{back:X}) after "
                f"writing {value} (0x{value:X})"
            )

    def _configure_watchdog(self, wheel: _Wheel) -> None:
        """0x1016:01 (consumer heartbeat of the host) and 0x6007 = quick stop, read back."""
        s = self.settings
        entry = (s.host_node_id << 16) | self.host_timeout_ms
        try:
            count = self._sdo_raw_read(wheel, od402.CONSUMER_HEARTBEAT, 0, "<B")
            if count < 1:
                raise DriverError(
                    f"{wheel.name}: 0x1016:00 (consumer heartbeat entries) reads back {count}"
                )
            self._write_checked(wheel, od402.CONSUMER_HEARTBEAT, 1, "<I", entry)
            self._write_checked(wheel, od402.ABORT_CONNECTION, 0, "<h", od402.ABORT_QUICK_STOP)
        except DriverError as exc:
            what = (
                f"{exc} (the drive's watchdog of host node {s.host_node_id}: 0x1016:01 = "
                f"0x{entry:08X}, 0x6007 = 3)"
            )
            if s.require_drive_watchdog:
                raise DriverError(
                    f"{what}; the drive would keep its last speed if this host went silent "
                    "(can.require_drive_watchdog: false to run without it)"
                ) from None
            warning = f"{wheel.name}: no drive watchdog: {exc}"
            log.warning(
                "can backend %s: %s. THE DRIVE KEEPS ITS LAST SPEED IF THIS HOST GOES SILENT "
                "(can.require_drive_watchdog is false)",
                self.robot_id,
                what,
            )
            with self._lock:
                self._warnings = [w for w in self._warnings if not w.startswith(wheel.name + ":")]
                self._warnings.append(warning)
            return
        with self._lock:
            self._warnings = [w for w in self._warnings if not w.startswith(wheel.name + ":")]

    def _wait_mode(self, wheel: _Wheel, mode: int) -> None:
        """Wait for 0x6061 (modes of operation display) to show ``mode``."""
        deadline = time.monotonic() + self._state_timeout
        shown = self._sdo_raw_read(wheel, od402.MODES_DISPLAY, 0, "<b")
        while shown != mode and time.monotonic() < deadline:
            time.sleep(POLL_S)
            shown = self._sdo_raw_read(wheel, od402.MODES_DISPLAY, 0, "<b")
        if shown != mode:
            raise DriverError(
                f"{wheel.name}: 0x6061 (modes of operation display) is {shown} after writing "
                f"0x6060 = {mode} (profile velocity), waited "
                f"{self.settings.state_timeout_ms:.0f} ms"
            )

    def _read_state(self, wheel: _Wheel) -> State | None:
        try:
            sw = int(wheel.node.sdo[od402.STATUSWORD].raw)
        except Exception as exc:
            raise DriverError(f"{wheel.name}: SDO read of the statusword failed: {exc}") from None
        with self._lock:
            wheel.statusword = sw
        return decode_state(sw)

    def _configure_pdos(self, wheel: _Wheel) -> None:
        s = self.settings
        sync = s.sync_period_ms > 0
        node, nid = wheel.node, wheel.node_id
        layout = (
            (node.rpdo[1], 0x200 + nid, [od402.TARGET_VELOCITY]),
            (node.tpdo[1], 0x180 + nid, [od402.STATUSWORD, od402.VELOCITY_ACTUAL]),
            (node.tpdo[2], 0x280 + nid, [od402.POSITION_ACTUAL]),
        )
        try:
            for pdo, cob_id, objects in layout:
                pdo.clear()
                for index in objects:
                    pdo.add_variable(index)
                pdo.cob_id = cob_id
                pdo.trans_type = 1 if sync else 255
                if pdo is not node.rpdo[1]:
                    pdo.event_timer = 0 if sync else s.pdo_period_ms
                pdo.enabled = True
                pdo.save()
        except Exception as exc:
            raise DriverError(f"{wheel.name}: PDO configuration refused: {exc}") from None

    def _wait_heartbeat(self, wheel: _Wheel, since: float) -> None:
        deadline = since + self._hb_timeout + self._state_timeout
        while time.monotonic() < deadline:
            with self._lock:
                if (
                    wheel.heartbeat_t is not None
                    and wheel.heartbeat_t >= since
                    and wheel.nmt_state == NMT_OPERATIONAL
                ):
                    return
            time.sleep(POLL_S)
        with self._lock:
            st = _NMT_NAMES.get(wheel.nmt_state or -1, str(wheel.nmt_state))
        raise DriverError(
            f"{wheel.name}: no OPERATIONAL heartbeat within "
            f"{1000 * (deadline - since):.0f} ms (last NMT state: {st})"
        )

    def _transition(self, wheel: _Wheel, controlword: int, want: set[State]) -> State | None:
        self._sdo_write(wheel, od402.CONTROLWORD, controlword)
        deadline = time.monotonic() + self._state_timeout
        state = self._read_state(wheel)
        while state not in want and time.monotonic() < deadline:
            time.sleep(POLL_S)
            state = self._read_state(wheel)
        return state

    def _enable(self, wheel: _Wheel) -> None:
        """Walk the 402 state machine to OPERATION ENABLED."""
        state = self._read_state(wheel)
        for _ in range(6):
            if state == State.OPERATION_ENABLED:
                return
            if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                with self._lock:
                    self._counters["fault_resets"] += 1
                self._sdo_write(wheel, od402.CONTROLWORD, od402.CW_DISABLE_VOLTAGE)
                state = self._transition(wheel, od402.CW_FAULT_RESET, {State.SWITCH_ON_DISABLED})
                if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    try:
                        code = int(wheel.node.sdo[od402.ERROR_CODE].raw)
                    except Exception:
                        code = -1
                    raise DriverError(
                        f"{wheel.name}: fault reset refused, still in FAULT (error code "
                        f"0x{code & 0xFFFF:04X})"
                    )
            elif state in (State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON):
                state = self._transition(wheel, od402.CW_SHUTDOWN, {State.READY_TO_SWITCH_ON})
            elif state == State.READY_TO_SWITCH_ON:
                state = self._transition(wheel, od402.CW_SWITCH_ON, {State.SWITCHED_ON})
            elif state == State.SWITCHED_ON:
                state = self._transition(
                    wheel, od402.CW_ENABLE_OPERATION, {State.OPERATION_ENABLED}
                )
            else:  # QUICK STOP ACTIVE or an unknown pattern: start over from SWITCH ON DISABLED
                state = self._transition(
                    wheel, od402.CW_DISABLE_VOLTAGE, {State.SWITCH_ON_DISABLED}
                )
        if state != State.OPERATION_ENABLED:
            raise DriverError(
                f"{wheel.name}: did not reach OPERATION_ENABLED within "
                f"{self.settings.state_timeout_ms:.0f} ms per step (state: {state})"
            )

    def _bring_up(self, wheel: _Wheel) -> None:
        """NMT, heartbeat, PDOs, mode, OPERATIONAL, 402 state machine for one drive."""
        s = self.settings
        try:
            wheel.node.nmt.state = "PRE-OPERATIONAL"
        except Exception as exc:
            raise DriverError(f"{wheel.name}: NMT command failed: {exc}") from None
        self._sdo_write(wheel, od402.HEARTBEAT_TIME, s.heartbeat_period_ms)
        self._configure_watchdog(wheel)
        self._configure_pdos(wheel)
        vmax = max(abs(self.params.wheel_speed_max), abs(self.params.wheel_speed_min))
        limit = math.ceil(vmax * self.units.counts_per_rad * self.units.velocity_units_per_count)
        limit = max(0, min(0xFFFFFFFF, limit))
        self._write_checked(wheel, od402.MAX_PROFILE_VELOCITY, 0, "<I", limit)
        self._sdo_write(wheel, od402.MODES_OF_OPERATION, od402.PROFILE_VELOCITY_MODE)
        self._wait_mode(wheel, od402.PROFILE_VELOCITY_MODE)
        self._sdo_write(wheel, od402.TARGET_VELOCITY, 0)
        since = time.monotonic()
        try:
            wheel.node.nmt.state = "OPERATIONAL"
        except Exception as exc:
            raise DriverError(f"{wheel.name}: NMT command failed: {exc}") from None
        self._wait_heartbeat(wheel, since)
        self._enable(wheel)
        self._send_target(wheel, 0)

    # --- bus callbacks (canopen's notifier thread) --------------------------------------------
    def _subscribe(self, wheel: _Wheel) -> None:
        assert self.network is not None
        nid = wheel.node_id

        def on_tpdo1(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) < 6:
                return
            sw, vel = struct.unpack_from("<Hi", data)
            with self._lock:
                wheel.statusword, wheel.velocity = sw, vel
                wheel.tpdo_t = time.monotonic()
                self._counters["tpdo_rx"] += 1
            if sw & od402.SW_FAULT:
                self._latch(f"{wheel.name}: drive fault (statusword 0x{sw:04X})")
                return
            state = decode_state(sw)
            if state != State.OPERATION_ENABLED:
                name = state.name.replace("_", " ") if state is not None else "unknown state"
                self._latch(f"{wheel.name}: {name} (statusword 0x{sw:04X}), not OPERATION ENABLED")

        def on_tpdo2(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) < 4:
                return
            (pos,) = struct.unpack_from("<i", data)
            with self._lock:
                if wheel.position_raw is not None:
                    delta = (pos - wheel.position_raw + (1 << 31)) % (1 << 32) - (1 << 31)
                    wheel.position_acc += delta
                wheel.position_raw = pos
                wheel.position_t = time.monotonic()
                self._counters["tpdo_rx"] += 1

        def on_heartbeat(state: int) -> None:
            with self._lock:
                wheel.heartbeat_t = time.monotonic()
                wheel.nmt_state = state
                self._counters["heartbeats"] += 1
            if state != NMT_OPERATIONAL:
                self._latch(
                    f"{wheel.name}: left NMT OPERATIONAL (now {_NMT_NAMES.get(state, state)})"
                )

        def on_emcy(err: EmcyError) -> None:
            with self._lock:
                self._counters["emcy"] += 1
            if err.code & 0xFF00:
                self._latch(f"{wheel.name}: EMCY 0x{err.code:04X} ({err.get_desc()})")

        self.network.subscribe(0x180 + nid, on_tpdo1)
        self.network.subscribe(0x280 + nid, on_tpdo2)
        wheel.node.nmt.add_heartbeat_callback(on_heartbeat)
        wheel.node.emcy.add_callback(on_emcy)

    def _latch(self, reason: str) -> None:
        """Latch a fault (if armed) and stop both wheels at once (under the lock).

        See :meth:`_set_internal` for why the zeros are sent under the lock.
        """
        with self._lock:
            if not self._armed or self._fault is not None:
                return
            self._fault = reason
            self._counters["faults"] += 1
            log.error("can backend %s: %s", self.robot_id, reason)
            for wheel in self._wheels:
                self._send_target(wheel, 0)

    def _send_target(self, wheel: _Wheel, value: int) -> None:
        net = self.network
        if net is None:
            return
        try:
            net.send_message(0x200 + wheel.node_id, struct.pack("<i", value))
        except (can.CanError, RuntimeError, OSError) as exc:
            with self._lock:
                self._counters["can_errors"] += 1
            self._latch(f"CAN send to {wheel.name} failed: {exc}")
            return
        with self._lock:
            self._counters["rpdo_tx"] += 1

    def _check(self, now: float) -> None:
        """Latch a fault for a drive whose heartbeat is too old."""
        stale = None
        with self._lock:
            if not self._armed or self._fault is not None:
                return
            for wheel in self._wheels:
                age = now - (wheel.heartbeat_t if wheel.heartbeat_t is not None else -1e9)
                if age > self._hb_timeout:
                    stale = (
                        f"{wheel.name}: no heartbeat for {age * 1000:.0f} ms (timeout "
                        f"{self._hb_timeout * 1000:.0f} ms)"
                    )
                    break
        if stale is not None:
            self._latch(stale)

    # --- host heartbeat ------------------------------------------------------------------------
    def _start_host_heartbeat(self) -> None:
        """Produce the host's heartbeat from a thread that follows the driver loop's life.

        The frame goes out every ``can.host_heartbeat_ms`` only while the driver loop shows it
        is alive (it commands the wheels every tick: :meth:`_set_internal`, or calls
        :meth:`step`) within half of ``can.host_timeout_ms``, or while the backend itself is busy
        bringing the drives up (start-up, a fault reset). A driver that hangs while its process
        lives (a deadlock, a stuck call) therefore goes silent on the bus like a killed one, and
        every drive quick-stops by itself. (A kernel periodic send would keep the heartbeat
        alive for a hung process.)
        """
        assert self.network is not None
        s = self.settings
        stop = threading.Event()
        period = s.host_heartbeat_ms / 1000.0
        grace = s.host_timeout_ms / 2000.0
        cob_id, data = 0x700 + s.host_node_id, bytes([NMT_OPERATIONAL])
        self._loop_seen = time.monotonic()

        def beat() -> None:
            while not stop.wait(period):
                net = self.network
                if net is None:
                    return
                if self._busy == 0 and time.monotonic() - self._loop_seen > grace:
                    continue  # the driver loop is not alive: stay silent
                try:
                    net.send_message(cob_id, data)
                except Exception as exc:  # the bus is gone (closed, or kill -9 in tests)
                    log.debug("can backend: host heartbeat: %s", exc)
                    return

        thread = threading.Thread(target=beat, name="can-host-heartbeat", daemon=True)
        self._host_heartbeat = (stop, thread)
        thread.start()

    def _stop_host_heartbeat(self) -> None:
        hb, self._host_heartbeat = self._host_heartbeat, None
        if hb is not None:
            stop, thread = hb
            stop.set()
            if thread is not threading.current_thread():
                thread.join(1.0)

    def _add_wheels(self, net: canopen.Network) -> None:
        s = self.settings
        for side, node_id, sign in (
            ("left", s.node_left, s.sign_left),
            ("right", s.node_right, s.sign_right),
        ):
            obj = s.eds if s.eds else od402.make_od(node_id)
            node = canopen.RemoteNode(node_id, obj)
            net.add_node(node)
            self._wheels.append(_Wheel(side, node_id, sign, node))

    # --- teardown -----------------------------------------------------------------------------
    def _shutdown_network(self) -> None:
        net, self.network = self.network, None
        if net is not None:
            try:
                net.disconnect()
            except Exception as exc:
                log.debug("can backend: disconnect: %s", exc)

    def _stop_sims(self) -> None:
        for drive in self.sim_drives:
            drive.stop()
