"""Approach corridors, the docking order and the payload's footprint (fleetd/control/docking)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleetd.control.assign import slots
from fleetd.control.docking import (
    Corridor,
    _check_order,
    approaches,
    bodies,
    body_distances,
    footprint,
    segment_distance,
)
from fleetd.control.tasks.separation import signed_distance
from fleetd.errors import JobError
from fleetd.geometry import Circle, closest_all

PENTAGON = np.array([[1.5, 0.0], [0.463525, 1.426585], [-1.213525, 0.881678],
                     [-1.213525, -0.881678], [0.463525, -1.426585], [0.0, 0.0]])
SQUARE = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
OFF = 0.3
KW = {"length": 1.0, "clear": 1.0, "safety": 0.4}


def spots_of(shape: np.ndarray, pose=(0.0, 0.0, 0.0)) -> np.ndarray:
    pts = slots(shape, pose)
    return np.column_stack([pts, np.full(len(pts), pose[2])])


def test_bodies_are_centre_behind_offset_point():
    """A spot's body: its centre l behind the offset point along the heading, then the point."""
    b = bodies(np.array([[1.0, 2.0, math.pi / 2]]), np.array([0.3]))
    assert np.allclose(b[0], [[1.0, 1.7], [1.0, 2.0]])
    d = body_distances(b, bodies(np.array([[1.0, 3.0, 0.0]]), np.array([0.3])))
    assert math.isclose(float(d[0, 0]), 1.0)


def test_footprint_holds_every_body_and_a_line_has_an_area():
    """The hull contains every body point, grown by the radius; a line of robots is not flat."""
    rng = np.random.default_rng(1)
    line = np.column_stack([np.linspace(-2, 2, 4), np.zeros(4), np.zeros(4)])
    for sp in (spots_of(PENTAGON, (3, 1, 0.7)), line):
        body = bodies(sp, np.full(len(sp), OFF))
        fp = footprint(body, 0.5)
        d, _ = signed_distance(fp, body.reshape(-1, 2))
        assert np.all(d <= -0.5 + 1e-9)
        probe = body.reshape(-1, 2) + rng.uniform(-0.1, 0.1, (2 * len(sp), 2))
        assert np.all(signed_distance(fp, probe)[0] < 0.0)


