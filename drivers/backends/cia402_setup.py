"""The configuration of one CiA 402 drive by SDO, decided by what its dictionary has.

:class:`DriveSetup` writes, in NMT PRE-OPERATIONAL and with the power stage off, only what the
drive has (:class:`~drivers.backends.cia402_dict.DriveDictionary`), within its EDS's limits:

1. **the drive's watchdog of this host** (``can.watchdog``): consumer heartbeat 0x1016:01 =
   ``(host_node_id << 16) | host_timeout_ms`` with the producer heartbeat 0x1017 =
   ``heartbeat_period_ms``; or node guarding, 0x100C guard time = ``host_heartbeat_ms`` and 0x100D
   life time factor = ``host_timeout_ms // host_heartbeat_ms`` (life time <= ``host_timeout_ms``)
   with 0x1017 = 0 (CiA 301: a drive that produces a heartbeat does not guard); each read back.
   Then the abort connection option code 0x6007 = 3 (quick stop), else the first of 2 (disable
   voltage), 1 (fault) its limits allow, read back; no 0x6007: a standing note;
2. **the PDOs**, each by the CiA 301 procedure (COB-ID with bit 31 "not valid" and the drive's
   own bit 30 "no RTR", transmission type, inhibit time, event timer, mapping count 0, entries,
   count, COB-ID valid): RPDO1 ``0x200 + id`` = 0x60FF; TPDO1 ``0x180 + id`` = 0x6041 + 0x606C;
   TPDO2 ``0x280 + id`` = 0x6064; every other PDO of the dictionary disabled (bit 31). The
   feedback (:class:`Feedback`): with ``can.sync_period_ms`` > 0, synchronous (type 1) PDOs;
   else with a TPDO event timer (sub-index 5), asynchronous (255) every ``pdo_period_ms``; else
   synchronous TPDOs with this host as the SYNC producer every ``pdo_period_ms`` (a note); else
   (a drive that refuses synchronous types) change of state only (a note). The TPDOs' inhibit
   time (sub-index 3, where present) = half the feedback period, so that it never throttles
   the feedback below its rate;
3. **0x607F max profile velocity** = the robot's largest wheel speed in drive units, clamped to
   the EDS's ``HighLimit`` (a note), read back; no 0x607F (or refused): skipped with a note, the
   limit is the driver's clamp only;
4. **0x6060 = 3** (profile velocity), confirmed by 0x6061; target velocity 0x60FF = 0 (also
   written first of all: a drive left running by a crashed host stops before anything else).

:meth:`DriveSetup.leave_disabled` is what a failed start-up leaves: target 0, controlword
disable voltage (SWITCH ON DISABLED), NMT PRE-OPERATIONAL.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

from drivers.backends.cia402_dict import DriveDictionary, SdoError
from drivers.devices import cia402_od as od402
from fleetd.config import CanConfig
from fleetd.errors import DriverError

POLL_S = 0.003
"""Polling interval while waiting for a drive [s]."""


class Feedback(Enum):
    """How the drive's TPDOs keep the feedback rate."""

    EVENT_TIMER = "event timer"
    """Asynchronous (type 255) with the event timer 0x18xx:05 = ``pdo_period_ms``."""
    SYNC = "sync"
    """Synchronous (type 1): one TPDO per SYNC of this host."""
    CHANGE_OF_STATE = "change of state"
    """Asynchronous without a timer: only when the drive's values change (the last resort)."""


class Watchdog(Enum):
    """The drive's watchdog of this host."""

    HEARTBEAT = "heartbeat"
    GUARDING = "guarding"
    NONE = "none"


@dataclass
class DrivePlan:
    """What :meth:`DriveSetup.configure` did to one drive.

    Attributes:
        watchdog: the watchdog armed (``NONE`` when none is).
        feedback: how its TPDOs come.
        notes: standing notes for ``state.warnings`` (absent optional objects and what fleetd
            does instead, a drive without a watchdog).
        max_velocity: 0x607F written [drive units], None when skipped.
        abort_option: 0x6007 written, None when absent.
    """

    watchdog: Watchdog = Watchdog.NONE
    feedback: Feedback = Feedback.EVENT_TIMER
    notes: list[str] = field(default_factory=list)
    max_velocity: int | None = None
    abort_option: int | None = None


