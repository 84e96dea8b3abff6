"""The page's HTTP server, hardened: bounded connections, deadlines, origin and body checks, TLS.

What a network client can make the server hold is bounded (issue 20 item 8):

* at most :data:`MAX_CONNECTIONS` connections at once (more get ``503`` and are closed);
* every socket read and write times out after :data:`IO_TIMEOUT_S`, and a connection is closed
  :data:`CONNECTION_DEADLINE_S` after it was accepted whatever it does (a client that trickles a
  byte at a time cannot keep a thread);
* one request per connection (HTTP/1.0), a request line and headers as the standard library
  bounds them (64 kB a line, 100 headers), a body of at most :data:`MAX_BODY` bytes, announced
  by ``Content-Length`` (no chunked bodies).

Every request must name an allowed host (``Host``: an IP address, ``localhost``, or the host of
an ``--origin``), which stops DNS rebinding: a hostile site's name resolving to this machine
reaches nothing. A ``POST`` must come from the page's own origin (``Origin`` equal to
``<scheme>://<Host>``, or one of the ``--origin`` URLs: a TLS proxy's) with a body of type
``application/json``: a form or a ``fetch`` from another site gets ``403`` before anything is
done. With ``--tls-cert``/``--tls-key`` the server speaks HTTPS only (the standard library's
:mod:`ssl`, TLS 1.2 or newer; the handshake runs in the connection's thread, under the same
deadline).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import socket
import ssl
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from fleetd.errors import AccessError, ConfigError, MessageError
from fleetd.runtime import keys as K

log = logging.getLogger("fleetd.view")

MAX_CONNECTIONS = 32
"""Most connections served at once; one more is answered ``503`` and closed."""
IO_TIMEOUT_S = 10.0
"""A socket read or write that waits longer fails and closes the connection [s]."""
CONNECTION_DEADLINE_S = 30.0
"""A connection is closed this long after it was accepted, whatever it is doing [s]."""
MAX_BODY = 16 * 1024
"""Largest request body accepted [bytes] (16 KiB)."""
JSON_TYPE = "application/json"

SECURITY_HEADERS = (
    ("Cache-Control", "no-store"),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    ("Referrer-Policy", "no-referrer"),
)
"""Sent with every response: nothing cached, no sniffing, never inside another site's frame
(a framed E-STOP or goal button could be clicked by a user who does not see it)."""
PAGE_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval'; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data:; connect-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)
"""Content-Security-Policy of the page: nothing from elsewhere, never inside another site's frame.
Its script and style are inline; ``'unsafe-eval'`` lets tools that read the page through the DOM
contract evaluate expressions in it (Playwright's string predicates: the page's own script
evaluates no strings, and writes fleet data as text, never as HTML)."""


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback address (127.0.0.0/8, ::1).

    ``0.0.0.0``, ``::`` and ``""`` (every interface) are not; a name is resolved (one that does
    not resolve counts as not loopback).
    """
    h = host.strip("[]")
    if h.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(h, None)
    except OSError:
        return False
    addrs = {i[4][0] for i in infos}
    return bool(addrs) and all(
        ipaddress.ip_address(str(a).split("%")[0]).is_loopback for a in addrs
    )


def exposure_warnings(what: str, host: str, port: int, tls: bool | None) -> list[str]:
    """The warnings to log when ``what`` listens on ``host:port`` beyond loopback (else none).

    ``tls``: None when the server has no tokens to protect (the Foxglove server), else whether
    it speaks TLS (without it, tokens and session cookies cross the network in clear).
    """
    if is_loopback(host):
        return []
    out = [
        f"{what} listens on {host}:{port}, beyond loopback: anyone who reaches that address can "
        "e-stop the fleet and read its state (keep it on 127.0.0.1 and reach it through SSH "
        "or a TLS proxy, or bind it to a trusted network only)"
    ]
    if tls is False:
        out.append(
            f"{what} on {host}:{port} has no TLS: operator tokens and session cookies cross "
            "the network in clear (give --tls-cert and --tls-key)"
        )
    return out


def tls_context(cert: str | Path | None, key: str | Path | None) -> ssl.SSLContext | None:
    """The server's TLS context from a PEM certificate (chain) and its key, or None for neither.

    Raises:
        ConfigError: one of the two without the other, or the files cannot be loaded.
    """
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise ConfigError("--tls-cert and --tls-key go together (a PEM certificate and its key)")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(cert), str(key))
    except (OSError, ssl.SSLError) as exc:
        raise ConfigError(f"cannot load the TLS certificate {cert} and key {key}: {exc}") from None
    return ctx


def parse_origins(urls: list[str] | None) -> tuple[frozenset[str], frozenset[str]]:
    """``--origin`` URLs -> (the origins, their host names), lowercased.

    Raises:
        ConfigError: a URL that is not ``http(s)://HOST[:PORT]`` (no path, user or query).
    """
    origins: set[str] = set()
    hosts: set[str] = set()
    for url in urls or []:
        u = urlsplit(url.strip())
        if u.scheme not in ("http", "https") or not u.hostname or u.path not in ("", "/") or (
            u.query or u.fragment or u.username
        ):
            raise ConfigError(f"--origin must be http(s)://HOST[:PORT], got {url!r}")
        origins.add(f"{u.scheme}://{u.netloc.lower()}")
        hosts.add(u.hostname.lower())
    return frozenset(origins), frozenset(hosts)


