"""The bring-up checks of docs/hardware.md on a real CAN bus with real CiA 402 drives.

Run: ``FLEETD_HW_CONFIG=fleet.yaml FLEETD_HW_CAN=socketcan:can0 pytest -m hardware -s
tests/hardware/test_can_hw.py`` (``FLEETD_HW_MOVE=1`` for the tests that turn the wheels:
robot on blocks). Skipped when no bus is configured.
"""

from __future__ import annotations

import itertools
import os
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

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


def spin(rig: Rig, can_bus: tuple[str, str], speed: float, *extra: str) -> subprocess.Popen[str]:
    """``tests/hardware/spin.py`` turning the wheels at ``speed`` [rad/s] (``extra`` options)."""
    return subprocess.Popen(
        [
            sys.executable,
            *("-m", "tests.hardware.spin", "--config", str(rig.path), "--robot", rig.robot),
            *("--backend", "can", "--speed", str(speed), *extra),
            *("--interface", can_bus[0], "--channel", can_bus[1]),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def running_frames(rig: Rig, can_bus: tuple[str, str]) -> tuple[Any, list[can.Message]]:
    """The backend's settings and every frame of 2 s of a started robot commanded zero."""
    b = backend(rig, can_bus)
    b.open()
    listener = can.Bus(interface=can_bus[0], channel=can_bus[1])  # after the bring-up
    try:

        def tick() -> None:
            b.step(time.monotonic())
            b.set_wheel_speeds(0.0, 0.0)

        return b.settings, collect(listener, 2.0, tick)
    finally:
        b.close()
        listener.shutdown()


def test_candump_shows_host_heartbeat_drive_heartbeats_and_pdos(
    rig: Rig, can_bus: tuple[str, str]
) -> None:
    """What candump must show: 0x77F [05], 0x70x [05], RPDO 0x20x, TPDO 0x18x / 0x28x."""
    s, frames = running_frames(rig, can_bus)
    by_id: dict[int, list[can.Message]] = {}
    for m in frames:
        by_id.setdefault(m.arbitration_id, []).append(m)
    host = by_id.get(0x700 + s.host_node_id, [])
    assert len(host) >= 0.5 * 2000 / s.host_heartbeat_ms, "host heartbeat missing or too slow"
    assert all(bytes(m.data) == b"\x05" for m in host)
    for node in (s.node_left, s.node_right):
        # a heartbeat, or (node guarding) a reply to the host's remote frame: toggle bit 7
        beats = [m for m in by_id.get(0x700 + node, []) if not m.is_remote_frame]
        assert beats and all(m.data[0] & 0x7F == 5 for m in beats), f"node {node} heartbeat"
        for cob in (0x180 + node, 0x280 + node, 0x200 + node):
            assert by_id.get(cob), f"no frame 0x{cob:03X} in 2 s"


def test_feedback_comes_at_the_configured_rate(rig: Rig, can_bus: tuple[str, str]) -> None:
    """TPDO1 of each drive: median interval <= 1.5 x the feedback period (10 ms: <= 15 ms)."""
    s, frames = running_frames(rig, can_bus)
    period = s.sync_period_ms or s.pdo_period_ms
    for node in (s.node_left, s.node_right):
        times = [m.timestamp for m in frames if m.arbitration_id == 0x180 + node]
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert len(gaps) > 10, f"node {node}: {len(times)} TPDO1 in 2 s"
        median = statistics.median(gaps)
        print(f"node {node}: TPDO1 every {1000 * median:.1f} ms (median; configured {period} ms)")
        assert median <= 1.5 * period / 1000.0


def test_drives_read_back_their_watchdog_and_mode(rig: Rig, can_bus: tuple[str, str]) -> None:
    """The watchdog armed (0x1016:01, or 0x100C / 0x100D with 0x1017 = 0), 0x6007, 0x6061 = 3.

    Prints the standing notes (the optional objects the drive lacks); none may say that a
    drive runs without a watchdog.
    """
    b = backend(rig, can_bus)
    try:
        b.open()
        s = b.settings
        st = b.status()
        assert st.counters["watchdog_armed"] == 1, st.warnings
        for wheel in b._wheels:
            od = wheel.od
            assert wheel.plan is not None
            print(
                f"{wheel.name}: watchdog {wheel.plan.watchdog.value}, feedback "
                f"{wheel.plan.feedback.value}"
            )
            if wheel.plan.watchdog.value == "heartbeat":
                entry = od.read(0x1016, 1)
                assert entry == (s.host_node_id << 16) | b.host_timeout_ms, wheel.name
            else:
                assert od.read(0x1017) == 0, wheel.name
                assert od.read(0x100C) * od.read(0x100D) <= b.host_timeout_ms, wheel.name
            if od.has(0x6007):
                assert od.read(0x6007) == wheel.plan.abort_option, wheel.name
            assert od.read(0x6061) == 3, wheel.name
        for note in st.warnings:
            print(f"note: {note}")
        assert not [w for w in st.warnings if "no drive watchdog" in w]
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
    proc = spin(rig, can_bus, speed)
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
    check_drives_stop(frames, s)
    assert zero.returncode == 0, zero.stderr


def check_drives_stop(frames: list[can.Message], s: Any) -> None:
    """Each drive stopped within host_timeout_ms + 100 ms of the host's last frame."""
    host = {0x700 + s.host_node_id}
    beats = [
        m.timestamp
        for m in frames
        if m.arbitration_id in host or (m.is_remote_frame and 0x701 <= m.arbitration_id <= 0x77F)
    ]
    assert beats, "no host heartbeat or guarding frame seen (was it already silent?)"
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
        print(f"node {node}: stopped {1000 * reaction:.0f} ms after the host's last frame")
        assert reaction <= s.host_timeout_ms / 1000.0 + 0.1


def test_a_hung_driver_loop_lets_the_drives_stop(
    rig: Rig, can_bus: tuple[str, str], may_move: None
) -> None:
    """A hung loop (process and bus alive): each drive stops within host_timeout_ms + 100 ms.

    Measured from the host's last heartbeat / guarding frame (kernel time stamps).
    """
    s = backend(rig, can_bus).settings
    speed = 0.1 * rig.config.robot_params(rig.index).wheel_speed_max
    listener = can.Bus(interface=can_bus[0], channel=can_bus[1])
    proc = spin(rig, can_bus, speed, "--hang-after", "1.0")
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "spinning"
        while listener.recv(timeout=0) is not None:
            pass
        assert proc.stdout.readline().strip() == "hung"
        frames = collect(listener, 2.0)
        assert proc.poll() is None, "the hung process must stay alive"
    finally:
        proc.kill()
        proc.wait()
        listener.shutdown()
        zero = zero_cli(rig, can_bus)
    check_drives_stop(frames, s)
    assert zero.returncode == 0, zero.stderr


def test_fleet_driver_zero_disables_both_drives(rig: Rig, can_bus: tuple[str, str]) -> None:
    """fleet-driver --zero: exit 0, both drives end SWITCH ON DISABLED."""
    proc = zero_cli(rig, can_bus)
    assert proc.returncode == 0, proc.stderr
    parts = proc.stdout.strip().removeprefix("fleet-driver: --zero: ").split("; ")
    assert len(parts) == 2 and all(p.endswith(State.SWITCH_ON_DISABLED.name) for p in parts)
