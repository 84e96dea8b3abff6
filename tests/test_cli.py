"""The ``fleetd`` command line: subcommand table, exit codes, router, run, notify, demo."""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from fleetd.cli import SUBCOMMANDS, build_parser
from fleetd.demo import Progress, loopback_config
from fleetd.runtime import keys as K
from fleetd.runtime.record import read_record
from tests.conftest import PYTHON, ROOT, Procs, child_env, wait_for
from tests.zenoh_util import client_conf, free_port


def fleetd(
    *args: str, timeout: float = 60.0, compiled: bool = False
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PYTHON, "-m", "fleetd", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=child_env(compiled=compiled),
        cwd=str(ROOT),
    )


def test_subcommands_come_from_the_table() -> None:
    """Every table entry becomes a subcommand with a handler; one table line adds one."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {"run", "router", "demo"} <= set(sub.choices)
    assert [n for n, _ in SUBCOMMANDS] == list(sub.choices)
    args = parser.parse_args(
        [
            "run",
            "--config",
            "c.yaml",
            "--record",
            "r.jsonl",
            "--connect",
            "tcp/127.0.0.1:1",
            "--state-file",
            "s.json",
        ]
    )
    assert args.func.__name__ == "cmd_run" and args.connect == ["tcp/127.0.0.1:1"]
    args = parser.parse_args(["demo", "--goal", "1", "2", "90", "--timeout", "5"])
    assert args.goal == [1.0, 2.0, 90.0] and args.config == "config/square4.yaml"


def test_help_lists_commands() -> None:
    """``fleetd --help`` names run, router and demo."""
    res = fleetd("--help")
    assert res.returncode == 0
    for name in ("run", "router", "demo"):
        assert name in res.stdout


@pytest.mark.parametrize("sub", ["run", "demo"])
def test_bad_config_exits_2(sub: str, tmp_path: Path) -> None:
    """A missing or invalid config -> exit 2 naming the problem, nothing started."""
    res = fleetd(sub, "--config", str(tmp_path / "missing.yaml"))
    assert res.returncode == 2 and "cannot read config" in res.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text((ROOT / "config" / "square4.yaml").read_text() + "\nrate_hz: -5\n")
    res = fleetd(sub, "--config", str(bad))
    assert res.returncode == 2 and "rate_hz" in res.stderr


@pytest.mark.parametrize("sub", ["run", "router"])
def test_bad_zenoh_config_exits_2(sub: str, tmp_path: Path) -> None:
    """``--zenoh-config`` missing or not json5 -> exit 2 naming the file, no session opened."""
    base = ["--config", str(ROOT / "config" / "square4.yaml")]
    res = fleetd(sub, *base, "--zenoh-config", str(tmp_path / "nope.json5"))
    assert res.returncode == 2 and "nope.json5: no such file" in res.stderr, res.stderr
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: 'client', connect: {endpoints: [")
    res = fleetd(sub, *base, "--zenoh-config", str(bad))
    assert res.returncode == 2 and "bad.json5" in res.stderr, res.stderr


def test_demo_rejects_bad_goal_before_starting(tmp_path: Path) -> None:
    """``fleetd demo --goal`` outside the workspace -> exit 2 with the reason, no run folder."""
    out = tmp_path / "out"
    res = fleetd("demo", "--goal", "100", "0", "0", "--out", str(out))
    assert res.returncode == 2 and "outside the workspace" in res.stderr
    assert not out.exists()


def test_router_serves_and_stops_on_sigint(procs: Procs) -> None:
    """``fleetd router --listen`` routes between two clients and exits 0 on SIGINT within 2 s."""
    port = free_port()
    router = procs.router(port)
    a, b = zenoh.open(client_conf(port)), zenoh.open(client_conf(port))
    got: list[bytes] = []
    sub = b.declare_subscriber("fleet/x/ping", lambda s: got.append(s.payload.to_bytes()))
    try:
        wait_for(lambda: (a.put("fleet/x/ping", b"hi"), got)[1], 10.0, interval=0.1, what="ping")
    finally:
        sub.undeclare()
        a.close()
        b.close()
    t0 = time.monotonic()
    assert router.stop(signal.SIGINT) == 0
    assert time.monotonic() - t0 < 2.0


def test_run_notifies_systemd_and_zeroes_on_sigterm(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """``fleetd run``: READY/WATCHDOG on $NOTIFY_SOCKET; SIGTERM: zero cmds, STOPPING, exit 0."""
    port = free_port()
    cfg = write_config(port)
    procs.router(port)
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.2)
    messages: list[str] = []
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                pass

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    keys = K.Keys("demo")
    cmds: list[K.CmdMsg] = []
    s = zenoh.open(client_conf(port))
    sub = s.declare_subscriber(
        keys.cmd("r1"), lambda smp: cmds.append(K.parse(K.CmdMsg, smp.payload.to_bytes()))
    )
    try:
        daemon = procs.daemon(cfg, env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "400000"})
        wait_for(lambda: sum(m == "WATCHDOG=1" for m in messages) >= 3, 30.0, what="keep-alives")
        assert messages[0].startswith("READY=1")
        wait_for(lambda: len(cmds) > 5, 10.0, what="commands")
        n_before = len(cmds)
        t0 = time.monotonic()
        assert daemon.stop(signal.SIGTERM) == 0, daemon.output()[-2000:]
        assert time.monotonic() - t0 < 2.0
        wait_for(lambda: "STOPPING=1" in messages, 5.0, what="STOPPING=1")
        last = cmds[-1]
        assert len(cmds) > n_before
        assert (last.v, last.omega, last.left, last.right) == (0.0, 0.0, 0.0, 0.0)
    finally:
        stop.set()
        th.join(2)
        sub.undeclare()
        s.close()
        sock.close()


def test_loopback_config_points_every_process_at_the_port() -> None:
    """The demo's config copy connects to and listens on the chosen port, without state file."""
    data = loopback_config(ROOT / "config" / "square4.yaml", 12345)
    assert data["zenoh"]["connect"] == ["tcp/127.0.0.1:12345"]
    assert data["zenoh"]["router_listen"] == ["tcp/127.0.0.1:12345"]
    assert data["zenoh"]["multicast_scouting"] is False and "state_file" not in data


