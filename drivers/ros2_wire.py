"""ROS 2 on Zenoh, on the wire: key expressions, rmw_zenoh attachments, CDR, liveliness tokens.

Pure functions and small value types, no session: :mod:`drivers.backends.ros2` uses them. What
each one follows is in ``docs/ros2.md`` (the rmw_zenoh and zenoh-plugin-ros2dds sources).

- **rmw_zenoh key** of a topic: ``<domain_id>/<full name without leading/trailing '/'>/
  <pkg>::msg::dds_::<Type>_/<type hash>``; the hash is ``RIHS01_<64 hex>`` on Jazzy and
  ``TypeHashNotSupported`` on Humble.
- **zenoh-bridge-ros2dds key**: the full ROS name without its leading ``/``, under the bridge's
  ``namespace`` when it has one.
- **Payload**: CDR with its 4-byte encapsulation header (``00 01 00 00``, little endian), made
  and read by ``rosbags`` (:func:`serialize`, :func:`deserialize`).
- **Attachment** (rmw_zenoh only; a ROS 2 subscriber drops a sample without one): the zenoh
  serializer's ``int64`` sequence number (from 1 per publisher), ``int64`` source timestamp [ns],
  then the publisher GID as a sequence of bytes (a VLE length, then the bytes): 33 bytes on
  Jazzy (a 16-byte GID), 41 on Humble (24 bytes).
"""

from __future__ import annotations

import os
import re
import struct
import threading
from dataclasses import dataclass
from functools import cache
from typing import Any

from rosbags.typesys import Stores, get_typestore

from fleetd.errors import MessageError

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
LASER_SCAN = "sensor_msgs/msg/LaserScan"
BOOL = "std_msgs/msg/Bool"

TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"
"""The type hash chunk of every rmw_zenoh key on Humble (no type hashes before Iron)."""

RIHS01 = {
    TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    TWIST_STAMPED: "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    POSE_COV_STAMPED: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    LASER_SCAN: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    BOOL: "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9",
}
"""Pinned RIHS01 type hashes (Jazzy) of the messages the backend uses; ``tests/test_ros2_wire.py``
checks them against ``rosbags``' ``hash_rihs01``."""

GID_SIZE = {"jazzy": 16, "humble": 24}
"""``RMW_GID_STORAGE_SIZE`` of each distribution [bytes] (rmw/types.h)."""

_HEAD = struct.Struct("<qq")  # sequence number, source timestamp [ns]
LIVELINESS_PREFIX = "@ros2_lv"
"""rmw_zenoh's admin space of liveliness tokens (graph discovery, ``ros2 topic list``)."""


def _store(distro: str) -> Any:
    if distro not in GID_SIZE:
        raise ValueError(f"unknown ROS 2 distro {distro!r}; known: {sorted(GID_SIZE)}")
    return _typestore(distro)


@cache
def _typestore(distro: str) -> Any:
    return get_typestore(Stores.ROS2_JAZZY if distro == "jazzy" else Stores.ROS2_HUMBLE)


def full_name(namespace: str, name: str) -> str:
    """The fully qualified ROS name of topic ``name`` in ``namespace`` (``/ns/name``).

    An absolute ``name`` (leading ``/``) is returned as it is; a relative one is put under the
    namespace (the root namespace when ``namespace`` is empty).
    """
    if name.startswith("/"):
        return name
    ns = namespace.strip("/")
    return f"/{ns}/{name}" if ns else f"/{name}"


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/Twist`` -> ``geometry_msgs::msg::dds_::Twist_`` (rmw_zenoh keys)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str, distro: str) -> str:
    """The type hash chunk of the key: ``RIHS01_...`` (Jazzy) or ``TypeHashNotSupported``."""
    if distro == "humble":
        return TYPE_HASH_NOT_SUPPORTED
    _store(distro)
    return RIHS01[msgtype]


