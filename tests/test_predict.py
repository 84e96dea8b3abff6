"""Tests of fleetd.control.predict: command history and latency-compensating state predictor."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, parse_config
from fleetd.control.predict import MAX_ENTRIES, CommandHistory, StatePredictor
from fleetd.errors import ConfigError, ControlError
from fleetd.kinematics import integrate_unicycle, wrap_angle

DT = 0.02  # tick at 50 Hz [s]
T0 = 1000.0  # an arbitrary clock origin [s]


def make_config(**over: Any) -> FleetConfig:
    """Build a four-robot square fleet at 50 Hz with top-level overrides."""
    data: dict[str, Any] = {
        "rate_hz": 50,
        "robots": [{"id": f"r{i + 1}"} for i in range(4)],
        "formation": {"shape": [[1, 1], [1, -1], [-1, -1], [-1, 1]]},
    }
    data.update(over)
    return parse_config(data)


class TruthFleet:
    """Ideal unicycles under piecewise-constant commands, integrated segment by segment."""

    def __init__(self, poses0: np.ndarray, t0: float) -> None:
        n = len(poses0)
        # Checkpoints: the poses at the start of each constant piece, and that piece's command.
        self.times = [t0]
        self.poses = [np.array(poses0, dtype=float)]
        self.us = [np.zeros((n, 2))]

    def apply(self, t_eff: float, u: np.ndarray) -> None:
        assert t_eff > self.times[-1]
        self.poses.append(integrate_unicycle(self.poses[-1], self.us[-1], t_eff - self.times[-1]))
        self.times.append(t_eff)
        self.us.append(np.array(u, dtype=float))

    def pose_at(self, t: float) -> np.ndarray:
        """Poses at ``t`` (at rest before the first time, the newest command held beyond)."""
        k = max((j for j, tj in enumerate(self.times) if tj <= t), default=0)
        return integrate_unicycle(self.poses[k], self.us[k], max(0.0, t - self.times[k]))


def controller(poses: np.ndarray, t: float) -> np.ndarray:
    """Drive forward, steering towards a moving point (a smooth law standing in for the HQP)."""
    goal = np.array([5.0 + math.cos(0.3 * t), 2.0 + math.sin(0.3 * t)])
    d = goal[None, :] - poses[:, :2]
    bearing = np.arctan2(d[:, 1], d[:, 0])
    om = 1.5 * wrap_angle(bearing - poses[:, 2])
    v = 0.4 + 0.2 * np.tanh(np.linalg.norm(d, axis=1))
    return np.stack([v, np.clip(om, -1.5, 1.5)], axis=1)


START = np.array([[1.3, 1.0, 0.1], [1.3, -1.0, -0.2], [-0.7, -1.0, 0.3], [-0.7, 1.0, 3.0]])


def closed_loop(ages: list[float], cmd_latency: float, ticks: int = 150) -> list[float]:
    """Run the predictor in a closed loop; return the per-tick errors of the two checks [m, rad]."""
    cfg = make_config(timing={"cmd_latency_ms": cmd_latency * 1e3})
    pred = StatePredictor(cfg)
    truth = TruthFleet(START, T0)
    errors: list[float] = []
    ages_a = np.asarray(ages)
    for k in range(1, ticks):
        now = T0 + k * DT
        pose_times = now - ages_a
        measured = np.array([truth.pose_at(pose_times[i])[i] for i in range(4)])
        out = pred.predict(measured, pose_times, now)
        t_eff = now + cmd_latency
        # 1. rolled to the effective time of the next command: the true pose there.
        at_eff = pred.history.roll(measured, pose_times, t_eff)
        true_eff = truth.pose_at(t_eff)
        # 2. the prediction (half a tick further, newest command held): the true pose there if
        #    the robots got no new command.
        true_target = truth.pose_at(t_eff + 0.5 * DT)
        for got, want in ((at_eff, true_eff), (out.poses, true_target)):
            e = np.abs(got - want)
            e[:, 2] = np.abs(wrap_angle(got[:, 2] - want[:, 2]))
            errors.append(float(e.max()))
        np.testing.assert_allclose(out.horizon, now + cmd_latency + 0.5 * DT - pose_times)
        u = controller(out.poses, now)
        pred.record_published(now, u)
        truth.apply(t_eff, u)
    return errors


@pytest.mark.parametrize(
    ("ages", "cmd_latency"),
    [
        ([0.06] * 4, 0.0),
        ([0.1] * 4, 0.02),
        ([0.06, 0.0613, 0.1, 0.0871], 0.02),
        ([0.0, 0.005, 0.013, 0.019], 0.0),
    ],
)
def test_latency_rolls_to_true_pose(ages: list[float], cmd_latency: float) -> None:
    """Latency mode on a closed loop with old poses and late commands gives the true pose."""
    errors = closed_loop(ages, cmd_latency)
    assert max(errors) < 1e-9


def test_none_is_bit_exact() -> None:
    """Mode none returns the poses exactly as given (no wrap, a copy), horizon 0."""
    pred = StatePredictor(make_config(prediction="none"))
    pred.record_command(T0, np.ones((4, 2)))
    poses = START.copy()
    poses[3, 2] = 4.0  # not wrapped on purpose
    out = pred.predict(poses, np.full(4, T0 - 0.1), T0 + 0.2)
    assert out.poses.tobytes() == poses.tobytes()
    assert out.poses is not poses
    assert np.all(out.horizon == 0.0)
    assert out.mode == "none"
    out.poses[0, 0] = 99.0
    assert poses[0, 0] == START[0, 0]


def test_step_is_half_tick_with_newest_command() -> None:
    """Mode step rolls each pose half a tick with the newest command, whatever its age."""
    pred = StatePredictor(make_config(prediction="step", timing={"cmd_latency_ms": 40}))
    u_old, u_new = np.full((4, 2), 0.1), np.array([[0.5, 0.2], [0.4, -0.3], [0.0, 1.0], [1.0, 0]])
    pred.record_command(T0, u_old)
    pred.record_command(T0 + DT, u_new)
    out = pred.predict(START, np.full(4, T0 - 5.0), T0 + DT)
    np.testing.assert_allclose(out.poses, integrate_unicycle(START, u_new, DT / 2), atol=1e-15)
    np.testing.assert_allclose(out.horizon, DT / 2)
    assert out.target_time == pytest.approx(T0 + 1.5 * DT)


def test_step_equals_latency_without_latency() -> None:
    """With fresh poses and no command latency, step and latency predict the same poses."""
    step = StatePredictor(make_config(prediction="step"))
    lat = StatePredictor(make_config(prediction="latency"))
    rng = np.random.default_rng(1)
    for k in range(5):
        u = rng.normal(size=(4, 2))
        step.record_published(T0 + k * DT, u)
        lat.record_published(T0 + k * DT, u)
    now = T0 + 5 * DT
    a = step.predict(START, np.full(4, now), now)
    b = lat.predict(START, np.full(4, now), now)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-14)
    np.testing.assert_allclose(a.horizon, b.horizon)


def test_horizon_values_and_clamping() -> None:
    """Horizon = age + command latency + half a tick; negative -> 0, too old -> the cap."""
    pred = StatePredictor(make_config(timing={"cmd_latency_ms": 20, "max_horizon_ms": 300}))
    u = np.array([[0.5, 0.3]] * 4)
    for k in range(-40, 1):
        pred.record_published(T0 + k * DT, u)
    now = T0
    target = now + 0.02 + 0.01
    times = np.array([now - 0.06, now + 0.2, now - 2.0, now - 0.1])
    out = pred.predict(START, times, now)
    np.testing.assert_allclose(out.horizon, [0.09, 0.0, 0.3, 0.13], atol=1e-12)
    assert out.clamped.tolist() == [False, True, True, False]
    assert out.target_time == pytest.approx(target)
    np.testing.assert_array_equal(out.poses[1], START[1])  # future pose used as given
    capped = pred.history.roll(START[2:3], np.array([target - 0.3]), target, rows=[2])
    np.testing.assert_allclose(out.poses[2], capped[0], atol=1e-15)
    # Every robot moved by its own horizon along the constant command.
    for i in (0, 3):
        want = integrate_unicycle(START[i : i + 1], u[:1], float(out.horizon[i]))
        np.testing.assert_allclose(out.poses[i], want[0], atol=1e-12)


def test_unsynced_clocks_use_receipt_plus_latency() -> None:
    """Without synced clocks the pose age is the receipt age plus pose_latency_ms."""
    cfg = make_config(timing={"clocks_synced": False, "pose_latency_ms": 45, "cmd_latency_ms": 10})
    pred = StatePredictor(cfg)
    receipt = np.array([T0 - 0.01, T0 - 0.02, T0, T0 - 0.005])
    out = pred.predict(START, receipt, T0)
    np.testing.assert_allclose(out.horizon, (T0 - receipt) + 0.045 + 0.01 + 0.01, atol=1e-12)
    pre = pred.predict(START, pred.pose_times(receipt), T0, observed=False)
    np.testing.assert_allclose(pre.horizon, out.horizon, atol=1e-12)
    synced = StatePredictor(make_config(timing={"pose_latency_ms": 45, "cmd_latency_ms": 10}))
    np.testing.assert_allclose(
        synced.predict(START, receipt, T0).horizon, (T0 - receipt) + 0.02, atol=1e-12
    )


def test_roll_matches_circle_in_closed_form() -> None:
    """Rolling over many equal commands gives the analytic circular arc."""
    hist = CommandHistory(1, span=10.0)
    v, om = 0.7, 0.9
    for k in range(20):
        hist.record(T0 + 0.013 * k, [[v, om]])
    x0, y0, th0 = 0.3, -0.2, 2.9
    t_from, t_to = T0 - 0.05, T0 + 0.4
    got = hist.roll(np.array([[x0, y0, th0]]), np.array([t_from]), t_to)[0]
    t = t_to - T0  # at rest before the first command
    th = th0 + om * t
    want = [
        x0 + v / om * (math.sin(th) - math.sin(th0)),
        y0 - v / om * (math.cos(th) - math.cos(th0)),
    ]
    np.testing.assert_allclose(got[:2], want, atol=1e-12)
    assert float(wrap_angle(got[2] - th)) == pytest.approx(0.0, abs=1e-12)


def test_history_out_of_order_and_replace() -> None:
    """Out-of-order records are sorted; a record at an existing time replaces it."""
    a, b = CommandHistory(2, 5.0), CommandHistory(2, 5.0)
    cmds = [(T0 + 0.02 * k, np.full((2, 2), 0.1 * k)) for k in range(6)]
    for t, u in cmds:
        a.record(t, u)
    for t, u in reversed(cmds):
        b.record(t, u)
    b.record(T0 + 0.04, np.full((2, 2), 9.0))
    b.record(T0 + 0.04, cmds[2][1])
    assert len(a) == len(b) == 6
    for t in (T0 - 1, T0, T0 + 0.03, T0 + 0.05, T0 + 1):
        np.testing.assert_array_equal(a.command_at(t), b.command_at(t))
    np.testing.assert_array_equal(a.command_at(T0 - 1), np.zeros((2, 2)))
    np.testing.assert_array_equal(a.newest(), cmds[-1][1])


def test_history_is_bounded_and_exact_within_span() -> None:
    """Old entries are dropped, but queries within the span stay exact; the length is capped."""
    full, short = CommandHistory(1, 1e9), CommandHistory(1, 0.5)
    rng = np.random.default_rng(2)
    for k in range(200):
        u = rng.normal(size=(1, 2))
        full.record(T0 + DT * k, u)
        short.record(T0 + DT * k, u)
    assert len(short) <= 0.5 / DT + 2
    newest = T0 + DT * 199
    p0, t0 = np.array([[0.0, 0.0, 0.0]]), np.array([newest - 0.5])
    np.testing.assert_array_equal(
        short.roll(p0, t0, newest + 0.01), full.roll(p0, t0, newest + 0.01)
    )
    big = CommandHistory(1, 1e9)
    for k in range(MAX_ENTRIES + 10):
        big.record(float(k), [[0.0, 0.0]])
    assert len(big) == MAX_ENTRIES


@pytest.mark.parametrize(
    ("t", "u"),
    [
        (math.nan, np.zeros((4, 2))),
        (T0, np.zeros((3, 2))),
        (T0, np.full((4, 2), math.inf)),
        (T0, [[0.0, math.nan]] * 4),
    ],
)
def test_bad_command_rejected_unchanged(t: float, u: Any) -> None:
    """A bad command raises ControlError and leaves the history as it was."""
    pred = StatePredictor(make_config())
    pred.record_command(T0 - 1.0, np.ones((4, 2)))
    with pytest.raises(ControlError):
        pred.record_command(t, u)
    assert len(pred.history) == 1


@pytest.mark.parametrize(
    ("poses", "times", "now"),
    [
        (START[:3], np.full(4, T0), T0),
        (np.where(np.eye(4, 3) > 0, math.nan, START), np.full(4, T0), T0),
        (START, np.full(3, T0), T0),
        (START, np.array([T0, T0, math.inf, T0]), T0),
        (START, np.full(4, T0), math.nan),
    ],
)
@pytest.mark.parametrize("mode", ["none", "step", "latency"])
def test_bad_predict_input(mode: str, poses: Any, times: Any, now: float) -> None:
    """Bad poses, times or now raise ControlError in every mode."""
    pred = StatePredictor(make_config(prediction=mode))
    with pytest.raises(ControlError):
        pred.predict(poses, times, now)


def test_max_horizon_shorter_than_lead_is_config_error() -> None:
    """A cap below command latency + half a tick is refused with the field named."""
    with pytest.raises(ConfigError) as exc:
        StatePredictor(make_config(timing={"cmd_latency_ms": 100, "max_horizon_ms": 50}))
    assert exc.value.errors[0][0] == "timing.max_horizon_ms"


def _roll_numpy(h: CommandHistory, poses: np.ndarray, t_from: np.ndarray, t_to: float) -> Any:
    """The roll as arrays, segment by segment (the reference of the scalar loops)."""
    p = np.array(poses, dtype=float)
    idx = np.arange(h.n)
    for a, b, u in h.segments(float(t_from.min()), t_to):
        dt = b - np.maximum(a, t_from)
        moving = dt > 0.0
        if moving.any():
            p[moving] = integrate_unicycle(p[moving], u[idx[moving]], dt[moving])
    return p


def test_roll_gives_the_array_integration_bit_for_bit() -> None:
    """The scalar roll equals integrating the segments with integrate_unicycle, to the bit."""
    rng = np.random.default_rng(8)
    for _ in range(200):
        h = CommandHistory(4, 1.0)
        for k in range(int(rng.integers(0, 8))):
            h.record(T0 + k * DT + rng.uniform(0, DT / 2), rng.uniform(-2, 2, (4, 2)))
        poses = np.column_stack([rng.uniform(-5, 5, (4, 2)), rng.uniform(-3.1, 3.1, 4)])
        t_from = T0 + rng.uniform(-0.05, 0.2, 4)
        t_to = T0 + rng.uniform(0.0, 0.25)
        got = h.roll(poses, t_from, t_to)
        assert got.tobytes() == _roll_numpy(h, poses, t_from, t_to).tobytes()


@pytest.mark.parametrize("synced", [True, False])
def test_latency_prediction_gives_the_array_computation_bit_for_bit(synced: bool) -> None:
    """Horizons clamped at both ends, receipt times or stamps: the arrays' results, to the bit."""
    timing = {"cmd_latency_ms": 30.0, "max_horizon_ms": 150.0, "clocks_synced": synced,
              "pose_latency_ms": 12.0}
    pred = StatePredictor(make_config(prediction="latency", timing=timing))
    rng = np.random.default_rng(3 if synced else 4)
    for k in range(60):
        pred.record_published(T0 + k * DT, rng.uniform(-1.5, 1.5, (4, 2)))
    for _ in range(100):
        now = T0 + rng.uniform(0.5, 1.2)
        times = now - rng.uniform(-0.05, 0.4, 4)  # a future stamp, fresh ones, capped ones
        poses = np.column_stack([rng.uniform(-5, 5, (4, 2)), rng.uniform(-3.1, 3.1, 4)])
        got = pred.predict(poses, times, now)
        target = pred.target_time(now)
        tp = pred.pose_times(times)
        raw = target - tp
        horizon = np.clip(raw, 0.0, pred.max_horizon)
        clamped = horizon != raw
        start = np.where(clamped, target - horizon, tp)
        assert got.horizon.tobytes() == horizon.tobytes()
        assert got.clamped.tolist() == clamped.tolist() and got.target_time == target
        assert got.poses.tobytes() == _roll_numpy(pred.history, poses, start, target).tobytes()
