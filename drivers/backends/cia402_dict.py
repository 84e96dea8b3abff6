"""What one CiA 402 drive has, and SDO access to it whose every error says what and where.

:class:`SdoPort` wraps canopen's SDO client of one drive: a refused or unanswered transfer is an
:class:`SdoError` naming the drive, the object and sub-index, what the object is and the abort
text, e.g. ``CAN node 1 (left): 0x1800:05 (TPDO1 event timer): sub-index does not exist (SDO
write of 10 refused)``.

:class:`DriveDictionary` answers "does this drive have 0x1800:05?" from the drive's EDS / DCF
(``can.eds``, ``can.eds_left`` / ``can.eds_right``) or, without one, by asking the drive: the
sub-index 0 of a record first (the highest sub-index of a PDO communication record, the number
of consumer heartbeat entries), then the object itself by an SDO read (an abort 0x06020000 /
0x06090011 means it is absent), before anything is written to it. With an EDS it also knows each
object's data type, access and ``LowLimit`` / ``HighLimit``; without one the data type is the
standard's (CiA 301 / 402) or the size the drive answered with.
"""

from __future__ import annotations

import struct
from typing import Any

import canopen
from canopen import objectdictionary as cod
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from drivers.devices import cia402_od as od402
from fleetd.errors import DriverError

_FORMATS = {
    cod.BOOLEAN: "<?",
    cod.INTEGER8: "<b",
    cod.INTEGER16: "<h",
    cod.INTEGER32: "<i",
    cod.UNSIGNED8: "<B",
    cod.UNSIGNED16: "<H",
    cod.UNSIGNED32: "<I",
}
"""struct format of each CANopen integer type (little-endian)."""
_UNSIGNED_OF_SIZE = {1: "<B", 2: "<H", 4: "<I"}

_STANDARD_FORMATS: dict[int, str] = {
    0x1000: "<I",
    od402.ERROR_REGISTER: "<B",
    od402.SYNC_COB_ID: "<I",
    od402.GUARD_TIME: "<H",
    od402.LIFE_TIME_FACTOR: "<B",
    od402.HEARTBEAT_TIME: "<H",
    od402.ERROR_CODE: "<H",
    od402.CONTROLWORD: "<H",
    od402.STATUSWORD: "<H",
    od402.ABORT_CONNECTION: "<h",
    od402.QUICK_STOP_OPTION: "<h",
    od402.MODES_OF_OPERATION: "<b",
    od402.MODES_DISPLAY: "<b",
    od402.POSITION_ACTUAL: "<i",
    od402.VELOCITY_ACTUAL: "<i",
    od402.MAX_PROFILE_VELOCITY: "<I",
    od402.TARGET_VELOCITY: "<i",
    od402.SUPPORTED_DRIVE_MODES: "<I",
}
"""Data types of the objects the backend touches, as CiA 301 / 402 define them (sub-index 0)."""
_PDO_COM_FORMATS = {0: "<B", 1: "<I", 2: "<B", 3: "<H", 5: "<H", 6: "<B"}


def standard_format(index: int, subindex: int) -> str | None:
    """The standard's struct format of an object the backend touches, or None."""
    if index == od402.CONSUMER_HEARTBEAT:
        return "<B" if subindex == 0 else "<I"
    if is_pdo_com(index):
        return _PDO_COM_FORMATS.get(subindex)
    if is_pdo_map(index):
        return "<B" if subindex == 0 else "<I"
    return _STANDARD_FORMATS.get(index) if subindex == 0 else None


def is_pdo_com(index: int) -> bool:
    """0x1400-0x15FF (RPDO) or 0x1800-0x19FF (TPDO) communication parameter."""
    return od402.RPDO_COM <= index < od402.RPDO_MAP or od402.TPDO_COM <= index < od402.TPDO_MAP


def is_pdo_map(index: int) -> bool:
    """0x1600-0x17FF (RPDO) or 0x1A00-0x1BFF (TPDO) mapping parameter."""
    return od402.RPDO_MAP <= index < 0x1800 or od402.TPDO_MAP <= index < 0x1C00


