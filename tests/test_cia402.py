"""Tests of the can backend (drivers/backends/cia402.py) with simulated drives on a virtual bus.

python-can's ``virtual`` interface connects buses inside one process by channel name: the
simulated drives and the backend share a private channel per test.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import statistics
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import can.interfaces.virtual
import canopen
import pytest
import yaml
import zenoh

from drivers.backends.base import get_backend
from drivers.backends.cia402 import Cia402Backend, DriveUnits
from drivers.backends.cia402_dict import SdoError
from drivers.cli import main as driver_main
from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State
from drivers.devices.cia402_sim import Cia402Drive
from drivers.driver import Driver
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError, DriverError
from fleetd.runtime.keys import DriverStateMsg, Keys, PoseMsg, WheelsMsg, parse
from tests.eds_drive import BY_KEY, DRIVES, RealDrive
from tests.independent_drive import IndependentDrive
from tests.zenoh_util import client_conf, free_port, router

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"
KEYS = Keys("demo")
# Drive units of these tests: 1000 counts/rev, gear 10, 0.5 velocity unit per count/s, so
# 1 rad/s of wheel = 10000 / (2 pi) counts/s = 1591.549 counts/s = 795.775 drive units.
UNITS = {"counts_per_rev": 1000, "gear_ratio": 10, "velocity_units_per_count": 0.5}


# The drives of these tests share the process with the backend: a generous host timeout, feedback
# timeout and SDO timeout ride out scheduling stalls (a drive thread held up for 0.3 s on a loaded
# machine left an SDO read unanswered); the watchdog and feedback tests set theirs.
RELAXED = {"host_timeout_ms": 3000, "feedback_timeout_ms": 2000, "sdo_timeout_ms": 1500}


def make_config(channel: str, **can_fields: Any) -> FleetConfig:
    data = yaml.safe_load(SQUARE4.read_text())
    data["can"] = {"interface": "virtual", "channel": channel, **UNITS, **RELAXED, **can_fields}
    return parse_config(data)


def wait_until(pred: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.005)
    return pred()


def drive_for(b: Cia402Backend, seconds: float, cmd: tuple[float, float] | None = None) -> None:
    """Run the backend as the driver loop does (step, optional set) for ``seconds``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        b.step(time.monotonic())
        if cmd is not None:
            b.set_wheel_speeds(*cmd)
        time.sleep(0.02)


def drive_until(
    b: Cia402Backend, cmd: tuple[float, float] | None, cond: Callable[[], Any],
    timeout: float = 10.0,
) -> Any:
    """Run the backend as the driver loop does until ``cond()`` holds (its value, else falsy).

    For what must happen while the loop runs: the simulated drives' threads answer late on a
    loaded machine (enabling, the first targets, the feedback), and a loop that stopped
    calling the backend would let its host signal lapse meanwhile.
    """
    return wait_until(lambda: (drive_for(b, 0.02, cmd), cond())[1], timeout)


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Every test shuts its virtual CAN buses and threads down."""
    before = set(threading.enumerate())
    yield
    assert wait_until(lambda: not can.interfaces.virtual.channels, 2.0), (
        f"leaked virtual channels: {list(can.interfaces.virtual.channels)}"
    )
    assert wait_until(lambda: set(threading.enumerate()) <= before, 3.0), (
        f"leaked threads: {set(threading.enumerate()) - before}"
    )


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    return f"test-cia402-{request.node.name}"


@pytest.fixture
def drives(channel: str) -> Iterator[list[Cia402Drive]]:
    """Two simulated drives, node 1 (left) and node 2 (right), on the test's channel."""
    ds = [Cia402Drive(channel, n, tau=0.03, velocity_units_per_count=0.5).start() for n in (1, 2)]
    try:
        yield ds
    finally:
        for d in ds:
            d.stop()


@pytest.fixture
def backend(channel: str, drives: list[Cia402Drive]) -> Iterator[Cia402Backend]:
    b = Cia402Backend(make_config(channel), 0)
    b.open()
    try:
        yield b
    finally:
        b.close()


@pytest.mark.parametrize("sdo_timeout_ms", [300.0, 1500.0])
def test_sdo_timeout_ms_is_how_long_a_request_waits_for_its_answer(
    channel: str, drives: list[Cia402Drive], sdo_timeout_ms: float
) -> None:
    """``can.sdo_timeout_ms``: a drive that answers an SDO read 0.8 s late.

    Waited for 1.5 s, the read gets its answer; waited for canopen's default 0.3 s, it is
    ``no answer``, naming the drive and the object.
    """
    b = Cia402Backend(make_config(channel, sdo_timeout_ms=sdo_timeout_ms), 0)
    b.open()
    try:
        port = b._wheels[0].od.port
        drives[0].delay_sdo(0.8)
        if sdo_timeout_ms > 800.0:
            assert int.from_bytes(port.upload(od402.MODES_DISPLAY, 0), "little") == 3
        else:
            with pytest.raises(SdoError, match=r"CAN node 1 \(left\): 0x6061:00 .*no answer"):
                port.upload(od402.MODES_DISPLAY, 0)
            time.sleep(1.2)  # the late answers arrive and are dropped before the backend closes
    finally:
        b.close()


def test_registered_as_can() -> None:
    """get_backend("can") is the CiA 402 backend."""
    assert get_backend("can") is Cia402Backend


def test_state_machine_comes_up(backend: Cia402Backend, drives: list[Cia402Drive]) -> None:
    """open(): NMT OPERATIONAL, profile velocity mode, OPERATION ENABLED, PDOs as documented."""
    for d in drives:
        nid = d.node_id
        assert d.nmt_state == "OPERATIONAL"
        assert d.state == State.OPERATION_ENABLED
        assert d.value(od402.MODES_OF_OPERATION) == 3
        assert d.value(od402.MODES_DISPLAY) == 3
        assert d.value(od402.HEARTBEAT_TIME) == 100
        assert d.value(0x1400, 1) == 0x200 + nid and d.value(0x1400, 2) == 255
        assert d.value(0x1600, 0) == 1 and d.value(0x1600, 1) == (0x60FF << 16) | 32
        assert d.value(0x1800, 1) == 0x180 + nid and d.value(0x1800, 5) == 10
        assert [d.value(0x1A00, k) for k in (0, 1, 2)] == [2, 0x60410010, 0x606C0020]
        assert d.value(0x1801, 1) == 0x280 + nid
        assert [d.value(0x1A01, k) for k in (0, 1)] == [1, 0x60640020]
    assert backend.status().fault is None


