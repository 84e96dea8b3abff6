"""The live view's and the MCAP record's channels: topics, schemas and frame ids, in one place.

The Zenoh keys are in :mod:`fleetd.runtime.keys`; these are the channels the daemon, the simulator
and the demo write for Foxglove / Lichtblick (live over the Foxglove WebSocket protocol with
``--foxglove``, recorded with ``--record FILE.mcap``). Both carry the same channels:

========================  =========================  ============================================
topic                     schema (encoding)          what
========================  =========================  ============================================
``/fleet/scene``          ``foxglove.SceneUpdate``   every tick: each robot as a box with its
                          (protobuf)                 heading, the offset points, the formation
                                                     edges coloured by their error, the
                                                     configured obstacles with their safety
                                                     circles, the sensed points, the goal and
                                                     waypoints, the centroid's trail; frame
                                                     ``map``
``/tf``                   ``foxglove.FrameTransforms``  every tick: ``map`` -> ``<robot id>``
                          (protobuf)
``/fleet/telemetry``      ``fleetd.Telemetry``       every tick: the telemetry line (the record
                          (json, JSON Schema)        line, ``docs/runtime.md``)
``/fleet/status``         ``fleetd.Status``          5 Hz: the status (``docs/runtime.md``)
                          (json, JSON Schema)
``/fleet/log``            ``foxglove.Log``           stage changes, goal rejections, robot
                          (protobuf)                 faults and e-stops, as they happen
``/fleet/map``            ``foxglove.Grid``          with a ``map`` (issue 21): the site's
                          (protobuf)                 occupancy grid, once (latched: the record
                                                     holds it once at its start, each live client
                                                     gets it when it subscribes); frame ``map``
========================  =========================  ============================================

With ``--foxglove-operator`` a client may also publish one channel to the server, and call three
more services (:mod:`fleetd.view.foxglove`):

========================  =========================  ============================================
``/fleet/goal``           ``fleetd.Goal``            client -> server: a goal, exactly the
(client channel)          (json, JSON Schema)        payload of ``fleet/<fleet>/goal``
========================  =========================  ============================================

This module only names things (no foxglove import): :mod:`fleetd.view.foxglove` builds and
writes the messages.
"""

from __future__ import annotations

from typing import Any

from fleetd.runtime.keys import MAX_WAYPOINTS

SCENE = "/fleet/scene"
"""``foxglove.SceneUpdate``: the top-down scene, every tick."""
TF = "/tf"
"""``foxglove.FrameTransforms``: ``map`` -> each robot, every tick."""
TELEMETRY = "/fleet/telemetry"
"""``fleetd.Telemetry`` (JSON): the telemetry line, every tick."""
STATUS = "/fleet/status"
"""``fleetd.Status`` (JSON): the status, 5 Hz (the daemon only)."""
LOG = "/fleet/log"
"""``foxglove.Log``: stage changes, rejections, faults, e-stops."""
MAP = "/fleet/map"
"""``foxglove.Grid``: the site's map (a config with ``map``), once per record and per client."""
TOPICS = (SCENE, TF, TELEMETRY, STATUS, LOG)
"""Every topic of every run, in the order above (``/fleet/map`` comes only with a map)."""
MAP_SINK = "fleetd.sink"
"""Metadata key of the two ``/fleet/map`` channels: ``record`` (the MCAP writer's, logged once at
its start) and ``live`` (the server's, logged when a client subscribes); each sink sees one."""

MAP_FRAME = "map"
"""The world frame of the fleet config (x, y [m]; z up)."""
HEADER_METADATA = "fleetd.header"
"""Name of the MCAP metadata record holding the record header (key ``json``)."""
ESTOP_SERVICE = "estop"
"""Foxglove service: a call puts on the fleet's ``estop`` key (any request payload)."""
GOAL = "/fleet/goal"
"""Client channel (``--foxglove-operator``): each message is put on the fleet's ``goal`` key."""
CLIENT_TOPICS = (GOAL,)
"""Topics a client may publish (``--foxglove-operator`` only)."""
GOAL_SCHEMA_NAME = "fleetd.Goal"
"""Schema name a client's ``/fleet/goal`` channel must advertise (encoding ``json``)."""
OPERATOR_SERVICES = ("cancel", "resume", "confirm")
"""Foxglove services of ``--foxglove-operator``: a put of ``{"cancel": true}`` on ``goal``, a put on
``resume``, a put on ``confirm`` (any request payload)."""
TELEMETRY_TITLE = "fleetd.Telemetry"
"""Title (and schema name) of the telemetry channel's JSON Schema."""
STATUS_TITLE = "fleetd.Status"
"""Title (and schema name) of the status channel's JSON Schema."""


