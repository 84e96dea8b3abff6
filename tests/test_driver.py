"""Tests of the Driver (drivers/driver.py), in-process with a real loopback Zenoh router."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from drivers.backends.base import BackendStatus, Scan
from drivers.backends.fake import FakeBackend
from drivers.driver import Driver, run_drivers
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError
from fleetd.kinematics import to_wheels
from fleetd.runtime.keys import DriverStateMsg, Keys, ObstaclesMsg, PoseMsg, WheelsMsg, parse
from tests.zenoh_util import client_conf, free_port, router

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"
KEYS = Keys("demo")
BLOCK = zenoh.CongestionControl.BLOCK


def make_config(**top: Any) -> FleetConfig:
    data = yaml.safe_load(SQUARE4.read_text())
    data.update(top)
    return parse_config(data)


CFG = make_config()
R, B = CFG.robot.wheel_radius, CFG.robot.track


def wait_until(pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def cmd(v: float, omega: float, t: float | None = None, seq: int = 0) -> bytes:
    w = to_wheels(np.array([[v, omega]]), R, B)[0]
    msg = {"t": time.time() if t is None else t, "seq": seq, "v": v, "omega": omega}
    msg.update(left=float(w[0]), right=float(w[1]))
    return json.dumps(msg).encode()


def wheels_of(v: float, omega: float) -> tuple[float, float]:
    w = to_wheels(np.array([[v, omega]]), R, B)[0]
    return (float(w[0]), float(w[1]))


class SpyBackend(FakeBackend):
    """The fake backend, logging every wheel speed command with the calling thread."""

    def __init__(self, *a: Any, **k: Any) -> None:
        super().__init__(*a, **k)
        self.calls: list[tuple[float, float, int]] = []
        self.closed = False

    def _set_internal(self, left: float, right: float) -> None:
        self.calls.append((left, right, threading.get_ident()))
        super()._set_internal(left, right)

    def _close_internal(self) -> None:
        self.closed = True


@pytest.fixture
def net() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A loopback router, the driver's session and an operator's session."""
    port = free_port()
    with router(port):
        s = zenoh.open(client_conf(port))
        op = zenoh.open(client_conf(port))
        try:
            yield s, op
        finally:
            op.close()
            s.close()


def connected(driver: Driver, op: zenoh.Session) -> None:
    """Wait until the operator's puts reach the driver (a stale command: counted, no motion)."""

    def probe() -> bool:
        op.put(KEYS.cmd(driver.robot_id), cmd(0.1, 0.0, t=1.0))
        return wait_until(lambda: driver.counters["cmd_stale"] > 0, 0.2)

    assert wait_until(probe)
    driver.counters["cmd_stale"] = 0


def put_cmd(driver: Driver, op: zenoh.Session, payload: bytes) -> bool:
    """Put one command and wait until the driver took it in force."""
    before = driver.counters["cmd_ok"]
    op.put(KEYS.cmd(driver.robot_id), payload)
    return wait_until(lambda: driver.counters["cmd_ok"] > before, 5.0)


@contextmanager
def running(driver: Driver) -> Iterator[threading.Thread]:
    th = threading.Thread(target=driver.run, daemon=True)
    th.start()
    try:
        yield th
    finally:
        driver.stop()
        th.join(5.0)
        assert not th.is_alive()


class Collector:
    """Subscribes to a key and parses every sample as ``model``, with the receive time."""

    def __init__(self, session: zenoh.Session, key: str, model: type[Any]) -> None:
        self.items: list[tuple[float, Any]] = []
        self.model = model
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.items.append((time.time(), parse(self.model, sample.payload.to_bytes())))

    @property
    def msgs(self) -> list[Any]:
        return [m for _, m in self.items]


