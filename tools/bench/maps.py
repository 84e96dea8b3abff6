"""The site's map in ``make bench`` (issue 21): loading, the tick, the simulator, the planner.

* **Load**: nav2's warehouse map (``config/maps/warehouse.yaml``, 1006 x 1674 cells of 3 cm),
  ``fleetd.gridmap.load`` (YAML, image, pixel rules, distance transform) in a fresh process that
  has imported numba already (as the daemon has, for its compiled controller): its wall time and
  the growth of the process's peak resident memory (``ru_maxrss``) across the call, the imports
  of Pillow and scipy included. Targets: under 2 s and under 200 MB.
* **Tick**: the fleet of ``config/warehouse.yaml`` driving up an aisle of that map in S2, each
  tick ``ObstacleMap.points`` (the map sensed) then ``Controller.step``, beside the same fleet,
  start and goal in free space (the map left out), interleaved runs in this process; the median
  tick of each. Target: the map's at most 2x the free-space tick.
* **Simulator**: ``fleetd.sim.simulate`` of the same fleet up the aisle, with and without the
  map, three interleaved runs each: the least wall time per tick of each (the acceptance's
  figure; target 2x).
* **Planner**: a generated 50 x 30 m warehouse at 5 cm (1000 x 600 cells: racks 1 m wide,
  3 m aisles, a wall across the middle), the planner built once, then plans corner to corner
  and aisle to aisle, each timed by the fastest of 3 runs. Target: every plan within 100 ms.
"""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
WAREHOUSE = ROOT / "config" / "warehouse.yaml"
AISLE = (2.04, -21.0, -8.0)
"""The aisle of the warehouse the tick runs up: x [m], from y to y [m]."""
LOAD_TARGET_S, LOAD_TARGET_MB, TICK_TARGET, PLAN_TARGET_MS = 2.0, 200.0, 2.0, 100.0

_LOAD_SCRIPT = """
import json, resource, sys, time
import fleetd.gridmap as G
import fleetd.gridmap_kernels  # numba, loaded by the controller anyway: not the map's cost
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
g = G.load(sys.argv[1])
t1 = time.perf_counter()
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"s": t1 - t0, "kb": after - before, "cells": g.rows * g.cols,
                  "shape": [g.cols, g.rows]}))
"""


@dataclass
class MapBench:
    """The figures of one run."""

    load_s: list[float] = field(default_factory=list)
    load_mb: list[float] = field(default_factory=list)
    shape: tuple[int, int] = (0, 0)
    tick_free_us: list[float] = field(default_factory=list)  # median tick of each run
    tick_map_us: list[float] = field(default_factory=list)
    points: float = 0.0  # mean obstacle points per tick with the map
    sim_free_us: float = math.nan
    sim_map_us: float = math.nan
    plan_shape: tuple[int, int] = (0, 0)
    plan_build_ms: float = math.nan
    plan_ms: list[float] = field(default_factory=list)
    plan_lengths: list[float] = field(default_factory=list)

    @property
    def tick_ratio(self) -> float:
        """Median map tick over median free-space tick [-]."""
        return statistics.median(self.tick_map_us) / statistics.median(self.tick_free_us)

    @property
    def sim_ratio(self) -> float:
        """The simulator's wall time per tick, with the map over without [-]."""
        return self.sim_map_us / self.sim_free_us

    def lines(self) -> list[str]:
        """The figures as text lines."""
        cols, rows = self.shape
        return [
            f"load {cols} x {rows} cells (warehouse.yaml): {max(self.load_s):.2f} s worst of "
            f"{len(self.load_s)} (each {', '.join(f'{s:.2f}' for s in self.load_s)} s), peak "
            f"memory +{max(self.load_mb):.0f} MB",
            f"tick (ObstacleMap.points + Controller.step, S2, 4 robots): free space "
            f"{statistics.median(self.tick_free_us):.0f} us, on the map "
            f"{statistics.median(self.tick_map_us):.0f} us ({self.points:.0f} obstacle points "
            f"a tick): {self.tick_ratio:.2f}x (runs: free "
            f"{', '.join(f'{v:.0f}' for v in self.tick_free_us)}, map "
            f"{', '.join(f'{v:.0f}' for v in self.tick_map_us)} us)",
            f"fleetd sim per tick: free space {self.sim_free_us:.0f} us, on the map "
            f"{self.sim_map_us:.0f} us: {self.sim_ratio:.2f}x",
            f"planner on {self.plan_shape[0]} x {self.plan_shape[1]} cells (50 x 30 m, 5 cm): "
            f"build {self.plan_build_ms:.0f} ms; plans "
            f"{', '.join(f'{v:.1f}' for v in self.plan_ms)} ms (lengths "
            f"{', '.join(f'{v:.0f}' for v in self.plan_lengths)} m)",
        ]

    def targets(self) -> list[tuple[str, str, str, bool, str]]:
        """``(figure, target, measured, met, miss)`` of issue 21's targets."""
        load_s, load_mb = max(self.load_s), max(self.load_mb)
        worst = max(self.plan_ms)
        out = [
            ("map load, 1006 x 1674 cells (issue 21)",
             f"< {LOAD_TARGET_S:g} s, < {LOAD_TARGET_MB:g} MB",
             f"{load_s:.2f} s, +{load_mb:.0f} MB",
             load_s < LOAD_TARGET_S and load_mb < LOAD_TARGET_MB,
             "" if load_s < LOAD_TARGET_S and load_mb < LOAD_TARGET_MB
             else f"{load_s:.2f} s, {load_mb:.0f} MB"),
            ("tick on the map (sensing + step) / free space (issue 21)",
             f"<= {TICK_TARGET:g}x", f"{self.tick_ratio:.2f}x", self.tick_ratio <= TICK_TARGET,
             "" if self.tick_ratio <= TICK_TARGET else f"{self.tick_ratio:.2f}x"),
            ("fleetd sim tick on the map / free space (issue 21)",
             f"<= {TICK_TARGET:g}x", f"{self.sim_ratio:.2f}x", self.sim_ratio <= TICK_TARGET,
             "" if self.sim_ratio <= TICK_TARGET else f"{self.sim_ratio:.2f}x"),
            ("plan across a 50 x 30 m map (issue 21)", f"<= {PLAN_TARGET_MS:g} ms",
             f"worst {worst:.1f} ms", worst <= PLAN_TARGET_MS,
             "" if worst <= PLAN_TARGET_MS else f"worst {worst:.1f} ms"),
        ]
        return out

    def section(self) -> str:
        """The ``BENCHMARKS.md`` section."""
        return ("`tools/bench/maps.py` (its docstring says what each figure is).\n\n```\n"
                + "\n".join(self.lines()) + "\n```")


