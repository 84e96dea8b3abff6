"""Turn a robot's wheels at a fixed speed until killed: the victim of the kill -9 tests.

``python -m tests.hardware.spin --config C --robot ID --backend can|serial --speed W
[--interface IF --channel CH | --port PORT] [--hang-after S]`` opens the backend, prints
``spinning`` once the wheels are commanded, then commands ``W`` [rad/s] on both wheels at 50 Hz,
forever. The test kills it with SIGKILL: nothing of the process's shutdown path runs, as on a
crash. With ``--hang-after S`` the loop stops calling the backend after ``S`` seconds and
prints ``hung``, while the process (and its bus) stays alive: a driver loop that hangs.
"""

from __future__ import annotations

import argparse
import sys
import time

from drivers.backends.base import get_backend
from fleetd.config import load_config


def main() -> int:
    """Spin until killed."""
    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--robot", required=True)
    p.add_argument("--backend", choices=["can", "serial"], required=True)
    p.add_argument("--speed", type=float, required=True, help="wheel speed [rad/s]")
    p.add_argument("--interface")
    p.add_argument("--channel")
    p.add_argument("--port")
    p.add_argument("--hang-after", type=float, help="stop calling the backend after S [s]")
    args = p.parse_args()
    config = load_config(args.config)
    options = {"interface": args.interface, "channel": args.channel, "port": args.port}
    options = {k: v for k, v in options.items() if v is not None}
    backend = get_backend(args.backend)(config, config.index_of(args.robot), **options)
    backend.open()
    printed = False
    hang_at = None if args.hang_after is None else time.monotonic() + args.hang_after
    while True:
        if hang_at is not None and time.monotonic() >= hang_at:
            print("hung", flush=True)
            while True:  # alive, the bus open, nothing calls the backend
                time.sleep(1.0)
        backend.step(time.monotonic())
        backend.set_wheel_speeds(args.speed, args.speed)
        if not printed:
            print("spinning", flush=True)
            printed = True
        time.sleep(0.02)


if __name__ == "__main__":
    sys.exit(main())