def records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_unknown_robot_is_a_config_error(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """A driver for a robot id that is not in the fleet raises ConfigError."""
    s, _ = net
    with pytest.raises(ConfigError, match="unknown robot"):
        Driver(CFG, "r9", FakeBackend(CFG, 0), s)


def test_command_moves_robot_as_commanded(
    net: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    """A stream of (v, 0) commands drives the fake straight along its heading at v."""
    s, op = net
    # The fake stamps a command with its clock when it is given; within a tick (the driver
    # gives it right after stepping the fake) stamp it with the tick's time, so scheduling
    # delays between the tick's stamp and the call do not enter the exact comparison below.
    tick: list[float] = []

    def clock() -> float:
        if tick:
            return tick.pop()
        return time.monotonic()

    backend = FakeBackend(CFG, 0, clock=clock)
    step = backend.step

    def stamped_step(now: float) -> None:
        tick[:] = [now]
        step(now)

    backend.step = stamped_step  # type: ignore[method-assign]
    rec = tmp_path / "r1.jsonl"
    driver = Driver(CFG, "r1", backend, s, record=rec)
    poses = Collector(op, KEYS.pose("r1"), PoseMsg)
    wheels = Collector(op, KEYS.wheels("r1"), WheelsMsg)
    connected(driver, op)
    x0, y0, th0 = backend.true_pose
    v = 0.4
    with running(driver):
        for i in range(15):
            op.put(KEYS.cmd("r1"), cmd(v, 0.0, seq=i))
            time.sleep(0.04)
    x, y, th = backend.true_pose
    dist = math.hypot(x - x0, y - y0)
    assert dist > 0.05
    assert math.atan2(y - y0, x - x0) == pytest.approx(th0, abs=1e-9)
    assert th == pytest.approx(th0, abs=1e-12)
    lines = records(rec)
    moving = [r for r in lines if r["sent"] != [0.0, 0.0]]
    assert moving and all(r["sent"] == pytest.approx(wheels_of(v, 0.0)) for r in moving)
    # The distance is the wheel speed sent at each tick times the time to the next tick.
    expect = sum(
        R * 0.5 * (a["sent"][0] + a["sent"][1]) * (b["mono"] - a["mono"])
        for a, b in itertools.pairwise(lines)
    )
    assert dist == pytest.approx(expect, abs=1e-3)
    assert wait_until(lambda: any(m.left > 0 for m in wheels.msgs))
    assert max(m.left for m in wheels.msgs) == pytest.approx(v / R)
    assert wait_until(lambda: len(poses.msgs) > 5)
    assert poses.msgs[-1].x > poses.msgs[0].x


def test_arc_command_uses_eq21(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """(v, omega) becomes (v - b omega/2)/r, (v + b omega/2)/r on the wheels."""
    s, op = net
    backend = SpyBackend(CFG, 1)
    driver = Driver(CFG, "r2", backend, s)
    connected(driver, op)
    v, om = 0.3, 0.5
    assert put_cmd(driver, op, cmd(v, om))
    driver.tick()
    left, right = backend.calls[-1][:2]
    assert left == pytest.approx((v - B * om / 2) / R)
    assert right == pytest.approx((v + B * om / 2) / R)
    driver.shutdown()


BAD_PAYLOADS = [
    b"\x00\xff\xfe garbage",
    b"",
    b"not json",
    b"[1, 2, 3]",
    b'{"t": %f, "seq": 0, "v": NaN, "omega": 0, "left": 0, "right": 0}',
    b'{"t": %f, "seq": 0, "v": Infinity, "omega": 0, "left": 0, "right": 0}',
    b'{"t": %f, "seq": 0, "v": 1e999, "omega": 0, "left": 0, "right": 0}',
    b'{"t": %f, "seq": 0, "v": 1e308, "omega": 0, "left": 0, "right": 0}',
    b'{"t": %f, "seq": 0, "v": 0.5, "omega": 0, "left": 3, "right": 3, "boost": 1}',
    b'{"t": %f, "seq": 0, "v": 0.5, "left": 3, "right": 3}',
    b'{"t": %f, "seq": 0, "v": "fast", "omega": 0, "left": 3, "right": 3}',
    b'{"t": %f, "seq": -4, "v": 0.5, "omega": 0, "left": 3, "right": 3}',
    b'{"t": "now", "seq": 0, "v": 0.5, "omega": 0, "left": 3, "right": 3}',
    b'{"seq": 0, "v": 0.5, "omega": 0, "left": 3, "right": 3}',
    b"{" * 100_000,
    b'{"v": "' + b"x" * (1 << 20) + b'"}',
]


def test_invalid_payloads_never_move_and_are_counted(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Garbage, NaN, infinity, unknown/missing fields, wrong types: dropped, counted, no motion."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    start = backend.true_pose
    with running(driver):
        for p in BAD_PAYLOADS:
            op.put(KEYS.cmd("r1"), p.replace(b"%f", b"%f" % time.time()), congestion_control=BLOCK)
        op.delete(KEYS.cmd("r1"), congestion_control=BLOCK)
        n = len(BAD_PAYLOADS) + 1
        assert wait_until(lambda: driver.counters["cmd_invalid"] == n), driver.counters
        time.sleep(0.1)
    assert driver.counters["cmd_ok"] == 0
    assert backend.true_pose == start
    assert all(c[:2] == (0.0, 0.0) for c in backend.calls)


def test_stale_future_and_reordered_commands_dropped(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Commands older than cmd_timeout_ms, from the future, or older than the one in force."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    now = time.time()
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0, t=now - 0.5))
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0, t=now + 1.0))
    assert wait_until(lambda: driver.counters["cmd_stale"] == 1)
    assert wait_until(lambda: driver.counters["cmd_future"] == 1)
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    t_ok = time.time()
    assert put_cmd(driver, op, cmd(0.2, 0.0, t=t_ok))
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0, t=t_ok - 0.05))
    assert wait_until(lambda: driver.counters["cmd_reordered"] == 1)
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.2, 0.0))
    driver.shutdown()


