"""Zenoh sessions of the fleet processes: zenoh's runtime threads under ``SCHED_BATCH``."""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from fleetd.runtime import keys as K
from fleetd.runtime.session import BATCH_ENV, BATCH_RESCAN_S, IO_THREADS, batch_io_threads
from tests.conftest import PYTHON, ROOT, Procs, child_env, wait_for
from tests.zenoh_util import client_conf, free_port

pytestmark = pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="Linux scheduling")

# A process that opens a session with fleetd's open_session and makes zenoh start its
# receive and transmit threads (a link, a put, a sample received), then prints each
# thread's name and policy.
_PROBE = """
import json, os, sys, time
from fleetd.config import ZenohConfig
from fleetd.runtime.session import open_session, zenoh_config
port = int(sys.argv[1])
zc = ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)
s = open_session(zenoh_config(zc))
got = []
sub = s.declare_subscriber("fleet/probe/**", lambda smp: got.append(1))
deadline = time.monotonic() + 20
while not got and time.monotonic() < deadline:
    s.put("fleet/probe/x", b"1")
    time.sleep(0.05)
def threads():
    out = []
    for t in os.listdir("/proc/self/task"):
        name = open(f"/proc/self/task/{t}/comm").read().strip()
        out.append([name, os.sched_getscheduler(int(t)) == os.SCHED_BATCH])
    return out
first = threads()
time.sleep(float(sys.argv[2]))  # the threads zenoh started meanwhile, a rescan later
print(json.dumps({"got": bool(got), "first": first, "threads": threads()}))
s.close()
"""


def _probe(port: int, env: dict[str, str]) -> dict[str, Any]:
    wait = str(2.5 * BATCH_RESCAN_S)
    out = subprocess.run([PYTHON, "-c", _PROBE, str(port), wait], capture_output=True, text=True,
                         timeout=60, env=child_env(env), cwd=str(ROOT))
    assert out.returncode == 0, out.stderr[-2000:]
    data: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    assert data["got"], "the probe's own sample never came back"
    return data


def _by_tid(pid: int) -> dict[int, tuple[str, bool]]:
    """``tid -> (thread name, under SCHED_BATCH)`` of every thread of process ``pid``."""
    rows = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            name = Path(f"/proc/{pid}/task/{t}/comm").read_text().strip()
            rows[int(t)] = (name, os.sched_getscheduler(int(t)) == os.SCHED_BATCH)
        except OSError:  # a thread ended meanwhile
            continue
    return rows


def _policies(pid: int) -> list[tuple[str, bool]]:
    """``(thread name, under SCHED_BATCH)`` of every thread of process ``pid``."""
    return list(_by_tid(pid).values())


def _zenoh_threads_batched(rows: list[tuple[str, bool]]) -> None:
    io = [(n, b) for n, b in rows if IO_THREADS.fullmatch(n)]
    names = {re.sub(r"-[0-9]+$", "", n) for n, _ in io}
    assert {"rx", "tx"} <= names, rows  # the receive and transmit workers exist, and are:
    assert all(b for _, b in io), rows
    others = [(n, b) for n, b in rows if not IO_THREADS.fullmatch(n)]
    assert others and not any(b for _, b in others), rows  # Python's threads keep theirs


def test_open_session_puts_zenoh_threads_under_batch_and_no_other(loopback: Any) -> None:
    """Zenoh's runtime threads run under SCHED_BATCH, and the Python threads do not.

    Also those started after the session opened (the receive workers start with the first
    sample), within a rescan.
    """
    _zenoh_threads_batched([tuple(r) for r in _probe(loopback.port, {})["threads"]])


def test_the_environment_can_leave_the_default_policy(loopback: Any) -> None:
    """``FLEETD_ZENOH_BATCH=0``: no thread of the process is changed."""
    data = _probe(loopback.port, {BATCH_ENV: "0"})
    for rows in (data["first"], data["threads"]):
        assert any(IO_THREADS.fullmatch(n) for n, _ in rows), rows
        assert not any(b for _, b in rows), rows


def test_a_pattern_that_names_no_thread_changes_nothing() -> None:
    """batch_io_threads changes only the threads its pattern names: here none."""
    before = _by_tid(os.getpid())
    assert batch_io_threads(re.compile("no-such-thread-[0-9]+")) == 0
    after = _by_tid(os.getpid())
    assert {t: after[t] for t in before if t in after} == {t: before[t] for t in after
                                                          if t in before}


def test_the_running_fleet_s_processes_batch_zenoh_s_threads_only(
    procs: Procs, write_config: Any
) -> None:
    """The running router, drivers and daemon: zenoh's threads under SCHED_BATCH in each.

    While the daemon commands the fleet; the daemon's loop and the callbacks' threads are not.
    """
    port = free_port()
    cfg = write_config(port)
    router = procs.router(port)
    drivers = procs.drivers(cfg)
    daemon = procs.daemon(cfg)
    keys = K.Keys("demo")
    cmds: list[bytes] = []
    s = zenoh.open(client_conf(port))
    sub = s.declare_subscriber(keys.cmd("r1"), lambda smp: cmds.append(smp.payload.to_bytes()))
    try:
        wait_for(lambda: len(cmds) > 10, 30.0, what="the daemon's commands")
        time.sleep(2.5 * BATCH_RESCAN_S)  # a rescan after every thread has started
        for p in (router, drivers, daemon):
            assert p.alive(), p.output()[-2000:]
            _zenoh_threads_batched(_policies(p.popen.pid))
    finally:
        sub.undeclare()
        s.close()