@dataclass(frozen=True)
class PdoLayout:
    """One PDO fleetd uses: communication index, COB-ID (no flags), mapped (index, sub, bits)."""

    com: int
    cob_id: int
    objects: tuple[tuple[int, int, int], ...]

    @property
    def tpdo(self) -> bool:
        """A TPDO (else an RPDO)."""
        return self.com >= od402.TPDO_COM

    @property
    def name(self) -> str:
        """``TPDO1``, ..."""
        return od402.pdo_name(self.com)


def pdo_layout(node_id: int) -> tuple[PdoLayout, PdoLayout, PdoLayout]:
    """RPDO1 = 0x60FF; TPDO1 = 0x6041 + 0x606C; TPDO2 = 0x6064 (COB-IDs relative to the node)."""
    return (
        PdoLayout(od402.RPDO_COM, 0x200 + node_id, ((od402.TARGET_VELOCITY, 0, 32),)),
        PdoLayout(
            od402.TPDO_COM,
            0x180 + node_id,
            ((od402.STATUSWORD, 0, 16), (od402.VELOCITY_ACTUAL, 0, 32)),
        ),
        PdoLayout(od402.TPDO_COM + 1, 0x280 + node_id, ((od402.POSITION_ACTUAL, 0, 32),)),
    )


MANDATORY = (
    od402.CONTROLWORD,
    od402.STATUSWORD,
    od402.MODES_OF_OPERATION,
    od402.MODES_DISPLAY,
    od402.POSITION_ACTUAL,
    od402.VELOCITY_ACTUAL,
    od402.TARGET_VELOCITY,
)
"""The CiA 402 objects of profile velocity that every drive must have."""


