"""The daemon core in-process, over a real loopback router, with in-process fake robots."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.control import Controller
from fleetd.kinematics import integrate_unicycle
from fleetd.runtime import keys as K
from fleetd.runtime.daemon import Daemon, GoalGate
from fleetd.runtime.notify import Notifier
from fleetd.runtime.record import read_record
from fleetd.runtime.state import SavedState, StateFile
from tests.conftest import Loopback, wait_for

ROOT = Path(__file__).resolve().parents[1]
BASE = load_config(ROOT / "config" / "square4.yaml")
GOAL = {"x": 4.0, "y": -2.0, "theta_deg": 0.0}


def config(**over: Any) -> FleetConfig:
    """square4 with a short recovery time and overrides."""
    data = BASE.model_dump()
    data["watchdog"] = {**data["watchdog"], "recover_s": 0.4, **over.pop("watchdog", {})}
    data.update(over)
    return parse_config(data)


class FakeFleet:
    """In-process robots: integrate their commands at 50 Hz, publish poses, hold tokens.

    ``pause(rid)`` stops a robot's pose publication (a stale robot); ``drop_token(rid)`` removes
    its liveliness token (a lost driver); ``frozen = True`` keeps every robot where it is while
    the poses go on (wheels spinning against something); ``offsets[rid] = (dx, dy)`` shifts the
    poses a robot publishes from its true pose (an odometry that restarted elsewhere).
    """

    def __init__(self, session: zenoh.Session, cfg: FleetConfig) -> None:
        self.s = session
        self.cfg = cfg
        self.keys = K.Keys(cfg.fleet)
        self.ids = cfg.robot_ids()
        self.poses = cfg.start_poses().copy()
        self.u = np.zeros((len(self.ids), 2))
        self.cmds: dict[str, list[K.CmdMsg]] = {r: [] for r in self.ids}
        self.paused: set[str] = set()
        self.offsets: dict[str, tuple[float, float]] = {}
        self.frozen = False
        self.lock = threading.Lock()
        self.tokens = {r: session.liveliness().declare_token(self.keys.alive(r)) for r in self.ids}
        self.subs = [
            session.declare_subscriber(self.keys.cmd(r), self._cmd_cb(i, r))
            for i, r in enumerate(self.ids)
        ]
        self.seq = 0
        self.stop_ev = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _cmd_cb(self, i: int, rid: str) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            msg = K.parse(K.CmdMsg, sample.payload.to_bytes())
            with self.lock:
                self.cmds[rid].append(msg)
                self.u[i] = (msg.v, msg.omega)

        return cb

    def _run(self) -> None:
        while not self.stop_ev.wait(0.02):
            with self.lock:
                if not self.frozen:
                    self.poses = integrate_unicycle(self.poses, self.u, 0.02)
                poses = self.poses.copy()
            self.seq += 1
            for i, rid in enumerate(self.ids):
                if rid in self.paused:
                    continue
                x, y, th = poses[i]
                dx, dy = self.offsets.get(rid, (0.0, 0.0))
                x, y = x + dx, y + dy
                self.s.put(
                    self.keys.pose(rid),
                    json.dumps({"t": time.time(), "seq": self.seq, "x": x, "y": y, "theta": th}),
                )

    def pause(self, rid: str) -> None:
        self.paused.add(rid)

    def unpause(self, rid: str) -> None:
        self.paused.discard(rid)

    def drop_token(self, rid: str) -> None:
        self.tokens.pop(rid).undeclare()

    def restore_token(self, rid: str) -> None:
        self.tokens[rid] = self.s.liveliness().declare_token(self.keys.alive(rid))

    def last_cmds(self) -> dict[str, K.CmdMsg | None]:
        with self.lock:
            return {r: (c[-1] if c else None) for r, c in self.cmds.items()}

    def all_zero_since(self, tick: int) -> bool:
        """Every robot got a command from tick >= ``tick`` and all of those are zero."""
        with self.lock:
            ok = True
            for c in self.cmds.values():
                later = [m for m in c if m.tick is not None and m.tick >= tick]
                ok = (
                    ok
                    and bool(later)
                    and all(
                        m.v == 0 and m.omega == 0 and m.left == 0 and m.right == 0 for m in later
                    )
                )
            return ok

    def moving(self) -> bool:
        """The latest command of some robot is non-zero."""
        return any(m is not None and (m.v or m.omega) for m in self.last_cmds().values())

    def close(self) -> None:
        self.stop_ev.set()
        self.thread.join(2)
        for t in self.tokens.values():
            t.undeclare()
        for s in self.subs:
            s.undeclare()


class Harness:
    """A daemon in a background thread, fake robots, and an operator session."""

    def __init__(self, lb: Loopback, cfg: FleetConfig, tmp: Path, **kw: Any) -> None:
        self.cfg = cfg
        self.keys = K.Keys(cfg.fleet)
        self.fleet_session = lb.client()
        self.daemon_session = lb.client()
        self.op = lb.client()
        self.telemetry: list[dict[str, Any]] = []
        self.tel_lock = threading.Lock()
        self._tel = self.op.declare_subscriber(self.keys.telemetry, self._on_tel)
        self.fleet = FakeFleet(self.fleet_session, cfg)
        self.record = tmp / "record.jsonl"
        kw.setdefault("record", self.record)
        self.daemon = Daemon(cfg, self.daemon_session, **kw)
        self.daemon.start()
        self.closed = False

    def _on_tel(self, sample: zenoh.Sample) -> None:
        with self.tel_lock:
            self.telemetry.append(json.loads(sample.payload.to_bytes()))

    def last(self) -> dict[str, Any]:
        with self.tel_lock:
            return self.telemetry[-1] if self.telemetry else {}

    def status(self) -> dict[str, Any]:
        """Ask the status queryable (what ``zenoh get`` does)."""
        replies = list(self.op.get(self.keys.status, timeout=5.0))
        assert replies and replies[0].ok is not None
        return json.loads(replies[0].ok.payload.to_bytes())

    def put(self, key: str, payload: str | bytes) -> None:
        self.op.put(key, payload)

    def wait_stage(self, stage: str | tuple[str, ...], timeout: float = 10.0) -> dict[str, Any]:
        stages = (stage,) if isinstance(stage, str) else stage
        return wait_for(
            lambda: self.last() if self.last().get("stage") in stages else None,
            timeout,
            what=f"stage {stages} (last: {self.last().get('stage')}: {self.last().get('reason')})",
        )

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.daemon.stop()
        self.fleet.close()
        self._tel.undeclare()
        for s in (self.op, self.daemon_session, self.fleet_session):
            s.close()


@pytest.fixture
def harness(loopback: Loopback, tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    made: list[Harness] = []

    def make(cfg: FleetConfig | None = None, **kw: Any) -> Harness:
        h = Harness(loopback, cfg or config(), tmp_path, **kw)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def test_idle_until_goal_then_moves(harness: Callable[..., Harness]) -> None:
    """Fresh robots and no goal -> IDLE with zero commands; a goal -> S1 with real commands."""
    h = harness()
    line = h.wait_stage("IDLE")
    assert "no goal" in line["reason"]
    assert not h.fleet.moving()
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    wait_for(h.fleet.moving, 5.0, what="non-zero commands")
    st = h.status()
    assert st["goal"] == GOAL
    assert st["loop"]["rate_hz"] == 50.0 and st["loop"]["blas_threads"] == 1
    assert set(st["robots"]) == {"r1", "r2", "r3", "r4"}
    assert all(r["alive"] and r["pose_age_ms"] < 200 for r in st["robots"].values())
    cmd = h.fleet.last_cmds()["r1"]
    assert cmd is not None and cmd.tick is not None and cmd.pose_seq is not None


def test_hold_on_stale_robot_and_reform(harness: Callable[..., Harness]) -> None:
    """A robot whose pose stops -> HOLD naming it, zero commands to all; S1 after recover_s."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    h.fleet.pause("r2")
    t_pause = time.monotonic()
    line = h.wait_stage("HOLD", 5.0)
    assert "r2" in line["reason"] and "old" in line["reason"]
    assert time.monotonic() - t_pause >= BASE.watchdog.pose_timeout_ms / 1e3 * 0.9
    hold_tick = line["tick"]
    wait_for(lambda: h.fleet.all_zero_since(hold_tick + 1), 5.0, what="zero commands to all")
    st = h.status()
    assert st["stage"] == "HOLD" and "r2" in st["reason"]
    assert st["robots"]["r2"]["healthy"] is False and st["robots"]["r1"]["healthy"] is True
    h.fleet.unpause("r2")
    t_back = time.monotonic()
    line = h.wait_stage("S1", 10.0)
    assert time.monotonic() - t_back >= 0.4 * 0.9  # fresh for recover_s first
    with h.tel_lock:
        reasons = [t["reason"] for t in h.telemetry if t["stage"] == "HOLD"]
    assert any("recovering" in r for r in reasons)
    wait_for(h.fleet.moving, 5.0, what="motion after recovery")


