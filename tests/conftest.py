"""Shared fixtures: a loopback router on a free port, fleet processes, temporary configs.

Every Zenoh session here has multicast scouting off and uses ``tcp/127.0.0.1:<free port>``
only, so that tests can run side by side.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from hypothesis import settings

import fleetd.control.compiled  # noqa: F401  (loaded, or compiled once, before any fleet process)
from tests.zenoh_util import client_conf, endpoint, free_port, router

ROOT = Path(__file__).resolve().parents[1]
"""The repository root."""
PYTHON = sys.executable
"""The venv's interpreter (the one running pytest)."""
ZENOH_CLI = str(Path(sys.executable).parent / "zenoh")
"""The zenoh-cli executable of the venv."""
SQUARE4 = ROOT / "config" / "square4.yaml"


# CI runs the same examples every time (a failure is reproducible); locally
# HYPOTHESIS_PROFILE=explore draws new ones.
settings.register_profile("ci", derandomize=True)
settings.register_profile("explore", derandomize=False)
HYPOTHESIS_PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
settings.load_profile(HYPOTHESIS_PROFILE)


def examples(explore: int, ci: int) -> int:
    """``max_examples`` of a costly property test: ``ci`` in ``make test``, else ``explore``.

    A test's own ``@settings(max_examples=...)`` wins over the profile, so a property whose
    examples are expensive (a real fleet, a solver) states both numbers: the fixed examples of
    the ``ci`` profile keep ``make test`` short, ``make test-slow`` (the ``explore`` profile)
    draws the full number of new ones.
    """
    return explore if HYPOTHESIS_PROFILE == "explore" else ci


