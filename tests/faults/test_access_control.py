"""Access control and authentication behind the secure router (issue 7 item 6).

Real Zenoh sessions on loopback: an in-process router loaded from ``config/zenoh/secure.json5``
(or ``secure-tls.json5``), with only its endpoint and the paths of its secrets replaced at test
time, and one client session per identity, from the client configs that ``tools/secure_zenoh.py``
writes.

Denials are checked against a barrier, not a sleep: the router handles one client's messages in
order and forwards them to a subscriber session in order, so once a later put of the same client
that is allowed (an e-stop: every identity may put one) has arrived, each earlier put it made
would have arrived before it, had the router let it through. The same attack against the same
router with access control switched off shows that the barrier does see what gets through.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.runtime import keys as K
from tests.conftest import ROOT, SQUARE4, Procs, config_data, read_lines, wait_for, zenoh_cli
from tests.zenoh_util import free_port
from tools import secure_zenoh as sz
from tools.bench.site import team_data

SECURE = ROOT / "config" / "zenoh" / "secure.json5"
SECURE_TLS = ROOT / "config" / "zenoh" / "secure-tls.json5"
MAKE_CERTS = ROOT / "tools" / "make_certs.sh"
KEYS = K.Keys("demo")
TIMEOUT = 10.0
"""Generous time-out of every wait for a message that must arrive [s]."""
BLOCK = zenoh.CongestionControl.BLOCK
"""Every test put blocks rather than being dropped under congestion."""
_marks = itertools.count()


def load_json5(path: Path) -> dict[str, Any]:
    """Parse a json5 file written by ``tools.secure_zenoh`` (JSON under ``//`` comment lines)."""
    text = "\n".join(ln for ln in path.read_text().splitlines() if not ln.lstrip().startswith("//"))
    return dict(json.loads(text))


def zconf(data: dict[str, Any], inserts: dict[str, Any] | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` from a dict, then ``insert_json5(path, value)`` for each insert."""
    conf = zenoh.Config.from_json5(json.dumps(data))
    for path, value in (inserts or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


def cmd_payload(v: float = 0.2) -> bytes:
    """A valid command (it would move a robot if it got through)."""
    return K.encode(K.CmdMsg(t=0.0, seq=1, v=v, omega=0.0, left=1.0, right=1.0))


def pose_payload(x: float) -> bytes:
    """A valid pose."""
    return K.encode(K.PoseMsg(t=0.0, seq=1, x=x, y=0.0, theta=0.0))


def goal_payload(x: float = 12.0) -> bytes:
    """A valid goal inside the demo workspace."""
    return K.encode({"x": x, "y": -4.0, "theta_deg": 90.0})


def marker(who: str) -> bytes:
    """A unique e-stop payload used as a barrier."""
    return f"barrier {who} {next(_marks)}".encode()


@dataclass
class Inbox:
    """Every sample one session's subscribers received: ``(key, kind, payload)``, thread-safe."""

    items: list[tuple[str, str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def callback(self, sample: zenoh.Sample) -> None:
        """Subscriber callback."""
        with self.lock:
            self.items.append((str(sample.key_expr), str(sample.kind), sample.payload.to_bytes()))

    def got(self, key: str, payload: bytes) -> bool:
        """Whether ``payload`` arrived on ``key``."""
        with self.lock:
            return any(k == key and p == payload for k, _, p in self.items)

    def wait(self, key: str, payload: bytes, what: str) -> None:
        """Wait until ``payload`` has arrived on ``key`` (fail after :data:`TIMEOUT`)."""
        wait_for(lambda: self.got(key, payload), TIMEOUT, what=what)

    def other_than(self, allowed: set[bytes]) -> list[tuple[str, str, bytes]]:
        """Samples whose payload is not in ``allowed`` and is not a barrier."""
        with self.lock:
            return [
                i for i in self.items if i[2] not in allowed and not i[2].startswith(b"barrier")
            ]


def subscribe(session: zenoh.Session, keys: list[str]) -> tuple[Inbox, list[Any]]:
    """Subscribe ``session`` to ``keys``, all into one inbox (keep the subscribers alive)."""
    box = Inbox()
    return box, [session.declare_subscriber(k, box.callback) for k in keys]


def _put_until_heard(
    session: zenoh.Session, key: str, payload: bytes, boxes: list[Inbox], what: str
) -> None:
    """Put ``payload`` on ``key`` every 0.2 s until every inbox has it (fail after :data:`TIMEOUT`).

    Again and again: on a loaded machine a subscriber declared just before may not have reached
    the router when the first copy passes it.
    """

    def heard() -> bool:
        return all(box.got(key, payload) for box in boxes)

    end = time.monotonic() + TIMEOUT
    while time.monotonic() < end and not heard():
        session.put(key, payload, congestion_control=BLOCK)
        again = time.monotonic() + 0.2
        while time.monotonic() < again and not heard():
            time.sleep(0.01)
    for box in boxes:
        box.wait(key, payload, what)  # fails, naming what did not arrive


def deliver(session: zenoh.Session, key: str, payload: bytes, box: Inbox, what: str) -> None:
    """Put ``payload`` on ``key`` until ``box`` has it (fail after :data:`TIMEOUT`)."""
    _put_until_heard(session, key, payload, [box], what)


def barrier(session: zenoh.Session, who: str, boxes: list[Inbox]) -> None:
    """Put an e-stop marker from ``session`` until every inbox has it (see module docstring).

    Any copy that arrives was put after every earlier put of ``session``, so the ordering
    argument holds whichever copy it is.
    """
    _put_until_heard(session, KEYS.estop, marker(who), boxes, f"the e-stop barrier of {who}")


@dataclass
class Net:
    """A router on a free loopback port, and the sessions of the identities behind it."""

    endpoint: str
    client_data: Callable[[str], dict[str, Any]]
    """Identity name -> its client config (as a dict)."""
    sessions: list[zenoh.Session] = field(default_factory=list)

    def open(self, name: str, inserts: dict[str, Any] | None = None) -> zenoh.Session:
        """Open the session of identity ``name``, connected to this router."""
        return self.open_data(self.client_data(name), inserts)

    def open_data(
        self, data: dict[str, Any], inserts: dict[str, Any] | None = None
    ) -> zenoh.Session:
        """Open a client session from a config dict, connected to this router."""
        conf = zconf(data, {"connect/endpoints": [self.endpoint], **(inserts or {})})
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def close(self) -> None:
        """Close every session opened here."""
        for s in reversed(self.sessions):
            s.close()


@pytest.fixture(scope="module")
def fleet() -> FleetConfig:
    """The demo fleet (``config/square4.yaml``), the one the shipped secure configs are made for."""
    return load_config(SQUARE4)


@pytest.fixture
def secrets(tmp_path: Path, fleet: FleetConfig) -> Path:
    """Fresh credentials and client configs, written by the tool as a user would."""
    d = tmp_path / "secrets"
    sz.write_clients(fleet, d, "usrpwd")
    return d


def _router(data: dict[str, Any], inserts: dict[str, Any]) -> zenoh.Session:
    """Open a router session from a config dict with ``inserts``."""
    return zenoh.open(zconf(data, inserts))


def _serve(
    data: dict[str, Any], ep: str, inserts: dict[str, Any], clients: Path
) -> Iterator[Net]:
    """A router of ``data`` on ``ep`` and the :class:`Net` of the client configs in ``clients``."""
    router = _router(data, {"listen/endpoints": [ep], **inserts})
    net = Net(ep, lambda name: load_json5(clients / f"client-{name}.json5"))
    try:
        yield net
    finally:
        net.close()
        router.close()


def usrpwd_net(
    secrets: Path, acl: bool = True, extra: dict[str, Any] | None = None
) -> Iterator[Net]:
    """The shipped ``secure.json5`` on a free port, its credentials file from ``secrets``.

    ``acl=False`` switches access control off; ``extra`` holds more ``insert_json5`` overrides.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    data = load_json5(SECURE)
    if not acl:
        data["access_control"]["enabled"] = False
    creds = {"transport/auth/usrpwd/dictionary_file": str(secrets / "credentials.txt")}
    yield from _serve(data, ep, {**creds, **(extra or {})}, secrets)


@dataclass(frozen=True)
class Certs:
    """Certificates made by ``tools/make_certs.sh``: the fleet's, and a rogue CA's."""

    good: Path
    rogue: Path


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory, fleet: FleetConfig) -> Certs:
    """A CA with a certificate per identity, and another CA with look-alike certificates."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: no certificates, no mTLS test")
    good, rogue = tmp_path_factory.mktemp("certs"), tmp_path_factory.mktemp("rogue")
    for d, names in ((good, sz.identities(fleet)), (rogue, ["fleetd", "driver-r1"])):
        subprocess.run(
            ["bash", str(MAKE_CERTS), "-d", str(d), *names],
            check=True,
            capture_output=True,
            timeout=60,
        )
    return Certs(good, rogue)


def tls_net(fleet: FleetConfig, certs: Path, auth: sz.Auth, secrets: Path | None) -> Iterator[Net]:
    """A mutual-TLS router on ``tls/127.0.0.1:<free port>``.

    ``mtls``: the shipped ``secure-tls.json5``; ``both`` (certificate and password): the tool's
    output for the demo fleet.
    """
    ep = f"tls/127.0.0.1:{free_port()}"
    c = str(certs)
    if auth == "mtls":
        data = load_json5(SECURE_TLS)
    else:
        assert secrets is not None
        data = sz.router_config(fleet, auth, credentials=str(secrets / "credentials.txt"), certs=c)
    router = _router(
        data,
        {
            "listen/endpoints": [ep],
            "transport/link/tls/root_ca_certificate": f"{c}/ca.pem",
            "transport/link/tls/listen_certificate": f"{c}/router.pem",
            "transport/link/tls/listen_private_key": f"{c}/router-key.pem",
        },
    )
    passwords = sz.read_credentials(secrets / "credentials.txt") if secrets else {}

    def client_data(name: str) -> dict[str, Any]:
        return sz.client_config(name, auth, password=passwords.get(name), certs=c)

    net = Net(ep, client_data)
    try:
        yield net
    finally:
        net.close()
        router.close()


@pytest.fixture(params=["usrpwd", "mtls", "both"])
def net(request: pytest.FixtureRequest, fleet: FleetConfig, tmp_path: Path) -> Iterator[Net]:
    """The secure router, access control on, by each way of authenticating, and its identities."""
    auth = request.param
    secrets = None
    if auth in ("usrpwd", "both"):
        secrets = tmp_path / "secrets"
        sz.write_clients(fleet, secrets, "usrpwd")
    if auth == "usrpwd":
        assert secrets is not None
        yield from usrpwd_net(secrets)
    else:
        yield from tls_net(fleet, request.getfixturevalue("certs").good, auth, secrets)


@pytest.fixture
def pw_net(secrets: Path) -> Iterator[Net]:
    """The shipped user/password router only."""
    yield from usrpwd_net(secrets)


@pytest.fixture
def open_net(secrets: Path) -> Iterator[Net]:
    """The same router and credentials with access control switched off (the control case)."""
    yield from usrpwd_net(secrets, acl=False)


# ------------------------------------------------------------------------ cmd and goal attacks
CMD_ATTACKERS = ["operator", "viewer", "localizer", "console", "driver-r2", "driver-r3"]
"""Identities that must not command robot r1 (r1's own driver is the subscriber here)."""
GOAL_ATTACKERS = ["viewer", "localizer", "driver-r1", "driver-r2"]
"""Identities that must not put goals (the operator may; the daemon is the subscriber)."""


@dataclass
class Attack:
    """What the driver of r1 and the daemon received during :func:`attack`."""

    driver: Inbox
    daemon: Inbox
    cmd_attempts: int
    goal_attempts: int


def send_when_heard(session: zenoh.Session, key: str, payload: bytes, who: str) -> None:
    """Put ``payload`` on ``key`` from a publisher, once ``session`` knows a subscriber matches.

    Zenoh clients only send what someone listens to; waiting for the match makes sure the put
    does leave the attacker's process, so that the router is what stops it.
    """
    pub = session.declare_publisher(key, congestion_control=BLOCK)

    def matching() -> bool:
        ms = pub.matching_status
        return bool(getattr(ms, "matching", ms))

    wait_for(matching, TIMEOUT, what=f"{who}'s publisher on {key} to see a subscriber")
    pub.put(payload)
    pub.undeclare()


def attack(net: Net) -> Attack:
    """Every unauthorized identity puts (and deletes) r1's command and the goal, wildcards too.

    Returns after each attacker's e-stop barrier has reached both the driver and the daemon.
    """
    driver = net.open("driver-r1")
    daemon = net.open("fleetd")
    dbox, _dsubs = subscribe(driver, [KEYS.cmd("r1"), KEYS.estop, KEYS.resume])
    gbox, _gsubs = subscribe(daemon, [KEYS.goal, KEYS.confirm, KEYS.resume, KEYS.estop])
    cmd_attempts = goal_attempts = 0
    for who in sorted(set(CMD_ATTACKERS) | set(GOAL_ATTACKERS)):
        s = net.open(who)
        if who in CMD_ATTACKERS:
            send_when_heard(s, KEYS.cmd("r1"), cmd_payload(), who)
            for key in (KEYS.robot_wildcard("cmd"), f"{KEYS.prefix}/robot/**"):
                s.put(key, cmd_payload(), congestion_control=BLOCK)
            s.delete(KEYS.cmd("r1"), congestion_control=BLOCK)
            cmd_attempts += 1
        if who in GOAL_ATTACKERS:
            send_when_heard(s, KEYS.goal, goal_payload(), who)
            for key in (KEYS.confirm, KEYS.resume, f"{KEYS.prefix}/*"):
                s.put(key, goal_payload(), congestion_control=BLOCK)
            s.delete(KEYS.goal, congestion_control=BLOCK)
            goal_attempts += 1
        s.put(f"{KEYS.prefix}/**", goal_payload(), congestion_control=BLOCK)
        barrier(s, who, [dbox, gbox])
    return Attack(dbox, gbox, cmd_attempts, goal_attempts)


def test_unauthorized_cmd_and_goal_puts_never_arrive_while_authorized_ones_do(net: Net) -> None:
    """Operators', viewers', localizers' and other drivers' cmd and goal puts never arrive."""
    a = attack(net)
    assert a.driver.other_than(set()) == [], "an unauthorized put reached the driver"
    assert a.daemon.other_than(set()) == [], "an unauthorized put reached the daemon"
    # positive controls, same sessions: the daemon's command and the operator's goal do arrive
    good_cmd, good_goal = cmd_payload(0.3), goal_payload(11.0)
    deliver(net.open("fleetd"), KEYS.cmd("r1"), good_cmd, a.driver, "the daemon's command")
    deliver(net.open("operator"), KEYS.goal, good_goal, a.daemon, "the operator's goal")
    assert a.driver.other_than({good_cmd}) == []
    assert a.daemon.other_than({good_goal}) == []


def test_the_same_attack_gets_through_without_access_control(open_net: Net) -> None:
    """Control: with access control off the barrier sees every one of those puts arrive."""
    a = attack(open_net)
    cmds = [
        i for i in a.driver.other_than(set()) if i[0] == KEYS.cmd("r1") and i[1].endswith("PUT")
    ]
    goals = [i for i in a.daemon.other_than(set()) if i[0] == KEYS.goal and i[1].endswith("PUT")]
    assert len(cmds) == a.cmd_attempts
    assert len(goals) == a.goal_attempts


# ------------------------------------------------------------------ the page's console (issue 22)
def _page(fleet: FleetConfig, session: zenoh.Session) -> tuple[Any, Any, str]:
    """``fleetd view``'s server in this process on ``session``, with operator alice; its URL."""
    import threading

    from fleetd.view.operators import Sessions
    from fleetd.view.page import FleetState, make_server

    state = FleetState(fleet, session)
    server = make_server(state, "127.0.0.1", 0, sessions=Sessions({"alice": "a" * 24}))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return state, server, f"http://127.0.0.1:{server.server_address[1]}"


def _post(url: str, path: str, body: dict[str, Any], cookie: str | None = None) -> Any:
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url + path, data=json.dumps(body).encode(), method="POST")
    req.add_header("Origin", url)
    req.add_header("Content-Type", "application/json")
    if cookie:
        req.add_header("Cookie", cookie)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.headers.get("Set-Cookie")
    except urllib.error.HTTPError as exc:
        return exc.code, None


def test_the_pages_goals_pass_the_router_as_the_console_identity_only(
    pw_net: Net, fleet: FleetConfig
) -> None:
    """A page on the console identity puts goals that arrive; on a viewer's, only its e-stop."""
    daemon = pw_net.open("fleetd")
    box, _subs = subscribe(daemon, [KEYS.goal, KEYS.resume, KEYS.confirm, KEYS.estop])
    sent = {}
    for who in ("viewer", "console"):
        session = pw_net.open(who)
        barrier(session, who, [box])  # the daemon's subscribers are known to this session
        state, server, url = _page(fleet, session)
        try:
            code, cookie = _post(url, "/api/login", {"token": "a" * 24})
            assert code == 200, who
            c = cookie.split(";")[0]
            goal = {"x": 3.0 + len(sent), "y": -2.0, "theta_deg": 45.0}
            for path, body in (("/api/goal", goal), ("/api/resume", {}), ("/api/confirm", {})):
                assert _post(url, path, body, c)[0] == 200, (who, path)
            assert _post(url, "/api/estop", {})[0] == 200, who  # the barrier: allowed for all
            wait_for(
                lambda: len([i for i in box.other_than(set()) if i[0] == KEYS.estop])
                == len(sent) + 1,
                TIMEOUT,
                what=f"{who}'s e-stop at the daemon",
            )
            sent[who] = K.encode(goal)
        finally:
            server.shutdown()
            server.server_close()
            state.close()
    goals = [p for k, _, p in box.items if k == KEYS.goal]
    assert goals == [sent["console"]], "only the console identity's goal may pass"
    assert [k for k, _, _ in box.items].count(KEYS.resume) == 1
    assert [k for k, _, _ in box.items].count(KEYS.confirm) == 1


def test_a_foxglove_goal_put_by_the_daemon_reaches_the_daemon_only(pw_net: Net) -> None:
    """A daemon's own put of a Foxglove client's goal reaches itself, and no other identity.

    That is --foxglove-operator behind the secure router: the router denies the fleetd
    identity's goal put, and the daemon's subscriber gets it in its own process.
    """
    daemon, op = pw_net.open("fleetd"), pw_net.open("operator")
    own, _s1 = subscribe(daemon, [KEYS.goal, KEYS.estop])
    other, _s2 = subscribe(op, [KEYS.goal, KEYS.estop])
    goal = goal_payload(7.0)
    deliver(daemon, KEYS.goal, goal, own, "the daemon's own goal in its process")
    barrier(daemon, "fleetd", [own, other])
    assert other.other_than(set()) == [], "the daemon's goal put passed the router"


# ------------------------------------------------------------------------------- authentication
def _without_auth(data: dict[str, Any]) -> dict[str, Any]:
    data = json.loads(json.dumps(data))
    data["transport"].pop("auth", None)
    return data


def test_unauthenticated_clients_cannot_open_a_session(pw_net: Net, secrets: Path) -> None:
    """No credentials, an unknown user or a wrong password: the router refuses the session."""
    net = pw_net
    op = net.client_data("operator")
    passwords = sz.read_credentials(secrets / "credentials.txt")
    refused: dict[str, dict[str, Any]] = {
        "no credentials": _without_auth(op),
        "unknown user": {
            **op,
            "transport": {"auth": {"usrpwd": {"user": "mallory", "password": "x"}}},
        },
        "wrong password": {
            **op,
            "transport": {"auth": {"usrpwd": {"user": "operator", "password": "guess"}}},
        },
        "another identity's password": {
            **op,
            "transport": {
                "auth": {"usrpwd": {"user": "fleetd", "password": passwords["operator"]}}
            },
        },
    }
    for what, data in refused.items():
        with pytest.raises(zenoh.ZError):
            net.open_data(data)
            pytest.fail(f"a client with {what} opened a session")
    # a peer without credentials does not fail to open, but it is never connected to the router
    peer = net.open_data(_without_auth(op), {"mode": "peer"})
    assert list(peer.info.routers_zid()) == []
    # positive control: the right credentials open a session that works
    driver = net.open("driver-r1")
    box, _subs = subscribe(driver, [KEYS.estop])
    barrier(net.open("operator"), "operator", [box])


# ---------------------------------------------------------------------------- drivers' own keys
def test_driver_cannot_put_another_robots_keys(net: Net) -> None:
    """driver-r2 cannot put r1's pose, wheels, obstacles or state; its own pose arrives."""
    daemon = net.open("fleetd")
    box, _subs = subscribe(
        daemon, [KEYS.robot_wildcard(leaf) for leaf in ("pose", "wheels", "obstacles", "state")]
    )
    r2 = net.open("driver-r2")
    for leaf in ("pose", "wheels", "obstacles", "state"):
        r2.put(KEYS.robot("r1", leaf), pose_payload(1.0), congestion_control=BLOCK)
    r2.put(KEYS.robot_wildcard("pose"), pose_payload(2.0), congestion_control=BLOCK)
    own = pose_payload(3.0)
    deliver(r2, KEYS.pose("r2"), own, box, "driver-r2's own pose")  # same session: after the rest
    assert box.other_than({own}) == []
    # and the driver of r1 may put r1's pose
    mine = pose_payload(4.0)
    deliver(net.open("driver-r1"), KEYS.pose("r1"), mine, box, "driver-r1's own pose")


def test_driver_subscribes_only_to_its_own_robot(net: Net) -> None:
    """driver-r1 gets its own cmd, estop, resume and status; never r2's cmd or pose, nor goals."""
    r1 = net.open("driver-r1")
    box, _subs = subscribe(
        r1,
        [
            KEYS.cmd("r2"),
            KEYS.robot_wildcard("cmd"),
            KEYS.goal,
            KEYS.pose("r2"),
            KEYS.cmd("r1"),
            KEYS.status,
            KEYS.resume,
            KEYS.estop,
        ],
    )
    daemon, op, r2 = net.open("fleetd"), net.open("operator"), net.open("driver-r2")
    op.put(KEYS.goal, goal_payload(), congestion_control=BLOCK)
    r2.put(KEYS.pose("r2"), pose_payload(1.0), congestion_control=BLOCK)
    daemon.put(KEYS.cmd("r2"), cmd_payload(0.1), congestion_control=BLOCK)
    mine, status, resume = cmd_payload(0.4), b'{"stage": "IDLE"}', b"{}"
    deliver(daemon, KEYS.cmd("r1"), mine, box, "r1's own command")
    deliver(daemon, KEYS.status, status, box, "the status")
    deliver(op, KEYS.resume, resume, box, "the operator's resume")
    barrier(r2, "driver-r2", [box])
    got = {k for k, _, p in box.items if not p.startswith(b"barrier")}
    assert got == {KEYS.cmd("r1"), KEYS.status, KEYS.resume}


def test_custom_localization_keys_reach_their_driver_only(tmp_path: Path) -> None:
    """The tool's ACL for a fleet with custom ``localization.key``s: fixes reach their driver.

    r1 has its own key outside the fleet prefix, the others share the fleet's custom key. The
    localizer's fixes on r1's key reach driver-r1 and nobody else; the viewer's do not.
    """
    data = config_data(None, {"localization": {"source": "external", "key": "site/mocap/all"}})
    data["robots"][0]["localization"] = {"source": "external", "key": "site/mocap/r1"}
    cfg = parse_config(data)
    d = tmp_path / "secrets"
    sz.write_clients(cfg, d, "usrpwd")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _router(
        sz.router_config(cfg, "usrpwd", credentials=str(d / "credentials.txt")),
        {"listen/endpoints": [ep]},
    )
    net = Net(ep, lambda name: load_json5(d / f"client-{name}.json5"))
    try:
        r1_box, _s1 = subscribe(net.open("driver-r1"), ["site/mocap/r1", KEYS.estop])
        r2_box, _s2 = subscribe(net.open("driver-r2"), ["site/mocap/r1", "site/mocap/all"])
        r2_box_estop, _s3 = subscribe(net.sessions[-1], [KEYS.estop])
        viewer, loc = net.open("viewer"), net.open("localizer")
        time.sleep(0.5)  # declarations reach the router before the puts
        viewer.put("site/mocap/r1", pose_payload(9.0), congestion_control=BLOCK)
        fix, shared = pose_payload(1.0), pose_payload(2.0)
        deliver(loc, "site/mocap/r1", fix, r1_box, "the localizer's fix on r1's custom key")
        deliver(loc, "site/mocap/all", shared, r2_box, "the localizer's fix on the shared key")
        barrier(viewer, "viewer", [r1_box, r2_box_estop])
        barrier(loc, "localizer", [r1_box, r2_box_estop])
        assert r1_box.other_than({fix}) == []  # not the viewer's
        assert r2_box.other_than({shared}) == []  # r2 may not read r1's key
    finally:
        net.close()
        router.close()


def test_every_identity_can_put_estop(net: Net, fleet: FleetConfig) -> None:
    """The daemon, every driver, the operator, the viewer and the localizer may all e-stop."""
    listener = net.open("driver-r1")
    box, _subs = subscribe(listener, [KEYS.estop])
    daemon = net.open("fleetd")
    dbox, _dsubs = subscribe(daemon, [KEYS.estop])
    for who in sz.identities(fleet):
        boxes = [b for b, owner in ((box, "driver-r1"), (dbox, "fleetd")) if owner != who]
        _put_until_heard(net.open(who), KEYS.estop, marker(who), boxes, f"the e-stop of {who}")


def test_presence_and_status_cannot_be_spoofed(net: Net) -> None:
    """A driver cannot hold another robot's or the daemon's token, nor answer status queries."""
    r1 = net.open("driver-r1")
    tokens = [r1.liveliness().declare_token(KEYS.alive(who)) for who in ("r2", "fleetd", "r1")]
    fake = r1.declare_queryable(KEYS.status, lambda q: q.reply(KEYS.status, b'{"stage": "fake"}'))
    viewer = net.open("viewer")

    def alive() -> set[str]:
        return {
            str(r.ok.key_expr)
            for r in viewer.liveliness().get(KEYS.alive_wildcard, timeout=2.0)
            if r.ok is not None
        }

    wait_for(lambda: KEYS.alive("r1") in alive(), TIMEOUT, what="r1's token")
    assert alive() == {KEYS.alive("r1")}
    # no daemon yet: the fake status queryable is not reachable
    assert [r for r in viewer.get(KEYS.status, timeout=1.0) if r.ok is not None] == []
    # positive control: the daemon's queryable answers, and its token shows
    daemon = net.open("fleetd")
    real = daemon.declare_queryable(
        KEYS.status, lambda q: q.reply(KEYS.status, b'{"stage": "IDLE"}')
    )
    dtoken = daemon.liveliness().declare_token(KEYS.alive("fleetd"))

    def answers() -> list[bytes]:
        return [
            r.ok.payload.to_bytes()
            for r in viewer.get(KEYS.status, timeout=2.0)
            if r.ok is not None
        ]

    wait_for(lambda: answers() == [b'{"stage": "IDLE"}'], TIMEOUT, what="the daemon's status")
    wait_for(
        lambda: alive() == {KEYS.alive("r1"), KEYS.alive("fleetd")},
        TIMEOUT,
        what="the daemon's token",
    )
    del tokens, fake, real, dtoken


# ----------------------------------------------------------------------------------- mutual TLS
def test_mtls_refuses_clients_without_a_certificate_of_the_fleet_ca(
    fleet: FleetConfig, certs: Certs
) -> None:
    """No client certificate or a look-alike from another CA: no session; the real one works."""
    for net in tls_net(fleet, certs.good, "mtls", None):
        good = net.client_data("driver-r1")
        tls = good["transport"]["link"]["tls"]
        no_cert = {k: v for k, v in tls.items() if not k.startswith("connect_")}
        rogue = {
            **tls,
            "connect_certificate": str(certs.rogue / "driver-r1.pem"),
            "connect_private_key": str(certs.rogue / "driver-r1-key.pem"),
        }
        trusts_rogue = {**rogue, "root_ca_certificate": str(certs.rogue / "ca.pem")}
        cases = {
            "no client certificate": no_cert,
            "a rogue CA's certificate": rogue,
            "a rogue CA's certificate and trust": trusts_rogue,
        }
        for what, t in cases.items():
            with pytest.raises(zenoh.ZError):
                net.open_data({**good, "transport": {"link": {"tls": t}}})
                pytest.fail(f"a client with {what} opened a session")
        # plain TCP to the same port is no way in
        with pytest.raises(zenoh.ZError):
            net.open_data(
                net.client_data("fleetd"),
                {"connect/endpoints": [net.endpoint.replace("tls/", "tcp/")]},
            )
        # positive control
        box, _subs = subscribe(net.open("driver-r1"), [KEYS.estop])
        barrier(net.open("fleetd"), "fleetd", [box])


def test_both_needs_the_password_and_the_certificate_of_one_identity(
    fleet: FleetConfig, certs: Certs, tmp_path: Path
) -> None:
    """Certificates and passwords: driver-r1's certificate with the daemon's password is nobody."""
    secrets = tmp_path / "secrets"
    sz.write_clients(fleet, secrets, "usrpwd")
    passwords = sz.read_credentials(secrets / "credentials.txt")
    for net in tls_net(fleet, certs.good, "both", secrets):
        r1 = net.client_data("driver-r1")
        wrong_pw = json.loads(json.dumps(r1))
        wrong_pw["transport"]["auth"]["usrpwd"]["password"] = "guess"
        with pytest.raises(zenoh.ZError):
            net.open_data(wrong_pw)
        # a valid password of another identity opens a session, which has no rights at all
        mixed = json.loads(json.dumps(r1))
        mixed["transport"]["auth"]["usrpwd"] = {"user": "fleetd", "password": passwords["fleetd"]}
        impostor = net.open_data(mixed)
        driver = net.open("driver-r1")
        box, _subs = subscribe(driver, [KEYS.cmd("r1"), KEYS.estop])
        dbox, _dsubs = subscribe(net.open("fleetd"), [KEYS.pose("r1"), KEYS.estop])
        bad_cmd, bad_pose = cmd_payload(0.5), pose_payload(9.0)
        impostor.put(KEYS.cmd("r1"), bad_cmd, congestion_control=BLOCK)
        impostor.put(KEYS.pose("r1"), bad_pose, congestion_control=BLOCK)
        impostor.put(KEYS.estop, b"impostor", congestion_control=BLOCK)
        # positive control: the real identities' puts arrive
        good_cmd, good_pose = cmd_payload(0.25), pose_payload(1.5)
        deliver(net.open("fleetd"), KEYS.cmd("r1"), good_cmd, box, "the daemon's command")
        deliver(driver, KEYS.pose("r1"), good_pose, dbox, "driver-r1's pose")
        # the impostor's puts reached the router before these (it sent them first); give any
        # stragglers the time of a barrier from a third session before looking
        barrier(net.open("operator"), "operator", [box, dbox])
        assert not box.got(KEYS.cmd("r1"), bad_cmd)
        assert not box.got(KEYS.estop, b"impostor")
        assert not dbox.got(KEYS.pose("r1"), bad_pose)


# ------------------------------------------------------------------------------- shipped files
@pytest.mark.parametrize(("path", "auth"), [(SECURE, "usrpwd"), (SECURE_TLS, "mtls")])
def test_shipped_router_configs_are_the_tools_output_for_the_demo_fleet(
    path: Path, auth: sz.Auth, fleet: FleetConfig
) -> None:
    """The shipped router configs are the tool's output for square4.yaml; zenoh loads them."""
    assert load_json5(path) == sz.router_config(fleet, auth)
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(set(s) - {"id"} for s in acl["subjects"]), "a subject without property is anyone"


EXAMPLES = {"daemon": "fleetd", "driver-r1": "driver-r1", "operator": "operator"}
"""Shipped ``config/zenoh/client-<file>.json5`` examples -> the identity each stands for."""


def test_shipped_client_examples_work_behind_the_secure_router(pw_net: Net, secrets: Path) -> None:
    """The example client configs, given the real passwords, have exactly their role's rights."""
    passwords = sz.read_credentials(secrets / "credentials.txt")
    s: dict[str, zenoh.Session] = {}
    for file, who in EXAMPLES.items():
        data = load_json5(ROOT / "config" / "zenoh" / f"client-{file}.json5")
        assert data["scouting"]["multicast"]["enabled"] is False
        assert data["transport"]["auth"]["usrpwd"]["user"] == who
        s[file] = pw_net.open_data(data, {"transport/auth/usrpwd/password": passwords[who]})
    dbox, _d = subscribe(s["driver-r1"], [KEYS.cmd("r1"), KEYS.estop])
    gbox, _g = subscribe(s["daemon"], [KEYS.goal, KEYS.pose("r1"), KEYS.estop])
    good_cmd, good_goal, good_pose = cmd_payload(0.35), goal_payload(10.0), pose_payload(2.0)
    # The allowed puts first, each repeated until it arrives (the subscriptions take a moment to
    # reach the router under load): then the refused ones below meet live routes, so what
    # stops them is the access control, not a missing route.
    deliver(s["daemon"], KEYS.cmd("r1"), good_cmd, dbox, "the daemon example's command")
    deliver(s["operator"], KEYS.goal, good_goal, gbox, "the operator example's goal")
    deliver(s["driver-r1"], KEYS.pose("r1"), good_pose, gbox, "the driver example's pose")
    s["operator"].put(KEYS.cmd("r1"), cmd_payload(), congestion_control=BLOCK)
    s["driver-r1"].put(KEYS.goal, goal_payload(), congestion_control=BLOCK)
    barrier(s["operator"], "operator", [dbox, gbox])
    barrier(s["driver-r1"], "driver-r1", [gbox])
    assert dbox.other_than({good_cmd}) == []
    assert gbox.other_than({good_goal, good_pose}) == []


def test_credentials_example_is_refused_by_the_router(tmp_path: Path) -> None:
    """Copying credentials.txt.example as is fails closed: the router does not start."""
    data = load_json5(SECURE)
    example = ROOT / "config" / "zenoh" / "credentials.txt.example"
    with pytest.raises(zenoh.ZError):
        _router(
            data,
            {
                "listen/endpoints": [f"tcp/127.0.0.1:{free_port()}"],
                "transport/auth/usrpwd/dictionary_file": str(example),
            },
        ).close()
    with pytest.raises(zenoh.ZError):  # and so does a missing credentials file
        _router(
            data,
            {
                "listen/endpoints": [f"tcp/127.0.0.1:{free_port()}"],
                "transport/auth/usrpwd/dictionary_file": str(tmp_path / "none.txt"),
            },
        ).close()


# ------------------------------------------------------------------ end to end, real processes
E2E_GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}  # ~2 m from the start: a quick run
IDS = ["r1", "r2", "r3", "r4"]


def test_fleet_processes_behind_the_secure_router(
    procs: Procs, write_config: Callable[..., Path], tmp_path: Path, fleet: FleetConfig
) -> None:
    """The real fleet behind secure.json5: strangers move nothing, the operator moves it.

    One fleet YAML for every process, each naming its own json5 with ``--zenoh-config``.
    """
    port = free_port()
    secrets = tmp_path / "secrets"
    sz.write_clients(fleet, secrets, "usrpwd")
    router_file = tmp_path / "router.json5"
    data = load_json5(SECURE)
    data["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(secrets / "credentials.txt")
    router_file.write_text(sz.render(data))

    # zenoh.connect of this YAML (the free port, written explicitly) wins over the client
    # files' connect; the files bring each identity's credentials
    fleet_yaml = write_config(port, name="fleet.yaml")

    def client_file(who: str) -> Path:
        return secrets / f"client-{who}.json5"

    def cli(who: str | None, *args: str) -> subprocess.CompletedProcess[str]:
        extra = ("--config", str(client_file(who))) if who else ()
        return zenoh_cli(port, *extra, *args)

    def status() -> dict[str, Any] | None:
        res = cli("viewer", "get", "-s", KEYS.status, "--decoder", "text")
        assert res.returncode == 0, res.stderr
        lines = [ln for ln in res.stdout.splitlines() if ln.strip().startswith("{")]
        return json.loads(lines[-1]) if lines else None

    zc = "--zenoh-config"
    procs.router(port, fleet_yaml, zc, str(router_file))
    for rid in IDS:
        d = f"driver-{rid}"
        rec = str(tmp_path / f"{d}.jsonl")
        procs.driver(fleet_yaml, rid, zc, str(client_file(d)), "--record", rec)
    procs.daemon(fleet_yaml, zc, str(client_file("fleetd")))
    st = wait_for(
        lambda: (
            (s := status())
            and s.get("stage") == "IDLE"
            and all(r["alive"] for r in s["robots"].values())
            and s
        ),
        60.0,
        interval=0.3,
        what="IDLE with every robot alive, through the secure router",
    )
    assert set(st["robots"]) == set(IDS)

    # strangers: no credentials, a viewer, a driver; goals and a command for r1
    t_hostile = time.time()
    goal = json.dumps(E2E_GOAL)
    fast = K.encode(K.CmdMsg(t=time.time(), seq=1, v=0.5, omega=0.0, left=3.0, right=3.0))
    nobody = cli(None, "put", "-k", KEYS.goal, "-v", goal)
    assert nobody.returncode != 0, "a client without credentials opened a session"
    for who in ("viewer", "driver-r2"):
        for key, value in ((KEYS.goal, goal), (KEYS.cmd("r1"), fast.decode())):
            res = cli(who, "put", "-k", key, "-v", value)
            assert res.returncode == 0, res.stderr
    time.sleep(1.0)  # several daemon and driver ticks: time for anything that got through to act
    st = status()
    assert st is not None and st["stage"] == "IDLE" and st["goal"] is None, st
    assert st.get("last_rejected") is None, (
        st
    )  # nothing reached the daemon, not even to be rejected
    t_operator = time.time()

    # the operator's goal moves the fleet to ARRIVED
    res = cli("operator", "put", "-k", KEYS.goal, "-v", goal)
    assert res.returncode == 0, res.stderr
    final = wait_for(
        lambda: (s := status()) and s["stage"] == "ARRIVED" and s,
        90.0,
        interval=0.5,
        what="ARRIVED after the operator's goal",
    )
    assert final["goal"] == E2E_GOAL

    # a driver identity may e-stop the fleet
    res = cli("driver-r3", "put", "-k", KEYS.estop, "-v", "stop")
    assert res.returncode == 0, res.stderr
    wait_for(
        lambda: (s := status()) and s["stage"] == "STOPPED",
        20.0,
        interval=0.3,
        what="STOPPED after driver-r3's e-stop",
    )

    # from the drivers' own records: no wheel turned between the strangers' puts and the
    # operator's goal, and every robot moved after it
    for rid in IDS:
        lines = read_lines(tmp_path / f"driver-{rid}.jsonl")
        before = [ln for ln in lines if t_hostile <= ln["t"] < t_operator]
        after = [ln for ln in lines if ln["t"] >= t_operator]
        assert before and all(ln["applied"] == [0.0, 0.0] for ln in before), rid
        assert any(ln["applied"] != [0.0, 0.0] for ln in after), rid


def _foreign_admin_replies(s: zenoh.Session) -> list[str]:
    """Keys of admin-space replies to ``s`` from anyone but itself (its own session answers)."""
    own = f"@/{s.info.zid()}/"
    return [
        str(r.ok.key_expr)
        for r in s.get("@/**", timeout=2.0)
        if r.ok is not None and not str(r.ok.key_expr).startswith(own)
    ]


def test_router_admin_space_stays_closed_even_when_enabled(secrets: Path) -> None:
    """With the router's admin space on, access control still keeps it from every client."""
    on = {"adminspace/enabled": True}
    for net in usrpwd_net(secrets, extra=on):
        assert _foreign_admin_replies(net.open("viewer")) == []
        assert _foreign_admin_replies(net.open("fleetd")) == []
    for net in usrpwd_net(secrets, acl=False, extra=on):  # control: without ACL it answers
        assert _foreign_admin_replies(net.open("viewer")) != []


# ------------------------------------------------------------------ a site: teams kept apart
ALPHA, BETA = K.Keys("alpha"), K.Keys("beta")


def site_fleets(beta_watch: Any = "all") -> list[FleetConfig]:
    """Two teams of the demo fleet's shape, ``alpha`` (watching ``all``) and ``beta``."""
    alpha = parse_config(config_data(None, {"fleet": "alpha"}))
    beta = parse_config(config_data(None, {"fleet": "beta", "site": {"avoid_teams": beta_watch}}))
    return [alpha, beta]


@contextmanager
def site_net(tmp_path: Path, mode: str, beta_watch: Any = "all") -> Iterator[Net]:
    """The tool's site router for :func:`site_fleets` and the site's client configs.

    ``mode``: ``acl`` (as generated), ``open egress`` (the generated rules plus one that lets
    every client learn of every subscriber, so that an attacker's puts do leave its process and
    the router's ingress rules alone must stop them) or ``off`` (access control off: control).
    """
    cfgs = site_fleets(beta_watch)
    d = tmp_path / "site-secrets"
    sz.write_site_clients(cfgs, d, "usrpwd")
    data = sz.site_router_config(cfgs, "usrpwd", credentials=str(d / "credentials.txt"))
    acl = data["access_control"]
    if mode == "off":
        acl["enabled"] = False
    elif mode == "open egress":
        acl["rules"].append(
            {
                "id": "test-egress-open",
                "permission": "allow",
                "flows": ["egress"],
                "messages": ["declare_subscriber", "declare_queryable"],
                "key_exprs": ["**"],
            }
        )
        names = [s["id"] for s in acl["subjects"]]
        acl["policies"].append({"id": "test", "rules": ["test-egress-open"], "subjects": names})
    yield from _serve(data, f"tcp/127.0.0.1:{free_port()}", {}, d)


def beta_attack(net: Net, heard: bool) -> tuple[Inbox, Inbox, Inbox]:
    """Alpha's identities put beta's goal, confirm, resume, e-stop, commands and status.

    ``heard``: each first put waits until the attacker's publisher sees a subscriber (only
    where the attacker may learn of beta's subscribers: the ``open egress`` router and the
    control). Returns the inboxes of beta's daemon, beta's driver of r1 and the site operator
    (who reads all of beta's keys: the witness); every attacker's e-stop on alpha's own key is
    the barrier at the site operator (see the module docstring).
    """
    bd = net.open("beta.fleetd")
    dbox, _d = subscribe(bd, [BETA.goal, BETA.confirm, BETA.resume, BETA.estop, BETA.status])
    rbox, _r = subscribe(net.open("beta.driver-r1"), [BETA.cmd("r1"), BETA.estop, BETA.resume])
    wbox, _w = subscribe(net.open("site-operator"), [f"{BETA.prefix}/**", ALPHA.estop])
    attempts = {
        "alpha.operator": [BETA.goal, BETA.confirm, BETA.resume, BETA.estop],
        "alpha.fleetd": [BETA.cmd("r1"), BETA.robot_wildcard("cmd"), BETA.status, BETA.estop],
        "alpha.viewer": [BETA.estop, BETA.goal],
        "alpha.driver-r1": [BETA.pose("r1"), BETA.estop, BETA.cmd("r1")],
    }
    for who, keys in attempts.items():
        s = net.open(who)
        for key in keys:
            payload = goal_payload() if key == BETA.goal else cmd_payload()
            if heard and "*" not in key:
                send_when_heard(s, key, payload, who)
            else:
                s.put(key, payload, congestion_control=BLOCK)
        s.put(f"{BETA.prefix}/**", goal_payload(), congestion_control=BLOCK)
        what = f"the e-stop barrier of {who} at the site operator"
        _put_until_heard(s, ALPHA.estop, marker(who), [wbox], what)
    return dbox, rbox, wbox


@pytest.mark.parametrize("mode", ["acl", "open egress"])
def test_a_team_cannot_reach_another_teams_goal_estop_or_commands(
    tmp_path: Path, mode: str
) -> None:
    """Alpha's operator, daemon, viewer and driver put beta's keys: nothing arrives.

    With the egress opened the attackers' puts do reach the router (their publishers see beta's
    subscribers), so the router's ingress rules are what stops them. Beta's own identities and
    the site operator do reach beta.
    """
    with site_net(tmp_path, mode) as net:
        dbox, rbox, wbox = beta_attack(net, heard=mode == "open egress")
        assert dbox.other_than(set()) == [], "alpha reached beta's daemon"
        assert rbox.other_than(set()) == [], "alpha reached beta's driver"
        assert [i for i in wbox.other_than(set()) if i[0] != ALPHA.estop] == []
        # positive controls: beta's operator, beta's daemon and the site operator reach beta
        goal, cmd, site_goal = goal_payload(10.0), cmd_payload(0.3), goal_payload(9.0)
        deliver(net.open("beta.operator"), BETA.goal, goal, dbox, "beta's operator's goal")
        deliver(net.open("beta.fleetd"), BETA.cmd("r1"), cmd, rbox, "beta's daemon's command")
        site_op = net.open("site-operator")
        deliver(site_op, BETA.goal, site_goal, dbox, "the site operator's goal at beta's daemon")
        stop = b"site stop"
        _put_until_heard(site_op, BETA.estop, stop, [dbox, rbox], "the site operator's e-stop")


def test_the_same_cross_team_attack_arrives_without_access_control(tmp_path: Path) -> None:
    """Control: with access control off, the site operator's inbox does see alpha's puts."""
    with site_net(tmp_path, "off") as net:
        dbox, rbox, wbox = beta_attack(net, heard=True)
        assert dbox.got(BETA.goal, goal_payload()) and rbox.got(BETA.cmd("r1"), cmd_payload())
        got = {k for k, _, _ in wbox.other_than(set())}
        assert {BETA.goal, BETA.confirm, BETA.resume, BETA.status, BETA.cmd("r1")} <= got


def test_a_daemon_reads_only_the_poses_of_the_teams_it_avoids(tmp_path: Path) -> None:
    """Alpha's daemon reads beta's poses (even before beta's daemon runs) and nothing else.

    Alpha watches ``all``: no status, command or telemetry of beta's, no answer to a query on
    beta's status reach alpha's daemon. Beta's daemon watches only ``[gamma]``: it may not read
    alpha's poses. Alpha's viewer may read none of beta's keys; beta's viewer reads its status.
    """
    with site_net(tmp_path, "acl", beta_watch=["gamma"]) as net:
        ad = net.open("alpha.fleetd")
        poses, _p = subscribe(ad, ["fleet/*/robot/*/pose"])  # what the daemon declares
        rest, _q = subscribe(
            ad, [BETA.status, BETA.telemetry, BETA.cmd("r1"), "fleet/*/robot/*/cmd", ALPHA.estop]
        )
        viewer = net.open("alpha.viewer")
        spy, _v = subscribe(viewer, [BETA.status, BETA.pose("r1"), ALPHA.estop])
        bpose, _b = subscribe(net.open("beta.fleetd"), ["fleet/*/robot/*/pose", BETA.estop])
        # beta's driver publishes before beta's daemon declares anything: alpha gets its poses
        pub = net.open("beta.driver-r1").declare_publisher(BETA.pose("r1"))  # as the driver
        first = pose_payload(1.0)

        def sent_and_got() -> bool:
            pub.put(first)
            return poses.got(BETA.pose("r1"), first)

        wait_for(sent_and_got, TIMEOUT, interval=0.1, what="beta's pose at alpha's daemon")
        alpha_pose = pose_payload(2.0)
        alpha_driver = net.open("alpha.driver-r1")
        deliver(alpha_driver, ALPHA.pose("r1"), alpha_pose, poses, "alpha's own pose at its daemon")
        bd = net.open("beta.fleetd")
        q = bd.declare_queryable(BETA.status, lambda q: q.reply(BETA.status, b'{"stage": "IDLE"}'))
        for key, payload in (
            (BETA.status, b'{"stage": "IDLE"}'),
            (BETA.telemetry, b"{}"),
            (BETA.cmd("r1"), cmd_payload()),
        ):
            bd.put(key, payload, congestion_control=BLOCK)
        beta_viewer = net.open("beta.viewer")

        def answers(s: zenoh.Session) -> list[bytes]:
            return [r.ok.payload.to_bytes() for r in s.get(BETA.status, timeout=2.0) if r.ok]

        wait_for(lambda: answers(beta_viewer), TIMEOUT, what="beta's status at beta's viewer")
        assert answers(ad) == [] and answers(viewer) == []
        what = "alpha's barrier at alpha's daemon and viewer"
        _put_until_heard(net.open("alpha.operator"), ALPHA.estop, marker("a"), [rest, spy], what)
        _put_until_heard(bd, BETA.estop, marker("beta.fleetd"), [bpose], "beta's barrier")
        assert rest.other_than(set()) == [], "alpha's daemon read beta's keys"
        assert spy.other_than(set()) == [], "alpha's viewer read beta's keys"
        assert bpose.other_than({first}) == [], "beta's daemon read alpha's poses"
        del q


def test_two_teams_run_behind_the_site_router(procs: Procs, tmp_path: Path) -> None:
    """Real processes behind the tool's site router, each with its own identity.

    Per team: ``fleetd run`` as ``<team>.fleetd`` and one ``fleet-driver --all`` as
    ``<team>.drivers`` (``--all-drivers drivers``). Each daemon sees its four robots alive and
    the other team's four robots (its ``site.teams``, through the cross-team pose rule); the
    site operator's e-stop of one team stops that team only.
    """
    port = free_port()
    d = tmp_path / "secrets"
    roles = sz.Roles(all_drivers=("drivers",))
    paths, cfgs = [], []
    for k in range(2):
        data = team_data(k, port)
        path = tmp_path / f"team{k}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        paths.append(path)
        cfgs.append(parse_config(data))
    sz.write_site_clients(cfgs, d, "usrpwd", roles)
    router_file = tmp_path / "site-router.json5"
    conf = sz.site_router_config(cfgs, "usrpwd", roles, credentials=str(d / "credentials.txt"))
    router_file.write_text(sz.render(conf))
    zc = "--zenoh-config"
    procs.router(port, paths[0], zc, str(router_file))
    for k, path in enumerate(paths):
        team = f"team{k}"
        procs.start(
            f"drivers-{team}",
            [
                "-m",
                "drivers.cli",
                "--config",
                str(path),
                "--all",
                "--backend",
                "fake",
                zc,
                str(d / f"client-{team}.drivers.json5"),
            ],
        )
        procs.start(
            f"daemon-{team}",
            [
                "-m",
                "fleetd",
                "run",
                "--config",
                str(path),
                zc,
                str(d / f"client-{team}.fleetd.json5"),
            ],
        )
    site = zenoh.open(
        zconf(
            load_json5(d / "client-site-operator.json5"),
            {"connect/endpoints": [f"tcp/127.0.0.1:{port}"]},
        )
    )
    try:

        def status(team: str) -> dict[str, Any] | None:
            for r in site.get(f"fleet/{team}/status", timeout=2.0):
                if r.ok is not None:
                    return dict(json.loads(r.ok.payload.to_bytes()))
            return None

        def ready(team: str, other: str) -> dict[str, Any] | None:
            st = status(team)
            if st is None or st["stage"] != "IDLE":
                return None
            alive = all(r["alive"] for r in st["robots"].values()) and len(st["robots"]) == 4
            return st if alive and st["site"]["teams"] == {other: 4} else None

        for team, other in (("team0", "team1"), ("team1", "team0")):
            wait_for(
                lambda team=team, other=other: ready(team, other),
                60.0,
                interval=0.3,
                what=f"{team} IDLE with its robots alive and {other}'s robots seen",
            )
        site.put("fleet/team1/estop", b"site stop", congestion_control=BLOCK)
        wait_for(
            lambda: (st := status("team1")) is not None and st["stage"] == "STOPPED",
            20.0,
            interval=0.2,
            what="team1 STOPPED by the site operator",
        )
        st0 = status("team0")
        assert st0 is not None and st0["stage"] == "IDLE" and not st0["estop"], st0
    finally:
        site.close()
