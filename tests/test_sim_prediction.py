"""The simulator with latency compensation and filtering (issue 8): exactness, wiring, targets."""

from __future__ import annotations

import functools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd import kinematics as kin
from fleetd.config import FleetConfig, load_config
from fleetd.control import Controller
from fleetd.errors import ConfigError
from fleetd.runtime.record import read_record
from fleetd.sim import FleetPlant, SimResult, override_config, sim_config, simulate
from tools.prediction_report import random_fleet

ROOT = Path(__file__).resolve().parents[1]
SQUARE4 = ROOT / "config" / "square4.yaml"
PENTAGON6 = ROOT / "config" / "pentagon6.yaml"
EXPERIMENT_GOAL = (12.0, -4.0, math.radians(90))
SIM2_GOAL = (19.0, -1.0, math.radians(-90))

TARGETS: dict[str, tuple[dict[str, Any], float]] = {
    "ideal": ({}, 0.5e-3),
    "latency 60": ({"latency_ms": 60.0}, 1e-3),
    "latency 100, cmd 20": ({"latency_ms": 100.0, "cmd_latency_ms": 20.0}, 2e-3),
    "latency 100, noise 0.034": ({"latency_ms": 100.0, "pose_noise": 0.034}, 20e-3),
}
"""Issue 8's targets: simulator arguments -> max true |d - d*| in S2 from 5 s after entry [m]."""


def reference_loop(cfg: FleetConfig, goal: Any, ticks: int, latency_ms: float,
                   cmd_latency_ms: float, pose_noise: float, seed: int) -> dict[str, Any]:
    """The paper's method without any predictor: old, noisy poses straight into the controller."""
    ctrl = Controller(cfg)
    rng = np.random.default_rng(seed)
    dt = 1.0 / cfg.rate_hz
    latency = latency_ms / 1000.0
    plant = FleetPlant(cfg.start_poses(), cmd_latency=cmd_latency_ms / 1000.0, memory=latency)
    poses, us = [], []
    for k in range(ticks):
        t = k * dt
        true = plant.poses
        meas = plant.pose_at(t - latency) if latency > 0 else true.copy()
        if pose_noise > 0:
            meas[:, :2] += rng.normal(0.0, pose_noise, size=(len(true), 2))
        res = ctrl.step(meas, goal=goal)
        poses.append(true.copy())
        us.append(np.asarray(res.u, dtype=float))
        plant.command(res.u)
        plant.advance(dt)
    return {"poses": np.array(poses), "u": np.array(us)}


def settled(r: SimResult) -> float:
    """Max true inter-distance error in S2 from 5 s after entering S2 [m] (NaN if never)."""
    return r.max_formation_error_s2_settled


# ------------------------------------------------------------------------------- exactness


@pytest.mark.parametrize(
    ("latency", "cmd_latency", "noise"), [(0.0, 0.0, 0.0), (60.0, 20.0, 0.01)]
)
def test_prediction_none_is_the_papers_method_bit_for_bit(tmp_path, latency, cmd_latency, noise):
    """prediction: none gives the commands and true poses of a loop without predictor, exactly."""
    rng = np.random.default_rng(3)
    cfg, goal = random_fleet(int(rng.integers(1000)), 5)
    ticks = 200
    rec = tmp_path / "none.jsonl"
    r = simulate(cfg, goal, duration=(ticks - 1) / cfg.rate_hz, prediction="none",
                 latency_ms=latency, cmd_latency_ms=cmd_latency, pose_noise=noise, seed=5,
                 record=rec)
    ref = reference_loop(cfg, goal, ticks, latency, cmd_latency, noise, seed=5)
    assert len(r.t) == ticks
    assert np.array_equal(r.u, ref["u"]) and np.array_equal(r.poses, ref["poses"])
    assert np.array_equal(r.predicted, r.measured) and not r.horizon.any()
    assert r.prediction == "none" and not r.filtered
    lines = read_record(rec).ticks
    assert not any(k in lines[0] for k in ("predicted", "horizon", "filtered"))
    assert np.array_equal(np.array([ln["u"] for ln in lines]), ref["u"])