def measure_load(reps: int = 2) -> tuple[list[float], list[float], tuple[int, int]]:
    """Load the warehouse map in ``reps`` fresh processes: seconds, MB, (cols, rows)."""
    from fleetd.config import load_config

    cfg = load_config(WAREHOUSE)
    assert cfg.map is not None
    secs, mbs = [], []
    shape = (0, 0)
    for _ in range(reps):
        out = subprocess.run([sys.executable, "-c", _LOAD_SCRIPT, cfg.map.file], cwd=ROOT,
                             capture_output=True, text=True, timeout=300, check=True)
        got = json.loads(out.stdout.strip().splitlines()[-1])
        secs.append(float(got["s"]))
        mbs.append(float(got["kb"]) / 1024.0)
        shape = (int(got["shape"][0]), int(got["shape"][1]))
    return secs, mbs, shape


def _aisle_start(cfg: Any) -> np.ndarray:
    """Start poses of the warehouse fleet in the aisle, heading up it."""
    from fleetd.team import FleetGeometry

    geo = FleetGeometry(cfg)
    x, y0, _ = AISLE
    th = math.pi / 2
    pts = geo.goal_points((x, y0, th))
    return np.column_stack([pts - geo.offset[:, None] * np.array([math.cos(th), math.sin(th)]),
                            np.full(geo.n, th)])


def measure_tick(reps: int = 3, steps: int = 300) -> tuple[list[float], list[float], float]:
    """Interleaved closed loops in S2, without and with the map: median tick per run [us]."""
    from fleetd.config import load_config
    from fleetd.control import Controller
    from fleetd.kinematics import integrate_unicycle
    from fleetd.safety import ObstacleMap

    cfg = load_config(WAREHOUSE)
    free_cfg = cfg.model_copy(update={"map": None})
    grid = cfg.grid_map()
    offsets = np.array([cfg.robot_params(i).offset for i in range(len(cfg.robots))])
    goal = (AISLE[0], AISLE[2], math.pi / 2)
    counts: list[int] = []

    def run(c: Any, g: Any) -> float:
        ctrl = Controller(c)
        omap = ObstacleMap(c.obstacle_shapes(), offsets, c.safety.sensing_range,
                           c.sensing.sectors, grid=g)
        poses = _aisle_start(c)
        none = np.zeros((0, 2))
        ts = []
        for _ in range(steps):
            t0 = time.perf_counter()
            pts, _st = omap.points(poses, none)
            res = ctrl.step(poses, goal=goal, obstacles=pts, stage="S2")
            ts.append(time.perf_counter() - t0)
            if g is not None:
                counts.append(len(pts))
            poses = integrate_unicycle(poses, np.asarray(res.u), 1.0 / c.rate_hz)
        return float(np.median(ts) * 1e6)

    run(free_cfg, None)  # warm both paths up once
    run(cfg, grid)
    counts.clear()
    free: list[float] = []
    on_map: list[float] = []
    for _ in range(reps):
        free.append(run(free_cfg, None))
        on_map.append(run(cfg, grid))
    return free, on_map, float(np.mean(counts))


