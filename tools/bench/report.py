"""Tables, targets and the ``BENCHMARKS.md`` file of a bench run."""

from __future__ import annotations

import math
import os
import platform
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from threadpoolctl import threadpool_info, threadpool_limits

from tools.bench.e2e import E2EResult, case_label
from tools.bench.maps import MapBench
from tools.bench.profiling import DaemonProfile, Profile
from tools.bench.site import SiteResult, site_table
from tools.bench.step_bench import LABELS, CaseResult
from tools.plan_bench import TARGET_MEDIAN_MS, TARGET_WORST_MS, PlanBench

PACKAGES = ("numpy", "proxsuite", "cvxpy", "clarabel", "eclipse-zenoh", "pyinstrument")
FLOOR_FIGURE = "daemon CPU over its I/O floor, 4 robots, 50 Hz (issue 24)"
FLOOR_RATIO = 2.0
"""Issue 24: the daemon's CPU at most this many times its I/O floor's, same run [-]."""
FLOOR_STRETCH = 1.5
"""Issue 24's stretch goal for the same ratio [-]."""
SITE_CPU_PCT = 60.0
"""Issue 24: the site run (3 teams x 4 robots) under this share of one core [%]."""


@dataclass
class Machine:
    """Where and with what the bench ran."""

    cpu: str
    cores: int
    python: str
    versions: dict[str, str]
    blas: str
    load_start: tuple[float, float, float]
    load_end: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    started: str = ""
    wall_s: float = math.nan
    command: str = ""
    env: dict[str, str] = field(default_factory=dict)


def machine(command: str) -> Machine:
    """Describe this machine (``lscpu`` model name, cores), the versions and the BLAS."""
    cpu = platform.processor() or "unknown"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                cpu = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = "not installed"
    with threadpool_limits(limits=1):
        info = threadpool_info()
    blas = "; ".join(
        f"{i.get('internal_api')} {i.get('version')} ({i.get('num_threads')} thread)"
        for i in info
    ) or "no BLAS found by threadpoolctl"
    env = {k: os.environ.get(k, "unset") for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    return Machine(
        cpu=cpu,
        cores=os.cpu_count() or 0,
        python=sys.version.split()[0],
        versions=versions,
        blas=blas,
        load_start=os.getloadavg(),
        started=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        command=command,
        env=env,
    )


def _us(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:,.0f}"


def _sci(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:.1e}"


def _pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100.0 * v:.1f}%"


