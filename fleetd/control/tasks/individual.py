"""Each robot on its own: one velocity per offset point (a job's ASSEMBLE and RETURN phases).

The formation and navigation tasks move the fleet as one body; a transport job first brings
every robot on its own from where it is parked to its slot at the pickup, and back afterwards
(``docs/jobs.md``). :class:`IndividualMotion` gives every robot its own target, in one of three
modes per robot:

- ``HOLD``: stand still (``b_i = 0``).
- ``POINT``: the offset point ``p_i`` to a point ``t_i`` (a route's waypoint):
  ``b_i = -gain_p (p_i - t_i)``, at most ``speed_i`` long. Towards an intermediate waypoint
  (``rest_i`` > 0: the route's length beyond it [m]) it is lengthened, same direction, to at
  least ``min(speed_i, gain_p (d_i + rest_i))``, so the robot passes the waypoint at speed, as the
  navigation task does for the team (issue 14).
- ``POSE``: the robot centre to ``(x_i, y_i)`` along a straight run (docking into a slot or a
  parking spot): the offset point alone cannot set a heading, so this mode and the next are
  unicycle laws (:func:`dock_command`): the robot's centre follows the run into the target,
  facing along it (or against it: backing in);
- ``ALIGN``: there, the robot turns to ``theta_i`` and corrects only its distance to the
  target along its heading (:func:`align_command`).

A unicycle law's command ``(v, omega)`` is asked for as the offset-point velocity
``B(theta_i) (v, omega)`` (eq. 5), so the HQP holds it under the same obstacle rows and wheel
limits as every other task.

The objective is ``I v = b``: level 1's least-squares answer is ``b`` itself, and the
inequalities of its level (obstacles, the other robots, the payload's footprint) and the wheel
box take from it only what they must; with per-robot weights (``W v = W b``) a heavier robot
gives way less where two must pass each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleetd.control.tasks.base import (
    Array,
    FleetState,
    Objective,
    Task,
    check_gain,
)
from fleetd.errors import ControlError

HOLD = 0
"""Mode: stand still."""
POINT = 1
"""Mode: the offset point to a point."""
POSE = 2
"""Mode: the robot centre along a straight run to a point (docking)."""
ALIGN = 3
"""Mode: the robot turns to a heading at a point (the end of docking)."""
MODES = (HOLD, POINT, POSE, ALIGN)
LOOKAHEAD = 0.3
"""``POSE``: the aim point's distance ahead on the run [m] (:func:`dock_command`)."""


@dataclass(frozen=True)
class MotionTargets:
    """What every robot does this tick in an individual phase (one row per robot).

    Attributes:
        mode: ``(n,)`` :data:`HOLD`, :data:`POINT`, :data:`POSE` or :data:`ALIGN`.
        target: ``(n, 3)``: ``POINT``: the offset point's target ``x, y`` [m] (the third column
            is ignored); ``POSE``, ``ALIGN``: the centre's target ``x, y`` [m] and heading
            [rad].
        rest: ``(n,)`` ``POINT``: the route's length beyond the target [m] (0: stop there).
        speed: ``(n,)`` the longest offset-point velocity asked for [m/s], > 0.
        keepout: ``(n,)`` whether the robot keeps out of the payload's footprint this tick
            (:class:`~fleetd.control.tasks.separation.KeepOut`).
        line: ``(n,)`` ``POSE``: the direction of the last straight run into the target [rad]
            (:func:`dock_command`); None: the target heading (in from behind).
        reverse: ``(n,)`` ``POSE``: back in (face against the run); None: none.
        weight: ``(n,)`` each robot's weight in the objective (> 0): where the rows keep two
            robots apart, the lighter one gives way more; None: all 1 [-].
    """

    mode: NDArray[np.int64]
    target: Array
    rest: Array
    speed: Array
    keepout: NDArray[np.bool_]
    line: Array | None = None
    reverse: NDArray[np.bool_] | None = None
    weight: Array | None = None

    @classmethod
    def hold(cls, n: int, speed: float = 1.0) -> MotionTargets:
        """Every robot of ``n`` stands still (no footprint)."""
        return cls(
            np.zeros(n, dtype=np.int64), np.zeros((n, 3)), np.zeros(n), np.full(n, speed),
            np.zeros(n, dtype=bool),
        )

    def reversing(self) -> NDArray[np.bool_]:
        """``reverse`` as an ``(n,)`` array (all False when None)."""
        if self.reverse is None:
            return np.zeros(len(self.mode), dtype=bool)
        return np.asarray(self.reverse, dtype=bool)

    def lines(self) -> Array:
        """``line`` as an ``(n,)`` array [rad] (the target headings when None)."""
        if self.line is None:
            return np.asarray(self.target[:, 2], dtype=float)
        return np.asarray(self.line, dtype=float)

    def check(self, n: int) -> None:
        """Validate the shapes and values for ``n`` robots.

        Raises:
            ControlError: a wrong shape, an unknown mode, a non-finite number, a speed <= 0 or
                a negative rest.
        """
        shapes = {
            "mode": (np.shape(self.mode), (n,)),
            "target": (np.shape(self.target), (n, 3)),
            "rest": (np.shape(self.rest), (n,)),
            "speed": (np.shape(self.speed), (n,)),
            "keepout": (np.shape(self.keepout), (n,)),
        }
        if self.reverse is not None:
            shapes["reverse"] = (np.shape(self.reverse), (n,))
        if self.line is not None:
            shapes["line"] = (np.shape(self.line), (n,))
        if self.weight is not None:
            shapes["weight"] = (np.shape(self.weight), (n,))
        for name, (got, want) in shapes.items():
            if got != want:
                raise ControlError(f"motion targets: {name} must have shape {want}, got {got}")
        bad = sorted(set(np.asarray(self.mode).tolist()) - set(MODES))
        if bad:
            raise ControlError(
                f"motion targets: unknown modes {bad} (0 hold, 1 point, 2 pose, 3 align)"
            )
        if self.weight is not None and not (
            np.all(np.isfinite(self.weight)) and np.all(np.asarray(self.weight) > 0.0)
        ):
            raise ControlError("motion targets: every weight must be finite and > 0")
        for name in ("target", "rest", "speed", "line"):
            value = getattr(self, name)
            if value is not None and not np.all(np.isfinite(value)):
                raise ControlError(f"motion targets: {name} must be finite")
        if np.any(np.asarray(self.speed) <= 0.0):
            raise ControlError("motion targets: every speed must be > 0 [m/s]")
        if np.any(np.asarray(self.rest) < 0.0):
            raise ControlError("motion targets: rest must be >= 0 [m]")


