"""Fixtures of the hardware tests: which bus / port / config, from environment variables.

Nothing here runs unless a device is configured; every test is skipped with the reason:

- ``FLEETD_HW_CONFIG``: the fleet config (YAML) of the robot under test (required);
- ``FLEETD_HW_ROBOT``: its robot id (default: the config's first robot);
- ``FLEETD_HW_CAN``: ``interface:channel`` of the drives' bus, e.g. ``socketcan:can0``;
- ``FLEETD_HW_SERIAL``: the Husky MCU's port, e.g. ``/dev/ttyUSB0``;
- ``FLEETD_HW_MOVE=1``: the wheels may turn (robot on blocks, wheels off the ground);
- ``FLEETD_HW_ESTOP=1``: an operator stands at the robot to press and release its e-stop.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from fleetd.config import FleetConfig, load_config

HOW = (
    "set FLEETD_HW_CONFIG=fleet.yaml and FLEETD_HW_CAN=socketcan:can0 and/or "
    "FLEETD_HW_SERIAL=/dev/ttyUSB0 (docs/hardware.md)"
)


@dataclass(frozen=True)
class Rig:
    """The robot under test: config path, parsed config, robot id and index."""

    path: Path
    config: FleetConfig
    robot: str
    index: int


@pytest.fixture(scope="session")
def rig() -> Rig:
    """The configured robot, or skip."""
    path = os.environ.get("FLEETD_HW_CONFIG")
    if not path:
        pytest.skip(f"no hardware configured: {HOW}")
    config = load_config(path)
    robot = os.environ.get("FLEETD_HW_ROBOT") or config.robots[0].id
    return Rig(Path(path), config, robot, config.index_of(robot))


@pytest.fixture(scope="session")
def can_bus() -> tuple[str, str]:
    """``(interface, channel)`` of the CAN bus, or skip."""
    spec = os.environ.get("FLEETD_HW_CAN")
    if not spec:
        pytest.skip(f"no CAN bus configured (FLEETD_HW_CAN unset): {HOW}")
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        pytest.fail(f"FLEETD_HW_CAN must be interface:channel, e.g. socketcan:can0, got {spec!r}")
    return interface, channel


@pytest.fixture(scope="session")
def serial_port() -> str:
    """The Husky MCU's serial port, or skip."""
    port = os.environ.get("FLEETD_HW_SERIAL")
    if not port:
        pytest.skip(f"no serial port configured (FLEETD_HW_SERIAL unset): {HOW}")
    return port


@pytest.fixture(scope="session")
def may_move() -> None:
    """Skip unless the wheels may turn (FLEETD_HW_MOVE=1, wheels off the ground)."""
    if os.environ.get("FLEETD_HW_MOVE") != "1":
        pytest.skip("the wheels would turn: put the robot on blocks and set FLEETD_HW_MOVE=1")


@pytest.fixture(scope="session")
def operator() -> None:
    """Skip unless an operator presses the e-stop on request (FLEETD_HW_ESTOP=1)."""
    if os.environ.get("FLEETD_HW_ESTOP") != "1":
        pytest.skip("needs an operator at the robot's e-stop: set FLEETD_HW_ESTOP=1")
