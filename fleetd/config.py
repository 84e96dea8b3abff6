"""The fleet configuration: pydantic models, validated once by :func:`load_config`.

Units: lengths [m], angles in the file [deg] (``theta_deg``, ``arrive_heading_deg``), wheel
speeds [rad/s], rates [Hz], durations [ms] or [s] as the field name says. Every model forbids
unknown fields, so a typo is an error naming the field, not a silently ignored setting.

Example (see ``config/square4.yaml``)::

    fleet: demo
    rate_hz: 50
    robot: {offset: 0.3, wheel_radius: 0.165, track: 0.555, wheel_speed_max: 6.0,
            wheel_speed_min: -6.0}
    robots:
      - {id: r1, start: {x: 1.3, y: 1.0, theta_deg: 0}}
    formation: {shape: [[1, 1], [1, -1], [-1, -1], [-1, 1]], edges: all,
                heading_weights: [0.5, 0.5, 0, 0]}
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from fleetd.errors import ConfigError
from fleetd.geometry import Circle, Obstacle, Polygon
from fleetd.graph import is_degenerate, resolve_edges

if TYPE_CHECKING:
    from fleetd.gridmap import GridMap

ID_PATTERN = r"^[A-Za-z0-9_\-]{1,64}$"
"""Robot ids and fleet names appear in Zenoh keys: letters, digits, ``_`` and ``-`` only."""
RESERVED_ID = "fleetd"
"""Not a robot id: ``alive/fleetd`` is the daemon's liveliness token."""

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Point = tuple[Finite, Finite]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Pose2D(_Model):
    """A planar pose: ``x, y`` [m], ``theta_deg`` [deg]."""

    x: Finite
    y: Finite
    theta_deg: Finite = 0.0

    @property
    def theta(self) -> float:
        """Heading [rad]."""
        return math.radians(self.theta_deg)

    def as_tuple(self) -> tuple[float, float, float]:
        """``(x [m], y [m], theta [rad])``."""
        return (self.x, self.y, self.theta)


class RobotParams(_Model):
    """Kinematic parameters of one differential-drive robot.

    Defaults are Husky-class numbers (Clearpath Husky A200; the paper gives none).
    """

    offset: Positive = 0.3
    """``l``: distance of the controlled point ahead of the robot centre [m] (eq. 4)."""
    wheel_radius: Positive = 0.165
    """``r`` [m]."""
    track: Positive = 0.555
    """``b``: distance between the left and right wheels [m]."""
    wheel_speed_max: Finite = 6.0
    """Upper wheel speed limit, both wheels [rad/s]."""
    wheel_speed_min: Finite = -6.0
    """Lower wheel speed limit, both wheels [rad/s]."""

    @model_validator(mode="after")
    def _limits(self) -> RobotParams:
        if not self.wheel_speed_min <= 0.0 <= self.wheel_speed_max:
            raise ValueError(
                "wheel speed limits must satisfy wheel_speed_min <= 0 <= wheel_speed_max "
                f"(stopping must be allowed), got [{self.wheel_speed_min}, "
                f"{self.wheel_speed_max}]"
            )
        if self.wheel_speed_max - self.wheel_speed_min <= 0.0:
            raise ValueError("wheel_speed_max must be greater than wheel_speed_min")
        return self


class CanConfig(_Model):
    """CiA 402 drives over CAN, one node per wheel (``can`` backend)."""

    interface: str = "socketcan"
    """python-can interface name (``socketcan``, ``pcan``, ``virtual``, ...)."""
    channel: str = "can0"
    bitrate: Annotated[int, Field(gt=0)] = 500_000
    """[bit/s]."""
    node_left: Annotated[int, Field(ge=1, le=127)] = 1
    node_right: Annotated[int, Field(ge=1, le=127)] = 2
    counts_per_rev: Positive = 4096.0
    """Encoder counts per motor revolution [counts]."""
    gear_ratio: Positive = 1.0
    """Motor revolutions per wheel revolution [-]."""
    velocity_units_per_count: Positive = 1.0
    """Drive velocity unit (0x60FF, 0x606C) per encoder count per second [-]."""
    sign_left: Literal[1, -1] = 1
    sign_right: Literal[1, -1] = -1
    """Motor direction per side: a mirrored motor spins the other way for forward motion."""
    sync_period_ms: NonNegative = 0.0
    """SYNC producer period [ms]; 0 = no SYNC (PDOs sent on change / event timer)."""
    heartbeat_timeout_ms: Positive = 500.0
    """A drive whose heartbeat is older than this is faulted [ms]."""
    heartbeat_period_ms: Annotated[int, Field(gt=0, le=65535)] = 100
    """Heartbeat producer time written to each drive's 0x1017 at start-up [ms]."""
    pdo_period_ms: Annotated[int, Field(gt=0, le=65535)] = 10
    """TPDO event timer written to the drives when SYNC is off [ms]."""
    state_timeout_ms: Positive = 500.0
    """Each CiA 402 state transition (and the fault reset) must complete within this [ms]."""
    sdo_timeout_ms: Positive = 300.0
    """How long each SDO request waits for the drive's answer [ms] (canopen's own default; the
    request is then aborted, not sent again); a CAN gateway over a network may want more."""
    eds: str | None = None
    """EDS/DCF file of the drives (path, relative to the working directory): it decides which
    objects the backend writes, within its limits; None = ask each drive (read sub-index 0,
    probe each object before writing it)."""
    eds_left: str | None = None
    """EDS/DCF of the left drive where the two sides differ (overrides ``eds`` for it)."""
    eds_right: str | None = None
    """EDS/DCF of the right drive where the two sides differ (overrides ``eds`` for it)."""
    watchdog: Literal["auto", "heartbeat", "guarding", "none"] = "auto"
    """The drives' watchdog of this host: ``heartbeat`` (consumer heartbeat 0x1016 of the host's
    heartbeat), ``guarding`` (node guarding 0x100C / 0x100D: the host's guarding remote frames,
    0x1017 = 0), ``auto`` (heartbeat where the drive has 0x1016, else guarding, else refuse to
    start), ``none`` (no drive watchdog: a standing ``state.warnings`` entry)."""
    feedback_timeout_ms: Positive = 200.0
    """A drive whose feedback (TPDO1 statusword + velocity, TPDO2 position) is older than this
    is faulted [ms]; more than twice the feedback period."""
    host_node_id: Annotated[int, Field(ge=1, le=127)] = 127
    """CANopen node id of this host: its heartbeat goes out on COB-ID ``0x700 + host_node_id``
    and each drive's consumer heartbeat 0x1016 watches it [-]."""
    host_heartbeat_ms: Annotated[int, Field(gt=0, le=65535)] = 100
    """Period of the host's heartbeat (NMT state OPERATIONAL) and of its node-guarding remote
    frames (0x100C guard time) [ms]; at most half of ``host_timeout_ms``, so that one lost
    frame does not stop the drives."""
    host_timeout_ms: Annotated[int, Field(gt=0, le=65535)] = 300
    """Consumer heartbeat time written to each drive's 0x1016:01, or node guarding's life time
    (0x100C x 0x100D): a drive that hears nothing from the host for this long stops by itself
    (0x6007 = 3) [ms]."""
    require_drive_watchdog: bool = True
    """A drive whose watchdog cannot be armed (no 0x1016 nor 0x100C / 0x100D for ``auto``, a
    refusal, another value read back) fails the start-up; false = start anyway with a loud
    warning and a standing ``state.warnings`` entry (``watchdog: none`` starts without one
    either way)."""


