"""The daemon's tick under load: back-to-back 50-obstacle replans and an MCAP record (issue 20.7).

``python -m tools.bench.tick_load [--seconds S] [--obstacles K] [--keep]``

A ``fleetd router`` and the fake drivers of ``config/square4.yaml`` (``fleet-driver --all``) run
as processes on a free loopback port; the daemon runs in this process (so that the bench can
hand its planning worker the replans) with an MCAP record, exactly as ``fleetd run --record
FILE.mcap`` would. Once the fleet drives in S2 towards a goal 15 m away, two windows of
``--seconds`` each, in the same run:

1. **baseline**: the MCAP record running, nothing else;
2. **loaded**: the same, plus replans planned back to back on a second planning worker of the
   daemon's kind (``planning.worker``: a planner process forked from the daemon's, or
   ``--worker thread``), with the daemon's planner, each over the map plus ``--obstacles`` (50)
   sensed points: what a stall's replan does, but all the time instead of once per goal.

Each window's figures: **work** p50 / p99 / max [us], the time :meth:`Daemon.tick` takes (from
the snapshot to the status, commands, telemetry and the record's queue: timed around the call
by the bench), and from the record's own tick lines ``tick_us`` (the daemon's figure: from the
start, when the period's last pose is in or ``timing.tick_wait_ms`` after the deadline, to the
commands sent), late ticks and the period's jitter p99. The target: the loaded window's work
p99 under half the period (10 ms at 50 Hz). The baseline window of the same run shows what the
machine itself costs (on a machine shared with other jobs, preemption is in every figure). It
also prints how long one replan took: what a tick would have lasted with the planning in it.
Exit 0 when the target is met, 1 when not, 2 when the run failed.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from fleetd.config import ZenohConfig, parse_config
from fleetd.demo import free_port, loopback_config, python_cmd
from fleetd.runtime import keys as K
from fleetd.runtime.daemon import Daemon
from fleetd.runtime.plan_worker import PlanRequest, make_worker
from fleetd.runtime.record import read_record
from fleetd.runtime.session import open_session, zenoh_config
from tools.bench.e2e import SQUARE4, Children

GOAL = {"x": 22.0, "y": -2.0, "theta_deg": 0.0}
"""About 20 m from the square's start: S2 for the whole measurement."""
SENSED_BOX = ((6.0, 20.0), (4.0, 9.0))
"""The replans' sensed points: x range, and distance range beside the goal's line y [m]."""


@dataclass
class Window:
    """One window's tick figures [us]: the work (timed by the bench) and the record's."""

    name: str
    ticks: int = 0
    work_p50_us: float = float("nan")
    work_p99_us: float = float("nan")
    work_max_us: float = float("nan")
    p50_us: float = float("nan")
    p99_us: float = float("nan")
    max_us: float = float("nan")
    late: int = 0
    jitter_p99_ms: float = float("nan")
    stages: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        """Two lines of the table."""
        return [
            f"{self.name:<9} ticks {self.ticks:5d}  work p50 {self.work_p50_us:6.0f}  p99 "
            f"{self.work_p99_us:6.0f}  max {self.work_max_us:6.0f} us",
            f"{'':<9} record: tick_us p50 {self.p50_us:6.0f}  p99 {self.p99_us:6.0f}  max "
            f"{self.max_us:6.0f} us  late {self.late:3d}  period jitter p99 "
            f"{self.jitter_p99_ms:5.2f} ms  stages {self.stages}",
        ]


def window(name: str, ticks: list[dict], work: list[tuple[float, float]], t0: float,
           t1: float, period_ms: float) -> Window:
    """The figures of the ticks whose wall time is in ``[t0, t1)`` [s].

    Args:
        name: the window's name.
        ticks: the record's tick lines.
        work: ``(wall time [s], Daemon.tick duration [s])`` per tick, timed by the bench.
        t0: the window's start [s].
        t1: its end [s].
        period_ms: the loop's period [ms].
    """
    sel = [t for t in ticks if t0 <= float(t.get("wall") or 0.0) < t1]
    ws = np.array([d for t, d in work if t0 <= t < t1], dtype=float) * 1e6
    w = Window(name, len(sel) or len(ws))
    if len(ws):
        w.work_p50_us, w.work_p99_us, w.work_max_us = (
            float(v) for v in np.percentile(ws, [50, 99, 100]))
    us = np.array([t["tick_us"] for t in sel if t.get("tick_us") is not None], dtype=float)
    if len(us):
        w.p50_us, w.p99_us, w.max_us = (float(v) for v in np.percentile(us, [50, 99, 100]))
    w.late = sum(bool(t.get("late")) for t in sel)
    per = np.array([t["period_ms"] for t in sel if t.get("period_ms") is not None], dtype=float)
    if len(per):
        w.jitter_p99_ms = float(np.percentile(np.abs(per - period_ms), 99))
    for t in sel:
        w.stages[t["stage"]] = w.stages.get(t["stage"], 0) + 1
    return w


class Replans:
    """Plans back to back on a planning worker, each with ``count`` sensed points."""

    def __init__(self, daemon: Daemon, count: int, seed: int = 7) -> None:
        self.daemon = daemon
        assert daemon.planning.planner is not None
        self.worker = make_worker(daemon.planning.planner, daemon.config.planning.worker)
        self.count = count
        self.rng = np.random.default_rng(seed)
        self.seconds: list[float] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="bench-replans", daemon=True)

    def _request(self) -> PlanRequest:
        planning = self.daemon.planning
        view = self.daemon.last_line
        c = np.asarray(view.get("centroid") if view.get("centroid") is not None else [0, 0])
        # points off the straight line to the goal (a path exists): the replan's sensed cloud
        side = self.rng.choice([-1.0, 1.0], self.count)
        (x0, x1), (d0, d1) = SENSED_BOX
        pts = np.column_stack([self.rng.uniform(x0, x1, self.count),
                               GOAL["y"] + side * self.rng.uniform(d0, d1, self.count)])
        here = (float(c[0]), float(c[1]), 0.0)
        return PlanRequest(here, ((GOAL["x"], GOAL["y"], 0.0),), pts, planning.point_radius)

    def _run(self) -> None:
        worker = self.worker
        try:
            while not self.stop.is_set():
                worker.submit(self._request())
                worker.wait(30.0)
                done = worker.poll()
                if done is not None and done.error is None:
                    self.seconds.append(done.seconds)
        finally:
            worker.close()


