"""`fleetd view`: the page, its API and its console, and the page in headless Chromium.

The browser tests need Debian's ``chromium`` (``/usr/bin/chromium``; ``.ci/run`` installs it) and
Playwright's Python package (no browser download): they are skipped with the reason where either
is missing. The fleet is real: a router, the four robots' fake drivers (one ``fleet-driver
--all`` process) and the daemon as processes over loopback Zenoh, and ``fleetd view`` as a
process too.

The API tests run the page's server in this process on a real Zenoh session to an in-process
router, with a second session that records every put on the fleet's keys: a refused request
must put nothing, which a later allowed e-stop (ordered after it) proves.
"""

from __future__ import annotations

import http.client
import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from fleetd.config import load_config
from fleetd.view.page import FleetState, geometry, make_server, page_html
from tests.conftest import ROOT, SQUARE4, Loopback, Procs, child_env, wait_for
from tests.zenoh_util import client_conf, free_port

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
IDS = ["r1", "r2", "r3", "r4"]
GOAL = {"x": 5.0, "y": -2.0, "theta_deg": 0.0}


def test_the_page_is_self_contained_and_keeps_the_dom_contract() -> None:
    """No external URL (no CDN); #stage, #estop and the .robot/data-id convention are in it."""
    html = page_html().decode()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    assert "fetch(\"http" not in html and "import " not in html.split("<script>")[1][:50]
    assert 'id="stage"' in html and 'id="estop"' in html
    assert 'class: "robot", "data-id": id' in html
    geo = geometry(load_config(ROOT / "config" / "square4.yaml"))
    assert geo["ids"] == IDS and len(geo["edges"]) == 6 and len(geo["obstacles"]) == 2
    json.dumps(geo, allow_nan=False)


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def _view_url(proc: Any) -> str | None:
    m = re.search(r"serving (https?://\S+)", proc.output())
    return m.group(1) if m else None


