"""ROS 2 wire format: golden CDR bytes, pinned type hashes, keys, attachments, the ros2 config."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from drivers import ros2_wire as wire
from drivers.backends.options import robot_section
from fleetd.config import Ros2Config, parse_config
from fleetd.errors import ConfigError, MessageError
from tests.conftest import config_data
from tests.ros2_robot import HASHES

JAZZY = get_typestore(Stores.ROS2_JAZZY)
HUMBLE = get_typestore(Stores.ROS2_HUMBLE)
HDR = bytes([0x00, 0x01, 0x00, 0x00])  # CDR little endian, no options


def _string(s: str) -> bytes:
    raw = s.encode() + b"\0"
    return struct.pack("<I", len(raw)) + raw


def _pad(buf: bytes, align: int) -> bytes:
    # CDR aligns relative to the first byte after the encapsulation header
    n = (len(buf) - 4) % align
    return buf + bytes((align - n) % align)


def golden_twist(v: float, om: float) -> bytes:
    return HDR + struct.pack("<6d", v, 0.0, 0.0, 0.0, 0.0, om)


def golden_twist_stamped(v: float, om: float, sec: int, nsec: int, frame: str) -> bytes:
    buf = HDR + struct.pack("<iI", sec, nsec) + _string(frame)
    buf = _pad(buf, 8)
    return buf + struct.pack("<6d", v, 0.0, 0.0, 0.0, 0.0, om)


def golden_odometry(x: float, y: float, qz: float, qw: float, v: float, om: float) -> bytes:
    buf = HDR + struct.pack("<iI", 7, 500) + _string("odom") + b""
    buf = _pad(buf, 4) + _string("base_link")
    buf = _pad(buf, 8)
    buf += struct.pack("<7d", x, y, 0.0, 0.0, 0.0, qz, qw) + struct.pack("<36d", *([0.0] * 36))
    buf += struct.pack("<6d", v, 0.0, 0.0, 0.0, 0.0, om) + struct.pack("<36d", *([0.0] * 36))
    return buf


def test_twist_golden_bytes_match_the_backend_and_rosbags() -> None:
    """Twist: 4-byte header + six float64; ours equals the hand-made bytes; rosbags reads them."""
    T = wire.types("jazzy")
    vec = T["geometry_msgs/msg/Vector3"]
    msg = T[wire.TWIST](linear=vec(x=0.5, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=-0.25))
    gold = golden_twist(0.5, -0.25)
    assert gold[:4] == b"\x00\x01\x00\x00" and len(gold) == 52
    assert wire.serialize(msg, wire.TWIST, "jazzy") == gold
    back = JAZZY.deserialize_cdr(gold, wire.TWIST)
    assert (back.linear.x, back.angular.z) == (0.5, -0.25)


def test_twist_stamped_golden_bytes_match_the_backend_and_rosbags() -> None:
    """TwistStamped: stamp, frame id, padding to 8, twist; equal to the backend's and rosbags'."""
    T = wire.types("jazzy")
    vec = T["geometry_msgs/msg/Vector3"]
    hdr = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="base_link"
    )
    msg = T[wire.TWIST_STAMPED](
        header=hdr,
        twist=T[wire.TWIST](linear=vec(x=0.3, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.1)),
    )
    gold = golden_twist_stamped(0.3, 0.1, 0, 0, "base_link")
    assert len(gold) == 76
    assert wire.serialize(msg, wire.TWIST_STAMPED, "jazzy") == gold
    assert bytes(JAZZY.serialize_cdr(msg, wire.TWIST_STAMPED)) == gold
    back = wire.deserialize(gold, wire.TWIST_STAMPED, "jazzy")
    assert back.header.frame_id == "base_link" and back.twist.linear.x == 0.3


def test_odometry_golden_bytes_are_what_rosbags_reads() -> None:
    """Odometry: hand-made bytes parse with rosbags and re-serialize to the same bytes."""
    gold = golden_odometry(1.5, -2.0, 0.6, 0.8, 0.4, 0.2)
    msg = wire.deserialize(gold, wire.ODOMETRY, "jazzy")
    assert msg.header.stamp.sec == 7 and msg.header.frame_id == "odom"
    assert msg.child_frame_id == "base_link"
    assert (msg.pose.pose.position.x, msg.pose.pose.position.y) == (1.5, -2.0)
    assert msg.pose.pose.orientation.z == 0.6 and msg.twist.twist.angular.z == 0.2
    assert bytes(JAZZY.serialize_cdr(msg, wire.ODOMETRY)) == gold
    with pytest.raises(MessageError):
        wire.deserialize(gold[:40], wire.ODOMETRY, "jazzy")


@pytest.mark.parametrize("msgtype", sorted(wire.RIHS01))
def test_pinned_type_hashes_equal_rosbags_hash_rihs01(msgtype: str) -> None:
    """Every pinned RIHS01 equals rosbags' hash of the Jazzy definition."""
    assert wire.RIHS01[msgtype] == JAZZY.hash_rihs01(msgtype)
    assert wire.type_hash(msgtype, "jazzy") == wire.RIHS01[msgtype]
    assert wire.type_hash(msgtype, "humble") == "TypeHashNotSupported"


