"""``fleetd view``: the fleet in any browser, and the operator's console, from one page.

It joins the fleet over Zenoh (the status, the telemetry, every driver's state) and serves, with
the Python standard library's HTTP server hardened in :mod:`fleetd.view.webserver`:

* ``GET /``: the page (``fleetd/view/static/index.html``: plain HTML, JS and SVG; no CDN, no build
  step), which polls ``/api/state`` five times a second;
* ``GET /api/geometry``: what does not change: fleet name, robot ids, shape, edges, offsets,
  tracks, start poses, obstacles, safety distances (lengths [m]);
* ``GET /api/state``: the latest status (or null), the latest telemetry line's poses, errors and
  goal, each driver's state, the centroid's trail, ``status_age_s`` (time since the last status
  [s], null before the first one) and ``action`` (the last console action and what became of it);
* ``GET /api/session``: whether there are operators, and who is logged in on this browser;
* ``POST /api/estop`` (anyone who has the page), and with ``--operator-token-file`` ``POST
  /api/login``, ``/api/logout``, ``/api/goal``, ``/api/cancel``, ``/api/resume``,
  ``/api/confirm`` (an operator's session): each a put on the fleet's key through the view's own
  Zenoh session, so the site's access rules apply to it.

The page's DOM conventions are a contract (``docs/view.md``): each robot is an element with class
``robot`` and ``data-id`` = its id; the stage is in ``#stage``; the E-STOP button is ``#estop``;
the console's controls are ``#token``, ``#login``, ``#logout``, ``#map`` (click: the goal;
shift-click: a waypoint), ``#goal-heading``, ``#send-goal``, ``#cancel-goal``, ``#resume``,
``#confirm``, ``#plan`` and ``#goal-result``. The server binds 127.0.0.1 unless ``--listen``
says otherwise: the page can stop the fleet.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from collections import deque
from importlib import resources
from typing import Any

from fleetd.config import FleetConfig
from fleetd.errors import AccessError, ConfigError, MessageError
from fleetd.geometry import Circle
from fleetd.runtime import keys as K
from fleetd.view.actions import ActionWatch, attachment
from fleetd.view.mapview import MapRoutes
from fleetd.view.operators import Session, Sessions
from fleetd.view.webserver import PAGE_CSP, BoundedServer, GuardedHandler, exposure_warnings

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
VIA = "fleetd view"
"""The ``via`` of the page's puts (their attachment, :mod:`fleetd.view.actions`)."""
COOKIE = "fleetd_session"
"""Session cookie name; the port is appended (``fleetd_session_8080``): cookies are per host,
not per port, so two views on one machine must not share one."""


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
    ws = config.workspace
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
        "workspace": None if ws is None else {"x": list(ws.x), "y": list(ws.y)},
    }


class FleetState:
    """The latest status, telemetry and driver states, from Zenoh callbacks; the console's puts.

    Only the configured robots' driver states are kept (a put on any other robot id is
    ignored), so what the network sends cannot grow the tables.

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
        self._ids = frozenset(config.robot_ids())
        self._lock = threading.Lock()
        self.status: dict[str, Any] | None = None
        self.telemetry: dict[str, Any] = {}
        self.drivers: dict[str, dict[str, Any]] = {}
        self.trail: deque[tuple[float, float]] = deque(maxlen=TRAIL_POINTS)
        self._trail_t = -1e9
        self._status_rx: float | None = None
        self.watch = ActionWatch(clock)
        self.estops = 0
        self.actions = 0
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
            self.watch.on_status(data)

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
        if rid in self._ids:  # never a row for an id the fleet does not have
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
                "action": self.watch.view(),
            }

    # ------------------------------------------------------------------ the console's puts
    def act(
        self, kind: str, operator: str | None, goal: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Put one console action on the fleet's key; returns ``{"ok", "key", "action"}``.

        ``kind``: ``goal`` (``goal`` is the checked payload), ``cancel``, ``resume``,
        ``confirm`` or ``estop``. The put carries the attachment naming ``operator``.
        """
        k = self.keys
        wall = time.time()
        key, payload = {
            "goal": (k.goal, goal),
            "cancel": (k.goal, {"cancel": True}),
            "resume": (k.resume, {"t": wall, "source": VIA}),
            "confirm": (k.confirm, {"t": wall, "source": VIA}),
            "estop": (k.estop, {"t": wall, "source": VIA}),
        }[kind]
        assert payload is not None
        with self._lock:
            action = self.watch.sent(kind, operator, goal, self.status)
        self.session.put(key, K.encode(payload), attachment=attachment(VIA, operator))
        self.actions += 1
        if kind == "estop":
            self.estops += 1
        return {"ok": True, "key": key, "action": action}

    def estop(self) -> str:
        """Put on the fleet's estop key (stops every robot, latched); returns the key."""
        return str(self.act("estop", None)["key"])

    def close(self) -> None:
        """Undeclare the subscribers."""
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass


