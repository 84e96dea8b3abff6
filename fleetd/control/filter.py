"""Localization filtering: one extended Kalman filter per robot on the unicycle (issue 8).

State of robot ``i``: its pose ``(x, y, theta)`` [m, m, rad] at its own time ``t_i`` [s] (the
time of its last measurement). Process: the unicycle of eq. 3 driven by the commanded (or
measured) ``(v, omega)``, integrated exactly with
:func:`~fleetd.kinematics.integrate_unicycle`; the speed and turn rate the robot really
drives differ from the input by white noise of densities ``filter.process_v_sigma`` [m/sqrt(s)]
and ``filter.process_omega_sigma`` [rad/sqrt(s)]. Measurement: the pose itself, with noise
``filter.position_sigma`` [m] per axis and ``filter.heading_sigma_deg`` [deg]; the heading
innovation is wrapped to ``(-pi, pi]``.

Inputs come either from an attached :class:`~fleetd.control.predict.CommandHistory` (the
predictor's; the estimate of a robot is then propagated piecewise exactly from its time to the
time of each new measurement) or from explicit :meth:`PoseFilter.predict` calls (constant input
over ``dt``; between the last call and a measurement the last input is held).

Robustness:

- the first sample of a robot initialises it (covariance = measurement noise);
- a sample older than the estimate is dropped and counted (``stale``);
- a sample more than ``filter.reset_after_ms`` newer than the estimate re-initialises it;
- a sample whose squared Mahalanobis innovation exceeds ``filter.gate`` is an outlier: dropped
  and counted (``rejected``); ``filter.reset_after_rejections`` outliers in a row re-initialise
  the robot from the measurement (the robot really is elsewhere);
- long propagations are split into steps of at most :data:`MAX_STEP` for the covariance.

Combine with the predictor: filter each pose at its own time, then roll the estimates forward::

    est = filt.estimate()
    pred = predictor.predict(est.poses, est.times, now, observed=False)

:class:`PosePipeline` does exactly that (or predicts straight from the received poses without a
filter); the daemon and the simulator both use it.

Measurement times passed to :meth:`PoseFilter.update` are observation times (stamps, or receipt
times when ``timing.clocks_synced`` is false), converted like the predictor's; the estimate's
``times`` are on the daemon clock.

Pure: no clocks, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fleetd.config import FleetConfig
from fleetd.control.predict import (
    CommandHistory,
    Prediction,
    StatePredictor,
    observed_to_daemon_time,
)
from fleetd.errors import ControlError
from fleetd.kinematics import Array, integrate_unicycle, wrap_angle

__all__ = ["MAX_STEP", "Estimate", "FilterStats", "PoseFilter", "PosePipeline"]

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

MAX_STEP = 0.05
"""Longest propagation step of the covariance [s]."""

TIME_TOLERANCE = 1e-9
"""A sample at most this much older than the estimate counts as simultaneous [s]."""


@dataclass(frozen=True)
class Estimate:
    """The filter's current estimates.

    Attributes:
        poses: ``(n, 3)`` estimated poses [m, m, rad]; NaN for a robot not yet initialised.
        times: ``(n,)`` time of each estimate on the daemon clock [s]; NaN if not initialised.
        covariance: ``(n, 3, 3)`` covariances [m^2, m^2 rad, rad^2]; NaN if not initialised.
        initialised: ``(n,)`` whether each robot has had a first sample.

    """

    poses: Array
    times: Array
    covariance: Array
    initialised: BoolArray


@dataclass(frozen=True)
class FilterStats:
    """Counters per robot, ``(n,)`` integer arrays (telemetry).

    Attributes:
        accepted: samples used (initialisations and resets included).
        rejected: samples that failed the outlier gate (one that triggers a reset included).
        rejected_in_row: current run of gated samples.
        stale: samples older than the estimate, dropped.
        resets: re-initialisations (after a long gap or a run of outliers).

    """

    accepted: IntArray
    rejected: IntArray
    rejected_in_row: IntArray
    stale: IntArray
    resets: IntArray

    def as_dict(self) -> dict[str, list[int]]:
        """Return the counters as JSON-ready lists."""
        return {
            k: [int(v) for v in getattr(self, k)]
            for k in ("accepted", "rejected", "rejected_in_row", "stale", "resets")
        }


def _unicycle_jacobian(before: Array, after: Array) -> Array:
    """``d f / d state`` of the exact unicycle step, ``(k, 3, 3)``.

    For the exact arc, ``d x' / d theta = -(y' - y)`` and ``d y' / d theta = x' - x``.
    """
    k = len(before)
    f = np.broadcast_to(np.eye(3), (k, 3, 3)).copy()
    f[:, 0, 2] = -(after[:, 1] - before[:, 1])
    f[:, 1, 2] = after[:, 0] - before[:, 0]
    return f


class PoseFilter:
    """Per-robot unicycle EKF on noisy poses (see the module docstring).

    Args:
        config: the fleet config (``filter`` and ``timing`` sections).
        n: number of robots; default the config's.
        history: the command history driving the process model (usually
            ``StatePredictor.history``); None = inputs from :meth:`predict`.

    Raises:
        ControlError: ``n < 1`` or the history is for another number of robots.

    """

    def __init__(
        self, config: FleetConfig, n: int | None = None, history: CommandHistory | None = None
    ) -> None:
        self.n = len(config.robots) if n is None else int(n)
        if self.n < 1:
            raise ControlError(f"a filter needs n >= 1 robots, got {self.n}")
        if history is not None and history.n != self.n:
            raise ControlError(f"history is for {history.n} robots, the filter for {self.n}")
        fc = config.filter
        self.timing = config.timing
        self.history = history
        self.r = np.diag(
            [fc.position_sigma**2, fc.position_sigma**2, math.radians(fc.heading_sigma_deg) ** 2]
        )  # (3, 3) [m^2, m^2, rad^2]
        self.q = np.array([fc.process_v_sigma**2, fc.process_omega_sigma**2])  # [m^2/s, rad^2/s]
        self.gate = fc.gate
        self.reset_after_rejections = fc.reset_after_rejections
        self.reset_after = fc.reset_after_ms * 1e-3  # [s]
        self._x = np.full((self.n, 3), np.nan)
        self._p = np.full((self.n, 3, 3), np.nan)
        self._t = np.full(self.n, np.nan)
        self._init = np.zeros(self.n, dtype=bool)
        self._u_last = np.zeros((self.n, 2))
        self._accepted = np.zeros(self.n, dtype=np.int64)
        self._rejected = np.zeros(self.n, dtype=np.int64)
        self._in_row = np.zeros(self.n, dtype=np.int64)
        self._stale = np.zeros(self.n, dtype=np.int64)
        self._resets = np.zeros(self.n, dtype=np.int64)

    # -- public API ---------------------------------------------------------------------------

    def reset(self, i: int | None = None) -> None:
        """Forget robot ``i``'s estimate (all robots when None); counters are kept."""
        rows = slice(None) if i is None else self._index(i)
        self._x[rows] = np.nan
        self._p[rows] = np.nan
        self._t[rows] = np.nan
        self._init[rows] = False

    def predict(self, u: Array | Sequence[Sequence[float]], dt: float) -> None:
        """Propagate every initialised robot by ``dt`` [s] with constant ``u`` ``(n, 2)``.

        The input is remembered and held for later gaps up to a measurement.

        Raises:
            ControlError: bad shape, non-finite values or ``dt < 0``; nothing changes.

        """
        ua = np.array(u, dtype=float)
        if ua.shape != (self.n, 2) or not np.all(np.isfinite(ua)):
            raise ControlError(f"u must be a finite ({self.n}, 2) array, got {ua.tolist()}")
        d = float(dt)
        if not (math.isfinite(d) and d >= 0.0):
            raise ControlError(f"dt must be finite and >= 0 [s], got {dt}")
        self._u_last = ua
        rows = np.flatnonzero(self._init)
        if len(rows) and d > 0.0:
            self._propagate(rows, ua[rows], d)
            self._t[rows] += d

    def update(self, i: int, pose: Array | Sequence[float], t: float) -> bool:
        """Fuse a pose measurement of robot ``i`` taken at observation time ``t`` [s].

        Args:
            i: robot index.
            pose: ``(3,)`` measured ``x, y`` [m], ``theta`` [rad].
            t: its stamp (synced clocks) or receipt time (unsynced) [s].

        Returns:
            True when the sample was used (update, first sample or reset), False when it was
            dropped (stale or gated).

        Raises:
            ControlError: bad index, shape or non-finite values; nothing changes.

        """
        k = self._index(i)
        z = np.array(pose, dtype=float)
        if z.shape != (3,) or not np.all(np.isfinite(z)):
            raise ControlError(f"pose must be 3 finite values, got {np.asarray(pose).tolist()}")
        tf = float(t)
        if not math.isfinite(tf):
            raise ControlError(f"t must be finite [s], got {t}")
        tz = float(observed_to_daemon_time(self.timing, tf))
        z[2] = float(wrap_angle(z[2]))
        if not self._init[k]:
            self._initialise(k, z, tz)
            return True
        gap = tz - float(self._t[k])
        if gap < -TIME_TOLERANCE:
            self._stale[k] += 1
            return False
        if gap > self.reset_after:
            self._resets[k] += 1
            self._initialise(k, z, tz)
            return True
        if gap > 0.0:
            self._propagate_to(k, tz)
        x, p = self._x[k], self._p[k]
        nu = z - x
        nu[2] = float(wrap_angle(nu[2]))
        s = p + self.r
        d2 = float(nu @ np.linalg.solve(s, nu))
        if d2 > self.gate:
            self._rejected[k] += 1
            self._in_row[k] += 1
            if self._in_row[k] >= self.reset_after_rejections:
                self._resets[k] += 1
                self._initialise(k, z, tz)
                return True
            return False
        gain = np.linalg.solve(s, p).T  # P S^-1 (P, S symmetric)  (3, 3)
        x_new = x + gain @ nu
        x_new[2] = float(wrap_angle(x_new[2]))
        a = np.eye(3) - gain
        p_new = a @ p @ a.T + gain @ self.r @ gain.T  # Joseph form
        self._x[k] = x_new
        self._p[k] = 0.5 * (p_new + p_new.T)
        self._in_row[k] = 0
        self._accepted[k] += 1
        return True

    def estimate(self) -> Estimate:
        """Return copies of the current estimates."""
        return Estimate(
            poses=self._x.copy(),
            times=self._t.copy(),
            covariance=self._p.copy(),
            initialised=self._init.copy(),
        )

    def stats(self) -> FilterStats:
        """Return copies of the counters."""
        return FilterStats(
            accepted=self._accepted.copy(),
            rejected=self._rejected.copy(),
            rejected_in_row=self._in_row.copy(),
            stale=self._stale.copy(),
            resets=self._resets.copy(),
        )

    # -- internals ----------------------------------------------------------------------------

    def _index(self, i: int) -> int:
        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not 0 <= i < self.n:
            raise ControlError(f"robot index must be an int in [0, {self.n}), got {i!r}")
        return int(i)

    def _initialise(self, k: int, z: Array, t: float) -> None:
        self._x[k] = z
        self._p[k] = self.r.copy()
        self._t[k] = t
        self._init[k] = True
        self._in_row[k] = 0
        self._accepted[k] += 1

    def _propagate_to(self, k: int, t: float) -> None:
        rows = np.array([k])
        t0 = float(self._t[k])
        if self.history is None:
            self._propagate(rows, self._u_last[rows], t - t0)
        else:
            for a, b, u in self.history.segments(t0, t):
                self._propagate(rows, u[rows], b - a)
        self._t[k] = t

    def _propagate(self, rows: NDArray[np.intp], u: Array, dt: float) -> None:
        """Propagate mean and covariance of ``rows`` by ``dt`` [s] with constant ``u`` (k, 2)."""
        steps = max(1, math.ceil(dt / MAX_STEP - 1e-9))
        h = dt / steps
        x, p = self._x[rows], self._p[rows]
        for _ in range(steps):
            x_new = integrate_unicycle(x, u, h)
            f = _unicycle_jacobian(x, x_new)
            th_mid = x[:, 2] + 0.5 * u[:, 1] * h
            g = np.zeros((len(rows), 3, 2))
            g[:, 0, 0] = np.cos(th_mid)
            g[:, 1, 0] = np.sin(th_mid)
            g[:, 2, 1] = 1.0
            q = np.einsum("kia,a,kja->kij", g, self.q, g) * h
            p = np.einsum("kij,kjl,kml->kim", f, p, f) + q
            x = x_new
        self._x[rows] = x
        self._p[rows] = 0.5 * (p + np.transpose(p, (0, 2, 1)))


