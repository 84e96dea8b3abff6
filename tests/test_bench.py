"""The bench machinery on tiny sizes; the baselines double as a cross-check of fleetd's HQP."""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from fleetd.control import Controller
from fleetd.control.hqp import build_problem
from fleetd.control.tasks.base import FleetState
from tests.conftest import PYTHON, ROOT, Loopback, child_env, wait_for
from tools.bench import report
from tools.bench.baselines import CvxpyHQP, NaiveProxsuiteHQP, WheelProblem
from tools.bench.scenario import GOAL, OBSTACLES, Case, closed_loop, fleet_config, start_poses
from tools.bench.step_bench import run_case

TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12, "tol_ktratio": 1e-10}
"""Clarabel tolerances for the cross-check (its defaults agree only to ~1e-4 here)."""


def _s2_problem(ctrl: Controller, poses: np.ndarray, obstacles: np.ndarray) -> WheelProblem:
    state = FleetState.from_poses(poses, ctrl.offset, obstacles)
    return WheelProblem.from_problem(build_problem(ctrl.hierarchies["S2"], state, ctrl.limits))


def _violation(p: WheelProblem, w: np.ndarray, w1: np.ndarray) -> float:
    """Largest violation of the box, the team rows and the level-1 optimal set."""
    parts = [np.max(w - p.upper), np.max(p.lower - w), np.max(np.abs(p.A1 @ (w - w1)))]
    if len(p.d):
        parts.append(np.max(p.C @ w - p.d))
    return float(max(parts))


def test_closed_loop_moves_every_step() -> None:
    """The closed loop never hands the Controller the same state twice."""
    case = Case(4, steps=15)
    seen = [p for p, _r, _t in closed_loop(Controller(fleet_config(case)), case)]
    assert len(seen) == 15
    for a, b in itertools.pairwise(seen):
        assert np.max(np.abs(a - b)) > 1e-4


