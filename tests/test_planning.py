"""The daemon's planning (fleetd/runtime/planning.py): planned goals, refusals, a replan."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from fleetd.config import parse_config
from fleetd.errors import PlanningError
from fleetd.runtime.daemon import Measure
from fleetd.runtime.planning import GoalPlanning
from tests.conftest import wait_for
from tests.test_daemon import BASE, Harness, config, harness  # noqa: F401  (the fixture)


def walled(**over: Any) -> Any:
    """square4 with a short stall time and ``over``."""
    return config(stages={**BASE.stages.model_dump(), "stall_s": 1.0}, **over)


def measured(cfg: Any, dx: float = 0.0) -> np.ndarray:
    """The fleet's poses as if measured: the configured starts moved ``dx`` along x [m]."""
    poses = cfg.start_poses().copy()
    poses[:, 0] += dx
    return np.asarray(poses)


def done(gp: GoalPlanning) -> Any:
    """The worker's next outcome (it must finish within a generous 30 s)."""
    assert gp.worker.wait(30.0)
    return gp.poll()


def test_goal_planning_plans_refuses_and_replans_once() -> None:
    """The adapter: a wall is planned around on the worker; a stall replans once, with points.

    With ``planner: none`` the goal passes unchanged and nothing is reported.
    """
    cfg = walled(obstacles=[{"polygon": [[7.8, -7.0], [8.2, -7.0], [8.2, 2.0], [7.8, 2.0]]}])
    gp = GoalPlanning(cfg, Measure(cfg))
    try:
        assert gp.view() == {"status": "nothing planned", "replans": 0, "sensed_obstacles": 0}
        assert gp.request_goal([(14.0, -2.0, 0.0)], measured(cfg), {}) is None
        view = gp.view()
        assert view is not None and view["status"] == "planning"
        out = done(gp)
        assert out is not None and out.kind == "goal" and out.error is None
        wps = out.waypoints
        view = gp.view()
        assert view is not None and view["status"] == "planned" and not view["direct"]
        assert len(wps) >= 2 and wps[-1] == (14.0, -2.0, 0.0)
        assert gp.poll() is None  # an outcome is given once
        stalled = type("R", (), {"stalled_s": 10.0, "centroid": np.array([3.0, 3.0]),
                                 "heading": 0.0})()
        pts = np.column_stack([np.full(30, 6.0), np.linspace(0.0, 6.0, 30)])
        assert gp.on_tick(stalled, pts, 0) is True
        assert gp.view()["status"] == "planning"  # type: ignore[index]
        again = done(gp)
        view = gp.view()
        assert again is not None and again.kind == "replan" and again.waypoints is not None
        assert again.waypoints[-1] == (14.0, -2.0, 0.0)
        assert view is not None and view["replans"] == 1 and view["status"].startswith("replanned")
        assert view["sensed_obstacles"] > 0
        assert gp.on_tick(stalled, pts, 0) is False  # once per goal
        gp.cancelled()
        assert gp.view() == {"status": "no goal", "replans": 0, "sensed_obstacles": 0}
    finally:
        gp.close()
    off = GoalPlanning(parse_config({**cfg.model_dump(), "planner": "none"}), Measure(cfg))
    assert off.request_goal([(14.0, -2.0, 0.0)], None, {}) == [(14.0, -2.0, 0.0)]
    assert off.view() is None and off.on_tick(stalled, pts, 0) is False


def test_a_goal_is_planned_from_measured_poses_only() -> None:
    """A robot without a fresh pose: refused naming it (never the configured start poses)."""
    cfg = walled()
    gp = GoalPlanning(cfg, Measure(cfg))
    try:
        why = {"r3": "robot r3: pose 250 ms old (timeout 200 ms)"}
        with pytest.raises(PlanningError, match=r"measured poses only.*r3: pose 250 ms old"):
            gp.request_goal([(9.0, -2.0, 0.0)], measured(cfg), why)
        nan = measured(cfg)
        nan[1] = np.nan
        with pytest.raises(PlanningError, match="measured poses only"):
            gp.request_goal([(9.0, -2.0, 0.0)], nan, {})
        assert gp.view()["status"] == "nothing planned"  # type: ignore[index]
        # the plan starts where the fleet is measured, not where the config started it
        gp.request_goal([(9.0, -2.0, 0.0)], measured(cfg, dx=3.0), {})
        out = done(gp)
        assert out.waypoints is not None
        start = gp.view()["path"][0]  # type: ignore[index]
        centroid = Measure(cfg)(measured(cfg, dx=3.0))[1]  # type: ignore[index]
        assert start == pytest.approx(list(centroid), abs=1e-3)  # the path is rounded to mm
    finally:
        gp.close()


