"""Tests of the simulated devices (drivers/devices/): the Husky MCU on a pty, the CiA 402 drive."""

from __future__ import annotations

import itertools
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import can.interfaces.virtual
import canopen
import pytest
import serial
from canopen.sdo import SdoAbortedError

from drivers.backends import horizon as hz
from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State, decode_state
from drivers.devices.cia402_sim import Cia402Drive
from drivers.devices.husky_mcu import HuskyMcu

BIN = Path(sys.executable).parent
SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"


def wait_until(pred: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.005)
    return pred()


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Every test shuts its virtual CAN buses and device threads down."""
    before = set(threading.enumerate())
    yield
    assert wait_until(lambda: not can.interfaces.virtual.channels, 2.0), (
        f"leaked virtual channels: {list(can.interfaces.virtual.channels)}"
    )
    assert wait_until(lambda: set(threading.enumerate()) <= before, 3.0), (
        f"leaked threads: {set(threading.enumerate()) - before}"
    )


# --- Husky MCU --------------------------------------------------------------------------------


class Host:
    """The host side of the pty: raw pyserial plus the project's frame parser."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=0)
        self.parser = hz.FrameParser()
        self.frames: list[hz.Frame] = []

    def send(self, raw: bytes) -> None:
        self.ser.write(raw)

    def pump(self) -> list[hz.Frame]:
        data = self.ser.read(4096)
        new = self.parser.feed(data) if data else []
        self.frames += new
        return new

    def wait_frame(self, pred: Callable[[hz.Frame], bool], timeout: float = 3.0) -> hz.Frame:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump()
            for f in self.frames:
                if pred(f):
                    self.frames.remove(f)
                    return f
            time.sleep(0.002)
        pytest.fail("no matching frame from the MCU")

    def close(self) -> None:
        self.ser.close()


@pytest.fixture
def mcu() -> Iterator[tuple[HuskyMcu, Host]]:
    with HuskyMcu(tau=0.05) as m:
        host = Host(m.port)
        try:
            yield m, host
        finally:
            host.close()


def test_mcu_acks_a_speed_command_with_the_same_type_and_timestamp(
    mcu: tuple[HuskyMcu, Host],
) -> None:
    """SET_DIFF_WHEEL_SPEEDS is acknowledged: same type, same timestamp, result 0."""
    m, host = mcu
    cmd = hz.encode_frame(0x0200, struct.pack("<hhhh", 50, -25, 200, 200), timestamp=4321)
    host.send(cmd)
    ack = host.wait_frame(lambda f: f.type == 0x0200)
    assert ack.timestamp == 4321 and ack.payload == b"\x00\x00"
    assert ack.encode() == hz.encode_frame(0x0200, b"\x00\x00", timestamp=4321)
    assert wait_until(lambda: m.targets() == (0.5, -0.25))
    assert m.received_raw[-1] == cmd


def test_mcu_wheels_follow_with_first_order_dynamics(mcu: tuple[HuskyMcu, Host]) -> None:
    """Wheel speeds approach the target without overshoot and travels integrate them."""
    m, host = mcu
    host.send(hz.encode_frame(0x0200, struct.pack("<hhhh", 40, -40, 0, 0)))
    samples = []
    deadline = time.monotonic() + 0.6
    while time.monotonic() < deadline:
        samples.append(m.wheel_speeds())
        time.sleep(0.01)
    lefts = [s[0] for s in samples]
    assert lefts[-1] == pytest.approx(0.4, abs=0.01)
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(lefts))
    assert max(lefts) <= 0.4 + 1e-9
    tl, tr = m.travels()
    assert tl > 0.1 and tr == pytest.approx(-tl)


def test_mcu_acceleration_limits_the_rate_of_change(mcu: tuple[HuskyMcu, Host]) -> None:
    """A commanded acceleration of 0.5 m/s^2 makes 0 -> 1 m/s take about 2 s."""
    m, host = mcu
    host.send(hz.encode_frame(0x0200, struct.pack("<hhhh", 100, 100, 50, 50)))
    time.sleep(0.4)
    left, _ = m.wheel_speeds()
    assert 0.05 < left < 0.35  # ~0.2 m/s after 0.4 s, far from the 1 m/s target