class SerialConfig(_Model):
    """Clearpath Husky A200 MCU over a serial port (``serial`` backend, horizon protocol)."""

    port: str = "/dev/ttyUSB0"
    baud: Annotated[int, Field(gt=0)] = 115200
    ack_timeout_ms: Positive = 100.0
    """Resend a command not acknowledged within this time [ms]."""
    retries: Annotated[int, Field(ge=0)] = 3
    feedback_hz: Positive = 50.0
    """Requested rate of wheel speed and encoder feedback [Hz]."""
    acceleration: NonNegative = 5.0
    """Wheel acceleration sent with each speed command [m/s^2] (5.0 = the A200's default)."""
    dither: bool = False
    """Spread the 1 cm/s rounding of the speed commands over successive frames (error
    feedback), so that the mean speed sent equals the speed asked for; off = each frame is the
    speed asked for, rounded."""
    feedback_timeout_ms: Positive = 500.0
    """No wheel feedback (0x8200 / 0x8800) for this long -> fault [ms]."""
    safety_hz: Positive = 10.0
    """Requested rate of the MCU's safety system status (0x8010: e-stop, lockout, command
    timeout flags) [Hz]; the e-stop shows in the driver's ``state.hardware_estop``."""


_ROS_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
ROS_NAME_PATTERN = rf"^/?{_ROS_TOKEN}(/{_ROS_TOKEN})*$"
"""A ROS 2 topic name, relative (``cmd_vel``) or absolute (``/a200_0000/cmd_vel``): tokens of
letters, digits and ``_`` that do not start with a digit, joined by ``/`` (no ``~``, no ``{}``
substitutions, no trailing ``/``)."""
ROS_NAMESPACE_PATTERN = rf"^(/?{_ROS_TOKEN}(/{_ROS_TOKEN})*)?$"
"""A ROS 2 namespace: like a topic name, or empty (the root namespace)."""
ROS_NAME = Annotated[str, Field(pattern=ROS_NAME_PATTERN)]
ROS_NAMESPACE = Annotated[str, Field(pattern=ROS_NAMESPACE_PATTERN)]
ENDPOINT_PATTERN = r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$"
"""A Zenoh locator, ``<protocol>/<address>`` (``tcp/192.168.131.1:7447``)."""
Endpoint = Annotated[str, Field(pattern=ENDPOINT_PATTERN)]


