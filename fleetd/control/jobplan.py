"""A transport job, checked and planned before anything moves (``docs/jobs.md``).

Pure (numpy, scipy; no I/O, no clocks). :func:`plan_job` takes a :class:`Job` (the payload at
the pickup goes to the drop), the config and every robot's pose, and either returns the
:class:`JobPlan` that :class:`~fleetd.control.jobs.JobRunner` runs, or raises
:class:`~fleetd.errors.JobError` with the reason:

1. the pickup and the drop lie in the workspace and at least ``safety.team`` from every
   obstacle, and the site's map (``map:``) does not refuse them (as a goal must); every slot
   there (the formation's offset points, :func:`fleetd.control.assign.slots`) lies outside the
   obstacles and the map's blocked cells, at least ``safety.individual`` from them; no robot
   stands (centre or offset point) in a blocked cell of the map;
2. the assignment (:func:`fleetd.control.assign.assign`) over each robot's path lengths to
   each slot, around the obstacles with the individual clearance plus ``jobs.route_margin``
   (with a map: the grid planner's, :class:`~fleetd.control.gridplan.GridPlanner`, on the map
   with the obstacles burned in, built once per plan; straight lines with ``planner: none``):
   a robot with no path to any slot, or no assignment that gives every robot a reachable slot,
   refuses the job; the robots in their slots must stand at least ``safety.individual`` apart
   (centres and offset points);
3. the payload's footprint at the pickup and at the drop (the hull of the robots' bodies in
   their slots grown by ``jobs.separation - safety.individual``, so that a robot keeping
   ``safety.individual`` out of it keeps the separation from the docked robots,
   :func:`fleetd.control.docking.footprint`); a robot parked inside one refuses the job;
4. every spot's approach and the docking order (:func:`fleetd.control.docking.approaches`):
   the slots at the pickup and at the drop and the parking spots (where the robots stand),
   each corridor ``safety.individual`` from the obstacles and the map's blocked cells;
5. every robot's route (the planner with the individual clearance ``safety.individual``
   plus ``jobs.route_margin``) from its way out of its spot to its target's approach point,
   around the obstacles, the map (the grid planner with the footprint and the circles burned
   into a copy of the plan's map), the footprint and the other robots' spots and waiting
   points; with ``park: stay`` every back-off point ``safety.individual`` from the obstacles
   and the map's blocked cells;
6. the carry: the team planner's path from the pickup to the drop (``planner: visibility``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fleetd.control import assign as asg
from fleetd.control import docking as dk
from fleetd.control.legs import Leg
from fleetd.control.planner import Plan, TeamPlanner, goal_refusal, place_refusal
from fleetd.control.tasks.base import Array
from fleetd.control.tasks.separation import CENTRE_SHARE, signed_distance
from fleetd.errors import ControlError, JobError, PlanningError
from fleetd.geometry import Circle, Obstacle, Polygon, closest_all

if TYPE_CHECKING:
    from fleetd.config import FleetConfig
    from fleetd.control.gridplan import GridPlanner
    from fleetd.gridmap import GridMap

Pose = tuple[float, float, float]
"""``(x [m], y [m], theta [rad])``."""

PARKS = ("start", "stay")
"""``park``: ``start`` (back to the parking spots), ``stay`` (back off the payload)."""
CLEAR_MARGIN = 0.1
"""A body point closer than the separation plus this to a corridor blocks it [m]."""
END_MARGIN = 0.02
"""A route's circle around another robot's spot keeps this much off the route's ends [m]."""
MIN_ZONE = 0.05
"""Smaller circles are left out of a route's map [m]."""
SEPARATION_SHARE = 0.95
"""A pair that starts or ends closer than ``jobs.separation`` keeps this share of that distance
(so that its rows hold where it stands and where it must go) [m/m]."""


def _pose_dict(p: Pose) -> dict[str, float]:
    return {"x": round(p[0], 6), "y": round(p[1], 6), "theta_deg": round(math.degrees(p[2]), 6)}


def _xy(p: Array | Pose) -> str:
    return f"({float(p[0]):g}, {float(p[1]):g})"


