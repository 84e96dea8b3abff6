"""The Clearpath "horizon" serial protocol of the Husky A200 MCU: frames, payloads, a stream parser.

A frame (all multi-byte fields little-endian)::

    0xAA  len  ~len  version  timestamp(u32)  flags  type(u16)  0x55  payload...  crc(u16)
    SOH                       [ms]                              STX

- ``len`` is the total frame length minus 3 (``~len`` its one's complement), so a frame is
  ``len + 3`` bytes: a 12-byte header, the payload and the 2-byte CRC.
- The CRC is CRC-16-CCITT (polynomial 0x1021, initial value 0xFFFF, no reflection, no final
  XOR) over every byte before it.
- ``version`` is 0; ``flags`` bit 0 set means "do not acknowledge" (we always send 0).
- ``type`` < 0x4000 is a command, 0x4000-0x7FFF a request, 0x8000-0xBFFF data. The MCU
  acknowledges every command and request with a frame of the *same* type and timestamp whose
  payload is a u16 result (0 = accepted, else the :data:`ACK_FLAGS` bits).
- A request's payload is a u16 frequency [Hz] (0 = send once now, 0xFFFF = unsubscribe); the
  data comes back as type ``request + 0x4000``.

Payloads used by fleetd (reference: ``husky/husky``, ``husky_base/src/horizon_legacy/``):

- ``SET_DIFF_WHEEL_SPEEDS`` 0x0200 and its data 0x8200: four int16, left speed, right speed
  [m/s x 100], left acceleration, right acceleration [m/s^2 x 100] (wheel surface speeds).
- ``DATA_ENCODER`` 0x8800 (request 0x4800): u8 count, then ``count`` int32 travels [mm], then
  ``count`` int16 speeds [mm/s]; index 0 is the left wheel, 1 the right one.
- ``DATA_SAFETY_SYSTEM`` 0x8010 (request 0x4010): u16 flags, :data:`SAFETY_FLAGS`
  (``husky_base/src/horizon_legacy/Message_data.cpp`` ``DataSafetySystemStatus::getFlags``;
  the bit meanings from ``husky_base/src/husky_diagnostics.cpp``, which classes timeout, PC
  pause and no battery as warnings and lockout, e-stop and current limit as errors).

Scaled values are rounded to the nearest integer and saturated to the field's range.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass

from fleetd.errors import ProtocolError

SOH = 0xAA
"""Start-of-header byte."""
STX = 0x55
"""Start-of-payload byte (offset 11)."""
HEADER_LEN = 12
"""Bytes before the payload."""
CRC_LEN = 2
MIN_FRAME_LEN = HEADER_LEN + CRC_LEN
MAX_FRAME_LEN = 0xFF + 3
"""``len`` is one byte, so a frame has at most 258 bytes."""
VERSION = 0
FLAG_NO_ACK = 0x01
"""``flags`` bit 0: the receiver must not acknowledge this frame."""

SET_DIFF_WHEEL_SPEEDS = 0x0200
REQUEST_DIFF_WHEEL_SPEEDS = 0x4200
DATA_DIFF_WHEEL_SPEEDS = 0x8200
REQUEST_ENCODER = 0x4800
DATA_ENCODER = 0x8800
REQUEST_SAFETY_SYSTEM = 0x4010
DATA_SAFETY_SYSTEM = 0x8010
REQUEST_TO_DATA = 0x4000
"""``data type = request type + 0x4000``."""
SUBSCRIBE_ONCE = 0
"""Request frequency: send the data once, now."""
UNSUBSCRIBE = 0xFFFF
"""Request frequency: stop the subscription."""

SAFETY_TIMEOUT = 0x0001
"""Safety flag: the MCU's own command timeout stopped the wheels."""
SAFETY_LOCKOUT = 0x0002
"""Safety flag: motion locked out."""
SAFETY_ESTOP = 0x0008
"""Safety flag: the robot's emergency stop is pressed."""
SAFETY_CCI = 0x0010
"""Safety flag: motion paused by the PC ("ROS pause")."""
SAFETY_PSU = 0x0020
"""Safety flag: no battery."""
SAFETY_CURRENT = 0x0040
"""Safety flag: motor current limit reached."""
SAFETY_FLAGS = {
    SAFETY_ESTOP: "emergency stop",
    SAFETY_LOCKOUT: "lockout",
    SAFETY_TIMEOUT: "command timeout",
    SAFETY_CURRENT: "current limit",
    SAFETY_PSU: "no battery",
    SAFETY_CCI: "paused by the PC",
}
"""Bits of ``DATA_SAFETY_SYSTEM``'s flags, most severe first."""