class Ros2Config(_Model):
    """A ROS 2 robot reached over Zenoh (``ros2`` backend, ``docs/ros2.md``).

    Topic names are resolved like ROS 2 does: a relative name is put under ``namespace``, an
    absolute one (leading ``/``) is used as it is.
    """

    transport: Literal["rmw_zenoh", "bridge"] = "rmw_zenoh"
    """``rmw_zenoh``: the robot runs ROS 2 on rmw_zenoh (keys with type and hash, attachments);
    ``bridge``: the robot runs DDS and a ``zenoh-bridge-ros2dds`` (keys = ROS names)."""
    domain_id: Annotated[int, Field(ge=0, le=232)] = 0
    """``ROS_DOMAIN_ID`` of the robot (rmw_zenoh: the first chunk of every key)."""
    namespace: ROS_NAMESPACE = ""
    """The robot's ROS namespace (Clearpath: the serial number, ``a200_0000``)."""
    distro: Literal["jazzy", "humble"] = "jazzy"
    """ROS 2 distribution of the robot: message definitions and the type hash in the key
    (``RIHS01_<sha256>`` on Jazzy, ``TypeHashNotSupported`` on Humble)."""
    cmd_topic: ROS_NAME = "cmd_vel"
    """Where the robot takes its velocity command."""
    cmd_type: Literal["TwistStamped", "Twist"] = "TwistStamped"
    """``geometry_msgs/msg/TwistStamped`` (Clearpath on Jazzy) or ``Twist`` (Humble)."""
    odom_topic: ROS_NAME = "platform/odom/filtered"
    """``nav_msgs/msg/Odometry``: the pose is ``start`` composed with it, and the measured wheel
    speeds come from its twist."""
    pose_topic: ROS_NAME | None = None
    """``geometry_msgs/msg/PoseWithCovarianceStamped`` already in the fleet's world frame (a
    localizer's ``amcl_pose``); when set it is the pose, and odometry gives the wheel speeds."""
    scan_topic: ROS_NAME | None = None
    """``sensor_msgs/msg/LaserScan``: its points become the robot's ``obstacles``."""
    estop_topic: ROS_NAME | None = None
    """``std_msgs/msg/Bool``, true while the robot's own e-stop holds it (Clearpath:
    ``platform/emergency_stop``): reported as the driver's ``hardware_estop`` (the daemon holds
    the fleet)."""
    bridge_namespace: ROS_NAMESPACE | None = None
    """``namespace`` option of the robot's zenoh-bridge-ros2dds (prefix of its keys)."""
    connect: Annotated[list[Endpoint], Field(min_length=1)] = ["tcp/127.0.0.1:7447"]
    """Endpoints of the robot's Zenoh router (rmw_zenohd or the bridge), client mode."""
    odom_timeout_ms: Positive = 5000.0
    """The driver waits this long at start-up for the first odometry (and pose) [ms]."""
    odom_stale_ms: Positive = 200.0
    """Odometry (or pose) older than this is stale: the driver publishes no pose [ms] (the
    default is the daemon's ``watchdog.pose_timeout_ms``: the pose is stamped when the driver
    reads it, so it must not be older than the watchdog accepts)."""
    pose_stale_ms: Positive = 10000.0
    """A ``pose_topic`` fix older than this makes the pose stale [ms]; between fixes the pose
    follows the odometry (a localizer publishes only after the robot moved)."""
    stamp_commands: bool = False
    """Stamp TwistStamped with this machine's wall clock; off = a zero stamp (the robot's
    controller then uses its own clock). Only with clocks synchronized (chrony, PTP)."""
    scan_pose: Pose2D = Pose2D(x=0.0, y=0.0)
    """Pose of the laser in the robot's base frame (``x, y`` [m], ``theta_deg`` [deg])."""
    max_scan_points: Annotated[int, Field(ge=1, le=4096)] = 256
    """At most this many scan points per tick, nearest first."""


class LocalizationConfig(_Model):
    """Where a driver gets the pose it publishes."""

    source: Literal["odometry", "external", "backend"] = "backend"
    """``backend``: the backend's own pose (fake driver: its exact simulated pose);
    ``odometry``: integrated wheel feedback; ``external``: fixes from a localizer on ``key``,
    propagated by odometry between fixes."""
    key: str | None = None
    """Key of external fixes; default ``fleet/<fleet>/robot/<id>/localization``."""
    stale_ms: Positive = 500.0
    """An external fix older than this is reported stale in the status [ms]."""


class FakeConfig(_Model):
    """The loopback fake backend's test options."""

    pose_noise: NonNegative = 0.0
    """Standard deviation of the published pose's position noise [m]."""
    latency_ms: NonNegative = 0.0
    """A command takes effect this long after it is received [ms]."""
    loss_pct: Annotated[float, Field(ge=0, le=100)] = 0.0
    """Share of received commands dropped at random [%]."""
    pose_latency_ms: NonNegative = 0.0
    """Each pose is published this long after it was measured (its ``t`` stays the measurement
    time) [ms]."""
    seed: int | None = None
    """Random seed of noise and loss; None = from the OS."""
    lidar: bool = True
    """Simulate the ideal lidar against the configured obstacles; false = publish no obstacle
    points, like a backend without a sensor (CAN, serial): a stand-in for hardware in tests."""
    lidar_hz: Positive = 10.0
    """Scans per second of the fake lidar [Hz], as a 2-D lidar's (10-40 Hz): a new scan at most
    this often (and at most once per driver tick); between two scans the driver publishes no
    points and the daemon keeps the last scan's until ``sensing.max_age_ms``. Its period must
    be shorter than ``sensing.max_age_ms`` (checked when a fake backend is built)."""
    lidar_fail_after_m: NonNegative | None = None
    """Fault injection: the lidar goes silent (no new scan, the last one keeps its stamp) once
    the robot has truly travelled this far [m]; None = never."""
    lidar_fail_after_s: NonNegative | None = None
    """Fault injection: the lidar goes silent this long after the backend's first step [s];
    None = never."""
    drive_timeout_ms: NonNegative = 400.0
    """The simulated drive's own command watchdog, as a real drive has (a CANopen drive's
    heartbeat consumer, the Husky MCU's command timeout): with no wheel command from its
    driver for this long the motors stop on their own, so a driver process that the OS does
    not run for a while (a loaded machine) leaves its robot at most this much motion behind
    [ms]; never less than three driver periods (``3 / driver.rate_hz``); 0 = none (the wheels
    keep their last speed)."""


