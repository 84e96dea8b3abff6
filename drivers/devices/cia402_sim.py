"""A simulated CiA 402 motor drive: a :class:`canopen.LocalNode` on a python-can bus.

One :class:`Cia402Drive` is one wheel's drive, with the object dictionary of
:mod:`.cia402_od`. It runs in the calling process (python-can's ``virtual`` interface connects
buses of one process by channel name), on its own :class:`canopen.Network`, and implements:

- **NMT**: boot-up message, PRE-OPERATIONAL, start / stop / reset commands; heartbeat producer
  at the period of 0x1017 [ms] (written by SDO); PDOs only in OPERATIONAL.
- **SDO server** (canopen's) for every object.
- **PDOs** from the communication and mapping parameters in its dictionary (0x1400-0x1BFF,
  predefined COB-IDs ``0x200/0x300/0x400/0x500 + id`` for RPDOs): RPDOs of transmission type
  254/255 apply at once, synchronous ones at the next SYNC; TPDOs of type 1-240 go out every
  n-th SYNC, asynchronous ones (254/255) on their event timer [ms] and when the statusword
  changes.
- **The 402 state machine** on controlword writes (SDO or RPDO): SWITCH ON DISABLED -> 0x06 ->
  READY TO SWITCH ON -> 0x07 -> SWITCHED ON -> 0x0F -> OPERATION ENABLED, 0x02 quick stop, 0x00
  disable voltage, a rising edge of bit 7 resets a fault.
- **Host watchdog** (CiA 301 consumer heartbeat): once 0x1016:01 = ``(node << 16) | ms`` is
  set and a first heartbeat of that node has arrived, a gap longer than ``ms`` sends EMCY
  0x8130 and applies 0x6007 (0 none, 1 FAULT, 2 disable voltage, 3 quick stop, the default of
  the backend); monitoring starts again with the next heartbeat. ``watchdog_trips`` counts.
- **Motion**: only in OPERATION ENABLED with 0x6060 = 3 (profile velocity) does the velocity
  actual (0x606C) follow the target velocity (0x60FF, bounded by 0x607F), with first-order
  dynamics (``tau`` [s]); otherwise it decays to 0. Position actual (0x6064) [counts] integrates
  ``velocity / velocity_units_per_count``.

Faults to inject: :meth:`Cia402Drive.inject_fault` (statusword fault bit, EMCY, error code; a
``persistent`` fault survives a fault reset until :meth:`clear_fault_condition`),
:meth:`set_heartbeat` (heartbeat loss) and :meth:`set_silent` (the drive sends nothing: no
heartbeat, no SDO answers, no PDOs, no EMCY).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import canopen
from canopen.sdo import SdoAbortedError

from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State

NOTIFIER_CYCLE_S = 0.05
"""Wake-up period of the receive thread, which bounds how long ``stop()`` takes [s]."""


def _wrap32(counts: float) -> int:
    """Round to an int32 as a drive's position register does, wrapping around."""
    return (round(counts) + (1 << 31)) % (1 << 32) - (1 << 31)


@dataclass
class _Pdo:
    """A parsed PDO: COB-ID, transmission type, event timer [ms], mapping [(index, sub, bits)]."""

    cob_id: int
    enabled: bool
    trans_type: int
    event_timer: int
    mapping: list[tuple[int, int, int]] = field(default_factory=list)
    next_due: float = 0.0


