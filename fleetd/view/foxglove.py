"""The Foxglove sink: the fleet's channels live over WebSocket and/or recorded as MCAP.

:class:`FoxgloveSink` is a :class:`~fleetd.runtime.record.Sink`: the daemon, the simulator and the
demo hand it every tick. It writes the channels of :mod:`fleetd.runtime.channels` into one
foxglove-sdk context, to which an MCAP writer (``--record FILE.mcap``) and a WebSocket server
(``--foxglove [HOST:]PORT``) are attached; messages are built once per tick for both.

* ``/fleet/telemetry`` every tick, ``/tf`` every tick, ``/fleet/scene`` at :data:`SCENE_HZ`,
  ``/fleet/status`` whenever the host built one (the daemon: 5 Hz), ``/fleet/log`` on events.
* ``/fleet/map`` (a config with ``map``, issue 21): the site's occupancy grid, latched. Two
  channels share the topic, each seen by one kind of sink
  (:data:`~fleetd.runtime.channels.MAP_SINK`):
  the record's, logged once when the MCAP file opens, and the server's, logged each time a
  client subscribes to it (the SDK cannot address one client: the clients already subscribed
  get that copy too; the record never gets more than its one).
* MCAP: zstd chunks, compressed in the calling thread, flushed every :data:`FLUSH_S` so a killed
  process loses at most that; the record header is the metadata record ``fleetd.header``.
* The server (Foxglove WebSocket protocol, subprotocol ``foxglove.sdk.v1``; the SDK refuses the
  older name ``foxglove.websocket.v1``) offers the ``estop`` service when the host gives an e-stop
  function: a call does exactly what a put on the fleet's ``estop`` key does. With an operator
  (:class:`FoxgloveOperator`, ``--foxglove-operator``) it also offers client publish on
  ``/fleet/goal`` (each message becomes a put on the fleet's ``goal`` key) and the ``cancel``,
  ``resume`` and ``confirm`` services; without one a client can publish nothing. The protocol has
  no authentication: the server binds 127.0.0.1 unless a host is given, and warns beyond it.
* :meth:`FoxgloveSink.log_actions`: every put on the fleet's ``goal``, ``resume``, ``confirm`` and
  ``estop`` keys goes to ``/fleet/log`` with who sent it (:mod:`fleetd.view.actions`).

Needs ``foxglove-sdk`` (the ``view`` extra); without it :class:`FoxgloveSink` raises a
:class:`~fleetd.errors.FleetError` that says how to install it.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fleetd.args import parse_hostport  # noqa: F401 (kept importable from here)
from fleetd.config import FleetConfig
from fleetd.encoding import encode_line, fleetd_version, jsonable
from fleetd.errors import FleetError
from fleetd.runtime import channels as C
from fleetd.view.actions import LEAVES, attachment, describe_action
from fleetd.view.webserver import exposure_warnings

log = logging.getLogger("fleetd.view")

FLUSH_S = 1.0
"""The MCAP file is flushed (its chunk finished) at least this often [s] (the contract: 2 s)."""
SCENE_HZ = 10.0
"""Rate of ``/fleet/scene`` [Hz] (a scene holds every entity; the rest is sent every tick)."""
INSTALL_HINT = "pip install 'fleetd[view]'"
MAX_CLIENT_CHANNELS = 64
"""Most client ``/fleet/goal`` channels held at once (all clients together); one more ends the
oldest."""
Put = Callable[[str, bytes, bytes], str]
"""``put(leaf, payload, attachment) -> key``: a put on ``fleet/<fleet>/<leaf>``."""
SCENE_FIELDS = (
    "t", "wall", "stage", "reason", "poses", "formation_error", "centroid", "goal", "final_goal",
)
"""The telemetry fields the scene, the transforms and the log read."""


def require_foxglove() -> Any:
    """Import foxglove-sdk, or raise a FleetError that says how to install it."""
    try:
        import foxglove
    except ImportError:
        raise FleetError(
            f"the live view and .mcap records need foxglove-sdk: {INSTALL_HINT}"
        ) from None
    return foxglove


def _service_schema(name: str, request: str) -> Any:
    from foxglove import MessageSchema, Schema
    from foxglove.websocket import ServiceSchema

    def msg(title: str, schema: dict[str, Any]) -> Any:
        return MessageSchema(
            encoding="json",
            schema=Schema(name=title, encoding="jsonschema",
                          data=json.dumps({**schema, "title": title}).encode()),
        )

    return ServiceSchema(
        name,
        request=msg(f"{name}Request", {**C.SERVICE_REQUEST_SCHEMA, "description": request}),
        response=msg(f"{name}Response", C.SERVICE_RESPONSE_SCHEMA),
    )


class FoxgloveOperator:
    """``--foxglove-operator``: goals from clients on ``/fleet/goal``, and three services.

    A client channel counts when its topic is ``/fleet/goal``, its encoding ``json`` and its
    schema name ``fleetd.Goal`` (others are logged and ignored); each message on it is put, as
    it came, on the fleet's ``goal`` key, so the daemon parses and checks it as any other goal
    (a bad one is rejected with the reason in ``last_rejected``). The services ``cancel``,
    ``resume`` and ``confirm`` put ``{"cancel": true}`` on ``goal``, and on ``resume`` and
    ``confirm``. Every put carries the attachment ``{"via": "foxglove", "client": <id>}``.

    Args:
        put: ``put(leaf, payload, attachment) -> key`` (the daemon's session).
        max_channels: most client goal channels held at once.

    Attributes:
        goals: goal messages put.
        calls: service calls answered.
        ignored: client messages and channels ignored.
    """

    def __init__(self, put: Put, max_channels: int = MAX_CLIENT_CHANNELS) -> None:
        self.put = put
        self.max_channels = int(max_channels)
        self._channels: OrderedDict[tuple[int, int], None] = OrderedDict()
        self._lock = threading.Lock()
        self.goals = 0
        self.calls = 0
        self.ignored = 0

    # ServerListener (the SDK calls these from its threads)
    def on_client_advertise(self, client: Any, channel: Any) -> None:
        """Hold a client's ``/fleet/goal`` channel (json, ``fleetd.Goal``); ignore others."""
        topic, enc, name = channel.topic, channel.encoding, channel.schema_name
        if topic != C.GOAL or enc != "json" or name != C.GOAL_SCHEMA_NAME:
            self.ignored += 1
            log.warning(
                "Foxglove client %s advertised %r (encoding %r, schema %r): ignored; goals go on "
                "%s, encoding json, schema %s", client.id, str(topic)[:100], str(enc)[:40],
                str(name)[:60], C.GOAL, C.GOAL_SCHEMA_NAME,
            )
            return
        with self._lock:
            self._channels[(int(client.id), int(channel.id))] = None
            while len(self._channels) > self.max_channels:
                self._channels.popitem(last=False)
        log.info("Foxglove client %s may publish goals on %s", client.id, C.GOAL)

    def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
        """Forget a client channel."""
        with self._lock:
            self._channels.pop((int(client.id), int(client_channel_id)), None)

    def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
        """A message on a held goal channel becomes a put on the fleet's ``goal`` key."""
        with self._lock:
            held = (int(client.id), int(client_channel_id)) in self._channels
        if not held:
            self.ignored += 1
            return
        key = self.put("goal", bytes(data), attachment("foxglove", client=int(client.id)))
        self.goals += 1
        log.warning("goal from Foxglove client %s put on %s", client.id, key)

    def services(self) -> list[Any]:
        """The ``cancel``, ``resume`` and ``confirm`` services."""
        from foxglove.websocket import Service

        what = {
            "cancel": ("goal", b'{"cancel":true}', "cancels the goal"),
            "resume": ("resume", b"{}", "releases an e-stop or a restart hold"),
            "confirm": ("confirm", b"{}", "the payload is mounted"),
        }
        out = []
        for name in C.OPERATOR_SERVICES:
            leaf, payload, doc = what[name]
            out.append(Service(
                name,
                schema=_service_schema(f"fleetd.{name.capitalize()}", f"Any JSON object: {doc}."),
                handler=self._handler(name, leaf, payload),
            ))
        return out

    def _handler(self, name: str, leaf: str, payload: bytes) -> Callable[[Any], bytes]:
        def call(request: Any) -> bytes:
            client = int(getattr(request, "client_id", -1))
            key = self.put(leaf, payload, attachment("foxglove", client=client))
            self.calls += 1
            log.warning("%s from Foxglove client %s put on %s", name, client, key)
            return json.dumps({"ok": True, "key": key}).encode()

        return call


def _not_for(kind: str) -> Callable[[Any], bool]:
    """A sink's channel filter: every channel but the ``/fleet/map`` channel of ``kind``."""

    def keep(channel: Any) -> bool:
        return bool((channel.metadata or {}).get(C.MAP_SINK) != kind)

    return keep


def _listener(sink: FoxgloveSink, operator: FoxgloveOperator | None) -> Any:
    """The server's one listener.

    A new ``/fleet/map`` subscriber gets the map at once (issue 21); with
    ``--foxglove-operator`` the clients' goal channels and messages go to ``operator``.
    """
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            if getattr(channel, "topic", None) == C.MAP:
                try:
                    sink.send_map()
                except Exception:  # a callback of the SDK's thread: never raise into it
                    log.exception("cannot send the map to a new client")

        def on_client_advertise(self, client: Any, channel: Any) -> None:
            if operator is not None:
                operator.on_client_advertise(client, channel)

        def on_client_unadvertise(self, client: Any, client_channel_id: int) -> None:
            if operator is not None:
                operator.on_client_unadvertise(client, client_channel_id)

        def on_message_data(self, client: Any, client_channel_id: int, data: bytes) -> None:
            if operator is None:
                return
            try:
                operator.on_message_data(client, client_channel_id, data)
            except Exception:  # never into the SDK's thread
                log.exception("a Foxglove client's goal could not be put")

    return Listener()




class FoxgloveSink:
    """Writes the fleet's channels to an MCAP file and/or a live Foxglove WebSocket server.

    Args:
        config: the fleet config (the scene's robots, shape and obstacles; the header).
        mcap: the MCAP file to write (it must not exist unless ``overwrite``), or None.
        server: ``(host, port)`` of the WebSocket server (port 0: a free one), or None.
        estop: called by the ``estop`` service; returns the key it put on (None: no service).
        operator: goals from clients and the ``cancel``, ``resume``, ``confirm`` services
            (``--foxglove-operator``), or None: clients can publish nothing.
        source: who writes (``daemon``, ``sim``, ...), kept in the header.
        extra: more header fields.
        flush_s: MCAP flush period [s].
        scene_hz: ``/fleet/scene`` rate [Hz].
        clock: monotonic clock [s] (flush and scene timing).
        overwrite: replace an existing MCAP file (the simulator) instead of failing.

    Attributes:
        port: the server's port (None without a server).
        path: the MCAP file (None without one).
        ticks: ticks taken.
        flushed: ticks in the MCAP file as of its last flush (what a killed process leaves).
        calls: ``estop`` service calls answered.

    Raises:
        FleetError: foxglove-sdk missing, the MCAP file cannot be created, the port is taken.

    """

    def __init__(
        self,
        config: FleetConfig,
        *,
        mcap: str | Path | None = None,
        server: tuple[str, int] | None = None,
        estop: Callable[[], str] | None = None,
        operator: FoxgloveOperator | None = None,
        source: str = "daemon",
        extra: dict[str, Any] | None = None,
        flush_s: float = FLUSH_S,
        scene_hz: float = SCENE_HZ,
        clock: Callable[[], float] = time.monotonic,
        overwrite: bool = False,
    ) -> None:
        fg = require_foxglove()
        from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel

        from fleetd.view.scene import SceneBuilder

        self.config = config
        self.clock = clock
        self.flush_s = float(flush_s)
        self.overwrite = overwrite
        self.scene_every = 1.0 / float(scene_hz)
        self.estop = estop
        self.operator = operator
        self._action_subs: list[Any] = []
        self.ticks = 0
        self.flushed = 0
        self.calls = 0
        self.ctx = fg.Context()
        self.scene_ch = SceneUpdateChannel(C.SCENE, context=self.ctx)
        self.tf_ch = FrameTransformsChannel(C.TF, context=self.ctx)
        self.telemetry_ch = fg.Channel(C.TELEMETRY, schema=C.TELEMETRY_SCHEMA, context=self.ctx)
        self.status_ch = fg.Channel(C.STATUS, schema=C.STATUS_SCHEMA, context=self.ctx)
        self.log_ch = LogChannel(C.LOG, context=self.ctx)
        self.builder = SceneBuilder(config)
        self._base = time.time()  # wall time of t = 0 for lines without "wall"
        self._map_setup(config)
        self._last_flush = clock()
        self._scene_slot: int | None = None
        self._prev: dict[str, Any] = {}
        self.path: Path | None = None
        self.writer: Any = None
        self.server: Any = None
        self.port: int | None = None
        header: dict[str, Any] = dict(config.model_dump(mode="json"))
        header.update(extra or {})
        header["version"] = fleetd_version()
        header["started"] = datetime.now(UTC).isoformat()
        header["source"] = source
        self.header = header
        try:
            if mcap is not None:
                self._open_mcap(fg, Path(mcap))
            if server is not None:
                self._start_server(fg, server, source)
        except Exception:
            self.close()
            raise

    def _map_setup(self, config: FleetConfig) -> None:
        """The site's map as a ``foxglove.Grid``, and its two ``/fleet/map`` channels."""
        from foxglove.channels import GridChannel

        from fleetd.view.scene import map_grid

        grid = config.grid_map()
        self.map_msg = None if grid is None else map_grid(grid, self._base)
        self.map_sent = 0
        self.map_record = self.map_live = None
        if self.map_msg is not None:
            self.map_record = GridChannel(C.MAP, context=self.ctx, metadata={C.MAP_SINK: "record"})
            self.map_live = GridChannel(C.MAP, context=self.ctx, metadata={C.MAP_SINK: "live"})

    def send_map(self) -> None:
        """The map to every live client subscribed to ``/fleet/map`` (the latch's callback)."""
        if self.map_live is not None and self.map_msg is not None:
            self.map_live.log(self.map_msg, log_time=time.time_ns())
            self.map_sent += 1

    def _open_mcap(self, fg: Any, path: Path) -> None:
        from foxglove.mcap import MCAPWriteOptions

        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = fg.open_mcap(
                str(path),
                allow_overwrite=self.overwrite,
                context=self.ctx,
                writer_options=MCAPWriteOptions(compression_threads=0, profile="fleetd"),
                channel_filter=_not_for("live"),
            )
        except Exception as exc:
            raise FleetError(f"cannot write record {path}: {exc}") from None
        self.path = path
        self.writer.write_metadata(C.HEADER_METADATA, {"json": encode_line(self.header)})
        if self.map_record is not None and self.map_msg is not None:  # once, at the start
            self.map_record.log(self.map_msg, log_time=int(self._base * 1e9))
        self.writer.flush()

    def _start_server(self, fg: Any, server: tuple[str, int], source: str) -> None:
        from foxglove import MessageSchema, Schema
        from foxglove.websocket import Capability, Service, ServiceSchema

        host, port = server
        services = []
        caps = []
        if self.operator is not None:
            caps += [Capability.ClientPublish, Capability.Services]
            services += self.operator.services()
        if self.estop is not None:
            if Capability.Services not in caps:
                caps.append(Capability.Services)
            services.append(
                Service(
                    C.ESTOP_SERVICE,
                    schema=ServiceSchema(
                        "fleetd.Estop",
                        request=MessageSchema(
                            encoding="json",
                            schema=Schema(name="fleetd.EstopRequest", encoding="jsonschema",
                                          data=json.dumps(C.SERVICE_REQUEST_SCHEMA).encode()),
                        ),
                        response=MessageSchema(
                            encoding="json",
                            schema=Schema(name="fleetd.EstopResponse", encoding="jsonschema",
                                          data=json.dumps(C.SERVICE_RESPONSE_SCHEMA).encode()),
                        ),
                    ),
                    handler=self._on_estop,
                )
            )
        try:
            self.server = fg.start_server(
                name=f"fleetd {self.config.fleet} ({source})",
                host=host,
                port=port,
                capabilities=caps,
                server_listener=_listener(self, self.operator),
                supported_encodings=["json"],
                services=services,
                context=self.ctx,
                channel_filter=_not_for("record"),
            )
        except Exception as exc:
            raise FleetError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None
        self.port = int(self.server.port)
        for w in exposure_warnings("the Foxglove server", host, self.port, None):
            log.warning("%s (the protocol has no authentication)", w)
        if self.operator is not None:
            log.warning(
                "Foxglove clients may publish goals on %s and call cancel, resume and confirm "
                "(--foxglove-operator): anyone who reaches ws://%s:%d may move the fleet",
                C.GOAL, host, self.port,
            )
        log.info(
            "Foxglove server on ws://%s:%d (open it in Foxglove or Lichtblick; layout "
            "config/foxglove/fleetd-layout.json)",
            host,
            self.port,
        )

    def _on_estop(self, request: Any) -> bytes:
        """The ``estop`` service: any request payload puts on the fleet's estop key."""
        assert self.estop is not None
        key = self.estop()
        self.calls += 1
        log.warning("E-STOP requested from the Foxglove server (client %s)",
                    getattr(request, "client_id", "?"))
        return json.dumps({"ok": True, "key": key}).encode()

    # ------------------------------------------------------------------ the sink
    def tick(
        self,
        line: dict[str, Any],
        status: dict[str, Any] | None = None,
        encoded: str | None = None,
        sensed: Any = None,
    ) -> None:
        """Write one tick: telemetry and transforms, the scene at its rate, the status, events."""
        text = encoded if encoded is not None else encode_line(line)
        data = {k: jsonable(line.get(k)) for k in SCENE_FIELDS}  # plain lists, NaN -> None
        wall = data.get("wall")
        t = float(wall) if isinstance(wall, int | float) else self._base + float(data.get("t", 0))
        ns = int(t * 1e9)
        self.telemetry_ch.log(text.encode(), log_time=ns)
        self.builder.follow(data, t)  # the trail, also while nobody watches
        if self.tf_ch.has_sinks():
            tfs = self.builder.transforms(data, t)
            if tfs is not None:
                self.tf_ch.log(tfs, log_time=ns)
        slot = math.floor(t / self.scene_every)  # SCENE_HZ slots of the record's time
        if slot != self._scene_slot:
            self._scene_slot = slot
            if self.scene_ch.has_sinks():
                self.scene_ch.log(self.builder.scene(data, t, sensed), log_time=ns)
        if status is not None:
            st = jsonable(status)
            self.status_ch.log(json.dumps(st, separators=(",", ":")).encode(), log_time=ns)
            goal = st.get("goal")
            if isinstance(goal, dict):
                wps = goal.get("waypoints") or [goal]
                self.builder.waypoints = [
                    (float(w["x"]), float(w["y"]), math.radians(float(w.get("theta_deg", 0))))
                    for w in wps
                ]
            else:
                self.builder.waypoints = []
        self._events(data, status, t, ns)
        self.ticks += 1
        now = self.clock()
        if self.writer is not None and now - self._last_flush >= self.flush_s:
            self.flush()

    def _log(self, level: Any, text: str, t: float, ns: int) -> None:
        from foxglove.messages import Log

        from fleetd.view.scene import timestamp

        self.log_ch.log(
            Log(timestamp=timestamp(t), level=level, message=text, name="fleetd"), log_time=ns
        )

    def _events(
        self, data: dict[str, Any], status: dict[str, Any] | None, t: float, ns: int
    ) -> None:
        """Stage changes, rejected goals, robot problems and e-stops as ``/fleet/log`` messages."""
        from foxglove.messages import LogLevel

        prev = self._prev
        stage = data.get("stage")
        if stage != prev.get("stage"):
            level = LogLevel.Warning if stage in ("HOLD", "STOPPED") else LogLevel.Info
            change = stage if "stage" not in prev else f"{prev['stage']} -> {stage}"
            self._log(level, f"stage {change}: {data.get('reason')}", t, ns)
            prev["stage"] = stage
        if status is None:
            return
        rej = status.get("last_rejected")
        if isinstance(rej, dict) and rej.get("t") != prev.get("rejected"):
            prev["rejected"] = rej.get("t")
            what = rej.get("key") or "goal"  # goal or job (issue 23)
            self._log(LogLevel.Warning, f"{what} rejected: {rej.get('reason')}", t, ns)
        if bool(status.get("estop")) and not prev.get("estop"):
            self._log(LogLevel.Error, "E-STOP latched", t, ns)
        prev["estop"] = bool(status.get("estop"))
        robots = status.get("robots")
        if isinstance(robots, dict):
            problems = prev.setdefault("problems", {})
            for rid, r in robots.items():
                problem = r.get("problem") if isinstance(r, dict) else None
                if problem != problems.get(rid):
                    if problem:
                        text = str(problem)
                        if not text.startswith(f"robot {rid}"):
                            text = f"robot {rid}: {text}"
                        self._log(LogLevel.Error, text, t, ns)
                    elif problems.get(rid):
                        self._log(LogLevel.Info, f"robot {rid}: healthy again", t, ns)
                    problems[rid] = problem

    def note(self, text: str, level: str = "Warning") -> None:
        """Write one line to ``/fleet/log`` now (any thread), stamped with the wall clock."""
        from foxglove.messages import LogLevel

        t = time.time()
        self._log(getattr(LogLevel, level), text, t, int(t * 1e9))

    def log_actions(self, session: Any, keys: Any) -> None:
        """Write every put on ``goal``, ``resume``, ``confirm`` and ``estop`` to ``/fleet/log``.

        Each line says what was put and who sent it (the put's attachment,
        :func:`fleetd.view.actions.describe_action`), e.g. ``goal (5, -2, 0 deg) by operator
        alice (fleetd view)``. ``session`` is the host's Zenoh session, ``keys`` its
        :class:`~fleetd.runtime.keys.Keys`.
        """
        for leaf in LEAVES:
            self._action_subs.append(
                session.declare_subscriber(f"{keys.prefix}/{leaf}", self._action_cb(leaf))
            )

    def _action_cb(self, leaf: str) -> Callable[[Any], None]:
        def cb(sample: Any) -> None:
            try:
                att = sample.attachment
                text = describe_action(
                    leaf, sample.payload.to_bytes(), None if att is None else att.to_bytes()
                )
                self.note(text, "Error" if leaf == "estop" else "Warning")
            except Exception:  # a callback must never raise into zenoh
                log.exception("cannot log an action on /fleet/log")

        return cb

    def flush(self) -> None:
        """Finish the MCAP chunk and flush the file now."""
        if self.writer is not None:
            self.writer.flush()
            self._last_flush = self.clock()
            self.flushed = self.ticks

    def close(self) -> None:
        """Stop the server and finish the MCAP file (safe to call twice)."""
        subs, self._action_subs = self._action_subs, []
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        if self.server is not None:
            try:
                self.server.stop()
            finally:
                self.server = None
        if self.writer is not None:
            try:
                self.writer.close()
            finally:
                self.writer = None
