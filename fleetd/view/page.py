"""``fleetd view``: the fleet in any browser, from one self-contained page served over HTTP.

It joins the fleet over Zenoh (the status, the telemetry, every driver's state) and serves, with
the Python standard library's HTTP server:

* ``GET /``: the page (``fleetd/view/static/index.html``: plain HTML, JS and SVG; no CDN, no build
  step), which polls ``/api/state`` five times a second;
* ``GET /api/geometry``: what does not change: fleet name, robot ids, shape, edges, offsets,
  tracks, start poses, obstacles, safety distances (lengths [m]);
* ``GET /api/state``: the latest status (or null), the latest telemetry line's poses, errors and
  goal, each driver's state, the centroid's trail, and ``status_age_s`` (time since the last
  status [s], null before the first one);
* ``POST /api/estop``: a put on the fleet's ``estop`` key (the only command the page has: no
  goals, no resume).

The page's DOM conventions are a contract (``docs/view.md``): each robot is an element with class
``robot`` and ``data-id`` = its id; the stage is in ``#stage``; the E-STOP button is ``#estop``.
The server binds 127.0.0.1 unless ``--listen`` says otherwise: the page can stop the fleet.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from fleetd.config import FleetConfig
from fleetd.errors import ConfigError, MessageError
from fleetd.geometry import Circle
from fleetd.runtime import keys as K
from fleetd.view.mapview import MapRoutes

log = logging.getLogger("fleetd.view")

DEFAULT_LISTEN = "127.0.0.1:8080"
TRAIL_POINTS = 600
"""Centroid samples kept for the trail (one every :data:`TRAIL_EVERY_S`)."""
TRAIL_EVERY_S = 0.2
"""Least time between two trail samples [s]."""
TELEMETRY_FIELDS = (
    "t", "tick", "stage", "reason", "poses", "formation_error", "formation_error_max",
    "centroid", "heading", "goal", "final_goal", "distance_to_goal",
)
"""The telemetry fields the page gets."""


def page_html() -> bytes:
    """The page (packaged with fleetd)."""
    return resources.files("fleetd.view").joinpath("static/index.html").read_bytes()


def geometry(config: FleetConfig) -> dict[str, Any]:
    """What the page draws that does not change (lengths [m], angles [rad])."""
    n = len(config.robots)
    params = [config.robot_params(i) for i in range(n)]
    obstacles: list[dict[str, Any]] = []
    for o in config.obstacle_shapes():
        if isinstance(o, Circle):
            obstacles.append({"circle": {"center": list(o.center), "radius": o.radius}})
        else:
            obstacles.append({"polygon": [list(v) for v in o.vertices]})
    try:
        starts = [list(p) for p in config.start_poses().tolist()]
    except ConfigError:  # start poses are optional in a config
        starts = []
    return {
        "fleet": config.fleet,
        "ids": config.robot_ids(),
        "shape": [list(p) for p in config.formation.shape],
        "edges": config.edges().tolist(),
        "offset": [p.offset for p in params],
        "track": [p.track for p in params],
        "starts": starts,
        "obstacles": obstacles,
        "safety": {"individual": config.safety.individual, "team": config.safety.team},
    }


class FleetState:
    """The latest status, telemetry and driver states, from Zenoh callbacks.

    Args:
        config: the fleet config.
        session: an open Zenoh session (the caller closes it).
        clock: monotonic clock [s].

    """

    def __init__(self, config: FleetConfig, session: Any, clock: Any = time.monotonic) -> None:
        self.config = config
        self.session = session
        self.keys = K.Keys(config.fleet)
        self.clock = clock
        self._lock = threading.Lock()
        self.status: dict[str, Any] | None = None
        self.telemetry: dict[str, Any] = {}
        self.drivers: dict[str, dict[str, Any]] = {}
        self.trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        self._trail_t = -1e9
        self._status_rx: float | None = None
        self.estops = 0
        k = self.keys
        self._subs = [
            session.declare_subscriber(k.status, self._cb(self._on_status)),
            session.declare_subscriber(k.telemetry, self._cb(self._on_telemetry)),
            session.declare_subscriber(k.robot_wildcard("state"), self._cb(self._on_state)),
        ]

    def _cb(self, fn: Any) -> Any:
        def wrapped(sample: Any) -> None:
            try:
                data = K.decode_json(sample.payload.to_bytes())
                if isinstance(data, dict):
                    fn(sample, data)
            except (MessageError, ValueError, TypeError):
                pass  # not ours to judge: the page shows what parses
            except Exception:
                log.exception("error in a zenoh callback")

        return wrapped

    def _on_status(self, _sample: Any, data: dict[str, Any]) -> None:
        with self._lock:
            self.status = data
            self._status_rx = self.clock()

    def _on_telemetry(self, _sample: Any, data: dict[str, Any]) -> None:
        tel = {k: data.get(k) for k in TELEMETRY_FIELDS}
        now = self.clock()
        with self._lock:
            self.telemetry = tel
            c = tel.get("centroid")
            if isinstance(c, list) and len(c) == 2 and None not in c:
                if now - self._trail_t >= TRAIL_EVERY_S:
                    self.trail.append((float(c[0]), float(c[1])))
                    self._trail_t = now

    def _on_state(self, sample: Any, data: dict[str, Any]) -> None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        if rid is not None:
            with self._lock:
                self.drivers[rid] = data

    def state(self) -> dict[str, Any]:
        """The page's ``/api/state``."""
        with self._lock:
            age = None if self._status_rx is None else self.clock() - self._status_rx
            return {
                "status": self.status,
                "telemetry": dict(self.telemetry),
                "drivers": dict(self.drivers),
                "trail": list(self.trail),
                "status_age_s": age,
            }

    def estop(self) -> str:
        """Put on the fleet's estop key (stops every robot, latched); returns the key."""
        self.session.put(self.keys.estop, K.encode({"t": time.time(), "source": "fleetd view"}))
        self.estops += 1
        log.warning("E-STOP sent from the page on %s", self.keys.estop)
        return self.keys.estop

    def close(self) -> None:
        """Undeclare the subscribers."""
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