def test_page_in_headless_chromium_follows_the_fleet_and_stops_it(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """One .robot per robot at its pose, #stage follows the fleet, #estop puts it in STOPPED.

    Without --operator-token-file the console is not there: no login, no goal control.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    port, http_port = free_port(), free_port()
    cfg = write_config(port)
    procs.router(port)
    procs.drivers(cfg)  # the four robots' fake drivers, one process
    procs.daemon(cfg)
    view = procs.start(
        "view", ["-m", "fleetd", "view", "--config", str(cfg), "--listen", f"127.0.0.1:{http_port}"]
    )
    url = wait_for(lambda: _view_url(view) or (not view.alive() and "dead"), 30.0,
                   what="fleetd view serving")
    assert url == f"http://127.0.0.1:{http_port}/", view.output()
    wait_for(lambda: (_get(url + "api/state")["status"] or {}).get("stage") == "IDLE", 40.0,
             interval=0.2, what="the fleet IDLE, seen by fleetd view")
    session = zenoh.open(client_conf(port))
    status: dict[str, Any] = {}
    try:
        session.declare_subscriber("fleet/demo/status", lambda s: status.update(
            json.loads(s.payload.to_bytes())))
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url)
                page.wait_for_function("document.querySelectorAll('.robot').length === 4")
                sync_api.expect(page.locator("#console")).to_be_hidden()
                sync_api.expect(page.locator("#login")).to_be_hidden()
                assert sorted(page.eval_on_selector_all(
                    ".robot", "els => els.map(e => e.dataset.id)")) == IDS
                stage = page.locator("#stage")
                sync_api.expect(stage).to_have_text("IDLE", timeout=20_000)
                # every robot drawn where the status says it is
                page.wait_for_function(
                    "[...document.querySelectorAll('.robot')]"
                    ".every(e => e.getAttribute('visibility') === 'visible')")
                st = _get(url + "api/state")["status"]
                for rid in IDS:
                    tf = page.get_attribute(f'.robot[data-id="{rid}"]', "transform") or ""
                    x, y = (float(v) for v in re.findall(r"translate\(([^,]+),([^)]+)\)", tf)[0])
                    assert (x, -y) == pytest.approx(st["robots"][rid]["pose"][:2], abs=0.05)
                # the stage follows the fleet: a goal, then S1/S2
                session.put("fleet/demo/goal", json.dumps(GOAL))
                # A goal is refused while a robot's pose is stale, as designed: on a loaded
                # worker (Chromium starting beside the fleet) a driver can stall past
                # watchdog.pose_timeout_ms. The page is the subject here: put it again then.
                refused: list[Any] = [None]

                def moving() -> bool:
                    if status.get("stage") in ("S1", "S2"):
                        return True
                    rejected = status.get("last_rejected")
                    if rejected and rejected.get("key") == "goal" and rejected != refused[0]:
                        refused[0] = rejected
                        session.put("fleet/demo/goal", json.dumps(GOAL))
                    return False

                wait_for(moving, 40.0, interval=0.1, what="the fleet in S1 or S2")
                page.wait_for_function(
                    "['S1', 'S2'].includes(document.getElementById('stage').textContent)",
                    timeout=30_000)
                wait_for(lambda: status.get("stage") == "S2", 40.0, interval=0.1, what="S2")
                sync_api.expect(stage).to_have_text("S2", timeout=20_000)
                page.wait_for_timeout(1500)  # a bit of trail for the picture
                page.screenshot(path=str(tmp_path / "view.png"))
                # E-STOP from the page: the fleet goes STOPPED
                page.click("#estop")
                sync_api.expect(page.locator("#estop-result")).to_contain_text(
                    "fleet/demo/estop", timeout=10_000)
                wait_for(lambda: status.get("stage") == "STOPPED" and status.get("estop"), 20.0,
                         what="the fleet STOPPED")
                sync_api.expect(stage).to_have_text("STOPPED", timeout=20_000)
                sync_api.expect(page.locator("#alerts")).to_contain_text("E-STOP latched")
                page.screenshot(path=str(tmp_path / "view-stopped.png"))
            finally:
                browser.close()
    finally:
        session.close()
    assert (tmp_path / "view.png").stat().st_size > 10_000
    assert view.stop() == 0, view.output()[-2000:]


# ----------------------------------------------------------------------------- the HTTP API
TOKEN = "alice-token-0123456789abcdef"


@dataclass
class Page:
    """The page's server in this process, and every put on the fleet's keys."""

    url: str
    server: Any
    state: FleetState
    puts: list[tuple[str, bytes, bytes | None]] = field(default_factory=list)

    def post(self, path: str, body: Any = None, *, origin: str | None = "own",
             ctype: str | None = "application/json", cookie: str | None = None,
             raw: bytes | None = None, host: str | None = None) -> tuple[int, dict, Any]:
        """POST; returns (status, JSON body, headers)."""
        data = raw if raw is not None else json.dumps({} if body is None else body).encode()
        req = urllib.request.Request(self.url + path, data=data, method="POST")
        if origin is not None:
            req.add_header("Origin", self.url.rstrip("/") if origin == "own" else origin)
        if ctype is not None:
            req.add_header("Content-Type", ctype)
        if cookie:
            req.add_header("Cookie", cookie)
        if host:
            req.add_header("Host", host)
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return r.status, json.loads(r.read()), r.headers
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"{}"), exc.headers

    def keys(self) -> list[str]:
        """The keys put on so far, in order."""
        return [k for k, _, _ in list(self.puts)]

    def estop_barrier(self) -> None:
        """An allowed e-stop from the page; wait until it arrived (earlier puts came before)."""
        n = self.keys().count("fleet/demo/estop")
        assert self.post("/api/estop")[0] == 200
        wait_for(lambda: self.keys().count("fleet/demo/estop") == n + 1, 10.0,
                 what="the page's e-stop")

    def login(self, token: str = TOKEN) -> str:
        """Log in; returns the cookie to send."""
        code, body, headers = self.post("/api/login", {"token": token})
        assert code == 200, body
        return str(headers["Set-Cookie"].split(";")[0])


def _page(loopback: Loopback, **kw: Any) -> Iterator[Page]:
    state_session, rec_session = loopback.client(), loopback.client()
    state = FleetState(load_config(SQUARE4), state_session)
    server = make_server(state, "127.0.0.1", 0, **kw)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    page = Page(f"http://127.0.0.1:{server.server_address[1]}/", server, state)

    leaves = ("goal", "resume", "confirm", "estop")
    wanted = {f"fleet/demo/{leaf}" for leaf in leaves}

    def record(s: zenoh.Sample) -> None:
        key = str(s.key_expr)
        if key in wanted:
            att = s.attachment
            page.puts.append((key, s.payload.to_bytes(), None if att is None else att.to_bytes()))

    # One subscriber, so one callback thread: the samples are appended in the order they came
    # (a subscriber per key has a thread per key, which a loaded machine schedules in any order).
    subs = [rec_session.declare_subscriber("fleet/demo/*", record)]
    # The subscriptions reach the page's session through the router a moment later (under load,
    # later still): a probe on each key until it arrives, so no put of a test meets no route.
    def routed(key: str, probe: bytes) -> bool:
        state_session.put(key, probe)
        return any(k == key and v == probe for k, v, _ in list(page.puts))

    for key in [f"fleet/demo/{leaf}" for leaf in leaves]:
        wait_for(lambda k=key: routed(k, b"probe"), 10.0, interval=0.1, what=f"the route of {key}")
    # the probes still on their way arrive before this last one (one session, in order)
    state_session.put("fleet/demo/estop", b"probe-end")
    wait_for(lambda: any(v == b"probe-end" for _, v, _ in list(page.puts)), 10.0,
             what="the last probe")
    page.puts.clear()
    try:
        yield page
    finally:
        server.shutdown()
        server.server_close()
        state.close()
        for sub in subs:
            sub.undeclare()
        rec_session.close()
        state_session.close()


@pytest.fixture
def anon_page(loopback: Loopback) -> Iterator[Page]:
    """The page without --operator-token-file (E-STOP only)."""
    yield from _page(loopback)


@pytest.fixture
def op_page(loopback: Loopback) -> Iterator[Page]:
    """The page with one operator, alice."""
    from fleetd.view.operators import Sessions

    yield from _page(loopback, sessions=Sessions({"alice": TOKEN}))


def test_a_cross_site_or_non_json_post_stops_nothing(anon_page: Page) -> None:
    """Issue 20.8: another site's POST, no Origin, a form body or no body type: 403, no put."""
    p = anon_page
    refused = [
        p.post("/api/estop", origin="http://evil.example"),
        p.post("/api/estop", origin="null"),
        p.post("/api/estop", origin=None),
        p.post("/api/estop", raw=b"stop=1", ctype="application/x-www-form-urlencoded"),
        p.post("/api/estop", raw=b"stop", ctype="text/plain"),
        p.post("/api/estop", ctype=None),
    ]
    assert [c for c, _, _ in refused] == [403] * len(refused), refused
    assert all(b["ok"] is False and b["error"] for _, b, _ in refused)
    p.estop_barrier()
    assert p.keys() == ["fleet/demo/estop"], "a refused e-stop was put"
    assert p.state.estops == 1


def test_a_foreign_host_name_reaches_nothing(anon_page: Page) -> None:
    """Issue 20.8 (DNS rebinding): a Host that is not this server's: 403 for GET and POST."""
    p = anon_page
    for path in ("/", "/api/state"):
        req = urllib.request.Request(p.url + path.lstrip("/"), headers={"Host": "evil.example"})
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=10)
        assert err.value.code == 403
    code, _, _ = p.post("/api/estop", origin="http://evil.example", host="evil.example")
    assert code == 403
    p.estop_barrier()
    assert p.keys() == ["fleet/demo/estop"]


