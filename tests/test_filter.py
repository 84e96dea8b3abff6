"""Tests of fleetd.control.filter: the per-robot unicycle EKF on noisy poses."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, parse_config
from fleetd.control.filter import PoseFilter
from fleetd.control.predict import StatePredictor
from fleetd.errors import ControlError
from fleetd.kinematics import integrate_unicycle, wrap_angle

DT = 0.02  # [s]
T0 = 500.0  # [s]


def make_config(**over: Any) -> FleetConfig:
    """Build a two-robot fleet at 50 Hz with top-level overrides."""
    data: dict[str, Any] = {
        "rate_hz": 50,
        "robots": [{"id": "a"}, {"id": "b"}],
        "formation": {"shape": [[0, 0], [1, 0]]},
    }
    data.update(over)
    return parse_config(data)


def command(t: float) -> np.ndarray:
    """Return a curvy drive for one robot, ``(1, 2)`` [m/s, rad/s]."""
    return np.array([[0.5 + 0.1 * math.sin(0.5 * t), 0.4 * math.sin(0.2 * t)]])


def pose_error(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Error with the heading wrapped, ``(3,)``."""
    e = np.asarray(est, dtype=float) - true
    e[2] = float(wrap_angle(e[2]))
    return e


def run_noisy(
    seed: int,
    steps: int,
    cfg: FleetConfig,
    process_noise: bool = False,
    outliers: dict[int, float] | None = None,
) -> dict[str, Any]:
    """One robot driven by known commands, measured with the config's noise every tick."""
    rng = np.random.default_rng(seed)
    filt = PoseFilter(cfg, n=1)
    x = np.array([[0.0, 0.0, 0.3]])
    sp, sh = cfg.filter.position_sigma, math.radians(cfg.filter.heading_sigma_deg)
    raw, fil, nees, used = [], [], [], []
    for k in range(steps):
        t = T0 + k * DT
        z = x[0] + rng.normal(0.0, [sp, sp, sh])
        if outliers and k in outliers:
            z[:2] += outliers[k]
        used.append(filt.update(0, z, t))
        est = filt.estimate()
        e = pose_error(est.poses[0], x[0])
        raw.append(float(np.hypot(*(z[:2] - x[0, :2]))))
        fil.append(float(np.hypot(e[0], e[1])))
        nees.append(float(e @ np.linalg.solve(est.covariance[0], e)))
        u = command(t)
        u_true = u + rng.normal(0.0, 1.0, (1, 2)) * np.sqrt(filt.q / DT) if process_noise else u
        x = integrate_unicycle(x, u_true, DT)
        filt.predict(u, DT)
    return {"raw": raw, "fil": fil, "nees": nees, "used": used, "filter": filt}


