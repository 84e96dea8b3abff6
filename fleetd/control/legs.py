"""Every robot's own way in an individual phase (a job's ASSEMBLE or RETURN), tick by tick.

Pure (numpy; no clocks: the caller gives the speed ramp). A robot's :class:`Leg` is

1. **out** of the spot it stands on, along that spot's approach corridor to its approach point
   (``exit_point``), once the robots whose spots block that corridor have left
   (``exit_after``);
2. its **route**: the waypoints around the obstacles, the payload's footprint and the other
   robots' spots, ending at its target spot's approach point;
3. there it **waits** until the robots that must dock before it are docked (``enter_after``)
   and no robot is docking along a corridor near its own (``enter_crossing``; leaving, likewise
   ``exit_crossing``);
4. then it **docks**: the last straight run into the spot (``POSE``), then the turn to the
   spot's heading on it (``ALIGN``) once its centre is within 0.4 ``stages.arrive_position``
   of its place along the run and 0.6 of it off the run; further off (pushed by another
   robot), it goes back 0.6 m along the run and comes in again. Backing off a payload
   (``park: stay``), its offset point goes to a point (``POINT``);
5. **done** once its offset point is within ``stages.arrive_position`` of the spot and, for a
   ``POSE`` target, its heading within ``stages.arrive_heading_deg``. A docked robot keeps its
   target (it holds its pose against pushes).

Where two robots must keep apart, a robot on its route gives way to the others: it weighs
:data:`YIELD` in the objective against 1; and two robots on their routes that meet keep right
(:data:`KEEP_RIGHT`). A waypoint counts as passed within ``pass_radius``, or beyond it along the
next leg within twice that.

Intermediate points (the exit point, the waypoints, an approach point it need not wait at) are
passed within ``pass_radius`` at speed, like a goal's waypoints. :meth:`Legs.targets` returns the
tick's :class:`~fleetd.control.tasks.individual.MotionTargets` for
:meth:`fleetd.control.Controller.step_individual`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fleetd.control.tasks.base import Array
from fleetd.control.tasks.individual import ALIGN, HOLD, POINT, POSE, MotionTargets
from fleetd.errors import ControlError

EXIT_WAIT = "exit_wait"
EXIT = "exit"
ROUTE = "route"
WAIT = "wait"
DOCK = "dock"
DONE = "done"
STATES = (EXIT_WAIT, EXIT, ROUTE, WAIT, DOCK, DONE)
"""A robot's state in its leg, in order."""
_LEFT = frozenset({ROUTE, WAIT, DOCK, DONE})
RUN = "run"
TURN = "turn"
BACK = "back"
END = 0.4
"""Docking, the run ends once the robot's centre is within this share of
``stages.arrive_position`` of its place along the run [m/m]; then it turns on its place..."""
LATERAL = 0.8
"""... if it is within this share of it off the run [m/m], else it goes back and comes in
again."""
BACK_OFF = 0.6
"""How far back along its run a robot goes to come in again [m]."""
KEEP_RIGHT = math.radians(30.0)
"""A robot on its route that meets another one coming the other way aims this much to the
right [rad]..."""
AHEAD = math.radians(60.0)
"""... "meets": the other is ahead, within this angle of the way it goes [rad]..."""
NEAR = 2.0
"""... and near, its offset point within this distance [m]."""
YIELD = 0.1
"""A robot on its route weighs this much in the objective against 1 for the others (leaving,
waiting, docking, docked): where two robots must keep apart, the one on its route gives way
(:attr:`fleetd.control.tasks.individual.MotionTargets.weight`) [-]."""


def _length(points: Array) -> float:
    if len(points) < 2:
        return 0.0
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