def _goal_payload(body: dict[str, Any]) -> dict[str, Any]:
    """The goal of a ``POST /api/goal`` body, checked as the daemon will parse it.

    Raises:
        AccessError: 400 with the reason (a cancel goes to ``/api/cancel``).
    """
    try:
        msg = K.parse(K.GoalMsg, K.encode(body))
    except MessageError as exc:
        raise AccessError(400, f"not a goal: {exc}") from None
    if msg.cancel:
        raise AccessError(400, "a cancel goes to /api/cancel")
    return msg.model_dump(exclude_none=True, exclude={"t", "seq"})


class Console:
    """The routes of the page's server: who may do what, and what each request does.

    Args:
        fleet: the Zenoh side (:class:`FleetState`).
        sessions: the operators and their sessions, or None (no login, no goal control).
        cookie: the session cookie's name.
        secure_cookie: mark the cookie ``Secure`` (the server speaks HTTPS).
    """

    OPERATOR_ROUTES = ("/api/goal", "/api/cancel", "/api/resume", "/api/confirm")
    POST_ROUTES = ("/api/estop", "/api/login", "/api/logout", *OPERATOR_ROUTES)

    def __init__(
        self,
        fleet: FleetState,
        sessions: Sessions | None,
        cookie: str = COOKIE,
        secure_cookie: bool = False,
    ) -> None:
        self.fleet = fleet
        self.sessions = sessions
        self.cookie = cookie
        self.secure_cookie = secure_cookie
        self.html = page_html()
        self.geo = json.dumps(geometry(fleet.config)).encode()
        self.site_map = MapRoutes(fleet.config)  # issue 21: /map.js, /api/map(.png)

    # ---------------------------------------------------------------- sessions
    def session_of(self, cookie_header: str | None) -> Session | None:
        """The live session whose id the request's cookie holds, or None."""
        if self.sessions is None or not cookie_header:
            return None
        from http.cookies import CookieError, SimpleCookie

        jar: SimpleCookie = SimpleCookie()
        try:
            jar.load(cookie_header[:4096])
        except CookieError:
            return None
        m = jar.get(self.cookie)
        return self.sessions.get(m.value) if m is not None else None

    def set_cookie(self, value: str, max_age: int) -> tuple[str, str]:
        """The ``Set-Cookie`` header of a session (``max_age`` 0 ends it)."""
        parts = [f"{self.cookie}={value}", "Path=/", f"Max-Age={max_age}", "HttpOnly",
                 "SameSite=Strict"]
        if self.secure_cookie:
            parts.append("Secure")
        return ("Set-Cookie", "; ".join(parts))

    def session_view(self, s: Session | None) -> dict[str, Any]:
        """``GET /api/session``."""
        if self.sessions is None:
            return {"operators": False, "operator": None, "expires_in_s": None}
        left = None if s is None else max(0.0, s.expires - self.sessions.clock())
        return {"operators": True, "operator": None if s is None else s.operator,
                "expires_in_s": left}

    # ---------------------------------------------------------------- requests
    def get(self, path: str, s: Session | None) -> tuple[int, bytes, str]:
        """Answer a ``GET``: ``(status, body, content type)``."""
        if path in ("/", "/index.html"):
            return 200, self.html, "text/html; charset=utf-8"
        if path == "/api/geometry":
            return 200, self.geo, "application/json"
        if path == "/api/state":
            return 200, json.dumps(self.fleet.state(), allow_nan=False).encode(), "application/json"
        if path == "/api/session":
            return 200, json.dumps(self.session_view(s)).encode(), "application/json"
        if (hit := self.site_map.get(path)) is not None:
            return hit[0], hit[2], hit[1]
        return 404, b'{"ok": false, "error": "not found"}', "application/json"

    def post(
        self, path: str, body: dict[str, Any], s: Session | None
    ) -> tuple[int, dict[str, Any], list[tuple[str, str]]]:
        """Answer a checked ``POST`` (origin and JSON body already checked).

        Returns:
            ``(status, JSON body, extra headers)``.

        Raises:
            AccessError: 401 without an operator's session or with a wrong token, 404 for
                goal control without operators, 429 after too many failed logins, 400 for a
                bad body.
        """
        if path == "/api/estop":
            who = s.operator if s else None
            out = self.fleet.act("estop", who)
            log.warning("E-STOP from the page (%s) on %s", _by(who), out["key"])
            return 200, out, []
        if self.sessions is None:
            raise AccessError(
                404, "no login and no goal control: fleetd view runs without "
                "--operator-token-file (the page offers E-STOP only)"
            )
        if path == "/api/login":
            return self._login(body)
        if path == "/api/logout":
            ended = self.sessions.logout(s.sid) if s else None
            if ended is not None:
                log.warning("operator %s logged out", ended.operator)
            return 200, {"ok": True}, [self.set_cookie("", 0)]
        if s is None:
            raise AccessError(401, "log in first: this needs an operator's session")
        kind = path.rsplit("/", 1)[1]
        goal = _goal_payload(body) if kind == "goal" else None
        out = self.fleet.act(kind, s.operator, goal)
        what = f"goal {json.dumps(goal, separators=(',', ':'))}" if goal else kind
        log.warning("operator %s: %s (put on %s)", s.operator, what, out["key"])
        return 200, out, []

    def _login(self, body: dict[str, Any]) -> tuple[int, dict[str, Any], list[tuple[str, str]]]:
        assert self.sessions is not None
        wait = self.sessions.throttled()
        if wait > 0:
            raise AccessError(429, f"too many failed logins: try again in {wait:.0f} s",
                              [("Retry-After", str(int(wait) + 1))])
        token = body.get("token")
        if not isinstance(token, str) or not token:
            raise AccessError(400, 'the body must be {"token": "..."}')
        s = self.sessions.login(token)
        if s is None:
            log.warning("failed login on the page (a wrong token)")
            raise AccessError(401, "wrong token")
        log.warning("operator %s logged in", s.operator)
        ttl = int(self.sessions.ttl_s)
        return (200, {"ok": True, "operator": s.operator, "expires_in_s": ttl},
                [self.set_cookie(s.sid, ttl)])


