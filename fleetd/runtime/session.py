"""Zenoh configuration from the fleet config, the same for every fleet process.

The default topology is a router (``fleetd router``) listening on ``tcp/127.0.0.1:7447``; the
daemon, the drivers and the operators' CLI connect to it as clients with multicast scouting off,
so the network outlives any one fleet process.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh

from fleetd.config import ZenohConfig
from fleetd.errors import ConfigError, FleetError

log = logging.getLogger("fleetd.session")

SESSION_WAIT_S = 5.0
"""How long a fleet process retries opening its Zenoh session (the router may be starting) [s]."""
IO_THREADS = re.compile(r"(acc|app|net|rx|tx)-[0-9]+")
"""zenoh's runtime threads by name (``/proc/self/task/<tid>/comm``): the accept, application,
network, receive and transmit workers of its tokio runtimes."""
BATCH_ENV = "FLEETD_ZENOH_BATCH"
"""Environment variable: ``0`` leaves zenoh's threads under the default policy (see
:func:`batch_io_threads`)."""
BATCH_RESCAN_S = 1.0
"""How often a fleet process puts zenoh's threads started meanwhile under ``SCHED_BATCH`` [s]."""
_keeper_lock = threading.Lock()
_keeper: threading.Thread | None = None


def zenoh_config(
    zc: ZenohConfig,
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
) -> zenoh.Config:
    """Build a ``zenoh.Config`` from the ``zenoh:`` section.

    Args:
        zc: the section.
        mode: override of ``zc.mode`` (``"router"`` for ``fleetd router``).
        connect: override of ``zc.connect``.
        listen: override of ``zc.listen``.

    Raises:
        ConfigError: the json5 file cannot be read or an endpoint is refused by zenoh.
    """
    if zc.file:
        path = Path(zc.file)
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError(f"zenoh.file {path}: {exc}") from None
        explicit = zc.model_fields_set
    else:
        conf = zenoh.Config()
        explicit = {"mode", "connect", "listen"}
    m = mode or (zc.mode if "mode" in explicit else None)
    c = connect if connect is not None else (zc.connect if "connect" in explicit else None)
    ls = listen if listen is not None else (zc.listen if "listen" in explicit else None)
    try:
        if m is not None:
            conf.insert_json5("mode", json.dumps(m))
        if c is not None and (c or m != "router"):
            # A router connects only where told to (chained routers between sites).
            conf.insert_json5("connect/endpoints", json.dumps(list(c)))
        if ls is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(ls)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(zc.multicast_scouting)))
    except Exception as exc:
        raise ConfigError(f"zenoh: {exc}") from None
    return conf


def with_zenoh_file(zc: ZenohConfig, file: str | None) -> ZenohConfig:
    """The section with ``file`` [path] as its ``zenoh.file`` (the CLI's ``--zenoh-config``).

    One fleet YAML then serves every process of a secure deployment: each process names its own
    json5 (the router's, or its identity's client config) on its command line. The section's
    other fields keep their meaning: applied only where written explicitly in the YAML.
    ``file=None`` returns ``zc`` unchanged.

    Raises:
        ConfigError: ``file`` is not a readable file (nothing is opened).
    """
    if file is None:
        return zc
    path = Path(file)
    if not path.is_file():
        raise ConfigError(f"--zenoh-config {file}: no such file")
    return zc.model_copy(update={"file": str(path)})


def router_config(
    zc: ZenohConfig, listen: list[str] | None = None, connect: list[str] | None = None
) -> zenoh.Config:
    """Config of ``fleetd router``: ``mode: "router"`` listening on ``zc.router_listen``.

    It connects to ``zc.router_connect`` (other routers: the robots' own, another site's), and
    keeps retrying them while they are down.
    """
    endpoints = list(listen if listen is not None else zc.router_listen)
    peers = list(connect if connect is not None else zc.router_connect)
    return zenoh_config(zc, mode="router", connect=peers, listen=endpoints)


def open_session_retry(
    make_conf: Callable[[], zenoh.Config],
    wait_s: float = SESSION_WAIT_S,
    give_up: Callable[[], bool] = lambda: False,
    interval_s: float = 0.2,
) -> zenoh.Session | None:
    """Open a session, retrying for ``wait_s`` [s] while the router may still be starting.

    ``make_conf`` builds a fresh config for each attempt (zenoh consumes it); its
    :class:`ConfigError` (a bad file or endpoint) is raised at once, not retried. Returns None
    when ``give_up()`` turns True between attempts (SIGINT while waiting).

    Raises:
        ConfigError: from ``make_conf``.
        FleetError: the last attempt failed after ``wait_s``.
    """
    deadline = time.monotonic() + wait_s
    while True:
        conf = make_conf()
        try:
            return open_session(conf)
        except FleetError:
            if time.monotonic() >= deadline:
                raise
        step = min(0.05, interval_s)
        waited = 0.0
        while waited < interval_s:
            if give_up():
                return None
            time.sleep(step)
            waited += step