def test_mcu_streams_subscribed_data(mcu: tuple[HuskyMcu, Host]) -> None:
    """Requests 0x4200/0x4800 at 50 Hz are acked, then 0x8200/0x8800 arrive at about 50 Hz."""
    m, host = mcu
    host.send(hz.encode_frame(0x0200, struct.pack("<hhhh", 30, 60, 0, 0)))
    for req in (hz.REQUEST_DIFF_WHEEL_SPEEDS, hz.REQUEST_ENCODER):
        host.send(hz.encode_frame(req, hz.request_payload(50), timestamp=req))
        ack = host.wait_frame(lambda f, req=req: f.type == req)
        assert ack.timestamp == req and hz.parse_ack(ack.payload) == 0
    time.sleep(1.0)
    host.pump()
    speeds = [f for f in host.frames if f.type == hz.DATA_DIFF_WHEEL_SPEEDS]
    encs = [f for f in host.frames if f.type == hz.DATA_ENCODER]
    assert 25 <= len(speeds) <= 75 and 25 <= len(encs) <= 75
    last = hz.parse_diff_speeds(speeds[-1].payload)
    assert (last.left, last.right) == pytest.approx((0.3, 0.6), abs=0.011)
    enc = hz.parse_encoders(encs[-1].payload)
    assert len(enc.travels) == 2 and enc.speeds == pytest.approx((0.3, 0.6), abs=0.002)
    assert enc.travels[1] > enc.travels[0] > 0
    assert m.subscriptions() == {0x8200: pytest.approx(50.0), 0x8800: pytest.approx(50.0)}
    host.send(hz.encode_frame(hz.REQUEST_ENCODER, hz.request_payload(hz.UNSUBSCRIBE)))
    assert wait_until(lambda: 0x8800 not in m.subscriptions())


def test_mcu_refuses_unknown_types_bad_payloads_and_high_rates(
    mcu: tuple[HuskyMcu, Host],
) -> None:
    """Result codes: 0x02 unknown type, 0x04 bad payload length, 0x20 frequency too high."""
    _, host = mcu
    for msg_type, payload, code in (
        (0x0123, b"", hz.ACK_BAD_TYPE),
        (0x0200, b"\x00\x00", hz.ACK_BAD_FORMAT),
        (0x4800, hz.request_payload(5000), hz.ACK_OVER_FREQ),
    ):
        host.send(hz.encode_frame(msg_type, payload))
        ack = host.wait_frame(lambda f, t=msg_type: f.type == t)
        assert hz.parse_ack(ack.payload) == code


def test_mcu_fault_injection_crc_truncation_garbage_silence(mcu: tuple[HuskyMcu, Host]) -> None:
    """Injected CRC errors, truncations and garbage reach the host; silence stops all output."""
    m, host = mcu

    def handled(n: int) -> bool:
        return wait_until(lambda: len(m.received) == n)

    m.corrupt_crc(1)
    host.send(hz.encode_frame(0x0200, bytes(8), timestamp=1))
    assert handled(1)
    m.send_garbage(b"\x11\x22\x33")
    host.send(hz.encode_frame(0x0200, bytes(8), timestamp=2))
    assert handled(2)
    m.truncate_next(1)
    host.send(hz.encode_frame(0x0200, bytes(8), timestamp=3))
    assert handled(3)
    host.send(hz.encode_frame(0x0200, bytes(8), timestamp=4))
    host.wait_frame(lambda f: f.timestamp == 4)
    assert [f.timestamp for f in host.frames] == [2]
    assert host.parser.counters["crc_errors"] == 1
    assert host.parser.counters["truncated"] == 1
    assert host.parser.counters["garbage_bytes"] >= 3
    m.set_silent(True)
    host.send(hz.encode_frame(0x0200, bytes(8), timestamp=5))
    host.send(hz.encode_frame(hz.REQUEST_ENCODER, hz.request_payload(100), timestamp=6))
    time.sleep(0.3)
    assert host.pump() == []
    assert m.received[-1].timestamp == 6  # still listening
    m.set_silent(False)
    host.wait_frame(lambda f: f.type == hz.DATA_ENCODER)


