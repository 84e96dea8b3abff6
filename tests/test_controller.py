"""Controller.step: the public API, bad inputs, stages, and closed loops to the goal."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, load_config
from fleetd.control import Controller, StepResult
from fleetd.errors import ControlError
from fleetd.geometry import clearance, sense
from fleetd.kinematics import integrate_unicycle, offset_points
from tests.fleets import make_config, poses_on_shape, random_config

ROOT = Path(__file__).resolve().parents[1]
SQUARE4 = ROOT / "config" / "square4.yaml"
DT = 0.02
"""50 Hz [s]."""


def lidar(cfg: FleetConfig, poses: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Ideal lidar: each obstacle's closest point to each offset point and to the centroid."""
    obst = cfg.obstacle_shapes()
    pts = offset_points(poses, offset)
    rng_ = cfg.safety.sensing_range
    return sense(obst, np.vstack([pts, pts.mean(axis=0)]), rng_)


def run(
    ctrl: Controller,
    poses: np.ndarray,
    goal: Any,
    steps: int,
    obstacles: bool = False,
) -> tuple[list[StepResult], np.ndarray]:
    """Closed loop at 50 Hz with exact unicycle integration until ARRIVED or ``steps``."""
    out = []
    for _ in range(steps):
        obs = lidar(ctrl.config, poses, ctrl.offset) if obstacles else None
        res = ctrl.step(poses, goal=goal, obstacles=obs)
        out.append(res)
        if res.stage == "ARRIVED":
            break
        poses = integrate_unicycle(poses, res.u, DT)
    return out, poses


def test_step_result_has_the_documented_fields() -> None:
    """Shapes, types and read-only arrays of StepResult."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    res = ctrl.step(cfg.start_poses(), goal=(12.0, -4.0, 1.5708), obstacles=np.zeros((0, 2)))
    n, m = 4, 6
    assert res.u.shape == (n, 2) and res.wheels.shape == (n, 2)
    assert res.formation_error.shape == (m,)
    assert res.centroid.shape == (2,)
    assert res.stage == "S1"
    assert res.goal == pytest.approx((12.0, -4.0, 1.5708))
    assert res.waypoint_index == 0
    assert res.solved and res.status == "solved"
    assert len(res.level_residuals) == 1
    assert isinstance(res.step_us, float) and res.step_us > 0
    assert res.formation_error_norm == pytest.approx(float(np.linalg.norm(res.formation_error)))
    assert -math.pi < res.heading <= math.pi and -math.pi < res.heading_error <= math.pi
    for a in (res.u, res.wheels, res.formation_error, res.centroid):
        assert not a.flags.writeable
    np.testing.assert_allclose(res.wheels, ctrl.limits.to_wheels(res.u), atol=1e-12)


def test_no_goal_is_idle_with_zero_command() -> None:
    """goal=None: IDLE, u = 0, yet the formation error and centroid are reported."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    res = ctrl.step(cfg.start_poses())
    assert res.stage == "IDLE" and ctrl.stage == "IDLE"
    assert np.all(res.u == 0) and np.all(res.wheels == 0)
    assert res.goal is None and res.heading_error == 0.0 and res.level_residuals == ()
    assert res.formation_error_norm > 0


BAD_INPUTS: list[tuple[dict[str, Any], str]] = [
    ({"poses": np.zeros((3, 3))}, "shape"),
    ({"poses": np.zeros((4, 2))}, "shape"),
    ({"poses": [[0, 0, math.nan]] + [[1, 1, 0]] * 3}, "not finite"),
    ({"poses": [[0, 0, math.inf]] + [[1, 1, 0]] * 3}, "not finite"),
    ({"poses": "nope"}, "poses"),
    ({"goal": (1.0, 2.0)}, "goal"),
    ({"goal": (1.0, math.nan, 0.0)}, "finite"),
    ({"goal": []}, "goal"),
    ({"goal": "home"}, "goal"),
    ({"goal": [(1.0, 2.0, 0.0), (3.0, 4.0)]}, "goal"),
    ({"goal": {"x": 1}}, "goal"),
    ({"obstacles": np.zeros((3, 3))}, "obstacles"),
    ({"obstacles": [[0.0, math.nan]]}, "finite"),
    ({"stage": "S3"}, "stage"),
]