def host_allowed(host_header: str | None, names: frozenset[str]) -> bool:
    """Whether a ``Host`` header names this server: an IP literal, ``localhost`` or ``names``.

    A name a hostile site controls (DNS rebinding) is none of them.
    """
    if not host_header:
        return False
    h = host_header.strip().lower()
    if h.startswith("["):
        end = h.find("]")
        if end < 0:
            return False
        addr = h[1:end]
    else:
        addr = h.rsplit(":", 1)[0] if h.count(":") == 1 else h
    if addr in ("localhost", *names):
        return True
    try:
        ipaddress.ip_address(addr)
    except ValueError:
        return False
    return True


class BoundedServer(ThreadingHTTPServer):
    """A threading HTTP server with at most ``max_connections`` at once, each under a deadline.

    Args:
        address: ``(host, port)``; port 0 picks a free one.
        handler: the request handler class.
        tls: a server TLS context (HTTPS only), or None (HTTP).
        origins: more origins a ``POST`` may come from (:func:`parse_origins`).
        origin_hosts: their host names, accepted in ``Host`` headers.
        max_connections: most connections at once.
        io_timeout_s: socket timeout of every read and write [s].
        deadline_s: a connection is closed this long after it was accepted [s].
    """

    daemon_threads = True
    block_on_close = False

    def __init__(
        self,
        address: tuple[str, int],
        handler: type[BaseHTTPRequestHandler],
        *,
        tls: ssl.SSLContext | None = None,
        origins: frozenset[str] = frozenset(),
        origin_hosts: frozenset[str] = frozenset(),
        max_connections: int = MAX_CONNECTIONS,
        io_timeout_s: float = IO_TIMEOUT_S,
        deadline_s: float = CONNECTION_DEADLINE_S,
    ) -> None:
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        super().__init__(address, handler)
        self.tls = tls
        self.origins = frozenset(origins)
        self.origin_hosts = frozenset(origin_hosts)
        self.io_timeout_s = float(io_timeout_s)
        self.deadline_s = float(deadline_s)
        self.max_connections = int(max_connections)
        self._slots = threading.BoundedSemaphore(self.max_connections)
        self._open: dict[int, tuple[float, socket.socket]] = {}  # at most max_connections
        self._open_lock = threading.Lock()
        self.busy_refused = 0
        self.deadline_closed = 0
        self._reaper_stop = threading.Event()
        self._reaper = threading.Thread(target=self._reap, name="fleetd-view-reaper", daemon=True)
        self._reaper.start()

    @property
    def scheme(self) -> str:
        """``https`` with TLS, else ``http``."""
        return "https" if self.tls is not None else "http"

    def get_request(self) -> tuple[socket.socket, Any]:
        """Accept a connection: its timeout set, wrapped in TLS (handshake in its own thread)."""
        sock, addr = self.socket.accept()
        sock.settimeout(self.io_timeout_s)
        if self.tls is not None:
            sock = self.tls.wrap_socket(sock, server_side=True, do_handshake_on_connect=False)
        return sock, addr

    def process_request(self, request: Any, client_address: Any) -> None:
        """Serve in a thread when a slot is free, else answer 503 and close."""
        if not self._slots.acquire(blocking=False):
            self.busy_refused += 1
            self._refuse_busy(request)
            return
        with self._open_lock:
            self._open[id(request)] = (time.monotonic(), request)
        t = threading.Thread(
            target=self._serve_one, args=(request, client_address), daemon=True,
            name="fleetd-view-conn",
        )
        t.start()

    def _serve_one(self, request: Any, client_address: Any) -> None:
        try:
            self.process_request_thread(request, client_address)
        finally:
            with self._open_lock:
                self._open.pop(id(request), None)
            self._slots.release()

    def _refuse_busy(self, request: Any) -> None:
        try:
            if self.tls is None:  # a TLS client would need a handshake first: just close
                request.settimeout(0.5)
                request.sendall(
                    b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: application/json\r\n"
                    b"Content-Length: 37\r\nConnection: close\r\n\r\n"
                    b'{"ok": false, "error": "server busy"}'
                )
        except OSError:
            pass
        finally:
            self.shutdown_request(request)

    def _reap(self) -> None:
        while not self._reaper_stop.wait(min(1.0, self.deadline_s / 4)):
            now = time.monotonic()
            with self._open_lock:
                late = [s for t0, s in self._open.values() if now - t0 > self.deadline_s]
            for s in late:
                self.deadline_closed += 1
                try:  # the thread's read or write fails at once (a TLS socket's state untouched)
                    socket.socket.shutdown(s, socket.SHUT_RDWR)
                except OSError:
                    pass

    def open_connections(self) -> int:
        """Connections being served now."""
        with self._open_lock:
            return len(self._open)

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A connection's failure is the connection's (timeouts, resets, bad TLS): log it only."""
        log.debug("connection from %s failed", client_address, exc_info=True)

    def server_close(self) -> None:
        """Stop the reaper and close the listening socket."""
        self._reaper_stop.set()
        super().server_close()


class GuardedHandler(BaseHTTPRequestHandler):
    """Request handler with the checks of this module; subclasses route ``GET`` and ``POST``.

    ``server`` is a :class:`BoundedServer`: it set the socket's timeout when it accepted the
    connection (that timeout also bounds the TLS handshake).
    """

    server: BoundedServer
    server_version = "fleetd-view"
    sys_version = ""
    protocol_version = "HTTP/1.0"
    timeout = None  # the server's (BoundedServer.get_request)

    # ---------------------------------------------------------------- responses
    def send(
        self,
        code: int,
        body: bytes,
        ctype: str = JSON_TYPE,
        headers: list[tuple[str, str]] | None = None,
    ) -> None:
        """Send a whole response with the security headers."""
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in SECURITY_HEADERS:
            self.send_header(k, v)
        for k, v in headers or []:
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def send_json(
        self, code: int, data: dict[str, Any], headers: list[tuple[str, str]] | None = None
    ) -> None:
        """Send ``data`` as JSON."""
        self.send(code, json.dumps(data, allow_nan=False).encode(), JSON_TYPE, headers)

    def refuse(self, exc: AccessError) -> None:
        """Answer a refused request with its status and reason (logged, nothing else done)."""
        log.info(
            "refused %s %s from %s: %d %s",
            self.command, self.path[:100], self.client_address[0], exc.status, exc,
        )
        self.send_json(exc.status, {"ok": False, "error": str(exc)}, exc.headers)

    # ---------------------------------------------------------------- checks
    def check_host(self) -> None:
        """The ``Host`` header must name this server (see :func:`host_allowed`).

        Raises:
            AccessError: 403.
        """
        if not host_allowed(self.headers.get("Host"), self.server.origin_hosts):
            raise AccessError(403, f"Host {self.headers.get('Host')!r} is not this server's")

    def own_origin(self) -> str:
        """The page's origin as this request reached it: ``<scheme>://<Host>``."""
        return f"{self.server.scheme}://{(self.headers.get('Host') or '').strip().lower()}"

    def check_post(self) -> None:
        """A ``POST`` from the page's own origin, with a JSON body.

        Raises:
            AccessError: 403 for another (or no) ``Origin`` or a body that is not
                ``application/json``.
        """
        origin = (self.headers.get("Origin") or "").strip().lower()
        allowed = {self.own_origin(), *self.server.origins}
        if not origin:
            raise AccessError(403, "no Origin header: only the page itself may post")
        if origin not in allowed:
            raise AccessError(403, f"Origin {origin[:100]!r} is not the page's own")
        ctype = (self.headers.get("Content-Type") or "").split(";", 1)[0].strip().lower()
        if ctype != JSON_TYPE:
            raise AccessError(403, f"the body must be {JSON_TYPE}, got {ctype[:60]!r}")

    def read_json(self, limit: int = MAX_BODY) -> dict[str, Any]:
        """Read the body: at most ``limit`` bytes announced by ``Content-Length``, a JSON object.

        An empty body is ``{}``.

        Raises:
            AccessError: 411 without a length (or chunked), 413 when longer than ``limit``,
                400 when it is not a JSON object.
        """
        if self.headers.get("Transfer-Encoding"):
            raise AccessError(411, "chunked bodies are not accepted: send Content-Length")
        raw_len = self.headers.get("Content-Length")
        if raw_len is None:
            raise AccessError(411, "Content-Length is required")
        try:
            n = int(raw_len)
        except ValueError:
            raise AccessError(400, "Content-Length is not a number") from None
        if n < 0:
            raise AccessError(400, "Content-Length is negative")
        if n > limit:
            raise AccessError(413, f"the body of {n} bytes exceeds {limit} bytes")
        body = self.rfile.read(n) if n else b""
        if len(body) != n:
            raise AccessError(400, "the body ended early")
        if not body.strip():
            return {}
        try:
            data = K.decode_json(body)
        except MessageError as exc:
            raise AccessError(400, f"the body is not JSON: {exc}") from None
        if not isinstance(data, dict):
            raise AccessError(400, "the body must be a JSON object")
        return data

    def log_message(self, format: str, *args: Any) -> None:
        """Requests go to the debug log."""
        log.debug("%s - %s", self.address_string(), format % args)


__all__ = [
    "CONNECTION_DEADLINE_S",
    "IO_TIMEOUT_S",
    "MAX_BODY",
    "MAX_CONNECTIONS",
    "BoundedServer",
    "GuardedHandler",
    "exposure_warnings",
    "host_allowed",
    "is_loopback",
    "parse_origins",
    "tls_context",
]
