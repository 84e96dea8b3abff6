"""The ``fleetd`` command line: ``fleetd run | router | demo`` (and the subcommands of the table).

Subcommands are registered from :data:`fleetd.args.SUBCOMMANDS`: each entry names a function
``add_parser(sub)`` that adds its parser to the argparse subparsers ``sub`` and sets
``func=<handler(args) -> exit code>``. Adding a subcommand is one line in the table.

Exit codes: 0 success; 1 runtime failure (e.g. Zenoh cannot open, the demo timed out);
2 bad input (invalid config or arguments), with a one-line reason on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable, Sequence
from typing import Any

from fleetd.args import (
    SUBCOMMANDS,
    add_connect,
    add_foxglove,
    add_foxglove_operator,
    add_zenoh_config,
    parse_hostport,
)
from fleetd.errors import ConfigError, FleetError
from fleetd.runtime.signals import ignore_signals, stop_on_signals

log = logging.getLogger("fleetd")


# ---------------------------------------------------------------------------- fleetd run
def add_run(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fleetd run --config C [--record FILE.jsonl] [--connect EP] [--zenoh-config F] [...]``."""
    p = sub.add_parser(
        "run",
        help="run the fleet daemon (the control loop)",
        description="Run the fleet daemon: the fixed-rate control loop over Zenoh.",
    )
    p.add_argument("--config", "-c", required=True, help="fleet config (YAML)")
    p.add_argument(
        "--record",
        metavar="FILE.jsonl|FILE.mcap",
        help="write the record here: .jsonl JSON lines (appended to), .mcap MCAP with the live "
        "view's channels (an existing file is kept: a new name is chosen)",
    )
    add_foxglove(p)
    add_foxglove_operator(p)
    add_connect(p)
    add_zenoh_config(p)
    p.add_argument(
        "--state-file",
        metavar="FILE",
        help="keep the goal across restarts in this file (overrides config state_file)",
    )
    p.set_defaults(func=cmd_run)
    return p


def cmd_run(args: argparse.Namespace) -> int:
    """Run the daemon until SIGINT/SIGTERM."""
    from fleetd.config import load_config
    from fleetd.runtime.daemon import Daemon
    from fleetd.runtime.session import open_session_retry, with_zenoh_file, zenoh_config

    stop = stop_on_signals()
    config = load_config(args.config)
    live = None
    operator = bool(getattr(args, "foxglove_operator", False))
    if operator and not args.foxglove:
        raise ConfigError("--foxglove-operator needs --foxglove [HOST:]PORT")
    if args.foxglove:
        from fleetd.view.foxglove import require_foxglove

        live = parse_hostport(args.foxglove)  # bad input: exit 2 before anything starts
        require_foxglove()  # not installed: a clear error before anything starts
    zc = with_zenoh_file(config.zenoh, args.zenoh_config)
    # the router may be starting at the same time: retry for a few seconds
    session = open_session_retry(
        lambda: zenoh_config(zc, connect=args.connect), give_up=stop.is_set
    )
    if session is None:  # SIGINT/SIGTERM while waiting for the router: nothing was sent
        return 0
    try:
        record, sinks = args.record, []
        if live is not None:
            record, sinks = None, [_live_sink(config, session, live, args.record, operator)]
            if args.record and not str(args.record).lower().endswith(".mcap"):
                record = args.record
        daemon = Daemon(
            config, session, record=record, state_file=args.state_file, sinks=sinks
        )
        log_actions = getattr(daemon.recorder, "log_actions", None)
        if log_actions is not None:  # an MCAP record: the actions on /fleet/log
            from fleetd.runtime import keys as K

            log_actions(session, K.Keys(config.fleet))
        daemon.run(stop)
    finally:
        if stop.is_set():
            ignore_signals()
        session.close()
    return 0


