"""How robots get into their spots and out of them: approach corridors, the order, the footprint.

Pure geometry (numpy, no I/O). A *spot* is where a robot stands at the end of a leg: a slot at
the pickup, a slot at the drop or a parking spot, given as its offset point ``s`` [m], its
heading ``theta`` [rad] and the robot's offset ``l`` [m]; the robot's *body* there is its centre
``c = s - l h(theta)`` and its offset point ``s``.

Each spot gets a **corridor** (:class:`Corridor`, :func:`approaches`): a direction ``o`` out of
the spot along which the robot's centre runs straight into its place ``c`` (over ``L``, at least
``jobs.approach``), facing the way it goes when that is within 90 deg of the spot's heading
(from behind, from the side), else backing in (from in front); then it turns to the spot's
heading. The run starts at the *approach point* (the offset point there), where the robot's
route ends; leaving the spot, the robot goes out the same way. The direction is chosen among 24
around the spot:

1. the corridor (the centre's run, the offset point's run, the offset point's arc as the
   robot turns on the spot) keeps ``safety.individual`` from every obstacle, and its start
   lies at least ``safety.individual`` (plus 5 cm) outside the payload's footprint, where the
   robots' routes may go (else a longer run, up to 4 ``L``);
2. fewest waiting spots of other robots (their approach points) near the corridor: a robot
   waiting there could block it for good;
3. fewest other spots whose body lies within ``clear`` of the corridor (a robot standing there
   blocks it; see the order below); for two spots already nearer each other than ``clear``
   (robots parked close), within 0.95 of their distance;
4. then the least turn on the spot (none from behind, where the robot drives in forwards, or
   from in front, where it backs in, a little dearer) and a short ``L``.

The **order**: when another spot ``k`` blocks spot ``j``'s corridor, the robot for ``j`` docks
before the robot for ``k`` may leave its approach point (:attr:`Approaches.enter_after`), and,
leaving, the robot in ``j`` waits until the robot in ``k`` has left (:attr:`Approaches.exit_after`):
a pentagon's centre robot goes in first and comes out last. Spots that block each other's
corridors both ways cannot be ordered: :class:`~fleetd.errors.JobError`. Two corridors that
come within ``clear`` plus both robots' offsets of each other are never used at once
(:attr:`Approaches.crossing`): one robot docks (or leaves) after the other.

The payload's **footprint** (:func:`footprint`) is the convex hull of the robots' bodies in
their slots, grown by the separation less ``safety.individual``: the robots' routes go around
it and, on their routes, their offset points keep ``safety.individual`` out of it (so the
separation from every docked robot); a robot enters it only along its own corridor, into its
own slot, and leaves it the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from fleetd.control.tasks.base import Array
from fleetd.control.tasks.separation import signed_distance
from fleetd.errors import JobError
from fleetd.geometry import convex_hull

DIRECTIONS = 24
"""Approach directions tried around each spot."""
STEP = 0.1
"""Spacing of the points a corridor is checked at [m]."""
FOOTPRINT_RADIUS = 0.05
"""Each body point of the footprint's hull is a disc of this radius [m] (a line has an area)."""
APPROACH_MARGIN = 0.05
"""An approach point lies at least ``safety.individual`` plus this outside the footprint [m]."""
LONGER = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
REVERSE_COST = 0.3
"""What backing in costs against a turn on the spot [rad]: the robot, coming in along its
route, turns round at the approach point first."""
"""Multiples of ``jobs.approach`` tried when the approach point would lie in the footprint or
near an obstacle (a slot inside the payload, a pentagon's centre)."""

NEAR_SHARE = 0.95
"""Two spots nearer than ``clear`` (robots parked close) block each other's corridor only
where it comes nearer than this share of their distance [m/m]."""

Clearance = Callable[[Array], Array]
"""``clearance(points (k, 2)) -> (k,)``: distance of each point to the nearest obstacle [m]."""


def bodies(spots: Array, offset: Array) -> Array:
    """``(m, 2, 2)``: per spot the robot's centre (``[:, 0]``) and offset point (``[:, 1]``) [m]."""
    s = np.asarray(spots, dtype=float)
    h = np.column_stack([np.cos(s[:, 2]), np.sin(s[:, 2])])
    return np.stack([s[:, :2] - np.asarray(offset, dtype=float)[:, None] * h, s[:, :2]], axis=1)


