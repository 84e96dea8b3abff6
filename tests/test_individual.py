"""IndividualMotion: each robot's own velocity (hold, point, run, align) and the dock laws."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.control import Controller
from fleetd.control.tasks.base import FleetState
from fleetd.control.tasks.individual import (
    ALIGN,
    HOLD,
    POINT,
    POSE,
    IndividualMotion,
    MotionTargets,
    align_command,
    dock_command,
)
from fleetd.errors import ControlError
from fleetd.kinematics import b_matrices, integrate_unicycle, offset_points, wrap_angle
from tests.test_sim import SIM1

OFFSET = np.array([0.3, 0.3, 0.25])


def targets(mode, target, rest=None, speed=0.5, **kw):
    n = len(mode)
    return MotionTargets(
        np.asarray(mode, dtype=np.int64), np.asarray(target, dtype=float),
        np.zeros(n) if rest is None else np.asarray(rest, dtype=float),
        np.full(n, speed), np.zeros(n, dtype=bool), **kw,
    )


def test_point_mode_heads_for_the_target_capped_and_hold_stands_still():
    """POINT asks for the gain times the gap, at most the speed; HOLD asks for nothing."""
    task = IndividualMotion(OFFSET, 1.0, 2.0)
    poses = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 1.0], [0.0, 5.0, 2.0]])
    pts = offset_points(poses, OFFSET)
    goal = np.array([[pts[0, 0] + 0.2, pts[0, 1], 0.0], [pts[1, 0], pts[1, 1] + 3.0, 0.0],
                     [9.0, 9.0, 0.0]])
    task.set_targets(targets([POINT, POINT, HOLD], goal, speed=0.5))
    b = task.velocities(FleetState.from_poses(poses, OFFSET))
    assert np.allclose(b[0], [0.2, 0.0])  # gain 1 x 0.2 m, under the cap
    assert np.allclose(b[1], [0.0, 0.5])  # capped at 0.5 m/s, same direction
    assert np.allclose(b[2], 0.0)


def test_point_mode_passes_an_intermediate_waypoint_at_speed():
    """With route left beyond the waypoint the speed does not fade near it."""
    task = IndividualMotion(OFFSET[:1], 1.0, 2.0)
    poses = np.array([[0.0, 0.0, 0.0]])
    pt = offset_points(poses, OFFSET[:1])[0]
    goal = np.array([[pt[0] + 0.05, pt[1], 0.0]])
    task.set_targets(targets([POINT], goal, rest=[3.0], speed=0.5))
    b = task.velocities(FleetState.from_poses(poses, OFFSET[:1]))
    assert math.isclose(float(np.hypot(*b[0])), 0.5)
    task.set_targets(targets([POINT], goal, rest=[0.0], speed=0.5))
    b = task.velocities(FleetState.from_poses(poses, OFFSET[:1]))
    assert math.isclose(float(np.hypot(*b[0])), 0.05)


def test_unicycle_modes_are_asked_as_offset_point_velocities():
    """POSE / ALIGN ask for B(theta) (v, omega) of their dock command (eq. 5)."""
    task = IndividualMotion(OFFSET[:2], 1.0, 2.0)
    poses = np.array([[0.0, 0.0, 0.3], [1.0, 2.0, -1.0]])
    goal = np.array([[0.5, 0.1, 0.0], [1.0, 2.01, 0.5]])
    t = targets([POSE, ALIGN], goal, speed=10.0, line=np.array([0.0, 0.5]))
    task.set_targets(t)
    b = task.velocities(FleetState.from_poses(poses, OFFSET[:2]))
    u = np.vstack([
        dock_command(poses[:1], goal[:1], np.array([0.0]), np.array([False]), 1.0, 2.0),
        align_command(poses[1:], goal[1:], 1.0, 2.0),
    ])
    want = np.einsum("nij,nj->ni", b_matrices(poses[:, 2], OFFSET[:2]), u)
    assert np.allclose(b, want)


def test_weights_scale_the_objective_not_its_solution():
    """W v = W b: the least-squares solution is still b; each robot's rows scaled by its weight."""
    task = IndividualMotion(OFFSET, 1.0, 2.0)
    poses = np.zeros((3, 3))
    goal = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 2.0, 0.0]])
    task.set_targets(targets([POINT] * 3, goal, weight=np.array([1.0, 0.1, 3.0])))
    state = FleetState.from_poses(poses, OFFSET)
    obj = task.compute_objective(state)
    b = task.velocities(state).reshape(-1)
    assert np.allclose(obj.solution, b)
    assert np.allclose(np.diag(obj.A), np.repeat([1.0, 0.1, 3.0], 2))
    assert np.allclose(obj.A @ obj.solution, obj.b)