def test_mcu_drop_acks(mcu: tuple[HuskyMcu, Host]) -> None:
    """drop_acks(n) leaves the next n commands unacknowledged but applied."""
    m, host = mcu
    m.drop_acks(1)
    host.send(hz.encode_frame(0x0200, struct.pack("<hhhh", 10, 10, 0, 0), timestamp=1))
    host.send(hz.encode_frame(0x0200, struct.pack("<hhhh", 20, 20, 0, 0), timestamp=2))
    ack = host.wait_frame(lambda f: f.type == 0x0200)
    assert ack.timestamp == 2
    assert m.targets() == (0.2, 0.2)


# --- CiA 402 drive ----------------------------------------------------------------------------


class Master:
    """A bare canopen master on the drive's virtual channel, recording what the drive sends."""

    def __init__(self, channel: str, node_id: int) -> None:
        self.net = canopen.Network()
        self.net.NOTIFIER_CYCLE = 0.05
        self.net.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = canopen.RemoteNode(node_id, od402.make_od(node_id))
        self.net.add_node(self.node)
        self.id = node_id
        self.log: list[tuple[int, bytes, float]] = []
        self._lock = threading.Lock()
        for cob in (0x180, 0x280, 0x700, 0x080):
            self.net.subscribe(cob + node_id, self._record)

    def _record(self, can_id: int, data: bytearray, ts: float) -> None:
        with self._lock:
            self.log.append((can_id, bytes(data), time.monotonic()))

    def messages(self, cob: int) -> list[bytes]:
        with self._lock:
            return [d for c, d, _ in self.log if c == cob + self.id]

    def state(self) -> State | None:
        return decode_state(int(self.node.sdo[od402.STATUSWORD].raw))

    def close(self) -> None:
        self.net.disconnect()


@pytest.fixture
def drive(request: pytest.FixtureRequest) -> Iterator[tuple[Cia402Drive, Master]]:
    channel = f"test-devices-{request.node.name}"
    master = Master(channel, 5)  # listening before the drive boots: it sees the boot-up
    d = Cia402Drive(channel, 5, tau=0.05).start()
    try:
        yield d, master
    finally:
        d.stop()
        master.close()


def enable(master: Master) -> None:
    master.node.sdo[od402.MODES_OF_OPERATION].raw = 3
    master.node.nmt.state = "OPERATIONAL"
    for cw in (od402.CW_SHUTDOWN, od402.CW_SWITCH_ON, od402.CW_ENABLE_OPERATION):
        master.node.sdo[od402.CONTROLWORD].raw = cw


def test_drive_boots_and_produces_heartbeats(drive: tuple[Cia402Drive, Master]) -> None:
    """Boot-up message (0x00), then PRE-OPERATIONAL heartbeats (0x7F) at 0x1017 = 100 ms."""
    d, m = drive
    assert wait_until(lambda: len(m.messages(0x700)) >= 4, 2.0)
    hb = m.messages(0x700)
    assert hb[0] == b"\x00" and set(hb[1:]) == {b"\x7f"}
    m.node.sdo[od402.HEARTBEAT_TIME].raw = 20
    n0 = len(m.messages(0x700))
    time.sleep(0.5)
    assert 15 <= len(m.messages(0x700)) - n0 <= 35  # ~25 at 20 ms
    assert d.nmt_state == "PRE-OPERATIONAL"