def test_a_fleet_that_stops_progressing_in_s2_is_reported_stalled(
    harness: Callable[..., Harness],
) -> None:
    """S2 without progress for stages.stall_s -> status stalled_s and reason, commands unchanged.

    The robots stop moving while their poses stay fresh (blocked); once they move again the
    stall is over. The daemon counts it once per stay in S2 (a HOLD tick of a loaded machine
    restarts the watch, docs/control.md) and never zeroes the commands for it.
    """
    # planner none: with the planner the daemon replans at the first stall (test_planning)
    h = harness(config(stages={**BASE.stages.model_dump(), "stall_s": 1.0}, planner="none"))
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps({"x": 9.0, "y": -2.0, "theta_deg": 0.0}))
    since = int(h.wait_stage("S2", 30.0)["tick"]) - 1
    with h.fleet.lock:
        h.fleet.frozen = True
    st = wait_for(
        lambda: (s := h.status()) and s.get("stalled_s") is not None and s,
        10.0,
        what="stalled_s in the status",
    )
    assert st["stage"] == "S2" and st["stalled_s"] >= 1.0
    assert "no progress towards the goal" in st["reason"], st["reason"]
    stalls = st["counters"]["stalls"]
    assert 1 <= stalls <= s2_stays(h, since), "one stall counted once"
    assert h.fleet.moving(), "a stall must not change the commands"
    with h.fleet.lock:
        h.fleet.frozen = False
    st = wait_for(
        lambda: (s := h.status()) and s.get("stalled_s") is None and s,
        10.0,
        what="the stall to end",
    )
    assert "no progress" not in st["reason"] and st["counters"]["stalls"] == stalls


