"""Tests of the can backend (drivers/backends/cia402.py) with simulated drives on a virtual bus.

python-can's ``virtual`` interface connects buses inside one process by channel name: the
simulated drives and the backend share a private channel per test.
"""

from __future__ import annotations

import json
import math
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
from drivers.cli import main as driver_main
from drivers.devices import cia402_od as od402
from drivers.devices.cia402_od import State
from drivers.devices.cia402_sim import Cia402Drive
from drivers.driver import Driver
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError, DriverError
from fleetd.runtime.keys import DriverStateMsg, Keys, PoseMsg, WheelsMsg, parse
from tests.independent_drive import IndependentDrive
from tests.zenoh_util import client_conf, free_port, router

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"
KEYS = Keys("demo")
# Drive units of these tests: 1000 counts/rev, gear 10, 0.5 velocity unit per count/s, so
# 1 rad/s of wheel = 10000 / (2 pi) counts/s = 1591.549 counts/s = 795.775 drive units.
UNITS = {"counts_per_rev": 1000, "gear_ratio": 10, "velocity_units_per_count": 0.5}


# The drives of these tests share the process with the backend: a generous host timeout rides
# out scheduling stalls; the watchdog tests set the default (300 ms) explicitly.
RELAXED = {"host_timeout_ms": 3000}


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
    drive_for(backend, 0.3, (2.0, 2.0))
    assert right.velocity_actual < -1000  # sign_right = -1
    left.inject_fault(0x2310)
    assert wait_until(lambda: right.target_velocity == 0, 2.0)  # without any driver tick
    st = backend.status()
    assert st.fault is not None and "CAN node 1 (left)" in st.fault
    assert st.counters["emcy"] >= 1
    n = len(right.received_targets)
    drive_for(backend, 0.3, (2.0, 2.0))
    assert list(right.received_targets)[n:] and set(list(right.received_targets)[n:]) == {0}
    assert wait_until(lambda: abs(right.velocity_actual) < 5, 2.0)
    assert backend.status().fault is not None
    assert backend.clear_fault() is True
    assert backend.status().fault is None
    assert [d.state for d in drives] == [State.OPERATION_ENABLED] * 2
    drive_for(backend, 0.2, (2.0, 2.0))
    assert (left.target_velocity, right.target_velocity) == (1592, -1592)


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
        with pytest.raises(DriverError, match=r"CAN node 1 \(left\): 0x6007:00 reads back 1 "):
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
