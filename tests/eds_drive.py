"""Drive emulators whose object dictionaries are real vendor EDS files (issue 25).

Each :class:`RealDrive` is one of the dictionaries fleetd was tried against
(``tests/data/eds/``, see its README for where each comes from and its licence): an
emulated drive is the project's simulated drive (:class:`drivers.devices.cia402_sim.Cia402Drive`:
canopen's ``LocalNode``, heartbeat and node-guarding consumers, the CiA 402 state machine,
TPDOs that honour the event timer and the inhibit time) serving that dictionary only, so an
object or sub-index the drive lacks is aborted as its firmware would.

The maxon EPOS2's EDS may not be shipped: its facts are a table (``maxon_epos2.csv``) from which
:func:`table_dictionary` builds the dictionary, and :meth:`RealDrive.eds_path` writes it as an
EDS for ``can.eds``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen import objectdictionary as cod
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

from drivers.devices.cia402_sim import Cia402Drive

DATA = Path(__file__).resolve().parent / "data" / "eds"
_TYPES = {
    "u8": cod.UNSIGNED8,
    "u16": cod.UNSIGNED16,
    "u32": cod.UNSIGNED32,
    "i8": cod.INTEGER8,
    "i16": cod.INTEGER16,
    "i32": cod.INTEGER32,
}


def _number(text: str, node_id: int) -> int | None:
    text = text.strip()
    if not text:
        return None
    if text.startswith("$NODEID"):
        return node_id + int(text.removeprefix("$NODEID").lstrip("+") or "0", 0)
    return int(text, 0)


def table_dictionary(path: Path, node_id: int) -> cod.ObjectDictionary:
    """The object dictionary of a facts table (``index,sub,type,access,default,low,high,pdo,name``).

    An index with one row of sub-index 0 is a variable; one with more rows a record (0x1016: an
    array, as CiA 301 has it).
    """
    rows: dict[int, list[dict[str, str]]] = {}
    with path.open(encoding="utf-8") as f:
        lines = [line for line in f if not line.startswith("#")]
    for row in csv.DictReader(lines):
        rows.setdefault(int(row["index"], 0), []).append(row)
    obj = cod.ObjectDictionary()
    obj.node_id = node_id
    for index, members in sorted(rows.items()):
        variables = []
        for row in members:
            var = ODVariable(row["name"], index, int(row["sub"]))
            var.data_type = _TYPES[row["type"]]
            var.access_type = row["access"]
            var.default = _number(row["default"], node_id)
            var.min = _number(row["low"], node_id)
            var.max = _number(row["high"], node_id)
            var.pdo_mappable = row["pdo"] == "1"
            variables.append(var)
        if len(variables) == 1 and variables[0].subindex == 0:
            obj.add_object(variables[0])
            continue
        group: ODRecord | ODArray = (
            ODArray(members[0]["name"], index) if index == 0x1016 else ODRecord("", index)
        )
        group.name = f"0x{index:04X}"
        for var in variables:
            group.add_member(var)
        obj.add_object(group)
    return obj


@dataclass(frozen=True)
class RealDrive:
    """One vendor dictionary tried (``tests/data/eds/``).

    Attributes:
        key: short name (test ids).
        title: the drive and where its dictionary comes from.
        file: the EDS, or the facts table (``.csv``), under ``tests/data/eds/``.
        watchdog: the watchdog fleetd arms on it with ``can.watchdog: auto``.
        feedback: how its TPDOs keep the rate (``event timer`` / ``sync``).
    """

    key: str
    title: str
    file: str
    watchdog: str
    feedback: str

    @property
    def path(self) -> Path:
        """The file under ``tests/data/eds/``."""
        return DATA / self.file

    def dictionary(self, node_id: int) -> cod.ObjectDictionary:
        """The drive's dictionary for ``node_id``."""
        if self.path.suffix == ".csv":
            return table_dictionary(self.path, node_id)
        return canopen.import_od(str(self.path), node_id)

    def eds_path(self, folder: Path) -> str:
        """An EDS of this drive for ``can.eds`` (the facts table written out as one)."""
        if self.path.suffix != ".csv":
            return str(self.path)
        out = folder / f"{self.key}.eds"
        canopen.export_od(self.dictionary(1), str(out), "eds")
        return str(out)

    def start(self, channel: str, node_id: int, tau: float = 0.01) -> Cia402Drive:
        """An emulated drive on ``channel`` (started)."""
        return Cia402Drive(channel, node_id, tau=tau, dictionary=self.dictionary(node_id)).start()


DRIVES = (
    RealDrive(
        "technosoft_ipos",
        "Technosoft iPOS (ros2_canopen technosoft.eds)",
        "technosoft_ipos.eds",
        "guarding",
        "event timer",
    ),
    RealDrive(
        "maxon_epos2",
        "maxon EPOS2 70/10 (facts of maxon's EDS)",
        "maxon_epos2.csv",
        "heartbeat",
        "sync",
    ),
    RealDrive(
        "nanotec_cl3",
        "Nanotec CL3 (CL3.eds of skpang/PiCAN2_CANopen_test)",
        "nanotec_cl3.eds",
        "guarding",
        "event timer",
    ),
    RealDrive(
        "canopen_e35",
        "canopen's e35.eds servo example",
        "canopen_e35.eds",
        "guarding",
        "event timer",
    ),
)
"""The four dictionaries of issue 25."""
BY_KEY = {d.key: d for d in DRIVES}