@dataclass(frozen=True)
class Job:
    """A transport job: the payload at ``pickup`` goes to ``drop``.

    Attributes:
        pickup: ``(x [m], y [m], theta [rad])``: the formation's centroid and heading where the
            payload is picked up (the slots: :func:`fleetd.control.assign.slots`).
        drop: the same where it is put down.
        park: ``start`` (the robots go back to where they stood) or ``stay`` (they back off).
        id: the operator's name for the job, or None.

    Raises:
        JobError: a pose that is not three finite numbers, or an unknown ``park``.
    """

    pickup: Pose
    drop: Pose
    park: str = "start"
    id: str | None = None

    def __post_init__(self) -> None:
        for name in ("pickup", "drop"):
            p = getattr(self, name)
            try:
                vals = tuple(float(v) for v in p)
            except (TypeError, ValueError):
                raise JobError(
                    f"job {name} must be (x [m], y [m], theta [rad]), got {p!r}"
                ) from None
            if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
                raise JobError(f"job {name} must be three finite numbers, got {p!r}")
            object.__setattr__(self, name, vals)
        if self.park not in PARKS:
            raise JobError(f"job park must be 'start' or 'stay', got {self.park!r}")

    @classmethod
    def from_msg(cls, msg: Any) -> Job:
        """The job of a parsed :class:`~fleetd.runtime.keys.JobMsg` (not a cancel).

        Raises:
            JobError: the message is a cancel.
        """
        if getattr(msg, "cancel", None):
            raise JobError("a cancel is not a job")
        p, d = msg.pickup, msg.drop
        return cls(
            (p.x, p.y, math.radians(p.theta_deg)),
            (d.x, d.y, math.radians(d.theta_deg)),
            msg.park or "start",
            msg.id,
        )

    def as_dict(self) -> dict[str, Any]:
        """``{id, pickup: {x, y, theta_deg}, drop: {...}, park}`` (JSON-ready)."""
        return {
            "id": self.id,
            "pickup": _pose_dict(self.pickup),
            "drop": _pose_dict(self.drop),
            "park": self.park,
        }


@dataclass(frozen=True)
class PhasePlan:
    """One individual phase's plan.

    Attributes:
        legs: every robot's leg (:class:`~fleetd.control.legs.Leg`), config order.
        separation: ``(n, n, 2, 2)`` the separations of the robots' body points [m]
            (:meth:`~fleetd.control.tasks.separation.RobotSeparation.set_separation`).
        keepout: the footprint the robots keep out of on their routes (none: empty).
    """

    legs: tuple[Leg, ...]
    separation: Array
    keepout: tuple[Array, ...]


@dataclass(frozen=True)
class JobPlan:
    """A validated, planned job (:func:`plan_job`).

    Attributes:
        job: the job.
        starts: ``(n, 3)`` the robots' poses when it was planned [m, m, rad] (their parking
            spots for ``park: start``).
        pickup_slots: ``(n, 2)`` the slots at the pickup, shape order [m].
        drop_slots: ``(n, 2)`` the slots at the drop, shape order [m].
        assignment: robot ``i`` takes slot ``assignment.slot_of[i]``.
        travel: the assignment's travel as optimised [m]: path lengths around the obstacles
            (``planner: visibility``; on the site's map with ``map:``) or straight lines
            (``planner: none``); the optimum.
        straight: the assignment's straight-line travel, offset points to slots [m].
        straight_optimum: the least straight-line travel of any assignment [m].
        carry: the carry's waypoints ``(x, y, theta)`` [m, m, rad] (the drop last).
        carry_plan: the planner's plan of the carry, or None (``planner: none``).
        assemble: the ASSEMBLE phase.
        ret: the RETURN phase.
        footprints: the payload's footprint at the pickup and at the drop ``(k, 2)`` [m].
        costs: ``(n, n)`` the cost matrix the assignment minimised: robot ``i``'s offset
            point to slot ``j`` [m] (on the map with ``map:``, inf without a path).
    """

    job: Job
    starts: Array
    pickup_slots: Array
    drop_slots: Array
    assignment: asg.Assignment
    travel: float
    straight: float
    straight_optimum: float
    carry: tuple[Pose, ...]
    carry_plan: Plan | None
    assemble: PhasePlan
    ret: PhasePlan
    footprints: tuple[Array, Array]
    costs: Array

    def as_dict(self, ids: list[str]) -> dict[str, Any]:
        """The plan's figures, JSON-ready (``ids``: the robot ids, config order)."""
        return {
            "job": self.job.as_dict(),
            "assignment": {r: int(j) for r, j in zip(ids, self.assignment.slot_of, strict=True)},
            "travel_m": round(self.travel, 4),
            "straight_m": round(self.straight, 4),
            "straight_optimum_m": round(self.straight_optimum, 4),
            "pickup_slots": np.round(self.pickup_slots, 4).tolist(),
            "drop_slots": np.round(self.drop_slots, 4).tolist(),
            "carry": None if self.carry_plan is None else self.carry_plan.as_dict(),
            "routes_m": {
                "assemble": [round(leg.length(), 4) for leg in self.assemble.legs],
                "return": [round(leg.length(), 4) for leg in self.ret.legs],
            },
        }