def _ratio(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{v:,.1f}x"


def _md_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def step_tables(results: Sequence[CaseResult]) -> str:
    """The step-time table (with ratios) and the correctness table, Markdown."""
    head = ["case", "edges", "fleetd median / p99 / max [us]",
            "cvxpy median / p99 / max [us]", "cvxpy / fleetd",
            "naive median / p99 / max [us]", "naive / fleetd"]
    rows = []
    for r in results:
        f = r.stats["fleetd"]
        row = [r.case.name, str(r.edges), f"{_us(f.median)} / {_us(f.p99)} / {_us(f.max)}"]
        for key in ("cvxpy", "naive"):
            s = r.stats.get(key)
            if s is None or not s.steps:
                row += ["-", "-"]
            else:
                row += [f"{_us(s.median)} / {_us(s.p99)} / {_us(s.max)}", _ratio(r.ratio(key))]
        rows.append(row)
    t1 = _md_table(head, rows)
    head2 = ["case", "steps (fleetd / cvxpy / naive)", "solved: fleetd / cvxpy / naive",
             "level-1 leak max: fleetd / cvxpy / naive [m/s]",
             "max abs(u - u_fleetd): cvxpy / naive",
             "fleetd level-2 residual excess max: cvxpy / naive", "fleetd steps with a QP",
             "steps with team rows", "naive, proxsuite defaults: solved (steps)"]
    rows2 = []
    for r in results:
        keys = ("fleetd", "cvxpy", "naive")
        ss = [r.stats.get(k) for k in keys]
        rows2.append([
            r.case.name,
            " / ".join(str(s.steps) if s else "-" for s in ss),
            " / ".join(_pct(s.solved_share) if s else "-" for s in ss),
            " / ".join(_sci(s.leak_max) if s else "-" for s in ss),
            " / ".join(_sci(s.gap_max) if s else "-" for s in ss[1:]),
            " / ".join(_sci(s.excess_max) if s else "-" for s in ss[1:]),
            f"{r.qp_steps}",
            f"{r.obstacle_rows}",
            _side(r),
        ])
    return t1 + "\n\n" + _md_table(head2, rows2)


def interleaved_table(results: Sequence[CaseResult]) -> str:
    """Per case with an interleaved comparison: the repetitions' medians and ratios, Markdown."""
    rows = []
    for r in results:
        il = r.interleaved
        if il is None:
            continue
        rows.append([
            r.case.name,
            " / ".join(_us(v) for v in il.fleetd_us),
            " / ".join(_us(v) for v in il.naive_us),
            " / ".join(f"{v:.2f}" for v in il.ratios),
            _ratio(il.median_ratio),
        ])
    if not rows:
        return "Not measured in this run (`--reps 0`)."
    return _md_table(["case", "fleetd median per repetition [us]",
                      "naive median per repetition [us]", "naive / fleetd per repetition",
                      "median ratio"], rows)


STEP_RATIO_TARGETS = {4: 3.0, 6: 3.0, 10: 5.0}
"""Issue 15: ``Controller.step`` at least this many times faster than the naive HQP, by n."""


def ratio_targets(results: Sequence[CaseResult]) -> list[Target]:
    """The interleaved step ratios against their issue-15 targets."""
    out = []
    by_n = {r.case.n: r for r in results if r.case.edges == "all"}
    for n, want in STEP_RATIO_TARGETS.items():
        fig = f"step vs naive proxsuite HQP, n = {n}"
        tgt = f">= {want:g}x, median of the ratio over interleaved repetitions"
        r = by_n.get(n)
        if r is None or r.interleaved is None:
            out.append(Target(fig, tgt, "not measured", None))
            continue
        got = r.interleaved.median_ratio
        out.append(Target(fig, tgt, f"{_ratio(got)} ({len(r.interleaved.ratios)} repetitions)",
                          got >= want, "" if got >= want else f"{got:.2f}x < {want:g}x"))
    return out


def _side(r: CaseResult) -> str:
    s = r.stats.get("naive_default")
    if s is None or not s.steps:
        return "-"
    return f"{_pct(s.solved_share)} ({s.steps})"


def e2e_table(results: Sequence[E2EResult]) -> str:
    """The end-to-end table, Markdown."""
    head = ["fleet", "window", "pose-to-command p50 / p99 [ms]",
            "wait for the tick p50 / p99 [ms]", "tick start to command p50 / p99 [ms]",
            "period jitter p99 [ms]", "idle 50 Hz process jitter p99 / max [ms]", "late ticks",
            "daemon CPU [% of a core]", "I/O floor CPU [% of a core]", "daemon / floor",
            "daemon step_us p50 / p99", "daemon tick_us p50 / p99", "stages", "load 1 min"]
    rows = []
    for e in results:
        if e.error:
            rows.append([case_label(e.n), "failed: " + " ".join(e.error.split())[:300]]
                        + [""] * (len(head) - 2))
            continue
        rows.append([
            case_label(e.n),
            f"{e.seconds:g} s, {len(e.latency_ms)} commands",
            f"{e.p('latency_ms', 50):.2f} / {e.p('latency_ms', 99):.2f}",
            f"{e.p('wait_ms', 50):.2f} / {e.p('wait_ms', 99):.2f}",
            f"{e.p('work_ms', 50):.2f} / {e.p('work_ms', 99):.2f}",
            f"{e.p('jitter_ms', 99):.2f}",
            f"{e.p('baseline_jitter_ms', 99):.2f} / {e.p('baseline_jitter_ms', 100):.2f}",
            str(e.late_ticks),
            f"{e.cpu_pct:.1f}",
            f"{e.floor_cpu_pct:.1f}",
            "-" if not math.isfinite(e.floor_ratio) else f"{e.floor_ratio:.2f}x",
            f"{_us(e.p('step_us', 50))} / {_us(e.p('step_us', 99))}",
            f"{_us(e.p('tick_us', 50))} / {_us(e.p('tick_us', 99))}",
            ", ".join(f"{k} {v}" for k, v in sorted(e.stages.items())),
            f"{e.load[0]:.2f} -> {e.load[1]:.2f}",
        ])
    return _md_table(head, rows)


@dataclass(frozen=True)
class Target:
    """One line of issue 6's targets table and its verdict."""

    figure: str
    target: str
    measured: str
    met: bool | None  # None = not measured in this run
    miss: str = ""


def _by(value: float, limit: float, unit: str) -> str:
    return f"missed by {value - limit:,.4g} {unit} ({value / limit:.2g}x the target)"


def site_targets(site: SiteResult | None) -> list[Target]:
    """The site run's targets (issue 15): under one core in all, late ticks < 0.5 %, no HOLD."""
    names = ("site CPU, all processes (issue 24)", "site late ticks, every team",
             "site HOLD ticks")
    if site is None or site.error:
        why = "not measured (--no-site)" if site is None else f"failed: {site.error}"
        return [Target(n, "-", why, None) for n in names]
    cpu = site.total_cpu_pct
    late = max(site.late_share(t) for t in site.per_team)
    hold = sum(e.stages.get("HOLD", 0) for e in site.per_team.values())
    return [
        Target(names[0], f"< {SITE_CPU_PCT:g}% of one core", f"{cpu:.0f}%", cpu < SITE_CPU_PCT,
               "" if cpu < SITE_CPU_PCT else _by(cpu, SITE_CPU_PCT, "% of a core")),
        Target(names[1], "< 0.5% of the ticks", f"worst team {late:.2f}%", late < 0.5,
               "" if late < 0.5 else _by(late, 0.5, "%")),
        Target(names[2], "none", f"{hold}", hold == 0, "" if hold == 0 else f"{hold} HOLD ticks"),
    ]


def planner_targets(pb: PlanBench | None) -> list[Target]:
    """The team planner's target (issue 14): one goal on 50-obstacle maps in a few ms."""
    name = f"team planner, one goal, {pb.obstacles if pb else 50} obstacles (issue 14)"
    target = f"median <= {TARGET_MEDIAN_MS:g} ms, worst <= {TARGET_WORST_MS:g} ms"
    if pb is None or not pb.plan_ms:
        return [Target(name, target, "not measured (--no-planner)", None)]
    med, worst = pb.plan
    miss = []
    if med > TARGET_MEDIAN_MS:
        miss.append(_by(med, TARGET_MEDIAN_MS, "ms"))
    if worst > TARGET_WORST_MS:
        miss.append("worst " + _by(worst, TARGET_WORST_MS, "ms"))
    return [Target(name, target, f"median {med:.2f} ms, worst {worst:.2f} ms", pb.met,
                   "; ".join(miss))]


def planner_section(pb: PlanBench | None) -> str:
    """The team planner's section of ``BENCHMARKS.md``."""
    if pb is None:
        return "Not measured in this run (`--no-planner`)."
    return (
        f"`tools/plan_bench.py` (`python -m tools.plan_bench`): {pb.maps} seeded random maps of "
        f"{pb.obstacles} circles and boxes in a 60 m square, random starts and goals farther "
        "than `safety.team + planning.margin` (1.5 m) from every obstacle, 16-sided circles. "
        "Build = `TeamPlanner(...)` (inflate, free nodes, the visibility graph; once per "
        f"config); plan = `TeamPlanner.plan` of one goal, each goal timed by the fastest of "
        f"{pb.repeat} runs (the slowest single run beside it).\n\n```\n"
        + "\n".join(pb.lines()) + "\n```"
    )


def map_targets(mb: MapBench | None) -> list[Target]:
    """The site map's targets (issue 21, tools/bench/maps.py)."""
    if mb is None:
        return [Target("site map: load, tick, sim tick, plan (issue 21)", "-",
                       "not measured (--no-map)", None)]
    return [Target(*t) for t in mb.targets()]


def targets(
    results: Sequence[CaseResult], e2e: Sequence[E2EResult], site: SiteResult | None = None,
    planner: PlanBench | None = None, site_map: MapBench | None = None,
) -> list[Target]:
    """Evaluate every target of issues 6 and 15 on this run."""
    out: list[Target] = []
    by_name = {r.case.name: r for r in results}
    r4 = by_name.get("n=4 all")
    if r4 is not None:
        med = r4.stats["fleetd"].median
        ratio = r4.ratio("cvxpy") if "cvxpy" in r4.stats and r4.stats["cvxpy"].steps else math.nan
        ok = med <= 150.0 and ratio >= 50.0
        miss = []
        if med > 150.0:
            miss.append(_by(med, 150.0, "us"))
        if not ratio >= 50.0:
            miss.append(f"cvxpy ratio {ratio:.1f}x < 50x")
        out.append(Target("step, n = 4, S2 with obstacles", "<= 150 us, and >= 50x faster than "
                          "cvxpy in the same run", f"{med:,.0f} us, {_ratio(ratio)}", ok,
                          "; ".join(miss)))
    else:
        out.append(Target("step, n = 4, S2 with obstacles", "<= 150 us, >= 50x cvxpy", "-", None))
    r50 = by_name.get("n=50 all")
    if r50 is not None:
        f = r50.stats["fleetd"]
        ok = f.median <= 5000.0 and f.p99 <= 20000.0
        miss = []
        if f.median > 5000.0:
            miss.append(_by(f.median, 5000.0, "us"))
        if f.p99 > 20000.0:
            miss.append("p99 " + _by(f.p99, 20000.0, "us"))
        out.append(Target("step, n = 50, all pairs", "<= 5 ms; p99 <= 20 ms",
                          f"{f.median / 1e3:.2f} ms; p99 {f.p99 / 1e3:.2f} ms", ok,
                          "; ".join(miss)))
    else:
        out.append(Target("step, n = 50, all pairs", "<= 5 ms; p99 <= 20 ms", "-", None))
    if results:
        worst = min(results, key=lambda r: r.stats["fleetd"].solved_share)
        share = worst.stats["fleetd"].solved_share
        unsolved = sum(r.stats["fleetd"].steps - sum(r.stats["fleetd"].solved) for r in results)
        out.append(Target("steps whose QPs report solved", "100% on every run of the bench",
                          f"lowest {_pct(share)} ({worst.case.name}); {unsolved} unsolved steps "
                          "in all", share >= 1.0,
                          "" if share >= 1.0 else f"{unsolved} steps did not report solved"))
        leak = max(r.stats["fleetd"].leak_max for r in results)
        out.append(Target("level-1 residual leaked by level 2", "<= 1e-6 on every step",
                          f"max {leak:.1e} m/s", leak <= 1e-6,
                          "" if leak <= 1e-6 else _by(leak, 1e-6, "m/s")))
    e4 = next((e for e in e2e if e.n == 4 and not e.error), None)
    if e4 is not None:
        p50, p99 = e4.p("latency_ms", 50), e4.p("latency_ms", 99)
        miss = []
        if p50 > 2.0:
            miss.append("p50 " + _by(p50, 2.0, "ms"))
        if p99 > 10.0:
            miss.append("p99 " + _by(p99, 10.0, "ms"))
        out.append(Target("pose-to-command, 4 robots, 50 Hz", "p50 <= 2 ms, p99 <= 10 ms",
                          f"p50 {p50:.2f} ms, p99 {p99:.2f} ms", not miss, "; ".join(miss)))
        j99 = e4.p("jitter_ms", 99)
        b99 = e4.p("baseline_jitter_ms", 99)
        miss_j = "" if j99 <= 2.0 else _by(j99, 2.0, "ms")
        if miss_j and math.isfinite(b99):
            miss_j += f"; an idle process on the same timer, same window: p99 {b99:.2f} ms"
        out.append(Target("loop period jitter, 4 robots, 50 Hz", "p99 <= 2 ms",
                          f"p99 {j99:.2f} ms", j99 <= 2.0, miss_j))
        out.append(Target("daemon CPU, 4 robots, 50 Hz", "<= 15% of one core",
                          f"{e4.cpu_pct:.1f}%", e4.cpu_pct <= 15.0,
                          "" if e4.cpu_pct <= 15.0 else _by(e4.cpu_pct, 15.0, "% of a core")))
        r = e4.floor_ratio
        fl = f"{e4.cpu_pct:.1f}% / {e4.floor_cpu_pct:.1f}% = {r:.2f}x"
        stretch = " (stretch goal 1.5x met)" if r <= FLOOR_STRETCH else ""
        out.append(Target(FLOOR_FIGURE, f"<= {FLOOR_RATIO:g}x (stretch {FLOOR_STRETCH:g}x)",
                          fl + stretch if math.isfinite(r) else "not measured (no floor)",
                          (r <= FLOOR_RATIO) if math.isfinite(r) else None,
                          "" if r <= FLOOR_RATIO else f"{r:.2f}x > {FLOOR_RATIO:g}x"))
    else:
        for fig, tgt in (("pose-to-command, 4 robots, 50 Hz", "p50 <= 2 ms, p99 <= 10 ms"),
                         ("loop period jitter, 4 robots, 50 Hz", "p99 <= 2 ms"),
                         ("daemon CPU, 4 robots, 50 Hz", "<= 15% of one core"),
                         (FLOOR_FIGURE, f"<= {FLOOR_RATIO:g}x")):
            out.append(Target(fig, tgt, "not measured (--no-e2e)", None))
    return (out + ratio_targets(results) + site_targets(site) + planner_targets(planner)
            + map_targets(site_map))


def targets_table(ts: Sequence[Target]) -> str:
    """The targets table, Markdown."""
    rows = [[t.figure, t.target, t.measured,
             "not measured" if t.met is None else ("met" if t.met else "MISSED: " + t.miss)]
            for t in ts]
    return _md_table(["figure", "target", "measured (this run)", "verdict"], rows)


def console(
    results: Sequence[CaseResult],
    e2e: Sequence[E2EResult],
    ts: Sequence[Target],
    site: SiteResult | None = None,
    planner: PlanBench | None = None,
    site_map: MapBench | None = None,
) -> str:
    """What ``make bench`` prints."""
    parts = ["Controller.step in S2, closed loop (BLAS pinned to 1 thread):", step_tables(results),
             "Against the naive HQP, interleaved repetitions:", interleaved_table(results)]
    if e2e:
        parts += ["End-to-end (processes over loopback Zenoh):", e2e_table(e2e)]
    if site is not None:
        parts += [f"Site ({site.teams} teams of 4 robots, one router):", site_table(site)]
    if planner is not None:
        parts += ["Team planner (issue 14):", "\n".join(planner.lines())]
    if site_map is not None:
        parts += ["Site map (issue 21):", "\n".join(site_map.lines())]
    parts += ["Targets (issues 6, 14, 15, 21 and 24):", targets_table(ts)]
    return "\n\n".join(parts)


def markdown(
    mach: Machine,
    results: Sequence[CaseResult],
    e2e: Sequence[E2EResult],
    ts: Sequence[Target],
    profiles: Sequence[Profile],
    notes: str,
    steps: int,
    dprof: DaemonProfile | None = None,
    site: SiteResult | None = None,
    planner: PlanBench | None = None,
    site_map: MapBench | None = None,
) -> str:
    """The whole ``BENCHMARKS.md``."""
    v = mach.versions
    load = (f"{mach.load_start[0]:.2f} / {mach.load_start[1]:.2f} / {mach.load_start[2]:.2f} at "
            f"the start, {mach.load_end[0]:.2f} / {mach.load_end[1]:.2f} / "
            f"{mach.load_end[2]:.2f} at the end (1 / 5 / 15 min)")
    lines = [
        "# fleetd benchmarks",
        "",
        "Written by `make bench` (`tools/bench`); do not edit by hand, re-run it. "
        "Every figure below comes from one run of:",
        "",
        "```",
        mach.command,
        "```",
        "",
        "## Machine",
        "",
        f"- CPU: {mach.cpu}, {mach.cores} cores (`lscpu`, `os.cpu_count()`); run started "
        f"{mach.started}, took {mach.wall_s:.0f} s.",
        f"- Load average: {load}. The machine is shared with other jobs, so figures are noisy "
        "(maxima and p99 most of all).",
        f"- Python {mach.python}; numpy {v['numpy']}, proxsuite {v['proxsuite']}, cvxpy "
        f"{v['cvxpy']}, clarabel {v['clarabel']}, eclipse-zenoh {v['eclipse-zenoh']}, "
        f"pyinstrument {v['pyinstrument']}.",
        f"- BLAS pinned to one thread in all three methods: every timed loop runs inside "
        f"`threadpoolctl.threadpool_limits(limits=1)` ({mach.blas}); environment "
        + ", ".join(f"`{k}={val}`" for k, val in mach.env.items())
        + ". proxsuite (Eigen) and Clarabel (Rust) are single-threaded builds.",
        "",
        "## Controller.step in S2",
        "",
        f"Regular polygons of 2 m sides, heading point on robot 0, {steps} consecutive steps of a "
        "closed loop at 50 Hz (each command integrated exactly with "
        "`kinematics.integrate_unicycle`, so the state moves every step), starting 3 cm / "
        "0.03 rad off the formation, goal (15 m, 0 m, 20 deg), two obstacle points near the "
        "path ((3, 2.7) and (4.5, -2.8) m; team safety 2.5 m, sensing range 4 m), "
        "`Controller.step(..., stage=\"S2\")`. Times are wall time around the call "
        "(`time.perf_counter`). The baselines run on the very states the Controller saw, in "
        "the same process and the same run, each method in a loop of its own over the states "
        "(fleetd: the closed loop itself), so that no method is timed with the caches another "
        "left behind; their time includes building the task matrices "
        "(the same task code), composing them with the wheel map and solving:",
        "",
        f"- **cvxpy**: {LABELS['cvxpy']} (level 1; a slack level when the team rows fail at the "
        "level-1 answer; level 2 with `A1 w == A1 w1`), built once with `cp.Parameter`s (DPP) "
        "and re-solved, Clarabel defaults; compilation is not timed.",
        f"- **naive**: {LABELS['naive']}; same levels, `eps_abs` 1e-9 and `max_iter` 1000 as "
        "fleetd, infeasibility thresholds 1e-12 (with proxsuite's default 1e-4 most level-2 "
        "problems end `PROXQP_PRIMAL_INFEASIBLE` although they are feasible: the last column "
        "measures it, on a tenth of the budget).",
        "",
        "The baselines share one time budget (`--budget`, split evenly over the cases that are "
        "left, what a case does not use going to the next ones); a baseline is evaluated on "
        "every state while its share lasts, else on an even subset of the states (the steps "
        "column says how many). `solved` = every problem "
        "of the step reported solved (fleetd: `StepResult.solved`; cvxpy: `optimal`; proxsuite: "
        "`PROXQP_SOLVED`). Level-1 leak = max over steps of "
        "`| ||A1 w_final - b1|| - ||A1 w1 - b1|| |`, `w1` the method's own level-1 answer "
        "alone (fleetd: a second HQPSolver on level 1 only). `max abs(u - u_fleetd)` compares "
        "the commands [m/s, rad/s] on the steps where both reported solved (the S2 answer is "
        "unique, so this is a correctness cross-check of the HQP); the residual excess is "
        "`||A2 w_fleetd - b2|| - ||A2 w - b2||` [m/s] (> 0 would mean the baseline found a "
        "better level-2 answer than fleetd).",
        "",
        step_tables(results),
        "",
        "### Against the naive HQP, interleaved",
        "",
        "The ratio the targets use: per case, the run's states are replayed through a fresh "
        "Controller and then through a fresh naive proxsuite HQP (same build, same solver "
        "settings as above), one after the other, five times in the same process "
        "(`tools.bench.step_bench.interleaved`); each repetition's ratio is the naive median "
        "over the fleetd median, and the figure is the median of those ratios, so that load "
        "that comes and goes on the machine hits both methods.",
        "",
        interleaved_table(results),
        "",
        "## End-to-end",
        "",
        "`fleetd router`, `fleetd run` and one `fleet-driver --backend fake` per robot as "
        "separate processes over loopback Zenoh (free port, multicast scouting off), 50 Hz, "
        "measured from outside by a subscriber of the bench process on `robot/*/pose`, "
        "`robot/*/cmd` and `telemetry` (receipt stamped with one machine clock; its zenoh "
        "threads keep the default scheduling policy, the fleet's run under `SCHED_BATCH`). "
        "Pose-to-command = receipt of the command whose `pose_seq` is the pose's `seq` minus "
        "receipt of that pose; it splits into the wait for the daemon tick that used the pose "
        "(pose receipt to the tick's start, = telemetry `wall - tick_us`) and the tick's work "
        "plus the way back (tick start to command receipt). Jitter = `|period_ms - 20|` from the "
        "telemetry. CPU = daemon `utime + stime` (`/proc/<pid>/stat`) over the window, which "
        "opens 1 s after the fleet entered S2. The I/O floor (issue 24) is a minimal "
        "zenoh-python process started in the same run (`tools/bench/floor.py`): it subscribes "
        "to the fleet's `robot/*/pose`, `wheels` and `state` keys with callbacks, parses every "
        "sample with `json.loads` and puts one JSON command per robot per period on keys of its "
        "own (`fleet/<fleet>/floor/<id>/cmd`, which the bench's subscriber receives, as the "
        "drivers receive the daemon's); its CPU is measured over the same window, and "
        "`daemon / floor` is the ratio of the two.",
        "",
        e2e_table(e2e) if e2e else "Not measured in this run (`--no-e2e`).",
        "",
        "## Site",
        "",
        (
            f"{site.teams} teams of four fake robots on one `fleetd router`, one `fleetd run` "
            "per team and one `fleet-driver --all` process per team (every robot of a team in "
            f"one process), 50 Hz, {site.seconds:g} s window while every team drives to a goal "
            "9 m ahead (`tools/bench/site.py`). Per team, from outside as above; CPU = "
            "`utime + stime` of every process over the window, beside an idle process on the "
            "daemon's 50 Hz timer.\n\n" + site_table(site)
        )
        if site is not None
        else "Not measured in this run (`--no-site`).",
        "",
        "## Team planner",
        "",
        planner_section(planner),
        "",
        "## Site map (issue 21)",
        "",
        site_map.section() if site_map is not None else "Not measured in this run (`--no-map`).",
        "",
        "## Targets (issues 6, 14, 15, 21 and 24)",
        "",
        targets_table(ts),
        "",
    ]
    if profiles or dprof is not None:
        lines += ["## Where the time goes", ""]
        for p in profiles:
            lines += [
                f"pyinstrument, {p.steps} S2 steps of {p.case.name} (the run's states replayed "
                "through a fresh Controller), call tree:",
                "",
                "```",
                p.tree,
                "```",
                "",
                "Self time per function:",
                "",
                "```",
                p.flat,
                "```",
                "",
            ]
    before = Path(__file__).with_name("profile_before.md")
    if profiles and before.exists():
        text = before.read_text().splitlines()
        head = " ".join(ln.lstrip("# ").strip() for ln in text if ln.startswith("#"))
        body = [ln for ln in text if not ln.startswith("#")]
        lines += ["### Before the step work of issue 15", "", head, "", *body, ""]
    if dprof is not None:
        lines += [
            f"The daemon's tick, {dprof.ticks} ticks of {dprof.n} robots in this process on a "
            "simulated clock (a real `Daemon` on a real Zenoh session; the samples go through "
            "`FleetInputs.on_sample` as the subscriber callbacks would pass them): median tick "
            f"{dprof.tick_us:.0f} us, of which `Controller.step` {dprof.step_us:.0f} us; "
            f"callbacks {dprof.callbacks_us:.0f} us per tick. Call tree:",
            "",
            "```",
            dprof.tree,
            "```",
            "",
        ]
    lines += ["## Analysis", "", notes.strip(), ""]
    return "\n".join(lines)
