"""What the HQP's bounds on its QP solvers cost: ``python -m tools.bench.qp_bounds``.

* **proxsuite at its bound**: one dense proxsuite call with the HQP's settings
  (``hqp.MAX_ITER`` outer and ``hqp.MAX_ITER_IN`` inner iterations, no infeasibility checks)
  and a tolerance it cannot reach, so that it runs to the bound, at the HQP's shapes: level 2
  over the rigid motions (3 variables, the wheel rows of 4 robots and 16 team rows as rows),
  and full-space levels of 4, 10, 20 and 50 robots (the box as proxsuite's box, with and
  without as many individual rows). The least wall time of ``--reps`` calls each (the machine
  is shared; the least is what the call costs).
* **The active-set solver**: its steps and wall time on the captured level-2 QPs of the
  warehouse route (``tests/data/warehouse_level2_qps.npz``) and on random level-2 QPs of 8
  robots with every wheel at a limit, and the time per step; times its bound
  (``smallqp.iteration_bound``) give its worst case.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]

SHAPES = [  # (label, variables, rows, box)
    ("level 2, 4 robots + 16 team rows", 3, 24, False),
    ("full space, 4 robots", 8, 0, True),
    ("full space, 10 robots, 10 rows", 20, 10, True),
    ("full space, 20 robots, 20 rows", 40, 20, True),
    ("full space, 50 robots", 100, 0, True),
    ("full space, 50 robots, 100 rows", 100, 100, True),
]


def proxsuite_at_bound(n: int, m: int, box: bool, reps: int, seed: int = 0) -> tuple[float, int]:
    """Least wall time [ms] of one call run to the HQP's bound, and its iterations."""
    from proxsuite import proxqp

    from fleetd.control import hqp

    rng = np.random.default_rng(seed)
    best, iters = np.inf, 0
    for _ in range(reps):
        A = rng.normal(size=(max(n - 3, 1), n))
        H = A.T @ A + 1e-10 * np.eye(n)
        g = rng.normal(size=n) * 30.0
        C = rng.normal(size=(m, n)) if m else None
        lo = np.full(m, -1e20) if m else None
        hi = np.abs(rng.normal(size=m)) if m else None
        qp = proxqp.dense.QP(n, 0, m, box_constraints=box)
        s = qp.settings
        s.eps_abs, s.eps_rel = 1e-300, 0.0  # never reached: the call runs to its bound
        s.max_iter, s.max_iter_in = hqp.MAX_ITER, hqp.MAX_ITER_IN
        s.eps_primal_inf = s.eps_dual_inf = 1e-14
        s.verbose = False
        if box:
            qp.init(H, g, None, None, C, lo, hi, -10.0 * np.ones(n), 10.0 * np.ones(n), True)
        else:
            qp.init(H, g, None, None, C, lo, hi, False)
        t0 = time.perf_counter()
        qp.solve()
        best = min(best, time.perf_counter() - t0)
        iters = max(iters, int(qp.results.info.iter))
    return best * 1e3, iters


def active_set_figures(reps: int) -> list[str]:
    """Steps and least wall times of the active-set solver on captured and random QPs."""
    from fleetd.control import smallqp
    from tests.test_smallqp import level2_qp

    d = np.load(ROOT / "tests" / "data" / "warehouse_level2_qps.npz")
    qps = [(d[f"H{i}"], d[f"g{i}"], d[f"C{i}"], d[f"l{i}"], d[f"u{i}"])
           for i in range(int(d["count"]))]
    rng = np.random.default_rng(1)
    corner = [tuple(level2_qp(rng, 8, "corner")) for _ in range(20)]
    lines = []
    for label, group in (("warehouse route's level 2 (captured)", qps),
                         ("level 2, 8 robots, every wheel at a limit", corner)):
        steps, times = [], []
        for H, g, C, lo, hi in group:
            best = np.inf
            for _ in range(reps):
                t0 = time.perf_counter()
                res = smallqp.solve(H, g, C, lo, hi)
                best = min(best, time.perf_counter() - t0)
            steps.append(res.iterations)
            times.append(best)
        per_step = sum(times) / max(sum(steps), 1) * 1e6
        bound = smallqp.iteration_bound(3, len(group[0][4]))
        lines.append(f"active-set solver, {label}: {len(group)} QPs, steps {min(steps)}-"
                     f"{max(steps)} (bound {bound}), {min(times) * 1e6:.0f}-"
                     f"{max(times) * 1e6:.0f} us each, {per_step:.0f} us a step "
                     f"(at its bound: {bound * per_step / 1e3:.1f} ms)")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Print the figures; 0."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.qp_bounds",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--reps", type=int, default=5, help="calls per figure, the least kept (5)")
    args = p.parse_args(argv)
    if args.reps < 1:
        p.error("--reps must be >= 1")
    from fleetd.control import hqp

    print(f"proxsuite at the HQP's bound (max_iter {hqp.MAX_ITER}, max_iter_in "
          f"{hqp.MAX_ITER_IN}), least of {args.reps} calls:")
    for label, n, m, box in SHAPES:
        ms, it = proxsuite_at_bound(n, m, box, args.reps)
        print(f"  {label} ({n} variables): {ms:.2f} ms, {it} iterations")
    for line in active_set_figures(args.reps):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
