"""End-to-end latency: fake driver pose -> daemon tick -> that tick's command, across processes.

The fleet runs as the user runs it: ``fleetd router`` (a free loopback port), ``fleetd run`` and
one ``fleet-driver --backend fake`` per robot, each its own process, over loopback Zenoh with
multicast scouting off. The bench process is an observer only: a Zenoh client subscribed to
``robot/*/pose``, ``robot/*/cmd`` and ``telemetry``, whose callbacks only stamp each sample with
``time.monotonic()`` / ``time.time()`` (one machine clock) and keep it.

Figures, over a window of ``seconds`` while the fleet forms up and drives to its goal:

- **pose-to-command** [ms]: receipt of the command whose ``pose_seq`` is a pose's ``seq`` minus
  receipt of that pose, both at the observer (the first command carrying it);
- **daemon part** [ms]: the command's ``t`` (daemon wall clock when it was published) minus the
  pose's receipt; the rest is transport back;
- **wait for the tick** [ms]: from the pose's receipt to the start of the daemon tick that used
  it (the tick's start = its telemetry ``wall`` minus ``tick_us``), and **tick to command**
  [ms]: from that tick's start to the command's receipt (the tick's work and the transport);
  drivers and daemon tick on the same wall-clock boundaries, so the wait is small: the daemon
  sleeps until the period's last pose is in (at most ``timing.tick_wait_ms`` past the
  boundary) and starts its tick then; a pose that came earlier waits for the last one;
- **loop period jitter** p99 [ms]: ``|period_ms - 1000 / rate_hz|`` of the daemon's telemetry;
- **daemon CPU** [% of one core]: ``utime + stime`` of the daemon process (``/proc/<pid>/stat``)
  over the window, divided by the window's length;
- **the I/O floor's CPU** [% of one core], over the same window: a minimal zenoh-python process
  started in the same run (:mod:`tools.bench.floor`) that subscribes to the fleet's pose, wheels
  and state keys, parses every sample as JSON and puts one JSON command per robot per period on
  keys of its own; the daemon's CPU over the floor's is the ratio of issue 24 (target <= 2x);
- the daemon's own ``step_us`` and ``tick_us`` (telemetry) for reference.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fleetd.config import ZenohConfig, parse_config
from fleetd.demo import (
    Child,
    child_env,
    free_port,
    loopback_config,
    python_cmd,
    wait_port,
)
from fleetd.runtime import keys as K
from fleetd.runtime.session import open_session, zenoh_config
from tools.bench.floor import floor_key
from tools.bench.scenario import Case, polygon

ROOT = Path(__file__).resolve().parents[2]
SQUARE4 = ROOT / "config" / "square4.yaml"
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass
class E2EResult:
    """Figures of one end-to-end run (times [ms], CPU [% of one core]).

    Attributes:
        n: robots.
        rate_hz: daemon loop rate [Hz].
        seconds: measurement window [s].
        latency_ms: pose-to-command latencies.
        daemon_ms: pose receipt to the command's publication stamp.
        wait_ms: pose receipt to the start of the tick that used it.
        work_ms: start of that tick to the command's receipt.
        jitter_ms: ``|period - 1/rate|`` per tick.
        baseline_jitter_ms: the same for an empty loop on the daemon's timer in a process of its
            own over the same window (:mod:`tools.bench.probe`): the machine's own jitter.
        step_us: the daemon's ``Controller.step`` times [us].
        tick_us: the daemon's whole tick work times [us].
        cpu_pct: daemon CPU over the window [% of one core].
        floor_cpu_pct: the I/O floor process's CPU over the same window [% of one core].
        floor_threads: the same by thread (``python`` are its callback threads).
        floor_cmds: commands of the floor received by the observer in the window.
        floor_samples: samples the floor received over its life, per key leaf.
        cpu_threads: the same by thread (``main`` = the control loop; the others are zenoh's
            runtime threads, which also run the subscriber callbacks) [% of one core].
        stages: telemetry stages seen in the window, with counts.
        unmatched: poses of the window whose command never came.
        late_ticks: ticks flagged late in the window.
        load: 1-minute load average at the start and end of the window.
        error: why the run failed, or None.
    """

    n: int
    rate_hz: float
    seconds: float
    latency_ms: list[float] = field(default_factory=list)
    daemon_ms: list[float] = field(default_factory=list)
    wait_ms: list[float] = field(default_factory=list)
    work_ms: list[float] = field(default_factory=list)
    jitter_ms: list[float] = field(default_factory=list)
    baseline_jitter_ms: list[float] = field(default_factory=list)
    step_us: list[float] = field(default_factory=list)
    tick_us: list[float] = field(default_factory=list)
    cpu_pct: float = float("nan")
    cpu_threads: dict[str, float] = field(default_factory=dict)
    floor_cpu_pct: float = float("nan")
    floor_threads: dict[str, float] = field(default_factory=dict)
    floor_cmds: int = 0
    floor_samples: dict[str, int] = field(default_factory=dict)
    stages: dict[str, int] = field(default_factory=dict)
    unmatched: int = 0
    late_ticks: int = 0
    load: tuple[float, float] = (float("nan"), float("nan"))
    error: str | None = None

    @staticmethod
    def _pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    def p(self, what: str, q: float) -> float:
        """``q``-th percentile of the list attribute ``what``."""
        return self._pct(getattr(self, what), q)

    @property
    def floor_ratio(self) -> float:
        """The daemon's CPU over its I/O floor's, same window [-] (NaN without a floor)."""
        if not self.floor_cpu_pct > 0:
            return float("nan")
        return self.cpu_pct / self.floor_cpu_pct


def _fleet_data(n: int, port: int) -> dict[str, Any]:
    """Config data for ``n`` robots: ``config/square4.yaml`` for 4, else a regular polygon."""
    if n == 4:
        data = loopback_config(SQUARE4, port)
    else:
        shape = polygon(n, 2.0)
        weights = [0.0] * n
        weights[0] = 1.0
        robots = [
            {"id": f"r{i + 1}", "start": {"x": float(p[0] - 0.3), "y": float(p[1]),
                                          "theta_deg": 0.0}}
            for i, p in enumerate(shape)
        ]
        ep = f"tcp/127.0.0.1:{port}"
        data = {
            "fleet": f"bench{n}",
            "rate_hz": 50,
            "robots": robots,
            "formation": {"shape": shape.tolist(), "edges": "all", "heading_weights": weights},
            "obstacles": [{"circle": {"center": [6.0, 3.2], "radius": 0.3}}],
            "zenoh": {"mode": "client", "connect": [ep], "router_listen": [ep],
                      "multicast_scouting": False},
        }
    data.pop("state_file", None)
    parse_config(data, f"e2e fleet of {n}")
    return data


def _goal(n: int) -> dict[str, float]:
    if n == 4:
        return {"x": 12.0, "y": -4.0, "theta_deg": 90.0}
    return {"x": 12.0, "y": 0.0, "theta_deg": 20.0}


def _cpu_s(pid: int) -> float:
    """``utime + stime`` of ``pid`` [s]."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """``utime + stime`` [s] of each thread of ``pid``, summed by thread name (``comm``)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except OSError:
            continue
        name, rest = stat.split("(", 1)[1].rsplit(")", 1)
        name = "main" if task.name == str(pid) else name.rstrip("-0123456789") or name
        fields = rest.split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