def test_bodies_are_bounded_and_must_be_json_objects(op_page: Page) -> None:
    """Issue 20.8: over 16 KiB: 413 (unread); chunked: 411; not an object: 400; nothing put."""
    p = op_page
    cookie = p.login()
    big = json.dumps({"waypoints": [{"x": 1.0, "y": 1.0}] * 800}).encode()
    assert len(big) > 16 * 1024
    assert p.post("/api/goal", raw=big, cookie=cookie)[0] == 413
    assert p.post("/api/goal", raw=b"[1, 2]", cookie=cookie)[0] == 400
    assert p.post("/api/goal", raw=b"{nope", cookie=cookie)[0] == 400
    assert p.post("/api/goal", {"x": 1.0}, cookie=cookie)[0] == 400  # not a goal: x without y
    conn = http.client.HTTPConnection("127.0.0.1", p.server.server_address[1], timeout=10)
    conn.putrequest("POST", "/api/estop")
    conn.putheader("Origin", p.url.rstrip("/"))
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    conn.send(b"2\r\n{}\r\n0\r\n\r\n")
    assert conn.getresponse().status == 411
    conn.close()
    p.estop_barrier()
    assert p.keys() == ["fleet/demo/estop"]


def test_idle_and_trickling_connections_are_closed(anon_page: Page) -> None:
    """Issue 20.8: a client that sends nothing, or a byte at a time, loses its socket."""
    p = anon_page
    p.server.io_timeout_s, p.server.deadline_s = 1.0, 3.0
    port = p.server.server_address[1]
    idle = socket.create_connection(("127.0.0.1", port))
    idle.settimeout(20.0)
    assert idle.recv(100) == b"", "the idle connection was not closed"
    slow = socket.create_connection(("127.0.0.1", port))
    slow.settimeout(0.5)
    start, closed = time.monotonic(), False
    request = b"GET /api/state HTTP/1.0\r\n" + b"X-Pad: " + b"a" * 200
    for i in range(len(request)):  # one byte every 0.5 s: each read within the socket timeout
        try:
            slow.send(request[i : i + 1])
            if slow.recv(100) == b"":
                closed = True
                break
        except TimeoutError:
            continue
        except OSError:
            closed = True
            break
        if time.monotonic() - start > 30.0:
            break
    slow.close()
    idle.close()
    assert closed, "the trickling client kept its connection"
    assert time.monotonic() - start < 30.0


