"""Figures of a run from its record (``fleetd plot RECORD --out DIR``).

Reads records of the simulator and of the daemon alike, JSON lines or MCAP, through one reader
(:func:`fleetd.runtime.record.read_record`), and
writes PNG files with the matplotlib Agg backend (no display needed):

* ``trajectories.png``: the offset point path of every robot, the formation polygon drawn at
  regular intervals, the centroid path, start and goal (an arrow gives the goal heading), the
  obstacles with their safety contours (``safety.individual`` around each obstacle, dotted, and
  ``safety.team``, dashed: the centroid stays outside the latter in S2), and the planned path
  of the centroid when the record carries one (``planner: visibility``); with a ``map`` (issue
  21) the occupancy grid under everything (blocked cells dark, unknown gray, free white) with
  the same two contours around its blocked cells (the map is read from the file the record's
  header names; a map that cannot be read is left out with a warning);
* ``formation_error.png``: the inter-distance errors ``d - d*`` per edge [m] over time with the
  stages shaded, and the same magnified to the S2 range (the paper's Fig. 7a-b); with
  ``formation.task: frame`` each robot's distance from its place in the team frame
  ``||e_i||`` [m] instead;
* ``heading_error.png``: the team heading error [deg] with a +-5 deg band (Fig. 7c);
* ``wheels.png``: every robot's left and right wheel speed [rad/s] against its limits.

Given several records (e.g. the HQP and the leader-follower baseline on one scenario), each gets
its figures prefixed with its label, and ``comparison.png`` sets their trajectories and
inter-distance errors side by side (the paper's Fig. 6).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fleetd import kinematics as kin
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import FleetError
from fleetd.geometry import Circle, Obstacle, closest_many, convex_hull
from fleetd.runtime.record import Record, read_record
from fleetd.team import FleetGeometry

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes
    from matplotlib.patches import Patch

Array = NDArray[np.float64]


def _pyplot() -> Any:
    """Import matplotlib's pyplot on the Agg backend (only when a figure is drawn).

    Raises:
        FleetError: matplotlib (the ``plot`` extra) is not installed.

    """
    try:
        import matplotlib
    except ImportError:
        raise FleetError(
            "plotting needs matplotlib: pip install 'fleetd[plot]'"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


class _LazyPyplot:
    """``plt`` imported on first use, so ``fleetd`` starts without matplotlib."""

    def __getattr__(self, name: str) -> Any:
        return getattr(_pyplot(), name)


plt = _LazyPyplot()


def _patch(**kwargs: Any) -> Patch:
    from matplotlib.patches import Patch

    return Patch(**kwargs)

STAGE_COLOURS: dict[str, str] = {
    "S1": "#f6c28b",
    "S2": "#a9cce3",
    "WAIT_CONFIRM": "#f9e79f",
    "ARRIVED": "#abebc6",
    "HOLD": "#d5d8dc",
    "STOPPED": "#f5b7b1",
}
"""Background colour of each stage in the time plots (IDLE is left white)."""

DPI = 110


@dataclass
class Series:
    """The time series of one record, ready to plot.

    Attributes:
        label: a short name for titles and file names.
        config: the fleet config of the record's header.
        t: tick times ``(T,)`` [s].
        stages: stage per tick.
        poses: robot centre poses ``(T, n, 3)`` [m, m, rad].
        points: offset points ``(T, n, 2)`` [m].
        wheels: wheel speeds ``(T, n, 2)`` [rad/s] (NaN where missing).
        formation_error: ``d - d*`` ``(T, m)`` [m].
        centroid: ``(T, 2)`` [m].
        heading_error: team heading error ``(T,)`` [rad] (NaN without goal).
        goals: the distinct goals ``(x, y, theta)`` [m, m, rad] in order of appearance.
        plans: the distinct planned centroid paths ``(k, 2)`` [m] in order of appearance (the
            simulator's header ``sim.plans``, one per leg, or the daemon's telemetry ``plan``).
        replanned: the plans come from the daemon's ticks: the later replace the earlier.
        error_labels: one label per column of ``formation_error``.

    """

    label: str
    config: FleetConfig
    t: Array
    stages: list[str]
    poses: Array
    points: Array
    wheels: Array
    formation_error: Array
    centroid: Array
    heading_error: Array
    goals: list[tuple[float, float, float]]
    plans: list[Array] = dataclasses.field(default_factory=list)
    replanned: bool = False
    error_labels: list[str] = dataclasses.field(default_factory=list)


def _plan_paths(header: dict[str, Any], ticks: list[dict[str, Any]]) -> list[Array]:
    """The distinct planned paths of a record, oldest first.

    The simulator's header ``sim.plans`` (one per leg) or else the daemon's tick ``plan``
    fields (a replan adds one).
    """
    found: list[Any] = []
    sim = header.get("sim")
    if isinstance(sim, dict):
        plans = sim.get("plans") or ([sim["plan"]] if sim.get("plan") else [])
        found += [p for p in plans if isinstance(p, dict)]
    if not found:
        found += [tk["plan"] for tk in ticks if isinstance(tk.get("plan"), dict)]
    out: list[Array] = []
    for plan in found:
        try:
            path = np.asarray(plan.get("path"), dtype=float)
        except (TypeError, ValueError):
            continue
        if path.ndim == 2 and path.shape[1] == 2 and len(path) >= 2:
            if not any(q.shape == path.shape and np.allclose(q, path) for q in out):
                out.append(path)
    return out


def _label(record: Record, path: Path) -> str:
    sim = record.header.get("sim")
    if isinstance(sim, dict) and isinstance(sim.get("controller"), str):
        return str(sim["controller"])
    return path.stem


def record_config(record: Record) -> FleetConfig:
    """Return the fleet config of a record's header, ignoring non-config header fields.

    Writers may add header fields (``version``, ``started``, ``source``, the simulator's ``sim``
    block); only the :class:`FleetConfig` fields are validated.

    Raises:
        ConfigError: the header's config fields are not a valid config.

    """
    data = {k: v for k, v in record.header.items() if k in FleetConfig.model_fields}
    return parse_config(data, "record header")


def _all_poses(poses: list[Any], n: int) -> bool:
    """Whether ``poses`` holds ``n`` finite poses (no robot missing)."""
    try:
        arr = np.asarray(poses, dtype=float)
    except (TypeError, ValueError):
        return False
    return arr.shape == (n, 3) and bool(np.isfinite(arr).all())


def load_series(path: str | Path, label: str | None = None) -> Series:
    """Read a record into a :class:`Series`.

    Raises:
        FleetError: the record cannot be read, its header is not a valid config, or it holds no
            tick with poses.

    """
    p = Path(path)
    rec = read_record(p)
    config = record_config(rec)
    geo = FleetGeometry(config)
    ticks = [tk for tk in rec.ticks if isinstance(tk.get("poses"), list)]
    # A daemon record holds ticks before every driver was seen (poses null): nothing to draw.
    ticks = [tk for tk in ticks if _all_poses(tk["poses"], geo.n)]
    if not ticks:
        raise FleetError(f"{p}: no tick with {geo.n} poses to plot")
    t = np.array([float(tk.get("t", k)) for k, tk in enumerate(ticks)])
    poses = np.array([tk["poses"] for tk in ticks], dtype=float)
    points = np.stack([geo.points(ps) for ps in poses])
    fe = np.stack([geo.formation_error(pt) for pt in points])
    cen = points.mean(axis=1)
    wheels = np.full((len(ticks), geo.n, 2), np.nan)
    for k, tk in enumerate(ticks):
        w = tk.get("wheels")
        if isinstance(w, list):
            arr = np.array([[np.nan if v is None else v for v in row] for row in w], dtype=float)
            if arr.shape == (geo.n, 2):
                wheels[k] = arr
    he = np.full(len(ticks), np.nan)
    goals: list[tuple[float, float, float]] = []
    for k, tk in enumerate(ticks):
        g = tk.get("goal")
        if isinstance(g, list) and len(g) == 3 and all(isinstance(v, int | float) for v in g):
            goal = (float(g[0]), float(g[1]), float(g[2]))
            if not goals or goals[-1] != goal:
                goals.append(goal)
            he[k] = float(kin.wrap_angle(geo.heading(points[k]) - goal[2]))
    stages = [str(tk.get("stage", "?")) for tk in ticks]
    return Series(
        label=label or _label(rec, p),
        config=config,
        t=t,
        stages=stages,
        poses=poses,
        points=points,
        wheels=wheels,
        formation_error=fe,
        centroid=cen,
        heading_error=he,
        goals=goals,
        plans=_plan_paths(rec.header, ticks),
        replanned=not isinstance(rec.header.get("sim"), dict),
        error_labels=geo.error_labels(),
    )


# --------------------------------------------------------------------------------------------
# Drawing helpers
# --------------------------------------------------------------------------------------------


def _distance_field(obstacle: Obstacle, xx: Array, yy: Array) -> Array:
    """Distance of every grid point to the obstacle, 0 inside [m] (vectorised)."""
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
    d = np.linalg.norm(closest_many(obstacle, pts) - pts, axis=1)
    return np.asarray(d.reshape(xx.shape))


def _draw_obstacles(
    ax: Axes, config: FleetConfig, bounds: tuple[float, float, float, float]
) -> None:
    x0, x1, y0, y1 = bounds
    xs = np.linspace(x0, x1, 320)
    ys = np.linspace(y0, y1, 320)
    xx, yy = np.meshgrid(xs, ys)
    for o in config.obstacle_shapes():
        if isinstance(o, Circle):
            ax.add_patch(plt.Circle(o.center, o.radius, color="#c0392b", alpha=0.85, zorder=3))
        else:
            ax.add_patch(
                plt.Polygon(np.asarray(o.vertices), color="#c0392b", alpha=0.85, zorder=3)
            )
        field = _distance_field(o, xx, yy)
        ax.contour(xx, yy, field, levels=[config.safety.individual], colors="#c0392b",
                   linestyles=":", linewidths=1.0, zorder=2)
        ax.contour(xx, yy, field, levels=[config.safety.team], colors="#c0392b",
                   linestyles="--", linewidths=0.9, alpha=0.7, zorder=2)


MAP_COLOURS = {"free": 1.0, "unknown": 0.78, "blocked": 0.15}
"""Gray levels of the map's cells in ``trajectories.png`` (1 = white)."""
MAP_CONTOUR_CELLS = 700
"""The map's safety contours are traced on at most this many cells per side (subsampled)."""