class RobotSensing(_Model):
    """A robot's own sensing requirement (``robots[i].sensing``)."""

    required: bool = False
    """The robot must sense: with a backend that has no sensor of its own (CAN, serial,
    ``fake.lidar: false``) the driver watches ``robot/<id>/obstacles`` of a separate sensor
    process and reports ``sensor_stale`` when its points are older than ``sensing.max_age_ms``
    or never came. A ROS 2 ``scan_topic`` or the fake lidar make a robot sensing without it."""


class RobotEntry(_Model):
    """One robot of the fleet; kinematic fields override the fleet's ``robot:`` defaults."""

    id: Annotated[str, Field(pattern=ID_PATTERN)]
    start: Pose2D | None = None
    """Start pose of the fake driver and the simulator."""
    offset: Positive | None = None
    wheel_radius: Positive | None = None
    track: Positive | None = None
    wheel_speed_max: Finite | None = None
    wheel_speed_min: Finite | None = None
    can: CanConfig | None = None
    serial: SerialConfig | None = None
    localization: LocalizationConfig | None = None
    ros2: Ros2Config | None = None
    """This robot's ROS 2 settings; fields given here override the fleet's ``ros2:``."""
    sensing: RobotSensing | None = None
    """This robot's sensing requirement (``required``)."""


class FormationConfig(_Model):
    """The rigid formation (eq. 7-13)."""

    shape: list[Point]
    """Offset points in the formation frame, one per robot, in ``robots`` order [m]."""
    edges: Literal["all", "rigid"] | list[tuple[int, int]] = "all"
    """``all`` pairs (the paper), ``rigid`` (2n-3 edges) or an explicit list of index pairs."""
    heading_weights: list[NonNegative] | None = None
    """``a_i`` of eq. 12, summing to 1; default: the robots of the shape's largest ``x`` (of its
    largest ``y`` when every robot has the largest ``x``: a line across the x axis)."""
    task: Literal["auto", "distances", "frame"] = "auto"
    """How level 1 holds the shape: ``distances`` (the paper's inter-distances over ``edges``),
    ``frame`` (each offset point's position relative to the centroid in the team frame; any
    shape, lines included), ``auto`` (``distances`` unless the shape is degenerate for them,
    e.g. collinear, then ``frame``)."""


class Gains(_Model):
    """Task gains ``lambda`` of eq. 2 [1/s]."""

    formation: Positive = 1.0
    position: Positive = 0.5
    heading: Positive = 0.5
    obstacle_individual: Positive = 1.0
    obstacle_team: Positive = 1.0
    individual: Positive = 1.0
    """A robot on its own in a job's ASSEMBLE and RETURN: its position and heading gain
    (``docs/jobs.md``)."""


class Safety(_Model):
    """Obstacle avoidance distances (eq. 17-20) [m]."""

    individual: NonNegative = 0.4
    """``d_s_i``: least distance of a robot's offset point to an obstacle point [m]."""
    team: NonNegative = 2.5
    """``d_s_t``: least distance of the formation centroid to an obstacle point [m]."""
    sensing_range: Positive = 4.0
    """Obstacle points farther than this are ignored [m]."""


class Sensing(_Model):
    """How the daemon builds each tick's obstacle points (``fleetd/safety/obstacles.py``)."""

    known_obstacles: bool = True
    """Add the configured ``obstacles`` to the drivers' points every tick (the closest point of
    each shape to each offset point and to the centroid, within ``safety.sensing_range``), so
    the map binds on backends that sense nothing (CAN, serial); false only for tests of the
    drivers' own sensing."""
    max_age_ms: Positive = 500.0
    """A driver's obstacle points older than this are dropped [ms]."""
    sectors: Annotated[int, Field(ge=0, le=720)] = 16
    """Reduction: around each offset point and the centroid only the nearest point of each of
    this many angular sectors is kept, so that dense scans cost at most ``sectors x (n + 1)``
    QP rows; 0 = no reduction [-]."""


class SiteConfig(_Model):
    """Several teams on one site: each daemon avoids the other teams' robots."""

    avoid_teams: Literal["all"] | list[Annotated[str, Field(pattern=ID_PATTERN)]] = "all"
    """Whose robots this daemon takes as obstacles: ``all`` other fleets under the same router,
    or a list of fleet names (``[]``: none). Their published poses become obstacle points."""
    footprint_radius: Positive = 0.6
    """Radius of another team's robot around its published centre [m] (Husky A200: 0.6)."""
    footprint_points: Annotated[int, Field(ge=1, le=64)] = 8
    """Points on that circle (plus its centre) per robot [-]."""
    max_age_ms: Positive = 500.0
    """Another team's robot whose last pose is older than this is reported ``stale`` in the
    status (it stays an obstacle, growing, see ``forget_s``) [ms]."""
    forget_s: Positive | None = None
    """Another team's robot whose last pose is older than this is forgotten; None = never (a
    crashed neighbour is still physically there) [s]."""
    top_speed: Positive | None = None
    """How fast the other teams' robots can move [m/s]: their footprint grows by this times the
    age of their last pose (capped, ``max_growth``); None = this team's own top speed (its
    largest wheel speed times its wheel radius)."""
    top_speeds: dict[Annotated[str, Field(pattern=ID_PATTERN)], Positive] = {}
    """Per team name: its top speed [m/s], over ``top_speed``."""
    max_growth: NonNegative = 1.0
    """Cap of that growth [m]: a robot whose driver or link died is stopped by its own deadman
    within a fraction of a second, well within a metre (only real hardware can confirm how far
    one coasts)."""


