"""The site's map on the ``fleetd view`` page (issue 21): its own routes and script.

Kept apart from :mod:`fleetd.view.page` (the page itself): the page's server asks
:meth:`MapRoutes.get` first for every GET, and the page loads ``map.js`` after its own script.

* ``GET /map.js``: the script (``fleetd/view/static/map.js``): it asks ``api/map`` and, with a
  map, puts an SVG ``<image id="site-map">`` of it as the first child of ``<svg id="map">``
  (under everything the page draws), at the map's bounds, and grows the page's view to them
  (the page's ``grow`` and ``applyBounds``, when it has them);
* ``GET /api/map``: ``{"map": null}`` without a map, else ``{"map": {"file", "bounds": [x_min,
  x_max, y_min, y_max] [m], "resolution" [m/cell], "cols", "rows", "image": "api/map.png",
  "unknown"}}``;
* ``GET /api/map.png``: the map as an RGBA PNG, one pixel per cell, the image's first row the
  map's top: blocked cells dark, unknown gray, free transparent (the page's background and grid
  show through), built once.
"""

from __future__ import annotations

import io
import json
from importlib import resources
from typing import Any

import numpy as np

from fleetd.config import FleetConfig

PNG_RGBA = {"free": (0, 0, 0, 0), "blocked": (40, 40, 40, 235), "unknown": (150, 150, 150, 150)}
"""Colours of the map's cells on the page (free: transparent)."""


def script() -> bytes:
    """``map.js`` (packaged with fleetd)."""
    return resources.files("fleetd.view").joinpath("static/map.js").read_bytes()


def map_png(grid: Any) -> bytes:
    """The map as an RGBA PNG (first row = the map's top)."""
    from PIL import Image

    rgba = np.empty((grid.rows, grid.cols, 4), dtype=np.uint8)
    rgba[:] = PNG_RGBA["free"]
    rgba[grid.occupancy < 0] = PNG_RGBA["unknown"]
    rgba[grid.blocked & (grid.occupancy >= 0)] = PNG_RGBA["blocked"]
    if grid.unknown == "obstacle":
        rgba[grid.occupancy < 0] = (*PNG_RGBA["unknown"][:3], PNG_RGBA["blocked"][3])
    buf = io.BytesIO()
    Image.fromarray(rgba[::-1]).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


class MapRoutes:
    """The map's routes of the page's HTTP server.

    Args:
        config: the fleet config (its ``map``; none: ``api/map`` says so).

    Raises:
        ConfigError: the map cannot be read.
    """

    def __init__(self, config: FleetConfig) -> None:
        self.grid = config.grid_map()
        self._png: bytes | None = None
        info: dict[str, Any] | None = None
        if self.grid is not None:
            g = self.grid
            info = {"file": str(g.path), "bounds": list(g.bounds), "resolution": g.resolution,
                    "cols": g.cols, "rows": g.rows, "image": "api/map.png",
                    "unknown": g.unknown}
        self._meta = json.dumps({"map": info}).encode()

    def get(self, path: str) -> tuple[int, str, bytes] | None:
        """``(status, content type, body)`` for the map's paths, None for any other path."""
        if path == "/map.js":
            return 200, "text/javascript; charset=utf-8", script()
        if path == "/api/map":
            return 200, "application/json", self._meta
        if path == "/api/map.png":
            if self.grid is None:
                return 404, "application/json", b'{"error": "no map in this config"}'
            if self._png is None:
                self._png = map_png(self.grid)
            return 200, "image/png", self._png
        return None


__all__ = ["MapRoutes", "map_png", "script"]
