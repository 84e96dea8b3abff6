"""A job's checks and plan before anything moves: every refusal names what and where."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fleetd.config import parse_config
from fleetd.control import Controller
from fleetd.control.jobplan import Job, carry_config, plan_job
from fleetd.errors import ControlError, JobError
from fleetd.runtime.keys import JobMsg, parse
from tests.fleets import SQUARE4, config_dict

ROW = np.array([[x, -5.0, math.pi / 2] for x in (-1.5, 0.0, 1.5, 3.0)])
"""Four robots parked in a row below the pickup, facing it."""
PICK = (1.0, 0.0, 0.0)
DROP = (6.0, 1.0, math.radians(30.0))


def square(**sections: Any) -> Any:
    data = config_dict(SQUARE4, starts=ROW, **sections)
    data.setdefault("workspace", {"x": [-8, 14], "y": [-10, 10]})
    return parse_config(data, "test")


def test_a_plain_job_plans_an_optimal_assignment_and_every_leg():
    """Robots in a row below a square: the plan's numbers and its legs are consistent."""
    cfg = square()
    plan = plan_job(cfg, Job(PICK, DROP), ROW)
    assert sorted(plan.assignment.slot_of) == [0, 1, 2, 3]
    assert math.isclose(plan.straight, plan.straight_optimum)  # no obstacles: straight lines
    assert math.isclose(plan.travel, plan.straight, rel_tol=1e-9)
    assert np.allclose(plan.pickup_slots.mean(axis=0), PICK[:2])
    assert np.allclose(plan.drop_slots.mean(axis=0), DROP[:2])
    for i, leg in enumerate(plan.assemble.legs):
        assert np.allclose(leg.spot[:2], plan.pickup_slots[plan.assignment.slot_of[i]])
        assert math.isclose(leg.spot[2], PICK[2])
        assert leg.exit_point is not None and len(leg.route) >= 1
    for i, leg in enumerate(plan.ret.legs):  # park: start: back to where it stood
        assert np.allclose(leg.centre, ROW[i])
    assert plan.carry == (DROP,)  # the straight line is free
    assert plan.assemble.separation.shape == (4, 4, 2, 2)
    d = plan.as_dict(cfg.robot_ids())
    assert d["assignment"] == {r: int(j) for r, j in zip(cfg.robot_ids(), plan.assignment.slot_of,
                                                         strict=True)}


def test_park_stay_backs_every_robot_off_by_safety_individual():
    """RETURN with park: stay: each offset point out along its corridor by safety.individual."""
    cfg = square()
    plan = plan_job(cfg, Job(PICK, DROP, park="stay"), ROW)
    slot_of = plan.assignment.slot_of
    for i, leg in enumerate(plan.ret.legs):
        gap = float(np.hypot(*(leg.spot[:2] - plan.drop_slots[slot_of[i]])))
        assert math.isclose(gap, cfg.safety.individual, rel_tol=1e-9)
        assert not leg.pose and leg.exit_point is None


@pytest.mark.parametrize(
    "job, reason",
    [
        (Job((30.0, 0.0, 0.0), DROP), r"the pickup \(30, 0\) lies outside the workspace"),
        (Job(PICK, (1.0, -30.0, 0.0)), r"the drop \(1, -30\) lies outside the workspace"),
        (Job(PICK, (9.0, 6.0, 0.0)), r"the drop \(9, 6\) is 0.400 m from obstacle 0, closer "
                                     r"than safety.team = 1.0 m"),
        (Job(PICK, (9.0, 0.0, 0.0)), r"slot 0 at the drop \(10, 1\) lies inside obstacle 1"),
    ],
)
def test_bad_places_are_refused(job, reason):
    """Outside the workspace, near an obstacle, a slot in an obstacle: refused, with the place."""
    c = 1.5 / math.sqrt(2.0)  # obstacle 1 holds slot 0 at the drop (9, 0), 1.2 m off the centre
    cfg = square(obstacles=[{"circle": {"center": [9.0, 7.4], "radius": 1.0}},
                            {"circle": {"center": [9.0 + c, c], "radius": 0.3}}],
                 safety={"team": 1.0})
    with pytest.raises(JobError, match=reason):
        plan_job(cfg, job, ROW)


def test_a_slot_too_close_to_an_obstacle_is_refused():
    """A slot closer than safety.individual to an obstacle: refused, naming the slot."""
    cfg = square(obstacles=[{"polygon": [[2.2, -0.9], [3.0, -0.9], [3.0, 0.9], [2.2, 0.9]]}],
                 safety={"team": 1.0})
    with pytest.raises(JobError, match=r"slot [01] at the pickup \(2, -?1\) is 0.224 m from "
                                       r"obstacle 0, closer than safety.individual = 0.4 m"):
        plan_job(cfg, Job((1.0, 0.0, 0.0), DROP), ROW)