def s2_stays(h: Harness, since: int) -> int:
    """How many stays in S2 the telemetry shows after tick ``since`` (1 without interruption).

    A tick that is not S2 ends a stay, and so does a gap in the tick numbers (a line lost).
    """
    with h.tel_lock:
        lines = [ln for ln in h.telemetry if int(ln.get("tick", -1)) > since]
    stays, prev = 0, None
    for ln in lines:
        s2 = ln.get("stage") == "S2"
        if s2 and (prev is None or not prev[1] or int(ln["tick"]) != prev[0] + 1):
            stays += 1
        prev = (int(ln["tick"]), s2)
    return stays


def test_hold_on_lost_token(harness: Callable[..., Harness]) -> None:
    """A driver's liveliness token disappearing -> HOLD at once, even with fresh poses."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    h.fleet.drop_token("r3")
    line = h.wait_stage("HOLD", 5.0)
    assert "r3" in line["reason"] and "liveliness" in line["reason"]
    wait_for(lambda: h.fleet.all_zero_since(line["tick"] + 1), 5.0, what="zero commands")
    h.fleet.restore_token("r3")
    h.wait_stage("S1", 10.0)


def test_bad_samples_dropped_and_counted(harness: Callable[..., Harness]) -> None:
    """NaN, garbage, jumps, backwards and future stamps, unknown ids: dropped, counted, no HOLD."""
    h = harness()
    h.wait_stage("IDLE")
    k = h.keys
    now = time.time()
    x, y = BASE.start_poses()[0, :2]
    bad = [
        (k.pose("r1"), b'{"t": 1, "seq": 1, "x": NaN, "y": 0, "theta": 0}'),
        (k.pose("r1"), bytes(range(256))),
        # stamped 90 ms ahead (within watchdog.future_tolerance_ms, 100 ms): newer than any pose
        # the robot published before it arrives, even on a loaded machine, so a jump, not
        # "backwards" (it is dropped, so the robot's later poses are not judged against it)
        (k.pose("r1"), json.dumps({"t": now + 0.09, "seq": 1, "x": x + 3.0, "y": y,
                                   "theta": 0.0})),
        (k.pose("r1"), json.dumps({"t": now - 100, "seq": 1, "x": x, "y": y, "theta": 0.0})),
        (k.pose("r1"), json.dumps({"t": now + 100, "seq": 1, "x": x, "y": y, "theta": 0.0})),
        (k.wheels("r1"), json.dumps({"t": now, "seq": 1, "left": "fast", "right": 0})),
        (k.obstacles("r1"), json.dumps({"t": now, "seq": 1, "points": [[1e999, 0]]})),
        # an integer too large for orjson: invalid, not an OverflowError in the callback
        (k.obstacles("r1"), f'{{"t": {now!r}, "seq": 1, "points": [[{"9" * 400}, 0]]}}'),
        (k.pose("ghost"), json.dumps({"t": now, "seq": 1, "x": 0, "y": 0, "theta": 0})),
    ]
    for key, payload in bad:
        h.put(key, payload)

    def counted() -> dict[str, Any] | None:
        st = h.status()
        d = st["robots"]["r1"]["dropped"]
        ok = sum(d.values()) >= 8 and st["dropped_unknown_robot"]["total"] >= 1
        return st if ok else None

    st = wait_for(counted, 5.0, what="drop counters")
    d = st["robots"]["r1"]["dropped"]
    assert d["invalid"] >= 5 and d["jump"] == 1 and d["backwards"] == 1 and d["future"] == 1
    assert st["counters"]["callback_errors"] == 0
    assert st["dropped_unknown_robot"]["by_id"] == {"ghost": 1}
    assert st["stage"] == "IDLE"  # a few bad samples do not stop the fleet
    # the stored pose is still the robot's real one
    assert abs(st["robots"]["r1"]["pose"][0] - x) < 0.05


def test_persistent_bad_data_makes_the_robot_stale(harness: Callable[..., Harness]) -> None:
    """bad_samples_stale bad samples in a row (and no good ones) -> HOLD naming the robot."""
    h = harness(config(watchdog={"pose_timeout_ms": 5000.0}))  # only the bad-sample rule applies
    h.wait_stage("IDLE")
    h.fleet.pause("r4")
    # A good pose the fleet's thread sent as it was paused may land after the garbage (another
    # session, another link) and reset the count: wait until none came for a few periods.
    slot = h.daemon.inputs.slots["r4"]
    wait_for(lambda: (slot.age("pose", time.monotonic()) or 0.0) > 0.1, 10.0,
             what="r4's poses to stop")
    for _ in range(BASE.watchdog.bad_samples_stale):
        h.put(h.keys.pose("r4"), b'{"x": "garbage"}')
    line = h.wait_stage("HOLD", 5.0)
    assert "r4" in line["reason"] and "bad pose samples in a row" in line["reason"]


@pytest.mark.parametrize(
    ("payload", "why"),
    [
        (b"{not json", "malformed JSON"),
        (b'{"x": NaN, "y": 0}', "non-finite"),
        (b'{"x": 1, "y": 2, "speed": 3}', "speed"),
        (b'{"x": 1}', "both x and y"),
        (b'{"x": "far", "y": 0}', "x"),
        (b'{"x": 100, "y": 0, "theta_deg": 0}', "outside the workspace"),
        (b'{"x": 7.0, "y": 0.0}', "from an obstacle"),
        (b'{"waypoints": [{"x": 5, "y": -2}, {"x": 9.5, "y": -6}]}', "waypoint 1"),
        (b'{"cancel": false}', "cancel"),
        (b"[1, 2]", "JSON object"),
    ],
)
def test_goal_gate_rejects(payload: bytes, why: str) -> None:
    """Malformed, unknown-field, non-finite, out-of-workspace or too-close goals are rejected."""
    with pytest.raises(Exception, match=why) as info:
        GoalGate(BASE).parse(payload)
    assert isinstance(info.value, ValueError)  # MessageError


def test_goal_gate_accepts() -> None:
    """Valid single goals, waypoints and cancel parse to poses [rad] / None."""
    g = GoalGate(BASE)
    assert g.parse(b'{"x": 12, "y": -4, "theta_deg": 90}') == [(12.0, -4.0, math.pi / 2)]
    assert g.parse(b'{"cancel": true}') is None
    assert len(g.parse(b'{"waypoints": [{"x": 4, "y": -2}, {"x": 12, "y": -4}]}') or []) == 2


def test_rejected_goal_changes_nothing(harness: Callable[..., Harness]) -> None:
    """A bad goal sets last_rejected {t, reason}; the goal, stage and motion go on unchanged."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    wait_for(h.fleet.moving, 5.0, what="motion")
    t0 = time.time()
    h.put(h.keys.goal, b'{"x": 100, "y": 0}')
    st = wait_for(lambda: (s := h.status())["last_rejected"] and s, 5.0, what="last_rejected")
    assert "outside the workspace" in st["last_rejected"]["reason"]
    assert st["last_rejected"]["t"] >= t0 - 1
    assert st["goal"] == GOAL and st["stage"] in ("S1", "S2")
    h.put(h.keys.goal, b"\x00\x01garbage")
    st = wait_for(
        lambda: (s := h.status())["counters"]["rejected_goals"] >= 2 and s, 5.0, what="2nd"
    )
    assert "UTF-8" in st["last_rejected"]["reason"] or "JSON" in st["last_rejected"]["reason"]
    assert st["goal"] == GOAL and st["stage"] in ("S1", "S2")
    assert h.fleet.moving()


