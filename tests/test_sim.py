"""The in-process simulator: determinism, exit reasons, latency, the ideal lidar, the record."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from fleetd import kinematics as kin
from fleetd.config import load_config, parse_config
from fleetd.control import Controller
from fleetd.errors import ConfigError, ControlError
from fleetd.runtime.record import read_record
from fleetd.sim import (
    EXIT_CODES,
    FleetGeometry,
    FleetPlant,
    override_config,
    simulate,
)

ROOT = Path(__file__).resolve().parents[1]
# The controller decides ARRIVED on the poses predicted for the middle of the next command's
# interval (issue 8, prediction: latency), half a tick ahead of where the fleet stops: at the
# arrival speed that is a fraction of a millimetre and of a hundredth of a degree.
ARRIVE_SLACK_M = 1e-3
ARRIVE_SLACK_RAD = math.radians(0.1)
SIM1 = ROOT / "config" / "sim1.yaml"
SQUARE4 = ROOT / "config" / "square4.yaml"
PENTAGON6 = ROOT / "config" / "pentagon6.yaml"
SHORT_GOAL = (1.5, 0.8, 0.0)  # a short hop for sim1: a few seconds of simulated time


def sim1_with(**changes: Any) -> Any:
    data = yaml.safe_load(SIM1.read_text())
    data.update(changes)
    return parse_config(data, "test")


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fleetd", "sim", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# ------------------------------------------------------------------------------- the plant


def test_plant_integrates_exactly_and_remembers_past_poses():
    """Constant commands: the plant and its past poses match the exact unicycle solution."""
    start = np.array([[0.0, 0.0, 0.3], [1.0, -1.0, -2.0]])
    u = np.array([[0.7, 0.4], [0.2, -1.1]])
    plant = FleetPlant(start, memory=0.2)
    plant.command(u)
    for _ in range(10):
        plant.advance(0.02)
    assert np.allclose(plant.poses, kin.integrate_unicycle(start, u, 0.2), atol=1e-12)
    for tau in (0.0, 0.013, 0.05, 0.111, 0.2):
        assert np.allclose(plant.pose_at(tau), kin.integrate_unicycle(start, u, tau), atol=1e-12)
    assert np.array_equal(plant.pose_at(-1.0), start)


def test_plant_command_latency_delays_the_effect():
    """A command sent with 30 ms command latency moves nothing for 30 ms, then acts exactly."""
    start = np.zeros((1, 3))
    u = np.array([[1.0, 0.5]])
    plant = FleetPlant(start, cmd_latency=0.03, memory=0.1)
    plant.command(u)
    plant.advance(0.02)
    assert np.array_equal(plant.poses, start)
    plant.advance(0.02)  # 10 ms of motion
    assert np.allclose(plant.poses, kin.integrate_unicycle(start, u, 0.01), atol=1e-12)
    assert np.allclose(plant.pose_at(0.035), kin.integrate_unicycle(start, u, 0.005), atol=1e-12)


# ------------------------------------------------------------------------------- geometry


def test_fleet_geometry_agrees_with_the_controller():
    """The sim measures heading, centroid and formation error with the controller's conventions."""
    cfg = load_config(PENTAGON6)
    geo = FleetGeometry(cfg)
    ctrl = Controller(cfg)
    rng = np.random.default_rng(3)
    for _ in range(5):
        poses = cfg.start_poses() + rng.normal(0, 0.3, size=(6, 3))
        res = ctrl.step(poses, goal=(5.0, 1.0, 0.3), stage="S1")
        pts = geo.points(poses)
        assert np.allclose(geo.formation_error(pts), res.formation_error, atol=1e-12)
        assert np.allclose(geo.centroid(pts), res.centroid, atol=1e-12)
        assert geo.heading(pts) == pytest.approx(ctrl.team_heading(poses), abs=1e-12)
    goal = (3.0, -2.0, 1.1)
    pts = geo.goal_points(goal)
    assert np.allclose(geo.formation_error(pts), 0.0, atol=1e-12)
    assert np.allclose(geo.centroid(pts), goal[:2])
    assert geo.heading(pts) == pytest.approx(goal[2])


def test_override_config_sets_fields_and_validates():
    """--set PATH=VALUE changes one field (YAML value), list items by index; bad ones raise."""
    cfg = load_config(SQUARE4)
    new = override_config(cfg, ["stages.enter_s2=0.15", "robots.1.start.x=3.3",
                                "stages.back_to_s1=0.5"])
    assert new.stages.enter_s2 == 0.15 and new.stages.back_to_s1 == 0.5
    assert new.robots[1].start is not None and new.robots[1].start.x == 3.3
    assert cfg.stages.enter_s2 == 0.02  # the original is untouched
    for bad in ("stages.nope=1", "stages.enter_s2", "robots.9.id=x", "stages.enter_s2=0.5"):
        with pytest.raises(ConfigError):
            override_config(cfg, [bad])  # the last one breaks the hysteresis rule