def _draw_map(ax: Axes, config: FleetConfig, bounds: tuple[float, float, float, float]) -> bool:
    """The occupancy grid under the trajectories, with its safety contours; False without one."""
    if config.map is None:
        return False
    try:
        grid = config.grid_map()
    except FleetError as exc:
        print(f"fleetd plot: the map is left out: {exc}", file=sys.stderr)
        return False
    assert grid is not None
    occ = grid.occupancy
    shade = np.full(occ.shape, MAP_COLOURS["free"], dtype=np.float32)
    mid = (occ > 0) & (occ < 100)  # scale / raw: between free and occupied
    shade[mid] = 1.0 - (1.0 - MAP_COLOURS["blocked"]) * occ[mid] / 100.0
    shade[occ < 0] = MAP_COLOURS["unknown"]
    shade[grid.blocked] = MAP_COLOURS["blocked"]
    x0, x1, y0, y1 = grid.bounds
    ax.imshow(shade, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=(x0, x1, y0, y1),
              interpolation="nearest", zorder=0.5)
    # the contours, on the part of the map in view
    r0, c0 = (max(0, int(v)) for v in ((bounds[2] - y0) / grid.resolution,
                                        (bounds[0] - x0) / grid.resolution))
    r1 = min(grid.rows, math.ceil((bounds[3] - y0) / grid.resolution) + 1)
    c1 = min(grid.cols, math.ceil((bounds[1] - x0) / grid.resolution) + 1)
    if r1 - r0 > 2 and c1 - c0 > 2:
        step = max(1, math.ceil(max(r1 - r0, c1 - c0) / MAP_CONTOUR_CELLS))
        field = grid.clearance_field()[r0:r1:step, c0:c1:step]
        xs = x0 + (np.arange(c0, c1, step) + 0.5) * grid.resolution
        ys = y0 + (np.arange(r0, r1, step) + 0.5) * grid.resolution
        ax.contour(xs, ys, field, levels=[config.safety.individual], colors="#c0392b",
                   linestyles=":", linewidths=0.8, zorder=2)
        ax.contour(xs, ys, field, levels=[config.safety.team], colors="#c0392b",
                   linestyles="--", linewidths=0.7, alpha=0.7, zorder=2)
    return True