def test_cancel_goes_idle(harness: Callable[..., Harness]) -> None:
    """{"cancel": true} -> IDLE and zero commands."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    h.put(h.keys.goal, b'{"cancel": true}')
    line = h.wait_stage("IDLE")
    wait_for(lambda: h.fleet.all_zero_since(line["tick"] + 1), 5.0, what="zero commands")
    assert h.status()["goal"] is None


def test_estop_latches_until_resume(harness: Callable[..., Harness]) -> None:
    """Any put on estop -> zero commands and STOPPED, latched; a put on resume releases it."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    wait_for(h.fleet.moving, 5.0, what="motion")
    h.put(h.keys.estop, b"anything at all")
    wait_for(lambda: not h.fleet.moving(), 2.0, what="zero commands after e-stop")
    line = h.wait_stage("STOPPED", 2.0)
    assert "resume" in line["reason"]
    time.sleep(0.5)  # latched: fresh data and a goal do not release it
    assert h.last()["stage"] == "STOPPED" and not h.fleet.moving()
    assert h.fleet.all_zero_since(line["tick"])
    h.put(h.keys.goal, json.dumps({"x": 5.0, "y": -2.0}))  # accepted but still stopped
    time.sleep(0.3)
    assert h.last()["stage"] == "STOPPED"
    h.put(h.keys.resume, b"")
    h.wait_stage(("S1", "S2"), 5.0)
    wait_for(h.fleet.moving, 5.0, what="motion after resume")
    assert h.status()["goal"] == {"x": 5.0, "y": -2.0, "theta_deg": 0.0}


