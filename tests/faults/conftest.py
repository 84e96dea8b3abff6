"""Fault-suite fixtures: a whole fleet of real processes on loopback, and its records.

:class:`Fleet` starts a router (``fleetd router``), four fake drivers (``fleet-driver --backend
fake --record ...``, one process per robot, or with ``one_process`` all four in one ``--all``
process) and the daemon (``fleetd run --record ... --state-file ...``) as subprocesses on a free
``tcp/127.0.0.1`` port, with multicast scouting off. The test process holds one operator
session on the same router: it reads the status through the daemon's queryable (what ``zenoh
get`` does) and puts on operator keys.

Every fault test asserts what the robots did from the fake drivers' own records
(:meth:`Fleet.driver_lines`): the true pose of the simulated robot and the wheel speeds in effect
at its motors, per driver tick, stamped with the driver's wall clock ``t`` [s]. Helpers below turn
those into formation errors and arrival checks with the control core's own tasks.
"""

from __future__ import annotations

import bisect
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from drivers.backends.fake import FakeBackend
from drivers.driver import Driver
from fleetd.config import FleetConfig, parse_config
from fleetd.runtime import keys as K
from fleetd.runtime.daemon import Measure
from fleetd.runtime.record import read_record
from tests.conftest import Proc, Procs, config_data, json_object, wait_for
from tests.zenoh_util import client_conf, free_port

IDS = ("r1", "r2", "r3", "r4")
"""The robots of ``config/square4.yaml``."""
SHORT_GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}
"""About 2 m from the demo's start: a run of a few seconds."""
STARTUP_S = 60.0
"""Generous time-out for a whole fleet to come up on a loaded 2-core machine [s]."""
RUN_S = 90.0
"""Generous time-out for a short goal to be reached [s]."""
MOVING_WINDOW_S = 0.5
"""How far back before a fault a robot must have been seen moving for the fault to count [s]."""


def is_zero(wheels: Any) -> bool:
    """Whether ``[left, right]`` [rad/s] is exactly zero."""
    return wheels is not None and float(wheels[0]) == 0.0 and float(wheels[1]) == 0.0


def assert_moving_before(ticks: list[dict[str, Any]], t_event: float, rid: str) -> None:
    """Robot ``rid``'s record shows its wheels turning in the half second before ``t_event`` [s].

    The precondition that makes a fault test mean something. It looks at a window, not at the
    single last tick: a tick's ``t`` is its start, so the tick running while a fault is injected
    in this process starts before ``t_event`` and already applies the fault's zero.
    """
    recent = [ln for ln in ticks if t_event - MOVING_WINDOW_S <= ln["t"] < t_event]
    assert any(not is_zero(ln["applied"]) for ln in recent), (rid, "not moving before the fault")


@dataclass
class Track:
    """One robot's ticks from its record(s), in time order: wall ``t`` [s] and true pose."""

    t: np.ndarray
    """``(k,)`` driver wall clock of each tick [s]."""
    pose: np.ndarray
    """``(k, 3)`` true pose [m, m, rad]."""
    applied: np.ndarray
    """``(k, 2)`` wheel speeds in effect at the motors [rad/s]."""

    def at(self, when: float) -> np.ndarray | None:
        """The true pose at ``when`` [s], interpolated between the ticks around it.

        Each record line holds the pose at its tick's start ``t``; between two ticks the
        simulated robot drives on, so the pose is interpolated (position linearly, heading along
        the shorter arc) rather than held, which would make a driver whose ticks came late look
        behind the others. None outside the record.
        """
        k = bisect.bisect_right(self.t.tolist(), when) - 1
        if k < 0 or k >= len(self.t) - 1:
            return self.pose[k] if k >= 0 and when == self.t[k] else None
        a, b = self.pose[k], self.pose[k + 1]
        f = (when - self.t[k]) / (self.t[k + 1] - self.t[k])
        dth = math.remainder(float(b[2] - a[2]), math.tau)
        return np.array([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * dth])


