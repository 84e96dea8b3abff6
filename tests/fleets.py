"""Random fleets for tests: shapes, configs and poses (shared by every test module).

Everything takes a ``numpy.random.Generator`` so a test (or a hypothesis seed) reproduces its
fleet. Units: [m] and [rad].

Typical use::

    rng = np.random.default_rng(seed)
    cfg = random_config(rng, n=5)                       # random shape, all pairs
    poses = poses_on_shape(cfg, centroid=(1, 2), heading=0.3, rng=rng, noise=0.05)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fleetd.config import FleetConfig, parse_config
from fleetd.kinematics import offset_points

SQUARE4 = [[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]]
"""The paper's square of 2 m sides [m]."""


def regular_polygon(n: int, radius: float = 1.5) -> np.ndarray:
    """``n`` points on a circle of ``radius`` [m], the first on the +x axis."""
    a = 2.0 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def random_shape(
    rng: np.random.Generator, n: int, min_dist: float = 0.9, spread: float | None = None
) -> np.ndarray:
    """A random formation shape ``(n, 2)`` [m]: points at least ``min_dist`` apart.

    The points are drawn in a disk of radius ``spread`` (default grows with ``sqrt(n)``) and
    centred on their centroid; collinear draws are rejected.
    """
    radius = spread if spread is not None else 1.0 + 0.6 * math.sqrt(n)
    for _ in range(1000):
        pts: list[np.ndarray] = []
        while len(pts) < n:
            r = radius * math.sqrt(rng.uniform())
            a = rng.uniform(-math.pi, math.pi)
            p = np.array([r * math.cos(a), r * math.sin(a)])
            if all(np.linalg.norm(p - q) >= min_dist for q in pts):
                pts.append(p)
        shape = np.array(pts)
        shape -= shape.mean(axis=0)
        sv = np.linalg.svd(shape, compute_uv=False)
        if sv[-1] > 0.2 * sv[0]:
            return shape
    raise RuntimeError("could not draw a random shape")


def config_dict(
    shape: Any,
    *,
    edges: Any = "all",
    heading_weights: Any = None,
    starts: np.ndarray | None = None,
    **sections: Any,
) -> dict[str, Any]:
    """A config mapping for ``shape`` (``(n, 2)`` [m]); extra keyword sections are merged in.

    Example: ``config_dict(shape, stages={"payload": "confirm"}, obstacles=[...])``.
    """
    shape = np.asarray(shape, dtype=float)
    n = len(shape)
    robots = []
    for i in range(n):
        entry: dict[str, Any] = {"id": f"r{i + 1}"}
        if starts is not None:
            x, y, th = (float(v) for v in starts[i])
            entry["start"] = {"x": x, "y": y, "theta_deg": math.degrees(th)}
        robots.append(entry)
    formation: dict[str, Any] = {"shape": shape.tolist(), "edges": edges}
    if heading_weights is not None:
        formation["heading_weights"] = [float(a) for a in heading_weights]
    data: dict[str, Any] = {"fleet": "test", "robots": robots, "formation": formation}
    for key, value in sections.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return data


def make_config(shape: Any, **kwargs: Any) -> FleetConfig:
    """A validated :class:`FleetConfig` for ``shape``; see :func:`config_dict`."""
    return parse_config(config_dict(shape, **kwargs))


def random_weights(rng: np.random.Generator, shape: np.ndarray) -> np.ndarray:
    """Random heading weights ``a_i`` (sum 1) whose heading point is off the centroid."""
    n = len(shape)
    for _ in range(1000):
        w = rng.dirichlet(np.ones(n) * 0.5)
        if np.linalg.norm(w @ shape - shape.mean(axis=0)) > 0.3:
            return np.asarray(w)
    raise RuntimeError("could not draw heading weights")


def random_config(
    rng: np.random.Generator,
    n: int,
    *,
    edges: Any = "all",
    random_weights_: bool = True,
    **sections: Any,
) -> FleetConfig:
    """A random fleet: random shape, random heading weights (or the default front robots)."""
    shape = random_shape(rng, n)
    w = random_weights(rng, shape) if random_weights_ else None
    return make_config(shape, edges=edges, heading_weights=w, **sections)


def rotation(theta: float) -> np.ndarray:
    """2-D rotation matrix of ``theta`` [rad]."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def poses_on_shape(
    config: FleetConfig,
    centroid: tuple[float, float] = (0.0, 0.0),
    heading: float = 0.0,
    rng: np.random.Generator | None = None,
    noise: float = 0.0,
    robot_headings: np.ndarray | None = None,
) -> np.ndarray:
    """Robot poses ``(n, 3)`` whose offset points form the configured shape.

    The offset points are ``R(heading) shape + centroid`` (plus Gaussian ``noise`` [m] per
    coordinate); the robot headings are ``robot_headings`` or random (uniform) with ``rng``,
    else all ``heading``. So the team heading is ``heading`` up to the noise.
    """
    shape = np.asarray(config.formation.shape, dtype=float)
    shape = shape - shape.mean(axis=0)
    n = len(shape)
    pts = shape @ rotation(heading).T + np.asarray(centroid, dtype=float)
    if noise > 0.0:
        if rng is None:
            raise ValueError("noise needs an rng")
        pts = pts + rng.normal(scale=noise, size=pts.shape)
    if robot_headings is not None:
        th = np.asarray(robot_headings, dtype=float)
    elif rng is not None:
        th = rng.uniform(-math.pi, math.pi, n)
    else:
        th = np.full(n, heading)
    offset = np.array([config.robot_params(i).offset for i in range(n)])
    centres = pts - offset[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
    return np.column_stack([centres, th])


def offsets(config: FleetConfig) -> np.ndarray:
    """Offset ``l`` per robot ``(n,)`` [m]."""
    return np.array([config.robot_params(i).offset for i in range(len(config.robots))])


def points_of(config: FleetConfig, poses: np.ndarray) -> np.ndarray:
    """Offset points ``(n, 2)`` [m] of ``poses``."""
    return offset_points(poses, offsets(config))


def random_poses(rng: np.random.Generator, n: int, spread: float = 3.0) -> np.ndarray:
    """Uniformly random poses ``(n, 3)`` in a square of half side ``spread`` [m]."""
    return np.column_stack(
        [rng.uniform(-spread, spread, (n, 2)), rng.uniform(-math.pi, math.pi, n)]
    )