class SdoError(DriverError):
    """An SDO transfer with a drive failed.

    Examples: the drive aborted the transfer (0x06090011 "sub-index does not exist", 0x06090031
    "value too high", 0x06010002 "attempt to write a read-only object"), or it did not answer.

    Attributes:
        abort_code: the drive's SDO abort code, None when it did not answer.
    """

    def __init__(self, message: str, abort_code: int | None = None) -> None:
        super().__init__(message)
        self.abort_code = abort_code

    @property
    def absent(self) -> bool:
        """The drive says the object or sub-index does not exist."""
        return self.abort_code in od402.ABSENT_CODES

    @property
    def out_of_range(self) -> bool:
        """The drive refused the value written (invalid, too high, too low)."""
        return self.abort_code in od402.RANGE_CODES


class SdoPort:
    """SDO transfers with one drive; every error names the drive, the object and why.

    Args:
        node: the drive's canopen node (its SDO client is used, not its dictionary).
        owner: how errors name the drive (``CAN node 1 (left)``).
        names: the drive's EDS for the names of objects the standard table lacks (or None).
    """

    def __init__(
        self, node: canopen.RemoteNode, owner: str, names: cod.ObjectDictionary | None = None
    ) -> None:
        self.node = node
        self.owner = owner
        self._names = names
        self.answered = False
        """The drive answered a transfer (with data or an abort) since this port was made."""

    def describe(self, index: int, subindex: int) -> str:
        """``0x1800:05 (TPDO1 event timer)``: the object, and what it is when known."""
        name = od402.object_name(index, subindex)
        if not name and self._names is not None:
            var = eds_variable(self._names, index, subindex)
            name = var.name if var is not None else ""
        where = f"0x{index:04X}:{subindex:02X}"
        return f"{where} ({name})" if name else where

    def _error(self, index: int, subindex: int, what: str, exc: Exception) -> SdoError:
        if isinstance(exc, SdoAbortedError):
            self.answered = True
            code: int | None = int(exc.code)
            why = od402.abort_text(int(exc.code))
        else:  # SdoCommunicationError (no answer), CanError, ...
            code = None
            why = f"no answer ({exc})"
        return SdoError(f"{self.owner}: {self.describe(index, subindex)}: {why} ({what})", code)

    def upload(self, index: int, subindex: int) -> bytes:
        """Read an object's raw bytes.

        Raises:
            SdoError: refused (with the abort code) or not answered.
        """
        try:
            data = bytes(self.node.sdo.upload(index, subindex))
        except Exception as exc:  # SdoAbortedError, SdoCommunicationError, CanError
            raise self._error(index, subindex, "SDO read", exc) from None
        self.answered = True
        return data

    def download(self, index: int, subindex: int, fmt: str, value: int) -> None:
        """Write ``value`` packed as ``fmt``.

        Raises:
            SdoError: refused (with the abort code) or not answered.
        """
        try:
            data = struct.pack(fmt, value)
        except struct.error as exc:
            raise SdoError(
                f"{self.owner}: {self.describe(index, subindex)}: {value} does not fit its "
                f"data type ({exc})"
            ) from None
        try:
            self.node.sdo.download(index, subindex, data)
        except Exception as exc:
            raise self._error(index, subindex, f"SDO write of {value} refused", exc) from None
        self.answered = True


def eds_variable(obj: cod.ObjectDictionary, index: int, subindex: int) -> ODVariable | None:
    """The variable ``index:subindex`` of an EDS, or None when the EDS does not define it."""
    if index not in obj:
        return None
    entry = obj[index]
    if isinstance(entry, ODVariable):
        return entry if subindex == 0 else None
    if subindex not in entry.subindices:
        return None
    var = entry.subindices[subindex]
    return var if isinstance(var, ODVariable) else None


