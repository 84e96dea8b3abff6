"""The site's map drawn: the /fleet/map grid (MCAP record, live server), the page, the plot.

MCAP files are read back with the ``mcap`` package (protobuf decoding by
``mcap-protobuf-support``); the live server is spoken to by a ``websockets`` client on the
Foxglove protocol (as tests/test_view_foxglove.py); the page runs in headless Chromium.
"""

from __future__ import annotations

import asyncio
import io
import json
import struct
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

from fleetd.config import parse_config
from fleetd.gridmap import load
from fleetd.runtime import channels as C
from fleetd.sim import simulate
from fleetd.view.foxglove import FoxgloveSink
from fleetd.view.mapview import PNG_RGBA, MapRoutes
from fleetd.view.scene import map_grid
from tests import maps
from tests.zenoh_util import client_conf, free_port, router

SUBPROTOCOL = "foxglove.sdk.v1"
CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A small walled map with one box (row 0 at the bottom), and a fleet on it."""
    d = tmp_path_factory.mktemp("site")
    c = maps.Canvas(12.0, 8.0, res=0.1, origin=(-2.0, -1.0)).border().box(4.0, 2.0, 5.0, 6.0)
    unknown = np.zeros_like(c.blocked)
    unknown[-3:, :5] = True  # a patch of unknown cells at the top left
    y = maps.write(d, c.blocked, c.res, c.origin, unknown=unknown)
    return y, maps.fleet(y, (1.0, 3.0, 0.0))


def _decode_grid(data: bytes) -> Any:
    from foxglove.messages import Grid

    decoder = DecoderFactory().decoder_for("protobuf", _schema(Grid.get_schema()))
    assert decoder is not None
    return decoder(data)


def _schema(s: Any) -> Any:
    from mcap.records import Schema

    return Schema(id=1, name=s.name, encoding=s.encoding, data=s.data)


def test_map_grid_holds_the_occupancy_bottom_row_first(site: tuple[Path, dict[str, Any]]) -> None:
    """The Grid's corner is the map's origin, one cell per map cell, nav2's occupancy field."""
    grid = load(site[0])
    msg = _decode_grid(map_grid(grid, 1000.0).encode())
    assert msg.frame_id == C.MAP_FRAME and msg.column_count == grid.cols
    assert (msg.pose.position.x, msg.pose.position.y) == grid.origin
    assert msg.cell_size.x == msg.cell_size.y == pytest.approx(grid.resolution)
    assert {f.name: f.offset for f in msg.fields} == {
        "occupancy": 0, "red": 1, "green": 2, "blue": 3, "alpha": 4}
    cells = np.frombuffer(msg.data, dtype=np.uint8).reshape(grid.rows, grid.cols, 5)
    assert np.array_equal(cells[..., 0].view(np.int8), grid.occupancy)
    assert cells[0, 0, 0] == 100 and cells[grid.rows - 1, 0, 0] == 100  # the border's corners
    assert cells[-3, 3, 0].view(np.int8) == -1 and cells[5, 5, 0] == 0  # unknown, free


def test_the_record_carries_the_map_once(site: tuple[Path, dict[str, Any]],
                                         tmp_path: Path) -> None:
    """A simulated run's MCAP record has one /fleet/map channel with one map, at its start."""
    yaml_path, data = site
    cfg = parse_config(data)
    rec = tmp_path / "run.mcap"
    res = simulate(cfg, (1.5, 4.0, 0.0), duration=20.0, record=rec)
    assert res.arrived, res.detail
    with rec.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        maps_ch = [c for c in summary.channels.values() if c.topic == C.MAP]
        assert len(maps_ch) == 1 and maps_ch[0].metadata[C.MAP_SINK] == "record"
        got = list(reader.iter_decoded_messages(topics=[C.MAP]))
        tel = [m.log_time for _s, _c, m in reader.iter_messages(topics=[C.TELEMETRY])]
    assert len(got) == 1
    _s, _c, m, grid_msg = got[0]
    assert m.log_time <= min(tel)
    grid = load(yaml_path)
    cells = np.frombuffer(grid_msg.data, dtype=np.uint8).reshape(grid.rows, grid.cols, 5)
    assert np.array_equal(cells[..., 0].view(np.int8), grid.occupancy)


