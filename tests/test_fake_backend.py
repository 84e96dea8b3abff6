"""Tests of the loopback fake backend (drivers/backends/fake.py)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drivers.backends.base import get_backend
from drivers.backends.fake import FakeBackend
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"


def make_config(**top: Any) -> FleetConfig:
    """square4.yaml with ``top`` over it; the drive's watchdog off unless ``fake`` sets it.

    These tests give a command once and integrate for seconds.
    """
    data = yaml.safe_load(SQUARE4.read_text())
    fake = {"drive_timeout_ms": 0.0, **(data.get("fake") or {}), **top.pop("fake", {})}
    data.update(top, fake=fake)
    return parse_config(data)


class Clock:
    """A settable clock [s] shared by the test and the backend."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def fake(
    config: FleetConfig | None = None, index: int = 0, **opts: Any
) -> tuple[FakeBackend, Clock]:
    clock = Clock()
    b = FakeBackend(config or make_config(), index, clock=clock, **opts)
    b.open()
    b.step(clock.now)
    return b, clock


def advance(b: FakeBackend, clock: Clock, duration: float, dt: float = 0.02) -> None:
    n = round(duration / dt)
    for _ in range(n):
        clock.now += dt
        b.step(clock.now)


def test_registered_as_fake() -> None:
    """get_backend("fake") returns the fake backend class."""
    assert get_backend("fake") is FakeBackend


def test_starts_at_start_pose_at_rest() -> None:
    """Before any command the robot is at its configured start pose, wheels at zero."""
    cfg = make_config()
    b, clock = fake(cfg, 1)
    start = cfg.robots[1].start
    assert start is not None
    assert b.true_pose == pytest.approx(start.as_tuple())
    advance(b, clock, 1.0)
    assert b.true_pose == pytest.approx(start.as_tuple())
    assert b.applied_wheels == (0.0, 0.0)


def test_straight_line_exact() -> None:
    """Equal wheel speeds move the robot along its heading by r * w * T, heading unchanged."""
    cfg = make_config()
    b, clock = fake(cfg, 0)
    x0, y0, th0 = b.true_pose
    w, duration = 2.0, 1.5
    b.set_wheel_speeds(w, w)
    advance(b, clock, duration)
    d = cfg.robot.wheel_radius * w * duration
    x, y, th = b.true_pose
    assert x == pytest.approx(x0 + d * math.cos(th0), abs=1e-12)
    assert y == pytest.approx(y0 + d * math.sin(th0), abs=1e-12)
    assert th == pytest.approx(th0, abs=1e-12)


def test_arc_exact_and_independent_of_tick() -> None:
    """Unequal wheel speeds follow the exact circular arc, whatever the tick length."""
    cfg = make_config()
    r, b_ = cfg.robot.wheel_radius, cfg.robot.track
    wl, wr, duration = 1.0, 3.0, 2.0
    v, om = r * (wl + wr) / 2.0, r * (wr - wl) / b_
    ends = []
    for dt in (0.02, 0.1, 0.5):
        be, clock = fake(cfg, 2)
        x0, y0, th0 = be.true_pose
        be.set_wheel_speeds(wl, wr)
        advance(be, clock, duration, dt)
        ends.append(be.true_pose)
    th1 = th0 + om * duration
    expect = (
        x0 + v / om * (math.sin(th1) - math.sin(th0)),
        y0 - v / om * (math.cos(th1) - math.cos(th0)),
        math.atan2(math.sin(th1), math.cos(th1)),
    )
    for end in ends:
        assert end == pytest.approx(expect, abs=1e-9)


def test_wheel_feedback_and_angles() -> None:
    """Feedback reports the speeds in effect and wheel angles accumulated over time [rad]."""
    b, clock = fake()
    b.set_wheel_speeds(-1.0, 2.5)
    advance(b, clock, 0.4)
    fb = b.read_wheel_speeds()
    assert fb is not None
    assert (fb.left, fb.right) == (-1.0, 2.5)
    assert fb.left_pos == pytest.approx(-0.4)
    assert fb.right_pos == pytest.approx(1.0)
    assert fb.t == clock.now


