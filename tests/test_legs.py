"""Every robot's own way in an individual phase: the states, the order, the docking modes."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fleetd.control.legs import (
    DOCK,
    DONE,
    EXIT,
    EXIT_WAIT,
    ROUTE,
    WAIT,
    YIELD,
    Leg,
    Legs,
)
from fleetd.control.tasks.individual import ALIGN, HOLD, POINT, POSE
from fleetd.errors import ControlError

OFF = 0.3


def leg(spot, exit_point=None, route=(), **kw) -> Leg:
    spot = np.asarray(spot, dtype=float)
    centre = spot.copy()
    centre[:2] -= OFF * np.array([math.cos(spot[2]), math.sin(spot[2])])
    return Leg(spot, True, centre, None if exit_point is None else np.asarray(exit_point, float),
               np.asarray(route, dtype=float).reshape(-1, 2), **kw)


def pose_at(point, heading=0.0):
    """A robot pose whose offset point is ``point``."""
    return [point[0] - OFF * math.cos(heading), point[1] - OFF * math.sin(heading), heading]


def step(legs: Legs, poses) -> tuple[list[str], Any]:
    """One tick: the states after it and the targets (robots see each other's last state)."""
    m = legs.measure(np.asarray(poses, dtype=float))
    t = legs.targets(m, np.full(legs.n, 0.5))
    return list(legs.state), t


def test_a_leg_goes_out_along_its_route_waits_docks_and_is_done():
    """A leg runs exit, route, wait (for the one before it), dock, done, in that order."""
    a = leg((0, 0, 0.0), exit_point=(5, 5), route=[(3, 3), (1, 0)], enter_after=frozenset({1}),
            line=math.pi, reverse=True)  # in from in front, backing in
    b = leg((9, 9, 0.0))
    legs = Legs([a, b], np.full(2, OFF), 0.3, 0.05, math.radians(2.0))
    far = pose_at((0, 9))  # behind its spot, on its run
    states, t = step(legs, [pose_at((5.5, 5.5)), far])
    assert states == [EXIT, DOCK] and t.mode[0] == POINT and np.allclose(t.target[0, :2], (5, 5))
    assert t.rest[0] > 0.0  # passes its way out at speed
    states, t = step(legs, [pose_at((5.1, 5.0)), far])
    assert states[0] == ROUTE and np.allclose(t.target[0, :2], (3, 3)) and t.keepout[0]
    states, _ = step(legs, [pose_at((3.05, 3.0)), far])
    assert states[0] == ROUTE and legs.waypoint[0] == 1
    states, t = step(legs, [pose_at((1.05, 0.0)), far])
    assert states[0] == WAIT and t.mode[0] == POINT and t.rest[0] == 0.0  # b not docked
    states, t = step(legs, [pose_at((1.05, 0.0)), pose_at((9, 9))])
    assert states == [WAIT, DONE] and t.mode[1] == ALIGN  # a sees it at the next tick
    states, t = step(legs, [pose_at((1.05, 0.0)), pose_at((9, 9))])
    assert states == [DOCK, DONE] and t.mode[0] == POSE
    states, _ = step(legs, [pose_at((0.0, 0.0)), pose_at((9, 9))])
    assert states == [DONE, DONE]
    assert legs.measure(np.array([pose_at((0, 0)), pose_at((9, 9))])).all_docked


def test_leaving_waits_for_the_blocking_robot_and_the_crossing_corridor():
    """exit_after: wait until that robot left; exit_crossing: not while it is leaving."""
    a = leg((0, 0, 0.0), exit_point=(0, -2), route=[(5, -5)], exit_after=frozenset({1}))
    b = leg((0, 1, 0.0), exit_point=(0, 3), route=[(5, 5)])
    c = leg((3, 0, 0.0), exit_point=(3, -2), route=[(6, -5)], exit_crossing=frozenset({1}))
    legs = Legs([a, b, c], np.full(3, OFF), 0.3, 0.05, math.radians(2.0))
    here = [pose_at((0, 0)), pose_at((0, 1)), pose_at((3, 0))]
    states, t = step(legs, here)
    assert states == [EXIT_WAIT, EXIT, EXIT_WAIT]  # c: b is using a crossing corridor
    assert t.mode[0] == HOLD and t.mode[2] == HOLD
    states, _ = step(legs, [here[0], pose_at((0, 3.05)), here[2]])
    assert states == [EXIT_WAIT, ROUTE, EXIT]  # a sees b gone at the next tick
    states, _ = step(legs, [here[0], pose_at((0, 3.05)), here[2]])
    assert states == [EXIT, ROUTE, EXIT]


def test_docking_robots_with_crossing_corridors_go_one_after_the_other():
    """Two robots at their approach points, crossing corridors: the second waits."""
    a = leg((0, 0, 0.0), route=[(-1, 0)], enter_crossing=frozenset({1}))
    b = leg((0, 1.2, 0.0), route=[(-1, 1.2)], enter_crossing=frozenset({0}))
    legs = Legs([a, b], np.full(2, OFF), 0.3, 0.05, math.radians(2.0))
    states, _ = step(legs, [pose_at((-1, 0)), pose_at((-1, 1.2))])
    assert states == [DOCK, WAIT]
    states, _ = step(legs, [pose_at((0, 0)), pose_at((-1, 1.2))])
    assert states == [DONE, DOCK]


def test_a_robot_off_its_run_at_the_end_goes_back_and_comes_in_again():
    """At the run's end within the lateral tolerance it turns; beyond, or past, it goes back."""
    a = leg((0, 0, 0.0))
    legs = Legs([a], np.full(1, OFF), 0.3, 0.05, math.radians(2.0))
    centre = a.centre[:2]
    _, t = step(legs, [[centre[0] - 0.5, centre[1], 0.0]])
    assert t.mode[0] == POSE and math.isclose(t.line[0], 0.0)
    _, t = step(legs, [[centre[0] - 0.01, centre[1] + 0.01, 0.3]])
    assert t.mode[0] == ALIGN  # near the place: turn to the heading
    legs = Legs([a], np.full(1, OFF), 0.3, 0.05, math.radians(2.0))
    _, t = step(legs, [[centre[0] - 0.01, centre[1] + 0.2, 0.0]])
    assert t.mode[0] == POSE and math.isclose(t.line[0], math.pi)  # back along the run
    assert t.target[0, 0] < centre[0] - 0.5 and t.reverse[0]
    _, t = step(legs, [[centre[0] - 0.7, centre[1] + 0.1, 0.0]])
    assert t.mode[0] == POSE and math.isclose(t.line[0], 0.0)  # and in again
    _, t = step(legs, [[centre[0] + 0.3, centre[1], 0.0]])
    assert t.mode[0] == POSE and math.isclose(t.line[0], math.pi)  # past its place: back


def test_robots_meeting_on_their_routes_keep_right():
    """Two robots on their routes coming at each other both aim right of their way."""
    a = leg((10, 0, 0.0), route=[(10, 0.0)])
    b = leg((-10, 0, math.pi), route=[(-10, 0.0)])
    legs = Legs([a, b], np.full(2, OFF), 0.3, 0.05, math.radians(2.0))
    legs.state = [ROUTE, ROUTE]
    poses = [pose_at((0, 0)), pose_at((1.5, 0), math.pi)]
    _, t = step(legs, poses)
    assert t.target[0, 1] < -0.1 and t.target[1, 1] > 0.1  # each to its own right
    assert np.allclose(t.weight, YIELD)  # on their routes both give way to the others
    far = [pose_at((0, 0)), pose_at((5.0, 0), math.pi)]
    legs.state = [ROUTE, ROUTE]
    _, t = step(legs, far)
    assert abs(t.target[0, 1]) < 1e-9  # not near: straight on


def test_a_pushed_robot_does_not_turn_back_for_a_waypoint():
    """Beyond a waypoint along the next leg (within twice the radius) counts as passed."""
    a = leg((0, 0, 0.0), route=[(5, 0), (5, 5), (0, 5)])
    legs = Legs([a], np.full(1, OFF), 0.3, 0.05, math.radians(2.0))
    legs.state = [ROUTE]
    step(legs, [pose_at((5.2, 0.4))])  # 0.45 m from (5, 0), past it towards (5, 5)
    assert legs.waypoint[0] == 1
    legs = Legs([a], np.full(1, OFF), 0.3, 0.05, math.radians(2.0))
    legs.state = [ROUTE]
    step(legs, [pose_at((4.6, -0.2))])  # 0.45 m short of it: not passed
    assert legs.waypoint[0] == 0


def test_waits_for_robots_that_do_not_exist_are_refused():
    """A leg waiting for itself or for a robot out of range: ControlError."""
    with pytest.raises(ControlError, match="waits for robots"):
        Legs([leg((0, 0, 0), enter_after=frozenset({3}))], np.full(1, OFF), 0.3, 0.05, 0.03)
    with pytest.raises(ControlError, match="waits for robots"):
        Legs([leg((0, 0, 0), exit_after=frozenset({0}))], np.full(1, OFF), 0.3, 0.05, 0.03)
