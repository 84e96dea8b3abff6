"""The bring-up checks of docs/hardware.md on a real CAN bus with real CiA 402 drives.

Run: ``FLEETD_HW_CONFIG=fleet.yaml FLEETD_HW_CAN=socketcan:can0 pytest -m hardware -s
tests/hardware/test_can_hw.py`` (``FLEETD_HW_MOVE=1`` for the tests that turn the wheels:
robot on blocks). Skipped when no bus is configured.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from drivers.backends.cia402 import Cia402Backend
from drivers.devices.cia402_od import State, decode_state
from tests.hardware.conftest import Rig

pytestmark = pytest.mark.hardware
BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[2]


def backend(rig: Rig, can_bus: tuple[str, str]) -> Cia402Backend:
    return Cia402Backend(rig.config, rig.index, interface=can_bus[0], channel=can_bus[1])


def collect(bus: can.BusABC, seconds: float, during: object = None) -> list[can.Message]:
    """Every frame on the bus for ``seconds`` (``during()`` called between reads)."""
    out: list[can.Message] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = bus.recv(timeout=0.01)
        while msg is not None:  # drain what is queued before the next tick
            out.append(msg)
            msg = bus.recv(timeout=0)
        if callable(during):
            during()
    return out


def zero_cli(rig: Rig, can_bus: tuple[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            str(BIN / "fleet-driver"),
            *("--config", str(rig.path), "--robot", rig.robot, "--backend", "can"),
            *("--interface", can_bus[0], "--channel", can_bus[1], "--zero"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_candump_shows_host_heartbeat_drive_heartbeats_and_pdos(
    rig: Rig, can_bus: tuple[str, str]
) -> None:
    """What candump must show: 0x77F [05], 0x70x [05], RPDO 0x20x, TPDO 0x18x / 0x28x."""
    b = backend(rig, can_bus)
    b.open()
    listener = can.Bus(interface=can_bus[0], channel=can_bus[1])  # after the bring-up
    try:
        s = b.settings

        def tick() -> None:
            b.step(time.monotonic())
            b.set_wheel_speeds(0.0, 0.0)

        frames = collect(listener, 2.0, tick)
    finally:
        b.close()
        listener.shutdown()
    by_id: dict[int, list[can.Message]] = {}
    for m in frames:
        by_id.setdefault(m.arbitration_id, []).append(m)
    host = by_id.get(0x700 + s.host_node_id, [])
    assert len(host) >= 0.5 * 2000 / s.host_heartbeat_ms, "host heartbeat missing or too slow"
    assert all(bytes(m.data) == b"\x05" for m in host)
    for node in (s.node_left, s.node_right):
        beats = by_id.get(0x700 + node, [])
        assert beats and all(bytes(m.data) == b"\x05" for m in beats), f"node {node} heartbeat"
        for cob in (0x180 + node, 0x280 + node, 0x200 + node):
            assert by_id.get(cob), f"no frame 0x{cob:03X} in 2 s"


def test_drives_read_back_their_watchdog_and_mode(rig: Rig, can_bus: tuple[str, str]) -> None:
    """0x1016:01, 0x6007 = 3, 0x607F, 0x6061 = 3 as the backend wrote them; no warnings."""
    b = backend(rig, can_bus)
    try:
        b.open()
        s = b.settings
        for wheel in b._wheels:
            sdo = wheel.node.sdo
            entry = struct.unpack("<I", bytes(sdo.upload(0x1016, 1))[:4].ljust(4, b"\0"))[0]
            assert entry == (s.host_node_id << 16) | b.host_timeout_ms, wheel.name
            assert struct.unpack("<h", bytes(sdo.upload(0x6007, 0))[:2])[0] == 3, wheel.name
            assert struct.unpack("<b", bytes(sdo.upload(0x6061, 0))[:1])[0] == 3, wheel.name
        assert b.status().warnings == []
    finally:
        b.close()


def test_zero_speed_holds_the_wheels(rig: Rig, can_bus: tuple[str, str]) -> None:
    """Enabled and commanded 0 for 2 s: the velocity actual stays ~0 (wheels off the ground)."""
    b = backend(rig, can_bus)
    try:
        b.open()
        worst = 0.0
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            b.step(time.monotonic())
            b.set_wheel_speeds(0.0, 0.0)
            fb = b.read_wheel_speeds()
            if fb is not None:
                worst = max(worst, abs(fb.left), abs(fb.right))
            time.sleep(0.02)
        assert b.status().fault is None
        assert worst < 0.05, f"a wheel turned at {worst:.3f} rad/s while commanded 0"
    finally:
        b.close()


def test_kill_9_of_the_driver_lets_the_drives_quick_stop(
    rig: Rig, can_bus: tuple[str, str], may_move: None
) -> None:
    """SIGKILL mid-motion: each drive stops within host_timeout_ms + 100 ms.

    Measured on the bus (kernel time stamps): last host heartbeat -> the first TPDO1 of the
    drive out of OPERATION ENABLED or at velocity 0.
    """
    s = backend(rig, can_bus).settings
    speed = 0.1 * rig.config.robot_params(rig.index).wheel_speed_max
    listener = can.Bus(interface=can_bus[0], channel=can_bus[1])
    proc = subprocess.Popen(
        [
            sys.executable,
            *("-m", "tests.hardware.spin", "--config", str(rig.path), "--robot", rig.robot),
            *("--backend", "can", "--speed", str(speed)),
            *("--interface", can_bus[0], "--channel", can_bus[1]),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "spinning"
        time.sleep(1.0)
        while listener.recv(timeout=0) is not None:
            pass
        proc.kill()
        frames = collect(listener, 2.0)
    finally:
        proc.kill()
        proc.wait()
        listener.shutdown()
        zero = zero_cli(rig, can_bus)
    beats = [m.timestamp for m in frames if m.arbitration_id == 0x700 + s.host_node_id]
    assert beats, "no host heartbeat seen after the kill started (was it already dead?)"
    last = beats[-1]
    for node in (s.node_left, s.node_right):
        stop = None
        for m in frames:
            if m.arbitration_id == 0x180 + node and m.timestamp >= last and len(m.data) >= 6:
                sw, vel = struct.unpack_from("<Hi", bytes(m.data))
                if decode_state(sw) != State.OPERATION_ENABLED or vel == 0:
                    stop = m.timestamp
                    break
        assert stop is not None, f"node {node} did not stop within 2 s of the kill"
        reaction = stop - last
        print(f"node {node}: stopped {1000 * reaction:.0f} ms after the last host heartbeat")
        assert reaction <= s.host_timeout_ms / 1000.0 + 0.1
    assert zero.returncode == 0, zero.stderr


def test_fleet_driver_zero_disables_both_drives(rig: Rig, can_bus: tuple[str, str]) -> None:
    """fleet-driver --zero: exit 0, both drives end SWITCH ON DISABLED."""
    proc = zero_cli(rig, can_bus)
    assert proc.returncode == 0, proc.stderr
    parts = proc.stdout.strip().removeprefix("fleet-driver: --zero: ").split("; ")
    assert len(parts) == 2 and all(p.endswith(State.SWITCH_ON_DISABLED.name) for p in parts)
