"""Times ``Controller.step`` in S2 beside the two baselines, on the same closed-loop states.

For every step of a :func:`tools.bench.scenario.closed_loop` run the Controller's step is timed
(``time.perf_counter`` around ``Controller.step``: input checks, tasks, the HQP and the result);
then, on the very state that step saw, each baseline is timed over the same work: building the
task matrices (:func:`fleetd.control.hqp.build_problem`, shared code), composing them with the
wheel map, and solving its hierarchy. Everything runs under ``threadpool_limits(1)`` (BLAS on one
thread) with ``OPENBLAS_NUM_THREADS=1`` in the environment as well.

Per method: median, p99 and max step time [us], the share of steps whose problems all reported
solved, the level-1 residual leaked by level 2 (max over steps of
``| ||A1 w_final - b1|| - ||A1 w1 - b1|| |`` with ``w1`` that method's level-1 answer alone), and
the largest distance of its command to the Controller's (``max |u - u_ctrl|`` [m/s or rad/s]).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from fleetd.control import Controller
from fleetd.control.hqp import HQPProblem, HQPSolver, build_problem
from fleetd.control.tasks.base import Array, FleetState
from tools.bench.baselines import BaselineResult, CvxpyHQP, NaiveProxsuiteHQP, WheelProblem
from tools.bench.scenario import (
    GOAL,
    OBSTACLES,
    Case,
    closed_loop,
    fleet_config,
    start_poses,
)

METHODS = ("fleetd", "cvxpy", "naive", "naive_default")
"""Method keys: the Controller, cvxpy (Clarabel) per level, naive proxsuite (infeasibility
thresholds 1e-12), and naive proxsuite with proxsuite's default settings (for its solved share)."""
LABELS = {
    "fleetd": "fleetd Controller.step",
    "cvxpy": "cvxpy + Clarabel, a Problem per level",
    "naive": "naive proxsuite, new dense QP per level, cold",
    "naive_default": "naive proxsuite with proxsuite's default infeasibility thresholds",
}
SHARES = {"cvxpy": 0.45, "naive": 0.45, "naive_default": 0.10}
"""How a case's baseline budget is split (``naive_default``: only its solved share is shown)."""


@dataclass
class MethodStats:
    """What one method did over a run.

    Attributes:
        times_us: step wall times [us].
        solved: per step, every problem reported solved.
        leak: per step, ``| ||A1 w - b1|| - ||A1 w1 - b1|| |`` [m/s].
        gap: per step, ``max |u - u_fleetd|`` [m/s, rad/s] (0 for fleetd itself; NaN when
            fleetd's own step did not report solved, since it then returns a fallback).
        excess: per step, ``||A2 w_fleetd - b2|| - ||A2 w - b2||`` [m/s]: how much worse
            fleetd's level-2 residual is than this method's (negative = fleetd better; NaN when
            either did not report solved; 0 for fleetd itself).
        statuses: non-solved statuses seen, with counts.
    """

    times_us: list[float] = field(default_factory=list)
    solved: list[bool] = field(default_factory=list)
    leak: list[float] = field(default_factory=list)
    gap: list[float] = field(default_factory=list)
    excess: list[float] = field(default_factory=list)
    statuses: dict[str, int] = field(default_factory=dict)

    def add(
        self, t_us: float, solved: bool, leak: float, gap: float, status: str, excess: float = 0.0
    ) -> None:
        """Record one step."""
        self.times_us.append(t_us)
        self.solved.append(solved)
        self.leak.append(leak)
        self.gap.append(gap)
        self.excess.append(excess)
        if not solved:
            self.statuses[status] = self.statuses.get(status, 0) + 1

    @property
    def steps(self) -> int:
        """Steps recorded."""
        return len(self.times_us)

    def percentile(self, q: float) -> float:
        """``q``-th percentile of the step time [us] (NaN without steps)."""
        return float(np.percentile(self.times_us, q)) if self.times_us else float("nan")

    @property
    def median(self) -> float:
        """Median step time [us]."""
        return self.percentile(50)

    @property
    def p99(self) -> float:
        """p99 step time [us]."""
        return self.percentile(99)

    @property
    def max(self) -> float:
        """Largest step time [us]."""
        return float(np.max(self.times_us)) if self.times_us else float("nan")

    @property
    def solved_share(self) -> float:
        """Share of steps whose problems all reported solved [0..1]."""
        return float(np.mean(self.solved)) if self.solved else float("nan")

    @property
    def leak_max(self) -> float:
        """Largest level-1 residual leaked by level 2 over the solved steps [m/s]."""
        vals = [v for v, ok in zip(self.leak, self.solved, strict=True) if ok]
        return float(np.max(vals)) if vals else float("nan")

    @property
    def excess_max(self) -> float:
        """Largest excess of fleetd's level-2 residual over this method's [m/s]."""
        vals = [v for v in self.excess if v == v]
        return float(np.max(vals)) if vals else float("nan")

    @property
    def gap_max(self) -> float:
        """Largest distance to the Controller's command over the solved steps."""
        vals = [v for v, ok in zip(self.gap, self.solved, strict=True) if ok and v == v]
        return float(np.max(vals)) if vals else float("nan")


