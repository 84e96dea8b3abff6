"""The ros2 backend against a stand-in ROS 2 robot over a real loopback Zenoh router."""

from __future__ import annotations

import math
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from drivers.backends.base import get_backend
from drivers.backends.ros2 import Ros2Backend
from fleetd.config import FleetConfig, parse_config
from fleetd.errors import ConfigError, DriverError
from tests.conftest import PYTHON, Loopback, child_env, config_data, wait_for
from tests.ros2_robot import StandInRobot, parse_attachment, ros_key, world
from tests.zenoh_util import client_conf, endpoint

NS = "a200_0000"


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


def test_scan_points_land_in_the_world_frame(loopback: Loopback, robot: StandInRobot) -> None:
    """A LaserScan -> nearest points first, within range, at start (+) odom (+) scan_pose."""
    cfg = ros2_config(
        loopback.port, scan_topic="front/scan", scan_pose={"x": 0.5, "y": 0.0}, max_scan_points=2
    )
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    key = f"0/{NS}/front/scan/sensor_msgs::msg::dds_::LaserScan_/" + ts.hash_rihs01(
        "sensor_msgs/msg/LaserScan"
    )
    msg = T["sensor_msgs/msg/LaserScan"](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="laser"
        ),
        angle_min=0.0,
        angle_max=math.pi / 2,
        angle_increment=math.pi / 2,
        time_increment=0.0,
        scan_time=0.1,
        range_min=0.1,
        range_max=30.0,
        ranges=np.array([2.0, 1.0, 20.0], dtype=np.float32),
        intensities=np.zeros(3, dtype=np.float32),
    )
    payload = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/LaserScan"))
    start = cfg.robots[0].start.as_tuple()  # type: ignore[union-attr]
    with Ros2Backend(cfg, 0) as b, zenoh.open(client_conf(loopback.port)) as s:
        pub = s.declare_publisher(key)

        def seen() -> bool:
            pub.put(payload)
            return len(b.scan()) > 0

        wait_for(seen, 10.0, interval=0.05, what="scan points")
        pts = b.scan()
        assert pts.shape == (2, 2)  # the 20 m return is beyond safety.sensing_range
        c, sn = math.cos(start[2]), math.sin(start[2])
        sensor = (start[0] + 0.5 * c, start[1] + 0.5 * sn)
        expect = [  # nearest first: 1 m at +90 deg, then 2 m straight ahead
            (sensor[0] - sn * 1.0, sensor[1] + c * 1.0),
            (sensor[0] + c * 2.0, sensor[1] + sn * 2.0),
        ]
        assert np.allclose(pts, expect, atol=1e-3)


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
    """std_msgs/Bool true on estop_topic -> status().estop names the topic; false clears it."""
    cfg = ros2_config(loopback.port, estop_topic="platform/emergency_stop")
    ts = get_typestore(Stores.ROS2_JAZZY)
    key = f"0/{NS}/platform/emergency_stop/std_msgs::msg::dds_::Bool_/" + ts.hash_rihs01(
        "std_msgs/msg/Bool"
    )

    def put(value: bool) -> None:
        msg = ts.types["std_msgs/msg/Bool"](data=value)
        s.put(key, bytes(ts.serialize_cdr(msg, "std_msgs/msg/Bool")))

    with Ros2Backend(cfg, 0) as b, zenoh.open(client_conf(loopback.port)) as s:
        assert b.status().estop is None
        wait_for(lambda: (put(True), b.status().estop)[1], 10.0, interval=0.05, what="e-stop")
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
    import yaml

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
