"""A simulated CiA 402 motor drive: a :class:`canopen.LocalNode` on a python-can bus.

One :class:`Cia402Drive` is one wheel's drive. Its object dictionary is the project's
(:func:`.cia402_od.make_od`, the default) or any drive's EDS / DCF (``dictionary=``): its SDO
server answers from that dictionary only, so an object or sub-index the drive lacks is aborted
(0x06020000 / 0x06090011) as its firmware would, a value outside the EDS's ``LowLimit`` /
``HighLimit`` is refused (0x06090032 / 0x06090031), a read-only object is refused (0x06010002).
It runs in the calling process (python-can's ``virtual`` interface connects buses of one
process by channel name), on its own :class:`canopen.Network`, and implements:

- **NMT**: boot-up message, PRE-OPERATIONAL, start / stop / reset commands; heartbeat producer
  at the period of 0x1017 [ms] (written by SDO); PDOs only in OPERATIONAL.
- **SDO server** (canopen's) for every object of the dictionary.
- **PDOs** from the communication and mapping parameters in its dictionary (0x1400-0x1BFF,
  predefined COB-IDs ``0x200/0x300/0x400/0x500 + id`` for RPDOs), with the CiA 301 rules for
  changing them: a COB-ID or inhibit time only while the PDO is not valid (COB-ID bit 31), a
  mapping only while the PDO is not valid and its sub-index 0 is 0, only mappable objects within
  64 bits. RPDOs of transmission type 254/255 apply at once, synchronous ones at the next SYNC;
  TPDOs of type 1-240 go out every n-th SYNC, asynchronous ones (254/255) on their event timer
  (sub-index 5, where the dictionary has one) and when a mapped statusword changes, never
  sooner than their inhibit time (sub-index 3, [100 us]) after the previous one.
- **The 402 state machine** on controlword writes (SDO or RPDO): SWITCH ON DISABLED -> 0x06 ->
  READY TO SWITCH ON -> 0x07 -> SWITCHED ON -> 0x0F -> OPERATION ENABLED, 0x02 quick stop, 0x00
  disable voltage, a rising edge of bit 7 resets a fault.
- **Host watchdog**, both CiA 301 kinds. Consumer heartbeat: once an entry of 0x1016 is
  ``(node << 16) | ms`` and a first heartbeat of that node has arrived, a gap longer than ``ms``
  is a heartbeat event. Node guarding (only while 0x1017 = 0, as CiA 301 has it): every remote
  frame on ``0x700 + id`` is answered with the NMT state and a toggle bit (0 first after a boot,
  then alternating); once 0x100C guard time [ms] x 0x100D life time factor is non-zero and a
  first remote frame has arrived, a gap longer than that life time is a life guarding event.
  Either event sends EMCY 0x8130 and applies 0x6007 (0 none, 1 FAULT, 2 disable voltage, 3 quick
  stop); a dictionary without 0x6007 reacts with ``no_abort_option`` (default 1, FAULT: what the
  firmware of such a drive does is its own). Monitoring starts again with the next frame.
  ``watchdog_trips`` counts, :attr:`Cia402Drive.trips` has the times.
- **Motion**: only in OPERATION ENABLED with 0x6060 = 3 (profile velocity) does the velocity
  actual (0x606C) follow the target velocity (0x60FF, bounded by 0x607F where the dictionary
  has it), with first-order dynamics (``tau`` [s]); otherwise it decays to 0. Position actual
  (0x6064) [counts] integrates ``velocity / velocity_units_per_count``.

Faults to inject: :meth:`Cia402Drive.inject_fault` (statusword fault bit, EMCY, error code; a
``persistent`` fault survives a fault reset until :meth:`clear_fault_condition`),
:meth:`set_heartbeat` (heartbeat and guarding replies lost), :meth:`set_silent` (the drive sends
nothing: no heartbeat, no SDO answers, no guarding replies, no PDOs, no EMCY),
:meth:`mute_tpdos` (its TPDOs stop, the rest goes on), :meth:`repeat_guard_toggle` (a guarding
reply with the toggle bit unchanged), :meth:`delay_sdo` (its next SDO answers come late).
:attr:`sdo_aborts` records every transfer it refused.

Everything is time-stamped on the drive's ``time.monotonic()``: :attr:`history` (402 states),
:attr:`host_signal_t` (the host's last heartbeat or guarding frame), :attr:`trips`,
:attr:`stopped_t`, :attr:`tpdo_times` (each TPDO's transmissions).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
from canopen import objectdictionary as cod
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State

NOTIFIER_CYCLE_S = 0.05
"""Wake-up period of the receive thread, which bounds how long ``stop()`` takes [s]."""
_NMT_CODES = {"INITIALISING": 0, "STOPPED": 4, "OPERATIONAL": 5, "PRE-OPERATIONAL": 127}


def _wrap32(counts: float) -> int:
    """Round to an int32 as a drive's position register does, wrapping around."""
    return (round(counts) + (1 << 31)) % (1 << 32) - (1 << 31)


