"""Tests of the driver's pose sources (drivers/localization.py)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh

from drivers.backends.base import MotorBackend, WheelFeedback
from drivers.backends.fake import FakeBackend
from drivers.localization import (
    BackendPoseSource,
    ExternalPoseSource,
    Odometry,
    OdometrySource,
    ReanchoredOdometry,
    between,
    compose,
    inverse,
    make_pose_source,
)
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError
from fleetd.runtime.keys import Keys, PoseMsg
from tests.zenoh_util import client_conf, free_port, router

SQUARE4 = Path(__file__).resolve().parents[1] / "config" / "square4.yaml"


def make_config(**top: Any) -> FleetConfig:
    data = yaml.safe_load(SQUARE4.read_text())
    data.update(top)
    return parse_config(data)


class Clock:
    def __init__(self, now: float = 50.0) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


class NoPoseBackend(MotorBackend):
    """A hardware-like backend: wheel feedback only, no pose of its own."""

    def _open_internal(self) -> None:
        pass

    def _set_internal(self, left: float, right: float) -> None:
        pass

    def _read_internal(self) -> WheelFeedback | None:
        return None


def wait_until(pred: Callable[[], bool], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def drive(
    b: FakeBackend, clock: Clock, wheels: list[tuple[float, float, float]], dt: float = 0.02
) -> list[WheelFeedback]:
    """Run (left, right, duration) segments on the fake, returning the feedback per step."""
    out = []
    for wl, wr, dur in wheels:
        b.set_wheel_speeds(wl, wr)
        for _ in range(round(dur / dt)):
            clock.now += dt
            b.step(clock.now)
            fb = b.read_wheel_speeds()
            assert fb is not None
            out.append(fb)
    return out


def test_compose_applies_robot_frame_increment() -> None:
    """compose() turns a robot-frame increment into the world frame."""
    p = compose((1.0, 2.0, math.pi / 2), (0.5, 0.1, 0.2))
    assert p == pytest.approx([1.0 - 0.1, 2.0 + 0.5, math.pi / 2 + 0.2])


def test_odometry_matches_fake_exactly() -> None:
    """Odometry from wheel angles reproduces the fake's exact pose on piecewise-constant wheels."""
    cfg = make_config()
    clock = Clock()
    b = FakeBackend(cfg, 0, clock=clock)
    b.open()
    b.step(clock.now)
    odo = Odometry(b.true_pose, cfg.robot.wheel_radius, cfg.robot.track)
    odo.advance(b.read_wheel_speeds())
    for fb in drive(b, clock, [(2.0, 2.0, 0.5), (1.0, 3.0, 1.0), (-2.0, 1.0, 0.4)]):
        odo.advance(fb)
    assert tuple(odo.pose) == pytest.approx(b.true_pose, abs=1e-9)
    assert odo.invalid == 0


def test_odometry_from_speeds_only() -> None:
    """Without wheel angles, odometry integrates the measured speeds."""
    r, b_ = 0.1, 0.5
    odo = Odometry((0.0, 0.0, 0.0), r, b_)
    t = 0.0
    for _ in range(101):
        odo.advance(WheelFeedback(left=5.0, right=5.0, t=t))
        t += 0.01
    assert odo.pose == pytest.approx([0.5 * 1.0, 0.0, 0.0])


def test_odometry_rejects_bad_feedback() -> None:
    """NaN feedback and time going backwards are counted and not integrated."""
    odo = Odometry((0.0, 0.0, 0.0), 0.1, 0.5)
    odo.advance(WheelFeedback(1.0, 1.0, t=1.0, left_pos=0.0, right_pos=0.0))
    odo.advance(WheelFeedback(float("nan"), 1.0, t=1.1, left_pos=0.1, right_pos=0.1))
    odo.advance(WheelFeedback(1.0, 1.0, t=0.5, left_pos=5.0, right_pos=5.0))
    assert odo.invalid == 2
    assert odo.pose == pytest.approx([0.0, 0.0, 0.0])


def test_backend_source_uses_backend_pose() -> None:
    """Source backend publishes the fake's pose, stamped with the given wall time."""
    cfg = make_config()
    b = FakeBackend(cfg, 1)
    src = make_pose_source(cfg, 1, b, None)
    assert isinstance(src, BackendPoseSource)
    lp = src.update(b, b.read_wheel_speeds(), time.monotonic(), 1234.5)
    assert lp is not None
    assert (lp.x, lp.y, lp.theta) == pytest.approx(b.true_pose)
    assert lp.t == 1234.5