def test_drive_state_machine_via_controlword(drive: tuple[Cia402Drive, Master]) -> None:
    """0x06 / 0x07 / 0x0F walk SWITCH ON DISABLED -> ... -> OPERATION ENABLED; 0x00 disables."""
    d, m = drive
    assert m.state() == State.SWITCH_ON_DISABLED
    m.node.sdo[od402.CONTROLWORD].raw = od402.CW_SWITCH_ON  # not allowed from here
    assert m.state() == State.SWITCH_ON_DISABLED
    for cw, want in (
        (od402.CW_SHUTDOWN, State.READY_TO_SWITCH_ON),
        (od402.CW_SWITCH_ON, State.SWITCHED_ON),
        (od402.CW_ENABLE_OPERATION, State.OPERATION_ENABLED),
        (od402.CW_SWITCH_ON, State.SWITCHED_ON),
        (od402.CW_ENABLE_OPERATION, State.OPERATION_ENABLED),
        (od402.CW_QUICK_STOP, State.QUICK_STOP_ACTIVE),
        (od402.CW_DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED),
    ):
        m.node.sdo[od402.CONTROLWORD].raw = cw
        assert m.state() == want and d.state == want


def test_drive_moves_only_when_enabled_in_velocity_mode(drive: tuple[Cia402Drive, Master]) -> None:
    """An RPDO target velocity moves the motor only in OPERATION ENABLED with 0x6060 = 3."""
    d, m = drive
    m.node.nmt.state = "OPERATIONAL"
    assert wait_until(lambda: d.nmt_state == "OPERATIONAL")
    m.net.send_message(0x205, struct.pack("<i", 1000))
    assert wait_until(lambda: d.target_velocity == 1000)
    time.sleep(0.2)
    assert d.velocity_actual == 0  # not enabled
    enable(m)
    assert wait_until(lambda: abs(d.velocity_actual - 1000) <= 2, 2.0)
    assert d.received_targets[-1] == 1000
    p0 = d.position_actual
    time.sleep(0.5)
    assert d.position_actual - p0 == pytest.approx(500, rel=0.15)  # 1000 counts/s
    m.node.sdo[od402.MODES_OF_OPERATION].raw = 1
    assert wait_until(lambda: abs(d.velocity_actual) <= 2, 2.0)


def test_drive_tpdos_carry_statusword_velocity_position(drive: tuple[Cia402Drive, Master]) -> None:
    """TPDO1 = statusword + velocity actual, TPDO2 = position, every 10 ms when OPERATIONAL."""
    _, m = drive
    time.sleep(0.1)
    assert m.messages(0x180) == []  # no PDOs in PRE-OPERATIONAL
    enable(m)
    m.net.send_message(0x205, struct.pack("<i", -300))
    time.sleep(0.6)
    t1, t2 = m.messages(0x180), m.messages(0x280)
    assert 30 <= len(t1) <= 90 and 30 <= len(t2) <= 90
    sw, vel = struct.unpack("<Hi", t1[-1])
    assert decode_state(sw) == State.OPERATION_ENABLED and vel == pytest.approx(-300, abs=3)
    (pos,) = struct.unpack("<i", t2[-1])
    assert pos < -100


def test_drive_sync_mode(drive: tuple[Cia402Drive, Master]) -> None:
    """With transmission type 1 the TPDO goes out once per SYNC and an RPDO applies at SYNC."""
    d, m = drive
    for n in (0x1800, 0x1801, 0x1400):
        m.node.sdo[n][2].raw = 1
    m.node.sdo[0x1800][5].raw = 0
    m.node.sdo[0x1801][5].raw = 0
    enable(m)
    time.sleep(0.1)
    n0 = len(m.messages(0x180))
    m.net.send_message(0x205, struct.pack("<i", 777))
    time.sleep(0.1)
    assert d.target_velocity == 0  # waits for the SYNC
    assert len(m.messages(0x180)) == n0
    for _ in range(5):
        m.net.send_message(0x80, b"")
        time.sleep(0.02)
    assert d.target_velocity == 777
    assert len(m.messages(0x180)) - n0 == 5