class PosePipeline:
    """From the poses received to the poses ``Controller.step`` is called with (issue 8).

    Per tick, :meth:`step` feeds the new samples to the :class:`PoseFilter` when there is one
    (:meth:`fuse`) and returns the :class:`~fleetd.control.predict.Prediction` of the
    :class:`~fleetd.control.predict.StatePredictor` for the time the next command acts
    (:meth:`predict`); every command published goes to :meth:`sent`. With ``prediction: none``
    and no filter the prediction's poses are a bit-exact copy of the received ones (the paper's
    method).

    Args:
        config: the fleet config (``prediction``, ``timing``, ``filter``, ``rate_hz``).
        use_filter: run the filter; None = ``config.filter.enabled``.

    Raises:
        ConfigError: the timing settings do not fit (see
            :class:`~fleetd.control.predict.StatePredictor`).

    Not thread-safe: a caller that publishes from several threads serialises :meth:`step` and
    :meth:`sent` itself.
    """

    def __init__(self, config: FleetConfig, use_filter: bool | None = None) -> None:
        self.n = len(config.robots)
        self.mode: str = config.prediction
        self.predictor = StatePredictor(config)
        on = config.filter.enabled if use_filter is None else use_filter
        self.filter = PoseFilter(config, history=self.predictor.history) if on else None
        self.passthrough = self.mode == "none" and self.filter is None
        """True when the controller gets the received poses unchanged."""

    def fuse(
        self,
        received: Array,
        t_obs: Array,
        fresh: Sequence[bool] | BoolArray | None = None,
    ) -> None:
        """Feed new samples to the filter (nothing without a filter).

        Args:
            received: ``(n, 3)`` latest poses as received [m, m, rad].
            t_obs: ``(n,)`` their observation times [s] (stamps, or receipt times without
                synchronized clocks).
            fresh: ``(n,)`` which rows are new samples since the last call (only those are
                fused); default all. Rows with a non-finite pose or time are never fused.

        Raises:
            ControlError: a shape is wrong.

        """
        if self.filter is None:
            return
        p = np.asarray(received, dtype=float)
        tt = np.asarray(t_obs, dtype=float)
        new = np.ones(self.n, dtype=bool) if fresh is None else np.asarray(fresh, dtype=bool)
        if p.shape != (self.n, 3) or tt.shape != (self.n,) or new.shape != (self.n,):
            raise ControlError(
                f"pipeline: poses {p.shape}, t_obs {tt.shape}, fresh {new.shape} do not match "
                f"{self.n} robots"
            )
        for i in np.flatnonzero(new):
            if np.all(np.isfinite(p[i])) and math.isfinite(float(tt[i])):
                self.filter.update(int(i), p[i], float(tt[i]))

    def predict(
        self, received: Array, t_obs: Array, now: float
    ) -> tuple[Prediction, Array | None]:
        """Return the prediction at tick time ``now`` [s] and the filtered poses (None unfiltered).

        Without a filter the prediction starts from ``received`` at ``t_obs`` (see
        :meth:`fuse`); with one, from the filter's estimates (``received`` is not used).

        Raises:
            ControlError: a shape is wrong or a value is not finite (e.g. a robot without a
                pose, or one the filter has never seen).

        """
        if self.filter is None:
            return self.predictor.predict(received, t_obs, now), None
        est = self.filter.estimate()
        return self.predictor.predict(est.poses, est.times, now, observed=False), est.poses

    def step(
        self,
        received: Array,
        t_obs: Array,
        now: float,
        fresh: Sequence[bool] | BoolArray | None = None,
    ) -> tuple[Prediction, Array | None]:
        """:meth:`fuse` then :meth:`predict`: one tick's pipeline."""
        self.fuse(received, t_obs, fresh)
        return self.predict(received, t_obs, now)

    def sent(self, t_publish: float, u: Array) -> None:
        """Record the command ``u`` ``(n, 2)`` [m/s, rad/s] published at ``t_publish`` [s]."""
        self.predictor.record_published(t_publish, u)