class _Site:
    """What the plan reads from the config: the map, the distances, the robots."""

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.ids = config.robot_ids()
        self.n = len(self.ids)
        self.shape = np.asarray(config.formation.shape, dtype=float)
        self.offset = np.array([config.robot_params(i).offset for i in range(self.n)])
        self.obstacles: list[Obstacle] = config.obstacle_shapes()
        self.individual = float(config.safety.individual)
        self.separation = max(float(config.jobs.separation), self.individual)
        self.clear = self.separation + CLEAR_MARGIN
        self.route_margin = float(config.jobs.route_margin)
        self.approach = float(config.jobs.approach)
        self.planned = config.planner == "visibility"
        self.sides = int(config.planning.circle_sides)
        self.grow = self.individual + self.route_margin
        self.grid: GridMap | None = config.grid_map()
        self.grid_planner: GridPlanner | None = None
        self.map_planner: TeamPlanner | None = None
        if self.planned and self.grid is not None:
            # The map and the configured obstacles, built once per plan: a point (no shape)
            # whose cells keep grow from both; the ends are refused only in a blocked cell or
            # outside the map (the distances are this module's checks, with their reasons).
            from fleetd.control.gridplan import GridPlanner  # numba: only with a map

            self.grid_planner = GridPlanner(self.grid, self.obstacles, 0.0, 0.0, self.grow,
                                            np.zeros((1, 2)))
        elif self.planned:
            self.map_planner = TeamPlanner(self.obstacles, self.individual, self.route_margin,
                                           self.sides)

    def on_map(self) -> str:
        """``the map FILE`` (for the reasons); empty without a map."""
        return "" if self.grid is None else f"the map {self.grid.path}"

    def path(self, start: Array, goal: Array, extra: Sequence[Obstacle]) -> Array:
        """The planner's path ``(k, 2)`` [m] around the map, the obstacles and ``extra``.

        Raises:
            PlanningError: no path.
        """
        if self.grid_planner is not None:
            return self.grid_planner.with_shapes(extra).path(start.tolist(), goal.tolist())
        planner = TeamPlanner([*self.obstacles, *extra], self.individual, self.route_margin,
                              self.sides)
        return np.asarray(planner.path(start.tolist(), goal.tolist()), dtype=float)

    def points(self, poses: Array) -> Array:
        """Offset points ``(n, 2)`` of poses ``(n, 3)`` [m]."""
        h = np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
        return np.asarray(poses[:, :2] + self.offset[:, None] * h)

    def clearance(self, pts: Array) -> Array:
        """Distance of each point ``(k, 2)`` to the obstacles and the map [m] (inf: none).

        The map's part is its clearance (from below), 0 in a blocked cell.
        """
        pts = np.asarray(pts, dtype=float).reshape(-1, 2)
        out = np.full(len(pts), math.inf)
        if self.obstacles:
            _, dist = closest_all(self.obstacles, pts)
            out = np.asarray(dist.min(axis=0))
        if self.grid is not None:
            out = np.minimum(out, self.grid.clearance(pts))
            out[self.grid.blocked_at(pts)] = 0.0
        return out

    def approaches(
        self, spots: Array, offset: Array, keepout: tuple[Array, ...], what: str
    ) -> dk.Approaches:
        """The approaches of ``spots`` (:func:`fleetd.control.docking.approaches`)."""
        return dk.approaches(
            spots, offset, length=self.approach, clear=self.clear, safety=self.individual,
            clearance=self.clearance if self.obstacles or self.grid is not None else None,
            keepout=keepout, what=what,
        )

    def route(
        self, who: str, start: Array, goal: Array, extra: list[Obstacle]
    ) -> Array:
        """Waypoints ``(k, 2)`` [m] from ``start`` to ``goal`` (last) around the map and ``extra``.

        A circle of ``extra`` that would refuse ``start`` or ``goal`` is drawn smaller (left out
        below :data:`MIN_ZONE`). Without a path around everything the other robots' circles
        are left out (the separation rows keep the robots apart on the way).

        With a map (``map:``) the route is the grid planner's
        (:class:`~fleetd.control.gridplan.GridPlanner`: A* on the map with the obstacles and
        ``extra`` burned in, every cell it crosses ``grow`` from all of them), else the
        visibility planner's around the obstacles and ``extra``.

        Raises:
            JobError: no path around the obstacles, the map and the footprint.
        """
        if not self.planned:
            return np.asarray(goal, dtype=float)[None, :]
        grow = self.grow
        keep: list[Obstacle] = []
        for o in extra:
            if not isinstance(o, Circle):
                keep.append(o)
                continue
            ends = min(float(np.hypot(*(np.asarray(o.center) - e))) for e in (start, goal))
            r = min(o.radius, ends - grow - END_MARGIN)
            if r >= MIN_ZONE:
                keep.append(Circle(center=o.center, radius=r))
        polygons = [o for o in keep if not isinstance(o, Circle)]
        for shapes in (keep, polygons):
            try:
                path = self.path(start, goal, shapes)
                return np.asarray(path[1:], dtype=float)
            except PlanningError:
                continue
        where = "" if self.grid is None else f"the blocked cells of {self.on_map()}, "
        raise JobError(
            f"no route for robot {who} from {_xy(start)} to {_xy(goal)} that keeps its offset "
            f"point {grow:g} m (safety.individual + jobs.route_margin) from {where}the "
            "obstacles and the payload's footprint"
        )