@pytest.mark.parametrize(("n", "edges"), [(4, "all"), (5, "rigid")])
def test_baselines_agree_with_controller(n: int, edges: str) -> None:
    """On the states of a closed-loop S2 run, cvxpy and naive proxsuite find fleetd's command."""
    case = Case(n, edges, steps=25, seed=n)
    ctrl = Controller(fleet_config(case))
    m = len(ctrl.edges)
    cvx = CvxpyHQP(m, 2 * n, len(OBSTACLES), **TIGHT)
    naive = NaiveProxsuiteHQP()
    compared = {"cvxpy": 0, "naive": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for poses, res, _t in closed_loop(ctrl, case):
            assert res.solved, res.status
            p = _s2_problem(ctrl, poses, OBSTACLES)
            w_ref = np.asarray(res.wheels).reshape(-1)
            for key, solver in (("cvxpy", cvx), ("naive", naive)):
                b = solver.solve(p)
                if not b.solved:
                    continue
                compared[key] += 1
                assert _violation(p, b.w, b.w1) < 1e-6
                # same level-1 residual (strict priority) and the same unique level-2 answer
                assert abs(p.residual1(w_ref) - p.residual1(b.w1)) < 1e-6
                assert p.residual2(w_ref) <= p.residual2(b.w) + 1e-6
                assert np.max(np.abs(b.u - np.asarray(res.u))) < 1e-5
    assert compared["cvxpy"] >= 20 and compared["naive"] >= 15, compared


def test_slack_level_agrees_when_team_rows_cannot_hold() -> None:
    """An obstacle inside the team safety distance needs the slack level; all three agree."""
    case = Case(4, steps=1)
    ctrl = Controller(fleet_config(case))
    poses = start_poses(case)
    centroid = FleetState.from_poses(poses, ctrl.offset).centroid
    obstacles = centroid + np.array([[1.0, 0.2], [-0.5, -3.0]])  # the first 1 m < 2.5 m away
    res = ctrl.step(poses, goal=GOAL, obstacles=obstacles, stage="S2")
    assert res.solved, res.status
    p = _s2_problem(ctrl, poses, obstacles)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = [
            CvxpyHQP(len(ctrl.edges), 8, 2, **TIGHT).solve(p),
            NaiveProxsuiteHQP().solve(p),
        ]
    for b in results:
        assert b.solved, b.status
        assert b.slack_level
        assert np.max(np.abs(b.u - np.asarray(res.u))) < 1e-5


def test_run_case_reports_every_method() -> None:
    """run_case times the three methods on the same states and they agree."""
    out = run_case(Case(4, steps=12), budget_s=30.0)
    assert out.edges == 6
    f = out.stats["fleetd"]
    assert f.steps == 12 and f.solved_share == 1.0
    assert f.leak_max <= 1e-6
    assert all(t > 0 for t in f.times_us)
    for key in ("cvxpy", "naive"):
        s = out.stats[key]
        assert s.steps == 12
        assert s.solved_share > 0.5
        assert s.excess_max <= 1e-6  # no baseline found a better level-2 answer
    assert out.stats["naive"].gap_max < 1e-5
    assert out.stats["cvxpy"].gap_max < 1e-2  # Clarabel defaults
    assert out.travelled > 0.05


def test_budget_spreads_a_baseline_over_the_run() -> None:
    """A baseline with no time budget left is evaluated on fewer states, still spread out."""
    out = run_case(Case(4, steps=30), methods=("fleetd", "naive"), budget_s=1e-6)
    assert out.stats["fleetd"].steps == 30
    assert 1 <= out.stats["naive"].steps < 30


def test_interleaved_repetitions_time_both_methods_on_the_same_states() -> None:
    """With reps, run_case alternates fleetd and the naive HQP; the target reads their ratio."""
    out = run_case(Case(4, steps=20), methods=("fleetd", "naive"), budget_s=30.0, reps=3)
    il = out.interleaved
    assert il is not None
    assert len(il.fleetd_us) == len(il.naive_us) == 3
    assert all(t > 0 for t in (*il.fleetd_us, *il.naive_us))
    assert il.median_ratio == sorted(il.ratios)[1]
    (row,) = [t for t in report.ratio_targets([out]) if t.figure.endswith("n = 4")]
    assert row.met == (il.median_ratio >= 3.0)
    assert run_case(Case(4, steps=5), methods=("fleetd",), reps=0).interleaved is None


def test_cli_writes_the_report(tmp_path: Path) -> None:
    """``python -m tools.bench`` prints the tables and writes the Markdown file it is given."""
    out = tmp_path / "BENCH.md"
    proc = subprocess.run(
        [PYTHON, "-m", "tools.bench", "--sizes", "3",
         "--steps", "5", "--no-e2e", "--no-site", "--no-profile", "--planner-maps", "1",
         "--no-map", "--out", str(out)],
        capture_output=True, text=True, timeout=240, cwd=str(ROOT), env=child_env(),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| n=3 all |" in proc.stdout
    text = out.read_text()
    assert "## Targets (issues 6, 14, 15, 21 and 24)" in text
    assert "daemon CPU over its I/O floor" in text and "not measured (--no-e2e)" in text
    assert "## Site map (issue 21)" in text and "not measured (--no-map)" in text
    assert "site CPU, all processes" in text and "not measured (--no-site)" in text
    assert "## Team planner" in text and "team planner, one goal, 50 obstacles" in text
    assert "| n=3 all | 3 |" in text
    assert "threadpool_limits(limits=1)" in text


def test_cli_rejects_bad_sizes() -> None:
    """Sizes below 3 robots are refused with exit code 2 and nothing written."""
    proc = subprocess.run(
        [PYTHON, "-m", "tools.bench", "--sizes", "2",
         "--no-e2e", "--out", "-"],
        capture_output=True, text=True, timeout=120, cwd=str(ROOT), env=child_env(),
    )
    assert proc.returncode == 2
    assert "sizes" in proc.stderr


def test_e2e_measures_pose_to_command() -> None:
    """Four fake drivers and a daemon as processes: commands come back carrying pose seqs."""
    from tools.bench.e2e import run_e2e

    r = run_e2e(4, seconds=2.0, startup_timeout=120.0)
    assert r.error is None, r.error
    assert len(r.latency_ms) > 50
    # Per command the figure can be slightly negative: the daemon may get a pose and answer
    # before the observer (another process) has taken the same pose off the wire.
    assert r.p("latency_ms", 50) > 0.0
    assert r.p("latency_ms", 50) < 1000.0
    assert r.cpu_pct > 0.0
    assert r.jitter_ms and r.step_us
    # the I/O floor ran over the same window: its commands reached the bench's subscriber
    # (4 robots, 50 Hz, 2 s: about 400), its samples were the fleet's
    assert r.floor_cpu_pct > 0.0 and r.floor_ratio == r.cpu_pct / r.floor_cpu_pct
    assert 200 <= r.floor_cmds <= 440, r.floor_cmds
    assert r.floor_samples.get("pose", 0) > 100 and r.floor_samples.get("wheels", 0) > 100
    # the idle-process baseline ran over the same window: about one period per 20 ms
    assert 50 <= len(r.baseline_jitter_ms) <= 101 and min(r.baseline_jitter_ms) >= 0.0
    # The fleet moved during the window; a HOLD tick (a pose late past the watchdog on a busy
    # machine) is the daemon doing its job, reported by the bench, not a bench failure.
    assert set(r.stages) <= {"S1", "S2", "WAIT_CONFIRM", "ARRIVED", "HOLD"}
    assert r.stages.get("S1", 0) + r.stages.get("S2", 0) > r.stages.get("HOLD", 0)


def test_floor_process_parses_the_fleets_samples_and_commands_on_keys_of_its_own(
    loopback: Loopback, client: zenoh.Session
) -> None:
    """The floor process parses every sample of the fleet and commands on keys of its own."""
    got: list[tuple[str, dict[str, Any]]] = []

    def on(smp: zenoh.Sample) -> None:
        if "/floor/" in str(smp.key_expr):
            got.append((str(smp.key_expr), json.loads(smp.payload.to_bytes())))

    sub = client.declare_subscriber("fleet/fl/**", on)
    floor = subprocess.Popen(
        [PYTHON, "-m", "tools.bench.floor", "--connect", loopback.endpoint, "--fleet", "fl",
         "--robots", "a,b", "--rate", "50"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(),
    )
    try:
        wait_for(lambda: len(got) >= 4, 60.0, what="the floor's commands")  # it is up
        client.put("fleet/fl/robot/b/wheels", b"not json")
        client.put("fleet/fl/robot/b/state", json.dumps({"t": 1.0, "seq": 0, "backend": "x"}))
        for k in range(10):
            client.put("fleet/fl/robot/a/pose", json.dumps(
                {"t": 1.0, "seq": k, "x": 0.0, "y": 0.0, "theta": 0.0}))
        wait_for(lambda: any(m.get("pose_seq") == 9 for _k, m in got), 30.0, what="pose 9")
    finally:
        floor.send_signal(signal.SIGINT)
        out, err = floor.communicate(timeout=60)
        sub.undeclare()
    assert floor.returncode == 0, err
    counts = json.loads(out.strip().splitlines()[-1])
    assert counts["samples"] == {"pose": 10, "wheels": 1, "state": 1}
    assert counts["bad"] == 1
    assert {k for k, _ in got} == {"fleet/fl/floor/a/cmd", "fleet/fl/floor/b/cmd"}
    assert len(got) <= counts["cmds"]
    assert "pose_seq" not in got[0][1] and got[0][1]["v"] == 0.0  # before any pose
    bad = subprocess.run(
        [PYTHON, "-m", "tools.bench.floor", "--connect", "tcp/10.0.0.1:7447", "--fleet", "fl",
         "--robots", "a"], cwd=ROOT, capture_output=True, text=True, timeout=60,
        env=child_env())
    assert bad.returncode == 2 and "loopback" in bad.stderr


def test_probe_measures_an_idle_loop_on_the_daemons_timer() -> None:
    """``python -m tools.bench.probe`` prints one JSON line of per-tick jitters [ms]."""
    proc = subprocess.run(
        [PYTHON, "-m", "tools.bench.probe", "--seconds", "0.5", "--rate", "100"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env=child_env(),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    jit = out["jitter_ms"]
    assert 40 <= len(jit) <= 51 and all(v >= 0.0 for v in jit)
    assert 0.0 < out["cpu_s"] < 0.5  # it only sleeps
    bad = subprocess.run(
        [PYTHON, "-m", "tools.bench.probe", "--seconds", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60, env=child_env(),
    )  # fmt: skip
    assert bad.returncode == 2 and "must be > 0" in bad.stderr


@pytest.mark.slow  # the site run of make bench; 9 s
def test_site_run_measures_every_team_and_process() -> None:
    """Two teams on one router, drivers in one process each: per-team latency, every CPU."""
    from tools.bench.site import run_site, site_table

    r = run_site(teams=2, seconds=2.0, startup_timeout=120.0)
    assert r.error is None, r.error
    assert set(r.per_team) == {"team0", "team1"}
    for team, e in r.per_team.items():
        assert len(e.latency_ms) > 20, team
        assert e.stages.get("S1", 0) + e.stages.get("S2", 0) > 0, team
    assert set(r.cpu_pct) == {"router", "daemon-team0", "drivers-team0", "daemon-team1",
                              "drivers-team1"}
    assert all(v > 0.0 for v in r.cpu_pct.values()) and r.total_cpu_pct > r.idle_pct >= 0.0
    text = site_table(r)
    assert "| team0 |" in text and "**whole site**" in text


def test_map_bench_plans_and_judges_its_targets() -> None:
    """tools/bench/maps.py: the planner across 50 x 30 m finds every path; verdicts follow."""
    from tools.bench.maps import MapBench, measure_plan

    shape, build, times, lengths = measure_plan()
    assert shape == (1000, 600) and build > 0.0 and len(times) == len(lengths) == 5
    assert all(45.0 < v < 80.0 for v in lengths)  # across the map, around the racks
    mb = MapBench(load_s=[1.0], load_mb=[20.0], shape=(1006, 1674), tick_free_us=[100.0],
                  tick_map_us=[150.0], sim_free_us=1000.0, sim_map_us=2500.0, plan_ms=times,
                  plan_lengths=lengths)
    verdicts = {t[0]: t[3] for t in mb.targets()}
    assert verdicts["tick on the map (sensing + step) / free space (issue 21)"] is True
    assert verdicts["fleetd sim tick on the map / free space (issue 21)"] is False  # 2.5x