def test_backend_source_falls_back_to_odometry() -> None:
    """Source backend on a backend without its own pose uses odometry from the start pose."""
    cfg = make_config()
    src = make_pose_source(cfg, 0, NoPoseBackend(cfg, 0), None)
    assert isinstance(src, OdometrySource)
    start = cfg.robots[0].start
    assert start is not None
    assert tuple(src.odometry.pose) == pytest.approx(start.as_tuple())


def test_odometry_needs_start_pose() -> None:
    """Source odometry without a start pose is a config error naming the field."""
    cfg = make_config(
        robots=[{"id": "a"}, {"id": "b", "start": {"x": 1.0, "y": 0.0}}],
        formation={"shape": [[1, 0], [-1, 0]]},
        localization={"source": "odometry"},
    )
    with pytest.raises(ConfigError, match=r"robots\.0\.start"):
        make_pose_source(cfg, 0, NoPoseBackend(cfg, 0), None)


def test_odometry_source_stamps_feedback_time() -> None:
    """The odometry pose carries the wall-clock time the feedback was measured."""
    cfg = make_config(localization={"source": "odometry"})
    src = make_pose_source(cfg, 0, NoPoseBackend(cfg, 0), None)
    lp = src.update(NoPoseBackend(cfg, 0), WheelFeedback(0.0, 0.0, t=9.95), 10.0, 500.0)
    assert lp is not None
    assert lp.t == pytest.approx(499.95)


def external(stale_ms: float = 500.0) -> tuple[ExternalPoseSource, Clock, FakeBackend, Clock]:
    cfg = make_config()
    wall = Clock(1000.0)
    mono = Clock(10.0)
    b = FakeBackend(cfg, 0, clock=mono)
    b.open()
    b.step(mono.now)
    src = ExternalPoseSource(
        None, "k", b.true_pose, cfg.robot.wheel_radius, cfg.robot.track, stale_ms, 100.0, wall
    )
    return src, wall, b, mono


def tick(src: ExternalPoseSource, b: FakeBackend, wall: Clock, mono: Clock, dt: float = 0.02):
    wall.now += dt
    mono.now += dt
    b.step(mono.now)
    return src.update(b, b.read_wheel_speeds(), mono.now, wall.now)


def test_external_stale_before_first_fix() -> None:
    """Before any fix the external pose is stale and nothing is published."""
    src, wall, b, mono = external()
    assert tick(src, b, wall, mono) is None
    assert src.stale


def test_external_fix_then_odometry_propagation() -> None:
    """A fix sets the pose; odometry then propagates it between fixes."""
    src, wall, b, mono = external()
    assert src.offer(PoseMsg(t=wall.now, seq=0, x=5.0, y=1.0, theta=0.0))
    lp = tick(src, b, wall, mono)
    assert lp is not None and not src.stale
    assert (lp.x, lp.y, lp.theta) == pytest.approx((5.0, 1.0, 0.0))
    b.set_wheel_speeds(2.0, 2.0)  # 0.33 m/s straight on
    for _ in range(10):
        lp = tick(src, b, wall, mono)
    assert lp is not None
    assert lp.x == pytest.approx(5.0 + 0.165 * 2.0 * 0.2, abs=1e-9)
    assert lp.y == pytest.approx(1.0, abs=1e-12)
    assert lp.t == pytest.approx(wall.now)


def test_external_late_fix_composed_with_later_odometry() -> None:
    """A fix measured in the past is moved forward by the odometry measured after its t."""
    src, wall, b, mono = external()
    src.offer(PoseMsg(t=wall.now, seq=0, x=0.0, y=0.0, theta=0.0))
    tick(src, b, wall, mono)
    b.set_wheel_speeds(2.0, 2.0)
    t_fix = wall.now
    for _ in range(10):
        lp = tick(src, b, wall, mono)
    # The localizer reports, late, that at t_fix the robot was at (1, 1, 0).
    src.offer(PoseMsg(t=t_fix, seq=1, x=1.0, y=1.0, theta=0.0))
    lp = tick(src, b, wall, mono)
    assert lp is not None
    assert lp.x == pytest.approx(1.0 + 0.165 * 2.0 * 0.22, abs=1e-9)
    assert lp.y == pytest.approx(1.0, abs=1e-12)


