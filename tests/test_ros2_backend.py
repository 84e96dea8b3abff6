"""The ros2 backend against a stand-in ROS 2 robot over a real loopback Zenoh router."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
import zenoh
from rosbags.typesys import Stores, get_typestore

from drivers.backends.base import get_backend
from drivers.backends.ros2 import HISTORY_MAX, Ros2Backend
from drivers.driver import Driver
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError, DriverError
from fleetd.runtime.keys import DriverStateMsg, Keys, ObstaclesMsg, PoseMsg, parse
from tests.conftest import PYTHON, Loopback, Procs, child_env, config_data, wait_for
from tests.ros2_robot import StandInRobot, parse_attachment, ros_key, world
from tests.zenoh_util import client_conf, endpoint

NS = "a200_0000"
BLOCK = zenoh.CongestionControl.BLOCK


def ros2_config(port: int, **ros2: Any) -> FleetConfig:
    data = config_data(None, {"ros2": {"connect": [endpoint(port)], **ros2}})
    data["robots"][0]["ros2"] = {"namespace": NS}
    return parse_config(data)


@pytest.fixture
def robot(loopback: Loopback) -> Iterator[StandInRobot]:
    r = StandInRobot(client_conf(loopback.port), NS)
    yield r
    r.close()


def test_registered_as_ros2() -> None:
    """get_backend('ros2') is the Ros2Backend class."""
    assert get_backend("ros2") is Ros2Backend


def test_commands_arrive_on_the_exact_key_with_rising_attachments(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """Wheel speeds -> TwistStamped (v, omega) with 33-byte attachments; close() sends zero."""
    cfg = ros2_config(loopback.port)
    b = Ros2Backend(cfg, 0)
    b.open()
    try:
        r, track = cfg.robot.wheel_radius, cfg.robot.track
        for _ in range(5):
            b.set_wheel_speeds(2.0, 3.0)
            time.sleep(0.02)
        cmds = wait_for(lambda: len(robot.commands()) >= 5 and robot.commands(), 10.0)
        c = cmds[-1]
        assert c.key == robot.cmd_key
        assert math.isclose(c.v, r * 2.5, rel_tol=1e-12)
        assert math.isclose(c.omega, r * 1.0 / track, rel_tol=1e-12)
        assert c.stamp_ns == 0  # zero stamp: the robot's controller uses its own clock
        assert all(x.attachment is not None and len(x.attachment) == 33 for x in cmds)
        seqs = [x.seq for x in cmds]
        assert seqs == list(range(1, len(seqs) + 1))
        assert len({parse_attachment(x.attachment)[2] for x in cmds if x.attachment}) == 1
        assert robot.dropped == 0
    finally:
        b.close()
    last = wait_for(lambda: (c := robot.commands()) and c[-1].v == 0.0 and c[-1], 10.0)
    assert last.omega == 0.0


def test_pose_is_start_composed_with_odometry_and_wheels_from_its_twist(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """Driving the stand-in: pose = start (+) odom, wheel feedback = to_wheels(odom twist)."""
    cfg = ros2_config(loopback.port)
    start = cfg.robots[0].start.as_tuple()  # type: ignore[union-attr]
    with Ros2Backend(cfg, 0) as b:
        assert b.pose() is not None  # open() waited for the first odometry
        for _ in range(40):
            b.set_wheel_speeds(3.0, 4.0)
            time.sleep(0.02)
        fb = wait_for(lambda: (f := b.read_wheel_speeds()) and f.left > 2.9 and f, 10.0)
        assert math.isclose(fb.left, 3.0, abs_tol=1e-9) and math.isclose(
            fb.right, 4.0, abs_tol=1e-9
        )
        b.set_wheel_speeds(0.0, 0.0)
        wait_for(lambda: robot.v == 0.0, 10.0, what="the stand-in stopped")
        time.sleep(0.1)
        expect = world(start, robot.true_pose())
        got = wait_for(lambda: b.pose(), 5.0)
        assert np.allclose(got[:2], expect[:2], atol=1e-6)
        assert abs(math.remainder(got[2] - expect[2], 2 * math.pi)) < 1e-6
        assert math.hypot(got[0] - start[0], got[1] - start[1]) > 0.1  # it moved
        st = b.status()
        assert st.counters["odom"] > 0 and st.counters["cmd_seq"] >= 41


def test_pose_goes_stale_when_odometry_stops(loopback: Loopback, robot: StandInRobot) -> None:
    """No odometry for odom_stale_ms -> pose() None and a warning naming the key."""
    cfg = ros2_config(loopback.port, odom_stale_ms=200.0)
    with Ros2Backend(cfg, 0) as b:
        assert b.pose() is not None and b.status().warnings == []
        robot.odom_on = False
        wait_for(lambda: b.pose() is None, 10.0, what="a stale pose")
        assert any(robot.odom_key in w for w in b.status().warnings)
        robot.odom_on = True
        wait_for(lambda: b.pose() is not None, 10.0, what="a fresh pose again")


def test_open_times_out_naming_the_key_listened_on(loopback: Loopback) -> None:
    """No robot: open() raises DriverError within odom_timeout_ms, naming the odometry key."""
    cfg = ros2_config(loopback.port, odom_timeout_ms=300.0)
    b = Ros2Backend(cfg, 0)
    t0 = time.monotonic()
    with pytest.raises(DriverError) as err:
        b.open()
    assert time.monotonic() - t0 < 5.0
    key = ros_key("rmw_zenoh", 0, f"/{NS}/platform/odom/filtered", "nav_msgs/msg/Odometry")
    assert key in str(err.value)
    b.close()


def test_unreachable_router_is_a_driver_error() -> None:
    """ros2.connect pointing nowhere: DriverError naming the endpoint."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    b = Ros2Backend(ros2_config(port), 0)
    with pytest.raises(DriverError, match=endpoint(port)):
        b.open()


