"""The daemon's side of latency compensation (issue 8): pose times, the filter, the prediction.

Each tick the new poses go to the localization filter (``filter.enabled``), and the controller is
called with the poses the :class:`~fleetd.control.filter.PosePipeline` predicts for the time the
next command acts, from the pose stamps ``t`` (or, with ``timing.clocks_synced: false``, the
receipt times minus ``timing.pose_latency_ms``) and the daemon's own command history: every
command it publishes, zeros on HOLD and STOP included, is recorded (:meth:`TickPrediction.sent`).
All these times are on the wall clock, the clock of the pose stamps. The telemetry line carries
``prediction`` (the mode), ``horizon`` (per robot [s]), ``predicted`` (the poses the controller
was given) and ``target_time`` (the wall-clock time they are predicted for [s]), null on ticks
without a control step, and ``filtered`` (the filter's estimates) with the filter
(:meth:`TickPrediction.fields`).

The command history is written by whoever publishes commands (the loop, and the e-stop's
callback), so the pipeline is used under :attr:`TickPrediction.lock`.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from fleetd.config import FleetConfig
from fleetd.control.filter import PosePipeline
from fleetd.runtime.inputs import Snapshot


class TickPrediction:
    """The filter and state predictor around one tick's poses.

    Args:
        config: the fleet config (``prediction``, ``filter``, ``timing``).
    """

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.n = len(config.robots)
        self.pipeline = PosePipeline(config)
        self.lock = threading.Lock()
        """Guards the pipeline's command history (taken after the publisher's lock)."""
        self._fused: list[tuple[int, float] | None] = [None] * self.n  # (seq, t) fused last
        self.view: dict[str, Any] = {}
        """The status's ``prediction`` object, as of the last :meth:`fields`."""

    def observation_times(self, snap: Snapshot, wall_now: float) -> np.ndarray:
        """Observation times ``(n,)`` of the snapshot's poses on the wall clock [s].

        The stamps ``t`` with ``timing.clocks_synced``; else the receipt times (the pipeline
        then subtracts ``timing.pose_latency_ms``). NaN for robots without a pose.
        """
        if self.config.timing.clocks_synced:
            return np.asarray(snap.pose_t, dtype=float).copy()
        at_rx = self.config.timing.pose_latency_ms * 1e-3  # the inputs' age at receipt [s]
        return wall_now - (np.asarray(snap.pose_age, dtype=float) - at_rx)

    def fuse(self, snap: Snapshot, t_obs: np.ndarray) -> None:
        """Feed the poses that are new since the last tick to the filter (every tick)."""
        if self.pipeline.filter is None:
            return
        fresh = [False] * self.n
        for i, seq in enumerate(snap.pose_seq):
            key = None if seq is None else (int(seq), float(snap.pose_t[i]))
            if key is not None and key != self._fused[i]:
                fresh[i] = True
                self._fused[i] = key
        if any(fresh):
            with self.lock:  # the filter reads the command history
                self.pipeline.fuse(snap.poses, t_obs, fresh)

    def predict(
        self, poses: np.ndarray, t_obs: np.ndarray, wall_now: float
    ) -> tuple[Any, np.ndarray | None]:
        """``(prediction, filtered)``: the poses for the controller, and the filter's estimates.

        Raises:
            FleetError: a pose or time is not usable (the tick holds).
        """
        with self.lock:
            return self.pipeline.predict(poses, t_obs, wall_now)

    def sent(self, t: float, u: np.ndarray) -> None:
        """Record a published command ``u`` ``(n, 2)`` at wall time ``t`` [s] (zeros included)."""
        with self.lock:
            self.pipeline.sent(t, u)

    def fields(self, pred: Any, filtered: np.ndarray | None) -> dict[str, Any]:
        """The telemetry fields of the tick's prediction (null on ticks without a step)."""
        out: dict[str, Any] = {
            "prediction": self.pipeline.mode,
            "horizon": None if pred is None else pred.horizon,
            "predicted": None if pred is None else pred.poses,
            "target_time": None if pred is None else pred.target_time,
        }
        if self.pipeline.filter is not None:
            out["filtered"] = filtered
        self.view = {
            "mode": self.pipeline.mode,
            "cmd_latency_ms": self.config.timing.cmd_latency_ms,
            "clocks_synced": self.config.timing.clocks_synced,
            "horizon_ms": None if pred is None else [float(h) * 1e3 for h in pred.horizon],
            "filter": None
            if self.pipeline.filter is None
            else self.pipeline.filter.stats().as_dict(),
        }
        return out


__all__ = ["TickPrediction"]
