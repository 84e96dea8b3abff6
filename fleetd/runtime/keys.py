"""Every Zenoh key expression and payload schema of the fleet, in one place.

Both sides (the daemon and the drivers) build keys and parse payloads only through this module.
Payloads are JSON objects (UTF-8) whatever the Zenoh encoding says, since ``zenoh put`` sends
none. Every message carries ``t``, the sender's wall clock (``time.time()``) [s], and ``seq``, a
per-sender counter; operator messages (``goal``, ``confirm``, ``estop``, ``resume``) may omit both.

Parsing is strict: malformed JSON, a wrong type, a missing or unknown field, NaN or infinity, and
anything else a payload makes the parser raise (an integer of 5000 digits, nesting too deep) raise
:class:`fleetd.errors.MessageError` with the reason; the caller drops the sample, counts it, and
changes nothing else.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, ClassVar, Literal, NamedTuple, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, model_validator

from fleetd.errors import MessageError

MAX_PAYLOAD_BYTES = 1 << 20
"""Larger payloads are rejected before parsing [bytes]."""
MAX_POINTS = 4096
"""Most obstacle points accepted in one message."""
MAX_WAYPOINTS = 100
"""Most waypoints accepted in one goal. Each waypoint is a leg the planner plans (about 1 ms a
leg on this machine, off the control thread) and the controller tracks; a route of a site
rarely needs more than a few dozen, and a longer one is sent as several goals."""
MAX_INT = 2**63 - 1
"""Largest integer a message may carry (``seq``, counters): orjson's range, so every accepted
message encodes again as it came; a larger one makes the sample invalid."""

Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]
"""A finite JSON number; strict: ``true``, ``"12"`` or ``null`` are wrong types, not numbers."""
Count = Annotated[int, Field(ge=0, le=MAX_INT, strict=True)]
"""A non-negative JSON integer up to :data:`MAX_INT`; strict: ``true``, ``"3"`` or ``3.0`` are
wrong types."""


class Keys:
    """Key expressions of one fleet, all under ``fleet/<fleet>/``.

    Args:
        fleet: the fleet name (``config.fleet``).
    """

    def __init__(self, fleet: str) -> None:
        self.fleet = fleet
        self.prefix = f"fleet/{fleet}"

    def robot(self, robot_id: str, leaf: str) -> str:
        """``fleet/<fleet>/robot/<id>/<leaf>``."""
        return f"{self.prefix}/robot/{robot_id}/{leaf}"

    def pose(self, robot_id: str) -> str:
        """Driver -> daemon: localized pose of the robot centre (:class:`PoseMsg`)."""
        return self.robot(robot_id, "pose")

    def wheels(self, robot_id: str) -> str:
        """Driver -> daemon: measured wheel speeds (:class:`WheelsMsg`)."""
        return self.robot(robot_id, "wheels")

    def obstacles(self, robot_id: str) -> str:
        """Driver -> daemon: obstacle points seen by the robot (:class:`ObstaclesMsg`)."""
        return self.robot(robot_id, "obstacles")

    def cmd(self, robot_id: str) -> str:
        """Daemon -> driver: the robot's command (:class:`CmdMsg`)."""
        return self.robot(robot_id, "cmd")

    def state(self, robot_id: str) -> str:
        """Driver -> all: the driver's own state (:class:`DriverStateMsg`)."""
        return self.robot(robot_id, "state")

    def localization(self, robot_id: str) -> str:
        """Localizer -> driver: external pose fixes (:class:`PoseMsg`), the default key."""
        return self.robot(robot_id, "localization")

    def robot_wildcard(self, leaf: str) -> str:
        """``fleet/<fleet>/robot/*/<leaf>``."""
        return f"{self.prefix}/robot/*/{leaf}"

    @property
    def goal(self) -> str:
        """Operator -> daemon: a goal, waypoints or cancel (:class:`GoalMsg`)."""
        return f"{self.prefix}/goal"

    @property
    def job(self) -> str:
        """Operator -> daemon: a transport job or its cancel (:class:`JobMsg`)."""
        return f"{self.prefix}/job"

    @property
    def confirm(self) -> str:
        """Operator -> daemon: any payload; the payload is mounted."""
        return f"{self.prefix}/confirm"

    @property
    def estop(self) -> str:
        """Anyone -> drivers and daemon: any payload stops every robot at once."""
        return f"{self.prefix}/estop"

    @property
    def resume(self) -> str:
        """Operator -> daemon: any payload releases STOPPED / a restart HOLD."""
        return f"{self.prefix}/resume"

    @property
    def status(self) -> str:
        """Daemon -> all, 5 Hz and a queryable: the fleet status."""
        return f"{self.prefix}/status"

    @property
    def telemetry(self) -> str:
        """Daemon -> all, every tick: the record line."""
        return f"{self.prefix}/telemetry"

    def alive(self, who: str) -> str:
        """Liveliness token of a driver (``<id>``) or of the daemon (``fleetd``)."""
        return f"{self.prefix}/alive/{who}"

    @property
    def alive_wildcard(self) -> str:
        """``fleet/<fleet>/alive/*``."""
        return f"{self.prefix}/alive/*"

    def robot_id_of(self, key: str) -> str | None:
        """The ``<id>`` of a ``fleet/<fleet>/robot/<id>/...`` or ``alive/<id>`` key, or None."""
        parts = str(key).split("/")
        base = self.prefix.split("/")
        if parts[: len(base)] != base or len(parts) < len(base) + 2:
            return None
        if parts[len(base)] in ("robot", "alive"):
            return parts[len(base) + 1]
        return None


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    MAX_BYTES: ClassVar[int] = 4096
    """A valid message of this kind is never larger [bytes]: a larger payload is dropped before
    it is parsed (a flood of big payloads costs the receiver nothing)."""
    MAX_BRACKETS: ClassVar[int] = 8
    """Most ``[`` plus ``{`` a valid message holds (checked before parsing, for the same
    reason: a 20000-deep array or a 5000-point list is refused in microseconds)."""