def track(lines: list[dict[str, Any]]) -> Track:
    """Build a :class:`Track` from the ``tick`` lines of a driver record."""
    ticks = [ln for ln in lines if ln.get("event") == "tick" and ln.get("pose") is not None]
    ticks.sort(key=lambda ln: ln["t"])
    return Track(
        t=np.array([ln["t"] for ln in ticks], dtype=float),
        pose=np.array([ln["pose"] for ln in ticks], dtype=float).reshape(-1, 3),
        applied=np.array([ln["applied"] for ln in ticks], dtype=float).reshape(-1, 2),
    )


def true_formation(
    cfg: FleetConfig, tracks: dict[str, Track], times: list[float]
) -> list[tuple[float, float, np.ndarray, float]]:
    """Formation figures of the robots' true poses at each of ``times`` [s].

    Returns ``(t, max |d - d*| over the edges [m], centroid (2,) [m], team heading [rad])`` for
    every time at which every robot has a record line, with the daemon's own measure (the
    control core's formation and navigation tasks).
    """
    measure = Measure(cfg)
    ids = cfg.robot_ids()
    out = []
    for when in times:
        poses = [tracks[r].at(when) for r in ids]
        if any(p is None for p in poses):
            continue
        m = measure(np.array(poses))
        if m is None:
            continue
        fe, centroid, heading = m
        out.append((when, float(np.max(np.abs(fe))), centroid, heading))
    return out


@dataclass
class LocalDriver:
    """A fake driver run in the test process (so that a test can reach its backend).

    The same :class:`~drivers.driver.Driver` as ``fleet-driver``, on its own Zenoh session.
    """

    driver: Driver
    backend: FakeBackend
    session: zenoh.Session
    thread: threading.Thread

    def alive(self) -> bool:
        """Whether its loop is still running."""
        return self.thread.is_alive()

    def stop(self) -> None:
        """Stop the loop (wheels zeroed, backend closed), then close the session."""
        self.driver.stop()
        self.thread.join(5.0)
        self.driver.shutdown()
        self.session.close()


class RecordReader:
    """Driver records read as they grow: each call parses only the lines appended since.

    What :func:`tests.conftest.read_lines` returns (a torn line is skipped), without parsing a
    whole record on every poll: a test that polls the records every 50 ms late in a module
    parsed thousands of lines a poll, and the CPU (and interpreter lock) it took starved the
    in-process driver of the same process until its poses were late.
    """

    def __init__(self) -> None:
        self._read: dict[Path, tuple[int, list[dict[str, Any]]]] = {}

    def lines(self, path: Path) -> list[dict[str, Any]]:
        """Every complete JSON-object line of ``path`` so far, in order (none: no file)."""
        done, lines = self._read.get(path, (0, []))
        try:
            with path.open("rb") as f:
                f.seek(done)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1  # the lines ended so far; the rest may still be written
        for raw in data[:end].splitlines():
            obj = json_object(raw)
            if obj is not None:
                lines.append(obj)
        self._read[path] = (done + end, lines)
        last = json_object(data[end:]) if data[end:].strip() else None
        return [*lines, last] if last is not None else list(lines)