@pytest.mark.parametrize(("bad", "reason"), BAD_INPUTS, ids=[r for _, r in BAD_INPUTS])
def test_bad_inputs_raise_control_error_and_change_nothing(
    bad: dict[str, Any], reason: str
) -> None:
    """Wrong shapes, NaN, bad goals and unknown stages raise ControlError; state unchanged."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    poses = cfg.start_poses()
    ctrl.step(poses, goal=(12.0, -4.0, 1.5))
    before = (ctrl.stage, ctrl.machine.waypoints, ctrl.machine.waypoint_index)
    kwargs: dict[str, Any] = {"poses": poses, "goal": (12.0, -4.0, 1.5)} | bad
    with pytest.raises(ControlError, match=reason):
        ctrl.step(kwargs.pop("poses"), **kwargs)
    assert (ctrl.stage, ctrl.machine.waypoints, ctrl.machine.waypoint_index) == before
    assert ctrl.step(poses, goal=(12.0, -4.0, 1.5)).solved


def test_goal_forms() -> None:
    """A goal may be a tuple, a numpy pose, or a list of waypoints; headings are wrapped."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    poses = cfg.start_poses()
    r1 = ctrl.step(poses, goal=np.array([12.0, -4.0, 3 * math.pi]))
    assert r1.goal == pytest.approx((12.0, -4.0, math.pi))
    r2 = ctrl.step(poses, goal=[(5.0, 0.0, 0.0), [12.0, -4.0, 1.0]])
    assert r2.goal == (5.0, 0.0, 0.0) and r2.waypoint_index == 0 and r2.stage == "S1"


def test_stage_override_leaves_the_state_machine_alone() -> None:
    """step(stage=...) solves that stage only; the machine stays where it was."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    poses = cfg.start_poses()
    res = ctrl.step(poses, goal=(12.0, -4.0, 1.5), stage="S2")
    assert res.stage == "S2" and len(res.level_residuals) == 2
    assert ctrl.stage == "IDLE" and ctrl.machine.waypoints is None
    assert ctrl.step(poses, goal=(12.0, -4.0, 1.5)).stage == "S1"  # still a new goal
    s1 = ctrl.step(poses, goal=(12.0, -4.0, 1.5), stage="S1")
    assert s1.stage == "S1" and len(s1.level_residuals) == 1
    with pytest.raises(ControlError, match="needs a goal"):
        ctrl.step(poses, stage="S2")


def test_square4_reaches_the_papers_goal() -> None:
    """square4 to (12, -4, 90 deg) at 50 Hz arrives, holding shape and wheel limits in S2."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    goal = (12.0, -4.0, math.radians(90.0))
    results, _ = run(ctrl, cfg.start_poses(), goal, steps=3000, obstacles=True)
    stages = [r.stage for r in results]
    assert stages[0] == "S1" and "S2" in stages and stages[-1] == "ARRIVED"
    first_s2 = stages.index("S2")
    assert set(stages[first_s2:-1]) == {"S2"}  # no fall back to S1 on the way
    s2_err = max(float(np.abs(r.formation_error).max()) for r in results[first_s2:])
    assert s2_err < 0.03  # the paper's experiment: 0.018 m in simulation
    assert all(r.solved for r in results)
    limit = cfg.robot.wheel_speed_max
    assert max(float(np.abs(r.wheels).max()) for r in results) <= limit + 1e-9
    final = results[-1]
    assert np.linalg.norm(final.centroid - np.array(goal[:2])) < cfg.stages.arrive_position
    assert abs(final.heading_error) < math.radians(cfg.stages.arrive_heading_deg)
    assert np.all(final.u == 0)


