"""The CiA 402 object dictionary (built in code) and the drive state machine's words.

:func:`make_od` builds the dictionary that the simulated drive (:mod:`.cia402_sim`) serves and
that the ``can`` backend uses for its :class:`canopen.RemoteNode` when ``can.eds`` is not set:

====== ==== ============================== ===== ==================================
index  sub  name                           type  notes
====== ==== ============================== ===== ==================================
0x1000 0    Device type                    u32   0x00020192 (CiA 402, servo drive)
0x1001 0    Error register                 u8
0x100C 0    Guard time                     u16   [ms]; node guarding (0 = off)
0x100D 0    Life time factor               u8    life time = guard time x factor
0x1016 0    Consumer heartbeat time: count u8    1
0x1016 1    Consumer heartbeat time 1      u32   (node id << 16) | time [ms]; 0 = off
0x1017 0    Producer heartbeat time        u16   [ms]
0x1400+ 1-5 RPDO1-4 communication          rec   COB-ID, transmission type, ...
0x1600+ 0-8 RPDO1-4 mapping                rec
0x1800+ 1-6 TPDO1-4 communication          rec   COB-ID, type, inhibit, event timer
0x1A00+ 0-8 TPDO1-4 mapping                rec
0x603F 0    Error code                     u16
0x6040 0    Controlword                    u16
0x6041 0    Statusword                     u16
0x6007 0    Abort connection option code   i16   reaction to a host heartbeat loss:
                                                 0 none, 1 fault, 2 disable voltage,
                                                 3 quick stop
0x6060 0    Modes of operation             i8    3 = profile velocity
0x6061 0    Modes of operation display     i8
0x6064 0    Position actual value          i32   [counts]
0x606C 0    Velocity actual value          i32   [drive velocity units]
0x607F 0    Max profile velocity           u32   [drive velocity units]; bounds 0x60FF
0x60FF 0    Target velocity                i32   [drive velocity units]
0x6502 0    Supported drive modes          u32
====== ==== ============================== ===== ==================================

Default PDOs (the backend rewrites them at start-up anyway): RPDO1 = target velocity on
``0x200 + id``; TPDO1 = statusword + velocity actual on ``0x180 + id``; TPDO2 = position actual
on ``0x280 + id``; asynchronous (type 255) with a 10 ms event timer. The others are disabled.
"""

from __future__ import annotations

from enum import Enum

from canopen import objectdictionary as od
from canopen.objectdictionary import ODRecord, ODVariable

CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_VELOCITY = 0x60FF
ERROR_CODE = 0x603F
ERROR_REGISTER = 0x1001
SYNC_COB_ID = 0x1005
GUARD_TIME = 0x100C
LIFE_TIME_FACTOR = 0x100D
HEARTBEAT_TIME = 0x1017
CONSUMER_HEARTBEAT = 0x1016
ABORT_CONNECTION = 0x6007
QUICK_STOP_OPTION = 0x605A
MAX_PROFILE_VELOCITY = 0x607F
SUPPORTED_DRIVE_MODES = 0x6502
RPDO_COM, RPDO_MAP, TPDO_COM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
"""First communication / mapping parameter index of the RPDOs and TPDOs (CiA 301)."""
ABORT_QUICK_STOP = 3
"""0x6007 value: quick stop on a connection (heartbeat) loss."""
ABORT_REACTIONS = {1: "fault", 2: "disable voltage", 3: "quick stop"}
"""0x6007 values that stop the motor, and what each does (CiA 402); 0 is "no action"."""
EMCY_HEARTBEAT = 0x8130
"""EMCY code of a life guard / heartbeat consumer timeout (CiA 301)."""
PROFILE_VELOCITY_MODE = 3

CW_SHUTDOWN = 0x06
"""Controlword: -> READY TO SWITCH ON."""
CW_SWITCH_ON = 0x07
"""Controlword: -> SWITCHED ON (from OPERATION ENABLED: disable operation)."""
CW_ENABLE_OPERATION = 0x0F
"""Controlword: -> OPERATION ENABLED."""
CW_DISABLE_VOLTAGE = 0x00
"""Controlword: -> SWITCH ON DISABLED."""
CW_QUICK_STOP = 0x02
"""Controlword: -> QUICK STOP ACTIVE (from OPERATION ENABLED)."""
CW_FAULT_RESET = 0x80
"""Controlword bit 7; its rising edge resets a fault (-> SWITCH ON DISABLED)."""

SW_FAULT = 0x0008
"""Statusword bit 3."""

PDO_DISABLED = 0x80000000
"""COB-ID bit 31: the PDO is not valid."""
PDO_NO_RTR = 0x40000000
"""COB-ID bit 30: no RTR allowed on this PDO (kept as the drive has it)."""
DEVICE_TYPE_402 = 0x00020192