def test_state_file_restart_holds_until_resume(
    harness: Callable[..., Harness], tmp_path: Path
) -> None:
    """A saved goal: a daemon restarted on the state file comes up HOLD with it, moves on resume."""
    sf = tmp_path / "state.json"
    h = harness(state_file=sf)
    h.wait_stage("IDLE")
    wp = {"waypoints": [{"x": 4.0, "y": -2.0}, {"x": 6.0, "y": -2.0, "theta_deg": 30.0}]}
    h.put(h.keys.goal, json.dumps(wp))
    h.wait_stage(("S1", "S2"))
    # the file is written at the end of the tick that took the goal, just after its status
    saved = wait_for(
        lambda: (st := StateFile(sf).load()) is not None and st.goal is not None and st,
        5.0,
        what="the goal in the state file",
    )
    assert saved.goal == [(4.0, -2.0, 0.0), (6.0, -2.0, math.radians(30.0))]
    h.close()

    h2 = harness(state_file=sf)
    line = h2.wait_stage("HOLD")
    assert line["reason"].startswith("restarted: waiting for resume")
    time.sleep(1.0)  # fresh robots do not release a restart hold
    assert h2.last()["stage"] == "HOLD" and not h2.fleet.moving()
    st = h2.status()
    assert st["goal"]["waypoints"][1] == {"x": 6.0, "y": -2.0, "theta_deg": pytest.approx(30.0)}
    h2.put(h2.keys.resume, b"go")
    h2.wait_stage(("S1", "S2"), 5.0)
    wait_for(h2.fleet.moving, 5.0, what="motion after resume")