class Cia402Drive:
    """A simulated CiA 402 drive (:meth:`start` / :meth:`stop`, or ``with``).

    Args:
        channel: python-can channel (a private name for the ``virtual`` interface).
        node_id: CANopen node id (1-127).
        interface: python-can interface (``virtual`` in tests).
        tau: first-order time constant of the motor [s].
        velocity_units_per_count: drive velocity unit per count/s [-] (position integration).
        rate_hz: simulation step rate [Hz].
        start_position: initial position actual [counts].
    """

    def __init__(
        self,
        channel: str,
        node_id: int,
        *,
        interface: str = "virtual",
        tau: float = 0.05,
        velocity_units_per_count: float = 1.0,
        rate_hz: float = 200.0,
        start_position: int = 0,
    ) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id must be in [1, 127], got {node_id}")
        if tau <= 0 or rate_hz <= 0 or velocity_units_per_count <= 0:
            raise ValueError("tau, rate_hz and velocity_units_per_count must be > 0")
        self.channel = channel
        self.interface = interface
        self.node_id = node_id
        self.tau = tau
        self.vupc = velocity_units_per_count
        self.dt = 1.0 / rate_hz
        self._lock = threading.RLock()
        self._state = State.SWITCH_ON_DISABLED
        self._controlword = 0
        self._velocity = 0.0  # [drive units]
        self._position = float(start_position)  # [counts]
        self._fault_code = 0
        self._fault_persistent = False
        self._silent = False
        self._heartbeat = True
        self._sync_count = 0
        self._sync_buffer: list[tuple[int, int, bytes]] = []
        self._pdo_dirty = True
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._state_changed = False
        self.received_targets: deque[int] = deque(maxlen=10000)
        """Target velocities received by RPDO, in drive units, newest last."""
        self.counters: dict[str, int] = {
            "rpdo": 0,
            "tpdo": 0,
            "sync": 0,
            "emcy": 0,
            "watchdog_trips": 0,
        }
        self._host_hb_t: float | None = None  # last heartbeat of the watched node [s]
        self.network: canopen.Network | None = None
        self.node: canopen.LocalNode | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # --- lifecycle ----------------------------------------------------------------------------
    def start(self) -> Cia402Drive:
        """Connect to the bus, boot (boot-up message, PRE-OPERATIONAL) and start simulating."""
        if self._thread is not None:
            return self
        net = canopen.Network()
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        net.connect(interface=self.interface, channel=self.channel, receive_own_messages=False)
        node = canopen.LocalNode(self.node_id, od402.make_od(self.node_id))
        net.add_node(node)
        # Gate the SDO server and NMT slave so that a silent drive answers nothing.
        net.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
        net.subscribe(node.sdo.rx_cobid, self._on_sdo)
        net.unsubscribe(0, node.nmt.on_command)
        net.subscribe(0, self._on_nmt)
        net.subscribe(0x80, self._on_sync)
        for n in range(4):
            net.subscribe(0x200 + 0x100 * n + self.node_id, self._on_rpdo)
        for other in range(1, 128):
            if other != self.node_id:
                net.subscribe(0x700 + other, self._on_heartbeat)
        node.add_write_callback(self._on_write)
        self.network, self.node = net, node
        self._boot()
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, name=f"cia402-sim-{self.node_id}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop simulating and disconnect from the bus. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self.node is not None:
            self.node.nmt.stop_heartbeat()
        if self.network is not None:
            self.network.disconnect()
            self.network = None
        self.node = None

    def __enter__(self) -> Cia402Drive:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- observation --------------------------------------------------------------------------
    @property
    def state(self) -> State:
        """The CiA 402 state."""
        with self._lock:
            return self._state

    @property
    def nmt_state(self) -> str:
        """The NMT state (``OPERATIONAL``, ``PRE-OPERATIONAL``, ...)."""
        assert self.node is not None
        return self.node.nmt.state

    def value(self, index: int, subindex: int = 0) -> int:
        """Return an object's current value from the drive's dictionary."""
        assert self.node is not None
        obj = self.node.object_dictionary.get_variable(index, subindex)
        assert obj is not None
        return int(obj.decode_raw(self.node.get_data(index, subindex)))

    @property
    def target_velocity(self) -> int:
        """0x60FF [drive units]."""
        return self.value(od402.TARGET_VELOCITY)

    @property
    def velocity_actual(self) -> int:
        """0x606C [drive units]."""
        return self.value(od402.VELOCITY_ACTUAL)

    @property
    def position_actual(self) -> int:
        """0x6064 [counts]."""
        return self.value(od402.POSITION_ACTUAL)

    # --- fault injection ----------------------------------------------------------------------
    def inject_fault(self, code: int = 0x2310, persistent: bool = False) -> None:
        """Fault the drive: FAULT state, error code ``code``, EMCY (e.g. 0x2310 over-current).

        Args:
            code: EMCY / 0x603F error code.
            persistent: the fault survives fault resets until :meth:`clear_fault_condition`.
        """
        with self._lock:
            self._fault_code = code
            self._fault_persistent = persistent
            self._enter_fault()

    def clear_fault_condition(self) -> None:
        """Let the next fault reset succeed."""
        with self._lock:
            self._fault_persistent = False

    def set_heartbeat(self, enabled: bool) -> None:
        """Stop (False) or restart (True) the heartbeat producer."""
        with self._lock:
            self._heartbeat = enabled
            self._apply_heartbeat()

    def set_silent(self, silent: bool) -> None:
        """Silence the drive entirely (True) or bring it back (False)."""
        with self._lock:
            self._silent = silent
            self._apply_heartbeat()

    # --- internals ----------------------------------------------------------------------------
    def _store(self, index: int, value: int, subindex: int = 0) -> None:
        assert self.node is not None
        obj = self.node.object_dictionary.get_variable(index, subindex)
        assert obj is not None
        self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def _boot(self) -> None:
        assert self.node is not None and self.network is not None
        with self._lock:
            self._set_state(State.SWITCH_ON_DISABLED)
            self._host_hb_t = None
            self._store(od402.POSITION_ACTUAL, _wrap32(self._position))
            self.node.nmt.stop_heartbeat()
            self.node.nmt.state = "RESET"  # INITIALISING: sends the boot-up message
            self.node.nmt.state = "PRE-OPERATIONAL"  # starts the heartbeat (0x1017)
            self._apply_heartbeat()
            self._pdo_dirty = True

    def _apply_heartbeat(self) -> None:
        assert self.node is not None
        if self._silent or not self._heartbeat:
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self.value(od402.HEARTBEAT_TIME))

    def _set_state(self, state: State) -> None:
        if state != self._state:
            self._state_changed = True
        self._state = state
        self._store(od402.STATUSWORD, od402.STATUSWORD_OF[state])

    def _emcy(self, code: int, register: int) -> None:
        assert self.node is not None
        if not self._silent:
            self.node.emcy.send(code, register)
            self.counters["emcy"] += 1

    def _enter_fault(self) -> None:
        self._set_state(State.FAULT)
        self._store(od402.ERROR_CODE, self._fault_code)
        self._store(od402.ERROR_REGISTER, 0x01 | (0x02 if self._fault_code >> 12 == 2 else 0))
        self._emcy(self._fault_code, 0x01)

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or self.node is None:
            return
        self.node.sdo.on_request(can_id, data, timestamp)

    def _consumer(self) -> tuple[int, float]:
        """The watched node id and its heartbeat timeout [s] (0, 0 when off)."""
        entry = self.value(od402.CONSUMER_HEARTBEAT, 1)
        node, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
        return (node, ms / 1000.0) if node and ms else (0, 0.0)

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self.node is None:
                return
            node, _ = self._consumer()
            if node and can_id == 0x700 + node:
                self._host_hb_t = time.monotonic()

    def _watch_host(self, now: float) -> None:
        """Apply 0x6007 when the watched heartbeat is overdue (lock held)."""
        node, timeout = self._consumer()
        if not node or self._host_hb_t is None or now - self._host_hb_t <= timeout:
            return
        self._host_hb_t = None  # monitoring restarts with the next heartbeat
        self.counters["watchdog_trips"] += 1
        action = self.value(od402.ABORT_CONNECTION)
        s = self._state
        if action == 1:
            self._fault_code = od402.EMCY_HEARTBEAT
            self._enter_fault()
            return
        self._emcy(od402.EMCY_HEARTBEAT, 0x10)  # communication error
        if action == 2 or (action == 3 and s != State.OPERATION_ENABLED):
            if s in (
                State.READY_TO_SWITCH_ON,
                State.SWITCHED_ON,
                State.OPERATION_ENABLED,
                State.QUICK_STOP_ACTIVE,
            ):
                self._set_state(State.SWITCH_ON_DISABLED)
        elif action == 3:
            self._set_state(State.QUICK_STOP_ACTIVE)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or self.node is None or len(data) < 2:
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        if cmd in (0x81, 0x82):  # reset node / reset communication: reboot
            with self._lock:
                keep = (
                    {}
                    if cmd == 0x81
                    else {k: v for k, v in self.node.data_store.items() if k >= 0x2000}
                )
                self.node.data_store.clear()
                self.node.data_store.update(keep)
                if cmd == 0x81:
                    self._fault_code = 0
                self._boot()
            return
        self.node.nmt.on_command(can_id, data, timestamp)
        with self._lock:
            self._pdo_dirty = True

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes, **_: Any) -> None:
        """Called by the SDO server (and RPDOs) before a value is stored."""
        with self._lock:
            if 0x1400 <= index < 0x1C00:
                self._pdo_dirty = True
            elif index == od402.CONTROLWORD:
                self._controlword_written(struct.unpack("<H", data)[0])
            elif index == od402.MODES_OF_OPERATION:
                self._store(od402.MODES_DISPLAY, struct.unpack("<b", data)[0])
            elif index == od402.HEARTBEAT_TIME and (self._silent or not self._heartbeat):
                assert self.node is not None
                self.node.nmt.stop_heartbeat()  # canopen restarted it; the loss is injected

    def _controlword_written(self, cw: int) -> None:
        prev, self._controlword = self._controlword, cw
        s = self._state
        if s in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            if cw & 0x80 and not prev & 0x80 and s == State.FAULT:
                if self._fault_persistent:
                    self._emcy(self._fault_code, 0x01)
                    return
                self._fault_code = 0
                self._store(od402.ERROR_CODE, 0)
                self._store(od402.ERROR_REGISTER, 0)
                self._emcy(0x0000, 0x00)  # error reset
                self._set_state(State.SWITCH_ON_DISABLED)
            return
        if cw & 0x80:
            return
        disable_voltage = not cw & 0x02
        quick_stop = cw & 0x06 == 0x02
        shutdown = cw & 0x87 == 0x06
        switch_on = cw & 0x8F == 0x07
        enable = cw & 0x8F == 0x0F
        new = s
        if s == State.SWITCH_ON_DISABLED:
            if shutdown:
                new = State.READY_TO_SWITCH_ON
        elif s == State.READY_TO_SWITCH_ON:
            if disable_voltage or quick_stop:
                new = State.SWITCH_ON_DISABLED
            elif switch_on:
                new = State.SWITCHED_ON
            elif enable:
                new = State.OPERATION_ENABLED
        elif s == State.SWITCHED_ON:
            if disable_voltage or quick_stop:
                new = State.SWITCH_ON_DISABLED
            elif shutdown:
                new = State.READY_TO_SWITCH_ON
            elif enable:
                new = State.OPERATION_ENABLED
        elif s == State.OPERATION_ENABLED:
            if disable_voltage:
                new = State.SWITCH_ON_DISABLED
            elif quick_stop:
                new = State.QUICK_STOP_ACTIVE
            elif shutdown:
                new = State.READY_TO_SWITCH_ON
            elif switch_on:
                new = State.SWITCHED_ON
        elif s == State.QUICK_STOP_ACTIVE:
            if disable_voltage:
                new = State.SWITCH_ON_DISABLED
            elif enable:
                new = State.OPERATION_ENABLED
        self._set_state(new)

    def _parse_pdos(self) -> None:
        """Re-read the PDO parameters from the dictionary (lock held)."""
        assert self.node is not None
        if not self._pdo_dirty:
            return
        self._pdo_dirty = False
        old = {p.cob_id: p.next_due for p in self._tpdos}
        for base, out in ((0x1400, self._rpdos), (0x1800, self._tpdos)):
            out.clear()
            for n in range(4):
                try:
                    cob = self.value(base + n, 1)
                    trans = self.value(base + n, 2)
                    timer = self.value(base + n, 5)
                    count = self.value(base + 0x200 + n, 0)
                    mapping = []
                    for k in range(1, count + 1):
                        entry = self.value(base + 0x200 + n, k)
                        mapping.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
                except (SdoAbortedError, KeyError, AssertionError):
                    continue
                pdo = _Pdo(cob & 0x7FF, not cob & od402.PDO_DISABLED, trans, timer, mapping)
                pdo.next_due = old.get(pdo.cob_id, 0.0)
                out.append(pdo)

    def _operational(self) -> bool:
        return self.node is not None and self.node.nmt.state == "OPERATIONAL"

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or not self._operational():
            return
        with self._lock:
            self._parse_pdos()
            pdo = next((p for p in self._rpdos if p.enabled and p.cob_id == can_id), None)
            if pdo is None:
                return
            self.counters["rpdo"] += 1
            writes = []
            offset = 0
            for index, sub, bits in pdo.mapping:
                n = bits // 8
                chunk = bytes(data[offset : offset + n])
                offset += n
                if len(chunk) == n:
                    writes.append((index, sub, chunk))
            if pdo.trans_type <= 240:
                self._sync_buffer.extend(writes)
            else:
                self._apply(writes)

    def _apply(self, writes: list[tuple[int, int, bytes]]) -> None:
        assert self.node is not None
        for index, sub, chunk in writes:
            try:
                self.node.set_data(index, sub, chunk, check_writable=True)
            except SdoAbortedError:
                continue
            if index == od402.TARGET_VELOCITY:
                self.received_targets.append(struct.unpack("<i", chunk)[0])

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or not self._operational():
            return
        with self._lock:
            self._parse_pdos()
            self.counters["sync"] += 1
            self._sync_count += 1
            buffered, self._sync_buffer = self._sync_buffer, []
            self._apply(buffered)
            for pdo in self._tpdos:
                if pdo.enabled and pdo.trans_type <= 240:
                    if pdo.trans_type == 0 or self._sync_count % pdo.trans_type == 0:
                        self._transmit(pdo)

    def _transmit(self, pdo: _Pdo) -> None:
        assert self.node is not None and self.network is not None
        payload = b"".join(self.node.get_data(i, s)[: b // 8] for i, s, b in pdo.mapping)
        self.network.send_message(pdo.cob_id, payload)
        self.counters["tpdo"] += 1

    def _step(self, dt: float, now: float) -> None:
        """Advance the motor by ``dt`` [s] and send due TPDOs (lock held)."""
        self._watch_host(now)
        moving = (
            self._state == State.OPERATION_ENABLED
            and self.value(od402.MODES_OF_OPERATION) == od402.PROFILE_VELOCITY_MODE
        )
        vmax = float(self.value(od402.MAX_PROFILE_VELOCITY))
        target = float(self.value(od402.TARGET_VELOCITY)) if moving else 0.0
        target = max(-vmax, min(vmax, target))
        v0 = self._velocity
        self._velocity = target + (v0 - target) * math.exp(-dt / self.tau)
        self._position += 0.5 * (v0 + self._velocity) / self.vupc * dt
        self._store(od402.VELOCITY_ACTUAL, round(self._velocity))
        self._store(od402.POSITION_ACTUAL, _wrap32(self._position))
        if self._silent or not self._operational():
            self._state_changed = False
            return
        self._parse_pdos()
        changed, self._state_changed = self._state_changed, False
        for pdo in self._tpdos:
            if not pdo.enabled or pdo.trans_type < 254:
                continue
            on_change = changed and any(i == od402.STATUSWORD for i, _, _ in pdo.mapping)
            due = pdo.event_timer > 0 and now >= pdo.next_due
            if on_change or due:
                self._transmit(pdo)
                if pdo.event_timer > 0:
                    pdo.next_due = max(pdo.next_due + pdo.event_timer / 1000.0, now)

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.dt):
            now = time.monotonic()
            try:
                with self._lock:
                    self._step(now - last, now)
            except Exception:  # the bus went away while stopping
                if self._stop.is_set():
                    break
                raise
            last = now
