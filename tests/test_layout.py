"""The layout's one-way rule: drivers never load the control core."""

from __future__ import annotations

import subprocess
import sys


def test_drivers_do_not_import_the_control_core() -> None:
    """Importing every driver module loads no ``fleetd.control`` module and no proxsuite."""
    code = (
        "import sys, drivers.cli, drivers.driver, drivers.localization, drivers.backends.fake,"
        " drivers.backends.ros2, drivers.ros2_wire;"
        "bad = sorted(m for m in sys.modules if m.startswith('fleetd.control') or "
        "m == 'proxsuite'); print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "", f"drivers import the control core: {out.stdout.strip()}"
