"""The ``can`` backend: one CiA 402 (CANopen drive profile) node per wheel, canopen on python-can.

Wiring: both drives on one CAN bus (``can.interface`` / ``can.channel`` / ``can.bitrate``, e.g.
``socketcan`` on ``can0`` at 500 kbit/s, or ``fleet-driver --interface pcan --channel
PCAN_USBBUS1``), node ids ``can.node_left`` / ``can.node_right``. ``--simulate`` starts two
simulated drives (:mod:`drivers.devices.cia402_sim`, serving ``can.eds`` when set) in the driver
process on a private ``virtual`` channel.

**The drive's dictionary decides what is written.** Each drive's objects come from its EDS / DCF
(``can.eds``, or ``can.eds_left`` / ``can.eds_right`` where the two differ) or, without one,
from the drive itself (sub-index 0 read first, each object read before it is written:
:mod:`drivers.backends.cia402_dict`). Every SDO error names the drive, the object and
sub-index, what it is and the abort text: ``CAN node 1 (left): 0x1800:05 (TPDO1 event timer):
sub-index does not exist (SDO write of 10 refused)``.

Start-up (:meth:`Cia402Backend.open`): the host's own heartbeat starts (COB-ID ``0x700 +
can.host_node_id``, one byte 0x05 = OPERATIONAL, every ``can.host_heartbeat_ms``, with the
node-guarding remote frames of the guarded drives, only while the driver loop is alive:
:mod:`drivers.backends.cia402_link`), then

1. each drive, in NMT PRE-OPERATIONAL with its power stage off, is configured
   (:mod:`drivers.backends.cia402_setup`): target 0; the drive's watchdog of this host
   (``can.watchdog``: consumer heartbeat 0x1016, or node guarding 0x100C / 0x100D with 0x1017 =
   0) and 0x6007; its PDOs (RPDO1 = 0x60FF, TPDO1 = 0x6041 + 0x606C, TPDO2 = 0x6064, the rest
   disabled) at the feedback rate its dictionary allows (event timer, else SYNC from this host,
   else change of state); 0x607F within the EDS's limits; 0x6060 = 3 confirmed by 0x6061.
   What a drive lacks is skipped with a standing note (``status().warnings``);
2. the SYNC producer starts (``can.sync_period_ms``, or ``can.pdo_period_ms`` for a drive that
   needs it); each drive NMT OPERATIONAL, confirmed by its heartbeat (guarding reply);
3. both drives walk the 402 state machine to SWITCHED ON (fault reset first if in FAULT), then
   both to OPERATION ENABLED, each step within ``can.state_timeout_ms``.

No drive is enabled before both are configured and switched on; a failed ``open()`` leaves
every drive that answered at target 0, SWITCH ON DISABLED, NMT PRE-OPERATIONAL
(:meth:`Cia402Backend._leave_disabled_all`), never half-configured and enabled.

Each :meth:`~MotorBackend.set_wheel_speeds` writes the targets by RPDO; TPDOs bring the
statusword, velocity and position back, heartbeats (or guarding replies) show each drive alive.

Units: wheel ``omega`` [rad/s] <-> drive velocity [drive units]:
``v = sign * omega / (2 pi) * counts_per_rev * gear_ratio * velocity_units_per_count``; the
position actual [counts] -> wheel angle ``sign * counts / (counts_per_rev * gear_ratio) * 2 pi``
[rad], unwrapped across int32 roll-over and counted from 0 at the first sample. The odometry's
stamp is the oldest of the drives' feedback times.

Faults (latched): a statusword with the fault bit or in any 402 state other than OPERATION
ENABLED (QUICK STOP ACTIVE after the drive's own watchdog fired, SWITCH ON DISABLED, NOT READY
TO SWITCH ON, ...; the reason names the state), an EMCY (other than "error reset"), a
heartbeat (or guarding reply) older than ``can.heartbeat_timeout_ms``, a guarding reply whose
toggle bit did not alternate, feedback older than ``can.feedback_timeout_ms``, a drive leaving
NMT OPERATIONAL, a failed RPDO send, host heartbeat sends failing for ``can.host_timeout_ms``
(the bus is gone; a single failed send is retried at the next period). On the fault both drives
get target velocity 0 at once (from the receiving thread), every later command is sent as 0,
and :meth:`Cia402Backend.clear_fault` must succeed (the host heartbeat started again if it is
not running, the whole start-up again, both drives OPERATION ENABLED) before the robot moves
again. The check of the latch and the send of a command are one step under the backend's lock,
so the zero of a fault latched by the receiving thread is always the last target on the bus.

After the process is gone: :meth:`Cia402Backend.zero` (``fleet-driver --zero``) opens the bus
without the start-up and sends each drive target 0, quick stop, disable voltage. While nothing
runs at all (host power loss, a hung process), the drives' own watchdog (0x1016 or node
guarding, with 0x6007) stops them ``can.host_timeout_ms`` after the host's last frame.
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
from canopen import objectdictionary as cod
from canopen.emcy import EmcyError

from drivers.backends.base import BackendStatus, MotorBackend, WheelFeedback, register_backend
from drivers.backends.cia402_dict import DriveDictionary, SdoPort, load_eds
from drivers.backends.cia402_link import HostSignals
from drivers.backends.cia402_setup import DrivePlan, DriveSetup, Feedback, Watchdog, wheel_limit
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
    """One drive, what fleetd knows of it, and what it last reported."""

    side: str
    node_id: int
    sign: int
    node: canopen.RemoteNode
    od: DriveDictionary
    setup: DriveSetup
    plan: DrivePlan | None = None
    statusword: int | None = None
    velocity: int | None = None
    tpdo_t: float | None = None  # monotonic [s]
    position_raw: int | None = None
    position_acc: int = 0  # unwrapped counts since the first sample
    position_t: float | None = None
    alive_t: float | None = None  # its last heartbeat or node-guarding reply [s]
    nmt_state: int | None = None
    guarded: bool = False  # node guarding: 0x700 + id frames are replies with a toggle bit
    toggle: int | None = None  # the toggle bit of its last guarding reply

    @property
    def name(self) -> str:
        """``CAN node <id> (<side>)``."""
        return f"CAN node {self.node_id} ({self.side})"


def check_can_settings(settings: CanConfig, where: str) -> None:
    """Cross-field checks of a merged ``can`` section.

    Raises:
        ConfigError: equal node ids (drives or host), a heartbeat period not shorter than its
            timeout, a host heartbeat period more than half of ``host_timeout_ms``, a life time
            factor over 255, or a feedback timeout not above two feedback periods.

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
    if settings.host_timeout_ms // settings.host_heartbeat_ms > 255:
        raise ConfigError(
            f"{where}: can.host_timeout_ms ({settings.host_timeout_ms}) is more than 255 "
            f"can.host_heartbeat_ms ({settings.host_heartbeat_ms}): node guarding's life time "
            "factor 0x100D is one byte"
        )
    if settings.heartbeat_period_ms >= settings.heartbeat_timeout_ms:
        raise ConfigError(
            f"{where}: can.heartbeat_period_ms ({settings.heartbeat_period_ms}) must be less "
            f"than can.heartbeat_timeout_ms ({settings.heartbeat_timeout_ms})"
        )
    period = settings.sync_period_ms if settings.sync_period_ms > 0 else settings.pdo_period_ms
    if settings.feedback_timeout_ms <= 2 * period:
        raise ConfigError(
            f"{where}: can.feedback_timeout_ms ({settings.feedback_timeout_ms:g}) must be more "
            f"than two feedback periods ({2 * period:g} ms: can.sync_period_ms, else "
            "can.pdo_period_ms)"
        )