def rms(a: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def test_first_sample_initialises() -> None:
    """A robot's first sample becomes its estimate, with the measurement covariance."""
    filt = PoseFilter(make_config())
    assert not filt.estimate().initialised.any()
    assert filt.update(1, [1.0, 2.0, 7.0], T0)
    est = filt.estimate()
    assert est.initialised.tolist() == [False, True]
    np.testing.assert_allclose(est.poses[1], [1.0, 2.0, float(wrap_angle(7.0))])
    assert est.times[1] == T0
    np.testing.assert_allclose(est.covariance[1], filt.r)
    assert np.isnan(est.poses[0]).all()
    assert filt.stats().accepted.tolist() == [0, 1]


def test_reduces_position_error_on_moving_robot() -> None:
    """With 0.034 m noise the filtered position error is well below the raw one."""
    out = run_noisy(0, 1000, make_config())
    raw, fil = rms(out["raw"][50:]), rms(out["fil"][50:])
    assert raw > 0.04  # sqrt(2) * 0.034 m expected
    assert fil < 0.5 * raw
    assert all(out["used"])


def test_consistent_nees() -> None:
    """When the truth has the modelled noise, the mean NEES is near 3 (the state dimension)."""
    cfg = make_config()
    nees = [np.mean(run_noisy(s, 200, cfg, process_noise=True)["nees"][20:]) for s in range(40)]
    assert 2.6 < float(np.mean(nees)) < 3.4


def test_outliers_gated_and_counted() -> None:
    """Samples 2 m off are dropped and counted; the estimate is unaffected by them."""
    jumps = {300: 2.0, 301: -2.0, 550: 1.5, 800: 3.0}
    cfg = make_config()
    clean = run_noisy(3, 900, cfg)
    dirty = run_noisy(3, 900, cfg, outliers=jumps)
    dropped = [k for k, u in enumerate(dirty["used"]) if not u]
    assert set(jumps) <= set(dropped)
    # The 99.9 % gate also drops about 0.1 % of the genuine samples.
    assert len(dropped) - len(jumps) <= 0.005 * len(dirty["used"])
    stats = dirty["filter"].stats()
    assert stats.rejected.tolist() == [len(dropped)]
    assert stats.resets.tolist() == [0]
    assert max(dirty["fil"][50:]) < 0.06  # never pulled towards a 1.5-3 m jump
    assert rms(dirty["fil"][50:]) < 1.2 * rms(clean["fil"][50:])


def test_run_of_outliers_resets() -> None:
    """A robot that really moved (every sample far off) is re-initialised after the set run."""
    cfg = make_config(filter={"reset_after_rejections": 4})
    filt = PoseFilter(cfg)
    for k in range(20):
        assert filt.update(0, [0.0, 0.0, 0.0], T0 + k * DT)
    results = [filt.update(0, [3.0, 0.0, 0.0], T0 + (20 + k) * DT) for k in range(6)]
    assert results == [False, False, False, True, True, True]
    st = filt.stats()
    assert st.rejected.tolist()[0] == 4 and st.resets.tolist()[0] == 1  # 4th gated -> reset
    assert st.rejected_in_row.tolist()[0] == 0
    assert abs(filt.estimate().poses[0, 0] - 3.0) < 1e-9


def test_large_gap_resets_moderate_gap_updates() -> None:
    """A gap beyond reset_after_ms re-initialises; a shorter one propagates and still updates."""
    filt = PoseFilter(make_config(filter={"reset_after_ms": 1000}))
    u = np.array([[0.5, 0.2], [0.5, 0.2]])
    x = np.zeros((2, 3))
    for k in range(50):
        filt.update(0, x[0], T0 + k * DT)
        filt.update(1, x[1], T0 + k * DT)
        x = integrate_unicycle(x, u, DT)
        filt.predict(u, DT)
    # Robot 0: 0.8 s without samples, the held input moves it on; robot 1: 3 s.
    tr0 = float(np.trace(filt.estimate().covariance[0]))
    x8 = integrate_unicycle(x, u, 0.8)
    assert filt.update(0, x8[0], T0 + 50 * DT + 0.8)
    x3 = integrate_unicycle(x, u, 3.0) + np.array([0.0, 0.3, 0.0])
    assert filt.update(1, x3[1], T0 + 50 * DT + 3.0)
    est, st = filt.estimate(), filt.stats()
    assert st.resets.tolist() == [0, 1]
    np.testing.assert_allclose(est.poses[0], x8[0], atol=1e-6)
    np.testing.assert_allclose(est.poses[1], x3[1])
    assert float(np.trace(est.covariance[1])) == pytest.approx(float(np.trace(filt.r)))
    assert tr0 < float(np.trace(filt.r))


def test_stale_sample_dropped() -> None:
    """A sample older than the estimate is dropped, counted, and changes nothing."""
    filt = PoseFilter(make_config())
    filt.update(0, [1.0, 1.0, 0.0], T0)
    filt.update(0, [1.0, 1.0, 0.0], T0 + 0.1)
    before = filt.estimate()
    assert not filt.update(0, [5.0, 5.0, 1.0], T0 + 0.05)
    after = filt.estimate()
    np.testing.assert_array_equal(after.poses, before.poses)
    np.testing.assert_array_equal(after.covariance, before.covariance)
    assert filt.stats().stale.tolist() == [1, 0]


def test_heading_wraps_through_pi() -> None:
    """Turning through +-pi keeps the heading error small and rejects nothing."""
    cfg = make_config()
    rng = np.random.default_rng(5)
    filt = PoseFilter(cfg, n=1)
    x = np.array([[0.0, 0.0, 2.5]])
    u = np.array([[0.3, 1.0]])
    sh = math.radians(cfg.filter.heading_sigma_deg)
    worst = 0.0
    for k in range(400):  # 8 rad of turning: crosses the wrap point more than once
        z = x[0] + rng.normal(0.0, [0.034, 0.034, sh])
        z[2] = float(wrap_angle(z[2]))
        assert filt.update(0, z, T0 + k * DT)
        e = pose_error(filt.estimate().poses[0], x[0])
        worst = max(worst, abs(e[2]))
        x = integrate_unicycle(x, u, DT)
        filt.predict(u, DT)
    assert worst < 3 * sh
    assert -math.pi < filt.estimate().poses[0, 2] <= math.pi


def test_noise_free_with_history_is_exact() -> None:
    """Driven by the predictor's history, noise-free old poses give the exact pose; rolled on."""
    cfg = make_config(timing={"cmd_latency_ms": 20}, filter={"enabled": True})
    pred = StatePredictor(cfg)
    filt = PoseFilter(cfg, history=pred.history)
    # Truth: commands take effect 20 ms after publication; poses arrive 60 and 100 ms old.
    x_at = {T0: np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5]])}
    cmds: list[tuple[float, np.ndarray]] = []

    def truth(t: float) -> np.ndarray:
        p, t0, u = x_at[T0], T0, np.zeros((2, 2))
        for te, ue in cmds:
            if te >= t:
                break
            p, t0, u = integrate_unicycle(p, u, te - t0), te, ue
        return integrate_unicycle(p, u, t - t0) if t > t0 else p

    ages = np.array([0.06, 0.1])
    worst = 0.0
    for k in range(1, 120):
        now = T0 + k * DT
        for i in range(2):
            t_pose = now - ages[i]
            if t_pose >= T0:
                filt.update(i, truth(t_pose)[i], t_pose)
        est = filt.estimate()
        if est.initialised.all():
            out = pred.predict(est.poses, est.times, now, observed=False)
            want = truth(now + 0.02 + 0.01)
            worst = max(worst, float(np.abs(out.poses - want).max()))
            np.testing.assert_allclose(out.horizon, ages + 0.03, atol=1e-9)
        u = np.array([[0.5, 0.3 * math.sin(0.1 * k)], [0.4, -0.2]])
        cmds.append((pred.record_published(now, u), u))
    assert worst < 1e-9