def test_deadman_holds_zero_after_cmd_timeout(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """A command is used until cmd_timeout_ms after its t, then wheels are 0 until a new one."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    t_cmd = time.time()
    assert put_cmd(driver, op, cmd(0.5, 0.0, t=t_cmd))
    in_force = driver._cmd
    assert in_force is not None
    # The deadline is t + cmd_timeout_ms on the sender's clock, mapped to the monotonic clock.
    deadline_wall = in_force.expires - time.monotonic() + time.time()
    assert deadline_wall == pytest.approx(t_cmd + 0.3, abs=0.01)
    driver.tick(in_force.expires - 0.005)
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    assert not driver.state().deadman
    driver.tick(in_force.expires + 0.001)
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert driver.state().deadman
    driver.tick(in_force.expires + 0.5)
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert put_cmd(driver, op, cmd(0.1, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.1, 0.0))
    driver.shutdown()


def test_deadman_in_running_loop(net: tuple[zenoh.Session, zenoh.Session], tmp_path: Path) -> None:
    """When commands stop, the loop keeps the last one until its timeout, then zeroes the wheels."""
    s, op = net
    rec = tmp_path / "r.jsonl"
    driver = Driver(CFG, "r1", FakeBackend(CFG, 0), s, record=rec)
    connected(driver, op)
    with running(driver):
        t_last = 0.0
        for i in range(8):
            t_last = time.time()
            op.put(KEYS.cmd("r1"), cmd(0.3, 0.0, t=t_last, seq=i))
            time.sleep(0.05)
        assert wait_until(lambda: driver.state().deadman, 5.0)
        time.sleep(0.1)
    ticks = [r for r in records(rec) if r["event"] == "tick"]
    timeout = CFG.driver.cmd_timeout_ms / 1000.0
    after = [r for r in ticks if r["t"] > t_last + timeout + 0.002]
    assert after and all(r["sent"] == [0.0, 0.0] and r["deadman"] for r in after)
    # ... but not before: between the last command and its timeout the wheels kept turning.
    held = [r for r in ticks if t_last + 0.03 < r["t"] < t_last + timeout - 0.03]
    assert held and all(r["sent"] == pytest.approx(wheels_of(0.3, 0.0)) for r in held)


def test_estop_zeroes_in_callback_and_latches_until_resume(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Any put on estop zeroes the wheels from the callback; only resume + a new cmd move again."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    assert put_cmd(driver, op, cmd(0.5, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    n_calls = len(backend.calls)
    op.put(KEYS.estop, b"\xff arbitrary payload")
    assert wait_until(lambda: driver.counters["estops"] == 1)
    # No tick ran: the zero came from the subscriber callback, in a Zenoh thread.
    assert len(backend.calls) == n_calls + 1
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert backend.calls[-1][2] != threading.get_ident()
    assert driver.state().estopped
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0))
    assert wait_until(lambda: driver.counters["cmd_ignored"] == 1)
    for _ in range(3):
        driver.tick()
        assert backend.calls[-1][:2] == (0.0, 0.0)
    op.put(KEYS.resume, b"")
    assert wait_until(lambda: driver.counters["resumes"] == 1)
    assert not driver.state().estopped
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)  # no fresh command yet
    assert put_cmd(driver, op, cmd(0.2, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.2, 0.0))
    driver.shutdown()


def test_clamping_to_wheel_limits(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """Wheel speeds beyond [wheel_speed_min, wheel_speed_max] are clamped and counted."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    lo, hi = CFG.robot.wheel_speed_min, CFG.robot.wheel_speed_max
    for (v, om), expect in [
        ((5.0, 0.0), (hi, hi)),
        ((-5.0, 0.0), (lo, lo)),
        ((0.0, 20.0), (lo, hi)),
    ]:
        assert put_cmd(driver, op, cmd(v, om))
        driver.tick()
        assert backend.calls[-1][:2] == (expect[0], expect[1])
    assert driver.counters["cmd_clamped"] == 3
    assert put_cmd(driver, op, cmd(0.5, 0.0))  # within limits: untouched
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    assert driver.counters["cmd_clamped"] == 3
    driver.shutdown()


def test_backend_fault_stops_publishes_and_latches(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """A backend fault zeroes the wheels, shows in state, and holds until resume clears it."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    states = Collector(op, KEYS.state("r1"), DriverStateMsg)
    connected(driver, op)
    assert put_cmd(driver, op, cmd(0.5, 0.0))
    driver.tick()
    backend.inject_fault("overcurrent")
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert wait_until(lambda: any(m.fault == "overcurrent" for m in states.msgs))
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0))
    assert wait_until(lambda: driver.counters["cmd_ignored"] == 1)
    backend.clear_fault()  # the drive recovers by itself: the driver still holds
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert driver.state().fault == "overcurrent"
    op.put(KEYS.resume, b"{}")
    assert wait_until(lambda: driver.state().fault is None)
    assert put_cmd(driver, op, cmd(0.5, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    assert wait_until(lambda: states.msgs[-1].fault is None)
    driver.shutdown()


def test_unclearable_fault_keeps_robot_stopped(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """A resume while the backend is still faulted does not release the robot."""
    s, op = net

    class Stuck(SpyBackend):
        def clear_fault(self) -> bool:
            return False

    backend = Stuck(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    backend.inject_fault("encoder lost")
    driver.tick()
    driver.resume()
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0))
    assert wait_until(lambda: driver.counters["cmd_ignored"] == 1)
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    assert driver.state().fault == "encoder lost"
    driver.shutdown()


def test_liveliness_token_while_running(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """alive/<id> is present while the driver lives and gone after shutdown."""
    s, op = net
    driver = Driver(CFG, "r3", FakeBackend(CFG, 2), s)

    def alive() -> set[str]:
        return {str(r.ok.key_expr) for r in op.liveliness().get(KEYS.alive_wildcard) if r.ok}

    assert wait_until(lambda: KEYS.alive("r3") in alive())
    driver.shutdown()
    assert wait_until(lambda: KEYS.alive("r3") not in alive())


def test_published_messages_parse_with_t_and_seq(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """pose, wheels, obstacles and state parse; seq counts up by one; t is the wall clock."""
    s, op = net
    cols = {
        "pose": Collector(op, KEYS.pose("r1"), PoseMsg),
        "wheels": Collector(op, KEYS.wheels("r1"), WheelsMsg),
        "obstacles": Collector(op, KEYS.obstacles("r1"), ObstaclesMsg),
        "state": Collector(op, KEYS.state("r1"), DriverStateMsg),
    }
    time.sleep(0.3)
    driver = Driver(CFG, "r1", FakeBackend(CFG, 0), s)
    t0 = time.time()
    with running(driver):
        assert wait_until(lambda: all(len(c.items) >= 3 for c in cols.values()))
    t1 = time.time()
    for name, c in cols.items():
        seqs = [m.seq for m in c.msgs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), name
        assert all(t0 - 0.1 <= m.t <= t1 for m in c.msgs), name
    start = CFG.robots[0].start
    assert start is not None
    assert (cols["pose"].msgs[0].x, cols["pose"].msgs[0].y) == pytest.approx((start.x, start.y))
    # square4: the obstacle at (7, 0.9) is within 4 m of r1 at (3.35, -0.9)
    pts = cols["obstacles"].msgs[0].points
    assert len(pts) == 1 and math.hypot(pts[0][0] - 7.0, pts[0][1] - 0.9) == pytest.approx(0.3)
    assert cols["state"].msgs[0].backend == "fake"


def test_shutdown_zeroes_wheels_then_closes_backend(
    net: tuple[zenoh.Session, zenoh.Session], tmp_path: Path
) -> None:
    """stop() ends the loop; the wheels are zeroed before the backend is closed."""
    s, op = net
    backend = SpyBackend(CFG, 0)
    rec = tmp_path / "r.jsonl"
    driver = Driver(CFG, "r1", backend, s, record=rec)
    connected(driver, op)
    with running(driver):
        for i in range(5):
            op.put(KEYS.cmd("r1"), cmd(0.5, 0.0, seq=i))
            time.sleep(0.03)
        assert wait_until(lambda: backend.calls[-1][0] > 0)
    assert backend.closed
    assert backend.calls[-1][:2] == (0.0, 0.0)
    last = records(rec)[-1]
    assert last["event"] == "shutdown" and last["sent"] == [0.0, 0.0]
    assert last["applied"] == [0.0, 0.0]


def test_loss_drops_commands(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """With loss_pct 100 every command is lost: counted, and the robot never moves."""
    s, op = net
    backend = SpyBackend(CFG, 0, loss_pct=100.0)
    driver = Driver(CFG, "r1", backend, s)
    start = backend.true_pose
    with running(driver):
        assert wait_until(lambda: driver.counters["ticks"] > 0)
        time.sleep(0.3)
        for i in range(10):
            op.put(KEYS.cmd("r1"), cmd(0.5, 0.0, seq=i))
        assert wait_until(lambda: driver.counters["cmd_lost"] >= 10)
    assert driver.counters["cmd_ok"] == 0
    assert backend.true_pose == start


def test_pose_latency_delays_publication(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """With pose_latency_ms, poses arrive at least that late and keep their measurement t."""
    s, op = net
    poses = Collector(op, KEYS.pose("r1"), PoseMsg)
    time.sleep(0.3)
    driver = Driver(CFG, "r1", FakeBackend(CFG, 0), s, pose_latency_ms=150.0)
    with running(driver):
        assert wait_until(lambda: len(poses.items) >= 5)
    ages = [recv - m.t for recv, m in poses.items]
    assert min(ages) >= 0.15


def test_random_bytes_never_move(net: tuple[zenoh.Session, zenoh.Session]) -> None:
    """Hypothesis: random bytes and random JSON-ish text as commands never raise or move."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    s, _ = net
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    fields = st.sampled_from(["t", "seq", "v", "omega", "left", "right", "tick", "x", ""])
    values = st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(),
        st.text(max_size=5),
        st.none(),
        st.booleans(),
    )
    json_like = st.dictionaries(fields, values, max_size=7).map(
        lambda d: json.dumps(d, allow_nan=True).encode()
    )

    @settings(max_examples=150, deadline=None)
    @given(st.one_of(st.binary(max_size=200), json_like))
    def check(payload: bytes) -> None:
        assert driver.offer_command(payload) is False
        driver.tick()
        assert backend.calls[-1][:2] == (0.0, 0.0)

    start = backend.true_pose
    check()
    assert backend.true_pose == start
    assert driver.counters["cmd_ok"] == 0
    driver.shutdown()


def test_an_estop_during_a_slow_resume_stays_latched_and_nothing_moves(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """A resume whose fault reset blocks; an e-stop put meanwhile must survive the resume."""
    s, op = net
    in_reset, release = threading.Event(), threading.Event()

    class SlowReset(SpyBackend):
        def clear_fault(self) -> bool:
            in_reset.set()
            release.wait(10.0)  # a drive's fault reset taking its time
            return super().clear_fault()

    backend = SlowReset(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    connected(driver, op)
    backend.inject_fault("overcurrent")
    driver.tick()
    resumer = threading.Thread(target=driver.resume)
    resumer.start()
    assert in_reset.wait(5.0)
    op.put(KEYS.estop, b"")  # lands while the reset runs (the callback waits for the backend)
    assert wait_until(lambda: driver.counters["estops"] == 1)
    release.set()
    resumer.join(10.0)
    assert driver.state().estopped and driver.state().fault is None
    op.put(KEYS.cmd("r1"), cmd(0.5, 0.0))
    assert wait_until(lambda: driver.counters["cmd_ignored"] >= 1)
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    op.put(KEYS.resume, b"")
    assert wait_until(lambda: not driver.state().estopped)
    assert put_cmd(driver, op, cmd(0.5, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    driver.shutdown()


def test_a_backend_without_a_sensor_publishes_no_obstacle_points(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """scan() None: nothing on robot/<id>/obstacles (the key is left to a sensor process)."""
    s, op = net
    cfg = make_config(fake={"lidar": False})
    obstacles = Collector(op, KEYS.obstacles("r1"), ObstaclesMsg)
    poses = Collector(op, KEYS.pose("r1"), PoseMsg)
    driver = Driver(cfg, "r1", FakeBackend(cfg, 0), s)
    connected(driver, op)
    for _ in range(10):
        driver.tick()
    assert wait_until(lambda: len(poses.msgs) >= 10)
    assert obstacles.msgs == []
    driver.shutdown()


def test_several_drivers_in_one_loop_a_faulted_robot_stops_alone(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """run_drivers: one loop for r1 and r2; r2's backend faults, r1 goes on moving."""
    s, op = net
    b1, b2 = SpyBackend(CFG, 0), SpyBackend(CFG, 1)
    d1, d2 = Driver(CFG, "r1", b1, s), Driver(CFG, "r2", b2, s)
    connected(d1, op)
    connected(d2, op)
    stop = threading.Event()
    th = threading.Thread(target=run_drivers, args=([d1, d2], 50.0, stop), daemon=True)
    th.start()
    try:
        assert put_cmd(d1, op, cmd(0.5, 0.0)) and put_cmd(d2, op, cmd(0.5, 0.0))
        assert wait_until(lambda: b1.calls[-1][0] > 0 and b2.calls[-1][0] > 0)
        b2.inject_fault("overcurrent")
        assert wait_until(lambda: d2.state().fault == "overcurrent")
        n = len(b1.calls)
        op.put(KEYS.cmd("r1"), cmd(0.6, 0.0))
        assert wait_until(lambda: len(b1.calls) > n + 5)
        assert b1.calls[-1][:2] == pytest.approx(wheels_of(0.6, 0.0))
        assert b2.calls[-1][:2] == (0.0, 0.0) and d1.state().fault is None
    finally:
        stop.set()
        th.join(5.0)
    assert not th.is_alive()
    assert b1.closed and b2.closed and b1.calls[-1][:2] == (0.0, 0.0)


class SlowStepBackend(FakeBackend):
    """The fake, its step taking 4 ms (a slow bus): later robots of a turn run later."""

    def step(self, now: float) -> None:
        time.sleep(0.004)
        super().step(now)


def test_every_robot_of_a_turn_stamps_the_turn_s_instant(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """run_drivers: the 4th robot runs 12+ ms into the turn; its pose has the turn's stamp."""
    s, op = net
    ids = CFG.robot_ids()
    drivers = [Driver(CFG, rid, SlowStepBackend(CFG, i), s) for i, rid in enumerate(ids)]
    for d in drivers:
        connected(d, op)
    poses = {rid: Collector(op, KEYS.pose(rid), PoseMsg) for rid in ids}
    stop = threading.Event()
    th = threading.Thread(target=run_drivers, args=(drivers, 20.0, stop), daemon=True)
    th.start()
    try:
        assert wait_until(lambda: all(len(c.msgs) >= 8 for c in poses.values()))
    finally:
        stop.set()
        th.join(5.0)
    by_seq = [{m.seq: m.t for m in poses[rid].msgs} for rid in ids]
    common = set.intersection(*(set(b) for b in by_seq))
    assert len(common) >= 6
    for seq in common:  # the same turn: the same instant, to the clocks' reading
        stamps = [b[seq] for b in by_seq]
        assert max(stamps) - min(stamps) < 1e-3, stamps


# --- nothing fails silently (issue 20) --------------------------------------------------------
class WallClock:
    """A settable wall clock [s] for the driver (commands' ages, published stamps)."""

    def __init__(self) -> None:
        self.now = time.time()

    def __call__(self) -> float:
        return self.now


def test_a_wall_clock_step_back_never_blocks_new_commands(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """Clocks step back 60 s: once the last command expired, the new (older-stamped) one moves."""
    s, op = net
    wall = WallClock()
    backend = SpyBackend(CFG, 0)
    driver = Driver(CFG, "r1", backend, s, wall_clock=wall)
    connected(driver, op)
    assert put_cmd(driver, op, cmd(0.5, 0.0, t=wall.now))
    in_force = driver._cmd
    assert in_force is not None
    driver.tick(in_force.expires - 0.01)
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    # chrony steps both machines' clocks back by 60 s: the daemon's stamps go back with them
    wall.now -= 60.0
    op.put(KEYS.cmd("r1"), cmd(0.2, 0.0, t=wall.now))  # the last one is still in force
    assert wait_until(lambda: driver.counters["cmd_reordered"] == 1)
    while time.monotonic() < in_force.expires:  # the last command expires (300 ms)
        time.sleep(0.01)
    assert put_cmd(driver, op, cmd(0.2, 0.0, t=wall.now))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.2, 0.0))
    assert driver.counters["cmd_reordered"] == 1
    driver.shutdown()


NEAR = [{"circle": {"center": [3.35, 0.2], "radius": 0.3}}]  # 0.8 m from r1's start


def test_a_dead_fake_lidar_publishes_no_points_and_reports_sensor_stale(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """fail_lidar(): no obstacle points after it, state sensor_stale with sensor and its age."""
    s, op = net
    cfg = make_config(obstacles=NEAR, fake={"lidar_hz": 1000.0})  # a scan every tick
    wall = WallClock()
    backend = FakeBackend(cfg, 0)
    obstacles = Collector(op, KEYS.obstacles("r1"), ObstaclesMsg)
    driver = Driver(cfg, "r1", backend, s, wall_clock=wall)
    connected(driver, op)
    mono = time.monotonic()
    for _ in range(5):
        mono += 0.02
        wall.now += 0.02
        driver.tick(mono)
    st = driver.state()
    assert (st.sensing, st.sensor_stale, st.sensor) == (True, False, "fake lidar")
    assert st.sensor_age_ms == pytest.approx(0.0, abs=1e-3)
    assert wait_until(lambda: len(obstacles.msgs) == 5)
    assert [m.t for m in obstacles.msgs] == pytest.approx(
        [wall.now - 0.02 * k for k in range(4, -1, -1)], rel=0.0, abs=1e-5
    )
    backend.fail_lidar()
    t_fail = wall.now
    for _ in range(30):  # 0.6 s of ticks without a scan
        mono += 0.02
        wall.now += 0.02
        driver.tick(mono)
    st = driver.state()
    assert st.sensor_stale and st.sensor == "fake lidar"
    assert st.sensor_age_ms == pytest.approx(600.0, abs=1e-3)
    time.sleep(0.3)
    assert all(m.t <= t_fail for m in obstacles.msgs) and len(obstacles.msgs) == 5
    backend.restore_lidar()
    mono += 0.02
    wall.now += 0.02
    driver.tick(mono)
    assert not driver.state().sensor_stale
    assert wait_until(lambda: len(obstacles.msgs) == 6)
    driver.shutdown()


def test_the_fake_lidar_is_published_once_per_scan_at_its_rate(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """fake.lidar_hz 10 at a 50 Hz driver: a scan every 5th tick, never stale between scans."""
    s, op = net
    cfg = make_config(obstacles=NEAR)
    assert cfg.fake.lidar_hz == 10.0  # the default
    wall = WallClock()
    obstacles = Collector(op, KEYS.obstacles("r1"), ObstaclesMsg)
    driver = Driver(cfg, "r1", FakeBackend(cfg, 0), s, wall_clock=wall)
    connected(driver, op)
    mono = time.monotonic()
    for _ in range(50):  # 1 s of ticks
        mono += 0.02
        wall.now += 0.02
        driver.tick(mono)
        st = driver.state()
        assert not st.sensor_stale and st.sensor_age_ms is not None
        assert st.sensor_age_ms <= 100.0 + 1e-6
    time.sleep(0.3)
    assert 9 <= len(obstacles.msgs) <= 11
    stamps = [m.t for m in obstacles.msgs]
    assert stamps == sorted(set(stamps))  # each scan once
    driver.shutdown()


class LateScanBackend(FakeBackend):
    """The fake, its lidar's scans reaching the backend 150 ms after they were taken."""

    def read_scan(self) -> Scan | None:
        sc = super().read_scan()
        return None if sc is None else Scan(points=sc.points, t=sc.t - 0.15)


def test_obstacle_points_carry_the_stamp_of_their_scan(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """A scan taken 150 ms before the tick: its points are stamped then, not at publishing."""
    s, op = net
    cfg = make_config(obstacles=NEAR, fake={"lidar_hz": 1000.0})  # a scan every tick
    wall = WallClock()
    obstacles = Collector(op, KEYS.obstacles("r1"), ObstaclesMsg)
    driver = Driver(cfg, "r1", LateScanBackend(cfg, 0), s, wall_clock=wall)
    connected(driver, op)
    mono = time.monotonic()
    published = []
    for _ in range(3):
        mono += 0.02
        wall.now += 0.02
        driver.tick(mono)
        published.append(wall.now)
    assert wait_until(lambda: len(obstacles.msgs) == 3)
    assert [m.t for m in obstacles.msgs] == pytest.approx(
        [w - 0.15 for w in published], rel=0.0, abs=1e-5
    )
    assert driver.state().sensor_age_ms == pytest.approx(150.0, abs=1e-3)
    driver.shutdown()


def test_a_required_sensor_without_one_in_the_backend_is_watched_on_the_obstacles_key(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """sensing.required, no lidar: stale until a sensor process's points come, stale again after."""
    s, op = net
    data = yaml.safe_load(SQUARE4.read_text())
    data["fake"] = {"lidar": False}
    data["robots"][0]["sensing"] = {"required": True}
    cfg = parse_config(data)
    wall = WallClock()
    d1 = Driver(cfg, "r1", FakeBackend(cfg, 0), s, wall_clock=wall)
    d2 = Driver(cfg, "r2", FakeBackend(cfg, 1), s, wall_clock=wall)
    st = d1.state()
    assert (st.sensing, st.sensor_stale, st.sensor_age_ms) == (True, True, None)
    assert st.sensor == f"points on {KEYS.obstacles('r1')}"
    st2 = d2.state()  # neither required nor a lidar: not sensing
    assert (st2.sensing, st2.sensor_stale, st2.sensor, st2.sensor_age_ms) == (
        False,
        False,
        None,
        None,
    )
    msg = {"t": wall.now - 0.1, "seq": 0, "points": [[5.0, 1.0]]}
    assert wait_until(
        lambda: (op.put(KEYS.obstacles("r1"), json.dumps(msg)), not d1.state().sensor_stale)[1]
    )
    assert d1.state().sensor_age_ms == pytest.approx(100.0, abs=1e-3)
    wall.now += 0.45  # 550 ms after the sensor process's last points
    st = d1.state()
    assert st.sensor_stale and st.sensor_age_ms == pytest.approx(550.0, abs=1e-3)
    for d in (d1, d2):
        d.shutdown()


def test_a_backend_hold_zeroes_the_wheels_without_latching(
    net: tuple[zenoh.Session, zenoh.Session],
) -> None:
    """BackendStatus.hold: zero while it is set, named in state.warnings; then moves, no resume."""
    s, _ = net

    class Holding(SpyBackend):
        hold: str | None = None

        def status(self) -> BackendStatus:
            st = super().status()
            st.hold = self.hold
            return st

    backend = Holding(CFG, 0)
    driver = Driver(CFG, "r1", backend, s)
    assert driver.offer_command(cmd(0.5, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    backend.hold = "odometry silent"
    driver.tick()
    assert backend.calls[-1][:2] == (0.0, 0.0)
    st = driver.state()
    assert "odometry silent" in st.warnings and st.fault is None and not st.estopped
    backend.hold = None
    assert driver.offer_command(cmd(0.5, 0.0))
    driver.tick()
    assert backend.calls[-1][:2] == pytest.approx(wheels_of(0.5, 0.0))
    assert driver.state().warnings == []
    driver.shutdown()
