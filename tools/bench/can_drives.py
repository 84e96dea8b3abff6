"""``python -m tools.bench.can_drives``: the CAN backend against real drives' dictionaries.

For each dictionary of ``tests/eds_drive.py`` (Technosoft iPOS, maxon EPOS2, Nanotec CL3,
canopen's e35) and the project's own simulated drive as the baseline of the same run: two
emulated drives on a python-can ``virtual`` bus in this process, the backend with the default
config (``can.eds`` = the drive's EDS), then per repetition:

- ``open`` [s]: ``Cia402Backend.open()``;
- ``feedback`` [ms]: median and 90th percentile of the TPDO1 intervals while driving 2 rad/s
  for ``--seconds`` (configured: ``can.pdo_period_ms`` = 10 ms; target: median <= 15 ms);
- ``silent`` [ms]: from the last call into the backend (a hung driver loop) to the drive's last
  host heartbeat / guarding frame (at most ``host_timeout_ms`` / 2 = 150 ms by design);
- ``trip`` [ms]: from that last frame to the drive's watchdog event, on the drive's clock
  (target: ``host_timeout_ms`` + 100 = 400 ms; node guarding: life time 3 x 100 ms);
- ``stop`` [ms]: from that last frame to velocity actual 0 (the trip plus the emulator's motor,
  ``tau`` = 10 ms).

The machine's load shows in every figure (the drives share the process with the backend);
compare each drive with the baseline of the same run.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import yaml

from drivers.backends.cia402 import Cia402Backend
from drivers.devices.cia402_sim import Cia402Drive
from fleetd.config import parse_config
from tests.eds_drive import DRIVES, RealDrive

ROOT = Path(__file__).resolve().parents[2]
HOST_TIMEOUT_MS = 300
"""The default ``can.host_timeout_ms`` [ms]."""


@dataclass
class Figures:
    """One dictionary's measurements over the repetitions (each list: one value per drive)."""

    name: str
    watchdog: str = ""
    opens: list[float] = field(default_factory=list)
    median_ms: list[float] = field(default_factory=list)
    p90_ms: list[float] = field(default_factory=list)
    silent_ms: list[float] = field(default_factory=list)
    trip_ms: list[float] = field(default_factory=list)
    stop_ms: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def measure(drive: RealDrive | None, reps: int, seconds: float, folder: Path) -> Figures:
    """Run one dictionary (None: the project's built-in one) ``reps`` times."""
    fig = Figures(drive.title if drive else "fleetd's simulated drive (built-in dictionary)")
    for rep in range(reps):
        channel = f"bench-can-{drive.key if drive else 'builtin'}-{rep}"
        data = yaml.safe_load((ROOT / "config" / "square4.yaml").read_text())
        data["can"] = {"interface": "virtual", "channel": channel}
        if drive is not None:
            data["can"]["eds"] = drive.eds_path(folder)
        pair = [
            drive.start(channel, n) if drive else Cia402Drive(channel, n, tau=0.01).start()
            for n in (1, 2)
        ]
        listener = can.Bus(interface="virtual", channel=channel)
        b = Cia402Backend(parse_config(data), 0)
        try:
            t0 = time.monotonic()
            b.open()
            fig.opens.append(time.monotonic() - t0)
            st = b.status()
            fig.watchdog = (
                "heartbeat" if st.counters["watchdog_heartbeat_drives"] else "node guarding"
            )
            while listener.recv(timeout=0) is not None:
                pass
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                b.step(time.monotonic())
                b.set_wheel_speeds(2.0, 2.0)
                time.sleep(0.02)
            t_hang = time.monotonic()  # nothing calls the backend from here on
            msgs = []
            while (msg := listener.recv(timeout=0)) is not None:
                msgs.append(msg)
            for d in pair:
                times = [m.timestamp for m in msgs if m.arbitration_id == 0x180 + d.node_id]
                gaps = [1000 * (y - x) for x, y in itertools.pairwise(times)]
                fig.median_ms.append(statistics.median(gaps))
                fig.p90_ms.append(_percentile(gaps, 0.9))
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and not all(d.stopped_t for d in pair):
                time.sleep(0.01)
            for d in pair:
                if not d.trips or d.host_signal_t is None or d.stopped_t is None:
                    fig.failures.append(f"rep {rep} node {d.node_id}: did not stop within 5 s")
                    continue
                fig.silent_ms.append(1000 * (d.host_signal_t - t_hang))
                fig.trip_ms.append(1000 * (d.trips[0] - d.host_signal_t))
                fig.stop_ms.append(1000 * (d.stopped_t - d.host_signal_t))
        except Exception as exc:  # a refusal is a result of the run, not a crash of the tool
            fig.failures.append(f"rep {rep}: {exc}")
        finally:
            b.close()
            listener.shutdown()
            for d in pair:
                d.stop()
    return fig


def _span(values: list[float], fmt: str = "{:.0f}") -> str:
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return (
        fmt.format(lo) if fmt.format(lo) == fmt.format(hi) else f"{fmt.format(lo)}-{fmt.format(hi)}"
    )


def report(figures: list[Figures], reps: int) -> str:
    """The Markdown table of the run."""
    target = HOST_TIMEOUT_MS + 100
    lines = [
        f"CAN backend, default config, {reps} repetitions x 2 drives (ranges: min-max).",
        "",
        "| dictionary | watchdog | open [s] | feedback median / p90 [ms] | silent [ms] | trip "
        f"[ms] (<= {target}) | stop [ms] | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in figures:
        ok = not f.failures and f.trip_ms and max(f.trip_ms) <= target and max(f.median_ms) <= 15.0
        verdict = "ok" if ok else "; ".join(f.failures) or "over target"
        lines.append(
            f"| {f.name} | {f.watchdog} | {_span(f.opens, '{:.2f}')} | "
            f"{_span(f.median_ms, '{:.1f}')} / {_span(f.p90_ms, '{:.1f}')} | "
            f"{_span(f.silent_ms)} | {_span(f.trip_ms)} | {_span(f.stop_ms)} | {verdict} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Measure every dictionary and print the table; exit 1 when one misses a target."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.can_drives", description=__doc__)
    p.add_argument("--reps", type=int, default=5, help="repetitions per dictionary (5)")
    p.add_argument("--seconds", type=float, default=1.0, help="driving time per repetition [s]")
    args = p.parse_args(argv)
    if args.reps < 1 or args.seconds <= 0.2:
        p.error("--reps must be >= 1 and --seconds > 0.2")
    with tempfile.TemporaryDirectory() as tmp:
        figures = [measure(None, args.reps, args.seconds, Path(tmp))]
        figures += [measure(d, args.reps, args.seconds, Path(tmp)) for d in DRIVES]
    print(report(figures, args.reps))
    bad = [
        f for f in figures if f.failures or not f.trip_ms or max(f.trip_ms) > HOST_TIMEOUT_MS + 100
    ]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