@dataclass(frozen=True)
class Interleaved:
    """``Controller.step`` against the naive proxsuite HQP, repetition by repetition.

    Each repetition times a fresh Controller over every state of the run (its steps in order,
    so its warm starts are those of the closed loop), then a fresh naive solver over the same
    states, one after the other in the same process: load that comes and goes hits both.

    Attributes:
        fleetd_us: per repetition, the Controller's median step time [us].
        naive_us: per repetition, the naive HQP's median step time [us].
    """

    fleetd_us: tuple[float, ...]
    naive_us: tuple[float, ...]

    @property
    def ratios(self) -> tuple[float, ...]:
        """Per repetition, naive median over fleetd median [-]."""
        return tuple(b / f for f, b in zip(self.fleetd_us, self.naive_us, strict=True))

    @property
    def median_ratio(self) -> float:
        """Median over the repetitions of :attr:`ratios` [-]."""
        return float(np.median(self.ratios)) if self.ratios else float("nan")


def interleaved(case: Case, states: list[Array], reps: int = 5) -> Interleaved:
    """Time fleetd and the naive HQP on ``states`` ``reps`` times, alternating (see above)."""
    config = fleet_config(case)
    fl: list[float] = []
    nv: list[float] = []
    clock = time.perf_counter
    with threadpool_limits(limits=1):
        for _ in range(reps):
            ctrl = Controller(config)
            times = []
            for poses in states:
                t0 = clock()
                ctrl.step(poses, goal=GOAL, obstacles=OBSTACLES, stage="S2")
                times.append(clock() - t0)
            fl.append(float(np.median(times)) * 1e6)
            naive = NaiveProxsuiteHQP()
            ctrl.navigation.set_target(GOAL)
            times = [_baseline_step(naive.solve, ctrl, p, OBSTACLES)[2] for p in states]
            nv.append(float(np.median(times)) * 1e6)
    return Interleaved(tuple(fl), tuple(nv))