def test_state_file_keeps_the_waypoint_index(tmp_path: Path, loopback: Loopback) -> None:
    """A restart resumes from the saved waypoint, not from the first one."""
    sf = StateFile(tmp_path / "s.json")
    goal = [(4.0, -2.0, 0.0), (6.0, -2.0, 0.0), (8.0, -2.0, 0.0)]
    sf.save(SavedState(goal=goal, waypoint_index=2))
    s = loopback.client()
    d = Daemon(config(), s, state_file=sf.path)
    try:
        st = d.build_status()
        assert st["stage"] == "HOLD" and st["waypoint_index"] == 2
        assert d._controller_goal() == goal[2]
    finally:
        d.close()
        s.close()


def test_record_has_header_and_ticks(harness: Callable[..., Harness]) -> None:
    """--record: a header with the config, then one line per tick with the documented fields."""
    h = harness()
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    time.sleep(0.2)
    h.daemon.stop()
    rec = read_record(h.record)
    assert rec.header["source"] == "daemon" and rec.config == h.cfg
    fields = {
        "t",
        "stage",
        "poses",
        "u",
        "wheels",
        "formation_error",
        "centroid",
        "heading",
        "goal",
        "step_us",
        "late",
        "tick",
        "reason",
        "period_ms",
    }
    moving = [t for t in rec.ticks if t["stage"] in ("S1", "S2")]
    assert moving and fields <= set(moving[0])
    assert len(moving[0]["poses"]) == 4 and len(moving[0]["formation_error"]) == 6
    ticks = [t["tick"] for t in rec.ticks]
    assert ticks == list(range(len(ticks)))