# ------------------------------------------------------------------------------- runs


def test_run_arrives_and_is_deterministic_for_a_seed():
    """Same seed and noise -> identical runs; another seed -> a different run; both arrive."""
    cfg = load_config(SIM1)
    a = simulate(cfg, SHORT_GOAL, duration=30, seed=7, pose_noise=0.01)
    b = simulate(cfg, SHORT_GOAL, duration=30, seed=7, pose_noise=0.01)
    c = simulate(cfg, SHORT_GOAL, duration=30, seed=8, pose_noise=0.01)
    assert a.arrived and a.reason == "arrived" and a.exit_code == 0
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.u, b.u)
    assert a.t_arrive == b.t_arrive
    assert c.arrived
    n = min(len(a.t), len(c.t))
    assert not np.array_equal(a.poses[:n], c.poses[:n])
    # What the controller saw is the truth plus noise of about the requested size.
    noise = (a.measured - a.poses)[:, :, :2]
    assert 0.007 < float(noise.std()) < 0.013
    assert np.array_equal(a.measured[:, :, 2], a.poses[:, :, 2])


def test_arrival_means_the_goal_is_reached():
    """On ARRIVED the true centroid and heading are within the configured tolerances."""
    cfg = load_config(SIM1)
    goal = (2.0, -1.0, math.radians(30))
    r = simulate(cfg, goal, duration=60)
    assert r.arrived, r.detail
    assert np.linalg.norm(r.centroid[-1] - goal[:2]) < cfg.stages.arrive_position + ARRIVE_SLACK_M
    tol_heading = math.radians(cfg.stages.arrive_heading_deg) + ARRIVE_SLACK_RAD
    assert abs(r.final_heading_error) < tol_heading
    assert r.stages[-1] == "ARRIVED" and r.t_arrive == pytest.approx(r.t[-1])
    assert r.max_wheel_ratio <= 1.0 + 1e-6
    assert r.max_wheel == pytest.approx(float(np.abs(r.wheels).max()))


def test_timeout_reason_and_exit_code():
    """A duration too short to arrive ends with reason timeout and exit code 3."""
    r = simulate(load_config(SIM1), (5.0, 3.0, 0.0), duration=1.0)
    assert not r.arrived and r.reason == "timeout" and r.exit_code == EXIT_CODES["timeout"] == 3
    assert len(r.t) == 51 and r.t[-1] == pytest.approx(1.0)


def test_collision_is_detected_mid_run():
    """The obstacle-blind baseline driven into an obstacle ends with reason collision (exit 4)."""
    cfg = sim1_with(obstacles=[{"circle": {"center": [2.5, 1.0], "radius": 0.3}}],
                    safety={"individual": 0.4, "team": 1.0, "sensing_range": 4.0})
    r = simulate(cfg, (4.0, 1.0, 0.0), duration=30, controller="leader-follower")
    assert r.reason == "collision" and r.exit_code == 4
    assert r.t[-1] > 0.5  # it happened on the way, not at the start
    assert "robot" in r.detail and "obstacle" in r.detail
    assert r.min_clearance < 0.4  # the recorded clearance saw it coming