def test_external_goes_stale_and_recovers() -> None:
    """No fix for stale_ms -> stale (no pose); a fresh fix -> fresh again."""
    src, wall, b, mono = external(stale_ms=200.0)
    src.offer(PoseMsg(t=wall.now, seq=0, x=0.0, y=0.0, theta=0.0))
    fresh = [tick(src, b, wall, mono) is not None for _ in range(9)]  # 180 ms
    assert all(fresh)
    stale = [tick(src, b, wall, mono) for _ in range(3)]  # 240 ms
    assert stale[-1] is None and src.stale
    src.offer(PoseMsg(t=wall.now, seq=1, x=2.0, y=0.0, theta=0.0))
    lp = tick(src, b, wall, mono)
    assert lp is not None and not src.stale
    assert lp.x == pytest.approx(2.0)


def test_external_drops_future_and_out_of_order_fixes() -> None:
    """Fixes from the future or older than the last one are dropped and counted."""
    src, wall, _, _ = external()
    assert src.offer(PoseMsg(t=wall.now, seq=0, x=0.0, y=0.0, theta=0.0))
    assert not src.offer(PoseMsg(t=wall.now + 1.0, seq=1, x=9.0, y=0.0, theta=0.0))
    assert not src.offer(PoseMsg(t=wall.now - 0.1, seq=2, x=9.0, y=0.0, theta=0.0))
    assert src.counters["fixes"] == 1
    assert src.counters["fixes_dropped"] == 2


def test_external_fixes_over_zenoh_default_key() -> None:
    """Fixes put on fleet/<f>/robot/<id>/localization are received; garbage is counted."""
    cfg = make_config(localization={"source": "external"})
    port = free_port()
    with router(port), zenoh.open(client_conf(port)) as s, zenoh.open(client_conf(port)) as op:
        b = FakeBackend(cfg, 0)
        b.open()
        src = make_pose_source(cfg, 0, b, s)
        assert isinstance(src, ExternalPoseSource)
        key = Keys(cfg.fleet).localization("r1")
        assert src.key == key == "fleet/demo/robot/r1/localization"
        time.sleep(0.3)

        def put_fix() -> bool:
            op.put(key, json.dumps({"t": time.time(), "seq": 0, "x": 4.0, "y": -1.0, "theta": 1.0}))
            return src.counters["fixes"] > 0

        assert wait_until(lambda: put_fix() or src.counters["fixes"] > 0)
        for bad in (b"\xff\x00", b'{"t": 1, "seq": 0, "x": NaN, "y": 0, "theta": 0}', b"[]"):
            op.put(key, bad)
        assert wait_until(lambda: src.counters["fixes_invalid"] == 3)
        b.step(time.monotonic())
        lp = src.update(b, b.read_wheel_speeds(), time.monotonic(), time.time())
        assert lp is not None
        assert (lp.x, lp.y) == pytest.approx((4.0, -1.0))
        src.close()
        b.close()


def test_external_custom_key() -> None:
    """localization.key overrides the default key, per robot."""
    cfg = make_config()
    data = cfg.model_dump(mode="json")
    data["robots"][2]["localization"] = {"source": "external", "key": "mocap/robot3"}
    cfg2 = parse_config(data)
    src = make_pose_source(cfg2, 2, FakeBackend(cfg2, 2), None)
    assert isinstance(src, ExternalPoseSource)
    assert src.key == "mocap/robot3"
    assert isinstance(make_pose_source(cfg2, 1, FakeBackend(cfg2, 1), None), BackendPoseSource)


def test_odometry_source_over_fake_run() -> None:
    """The odometry source tracks the fake's true pose over a run of commands."""
    cfg = make_config(localization={"source": "odometry"})
    clock = Clock()
    b = FakeBackend(cfg, 3, clock=clock)
    b.open()
    b.step(clock.now)
    src = make_pose_source(cfg, 3, NoPoseBackend(cfg, 3), None)
    src.update(b, b.read_wheel_speeds(), clock.now, 0.0)
    last = None
    for fb in drive(b, clock, [(3.0, 2.0, 1.0), (2.0, 2.0, 0.5)]):
        last = src.update(b, fb, clock.now, 0.0)
    assert last is not None
    assert np.allclose((last.x, last.y, last.theta), b.true_pose, atol=1e-9)


# --- odometry that cannot jump (issue 11, point 7) --------------------------------------------
def straight(odo: Odometry, t0: float, pos0: float, n: int, w: float, dt: float = 0.02) -> float:
    """Feed ``n`` samples of both wheels turning at ``w`` [rad/s] from angle ``pos0``."""
    pos = pos0
    for k in range(n):
        odo.advance(WheelFeedback(w, w, t=t0 + k * dt, left_pos=pos, right_pos=pos))
        pos += w * dt
    return pos