def _bounds(s: Series) -> tuple[float, float, float, float]:
    pts = [s.points.reshape(-1, 2), s.poses[:, :, :2].reshape(-1, 2)]
    pts += [np.array([[g[0], g[1]]]) for g in s.goals]
    for o in s.config.obstacle_shapes():
        if isinstance(o, Circle):
            r = o.radius
            pts.append(np.array([o.center]) + np.array([[-r, -r], [r, r]]))
        else:
            pts.append(np.asarray(o.vertices))
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0) - 1.0, allp.max(axis=0) + 1.0
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _colours(n: int) -> list[Any]:
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def draw_trajectories(ax: Axes, s: Series, snapshots: int = 8) -> None:
    """Trajectories with the formation polygon, obstacles, start and goal on ``ax``."""
    cfg = s.config
    geo = FleetGeometry(cfg)
    bounds = _bounds(s)
    drawn_map = _draw_map(ax, cfg, bounds)
    _draw_obstacles(ax, cfg, bounds)
    hull = convex_hull(geo.shape)
    inner = [i for i in range(geo.n) if i not in hull]
    # Snapshots of the formation at regular intervals (and the first and last tick).
    ks = np.unique(np.linspace(0, len(s.t) - 1, max(2, snapshots)).round().astype(int))
    for j, k in enumerate(ks):
        poly = s.points[k][hull + hull[:1]]
        alpha = 0.25 + 0.6 * j / max(1, len(ks) - 1)
        ax.plot(poly[:, 0], poly[:, 1], "-", color="0.25", lw=1.0, alpha=alpha, zorder=4)
        for i in inner:
            for h in hull:
                seg = s.points[k][[i, h]]
                ax.plot(seg[:, 0], seg[:, 1], "-", color="0.5", lw=0.5, alpha=alpha * 0.6,
                        zorder=4)
    cols = _colours(geo.n)
    for i, rid in enumerate(cfg.robot_ids()):
        ax.plot(s.points[:, i, 0], s.points[:, i, 1], "-", color=cols[i], lw=1.4,
                label=f"{rid}", zorder=5)
        ax.plot(*s.points[0, i], "o", color=cols[i], ms=4, zorder=6)
        ax.plot(*s.points[-1, i], "s", color=cols[i], ms=4, zorder=6)
    ax.plot(s.centroid[:, 0], s.centroid[:, 1], "--", color="k", lw=1.0, label="centroid",
            zorder=5)
    for j, path in enumerate(s.plans):
        # The simulator's plans are its legs; the daemon's later plans replace earlier ones.
        old = s.replanned and j < len(s.plans) - 1
        label = ("earlier plan" if j == 0 else None) if old else (
            "planned path" if j == (len(s.plans) - 1 if s.replanned else 0) else None)
        ax.plot(path[:, 0], path[:, 1], ":" if old else "-", color="#8e44ad", lw=1.6,
                marker="o", ms=3, alpha=0.6 if old else 0.9, zorder=6, label=label)
    for g in s.goals:
        ax.plot(g[0], g[1], "*", color="#27ae60", ms=14, mec="k", zorder=7)
        ax.annotate("", xy=(g[0] + 0.8 * math.cos(g[2]), g[1] + 0.8 * math.sin(g[2])),
                    xytext=(g[0], g[1]), zorder=7,
                    arrowprops={"arrowstyle": "->", "color": "#27ae60", "lw": 2})
    handles, labels = ax.get_legend_handles_labels()
    handles += [
        plt.Line2D([], [], color="0.25", lw=1.0),
        plt.Line2D([], [], marker="*", color="#27ae60", mec="k", ls="", ms=10),
    ]
    labels += ["formation", "goal (arrow: heading)"]
    if drawn_map:
        handles += [_patch(color=str(MAP_COLOURS["blocked"])),
                    _patch(color=str(MAP_COLOURS["unknown"]), ec="0.5")]
        labels += ["map: blocked", "map: unknown"]
    if cfg.obstacles:
        handles.append(_patch(color="#c0392b", alpha=0.85))
        labels.append("obstacle")
    if cfg.obstacles or drawn_map:
        handles += [
            plt.Line2D([], [], color="#c0392b", ls=":"),
            plt.Line2D([], [], color="#c0392b", ls="--"),
        ]
        labels += [
            f"safety.individual {cfg.safety.individual:g} m",
            f"safety.team {cfg.safety.team:g} m",
        ]
    ax.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              framealpha=0.85)
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)