class _Stamped(_Msg):
    t: Finite
    """Sender's wall clock [s]."""
    seq: Count
    """Per-sender counter."""


class PoseMsg(_Stamped):
    """Robot centre pose in the world frame: ``x, y`` [m], ``theta`` [rad]."""

    x: Finite
    y: Finite
    theta: Finite


class WheelsMsg(_Stamped):
    """Measured wheel speeds ``left, right`` [rad/s]."""

    left: Finite
    right: Finite


class ObstaclesMsg(_Stamped):
    """Obstacle points ``[[x, y], ...]`` in the world frame [m]."""

    MAX_BYTES: ClassVar[int] = 64 * (MAX_POINTS + 1)
    MAX_BRACKETS: ClassVar[int] = MAX_POINTS + 2

    points: Annotated[list[tuple[Finite, Finite]], Field(max_length=MAX_POINTS)]


class CmdMsg(_Stamped):
    """A robot's command: ``v`` [m/s], ``omega`` [rad/s], ``left, right`` wheel speeds [rad/s].

    ``tick`` is the daemon tick that computed it and ``pose_seq`` the ``seq`` of the pose it was
    computed from (for end-to-end latency), both optional.
    """

    v: Finite
    omega: Finite
    left: Finite
    right: Finite
    tick: Count | None = None
    pose_seq: Count | None = None