def test_connections_are_bounded(anon_page: Page) -> None:
    """Issue 20.8: with MAX_CONNECTIONS held open, one more gets 503; freed, it is served."""
    p = anon_page
    port = p.server.server_address[1]
    most = getattr(p.server, "max_connections", 32)  # today's server has no bound at all
    held = [socket.create_connection(("127.0.0.1", port)) for _ in range(most)]
    try:
        opened = getattr(p.server, "open_connections", None)
        if opened is not None:
            wait_for(lambda: opened() == most, 10.0, what="every held connection accepted")
        else:
            time.sleep(1.0)
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(p.url + "api/state", timeout=10)
        assert err.value.code == 503
    finally:
        for s in held:
            s.close()
    if opened is not None:
        wait_for(lambda: opened() == 0, 20.0, what="the held connections gone")
    with urllib.request.urlopen(p.url + "api/state", timeout=10) as r:
        assert r.status == 200


def test_driver_states_of_unknown_robots_are_not_kept(anon_page: Page, loopback: Loopback) -> None:
    """Issue 20.8: state puts for 300 robot ids the fleet does not have add no row."""
    s = loopback.client()
    try:
        for k in range(300):
            s.put(f"fleet/demo/robot/x{k}/state", json.dumps({"backend": "fake"}))
        s.put("fleet/demo/robot/r2/state", json.dumps({"backend": "fake", "marker": 1}))
        wait_for(lambda: "r2" in anon_page.state.state()["drivers"], 10.0, what="r2's state")
    finally:
        s.close()
    assert set(anon_page.state.state()["drivers"]) == {"r2"}


def test_without_operators_there_is_no_login_and_no_goal_control(anon_page: Page) -> None:
    """No --operator-token-file: login, goal, cancel, resume, confirm answer 404; E-STOP works."""
    p = anon_page
    with urllib.request.urlopen(p.url + "api/session", timeout=10) as r:
        assert json.loads(r.read())["operators"] is False
    for path in ("/api/login", "/api/goal", "/api/cancel", "/api/resume", "/api/confirm"):
        code, body, _ = p.post(path, {"token": TOKEN, "x": 1.0, "y": 1.0})
        assert code == 404 and "--operator-token-file" in body["error"], path
    p.estop_barrier()
    assert p.keys() == ["fleet/demo/estop"]


def test_anonymous_and_foreign_origin_requests_change_nothing(op_page: Page) -> None:
    """401 without a session, 403 from another origin even with the operator's own cookie."""
    p = op_page
    goal = {"x": 5.0, "y": -2.0, "theta_deg": 0.0}
    for path, body in (("/api/goal", goal), ("/api/cancel", {}), ("/api/resume", {}),
                       ("/api/confirm", {})):
        assert p.post(path, body)[0] == 401, path
        assert p.post(path, body, cookie="fleetd_session_1=forged")[0] == 401, path
    cookie = p.login()
    for path, body in (("/api/goal", goal), ("/api/cancel", {}), ("/api/resume", {})):
        assert p.post(path, body, cookie=cookie, origin="http://evil.example")[0] == 403, path
    p.estop_barrier()
    assert p.keys() == ["fleet/demo/estop"], "a refused request put something"