class StallingController:
    """The real controller, but step() blocks while ``stall`` is set (a stuck loop)."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.inner = Controller(cfg)
        self.stall = threading.Event()
        self.stuck = threading.Event()
        self.release = threading.Event()

    @property
    def stage(self) -> str:
        return self.inner.stage

    def step(self, *a: Any, **kw: Any) -> Any:
        if self.stall.is_set():
            self.stuck.set()
            self.release.wait(10)
        return self.inner.step(*a, **kw)

    def confirm_payload(self) -> None:
        self.inner.confirm_payload()

    def reform(self) -> None:
        self.inner.reform()

    def reset(self) -> None:
        self.inner.reset()


def test_watchdog_stops_when_the_loop_stalls(
    harness: Callable[..., Harness], tmp_path: Path
) -> None:
    """READY once running, WATCHDOG on ticks; none while the loop is stuck; again after."""
    import socket

    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.05)
    got: list[tuple[float, str]] = []

    def drain(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                got.append((time.monotonic(), sock.recv(1000).decode()))
            except TimeoutError:
                pass

    def take_queued() -> None:
        sock.setblocking(False)
        try:
            while True:
                got.append((time.monotonic(), sock.recv(1000).decode()))
        except BlockingIOError:
            pass
        finally:
            sock.settimeout(0.05)

    try:
        ctrl = StallingController(config())
        h = harness(controller=ctrl, notifier=Notifier(str(path), watchdog_usec=200_000))
        h.wait_stage("IDLE")
        drain(0.5)
        assert any(m.startswith("READY=1") for _, m in got)
        assert sum(m == "WATCHDOG=1" for _, m in got) >= 3
        ctrl.stall.set()
        assert ctrl.stuck.wait(10)  # the loop is inside a step that does not return
        take_queued()  # keep-alives sent before it blocked (unix datagrams arrive on send)
        t_stall = time.monotonic()
        drain(1.0)
        during = [t for t, m in got if m == "WATCHDOG=1" and t > t_stall]
        assert during == []  # no keep-alive while stuck
        t_release = time.monotonic()
        ctrl.release.set()
        ctrl.stall.clear()
        drain(1.0)
        after = [t for t, m in got if m == "WATCHDOG=1" and t > t_release]
        assert after
        h.close()
        drain(0.2)
        assert got[-1][1] == "STOPPING=1" or any(m == "STOPPING=1" for _, m in got)
    finally:
        sock.close()


def test_payload_confirm(harness: Callable[..., Harness]) -> None:
    """payload: confirm -> WAIT_CONFIRM (zero commands, reason says so) until a put on confirm."""
    data = config().model_dump()
    data["stages"] = {**data["stages"], "payload": "confirm"}
    h = harness(parse_config(data))
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    line = h.wait_stage("WAIT_CONFIRM", 20.0)
    assert "confirm" in line["reason"]
    wait_for(lambda: h.fleet.all_zero_since(line["tick"] + 1), 5.0, what="standing still")
    h.put(h.keys.confirm, b"mounted")
    h.wait_stage("S2", 5.0)
    wait_for(h.fleet.moving, 5.0, what="carrying")
    assert h.status()["counters"]["confirms"] == 1


@pytest.mark.parametrize(
    ("text", "why"),
    [("{broken", "not a valid state"), ('{"goal": [[100.0, 0.0, 0.0]]}', "outside the workspace")],
)
def test_unusable_state_file_holds_without_goal(
    tmp_path: Path, loopback: Loopback, text: str, why: str
) -> None:
    """A corrupt state file, or one whose goal the config no longer allows: HOLD, no goal."""
    path = tmp_path / "s.json"
    path.write_text(text)
    s = loopback.client()
    d = Daemon(config(), s, state_file=path)
    try:
        d.tick()
        st = d.build_status()
        assert st["stage"] == "HOLD" and st["goal"] is None
        assert st["reason"].startswith("restarted: waiting for resume") and why in st["reason"]
    finally:
        d.close()
        s.close()


class FailingController(StallingController):
    """The real controller, but step() raises a non-fleet error while ``fail`` is set."""

    def __init__(self, cfg: FleetConfig) -> None:
        super().__init__(cfg)
        self.fail = threading.Event()

    def step(self, *a: Any, **kw: Any) -> Any:
        if self.fail.is_set():
            raise RuntimeError("solver exploded")
        return self.inner.step(*a, **kw)


def test_a_failing_tick_says_fault_and_commands_zero_then_recovers(
    harness: Callable[..., Harness],
) -> None:
    """Ticks that raise: status FAULT with the error and tick_errors, zero commands; then S1."""
    ctrl = FailingController(config())
    h = harness(controller=ctrl)
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    wait_for(h.fleet.moving, 5.0, what="motion")
    ctrl.fail.set()
    st = wait_for(
        lambda: (s := h.status())["stage"] == "FAULT" and s, 5.0, what="stage FAULT in the status"
    )
    assert "RuntimeError: solver exploded" in st["reason"] and st["counters"]["tick_errors"] >= 1
    wait_for(lambda: not h.fleet.moving(), 2.0, what="zero commands while ticks fail")
    ctrl.fail.clear()
    h.wait_stage(("S1", "S2"), 5.0)
    wait_for(h.fleet.moving, 5.0, what="motion after the ticks work again")
    assert h.status()["stage"] in ("S1", "S2")


def test_a_record_that_cannot_be_written_never_stops_the_loop(
    harness: Callable[..., Harness],
) -> None:
    """Disk full under the record (/dev/full): status record degraded, the fleet goes on."""
    h = harness()
    h.wait_stage("IDLE")
    assert h.status()["record"] == "ok"
    rec = h.daemon.recorder
    assert rec is not None
    full = open("/dev/full", "w", encoding="utf-8")  # every flush: ENOSPC
    old, rec._file = rec._file, full
    try:
        h.put(h.keys.goal, json.dumps(GOAL))
        h.wait_stage(("S1", "S2"))
        wait_for(h.fleet.moving, 5.0, what="motion with a failing record")
        st = wait_for(lambda: (s := h.status())["record"] == "degraded" and s, 5.0)
        assert st["counters"]["record_errors"] >= 1 and st["counters"]["tick_errors"] == 0
        n = len(h.telemetry)
        wait_for(lambda: len(h.telemetry) > n + 10, 5.0, what="telemetry going on")
    finally:
        rec._file = old
        try:
            full.close()
        except OSError:
            pass


def test_known_obstacles_reach_the_controller_without_driver_points(
    harness: Callable[..., Harness],
) -> None:
    """The fake robots publish no obstacle points; the map's obstacle still binds (status)."""
    cfg = config(obstacles=[{"circle": {"center": [4.0, 1.2], "radius": 0.3}}])
    h = harness(cfg)
    h.wait_stage("IDLE")
    h.put(h.keys.goal, json.dumps(GOAL))
    h.wait_stage(("S1", "S2"))
    st = wait_for(
        lambda: (s := h.status())["obstacle_points"] and s["obstacle_points"]["known"] > 0 and s,
        5.0,
        what="known obstacle points in the status",
    )
    assert st["obstacle_points"]["sensed"] == 0 and st["obstacle_points"]["kept"] > 0
    assert h.last()["obstacles"] > 0
