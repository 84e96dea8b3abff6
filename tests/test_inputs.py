"""The daemon's input store: validation of driver samples, staleness, recovery, counters."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetd.config import load_config, parse_config
from fleetd.errors import MessageError
from fleetd.runtime.daemon import GoalGate
from fleetd.runtime.inputs import FleetInputs
from tests.conftest import examples

ROOT = Path(__file__).resolve().parents[1]
BASE = load_config(ROOT / "config" / "square4.yaml")


class Clock:
    """Hand-driven monotonic and wall clocks (wall = mono + offset)."""

    def __init__(self) -> None:
        self.t = 100.0

    def mono(self) -> float:
        return self.t

    def wall(self) -> float:
        return self.t + 1.7e9


def pose(clock: Clock, x: float, y: float = 0.0, th: float = 0.0, dt: float = 0.0, seq: int = 1):
    return json.dumps({"t": clock.wall() + dt, "seq": seq, "x": x, "y": y, "theta": th}).encode()


def make(overrides: dict | None = None) -> tuple[FleetInputs, Clock]:
    cfg = BASE if overrides is None else parse_config({**BASE.model_dump(), **overrides})
    c = Clock()
    inp = FleetInputs(cfg, clock=c.mono, wall=c.wall)
    return inp, c


def feed_all(inp: FleetInputs, c: Clock, x0: float = 0.0) -> None:
    for k, rid in enumerate(inp.order):
        assert inp.on_sample("pose", rid, pose(c, x0 + k, 0.0)) is None


def test_fresh_fleet_is_healthy_after_recover_s() -> None:
    """Robots with a token and fresh poses are healthy only after recover_s of freshness."""
    inp, c = make()
    for rid in inp.order:
        inp.on_alive(rid, True)
    feed_all(inp, c)
    snap = inp.snapshot()
    assert not snap.problems and set(snap.recovering) == set(inp.order) and not snap.healthy
    for _ in range(11):
        c.t += 0.1
        feed_all(inp, c, 0.0)
        snap = inp.snapshot()
    assert snap.healthy
    np.testing.assert_allclose(snap.poses[:, 0], [0, 1, 2, 3])
    assert snap.pose_seq == [1, 1, 1, 1]


def test_missing_token_no_pose_and_stale_pose_are_problems() -> None:
    """No token, no pose, or a pose older than pose_timeout_ms make a robot unhealthy, by name."""
    inp, c = make()
    snap = inp.snapshot()
    assert "no liveliness token" in snap.problems["r1"]
    for rid in inp.order:
        inp.on_alive(rid, True)
    assert "no pose" in inp.snapshot().problems["r1"]
    feed_all(inp, c)
    c.t += 0.15
    assert not inp.snapshot().problems
    c.t += 0.1  # 250 ms > 200 ms
    snap = inp.snapshot()
    assert set(snap.problems) == set(inp.order)
    assert "r3" in snap.problems["r3"] and "250 ms old" in snap.problems["r3"]
    inp.on_alive("r2", False)
    feed_all(inp, c)
    assert "liveliness token lost" in inp.snapshot().problems["r2"]


def test_pose_age_uses_the_stamp() -> None:
    """A pose stamped 150 ms before receipt is 150 ms old at receipt (synchronized clocks)."""
    inp, c = make()
    inp.on_alive("r1", True)
    inp.on_sample("pose", "r1", pose(c, 0.0, dt=-0.15))
    assert math.isclose(inp.snapshot().pose_age[0], 0.15, abs_tol=1e-6)
    c.t += 0.06
    assert "210 ms old" in inp.snapshot().problems["r1"]


def test_bad_samples_dropped_and_counted() -> None:
    """NaN, garbage, unknown fields, jumps, time going backwards and the future are dropped."""
    inp, c = make()
    inp.on_alive("r1", True)
    assert inp.on_sample("pose", "r1", pose(c, 1.0, seq=1)) is None
    bad = [
        (b'{"t": 1, "seq": 1, "x": NaN, "y": 0, "theta": 0}', "invalid"),
        (b"\xff\xfe garbage", "invalid"),
        (
            json.dumps({"t": c.wall(), "seq": 2, "x": 1, "y": 0, "theta": 0, "z": 1}).encode(),
            "invalid",
        ),
        (json.dumps({"t": c.wall(), "seq": 2, "x": 1, "y": 0}).encode(), "invalid"),
        (pose(c, 1.6, seq=3), "jump"),
        (pose(c, 1.0, dt=-0.05, seq=4), "backwards"),
        (pose(c, 1.0, dt=+0.5, seq=5), "future"),
    ]
    for payload, reason in bad:
        assert inp.on_sample("pose", "r1", payload) == reason
    assert inp.on_sample("pose", "nobody", pose(c, 0.0)) == "unknown_robot"
    assert inp.on_sample("pose", "nobody", pose(c, 0.0)) == "unknown_robot"
    st = inp.robots_status()["r1"]
    assert st["dropped"] == {"invalid": 4, "jump": 1, "backwards": 1, "future": 1}
    assert st["accepted"] == {"pose": 1}
    assert inp.unknown_status() == {"total": 2, "by_id": {"nobody": 2}}
    # the stored pose is still the good one
    assert inp.snapshot().poses[0, 0] == 1.0
    # a small move within max_pose_jump is accepted
    c.t += 0.02
    assert inp.on_sample("pose", "r1", pose(c, 1.05, seq=6)) is None


def test_bad_samples_in_a_row_make_the_robot_stale_then_recover() -> None:
    """bad_samples_stale bad samples in a row -> unhealthy; then a valid sample is a new base."""
    inp, c = make()
    for rid in inp.order:
        inp.on_alive(rid, True)
    feed_all(inp, c)
    for _ in range(BASE.watchdog.bad_samples_stale - 1):
        inp.on_sample("obstacles", "r2", b'{"t": 0, "seq": 0, "points": [[NaN, 0]]}')
    assert "r2" not in inp.snapshot().problems
    inp.on_sample("obstacles", "r2", b"[]")
    assert "10 bad obstacles samples in a row" in inp.snapshot().problems["r2"]
    inp.on_sample("pose", "r2", pose(c, 1.0))  # fresh pose, but obstacles still bad
    ok = json.dumps({"t": c.wall(), "seq": 9, "points": [[5.0, 5.0]]}).encode()
    assert inp.on_sample("obstacles", "r2", ok) is None
    snap = inp.snapshot()
    assert "r2" not in snap.problems and "r2" in snap.recovering
    np.testing.assert_allclose(snap.obstacles, [[5.0, 5.0]])


def healthy_fleet(inp: FleetInputs, c: Clock) -> None:
    """Every robot alive and fresh for longer than recover_s."""
    for rid in inp.order:
        inp.on_alive(rid, True)
    for _ in range(12):
        feed_all(inp, c)
        inp.snapshot()
        c.t += 0.1
    feed_all(inp, c)
    assert inp.snapshot().healthy


def test_a_stale_robot_never_takes_a_far_pose_unchecked() -> None:
    """A robot stale for 1 s (e.g. a restarted driver elsewhere) still has its pose checked."""
    inp, c = make()
    inp.on_alive("r1", True)
    assert inp.on_sample("pose", "r1", pose(c, 0.0)) is None
    c.t += 0.01
    assert inp.on_sample("pose", "r1", pose(c, 3.0)) == "jump"
    c.t += 1.0
    inp.snapshot()
    inp.on_alive("r1", False)  # the driver went away and came back
    inp.on_alive("r1", True)
    for _ in range(BASE.watchdog.bad_samples_stale + 2):  # refused samples reset nothing
        assert inp.on_sample("pose", "r1", pose(c, 3.0)) == "jump"
        c.t += 0.05
    assert inp.snapshot().poses[0, 0] == 0.0


def test_a_persistent_jump_latches_a_hold_that_only_resume_releases() -> None:
    """Jumps for pose_timeout_ms with none near the reference: HOLD naming robot and jump."""
    inp, c = make()
    healthy_fleet(inp, c)
    x1 = 1.0 + 3.65  # r2's odometry restarted: its poses are 3.65 m from the last accepted
    assert inp.on_sample("pose", "r2", pose(c, x1)) == "jump"
    assert inp.jumps.problem("r2") is None  # one sample is no decision yet
    for _ in range(12):
        c.t += 0.02
        for rid in ("r1", "r3", "r4"):
            inp.on_sample("pose", rid, pose(c, float(inp.order.index(rid))))
        assert inp.on_sample("pose", "r2", pose(c, x1)) == "jump"
    snap = inp.snapshot()
    why = snap.problems["r2"]
    assert "robot r2: pose jumped 3.65 m" in why and "resume" in why, why
    assert snap.pose_problems["r2"] == why
    assert inp.robots_status()["r2"]["pose_jump"] == why
    # the robot is otherwise healthy again (fresh poses near the reference): still latched
    for _ in range(60):
        c.t += 0.02
        feed_all(inp, c)
    assert inp.snapshot().problems["r2"] == why
    assert inp.on_sample("pose", "r2", pose(c, x1)) == "jump"
    # a resume is the operator's decision: the next valid pose is the new reference
    assert inp.resume() == ["r2"]
    c.t += 0.02
    assert inp.on_sample("pose", "r2", pose(c, x1)) is None
    assert "r2" not in inp.snapshot().problems
    c.t += 0.02
    assert inp.on_sample("pose", "r2", pose(c, 1.0)) == "jump"  # checked against the new one
    assert inp.resume() == []  # nothing latched: a resume releases nothing


def test_a_driver_back_within_the_bound_is_accepted_and_an_outlier_forgotten() -> None:
    """Back after a gap near its last pose: accepted at once; single or bursty jumps: no latch."""
    inp, c = make()
    healthy_fleet(inp, c)
    inp.on_alive("r3", False)
    c.t += 2.0
    inp.snapshot()
    inp.on_alive("r3", True)
    assert inp.on_sample("pose", "r3", pose(c, 2.0 + 0.4)) is None  # within max_pose_jump
    assert inp.jumps.problem("r3") is None
    # a burst of hostile far poses between the driver's good ones never latches
    for _ in range(20):
        for _ in range(15):
            assert inp.on_sample("pose", "r1", pose(c, 50.0)) == "jump"
        c.t += 0.02
        assert inp.on_sample("pose", "r1", pose(c, 0.0)) is None
        inp.snapshot()
    assert inp.jumps.problem("r1") is None and inp.jumps.latches == 0


def test_an_unhealthy_robot_keeps_its_pose_reference() -> None:
    """A drive fault or bad samples in a row make a robot unhealthy; its reference stays."""
    inp, c = make()
    healthy_fleet(inp, c)
    state = {"t": c.wall(), "seq": 1, "backend": "fake", "fault": "drive 1 fault"}
    assert inp.on_sample("state", "r4", json.dumps(state).encode()) is None
    assert "drive fault" in inp.snapshot().problems["r4"]
    for _ in range(BASE.watchdog.bad_samples_stale):
        inp.on_sample("pose", "r4", b"garbage")
    inp.snapshot()
    assert inp.on_sample("pose", "r4", pose(c, 3.0 + 1.0)) == "jump"


def state(c: Clock, **fields: object) -> bytes:
    """A driver state message with ``fields``."""
    return json.dumps({"t": c.wall(), "seq": 1, "backend": "fake", **fields}).encode()


def points(c: Clock, dt: float = 0.0, seq: int = 1) -> bytes:
    """An obstacle message stamped ``dt`` from now (the scan's own stamp)."""
    return json.dumps({"t": c.wall() + dt, "seq": seq, "points": [[9.0, 9.0]]}).encode()


def test_a_sensing_robot_without_fresh_points_holds_naming_its_sensor() -> None:
    """No points yet from a sensing robot, points older than sensing.max_age_ms, sensor_stale."""
    inp, c = make()
    healthy_fleet(inp, c)
    assert inp.on_sample("state", "r1", state(c, sensing=True, sensor="fake lidar")) is None
    why = inp.snapshot().problems["r1"]
    assert "robot r1" in why and "fake lidar" in why and "no obstacle points" in why
    assert inp.on_sample("obstacles", "r1", points(c)) is None
    assert "r1" not in inp.snapshot().problems
    c.t += 0.6
    feed_all(inp, c)
    assert inp.on_sample("obstacles", "r1", points(c, dt=-0.55, seq=2)) is None  # an old scan
    why = inp.snapshot().problems["r1"]
    assert "fake lidar" in why and "for 550 ms" in why and "500 ms" in why, why
    assert inp.on_sample("obstacles", "r1", points(c, seq=3)) is None
    assert "r1" not in inp.snapshot().problems
    st = state(c, sensing=True, sensor_stale=True, sensor="scan topic /r1/scan", sensor_age_ms=812)
    assert inp.on_sample("state", "r1", st) is None
    why = inp.snapshot().problems["r1"]
    assert "scan topic /r1/scan" in why and "stale" in why and "812 ms" in why, why
    sensor = inp.robots_status()["r1"]["sensor"]
    assert sensor["stale"] is True and sensor["name"] == "scan topic /r1/scan"
    # a robot that does not sense is not asked for points
    assert inp.on_sample("state", "r2", state(c)) is None
    c.t += 1.0
    feed_all(inp, c)
    assert "r2" not in inp.snapshot().problems


def test_a_robot_in_deadman_while_commanded_holds_after_the_grace() -> None:
    """In deadman while the daemon commands every tick: a problem after cmd_timeout_ms, named."""
    inp, c = make()
    healthy_fleet(inp, c)
    grace = BASE.driver.cmd_timeout_ms / 1e3
    assert inp.on_sample("state", "r2", state(c, deadman=True)) is None
    for _ in range(10):  # not commanded: no deadman problem
        c.t += 0.05
        feed_all(inp, c)
    assert "r2" not in inp.snapshot().problems
    t0 = c.t
    while c.t - t0 <= grace + 0.02:
        inp.commanded()
        feed_all(inp, c)
        assert "r2" not in inp.snapshot().problems or c.t - t0 > grace
        c.t += 0.02
    inp.commanded()
    feed_all(inp, c)
    why = inp.snapshot().problems["r2"]
    assert "robot r2: in deadman" in why and "commands" in why, why
    # an e-stopped driver's deadman is expected: reported as the e-stop
    assert inp.on_sample("state", "r2", state(c, deadman=True, estopped=True)) is None
    assert "e-stopped" in inp.snapshot().problems["r2"]
    assert inp.on_sample("state", "r2", state(c, deadman=True)) is None  # after the resume
    inp.commanded()
    assert "r2" not in inp.snapshot().problems  # a new grace
    assert inp.on_sample("state", "r2", state(c, deadman=False)) is None
    c.t += 1.0
    inp.commanded()
    feed_all(inp, c)
    assert "r2" not in inp.snapshot().problems


def test_a_drivers_estop_is_taken_once_on_its_rising_edge() -> None:
    """A driver's state turning estopped is reported once; staying or clearing is not."""
    inp, c = make()
    healthy_fleet(inp, c)
    assert inp.take_driver_estops() == []
    assert inp.on_sample("state", "r2", state(c, estopped=False)) is None
    assert inp.take_driver_estops() == []
    c.t += 0.1
    assert inp.on_sample("state", "r2", state(c, estopped=True)) is None
    assert inp.on_sample("state", "r1", state(c, estopped=True)) is None  # its first state
    assert inp.take_driver_estops() == ["r2", "r1"]
    c.t += 0.1
    assert inp.on_sample("state", "r2", state(c, estopped=True)) is None  # still latched
    assert inp.take_driver_estops() == []
    c.t += 0.1
    assert inp.on_sample("state", "r2", state(c, estopped=False)) is None  # resumed
    c.t += 0.1
    assert inp.on_sample("state", "r2", state(c, estopped=True)) is None  # a new e-stop
    assert inp.take_driver_estops() == ["r2"]
    assert inp.on_sample("state", "r3", b"{not json") == "invalid"
    assert inp.take_driver_estops() == []


def test_integers_too_large_for_orjson_are_invalid_samples() -> None:
    """A 400-digit integer on any key: dropped as invalid (no OverflowError escapes)."""
    inp, _ = make()
    inp.on_alive("r1", True)
    big = "9" * 400
    for leaf, payload in [
        ("obstacles", '{"t": ' + big + ', "seq": 1, "points": [[1, 0]]}'),
        ("obstacles", '{"t": 1, "seq": 1, "points": [[' + big + ", 0]]}"),
        ("obstacles", '{"t": 1, "seq": ' + big + ', "points": [[1, 0]]}'),
        ("pose", f'{{"t": 1, "seq": {2**64}, "x": 0, "y": 0, "theta": 0}}'),
        ("state", '{"t": 1, "seq": 1, "backend": "x", "counters": {"a": ' + big + "}}"),
    ]:
        assert inp.on_sample(leaf, "r1", payload.encode()) == "invalid", payload[:40]
    assert inp.robots_status()["r1"]["dropped"] == {"invalid": 5}


def test_unsynchronized_clocks_use_configured_latency() -> None:
    """With clocks_synced false, stamps are not checked for the future and the age is configured."""
    inp, c = make({"timing": {"clocks_synced": False, "pose_latency_ms": 30.0}})
    inp.on_alive("r1", True)
    assert inp.on_sample("pose", "r1", pose(c, 0.0, dt=+100.0)) is None
    assert math.isclose(inp.snapshot().pose_age[0], 0.03, abs_tol=1e-9)


_json = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=5)
    ),
    max_leaves=12,
)
_payloads = st.one_of(
    st.binary(max_size=200),
    _json.map(lambda v: json.dumps(v, allow_nan=True).encode()),
    st.fixed_dictionaries(
        {
            "t": st.floats(),
            "seq": st.integers(),
            "x": st.floats(),
            "y": st.floats(),
            "theta": st.floats(),
        }
    ).map(lambda v: json.dumps(v, allow_nan=True).encode()),
)