def test_latency_prediction_reconstructs_the_true_state():
    """With old poses and late commands the controller is given the true state, rolled ahead.

    Poses 60 ms old, commands acting 20 ms late (one tick): the predicted pose at tick k is the
    true pose of tick k + 1 (when the new command acts) rolled half a tick with the newest known
    command, to rounding.
    """
    cfg = load_config(SQUARE4)
    r = simulate(cfg, EXPERIMENT_GOAL, duration=8.0, latency_ms=60.0, cmd_latency_ms=20.0)
    assert r.prediction == "latency" and r.cmd_latency_expected_ms == 20.0
    assert np.allclose(r.horizon[5:], 0.060 + 0.020 + 0.010, atol=1e-12)
    dt = 1.0 / cfg.rate_hz
    for k in range(5, len(r.t) - 1):
        expect = kin.integrate_unicycle(r.poses[k + 1], r.u[k - 1], dt / 2)
        got = r.predicted[k]
        assert np.allclose(got[:, :2], expect[:, :2], atol=1e-9), k
        assert np.allclose(kin.wrap_angle(got[:, 2] - expect[:, 2]), 0.0, atol=1e-9), k
    # What the controller received is still recorded: the poses of three ticks before.
    assert np.allclose(r.measured[3:], r.poses[:-3], atol=1e-9)


def test_unsynced_clocks_with_the_right_pose_latency_match_synced():
    """clocks_synced false + pose_latency_ms = the true age gives the synced run (to rounding)."""
    cfg = load_config(SQUARE4)
    a = simulate(cfg, EXPERIMENT_GOAL, duration=6.0, latency_ms=60.0)
    uns = override_config(cfg, ["timing.clocks_synced=false", "timing.pose_latency_ms=60"])
    b = simulate(uns, EXPERIMENT_GOAL, duration=6.0, latency_ms=60.0)
    assert np.allclose(a.u, b.u, atol=1e-8) and np.allclose(a.horizon, b.horizon, atol=1e-12)
    wrong = override_config(cfg, ["timing.clocks_synced=false", "timing.pose_latency_ms=0"])
    c = simulate(wrong, EXPERIMENT_GOAL, duration=6.0, latency_ms=60.0)
    assert np.allclose(c.horizon[5:], 0.010)  # assumes fresh poses: only half a tick


# ------------------------------------------------------------------------------- settings


def test_sim_config_resolves_latency_prediction_and_filter():
    """--cmd-latency sets the expected latency unless the config does; the filter's auto rule."""
    cfg = load_config(SQUARE4)
    c, f = sim_config(cfg, cmd_latency_ms=20.0)
    assert c.timing.cmd_latency_ms == 20.0 and c.prediction == "latency" and f is False
    set5 = override_config(cfg, ["timing.cmd_latency_ms=5"])
    assert sim_config(set5, cmd_latency_ms=20.0)[0].timing.cmd_latency_ms == 5.0
    # --set of another field keeps cmd_latency_ms "not set" (the sim still resolves it).
    other = override_config(cfg, ["stages.enter_s2=0.03", "timing.max_horizon_ms=400"])
    assert sim_config(other, cmd_latency_ms=20.0)[0].timing.cmd_latency_ms == 20.0
    assert sim_config(cfg, pose_noise=0.03)[1] is True
    assert sim_config(cfg, pose_noise=0.03, prediction="none")[1] is False
    assert sim_config(cfg, pose_noise=0.03, use_filter=False)[1] is False
    off = override_config(cfg, ["filter.enabled=false"])
    assert sim_config(off, pose_noise=0.03)[1] is False
    on = override_config(cfg, ["filter.enabled=true"])
    assert sim_config(on, prediction="none")[1] is True
    with pytest.raises(ConfigError, match="prediction"):
        sim_config(cfg, prediction="magic")
    short = override_config(cfg, ["timing.max_horizon_ms=15"])
    with pytest.raises(ConfigError, match="max_horizon_ms"):
        simulate(short, EXPERIMENT_GOAL, duration=1.0, cmd_latency_ms=20.0)


def test_record_carries_measured_predicted_horizon_and_filtered(tmp_path):
    """The record: true poses, received (measured), filtered and predicted poses, the horizon."""
    rec = tmp_path / "run.jsonl"
    cfg = load_config(SQUARE4)
    r = simulate(cfg, EXPERIMENT_GOAL, duration=3.0, latency_ms=100.0, pose_noise=0.034,
                 seed=2, record=rec)
    data = read_record(rec)
    assert data.header["sim"]["prediction"] == "latency" and data.header["sim"]["filter"] is True
    lines = data.ticks
    assert len(lines) == len(r.t)
    for key, arr in (("poses", r.poses), ("measured", r.measured), ("predicted", r.predicted),
                     ("horizon", r.horizon)):
        assert np.allclose([ln[key] for ln in lines], arr), key
    assert all(len(ln["filtered"]) == 4 for ln in lines)
    assert np.allclose(r.horizon[10:], 0.110)
    # The filtered poses are much nearer the truth than the received ones.
    k = np.arange(50, len(r.t))
    old = r.poses[k - 5, :, :2]  # the received poses are 100 ms = 5 ticks old
    raw = np.linalg.norm(r.measured[k, :, :2] - old, axis=2)
    fil = np.linalg.norm(np.array([lines[i]["filtered"] for i in k])[:, :, :2] - old, axis=2)
    assert float(np.sqrt((fil**2).mean())) < 0.5 * float(np.sqrt((raw**2).mean()))