def _wrap(a: Array) -> Array:
    w = np.remainder(a + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def dock_command(
    poses: Array,
    target: Array,
    line: Array,
    reverse: NDArray[np.bool_],
    gain_p: float,
    gain_h: float,
    lookahead: float = LOOKAHEAD,
) -> Array:
    """``POSE``: the command ``(v, omega)`` ``(k, 2)`` [m/s, rad/s] along the run into a target.

    The *run* is the line into the target centre along ``line``. The robot aims at the run's
    point ``lookahead`` beyond its own projection on it, facing along the run, or against it
    with ``reverse`` (backing in): its lateral error dies out along the run and it arrives
    facing the run's way, never turning sideways at the end (where the caller switches to
    ``ALIGN``). ``omega = gain_h e`` and ``v = gain_p d_along max(cos e, 0)^2``, ``e`` the
    heading error to that aim and ``d_along`` the target's distance along the robot's heading
    [m]: it slows to a stop at the target, and has no speed until it faces within 90 deg of the
    way it must.

    Args:
        poses: ``(k, 3)`` robot centres and headings [m, m, rad].
        target: ``(k, 3)`` target centres [m] (the heading column is not used here).
        line: ``(k,)`` the run's direction [rad].
        reverse: ``(k,)`` back in (face against the run).
        gain_p: distance gain [1/s].
        gain_h: heading gain [1/s].
        lookahead: the aim point's distance ahead on the run [m].
    """
    th = poses[:, 2]
    uc, us = np.cos(line), np.sin(line)
    rel = poses[:, :2] - target[:, :2]
    x = uc * rel[:, 0] + us * rel[:, 1]  # the robot's place along the run (< 0 before the end)
    d = target[:, :2] + (x + lookahead)[:, None] * np.column_stack([uc, us]) - poses[:, :2]
    psi = np.arctan2(d[:, 1], d[:, 0]) + np.where(reverse, math.pi, 0.0)
    return _drive(poses, target, _wrap(psi - th), gain_p, gain_h)


def align_command(poses: Array, target: Array, gain_p: float, gain_h: float) -> Array:
    """``ALIGN``: turn to the target heading, correcting the distance along the heading only.

    ``omega = gain_h e`` with ``e`` the heading error, ``v`` as in :func:`dock_command`; the
    arrays as there, the target's heading column used. Returns ``(k, 2)`` [m/s, rad/s].
    """
    return _drive(poses, target, _wrap(target[:, 2] - poses[:, 2]), gain_p, gain_h)


def _drive(poses: Array, target: Array, e: Array, gain_p: float, gain_h: float) -> Array:
    th = poses[:, 2]
    gap = target[:, :2] - poses[:, :2]
    along = np.cos(th) * gap[:, 0] + np.sin(th) * gap[:, 1]
    facing = np.maximum(np.cos(e), 0.0) ** 2  # no speed until it faces the way it must
    return np.stack([gain_p * along * facing, gain_h * e], axis=1)


class IndividualMotion(Task):
    """Every robot to its own target (:class:`MotionTargets`), one velocity per offset point.

    Args:
        offset: ``l`` per robot ``(n,)`` [m].
        position_gain: ``gain_p`` of ``POINT``, ``POSE`` and ``ALIGN`` [1/s]
            (``gains.individual``).
        heading_gain: ``gain_h`` of ``POSE`` and ``ALIGN`` [1/s] (``gains.individual``).

    The error is ``p_i - t_i`` for ``POINT`` robots (the offset point to its target), the
    centre's ``c_i - t_i`` for ``POSE`` and ``ALIGN`` robots and 0 for ``HOLD``, ``(2n,)`` [m]
    (reported, not used by the objective, which is the velocity law of the module docstring).
    """

    name = "individual_motion"

    def __init__(self, offset: Array, position_gain: float, heading_gain: float) -> None:
        super().__init__(position_gain)
        self.offset = np.asarray(offset, dtype=float).reshape(-1)
        if not (np.all(np.isfinite(self.offset)) and np.all(self.offset > 0.0)):
            raise ControlError("individual motion: offsets must be finite and > 0 [m]")
        self.n = len(self.offset)
        self.gain_p = check_gain("individual motion position", position_gain)
        self.gain_h = check_gain("individual motion heading", heading_gain)
        self.targets = MotionTargets.hold(self.n)
        self._eye = np.eye(2 * self.n)
        self._eye.setflags(write=False)
        self._null = np.zeros((2 * self.n, 0))

    def set_targets(self, targets: MotionTargets) -> None:
        """This tick's targets (validated; see :meth:`MotionTargets.check`)."""
        targets.check(self.n)
        self.targets = targets

    def _check(self, state: FleetState) -> None:
        if state.n != self.n:
            raise ControlError(f"individual motion: built for {self.n} robots, got {state.n}")

    def compute_error(self, state: FleetState) -> Array:
        """``(2n,)``: ``p_i - t_i`` (``POINT``), ``c_i - t_i`` (``POSE``, ``ALIGN``), 0 [m]."""
        self._check(state)
        t = self.targets
        e = np.zeros((self.n, 2))
        point, pose = t.mode == POINT, t.mode >= POSE
        e[point] = state.points[point] - t.target[point, :2]
        e[pose] = state.poses[pose, :2] - t.target[pose, :2]
        return e.reshape(-1)

    def compute_jacobian(self, state: FleetState) -> Array:
        """``I`` ``(2n, 2n)``: every robot's own offset-point velocity."""
        self._check(state)
        return self._eye

    def velocities(self, state: FleetState) -> Array:
        """The offset-point velocities asked for, ``(n, 2)`` [m/s] (the module docstring)."""
        self._check(state)
        t = self.targets
        b = np.zeros((self.n, 2))
        point = np.flatnonzero(t.mode == POINT)
        if len(point):
            d = t.target[point, :2] - state.points[point]
            dist = np.hypot(d[:, 0], d[:, 1])
            want = np.minimum(t.speed[point], self.gain_p * dist)
            through = np.minimum(t.speed[point], self.gain_p * (dist + t.rest[point]))
            want = np.where(t.rest[point] > 0.0, np.maximum(want, through), want)
            scale = np.where(dist > 1e-12, want / np.where(dist > 1e-12, dist, 1.0), 0.0)
            b[point] = d * scale[:, None]
        pose = np.flatnonzero(t.mode >= POSE)
        if len(pose):
            u = np.zeros((len(pose), 2))
            run, end = t.mode[pose] == POSE, t.mode[pose] == ALIGN
            if run.any():
                k = pose[run]
                u[run] = dock_command(state.poses[k], t.target[k], t.lines()[k],
                                      t.reversing()[k], self.gain_p, self.gain_h)
            if end.any():
                k = pose[end]
                u[end] = align_command(state.poses[k], t.target[k], self.gain_p, self.gain_h)
            cs, off = state.cs[pose], self.offset[pose]
            v = np.stack(
                [cs[:, 0] * u[:, 0] - off * cs[:, 1] * u[:, 1],
                 cs[:, 1] * u[:, 0] + off * cs[:, 0] * u[:, 1]],
                axis=1,
            )  # B(theta) u (eq. 5)
            speed = np.hypot(v[:, 0], v[:, 1])
            cap = t.speed[pose]
            v *= np.where(speed > cap, cap / np.where(speed > 0.0, speed, 1.0), 1.0)[:, None]
            b[pose] = v
        return b

    def compute_objective(self, state: FleetState) -> Objective:
        """``W v = W b`` with its solution ``b`` and an empty null space (full rank).

        ``W`` is the diagonal of the robots' weights (:attr:`MotionTargets.weight`, each twice:
        x and y), so level 1's QP minimises ``sum_i w_i^2 ||v_i - b_i||^2``.
        """
        b = self.velocities(state).reshape(-1)
        w = self.targets.weight
        if w is None:
            return Objective(self._eye, b, self._null, b)
        ww = np.repeat(np.asarray(w, dtype=float), 2)
        return Objective(np.diag(ww), ww * b, self._null, b)


__all__ = [
    "ALIGN",
    "HOLD",
    "MODES",
    "POINT",
    "POSE",
    "IndividualMotion",
    "MotionTargets",
    "align_command",
    "dock_command",
]