def test_drive_fault_sends_emcy_and_needs_a_reset(drive: tuple[Cia402Drive, Master]) -> None:
    """inject_fault: FAULT, statusword bit 3, EMCY with the code; a rising bit 7 clears it."""
    d, m = drive
    emcys: list[tuple[int, int]] = []
    m.node.emcy.add_callback(lambda e: emcys.append((e.code, e.register)))
    enable(m)
    m.net.send_message(0x205, struct.pack("<i", 2000))
    assert wait_until(lambda: d.velocity_actual > 1000)
    d.inject_fault(0x2310)
    assert wait_until(lambda: emcys)
    assert emcys[0] == (0x2310, 0x01)
    assert m.state() == State.FAULT
    assert int(m.node.sdo[od402.STATUSWORD].raw) & od402.SW_FAULT
    assert int(m.node.sdo[od402.ERROR_CODE].raw) == 0x2310
    assert wait_until(lambda: abs(d.velocity_actual) <= 2, 2.0)  # the motor stops
    m.node.sdo[od402.CONTROLWORD].raw = od402.CW_ENABLE_OPERATION
    assert m.state() == State.FAULT  # cannot be enabled out of FAULT
    m.node.sdo[od402.CONTROLWORD].raw = od402.CW_FAULT_RESET
    assert m.state() == State.SWITCH_ON_DISABLED
    assert wait_until(lambda: (0x0000, 0x00) in emcys)  # error reset EMCY


def test_drive_persistent_fault_survives_resets(drive: tuple[Cia402Drive, Master]) -> None:
    """A persistent fault stays through fault resets until its condition is cleared."""
    d, m = drive
    d.inject_fault(0x4310, persistent=True)
    for _ in range(2):
        m.node.sdo[od402.CONTROLWORD].raw = 0
        m.node.sdo[od402.CONTROLWORD].raw = od402.CW_FAULT_RESET
        assert m.state() == State.FAULT
    d.clear_fault_condition()
    m.node.sdo[od402.CONTROLWORD].raw = 0
    m.node.sdo[od402.CONTROLWORD].raw = od402.CW_FAULT_RESET
    assert m.state() == State.SWITCH_ON_DISABLED


def test_drive_heartbeat_loss_and_silence(drive: tuple[Cia402Drive, Master]) -> None:
    """set_heartbeat(False) stops heartbeats only; set_silent(True) stops every answer."""
    d, m = drive
    enable(m)
    d.set_heartbeat(False)
    time.sleep(0.15)
    n0 = len(m.messages(0x700))
    time.sleep(0.3)
    assert len(m.messages(0x700)) == n0
    assert m.state() == State.OPERATION_ENABLED  # SDO still answers
    d.set_heartbeat(True)
    assert wait_until(lambda: len(m.messages(0x700)) > n0)
    d.set_silent(True)
    time.sleep(0.15)
    counts = (len(m.messages(0x700)), len(m.messages(0x180)))
    with pytest.raises(canopen.SdoCommunicationError):
        _ = m.node.sdo[od402.STATUSWORD].raw
    time.sleep(0.2)
    assert (len(m.messages(0x700)), len(m.messages(0x180))) == counts
    d.set_silent(False)
    assert m.state() == State.OPERATION_ENABLED


def test_drive_reset_node_reboots(drive: tuple[Cia402Drive, Master]) -> None:
    """NMT reset node: boot-up message again, PRE-OPERATIONAL, default PDO parameters."""
    d, m = drive
    m.node.sdo[0x1800][5].raw = 50
    enable(m)
    n0 = m.messages(0x700).count(b"\x00")
    m.node.nmt.state = "RESET"
    assert wait_until(lambda: m.messages(0x700).count(b"\x00") == n0 + 1)
    assert wait_until(lambda: d.nmt_state == "PRE-OPERATIONAL")
    assert int(m.node.sdo[0x1800][5].raw) == 10
    assert m.state() == State.SWITCH_ON_DISABLED


def test_object_dictionary_has_the_402_objects() -> None:
    """The built-in dictionary holds every object the backend and the drive use."""
    obj = od402.make_od(3)
    for index in (
        0x1000,
        0x1001,
        0x1017,
        0x603F,
        0x6040,
        0x6041,
        0x6060,
        0x6061,
        0x6064,
        0x606C,
        0x60FF,
        0x1400,
        0x1600,
        0x1800,
        0x1801,
        0x1A00,
        0x1A01,
    ):
        assert index in obj
    assert obj[0x1800][1].default == 0x183 and obj[0x1801][1].default == 0x283
    assert obj[0x1400][1].default == 0x203
    assert obj[0x1A00][1].default == (0x6041 << 16) | 16
    assert obj[0x1802][1].default & od402.PDO_DISABLED