def test_odometry_drops_a_wheel_angle_jump_and_re_anchors() -> None:
    """A drive reboot (angles back to 0 mid-motion): dropped, counted, no teleport."""
    r, b_ = 0.1, 0.5
    odo = Odometry((0.0, 0.0, 0.0), r, b_, wheel_speed_max=6.0)
    straight(odo, 0.0, 30.0, 51, 5.0)  # 1 s at 5 rad/s: 0.5 m
    assert odo.pose == pytest.approx([0.5, 0.0, 0.0])
    straight(odo, 1.02, 0.0, 51, 5.0)  # the angles restart from 0 (reboot), the robot goes on
    assert odo.jumps == 1 and odo.invalid == 0
    assert odo.pose == pytest.approx([1.0, 0.0, 0.0])  # the 20 ms of the jump sample are lost


def test_odometry_drops_a_one_sided_encoder_roll_over() -> None:
    """One wheel's angle steps by 2^32 counts' worth: dropped; the heading does not spin."""
    odo = Odometry((0.0, 0.0, 0.0), 0.1, 0.5, wheel_speed_max=6.0)
    odo.advance(WheelFeedback(0.0, 0.0, t=0.0, left_pos=1.0, right_pos=1.0))
    odo.advance(WheelFeedback(0.0, 0.0, t=0.02, left_pos=1.0 + 2 * math.pi * 1e4, right_pos=1.0))
    odo.advance(WheelFeedback(0.0, 0.0, t=0.04, left_pos=1.0 + 2 * math.pi * 1e4, right_pos=1.0))
    assert odo.jumps == 1
    assert odo.pose == pytest.approx([0.0, 0.0, 0.0])


def test_odometry_keeps_the_fastest_real_step() -> None:
    """A step at the wheel speed limit (and some jitter) is motion, not a jump."""
    odo = Odometry((0.0, 0.0, 0.0), 0.1, 0.5, wheel_speed_max=6.0)
    straight(odo, 0.0, 0.0, 11, 6.0, dt=0.05)
    odo.advance(WheelFeedback(6.0, 6.0, t=0.5 + 0.2, left_pos=3.0 + 1.2, right_pos=3.0 + 1.2))
    assert odo.jumps == 0
    assert odo.pose[0] == pytest.approx(0.1 * (3.0 + 1.2))


def test_pose_sources_publish_the_jump_counter() -> None:
    """make_pose_source gives odometry the robot's wheel limit; odometry_jumps in counters."""
    cfg = make_config(localization={"source": "odometry"})
    src = make_pose_source(cfg, 0, NoPoseBackend(cfg, 0), None)
    assert isinstance(src, OdometrySource)
    assert src.odometry.wheel_speed_max == cfg.robot.wheel_speed_max
    nb = NoPoseBackend(cfg, 0)
    src.update(nb, WheelFeedback(0.0, 0.0, t=1.0, left_pos=0.0, right_pos=0.0), 1.0, 100.0)
    before = tuple(src.odometry.pose)
    src.update(nb, WheelFeedback(0.0, 0.0, t=1.02, left_pos=-500.0, right_pos=-500.0), 1.0, 100.0)
    assert src.counters["odometry_jumps"] == 1
    assert tuple(src.odometry.pose) == pytest.approx(before)
    assert external()[0].odometry.wheel_speed_max is None  # built directly: no limit given
    ext2 = make_pose_source(make_config(localization={"source": "external"}), 0, nb, None)
    assert isinstance(ext2, ExternalPoseSource)
    assert ext2.odometry.wheel_speed_max == cfg.robot.wheel_speed_max
    ext2.update(nb, None, 1.0, 100.0)
    assert ext2.counters["odometry_jumps"] == 0


# --- one SE(2) compose, one re-anchoring odometry (issue 20, point 1) -------------------------
def test_inverse_and_between_undo_compose() -> None:
    """compose(a, inverse(a)) is the identity; compose(a, between(a, b)) is b."""
    a, b = (1.5, -2.0, 2.5), (-0.3, 4.0, -3.0)
    assert compose(a, inverse(a)) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert compose(a, between(a, b)) == pytest.approx(b, abs=1e-12)


def drive_odom(
    odo: ReanchoredOdometry,
    start: tuple[float, float, float],
    v: float,
    om: float,
    n: int,
    t0: float,
    dt: float = 0.02,
    stamps: bool = True,
) -> tuple[float, float, float]:
    """Feed ``n`` odometry poses of a unicycle at ``(v, om)`` from ``start`` (odom frame)."""
    p = start
    for k in range(1, n + 1):
        p = compose(p, (v * dt, 0.0, om * dt))
        t = t0 + k * dt
        odo.update(p, t, t if stamps else None)
    return p