class Stages(_Model):
    """The S1/S2 state machine thresholds."""

    enter_s2: Positive = 0.02
    """S1 -> S2 when ``||d_f - d_f*||`` falls below this [m]."""
    back_to_s1: Positive = 0.10
    """S2 -> S1 when ``||d_f - d_f*||`` exceeds this [m]."""
    arrive_position: Positive = 0.05
    """ARRIVED when the centroid is this close to the final goal [m]..."""
    arrive_heading_deg: Positive = 2.0
    """... and the team heading this close to the goal heading [deg]."""
    waypoint_radius: Positive = 0.5
    """An intermediate waypoint counts as passed within this distance [m]."""
    payload: Literal["auto", "confirm"] = "auto"
    """``confirm``: hold after S1 until the payload is confirmed; ``auto``: go on at once."""
    start_ramp_s: NonNegative = 0.25
    """Soft start of S2: over this long after each entry into S2 the navigation task asks for
    at most ``t / start_ramp_s`` of the fleet's top centroid speed and heading rate, so the
    fleet accelerates smoothly instead of jumping to full speed in one tick; 0 = off (the
    paper's step) [s]."""
    stall_s: NonNegative = 10.0
    """S2 without progress towards the target for this long is reported as a stall (status
    ``stalled_s`` and reason; the commands are unchanged); 0 = off [s]."""
    stall_progress: Positive = 0.05
    """Progress = the centroid this much closer to the target than at the last progress [m]..."""
    stall_progress_deg: Positive = 2.0
    """... or the team heading error this much smaller [deg]."""

    @model_validator(mode="after")
    def _hysteresis(self) -> Stages:
        if self.back_to_s1 <= self.enter_s2:
            raise ValueError(
                f"back_to_s1 ({self.back_to_s1}) must exceed enter_s2 ({self.enter_s2})"
            )
        return self


class PlanningConfig(_Model):
    """Settings of the team path planner (``planner: visibility``, fleetd/control/planner.py)."""

    margin: NonNegative = 0.5
    """Added to ``safety.team`` when the obstacles are inflated for planning [m]."""
    circle_sides: Annotated[int, Field(ge=6, le=64)] = 16
    """Sides of the polygon circumscribing each inflated circle (and round corner) [-]."""
    point_radius: Positive = 0.1
    """At a replan after a stall, each sensed obstacle point is a circle of this radius [m]."""
    worker: Literal["process", "thread"] = "process"
    """Where the daemon plans, off its control thread: ``process``, a planner process forked
    from the daemon (a plan never holds the interpreter lock the loop needs; a thread where
    ``os.fork`` is missing), or ``thread``, a thread of the daemon."""


class JobsConfig(_Model):
    """Transport jobs: the robots' own phases ASSEMBLE and RETURN (``docs/jobs.md``)."""

    separation: Positive = 0.9
    """Least distance between two robots' offset points while they drive on their own [m];
    a robot's centre keeps 0.75 of it from the other robot's centre and offset point. Never
    less than ``safety.individual`` (the larger is used); for a pair parked (or placed in
    their slots) closer than this, 0.95 of their distance there."""
    speed: Positive = 0.5
    """Top speed of an offset point on its own [m/s]."""
    route_margin: NonNegative = 0.2
    """A robot's route keeps its offset point ``safety.individual`` plus this from the
    obstacles and the payload's footprint [m]."""
    approach: Positive = 1.0
    """Length of each robot's last straight approach into its slot or parking spot, and of
    its first way out of it [m]."""


class CircleObstacle(_Model):
    """A round obstacle: ``center`` [m], ``radius`` [m]."""

    center: Point
    radius: Positive


class CircleEntry(_Model):
    """``{circle: {center: [x, y], radius: r}}``."""

    circle: CircleObstacle