@settings(max_examples=examples(300, 100), deadline=None)
@given(leaf=st.sampled_from(["pose", "wheels", "obstacles", "state"]), payload=_payloads)
def test_random_payloads_never_raise_or_move(leaf: str, payload: bytes) -> None:
    """Random bytes and hostile JSON on driver keys: dropped or stored, never raise or NaN."""
    inp, _ = make()
    inp.on_alive("r1", True)
    reason = inp.on_sample(leaf, "r1", payload)
    assert reason is None or isinstance(reason, str)
    snap = inp.snapshot()
    finite = np.isfinite(snap.poses[0])
    assert finite.all() or not finite.any()
    assert np.isfinite(snap.obstacles).all()


@settings(max_examples=examples(300, 100), deadline=None)
@given(payload=_payloads)
def test_random_goals_raise_only_message_errors(payload: bytes) -> None:
    """Any goal payload either parses to finite poses inside the workspace or is a MessageError."""
    gate = GoalGate(BASE)
    try:
        poses = gate.parse(payload)
    except MessageError:
        return
    for x, y, th in poses or []:
        assert all(math.isfinite(v) for v in (x, y, th))
        assert BASE.workspace is not None and BASE.workspace.contains(x, y)


def test_wait_fresh_waits_for_every_live_robot_pose_of_the_period() -> None:
    """wait_fresh is True once each live robot has a pose received since the mark, else False."""
    import threading
    import time

    cfg = BASE
    inp = FleetInputs(cfg)  # real clocks: the wait blocks on a condition
    for rid in inp.order:
        inp.on_alive(rid, True)
    for k, rid in enumerate(inp.order):
        msg = {"t": time.time(), "seq": 1, "x": float(k), "y": 0.0, "theta": 0.0}
        assert inp.on_sample("pose", rid, json.dumps(msg).encode()) is None
    mark = time.monotonic()
    # Nothing received since the mark: the wait ends on its deadline.
    assert not inp.wait_fresh(mark, time.monotonic() + 0.05)

    def publish_all() -> None:
        for k, rid in enumerate(inp.order):
            msg = {"t": time.time(), "seq": 2, "x": float(k) + 0.01, "y": 0.0, "theta": 0.0}
            inp.on_sample("pose", rid, json.dumps(msg).encode())

    th = threading.Timer(0.05, publish_all)
    th.start()
    assert inp.wait_fresh(mark, time.monotonic() + 30.0)
    th.join()
    # A robot whose token is gone is not waited for.
    inp.on_alive(inp.order[0], False)
    mark = time.monotonic()
    for k, rid in enumerate(inp.order[1:], start=1):
        msg = {"t": time.time(), "seq": 3, "x": float(k) + 0.02, "y": 0.0, "theta": 0.0}
        inp.on_sample("pose", rid, json.dumps(msg).encode())
    assert inp.wait_fresh(mark, time.monotonic() + 30.0)