@dataclass
class CaseResult:
    """One case: the per-method statistics and facts about the run.

    Attributes:
        case: the case.
        edges: number of formation edges ``m``.
        stats: per method key.
        qp_steps: Controller steps that called proxsuite at least once.
        slack_steps: steps where the team rows could not be met at the level-1 answer.
        obstacle_rows: steps with at least one team-obstacle row.
        solver_stats: the Controller's solver counters at the end.
        final_error: formation error norm at the last step [m].
        travelled: centroid displacement over the run [m].
        compile_s: cvxpy problem construction and first solve [s] (not in the step times).
        baseline_s: time spent in the timed baseline steps [s].
        interleaved: the repeated fleetd / naive comparison (:func:`interleaved`), or None.
        compiled_stats: the Controller's ``compiled_stats`` at the end (S2 ticks answered by
            the compiled path, and the others per reason).
    """

    case: Case
    edges: int
    stats: dict[str, MethodStats]
    qp_steps: int = 0
    slack_steps: int = 0
    obstacle_rows: int = 0
    solver_stats: dict[str, int] = field(default_factory=dict)
    final_error: float = float("nan")
    travelled: float = float("nan")
    compile_s: float = float("nan")
    baseline_s: float = 0.0
    interleaved: Interleaved | None = None
    compiled_stats: dict[str, int] = field(default_factory=dict)

    def ratio(self, method: str) -> float:
        """Median step time of ``method`` over fleetd's [-]."""
        return self.stats[method].median / self.stats["fleetd"].median


def _gap(u: Array, ref: Array) -> float:
    d = np.abs(np.asarray(u) - np.asarray(ref))
    return float(np.max(d)) if np.all(np.isfinite(d)) else float("inf")


def _baseline_step(
    solve: Callable[[WheelProblem], BaselineResult],
    ctrl: Controller,
    poses: Array,
    obstacles: Array,
) -> tuple[BaselineResult, WheelProblem, float]:
    """Build the S2 problem at ``poses`` with the Controller's tasks and solve it; timed [s]."""
    t0 = time.perf_counter()
    state = FleetState.from_poses(poses, ctrl.offset, obstacles)
    problem = build_problem(ctrl.hierarchies["S2"], state, ctrl.limits)
    wp = WheelProblem.from_problem(problem)
    res = solve(wp)
    return res, wp, time.perf_counter() - t0


class _Stride:
    """Spreads a baseline's evaluations over the run within a time budget.

    Every state is evaluated while the budget allows it; when the mean time per evaluation says
    the remaining states would not fit, states are skipped evenly (a uniform subset of the same
    states).
    """

    def __init__(self, steps: int, budget_s: float) -> None:
        self.steps, self.budget = steps, budget_s
        self.next, self.spent, self.count = 0, 0.0, 0

    def due(self, k: int) -> bool:
        return k >= self.next

    def record(self, k: int, seconds: float) -> None:
        self.spent += seconds
        self.count += 1
        left = self.budget - self.spent
        remaining = self.steps - k - 1
        if left <= 0.0:
            self.next = self.steps
            return
        mean = self.spent / self.count
        self.next = k + max(1, math.ceil(mean * remaining / left))