def test_without_start_pose_or_pose_topic_is_a_config_error(loopback: Loopback) -> None:
    """The odometry frame needs the robot's start pose to be placed in the world."""
    data = config_data(None, {"ros2": {"connect": [endpoint(loopback.port)]}})
    del data["robots"][0]["start"]
    with pytest.raises(ConfigError, match=r"robots\.0\.start"):
        Ros2Backend(parse_config(data), 0)
    with pytest.raises(ConfigError, match="simulated"):
        Ros2Backend(ros2_config(loopback.port), 0, simulate=True)


def test_bridge_transport_keys_without_attachment(loopback: Loopback) -> None:
    """Transport bridge: Twist on '<bridge ns>/<ns>/cmd_vel', no attachment, odometry read."""
    robot = StandInRobot(
        client_conf(loopback.port),
        NS,
        transport="bridge",
        cmd_type="geometry_msgs/msg/Twist",
        bridge_ns="site",
    )
    try:
        cfg = ros2_config(
            loopback.port, transport="bridge", bridge_namespace="site", cmd_type="Twist"
        )
        with Ros2Backend(cfg, 0) as b:
            b.set_wheel_speeds(1.0, 1.0)
            c = wait_for(lambda: robot.commands() and robot.commands()[-1], 10.0)
            assert c.key == f"site/{NS}/cmd_vel" and c.attachment is None
            assert math.isclose(c.v, cfg.robot.wheel_radius, rel_tol=1e-12)
            assert b.pose() is not None
    finally:
        robot.close()


def test_scan_points_land_in_the_world_frame(loopback: Loopback) -> None:
    """A LaserScan -> nearest points first, within range, at start (+) odom (+) scan_pose."""
    cfg = ros2_config(
        loopback.port, scan_topic="front/scan", scan_pose={"x": 0.5, "y": 0.0}, max_scan_points=2
    )
    robot = StandInRobot(client_conf(loopback.port), NS, scan_topic="front/scan")
    robot.scan_ranges = [2.0, 1.0, 20.0]  # at -45, 0, +45 deg
    start = cfg.robots[0].start.as_tuple()  # type: ignore[union-attr]
    try:
        with Ros2Backend(cfg, 0) as b:  # open() waited for the first scan too
            sc = b.read_scan()
            assert sc is not None and b.sensor() == f"scan topic /{NS}/front/scan"
            assert sc.t <= time.monotonic()
            pts = sc.points
            assert pts.shape == (2, 2)  # the 20 m return is beyond safety.sensing_range
            c, sn = math.cos(start[2]), math.sin(start[2])
            sensor = (start[0] + 0.5 * c, start[1] + 0.5 * sn)
            d = math.sqrt(0.5)
            expect = [  # nearest first: 1 m straight ahead, then 2 m at -45 deg
                (sensor[0] + c * 1.0, sensor[1] + sn * 1.0),
                (sensor[0] + 2.0 * (c * d + sn * d), sensor[1] + 2.0 * (sn * d - c * d)),
            ]
            assert np.allclose(pts, expect, atol=1e-3)
            assert np.array_equal(b.scan(), pts)
    finally:
        robot.close()