def _check_place(site: _Site, name: str, pose: Pose) -> None:
    cfg = site.config
    x, y, _ = pose
    why = place_refusal(cfg.workspace, site.obstacles, cfg.safety.team, x, y)
    if why is not None:
        raise JobError(f"the {name} {why}")
    if site.grid is not None:  # as the map refuses a goal (the daemon checks it first, too)
        # the formation's fit there is the slots' check (each slot named)
        why = goal_refusal(site.grid, pose, cfg.safety.team, site.individual, np.zeros((0, 2)))
        if why is not None:
            raise JobError(f"the {name} {why}")


def _map_refusal(site: _Site, what: str, p: Array, least: float, why: str) -> None:
    """Refuse a point ``p`` [m] in a blocked cell of the map or closer than ``least`` [m]."""
    if site.grid is None:
        return
    q = np.asarray(p, dtype=float).reshape(1, 2)
    if not bool(site.grid.inside(q)[0]):
        raise JobError(f"{what} {_xy(p)} lies outside {site.on_map()}")
    if bool(site.grid.blocked_at(q)[0]):
        raise JobError(f"{what} {_xy(p)} lies in a blocked cell of {site.on_map()}")
    d = float(site.grid.clearance(q)[0])
    if d < least:
        raise JobError(
            f"{what} {_xy(p)} is {d:.3f} m from a blocked cell of {site.on_map()}, closer "
            f"than {why} = {least:g} m"
        )


def _check_slots(site: _Site, name: str, slot_pts: Array) -> None:
    for j, p in enumerate(slot_pts):
        for k, o in enumerate(site.obstacles):
            d = o.distance(p)
            if d <= 0.0:
                raise JobError(f"slot {j} at the {name} {_xy(p)} lies inside obstacle {k}")
            if d < site.individual:
                raise JobError(
                    f"slot {j} at the {name} {_xy(p)} is {d:.3f} m from obstacle {k}, closer "
                    f"than safety.individual = {site.individual} m"
                )
        _map_refusal(site, f"slot {j} at the {name}", p, site.individual, "safety.individual")


def _check_parked(site: _Site, start_pts: Array, starts: Array) -> None:
    """A robot whose centre or offset point stands in a blocked cell of the map: refused."""
    for i in range(site.n):
        for part, p in (("offset point", start_pts[i]), ("centre", starts[i, :2])):
            _map_refusal(site, f"robot {site.ids[i]}'s {part} at its parking spot", p, 0.0, "")


