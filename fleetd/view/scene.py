"""The fleet as Foxglove messages: the ``/fleet/scene`` SceneUpdate and the ``/tf`` transforms.

Everything is in the ``map`` frame (the fleet config's world frame, z up) [m]:

* ``robot/<id>``: the robot as a box (``track`` wide, ``1.3 * track`` long, 0.25 m high) at its
  pose, an arrow along its heading and its id as a label;
* ``offsets``: the offset points (eq. 4) as small spheres;
* ``formation``: the formation edges, each coloured by its error ``|d - d*|`` (green at 0, red
  from :data:`EDGE_ERROR_RED` on);
* ``obstacle/<k>``: each configured obstacle, filled, with its safety contours at
  ``safety.individual`` (orange) and ``safety.team`` (red) [m];
* ``sensed``: the obstacle points the controller was given (the daemon: what the drivers sent);
* ``goal``: the final goal's formation outline and heading arrow, the current target and the
  waypoints;
* ``trail``: the centroid's path (the last :data:`TRAIL_POINTS` samples, every 0.2 s);
* ``job``: during a transport job (the line's ``job_targets``, ``docs/jobs.md``), each robot's
  target of the phase (its slot, its parking spot) as a flat disc in the robot's colour, and the
  assignment as a line from its offset point to that target.

The site's map (``map:``, issue 21) is not an entity of the scene: :func:`map_grid` makes it one
``foxglove.Grid`` for the ``/fleet/map`` channel (sent once, :mod:`fleetd.view.foxglove`).

Needs ``foxglove-sdk`` (the ``view`` extra).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from fleetd.config import FleetConfig
from fleetd.geometry import Circle, Obstacle, closest_many, convex_hull
from fleetd.gridmap import GridMap
from fleetd.runtime.channels import MAP_FRAME, entity_id, robot_frame
from fleetd.team import FleetGeometry

EDGE_ERROR_RED = 0.10
"""An edge with ``|d - d*|`` at least this is drawn red [m]."""
TRAIL_POINTS = 600
"""Centroid samples kept for the trail (2 min at one sample every 0.2 s)."""
TRAIL_EVERY_S = 0.2
"""Least time between two trail samples [s]."""
ROBOT_HEIGHT = 0.25
"""Height of a robot's box [m]."""

PALETTE = [
    (0.12, 0.47, 0.71),
    (1.0, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
    (0.89, 0.47, 0.76),
    (0.50, 0.50, 0.50),
    (0.74, 0.74, 0.13),
    (0.09, 0.75, 0.81),
    (0.84, 0.15, 0.16),
]
"""Robot colours (tab10), in formation order."""


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(yaw))


def _p3(x: float, y: float, z: float = 0.0) -> Point3:
    return Point3(x=float(x), y=float(y), z=float(z))


def timestamp(t: float) -> Timestamp:
    """A Foxglove timestamp of ``t`` seconds since the epoch."""
    sec = math.floor(t)
    return Timestamp(sec=int(sec), nsec=min(999_999_999, round((t - sec) * 1e9)))


MAP_RGBA = {"free": (235, 235, 235, 255), "occupied": (25, 25, 25, 255),
            "unknown": (128, 128, 128, 160)}
"""Colours of the map's cells in the ``/fleet/map`` grid (nav2's occupancy in the ``occupancy``
field; scale / raw values between free and occupied are shaded in between)."""
MAP_Z = -0.01
"""Height of the map's grid, under everything else [m]."""


def map_rgba(grid: GridMap) -> np.ndarray:
    """``(rows, cols, 4)`` colours of the map's cells (row 0 at the bottom), uint8."""
    occ = grid.occupancy
    rgba = np.empty((*occ.shape, 4), dtype=np.uint8)
    free, full = np.array(MAP_RGBA["free"], float), np.array(MAP_RGBA["occupied"], float)
    frac = np.clip(occ, 0, 100).astype(float)[..., None] / 100.0
    rgba[:] = np.round(free + (full - free) * frac).astype(np.uint8)
    rgba[occ < 0] = MAP_RGBA["unknown"]
    return rgba


def map_grid(grid: GridMap, t: float) -> Grid:
    """The map as one ``foxglove.Grid`` in the ``map`` frame, its corner at the map's origin.

    Fields per cell (5 bytes): ``occupancy`` (int8, nav2's -1 / 0..100) and ``red``, ``green``,
    ``blue``, ``alpha`` (uint8, :data:`MAP_RGBA`), rows from the bottom (the map's row 0).
    """
    data = np.empty((grid.rows, grid.cols, 5), dtype=np.uint8)
    data[..., 0] = grid.occupancy.view(np.uint8)
    data[..., 1:] = map_rgba(grid)
    num = PackedElementFieldNumericType
    fields = [PackedElementField(name="occupancy", offset=0, type=num.Int8)] + [
        PackedElementField(name=n, offset=1 + k, type=num.Uint8)
        for k, n in enumerate(("red", "green", "blue", "alpha"))
    ]
    return Grid(
        timestamp=timestamp(t),
        frame_id=MAP_FRAME,
        pose=_pose(grid.origin[0], grid.origin[1], MAP_Z),
        column_count=grid.cols,
        cell_size=Vector2(x=grid.resolution, y=grid.resolution),
        row_stride=grid.cols * 5,
        cell_stride=5,
        fields=fields,
        data=data.tobytes(),
    )


