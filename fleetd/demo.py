"""``fleetd demo``: the whole fleet as real processes over loopback Zenoh, to the goal and back.

It starts ``fleetd router`` (on a free port unless ``--port`` is given), ``fleetd run`` and one
``fleet-driver --backend fake`` per robot as subprocesses of the venv's interpreter, with a copy
of the config pointing every process at that router (``<out>/fleet.yaml``). Once the daemon's
status says IDLE (every robot fresh) it puts the goal on ``fleet/<fleet>/goal``, shows the
progress on one live line (stage, distance to the goal, formation error; plain lines when
stdout is not a terminal), waits
for ARRIVED, stops every process with SIGINT (daemon first, router last) and exits 0.

Exit codes: 0 arrived and everything stopped cleanly; 1 timeout, a crashed or unclean child, or a
rejected goal (the reason on stderr, the children's logs in the run folder); 2 bad arguments or
config; 130 interrupted. Outputs in ``runs/demo-<timestamp>/`` (or ``--out``): ``record.jsonl``
(the daemon's record), ``driver-<id>.jsonl`` (each fake driver's record), ``*.log`` (every
process's stderr) and ``plots/`` when ``fleetd plot`` is available.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml

from fleetd.config import load_config, parse_config
from fleetd.errors import ConfigError, FleetError, MessageError

DRIVER_MODES = ("per-robot", "one-process")
"""``fleetd demo --drivers``: a process per robot, or every robot's driver in one process."""
PAPER_GOAL = (12.0, -4.0, 90.0)
"""The paper's experiment goal: centroid (12, -4) [m], heading 90 [deg]."""
STOP_WAIT_S = 5.0
"""How long each child may take to exit after SIGINT before it is killed [s]."""


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fleetd demo [--config C] [--goal X Y THETA_DEG] [--timeout S] [--port N] [--out DIR]``."""
    p = sub.add_parser(
        "demo",
        help="run router, daemon and fake drivers as processes and drive to a goal",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    p.add_argument("--config", "-c", default="config/square4.yaml", help="fleet config (YAML)")
    p.add_argument(
        "--goal",
        nargs=3,
        type=float,
        metavar=("X", "Y", "THETA_DEG"),
        default=list(PAPER_GOAL),
        help="goal centroid [m] and heading [deg] (default: the paper's 12 -4 90)",
    )
    p.add_argument("--timeout", type=float, default=300.0, help="give up after S seconds")
    p.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one)")
    p.add_argument("--out", help="output folder (default runs/demo-<timestamp>)")
    p.add_argument("--no-plots", action="store_true", help="do not draw plots")
    p.add_argument(
        "--drivers",
        choices=DRIVER_MODES,
        default="per-robot",
        help="one fleet-driver process per robot (default), or all robots in one process",
    )
    p.add_argument(
        "--record",
        metavar="FILE.jsonl|FILE.mcap",
        help="the daemon's record (default <out>/record.jsonl; .mcap: MCAP with the live view's "
        "channels)",
    )
    from fleetd.args import add_foxglove, add_foxglove_operator

    add_foxglove(p)
    add_foxglove_operator(p)
    p.set_defaults(func=cmd_demo)
    return p


def free_port() -> int:
    """Return a TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float, alive: Any = None) -> bool:
    """Wait until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if alive is not None and not alive():
            return False
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


def loopback_config(config_path: str | Path, port: int) -> dict[str, Any]:
    """Load the config at ``config_path``, every process pointed at ``tcp/127.0.0.1:<port>``.

    Multicast scouting off, no state file (a demo always starts fresh).

    Raises:
        ConfigError: the config cannot be read or is invalid.

    """
    path = Path(config_path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the config must be a mapping")
    ep = f"tcp/127.0.0.1:{port}"
    zen = dict(data.get("zenoh") or {})
    zen.update(
        {"mode": "client", "connect": [ep], "router_listen": [ep], "multicast_scouting": False}
    )
    data["zenoh"] = zen
    data.pop("state_file", None)
    cfg = parse_config(data, str(path), path.parent)
    if cfg.map is not None:  # issue 21: the copy lives elsewhere, so the map's path is absolute
        data["map"] = cfg.map.model_dump(mode="json")
    return data


@dataclass
class Child:
    """One fleet process started by the demo."""

    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]

    def tail(self, lines: int = 8) -> str:
        """Return the last lines of its log."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


def python_cmd(module: str, *args: str) -> list[str]:
    """``<venv python> -m <module> args...``."""
    return [sys.executable, "-m", module, *args]


