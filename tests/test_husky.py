"""Tests of the serial backend (drivers/backends/husky.py) against the simulated MCU on a pty."""

from __future__ import annotations

import binascii
import json
import math
import os
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from drivers.backends import horizon as hz
from drivers.backends.base import get_backend
from drivers.backends.husky import HuskyBackend
from drivers.devices.husky_mcu import HuskyMcu
from drivers.driver import Driver
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError, DriverError
from fleetd.runtime.keys import DriverStateMsg, Keys, PoseMsg, WheelsMsg, parse
from tests.zenoh_util import client_conf, free_port, router

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"
KEYS = Keys("demo")


def make_config(**sections: Any) -> FleetConfig:
    data = yaml.safe_load(SQUARE4.read_text())
    data.update(sections)
    return parse_config(data)


CFG = make_config()
R = CFG.robot.wheel_radius  # 0.165 m
TRACK = CFG.robot.track


def wait_until(pred: Callable[[], Any], timeout: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.005)
    return pred()


def hand_frame(msg_type: int, payload: bytes, ts: int) -> bytes:
    """A frame assembled field by field, CRC from the standard library."""
    n = len(payload) + 11
    body = bytes([0xAA, n, 0xFF - n, 0]) + struct.pack("<I", ts) + b"\x00"
    body += struct.pack("<H", msg_type) + b"\x55" + payload
    return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def pump_for(backend: HuskyBackend, seconds: float, cmd: tuple[float, float] | None = None) -> None:
    """Run the backend as the driver would for ``seconds`` (step, optional set, read)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        backend.step(time.monotonic())
        if cmd is not None:
            backend.set_wheel_speeds(*cmd)
        backend.read_wheel_speeds()
        time.sleep(0.02)


def speed_frames(mcu: HuskyMcu | None) -> list[hz.Frame]:
    assert mcu is not None
    return [f for f in list(mcu.received) if f.type == hz.SET_DIFF_WHEEL_SPEEDS]


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Every test stops its simulated MCU thread."""
    before = set(threading.enumerate())
    yield
    assert wait_until(lambda: set(threading.enumerate()) <= before, 3.0), (
        f"leaked threads: {set(threading.enumerate()) - before}"
    )


@pytest.fixture
def mcu() -> Iterator[HuskyMcu]:
    """A simulated MCU on a pty, started by the test (not by the backend)."""
    with HuskyMcu() as m:
        yield m


@pytest.fixture
def husky(mcu: HuskyMcu) -> Iterator[HuskyBackend]:
    """The backend pointed at the MCU's port, as at a real /dev/ttyUSB0 (config timeouts)."""
    b = HuskyBackend(CFG, 0, port=mcu.port)
    b.open()
    try:
        yield b
    finally:
        b.close()


def test_registered_as_serial() -> None:
    """get_backend("serial") is the Husky backend."""
    assert get_backend("serial") is HuskyBackend