def body_distances(a: Array, b: Array) -> Array:
    """``(m, m)``: least distance between the body points of ``a[i]`` and ``b[j]`` [m].

    ``a``, ``b``: ``(m, 2, 2)`` bodies (:func:`bodies`).
    """
    d = a[:, None, :, None, :] - b[None, :, None, :, :]
    return np.asarray(np.hypot(d[..., 0], d[..., 1]).min(axis=(2, 3)))


def segment_distance(p: Array, a: Array, b: Array) -> Array:
    """Distance of points ``p`` ``(k, 2)`` to the segment ``a``-``b`` [m]."""
    ab = b - a
    den = float(ab @ ab)
    t = np.zeros(len(p)) if den <= 0.0 else np.clip((p - a) @ ab / den, 0.0, 1.0)
    q = a + t[:, None] * ab
    return np.asarray(np.hypot(*(p - q).T))


def _samples(a: Array, b: Array) -> Array:
    k = max(2, math.ceil(float(np.hypot(*(b - a))) / STEP) + 1)
    return np.asarray(a + np.linspace(0.0, 1.0, k)[:, None] * (b - a))


def footprint(body: Array, radius: float = FOOTPRINT_RADIUS) -> Array:
    """The payload's footprint: the convex hull of the robots' bodies in their slots.

    Args:
        body: ``(m, 2, 2)`` the bodies (:func:`bodies`) [m].
        radius: every body point counts as a disc of this radius (a line of robots still has
            an area; the job grows it by the separation less ``safety.individual``) [m].

    Returns:
        Counter-clockwise vertices ``(k, 2)`` [m].
    """
    pts = np.asarray(body, dtype=float).reshape(-1, 2)
    a = 2.0 * math.pi * (np.arange(16) + 0.5) / 16
    ring = radius / math.cos(math.pi / 16) * np.column_stack([np.cos(a), np.sin(a)])
    cloud = (pts[:, None, :] + ring[None]).reshape(-1, 2)
    return np.asarray(cloud[convex_hull(cloud)])


@dataclass(frozen=True)
class Corridor:
    """One way into a spot (and out of it), as the dock law drives it.

    The robot's centre runs straight along ``-direction`` from ``start`` to its place ``c``,
    facing that way (or, ``reverse``, facing back), so its offset point runs from ``point``
    to ``c + l f`` (``f`` the facing); there the robot turns to the spot's heading.

    Attributes:
        direction: ``(2,)`` unit vector ``o`` from the spot out along the corridor.
        length: the centre's straight run ``L`` [m].
        reverse: the robot arrives backwards (it comes from in front of the spot).
        start: ``(2,)`` where the centre's run starts, ``c + L o`` [m].
        point: ``(2,)`` the approach point: the offset point there [m].
        segments: the segments the body sweeps (the centre's run, the offset point's run, its
            arc as the robot turns on the spot) ``[(2, 2), ...]`` [m].
        ring: the offset point's circle about the start, where the robot may turn whichever
            way it came (``[(2, 2), ...]`` [m]).
    """

    direction: Array
    length: float
    reverse: bool
    start: Array
    point: Array
    segments: list[Array]
    ring: list[Array]

    @property
    def swept(self) -> list[Array]:
        """:attr:`segments` and :attr:`ring`: everything the body may sweep."""
        return [*self.segments, *self.ring]

    @classmethod
    def of(cls, spot: Array, centre: Array, o: Array, length: float, offset: float) -> Corridor:
        """The corridor of the spot ``(3,)`` (its centre ``(2,)``) along ``o`` (``L`` [m])."""
        u = -o  # the way in
        travel = math.atan2(float(u[1]), float(u[0]))
        reverse = math.cos(travel - float(spot[2])) < 0.0
        face = o if reverse else u
        start = centre + length * o
        point = start + offset * face
        segs = [np.stack([start, centre]), np.stack([point, centre + offset * face])]
        # The robot may reach the start facing any way and turn there: its offset point's
        # circle about the start.
        k = max(8, math.ceil(2.0 * math.pi * offset / STEP))
        phi = 2.0 * math.pi * np.arange(k + 1) / k
        circle = start + offset * np.column_stack([np.cos(phi), np.sin(phi)])
        ring = [circle[i: i + 2] for i in range(k)]
        arrive = travel + (math.pi if reverse else 0.0)
        turn = math.remainder(float(spot[2]) - arrive, 2.0 * math.pi)
        if abs(turn) > 1e-6:
            k = max(2, math.ceil(abs(turn) * offset / STEP) + 1)
            phi = arrive + np.linspace(0.0, turn, k)
            arc = centre + offset * np.column_stack([np.cos(phi), np.sin(phi)])
            segs += [arc[i: i + 2] for i in range(len(arc) - 1)]
        return cls(o, length, reverse, start, point, segs, ring)

    @property
    def line(self) -> float:
        """The direction of the run in [rad] (``-o``)."""
        return math.atan2(-float(self.direction[1]), -float(self.direction[0]))


