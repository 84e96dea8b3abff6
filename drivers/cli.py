"""``fleet-driver``: the driver of one robot, or of several robots in one process.

Usage::

    fleet-driver --config C (--robot ID | --robots ID,ID,... | --all)
                 [--backend fake|can|serial|ros2] [--connect ENDPOINT]
                 [--zenoh-config FILE.json5] [--rate HZ] [--record FILE.jsonl]
                 [--simulate] [--port PORT] [--channel CH] [--interface IF]        (can / serial)
                 [--pose-noise M] [--latency MS] [--loss PCT] [--seed N]
                 [--pose-latency MS] [--lidar-fail-after-m M] [--lidar-fail-after-s S]  (fake)
                 [--ros2-connect ENDPOINT]                                         (ros2)
    fleet-driver --config C (--robot ID | --robots ... | --all) [--backend can|serial]
                 [--simulate] ... --zero

With ``--robots`` or ``--all`` one process (one Zenoh session, one loop thread) runs every
listed robot's driver, each with its own backend, deadman, e-stop, localization, ``state`` and
liveliness token (a robot whose backend faults stops alone); ``--record F.jsonl`` then writes
``F-<id>.jsonl`` per robot (or expands ``{robot}`` in the name), and the per-device options
(``--port``, ``--channel``, ``--interface``) are refused: put them in each robot's config entry.

Exit codes: 0 after SIGINT/SIGTERM (wheels zeroed, backend and session closed, within 2 s);
2 for a bad config, an unknown robot, a bad option or a backend that is not available (one-line
error on stderr, nothing moved); 1 when the Zenoh session or the backend cannot be opened.

``--zero`` (the systemd unit's ``ExecStopPost=``, after the driver process is gone): open the
port / bus, command zero (CAN: each drive target 0, quick stop, disable voltage; serial: zero
speed, acknowledged by the MCU) and exit 0 with one summary line on stdout, 1 when the device
cannot be reached; no Zenoh session is opened. With the fake backend there is nothing to stop:
exit 0 with a note.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from drivers.backends.base import MotorBackend, get_backend
from drivers.driver import Driver, run_drivers
from fleetd.args import add_connect, add_zenoh_config
from fleetd.config import load_config
from fleetd.errors import ConfigError, DriverError, FleetError
from fleetd.runtime.session import open_session_retry, with_zenoh_file, zenoh_config
from fleetd.runtime.signals import ignore_signals, stop_on_signals

FAKE_OPTIONS = {
    "pose_noise": "--pose-noise",
    "latency_ms": "--latency",
    "loss_pct": "--loss",
    "seed": "--seed",
    "lidar_fail_after_m": "--lidar-fail-after-m",
    "lidar_fail_after_s": "--lidar-fail-after-s",
}
HARDWARE_OPTIONS = {
    "can": {"channel": "--channel", "interface": "--interface"},
    "serial": {"port": "--port"},
    "ros2": {},
}


def build_parser() -> argparse.ArgumentParser:
    """Return the ``fleet-driver`` argument parser."""
    p = argparse.ArgumentParser(
        prog="fleet-driver",
        description="Run one robot's driver: loop, deadman, e-stop, publishing over Zenoh.",
    )
    p.add_argument("--config", required=True, help="fleet config (YAML)")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--robot", help="robot id in the config")
    who.add_argument(
        "--robots", metavar="ID,ID,...", help="several robots of the config in one process"
    )
    who.add_argument("--all", action="store_true", help="every robot of the config, one process")
    p.add_argument(
        "--backend",
        choices=["fake", "can", "serial", "ros2"],
        default=None,
        help="motor backend (default: driver.backend of the config)",
    )
    add_connect(p)
    add_zenoh_config(p)
    p.add_argument("--rate", type=float, metavar="HZ", help="loop rate [Hz] (driver.rate_hz)")
    p.add_argument("--record", metavar="FILE.jsonl", help="write one JSON line per tick")
    hw = p.add_argument_group("can / serial backends")
    hw.add_argument("--simulate", action="store_true", help="use the simulated device")
    hw.add_argument("--port", help="serial port (serial backend)")
    hw.add_argument("--channel", help="CAN channel (can backend)")
    hw.add_argument("--interface", help="python-can interface (can backend)")
    fk = p.add_argument_group("fake backend (tests)")
    fk.add_argument("--pose-noise", type=float, metavar="M", help="pose noise sigma [m]")
    fk.add_argument("--latency", type=float, metavar="MS", help="command latency [ms]")
    fk.add_argument("--loss", type=float, metavar="PCT", help="commands lost at random [%%]")
    fk.add_argument("--seed", type=int, metavar="N", help="random seed of noise and loss")
    fk.add_argument("--pose-latency", type=float, metavar="MS", help="publish poses this late [ms]")
    fk.add_argument(
        "--lidar-fail-after-m",
        type=float,
        metavar="M",
        help="fault injection: the lidar goes silent once the robot has travelled this far [m]",
    )
    fk.add_argument(
        "--lidar-fail-after-s",
        type=float,
        metavar="S",
        help="fault injection: the lidar goes silent this long after the first tick [s]",
    )
    r2 = p.add_argument_group("ros2 backend")
    r2.add_argument(
        "--ros2-connect",
        action="append",
        metavar="ENDPOINT",
        help="the robot's Zenoh router, e.g. tcp/192.168.131.1:7447 (repeatable; overrides "
        "ros2.connect)",
    )
    p.add_argument(
        "--zero",
        action="store_true",
        help="stop the wheels and exit, without Zenoh (after the driver died: systemd "
        "ExecStopPost=); CAN: target 0, quick stop, disable voltage",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return p


def backend_options(args: argparse.Namespace, backend: str) -> dict[str, Any]:
    """Return the backend keyword options given on the command line.

    Raises:
        ConfigError: an option given that the chosen backend does not take.

    """
    names = (*FAKE_OPTIONS, "port", "channel", "interface")
    given = {n: getattr(args, _dest(n)) for n in names if getattr(args, _dest(n)) is not None}
    allowed = set(FAKE_OPTIONS) if backend == "fake" else set(HARDWARE_OPTIONS[backend])
    flags = {**FAKE_OPTIONS, **HARDWARE_OPTIONS["can"], **HARDWARE_OPTIONS["serial"]}
    wrong = [flags[n] for n in given if n not in allowed]
    if wrong:
        raise ConfigError(f"option {', '.join(wrong)} does not apply to the {backend} backend")
    if args.pose_latency is not None and backend != "fake":
        raise ConfigError(f"option --pose-latency does not apply to the {backend} backend")
    ros2_connect = getattr(args, "ros2_connect", None)
    if ros2_connect and backend != "ros2":
        raise ConfigError(f"option --ros2-connect does not apply to the {backend} backend")
    opts: dict[str, Any] = dict(given)
    if ros2_connect:
        opts["connect"] = list(ros2_connect)
    if backend != "fake":
        opts["simulate"] = bool(args.simulate)
    return opts


def robot_ids(args: argparse.Namespace, all_ids: list[str]) -> list[str]:
    """The robot ids this process drives (``--robot``, ``--robots`` or ``--all``).

    Raises:
        ConfigError: an empty or repeated id in ``--robots``.
    """
    if args.all:
        return list(all_ids)
    if args.robots is not None:
        ids = [r.strip() for r in str(args.robots).split(",")]
        if not ids or any(not r for r in ids):
            raise ConfigError(f"--robots must be comma-separated ids, got {args.robots!r}")
        dup = sorted({r for r in ids if ids.count(r) > 1})
        if dup:
            raise ConfigError(f"--robots repeats {dup}")
        return ids
    return [str(args.robot)]


def record_path(record: str | None, robot: str, several: bool) -> str | None:
    """Robot ``robot``'s record file: ``{robot}`` expanded, or ``-<id>`` before the suffix."""
    if record is None:
        return None
    if "{robot}" in record:
        return record.replace("{robot}", robot)
    if not several:
        return record
    p = Path(record)
    return str(p.with_name(f"{p.stem}-{robot}{p.suffix}"))