def test_lidar_closest_point_within_range() -> None:
    """The scan holds the closest point of each obstacle within sensing_range, nothing else."""
    cfg = make_config(
        robots=[
            {"id": "a", "start": {"x": 0.0, "y": 0.0}},
            {"id": "b", "start": {"x": 20.0, "y": 0.0}},
        ],
        formation={"shape": [[1, 0], [-1, 0]]},
        obstacles=[
            {"circle": {"center": [3.0, 4.0], "radius": 1.0}},  # 4 m from a: seen
            {"polygon": [[-2, -1], [-1, -1], [-1, 1], [-2, 1]]},  # 1 m from a: seen
            {"circle": {"center": [10.0, 0.0], "radius": 0.5}},  # 9.5 m: out of range
        ],
        safety={"individual": 0.4, "team": 2.5, "sensing_range": 4.5},
    )
    b, _ = fake(cfg, 0)
    pts = b.scan()
    assert pts.shape == (2, 2)
    found = sorted(map(tuple, np.round(pts, 9)))
    assert found == sorted([(-1.0, 0.0), (2.4, 3.2)])
    far, _ = fake(cfg, 1)  # at x=20: nothing within 4.5 m
    assert far.scan().shape == (0, 2)


def test_lidar_follows_true_pose() -> None:
    """Moving towards an obstacle makes its point appear once within range."""
    cfg = make_config(
        robots=[
            {"id": "a", "start": {"x": 0.0, "y": 0.0}},
            {"id": "b", "start": {"x": 0.0, "y": 5.0}},
        ],
        formation={"shape": [[1, 0], [-1, 0]]},
        obstacles=[{"circle": {"center": [6.0, 0.0], "radius": 0.5}}],
        safety={"individual": 0.4, "team": 2.5, "sensing_range": 4.0},
    )
    b, clock = fake(cfg, 0)
    assert b.scan().shape == (0, 2)
    b.set_wheel_speeds(4.0, 4.0)  # 0.66 m/s
    advance(b, clock, 3.0)
    pts = b.scan()
    assert pts.shape == (1, 2)
    assert pts[0] == pytest.approx([5.5, 0.0], abs=1e-9)


def test_latency_delays_commands() -> None:
    """A command takes effect latency_ms after it was given, not before."""
    cfg = make_config()
    b, clock = fake(cfg, 0, latency_ms=100.0)
    x0 = b.true_pose[0]
    th0 = b.true_pose[2]
    b.set_wheel_speeds(3.0, 3.0)
    advance(b, clock, 0.08)
    assert b.true_pose[0] == x0
    assert b.applied_wheels == (0.0, 0.0)
    advance(b, clock, 0.12)  # 0.2 s after the command: moved for 0.1 s
    d = cfg.robot.wheel_radius * 3.0 * 0.1
    assert b.true_pose[0] == pytest.approx(x0 + d * math.cos(th0), abs=1e-9)
    assert b.applied_wheels == (3.0, 3.0)
    b.set_wheel_speeds(0.0, 0.0)  # the stop is delayed just as much
    advance(b, clock, 0.06)
    assert b.applied_wheels == (3.0, 3.0)
    advance(b, clock, 0.06)
    assert b.applied_wheels == (0.0, 0.0)


def test_no_latency_switches_at_the_command() -> None:
    """Without latency a command given between steps takes effect from that moment on."""
    cfg = make_config()
    b, clock = fake(cfg, 0)
    x0, _, th0 = b.true_pose
    clock.now += 0.01
    b.set_wheel_speeds(2.0, 2.0)  # given at +0.01 s, the next step is at +0.02 s
    clock.now += 0.01
    b.step(clock.now)
    d = cfg.robot.wheel_radius * 2.0 * 0.01
    assert b.true_pose[0] == pytest.approx(x0 + d * math.cos(th0), abs=1e-12)


@pytest.mark.parametrize("pct", [0.0, 20.0, 100.0])
def test_loss_rate(pct: float) -> None:
    """lose_command drops about loss_pct percent of commands and counts them."""
    b, _ = fake(loss_pct=pct, seed=7)
    n = 4000
    lost = sum(b.lose_command() for _ in range(n))
    assert abs(lost / n - pct / 100.0) < 0.03
    st = b.status()
    assert st.counters == {"commands": n, "commands_lost": lost, "drive_timeouts": 0}


def test_loss_is_reproducible_with_seed() -> None:
    """The same seed loses the same commands."""
    a, _ = fake(loss_pct=50.0, seed=3)
    b, _ = fake(loss_pct=50.0, seed=3)
    assert [a.lose_command() for _ in range(200)] == [b.lose_command() for _ in range(200)]


def test_pose_noise_sigma() -> None:
    """pose() adds zero-mean position noise of the configured sigma; true_pose stays exact."""
    sigma = 0.05
    b, _ = fake(pose_noise=sigma, seed=1)
    truth = np.array(b.true_pose)
    samples = np.array([b.pose() for _ in range(4000)])
    err = samples - truth
    assert np.std(err[:, 0]) == pytest.approx(sigma, rel=0.1)
    assert np.std(err[:, 1]) == pytest.approx(sigma, rel=0.1)
    assert abs(np.mean(err[:, 0])) < 0.005
    assert np.all(err[:, 2] == 0.0)
    assert b.true_pose == tuple(truth)