def measure_sim(duration: float = 12.0) -> tuple[float, float]:
    """``simulate`` up the aisle with and without the map: wall time per tick [us]."""
    from fleetd.config import load_config
    from fleetd.sim import simulate

    cfg = load_config(WAREHOUSE)
    free_cfg = cfg.model_copy(update={"map": None})
    goal = (AISLE[0], AISLE[2], math.pi / 2)
    free: list[float] = []
    on_map: list[float] = []
    for _ in range(3):
        for c, out in ((free_cfg, free), (cfg, on_map)):
            r = simulate(c, goal, duration=duration, start=_aisle_start(c))
            out.append(r.wall_s / len(r.t) * 1e6)
    return min(free), min(on_map)


def warehouse_grid(tmp: Path) -> Path:
    """A generated 50 x 30 m warehouse at 5 cm: racks 1 m wide, 3 m aisles; its YAML."""
    from PIL import Image

    res, w, h = 0.05, 50.0, 30.0
    blocked = np.zeros((round(h / res), round(w / res)), dtype=bool)

    def box(x0: float, y0: float, x1: float, y1: float) -> None:
        blocked[round(y0 / res): round(y1 / res), round(x0 / res): round(x1 / res)] = True

    for x0, y0, x1, y1 in ((0, 0, w, 0.2), (0, h - 0.2, w, h), (0, 0, 0.2, h), (w - 0.2, 0, w, h)):
        box(x0, y0, x1, y1)
    for x in np.arange(6.0, 45.0, 4.0):
        box(float(x), 4.0, float(x) + 1.0, 26.0)
    box(20.0, 0.0, 21.0, 10.0)
    gray = np.where(blocked, 0, 254).astype(np.uint8)[::-1]
    Image.fromarray(gray).save(tmp / "bench50x30.png")
    y = tmp / "bench50x30.yaml"
    y.write_text("image: bench50x30.png\nmode: trinary\nresolution: 0.05\n"
                 "origin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return y


def measure_plan() -> tuple[tuple[int, int], float, list[float], list[float]]:
    """Build the planner on the generated 50 x 30 m map, then plan across it [ms]."""
    from fleetd.control.gridplan import GridPlanner
    from fleetd.gridmap import load

    shape = np.array([[0.6, 0.6], [0.6, -0.6], [-0.6, -0.6], [-0.6, 0.6]])
    with tempfile.TemporaryDirectory() as d:
        grid = load(warehouse_grid(Path(d)))
        t0 = time.perf_counter()
        pl = GridPlanner(grid, [], 1.0, 0.3, 0.3, shape)
        build = (time.perf_counter() - t0) * 1e3
        pairs = [((2.0, 2.0), (48.0, 28.0)), ((2.0, 28.0), (48.0, 2.0)),
                 ((8.5, 15.0), (44.5, 15.0)), ((2.0, 15.0), (48.0, 15.0)),
                 ((16.5, 5.0), (40.5, 25.0))]
        times, lengths = [], []
        for s, g in pairs:
            best = math.inf
            for _ in range(3):
                t0 = time.perf_counter()
                route = pl.path(s, g)
                best = min(best, time.perf_counter() - t0)
            times.append(best * 1e3)
            lengths.append(float(np.hypot(*np.diff(route, axis=0).T).sum()))
        return (grid.cols, grid.rows), build, times, lengths


def run(progress: Callable[[str], None] | None = None) -> MapBench:
    """Every figure of :class:`MapBench`."""
    say = progress or (lambda _m: None)
    mb = MapBench()
    say("site map: loading the warehouse map in fresh processes")
    mb.load_s, mb.load_mb, mb.shape = measure_load()
    say("site map: the tick, free space beside the map")
    mb.tick_free_us, mb.tick_map_us, mb.points = measure_tick()
    say("site map: fleetd sim, free space beside the map")
    mb.sim_free_us, mb.sim_map_us = measure_sim()
    say("site map: the planner on 50 x 30 m")
    mb.plan_shape, mb.plan_build_ms, mb.plan_ms, mb.plan_lengths = measure_plan()
    return mb


if __name__ == "__main__":
    res = run(lambda m: print(m, file=sys.stderr))
    print("\n".join(res.lines()))
    for t in res.targets():
        print(t[0], "|", t[1], "|", t[2], "|", "met" if t[3] else "MISSED " + t[4])
