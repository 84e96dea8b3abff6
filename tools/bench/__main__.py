"""``python -m tools.bench``: run the benchmark, print the table, write ``BENCHMARKS.md``."""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads; threadpoolctl pins it as well

import argparse  # noqa: E402
import gc  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m tools.bench`` options."""
    p = argparse.ArgumentParser(
        prog="python -m tools.bench",
        description="Time Controller.step in S2 beside cvxpy and naive proxsuite on the same "
        "closed-loop states, measure end-to-end latency across processes, write BENCHMARKS.md.",
    )
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 6, 10, 20, 50],
                   metavar="N", help="fleet sizes (default 4 6 10 20 50)")
    p.add_argument("--rigid-from", type=int, default=20, metavar="N",
                   help="also run 'rigid' edges for sizes >= N (default 20)")
    p.add_argument("--steps", type=int, default=300, help="closed-loop steps per case (300)")
    p.add_argument("--budget", type=float, default=120.0, metavar="S",
                   help="time budget of all the baselines over all cases [s] (default 120); "
                   "what a case leaves unused goes to the next ones")
    p.add_argument("--no-baselines", action="store_true", help="time the Controller only")
    p.add_argument("--reps", type=int, default=5, metavar="K",
                   help="interleaved fleetd / naive repetitions per case of --ratio-sizes (5)")
    p.add_argument("--ratio-sizes", type=int, nargs="+", default=[4, 6, 10], metavar="N",
                   help="fleet sizes of the interleaved ratio (4 6 10: issue 15's targets)")
    p.add_argument("--no-e2e", action="store_true", help="skip the end-to-end measurement")
    p.add_argument("--e2e-sizes", type=int, nargs="+", default=[4, 20], metavar="N",
                   help="fleet sizes of the end-to-end runs (default 4 20)")
    p.add_argument("--e2e-seconds", type=float, default=10.0, metavar="S",
                   help="measurement window of each end-to-end run [s] (default 10)")
    p.add_argument("--no-site", action="store_true", help="skip the site run (several teams)")
    p.add_argument("--site-teams", type=int, default=3, metavar="K",
                   help="teams of 4 fake robots in the site run (default 3)")
    p.add_argument("--site-seconds", type=float, default=20.0, metavar="S",
                   help="measurement window of the site run [s] (default 20)")
    p.add_argument("--no-planner", action="store_true",
                   help="skip the team planner's timing (tools/plan_bench.py)")
    p.add_argument("--planner-maps", type=int, default=20, metavar="K",
                   help="random maps of 50 obstacles in the planner's timing (default 20)")
    p.add_argument("--no-map", action="store_true",
                   help="skip the site map's figures (tools/bench/maps.py, issue 21)")
    p.add_argument("--no-profile", action="store_true", help="skip the pyinstrument profile")
    p.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"),
                   help="where to write the report (default BENCHMARKS.md); '-' = do not write")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the bench; returns the exit code (0, or 1 when an end-to-end run failed)."""
    args = build_parser().parse_args(argv)
    if args.steps < 1 or args.reps < 0 or any(n < 3 for n in args.sizes):
        print("python -m tools.bench: --steps must be >= 1, --reps >= 0 and sizes >= 3",
              file=sys.stderr)
        return 2

    from tools.bench import report
    from tools.bench.e2e import run_e2e
    from tools.bench.notes import analysis
    from tools.bench.profiling import profile_case, profile_daemon
    from tools.bench.scenario import Case
    from tools.bench.site import run_site
    from tools.bench.step_bench import METHODS, run_case

    t_start = time.monotonic()
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["make bench" if not given else ".venv/bin/python -m tools.bench",
                        *map(shlex.quote, given)])
    mach = report.machine(command)

    def say(msg: str) -> None:
        print(f"[bench {time.monotonic() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    cases = []
    for n in args.sizes:
        cases.append(Case(n, "all", steps=args.steps))
        if n >= args.rigid_from:
            cases.append(Case(n, "rigid", steps=args.steps))
    methods = ("fleetd",) if args.no_baselines else METHODS
    results = []
    bank = args.budget
    for i, case in enumerate(cases):
        share = max(bank, 0.0) / (len(cases) - i)
        say(f"step bench {case.name} (baselines: {share:.0f} s at most)")
        reps = args.reps if case.n in args.ratio_sizes and not args.no_baselines else 0
        r = run_case(case, methods, budget_s=share, progress=None, reps=reps)
        bank -= r.baseline_s
        results.append(r)
    e2e = []
    if not args.no_e2e:
        for n in args.e2e_sizes:
            say(f"end-to-end, {n} robots")
            e2e.append(run_e2e(n, args.e2e_seconds, progress=say))
    site = None
    if not args.no_site:
        say(f"site run, {args.site_teams} teams of 4 robots")
        site = run_site(args.site_teams, args.site_seconds, progress=say)
    planner = None
    if not args.no_planner:
        from tools.plan_bench import run as run_plan_bench

        say(f"team planner, {args.planner_maps} maps of 50 obstacles")
        planner = run_plan_bench(maps=max(1, args.planner_maps))
    site_map = None
    if not args.no_map:
        from tools.bench.maps import run as run_map_bench

        site_map = run_map_bench(progress=say)
    profiles = []
    if not args.no_profile:
        for case in cases:
            if (case.n, case.edges) in ((min(args.sizes), "all"), (max(args.sizes), "all")):
                say(f"profile {case.name}")
                profiles.append(profile_case(Case(case.n, case.edges, steps=min(args.steps, 300))))
    dprof = None
    if not args.no_profile:
        say("profile of the daemon's tick, 4 robots")
        dprof = profile_daemon(4, ticks=min(args.steps, 300))
    targets = report.targets(results, e2e, site, planner, site_map)
    print(report.console(results, e2e, targets, site, planner, site_map))
    mach.load_end = os.getloadavg()
    mach.wall_s = time.monotonic() - t_start
    if args.out != "-":
        notes = analysis(results, e2e, targets, profiles, dprof)
        text = report.markdown(
            mach, results, e2e, targets, profiles, notes, args.steps, dprof, site, planner,
            site_map,
        )
        Path(args.out).write_text(text)
        say(f"wrote {args.out}")
    say(f"done in {mach.wall_s:.0f} s")
    failed = any(e.error for e in e2e) or (site is not None and site.error is not None)
    del results, profiles, dprof
    gc.collect()  # free proxsuite objects held in reference cycles before nanobind's exit check
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
