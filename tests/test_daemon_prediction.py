"""The daemon's latency compensation (issue 8) over a real loopback router, with delayed robots."""

from __future__ import annotations

import bisect
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from fleetd.config import FleetConfig, load_config
from fleetd.kinematics import integrate_unicycle, wrap_angle
from fleetd.runtime import keys as K
from fleetd.runtime.daemon import Daemon
from fleetd.runtime.record import read_record
from fleetd.sim import override_config
from tests.conftest import Loopback, wait_for
from tests.fleets import poses_on_shape
from tests.zenoh_util import client_conf, free_port

ROOT = Path(__file__).resolve().parents[1]
BASE = load_config(ROOT / "config" / "square4.yaml")
GOAL = {"x": 6.0, "y": -2.0, "theta_deg": 0.0}
AGE = 0.060
"""How old the robots' poses are when they publish them [s]."""


def config(*assignments: str) -> FleetConfig:
    """square4 started in formation (S2 at once), short recovery time, ``PATH=VALUE`` overrides."""
    starts = poses_on_shape(BASE, centroid=(2.5, -2.0), heading=0.0)
    place = [f"robots.{i}.start={{x: {float(x)!r}, y: {float(y)!r}, theta_deg: 0.0}}"
             for i, (x, y, _th) in enumerate(starts)]
    return override_config(BASE, ["watchdog.recover_s=0.3", *place, *assignments])


class DelayedRobots:
    """Ideal unicycles in wall time: each command acts from its receipt on (exact segments).

    Every 20 ms each robot publishes its true pose of ``AGE`` ago (plus Gaussian position noise
    ``noise`` [m]), stamped with that time plus ``clock_offset`` [s] (a robot clock that is off).
    """

    def __init__(self, session: zenoh.Session, cfg: FleetConfig, noise: float = 0.0,
                 clock_offset: float = 0.0) -> None:
        self.s = session
        self.keys = K.Keys(cfg.fleet)
        self.ids = cfg.robot_ids()
        self.n = len(self.ids)
        self.noise = noise
        self.offset = clock_offset
        self.rng = np.random.default_rng(1)
        self.lock = threading.Lock()
        t0 = time.time() - 10.0
        self.seg_t: list[float] = [t0]  # segment start times [s, wall]
        self.seg_p: list[np.ndarray] = [cfg.start_poses().copy()]
        self.seg_u: list[np.ndarray] = [np.zeros((self.n, 2))]
        self.sent: list[tuple[float, int, np.ndarray, np.ndarray]] = []  # (stamp, i, pub, true)
        self.tokens = [session.liveliness().declare_token(self.keys.alive(r)) for r in self.ids]
        self.subs = [session.declare_subscriber(self.keys.cmd(r), self._cmd_cb(i))
                     for i, r in enumerate(self.ids)]
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _cmd_cb(self, i: int) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            msg = K.parse(K.CmdMsg, sample.payload.to_bytes())
            with self.lock:
                now = time.time()
                p = self._at(now)
                u = self.seg_u[-1].copy()
                u[i] = (msg.v, msg.omega)
                self.seg_t.append(now)
                self.seg_p.append(p)
                self.seg_u.append(u)

        return cb

    def _at(self, tau: float) -> np.ndarray:
        k = max(0, bisect.bisect_right(self.seg_t, tau) - 1)
        return integrate_unicycle(self.seg_p[k], self.seg_u[k], tau - self.seg_t[k])

    def true_at(self, tau: float) -> np.ndarray:
        """The true poses ``(n, 3)`` at wall time ``tau`` [s]."""
        with self.lock:
            return self._at(tau)

    def _run(self) -> None:
        seq = 0
        while not self.stop_ev.wait(0.02):
            seq += 1
            stamp = time.time() - AGE
            with self.lock:
                true = self._at(stamp)
            pub = true.copy()
            if self.noise > 0:
                pub[:, :2] += self.rng.normal(0.0, self.noise, (self.n, 2))
            for i, rid in enumerate(self.ids):
                x, y, th = (float(v) for v in pub[i])
                self.sent.append((stamp, i, pub[i].copy(), true[i].copy()))
                self.s.put(self.keys.pose(rid), json.dumps(
                    {"t": stamp + self.offset, "seq": seq, "x": x, "y": y, "theta": th}))

    def close(self) -> None:
        self.stop_ev.set()
        self.thread.join(2)
        for t in self.tokens:
            t.undeclare()
        for s in self.subs:
            s.undeclare()