def test_received_poses_keep_their_receipt_time_and_are_validated_by_the_taker() -> None:
    """FleetInputs.receive stamps and holds; take_received validates, in order, with the stamps."""
    inp, c = make()
    for rid in inp.order:
        inp.on_alive(rid, True)
    inp.receive("pose", "r1", pose(c, 1.0))
    inp.receive("pose", "r1", b"not json")
    inp.receive("pose", "ghost", pose(c, 1.0))  # not in the fleet: counted, not held
    assert inp.unknown_status() == {"total": 1, "by_id": {"ghost": 1}}
    assert "pose" not in inp.slots["r1"].latest  # nothing validated yet
    t_rx = c.t
    c.t += 0.15  # taken 150 ms later: the pose's age counts from its receipt
    assert inp.take_received() == 2 and inp.take_received() == 0
    latest = inp.slots["r1"].latest["pose"]
    assert latest.rx_mono == t_rx and latest.msg.x == 1.0
    assert inp.slots["r1"].dropped == {"invalid": 1}
    snap = inp.snapshot()
    assert snap.pose_age[0] == pytest.approx(0.15 + BASE.timing.pose_latency_ms / 1e3)


def test_wait_fresh_is_woken_by_received_poses_and_waits_on_past_a_refused_one() -> None:
    """The callback's receive wakes wait_fresh once all are in; an invalid one is not fresh."""
    import threading
    import time

    inp = FleetInputs(BASE)  # real clocks: the wait blocks on a condition
    for rid in inp.order:
        inp.on_alive(rid, True)
    mark = time.monotonic()

    def receive_all(x: float, bad: str | None = None) -> None:
        for k, rid in enumerate(inp.order):
            msg = {"t": time.time(), "seq": 1, "x": float(k) + x, "y": 0.0, "theta": 0.0}
            inp.receive("pose", rid, b"{" if rid == bad else json.dumps(msg).encode())

    th = threading.Timer(0.05, receive_all, (0.0,))
    th.start()
    assert inp.wait_fresh(mark, time.monotonic() + 30.0)
    th.join()
    # r2's pose of the next period is garbage: not fresh, the wait goes on to its deadline
    mark = time.monotonic()
    th = threading.Timer(0.02, receive_all, (0.01, "r2"))
    th.start()
    t0 = time.monotonic()
    assert not inp.wait_fresh(mark, t0 + 0.3)
    th.join()
    assert time.monotonic() - t0 >= 0.3 and inp.slots["r2"].dropped == {"invalid": 1}
    # ... unless r2's valid pose comes before it
    mark = time.monotonic()
    th = threading.Timer(0.02, receive_all, (0.02, "r2"))
    th2 = threading.Timer(0.1, lambda: inp.receive("pose", "r2", json.dumps(
        {"t": time.time(), "seq": 2, "x": 1.02, "y": 0.0, "theta": 0.0}).encode()))
    th.start()
    th2.start()
    assert inp.wait_fresh(mark, time.monotonic() + 30.0)
    th.join()
    th2.join()