def test_drive_answers_node_guarding_with_state_and_toggle_and_guards_its_life(
    drive: tuple[Cia402Drive, Master],
) -> None:
    """RTRs (0x1017 = 0) get state + alternating toggle; no RTR for the life time: a trip."""
    d, m = drive
    m.node.sdo[od402.HEARTBEAT_TIME].raw = 0
    time.sleep(0.15)
    n0 = len(m.messages(0x700))
    for _ in range(4):
        m.net.send_message(0x705, b"", remote=True)
        time.sleep(0.02)
    replies = m.messages(0x700)[n0:]
    assert replies == [b"\x7f", b"\xff", b"\x7f", b"\xff"]  # PRE-OPERATIONAL, toggle 0, 1, ...
    m.node.sdo[od402.GUARD_TIME].raw = 50
    m.node.sdo[od402.LIFE_TIME_FACTOR].raw = 3
    m.node.sdo[od402.ABORT_CONNECTION].raw = 1
    enable(m)
    deadline = time.monotonic() + 0.5
    while time.monotonic() < deadline:  # guarded every 50 ms: no trip
        m.net.send_message(0x705, b"", remote=True)
        time.sleep(0.05)
    assert d.trips == [] and d.state == State.OPERATION_ENABLED
    assert wait_until(lambda: d.trips, 2.0)
    assert d.host_signal_t is not None  # the last RTR, on the drive's clock
    assert 0.15 <= d.trips[0] - d.host_signal_t <= 0.15 + 0.25  # life time 150 ms (generous)
    assert d.state == State.FAULT and d.counters["watchdog_trips"] == 1


def test_drive_with_a_heartbeat_producer_does_not_answer_guarding(
    drive: tuple[Cia402Drive, Master],
) -> None:
    """CiA 301: with 0x1017 != 0 the drive produces heartbeats and ignores guarding RTRs."""
    d, m = drive
    time.sleep(0.05)
    for _ in range(3):
        m.net.send_message(0x705, b"", remote=True)
        time.sleep(0.02)
    assert d.counters["guard_replies"] == 0


def test_drive_tpdo_waits_for_its_inhibit_time(drive: tuple[Cia402Drive, Master]) -> None:
    """Event timer 10 ms, inhibit 30 ms (300 x 100 us): TPDO1 comes every ~30 ms, not 10."""
    d, m = drive
    m.node.sdo[0x1800][1].raw = 0x80000185
    m.node.sdo[0x1800][3].raw = 300
    m.node.sdo[0x1800][1].raw = 0x185
    enable(m)
    time.sleep(0.1)
    n0 = len(d.tpdo_times.get(0x185, ()))
    time.sleep(0.6)
    times = list(d.tpdo_times[0x185])[n0:]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert gaps and min(gaps) >= 0.030 - 1e-3
    assert 12 <= len(times) <= 21  # ~20 at 30 ms (loaded machine: fewer)