def _by(operator: str | None) -> str:
    return f"operator {operator}" if operator else "anonymous"


def make_server(
    fleet: FleetState,
    host: str,
    port: int,
    *,
    sessions: Sessions | None = None,
    tls: Any = None,
    origins: frozenset[str] = frozenset(),
    origin_hosts: frozenset[str] = frozenset(),
) -> BoundedServer:
    """The page's HTTP(S) server on ``host:port`` (port 0: a free one); serve it with serve_forever.

    Beyond loopback it logs that anyone there can e-stop and read the fleet, and, with operators
    but without TLS, that their tokens cross the network in clear.

    Args:
        fleet: the Zenoh side.
        host: the address to bind.
        port: the port (0: a free one).
        sessions: the operators (``--operator-token-file``), or None: E-STOP only.
        tls: an :class:`ssl.SSLContext` (HTTPS), or None.
        origins: more origins a ``POST`` may come from (``--origin``).
        origin_hosts: their host names (accepted in ``Host`` headers).
    """

    class Handler(GuardedHandler):
        def do_GET(self) -> None:
            try:
                self.check_host()
            except AccessError as exc:
                self.refuse(exc)
                return
            path = self.path.split("?", 1)[0]
            code, body, ctype = console.get(path, console.session_of(self.headers.get("Cookie")))
            extra = [("Content-Security-Policy", PAGE_CSP)] if ctype.startswith("text/html") else []
            self.send(code, body, ctype, extra)

        def do_POST(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path not in Console.POST_ROUTES:
                    raise AccessError(404, "not found")
                self.check_host()
                self.check_post()
                body = self.read_json()
                s = console.session_of(self.headers.get("Cookie"))
                code, out, headers = console.post(path, body, s)
            except AccessError as exc:
                self.refuse(exc)
                return
            except Exception as exc:  # a put that failed: say so, do not hide it
                log.exception("the page's %s failed", path)
                self.send_json(500, {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300]})
                return
            self.send_json(code, out, headers)

    server = BoundedServer((host, port), Handler, tls=tls, origins=origins,
                           origin_hosts=origin_hosts)
    cookie = f"{COOKIE}_{server.server_address[1]}"
    console = Console(fleet, sessions, cookie=cookie, secure_cookie=tls is not None)
    tokens = None if sessions is None else tls is not None
    for w in exposure_warnings("fleetd view", host, server.server_address[1], tokens):
        log.warning("%s", w)
    return server


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fleetd view [--listen 127.0.0.1:8080] [--config C] [--operator-token-file F] [...]``."""
    from fleetd.args import add_connect, add_zenoh_config

    p = sub.add_parser(
        "view",
        help="serve the live view of the fleet as one web page (any browser, nothing installed)",
        description="Join the fleet over Zenoh and serve a self-contained page: the map, the "
        "stage, per-robot health, alerts and an E-STOP button; with --operator-token-file, an "
        "operator's console too (log in, goals by click, cancel, resume, confirm).",
    )
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="[HOST:]PORT",
        help=f"where the page is served (default {DEFAULT_LISTEN}; port 0: a free one)",
    )
    p.add_argument("--config", "-c", default="config/square4.yaml", help="fleet config (YAML)")
    p.add_argument(
        "--operator-token-file",
        metavar="FILE",
        help="operators, one name:token a line (mode 600): enables login and goal control; "
        "without it the page offers E-STOP only",
    )
    p.add_argument("--tls-cert", metavar="FILE", help="serve HTTPS: the PEM certificate (chain)")
    p.add_argument("--tls-key", metavar="FILE", help="serve HTTPS: the certificate's PEM key")
    p.add_argument(
        "--origin",
        metavar="URL",
        action="append",
        help="another origin the page is reached at, e.g. a TLS proxy's https://fleet.example "
        "(repeatable; its host is accepted too)",
    )
    add_connect(p)
    add_zenoh_config(p)
    p.set_defaults(func=cmd_view)
    return p


def cmd_view(args: argparse.Namespace) -> int:
    """Serve the page until SIGINT/SIGTERM."""
    from fleetd.args import parse_hostport
    from fleetd.config import load_config
    from fleetd.runtime.session import open_session_retry, with_zenoh_file, zenoh_config
    from fleetd.runtime.signals import ignore_signals, stop_on_signals
    from fleetd.view.operators import load_operators
    from fleetd.view.webserver import parse_origins, tls_context

    stop = stop_on_signals()
    config = load_config(args.config)
    host, port = parse_hostport(args.listen)
    # bad input: exit 2 before anything starts
    sessions = None
    if args.operator_token_file:
        sessions = Sessions(load_operators(args.operator_token_file))
    tls = tls_context(args.tls_cert, args.tls_key)
    origins, origin_hosts = parse_origins(args.origin)
    zc = with_zenoh_file(config.zenoh, args.zenoh_config)
    session = open_session_retry(
        lambda: zenoh_config(zc, connect=args.connect), give_up=stop.is_set
    )
    if session is None:
        return 0
    fleet = FleetState(config, session)
    try:
        try:
            server = make_server(fleet, host, port, sessions=sessions, tls=tls, origins=origins,
                                 origin_hosts=origin_hosts)
        except OSError as exc:
            print(f"fleetd view: cannot listen on {host}:{port}: {exc.strerror}", file=sys.stderr)
            return 1
        bound = server.server_address[1]
        thread = threading.Thread(target=server.serve_forever, name="fleetd-view", daemon=True)
        thread.start()
        shown = f"[{host}]" if ":" in host else host
        url = f"{server.scheme}://{shown}:{bound}/"
        who = (f"{len(sessions.names)} operators ({', '.join(sessions.names)})" if sessions
               else "no operators: E-STOP only")
        print(f"fleetd view: serving {url} (fleet {config.fleet!r}; {who})", file=sys.stderr,
              flush=True)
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