def child_env() -> dict[str, str]:
    """Environment of the children: unbuffered output, one BLAS thread, this package importable."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    env.pop("NOTIFY_SOCKET", None)
    return env


@dataclass
class Progress:
    """Prints the status on one live line (a terminal) or as plain lines (a pipe or file)."""

    stream: IO[str] = field(default_factory=lambda: sys.stdout)
    every_s: float = 1.0
    _last: float = -math.inf
    _last_stage: str | None = None
    _width: int = 0

    @property
    def tty(self) -> bool:
        """Whether the stream is a terminal."""
        return bool(getattr(self.stream, "isatty", lambda: False)())

    def show(self, t: float, status: dict[str, Any]) -> None:
        """Show one status (``t``: seconds since the goal was sent)."""
        stage = str(status.get("stage"))
        dist = status.get("distance_to_goal")
        fe = status.get("formation_error_max")
        text = (
            f"t {t:6.1f} s  stage {stage:<12} distance to goal "
            f"{'-' if dist is None else f'{dist:6.2f}'} m  formation error "
            f"{'-' if fe is None else f'{fe:.4f}'} m"
        )
        if stage in ("HOLD", "STOPPED") or status.get("reason", "").startswith("formed up"):
            text += f"  ({status.get('reason')})"
        if self.tty:
            pad = max(0, self._width - len(text))
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
            self.stream.flush()
        elif t - self._last >= self.every_s or stage != self._last_stage:
            self.stream.write(text + "\n")
            self.stream.flush()
            self._last = t
        self._last_stage = stage

    def end(self) -> None:
        """Finish the live line."""
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()


class DemoError(FleetError):
    """The demo could not finish: a child crashed, the goal was rejected, or it timed out."""


class Demo:
    """Runs the fleet as processes over loopback Zenoh and drives it to one goal.

    Args:
        config_path: the fleet config.
        goal: ``(x [m], y [m], theta [deg])``.
        timeout: seconds to wait for ARRIVED after the goal was sent [s].
        port: the router's port on 127.0.0.1 (None: a free one).
        out: the output folder (None: ``runs/demo-<timestamp>``).
        plots: draw plots with ``fleetd plot`` when it exists.
        stream: where the progress goes.
        drivers: ``per-robot`` (one ``fleet-driver`` process per robot) or ``one-process``
            (``fleet-driver --all``: every robot's driver in one process).
        record: the daemon's record (None: ``<out>/record.jsonl``; ``.mcap``: MCAP, a free name).
        foxglove: ``[HOST:]PORT`` of the daemon's live Foxglove server (``fleetd run
            --foxglove``), or None.
        foxglove_operator: the server takes goals and cancel/resume/confirm from its clients
            (``fleetd run --foxglove-operator``).

    """

    def __init__(
        self,
        config_path: str | Path,
        goal: tuple[float, float, float] = PAPER_GOAL,
        *,
        timeout: float = 300.0,
        port: int | None = None,
        out: str | Path | None = None,
        plots: bool = True,
        stream: IO[str] | None = None,
        drivers: str = "per-robot",
        record: str | Path | None = None,
        foxglove: str | None = None,
        foxglove_operator: bool = False,
    ) -> None:
        if drivers not in DRIVER_MODES:
            raise ConfigError(f"--drivers must be one of {list(DRIVER_MODES)}, got {drivers!r}")
        self.drivers = drivers
        self.port = port if port is not None else free_port()
        self.data = loopback_config(config_path, self.port)
        self.config = parse_config(self.data, str(config_path))
        self.goal = tuple(float(v) for v in goal)
        if not all(math.isfinite(v) for v in self.goal):
            raise ConfigError(f"--goal must be finite numbers, got {list(goal)}")
        if not timeout > 0:
            raise ConfigError(f"--timeout must be positive, got {timeout}")
        from fleetd.runtime.goal_gate import GoalGate

        self.goal_payload = json.dumps(
            {"x": self.goal[0], "y": self.goal[1], "theta_deg": self.goal[2]}
        ).encode()
        try:
            GoalGate(self.config).parse(self.goal_payload)
        except MessageError as exc:
            raise ConfigError(f"--goal rejected: {exc}") from None
        self.timeout = timeout
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        self.out = Path(out) if out else Path("runs") / f"demo-{stamp}"
        self.plots = plots
        self.stream = stream if stream is not None else sys.stdout
        self.children: list[Child] = []
        self.record_path = self.out / "record.jsonl"
        if record is not None:
            from fleetd.runtime.record import free_path

            mcap = str(record).lower().endswith(".mcap")
            self.record_path = free_path(record) if mcap else Path(record)
        self.foxglove = foxglove
        self.foxglove_operator = bool(foxglove_operator)
        if self.foxglove_operator and foxglove is None:
            raise ConfigError("--foxglove-operator needs --foxglove [HOST:]PORT")
        if foxglove is not None:
            from fleetd.args import parse_hostport
            from fleetd.view.foxglove import require_foxglove

            parse_hostport(foxglove)  # bad input: exit 2 before anything starts
            require_foxglove()
        self._status: dict[str, Any] | None = None
        self._status_lock = threading.Lock()
        self._interrupted = threading.Event()

    # ------------------------------------------------------------------ children
    def _spawn(self, name: str, cmd: list[str]) -> Child:
        log_path = self.out / f"{name}.log"
        f = log_path.open("wb")
        proc = subprocess.Popen(
            cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=child_env()
        )
        child = Child(name=name, proc=proc, log_path=log_path, log_file=f)
        self.children.append(child)
        return child

    def _check_children(self) -> None:
        for c in self.children:
            code = c.proc.poll()
            if code is not None:
                raise DemoError(f"{c.name} exited with code {code} (log {c.log_path}):\n{c.tail()}")

    def stop_all(self) -> list[str]:
        """SIGINT every child (daemon, drivers, router, in that order); returns the problems."""
        problems: list[str] = []
        order = sorted(
            self.children,
            key=lambda c: 0 if c.name == "daemon" else (2 if c.name == "router" else 1),
        )
        groups = [[c for c in order if c.name == "daemon"]]
        groups.append([c for c in order if c.name.startswith("driver")])
        groups.append([c for c in order if c.name == "router"])
        for group in groups:
            for c in group:
                if c.proc.poll() is None:
                    c.proc.send_signal(signal.SIGINT)
            for c in group:
                try:
                    code = c.proc.wait(STOP_WAIT_S)
                except subprocess.TimeoutExpired:
                    c.proc.kill()
                    c.proc.wait()
                    problems.append(f"{c.name} did not stop within {STOP_WAIT_S:g} s (killed)")
                    continue
                if code != 0:
                    problems.append(f"{c.name} exited with code {code} (log {c.log_path})")
        for c in self.children:
            c.log_file.close()
        return problems

    # ------------------------------------------------------------------ the run
    def _on_status(self, sample: Any) -> None:
        try:
            data = json.loads(sample.payload.to_bytes())
        except (ValueError, TypeError):
            return
        if isinstance(data, dict):
            with self._status_lock:
                self._status = data

    def status(self) -> dict[str, Any] | None:
        """Return the latest status received from the daemon."""
        with self._status_lock:
            return self._status

    def run(self) -> int:
        """Run the demo; returns the exit code."""
        self.out.mkdir(parents=True, exist_ok=True)
        cfg_path = self.out / "fleet.yaml"
        cfg_path.write_text(yaml.safe_dump(self.data, sort_keys=False))
        cfg = str(cfg_path)
        ep = f"tcp/127.0.0.1:{self.port}"
        print(
            f"fleetd demo: fleet {self.config.fleet!r}, {len(self.config.robots)} robots, "
            f"goal ({self.goal[0]:g}, {self.goal[1]:g}, {self.goal[2]:g} deg), router {ep}, "
            f"output {self.out}",
            file=self.stream,
            flush=True,
        )
        code = 1
        session = None
        try:
            router = self._spawn("router", python_cmd("fleetd", "router", "--config", cfg))
            if not wait_port(self.port, 10.0, lambda: router.proc.poll() is None):
                self._check_children()
                raise DemoError(f"the router did not listen on {ep} within 10 s")
            if self.drivers == "one-process":  # records: driver-<id>.jsonl, as per robot
                self._spawn(
                    "drivers",
                    python_cmd(
                        "drivers.cli",
                        "--config",
                        cfg,
                        "--all",
                        "--backend",
                        "fake",
                        "--record",
                        str(self.out / "driver-{robot}.jsonl"),
                    ),
                )
            for rid in self.config.robot_ids() if self.drivers == "per-robot" else ():
                self._spawn(
                    f"driver-{rid}",
                    python_cmd(
                        "drivers.cli",
                        "--config",
                        cfg,
                        "--robot",
                        rid,
                        "--backend",
                        "fake",
                        "--record",
                        str(self.out / f"driver-{rid}.jsonl"),
                    ),
                )
            live = ["--foxglove", self.foxglove] if self.foxglove else []
            live += ["--foxglove-operator"] if self.foxglove_operator else []
            self._spawn(
                "daemon",
                python_cmd(
                    "fleetd", "run", "--config", cfg, "--record", str(self.record_path), *live
                ),
            )
            session = self._open_session()
            code = self._drive(session)
        except DemoError as exc:
            print(f"\nfleetd demo: {exc}", file=sys.stderr)
            code = 1
        except KeyboardInterrupt:
            print("\nfleetd demo: interrupted", file=sys.stderr)
            code = 130
        finally:
            if session is not None:
                try:
                    session.close()
                except Exception:
                    pass
            problems = self.stop_all()
        if problems:
            for p in problems:
                print(f"fleetd demo: {p}", file=sys.stderr)
            if code == 0:
                code = 1
        if code == 0:
            self._summary()
            if self.plots:
                self._plot()
        return code

    def _open_session(self) -> Any:
        import zenoh

        from fleetd.runtime.keys import Keys
        from fleetd.runtime.session import open_session, zenoh_config

        session = open_session(zenoh_config(self.config.zenoh))
        keys = Keys(self.config.fleet)
        self._keys = keys
        self._sub = session.declare_subscriber(keys.status, self._on_status)
        self._zenoh = zenoh
        return session

    def _drive(self, session: Any) -> int:
        keys = self._keys
        progress = Progress(stream=self.stream)
        # 1. the fleet is up when the daemon's status says IDLE: every robot fresh, so that the
        # goal is planned from measured poses (a goal is refused while a robot lacks one)
        deadline = time.monotonic() + 60.0
        while (self.status() or {}).get("stage") != "IDLE":
            self._check_children()
            if time.monotonic() > deadline:
                st = self.status()
                if st is None:
                    raise DemoError("no status from the daemon within 60 s")
                raise DemoError(
                    f"the fleet did not come up within 60 s: {st.get('stage')}: {st.get('reason')}"
                )
            time.sleep(0.05)
        # 2. the goal
        before = self.status() or {}
        rejected_before = (before.get("counters") or {}).get("rejected_goals", 0)
        session.put(keys.goal, self.goal_payload)
        t0 = time.monotonic()
        print(f"goal sent on {keys.goal}: {self.goal_payload.decode()}", file=self.stream)
        # 3. progress until ARRIVED
        while True:
            self._check_children()
            st = self.status() or {}
            t = time.monotonic() - t0
            if (st.get("counters") or {}).get("rejected_goals", 0) > rejected_before:
                progress.end()
                raise DemoError(f"goal rejected: {(st.get('last_rejected') or {}).get('reason')}")
            if st:
                progress.show(t, st)
            if st.get("stage") == "ARRIVED" and self._is_our_goal(st.get("goal")):
                progress.show(t, st)
                progress.end()
                print(
                    f"ARRIVED after {t:.1f} s: centroid {st.get('centroid')}, heading "
                    f"{st.get('heading_deg'):.1f} deg",
                    file=self.stream,
                )
                return 0
            if t > self.timeout:
                progress.end()
                raise DemoError(
                    f"timeout after {self.timeout:g} s in stage {st.get('stage')}: "
                    f"{st.get('reason')}"
                )
            time.sleep(0.1)

    def _is_our_goal(self, goal: Any) -> bool:
        if not isinstance(goal, dict):
            return False
        try:
            return (
                abs(goal["x"] - self.goal[0]) < 1e-9
                and abs(goal["y"] - self.goal[1]) < 1e-9
                and abs(goal["theta_deg"] - self.goal[2]) < 1e-6
            )
        except (KeyError, TypeError):
            return False

    def _summary(self) -> None:
        from fleetd.runtime.record import read_record

        try:
            rec = read_record(self.record_path)
        except FleetError as exc:
            print(f"fleetd demo: {exc}", file=sys.stderr)
            return
        s2 = [t for t in rec.ticks if t.get("stage") == "S2" and t.get("formation_error")]
        fe = max((max(abs(v) for v in t["formation_error"]) for t in s2), default=float("nan"))
        wheels = [np.abs(np.asarray(t["wheels"], dtype=float)).max() for t in rec.ticks]
        late = sum(1 for t in rec.ticks if t.get("late"))
        print(
            f"record {self.record_path}: {len(rec.ticks)} ticks, max inter-distance error in "
            f"S2 {fe * 1e3:.1f} mm, max |wheel| {max(wheels, default=0.0):.2f} rad/s, "
            f"{late} late ticks",
            file=self.stream,
        )

    def _plot(self) -> None:
        from fleetd.args import SUBCOMMANDS

        if "plot" not in {name for name, _ in SUBCOMMANDS}:
            return
        plots = self.out / "plots"
        res = subprocess.run(
            python_cmd("fleetd", "plot", str(self.record_path), "--out", str(plots)),
            env=child_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        if res.returncode == 0:
            print(f"plots in {plots}", file=self.stream)
        else:
            print(f"fleetd demo: plotting failed: {res.stderr.strip()[-400:]}", file=sys.stderr)


def cmd_demo(args: argparse.Namespace) -> int:
    """Run ``fleetd demo``."""
    load_config(args.config)  # a clear ConfigError before anything starts
    demo = Demo(
        args.config,
        tuple(args.goal),
        timeout=args.timeout,
        port=args.port,
        out=args.out,
        plots=not args.no_plots,
        drivers=args.drivers,
        record=args.record,
        foxglove=args.foxglove,
        foxglove_operator=args.foxglove_operator,
    )
    return demo.run()
