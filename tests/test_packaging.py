"""Packaging: the systemd units, the Dockerfile and the pinned dependencies, checked by reading."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from drivers.cli import build_parser as driver_parser
from fleetd.cli import build_parser as fleetd_parser

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "config" / "systemd"
VENV_BIN = ROOT / ".venv" / "bin"


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd unit as {section: {key: [values, in order]}} (keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in path.read_text().splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path.name}: key outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not a key=value line: {line!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def seconds(value: str) -> float:
    """A systemd time span ("2s", "500ms", "1min 30s", "3") in [s]."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "m": 60.0, "h": 3600.0}
    total = 0.0
    parts = re.findall(r"([\d.]+)\s*([a-z]*)", value)
    assert parts, f"not a time span: {value!r}"
    for num, unit in parts:
        total += float(num) * units[unit or "s"]
    return total


def console_scripts() -> dict[str, str]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return dict(data["project"]["scripts"])


def exec_argv(
    unit: dict[str, dict[str, list[str]]], instance: str = "r1", extra: str = ""
) -> list[str]:
    """ExecStart's argv, its ``$..._ARGS`` variable (empty by default) replaced by ``extra``."""
    (cmd,) = unit["Service"]["ExecStart"]
    cmd = re.sub(r"\$[A-Z_]+_ARGS\b", extra, cmd.replace("%i", instance))
    return shlex.split(cmd)


def one(unit: dict[str, dict[str, list[str]]], section: str, key: str) -> str:
    values = unit[section].get(key, [])
    assert len(values) == 1, f"[{section}] {key} must be set once, got {values}"
    return values[0]


@pytest.fixture(scope="module")
def units() -> dict[str, dict[str, dict[str, list[str]]]]:
    names = ["fleet-router.service", "fleetd.service", "fleet-driver@.service"]
    return {n: parse_unit(UNITS / n) for n in names}


def test_every_unit_restarts_on_failure_and_runs_a_console_script(units):
    """Each unit restarts on failure, runs unprivileged, and execs an installed console script."""
    scripts = console_scripts()
    for name, unit in units.items():
        assert one(unit, "Service", "Restart") == "on-failure", name
        assert one(unit, "Service", "User") == "fleetd", name
        argv = exec_argv(unit)
        exe = Path(argv[0])
        assert exe.is_absolute(), f"{name}: ExecStart must be an absolute path"
        assert exe.name in scripts, f"{name}: {exe.name} is not a console script of pyproject"
        assert (VENV_BIN / exe.name).exists(), f"{exe.name} is not installed in the venv"
        cfg = argv[argv.index("--config") + 1]
        assert cfg.startswith("/etc/fleetd/"), f"{name}: config must live under /etc/fleetd/"
        assert "multi-user.target" in one(unit, "Install", "WantedBy")


def test_fleetd_unit_is_notify_with_a_watchdog(units):
    """fleetd.service is Type=notify with a positive WatchdogSec, after and wanting the router."""
    unit = units["fleetd.service"]
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") in ("main", "all")
    wd = seconds(one(unit, "Service", "WatchdogSec"))
    assert 0.5 <= wd <= 30.0, f"WatchdogSec {wd} s"
    for key in ("After", "Wants"):
        assert "fleet-router.service" in one(unit, "Unit", key).split(), key
    argv = exec_argv(unit)
    assert argv[1] == "run"
    args = fleetd_parser().parse_args(argv[1:])  # the real CLI accepts the unit's arguments
    assert args.command == "run" and args.config == "/etc/fleetd/fleet.yaml"
    env = " ".join(unit["Service"].get("Environment", []))
    assert "OPENBLAS_NUM_THREADS=1" in env


def test_router_and_driver_template_arguments_parse(units):
    """The router and the driver template (instance = robot id) pass their real CLI parsers."""
    router = exec_argv(units["fleet-router.service"])
    args = fleetd_parser().parse_args(router[1:])
    assert args.command == "router"
    driver_unit = units["fleet-driver@.service"]
    (cmd,) = driver_unit["Service"]["ExecStart"]
    assert "--robot %i" in cmd, "the template's instance must be the robot id"
    for key in ("After", "Wants"):
        assert "fleet-router.service" in one(driver_unit, "Unit", key).split(), key
    args = driver_parser().parse_args(exec_argv(driver_unit, "r7")[1:])
    assert args.robot == "r7" and args.config == "/etc/fleetd/fleet.yaml"


