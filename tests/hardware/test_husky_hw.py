"""The bring-up checks of docs/hardware.md on a real Husky A200 MCU over its serial port.

Run: ``FLEETD_HW_CONFIG=fleet.yaml FLEETD_HW_SERIAL=/dev/ttyUSB0 pytest -m hardware -s
tests/hardware/test_husky_hw.py`` (``FLEETD_HW_MOVE=1``: robot on blocks, the wheels turn;
``FLEETD_HW_ESTOP=1``: an operator presses and releases the e-stop when asked).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from drivers.backends import horizon as hz
from drivers.backends.husky import HuskyBackend
from tests.hardware.conftest import Rig

pytestmark = pytest.mark.hardware
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]
HUSKY_STOP_S = float(os.environ.get("FLEETD_HW_HUSKY_STOP_S", "2.0"))
"""How soon the MCU must stop the wheels by itself after the driver is killed [s]."""


def pump(b: HuskyBackend, seconds: float, cmd: tuple[float, float] | None = None) -> float:
    """Run the backend like the driver; return the largest wheel speed seen [rad/s]."""
    worst = 0.0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        b.step(time.monotonic())
        if cmd is not None:
            b.set_wheel_speeds(*cmd)
        fb = b.read_wheel_speeds()
        if fb is not None:
            worst = max(worst, abs(fb.left), abs(fb.right))
        time.sleep(0.02)
    return worst


def test_mcu_answers_streams_and_reports_its_safety_system(rig: Rig, serial_port: str) -> None:
    """open(), wheel feedback, the safety status known (no 'unknown' warning), no e-stop."""
    b = HuskyBackend(rig.config, rig.index, port=serial_port)
    try:
        b.open()
        pump(b, 1.0, (0.0, 0.0))
        st = b.status()
        assert st.fault is None
        assert b.read_wheel_speeds() is not None
        assert not any("unknown" in w for w in st.warnings), st.warnings
        assert st.estop is None, f"release the robot's e-stop first: {st.estop}"
    finally:
        b.close()


def test_zero_speed_holds_the_wheels(rig: Rig, serial_port: str) -> None:
    """Commanded 0 for 2 s: the wheels stay still."""
    b = HuskyBackend(rig.config, rig.index, port=serial_port)
    try:
        b.open()
        assert pump(b, 2.0, (0.0, 0.0)) < 0.05
        assert b.status().fault is None
    finally:
        b.close()


def test_the_robots_estop_shows_as_hardware_estop(
    rig: Rig, serial_port: str, operator: None
) -> None:
    """Press the e-stop when asked: status().estop names it; release: None again."""
    b = HuskyBackend(rig.config, rig.index, port=serial_port)
    try:
        b.open()
        print("\n>>> press the Husky's e-stop now (60 s)", file=sys.stderr)
        deadline = time.monotonic() + 60.0
        while b.status().estop is None and time.monotonic() < deadline:
            pump(b, 0.1, (0.0, 0.0))
        estop = b.status().estop
        assert estop is not None and "emergency stop" in estop
        print(f">>> seen: {estop}; now release it (60 s)", file=sys.stderr)
        deadline = time.monotonic() + 60.0
        while b.status().estop is not None and time.monotonic() < deadline:
            pump(b, 0.1, (0.0, 0.0))
        assert b.status().estop is None
    finally:
        b.close()


def test_kill_9_of_the_driver_the_mcu_stops_by_itself(
    rig: Rig, serial_port: str, may_move: None
) -> None:
    """SIGKILL mid-motion: the MCU's own command timeout stops the wheels.

    Watching only (subscriptions, no speed command): the wheels reach ~0 within
    FLEETD_HW_HUSKY_STOP_S; prints the measured time and the safety flags seen.
    """
    speed = 0.2 * rig.config.robot_params(rig.index).wheel_speed_max
    proc = subprocess.Popen(
        [
            sys.executable,
            *("-m", "tests.hardware.spin", "--config", str(rig.path), "--robot", rig.robot),
            *("--backend", "serial", "--speed", str(speed), "--port", serial_port),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    stopped = None
    flags = 0
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "spinning"
        time.sleep(1.0)
        proc.kill()
        proc.wait()
        killed = time.monotonic()
        parser = hz.FrameParser()
        with serial.Serial(
            serial_port, rig.config.serial.baud if rig.config.serial else 115200, timeout=0.01
        ) as port:
            for req, hz_ in ((hz.REQUEST_ENCODER, 50), (hz.REQUEST_SAFETY_SYSTEM, 10)):
                port.write(hz.encode_frame(req, hz.request_payload(hz_), 0))
            while time.monotonic() - killed < HUSKY_STOP_S + 3.0 and stopped is None:
                for frame in parser.feed(port.read(256)):
                    if frame.type == hz.DATA_SAFETY_SYSTEM:
                        flags |= hz.parse_safety(frame.payload)
                    elif frame.type == hz.DATA_ENCODER:
                        enc = hz.parse_encoders(frame.payload)
                        if max(abs(v) for v in enc.speeds[:2]) < 0.02:
                            stopped = time.monotonic() - killed
    finally:
        proc.kill()
        proc.wait()
        HuskyBackend(rig.config, rig.index, port=serial_port).zero()
    print(
        f"MCU stopped the wheels {stopped} s after the kill; safety flags seen: "
        f"{hz.safety_reason(flags)}"
    )
    assert stopped is not None and stopped <= HUSKY_STOP_S


def test_fleet_driver_zero_is_acknowledged(rig: Rig, serial_port: str) -> None:
    """fleet-driver --zero: exit 0, the MCU acknowledged the zero speed."""
    proc = subprocess.run(
        [
            str(BIN / "fleet-driver"),
            *("--config", str(rig.path), "--robot", rig.robot, "--backend", "serial"),
            *("--port", serial_port, "--zero"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "zero speed acknowledged" in proc.stdout