def robot_frame(robot_id: str) -> str:
    """The frame id of a robot (its centre, x forward, z up): the robot id itself."""
    return robot_id


def entity_id(kind: str, name: str | int = "") -> str:
    """Scene entity id ``<kind>/<name>`` (``robot/r1``, ``obstacle/0``, ``goal``, ...)."""
    return f"{kind}/{name}" if name != "" else kind


def _num(desc: str) -> dict[str, Any]:
    return {"type": ["number", "null"], "description": desc}


def _arr(desc: str) -> dict[str, Any]:
    return {"type": ["array", "null"], "description": desc}


TELEMETRY_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": TELEMETRY_TITLE,
    "description": "One control tick of fleetd (the record line; writers may add fields).",
    "type": "object",
    "additionalProperties": True,
    "properties": {
        "t": _num("time since the start of the run [s]"),
        "wall": _num("wall clock time.time() [s] (the daemon)"),
        "tick": {"type": "integer", "description": "tick number from 0"},
        "seq": {"type": "integer", "description": "tick number from 0"},
        "stage": {"type": "string", "description": "IDLE, S1, S2, WAIT_CONFIRM, ARRIVED, "
                  "HOLD, STOPPED or FAULT; a job's ASSEMBLE, RETURN, DONE (docs/jobs.md)"},
        "job_phase": {"type": ["string", "null"], "description": "the daemon's job phase: "
                      "ASSEMBLE, DOCK, CARRY, RELEASE, RETURN, DONE, CANCELLED; null without "
                      "a job (docs/jobs.md)"},
        "job_id": {"type": ["string", "null"], "description": "the job's id, or null"},
        "job_targets": _arr("[[x [m], y [m]], ...] each robot's target of the job's phase "
                            "(its slot, parking spot or back-off point), config order"),
        "reason": {"type": ["string", "null"], "description": "why the fleet is (not) moving"},
        "poses": _arr("[[x [m], y [m], theta [rad]], ...] per robot, formation order"),
        "u": _arr("[[v [m/s], omega [rad/s]], ...] the commands sent"),
        "wheels": _arr("[[left, right], ...] the commanded wheel speeds [rad/s]"),
        "wheels_measured": _arr("[[left, right], ...] the measured wheel speeds [rad/s]"),
        "formation_error": _arr("d - d* per edge [m]"),
        "formation_error_max": _num("max |d - d*| over the edges [m]"),
        "centroid": _arr("[x, y] of the offset points [m]"),
        "heading": _num("team heading [rad]"),
        "heading_error": _num("team heading error to the target [rad]"),
        "goal": _arr("the current target [x [m], y [m], theta [rad]]"),
        "final_goal": _arr("the last waypoint [x [m], y [m], theta [rad]]"),
        "waypoint_index": {"type": ["integer", "null"], "description": "waypoint tracked"},
        "distance_to_goal": _num("centroid to the final goal [m]"),
        "obstacles": {"type": ["integer", "null"], "description": "obstacle points given to "
                      "the controller"},
        "obstacle_points": {"type": ["object", "null"], "description": "{sensed, known, kept, "
                            "reduced}: the drivers' points, the configured obstacles' points, "
                            "those given to the controller, those dropped by the reduction"},
        "pose_age_ms": _arr("age of each robot's pose [ms]"),
        "step_us": _num("Controller.step time [us]"),
        "tick_us": _num("the tick's work up to the commands sent [us]"),
        "period_ms": _num("time since the previous tick start [ms]"),
        "late": {"type": ["boolean", "null"], "description": "commands sent after the next "
                 "deadline"},
        "solved": {"type": ["boolean", "null"], "description": "every QP solved"},
        "status": {"type": ["string", "null"], "description": "the controller's status"},
        "stalled_s": _num("time in S2 without progress [s]"),
        "prediction": {"type": ["string", "null"], "description": "none, step or latency"},
        "horizon": _arr("how far each pose was predicted forward [s]"),
        "predicted": _arr("[[x [m], y [m], theta [rad]], ...] the poses the controller got"),
        "target_time": _num("wall-clock time the poses were predicted for [s]"),
        "filtered": _arr("[[x [m], y [m], theta [rad]], ...] the filter's estimates"),
        "measured": _arr("[[x [m], y [m], theta [rad]], ...] the poses received (sim)"),
        "plan": {"type": ["object", "null"], "description": "the planned path of the goal: "
                 "{status, path [[x, y] [m]], waypoints, length_m [m], replans, ...} "
                 "(docs/control.md)"},
        "clearance": _num("least robot-obstacle distance (sim) [m]"),
        "team_clearance": _num("centroid-obstacle distance (sim) [m]"),
    },
    "required": ["t", "stage"],
}
"""JSON Schema of ``/fleet/telemetry`` (units in the descriptions)."""

