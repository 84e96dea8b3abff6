"""Garbage and hostile payloads on every key the daemon or a driver listens to; bad goals.

One fleet of real processes on loopback for the module (router, daemon, the four fake drivers
in one ``fleet-driver --all`` process, a record per robot). Hostile payloads come from hypothesis
(a bounded number of examples) and from a fixed grid that hits every key with every kind of
fault once; bad goals go through the real ``zenoh`` CLI. What the robots did is read from the
fake drivers' own records.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleetd.errors import MessageError
from fleetd.runtime import keys as K
from tests.conftest import examples, wait_for, zenoh_cli
from tests.faults.conftest import RUN_S, Fleet, is_zero

UNKNOWN_IDS = ["r9", "ghost", "R1", "r1x", "fleetd", "r_0"]
"""Robot ids that are not in the fleet (valid key chunks)."""
LONG_GOAL = {"x": 12.0, "y": -4.0, "theta_deg": 90.0}
"""The demo's goal: far enough that the fleet is still moving while a test pokes at it."""
MOVING = ("S1", "S2")
STATE_FIELDS = ("cmd_invalid", "cmd_stale", "cmd_future", "cmd_ignored")
"""Driver counters this module makes rise."""


# ---------------------------------------------------------------------- payloads
RAW = "\u0000RAW\u0000"
"""Placeholder for a raw JSON token (NaN, Infinity, 1e999) spliced into the encoded text."""


def dumps(obj: Any, raw: str | None = None) -> bytes:
    """JSON-encode ``obj``; the string :data:`RAW` becomes the raw token ``raw``."""
    text = json.dumps(obj, separators=(",", ":"))
    if raw is not None:
        text = text.replace(json.dumps(RAW), raw)
    return text.encode()


def template(leaf: str, now: float, where: tuple[float, float, float]) -> dict[str, Any]:
    """A message of ``leaf`` that would be accepted (stamped ``now`` [s], at pose ``where``).

    For ``cmd`` it is a command that would move the robot: every mutation below must stop that.
    """
    x, y, th = where
    if leaf == "pose":
        return {"t": now, "seq": 10**6, "x": x, "y": y, "theta": th}
    if leaf == "wheels":
        return {"t": now, "seq": 10**6, "left": 0.0, "right": 0.0}
    if leaf == "obstacles":
        return {"t": now, "seq": 10**6, "points": [[7.0, 0.9]]}
    if leaf == "cmd":
        return {"t": now, "seq": 10**6, "v": 0.5, "omega": 0.2, "left": 3.0, "right": 3.0}
    if leaf == "state":
        return {"t": now, "seq": 10**6, "backend": "fake", "deadman": False, "estopped": False,
                "localization_stale": False, "counters": {}}
    if leaf == "goal":
        return {"x": 5.0, "y": -3.0, "theta_deg": 0.0}
    raise AssertionError(leaf)


REQUIRED = {
    "pose": ["t", "seq", "x", "y", "theta"],
    "wheels": ["t", "seq", "left", "right"],
    "obstacles": ["t", "seq", "points"],
    "cmd": ["t", "seq", "v", "omega", "left", "right"],
    "state": ["t", "seq", "backend"],
    "goal": ["x", "y"],
}
"""Required fields per message kind (the goal's pose needs both ``x`` and ``y``)."""
NUMBERS = {k: [f for f in v if f not in ("points", "backend")] for k, v in REQUIRED.items()}
"""The numeric required fields."""
TYPED = {k: [f for f in v if f != "backend"] for k, v in REQUIRED.items()}
"""Required fields that no value of :data:`wrong_values` can satisfy (a text is a backend name)."""
DRIVER_LEAVES = ("pose", "wheels", "obstacles", "state", "cmd")
"""The per-robot keys the daemon (``pose``, ``wheels``, ``obstacles``, ``state``) or a driver
(``cmd``) listens to."""

wrong_values = st.one_of(
    st.none(),
    st.booleans(),
    st.text(alphabet="abcxyz _-", max_size=8),
    st.dictionaries(st.text(alphabet="abc", max_size=3), st.integers(), max_size=2),
    st.lists(st.text(alphabet="xy", min_size=1, max_size=3), min_size=1, max_size=3),
)
"""Values of a wrong type for any required field (never a number, never an empty list)."""
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)