def test_progress_plain_lines_when_not_a_tty() -> None:
    """Progress to a pipe: plain lines (no carriage returns), one per second or stage change."""
    import io

    buf = io.StringIO()
    p = Progress(stream=buf)
    st = {"stage": "S1", "distance_to_goal": 2.0, "formation_error_max": 0.1, "reason": "x"}
    p.show(0.0, st)
    p.show(0.5, st)  # same stage, too soon: not printed
    p.show(0.6, {**st, "stage": "S2"})
    p.show(1.7, {**st, "stage": "S2"})
    p.end()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in buf.getvalue()
    assert "stage S1" in lines[0] and "2.00 m" in lines[0] and "0.1000 m" in lines[0]


def test_demo_runs_to_arrival(tmp_path: Path) -> None:
    """``fleetd demo`` (short goal, every driver in one process): ARRIVED, exit 0, records.

    The other fleet tests start one driver process per robot (the demo's default).
    """
    out = tmp_path / "demo"
    res = fleetd(
        "demo",
        "--goal",
        "4",
        "-2",
        "0",
        "--timeout",
        "90",
        "--out",
        str(out),
        "--no-plots",
        "--drivers",
        "one-process",
        timeout=150.0,
        compiled=True,  # the product as shipped: the compiled S2 tick
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "ARRIVED" in res.stdout
    assert "\r" not in res.stdout  # not a tty: plain lines
    rec = read_record(out / "record.jsonl")
    assert rec.ticks and rec.ticks[-1]["stage"] == "ARRIVED"
    assert (out / "fleet.yaml").exists()
    for rid in ("r1", "r2", "r3", "r4"):
        last = json.loads((out / f"driver-{rid}.jsonl").read_text().splitlines()[-1])
        assert last["applied"] == [0.0, 0.0]


def test_double_sigint_still_exits_0(procs: Procs, write_config: Any) -> None:
    """A second Ctrl-C while ``fleetd run`` shuts down does not turn exit 0 into -SIGINT."""
    port = free_port()
    cfg = write_config(port)
    procs.router(port)
    daemon = procs.daemon(cfg)
    wait_for(lambda: "BLAS pinned" in daemon.output(), 30.0, what="the daemon's loop")
    daemon.popen.send_signal(signal.SIGINT)
    time.sleep(0.02)
    if daemon.alive():
        daemon.popen.send_signal(signal.SIGINT)
    assert daemon.wait(10.0) == 0, daemon.output()[-2000:]