def _load_dictionaries(
    settings: CanConfig, where: str
) -> dict[str, tuple[str, cod.ObjectDictionary] | None]:
    """The EDS of each side (``eds_left`` / ``eds_right``, else ``eds``), or None to probe.

    Raises:
        ConfigError: a file that is missing or not a readable EDS, naming the field and path.
    """
    out: dict[str, tuple[str, cod.ObjectDictionary] | None] = {}
    for side, node_id in (("left", settings.node_left), ("right", settings.node_right)):
        field = f"eds_{side}" if getattr(settings, f"eds_{side}") else "eds"
        path = getattr(settings, field)
        if not path:
            out[side] = None
            continue
        try:
            out[side] = (path, load_eds(path, node_id))
        except Exception as exc:  # OSError, ValueError, KeyError, configparser errors
            raise ConfigError(
                f"{where}: can.{field}: cannot read the EDS {path!r}: {type(exc).__name__}: {exc}",
                [(f"can.{field}", str(exc))],
            ) from None
    return out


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
        where = f"robots.{robot_index} ({self.robot_id})"
        check_can_settings(self.settings, where)
        self._dictionaries = _load_dictionaries(self.settings, where)
        s = self.settings
        self.units = DriveUnits(s.counts_per_rev, s.gear_ratio, s.velocity_units_per_count)
        self.sim_drives: list[Cia402Drive] = []
        self.network: canopen.Network | None = None
        self._wheels: list[_Wheel] = []
        self._lock = threading.RLock()
        self._fault: str | None = None
        self._armed = False
        self._armed_t = time.monotonic()  # when the drives were last brought up [s]
        self._hb_timeout = s.heartbeat_timeout_ms / 1000.0
        self._fb_timeout = s.feedback_timeout_ms / 1000.0
        self.host_timeout_ms = s.host_timeout_ms
        """The drives' timeout of this host [ms]: 0x1016:01's time, node guarding's life time."""
        if self.simulate:  # the drives share this process: ride out scheduling stalls
            self._hb_timeout = max(self._hb_timeout, SIMULATED_HEARTBEAT_TIMEOUT_S)
            self._fb_timeout = max(self._fb_timeout, SIMULATED_HEARTBEAT_TIMEOUT_S)
            self.host_timeout_ms = max(
                self.host_timeout_ms, round(1000 * SIMULATED_HEARTBEAT_TIMEOUT_S)
            )
        self._signals: HostSignals | None = None
        self._busy = 0  # > 0 while the backend brings drives up (open, clear_fault)
        self._loop_seen = time.monotonic()  # the driver loop's last sign of life [s]
        self._state_timeout = s.state_timeout_ms / 1000.0
        self._counters: dict[str, int] = {
            "rpdo_tx": 0,
            "tpdo_rx": 0,
            "emcy": 0,
            "heartbeats": 0,
            "guard_replies": 0,
            "guard_toggle_errors": 0,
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
            self.sim_drives = []
            for side, node_id in (("left", s.node_left), ("right", s.node_right)):
                eds = self._dictionaries[side]
                self.sim_drives.append(
                    Cia402Drive(
                        s.channel,
                        node_id,
                        velocity_units_per_count=s.velocity_units_per_count,
                        dictionary=eds[0] if eds is not None else None,
                    ).start()
                )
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
        net = self._connect()
        self._busy += 1
        try:
            self._add_wheels(net)
            for wheel in self._wheels:
                self._subscribe(wheel)
            self._start_host_heartbeat()
            self._bring_up_all()
        except Exception:
            self._leave_disabled_all()
            self._stop_host_heartbeat()
            self._shutdown_network()
            self._stop_sims()
            self._wheels.clear()
            raise
        finally:
            self._busy -= 1
            self._loop_seen = time.monotonic()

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
                t=min(times),  # the oldest: a drive whose TPDOs stopped does not look fresh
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
                if wheel.alive_t is not None and now - wheel.alive_t < self._hb_timeout:
                    try:  # power stage off: READY TO SWITCH ON
                        wheel.od.port.download(od402.CONTROLWORD, 0, "<H", od402.CW_SHUTDOWN)
                    except DriverError as exc:
                        log.debug("%s: shutdown controlword failed: %s", wheel.name, exc)
        self._stop_host_heartbeat()
        self._shutdown_network()
        self._stop_sims()

    # --- public -------------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Check the drives' signs of life and feedback (the notifier thread reads the bus)."""
        self._loop_seen = time.monotonic()
        self._check(time.monotonic())

    def status(self) -> BackendStatus:
        """Latched fault (None when healthy), counters and standing warnings.

        Warnings: each drive's standing notes (an optional object it lacks and what fleetd does
        instead, a drive without a watchdog) and failing host heartbeat sends. Counters beside
        the events: ``watchdog_armed`` (1 when every drive has its watchdog of the host armed),
        ``watchdog_heartbeat_drives``, ``watchdog_guarding_drives`` (how many drives watch the
        host by consumer heartbeat, by node guarding).
        """
        self._check(time.monotonic())
        signals = self._signals
        with self._lock:
            counters = dict(self._counters)
            warnings: list[str] = []
            kinds = []
            for wheel in self._wheels:
                if wheel.plan is not None:
                    warnings += wheel.plan.notes
                    kinds.append(wheel.plan.watchdog)
            counters["watchdog_heartbeat_drives"] = kinds.count(Watchdog.HEARTBEAT)
            counters["watchdog_guarding_drives"] = kinds.count(Watchdog.GUARDING)
            counters["watchdog_armed"] = int(
                self._armed and bool(kinds) and Watchdog.NONE not in kinds
            )
            fault = self._fault
        if signals is not None:
            counters.update(signals.snapshot())
            if signals.warning is not None:
                warnings.append(signals.warning)
        return BackendStatus(fault=fault, counters=counters, warnings=warnings)

    def clear_fault(self) -> bool:
        """Fault-reset and start both drives again; True when both are OPERATION ENABLED.

        The host heartbeat (and guarding) thread is started again if it is not running. On a
        failure both drives are left disabled (target 0, SWITCH ON DISABLED) and the fault stays.
        """
        with self._lock:
            if self._fault is None:
                return True
            if self.network is None:
                return False
            self._armed = False
            reason = self._fault
        self._busy += 1  # the host heartbeat goes on while the drives are brought up again
        try:
            self._start_host_heartbeat()
            for wheel in self._wheels:
                self._send_target(wheel, 0)
            self._bring_up_all()
            for wheel in self._wheels:
                state = self._read_state(wheel)
                if state != State.OPERATION_ENABLED:
                    raise DriverError(f"{wheel.name} is {state}, not OPERATION_ENABLED")
        except DriverError as exc:
            log.warning("can backend %s: clear_fault failed: %s", self.robot_id, exc)
            with self._lock:
                self._armed = False
            self._leave_disabled_all()
            with self._lock:
                self._armed = True
            return False
        finally:
            self._busy -= 1
            self._loop_seen = time.monotonic()
        with self._lock:
            self._fault = None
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
        port = wheel.od.port
        first = self._read_state(wheel)
        port.download(od402.TARGET_VELOCITY, 0, "<i", 0)
        port.download(od402.CONTROLWORD, 0, "<H", od402.CW_QUICK_STOP)
        deadline = time.monotonic() + self._state_timeout
        velocity = wheel.od.read(od402.VELOCITY_ACTUAL)
        while velocity != 0 and time.monotonic() < deadline:
            time.sleep(POLL_S)
            velocity = wheel.od.read(od402.VELOCITY_ACTUAL)
        stopping = self._read_state(wheel)
        port.download(od402.CONTROLWORD, 0, "<H", od402.CW_DISABLE_VOLTAGE)
        last = self._read_state(wheel)
        names = [st.name if st is not None else "unknown" for st in (first, stopping, last)]
        moving = "" if velocity == 0 else f", still moving ({velocity} drive units)"
        return f"{wheel.name}: {' -> '.join(names)}{moving}"

    # --- bring-up (driver thread, never from a bus callback) ----------------------------------
    def _bring_up_all(self) -> None:
        """Configure both drives, then start both, then enable both (or raise, nothing enabled).

        No drive is enabled before both are configured: a refusal on the second leaves the
        first configured but disabled, and :meth:`_leave_disabled_all` makes sure of it.
        """
        net = self.network
        assert net is not None
        net.sync.stop()
        for wheel in self._wheels:
            self._nmt(wheel, "PRE-OPERATIONAL")
            wheel.plan = wheel.setup.configure(self._state_timeout)
            for note in wheel.plan.notes:
                log.warning("can backend %s: %s", self.robot_id, note)
            if wheel.plan.watchdog == Watchdog.NONE:
                log.warning(
                    "can backend %s: %s: THE DRIVE KEEPS ITS LAST SPEED IF THIS HOST GOES "
                    "SILENT (no drive watchdog)",
                    self.robot_id,
                    wheel.name,
                )
        guarded = []
        with self._lock:
            for wheel in self._wheels:
                assert wheel.plan is not None
                wheel.guarded = wheel.plan.watchdog == Watchdog.GUARDING
                wheel.toggle = None
                if wheel.guarded:
                    guarded.append(wheel.node_id)
        if self._signals is not None:
            self._signals.guard(tuple(guarded))
        if any(w.plan is not None and w.plan.feedback == Feedback.SYNC for w in self._wheels):
            s = self.settings
            net.sync.start((s.sync_period_ms or s.pdo_period_ms) / 1000.0)
        for wheel in self._wheels:
            since = time.monotonic()
            self._nmt(wheel, "OPERATIONAL")
            self._wait_alive(wheel, since)
        for wheel in self._wheels:  # power stages on, no torque yet: a fault reset fails here
            self._enable(wheel, State.SWITCHED_ON)
        for wheel in self._wheels:
            self._enable(wheel, State.OPERATION_ENABLED)
        now = time.monotonic()
        with self._lock:
            for wheel in self._wheels:
                self._send_target(wheel, 0)
            self._armed_t = now
            self._armed = True

    def _leave_disabled_all(self) -> None:
        """After a failed start-up: each drive target 0, disabled, PRE-OPERATIONAL (best effort)."""
        net = self.network
        if net is None:
            return
        for wheel in self._wheels:
            self._send_target(wheel, 0)
        for wheel in self._wheels:
            failed = wheel.setup.leave_disabled()
            try:
                wheel.node.nmt.state = "PRE-OPERATIONAL"
            except Exception as exc:
                failed.append(f"NMT: {exc}")
            if failed:
                log.error(
                    "can backend %s: %s may not be disabled: %s",
                    self.robot_id,
                    wheel.name,
                    "; ".join(failed),
                )

    def _nmt(self, wheel: _Wheel, state: str) -> None:
        try:
            wheel.node.nmt.state = state
        except Exception as exc:
            raise DriverError(f"{wheel.name}: NMT command failed: {exc}") from None

    def _read_state(self, wheel: _Wheel) -> State | None:
        sw = wheel.od.read(od402.STATUSWORD)
        with self._lock:
            wheel.statusword = sw
        return decode_state(sw)

    def _wait_alive(self, wheel: _Wheel, since: float) -> None:
        """Wait for a heartbeat (or guarding reply) saying OPERATIONAL after ``since``."""
        deadline = since + self._hb_timeout + self._state_timeout
        while time.monotonic() < deadline:
            with self._lock:
                if (
                    wheel.alive_t is not None
                    and wheel.alive_t >= since
                    and wheel.nmt_state == NMT_OPERATIONAL
                ):
                    return
            time.sleep(POLL_S)
        with self._lock:
            st = _NMT_NAMES.get(wheel.nmt_state or -1, str(wheel.nmt_state))
        what = "node guarding reply" if wheel.guarded else "heartbeat"
        raise DriverError(
            f"{wheel.name}: no OPERATIONAL {what} within "
            f"{1000 * (deadline - since):.0f} ms (last NMT state: {st})"
        )

    def _transition(self, wheel: _Wheel, controlword: int, want: set[State]) -> State | None:
        wheel.od.write(od402.CONTROLWORD, 0, controlword)
        deadline = time.monotonic() + self._state_timeout
        state = self._read_state(wheel)
        while state not in want and time.monotonic() < deadline:
            time.sleep(POLL_S)
            state = self._read_state(wheel)
        return state

    def _enable(self, wheel: _Wheel, target: State) -> None:
        """Walk the 402 state machine to ``target`` (SWITCHED ON or OPERATION ENABLED)."""
        state = self._read_state(wheel)
        for _ in range(6):
            if state == target:
                return
            if state == State.OPERATION_ENABLED:  # to SWITCHED ON: disable operation
                state = self._transition(wheel, od402.CW_SWITCH_ON, {State.SWITCHED_ON})
                continue
            if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                with self._lock:
                    self._counters["fault_resets"] += 1
                wheel.od.write(od402.CONTROLWORD, 0, od402.CW_DISABLE_VOLTAGE)
                state = self._transition(wheel, od402.CW_FAULT_RESET, {State.SWITCH_ON_DISABLED})
                if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    code = "not in its dictionary"
                    if wheel.od.has(od402.ERROR_CODE):
                        try:
                            code = f"0x{wheel.od.read(od402.ERROR_CODE) & 0xFFFF:04X}"
                        except DriverError:
                            code = "unreadable"
                    raise DriverError(
                        f"{wheel.name}: fault reset refused, still in FAULT (error code {code})"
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
        if state != target:
            raise DriverError(
                f"{wheel.name}: did not reach {target.name} within "
                f"{self.settings.state_timeout_ms:.0f} ms per step (state: {state})"
            )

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

        def on_nmt_frame(can_id: int, data: bytearray, timestamp: float) -> None:
            """A heartbeat, a boot-up, or (node guarding) a reply: toggle bit 7, state 0-6."""
            if len(data) < 1:
                return
            state, toggle = data[0] & 0x7F, data[0] >> 7
            problem = None
            with self._lock:
                wheel.alive_t = time.monotonic()
                wheel.nmt_state = state
                if not wheel.guarded:
                    self._counters["heartbeats"] += 1
                elif state == 0:  # a boot-up: the guarding toggle starts again
                    wheel.toggle = None
                else:
                    self._counters["guard_replies"] += 1
                    if wheel.toggle is not None and toggle == wheel.toggle:
                        self._counters["guard_toggle_errors"] += 1
                        problem = (
                            f"{wheel.name}: node guarding reply with the toggle bit unchanged "
                            f"({toggle}): a reply was lost or the drive restarted"
                        )
                    wheel.toggle = toggle
            if problem is not None:
                self._latch(problem)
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
        self.network.subscribe(0x700 + nid, on_nmt_frame)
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
        """Latch a fault for a drive whose sign of life or feedback is too old."""
        stale = None
        with self._lock:
            if not self._armed or self._fault is not None:
                return
            for wheel in self._wheels:
                age = now - (wheel.alive_t if wheel.alive_t is not None else -1e9)
                if age > self._hb_timeout:
                    what = "node guarding reply" if wheel.guarded else "heartbeat"
                    stale = (
                        f"{wheel.name}: no {what} for {age * 1000:.0f} ms (timeout "
                        f"{self._hb_timeout * 1000:.0f} ms)"
                    )
                    break
                for what, t in (
                    ("TPDO1 statusword + velocity", wheel.tpdo_t),
                    ("TPDO2 position", wheel.position_t),
                ):
                    age = now - max(t if t is not None else -1e9, self._armed_t)
                    if age > self._fb_timeout:
                        stale = (
                            f"{wheel.name}: feedback ({what}) {age * 1000:.0f} ms old "
                            f"(can.feedback_timeout_ms {self._fb_timeout * 1000:.0f})"
                        )
                        break
                if stale is not None:
                    break
        if stale is not None:
            self._latch(stale)

    # --- host heartbeat and node guarding ------------------------------------------------------
    def _start_host_heartbeat(self) -> None:
        """Produce the host's heartbeat (and guarding RTRs) while the driver loop is alive.

        The frames go out every ``can.host_heartbeat_ms`` only while the driver loop shows it is
        alive (it commands the wheels every tick: :meth:`_set_internal`, or calls :meth:`step`)
        within half of ``can.host_timeout_ms``, or while the backend itself is busy bringing the
        drives up (start-up, a fault reset). A driver that hangs while its process lives (a
        deadlock, a stuck call) therefore goes silent on the bus like a killed one, and every
        drive stops by itself. A send error is counted and retried at the next period
        (:mod:`drivers.backends.cia402_link`); sends failing for ``host_timeout_ms`` latch a
        fault. Started again by every open and :meth:`clear_fault`.
        """
        s = self.settings
        grace = self.host_timeout_ms / 2000.0
        self._loop_seen = time.monotonic()

        def alive() -> bool:
            return self._busy > 0 or time.monotonic() - self._loop_seen <= grace

        def send(can_id: int, data: bytes, remote: bool) -> bool:
            net = self.network
            if net is None or net.bus is None:
                return False  # the bus was closed under us (kill -9 in tests): nothing to do
            net.send_message(can_id, data, remote=remote)
            return True

        if self._signals is None:
            self._signals = HostSignals(
                send,
                s.host_node_id,
                s.host_heartbeat_ms / 1000.0,
                alive,
                self.host_timeout_ms / 1000.0,
                self._latch,
            )
        self._signals.start()

    def _stop_host_heartbeat(self) -> None:
        if self._signals is not None:
            self._signals.stop()

    def _add_wheels(self, net: canopen.Network) -> None:
        s = self.settings
        vmax = max(abs(self.params.wheel_speed_max), abs(self.params.wheel_speed_min))
        limit = wheel_limit(vmax, self.units.counts_per_rad, self.units.velocity_units_per_count)
        for side, node_id, sign in (
            ("left", s.node_left, s.sign_left),
            ("right", s.node_right, s.sign_right),
        ):
            eds = self._dictionaries[side]
            name = f"CAN node {node_id} ({side})"
            node = canopen.RemoteNode(node_id, eds[1] if eds else od402.make_od(node_id))
            node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout_ms / 1000.0  # [s], per node
            net.add_node(node)
            port = SdoPort(node, name, eds[1] if eds else None)
            dictionary = DriveDictionary(port, eds[1] if eds else None, eds[0] if eds else "probed")
            setup = DriveSetup(
                name, node_id, dictionary, s, self.host_timeout_ms, limit, f"{vmax:.2f} rad/s"
            )
            self._wheels.append(_Wheel(side, node_id, sign, node, dictionary, setup))

    # --- teardown -----------------------------------------------------------------------------
    def _shutdown_network(self) -> None:
        net, self.network = self.network, None
        if net is not None:
            try:
                net.sync.stop()
                net.disconnect()
            except Exception as exc:
                log.debug("can backend: disconnect: %s", exc)

    def _stop_sims(self) -> None:
        for drive in self.sim_drives:
            drive.stop()