def rmw_zenoh_key(domain_id: int, topic: str, msgtype: str, distro: str) -> str:
    """The rmw_zenoh key expression of fully qualified ``topic`` carrying ``msgtype``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash(msgtype, distro)}"


def bridge_key(topic: str, bridge_namespace: str | None) -> str:
    """The zenoh-bridge-ros2dds key of fully qualified ``topic`` (under its ``namespace``)."""
    ns = (bridge_namespace or "").strip("/")
    name = topic.strip("/")
    return f"{ns}/{name}" if ns else name


def serialize(msg: Any, msgtype: str, distro: str) -> bytes:
    """CDR bytes of ``msg`` (a rosbags message object), 4-byte header included."""
    return bytes(_store(distro).serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str, distro: str) -> Any:
    """Parse CDR ``data`` (header included) as ``msgtype``.

    Raises:
        MessageError: the bytes are not a valid ``msgtype``.
    """
    try:
        return _store(distro).deserialize_cdr(data, msgtype)
    except Exception as exc:  # rosbags raises struct.error, IndexError, ...
        raise MessageError(f"not a valid {msgtype}: {exc}") from None


def types(distro: str) -> Any:
    """The message classes of ``distro`` (``types(d)["geometry_msgs/msg/Twist"]``)."""
    return _store(distro).types


@dataclass(frozen=True)
class Attachment:
    """The metadata rmw_zenoh attaches to every sample.

    Attributes:
        seq: publication sequence number (1 for the publisher's first sample).
        source_ns: source timestamp, the publisher's wall clock [ns].
        gid: the publisher's GID (16 bytes on Jazzy, 24 on Humble).
    """

    seq: int
    source_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """The attachment bytes (zenoh serializer: ``<q q`` then the GID as a byte sequence)."""
        return _HEAD.pack(self.seq, self.source_ns) + bytes([len(self.gid)]) + self.gid

    @classmethod
    def decode(cls, data: bytes, gid_size: int = 16) -> Attachment:
        """Parse attachment bytes, requiring a GID of ``gid_size`` bytes.

        Raises:
            MessageError: wrong length or GID length.
        """
        if len(data) != _HEAD.size + 1 + gid_size or data[_HEAD.size] != gid_size:
            raise MessageError(
                f"not an rmw_zenoh attachment: {len(data)} bytes, expected "
                f"{_HEAD.size + 1 + gid_size}"
            )
        seq, ts = _HEAD.unpack_from(data)
        return cls(seq=seq, source_ns=ts, gid=bytes(data[_HEAD.size + 1 :]))


class Publication:
    """Sequence numbers and GID of one rmw_zenoh publisher (thread-safe).

    Args:
        distro: ``jazzy`` or ``humble`` (the GID length).
        gid: the GID; default random (16 bytes on Jazzy; on Humble 16 random bytes and 8 zeros,
            as rmw_zenoh fills its 24-byte GIDs from a 128-bit hash).
    """

    def __init__(self, distro: str, gid: bytes | None = None) -> None:
        size = GID_SIZE[distro]
        self.gid = gid if gid is not None else os.urandom(16) + bytes(size - 16)
        if len(self.gid) != size:
            raise ValueError(f"a {distro} GID has {size} bytes, got {len(self.gid)}")
        self._seq = 0
        self._lock = threading.Lock()

    def next(self, source_ns: int) -> Attachment:
        """The attachment of the next sample, stamped ``source_ns`` [ns]."""
        with self._lock:
            self._seq += 1
            return Attachment(self._seq, source_ns, self.gid)

    @property
    def seq(self) -> int:
        """Sequence number of the last sample (0 before the first)."""
        return self._seq


_SAFE = re.compile(r"[^A-Za-z0-9_%\-]")


def _mangle(name: str) -> str:
    return name.replace("/", "%")


def liveliness_tokens(
    domain_id: int,
    zid: str,
    node_ns: str,
    node_name: str,
    topic: str,
    msgtype: str,
    distro: str,
    entity: str = "MP",
) -> tuple[str, str]:
    """rmw_zenoh's node (``NN``) and publisher (``MP``) / subscription (``MS``) token keys.

    ``@ros2_lv/<domain>/<zid>/<nid>/<id>/<entity>/<enclave>/<ns>/<node>[/<topic>/<type>/<hash>/
    <qos>]`` with ``/`` mangled to ``%`` in names and the default QoS (``::,:,:,:,,``). They make
    the fleet's publisher visible to ``ros2 topic list`` / ``ros2 node list`` on the robot.
    """
    ns = _mangle(node_ns if node_ns.startswith("/") else "/" + node_ns)
    node = _SAFE.sub("_", node_name)
    base = f"{LIVELINESS_PREFIX}/{domain_id}/{zid}/0"
    node_key = f"{base}/0/NN/%/{ns}/{node}"
    ent = (
        f"{base}/1/{entity}/%/{ns}/{node}/{_mangle(topic)}/{dds_type_name(msgtype)}/"
        f"{type_hash(msgtype, distro)}/::,:,:,:,,"
    )
    return node_key, ent
