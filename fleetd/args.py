"""The command line's shared pieces: the subcommand table, argument builders, ``[HOST:]PORT``.

A leaf (it imports nothing of fleetd but the errors), so that every command's module can add the
same options without importing the command line itself (``fleetd/cli.py`` is the top floor:
nothing imports it; ``tests/test_layout.py``). Used by ``fleetd/cli.py``, ``fleetd/demo.py``,
``fleetd/sim.py``, ``fleetd/view/page.py`` and ``drivers/cli.py``.
"""

from __future__ import annotations

import argparse

from fleetd.errors import ConfigError

SUBCOMMANDS: list[tuple[str, str]] = [
    ("run", "fleetd.cli:add_run"),
    ("router", "fleetd.cli:add_router"),
    ("demo", "fleetd.demo:add_parser"),
    ("sim", "fleetd.sim:add_parser"),
    ("plot", "fleetd.plot:add_parser"),
    ("view", "fleetd.view.page:add_parser"),
]
"""``(name, "module:add_parser")`` of every subcommand, in ``--help`` order."""


def add_foxglove(p: argparse.ArgumentParser) -> None:
    """Add ``--foxglove [HOST:]PORT`` (the live Foxglove WebSocket server) to a parser.

    Used by ``fleetd run``, ``fleetd sim`` and ``fleetd demo``.
    """
    p.add_argument(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="serve the live view to Foxglove / Lichtblick on ws://HOST:PORT (host 127.0.0.1 "
        "unless given: the protocol has no authentication; docs/view.md)",
    )


def add_foxglove_operator(p: argparse.ArgumentParser) -> None:
    """Add ``--foxglove-operator`` (goals and cancel/resume/confirm from Foxglove) to a parser.

    Used by ``fleetd run`` and ``fleetd demo``.
    """
    p.add_argument(
        "--foxglove-operator",
        action="store_true",
        help="with --foxglove: a client may publish goals on /fleet/goal (json, schema "
        "fleetd.Goal) and call the cancel, resume and confirm services; anyone who reaches the "
        "port may then move the fleet (docs/view.md)",
    )


def add_connect(p: argparse.ArgumentParser) -> None:
    """Add a client's ``--connect ENDPOINT`` (repeatable; overrides ``zenoh.connect``).

    Used by ``fleetd run``, ``fleetd view`` and ``fleet-driver`` (``fleetd router``'s
    ``--connect`` is another router's, ``zenoh.router_connect``).
    """
    p.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; "
        "overrides zenoh.connect)",
    )


def add_zenoh_config(p: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-config FILE.json5`` (overrides ``zenoh.file``) to a parser.

    Used by ``fleetd run``, ``fleetd router`` and ``fleet-driver``.
    """
    p.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        help="zenoh json5 config of this process (overrides zenoh.file; e.g. the secure "
        "router's config or this process's client config)",
    )


def parse_hostport(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"PORT"`` or ``"HOST:PORT"`` -> ``(host, port)``; port 0 means a free one.

    Raises:
        ConfigError: not a port number in 0..65535.

    """
    host, sep, port = str(text).rpartition(":")
    if not sep:
        host = default_host
    host = host.strip("[]") or default_host
    try:
        num = int(port)
    except ValueError:
        raise ConfigError(f"expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= num <= 65535:
        raise ConfigError(f"port must be in 0..65535, got {num}")
    return host, num


__all__ = [
    "SUBCOMMANDS",
    "add_connect",
    "add_foxglove",
    "add_foxglove_operator",
    "add_zenoh_config",
    "parse_hostport",
]
