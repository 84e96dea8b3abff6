"""The in-process simulator: the controller and ideal unicycles in one loop, faster than real time.

Each tick ``k`` (``t_k = k / rate`` [s]) the simulator

1. reads the robots' true poses (exact unicycle kinematics, eq. 3, integrated with
   :func:`fleetd.kinematics.integrate_unicycle` over the piecewise-constant commands);
2. builds what the controller receives (``measured``): the true poses ``latency_ms`` old
   (exact, from the command history), stamped with the time they are true for, plus Gaussian
   position noise of standard deviation ``pose_noise`` [m] per axis (seeded: a run is a pure
   function of its arguments); then, as the daemon does (issue 8), optionally filters them
   (:class:`~fleetd.control.filter.PoseFilter`, ``filter``) and predicts them for the time the
   next command acts (:class:`~fleetd.control.predict.StatePredictor`, ``prediction``): the
   controller is called with these ``predicted`` poses (``prediction: none`` and no filter: the
   received poses themselves, the paper's method bit for bit);
3. builds the obstacle points of an ideal lidar: for every robot, the closest point of every
   obstacle to the robot's true offset point, and the closest point of every obstacle to the
   formation centroid (the ``p_o_t`` of eq. 17), each kept when within
   ``config.safety.sensing_range`` (a point within 1 mm of one already seen is reported once);
   with a ``map`` (issue 21), the map's blocked cells as the daemon senses them
   (:meth:`fleetd.gridmap.GridMap.sense`: the nearest per ``sensing.sectors`` angular sector
   around each offset point and the centroid);
4. calls the controller (``Controller.step`` of :mod:`fleetd.control`, or the leader-follower
   baseline of :mod:`fleetd.baseline`), checks the command and writes one record line;
5. applies the command ``cmd_latency_ms`` after it was computed and holds it until the next one
   takes effect; the predictor records it (its expected latency is ``timing.cmd_latency_ms``,
   which the simulator sets to ``cmd_latency_ms`` unless the config sets it).

With ``planner: visibility`` (the default; not for the leader-follower baseline) every leg is
planned before the run by :class:`fleetd.control.planner.TeamPlanner`: the first from the start
centroid and team heading, each ``then`` leg from the previous goal; the controller tracks the
planned waypoints (the goal itself when the straight line is free), the record header's ``sim``
block and the summary carry ``plan`` / ``plans`` and a goal without a path raises
:class:`~fleetd.errors.PlanningError` before anything runs.

A run ends at the first of:

* ``arrived`` (exit 0): the controller reports ``ARRIVED`` for the final goal;
* ``collision`` (exit 4): a robot's true centre or true offset point lies inside an obstacle or
  closer to it than ``safety.individual / 2`` (checked at every tick; the map's blocked cells
  count, by :meth:`fleetd.gridmap.GridMap.clearance`);
* ``wheel_limit`` (exit 5): a commanded wheel speed is outside ``[wheel_speed_min,
  wheel_speed_max]`` by more than ``1e-6`` of the limit range;
* ``controller_fault`` (exit 6): the command is not finite;
* ``timeout`` (exit 3): ``duration`` [s] of simulated time elapsed; when the fleet was at a
  stall in S2 at the end (``StepResult.stalled_s``, e.g. blocked by obstacles), the detail says
  so and ``stalled_s`` in the summary gives its length [s].

The record (``record=`` / ``--record``) is the daemon's (:mod:`fleetd.runtime.record`, header
``source: sim`` plus a ``sim`` block with the run's arguments); each tick line holds the true
``poses`` and the ``formation_error``, ``centroid``, ``heading`` measured on them, and adds
``tick``, ``heading_error`` [rad], ``solved``, ``status``, ``clearance`` (least distance of any
robot's true centre or offset point to an obstacle [m], null without obstacles),
``team_clearance`` (the centroid's [m]), ``stalled_s`` (see :mod:`fleetd.control.progress`),
with latency or noise ``measured`` (the poses the
controller received), and unless ``prediction`` is ``none`` without a filter ``predicted`` (the
poses ``Controller.step`` was called with) and ``horizon`` (how far each pose was rolled forward
[s]); with the filter also ``filtered`` (the estimates before the roll-forward).

Bad input (config, goal outside the workspace or within ``safety.team`` of an obstacle, a goal
the map refuses -- outside it, in a blocked cell, within ``safety.team`` of one, or where the
formation does not fit --, negative latency, ...) raises :class:`fleetd.errors.ConfigError` or
:class:`fleetd.errors.ControlError` naming the goal before anything runs (exit 2 on the command
line).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from fleetd import kinematics as kin
from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.control.filter import PosePipeline
from fleetd.errors import ConfigError, ControlError, FleetError
from fleetd.geometry import closest_all, sensed
from fleetd.team import FleetGeometry  # re-exported: fleetd.sim.FleetGeometry

Array = NDArray[np.float64]
Goal = tuple[float, float, float]
ControllerName = Literal["hqp", "leader-follower"]
PredictionMode = Literal["none", "step", "latency"]
PREDICTION_MODES: tuple[str, ...] = ("none", "step", "latency")

EXIT_CODES: dict[str, int] = {
    "arrived": 0,
    "done": 0,
    "failure": 1,
    "bad_input": 2,
    "timeout": 3,
    "collision": 4,
    "wheel_limit": 5,
    "controller_fault": 6,
}
"""Exit status of ``fleetd sim`` per outcome (``failure``: e.g. the record cannot be written;
``bad_input``: invalid config, goal or arguments, like argparse's usage error; ``done``: a
transport job (``--job``) ended DONE)."""

WHEEL_TOLERANCE = 1e-6
"""A wheel speed beyond its limit by more than this share of the limit range is a violation."""


# --------------------------------------------------------------------------------------------
# The plant: exact unicycles, a command queue (command latency) and a pose history (latency).
# --------------------------------------------------------------------------------------------


class FleetPlant:
    """Ideal unicycles driven by piecewise-constant commands, with their exact past poses.

    Args:
        poses: start poses ``(n, 3)`` [m, m, rad]; the robots stand still before ``t = 0``.
        cmd_latency: a command takes effect this long after :meth:`command` [s].
        memory: how far back :meth:`pose_at` must reach [s].

    """

    def __init__(self, poses: Array, cmd_latency: float = 0.0, memory: float = 0.0) -> None:
        self.t = 0.0
        self.poses: Array = np.array(poses, dtype=float)
        self._start: Array = self.poses.copy()
        self._u: Array = np.zeros((len(poses), 2))
        self._cmd_latency = float(cmd_latency)
        self._memory = float(memory)
        self._pending: deque[tuple[float, Array]] = deque()
        # Segments (t_start, pose at t_start, u held from t_start on), oldest first.
        self._segments: deque[tuple[float, Array, Array]] = deque([(0.0, self.poses.copy(),
                                                                    self._u.copy())])

    @property
    def u(self) -> Array:
        """The command acting on the wheels now ``(n, 2)`` [m/s, rad/s]."""
        return self._u.copy()

    def command(self, u: Array) -> None:
        """Send ``u`` ``(n, 2)`` [m/s, rad/s] now; it acts from ``now + cmd_latency`` on."""
        self._pending.append((self.t + self._cmd_latency, np.array(u, dtype=float)))

    def advance(self, dt: float) -> None:
        """Move the robots ``dt`` [s] forward, switching commands at their effect times."""
        t_end = self.t + dt
        while True:
            # Commands due now take effect before any motion.
            while self._pending and self._pending[0][0] <= self.t + 1e-12:
                self._u = self._pending.popleft()[1]
                self._segments.append((self.t, self.poses.copy(), self._u.copy()))
            t_next = t_end
            if self._pending and self._pending[0][0] < t_end - 1e-12:
                t_next = self._pending[0][0]
            if t_next > self.t:
                self.poses = kin.integrate_unicycle(self.poses, self._u, t_next - self.t)
            self.t = t_next
            if t_next >= t_end:
                break
        while len(self._segments) > 1 and self._segments[1][0] < self.t - self._memory - dt:
            self._segments.popleft()

    def pose_at(self, tau: float) -> Array:
        """Return the true poses ``(n, 3)`` at time ``tau`` <= now [s] (start poses before 0)."""
        if tau <= 0.0:
            return self._start.copy()
        if tau >= self.t:
            return self.poses.copy()
        seg = self._segments[0]
        for s in self._segments:
            if s[0] <= tau:
                seg = s
            else:
                break
        t0, p0, u0 = seg
        return kin.integrate_unicycle(p0, u0, tau - t0)


def _explicit(config: FleetConfig, section: str, name: str) -> bool:
    """Whether the config file (or ``--set``) gave ``section.name`` explicitly."""
    if section not in config.model_fields_set:
        return False
    return name in getattr(config, section).model_fields_set


def sim_config(
    config: FleetConfig,
    *,
    cmd_latency_ms: float = 0.0,
    pose_noise: float = 0.0,
    prediction: str | None = None,
    use_filter: bool | None = None,
) -> tuple[FleetConfig, bool]:
    """Resolve the prediction settings of a simulated run; returns ``(config, use_filter)``.

    * ``prediction`` (``none | step | latency``) replaces ``config.prediction`` when given.
    * ``timing.cmd_latency_ms`` (the latency the predictor expects) becomes ``cmd_latency_ms``
      [ms] (the simulated one) unless the config sets it explicitly.
    * The filter runs when ``use_filter`` says so; when None, as ``filter.enabled`` if the
      config sets it explicitly, else whenever there is pose noise (``pose_noise`` > 0 [m]) and
      the prediction is not ``none`` (``none`` stays the paper's method).

    Raises:
        ConfigError: an unknown prediction mode.

    """
    update: dict[str, Any] = {}
    if prediction is not None:
        if prediction not in PREDICTION_MODES:
            raise ConfigError(
                f"prediction must be one of {', '.join(PREDICTION_MODES)}, got {prediction!r}"
            )
        update["prediction"] = prediction
    if not _explicit(config, "timing", "cmd_latency_ms"):
        update["timing"] = config.timing.model_copy(update={"cmd_latency_ms": cmd_latency_ms})
    if update:
        config = config.model_copy(update=update)
    if use_filter is None:
        if _explicit(config, "filter", "enabled"):
            use_filter = config.filter.enabled
        else:
            use_filter = pose_noise > 0.0 and config.prediction != "none"
    return config, bool(use_filter)


# --------------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------------


class StepLike(Protocol):
    """What the simulator reads from a controller's step result."""

    u: Any
    wheels: Any
    stage: str
    step_us: float
    solved: bool
    status: str


class ControllerLike(Protocol):
    """The controller interface the simulator drives."""

    def step(self, poses: Array, goal: Any = None, obstacles: Array | None = None) -> Any:
        """One control step."""
        ...


@dataclass
class SimResult:
    """The outcome and the time series of one simulated run.

    Attributes:
        arrived: the controller reported ARRIVED for the final goal.
        reason: ``arrived | timeout | collision | wheel_limit | controller_fault``.
        detail: a human-readable sentence on how the run ended.
        t_arrive: simulated time of the final ARRIVED [s], None if never.
        arrivals: times of ARRIVED for each goal of the run (``goal`` then each ``then``) [s].
        max_formation_error_s2: max ``|formation_error|`` over its columns and the S2 ticks,
            true poses [m]: ``|d - d*|`` per edge with ``formation.task`` ``distances``,
            ``||e_i||`` per robot with ``frame`` (NaN when the run never was in S2).
        max_formation_error_s2_settled: the same from 5 s after each entry into S2 on [m].
        min_clearance: least distance of a robot's true offset point to an obstacle over the
            run [m] (``inf`` without obstacles).
        min_clearance_centre: the same for the robot centres [m].
        min_team_clearance: least distance of the true centroid to an obstacle [m].
        max_wheel: max ``|wheel speed|`` commanded [rad/s].
        max_wheel_ratio: max commanded wheel speed over its limit (<= 1 within limits) [-].
        final_heading_error: team heading error at the end, true poses [rad].
        t_s2: time of the first entry into S2 [s], None if never.
        unsolved_ticks: ticks whose controller result had ``solved`` False.
        step_us_median: median controller step time, wall clock [us].
        wall_s: wall time of the run [s].
        controller: ``hqp`` or ``leader-follower``.
        t: tick times ``(T,)`` [s].
        poses: true poses ``(T, n, 3)`` [m, m, rad].
        measured: poses the controller received ``(T, n, 3)`` (old and noisy).
        predicted: poses ``Controller.step`` was called with ``(T, n, 3)`` (filtered and rolled
            forward; equal to ``measured`` with ``prediction: none`` and no filter).
        horizon: how far each pose was rolled forward ``(T, n)`` [s].
        u: commands ``(T, n, 2)`` [m/s, rad/s].
        wheels: commanded wheel speeds ``(T, n, 2)`` [rad/s].
        formation_error: true formation error ``(T, m)`` [m] (:meth:`FleetGeometry.formation_error`:
            ``m`` edges with ``distances``, ``n`` robots with ``frame``).
        centroid: true centroid ``(T, 2)`` [m].
        heading: true team heading ``(T,)`` [rad].
        heading_error: true heading error to the current goal ``(T,)`` [rad] (NaN without goal).
        stages: stage per tick.
        prediction: the prediction mode used (``none | step | latency``).
        filtered: whether the localization filter ran.
        cmd_latency_expected_ms: the command latency the predictor assumed [ms].
        stalled_s: at the end of the run, how long the fleet had been in S2 without progress
            towards its target (``StepResult.stalled_s``) [s]; None when it was progressing.
        plans: with ``planner: visibility``, the plan of each leg (``goal`` then each
            ``then``) as :meth:`~fleetd.control.planner.Plan.as_dict` (``path`` [m],
            ``waypoints`` [m, m, deg], ``length_m``, ``direct``); empty with ``planner: none``.
        max_shape_error_s2: largest distance of a true offset point from the shape fitted
            rigidly to the offset points (:meth:`FleetGeometry.shape_error`) over the S2 ticks
            [m], the same measure for every ``formation.task`` (NaN without S2).

    """

    arrived: bool
    reason: str
    detail: str
    t_arrive: float | None
    arrivals: list[float]
    max_formation_error_s2: float
    max_formation_error_s2_settled: float
    min_clearance: float
    min_clearance_centre: float
    min_team_clearance: float
    max_wheel: float
    max_wheel_ratio: float
    final_heading_error: float
    t_s2: float | None
    unsolved_ticks: int
    step_us_median: float
    wall_s: float
    controller: str
    t: Array = field(repr=False)
    poses: Array = field(repr=False)
    measured: Array = field(repr=False)
    u: Array = field(repr=False)
    wheels: Array = field(repr=False)
    formation_error: Array = field(repr=False)
    centroid: Array = field(repr=False)
    heading: Array = field(repr=False)
    heading_error: Array = field(repr=False)
    stages: list[str] = field(repr=False)
    predicted: Array = field(repr=False, default_factory=lambda: np.zeros((0, 0, 3)))
    horizon: Array = field(repr=False, default_factory=lambda: np.zeros((0, 0)))
    prediction: str = "none"
    filtered: bool = False
    cmd_latency_expected_ms: float = 0.0
    stalled_s: float | None = None
    max_shape_error_s2: float = math.nan
    plans: list[dict[str, Any]] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """Exit status of ``fleetd sim`` for this outcome (see :data:`EXIT_CODES`)."""
        return EXIT_CODES.get(self.reason, 1)

    def summary(self) -> dict[str, Any]:
        """Return the scalar figures as a JSON-ready dict (lengths [m], angles [deg], times [s])."""

        def num(x: float | None, scale: float = 1.0) -> float | None:
            if x is None or not math.isfinite(x):
                return None
            return float(f"{float(x) * scale:.6g}")

        return {
            "controller": self.controller,
            "prediction": self.prediction,
            "filter": self.filtered,
            "cmd_latency_expected_ms": num(self.cmd_latency_expected_ms),
            "horizon_ms_max": num(float(self.horizon.max()) if self.horizon.size else 0.0, 1e3),
            "arrived": self.arrived,
            "reason": self.reason,
            "detail": self.detail,
            "t_arrive_s": num(self.t_arrive),
            "arrivals_s": [num(a) for a in self.arrivals],
            "t_s2_s": num(self.t_s2),
            "max_formation_error_s2_m": num(self.max_formation_error_s2),
            "max_formation_error_s2_settled_m": num(self.max_formation_error_s2_settled),
            "min_clearance_m": num(self.min_clearance),
            "min_clearance_centre_m": num(self.min_clearance_centre),
            "min_team_clearance_m": num(self.min_team_clearance),
            "max_wheel_rad_s": num(self.max_wheel),
            "max_wheel_ratio": num(self.max_wheel_ratio),
            "final_heading_error_deg": num(self.final_heading_error, 180.0 / math.pi),
            "unsolved_ticks": self.unsolved_ticks,
            "ticks": len(self.t),
            "step_us_median": num(self.step_us_median),
            "wall_s": num(self.wall_s),
            "stalled_s": num(self.stalled_s),
            "max_shape_error_s2_m": num(self.max_shape_error_s2),
            "plan": self.plans[0] if self.plans else None,
            "plans": self.plans,
        }


# --------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------


def _as_goal(g: Sequence[float], what: str) -> Goal:
    if len(g) != 3:
        raise ControlError(f"{what} must be (x [m], y [m], theta [rad]), got {list(g)!r}")
    x, y, th = (float(v) for v in g)
    if not all(math.isfinite(v) for v in (x, y, th)):
        raise ControlError(f"{what} must be finite, got {(x, y, th)!r}")
    return (x, y, th)


def check_goal(config: FleetConfig, goal: Goal, what: str = "goal") -> None:
    """Reject a goal the daemon would reject: outside the workspace or near an obstacle.

    Raises:
        ControlError: the goal position lies outside ``config.workspace`` or within
            ``config.safety.team`` [m] of an obstacle.

    """
    from fleetd.control.planner import goal_refusal, place_refusal

    x, y, _ = goal
    why = place_refusal(config.workspace, config.obstacle_shapes(), config.safety.team, x, y)
    if why is not None:
        raise ControlError(f"{what} {why}")
    if config.map is not None:  # issue 21: the site's map
        grid = config.grid_map()
        assert grid is not None
        rel = np.asarray(config.formation.shape, dtype=float)
        why = goal_refusal(grid, goal, config.safety.team, config.safety.individual,
                           rel - rel.mean(axis=0))
        if why is not None:
            raise ControlError(f"{what} {why}")


def override_config(config: FleetConfig, assignments: Sequence[str]) -> FleetConfig:
    """Return ``config`` with ``PATH=VALUE`` assignments applied and validated again.

    ``PATH`` is a dotted field path (list items by index: ``robots.0.start.x``); ``VALUE`` is
    read as YAML (``0.25``, ``true``, ``[1, 2]``). Example: ``stages.enter_s2=0.25``.

    Fields the config left at their defaults stay "not set" (pydantic's ``model_fields_set``),
    so that defaults the simulator resolves itself (:func:`sim_config`) still apply.

    Raises:
        ConfigError: a malformed assignment, an unknown path, or a resulting invalid config.

    """
    import yaml

    full: Any = config.model_dump(mode="json")  # every field: validates the paths
    data: Any = config.model_dump(mode="json", exclude_unset=True)  # what is really set
    for item in assignments:
        path, sep, text = item.partition("=")
        if not sep or not path.strip():
            raise ConfigError(f"--set expects PATH=VALUE, got {item!r}")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML: {exc}") from None
        keys = path.strip().split(".")
        node = full
        sparse = data
        for depth, key in enumerate(keys):
            last = depth == len(keys) - 1
            where = ".".join(keys[: depth + 1])
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    raise ConfigError(f"--set {item!r}: no list item {where}")
                idx: Any = int(key)
            elif isinstance(node, dict):
                if key not in node:
                    raise ConfigError(f"--set {item!r}: unknown field {where}")
                idx = key
            else:
                raise ConfigError(f"--set {item!r}: {where} is not a section")
            if last:
                node[idx] = value
                sparse[idx] = copy.deepcopy(value)
            else:
                if node[idx] is None:
                    node[idx] = {}
                if isinstance(sparse, dict) and sparse.get(idx) is None:
                    sparse[idx] = {} if isinstance(node[idx], dict) else copy.deepcopy(node[idx])
                node = node[idx]
                sparse = sparse[idx]
    return parse_config(data, "config with --set")


def make_controller(
    config: FleetConfig, controller: ControllerName | ControllerLike
) -> ControllerLike:
    """Build the controller ``hqp`` (:class:`fleetd.control.Controller`) or ``leader-follower``.

    A controller object (anything with the ``step(poses, goal, obstacles)`` of
    :class:`fleetd.control.Controller`) is returned as it is.

    Raises:
        ConfigError: an unknown name.

    """
    if not isinstance(controller, str):
        return controller
    if controller == "hqp":
        from fleetd.control import Controller

        ctrl: ControllerLike = Controller(config)
        return ctrl
    if controller == "leader-follower":
        from fleetd.baseline import LeaderFollower

        return LeaderFollower(config)
    raise ConfigError(f"unknown controller {controller!r}; use 'hqp' or 'leader-follower'")


def _sense_world(
    obstacles: list[Any], grid: Any, query: Array, k: int, sensing_range: float, sectors: int
) -> tuple[Array, Array | None]:
    """Each query point's true clearance [m] and what the first ``k`` of them sense.

    The configured ``obstacles`` (closest points within ``sensing_range`` [m]) and the map's
    cells (``grid``, as the daemon senses them, one beam per of ``sectors``), beside each other.

    Returns:
        ``(near, sensed)``: ``near`` ``(len(query),)`` the distance to the nearest obstacle or
        blocked cell [m] (inf: none); ``sensed`` ``(m, 2)`` the points seen [m], or None.
    """
    near = np.full(len(query), math.inf)
    obs: Array | None = None
    if obstacles:
        cp, dist = closest_all(obstacles, query)
        near = dist.min(axis=0)
        obs = sensed(cp[:, :k], dist[:, :k], sensing_range)
    if grid is not None:
        near = np.minimum(near, grid.clearance(query))
        cells = grid.sense(query[:k], sensing_range, sectors)
        obs = cells if obs is None else np.vstack([obs, cells])
    return near, obs


def simulate(
    config: FleetConfig,
    goal: Sequence[float],
    *,
    duration: float = 120.0,
    rate: float | None = None,
    seed: int = 0,
    pose_noise: float = 0.0,
    latency_ms: float = 0.0,
    cmd_latency_ms: float = 0.0,
    waypoints: Sequence[Sequence[float]] = (),
    then: Sequence[Sequence[float]] = (),
    record: str | Path | None = None,
    controller: ControllerName | ControllerLike = "hqp",
    start: Array | None = None,
    prediction: PredictionMode | None = None,
    use_filter: bool | None = None,
    sinks: Sequence[Any] = (),
    realtime: bool = False,
) -> SimResult:
    """Simulate the fleet from its start poses to ``goal``.

    Args:
        config: the fleet config (start poses from ``robots[i].start`` unless ``start`` given).
        goal: the final goal ``(x [m], y [m], theta [rad])`` (centroid and team heading).
        duration: simulated time limit [s].
        rate: control rate [Hz]; default ``config.rate_hz``.
        seed: seed of the pose noise.
        pose_noise: standard deviation of the position noise of the poses the controller sees,
            per axis [m].
        latency_ms: the poses the controller sees are this old [ms].
        cmd_latency_ms: a command acts on the wheels this long after it is computed [ms].
        waypoints: intermediate ``(x [m], y [m], theta [rad])`` before ``goal`` (passed within
            ``stages.waypoint_radius``; the controller's waypoint list).
        then: further goals, each sent once the previous one is ARRIVED (e.g. the way back).
        record: record path (the daemon's format, ``source: sim``; ``.jsonl`` JSON lines,
            ``.mcap`` MCAP; an existing file is replaced), or None.
        controller: ``hqp`` (the paper's controller), ``leader-follower`` (the baseline), or a
            controller object with the same ``step`` (e.g. a wrapper under test).
        start: start poses ``(n, 3)`` [m, m, rad] overriding the config's.
        prediction: ``none | step | latency``, overriding ``config.prediction``
            (:class:`~fleetd.control.predict.StatePredictor`; ``none`` is the paper's method).
        use_filter: run the localization filter (:class:`~fleetd.control.filter.PoseFilter`);
            None = ``filter.enabled`` if the config sets it, else on with pose noise unless the
            prediction is ``none`` (see :func:`sim_config`).
        sinks: more :class:`~fleetd.runtime.record.Sink` s given every tick line (e.g. the
            Foxglove server of ``--foxglove``); their exceptions are counted, never raised.
        realtime: pace the ticks to the wall clock (the live view), else as fast as possible.

    The predictor expects the command latency ``timing.cmd_latency_ms``, which is
    ``cmd_latency_ms`` unless the config sets it. The received poses are stamped with the time
    they are true for (``t - latency_ms``); with ``timing.clocks_synced: false`` the predictor
    sees the receipt time (the tick's) and assumes ``timing.pose_latency_ms`` instead.

    Returns:
        The :class:`SimResult`.

    Raises:
        ConfigError: no start poses, a bad argument.
        ControlError: a goal outside the workspace or near an obstacle, or malformed.

    """
    rate_hz = float(config.rate_hz if rate is None else rate)
    for name, val in (("duration", duration), ("rate", rate_hz)):
        if not (math.isfinite(val) and val > 0):
            raise ConfigError(f"{name} must be a positive number, got {val!r}")
    for name, val in (
        ("pose_noise", pose_noise),
        ("latency_ms", latency_ms),
        ("cmd_latency_ms", cmd_latency_ms),
    ):
        if not (math.isfinite(val) and val >= 0):
            raise ConfigError(f"{name} must be >= 0, got {val!r}")
    final = _as_goal(goal, "goal")
    wps = [_as_goal(w, f"waypoint {k}") for k, w in enumerate(waypoints)]
    nexts = [_as_goal(g, f"then-goal {k}") for k, g in enumerate(then)]
    for k, g in enumerate([*wps, final, *nexts]):
        check_goal(config, g, "goal" if g is final else f"goal {k}")
    if rate is not None and rate_hz != config.rate_hz:
        config = config.model_copy(update={"rate_hz": rate_hz})
    config, filter_on = sim_config(
        config,
        cmd_latency_ms=cmd_latency_ms,
        pose_noise=pose_noise,
        prediction=prediction,
        use_filter=use_filter,
    )
    channel = PosePipeline(config, filter_on)

    geo = FleetGeometry(config)
    poses0 = config.start_poses() if start is None else np.asarray(start, dtype=float)
    if poses0.shape != (geo.n, 3) or not np.all(np.isfinite(poses0)):
        raise ConfigError(f"start poses must be a finite ({geo.n}, 3) array, got {poses0.shape}")
    ctrl = make_controller(config, controller)
    label = controller if isinstance(controller, str) else type(controller).__name__
    obstacles = config.obstacle_shapes()
    grid = config.grid_map()  # issue 21: read once (the config check read its header)
    sectors = config.sensing.sectors or 16
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    latency = latency_ms / 1000.0
    plant = FleetPlant(poses0, cmd_latency=cmd_latency_ms / 1000.0, memory=latency)
    synced = config.timing.clocks_synced
    half_safety = config.safety.individual / 2.0
    wheel_tol = WHEEL_TOLERANCE * (geo.wheel_max - geo.wheel_min)  # (n,) [rad/s]

    legs: list[tuple[list[Goal], Goal]] = [([*wps, final], final)]
    legs += [([g], g) for g in nexts]
    # The planner serves fleetd's controller (and controller objects); the leader-follower
    # baseline stays the paper's obstacle-blind comparison.
    plans = [] if controller == "leader-follower" else plan_legs(config, geo, poses0, legs)
    if plans:
        legs = [(list(p.waypoints), leg[1]) for p, leg in zip(plans, legs, strict=True)]
    plan_dicts = [p.as_dict() for p in plans]
    leg = 0
    from fleetd.runtime.record import Sinks, open_record

    writer = Sinks(list(sinks))
    if record is not None:
        writer.sinks.insert(0, open_record(
            record,
            config,
            source="sim",
            keep=False,
            extra={
                "sim": {
                    "controller": label,
                    "goal": list(final),
                    "waypoints": [list(w) for w in wps],
                    "then": [list(g) for g in nexts],
                    "seed": seed,
                    "pose_noise": pose_noise,
                    "latency_ms": latency_ms,
                    "cmd_latency_ms": cmd_latency_ms,
                    "duration": duration,
                    "rate_hz": rate_hz,
                    "prediction": config.prediction,
                    "filter": filter_on,
                    "cmd_latency_expected_ms": config.timing.cmd_latency_ms,
                    "planner": config.planner,
                    "plan": plan_dicts[0] if plan_dicts else None,
                    "plans": plan_dicts,
                }
            },
        ))

    ts: list[float] = []
    rec_poses: list[Array] = []
    rec_meas: list[Array] = []
    rec_pred: list[Array] = []
    rec_hor: list[Array] = []
    rec_u: list[Array] = []
    rec_w: list[Array] = []
    rec_fe: list[Array] = []
    rec_c: list[Array] = []
    rec_h: list[float] = []
    rec_he: list[float] = []
    stages: list[str] = []
    steps_us: list[float] = []
    arrivals: list[float] = []
    unsolved = 0
    stalled: float | None = None
    reason, detail = "timeout", f"no ARRIVED within {duration:g} s"
    min_clear = min_clear_c = min_team = math.inf
    n_ticks = math.floor(duration * rate_hz + 1e-9) + 1
    wall0 = time.perf_counter()
    try:
        for k in range(n_ticks):
            t = k * dt
            true = plant.poses
            pts = geo.points(true)
            cen = geo.centroid(pts)
            goal_list, leg_goal = legs[leg]
            tick_clear = tick_team = math.inf
            # Safety of the true state first: a collision ends the run at this tick.
            obs: Array | None = None
            if obstacles or grid is not None:
                query = np.vstack([pts, cen[None, :], true[:, :2]])  # (2n + 1, 2) [m]
                near, obs = _sense_world(obstacles, grid, query, geo.n + 1,
                                         config.safety.sensing_range, sectors)
                cl_p, tick_team, cl_c = near[: geo.n], float(near[geo.n]), near[geo.n + 1 :]
                min_clear = min(min_clear, float(cl_p.min()))
                min_clear_c = min(min_clear_c, float(cl_c.min()))
                min_team = min(min_team, tick_team)
                worst = np.minimum(cl_p, cl_c)
                tick_clear = float(worst.min())
                bad = np.flatnonzero((worst < half_safety) | (worst <= 0.0))
                if len(bad):
                    i = int(bad[0])
                    reason = "collision"
                    detail = (
                        f"t={t:.2f} s: robot {config.robots[i].id} is {worst[i]:.3f} m from an "
                        f"obstacle (limit safety.individual/2 = {half_safety:.3f} m)"
                    )
                    break
            meas = plant.pose_at(t - latency) if latency > 0 else true.copy()
            if pose_noise > 0:
                meas[:, :2] += rng.normal(0.0, pose_noise, size=(geo.n, 2))
            # Observation times: the stamp (time the pose is true for) or the receipt time.
            t_obs = np.full(geo.n, t - latency if synced else t)
            pred, filtered = channel.step(meas, t_obs, t)
            res = ctrl.step(pred.poses, goal=goal_list, obstacles=obs)
            u = np.asarray(res.u, dtype=float)
            wheels = np.asarray(res.wheels, dtype=float)
            stage = str(res.stage)
            stalled = getattr(res, "stalled_s", None)
            fe = geo.formation_error(pts)
            hd = geo.heading(pts)
            he = float(kin.wrap_angle(hd - leg_goal[2]))
            steps_us.append(float(res.step_us))
            if not bool(res.solved):
                unsolved += 1
            ts.append(t)
            rec_poses.append(true.copy())
            rec_meas.append(meas)
            rec_pred.append(pred.poses)
            rec_hor.append(pred.horizon)
            rec_u.append(u)
            rec_w.append(wheels)
            rec_fe.append(fe)
            rec_c.append(cen)
            rec_h.append(hd)
            rec_he.append(he)
            stages.append(stage)
            if writer:
                line: dict[str, Any] = {
                    "t": t,
                    "tick": k,
                    "stage": stage,
                    "poses": true,
                    "u": u,
                    "wheels": wheels,
                    "formation_error": fe,
                    "centroid": cen,
                    "heading": hd,
                    "heading_error": he,
                    "goal": list(leg_goal),
                    "step_us": float(res.step_us),
                    "late": False,
                    "solved": bool(res.solved),
                    "status": str(res.status),
                    "clearance": tick_clear,
                    "team_clearance": tick_team,
                    "stalled_s": stalled,
                }
                if latency > 0 or pose_noise > 0:
                    line["measured"] = meas
                if not channel.passthrough:
                    line["predicted"] = pred.poses
                    line["horizon"] = pred.horizon
                    line["target_time"] = pred.target_time
                if filtered is not None:
                    line["filtered"] = filtered
                writer.tick(line, None, None, obs)
            finite = bool(np.all(np.isfinite(u)) and np.all(np.isfinite(wheels)))
            if u.shape != (geo.n, 2) or not finite:
                reason = "controller_fault"
                detail = f"t={t:.2f} s: the controller returned a non-finite or malformed command"
                break
            over = (wheels > (geo.wheel_max + wheel_tol)[:, None]) | (
                wheels < (geo.wheel_min - wheel_tol)[:, None]
            )
            if np.any(over):
                i, j = (int(v) for v in np.argwhere(over)[0])
                reason = "wheel_limit"
                detail = (
                    f"t={t:.2f} s: robot {config.robots[i].id} {'left' if j == 0 else 'right'} "
                    f"wheel {wheels[i, j]:.4f} rad/s outside [{geo.wheel_min[i]:g}, "
                    f"{geo.wheel_max[i]:g}]"
                )
                break
            if stage == "ARRIVED":
                arrivals.append(t)
                if leg + 1 < len(legs):
                    leg += 1
                else:
                    reason = "arrived"
                    detail = f"ARRIVED at t={t:.2f} s"
                    if len(arrivals) > 1:
                        each = ", ".join(f"{a:.2f}" for a in arrivals)
                        detail += f" (each goal ARRIVED at t = {each} s)"
                    break
            plant.command(u)
            channel.sent(t, u)
            plant.advance(dt)
            if realtime:  # the live view: one tick per period of wall time
                time.sleep(max(0.0, wall0 + (k + 1) * dt - time.perf_counter()))
    finally:
        writer.close()
    wall = time.perf_counter() - wall0
    if reason == "timeout" and stalled is not None:
        goal_now = legs[leg][1]
        gap = math.hypot(float(cen[0]) - goal_now[0], float(cen[1]) - goal_now[1])
        detail += (
            f"; no progress in S2 for the last {stalled:.1f} s, the centroid {gap:.2f} m from "
            "the goal: blocked by obstacles (the obstacle tasks only keep the fleet away; "
            "add waypoints around them)"
        )
    result = _result(
        geo,
        label,
        reason,
        detail,
        arrivals,
        (min_clear, min_clear_c, min_team),
        unsolved,
        steps_us,
        wall,
        ts,
        rec_poses,
        rec_meas,
        rec_pred,
        rec_hor,
        (config.prediction, filter_on, config.timing.cmd_latency_ms),
        rec_u,
        rec_w,
        rec_fe,
        rec_c,
        rec_h,
        rec_he,
        stages,
        stalled,
    )
    result.plans = plan_dicts
    return result


def plan_legs(
    config: FleetConfig, geo: FleetGeometry, poses: Array, legs: Sequence[tuple[list[Goal], Goal]]
) -> list[Any]:
    """Plan every leg of a run with ``planner: visibility`` (none: ``[]``).

    The first leg starts at the centroid and team heading of ``poses`` ``(n, 3)``, each further
    leg at the previous leg's goal. Returns one :class:`~fleetd.control.planner.Plan` per leg.

    Raises:
        PlanningError: a leg has no path, or its start or goal is refused.
    """
    if config.planner != "visibility":
        return []
    from fleetd.control.planner import TeamPlanner

    planner = TeamPlanner.from_config(config)
    pts = geo.points(poses)
    c = geo.centroid(pts)
    here: Goal = (float(c[0]), float(c[1]), geo.heading(pts))
    out = []
    for goals, final in legs:
        out.append(planner.plan(here, goals))
        here = final
    return out


def _result(
    geo: FleetGeometry,
    controller: str,
    reason: str,
    detail: str,
    arrivals: list[float],
    clearances: tuple[float, float, float],
    unsolved: int,
    steps_us: list[float],
    wall: float,
    ts: list[float],
    poses: list[Array],
    meas: list[Array],
    pred: list[Array],
    horizon: list[Array],
    setup: tuple[str, bool, float],
    u: list[Array],
    wheels: list[Array],
    fe: list[Array],
    cen: list[Array],
    hd: list[float],
    he: list[float],
    stages: list[str],
    stalled: float | None,
) -> SimResult:
    n, m = geo.n, len(geo.error_labels())
    t_arr = np.asarray(ts, dtype=float)
    fe_arr = np.asarray(fe, dtype=float).reshape(-1, m)
    w_arr = np.asarray(wheels, dtype=float).reshape(-1, n, 2)
    in_s2 = np.array([s == "S2" for s in stages], dtype=bool)
    # "Settled": from 5 s after each entry into S2 on.
    settled = np.zeros_like(in_s2)
    entry = None
    t_s2 = None
    for k, s2 in enumerate(in_s2):
        if s2 and (k == 0 or not in_s2[k - 1]):
            entry = t_arr[k]
            if t_s2 is None:
                t_s2 = float(entry)
        if s2 and entry is not None and t_arr[k] >= entry + 5.0:
            settled[k] = True
    absfe = np.abs(fe_arr).max(axis=1) if m and len(fe_arr) else np.zeros(len(t_arr))
    ratio = 0.0
    if len(w_arr):
        pos = np.where(w_arr > 0, w_arr / np.maximum(geo.wheel_max, 1e-12)[None, :, None], 0.0)
        neg = np.where(w_arr < 0, w_arr / np.minimum(geo.wheel_min, -1e-12)[None, :, None], 0.0)
        ratio = float(np.maximum(pos, neg).max())
    he_arr = np.asarray(he, dtype=float)
    pose_arr = np.asarray(poses, dtype=float).reshape(-1, n, 3)
    shape_err = [geo.shape_error(geo.points(pose_arr[k])) for k in np.flatnonzero(in_s2)]
    return SimResult(
        arrived=reason == "arrived",
        reason=reason,
        detail=detail,
        t_arrive=arrivals[-1] if reason == "arrived" else None,
        arrivals=arrivals,
        max_formation_error_s2=float(absfe[in_s2].max()) if in_s2.any() else math.nan,
        max_formation_error_s2_settled=float(absfe[settled].max()) if settled.any() else math.nan,
        min_clearance=clearances[0],
        min_clearance_centre=clearances[1],
        min_team_clearance=clearances[2],
        max_wheel=float(np.abs(w_arr).max()) if len(w_arr) else 0.0,
        max_wheel_ratio=ratio,
        final_heading_error=float(he_arr[-1]) if len(he_arr) else math.nan,
        t_s2=t_s2,
        unsolved_ticks=unsolved,
        step_us_median=float(np.median(steps_us)) if steps_us else math.nan,
        wall_s=wall,
        controller=controller,
        t=t_arr,
        poses=pose_arr,
        measured=np.asarray(meas, dtype=float).reshape(-1, n, 3),
        u=np.asarray(u, dtype=float).reshape(-1, n, 2),
        wheels=w_arr,
        formation_error=fe_arr,
        centroid=np.asarray(cen, dtype=float).reshape(-1, 2),
        heading=np.asarray(hd, dtype=float),
        heading_error=he_arr,
        stages=stages,
        predicted=np.asarray(pred, dtype=float).reshape(-1, n, 3),
        horizon=np.asarray(horizon, dtype=float).reshape(-1, n),
        prediction=setup[0],
        filtered=setup[1],
        cmd_latency_expected_ms=setup[2],
        stalled_s=stalled,
        max_shape_error_s2=max(shape_err) if shape_err else math.nan,
    )


# --------------------------------------------------------------------------------------------
# Transport jobs (issue 23): fleetd sim CONFIG --job ...
# --------------------------------------------------------------------------------------------

JOB_DURATION = 600.0
"""Default simulated time limit of a job [s]."""
JOB_STALL_S = 60.0
"""A job that makes no progress this long ends the run (``timeout``, the detail says so) [s]."""


@dataclass
class JobSimResult:
    """The outcome of one simulated transport job (:func:`simulate_job`).

    Attributes:
        reason: ``done | timeout | collision | wheel_limit | controller_fault``.
        detail: how the run ended, in a sentence.
        phase: the job's phase at the end (``DONE`` when done).
        t_end: simulated time at the end [s].
        phases: each phase's duration [s] (the last one up to the end).
        assignment: robot id -> slot index.
        travel: the assignment's travel as optimised [m] (route lengths around the obstacles,
            or straight lines with ``planner: none``).
        straight: the assignment's straight-line travel, offset points to slots [m].
        straight_optimum: the least straight-line travel of any assignment [m].
        closest: least distance between two robot centres while the robots drove on their own
            (ASSEMBLE, RETURN) [m], with ``closest_pair`` (ids), ``closest_t`` [s] and
            ``closest_phase``; ``closest_all``: over the whole run [m].
        closest_points: the same between offset points (ASSEMBLE, RETURN) [m].
        assemble_error: at the end of ASSEMBLE, the largest distance of an offset point to its
            slot [m] (None: ASSEMBLE not finished), ``assemble_heading_error`` the largest
            heading error [deg].
        park_error: at the end, the largest distance of a robot centre to where it stood at
            the start (``park: start``) or of an offset point to its back-off point
            (``stay``) [m].
        min_clearance: least distance of a robot's centre or offset point to an obstacle or a
            blocked cell of the map [m] (inf without either).
        max_wheel_ratio: largest commanded wheel speed over its limit [-].
        unsolved_ticks: ticks whose QP reported not solved.
        ticks: control ticks run; ``wall_s``: wall time [s].
        t, poses, phase_of_tick, stages: the time series: ``(T,)`` [s], ``(T, n, 3)`` [m, m,
            rad], per tick the phase and the stage.
    """

    reason: str
    detail: str
    phase: str
    t_end: float
    phases: dict[str, float]
    assignment: dict[str, int]
    travel: float
    straight: float
    straight_optimum: float
    closest: float
    closest_pair: tuple[str, str] | None
    closest_t: float | None
    closest_phase: str | None
    closest_all: float
    closest_points: float
    assemble_error: float | None
    assemble_heading_error: float | None
    park_error: float
    min_clearance: float
    max_wheel_ratio: float
    unsolved_ticks: int
    ticks: int
    wall_s: float
    t: Array = field(repr=False)
    poses: Array = field(repr=False)
    phase_of_tick: list[str] = field(repr=False)
    stages: list[str] = field(repr=False)

    @property
    def exit_code(self) -> int:
        """Exit status of ``fleetd sim --job`` for this outcome (:data:`EXIT_CODES`)."""
        return EXIT_CODES.get(self.reason, 1)

    def summary(self) -> dict[str, Any]:
        """The scalar figures, JSON-ready (lengths [m], angles [deg], times [s])."""

        def num(x: float | None) -> float | None:
            return None if x is None or not math.isfinite(x) else float(f"{x:.6g}")

        return {
            "job": True,
            "reason": self.reason,
            "detail": self.detail,
            "phase": self.phase,
            "t_end_s": num(self.t_end),
            "phases_s": {k: num(v) for k, v in self.phases.items()},
            "assignment": self.assignment,
            "travel_m": num(self.travel),
            "straight_m": num(self.straight),
            "straight_optimum_m": num(self.straight_optimum),
            "straight_ratio": num(self.straight / self.straight_optimum)
            if self.straight_optimum > 0 else None,
            "closest_centres_m": num(self.closest),
            "closest_pair": list(self.closest_pair) if self.closest_pair else None,
            "closest_t_s": num(self.closest_t),
            "closest_phase": self.closest_phase,
            "closest_centres_all_m": num(self.closest_all),
            "closest_offset_points_m": num(self.closest_points),
            "assemble_slot_error_max_m": num(self.assemble_error),
            "assemble_heading_error_max_deg": num(self.assemble_heading_error),
            "park_error_max_m": num(self.park_error),
            "min_clearance_m": num(self.min_clearance),
            "max_wheel_ratio": num(self.max_wheel_ratio),
            "unsolved_ticks": self.unsolved_ticks,
            "ticks": self.ticks,
            "wall_s": num(self.wall_s),
        }


def _pairwise_min(a: Array) -> tuple[float, int, int]:
    """Least distance between two of the points ``(n, 2)`` and the pair's indices."""
    d = np.hypot(*(a[:, None, :] - a[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    k = int(np.argmin(d))
    i, j = divmod(k, len(a))
    return float(d[i, j]), i, j


def simulate_job(
    config: FleetConfig,
    job: Any,
    *,
    duration: float = JOB_DURATION,
    rate: float | None = None,
    start: Array | None = None,
    record: str | Path | None = None,
    sinks: Sequence[Any] = (),
    stall_stop_s: float = JOB_STALL_S,
) -> JobSimResult:
    """Simulate one transport job (:class:`fleetd.control.jobs.JobRunner`) on exact unicycles.

    The robots start at their configured start poses (or ``start``), which are their parking
    spots; the simulated operator confirms at once when the job waits for a confirmation
    (``stages.payload: confirm``). The obstacle points are the ideal lidar's of
    :func:`simulate` (closest points to every offset point and to the centroid; with a ``map``
    its blocked cells as the daemon senses them); the poses are exact (no latency, no noise).
    The run ends at ``DONE`` (``done``), a collision with an obstacle or a blocked cell of the
    map (a centre or offset point within ``safety.individual / 2``) or of two robots (centres
    within ``safety.individual / 2``), a wheel speed beyond its limit, a non-finite command, or
    ``duration`` / ``stall_stop_s`` without progress (``timeout``).

    Args:
        config: the fleet config.
        job: the :class:`~fleetd.control.jobs.Job`.
        duration: simulated time limit [s].
        rate: control rate [Hz]; default ``config.rate_hz``.
        start: start poses ``(n, 3)`` [m, m, rad] overriding the config's.
        record: a record path (``.jsonl`` / ``.mcap``, the daemon's format, ``source: sim``;
            every tick line adds ``phase``, ``job`` and ``targets``), or None.
        sinks: more sinks given every tick line.
        stall_stop_s: end the run after this long without progress [s].

    Raises:
        JobError: the job is refused (before anything runs).
        ConfigError: no start poses, a bad argument.
    """
    from fleetd.control.jobs import DONE, JobRunner
    from fleetd.runtime.record import Sinks, open_record

    rate_hz = float(config.rate_hz if rate is None else rate)
    for name, val in (("duration", duration), ("rate", rate_hz), ("stall_stop_s", stall_stop_s)):
        if not (math.isfinite(val) and val > 0):
            raise ConfigError(f"{name} must be a positive number, got {val!r}")
    if rate is not None and rate_hz != config.rate_hz:
        config = config.model_copy(update={"rate_hz": rate_hz})
    geo = FleetGeometry(config)
    poses0 = config.start_poses() if start is None else np.asarray(start, dtype=float)
    if poses0.shape != (geo.n, 3) or not np.all(np.isfinite(poses0)):
        raise ConfigError(f"start poses must be a finite ({geo.n}, 3) array, got {poses0.shape}")
    runner = JobRunner(config)
    plan = runner.start(job, poses0, 0.0)
    ids = config.robot_ids()
    obstacles = config.obstacle_shapes()
    grid = config.grid_map()  # the site's map: sensed and judged as in simulate()
    sectors = config.sensing.sectors or 16
    dt = 1.0 / rate_hz
    half = config.safety.individual / 2.0
    wheel_tol = WHEEL_TOLERANCE * (geo.wheel_max - geo.wheel_min)
    plant = FleetPlant(poses0)
    writer = Sinks(list(sinks))
    if record is not None:
        writer.sinks.insert(0, open_record(
            record, config, source="sim", keep=False,
            extra={"sim": {"job": job.as_dict(), "rate_hz": rate_hz, "duration": duration,
                           "plan": plan.as_dict(ids)}},
        ))
    ts: list[float] = []
    rec_poses: list[Array] = []
    phases_of: list[str] = []
    stages: list[str] = []
    closest = closest_any = closest_pts = min_clear = math.inf
    pair: tuple[str, str] | None = None
    closest_t: float | None = None
    closest_phase: str | None = None
    asm_err: float | None = None
    asm_head: float | None = None
    ratio = 0.0
    unsolved = 0
    reason, detail = "timeout", f"the job was not DONE within {duration:g} s"
    out = None
    n_ticks = math.floor(duration * rate_hz + 1e-9) + 1
    wall0 = time.perf_counter()
    try:
        for k in range(n_ticks):
            t = k * dt
            true = plant.poses
            pts = geo.points(true)
            obs: Array | None = None
            if obstacles or grid is not None:
                query = np.vstack([pts, geo.centroid(pts)[None, :], true[:, :2]])
                near, obs = _sense_world(obstacles, grid, query, geo.n + 1,
                                         config.safety.sensing_range, sectors)
                worst = np.minimum(near[: geo.n], near[geo.n + 1:])
                min_clear = min(min_clear, float(worst.min()))
                if float(worst.min()) < half or float(worst.min()) <= 0.0:
                    i = int(np.argmin(worst))
                    reason = "collision"
                    detail = (f"t={t:.2f} s: robot {ids[i]} is {worst[i]:.3f} m from an obstacle "
                              f"(limit safety.individual/2 = {half:.3f} m)")
                    break
            d_c, i, j = _pairwise_min(true[:, :2])
            closest_any = min(closest_any, d_c)
            if d_c < half:
                reason = "collision"
                detail = f"t={t:.2f} s: robots {ids[i]} and {ids[j]} are {d_c:.3f} m apart"
                break
            phase_before = runner.phase
            out = runner.step(true, obs, t)
            if phase_before == "ASSEMBLE" and out.phase != "ASSEMBLE":
                m = runner.plan.assemble if runner.plan is not None else None
                assert m is not None
                spots = np.array([leg.spot for leg in m.legs])
                asm_err = float(np.hypot(*(pts - spots[:, :2]).T).max())
                herr = np.abs(kin.wrap_angle(true[:, 2] - spots[:, 2]))
                asm_head = float(np.degrees(herr.max()))
            if out.phase in ("DOCK", "RELEASE") and out.stage == "WAIT_CONFIRM":
                runner.confirm()  # the simulated operator confirms at once
            if out.phase in ("ASSEMBLE", "RETURN"):
                if d_c < closest:
                    closest, pair, closest_t, closest_phase = d_c, (ids[i], ids[j]), t, out.phase
                closest_pts = min(closest_pts, _pairwise_min(pts)[0])
            u = np.asarray(out.u, dtype=float)
            wheels = np.asarray(out.wheels, dtype=float)
            if not out.solved:
                unsolved += 1
            ts.append(t)
            rec_poses.append(true.copy())
            phases_of.append(out.phase)
            stages.append(out.stage)
            if writer:
                res = out.result
                line: dict[str, Any] = {
                    "t": t, "tick": k, "stage": out.stage, "phase": out.phase, "poses": true,
                    "u": u, "wheels": wheels,
                    "formation_error": geo.formation_error(pts), "centroid": geo.centroid(pts),
                    "heading": geo.heading(pts), "goal": None if res is None or res.goal is None
                    else list(res.goal), "step_us": 0.0 if res is None else float(res.step_us),
                    "late": False, "solved": bool(out.solved), "status": out.status,
                    "job": runner.status(out), "targets": out.targets,
                }
                writer.tick(line, None, None, obs)
            if not (np.all(np.isfinite(u)) and np.all(np.isfinite(wheels))):
                reason, detail = "controller_fault", f"t={t:.2f} s: a non-finite command"
                break
            limit = np.where(wheels >= 0, geo.wheel_max[:, None], -geo.wheel_min[:, None])
            ratio = max(ratio, float((np.abs(wheels) / np.maximum(limit, 1e-12)).max()))
            over = (wheels > (geo.wheel_max + wheel_tol)[:, None]) | (
                wheels < (geo.wheel_min - wheel_tol)[:, None]
            )
            if np.any(over):
                i = int(np.argwhere(over)[0][0])
                reason = "wheel_limit"
                detail = f"t={t:.2f} s: robot {ids[i]}: a wheel speed beyond its limit"
                break
            if out.phase == DONE:
                reason, detail = "done", f"DONE at t={t:.2f} s"
                break
            if out.stalled_s is not None and out.stalled_s >= stall_stop_s:
                states = ", ".join(f"{r} {s}" for r, s in zip(ids, out.robot_states, strict=True))
                detail = (f"t={t:.2f} s: no progress in {out.phase} for {out.stalled_s:.0f} s "
                          f"(robots: {states})")
                break
            plant.command(u)
            plant.advance(dt)
    finally:
        writer.close()
    phases = runner.durations
    if runner.phase is not None and runner.phase not in phases and ts:
        phases[runner.phase] = ts[-1] - sum(phases.values())
    final = plant.poses
    if job.park == "start":
        park_err = float(np.hypot(*(final[:, :2] - poses0[:, :2]).T).max())
    else:
        back = np.array([leg.spot[:2] for leg in plan.ret.legs])
        park_err = float(np.hypot(*(geo.points(final) - back).T).max())
    return JobSimResult(
        reason=reason, detail=detail, phase=str(runner.phase), t_end=ts[-1] if ts else 0.0,
        phases=phases,
        assignment={r: int(j) for r, j in zip(ids, plan.assignment.slot_of, strict=True)},
        travel=plan.travel, straight=plan.straight, straight_optimum=plan.straight_optimum,
        closest=closest, closest_pair=pair, closest_t=closest_t, closest_phase=closest_phase,
        closest_all=closest_any, closest_points=closest_pts, assemble_error=asm_err,
        assemble_heading_error=asm_head, park_error=park_err, min_clearance=min_clear,
        max_wheel_ratio=ratio, unsolved_ticks=unsolved, ticks=len(ts),
        wall_s=time.perf_counter() - wall0, t=np.asarray(ts, dtype=float),
        poses=np.asarray(rec_poses, dtype=float).reshape(-1, geo.n, 3),
        phase_of_tick=phases_of, stages=stages,
    )


def add_job_arguments(p: argparse.ArgumentParser) -> None:
    """``fleetd sim``'s transport-job options (``--job``, ``--park``)."""
    p.add_argument(
        "--job", nargs=6, type=float, default=None,
        metavar=("PX", "PY", "PTH_DEG", "DX", "DY", "DTH_DEG"),
        help="simulate a transport job instead of --goal: the robots come from their start "
             "poses to the payload at the pickup (PX, PY [m], PTH_DEG [deg]), carry it to the "
             "drop (DX, DY, DTH_DEG) and go back (docs/jobs.md)",
    )
    p.add_argument("--park", choices=("start", "stay"), default="start",
                   help="with --job: after the release, back to the start poses (start, "
                        "default) or back off the payload (stay)")


def _print_job_summary(s: dict[str, Any]) -> None:
    print(f"[job] {s['reason']}: {s['detail']}")
    phases = ", ".join(f"{k} {v:.1f} s" for k, v in s["phases_s"].items() if v is not None)
    print(f"  phases: {phases}")
    print(f"  assignment {s['assignment']}; travel {s['travel_m']:.2f} m (optimised); "
          f"straight-line {s['straight_m']:.2f} m, optimum {s['straight_optimum_m']:.2f} m "
          f"(ratio {s['straight_ratio']})")
    pair = " and ".join(s["closest_pair"]) if s["closest_pair"] else "n/a"
    print(f"  closest approach (ASSEMBLE, RETURN): centres {s['closest_centres_m']} m "
          f"({pair}, t={s['closest_t_s']} s, {s['closest_phase']}), offset points "
          f"{s['closest_offset_points_m']} m")
    print(f"  end of ASSEMBLE: slot error max {s['assemble_slot_error_max_m']} m, heading "
          f"error max {s['assemble_heading_error_max_deg']} deg; at the end: parking error max "
          f"{s['park_error_max_m']} m; min clearance {s['min_clearance_m']} m; "
          f"{s['ticks']} ticks in {s['wall_s']} s wall")


def run_job_cli(args: argparse.Namespace, config: FleetConfig) -> int:
    """``fleetd sim CONFIG --job ...``: run one job, print the summary; returns the exit status.

    Raises:
        ConfigError, ControlError: bad input (the caller maps them to exit 2).
    """
    from fleetd.control.jobs import Job

    px, py, pth, dx, dy, dth = args.job
    job = Job((px, py, math.radians(pth)), (dx, dy, math.radians(dth)), park=args.park)
    live: list[Any] = []
    if getattr(args, "foxglove", None):
        from fleetd.view.foxglove import FoxgloveSink, parse_hostport

        live.append(FoxgloveSink(config, server=parse_hostport(args.foxglove), source="sim"))
    result = simulate_job(
        config, job,
        duration=JOB_DURATION if args.duration is None else args.duration,
        rate=args.rate, record=args.record, sinks=live,
    )
    summary = result.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_job_summary(summary)
    return result.exit_code


# --------------------------------------------------------------------------------------------
# Command line: fleetd sim
# --------------------------------------------------------------------------------------------


def _pose_arg(values: Sequence[str]) -> Goal:
    x, y, th = (float(v) for v in values)
    return (x, y, math.radians(th))


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Register ``fleetd sim`` on an argparse subparsers object; returns the parser."""
    p: argparse.ArgumentParser = sub.add_parser(
        "sim",
        help="simulate the fleet in-process (controller + ideal unicycles), faster than real time",
        description=(
            "Simulate the fleet of CONFIG from its start poses to --goal. Exit status: 0 ARRIVED, "
            "1 failure (e.g. cannot write), 2 bad input, 3 timeout, 4 collision, 5 wheel limit "
            "exceeded, 6 controller fault."
        ),
    )
    p.add_argument("config", metavar="CONFIG", help="fleet config (YAML)")
    p.add_argument(
        "--goal", nargs=3, type=float, default=None, metavar=("X", "Y", "THETA_DEG"),
        help="final goal: centroid x, y [m] and team heading [deg] (this or --job)",
    )
    add_job_arguments(p)
    p.add_argument(
        "--waypoint", nargs=3, type=float, action="append", default=[],
        metavar=("X", "Y", "THETA_DEG"), help="intermediate waypoint before --goal (repeatable)",
    )
    p.add_argument(
        "--then", nargs=3, type=float, action="append", default=[],
        metavar=("X", "Y", "THETA_DEG"),
        help="a further goal sent once the previous one is ARRIVED (repeatable; e.g. the way back)",
    )
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated time limit [s] (default 120; 600 with --job)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="control rate [Hz] (default: the config's rate_hz)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed (default 0)")
    p.add_argument("--pose-noise", type=float, default=0.0, metavar="M",
                   help="std of the position noise of the poses the controller sees [m]")
    p.add_argument("--latency", type=float, default=0.0, metavar="MS",
                   help="the poses the controller sees are MS old [ms]")
    p.add_argument("--cmd-latency", type=float, default=0.0, metavar="MS",
                   help="a command acts on the wheels MS after it is computed [ms]; the "
                        "predictor expects it (timing.cmd_latency_ms) unless the config sets it")
    p.add_argument("--prediction", choices=PREDICTION_MODES, default=None,
                   help="override the config's prediction: none (the paper's method), step, "
                        "latency (default: the config's, itself 'latency' by default)")
    p.add_argument("--filter", action=argparse.BooleanOptionalAction, default=None,
                   dest="use_filter",
                   help="run (or not) the localization filter (default: filter.enabled if the "
                        "config sets it, else on with --pose-noise unless --prediction none)")
    p.add_argument("--controller", choices=("hqp", "leader-follower"), default="hqp",
                   help="hqp (the paper's controller, default) or leader-follower (baseline)")
    p.add_argument("--baseline", action="store_true",
                   help="also run the leader-follower baseline on the same scenario and plot "
                        "both side by side (needs --plots)")
    p.add_argument("--record", metavar="FILE.jsonl|FILE.mcap", default=None,
                   help="write the record (the daemon's format): .jsonl JSON lines, .mcap MCAP "
                        "with the live view's channels")
    from fleetd.args import add_foxglove

    add_foxglove(p)
    p.add_argument("--plots", metavar="DIR", default=None,
                   help="write the PNG figures (and record.jsonl unless --record) into DIR")
    p.add_argument(
        "--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
        help="override a config field for this run, e.g. stages.enter_s2=0.25 (repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_cli)
    return p


def _print_summary(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        return
    s = summary
    print(f"[{s['controller']}] {s['reason']}: {s['detail']}")
    print(
        f"  prediction {s['prediction']} (expected command latency "
        f"{s['cmd_latency_expected_ms']} ms, max horizon {s['horizon_ms_max']} ms), filter "
        f"{'on' if s['filter'] else 'off'}"
    )

    def mm(v: float | None) -> str:
        return "n/a" if v is None else f"{v * 1000:.3g} mm"

    def m(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f} m"

    print(
        f"  t_S2 {s['t_s2_s']} s, max |d - d*| in S2 {mm(s['max_formation_error_s2_m'])} "
        f"(settled {mm(s['max_formation_error_s2_settled_m'])}), final heading error "
        f"{s['final_heading_error_deg']} deg"
    )
    print(f"  shape error in S2 (rigid best fit) {mm(s.get('max_shape_error_s2_m'))}")
    for k, plan in enumerate(s.get("plans") or []):
        what = "straight to the goal" if plan["direct"] else (
            f"{len(plan['waypoints'])} waypoints around the obstacles")
        print(f"  plan, leg {k + 1}: {what}, {plan['length_m']:.2f} m")
    print(
        f"  min clearance: offset points {m(s['min_clearance_m'])}, centres "
        f"{m(s['min_clearance_centre_m'])}, centroid {m(s['min_team_clearance_m'])}; max |wheel| "
        f"{s['max_wheel_rad_s']} rad/s ({s['max_wheel_ratio']} of limit); "
        f"{s['ticks']} ticks in {s['wall_s']} s wall, step median {s['step_us_median']} us"
    )


def run_cli(args: argparse.Namespace) -> int:
    """Run ``fleetd sim`` from parsed arguments; returns the exit status."""
    try:
        config = load_config(args.config)
        if args.overrides:
            config = override_config(config, args.overrides)
        if (args.goal is None) == (args.job is None):
            raise ConfigError("give exactly one of --goal X Y THETA_DEG and --job PX PY ... ")
        if args.job is not None:
            return run_job_cli(args, config)
        goal = _pose_arg(args.goal)
        common: dict[str, Any] = {
            "duration": 120.0 if args.duration is None else args.duration,
            "rate": args.rate,
            "seed": args.seed,
            "pose_noise": args.pose_noise,
            "latency_ms": args.latency,
            "cmd_latency_ms": args.cmd_latency,
            "waypoints": [_pose_arg(w) for w in args.waypoint],
            "then": [_pose_arg(g) for g in args.then],
            "prediction": args.prediction,
            "use_filter": args.use_filter,
        }
        if args.baseline and args.plots is None:
            raise ConfigError("--baseline needs --plots DIR (the comparison is a figure)")
        plots = Path(args.plots) if args.plots else None
        record = args.record
        if record is None and plots is not None:
            record = str(plots / "record.jsonl")
        live: list[Any] = []
        if getattr(args, "foxglove", None):
            from fleetd.view.foxglove import FoxgloveSink, parse_hostport

            fox = FoxgloveSink(config, server=parse_hostport(args.foxglove), source="sim")
            live.append(fox)
            print(f"fleetd sim: Foxglove server on ws://{parse_hostport(args.foxglove)[0]}:"
                  f"{fox.port}, paced to real time", flush=True)
        results = [
            simulate(config, goal, record=record, controller=args.controller, sinks=live,
                     realtime=bool(live), **common)
        ]
        records = [record]
        if args.baseline:
            other: ControllerName = (
                "leader-follower" if args.controller == "hqp" else "hqp"
            )
            assert plots is not None
            brec = str(plots / f"record-{other}.jsonl")
            results.append(simulate(config, goal, record=brec, controller=other, **common))
            records.append(brec)
        summaries = [r.summary() for r in results]
        if args.json:
            print(json.dumps(summaries[0] if len(summaries) == 1 else summaries, indent=2))
        for s in summaries:
            _print_summary(s, args.json)
        if plots is not None:
            from fleetd.plot import plot_records

            files = plot_records([str(r) for r in records if r is not None], plots)
            if not args.json:
                print(f"  plots: {', '.join(str(f) for f in files)}")
    except (ConfigError, ControlError) as exc:
        print(f"fleetd sim: {exc}", file=sys.stderr)
        return EXIT_CODES["bad_input"]
    except FleetError as exc:
        print(f"fleetd sim: {exc}", file=sys.stderr)
        return EXIT_CODES["failure"]
    code = next((r.exit_code for r in results if r.exit_code != 0), 0)
    return code


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m fleetd.sim ...``: the ``sim`` subcommand alone."""
    parser = argparse.ArgumentParser(prog="fleetd")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["sim", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