def run(seconds: float, obstacles: int, keep: bool, record_kind: str = "mcap",
        worker: str | None = None) -> int:
    """Run the bench; returns the exit code."""
    port = free_port()
    folder = Path(tempfile.mkdtemp(prefix="fleetd-bench-tick-load-"))
    data = loopback_config(SQUARE4, port)
    data.pop("state_file", None)
    if worker is not None:
        data["planning"] = {**data.get("planning", {}), "worker": worker}
    cfg_path = folder / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    config = parse_config(data)
    keys = K.Keys(config.fleet)
    group = Children(folder)
    session = None
    daemon: Daemon | None = None
    record = folder / f"load.{record_kind}"
    threads: dict[str, float] = {}
    ok = False
    try:
        group.router(port)
        group.spawn("drivers", python_cmd("drivers.cli", "--config", str(cfg_path), "--all",
                                          "--backend", "fake"))
        zc = ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                         multicast_scouting=False)
        session = open_session(zenoh_config(zc))
        daemon = Daemon(config, session, record=None if record_kind == "none" else record)
        work: list[tuple[float, float]] = []
        tick = daemon.tick

        def timed_tick() -> dict:
            t = time.perf_counter()
            line = tick()
            work.append((time.time(), time.perf_counter() - t))
            return line

        daemon.tick = timed_tick  # type: ignore[method-assign]
        daemon.start()
        deadline = time.monotonic() + 90.0
        while daemon.stage != "IDLE":
            if time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not come up: {daemon.stage}: {daemon.reason}")
            time.sleep(0.1)
        session.put(keys.goal, json.dumps(GOAL))
        while daemon.stage != "S2":
            if time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not reach S2: {daemon.stage}")
            time.sleep(0.05)
        time.sleep(1.0)
        t0 = time.time()
        cpu0 = _thread_cpu()
        time.sleep(seconds)
        cpu1 = _thread_cpu()
        threads = {k: 100.0 * (v - cpu0.get(k, 0.0)) / seconds for k, v in cpu1.items()}
        t1 = time.time()
        replans = Replans(daemon, obstacles)
        replans.thread.start()
        time.sleep(seconds)
        t2 = time.time()
        replans.stop.set()
        replans.thread.join(30.0)
        daemon.stop()
        daemon = None
        ticks = read_record(record).ticks if record_kind != "none" else []
        period_ms = 1e3 / config.rate_hz
        base = window("baseline", ticks, work, t0, t1, period_ms)
        load = window("loaded", ticks, work, t1, t2, period_ms)
        rs = replans.seconds
        print(f"tools.bench.tick_load: square4, {config.rate_hz:g} Hz, {record_kind} record, "
              f"planning.worker {config.planning.worker}, "
              f"{seconds:g} s windows, load average {__import__('os').getloadavg()[0]:.1f}")
        print("\n".join([*base.lines(), *load.lines()]))
        print(f"baseline: this process (daemon, its Zenoh threads, the record writer) used "
              f"{sum(threads.values()):.0f} % of a core")
        if rs:
            print(f"replans   {len(rs)} back to back on the planning worker, {obstacles} sensed "
                  f"points each: median {1e3 * float(np.median(rs)):.0f} ms, max "
                  f"{1e3 * max(rs):.0f} ms (a tick with the replan in it would last that long)")
        target = 0.5 * period_ms * 1e3
        ok = load.work_p99_us < target and bool(rs)
        print(f"target: loaded work p99 < half the period ({target:.0f} us): "
              f"{'met' if ok else 'NOT met'} (loaded / baseline p99: "
              f"{load.work_p99_us / base.work_p99_us:.2f})")
        return 0 if ok else 1
    except Exception as exc:
        print(f"tools.bench.tick_load: failed: {exc} (logs in {folder})", file=sys.stderr)
        keep = True
        return 2
    finally:
        if daemon is not None:
            daemon.stop()
        group.close(session, keep_logs=keep)
        if not keep:
            shutil.rmtree(folder, ignore_errors=True)


def _thread_cpu() -> dict[str, float]:
    """CPU time of each thread of this process by name [s] (Linux ``/proc``)."""
    import os

    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                stat = f.read()
            with open(f"/proc/self/task/{tid}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m tools.bench.tick_load``."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.tick_load", description=__doc__)
    p.add_argument("--seconds", type=float, default=8.0, help="length of each window [s] (8)")
    p.add_argument("--obstacles", type=int, default=50, help="sensed points per replan (50)")
    p.add_argument("--keep", action="store_true", help="keep the run's folder (logs, record)")
    p.add_argument("--record", choices=["mcap", "jsonl", "none"], default="mcap",
                   help="the record's format (mcap; none: no record, for comparison)")
    p.add_argument("--worker", choices=["process", "thread"], default=None,
                   help="planning.worker (default: the config's, process)")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.obstacles < 1:
        print("--seconds must be > 0 and --obstacles >= 1", file=sys.stderr)
        return 2
    return run(args.seconds, args.obstacles, args.keep, args.record, args.worker)


if __name__ == "__main__":
    sys.exit(main())