def test_the_stand_in_robots_hashes_equal_rosbags_hash_rihs01() -> None:
    """tests/ros2_robot.py builds its keys with its own hashes: each equals hash_rihs01."""
    assert HASHES and all(h == JAZZY.hash_rihs01(t) for t, h in HASHES.items())


def test_rmw_zenoh_key_of_the_issue_example() -> None:
    """The Clearpath command key: domain / ns / cmd_vel / DDS type name / RIHS01 hash."""
    topic = wire.full_name("a200_0000", "cmd_vel")
    assert topic == "/a200_0000/cmd_vel"
    assert wire.rmw_zenoh_key(0, topic, wire.TWIST_STAMPED, "jazzy") == (
        "0/a200_0000/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    )
    assert wire.rmw_zenoh_key(3, "/cmd_vel", wire.TWIST, "humble") == (
        "3/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    )


def test_names_resolve_like_ros2_and_bridge_keys_take_the_bridge_namespace() -> None:
    """Relative names go under the namespace, absolute ones do not; bridge keys drop the '/'."""
    assert wire.full_name("", "cmd_vel") == "/cmd_vel"
    assert wire.full_name("/a200_0000/", "platform/odom") == "/a200_0000/platform/odom"
    assert wire.full_name("a200_0000", "/amcl_pose") == "/amcl_pose"
    assert wire.bridge_key("/a200_0000/cmd_vel", None) == "a200_0000/cmd_vel"
    assert wire.bridge_key("/a200_0000/cmd_vel", "/site_b") == "site_b/a200_0000/cmd_vel"


def test_attachment_is_33_bytes_on_jazzy_and_sequences_rise_from_one() -> None:
    """<q q> + 0x10 + 16-byte GID; seq 1, 2, ... per publisher; two publishers, two GIDs."""
    a, b = wire.Publication("jazzy"), wire.Publication("jazzy")
    assert a.gid != b.gid and len(a.gid) == 16
    atts = [a.next(1_000 + i) for i in range(3)]
    raw = [x.encode() for x in atts]
    assert all(len(r) == 33 and r[16] == 0x10 for r in raw)
    assert [struct.unpack_from("<q", r)[0] for r in raw] == [1, 2, 3]
    assert struct.unpack_from("<qq", raw[2]) == (3, 1_002) and raw[2][17:] == a.gid
    assert wire.Attachment.decode(raw[0]) == atts[0]
    with pytest.raises(MessageError):
        wire.Attachment.decode(raw[0][:32])
    h = wire.Publication("humble").next(5).encode()
    assert len(h) == 41 and h[16] == 24


def test_liveliness_tokens_follow_rmw_zenoh_layout() -> None:
    """Node and publisher tokens: @ros2_lv/<domain>/<zid>/..., names mangled with '%'."""
    node, pub = wire.liveliness_tokens(
        0, "abc123", "/a200_0000", "fleetd_r1", "/a200_0000/cmd_vel", wire.TWIST_STAMPED, "jazzy"
    )
    assert node == "@ros2_lv/0/abc123/0/0/NN/%/%a200_0000/fleetd_r1"
    parts = pub.split("/")
    assert parts[:6] == ["@ros2_lv", "0", "abc123", "0", "1", "MP"]
    assert parts[9] == "%a200_0000%cmd_vel"
    assert parts[10] == "geometry_msgs::msg::dds_::TwistStamped_"
    assert parts[11] == wire.RIHS01[wire.TWIST_STAMPED]


def _config(over: dict[str, Any]) -> Any:
    return parse_config(config_data(None, over))


def test_ros2_section_defaults_and_robot_overrides_merge_field_by_field() -> None:
    """Fleet ros2: defaults, a robot's own fields win, the rest comes from the fleet."""
    data = config_data(None, {"ros2": {"domain_id": 4, "connect": ["tcp/10.0.0.1:7447"]}})
    data["robots"][1]["ros2"] = {"namespace": "a200_0002", "connect": ["tcp/10.0.0.2:7447"]}
    cfg = parse_config(data)
    r0: Ros2Config = robot_section(cfg, 0, "ros2")
    r1: Ros2Config = robot_section(cfg, 1, "ros2")
    assert (r0.domain_id, r0.namespace, r0.connect) == (4, "", ["tcp/10.0.0.1:7447"])
    assert (r1.domain_id, r1.namespace, r1.connect) == (4, "a200_0002", ["tcp/10.0.0.2:7447"])
    assert (r1.cmd_type, r1.odom_topic, r1.transport) == (
        "TwistStamped",
        "platform/odom/filtered",
        "rmw_zenoh",
    )
    assert cfg.driver.backend == "fake" and _config({"driver": {"backend": "ros2"}})


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"cmd_topic": "cmd vel"}, "ros2.cmd_topic"),
        ({"cmd_topic": "cmd_vel/"}, "ros2.cmd_topic"),
        ({"odom_topic": "1odom"}, "ros2.odom_topic"),
        ({"scan_topic": "~/scan"}, "ros2.scan_topic"),
        ({"namespace": "a200//0"}, "ros2.namespace"),
        ({"cmd_type": "Twist2"}, "ros2.cmd_type"),
        ({"transport": "dds"}, "ros2.transport"),
        ({"distro": "iron"}, "ros2.distro"),
        ({"domain_id": -1}, "ros2.domain_id"),
        ({"connect": ["192.168.0.1:7447"]}, "ros2.connect.0"),
        ({"typo": 1}, "ros2.typo"),
    ],
)
def test_bad_ros2_fields_are_config_errors_naming_the_field(
    over: dict[str, Any], field: str
) -> None:
    """A bad topic name, type or endpoint is a ConfigError whose path names the field."""
    with pytest.raises(ConfigError) as err:
        _config({"ros2": over})
    assert field in [p for p, _ in err.value.errors], err.value.errors