@dataclass(frozen=True)
class Fault:
    """One hostile payload, built at put time (its timestamps are relative to then)."""

    kind: str
    field: str = ""
    value: Any = None
    amount: float = 0.0

    def payload(self, leaf: str, now: float, where: tuple[float, float, float]) -> bytes | None:
        """The payload for a message of ``leaf`` (None: a delete)."""
        msg = template(leaf, now, where)
        if self.kind == "delete":
            return None
        if self.kind == "bytes":
            return bytes(self.value)
        if self.kind == "json":  # never a valid message: not an object, or an unknown field
            obj = self.value
            if isinstance(obj, dict):
                obj = {**obj, "zz_unknown": 1}
            return dumps(obj)
        if self.kind == "huge":
            return dumps({**msg, "pad": "x" * int(self.amount)})
        if self.kind == "deep":
            d = int(self.amount)
            return ("[" * d + "]" * d).encode() if self.field == "" else dumps(
                {**msg, self.field: RAW}, "[" * d + "1" + "]" * d
            )
        if self.kind == "nonfinite":
            return dumps({**msg, self.field: RAW}, str(self.value))
        if self.kind == "bigint":  # Python's int() refuses more than 4300 digits (ValueError)
            return dumps({**msg, self.field: RAW}, "9" * int(self.amount))
        if self.kind == "hugearray":  # a big array in place of any field, within the size limit
            return dumps({**msg, self.field: [0.5] * int(self.amount)})
        if self.kind == "wrong_type":
            return dumps({**msg, self.field: self.value})
        if self.kind == "missing":
            return dumps({k: v for k, v in msg.items() if k != self.field})
        if self.kind == "unknown_field":
            return dumps({**msg, "zz_" + str(self.value): 1})
        if self.kind == "negative_seq":
            return dumps({**msg, "seq": -1 - int(self.amount)})
        if self.kind == "backwards":
            return dumps({**msg, "t": now - self.amount})
        if self.kind == "future":
            return dumps({**msg, "t": now + self.amount})
        if self.kind == "jump":
            a = float(self.value)
            return dumps({**msg, "x": where[0] + self.amount * math.cos(a),
                          "y": where[1] + self.amount * math.sin(a)})
        raise AssertionError(self.kind)