@dataclass(frozen=True)
class Approaches:
    """The chosen corridor of every spot and the order they impose.

    Attributes:
        corridors: one per spot.
        blockers: per spot ``j``, the spots whose body lies within ``clear`` of ``j``'s
            corridor.
        crossing: per spot ``j``, the spots whose corridor comes within ``clear`` plus both
            robots' offsets of ``j``'s: two robots never use them at once (one docks, or
            leaves, after the other).
    """

    corridors: tuple[Corridor, ...]
    blockers: tuple[frozenset[int], ...]
    crossing: tuple[frozenset[int], ...] = ()

    @property
    def direction(self) -> Array:
        """``(m, 2)`` unit vectors from each spot out along its corridor."""
        return np.array([c.direction for c in self.corridors]).reshape(-1, 2)

    @property
    def point(self) -> Array:
        """``(m, 2)`` the approach points [m]."""
        return np.array([c.point for c in self.corridors]).reshape(-1, 2)

    @property
    def enter_after(self) -> tuple[frozenset[int], ...]:
        """Per spot ``k``, the spots docked before ``k``'s robot leaves its approach point.

        Those ``j`` with ``k`` in ``blockers[j]``.
        """
        m = len(self.blockers)
        return tuple(
            frozenset(j for j in range(m) if k in self.blockers[j]) for k in range(m)
        )

    @property
    def exit_after(self) -> tuple[frozenset[int], ...]:
        """Per spot ``j``, the spots whose robot must have left before ``j``'s robot leaves."""
        return self.blockers

    def waiting_body(self, j: int) -> Array:
        """``(2, 2)``: a robot waiting at ``j``'s approach point: its centre and offset point."""
        c = self.corridors[j]
        return np.stack([c.start, c.point])

    def reindexed(self, order: Sequence[int], robot_of: Sequence[int]) -> Approaches:
        """The spots in ``order`` (``order[i]``: robot ``i``'s spot), blockers as robots.

        ``robot_of[j]`` is the robot of spot ``j``.
        """
        return Approaches(
            tuple(self.corridors[j] for j in order),
            tuple(frozenset(robot_of[k] for k in self.blockers[j]) for j in order),
            tuple(frozenset(robot_of[k] for k in self.crossing[j]) for j in order)
            if self.crossing else (),
        )


def _near(points: Array, segs: list[Array]) -> Array:
    """Least distance of each point ``(k, 2)`` to any of the segments [m]."""
    return np.min([segment_distance(points, s[0], s[1]) for s in segs], axis=0)