def test_options_from_config_and_override() -> None:
    """config.fake provides defaults; keyword options override them."""
    cfg = make_config(fake={"pose_noise": 0.1, "latency_ms": 50, "loss_pct": 10, "seed": 2})
    b = FakeBackend(cfg, 0)
    assert (b.pose_noise, b.latency_s, b.loss_pct) == (0.1, 0.05, 10.0)
    c = FakeBackend(cfg, 0, latency_ms=0, loss_pct=0.0)
    assert (c.latency_s, c.loss_pct) == (0.0, 0.0)


@pytest.mark.parametrize(
    "opts",
    [
        {"loss_pct": 120.0},
        {"latency_ms": -1},
        {"pose_noise": float("nan")},
        {"latency_ms": "x"},
        {"lidar_fail_after_m": -0.5},
        {"lidar_fail_after_s": "soon"},
    ],
)
def test_bad_options_rejected(opts: dict[str, Any]) -> None:
    """An out-of-range or non-numeric option raises ConfigError."""
    with pytest.raises(ConfigError):
        FakeBackend(make_config(), 0, **opts)


def test_missing_start_pose_rejected() -> None:
    """A robot without a start pose cannot be faked."""
    cfg = make_config(
        robots=[{"id": "a"}, {"id": "b", "start": {"x": 1.0, "y": 0.0}}],
        formation={"shape": [[1, 0], [-1, 0]]},
    )
    with pytest.raises(ConfigError, match="start"):
        FakeBackend(cfg, 0)


def test_injected_fault_stops_and_latches() -> None:
    """An injected fault zeroes the wheels, ignores commands, and clears on clear_fault."""
    b, clock = fake()
    b.set_wheel_speeds(2.0, 2.0)
    advance(b, clock, 0.1)
    b.inject_fault("drive fault")
    assert b.status().fault == "drive fault"
    assert b.applied_wheels == (0.0, 0.0)
    p = b.true_pose
    b.set_wheel_speeds(2.0, 2.0)
    advance(b, clock, 0.2)
    assert b.true_pose == p
    assert b.clear_fault() is True
    assert b.status().fault is None
    b.set_wheel_speeds(2.0, 2.0)
    advance(b, clock, 0.1)
    assert b.true_pose != p


def test_close_zeroes_wheels() -> None:
    """close() commands zero wheel speeds; closing twice is harmless."""
    b, clock = fake()
    b.set_wheel_speeds(2.0, 2.0)
    advance(b, clock, 0.1)
    b.close()
    advance(b, clock, 0.1)
    assert b.applied_wheels == (0.0, 0.0)
    b.close()


def test_lidar_off_is_a_backend_without_a_sensor() -> None:
    """fake.lidar false: scan() is None (no sensor), even next to an obstacle."""
    cfg = make_config(
        obstacles=[{"circle": {"center": [3.35, 0.2], "radius": 0.3}}], fake={"lidar": False}
    )
    b, _ = fake(cfg, 0)
    assert b.scan() is None and b.read_scan() is None and b.sensor() is None
    on, _ = fake(make_config(obstacles=[{"circle": {"center": [3.35, 0.2], "radius": 0.3}}]), 0)
    assert on.scan() is not None and len(on.scan()) == 1
    assert on.sensor() == "fake lidar"


# --- a lidar that dies on purpose (issue 20, point 2) -----------------------------------------
NEAR = [{"circle": {"center": [3.35, 0.2], "radius": 0.3}}]  # 0.8 m from r1's start


def test_scans_are_stamped_with_the_step_they_were_taken_at() -> None:
    """read_scan(): the points at the true pose and t = the last step's time."""
    b, clock = fake(make_config(obstacles=NEAR))
    advance(b, clock, 0.1)
    sc = b.read_scan()
    assert sc is not None and sc.t == clock.now and len(sc.points) == 1


def test_fail_lidar_keeps_the_last_scan_with_its_old_stamp_until_restored() -> None:
    """fail_lidar(): no new scan (same t however long it runs); restore_lidar(): fresh again."""
    b, clock = fake(make_config(obstacles=NEAR))
    first = b.read_scan()
    assert first is not None and not b.lidar_failed
    b.fail_lidar()
    b.set_wheel_speeds(2.0, 2.0)
    advance(b, clock, 1.0)
    again = b.read_scan()
    assert again is first and b.lidar_failed  # not an empty scan, not a fresh stamp
    b.restore_lidar()
    fresh = b.read_scan()
    assert fresh is not None and fresh.t == clock.now and fresh.t > first.t