def test_open_waits_for_the_scan_topic_and_names_it(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """scan_topic set, odometry but no scan: open() raises DriverError naming topic and key."""
    cfg = ros2_config(loopback.port, scan_topic="front/scan", odom_timeout_ms=400.0)
    b = Ros2Backend(cfg, 0)
    with pytest.raises(DriverError) as err:
        b.open()
    assert f"scan topic /{NS}/front/scan" in str(err.value)
    assert f"0/{NS}/front/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_" in str(err.value)
    b.close()


def test_fleetd_router_names_the_endpoint_when_its_port_is_taken() -> None:
    """A taken listen port (rmw_zenohd's 7447, say): exit 1 and one line naming the endpoint."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = endpoint(s.getsockname()[1])
        res = subprocess.run(
            [PYTHON, "-m", "fleetd", "router", "--listen", ep],
            capture_output=True,
            text=True,
            timeout=60,
            env=child_env(),
        )
    assert res.returncode == 1
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert ep in lines[0] and "port is taken" in lines[0]


def test_stand_in_drops_samples_without_a_valid_attachment(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """The stand-in applies rmw_zenoh's rule: no attachment or a short one -> dropped."""
    cfg = ros2_config(loopback.port)
    with Ros2Backend(cfg, 0) as b, zenoh.open(client_conf(loopback.port)) as s:
        payload = b.command_bytes(0.7, 0.0)
        s.put(robot.cmd_key, payload)
        s.put(robot.cmd_key, payload, attachment=b"\x01" * 32)
        wait_for(lambda: robot.dropped >= 2, 10.0, what="two dropped samples")
        assert all(c.v != 0.7 for c in robot.commands())
        s.put(robot.cmd_key, payload, attachment=bytes(16) + b"\x10" + bytes(16))
        wait_for(lambda: any(c.v == 0.7 for c in robot.commands()), 10.0, what="the valid one")


def test_robot_estop_topic_is_reported_as_hardware_estop(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """Bool on estop_topic: unknown before the first, true names the topic, false clears it."""
    cfg = ros2_config(loopback.port, estop_topic="platform/emergency_stop")
    ts = get_typestore(Stores.ROS2_JAZZY)
    key = f"0/{NS}/platform/emergency_stop/std_msgs::msg::dds_::Bool_/" + ts.hash_rihs01(
        "std_msgs/msg/Bool"
    )

    def put(value: bool) -> None:
        msg = ts.types["std_msgs/msg/Bool"](data=value)
        s.put(key, bytes(ts.serialize_cdr(msg, "std_msgs/msg/Bool")))

    with Ros2Backend(cfg, 0) as b, zenoh.open(client_conf(loopback.port)) as s:
        unknown = b.status().estop  # never heard: unknown, which holds the robot too
        assert unknown is not None and "unknown" in unknown
        assert f"/{NS}/platform/emergency_stop" in unknown
        wait_for(lambda: (put(True), "engaged" in (b.status().estop or ""))[1], 10.0, 0.05)
        assert f"/{NS}/platform/emergency_stop" in (b.status().estop or "")
        wait_for(lambda: (put(False), b.status().estop is None)[1], 10.0, interval=0.05)


def _fleet_driver(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [PYTHON, "-m", "drivers.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=child_env(),
    )


def test_fleet_driver_without_odometry_exits_1_naming_the_key(
    loopback: Loopback, tmp_path: Any
) -> None:
    """fleet-driver --backend ros2 with no robot on its router: exit 1, one line, the odom key."""
    data = config_data(loopback.port, {"ros2": {"odom_timeout_ms": 300.0}})
    data["robots"][0]["ros2"] = {"namespace": NS}
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(data))
    res = _fleet_driver(
        "--config", str(cfg), "--robot", "r1", "--backend", "ros2",
        "--ros2-connect", loopback.endpoint,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fleet-driver: error: "), res.stderr
    assert f"0/{NS}/platform/odom/filtered/nav_msgs::msg::dds_::Odometry_/RIHS01_" in lines[0]
    wrong = _fleet_driver(
        "--config", str(cfg), "--robot", "r1", "--backend", "fake",
        "--ros2-connect", loopback.endpoint,
    )  # fmt: skip
    assert wrong.returncode == 2 and "--ros2-connect" in wrong.stderr


def test_liveliness_tokens_announce_the_command_publisher(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """rmw_zenoh transport: a node token and a publisher token under @ros2_lv/<domain>/."""
    with Ros2Backend(ros2_config(loopback.port), 0), zenoh.open(client_conf(loopback.port)) as s:

        def tokens() -> list[str]:
            replies = s.liveliness().get("@ros2_lv/0/**", timeout=2.0)
            return [str(r.ok.key_expr) for r in replies if r.ok is not None]

        keys = wait_for(lambda: len(tokens()) >= 2 and tokens(), 10.0, interval=0.2)
        node = [k for k in keys if "/NN/" in k]
        pub = [k for k in keys if "/MP/" in k]
        assert node and node[0].endswith(f"/NN/%/%{NS}/fleetd_r1")
        assert pub and f"/%{NS}%cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/RIHS01_" in pub[0]


def test_pose_topic_is_the_world_pose_and_open_waits_for_it(loopback: Loopback) -> None:
    """pose_topic: open() waits for a fix; pose() is the fix, then follows the odometry from it."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    name = "geometry_msgs/msg/PoseWithCovarianceStamped"
    key = f"0/{NS}/amcl_pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/" + (
        ts.hash_rihs01(name)
    )
    msg = T[name](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="map"
        ),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=7.5, y=-1.25, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(0.3), w=math.cos(0.3)
                ),
            ),
            covariance=np.zeros(36),
        ),
    )
    payload = bytes(ts.serialize_cdr(msg, name))
    robot = StandInRobot(client_conf(loopback.port), NS)  # odometry for the wheel speeds
    stop = False
    try:
        with zenoh.open(client_conf(loopback.port)) as s:

            def pump() -> None:
                while not stop:
                    s.put(key, payload)
                    time.sleep(0.02)

            th = threading.Thread(target=pump, daemon=True)
            th.start()
            cfg = ros2_config(loopback.port, pose_topic="amcl_pose")
            with Ros2Backend(cfg, 0) as b:
                p = b.pose()
                assert p is not None
                assert np.allclose(p, (7.5, -1.25, 0.6), atol=1e-9)
                stop = True  # no more fixes: the pose follows the odometry from the last one
                th.join(2.0)
                for _ in range(25):
                    b.set_wheel_speeds(3.0, 4.0)
                    time.sleep(0.02)
                b.set_wheel_speeds(0.0, 0.0)
                wait_for(lambda: robot.v == 0.0, 10.0, what="the stand-in stopped")
                time.sleep(0.1)
                odom = robot.true_pose()
                assert math.hypot(odom[0], odom[1]) > 0.05  # it moved
                expect = world((7.5, -1.25, 0.6), odom)
                got = b.pose()
                assert got is not None
                assert np.allclose(got[:2], expect[:2], atol=1e-6)
                assert abs(math.remainder(got[2] - expect[2], 2 * math.pi)) < 1e-6
    finally:
        stop = True
        robot.close()


def test_humble_commands_are_twist_with_41_byte_attachments(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """Humble: the key ends TypeHashNotSupported, Twist payload, a 24-byte GID in the attachment."""
    cfg = ros2_config(loopback.port, distro="humble", cmd_type="Twist")
    key = f"0/{NS}/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    odom_key = robot.odom_key.rsplit("/", 1)[0] + "/TypeHashNotSupported"
    got: list[tuple[bytes, bytes]] = []
    humble = get_typestore(Stores.ROS2_HUMBLE)
    with zenoh.open(client_conf(loopback.port)) as s:
        pub = s.declare_publisher(odom_key)
        # the stand-in's odometry, forwarded onto the Humble key (same message layout)
        fwd = s.declare_subscriber(robot.odom_key, lambda smp: pub.put(smp.payload.to_bytes()))
        sub = s.declare_subscriber(
            key,
            lambda smp: got.append(
                (smp.payload.to_bytes(), smp.attachment.to_bytes() if smp.attachment else b"")
            ),
        )
        with Ros2Backend(cfg, 0) as b:
            wait_for(
                lambda: (b.set_wheel_speeds(1.0, 1.0), len(got) >= 2)[1],
                10.0,
                interval=0.05,
                what="humble commands",
            )
        for ent in (sub, fwd, pub):
            ent.undeclare()
    payload, att = got[-2]
    assert len(att) == 41 and att[16] == 24
    msg = humble.deserialize_cdr(payload, "geometry_msgs/msg/Twist")
    assert math.isclose(msg.linear.x, cfg.robot.wheel_radius, rel_tol=1e-12)


# --- nothing fails silently (issue 20) --------------------------------------------------------
KEYS = Keys("demo")


class Commander:
    """Puts ``(v, omega)`` on ``fleet/demo/robot/r1/cmd`` at 50 Hz with fresh stamps (a daemon)."""

    def __init__(self, session: zenoh.Session, v: float = 0.3, omega: float = 0.0) -> None:
        self.session = session
        self.v, self.omega = v, omega
        self._stop = threading.Event()
        self._seq = 0
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = {"t": time.time(), "seq": self._seq, "v": self.v, "omega": self.omega}
            msg.update(left=0.0, right=0.0)
            self.session.put(KEYS.cmd("r1"), json.dumps(msg))
            self._seq += 1
            self._stop.wait(0.02)

    def stop(self) -> None:
        self._stop.set()
        self._th.join(2.0)


@contextmanager
def ros2_driver(cfg: FleetConfig, loopback: Loopback) -> Iterator[tuple[Driver, zenoh.Session]]:
    """An in-process Driver on a Ros2Backend, ticking in its own thread; an operator session."""
    fleet = loopback.client()
    op = loopback.client()
    driver = Driver(cfg, "r1", Ros2Backend(cfg, 0), fleet)
    th = threading.Thread(target=driver.run, daemon=True)
    th.start()
    try:
        yield driver, op
    finally:
        driver.stop()
        th.join(5.0)
        op.close()
        fleet.close()


def moving(robot: StandInRobot, since: int = 0) -> bool:
    """Whether a command after the first ``since`` ones moves the stand-in."""
    return any(abs(c.v) > 0.01 for c in robot.commands()[since:])


def test_an_unheard_estop_topic_is_unknown_and_the_robot_does_not_move_until_heard(
    loopback: Loopback,
) -> None:
    """estop_topic never heard: hardware_estop unknown, only zero cmd_vel; heard false: moves."""
    cfg = ros2_config(loopback.port, estop_topic="platform/emergency_stop")
    robot = StandInRobot(client_conf(loopback.port), NS, estop_topic="platform/emergency_stop")
    try:
        with ros2_driver(cfg, loopback) as (driver, op):
            cmds = Commander(op)
            try:
                wait_for(lambda: len(robot.commands()) > 40, 10.0, what="40 commands")
                assert not moving(robot)
                assert driver.counters["cmd_ok"] > 20  # commanded all along
                held = driver.state().hardware_estop or ""
                assert "unknown" in held and f"/{NS}/platform/emergency_stop" in held
                robot.estop = False  # the robot says: released
                wait_for(lambda: moving(robot), 10.0, what="motion once the e-stop was heard")
                assert driver.state().hardware_estop is None
                robot.estop = True
                wait_for(lambda: "engaged" in (driver.state().hardware_estop or ""), 10.0)
                n = len(robot.commands())
                wait_for(lambda: len(robot.commands()) > n + 20, 10.0)
                assert not moving(robot, n + 5)
            finally:
                cmds.stop()
    finally:
        robot.close()


def test_silent_odometry_zeroes_cmd_vel_at_once_and_motion_resumes_when_it_is_back(
    loopback: Loopback,
) -> None:
    """Odometry stops while commanded: zero cmd_vel from odom_stale_ms on, without latching."""
    cfg = ros2_config(loopback.port)
    robot = StandInRobot(client_conf(loopback.port), NS)
    try:
        with ros2_driver(cfg, loopback) as (driver, op):
            cmds = Commander(op)
            try:
                wait_for(lambda: moving(robot), 10.0, what="the robot moving")
                n = len(robot.commands())
                t_off = time.monotonic()
                robot.odom_on = False

                def first_zero() -> Any:
                    return next(
                        (c for c in robot.commands()[n:] if c.v == 0.0 and c.omega == 0.0), None
                    )

                zero = wait_for(first_zero, 10.0, what="a zero command")
                delay = zero.t - t_off
                assert delay < 1.5, delay  # odom_stale_ms (200 ms) and a tick, generously
                warnings = driver.state().warnings
                assert any("odometry silent" in w and robot.odom_key not in w for w in warnings)
                k = robot.commands().index(zero)
                states: list[float] = []
                sub = op.declare_subscriber(KEYS.state("r1"), lambda smp: states.append(1.0))
                t0 = time.monotonic()
                wait_for(lambda: len(robot.commands()) > k + 50, 10.0)  # 50 driver ticks
                sub.undeclare()
                # 5 Hz, not once a tick (its warnings hold still): 50 ticks would be 50 states
                assert len(states) <= 5.0 * (time.monotonic() - t0) + 4
                assert not moving(robot, k)  # the daemon still commands: every cmd_vel is zero
                assert driver.state().fault is None  # not latched
                robot.odom_on = True
                wait_for(lambda: moving(robot, k), 10.0, what="motion again")
            finally:
                cmds.stop()
    finally:
        robot.close()
    print(f"silent odometry -> zero cmd_vel after {delay * 1e3:.0f} ms")


def test_scan_points_carry_the_scans_stamp_and_none_come_while_it_is_stale(
    loopback: Loopback,
) -> None:
    """A lidar running 200 ms late: points stamped with the scan; scans stop: no points, stale."""
    cfg = ros2_config(loopback.port, scan_topic="scan")
    robot = StandInRobot(client_conf(loopback.port), NS, scan_topic="scan")
    robot.stamp_offset_s = -0.2  # every stamp 200 ms behind its publication
    got: list[tuple[float, ObstaclesMsg]] = []
    try:
        with ros2_driver(cfg, loopback) as (driver, op):
            sub = op.declare_subscriber(
                KEYS.obstacles("r1"),
                lambda smp: got.append((time.time(), parse(ObstaclesMsg, smp.payload.to_bytes()))),
            )
            wait_for(lambda: len(got) >= 5, 10.0, what="five obstacle messages")
            for recv, msg in got[:5]:
                assert recv - msg.t >= 0.2  # the scan's stamp, not when it was published
                assert len(msg.points) == 3
            ts = [m.t for _, m in got]
            assert ts == sorted(set(ts))  # each scan once
            st = driver.state()
            assert st.sensing and not st.sensor_stale and st.sensor == f"scan topic /{NS}/scan"
            assert st.sensor_age_ms is not None and st.sensor_age_ms >= 200.0
            robot.scan_on = False
            wait_for(lambda: driver.state().sensor_stale, 10.0, what="sensor_stale")
            st = driver.state()
            assert st.sensor == f"scan topic /{NS}/scan"
            assert st.sensor_age_ms is not None and st.sensor_age_ms > 500.0
            n = len(got)
            time.sleep(0.5)
            assert len(got) == n  # no points, not even an empty list, while stale
            assert all(recv - m.t <= 0.5 + 0.3 for recv, m in got)  # none sent stale
            robot.scan_on = True
            wait_for(lambda: not driver.state().sensor_stale, 10.0, what="fresh again")
            wait_for(lambda: len(got) > n, 10.0, what="points again")
            sub.undeclare()
    finally:
        robot.close()


def test_odometry_history_stays_bounded_with_zero_stamps_and_a_clock_stepping_back(
    loopback: Loopback, robot: StandInRobot
) -> None:
    """3000 odometry samples stamped zero, then 1500 with a clock going back: history bounded."""
    cfg = ros2_config(loopback.port)
    with Ros2Backend(cfg, 0) as b, zenoh.open(client_conf(loopback.port)) as s:
        robot.odom_on = False  # the stand-in at rest at its origin; this session speaks for it
        ts = get_typestore(Stores.ROS2_JAZZY)
        T = ts.types

        def odom(stamp_ns: int) -> bytes:
            msg = T["nav_msgs/msg/Odometry"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](
                        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
                    ),
                    frame_id="odom",
                ),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](
                        position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    ),
                    covariance=np.zeros(36),
                ),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=np.zeros(36),
                ),
            )
            return bytes(ts.serialize_cdr(msg, "nav_msgs/msg/Odometry"))

        pub = s.declare_publisher(robot.odom_key, congestion_control=BLOCK)
        before = b.status().counters["odom"]
        zero = odom(0)
        for _ in range(3000):
            pub.put(zero)
        wait_for(lambda: b.status().counters["odom"] >= before + 2000, 20.0, what="the burst")
        assert b.history_len <= HISTORY_MAX
        now_ns = time.time_ns()
        for k in range(1500):  # each stamp 1 ms before the one before
            pub.put(odom(now_ns - 1_000_000 * k))
        wait_for(lambda: b.status().counters["odom"] >= before + 4000, 20.0, what="the burst")
        assert b.history_len <= HISTORY_MAX
        assert b.pose() is not None  # and the pose is still the robot's
        pub.undeclare()


def test_an_odometry_restart_mid_motion_keeps_the_drivers_world_pose(
    procs: Procs, loopback: Loopback, tmp_path: Path
) -> None:
    """fleet-driver --backend ros2; the odometry restarts at 0 while it drives: the pose holds."""
    data = config_data(loopback.port, {"ros2": {"connect": [loopback.endpoint]}})
    data["robots"][0]["ros2"] = {"namespace": NS}
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    start = parse_config(data).robots[0].start.as_tuple()  # type: ignore[union-attr]
    robot = StandInRobot(client_conf(loopback.port), NS)
    errors: list[tuple[bool, float]] = []  # (after the restart, |published - truth| [m])
    states: list[DriverStateMsg] = []

    def on_pose(smp: zenoh.Sample) -> None:
        p = parse(PoseMsg, smp.payload.to_bytes())
        truth = world(start, robot.true_pose())
        errors.append((robot.restarts > 0, math.hypot(p.x - truth[0], p.y - truth[1])))

    try:
        with zenoh.open(client_conf(loopback.port)) as op:
            subs = [
                op.declare_subscriber(KEYS.pose("r1"), on_pose),
                op.declare_subscriber(
                    KEYS.state("r1"),
                    lambda smp: states.append(parse(DriverStateMsg, smp.payload.to_bytes())),
                ),
            ]
            procs.driver(path, "r1", "--backend", "ros2")
            wait_for(lambda: len(errors) > 10, 30.0, what="poses from fleet-driver")
            cmds = Commander(op, v=0.4, omega=0.15)
            try:
                wait_for(lambda: math.hypot(*robot.true_pose()[:2]) > 0.6, 20.0, what="0.6 m")
                robot.restart_odometry()  # its base node restarted: odometry back at 0
                wait_for(lambda: math.hypot(*robot.odom_pose()[:2]) > 0.6, 20.0, what="0.6 m")
            finally:
                cmds.stop()
            wait_for(lambda: robot.v == 0.0, 10.0, what="the stand-in at rest")
            n = len(errors)
            wait_for(lambda: len(errors) > n + 10, 10.0, what="poses at rest")
            wait_for(lambda: any(st.counters.get("backend_odom_restarts") for st in states), 10.0)
            for sub in subs:
                sub.undeclare()
    finally:
        robot.close()
    after = [e for later, e in errors if later]
    assert len(after) > 20
    assert max(after) < 0.3, max(after)  # old code: back at the start pose, 0.6 m away
    assert errors[-1][1] < 0.05
    assert states[-1].counters["backend_odom_restarts"] == 1
    assert states[-1].counters["backend_odom_jumps"] == 0
    print(f"after the restart: largest error {max(after):.3f} m, at rest {errors[-1][1]:.3f} m")


def test_fleet_driver_without_a_scan_exits_1_naming_the_scan_topic(
    loopback: Loopback, robot: StandInRobot, tmp_path: Path
) -> None:
    """scan_topic configured, the robot has odometry but no lidar: exit 1 naming the topic."""
    data = config_data(
        loopback.port, {"ros2": {"odom_timeout_ms": 500.0, "scan_topic": "front/scan"}}
    )
    data["robots"][0]["ros2"] = {"namespace": NS}
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(data))
    res = _fleet_driver(
        "--config", str(cfg), "--robot", "r1", "--backend", "ros2",
        "--ros2-connect", loopback.endpoint,
    )  # fmt: skip
    assert res.returncode == 1, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("fleet-driver: error: "), res.stderr
    assert f"scan topic /{NS}/front/scan" in lines[0]