def _check_back_off(site: _Site, ret: PhasePlan) -> None:
    """``park: stay``: refuse a back-off point too near an obstacle or the map.

    Within ``safety.individual`` of an obstacle or a blocked cell the robot could not get
    there (its avoidance rows keep it that far).
    """
    pts = np.array([leg.spot[:2] for leg in ret.legs])
    cl = site.clearance(pts)
    for i in range(site.n):
        if site.grid is not None:
            _map_refusal(site, f"robot {site.ids[i]}'s back-off point at the drop", pts[i],
                         site.individual, "safety.individual")
        if cl[i] < site.individual:
            raise JobError(
                f"robot {site.ids[i]}'s back-off point at the drop {_xy(pts[i])} is "
                f"{cl[i]:.3f} m from an obstacle, closer than safety.individual = "
                f"{site.individual} m"
            )


def _check_bodies(site: _Site, name: str, body: Array) -> None:
    d = dk.body_distances(body, body)
    np.fill_diagonal(d, math.inf)
    i, k = (int(v) for v in np.unravel_index(int(np.argmin(d)), d.shape))
    if d[i, k] < site.individual:
        raise JobError(
            f"at the {name} robots {site.ids[i]} and {site.ids[k]} would stand {d[i, k]:.3f} m "
            f"apart (centres and offset points), closer than safety.individual = "
            f"{site.individual} m: the formation is too tight for the robots' offsets"
        )


def _costs(site: _Site, start_pts: Array, slot_pts: Array) -> Array:
    """``(n, n)`` each robot's path length to each slot (offset points) [m]; inf: no path.

    On the map (grid planner), around the obstacles (visibility planner), or straight lines
    (``planner: none``).

    Raises:
        JobError: a robot has no path to any slot.
    """
    if site.grid_planner is not None:
        cost, reasons = asg.path_lengths(site.grid_planner.path, start_pts, slot_pts)
        for i, why in enumerate(reasons):
            if why:
                raise JobError(
                    f"robot {site.ids[i]} has no path to any slot on {site.on_map()} that "
                    f"keeps its offset point {site.grow:g} m (safety.individual + "
                    f"jobs.route_margin) from the map's blocked cells and the obstacles "
                    f"(the planner: {why})"
                )
        return cost
    if site.map_planner is None:
        return asg.straight_lengths(start_pts, slot_pts)
    cost, reasons = asg.path_lengths(site.map_planner.path, start_pts, slot_pts)
    for i, why in enumerate(reasons):
        if why:
            raise JobError(f"robot {site.ids[i]} has no path to any slot: {why}")
    return cost


def _spots(points: Array, heading: float | Array) -> Array:
    th = np.broadcast_to(np.asarray(heading, dtype=float), (len(points),))
    return np.column_stack([points, th])


def _centres(spots: Array, offset: Array) -> Array:
    h = np.column_stack([np.cos(spots[:, 2]), np.sin(spots[:, 2])])
    return np.column_stack([spots[:, :2] - offset[:, None] * h, spots[:, 2]])


def _circles(site: _Site, pairs: Array, turn: Array | None = None) -> list[Obstacle]:
    """A circle around each pair of points ``(m, 2, 2)``: the separation from both [m].

    ``turn``: ``(m,)`` the robots turn there, their offset points sweeping this far beyond the
    points [m] (a robot at its approach point turning to back in).
    """
    r = max(site.separation - site.individual, 1e-3)
    out: list[Obstacle] = []
    for k, pair in enumerate(pairs):
        c = pair.mean(axis=0)
        half = float(np.hypot(*(pair[1] - pair[0]))) / 2.0
        extra = 0.0 if turn is None else float(turn[k])
        out.append(Circle(center=(float(c[0]), float(c[1])), radius=r + half + extra))
    return out


def _polygon(vertices: Array) -> Polygon:
    return Polygon(vertices=tuple((float(x), float(y)) for x, y in vertices))


def _separations(site: _Site, a: Array, b: Array) -> Array:
    """Separations ``(n, n, 2, 2)`` of a phase from bodies ``a`` (start) to ``b`` (end) [m].

    Per pair of robots and body points: ``jobs.separation`` between offset points,
    :data:`~fleetd.control.tasks.separation.CENTRE_SHARE` of it where a centre is one of them,
    and never more than 0.95 of the points' distance where the phase starts or ends.
    """

    def dist(x: Array) -> Array:
        d = x[:, None, :, None, :] - x[None, :, None, :, :]
        return np.asarray(np.hypot(d[..., 0], d[..., 1]))

    share = np.array([[CENTRE_SHARE, CENTRE_SHARE], [CENTRE_SHARE, 1.0]])
    near = np.minimum(dist(a), dist(b))
    sep = np.minimum(site.separation * share, SEPARATION_SHARE * near)
    idx = np.arange(site.n)
    sep[idx, idx] = 0.0
    return np.asarray(np.maximum(sep, 0.0))