class DriverStateMsg(_Stamped):
    """A driver's own state, published at 5 Hz and on every change."""

    MAX_BYTES: ClassVar[int] = 1 << 16
    MAX_BRACKETS: ClassVar[int] = 64

    backend: str
    fault: str | None = None
    deadman: bool = False
    """True while the wheels are held at zero for lack of a fresh command."""
    estopped: bool = False
    localization_stale: bool = False
    counters: dict[str, int] = {}
    hardware_estop: str | None = None
    """The robot's own e-stop (an MCU's or drive's e-stop input) is engaged, and why; the robot
    cannot move until it is released on the robot."""
    warnings: list[str] = []
    """Standing conditions that do not stop the robot but that an operator must know (e.g. a
    drive without its host watchdog)."""
    sensing: bool = False
    """This robot is configured to sense: ROS 2 ``scan_topic``, ``fake.lidar: true``, or its
    ``robots[i].sensing.required``."""
    sensor_stale: bool = False
    """Configured to sense, and its newest scan is older than ``sensing.max_age_ms`` or none was
    ever heard: the driver publishes no obstacle points meanwhile."""
    sensor: str | None = None
    """What the sensor is, for reasons (``"scan topic /r1/scan"``, ``"fake lidar"``)."""
    sensor_age_ms: float | None = None
    """Age of the newest scan [ms] (its own stamp against the driver's clock); None when none
    was ever heard or the robot does not sense."""


class GoalPose(_Msg):
    """One goal pose: centroid ``x, y`` [m], team heading ``theta_deg`` [deg]."""

    x: Finite
    y: Finite
    theta_deg: Finite = 0.0


class GoalMsg(_Msg):
    """A goal: one pose, a list of waypoints, or a cancel.

    Its size bounds follow from ``MAX_WAYPOINTS`` waypoints.

    ``{"x": 12, "y": -4, "theta_deg": 90}`` | ``{"waypoints": [{...}, ...]}`` |
    ``{"cancel": true}``.
    """

    MAX_BYTES: ClassVar[int] = 256 * (MAX_WAYPOINTS + 1)
    MAX_BRACKETS: ClassVar[int] = MAX_WAYPOINTS + 4

    t: Finite | None = None
    seq: Count | None = None
    x: Finite | None = None
    y: Finite | None = None
    theta_deg: Finite | None = None
    waypoints: Annotated[list[GoalPose], Field(min_length=1, max_length=MAX_WAYPOINTS)] | None = (
        None
    )
    cancel: StrictBool | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> GoalMsg:
        single = self.x is not None or self.y is not None or self.theta_deg is not None
        kinds = int(single) + int(self.waypoints is not None) + int(self.cancel is not None)
        if kinds != 1:
            raise ValueError(
                "a goal is exactly one of {x, y, theta_deg}, {waypoints: [...]}, {cancel: true}"
            )
        if single and (self.x is None or self.y is None):
            raise ValueError("a goal pose needs both x and y")
        if self.cancel is not None and self.cancel is not True:
            raise ValueError("cancel must be true")
        return self

    def poses(self) -> list[tuple[float, float, float]]:
        """The goal as ``[(x [m], y [m], theta [rad]), ...]``; empty for a cancel."""
        if self.cancel:
            return []
        if self.waypoints is not None:
            return [(w.x, w.y, math.radians(w.theta_deg)) for w in self.waypoints]
        assert self.x is not None and self.y is not None
        return [(self.x, self.y, math.radians(self.theta_deg or 0.0))]


JOB_ID_PATTERN = r"^[A-Za-z0-9_.:#/\-]{1,64}$"
"""A job's ``id``: 1 to 64 letters, digits and ``_ . : # / -``."""