def test_square4_keeps_its_obstacles_clear() -> None:
    """On the square4 run the robots keep d_s_i and the centroid d_s_t (to 5 cm) from obstacles."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    obst = cfg.obstacle_shapes()
    poses = cfg.start_poses()
    worst_team, worst_ind = math.inf, math.inf
    for _ in range(3000):
        pts = offset_points(poses, ctrl.offset)
        worst_ind = min(worst_ind, min(clearance(obst, p) for p in pts))
        obs = lidar(cfg, poses, ctrl.offset)
        res = ctrl.step(poses, goal=(12.0, -4.0, math.pi / 2), obstacles=obs)
        if res.stage == "S2":
            worst_team = min(worst_team, clearance(obst, res.centroid))
        if res.stage == "ARRIVED":
            break
        poses = integrate_unicycle(poses, res.u, DT)
    assert res.stage == "ARRIVED"
    assert worst_ind >= cfg.safety.individual
    assert worst_team >= cfg.safety.team - 0.05


def test_heading_wrap_turns_the_short_way() -> None:
    """A fleet at -179 deg sent to +179 deg turns 2 deg through 180, not 358 through 0."""
    cfg = make_config([[1, 1], [1, -1], [-1, -1], [-1, 1]], stages={"arrive_heading_deg": 0.1})
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), math.radians(-179.0))
    results, _ = run(ctrl, poses, (0.0, 0.0, math.radians(179.0)), steps=2000)
    assert results[-1].stage == "ARRIVED"
    headings = np.unwrap([r.heading for r in results])
    turn = np.degrees(headings - headings[0])
    assert float(np.max(np.abs(turn))) < 2.2
    assert float(turn[-1]) == pytest.approx(-2.0, abs=0.1)


@pytest.mark.parametrize("n", [3, 5, 7, 10])
def test_random_shapes_reach_their_goal(n: int) -> None:
    """Random shapes and heading weights, 3 to 10 robots: S1 forms, S2 carries, ARRIVED."""
    rng = np.random.default_rng(100 + n)
    cfg = random_config(rng, n)
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.3, rng=rng, noise=0.3)
    goal = (6.0, -3.0, -1.2)
    results, _ = run(ctrl, poses, goal, steps=4000)
    stages = [r.stage for r in results]
    assert stages[-1] == "ARRIVED", (stages[-1], results[-1].formation_error_norm)
    first_s2 = stages.index("S2")
    assert max(r.formation_error_norm for r in results[first_s2:]) <= cfg.stages.back_to_s1
    assert all(r.solved for r in results)


def test_waypoints_are_followed_in_order() -> None:
    """A list of waypoints is tracked in order and the fleet arrives at the last one."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    wps = [(4.0, 0.0, 0.0), (4.0, 4.0, 1.57), (0.0, 4.0, 3.14)]
    results, _ = run(ctrl, poses, wps, steps=6000)
    idx = [r.waypoint_index for r in results]
    assert idx == sorted(idx) and set(idx) == {0, 1, 2}
    assert results[-1].stage == "ARRIVED"
    assert np.linalg.norm(results[-1].centroid - np.array([0.0, 4.0])) < 0.05
    # Intermediate waypoints were passed within their radius.
    for k in (0, 1):
        at = next(i for i, w in enumerate(idx) if w == k + 1)
        c = results[at].centroid
        assert np.linalg.norm(c - np.array(wps[k][:2])) < cfg.stages.waypoint_radius + 0.05


def test_intermediate_waypoints_are_passed_at_speed() -> None:
    """Nearing an intermediate waypoint the centroid keeps at least half the top speed.

    The navigation task asks for the top speed towards a waypoint that is only passed (the
    paper's law alone would slow to lambda_p * waypoint_radius = 0.25 m/s here); the last
    waypoint is the paper's goal (ARRIVED within arrive_position). Simulated time:
    deterministic.
    """
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    top = min(cfg.robot_params(i).wheel_radius * cfg.robot_params(i).wheel_speed_max
              for i in range(4))
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    wps = [(4.0, 0.0, 0.0), (4.0, 4.0, 1.57), (0.0, 4.0, 3.14)]
    results, _ = run(ctrl, poses, wps, steps=6000)
    idx = [r.waypoint_index for r in results]
    c = np.array([r.centroid for r in results])
    speed = np.r_[0.0, np.linalg.norm(np.diff(c, axis=0), axis=1) / DT]  # [m/s]
    for k in (0, 1):
        at = next(i for i, w in enumerate(idx) if w == k + 1)
        assert float(speed[at - 5: at].min()) >= 0.5 * top, (k, speed[at - 5: at])
    assert results[-1].stage == "ARRIVED"
    assert np.linalg.norm(results[-1].centroid - np.array([0.0, 4.0])) < 0.05
    # With the goal alone (no intermediate waypoint) nothing changes: the paper's eq. 16.
    ctrl.reset()
    res = ctrl.step(poses_on_shape(cfg, (3.5, 0.0), 0.0), goal=[(4.0, 0.0, 0.0)])
    assert ctrl.navigation.rest == 0.0 and res.goal == (4.0, 0.0, 0.0)


def test_payload_confirm_holds_the_fleet() -> None:
    """payload: confirm stops the fleet after S1 until confirm_payload(), then S2 goes on."""
    cfg = make_config([[1, 1], [1, -1], [-1, -1], [-1, 1]], stages={"payload": "confirm"})
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0, rng=np.random.default_rng(0), noise=0.1)
    results, poses = run(ctrl, poses, (5.0, 0.0, 0.0), steps=1500)
    assert results[-1].stage == "WAIT_CONFIRM"
    held = ctrl.step(poses, goal=(5.0, 0.0, 0.0))
    assert held.stage == "WAIT_CONFIRM" and np.all(held.u == 0)
    ctrl.confirm_payload()
    assert ctrl.stage == "S2"
    go = ctrl.step(poses, goal=(5.0, 0.0, 0.0))
    assert go.stage == "S2" and np.any(go.u != 0)