class PolygonEntry(_Model):
    """``{polygon: [[x, y], ...]}``: vertices in the world frame [m]."""

    polygon: list[Point]

    @field_validator("polygon")
    @classmethod
    def _enough(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if len(v) < 3:
            raise ValueError(f"a polygon needs at least 3 vertices, got {len(v)}")
        a = np.asarray(v)
        area = 0.5 * abs(
            float(np.dot(a[:, 0], np.roll(a[:, 1], -1)) - np.dot(a[:, 1], np.roll(a[:, 0], -1)))
        )
        if area <= 1e-9:
            raise ValueError("a polygon must have a non-zero area")
        return v


def _obstacle_kind(v: Any) -> str | None:
    if isinstance(v, dict):
        kinds = [k for k in ("circle", "polygon") if k in v]
        return kinds[0] if len(kinds) == 1 else None
    if isinstance(v, CircleEntry):
        return "circle"
    if isinstance(v, PolygonEntry):
        return "polygon"
    return None


ObstacleEntry = Annotated[
    Annotated[CircleEntry, Tag("circle")] | Annotated[PolygonEntry, Tag("polygon")],
    Discriminator(
        _obstacle_kind,
        custom_error_type="obstacle_kind",
        custom_error_message=(
            "an obstacle is {circle: {center, radius}} or {polygon: [[x, y], ...]}"
        ),
    ),
]


class MapSource(_Model):
    """The site's map: a nav2 ``map_server`` YAML and its image (``docs/maps.md``, issue 21).

    ``map: site.yaml`` is short for ``map: {file: site.yaml}``.
    """

    file: Annotated[str, Field(min_length=1)]
    """The map's YAML (nav2's ``map_server`` format); a relative path is relative to the fleet
    config's folder (to the working directory for a config given as data); ``~/`` is the
    home directory."""
    unknown: Literal["obstacle", "free"] = "obstacle"
    """What an unknown cell (-1: gray in a trinary map, a transparent pixel) is: ``obstacle``
    (never planned through, sensed like a wall) or ``free``."""


class Workspace(_Model):
    """Rectangle that goals must lie in [m]."""

    x: tuple[Finite, Finite]
    y: tuple[Finite, Finite]

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        if not (self.x[0] < self.x[1] and self.y[0] < self.y[1]):
            raise ValueError(f"workspace bounds must be [min, max], got x={self.x}, y={self.y}")
        return self

    def contains(self, x: float, y: float) -> bool:
        """Whether ``(x, y)`` [m] lies in the rectangle (bounds included)."""
        return self.x[0] <= x <= self.x[1] and self.y[0] <= y <= self.y[1]


class ZenohConfig(_Model):
    """How every fleet process opens its Zenoh session.

    The default topology is a router (``fleetd router``) on loopback; the daemon, drivers and
    operators connect to it as clients with multicast scouting off.
    """

    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = ["tcp/127.0.0.1:7447"]
    listen: list[str] = []
    router_listen: list[str] = ["tcp/127.0.0.1:7447"]
    """Endpoints ``fleetd router`` listens on."""
    router_connect: list[str] = []
    """Other routers ``fleetd router`` connects to (e.g. a router on each robot) [endpoints]."""
    file: str | None = None
    """A zenoh json5 config file; when set, it is loaded first and the fields above are applied
    only where given explicitly in this section."""
    multicast_scouting: bool = False
    """Multicast scouting; off by default and in every test and demo."""


class DriverSettings(_Model):
    """Per-robot driver process settings."""

    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    """Driver loop rate [Hz]."""
    cmd_timeout_ms: Positive = 300.0
    """Deadman: no valid command for this long -> wheel speeds 0 [ms]."""
    backend: Literal["fake", "can", "serial", "ros2"] = "fake"
    """Default backend (the CLI's ``--backend`` wins)."""


class Watchdog(_Model):
    """Daemon-side checks of the drivers' data."""

    pose_timeout_ms: Positive = 200.0
    """A pose older than this makes its robot stale -> HOLD [ms]."""
    recover_s: NonNegative = 1.0
    """A stale robot must be fresh this long before the fleet re-forms [s]."""
    max_pose_jump: Positive = 0.5
    """A pose farther than this from the previous sample is dropped [m]."""
    future_tolerance_ms: NonNegative = 100.0
    """A message stamped more than this in the future is dropped [ms]."""
    bad_samples_stale: Annotated[int, Field(ge=1)] = 10
    """This many bad samples in a row make the robot stale."""


class FilterConfig(_Model):
    """Per-robot localization filter (unicycle Kalman filter, ``fleetd/control/filter.py``)."""

    enabled: bool = False
    """Filter the poses before the predictor and the controller see them."""
    position_sigma: Positive = 0.034
    """Measurement noise of the pose's position, per axis [m]."""
    heading_sigma_deg: Positive = 2.0
    """Measurement noise of the pose's heading [deg]."""
    process_v_sigma: Positive = 0.005
    """White noise on the speed the robot really drives: the position drift it causes has this
    standard deviation after 1 s, growing with sqrt(time) [m/sqrt(s)]. The default assumes
    robots that track their commands well (tuned in the simulator, docs/prediction.md); raise
    it for robots that do not."""
    process_omega_sigma: Positive = 0.02
    """White noise on the turn rate: heading drift after 1 s, growing with sqrt(time)
    [rad/sqrt(s)]. Default tuned like ``process_v_sigma``."""
    gate: Positive = 16.27
    """Outlier gate on the squared Mahalanobis distance of the innovation (chi-square, 3 dof;
    16.27 = 99.9 %) [-]."""
    reset_after_rejections: Annotated[int, Field(ge=1)] = 5
    """This many gated samples in a row re-initialise the robot's estimate from the measurement."""
    reset_after_ms: Positive = 1000.0
    """A sample this much newer than the estimate re-initialises it instead of updating it [ms]."""


class TimingConfig(_Model):
    """Latencies used by the state predictor (``prediction: latency``)."""

    cmd_latency_ms: NonNegative = 0.0
    """Expected delay from publishing a command to its effect on the wheels [ms]."""
    clocks_synced: bool = True
    """Whether pose stamps ``t`` share the daemon's clock (one machine, chrony or PTP)."""
    pose_latency_ms: NonNegative = 0.0
    """With unsynchronized clocks: assumed age of a pose at receipt [ms]."""
    tick_wait_ms: NonNegative = 5.0
    """At the start of each tick the daemon waits up to this long for every live robot's pose
    of the period (drivers and daemon tick on the wall clock's period boundaries), so it
    computes from fresh poses; 0 = no wait [ms]. Must be less than the period."""
    max_horizon_ms: Positive = 500.0
    """The predictor rolls a pose forward at most this far; an older pose is treated as this old
    (the watchdog's ``pose_timeout_ms`` holds the fleet long before) [ms]."""


class FleetConfig(_Model):
    """The whole fleet configuration."""

    fleet: Annotated[str, Field(pattern=ID_PATTERN)] = "demo"
    """Zenoh keys live under ``fleet/<fleet>/``."""
    rate_hz: Annotated[float, Field(gt=0, le=1000)] = 50.0
    """Control loop rate [Hz]."""
    robot: RobotParams = RobotParams()
    robots: list[RobotEntry]
    formation: FormationConfig
    gains: Gains = Gains()
    safety: Safety = Safety()
    sensing: Sensing = Sensing()
    site: SiteConfig = SiteConfig()
    stages: Stages = Stages()
    obstacles: list[ObstacleEntry] = []
    workspace: Workspace | None = None
    zenoh: ZenohConfig = ZenohConfig()
    driver: DriverSettings = DriverSettings()
    watchdog: Watchdog = Watchdog()
    fake: FakeConfig = FakeConfig()
    can: CanConfig = CanConfig()
    serial: SerialConfig = SerialConfig()
    ros2: Ros2Config = Ros2Config()
    localization: LocalizationConfig = LocalizationConfig()
    prediction: Literal["none", "step", "latency"] = "latency"
    """``none``: the paper's method; ``step``: predict half a tick ahead; ``latency``: roll
    each pose forward over its age, the command latency and half a tick."""
    filter: FilterConfig = FilterConfig()
    timing: TimingConfig = TimingConfig()
    state_file: str | None = None
    """Where the daemon keeps its goal across restarts; None = no state file."""
    planner: Literal["none", "visibility"] = "visibility"
    """``visibility``: a goal is reached along the shortest path of the centroid around the
    configured obstacles (inflated by ``safety.team`` + ``planning.margin``), as waypoints;
    ``none``: straight to the goal (the paper's method)."""
    planning: PlanningConfig = PlanningConfig()
    jobs: JobsConfig = JobsConfig()
    """Transport jobs (``docs/jobs.md``)."""
    map: MapSource | None = None
    """The site's occupancy grid (nav2 ``map_server`` YAML): its blocked cells are known
    obstacles, sensed every tick and planned around, beside ``obstacles`` (``docs/maps.md``)."""

    @field_validator("map", mode="before")
    @classmethod
    def _map_source(cls, v: Any, info: ValidationInfo) -> Any:
        """``map: FILE`` is ``{file: FILE}``; a relative file is made absolute here."""
        if isinstance(v, str):
            v = {"file": v}
        if isinstance(v, dict) and isinstance(v.get("file"), str) and v["file"]:
            ctx = info.context if isinstance(info.context, dict) else {}
            base = Path(ctx.get("config_dir") or ".")
            f = Path(os.path.expanduser(v["file"]))
            v = {**v, "file": str(f if f.is_absolute() else (base / f).absolute())}
        return v

    def grid_map(self) -> GridMap | None:
        """The map (:class:`fleetd.gridmap.GridMap`, read once per process), None without one.

        Raises:
            ConfigError: the map's YAML or image is invalid (names the file and the field).
        """
        if self.map is None:
            return None
        from fleetd.gridmap import load

        return load(self.map.file, self.map.unknown)

    @model_validator(mode="after")
    def _consistent(self) -> FleetConfig:
        n = len(self.robots)
        if n < 2:
            raise ValueError(f"robots: a fleet needs at least 2 robots, got {n}")
        ids = [r.id for r in self.robots]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"robots: robot ids must be unique, repeated: {dup}")
        if RESERVED_ID in ids:
            raise ValueError(
                f"robots: the robot id {RESERVED_ID!r} is reserved (the daemon's liveliness "
                f"token alive/{RESERVED_ID})"
            )
        if len(self.formation.shape) != n:
            raise ValueError(
                f"formation.shape has {len(self.formation.shape)} points for {n} robots"
            )
        shape = np.asarray(self.formation.shape, dtype=float)
        d = np.linalg.norm(shape[:, None, :] - shape[None, :, :], axis=2)
        d[np.diag_indices(n)] = np.inf
        if float(d.min()) < 1e-3:
            raise ValueError("formation.shape has two points closer than 1 mm")
        try:
            resolve_edges(shape, self.formation.edges, self.formation_task() == "distances")
        except ValueError as exc:
            raise ValueError(f"formation.edges: {exc}") from None
        w = self.formation.heading_weights
        if w is not None:
            if len(w) != n:
                raise ValueError(f"formation.heading_weights has {len(w)} values for {n} robots")
            if abs(sum(w) - 1.0) > 1e-6:
                raise ValueError(f"formation.heading_weights must sum to 1, got {sum(w):.6g}")
        weights = self.heading_weights()
        ph = weights @ shape
        if float(np.linalg.norm(ph - shape.mean(axis=0))) < 1e-3:
            raise ValueError(
                "formation.heading_weights put the heading point on the centroid: "
                "the team heading is undefined"
            )
        for i, _ in enumerate(self.robots):
            self.robot_params(i)  # validates merged limits
        if self.timing.tick_wait_ms >= 1e3 / self.rate_hz:
            raise ValueError(
                f"timing.tick_wait_ms ({self.timing.tick_wait_ms}) must be shorter than the "
                f"control period ({1e3 / self.rate_hz:.3g} ms)"
            )
        return self

    def robot_params(self, i: int) -> RobotParams:
        """Kinematic parameters of robot ``i``: the fleet defaults with its overrides."""
        entry = self.robots[i]
        over = {
            k: getattr(entry, k)
            for k in ("offset", "wheel_radius", "track", "wheel_speed_max", "wheel_speed_min")
            if getattr(entry, k) is not None
        }
        if not over:
            return self.robot
        try:
            return RobotParams(**{**self.robot.model_dump(), **over})
        except ValidationError as exc:
            raise ValueError(f"robots.{i}: {exc.errors()[0]['msg']}") from None

    def heading_weights(self) -> np.ndarray:
        """``a_i`` (eq. 12) as an ``(n,)`` array; default: robots at the shape's largest x.

        When every robot is at the largest x (a line across the x axis), the robots at the
        largest y.
        """
        if self.formation.heading_weights is not None:
            return np.asarray(self.formation.heading_weights, dtype=float)
        shape = np.asarray(self.formation.shape, dtype=float)
        front = shape[:, 0] >= shape[:, 0].max() - 1e-6
        if front.all():  # a line across the x axis (a load carried sideways): largest y
            front = shape[:, 1] >= shape[:, 1].max() - 1e-6
        return front / front.sum()

    def formation_task(self) -> Literal["distances", "frame"]:
        """The formation task level 1 uses: ``formation.task`` with ``auto`` resolved.

        ``auto`` is ``distances`` unless the shape is degenerate for inter-distances
        (:func:`fleetd.graph.is_degenerate`: collinear or nearly so), then ``frame``.
        """
        task = self.formation.task
        if task == "auto":
            degenerate = is_degenerate(np.asarray(self.formation.shape, dtype=float))
            return "frame" if degenerate else "distances"
        return task

    def edges(self) -> np.ndarray:
        """The resolved edge array ``(m, 2)`` (rigid when the formation task is ``distances``)."""
        shape = np.asarray(self.formation.shape, dtype=float)
        return resolve_edges(shape, self.formation.edges, self.formation_task() == "distances")

    def robot_ids(self) -> list[str]:
        """Robot ids in formation order."""
        return [r.id for r in self.robots]

    def index_of(self, robot_id: str) -> int:
        """Index of ``robot_id`` in formation order.

        Raises:
            ConfigError: the id is not in the fleet.
        """
        for i, r in enumerate(self.robots):
            if r.id == robot_id:
                return i
        raise ConfigError(f"unknown robot id {robot_id!r}; the fleet has {self.robot_ids()}")

    def obstacle_shapes(self) -> list[Obstacle]:
        """The configured obstacles as geometry objects."""
        out: list[Obstacle] = []
        for o in self.obstacles:
            if isinstance(o, CircleEntry):
                cx, cy = o.circle.center
                out.append(Circle(center=(cx, cy), radius=o.circle.radius))
            else:
                out.append(Polygon(vertices=tuple((px, py) for px, py in o.polygon)))
        return out

    def start_poses(self) -> np.ndarray:
        """Start poses ``(n, 3)`` [m, m, rad].

        Raises:
            ConfigError: a robot has no ``start``.
        """
        missing = [r.id for r in self.robots if r.start is None]
        if missing:
            raise ConfigError(f"robots {missing} have no start pose (needed by fake/sim)")
        return np.array([r.start.as_tuple() for r in self.robots if r.start is not None])