class JobMsg(_Msg):
    """A transport job, or a cancel (``docs/jobs.md``).

    ``{"pickup": {"x": 2, "y": 0, "theta_deg": 0}, "drop": {"x": 12, "y": -4, "theta_deg":
    90}, "park": "start", "id": "crate-7"}`` | ``{"cancel": true}``. ``pickup`` and ``drop`` are
    :class:`GoalPose` s (the formation's centroid ``x, y`` [m] and heading ``theta_deg`` [deg]);
    ``park``: ``start`` (default: back to where the robots stood) or ``stay`` (back off the
    payload); ``id`` optional (:data:`JOB_ID_PATTERN`). Parsed as strictly as a goal.
    """

    MAX_BYTES: ClassVar[int] = 1024
    MAX_BRACKETS: ClassVar[int] = 4

    t: Finite | None = None
    seq: Count | None = None
    pickup: GoalPose | None = None
    drop: GoalPose | None = None
    park: Literal["start", "stay"] | None = None
    id: Annotated[str, Field(pattern=JOB_ID_PATTERN, strict=True)] | None = None
    cancel: StrictBool | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> JobMsg:
        if self.cancel is not None:
            if self.cancel is not True:
                raise ValueError("cancel must be true")
            if any(v is not None for v in (self.pickup, self.drop, self.park, self.id)):
                raise ValueError("a job is either {pickup, drop, park, id} or {cancel: true}")
            return self
        if self.pickup is None or self.drop is None:
            raise ValueError("a job needs both pickup and drop ({x, y, theta_deg} each)")
        return self

    @property
    def parking(self) -> str:
        """``park`` with its default: ``start`` or ``stay``."""
        return self.park or "start"


M = TypeVar("M", bound=BaseModel)

try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - orjson is a dependency; the stdlib path still works
    _orjson = None  # type: ignore[assignment]


def decode_json(payload: bytes | bytearray | memoryview | str) -> Any:
    """Decode a payload as UTF-8 JSON, whatever its Zenoh encoding.

    Raises:
        MessageError: too large, not UTF-8, not JSON, or containing NaN/Infinity literals.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if _orjson is not None:
        try:  # 2-3x faster on the numbers of dense scans; strict like the checks below
            return _orjson.loads(raw)
        except _orjson.JSONDecodeError:
            pass  # the standard library says precisely why (or accepts it, as it always did)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise MessageError("payload is not UTF-8 text") from None

    def _no_constants(name: str) -> Any:
        raise MessageError(f"non-finite number {name} in payload")

    try:
        data = json.loads(text, parse_constant=_no_constants)
    except MessageError:
        raise
    except (json.JSONDecodeError, RecursionError) as exc:
        raise MessageError(f"malformed JSON: {exc}") from None
    except Exception as exc:  # e.g. ValueError: an integer of more than 4300 digits
        raise MessageError(f"unusable JSON: {type(exc).__name__}: {exc}"[:300]) from None
    if _orjson is not None:  # orjson refused it: an integer beyond a double is the usual cause
        _no_big_ints(data)
    return data


def _no_big_ints(data: Any) -> None:
    """Refuse an integer outside orjson's range (beyond a double: orjson refuses to parse it).

    Such a number never belongs in a fleet message, and downstream it would not convert to a
    float (``OverflowError``) or encode again. Only called on what orjson refused (rare).

    Raises:
        MessageError: an integer of more than 64 bits.
    """
    stack = [data]
    while stack:
        v = stack.pop()
        if type(v) is int and not -(2**63) <= v < 2**64:
            raise MessageError(f"integer of {len(str(abs(v)))} digits: too large for a message")
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)


def parse(model: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Decode and validate a payload as ``model``.

    Raises:
        MessageError: with the first field path and reason.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    limit = getattr(model, "MAX_BYTES", MAX_PAYLOAD_BYTES)
    if len(raw) > limit:
        raise MessageError(f"payload of {len(raw)} bytes exceeds {limit} for {model.__name__}")
    brackets = getattr(model, "MAX_BRACKETS", None)
    if brackets is not None and raw.count(b"[") + raw.count(b"{") > brackets:
        raise MessageError(f"payload nests or lists more than {model.__name__} can hold")
    data = decode_json(raw)
    if not isinstance(data, dict):
        raise MessageError(f"payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "<payload>"
        raise MessageError(f"{where}: {e['msg']}"[:300]) from None
    except Exception as exc:  # anything a hostile payload makes the validator raise
        raise MessageError(f"invalid payload: {type(exc).__name__}"[:300]) from None


def parse_obstacles(payload: bytes | bytearray | memoryview | str) -> tuple[ObstaclesMsg, Any]:
    """Parse an :class:`ObstaclesMsg`; return it and its points as an ``(k, 2)`` array [m].

    Dense scans (1000 points, 10 times a second per robot) skip the per-number model check in
    the common case: a payload with exactly the keys ``t``, ``seq``, ``points`` and no string,
    ``true``, ``false`` or ``null`` in it is checked as one numpy array (shape ``(k, 2)`` with
    ``k <= MAX_POINTS``, finite; ``t`` a finite number, ``seq`` a non-negative integer); the
    message returned then has no points (they are in the array). Anything else goes through
    :func:`parse`, so the verdict is the model's either way.

    Raises:
        MessageError: as :func:`parse`.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    fast = _scan_fast(raw)
    if fast is not None:
        t, seq, arr = fast
        return ObstaclesMsg.model_validate({"t": t, "seq": seq, "points": []}), arr
    msg = parse(ObstaclesMsg, raw)
    return msg, _points_array(msg.points)


