"""The site run: several teams on one fleet PC, one router, at a fraction of the machine.

``teams`` teams of four fake robots (``config/square4.yaml``'s shape, each team 25 m from the
next on the same floor, so each daemon also follows the others' poses for ``site.avoid_teams``
but never has to dodge them), one ``fleetd router``, one ``fleetd run`` per team and one
``fleet-driver --all`` process per team (every robot of the team in one process), 50 Hz. Each
team is sent to a goal 9 m ahead; once every team moves, the bench measures for ``seconds``:

- per team, from outside (a subscriber of the bench process per team, as in
  :mod:`tools.bench.e2e`): pose-to-command p50 / p99 [ms], the share of late ticks and the HOLD
  ticks of the daemon's telemetry;
- the CPU of every process (``utime + stime`` from ``/proc``) as a share of one core [%], beside
  an idle process on the daemon's timer (:mod:`tools.bench.probe`) over the same window.

Targets (issues 15 and 24): the whole site under 60 % of one core (100 % in issue 15), late
ticks under 0.5 %, no HOLD.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from fleetd.config import ZenohConfig, parse_config
from fleetd.demo import free_port, loopback_config, python_cmd
from fleetd.runtime import keys as K
from fleetd.runtime.session import open_session, zenoh_config
from tools.bench.e2e import SQUARE4, Children, E2EResult, _analyse, _cpu_s, _Observer

ROOT = Path(__file__).resolve().parents[2]
TEAM_SPACING = 25.0
"""Teams start this far apart along y [m]."""


@dataclass
class SiteResult:
    """Figures of one site run.

    Attributes:
        teams: number of teams (of 4 robots each).
        seconds: measurement window [s].
        per_team: the end-to-end figures of each team (latency, late ticks, stages).
        cpu_pct: process name -> CPU over the window [% of one core].
        idle_pct: the idle probe's CPU over the same window [% of one core].
        error: why the run failed, or None.
    """

    teams: int
    seconds: float
    per_team: dict[str, E2EResult] = field(default_factory=dict)
    cpu_pct: dict[str, float] = field(default_factory=dict)
    idle_pct: float = float("nan")
    load: tuple[float, float] = (float("nan"), float("nan"))
    error: str | None = None

    @property
    def total_cpu_pct(self) -> float:
        """The whole site (router, daemons, drivers) [% of one core]."""
        return float(sum(self.cpu_pct.values()))

    def late_share(self, team: str) -> float:
        """Late ticks of ``team``'s daemon over its ticks in the window [%]."""
        r = self.per_team[team]
        ticks = sum(r.stages.values())
        return 100.0 * r.late_ticks / ticks if ticks else float("nan")


def team_data(k: int, port: int) -> dict[str, Any]:
    """Config data of team ``k``: square4 moved ``k * 25`` m along y, named ``team<k>``."""
    data = loopback_config(SQUARE4, port)
    dy = TEAM_SPACING * k
    data["fleet"] = f"team{k}"
    for r in data["robots"]:
        r["start"] = {**r["start"], "y": float(r["start"]["y"]) + dy}
    data["obstacles"] = []
    data.pop("workspace", None)
    data.pop("state_file", None)
    parse_config(data, f"site team {k}")
    return data