class _Observer:
    """Stamps every pose, command and telemetry sample on receipt (callbacks do nothing else)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.poses: list[tuple[float, float, str, bytes]] = []
        self.cmds: list[tuple[float, float, str, bytes]] = []
        self.telemetry: list[tuple[float, bytes]] = []
        self.recording = False
        self.last_stage: str | None = None
        self.floor_cmds = 0

    def on(self, kind: str) -> Any:
        store = {"pose": self.poses, "cmd": self.cmds}[kind]

        def cb(sample: Any) -> None:
            mono, wall = time.monotonic(), time.time()
            if self.recording:
                store.append((mono, wall, str(sample.key_expr), sample.payload.to_bytes()))

        return cb

    def on_floor(self, sample: Any) -> None:
        """A command of the I/O floor (counted in the window only)."""
        if self.recording:
            self.floor_cmds += 1

    def on_telemetry(self, sample: Any) -> None:
        mono = time.monotonic()
        raw = sample.payload.to_bytes()
        try:
            self.last_stage = json.loads(raw).get("stage")
        except ValueError:
            return
        if self.recording:
            self.telemetry.append((mono, raw))


class Children:
    """The bench's child processes, each logging to ``<folder>/<name>.log``.

    Args:
        folder: where the logs go.
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.env = child_env()
        self.children: list[Child] = []

    def spawn(self, name: str, cmd: list[str]) -> Child:
        """Start ``cmd`` (see :func:`fleetd.demo.python_cmd`) as child ``name``."""
        path = self.folder / f"{name}.log"
        log = path.open("wb")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=self.env, cwd=str(ROOT))
        c = Child(name=name, proc=proc, log_path=path, log_file=log)
        self.children.append(c)
        return c

    def close(self, session: Any, keep_logs: bool) -> None:
        """End a run (the e2e and site benches): close, stop, clean up.

        Closes the bench's ``session`` (if any), stops every child (:func:`_stop`), and removes
        the folder of logs unless ``keep_logs`` (a failed run keeps them).
        """
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        _stop(self.children)
        if not keep_logs:
            shutil.rmtree(self.folder, ignore_errors=True)

    def router(self, port: int, timeout: float = 30.0) -> Child:
        """Start ``fleetd router`` on ``tcp/127.0.0.1:<port>`` and wait until it listens.

        Raises:
            RuntimeError: it did not listen within ``timeout`` [s].
        """
        r = self.spawn("router", python_cmd("fleetd", "router", "--listen",
                                            f"tcp/127.0.0.1:{port}"))
        if not wait_port(port, timeout, alive=lambda: r.proc.poll() is None):
            raise RuntimeError(f"the router did not listen on {port}:\n{r.tail()}")
        return r