STATUS_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": STATUS_TITLE,
    "description": "The fleet status (fleetd's status key, docs/runtime.md).",
    "type": "object",
    "additionalProperties": True,
    "properties": {
        "t": _num("daemon wall clock [s]"),
        "fleet": {"type": "string", "description": "the fleet name"},
        "stage": {"type": "string", "description": "the stage"},
        "reason": {"type": "string", "description": "why the fleet is (not) moving"},
        "goal": {"type": ["object", "null"], "description": "{x [m], y [m], theta_deg [deg]}"},
        "distance_to_goal": _num("centroid to the final goal [m]"),
        "formation_error_max": _num("max |d - d*| [m]"),
        "estop": {"type": "boolean", "description": "e-stop latched"},
        "robots": {"type": "object", "description": "per id: alive, pose_age_ms [ms], "
                   "healthy, problem, pose [x [m], y [m], theta_deg [deg]]"},
        "last_rejected": {"type": ["object", "null"], "description": "{t [s], reason, key: "
                          "goal | job}"},
        "job": {"type": ["object", "null"], "description": "the transport job: {id, phase, "
                "assignment {robot_id: slot_index}, slot_errors {robot_id: [m]}, phase_s [s], "
                "...} or null (docs/jobs.md)"},
        "counters": {"type": "object", "description": "event counters"},
        "loop": {"type": "object", "description": "loop timing figures"},
    },
    "required": ["stage"],
}
"""JSON Schema of ``/fleet/status``."""

_GOAL_POSE: dict[str, Any] = {
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "centroid x in the map frame [m]"},
        "y": {"type": "number", "description": "centroid y in the map frame [m]"},
        "theta_deg": {"type": "number", "description": "team heading [deg] (default 0)"},
    },
    "required": ["x", "y"],
    "additionalProperties": False,
}

GOAL_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": GOAL_SCHEMA_NAME,
    "description": "A goal for the fleet, exactly the payload of fleet/<fleet>/goal: one pose "
    '{"x", "y", "theta_deg"}, {"waypoints": [pose, ...]} '
    f'(at most {MAX_WAYPOINTS}), or {{"cancel": true}}.',
    "type": "object",
    "properties": {
        **_GOAL_POSE["properties"],
        "waypoints": {
            "type": "array",
            "items": _GOAL_POSE,
            "minItems": 1,
            "maxItems": MAX_WAYPOINTS,
            "description": "poses passed in order; the last one is the goal",
        },
        "cancel": {"const": True, "description": "cancel the goal"},
        "t": {"type": "number", "description": "sender's wall clock [s] (optional)"},
        "seq": {"type": "integer", "minimum": 0, "description": "sender's counter (optional)"},
    },
    "oneOf": [{"required": ["x", "y"]}, {"required": ["waypoints"]}, {"required": ["cancel"]}],
    "additionalProperties": False,
}
"""JSON Schema of the ``/fleet/goal`` client channel (the goal payload, ``docs/runtime.md``)."""

SERVICE_REQUEST_SCHEMA: dict[str, Any] = {
    "title": "fleetd.EstopRequest",
    "type": "object",
    "description": "Any JSON object (or an empty payload): the call stops the fleet.",
}
SERVICE_RESPONSE_SCHEMA: dict[str, Any] = {
    "title": "fleetd.EstopResponse",
    "type": "object",
    "properties": {
        "ok": {"type": "boolean"},
        "key": {"type": "string", "description": "the Zenoh key put on"},
    },
}