async def _subscribe_map(port: int, hold_s: float, ready: asyncio.Event | None = None,
                         go: asyncio.Event | None = None) -> dict[str, Any]:
    import websockets

    out: dict[str, Any] = {"maps": 0, "topics": []}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                  max_size=None) as ws:
        channels: dict[str, Any] = {}
        deadline = time.monotonic() + 20.0
        while C.TELEMETRY not in channels:
            assert time.monotonic() < deadline, sorted(channels)
            msg = await asyncio.wait_for(ws.recv(), 20.0)
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                for ch in json.loads(msg)["channels"]:
                    channels.setdefault(ch["topic"], []).append(ch)
        out["topics"] = {t: len(v) for t, v in channels.items()}
        if go is not None:
            await go.wait()
        if C.MAP in channels:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": channels[C.MAP][0]["id"]}]}))
        if ready is not None:
            ready.set()
        end = time.monotonic() + hold_s
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), max(0.05, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(msg, bytes) and msg[0] == 0x01:
                sub, _t = struct.unpack_from("<IQ", msg, 1)
                if sub == 7:
                    out["maps"] += 1
                    out["size"] = len(msg) - 13
    return out


def test_each_live_client_gets_the_map_when_it_subscribes(
    site: tuple[Path, dict[str, Any]]
) -> None:
    """A client subscribing to /fleet/map gets the map at once, and so does a later one.

    One /fleet/map channel is advertised (not the record's); the first client gets the second
    client's copy too (the SDK cannot send to one client): counted, once more.
    """
    cfg = parse_config(site[1])
    sink = FoxgloveSink(cfg, server=("127.0.0.1", 0), source="test")
    try:
        assert sink.port is not None

        async def both() -> tuple[dict[str, Any], dict[str, Any]]:
            first_in, go = asyncio.Event(), asyncio.Event()
            a = asyncio.create_task(_subscribe_map(sink.port, 4.0, ready=first_in))
            await first_in.wait()
            await asyncio.sleep(1.0)
            go.set()
            b = await _subscribe_map(sink.port, 1.5, go=go)
            return await a, b

        a, b = asyncio.run(both())
    finally:
        sink.close()
    assert a["topics"][C.MAP] == 1  # the record's channel is not offered live
    assert b["maps"] == 1 and a["maps"] == 2
    grid = load(site[0])
    assert b["size"] >= grid.rows * grid.cols * 5
    assert sink.map_sent == 2


def test_no_map_channel_without_a_map(site: tuple[Path, dict[str, Any]]) -> None:
    """A config without a map advertises no /fleet/map."""
    data = dict(site[1])
    data.pop("map")
    sink = FoxgloveSink(parse_config(data), server=("127.0.0.1", 0), source="test")
    try:
        assert sink.port is not None
        out = asyncio.run(_subscribe_map(sink.port, 0.2))
    finally:
        sink.close()
    assert C.MAP not in out["topics"] and sink.map_msg is None


def test_the_page_routes_serve_the_map_and_nothing_without_one(
    site: tuple[Path, dict[str, Any]]
) -> None:
    """api/map gives the bounds; api/map.png one pixel per cell, the top row first; map.js."""
    routes = MapRoutes(parse_config(site[1]))
    grid = load(site[0])
    code, ctype, body = routes.get("/api/map") or (0, "", b"")
    info = json.loads(body)["map"]
    assert code == 200 and ctype == "application/json"
    assert info["bounds"] == list(grid.bounds) == [-2.0, 10.0, -1.0, 7.0]
    assert (info["cols"], info["rows"], info["image"]) == (120, 80, "api/map.png")
    code, ctype, png = routes.get("/api/map.png") or (0, "", b"")
    assert code == 200 and ctype == "image/png"
    img = np.asarray(Image.open(io.BytesIO(png)))
    assert img.shape == (80, 120, 4)
    assert tuple(img[0, 60]) == PNG_RGBA["blocked"]  # the top wall, first row of the image
    assert tuple(img[80 - 1 - 30, 65]) == PNG_RGBA["blocked"]  # the box (row 30, col 65)
    assert tuple(img[80 - 1 - 30, 20]) == PNG_RGBA["free"]
    unknown = (*PNG_RGBA["unknown"][:3], PNG_RGBA["blocked"][3])  # unknown: obstacle
    assert tuple(img[80 - 1 - 77, 3]) == unknown  # the unknown patch (row 77, col 3)
    assert (routes.get("/map.js") or (0, "", b""))[2].startswith(b"// fleetd view")
    assert routes.get("/api/state") is None
    data = dict(site[1])
    data.pop("map")
    none = MapRoutes(parse_config(data))
    assert json.loads((none.get("/api/map") or (0, "", b""))[2]) == {"map": None}
    assert (none.get("/api/map.png") or (0,))[0] == 404


def test_page_draws_the_map_under_the_robots(site: tuple[Path, dict[str, Any]],
                                             tmp_path: Path) -> None:
    """In headless Chromium: <image id=site-map> first in <svg id=map>, at the map's bounds."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium; .ci/run installs it)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    import zenoh

    from fleetd.view.page import FleetState, make_server

    port = free_port()
    cfg = parse_config(site[1])
    with router(port):
        session = zenoh.open(client_conf(port))
        fleet = FleetState(cfg, session)
        server = make_server(fleet, "127.0.0.1", 0)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        try:
            with urllib.request.urlopen(url + "map.js", timeout=5) as r:
                assert r.status == 200
            with sync_api.sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=str(CHROMIUM),
                                             args=["--headless", "--no-sandbox", "--disable-gpu"])
                try:
                    page = browser.new_page(viewport={"width": 1000, "height": 700})
                    page.goto(url)
                    page.wait_for_selector("#site-map", state="attached", timeout=20_000)
                    attrs = page.eval_on_selector("#site-map", """e => ({
                        x: +e.getAttribute('x'), y: +e.getAttribute('y'),
                        w: +e.getAttribute('width'), h: +e.getAttribute('height'),
                        first: e.parentNode.id === 'map' && e === e.parentNode.firstChild,
                        before: !!(e.compareDocumentPosition(document.getElementById('robots'))
                                   & Node.DOCUMENT_POSITION_FOLLOWING),
                        loaded: e.getBBox().width > 0})""")
                    page.wait_for_timeout(500)
                    box = page.get_attribute("#map", "viewBox") or ""
                    page.screenshot(path=str(tmp_path / "page-map.png"))
                finally:
                    browser.close()
        finally:
            server.shutdown()
            server.server_close()
            fleet.close()
            session.close()
    assert attrs == {"x": -2.0, "y": -7.0, "w": 12.0, "h": 8.0, "first": True, "before": True,
                     "loaded": True}
    x0, ny1, w, h = (float(v) for v in box.split())
    assert x0 <= -2.0 and ny1 <= -7.0 and x0 + w >= 10.0 and ny1 + h >= 1.0  # the view holds it