ACK_OK = 0
ACK_FLAGS = {
    0x01: "bad checksum",
    0x02: "bad message type",
    0x04: "bad message format",
    0x08: "value out of range",
    0x10: "not enough bandwidth",
    0x20: "requested frequency too high",
    0x40: "too many subscriptions",
}
"""Bits of an acknowledgment's result code."""
ACK_BAD_CHECKSUM = 0x01
ACK_BAD_TYPE = 0x02
ACK_BAD_FORMAT = 0x04
ACK_OVER_FREQ = 0x20

_HEADER = struct.Struct("<BBBBIBHB")
_I16 = (-(1 << 15), (1 << 15) - 1)
_I32 = (-(1 << 31), (1 << 31) - 1)


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, init: int = 0xFFFF) -> int:
    """CRC-16-CCITT (poly 0x1021, MSB first, no final XOR) of ``data``, from ``init``."""
    crc = init
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ _TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def ack_reason(code: int) -> str:
    """Human-readable reasons of an acknowledgment result code (``"accepted"`` for 0)."""
    if code == ACK_OK:
        return "accepted"
    names = [name for bit, name in ACK_FLAGS.items() if code & bit]
    unknown = code & ~sum(ACK_FLAGS)
    if unknown:
        names.append(f"unknown bits 0x{unknown:04X}")
    return ", ".join(names)


def _scaled(value: float, scale: float, bounds: tuple[int, int]) -> int:
    """``round(value * scale)`` saturated to ``bounds``; NaN -> 0."""
    x = value * scale
    if x != x:  # NaN
        return 0
    lo, hi = bounds
    if x >= hi:
        return hi
    if x <= lo:
        return lo
    return round(x)


@dataclass(frozen=True)
class Frame:
    """One horizon frame.

    Attributes:
        type: message type (command < 0x4000 <= request < 0x8000 <= data).
        payload: payload bytes.
        timestamp: sender's timestamp [ms] (u32, wraps).
        flags: flags byte (bit 0 = no acknowledgment wanted).
        version: protocol version byte.

    """

    type: int
    payload: bytes = b""
    timestamp: int = 0
    flags: int = 0
    version: int = VERSION

    @property
    def is_command(self) -> bool:
        """``type < 0x4000``."""
        return self.type < 0x4000

    @property
    def is_request(self) -> bool:
        """``0x4000 <= type < 0x8000``."""
        return 0x4000 <= self.type < 0x8000

    @property
    def is_data(self) -> bool:
        """``0x8000 <= type < 0xC000``."""
        return 0x8000 <= self.type < 0xC000

    def encode(self) -> bytes:
        """Return the frame's bytes, CRC included."""
        return encode_frame(self.type, self.payload, self.timestamp, self.flags, self.version)


def encode_frame(
    msg_type: int,
    payload: bytes = b"",
    timestamp: int = 0,
    flags: int = 0,
    version: int = VERSION,
) -> bytes:
    """Build a frame.

    Args:
        msg_type: message type (u16).
        payload: at most 244 bytes.
        timestamp: [ms], taken modulo 2^32.
        flags: flags byte.
        version: version byte.

    Raises:
        ProtocolError: the payload is too long or a field is out of range.

    """
    total = HEADER_LEN + len(payload) + CRC_LEN
    if total > MAX_FRAME_LEN:
        raise ProtocolError(f"payload of {len(payload)} bytes is too long for a horizon frame")
    if not (0 <= msg_type <= 0xFFFF and 0 <= flags <= 0xFF and 0 <= version <= 0xFF):
        raise ProtocolError(
            f"frame field out of range: type=0x{msg_type:X}, flags={flags}, version={version}"
        )
    length = total - 3
    head = _HEADER.pack(
        SOH, length, (~length) & 0xFF, version, timestamp & 0xFFFFFFFF, flags, msg_type, STX
    )
    body = head + bytes(payload)
    return body + struct.pack("<H", crc16(body))


def _check(raw: bytes) -> str | None:
    """Why ``raw`` is not exactly one valid frame, or None when it is."""
    if len(raw) < MIN_FRAME_LEN:
        return f"truncated frame: {len(raw)} bytes, at least {MIN_FRAME_LEN} needed"
    if raw[0] != SOH:
        return f"no SOH: first byte 0x{raw[0]:02X}"
    if raw[1] ^ raw[2] != 0xFF:
        return f"length 0x{raw[1]:02X} does not match its complement 0x{raw[2]:02X}"
    if raw[1] + 3 < MIN_FRAME_LEN:
        return f"length field {raw[1]} is shorter than a header"
    if raw[1] + 3 > len(raw):
        return f"truncated frame: {len(raw)} of {raw[1] + 3} bytes"
    if raw[1] + 3 < len(raw):
        return f"{len(raw) - raw[1] - 3} bytes after the frame"
    if raw[11] != STX:
        return f"no STX: byte 11 is 0x{raw[11]:02X}"
    crc = struct.unpack_from("<H", raw, len(raw) - 2)[0]
    want = crc16(raw[:-2])
    if crc != want:
        return f"bad CRC: 0x{crc:04X}, computed 0x{want:04X}"
    return None


