r"""The leader-follower baseline of the paper's Simulation I (ref. [11], Yang et al. 2004).

Our reading of Yang, Watanabe, Izumi and Kiguchi, "A decentralized control system for cooperative
transportation by multiple non-holonomic mobile robots" (Int. J. Control 77, 2004): one robot, the
*leader*, plans and drives the motion of the payload (resolved velocity control); every other
robot, a *follower*, keeps a constant position relative to the payload with a simple PI control on
the error it measures in its own frame (through its arm), with no absolute position and no
knowledge of the other followers. The paper (Koung et al. 2021, Sec. IV-A) contrasts this with the
HQP: "followers of [11] respond only to the leader's motion, thus there is no interaction among
followers".

In fleetd terms, with the same offset points ``p_i`` (eq. 4) and formation shape ``s_i`` as the
HQP controller:

* the payload frame is anchored at the leader's offset point ``p_0`` with the heading ``phi`` the
  leader plans; follower ``i``'s attachment point is ``p_i* = p_0 + R(phi) (s_i - s_0)``;
* the leader drives ``p_0`` to its place in the goal formation, ``g + R(theta_g) (s_0 - s_c)``,
  with ``dp_0/dt = -k_leader (p_0 - p_0^goal)``, its speed capped at ``leader_speed`` and its
  change at ``leader_accel``; ``dphi/dt = -k_heading wrap(phi - theta_g)``, capped so the far
  attachment points move at most ``leader_speed``;
* follower ``i`` commands ``dp_i/dt = k_p e_i + k_i \int e_i dt`` with ``e_i = p_i* - p_i``
  (PI, no feed-forward of the leader's velocity: it only reacts to its own error);
* every robot turns its offset-point velocity into ``(v, omega) = B(theta_i)^-1 dp_i/dt`` (eq. 5)
  and scales it down, keeping its curvature, until both wheels are within their limits.

There is no obstacle avoidance (Yang et al.'s avoidance is a two-robot special case); the baseline
is meant for obstacle-free scenarios such as ``config/sim1.yaml``. Stages mirror the HQP ones so
that the simulator and the plots treat both alike: S1 while the followers form up around a
standing leader (until ``||d - d*|| < stages.enter_s2``), then S2 (the leader moves; no return to
S1), ARRIVED under the HQP's own criterion (centroid within ``stages.arrive_position`` [m] and team
heading within ``stages.arrive_heading_deg`` [deg] of the final goal).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fleetd import kinematics as kin
from fleetd.config import FleetConfig
from fleetd.errors import ControlError
from fleetd.team import FleetGeometry

Array = NDArray[np.float64]
Goal = tuple[float, float, float]


@dataclass(frozen=True)
class BaselineResult:
    """One step of the baseline, with the field names of the HQP controller's ``StepResult``.

    Attributes:
        u: commands ``(n, 2)`` [m/s, rad/s].
        wheels: wheel speeds ``(n, 2)`` [rad/s] (eq. 21).
        stage: ``IDLE | S1 | S2 | ARRIVED``.
        formation_error: ``d - d*`` per edge ``(m,)`` [m].
        formation_error_norm: ``||d - d*||`` [m].
        centroid: ``(2,)`` [m].
        heading: team heading [rad].
        heading_error: wrapped team heading error to the current target [rad] (0 without goal).
        goal: the current target ``(x [m], y [m], theta [rad])`` or None.
        waypoint_index: index of the current target in the goal list.
        solved: always True (no QP).
        status: ``"leader-follower"``.
        step_us: wall time of the step [us].
        level_residuals: empty (no hierarchy).
        slack: 0 (no obstacle rows).

    """

    u: Array
    wheels: Array
    stage: str
    formation_error: Array
    formation_error_norm: float
    centroid: Array
    heading: float
    heading_error: float
    goal: Goal | None
    waypoint_index: int
    solved: bool = True
    status: str = "leader-follower"
    step_us: float = 0.0
    level_residuals: tuple[float, ...] = ()
    slack: float = 0.0


def _goal_list(goal: Any) -> list[Goal] | None:
    if goal is None:
        return None
    arr = np.asarray(goal, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) == 0 or not np.all(np.isfinite(arr)):
        raise ControlError(
            f"goal must be (x, y, theta) or a non-empty list of them, finite, got {goal!r}"
        )
    return [(float(a), float(b), float(c)) for a, b, c in arr]


class LeaderFollower:
    """Leader-follower formation control for unicycles (the Simulation I baseline).

    Args:
        config: the fleet config (shape, offsets, wheel limits, stage thresholds, ``rate_hz``).
        leader: index of the leader robot (default 0, "Robot1" of the paper's Fig. 6).
        k_leader: leader position gain [1/s]; default ``config.gains.position``.
        k_heading: payload heading gain [1/s]; default ``config.gains.heading``.
        k_p: follower proportional gain [1/s].
        k_i: follower integral gain [1/s^2].
        leader_speed: cap of the leader's offset-point speed [m/s]; default 60 % of the slowest
            robot's top speed ``r min(|w_min|, w_max)``, so followers have room to catch up.
        leader_accel: cap of the change of the leader's planned velocity [m/s^2].

    """

    def __init__(
        self,
        config: FleetConfig,
        *,
        leader: int = 0,
        k_leader: float | None = None,
        k_heading: float | None = None,
        k_p: float = 2.0,
        k_i: float = 1.0,
        leader_speed: float | None = None,
        leader_accel: float = 0.5,
    ) -> None:
        self.geo = FleetGeometry(config)
        n = self.geo.n
        if not 0 <= leader < n:
            raise ControlError(f"leader must be a robot index in 0..{n - 1}, got {leader}")
        self.config = config
        self.leader = leader
        self.dt = 1.0 / config.rate_hz  # [s]
        self.k_leader = config.gains.position if k_leader is None else float(k_leader)
        self.k_heading = config.gains.heading if k_heading is None else float(k_heading)
        self.k_p = float(k_p)
        self.k_i = float(k_i)
        top = self.geo.wheel_radius * np.minimum(self.geo.wheel_max, -self.geo.wheel_min)
        self.leader_speed = 0.6 * float(top.min()) if leader_speed is None else float(leader_speed)
        self.leader_accel = float(leader_accel)
        for name, val in (
            ("k_leader", self.k_leader), ("k_heading", self.k_heading), ("k_p", self.k_p),
            ("leader_speed", self.leader_speed), ("leader_accel", self.leader_accel),
        ):
            if not (math.isfinite(val) and val > 0):
                raise ControlError(f"{name} must be > 0, got {val}")
        if not (math.isfinite(self.k_i) and self.k_i >= 0):
            raise ControlError(f"k_i must be >= 0, got {self.k_i}")
        rel = self.geo.shape - self.geo.shape[leader]
        self._rel: Array = rel  # (n, 2) shape offsets from the leader [m]
        reach = float(np.linalg.norm(rel, axis=1).max())
        self._phi_rate = self.leader_speed / max(reach, 1e-6)  # [rad/s]
        self.reset()

    # -- state ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to IDLE; forget the goal, the plan and the integrators."""
        self._stage = "IDLE"
        self._goals: list[Goal] | None = None
        self._index = 0
        self._phi = 0.0
        self._v_lead: Array = np.zeros(2)
        self._integral: Array = np.zeros((self.geo.n, 2))

    @property
    def stage(self) -> str:
        """The current stage."""
        return self._stage

    # -- the step ---------------------------------------------------------------------------

    def _saturate(self, u: Array) -> tuple[Array, Array]:
        """Scale each robot's command down (same curvature) into its wheel limits."""
        w = self.geo.wheels(u)
        hi = self.geo.wheel_max[:, None]
        lo = self.geo.wheel_min[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            s_hi = np.where(w > hi, hi / w, 1.0)
            s_lo = np.where(w < lo, lo / w, 1.0)
        s = np.minimum(s_hi, s_lo).min(axis=1)  # (n,)
        s = np.clip(s, 0.0, 1.0)
        return u * s[:, None], s

    def step(
        self, poses: Array, goal: Any = None, obstacles: Array | None = None
    ) -> BaselineResult:
        """One control step.

        Args:
            poses: robot centre poses ``(n, 3)`` [m, m, rad].
            goal: None (IDLE, zero command), one ``(x [m], y [m], theta [rad])`` or a list of
                waypoints, the last one the final goal.
            obstacles: ignored (the baseline does no obstacle avoidance).

        Returns:
            The :class:`BaselineResult`.

        Raises:
            ControlError: poses of the wrong shape or not finite, a malformed goal.

        """
        t0 = time.perf_counter()
        del obstacles
        geo = self.geo
        poses = np.asarray(poses, dtype=float)
        if poses.shape != (geo.n, 3) or not np.all(np.isfinite(poses)):
            raise ControlError(f"poses must be a finite ({geo.n}, 3) array, got {poses.shape}")
        goals = _goal_list(goal)
        pts = geo.points(poses)
        fe = geo.formation_error(pts)
        fe_norm = float(np.linalg.norm(fe))
        cen = geo.centroid(pts)
        hd = geo.heading(pts)
        if goals is None:
            self.reset()
        elif goals != self._goals:
            self._goals = goals
            self._index = 0
            self._phi = hd
            self._v_lead = np.zeros(2)
            self._integral = np.zeros((geo.n, 2))
            self._stage = "S1"
        u = np.zeros((geo.n, 2))
        target: Goal | None = None
        if self._goals is not None:
            last = len(self._goals) - 1
            while self._index < last and float(
                np.linalg.norm(cen - np.array(self._goals[self._index][:2]))
            ) < self.config.stages.waypoint_radius:
                self._index += 1
            target = self._goals[self._index]
            if self._stage == "S1" and fe_norm < self.config.stages.enter_s2:
                self._stage = "S2"
            if self._stage == "S2" and self._index == last:
                pos_err = float(np.linalg.norm(cen - np.array(target[:2])))
                hd_err = abs(float(kin.wrap_angle(hd - target[2])))
                if pos_err < self.config.stages.arrive_position and hd_err < math.radians(
                    self.config.stages.arrive_heading_deg
                ):
                    self._stage = "ARRIVED"
            if self._stage in ("S1", "S2"):
                u = self._control(poses, pts, target, moving=self._stage == "S2")
        u, _ = self._saturate(u)
        wheels = geo.wheels(u)
        he = 0.0 if target is None else float(kin.wrap_angle(hd - target[2]))
        return BaselineResult(
            u=u,
            wheels=wheels,
            stage=self._stage,
            formation_error=fe,
            formation_error_norm=fe_norm,
            centroid=cen,
            heading=hd,
            heading_error=he,
            goal=target,
            waypoint_index=self._index,
            step_us=(time.perf_counter() - t0) * 1e6,
        )

    def _control(self, poses: Array, pts: Array, target: Goal, *, moving: bool) -> Array:
        geo, dt, lead = self.geo, self.dt, self.leader
        # Leader: plan the payload motion (resolved velocity), rate- and speed-limited.
        if moving:
            p_goal = geo.goal_points(target)[lead]
            v_des = -self.k_leader * (pts[lead] - p_goal)
            speed = float(np.linalg.norm(v_des))
            if speed > self.leader_speed:
                v_des *= self.leader_speed / speed
            dv = v_des - self._v_lead
            dv_max = self.leader_accel * dt
            dv_norm = float(np.linalg.norm(dv))
            if dv_norm > dv_max:
                dv *= dv_max / dv_norm
            self._v_lead = self._v_lead + dv
            dphi = -self.k_heading * float(kin.wrap_angle(self._phi - target[2]))
            dphi = max(-self._phi_rate, min(self._phi_rate, dphi))
            self._phi = float(kin.wrap_angle(self._phi + dphi * dt))
        else:
            self._v_lead = np.zeros(2)
        c, s = math.cos(self._phi), math.sin(self._phi)
        rot = np.array([[c, -s], [s, c]])
        attach = pts[lead] + self._rel @ rot.T  # (n, 2) attachment points p_i* [m]
        err = attach - pts  # (n, 2) [m]
        pdot = self.k_p * err + self.k_i * self._integral
        pdot[lead] = self._v_lead
        # Offset-point velocity -> (v, omega): B(theta)^-1 (eq. 5).
        th = poses[:, 2]
        ct, st = np.cos(th), np.sin(th)
        v = ct * pdot[:, 0] + st * pdot[:, 1]
        om = (-st * pdot[:, 0] + ct * pdot[:, 1]) / geo.offset
        u = np.stack([v, om], axis=1)
        _, scale = self._saturate(u)
        # Conditional integration (anti-windup): integrate only unsaturated followers.
        free = scale >= 1.0 - 1e-9
        free[lead] = False
        self._integral[free] += err[free] * dt
        return u

    def __repr__(self) -> str:
        return (
            f"LeaderFollower(leader={self.leader}, k_p={self.k_p}, k_i={self.k_i}, "
            f"leader_speed={self.leader_speed:.3f})"
        )