def test_an_operator_logs_in_acts_and_logs_out(op_page: Page) -> None:
    """Login: an HttpOnly SameSite=Strict expiring cookie; each action put, named; logout ends."""
    p = op_page
    code, body, _ = p.post("/api/login", {"token": TOKEN[:-1] + "x"})
    assert code == 401 and body["error"] == "wrong token"
    code, body, headers = p.post("/api/login", {"token": TOKEN})
    assert code == 200 and body["operator"] == "alice"
    attrs = [a.strip() for a in headers["Set-Cookie"].split(";")]
    name, _, sid = attrs[0].partition("=")
    assert name == f"fleetd_session_{p.server.server_address[1]}" and len(sid) >= 43
    assert {"HttpOnly", "SameSite=Strict", "Path=/", "Max-Age=28800"} <= set(attrs)
    cookie = attrs[0]
    req = urllib.request.Request(p.url + "api/session", headers={"Cookie": cookie})
    with urllib.request.urlopen(req, timeout=10) as r:
        assert json.loads(r.read())["operator"] == "alice"
    goal = {"x": 5.0, "y": -2.0, "theta_deg": 30.0}
    for path, body in (("/api/goal", goal), ("/api/cancel", {}), ("/api/resume", {}),
                       ("/api/confirm", {})):
        code, out, _ = p.post(path, body, cookie=cookie)
        assert code == 200 and out["ok"], (path, out)
    p.estop_barrier()
    # the e-stop goes at a higher priority than the rest: it may overtake them on the way
    wait_for(lambda: len([k for k in p.keys() if k != "fleet/demo/estop"]) >= 4, 10.0,
             what="the operator's four puts")
    acts = [put for put in p.puts if put[0] != "fleet/demo/estop"]
    stops = [put for put in p.puts if put[0] == "fleet/demo/estop"]
    assert [k for k, _, _ in acts] == ["fleet/demo/goal", "fleet/demo/goal", "fleet/demo/resume",
                                       "fleet/demo/confirm"] and len(stops) == 1
    assert json.loads(acts[0][1]) == goal and json.loads(acts[1][1]) == {"cancel": True}
    assert all(a is not None and json.loads(a) == {"via": "fleetd view", "operator": "alice"}
               for _, _, a in acts)
    assert json.loads(stops[0][2] or b"{}") == {"via": "fleetd view"}  # e-stop: anonymous
    assert p.post("/api/logout", {}, cookie=cookie)[0] == 200
    assert p.post("/api/goal", goal, cookie=cookie)[0] == 401  # the session is gone


def test_fleetd_view_refuses_a_token_file_others_can_read(tmp_path: Path) -> None:
    """`fleetd view --operator-token-file F` with F mode 0644: exit 2, the reason, no server."""
    f = tmp_path / "ops.txt"
    f.write_text(f"alice:{TOKEN}\n")
    os.chmod(f, 0o644)
    res = subprocess.run(
        [sys.executable, "-m", "fleetd", "view", "--config", str(SQUARE4), "--listen",
         f"127.0.0.1:{free_port()}", "--operator-token-file", str(f)],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env=child_env(),
    )
    assert res.returncode == 2, res.stderr
    assert "readable or writable by others (mode 0644)" in res.stderr and "chmod 600" in res.stderr
    assert TOKEN not in res.stderr and "serving" not in res.stderr


# --------------------------------------------------------------- the console in headless Chromium
CONSOLE_GOAL = (5.0, -2.0, 30.0)  # x [m], y [m], heading [deg]: ~2.5 m from the start
WAYPOINT = (4.0, -1.0)


def _click_world(page: Any, x: float, y: float, shift: bool = False) -> None:
    """Click ``#map`` at world ``(x, y)`` [m] (SVG user point ``(x, -y)``)."""
    sx, sy = page.evaluate(
        """([x, y]) => { const m = document.getElementById("map"), p = m.createSVGPoint();
             p.x = x; p.y = -y; const s = p.matrixTransform(m.getScreenCTM());
             return [s.x, s.y]; }""",
        [x, y],
    )
    if shift:
        page.keyboard.down("Shift")
    page.mouse.click(sx, sy)
    if shift:
        page.keyboard.up("Shift")


def _drag_world(page: Any, a: tuple[float, float], b: tuple[float, float]) -> None:
    """Press on ``#map`` at world ``a``, move to ``b``, release (a drag sets the heading)."""
    pts = page.evaluate(
        """(pts) => { const m = document.getElementById("map"), ctm = m.getScreenCTM();
             return pts.map(([x, y]) => {
               const p = m.createSVGPoint(); p.x = x; p.y = -y;
               const s = p.matrixTransform(ctm); return [s.x, s.y]; }); }""",
        [list(a), list(b)],
    )
    page.mouse.move(*pts[0])
    page.mouse.down()
    page.mouse.move(*pts[1], steps=5)
    page.mouse.up()


