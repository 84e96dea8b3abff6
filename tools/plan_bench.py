"""Planning times of the team planner on random maps (``python -m tools.plan_bench``).

Maps of ``--obstacles`` circles and boxes in a 60 m square (half each, seeded), random starts
and goals at least ``clearance + margin`` from every obstacle. Prints the median and the worst
time to build the planner (inflate, free nodes) and to plan one goal, on this machine [ms].
Timing only: nothing here is asserted (tests/test_planner.py checks the paths).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fleetd.control.planner import TeamPlanner
from fleetd.errors import PlanningError
from fleetd.geometry import Circle, Obstacle, Polygon, clearance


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


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obstacles", type=int, default=50)
    ap.add_argument("--maps", type=int, default=20)
    ap.add_argument("--goals", type=int, default=10, help="goals per map")
    ap.add_argument("--clearance", type=float, default=1.0, help="safety.team [m]")
    ap.add_argument("--margin", type=float, default=0.5, help="planning.margin [m]")
    ap.add_argument("--sides", type=int, default=16, help="planning.circle_sides")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    build, plan = [], []
    found = none = 0
    grow = args.clearance + args.margin
    for _ in range(args.maps):
        obs = random_map(rng, args.obstacles)
        t0 = time.perf_counter()
        planner = TeamPlanner(obs, args.clearance, args.margin, args.sides)
        build.append(time.perf_counter() - t0)
        for _ in range(args.goals):
            s, g = rng.uniform(0.0, 60.0, 2), rng.uniform(0.0, 60.0, 2)
            if min(clearance(obs, s), clearance(obs, g)) <= grow:
                continue
            t0 = time.perf_counter()
            try:
                planner.plan((s[0], s[1], 0.0), [(g[0], g[1], 0.0)])
                found += 1
            except PlanningError:
                none += 1
            plan.append(time.perf_counter() - t0)

    def ms(xs: list[float]) -> str:
        return f"median {statistics.median(xs) * 1e3:.2f} ms, worst {max(xs) * 1e3:.2f} ms"

    print(f"{args.obstacles} obstacles, {args.maps} maps, {len(planner.nodes)} nodes on the last")
    print(f"  build: {ms(build)}")
    print(f"  plan:  {ms(plan)} ({found} paths, {none} without a path)")


if __name__ == "__main__":
    main()
