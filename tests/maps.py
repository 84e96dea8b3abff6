"""Generated nav2 maps for the tests (rooms, doors, mazes), and an independent judge of clearance.

Every map is written as nav2's map_saver writes one: a trinary PNG (0 occupied, 254 free, 205
unknown) and its YAML. :func:`exact_distance` reads the grid back from the image with Pillow
alone (not through :mod:`fleetd.gridmap`) and measures the exact Euclidean distance from points
to the union of the blocked squares (occupied and unknown pixels, and everything outside the
image), so that the tests judge fleetd's clearances independently.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from numpy.typing import NDArray
from PIL import Image
from scipy.spatial import cKDTree

Blocked = NDArray[np.bool_]

OCCUPIED_GRAY, FREE_GRAY, UNKNOWN_GRAY = 0, 254, 205


def write(tmp: Path, blocked: Blocked, res: float, origin: tuple[float, float],
          name: str = "site", unknown: Blocked | None = None) -> Path:
    """Write ``blocked`` ``(rows, cols)`` (row 0 = the map's bottom) as a nav2 map; its YAML."""
    gray = np.where(blocked, OCCUPIED_GRAY, FREE_GRAY).astype(np.uint8)
    if unknown is not None:
        gray[unknown & ~blocked] = UNKNOWN_GRAY
    Image.fromarray(gray[::-1]).save(tmp / f"{name}.png")
    doc = {"image": f"{name}.png", "mode": "trinary", "resolution": res,
           "origin": [origin[0], origin[1], 0.0], "negate": 0, "occupied_thresh": 0.65,
           "free_thresh": 0.196}
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


class Canvas:
    """A blank map to draw walls on, in world coordinates [m]."""

    def __init__(self, width: float, height: float, res: float = 0.05,
                 origin: tuple[float, float] = (0.0, 0.0)) -> None:
        self.res, self.origin = res, origin
        self.blocked = np.zeros((round(height / res), round(width / res)), dtype=bool)

    def box(self, x0: float, y0: float, x1: float, y1: float) -> Canvas:
        """Block the rectangle ``[x0, x1] x [y0, y1]`` [m]."""
        c0, c1 = (round((v - self.origin[0]) / self.res) for v in (x0, x1))
        r0, r1 = (round((v - self.origin[1]) / self.res) for v in (y0, y1))
        self.blocked[max(r0, 0): max(r1, 0), max(c0, 0): max(c1, 0)] = True
        return self

    def border(self, t: float = 0.2) -> Canvas:
        """Walls of thickness ``t`` [m] around the map."""
        h, w = self.blocked.shape[0] * self.res, self.blocked.shape[1] * self.res
        ox, oy = self.origin
        return (self.box(ox, oy, ox + w, oy + t).box(ox, oy + h - t, ox + w, oy + h)
                .box(ox, oy, ox + t, oy + h).box(ox + w - t, oy, ox + w, oy + h))

    def save(self, tmp: Path, name: str = "site") -> Path:
        """Write the map; returns its YAML."""
        return write(tmp, self.blocked, self.res, self.origin, name)


def rooms(door: float, second_door: float | None = None) -> Canvas:
    """Two 12 x 13 m rooms side by side, walled, the wall between them at x = 12 m.

    That wall has a door of ``door`` [m] centred at y = 4 m and, optionally, a second door of
    ``second_door`` [m] centred at y = 9.5 m.
    """
    c = Canvas(24.0, 13.0).border()
    c.box(11.9, 0.0, 12.1, 13.0)
    col0, col1 = round(11.9 / c.res), round(12.1 / c.res)
    for centre, width in ((4.0, door), (9.5, second_door)):
        if width is not None:
            r0, r1 = round((centre - width / 2) / c.res), round((centre + width / 2) / c.res)
            c.blocked[r0:r1, col0:col1] = False
    return c


def maze(seed: int, cells: tuple[int, int] = (5, 4), cell_m: float = 4.0,
         wall: float = 0.2) -> Canvas:
    """A perfect maze (depth-first) of ``cells`` (columns, rows) corridors ``cell_m`` [m] wide."""
    cols, rows = cells
    c = Canvas(cols * cell_m, rows * cell_m).border(wall)
    rng = np.random.default_rng(seed)
    seen = np.zeros((rows, cols), dtype=bool)
    east = np.ones((rows, cols), dtype=bool)  # a wall east of each cell
    north = np.ones((rows, cols), dtype=bool)  # a wall north of each cell
    stack = [(0, 0)]
    seen[0, 0] = True
    while stack:
        r, q = stack[-1]
        nxt = [(r + dr, q + dq) for dr, dq in ((1, 0), (-1, 0), (0, 1), (0, -1))
               if 0 <= r + dr < rows and 0 <= q + dq < cols and not seen[r + dr, q + dq]]
        if not nxt:
            stack.pop()
            continue
        r2, q2 = nxt[rng.integers(len(nxt))]
        if r2 == r + 1:
            north[r, q] = False
        elif r2 == r - 1:
            north[r2, q2] = False
        elif q2 == q + 1:
            east[r, q] = False
        else:
            east[r2, q2] = False
        seen[r2, q2] = True
        stack.append((r2, q2))
    h = wall / 2
    for r in range(rows):
        for q in range(cols):
            x, y = q * cell_m, r * cell_m
            if east[r, q] and q < cols - 1:
                c.box(x + cell_m - h, y - h, x + cell_m + h, y + cell_m + h)
            if north[r, q] and r < rows - 1:
                c.box(x - h, y + cell_m - h, x + cell_m + h, y + cell_m + h)
    return c


class Judge:
    """Exact distances to a map's blocked squares, read from its image with Pillow alone.

    Blocked: pixels at 0 (occupied) or 205 (unknown) in a trinary map written by
    :func:`write`, and everything outside the image.
    """

    def __init__(self, yaml_path: Path) -> None:
        doc = yaml.safe_load(yaml_path.read_text())
        with Image.open(yaml_path.parent / doc["image"]) as im:
            gray = np.asarray(im.convert("L"))[::-1]
        self.res = float(doc["resolution"])
        self.origin = (float(doc["origin"][0]), float(doc["origin"][1]))
        self.blocked = (gray == OCCUPIED_GRAY) | (gray == UNKNOWN_GRAY)
        r, c = np.nonzero(self.blocked)
        self.centres = np.column_stack([self.origin[0] + (c + 0.5) * self.res,
                                        self.origin[1] + (r + 0.5) * self.res])
        self.tree = cKDTree(self.centres)
        rows, cols = self.blocked.shape
        self.bounds = (self.origin[0], self.origin[0] + cols * self.res,
                       self.origin[1], self.origin[1] + rows * self.res)

    def distance(self, pts: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance of each point ``(k, 2)`` [m] to the nearest blocked square (0 inside one)."""
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        k = min(12, len(self.centres))
        _, idx = self.tree.query(p, k=k)
        idx = np.asarray(idx).reshape(len(p), k)
        d = np.abs(p[:, None, :] - self.centres[idx]) - self.res / 2.0
        sq = np.hypot(np.maximum(d[..., 0], 0.0), np.maximum(d[..., 1], 0.0)).min(axis=1)
        x0, x1, y0, y1 = self.bounds
        edge = np.minimum.reduce([p[:, 0] - x0, x1 - p[:, 0], p[:, 1] - y0, y1 - p[:, 1]])
        return np.asarray(np.minimum(sq, np.maximum(edge, 0.0)))


def fleet(map_file: Path, start: tuple[float, float, float], **over: object) -> dict[str, object]:
    """A small square fleet (1 m, four robots) on ``map_file``, its centroid at ``start``.

    ``start``: centroid ``x, y`` [m] and team heading [rad]; the robots' start poses put the
    offset points exactly on the shape. ``over``: top-level fields to replace.
    """
    x, y, th = start
    shape = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])
    cs, sn = np.cos(th), np.sin(th)
    pts = shape @ np.array([[cs, sn], [-sn, cs]]) + np.array([x, y])
    offset = 0.2
    robots = [{"id": f"r{i + 1}", "start": {"x": float(p[0] - offset * cs),
                                            "y": float(p[1] - offset * sn),
                                            "theta_deg": float(np.degrees(th))}}
              for i, p in enumerate(pts)]
    data: dict[str, object] = {
        "fleet": "maptest",
        "robot": {"offset": offset, "wheel_radius": 0.1, "track": 0.4, "wheel_speed_max": 10.0,
                  "wheel_speed_min": -10.0},
        "robots": robots,
        "formation": {"shape": shape.tolist(), "heading_weights": [0.5, 0.5, 0, 0]},
        "safety": {"individual": 0.3, "team": 1.1, "sensing_range": 2.5},
        "planning": {"margin": 0.3},
        "map": str(map_file),
    }
    data.update(over)
    return data