def edge_color(err: float | None) -> Color:
    """Green at 0, yellow half way, red from :data:`EDGE_ERROR_RED` on (grey when unknown)."""
    if err is None or not math.isfinite(err):
        return Color(r=0.6, g=0.6, b=0.6, a=1.0)
    s = min(1.0, abs(err) / EDGE_ERROR_RED)
    return Color(r=min(1.0, 2.0 * s), g=min(1.0, 2.0 * (1.0 - s)), b=0.1, a=1.0)


def contour(obstacle: Obstacle, distance: float, rays: int = 72) -> np.ndarray:
    """Points ``(rays, 2)`` [m] at ``distance`` from the obstacle, one per ray from its centre.

    Exact for circles and convex polygons (star-shaped around the vertex mean in general).
    """
    if isinstance(obstacle, Circle):
        c = np.asarray(obstacle.center, dtype=float)
        reach = float(obstacle.radius) + distance
        a = np.linspace(0.0, 2.0 * math.pi, rays, endpoint=False)
        return np.asarray(c + reach * np.stack([np.cos(a), np.sin(a)], axis=1))
    verts = np.asarray(obstacle.vertices, dtype=float)
    c = verts.mean(axis=0)
    a = np.linspace(0.0, 2.0 * math.pi, rays, endpoint=False)
    d = np.stack([np.cos(a), np.sin(a)], axis=1)
    lo = np.zeros(rays)
    hi = np.full(rays, float(np.linalg.norm(verts - c, axis=1).max()) + distance + 1.0)
    for _ in range(40):  # bisection on every ray at once
        mid = 0.5 * (lo + hi)
        pts = c + mid[:, None] * d
        dist = np.linalg.norm(closest_many(obstacle, pts) - pts, axis=1)
        inside = dist < distance
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return np.asarray(c + hi[:, None] * d)


def _spheres(
    ts: Timestamp, name: str, points: Any, z: float, size: float, colors: list[Color]
) -> SceneEntity:
    """One entity of spheres of ``size`` [m] at ``points`` ``(k, 2)`` [m], height ``z`` [m].

    ``colors``: one per point, or a single one for all.
    """
    return SceneEntity(
        timestamp=ts,
        frame_id=MAP_FRAME,
        id=entity_id(name),
        spheres=[
            SpherePrimitive(pose=_pose(float(p[0]), float(p[1]), z),
                            size=Vector3(x=size, y=size, z=size),
                            color=colors[i % len(colors)])
            for i, p in enumerate(points)
        ],
    )


def _loop(points: np.ndarray, color: Color, thickness: float, z: float = 0.02) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitiveLineType.LineLoop,
        pose=_pose(0.0, 0.0),
        thickness=thickness,
        points=[_p3(p[0], p[1], z) for p in points],
        color=color,
    )