def test_wait_fresh_counts_from_the_first_pose_when_the_fleet_comes_late_together() -> None:
    """With ``spread`` and ``latest``: a fleet whose poses all come late is waited for.

    None by the deadline: the wait goes on, up to ``latest``; the first pose moves the deadline
    to ``spread`` after it (the rest then counts from it), never past ``latest``. The bounds
    asserted are when the wait may end at the earliest (margins of 100 ms and more) and, far
    off, that it did not sleep on to ``latest``.
    """
    import threading
    import time

    inp = FleetInputs(BASE)  # real clocks: the wait blocks on a condition
    for rid in inp.order:
        inp.on_alive(rid, True)
    seq = iter(range(1, 100))

    def receive(rids: list[str]) -> None:
        for rid in rids:
            msg = {"t": time.time(), "seq": next(seq), "x": 0.0, "y": 0.0, "theta": 0.0}
            inp.receive("pose", rid, json.dumps(msg).encode())

    first, rest = inp.order[:1], inp.order[1:]
    # Late together: the first after the deadline, the others 0.1 s after it.
    mark = time.monotonic()
    timers = [threading.Timer(0.4, receive, (first,)), threading.Timer(0.5, receive, (rest,))]
    for t in timers:
        t.start()
    assert inp.wait_fresh(mark, mark + 0.1, 0.3, mark + 30.0)
    assert time.monotonic() - mark >= 0.5
    for t in timers:
        t.join()
    # Only the first comes: the wait ends spread after it, without the others.
    mark = time.monotonic()
    timer = threading.Timer(0.2, receive, (first,))
    timer.start()
    assert not inp.wait_fresh(mark, mark + 0.1, 0.3, mark + 30.0)
    assert 0.5 <= time.monotonic() - mark < 10.0  # not on latest: the first pose woke it
    timer.join()
    # None comes: the wait ends on latest; without spread, on the deadline.
    mark = time.monotonic()
    assert not inp.wait_fresh(mark, mark + 0.05, 0.05, mark + 0.4)
    assert time.monotonic() - mark >= 0.4
    mark = time.monotonic()
    assert not inp.wait_fresh(mark, mark + 0.05)
    # A first pose that comes late moves the deadline no further than latest.
    mark = time.monotonic()
    timer = threading.Timer(0.2, receive, (first,))
    timer.start()
    assert not inp.wait_fresh(mark, mark + 0.1, 5.0, mark + 0.5)
    assert 0.5 <= time.monotonic() - mark < 4.0
    timer.join()