def test_a_robot_walled_in_has_no_path_to_any_slot():
    """A robot parked inside a closed box of walls: no path, refused naming the robot."""
    walls = [
        {"polygon": [[-2.5, -6.0], [-0.5, -6.0], [-0.5, -5.8], [-2.5, -5.8]]},
        {"polygon": [[-2.5, -4.2], [-0.5, -4.2], [-0.5, -4.0], [-2.5, -4.0]]},
        {"polygon": [[-2.5, -6.0], [-2.3, -6.0], [-2.3, -4.0], [-2.5, -4.0]]},
        {"polygon": [[-0.7, -6.0], [-0.5, -6.0], [-0.5, -4.0], [-0.7, -4.0]]},
    ]
    cfg = square(obstacles=walls, safety={"team": 1.0})
    with pytest.raises(JobError, match="robot r1 has no path to any slot"):
        plan_job(cfg, Job(PICK, DROP), ROW)


def test_no_path_for_the_payload_is_refused():
    """The drop inside a closed box of walls: no path for the team, refused."""
    box = [
        {"polygon": [[5.0, -2.5], [10.0, -2.5], [10.0, -2.0], [5.0, -2.0]]},
        {"polygon": [[5.0, 4.0], [10.0, 4.0], [10.0, 4.5], [5.0, 4.5]]},
        {"polygon": [[5.0, -2.5], [5.5, -2.5], [5.5, 4.5], [5.0, 4.5]]},
        {"polygon": [[9.5, -2.5], [10.0, -2.5], [10.0, 4.5], [9.5, 4.5]]},
    ]
    cfg = square(obstacles=box, safety={"team": 1.5})
    with pytest.raises(JobError, match="no path for the payload from the pickup to the drop"):
        plan_job(cfg, Job(PICK, (7.5, 1.0, 0.0)), ROW)


def test_a_robot_parked_in_the_footprint_is_refused():
    """A robot standing where the payload's footprint will be: refused, naming it."""
    cfg = square()
    starts = ROW.copy()
    starts[1] = [1.0, 0.2, 0.0]
    with pytest.raises(JobError, match="robot r2 stands inside the payload's footprint at the "
                                       "pickup"):
        plan_job(cfg, Job(PICK, DROP), starts)


def test_a_shape_too_tight_for_the_offsets_is_refused():
    """Slots 0.5 m apart facing the same way put a centre 0.2 m from another's offset point."""
    shape = [[0.0, 0.0], [0.5, 0.0], [0.25, 1.0]]
    starts = np.array([[x, -5.0, math.pi / 2] for x in (-1.0, 0.5, 2.0)])
    cfg = parse_config(config_dict(shape, starts=starts), "t")
    with pytest.raises(JobError, match=r"closer than safety\.individual = 0\.4 m: the formation "
                                       r"is too tight"):
        plan_job(cfg, Job((0.0, 0.0, 0.0), (5.0, 0.0, 0.0)), starts)


def test_bad_poses_and_bad_jobs_are_refused():
    """Poses of the wrong shape or not finite; a job with a bad park or a non-finite pose."""
    cfg = square()
    with pytest.raises(ControlError, match=r"finite \(4, 3\)"):
        plan_job(cfg, Job(PICK, DROP), ROW[:3])
    bad = ROW.copy()
    bad[0, 0] = math.nan
    with pytest.raises(ControlError, match="finite"):
        plan_job(cfg, Job(PICK, DROP), bad)
    with pytest.raises(JobError, match="park must be 'start' or 'stay'"):
        Job(PICK, DROP, park="home")
    with pytest.raises(JobError, match="pickup must be three finite numbers"):
        Job((0.0, math.inf, 0.0), DROP)
    with pytest.raises(JobError, match="a job must be a Job"):
        plan_job(cfg, {"pickup": PICK}, ROW)  # type: ignore[arg-type]


def test_a_job_from_its_message():
    """JobMsg -> Job: degrees to radians, park defaulting to start; a cancel is no job."""
    msg = parse(JobMsg, '{"pickup": {"x": 1, "y": 0}, "drop": {"x": 6, "y": 1, "theta_deg": 30},'
                        ' "id": "crate-7"}')
    job = Job.from_msg(msg)
    assert job == Job((1.0, 0.0, 0.0), (6.0, 1.0, math.radians(30.0)), "start", "crate-7")
    assert job.as_dict()["drop"] == {"x": 6.0, "y": 1.0, "theta_deg": 30.0}
    with pytest.raises(JobError, match="a cancel is not a job"):
        Job.from_msg(parse(JobMsg, '{"cancel": true}'))


def test_the_carry_config_orders_the_formation_by_the_assignment():
    """Robot i holds shape point slot_of[i]: the carry's slots are the docked robots' places."""
    cfg = square(formation={"edges": "rigid", "heading_weights": [0.5, 0.5, 0.0, 0.0]})
    slot_of = (2, 0, 3, 1)
    carry = carry_config(cfg, slot_of)
    shape = np.asarray(cfg.formation.shape)
    assert np.allclose(np.asarray(carry.formation.shape), shape[list(slot_of)])
    assert carry.heading_weights().tolist() == [0.0, 0.5, 0.0, 0.5]
    robot_of = [1, 3, 0, 2]
    mapped = {tuple(sorted((robot_of[a], robot_of[b]))) for a, b in cfg.edges().tolist()}
    assert {tuple(e) for e in carry.edges().tolist()} == mapped
    # The robots keep their own parameters (ids, kinematics) in config order.
    assert carry.robot_ids() == cfg.robot_ids()
    ctrl = Controller(carry)
    assert ctrl.n == 4
