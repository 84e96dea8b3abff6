"""Wheel speed limits (eq. 21-22), imposed at every level of the hierarchy.

The solver's decision variables are the wheel speeds ``w = (omega_l1, omega_r1, ...)`` [rad/s],
so these limits are plain box bounds ``w_min <= w <= w_max``, the same set as the paper's
``J_lim u <= omega_lim`` (eq. 22) with ``u = M w``. ``w = 0`` always meets them
(``wheel_speed_min <= 0 <= wheel_speed_max`` is checked by the config).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from fleetd.control.tasks.base import Array
from fleetd.errors import ControlError
from fleetd.kinematics import wheel_matrix

if TYPE_CHECKING:
    from fleetd.config import FleetConfig


class WheelSpeedLimit:
    """Per-wheel speed bounds of a fleet of differential-drive robots.

    Args:
        wheel_radius: ``r`` per robot ``(n,)`` [m].
        track: ``b`` per robot ``(n,)`` [m].
        lower: ``omega_min`` per robot ``(n,)``, both wheels [rad/s], <= 0.
        upper: ``omega_max`` per robot ``(n,)``, both wheels [rad/s], >= 0.
    """

    name = "wheel_limits"

    def __init__(self, wheel_radius: Array, track: Array, lower: Array, upper: Array) -> None:
        r = np.asarray(wheel_radius, dtype=float).reshape(-1)
        b = np.broadcast_to(np.asarray(track, dtype=float), r.shape).copy()
        lo = np.broadcast_to(np.asarray(lower, dtype=float), r.shape).copy()
        hi = np.broadcast_to(np.asarray(upper, dtype=float), r.shape).copy()
        arrays = (r, b, lo, hi)
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ControlError("wheel limits: radius, track and limits must be finite")
        if np.any(r <= 0) or np.any(b <= 0):
            raise ControlError("wheel limits: wheel_radius and track must be > 0 [m]")
        if np.any(lo > 0) or np.any(hi < 0) or np.any(hi <= lo):
            raise ControlError(
                "wheel limits: need wheel_speed_min <= 0 <= wheel_speed_max and min < max [rad/s]"
            )
        self.n = len(r)
        self.wheel_radius = r
        self.track = b
        self.lower_per_robot = lo
        self.upper_per_robot = hi
        self.wheel_matrix = wheel_matrix(r, b)  # (n, 2, 2): u -> w (eq. 21)
        inv = np.empty((self.n, 2, 2))  # (n, 2, 2): w -> u
        inv[:, 0, 0] = 0.5 * r
        inv[:, 0, 1] = 0.5 * r
        inv[:, 1, 0] = -r / b
        inv[:, 1, 1] = r / b
        self.inverse = inv
        dense = np.zeros((self.n, 2, self.n, 2))  # blockdiag(inverse): (2n, 2n), w -> u
        dense[np.arange(self.n), :, np.arange(self.n), :] = inv
        self.inverse_dense = dense.reshape(2 * self.n, 2 * self.n)
        self._lower = np.repeat(lo, 2)
        self._upper = np.repeat(hi, 2)
        self.mid = 0.5 * (self._lower + self._upper)  # (2n,) [rad/s]
        self.half = 0.5 * (self._upper - self._lower)  # (2n,) [rad/s]
        # Per-robot coefficients of the wheel maps (see fleetd.control.hqp.WheelMap).
        self.inv_radius = 1.0 / r  # [1/m]
        self.half_radius = 0.5 * r  # [m]
        self.half_track_over_radius = 0.5 * b / r  # [-]
        self.radius_over_track = r / b  # [-]
        for a in (self.wheel_matrix, self.inverse, self.inverse_dense, self._lower, self._upper,
                  self.mid, self.half):
            a.setflags(write=False)
        self._kept: tuple[Array, tuple[Array, Array]] | None = None  # (offset, coefficients)

    def ginv_coefficients(self, offset: Array) -> tuple[Array, Array]:
        """``(1/r, b / (2 r l))`` as ``(n, 1)`` columns for offsets ``l`` ``(n,)`` [1/m, -].

        The coefficients of the per-robot wheel maps (:class:`fleetd.control.hqp.WheelMap`);
        kept for the last read-only ``offset`` array that owns its data (the Controller passes
        the same one every tick).
        """
        kept = self._kept
        if kept is not None and offset is kept[0]:
            return kept[1]
        coeff = (self.inv_radius[:, None], (self.half_track_over_radius / offset)[:, None])
        if not offset.flags.writeable and offset.base is None:  # owned and read-only
            self._kept = (offset, coeff)
        return coeff

    @classmethod
    def from_config(cls, config: FleetConfig) -> WheelSpeedLimit:
        """Limits of every robot of ``config`` (per-robot overrides applied)."""
        params = [config.robot_params(i) for i in range(len(config.robots))]
        return cls(
            np.array([p.wheel_radius for p in params]),
            np.array([p.track for p in params]),
            np.array([p.wheel_speed_min for p in params]),
            np.array([p.wheel_speed_max for p in params]),
        )

    def bounds(self) -> tuple[Array, Array]:
        """``(w_min, w_max)``, each ``(2n,)`` ordered ``(left_1, right_1, ...)`` [rad/s]."""
        return self._lower, self._upper

    def compute_jacobian(self) -> Array:
        """``J_lim`` of eq. 22: block-diagonal ``G`` blocks, ``(4n, 2n)`` w.r.t. ``u``."""
        g = np.concatenate([self.wheel_matrix, -self.wheel_matrix], axis=1)  # (n, 4, 2)
        out = np.zeros((self.n, 4, self.n, 2))
        idx = np.arange(self.n)
        out[idx, :, idx, :] = g
        return out.reshape(4 * self.n, 2 * self.n)

    def compute_limits(self) -> Array:
        """``omega_lim`` of eq. 22 ``(4n,)``: ``(w_max, w_max, -w_min, -w_min)`` per robot."""
        h = np.stack(
            [
                self.upper_per_robot,
                self.upper_per_robot,
                -self.lower_per_robot,
                -self.lower_per_robot,
            ],
            axis=1,
        )
        return h.reshape(-1)

    def to_wheels(self, u: Array) -> Array:
        """Wheel speeds ``(n, 2)`` [rad/s] from ``u`` ``(n, 2)`` [m/s, rad/s] (eq. 21)."""
        return np.einsum("nij,nj->ni", self.wheel_matrix, u)

    def from_wheels(self, w: Array) -> Array:
        """Commands ``(n, 2)`` [m/s, rad/s] from wheel speeds ``(n, 2)`` [rad/s]."""
        return np.einsum("nij,nj->ni", self.inverse, w)

    def max_violation(self, w: Array) -> float:
        """Largest excess of wheel speeds ``w`` (``(2n,)`` or ``(n, 2)``) over the box [rad/s]."""
        flat = np.asarray(w, dtype=float).reshape(-1)
        return float(max(0.0, np.max(flat - self._upper), np.max(self._lower - flat)))
