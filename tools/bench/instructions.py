"""Instructions per ``Controller.step`` and per naive HQP step, counted by valgrind (callgrind).

``python -m tools.bench.instructions [--sizes 4 6 10]``. Wall times on a shared 2-core machine
move with the load (the same step measured 150 us quiet and 500 us under a test run); the
number of instructions executed does not. Each figure is the difference between two runs
under ``valgrind --tool=callgrind`` that replay the bench's closed-loop states
(:mod:`tools.bench.scenario`) once and three times, divided by twice the number of states,
so that the interpreter's start and the imports cancel out. Slow (a minute or two per figure)
and needs ``valgrind``; not part of ``make bench``. Instructions are not time: proxsuite's
compiled loops retire more instructions per cycle than the interpreter, so the naive HQP's
time ratio is higher than its instruction ratio (see ``docs/performance.md``).
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

METHODS = ("fleetd", "naive")


def _replay(method: str, n: int, states_path: str, reps: int) -> None:
    """The child: replay the states ``reps`` times through ``method`` (run under valgrind)."""
    from threadpoolctl import threadpool_limits

    from fleetd.control import Controller
    from tools.bench.baselines import NaiveProxsuiteHQP
    from tools.bench.scenario import GOAL, OBSTACLES, Case, fleet_config
    from tools.bench.step_bench import _baseline_step

    config = fleet_config(Case(n))
    with open(states_path, "rb") as fh:
        states = pickle.load(fh)
    with threadpool_limits(limits=1):
        for _ in range(reps):
            ctrl = Controller(config)
            if method == "fleetd":
                for poses in states:
                    ctrl.step(poses, goal=GOAL, obstacles=OBSTACLES, stage="S2")
            else:
                naive = NaiveProxsuiteHQP()
                ctrl.navigation.set_target(GOAL)
                for poses in states:
                    _baseline_step(naive.solve, ctrl, poses, OBSTACLES)


def _count(method: str, n: int, states_path: str, reps: int, out_dir: str) -> int:
    """Instructions (callgrind's ``Collected``) of one child run."""
    out = os.path.join(out_dir, f"cg.{method}.{n}.{reps}")
    cmd = ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
           "-m", "tools.bench.instructions", "--child", method, str(n), states_path, str(reps)]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    found = re.search(r"Collected : (\d+)", proc.stderr)
    if proc.returncode != 0 or found is None:
        raise RuntimeError(f"valgrind run failed ({proc.returncode}): {proc.stderr[-500:]}")
    return int(found.group(1))


def per_step(method: str, n: int, states_path: str, steps: int, out_dir: str) -> float:
    """Instructions per step of ``method`` at fleet size ``n`` [-]."""
    one = _count(method, n, states_path, 1, out_dir)
    three = _count(method, n, states_path, 3, out_dir)
    return (three - one) / (2 * steps)


def main(argv: list[str] | None = None) -> int:
    """Print instructions per step for every size and method."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--child"]:
        method, n, path, reps = args[1], int(args[2]), args[3], int(args[4])
        _replay(method, n, path, reps)
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4], metavar="N")
    ap.add_argument("--steps", type=int, default=300, help="closed-loop states per size (300)")
    opts = ap.parse_args(args)
    if shutil.which("valgrind") is None:
        print("tools.bench.instructions: valgrind is not installed", file=sys.stderr)
        return 2
    if opts.steps < 1 or any(n < 3 for n in opts.sizes):
        print("tools.bench.instructions: --steps must be >= 1 and sizes >= 3", file=sys.stderr)
        return 2
    from fleetd.control import Controller
    from tools.bench.scenario import Case, closed_loop, fleet_config

    with tempfile.TemporaryDirectory(prefix="fleetd-instr-") as tmp:
        for n in opts.sizes:
            case = Case(n, steps=opts.steps)
            states = [p for p, _r, _t in closed_loop(Controller(fleet_config(case)), case)]
            path = str(Path(tmp) / f"states{n}.pkl")
            with open(path, "wb") as fh:
                pickle.dump(states, fh)
            counts = {m: per_step(m, n, path, len(states), tmp) for m in METHODS}
            print(f"n={n}: fleetd {counts['fleetd'] / 1e3:,.0f} k instructions per step, "
                  f"naive {counts['naive'] / 1e3:,.0f} k "
                  f"(naive / fleetd {counts['naive'] / counts['fleetd']:.2f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
