"""The worst control step on warehouse routes: ``python -m tools.bench.routes``.

``fleetd.sim.simulate`` of ``config/warehouse.yaml`` (nav2's warehouse map, four robots, the
planner on the map) over several routes, timing every ``Controller.step`` by the CPU time of
the simulating thread (``time.thread_time``: what the step cost, whatever else the machine
runs) and counting the solver's work (``HQPSolver.stats``). Route 0 is the one where the nav2-map
work saw single steps of 1-11 s while the fleet slid along the outer wall, from the formation
at (3.035, -18.385, 1.59 rad) to (-12.595, -21.895, 0.24 rad); the others are seeded random
routes between free places of the map (the centroid at least ``safety.team + planning.margin
+ 0.3 m`` from every blocked cell and every offset point ``safety.individual + 0.3 m``, start
and goal at least 8 m apart, both accepted by the planner).

Prints one line per route and the worst step over all of them; ``--json`` writes the figures.
Several minutes (the routes are 30-70 s of simulated time each).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
WAREHOUSE = ROOT / "config" / "warehouse.yaml"
WALL_ROUTE = ((3.035, -18.385, 1.59), (-12.595, -21.895, 0.24))
"""Route 0: start and goal (centroid x, y [m], team heading [rad])."""
Pose = tuple[float, float, float]


@dataclass
class RouteResult:
    """One route's figures."""

    start: Pose
    goal: Pose
    reason: str = ""
    t_arrive: float | None = None
    ticks: int = 0
    worst_ms: float = math.nan  # CPU time of the slowest step [ms]
    p99_ms: float = math.nan
    over_20ms: int = 0  # steps longer than one 50 Hz tick
    unsolved: int = 0
    stats: dict[str, int] = field(default_factory=dict)  # HQPSolver.stats at the end
    compiled: dict[str, int] = field(default_factory=dict)  # Controller.compiled_stats

    def line(self, k: int) -> str:
        """The route as one text line."""
        st = self.stats
        arrive = "-" if self.t_arrive is None else f"{self.t_arrive:.1f} s"
        return (
            f"route {k}: ({self.start[0]:.2f}, {self.start[1]:.2f}, {self.start[2]:.2f}) -> "
            f"({self.goal[0]:.2f}, {self.goal[1]:.2f}, {self.goal[2]:.2f}): {self.reason} "
            f"{arrive}, {self.ticks} ticks, worst step {self.worst_ms:.1f} ms, p99 "
            f"{self.p99_ms:.2f} ms, {self.over_20ms} over 20 ms, {self.unsolved} unsolved; "
            f"QPs {st.get('solves', 0)} (previous active set {st.get('kkt_hits', 0)}, "
            f"active-set solver {st.get('active_set_solves', 0)}, proxsuite "
            f"{st.get('proxsuite_solves', 0)}, its limit hit {st.get('proxsuite_limit_hits', 0)}"
            f"), generic ticks {sum(v for k_, v in self.compiled.items() if k_ != 'ticks')}"
        )


def start_poses(cfg: Any, pose: Pose) -> np.ndarray:
    """Robot centre poses ``(n, 3)`` of the formation with its centroid at ``pose``."""
    from fleetd.team import FleetGeometry

    geo = FleetGeometry(cfg)
    th = pose[2]
    pts = geo.goal_points(pose)
    back = geo.offset[:, None] * np.array([math.cos(th), math.sin(th)])
    return np.column_stack([pts - back, np.full(geo.n, th)])


def random_routes(cfg: Any, count: int, seed: int) -> list[tuple[Pose, Pose]]:
    """``count`` seeded random routes between free places of the config's map."""
    from fleetd.control.planner import TeamPlanner
    from fleetd.errors import ControlError
    from fleetd.team import FleetGeometry

    grid = cfg.grid_map()
    geo = FleetGeometry(cfg)
    x0, x1, y0, y1 = grid.bounds
    team = cfg.safety.team + cfg.planning.margin + 0.3
    each = cfg.safety.individual + 0.3
    rng = np.random.default_rng(seed)
    planner = TeamPlanner.from_config(cfg)

    def place() -> Pose:
        while True:
            pose = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)),
                    float(rng.uniform(-math.pi, math.pi)))
            c = np.array([pose[:2]])
            if grid.clearance(c)[0] < team:
                continue
            if grid.clearance(geo.goal_points(pose)).min() < each:
                continue
            return pose

    out: list[tuple[Pose, Pose]] = []
    while len(out) < count:
        a, b = place(), place()
        if math.hypot(b[0] - a[0], b[1] - a[1]) < 8.0:
            continue
        try:
            planner.plan(a, [b])
        except ControlError:
            continue
        out.append((a, b))
    return out


def run_route(cfg: Any, start: Pose, goal: Pose, duration: float) -> RouteResult:
    """Simulate one route, timing every step by thread CPU time."""
    from fleetd.control import Controller
    from fleetd.errors import ControlError
    from fleetd.sim import simulate

    class Timed(Controller):
        def __init__(self, c: Any) -> None:
            super().__init__(c)
            self.cpu: list[float] = []

        def step(self, poses: Any, goal: Any = None, obstacles: Any = None,
                 stage: Any = None) -> Any:
            t0 = time.thread_time()
            res = super().step(poses, goal=goal, obstacles=obstacles, stage=stage)
            self.cpu.append(time.thread_time() - t0)
            return res

    ctrl = Timed(cfg)
    out = RouteResult(start, goal)
    try:
        res = simulate(cfg, goal, start=start_poses(cfg, start), controller=ctrl,
                       duration=duration)
    except ControlError as exc:
        out.reason = f"refused: {exc}"
        return out
    cpu = np.array(ctrl.cpu) * 1e3
    out.reason, out.t_arrive, out.ticks = res.reason, res.t_arrive, len(cpu)
    out.worst_ms = float(cpu.max())
    out.p99_ms = float(np.percentile(cpu, 99))
    out.over_20ms = int(np.count_nonzero(cpu > 20.0))
    out.unsolved = int(res.unsolved_ticks)
    out.stats = dict(ctrl.solver.stats)
    out.compiled = dict(ctrl.compiled_stats)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the routes; print a line each and the worst step; 0 on success."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.routes", description=__doc__
                                .split("\n\n")[0])
    p.add_argument("--routes", type=int, default=8, help="routes, the wall route first (8)")
    p.add_argument("--seed", type=int, default=21, help="seed of the random routes (21)")
    p.add_argument("--duration", type=float, default=120.0, help="simulated time limit [s]")
    p.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON")
    args = p.parse_args(argv)
    if args.routes < 1 or not args.duration > 0:
        p.error("--routes must be >= 1 and --duration > 0")
    from fleetd.config import load_config

    cfg = load_config(WAREHOUSE)
    routes = [WALL_ROUTE, *random_routes(cfg, args.routes - 1, args.seed)]
    results = []
    for k, (a, b) in enumerate(routes):
        r = run_route(cfg, a, b, args.duration)
        results.append(r)
        print(r.line(k), flush=True)
    worst = max(results, key=lambda r: r.worst_ms if math.isfinite(r.worst_ms) else -1.0)
    print(f"worst step over {len(results)} routes: {worst.worst_ms:.1f} ms "
          f"(route {results.index(worst)})")
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for r in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