def run_case(
    case: Case,
    methods: tuple[str, ...] = METHODS,
    obstacles: Array = OBSTACLES,
    budget_s: float = 40.0,
    progress: Callable[[str], None] | None = None,
    reps: int = 0,
) -> CaseResult:
    """Run ``case`` in closed loop and time every method on the states it visits.

    The Controller drives the loop (its command is integrated) and is timed on every step, in
    the loop's own consecutive steps. Then each baseline, in a loop of its own, is evaluated on
    the same states (so that no method runs with the caches another one left behind), all of
    them while its share (:data:`SHARES`) of
    ``budget_s`` [s] allows, else on an even subset (see :class:`_Stride`;
    :attr:`MethodStats.steps` says how many). The time the baselines took is in
    :attr:`CaseResult.baseline_s`. BLAS is pinned to one thread for the whole run. With
    ``reps`` > 0 and the default obstacles, :func:`interleaved` runs on the same states too.
    """
    config = fleet_config(case)
    ctrl = Controller(config)
    m = len(ctrl.edges)
    n2 = 2 * case.n
    stats = {k: MethodStats() for k in methods}
    out = CaseResult(case, m, stats)
    reference = HQPSolver()  # level 1 alone, for fleetd's leak (not timed)
    present = [k for k in methods if k != "fleetd"]
    total = sum(SHARES.get(k, 1.0) for k in present) or 1.0
    strides = {k: _Stride(case.steps, budget_s * SHARES.get(k, 1.0) / total) for k in present}
    with threadpool_limits(limits=1), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cvxpy's "solution may be inaccurate": counted instead
        solvers: dict[str, Any] = {
            "naive": NaiveProxsuiteHQP(),
            "naive_default": NaiveProxsuiteHQP(eps_infeasible=None),
        }
        if "cvxpy" in methods:
            t0 = time.perf_counter()
            cvx = CvxpyHQP(m, n2, len(obstacles))
            st0 = FleetState.from_poses(start_poses(case), ctrl.offset, obstacles)
            ctrl.navigation.set_target((1.0, 0.0, 0.0))
            _warm_compile(cvx, WheelProblem.from_problem(
                build_problem(ctrl.hierarchies["S2"], st0, ctrl.limits)))
            out.compile_s = time.perf_counter() - t0
            solvers["cvxpy"] = cvx
        # Warm-up, not timed: the same loop on a throwaway Controller (the first timed case of
        # a run measured twice its later figure without it: a CPU waking up, cold caches).
        warm = Case(case.n, case.edges, case.side, min(case.steps, 100), case.noise, case.seed)
        for _ in closed_loop(Controller(config), warm, obstacles):
            pass
        # fleetd alone first: the closed loop's own consecutive steps are what is timed
        run = list(closed_loop(ctrl, case, obstacles))
        for poses, r, dt in run:
            out.qp_steps += int(r.qp_solves > 0)
            state = FleetState.from_poses(poses, ctrl.offset, obstacles)
            problem = build_problem(ctrl.hierarchies["S2"], state, ctrl.limits)
            out.obstacle_rows += int(problem.levels[1].inequality is not None)
            alone = reference.solve(HQPProblem(problem.levels[:1], problem.wheel_map))
            leak = abs(r.level_residuals[0] - alone.level_residuals[0])
            stats["fleetd"].add(dt * 1e6, bool(r.solved), leak, 0.0, str(r.status))
        # then each baseline in a loop of its own over the very same states
        slack = [False] * len(run)
        for key, stride in strides.items():
            for k, (poses, r, _dt) in enumerate(run):
                if not stride.due(k):
                    continue
                b, wpb, tb = _baseline_step(solvers[key].solve, ctrl, poses, obstacles)
                stride.record(k, tb)
                slack[k] |= b.slack_level
                bleak = gap = excess = float("nan")
                if b.solved:
                    bleak = abs(wpb.residual1(b.w) - wpb.residual1(b.w1))
                    if r.solved:
                        gap = _gap(b.u, np.asarray(r.u))
                        w_ref = np.asarray(r.wheels).reshape(-1)
                        excess = wpb.residual2(w_ref) - wpb.residual2(b.w)
                stats[key].add(tb * 1e6, b.solved, bleak, gap, b.status, excess)
                if progress is not None and (k + 1) % 100 == 0:
                    progress(f"{case.name}: {key} {k + 1}/{case.steps} steps")
        out.slack_steps = sum(slack)
        if run:
            first, last = run[0][1], run[-1][1]
            out.final_error = float(last.formation_error_norm)
            out.travelled = float(np.linalg.norm(np.asarray(last.centroid) - first.centroid))
    if reps > 0 and obstacles is OBSTACLES:
        out.interleaved = interleaved(case, [poses for poses, _r, _dt in run], reps)
    out.solver_stats = dict(ctrl.solver.stats)
    out.compiled_stats = dict(ctrl.compiled_stats)
    out.baseline_s = sum(st.spent for st in strides.values())
    return out


def _warm_compile(cvx: CvxpyHQP, p: WheelProblem) -> None:
    """Solve every cvxpy level once so that the DPP compilation is done before timing."""
    cvx.solve(p)
    cvx.c1.value = p.A1 @ np.zeros(p.A1.shape[1])
    cvx.d.value = np.full(cvx.k, -1.0)
    cvx._solve(cvx.slack)