def test_corridors_come_in_from_behind_when_clear():
    """Two spots far apart: each corridor is straight behind its spot, driven forwards."""
    sp = np.array([[0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    app = approaches(sp, np.full(2, OFF), **KW)
    for cor in app.corridors:
        assert np.allclose(cor.direction, [-1.0, 0.0])
        assert not cor.reverse
        assert math.isclose(cor.line, 0.0, abs_tol=1e-12)
    assert app.blockers == (frozenset(), frozenset())


def test_a_pentagons_centre_docks_first_and_leaves_last():
    """The centre slot's corridor passes between two vertex slots: they wait for it."""
    sp = spots_of(PENTAGON)
    fp = footprint(bodies(sp, np.full(6, OFF)), 0.55)
    app = approaches(sp, np.full(6, OFF), keepout=(fp,), **KW)
    centre = 5
    assert app.blockers[centre], "the centre's corridor crosses the ring of vertex slots"
    for k in app.blockers[centre]:
        assert centre in app.enter_after[k]  # k docks after the centre
    assert app.exit_after[centre] == app.blockers[centre]  # and the centre leaves after k
    # Its approach point lies outside the footprint, where the routes end.
    d, _ = signed_distance(fp, app.point[centre][None, :])
    assert d[0] >= 0.4


def test_approach_points_keep_out_of_the_footprint_and_the_obstacles():
    """Every corridor keeps safety.individual from the obstacles; its start is outside."""
    sp = spots_of(SQUARE, (0.0, 0.0, 0.3))
    fp = footprint(bodies(sp, np.full(4, OFF)), 0.55)
    obstacles = [Circle(center=(-2.2, 1.6), radius=0.3), Circle(center=(2.4, -0.4), radius=0.3)]

    def clearance(p: np.ndarray) -> np.ndarray:
        return np.asarray(closest_all(obstacles, p)[1].min(axis=0))

    app = approaches(sp, np.full(4, OFF), keepout=(fp,), clearance=clearance, **KW)
    for cor in app.corridors:
        d, _ = signed_distance(fp, np.stack([cor.point, cor.start]))
        assert d.min() >= 0.4
        for a, b in cor.swept:
            pts = a + np.linspace(0, 1, 20)[:, None] * (b - a)
            assert clearance(pts).min() >= 0.4 - 1e-9


def test_spots_walled_in_are_refused_with_the_spot():
    """An obstacle ring around a spot: JobError naming it."""
    sp = np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
    ring = [Circle(center=(1.2 * math.cos(a), 1.2 * math.sin(a)), radius=0.45)
            for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]

    def clearance(p: np.ndarray) -> np.ndarray:
        return np.asarray(closest_all(ring, p)[1].min(axis=0))

    with pytest.raises(JobError, match="no clear approach to slot 0 at \\(0, 0\\)"):
        approaches(sp, np.full(2, OFF), clearance=clearance, **KW)


def test_spots_that_block_each_other_both_ways_are_refused():
    """A cycle in the blocking (j before k before j) has no order: JobError naming the cycle."""
    _check_order((frozenset({1}), frozenset({2}), frozenset()), "slot")  # 0, 1 before 2: fine
    with pytest.raises(JobError, match="slots 0 -> 1 -> 2 -> 0 block each other's approach"):
        _check_order((frozenset({1}), frozenset({2}), frozenset({0})), "slot")


def test_robots_side_by_side_closer_than_clear_still_come_in_from_behind():
    """Parked 0.9 m apart, less than clear: straight corridors along them block nothing.

    The middle one backs in from in front, off its neighbours' waiting points behind.
    """
    sp = np.array([[0.0, -0.9, 0.0], [0.0, 0.0, 0.0], [0.0, 0.9, 0.0]])
    app = approaches(sp, np.full(3, OFF), **KW)
    assert all(not b for b in app.blockers)
    assert np.allclose(app.direction, [[-1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    assert [c.reverse for c in app.corridors] == [False, True, False]


def test_crossing_corridors_are_used_one_at_a_time():
    """Corridors near each other are marked crossing both ways; far ones are not."""
    sp = np.array([[0.0, 0.0, 0.0], [0.0, 1.2, 0.0], [0.0, 10.0, 0.0]])
    app = approaches(sp, np.full(3, OFF), **KW)
    assert 1 in app.crossing[0] and 0 in app.crossing[1]
    assert 2 not in app.crossing[0] and not app.crossing[2]


def test_a_corridor_turns_on_the_spot_only_from_the_side():
    """From behind or in front no arc at the spot; from the side an arc of the offset point."""
    spot = np.array([0.0, 0.0, 0.0])
    centre = np.array([-0.3, 0.0])
    behind = Corridor.of(spot, centre, np.array([-1.0, 0.0]), 1.0, 0.3)
    front = Corridor.of(spot, centre, np.array([1.0, 0.0]), 1.0, 0.3)
    side = Corridor.of(spot, centre, np.array([0.0, 1.0]), 1.0, 0.3)
    assert len(behind.segments) == 2 and not behind.reverse
    assert len(front.segments) == 2 and front.reverse
    assert len(side.segments) > 2 and not side.reverse
    # The run starts L out along the corridor; the approach point is the offset point there.
    assert np.allclose(front.start, centre + np.array([1.0, 0.0]))
    assert np.allclose(front.point, front.start + np.array([0.3, 0.0]))  # facing out


def test_segment_distance():
    """Point to segment distances, ends included."""
    d = segment_distance(np.array([[0.0, 1.0], [-1.0, 0.0], [3.0, 4.0]]),
                         np.array([0.0, 0.0]), np.array([2.0, 0.0]))
    assert np.allclose(d, [1.0, 1.0, math.hypot(1.0, 4.0)])