def _dest(name: str) -> str:
    return {"latency_ms": "latency", "loss_pct": "loss"}.get(name, name)


def _one_line(exc: BaseException) -> str:
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def run_zero(backend: Any, name: str) -> int:
    """``--zero``: stop the device of ``backend`` once; return the exit code."""
    zero = getattr(backend, "zero", None)
    if zero is None:
        print(f"fleet-driver: --zero: the {name} backend drives no hardware, nothing to stop")
        return 0
    try:
        summary = zero()
    except (FleetError, OSError) as exc:
        print(f"fleet-driver: error: --zero: {_one_line(exc)}", file=sys.stderr)
        return 1
    print(f"fleet-driver: --zero: {summary}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run ``fleet-driver``; return the process exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(asctime)s fleet-driver %(levelname)s %(message)s",
    )
    stop = stop_on_signals()
    backends: list[tuple[str, MotorBackend]] = []

    def close_backends() -> None:
        for _, b in backends:
            try:
                b.close()
            except Exception as exc:
                print(f"fleet-driver: error closing a backend: {_one_line(exc)}", file=sys.stderr)

    try:
        config = load_config(args.config)
        zc = with_zenoh_file(config.zenoh, args.zenoh_config)
        ids = robot_ids(args, config.robot_ids())
        indices = [config.index_of(r) for r in ids]
        several = args.robot is None
        backend_name = args.backend or config.driver.backend
        options = backend_options(args, backend_name)
        device = ("port", "channel", "interface", "connect")
        if several and any(options.get(k) is not None for k in device):
            raise ConfigError(
                "--port, --channel, --interface and --ros2-connect name one device: with "
                "--robots / --all put them in each robot's config entry (robots[i].can, "
                "robots[i].serial, robots[i].ros2)"
            )
        backend_cls = get_backend(backend_name)
        if args.rate is not None and not (0.0 < args.rate <= 1000.0):
            raise ConfigError(f"--rate must be in (0, 1000] Hz, got {args.rate}")
        for rid, index in zip(ids, indices, strict=True):
            backends.append((rid, backend_cls(config, index, **options)))
    except FleetError as exc:  # ConfigError, BackendUnavailable
        print(f"fleet-driver: error: {_one_line(exc)}", file=sys.stderr)
        close_backends()
        return 2
    if args.zero:  # a SIGTERM meanwhile only sets `stop`: the zeroing runs to its end
        return max(run_zero(b, backend_name) for _, b in backends)

    try:
        session = open_session_retry(
            lambda: zenoh_config(zc, connect=args.connect), give_up=stop.is_set
        )
    except ConfigError as exc:
        print(f"fleet-driver: error: {_one_line(exc)}", file=sys.stderr)
        close_backends()
        return 2
    except FleetError as exc:
        print(f"fleet-driver: error: {_one_line(exc)}", file=sys.stderr)
        close_backends()
        return 1
    if session is None:  # SIGINT/SIGTERM while waiting for the router: nothing ever moved
        close_backends()
        return 0

    code = 0
    drivers: list[Driver] = []
    try:
        try:
            for rid, backend in backends:
                drivers.append(
                    Driver(
                        config,
                        rid,
                        backend,
                        session,
                        rate_hz=args.rate,
                        record=record_path(args.record, rid, several),
                        pose_latency_ms=args.pose_latency,
                    )
                )
        except (ConfigError, DriverError, FleetError, OSError) as exc:
            print(f"fleet-driver: error: {_one_line(exc)}", file=sys.stderr)
            for d in drivers:
                d.shutdown()
            close_backends()
            return 2 if isinstance(exc, ConfigError) else 1
        rate = args.rate if args.rate is not None else config.driver.rate_hz
        run_drivers(drivers, rate, stop)  # returns after the stop, wheels zeroed, closed
    except Exception as exc:  # last line of defence: stop the wheels and say why
        print(f"fleet-driver: error: {_one_line(exc)}", file=sys.stderr)
        code = 1
        for d in drivers:
            d.shutdown()
        close_backends()
    finally:
        ignore_signals()  # a second Ctrl-C during shutdown must not turn exit 0 into -SIGINT
        try:
            session.close()
        except Exception:
            pass
    return code


if __name__ == "__main__":
    sys.exit(main())