@dataclass(frozen=True)
class Leg:
    """One robot's way in one individual phase (module docstring).

    Attributes:
        spot: ``(3,)`` the target spot: offset point ``x, y`` [m] and heading [rad].
        pose: True: dock the centre and the heading (``POSE``); False: the offset point to the
            spot's point only (``POINT``, heading not checked).
        centre: ``(3,)`` the ``POSE`` target: centre ``x, y`` [m] and heading [rad].
        exit_point: ``(2,)`` the way out of the robot's current spot [m], or None.
        route: ``(k, 2)`` waypoints after the exit point, the last the target's approach point
            [m]; empty: straight to the dock.
        exit_after: robots that must have left their spots before this one leaves.
        enter_after: robots that must be docked before this one docks.
        line: ``POSE``: the direction of the last straight run into the spot [rad] (the
            corridor's, :class:`fleetd.control.docking.Corridor`); None: the spot's heading.
        reverse: ``POSE``: back in along the run.
        exit_crossing: robots that must not be leaving their spots while this one leaves.
        enter_crossing: robots that must not be docking while this one docks.
    """

    spot: Array
    pose: bool
    centre: Array
    exit_point: Array | None = None
    route: Array = field(default_factory=lambda: np.zeros((0, 2)))
    exit_after: frozenset[int] = frozenset()
    enter_after: frozenset[int] = frozenset()
    line: float | None = None
    reverse: bool = False
    exit_crossing: frozenset[int] = frozenset()
    enter_crossing: frozenset[int] = frozenset()

    @property
    def first_state(self) -> str:
        """The state the robot starts the phase in."""
        if self.exit_point is not None:
            return EXIT_WAIT
        return ROUTE if len(self.route) else DOCK

    def length(self) -> float:
        """The leg's planned length: exit, route and the final approach [m]."""
        pts = [] if self.exit_point is None else [self.exit_point]
        pts += list(self.route)
        pts.append(self.spot[:2])
        return _length(np.asarray(pts, dtype=float)) if len(pts) > 1 else 0.0


