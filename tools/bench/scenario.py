"""The benchmark's fleets and closed-loop runs: regular polygons driven through two obstacle points.

A case is ``n`` robots on a regular polygon of ``side`` [m] sides (offset points), ``all`` or
``rigid`` edges, heading point on robot 0. The run starts slightly out of formation (a few cm and
degrees of seeded noise, so that level 1 has work to do), drives the centroid from the origin
towards ``GOAL`` and passes two obstacle points that lie near the straight path, within the team
safety distance's reach, so that the team-avoidance rows are active in part of the run. Each step
the Controller's command is integrated exactly (:func:`integrate_unicycle`, ``dt = 1/rate``): the
state moves every step, no problem is repeated.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleetd.config import FleetConfig, parse_config
from fleetd.control import Controller, StepResult
from fleetd.control.tasks.base import Array
from fleetd.kinematics import integrate_unicycle

GOAL = (15.0, 0.0, np.radians(20.0))
"""Goal of the centroid and team heading ``(x [m], y [m], theta [rad])``: far enough that the
wheel limits bind in level 2 during the whole run."""
OBSTACLES = np.array([[3.0, 2.7], [4.5, -2.8]])
"""Two obstacle points near the path [m] (team safety distance 2.5 m by default)."""
DT = 0.02
"""Control period of the closed loop [s] (50 Hz)."""


@dataclass(frozen=True)
class Case:
    """One benchmark case.

    Attributes:
        n: number of robots.
        edges: ``"all"`` or ``"rigid"``.
        side: polygon side length [m].
        steps: closed-loop steps.
        noise: start noise: position sigma [m] (heading sigma = ``noise`` [rad] too).
        seed: noise seed.
    """

    n: int
    edges: str = "all"
    side: float = 2.0
    steps: int = 300
    noise: float = 0.03
    seed: int = 0

    @property
    def name(self) -> str:
        """Short label, e.g. ``n=20 rigid``."""
        return f"n={self.n} {self.edges}"


def polygon(n: int, side: float) -> Array:
    """``(n, 2)`` vertices of a regular polygon of ``side`` [m] centred on the origin."""
    radius = side / (2.0 * np.sin(np.pi / n))
    ang = 2.0 * np.pi * np.arange(n) / n
    return np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)


def fleet_config(case: Case, extra: dict[str, Any] | None = None) -> FleetConfig:
    """The fleet config of ``case`` (Husky-class defaults, heading point on robot 0)."""
    shape = polygon(case.n, case.side)
    weights = [0.0] * case.n
    weights[0] = 1.0
    data: dict[str, Any] = {
        "fleet": f"bench{case.n}",
        "robots": [{"id": f"r{i + 1}"} for i in range(case.n)],
        "formation": {"shape": shape.tolist(), "edges": case.edges, "heading_weights": weights},
    }
    data.update(extra or {})
    return parse_config(data, source=f"bench case {case.name}")


def start_poses(case: Case, offset: float = 0.3) -> Array:
    """``(n, 3)`` start poses: the offset points on the polygon, heading 0, plus seeded noise."""
    rng = np.random.default_rng(case.seed)
    pts = polygon(case.n, case.side)
    poses = np.zeros((case.n, 3))
    poses[:, 0] = pts[:, 0] - offset
    poses[:, 1] = pts[:, 1]
    poses += rng.normal(0.0, case.noise, size=poses.shape)
    return poses


def closed_loop(
    ctrl: Controller, case: Case, obstacles: Array = OBSTACLES
) -> Iterator[tuple[Array, StepResult, float]]:
    """Run ``case.steps`` S2 steps of ``ctrl`` in closed loop.

    Yields ``(poses the step saw (n, 3), result, step wall time [s])``; the next state is the
    exact integration of the result's command over :data:`DT`.
    """
    import time

    poses = start_poses(case, float(ctrl.offset[0]))
    for _ in range(case.steps):
        seen = poses.copy()
        t0 = time.perf_counter()
        res = ctrl.step(seen, goal=GOAL, obstacles=obstacles, stage="S2")
        dt = time.perf_counter() - t0
        yield seen, res, dt
        poses = integrate_unicycle(poses, np.asarray(res.u), DT)