def approaches(
    spots: Array,
    offset: Array,
    *,
    length: float,
    clear: float,
    safety: float,
    clearance: Clearance | None = None,
    keepout: Sequence[Array] = (),
    what: str = "slot",
) -> Approaches:
    """Choose every spot's corridor (module docstring).

    Args:
        spots: ``(m, 3)`` offset point ``x, y`` [m] and heading [rad] of each spot.
        offset: ``(m,)`` the offset ``l`` of the robot each spot is for [m].
        length: the approach length ``L`` [m] (``jobs.approach``).
        clear: a body point this close to a corridor blocks it [m] (the separation plus a
            margin).
        safety: ``safety.individual`` [m]: corridors keep it from the obstacles, approach
            points from the footprint.
        clearance: distance to the obstacles of points ``(k, 2)`` [m]; None: no obstacles.
        keepout: the footprint polygons (convex, CCW).
        what: the spots' name in error messages (``slot``, ``parking spot``).

    Raises:
        JobError: a spot has no approach clear of the obstacles and the footprint, or the
            spots block each other's corridors both ways.
    """
    sp = np.asarray(spots, dtype=float)
    off = np.asarray(offset, dtype=float)
    m = len(sp)
    body = bodies(sp, off)
    others = [np.flatnonzero(np.arange(m) != j) for j in range(m)]
    # Spots nearer each other than ``clear`` block a corridor only where it comes nearer still.
    limit = np.minimum(clear, NEAR_SHARE * body_distances(body, body))
    # Every feasible candidate of every spot: (corridor, blockers, cost).
    cands: list[list[tuple[Corridor, frozenset[int], float]]] = []
    for j in range(m):
        back = sp[j, 2] + math.pi
        opts = []
        for k in range(DIRECTIONS):
            phi = back + 2.0 * math.pi * k / DIRECTIONS
            o = np.array([math.cos(phi), math.sin(phi)])
            turn = abs(math.asin(max(-1.0, min(1.0, math.sin(phi - back)))))  # 0 .. pi/2
            for mult in LONGER:
                cor = Corridor.of(sp[j], body[j, 0], o, length * mult, float(off[j]))
                if not _clear(cor, safety, clearance, keepout):
                    continue
                pts = body[others[j]].reshape(-1, 2)
                near = _near(pts, cor.segments).reshape(-1, 2).min(axis=1) < limit[j, others[j]]
                blockers = frozenset(others[j][near].tolist())
                cost = turn + 0.2 * (mult - 1.0) + (REVERSE_COST if cor.reverse else 0.0)
                opts.append((cor, blockers, cost))
                break
        if not opts:
            raise JobError(
                f"no clear approach to {what} {j} at ({sp[j, 0]:g}, {sp[j, 1]:g}): obstacles "
                "or the payload's footprint on every side"
            )
        cands.append(opts)
    pick = []
    for c in cands:
        first = [(len(block), cost) for _, block, cost in c]
        pick.append(min(range(len(c)), key=first.__getitem__))
    # Then keep the corridors off the other spots' waiting points: one spot at a time, each
    # seeing the others' latest choice, until nothing changes.
    def waiting(j: int) -> Array:
        cor = cands[j][pick[j]][0]
        return np.stack([cor.start, cor.point])

    for _ in range(2 * m + 2):
        changed = False
        for j, c in enumerate(cands):
            wpts = np.vstack([waiting(k) for k in others[j].tolist()])
            scores = [
                (int(np.count_nonzero(_near(wpts, cor.swept) < clear)), len(block), cost)
                for cor, block, cost in c
            ]
            best = min(range(len(c)), key=scores.__getitem__)
            if scores[best] < scores[pick[j]]:
                pick[j], changed = best, True
        if not changed:
            break
    chosen = [c[p] for c, p in zip(cands, pick, strict=True)]
    cors = tuple(c[0] for c in chosen)
    swept = [np.vstack([_samples(sg[0], sg[1]) for sg in cor.swept]) for cor in cors]
    crossing = tuple(
        frozenset(k for k in others[j].tolist()
                  if float(_near(swept[k], cors[j].swept).min()) < clear + off[j] + off[k])
        for j in range(m)
    )
    result = Approaches(cors, tuple(c[1] for c in chosen), crossing)
    _check_order(result.blockers, what)
    return result


def _clear(
    cor: Corridor, safety: float, clearance: Clearance | None, keepout: Sequence[Array]
) -> bool:
    """Whether a corridor keeps ``safety`` from the obstacles and starts out of the footprint."""
    if clearance is not None:
        pts = np.vstack([_samples(s[0], s[1]) for s in cor.swept])
        if float(np.min(clearance(pts))) < safety:
            return False
    for poly in keepout:
        d, _ = signed_distance(poly, np.stack([cor.point, cor.start]))
        if float(d.min()) < safety + APPROACH_MARGIN:
            return False
    return True


def _check_order(blockers: tuple[frozenset[int], ...], what: str) -> None:
    """Raise :class:`JobError` when the spots' blocking has a cycle (no docking order)."""
    m = len(blockers)
    state = [0] * m  # 0 new, 1 on the stack, 2 done

    def visit(j: int, path: list[int]) -> None:
        state[j] = 1
        for k in sorted(blockers[j]):
            if state[k] == 1:
                cyc = [*path[path.index(k):], k] if k in path else [j, k]
                names = " -> ".join(str(x) for x in cyc)
                raise JobError(
                    f"the {what}s {names} block each other's approach: no order lets every "
                    "robot in (the shape is too tight for the robots' separation)"
                )
            if state[k] == 0:
                visit(k, [*path, k])
        state[j] = 2

    for j in range(m):
        if state[j] == 0:
            visit(j, [j])


__all__ = [
    "Approaches",
    "Corridor",
    "approaches",
    "bodies",
    "body_distances",
    "footprint",
    "segment_distance",
]