def test_cli_prediction_and_filter_flags(tmp_path):
    """The CLI flags --prediction and --no-filter reach the run and its JSON summary."""
    proc = subprocess.run(
        [sys.executable, "-m", "fleetd", "sim", str(SQUARE4), "--goal", "12", "-4", "90",
         "--duration", "2", "--latency", "60", "--cmd-latency", "20", "--pose-noise", "0.01",
         "--prediction", "step", "--no-filter", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 3, proc.stderr  # timeout: 2 s is too short to arrive
    s = json.loads(proc.stdout)
    assert s["prediction"] == "step" and s["filter"] is False
    assert s["cmd_latency_expected_ms"] == 20.0 and s["horizon_ms_max"] == 10.0
    bad = subprocess.run(
        [sys.executable, "-m", "fleetd", "sim", str(SQUARE4), "--goal", "12", "-4", "90",
         "--prediction", "magic"], cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert bad.returncode == 2 and "prediction" in bad.stderr


# ------------------------------------------------------------------------------- targets


def check_target(cfg: FleetConfig, goal: Any, case: str, t_ref: float) -> SimResult:
    """Run one case of the targets table; check the settled error and the arrival time."""
    kw, target = TARGETS[case]
    r = simulate(cfg, goal, duration=90.0, **kw)
    assert r.arrived, f"{case}: {r.detail}"
    assert settled(r) <= target, f"{case}: {settled(r) * 1e3:.3f} mm > {target * 1e3:g} mm"
    assert r.t_arrive is not None and r.t_arrive <= 1.05 * t_ref, (case, r.t_arrive, t_ref)
    return r


@functools.cache
def paper_run(fleet: str) -> SimResult:
    """The paper's method (prediction: none) on ideal data, run once per module and fleet.

    ``"experiment"``: square4 to :data:`EXPERIMENT_GOAL`; ``"random"``: ``random_fleet(5, 8)``.
    The simulation is deterministic, so the four cases of a targets test share one reference
    run (the result is only read).
    """
    if fleet == "experiment":
        cfg, goal = load_config(SQUARE4), EXPERIMENT_GOAL
    else:
        cfg, goal = random_fleet(5, 8)
    return simulate(cfg, goal, duration=90.0, prediction="none")


@pytest.mark.parametrize("case", list(TARGETS))
def test_targets_on_the_experiment(case):
    """The experiment (square4 to 12, -4, 90 deg): each target held, arrival within 5 %.

    The reference time is the paper's method's (prediction: none) on ideal data, which is also
    the error the prediction must beat.
    """
    cfg = load_config(SQUARE4)
    paper = paper_run("experiment")
    assert paper.arrived and paper.t_arrive is not None
    r = check_target(cfg, EXPERIMENT_GOAL, case, paper.t_arrive)
    if case != "latency 100, noise 0.034":
        assert settled(r) < 0.2 * settled(paper)
    else:
        assert r.filtered and r.t_s2 is not None and r.t_s2 < 2 * (paper.t_s2 or 0.0)


@pytest.mark.parametrize("case", list(TARGETS))
def test_targets_on_a_random_fleet(case):
    """An 8-robot fleet not in the repo: each target held, arrival within 5 % of the paper's."""
    cfg, goal = random_fleet(5, 8)
    paper = paper_run("random")
    assert paper.arrived and paper.t_arrive is not None
    check_target(cfg, goal, case, paper.t_arrive)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(20, 32))
def test_targets_on_many_random_fleets(seed):
    """Random fleets of 3-8 robots: every target held (a longer sweep, marked slow)."""
    cfg, goal = random_fleet(seed, 3 + seed % 6)
    paper = simulate(cfg, goal, duration=90.0, prediction="none")
    assert paper.arrived and paper.t_arrive is not None
    for case in TARGETS:
        check_target(cfg, goal, case, paper.t_arrive)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(TARGETS))
def test_targets_on_simulation_ii(case):
    """Simulation II (pentagon6 to 19, -1, -90 deg, three obstacles): each target held."""
    cfg = load_config(PENTAGON6)
    paper = simulate(cfg, SIM2_GOAL, duration=90.0, prediction="none")
    assert paper.t_arrive is not None
    check_target(cfg, SIM2_GOAL, case, paper.t_arrive)