def run_e2e(
    n: int = 4,
    seconds: float = 15.0,
    startup_timeout: float = 90.0,
    settle: float = 1.0,
    progress: Any = None,
    floor: bool = True,
) -> E2EResult:
    """Run router, daemon and ``n`` fake drivers; measure over ``seconds`` of motion.

    The window opens ``settle`` [s] after the fleet entered S2 (it drives to its goal), so that
    the start-up of the processes and the forming up are not in it. With ``floor``, the I/O
    floor process (:mod:`tools.bench.floor`) runs beside the daemon from before the goal, and
    its CPU is measured over the same window.
    """
    say = progress or (lambda _msg: None)
    port = free_port()
    folder = Path(tempfile.mkdtemp(prefix=f"fleetd-bench-e2e{n}-"))
    data = _fleet_data(n, port)
    cfg_path = folder / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    config = parse_config(data)
    keys = K.Keys(config.fleet)
    out = E2EResult(n=n, rate_hz=float(config.rate_hz), seconds=seconds)
    group = Children(folder)
    children, spawn, env = group.children, group.spawn, group.env
    session = None
    obs = _Observer()
    try:
        group.router(port)
        daemon = spawn("daemon", python_cmd("fleetd", "run", "--config", str(cfg_path)))
        for rid in config.robot_ids():
            spawn(f"driver-{rid}", python_cmd("drivers.cli", "--config", str(cfg_path),
                                              "--robot", rid, "--backend", "fake"))
        floor_proc = None
        if floor:
            floor_proc = spawn("floor", python_cmd(
                "tools.bench.floor", "--connect", f"tcp/127.0.0.1:{port}", "--fleet",
                config.fleet, "--robots", ",".join(config.robot_ids()),
                "--rate", f"{config.rate_hz:g}"))
        zc = ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                         multicast_scouting=False)
        session = open_session(zenoh_config(zc), batch_io=False)  # the observer: default policy
        subs = [
            session.declare_subscriber(keys.robot_wildcard("pose"), obs.on("pose")),
            session.declare_subscriber(keys.robot_wildcard("cmd"), obs.on("cmd")),
            session.declare_subscriber(keys.telemetry, obs.on_telemetry),
            # the floor's commands reach a subscriber too, as the daemon's reach the drivers
            session.declare_subscriber(floor_key(config.fleet, "*"), obs.on_floor),
        ]
        say(f"e2e n={n}: waiting for the daemon and {n} drivers")
        deadline = time.monotonic() + startup_timeout
        while obs.last_stage in (None, "HOLD"):
            for c in children:
                if c.proc.poll() is not None:
                    raise RuntimeError(f"{c.name} exited ({c.proc.returncode}):\n{c.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not come up within {startup_timeout:g} s "
                                   f"(stage {obs.last_stage}):\n{daemon.tail()}")
            time.sleep(0.1)
        session.put(keys.goal, json.dumps(_goal(n)))
        while obs.last_stage != "S2":
            if time.monotonic() > deadline:
                raise RuntimeError(f"the fleet did not drive in S2 (stage {obs.last_stage})")
            time.sleep(0.02)
        time.sleep(settle)
        if floor_proc is not None and floor_proc.proc.poll() is not None:
            raise RuntimeError(f"the floor process exited:\n{floor_proc.tail()}")
        say(f"e2e n={n}: measuring {seconds:g} s")
        out.load = (os.getloadavg()[0], float("nan"))
        pid = daemon.proc.pid
        fpid = None if floor_proc is None else floor_proc.proc.pid
        th0, cpu0, t0 = _thread_cpu_s(pid), _cpu_s(pid), time.monotonic()
        fcpu0 = None if fpid is None else _cpu_s(fpid)
        fth0 = {} if fpid is None else _thread_cpu_s(fpid)
        probe = subprocess.Popen(
            python_cmd("tools.bench.probe", "--seconds", f"{seconds:g}",
                       "--rate", f"{config.rate_hz:g}"),
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, cwd=str(ROOT))
        obs.recording = True
        time.sleep(seconds)
        obs.recording = False
        try:
            raw, _ = probe.communicate(timeout=30.0)
            out.baseline_jitter_ms = [float(v) for v in json.loads(raw)["jitter_ms"]]
        except (subprocess.TimeoutExpired, ValueError, KeyError, TypeError):
            probe.kill()
        th1, cpu1, t1 = _thread_cpu_s(pid), _cpu_s(pid), time.monotonic()
        if fpid is not None and fcpu0 is not None:
            out.floor_cpu_pct = 100.0 * (_cpu_s(fpid) - fcpu0) / (t1 - t0)
            out.floor_threads = {
                k: 100.0 * (v - fth0.get(k, 0.0)) / (t1 - t0)
                for k, v in sorted(_thread_cpu_s(fpid).items())
            }
        out.load = (out.load[0], os.getloadavg()[0])
        out.cpu_pct = 100.0 * (cpu1 - cpu0) / (t1 - t0)
        out.floor_cmds = obs.floor_cmds
        out.cpu_threads = {
            k: 100.0 * (v - th0.get(k, 0.0)) / (t1 - t0) for k, v in sorted(th1.items())
        }
        time.sleep(0.2)  # commands of the window's last poses
        for s in subs:
            s.undeclare()
        _analyse(out, obs, keys)
        if floor_proc is not None:
            out.floor_samples = _stop_floor(floor_proc)
    except Exception as exc:
        out.error = f"{exc} (logs in {folder})"
    finally:
        group.close(session, keep_logs=out.error is not None)
    return out