def test_the_wait_limit_is_tick_wait_counted_from_the_first_pose_within_half_a_period() -> None:
    """wait_limit: twice tick_wait_ms, at most half a period, never below tick_wait_ms."""
    from fleetd.runtime.daemon import wait_limit

    assert wait_limit(0.005, 0.02) == pytest.approx(0.01)
    assert wait_limit(0.002, 0.02) == pytest.approx(0.004)
    assert wait_limit(0.015, 0.02) == pytest.approx(0.015)
    assert wait_limit(0.0, 0.02) == 0.0


def test_a_flood_of_received_samples_keeps_only_the_newest() -> None:
    """More than RECEIVED_MAX samples before a take: the oldest are dropped unparsed, counted."""
    from fleetd.runtime.inputs import RECEIVED_MAX

    inp, c = make()
    for k in range(RECEIVED_MAX + 10):
        inp.receive("pose", "r1", pose(c, 0.0, seq=k + 1))
    assert inp.received_dropped == 10
    assert inp.take_received() == RECEIVED_MAX
    assert inp.slots["r1"].latest["pose"].msg.seq == RECEIVED_MAX + 10


def test_payloads_bigger_or_deeper_than_any_valid_message_are_refused_before_parsing() -> None:
    """Size and bracket bounds per message kind: refused at once; valid maxima still parse."""
    from fleetd.runtime import keys as K

    big_pose = json.dumps({"t": 1.0, "seq": 1, "x": 0, "y": 0, "theta": 0, "p": "x" * 5000})
    for model, payload in [
        (K.PoseMsg, big_pose),
        (K.ObstaclesMsg, json.dumps({"t": 1.0, "seq": 1, "points": [[0.5, 0.5]] * 5000})),
        (K.ObstaclesMsg, '{"t": 1, "seq": 1, "points": ' + "[" * 20000 + "]" * 20000 + "}"),
        (K.CmdMsg, '{"t": 1, "seq": 1, "v": [[[[[[[[[0]]]]]]]]]}'),
    ]:
        with pytest.raises(MessageError, match=r"exceeds|nests or lists"):
            K.parse(model, payload)
    most = [[0.123456789, -12.123456789]] * K.MAX_POINTS
    assert len(K.parse(K.ObstaclesMsg, json.dumps({"t": 1.0, "seq": 1, "points": most})).points)
    wps = [{"x": 1.123456789, "y": -2.123456789, "theta_deg": 12.5}] * K.MAX_WAYPOINTS
    assert len(K.parse(K.GoalMsg, json.dumps({"waypoints": wps})).waypoints or []) == 100
    with pytest.raises(MessageError, match="100"):
        K.parse(K.GoalMsg, json.dumps({"waypoints": wps + wps[:1]}))


@settings(max_examples=200)
@given(
    st.one_of(
        st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=False), max_size=3), max_size=6),
        st.lists(st.one_of(st.integers(), st.booleans(), st.text(max_size=2), st.none())),
        st.recursive(st.integers(0, 3), lambda x: st.lists(x, max_size=3), max_leaves=8),
    ),
    st.one_of(st.integers(-2, 10**20), st.floats(), st.booleans()),
)
def test_the_dense_scan_fast_path_gives_the_models_verdict(points: object, seq: object) -> None:
    """parse_obstacles accepts exactly what parse(ObstaclesMsg) accepts, with the same points."""
    from fleetd.runtime import keys as K

    try:
        payload = json.dumps({"t": 1.5, "seq": seq, "points": points}, allow_nan=True)
    except ValueError:
        return
    try:
        ref = np.asarray(K.parse(K.ObstaclesMsg, payload).points, dtype=float).reshape(-1, 2)
    except MessageError:
        ref = None
    try:
        _, got = K.parse_obstacles(payload)
    except MessageError:
        got = None
    assert (ref is None) == (got is None), payload
    if ref is not None and got is not None:
        np.testing.assert_array_equal(ref, got)