def test_units_take_extra_arguments_from_their_args_variable(units):
    """Each unit's ``$..._ARGS`` (empty by default) carries e.g. ``--zenoh-config`` to its CLI."""
    z = "/etc/fleetd/zenoh/client.json5"
    for name, parser in (
        ("fleet-router.service", fleetd_parser),
        ("fleetd.service", fleetd_parser),
        ("fleet-driver@.service", driver_parser),
    ):
        unit = units[name]
        (cmd,) = unit["Service"]["ExecStart"]
        var = re.search(r"\$([A-Z_]+_ARGS)\b", cmd)
        assert var, f"{name}: no $..._ARGS in ExecStart"
        env = " ".join(unit["Service"].get("Environment", [])).split()
        assert f"{var.group(1)}=" in env, f"{name}: {var.group(1)} must default to empty"
        args = parser().parse_args(exec_argv(unit, "r1", f"--zenoh-config {z}")[1:])
        assert args.zenoh_config == z, name


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verify_is_clean(tmp_path):
    """systemd-analyze verify finds nothing to complain about (paths pointed at the venv)."""
    for src in UNITS.glob("*.service"):
        text = src.read_text().replace("/opt/fleetd/venv/bin/", f"{VENV_BIN}/")
        (tmp_path / src.name).write_text(text)
    names = sorted(p.name for p in tmp_path.glob("*.service"))
    assert names == ["fleet-driver@.service", "fleet-router.service", "fleetd.service"]
    proc = subprocess.run(
        ["systemd-analyze", "verify", *(f"./{n}" for n in names)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr


def dockerfile() -> list[tuple[str, str]]:
    """Dockerfile instructions as (INSTRUCTION, arguments), continuation lines joined."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in (ROOT / "Dockerfile").read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        line = pending + line
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        instr, _, rest = line.partition(" ")
        out.append((instr.upper(), rest.strip()))
    return out


def test_dockerfile_installs_the_package_and_runs_fleetd_run():
    """Slim Python base, pip install of the package, non-root user, ENTRYPOINT fleetd + run."""
    instrs = dockerfile()
    assert instrs[0] == ("FROM", "python:3.11-slim")
    runs = [a for i, a in instrs if i == "RUN"]
    assert any(re.search(r"pip install .*\"\.\[can,serial,ros2,view\]\"", r) for r in runs)
    users = [a for i, a in instrs if i == "USER"]
    assert users and users[-1] not in ("root", "0")
    entry = [json.loads(a) for i, a in instrs if i == "ENTRYPOINT"]
    cmd = [json.loads(a) for i, a in instrs if i == "CMD"]
    assert entry == [["fleetd"]]
    assert cmd == [["run", "--config", "/etc/fleetd/fleet.yaml"]]
    assert entry[0][0] in console_scripts()
    args = fleetd_parser().parse_args(cmd[0])
    assert args.command == "run"
    # Every COPY source exists in the repository (else the build fails).
    for i, a in instrs:
        if i == "COPY":
            *srcs, _dest = a.split()
            for s in srcs:
                assert (ROOT / s).exists(), f"COPY source {s} is missing"
    # The config the image runs exists at the path CMD names.
    copies = [a.split() for i, a in instrs if i == "COPY"]
    assert any(c[-1] == "/etc/fleetd/fleet.yaml" for c in copies)


def test_constraints_agree_with_pyproject_pins():
    """constraints.txt pins the same versions as pyproject's runtime and hardware dependencies."""
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    deps = list(data["project"]["dependencies"])
    for extra in ("can", "serial", "ros2", "view"):
        deps += data["project"]["optional-dependencies"][extra]
    pins: dict[str, str] = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, ver = line.partition("==")
            assert ver, f"constraints.txt: {line!r} is not pinned with =="
            pins[re.sub(r"[-_.]+", "-", name).lower()] = ver
    for dep in deps:
        name, sep, ver = dep.partition("==")
        assert sep, f"pyproject dependency {dep!r} is not pinned"
        key = re.sub(r"[-_.]+", "-", name.split("[")[0]).lower()
        assert pins.get(key) == ver, f"{key}: pyproject {ver}, constraints {pins.get(key)}"


def test_driver_unit_zeroes_the_wheels_after_the_driver_is_gone(units):
    """fleet-driver@: ExecStopPost= runs the same fleet-driver with --zero (parsed by its CLI)."""
    unit = units["fleet-driver@.service"]
    (start,) = unit["Service"]["ExecStart"]
    (post,) = unit["Service"]["ExecStopPost"]
    assert post == f"{start} --zero", "the zeroing must address the same robot, backend and args"
    argv = shlex.split(re.sub(r"\$[A-Z_]+_ARGS\b", "--backend can", post.replace("%i", "r3")))
    assert Path(argv[0]).is_absolute() and Path(argv[0]).name == "fleet-driver"
    args = driver_parser().parse_args(argv[1:])
    assert args.zero and args.robot == "r3" and args.backend == "can"
    # a "-" prefix would hide a failed zeroing from systemctl status: it must not be there
    assert not post.startswith(("-", "@", "+", "!"))


def test_the_compiled_tick_has_a_writable_cache_under_systemd_and_docker(units):
    """The cache of numba (fleetd/control/compiled.py) lives where the daemon's user may write."""
    unit = units["fleetd.service"]
    cache = one(unit, "Service", "CacheDirectory")
    env = " ".join(unit["Service"].get("Environment", []))
    found = re.search(r"NUMBA_CACHE_DIR=(\S+)", env)
    assert found and found.group(1).startswith(f"/var/cache/{cache}/")
    assert seconds(one(unit, "Service", "TimeoutStartSec")) >= 30.0  # a first compile fits
    instrs = dockerfile()
    envs = " ".join(a for i, a in instrs if i == "ENV")
    found = re.search(r"NUMBA_CACHE_DIR=(\S+)", envs)
    assert found
    where = found.group(1)
    runs = [a for i, a in instrs if i == "RUN"]
    assert any(where in r and "-o fleetd" in r for r in runs)  # owned by the runtime user
    last_user = max(k for k, (i, _a) in enumerate(instrs) if i == "USER")
    assert any(
        "import fleetd.control.compiled" in a for i, a in instrs[last_user:] if i == "RUN"
    ), "the image compiles the tick as its runtime user"