def test_unsynced_clocks_shift_times() -> None:
    """With unsynced clocks a receipt time becomes receipt - pose_latency_ms on the estimate."""
    cfg = make_config(timing={"clocks_synced": False, "pose_latency_ms": 80})
    filt = PoseFilter(cfg)
    filt.update(0, [0.0, 0.0, 0.0], T0)
    assert filt.estimate().times[0] == pytest.approx(T0 - 0.08)


@pytest.mark.parametrize(
    ("i", "pose", "t"),
    [
        (2, [0.0, 0.0, 0.0], T0),
        (-1, [0.0, 0.0, 0.0], T0),
        (True, [0.0, 0.0, 0.0], T0),
        (0, [0.0, 0.0], T0),
        (0, [0.0, math.nan, 0.0], T0),
        (0, [0.0, 0.0, 0.0], math.inf),
    ],
)
def test_bad_update_rejected(i: Any, pose: Any, t: float) -> None:
    """A bad index, pose or time raises ControlError and changes nothing."""
    filt = PoseFilter(make_config())
    filt.update(0, [1.0, 1.0, 0.0], T0 - 1.0)
    before = filt.estimate()
    with pytest.raises(ControlError):
        filt.update(i, pose, t)
    np.testing.assert_array_equal(filt.estimate().poses, before.poses)
    assert filt.stats().accepted.tolist() == [1, 0]


@pytest.mark.parametrize(
    ("u", "dt"), [(np.zeros((3, 2)), DT), (np.zeros((2, 2)), -0.1), (np.full((2, 2), math.nan), DT)]
)
def test_bad_predict_rejected(u: Any, dt: float) -> None:
    """A bad input or a negative dt raises ControlError and changes nothing."""
    filt = PoseFilter(make_config())
    filt.update(0, [1.0, 1.0, 0.0], T0)
    before = filt.estimate()
    with pytest.raises(ControlError):
        filt.predict(u, dt)
    np.testing.assert_array_equal(filt.estimate().covariance, before.covariance)
    assert filt.estimate().times[0] == T0


def test_history_size_mismatch() -> None:
    """A history for another number of robots is refused."""
    pred = StatePredictor(make_config())
    with pytest.raises(ControlError):
        PoseFilter(make_config(), n=3, history=pred.history)