class Rig:
    """Delayed robots, a daemon in a background thread (recording), an operator session."""

    def __init__(self, lb: Loopback, cfg: FleetConfig, tmp: Path, **robots: Any) -> None:
        self.cfg = cfg
        self.keys = K.Keys(cfg.fleet)
        self.sessions = [lb.client() for _ in range(3)]
        self.robots = DelayedRobots(self.sessions[0], cfg, **robots)
        self.record = tmp / "record.jsonl"
        self.daemon = Daemon(cfg, self.sessions[1], record=self.record)
        self.op = self.sessions[2]
        self.last: dict[str, Any] = {}
        self.final_status: dict[str, Any] = {}
        self._tel = self.op.declare_subscriber(self.keys.telemetry, self._on_tel)
        self.daemon.start()
        self.closed = False

    def _on_tel(self, sample: zenoh.Sample) -> None:
        self.last = json.loads(sample.payload.to_bytes())

    def drive(self, seconds: float) -> list[dict[str, Any]]:
        """Send the goal, let the fleet move for ``seconds`` [s], stop; the record's ticks."""
        wait_for(lambda: self.last.get("stage") == "IDLE", 10.0, what="IDLE")
        self.op.put(self.keys.goal, json.dumps(GOAL))
        wait_for(lambda: self.last.get("stage") in ("S1", "S2"), 10.0, what="S1/S2")
        time.sleep(seconds)
        self.final_status = self.status()
        self.daemon.stop()
        return read_record(self.record).ticks

    def status(self) -> dict[str, Any]:
        replies = list(self.op.get(self.keys.status, timeout=5.0))
        assert replies and replies[0].ok is not None
        return dict(json.loads(replies[0].ok.payload.to_bytes()))

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.daemon.stop()
        self.robots.close()
        self._tel.undeclare()
        for s in self.sessions:
            s.close()