def test_lidar_fails_after_the_configured_distance() -> None:
    """fake.lidar_fail_after_m: fresh scans until the robot truly travelled that far."""
    cfg = make_config(obstacles=NEAR, fake={"lidar_fail_after_m": 0.2, "lidar_hz": 1000.0})
    b, clock = fake(cfg)  # (a scan at every 20 ms step)
    start = b.true_pose[:2]
    b.set_wheel_speeds(2.0, 2.0)  # 0.33 m/s
    last = None
    while math.dist(b.true_pose[:2], start) < 0.19:
        advance(b, clock, 0.02)
        sc = b.read_scan()
        assert sc is not None and sc.t == clock.now  # still scanning
        last = sc
    advance(b, clock, 0.1)
    gone = b.read_scan()
    assert b.lidar_failed and gone is not None and gone.t < clock.now
    assert last is not None and gone.t - last.t <= 0.1


def test_the_lidar_scans_at_its_rate_and_gives_the_same_scan_between() -> None:
    """fake.lidar_hz: one new scan per period of the clock; between, the last one, its stamp."""
    for hz in (10.0, 25.0):
        b, clock = fake(make_config(obstacles=NEAR, fake={"lidar_hz": hz}))
        b.set_wheel_speeds(2.0, 2.0)
        stamps = []
        for _ in range(200):  # 4 s of 20 ms steps
            advance(b, clock, 0.02)
            sc = b.read_scan()
            assert sc is not None and sc.t <= clock.now
            stamps.append(sc.t)
        new = sorted(set(stamps))
        assert len(new) == pytest.approx(4.0 * hz, abs=1)
        gaps = np.diff(new)
        assert gaps.min() >= 1.0 / hz - 0.02 - 1e-9 and gaps.max() <= 1.0 / hz + 0.02 + 1e-9
    slow = make_config(fake={"lidar_hz": 1.5})  # a config for other backends: not refused
    with pytest.raises(ConfigError, match="lidar_hz"):
        FakeBackend(slow, 0)  # every scan stale before the next (500 ms)
    with pytest.raises(ConfigError, match="lidar_hz"):
        FakeBackend(make_config(), 0, lidar_hz=1.5)  # the keyword option, checked alike
    FakeBackend(make_config(fake={"lidar_hz": 1.5, "lidar": False}), 0)  # no lidar: no rate


def test_lidar_fails_after_the_configured_time_option_over_config() -> None:
    """lidar_fail_after_s (keyword option over fake.lidar_fail_after_s) counts from step 1."""
    cfg = make_config(obstacles=NEAR, fake={"lidar_fail_after_s": 100.0})
    b, clock = fake(cfg, lidar_fail_after_s=0.3)
    advance(b, clock, 0.28)
    assert b.read_scan() is not None and not b.lidar_failed
    advance(b, clock, 0.04)
    sc = b.read_scan()
    assert b.lidar_failed and sc is not None and sc.t < clock.now


def test_the_drive_stops_on_its_own_without_commands() -> None:
    """No command for drive_timeout_ms: the motors stop at that moment; a command moves again."""
    cfg = make_config(fake={"drive_timeout_ms": 400.0})
    b, clock = fake(cfg, 0)
    x0, y0, _ = b.true_pose
    w = 2.0
    b.set_wheel_speeds(w, w)
    clock.now += 1.5  # the driver process did not run for 1.5 s (a starved machine)
    b.step(clock.now)
    d = cfg.robot.wheel_radius * w * 0.4  # it moved for 0.4 s, then its drive stopped it
    x, y, _ = b.true_pose
    assert math.hypot(x - x0, y - y0) == pytest.approx(d, abs=1e-12)
    assert b.applied_wheels == (0.0, 0.0)
    assert b.status().counters["drive_timeouts"] == 1
    b.set_wheel_speeds(w, w)  # the driver is back: it moves again
    advance(b, clock, 0.2)
    assert b.applied_wheels == (w, w)
    x2, y2, _ = b.true_pose
    assert math.hypot(x2 - x, y2 - y) == pytest.approx(cfg.robot.wheel_radius * w * 0.2, abs=1e-9)


def test_commands_every_tick_never_trip_the_drive_watchdog() -> None:
    """A driver that commands every tick drives on; the watchdog is never within 3 ticks."""
    cfg = make_config(fake={"drive_timeout_ms": 1.0}, driver={"rate_hz": 50.0})
    b, clock = fake(cfg, 0)
    for _ in range(100):
        b.set_wheel_speeds(1.0, 1.0)
        clock.now += 0.02
        b.step(clock.now)
    assert b.applied_wheels == (1.0, 1.0)
    assert b.status().counters["drive_timeouts"] == 0