class DriveSetup:
    """Configures one drive from its dictionary (see the module docstring).

    Args:
        name: ``CAN node 1 (left)``.
        node_id: the drive's node id.
        dictionary: what the drive has.
        settings: the robot's merged ``can`` section.
        host_timeout_ms: the drive's timeout of the host [ms] (0x1016:01 time, guarding life).
        max_velocity: the robot's largest wheel speed in drive units [drive units].
        max_speed_text: that speed in words (``6.00 rad/s``), for the 0x607F note.
    """

    def __init__(
        self,
        name: str,
        node_id: int,
        dictionary: DriveDictionary,
        settings: CanConfig,
        host_timeout_ms: int,
        max_velocity: int,
        max_speed_text: str,
    ) -> None:
        self.name = name
        self.node_id = node_id
        self.od = dictionary
        self.settings = settings
        self.host_timeout_ms = host_timeout_ms
        self.max_velocity = max_velocity
        self.max_speed_text = max_speed_text

    # --- the whole configuration ------------------------------------------------------------
    def configure(self, state_timeout_s: float) -> DrivePlan:
        """Write the drive's configuration (PRE-OPERATIONAL, power stage off); what it did.

        Raises:
            DriverError: a mandatory object is absent or refused, a watchdog that is required
                cannot be armed, 0x6061 does not confirm profile velocity (each naming the
                object, what it is and why).
        """
        for index in MANDATORY:
            if not self.od.has(index):
                raise DriverError(
                    f"{self.name}: {self.od.describe(index, 0)} is absent from its dictionary "
                    f"({self.od.source}): not a CiA 402 profile velocity drive"
                )
        self.od.write(od402.TARGET_VELOCITY, 0, 0)  # a drive left running stops first
        plan = DrivePlan()
        self._watchdog(plan)
        self._pdos(plan)
        self._max_velocity(plan)
        self.od.write(od402.MODES_OF_OPERATION, 0, od402.PROFILE_VELOCITY_MODE)
        self._wait_mode(od402.PROFILE_VELOCITY_MODE, state_timeout_s)
        self.od.write(od402.TARGET_VELOCITY, 0, 0)
        return plan

    # --- 1. the watchdog ----------------------------------------------------------------------
    def _can_heartbeat(self) -> str | None:
        """None when 0x1016 can watch the host, else why not."""
        if not self.od.has(od402.CONSUMER_HEARTBEAT, 0) or not self.od.has(
            od402.CONSUMER_HEARTBEAT, 1
        ):
            return "no 0x1016 (consumer heartbeat time)"
        if not self.od.has(od402.HEARTBEAT_TIME):
            return "no 0x1017 (producer heartbeat time)"
        return None

    def _can_guard(self) -> str | None:
        """None when node guarding can watch the host, else why not."""
        missing = [
            f"0x{i:04X} ({od402.object_name(i)})"
            for i in (od402.GUARD_TIME, od402.LIFE_TIME_FACTOR)
            if not self.od.has(i)
        ]
        return f"no {' / '.join(missing)} (node guarding)" if missing else None

    def guard_times(self) -> tuple[int, int]:
        """``(guard time [ms], life time factor)`` written for node guarding."""
        s = self.settings
        guard = s.host_heartbeat_ms
        factor = max(1, min(255, self.host_timeout_ms // guard))
        return guard, factor

    def _arm_heartbeat(self) -> None:
        s = self.settings
        count = self.od.read(od402.CONSUMER_HEARTBEAT, 0)
        if count < 1:
            raise DriverError(
                f"{self.name}: {self.od.describe(od402.CONSUMER_HEARTBEAT, 0)} reads back {count}"
            )
        self.od.write(od402.HEARTBEAT_TIME, 0, s.heartbeat_period_ms)
        entry = (s.host_node_id << 16) | self.host_timeout_ms
        self.od.write_checked(od402.CONSUMER_HEARTBEAT, 1, entry)

    def _arm_guarding(self) -> None:
        if self.od.has(od402.HEARTBEAT_TIME):
            self.od.write(od402.HEARTBEAT_TIME, 0, 0)  # CiA 301: heartbeat or guarding, not both
        guard, factor = self.guard_times()
        self.od.write_checked(od402.GUARD_TIME, 0, guard)
        self.od.write_checked(od402.LIFE_TIME_FACTOR, 0, factor)

    def _watchdog(self, plan: DrivePlan) -> None:
        s = self.settings
        wanted = s.watchdog
        if wanted == "none":
            plan.notes.append(
                f"{self.name}: no drive watchdog (can.watchdog: none): the drive keeps its last "
                "speed if this host goes silent"
            )
            self._drive_heartbeat_only()
            return
        order = {"auto": ("heartbeat", "guarding"), "heartbeat": ("heartbeat",)}.get(
            wanted, ("guarding",)
        )
        tried: list[str] = []
        for kind in order:
            why = self._can_heartbeat() if kind == "heartbeat" else self._can_guard()
            if why is not None:
                tried.append(f"{why} in its dictionary ({self.od.source})")
                continue
            try:
                if kind == "heartbeat":
                    self._arm_heartbeat()
                else:
                    self._arm_guarding()
                self._abort_option(plan)
            except DriverError as exc:
                if isinstance(exc, SdoError) and exc.abort_code is None:
                    raise  # the drive does not answer: not a matter of its watchdog
                tried.append(str(exc).removeprefix(f"{self.name}: "))
                continue  # refused, or read back another value: the next kind, if any
            plan.watchdog = Watchdog.HEARTBEAT if kind == "heartbeat" else Watchdog.GUARDING
            return
        reason = "; ".join(tried)
        if s.require_drive_watchdog:
            raise DriverError(
                f"{self.name}: no drive watchdog (can.watchdog: {wanted}): {reason}; the drive "
                "would keep its last speed if this host went silent (can.watchdog: none or "
                "can.require_drive_watchdog: false to run without it)"
            )
        plan.notes.append(f"{self.name}: no drive watchdog: {reason}")
        self._drive_heartbeat_only()

    def _drive_heartbeat_only(self) -> None:
        """Without a watchdog of the host: the drive's own heartbeat still shows it is alive."""
        if not self.od.has(od402.HEARTBEAT_TIME):
            raise DriverError(
                f"{self.name}: no 0x1017 (producer heartbeat time) and no watchdog: nothing "
                "would show that the drive is alive"
            )
        self.od.write(od402.HEARTBEAT_TIME, 0, self.settings.heartbeat_period_ms)

    def _abort_option(self, plan: DrivePlan) -> None:
        """0x6007 = quick stop, else the strongest other reaction its limits allow."""
        index = od402.ABORT_CONNECTION
        if not self.od.has(index):
            plan.notes.append(
                f"{self.name}: no 0x6007 (abort connection option code): on a watchdog trip "
                "the drive reacts as its firmware does (not configurable)"
            )
            return
        refused: SdoError | None = None
        for value in (od402.ABORT_QUICK_STOP, 2, 1):
            if not self.od.allows(index, 0, value):
                continue
            try:
                self.od.write_checked(index, 0, value)
            except SdoError as exc:
                if not exc.out_of_range:
                    raise
                refused = exc
                continue
            plan.abort_option = value
            if value != od402.ABORT_QUICK_STOP:
                plan.notes.append(
                    f"{self.name}: 0x6007 = {value} ({od402.ABORT_REACTIONS[value]}): the drive "
                    "refuses 3 (quick stop)"
                )
            return
        if refused is not None:
            raise refused
        raise DriverError(
            f"{self.name}: {self.od.describe(index, 0)}: its limits {self.od.limits(index, 0)} "
            "allow no reaction that stops the motor (3, 2 or 1)"
        )

    # --- 2. the PDOs --------------------------------------------------------------------------
    def feedback_mode(self) -> Feedback:
        """How this drive's TPDOs can keep ``pdo_period_ms`` (see :class:`Feedback`)."""
        if self.settings.sync_period_ms > 0:
            return Feedback.SYNC
        tpdos = [p for p in pdo_layout(self.node_id) if p.tpdo]
        if all(self.od.has(p.com, 5) for p in tpdos):
            return Feedback.EVENT_TIMER
        if all(self.od.allows(p.com, 2, 1) for p in tpdos):
            return Feedback.SYNC
        return Feedback.CHANGE_OF_STATE

    def feedback_period_ms(self) -> float:
        """The period the feedback comes at [ms]."""
        s = self.settings
        return s.sync_period_ms if s.sync_period_ms > 0 else float(s.pdo_period_ms)

    def _pdos(self, plan: DrivePlan) -> None:
        mode = self.feedback_mode()
        if mode == Feedback.SYNC and self.settings.sync_period_ms <= 0:
            plan.notes.append(
                f"{self.name}: no TPDO event timer (0x1800:05): feedback by SYNC every "
                f"{self.settings.pdo_period_ms} ms (this host is the SYNC producer)"
            )
        try:
            self._write_pdos(mode)
        except SdoError as exc:
            if mode != Feedback.SYNC or not exc.out_of_range or self.settings.sync_period_ms > 0:
                raise
            mode = Feedback.CHANGE_OF_STATE  # the drive refuses synchronous TPDOs
            plan.notes.pop()
            self._write_pdos(mode)
        if mode == Feedback.CHANGE_OF_STATE:
            plan.notes.append(
                f"{self.name}: no TPDO event timer (0x1800:05) and no synchronous TPDOs: "
                "feedback only when the drive's values change (a drive at rest reads as stale "
                "feedback after can.feedback_timeout_ms)"
            )
        plan.feedback = mode
        layout = pdo_layout(self.node_id)
        used = {p.com for p in layout}
        for base in (od402.RPDO_COM, od402.TPDO_COM):
            for com in self.od.pdo_records(base):
                if com not in used:
                    self._disable_pdo(com, plan)

    def _write_pdos(self, mode: Feedback) -> None:
        period = self.feedback_period_ms()
        user_sync = self.settings.sync_period_ms > 0
        for pdo in pdo_layout(self.node_id):
            if pdo.tpdo:
                trans = 1 if mode == Feedback.SYNC else 255
            else:
                trans = 1 if user_sync else 255
            self._write_pdo(pdo, trans, mode, period)

    def _write_pdo(self, pdo: PdoLayout, trans: int, mode: Feedback, period_ms: float) -> None:
        od, com, mapping = self.od, pdo.com, pdo.com + 0x200
        for index, sub in ((com, 1), (com, 2), (mapping, 0)):
            if not od.has(index, sub):
                raise DriverError(
                    f"{self.name}: {od.describe(index, sub)} is absent from its dictionary "
                    f"({od.source}): {pdo.name} is needed"
                )
        for k in range(1, len(pdo.objects) + 1):
            if not od.has(mapping, k):
                raise DriverError(
                    f"{self.name}: {od.describe(mapping, k)} is absent from its dictionary "
                    f"({od.source}): {pdo.name} maps {len(pdo.objects)} objects"
                )
        rtr = od.read(com, 1) & od402.PDO_NO_RTR  # bit 30 as the drive has it
        od.write(com, 1, od402.PDO_DISABLED | rtr | pdo.cob_id)
        od.write(com, 2, trans)
        if pdo.tpdo and od.has(com, 3):
            inhibit = int(period_ms * 10 // 2)  # [100 us]: half the feedback period
            if mode == Feedback.CHANGE_OF_STATE:
                inhibit = int(period_ms * 10)
            lo, hi = od.limits(com, 3)
            inhibit = max(lo or 0, min(hi if hi is not None else 0xFFFF, inhibit))
            od.write(com, 3, inhibit)
        if pdo.tpdo and od.has(com, 5):
            od.write(com, 5, round(period_ms) if mode == Feedback.EVENT_TIMER else 0)
        od.write(mapping, 0, 0)
        for k, (index, sub, bits) in enumerate(pdo.objects, start=1):
            od.write(mapping, k, (index << 16) | (sub << 8) | bits)
        od.write(mapping, 0, len(pdo.objects))
        od.write(com, 1, rtr | pdo.cob_id)

    def _disable_pdo(self, com: int, plan: DrivePlan) -> None:
        od = self.od
        if not od.has(com, 1):
            return
        cob = od.read(com, 1)
        if cob & od402.PDO_DISABLED:
            return
        if not od.writable(com, 1):
            plan.notes.append(
                f"{self.name}: {od402.pdo_name(com)} stays enabled ({od.describe(com, 1)} is "
                "read-only): its frames load the bus"
            )
            return
        try:
            od.write(com, 1, cob | od402.PDO_DISABLED)
        except SdoError as exc:
            if exc.abort_code is None:
                raise
            plan.notes.append(
                f"{exc}: {od402.pdo_name(com)} stays enabled, its frames load the bus"
            )

    # --- 3. the speed limit -------------------------------------------------------------------
    def _max_velocity(self, plan: DrivePlan) -> None:
        index = od402.MAX_PROFILE_VELOCITY
        software = "the wheel speed limit is the driver's clamp only"
        if not self.od.has(index):
            plan.notes.append(f"{self.name}: no 0x607F (max profile velocity): {software}")
            return
        if not self.od.writable(index, 0):
            plan.notes.append(
                f"{self.name}: 0x607F (max profile velocity) is read-only: {software}"
            )
            return
        value = max(0, min(0xFFFFFFFF, self.max_velocity))
        lo, hi = self.od.limits(index, 0)
        if hi is not None and value > hi:
            value = hi
            plan.notes.append(
                f"{self.name}: 0x607F (max profile velocity) clamped to its HighLimit {hi} "
                f"(below the robot's {self.max_speed_text} = {self.max_velocity} drive units): "
                "the drive bounds the wheel below the commanded speeds"
            )
        if lo is not None and value < lo:
            value = lo
        try:
            self.od.write_checked(index, 0, value)
        except SdoError as exc:
            if not exc.out_of_range:
                raise
            plan.notes.append(f"{exc}: {software}")
            return
        plan.max_velocity = value

    # --- 4. the mode --------------------------------------------------------------------------
    def _wait_mode(self, mode: int, timeout_s: float) -> None:
        """Wait for 0x6061 (modes of operation display) to show ``mode``."""
        deadline = time.monotonic() + timeout_s
        shown = self.od.read(od402.MODES_DISPLAY)
        while shown != mode and time.monotonic() < deadline:
            time.sleep(POLL_S)
            shown = self.od.read(od402.MODES_DISPLAY)
        if shown != mode:
            raise DriverError(
                f"{self.name}: 0x6061 (modes of operation display) is {shown} after writing "
                f"0x6060 = {mode} (profile velocity), waited {1000 * timeout_s:.0f} ms"
            )

    # --- after a failure ----------------------------------------------------------------------
    def leave_disabled(self) -> list[str]:
        """Target 0 and disable voltage by SDO (best effort); the steps that failed.

        A drive that never answered this host was never configured or enabled by it: nothing
        is sent (each transfer would only wait for its timeout).
        """
        failed: list[str] = []
        if not self.od.port.answered:
            return failed
        for index, value in (
            (od402.TARGET_VELOCITY, 0),
            (od402.CONTROLWORD, od402.CW_DISABLE_VOLTAGE),
        ):
            try:
                self.od.port.download(
                    index, 0, "<i" if index == od402.TARGET_VELOCITY else "<H", value
                )
            except SdoError as exc:
                failed.append(str(exc))
        return failed


def wheel_limit(omega_max: float, counts_per_rad: float, units_per_count: float) -> int:
    """The wheel speed ``omega_max`` [rad/s] in drive units, rounded up [drive units]."""
    return math.ceil(omega_max * counts_per_rad * units_per_count)