def _analyse(out: E2EResult, obs: _Observer, keys: K.Keys) -> None:
    pose_rx: dict[tuple[str, int], tuple[float, float]] = {}
    for mono, wall, key, raw in obs.poses:
        rid = keys.robot_id_of(key)
        if rid is None:
            continue
        msg = K.parse(K.PoseMsg, raw)
        pose_rx.setdefault((rid, msg.seq), (mono, wall))
    tick_start: dict[int, float] = {}
    for _mono, raw in obs.telemetry:
        line = json.loads(raw)
        if line.get("tick_us") is not None and line.get("wall") is not None:
            tick_start[int(line["tick"])] = float(line["wall"]) - float(line["tick_us"]) / 1e6
    seen: set[tuple[str, int]] = set()
    for mono, wall, key, raw in obs.cmds:
        rid = keys.robot_id_of(key)
        if rid is None:
            continue
        cmd = K.parse(K.CmdMsg, raw)
        if cmd.pose_seq is None:
            continue
        k = (rid, cmd.pose_seq)
        if k in seen or k not in pose_rx:
            continue
        seen.add(k)
        p_mono, p_wall = pose_rx[k]
        out.latency_ms.append((mono - p_mono) * 1e3)
        out.daemon_ms.append((cmd.t - p_wall) * 1e3)
        start = tick_start.get(-1 if cmd.tick is None else cmd.tick)
        if start is not None:
            out.wait_ms.append((start - p_wall) * 1e3)
            out.work_ms.append((wall - start) * 1e3)
    # poses whose command never came, leaving out the window's last 100 ms
    last = max((m for m, _w, _k, _r in obs.poses), default=0.0)
    out.unmatched = sum(1 for k, (m, _w) in pose_rx.items() if k not in seen and m < last - 0.1)
    period = 1e3 / out.rate_hz
    for _mono, raw in obs.telemetry:
        line = json.loads(raw)
        stage = str(line.get("stage"))
        out.stages[stage] = out.stages.get(stage, 0) + 1
        if line.get("period_ms") is not None:
            out.jitter_ms.append(abs(float(line["period_ms"]) - period))
        if line.get("step_us") is not None:
            out.step_us.append(float(line["step_us"]))
        if line.get("tick_us") is not None:
            out.tick_us.append(float(line["tick_us"]))
        out.late_ticks += int(bool(line.get("late")))


def _stop_floor(child: Child) -> dict[str, int]:
    """SIGINT the floor process; return its samples per leaf from its last line (or ``{}``)."""
    child.proc.send_signal(signal.SIGINT)
    try:
        child.proc.wait(10.0)
    except subprocess.TimeoutExpired:
        child.proc.kill()
        child.proc.wait()
    child.log_file.flush()
    try:
        last = child.log_path.read_text().strip().splitlines()[-1]
        return {str(k): int(v) for k, v in json.loads(last)["samples"].items()}
    except (OSError, IndexError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _stop(children: list[Child]) -> None:
    """SIGINT the drivers and the daemon, wait, then the router; kill what does not exit."""
    rest = [c for c in children if c.name != "router"]
    routers = [c for c in children if c.name == "router"]
    for group in (rest, routers):
        for c in group:
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGINT)
        for c in group:
            try:
                c.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()
            c.log_file.close()


def case_label(n: int) -> str:
    """``4 robots (config/square4.yaml)`` or ``20 robots (polygon, all pairs)``."""
    return f"{n} robots (config/square4.yaml)" if n == 4 else f"{n} robots (polygon, all pairs)"


__all__ = ["Case", "E2EResult", "case_label", "run_e2e"]