def open_session(conf: zenoh.Config, batch_io: bool = True) -> zenoh.Session:
    """Open a Zenoh session, wrapping zenoh's error.

    With ``batch_io`` (and unless ``$FLEETD_ZENOH_BATCH`` is ``0``), zenoh's runtime threads
    are then put under ``SCHED_BATCH`` (:func:`batch_io_threads`).

    Raises:
        FleetError: the session cannot be opened (e.g. the router's port is taken).
    """
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        raise FleetError(f"cannot open zenoh session: {exc}") from None
    if batch_io and os.environ.get(BATCH_ENV, "1") != "0":
        keep_io_threads_batched()
    return session


def keep_io_threads_batched(interval_s: float = BATCH_RESCAN_S) -> None:
    """:func:`batch_io_threads` now, then every ``interval_s`` [s] for the process's life.

    zenoh starts some of its runtimes when first used (the receive workers with the first
    sample), not always from a thread already under ``SCHED_BATCH``: a daemon thread of this
    module (one per process, however many sessions) puts them under it within
    ``interval_s``. It reads ``/proc/self/task`` once a second: about 0.1 ms of CPU.
    """
    global _keeper
    batch_io_threads()
    with _keeper_lock:
        if _keeper is not None and _keeper.is_alive():
            return

        def keep() -> None:
            while True:
                time.sleep(interval_s)
                batch_io_threads()

        _keeper = threading.Thread(target=keep, name="fleetd-io-policy", daemon=True)
        _keeper.start()


def batch_io_threads(pattern: re.Pattern[str] = IO_THREADS) -> int:
    """Put this process's zenoh runtime threads under Linux's ``SCHED_BATCH``; how many changed.

    A thread woken under ``SCHED_BATCH`` does not preempt the thread running on its core; it
    runs when that one sleeps or its time slice ends (or at once on an idle core), with the
    same share of the CPU as before. Without it, every ``put`` of a burst woke zenoh's transmit
    thread, which preempted the putting thread at once: the daemon's loop was switched out
    about six times a tick, and each received sample preempted whatever ran on its core (a
    driver's tick, the router). With it the transmit thread wakes once a burst and sends the
    burst's messages together (issue 24; measured in ``docs/performance.md``). What it costs:
    when every core is busy, a message may wait for the running thread's slice to end, at most
    about one scheduler tick (4 ms at ``CONFIG_HZ=250``); with a core free, nothing.

    Threads that zenoh starts later from these inherit the policy; the others are changed by
    the next call (:func:`keep_io_threads_batched`). Python's threads (the callbacks', the
    daemon's loop) keep theirs. Not Linux, or a thread gone meanwhile: nothing changes (no
    error).

    Args:
        pattern: the thread names (``comm``) to change, matched whole.
    """
    if not hasattr(os, "SCHED_BATCH"):
        return 0
    changed = 0
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return 0
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
            if not pattern.fullmatch(name):
                continue
            if os.sched_getscheduler(int(tid)) != os.SCHED_BATCH:
                os.sched_setscheduler(int(tid), os.SCHED_BATCH, os.sched_param(0))
                changed += 1
        except OSError as exc:  # gone meanwhile, or refused: the default policy stays
            log.debug("zenoh thread %s keeps its policy: %s", tid, exc)
    return changed


def endpoint_in_use(endpoint: str) -> bool:
    """Whether the port of a ``tcp/<host>:<port>`` listen endpoint is taken on this host.

    Probes by binding a TCP socket to it (closed at once); other protocols, or an address that
    cannot be bound for another reason, return False.
    """
    proto, _, addr = endpoint.partition("/")
    host, sep, port = addr.rpartition(":")
    if proto != "tcp" or not sep or not port.isdigit():
        return False
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


OPERATOR_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
"""Zenoh priority of an operator's put from fleetd itself (goal, cancel, resume, confirm)."""
ESTOP_PRIORITY = zenoh.Priority.REAL_TIME
"""Zenoh priority of an e-stop put from fleetd itself: above every data sample."""


def put_operator(
    session: zenoh.Session, key: str, payload: bytes, attachment: bytes | None = None
) -> None:
    """An operator's put from fleetd (the page, the Foxglove services): never dropped.

    Blocks rather than drops on congestion, express, and above the robots' data: a put on a
    key ending in ``/estop`` at :data:`ESTOP_PRIORITY`, any other at
    :data:`OPERATOR_PRIORITY`. Under a flood of data samples on the daemon's link (tested:
    5000 messages/s, ``tests/faults/test_flood.py``) a put at the default priority and
    ``DROP`` can be dropped on the way to the daemon; these are not. (``zenoh put`` of
    zenoh-cli puts at the default priority: the drivers, which subscribe to ``estop``
    themselves, and the daemon's latch of a driver's e-stop cover that case.)
    """
    priority = ESTOP_PRIORITY if key.endswith("/estop") else OPERATOR_PRIORITY
    session.put(
        key,
        payload,
        attachment=attachment,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=priority,
        express=True,
    )