def decode_frame(raw: bytes | bytearray) -> Frame:
    """Decode exactly one frame.

    Raises:
        ProtocolError: truncated, bad SOH/STX, length not matching its complement, extra bytes,
            or a bad CRC.

    """
    data = bytes(raw)
    why = _check(data)
    if why is not None:
        raise ProtocolError(why)
    _, _, _, version, timestamp, flags, msg_type, _ = _HEADER.unpack_from(data)
    return Frame(msg_type, data[HEADER_LEN:-CRC_LEN], timestamp, flags, version)


# --- payloads ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class DiffSpeeds:
    """``SET_DIFF_WHEEL_SPEEDS`` / ``DATA_DIFF_WHEEL_SPEEDS`` payload.

    Attributes:
        left: left wheel surface speed [m/s].
        right: right wheel surface speed [m/s].
        left_accel: left wheel acceleration [m/s^2].
        right_accel: right wheel acceleration [m/s^2].

    """

    left: float
    right: float
    left_accel: float = 0.0
    right_accel: float = 0.0


def diff_speeds_payload(speeds: DiffSpeeds) -> bytes:
    """Four int16 LE: left, right speed [m/s x 100], left, right acceleration [m/s^2 x 100]."""
    return struct.pack(
        "<hhhh",
        _scaled(speeds.left, 100.0, _I16),
        _scaled(speeds.right, 100.0, _I16),
        _scaled(speeds.left_accel, 100.0, _I16),
        _scaled(speeds.right_accel, 100.0, _I16),
    )


def parse_diff_speeds(payload: bytes) -> DiffSpeeds:
    """Inverse of :func:`diff_speeds_payload`.

    Raises:
        ProtocolError: the payload is not 8 bytes.

    """
    if len(payload) != 8:
        raise ProtocolError(f"differential speeds payload has {len(payload)} bytes, expected 8")
    left, right, la, ra = struct.unpack("<hhhh", payload)
    return DiffSpeeds(left / 100.0, right / 100.0, la / 100.0, ra / 100.0)


def request_payload(frequency_hz: int) -> bytes:
    """Build a request's payload: u16 frequency [Hz] (0 = once, 0xFFFF = unsubscribe).

    Raises:
        ProtocolError: the frequency is not in ``[0, 0xFFFF]``.

    """
    if not 0 <= frequency_hz <= 0xFFFF:
        raise ProtocolError(f"request frequency {frequency_hz} Hz is outside [0, 65535]")
    return struct.pack("<H", frequency_hz)


def parse_request(payload: bytes) -> int:
    """Return a request's frequency [Hz].

    Raises:
        ProtocolError: the payload is not 2 bytes.

    """
    if len(payload) != 2:
        raise ProtocolError(f"request payload has {len(payload)} bytes, expected 2")
    return int(struct.unpack("<H", payload)[0])


def safety_payload(flags: int) -> bytes:
    """Build a ``DATA_SAFETY_SYSTEM`` payload: u16 flags."""
    return struct.pack("<H", flags & 0xFFFF)


def parse_safety(payload: bytes) -> int:
    """Return the flags of a ``DATA_SAFETY_SYSTEM`` payload.

    Raises:
        ProtocolError: the payload is not 2 bytes.

    """
    if len(payload) != 2:
        raise ProtocolError(f"safety system payload has {len(payload)} bytes, expected 2")
    return int(struct.unpack("<H", payload)[0])


def safety_reason(flags: int) -> str:
    """The names of the set safety flags, e.g. ``"emergency stop, lockout (flags 0x000A)"``."""
    names = [name for bit, name in SAFETY_FLAGS.items() if flags & bit]
    unknown = flags & ~sum(SAFETY_FLAGS)
    if unknown:
        names.append(f"unknown 0x{unknown:04X}")
    return f"{', '.join(names) or 'none'} (flags 0x{flags:04X})"


def ack_payload(code: int) -> bytes:
    """Build an acknowledgment's payload: u16 result code (0 = accepted)."""
    return struct.pack("<H", code & 0xFFFF)


def parse_ack(payload: bytes) -> int:
    """Return an acknowledgment's result code.

    Raises:
        ProtocolError: the payload is shorter than 2 bytes.

    """
    if len(payload) < 2:
        raise ProtocolError(f"acknowledgment payload has {len(payload)} bytes, expected 2")
    return int(struct.unpack_from("<H", payload)[0])


@dataclass(frozen=True)
class Encoders:
    """``DATA_ENCODER`` payload.

    Attributes:
        travels: distance travelled by each wheel since the MCU started [m].
        speeds: surface speed of each wheel [m/s].

    """

    travels: tuple[float, ...]
    speeds: tuple[float, ...]