def test_new_goal_after_arrival_and_reform() -> None:
    """ARRIVED holds u = 0; a new goal restarts S1 (then S2); reform() forces S1; reset IDLE."""
    cfg = load_config(SQUARE4)
    ctrl = Controller(cfg)
    poses = poses_on_shape(cfg, (0.0, 0.0), 0.0)
    results, poses = run(ctrl, poses, (1.0, 0.0, 0.0), steps=2000)
    assert results[-1].stage == "ARRIVED"
    again = ctrl.step(poses, goal=(1.0, 0.0, 0.0))
    assert again.stage == "ARRIVED" and np.all(again.u == 0) and again.status == "arrived"
    fresh = ctrl.step(poses, goal=(3.0, 0.0, 0.0))
    assert fresh.stage == "S1" and fresh.waypoint_index == 0
    assert ctrl.step(poses, goal=(3.0, 0.0, 0.0)).stage == "S2"
    ctrl.reform()
    assert ctrl.stage == "S1"
    assert ctrl.step(poses, goal=(3.0, 0.0, 0.0)).stage == "S2"
    ctrl.reset()
    assert ctrl.stage == "IDLE"


def test_mixed_robot_models() -> None:
    """Per-robot offsets, wheels and limits are honoured (each robot within its own limits)."""
    shape = [[1, 1], [1, -1], [-1, -1], [-1, 1]]
    cfg = make_config(shape)
    d = cfg.model_dump()
    d["robots"][1].update(offset=0.2, wheel_radius=0.1, wheel_speed_max=3.0)
    d["robots"][3].update(track=0.4, wheel_speed_min=-1.0)
    from fleetd.config import parse_config

    cfg2 = parse_config({k: v for k, v in d.items() if v is not None})
    ctrl = Controller(cfg2)
    poses = poses_on_shape(cfg2, (0.0, 0.0), 0.0, rng=np.random.default_rng(3), noise=0.2)
    results, _ = run(ctrl, poses, (-6.0, 2.0, 2.0), steps=5000)
    assert results[-1].stage == "ARRIVED"
    for r in results:
        assert ctrl.limits.max_violation(r.wheels) <= 1e-9
    assert max(float(r.wheels[1].max()) for r in results) <= 3.0 + 1e-9


def _centroid_speed(cfg: FleetConfig, poses: np.ndarray, res: StepResult) -> float:
    """Speed of the centroid of the offset points that ``res.u`` gives [m/s]."""
    ctrl_off = np.array([cfg.robot_params(i).offset for i in range(len(poses))])
    a = offset_points(poses, ctrl_off).mean(axis=0)
    b = offset_points(integrate_unicycle(poses, res.u, 1e-6), ctrl_off).mean(axis=0)
    return float(np.linalg.norm(b - a) / 1e-6)


def test_s2_soft_start_ramps_the_speed_then_is_the_papers_s2() -> None:
    """Entering S2, the centroid speed asked for grows with t / start_ramp_s; after it, no cap.

    The paper's S2 jumps to full speed in one tick (a lost command then means a formation
    error of a whole tick at full speed). With the soft start the speed of step k is at most
    k dt / ramp of the fleet's top speed; once the ramp is over the command equals that of a
    controller without soft start on the same poses.
    """
    base = load_config(SQUARE4)
    cfg = base.model_copy(update={"stages": base.stages.model_copy(update={"start_ramp_s": 0.5})})
    off = cfg.model_copy(update={"stages": base.stages.model_copy(update={"start_ramp_s": 0.0})})
    ctrl, paper = Controller(cfg), Controller(off)
    poses = cfg.start_poses()
    goal = (12.0, -4.0, math.radians(90))
    top = cfg.robot.wheel_radius * cfg.robot.wheel_speed_max  # [m/s]
    first = paper.step(poses, goal=goal)
    while first.stage != "S2":  # form up with the paper's controller, then compare from S2 on
        poses = integrate_unicycle(poses, first.u, DT)
        first = paper.step(poses, goal=goal)
    assert _centroid_speed(cfg, poses, first) > 0.5 * top  # the paper: a step to full speed
    assert ctrl.step(poses, goal=goal).stage == "S1"  # a new goal: S1 first, formed already
    speeds = []
    for k in range(1, 40):
        res = ctrl.step(poses, goal=goal)
        assert res.stage == "S2", (k, res.stage)
        speeds.append(_centroid_speed(cfg, poses, res))
        assert speeds[-1] <= k * DT / 0.5 * top + 1e-9, (k, speeds[-1])
        ref = paper.step(poses, goal=goal)
        if k * DT >= 0.5 + 1e-9:
            np.testing.assert_allclose(res.u, ref.u, atol=1e-9)
        poses = integrate_unicycle(poses, res.u, DT)
    assert speeds[0] < 0.05 * top and speeds[-1] > 0.5 * top