def wait_for(
    predicate: Callable[[], Any], timeout: float = 10.0, interval: float = 0.02, what: str = ""
) -> Any:
    """Poll ``predicate`` until it returns a truthy value (returned) or fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what or predicate}")
        time.sleep(interval)


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Return ``base`` with ``over`` merged in (nested dicts merged, everything else replaced)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def config_data(
    port: int | None = None, overrides: dict[str, Any] | None = None, base: Path = SQUARE4
) -> dict[str, Any]:
    """Load the YAML of ``base`` with ``overrides`` merged and every process pointed at ``port``."""
    data = yaml.safe_load(base.read_text())
    data = deep_merge(data, overrides or {})
    if port is not None:
        ep = endpoint(port)
        zen = dict(data.get("zenoh") or {})
        zen.update({"mode": "client", "connect": [ep], "router_listen": [ep]})
        zen["multicast_scouting"] = False
        data["zenoh"] = zen
    return data


@pytest.fixture
def write_config(tmp_path: Path) -> Callable[..., Path]:
    """``write_config(port=None, overrides=None, base=SQUARE4, name="fleet.yaml") -> Path``.

    Writes a copy of a fleet config to the test's temporary folder, with ``overrides`` merged in
    and, when ``port`` is given, every process pointed at ``tcp/127.0.0.1:<port>``.
    """

    def write(
        port: int | None = None,
        overrides: dict[str, Any] | None = None,
        base: Path = SQUARE4,
        name: str = "fleet.yaml",
    ) -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(config_data(port, overrides, base), sort_keys=False))
        return path

    return write


@dataclass
class Loopback:
    """An in-process router on a free loopback port."""

    port: int
    endpoint: str
    session: zenoh.Session

    def client(self) -> zenoh.Session:
        """Open a client session to this router (the caller closes it)."""
        return zenoh.open(client_conf(self.port))


@pytest.fixture
def loopback() -> Iterator[Loopback]:
    """Run a Zenoh router in this process, listening on ``tcp/127.0.0.1:<free port>``."""
    port = free_port()
    with router(port) as session:
        yield Loopback(port=port, endpoint=endpoint(port), session=session)


@pytest.fixture
def client(loopback: Loopback) -> Iterator[zenoh.Session]:
    """Open a client session connected to :func:`loopback`."""
    s = loopback.client()
    yield s
    s.close()


def child_env(extra: dict[str, str] | None = None, compiled: bool = False) -> dict[str, str]:
    """Return the environment of fleet subprocesses: repo importable, unbuffered, 1 BLAS thread.

    Fleet processes run the generic control path (``FLEETD_JIT=0``) unless ``compiled``: loading
    the compiled S2 tick costs a process about 1.5 s of CPU at start, and the compiled tick is
    checked against the generic one step by step in-process (``tests/test_compiled.py``). The
    tests that run the product exactly as shipped (``fleetd demo``, the bench's end-to-end run)
    keep it.
    """
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env else "")
    env["PYTHONUNBUFFERED"] = "1"
    env["OPENBLAS_NUM_THREADS"] = "1"
    if compiled:
        env.pop("FLEETD_JIT", None)
    else:
        env["FLEETD_JIT"] = "0"
    env.pop("NOTIFY_SOCKET", None)
    env.pop("FLEETD_ZENOH_BATCH", None)  # the fleet's default policy (tests/test_session.py)
    env.update(extra or {})
    return env


@dataclass
class Proc:
    """A fleet process started by :class:`Procs`."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def output(self) -> str:
        """Return its stdout and stderr so far."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def alive(self) -> bool:
        """Return whether it is still running."""
        return self.popen.poll() is None

    def wait(self, timeout: float = 10.0) -> int:
        """Wait for the exit code (killed and failed after ``timeout``); sends no signal."""
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(f"{self.name} did not exit within {timeout:g} s:\n{self.output()[-2000:]}")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        """Send ``sig`` and wait for the exit code (killed and failed after ``timeout``)."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
            pytest.fail(
                f"{self.name} did not exit within {timeout:g} s of {sig!r}:\n"
                f"{self.output()[-2000:]}"
            )


@dataclass
class Procs:
    """Starts fleet processes with the venv's interpreter; stops leftovers at teardown."""

    folder: Path
    procs: list[Proc] = field(default_factory=list)

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None) -> Proc:
        """Start ``<python> args...`` (e.g. ``["-m", "fleetd", "run", ...]``), output to a log."""
        log = self.folder / f"{name}.log"
        with log.open("wb") as f:
            popen = subprocess.Popen(
                [PYTHON, *args],
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=child_env(env),
                cwd=str(ROOT),
            )
        p = Proc(name=name, popen=popen, log=log)
        self.procs.append(p)
        return p

    def router(self, port: int, config: Path | None = None, *extra: str) -> Proc:
        """``fleetd router --listen tcp/127.0.0.1:<port> extra...``, waited for until it listens."""
        args = ["-m", "fleetd", "router", "--listen", endpoint(port), *extra]
        if config is not None:
            args += ["--config", str(config)]
        p = self.start("router", args)
        wait_for(lambda: "listening" in p.output() or not p.alive(), 20.0, what="the router")
        assert p.alive(), p.output()
        return p

    def daemon(self, config: Path, *extra: str, env: dict[str, str] | None = None) -> Proc:
        """``fleetd run --config C extra...``."""
        return self.start("daemon", ["-m", "fleetd", "run", "--config", str(config), *extra], env)

    def driver(self, config: Path, robot: str, *extra: str) -> Proc:
        """``fleet-driver --config C --robot ID --backend fake extra...``."""
        return self._fake_driver(f"driver-{robot}", config, ["--robot", robot], extra)

    def _fake_driver(
        self, name: str, config: Path, robots: list[str], extra: tuple[str, ...]
    ) -> Proc:
        """``fleet-driver --config C <robots> --backend fake extra...`` as process ``name``.

        ``extra`` comes last, so that it may override the backend (``--backend ros2``).
        """
        return self.start(name, ["-m", "drivers.cli", "--config", str(config), *robots,
                                 "--backend", "fake", *extra])

    def drivers(self, config: Path, *extra: str) -> Proc:
        """``fleet-driver --config C --all --backend fake extra...``: every robot, one process.

        One Zenoh session and one loop for the whole fleet, each robot with its own driver
        (deadman, e-stop latch, ``state``, liveliness token): a fleet test that never stops,
        kills or signals one robot's driver alone saves a process start (about 0.7 s of CPU)
        and a process's running share per robot. ``--record F.jsonl`` writes ``F-<id>.jsonl``
        per robot (or expands ``{robot}`` in the name); the options apply to every robot alike
        (no per-robot ``--seed``); the log is the one process's (``drivers.log``). The robots
        tick one after another in each loop turn, each stamping the turn's instant
        (:func:`drivers.driver.run_drivers`).
        """
        return self._fake_driver("drivers", config, ["--all"], extra)

    def stop_all(self) -> None:
        """SIGINT everything still running, then kill what does not exit."""
        for p in reversed(self.procs):
            if p.alive():
                p.popen.send_signal(signal.SIGINT)
        for p in self.procs:
            try:
                p.popen.wait(5.0)
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Start fleet processes as subprocesses; whatever is left is stopped with SIGINT after."""
    group = Procs(folder=tmp_path)
    yield group
    group.stop_all()


def zenoh_cli(port: int, *args: str, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    """Run the real ``zenoh`` CLI as a client of the loopback router on ``port``."""
    cmd = [
        ZENOH_CLI,
        "--mode",
        "client",
        "--connect",
        endpoint(port),
        "--cfg",
        "scouting/multicast/enabled:false",
        *args,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=child_env())


def cli_status(port: int, key: str = "fleet/demo/status") -> dict[str, Any] | None:
    """``zenoh get -s KEY --decoder text`` with the real CLI, parsed (None: nothing answered)."""
    res = zenoh_cli(port, "get", "-s", key, "--decoder", "text")
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.strip().startswith("{")]
    return dict(json.loads(lines[-1])) if lines else None


def query_status(
    session: zenoh.Session, key: str = "fleet/demo/status", timeout: float = 2.0
) -> dict[str, Any] | None:
    """The daemon's status through ``session`` (what ``zenoh get`` does, without a process)."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            return dict(json.loads(reply.ok.payload.to_bytes()))
    return None