def test_a_goal_without_a_path_keeps_the_previous_goal_and_a_cancel_drops_a_plan() -> None:
    """A refused plan restores the previous plan's view; a plan cancelled meanwhile is dropped."""
    walls = [[[6, -6], [18, -6], [18, -5.7], [6, -5.7]], [[6, 5.7], [18, 5.7], [18, 6], [6, 6]],
             [[17.7, -6], [18, -6], [18, 6], [17.7, 6]], [[6, -6], [6.3, -6], [6.3, 6], [6, 6]]]
    cfg = walled(obstacles=[{"polygon": w} for w in walls])
    gp = GoalPlanning(cfg, Measure(cfg))
    try:
        gp.request_goal([(2.0, -2.0, 0.0)], measured(cfg), {})
        first = done(gp)
        assert first.waypoints is not None
        shown = gp.view()
        gp.request_goal([(12.0, 0.0, 0.0)], measured(cfg), {})  # sealed off
        out = done(gp)
        assert out.kind == "goal" and out.waypoints is None and "no path" in (out.error or "")
        assert gp.view() == shown
        gp.request_goal([(2.0, -3.0, 0.0)], measured(cfg), {})
        gp.cancelled()
        gp.worker.wait(30.0)
        assert gp.poll() is None and gp.view()["status"] == "no goal"  # type: ignore[index]
    finally:
        gp.close()


def test_a_fleet_started_near_a_wall_takes_goals_that_lead_away() -> None:
    """The centroid 1.5 m from a wall (inside safety.team - margin): a goal away is planned."""
    wall = {"polygon": [[5.0, -6.0], [5.4, -6.0], [5.4, 6.0], [5.0, 6.0]]}
    cfg = walled(obstacles=[wall], workspace=None)
    gp = GoalPlanning(cfg, Measure(cfg))
    try:
        poses = measured(cfg)
        centroid = Measure(cfg)(poses)[1]  # type: ignore[index]
        poses[:, 0] += 5.0 - 1.5 - float(centroid[0])  # the centroid 1.5 m before the wall
        gp.request_goal([(-4.0, 0.0, 0.0)], poses, {})
        out = done(gp)
        assert out.error is None and out.waypoints == [(-4.0, 0.0, 0.0)], out.error
    finally:
        gp.close()


def test_daemon_rejects_a_goal_without_a_path(harness: Callable[..., Harness]) -> None:  # noqa: F811
    """A goal sealed off by walls: last_rejected names the reason, the fleet stays IDLE."""
    walls = [[[6, -6], [18, -6], [18, -5.7], [6, -5.7]], [[6, 5.7], [18, 5.7], [18, 6], [6, 6]],
             [[17.7, -6], [18, -6], [18, 6], [17.7, 6]], [[6, -6], [6.3, -6], [6.3, 6], [6, 6]]]
    h = harness(walled(obstacles=[{"polygon": w} for w in walls]))
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps({"x": 12.0, "y": 0.0, "theta_deg": 0.0}))
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 5.0, what="last_rejected")
    assert "no path" in st["last_rejected"]["reason"]
    assert st["goal"] is None and st["stage"] == "IDLE"
    assert st["plan"]["status"] == "nothing planned"


@pytest.mark.slow  # 19 s of fleet motion; the adapter's replan is tested above without it
def test_daemon_plans_then_replans_around_sensed_obstacles(
    harness: Callable[..., Harness],  # noqa: F811
) -> None:
    """The status and telemetry carry the plan; a replan around an unmapped wall.

    Blocked by a wall that only the sensors see, the fleet stalls at its safety distance, and
    the daemon replans once from where it is, around the sensed points.
    """
    h = harness(walled())
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps({"x": 12.0, "y": -4.0, "theta_deg": 0.0}))
    h.wait_stage("S2", 30.0)
    st = h.status()
    assert st["plan"]["status"] == "direct" and st["plan"]["path"][-1] == [12.0, -4.0]
    assert h.last()["plan"]["path"] == st["plan"]["path"]
    c = np.asarray(h.last()["centroid"])
    ahead = (np.array([12.0, -4.0]) - c) / np.linalg.norm(np.array([12.0, -4.0]) - c)
    side = np.array([-ahead[1], ahead[0]])
    wall = [(c + 3.4 * ahead + y * side).tolist() for y in np.linspace(-6.0, 6.0, 49)]
    stop = threading.Event()

    def sensor() -> None:  # a sensor publishes all the time (older points expire: sensing)
        seq = 0
        while not stop.wait(0.1):
            seq += 1
            msg = {"t": time.time(), "seq": seq, "points": wall}
            h.put(h.keys.obstacles("r1"), json.dumps(msg))

    th = threading.Thread(target=sensor, daemon=True)
    th.start()
    try:
        st = wait_for(  # planned on the worker: "planning" meanwhile
            lambda: (s := h.status())["plan"]["status"].startswith("replanned") and s, 15.0,
            what="a replan",
        )
    finally:
        stop.set()
        th.join(2.0)
    assert st["plan"]["status"].startswith("replanned"), st["plan"]["status"]
    assert not st["plan"]["direct"] and st["plan"]["sensed_obstacles"] > 0
    assert len(st["goal"]["waypoints"]) >= 2
    assert st["goal"]["x"] == 12.0 and math.isclose(st["goal"]["y"], -4.0)
    lateral = max(abs(float((np.asarray(p) - c) @ side)) for p in st["plan"]["path"])
    assert lateral > 6.0 + BASE.safety.team  # around an end of the sensed wall