def run_site(
    teams: int = 3, seconds: float = 20.0, startup_timeout: float = 120.0, progress: Any = None
) -> SiteResult:
    """Run the site and measure it (see the module docstring)."""
    say = progress or (lambda _msg: None)
    port = free_port()
    folder = Path(tempfile.mkdtemp(prefix="fleetd-bench-site-"))
    out = SiteResult(teams=teams, seconds=seconds)
    group = Children(folder)
    children, spawn, env = group.children, group.spawn, group.env
    session = None
    observers: dict[str, tuple[_Observer, K.Keys, dict[str, Any]]] = {}
    try:
        group.router(port)
        zc = ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                         multicast_scouting=False)
        session = open_session(zenoh_config(zc), batch_io=False)  # the observer: default policy
        subs = []
        for k in range(teams):
            data = team_data(k, port)
            path = folder / f"team{k}.yaml"
            path.write_text(yaml.safe_dump(data, sort_keys=False))
            spawn(f"daemon-team{k}", python_cmd("fleetd", "run", "--config", str(path)))
            spawn(f"drivers-team{k}", python_cmd("drivers.cli", "--config", str(path), "--all",
                                                 "--backend", "fake"))
            obs, keys = _Observer(), K.Keys(data["fleet"])
            subs += [
                session.declare_subscriber(keys.robot_wildcard("pose"), obs.on("pose")),
                session.declare_subscriber(keys.robot_wildcard("cmd"), obs.on("cmd")),
                session.declare_subscriber(keys.telemetry, obs.on_telemetry),
            ]
            observers[data["fleet"]] = (obs, keys, data)
        say(f"site: waiting for {teams} teams")
        deadline = time.monotonic() + startup_timeout
        while any(o.last_stage in (None, "HOLD") for o, _, _ in observers.values()):
            for c in children:
                if c.proc.poll() is not None:
                    raise RuntimeError(f"{c.name} exited ({c.proc.returncode}):\n{c.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the site did not come up within {startup_timeout:g} s")
            time.sleep(0.1)
        for k, (_obs, keys, _data) in enumerate(observers.values()):
            goal = {"x": 11.0, "y": -2.0 + TEAM_SPACING * k, "theta_deg": 0.0}
            session.put(keys.goal, json.dumps(goal))
        while any(o.last_stage not in ("S1", "S2") for o, _, _ in observers.values()):
            if time.monotonic() > deadline:
                raise RuntimeError("the teams did not start moving")
            time.sleep(0.02)
        time.sleep(2.0)
        say(f"site: measuring {seconds:g} s")
        out.load = (os.getloadavg()[0], float("nan"))
        procs = {c.name: c.proc.pid for c in children}
        cpu0, t0 = {n: _cpu_s(p) for n, p in procs.items()}, time.monotonic()
        probe = subprocess.Popen(
            python_cmd("tools.bench.probe", "--seconds", f"{seconds:g}", "--rate", "50"),
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, cwd=str(ROOT))
        for o, _, _ in observers.values():
            o.recording = True
        time.sleep(seconds)
        for o, _, _ in observers.values():
            o.recording = False
        cpu1, t1 = {n: _cpu_s(p) for n, p in procs.items()}, time.monotonic()
        try:
            raw, _ = probe.communicate(timeout=30.0)
            out.idle_pct = 100.0 * float(json.loads(raw)["cpu_s"]) / (t1 - t0)
        except (subprocess.TimeoutExpired, ValueError, KeyError, TypeError):
            probe.kill()
        out.load = (out.load[0], os.getloadavg()[0])
        out.cpu_pct = {n: 100.0 * (cpu1[n] - cpu0[n]) / (t1 - t0) for n in procs}
        time.sleep(0.2)
        for s in subs:
            s.undeclare()
        for team, (obs, keys, data) in observers.items():
            r = E2EResult(n=len(data["robots"]), rate_hz=50.0, seconds=seconds)
            _analyse(r, obs, keys)
            out.per_team[team] = r
    except Exception as exc:
        out.error = f"{exc} (logs in {folder})"
    finally:
        group.close(session, keep_logs=out.error is not None)
    return out


def site_table(r: SiteResult) -> str:
    """Markdown tables of a site run."""
    if r.error:
        return f"The site run failed: {r.error}"
    head = "| team | pose-to-command p50 [ms] | p99 [ms] | late ticks | HOLD ticks |"
    lines = [head, "|---|---|---|---|---|"]
    for team, e in r.per_team.items():
        lines.append(
            f"| {team} | {e.p('latency_ms', 50):.2f} | {e.p('latency_ms', 99):.2f} | "
            f"{r.late_share(team):.2f} % | {e.stages.get('HOLD', 0)} |"
        )
    lines += ["", "| process | CPU [% of one core] |", "|---|---|"]
    for name, pct in r.cpu_pct.items():
        lines.append(f"| {name} | {pct:.1f} |")
    lines.append(f"| **whole site** | **{r.total_cpu_pct:.1f}** |")
    lines.append(f"| idle process on the same 50 Hz timer (baseline) | {r.idle_pct:.1f} |")
    return "\n".join(lines)


__all__ = ["SiteResult", "run_site", "site_table", "team_data"]