def _mcap_log(path: Path) -> list[bytes]:
    """The raw ``/fleet/log`` messages of an MCAP record (foxglove.Log, protobuf)."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [m.data for _s, _c, m in make_reader(f).iter_messages(topics=["/fleet/log"])]


def test_console_in_chromium_logs_in_sends_a_clicked_goal_cancels_and_resumes(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """Wrong token refused; click + heading + send: the daemon's goal, the fleet moves, #plan.

    A goal on an obstacle shows the daemon's reason; a drag sets the heading. Then E-STOP,
    #resume leaves STOPPED, #cancel-goal cancels; every action is in the view's log and in the
    daemon's /fleet/log (MCAP) with the operator's name.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    pytest.importorskip("mcap", reason="the view extra (mcap) is not installed")
    port, http_port = free_port(), free_port()
    cfg = write_config(port)
    tokens = tmp_path / "operators.txt"
    tokens.write_text(f"alice:{TOKEN}\n")
    os.chmod(tokens, 0o600)
    record = tmp_path / "run.mcap"
    procs.router(port)
    procs.drivers(cfg)  # the four robots' fake drivers, one process
    daemon = procs.daemon(cfg, "--record", str(record))
    view = procs.start("view", ["-m", "fleetd", "view", "--config", str(cfg), "--listen",
                                f"127.0.0.1:{http_port}", "--operator-token-file", str(tokens)])
    url = wait_for(lambda: _view_url(view) or (not view.alive() and "dead"), 30.0,
                   what="fleetd view serving")
    assert url == f"http://127.0.0.1:{http_port}/", view.output()
    session = zenoh.open(client_conf(port))
    status: dict[str, Any] = {}
    try:
        session.declare_subscriber("fleet/demo/status", lambda s: status.update(
            json.loads(s.payload.to_bytes())))
        wait_for(lambda: status.get("stage") == "IDLE", 40.0, interval=0.2, what="IDLE")
        start = list(status["centroid"])
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(url)
                expect = sync_api.expect
                expect(page.locator("#login")).to_be_visible(timeout=20_000)
                expect(page.locator("#send-goal")).to_be_hidden()
                # a wrong token, then the right one
                page.fill("#token", "not-" + TOKEN)
                page.click("#login")
                expect(page.locator("#login-result")).to_contain_text("wrong token")
                expect(page.locator("#operator-box")).to_be_hidden()
                page.fill("#token", TOKEN)
                page.press("#token", "Enter")
                expect(page.locator("#operator")).to_have_text("alice", timeout=10_000)
                page.wait_for_function("document.querySelectorAll('.robot').length === 4")
                # a goal on an obstacle: the daemon's reason shows in #goal-result
                _click_world(page, 7.0, 0.9)
                page.click("#send-goal")
                expect(page.locator("#goal-result")).to_contain_text("rejected: goal (7, 0.9)",
                                                                     timeout=20_000)
                expect(page.locator("#goal-result")).to_contain_text("safety.team")
                # a waypoint placed by a drag (north-east: heading 45), then the goal by
                # shift-click, the heading typed in, send
                _drag_world(page, WAYPOINT, (WAYPOINT[0] + 1.0, WAYPOINT[1] + 1.0))
                expect(page.locator("#goal-heading")).not_to_have_value("0")
                dragged = float(page.input_value("#goal-heading"))
                assert abs(dragged - 45.0) <= 3.0, dragged  # whole pixels: about a degree
                _click_world(page, CONSOLE_GOAL[0], CONSOLE_GOAL[1], shift=True)
                page.fill("#goal-heading", str(CONSOLE_GOAL[2]))
                expect(page.locator("#draft-text")).to_contain_text("1 waypoint")
                page.click("#send-goal")
                expect(page.locator("#goal-result")).to_contain_text("taken", timeout=20_000)
                goal = wait_for(lambda: status.get("goal"), 10.0, what="the daemon's goal")
                gx, gy, gth = goal["x"], goal["y"], goal["theta_deg"]
                assert abs(gx - CONSOLE_GOAL[0]) < 0.15 and abs(gy - CONSOLE_GOAL[1]) < 0.15, goal
                assert gth == pytest.approx(CONSOLE_GOAL[2])
                sent = _get(url + "api/state")["action"]["goal"]["waypoints"]
                assert len(sent) == 2 and abs(sent[0]["x"] - WAYPOINT[0]) < 0.15
                assert abs(sent[0]["y"] - WAYPOINT[1]) < 0.15
                # the fleet moves, and the plan is drawn as the daemon planned it
                wait_for(lambda: math.dist(status["centroid"], start) > 0.3, 60.0,
                         interval=0.2, what="the fleet moving towards the clicked goal")
                page.wait_for_function(
                    "document.getElementById('plan').getAttribute('points').split(' ')"
                    ".filter(Boolean).length >= 2")
                drawn = page.get_attribute("#plan", "points") or ""
                pts = [tuple(float(v) for v in p.split(",")) for p in drawn.split()]
                path = _get(url + "api/state")["status"]["plan"]["path"]
                assert pts[-1] == pytest.approx((path[-1][0], -path[-1][1]), abs=1e-6)
                page.screenshot(path=str(tmp_path / "console.png"))
                # E-STOP, then Resume: out of STOPPED
                page.click("#estop")
                wait_for(lambda: status.get("stage") == "STOPPED", 20.0, what="STOPPED")
                expect(page.locator("#alerts")).to_contain_text("Resume releases it")
                page.click("#resume")
                expect(page.locator("#goal-result")).to_contain_text("taken: resume",
                                                                     timeout=20_000)
                wait_for(lambda: status.get("stage") != "STOPPED" and not status.get("estop"),
                         20.0, what="the fleet out of STOPPED after #resume")
                # Cancel
                page.click("#cancel-goal")
                expect(page.locator("#goal-result")).to_contain_text("taken: cancel",
                                                                     timeout=20_000)
                wait_for(lambda: status.get("goal") is None, 10.0, what="the goal cancelled")
                page.click("#logout")
                expect(page.locator("#login")).to_be_visible()
            finally:
                browser.close()
    finally:
        session.close()
    assert view.stop() == 0, view.output()[-2000:]
    out = view.output()
    assert "operator alice logged in" in out and "failed login" in out
    assert "operator alice: goal" in out and "operator alice: cancel" in out
    assert "operator alice: resume" in out and "E-STOP from the page (operator alice)" in out
    assert daemon.stop() == 0, daemon.output()[-2000:]
    logs = b"\n".join(_mcap_log(record))
    assert b"goal of 2 waypoints to (5, -2, 30 deg) by operator alice (fleetd view)" in logs
    for who in (b"E-STOP", b"resume", b"cancel"):
        line = who + b" by operator alice (fleetd view)"
        assert line in logs, logs[-2000:]