class State(Enum):
    """The CiA 402 power state machine, with the statusword pattern (mask, value) of each."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)


STATUSWORD_OF = {
    State.NOT_READY_TO_SWITCH_ON: 0x0200,
    State.SWITCH_ON_DISABLED: 0x0250,
    State.READY_TO_SWITCH_ON: 0x0231,
    State.SWITCHED_ON: 0x0233,
    State.OPERATION_ENABLED: 0x0237,
    State.QUICK_STOP_ACTIVE: 0x0217,
    State.FAULT_REACTION_ACTIVE: 0x021F,
    State.FAULT: 0x0218,
}
"""Statusword a drive reports in each state (bit 9 "remote" set, bit 4 "voltage enabled")."""


def decode_state(statusword: int) -> State | None:
    """Return the state a statusword reports, or None for a pattern outside the standard."""
    for state in State:
        mask, value = state.value
        if statusword & mask == value:
            return state
    return None


def _var(
    name: str,
    index: int,
    subindex: int,
    data_type: int,
    access: str = "rw",
    default: int | None = 0,
    mappable: bool = False,
) -> ODVariable:
    v = ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    v.pdo_mappable = mappable
    return v


def _pdo_records(
    obj: od.ObjectDictionary,
    com_base: int,
    map_base: int,
    kind: str,
    defaults: dict[int, tuple[int, list[tuple[int, int, int]]]],
) -> None:
    """Add 4 PDO communication and mapping records.

    ``defaults[n] = (cob_id, [(index, sub, bits)])`` for the enabled ones.
    """
    for n in range(4):
        cob, mapping = defaults.get(n, (PDO_DISABLED | (0x180 + 0x100 * n), []))
        com = ODRecord(f"{kind}PDO{n + 1} communication parameter", com_base + n)
        com.add_member(
            _var(
                "Highest sub-index supported",
                com_base + n,
                0,
                od.UNSIGNED8,
                "const",
                6 if kind == "T" else 5,
            )
        )
        com.add_member(_var("COB-ID", com_base + n, 1, od.UNSIGNED32, "rw", cob))
        com.add_member(_var("Transmission type", com_base + n, 2, od.UNSIGNED8, "rw", 255))
        com.add_member(_var("Inhibit time", com_base + n, 3, od.UNSIGNED16, "rw", 0))
        com.add_member(
            _var("Event timer", com_base + n, 5, od.UNSIGNED16, "rw", 10 if kind == "T" else 0)
        )
        if kind == "T":
            com.add_member(_var("SYNC start value", com_base + n, 6, od.UNSIGNED8, "rw", 0))
        obj.add_object(com)
        mp = ODRecord(f"{kind}PDO{n + 1} mapping parameter", map_base + n)
        mp.add_member(
            _var("Number of mapped objects", map_base + n, 0, od.UNSIGNED8, "rw", len(mapping))
        )
        for k in range(8):
            entry = 0
            if k < len(mapping):
                idx, sub, bits = mapping[k]
                entry = (idx << 16) | (sub << 8) | bits
            mp.add_member(
                _var(f"Mapping entry {k + 1}", map_base + n, k + 1, od.UNSIGNED32, "rw", entry)
            )
        obj.add_object(mp)


def make_od(node_id: int) -> od.ObjectDictionary:
    """Build the CiA 402 object dictionary of drive ``node_id`` (COB-IDs relative to it)."""
    obj = od.ObjectDictionary()
    obj.node_id = node_id
    obj.add_object(_var("Device type", 0x1000, 0, od.UNSIGNED32, "ro", DEVICE_TYPE_402))
    obj.add_object(_var("Error register", ERROR_REGISTER, 0, od.UNSIGNED8, "ro", 0, True))
    obj.add_object(_var("Guard time", GUARD_TIME, 0, od.UNSIGNED16, "rw", 0))
    obj.add_object(_var("Life time factor", LIFE_TIME_FACTOR, 0, od.UNSIGNED8, "rw", 0))
    obj.add_object(_var("Producer heartbeat time", HEARTBEAT_TIME, 0, od.UNSIGNED16, "rw", 100))
    consumer = ODRecord("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    consumer.add_member(
        _var("Highest sub-index supported", CONSUMER_HEARTBEAT, 0, od.UNSIGNED8, "const", 1)
    )
    consumer.add_member(
        _var("Consumer heartbeat time 1", CONSUMER_HEARTBEAT, 1, od.UNSIGNED32, "rw", 0)
    )
    obj.add_object(consumer)
    _pdo_records(obj, 0x1400, 0x1600, "R", {0: (0x200 + node_id, [(TARGET_VELOCITY, 0, 32)])})
    _pdo_records(
        obj,
        0x1800,
        0x1A00,
        "T",
        {
            0: (0x180 + node_id, [(STATUSWORD, 0, 16), (VELOCITY_ACTUAL, 0, 32)]),
            1: (0x280 + node_id, [(POSITION_ACTUAL, 0, 32)]),
        },
    )
    obj.add_object(_var("Error code", ERROR_CODE, 0, od.UNSIGNED16, "ro", 0, True))
    obj.add_object(_var("Controlword", CONTROLWORD, 0, od.UNSIGNED16, "rw", 0, True))
    obj.add_object(
        _var(
            "Statusword",
            STATUSWORD,
            0,
            od.UNSIGNED16,
            "ro",
            STATUSWORD_OF[State.SWITCH_ON_DISABLED],
            True,
        )
    )
    obj.add_object(_var("Abort connection option code", ABORT_CONNECTION, 0, od.INTEGER16, "rw", 1))
    obj.add_object(_var("Modes of operation", MODES_OF_OPERATION, 0, od.INTEGER8, "rw", 0, True))
    obj.add_object(_var("Modes of operation display", MODES_DISPLAY, 0, od.INTEGER8, "ro", 0, True))
    obj.add_object(_var("Position actual value", POSITION_ACTUAL, 0, od.INTEGER32, "ro", 0, True))
    obj.add_object(_var("Velocity actual value", VELOCITY_ACTUAL, 0, od.INTEGER32, "ro", 0, True))
    obj.add_object(
        _var("Max profile velocity", MAX_PROFILE_VELOCITY, 0, od.UNSIGNED32, "rw", 0x7FFFFFFF)
    )
    obj.add_object(_var("Target velocity", TARGET_VELOCITY, 0, od.INTEGER32, "rw", 0, True))
    obj.add_object(
        _var(
            "Supported drive modes",
            0x6502,
            0,
            od.UNSIGNED32,
            "ro",
            1 << (PROFILE_VELOCITY_MODE - 1),
        )
    )
    return obj


_NAMES = {
    0x1000: "device type",
    0x1001: "error register",
    SYNC_COB_ID: "COB-ID SYNC",
    GUARD_TIME: "guard time",
    LIFE_TIME_FACTOR: "life time factor",
    HEARTBEAT_TIME: "producer heartbeat time",
    ERROR_CODE: "error code",
    CONTROLWORD: "controlword",
    STATUSWORD: "statusword",
    ABORT_CONNECTION: "abort connection option code",
    QUICK_STOP_OPTION: "quick stop option code",
    MODES_OF_OPERATION: "modes of operation",
    MODES_DISPLAY: "modes of operation display",
    POSITION_ACTUAL: "position actual value",
    VELOCITY_ACTUAL: "velocity actual value",
    MAX_PROFILE_VELOCITY: "max profile velocity",
    TARGET_VELOCITY: "target velocity",
    SUPPORTED_DRIVE_MODES: "supported drive modes",
}
_PDO_COM_SUBS = {
    0: "highest sub-index",
    1: "COB-ID",
    2: "transmission type",
    3: "inhibit time",
    5: "event timer",
    6: "SYNC start value",
}


def pdo_name(com_index: int) -> str:
    """``RPDO1`` for 0x1400 / 0x1600, ``TPDO2`` for 0x1801 / 0x1A01, ..."""
    if RPDO_MAP <= com_index < RPDO_MAP + 0x200 or TPDO_MAP <= com_index < TPDO_MAP + 0x200:
        com_index -= 0x200  # a mapping record: its communication record's number
    kind = "R" if com_index < TPDO_COM else "T"
    return f"{kind}PDO{com_index - (RPDO_COM if kind == 'R' else TPDO_COM) + 1}"


def object_name(index: int, subindex: int = 0) -> str:
    """What an object is, in words (``TPDO1 event timer``); "" for one this module does not know."""
    if index in _NAMES and subindex == 0:
        return _NAMES[index]
    if index == CONSUMER_HEARTBEAT:
        return (
            "consumer heartbeat entries" if subindex == 0 else f"consumer heartbeat time {subindex}"
        )
    if RPDO_COM <= index < RPDO_COM + 0x200 or TPDO_COM <= index < TPDO_COM + 0x200:
        return f"{pdo_name(index)} {_PDO_COM_SUBS.get(subindex, f'sub-index {subindex}')}"
    if RPDO_MAP <= index < RPDO_MAP + 0x200 or TPDO_MAP <= index < TPDO_MAP + 0x200:
        what = "number of mapped objects" if subindex == 0 else f"mapping entry {subindex}"
        return f"{pdo_name(index)} {what}"
    return ""


ABORT_TEXTS = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "command specifier not valid or unknown",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the mapped objects would exceed the PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility in the device",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match (length of the value)",
    0x06070012: "data type does not match (value too long)",
    0x06070013: "data type does not match (value too short)",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value",
    0x06090031: "value too high",
    0x06090032: "value too low",
    0x06090036: "maximum value is less than minimum value",
    0x060A0023: "resource not available",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored",
    0x08000021: "data cannot be transferred or stored (local control)",
    0x08000022: "data cannot be transferred or stored in the present device state",
    0x08000023: "no object dictionary",
    0x08000024: "no data available",
}
"""SDO abort codes (CiA 301) and what each says."""
ABSENT_CODES = (0x06020000, 0x06090011)
"""Abort codes that say the object (or sub-index) does not exist."""
RANGE_CODES = (0x06090030, 0x06090031, 0x06090032)
"""Abort codes that refuse the value written."""


def abort_text(code: int) -> str:
    """The words of an SDO abort code (``sub-index does not exist``), with the code if unknown."""
    return ABORT_TEXTS.get(code, f"abort code 0x{code:08X}")
