"""``make bench``: the control step against cvxpy and naive proxsuite, and end-to-end latency.

Run ``.venv/bin/python -m tools.bench --help``. Modules:

- :mod:`tools.bench.scenario`: the fleets (regular polygons) and the closed-loop S2 runs;
- :mod:`tools.bench.baselines`: the same S2 HQP in cvxpy (Clarabel) and in naive proxsuite;
- :mod:`tools.bench.step_bench`: times all three on the same states, checks they agree;
- :mod:`tools.bench.e2e`: pose-to-command latency, loop jitter and daemon CPU across processes;
- :mod:`tools.bench.profiling`: a pyinstrument profile of the step;
- :mod:`tools.bench.report`: the tables, the targets of issue 6 and ``BENCHMARKS.md``;
- :mod:`tools.bench.tick_load`: the daemon's tick while 50-obstacle replans and an MCAP record
  run (issue 20.7; on its own: ``python -m tools.bench.tick_load``, not part of ``make bench``).

This package module imports nothing heavy, so that ``__main__`` can set the BLAS thread
environment before numpy loads.
"""