@dataclass
class Fleet:
    """A fleet of real processes on one loopback router, and an operator session.

    Args:
        procs: the process group (stopped at teardown).
        folder: where configs, logs, records and the state file go.
        overrides: merged into ``config/square4.yaml``.
        driver_args: extra ``fleet-driver`` options per robot id (e.g. ``["--loss", "20"]``).
        one_process: every robot's fake driver in one ``fleet-driver --all`` process
            (:meth:`start_drivers`), for a test that never kills, restarts or signals one
            robot's driver alone: ``drivers`` then maps every robot to that one process, and
            ``driver_args`` must be the same for every robot (``--all`` takes one set).

    """

    procs: Procs
    folder: Path
    overrides: dict[str, Any] = field(default_factory=dict)
    driver_args: dict[str, list[str]] = field(default_factory=dict)
    one_process: bool = False
    port: int = 0
    keys: K.Keys = field(default_factory=lambda: K.Keys("demo"))
    drivers: dict[str, Proc] = field(default_factory=dict)
    local: dict[str, LocalDriver] = field(default_factory=dict)
    daemon: Proc | None = None
    records: dict[str, list[Path]] = field(default_factory=dict)
    daemon_records: list[Path] = field(default_factory=list)
    record_reader: RecordReader = field(default_factory=RecordReader)
    session: zenoh.Session | None = None

    def __post_init__(self) -> None:
        self.port = free_port()
        self.state_file = self.folder / "fleetd-state.json"
        self.data = config_data(self.port, self.overrides)
        self.config = self.write_config(self.data, "fleet.yaml")
        self.cfg = parse_config(self.data)
        self.keys = K.Keys(self.cfg.fleet)

    # -------------------------------------------------------------- processes
    def write_config(self, data: dict[str, Any], name: str) -> Path:
        """Write a config mapping as YAML in the fleet's folder."""
        path = self.folder / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    def start(self, local: tuple[str, ...] = ()) -> dict[str, Any]:
        """Start router, drivers and daemon; wait for IDLE with every robot healthy.

        The robots in ``local`` get an in-process driver (:meth:`start_local_driver`); with
        ``one_process`` every robot's driver is one ``--all`` process (:meth:`start_drivers`).
        """
        if self.one_process and local:
            raise ValueError("one_process runs every robot's driver in one fleet-driver --all")
        self.procs.router(self.port)
        self.session = zenoh.open(client_conf(self.port))
        if self.one_process:
            self.start_drivers()
        else:
            for rid in self.cfg.robot_ids():
                if rid in local:
                    self.start_local_driver(rid)
                else:
                    self.start_driver(rid)
        self.start_daemon()
        return self.wait_stage("IDLE", STARTUP_S)

    def start_drivers(self) -> Proc:
        """Start every robot's fake driver in one ``fleet-driver --all`` process (``one_process``).

        Each robot records to its own new file, as with :meth:`start_driver` (``--record`` with
        ``{robot}`` in the name); ``drivers`` maps every robot to the one process.
        """
        ids = self.cfg.robot_ids()
        given = {tuple(self.driver_args.get(rid, [])) for rid in ids}
        if len(given) > 1 or set(self.driver_args) - set(ids):
            raise ValueError(f"--all takes one set of options for every robot: {self.driver_args}")
        k = len(self.records.get(ids[0], []))
        for rid in ids:
            self.records.setdefault(rid, []).append(self.folder / f"driver-{rid}-{k}.jsonl")
        rec = self.folder / f"driver-{{robot}}-{k}.jsonl"
        p = self.procs.drivers(self.config, "--record", str(rec), *given.pop())
        p.name = f"drivers-{k}"
        self.drivers.update({rid: p for rid in ids})
        return p

    def start_driver(self, rid: str, config: Path | None = None) -> Proc:
        """Start (or restart) robot ``rid``'s fake driver, recording to a new file."""
        if self.one_process:
            raise ValueError(f"one_process: robot {rid}'s driver is not a process of its own")
        files = self.records.setdefault(rid, [])
        rec = self.folder / f"driver-{rid}-{len(files)}.jsonl"
        files.append(rec)
        p = self.procs.driver(
            config or self.config, rid, "--record", str(rec), *self.driver_args.get(rid, [])
        )
        p.name = f"driver-{rid}-{len(files) - 1}"
        self.drivers[rid] = p
        return p

    def start_local_driver(self, rid: str) -> LocalDriver:
        """Run robot ``rid``'s fake driver in this process, recording like ``--record``."""
        files = self.records.setdefault(rid, [])
        rec = self.folder / f"driver-{rid}-{len(files)}.jsonl"
        files.append(rec)
        session = zenoh.open(client_conf(self.port))
        backend = FakeBackend(self.cfg, self.cfg.index_of(rid))
        driver = Driver(self.cfg, rid, backend, session, record=rec)
        thread = threading.Thread(target=driver.run, name=f"driver-{rid}", daemon=True)
        thread.start()
        self.local[rid] = LocalDriver(driver, backend, session, thread)
        return self.local[rid]

    def start_daemon(self) -> Proc:
        """Start (or restart) the daemon with the fleet's state file, recording to a new file."""
        rec = self.folder / f"daemon-{len(self.daemon_records)}.jsonl"
        self.daemon_records.append(rec)
        self.daemon = self.procs.daemon(
            self.config, "--record", str(rec), "--state-file", str(self.state_file)
        )
        self.daemon.name = f"daemon-{len(self.daemon_records) - 1}"
        return self.daemon

    @staticmethod
    def kill(proc: Proc) -> float:
        """``kill -9`` a process; returns the wall time just before the signal [s]."""
        t = time.time()
        proc.popen.send_signal(signal.SIGKILL)
        proc.popen.wait(10.0)
        return t

    def alive(self) -> dict[str, bool]:
        """Whether each current process (drivers by robot id, ``daemon``) is still running."""
        out = {rid: p.alive() for rid, p in self.drivers.items()}
        out.update({rid: d.alive() for rid, d in self.local.items()})
        out["daemon"] = self.daemon is not None and self.daemon.alive()
        return out

    def logs(self) -> str:
        """The tails of every process log (for failure messages)."""
        return "\n".join(f"--- {p.name}\n{p.output()[-1500:]}" for p in self.procs.procs)

    # -------------------------------------------------------------- operator side
    def put(self, key: str, payload: bytes | str) -> None:
        """Put from the operator session."""
        assert self.session is not None
        self.session.put(key, payload)

    def status(self, timeout: float = 5.0) -> dict[str, Any] | None:
        """Ask the daemon's status queryable; None when nothing answered in ``timeout`` [s]."""
        assert self.session is not None
        for reply in self.session.get(self.keys.status, timeout=timeout):
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_bytes()))
        return None

    def wait_status(
        self, predicate: Callable[[dict[str, Any]], bool], timeout: float, what: str
    ) -> dict[str, Any]:
        """Poll the status until ``predicate(status)`` holds; returns that status."""
        last: dict[str, Any] = {}

        def check() -> dict[str, Any] | None:
            st = self.status(timeout=2.0)
            if st is None:
                return None
            last.clear()
            last.update(st)
            return st if predicate(st) else None

        try:
            result: dict[str, Any] = wait_for(check, timeout, interval=0.1, what=what)
            return result
        except pytest.fail.Exception:
            pytest.fail(
                f"timed out waiting for {what}; last status: stage {last.get('stage')!r}, "
                f"reason {last.get('reason')!r}\n{self.logs()}"
            )

    def wait_all_moving(self, timeout: float) -> None:
        """Wait until every robot's latest record tick has its wheels turning."""

        def all_moving() -> bool:
            for rid in self.cfg.robot_ids():
                ticks = [ln for ln in self.driver_lines(rid) if ln["event"] == "tick"]
                if not ticks or is_zero(ticks[-1]["applied"]):
                    return False
            return True

        wait_for(all_moving, timeout, interval=0.05, what="every robot moving")

    def wait_stage(self, stage: str | tuple[str, ...], timeout: float) -> dict[str, Any]:
        """Wait for the status ``stage`` (one of ``stage``)."""
        stages = (stage,) if isinstance(stage, str) else stage
        return self.wait_status(lambda st: st.get("stage") in stages, timeout, f"stage {stages}")

    # -------------------------------------------------------------- records
    def driver_lines(self, rid: str) -> list[dict[str, Any]]:
        """Every line of robot ``rid``'s records (all its runs), in order."""
        out: list[dict[str, Any]] = []
        for path in self.records.get(rid, []):
            out += self.record_reader.lines(path)
        return out

    def tracks(self) -> dict[str, Track]:
        """Each robot's :class:`Track` over all its runs."""
        return {rid: track(self.driver_lines(rid)) for rid in self.cfg.robot_ids()}

    def daemon_ticks(self, k: int = -1) -> list[dict[str, Any]]:
        """The tick lines of the daemon's ``k``-th run's record."""
        return read_record(self.daemon_records[k]).ticks

    def last_true_pose(self, rid: str) -> tuple[float, float, float]:
        """The last true pose in robot ``rid``'s records [m, m, rad]."""
        tr = track(self.driver_lines(rid))
        x, y, th = (float(v) for v in tr.pose[-1])
        return x, y, th

    def config_with_start(self, rid: str, pose: tuple[float, float, float], name: str) -> Path:
        """A copy of the fleet config with robot ``rid``'s ``start`` set to ``pose``."""
        data = json.loads(json.dumps(self.data))
        for entry in data["robots"]:
            if entry["id"] == rid:
                entry["start"] = {"x": pose[0], "y": pose[1], "theta_deg": math.degrees(pose[2])}
        return self.write_config(data, name)

    def close(self) -> None:
        """Stop every process (SIGINT, then kill) and close the operator session."""
        self.procs.stop_all()
        for d in self.local.values():
            d.stop()
        self.local.clear()
        if self.session is not None:
            self.session.close()
            self.session = None