@dataclass
class _Pdo:
    """A parsed PDO: COB-ID, transmission type, inhibit [s], event timer [ms], mapping."""

    cob_id: int
    enabled: bool
    trans_type: int
    event_timer: int
    inhibit_s: float = 0.0
    mapping: list[tuple[int, int, int]] = field(default_factory=list)
    next_due: float = 0.0
    last_tx: float = -math.inf
    pending: bool = False


class _RemoteFrames(can.Listener):
    """Hands the remote frames that canopen's listener drops to the drive (node guarding)."""

    def __init__(self, on_remote: Any) -> None:
        self._on_remote = on_remote

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_remote_frame:
            self._on_remote(msg.arbitration_id)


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
        dictionary: the drive's object dictionary, or the path of its EDS / DCF; None = the
            project's (:func:`.cia402_od.make_od`).
        no_abort_option: the reaction to a watchdog event of a dictionary without 0x6007 (the
            0x6007 values: 1 fault, 2 disable voltage, 3 quick stop, 0 none).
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
        dictionary: cod.ObjectDictionary | str | None = None,
        no_abort_option: int = 1,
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
        if dictionary is None:
            dictionary = od402.make_od(node_id)
        elif isinstance(dictionary, str):
            dictionary = cod.import_od(dictionary, node_id)
        self.dictionary: cod.ObjectDictionary = dictionary
        self.no_abort_option = no_abort_option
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
            "guard_replies": 0,
        }
        self.history: list[tuple[float, State]] = []
        """(time [s], 402 state entered), on the drive's clock."""
        self.trips: list[float] = []
        """Times of the watchdog events (heartbeat or life guarding) [s]."""
        self.host_signal_t: float | None = None
        """When the host's last heartbeat or guarding frame arrived [s]."""
        self.stopped_t: float | None = None
        """When the velocity actual last reached 0 after a trip [s]."""
        self.tpdo_times: dict[int, deque[float]] = {}
        """Transmission times of each TPDO (by COB-ID) [s]."""
        self.sdo_aborts: list[tuple[str, int, int, int]] = []
        """SDO transfers the drive aborted: ``("read" | "write", index, sub-index, code)``."""
        self._sdo_request: tuple[str, int, int] = ("read", 0, 0)
        self._tpdos_muted = False
        self._sdo_delays: deque[float] = deque()  # the next requests' answer delays [s]
        self._watch: tuple[dict[int, float], float] | None = None  # consumers, life time
        self._hb_seen: dict[int, float] = {}  # watched node -> its last heartbeat [s]
        self._rtr_t: float | None = None  # the last guarding RTR, None = not guarding [s]
        self._toggle = 0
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
        node = canopen.LocalNode(self.node_id, self.dictionary)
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
        assert net.notifier is not None
        net.notifier.add_listener(_RemoteFrames(self._on_remote))
        node.add_write_callback(self._on_write)
        send_abort = node.sdo.abort

        def abort(abort_code: int = 0x08000000) -> None:
            self.sdo_aborts.append((*self._sdo_request, abort_code))
            send_abort(abort_code)

        node.sdo.abort = abort  # type: ignore[method-assign]  # record what firmware refuses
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

    def has(self, index: int, subindex: int = 0) -> bool:
        """The drive's dictionary has ``index:subindex``."""
        if index not in self.dictionary:
            return False
        obj = self.dictionary[index]
        if isinstance(obj, ODVariable):
            return subindex == 0
        return subindex in obj.subindices

    def value(self, index: int, subindex: int = 0) -> int:
        """Return an object's current value from the drive's dictionary."""
        assert self.node is not None
        obj = self.dictionary.get_variable(index, subindex)
        assert obj is not None, f"0x{index:04X}:{subindex:02X} is not in the dictionary"
        return int(obj.decode_raw(self.node.get_data(index, subindex)))

    def states(self) -> list[State]:
        """The 402 states entered, in order."""
        with self._lock:
            return [s for _, s in self.history]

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
        """Stop (False) or restart (True) the heartbeat producer and the guarding replies."""
        with self._lock:
            self._heartbeat = enabled
            self._apply_heartbeat()

    def set_silent(self, silent: bool) -> None:
        """Silence the drive entirely (True) or bring it back (False)."""
        with self._lock:
            self._silent = silent
            self._apply_heartbeat()

    def mute_tpdos(self, muted: bool) -> None:
        """Stop (True) or resume (False) every TPDO; heartbeat, SDO and guarding go on."""
        with self._lock:
            self._tpdos_muted = muted

    def repeat_guard_toggle(self) -> None:
        """The next guarding reply repeats the last one's toggle bit (as if the host lost one)."""
        with self._lock:
            self._toggle ^= 1

    # --- internals ----------------------------------------------------------------------------
    def _store(self, index: int, value: int, subindex: int = 0) -> None:
        """Set an object the drive itself updates (absent from its dictionary: nothing)."""
        assert self.node is not None
        if not self.has(index, subindex):
            return
        obj = self.dictionary.get_variable(index, subindex)
        assert obj is not None
        self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    def _value_or(self, index: int, default: int, subindex: int = 0) -> int:
        return self.value(index, subindex) if self.has(index, subindex) else default

    def _prefill(self) -> None:
        """Give each integer object without a default 0 (or its LowLimit), as firmware has one."""
        assert self.node is not None
        for index in self.dictionary:
            obj = self.dictionary[index]
            members = [obj] if isinstance(obj, ODVariable) else list(obj.subindices.values())
            for var in members:
                if var.default is None and var.value is None and var.data_type in cod.INTEGER_TYPES:
                    value = max(0, int(var.min)) if var.min is not None else 0
                    self.node.data_store.setdefault(index, {}).setdefault(
                        var.subindex, var.encode_raw(value)
                    )

    def _boot(self) -> None:
        assert self.node is not None and self.network is not None
        with self._lock:
            self._prefill()
            self._watch = None
            self._set_state(State.SWITCH_ON_DISABLED)
            self._hb_seen.clear()
            self._rtr_t = None
            self._toggle = 0
            self._store(od402.POSITION_ACTUAL, _wrap32(self._position))
            self.node.nmt.stop_heartbeat()
            self.node.nmt.state = "RESET"  # INITIALISING: sends the boot-up message
            self.node.nmt.state = "PRE-OPERATIONAL"  # starts the heartbeat (0x1017)
            self._apply_heartbeat()
            self._pdo_dirty = True

    def _apply_heartbeat(self) -> None:
        assert self.node is not None
        if self._silent or not self._heartbeat or not self.has(od402.HEARTBEAT_TIME):
            self.node.nmt.stop_heartbeat()
        else:
            self.node.nmt.start_heartbeat(self.value(od402.HEARTBEAT_TIME))

    def _set_state(self, state: State) -> None:
        if state != self._state or not self.history:
            self._state_changed = True
            self.history.append((time.monotonic(), state))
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

    def delay_sdo(self, seconds: float, count: int = 1) -> None:
        """Answer the next ``count`` SDO requests ``seconds`` late (a slow gateway, a busy CPU)."""
        with self._lock:
            self._sdo_delays.extend([float(seconds)] * count)

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or self.node is None:
            return
        with self._lock:
            delay = self._sdo_delays.popleft() if self._sdo_delays else 0.0
        if delay > 0.0:
            late = threading.Timer(delay, self._answer_sdo, (can_id, bytearray(data), timestamp))
            late.daemon = True
            late.start()
            return
        self._answer_sdo(can_id, data, timestamp)

    def _answer_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or self.node is None:
            return
        if len(data) >= 4 and data[0] & 0xE0 in (0x20, 0x40):  # initiate download / upload
            index, sub = struct.unpack_from("<HB", data, 1)
            self._sdo_request = ("write" if data[0] & 0xE0 == 0x20 else "read", index, sub)
        self.node.sdo.on_request(can_id, data, timestamp)
        if self._sdo_request[0] == "write":  # stored now: what the steps cache is read again
            with self._lock:
                self._watch = None
                if 0x1400 <= self._sdo_request[1] < 0x1C00:
                    self._pdo_dirty = True

    # --- the watchdog of the host ---------------------------------------------------------------
    def _watch_params(self) -> tuple[dict[int, float], float]:
        """``(_consumers(), _life_time())``, cached until the next SDO write or boot."""
        if self._watch is None:
            self._watch = (self._consumers(), self._life_time())
        return self._watch

    def _consumers(self) -> dict[int, float]:
        """The watched node ids and their heartbeat timeouts [s] (0x1016's non-zero entries)."""
        out: dict[int, float] = {}
        if not self.has(od402.CONSUMER_HEARTBEAT, 0):
            return out
        count = self.value(od402.CONSUMER_HEARTBEAT, 0)
        for sub in range(1, count + 1):
            if self.has(od402.CONSUMER_HEARTBEAT, sub):
                entry = self.value(od402.CONSUMER_HEARTBEAT, sub)
                node, ms = (entry >> 16) & 0x7F, entry & 0xFFFF
                if node and ms:
                    out[node] = ms / 1000.0
        return out

    def _life_time(self) -> float:
        """Node guarding's life time, 0x100C x 0x100D [s] (0 = off)."""
        guard = self._value_or(od402.GUARD_TIME, 0)
        factor = self._value_or(od402.LIFE_TIME_FACTOR, 0)
        return guard * factor / 1000.0

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self.node is None:
                return
            node = can_id - 0x700
            if node in self._watch_params()[0]:
                now = time.monotonic()
                self._hb_seen[node] = now
                self.host_signal_t = now

    def _on_remote(self, can_id: int) -> None:
        """A guarding remote frame: the reply (state + toggle), and life guarding's clock."""
        if can_id != 0x700 + self.node_id:
            return
        with self._lock:
            if self.node is None or self.network is None or self._silent or not self._heartbeat:
                return
            if self._value_or(od402.HEARTBEAT_TIME, 0) != 0:
                return  # CiA 301: a heartbeat producer does not guard
            now = time.monotonic()
            self._rtr_t = now
            self.host_signal_t = now
            state = _NMT_CODES.get(self.node.nmt.state, 127)
            reply = bytes([(self._toggle << 7) | state])
            self._toggle ^= 1
            self.counters["guard_replies"] += 1
            try:
                self.network.send_message(0x700 + self.node_id, reply)
            except can.CanError:
                pass

    def _watch_host(self, now: float) -> None:
        """A watchdog event when a watched heartbeat or the guarding is overdue (lock held)."""
        consumers, life = self._watch_params()
        event = False
        for node, seen in list(self._hb_seen.items()):
            timeout = consumers.get(node)
            if timeout is not None and now - seen > timeout:
                del self._hb_seen[node]  # monitoring restarts with the next heartbeat
                event = True
        if life > 0 and self._rtr_t is not None and now - self._rtr_t > life:
            self._rtr_t = None  # life guarding restarts with the next remote frame
            event = True
        if event:
            self._watchdog_event(now)

    def _watchdog_event(self, now: float) -> None:
        self.counters["watchdog_trips"] += 1
        self.trips.append(now)
        self.stopped_t = None
        action = self._value_or(od402.ABORT_CONNECTION, self.no_abort_option)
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

    # --- NMT, SDO writes ------------------------------------------------------------------------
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
        """Called by the SDO server (and RPDOs) before a value is stored; may refuse it."""
        with self._lock:
            value = od.decode_raw(data) if od.data_type in cod.INTEGER_TYPES else None
            if value is not None:
                if od.min is not None and value < od.min:
                    raise SdoAbortedError(0x06090032)
                if od.max is not None and value > od.max:
                    raise SdoAbortedError(0x06090031)
            if 0x1400 <= index < 0x1C00:
                self._check_pdo_write(index, subindex, value)
                self._pdo_dirty = True
            elif index == od402.CONTROLWORD:
                self._controlword_written(struct.unpack("<H", data)[0])
            elif index == od402.MODES_OF_OPERATION:
                self._store(od402.MODES_DISPLAY, struct.unpack("<b", data)[0])
            elif index == od402.HEARTBEAT_TIME and (self._silent or not self._heartbeat):
                assert self.node is not None
                self.node.nmt.stop_heartbeat()  # canopen restarted it; the loss is injected

    def _check_pdo_write(self, index: int, subindex: int, value: int | None) -> None:
        """The CiA 301 rules for changing a PDO (raises the abort the firmware would send)."""
        mapping = index >= 0x1600 and not 0x1800 <= index < 0x1A00
        com = index - 0x200 if mapping else index
        valid = self.has(com, 1) and not self.value(com, 1) & od402.PDO_DISABLED
        if not mapping:
            if subindex == 1 and value is not None and valid and not value & od402.PDO_DISABLED:
                if value & 0x7FF != self.value(com, 1) & 0x7FF:
                    raise SdoAbortedError(0x06090030)  # a new COB-ID while valid
            if subindex == 3 and valid:
                raise SdoAbortedError(0x06090030)  # the inhibit time while valid
            return
        if valid:
            raise SdoAbortedError(0x08000022)  # the mapping of a valid PDO
        if subindex > 0 and self.value(index, 0) != 0:
            raise SdoAbortedError(0x08000022)  # an entry while sub-index 0 is not 0
        if subindex == 0 and value:
            bits = 0
            for k in range(1, value + 1):
                if not self.has(index, k):
                    raise SdoAbortedError(0x06040042)
                entry = self.value(index, k)
                obj, sub = entry >> 16, (entry >> 8) & 0xFF
                var = self.dictionary.get_variable(obj, sub) if self.has(obj, sub) else None
                if var is None or not var.pdo_mappable or entry & 0xFF != len(var):
                    raise SdoAbortedError(0x06040041)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(0x06040042)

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

    # --- PDOs -----------------------------------------------------------------------------------
    def _parse_pdos(self) -> None:
        """Re-read the PDO parameters from the dictionary (lock held)."""
        assert self.node is not None
        if not self._pdo_dirty:
            return
        self._pdo_dirty = False
        old = {p.cob_id: p for p in self._tpdos}
        for base, out in ((od402.RPDO_COM, self._rpdos), (od402.TPDO_COM, self._tpdos)):
            out.clear()
            for com in range(base, base + 0x200):
                if not self.has(com, 1) or not self.has(com + 0x200, 0):
                    if com > base + 3:
                        break
                    continue
                cob = self.value(com, 1)
                mapping = []
                for k in range(1, self.value(com + 0x200, 0) + 1):
                    entry = self._value_or(com + 0x200, 0, k)
                    mapping.append((entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF))
                pdo = _Pdo(
                    cob & 0x7FF,
                    not cob & od402.PDO_DISABLED,
                    self._value_or(com, 255, 2),
                    self._value_or(com, 0, 5),
                    self._value_or(com, 0, 3) / 10000.0,
                    mapping,
                )
                prev = old.get(pdo.cob_id)
                if prev is not None:
                    pdo.next_due, pdo.last_tx = prev.next_due, prev.last_tx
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
                        self._transmit(pdo, time.monotonic())

    def _transmit(self, pdo: _Pdo, now: float) -> None:
        assert self.node is not None and self.network is not None
        if self._tpdos_muted:
            return
        payload = b"".join(self.node.get_data(i, s)[: b // 8] for i, s, b in pdo.mapping)
        self.network.send_message(pdo.cob_id, payload)
        self.counters["tpdo"] += 1
        pdo.last_tx, pdo.pending = now, False
        self.tpdo_times.setdefault(pdo.cob_id, deque(maxlen=2000)).append(now)

    def _step(self, dt: float, now: float) -> None:
        """Advance the motor by ``dt`` [s] and send due TPDOs (lock held)."""
        self._watch_host(now)
        moving = (
            self._state == State.OPERATION_ENABLED
            and self.value(od402.MODES_OF_OPERATION) == od402.PROFILE_VELOCITY_MODE
        )
        vmax = float(self._value_or(od402.MAX_PROFILE_VELOCITY, 0x7FFFFFFF))
        target = float(self.value(od402.TARGET_VELOCITY)) if moving else 0.0
        target = max(-vmax, min(vmax, target))
        v0 = self._velocity
        self._velocity = target + (v0 - target) * math.exp(-dt / self.tau)
        self._position += 0.5 * (v0 + self._velocity) / self.vupc * dt
        self._store(od402.VELOCITY_ACTUAL, round(self._velocity))
        self._store(od402.POSITION_ACTUAL, _wrap32(self._position))
        if round(self._velocity) == 0 and self.trips and self.stopped_t is None:
            self.stopped_t = now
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
            if due:
                period = pdo.event_timer / 1000.0
                pdo.next_due = max(pdo.next_due + period, now)
            if on_change or due or pdo.pending:
                if now - pdo.last_tx < pdo.inhibit_s:
                    pdo.pending = True  # sent once the inhibit time has passed
                else:
                    self._transmit(pdo, now)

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
