"""A second CiA 402 drive for tests, written from CiA 301 / CiA 402, on raw python-can.

It shares no code with the project's simulated drive (``drivers/devices/cia402_sim.py``, which
is built on canopen's LocalNode and the project's object dictionary): it has its own object
dictionary, its own expedited SDO server, NMT slave, PDO engine and 402 state machine, so that
a wrong reading of the standards in the project's drive and backend does not pass unseen.

What it implements (and the standard's clause it follows):

- **NMT slave** (CiA 301 7.2.8.3): boot-up frame ``0x700 + id`` = 0x00, then PRE-OPERATIONAL;
  commands on COB-ID 0: 0x01 start (OPERATIONAL), 0x02 stop (STOPPED: no SDO, no PDO), 0x80
  enter PRE-OPERATIONAL, 0x81 reset node / 0x82 reset communication (defaults again, boot-up).
- **Heartbeat producer** 0x1017 [ms]: one byte, the NMT state (0x05 / 0x7F / 0x04).
- **Heartbeat consumer** 0x1016 (CiA 301 7.2.8.3.2.2): sub 0 = number of entries, sub n =
  ``node id (bits 16-23) | time [ms] (bits 0-15)``; an entry with node 0 or time 0 is unused.
  Monitoring of a node starts with its first heartbeat after the entry is set; when ``time``
  passes without one, the heartbeat event fires once (EMCY 0x8130) and the drive reacts by
  the **abort connection option code 0x6007** (CiA 402 6.2.1): 0 no action, 1 fault, 2 disable
  voltage command, 3 quick stop command. Monitoring starts again with the next heartbeat.
- **SDO server** (CiA 301 7.2.4.3), expedited transfers only (every object here fits 4
  bytes): initiate download 0x2F / 0x2B / 0x27 / 0x23 (size given) or 0x22, answer 0x60;
  initiate upload 0x40, answer 0x4F / 0x4B / 0x47 / 0x43; abort 0x80 with the code
  (0x06020000 no object, 0x06090011 no sub-index, 0x06010002 read-only, 0x06070010 length
  mismatch, 0x06040041 / 0x06040042 not mappable / mapping too long, 0x08000022 device state,
  0x05040001 segmented or block transfers, which this drive does not do).
- **PDOs** (CiA 301 7.2.2): communication 0x1400-0x1403 (RPDO) / 0x1800-0x1803 (TPDO): sub 1
  COB-ID (bit 31 = not valid), sub 2 transmission type, sub 3 inhibit, sub 5 event timer [ms],
  sub 6 SYNC start; mapping 0x1600 / 0x1A00 (+n): sub 0 count (entries may only be written
  while it is 0), sub k = ``index << 16 | sub << 8 | bits``. Only in OPERATIONAL. RPDOs of type
  254 / 255 apply at once, 0-240 at the next SYNC; TPDOs of type 254 / 255 go out on the event
  timer and when a mapped statusword changes, type 1-240 every n-th SYNC.
- **The 402 power state machine** (CiA 402 6.3.1, transitions 2-16) driven by the controlword
  0x6040, reported in the statusword 0x6041; quick stop option code 0x605A: 1 / 2 slow down and
  go to SWITCH ON DISABLED, 5 / 6 slow down and stay in QUICK STOP ACTIVE.
- **Profile velocity** (mode 3): 0x6061 follows 0x6060 one tick later; in OPERATION ENABLED the
  velocity actual 0x606C ramps to the target 0x60FF (bounded by 0x607F max profile velocity)
  at the profile acceleration 0x6083; quick stop ramps to 0 at 0x6085; the other states hold
  no torque (velocity 0).

Everything the drive does is time-stamped on its own ``time.monotonic()`` clock: the last host
heartbeat it received, each watchdog trip, the time it stopped, its state history.
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass, field

import can

# Statusword bits (CiA 402 6.3.2): 0 ready to switch on, 1 switched on, 2 operation enabled,
# 3 fault, 4 voltage enabled, 5 quick stop (0 = active), 6 switch on disabled, 9 remote.
STATUSWORDS = {
    "NOT_READY_TO_SWITCH_ON": 0x0000,
    "SWITCH_ON_DISABLED": 0x0040,
    "READY_TO_SWITCH_ON": 0x0031,
    "SWITCHED_ON": 0x0033,
    "OPERATION_ENABLED": 0x0037,
    "QUICK_STOP_ACTIVE": 0x0017,
    "FAULT_REACTION_ACTIVE": 0x001F,
    "FAULT": 0x0008,
}
REMOTE = 0x0200
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUBINDEX = 0x06090011
ABORT_READ_ONLY = 0x06010002
ABORT_LENGTH = 0x06070010
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAP_TOO_LONG = 0x06040042
ABORT_DEVICE_STATE = 0x08000022
ABORT_COMMAND = 0x05040001
EMCY_HEARTBEAT = 0x8130
TICK_S = 0.002


@dataclass
class Entry:
    """One object dictionary entry: size [bytes], signed, access, value, PDO-mappable."""

    size: int
    signed: bool
    access: str  # "ro" | "rw"
    value: int
    mappable: bool = False

    def encode(self) -> bytes:
        """Little-endian bytes of the value."""
        return self.value.to_bytes(self.size, "little", signed=self.signed)


@dataclass
class Pdo:
    """A PDO as configured: COB-ID, valid, transmission type, event timer [ms], mapping."""

    cob_id: int
    valid: bool
    trans_type: int
    event_ms: int
    mapping: list[tuple[int, int, int]] = field(default_factory=list)


def _dictionary(node_id: int) -> dict[tuple[int, int], Entry]:
    d: dict[tuple[int, int], Entry] = {
        (0x1000, 0): Entry(4, False, "ro", 0x00020192),
        (0x1001, 0): Entry(1, False, "ro", 0, True),
        (0x1016, 0): Entry(1, False, "ro", 1),
        (0x1016, 1): Entry(4, False, "rw", 0),
        (0x1017, 0): Entry(2, False, "rw", 0),
        (0x603F, 0): Entry(2, False, "ro", 0, True),
        (0x6040, 0): Entry(2, False, "rw", 0, True),
        (0x6041, 0): Entry(2, False, "ro", STATUSWORDS["SWITCH_ON_DISABLED"] | REMOTE, True),
        (0x6007, 0): Entry(2, True, "rw", 1),
        (0x605A, 0): Entry(2, True, "rw", 2),
        (0x6060, 0): Entry(1, True, "rw", 0, True),
        (0x6061, 0): Entry(1, True, "ro", 0, True),
        (0x6064, 0): Entry(4, True, "ro", 0, True),
        (0x606C, 0): Entry(4, True, "ro", 0, True),
        (0x607F, 0): Entry(4, False, "rw", 0xFFFFFFFF),
        (0x6083, 0): Entry(4, False, "rw", 1_000_000),
        (0x6085, 0): Entry(4, False, "rw", 1_000_000),
        (0x60FF, 0): Entry(4, True, "rw", 0, True),
    }
    for n in range(4):
        rx_cob = (0x200 + 0x100 * n + node_id) | (0 if n == 0 else 0x80000000)
        tx_cob = (0x180 + 0x100 * n + node_id) | (0 if n < 2 else 0x80000000)
        for base, cob, last in ((0x1400, rx_cob, 5), (0x1800, tx_cob, 6)):
            d[(base + n, 0)] = Entry(1, False, "ro", last)
            d[(base + n, 1)] = Entry(4, False, "rw", cob)
            d[(base + n, 2)] = Entry(1, False, "rw", 255)
            d[(base + n, 3)] = Entry(2, False, "rw", 0)
            d[(base + n, 5)] = Entry(2, False, "rw", 0)
            if last == 6:
                d[(base + n, 6)] = Entry(1, False, "rw", 0)
        for base in (0x1600, 0x1A00):
            d[(base + n, 0)] = Entry(1, False, "rw", 0)
            for k in range(1, 9):
                d[(base + n, k)] = Entry(4, False, "rw", 0)
    d[(0x1600, 0)].value, d[(0x1600, 1)].value = 1, 0x60FF0020
    d[(0x1A00, 0)].value, d[(0x1A00, 1)].value, d[(0x1A00, 2)].value = 2, 0x60410010, 0x606C0020
    d[(0x1A01, 0)].value, d[(0x1A01, 1)].value = 1, 0x60640020
    return d


class IndependentDrive:
    """One CiA 402 drive on a python-can bus (:meth:`start` / :meth:`stop`, or ``with``).

    Args:
        channel: python-can channel.
        node_id: CANopen node id (1-127).
        interface: python-can interface (``virtual`` in tests).
        refuse: object indices the drive does not have (every access aborts 0x06020000).
        ignore_writes: (index, sub) the drive acknowledges but does not store (a drive that
            reads back another value).
    """

    def __init__(
        self,
        channel: str,
        node_id: int,
        *,
        interface: str = "virtual",
        refuse: set[int] | None = None,
        ignore_writes: set[tuple[int, int]] | None = None,
    ) -> None:
        self.channel, self.interface, self.node_id = channel, interface, node_id
        self.refuse = set(refuse or ())
        self.ignore_writes = set(ignore_writes or ())
        self.lock = threading.RLock()
        self.od = _dictionary(node_id)
        self.nmt = NMT_BOOT
        self.state = "SWITCH_ON_DISABLED"
        self.velocity = 0.0  # [drive units]
        self.position = 0.0  # [counts]
        self.history: list[tuple[float, str]] = []
        """(time [s], 402 state entered), on the drive's clock."""
        self.targets: list[tuple[float, int]] = []
        """(time [s], target velocity) of every RPDO applied."""
        self.host_heartbeat_t: float | None = None
        """When the watched node's last heartbeat arrived [s]; None = not monitoring."""
        self.last_host_heartbeat_t: float | None = None
        """The watched node's last heartbeat ever [s]."""
        self.trips: list[float] = []
        """Times of the heartbeat events (watchdog trips) [s]."""
        self.stopped_t: float | None = None
        """When the velocity reached 0 after the last trip or quick stop [s]."""
        self._prev_cw = 0
        self._sync_count = 0
        self._sync_rx: list[tuple[int, bytes]] = []
        self._next_hb = 0.0
        self._tpdo_due: dict[int, float] = {}
        self._tpdo_sw: dict[int, int] = {}  # statusword last sent per TPDO
        self._bus: can.BusABC | None = None
        self._threads: list[threading.Thread] = []
        self._halt = threading.Event()

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> IndependentDrive:
        """Connect, send the boot-up frame, enter PRE-OPERATIONAL and run."""
        self._bus = can.Bus(interface=self.interface, channel=self.channel)
        self._boot(full=True)
        for target in (self._rx_loop, self._tick_loop):
            t = threading.Thread(target=target, daemon=True, name=f"indep-drive-{self.node_id}")
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        """Stop and disconnect. Safe to call twice."""
        self._halt.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> IndependentDrive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- observation and local commands -------------------------------------------------------
    def get(self, index: int, sub: int = 0) -> int:
        """An object's value."""
        with self.lock:
            return self.od[(index, sub)].value

    def command(self, controlword: int) -> None:
        """Apply a controlword as if it came from the bus (a local panel)."""
        with self.lock:
            self._write(0x6040, 0, controlword)

    def states(self) -> list[str]:
        """The 402 states entered, in order."""
        with self.lock:
            return [s for _, s in self.history]

    # --- internals ----------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes) -> None:
        if self._bus is not None and not self._halt.is_set():
            try:
                self._bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
            except can.CanError:
                pass

    def _boot(self, full: bool) -> None:
        with self.lock:
            fresh = _dictionary(self.node_id)
            for key, entry in fresh.items():
                if full or key[0] < 0x2000:
                    self.od[key] = entry
            self.host_heartbeat_t = None
            self._tpdo_due.clear()
            self._tpdo_sw.clear()
            if full:
                self._enter("SWITCH_ON_DISABLED")
            self.nmt = NMT_BOOT
            self._send(0x700 + self.node_id, bytes([NMT_BOOT]))
            self.nmt = NMT_PRE_OPERATIONAL
            self._next_hb = time.monotonic()

    def _enter(self, state: str) -> None:
        if state != self.state or not self.history:
            self.history.append((time.monotonic(), state))
        self.state = state
        self.od[(0x6041, 0)].value = STATUSWORDS[state] | REMOTE

    def _rx_loop(self) -> None:
        while not self._halt.is_set():
            bus = self._bus
            if bus is None:
                return
            try:
                msg = bus.recv(timeout=0.02)
            except can.CanError:
                return
            if msg is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            with self.lock:
                self._on_frame(msg.arbitration_id, bytes(msg.data))

    def _on_frame(self, cob_id: int, data: bytes) -> None:
        nid = self.node_id
        if cob_id == 0x000:
            self._on_nmt(data)
        elif cob_id == 0x080:
            self._on_sync()
        elif cob_id == 0x600 + nid:
            if self.nmt != NMT_STOPPED:
                self._on_sdo(data)
        elif 0x701 <= cob_id <= 0x77F and len(data) == 1:
            watched, _ = self._consumer()
            if watched and cob_id == 0x700 + watched:
                now = time.monotonic()
                self.host_heartbeat_t = now
                self.last_host_heartbeat_t = now
        elif self.nmt == NMT_OPERATIONAL:
            for pdo in self._pdos(0x1400):
                if pdo.valid and pdo.cob_id == cob_id:
                    if pdo.trans_type <= 240:
                        self._sync_rx.append((cob_id, data))
                    else:
                        self._apply_rpdo(pdo, data)

    def _on_nmt(self, data: bytes) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == 0x01:
            self.nmt = NMT_OPERATIONAL
        elif cmd == 0x02:
            self.nmt = NMT_STOPPED
        elif cmd == 0x80:
            self.nmt = NMT_PRE_OPERATIONAL
        elif cmd in (0x81, 0x82):
            self._boot(full=cmd == 0x81)

    def _abort(self, index: int, sub: int, code: int) -> None:
        self._send(0x580 + self.node_id, struct.pack("<BHBI", 0x80, index, sub, code))

    def _on_sdo(self, data: bytes) -> None:
        if len(data) != 8:
            return
        cs = data[0]
        index, sub = struct.unpack_from("<HB", data, 1)
        ccs = cs >> 5
        if ccs == 4:  # abort from the client
            return
        if index in self.refuse:
            self._abort(index, sub, ABORT_NO_OBJECT)
            return
        if (index, sub) not in self.od:
            known = any(i == index for i, _ in self.od)
            self._abort(index, sub, ABORT_NO_SUBINDEX if known else ABORT_NO_OBJECT)
            return
        entry = self.od[(index, sub)]
        if ccs == 2:  # initiate upload
            raw = entry.encode()
            self._send(
                0x580 + self.node_id,
                bytes([0x43 | ((4 - len(raw)) << 2)]) + data[1:4] + raw.ljust(4, b"\0"),
            )
        elif ccs == 1:  # initiate download
            if not cs & 0x02:
                self._abort(index, sub, ABORT_COMMAND)  # segmented: not supported here
                return
            size = 4 - ((cs >> 2) & 0x03) if cs & 0x01 else entry.size
            if size != entry.size:
                self._abort(index, sub, ABORT_LENGTH)
                return
            if entry.access != "rw":
                self._abort(index, sub, ABORT_READ_ONLY)
                return
            value = int.from_bytes(data[4 : 4 + size], "little", signed=entry.signed)
            code = self._write(index, sub, value)
            if code:
                self._abort(index, sub, code)
            else:
                self._send(0x580 + self.node_id, bytes([0x60]) + data[1:4] + bytes(4))
        else:
            self._abort(index, sub, ABORT_COMMAND)

    def _write(self, index: int, sub: int, value: int) -> int:
        """Store a value (SDO, RPDO or local); an abort code, or 0."""
        if (index, sub) in self.ignore_writes:
            return 0
        if 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
            if sub > 0 and self.od[(index, 0)].value != 0:
                return ABORT_DEVICE_STATE  # CiA 301: disable the mapping (sub 0 = 0) first
            if sub == 0 and value > 0:
                bits = 0
                for k in range(1, value + 1):
                    e = self.od[(index, k)].value
                    obj = self.od.get((e >> 16, (e >> 8) & 0xFF))
                    if obj is None or not obj.mappable or e & 0xFF != 8 * obj.size:
                        return ABORT_NOT_MAPPABLE
                    bits += e & 0xFF
                if value > 8 or bits > 64:
                    return ABORT_MAP_TOO_LONG
        self.od[(index, sub)].value = value
        if index == 0x6040:
            self._controlword(value)
        return 0

    def _consumer(self) -> tuple[int, float]:
        entry = self.od[(0x1016, 1)].value
        node, ms = (entry >> 16) & 0xFF, entry & 0xFFFF
        return (node, ms / 1000.0) if node and ms else (0, 0.0)

    # --- 402 state machine (CiA 402 6.3.1) ----------------------------------------------------
    def _controlword(self, cw: int) -> None:
        prev, self._prev_cw = self._prev_cw, cw
        s = self.state
        if s == "FAULT":
            if cw & 0x80 and not prev & 0x80:  # transition 15: fault reset (rising edge)
                self.od[(0x603F, 0)].value = 0
                self.od[(0x1001, 0)].value = 0
                self._enter("SWITCH_ON_DISABLED")
            return
        if s == "FAULT_REACTION_ACTIVE" or cw & 0x80:
            return
        low = cw & 0x0F
        if not cw & 0x02:
            command = "disable_voltage"
        elif cw & 0x06 == 0x02:
            command = "quick_stop"
        elif cw & 0x07 == 0x06:
            command = "shutdown"
        elif low == 0x07:
            command = "switch_on"  # also "disable operation" from OPERATION ENABLED
        elif low == 0x0F:
            command = "enable"
        else:
            return
        self._do(command)

    def _do(self, command: str) -> None:
        s = self.state
        table = {
            ("SWITCH_ON_DISABLED", "shutdown"): "READY_TO_SWITCH_ON",  # 2
            ("READY_TO_SWITCH_ON", "switch_on"): "SWITCHED_ON",  # 3
            ("READY_TO_SWITCH_ON", "enable"): "OPERATION_ENABLED",  # 3 + 4
            ("READY_TO_SWITCH_ON", "disable_voltage"): "SWITCH_ON_DISABLED",  # 7
            ("READY_TO_SWITCH_ON", "quick_stop"): "SWITCH_ON_DISABLED",  # 7
            ("SWITCHED_ON", "enable"): "OPERATION_ENABLED",  # 4
            ("SWITCHED_ON", "shutdown"): "READY_TO_SWITCH_ON",  # 6
            ("SWITCHED_ON", "disable_voltage"): "SWITCH_ON_DISABLED",  # 10
            ("SWITCHED_ON", "quick_stop"): "SWITCH_ON_DISABLED",  # 10
            ("OPERATION_ENABLED", "switch_on"): "SWITCHED_ON",  # 5
            ("OPERATION_ENABLED", "shutdown"): "READY_TO_SWITCH_ON",  # 8
            ("OPERATION_ENABLED", "disable_voltage"): "SWITCH_ON_DISABLED",  # 9
            ("OPERATION_ENABLED", "quick_stop"): "QUICK_STOP_ACTIVE",  # 11
            ("QUICK_STOP_ACTIVE", "disable_voltage"): "SWITCH_ON_DISABLED",  # 12
            ("QUICK_STOP_ACTIVE", "enable"): "OPERATION_ENABLED",  # 16
        }
        new = table.get((s, command))
        if new is not None:
            if new == "QUICK_STOP_ACTIVE":
                self.stopped_t = None
            self._enter(new)

    def _fault(self, code: int) -> None:
        self.od[(0x603F, 0)].value = code
        self.od[(0x1001, 0)].value = 0x11  # generic + communication
        self._enter("FAULT_REACTION_ACTIVE")
        self._enter("FAULT")

    def _emcy(self, code: int, register: int) -> None:
        self._send(0x080 + self.node_id, struct.pack("<HB5x", code, register))

    # --- PDOs (CiA 301 7.2.2) -----------------------------------------------------------------
    def _pdos(self, com_base: int) -> list[Pdo]:
        out = []
        for n in range(4):
            cob = self.od[(com_base + n, 1)].value
            mapping = []
            for k in range(1, self.od[(com_base + 0x200 + n, 0)].value + 1):
                e = self.od[(com_base + 0x200 + n, k)].value
                mapping.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
            out.append(
                Pdo(
                    cob & 0x7FF,
                    not cob & 0x80000000,
                    self.od[(com_base + n, 2)].value,
                    self.od[(com_base + n, 5)].value,
                    mapping,
                )
            )
        return out

    def _apply_rpdo(self, pdo: Pdo, data: bytes) -> None:
        offset = 0
        for index, sub, bits in pdo.mapping:
            n = bits // 8
            if offset + n > len(data):
                return
            entry = self.od[(index, sub)]
            value = int.from_bytes(data[offset : offset + n], "little", signed=entry.signed)
            offset += n
            self._write(index, sub, value)
            if index == 0x60FF:
                self.targets.append((time.monotonic(), value))

    def _payload(self, pdo: Pdo) -> bytes:
        return b"".join(self.od[(i, s)].encode()[: b // 8] for i, s, b in pdo.mapping)

    def _on_sync(self) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        self._sync_count += 1
        buffered, self._sync_rx = self._sync_rx, []
        for cob_id, data in buffered:
            for pdo in self._pdos(0x1400):
                if pdo.valid and pdo.cob_id == cob_id:
                    self._apply_rpdo(pdo, data)
        for pdo in self._pdos(0x1800):
            if pdo.valid and pdo.trans_type <= 240:
                if pdo.trans_type == 0 or self._sync_count % pdo.trans_type == 0:
                    self._send(pdo.cob_id, self._payload(pdo))

    # --- time ---------------------------------------------------------------------------------
    def _tick_loop(self) -> None:
        last = time.monotonic()
        while not self._halt.wait(TICK_S):
            now = time.monotonic()
            with self.lock:
                self._tick(now, now - last)
            last = now

    def _tick(self, now: float, dt: float) -> None:
        # heartbeat producer
        period = self.od[(0x1017, 0)].value / 1000.0
        if period > 0 and self.nmt != NMT_BOOT and now >= self._next_hb:
            self._send(0x700 + self.node_id, bytes([self.nmt]))
            self._next_hb = max(self._next_hb + period, now)
        # heartbeat consumer -> abort connection option code
        watched, timeout = self._consumer()
        if watched and self.host_heartbeat_t is not None and now - self.host_heartbeat_t > timeout:
            self.host_heartbeat_t = None
            self.trips.append(now)
            self._emcy(EMCY_HEARTBEAT, 0x11)
            action = self.od[(0x6007, 0)].value
            if action == 1:
                self._fault(EMCY_HEARTBEAT)
            elif action == 2:
                self._do("disable_voltage")
            elif action == 3:
                self._do("quick_stop")
        # modes of operation display follows one tick later
        self.od[(0x6061, 0)].value = self.od[(0x6060, 0)].value
        # motion
        v = self.velocity
        if self.state == "OPERATION_ENABLED" and self.od[(0x6061, 0)].value == 3:
            vmax = float(self.od[(0x607F, 0)].value)
            target = max(-vmax, min(vmax, float(self.od[(0x60FF, 0)].value)))
            step = self.od[(0x6083, 0)].value * dt
            v = target if abs(target - v) <= step else v + step * (1 if target > v else -1)
        elif self.state == "QUICK_STOP_ACTIVE":
            step = self.od[(0x6085, 0)].value * dt
            v = 0.0 if abs(v) <= step else v - step * (1 if v > 0 else -1)
            if v == 0.0 and self.od[(0x605A, 0)].value in (1, 2):
                self._enter("SWITCH_ON_DISABLED")
        else:
            v = 0.0
        if v == 0.0 and self.velocity != 0.0:
            self.stopped_t = now
        self.velocity = v
        self.position += v * dt
        self.od[(0x606C, 0)].value = round(v)
        self.od[(0x6064, 0)].value = (round(self.position) + (1 << 31)) % (1 << 32) - (1 << 31)
        # event-driven TPDOs
        if self.nmt != NMT_OPERATIONAL:
            return
        for pdo in self._pdos(0x1800):
            if not pdo.valid or pdo.trans_type < 254:
                continue
            payload = self._payload(pdo)
            sw = self.od[(0x6041, 0)].value
            mapped = any(i == 0x6041 for i, _, _ in pdo.mapping)
            changed = mapped and self._tpdo_sw.get(pdo.cob_id) != sw
            due = pdo.event_ms > 0 and now >= self._tpdo_due.get(pdo.cob_id, 0.0)
            if changed or due:
                self._send(pdo.cob_id, payload)
                self._tpdo_sw[pdo.cob_id] = sw
                if pdo.event_ms > 0:  # a hardware timer: no drift from this loop's 2 ms tick
                    period = pdo.event_ms / 1000.0
                    due_at = self._tpdo_due.get(pdo.cob_id, now)
                    self._tpdo_due[pdo.cob_id] = max(due_at + period, now)