def assert_arrived(fleet: Fleet, goal: dict[str, float], after: float = -math.inf) -> None:
    """The robots' true final poses (from their records) are at ``goal``, in formation.

    Tolerances: the controller's ``arrive_position`` and ``arrive_heading_deg`` on what the
    daemon saw, plus 2 cm / 1 deg for what it did not see (the last ticks, pose noise); the
    formation within ``stages.back_to_s1``.
    """
    cfg = fleet.cfg
    tracks = fleet.tracks()
    t_end = min(float(tr.t[-1]) for tr in tracks.values())
    assert t_end > after, "no record line after the restart"
    figs = true_formation(cfg, tracks, [t_end])
    assert figs, "no common record time"
    _, fe, centroid, heading = figs[0]
    dist = math.hypot(centroid[0] - goal["x"], centroid[1] - goal["y"])
    assert dist <= cfg.stages.arrive_position + 0.02, (dist, centroid)
    herr = abs(math.degrees(math.remainder(heading - math.radians(goal["theta_deg"]), math.tau)))
    assert herr <= cfg.stages.arrive_heading_deg + 1.0, herr
    assert fe <= cfg.stages.back_to_s1, fe
    for rid, tr in tracks.items():
        assert is_zero(tr.applied[-1]), (rid, tr.applied[-1])