def faults_for(leaf: str) -> st.SearchStrategy[Fault]:
    """Every fault that applies to a message of ``leaf`` (never a valid message)."""
    req, num = REQUIRED[leaf], NUMBERS[leaf]
    kinds: list[st.SearchStrategy[Fault]] = [
        st.builds(Fault, st.just("bytes"), value=st.binary(max_size=300)),
        st.builds(Fault, st.just("json"), value=json_values),
        st.builds(Fault, st.just("huge"), amount=st.integers(K.MAX_PAYLOAD_BYTES, 1_100_000)),
        st.builds(Fault, st.just("deep"), field=st.sampled_from(["", *req]),
                  amount=st.integers(50, 100_000)),
        st.builds(Fault, st.just("nonfinite"), field=st.sampled_from(num),
                  value=st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"])),
        st.builds(Fault, st.just("bigint"), field=st.sampled_from(num),
                  amount=st.integers(4301, 20_000)),
        st.builds(Fault, st.just("hugearray"), field=st.sampled_from(req),
                  amount=st.integers(K.MAX_POINTS + 1, 150_000)),
        st.builds(Fault, st.just("wrong_type"), field=st.sampled_from(TYPED[leaf]),
                  value=wrong_values),
        st.builds(Fault, st.just("missing"), field=st.sampled_from(req)),
        st.builds(Fault, st.just("unknown_field"), value=st.text(alphabet="abcdef", max_size=6)),
        st.builds(Fault, st.just("delete")),
    ]
    if leaf != "goal":
        kinds += [
            st.builds(Fault, st.just("negative_seq"), amount=st.integers(0, 10**9)),
            # older than cmd_timeout_ms and than any accepted sample; beyond the future tolerance
            st.builds(Fault, st.just("backwards"), amount=st.floats(1.0, 1e9)),
            st.builds(Fault, st.just("future"), amount=st.floats(0.25, 1e9)),
        ]
    if leaf == "pose":
        kinds.append(st.builds(Fault, st.just("jump"), value=st.floats(-math.pi, math.pi),
                               amount=st.floats(0.7, 1e6)))
    return st.one_of(kinds)


def grid(leaf: str) -> list[Fault]:
    """One fault of each kind for ``leaf`` (deterministic, so every counter is hit).

    The time-order and jump faults come first: they are checked against the last accepted
    sample, and ``watchdog.bad_samples_stale`` bad samples in a row reset that reference.
    """
    out: list[Fault] = []
    if leaf == "pose":
        out.append(Fault("jump", value=0.0, amount=2.0))
    if leaf != "goal":
        out += [Fault("backwards", amount=5.0), Fault("future", amount=5.0), Fault("negative_seq")]
    return [
        *out,
        Fault("bytes", value=b"\xff\xfe\x00garbage"),
        Fault("json", value=[1, 2, 3]),
        Fault("huge", amount=K.MAX_PAYLOAD_BYTES + 10),
        Fault("deep", amount=50_000),
        Fault("nonfinite", field=NUMBERS[leaf][-1], value="NaN"),
        Fault("bigint", field=NUMBERS[leaf][0], amount=5000),
        Fault("hugearray", field=REQUIRED[leaf][-1], amount=100_000),
        Fault("wrong_type", field=TYPED[leaf][-1], value="abc"),
        Fault("wrong_type", field=TYPED[leaf][0], value=True),
        Fault("missing", field=REQUIRED[leaf][-1]),
        Fault("unknown_field", value="extra"),
        Fault("delete"),
    ]


# ---------------------------------------------------------------------- the fleet side
class StateWatch:
    """The latest ``robot/<id>/state`` of every driver."""

    def __init__(self, fleet: Fleet) -> None:
        self.keys = fleet.keys
        self.latest: dict[str, K.DriverStateMsg] = {}
        assert fleet.session is not None
        self.sub = fleet.session.declare_subscriber(self.keys.robot_wildcard("state"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        rid = self.keys.robot_id_of(str(sample.key_expr))
        try:  # the test's own garbage on robot/<id>/state arrives here too
            msg = K.parse(K.DriverStateMsg, sample.payload.to_bytes())
        except MessageError:
            return
        if "ticks" in msg.counters:  # a real driver's state carries every counter
            self.latest[str(rid)] = msg

    def counters(self, rid: str) -> dict[str, int]:
        """The latest counters of robot ``rid``'s driver."""
        msg = self.latest.get(rid)
        return dict(msg.counters) if msg else {}

    def close(self) -> None:
        """Undeclare the subscriber."""
        self.sub.undeclare()


def dropped(status: dict[str, Any]) -> dict[str, int]:
    """Samples the daemon dropped, summed over the robots, per reason."""
    out: dict[str, int] = {}
    for r in status["robots"].values():
        for reason, n in r["dropped"].items():
            out[reason] = out.get(reason, 0) + n
    return out


def alive_and_answering(fleet: Fleet) -> dict[str, Any]:
    """Every process is alive and the daemon's status answers; returns the status."""
    assert all(fleet.alive().values()), f"a process died: {fleet.alive()}\n{fleet.logs()}"
    st_ = fleet.status(timeout=5.0)
    assert st_ is not None, "the daemon's status did not answer"
    return st_


@pytest.fixture(scope="module")
def watch(module_fleet: Fleet) -> Iterator[StateWatch]:
    """A :class:`StateWatch` on the module's fleet."""
    w = StateWatch(module_fleet)
    yield w
    w.close()


def back_to_idle(fleet: Fleet) -> dict[str, Any]:
    """Cancel any goal and wait for IDLE with every robot healthy."""
    fleet.put(fleet.keys.goal, b'{"cancel": true}')
    return fleet.wait_status(
        lambda s: s["stage"] == "IDLE" and all(r["healthy"] for r in s["robots"].values()),
        RUN_S,
        "IDLE with every robot healthy",
    )


def wait_moving(fleet: Fleet, after: float) -> None:
    """Wait until every robot's record shows turning wheels after wall time ``after`` [s]."""

    def moving() -> bool:
        return all(
            any(ln["t"] > after and not is_zero(ln["applied"]) for ln in fleet.driver_lines(r))
            for r in fleet.cfg.robot_ids()
        )

    fleet.wait_status(lambda s: s["stage"] in MOVING and moving(), RUN_S, "the fleet moving")


# ---------------------------------------------------------------------- tests
def test_hostile_payloads_on_every_key_never_crash_or_move_and_are_counted(
    module_fleet: Fleet, watch: StateWatch
) -> None:
    """Garbage on every listened key (grid + hypothesis) -> no crash, no motion, counters up."""
    fleet = module_fleet
    keys, ids = fleet.keys, fleet.cfg.robot_ids()
    session = fleet.session
    assert session is not None
    st0 = back_to_idle(fleet)
    t0 = time.time()
    where = {rid: tuple(st0["robots"][rid]["pose"]) for rid in ids}
    where = {rid: (p[0], p[1], math.radians(p[2])) for rid, p in where.items()}
    drop0 = dropped(st0)
    unknown0 = st0["dropped_unknown_robot"]["total"]
    rejected0 = st0["counters"]["rejected_goals"]
    wait_for(lambda: all(watch.counters(r) for r in ids), 10.0, what="every driver's state")
    state0 = {rid: watch.counters(rid) for rid in ids}

    def send(leaf: str, rid: str | None, fault: Fault) -> None:
        key = {
            "goal": keys.goal,
            "confirm": keys.confirm,
            "resume": keys.resume,
        }.get(leaf) or keys.robot(str(rid), leaf)
        base = rid if rid in where else ids[0]
        payload = fault.payload(leaf if leaf in REQUIRED else "goal", time.time(), where[base])
        if payload is None:
            session.delete(key)
        else:
            session.put(key, payload)

    def poke_other(kind: str, value: Any) -> None:
        if kind == "alive":  # a stranger's liveliness token, declared and dropped again
            tok = session.liveliness().declare_token(keys.alive(str(value)))
            tok.undeclare()
        elif kind == "query":  # the status queryable asked with a garbage payload
            list(session.get(keys.status, payload=bytes(value), timeout=2.0))

    # the grid: every key, every kind of fault, once
    for leaf in DRIVER_LEAVES:
        for rid in ids:
            time.sleep(0.05)  # a real sample from the driver in between (50 Hz)
            for fault in grid(leaf):
                send(leaf, rid, fault)
        for fault in grid(leaf):
            send(leaf, UNKNOWN_IDS[0], fault)
        send(leaf, UNKNOWN_IDS[1], Fault("json", value={}))  # a valid-looking id-less sample
    for fault in grid("goal"):
        send("goal", None, fault)
    for leaf in ("confirm", "resume"):  # any payload is valid here by design
        for fault in (Fault("bytes", value=b"\x00\xff"), Fault("huge", amount=2_000_000),
                      Fault("delete")):
            send(leaf, None, fault)
    poke_other("alive", "r1")
    poke_other("alive", "ghost")
    poke_other("query", b"\xff" * 64)
    alive_and_answering(fleet)

    # hypothesis: random faults on random keys
    leaves = st.sampled_from(DRIVER_LEAVES)
    robot_keys = st.tuples(leaves, st.sampled_from([*ids, *UNKNOWN_IDS])).flatmap(
        lambda lr: st.tuples(st.just(lr[0]), st.just(lr[1]), faults_for(lr[0]))
    )
    operator = st.tuples(st.sampled_from(["goal", "confirm", "resume"]), st.none(),
                         faults_for("goal"))
    other = st.tuples(st.just("alive"), st.sampled_from([*ids, *UNKNOWN_IDS])) | st.tuples(
        st.just("query"), st.binary(max_size=50)
    )
    count = [0]

    @settings(max_examples=examples(250, 100), deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(st.one_of(robot_keys, operator, other))
    def check(case: tuple[Any, ...]) -> None:
        if case[0] in ("alive", "query"):
            poke_other(case[0], case[1])
        else:
            send(case[0], case[1], case[2])
        count[0] += 1
        if count[0] % 25 == 0:
            alive_and_answering(fleet)
        else:
            assert all(fleet.alive().values()), f"a process died\n{fleet.logs()}"

    check()
    time.sleep(0.5)
    st1 = alive_and_answering(fleet)
    t1 = time.time()

    # counters rose: the daemon's per-reason drops, unknown ids, rejected goals
    drop1 = dropped(st1)
    for reason in ("invalid", "future", "backwards", "jump"):
        assert drop1.get(reason, 0) > drop0.get(reason, 0), (reason, drop0, drop1)
    for rid in ids:
        assert st1["robots"][rid]["dropped"].get("invalid", 0) > 0, rid
    assert st1["dropped_unknown_robot"]["total"] > unknown0
    assert st1["counters"]["rejected_goals"] > rejected0
    assert st1["last_rejected"] is not None and st1["last_rejected"]["t"] >= t0
    assert st1["counters"]["callback_errors"] == 0, st1["counters"]
    assert st1["counters"]["goals"] == st0["counters"]["goals"], "a garbage goal was accepted"
    # ... and every driver's own command counters
    fleet.wait_status(
        lambda s: all(
            watch.counters(rid).get(c, 0) > 0 for rid in ids for c in STATE_FIELDS[:3]
        ),
        10.0,
        "the drivers' cmd counters",
    )
    for rid in ids:
        c = watch.counters(rid)
        assert c["cmd_ok"] > state0[rid].get("cmd_ok", 0), (rid, "the daemon's commands stopped")
        assert c.get("cmd_invalid", 0) > 0 and c.get("cmd_stale", 0) > 0, (rid, c)
        assert c.get("cmd_future", 0) > 0, (rid, c)

    # no motion: every driver tick since the start of the garbage has its wheels at zero
    for rid in ids:
        ticks = [ln for ln in fleet.driver_lines(rid) if ln["event"] == "tick" and ln["t"] >= t0]
        assert ticks and ticks[-1]["t"] >= t1 - 1.0, (rid, "the driver stopped recording")
        moving = [ln for ln in ticks if not is_zero(ln["applied"])]
        assert not moving, (rid, moving[:3])
        poses = {tuple(round(v, 9) for v in ln["pose"]) for ln in ticks}
        assert len(poses) == 1, (rid, "the robot moved")

    # and the fleet comes back: IDLE with every robot healthy again
    back_to_idle(fleet)


BAD_GOALS: list[tuple[str, str, str]] = [
    ("malformed JSON", '{"x": 12, "y": ', "malformed JSON"),
    ("not an object", "[12, -4, 90]", "must be a JSON object"),
    ("wrong type (string)", '{"x": "5", "y": -3}', "x:"),
    ("wrong type (bool)", '{"x": 5, "y": true}', "y:"),
    ("NaN", '{"x": NaN, "y": -3}', "non-finite"),
    ("infinity", '{"x": 5, "y": 1e999}', "finite"),
    ("unknown field", '{"x": 5, "y": -3, "speed": 2}', "speed"),
    ("missing field", '{"y": -3, "theta_deg": 90}', "needs both x and y"),
    ("bad cancel", '{"cancel": false}', "cancel must be true"),
    ("no waypoints", '{"waypoints": []}', "waypoints"),
    ("outside the workspace", '{"x": 40, "y": 0}', "outside the workspace"),
    ("waypoint outside", '{"waypoints": [{"x": 5, "y": -3}, {"x": 0, "y": -20}]}',
     "waypoint 1"),
    ("inside an obstacle's safety distance", '{"x": 7.5, "y": 0.5}', "from an obstacle"),
]
"""``(what, payload, a piece of the expected reason)``: each must be rejected."""


def rejected_at_least(n: int) -> Callable[[dict[str, Any]], bool]:
    """A status predicate: at least ``n`` goals rejected so far."""
    return lambda s: bool(s["counters"]["rejected_goals"] >= n)


def test_bad_goals_from_zenoh_cli_are_rejected_and_motion_goes_on(module_fleet: Fleet) -> None:
    """Bad goals put with the zenoh CLI -> last_rejected says why; goal and motion unchanged."""
    fleet = module_fleet
    back_to_idle(fleet)
    t_goal = time.time()
    put = zenoh_cli(fleet.port, "put", "-k", fleet.keys.goal, "-v", json.dumps(LONG_GOAL))
    assert put.returncode == 0, put.stderr
    wait_moving(fleet, t_goal)
    st0 = alive_and_answering(fleet)
    assert st0["goal"] == LONG_GOAL
    goals0, rejected0 = st0["counters"]["goals"], st0["counters"]["rejected_goals"]
    d0 = st0["distance_to_goal"]

    for k, (what, payload, reason) in enumerate(BAD_GOALS):
        t_put = time.time()
        res = zenoh_cli(fleet.port, "put", "-k", fleet.keys.goal, "-v", payload)
        assert res.returncode == 0, (what, res.stderr)
        st_ = fleet.wait_status(
            rejected_at_least(rejected0 + k + 1),
            10.0,
            f"the rejection of the {what} goal",
        )
        assert st_["counters"]["rejected_goals"] == rejected0 + k + 1, what
        assert st_["last_rejected"]["t"] >= t_put - 0.01, what
        assert reason in st_["last_rejected"]["reason"], (what, st_["last_rejected"])
        assert st_["goal"] == LONG_GOAL, (what, st_["goal"])
        assert st_["counters"]["goals"] == goals0, what
        # still on its way, or (on a slow machine, after many CLI processes) arrived at that goal
        assert st_["stage"] not in ("IDLE", "STOPPED"), (what, st_["stage"])

    # the motion went on towards the same goal: progress since the first rejection, or arrival
    fleet.wait_status(
        lambda s: s["stage"] == "ARRIVED"
        or (s["distance_to_goal"] is not None and s["distance_to_goal"] < d0 - 0.5),
        RUN_S,
        "progress towards the goal",
    )
    assert alive_and_answering(fleet)["goal"] == LONG_GOAL
    back_to_idle(fleet)


def test_garbage_estop_stops_at_once_and_never_moves(
    module_fleet: Fleet, watch: StateWatch
) -> None:
    """Garbage on estop while moving -> wheels at zero at once, STOPPED, still until resume."""
    fleet = module_fleet
    keys, ids = fleet.keys, fleet.cfg.robot_ids()
    st0 = back_to_idle(fleet)
    t_goal = time.time()
    # the earlier tests of the module may have left the fleet at LONG_GOAL: go elsewhere then
    cx, cy = st0["centroid"]
    far = math.hypot(cx - LONG_GOAL["x"], cy - LONG_GOAL["y"]) > 3.0
    fleet.put(keys.goal, K.encode(LONG_GOAL if far else {"x": 4.0, "y": -2.0, "theta_deg": 0.0}))
    wait_moving(fleet, t_goal)
    ignored0 = {rid: watch.counters(rid).get("cmd_ignored", 0) for rid in ids}
    sent: list[float] = []

    @settings(max_examples=15, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(st.one_of(st.binary(max_size=200), faults_for("cmd").map(
        lambda f: f.payload("cmd", time.time(), (0.0, 0.0, 0.0)) or b"")))
    def estop(payload: bytes) -> None:
        sent.append(time.time())
        assert fleet.session is not None
        fleet.session.put(keys.estop, payload)
        assert all(fleet.alive().values()), fleet.logs()

    estop()
    t_first = sent[0]
    st_ = fleet.wait_stage("STOPPED", 10.0)
    assert "e-stop" in st_["reason"] and st_["estop"] is True
    # a well-formed, fresh command from anyone while the e-stop is latched: ignored
    for rid in ids:
        fleet.put(keys.cmd(rid), dumps(template("cmd", time.time(), (0.0, 0.0, 0.0))))
    fleet.wait_status(
        lambda s: all(watch.counters(r).get("cmd_ignored", 0) > ignored0[r] for r in ids),
        10.0,
        "the drivers ignoring commands while e-stopped",
    )
    time.sleep(1.0)
    assert fleet.status()["stage"] == "STOPPED"  # type: ignore[index]
    t_check = time.time()
    for rid in ids:
        lines = [ln for ln in fleet.driver_lines(rid) if ln["t"] >= t_first]
        first = next(k for k, ln in enumerate(lines) if ln["event"] == "estop")
        assert lines[first]["estopped"] and is_zero(lines[first]["sent"]), rid
        # ticks that started after the latch (a tick already running may finish after it)
        later = [ln for ln in lines if ln["event"] == "tick" and ln["t"] > lines[first]["t"]]
        assert later and later[-1]["t"] >= t_check - 0.5, rid
        assert all(is_zero(ln["applied"]) and ln["estopped"] for ln in later), rid
        poses = {tuple(round(v, 9) for v in ln["pose"]) for ln in later}
        assert len(poses) == 1, (rid, "the robot moved while e-stopped")

    # resume (any payload) releases the latch; the fleet goes on, then is cancelled
    fleet.put(keys.resume, b"\x00garbage resume")
    fleet.wait_stage(MOVING, RUN_S)
    back_to_idle(fleet)


@pytest.fixture(autouse=True)
def _fleet_alive_after(module_fleet: Fleet) -> Iterator[None]:
    """After every test of this module, every process of the fleet is still alive."""
    yield
    assert all(module_fleet.alive().values()), module_fleet.logs()