SMALL_SCAN = 64
"""Points of a scan up to which :func:`parse_scan` checks them in Python rather than numpy."""


class Stamp(NamedTuple):
    """A valid message's stamp: ``t`` [s], ``seq`` (what the daemon keeps of a scan)."""

    t: float
    seq: int


def parse_scan(payload: bytes | bytearray | memoryview | str) -> tuple[Stamp, Any]:
    """:func:`parse_obstacles` for the daemon: the scan's stamp and its points ``(k, 2)`` [m].

    The same verdict and the same points, without building a model of the common payload.

    Raises:
        MessageError: as :func:`parse`.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    fast = _scan_fast(raw)
    if fast is not None:
        return Stamp(fast[0], fast[1]), fast[2]
    msg = parse(ObstaclesMsg, raw)
    return Stamp(msg.t, msg.seq), _points_array(msg.points)


def _points_array(points: Any) -> Any:
    import numpy as np

    return np.asarray(points, dtype=float).reshape(-1, 2)


def _scan_fast(raw: bytes) -> tuple[float, int, Any] | None:
    """``(t, seq, points (k, 2))`` of a plain scan payload, or None: the model decides."""
    if not (
        len(raw) <= ObstaclesMsg.MAX_BYTES
        and raw.count(b'"') == 6
        and raw.count(b"[") <= ObstaclesMsg.MAX_BRACKETS
        and b"true" not in raw
        and b"false" not in raw
        and b"null" not in raw
    ):
        return None
    import numpy as np

    data = decode_json(raw)
    if not (isinstance(data, dict) and data.keys() == {"t", "seq", "points"}):
        return None
    t, seq, pts = data["t"], data["seq"], data["points"]
    if not (
        (type(t) is float or (type(t) is int and abs(t) < 2**63))
        and math.isfinite(t)
        and type(seq) is int
        and 0 <= seq <= MAX_INT
        and type(pts) is list
        and len(pts) <= MAX_POINTS
    ):
        return None
    if not pts:  # an empty scan, every tick of a robot that sees nothing
        return float(t), seq, np.zeros((0, 2))
    if len(pts) <= SMALL_SCAN:  # a few points: checked in Python, cheaper than numpy's calls
        for p in pts:
            if type(p) is not list or len(p) != 2:
                return None
            for v in p:
                if (type(v) is not float and type(v) is not int) or not math.isfinite(v):
                    return None
        return float(t), seq, np.array(pts, dtype=float)
    try:
        arr = np.array(pts, dtype=float)
    except (ValueError, TypeError):  # ragged, or not numbers
        return None
    if arr.shape != (len(pts), 2) or not np.isfinite(arr).all():
        return None
    return float(t), seq, arr


class PoseSample(NamedTuple):
    """A valid :class:`PoseMsg`'s values: ``t`` [s], ``seq``, ``x, y`` [m], ``theta`` [rad]."""

    t: float
    seq: int
    x: float
    y: float
    theta: float