def assert_reformed(fleet: Fleet, after: float, hold_reason: str = "") -> list[dict[str, Any]]:
    """After wall time ``after`` [s] the daemon held, then re-formed (S1) before it moved on.

    The first tick that is not HOLD must be S1, or S2 with the formation error already below
    ``stages.enter_s2`` (S1 then ends in the very tick it starts). Every tick before it is HOLD,
    and the first one's reason contains ``hold_reason``. Returns the ticks after ``after``.
    """
    ticks = [t for t in fleet.daemon_ticks() if t["wall"] > after]
    stages = [t["stage"] for t in ticks]
    first = next(k for k, s in enumerate(stages) if s != "HOLD")
    assert first > 0, "no HOLD before moving on"
    assert hold_reason in ticks[0]["reason"], ticks[0]["reason"]
    move = ticks[first]
    norm = float(np.linalg.norm(move["formation_error"]))
    assert move["stage"] == "S1" or (
        move["stage"] == "S2" and norm < fleet.cfg.stages.enter_s2
    ), (move["stage"], norm)
    return ticks


@pytest.fixture
def make_fleet(tmp_path: Path) -> Iterator[Callable[..., Fleet]]:
    """``make_fleet(overrides=None, driver_args=None, name="fleet", one_process=False) -> Fleet``.

    The fleet is not started; every fleet made is stopped at teardown. ``one_process``: see
    :class:`Fleet`.
    """
    made: list[Fleet] = []

    def make(
        overrides: dict[str, Any] | None = None,
        driver_args: dict[str, list[str]] | None = None,
        name: str = "fleet",
        one_process: bool = False,
    ) -> Fleet:
        folder = tmp_path / name
        folder.mkdir()
        fl = Fleet(
            procs=Procs(folder=folder),
            folder=folder,
            overrides=overrides or {},
            driver_args=driver_args or {},
            one_process=one_process,
        )
        made.append(fl)
        return fl

    yield make
    for fl in made:
        fl.close()


@pytest.fixture(scope="module")
def module_fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fleet]:
    """One started fleet shared by a whole test module (the demo config, no goal).

    Its four drivers are one ``--all`` process: no user of it stops one driver alone.
    """
    folder = tmp_path_factory.mktemp("fleet")
    fl = Fleet(procs=Procs(folder=folder), folder=folder, one_process=True)
    try:
        fl.start()
        yield fl
    finally:
        fl.close()