def _live_sink(
    config: Any,
    session: Any,
    server: tuple[str, int],
    record: str | None,
    operator: bool = False,
) -> Any:
    """The Foxglove server of ``fleetd run --foxglove`` (and the MCAP record, if ``.mcap``).

    Its services put on the fleet's keys through the daemon's session, exactly like ``zenoh
    put``: ``estop`` always; with ``operator`` (``--foxglove-operator``) also goals from
    ``/fleet/goal`` and ``cancel``, ``resume``, ``confirm``. Every put on those keys, from
    anyone, goes to ``/fleet/log`` with who sent it.
    """
    import time

    from fleetd.runtime import keys as K
    from fleetd.runtime.record import free_path
    from fleetd.view.actions import attachment
    from fleetd.view.foxglove import FoxgloveOperator, FoxgloveSink

    keys = K.Keys(config.fleet)

    def put(leaf: str, payload: bytes, att: bytes) -> str:
        key = f"{keys.prefix}/{leaf}"
        session.put(key, payload, attachment=att)
        return key

    def estop() -> str:
        payload = K.encode({"t": time.time(), "source": "foxglove"})
        return put("estop", payload, attachment("foxglove"))

    mcap = None
    if record and str(record).lower().endswith(".mcap"):
        mcap = free_path(record)
    sink = FoxgloveSink(
        config,
        mcap=mcap,
        server=server,
        estop=estop,
        operator=FoxgloveOperator(put) if operator else None,
        source="daemon",
    )
    sink.log_actions(session, keys)
    return sink


# ---------------------------------------------------------------------------- fleetd router
def add_router(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """``fleetd router [--config C] [--listen EP] [--connect EP] [--zenoh-config F]``."""
    p = sub.add_parser(
        "router",
        help="run the fleet's Zenoh router",
        description=(
            "Run a Zenoh session in router mode (no zenohd needed), listening on "
            "zenoh.router_listen (default tcp/127.0.0.1:7447)."
        ),
    )
    p.add_argument("--config", "-c", help="fleet config (YAML); its zenoh: section is used")
    p.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        help="endpoint to listen on (repeatable; overrides zenoh.router_listen)",
    )
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="another router to connect to, e.g. a robot's (repeatable; overrides "
        "zenoh.router_connect)",
    )
    add_zenoh_config(p)
    p.set_defaults(func=cmd_router)
    return p


def cmd_router(args: argparse.Namespace) -> int:
    """Run the router until SIGINT/SIGTERM."""
    from fleetd.config import ZenohConfig, load_config
    from fleetd.runtime.session import (
        endpoint_in_use,
        open_session,
        router_config,
        with_zenoh_file,
    )

    stop = stop_on_signals()
    zc = load_config(args.config).zenoh if args.config else ZenohConfig()
    zc = with_zenoh_file(zc, args.zenoh_config)
    listen = list(args.listen) if args.listen else list(zc.router_listen)
    connect = list(args.connect) if args.connect else list(zc.router_connect)
    try:
        session = open_session(router_config(zc, listen=listen, connect=connect))
    except FleetError:
        taken = [ep for ep in listen if endpoint_in_use(ep)]
        if not taken:
            raise
        print(
            f"fleetd router: cannot listen on {taken[0]}: the port is taken (another fleetd "
            "router, or a ROS 2 rmw_zenohd on its default 7447?); connect the fleet to that "
            "router or listen elsewhere (--listen, zenoh.router_listen)",
            file=sys.stderr,
        )
        return 1
    try:
        log.info("fleetd router listening on %s", ", ".join(listen))
        print(f"fleetd router: listening on {', '.join(listen)}", file=sys.stderr, flush=True)
        while not stop.is_set():
            stop.wait(0.5)
    finally:
        if stop.is_set():
            ignore_signals()
        session.close()
    return 0


# ---------------------------------------------------------------------------- main
def _load(target: str) -> Callable[[argparse._SubParsersAction], Any]:
    module, _, name = target.partition(":")
    fn: Callable[[argparse._SubParsersAction], Any] = getattr(importlib.import_module(module), name)
    return fn


def build_parser() -> argparse.ArgumentParser:
    """Build the ``fleetd`` parser with every subcommand of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="fleetd",
        description="fleetd: a fleet of differential-drive robots carrying one payload "
        "(HQP formation control over Zenoh).",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="log level on stderr (default INFO)",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for _name, target in SUBCOMMANDS:
        _load(target)(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleetd`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        code = args.func(args)
    except ConfigError as exc:
        print(f"fleetd {args.command}: {exc}", file=sys.stderr)
        return 2
    except FleetError as exc:
        print(f"fleetd {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