def _dock(pose, centre, line, reverse, steps=2000, dt=0.02):
    """Closed loop of the run then the turn (as the legs switch), no HQP; the final pose."""
    p = np.array([pose], dtype=float)
    c = np.array([centre], dtype=float)
    for _ in range(steps):
        u_dir = np.array([math.cos(line), math.sin(line)])
        x = float((p[0, :2] - c[0, :2]) @ u_dir)
        if x > -0.02:
            u = align_command(p, c, 1.0, 2.0)
        else:
            u = dock_command(p, c, np.array([line]), np.array([reverse]), 1.0, 2.0)
        speed = np.hypot(u[0, 0], 0.3 * u[0, 1])
        if speed > 0.5:
            u = u * 0.5 / speed
        p = integrate_unicycle(p, u, dt)
    return p[0]


@pytest.mark.parametrize(
    "start, line, reverse",
    [
        ((-1.0, 0.25, 0.6), 0.0, False),  # from behind, off the run and turned away
        ((1.0, -0.2, 2.7), math.pi, True),  # from in front, backing in
        ((0.2, -1.0, 1.2), math.pi / 2, False),  # from the side, forwards, turning on the spot
        ((-0.3, 1.0, 2.0), -math.pi / 2, True),  # from the side, backing in
    ],
)
def test_docking_reaches_the_centre_and_the_heading(start, line, reverse):
    """Along its run then on its place a robot ends within 3 cm and 1 deg of its target.

    (The job docks within ``stages.arrive_position``, 5 cm by default.)
    """
    final = _dock(start, (0.0, 0.0, 0.0), line, reverse)
    assert float(np.hypot(*final[:2])) < 0.03
    assert abs(float(wrap_angle(final[2]))) < math.radians(1.0)


def test_the_run_kills_the_lateral_error_without_turning_sideways():
    """From behind 0.2 m off the run: within 2 cm of it at the end, never 60 deg off it."""
    p = np.array([[-1.5, 0.2, 0.0]])
    c = np.array([[0.0, 0.0, 0.0]])
    worst = 0.0
    for _ in range(400):
        u = dock_command(p, c, np.array([0.0]), np.array([False]), 1.0, 2.0)
        p = integrate_unicycle(p, u, 0.02)
        worst = max(worst, abs(float(wrap_angle(p[0, 2]))))
    assert worst < math.radians(60.0)
    assert abs(p[0, 1]) < 0.02 and abs(p[0, 0]) < 0.01


def test_no_speed_until_facing_the_way():
    """A robot facing away from its run turns first: v is zero at 180 deg off."""
    u = dock_command(np.array([[-1.0, 0.0, math.pi]]), np.zeros((1, 3)), np.array([0.0]),
                     np.array([False]), 1.0, 2.0)
    assert abs(u[0, 0]) < 1e-9 and abs(u[0, 1]) > 1.0


def test_bad_targets_are_refused_with_the_field():
    """Wrong shapes, unknown modes, non-finite values, speeds <= 0: ControlError naming them."""
    task = IndividualMotion(OFFSET, 1.0, 2.0)
    good = targets([HOLD] * 3, np.zeros((3, 3)))
    task.set_targets(good)
    cases = [
        (targets([HOLD] * 2, np.zeros((2, 3))), "mode must have shape"),
        (targets([HOLD, 7, HOLD], np.zeros((3, 3))), "unknown modes"),
        (targets([HOLD] * 3, np.full((3, 3), np.nan)), "target must be finite"),
        (targets([HOLD] * 3, np.zeros((3, 3)), speed=0.0), "speed must be > 0"),
        (targets([HOLD] * 3, np.zeros((3, 3)), rest=[-1, 0, 0]), "rest must be >= 0"),
        (targets([HOLD] * 3, np.zeros((3, 3)), weight=np.array([1, 0, 1])), "weight"),
    ]
    for bad, why in cases:
        with pytest.raises(ControlError, match=why):
            task.set_targets(bad)
        assert task.targets is good  # nothing changed


def test_step_individual_keeps_the_wheel_limits_and_the_step_result_contract():
    """The Controller's individual step: stage as named, commands within the wheel box."""
    cfg = load_config(SIM1)
    ctrl = Controller(cfg)
    poses = cfg.start_poses()
    n = len(poses)
    far = np.column_stack([poses[:, :2] + 20.0, np.zeros(n)])
    res = ctrl.step_individual(poses, targets([POINT] * n, far, speed=50.0), None, "RETURN")
    assert res.stage == "RETURN" and res.goal is None and res.solved
    assert res.u.shape == (n, 2) and not res.u.flags.writeable
    assert ctrl.limits.max_violation(res.wheels) <= 1e-9
    hold = ctrl.step_individual(poses, targets([HOLD] * n, far), None)
    assert np.allclose(hold.u, 0.0) and hold.stage == "ASSEMBLE"
    with pytest.raises(ControlError):
        ctrl.step_individual(poses, "not targets", None)  # type: ignore[arg-type]