@dataclass(frozen=True)
class _Place:
    """Where the robots stand at one end of a phase: their spots and how to get in and out."""

    spots: Array  # (n, 3) per robot: offset point and heading
    approaches: dk.Approaches  # per robot
    footprint: Array | None  # the payload's (slots) or None (parking spots)

    def waiting(self) -> Array:
        """``(n, 2, 2)`` the bodies of robots waiting at the approach points."""
        return np.stack([self.approaches.waiting_body(i) for i in range(len(self.spots))])


def _phase(site: _Site, here: _Place, there: _Place, pose: bool) -> PhasePlan:
    """Every robot's leg from its spot ``here`` to its spot ``there``."""
    off = site.offset
    here_b, there_b = dk.bodies(here.spots, off), dk.bodies(there.spots, off)
    waiting = there.waiting()
    centres = _centres(there.spots, off)
    legs = []
    for i in range(site.n):
        others = [k for k in range(site.n) if k != i]
        extra: list[Obstacle] = []
        for fp in (here.footprint, there.footprint):
            if fp is not None:
                extra.append(_polygon(fp))
        if here.footprint is None:  # the other parking spots (robots may still stand there)
            extra += _circles(site, here_b[others])
        if there.footprint is None:
            extra += _circles(site, there_b[others])
        extra += _circles(site, waiting[others], off[others])
        exit_pt = here.approaches.point[i]
        route = site.route(site.ids[i], exit_pt, there.approaches.point[i], extra)
        cor = there.approaches.corridors[i]
        legs.append(
            Leg(there.spots[i], pose, centres[i], exit_pt, route,
                here.approaches.exit_after[i], there.approaches.enter_after[i], cor.line,
                cor.reverse, here.approaches.crossing[i], there.approaches.crossing[i])
        )
    keep = tuple(fp for fp in (here.footprint, there.footprint) if fp is not None)
    return PhasePlan(tuple(legs), _separations(site, here_b, there_b), keep)


def _back_off(site: _Site, here: _Place) -> PhasePlan:
    """``park: stay``: every offset point ``safety.individual`` out along its corridor."""
    back = here.spots.copy()
    back[:, :2] += site.individual * here.approaches.direction
    centres = _centres(back, site.offset)
    legs = tuple(Leg(back[i], False, centres[i]) for i in range(site.n))
    a, b = dk.bodies(here.spots, site.offset), dk.bodies(back, site.offset)
    return PhasePlan(legs, _separations(site, a, b), ())


def _slot_place(
    site: _Site, slot_pts: Array, heading: float, robot_of: tuple[int, ...], name: str
) -> _Place:
    """The robots in their slots at the pickup or the drop (per robot), with their approaches."""
    slot_of = [0] * site.n
    for j, i in enumerate(robot_of):
        slot_of[i] = j
    spots = _spots(slot_pts[slot_of], heading)
    _check_bodies(site, name, dk.bodies(spots, site.offset))
    # Grown so that a robot keeping safety.individual out of it keeps the separation from the
    # docked robots' bodies.
    fp = dk.footprint(dk.bodies(spots, site.offset),
                      dk.FOOTPRINT_RADIUS + site.separation - site.individual)
    what = "slot" if name == "pickup" else f"slot at the {name}"
    by_slot = site.approaches(_spots(slot_pts, heading), site.offset[list(robot_of)], (fp,), what)
    return _Place(spots, by_slot.reindexed(slot_of, robot_of), fp)