def wait_stage_cli(
    session: zenoh.Session,
    port: int,
    stage: str,
    timeout: float,
    alive: Callable[[], None] | None = None,
    key: str = "fleet/demo/status",
) -> dict[str, Any]:
    """Wait for a lasting ``stage`` (IDLE, ARRIVED), then return the status the CLI shows.

    The wait polls through ``session`` (a ``zenoh`` process per poll would take a core's share
    from the fleet under test); the real CLI then reads the status, as an operator would (again
    if a get on a loaded machine answers nothing in time).
    ``alive`` is called at each poll (e.g. to fail at once when a process exited).
    """

    def reached() -> bool:
        if alive is not None:
            alive()
        st = query_status(session, key)
        return bool(st and st.get("stage") == stage)

    wait_for(reached, timeout, interval=0.1, what=f"the daemon's status {stage}")
    seen: list[Any] = []

    def cli_shows() -> dict[str, Any] | None:
        st = cli_status(port, key)
        seen.append(None if st is None else st.get("stage"))
        return st if st is not None and st.get("stage") == stage else None

    shown: dict[str, Any] = wait_for(
        cli_shows, 30.0, interval=0.2, what=f"zenoh get showing {stage} (it showed {seen})"
    )
    return shown


def read_lines(path: Path) -> list[dict[str, Any]]:
    """Read a driver record (JSON lines); a torn line (the writer was killed) is skipped."""
    if not path.exists():
        return []
    lines = (json_object(line) for line in path.read_text(errors="replace").splitlines())
    return [obj for obj in lines if obj is not None]


def json_object(line: str | bytes) -> dict[str, Any] | None:
    """One record line parsed when it is a JSON object, else None (a torn or foreign line)."""
    if isinstance(line, bytes):
        line = line.decode(errors="replace")
    try:
        obj = json.loads(line)
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None