class SceneBuilder:
    """Builds the scene and the transforms of one tick line.

    Args:
        config: the fleet config (shape, robots, obstacles, safety distances).

    """

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.ids = config.robot_ids()
        self.geo = FleetGeometry(config)
        self.trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        self._trail_pts: deque[Point3] = deque(maxlen=TRAIL_POINTS)  # the same, built once
        self._trail_t = -math.inf
        self.waypoints: list[tuple[float, float, float]] = []
        self._static = self._obstacles()

    def _obstacles(self) -> list[SceneEntity]:
        cfg = self.config
        out = []
        for k, o in enumerate(cfg.obstacle_shapes()):
            prims: dict[str, Any] = {}
            if isinstance(o, Circle):
                r = float(o.radius)
                cx, cy = (float(v) for v in o.center)
                prims["cylinders"] = [
                    CylinderPrimitive(
                        pose=_pose(cx, cy, 0.25),
                        size=Vector3(x=2 * r, y=2 * r, z=0.5),
                        bottom_scale=1.0,
                        top_scale=1.0,
                        color=Color(r=0.75, g=0.22, b=0.17, a=0.9),
                    )
                ]
                lines = []
            else:
                verts = np.asarray(o.vertices, dtype=float)
                lines = [_loop(verts, Color(r=0.75, g=0.22, b=0.17, a=1.0), 0.08)]
            lines.append(
                _loop(contour(o, cfg.safety.individual), Color(r=0.95, g=0.6, b=0.1, a=0.9), 0.03)
            )
            lines.append(
                _loop(contour(o, cfg.safety.team), Color(r=0.85, g=0.2, b=0.2, a=0.6), 0.03)
            )
            out.append(
                SceneEntity(frame_id=MAP_FRAME, id=entity_id("obstacle", k), lines=lines, **prims)
            )
        return out

    # ------------------------------------------------------------------ per tick
    def _robot(self, i: int, pose: list[float], ts: Timestamp) -> SceneEntity:
        x, y, th = (float(v) for v in pose)
        rgb = PALETTE[i % len(PALETTE)]
        track = float(self.geo.track[i])
        return SceneEntity(
            timestamp=ts,
            frame_id=MAP_FRAME,
            id=entity_id("robot", self.ids[i]),
            cubes=[
                CubePrimitive(
                    pose=_pose(x, y, ROBOT_HEIGHT / 2.0, th),
                    size=Vector3(x=1.3 * track, y=track, z=ROBOT_HEIGHT),
                    color=_color(rgb, 0.9),
                )
            ],
            arrows=[
                ArrowPrimitive(
                    pose=_pose(x, y, ROBOT_HEIGHT + 0.02, th),
                    shaft_length=0.9 * track,
                    shaft_diameter=0.06,
                    head_length=0.25,
                    head_diameter=0.16,
                    color=Color(r=0.1, g=0.1, b=0.1, a=1.0),
                )
            ],
            texts=[
                TextPrimitive(
                    pose=_pose(x, y, ROBOT_HEIGHT + 0.4),
                    billboard=True,
                    font_size=14.0,
                    scale_invariant=True,
                    color=Color(r=0.0, g=0.0, b=0.0, a=1.0),
                    text=self.ids[i],
                )
            ],
        )

    def _goal(self, line: dict[str, Any], ts: Timestamp) -> SceneEntity | None:
        final = line.get("final_goal") or line.get("goal")
        if final is None or not _is_pose(final):
            return None
        gx, gy, gth = (float(v) for v in final)
        pts = self.geo.goal_points((gx, gy, gth))
        green = Color(r=0.15, g=0.68, b=0.38, a=1.0)
        lines = [_loop(pts[_hull(self.geo.shape)], green, 0.04)]
        spheres = []
        wps = [w for w in self.waypoints if len(self.waypoints) > 1]
        if wps:
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    pose=_pose(0.0, 0.0),
                    thickness=0.03,
                    points=[_p3(w[0], w[1], 0.03) for w in wps],
                    color=Color(r=0.15, g=0.68, b=0.38, a=0.6),
                )
            )
            spheres += [
                SpherePrimitive(pose=_pose(w[0], w[1], 0.05), size=Vector3(x=0.2, y=0.2, z=0.2),
                                color=green)
                for w in wps
            ]
        target = line.get("goal")
        arrows = [
            ArrowPrimitive(pose=_pose(gx, gy, 0.05, gth), shaft_length=0.8, shaft_diameter=0.08,
                           head_length=0.3, head_diameter=0.22, color=green)
        ]
        if target is not None and _is_pose(target) and list(target) != list(final):
            tx, ty, tth = (float(v) for v in target)
            arrows.append(
                ArrowPrimitive(pose=_pose(tx, ty, 0.05, tth), shaft_length=0.6,
                               shaft_diameter=0.06, head_length=0.25, head_diameter=0.18,
                               color=Color(r=0.2, g=0.5, b=0.9, a=1.0))
            )
        return SceneEntity(timestamp=ts, frame_id=MAP_FRAME, id=entity_id("goal"), lines=lines,
                           arrows=arrows, spheres=spheres)

    def _job(self, line: dict[str, Any], ts: Timestamp) -> SceneEntity | None:
        """The job's targets and assignment (None without a job or a robot without a pose)."""
        targets = line.get("job_targets")
        poses = line.get("poses")
        n = len(self.ids)
        if not (isinstance(targets, list) and len(targets) == n and isinstance(poses, list)
                and len(poses) >= n and all(_is_pose(p) for p in poses[:n])
                and all(isinstance(q, list) and len(q) == 2 and all(_finite(v) for v in q)
                        for q in targets)):
            return None
        pts = self.geo.points(np.asarray(poses[:n], dtype=float))
        discs = []
        seg: list[Point3] = []
        cols: list[Color] = []
        for i, (tx, ty) in enumerate(targets):
            c = _color(PALETTE[i % len(PALETTE)], 0.6)
            discs.append(CylinderPrimitive(pose=_pose(float(tx), float(ty), 0.01),
                                           size=Vector3(x=0.3, y=0.3, z=0.02), bottom_scale=1.0,
                                           top_scale=1.0, color=c))
            seg += [_p3(pts[i][0], pts[i][1], 0.06), _p3(float(tx), float(ty), 0.06)]
            cols += [c, c]
        line_prim = LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0.0, 0.0),
                                  thickness=0.02, points=seg, colors=cols)
        return SceneEntity(timestamp=ts, frame_id=MAP_FRAME, id=entity_id("job"),
                           cylinders=discs, lines=[line_prim])

    def follow(self, line: dict[str, Any], t: float) -> None:
        """Add the line's centroid to the trail (one sample every :data:`TRAIL_EVERY_S`)."""
        cen = line.get("centroid")
        if isinstance(cen, list) and len(cen) == 2 and all(_finite(v) for v in cen):
            if t - self._trail_t >= TRAIL_EVERY_S:
                self.trail.append((float(cen[0]), float(cen[1])))
                self._trail_pts.append(_p3(float(cen[0]), float(cen[1]), 0.01))
                self._trail_t = t

    def scene(
        self, line: dict[str, Any], t: float, sensed: Any = None
    ) -> SceneUpdate:
        """The SceneUpdate of one tick line at wall time ``t`` [s] (robots without a pose left out).

        ``sensed``: the obstacle points ``(k, 2)`` [m] given to the controller, or None.
        """
        ts = timestamp(t)
        entities: list[SceneEntity] = list(self._static)
        poses = line.get("poses")
        known: list[int] = []
        if isinstance(poses, list):
            for i, p in enumerate(poses[: len(self.ids)]):
                if _is_pose(p):
                    entities.append(self._robot(i, p, ts))
                    known.append(i)
        if known and len(known) == len(self.ids):
            arr = np.asarray(poses, dtype=float)
            pts = self.geo.points(arr)
            palette = [_color(c) for c in PALETTE]
            entities.append(_spheres(ts, "offsets", pts, 0.1, 0.12, palette))
            fe = line.get("formation_error")
            errs = list(fe) if isinstance(fe, list) else [None] * len(self.geo.edges)
            seg: list[Point3] = []
            cols: list[Color] = []
            for e, (a, b) in enumerate(self.geo.edges):
                c = edge_color(errs[e] if e < len(errs) else None)
                seg += [_p3(pts[a][0], pts[a][1], 0.1), _p3(pts[b][0], pts[b][1], 0.1)]
                cols += [c, c]
            entities.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id=MAP_FRAME,
                    id=entity_id("formation"),
                    lines=[LinePrimitive(type=LinePrimitiveLineType.LineList,
                                         pose=_pose(0.0, 0.0), thickness=0.04, points=seg,
                                         colors=cols)],
                )
            )
        self.follow(line, t)
        if len(self.trail) >= 2:
            entities.append(
                SceneEntity(
                    timestamp=ts,
                    frame_id=MAP_FRAME,
                    id=entity_id("trail"),
                    lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip,
                                         pose=_pose(0.0, 0.0), thickness=0.03,
                                         points=list(self._trail_pts),
                                         color=Color(r=0.1, g=0.1, b=0.1, a=0.7))],
                )
            )
        goal = self._goal(line, ts)
        if goal is not None:
            entities.append(goal)
        job = self._job(line, ts)
        if job is not None:
            entities.append(job)
        if sensed is not None and len(sensed):
            pts_s = np.asarray(sensed, dtype=float).reshape(-1, 2)
            magenta = [Color(r=0.9, g=0.1, b=0.6, a=1.0)]
            entities.append(_spheres(ts, "sensed", pts_s[:512], 0.05, 0.08, magenta))
        return SceneUpdate(entities=entities)

    def transforms(self, line: dict[str, Any], t: float) -> FrameTransforms | None:
        """``map`` -> ``<robot id>`` for every robot with a pose (None when there is none)."""
        poses = line.get("poses")
        if not isinstance(poses, list):
            return None
        ts = timestamp(t)
        tfs = [
            FrameTransform(
                timestamp=ts,
                parent_frame_id=MAP_FRAME,
                child_frame_id=robot_frame(self.ids[i]),
                translation=Vector3(x=float(p[0]), y=float(p[1]), z=0.0),
                rotation=_quat(float(p[2])),
            )
            for i, p in enumerate(poses[: len(self.ids)])
            if _is_pose(p)
        ]
        return FrameTransforms(transforms=tfs) if tfs else None


def _finite(v: Any) -> bool:
    return isinstance(v, int | float) and math.isfinite(v)


def _is_pose(p: Any) -> bool:
    return isinstance(p, list | tuple) and len(p) == 3 and all(_finite(v) for v in p)


def _hull(shape: np.ndarray) -> list[int]:
    """Indices of the shape's convex hull, counter-clockwise (all points when degenerate)."""
    hull = convex_hull(shape)
    return hull if len(hull) >= 2 else list(range(len(shape)))
