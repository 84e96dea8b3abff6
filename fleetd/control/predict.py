"""Latency compensation: roll old poses forward over the commands already sent (issue 8).

The paper's controller solves at the poses it has just received and holds the command for a
tick. The poses are already old when they arrive (localization, transport, the loop's phase) and
the robots move while the command is held. :class:`StatePredictor` returns the poses the robots
will have at the middle of the interval over which the next command acts, so that
``Controller.step`` (which keeps solving at exactly the poses it is given) sees the right state.

Timeline of one tick at daemon time ``now`` [s], with ``dt = 1 / rate_hz`` [s] and the expected
command latency ``L`` (``timing.cmd_latency_ms``) [s]::

    pose stamped t_i ... now: tick, solve, publish ... now + L: the command acts ... now + L + dt

The target time is ``now + L + dt / 2``. Each pose is rolled forward from its own time ``t_i`` to
the target with :func:`~fleetd.kinematics.integrate_unicycle`, exactly, piecewise over the
:class:`CommandHistory` (each command acts from its effective time, publish time + ``L``, until
the next one's). Beyond the newest command the newest one is held (zero-order hold), which is what
the robots do until the next command arrives.

Modes (``prediction`` in the config):

- ``none``: the poses as given, bit for bit (the paper's method); horizon 0.
- ``step``: each pose taken as current and rolled half a tick ahead with the newest command.
- ``latency``: the full horizon ``now + L + dt / 2 - t_i``.

Robustness: a negative horizon (a pose stamped after the target, e.g. clock skew) is clamped to
0 (the pose is used as given); a horizon above ``timing.max_horizon_ms`` is capped there (the
pose is treated as that old and rolled over the newest commands; the watchdog's
``pose_timeout_ms`` holds the fleet long before this matters). Before the oldest command in the
history the robots are taken to be at rest.

Clocks: with ``timing.clocks_synced`` true the pose times are the stamps ``t`` of the pose
messages, on the daemon's clock. With it false the daemon passes the receipt times and the pose
time is the receipt time minus ``timing.pose_latency_ms``.

Pure: no clocks, no I/O; every time is an argument, in seconds on the daemon's clock.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fleetd.config import FleetConfig, TimingConfig
from fleetd.errors import ConfigError, ControlError
from fleetd.kinematics import Array, integrate_one, integrate_unicycle

__all__ = [
    "CommandHistory",
    "Prediction",
    "StatePredictor",
    "observed_to_daemon_time",
]

MAX_ENTRIES = 4096
"""Hard cap on the command history length, whatever its time span [-]."""


def observed_to_daemon_time(timing: TimingConfig, t: Array | float) -> Array:
    """Pose time(s) on the daemon clock [s] from observation times [s].

    Args:
        timing: the config's ``timing`` section.
        t: pose stamps ``t`` when ``clocks_synced``, receipt times otherwise [s].

    Returns:
        ``t`` itself (as an array) with synchronized clocks, else ``t - pose_latency_ms`` [s].

    """
    a = np.asarray(t, dtype=float)
    if timing.clocks_synced:
        return a.copy()
    return a - timing.pose_latency_ms * 1e-3


def _check_finite(name: str, a: Array) -> list[float]:
    """Raise when ``a`` holds a non-finite value; return its values, flat, as floats.

    In Python over the list: for the few numbers of a tick, a numpy reduction's dispatch costs
    more than the checks.
    """
    flat = a.ravel().tolist()
    if not all(map(math.isfinite, flat)):
        raise ControlError(f"{name} must be finite, got {a.tolist()}")
    return flat


class CommandHistory:
    """The commands sent to the fleet, as a piecewise-constant signal of time.

    Entry ``k`` is ``(t_k, u_k)``: ``u_k`` ``(n, 2)`` [m/s, rad/s] acts from its effective time
    ``t_k`` [s] until ``t_{k+1}``; the newest acts from its time on. Before the oldest entry the
    command is zero (robots at rest).

    Entries older than ``span`` [s] behind the newest are dropped, except the one in effect at
    that boundary, so that any query within ``span`` of the newest entry stays exact. The length
    is also capped at :data:`MAX_ENTRIES`.

    Args:
        n: number of robots.
        span: time kept behind the newest entry [s], > 0.

    """

    def __init__(self, n: int, span: float) -> None:
        if n < 1:
            raise ControlError(f"a command history needs n >= 1 robots, got {n}")
        if not (math.isfinite(span) and span > 0.0):
            raise ControlError(f"history span must be finite and > 0 [s], got {span}")
        self.n = n
        self.span = span
        self._t: list[float] = []
        self._u: list[Array] = []

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        """Forget every command (robots at rest again)."""
        self._t.clear()
        self._u.clear()

    def record(self, t_effective: float, u: Array | Sequence[Sequence[float]]) -> None:
        """Add a command that acts from ``t_effective`` [s].

        Entries may arrive out of order (they are kept sorted by time); a second entry at the
        same time replaces the first.

        Args:
            t_effective: time the command takes effect [s].
            u: ``(n, 2)`` commands ``v`` [m/s], ``omega`` [rad/s].

        Raises:
            ControlError: ``u`` has the wrong shape or a non-finite value, or ``t_effective`` is
                not finite; the history is unchanged.

        """
        t = float(t_effective)
        if not math.isfinite(t):
            raise ControlError(f"command time must be finite [s], got {t_effective}")
        ua = np.array(u, dtype=float)
        if ua.shape != (self.n, 2):
            raise ControlError(f"command must have shape ({self.n}, 2), got {ua.shape}")
        _check_finite("command", ua)
        ua.setflags(write=False)
        k = bisect.bisect_left(self._t, t)
        if k < len(self._t) and self._t[k] == t:
            self._u[k] = ua
        else:
            self._t.insert(k, t)
            self._u.insert(k, ua)
        self._trim()

    def _trim(self) -> None:
        boundary = self._t[-1] - self.span
        # Keep the entry in effect at the boundary: drop those whose successor starts before it.
        drop = bisect.bisect_right(self._t, boundary) - 1
        drop = max(drop, len(self._t) - MAX_ENTRIES)
        if drop > 0:
            del self._t[:drop]
            del self._u[:drop]

    def newest(self) -> Array:
        """Return the newest command ``(n, 2)`` [m/s, rad/s]; zero when the history is empty."""
        if not self._u:
            return np.zeros((self.n, 2))
        return self._u[-1].copy()

    def command_at(self, t: float) -> Array:
        """Return the command ``(n, 2)`` in effect at ``t`` [s] (zero before the oldest entry)."""
        k = bisect.bisect_right(self._t, t) - 1
        if k < 0:
            return np.zeros((self.n, 2))
        return self._u[k].copy()

    def segments(self, t0: float, t1: float) -> list[tuple[float, float, Array]]:
        """Split the command into its constant pieces over ``[t0, t1]``.

        Returns:
            ``(a, b, u)`` tuples covering ``[t0, t1]`` in order, ``a < b`` [s], ``u`` ``(n, 2)``
            read-only; empty when ``t1 <= t0``.

        """
        if not t1 > t0:
            return []
        k = bisect.bisect_right(self._t, t0) - 1
        zero = np.zeros((self.n, 2))
        out: list[tuple[float, float, Array]] = []
        a = t0
        while a < t1:
            b = self._t[k + 1] if k + 1 < len(self._t) else math.inf
            b = min(b, t1)
            if b > a:
                out.append((a, b, self._u[k] if k >= 0 else zero))
            a = b
            k += 1
        return out

    def roll(
        self,
        poses: Array,
        t_from: Array,
        t_to: float,
        rows: Array | Sequence[int] | None = None,
    ) -> Array:
        """Integrate poses exactly from their own times to a common time over the history.

        Args:
            poses: ``(k, 3)`` poses [m, m, rad], of robots ``rows``.
            t_from: ``(k,)`` time of each pose [s]; a pose with ``t_from >= t_to`` is returned
                unchanged.
            t_to: the common end time [s].
            rows: the robot index of each pose row; default ``range(n)``.

        Returns:
            ``(k, 3)`` poses at ``t_to`` (headings of moved robots wrapped to ``(-pi, pi]``).

        """
        p = np.array(poses, dtype=float)
        tf = np.asarray(t_from, dtype=float)
        idx = np.arange(self.n) if rows is None else np.asarray(rows, dtype=int)
        if p.shape != (len(idx), 3) or tf.shape != (len(idx),):
            raise ControlError(
                f"roll: poses {p.shape} and t_from {tf.shape} do not match {len(idx)} robots"
            )
        if len(idx) == 0:
            return p
        rolled = self.roll_rows(p.tolist(), tf.tolist(), t_to, idx.tolist())
        return np.array(rolled, dtype=float).reshape(p.shape)

    def roll_rows(
        self, poses: list[list[float]], t_from: list[float], t_to: float, rows: list[int]
    ) -> list[list[float]]:
        """:meth:`roll` on lists (checked by the caller): ``poses`` ``k x 3``, ``t_from`` ``k``.

        In scalars (:func:`~fleetd.kinematics.integrate_one`: integrate_unicycle's formulas,
        the same bits): a handful of poses over a few segments, where a dozen numpy calls per
        segment cost more than the arithmetic.
        """
        out = [list(q) for q in poses]
        if not out:
            return out
        for a, b, u in self.segments(min(t_from), t_to):
            ul = u.tolist()
            for j, t0 in enumerate(t_from):
                dt = b - (a if a >= t0 else t0)  # <= 0 (or NaN) for a pose after b: not moved
                if dt > 0.0:
                    x, y, th = out[j]
                    v, om = ul[rows[j]]
                    out[j] = list(integrate_one(x, y, th, v, om, dt))
        return out


@dataclass(frozen=True)
class Prediction:
    """The predictor's output for one tick.

    Attributes:
        poses: ``(n, 3)`` predicted poses [m, m, rad], the input of ``Controller.step``.
        horizon: ``(n,)`` how far each pose was rolled forward [s] (telemetry).
        target_time: the time the poses are predicted for [s] (``now`` for ``none``).
        mode: ``none``, ``step`` or ``latency``.
        clamped: ``(n,)`` whether the horizon was clamped (negative -> 0, or capped at the
            maximum).

    """

    poses: Array
    horizon: Array
    target_time: float
    mode: str
    clamped: Array


class StatePredictor:
    """Predicts the fleet's poses at the time the next command acts (see the module docstring).

    Args:
        config: the fleet config: ``prediction`` (mode), ``rate_hz`` (tick), ``timing``
            (``cmd_latency_ms``, ``clocks_synced``, ``pose_latency_ms``, ``max_horizon_ms``)
            and, for the history's span, ``filter.reset_after_ms``.

    Raises:
        ConfigError: ``timing.max_horizon_ms`` is shorter than ``cmd_latency_ms`` plus half a
            tick, so even a fresh pose could not be predicted.

    """

    def __init__(self, config: FleetConfig) -> None:
        self.mode: str = config.prediction
        self.n = len(config.robots)
        self.dt = 1.0 / config.rate_hz  # [s]
        self.timing = config.timing
        self.cmd_latency = config.timing.cmd_latency_ms * 1e-3  # [s]
        self.max_horizon = config.timing.max_horizon_ms * 1e-3  # [s]
        lead = self.cmd_latency + 0.5 * self.dt
        if self.mode == "latency" and self.max_horizon < lead:
            raise ConfigError(
                f"timing.max_horizon_ms ({config.timing.max_horizon_ms} ms) must be at least "
                f"cmd_latency_ms + half a tick ({lead * 1e3:.6g} ms)",
                [("timing.max_horizon_ms", "shorter than cmd_latency_ms + half a tick")],
            )
        span = max(self.max_horizon, config.filter.reset_after_ms * 1e-3) + 2.0 * self.dt
        self.history = CommandHistory(self.n, span)

    def reset(self) -> None:
        """Forget the command history."""
        self.history.clear()

    def effective_time(self, t_publish: float) -> float:
        """When a command published at ``t_publish`` [s] takes effect [s]."""
        return float(t_publish) + self.cmd_latency

    def target_time(self, now: float) -> float:
        """Return the time the poses are predicted for at a tick at ``now`` [s], per the mode."""
        if self.mode == "none":
            return float(now)
        if self.mode == "step":
            return float(now) + 0.5 * self.dt
        return float(now) + self.cmd_latency + 0.5 * self.dt

    def record_command(self, t_effective: float, u: Array | Sequence[Sequence[float]]) -> None:
        """Record a command ``u`` ``(n, 2)`` [m/s, rad/s] that acts from ``t_effective`` [s].

        Raises:
            ControlError: bad shape or non-finite values; nothing recorded.

        """
        self.history.record(t_effective, u)

    def record_published(self, t_publish: float, u: Array | Sequence[Sequence[float]]) -> float:
        """Record a command published at ``t_publish`` [s]; returns its effective time [s]."""
        t_eff = self.effective_time(t_publish)
        self.history.record(t_eff, u)
        return t_eff

    def pose_times(self, times: Array | Sequence[float]) -> Array:
        """Observation times (stamps, or receipt times without synced clocks) -> pose times [s]."""
        return observed_to_daemon_time(self.timing, np.asarray(times, dtype=float))

    def predict(
        self,
        poses: Array | Sequence[Sequence[float]],
        pose_times: Array | Sequence[float],
        now: float,
        *,
        observed: bool = True,
    ) -> Prediction:
        """Predict the poses at :meth:`target_time` ``(now)``.

        Args:
            poses: ``(n, 3)`` last known poses [m, m, rad].
            pose_times: ``(n,)`` their times [s]: the pose stamps ``t`` with synced clocks,
                otherwise the receipt times (see :meth:`pose_times`).
            now: the tick's time on the daemon clock [s].
            observed: False when ``pose_times`` are already daemon-clock pose times (e.g. a
                :class:`~fleetd.control.filter.PoseFilter` estimate's ``times``).

        Returns:
            The :class:`Prediction`; for ``none`` the poses are a bit-exact copy of the input.

        Raises:
            ControlError: a shape is wrong or a value is not finite.

        """
        p = np.array(poses, dtype=float)
        if p.shape != (self.n, 3):
            raise ControlError(f"poses must have shape ({self.n}, 3), got {p.shape}")
        flat = _check_finite("poses", p)
        now_f = float(now)
        if not math.isfinite(now_f):
            raise ControlError(f"now must be finite [s], got {now}")
        tp = np.asarray(pose_times, dtype=float)
        if tp.shape != (self.n,):
            raise ControlError(f"pose_times must have shape ({self.n},), got {tp.shape}")
        times = _check_finite("pose_times", tp)
        if self.mode == "none":
            zeros = np.zeros(self.n)
            return Prediction(p, zeros, now_f, "none", np.zeros(self.n, dtype=bool))
        target = self.target_time(now_f)
        if self.mode == "step":
            u = self.history.newest()
            out = integrate_unicycle(p, u, 0.5 * self.dt)
            no = np.zeros(self.n, dtype=bool)
            return Prediction(out, np.full(self.n, 0.5 * self.dt), target, "step", no)
        if observed and not self.timing.clocks_synced:  # receipt times -> pose times
            lat = self.timing.pose_latency_ms * 1e-3
            times = [t - lat for t in times]
        # The horizon of each pose, clamped to [0, max_horizon] (in scalars: n numbers)
        horizon = [min(max(target - t, 0.0), self.max_horizon) for t in times]
        clamped = [h != target - t for h, t in zip(horizon, times, strict=True)]
        start = [target - h if c else t for h, c, t in zip(horizon, clamped, times, strict=True)]
        rows = [flat[3 * i : 3 * i + 3] for i in range(self.n)]
        # a pose with horizon 0 is left as given
        rolled = self.history.roll_rows(rows, start, target, list(range(self.n)))
        return Prediction(
            np.array(rolled, dtype=float).reshape(self.n, 3),
            np.array(horizon, dtype=float),
            target,
            "latency",
            np.array(clamped, dtype=bool),
        )