def test_open_subscribes_both_feedbacks_and_stops_the_wheels(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """open() sends 0x4200 and 0x4800 at feedback_hz (50), 0x4010 at safety_hz (10), zero."""
    assert wait_until(lambda: speed_frames(mcu))  # open() returns on data, maybe before this
    got = {f.type: f for f in mcu.received}
    for req in (0x4200, 0x4800):
        assert got[req].encode() == hand_frame(req, b"\x32\x00", got[req].timestamp)
    assert got[0x4010].encode() == hand_frame(0x4010, b"\x0a\x00", got[0x4010].timestamp)
    zero = speed_frames(mcu)[0]
    assert zero.payload == struct.pack("<hhhh", 0, 0, 500, 500)
    assert mcu.subscriptions() == {0x8200: 50.0, 0x8800: 50.0, 0x8010: 10.0}
    assert husky.status().fault is None


def test_wheel_speeds_come_out_as_exact_frames(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """2.0 / -1.2 rad/s, r = 0.165 m -> 0.33 / -0.198 m/s -> 33 / -20; 5 m/s^2 -> 500 (x100)."""
    husky.set_wheel_speeds(2.0, -1.2)
    assert wait_until(lambda: len(speed_frames(mcu)) >= 2)
    frame = speed_frames(mcu)[-1]
    raw = frame.encode()
    assert raw == hand_frame(0x0200, struct.pack("<hhhh", 33, -20, 500, 500), frame.timestamp)
    assert len(raw) == 22 and raw[1] == 19 and raw[2] == 0xEC


def test_feedback_is_in_rad_per_s_with_accumulated_angles(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """Encoder speeds / r give the wheel speeds and travel / r the wheel angles from 0."""
    pump_for(husky, 0.1)
    fb0 = husky.read_wheel_speeds()
    assert fb0 is not None and fb0.left_pos is not None
    pump_for(husky, 0.8, cmd=(3.0, 1.5))
    fb = husky.read_wheel_speeds()
    assert fb is not None and fb.left_pos is not None and fb.right_pos is not None
    vl, vr = mcu.wheel_speeds()
    assert fb.left == pytest.approx(vl / R, abs=0.05)
    assert fb.right == pytest.approx(vr / R, abs=0.05)
    assert fb.left == pytest.approx(3.0, abs=0.08)  # command quantized to 1 cm/s
    assert fb.right_pos / fb.left_pos == pytest.approx(0.5, abs=0.05)
    pump_for(husky, 0.5, cmd=(0.0, 0.0))  # at rest, the angles are the travels / r exactly
    fb = husky.read_wheel_speeds()
    assert fb is not None and fb.left_pos is not None and fb.right_pos is not None
    tl, tr = mcu.travels()
    assert fb.left_pos == pytest.approx(tl / R, abs=0.002 / R)  # 1 mm resolution
    assert fb.right_pos == pytest.approx(tr / R, abs=0.002 / R)


def test_bad_bytes_are_skipped_and_counted(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """CRC errors, truncated frames and garbage from the MCU are counted; feedback continues."""
    pump_for(husky, 0.1, cmd=(1.0, 1.0))
    mcu.corrupt_crc(3)
    mcu.truncate_next(2)
    mcu.send_garbage(b"\x00\x01\x02\xaa\x07")
    pump_for(husky, 0.4, cmd=(1.0, 1.0))
    st = husky.status()
    assert st.fault is None
    assert st.counters["crc_errors"] >= 1
    assert st.counters["truncated"] >= 1
    assert st.counters["garbage_bytes"] >= 5
    assert st.counters["crc_errors"] + st.counters["truncated"] >= 3  # a frame may get both
    fb = husky.read_wheel_speeds()
    assert fb is not None and fb.left == pytest.approx(1.0, abs=0.1)


def test_unacknowledged_command_is_resent_identically(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """A command whose ack is lost is resent after ack_timeout_ms, byte for byte."""
    pump_for(husky, 0.05)
    mcu.drop_acks(1)
    husky.set_wheel_speeds(2.0, 2.0)
    pump_for(husky, 0.3)  # no newer command: the backend must resend on its own
    frames = [f for f in speed_frames(mcu) if f.payload[:2] == struct.pack("<h", 33)]
    assert len(frames) == 2 and frames[0] == frames[1]
    st = husky.status()
    assert st.counters["resends"] >= 1 and st.fault is None


def test_mute_mcu_faults_the_backend(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """No acknowledgment within ack_timeout_ms x (retries + 1) latches a fault.

    Both the speed command (0x0200) and the safety status request (0x4010) go unacknowledged;
    which one runs out of resends first depends on the scheduling (a loaded machine reported
    0x4010 first), and either latches the fault.
    """
    mcu.drop_acks(10_000)
    pump_for(husky, 0.6, cmd=(1.0, 1.0))
    fault = husky.status().fault
    assert fault is not None
    assert "did not acknowledge 0x0200" in fault or "did not acknowledge 0x4010" in fault, fault


def test_silent_mcu_faults_stops_and_clears_only_when_back(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """Silence -> fault; while faulted only zero speeds are sent; clear_fault needs the MCU."""
    pump_for(husky, 0.2, cmd=(2.0, 2.0))
    mcu.set_silent(True)
    deadline = time.monotonic() + 3.0
    while husky.status().fault is None and time.monotonic() < deadline:
        pump_for(husky, 0.02, cmd=(2.0, 2.0))
    fault = husky.status().fault
    assert fault is not None and ("feedback" in fault or "acknowledge" in fault)
    n = len(speed_frames(mcu))
    pump_for(husky, 0.2, cmd=(2.0, 2.0))
    after = speed_frames(mcu)[n:]
    assert after and all(f.payload[:4] == b"\x00\x00\x00\x00" for f in after)
    assert husky.clear_fault() is False
    mcu.set_silent(False)
    assert husky.clear_fault() is True
    assert husky.status().fault is None
    pump_for(husky, 0.1, cmd=(2.0, 2.0))
    assert speed_frames(mcu)[-1].payload[:2] == struct.pack("<h", 33)


def test_mcu_reset_is_resubscribed(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """Subscriptions lost at the MCU (e.g. a reset) are requested again, before any fault."""
    pump_for(husky, 0.2)  # the subscriptions in place and streaming
    subs = {0x8200: 50.0, 0x8800: 50.0, 0x8010: 10.0}
    assert mcu.subscriptions() == subs
    with mcu._lock:  # the MCU forgets its subscriptions, as after a power cycle
        mcu._subs.clear()
    pump_for(husky, 0.5)
    assert mcu.subscriptions() == subs
    st = husky.status()
    assert st.counters["resubscribes"] >= 3 and st.fault is None


def test_close_unsubscribes_and_zeroes() -> None:
    """close() sends zero speeds and unsubscribes (frequency 0xFFFF); close twice is safe."""
    b = HuskyBackend(CFG, 0, simulate=True)
    b.open()
    b.set_wheel_speeds(1.0, 1.0)
    mcu = b.sim_mcu
    assert mcu is not None
    received = mcu.received
    b.close()
    b.close()
    kinds = [(f.type, f.payload) for f in received]
    assert (0x4200, b"\xff\xff") in kinds and (0x4800, b"\xff\xff") in kinds
    last_speed = [p for t, p in kinds if t == 0x0200][-1]
    assert last_speed[:4] == b"\x00\x00\x00\x00"


def test_open_fails_clearly_on_a_missing_port() -> None:
    """A port that does not exist is a DriverError naming it; nothing is left open."""
    b = HuskyBackend(CFG, 0, port="/dev/does-not-exist-fleetd")
    with pytest.raises(DriverError, match="does-not-exist-fleetd"):
        b.open()
    b.close()


def test_open_fails_clearly_when_nothing_answers() -> None:
    """A port where no MCU answers is a DriverError after the acknowledgment timeouts."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        b = HuskyBackend(CFG, 0, port=os.ttyname(slave))
        with pytest.raises(DriverError, match="no answer from the Husky MCU"):
            b.open()
        b.close()
        sent = hz.FrameParser().feed(os.read(master, 4096))
        assert {f.type for f in sent} >= {0x4200, 0x4800, 0x0200}
    finally:
        os.close(master)
        os.close(slave)


def test_refused_subscription_fails_open() -> None:
    """A subscription the MCU refuses (frequency too high) is a DriverError with the reason."""
    cfg = make_config(serial={"feedback_hz": 5000})
    b = HuskyBackend(cfg, 0, simulate=True)
    with pytest.raises(DriverError, match="frequency too high"):
        b.open()
    b.close()


def test_settings_merge_robot_entry_and_options() -> None:
    """robots[i].serial overrides the fleet's serial section; the port option overrides both."""
    data = yaml.safe_load(SQUARE4.read_text())
    data["serial"] = {"port": "/dev/ttyUSB0", "retries": 5, "feedback_hz": 20}
    data["robots"][1]["serial"] = {"port": "/dev/ttyUSB7", "feedback_hz": 40}
    cfg = parse_config(data)
    b0 = HuskyBackend(cfg, 0)
    b1 = HuskyBackend(cfg, 1)
    b1o = HuskyBackend(cfg, 1, port="/dev/ttyACM3")
    assert (b0.settings.port, b0.settings.retries, b0.settings.feedback_hz) == (
        "/dev/ttyUSB0",
        5,
        20,
    )
    assert (b1.settings.port, b1.settings.retries, b1.settings.feedback_hz) == (
        "/dev/ttyUSB7",
        5,
        40,
    )
    assert b1o.settings.port == "/dev/ttyACM3"
    with pytest.raises(ConfigError, match=r"serial\.port"):
        HuskyBackend(cfg, 0, port=123)


# --- through the driver and Zenoh -------------------------------------------------------------


class Collector:
    def __init__(self, session: zenoh.Session, key: str, model: Any) -> None:
        self.msgs: list[Any] = []
        self._sub = session.declare_subscriber(key, self._on)
        self.model = model

    def _on(self, sample: zenoh.Sample) -> None:
        self.msgs.append(parse(self.model, sample.payload.to_bytes()))


def test_zenoh_cmd_comes_out_as_frames_and_feedback_as_wheels() -> None:
    """A Zenoh cmd becomes exact 0x0200 frames; feedback comes back as wheels and a pose."""
    port = free_port()
    with router(port):
        s = zenoh.open(client_conf(port))
        op = zenoh.open(client_conf(port))
        try:
            backend = HuskyBackend(CFG, 0, simulate=True)
            driver = Driver(CFG, "r1", backend, s)
            wheels = Collector(op, KEYS.wheels("r1"), WheelsMsg)
            poses = Collector(op, KEYS.pose("r1"), PoseMsg)
            th = threading.Thread(target=driver.run, daemon=True)
            th.start()
            try:
                v, om = 0.3, 0.2
                for seq in range(40):
                    msg = {
                        "t": time.time(),
                        "seq": seq,
                        "v": v,
                        "omega": om,
                        "left": 0.0,
                        "right": 0.0,
                    }
                    op.put(KEYS.cmd("r1"), json.dumps(msg).encode())
                    time.sleep(0.025)
                # eq. 21 then x r: v -/+ b omega / 2 = 0.2445 / 0.3555 m/s -> 24 / 36 (x100)
                frames = speed_frames(backend.sim_mcu)
                moving = [f for f in frames if f.payload != struct.pack("<hhhh", 0, 0, 500, 500)]
                assert moving
                for f in moving:
                    assert f.encode() == hand_frame(
                        0x0200, struct.pack("<hhhh", 24, 36, 500, 500), f.timestamp
                    )
                assert wait_until(lambda: any(m.left > 1.0 for m in wheels.msgs))
                last = wheels.msgs[-1]
                assert last.left == pytest.approx(0.24 / R, abs=0.05)
                assert last.right == pytest.approx(0.36 / R, abs=0.05)
                assert len(poses.msgs) > 5
                x0, y0 = poses.msgs[0].x, poses.msgs[0].y
                moved = math.hypot(poses.msgs[-1].x - x0, poses.msgs[-1].y - y0)
                assert moved > 0.1
                assert poses.msgs[0].x == pytest.approx(CFG.robots[0].start.x, abs=0.05)
            finally:
                driver.stop()
                th.join(5.0)
            assert not th.is_alive()
            assert backend.sim_mcu is not None and backend.sim_mcu._thread is None
        finally:
            op.close()
            s.close()


def test_dither_spreads_the_rounding_over_frames() -> None:
    """serial.dither: frames alternate so their mean is the asked speed; a stop is exact 0."""
    with HuskyMcu() as mcu:
        b = HuskyBackend(make_config(serial={"dither": True}), 0, port=mcu.port)
        b.open()
        try:
            for _ in range(40):  # 1.5 rad/s x 0.165 m = 0.2475 m/s: 24.75 cm/s
                b.set_wheel_speeds(1.5, -1.5)
            b.set_wheel_speeds(0.0, 0.0)
            assert wait_until(lambda: len(speed_frames(mcu)) >= 42)
        finally:
            b.close()
        frames = speed_frames(mcu)[1:41]
        lefts = [struct.unpack_from("<h", f.payload)[0] for f in frames]
        rights = [struct.unpack_from("<h", f.payload, 2)[0] for f in frames]
        assert set(lefts) == {24, 25} and set(rights) == {-24, -25}
        assert sum(lefts) / 40 == pytest.approx(24.75, abs=0.05)
        assert sum(rights) / 40 == pytest.approx(-24.75, abs=0.05)
        assert speed_frames(mcu)[41].payload[:4] == b"\x00\x00\x00\x00"


def test_without_dither_each_frame_is_the_rounded_speed(husky: HuskyBackend, mcu: HuskyMcu) -> None:
    """By default every frame carries round(omega r x 100), the same each time."""
    for _ in range(10):
        husky.set_wheel_speeds(1.5, -1.5)
    assert wait_until(lambda: len(speed_frames(mcu)) >= 11)
    assert {f.payload for f in speed_frames(mcu)[1:11]} == {struct.pack("<hhhh", 25, -25, 500, 500)}


# --- issue 11, point 4: NACKed speed commands, the MCU's own e-stop and timeout -------------
def settle(backend: HuskyBackend) -> None:
    """Pump until every frame sent so far (open()'s zero speed) is acknowledged."""
    assert wait_until(lambda: (backend.step(0.0), not backend._pending)[1])


def test_a_speed_command_refused_after_the_retries_is_a_latched_fault(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """NACK of 0x0200 on every try (1 + retries 3): latched fault; then only zeros; clearable."""
    settle(husky)
    mcu.nack_speeds(4)
    husky.set_wheel_speeds(2.0, 2.0)
    pump_for(husky, 0.3)
    st = husky.status()
    assert st.fault is not None
    assert "refused the speed command 0x0200 after 3 resends: value out of range" in st.fault
    assert st.counters["speed_nacks"] == 4
    husky.set_wheel_speeds(2.0, 2.0)
    pump_for(husky, 0.1)
    assert speed_frames(mcu)[-1].payload[:4] == b"\x00\x00\x00\x00"
    assert mcu.targets() == (0.0, 0.0)
    assert husky.clear_fault()
    husky.set_wheel_speeds(2.0, 2.0)
    assert wait_until(lambda: mcu.targets() == (0.33, 0.33))


def test_a_speed_command_refused_once_is_resent_not_a_fault(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """One NACK of 0x0200: the same frame is resent and accepted; no fault."""
    settle(husky)
    mcu.nack_speeds(1)
    husky.set_wheel_speeds(2.0, 2.0)
    pump_for(husky, 0.2)
    st = husky.status()
    assert st.fault is None and st.counters["speed_nacks"] == 1 and st.counters["resends"] >= 1
    assert mcu.targets() == (0.33, 0.33)


def test_the_mcu_estop_is_reported_as_the_backends_estop(
    husky: HuskyBackend, mcu: HuskyMcu
) -> None:
    """E-stop pressed on the robot: status().estop names it, wheels stop; released: None."""
    pump_for(husky, 0.2, (2.0, 2.0))
    assert husky.status().estop is None
    assert mcu.wheel_speeds()[0] > 0.2
    mcu.press_estop()
    assert wait_until(lambda: (husky.step(0.0), husky.status().estop)[1] is not None)
    assert husky.status().estop == "Husky MCU: emergency stop (flags 0x0008)"
    pump_for(husky, 0.3, (2.0, 2.0))
    assert mcu.wheel_speeds() == pytest.approx((0.0, 0.0), abs=0.01)
    assert husky.status().fault is None  # an e-stop is not a fault: releasing it is enough
    mcu.release_estop()
    assert wait_until(lambda: (husky.step(0.0), husky.status().estop)[1] is None)


def test_the_mcu_command_timeout_is_a_standing_warning() -> None:
    """No speed command for the MCU's timeout: flag 0x0001 -> warning; commands clear it."""
    with HuskyMcu(command_timeout=0.2) as mcu:
        b = HuskyBackend(CFG, 0, port=mcu.port)
        b.open()
        try:
            pump_for(b, 0.5)  # the driver sends nothing (as if its loop were stuck)
            assert any("command timeout (flags 0x0001)" in w for w in b.status().warnings)
            pump_for(b, 0.3, (0.0, 0.0))
            assert b.status().warnings == []
        finally:
            b.close()


def test_zero_sends_an_acknowledged_zero_speed(mcu: HuskyMcu) -> None:
    """zero() (fleet-driver --zero): a zero speed frame, acknowledged; the port is released."""
    summary = HuskyBackend(CFG, 0, port=mcu.port).zero()
    assert summary == f"Husky MCU on {mcu.port}: zero speed acknowledged"
    assert speed_frames(mcu)[-1].payload[:4] == b"\x00\x00\x00\x00"


def test_zero_without_an_mcu_is_a_clear_error() -> None:
    """zero() on a port where nothing answers: DriverError naming the port."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        port = os.ttyname(slave)
        with pytest.raises(DriverError, match=f"{port} did not acknowledge the zero speed"):
            HuskyBackend(CFG, 0, port=port).zero()
    finally:
        os.close(master)
        os.close(slave)


def test_the_mcu_estop_reaches_the_drivers_state_over_zenoh() -> None:
    """Through a Driver: the MCU's e-stop is state.hardware_estop; released, it clears."""
    port = free_port()
    with router(port):
        s = zenoh.open(client_conf(port))
        op = zenoh.open(client_conf(port))
        try:
            backend = HuskyBackend(CFG, 0, simulate=True)
            driver = Driver(CFG, "r1", backend, s)
            states = Collector(op, KEYS.state("r1"), DriverStateMsg)
            th = threading.Thread(target=driver.run, daemon=True)
            th.start()
            try:
                assert backend.sim_mcu is not None
                assert wait_until(lambda: bool(states.msgs), 10.0)
                assert states.msgs[-1].hardware_estop is None
                backend.sim_mcu.press_estop()
                want = "Husky MCU: emergency stop (flags 0x0008)"
                assert wait_until(lambda: states.msgs[-1].hardware_estop == want, 10.0)
                backend.sim_mcu.release_estop()
                assert wait_until(lambda: states.msgs[-1].hardware_estop is None, 10.0)
            finally:
                driver.stop()
                th.join(5.0)
            assert not th.is_alive()
        finally:
            op.close()
            s.close()