def plan_job(config: FleetConfig, job: Job, poses: Any) -> JobPlan:
    """Validate ``job`` for the robots at ``poses`` and plan it (the module docstring).

    Args:
        config: the fleet config (the map, the shape, ``safety``, ``jobs``, ``planner``).
        job: the job.
        poses: ``(n, 3)`` every robot's pose now [m, m, rad], config order.

    Returns:
        The :class:`JobPlan`.

    Raises:
        JobError: the job cannot be done from here; the reason names what and where.
        ControlError: ``poses`` not an ``(n, 3)`` array of finite numbers.
    """
    site = _Site(config)
    n = site.n
    try:
        starts = np.asarray(poses, dtype=float)
    except (TypeError, ValueError):
        raise ControlError(f"poses must be an ({n}, 3) array of numbers") from None
    if starts.shape != (n, 3) or not np.all(np.isfinite(starts)):
        raise ControlError(f"poses must be a finite ({n}, 3) array [m, m, rad], got {starts.shape}")
    if not isinstance(job, Job):
        raise JobError(f"a job must be a Job, got {type(job).__name__}")
    _check_place(site, "pickup", job.pickup)
    _check_place(site, "drop", job.drop)
    pick = asg.slots(site.shape, job.pickup)
    drop = asg.slots(site.shape, job.drop)
    _check_slots(site, "pickup", pick)
    _check_slots(site, "drop", drop)

    carry_plan: Plan | None = None
    carry: tuple[Pose, ...] = (job.drop,)
    if site.planned:
        try:
            carry_plan = TeamPlanner.from_config(config).plan(job.pickup, [job.drop])
        except PlanningError as exc:
            raise JobError(f"no path for the payload from the pickup to the drop: {exc}") from None
        carry = carry_plan.waypoints

    start_pts = site.points(starts)
    _check_parked(site, start_pts, starts)
    costs = _costs(site, start_pts, pick)
    assignment = asg.assign(costs, [f"robot {r}" for r in site.ids])
    straight = asg.straight_lengths(start_pts, pick)
    robot_of = assignment.robot_of

    at_pick = _slot_place(site, pick, job.pickup[2], robot_of, "pickup")
    at_drop = _slot_place(site, drop, job.drop[2], robot_of, "drop")
    parked_spots = _spots(start_pts, starts[:, 2])
    parked_b = dk.bodies(parked_spots, site.offset).reshape(-1, 2)
    for name, place in (("pickup", at_pick), ("drop", at_drop)):
        if name == "drop" and job.park != "start":
            continue
        assert place.footprint is not None
        sd, _ = signed_distance(place.footprint, parked_b)
        bad = np.flatnonzero(sd.reshape(n, 2).min(axis=1) < 0.0)
        if len(bad):
            raise JobError(
                f"robot {site.ids[int(bad[0])]} stands inside the payload's footprint at the "
                f"{name}: move it out first"
            )
    fps = tuple(p.footprint for p in (at_pick, at_drop) if p.footprint is not None)
    parked = _Place(
        parked_spots,
        site.approaches(parked_spots, site.offset, fps if job.park == "start" else fps[:1],
                        "parking spot"),
        None,
    )
    assemble = _phase(site, parked, at_pick, True)
    if job.park == "start":
        ret = _phase(site, at_drop, parked, True)
    else:
        ret = _back_off(site, at_drop)
        _check_back_off(site, ret)

    assert at_pick.footprint is not None and at_drop.footprint is not None
    return JobPlan(
        job=job,
        starts=starts.copy(),
        pickup_slots=pick,
        drop_slots=drop,
        assignment=assignment,
        travel=assignment.cost,
        straight=assignment.total(straight),
        straight_optimum=asg.assign(straight).cost,
        carry=carry,
        carry_plan=carry_plan,
        assemble=assemble,
        ret=ret,
        footprints=(at_pick.footprint, at_drop.footprint),
        costs=costs,
    )


def carry_config(config: FleetConfig, slot_of: tuple[int, ...]) -> FleetConfig:
    """``config`` with the formation's order following the assignment.

    Robot ``i`` (config order, its own kinematics) takes shape point ``slot_of[i]``, its heading
    weight and its edges, so a :class:`~fleetd.control.Controller` of the result carries the
    payload with every robot in the slot it docked into.
    """
    from fleetd.config import parse_config

    shape = config.formation.shape
    n = len(shape)
    robot_of = [0] * n
    for i, j in enumerate(slot_of):
        robot_of[j] = i
    edges: Any = config.formation.edges
    if edges != "all":
        edges = sorted(
            (min(robot_of[a], robot_of[b]), max(robot_of[a], robot_of[b]))
            for a, b in config.edges().tolist()
        )
    weights = config.formation.heading_weights
    formation = {
        "shape": [list(shape[slot_of[i]]) for i in range(n)],
        "edges": edges,
        "heading_weights": None if weights is None else [weights[slot_of[i]] for i in range(n)],
        "task": config.formation.task,
    }
    data = config.model_dump(mode="json")
    data["formation"] = formation
    return parse_config(data, "the job's carry config")


__all__ = ["PARKS", "Job", "JobPlan", "PhasePlan", "carry_config", "plan_job"]