def encoders_payload(enc: Encoders) -> bytes:
    """Build an encoders payload: u8 count, int32 travels [mm], int16 speeds [mm/s].

    Raises:
        ProtocolError: travels and speeds differ in length, or more than 40 encoders.

    """
    n = len(enc.travels)
    if len(enc.speeds) != n or n > 40:
        raise ProtocolError(
            f"encoders payload needs as many travels as speeds (<= 40), got {n} and "
            f"{len(enc.speeds)}"
        )
    travels = [_scaled(t, 1000.0, _I32) for t in enc.travels]
    speeds = [_scaled(v, 1000.0, _I16) for v in enc.speeds]
    return struct.pack(f"<B{n}i{n}h", n, *travels, *speeds)


def parse_encoders(payload: bytes) -> Encoders:
    """Inverse of :func:`encoders_payload`.

    Raises:
        ProtocolError: the payload length does not match ``1 + 6 count``.

    """
    if not payload:
        raise ProtocolError("encoders payload is empty")
    n = payload[0]
    if len(payload) != 1 + 6 * n:
        raise ProtocolError(
            f"encoders payload has {len(payload)} bytes, expected {1 + 6 * n} for {n} encoders"
        )
    values = struct.unpack_from(f"<{n}i{n}h", payload, 1)
    return Encoders(tuple(t / 1000.0 for t in values[:n]), tuple(v / 1000.0 for v in values[n:]))


# --- stream parser ----------------------------------------------------------------------------


class FrameParser:
    """Splits a byte stream into frames; skips and counts everything else.

    Bytes that cannot start a frame are ``garbage_bytes``; a header whose length does not match
    its complement is ``bad_length``; a complete candidate with a bad CRC or no STX is
    ``crc_errors`` (``bad_stx``), unless another plausible header starts inside it, in which case
    the candidate was a ``truncated`` frame and parsing resumes at that header. A candidate cut off
    by :meth:`flush` is ``truncated`` too. Nothing raises.

    Attributes:
        counters: ``frames``, ``garbage_bytes``, ``bad_length``, ``crc_errors``, ``bad_stx``,
            ``truncated``.

    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters: Counter[str] = Counter(
            frames=0, garbage_bytes=0, bad_length=0, crc_errors=0, bad_stx=0, truncated=0
        )

    @property
    def pending(self) -> int:
        """Bytes buffered, waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray) -> list[Frame]:
        """Add bytes; return the complete valid frames found, in order."""
        self._buf.extend(data)
        out: list[Frame] = []
        buf = self._buf
        while buf:
            start = buf.find(SOH)
            if start < 0:
                self.counters["garbage_bytes"] += len(buf)
                buf.clear()
                break
            if start:
                self.counters["garbage_bytes"] += start
                del buf[:start]
            if len(buf) < 3:
                break
            if buf[1] ^ buf[2] != 0xFF or buf[1] + 3 < MIN_FRAME_LEN:
                self.counters["bad_length"] += 1
                self.counters["garbage_bytes"] += 1
                del buf[:1]
                continue
            total = buf[1] + 3
            if len(buf) < total:
                break
            candidate = bytes(buf[:total])
            why = _check(candidate)
            if why is None:
                _, _, _, version, ts, flags, msg_type, _ = _HEADER.unpack_from(candidate)
                out.append(Frame(msg_type, candidate[HEADER_LEN:-CRC_LEN], ts, flags, version))
                self.counters["frames"] += 1
                del buf[:total]
                continue
            # A bad candidate: was it cut short by a frame that starts inside it?
            nxt = self._valid_start_within(buf, total)
            if nxt is not None:
                self.counters["truncated"] += 1
                self.counters["garbage_bytes"] += nxt
                del buf[:nxt]
            else:
                self.counters["bad_stx" if candidate[11] != STX else "crc_errors"] += 1
                self.counters["garbage_bytes"] += 1
                del buf[:1]
        return out

    @staticmethod
    def _valid_start_within(buf: bytearray, end: int) -> int | None:
        """Find where, in ``(0, end)``, a plausible header (SOH, len, ~len) starts."""
        i = buf.find(SOH, 1, end)
        while 0 < i < end:
            if i + 3 <= len(buf) and buf[i + 1] ^ buf[i + 2] == 0xFF:
                if buf[i + 1] + 3 >= MIN_FRAME_LEN:
                    return i
            i = buf.find(SOH, i + 1, end)
        return None

    def flush(self) -> None:
        """Drop a partial frame left in the buffer (counted as ``truncated``)."""
        if self._buf:
            if self._buf[0] == SOH:
                self.counters["truncated"] += 1
            else:
                self.counters["garbage_bytes"] += len(self._buf)
            self._buf.clear()