def test_scan_points_are_finite_arrays() -> None:
    """A LaserScan made with rosbags round-trips through the wire helpers (ranges as float32)."""
    T = wire.types("jazzy")
    hdr = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="laser"
    )
    msg = T[wire.LASER_SCAN](
        header=hdr,
        angle_min=-1.0,
        angle_max=1.0,
        angle_increment=1.0,
        time_increment=0.0,
        scan_time=0.1,
        range_min=0.1,
        range_max=10.0,
        ranges=np.array([1.0, np.inf, 2.0], dtype=np.float32),
        intensities=np.zeros(3, dtype=np.float32),
    )
    back = wire.deserialize(wire.serialize(msg, wire.LASER_SCAN, "jazzy"), wire.LASER_SCAN, "jazzy")
    assert np.array_equal(np.isfinite(back.ranges), [True, False, True])


def test_husky_ros2_config_loads_with_four_a200_on_jazzy() -> None:
    """config/husky-ros2.yaml: four robots, each its own namespace and router, TwistStamped."""
    from drivers.backends.ros2 import Ros2Keys
    from fleetd.config import load_config
    from tests.conftest import ROOT

    cfg = load_config(ROOT / "config" / "husky-ros2.yaml")
    assert cfg.driver.backend == "ros2" and len(cfg.robots) == 4
    keys = [Ros2Keys(robot_section(cfg, i, "ros2")) for i in range(4)]
    assert len({k.rc.connect[0] for k in keys}) == 4
    assert keys[0].cmd == wire.rmw_zenoh_key(0, "/a200_0001/cmd_vel", wire.TWIST_STAMPED, "jazzy")
    assert all(k.rc.distro == "jazzy" and k.rc.cmd_type == "TwistStamped" for k in keys)