def test_a_page_or_foxglove_server_beyond_loopback_warns(
    loopback: Loopback, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 20.8: bound to 0.0.0.0 both warn that anyone there can e-stop and read the fleet.

    The servers bind every interface for a moment; nothing but this process connects to them.
    """
    import logging

    from fleetd.view.operators import Sessions

    caplog.set_level(logging.WARNING, logger="fleetd.view")
    cfg = load_config(SQUARE4)
    s = loopback.client()
    state = FleetState(cfg, s)
    try:
        for sessions in (None, Sessions({"alice": TOKEN})):
            caplog.clear()
            make_server(state, "127.0.0.1", 0, sessions=sessions).server_close()
            assert not [r for r in caplog.records if "beyond loopback" in r.getMessage()]
            make_server(state, "0.0.0.0", 0, sessions=sessions).server_close()
            text = caplog.text
            assert "fleetd view listens on 0.0.0.0" in text
            assert "anyone who reaches that address can e-stop the fleet and read its state" in text
            assert ("operator tokens and session cookies cross the network in clear" in text) is (
                sessions is not None
            )
    finally:
        state.close()
        s.close()
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from fleetd.view.foxglove import FoxgloveSink

    caplog.clear()
    FoxgloveSink(cfg, server=("0.0.0.0", 0)).close()
    assert "the Foxglove server listens on 0.0.0.0" in caplog.text
    assert "the protocol has no authentication" in caplog.text
    caplog.clear()
    FoxgloveSink(cfg, server=("127.0.0.1", 0)).close()
    assert "beyond loopback" not in caplog.text


@pytest.mark.skipif(not Path("/usr/bin/openssl").exists(), reason="openssl is not installed")
def test_fleetd_view_serves_https_with_a_secure_cookie(loopback: Loopback, tmp_path: Path,
                                                       write_config: Any, procs: Procs) -> None:
    """--tls-cert/--tls-key: https:// only, the session cookie marked Secure."""
    import ssl

    from tests.test_view_webserver import self_signed

    cert, key = self_signed(tmp_path)
    tokens = tmp_path / "ops.txt"
    tokens.write_text(f"alice:{TOKEN}\n")
    os.chmod(tokens, 0o600)
    http_port = free_port()
    view = procs.start("view", [
        "-m", "fleetd", "view", "--config", str(write_config(loopback.port)), "--listen",
        f"127.0.0.1:{http_port}", "--operator-token-file", str(tokens), "--tls-cert", str(cert),
        "--tls-key", str(key)])
    url = wait_for(lambda: _view_url(view) or (not view.alive() and "dead"), 30.0,
                   what="fleetd view serving")
    assert url == f"https://127.0.0.1:{http_port}/", view.output()
    ctx = ssl.create_default_context(cafile=str(cert))
    req = urllib.request.Request(url + "api/login", data=json.dumps({"token": TOKEN}).encode(),
                                 headers={"Origin": url.rstrip("/"),
                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, context=ctx, timeout=10) as r:
        assert r.status == 200
        assert "Secure" in [a.strip() for a in r.headers["Set-Cookie"].split(";")]
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{http_port}/api/state", timeout=10).read()
    assert view.stop() == 0, view.output()[-2000:]
    assert "beyond loopback" not in view.output()


def test_page_draws_a_jobs_targets_and_assignment(loopback: Loopback) -> None:
    """In headless Chromium: status.job.targets as one .job-target per robot, and the assignment.

    Each .job-link runs from the robot's offset point (its telemetry pose) to its target.
    """
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    cfg = load_config(SQUARE4)
    poses = cfg.start_poses()
    targets = [[float(p[0]) + 1.0, float(p[1]) + 2.0] for p in poses]
    off = [cfg.robot_params(i).offset for i in range(len(IDS))]
    points = [[p[0] + o * math.cos(p[2]), p[1] + o * math.sin(p[2])] for p, o in zip(
        poses.tolist(), off, strict=True)]
    job = {"id": "crate-1", "phase": "ASSEMBLE", "phase_s": 3.0, "targets": targets,
           "assignment": {r: k for k, r in enumerate(IDS)}}
    session, pub = loopback.client(), loopback.client()
    fleet = FleetState(cfg, session)
    server = make_server(fleet, "127.0.0.1", 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    stop = threading.Event()

    def feed() -> None:  # what the daemon publishes during a job
        while not stop.wait(0.1):
            pub.put("fleet/demo/status", json.dumps({"stage": "ASSEMBLE", "reason": "job",
                                                     "job": job, "t": time.time()}))
            pub.put("fleet/demo/telemetry", json.dumps({"t": 0.0, "stage": "ASSEMBLE",
                                                        "poses": poses.tolist()}))

    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1000, "height": 700})
                page.goto(url)
                page.wait_for_function(
                    "document.querySelectorAll('#job .job-target').length === 4"
                    " && document.querySelectorAll('#job .job-link').length === 4",
                    timeout=20_000)
                drawn = page.eval_on_selector_all("#job .job-target", """els => els.map(e => [
                    e.dataset.id, +e.getAttribute('cx'), -e.getAttribute('cy')])""")
                links = page.eval_on_selector_all("#job .job-link", """els => els.map(e => [
                    e.dataset.id, +e.getAttribute('x1'), -e.getAttribute('y1'),
                    +e.getAttribute('x2'), -e.getAttribute('y2')])""")
                figures = page.text_content("#figures") or ""
            finally:
                browser.close()
    finally:
        stop.set()
        feeder.join(2)
        server.shutdown()
        server.server_close()
        fleet.close()
        session.close()
        pub.close()
    assert [d[0] for d in drawn] == IDS and [d[0] for d in links] == IDS
    for k in range(len(IDS)):
        assert drawn[k][1:] == pytest.approx(targets[k], abs=1e-6)
        assert links[k][1:3] == pytest.approx(points[k], abs=1e-6)
        assert links[k][3:] == pytest.approx(targets[k], abs=1e-6)
    assert "job crate-1 ASSEMBLE" in figures
