"""Where the time of ``Controller.step`` goes: a pyinstrument profile of S2 steps.

The states of one closed-loop run are recorded first, then replayed through a fresh Controller
(same order, so warm starts behave as in the run) under pyinstrument, ``repeat`` times.
"""

from __future__ import annotations

import cProfile
import pstats
from dataclasses import dataclass

from pyinstrument import Profiler
from threadpoolctl import threadpool_limits

from fleetd.control import Controller
from tools.bench.scenario import GOAL, OBSTACLES, Case, closed_loop, fleet_config


@dataclass(frozen=True)
class Profile:
    """A profile of ``steps`` S2 steps of a case (pyinstrument text renderings).

    ``calls_per_step`` counts the Python and C function calls of one step (cProfile's
    ``total_calls``, numpy's C functions included, arithmetic operators not).
    """

    case: Case
    steps: int
    tree: str
    flat: str
    calls_per_step: float = float("nan")


def _trim(text: str, lines: int) -> str:
    body = [ln.rstrip() for ln in text.strip("\n").splitlines()]
    # drop pyinstrument's banner (up to and including the "Profile at" line)
    for i, ln in enumerate(body):
        if ln.startswith("Profile at"):
            body = body[i + 1 :]
            break
    body = [ln for ln in body if ln.strip()]
    return "\n".join(body[:lines])


def profile_case(case: Case, repeat: int = 3, lines: int = 45) -> Profile:
    """Profile ``repeat`` replays of ``case``'s closed-loop states through ``Controller.step``."""
    config = fleet_config(case)
    with threadpool_limits(limits=1):
        states = [p for p, _r, _t in closed_loop(Controller(config), case)]
        ctrl = Controller(config)
        prof = Profiler(interval=0.0001)
        prof.start()
        for _ in range(repeat):
            for poses in states:
                ctrl.step(poses, goal=GOAL, obstacles=OBSTACLES, stage="S2")
        prof.stop()
        counter = cProfile.Profile()
        counter.enable()
        for poses in states:
            ctrl.step(poses, goal=GOAL, obstacles=OBSTACLES, stage="S2")
        counter.disable()
    total: int = getattr(pstats.Stats(counter), "total_calls", 0)
    calls = total / max(1, len(states))
    tree = prof.output_text(unicode=False, color=False, show_all=False)
    flat = prof.output_text(unicode=False, color=False, flat=True)
    return Profile(case, repeat * len(states), _trim(tree, lines), _trim(flat, 25), calls)


@dataclass(frozen=True)
class DaemonProfile:
    """A profile of the daemon's work for ``ticks`` ticks of a fleet of ``n``.

    Attributes:
        n: robots.
        ticks: ticks profiled.
        tick_us: median wall time of ``Daemon.tick`` [us].
        step_us: median ``Controller.step`` time reported by those ticks [us].
        callbacks_us: median time of one tick's worth of subscriber callbacks (``pose``,
            ``wheels`` and ``obstacles`` of every robot through ``FleetInputs.on_sample``) [us].
        tree: pyinstrument call tree (ticks and callbacks).
    """

    n: int
    ticks: int
    tick_us: float
    step_us: float
    callbacks_us: float
    tree: str


def profile_daemon(n: int = 4, ticks: int = 300, lines: int = 40) -> DaemonProfile:
    """Run the daemon's tick in this process on a simulated clock, fed as the drivers would.

    A real :class:`fleetd.runtime.daemon.Daemon` on a real Zenoh session (a peer listening on a
    free loopback port, multicast off, no subscribers): each simulated 20 ms every robot's pose,
    wheel speeds and obstacle points go through ``FleetInputs.on_sample`` (what the Zenoh
    callbacks do), then ``Daemon.tick`` runs (snapshot, ``Controller.step``, publishing, the
    telemetry line, status). The fleet moves along its commands.
    """
    import json
    import time

    import numpy as np

    from fleetd.config import ZenohConfig
    from fleetd.demo import free_port
    from fleetd.kinematics import integrate_unicycle
    from fleetd.runtime import keys as K
    from fleetd.runtime.daemon import Daemon
    from fleetd.runtime.session import open_session, zenoh_config
    from tools.bench.scenario import DT, start_poses

    case = Case(n)
    config = fleet_config(case)
    zc = ZenohConfig(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{free_port()}"],
                     multicast_scouting=False)
    session = open_session(zenoh_config(zc))
    sim = {"t": 1000.0}
    wall0 = time.time() - sim["t"]

    def clock() -> float:
        return sim["t"]

    def wall() -> float:
        return wall0 + sim["t"]

    daemon = Daemon(config, session, clock=clock, wall=wall)
    ids = config.robot_ids()
    poses = start_poses(case)
    seq = 0
    cb_us: list[float] = []
    tick_us: list[float] = []
    step_us: list[float] = []
    prof = Profiler(interval=0.0001)
    try:
        for rid in ids:
            daemon.inputs.on_alive(rid, True)
        session.put(K.Keys(config.fleet).goal, json.dumps({"x": 15.0, "y": 0.0,
                                                             "theta_deg": 20.0}))
        time.sleep(0.2)  # the goal reaches the daemon's subscriber
        with threadpool_limits(limits=1):
            warm = int(config.watchdog.recover_s / DT) + 10
            for k in range(warm + ticks):
                if k == warm:
                    prof.start()
                sim["t"] += DT
                t = wall()
                t0 = time.perf_counter()
                for i, rid in enumerate(ids):
                    x, y, th = (float(v) for v in poses[i])
                    daemon.inputs.on_sample("pose", rid, K.encode(
                        K.PoseMsg(t=t, seq=seq, x=x, y=y, theta=th)))
                    daemon.inputs.on_sample("wheels", rid, K.encode(
                        K.WheelsMsg(t=t, seq=seq, left=0.0, right=0.0)))
                    daemon.inputs.on_sample("obstacles", rid, K.encode(
                        K.ObstaclesMsg(t=t, seq=seq, points=[(3.0, 2.7), (4.5, -2.8)])))
                t1 = time.perf_counter()
                line = daemon.tick()
                t2 = time.perf_counter()
                seq += 1
                if k >= warm:
                    cb_us.append((t1 - t0) * 1e6)
                    tick_us.append((t2 - t1) * 1e6)
                    if line.get("step_us") is not None:
                        step_us.append(float(line["step_us"]))
                u = np.asarray(line["u"], dtype=float)
                poses = integrate_unicycle(poses, u, DT)
            prof.stop()
    finally:
        daemon.close()
        session.close()
    tree = prof.output_text(unicode=False, color=False, show_all=False)

    def med(v: list[float]) -> float:
        return float(np.median(v)) if v else float("nan")

    return DaemonProfile(n, ticks, med(tick_us), med(step_us), med(cb_us), _trim(tree, lines))