@pytest.fixture
def rig(loopback: Loopback, tmp_path: Path) -> Iterator[Callable[..., Rig]]:
    made: list[Rig] = []

    def make(cfg: FleetConfig, **robots: Any) -> Rig:
        r = Rig(loopback, cfg, tmp_path, **robots)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def moving(ticks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ticks with a control step in S1 or S2."""
    return [t for t in ticks if t["stage"] in ("S1", "S2") and t["horizon"] is not None]


def pose_errors(robots: DelayedRobots, ticks: list[dict[str, Any]], key: str) -> np.ndarray:
    """Position error of ``key``'s poses against the truth at each tick's target time [m]."""
    out = []
    for t in ticks:
        true = robots.true_at(float(t["target_time"]))
        p = np.asarray(t[key], dtype=float)
        out.append(np.linalg.norm(p[:, :2] - true[:, :2], axis=1))
    return np.concatenate(out)


def test_telemetry_carries_horizon_and_predicted_poses(rig: Callable[..., Rig]) -> None:
    """Poses 60 ms old: horizon = their age + half a tick; predicted poses near the truth."""
    r = rig(config())
    ticks = r.drive(2.0)
    mv = moving(ticks)
    assert len(mv) > 30
    assert all(t["prediction"] == "latency" for t in ticks)
    h = np.array([t["horizon"] for t in mv])  # (T, n) [s]
    # The age of a pose (60 ms at publication, plus up to a tick and transport) + half a tick.
    assert h.min() >= AGE + 0.010 - 2e-3 and h.max() < AGE + 0.010 + 0.2
    held = [t for t in ticks if t["stage"] == "HOLD"]
    assert held and all(t["horizon"] is None and t["predicted"] is None for t in held)
    raw = pose_errors(r.robots, mv, "poses")
    pred = pose_errors(r.robots, mv, "predicted")
    assert float(np.median(raw)) > 0.01  # the fleet moves: 70 ms old poses are centimetres off
    assert float(np.median(pred)) < 0.25 * float(np.median(raw))
    th_err = [wrap_angle(np.asarray(t["predicted"])[:, 2]
                         - r.robots.true_at(t["target_time"])[:, 2]) for t in mv]
    assert float(np.median(np.abs(th_err))) < 0.01  # [rad]
    st = r.final_status["prediction"]
    assert st["mode"] == "latency" and st["clocks_synced"] is True and st["filter"] is None


def test_unsynced_clocks_use_receipt_time_and_pose_latency(rig: Callable[..., Rig]) -> None:
    """clocks_synced false: a robot clock 1000 s off is ignored; receipt - pose_latency_ms used."""
    cfg = config("timing.clocks_synced=false", f"timing.pose_latency_ms={AGE * 1e3:g}")
    r = rig(cfg, clock_offset=-1000.0)
    ticks = r.drive(1.5)
    mv = moving(ticks)
    assert len(mv) > 20
    h = np.array([t["horizon"] for t in mv])
    assert h.min() >= AGE + 0.010 - 2e-3 and h.max() < AGE + 0.010 + 0.2
    pred = pose_errors(r.robots, mv, "predicted")
    raw = pose_errors(r.robots, mv, "poses")
    assert float(np.median(pred)) < 0.3 * float(np.median(raw))
    assert r.final_status["prediction"]["clocks_synced"] is False


def test_prediction_none_passes_the_received_poses(rig: Callable[..., Rig]) -> None:
    """prediction: none (the paper's method): the controller gets the poses as received."""
    r = rig(config("prediction=none"))
    ticks = r.drive(1.0)
    mv = moving(ticks)
    assert mv and all(t["prediction"] == "none" for t in ticks)
    for t in mv:
        assert t["predicted"] == t["poses"] and not any(t["horizon"])


def test_commands_published_are_recorded_zeros_included(rig: Callable[..., Rig]) -> None:
    """The command history holds what was published: zeros while idle and after an e-stop."""
    r = rig(config())
    wait_for(lambda: r.last.get("stage") == "IDLE", 10.0, what="IDLE")
    hist = r.daemon.pipeline.predictor.history
    assert len(hist) > 0 and not hist.newest().any()
    r.op.put(r.keys.goal, json.dumps(GOAL))
    wait_for(lambda: r.daemon.pipeline.predictor.history.newest().any(), 10.0, what="motion")
    r.op.put(r.keys.estop, b"{}")
    wait_for(lambda: r.last.get("stage") == "STOPPED", 10.0, what="STOPPED")
    assert not hist.newest().any()


def test_filter_in_the_daemon_smooths_noisy_poses(rig: Callable[..., Rig]) -> None:
    """filter.enabled: telemetry has the filtered poses, nearer the truth than the raw ones."""
    r = rig(config("filter.enabled=true"), noise=0.02)
    ticks = r.drive(2.0)
    mv = moving(ticks)
    assert len(mv) > 30 and all("filtered" in t for t in ticks)
    # Each tick's raw pose of robot i is one the robots sent: its truth is known.
    truth = {tuple(np.round(p, 12)): tr for _s, _i, p, tr in r.robots.sent}
    raw_e, fil_e = [], []
    for t in mv[25:]:  # after the filter's first second
        for i in range(len(t["poses"])):
            tr = truth.get(tuple(np.round(np.asarray(t["poses"][i]), 12)))
            if tr is None:
                continue
            raw_e.append(np.linalg.norm(np.asarray(t["poses"][i][:2]) - tr[:2]))
            fil_e.append(np.linalg.norm(np.asarray(t["filtered"][i][:2]) - tr[:2]))
    assert len(raw_e) > 50
    rms_raw = float(np.sqrt(np.mean(np.square(raw_e))))
    assert float(np.sqrt(np.mean(np.square(fil_e)))) < 0.7 * rms_raw
    stats = r.final_status["prediction"]["filter"]
    assert min(stats["accepted"]) > 50


@pytest.mark.slow
def test_processes_with_pose_and_command_latency(
    procs: Any, write_config: Callable[..., Path], tmp_path: Path
) -> None:
    """Router, daemon, four fake drivers as processes; poses 60 ms old, commands 20 ms late.

    The daemon's record shows each tick's horizon (pose age + expected command latency + half a
    tick) and the fleet arrives in formation.
    """
    from tests.test_integration import SHORT_GOAL, cli_status, start_fleet

    port = free_port()
    path = write_config(port, {"fake": {"pose_latency_ms": 60, "latency_ms": 20},
                               "timing": {"cmd_latency_ms": 20}})
    start_fleet(procs, path, port, tmp_path)
    with zenoh.open(client_conf(port)) as op:
        op.put("fleet/demo/goal", json.dumps(SHORT_GOAL))
    final = wait_for(lambda: (s := cli_status(port)) and s["stage"] == "ARRIVED" and s, 60.0,
                     interval=0.5, what="ARRIVED")
    assert final["prediction"]["mode"] == "latency" and final["prediction"]["cmd_latency_ms"] == 20
    procs.stop_all()
    ticks = read_record(tmp_path / "record.jsonl").ticks
    mv = moving(ticks)
    assert len(mv) > 50
    h = np.array([t["horizon"] for t in mv])
    lead = 0.060 + 0.020 + 0.010  # pose age at publication + command latency + half a tick [s]
    assert h.min() >= lead - 2e-3 and float(np.median(h)) < lead + 0.05
    assert max(t["formation_error_max"] for t in mv if t["stage"] == "S2") < 0.05