def test_commands_reach_0x60ff_in_drive_units(
    backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """2 rad/s left -> 1592 drive units; -1.5 rad/s right with sign_right = -1 -> +1194."""
    backend.set_wheel_speeds(2.0, -1.5)
    left, right = drives
    assert wait_until(lambda: (left.target_velocity, right.target_velocity) == (1592, 1194))
    assert left.received_targets[-1] == 1592 and right.received_targets[-1] == 1194


def test_feedback_comes_back_as_measured_wheel_speeds(
    backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """TPDO velocity actual -> wheel rad/s; position actual -> accumulated wheel angle."""
    fb0 = wait_until(backend.read_wheel_speeds)
    assert fb0.left == pytest.approx(0.0, abs=1e-3) and fb0.left_pos == pytest.approx(0.0)
    drive_for(backend, 0.6, (2.0, -1.5))
    fb = backend.read_wheel_speeds()
    assert fb is not None
    assert fb.left == pytest.approx(2.0, abs=0.01)
    assert fb.right == pytest.approx(-1.5, abs=0.01)
    left, right = drives
    assert fb.left == pytest.approx(left.velocity_actual / 795.775, abs=0.01)
    assert fb.right == pytest.approx(-right.velocity_actual / 795.775, abs=0.01)
    assert fb.left_pos is not None and fb.right_pos is not None
    assert fb.left_pos > 0.5 and fb.right_pos < -0.4
    assert fb.left_pos / fb.right_pos == pytest.approx(-2.0 / 1.5, rel=0.1)
    # The angle is the drive's counts since the first sample, / (counts per wheel radian).
    assert fb.left_pos == pytest.approx(left.position_actual / 1591.549, abs=0.05)


def test_position_unwraps_across_int32_rollover(channel: str) -> None:
    """A position register rolling over from +2^31 to -2^31 still gives a continuous angle."""
    ds = [
        Cia402Drive(
            channel, n, tau=0.03, velocity_units_per_count=0.5, start_position=(1 << 31) - 2000
        ).start()
        for n in (1, 2)
    ]
    b = Cia402Backend(make_config(channel), 0)
    try:
        b.open()
        drive_for(b, 1.2, (2.0, -2.0))  # +3183 counts/s on both drives (sign_right = -1)
        assert ds[0].position_actual < 0 and ds[1].position_actual < 0  # both wrapped
        fb = b.read_wheel_speeds()
        assert fb is not None and fb.left_pos is not None and fb.right_pos is not None
        assert 1.0 < fb.left_pos < 3.0
        # A missed unwrap is off by 2^32 counts (~2.7e6 rad); the two drives' feedback is
        # sampled by separate threads, so the symmetry holds only to the sampling skew.
        assert -3.0 < fb.right_pos < -1.0
        assert fb.right_pos == pytest.approx(-fb.left_pos, rel=0.2)
    finally:
        b.close()
        for d in ds:
            d.stop()


def test_sync_mode(channel: str, drives: list[Cia402Drive]) -> None:
    """With sync_period_ms the PDOs are synchronous (type 1) and SYNC drives the exchange."""
    b = Cia402Backend(make_config(channel, sync_period_ms=10), 0)
    try:
        b.open()
        for d in drives:
            assert d.value(0x1800, 2) == 1 and d.value(0x1801, 2) == 1
            assert d.value(0x1400, 2) == 1 and d.value(0x1800, 5) == 0
        drive_for(b, 0.5, (1.0, 1.0))
        fb = b.read_wheel_speeds()
        assert fb is not None and fb.left == pytest.approx(1.0, abs=0.01)
        assert drives[0].counters["sync"] > 20
    finally:
        b.close()


def test_drive_fault_stops_the_other_wheel_and_latches(
    backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """A drive fault zeroes both targets at once; commands stay 0 until clear_fault()."""
    left, right = drives
    assert drive_until(backend, (2.0, 2.0), lambda: right.velocity_actual < -1000)  # sign -1
    left.inject_fault(0x2310)
    assert wait_until(lambda: right.target_velocity == 0, 10.0)  # without any driver tick
    st = backend.status()
    assert st.fault is not None and "CAN node 1 (left)" in st.fault
    assert st.counters["emcy"] >= 1
    n = len(right.received_targets)
    drive_for(backend, 0.3, (2.0, 2.0))
    assert list(right.received_targets)[n:] and set(list(right.received_targets)[n:]) == {0}
    assert wait_until(lambda: abs(right.velocity_actual) < 5, 10.0)
    assert backend.status().fault is not None
    assert backend.clear_fault() is True
    assert backend.status().fault is None
    assert [d.state for d in drives] == [State.OPERATION_ENABLED] * 2
    assert drive_until(backend, (2.0, 2.0),
                       lambda: (left.target_velocity, right.target_velocity) == (1592, -1592))


def test_persistent_fault_keeps_the_robot_stopped(
    backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """A fault that a reset cannot clear: clear_fault() is False and nothing moves."""
    left, right = drives
    left.inject_fault(0x3210, persistent=True)
    assert wait_until(lambda: backend.status().fault)
    assert backend.clear_fault() is False
    drive_for(backend, 0.2, (2.0, 2.0))
    assert right.target_velocity == 0 and left.target_velocity == 0
    assert backend.status().fault is not None
    left.clear_fault_condition()
    assert backend.clear_fault() is True


def test_heartbeat_loss_faults_and_clears_when_back(
    backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """No heartbeat for heartbeat_timeout_ms -> fault, other wheel stopped; no clear meanwhile."""
    left, right = drives
    drive_for(backend, 0.2, (1.0, 1.0))
    right.set_heartbeat(False)
    assert wait_until(lambda: (backend.step(time.monotonic()), backend.status().fault)[1], 3.0)
    fault = backend.status().fault
    assert fault is not None and "CAN node 2 (right): no heartbeat" in fault
    assert wait_until(lambda: left.target_velocity == 0)
    assert backend.clear_fault() is False
    right.set_heartbeat(True)
    assert backend.clear_fault() is True


def test_silent_drive_faults(backend: Cia402Backend, drives: list[Cia402Drive]) -> None:
    """A drive that goes silent (no heartbeat, no SDO, no PDO) faults the robot."""
    left, _ = drives
    left.set_silent(True)
    assert wait_until(lambda: (backend.step(time.monotonic()), backend.status().fault)[1], 3.0)
    assert "CAN node 1 (left)" in (backend.status().fault or "")
    assert backend.clear_fault() is False
    left.set_silent(False)
    assert backend.clear_fault() is True


def test_drive_reboot_is_a_fault_and_clear_fault_reconfigures(
    channel: str, backend: Cia402Backend, drives: list[Cia402Drive]
) -> None:
    """A drive that resets (boot-up, PDO defaults lost) faults; clear_fault configures it again."""
    left, _ = drives
    left.set_heartbeat(True)
    other = canopen.Network()
    other.NOTIFIER_CYCLE = 0.05
    other.connect(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        other.send_message(0, bytes([0x81, 1]))  # NMT reset node 1
    finally:
        other.disconnect()
    assert wait_until(lambda: backend.status().fault)
    assert "left NMT OPERATIONAL" in (backend.status().fault or "")
    assert backend.clear_fault() is True
    assert left.nmt_state == "OPERATIONAL" and left.state == State.OPERATION_ENABLED
    backend.set_wheel_speeds(1.0, 1.0)
    assert wait_until(lambda: left.target_velocity == 796)


def test_open_fails_clearly_without_drives(channel: str) -> None:
    """No drive on the bus: DriverError naming the node; the bus is released."""
    b = Cia402Backend(make_config(channel), 0)
    with pytest.raises(DriverError, match=r"CAN node 1 \(left\)"):
        b.open()
    b.close()


def test_open_fails_clearly_on_a_bad_interface() -> None:
    """An unknown python-can interface is a DriverError, not a crash."""
    b = Cia402Backend(make_config("x", interface="no-such-interface"), 0)
    with pytest.raises(DriverError, match="cannot open CAN bus"):
        b.open()
    b.close()


def test_open_fails_when_a_fault_cannot_be_reset(channel: str, drives: list[Cia402Drive]) -> None:
    """A drive stuck in FAULT at start-up is a DriverError with its error code."""
    drives[1].inject_fault(0x5530, persistent=True)
    b = Cia402Backend(make_config(channel), 0)
    with pytest.raises(DriverError, match=r"CAN node 2 \(right\).*0x5530"):
        b.open()
    b.close()
    assert drives[0].target_velocity == 0


def test_simulate_uses_a_private_channel() -> None:
    """--simulate: two backends side by side, each with its own drives, nothing leaked."""
    cfg = make_config("unused")
    a, b = Cia402Backend(cfg, 0, simulate=True), Cia402Backend(cfg, 1, simulate=True)
    assert a.settings.interface == "virtual" and a.settings.channel != b.settings.channel
    try:
        a.open()
        b.open()
        a.set_wheel_speeds(1.0, 1.0)
        b.set_wheel_speeds(-1.0, -1.0)
        assert wait_until(lambda: a.sim_drives[0].target_velocity == 796)
        assert wait_until(lambda: b.sim_drives[0].target_velocity == -796)
    finally:
        a.close()
        b.close()


def test_settings_merge_and_checks() -> None:
    """Robot can fields override the fleet's, options override both; bad pairs are errors."""
    data = yaml.safe_load(SQUARE4.read_text())
    data["can"] = {"channel": "can0", "gear_ratio": 20}
    data["robots"][2]["can"] = {"node_left": 5, "node_right": 6}
    cfg = parse_config(data)
    b2 = Cia402Backend(cfg, 2, channel="can1", interface="pcan")
    s = b2.settings
    assert (s.node_left, s.node_right, s.gear_ratio, s.channel, s.interface) == (
        5,
        6,
        20,
        "can1",
        "pcan",
    )
    assert Cia402Backend(cfg, 0).settings.node_left == 1
    data["robots"][2]["can"] = {"node_left": 2}
    with pytest.raises(ConfigError, match=r"node_left and can\.node_right are both 2"):
        Cia402Backend(parse_config(data), 2)
    data["robots"][2]["can"] = {"heartbeat_period_ms": 600}
    with pytest.raises(ConfigError, match="heartbeat_period_ms"):
        Cia402Backend(parse_config(data), 2)
    data["robots"][2]["can"] = {"host_node_id": 6, "node_left": 5, "node_right": 6}
    with pytest.raises(ConfigError, match=r"host_node_id \(6\) is also a drive"):
        Cia402Backend(parse_config(data), 2)
    data["robots"][2]["can"] = {"host_heartbeat_ms": 200, "host_timeout_ms": 300}
    with pytest.raises(ConfigError, match=r"host_heartbeat_ms \(200\) must be at most half"):
        Cia402Backend(parse_config(data), 2)
    data["robots"][2]["can"] = {"host_node_id": 128}
    with pytest.raises(ConfigError, match="host_node_id"):
        parse_config(data)
    defaults = Cia402Backend(parse_config(yaml.safe_load(SQUARE4.read_text())), 0).settings
    assert (defaults.host_node_id, defaults.host_heartbeat_ms, defaults.host_timeout_ms) == (
        127,
        100,
        300,
    )
    assert defaults.require_drive_watchdog is True


def test_drive_units() -> None:
    """rad/s <-> drive units <-> counts, with sign and gear ratio; saturation to int32."""
    u = DriveUnits(4096, 12.5, 1.0)
    cpr = 4096 * 12.5 / (2 * math.pi)
    assert u.counts_per_rad == pytest.approx(cpr)
    assert u.to_drive_velocity(1.0, 1) == round(cpr)
    assert u.to_drive_velocity(1.0, -1) == -round(cpr)
    assert u.from_drive_velocity(u.to_drive_velocity(2.5, -1), -1) == pytest.approx(2.5, abs=1e-3)
    assert u.from_counts(cpr * math.pi, 1) == pytest.approx(math.pi)
    assert u.to_drive_velocity(1e12, 1) == (1 << 31) - 1
    assert u.to_drive_velocity(float("nan"), 1) == 0


# --- through the driver and Zenoh -------------------------------------------------------------


class Collector:
    def __init__(self, session: zenoh.Session, key: str, model: Any) -> None:
        self.msgs: list[Any] = []
        self.model = model
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.msgs.append(parse(self.model, sample.payload.to_bytes()))


def test_zenoh_cmd_reaches_the_drives_and_a_fault_stops_the_robot() -> None:
    """Zenoh cmd -> 0x60FF; wheels and pose come back; a fault stops, resume clears it."""
    cfg = make_config("unused")
    port = free_port()
    with router(port):
        s = zenoh.open(client_conf(port))
        op = zenoh.open(client_conf(port))
        backend = Cia402Backend(cfg, 0, simulate=True)
        try:
            driver = Driver(cfg, "r1", backend, s)
            wheels = Collector(op, KEYS.wheels("r1"), WheelsMsg)
            poses = Collector(op, KEYS.pose("r1"), PoseMsg)
            states = Collector(op, KEYS.state("r1"), DriverStateMsg)
            th = threading.Thread(target=driver.run, daemon=True)
            th.start()
            left, right = backend.sim_drives
            v, om = 0.33, 0.0  # 2 rad/s on both wheels (r = 0.165 m)

            def put(seq: int) -> None:
                msg = {"t": time.time(), "seq": seq, "v": v, "omega": om, "left": 0, "right": 0}
                op.put(KEYS.cmd("r1"), json.dumps(msg).encode())

            try:
                for seq in range(30):
                    put(seq)
                    time.sleep(0.025)
                assert (left.target_velocity, right.target_velocity) == (1592, -1592)
                assert wait_until(lambda: any(m.left > 1.9 for m in wheels.msgs))
                assert wheels.msgs[-1].left == pytest.approx(2.0, abs=0.05)
                assert wheels.msgs[-1].right == pytest.approx(2.0, abs=0.05)
                assert wait_until(lambda: len(poses.msgs) > 5)
                last = states.msgs[-1]  # the state says the drives' watchdog is armed, and how
                assert last.counters["backend_watchdog_armed"] == 1
                assert last.counters["backend_watchdog_heartbeat_drives"] == 2
                assert poses.msgs[-1].x - poses.msgs[0].x > 0.05  # r1 heads along +x (5 deg)
                right.inject_fault(0x2310)
                assert wait_until(lambda: any(m.fault for m in states.msgs))
                for seq in range(30, 45):
                    put(seq)
                    time.sleep(0.02)
                assert left.target_velocity == 0 and right.target_velocity == 0
                op.put(KEYS.resume, b"{}")
                assert wait_until(lambda: states.msgs and states.msgs[-1].fault is None, 5.0)
                for seq in range(45, 60):
                    put(seq)
                    time.sleep(0.025)
                assert left.target_velocity == 1592
            finally:
                driver.stop()
                th.join(5.0)
            assert not th.is_alive()
        finally:
            backend.close()
            op.close()
            s.close()


# --- the drives' watchdog of the host (issue 11, point 3) -------------------------------------
MAX_DRIVE_UNITS = math.ceil(6.0 * 795.7747)  # wheel_speed_max 6 rad/s of square4, UNITS


@pytest.fixture
def independent(channel: str) -> Iterator[list[IndependentDrive]]:
    """Two drives written from CiA 301 / 402 (tests/independent_drive.py), nodes 1 and 2."""
    ds = [IndependentDrive(channel, n).start() for n in (1, 2)]
    try:
        yield ds
    finally:
        for d in ds:
            d.stop()


def kill(backend: Cia402Backend) -> None:
    """What kill -9 leaves on the bus: the host's frames (heartbeat included) just stop.

    No zero, no controlword, no NMT: the bus goes away under the backend, and the backend
    sends nothing afterwards (its later ``close()`` only releases threads).
    """
    net = backend.network
    assert net is not None
    backend.network = None
    net.disconnect()  # stops the periodic host heartbeat with the bus


def test_backend_configures_the_watchdog_0x607f_and_the_host_heartbeat(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """0x1016:01 = (127 << 16) | 300, 0x6007 = 3, 0x607F from wheel_speed_max; 0x77F = [05]."""
    listener = can.Bus(interface="virtual", channel=channel)
    b = Cia402Backend(make_config(channel, host_timeout_ms=300), 0)
    try:
        b.open()
        for d in drives:
            assert d.value(od402.CONSUMER_HEARTBEAT, 1) == (127 << 16) | 300
            assert d.value(od402.ABORT_CONNECTION) == 3
            assert d.value(od402.MAX_PROFILE_VELOCITY) == MAX_DRIVE_UNITS
        beats: list[can.Message] = []
        deadline = time.monotonic() + 5.0
        with loop_alive(b):  # the host heartbeat goes out while the driver loop is alive
            while len(beats) < 3 and time.monotonic() < deadline:
                msg = listener.recv(timeout=0.5)
                if msg is not None and msg.arbitration_id == 0x77F:
                    beats.append(msg)
        assert len(beats) == 3 and all(bytes(m.data) == b"\x05" for m in beats)
        assert b.status().warnings == []
    finally:
        b.close()
        listener.shutdown()


def test_simulated_drive_quick_stops_when_the_host_goes_silent(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """The project's simulated drive implements 0x1016 / 0x6007: silence -> QUICK STOP."""
    b = Cia402Backend(make_config(channel, host_timeout_ms=300), 0)
    b.open()
    try:
        b.set_wheel_speeds(2.0, 2.0)
        assert wait_until(lambda: abs(drives[0].velocity_actual) > 1000)
        kill(b)
        assert wait_until(lambda: all(d.state == State.QUICK_STOP_ACTIVE for d in drives))
        assert wait_until(lambda: all(d.velocity_actual == 0 for d in drives))
        assert all(d.counters["watchdog_trips"] == 1 for d in drives)
        assert drives[0].target_velocity == 1592  # it stopped by itself, not by a zero
    finally:
        b.close()


def test_independent_drive_stops_within_host_timeout_when_the_backend_goes_silent(
    channel: str, independent: list[IndependentDrive]
) -> None:
    """Killed mid-motion: quick stop within host_timeout_ms + 100 ms of the last heartbeat.

    Measured on the drive's own clock (last host heartbeat received -> velocity 0), with its
    last target still non-zero (nobody sent a zero).
    """
    for d in independent:
        d.od[(0x6085, 0)].value = 60_000  # quick stop deceleration: 1592 units in ~27 ms
    b = Cia402Backend(make_config(channel, host_timeout_ms=300), 0)
    b.open()
    try:
        assert [d.get(0x1016, 1) for d in independent] == [(127 << 16) | 300] * 2
        assert [d.get(0x6007) for d in independent] == [3, 3]
        assert [d.get(0x607F) for d in independent] == [MAX_DRIVE_UNITS] * 2
        drive_for(b, 0.3, (2.0, 2.0))
        assert wait_until(lambda: all(abs(d.velocity) == 1592 for d in independent))
        kill(b)
        assert wait_until(lambda: all(d.stopped_t is not None for d in independent), 5.0)
        for d in independent:
            assert d.trips and d.last_host_heartbeat_t is not None and d.stopped_t is not None
            assert "QUICK_STOP_ACTIVE" in d.states()
            assert d.velocity == 0.0 and d.targets[-1][1] != 0
            reaction = d.stopped_t - d.last_host_heartbeat_t
            assert 0.3 <= reaction <= 0.3 + 0.1, f"node {d.node_id}: stopped after {reaction}"
    finally:
        b.close()


def test_a_driver_loop_that_hangs_while_its_process_lives_stops_the_drives(
    channel: str, independent: list[IndependentDrive]
) -> None:
    """A hung driver loop (the process alive, the bus open) stops the drives by itself.

    Nothing calls the backend any more (a deadlock, a stuck call): the host heartbeat follows the
    loop's life, goes silent within half the host timeout, and every drive quick-stops within
    host_timeout_ms + 100 ms of the last heartbeat.
    """
    b = Cia402Backend(make_config(channel, host_timeout_ms=300), 0)
    b.open()
    try:
        drive_for(b, 0.3, (2.0, 2.0))
        assert wait_until(lambda: all(abs(d.velocity) == 1592 for d in independent))
        t_hang = time.monotonic()  # from here on nothing calls the backend: a hung loop
        assert wait_until(lambda: all(d.stopped_t is not None for d in independent), 5.0)
        for d in independent:
            assert d.last_host_heartbeat_t is not None and d.stopped_t is not None
            assert d.last_host_heartbeat_t - t_hang <= 0.15 + 0.1  # silent within the grace
            assert d.stopped_t - d.last_host_heartbeat_t <= 0.3 + 0.1
            assert d.trips and "QUICK_STOP_ACTIVE" in d.states()
        # The first drive to trip stopped by itself: its target was still non-zero then (the
        # backend, alive, zeroes both targets only on that drive's EMCY, which may reach the
        # other drive just before its own watchdog trips).
        first = min(independent, key=lambda d: d.trips[0])
        before = [v for when, v in first.targets if when <= first.trips[0]]
        assert before and before[-1] != 0
        assert b.network is not None  # the bus was open all along: not a kill
    finally:
        b.close()


def test_a_drive_refusing_0x1016_fails_the_start_up(channel: str) -> None:
    """A drive without 0x1016: start-up DriverError naming 0x1016 and the abort code."""
    with IndependentDrive(channel, 1), IndependentDrive(channel, 2, refuse={0x1016}):
        b = Cia402Backend(make_config(channel), 0)
        with pytest.raises(DriverError, match=r"CAN node 2 \(right\).*0x1016:0.*refused|0x1016"):
            b.open()
        b.close()


def test_a_drive_reading_back_another_0x6007_fails_the_start_up(channel: str) -> None:
    """0x6007 acknowledged but not stored: DriverError naming 0x6007:00 and the value read."""
    with IndependentDrive(channel, 1, ignore_writes={(0x6007, 0)}), IndependentDrive(channel, 2):
        b = Cia402Backend(make_config(channel), 0)
        with pytest.raises(
            DriverError,
            match=r"CAN node 1 \(left\): .*0x6007:00 \(abort connection option code\) reads back 1",
        ):
            b.open()
        b.close()


def test_without_required_watchdog_the_robot_starts_with_a_standing_warning(
    channel: str, caplog: pytest.LogCaptureFixture
) -> None:
    """can.require_drive_watchdog: false -> starts, loud warning, status().warnings names it."""
    with IndependentDrive(channel, 1), IndependentDrive(channel, 2, refuse={0x1016}) as right:
        b = Cia402Backend(make_config(channel, require_drive_watchdog=False), 0)
        try:
            with caplog.at_level("WARNING"):
                b.open()
            st = b.status()
            assert st.fault is None
            assert len(st.warnings) == 1 and "CAN node 2 (right)" in st.warnings[0]
            assert "0x1016" in st.warnings[0]
            assert "KEEPS ITS LAST SPEED" in caplog.text
            b.set_wheel_speeds(1.0, 1.0)
            assert wait_until(lambda: right.get(0x60FF) == -796)
        finally:
            b.close()


def test_mode_display_must_confirm_profile_velocity(channel: str) -> None:
    """0x6061 stays 0 after 0x6060 = 3: DriverError naming 0x6061."""
    with IndependentDrive(channel, 1, ignore_writes={(0x6060, 0)}), IndependentDrive(channel, 2):
        b = Cia402Backend(make_config(channel, state_timeout_ms=100), 0)
        with pytest.raises(DriverError, match=r"CAN node 1 \(left\): 0x6061 .* is 0"):
            b.open()
        b.close()


@pytest.mark.parametrize(
    ("controlword", "name"),
    [(od402.CW_QUICK_STOP, "QUICK STOP ACTIVE"), (od402.CW_DISABLE_VOLTAGE, "SWITCH ON DISABLED")],
)
def test_a_drive_leaving_operation_enabled_is_a_latched_fault(
    channel: str, independent: list[IndependentDrive], controlword: int, name: str
) -> None:
    """A drive that quick-stops or disables by itself while commanded: fault with the state."""
    independent[0].od[(0x605A, 0)].value = 6  # quick stop option: stay in QUICK STOP ACTIVE
    b = Cia402Backend(make_config(channel), 0)
    b.open()
    try:
        b.set_wheel_speeds(1.0, 1.0)
        independent[0].command(controlword)
        assert wait_until(lambda: b.status().fault is not None)
        fault = b.status().fault
        assert fault is not None and f"CAN node 1 (left): {name}" in fault
        b.set_wheel_speeds(1.0, 1.0)
        assert wait_until(lambda: independent[1].get(0x60FF) == 0)
        assert b.clear_fault()
        b.set_wheel_speeds(1.0, 1.0)
        assert wait_until(lambda: independent[0].get(0x60FF) == 796)
    finally:
        b.close()


def test_a_fault_latched_between_check_and_send_leaves_zero_last_on_the_bus(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """A fault latched between a command's fault check and its send: 0 is last on the bus.

    The notifier's latch is started while the command is past its check; the last target of
    each drive on the bus must be its zero, never the stale command.
    """
    listener = can.Bus(interface="virtual", channel=channel)
    b = Cia402Backend(make_config(channel), 0)
    b.open()
    original = b._send_target
    injected: list[threading.Thread] = []

    def send_target(wheel: Any, value: int) -> None:
        if value != 0 and not injected and threading.current_thread() is threading.main_thread():
            t = threading.Thread(target=b._latch, args=("injected fault",))
            injected.append(t)
            t.start()
            t.join(timeout=0.3)  # the old code let the latch (and its zeros) finish here
        original(wheel, value)

    b._send_target = send_target  # type: ignore[method-assign]
    try:
        while listener.recv(timeout=0) is not None:
            pass
        b.set_wheel_speeds(2.0, 2.0)
        injected[0].join(timeout=5.0)
        assert b.status().fault == "injected fault"
        time.sleep(0.1)
        last: dict[int, int] = {}
        while (msg := listener.recv(timeout=0)) is not None:
            if msg.arbitration_id in (0x201, 0x202):
                last[msg.arbitration_id] = struct.unpack("<i", bytes(msg.data))[0]
        assert last == {0x201: 0, 0x202: 0}
        assert drives[0].target_velocity == 0 and drives[1].target_velocity == 0
    finally:
        b.close()
        listener.shutdown()


# --- --zero after the process is gone (issue 11, point 5) -------------------------------------
def write_config(tmp_path: Path, channel: str, **can_fields: Any) -> Path:
    data = yaml.safe_load(SQUARE4.read_text())
    data["can"] = {"interface": "virtual", "channel": channel, **UNITS, **can_fields}
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_zero_quick_stops_and_disables_a_drive_left_running(
    channel: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Drives without a watchdog keep their speed after a kill; --zero stops them.

    fleet-driver --zero: quick stop reached, then SWITCH ON DISABLED, velocity 0, exit 0.
    """
    config = write_config(tmp_path, channel, require_drive_watchdog=False)
    with (
        IndependentDrive(channel, 1, refuse={0x1016}) as left,
        IndependentDrive(channel, 2, refuse={0x1016}) as right,
    ):
        for d in (left, right):
            d.od[(0x6085, 0)].value = 20_000  # ~80 ms ramp: --zero waits for the stop
            d.od[(0x605A, 0)].value = 6  # stay in QUICK STOP ACTIVE: --zero disables
        b = Cia402Backend(parse_config(yaml.safe_load(config.read_text())), 0)
        b.open()
        drive_for(b, 0.3, (2.0, 2.0))
        kill(b)
        b.close()
        time.sleep(0.5)
        assert left.state == "OPERATION_ENABLED" and abs(left.velocity) == 1592  # the hazard
        argv = ["--config", str(config), "--robot", "r1", "--backend", "can", "--zero"]
        assert driver_main(argv) == 0
        out = capsys.readouterr().out
        want = "OPERATION_ENABLED -> QUICK_STOP_ACTIVE -> SWITCH_ON_DISABLED"
        assert f"CAN node 1 (left): {want}" in out and f"CAN node 2 (right): {want}" in out
        for d in (left, right):
            assert d.states()[-2:] == ["QUICK_STOP_ACTIVE", "SWITCH_ON_DISABLED"]
            assert d.velocity == 0.0 and d.get(0x60FF) == 0


def test_zero_without_drives_exits_1_naming_them(
    channel: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--zero with nobody on the bus: exit 1, both nodes named on stderr."""
    config = write_config(tmp_path, channel)
    argv = ["--config", str(config), "--robot", "r1", "--backend", "can", "--zero"]
    assert driver_main(argv) == 1
    err = capsys.readouterr().err
    assert "--zero" in err and "CAN node 1 (left)" in err and "CAN node 2 (right)" in err


# --- the host heartbeat survives send errors; feedback ages (issue 20, point 4) ---------------
class FailingSends:
    """Make the backend's bus refuse chosen frames, as a full transmit buffer does."""

    def __init__(self, backend: Cia402Backend, cob_id: int, times: int | None) -> None:
        assert backend.network is not None and backend.network.bus is not None
        self.bus = backend.network.bus
        self.cob_id = cob_id
        self.left = times  # None: until stopped
        self.failed: list[float] = []
        self._send = self.bus.send
        self.bus.send = self.send  # type: ignore[method-assign]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == self.cob_id and (self.left is None or self.left > 0):
            if self.left is not None:
                self.left -= 1
            self.failed.append(time.monotonic())
            raise can.CanOperationError("transmit buffer full")
        self._send(msg, timeout)

    def stop(self) -> None:
        self.left = 0


def frames(bus: can.BusABC) -> list[can.Message]:
    """Every frame queued on a listener bus."""
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def test_one_failed_heartbeat_send_does_not_stop_the_host_heartbeat(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """A heartbeat frame refused ("transmit buffer full"): at least 3 more frames within 2 s."""
    b = Cia402Backend(make_config(channel), 0)
    b.open()
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        failing = FailingSends(b, 0x77F, times=1)
        assert drive_until(b, None, lambda: failing.failed, 3.0)
        t_fail = time.time()
        drive_for(b, 2.0, (0.0, 0.0))
        after = [m for m in frames(listener) if m.arbitration_id == 0x77F]
        assert len([m for m in after if t_fail < m.timestamp <= t_fail + 2.0]) >= 3
        st = b.status()
        assert st.counters["host_send_errors"] == 1 and st.fault is None and st.warnings == []
    finally:
        b.close()
        listener.shutdown()


def test_heartbeat_sends_failing_in_a_row_warn_then_fault_once_the_bus_is_gone(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """3 failures in a row: a standing warning; failing for host_timeout_ms: a fault."""
    b = Cia402Backend(make_config(channel, watchdog="none", host_timeout_ms=800), 0)
    b.open()
    try:
        failing = FailingSends(b, 0x77F, times=None)
        warned = wait_until(
            lambda: (drive_for(b, 0.05), any("host heartbeat" in w for w in b.status().warnings))[
                1
            ],
            3.0,
        )
        assert warned and b.status().fault is None  # a warning only, before the outage ends
        assert drive_until(b, None, lambda: b.status().fault, 3.0)
        fault = b.status().fault or ""
        assert "host heartbeat: no frame sent for" in fault and "the CAN bus is gone" in fault
        assert failing.failed[-1] - failing.failed[0] >= 0.8 - 0.15
        failing.stop()
        assert wait_until(
            lambda: (
                drive_for(b, 0.05),
                not any("host heartbeat" in w for w in b.status().warnings),
            )[1],
            3.0,
        )
        assert b.clear_fault() is True
    finally:
        b.close()


def test_clear_fault_starts_the_host_heartbeat_again(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """A send error, then a fault and a resume: the host heartbeat goes on after clear_fault()."""
    listener = can.Bus(interface="virtual", channel=channel)
    b = Cia402Backend(make_config(channel), 0)
    b.open()
    try:
        failing = FailingSends(b, 0x77F, times=1)  # before issue 20 the thread ended here
        assert drive_until(b, None, lambda: failing.failed, 3.0)
        signals = getattr(b, "_signals", None)
        if signals is not None:
            signals.stop()  # and now it is gone anyway: clear_fault() must start it again
        drives[0].inject_fault(0x2310)
        assert wait_until(lambda: b.status().fault)
        assert b.clear_fault() is True
        frames(listener)
        drive_for(b, 0.5, (0.0, 0.0))
        assert len([m for m in frames(listener) if m.arbitration_id == 0x77F]) >= 3
    finally:
        b.close()
        listener.shutdown()


def test_state_says_which_drive_watchdog_is_armed(channel: str, drives: list[Cia402Drive]) -> None:
    """Counters watchdog_armed / _heartbeat_drives / _guarding_drives; none: a warning."""
    expected = {
        "auto": (1, 2, 0),
        "guarding": (1, 0, 2),
        "none": (0, 0, 0),
    }
    for kind, (armed, heartbeat, guarding) in expected.items():
        b = Cia402Backend(make_config(channel, watchdog=kind), 0)
        b.open()
        try:
            st = b.status()
            got = tuple(
                st.counters[f"watchdog_{k}"]
                for k in ("armed", "heartbeat_drives", "guarding_drives")
            )
            assert got == (armed, heartbeat, guarding), kind
            if kind == "none":
                assert len(st.warnings) == 2 and all("no drive watchdog" in w for w in st.warnings)
            else:
                assert st.warnings == []
            if kind == "guarding":
                for d in drives:  # CiA 301: no heartbeat producer while guarded
                    assert d.value(od402.HEARTBEAT_TIME) == 0
                    assert (d.value(od402.GUARD_TIME), d.value(od402.LIFE_TIME_FACTOR)) == (
                        100,
                        30,
                    )
                def guarded(b: Cia402Backend = b) -> bool:
                    return b.status().counters["guard_replies"] > 2 and all(
                        d.counters["guard_replies"] > 2 for d in drives)

                assert drive_until(b, (1.0, 1.0), guarded)
        finally:
            b.close()


def test_feedback_older_than_the_timeout_is_a_fault(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """A drive whose TPDOs stop (its heartbeat goes on) faults after can.feedback_timeout_ms."""
    b = Cia402Backend(make_config(channel, feedback_timeout_ms=300), 0)
    b.open()
    try:
        drive_for(b, 0.2, (1.0, 1.0))
        assert b.status().fault is None
        drives[0].mute_tpdos(True)
        assert drive_until(b, None, lambda: b.status().fault, 3.0)
        fault = b.status().fault or ""
        assert (
            "CAN node 1 (left): feedback (TPDO" in fault and "can.feedback_timeout_ms 300" in fault
        )
        assert wait_until(lambda: drives[1].target_velocity == 0)
        drives[0].mute_tpdos(False)
        assert b.clear_fault() is True
    finally:
        b.close()


def test_odometry_is_stamped_with_the_oldest_feedback(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """One drive's TPDOs stop: the feedback's t is its last one, not the other drive's newest."""
    b = Cia402Backend(make_config(channel, feedback_timeout_ms=5000), 0)
    b.open()
    try:
        drive_for(b, 0.2, (1.0, 1.0))
        drives[1].mute_tpdos(True)
        time.sleep(0.05)
        muted_at = time.monotonic()
        drive_for(b, 0.4, (1.0, 1.0))
        fb = b.read_wheel_speeds()
        assert fb is not None and fb.t <= muted_at
        assert time.monotonic() - fb.t >= 0.35
        drives[1].mute_tpdos(False)
        assert wait_until(lambda: time.monotonic() - (b.read_wheel_speeds() or fb).t < 0.1)
    finally:
        b.close()


# --- node guarding (issue 25, point 2) --------------------------------------------------------
def test_node_guarding_stops_the_drives_when_the_loop_hangs(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """Guarding RTRs follow the loop: hung, they stop, and each drive's life guard trips."""
    b = Cia402Backend(make_config(channel, watchdog="guarding", host_timeout_ms=300), 0)
    b.open()
    try:
        assert drive_until(b, (2.0, 2.0), lambda: all(abs(d.velocity_actual) > 1000
                                                       for d in drives))
        t_hang = time.monotonic()
        assert wait_until(lambda: all(d.trips for d in drives), 5.0)
        for d in drives:
            assert d.host_signal_t is not None
            assert d.host_signal_t - t_hang <= 0.15 + 0.15  # the RTRs stop within the grace
            assert d.trips[0] - d.host_signal_t <= 0.3 + 0.25  # life time 3 x 100 ms (generous)
            assert State.QUICK_STOP_ACTIVE in d.states()
        assert wait_until(lambda: all(d.velocity_actual == 0 for d in drives))
    finally:
        b.close()


def test_a_missing_guarding_reply_is_a_fault(channel: str, drives: list[Cia402Drive]) -> None:
    """No guarding reply for heartbeat_timeout_ms: a fault naming the drive, the other stops."""
    b = Cia402Backend(make_config(channel, watchdog="guarding"), 0)
    b.open()
    try:
        drive_for(b, 0.2, (1.0, 1.0))
        drives[1].set_heartbeat(False)  # no more replies
        assert drive_until(b, None, lambda: b.status().fault, 3.0)
        assert "CAN node 2 (right): no node guarding reply for" in (b.status().fault or "")
        assert wait_until(lambda: drives[0].target_velocity == 0)
        drives[1].set_heartbeat(True)
        assert b.clear_fault() is True
    finally:
        b.close()


def test_a_guarding_reply_with_an_unchanged_toggle_bit_is_a_fault(
    channel: str, drives: list[Cia402Drive]
) -> None:
    """A reply whose toggle bit did not alternate (a lost reply, a restart): a fault."""
    b = Cia402Backend(make_config(channel, watchdog="guarding"), 0)
    b.open()
    try:
        drive_for(b, 0.3, (1.0, 1.0))
        assert b.status().fault is None
        drives[0].repeat_guard_toggle()
        assert drive_until(b, None, lambda: b.status().fault, 3.0)
        fault = b.status().fault or ""
        assert "CAN node 1 (left): node guarding reply with the toggle bit unchanged" in fault
        assert b.status().counters["guard_toggle_errors"] == 1
    finally:
        b.close()


# --- real drives' object dictionaries (issue 25) ----------------------------------------------
def default_config(channel: str, **can_fields: Any) -> FleetConfig:
    """square4 with the default can section, on a virtual channel (and ``can_fields``).

    Only the feedback timeout is relaxed (1 s): the emulated drives share this loaded process,
    and the feedback's rate is measured, not left to the timeout (tools/bench/can_drives.py
    runs the defaults exactly).
    """
    data = yaml.safe_load(SQUARE4.read_text())
    data["can"] = {
        "interface": "virtual",
        "channel": channel,
        "feedback_timeout_ms": 1000,
        **can_fields,
    }
    return parse_config(data)


@pytest.fixture
def real(
    request: pytest.FixtureRequest, channel: str
) -> Iterator[tuple[RealDrive, list[Cia402Drive]]]:
    """Two emulated drives (nodes 1, 2) serving the dictionary ``request.param``."""
    drive = BY_KEY[request.param]
    ds = [drive.start(channel, n) for n in (1, 2)]
    try:
        yield drive, ds
    finally:
        for d in ds:
            d.stop()


REAL = [pytest.param(d.key, id=d.key) for d in DRIVES]


@pytest.mark.parametrize("real", REAL, indirect=True)
def test_a_real_dictionary_gets_only_what_it_has(
    real: tuple[RealDrive, list[Cia402Drive]], channel: str, tmp_path: Path
) -> None:
    """Default config, each EDS: what it lacks is never written, bit 30 kept, the rest disabled.

    The watchdog and the feedback are those its dictionary allows, the TPDO inhibit times are
    written, and each absent optional object is a standing note.
    """
    drive, pair = real
    dictionaries = {d.node_id: drive.dictionary(d.node_id) for d in pair}
    b = Cia402Backend(default_config(channel, eds=drive.eds_path(tmp_path)), 0)
    b.open()
    try:
        with loop_alive(b):  # the checks take a while: the driver loop goes on meanwhile
            check_real_dictionary(b, drive, pair, dictionaries)
    finally:
        b.close()


@contextlib.contextmanager
def loop_alive(b: Cia402Backend) -> Iterator[None]:
    """A driver loop for the duration: ``step`` every 20 ms from a thread."""
    stop = threading.Event()

    def run() -> None:
        while not stop.wait(0.02):
            b.step(time.monotonic())

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(2.0)


def check_real_dictionary(
    b: Cia402Backend, drive: RealDrive, pair: list[Cia402Drive], dictionaries: dict[int, Any]
) -> None:
    """The assertions of test_a_real_dictionary_gets_only_what_it_has."""
    st = b.status()
    assert st.fault is None
    assert st.counters["watchdog_armed"] == 1
    assert st.counters[f"watchdog_{drive.watchdog}_drives"] == 2
    for d in pair:
        nid, eds = d.node_id, dictionaries[d.node_id]
        assert d.nmt_state == "OPERATIONAL" and d.state == State.OPERATION_ENABLED
        assert not [a for a in d.sdo_aborts if a[0] == "write"], d.sdo_aborts
        assert d.states().count(State.OPERATION_ENABLED) == 1
        for com, cob in ((0x1400, 0x200), (0x1800, 0x180), (0x1801, 0x280)):
            rtr = eds[com][1].default & od402.PDO_NO_RTR
            assert d.value(com, 1) == rtr | (cob + nid), hex(com)  # valid, bit 30 as it was
        for com in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
            if d.has(com, 1):
                assert d.value(com, 1) & od402.PDO_DISABLED, hex(com)
        for com in (0x1800, 0x1801):
            if d.has(com, 3):
                assert d.value(com, 3) == 50  # [100 us]: half the 10 ms feedback period
            if drive.feedback == "event timer":
                assert d.value(com, 2) == 255 and d.value(com, 5) == 10
            else:
                assert d.value(com, 2) == 1 and not d.has(com, 5)
        if d.has(od402.ABORT_CONNECTION):
            assert d.value(od402.ABORT_CONNECTION) == 3
        if drive.watchdog == "heartbeat":
            assert d.value(od402.CONSUMER_HEARTBEAT, 1) == (127 << 16) | 300
        else:
            assert d.value(od402.HEARTBEAT_TIME) == 0
            assert (d.value(od402.GUARD_TIME), d.value(od402.LIFE_TIME_FACTOR)) == (100, 3)
        if d.has(od402.MAX_PROFILE_VELOCITY):
            assert d.value(od402.MAX_PROFILE_VELOCITY) == math.ceil(6 * 4096 / (2 * math.pi))
    for side, d in zip(("left", "right"), pair, strict=True):
        mine = [w for w in st.warnings if w.startswith(f"CAN node {d.node_id} ({side}): ")]
        expected = {
            "no 0x607F (max profile velocity): the wheel speed limit is the driver's clamp "
            "only": not d.has(od402.MAX_PROFILE_VELOCITY),
            "no 0x6007 (abort connection option code)": not d.has(od402.ABORT_CONNECTION),
            "no TPDO event timer (0x1800:05): feedback by SYNC": drive.feedback == "sync",
        }
        assert sorted(t for t, on in expected.items() if on) == sorted(
            t for t in expected for w in mine if t in w
        )
        assert len(mine) == sum(expected.values())


def tpdo_intervals(msgs: list[can.Message], cob_id: int) -> list[float]:
    """Intervals between the frames of ``cob_id`` [s] (the senders' time stamps)."""
    times = [m.timestamp for m in msgs if m.arbitration_id == cob_id]
    return [b - a for a, b in itertools.pairwise(times)]


@pytest.mark.parametrize("real", REAL, indirect=True)
def test_a_real_dictionary_drives_feeds_back_at_the_rate_and_stops_when_the_loop_hangs(
    real: tuple[RealDrive, list[Cia402Drive]], channel: str, tmp_path: Path
) -> None:
    """Default config, each EDS: 0x60FF set, feedback median <= 15 ms, a hung loop stops it.

    The hung loop: nothing calls the backend; the drive's watchdog (heartbeat or node guarding)
    trips (generous bounds here; tools/bench/can_drives.py measures the figures). The host's
    timeout is 1 s rather than the default 300 ms: this test's loop shares a loaded machine
    with the suite's fleets, and a stall of its thread longer than the timeout trips the drive
    while it should drive (seen once on three xdist workers).
    """
    drive, pair = real
    timeout_ms = 1000
    cfg = default_config(channel, eds=drive.eds_path(tmp_path), host_timeout_ms=timeout_ms)
    listener = can.Bus(interface="virtual", channel=channel)
    b = Cia402Backend(cfg, 0)
    b.open()
    try:
        frames(listener)
        drive_for(b, 0.6, (2.0, 2.0))
        want = [b.units.to_drive_velocity(2.0, s) for s in (1, -1)]
        assert drive_until(b, (2.0, 2.0), lambda: [d.target_velocity for d in pair] == want
                           and [d.velocity_actual for d in pair] == want)
        msgs = frames(listener)
        for d in pair:
            intervals = tpdo_intervals(msgs, 0x180 + d.node_id)
            assert len(intervals) >= 20
            assert statistics.median(intervals) <= 0.015, f"node {d.node_id}: {intervals}"
        assert b.status().fault is None
        t_hang = time.monotonic()  # nothing calls the backend from here on
        assert wait_until(lambda: all(d.trips for d in pair), 5.0)
        for d in pair:
            assert d.host_signal_t is not None
            # the host went silent within its grace (half the timeout) and one of its periods
            assert d.host_signal_t - t_hang <= timeout_ms / 2e3 + 0.15
            assert d.trips[0] - d.host_signal_t <= timeout_ms / 1e3 + 0.25  # generous bounds
            assert d.states()[-1] in (State.QUICK_STOP_ACTIVE, State.FAULT)
        assert wait_until(lambda: all(d.velocity_actual == 0 for d in pair), 10.0)
    finally:
        b.close()
        listener.shutdown()


def test_0x607f_is_clamped_to_the_eds_high_limit_with_a_note(channel: str, tmp_path: Path) -> None:
    """A wheel limit above the EDS's HighLimit of 0x607F: 0x607F = HighLimit and a note."""
    drive = BY_KEY["maxon_epos2"]
    pair = [drive.start(channel, n) for n in (1, 2)]
    cfg = default_config(channel, eds=drive.eds_path(tmp_path), counts_per_rev=100_000)
    b = Cia402Backend(cfg, 0)  # 6 rad/s = 95 493 units > 25 000
    try:
        b.open()
        assert [d.value(od402.MAX_PROFILE_VELOCITY) for d in pair] == [25_000, 25_000]
        notes = [w for w in b.status().warnings if "clamped to its HighLimit 25000" in w]
        assert len(notes) == 2 and "6.00 rad/s = 95493 drive units" in notes[0]
    finally:
        b.close()
        for d in pair:
            d.stop()


def test_an_sdo_abort_names_the_object_its_sub_index_what_it_is_and_why(
    channel: str, tmp_path: Path
) -> None:
    """An EDS that promises 0x1800:05 to a drive without it: the abort says what and where.

    Neither drive is left enabled (both end SWITCH ON DISABLED, never OPERATION ENABLED).
    """
    promised = tmp_path / "promised.eds"
    canopen.export_od(od402.make_od(1), str(promised), "eds")
    drive = BY_KEY["maxon_epos2"]
    pair = [drive.start(channel, n) for n in (1, 2)]
    b = Cia402Backend(default_config(channel, eds=str(promised)), 0)
    try:
        with pytest.raises(DriverError) as err:
            b.open()
        assert (
            "CAN node 1 (left): 0x1800:05 (TPDO1 event timer): sub-index does not exist "
            "(SDO write of 10 refused)" in str(err.value)
        )
        b.close()
        for d in pair:
            assert State.OPERATION_ENABLED not in d.states()
            assert d.state == State.SWITCH_ON_DISABLED and d.target_velocity == 0
    finally:
        b.close()
        for d in pair:
            d.stop()


def test_a_failed_open_leaves_no_drive_enabled(channel: str, drives: list[Cia402Drive]) -> None:
    """The right drive cannot leave FAULT: the left one is never enabled, and ends disabled."""
    drives[1].inject_fault(0x5530, persistent=True)
    b = Cia402Backend(make_config(channel), 0)
    with pytest.raises(DriverError, match=r"CAN node 2 \(right\).*0x5530"):
        b.open()
    b.close()
    left = drives[0]
    assert State.OPERATION_ENABLED not in left.states()
    assert left.state == State.SWITCH_ON_DISABLED and left.target_velocity == 0


def test_a_drive_lacking_a_mandatory_object_fails_before_anything_is_enabled(
    channel: str,
) -> None:
    """No 0x6060 on the right drive: the error names it, the left drive was never enabled."""
    with IndependentDrive(channel, 1) as left, IndependentDrive(channel, 2, refuse={0x6060}):
        b = Cia402Backend(make_config(channel), 0)
        with pytest.raises(DriverError, match=r"CAN node 2 \(right\): 0x6060:00 \(modes of opera"):
            b.open()
        b.close()
        assert "OPERATION_ENABLED" not in left.states()
        assert left.state == "SWITCH_ON_DISABLED"


def test_without_an_eds_the_drive_is_probed_before_anything_is_written(channel: str) -> None:
    """No can.eds: sub-index 0 and each object are read first; nothing absent is written."""
    drive = BY_KEY["maxon_epos2"]
    pair = [drive.start(channel, n) for n in (1, 2)]
    b = Cia402Backend(default_config(channel), 0)
    try:
        b.open()
        st = b.status()
        assert st.fault is None and st.counters["watchdog_heartbeat_drives"] == 2
        assert sum("feedback by SYNC" in w for w in st.warnings) == 2  # 0x1800:00 = 3: no timer
        for d in pair:
            assert [a for a in d.sdo_aborts if a[0] == "write"] == []
            assert ("read", 0x1800, 5) not in [a[:3] for a in d.sdo_aborts]  # known from sub 0
            assert d.value(0x1800, 2) == 1 and d.value(0x1801, 1) == 0x40000280 + d.node_id
        assert drive_until(b, (1.0, 1.0),
                           lambda: pair[0].target_velocity == b.units.to_drive_velocity(1.0, 1))
    finally:
        b.close()
        for d in pair:
            d.stop()


def test_a_required_watchdog_the_dictionary_lacks_refuses_to_start(
    channel: str, tmp_path: Path
) -> None:
    """can.watchdog: heartbeat on the iPOS (no 0x1016): refused naming 0x1016, nothing enabled."""
    drive = BY_KEY["technosoft_ipos"]
    pair = [drive.start(channel, n) for n in (1, 2)]
    b = Cia402Backend(
        default_config(channel, eds=drive.eds_path(tmp_path), watchdog="heartbeat"), 0
    )
    try:
        with pytest.raises(DriverError) as err:
            b.open()
        text = str(err.value)
        assert "CAN node 1 (left): no drive watchdog (can.watchdog: heartbeat)" in text
        assert "no 0x1016 (consumer heartbeat time) in its dictionary" in text
        assert all(State.OPERATION_ENABLED not in d.states() for d in pair)
    finally:
        b.close()
        for d in pair:
            d.stop()


def test_a_drive_refusing_synchronous_tpdos_and_quick_stop_gets_the_next_best(
    channel: str, tmp_path: Path
) -> None:
    """Only TPDO types >= 254, no timer: change of state; 0x6007 within 1..2: 2, with notes.

    The change of state's inhibit time is the whole feedback period.
    """
    eds = BY_KEY["maxon_epos2"].dictionary(1)
    for com in range(0x1800, 0x1804):
        eds[com][2].min = 254
    eds[0x6007].min, eds[0x6007].max = 1, 2
    path = tmp_path / "strict.eds"
    canopen.export_od(eds, str(path), "eds")
    pair = [Cia402Drive(channel, n, tau=0.01, dictionary=str(path)).start() for n in (1, 2)]
    b = Cia402Backend(default_config(channel, eds=str(path), feedback_timeout_ms=60_000), 0)
    try:
        b.open()
        for d in pair:
            assert d.value(0x1800, 2) == 255 and d.value(0x1800, 3) == 100  # 10 ms
            assert d.value(od402.ABORT_CONNECTION) == 2
        notes = b.status().warnings
        assert sum("feedback only when the drive's values change" in w for w in notes) == 2
        assert sum("0x6007 = 2 (disable voltage)" in w for w in notes) == 2
    finally:
        b.close()
        for d in pair:
            d.stop()


def test_eds_per_side_and_an_unreadable_eds_is_a_config_error(tmp_path: Path) -> None:
    """can.eds_left / eds_right override can.eds per drive; a bad file names field and path."""
    data = yaml.safe_load(SQUARE4.read_text())
    cipos, ce35 = BY_KEY["technosoft_ipos"].path, BY_KEY["canopen_e35"].path
    data["can"] = {"eds": str(cipos), "eds_right": str(ce35)}
    b = Cia402Backend(parse_config(data), 0)
    left, right = b._dictionaries["left"], b._dictionaries["right"]
    assert left is not None and left[0] == str(cipos)
    assert right is not None and right[0] == str(ce35)
    data["can"] = {"eds_left": str(tmp_path / "missing.eds")}
    with pytest.raises(ConfigError, match=r"robots.0 \(r1\): can.eds_left: cannot read the EDS"):
        Cia402Backend(parse_config(data), 0)
    garbage = tmp_path / "garbage.eds"
    garbage.write_text("[1000]\nDataType=banana\n")
    data["can"] = {"eds": str(garbage)}
    with pytest.raises(ConfigError, match=r"can.eds: cannot read the EDS .*garbage.eds"):
        Cia402Backend(parse_config(data), 0)
    data["can"] = {"watchdog": "sometimes"}
    with pytest.raises(ConfigError, match="watchdog"):
        parse_config(data)
    data["can"] = {"feedback_timeout_ms": 15}
    with pytest.raises(ConfigError, match=r"feedback_timeout_ms \(15\) must be more than two"):
        Cia402Backend(parse_config(data), 0)


def test_simulate_serves_the_configured_eds() -> None:
    """--simulate with can.eds: the simulated drives serve that dictionary (here: guarding)."""
    data = yaml.safe_load(SQUARE4.read_text())
    data["can"] = {"eds": str(BY_KEY["technosoft_ipos"].path)}
    b = Cia402Backend(parse_config(data), 0, simulate=True)
    try:
        b.open()
        st = b.status()
        assert st.fault is None and st.counters["watchdog_guarding_drives"] == 2
        assert not b.sim_drives[0].has(od402.MAX_PROFILE_VELOCITY)
        b.set_wheel_speeds(1.0, 1.0)
        assert wait_until(lambda: b.sim_drives[0].target_velocity == 652)
    finally:
        b.close()
