"""The daemon's I/O floor: a minimal zenoh-python process that does the daemon's I/O and no more.

It subscribes to the fleet's ``robot/*/pose``, ``robot/*/wheels`` and ``robot/*/state`` keys,
parses every sample as JSON (the standard library's ``json.loads``) and keeps the latest of each
robot, and puts one JSON command per robot per period (``v``, ``omega``, ``left``, ``right``
zero, ``t``, ``seq``, ``tick`` and the ``pose_seq`` of the robot's latest pose) on keys of its
own, ``fleet/<fleet>/floor/<id>/cmd``, so the fleet is not disturbed. No validation, no control,
no telemetry, no status: what is left is the cost of Zenoh and the interpreter for the same
traffic, measured in the same run as the daemon (:mod:`tools.bench.e2e`), which makes the
daemon's CPU a ratio that the machine's speed of the moment cancels out of.

It uses zenoh-python the plain way (callback subscribers, declared publishers, a sleep to the
next period's deadline) and nothing of fleetd, so that it stays the floor whatever the daemon
does. Loopback only: multicast scouting off, one ``--connect`` endpoint.

Usage::

    python -m tools.bench.floor --connect tcp/127.0.0.1:7447 --fleet demo \
        --robots r1,r2,r3,r4 --rate 50 [--seconds S]

It runs until SIGINT / SIGTERM (or ``--seconds``), then prints one JSON line: ``samples`` (per
key leaf), ``bad`` (samples that were not JSON objects) and ``cmds`` (commands put).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

import zenoh

LEAVES = ("pose", "wheels", "state")
"""The driver keys under ``robot/<id>/`` the floor subscribes to (the daemon's own)."""


def floor_key(fleet: str, robot_id: str) -> str:
    """``fleet/<fleet>/floor/<id>/cmd``: where the floor puts its commands."""
    return f"fleet/{fleet}/floor/{robot_id}/cmd"


class Floor:
    """The floor's state: the latest sample of every robot and key, and the counts.

    Args:
        fleet: the fleet name.
        robots: the robot ids.
    """

    def __init__(self, fleet: str, robots: list[str]) -> None:
        self.fleet = fleet
        self.robots = robots
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], Any] = {}
        self.samples = dict.fromkeys(LEAVES, 0)
        self.bad = 0
        self.cmds = 0

    def callback(self, leaf: str) -> Any:
        """The subscriber callback of ``leaf``: parse the sample as JSON, keep it."""
        def cb(sample: zenoh.Sample) -> None:
            rid = str(sample.key_expr).split("/")[-2]
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                msg = None
            with self.lock:
                self.samples[leaf] += 1
                if isinstance(msg, dict):
                    self.latest[(rid, leaf)] = msg
                else:
                    self.bad += 1

        return cb

    def commands(self, tick: int) -> list[bytes]:
        """One command per robot (zero speeds; the latest pose's ``seq``), JSON-encoded."""
        t = time.time()
        out = []
        with self.lock:
            for rid in self.robots:
                pose = self.latest.get((rid, "pose"))
                msg: dict[str, Any] = {"t": t, "seq": tick, "v": 0.0, "omega": 0.0,
                                       "left": 0.0, "right": 0.0, "tick": tick}
                if pose is not None and isinstance(pose.get("seq"), int):
                    msg["pose_seq"] = pose["seq"]
                out.append(json.dumps(msg).encode())
        return out


def run(connect: str, fleet: str, robots: list[str], rate_hz: float,
        stop: threading.Event) -> Floor:
    """Run the floor until ``stop`` is set; return its counts."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    floor = Floor(fleet, robots)
    try:
        subs = [session.declare_subscriber(f"fleet/{fleet}/robot/*/{leaf}", floor.callback(leaf))
                for leaf in LEAVES]
        pubs = [session.declare_publisher(floor_key(fleet, rid)) for rid in robots]
        period = 1.0 / rate_hz
        deadline = time.monotonic()
        tick = 0
        while not stop.is_set():
            deadline += period
            left = deadline - time.monotonic()
            if left > 0:
                stop.wait(left)
            else:
                deadline = time.monotonic()  # late: no burst to catch up
            tick += 1
            for pub, payload in zip(pubs, floor.commands(tick), strict=True):
                pub.put(payload)
            floor.cmds += len(pubs)
        for s in subs:
            s.undeclare()
        for p in pubs:
            p.undeclare()
    finally:
        session.close()
    return floor


def main(argv: list[str] | None = None) -> int:
    """Run the floor process; print its counts as one JSON line on exit."""
    p = argparse.ArgumentParser(prog="python -m tools.bench.floor", description=__doc__.split(
        "\n\n")[0])
    p.add_argument("--connect", required=True, metavar="ENDPOINT",
                   help="the router, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--fleet", required=True, help="the fleet name (keys under fleet/<fleet>/)")
    p.add_argument("--robots", required=True, help="robot ids, comma-separated")
    p.add_argument("--rate", type=float, default=50.0, help="commands per robot [Hz] (50)")
    p.add_argument("--seconds", type=float, default=None, help="stop after S [s] (default: "
                   "at SIGINT / SIGTERM)")
    args = p.parse_args(argv)
    robots = [r for r in args.robots.split(",") if r]
    if not robots or not args.rate > 0 or (args.seconds is not None and not args.seconds > 0):
        print("python -m tools.bench.floor: --robots must name a robot, --rate and --seconds "
              "must be > 0", file=sys.stderr)
        return 2
    if not args.connect.startswith("tcp/127.0.0.1:"):
        print("python -m tools.bench.floor: --connect must be tcp/127.0.0.1:PORT (loopback)",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.seconds is not None:
        threading.Timer(args.seconds, stop.set).start()
    floor = run(args.connect, args.fleet, robots, args.rate, stop)
    print(json.dumps({"samples": floor.samples, "bad": floor.bad, "cmds": floor.cmds}),
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