def shade_stages(ax: Axes, s: Series) -> list[Patch]:
    """Shade the stage intervals behind a time plot; returns legend patches of the stages seen."""
    seen: dict[str, Patch] = {}
    if not len(s.t):
        return []
    dt = float(np.median(np.diff(s.t))) if len(s.t) > 1 else 0.0
    start = 0
    for k in range(1, len(s.t) + 1):
        if k == len(s.t) or s.stages[k] != s.stages[start]:
            st = s.stages[start]
            col = STAGE_COLOURS.get(st)
            if col is not None:
                ax.axvspan(s.t[start], s.t[k - 1] + dt, color=col, alpha=0.45, lw=0, zorder=0)
                seen.setdefault(st, _patch(color=col, alpha=0.45, label=st))
            start = k
    return list(seen.values())


def settled_s2(s: Series, after: float = 5.0) -> NDArray[np.bool_]:
    """Mask of the S2 ticks at least ``after`` [s] past the latest entry into S2."""
    in_s2 = np.array([st == "S2" for st in s.stages], dtype=bool)
    out = np.zeros_like(in_s2)
    entry = None
    for k, flag in enumerate(in_s2):
        if flag and (k == 0 or not in_s2[k - 1]):
            entry = s.t[k]
        out[k] = bool(flag and entry is not None and s.t[k] >= entry + after)
    return out