def test_drive_refuses_what_its_dictionary_lacks_or_forbids(request: pytest.FixtureRequest) -> None:
    """An EDS without 0x1800:05, with limits: aborts as firmware (absent, range, read-only).

    PDO changes follow CiA 301: a COB-ID, inhibit time or mapping only while not valid.
    """
    channel = f"test-devices-{request.node.name}"
    obj = od402.make_od(6)
    del obj[0x1800].subindices[5]
    obj[0x607F].min, obj[0x607F].max = 0, 25_000
    master = Master(channel, 6)
    with Cia402Drive(channel, 6, dictionary=obj) as d:
        sdo = master.node.sdo

        def abort(index: int, sub: int, value: int | None = None, fmt: str = "<I") -> int:
            with pytest.raises(SdoAbortedError) as err:
                if value is None:
                    sdo.upload(index, sub)
                else:
                    sdo.download(index, sub, struct.pack(fmt, value))
            return int(err.value.code)

        assert abort(0x1800, 5) == 0x06090011  # sub-index does not exist
        assert abort(0x2345, 0) == 0x06020000  # object does not exist
        assert abort(0x607F, 0, 25_001) == 0x06090031  # value too high
        sdo.download(0x607F, 0, struct.pack("<I", 25_000))
        assert abort(0x1000, 0, 1) == 0x06010002  # read-only
        assert abort(0x1800, 1, 0x187) == 0x06090030  # a new COB-ID while valid
        assert abort(0x1800, 3, 50, "<H") == 0x06090030  # the inhibit time while valid
        assert abort(0x1A00, 0, 0, "<B") == 0x08000022  # the mapping of a valid PDO
        sdo.download(0x1800, 1, struct.pack("<I", 0x80000186))  # not valid: allowed now
        assert abort(0x1A00, 1, 0x60410010) == 0x08000022  # an entry while the count is not 0
        sdo.download(0x1A00, 0, b"\x00")
        sdo.download(0x1A00, 1, struct.pack("<I", 0x607F0020))
        assert abort(0x1A00, 0, 1, "<B") == 0x06040041  # 0x607F is not mappable
        sdo.download(0x1A00, 1, struct.pack("<I", 0x60410010))
        sdo.download(0x1A00, 0, b"\x01")
        assert d.value(0x1A00, 0) == 1
        assert [a[:3] for a in d.sdo_aborts][:2] == [("read", 0x1800, 5), ("read", 0x2345, 0)]
    master.close()


@pytest.mark.parametrize(
    ("sw", "state"),
    [
        (0x0250, State.SWITCH_ON_DISABLED),
        (0x0231, State.READY_TO_SWITCH_ON),
        (0x0633, State.SWITCHED_ON),
        (0x1637, State.OPERATION_ENABLED),
        (0x0217, State.QUICK_STOP_ACTIVE),
        (0x021F, State.FAULT_REACTION_ACTIVE),
        (0x0238, State.FAULT),
        (0x0000, State.NOT_READY_TO_SWITCH_ON),
    ],
)
def test_decode_state_ignores_unrelated_bits(sw: int, state: State) -> None:
    """Statusword patterns decode by their CiA 402 masks, whatever the other bits say."""
    assert decode_state(sw) == state


# --- fleet-driver --zero as a real process, the device simulated inside it (issue 11, pt 5) -
def run_zero(*args: str) -> subprocess.CompletedProcess[str]:
    """``fleet-driver --config square4 --robot r1 ARGS --zero`` as a real process."""
    return subprocess.run(
        [str(BIN / "fleet-driver"), "--config", str(SQUARE4), "--robot", "r1", *args, "--zero"],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_zero_process_stops_the_simulated_can_drives() -> None:
    """--backend can --simulate --zero: both drives stopped and disabled, exit 0, one line."""
    proc = run_zero("--backend", "can", "--simulate")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fleet-driver: --zero: CAN node 1 (left): ")
    parts = lines[0].removeprefix("fleet-driver: --zero: ").split("; ")
    assert [p.split(":")[0] for p in parts] == ["CAN node 1 (left)", "CAN node 2 (right)"]
    assert all(p.endswith("-> SWITCH_ON_DISABLED") for p in parts), lines[0]


def test_zero_process_stops_the_simulated_husky() -> None:
    """--backend serial --simulate --zero: the zero speed acknowledged, exit 0."""
    proc = run_zero("--backend", "serial", "--simulate")
    assert proc.returncode == 0, proc.stderr
    assert "zero speed acknowledged" in proc.stdout


def test_zero_process_exit_codes() -> None:
    """--zero: fake is a no-op (exit 0, says so); no device -> 1; an unknown robot -> 2."""
    fake = run_zero("--backend", "fake")
    assert fake.returncode == 0 and "nothing to stop" in fake.stdout
    missing = run_zero("--backend", "serial", "--port", "/dev/does-not-exist-fleetd")
    assert missing.returncode == 1
    assert missing.stderr.startswith("fleet-driver: error: --zero: cannot open serial port")
    bad = subprocess.run(
        [str(BIN / "fleet-driver"), "--config", str(SQUARE4), "--robot", "nobody", "--zero"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "nobody" in bad.stderr