class Legs:
    """Every robot's progress through its :class:`Leg` of one individual phase.

    Args:
        legs: one per robot, config order.
        offset: ``(n,)`` the robots' offsets ``l`` [m].
        pass_radius: an intermediate point counts as passed within this [m].
        position_tol: docked within this distance of the spot [m] (``stages.arrive_position``).
        heading_tol: ... and this heading error [rad] (``stages.arrive_heading_deg``).
    """

    def __init__(
        self,
        legs: list[Leg],
        offset: Array,
        pass_radius: float,
        position_tol: float,
        heading_tol: float,
    ) -> None:
        self.legs = list(legs)
        self.n = len(self.legs)
        self.offset = np.asarray(offset, dtype=float)
        if self.offset.shape != (self.n,):
            raise ControlError(f"legs: {self.n} legs but {self.offset.shape} offsets")
        for i, leg in enumerate(self.legs):
            waits = leg.exit_after | leg.enter_after | leg.exit_crossing | leg.enter_crossing
            bad = sorted(k for k in waits if not 0 <= k < self.n)
            if bad or i in waits:
                raise ControlError(f"legs: robot {i} waits for robots {bad or [i]}")
        self.pass_radius = float(pass_radius)
        self.position_tol = float(position_tol)
        self.heading_tol = float(heading_tol)
        self.state = [leg.first_state for leg in self.legs]
        self.waypoint = [0] * self.n
        self.dock_mode = [RUN] * self.n
        """Per robot, docking: :data:`RUN` (along the run), :data:`TURN` (on its place, to the
        heading) or :data:`BACK` (back along the run, to come in again)."""
        self._rest = [self._rests(leg) for leg in self.legs]
        self._final = [
            float(np.hypot(*(leg.route[-1] - leg.spot[:2]))) if len(leg.route) else 0.0
            for leg in self.legs
        ]
        self._spots = np.array([leg.spot[:2] for leg in self.legs], dtype=float).reshape(-1, 2)
        self._headings = np.array([leg.spot[2] for leg in self.legs], dtype=float)
        self._pose = np.array([leg.pose for leg in self.legs], dtype=bool)
        self._reverse = np.array([leg.reverse for leg in self.legs], dtype=bool)
        self._line = np.array(
            [leg.spot[2] if leg.line is None else leg.line for leg in self.legs], dtype=float
        )

    @staticmethod
    def _rests(leg: Leg) -> Array:
        """Per route waypoint, the route's length beyond it to the approach point [m]."""
        r = leg.route
        if len(r) < 2:
            return np.zeros(len(r))
        seg = np.hypot(*np.diff(r, axis=0).T)
        return np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])

    # -- measures ------------------------------------------------------------------------------

    def measure(self, poses: Array) -> Measured:
        """The tick's measures of ``poses`` ``(n, 3)`` (read by the other methods)."""
        th = poses[:, 2]
        pts = poses[:, :2] + self.offset[:, None] * np.column_stack([np.cos(th), np.sin(th)])
        gap = pts - self._spots
        errors = np.hypot(gap[:, 0], gap[:, 1])
        herr = np.abs(np.remainder(th - self._headings + math.pi, 2.0 * math.pi) - math.pi)
        herr = np.where(self._pose, herr, 0.0)
        docked = (errors < self.position_tol) & (herr < self.heading_tol)
        return Measured(poses, pts, errors, herr, docked)

    def remaining(self, m: Measured) -> float:
        """The way left, summed over the robots that should be moving [m] (the stall measure).

        Per robot: to its current target point plus the route beyond it; docking: the centre's
        distance plus ``l`` times the heading error. Waiting and done robots count 0.
        """
        total = 0.0
        for i, leg in enumerate(self.legs):
            s = self.state[i]
            if s == EXIT and leg.exit_point is not None:
                total += float(np.hypot(*(m.points[i] - leg.exit_point)))
            elif s == ROUTE:
                k = self.waypoint[i]
                total += float(np.hypot(*(m.points[i] - leg.route[k]))) + float(self._rest[i][k])
            elif s == DOCK:
                if leg.pose:
                    d = float(np.hypot(*(m.poses[i, :2] - leg.centre[:2])))
                    herr = math.remainder(float(m.poses[i, 2] - leg.centre[2]), 2.0 * math.pi)
                    total += d + float(self.offset[i]) * abs(herr)
                else:
                    total += float(m.errors[i])
        return total

    # -- the tick ------------------------------------------------------------------------------

    def advance(self, m: Measured) -> None:
        """Apply this tick's transitions from the measures of the tick's poses."""
        pts = m.points
        for i, leg in enumerate(self.legs):
            s = self.state[i]
            if (
                s == EXIT_WAIT
                and all(self.state[k] in _LEFT for k in leg.exit_after)
                and all(self.state[k] != EXIT for k in leg.exit_crossing)
            ):
                s = EXIT
            if s == EXIT and leg.exit_point is not None:
                if float(np.hypot(*(pts[i] - leg.exit_point))) < self.pass_radius:
                    s = ROUTE if len(leg.route) else WAIT
            if s == ROUTE:
                last = len(leg.route) - 1
                k = self.waypoint[i]
                while k < last and self._passed(pts[i], leg.route[k], leg.route[k + 1]):
                    k += 1
                self.waypoint[i] = k
                if float(np.hypot(*(pts[i] - leg.route[last]))) < self.pass_radius:
                    s = WAIT
            if (
                s == WAIT
                and all(self.state[k] == DONE for k in leg.enter_after)
                and all(self.state[k] != DOCK for k in leg.enter_crossing)
            ):
                s = DOCK
            if s == DOCK and m.docked[i]:
                s = DONE
            self.state[i] = s

    def _passed(self, p: Array, w: Array, nxt: Array) -> bool:
        """Whether a robot at ``p`` has passed the waypoint ``w`` (``nxt`` the one after it).

        Within ``pass_radius`` of it, or beyond it along the next leg and within twice that
        (a robot pushed aside by another does not turn back for it).
        """
        gap = p - w
        dist = float(np.hypot(*gap))
        if dist < self.pass_radius:
            return True
        return dist < 2.0 * self.pass_radius and float(gap @ (nxt - w)) > 0.0

    def _keep_right(self, m: Measured, i: int, ways: Array) -> Array:
        """Robot ``i``'s aim ``(2,)``: its way, or :data:`KEEP_RIGHT` to the right of it.

        To the right when another robot on its route comes the other way, near and ahead: the
        two turn right and pass each other (the separation rows alone would hold them nose to
        nose). ``ways``: ``(n, 2)`` each robot's way to its target (0 when not on its route).
        """
        way = ways[i]
        dist = float(np.hypot(*way))
        if dist < 1e-9:
            return way
        rel = m.points - m.points[i]
        far = np.hypot(rel[:, 0], rel[:, 1])
        meet = (
            ((rel @ way) > far * dist * math.cos(AHEAD))
            & (far < NEAR)
            & ((ways @ way) < 0.0)
        )
        meet[i] = False
        if not np.any(meet):
            return way
        c, s = math.cos(-KEEP_RIGHT), math.sin(-KEEP_RIGHT)
        return np.array([c * way[0] - s * way[1], s * way[0] + c * way[1]])

    def targets(self, m: Measured, speed: Array) -> MotionTargets:
        """Advance (:meth:`advance`) and return this tick's targets.

        Args:
            m: the measures of the tick's poses (:meth:`measure`).
            speed: ``(n,)`` each robot's speed cap this tick [m/s] (> 0; the ramp applied).
        """
        self.advance(m)
        ways = np.zeros((self.n, 2))
        for i, leg in enumerate(self.legs):
            if self.state[i] == ROUTE:
                ways[i] = leg.route[self.waypoint[i]] - m.points[i]
        mode = np.full(self.n, HOLD, dtype=np.int64)
        target = np.zeros((self.n, 3))
        rest = np.zeros(self.n)
        keepout = np.zeros(self.n, dtype=bool)
        line = self._line.copy()
        reverse = self._reverse.copy()
        for i, leg in enumerate(self.legs):
            s = self.state[i]
            through = self._final[i] if not leg.enter_after else 0.0
            if s == EXIT and leg.exit_point is not None:
                mode[i], target[i, :2] = POINT, leg.exit_point
                if len(leg.route):
                    rest[i] = float(np.hypot(*(leg.route[0] - leg.exit_point)))
                    rest[i] += float(self._rest[i][0]) + through
            elif s == ROUTE:
                k = self.waypoint[i]
                mode[i], target[i, :2] = POINT, m.points[i] + self._keep_right(m, i, ways)
                rest[i] = float(self._rest[i][k]) + through
                keepout[i] = True
            elif s == WAIT:
                mode[i] = POINT
                target[i, :2] = leg.route[-1] if len(leg.route) else (
                    leg.exit_point if leg.exit_point is not None else leg.spot[:2])
                keepout[i] = bool(len(leg.route))
            elif s in (DOCK, DONE):
                if leg.pose:
                    mode[i], target[i], line[i], back = self._dock(m, i, leg)
                    reverse[i] = leg.reverse != back
                else:
                    mode[i], target[i, :2] = POINT, leg.spot[:2]
        weight = np.array([YIELD if s in (ROUTE,) else 1.0 for s in self.state])
        return MotionTargets(
            mode, target, rest, np.asarray(speed, dtype=float), keepout, line, reverse, weight,
        )

    def _dock(self, m: Measured, i: int, leg: Leg) -> tuple[int, Array, float, bool]:
        """Robot ``i``'s docking target: ``(mode, target, line, backwards)`` (module docstring).

        Along the run (``POSE``) until its centre is within :data:`END` of the target along
        it; there it turns (``ALIGN``) if it is within :data:`LATERAL` of the run, else (or
        when it is past the target) it goes back to :data:`BACK_OFF` before the target along
        the run (``POSE`` backwards) and comes in again. A robot pushed beyond twice those
        while turning runs again.
        """
        tol = self.position_tol
        u = np.array([math.cos(self._line[i]), math.sin(self._line[i])])
        rel = m.poses[i, :2] - leg.centre[:2]
        x, y = float(rel @ u), float(u[0] * rel[1] - u[1] * rel[0])
        mode = self.dock_mode[i]
        if mode == TURN and (abs(y) > 2.0 * LATERAL * tol or x < -2.0 * END * tol):
            mode = RUN
        if mode == RUN and x > -END * tol:
            mode = TURN if x <= END * tol and abs(y) <= LATERAL * tol else BACK
        if mode == BACK and x < -BACK_OFF + END * tol:
            mode = RUN
        self.dock_mode[i] = mode
        if mode == TURN:
            return ALIGN, leg.centre, float(self._line[i]), False
        if mode == BACK:
            pre = leg.centre.copy()
            pre[:2] -= BACK_OFF * u
            return POSE, pre, float(self._line[i]) + math.pi, True
        return POSE, leg.centre, float(self._line[i]), False


@dataclass(frozen=True)
class Measured:
    """One tick's measures of the robots against their legs (:meth:`Legs.measure`).

    Attributes:
        poses: ``(n, 3)`` [m, m, rad].
        points: ``(n, 2)`` offset points [m].
        errors: ``(n,)`` distance of each offset point to its spot [m].
        heading_errors: ``(n,)`` |heading error| to each ``POSE`` spot [rad] (0 for ``POINT``).
        docked: ``(n,)`` on its spot now (position and, for ``POSE``, heading).
    """

    poses: Array
    points: Array
    errors: Array
    heading_errors: Array
    docked: NDArray[np.bool_]

    @property
    def all_docked(self) -> bool:
        """Every robot on its spot (the phase's end)."""
        return bool(np.all(self.docked))


__all__ = [
    "DOCK",
    "DONE",
    "EXIT",
    "EXIT_WAIT",
    "ROUTE",
    "STATES",
    "WAIT",
    "Leg",
    "Legs",
    "Measured",
]
