"""Planning times of the team planner on random maps (``python -m tools.plan_bench``).

Maps of ``--obstacles`` circles and boxes in a 60 m square (half each, seeded), random starts
and goals at least ``clearance + margin`` from every obstacle. Prints the median and the worst
time to build the planner (:class:`~fleetd.control.planner.TeamPlanner`: inflate, free nodes,
the visibility graph; once per config) and to plan one goal, on this machine [ms]. Each goal is
planned ``--repeat`` times and timed by its fastest run (the planner's own time: on a machine
shared with other jobs a single run also measures whoever else had the core); the slowest
single run is printed beside it. Timing only: nothing here is asserted (tests/test_planner.py
checks the paths). ``make bench`` includes these figures (``tools/bench``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass, field

import numpy as np

from fleetd.control.planner import TeamPlanner
from fleetd.errors import PlanningError
from fleetd.geometry import Circle, Obstacle, Polygon, clearance

TARGET_MEDIAN_MS = 3.0
"""Target: median planning time of one goal on 50-obstacle maps [ms] (issue 14)."""
TARGET_WORST_MS = 10.0
"""Target: worst planning time of one goal on 50-obstacle maps [ms] (issue 14)."""


def random_map(rng: np.random.Generator, count: int, size: float = 60.0) -> list[Obstacle]:
    """``count`` obstacles: circles of 0.2-1 m radius and boxes of 0.3-3 m sides [m]."""
    out: list[Obstacle] = []
    for _ in range(count):
        c = rng.uniform(0.0, size, 2)
        if rng.uniform() < 0.5:
            out.append(Circle(center=(float(c[0]), float(c[1])), radius=float(rng.uniform(0.2, 1))))
        else:
            w, h = rng.uniform(0.3, 3.0, 2)
            x, y = float(c[0]), float(c[1])
            out.append(Polygon(vertices=((x, y), (x + w, y), (x + w, y + h), (x, y + h))))
    return out


@dataclass
class PlanBench:
    """The figures of one run [ms]: build times per map, plan times per goal."""

    obstacles: int
    maps: int
    repeat: int
    build_ms: list[float] = field(default_factory=list)
    plan_ms: list[float] = field(default_factory=list)  # the fastest of `repeat` runs
    plan_single_max_ms: float = 0.0  # the slowest single run
    found: int = 0
    none: int = 0
    nodes: list[int] = field(default_factory=list)

    @staticmethod
    def _stats(xs: list[float]) -> tuple[float, float]:
        return (statistics.median(xs), max(xs)) if xs else (float("nan"), float("nan"))

    @property
    def plan(self) -> tuple[float, float]:
        """Median and worst planning time of one goal [ms] (each goal's fastest run)."""
        return self._stats(self.plan_ms)

    @property
    def build(self) -> tuple[float, float]:
        """Median and worst build time of the planner of a map [ms]."""
        return self._stats(self.build_ms)

    @property
    def met(self) -> bool:
        """Median and worst within the targets (:data:`TARGET_MEDIAN_MS`, ``_WORST_MS``)."""
        med, worst = self.plan
        return med <= TARGET_MEDIAN_MS and worst <= TARGET_WORST_MS

    def lines(self) -> list[str]:
        """The figures as text lines."""
        bm, bw = self.build
        pm, pw = self.plan
        nodes = statistics.median(self.nodes) if self.nodes else 0
        return [
            f"{self.obstacles} obstacles, {self.maps} maps, median {nodes:.0f} graph nodes",
            f"  build (once per config): median {bm:.2f} ms, worst {bw:.2f} ms",
            f"  plan one goal (fastest of {self.repeat} runs): median {pm:.2f} ms, worst "
            f"{pw:.2f} ms; slowest single run {self.plan_single_max_ms:.2f} ms "
            f"({self.found} paths, {self.none} without a path)",
        ]


def run(
    obstacles: int = 50, maps: int = 20, goals: int = 10, clearance_m: float = 1.0,
    margin: float = 0.5, sides: int = 16, repeat: int = 3, seed: int = 0,
) -> PlanBench:
    """Build a planner per random map and plan ``goals`` random goals on each."""
    rng = np.random.default_rng(seed)
    out = PlanBench(obstacles, maps, repeat)
    grow = clearance_m + margin
    for _ in range(maps):
        obs = random_map(rng, obstacles)
        t0 = time.perf_counter()
        planner = TeamPlanner(obs, clearance_m, margin, sides)
        out.build_ms.append((time.perf_counter() - t0) * 1e3)
        out.nodes.append(len(planner.nodes))
        for _ in range(goals):
            s, g = rng.uniform(0.0, 60.0, 2), rng.uniform(0.0, 60.0, 2)
            if min(clearance(obs, s), clearance(obs, g)) <= grow:
                continue
            runs = []
            for _ in range(max(1, repeat)):
                t0 = time.perf_counter()
                try:
                    planner.plan((s[0], s[1], 0.0), [(g[0], g[1], 0.0)])
                    ok = True
                except PlanningError:
                    ok = False
                runs.append((time.perf_counter() - t0) * 1e3)
            out.found += ok
            out.none += not ok
            out.plan_ms.append(min(runs))
            out.plan_single_max_ms = max(out.plan_single_max_ms, max(runs))
    return out


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obstacles", type=int, default=50)
    ap.add_argument("--maps", type=int, default=20)
    ap.add_argument("--goals", type=int, default=10, help="goals per map")
    ap.add_argument("--clearance", type=float, default=1.0, help="safety.team [m]")
    ap.add_argument("--margin", type=float, default=0.5, help="planning.margin [m]")
    ap.add_argument("--sides", type=int, default=16, help="planning.circle_sides")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each goal (its fastest counts)")
    args = ap.parse_args()
    r = run(args.obstacles, args.maps, args.goals, args.clearance, args.margin, args.sides,
            args.repeat)
    print("\n".join(r.lines()))
    verdict = "met" if r.met else "MISSED"
    print(f"  target: median <= {TARGET_MEDIAN_MS:g} ms, worst <= {TARGET_WORST_MS:g} ms "
          f"for one goal: {verdict}")


if __name__ == "__main__":
    main()