def make_server(fleet: FleetState, host: str, port: int) -> ThreadingHTTPServer:
    """The page's HTTP server on ``host:port`` (port 0: a free one); serve it with serve_forever."""
    html = page_html()
    geo = json.dumps(geometry(fleet.config)).encode()
    site_map = MapRoutes(fleet.config)  # issue 21: the map's routes (fleetd/view/mapview.py)

    class Handler(BaseHTTPRequestHandler):
        server_version = "fleetd-view"

        def _send(self, code: int, body: bytes, ctype: str = "application/json") -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(200, html, "text/html; charset=utf-8")
            elif path == "/api/geometry":
                self._send(200, geo)
            elif path == "/api/state":
                self._send(200, json.dumps(fleet.state(), allow_nan=False).encode())
            elif (hit := site_map.get(path)) is not None:  # issue 21: /map.js, /api/map(.png)
                self._send(hit[0], hit[2], hit[1])
            else:
                self._send(404, b'{"error": "not found"}')

        def do_POST(self) -> None:
            if self.path.split("?", 1)[0] != "/api/estop":
                self._send(404, b'{"error": "not found"}')
                return
            try:
                key = fleet.estop()
            except Exception as exc:
                self._send(500, json.dumps({"ok": False, "error": str(exc)}).encode())
                return
            self._send(200, json.dumps({"ok": True, "key": key}).encode())

        def log_message(self, format: str, *args: Any) -> None:
            log.debug("%s - %s", self.address_string(), format % args)

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    return server


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fleetd view [--listen 127.0.0.1:8080] [--config C] [--zenoh-config F]``."""
    from fleetd.cli import add_connect, add_zenoh_config

    p = sub.add_parser(
        "view",
        help="serve the live view of the fleet as one web page (any browser, nothing installed)",
        description="Join the fleet over Zenoh and serve a self-contained page: the map, the "
        "stage, per-robot health, alerts and an E-STOP button.",
    )
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="[HOST:]PORT",
        help=f"where the page is served (default {DEFAULT_LISTEN}; port 0: a free one)",
    )
    p.add_argument("--config", "-c", default="config/square4.yaml", help="fleet config (YAML)")
    add_connect(p)
    add_zenoh_config(p)
    p.set_defaults(func=cmd_view)
    return p


def cmd_view(args: argparse.Namespace) -> int:
    """Serve the page until SIGINT/SIGTERM."""
    from fleetd.config import load_config
    from fleetd.runtime.session import open_session_retry, with_zenoh_file, zenoh_config
    from fleetd.runtime.signals import ignore_signals, stop_on_signals
    from fleetd.view.foxglove import parse_hostport

    stop = stop_on_signals()
    config = load_config(args.config)
    host, port = parse_hostport(args.listen)
    zc = with_zenoh_file(config.zenoh, args.zenoh_config)
    session = open_session_retry(
        lambda: zenoh_config(zc, connect=args.connect), give_up=stop.is_set
    )
    if session is None:
        return 0
    fleet = FleetState(config, session)
    try:
        try:
            server = make_server(fleet, host, port)
        except OSError as exc:
            print(f"fleetd view: cannot listen on {host}:{port}: {exc.strerror}", file=sys.stderr)
            return 1
        thread = threading.Thread(target=server.serve_forever, name="fleetd-view", daemon=True)
        thread.start()
        url = f"http://{host}:{server.server_address[1]}/"
        print(f"fleetd view: serving {url} (fleet {config.fleet!r})", file=sys.stderr, flush=True)
        while not stop.is_set():
            stop.wait(0.5)
        server.shutdown()
        server.server_close()
    finally:
        if stop.is_set():
            ignore_signals()
        fleet.close()
        session.close()
    return 0