def _edge_labels(cfg: FleetConfig) -> list[str]:
    return [f"d{i + 1}{j + 1}" if len(cfg.robots) < 10 else f"d{i + 1}-{j + 1}"
            for i, j in cfg.edges()]


def draw_formation_error(ax: Axes, s: Series, *, magnify: bool = False) -> None:
    """Inter-distance errors per edge over time, stages shaded; ``magnify``: zoom on S2."""
    patches = shade_stages(ax, s)
    labels = s.error_labels or _edge_labels(s.config)
    frame = s.config.formation_task() == "frame"
    what = "||e_i||" if frame else "|d - d*|"
    m = s.formation_error.shape[1]
    cols = plt.get_cmap("tab10" if m <= 10 else "tab20")
    for e in range(m):
        ax.plot(s.t, s.formation_error[:, e], lw=1.0, color=cols(e % cols.N), label=labels[e])
    ax.axhline(0.0, color="k", lw=0.6)
    in_s2 = np.array([st == "S2" for st in s.stages])
    if magnify and in_s2.any():
        peak = float(np.abs(s.formation_error[in_s2]).max())
        settled = settled_s2(s)
        title = f"magnified to S2: max {what} = {peak * 1000:.3g} mm"
        if settled.any():
            late = float(np.abs(s.formation_error[settled]).max())
            title += f"; from 5 s after entering S2: {late * 1000:.3g} mm"
            peak = late
        lim = max(peak * 1.3, 1e-6)
        ax.set_ylim(-lim, lim)
        ax.set_title(title, fontsize=9)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||e_i|| (team frame) [m]" if frame else "d - d* [m]")
    ax.grid(True, alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    if len(handles) > 15:
        handles, names = [], []
    hs: list[Artist] = [*handles, *patches]
    ns: list[str] = [*names, *(str(p.get_label()) for p in patches)]
    ax.legend(hs, ns, fontsize=7, ncol=max(1, len(hs) // 6), loc="upper right", framealpha=0.85)


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig_trajectories(s: Series, path: Path) -> Path:
    """``trajectories.png``."""
    x0, x1, y0, y1 = _bounds(s)
    width = 11.0
    height = min(9.0, max(4.0, (width - 2.5) * (y1 - y0) / max(x1 - x0, 1e-9) + 1.0))
    fig, ax = plt.subplots(figsize=(width, height))
    draw_trajectories(ax, s)
    ax.set_title(f"{s.config.fleet} [{s.label}]: offset point trajectories and formation")
    return _save(fig, path)


def fig_formation_error(s: Series, path: Path) -> Path:
    """``formation_error.png``: full range and magnified to S2."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    draw_formation_error(axes[0], s)
    what = ("formation errors in the team frame" if s.config.formation_task() == "frame"
            else "inter-distance errors")
    axes[0].set_title(f"{s.config.fleet} [{s.label}]: {what}")
    draw_formation_error(axes[1], s, magnify=True)
    return _save(fig, path)


def fig_heading_error(s: Series, path: Path) -> Path:
    """``heading_error.png``: team heading error [deg]."""
    fig, ax = plt.subplots(figsize=(10, 4))
    patches = shade_stages(ax, s)
    ax.plot(s.t, np.degrees(s.heading_error), color="#1f4e79", lw=1.3, label="heading error")
    ax.axhspan(-5.0, 5.0, color="#27ae60", alpha=0.12, label="+-5 deg")
    tol = s.config.stages.arrive_heading_deg
    ax.axhline(tol, color="#27ae60", ls=":", lw=0.8)
    ax.axhline(-tol, color="#27ae60", ls=":", lw=0.8, label=f"arrive +-{tol:g} deg")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("theta_c - theta_d [deg]")
    ax.set_title(f"{s.config.fleet} [{s.label}]: team heading error")
    ax.grid(True, alpha=0.3)
    h, n = ax.get_legend_handles_labels()
    hs: list[Artist] = [*h, *patches]
    ns: list[str] = [*n, *(str(p.get_label()) for p in patches)]
    ax.legend(hs, ns, fontsize=8, loc="upper right")
    return _save(fig, path)


def fig_wheels(s: Series, path: Path) -> Path:
    """``wheels.png``: wheel speeds per robot against their limits."""
    cfg = s.config
    n = len(cfg.robots)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.5 + 1.45 * n), sharex=True, squeeze=False)
    for i, rid in enumerate(cfg.robot_ids()):
        ax = axes[i, 0]
        p = cfg.robot_params(i)
        patches = shade_stages(ax, s)
        ax.plot(s.t, s.wheels[:, i, 0], lw=1.0, color="#2874a6", label="left")
        ax.plot(s.t, s.wheels[:, i, 1], lw=1.0, color="#d35400", label="right")
        ax.axhline(p.wheel_speed_max, color="#c0392b", ls="--", lw=0.9, label="limits")
        ax.axhline(p.wheel_speed_min, color="#c0392b", ls="--", lw=0.9)
        span = p.wheel_speed_max - p.wheel_speed_min
        ax.set_ylim(p.wheel_speed_min - 0.1 * span, p.wheel_speed_max + 0.1 * span)
        ax.set_ylabel(f"{rid}\n[rad/s]")
        ax.grid(True, alpha=0.3)
        if i == 0:
            h, names = ax.get_legend_handles_labels()
            hs: list[Artist] = [*h, *patches]
            ns: list[str] = [*names, *(str(q.get_label()) for q in patches)]
            ax.legend(hs, ns, fontsize=7, ncol=len(hs), loc="upper right")
            ax.set_title(f"{cfg.fleet} [{s.label}]: wheel speeds against their limits")
    axes[-1, 0].set_xlabel("t [s]")
    return _save(fig, path)


def fig_comparison(series: Sequence[Series], path: Path) -> Path:
    """``comparison.png``: trajectories and inter-distance errors of each run (Fig. 6)."""
    k = len(series)
    fig, axes = plt.subplots(k, 2, figsize=(14, 5.2 * k), squeeze=False)
    for r, s in enumerate(series):
        draw_trajectories(axes[r, 0], s)
        axes[r, 0].set_title(f"({chr(97 + 2 * r)}) {s.label}: trajectories")
        draw_formation_error(axes[r, 1], s)
        in_s2 = np.array([st == "S2" for st in s.stages])
        peak = float(np.abs(s.formation_error[in_s2]).max()) if in_s2.any() else math.nan
        axes[r, 1].set_title(
            f"({chr(98 + 2 * r)}) {s.label}: inter-distance errors (max in S2 {peak * 1000:.3g} mm)"
        )
    lims = [a.get_ylim() for a in axes[:, 1]]
    lo, hi = min(v[0] for v in lims), max(v[1] for v in lims)
    for a in axes[:, 1]:
        a.set_ylim(lo, hi)
    return _save(fig, path)


def plot_series(s: Series, out: Path, prefix: str = "") -> list[Path]:
    """Write the four figures of one run into ``out``; returns the files."""
    out.mkdir(parents=True, exist_ok=True)
    return [
        fig_trajectories(s, out / f"{prefix}trajectories.png"),
        fig_formation_error(s, out / f"{prefix}formation_error.png"),
        fig_heading_error(s, out / f"{prefix}heading_error.png"),
        fig_wheels(s, out / f"{prefix}wheels.png"),
    ]


def plot_records(paths: Sequence[str | Path], out: str | Path) -> list[Path]:
    """Plot one or more records into ``out``.

    One record: its four figures. Several: each one's figures prefixed ``<label>-``, and
    ``comparison.png``.

    Raises:
        FleetError: a record cannot be read or plotted; nothing is written for a bad record set.

    """
    if not paths:
        raise FleetError("no record to plot")
    series = [load_series(p) for p in paths]
    labels = [s.label for s in series]
    for k, s in enumerate(series):
        if labels.count(s.label) > 1:
            s.label = f"{s.label}-{k + 1}"
    outdir = Path(out)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetError(f"cannot create {outdir}: {exc.strerror}") from None
    files: list[Path] = []
    if len(series) == 1:
        return plot_series(series[0], outdir)
    for s in series:
        files += plot_series(s, outdir, prefix=f"{s.label}-")
    files.append(fig_comparison(series, outdir / "comparison.png"))
    return files


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``fleetd plot`` on an argparse subparsers object; returns the parser."""
    p: argparse.ArgumentParser = sub.add_parser(
        "plot",
        help="draw the figures of a record (PNG)",
        description="Draw trajectories, inter-distance errors, heading error and wheel speeds "
        "of one or more records, JSON lines or MCAP (fleetd run --record / fleetd sim --record).",
    )
    p.add_argument(
        "records", nargs="+", metavar="RECORD", help="record file(s) (.jsonl or .mcap)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder of the PNG files")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args: argparse.Namespace) -> int:
    """Run ``fleetd plot`` from parsed arguments; returns the exit status."""
    try:
        files = plot_records(args.records, args.out)
    except FleetError as exc:
        print(f"fleetd plot: error: {exc}", file=sys.stderr)
        return 1
    for f in files:
        print(f)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fleetd.plot RECORD --out DIR``."""
    parser = argparse.ArgumentParser(prog="fleetd")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["plot", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