_UNION_TAGS = {"circle", "polygon"}


def _field_path(loc: tuple[Any, ...]) -> str:
    # A tagged union repeats its tag: obstacles.1.circle.circle.radius -> obstacles.1.circle.radius
    # A plain union names its member type: formation.edges.literal['all','rigid'] -> formation.edges
    parts: list[str] = []
    for p in loc:
        if isinstance(p, str) and not p.isidentifier():
            continue
        if not (parts and p in _UNION_TAGS and parts[-1] == p):
            parts.append(str(p))
    return ".".join(parts) or "<root>"


_VALUE_ERROR = "Value error, "
_PATH_IN_MESSAGE = re.compile(r"^([A-Za-z_]\w*(?:\.\w+)*):?\s+(.*)$", re.DOTALL)


def _error_entry(e: Any) -> tuple[str, str]:
    """``(field path, reason)`` of one pydantic error.

    Cross-field checks of :class:`FleetConfig` run on the whole model, so pydantic reports them
    at the root; their messages start with the field path (``formation.edges: ...``), which is
    moved into the path here.
    """
    path = _field_path(tuple(e["loc"]))
    msg = str(e["msg"]).removeprefix(_VALUE_ERROR)
    if path == "<root>":
        m = _PATH_IN_MESSAGE.match(msg)
        if m and m.group(1).split(".")[0] in FleetConfig.model_fields:
            path, msg = m.group(1), m.group(2).removeprefix(_VALUE_ERROR)
    return path, msg


