"""``Controller.step(poses, goal, obstacles) -> StepResult``: the control core's one entry point.

Pure: no I/O, no clocks except ``time.perf_counter`` for the informational ``step_us``. The
daemon, the simulator, the tests and users' tools all call this. SI units and radians throughout.

Example::

    from fleetd.config import load_config
    from fleetd.control import Controller
    ctrl = Controller(load_config("config/square4.yaml"))
    res = ctrl.step(poses, goal=(12.0, -4.0, 1.5708), obstacles=points)
    res.u, res.stage, res.formation_error
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetd import jit
from fleetd.control import linalg
from fleetd.control import stages as st
from fleetd.control.hqp import HQPSolution, HQPSolver, Level, build_problem, objective_key
from fleetd.control.progress import ProgressMonitor
from fleetd.control.tasks.base import Array, FleetState
from fleetd.control.tasks.formation import FormationTask
from fleetd.control.tasks.formation_frame import FrameFormationTask
from fleetd.control.tasks.individual import IndividualMotion, MotionTargets
from fleetd.control.tasks.navigation import NavigationTask, wrap
from fleetd.control.tasks.obstacles import IndividualObstacles, TeamObstacles
from fleetd.control.tasks.separation import KeepOut, RobotSeparation
from fleetd.control.tasks.wheel_limits import WheelSpeedLimit
from fleetd.errors import ControlError
from fleetd.kinematics import wrap_angle

if TYPE_CHECKING:
    from fleetd.config import FleetConfig

Waypoint = st.Waypoint
_REAL = (float, int, np.float64, np.float32, np.int64, np.int32)
GoalLike = Any
"""``None``, one ``(x, y, theta)`` or a sequence of them ([m, m, rad])."""


def _frozen(a: Array) -> Array:
    a = np.asarray(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class StepResult:
    """What one control tick decided (arrays are read-only).

    Attributes:
        u: ``(n, 2)`` commands: ``v`` [m/s], ``omega`` [rad/s] per robot.
        wheels: ``(n, 2)`` wheel speeds ``(left, right)`` [rad/s] (eq. 21), within the limits.
        stage: ``"IDLE" | "S1" | "S2" | "ARRIVED" | "WAIT_CONFIRM"``; with ``step(stage=...)``
            the stage that was solved; from :meth:`Controller.step_individual` the name it was
            given (``"ASSEMBLE"`` or ``"RETURN"``).
        formation_error: with ``formation.task`` ``distances``: ``(m,)`` ``d - d*`` per edge
            [m], in the edge order of :attr:`Controller.edges`; with ``frame``: ``(n,)``
            ``||e_i||`` per robot [m], how far each offset point is from its place in the team
            frame (:class:`~fleetd.control.tasks.formation_frame.FrameFormationTask`).
        formation_error_norm: ``||d - d*||`` (``distances``) or ``||e||`` (``frame``) [m]; the
            S1/S2 thresholds compare this.
        centroid: ``(2,)`` centroid of the offset points [m] (eq. 11).
        heading: team heading [rad] (see ``docs/control.md``), in ``(-pi, pi]``.
        heading_error: ``heading - goal heading`` wrapped to ``(-pi, pi]`` [rad]; 0 without a
            goal.
        goal: the waypoint being tracked ``(x [m], y [m], theta [rad])``, or None.
        waypoint_index: index of that waypoint in the goal (0 without a goal).
        solved: every QP reported solved (True when nothing had to be solved).
        status: ``"solved"``, ``"idle"``, ``"arrived"``, ``"waiting for payload confirmation"``
            or why a safe fallback command was used.
        level_residuals: ``||A_k x - b_k||`` per level (S1: 1, S2: 2; none when not solving).
        slack: largest relaxation of an obstacle inequality [m/s]; 0 when all were met.
        step_us: wall time of the step [us] (``time.perf_counter``, informational only).
        qp_solves: proxsuite solves this step (0 = every level took a fast path).
        stalled_s: how long the fleet has been in S2 without getting closer to its target
            (``stages.stall_s`` and :class:`~fleetd.control.progress.ProgressMonitor`), counted
            in steps of ``1 / rate_hz`` [s]; None while it progresses, outside S2, or with
            ``step(stage=...)``.
    """

    u: Array
    wheels: Array
    stage: str
    formation_error: Array
    formation_error_norm: float
    centroid: Array
    heading: float
    heading_error: float
    goal: Waypoint | None
    waypoint_index: int
    solved: bool
    status: str
    level_residuals: tuple[float, ...]
    slack: float
    step_us: float
    qp_solves: int = 0
    stalled_s: float | None = None


def make_formation_task(config: FleetConfig) -> FormationTask | FrameFormationTask:
    """Level 1's formation task for ``config.formation.task`` (``auto`` resolved), gain included.

    ``distances``: :class:`FormationTask` over ``config.edges()`` (eq. 7-10); ``frame``:
    :class:`FrameFormationTask` (the team frame, any shape).
    """
    shape = np.asarray(config.formation.shape, dtype=float)
    gain = config.gains.formation
    if config.formation_task() == "frame":
        return FrameFormationTask(shape, config.heading_weights(), gain)
    return FormationTask.from_shape(shape, config.edges(), gain)


def formation_error_of(task: FormationTask | FrameFormationTask, state: FleetState) -> Array:
    """What :attr:`StepResult.formation_error` reports for ``task`` at ``state`` [m].

    ``(m,)`` ``d - d*`` per edge for :class:`FormationTask`; ``(n,)`` ``||e_i||`` per robot
    for :class:`FrameFormationTask`.
    """
    if isinstance(task, FrameFormationTask):
        return task.point_errors(state)
    return task.compute_error(state)


def parse_goal(goal: GoalLike) -> tuple[Waypoint, ...] | None:
    """Normalize a goal to a tuple of waypoints ``(x, y, theta)``, theta wrapped to (-pi, pi].

    Raises:
        ControlError: not None, a pose or a non-empty sequence of poses, or not finite.
    """
    if goal is None:
        return None
    if type(goal) is tuple and len(goal) == 3:
        gx, gy, gt = goal
        if type(gx) in _REAL and type(gy) in _REAL and type(gt) in _REAL:
            x, y, th = float(gx), float(gy), float(gt)
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(th):
                return ((x, y, wrap(th)),)
            raise ControlError(f"goal must be finite, got {list(goal)}")
    if isinstance(goal, str | bytes | dict):
        raise ControlError(f"goal must be (x, y, theta) or a list of them, got {goal!r}")
    if type(goal) in (list, tuple) and goal and all(
        type(w) is tuple and len(w) == 3 and all(type(v) in _REAL for v in w) for w in goal
    ):
        # The daemon's waypoint list: plain tuples of numbers (no numpy round trip).
        out = tuple((float(w[0]), float(w[1]), float(w[2])) for w in goal)
        if all(math.isfinite(v) for w in out for v in w):
            return tuple((x, y, wrap(t)) for x, y, t in out)
        raise ControlError(f"goal must be finite, got {[list(w) for w in goal]}")
    try:
        a = np.asarray(goal, dtype=float)
    except (TypeError, ValueError):
        raise ControlError(
            f"goal must be (x, y, theta) or a list of them [m, m, rad], got {goal!r}"
        ) from None
    if a.ndim == 1 and a.shape[0] == 3:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ControlError(
            "goal must be (x, y, theta) or a non-empty list of (x, y, theta) [m, m, rad], "
            f"got an array of shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ControlError(f"goal must be finite, got {a.tolist()}")
    headings = wrap_angle(a[:, 2])
    rows = zip(a[:, 0], a[:, 1], headings, strict=True)
    return tuple((float(x), float(y), float(t)) for x, y, t in rows)


@functools.lru_cache(maxsize=64)
def _rest_length(waypoints: tuple[Waypoint, ...], index: int) -> float:
    """Length of the polyline from waypoint ``index`` through the later ones to the last [m]."""
    pts = waypoints[index:]
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(pts)))


class Controller:
    """The fleet controller: tasks, the S1/S2 hierarchies (Table I), the solver, the stages.

    Args:
        config: the validated fleet config.
        solver: an :class:`~fleetd.control.hqp.HQPSolver` (default: a new one).
        compiled: use the compiled S2 path (:mod:`fleetd.control.compiled`); None (default):
            when numba is available and ``FLEETD_JIT`` is not ``0``. It applies to both
            formation tasks with the default S2 hierarchy and solver; every tick it cannot
            answer exactly runs the generic path (:attr:`compiled_stats`).

    Hierarchies: ``S1`` = [formation s.t. individual obstacles]; ``S2`` = [formation; navigation
    s.t. team obstacles]; the wheel limits hold at every level, then a minimal ``||u||``
    choice among equal solutions.
    """

    def __init__(
        self,
        config: FleetConfig,
        solver: HQPSolver | None = None,
        compiled: bool | None = None,
    ) -> None:
        self.config = config
        self.n = len(config.robots)
        params = [config.robot_params(i) for i in range(self.n)]
        self.offset = np.array([p.offset for p in params], dtype=float)
        self.offset.setflags(write=False)
        shape = np.asarray(config.formation.shape, dtype=float)
        self.shape = shape
        self.edges = config.edges()
        gains, safety = config.gains, config.safety
        self.formation_task = config.formation_task()
        self.formation = make_formation_task(config)
        self._d_star = np.linalg.norm(shape[self.edges[:, 1]] - shape[self.edges[:, 0]], axis=1)
        self._d_star.setflags(write=False)
        self.navigation = NavigationTask.from_shape(
            shape, config.heading_weights(), gains.position, gains.heading
        )
        self.individual = IndividualObstacles(
            safety.individual, gains.obstacle_individual, safety.sensing_range
        )
        self.team = TeamObstacles(safety.team, gains.obstacle_team, safety.sensing_range)
        self.limits = WheelSpeedLimit.from_config(config)
        # A job's individual phases (docs/jobs.md): each robot its own target, apart from the
        # others and out of the payload's footprint, under the obstacles and the wheel limits.
        self.motion = IndividualMotion(self.offset, gains.individual, 2.0 * gains.individual)
        self.separation = RobotSeparation(gains.obstacle_individual, safety.sensing_range)
        self.keepout = KeepOut(safety.individual, gains.obstacle_individual, safety.sensing_range)
        self.hierarchies: dict[str, list[Level]] = {
            st.S1: [Level((self.formation,), (self.individual,), "formation")],
            st.S2: [
                Level((self.formation,), (), "formation"),
                Level((self.navigation,), (self.team,), "navigation"),
            ],
            st.INDIVIDUAL: [
                Level(
                    (self.motion,),
                    (self.individual, self.separation, self.keepout),
                    "individual",
                )
            ],
        }
        self.solver = solver if solver is not None else HQPSolver()
        self.individual_solver = HQPSolver()
        """The solver of :meth:`step_individual` (its own warm starts and counters)."""
        self.machine = st.StageMachine(config.stages)
        sc = config.stages
        self.progress = ProgressMonitor(
            sc.stall_s, sc.stall_progress, math.radians(sc.stall_progress_deg)
        )
        self._dt = 1.0 / config.rate_hz
        self._steps = 0
        self._s2_steps = 0  # consecutive S2 steps of the state machine (the soft start)
        self._ramp_s = float(sc.start_ramp_s)
        # The fleet's top centroid speed: every robot at full wheel speed straight ahead [m/s];
        # its top heading rate: that speed on the shape's widest radius [rad/s].
        top = min(p.wheel_radius * min(p.wheel_speed_max, -p.wheel_speed_min) for p in params)
        radius = float(np.max(np.linalg.norm(shape - shape.mean(axis=0), axis=1)))
        self._top_speed, self._top_rate = top, top / max(radius, 1e-6)
        self.navigation.through_speed = top  # intermediate waypoints: at speed (issue 14)
        self._s2_levels = tuple(self.hierarchies[st.S2])
        self._fast = self._compiled_path(compiled)
        self.compiled_stats: dict[str, int] = {"ticks": 0}
        """S2 ticks answered by the compiled path (``ticks``), and per reason those it left to
        the generic path (:data:`fleetd.control.compiled.REASONS`)."""

    def _compiled_path(self, wanted: bool | None) -> Any:
        """The :class:`~fleetd.control.compiled.FastS2` of this controller, or None."""
        if wanted is False:
            return None
        if not jit.enabled():
            if wanted:
                raise ControlError("compiled=True, but FLEETD_JIT=0 in the environment")
            return None
        try:
            from fleetd.control import compiled  # numba: imported (and loaded) on first use
        except ImportError as exc:  # pragma: no cover - numba is a pinned dependency
            if wanted:
                raise ControlError(f"compiled=True needs numba: {exc}") from None
            return None
        form, nav, team, lim = self.formation, self.navigation, self.team, self.limits
        if isinstance(form, FrameFormationTask):
            kind, hoff = compiled.FRAME, form.heading_offset
            edges, d_star, shape = np.zeros((0, 2), dtype=np.int64), np.zeros(0), form.s
        else:
            kind, hoff = compiled.DISTANCES, nav.heading_offset
            edges, d_star, shape = form.edges, form.d_star, np.zeros((self.n, 2))
        return compiled.FastS2(
            kind, edges, d_star, shape, hoff, float(form.gain), self.offset,
            nav.weights, team.safety, team.gain, team.sensing_range,
            lim.wheel_radius, lim.track, lim.bounds()[0], lim.bounds()[1],
        )

    # -- state machine controls ------------------------------------------------------------------

    @property
    def stage(self) -> str:
        """The current stage (see :mod:`fleetd.control.stages`)."""
        return self.machine.stage

    def confirm_payload(self) -> None:
        """The payload is mounted: ``WAIT_CONFIRM`` -> ``S2`` (remembered until :meth:`reset`)."""
        self.machine.confirm_payload()

    def reform(self) -> None:
        """Force ``S1`` (used by the daemon after a HOLD); keeps the goal and waypoint progress."""
        self.machine.reform()

    def reset(self) -> None:
        """``IDLE``: forget the goal, waypoint progress and payload confirmation."""
        self.machine.reset()

    # -- inputs ----------------------------------------------------------------------------------

    def _check_poses(self, poses: Any) -> Array:
        try:
            p = np.asarray(poses, dtype=float)
        except (TypeError, ValueError):
            raise ControlError(f"poses must be an ({self.n}, 3) array of numbers") from None
        if p.shape != (self.n, 3):
            raise ControlError(
                f"poses must have shape ({self.n}, 3) [x m, y m, theta rad], got {p.shape}"
            )
        if not linalg.all_finite(p):
            bad = sorted({int(i) for i in np.nonzero(~np.isfinite(p))[0]})
            raise ControlError(f"poses of robots {bad} are not finite (NaN or infinity)")
        return p

    @staticmethod
    def _check_obstacles(obstacles: Any) -> Array:
        if obstacles is None:
            return np.zeros((0, 2))
        try:
            o = np.asarray(obstacles, dtype=float)
        except (TypeError, ValueError):
            raise ControlError("obstacles must be a (k, 2) array of points [m]") from None
        if o.size == 0:
            return np.zeros((0, 2))
        if o.ndim != 2 or o.shape[1] != 2:
            raise ControlError(f"obstacles must have shape (k, 2) [m], got {o.shape}")
        if not linalg.all_finite(o):
            raise ControlError("obstacle points must be finite (NaN or infinity found)")
        return o

    # -- the tick --------------------------------------------------------------------------------

    def step(
        self,
        poses: Any,
        goal: GoalLike = None,
        obstacles: Any = None,
        stage: str | None = None,
    ) -> StepResult:
        """One control tick.

        Args:
            poses: ``(n, 3)`` robot centre poses ``x, y`` [m], ``theta`` [rad], formation order.
            goal: None, one ``(x, y, theta)`` or a list of waypoints [m, m, rad]; the centroid of
                the offset points goes to ``(x, y)`` and the team heading to ``theta``.
            obstacles: ``(k, 2)`` obstacle points in the world frame [m], or None / empty.
            stage: ``"S1"`` or ``"S2"`` to solve that stage's HQP for this call only, without
                touching the state machine; None = run the state machine.

        Returns:
            The :class:`StepResult`.

        Raises:
            ControlError: bad shapes, NaN/infinite values, a bad goal, an unknown stage, or
                ``stage="S2"`` without a goal. Nothing is changed when it raises.
        """
        t0 = time.perf_counter()
        p = self._check_poses(poses)
        waypoints = parse_goal(goal)
        obs = self._check_obstacles(obstacles)
        if stage is not None and stage not in (st.S1, st.S2):
            raise ControlError(f"stage must be None, 'S1' or 'S2', got {stage!r}")
        m = self.machine
        if stage is not None:
            if waypoints is not None and waypoints == m.waypoints:
                target, index = m.target, m.waypoint_index
            elif waypoints is not None:
                target, index = waypoints[0], 0
            else:
                target, index = None, 0
            if stage == st.S2 and target is None:
                raise ControlError("stage 'S2' needs a goal")

        fast = self._fast
        state: FleetState | None = None
        if fast is not None:
            tick = fast.geometry(p, obs)
            ferr, info = tick.ferr, tick.info
            cx, cy, fnorm, k_team, hx, hy = info.tolist()[:6]
            heading = self.navigation.heading_of(hx, hy)
            centroid = info[:2]
        else:
            state = FleetState.from_poses(p, self.offset, obs)
            ferr = self.formation.compute_error(state)
            fnorm = math.sqrt(float(ferr.dot(ferr)))
            heading = self.navigation.team_heading(state)  # first: it leaves the centroid cached
            centroid = state.centroid
        if self.formation_task == "frame":
            ferr = np.hypot(ferr[0::2], ferr[1::2])  # ||e_i|| per robot [m]

        if stage is None:
            if not m.set_goal(waypoints):
                m.advance(fnorm, centroid, heading)
            active = m.stage
            target, index = m.target, m.waypoint_index
        else:
            active = stage

        solved, slack, qps = True, 0.0, 0
        residuals: tuple[float, ...] = ()
        if active in (st.S1, st.S2):
            # An intermediate waypoint is passed at speed, not stopped at (issue 14): the
            # navigation task knows the path beyond it; the last one is the paper's goal.
            rest = _rest_length(waypoints, index) if waypoints is not None else 0.0
            self.navigation.set_target(target, rest)
            self._soft_start(active if stage is None else None)
            sol = None
            if fast is not None and active == st.S2:
                sol = self._compiled_s2(fast, tick, cx, cy, heading, int(k_team))
            if sol is None:
                if state is None:
                    state = FleetState.from_poses(p, self.offset, obs)
                problem = build_problem(self.hierarchies[active], state, self.limits)
                sol = self.solver.solve(problem)
            u, w = sol.u, sol.w.reshape(self.n, 2)
            solved, status, residuals = sol.solved, sol.status, sol.level_residuals
            slack, qps = sol.slack, sol.qp_solves
        else:
            u = np.zeros((self.n, 2))
            w = np.zeros((self.n, 2))
            status = {
                st.IDLE: "idle",
                st.ARRIVED: "arrived",
                st.WAIT_CONFIRM: "waiting for payload confirmation",
            }.get(active, active.lower())
        herr = 0.0 if target is None else wrap(heading - target[2])
        stalled = None
        if stage is None:
            self._steps += 1
            stalled = self.progress.update(self._steps * self._dt, active, target, centroid, herr)
        return StepResult(
            u=_frozen(u),
            wheels=_frozen(w),
            stage=active,
            formation_error=_frozen(ferr),
            formation_error_norm=fnorm,
            centroid=_frozen(centroid),
            heading=heading,
            heading_error=herr,
            goal=target,
            waypoint_index=index,
            solved=solved,
            status=status,
            level_residuals=residuals,
            slack=slack,
            step_us=(time.perf_counter() - t0) * 1e6,
            qp_solves=qps,
            stalled_s=stalled,
        )

    def _compiled_s2(
        self, fast: Any, tick: Any, cx: float, cy: float, heading: float, k_team: int
    ) -> HQPSolution | None:
        """The S2 answer of the compiled path, or None: the generic path answers this tick."""
        solver = self.solver
        if type(solver).solve is not HQPSolver.solve or tuple(
            self.hierarchies[st.S2]
        ) != self._s2_levels:
            return None
        rates = self.navigation.rates(cx, cy, heading)
        active = solver.previous_active(objective_key(1, 3, 2 * self.n + k_team))
        reason, w, u, r1, r2, hit = fast.solve(tick, rates, active)
        stats = self.compiled_stats
        if reason is not None:
            stats[reason] = stats.get(reason, 0) + 1
            return None
        stats["ticks"] += 1
        solver.count_fast(hit)
        return HQPSolution(w, u, True, "solved", (r1, r2), 0.0, int(hit))

    def _soft_start(self, stage: str | None) -> None:
        """Cap the navigation task during the first ``stages.start_ramp_s`` of S2.

        Counted in state-machine steps (``stage`` None: an explicit ``step(stage=...)`` is not
        ramped). Nothing is capped once the ramp is over, so from then on S2 is the paper's.
        """
        nav = self.navigation
        self._s2_steps = self._s2_steps + 1 if stage == st.S2 else 0
        frac = self._s2_steps * self._dt / self._ramp_s if self._ramp_s > 0.0 else 1.0
        if stage == st.S2 and frac < 1.0:
            nav.speed_cap, nav.rate_cap = frac * self._top_speed, frac * self._top_rate
        else:
            nav.speed_cap = nav.rate_cap = math.inf

    def step_individual(
        self,
        poses: Any,
        targets: MotionTargets,
        obstacles: Any = None,
        stage: str = st.ASSEMBLE,
    ) -> StepResult:
        """One tick of a job's individual phase: every robot to its own target.

        Solves :attr:`hierarchies` ``["INDIVIDUAL"]``: :class:`IndividualMotion` (each robot's
        target, :class:`MotionTargets`) under the individual obstacles (each offset point at
        ``safety.individual`` from every obstacle point), :class:`RobotSeparation` (set with
        ``self.separation.set_separation``) and :class:`KeepOut` (the polygons set with
        ``self.keepout.set_polygons``, for the robots of ``targets.keepout``), and the wheel
        limits. The state machine is not touched (nor the S2 stall monitor).

        Args:
            poses: ``(n, 3)`` robot centre poses [m, m, rad], config order.
            targets: what each robot does this tick.
            obstacles: ``(k, 2)`` obstacle points in the world frame [m], or None / empty.
            stage: the name the result carries (``"ASSEMBLE"`` or ``"RETURN"``).

        Returns:
            The :class:`StepResult`: ``stage`` as given, ``goal`` None, ``heading_error`` 0;
            the formation fields are measured as in :meth:`step` (informative).

        Raises:
            ControlError: bad poses, obstacles or targets. Nothing is changed when it raises.
        """
        t0 = time.perf_counter()
        p = self._check_poses(poses)
        obs = self._check_obstacles(obstacles)
        if not isinstance(targets, MotionTargets):
            raise ControlError(f"targets must be MotionTargets, got {type(targets).__name__}")
        self.motion.set_targets(targets)  # checks them
        self.keepout.set_active(targets.keepout)
        state = FleetState.from_poses(p, self.offset, obs)
        ferr = self.formation.compute_error(state)
        fnorm = math.sqrt(float(ferr.dot(ferr)))
        heading = self.navigation.team_heading(state)
        centroid = state.centroid
        if self.formation_task == "frame":
            ferr = np.hypot(ferr[0::2], ferr[1::2])
        problem = build_problem(self.hierarchies[st.INDIVIDUAL], state, self.limits)
        sol = self.individual_solver.solve(problem)
        return StepResult(
            u=_frozen(sol.u),
            wheels=_frozen(sol.w.reshape(self.n, 2)),
            stage=stage,
            formation_error=_frozen(ferr),
            formation_error_norm=fnorm,
            centroid=_frozen(centroid),
            heading=heading,
            heading_error=0.0,
            goal=None,
            waypoint_index=0,
            solved=sol.solved,
            status=sol.status,
            level_residuals=sol.level_residuals,
            slack=sol.slack,
            step_us=(time.perf_counter() - t0) * 1e6,
            qp_solves=sol.qp_solves,
            stalled_s=None,
        )

    def team_heading(self, poses: Any) -> float:
        """Team heading [rad] of ``poses`` ``(n, 3)`` (eq. 13 minus the shape's offset)."""
        p = self._check_poses(poses)
        return self.navigation.team_heading(FleetState.from_poses(p, self.offset))

    @property
    def d_star(self) -> Array:
        """Desired edge lengths ``(m,)`` [m] of the shape, in the order of :attr:`edges`."""
        return self._d_star

    def __repr__(self) -> str:
        return f"Controller(n={self.n}, edges={len(self.edges)}, stage={self.stage})"


__all__ = ["Controller", "StepResult", "formation_error_of", "make_formation_task", "parse_goal"]