class _TooFast:
    """A controller that asks one wheel for more than its limit after a few ticks."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.k = 0

    def step(self, poses: Any, goal: Any = None, obstacles: Any = None) -> Any:
        self.k += 1
        wheels = np.zeros((self.n, 2))
        if self.k > 5:
            wheels[1, 0] = 6.5
        u = kin.from_wheels(wheels, 0.165, 0.555)
        return type("R", (), {"u": u, "wheels": wheels, "stage": "S2", "step_us": 1.0,
                              "solved": True, "status": "test"})()


def test_wheel_limit_violation_is_detected():
    """A command beyond the wheel limits ends the run with reason wheel_limit (exit 5)."""
    cfg = load_config(SIM1)
    r = simulate(cfg, SHORT_GOAL, duration=5, controller=_TooFast(4))
    assert r.reason == "wheel_limit" and r.exit_code == 5
    assert len(r.t) == 6 and "r2" in r.detail and "left" in r.detail


def test_bad_inputs_raise_before_anything_runs(tmp_path):
    """Goals outside the workspace or near obstacles and bad numbers raise FleetError subclasses."""
    cfg = load_config(SQUARE4)
    rec = tmp_path / "r.jsonl"
    with pytest.raises(ControlError, match="workspace"):
        simulate(cfg, (100.0, 0.0, 0.0), record=rec)
    with pytest.raises(ControlError, match="obstacle"):
        simulate(cfg, (7.0, 0.5, 0.0), record=rec)
    with pytest.raises(ControlError):
        simulate(cfg, (1.0, float("nan"), 0.0), record=rec)
    with pytest.raises(ConfigError):
        simulate(cfg, (5.0, -2.0, 0.0), latency_ms=-1, record=rec)
    with pytest.raises(ConfigError):
        simulate(cfg, (5.0, -2.0, 0.0), rate=0, record=rec)
    assert not rec.exists()


def test_latency_feeds_the_controller_old_poses():
    """With --latency 60 at 50 Hz the controller sees the true poses of 3 ticks before."""
    cfg = load_config(SIM1)
    r = simulate(cfg, SHORT_GOAL, duration=30, latency_ms=60)
    assert r.arrived, r.detail
    assert np.allclose(r.measured[3:], r.poses[:-3], atol=1e-9)
    assert np.array_equal(r.measured[:3], np.repeat(r.poses[:1], 3, axis=0))


def test_waypoints_and_then_goals():
    """A waypoint is passed on the way; a then-goal is sent after ARRIVED and is reached too."""
    cfg = load_config(SIM1)
    r = simulate(cfg, (2.0, 0.0, 0.0), waypoints=[(1.0, 1.0, 0.0)], then=[(0.5, 0.0, 0.0)],
                 duration=90)
    assert r.arrived, r.detail
    assert len(r.arrivals) == 2 and r.arrivals[0] < r.arrivals[1]
    d_wp = np.linalg.norm(r.centroid - np.array([1.0, 1.0]), axis=1)
    assert d_wp.min() < cfg.stages.waypoint_radius
    k1 = int(np.searchsorted(r.t, r.arrivals[0]))
    assert np.linalg.norm(r.centroid[k1] - [2.0, 0.0]) < cfg.stages.arrive_position + ARRIVE_SLACK_M
    assert np.linalg.norm(r.centroid[-1] - [0.5, 0.0]) < cfg.stages.arrive_position + ARRIVE_SLACK_M


# ------------------------------------------------------------------------------- record + CLI


REQUIRED = ("t", "stage", "poses", "u", "wheels", "formation_error", "centroid", "heading",
            "goal", "step_us", "late")


def test_record_has_the_daemon_format(tmp_path):
    """The record: a header (config, source sim), then one daemon-format line per tick.

    The lines hold the true poses and, under ``measured``, what the controller saw.
    """
    rec = tmp_path / "run.jsonl"
    cfg = load_config(SIM1)
    r = simulate(cfg, SHORT_GOAL, duration=30, pose_noise=0.002, seed=1, record=rec)
    data = read_record(rec)
    assert data.header["source"] == "sim"
    assert data.header["sim"]["pose_noise"] == 0.002 and data.header["sim"]["controller"] == "hqp"
    assert data.header["robots"][0]["id"] == "r1"
    assert len(data.ticks) == len(r.t)
    for tick in data.ticks:
        assert all(k in tick for k in REQUIRED), set(REQUIRED) - set(tick)
        assert len(tick["poses"]) == 4 and len(tick["formation_error"]) == 6
        assert tick["late"] is False
    assert np.allclose([tk["poses"] for tk in data.ticks], r.poses)
    assert np.allclose([tk["measured"] for tk in data.ticks], r.measured)
    assert np.allclose([tk["formation_error"] for tk in data.ticks], r.formation_error)
    assert [tk["stage"] for tk in data.ticks] == r.stages
    assert data.ticks[-1]["stage"] == "ARRIVED"
    assert np.allclose(data.ticks[0]["goal"], SHORT_GOAL)


def test_cli_exit_codes(tmp_path):
    """The CLI `fleetd sim` exits 0 on ARRIVED, 3 on timeout, 2 on bad input, saying why."""
    ok = run_cli(str(SIM1), "--goal", "1.5", "0.8", "0", "--duration", "30",
                 "--record", str(tmp_path / "a.jsonl"))
    assert ok.returncode == 0, ok.stderr
    assert "arrived" in ok.stdout and (tmp_path / "a.jsonl").exists()
    slow = run_cli(str(SIM1), "--goal", "5", "3", "0", "--duration", "0.5")
    assert slow.returncode == 3 and "timeout" in slow.stdout
    bad = run_cli(str(SIM1), "--goal", "50", "0", "0")
    assert bad.returncode == 2 and "workspace" in bad.stderr
    missing = run_cli(str(tmp_path / "nope.yaml"), "--goal", "1", "0", "0")
    assert missing.returncode == 2 and "cannot read" in missing.stderr


def ring_fleet(n: int, radius: float, obstacles: list[dict[str, Any]], seed: int = 0) -> Any:
    """A fleet not in the repo: n robots on a ring, started near their places, jittered."""
    rng = np.random.default_rng(seed)
    ang = np.arange(n) * 2 * math.pi / n
    shape = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    robots = []
    for i, (x, y) in enumerate(shape):
        th = float(rng.normal(0.0, 0.2))
        px, py = x + rng.normal(0.0, 0.1), y + rng.normal(0.0, 0.1)
        robots.append({"id": f"q{i}", "start": {"x": float(px - 0.3 * math.cos(th)),
                                                 "y": float(py - 0.3 * math.sin(th)),
                                                 "theta_deg": math.degrees(th)}})
    return parse_config({
        "fleet": "ring", "robots": robots,
        "formation": {"shape": shape.tolist(), "edges": "all"},
        "safety": {"individual": 0.4, "team": radius + 1.0, "sensing_range": radius + 3.0},
        "obstacles": obstacles, "workspace": {"x": [-30, 30], "y": [-30, 30]},
    }, "test")


@pytest.mark.parametrize(
    ("n", "radius", "goal", "obstacles"),
    [
        (3, 1.2, (4.0, 0.5, math.radians(179)),
         [{"circle": {"center": [2.0, 2.2], "radius": 0.3}}]),
        (8, 2.0, (6.0, -1.0, math.radians(-170)),
         [{"polygon": [[3, -4.5], [4, -4.5], [4, -3.7], [3, -3.7]]}]),
    ],
)
def test_fleets_not_in_the_repo_arrive_safely(n, radius, goal, obstacles):
    """Fleets not in the repo (3 and 8 robots, headings near +-180 deg) arrive safely.

    With obstacles near the path: arrival, a tight formation in S2, clearance kept, wheel limits.
    """
    cfg = ring_fleet(n, radius, obstacles)
    r = simulate(cfg, goal, duration=90)
    assert r.arrived, r.detail
    assert r.stalled_s is None
    assert r.max_formation_error_s2 < 0.05
    assert r.min_clearance >= cfg.safety.individual
    assert r.min_team_clearance >= cfg.safety.team - 1e-3
    assert r.max_wheel_ratio <= 1.0 + 1e-6
    tol_heading = math.radians(cfg.stages.arrive_heading_deg) + ARRIVE_SLACK_RAD
    assert abs(r.final_heading_error) < tol_heading


def test_cli_baseline_writes_both_records_and_the_comparison(tmp_path):
    """--baseline --plots DIR runs both controllers, keeps both records, draws comparison.png."""
    out = tmp_path / "figs"
    proc = run_cli(str(SIM1), "--goal", "1.5", "0.8", "0", "--duration", "30", "--baseline",
                   "--plots", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    summaries = json.loads(proc.stdout)
    assert [s["controller"] for s in summaries] == ["hqp", "leader-follower"]
    assert all(s["arrived"] for s in summaries)
    assert (out / "comparison.png").stat().st_size > 20_000
    for name in ("record.jsonl", "record-leader-follower.jsonl"):
        assert read_record(out / name).header["source"] == "sim"
    no_dir = run_cli(str(SIM1), "--goal", "1.5", "0.8", "0", "--baseline")
    assert no_dir.returncode == 2 and "--plots" in no_dir.stderr


def test_a_fleet_blocked_by_obstacles_times_out_as_stalled(tmp_path):
    """Two obstacles whose team safety circles overlap across the way: a stall, then timeout.

    The obstacle tasks keep the fleet safe but cannot take it around (``planner: none``): it
    comes to rest in S2. The verdict says so, the record marks the stalled ticks, and the fleet
    never comes closer than ``safety.team`` to either obstacle.
    """
    obstacles = [
        {"circle": {"center": [6.0, 1.2], "radius": 0.3}},
        {"circle": {"center": [6.0, -1.2], "radius": 0.3}},
    ]
    cfg = ring_fleet(3, 1.0, obstacles)
    cfg = override_config(cfg, ["stages.stall_s=3", "planner=none"])
    rec = tmp_path / "r.jsonl"
    r = simulate(cfg, (12.0, 0.0, 0.0), duration=25, record=rec)
    assert r.reason == "timeout" and r.exit_code == 3
    assert r.stalled_s is not None and r.stalled_s > 3.0
    assert "no progress in S2" in r.detail and "blocked by obstacles" in r.detail
    assert r.summary()["stalled_s"] == pytest.approx(r.stalled_s, rel=1e-5)
    assert r.min_team_clearance >= cfg.safety.team - 1e-3
    ticks = [ln for ln in read_record(rec).ticks if ln.get("stalled_s") is not None]
    assert ticks and all(ln["stage"] == "S2" and ln["stalled_s"] >= 3.0 for ln in ticks)
    # off: the same run reports nothing
    off = simulate(override_config(cfg, ["stages.stall_s=0"]), (12.0, 0.0, 0.0), duration=25)
    assert off.reason == "timeout" and off.stalled_s is None and "no progress" not in off.detail