def parse_config(
    data: Any, source: str = "<config>", config_dir: str | Path | None = None
) -> FleetConfig:
    """Validate a config given as a mapping.

    Args:
        data: the config.
        source: named in errors.
        config_dir: the folder relative paths are relative to (``map.file``); None = the
            working directory.

    Raises:
        ConfigError: with every ``(field path, reason)`` pair found.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the config must be a mapping, got {type(data).__name__}")
    context = {"config_dir": str(config_dir)} if config_dir is not None else None
    try:
        return FleetConfig.model_validate(data, context=context)
    except ValidationError as exc:
        errors = [_error_entry(e) for e in exc.errors()]
        lines = "\n".join(f"  {path}: {msg}" for path, msg in errors)
        raise ConfigError(f"{source}: invalid config\n{lines}", errors) from None


def load_config(path: str | Path) -> FleetConfig:
    """Load and validate a fleet config from a YAML (or JSON) file.

    Args:
        path: file path.

    Returns:
        The validated, frozen config.

    A ``map`` is checked too (its YAML's fields and its image's header, not decoded: that is
    :meth:`FleetConfig.grid_map`'s, once per process).

    Raises:
        ConfigError: the file cannot be read or parsed, or a field is invalid; the message names
            each field path and the reason (for the map: ``map.file``, the map's YAML and its
            field).
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None
    config = parse_config(data, str(p), p.parent)
    if config.map is not None:  # the map's YAML and image header, now (issue 21)
        from fleetd.gridmap import check

        try:
            check(config.map.file)
        except ConfigError as exc:
            raise ConfigError(f"{p}: invalid config\n  map.file: {exc}",
                              [("map.file", str(exc))]) from None
    return config