def test_reanchored_odometry_continues_across_a_restart_at_the_origin() -> None:
    """The odom frame restarts at (0, 0, 0) mid-motion: counted, the pose goes on from the last."""
    odo = ReanchoredOdometry(0.165, 0.555, 6.0)
    odo.update((0.0, 0.0, 0.0), 0.0, 0.0)
    drive_odom(odo, (0.0, 0.0, 0.0), 0.5, 0.2, 100, 0.0)  # 2 s: 1 m on an arc
    before = odo.pose
    assert before is not None and math.hypot(before[0], before[1]) > 0.9
    odo.update((0.0, 0.0, 0.0), 2.02, 2.02)  # the base node restarted
    assert odo.restarts == 1 and odo.jumps == 0
    assert odo.pose == pytest.approx(before)
    end = drive_odom(odo, (0.0, 0.0, 0.0), 0.5, 0.0, 50, 2.02)  # 1 s on: 0.5 m straight
    assert odo.pose == pytest.approx(compose(before, end), abs=1e-9)
    assert odo.restarts == 1 and odo.jumps == 0


def test_reanchored_odometry_drops_a_step_no_wheel_could_make() -> None:
    """An EKF or restart that lands away from the origin: a 0.4 m step in 20 ms is a jump."""
    odo = ReanchoredOdometry(0.165, 0.555, 6.0)
    odo.update((0.0, 0.0, 0.0), 0.0, 0.0)
    p = drive_odom(odo, (0.0, 0.0, 0.0), 0.5, 0.0, 100, 0.0)  # 1 m from the origin
    before = odo.pose
    assert before is not None
    odo.update((p[0] - 0.4, p[1] + 0.1, p[2]), 2.02, 2.02)
    assert odo.jumps == 1 and odo.restarts == 0
    assert odo.pose == pytest.approx(before)
    turned = (p[0] - 0.4, p[1] + 0.1, p[2] + 1.2)  # 1.2 rad of heading in 20 ms: a jump too
    odo.update(turned, 2.04, 2.04)
    assert odo.jumps == 2 and odo.pose == pytest.approx(before)


def test_reanchored_odometry_a_restart_that_moved_on_already_is_a_restart() -> None:
    """The first sample after a restart is one step past the origin: a restart, no lost way."""
    odo = ReanchoredOdometry(0.165, 0.555, 6.0)
    odo.update((0.0, 0.0, 0.0), 0.0, 0.0)
    drive_odom(odo, (0.0, 0.0, 0.0), 0.5, 0.1, 50, 0.0)
    before = odo.pose
    assert before is not None
    odo.update((0.01, 0.0, 0.002), 1.02, 1.02)
    assert odo.restarts == 1 and odo.jumps == 0 and odo.pose == pytest.approx(before)


def test_reanchored_odometry_keeps_the_fastest_real_motion() -> None:
    """At the wheel limit, spinning, with samples bunched on arrival or unstamped: no event."""
    r, b = 0.165, 0.555
    odo = ReanchoredOdometry(r, b, 6.0)
    odo.update((0.0, 0.0, 0.0), 0.0, 0.0)
    p = drive_odom(odo, (0.0, 0.0, 0.0), 6.0 * r, 0.0, 50, 0.0)  # 1 m/s
    p = drive_odom(odo, p, 0.0, 2 * 6.0 * r / b, 50, 1.0)  # spinning at the limit
    # ten samples of 20 ms each arriving within 1 ms (a stalled link): stamps say 20 ms apart
    for k in range(1, 11):
        p = compose(p, (6.0 * r * 0.02, 0.0, 0.0))
        odo.update(p, 2.0 + 0.0001 * k, 2.0 + 0.02 * k)
    p = drive_odom(odo, p, 6.0 * r, 0.5, 50, 3.0, stamps=False)
    assert odo.jumps == 0 and odo.restarts == 0
    assert odo.pose == pytest.approx(p, abs=1e-9)  # the first frame throughout


def test_reanchored_odometry_at_rest_on_the_origin_is_no_restart() -> None:
    """A robot standing at its odom origin reports (0, 0, 0) again and again: nothing happens."""
    odo = ReanchoredOdometry(0.165, 0.555, 6.0)
    for k in range(20):
        odo.update((0.0, 0.0, 0.0), 0.02 * k, 0.0)
    assert odo.restarts == 0 and odo.jumps == 0 and odo.pose == (0.0, 0.0, 0.0)