class WheelsSample(NamedTuple):
    """A valid :class:`WheelsMsg`'s values: ``t`` [s], ``seq``, ``left, right`` [rad/s]."""

    t: float
    seq: int
    left: float
    right: float


_POSE_KEYS = frozenset(PoseMsg.model_fields)
_WHEELS_KEYS = frozenset(WheelsMsg.model_fields)


def _plain(data: Any, keys: frozenset[str], floats: tuple[str, ...]) -> bool:
    """Whether ``data`` is exactly ``keys`` with finite float ``floats`` and an int ``seq``."""
    if type(data) is not dict or data.keys() != keys:
        return False
    seq = data["seq"]
    if type(seq) is not int or not 0 <= seq <= MAX_INT:
        return False
    for name in floats:
        v = data[name]
        if type(v) is not float or not math.isfinite(v):
            return False
    return True


def parse_pose(payload: bytes | bytearray | memoryview | str) -> PoseSample:
    """Parse a :class:`PoseMsg` (20 of them a second per robot): its values, checked once.

    The common payload (exactly the five fields, finite floats, a non-negative integer
    ``seq``) is checked on the decoded JSON in a few microseconds; anything else goes through
    :func:`parse`, so the verdict is the model's either way.

    Raises:
        MessageError: as :func:`parse`.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if _orjson is not None and len(raw) <= PoseMsg.MAX_BYTES:
        try:
            data = _orjson.loads(raw)
        except _orjson.JSONDecodeError:
            data = None
        if _plain(data, _POSE_KEYS, ("t", "x", "y", "theta")):
            return PoseSample(data["t"], data["seq"], data["x"], data["y"], data["theta"])
    m = parse(PoseMsg, raw)
    return PoseSample(m.t, m.seq, m.x, m.y, m.theta)


def parse_wheels(payload: bytes | bytearray | memoryview | str) -> WheelsSample:
    """Parse a :class:`WheelsMsg` as :func:`parse_pose` parses a pose.

    Raises:
        MessageError: as :func:`parse`.
    """
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    if _orjson is not None and len(raw) <= WheelsMsg.MAX_BYTES:
        try:
            data = _orjson.loads(raw)
        except _orjson.JSONDecodeError:
            data = None
        if _plain(data, _WHEELS_KEYS, ("t", "left", "right")):
            return WheelsSample(data["t"], data["seq"], data["left"], data["right"])
    m = parse(WheelsMsg, raw)
    return WheelsSample(m.t, m.seq, m.left, m.right)


def encode(msg: BaseModel | dict[str, Any]) -> bytes:
    """Encode a message (or a plain dict) as compact UTF-8 JSON.

    Raises:
        MessageError: the message holds NaN or infinity.
    """
    data = msg.model_dump(exclude_none=True) if isinstance(msg, BaseModel) else msg
    try:
        return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()
    except ValueError as exc:
        raise MessageError(f"cannot encode message: {exc}") from None


def encode_finite(data: dict[str, Any]) -> bytes:
    """:func:`encode` of a plain dict whose numbers the caller has checked are finite.

    The same JSON values by orjson, several times faster (a float may be spelled otherwise:
    ``0.00001`` for ``1e-05``); for the messages of every tick (poses, wheels, commands). A NaN
    given here would be written as null, not refused: check first, or call :func:`encode`.
    """
    if _orjson is None:  # pragma: no cover - orjson is a dependency
        return encode(data)
    try:
        return bytes(_orjson.dumps(data, option=_orjson.OPT_SERIALIZE_NUMPY))
    except TypeError:  # what orjson does not know (a big integer...): the standard way
        return encode(data)
