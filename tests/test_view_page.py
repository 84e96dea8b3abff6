"""`fleetd view`: the page, its API, and the page in headless Chromium beside a running fleet.

The browser test needs Debian's ``chromium`` (``/usr/bin/chromium``; ``.ci/run`` installs it) and
Playwright's Python package (no browser download): it is skipped with the reason where either is
missing. The fleet is real: a router, four fake drivers and the daemon as processes over loopback
Zenoh, and ``fleetd view`` as a process too.
"""

from __future__ import annotations

import json
import re
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import zenoh

from fleetd.config import load_config
from fleetd.view.page import geometry, page_html
from tests.conftest import ROOT, Procs, wait_for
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
    m = re.search(r"serving (http://\S+)", proc.output())
    return m.group(1) if m else None


def test_page_in_headless_chromium_follows_the_fleet_and_stops_it(
    procs: Procs, write_config: Any, tmp_path: Path
) -> None:
    """One .robot per robot at its pose, #stage follows the fleet, #estop puts it in STOPPED."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    port, http_port = free_port(), free_port()
    cfg = write_config(port)
    procs.router(port)
    for rid in IDS:
        procs.driver(cfg, rid)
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
