"""The machine's own timer jitter: a process that runs the daemon's loop timer and does nothing.

The end-to-end bench runs it beside the fleet, over the same window, as the baseline of the
daemon's loop period jitter: whatever this probe measures (scheduling and virtual-machine
stalls of a process that only sleeps) no control loop on this machine can beat.

Usage::

    python -m tools.bench.probe --seconds 10 --rate 50   # prints one JSON line
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from fleetd.runtime.rate import RateTimer


def jitter_ms(seconds: float, rate_hz: float) -> list[float]:
    """``|period - 1/rate|`` [ms] of every tick of an empty :class:`RateTimer` loop."""
    timer = RateTimer(rate_hz, phase=0.0)
    stop = threading.Event()
    end = time.monotonic() + seconds
    out: list[float] = []
    while time.monotonic() < end:
        timer.wait(stop)
        timer.done()
        if timer.last_period is not None:
            out.append(abs(timer.last_period - timer.period) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the probe; print ``{"jitter_ms": [...], "cpu_s": its own CPU time [s]}`` on one line."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.probe", description=__doc__)
    p.add_argument("--seconds", type=float, default=10.0, help="how long [s] (default 10)")
    p.add_argument("--rate", type=float, default=50.0, help="loop rate [Hz] (default 50)")
    args = p.parse_args(argv)
    if not (args.seconds > 0 and args.rate > 0):
        print("python -m tools.bench.probe: --seconds and --rate must be > 0", file=sys.stderr)
        return 2
    jit = jitter_ms(args.seconds, args.rate)
    print(json.dumps({"jitter_ms": jit, "cpu_s": time.process_time()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