class DriveDictionary:
    """What one drive has: from its EDS, or by asking it (see the module docstring).

    Args:
        port: SDO access to the drive.
        eds: the drive's dictionary from its EDS / DCF, or None to probe the drive.
        source: where the answers come from, for messages (the EDS path, or ``probed``).
    """

    def __init__(
        self, port: SdoPort, eds: cod.ObjectDictionary | None, source: str = "probed"
    ) -> None:
        self.port = port
        self.eds = eds
        self.source = source
        self._probed: dict[tuple[int, int], bytes | None] = {}

    # --- presence -----------------------------------------------------------------------
    def has(self, index: int, subindex: int = 0) -> bool:
        """True when the drive has ``index:subindex``.

        Raises:
            SdoError: (probing) the drive does not answer, or refuses the read for another
                reason than the object's absence.
        """
        if self.eds is not None:
            return eds_variable(self.eds, index, subindex) is not None
        return self._probe(index, subindex) is not None

    def _probe(self, index: int, subindex: int) -> bytes | None:
        key = (index, subindex)
        if key in self._probed:
            return self._probed[key]
        if subindex > 0 and (is_pdo_com(index) or index == od402.CONSUMER_HEARTBEAT):
            head = self._probe(index, 0)  # read sub-index 0 first
            if head is None or subindex > head[0]:
                self._probed[key] = None
                return None
        try:
            data: bytes | None = self.port.upload(index, subindex)
        except SdoError as exc:
            if exc.absent:
                data = None
            elif exc.abort_code == 0x06010001:  # write-only: it exists
                data = b""
            else:
                raise
        self._probed[key] = data
        return data

    def pdo_records(self, com_base: int) -> list[int]:
        """The communication records of the drive's PDOs from ``com_base`` (0x1400 / 0x1800).

        In order. With an EDS: every one it defines (up to 512); probing: from the first on,
        until one is absent.
        """
        if self.eds is not None:
            return [i for i in range(com_base, com_base + 0x200) if i in self.eds]
        out = []
        for index in range(com_base, com_base + 0x200):
            if not self.has(index, 1):
                break
            out.append(index)
        return out

    # --- what each object is --------------------------------------------------------------
    def format(self, index: int, subindex: int) -> str:
        """The struct format of ``index:subindex`` (EDS type, the standard's, or its size)."""
        if self.eds is not None:
            var = eds_variable(self.eds, index, subindex)
            if var is not None and var.data_type in _FORMATS:
                return _FORMATS[var.data_type]
        fmt = standard_format(index, subindex)
        if fmt is not None:
            return fmt
        data = self._probed.get((index, subindex))
        return _UNSIGNED_OF_SIZE.get(len(data) if data else 4, "<I")

    def limits(self, index: int, subindex: int) -> tuple[int | None, int | None]:
        """``(LowLimit, HighLimit)`` of the EDS (None where it gives none, or without an EDS)."""
        if self.eds is None:
            return None, None
        var = eds_variable(self.eds, index, subindex)
        if var is None:
            return None, None
        lo = int(var.min) if var.min is not None else None
        hi = int(var.max) if var.max is not None else None
        return lo, hi

    def allows(self, index: int, subindex: int, value: int) -> bool:
        """``value`` is within the EDS's limits of ``index:subindex`` (True without limits)."""
        lo, hi = self.limits(index, subindex)
        return (lo is None or value >= lo) and (hi is None or value <= hi)

    def writable(self, index: int, subindex: int) -> bool:
        """The EDS's access type allows writes (True without an EDS: the drive will say)."""
        if self.eds is None:
            return True
        var = eds_variable(self.eds, index, subindex)
        return var is not None and "w" in var.access_type

    def describe(self, index: int, subindex: int) -> str:
        """``0x1800:05 (TPDO1 event timer)``."""
        return self.port.describe(index, subindex)

    # --- transfers ------------------------------------------------------------------------
    def read(self, index: int, subindex: int = 0) -> int:
        """Read an integer object from the drive (a short answer is zero-extended).

        Raises:
            SdoError: refused or not answered.
        """
        fmt = self.format(index, subindex)
        data = self.port.upload(index, subindex)
        size = struct.calcsize(fmt)
        if len(data) < size:
            data = data + bytes(size - len(data))
        return int(struct.unpack_from(fmt, data)[0])

    def write(self, index: int, subindex: int, value: int) -> None:
        """Write an integer object in its data type.

        Raises:
            SdoError: refused or not answered.
        """
        self.port.download(index, subindex, self.format(index, subindex), value)

    def write_checked(self, index: int, subindex: int, value: int) -> None:
        """Write an object and read it back.

        Raises:
            SdoError: refused or not answered.
            DriverError: it reads back another value (naming it and both values).
        """
        self.write(index, subindex, value)
        back = self.read(index, subindex)
        if back != value:
            raise DriverError(
                f"{self.port.owner}: {self.describe(index, subindex)} reads back {back} "
                f"(0x{back & 0xFFFFFFFF:X}) after writing {value} (0x{value & 0xFFFFFFFF:X})"
            )


def load_eds(path: str, node_id: int) -> cod.ObjectDictionary:
    """Read an EDS / DCF for node ``node_id`` (``$NODEID`` resolved).

    Raises:
        OSError, ValueError, KeyError: the file is missing or not a readable EDS.
    """
    obj: Any = cod.import_od(path, node_id)
    return obj
